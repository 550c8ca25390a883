"""What labeling costs people, in seconds: the ``[cost]`` section and its arithmetic.

A frame costs ``seconds_per_frame`` to open and look over, plus per box either
``seconds_per_box`` to draw it from nothing or ``seconds_per_corrected_box`` to check a
pre-label and keep, move or delete it. The defaults, and where they come from:

- ``seconds_per_box = 90``: experienced annotators fit 20 to 40 3D cuboids an hour
  (90 to 180 s a box) in a published 3D annotation workflow guide (kvynlim.github.io,
  "3D Point Cloud Annotation Tools and Workflows", for airside vehicles, which it calls
  harder than cars); the fast end is taken for cars.
- ``seconds_per_corrected_box = 14``: pre-annotation by a 3D detector made point-cloud
  annotation 6.5 times faster in Zhang et al., *PALF* (arXiv:2304.08591, 2023);
  90 s / 6.5 = 13.8 s.
- ``seconds_per_frame = 30``: an assumption (loading the scan, a look round it, saving),
  not a published figure; set your own team's.

Measure your own team's times and put them in the config: every figure this module
reports is only as good as these three numbers.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from alwork.config.load import check_range
from alwork.errors import ConfigError
from alwork.acquire.budget import Budget


@dataclass(frozen=True)
class CostSettings:
    """Seconds of annotation work (module docstring)."""

    seconds_per_frame: float = 30.0
    seconds_per_box: float = 90.0
    seconds_per_corrected_box: float = 14.0

    def __post_init__(self) -> None:
        for name in ("seconds_per_frame", "seconds_per_box", "seconds_per_corrected_box"):
            check_range("cost", self, name, 0)

    def budget(self, hours: float) -> Budget:
        """A round budget of ``hours`` of labeling from nothing, priced by this model
        (whole seconds: ``alwork round --hours``)."""
        if not (isinstance(hours, (int, float)) and math.isfinite(hours) and hours > 0):
            raise ConfigError(f"--hours must be a positive number of hours, got {hours!r}")
        return Budget("seconds", max(1, round(hours * 3600)), self.seconds_per_frame, self.seconds_per_box)

    def frame_seconds(self, n_boxes: int) -> float:
        """Seconds to label a frame of ``n_boxes`` boxes from nothing."""
        return self.seconds_per_frame + self.seconds_per_box * n_boxes

    def corrected_seconds(self, kept: int, moved: int, deleted: int, added: int) -> float:
        """Seconds to correct a frame's pre-labels: every pre-label is checked (kept,
        moved or deleted) at ``seconds_per_corrected_box``, every added box drawn at
        ``seconds_per_box`` (the frame's own ``seconds_per_frame`` not included)."""
        return self.seconds_per_corrected_box * (kept + moved + deleted) + self.seconds_per_box * added

    def seconds_saved(self, kept: int, moved: int, deleted: int, added: int) -> float:
        """Seconds the pre-labels saved: drawing the final ``kept + moved + added`` boxes
        from nothing, less correcting them (may be negative: pre-labels that are mostly
        deleted cost more than they save)."""
        drawn = self.seconds_per_box * (kept + moved + added)
        return drawn - self.corrected_seconds(kept, moved, deleted, added)


def frames_within(n_boxes: Iterable[int], hours: float, cost: CostSettings) -> list[int]:
    """Positions of the frames (taken in rank order, ``n_boxes`` each) that ``hours`` of
    labeling from nothing buys: greedy, a frame that costs more than what is left is
    skipped, as a box budget skips one (``alwork.acquire.ranking.fill_budget``)."""
    if not hours > 0:
        raise ValueError(f"hours must be > 0, got {hours!r}")
    left = hours * 3600.0
    chosen = []
    for pos, n in enumerate(n_boxes):
        seconds = cost.frame_seconds(int(n))
        if seconds <= left:
            chosen.append(pos)
            left -= seconds
    return chosen


def round_budget(unit: str, amount: int, config: Mapping[str, Any] | None) -> Budget:
    """The budget a round stored (``rounds.budget_unit``, ``rounds.budget``); one in
    seconds is priced by the experiment's stored ``[cost]`` (``config``: the experiment's
    config as stored), so a resumed round selects as it was started."""
    if unit != "seconds":
        return Budget(unit, int(amount))  # type: ignore[arg-type]
    cost = stored_cost(config)
    return Budget("seconds", int(amount), cost.seconds_per_frame, cost.seconds_per_box)


def stored_cost(config: Any) -> CostSettings:
    """The ``[cost]`` of an experiment's stored config (a dict, or its JSON text); an
    experiment stored before ``[cost]`` existed has the defaults."""
    if isinstance(config, str):
        config = json.loads(config)
    section = config.get("cost") if isinstance(config, Mapping) else None
    return CostSettings(**dict(section or {}))
