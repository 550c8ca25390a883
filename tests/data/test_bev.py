import math
import time

import numpy as np
import pytest

from alwork.data.bev import BevGrid, bev_cell_centres, bev_cell_of, encode_bev
from alwork.data.kitti import read_calib, read_labels, read_points

# 2 x 2 cells of 1 m over x 0..2, y -1..1; two 2 m slices over z -2..2.
SMALL = BevGrid(
    x_range=(0.0, 2.0), y_range=(-1.0, 1.0), z_range=(-2.0, 2.0), resolution=1.0, height_slices=2
)
PAPER = BevGrid(x_range=(0.0, 100.0), y_range=(-30.0, 30.0), z_range=(-3.5, 0.6), resolution=0.1)



def test_small_grid_every_channel_by_hand():
    points = np.array(
        [
            [0.5, -0.5, -1.5, 0.2],  # cell (0, 0), slice 0, 0.5 m above floor -2 -> 0.25
            [0.5, -0.5, -0.5, 0.7],  # cell (0, 0), slice 0, 1.5 m -> 0.75
            [0.5, -0.5, 1.0, 0.4],  # cell (0, 0), slice 1 (floor 0), 1.0 m -> 0.5, the top
            [1.5, 0.5, 0.2, 0.9],  # cell (1, 1), slice 1, 0.2 m -> 0.1
            # dropped: on the far x edge, far y edge, z top, below z, before x
            [2.0, 0.0, 0.0, 1.0],
            [1.0, 1.0, 0.0, 1.0],
            [0.5, 0.5, 2.0, 1.0],
            [0.5, 0.5, -2.5, 1.0],
            [-0.01, 0.5, 0.0, 1.0],
        ],
        dtype=np.float32,
    )
    bev = encode_bev(points, SMALL)
    assert bev.shape == (4, 2, 2) and bev.dtype == np.float32
    expected = np.zeros((4, 2, 2))
    expected[0, 0, 0] = 0.75
    expected[1, 0, 0] = 0.5
    expected[1, 1, 1] = 0.1
    expected[2, 0, 0] = 0.4  # reflectance of the highest point, not the brightest (0.7)
    expected[2, 1, 1] = 0.9
    expected[3, 0, 0] = math.log(4) / math.log(64)  # 3 points: exactly 1/3
    expected[3, 1, 1] = math.log(2) / math.log(64)  # 1 point: 1/6
    np.testing.assert_allclose(bev, expected, atol=1e-6)


def test_rows_follow_x_and_columns_follow_y():
    bev = encode_bev(np.array([[1.5, -0.5, 0.0, 1.0]], np.float32), SMALL)
    assert np.argwhere(bev[3] > 0).tolist() == [[1, 0]]  # far in x -> last row, right -> col 0


def test_density_saturates_at_63_points():
    def density(n):
        return encode_bev(np.tile([[0.5, 0.5, 0.0, 0.0]], (n, 1)), SMALL)[3, 0, 1]

    assert density(31) == pytest.approx(5 / 6)  # log 32 / log 64
    assert density(63) == pytest.approx(1.0)
    assert density(200) == 1.0


def test_top_height_tie_takes_brightest():
    points = np.array([[0.5, 0.5, 1.0, 0.3], [0.5, 0.5, 1.0, 0.6], [0.5, 0.5, -1.0, 0.9]])
    assert encode_bev(points, SMALL)[2, 0, 1] == pytest.approx(0.6)


def test_points_just_inside_the_far_edges_are_kept():
    eps = 1e-9
    points = np.array([[2.0 - eps, 1.0 - eps, 2.0 - eps, 0.5]])
    bev = encode_bev(points, SMALL)
    assert bev[3, 1, 1] > 0 and bev[1, 1, 1] == pytest.approx(1.0) and bev[3].sum() == bev[3, 1, 1]


def test_empty_and_all_outside_clouds_give_zeros():
    assert not encode_bev(np.zeros((0, 4), np.float32), SMALL).any()
    assert not encode_bev(np.array([[5.0, 5.0, 0.0, 1.0], [np.nan, 0.5, 0.0, 1.0]]), SMALL).any()
    assert encode_bev(np.zeros((0, 4)), PAPER).shape == (6, 1000, 600)


