"""From a data-set frame to what the detector consumes: a BEV tensor and its vehicle boxes.

The same rules decide which boxes are training targets and which are evaluation ground
truth, so that training and evaluation can never disagree about what a vehicle is:

- vehicles are ``Car``, ``Van``, ``Truck`` (docs/conventions.md section 5);
- a vehicle whose centre lies outside the BEV grid, or that holds fewer than
  ``min_points`` LiDAR points, is *ignored*: not a target, and in evaluation neither a
  miss nor a false positive when detected (KITTI handles its hard cases the same way);
- ``DontCare`` regions have no 3D extent in KITTI (their 3D fields are placeholders), so
  they are kept as image rectangles (``dontcare_bbox``) with the frame's calibration;
  evaluation ignores unmatched detections whose image box falls mostly inside one
  (``alwork.eval.run``). Other classes are background.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from alwork.data.bev import BevGrid, encode_bev
from alwork.config.load import check_range
from alwork.data.dataset import KittiDataset
from alwork.errors import ConfigError
from alwork.geometry import points_in_boxes

VEHICLE_CLASSES = ("Car", "Van", "Truck")


@dataclass(frozen=True)
class LabelRules:
    """Which labeled boxes count (see module docstring)."""

    vehicle_classes: tuple[str, ...] = VEHICLE_CLASSES
    min_points: int = 5
    # LiDAR returns lie on the surface, and range noise puts about half of them just
    # outside a tight box: count points in the box grown by this margin on every side.
    count_margin: float = 0.2
    camera_fov_only: bool = False

    def __post_init__(self) -> None:
        if not self.vehicle_classes:
            raise ConfigError("labels.vehicle_classes: must list at least one class, got []")
        check_range("labels", self, "min_points", 0)
        check_range("labels", self, "count_margin", 0)


@dataclass
class Sample:
    """One frame ready for the detector.

    ``bev`` float32 ``[C, H, W]``; ``boxes`` float32 ``[G, 7]`` (metres, LiDAR frame), all
    vehicles plus DontCare regions; ``ignore`` bool ``[G]``: True where a box is neither a
    target nor a scored ground truth; ``num_points`` int ``[G]``.
    """

    frame_id: str
    bev: np.ndarray
    boxes: np.ndarray
    ignore: np.ndarray
    num_points: np.ndarray
    dontcare_bbox: np.ndarray | None = None
    calib: object | None = None

    @property
    def targets(self) -> np.ndarray:
        """``[T, 7]`` the boxes the detector should learn and find."""
        return self.boxes[~self.ignore]


def inside_grid(boxes: np.ndarray, grid: BevGrid) -> np.ndarray:
    """``[K] bool``: the box centre lies inside the grid's x and y ranges."""
    x, y = boxes[:, 0], boxes[:, 1]
    return (
        (x >= grid.x_range[0]) & (x < grid.x_range[1]) & (y >= grid.y_range[0]) & (y < grid.y_range[1])
    )


def make_sample(
    points: np.ndarray,
    boxes: np.ndarray,
    names: list[str],
    grid: BevGrid,
    rules: LabelRules,
    frame_id: str = "",
    in_fov: np.ndarray | None = None,
    dontcare_bbox: np.ndarray | None = None,
    calib: object | None = None,
) -> Sample:
    """Encode one frame. ``points [P,4]``, ``boxes [K,7]``, ``names`` K class names."""
    names_arr = np.asarray(names, dtype=object)
    is_vehicle = np.isin(names_arr, rules.vehicle_classes) if len(names) else np.zeros(0, bool)
    keep = is_vehicle
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 7)[keep]
    if len(boxes):
        grown = boxes.copy()
        grown[:, 3:6] += 2.0 * rules.count_margin
        counts = points_in_boxes(points[:, :3], grown).sum(axis=0).astype(np.int64)
    else:
        counts = np.zeros(0, np.int64)
    ignore = (counts < rules.min_points) | ~inside_grid(boxes, grid)
    if rules.camera_fov_only and in_fov is not None:
        ignore |= ~np.asarray(in_fov, bool)[keep]
    return Sample(
        frame_id=frame_id,
        bev=encode_bev(points, grid),
        boxes=boxes,
        ignore=ignore,
        num_points=counts,
        dontcare_bbox=dontcare_bbox,
        calib=calib,
    )


def load_sample(dataset: KittiDataset, frame_id: str, grid: BevGrid, rules: LabelRules,
                label_path: str | None = None) -> Sample:
    """Read and encode one frame of a KITTI-layout data set; its labels from
    ``label_path`` where given (people's labels as the pool stores them), else from the
    data set's own ``label_2`` file."""
    from alwork.data.kitti import in_camera_fov, read_labels

    points = dataset.points(frame_id)
    calib = dataset.calib(frame_id)
    if label_path is None:
        boxes, names, extras = dataset.labels(frame_id)
    else:
        boxes, names, extras = read_labels(label_path, calib)
    in_fov = in_camera_fov(boxes, calib) if rules.camera_fov_only else None
    dontcare = np.asarray([n == "DontCare" for n in names], dtype=bool)
    bbox = np.asarray(extras.bbox, dtype=np.float64).reshape(-1, 4)[dontcare] if dontcare.any() else None
    return make_sample(points, boxes, names, grid, rules, frame_id, in_fov, bbox, calib)


def load_samples(
    dataset: KittiDataset,
    grid: BevGrid,
    rules: LabelRules,
    frame_ids: list[str] | None = None,
    progress=None,
) -> list[Sample]:
    """Encode many frames; ``progress(1)`` after each."""
    out = []
    for fid in dataset.frame_ids if frame_ids is None else frame_ids:
        out.append(load_sample(dataset, fid, grid, rules))
        if progress is not None:
            progress(1)
    return out
