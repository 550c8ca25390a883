"""How much one round may label: a number of frames, boxes or seconds of annotation work.

The unit decides what a frame costs (:meth:`Budget.costs`): 1, its boxes, or the seconds
the cost model (``[cost]``, :mod:`alwork.acquire.cost`) gives it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from alwork.errors import ConfigError

BudgetUnit = Literal["frames", "boxes", "seconds"]


@dataclass(frozen=True)
class Budget:
    """How much one round may label: ``amount`` frames, boxes, or seconds of annotation
    work; a seconds budget carries the cost model that prices a frame (``[cost]``,
    :class:`alwork.acquire.cost.CostSettings`: ``seconds_per_frame``, ``seconds_per_box``)."""

    unit: BudgetUnit
    amount: int
    seconds_per_frame: float = 0.0
    seconds_per_box: float = 0.0

    def __post_init__(self) -> None:
        if self.unit not in ("frames", "boxes", "seconds"):
            raise ConfigError(f"budget unit must be 'frames', 'boxes' or 'seconds', got {self.unit!r}")
        if isinstance(self.amount, bool) or not isinstance(self.amount, (int, np.integer)) or self.amount < 1:
            raise ConfigError(f"budget must be a positive number of {self.unit}, got {self.amount!r}")
        if self.unit == "seconds" and self.seconds_per_frame + self.seconds_per_box <= 0:
            raise ConfigError("a budget in seconds needs a cost: seconds_per_frame or seconds_per_box > 0")

    def costs(self, n_boxes: np.ndarray) -> np.ndarray:
        """``[N]`` int64 what each frame of ``n_boxes[N]`` boxes costs this budget (boxes:
        its boxes; seconds: ``ceil(seconds_per_frame + seconds_per_box * n)``; frames:
        1), -1 where the box count is unknown (-1)."""
        n = np.asarray(n_boxes, dtype=np.int64)
        if self.unit == "frames":
            return np.ones_like(n)
        if self.unit == "boxes":
            return n
        seconds = np.ceil(self.seconds_per_frame + self.seconds_per_box * n.astype(np.float64))
        return np.where(n < 0, -1, seconds.astype(np.int64))

    def __str__(self) -> str:
        if self.unit == "seconds":
            return f"{self.amount / 3600:.2f} hours"
        return f"{self.amount} {self.unit}"
