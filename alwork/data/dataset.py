"""Read access to a KITTI-layout data set, real or simulated.

A split folder holds ``velodyne/NNNNNN.bin`` and, per frame, ``label_2/NNNNNN.txt``,
``calib/NNNNNN.txt`` and (simulated sets only) ``sim_gt/NNNNNN.json``. The simulator's
layout is ``OUT/training/...``, KITTI's ``KITTI/object/training/...``; either the data set
root (holding ``training/``) or the split folder itself may be given.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from alwork.data import kitti
from alwork.errors import DataError
from alwork.fileio import read_text_file


class KittiDataset:
    """Frames of one split, listed from ``velodyne/*.bin`` (sorted by name).

    Every label file must have its point cloud. With ``require_labels`` (the default)
    every frame must also have a label file and a calib file. Both are checked once here,
    so that a half-copied data set fails at the start with one line instead of in the
    middle of a run (or, for a label without its scan, by leaving that frame out). Without
    ``require_labels`` (an unlabeled pool) a frame may lack its label; :meth:`labels` then
    raises for it.
    """

    def __init__(self, root: str | Path, require_labels: bool = True) -> None:
        root = Path(root)
        if (root / "velodyne").is_dir():
            split = root
        elif (root / "training" / "velodyne").is_dir():
            split = root / "training"
        else:
            raise DataError(
                f"{root}: no velodyne/ folder here or in training/ (expected a KITTI-layout "
                "data set root or split folder)"
            )
        self.root = root
        self.split_dir = split
        self.frame_ids: list[str] = sorted(p.stem for p in (split / "velodyne").glob("*.bin"))
        if not self.frame_ids:
            raise DataError(f"{split / 'velodyne'}: no .bin point clouds")
        # A label without its scan would silently drop out of training and evaluation.
        scans = set(self.frame_ids)
        stray = sorted(p.stem for p in (split / "label_2").glob("*.txt") if p.stem not in scans)
        if stray:
            more = f" ({len(stray)} such frames)" if len(stray) > 1 else ""
            raise DataError(
                f"{split / 'label_2'}: frame {stray[0]} has a label file but no point cloud "
                f"velodyne/{stray[0]}.bin{more}"
            )
        if require_labels:
            for folder, suffix in (("label_2", ".txt"), ("calib", ".txt")):
                missing = [f for f in self.frame_ids if not self._path(folder, f, suffix).is_file()]
                if missing:
                    raise DataError(
                        f"{split / folder}: {len(missing)} of {len(self.frame_ids)} frames have "
                        f"no {folder} file (first: {missing[0]}{suffix})"
                    )
        self._known = scans
        self._calibs: dict[str, kitti.Calib] = {}

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __repr__(self) -> str:
        return f"KittiDataset({str(self.split_dir)!r}, {len(self)} frames)"

    def _path(self, folder: str, fid: str, suffix: str) -> Path:
        return self.split_dir / folder / f"{fid}{suffix}"

    def _check(self, fid: str | int) -> str:
        fid = f"{fid:06d}" if isinstance(fid, int) else str(fid)
        if fid not in self._known:
            raise DataError(f"{self.split_dir}: no frame {fid!r} in velodyne/")
        return fid

    def points(self, fid: str | int) -> np.ndarray:
        """The scan ``[P, 4]`` float32 (x, y, z metres, LiDAR frame; reflectance)."""
        fid = self._check(fid)
        return kitti.read_points(self._path("velodyne", fid, ".bin"))

    def calib(self, fid: str | int) -> kitti.Calib:
        """The frame's calibration (read once, then cached; treat it as read-only)."""
        fid = self._check(fid)
        if fid not in self._calibs:
            self._calibs[fid] = kitti.read_calib(self._path("calib", fid, ".txt"))
        return self._calibs[fid]

    def has_labels(self, fid: str | int) -> bool:
        """Whether the frame has a label file."""
        return self._path("label_2", self._check(fid), ".txt").is_file()

    def labels(self, fid: str | int) -> tuple[np.ndarray, list[str], kitti.LabelExtras]:
        """``(boxes[K, 7] LiDAR frame, names[K], extras)`` as :func:`alwork.data.kitti.read_labels`
        gives them (DontCare rows included, with NaN boxes)."""
        fid = self._check(fid)
        return kitti.read_labels(self._path("label_2", fid, ".txt"), self.calib(fid))

    def sim_gt(self, fid: str | int) -> list[dict[str, Any]] | None:
        """The simulator's per-object ground truth, or None where the frame has none.

        A list of ``{name, box[7], num_points, distance, occlusion, in_fov}`` dicts, as JSON
        gives them (``box`` a list of floats).
        """
        path = self._path("sim_gt", self._check(fid), ".json")
        if not path.is_file():
            return None
        try:
            data = json.loads(read_text_file(path, "a sim_gt file"))
        except json.JSONDecodeError as exc:
            raise DataError(f"{path}:{exc.lineno}: not valid JSON ({exc.msg})") from None
        if not isinstance(data, list) or not all(isinstance(d, dict) for d in data):
            raise DataError(f"{path}: expected a JSON list of objects")
        for i, obj in enumerate(data):
            box = obj.get("box")
            if not isinstance(box, list) or len(box) != 7:
                raise DataError(f"{path}: object {i} has no 7-number 'box'")
        return data
