"""AP (R40) per range bin of a finished study's checkpoints, evaluated after the fact.

A round stores its headline metrics over the whole urban test split; how the detector
does near the sensor and far from it (:mod:`alwork.eval.distance`) is measured here
instead, from the checkpoints the rounds left, so that the stored rows of a study (and
the tables made from them) stay as they are. For each run (strategy, seed) and each
chosen round, :func:`write_distance_ap` verifies the round's checkpoint against its
stored sha256, detects the run's urban test frames by the backend's own evaluation path
(``DetectorBackend.test_results``: fused MC detections for epistemic variants, as a
round evaluates) with the settings stored with the experiment, and appends the rows to
``distance_ap.csv`` beside the report (:data:`DISTANCE_AP_CSV_COLUMNS`), plus a Markdown
summary, ``distance_ap.md``, whose second table (:func:`paired_by_bin`, also
``distance_ap_paired.csv``) pairs each rule's AP per bin at the last round with random's
on the seeds, exploratory. A (strategy, seed, round) already in the file is kept, so a
killed evaluation resumes where it stopped. Runs of one seed share round 0's weights and
test frames: a checkpoint already evaluated on the same frames is not evaluated again.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

from alwork.errors import AlworkError
from alwork.eval.distance import DISTANCE_BINS, ap_by_distance
from alwork.fileio import atomic_write
from alwork.study.tables import URBAN_SPLIT, strategy_key, study_experiments

if TYPE_CHECKING:
    import pandas as pd
    from sqlalchemy import Engine
    from sqlalchemy.orm import Session

__all__ = ["DISTANCE_AP_CSV", "DISTANCE_AP_MD", "DISTANCE_AP_PAIRED_CSV", "DISTANCE_AP_CSV_COLUMNS", "LAST",
           "round_indices", "write_distance_ap", "paired_by_bin", "distance_ap_markdown"]

DISTANCE_AP_CSV = "distance_ap.csv"
DISTANCE_AP_MD = "distance_ap.md"
DISTANCE_AP_PAIRED_CSV = "distance_ap_paired.csv"
DISTANCE_AP_CSV_COLUMNS = ["strategy", "seed", "round", "labeled_frames", "bin", "iou", "ap_r40", "n_gt"]
_KEY = ["strategy", "seed", "round"]
LAST = "last"  # a run's last finished round


def round_indices(wanted: Sequence[int | str], finished: Sequence[int]) -> list[int]:
    """The rounds of ``wanted`` (indices, or :data:`LAST`) among a run's ``finished`` ones,
    ascending and once each; an index the run has not finished is left out."""
    done = sorted(set(int(r) for r in finished))
    out = set()
    for w in wanted:
        if w == LAST:
            out.update(done[-1:])
        elif int(w) in done:
            out.add(int(w))
    return sorted(out)


def _finished_rounds(s: Session, experiment_id: int) -> list[int]:
    from sqlalchemy import select

    from alwork.pool.schema import Round

    return list(s.execute(select(Round.round_index).where(
        Round.experiment_id == experiment_id, Round.status == "done")).scalars())


def _round_inputs(engine: Engine, experiment: str, round_index: int):
    """``(verified checkpoint, its sha256, urban test frames, labeled frames after the round,
    the experiment's stored settings)``, read in one transaction."""
    from sqlalchemy import func, select

    from alwork.experiment import experiment_settings
    from alwork.pool import get_experiment
    from alwork.pool.db import transaction
    from alwork.pool.schema import Frame
    from alwork.pool.store import frame_refs, get_round, verify_checkpoint

    with transaction(engine, read_only=True) as s:
        exp = get_experiment(s, experiment)
        rnd = get_round(s, exp, round_index)
        checkpoint = verify_checkpoint(rnd)
        frames = frame_refs(s, exp.id, URBAN_SPLIT)
        labeled = s.scalar(select(func.count()).select_from(Frame).where(
            Frame.experiment_id == exp.id, Frame.labeled_round.is_not(None), Frame.labeled_round <= round_index))
        return checkpoint, str(rnd.checkpoint_sha256), frames, int(labeled), experiment_settings(s, experiment)


def _same_result_key(settings, sha256: str, frames) -> str:
    """What the detections depend on besides the code: the weights, the frames' files and
    labels by their bytes (each run holds its own copy of its seed's data), and the
    settings the evaluation path reads."""
    from alwork.backends.detector import frame_id_of
    from alwork.memo import file_digest, frame_digests

    files = [[f.key, *frame_digests(f.path, frame_id_of(f)),
              file_digest(f.label_path) if f.label_path else "-"] for f in frames]
    ident = {"checkpoint": sha256, "frames": files,
             "seed": settings.seed, "scoring": asdict(settings.scoring), "grid": asdict(settings.grid),
             "labels": asdict(settings.labels), "uncertainty": asdict(settings.uncertainty),
             "backend": asdict(settings.backend)}
    return hashlib.sha256(json.dumps(ident, sort_keys=True, default=str).encode()).hexdigest()


def _prefixed(progress, prefix: str):
    return lambda stage, total: progress(f"{prefix}: {stage}", total)


def _read(path: Path) -> pd.DataFrame:
    import pandas as pd

    if path.is_file():
        return pd.read_csv(path)
    return pd.DataFrame(columns=DISTANCE_AP_CSV_COLUMNS)


def _ordered(table: pd.DataFrame) -> pd.DataFrame:
    return (table.assign(_o=table["strategy"].map(strategy_key)).sort_values(["_o", "seed", "round"], kind="stable")
            .drop(columns="_o").reset_index(drop=True))


def write_distance_ap(engine: Engine, study: str, out_dir: str | Path, rounds: Sequence[int | str] = (0, LAST),
                      device: str | None = None, bins: Sequence[tuple[float, float]] = DISTANCE_BINS) -> Path:
    """Evaluate ``rounds`` of every run of ``study`` per range bin into
    ``out_dir/distance_ap.csv`` (resumable, see the module doc) and write
    ``out_dir/distance_ap.md``; returns the CSV's path.

    ``rounds``: round indices or :data:`LAST`; a run that has not finished a round is
    evaluated at the others. ``device``: None, each experiment's stored
    ``[runtime] device``. ``bins``: ``[low, high)`` metres.

    Raises:
        AlworkError: a checkpoint is missing or changed since its round stored it, or the
            study's backend cannot give per-frame detections.
    """
    import pandas as pd

    from alwork.backends.plugins import make_backend
    from alwork.names import runs_dir
    from alwork.pool.db import transaction
    from alwork.progress import StageProgress

    out_dir = Path(out_dir)
    path = out_dir / DISTANCE_AP_CSV
    table = _read(path)
    done = set(map(tuple, table[_KEY].itertuples(index=False, name=None)))
    with transaction(engine, read_only=True) as s:
        exps = study_experiments(s, study)
        todo = [(row.experiment, row.strategy, int(row.seed), r)
                for row in exps.itertuples(index=False)
                for r in round_indices(rounds, _finished_rounds(s, int(row.experiment_id)))
                if (row.strategy, int(row.seed), r) not in done]
    cache: dict[str, pd.DataFrame] = {}
    with StageProgress() as progress:
        advance = progress("distance AP", len(todo))
        for experiment, strategy, seed, r in todo:
            checkpoint, sha256, frames, labeled, settings = _round_inputs(engine, experiment, r)
            key = _same_result_key(settings, sha256, frames)
            if key not in cache:
                backend = make_backend(settings, runs_dir(experiment), device=device,
                                       progress=_prefixed(progress, f"{experiment} round {r}"))
                if not hasattr(backend, "test_results"):
                    raise AlworkError(f"{experiment}: distance AP needs per-frame detections "
                                      f"(DetectorBackend.test_results); backend {settings.backend.factory!r} "
                                      "gives none")
                cache[key] = ap_by_distance(backend.test_results(checkpoint, URBAN_SPLIT, frames), bins)
            rows = cache[key].assign(strategy=strategy, seed=seed, round=r, labeled_frames=labeled)
            table = pd.concat([t for t in (table, rows[DISTANCE_AP_CSV_COLUMNS]) if len(t)], ignore_index=True)
            out_dir.mkdir(parents=True, exist_ok=True)
            atomic_write(path, _ordered(table).to_csv(index=False))  # each round kept as soon as measured
            advance(1, f"{experiment} round {r}")
    if len(table):
        paired = paired_by_bin(table)
        if len(paired):
            atomic_write(out_dir / DISTANCE_AP_PAIRED_CSV, paired.to_csv(index=False))
        atomic_write(out_dir / DISTANCE_AP_MD, distance_ap_markdown(_ordered(table), paired))
    return path


def paired_by_bin(table: pd.DataFrame, baseline: str = "random") -> pd.DataFrame:
    """Each rule's AP per (IoU, bin) at the last round every run evaluated, paired with the
    baseline (pooled with its A/A control) seed by seed (:func:`alwork.study.seed_paired.seed_paired`).

    Returns columns ``iou, bin, round`` and the paired columns (``aubc`` holds the mean AP,
    ``aubc_diff`` the mean paired AP difference); every rule exploratory, uncorrected (the
    bins were not pre-registered). Empty without the baseline at that round, or before any
    run has a round past 0. Bins without a vehicle (nan AP) are left out.
    """
    import pandas as pd

    from alwork.study.roles import FULL
    from alwork.study.rounds_aubc import last_common_round
    from alwork.study.seed_paired import seed_paired

    runs = table[(table["strategy"] != FULL) & table["ap_r40"].notna()]
    if not len(runs):
        return pd.DataFrame()
    last = last_common_round(runs)
    at = runs[runs["round"] == last]
    if last < 1 or baseline not in set(at["strategy"]):
        return pd.DataFrame()
    parts = []
    for (iou, b), rows in at.groupby(["iou", "bin"], sort=False):
        paired = seed_paired(rows.rename(columns={"ap_r40": "value"})[["strategy", "seed", "value"]], baseline)
        parts.append(paired.assign(iou=float(iou), bin=b, round=last))
    out = pd.concat(parts, ignore_index=True)
    return out[["iou", "bin", "round", *[c for c in out.columns if c not in ("iou", "bin", "round")]]]


def distance_ap_markdown(table: pd.DataFrame, paired: pd.DataFrame | None = None) -> str:
    """A Markdown summary of a ``distance_ap.csv`` table: per strategy and round, the mean
    AP over its seeds in each (IoU threshold, bin), with the seeds and the bins' GT count;
    then, given ``paired`` (:func:`paired_by_bin`), each rule's paired difference per bin."""
    from alwork.markdown import markdown_table

    t = table.assign(column=[f"AP@{float(i):g} {b} m" for i, b in zip(table["iou"], table["bin"])])
    columns = list(dict.fromkeys(t.sort_values(["iou"], kind="stable")["column"]))
    wide = t.pivot_table(index=["strategy", "round"], columns="column", values="ap_r40", aggfunc="mean",
                         dropna=False)
    meta = t.groupby(["strategy", "round"]).agg(seeds=("seed", "nunique"), labeled_frames=("labeled_frames", "mean"))
    if (meta["labeled_frames"] == meta["labeled_frames"].round()).all():  # a frame budget: one count a round
        meta["labeled_frames"] = meta["labeled_frames"].astype(int)
    summary = meta.join(wide[columns]).reset_index()
    summary = (summary.assign(_o=summary["strategy"].map(strategy_key)).sort_values(["_o", "round"], kind="stable")
               .drop(columns="_o"))
    gts = t.drop_duplicates(["seed", "bin"]).groupby("bin", sort=False)["n_gt"].sum()
    lines = ["# AP (R40) per range bin, urban test frames", "",
             "Mean over seeds of 3D AP (R40) per bin of the BEV distance of a box centre from the "
             "sensor (alwork.eval.distance: GTs outside a bin ignored, an unmatched detection "
             "counted in its own bin); n/a where a bin holds no vehicle. "
             "Ground truth per bin, all seeds: " + ", ".join(f"{b} m {int(n)}" for b, n in gts.items()) + ".",
             "", markdown_table(summary), ""]
    if paired is not None and len(paired):
        lines += _paired_lines(paired)
    return "\n".join(lines)


def _paired_lines(paired: pd.DataFrame) -> list[str]:
    """The paired table per bin: rules down, (IoU, bin) across, each cell the mean paired
    AP difference with its 95 % t interval."""
    from alwork.markdown import markdown_table

    rules = paired[paired["role"] != "baseline"]
    cells = rules.assign(column=[f"AP@{float(i):g} {b} m" for i, b in zip(rules["iou"], rules["bin"])],
                         cell=[f"{d:+.3f} [{lo:+.3f}, {hi:+.3f}]" for d, lo, hi in
                               zip(rules["aubc_diff"], rules["t_low"], rules["t_high"])])
    wide = cells.pivot(index=["strategy", "baseline", "n_seeds"], columns="column", values="cell")
    wide = wide[list(dict.fromkeys(cells.sort_values("iou", kind="stable")["column"]))].reset_index()
    wide = wide.assign(_o=wide["strategy"].map(strategy_key)).sort_values("_o", kind="stable").drop(columns="_o")
    return [f"## Paired with random per bin, round {int(paired['round'].iloc[0])} (exploratory)", "",
            "Per seed, a rule's AP in the bin minus the mean of random's and the A/A control's "
            "(the control against random alone); the mean over seeds and its 95 % paired t "
            "interval, uncorrected: the bins were not pre-registered. `distance_ap_paired.csv` "
            "holds the p-values and minimum detectable effects.", "",
            markdown_table(wide), ""]
