"""A labeling job on disk: the round's queued frames, the model's pre-labels, a manifest.

``alwork export EXP --bundle DIR`` writes, for the round waiting for people, every queued
frame in rank order (``<key>`` is the frame's database key, ``pool_urban/000012``)::

    DIR/manifest.json               experiment, round, frames: [{key, frame_id, drive, rank,
                                    score, prelabels, item}], the model that pre-labeled
    DIR/velodyne/<key>.bin          the point cloud (KITTI float32 x, y, z, reflectance)
    DIR/calib/<key>.txt             its KITTI calibration
    DIR/prelabels/<key>.txt         the model's detections as KITTI label_2 lines with a
                                    16th field, the detection score
    DIR/supervisely/                the same job as a Supervisely point-cloud project
                                    (CVAT: "Sly Point Cloud Format 1.0"), item <item>.pcd
    DIR/labels/<key>.txt            written by the annotators (or by the import, from a
                                    corrected Supervisely project): the corrected boxes

``alwork import-labels EXP --bundle DIR`` imports ``DIR/labels`` as a plain label import
does, and before that counts per frame what the annotators did to the pre-labels
(:mod:`alwork.pool.effort`): the table goes to ``DIR/effort.csv`` and beside the round's
checkpoints (``round_NNN_effort.csv``).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from sqlalchemy import Engine, select

from alwork.acquire.cost import CostSettings
from alwork.errors import AlworkError, DataError
from alwork.fileio import atomic_write
from alwork.pool.db import transaction
from alwork.pool.effort import effort_table, match_boxes
from alwork.pool.labels import ImportResult, export_queries, import_labels
from alwork.pool.schema import Frame, Round
from alwork.pool.store import FRAME_REF_COLUMNS, FrameRef, get_experiment, get_round, latest_round, verify_checkpoint
from alwork.pool.supervisely import FORMAT_NAME, SlyItem, read_annotation, write_project

# (checkpoint, frames) -> per frame (boxes[K, 7] LiDAR frame, scores[K] in [0, 1]).
Detect = Callable[[Path, list[FrameRef]], list[tuple[np.ndarray, np.ndarray]]]
PRELABEL_CLASS = "Car"
MANIFEST = "manifest.json"


@dataclass(frozen=True)
class BundleFrame:
    key: str
    frame_id: int
    drive: str | None
    rank: int
    score: float | None
    prelabels: int
    item: str  # the Supervisely item name (``<item>.pcd``)


def _frame_files(ref: FrameRef) -> tuple[Path, Path]:
    """The KITTI point cloud and calibration of a frame (``path`` is its split folder)."""
    fid = ref.key.rsplit("/", 1)[-1]
    return Path(ref.path) / "velodyne" / f"{fid}.bin", Path(ref.path) / "calib" / f"{fid}.txt"


def _check_target(out: Path, experiment: str, round_index: int) -> None:
    """Refuse a folder that holds anything but this round's bundle (nothing is written)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise AlworkError(f"bundle folder {out} is a file")
    manifest = out / MANIFEST
    if manifest.is_file():
        m = json.loads(manifest.read_text())
        if (m.get("experiment"), m.get("round")) != (experiment, round_index):
            raise AlworkError(f"{out} holds the bundle of {m.get('experiment')!r} round {m.get('round')}; "
                              "give another folder")
    elif any(out.iterdir()):
        raise AlworkError(f"bundle folder {out} is not empty and holds no {MANIFEST}; give a new folder")


def export_bundle(engine: Engine, experiment: str, out: Path, detect: Detect | None,
                  round_index: int | None = None) -> list[BundleFrame]:
    """Write the labeling job of ``round_index`` (default: the latest with queries) to
    ``out`` (module docstring); ``detect`` gives the pre-labels (None: the job has none).

    Pre-labels come from the model that scored the round (round - 1's checkpoint,
    verified against its stored hash). Everything is read and detected before the first
    file is written; an existing ``labels/`` folder is left as it is.
    """
    from alwork.data.kitti import LabelExtras, derive_extras, read_calib, read_points, write_labels

    out = Path(out)
    queries = export_queries(engine, experiment, round_index)
    rnd_index = int(queries["round"].iloc[0])
    _check_target(out, experiment, rnd_index)
    with transaction(engine, read_only=True) as s:
        exp = get_experiment(s, experiment)
        model = get_round(s, exp, rnd_index - 1)
        strategy = get_round(s, exp, rnd_index).strategy
        checkpoint = verify_checkpoint(model) if detect is not None else None
        ids = [int(i) for i in queries["frame_id"]]
        rows = s.execute(select(*FRAME_REF_COLUMNS, Frame.drive_id).where(Frame.id.in_(ids))).all()
    refs = {r.id: FrameRef.from_row(r) for r in rows}
    drives = {r.id: r.drive_id for r in rows}
    ordered = [refs[i] for i in ids]
    dets = detect(checkpoint, ordered) if detect is not None else [(np.zeros((0, 7)), np.zeros(0))] * len(ordered)
    if len(dets) != len(ordered):
        raise ValueError(f"detect returned {len(dets)} frames' detections for {len(ordered)} frames")
    frames, items, payload = [], [], []
    for q, ref, (boxes, scores) in zip(queries.itertuples(), ordered, dets):
        cloud, calib_path = _frame_files(ref)
        points, calib = read_points(cloud), read_calib(calib_path)
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
        item = ref.key.replace("/", "_")
        frames.append(BundleFrame(ref.key, ref.id, drives[ref.id], int(q.rank),
                                  None if pd.isna(q.score) else float(q.score), len(boxes), item))
        items.append(SlyItem(item, points, boxes, [PRELABEL_CLASS] * len(boxes)))
        payload.append((ref.key, cloud, calib_path, calib, boxes, np.asarray(scores, dtype=np.float64).reshape(-1)))
    for key, cloud, calib_path, calib, boxes, scores in payload:
        for folder, src in (("velodyne", cloud), ("calib", calib_path)):
            dst = out / folder / f"{key}{src.suffix}"
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)
        pre = out / "prelabels" / f"{key}.txt"
        pre.parent.mkdir(parents=True, exist_ok=True)
        e = derive_extras(boxes, calib)
        write_labels(pre, boxes, [PRELABEL_CLASS] * len(boxes), calib,
                     LabelExtras(e.truncated, e.occluded, e.alpha, e.bbox, scores))
    (out / "labels").mkdir(exist_ok=True)
    write_project(out / "supervisely", f"{experiment}/{rnd_index}", items, [PRELABEL_CLASS, "Van", "Truck"])
    manifest = {
        "experiment": experiment, "round": rnd_index, "strategy": strategy,
        "prelabels_from": None if checkpoint is None else {"round": rnd_index - 1, "checkpoint": str(checkpoint)},
        "supervisely_format": FORMAT_NAME,
        "frames": [f.__dict__ for f in frames],
    }
    atomic_write(out / MANIFEST, json.dumps(manifest, indent=1) + "\n")
    return frames


