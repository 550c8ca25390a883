"""Drives: persistent worlds over time, scenario mixes, their data sets and statistics."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import numpy as np
import pytest

from alwork.cli import main
from alwork.data.dataset import KittiDataset
from alwork.errors import ConfigError
from alwork.geometry import iou_bev
from alwork.data.kitti import read_labels
from alwork.seeding import numpy_rng
from alwork.sim import (
    SCENARIOS,
    VEHICLE_CLASSES,
    DriveConfig,
    HighwayConfig,
    LidarConfig,
    UrbanConfig,
    dataset_drive_stats,
    drive_config,
    drive_stats,
    sample_scenario,
    simulate_drive,
    write_dataset,
    write_drives,
)
from alwork.sim.drive import settle
from alwork.sim.drive_world import build_world
from alwork.sim.traffic import EGO, STATIC, VEHICLE

COARSE = LidarConfig(beams=32, azimuth_resolution_deg=1.0)  # 10 x fewer rays than the default
GROUND_Z = -1.73
ALL = [(sc, "urban") for sc in SCENARIOS["urban"]] + [(sc, "highway") for sc in SCENARIOS["highway"]]


def base(domain: str):
    return UrbanConfig() if domain == "urban" else HighwayConfig()


def drive(scenario: str, domain: str, frames: int = 6, interval: float = 0.5, seed: int = 1,
          density: tuple[float, float] | None = None):
    table = {"frames_per_drive": frames, "frame_interval": interval}
    if density is not None:  # a busy drive, whatever the seed draws
        table[scenario] = {"density": list(density)}
    return list(simulate_drive(base(domain), drive_config(table), COARSE, seed, 0, scenario))


def by_track(df) -> dict[int, int]:
    return {int(t): k for k, t in enumerate(df.frame.track_ids)}


# --------------------------------------------------------------------------- motion


@pytest.mark.parametrize("scenario, domain", [("urban_street", "urban"), ("highway", "highway"),
                                              ("queue", "urban")])
def test_track_ids_persist_and_advance_with_speed_times_interval(scenario, domain):
    interval = 0.5
    frames = drive(scenario, domain, frames=6, interval=interval, density=(0.9, 1.0))
    moved, kept = 0, []
    for a, b in zip(frames, frames[1:]):
        ta, tb = by_track(a), by_track(b)
        common = sorted(set(ta) & set(tb))
        kept.append(len(common) / len(ta))
        for t in common:
            i, j = ta[t], tb[t]
            # The same object: same class and size in both frames.
            assert a.frame.names[i] == b.frame.names[j]
            np.testing.assert_array_equal(a.world_boxes[i, 3:6], b.world_boxes[j, 3:6])
            if not (b.moving[j] and b.frame.names[j] in VEHICLE_CLASSES):
                continue
            step = b.world_boxes[j, :2] - a.world_boxes[i, :2]
            dist = float(np.hypot(*step))
            # World-frame displacement is the speed over the interval times the interval ...
            assert dist == pytest.approx(b.speeds[j] * interval, abs=1e-9)
            if dist > 1e-6:  # ... along the vehicle's heading (a lane, a few degrees askew)
                heading = np.array([np.cos(b.world_boxes[j, 6]), np.sin(b.world_boxes[j, 6])])
                assert step @ heading > 0.95 * dist
                moved += 1
        # The sensor frame is the world seen from the ego: shifted by the ego's x.
        np.testing.assert_allclose(b.frame.boxes[:, 0], b.world_boxes[:, 0] - b.ego_x, atol=1e-9)
    # Most of a frame is still there in the next (on a highway oncoming traffic flashes by).
    assert np.mean(kept) >= (0.7 if domain == "urban" else 0.5)
    cfg = DriveConfig().scenario(scenario)
    assert moved >= 10
    assert max(f.speeds.max(initial=0) for f in frames) <= max(cfg.vehicle_speed[1], cfg.ego_speed[1]) + 1e-9
    assert frames[-1].ego_x > frames[0].ego_x or scenario == "queue"


def test_free_vehicles_keep_their_desired_speed_and_the_ego_drives_on():
    cfg = DriveConfig()
    dw = build_world("highway", cfg, HighwayConfig(), numpy_rng(0, "t"), GROUND_Z)
    w, dt = dw.world, 0.5
    rng = numpy_rng(0, "m")
    settle(dw, cfg, rng)
    x0 = dw.ego_x()
    free_seen = 0
    for k in range(8):
        before, s_before = w.boxes.copy(), w.s.copy()
        movers = np.flatnonzero(w.alive & ((w.kind == VEHICLE) | (w.kind == EGO)))
        # Free: nothing ahead on its lane within twice the room a move at full speed needs.
        free = []
        for i in movers[w.kind[movers] == VEHICLE]:
            ahead = movers[(w.path[movers] == w.path[i]) & (s_before[movers] > s_before[i])]
            room = 2 * (w.headway[i] + (w.time_gap + dt) * w.v_des[i]) + 15.0
            if (s_before[ahead] - s_before[i] > room).all():
                free.append(i)
        w.step(k * dt, dt, rng)
        cars = movers[w.kind[movers] == VEHICLE]
        dist = np.hypot(*(w.boxes[cars, :2] - before[cars, :2]).T)
        np.testing.assert_allclose(dist, w.speed[cars] * dt, atol=1e-9)
        assert (w.speed[cars] <= w.v_des[cars] + 1e-9).all()
        np.testing.assert_allclose(w.speed[free], w.v_des[free], rtol=1e-12)
        free_seen += len(free)
    assert free_seen > 20
    assert dw.ego_x() - x0 > 8 * dt * 15.0


@pytest.mark.parametrize("scenario, domain", [("urban_street", "urban"), ("parking_lot", "urban"),
                                              ("on_ramp", "highway")])
def test_parked_objects_do_not_move_in_the_world_frame(scenario, domain):
    frames = drive(scenario, domain)
    parked = 0
    for a, b in zip(frames, frames[1:]):
        ta, tb = by_track(a), by_track(b)
        for t in set(ta) & set(tb):
            if not a.moving[ta[t]]:
                np.testing.assert_array_equal(a.world_boxes[ta[t]], b.world_boxes[tb[t]])
                parked += 1
    assert parked > 0 or domain == "highway"
    # Structure too: walls, poles and rails stand still (in the sensor frame they shift by
    # exactly the ego's motion).
    a, b = frames[0].frame.scene, frames[-1].frame.scene
    shift = frames[-1].ego_x - frames[0].ego_x
    walls = {tuple(np.round(box[[1, 3, 4, 5]], 9)): box[0] for n, box in zip(a.names, a.boxes)
             if n in ("Wall", "Rail", "Pole")}
    matched = 0
    for n, box in zip(b.names, b.boxes):
        key = tuple(np.round(box[[1, 3, 4, 5]], 9))
        if n in ("Wall", "Rail", "Pole") and key in walls:
            assert box[0] == pytest.approx(walls[key] - shift, abs=1e-9)
            matched += 1
    assert matched > 0


@pytest.mark.parametrize("scenario, domain", ALL)
def test_no_two_objects_overlap_at_any_frame(scenario, domain):
    cfg = DriveConfig(frames_per_drive=8, warmup=1.0)
    dw = build_world(scenario, cfg, base(domain), numpy_rng(3, "overlap", scenario), GROUND_Z)
    w, rng = dw.world, numpy_rng(3, "motion")
    settle(dw, cfg, rng)
    near = None
    for k in range(cfg.frames_per_drive):
        if k:
            w.step((k - 1) * cfg.frame_interval, cfg.frame_interval, rng)
        # Everything near the ego, the ego included (it is a box others must avoid too).
        alive = np.flatnonzero(w.alive)
        near = alive[np.abs(w.boxes[alive, 0] - dw.ego_x() - 30.0) < 70.0]
        iou = iou_bev(w.boxes[near], w.boxes[near])
        np.fill_diagonal(iou, 0.0)
        assert iou.max() == 0.0, f"{scenario} frame {k}: objects overlap"
        assert np.allclose(w.boxes[near, 2] - w.boxes[near, 5] / 2, GROUND_Z)
    assert (w.kind[near] == EGO).sum() == 1 and (w.kind[near] != STATIC).sum() > 1
    # The rendered frames hold no overlap either, and only labeled or structure classes.
    for f in drive(scenario, domain, frames=3):
        iou = iou_bev(f.frame.scene.boxes, f.frame.scene.boxes)
        np.fill_diagonal(iou, 0.0)
        assert iou.max() == 0.0 and "Ego" not in f.frame.scene.names


def test_drive_is_reproducible_and_drives_differ():
    a = drive("arterial", "urban", frames=3)
    b = drive("arterial", "urban", frames=3)
    c = list(simulate_drive(UrbanConfig(), DriveConfig(frames_per_drive=3), COARSE, 1, 1, "arterial"))
    for x, y in zip(a, b):
        assert x.frame.points.tobytes() == y.frame.points.tobytes()
        assert np.array_equal(x.frame.track_ids, y.frame.track_ids)
    assert a[0].frame.boxes.shape != c[0].frame.boxes.shape or \
        not np.allclose(a[0].frame.boxes, c[0].frame.boxes)


# --------------------------------------------------------------------------- scenario mix


def test_scenario_shares_match_the_config_within_sampling_error():
    shares = {"urban_street": 0.5, "arterial": 0.3, "intersection": 0.15, "parking_lot": 0.05,
              "queue": 0.0}
    cfg = drive_config({"urban_shares": shares})
    n = 4000
    drawn = [sample_scenario(cfg, "urban", 7, d) for d in range(n)]
    for name, p in shares.items():
        count = drawn.count(name)
        sigma = np.sqrt(n * p * (1 - p))
        assert abs(count - n * p) <= 4 * sigma + 1e-9, (name, count, n * p)
    assert drawn.count("queue") == 0
    # The defaults are skewed: ordinary roads most of the time, the hard types rare.
    default = DriveConfig().shares("urban")
    assert default["urban_street"] + default["arterial"] >= 0.75
    assert max(default["parking_lot"], default["queue"], default["intersection"]) <= 0.1
    assert abs(sum(DriveConfig().shares("highway").values()) - 1.0) < 1e-12
    # A drive's scenario does not depend on the others (its own stream).
    assert sample_scenario(cfg, "urban", 7, 123) == drawn[123]


@pytest.mark.parametrize("table, message", [
    ({"urban_shares": {"urban_street": -0.1, "arterial": 1.0}}, "urban_street: must be >= 0"),
    ({"urban_shares": {"urban_street": 0.0}}, "sum to zero"),
    ({"urban_shares": {"tunnel": 1.0}}, "unknown scenario type 'tunnel'"),
    ({"highway_shares": {"parking_lot": 1.0}}, "unknown scenario type 'parking_lot' for highway"),
    ({"frames_per_drive": 0}, "frames_per_drive: must be >= 1"),
    ({"frame_interval": 0.0}, "frame_interval: must be > 0"),
    ({"frame_interval": -0.5}, "frame_interval: must be > 0"),
    ({"parking_lot": {"fill": [0.5, 1.5]}}, "parking_lot.fill"),
    ({"queue": {"ego_speed": [-1.0, 2.0]}}, "queue.ego_speed: must be non-negative"),
])
def test_drive_config_refuses_bad_values_naming_the_key(table, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        drive_config(table)


# --------------------------------------------------------------------------- data sets


def test_write_drives_manifest_frame_info_and_sim_gt(tmp_path: Path):
    cfg = DriveConfig(frames_per_drive=3, frame_interval=0.25)
    seen: list[int] = []
    manifest = write_drives(tmp_path / "d", "urban", 2, 5, None, cfg, COARSE, seen.append,
                            first_drive=4)
    assert seen == list(range(1, 7))
    assert json.loads((tmp_path / "d" / "manifest.json").read_text()) == manifest
    info = manifest["frame_info"]
    assert [e["frame_id"] for e in info] == [f"{i:06d}" for i in range(6)]
    assert [e["drive_id"] for e in info] == [4, 4, 4, 5, 5, 5]
    assert [e["index_in_drive"] for e in info] == [0, 1, 2] * 2
    assert [e["time"] for e in info] == [0.0, 0.25, 0.5] * 2
    assert [e["scenario"] for e in info] == [sample_scenario(cfg, "urban", 5, d) for d in (4, 4, 4, 5, 5, 5)]
    assert manifest["frames"] == 6 and manifest["drives"] == 2 and manifest["first_drive"] == 4
    assert manifest["frames_per_drive"] == 3 and manifest["frame_interval"] == 0.25
    assert manifest["drive_config"]["urban_shares"] == DriveConfig().urban_shares
    assert sum(manifest["scenario_drives"].values()) == 2
    frames = list(simulate_drive(UrbanConfig(), cfg, COARSE, 5, 5))
    gt = json.loads((tmp_path / "d" / "training" / "sim_gt" / "000004.json").read_text())
    assert [g["track_id"] for g in gt] == frames[1].frame.track_ids.tolist()
    assert (tmp_path / "d" / "training" / "velodyne" / "000004.bin").read_bytes() == \
        frames[1].frame.points.tobytes()
    for folder in ("velodyne", "label_2", "calib", "sim_gt"):
        assert len(list((tmp_path / "d" / "training" / folder).iterdir())) == 6
    # Downstream code reads drive frames as it reads i.i.d. ones.
    ds = KittiDataset(tmp_path / "d")
    boxes, names, _ = ds.labels("000004")
    assert names == list(frames[1].frame.names)
    np.testing.assert_allclose(boxes, frames[1].frame.boxes, atol=1e-6)
    np.testing.assert_array_equal(ds.points("000004"), frames[1].frame.points)


def test_iid_frame_info_makes_every_frame_its_own_drive(tmp_path: Path):
    manifest = write_dataset(tmp_path / "h", "highway", 2, 0, None, COARSE)
    assert manifest["frame_info"] == [
        {"frame_id": f"00000{i}", "drive_id": i, "index_in_drive": 0, "time": 0.0,
         "scenario": "highway"} for i in range(2)]
    gt = json.loads((tmp_path / "h" / "training" / "sim_gt" / "000001.json").read_text())
    assert [g["track_id"] for g in gt] == list(range(len(gt)))


# Digests of i.i.d. data sets written by the code before drives existed (the same seeds,
# configs and sensor), with sim_gt's new track_id and the manifest's new frame_info, its
# creation time, version and the sensor's new range_noise_slope (at 0) left out:
# everything else must be byte for byte the same.
IID_DIGESTS = {
    ("urban", 4, 3): {
        "calib/000000.txt": "d611b5c76b953f93", "calib/000001.txt": "d611b5c76b953f93",
        "calib/000002.txt": "d611b5c76b953f93", "label_2/000000.txt": "907473ccebf3e309",
        "label_2/000001.txt": "e54ab32842b142e7", "label_2/000002.txt": "2d09fff69a06e6bb",
        "sim_gt/000000.json": "28b007b36d69f3e2", "sim_gt/000001.json": "7677a18a2a60b20c",
        "sim_gt/000002.json": "e55d00a8ddb938bb", "velodyne/000000.bin": "c8d0f2748cd3bdac",
        "velodyne/000001.bin": "dbef18595239db31", "velodyne/000002.bin": "23230835f91b1658",
        "manifest": "99eb70a710c3fe38",
    },
    ("highway", 9, 2): {
        "calib/000000.txt": "d611b5c76b953f93", "calib/000001.txt": "d611b5c76b953f93",
        "label_2/000000.txt": "6402638575c56f7b", "label_2/000001.txt": "0a7da87d4338bbe3",
        "sim_gt/000000.json": "6024cb58c2fb1c82", "sim_gt/000001.json": "938ea6fa14e37e09",
        "velodyne/000000.bin": "92cecb9e693d4ccb", "velodyne/000001.bin": "4d9443b4dcdedf69",
        "manifest": "cde32731c9794fa2",
    },
}


def digests(out: Path) -> dict[str, str]:
    result = {}
    for path in sorted((out / "training").rglob("*")):
        if not path.is_file():
            continue
        data = path.read_bytes()
        if path.parent.name == "sim_gt":  # as the old writer wrote it: without track_id
            data = re.sub(rb', "track_id": \d+\}', b"}", data)
        result[str(path.relative_to(out / "training"))] = hashlib.sha256(data).hexdigest()[:16]
    manifest = json.loads((out / "manifest.json").read_text())
    for key in ("created", "frame_info", "alwork_version"):
        manifest.pop(key)
    # A sensor setting added later, at the default that keeps the old sensor.
    assert manifest["lidar_config"].pop("range_noise_slope") == 0.0
    result["manifest"] = hashlib.sha256(json.dumps(manifest, sort_keys=True).encode()).hexdigest()[:16]
    return result


# label_2 is left out of the byte comparison: it is sim_gt's boxes taken into the camera
# frame through numpy's BLAS, whose last bit depends on the CPU (FMA, vector width), and
# KITTI text carries every bit (on this project's second machine one value of one
# urban frame differed). sim_gt (the boxes in full precision), the point clouds and the
# calib files pin the scenes bit for bit; the labels are checked against sim_gt instead.
MACHINE_DEPENDENT = ("label_2/",)


@pytest.mark.parametrize("domain, seed, frames", sorted(IID_DIGESTS))
def test_iid_mode_writes_what_it_wrote_before_drives(tmp_path: Path, domain, seed, frames):
    write_dataset(tmp_path / "set", domain, frames, seed, None,
                  LidarConfig(beams=32, azimuth_resolution_deg=0.5))
    golden = {k: v for k, v in IID_DIGESTS[(domain, seed, frames)].items() if not k.startswith(MACHINE_DEPENDENT)}
    got = digests(tmp_path / "set")
    assert {k: v for k, v in got.items() if not k.startswith(MACHINE_DEPENDENT)} == golden
    assert sorted(k for k in got if k.startswith("label_2/")) == [f"label_2/{i:06d}.txt" for i in range(frames)]
    # Each label file holds sim_gt's objects, in order, boxes within float rounding.
    training = tmp_path / "set" / "training"
    for i in range(frames):
        boxes, names, _ = read_labels(training / "label_2" / f"{i:06d}.txt", training / "calib" / f"{i:06d}.txt")
        truth = json.loads((training / "sim_gt" / f"{i:06d}.json").read_text())
        assert names == [o["name"] for o in truth]
        np.testing.assert_allclose(boxes, np.array([o["box"] for o in truth]).reshape(-1, 7), rtol=0, atol=1e-9)


# --------------------------------------------------------------------------- command line


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_sim_drives_on_the_command_line(tmp_path: Path, capsys):
    (tmp_path / "coarse.toml").write_text("[sim.lidar]\nbeams = 32\nazimuth_resolution_deg = 1.0\n")
    out = tmp_path / "drives"
    code, stdout, _ = run(capsys, "sim", "--drives", "2", "--frames-per-drive", "2", "--frame-interval",
                          "0.2", "--domain", "highway", "--shares", "on_ramp=1", "--seed", "3",
                          "--out", str(out), "--config", str(tmp_path / "coarse.toml"))
    assert code == 0 and "2 drives x 2 frames" in stdout and "on_ramp 2" in stdout
    manifest = json.loads((out / "manifest.json").read_text())
    assert [e["scenario"] for e in manifest["frame_info"]] == ["on_ramp"] * 4
    assert [e["time"] for e in manifest["frame_info"]] == [0.0, 0.2, 0.0, 0.2]


@pytest.mark.parametrize("argv, message", [
    (["--shares", "urban_street=-1,arterial=1"], "urban_shares.urban_street: must be >= 0"),
    (["--shares", "urban_street=0,arterial=0"], "sum to zero"),
    (["--shares", "tunnel=1"], "unknown scenario type 'tunnel'"),
    (["--shares", "urban_street"], "--shares: expected name=share pairs"),
    (["--frames-per-drive", "0"], "frames_per_drive: must be >= 1, got 0"),
    (["--frame-interval", "0"], "frame_interval: must be > 0"),
    (["--frame-interval", "-0.5"], "frame_interval: must be > 0"),
    (["--frames", "3"], "--frames and --drives"),
])
def test_bad_drive_input_gives_one_line_exit_1_and_writes_nothing(tmp_path: Path, capsys, argv,
                                                                  message):
    code, stdout, err = run(capsys, "sim", "--drives", "2", "--out", str(tmp_path / "x"), *argv)
    assert code == 1
    assert err.count("\n") == 1 and err.startswith("error: ") and message in err
    assert list(tmp_path.iterdir()) == []


def test_drive_flags_need_drives(tmp_path: Path, capsys):
    code, _, err = run(capsys, "sim", "--frames", "1", "--frame-interval", "1", "--out", str(tmp_path / "x"))
    assert code == 1 and "--frame-interval: only with --drives" in err
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- statistics


def test_drive_stats_by_hand():
    car = lambda x, yaw, t: {"name": "Car", "box": [x, 0.0, -1.0, 4.0, 1.8, 1.5, yaw], "track_id": t}
    ped = {"name": "Pedestrian", "box": [5.0, 2.0, -1.0, 0.8, 0.6, 1.7, 0.0], "track_id": 9}
    info = [{"drive_id": 0, "index_in_drive": 0, "scenario": "a"},
            {"drive_id": 0, "index_in_drive": 1, "scenario": "a"},
            {"drive_id": 1, "index_in_drive": 0, "scenario": "b"}]
    gt = [[car(10, 0.0, 1), car(20, 1.5, 2), ped, car(70, 0.0, 3)],  # the last is off the grid
          [car(11, 0.0, 1), car(21, 1.5, 2)],
          [car(10, 3.1, 1)]]
    s = drive_stats(info, gt)
    assert s.pairs == 1 and s.next_share == pytest.approx(2 / 4)
    assert s.per_scenario["a"].vehicles_mean == 2.0 and s.per_scenario["a"].vehicles_cv == 0.0
    assert s.per_scenario["a"].non_aligned_mean == 0.5
    assert s.per_scenario["b"].non_aligned_mean == 0.0  # heading pi is along the road
    assert s.overall.vehicles_mean == pytest.approx(5 / 3)
    assert s.overall.vehicles_cv == pytest.approx(np.std([2, 2, 1]) / (5 / 3))
    with pytest.raises(ValueError):
        drive_stats(info, gt[:2])


def test_drives_are_redundant_and_iid_frames_are_not(tmp_path: Path):
    write_drives(tmp_path / "d", "urban", 2, 0, None,
                 DriveConfig(frames_per_drive=4, urban_shares={"urban_street": 1.0}), COARSE)
    s = dataset_drive_stats(tmp_path / "d")
    assert s.pairs == 6 and s.next_share >= 0.7
    assert set(s.per_scenario) == {"urban_street"} and s.overall.frames == 8
    write_dataset(tmp_path / "i", "urban", 2, 0, None, COARSE)
    assert dataset_drive_stats(tmp_path / "i").pairs == 0