def test_matches_a_loop_reference_on_random_points():
    grid = BevGrid(
        x_range=(-2.0, 3.0), y_range=(0.0, 2.0), z_range=(-1.0, 1.0), resolution=0.5,
        height_slices=3,
    )  # fmt: skip
    rng = np.random.default_rng(7)
    lo, hi = [-3.0, -0.5, -1.2, 0.0], [4.0, 2.5, 1.2, 1.0]  # reaching past every grid edge
    points = rng.uniform(lo, hi, size=(800, 4))
    t = 2.0 / 3
    expected = np.zeros(grid.shape)
    top = np.full((grid.height, grid.width), -np.inf)
    count = np.zeros((grid.height, grid.width))
    for x, y, z, refl in points:
        if not (-2 <= x < 3 and 0 <= y < 2 and -1 <= z < 1):
            continue
        i, j, k = int((x + 2) // 0.5), int(y // 0.5), int((z + 1) // t)
        expected[k, i, j] = max(expected[k, i, j], (z + 1 - k * t) / t)
        if z > top[i, j]:
            top[i, j], expected[3, i, j] = z, refl
        count[i, j] += 1
    expected[4] = np.minimum(1, np.log(count + 1) / np.log(64))
    np.testing.assert_allclose(encode_bev(points, grid), expected, atol=1e-6)


def test_cell_helpers_invert_each_other():
    xy = np.array([[0.1, -0.9], [1.99, 0.99], [2.0, 0.0], [0.5, -1.5]])
    rows, cols, inside = bev_cell_of(xy, SMALL)
    assert rows[:2].tolist() == [0, 1] and cols[:2].tolist() == [0, 1]
    assert inside.tolist() == [True, True, False, False]
    grid = BevGrid()
    r, c = np.meshgrid(np.arange(grid.height), np.arange(grid.width), indexing="ij")
    centres = bev_cell_centres(r.ravel(), c.ravel(), grid)
    assert centres[0].tolist() == [0.125, -23.875]
    r2, c2, inside2 = bev_cell_of(centres, grid)
    assert inside2.all() and (r2 == r.ravel()).all() and (c2 == c.ravel()).all()


def test_real_scan_default_and_paper_grid(kitti_dir):
    root = kitti_dir
    points = read_points(root / "velodyne/000002.bin")
    for grid in (BevGrid(), PAPER):
        start = time.perf_counter()
        bev = encode_bev(points, grid)
        elapsed = time.perf_counter() - start
        assert bev.shape == grid.shape
        assert elapsed < 1.0  # a python loop over 120k points would take seconds
        assert bev.min() >= 0.0 and bev.max() <= 1.0
        occupied = bev[-1] > 0
        # The scan covers the whole grid ring by ring: a few percent of cells near the
        # paper's 0.1 m, around a tenth at 0.25 m.
        assert 0.01 < occupied.mean() < 0.3, occupied.mean()
        # Every occupied cell has exactly one highest point, so some slice is set there
        # unless that point lies on a slice floor.
        assert (bev[: grid.height_slices].max(axis=0) > 0)[occupied].mean() > 0.99
        assert not bev[:, ~occupied].any()
    # The road (z ~ -1.73) lies in slice 1 of the default grid's 1.025 m slices
    # [-3.5, -2.475, -1.45, -0.425, 0.6): it is the most occupied slice.
    bev = encode_bev(points, BevGrid())
    assert np.argmax((bev[:4] > 0).sum(axis=(1, 2))) == 1


def test_real_car_shows_above_the_road(kitti_dir):
    root = kitti_dir
    points = read_points(root / "velodyne/000002.bin")
    calib = read_calib(root / "calib/000002.txt")
    boxes, names, _ = read_labels(root / "label_2/000002.txt", calib)
    car = boxes[names.index("Car")]  # 34.7 m ahead, 1.41 m tall
    grid = BevGrid()
    bev = encode_bev(points, grid)
    rows, cols, _ = bev_cell_of(car[None, :2], grid)
    patch = bev[:, rows[0] - 4 : rows[0] + 5, cols[0] - 2 : cols[0] + 3]
    # Its roof, about -0.6 m, reaches high into slice 2 ([-1.45, -0.425)), which the road
    # around it leaves empty; nothing of it reaches slice 3.
    assert patch[2].max() > 0.5 and patch[3].max() == 0
    road = bev[:, rows[0] - 42 : rows[0] - 33, cols[0] - 2 : cols[0] + 3]  # 10 m nearer
    assert road[1].max() > 0 and road[2].max() == 0
