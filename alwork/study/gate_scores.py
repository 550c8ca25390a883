"""Every seed's round-0 model scoring the study's urban test frames, for the gate.

A study's rounds score pool frames only, so the database never holds the round-0 model's
scores of the urban test frames whose errors it does hold; the gate
(:mod:`alwork.study.gate`) needs both. :func:`write_gate_scores` loads each seed's
round-0 checkpoint, scores the seed's urban test frames with the backend and the scoring
settings stored with the experiment (``Backend.score``, the call a round scores its pool
with, so every column is what a rule would have ranked by), and writes
``gate_scores.csv`` beside the report: ``seed, experiment, frame_key`` and one column per
score (:data:`~alwork.uncertainty.score_columns.SCORE_COLUMNS`; empty where the model gives
none). A seed already in the file is kept: a resumed study or a second report does not
score it again.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from alwork.fileio import atomic_write
from alwork.study.tables import FULL, URBAN_SPLIT, study_experiments
from alwork.uncertainty.score_columns import SCORE_COLUMNS

if TYPE_CHECKING:
    import pandas as pd
    from sqlalchemy import Engine
    from sqlalchemy.orm import Session

__all__ = ["GATE_SCORES", "GATE_SCORE_KEYS", "round0_models", "missing_round0", "seed_test_scores",
           "write_gate_scores", "read_gate_scores"]

GATE_SCORES = "gate_scores.csv"
GATE_SCORE_KEYS = ["seed", "experiment", "frame_key"]


def round0_models(s: Session, exps: pd.DataFrame) -> dict[int, tuple[str, Path | None]]:
    """seed -> ``(experiment, its round-0 checkpoint)`` for every seed of the study: the
    first experiment (by name, the full-pool reference last) whose round-0 checkpoint is
    on disk, else the first with a round 0 and None. Runs of one seed share round 0, so
    any of them scores as the others would. Seeds without a round 0 are left out.

    ``exps``: :func:`alwork.study.tables.study_experiments` of the study."""
    from sqlalchemy import select

    from alwork.pool.schema import Round

    paths = dict(s.execute(select(Round.experiment_id, Round.checkpoint_path).where(
        Round.experiment_id.in_([int(i) for i in exps["experiment_id"]]), Round.round_index == 0)).all())
    ordered = exps.assign(full=exps["strategy"] == FULL).sort_values(["seed", "full", "experiment"])
    models: dict[int, tuple[str, Path | None]] = {}
    for row in ordered.itertuples(index=False):
        if int(row.experiment_id) not in paths:
            continue
        path = paths[int(row.experiment_id)]
        found = Path(path) if path and Path(path).is_file() else None
        seed = int(row.seed)
        if seed not in models or (models[seed][1] is None and found is not None):
            models[seed] = (str(row.experiment), found)
    return models


def missing_round0(s: Session, exps: pd.DataFrame) -> list[int]:
    """The seeds of the study none of whose runs has its round-0 checkpoint on disk."""
    return sorted(seed for seed, (_, path) in round0_models(s, exps).items() if path is None)


def seed_test_scores(engine: Engine, experiment: str, checkpoint: Path, seed: int, device: str | None = None,
                     progress=None) -> pd.DataFrame:
    """The scores of ``experiment``'s urban test frames under ``checkpoint`` (its round-0
    model), one row per frame in id order: :data:`GATE_SCORE_KEYS` and the score columns.

    ``progress``: ``progress(stage, total) -> advance`` (:class:`alwork.progress.StageProgress`)."""
    import pandas as pd
    from sqlalchemy import select

    from alwork.backends.plugins import make_backend
    from alwork.experiment import experiment_settings
    from alwork.names import runs_dir
    from alwork.pool import get_experiment, transaction
    from alwork.pool.schema import Frame
    from alwork.pool.store import FrameRef

    with transaction(engine, read_only=True) as s:
        exp = get_experiment(s, experiment)
        rows = s.execute(select(Frame).where(Frame.experiment_id == exp.id, Frame.split == URBAN_SPLIT)
                         .order_by(Frame.id)).scalars().all()
        refs = [FrameRef.from_row(r) for r in rows]
        settings = experiment_settings(s, experiment)
    if not refs:
        return pd.DataFrame(columns=[*GATE_SCORE_KEYS, *SCORE_COLUMNS])
    shown = None if progress is None else (lambda stage, total: progress(f"gate scores s{seed}: {stage}", total))
    backend = make_backend(settings, runs_dir(experiment), progress=shown, device=device)
    scores = backend.score(checkpoint, refs).set_index("frame_id").reindex([r.id for r in refs])
    table = pd.DataFrame({"seed": seed, "experiment": experiment, "frame_key": [r.key for r in refs]})
    for column in SCORE_COLUMNS:  # a plug-in's model may give some scores only: the others stay empty
        table[column] = (pd.to_numeric(scores[column], errors="coerce").to_numpy()
                         if column in scores.columns else float("nan"))
    return table


def read_gate_scores(path: Path) -> pd.DataFrame | None:
    """``gate_scores.csv`` as written by :func:`write_gate_scores`; None without the file."""
    import pandas as pd

    return pd.read_csv(path) if Path(path).is_file() else None


def write_gate_scores(engine: Engine, study: str, out_dir: str | Path, device: str | None = None) -> Path | None:
    """``out_dir/gate_scores.csv`` with every seed whose round-0 checkpoint is on disk,
    scoring only the seeds the file lacks (none: the file is left as it is). Returns the
    file, or None when no seed is in it (no checkpoint on disk: the gate falls back, and
    the report says why).

    ``device``: None, the stored ``[runtime] device``."""
    import pandas as pd

    from alwork.progress import StageProgress

    path = Path(out_dir) / GATE_SCORES
    kept = read_gate_scores(path)
    done = set() if kept is None else {int(s) for s in kept["seed"]}
    from alwork.pool.db import transaction

    with transaction(engine, read_only=True) as s:
        exps = study_experiments(s, study)
        models = round0_models(s, exps)
    todo = {seed: m for seed, m in models.items() if seed not in done and m[1] is not None}
    if todo:
        with StageProgress() as progress:
            new = [seed_test_scores(engine, name, ckpt, seed, device, progress)
                   for seed, (name, ckpt) in sorted(todo.items())]
        table = pd.concat(([kept] if kept is not None else []) + new, ignore_index=True)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, table.sort_values("seed", kind="stable").to_csv(index=False))
        return path
    return path if kept is not None else None
