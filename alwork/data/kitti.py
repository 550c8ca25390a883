"""KITTI object data: point clouds, labels and calibration, read and written.

Layout of a split folder: ``velodyne/NNNNNN.bin`` (float32 x, y, z, reflectance, little
endian), ``label_2/NNNNNN.txt`` (one object a line, 15 fields, 16 with a score) and
``calib/NNNNNN.txt`` (``P0..P3``, ``R0_rect``, ``Tr_velo_to_cam``, ``Tr_imu_to_velo``; read by
:mod:`alwork.data.calib`, whose names are re-exported here).

KITTI labels live in the rectified camera frame (x right, y down, z forward) with the box
location at the centre of its *bottom* face and dimensions ``h w l``. alwork's boxes live
in the LiDAR frame with ``z`` at the geometric centre (docs/conventions.md section 1). The conversion
treats the box's vertical axis as the rectified camera's y axis, which is how KITTI draws
its boxes:

- centre: ``location - (0, h/2, 0)`` in the rectified frame, mapped to the LiDAR frame.
- heading: the rectified heading ``(cos ry, 0, -sin ry)`` is mapped to the LiDAR frame and
  projected onto the LiDAR ground plane *along the box's vertical axis*. The reverse map
  projects along the same axis, so ``rotation_y -> yaw -> rotation_y`` is exact for any
  calibration (an orthogonal projection would lose ~1e-4 rad per trip on KITTI's slightly
  tilted calibrations). For an ideal calibration ``yaw = -rotation_y - pi/2``.

``DontCare`` lines are kept, with their names, but their 3D fields are KITTI's sentinels
(dimensions -1, location -1000, rotation_y -10), not geometry: :func:`read_labels` returns
an all-NaN box for them and :func:`write_labels` writes the sentinels back.

Every writer is atomic at file level: it writes a temporary file in the target folder and
renames it over the target, so a reader sees the old file or the new one, never half.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from alwork.data.calib import (
    KITTI_IMAGE_SIZE,
    Calib,
    as_calib,
    clip_to_image,
    default_calib,
    fmt_float,
    image_extent,
    in_camera_fov,
    project_to_image,
    read_calib,
    write_calib,
)
from alwork.errors import DataError
from alwork.data.kitti_text import DONTCARE, check_box_size, parse_label_text
from alwork.fileio import atomic_write, read_error
from alwork.geometry import wrap_angle

__all__ = [
    "DONTCARE", "KITTI_IMAGE_SIZE", "Calib", "LabelExtras", "check_box_size", "default_calib",
    "derive_extras", "in_camera_fov", "lidar_boxes_to_rect", "project_to_image", "read_calib",
    "read_labels", "read_points", "rect_boxes_to_lidar", "write_calib", "write_labels", "write_points",
]  # fmt: skip

PathLike = str | os.PathLike


_DONTCARE_3D = "-1 -1 -1 -1000 -1000 -1000 -10"  # h w l x y z rotation_y


# --------------------------------------------------------------------------- point clouds


def read_points(path: PathLike) -> np.ndarray:
    """Read a KITTI ``velodyne/*.bin`` -> ``[P, 4]`` float32 (x, y, z metres; reflectance).

    Raises :class:`DataError` naming the file when its size is not a whole number of
    16-byte points or a value is NaN or inf.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise DataError(f"{path}: point cloud file not found") from None
    except OSError as exc:
        raise read_error(exc, "a point cloud file", path) from None
    if path.is_dir():
        raise read_error(IsADirectoryError(), "a point cloud file", path)
    if size % 16:
        raise DataError(
            f"{path}: {size} bytes is not a whole number of 16-byte points "
            "(float32 x, y, z, reflectance)"
        )
    try:
        raw = np.fromfile(path, dtype="<f4")
    except OSError as exc:
        raise read_error(exc, "a point cloud file", path) from None
    points = raw.astype(np.float32, copy=False).reshape(-1, 4)
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise DataError(
            f"{path}: {int(bad.sum())} of {len(points)} points hold NaN or inf "
            f"(first: point {int(np.argmax(bad))})"
        )
    return points


def write_points(path: PathLike, points: np.ndarray) -> None:
    """Write ``points[P, 4]`` (x, y, z, reflectance) as KITTI float32 little endian (atomic)."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"points must be [P, 4], got shape {points.shape}")
    data = points.astype("<f4")
    if not np.isfinite(data).all():
        raise ValueError(f"{path}: refusing to write NaN or inf points")
    atomic_write(Path(path), data.tobytes())


# --------------------------------------------------------------------------- labels


@dataclass(eq=False)
class LabelExtras:
    """The 2D and bookkeeping fields of ``K`` label lines.

    ``truncated[K]`` in [0, 1] (-1 for DontCare), ``occluded[K]`` int (0 visible ..
    3 unknown, -1 for DontCare), ``alpha[K]`` observation angle in radians, ``bbox[K, 4]``
    image box ``left, top, right, bottom`` in pixels, ``score[K]`` for detections or None.
    """

    truncated: np.ndarray
    occluded: np.ndarray
    alpha: np.ndarray
    bbox: np.ndarray
    score: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.truncated = np.asarray(self.truncated, dtype=np.float64).reshape(-1)
        self.occluded = np.asarray(self.occluded, dtype=np.int64).reshape(-1)
        self.alpha = np.asarray(self.alpha, dtype=np.float64).reshape(-1)
        self.bbox = np.asarray(self.bbox, dtype=np.float64).reshape(-1, 4)
        if self.score is not None:
            self.score = np.asarray(self.score, dtype=np.float64).reshape(-1)
        sizes = {len(self.truncated), len(self.occluded), len(self.alpha), len(self.bbox)}
        if self.score is not None:
            sizes.add(len(self.score))
        if len(sizes) != 1:
            raise ValueError(f"LabelExtras fields disagree on the number of objects: {sizes}")

    def __len__(self) -> int:
        return len(self.truncated)

    def take(self, index: np.ndarray) -> LabelExtras:
        """The extras of the objects selected by ``index`` (a bool mask or integer indices)."""
        return LabelExtras(
            self.truncated[index], self.occluded[index], self.alpha[index], self.bbox[index],
            None if self.score is None else self.score[index],
        )  # fmt: skip


def rect_boxes_to_lidar(
    location: np.ndarray, hwl: np.ndarray, rotation_y: np.ndarray, calib: Calib
) -> np.ndarray:
    """KITTI 3D fields -> LiDAR boxes ``[K, 7]`` (geometric centre, yaw in [-pi, pi)).

    ``location[K, 3]``: bottom-face centre in the rectified camera frame, metres;
    ``hwl[K, 3]``: height, width, length in metres; ``rotation_y[K]``: radians about the
    camera's y axis. See the module docstring for how the heading is carried over.
    """
    location = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    hwl = np.asarray(hwl, dtype=np.float64).reshape(-1, 3)
    ry = np.asarray(rotation_y, dtype=np.float64).reshape(-1)
    centre_rect = location - np.stack([np.zeros_like(ry), hwl[:, 0] / 2, np.zeros_like(ry)], 1)
    centre = calib.rect_to_lidar(centre_rect)

    m = calib.lidar_to_rect_matrix
    heading_rect = np.stack([np.cos(ry), np.zeros_like(ry), -np.sin(ry)], axis=1)
    heading = np.linalg.solve(m, heading_rect.T).T
    vertical = np.linalg.solve(m, np.array([0.0, 1.0, 0.0]))  # the box's up/down axis
    heading = heading - (heading[:, 2] / vertical[2])[:, None] * vertical
    yaw = wrap_angle(np.arctan2(heading[:, 1], heading[:, 0]))
    return np.column_stack([centre, hwl[:, 2], hwl[:, 1], hwl[:, 0], yaw])


def lidar_boxes_to_rect(
    boxes: np.ndarray, calib: Calib
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """LiDAR boxes ``[K, 7]`` -> ``(location[K, 3], hwl[K, 3], rotation_y[K])``, the inverse
    of :func:`rect_boxes_to_lidar`; ``rotation_y`` wrapped to [-pi, pi)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    hwl = boxes[:, [5, 4, 3]]
    location = calib.lidar_to_rect(boxes[:, :3])
    location[:, 1] += hwl[:, 0] / 2
    yaw = boxes[:, 6]
    heading = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)
    # Dropping the rectified y component is the projection along the box's vertical axis.
    heading_rect = heading @ calib.lidar_to_rect_matrix.T
    ry = wrap_angle(np.arctan2(-heading_rect[:, 2], heading_rect[:, 0]))
    return location, hwl, ry


def read_labels(
    label_path: PathLike, calib: Calib | PathLike
) -> tuple[np.ndarray, list[str], LabelExtras]:
    """Read a KITTI ``label_2/NNNNNN.txt`` into the LiDAR frame.

    ``calib`` is a :class:`Calib` or the path of the frame's calib file. Returns
    ``(boxes[K, 7] float64, names[K], extras)``; ``DontCare`` rows have all-NaN boxes.
    An empty file gives ``K = 0``. A line without 15 (or 16, with a score) fields, with
    a field that is not a finite number, or (but for ``DontCare``) with a box size that is
    not positive raises :class:`DataError` naming file and line.
    """
    path = Path(label_path)
    calib = as_calib(calib)
    names, table = parse_label_text(path)
    boxes = rect_boxes_to_lidar(table[:, 10:13], table[:, 7:10], table[:, 13], calib)
    boxes[np.array([n == DONTCARE for n in names], dtype=bool)] = np.nan
    extras = LabelExtras(
        truncated=table[:, 0],
        occluded=table[:, 1].astype(np.int64),
        alpha=table[:, 2],
        bbox=table[:, 3:7],
        score=table[:, 14] if table.shape[1] == 15 else None,
    )
    return boxes, names, extras


def write_labels(
    path: PathLike,
    boxes: np.ndarray,
    names: list[str],
    calib: Calib | PathLike,
    extras: LabelExtras | None = None,
) -> None:
    """Write LiDAR boxes ``[K, 7]`` named ``names`` as a KITTI label file (atomic).

    Without ``extras`` the 2D fields are derived: ``bbox`` from :func:`project_to_image`,
    ``alpha = rotation_y - arctan2(x, z)`` of the rectified location, ``truncated`` as the
    share of the projected box's area outside the image, ``occluded`` 0. ``DontCare`` rows
    are written with KITTI's 3D sentinels; their 2D region must come from ``extras``.
    Numbers are written at full precision (shortest round-trip repr), so ``read_labels``
    gives back the same boxes to float rounding (about 1e-14 m and rad).
    """
    calib = as_calib(calib)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    names = list(names)
    if len(names) != len(boxes):
        raise ValueError(f"{len(boxes)} boxes but {len(names)} names")
    for name in names:
        if not name or any(c.isspace() for c in name):
            raise ValueError(f"class name {name!r} is empty or holds whitespace")
    dontcare = np.array([n == DONTCARE for n in names], dtype=bool)
    if not np.isfinite(boxes[~dontcare]).all():
        raise ValueError(f"{path}: refusing to write boxes with NaN or inf values")
    if extras is None:
        if dontcare.any():
            raise ValueError("DontCare rows need extras: their image region cannot be derived")
        extras = derive_extras(boxes, calib)
    elif len(extras) != len(boxes):
        raise ValueError(f"{len(boxes)} boxes but extras for {len(extras)}")

    location, hwl, ry = lidar_boxes_to_rect(np.nan_to_num(boxes), calib)
    lines = []
    for k, name in enumerate(names):
        if dontcare[k]:
            geometry = _DONTCARE_3D
        else:
            geometry = " ".join(fmt_float(v) for v in (*hwl[k], *location[k], ry[k]))
        fields = [
            name, fmt_float(extras.truncated[k]), str(int(extras.occluded[k])),
            fmt_float(extras.alpha[k]), *(fmt_float(v) for v in extras.bbox[k]), geometry,
        ]  # fmt: skip
        if extras.score is not None:
            fields.append(fmt_float(extras.score[k]))
        lines.append(" ".join(fields))
    atomic_write(Path(path), "".join(line + "\n" for line in lines))


def derive_extras(
    boxes: np.ndarray, calib: Calib, image_size: tuple[int, int] = KITTI_IMAGE_SIZE
) -> LabelExtras:
    """The 2D label fields of LiDAR boxes ``[K, 7]`` as :func:`write_labels` derives them."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    location, _, ry = lidar_boxes_to_rect(boxes, calib)
    alpha = wrap_angle(ry - np.arctan2(location[:, 0], location[:, 2]))
    raw, visible = image_extent(boxes, calib)
    clipped = clip_to_image(raw, image_size)
    area = (raw[:, 2] - raw[:, 0]) * (raw[:, 3] - raw[:, 1])
    area_in = (clipped[:, 2] - clipped[:, 0]) * (clipped[:, 3] - clipped[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        truncated = np.where(area > 0, 1.0 - area_in / area, 0.0)
    truncated = np.where(visible, np.clip(truncated, 0.0, 1.0), 1.0)
    bbox = np.where(visible[:, None], clipped, 0.0)
    return LabelExtras(truncated, np.zeros(len(boxes), np.int64), alpha, bbox)
