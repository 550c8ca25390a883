"""The labeling bundle: a round's job exported with pre-labels, corrected, imported back,
with the annotation effort the pre-labels saved counted box by box."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from alwork.acquire.cost import CostSettings
from alwork.errors import AlworkError
from alwork.data.kitti import default_calib, read_labels, write_calib, write_labels, write_points
from alwork.pool import Budget, RoundPlan, add_frames, create_experiment, open_db, run_round, transaction
from alwork.pool.bundle import export_bundle, import_bundle, read_manifest
from alwork.pool.effort import Effort, match_boxes
from alwork.pool.labels import export_queries
from alwork.pool.supervisely import read_annotation

from pool_driver import frame_rows
from tiny import DROP, EXPERIMENT, tiny, write_tiny


# Three boxes per frame, in front of the camera; frame k's first box moves with k.
def _detections(k: int) -> tuple[np.ndarray, np.ndarray]:
    boxes = np.array([[10.0 + k, 0.5, -0.95, 4.0, 1.8, 1.5, 0.3],
                      [20.0, 4.0, -0.9, 4.2, 1.7, 1.6, -1.0],
                      [30.0, -5.0, -0.85, 3.9, 1.6, 1.5, 2.0]])
    return boxes, np.array([0.91, 0.675, 0.5 + k / 100])


def _detect(checkpoint: Path, frames):
    assert checkpoint.name == "round_000.ckpt"  # the model that scored round 1
    return [_detections(int(f.key)) for f in frames]


@pytest.fixture
def job(tmp_path, deterministic_backend):
    """Experiment 'e' with real KITTI files, round 1 waiting for 3 frames from people."""
    data = tmp_path / "data"
    rows = frame_rows(n_labeled=4, n_pool=8, n_test=2)
    rng = np.random.default_rng(0)
    (data / "velodyne").mkdir(parents=True)
    (data / "calib").mkdir()
    for row in rows:
        write_points(data / "velodyne" / f"{row['key']}.bin", rng.normal(size=(50, 4)).astype(np.float32))
        write_calib(data / "calib" / f"{row['key']}.txt", default_calib())
        row["path"] = str(data)
        row["drive_id"] = f"d{int(row['key']) % 2}"
    engine = open_db(f"sqlite:///{tmp_path / 'al.sqlite'}", create=True)
    with transaction(engine) as session:
        create_experiment(session, "e", 7, {})
    with transaction(engine) as session:
        add_frames(session, "e", rows)
    backend = deterministic_backend
    run_round(engine, "e", backend)
    run_round(engine, "e", backend, RoundPlan("mi", Budget("frames", 3), label_source="people"))
    yield engine, tmp_path, backend
    engine.dispose()


def test_bundle_holds_the_queued_frames_in_rank_order_with_their_prelabels(job):
    engine, tmp, _ = job
    out = tmp / "bundle"
    frames = export_bundle(engine, "e", out, _detect)
    queries = export_queries(engine, "e")
    manifest = read_manifest(out)
    assert (manifest["experiment"], manifest["round"], manifest["strategy"]) == ("e", 1, "mi")
    assert [f["key"] for f in manifest["frames"]] == queries["key"].tolist() == [f.key for f in frames]
    assert [f["rank"] for f in manifest["frames"]] == [1, 2, 3]
    assert [f["score"] for f in manifest["frames"]] == queries["score"].tolist()
    assert [f["drive"] for f in manifest["frames"]] == [f"d{int(k) % 2}" for k in queries["key"]]
    assert [f["prelabels"] for f in manifest["frames"]] == [3, 3, 3]
    for f in manifest["frames"]:
        key, src = f["key"], Path(queries["path"].iloc[0])
        assert (out / "velodyne" / f"{key}.bin").read_bytes() == (src / "velodyne" / f"{key}.bin").read_bytes()
        assert (out / "calib" / f"{key}.txt").read_text() == (src / "calib" / f"{key}.txt").read_text()
        boxes, names, extras = read_labels(out / "prelabels" / f"{key}.txt", out / "calib" / f"{key}.txt")
        want_boxes, want_scores = _detections(int(key))
        assert names == ["Car"] * 3
        np.testing.assert_allclose(boxes, want_boxes, atol=1e-9)
        assert extras.score.tolist() == want_scores.tolist()  # the score column, exactly as printed
    assert (out / "labels").is_dir() and not any((out / "labels").iterdir())


def _check_sly_project(root: Path) -> int:
    """The fields the Datumaro ``sly_pointcloud`` importer (CVAT's "Sly Point Cloud Format
    1.0") reads, read the way it reads them; returns the cuboids found."""
    mapping = json.loads((root / "key_id_map.json").read_text())
    meta = json.loads((root / "meta.json").read_text())
    assert meta["projectType"] == "point_clouds"
    titles = {c["title"] for c in meta["classes"]}
    assert all(c["shape"] == "cuboid_3d" for c in meta["classes"])
    n = 0
    frames = set()
    for ann_file in sorted((root / "ds0" / "ann").glob("*.json")):
        ann = json.loads(ann_file.read_text())
        objects = {o["key"]: o for o in ann["objects"]}
        assert all(isinstance(mapping["objects"][k], int) for k in objects)
        assert ann["tags"] == [] and isinstance(ann["description"], str)
        frames.add(mapping["videos"][ann["key"]])
        name = ann_file.name[: -len(".json")]
        assert name.endswith(".pcd") and (root / "ds0" / "pointcloud" / name).is_file()
        for fig in ann["figures"]:
            assert isinstance(mapping["figures"][fig["key"]], int)
            assert fig["geometryType"] == "cuboid_3d"
            assert objects[fig["objectKey"]]["classTitle"] in titles
            for field in ("position", "rotation", "dimensions"):
                [float(fig["geometry"][field][axis]) for axis in "xyz"]
            n += 1
    assert frames == set(range(len(frames)))
    return n


def _read_pcd(path: Path) -> np.ndarray:
    raw = path.read_bytes()
    head, _, body = raw.partition(b"DATA binary\n")
    fields = dict(line.split(" ", 1) for line in head.decode().splitlines() if not line.startswith("#"))
    assert (fields["VERSION"], fields["FIELDS"], fields["SIZE"], fields["TYPE"]) == (
        "0.7", "x y z intensity", "4 4 4 4", "F F F F")
    points = np.frombuffer(body, dtype="<f4").reshape(-1, 4)
    assert int(fields["POINTS"]) == int(fields["WIDTH"]) == len(points)
    return points


def test_supervisely_project_has_the_structure_cvat_imports(job):
    engine, tmp, _ = job
    out = tmp / "bundle"
    export_bundle(engine, "e", out, _detect)
    assert _check_sly_project(out / "supervisely") == 9
    for f in read_manifest(out)["frames"]:
        ann_path = out / "supervisely" / "ds0" / "ann" / f"{f['item']}.pcd.json"
        boxes, classes = read_annotation(ann_path)
        np.testing.assert_allclose(boxes, _detections(int(f["key"]))[0], atol=1e-12)
        assert classes == ["Car"] * 3
        # Supervisely's axes: length along the cuboid's y, heading turned by -pi/2.
        geometry = json.loads(ann_path.read_text())["figures"][0]["geometry"]
        assert [geometry["dimensions"][a] for a in "xyz"] == [1.8, 4.0, 1.5]
        assert geometry["rotation"]["z"] == pytest.approx(0.3 - np.pi / 2)
        points = _read_pcd(out / "supervisely" / "ds0" / "pointcloud" / f"{f['item']}.pcd")
        np.testing.assert_array_equal(points, np.fromfile(out / "velodyne" / f"{f['key']}.bin", "<f4").reshape(-1, 4))
    # Exported twice, byte for byte the same (keys derive from the job, not from chance).
    first = {p: p.read_bytes() for p in (out / "supervisely").rglob("*") if p.is_file()}
    export_bundle(engine, "e", out, _detect)
    assert first == {p: p.read_bytes() for p in (out / "supervisely").rglob("*") if p.is_file()}


def test_match_boxes_counts_kept_moved_deleted_added():
    pre, _ = _detections(0)
    moved = pre[1] + [0.1, 0, 0, 0, 0, 0, 0]  # 0.1 m along x: IoU ~0.95
    added = [45.0, 0.0, -0.9, 4.0, 1.8, 1.5, 0.0]
    corrected = np.array([pre[0] + [0.004, 0, 0, 0, 0, 0, 0.005], moved, added])  # box 0: a tool's rounding
    assert match_boxes(pre, corrected) == Effort(kept=1, moved=1, deleted=1, added=1)
    # Shifted 2 m (IoU < 0.7): redrawn, so one deleted and one added.
    assert match_boxes(pre[:1], pre[:1] + [2.0, 0, 0, 0, 0, 0, 0]) == Effort(0, 0, 1, 1)
    assert match_boxes(pre, np.zeros((0, 7))) == Effort(deleted=3)
    assert match_boxes(np.zeros((0, 7)), pre) == Effort(added=3)


def _correct(out: Path, key: str) -> None:
    """One kept, one moved, one deleted, one added, written as an annotator's KITTI file."""
    pre, _ = _detections(int(key))
    boxes = np.array([pre[0], pre[1] + [0.1, 0.05, 0, 0, 0, 0, 0.02], [45.0, 0.0, -0.9, 4.0, 1.8, 1.5, 0.0]])
    write_labels(out / "labels" / f"{key}.txt", boxes, ["Car", "Car", "Van"], out / "calib" / f"{key}.txt")


def test_import_of_a_corrected_bundle_counts_the_effort_and_stores_it_with_the_round(job):
    engine, tmp, backend = job
    out, runs = tmp / "bundle", tmp / "runs" / "e"
    export_bundle(engine, "e", out, _detect)
    keys = [f["key"] for f in read_manifest(out)["frames"]]
    _correct(out, keys[0])
    result, table = import_bundle(engine, "e", out, runs)
    assert (result.imported, result.status) == ([keys[0]], "awaiting_labels")
    assert table.drop(columns="rank").to_dict("records") == [
        {"key": keys[0], "prelabels": 3, "labels": 3, "kept": 1, "moved": 1, "deleted": 1, "added": 1},
        {"key": "total", "prelabels": 3, "labels": 3, "kept": 1, "moved": 1, "deleted": 1, "added": 1},
    ]
    # The second frame corrected in the labeling tool: its Supervisely annotation, one box
    # removed and the others kept, read back from the project.
    ann_path = out / "supervisely" / "ds0" / "ann" / f"{keys[1].replace('/', '_')}.pcd.json"
    ann = json.loads(ann_path.read_text())
    ann["figures"] = ann["figures"][:2]
    ann_path.write_text(json.dumps(ann))
    # The last frame: accepted as it came (an empty frame of the annotators would be []).
    (out / "labels" / f"{keys[2]}.txt").write_text((out / "prelabels" / f"{keys[2]}.txt").read_text())
    result, table = import_bundle(engine, "e", out, runs, supervisely=out / "supervisely", cost=CostSettings())
    assert (sorted(result.imported), result.missing, result.status) == (sorted(keys[1:]), [], "labeled")
    assert table[["kept", "moved", "deleted", "added"]].values.tolist() == [
        [1, 1, 1, 1], [2, 0, 1, 0], [3, 0, 0, 0], [6, 1, 2, 1]]
    # 8 final boxes drawn from nothing: 720 s; checking 9 pre-labels and drawing 1: 216 s.
    assert table["hours_saved"].iloc[-1] == pytest.approx(504 / 3600)
    stored = pd.read_csv(runs / "round_001_effort.csv")
    assert stored["key"].tolist() == [*keys, "total"]
    assert stored.equals(pd.read_csv(out / "effort.csv"))
    assert run_round(engine, "e", backend).status == "done"
    with pytest.raises(AlworkError, match="no such round of 'e' is waiting for labels"):
        import_bundle(engine, "e", out, runs)


def test_export_refuses_a_folder_that_holds_something_else(job):
    engine, tmp, _ = job
    other = tmp / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(AlworkError, match="is not empty and holds no manifest.json"):
        export_bundle(engine, "e", other, _detect)
    assert [p.name for p in other.iterdir()] == ["notes.txt"]
    with pytest.raises(AlworkError, match="is not a labeling bundle"):
        import_bundle(engine, "e", other, tmp / "runs")
    assert not (tmp / "runs").exists()


# The tiny experiment, its pool of 4 frames labeled by people (a bundle each round).
PEOPLE = tiny(EXPERIMENT, model={"rpn_pre_nms_top_n_test": 200, "rpn_post_nms_top_n_test": 20},
              train={"steps": 2, "checkpoint_every": DROP}, data={"pool_urban": 4},
              al={"label_source": "people", "batch_frames": 2, "epochs": DROP, "min_steps": DROP})


@pytest.mark.slow
def test_cli_exports_a_bundle_with_the_detectors_prelabels_and_imports_it(tmp_path, capsys, monkeypatch):
    from alwork.cli import main

    monkeypatch.chdir(tmp_path)  # runs/ goes here
    cfg = write_tiny(tmp_path / "tiny.toml", PEOPLE)
    db = f"sqlite:///{tmp_path / 'al.sqlite'}"
    assert main(["init", "t", "--config", str(cfg), "--db", db]) == 0
    assert main(["round", "t", "--db", db]) == 0
    capsys.readouterr()
    assert main(["export", "t", "--bundle", "job", "--db", db]) == 0
    out = capsys.readouterr().out
    assert "wrote the labeling job of 2 frames (" in out and "alwork import-labels t --bundle job" in out
    manifest = read_manifest(tmp_path / "job")
    assert manifest["prelabels_from"]["round"] == 0
    for f in manifest["frames"]:  # the count written is the count in the file
        _, names, _ = read_labels(tmp_path / "job" / "prelabels" / f"{f['key']}.txt",
                                  tmp_path / "job" / "calib" / f"{f['key']}.txt")
        assert len(names) == f["prelabels"]
    assert main(["import-labels", "t", "--bundle", "job", "--supervisely", "job/supervisely", "--db", db]) == 0
    out = capsys.readouterr().out
    assert "every query is labeled" in out and "effort on 2 frames:" in out
    assert (tmp_path / "runs" / "t" / "round_001_effort.csv").is_file()
    assert main(["import-labels", "t", "job", "--bundle", "job", "--db", db]) == 1
    assert "give either a label folder or --bundle DIR" in capsys.readouterr().err
