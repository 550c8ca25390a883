"""Shared test fixtures."""

import os
from pathlib import Path

import pytest

# pytester runs a throw-away pytest session in-process (test_kitti checks the CI rule of
# kitti_dir with it, far faster than a pytest subprocess).
pytest_plugins = ["pytester"]

# docs/conventions.md section 7: the frames live in the shared folder beside the repository, which
# CI provides on its fresh clone as ../shared.
DEFAULT_KITTI_DIR = Path(__file__).resolve().parents[2] / "shared/data/kitti/training"


@pytest.fixture
def kitti_dir() -> Path:
    """The three real KITTI frames (``ALWORK_KITTI_DIR``, else ``shared/data/kitti/training``
    beside the repository). Without them the test is skipped on a developer's machine but
    fails when ``CI`` is set: there the data is always present, so its absence means the
    KITTI tests would silently stop running."""
    env = os.environ.get("ALWORK_KITTI_DIR")
    path = Path(env) if env else DEFAULT_KITTI_DIR
    if not (path / "velodyne").is_dir():
        where = "ALWORK_KITTI_DIR" if env else "the shared folder beside the repository"
        message = f"real KITTI frames not found at {path} (from {where})"
        if os.environ.get("CI"):
            pytest.fail(f"{message}; CI is set, and CI must run the real-data tests", pytrace=False)
        pytest.skip(message)
    return path


@pytest.fixture(scope="session")
def finished_tiny_study(tmp_path_factory):
    """The tiny study of ``tests/test_study.py`` run once per session with one worker: the
    reference that the resumed, the parallel and the rerun studies are compared with."""
    from test_study import run_tiny_study

    return run_tiny_study(tmp_path_factory.mktemp("study"))
