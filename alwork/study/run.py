"""``alwork study``: strategies x seeds x rounds, each (strategy, seed) its own experiment.

A study config is an experiment config plus a ``[study]`` section. Every run is an
experiment named ``<study>-<strategy>-s<seed>`` in the database; a full-pool reference
``<study>-full-s<seed>`` labels the whole pool in one round, giving the curves a ceiling.
Runs of one seed share their simulated data and their round-0 model (same frames, same
training seed), so the initial highway detector is trained once per seed. The study is
resumable: a finished run is skipped, an interrupted one resumes where its database
says it stopped; ``workers`` > 1 runs experiments in parallel processes, one torch
thread each, or as Ray tasks on this machine or a cluster (:mod:`alwork.study.executor`).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

from alwork.config.load import check_range, from_dict, load_toml
from alwork.errors import AlworkError, ConfigError
from alwork.uncertainty.estimators import model_config
from alwork.fileio import atomic_path, atomic_write, remove_stale_temps
from alwork.names import STUDY_MAX, check_name
from alwork.config.settings import Settings, settings_from_dict
from alwork.study.roles import FULL, check_design, seeds_of
from alwork.model.train import model_dict

if TYPE_CHECKING:  # pandas loads in the functions that need it, not with the CLI
    import pandas as pd

    from alwork.study.executor import Executor



@dataclass(frozen=True)
class StudyConfig:
    """The ``[study]`` section."""

    name: str = "study"
    strategies: tuple[str, ...] = ("random", "mi")
    seeds: tuple[int, ...] = (0,)
    rounds: int = 3
    workers: int = 1
    full_reference: bool = True
    out: str = "reports"  # the report goes to out/<name>/
    # The A/A control: random a second time with another selection seed ('random_aa').
    aa_control: bool = False
    # Rounds random runs, so that its need for labels is measured, not censored (0: twice
    # ``rounds``). Other strategies are compared with it over their common rounds.
    random_rounds: int = 0
    # Test splits evaluated after every round; every other test split (highway
    # forgetting) only after round 0 and a run's last round.
    eval_every_round: tuple[str, ...] = ("test_urban",)
    # Pre-registered rules (1 to 3 of the strategies, chosen before the run): they and the
    # baselines they are compared with run on every seed, the other rules (exploratory)
    # on exploratory_seeds (alwork.study.roles). (): none pre-registered.
    primary: tuple[str, ...] = ()
    exploratory_seeds: tuple[int, ...] = ()  # a subset of seeds; (): every seed
    # The full-pool reference costs most on a large pool: it may run on fewer seeds (a
    # subset of seeds; (): every seed). A seed without it is held to the mean ceiling of
    # the others (alwork.study.budget).
    full_pool_seeds: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        # The name becomes experiment names and folder names: keep it to one path part.
        check_name(self.name, "study.name", STUDY_MAX)
        for key, one in (("strategies", "strategy"), ("seeds", "seed")):
            values = getattr(self, key)
            if not values:
                raise ConfigError(f"study.{key}: must list at least one {one}, got []")
            repeated = sorted({v for v in values if values.count(v) > 1}, key=str)
            if repeated:
                raise ConfigError(f"study.{key}: {repeated[0]!r} is listed twice")
        check_range("study", self, "rounds", 1)
        check_range("study", self, "workers", 1)
        check_range("study", self, "random_rounds", 0)
        if 0 < self.random_rounds < self.rounds:
            raise ConfigError(
                f"study.random_rounds: must be 0 (twice rounds) or >= rounds ({self.rounds}), "
                f"got {self.random_rounds}"
            )
        if "random_aa" in self.strategies and self.aa_control:
            raise ConfigError("study.strategies: list 'random_aa' or set aa_control = true, not both")
        if not self.out:
            raise ConfigError("study.out: must name a folder, got ''")
        check_design(self)


@dataclass(frozen=True)
class Run:
    """One experiment of the study."""

    name: str
    strategy: str
    seed: int
    rounds: int
    settings: Settings = field(compare=False)
    eval_every_round: tuple[str, ...] | None = None  # None: every test split, every round


def strategies_of(study: StudyConfig) -> tuple[str, ...]:
    """The study's strategies, the A/A control included when asked for."""
    return (*study.strategies, *(("random_aa",) if study.aa_control else ()))


def rounds_of(study: StudyConfig, strategy: str) -> int:
    """AL rounds (after round 0) a strategy's runs take."""
    if strategy == FULL:
        return 1
    if strategy == "random":
        return study.random_rounds or 2 * study.rounds
    return study.rounds


def load_study(path: str | Path) -> tuple[StudyConfig, Settings]:
    data = load_toml(path)
    study = from_dict(StudyConfig, data.pop("study", {}), f"{path}: study")
    data.pop("tracking", None)  # where runs are mirrored (alwork.study.tracking), not what they compute
    return study, settings_from_dict(data, str(path))


