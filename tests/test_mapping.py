"""Occupancy mapping from exact synthetic scans in a known box room, and map quality."""

from __future__ import annotations

import math

import numpy as np
import pytest

from duckiesim import maps
from duckiesim.maps import OccupancyGrid
from duckiesim.mapping import OccupancyMapper, map_quality

# Room interior, walls deliberately off the 0.05 m cell boundaries.
X0, X1, Y0, Y1 = 0.013, 5.987, 0.021, 3.979
ANGLES = np.linspace(-np.pi, np.pi, 720, endpoint=False)
POSES = [(1.0, 1.0, 0.0), (3.0, 2.0, 0.5), (5.0, 3.0, -1.0), (1.5, 3.2, 2.0), (4.5, 0.8, 3.0)]


def room_ranges(pose, angles=ANGLES):
    """Exact range from a pose inside the room to its walls."""
    x, y, yaw = pose
    c, s = np.cos(yaw + angles), np.sin(yaw + angles)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (X1 - x) / c, np.where(c < 0, (X0 - x) / c, np.inf))
        ty = np.where(s > 0, (Y1 - y) / s, np.where(s < 0, (Y0 - y) / s, np.inf))
    return np.minimum(tx, ty)


def distance_to_walls(points):
    x, y = points[:, 0], points[:, 1]
    return np.min(np.abs(np.column_stack([x - X0, X1 - x, y - Y0, Y1 - y])), axis=1)


@pytest.fixture(scope="module")
def room_map():
    mapper = OccupancyMapper(0.05, (-1.0, -1.0, 7.0, 5.0))
    for pose in POSES * 2:
        mapper.integrate(pose, room_ranges(pose), ANGLES, range_max=10.0)
    return mapper, mapper.to_grid()


def cell_boxes(grid):
    """Lower-left and upper-right corners of every cell, (H, W, 2) each."""
    rows, cols = np.mgrid[0:grid.height, 0:grid.width]
    low = np.stack([grid.origin[0] + cols * grid.resolution,
                    grid.origin[1] + rows * grid.resolution], axis=-1)
    return low, low + grid.resolution


def test_room_walls_are_occupied_within_one_cell(room_map):
    _, grid = room_map
    rows, cols = np.nonzero(grid.occupied)
    centres = grid.cell_to_world(rows, cols)
    # Each occupied cell holds a return, so its centre is within half a cell diagonal of a wall.
    assert len(centres) > 300
    assert np.all(distance_to_walls(centres) <= grid.resolution * math.sqrt(2) / 2 + 1e-9)
    # And the walls are covered: the cell holding each point of the true outline is occupied.
    outline = maps.sample_surface_points([[(X0, Y0), (X1, Y0), (X1, Y1), (X0, Y1)]], [], 0.01)
    r, c = grid.world_to_cell(outline)
    assert grid.occupied[r, c].mean() > 0.99


def test_room_interior_free_and_outside_unknown(room_map):
    mapper, grid = room_map
    low, high = cell_boxes(grid)
    margin = 2 * grid.resolution
    interior = ((low[..., 0] > X0 + margin) & (high[..., 0] < X1 - margin)
                & (low[..., 1] > Y0 + margin) & (high[..., 1] < Y1 - margin))
    assert np.all(grid.free[interior])
    # Cells wholly outside the room were never reached by any beam.
    outside = ((low[..., 0] >= X1) | (high[..., 0] <= X0) | (low[..., 1] >= Y1)
               | (high[..., 1] <= Y0))
    assert np.all(grid.unknown[outside]) and np.all(mapper.log_odds[outside] == 0.0)
    assert grid.origin == (-1.0, -1.0, 0.0) and grid.occupancy.shape == (120, 160)


