import json
from pathlib import Path

import numpy as np
import pytest

from alwork.data import kitti
from alwork.data.dataset import KittiDataset
from alwork.errors import DataError



def make_split(split: Path, n: int = 3, labels: bool = True) -> None:
    """A tiny simulated-style split: n frames, one car each at x = 10 + fid."""
    for folder in ("velodyne", "label_2", "calib", "sim_gt"):
        (split / folder).mkdir(parents=True, exist_ok=True)
    calib = kitti.default_calib()
    for i in range(n):
        fid = f"{i:06d}"
        kitti.write_points(split / f"velodyne/{fid}.bin", np.full((i + 1, 4), 0.5))
        kitti.write_calib(split / f"calib/{fid}.txt", calib)
        box = np.array([[10.0 + i, 1.0, -0.9, 4.0, 1.7, 1.5, 0.25]])
        if labels:
            kitti.write_labels(split / f"label_2/{fid}.txt", box, ["Car"], calib)
        gt = [{"name": "Car", "box": box[0].tolist(), "num_points": 0, "distance": 10.0 + i,
               "occlusion": 0.0, "in_fov": True}]  # fmt: skip
        (split / f"sim_gt/{fid}.json").write_text(json.dumps(gt))


def test_real_kitti_from_root_and_from_split(kitti_dir):
    training = kitti_dir
    for root in (training.parent, training):
        ds = KittiDataset(root)
        assert ds.split_dir == training
        assert ds.frame_ids == ["000000", "000001", "000002"] and len(ds) == 3
    assert ds.points("000001").shape[1] == 4
    boxes, names, extras = ds.labels("000001")
    assert names[:3] == ["Truck", "Car", "Cyclist"] and boxes.shape == (7, 7) and len(extras) == 7
    assert ds.calib("000001") is ds.calib(1)  # cached; an int id is zero-padded
    assert ds.sim_gt("000000") is None  # real data has no simulator truth


def test_simulated_split_reads_back(tmp_path):
    make_split(tmp_path / "training")
    ds = KittiDataset(tmp_path)
    assert ds.frame_ids == ["000000", "000001", "000002"]
    assert ds.points(2).shape == (3, 4)
    boxes, names, _ = ds.labels("000001")
    np.testing.assert_allclose(boxes, [[11.0, 1.0, -0.9, 4.0, 1.7, 1.5, 0.25]], atol=1e-9)
    gt = ds.sim_gt("000002")
    assert gt[0]["name"] == "Car" and gt[0]["box"][0] == 12.0


def test_frame_ids_ignore_other_files(tmp_path):
    make_split(tmp_path, n=2)
    (tmp_path / "velodyne/.000005.bin.123.tmp").write_bytes(b"")  # a writer's leftover
    (tmp_path / "velodyne/notes.txt").write_text("x")
    assert KittiDataset(tmp_path).frame_ids == ["000000", "000001"]


def test_root_without_velodyne_is_one_data_error(tmp_path):
    (tmp_path / "training" / "label_2").mkdir(parents=True)
    with pytest.raises(DataError, match="no velodyne/ folder"):
        KittiDataset(tmp_path)
    (tmp_path / "training" / "velodyne").mkdir()
    with pytest.raises(DataError, match=r"velodyne: no \.bin point clouds"):
        KittiDataset(tmp_path)


def test_missing_labels_fail_at_open_unless_not_required(tmp_path):
    make_split(tmp_path, n=3)
    (tmp_path / "label_2/000001.txt").unlink()
    expected = r"label_2: 1 of 3 frames have no label_2 file \(first: 000001\.txt\)"
    with pytest.raises(DataError, match=expected):
        KittiDataset(tmp_path)
    ds = KittiDataset(tmp_path, require_labels=False)
    assert ds.has_labels("000000") and not ds.has_labels("000001")
    with pytest.raises(DataError, match=r"000001\.txt: file not found"):
        ds.labels("000001")


def test_missing_calib_fails_at_open(tmp_path):
    make_split(tmp_path, n=2)
    (tmp_path / "calib/000000.txt").unlink()
    with pytest.raises(DataError, match=r"calib: 1 of 2 frames .*000000\.txt"):
        KittiDataset(tmp_path)


def test_unknown_frame_is_data_error(tmp_path):
    make_split(tmp_path, n=1)
    with pytest.raises(DataError, match="no frame '000009'"):
        KittiDataset(tmp_path).points("000009")


def test_sim_gt_absent_or_malformed(tmp_path):
    make_split(tmp_path, n=3)
    (tmp_path / "sim_gt/000000.json").unlink()
    (tmp_path / "sim_gt/000001.json").write_text('[{"name": "Car",\n "box": [1, 2]]')
    (tmp_path / "sim_gt/000002.json").write_text('[{"name": "Car", "box": [1, 2, 3]}]')
    ds = KittiDataset(tmp_path)
    assert ds.sim_gt("000000") is None
    with pytest.raises(DataError, match=r"000001\.json:2: not valid JSON"):
        ds.sim_gt("000001")
    with pytest.raises(DataError, match=r"000002\.json: object 0 has no 7-number 'box'"):
        ds.sim_gt("000002")
