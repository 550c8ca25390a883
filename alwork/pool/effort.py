"""How much annotation work pre-labels saved: each corrected box matched to a pre-label.

An annotator who opens a frame with the model's boxes drawn in (the pre-labels) either
leaves a box as it is (*kept*), drags it into place (*moved*), removes it (*deleted*) or
draws one the model missed (*added*). :func:`match_boxes` recovers those four counts from
the two box sets alone, one to one:

1. *kept*: a corrected box equal to a pre-label within :data:`KEPT_TOLERANCE` (1 cm in
   centre and size, 0.01 rad in heading), so the rounding of a labeling tool's export does
   not turn an untouched box into a moved one;
2. *moved*: of the rest, pairs with 3D IoU >= ``moved_iou`` (0.7, KITTI's car threshold),
   highest IoU first: the box is the model's, corrected;
3. *deleted*: pre-labels left over; *added*: corrected boxes left over. A box shifted so
   far that its IoU with every pre-label is below 0.7 was redrawn, and counts as one of
   each.

Boxes are LiDAR-frame ``[K, 7]`` (``x, y, z, l, w, h, yaw``; metres, radians).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

from alwork.acquire.cost import CostSettings

# Centre and size in metres, heading in radians.
KEPT_TOLERANCE = (0.01, 0.01, 0.01)
MOVED_IOU = 0.7


@dataclass(frozen=True)
class Effort:
    """The edits of one frame (or a sum of frames): counts of boxes."""

    kept: int = 0
    moved: int = 0
    deleted: int = 0
    added: int = 0

    @property
    def prelabels(self) -> int:
        return self.kept + self.moved + self.deleted

    @property
    def labels(self) -> int:
        return self.kept + self.moved + self.added

    def __add__(self, other: Effort) -> Effort:
        return Effort(self.kept + other.kept, self.moved + other.moved,
                      self.deleted + other.deleted, self.added + other.added)


def _same_box(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``[P, C] bool``: box pairs equal within :data:`KEPT_TOLERANCE`."""
    centre, size, angle = KEPT_TOLERANCE
    d = np.abs(a[:, None, :] - b[None, :, :])
    dyaw = np.abs((a[:, None, 6] - b[None, :, 6] + np.pi) % (2 * np.pi) - np.pi)
    return (d[..., :3] <= centre).all(-1) & (d[..., 3:6] <= size).all(-1) & (dyaw <= angle)


def match_boxes(prelabels: np.ndarray, corrected: np.ndarray, moved_iou: float = MOVED_IOU) -> Effort:
    """The :class:`Effort` that turns ``prelabels[P, 7]`` into ``corrected[C, 7]`` (module
    docstring); ties are broken by box order, so the counts are deterministic."""
    from alwork.geometry import iou_3d

    pre = np.asarray(prelabels, dtype=np.float64).reshape(-1, 7)
    cor = np.asarray(corrected, dtype=np.float64).reshape(-1, 7)
    free_p = np.ones(len(pre), dtype=bool)
    free_c = np.ones(len(cor), dtype=bool)
    kept = moved = 0
    if len(pre) and len(cor):
        same = _same_box(pre, cor)
        for i, j in zip(*np.nonzero(same)):
            if free_p[i] and free_c[j]:
                free_p[i] = free_c[j] = False
                kept += 1
        iou = iou_3d(pre, cor)
        iou[~free_p, :] = -1.0
        iou[:, ~free_c] = -1.0
        # Highest IoU first; a stable sort on the negated, flattened matrix keeps row-major
        # order among equal values.
        for flat in np.argsort(-iou, axis=None, kind="stable"):
            i, j = divmod(int(flat), len(cor))
            if iou[i, j] < moved_iou:
                break
            if free_p[i] and free_c[j]:
                free_p[i] = free_c[j] = False
                moved += 1
    return Effort(kept, moved, int(free_p.sum()), int(free_c.sum()))


EFFORT_COLUMNS = ("key", "rank", "prelabels", "labels", "kept", "moved", "deleted", "added")


def effort_table(rows: Sequence[Mapping[str, object]], cost: CostSettings | None = None) -> pd.DataFrame:
    """Per-frame rows (``key``, ``rank`` and an :class:`Effort`'s counts under ``effort``)
    as a table in rank order, with a last ``total`` row (``rank`` empty); with ``cost``, a
    column ``hours_saved`` (:meth:`alwork.acquire.cost.CostSettings.seconds_saved` / 3600)."""
    records = []
    total = Effort()
    for row in sorted(rows, key=lambda r: int(r["rank"])):  # type: ignore[call-overload]
        e: Effort = row["effort"]  # type: ignore[assignment]
        total = total + e
        records.append({"key": row["key"], "rank": int(row["rank"]), "prelabels": e.prelabels,  # type: ignore[call-overload]
                        "labels": e.labels, **asdict(e)})
    records.append({"key": "total", "rank": None, "prelabels": total.prelabels, "labels": total.labels,
                    **asdict(total)})
    df = pd.DataFrame(records, columns=list(EFFORT_COLUMNS))
    df["rank"] = df["rank"].astype("Int64")
    if cost is not None:
        df["hours_saved"] = [cost.seconds_saved(r.kept, r.moved, r.deleted, r.added) / 3600.0
                             for r in df.itertuples()]
    return df
