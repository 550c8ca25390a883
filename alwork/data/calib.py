"""KITTI calibration files and the camera projection of LiDAR boxes.

``calib/NNNNNN.txt`` holds ``P0..P3``, ``R0_rect``, ``Tr_velo_to_cam`` and
``Tr_imu_to_velo``; :class:`Calib` maps between the LiDAR frame, the rectified camera
frame and the image. :func:`project_to_image` gives a LiDAR box's image rectangle (what
DontCare regions and the camera field of view are compared with in evaluation).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from alwork.errors import DataError
from alwork.fileio import atomic_write, read_text_file
from alwork.geometry import box_corners

PathLike = str | os.PathLike

KITTI_IMAGE_SIZE = (1242, 375)  # (width, height) in pixels of the KITTI colour camera

# Depth in metres below which a point counts as behind the camera when projecting.
_NEAR_PLANE = 0.1

_CALIB_SHAPES = {
    "P0": (3, 4), "P1": (3, 4), "P2": (3, 4), "P3": (3, 4),
    "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4), "Tr_imu_to_velo": (3, 4),
}  # fmt: skip
_CALIB_REQUIRED = ("P2", "R0_rect", "Tr_velo_to_cam")
# The tracking benchmark spells three keys differently (and omits the colon).
_CALIB_ALIASES = {
    "R_rect": "R0_rect", "Tr_velo_cam": "Tr_velo_to_cam", "Tr_imu_velo": "Tr_imu_to_velo",
}  # fmt: skip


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
    for lineno, line in enumerate(read_text(path).splitlines(), start=1):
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
    calib = Calib(**values)
    check_invertible(calib, path)
    return calib


def check_invertible(calib: Calib, path: PathLike) -> None:
    """Refuse a calibration whose LiDAR-to-camera rotation ``R0_rect @ Tr_velo_to_cam[:, :3]``
    cannot be inverted (boxes are converted both ways through it): a one-line
    :class:`DataError` naming the file and the matrix's condition number."""
    m = calib.lidar_to_rect_matrix
    cond = float(np.linalg.cond(m))
    if not np.isfinite(cond) or cond > 1e8:
        raise DataError(f"{path}: R0_rect @ Tr_velo_to_cam cannot be inverted "
                        f"(condition number {cond:.3g}); a damaged calibration?")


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
    lines = [f"{key}: " + " ".join(fmt_float(v) for v in np.ravel(m)) for key, m in filled.items()]
    atomic_write(Path(path), "\n".join(lines) + "\n")


def as_calib(calib: Calib | PathLike) -> Calib:
    return calib if isinstance(calib, Calib) else read_calib(calib)


# The 12 edges of a box, as pairs of corner indices (docs/conventions.md section 1).
_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                   [0, 4], [1, 5], [2, 6], [3, 7]])  # fmt: skip


def image_extent(boxes: np.ndarray, calib: Calib) -> tuple[np.ndarray, np.ndarray]:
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


def clip_to_image(bbox: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """Image boxes ``[K, 4]`` clipped to the image of ``image_size`` (width, height) pixels."""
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
    raw, visible = image_extent(boxes, calib)
    return np.where(visible[:, None], clip_to_image(raw, image_size), 0.0)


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


def fmt_float(value: float) -> str:
    """Shortest text that parses back to the same float64."""
    return repr(float(value))


def read_text(path: Path) -> str:
    """A text file's contents; a missing or binary file is a one-line :class:`DataError`."""
    return read_text_file(path, "a calibration file")