def test_room_map_quality(room_map):
    _, grid = room_map
    outline = maps.sample_surface_points([[(X0, Y0), (X1, Y0), (X1, Y1), (X0, Y1)]], [], 0.005)
    quality = map_quality(grid, outline)
    assert quality["occupied_on_surface"] == 1.0
    assert quality["surface_covered"] == 1.0
    assert math.isclose(quality["tolerance_m"], 0.05 * (1 + math.sqrt(2) / 2))


def test_room_map_round_trips_through_map_server_files(room_map, tmp_path):
    _, grid = room_map
    assert maps.load_map(maps.save_map(grid, tmp_path / "room")) == grid


def test_log_odds_arithmetic_and_thresholds():
    # One beam east from (0.025, 0.025) hitting at 0.4 m, 0.05 m cells: cells 0..7 free, 8 hit.
    mapper = OccupancyMapper(0.05, (0.0, 0.0, 1.0, 0.1))
    scan = dict(ranges=[0.4], angles=[0.0], range_max=5.0)
    mapper.integrate((0.025, 0.025, 0.0), **scan)
    row = mapper.log_odds[0]
    assert np.allclose(row[:8], -0.4) and math.isclose(row[8], 0.85, rel_tol=1e-6)
    assert np.all(row[9:] == 0.0) and np.all(mapper.log_odds[1] == 0.0)
    # p = 0.70 > 0.65: occupied at once; free needs p < 0.196, i.e. log-odds < -1.41: 4 scans.
    assert mapper.to_grid().occupancy[0, :10].tolist() == [-1] * 8 + [100, -1]
    for _ in range(3):
        mapper.integrate((0.025, 0.025, 0.0), **scan)
    assert mapper.to_grid().occupancy[0, :10].tolist() == [0] * 8 + [100, -1]
    for _ in range(10):  # clamped at l_min = -2 and l_max = 3.5
        mapper.integrate((0.025, 0.025, 0.0), **scan)
    assert np.allclose(row[:8], -2.0) and math.isclose(row[8], 3.5)


def test_one_update_per_cell_per_scan():
    mapper = OccupancyMapper(0.1, (-1.0, -1.0, 1.0, 1.0))
    angles = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    # 360 beams all start in the laser's cell: it is updated once, not 360 times.
    mapper.integrate((0.05, 0.05, 0.0), np.full(360, 0.5), angles, range_max=5.0)
    assert math.isclose(mapper.log_odds[10, 10], -0.4, rel_tol=1e-6)
    # Two beams along the same line: the short one's return cell, crossed by the long one, keeps
    # the hit update alone.
    mapper = OccupancyMapper(0.1, (0.0, 0.0, 2.0, 0.2))
    mapper.integrate((0.05, 0.05, 0.0), [0.5, 1.2], [0.0, 0.0], range_max=5.0)
    row = mapper.log_odds[0]
    assert math.isclose(row[5], 0.85, rel_tol=1e-6) and math.isclose(row[12], 0.85, rel_tol=1e-6)
    assert np.allclose(row[[0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 11]], -0.4) and row[13] == 0.0


def test_no_return_clears_without_marking_and_invalid_beams_are_skipped():
    mapper = OccupancyMapper(0.1, (-3.0, -3.0, 3.0, 3.0), clearing_range=1.0)
    angles = np.linspace(-np.pi, np.pi, 720, endpoint=False)
    mapper.integrate((0.0, 0.0, 0.0), np.full(720, np.inf), angles, range_max=2.0)
    assert not (mapper.log_odds > 0).any()
    low, high = cell_boxes(mapper.to_grid())
    centre_distance = np.hypot(*((low + high) / 2 - 0.0).transpose(2, 0, 1))
    touched = mapper.log_odds < 0
    assert touched[centre_distance < 0.9].all() and not touched[centre_distance > 1.0 + 0.08].any()
    # A reading at range_max counts as no return, like +inf.
    mapper = OccupancyMapper(0.1, (-3.0, -3.0, 3.0, 3.0))
    mapper.integrate((0.0, 0.0, 0.0), [2.0], [0.0], range_max=2.0)
    assert not (mapper.log_odds > 0).any() and (mapper.log_odds < 0).sum() == 20
    # NaN, -inf (too close, REP 117) and below range_min: nothing happens.
    mapper = OccupancyMapper(0.1, (-3.0, -3.0, 3.0, 3.0))
    mapper.integrate((0.0, 0.0, 0.0), [np.nan, -np.inf, 0.05], [0.0, 1.0, 2.0], range_max=2.0,
                     range_min=0.1)
    assert np.all(mapper.log_odds == 0.0)


