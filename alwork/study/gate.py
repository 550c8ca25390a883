"""The gate a strategy's score passes before a study reads its result as a verdict.

A rule whose score does not rank the round-0 model's errors (frame-level Spearman between
the score and the frame's false positives + false negatives at 3D IoU 0.5, below
:data:`MIN_SPEARMAN`) selects frames no better informed than random does, so its tie with
random says nothing about active learning; the report says so next to it.

:func:`study_gates` gives every score-ranked rule of a study its gate, the Spearman
measured on the study's own round-0 models where their scores of the urban test frames are
known (``gate_scores.csv``, :mod:`alwork.study.gate_scores`: rounds score pool frames
only, so the database never holds them) beside the errors the database holds, else read from the estimator table
(``docs/results/uncertainty/estimators.csv``) when the study's settings are the table's;
both reports print :meth:`Gate.words` after the rule's verdict and :func:`gate_frame` as
``gate.csv`` (docs/uncertainty.md, "The gate").
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from sqlalchemy import select
from sqlalchemy.orm import Session

from alwork.errors import AlworkError
from alwork.study.tables import URBAN_SPLIT

if TYPE_CHECKING:
    from alwork.config.settings import Settings

__all__ = ["MIN_SPEARMAN", "NOT_RANKING", "gate_sentence", "Gate", "gated_score",
           "round0_errors", "scored_spearman",
           "table_spearman", "study_gates", "gate_frame", "read_gates", "GATE_COLUMNS", "MIN_FRAMES", "ESTIMATOR_TABLE"]

MIN_SPEARMAN = 0.2
NOT_RANKING = "this score does not rank the model's errors"


def gate_sentence(spearman_frame_errors: float, threshold: float = MIN_SPEARMAN) -> str | None:
    """:data:`NOT_RANKING` when the strategy's frame-level Spearman on the round-0 model
    is below ``threshold`` (or was not measured: NaN), else None (the score passes).

    A score that cannot be measured has shown nothing, so it is reported as failing."""
    if spearman_frame_errors is None or math.isnan(float(spearman_frame_errors)):
        return NOT_RANKING
    return NOT_RANKING if float(spearman_frame_errors) < threshold else None


# Where the measured table lives in a checkout; an installed package without docs/ has
# none, and its studies read "not measured".
ESTIMATOR_TABLE = Path(__file__).resolve().parents[2] / "docs" / "results" / "uncertainty" / "estimators.csv"
# Fewer common frames than this give a Spearman too noisy to gate on (its standard error
# is about 1 / sqrt(n - 1): 0.33 at 10 frames).
MIN_FRAMES = 10
GATE_COLUMNS = ["strategy", "score", "spearman", "source", "gate"]


@dataclass(frozen=True)
class Gate:
    """One rule's gate: the stored score it ranks by, that score's frame-level Spearman
    with the round-0 model's errors (NaN: not measured), where the number comes from, and
    :func:`gate_sentence` of it (None: the score passes)."""

    strategy: str
    score: str
    spearman: float
    source: str
    sentence: str | None

    def words(self) -> str:
        """The gate beside a verdict: 'gate: Spearman 0.456 on the round-0 model (...): passes'."""
        if math.isnan(self.spearman):  # gate_sentence fails it: it has shown nothing
            return f"gate: not measured ({self.source}), counted as failing: {self.sentence}"
        return (f"gate: Spearman {self.spearman:.3f} on the round-0 model ({self.source}): "
                f"{self.sentence or 'the score ranks the errors'}")


def gated_score(strategy: str) -> str | None:
    """The stored score column ``strategy`` ranks by (``mi`` -> ``'mi'``, ``entropy`` ->
    ``'se'``, ``mi_cap2`` -> ``'mi'``), None for a rule the gate does not judge: random,
    its A/A control and per-drive variant, the count and the other baselines, the mixed
    rules (``mi_tv``, ``mi_diverse``, the hybrids), the full-pool reference."""
    from alwork.acquire.strategies import get_strategy, uncapped_name

    try:
        rule = get_strategy(uncapped_name(strategy))
    except AlworkError:
        return None  # the full-pool reference, or a plug-in this install lacks
    return rule.column if rule.column != "n_detections" else None


def _pooled(frame: pd.DataFrame) -> tuple[float, int, int]:
    """``(mean Spearman, frames, seeds)`` of ``frame`` (``experiment, score, errors``, one
    row per frame): the per-experiment Spearman averaged over the experiments with at
    least :data:`MIN_FRAMES` frames (NaN and 0 seeds where none has)."""
    from alwork.eval.estimator_table import spearman

    rhos = [spearman(g["score"], g["errors"]) for _, g in frame.groupby("experiment") if len(g) >= MIN_FRAMES]
    rhos = [r for r in rhos if not math.isnan(r)]
    used = frame.groupby("experiment").size()
    return (float(np.mean(rhos)) if rhos else math.nan, int(used[used >= MIN_FRAMES].sum()), len(rhos))


def round0_errors(s: Session, experiment_ids: Sequence[int]) -> pd.DataFrame:
    """``experiment_id, frame_key, errors``: the round-0 model's FP + FN at 3D IoU 0.5 on
    every urban test frame of the experiments."""
    from alwork.pool.schema import Frame, FrameResult, Round

    rows = s.execute(
        select(Frame.experiment_id, Frame.key, FrameResult.fp + FrameResult.fn)
        .join(FrameResult, FrameResult.frame_id == Frame.id).join(Round, Round.id == FrameResult.round_id)
        .where(Frame.experiment_id.in_([int(i) for i in experiment_ids]), Frame.split == URBAN_SPLIT,
               Round.round_index == 0, FrameResult.iou == 0.5)
    ).all()
    return pd.DataFrame(rows, columns=["experiment_id", "frame_key", "errors"])


def scored_spearman(s: Session, exps: pd.DataFrame, column: str, scores: pd.DataFrame) -> tuple[float, int, int]:
    """``(mean Spearman, frames, seeds)`` of ``column``'s scores in ``scores``
    (``gate_scores.csv``, :mod:`alwork.study.gate_scores`: the round-0 model of each seed
    on its urban test frames) with the round-0 errors (FP + FN at 3D IoU 0.5) stored for
    the same frames: each experiment of ``exps`` (``experiment_id``, ``seed``) pairs its
    errors with its seed's scores by frame key, and the per-experiment Spearman is
    averaged over the experiments with at least :data:`MIN_FRAMES` such frames."""
    if column not in scores.columns:
        return math.nan, 0, 0
    errors = round0_errors(s, exps["experiment_id"].tolist())
    errors = errors.merge(exps[["experiment_id", "seed"]].astype({"seed": int}), on="experiment_id")
    mine = scores[["seed", "frame_key", column]].dropna().astype({"seed": int})
    frame = errors.merge(mine, on=["seed", "frame_key"])
    return _pooled(pd.DataFrame({"experiment": frame["experiment_id"], "score": frame[column],
                                 "errors": frame["errors"]}))


def _first_difference(study: Settings, table: Settings) -> str | None:
    """The first setting that makes the round-0 model or its frame scores differ from the
    estimator table's (``'train.steps: 200 vs 300'``); None when none does. The seed is
    not compared (the table is a mean over detector seeds), nor the pool and test sizes,
    nor the MC design (matched row by row)."""
    for section in ("grid", "sim", "labels", "model", "train", "scoring"):
        mine, theirs = asdict(getattr(study, section)), asdict(getattr(table, section))
        for key in mine:
            if section == "scoring" and key == "mc_samples":
                continue
            if mine[key] != theirs.get(key):
                return f"{section}.{key}: {mine[key]!r} vs {theirs.get(key)!r}"
    if study.data.labeled_highway != table.data.labeled_highway:
        return f"data.labeled_highway: {study.data.labeled_highway} vs {table.data.labeled_highway}"
    return None


def table_spearman(settings: Settings, column: str, table_csv: Path = ESTIMATOR_TABLE) -> tuple[float, str]:
    """``(Spearman, where from)``: the estimator table's ``spearman_frame_errors`` for
    ``column`` in the row whose design is the study's, when the study's detector, data
    and scoring settings are the table's (its ``config.toml`` beside it); else NaN and why."""
    from alwork.config.settings import load_settings
    from alwork.uncertainty.designs import effective_design, table_design

    config = table_csv.parent / "config.toml"
    if not table_csv.is_file() or not config.is_file():
        return math.nan, f"no estimator table at {table_csv}"
    reference = load_settings(config)
    differs = _first_difference(settings, reference)
    if differs is not None:
        return math.nan, f"the estimator table's settings differ ({differs})"
    mine = effective_design(settings.uncertainty, settings.scoring.mc_samples)
    table = pd.read_csv(table_csv)
    for row in table[table["score"] == column].itertuples(index=False):
        design = table_design(str(row.estimator), str(row.setting))
        if design is True or (design is not None
                              and effective_design(design, reference.scoring.mc_samples) == mine):
            return float(row.spearman_frame_errors), f"estimators.csv, {row.estimator} `{row.setting}`"
    return math.nan, f"the estimator table has no `{column}` row for this study's [uncertainty] design"


