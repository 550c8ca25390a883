"""Why a strategy does or does not beat random: three checks on a finished study.

1. **Signal**: does a frame's acquisition score rank the pool frames the round-0 model
   gets wrong? Spearman of each heuristic's frame score against that frame's errors
   (false positives + misses at 3D IoU 0.5) and against its vehicle count.
2. **Redundancy**: are a round's picks alike? Mean pairwise distance of the picks' pooled
   backbone features over that of the whole scored pool: 1 for a random draw, below 1
   for a clustered batch.
3. **Domain**: in a pool that mixes domains (a fleet's logs), does a frame score pick the
   new domain out? AUROC of each round-1 frame score for a frame being of that domain:
   0.5 is blind to it, 1 ranks every such frame first.
4. **Cold start**: how far the round-0 (highway) model starts below the full-pool ceiling
   on the urban test split is in the report's last-round table; not repeated here.

The maths are pure functions; :func:`signal_table`, :func:`redundancy_table` and
:func:`domain_table` read the database (and, for errors, run the round-0 checkpoint once over the pool).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd
from sqlalchemy import select
from sqlalchemy.orm import Session

from alwork.eval.analysis import spearman
from alwork.eval.errordet import auroc
from alwork.eval.metrics import FrameResult
from alwork.eval.run import frame_counts
from alwork.pool.schema import Acquisition, Frame, Round, Score
from alwork.uncertainty.score_columns import SCORE_COLUMNS
from alwork.pool.selection import feature_vectors
from alwork.pool.store import FrameRef, in_pool_at
from alwork.study.tables import study_experiments
from alwork.study.roles import FULL


def frame_errors(results: Sequence[FrameResult], iou_threshold: float = 0.5,
                 score_threshold: float = 0.5) -> pd.DataFrame:
    """Per frame: ``n_gt, tp, fp, fn, errors (= fp + fn), one_minus_f1`` for detections
    with score >= ``score_threshold`` at 3D IoU ``iou_threshold`` (ignored GTs count for
    neither; a frame with no GT and no detection has ``one_minus_f1`` 0)."""
    counts = frame_counts(results, (iou_threshold,), score_threshold)
    rows = []
    for r, c in zip(results, counts.itertuples(index=False)):
        tp, fp, fn = int(c.tp), int(c.fp), int(c.fn)
        errors = fp + fn
        rows.append({"frame_key": r.frame_id, "n_gt": tp + fn, "tp": tp, "fp": fp, "fn": fn,
                     "errors": errors, "one_minus_f1": errors / (2 * tp + errors) if errors else 0.0})
    return pd.DataFrame(rows, columns=["frame_key", "n_gt", "tp", "fp", "fn", "errors", "one_minus_f1"])


def score_correlations(table: pd.DataFrame, heuristics: Sequence[str] = SCORE_COLUMNS,
                       targets: Sequence[str] = ("errors", "one_minus_f1", "n_gt")) -> pd.DataFrame:
    """Spearman of each heuristic column with each target column: one row per heuristic,
    one column ``rho_<target>`` per target (NaN where a column is missing or constant)."""
    rows = []
    for h in heuristics:
        if h not in table:
            continue
        ok = table[h].notna()
        rows.append({"heuristic": h, **{
            f"rho_{t}": spearman(table.loc[ok, h], table.loc[ok, t]) for t in targets}})
    return pd.DataFrame(rows)


def _mean_pairwise_distance(x: np.ndarray) -> float:
    """Mean Euclidean distance over the ``n (n - 1) / 2`` pairs of rows of ``x [n, D]``."""
    n = len(x)
    if n < 2:
        return float("nan")
    sq = (x * x).sum(1)
    d2 = np.clip(sq[:, None] + sq[None, :] - 2.0 * x @ x.T, 0.0, None)
    iu = np.triu_indices(n, k=1)
    return float(np.sqrt(d2[iu]).mean())


def spread_ratio(features: np.ndarray, picked: np.ndarray) -> float:
    """Mean pairwise feature distance among ``picked`` rows over that among all rows.

    ``features [N, D]``, ``picked [N]`` bool. About 1 for a random subset; below 1 when
    the picks crowd together (a redundant batch), above 1 when they spread out.
    """
    features = np.asarray(features, dtype=np.float64)
    picked = np.asarray(picked, dtype=bool)
    if features.ndim != 2 or picked.shape != (len(features),):
        raise ValueError(f"features must be [N, D] and picked [N]; got {features.shape}, {picked.shape}")
    return _mean_pairwise_distance(features[picked]) / _mean_pairwise_distance(features)


def redundancy_table(s: Session, study: str) -> pd.DataFrame:
    """``strategy, seed, round, spread`` for every acquisition round of the study, from
    the features each round scored and the frames it acquired (no model is run)."""
    exps = study_experiments(s, study)
    exps = exps[exps["strategy"] != FULL]
    rows = []
    for e in exps.itertuples():
        rounds = s.execute(select(Round.id, Round.round_index).where(
            Round.experiment_id == int(e.experiment_id), Round.round_index >= 1)).all()
        for rid, index in rounds:
            vecs = feature_vectors(s, rid, in_pool_at(index))
            picked = set(s.execute(select(Acquisition.frame_id).where(Acquisition.round_id == rid)).scalars())
            if len(vecs) < 2 or len(picked) < 2:
                continue
            fids = sorted(vecs)
            x = np.stack([vecs[f] for f in fids])
            mask = np.array([f in picked for f in fids])
            rows.append({"strategy": e.strategy, "seed": int(e.seed), "round": int(index),
                         "spread": spread_ratio(x, mask)})
    return pd.DataFrame(rows, columns=["strategy", "seed", "round", "spread"])


def round1_scores(s: Session, study: str, seed: int) -> tuple[pd.DataFrame, list[FrameRef], str]:
    """The round-0 model's frame scores of the whole pool (round 1's scoring of one
    non-reference experiment of ``seed``), the pool's frame refs, and that experiment."""
    exps = study_experiments(s, study)
    exps = exps[(exps["strategy"] != FULL) & (exps["seed"] == seed)]
    if exps.empty:
        raise ValueError(f"study {study!r} has no acquisition experiment for seed {seed}")
    e = exps.iloc[0]
    cols = [Score.__table__.c[h] for h in SCORE_COLUMNS]
    rid = s.execute(select(Round.id).where(Round.experiment_id == int(e.experiment_id),
                                           Round.round_index == 1)).scalar_one()
    rows = s.execute(
        select(Frame, Score.n_detections, *cols).join(Score, Score.frame_id == Frame.id)
        .where(Score.round_id == rid, in_pool_at(1)).order_by(Frame.id)
    ).all()
    refs = [FrameRef.from_row(r[0]) for r in rows]
    table = pd.DataFrame([[r[0].key, *r[1:]] for r in rows],
                         columns=["frame_key", "n_detections", *SCORE_COLUMNS])
    return table, refs, str(e.experiment)


