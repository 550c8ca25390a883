"""A study's design, read without torch: the ``[study]`` section, the runs it plans and
the training steps each will take.

A study config is an experiment config plus a ``[study]`` section. Every run is an
experiment named ``<study>-<strategy>-s<seed>`` in the database; a full-pool reference
``<study>-full-s<seed>`` labels the whole pool in one round, giving the curves a ceiling.
Runs of one seed share their simulated data (``data.root/<study>-s<seed>``). What runs
them is :mod:`alwork.study.run`; the reading side (the report, the planner) needs only
this module and :mod:`alwork.study.roles`, so it loads without torch.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

from alwork.config.load import check_range, from_dict, load_toml
from alwork.errors import ConfigError
from alwork.names import STUDY_MAX, check_name
from alwork.study.roles import FULL, check_design, seeds_of

if TYPE_CHECKING:  # the settings load the model's configs, and with them torch
    from alwork.config.settings import Settings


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
    """One experiment of the study. ``strategy`` is its rule's name, :data:`FULL` for the
    full-pool reference (``full_pool``), whose one round labels the whole pool."""

    name: str
    strategy: str
    seed: int
    rounds: int
    settings: Settings = field(compare=False)
    eval_every_round: tuple[str, ...] | None = None  # None: every test split, every round

    @property
    def full_pool(self) -> bool:
        """Whether this is the full-pool reference rather than a selection rule's run."""
        return self.strategy == FULL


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
    """The ``[study]`` section of the file at ``path`` (its strategies' names included,
    :func:`alwork.study.roles.check_design`) and its experiment part, both checked."""
    from alwork.config.settings import settings_from_dict

    data = load_toml(path)
    study = from_dict(StudyConfig, data.pop("study", {}), f"{path}: study")
    data.pop("tracking", None)  # where runs are mirrored (alwork.study.tracking), not what they compute
    return study, settings_from_dict(data, str(path))


def plan_runs(study: StudyConfig, base: Settings) -> list[Run]:
    """The study's experiments; data of one seed shared under ``data.root/<study>-s<seed>``."""
    _check_pool_budget(study, base)
    runs = []
    for seed in study.seeds:
        data = replace(base.data, root=str(Path(base.data.root) / f"{study.name}-s{seed}"))
        for strategy in (*strategies_of(study), *((FULL,) if study.full_reference else ())):
            if seed not in seeds_of(study, strategy):
                continue
            al = replace(base.al, strategy=strategy)
            if strategy == FULL and al.epochs == 0:
                # Fixed steps per round (epochs = 0): the ceiling gets as many as a whole
                # strategy run. (With epochs > 0 it is trained by the same rule as every round.)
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
    ``[al]`` rule; the full-pool reference labels the whole pool in its one round. A deep
    ensemble trains each of its members for those steps."""
    s = run.settings
    per_round = s.al.batch_frames if s.al.batch_boxes == 0 else s.al.batch_boxes
    pool = s.data.urban_pool_frames() + s.data.pool_highway
    n_init, batch = s.data.labeled_highway, s.train.batch_size
    if run.full_pool:
        return s.al.round_steps(pool, n_init, batch) * s.uncertainty.n_members
    steps = sum(s.al.round_steps(min(r * per_round, pool), n_init, batch) for r in range(1, run.rounds + 1))
    return steps * s.uncertainty.n_members


def longest_first(runs: list[Run]) -> list[Run]:
    """``runs`` by expected training steps, most first (stable): with fewer workers than
    runs, a long run started last would leave the other workers idle at the end."""
    return sorted(runs, key=lambda r: -expected_steps(r))