def test_beams_cross_exactly_the_cells_a_fine_sampling_visits():
    rng = np.random.default_rng(7)
    resolution, bounds = 0.1, (0.0, 0.0, 5.0, 4.0)
    for trial in range(100):
        x, y = rng.uniform(0.01, 4.99), rng.uniform(0.01, 3.99)
        angle = rng.uniform(-np.pi, np.pi)
        if trial % 7 == 0:  # along the grid axes
            angle = rng.choice([0, 1, 2, 3]) * np.pi / 2
        elif trial % 5 == 0:  # from grid corners (a beam along a grid line is ambiguous)
            x, y = float(rng.integers(1, 5)), float(rng.integers(1, 4))
        length = rng.uniform(0.05, 4.0)
        mapper = OccupancyMapper(resolution, bounds)
        mapper.integrate((x, y, 0.0), [np.inf], [angle], range_max=length, range_min=0.0)
        crossed = set(np.flatnonzero(mapper.log_odds.ravel() < 0).tolist())
        # Ground truth: a 1e-5-cell sampling of [0, length) along the beam.
        t = np.linspace(0.0, length / resolution, 400_000, endpoint=False)
        u, v = x / resolution + t * math.cos(angle), y / resolution + t * math.sin(angle)
        inside = (u >= 0) & (u < mapper.width) & (v >= 0) & (v < mapper.height)
        sampled = set((np.floor(v[inside]).astype(int) * mapper.width
                       + np.floor(u[inside]).astype(int)).tolist())
        assert crossed == sampled, (x, y, angle, length)


def test_beams_from_outside_the_bounds_are_clipped():
    mapper = OccupancyMapper(0.1, (0.0, 0.0, 1.0, 1.0))
    mapper.integrate((-1.0, 0.55, 0.0), [3.0], [0.0], range_max=5.0)  # passes straight through
    assert np.all(mapper.log_odds[5] < 0) and (mapper.log_odds < 0).sum() == 10
    assert not (mapper.log_odds > 0).any()  # its return, at x = 2, is outside


def test_map_quality_on_a_hand_made_grid():
    # 0.1 m cells, origin (0, 0); occupied cells (row 0, col 0) centre (0.05, 0.05) and (row 3,
    # col 3) centre (0.35, 0.35). True surface: the line y = 0.0 sampled x = 0 .. 0.2.
    occupancy = np.zeros((5, 5), dtype=np.int8)
    occupancy[0, 0] = occupancy[3, 3] = 100
    grid = OccupancyGrid(occupancy, 0.1)
    truth = np.column_stack([np.linspace(0.0, 0.2, 21), np.zeros(21)])
    quality = map_quality(grid, truth)
    # Tolerance 0.1707: cell (0, 0) is 0.05 from the line, cell (3, 3) 0.35 -> 1 of 2.
    assert quality["occupied_on_surface"] == 0.5 and quality["occupied_cells"] == 2
    # Surface points within 0.1707 of (0.05, 0.05): x <= 0.05 + sqrt(0.1707^2 - 0.05^2) = 0.213,
    # so all 21; only the first 6 if the path saw x = 0 .. 0.05 alone.
    assert quality["surface_covered"] == 1.0
    assert map_quality(grid, truth, truth[:6])["surface_covered"] == 1.0
    far = np.array([[3.0, 3.0]])
    assert map_quality(grid, truth, far)["surface_covered"] == 0.0
