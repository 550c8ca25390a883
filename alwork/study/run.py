"""``alwork study``: running a study's experiments, each (strategy, seed) its own.

What a study runs is its design (:mod:`alwork.study.design`). Runs of one seed share
their simulated data and their round-0 model (same frames, same training seed), so the
initial highway detector is trained once per seed. The study is resumable: a finished run
is skipped, an interrupted one resumes where its database says it stopped; ``workers`` > 1
runs experiments in parallel processes, one torch thread each, or as Ray tasks on this
machine or a cluster (:mod:`alwork.study.executor`).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import TYPE_CHECKING

from alwork.errors import AlworkError
from alwork.uncertainty.estimators import model_config
from alwork.fileio import atomic_path, atomic_write, remove_stale_temps
from alwork.config.settings import Settings
from alwork.study.design import Run, StudyConfig, load_study, longest_first, plan_runs
from alwork.model.members import copy_checkpoint
from alwork.model.train import model_dict

if TYPE_CHECKING:  # pandas loads in the functions that need it, not with the CLI
    import pandas as pd

    from alwork.study.executor import Executor



def _done_rounds(engine, name: str) -> int | None:
    """Finished rounds after round 0, or None when the experiment does not exist yet."""
    from alwork.pool import status_table, transaction

    try:
        with transaction(engine, read_only=True) as s:
            table = status_table(s, name)
    except AlworkError:
        return None
    done = table[(table["status"] == "done") & (table["round"] > 0)]
    return len(done)


def _round0_paths(run: Run, runs_dir: Path) -> tuple[Path, Path]:
    """``(this run's round-0 checkpoint, the copy shared by every run with the same round 0)``.

    The shared copy is keyed by what decides round 0's weights (the seed, the initial
    labeled set's source and size, the simulator's scene settings, and the grid, model,
    label and training settings), not by the study: a pilot that varies only ``[al]``, or
    a study of another urban pool (drives instead of i.i.d. frames, another size), trains
    round 0 once per seed. The labeled set is simulated from ``(seed, "data",
    "labeled_highway")`` alone, so the pool and test settings do not change it.
    """
    s = run.settings
    d = s.data
    data = {"source": d.source, "labeled_highway": d.labeled_highway, "kitti_labeled": d.kitti_labeled}
    sim = {k: v for k, v in asdict(s.sim).items() if k != "drives"}  # drives: pool and tests only
    key = {"seed": run.seed, "data": data, "sim": sim, "grid": asdict(s.grid),
           "model": model_dict(model_config(s.model, s.uncertainty)),
           "train": asdict(s.train), "labels": asdict(s.labels)}
    if s.backend.factory != "detector":  # another model's round 0 is another file
        key["backend"] = asdict(s.backend)
    if s.uncertainty.n_members > 1:  # a deep ensemble's round 0 is K detectors and their manifest
        key["members"] = s.uncertainty.n_members
    digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]
    return runs_dir / run.name / "round_000.pt", runs_dir / f"_round0-s{run.seed}-{digest}.pt"


def shared_round0_path(run: Run, runs_dir: Path) -> Path:
    """The copy of round 0's checkpoint that every run with ``run``'s round-0 settings
    shares under ``runs_dir`` (whatever its study): another study finds it there and
    copies it instead of training."""
    return _round0_paths(run, runs_dir)[1]


def _copy_atomically(src: Path, dst: Path) -> None:
    # Two workers of one seed may publish the same file at once: each writes its own
    # temporary file (atomic_path names it by pid), and the renames replace whole files.
    dst.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def _shared_round0(run: Run, runs_dir: Path) -> None:
    """Copy round 0's checkpoint from a finished sibling of the same seed, if any: its
    config and seed are the same, so training again would write the same weights."""
    own, shared = _round0_paths(run, runs_dir)
    if not own.exists() and shared.exists():
        copy_checkpoint(shared, own, _copy_atomically)


def _publish_round0(run: Run, runs_dir: Path) -> None:
    own, shared = _round0_paths(run, runs_dir)
    if own.exists() and not shared.exists():
        copy_checkpoint(own, shared, _copy_atomically)


def run_one(run: Run, db: str | None, only_round0: bool = False, device: str | None = None) -> str:
    """Bring one experiment to ``run.rounds`` finished rounds (or only through round 0) on
    ``device`` (None: the config's ``[runtime] device``); returns a one-line summary. The
    process's torch settings are its executor's (:mod:`alwork.study.executor`)."""
    from alwork.pool import open_db

    engine = open_db(db, create=True)
    try:
        return _run_one(run, engine, only_round0, device)
    finally:
        engine.dispose()


def _run_one(run: Run, engine, only_round0: bool, device: str | None = None) -> str:
    from alwork.experiment import experiment_settings, init_experiment
    from alwork.names import runs_dir, runs_root
    from alwork.backends.plugins import make_backend
    from alwork.pool import run_round, status_table
    from alwork.pool.db import transaction
    from alwork.pool.plan import resolve_plan, whole_pool_plan
    from alwork.pool.store import pool_size_at
    from alwork.progress import StageProgress

    root = runs_root()
    remove_stale_temps(root, "_round0")  # a killed worker's half-copied shared round 0
    remove_stale_temps(runs_dir(run.name))
    t0 = time.perf_counter()
    with StageProgress() as progress:
        if _done_rounds(engine, run.name) is None:
            init_experiment(engine, run.name, run.settings, progress)
        # The experiment's stored config rules its rounds (and its round-0 sharing key): a
        # study begun before a default changed resumes as it was started.
        with transaction(engine, read_only=True) as s:
            run = replace(run, settings=experiment_settings(s, run.name))
        shown = _prefixed(progress, run.name)
        backend = make_backend(run.settings, runs_dir(run.name), progress=shown, device=device)
        _shared_round0(run, root)
        al = run.settings.al
        if run.full_pool:
            # The whole pool of round 1: after that round the 'pool' split is empty.
            with transaction(engine, read_only=True) as s:
                pool = pool_size_at(s, run.name, 1)
            plan = whole_pool_plan(pool, al.round_init())
        else:
            # Resolved once for all of the run's rounds; the run's rule is the one its
            # name says, and its labels come from the oracle (label_source None): a
            # study's rounds run unattended.
            plan = resolve_plan(replace(al.round_plan(run.settings.cost), strategy=run.strategy,
                                        label_source=None))
        with transaction(engine, read_only=True) as s:
            table = status_table(s, run.name)
        if table.empty or table["status"].iloc[0] != "done":
            # round 0, or the rest of it
            run_round(engine, run.name, backend, _eval_plan(plan, run, 0), progress=shown)
        _publish_round0(run, root)
        while not only_round0 and (done := _done_rounds(engine, run.name) or 0) < run.rounds:
            run_round(engine, run.name, backend, _eval_plan(plan, run, done + 1), progress=shown)
    with transaction(engine, read_only=True) as s:
        table = status_table(s, run.name, metrics={"f1@0.5": "f1@0.5"})  # the stored name
    last = table.iloc[-1]
    f1 = last.get("test_urban f1@0.5", float("nan"))
    return (f"{run.name}: {int(last['round'])} rounds, {int(last['frames'])} frames labeled, "
            f"urban F1@0.5 {f1:.3f} ({time.perf_counter() - t0:.0f} s)")


def _eval_plan(plan, run: Run, round_index: int):
    """``plan`` with the test splits round ``round_index`` evaluates: all after round 0
    and the last round, else ``run.eval_every_round``."""
    if run.eval_every_round is None or round_index in (0, run.rounds):
        return replace(plan, eval_splits=None)
    return replace(plan, eval_splits=tuple(run.eval_every_round))


def _prefixed(progress, name: str):
    return lambda stage, total: progress(f"{name} {stage}", total)


def run_study(path: str | Path, db: str | None = None, workers: int | None = None,
              device: str | None = None, executor: str | Executor = "local",
              address: str | None = None, backend: str | None = None) -> tuple[StudyConfig, list[str]]:
    """Run (or resume) every experiment of the study; returns the study config and summaries.
    ``device`` (``--device``) overrides the config's ``[runtime] device`` for every run;
    ``backend`` (``--backend``) its ``[backend] factory``, stored with each experiment;
    ``executor`` and ``address`` as for :func:`run_study_config`."""
    from alwork.backends.plugins import with_backend

    study, base = load_study(path)
    base = with_backend(base, backend)
    return study, run_study_config(study, base, db, workers, device, executor, address)


def run_study_config(study: StudyConfig, base: Settings, db: str | None = None,
                     workers: int | None = None, device: str | None = None,
                     executor: str | Executor = "local", address: str | None = None) -> list[str]:
    """:func:`run_study` for a study already read; returns the runs' summaries.

    ``executor``: 'local' (spawned processes here), 'ray' (Ray tasks; ``address`` a
    cluster's, None a local Ray) or an :class:`alwork.study.executor.Executor`. At most
    ``workers`` runs go at once with either.
    """
    from alwork.study.executor import get_executor

    runs = plan_runs(study, base)
    workers = workers or study.workers
    dispatch = get_executor(executor, address)  # no Ray installed: one line, nothing written
    from alwork.pool import open_db

    # Create the schema once, before workers race to; no connection may stay open across
    # the workers' start (SQLite forbids carrying one into a child process).
    open_db(db, create=True).dispose()
    lines: list[str] = []
    # Phase 1 trains each seed's round-0 (highway) detector once; in phase 2 every run of
    # that seed starts from a copy of it.
    leaders = [next(r for r in runs if r.seed == seed) for seed in dict.fromkeys(r.seed for r in runs)]
    with dispatch:
        for batch, only_round0 in ((leaders, True), (longest_first(runs), False)):
            results = dispatch.run_batch(batch, db, min(workers, len(batch)), only_round0, device, run_one)
            if not only_round0:
                lines += results
                for line in results:
                    print(line, file=sys.stderr, flush=True)
    return sorted(lines)


def mi_before_adaptation(run: Run, db: str | None, device: str | None = None) -> pd.DataFrame:
    """Frame MI of the highway test set and the urban pool under the round-0 (highway)
    model: the domain shift the epistemic score should see."""
    import pandas as pd
    from sqlalchemy import select

    from alwork.names import runs_dir
    from alwork.backends.plugins import make_backend
    from alwork.pool import get_experiment, open_db, transaction
    from alwork.pool.schema import Frame
    from alwork.pool.store import FrameRef, get_round, in_pool_at

    engine = open_db(db)
    with transaction(engine, read_only=True) as s:
        exp = get_experiment(s, run.name)
        rows = s.execute(
            select(Frame).where(Frame.experiment_id == exp.id, (Frame.split == "test_highway") | in_pool_at(1))
            .order_by(Frame.id)
        ).scalars().all()
        refs = [FrameRef.from_row(r) for r in rows]
        round0 = Path(get_round(s, exp, 0).checkpoint_path)
    engine.dispose()
    backend = make_backend(run.settings, runs_dir(run.name), device=device)
    # A plug-in's model may give neither score: the column is then NaN.
    scores = backend.score(round0, refs).reindex(columns=["frame_id", "mi", "tv"])
    by_id = {r.id: r for r in refs}
    return pd.DataFrame({
        "seed": run.seed,
        "split": [by_id[i].key.split("/")[0] for i in scores["frame_id"]],
        "frame_key": [by_id[i].key for i in scores["frame_id"]],
        "mi": scores["mi"],
        "tv": scores["tv"],
    })


def write_mi_before(study: StudyConfig, runs: list[Run], db: str | None, out_dir: Path,
                    device: str | None = None) -> Path:
    """``out_dir/mi_before.csv`` for every seed (computed once; kept across resumes)."""
    import pandas as pd

    path = out_dir / "mi_before.csv"
    if path.exists():
        return path
    leaders = {r.seed: r for r in reversed(runs)}
    table = pd.concat([mi_before_adaptation(r, db, device) for r in leaders.values()])
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(path, table.to_csv(index=False))
    return path
