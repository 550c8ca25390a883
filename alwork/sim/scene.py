"""Domains of the synthetic world and the scene sampler that dispatches on them.

A domain is a config dataclass (a TOML section ``[sim.highway]`` or ``[sim.urban]``)
whose every number is a field with a default; ``sample_scene`` turns one config and one
generator into a :class:`~alwork.sim.objects.Scene`.
"""

from __future__ import annotations

from typing import Any, Union

import numpy as np

from alwork.config.load import from_dict
from alwork.errors import ConfigError
from alwork.sim.highway import HighwayConfig, sample_highway
from alwork.sim.objects import Scene
from alwork.sim.urban import UrbanConfig, sample_urban

DomainConfig = Union[HighwayConfig, UrbanConfig]

DOMAINS: dict[str, type] = {"highway": HighwayConfig, "urban": UrbanConfig}

DEFAULT_GROUND_Z = -1.73
"""Ground height in the sensor frame for the KITTI mount (docs/conventions.md section 1)."""


def domain_config(name: str, overrides: dict[str, Any] | None = None) -> DomainConfig:
    """The config of domain ``name`` with ``overrides`` (a TOML table) applied.

    Unknown domain names and unknown keys raise :class:`ConfigError`.
    """
    if name not in DOMAINS:
        known = ", ".join(sorted(DOMAINS))
        raise ConfigError(f"sim.domain: unknown domain {name!r} (known: {known})")
    return from_dict(DOMAINS[name], dict(overrides or {}), where=f"sim.{name}")


def sample_scene(cfg: DomainConfig, rng: np.random.Generator,
                 ground_z: float = DEFAULT_GROUND_Z) -> Scene:
    """One scene of the domain ``cfg`` belongs to, drawn with ``rng``."""
    if isinstance(cfg, HighwayConfig):
        return sample_highway(cfg, rng, ground_z)
    if isinstance(cfg, UrbanConfig):
        return sample_urban(cfg, rng, ground_z)
    raise ConfigError(f"sim: {type(cfg).__name__} is not a domain config "
                      f"(known: {', '.join(sorted(DOMAINS))})")
