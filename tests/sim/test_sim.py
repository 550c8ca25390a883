"""The synthetic LiDAR world: scenes, ray caster, frames and the data set writer."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from alwork.data.dataset import KittiDataset
from alwork.errors import AlworkError, ConfigError
from alwork.geometry import iou_bev
from alwork.seeding import numpy_rng
from alwork.sim import (
    DOMAINS,
    HighwayConfig,
    LidarConfig,
    Scene,
    UrbanConfig,
    VEHICLE_CLASSES,
    domain_config,
    render,
    sample_scene,
    simulate_frame,
    trace,
    write_dataset,
)
from alwork.sim.classes import CLASS_SIZES, MATERIAL_ID
from alwork.sim.layout import overlaps_any
from alwork.sim.sensor import ray_box_hits, ray_grid
from alwork.sim.writer import dataset_files, occlusion_level

GROUND_Z = -1.73
# A coarse sensor for tests that only need some rays (5 x fewer than the default).
COARSE = LidarConfig(beams=32, azimuth_resolution_deg=0.5)


def car(x: float, y: float, yaw: float = 0.0, name: str = "Car") -> np.ndarray:
    l, w, h = CLASS_SIZES[name].mean
    return np.array([x, y, GROUND_Z + h / 2, l, w, h, yaw])


def make_scene(names: list[str], boxes: list[np.ndarray]) -> Scene:
    return Scene(
        names=tuple(names),
        boxes=np.array(boxes, dtype=np.float64).reshape(-1, 7),
        materials=np.full(len(names), MATERIAL_ID["paint_mid"]),
        ground_z=GROUND_Z,
    )


def quiet(**overrides) -> LidarConfig:
    """A noiseless sensor: counts then depend on geometry alone."""
    base = dict(range_noise=0.0, dropout=0.0, dropout_far=0.0, intensity_noise=0.0)
    return LidarConfig(**{**base, **overrides})


# --------------------------------------------------------------------------- frames


def test_frame_is_reproducible_bit_for_bit_and_differs_by_index():
    cfg = UrbanConfig()
    a = simulate_frame(cfg, COARSE, seed=3, index=5)
    b = simulate_frame(cfg, COARSE, seed=3, index=5)
    c = simulate_frame(cfg, COARSE, seed=3, index=6)
    assert a.points.dtype == np.float32 and a.points.shape[1] == 4
    assert a.points.tobytes() == b.points.tobytes()
    assert np.array_equal(a.point_object, b.point_object)
    assert np.array_equal(a.boxes, b.boxes) and a.names == b.names
    assert a.points.shape != c.points.shape or not np.array_equal(a.points, c.points)
    assert not (a.boxes.shape == c.boxes.shape and np.allclose(a.boxes, c.boxes))


def test_range_noise_slope_grows_the_range_error_with_range():
    """sigma(r) = range_noise + slope * r: with range_noise 0 and slope 0.01, a car's returns
    scatter about 0.1 m at 10 m and 0.4 m at 40 m along the ray; slope 0 is the old sensor."""
    from alwork.sim.sensor import sample_returns

    scene = make_scene(["Car", "Car"], [car(10.0, 0.0), car(40.0, 8.0)])
    spread = {}
    for slope in (0.0, 0.01):
        cfg = quiet(range_noise_slope=slope)
        tr = trace(scene, cfg)
        points, index = sample_returns(tr, scene, cfg, numpy_rng(0, "range noise"))
        exact, _ = sample_returns(tr, scene, quiet(), numpy_rng(0, "range noise"))
        error = np.linalg.norm(points[:, :3], axis=1) - np.linalg.norm(exact[:, :3], axis=1)
        spread[slope] = [float(np.std(error[index == k])) for k in (0, 1)]
    assert spread[0.0] == [0.0, 0.0]
    near, far = spread[0.01]
    assert near == pytest.approx(0.1, rel=0.25) and far == pytest.approx(0.4, rel=0.25)
    with pytest.raises(ConfigError, match="noise"):
        LidarConfig(range_noise_slope=-0.1)


def test_ground_points_lie_on_the_ground_and_intensity_is_in_unit_range():
    frame = simulate_frame(HighwayConfig(), LidarConfig(), seed=0, index=1)
    ground = frame.points[frame.point_object == -1]
    objects = frame.points[frame.point_object >= 0]
    assert len(ground) > 10_000 and len(objects) > 100
    np.testing.assert_allclose(ground[:, 2], GROUND_Z, atol=0.05)
    assert objects[:, 2].min() > GROUND_Z - 0.1
    assert np.hypot(frame.points[:, 0], frame.points[:, 1]).max() < 120.5
    intensity = frame.points[:, 3]
    assert intensity.min() >= 0.0 and intensity.max() <= 1.0 and intensity.std() > 0.01
    # The front half only: the default field of view is 180 degrees.
    assert frame.points[:, 0].min() > -0.5


def test_points_per_car_fall_with_distance():
    counts = []
    for x in (10.0, 30.0, 50.0):
        frame = render(make_scene(["Car"], [car(x, 3.0, 0.3)]), LidarConfig(), numpy_rng(0, "t"))
        counts.append(int(frame.num_points[0]))
        assert frame.occlusion[0] == 0.0
        np.testing.assert_allclose(frame.distance[0], np.hypot(x, 3.0))
    near, mid, far = counts
    assert near > 5 * mid and mid > 2 * far and far > 0


def test_car_behind_car_is_occluded():
    front, behind, van = car(15.0, 0.0), car(25.0, 0.0), car(35.0, 0.0, name="Van")
    scene = make_scene(["Car", "Car", "Van"], [front, behind, van])
    frame = render(scene, quiet(), numpy_rng(0, "t"))
    alone = [render(make_scene([scene.names[k]], [scene.boxes[k]]), quiet(), numpy_rng(0, "t"))
             for k in range(3)]
    assert frame.occlusion[0] == 0.0 and frame.num_points[0] == alone[0].num_points[0] > 200
    # The sensor (above the roofs) sees only a sliver of the rear car's roof.
    assert frame.occlusion[1] > 0.8
    assert frame.num_points[1] < 0.2 * alone[1].num_points[0]
    # The taller van farther back shows its upper part over both cars.
    assert 0.3 < frame.occlusion[2] < frame.occlusion[1]
    for k in range(3):  # the noiseless sensor returns every unobstructed ray of a lone box
        assert frame.unobstructed_rays[k] == alone[k].num_points[0]
        np.testing.assert_allclose(frame.occlusion[k],
                                   1 - frame.num_points[k] / alone[k].num_points[0])


def test_labels_hold_only_labeled_classes_and_consistent_truth():
    frame = simulate_frame(UrbanConfig(), COARSE, seed=1, index=0)
    assert set(frame.names) <= {"Car", "Van", "Truck", "Pedestrian", "Cyclist"}
    assert {"Wall", "Pole"} <= set(frame.scene.names)
    hits = np.bincount(frame.point_object[frame.point_object >= 0],
                       minlength=len(frame.scene.names))
    assert np.array_equal(frame.num_points, hits[frame.scene_index])
    assert ((frame.occlusion >= 0) & (frame.occlusion <= 1)).all()
    # The camera looks forward: objects behind the sensor are never in its field of view.
    assert not frame.in_fov[frame.boxes[:, 0] < 0].any()
    assert frame.in_fov[(frame.boxes[:, 0] > 10) & (np.abs(frame.boxes[:, 1]) < 3)].all()


# --------------------------------------------------------------------------- scenes


@pytest.mark.parametrize("domain", sorted(DOMAINS))
def test_no_two_objects_overlap(domain):
    cfg = domain_config(domain, {})
    for i in range(10):
        scene = sample_scene(cfg, numpy_rng(11, "overlap", i))
        iou = iou_bev(scene.boxes, scene.boxes)
        np.fill_diagonal(iou, 0.0)
        assert iou.max() == 0.0, f"scene {i}: overlap between objects"
        # Nothing stands where the ego vehicle (and its sensor) is.
        assert not overlaps_any(np.array([-0.9, 0, 0, 4.5, 1.9, 1, 0]), scene.boxes)
        assert np.allclose(scene.boxes[:, 2] - scene.boxes[:, 5] / 2, GROUND_Z)


def vehicles(cfg, n: int) -> tuple[np.ndarray, list[str]]:
    yaws, names = [], []
    for i in range(n):
        scene = sample_scene(cfg, numpy_rng(5, "heading", i))
        keep = [k for k, name in enumerate(scene.names) if name in VEHICLE_CLASSES]
        yaws += list(scene.boxes[keep, 6])
        names += list(scene.names)
    return np.array(yaws), names


def test_highway_vehicles_head_along_the_road_both_ways():
    yaws, names = vehicles(HighwayConfig(), 10)
    assert len(yaws) > 50
    assert np.abs(np.sin(yaws)).max() < np.sin(np.deg2rad(10))
    assert (np.cos(yaws) > 0).sum() > 10 and (np.cos(yaws) < 0).sum() > 10
    assert {"Car", "Van", "Truck", "Rail"} <= set(names)
    assert not {"Pedestrian", "Cyclist"} & set(names)


def test_urban_has_vulnerable_road_users_and_varied_headings():
    yaws, names = vehicles(UrbanConfig(), 10)
    assert {"Pedestrian", "Cyclist", "Wall", "Pole"} <= set(names)
    across = np.abs(np.sin(yaws)) > 0.5  # perpendicular, angled or on the cross street
    assert 0.1 < across.mean() < 0.6


def test_highway_vehicles_stay_in_the_configured_x_range():
    cfg = HighwayConfig(vehicle_x_range=(20.0, 40.0))
    scene = sample_scene(cfg, numpy_rng(0, "x"))
    keep = [k for k, name in enumerate(scene.names) if name in VEHICLE_CLASSES]
    xs = scene.boxes[keep, 0]
    assert len(xs) > 3 and xs.min() >= 20.0 and xs.max() <= 40.0


# --------------------------------------------------------------------------- ray caster


def test_ray_box_hits_lie_on_the_box_surface():
    box = np.array([8.0, 1.5, -1.0, 4.0, 1.8, 1.5, 0.6])
    grid = ray_grid(LidarConfig(beams=40, azimuth_resolution_deg=1.0))
    t, cos_inc, hit = ray_box_hits(box, grid.cos_el, grid.sin_el, grid.azimuth)
    dirs = grid.directions()  # [E, A, 3]
    assert 50 < hit.sum() < hit.size

    def local(p: np.ndarray) -> np.ndarray:
        """Points [..., 3] in the box frame, relative to its centre."""
        c, s = np.cos(box[6]), np.sin(box[6])
        d = p - box[:3]
        return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1],
                         d[..., 2]], axis=-1)

    def inside(p: np.ndarray, grow: float) -> np.ndarray:
        return (np.abs(local(p)) <= box[3:6] / 2 + grow).all(axis=-1)

    entry = dirs[hit] * t[hit][:, None]
    assert inside(entry, 1e-6).all() and not inside(entry, -1e-6).any()
    assert not inside(dirs[hit] * (t[hit][:, None] - 1e-3), 0.0).any()  # nothing before it
    # Incidence: the entry face is the one the entry point lies on; its normal is that axis.
    face = np.argmax(np.abs(local(entry)) / (box[3:6] / 2), axis=-1)
    dir_local = local(dirs[hit] + box[:3])
    expected = np.abs(dir_local[np.arange(len(face)), face])
    np.testing.assert_allclose(cos_inc[hit], expected, atol=1e-9)
    # Rays called misses do not pass through the box anywhere (it lies within 14 m).
    steps = np.arange(0.0, 14.0, 0.01)
    missed = dirs[~hit]
    assert not inside(missed[:, None, :] * steps[None, :, None], 0.0).any()


@pytest.mark.parametrize("fov, resolution", [(180.0, 0.4), (360.0, 1.0)])
def test_wedge_caster_equals_dense_caster(fov, resolution):
    names = ["Car", "Car", "Van", "Wall", "Pedestrian", "Truck", "Car"]
    boxes = [
        car(12.0, 0.0, 0.1),  # straddles azimuth 0
        car(0.5, 6.0, 1.2),  # straddles the edge of the 180 degree field of view
        car(20.0, -4.0, 2.5, name="Van"),
        np.array([30.0, 9.0, 3.27, 40.0, 2.0, 10.0, 0.05]),  # a long tall wall
        car(6.0, -2.5, -0.4, name="Pedestrian"),
        car(-15.0, 0.3, 0.0, name="Truck"),  # behind: straddles +-180 degrees
        car(130.0, 0.0, 0.0),  # beyond max range
    ]
    scene = make_scene(names, boxes)
    cfg = LidarConfig(horizontal_fov_deg=fov, azimuth_resolution_deg=resolution)
    fast, dense = trace(scene, cfg), trace(scene, cfg, wedges=False)
    assert np.array_equal(fast.index, dense.index)
    assert np.array_equal(fast.range, dense.range)
    assert np.array_equal(fast.unobstructed, dense.unobstructed)
    assert np.array_equal(fast.visible, dense.visible)
    seen = fast.visible > 0
    assert seen[:5].all() and not seen[6]
    assert seen[5] == (fov == 360.0)


def test_wedge_caster_equals_dense_caster_on_a_sampled_scene():
    scene = sample_scene(UrbanConfig(), numpy_rng(2, "dense"))
    cfg = LidarConfig(beams=32, azimuth_resolution_deg=1.0)
    fast, dense = trace(scene, cfg), trace(scene, cfg, wedges=False)
    assert np.array_equal(fast.index, dense.index)
    assert np.array_equal(fast.range, dense.range)
    assert np.array_equal(fast.unobstructed, dense.unobstructed)


def test_sensor_noise_and_dropout():
    scene = make_scene(["Car"], [car(10.0, 0.0)])
    clean = render(scene, quiet(), numpy_rng(0, "t"))
    noisy = render(scene, LidarConfig(dropout=0.3, dropout_far=0.0), numpy_rng(0, "t"))
    ratio = len(noisy.points) / len(clean.points)
    assert 0.65 < ratio < 0.75
    # Noiseless ground returns sit exactly on the ground plane.
    ground = clean.points[clean.point_object == -1]
    np.testing.assert_allclose(ground[:, 2], GROUND_Z, atol=1e-5)


def test_lidar_config_rejects_nonsense():
    with pytest.raises(ConfigError):
        LidarConfig(elevation_top_deg=-30.0)
    with pytest.raises(ConfigError):
        LidarConfig(dropout=0.8, dropout_far=0.5)
    assert LidarConfig().rays == 64 * 900


# --------------------------------------------------------------------------- configs


def test_domain_config_applies_overrides_and_rejects_unknowns():
    cfg = domain_config("highway", {"lanes_forward": 3, "class_mix": {"Car": 1.0}})
    assert cfg.lanes_forward == 3 and cfg.class_mix == {"Car": 1.0}
    with pytest.raises(ConfigError, match="highway.*urban"):
        domain_config("desert", {})
    with pytest.raises(ConfigError, match="unknown key"):
        domain_config("urban", {"lanes": 2})
    with pytest.raises(ConfigError, match="class_mix"):
        domain_config("urban", {"class_mix": {"Tram": 1.0}})
    with pytest.raises(ConfigError, match="pedestrians"):
        domain_config("urban", {"pedestrians": [5, 2]})


def test_occlusion_levels():
    levels = occlusion_level(np.array([0.0, 0.2, 0.3, 0.7, 1.0, 0.0]),
                             np.array([9, 9, 9, 9, 9, 0]), (0.25, 0.6))
    assert levels.tolist() == [0, 0, 1, 2, 2, 3]


# --------------------------------------------------------------------------- writer


def test_write_dataset_layout_and_manifest(tmp_path: Path):
    out = tmp_path / "urban"
    seen: list[int] = []
    manifest = write_dataset(out, "urban", 2, 4, UrbanConfig(), COARSE, progress=seen.append)
    assert seen == [1, 2]
    for folder, suffix in (("velodyne", "bin"), ("label_2", "txt"), ("calib", "txt"),
                           ("sim_gt", "json")):
        files = sorted(p.name for p in (out / "training" / folder).iterdir())
        assert files == [f"000000.{suffix}", f"000001.{suffix}"]
    # The layout alwork.sim.share links from a sibling is every file but the manifest.
    written = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert written == sorted([*dataset_files(2), "manifest.json"])
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk == manifest
    assert manifest["domain"] == "urban" and manifest["seed"] == 4 and manifest["frames"] == 2
    assert manifest["lidar_config"]["beams"] == 32
    assert manifest["domain_config"]["lane_width"] == UrbanConfig().lane_width
    assert manifest["alwork_version"] and manifest["created"]

    ds = KittiDataset(out)
    frame = simulate_frame(UrbanConfig(), COARSE, 4, 1)
    np.testing.assert_array_equal(ds.points("000001"), frame.points)
    boxes, names, extras = ds.labels("000001")
    assert names == list(frame.names)
    np.testing.assert_allclose(boxes, frame.boxes, atol=1e-6)
    assert set(extras.occluded.tolist()) <= {0, 1, 2, 3}
    gt = ds.sim_gt("000001")
    assert [g["num_points"] for g in gt] == frame.num_points.tolist()
    counts = {name: 0 for name in manifest["boxes_per_class"]}
    for fid in ds.frame_ids:
        for name in ds.labels(fid)[1]:
            counts[name] += 1
    assert counts == manifest["boxes_per_class"]
    assert manifest["mean_points_per_vehicle"] > 0


def test_write_dataset_refuses_non_empty_target_unless_overwrite(tmp_path: Path):
    out = tmp_path / "set"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(AlworkError, match="not empty"):
        write_dataset(out, "highway", 1, 0, None, COARSE)
    assert (out / "keep.txt").exists()
    write_dataset(out, "highway", 1, 0, None, COARSE, overwrite=True)
    assert not (out / "keep.txt").exists() and (out / "manifest.json").exists()
    with pytest.raises(ConfigError):
        write_dataset(tmp_path / "other", "urban", 1, 0, HighwayConfig(), COARSE)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set"]


def test_write_dataset_is_atomic(tmp_path: Path):
    def fail_on_second(done: int) -> None:
        if done == 2:
            raise RuntimeError("injected failure")

    with pytest.raises(RuntimeError, match="injected"):
        write_dataset(tmp_path / "set", "highway", 3, 0, None, COARSE, progress=fail_on_second)
    assert list(tmp_path.iterdir()) == []

    # A failed overwrite leaves the previous data set as it was.
    write_dataset(tmp_path / "set", "highway", 1, 0, None, COARSE)
    before = (tmp_path / "set" / "manifest.json").read_text()
    with pytest.raises(RuntimeError, match="injected"):
        write_dataset(tmp_path / "set", "highway", 3, 1, None, COARSE, progress=fail_on_second,
                      overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set"]
    assert (tmp_path / "set" / "manifest.json").read_text() == before
