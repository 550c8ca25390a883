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

A missing section keeps its defaults; an unknown section or key is refused by name.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from alwork.bev import BevGrid
from alwork.config import from_dict, load_toml
from alwork.model import ModelConfig
from alwork.samples import LabelRules
from alwork.scoring import ScoringConfig
from alwork.sim import HighwayConfig, LidarConfig, UrbanConfig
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


@dataclass(frozen=True)
class ALSettings:
    """One acquisition round: strategy, budget (frames or boxes), retraining."""

    strategy: str = "mi"
    batch_frames: int = 20
    batch_boxes: int = 0  # > 0: budget in labeled boxes instead of frames
    rounds: int = 4
    finetune: bool = True  # fine-tune from the last round; False: retrain from scratch
    finetune_steps: int = 300
    finetune_lr: float = 5e-4
    label_source: Literal["oracle", "people"] = "oracle"
    strategy_options: dict[str, Any] = field(default_factory=dict)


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


def settings_from_dict(data: dict[str, Any], where: str = "config") -> Settings:
    """Build :class:`Settings`, refusing unknown keys with their dotted path."""
    return from_dict(Settings, data, where)


def load_settings(path: str | Path | None) -> Settings:
    """Read a config file (``None``: all defaults)."""
    if path is None:
        return Settings()
    return settings_from_dict(load_toml(path), str(path))
