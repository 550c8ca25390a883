"""Shared test fixtures."""

import os
from pathlib import Path

import pytest


@pytest.fixture
def kitti_dir() -> Path:
    """The three real KITTI frames (DESIGN.md section 6: ``shared/data/kitti/training``
    beside the repository, or ``ALWORK_KITTI_DIR``); the test is skipped without them."""
    env = os.environ.get("ALWORK_KITTI_DIR")
    path = Path(env) if env else Path(__file__).resolve().parents[2] / "shared/data/kitti/training"
    if not (path / "velodyne").is_dir():
        pytest.skip(f"real KITTI frames not found at {path}")
    return path
