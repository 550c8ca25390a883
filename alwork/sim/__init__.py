"""The synthetic LiDAR world: scene samplers per domain, a ray-casting sensor, frames
with per-object ground truth, and a writer for KITTI-layout data sets.

Typical use::

    from alwork.sim import LidarConfig, domain_config, simulate_frame, write_dataset

    cfg = domain_config("urban", {"pedestrians": [5, 20]})
    frame = simulate_frame(cfg, LidarConfig(), seed=7, index=0)
    write_dataset("data/urban", "urban", frames=100, seed=7, domain_cfg=cfg)

Drives (sequences from one persistent world each, scenario types mixed by shares)::

    from alwork.sim import drive_config, simulate_drive, write_drives

    dcfg = drive_config({"frames_per_drive": 20, "urban_shares": {"parking_lot": 1.0}})
    frames = list(simulate_drive(cfg, dcfg, LidarConfig(), seed=7, drive=0))
    write_drives("data/drives", "urban", drives=10, seed=7, domain_cfg=cfg, drive_cfg=dcfg)
"""

from alwork.sim.classes import CLASS_SIZES, LABELED_CLASSES, MATERIALS, VEHICLE_CLASSES
from alwork.sim.drive import DriveFrame, simulate_drive
from alwork.sim.drive_stats import DriveStats, dataset_drive_stats, drive_stats
from alwork.sim.highway import HighwayConfig
from alwork.sim.objects import Scene
from alwork.sim.scenarios import SCENARIOS, DriveConfig, drive_config, sample_scenario
from alwork.sim.scene import DOMAINS, domain_config, sample_scene
from alwork.sim.sensor import LidarConfig, Trace, trace
from alwork.sim.urban import UrbanConfig
from alwork.sim.world import SimFrame, render, simulate_frame
from alwork.sim.writer import write_dataset, write_drives

__all__ = [
    "CLASS_SIZES",
    "DOMAINS",
    "DriveConfig",
    "DriveFrame",
    "DriveStats",
    "HighwayConfig",
    "LABELED_CLASSES",
    "LidarConfig",
    "MATERIALS",
    "SCENARIOS",
    "Scene",
    "SimFrame",
    "Trace",
    "UrbanConfig",
    "VEHICLE_CLASSES",
    "dataset_drive_stats",
    "domain_config",
    "drive_config",
    "drive_stats",
    "render",
    "sample_scenario",
    "sample_scene",
    "simulate_drive",
    "simulate_frame",
    "trace",
    "write_dataset",
    "write_drives",
]