def _seeds(n: int) -> str:
    return f"{n} seed{'s' if n != 1 else ''}"


def _no_scores(column: str, scores_csv: Path | None, scores: pd.DataFrame | None, missing: list[int]) -> str:
    """Why the round-0 models' own scores of the urban test frames gave no Spearman
    (``missing``: the seeds without a round-0 checkpoint on disk)."""
    if scores_csv is None:
        return "the study stores no round-0 scores of test frames"
    if scores is not None:
        if column not in scores.columns or scores[column].isna().all():
            return f"{scores_csv.name} has no `{column}` score (the model gives none)"
        return f"{scores_csv.name} has fewer than {MIN_FRAMES} urban test frames with a score and errors per seed"
    if missing:
        return (f"no {scores_csv.name}: no round-0 checkpoint of seed{'s' if len(missing) != 1 else ''} "
                f"{', '.join(map(str, missing))} is on disk")
    return f"no {scores_csv.name} beside the report (`alwork report` scores the round-0 models)"


def _fallback(s: Session, own: pd.DataFrame, column: str, table_csv: Path, no_scores: str) -> tuple[float, str]:
    """The estimator table's Spearman for ``column`` when the study's settings are the
    table's (:func:`table_spearman`), with where it comes from and why it is not measured."""
    from alwork.config.settings import stored_settings
    from alwork.study.tables import stored_config

    first = str(own["experiment"].iloc[0])
    try:
        settings = stored_settings(stored_config(s, first), f"experiment {first}")
    except AlworkError as exc:
        return math.nan, f"the stored config cannot be compared ({exc}); {no_scores}"
    rho, why = table_spearman(settings, column, table_csv)
    return rho, f"{why}; {no_scores}"