def plan_runs(study: StudyConfig, base: Settings) -> list[Run]:
    """The study's experiments; data of one seed shared under ``data.root/<study>-s<seed>``."""
    from alwork.acquire.strategies import get_strategy

    for s in strategies_of(study):
        get_strategy(s)  # an unknown strategy fails before anything runs
    _check_pool_budget(study, base)
    runs = []
    for seed in study.seeds:
        data = replace(base.data, root=str(Path(base.data.root) / f"{study.name}-s{seed}"))
        for strategy in (*strategies_of(study), *((FULL,) if study.full_reference else ())):
            if seed not in seeds_of(study, strategy):
                continue
            al = replace(base.al, strategy=strategy)
            if strategy == FULL and al.epochs == 0:
                # Version 1's fixed steps: the ceiling gets as many as a whole strategy run.
                # (With epochs > 0 it is trained by the same rule as every round.)
                al = replace(al, finetune_steps=al.finetune_steps * study.rounds)
            settings = replace(base, seed=seed, data=data, al=al)
            runs.append(Run(f"{study.name}-{strategy}-s{seed}", strategy, seed,
                            rounds_of(study, strategy), settings, study.eval_every_round))
    return runs


def _check_pool_budget(study: StudyConfig, base: Settings) -> None:
    """Refuse, before anything runs, a study whose longest run would empty a simulated pool
    before its last round (a frame budget only; box budgets depend on the frames)."""
    if base.data.source != "sim" or base.al.batch_boxes > 0 or base.al.batch_hours > 0:
        return
    pool = base.data.urban_pool_frames() + base.data.pool_highway  # drives: pool_drives x frames_per_drive
    longest = max(rounds_of(study, s) for s in strategies_of(study))
    if longest * base.al.batch_frames > pool:
        raise ConfigError(
            f"study: {longest} rounds of {base.al.batch_frames} frames need "
            f"{longest * base.al.batch_frames} pool frames and data.pool_urban + pool_highway "
            f"is {pool}; lower study.random_rounds / rounds or al.batch_frames"
        )


def expected_steps(run: Run) -> int:
    """Optimiser steps ``run`` takes after round 0 with a frame budget (a box budget's
    frames are not known before: one frame per box then, an upper bound), from the
    ``[al]`` rule; the full-pool reference labels the whole pool in its one round."""
    s = run.settings
    per_round = s.al.batch_frames if s.al.batch_boxes == 0 else s.al.batch_boxes
    pool = s.data.urban_pool_frames() + s.data.pool_highway
    n_init, batch = s.data.labeled_highway, s.train.batch_size
    if run.strategy == FULL:
        return s.al.round_steps(pool, n_init, batch)
    return sum(s.al.round_steps(min(r * per_round, pool), n_init, batch) for r in range(1, run.rounds + 1))


def _longest_first(runs: list[Run]) -> list[Run]:
    """``runs`` by expected training steps, most first (stable): with fewer workers than
    runs, a long run started last would leave the other workers idle at the end."""
    return sorted(runs, key=lambda r: -expected_steps(r))


def _done_rounds(engine, name: str) -> int | None:
    """Finished rounds after round 0, or None when the experiment does not exist yet."""
    from alwork.pool import status_table

    try:
        table = status_table(engine, name)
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
    digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]
    return runs_dir / run.name / "round_000.pt", runs_dir / f"_round0-s{run.seed}-{digest}.pt"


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
        _copy_atomically(shared, own)


def _publish_round0(run: Run, runs_dir: Path) -> None:
    own, shared = _round0_paths(run, runs_dir)
    if own.exists() and not shared.exists():
        _copy_atomically(own, shared)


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
    from alwork.pool import Budget, RoundPlan, run_round, status_table
    from alwork.pool.db import transaction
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
        run = replace(run, settings=experiment_settings(engine, run.name))
        shown = _prefixed(progress, run.name)
        backend = make_backend(run.settings, runs_dir(run.name), progress=shown, device=device)
        _shared_round0(run, root)
        al = run.settings.al
        if run.strategy == FULL:
            # The whole pool of round 1: after that round the 'pool' split is empty.
            with transaction(engine, read_only=True) as s:
                pool = pool_size_at(s, run.name, 1)
            plan = RoundPlan(strategy="random", budget=Budget("frames", pool), init=al.round_init())
        else:
            plan = RoundPlan(strategy=run.strategy, budget=al.budget(run.settings.cost), init=al.round_init(),
                             strategy_options=al.round_options())
        table = status_table(engine, run.name)
        if table.empty or table["status"].iloc[0] != "done":
            # round 0, or the rest of it
            run_round(engine, run.name, backend, _eval_plan(plan, run, 0), progress=shown)
        _publish_round0(run, root)
        while not only_round0 and (done := _done_rounds(engine, run.name) or 0) < run.rounds:
            run_round(engine, run.name, backend, _eval_plan(plan, run, done + 1), progress=shown)
    table = status_table(engine, run.name, metrics={"f1@0.5": "f1@0.5"})  # the stored name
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
        for batch, only_round0 in ((leaders, True), (_longest_first(runs), False)):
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
