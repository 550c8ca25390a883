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

A missing section keeps its defaults; an unknown section or key is refused by name.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from alwork.bev import BevGrid
from alwork.config import from_dict, load_toml
from alwork.model import ModelConfig
from alwork.samples import LabelRules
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


@dataclass
class Settings:
    """A complete experiment config (see module docstring)."""

    seed: int = 0
    grid: BevGrid = field(default_factory=BevGrid)
    sim: SimSettings = field(default_factory=SimSettings)
    labels: LabelRules = field(default_factory=LabelRules)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


def settings_from_dict(data: dict[str, Any], where: str = "config") -> Settings:
    """Build :class:`Settings`, refusing unknown keys with their dotted path."""
    return from_dict(Settings, data, where)


def load_settings(path: str | Path | None) -> Settings:
    """Read a config file (``None``: all defaults)."""
    if path is None:
        return Settings()
    return settings_from_dict(load_toml(path), str(path))