def read_manifest(bundle: Path) -> dict:
    path = Path(bundle) / MANIFEST
    if not path.is_file():
        raise AlworkError(f"{bundle} is not a labeling bundle (no {MANIFEST}; write one with alwork export --bundle)")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON ({exc})") from None


def labels_from_supervisely(bundle: Path, project: Path, frames: Sequence[dict]) -> list[str]:
    """Write ``bundle/labels/<key>.txt`` from a corrected Supervisely project (as CVAT
    exports it) for each manifest frame whose annotation it holds and that has no label
    file yet (one imported or written by hand is left as it is); returns those keys.
    Every annotation is read before a label file is written."""
    from alwork.data.kitti import read_calib, write_labels

    project = Path(project)
    ann_dir = project / "ds0" / "ann"
    if not ann_dir.is_dir():
        raise AlworkError(f"{project} is not a Supervisely point-cloud project (no ds0/ann folder)")
    read = []
    for f in frames:
        path = ann_dir / f"{f['item']}.pcd.json"
        if path.is_file() and not (Path(bundle) / "labels" / f"{f['key']}.txt").exists():
            boxes, classes = read_annotation(path)
            read.append((f["key"], boxes, classes))
    for key, boxes, classes in read:
        dst = Path(bundle) / "labels" / f"{key}.txt"
        dst.parent.mkdir(parents=True, exist_ok=True)
        write_labels(dst, boxes, classes, read_calib(Path(bundle) / "calib" / f"{key}.txt"))
    return [k for k, _, _ in read]


def _boxes(path: Path, calib: Path) -> np.ndarray:
    """Boxes of a KITTI label file, ``DontCare`` left out: ``[K, 7]`` LiDAR frame."""
    from alwork.data.kitti import DONTCARE, read_labels

    boxes, names, _ = read_labels(path, calib)
    return boxes[np.array([n != DONTCARE for n in names], dtype=bool)]


def frame_effort(bundle: Path, frames: Sequence[dict]) -> list[dict]:
    """Per manifest frame with a corrected label file: its key, rank and
    :class:`~alwork.pool.effort.Effort` against its pre-labels."""
    bundle = Path(bundle)
    rows = []
    for f in frames:
        labels = bundle / "labels" / f"{f['key']}.txt"
        if labels.is_file():
            calib = bundle / "calib" / f"{f['key']}.txt"
            pre = _boxes(bundle / "prelabels" / f"{f['key']}.txt", calib)
            rows.append({"key": f["key"], "rank": f["rank"], "effort": match_boxes(pre, _boxes(labels, calib))})
    return rows


def import_bundle(engine: Engine, experiment: str, bundle: Path, runs_dir: Path,
                  supervisely: Path | None = None, cost: CostSettings | None = None,
                  ) -> tuple[ImportResult, pd.DataFrame]:
    """Import a bundle's corrected labels (``labels/``, or first converted from the
    corrected Supervisely project ``supervisely``) and store the effort table of every
    frame imported from it so far (``effort.csv`` in the bundle and
    ``runs_dir/round_NNN_effort.csv``), with the hours saved by ``cost`` when given."""
    bundle = Path(bundle)
    manifest = read_manifest(bundle)
    if manifest.get("experiment") != experiment:
        raise AlworkError(f"{bundle} is a bundle of experiment {manifest.get('experiment')!r}, not {experiment!r}")
    with transaction(engine, read_only=True) as s:
        rnd: Round | None = latest_round(s, get_experiment(s, experiment).id)
        if rnd is None or rnd.round_index != manifest["round"] or rnd.status != "awaiting_labels":
            state = f"round {rnd.round_index} is '{rnd.status}'" if rnd else "it has no rounds"
            raise AlworkError(f"{bundle} holds round {manifest['round']}'s job, but no such round of "
                              f"{experiment!r} is waiting for labels ({state})")
    frames = manifest["frames"]
    if supervisely is not None:
        labels_from_supervisely(bundle, supervisely, frames)
    rows = frame_effort(bundle, frames)  # reads every file before anything is imported
    result = import_labels(engine, experiment, bundle / "labels")
    table = effort_table(rows, cost)
    atomic_write(bundle / "effort.csv", table.to_csv(index=False))
    Path(runs_dir).mkdir(parents=True, exist_ok=True)
    atomic_write(Path(runs_dir) / f"round_{int(manifest['round']):03d}_effort.csv", table.to_csv(index=False))
    return result, table
