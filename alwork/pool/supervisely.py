"""A labeling job in the Supervisely point-cloud project format, which CVAT imports.

CVAT (2.x) imports and exports 3D cuboid tasks as "Sly Point Cloud Format 1.0", the
Supervisely point-cloud project layout, through its Datumaro ``sly_pointcloud`` plug-in.
The files written here are the ones that importer reads::

    meta.json                       {"classes": [{"title", "shape": "cuboid_3d", "color"}],
                                     "tags": [], "projectType": "point_clouds"}
    key_id_map.json                 {"tags": {}, "objects": {key: id}, "figures": {key: id},
                                     "videos": {annotation key: frame number}}
    ds0/pointcloud/<name>.pcd       the point cloud (PCD 0.7, binary: x y z intensity float32)
    ds0/ann/<name>.pcd.json         {"description", "key", "tags": [], "objects": [{"key",
                                     "classTitle", "tags": []}], "figures": [{"key",
                                     "objectKey", "geometryType": "cuboid_3d", "geometry":
                                     {"position", "rotation", "dimensions": {"x", "y", "z"}}}]}

A cuboid is in the LiDAR frame (the point cloud's own): ``position`` its geometric centre,
``dimensions`` its size along the cuboid's own axes and ``rotation`` its Euler angles in
radians. Supervisely's own KITTI 3D importer (the ``import-kitti-3d`` app) lays a vehicle's
length along the cuboid's ``y`` axis: ``dimensions (w, l, h)`` and ``rotation (0, 0,
yaw - pi/2)``, so that is what is written here: a box ``[x, y, z, l, w, h, yaw]`` is
``position (x, y, z)``, ``dimensions (w, l, h)``, ``rotation (0, 0, yaw - pi/2)``, and
:func:`read_annotation` inverts it.

Keys are UUIDs derived (uuid5) from the job and the frame, so the same round exports the
same files byte for byte.
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from alwork.errors import DataError
from alwork.fileio import atomic_write

FORMAT_NAME = "Sly Point Cloud Format 1.0"
DATASET = "ds0"
_NAMESPACE = uuid.UUID("6f1c1d3e-4b7a-5c2e-9a0d-3e51a1b0c0de")
_COLOURS = ("#FF8A00", "#00B3FF", "#7ED321", "#D0021B", "#9013FE")


@dataclass(frozen=True)
class SlyItem:
    """One point cloud of the job: its item ``name`` (``<name>.pcd``), points ``[P, 4]``
    (x, y, z metres, reflectance) and cuboids ``boxes[K, 7]`` named ``classes[K]``."""

    name: str
    points: np.ndarray
    boxes: np.ndarray
    classes: Sequence[str]


def pcd_bytes(points: np.ndarray) -> bytes:
    """``points[P, 4]`` as a binary PCD 0.7 file (fields x y z intensity, float32)."""
    pts = np.ascontiguousarray(np.asarray(points, dtype="<f4").reshape(-1, 4))
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\n"
        "SIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
        f"WIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\nDATA binary\n"
    )
    return header.encode("ascii") + pts.tobytes()


def _key(*parts: object) -> str:
    return uuid.uuid5(_NAMESPACE, "/".join(map(str, parts))).hex


def _wrap(angle: float) -> float:
    """``angle`` in radians wrapped to [-pi, pi)."""
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


def _vec(x: float, y: float, z: float) -> dict[str, float]:
    return {"x": float(x), "y": float(y), "z": float(z)}


def write_project(root: Path, job: str, items: Sequence[SlyItem], classes: Sequence[str]) -> None:
    """Write ``items`` as a Supervisely point-cloud project under ``root`` (module
    docstring); ``job`` names the job in the derived keys; ``classes`` are the object
    classes the annotators may use."""
    root = Path(root)
    (root / DATASET / "pointcloud").mkdir(parents=True, exist_ok=True)
    (root / DATASET / "ann").mkdir(parents=True, exist_ok=True)
    ids: dict[str, dict[str, int]] = {"tags": {}, "objects": {}, "figures": {}, "videos": {}}
    next_id = 1
    for frame, item in enumerate(items):
        atomic_write(root / DATASET / "pointcloud" / f"{item.name}.pcd", pcd_bytes(item.points))
        ann_key = _key(job, item.name)
        ids["videos"][ann_key] = frame
        objects, figures = [], []
        for k, (box, cls) in enumerate(zip(np.asarray(item.boxes, dtype=np.float64).reshape(-1, 7), item.classes)):
            obj_key, fig_key = _key(job, item.name, "object", k), _key(job, item.name, "figure", k)
            ids["objects"][obj_key] = next_id
            ids["figures"][fig_key] = next_id
            next_id += 1
            objects.append({"key": obj_key, "classTitle": cls, "tags": []})
            figures.append({
                "key": fig_key, "objectKey": obj_key, "geometryType": "cuboid_3d",
                "geometry": {"position": _vec(*box[:3]), "rotation": _vec(0.0, 0.0, _wrap(box[6] - np.pi / 2)),
                             "dimensions": _vec(box[4], box[3], box[5])},
            })  # fmt: skip
        ann = {"description": "", "key": ann_key, "tags": [], "objects": objects, "figures": figures}
        atomic_write(root / DATASET / "ann" / f"{item.name}.pcd.json", json.dumps(ann, indent=1) + "\n")
    meta = {
        "classes": [{"title": c, "shape": "cuboid_3d", "color": _COLOURS[i % len(_COLOURS)]}
                    for i, c in enumerate(classes)],
        "tags": [], "projectType": "point_clouds",
    }  # fmt: skip
    atomic_write(root / "meta.json", json.dumps(meta, indent=1) + "\n")
    atomic_write(root / "key_id_map.json", json.dumps(ids, indent=1) + "\n")


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"{path}: not found (a Supervisely point-cloud project has one)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: not valid JSON ({exc})") from None


def read_annotation(path: Path) -> tuple[np.ndarray, list[str]]:
    """``(boxes[K, 7], classes[K])`` of one ``ann/<name>.pcd.json`` (its ``cuboid_3d``
    figures; others are refused), LiDAR frame as in the module docstring.

    Raises:
        DataError: not JSON, a figure whose object is missing, or a field not a number.
    """
    ann = _read_json(Path(path))
    try:
        titles = {o["key"]: o["classTitle"] for o in ann["objects"]}
        boxes, classes = [], []
        for n, fig in enumerate(ann["figures"]):
            if fig.get("geometryType") != "cuboid_3d":
                raise DataError(f"{path}: figure {n} is a {fig.get('geometryType')!r}, not a cuboid_3d")
            if fig["objectKey"] not in titles:
                raise DataError(f"{path}: figure {n} names object {fig['objectKey']!r}, which is not in 'objects'")
            g = fig["geometry"]
            p, r, d = (g[f] for f in ("position", "rotation", "dimensions"))
            boxes.append([float(v) for v in (p["x"], p["y"], p["z"], d["y"], d["x"], d["z"])]
                         + [_wrap(float(r["z"]) + np.pi / 2)])
            classes.append(titles[fig["objectKey"]])
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"{path}: not a Supervisely point-cloud annotation ({type(exc).__name__}: {exc})") from None
    out = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    if not np.isfinite(out).all():
        raise DataError(f"{path}: a cuboid holds NaN or inf")
    return out, classes
