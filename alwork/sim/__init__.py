"""The synthetic LiDAR world: scene samplers per domain, a ray-casting sensor, frames
with per-object ground truth, and a writer for KITTI-layout data sets.

Typical use::

    from alwork.sim import LidarConfig, domain_config, simulate_frame, write_dataset

    cfg = domain_config("urban", {"pedestrians": [5, 20]})
    frame = simulate_frame(cfg, LidarConfig(), seed=7, index=0)
    write_dataset("data/urban", "urban", frames=100, seed=7, domain_cfg=cfg)
"""

from alwork.sim.classes import CLASS_SIZES, LABELED_CLASSES, MATERIALS, VEHICLE_CLASSES
from alwork.sim.highway import HighwayConfig
from alwork.sim.objects import Scene
from alwork.sim.scene import DOMAINS, domain_config, sample_scene
from alwork.sim.sensor import LidarConfig, Trace, trace
from alwork.sim.urban import UrbanConfig
from alwork.sim.world import SimFrame, render, simulate_frame
from alwork.sim.writer import write_dataset

__all__ = [
    "CLASS_SIZES",
    "DOMAINS",
    "HighwayConfig",
    "LABELED_CLASSES",
    "LidarConfig",
    "MATERIALS",
    "Scene",
    "SimFrame",
    "Trace",
    "UrbanConfig",
    "VEHICLE_CLASSES",
    "domain_config",
    "render",
    "sample_scene",
    "simulate_frame",
    "trace",
    "write_dataset",
]
