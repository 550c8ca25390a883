"""KITTI object data: point clouds, labels and calibration, read and written.

Layout of a split folder: ``velodyne/NNNNNN.bin`` (float32 x, y, z, reflectance, little
endian), ``label_2/NNNNNN.txt`` (one object a line, 15 fields, 16 with a score) and
``calib/NNNNNN.txt`` (``P0..P3``, ``R0_rect``, ``Tr_velo_to_cam``, ``Tr_imu_to_velo``).

KITTI labels live in the rectified camera frame (x right, y down, z forward) with the box
location at the centre of its *bottom* face and dimensions ``h w l``. alwork's boxes live
in the LiDAR frame with ``z`` at the geometric centre (DESIGN.md section 1). The conversion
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
import secrets
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from alwork.errors import DataError
from alwork.geometry import box_corners, wrap_angle

PathLike = str | os.PathLike

DONTCARE = "DontCare"
KITTI_IMAGE_SIZE = (1242, 375)  # (width, height) in pixels of the KITTI colour camera

# Depth in metres below which a point counts as behind the camera when projecting.
_NEAR_PLANE = 0.1

_LABEL_FIELDS = (
    "truncated", "occluded", "alpha", "bbox_left", "bbox_top", "bbox_right", "bbox_bottom",
    "height", "width", "length", "x", "y", "z", "rotation_y", "score",
)  # fmt: skip
_DONTCARE_3D = "-1 -1 -1 -1000 -1000 -1000 -10"  # h w l x y z rotation_y

_CALIB_SHAPES = {
    "P0": (3, 4), "P1": (3, 4), "P2": (3, 4), "P3": (3, 4),
    "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4), "Tr_imu_to_velo": (3, 4),
}  # fmt: skip
_CALIB_REQUIRED = ("P2", "R0_rect", "Tr_velo_to_cam")
# The tracking benchmark spells three keys differently (and omits the colon).
_CALIB_ALIASES = {
    "R_rect": "R0_rect", "Tr_velo_cam": "Tr_velo_to_cam", "Tr_imu_velo": "Tr_imu_to_velo",
}  # fmt: skip


# --------------------------------------------------------------------------- calibration


@dataclass(eq=False)
class Calib:
    """KITTI calibration of one frame.

    ``P2`` ``[3, 4]`` projects rectified-camera points to colour-image pixels;
    ``R0_rect`` ``[3, 3]`` rectifies camera-0 coordinates; ``Tr_velo_to_cam`` ``[3, 4]`` maps
    LiDAR points to camera 0. ``P0``, ``P1``, ``P3`` and ``Tr_imu_to_velo`` are kept only to
    write complete files; alwork never uses them.
    """

    P2: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    P0: np.ndarray | None = None
    P1: np.ndarray | None = None
    P3: np.ndarray | None = None
    Tr_imu_to_velo: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name, shape in _CALIB_SHAPES.items():
            value = getattr(self, name)
            if value is None:
                continue
            value = np.asarray(value, dtype=np.float64)
            if value.size != shape[0] * shape[1]:
                raise ValueError(f"Calib.{name} must be {shape}, got shape {value.shape}")
            setattr(self, name, value.reshape(shape))

    @property
    def lidar_to_rect_matrix(self) -> np.ndarray:
        """``[3, 3]`` rotation part ``R0_rect @ Tr_velo_to_cam[:, :3]`` (directions)."""
        return self.R0_rect @ self.Tr_velo_to_cam[:, :3]

    def lidar_to_rect(self, pts: np.ndarray) -> np.ndarray:
        """LiDAR-frame points ``[..., 3]`` -> rectified camera frame ``[..., 3]``, metres."""
        pts = np.asarray(pts, dtype=np.float64)
        cam = pts @ self.Tr_velo_to_cam[:, :3].T + self.Tr_velo_to_cam[:, 3]
        return cam @ self.R0_rect.T

    def rect_to_lidar(self, pts: np.ndarray) -> np.ndarray:
        """Rectified camera points ``[..., 3]`` -> LiDAR frame ``[..., 3]``; the exact inverse."""
        pts = np.asarray(pts, dtype=np.float64)
        offset = self.R0_rect @ self.Tr_velo_to_cam[:, 3]
        flat = (pts - offset).reshape(-1, 3)
        # solve, not a transpose: KITTI's 7-digit rotations are only nearly orthonormal.
        return np.linalg.solve(self.lidar_to_rect_matrix, flat.T).T.reshape(pts.shape)

    def rect_to_image(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rectified points ``[..., 3]`` -> ``(pixels [..., 2], depth [...])`` through ``P2``.

        ``depth`` is the projective depth in camera 2, metres; pixels mean something only
        where it is positive.
        """
        pts = np.asarray(pts, dtype=np.float64)
        proj = pts @ self.P2[:, :3].T + self.P2[:, 3]
        depth = proj[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            pixels = proj[..., :2] / depth[..., None]
        return pixels, depth


# Typical values: those of KITTI object frame training/000000 (a 2011-09-26 drive).
_DEFAULT_CALIB = {
    "P0": [707.0493, 0.0, 604.0814, 0.0, 0.0, 707.0493, 180.5066, 0.0, 0.0, 0.0, 1.0, 0.0],
    "P1": [707.0493, 0.0, 604.0814, -379.7842, 0.0, 707.0493, 180.5066, 0.0, 0.0, 0.0, 1.0, 0.0],
    "P2": [707.0493, 0.0, 604.0814, 45.75831, 0.0, 707.0493, 180.5066, -0.3454157,
           0.0, 0.0, 1.0, 0.004981016],
    "P3": [707.0493, 0.0, 604.0814, -334.1081, 0.0, 707.0493, 180.5066, 2.33066,
           0.0, 0.0, 1.0, 0.003201153],
    "R0_rect": [0.9999128, 0.01009263, -0.008511932, -0.01012729, 0.9999406, -0.004037671,
                0.008470675, 0.004123522, 0.9999556],
    "Tr_velo_to_cam": [0.006927964, -0.9999722, -0.002757829, -0.02457729,
                       -0.001162982, 0.002749836, -0.9999955, -0.06127237,
                       0.9999753, 0.006931141, -0.001143899, -0.3321029],
    "Tr_imu_to_velo": [0.9999976, 0.0007553071, -0.002035826, -0.8086759,
                       -0.0007854027, 0.9998898, -0.01482298, 0.3195559,
                       0.002024406, 0.01482454, 0.9998881, -0.7997231],
}  # fmt: skip


def default_calib() -> Calib:
    """A KITTI-typical calibration for simulated data sets (a fresh copy each call)."""
    return Calib(**{k: np.array(v) for k, v in _DEFAULT_CALIB.items()})


def read_calib(path: PathLike) -> Calib:
    """Read a KITTI ``calib/NNNNNN.txt``; ``P2``, ``R0_rect``, ``Tr_velo_to_cam`` are required.

    Also accepts the tracking benchmark's spelling (``R_rect``, ``Tr_velo_cam``, no colon).
    Unknown keys are ignored. Raises :class:`DataError` naming the file (and line).
    """
    path = Path(path)
    values: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(_read_text(path).splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            key, _, rest = line.strip().partition(" ")
        key = _CALIB_ALIASES.get(key.strip(), key.strip())
        if key not in _CALIB_SHAPES:
            continue
        size = int(np.prod(_CALIB_SHAPES[key]))
        try:
            nums = np.array([float(tok) for tok in rest.split()], dtype=np.float64)
        except ValueError:
            raise DataError(f"{path}:{lineno}: {key} holds a value that is not a number") from None
        if nums.size != size:
            raise DataError(f"{path}:{lineno}: {key} needs {size} numbers, got {nums.size}")
        if not np.isfinite(nums).all():
            raise DataError(f"{path}:{lineno}: {key} holds NaN or inf")
        values[key] = nums
    missing = [k for k in _CALIB_REQUIRED if k not in values]
    if missing:
        raise DataError(f"{path}: calibration lacks {', '.join(missing)}")
    return Calib(**values)


def write_calib(path: PathLike, calib: Calib) -> None:
    """Write all seven lines a KITTI tool parses, at full float precision (atomic).

    A missing ``P0``, ``P1`` or ``P3`` is written as a copy of ``P2`` and a missing
    ``Tr_imu_to_velo`` as ``[I | 0]``, so that tools which read every line still work.
    """
    filled = {
        "P0": calib.P0 if calib.P0 is not None else calib.P2,
        "P1": calib.P1 if calib.P1 is not None else calib.P2,
        "P2": calib.P2,
        "P3": calib.P3 if calib.P3 is not None else calib.P2,
        "R0_rect": calib.R0_rect,
        "Tr_velo_to_cam": calib.Tr_velo_to_cam,
        "Tr_imu_to_velo": (
            calib.Tr_imu_to_velo if calib.Tr_imu_to_velo is not None else np.eye(3, 4)
        ),
    }
    lines = [f"{key}: " + " ".join(_fmt(v) for v in np.ravel(m)) for key, m in filled.items()]
    _atomic_write(Path(path), ("\n".join(lines) + "\n").encode())


def _as_calib(calib: Calib | PathLike) -> Calib:
    return calib if isinstance(calib, Calib) else read_calib(calib)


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
    if size % 16:
        raise DataError(
            f"{path}: {size} bytes is not a whole number of 16-byte points "
            "(float32 x, y, z, reflectance)"
        )
    points = np.fromfile(path, dtype="<f4").astype(np.float32, copy=False).reshape(-1, 4)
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
    _atomic_write(Path(path), data.tobytes())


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
    An empty file gives ``K = 0``. A line without 15 (or 16, with a score) fields, or with
    a field that is not a finite number, raises :class:`DataError` naming file and line.
    """
    path = Path(label_path)
    calib = _as_calib(calib)
    names: list[str] = []
    rows: list[list[float]] = []
    first_lineno: dict[bool, int] = {}  # has_score -> first line of that kind
    for lineno, line in enumerate(_read_text(path).splitlines(), start=1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) not in (15, 16):
            raise DataError(
                f"{path}:{lineno}: expected 15 label fields (16 with a score), got {len(tokens)}"
            )
        has_score = len(tokens) == 16
        first_lineno.setdefault(has_score, lineno)
        if len(first_lineno) > 1:
            raise DataError(
                f"{path}:{lineno}: {'has' if has_score else 'lacks'} a score field, unlike "
                f"line {first_lineno[not has_score]}"
            )
        values = []
        for i, tok in enumerate(tokens[1:]):
            try:
                value = float(tok)
            except ValueError:
                value = float("nan")
            if not np.isfinite(value):
                raise DataError(
                    f"{path}:{lineno}: {_LABEL_FIELDS[i]} is not a finite number: {tok!r}"
                )
            values.append(value)
        if values[1] != int(values[1]):
            raise DataError(f"{path}:{lineno}: occluded must be an integer, got {tokens[2]!r}")
        names.append(tokens[0])
        rows.append(values)

    table = np.array(rows, dtype=np.float64) if rows else np.zeros((0, 14))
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
    calib = _as_calib(calib)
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
            geometry = " ".join(_fmt(v) for v in (*hwl[k], *location[k], ry[k]))
        fields = [
            name, _fmt(extras.truncated[k]), str(int(extras.occluded[k])),
            _fmt(extras.alpha[k]), *(_fmt(v) for v in extras.bbox[k]), geometry,
        ]  # fmt: skip
        if extras.score is not None:
            fields.append(_fmt(extras.score[k]))
        lines.append(" ".join(fields))
    _atomic_write(Path(path), "".join(line + "\n" for line in lines).encode())


def derive_extras(
    boxes: np.ndarray, calib: Calib, image_size: tuple[int, int] = KITTI_IMAGE_SIZE
) -> LabelExtras:
    """The 2D label fields of LiDAR boxes ``[K, 7]`` as :func:`write_labels` derives them."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    location, _, ry = lidar_boxes_to_rect(boxes, calib)
    alpha = wrap_angle(ry - np.arctan2(location[:, 0], location[:, 2]))
    raw, visible = _image_extent(boxes, calib)
    clipped = _clip_to_image(raw, image_size)
    area = (raw[:, 2] - raw[:, 0]) * (raw[:, 3] - raw[:, 1])
    area_in = (clipped[:, 2] - clipped[:, 0]) * (clipped[:, 3] - clipped[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        truncated = np.where(area > 0, 1.0 - area_in / area, 0.0)
    truncated = np.where(visible, np.clip(truncated, 0.0, 1.0), 1.0)
    bbox = np.where(visible[:, None], clipped, 0.0)
    return LabelExtras(truncated, np.zeros(len(boxes), np.int64), alpha, bbox)


# --------------------------------------------------------------------------- projection

# The 12 edges of a box, as pairs of DESIGN.md corner indices.
_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                   [0, 4], [1, 5], [2, 6], [3, 7]])  # fmt: skip


def _image_extent(boxes: np.ndarray, calib: Calib) -> tuple[np.ndarray, np.ndarray]:
    """Unclipped image boxes ``[K, 4]`` of the parts of LiDAR boxes in front of the camera,
    and ``visible[K]``: whether any part is in front.

    The box is cut at the near plane (corners in front plus the points where edges cross
    it) before projecting, so boxes that straddle the camera still project correctly.
    """
    corners = calib.lidar_to_rect(box_corners(boxes.reshape(-1, 7)))  # [K, 8, 3]
    _, depth = calib.rect_to_image(corners)
    a, b = corners[:, _EDGES[:, 0]], corners[:, _EDGES[:, 1]]  # [K, 12, 3]
    da, db = depth[:, _EDGES[:, 0]], depth[:, _EDGES[:, 1]]
    crosses = (da - _NEAR_PLANE) * (db - _NEAR_PLANE) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crosses, (_NEAR_PLANE - da) / (db - da), 0.0)
    cuts = a + t[..., None] * (b - a)
    points = np.concatenate([corners, cuts], axis=1)  # [K, 20, 3]
    pixels, depth = calib.rect_to_image(points)
    usable = np.concatenate([depth[:, :8] >= _NEAR_PLANE, crosses], axis=1)
    visible = usable.any(axis=1)
    lo = np.where(usable[..., None], pixels, np.inf).min(axis=1)
    hi = np.where(usable[..., None], pixels, -np.inf).max(axis=1)
    raw = np.concatenate([lo, hi], axis=1)
    raw[~visible] = 0.0
    return raw, visible


def _clip_to_image(bbox: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    width, height = image_size
    # KITTI's own labels clip to the last pixel centre: right <= W - 1, bottom <= H - 1.
    limits = np.array([width - 1, height - 1, width - 1, height - 1], dtype=np.float64)
    return np.clip(bbox, 0.0, limits)


def project_to_image(
    boxes: np.ndarray, calib: Calib, image_size: tuple[int, int] = KITTI_IMAGE_SIZE
) -> np.ndarray:
    """Image boxes ``[K, 4]`` (left, top, right, bottom, pixels) of LiDAR boxes ``[K, 7]``.

    The tight box around the projected 3D box (its part in front of the camera), clipped to
    ``image_size = (width, height)``: ``[0, W-1] x [0, H-1]`` as in KITTI's labels. A box
    wholly behind the camera gives zeros.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    raw, visible = _image_extent(boxes, calib)
    return np.where(visible[:, None], _clip_to_image(raw, image_size), 0.0)


def in_camera_fov(
    boxes: np.ndarray, calib: Calib, image_size: tuple[int, int] = KITTI_IMAGE_SIZE
) -> np.ndarray:
    """``[K]`` bool: the box centre lies in front of camera 2 and projects inside the image."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    pixels, depth = calib.rect_to_image(calib.lidar_to_rect(boxes[:, :3]))
    width, height = image_size
    with np.errstate(invalid="ignore"):
        return (
            (depth >= _NEAR_PLANE)
            & (pixels[:, 0] >= 0) & (pixels[:, 0] < width)
            & (pixels[:, 1] >= 0) & (pixels[:, 1] < height)
        )  # fmt: skip


# --------------------------------------------------------------------------- files


def _fmt(value: float) -> str:
    """Shortest text that parses back to the same float64."""
    return repr(float(value))


def _read_text(path: Path) -> str:
    try:
        return path.read_text()
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    except UnicodeDecodeError:
        raise DataError(f"{path}: not a text file") from None


def _atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename.

    Atomic against an interrupted or failing process. No fsync: it cost ~4 ms a file on
    this disk, and what a power cut could lose (the newest files) is regenerated anyway.
    """
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    # os.open with 0o666 lets the umask set the mode, as a plain open() would.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
