"""A study's design: which rules are pre-registered (``[study] primary``), which are
exploratory, and the seeds each runs on.

The primary rules (one to three, chosen before the run) and the baselines they are
compared with (:data:`CONFIRMATORY_BASELINES`: random, its A/A control and the count
rule) run on every seed of ``[study] seeds``; every other rule is exploratory and runs on
``exploratory_seeds`` (a subset; empty: every seed). The full-pool reference may run on
fewer seeds (``full_pool_seeds``): a seed without it is held to the mean of the other
seeds' ceilings in the labels-saved table (:mod:`alwork.study.budget`), so its spread
enters the thresholds only through that mean.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from alwork.errors import AlworkError, ConfigError

if TYPE_CHECKING:
    from alwork.study.design import StudyConfig

FULL = "full"  # the strategy name of the full-pool reference run
COUNT_RULE = "count"  # the plain-counting baseline every primary is also compared with
CONFIRMATORY_BASELINES = ("random", "random_aa", COUNT_RULE)
MAX_PRIMARY = 3


def role_of(study: StudyConfig, strategy: str) -> str:
    """``'primary'``, ``'baseline'`` (random, the A/A control, count, the full-pool
    reference) or ``'exploratory'`` (every other rule)."""
    if strategy in study.primary:
        return "primary"
    if strategy in CONFIRMATORY_BASELINES or strategy == FULL:
        return "baseline"
    return "exploratory"


def seeds_of(study: StudyConfig, strategy: str) -> tuple[int, ...]:
    """The seeds ``strategy`` runs on: the full-pool reference on ``full_pool_seeds``,
    exploratory rules on ``exploratory_seeds`` (each empty: every seed)."""
    if strategy == FULL:
        return study.full_pool_seeds or study.seeds
    if role_of(study, strategy) == "exploratory":
        return study.exploratory_seeds or study.seeds
    return study.seeds


def _repeated(values: tuple) -> object | None:
    twice = sorted({v for v in values if values.count(v) > 1}, key=str)
    return twice[0] if twice else None


def _known(key: str, name: str) -> None:
    from alwork.acquire.strategies import get_strategy

    try:
        get_strategy(name)
    except AlworkError as exc:
        raise ConfigError(f"study.{key}: {exc}") from None


def check_design(study: StudyConfig) -> None:
    """Refuse (ConfigError) a strategy neither alwork nor a plug-in knows, a ``primary``
    list that is not 1 to 3 distinct rules of ``study.strategies`` (random and its A/A
    control are the baseline, never primary), and seed lists that repeat a seed or name
    one outside ``study.seeds``. Each name is looked up here once: a study that loaded
    runs only rules that exist."""
    for name in study.strategies:
        _known("strategies", name)
    if len(study.primary) > MAX_PRIMARY:
        raise ConfigError(f"study.primary: at most {MAX_PRIMARY} pre-registered rules, got {len(study.primary)}")
    for key in ("primary", "exploratory_seeds", "full_pool_seeds"):
        if (twice := _repeated(getattr(study, key))) is not None:
            raise ConfigError(f"study.{key}: {twice!r} is listed twice")
    for name in study.primary:
        if name in ("random", "random_aa"):
            raise ConfigError(f"study.primary: {name!r} is the baseline every rule is compared with")
        if name not in study.strategies:
            _known("primary", name)  # the strategies are known: only a name outside them can be unknown
            raise ConfigError(f"study.primary: {name!r} is not one of study.strategies "
                              f"({', '.join(study.strategies)})")
    for key in ("exploratory_seeds", "full_pool_seeds"):
        outside = [v for v in getattr(study, key) if v not in study.seeds]
        if outside:
            raise ConfigError(f"study.{key}: seed {outside[0]!r} is not in study.seeds "
                              f"({', '.join(map(str, study.seeds))})")
    if study.full_pool_seeds and not study.full_reference:
        raise ConfigError("study.full_pool_seeds: set, but full_reference is false")