def study_gates(s: Session, exps: pd.DataFrame, table_csv: Path = ESTIMATOR_TABLE,
                scores_csv: Path | None = None) -> list[Gate]:
    """The gate of every rule of the study that ranks by one stored score (see
    :func:`gated_score`), measured where the round-0 model's scores and errors of common
    urban test frames are known: ``scores_csv`` (``gate_scores.csv``,
    :func:`alwork.study.gate_scores.write_gate_scores`) with the errors in the database
    (:func:`scored_spearman`); else from the estimator table when the settings match (:func:`table_spearman`), else
    not measured. Seeds pool as the mean of the per-seed Spearman.

    ``exps``: :func:`alwork.study.tables.study_experiments` of the study."""
    from alwork.study.gate_scores import missing_round0, read_gate_scores
    from alwork.study.tables import strategies_in

    scores = read_gate_scores(scores_csv) if scores_csv is not None else None
    # Runs of one seed share round 0: which seeds lack it is the study's, not a rule's.
    missing = missing_round0(s, exps) if scores_csv is not None and scores is None else []
    gates = []
    for strategy in strategies_in(exps):
        column = gated_score(strategy)
        if column is None:
            continue
        own = exps[exps["strategy"] == strategy]
        rho, frames, seeds = scored_spearman(s, own, column, scores) if scores is not None else (math.nan, 0, 0)
        if seeds:
            source = f"measured on this study's round-0 models: {frames} urban test frames, {_seeds(seeds)}"
        else:
            rho, source = _fallback(s, own, column, table_csv, _no_scores(column, scores_csv, scores, missing))
        gates.append(Gate(strategy, column, rho, source, gate_sentence(rho)))
    return gates


def gate_frame(gates: Sequence[Gate]) -> pd.DataFrame:
    """The gates as a table (:data:`GATE_COLUMNS`), 'passes' where the score passes."""
    return pd.DataFrame([(g.strategy, g.score, g.spearman, g.source, g.sentence or "passes") for g in gates],
                        columns=GATE_COLUMNS)


def read_gates(path: Path) -> list[Gate]:
    """The gates a report wrote to ``gate.csv`` (:func:`gate_frame`); none without the file."""
    if not path.is_file():
        return []
    frame = pd.read_csv(path)
    return [Gate(str(r.strategy), str(r.score), float(r.spearman), str(r.source),
                 None if r.gate == "passes" else str(r.gate)) for r in frame.itertuples(index=False)]
