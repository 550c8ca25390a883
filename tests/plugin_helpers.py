"""Helpers of the plug-in tests: a tiny experiment config (rendered by ``tiny.tiny_toml``), a
package registered by entry point without installing it, and the CLI run in this process."""

from __future__ import annotations

from pathlib import Path

from alwork.cli import main
from tiny import tiny_toml

# A sim experiment of 3 labeled, 6 pool and 2 + 2 test frames (simulated in < 1 s), for
# the plug-in backends (so no [model] or [train] of the detector).
PLUGIN_EXPERIMENT = {
    "seed": 3,
    "sim": {"lidar": {"max_range": 24.0, "azimuth_resolution_deg": 0.8}},
    "data": {"root": "{root}/data", "labeled_highway": 3, "pool_urban": 6, "test_highway": 2, "test_urban": 2},
    "al": {"strategy": "random", "batch_frames": 2},
}


def tiny_config(tmp_path: Path, extra: str = "") -> Path:
    """``tmp_path/tiny.toml``: :data:`PLUGIN_EXPERIMENT`, then the raw TOML ``extra``
    (sections it lacks: ``[backend]``, ``[study]``)."""
    path = tmp_path / "tiny.toml"
    path.write_text(tiny_toml(PLUGIN_EXPERIMENT, tmp_path) + extra)
    return path


def register(site: Path, dist: str, entry_points: dict[str, dict[str, str]]) -> None:
    """Write ``site/<dist>-0.1.dist-info`` declaring ``entry_points`` (group -> name ->
    value): what pip writes for an installed package, so that ``importlib.metadata``
    finds the entry points once ``site`` is on ``sys.path``."""
    info = site / f"{dist}-0.1.dist-info"
    info.mkdir(parents=True, exist_ok=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.1\n")
    lines = []
    for group, entries in entry_points.items():
        lines.append(f"[{group}]")
        lines += [f"{name} = {value}" for name, value in entries.items()]
    (info / "entry_points.txt").write_text("\n".join(lines) + "\n")


def cli(*args: str) -> int:
    return main([str(a) for a in args])