def signal_table(s: Session, study: str, seed: int) -> pd.DataFrame:
    """Spearman of every heuristic's round-1 frame score with the round-0 model's frame
    errors, 1 - F1 and vehicle counts on the pool (one deterministic pass per frame)."""
    from alwork.backends.detector import DetectorBackend
    from alwork.eval.run import frame_results, predict
    from alwork.experiment import experiment_settings
    from alwork.names import runs_dir
    from alwork.model.train import load_detector

    scores, refs, experiment = round1_scores(s, study, seed)
    settings = experiment_settings(s, experiment)
    model, _ = load_detector(runs_dir(experiment) / "round_000.pt")
    samples = DetectorBackend(settings, runs_dir(experiment)).samples(refs)
    errors = frame_errors(frame_results(samples, predict(model, samples)))
    errors["frame_key"] = [ref.key for ref in refs]  # the rows come back in refs' order
    out = score_correlations(scores.merge(errors, on="frame_key"))
    out.insert(0, "seed", seed)
    return out


def domain_separation(scores: pd.DataFrame, domains: Sequence[str], target: str,
                      heuristics: Sequence[str] = ("n_detections", *SCORE_COLUMNS)) -> pd.DataFrame:
    """AUROC of each heuristic's frame score (the columns of ``scores``, one row per
    frame, in the order of ``domains``) for the frame being of domain ``target``: one row
    per heuristic the table has values of (a score the model does not give, all NaN, is
    left out; so is each frame a score gives nothing for). NaN when every frame or none
    is of ``target``."""
    if len(domains) != len(scores):
        raise ValueError(f"{len(domains)} domains for {len(scores)} scored frames")
    positive = np.asarray([d == target for d in domains], dtype=bool)
    rows = []
    for h in heuristics:
        if h not in scores.columns:
            continue
        x = scores[h].to_numpy(dtype=np.float64)
        kept = np.isfinite(x)  # a frame the score gives nothing for is left out of its AUROC
        if kept.any():
            rows.append({"heuristic": h, "auroc": auroc(x[kept], positive[kept])})
    return pd.DataFrame(rows, columns=["heuristic", "auroc"])


def domain_table(s: Session, study: str, seed: int, target: str = "urban") -> pd.DataFrame:
    """:func:`domain_separation` of the round-0 model's round-1 scores of ``seed``'s pool
    (its scored candidates), with the seed and ``target``'s share of those frames."""
    scores, refs, _ = round1_scores(s, study, seed)
    domains = [r.domain for r in refs]
    out = domain_separation(scores, domains, target)
    out.insert(0, "seed", seed)
    out["share"] = float(np.mean([d == target for d in domains])) if domains else float("nan")
    return out

