"""The KITTI reader and writer: calibration, points, labels and projection, by hand and
on the three real frames (``kitti_dir``)."""

from pathlib import Path

import numpy as np
import pytest

from alwork.data import kitti
from alwork.errors import AlworkError, DataError
from alwork.geometry import points_in_boxes
from alwork.data.kitti import Calib, LabelExtras

FRAMES = ("000000", "000001", "000002")



def ideal_calib(tr_offset=(0.0, 0.0, 0.0)) -> Calib:
    """Camera = LiDAR axes permuted (x_cam = -y, y_cam = -z, z_cam = x), no rectification."""
    tr = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    p2 = np.array([[900.0, 0.0, 600.0, 0.0], [0.0, 900.0, 180.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    return Calib(P2=p2, R0_rect=np.eye(3), Tr_velo_to_cam=np.column_stack([tr, tr_offset]))


def rot_z(phi: float) -> np.ndarray:
    c, s = np.cos(phi), np.sin(phi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def label_line(name="Car", hwl=(1.5, 1.6, 4.0), loc=(1.0, 2.0, 10.0), ry=0.0, extra=""):
    h, w, l = hwl
    x, y, z = loc
    return f"{name} 0.00 0 0.10 100 120 200 220 {h} {w} {l} {x} {y} {z} {ry}{extra}\n"


# --------------------------------------------------------------------------- the kitti_dir fixture

_USES_KITTI_DIR = "def test_reads_frames(kitti_dir):\n    assert kitti_dir.is_dir()\n"


def _kitti_dir_session(pytester, monkeypatch, tmp_path, ci: str | None):
    """A pytest session with this suite's conftest and one test asking for ``kitti_dir``,
    pointed at an empty folder."""
    pytester.makeconftest(Path(__file__).parents[1].joinpath("conftest.py").read_text())
    pytester.makepyfile(_USES_KITTI_DIR)
    empty = tmp_path / "no_kitti"
    empty.mkdir()
    monkeypatch.setenv("ALWORK_KITTI_DIR", str(empty))
    if ci is None:
        monkeypatch.delenv("CI", raising=False)
    else:
        monkeypatch.setenv("CI", ci)
    return pytester.runpytest_inprocess("-p", "no:cacheprovider", "-rs"), empty


def test_missing_kitti_data_fails_the_run_under_ci(pytester, monkeypatch, tmp_path):
    """In CI the real frames are always there; their absence must turn the run red."""
    result, empty = _kitti_dir_session(pytester, monkeypatch, tmp_path, ci="true")
    result.assert_outcomes(errors=1)
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    result.stdout.fnmatch_lines([f"*real KITTI frames not found at {empty}*CI is set*"])


@pytest.mark.parametrize("ci", [None, ""])
def test_missing_kitti_data_skips_off_ci(pytester, monkeypatch, tmp_path, ci):
    """On a developer's machine (CI unset or empty) the real-data tests skip, saying where
    they looked."""
    result, empty = _kitti_dir_session(pytester, monkeypatch, tmp_path, ci=ci)
    result.assert_outcomes(skipped=1)
    assert result.ret == pytest.ExitCode.OK
    result.stdout.fnmatch_lines([f"*SKIPPED*real KITTI frames not found at {empty} (from ALWORK_KITTI_DIR)"])


def test_ci_finds_the_shared_folder_beside_a_fresh_clone(pytester, monkeypatch, tmp_path):
    """CI's layout: the project cloned into a folder, the shared folder linked beside it
    as ../shared. Without ALWORK_KITTI_DIR the fixture must find the frames there."""
    training = tmp_path / "real_shared" / "data" / "kitti" / "training"
    (training / "velodyne").mkdir(parents=True)
    (pytester.path / "shared").symlink_to(tmp_path / "real_shared")
    tests = pytester.mkdir("project").joinpath("tests")
    tests.mkdir()
    tests.joinpath("conftest.py").write_text(Path(__file__).parents[1].joinpath("conftest.py").read_text())
    tests.joinpath("test_uses_kitti.py").write_text(
        _USES_KITTI_DIR + f"    assert kitti_dir.samefile({str(training)!r})\n")
    monkeypatch.delenv("ALWORK_KITTI_DIR", raising=False)
    monkeypatch.setenv("CI", "true")
    result = pytester.runpytest_inprocess(str(tests), "-p", "no:cacheprovider")
    result.assert_outcomes(passed=1)


# --------------------------------------------------------------------------- calibration


def test_ideal_calib_maps_axes_by_hand():
    calib = ideal_calib(tr_offset=(0.5, -0.2, 0.1))
    rect = calib.lidar_to_rect(np.array([[10.0, 2.0, -1.0]]))
    np.testing.assert_allclose(rect, [[-2.0 + 0.5, 1.0 - 0.2, 10.0 + 0.1]])
    np.testing.assert_allclose(calib.rect_to_lidar(rect), [[10.0, 2.0, -1.0]])


def test_real_calib_roundtrip_transform_and_typical_values(kitti_dir):
    calib = kitti.read_calib(kitti_dir / "calib/000000.txt")
    assert calib.P2[0, 0] == pytest.approx(707.0493)
    assert calib.Tr_velo_to_cam[2, 3] == pytest.approx(-0.3321029)
    pts = np.random.default_rng(0).uniform(-50, 50, size=(100, 3))
    np.testing.assert_allclose(calib.rect_to_lidar(calib.lidar_to_rect(pts)), pts, atol=1e-9)
    # A point 10 m ahead of the LiDAR is ~9.7 m ahead of the camera (0.27 m mount offset
    # plus the small rectifying rotation), near the image's principal point.
    rect = calib.lidar_to_rect(np.array([[10.0, 0.0, 0.0]]))[0]
    assert rect[2] == pytest.approx(9.67, abs=0.01)
    default = kitti.default_calib()
    for key in ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
        np.testing.assert_array_equal(getattr(default, key), getattr(calib, key))


def test_calib_write_read_roundtrip_is_exact(tmp_path, kitti_dir):
    calib = kitti.read_calib(kitti_dir / "calib/000001.txt")
    calib.Tr_velo_to_cam[0, 3] += 1e-13  # a value no 12-digit format would keep
    kitti.write_calib(tmp_path / "c.txt", calib)
    back = kitti.read_calib(tmp_path / "c.txt")
    for key in ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
        np.testing.assert_array_equal(getattr(back, key), getattr(calib, key))
    keys = [line.split(":")[0] for line in (tmp_path / "c.txt").read_text().splitlines()]
    assert keys == ["P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"]


def test_write_calib_fills_lines_a_minimal_calib_lacks(tmp_path):
    calib = ideal_calib()
    kitti.write_calib(tmp_path / "c.txt", calib)
    back = kitti.read_calib(tmp_path / "c.txt")
    np.testing.assert_array_equal(back.P0, calib.P2)
    np.testing.assert_array_equal(back.Tr_imu_to_velo, np.eye(3, 4))


def test_read_calib_accepts_tracking_spelling(tmp_path):
    text = (
        "P2: " + " ".join(["1"] * 12) + "\n"
        "R_rect " + " ".join(str(v) for v in np.eye(3).ravel()) + "\n"
        "Tr_velo_cam " + " ".join(str(v) for v in np.eye(3, 4).ravel()) + "\n"
    )
    (tmp_path / "c.txt").write_text(text)
    calib = kitti.read_calib(tmp_path / "c.txt")
    np.testing.assert_array_equal(calib.R0_rect, np.eye(3))


def test_calib_missing_tr_velo_to_cam_names_file(tmp_path, kitti_dir):
    lines = (kitti_dir / "calib/000000.txt").read_text().splitlines()
    bad = tmp_path / "000007.txt"
    bad.write_text("\n".join(line for line in lines if not line.startswith("Tr_velo_to_cam")))
    with pytest.raises(DataError, match=r"000007\.txt.*Tr_velo_to_cam"):
        kitti.read_calib(bad)


def test_calib_with_wrong_count_names_file_and_line(tmp_path):
    bad = tmp_path / "c.txt"
    bad.write_text("P2: " + " ".join(["1"] * 12) + "\nR0_rect: 1 0 0 0 1 0 0 0\n")
    with pytest.raises(DataError, match=r"c\.txt:2: R0_rect needs 9 numbers, got 8"):
        kitti.read_calib(bad)


# --------------------------------------------------------------------------- points


def test_points_roundtrip_exact(tmp_path, kitti_dir):
    points = kitti.read_points(kitti_dir / "velodyne/000000.bin")
    assert points.dtype == np.float32 and points.shape[1] == 4 and len(points) > 100_000
    kitti.write_points(tmp_path / "p.bin", points)
    np.testing.assert_array_equal(kitti.read_points(tmp_path / "p.bin"), points)
    assert (tmp_path / "p.bin").read_bytes() == (kitti_dir / "velodyne/000000.bin").read_bytes()


def test_points_bad_size_names_file(tmp_path):
    bad = tmp_path / "000042.bin"
    bad.write_bytes(b"\0" * 15)
    with pytest.raises(DataError, match=r"000042\.bin: 15 bytes"):
        kitti.read_points(bad)


def test_points_nan_names_file(tmp_path):
    bad = tmp_path / "000043.bin"
    points = np.ones((5, 4), np.float32)
    points[3, 1] = np.nan
    points.tofile(bad)
    with pytest.raises(DataError, match=r"000043\.bin: 1 of 5 points .*point 3"):
        kitti.read_points(bad)


def test_points_missing_file_is_data_error(tmp_path):
    with pytest.raises(DataError, match="nothere.bin"):
        kitti.read_points(tmp_path / "nothere.bin")


def test_write_points_refuses_nan(tmp_path):
    with pytest.raises(ValueError, match="NaN"):
        kitti.write_points(tmp_path / "p.bin", np.full((2, 4), np.nan))
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- labels


def test_label_conversion_by_hand(tmp_path):
    # Ideal calibration: rect (x, y, z) = LiDAR (-y, -z, x). Bottom centre (1, 2, 10) of a
    # 1.5 m tall box -> centre (1, 1.25, 10) -> LiDAR (10, -1, -1.25); ry = 0 faces camera
    # +x = LiDAR -y, so yaw = -pi/2.
    path = tmp_path / "l.txt"
    path.write_text(label_line(ry=0.0) + label_line(ry=-np.pi / 2) + label_line(ry=np.pi))
    boxes, names, extras = kitti.read_labels(path, ideal_calib())
    assert names == ["Car", "Car", "Car"]
    np.testing.assert_allclose(boxes[0], [10.0, -1.0, -1.25, 4.0, 1.6, 1.5, -np.pi / 2], atol=1e-12)
    np.testing.assert_allclose(boxes[1:, 6], [0.0, np.pi / 2], atol=1e-12)  # -ry - pi/2, wrapped
    np.testing.assert_array_equal(extras.bbox[0], [100, 120, 200, 220])
    assert extras.occluded.dtype == np.int64 and extras.score is None


def test_yaw_follows_a_rotated_lidar_mount(tmp_path):
    # A LiDAR mounted turned by phi about z sees every heading phi smaller: the yaw is
    # derived from the calibration, not from the ideal -ry - pi/2 formula.
    phi = 0.3
    base = ideal_calib()
    tr = base.Tr_velo_to_cam[:, :3] @ rot_z(phi)
    calib = Calib(P2=base.P2, R0_rect=np.eye(3), Tr_velo_to_cam=np.column_stack([tr, [0, 0, 0]]))
    path = tmp_path / "l.txt"
    path.write_text(label_line(ry=0.2))
    boxes, _, _ = kitti.read_labels(path, calib)
    assert boxes[0, 6] == pytest.approx(-0.2 - np.pi / 2 - phi)


def test_heading_conversion_inverts_exactly_under_a_tilted_calib():
    calib = kitti.default_calib()
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(0.05), -np.sin(0.05)],
                     [0.0, np.sin(0.05), np.cos(0.05)]])  # fmt: skip
    calib.R0_rect = tilt @ calib.R0_rect
    rng = np.random.default_rng(1)
    ry = rng.uniform(-np.pi, np.pi, 50)
    loc = np.column_stack([rng.uniform(-10, 10, 50), rng.uniform(1, 2, 50), rng.uniform(5, 60, 50)])
    hwl = rng.uniform(1, 4, (50, 3))
    boxes = kitti.rect_boxes_to_lidar(loc, hwl, ry, calib)
    loc2, hwl2, ry2 = kitti.lidar_boxes_to_rect(boxes, calib)
    np.testing.assert_allclose(loc2, loc, atol=1e-9)
    np.testing.assert_array_equal(hwl2, hwl)
    np.testing.assert_allclose(np.cos(ry2 - ry), 1.0, atol=1e-12)
    assert np.all((boxes[:, 6] >= -np.pi) & (boxes[:, 6] < np.pi))


def test_real_objects_contain_lidar_points(kitti_dir):
    root = kitti_dir
    checked = near = 0
    for fid in FRAMES:
        calib = kitti.read_calib(root / f"calib/{fid}.txt")
        points = kitti.read_points(root / f"velodyne/{fid}.bin")
        boxes, names, extras = kitti.read_labels(root / f"label_2/{fid}.txt", calib)
        for k, name in enumerate(names):
            if name not in ("Car", "Truck", "Cyclist", "Pedestrian"):
                continue
            count = int(points_in_boxes(points, boxes[k : k + 1]).sum())
            assert count > 0, f"{fid} {name} #{k} holds no points"
            checked += 1
            # The three frames have no car nearer than 30 m; the nearest is 34.7 m away.
            if extras.occluded[k] == 0 and np.hypot(*boxes[k, :2]) < 40:
                assert count >= 24, f"{fid} {name} #{k}: only {count} points"
                near += 1
    assert checked == 5 and near == 2  # Pedestrian 000000 (377 points), Car 000002 (67)


def test_real_pedestrian_in_lidar_frame_by_hand(kitti_dir):
    # 000000: Pedestrian, h 1.89, bottom centre (1.84, 1.47, 8.41), ry 0.01. Tr_velo_to_cam
    # puts the camera 0.33 m ahead, 0.025 m right of and 0.06 m below the LiDAR: x = 8.41 +
    # 0.33, y = -(1.84 + 0.025), z = -(1.47 - 1.89/2 + 0.06) = -0.59, which the ~0.5 degree
    # rotations of R0_rect and Tr_velo_to_cam lower by a further 0.07 m at this range.
    root = kitti_dir
    boxes, names, extras = kitti.read_labels(root / "label_2/000000.txt", root / "calib/000000.txt")
    assert names == ["Pedestrian"]
    np.testing.assert_allclose(boxes[0, :3], [8.74, -1.865, -0.655], atol=0.01)
    np.testing.assert_allclose(boxes[0, 3:6], [1.20, 0.48, 1.89])
    assert boxes[0, 6] == pytest.approx(-0.01 - np.pi / 2, abs=0.02)
    assert extras.alpha[0] == pytest.approx(-0.20)


def test_dontcare_is_kept_with_nan_box_and_written_back_as_sentinels(tmp_path, kitti_dir):
    root = kitti_dir
    calib = kitti.read_calib(root / "calib/000001.txt")
    boxes, names, extras = kitti.read_labels(root / "label_2/000001.txt", calib)
    dontcare = np.array([n == "DontCare" for n in names])
    assert dontcare.sum() == 4 and np.isnan(boxes[dontcare]).all()
    assert not np.isnan(boxes[~dontcare]).any()
    np.testing.assert_array_equal(extras.occluded[dontcare], -1)
    kitti.write_labels(tmp_path / "l.txt", boxes, names, calib, extras)
    line = (tmp_path / "l.txt").read_text().splitlines()[3].split()
    assert line[0] == "DontCare"
    assert [float(v) for v in line[8:]] == [-1, -1, -1, -1000, -1000, -1000, -10]


@pytest.mark.parametrize("fid", FRAMES)
def test_labels_roundtrip_exact(tmp_path, fid, kitti_dir):
    root = kitti_dir
    calib = kitti.read_calib(root / f"calib/{fid}.txt")
    boxes, names, extras = kitti.read_labels(root / f"label_2/{fid}.txt", calib)
    kitti.write_labels(tmp_path / "l.txt", boxes, names, calib, extras)
    boxes2, names2, extras2 = kitti.read_labels(tmp_path / "l.txt", calib)
    assert names2 == names
    np.testing.assert_allclose(boxes2, boxes, atol=1e-9, rtol=0)  # NaN rows compare equal
    for field in ("truncated", "occluded", "alpha", "bbox"):
        np.testing.assert_array_equal(getattr(extras2, field), getattr(extras, field))
    # and against the original text: the KITTI fields come back to float precision
    orig = [ln.split() for ln in (root / f"label_2/{fid}.txt").read_text().splitlines()]
    back = [ln.split() for ln in (tmp_path / "l.txt").read_text().splitlines()]
    for a, b in zip(orig, back, strict=True):
        assert len(b) == 15
        np.testing.assert_allclose([float(v) for v in b[1:]], [float(v) for v in a[1:]], atol=1e-9)


def test_labels_without_extras_derive_2d_fields_close_to_kitti(tmp_path, kitti_dir):
    root = kitti_dir
    calib = kitti.read_calib(root / "calib/000002.txt")
    boxes, names, extras = kitti.read_labels(root / "label_2/000002.txt", calib)
    kitti.write_labels(tmp_path / "l.txt", boxes, names, calib)
    boxes2, names2, derived = kitti.read_labels(tmp_path / "l.txt", calib)
    np.testing.assert_allclose(boxes2, boxes, atol=1e-9)
    # KITTI's 2D boxes are drawn by hand, the derived ones are the 3D box's projection.
    np.testing.assert_allclose(derived.bbox, extras.bbox, atol=3.0)
    np.testing.assert_allclose(derived.alpha, extras.alpha, atol=0.015)
    np.testing.assert_array_equal(derived.truncated, [0.0, 0.0])
    np.testing.assert_array_equal(derived.occluded, [0, 0])


def test_scores_roundtrip(tmp_path):
    path = tmp_path / "det.txt"
    path.write_text(label_line(extra=" 0.875") + label_line(loc=(3, 2, 20), extra=" 0.25"))
    calib = ideal_calib()
    boxes, names, extras = kitti.read_labels(path, calib)
    np.testing.assert_array_equal(extras.score, [0.875, 0.25])
    kitti.write_labels(tmp_path / "out.txt", boxes, names, calib, extras)
    assert [len(ln.split()) for ln in (tmp_path / "out.txt").read_text().splitlines()] == [16, 16]
    _, _, extras2 = kitti.read_labels(tmp_path / "out.txt", calib)
    np.testing.assert_array_equal(extras2.score, [0.875, 0.25])


def test_empty_label_file_gives_zero_boxes(tmp_path):
    (tmp_path / "e.txt").write_text("")
    boxes, names, extras = kitti.read_labels(tmp_path / "e.txt", ideal_calib())
    assert boxes.shape == (0, 7) and names == [] and extras.bbox.shape == (0, 4)
    assert len(extras) == 0 and extras.score is None
    kitti.write_labels(tmp_path / "e2.txt", boxes, names, ideal_calib())
    assert (tmp_path / "e2.txt").read_text() == ""


def test_label_line_with_10_fields_names_file_and_line(tmp_path):
    bad = tmp_path / "000009.txt"
    bad.write_text(label_line() + "Car 0.00 0 0.1 100 120 200 220 1.5 1.6\n")
    with pytest.raises(DataError, match=r"000009\.txt:2: expected 15 label fields .*got 10"):
        kitti.read_labels(bad, ideal_calib())


def test_label_non_number_and_mixed_scores_name_line(tmp_path):
    bad = tmp_path / "l.txt"
    bad.write_text(label_line().replace(" 1.6 ", " wide "))
    with pytest.raises(DataError, match=r"l\.txt:1: width is not a finite number: 'wide'"):
        kitti.read_labels(bad, ideal_calib())
    bad.write_text(label_line() + "\n" + label_line(extra=" 0.5"))
    with pytest.raises(DataError, match=r"l\.txt:3: has a score field, unlike line 1"):
        kitti.read_labels(bad, ideal_calib())


def test_write_labels_validates_before_touching_the_file(tmp_path):
    path = tmp_path / "l.txt"
    path.write_text("old\n")
    with pytest.raises(ValueError, match="2 names"):
        kitti.write_labels(path, np.zeros((1, 7)), ["Car", "Van"], ideal_calib())
    with pytest.raises(ValueError, match="whitespace"):
        kitti.write_labels(path, np.ones((1, 7)), ["Big car"], ideal_calib())
    assert path.read_text() == "old\n" and len(list(tmp_path.iterdir())) == 1


def test_writers_are_atomic(tmp_path, monkeypatch):
    path = tmp_path / "p.bin"
    kitti.write_points(path, np.zeros((3, 4)))

    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(kitti.os, "replace", fail)
    with pytest.raises(AlworkError, match=f"cannot write {path}: .*disk full"):
        kitti.write_points(path, np.ones((5, 4)))
    # the old file is intact and the temporary one is gone
    np.testing.assert_array_equal(kitti.read_points(path), np.zeros((3, 4)))
    assert [p.name for p in tmp_path.iterdir()] == ["p.bin"]


# --------------------------------------------------------------------------- projection


def test_project_to_image_by_hand():
    # LiDAR box at x = 10, 2 m cube: rect x, y in [-1, 1], z in [9, 11]; f = 900, c = (600,
    # 180): u spans 600 -+ 900/9 = [500, 700], v spans 180 -+ 100 = [80, 280].
    calib = ideal_calib()
    cube = np.array([[10.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    np.testing.assert_allclose(kitti.project_to_image(cube, calib), [[500, 80, 700, 280]])
    extras = kitti.derive_extras(cube, calib)
    assert extras.truncated[0] == 0.0 and extras.alpha[0] == pytest.approx(0.0 - np.pi / 2)
    assert kitti.in_camera_fov(cube, calib).tolist() == [True]


def test_projection_clips_and_measures_truncation():
    # Cube centred 6 m to the right at 10 m: rect x in [5, 7] -> u in [600 + 900*5/11,
    # 600 + 900*7/9] = [1009.09, 1300]; the image ends at W - 1 = 1241.
    calib = ideal_calib()
    cube = np.array([[10.0, -6.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    bbox = kitti.project_to_image(cube, calib)
    np.testing.assert_allclose(bbox, [[600 + 900 * 5 / 11, 80, 1241, 280]])
    expected = (1300 - 1241) / (1300 - (600 + 900 * 5 / 11))
    assert kitti.derive_extras(cube, calib).truncated[0] == pytest.approx(expected)
    # centre (u = 600 + 900*6/10 = 1140) still inside the 1242 px image
    assert kitti.in_camera_fov(cube, calib).tolist() == [True]
    assert kitti.in_camera_fov(cube, calib, image_size=(1100, 375)).tolist() == [False]


def test_projection_of_boxes_behind_and_straddling_the_camera():
    calib = ideal_calib()
    behind = np.array([[-10.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    np.testing.assert_array_equal(kitti.project_to_image(behind, calib), [[0, 0, 0, 0]])
    assert kitti.in_camera_fov(behind, calib).tolist() == [False]
    assert kitti.derive_extras(behind, calib).truncated[0] == 1.0
    # A 10 m long box centred on the camera: its front half fills the image, so the naive
    # projection of corners with negative depth would be wrong; the cut one covers it all.
    straddle = np.array([[0.0, 0.0, 0.0, 10.0, 4.0, 4.0, 0.0]])
    np.testing.assert_allclose(kitti.project_to_image(straddle, calib), [[0, 0, 1241, 374]])
    assert kitti.derive_extras(straddle, calib).truncated[0] > 0.99


def test_in_camera_fov_of_real_objects(kitti_dir):
    root = kitti_dir
    calib = kitti.read_calib(root / "calib/000001.txt")
    boxes, names, _ = kitti.read_labels(root / "label_2/000001.txt", calib)
    fov = kitti.in_camera_fov(boxes, calib)
    assert fov.tolist() == [n != "DontCare" for n in names]
    side = boxes[:1].copy()
    side[0, :3] = [0.0, 10.0, -1.0]  # beside the car: outside the camera's view
    assert kitti.in_camera_fov(side, calib).tolist() == [False]


def test_label_extras_take_and_validation():
    extras = LabelExtras([0.0, 0.5], [0, 2], [0.1, 0.2], [[1, 2, 3, 4], [5, 6, 7, 8]], [0.9, 0.8])
    sub = extras.take(np.array([False, True]))
    assert sub.occluded.tolist() == [2] and sub.bbox.tolist() == [[5, 6, 7, 8]]
    assert sub.score.tolist() == [0.8]
    with pytest.raises(ValueError, match="disagree"):
        LabelExtras([0.0], [0, 1], [0.1], [[1, 2, 3, 4]])
