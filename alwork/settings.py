"""The experiment config: one TOML file, one section per module, every key checked.

Sections and the dataclass that owns each::

    seed = 0                 # the experiment seed every random stream derives from
    [grid]                   # alwork.bev.BevGrid
    [sim.highway]            # alwork.sim.HighwayConfig
    [sim.urban]              # alwork.sim.UrbanConfig
    [sim.lidar]              # alwork.sim.LidarConfig
    [labels]                 # alwork.samples.LabelRules
    [model]                  # alwork.model.ModelConfig
    [train]                  # alwork.train.TrainConfig
    [scoring]                # alwork.scoring.ScoringConfig (MC samples, frame aggregation)
    [data]                   # DataSettings: which frames form the labeled set, pool, tests
    [al]                     # ALSettings: strategy, budget per round, rounds, retraining

A missing section keeps its defaults; an unknown section or key is refused by name, and
so is a value out of its range (each section's dataclass checks its own). Everything is
checked when the file is read, before any command simulates, trains or writes: an error
reads ``configs/x.toml: train.steps: must be >= 1, got -5``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from alwork.bev import BevGrid
from alwork.config import check_range, from_dict, load_toml
from alwork.errors import AlworkError, ConfigError
from alwork.model import ModelConfig, check_grid
from alwork.samples import LabelRules
from alwork.scoring import ScoringConfig
from alwork.sim import HighwayConfig, LidarConfig, UrbanConfig
from alwork.strategies import Budget
from alwork.train import TrainConfig


@dataclass
class SimSettings:
    """Simulator: the two domains and the sensor."""

    highway: HighwayConfig = field(default_factory=HighwayConfig)
    urban: UrbanConfig = field(default_factory=UrbanConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)

    def domain(self, name: str) -> HighwayConfig | UrbanConfig:
        from alwork.sim import domain_config

        domain_config(name, {})  # an unknown domain fails here, naming the known ones
        return getattr(self, name)


@dataclass(frozen=True)
class DataSettings:
    """Where an experiment's frames come from.

    ``source = "sim"``: simulated into ``root/<experiment>/<split>`` with seeds derived
    from the experiment seed: a highway initial labeled set (the detector "trained on
    highway scenes"), an urban pool (optionally mixed with highway frames), and highway and
    urban test sets. ``source = "kitti"``: the named KITTI-layout folders instead (any may
    be omitted except ``labeled`` and ``pool``).
    """

    source: Literal["sim", "kitti"] = "sim"
    root: str = "data/experiments"
    labeled_highway: int = 60
    pool_urban: int = 200
    pool_highway: int = 0
    test_highway: int = 40
    test_urban: int = 40
    kitti_labeled: str = ""
    kitti_pool: str = ""
    kitti_tests: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.root:
            raise ConfigError("data.root: must name a folder, got ''")
        for name in ("labeled_highway", "pool_urban", "pool_highway", "test_highway", "test_urban"):
            check_range("data", self, name, 0)
        if self.source == "sim":
            # Round 0 trains on the labeled set and every later round draws from the pool.
            check_range("data", self, "labeled_highway", 1)
            if self.pool_urban + self.pool_highway < 1:
                raise ConfigError(
                    "data.pool_urban: the pool is empty (pool_urban + pool_highway = 0); "
                    "give it at least one frame"
                )
        else:
            for name in ("kitti_labeled", "kitti_pool"):
                if not getattr(self, name):
                    raise ConfigError(f"data.{name}: source = 'kitti' needs this folder")
        for split, folder in self.kitti_tests.items():
            if not split or not folder:
                raise ConfigError(f"data.kitti_tests: needs a name and a folder per split, got {split!r} = {folder!r}")


@dataclass(frozen=True)
class ALSettings:
    """One acquisition round: strategy, budget (frames or boxes), retraining."""

    strategy: str = "mi"
    batch_frames: int = 20
    batch_boxes: int = 0  # > 0: budget in labeled boxes instead of frames
    # Read by nothing (a study's [study] rounds and `alwork run --rounds` decide), but kept:
    # the configs stored in existing databases carry it, and reading is strict.
    rounds: int = 4
    finetune: bool = True  # fine-tune from the last round; False: retrain from scratch
    finetune_steps: int = 300
    finetune_lr: float = 5e-4
    label_source: Literal["oracle", "people"] = "oracle"
    strategy_options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # The strategy's name and options are checked by check_strategy when a config
        # file is read, not here: a study stores its full-pool reference under the name
        # "full", which labels the whole pool and is no selection rule.
        if not self.strategy:
            raise ConfigError("al.strategy: must name a strategy, got ''")
        check_range("al", self, "batch_frames", 1)
        check_range("al", self, "batch_boxes", 0)
        check_range("al", self, "rounds", 1)
        check_range("al", self, "finetune_steps", 1)
        check_range("al", self, "finetune_lr", 0, lo_open=True)

    def budget(self) -> Budget:
        """The round budget: ``batch_boxes`` boxes when set (> 0), else ``batch_frames``."""
        if self.batch_boxes > 0:
            return Budget("boxes", self.batch_boxes)
        return Budget("frames", self.batch_frames)


@dataclass
class Settings:
    """A complete experiment config (see module docstring)."""

    seed: int = 0
    grid: BevGrid = field(default_factory=BevGrid)
    sim: SimSettings = field(default_factory=SimSettings)
    labels: LabelRules = field(default_factory=LabelRules)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    scoring: ScoringConfig = field(default_factory=ScoringConfig)
    data: DataSettings = field(default_factory=DataSettings)
    al: ALSettings = field(default_factory=ALSettings)

    def __post_init__(self) -> None:
        # Sections that must agree: a grid the backbone cannot tile would otherwise only
        # fail when the first detector is built, after the data are simulated.
        check_grid(self.model, self.grid)


def check_strategy(al: ALSettings) -> None:
    """Refuse an unknown ``al.strategy`` or an option it does not take (ConfigError)."""
    from alwork.strategies import check_options, get_strategy

    try:
        strategy = get_strategy(al.strategy)
    except AlworkError as exc:
        raise ConfigError(f"al.strategy: {exc}") from None
    try:
        check_options(strategy, al.strategy_options)
    except ConfigError as exc:
        raise ConfigError(f"al.strategy_options: {exc}") from None


def settings_from_dict(data: dict[str, Any], where: str = "config") -> Settings:
    """Build :class:`Settings`, refusing unknown keys and out-of-range values.

    ``where`` names the source (a file, ``"experiment e1"``); messages read
    ``where: section.key: why``.
    """
    return from_dict(Settings, data, f"{where}: ")


def load_settings(path: str | Path | None) -> Settings:
    """Read and check a config file (``None``: all defaults), strategy included."""
    if path is None:
        return Settings()
    settings = settings_from_dict(load_toml(path), str(path))
    try:
        check_strategy(settings.al)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return settings
