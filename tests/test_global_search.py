"""Global localization from one scan, against ground truth: synthetic scans (exact ray casting in
the grid, 0.01 m range noise) from random poses on the shipped maps, a symmetric room, and scans that
belong to another map."""

import math
from pathlib import Path

import numpy as np
import pytest

from duckiesim.errors import ConfigError
from scipy import ndimage

from duckiesim import se2
from duckiesim.localization.global_search import GlobalSearch, GlobalSearchConfig, Hypothesis, ambiguous
from duckiesim.maps import OccupancyGrid, load_map, raycast_grid

MAPS = Path(__file__).resolve().parents[1] / "maps"
ANGLES = np.linspace(-np.pi / 2, np.pi / 2, 720)  # both ends included, as the shipped laser
RANGE_MIN, RANGE_MAX, NOISE = 0.1, 30.0, 0.01


def _scan(grid, map_T_laser, rng, unknown_is_occupied=True):
    ranges = raycast_grid(grid, map_T_laser, ANGLES, RANGE_MAX,
                          unknown_is_occupied=unknown_is_occupied)
    ranges = ranges + rng.normal(0.0, NOISE, ranges.shape)
    valid = np.isfinite(ranges) & (ranges >= RANGE_MIN)
    return np.column_stack([ranges[valid] * np.cos(ANGLES[valid]),
                            ranges[valid] * np.sin(ANGLES[valid])])


def _random_poses(grid, count, rng, clearance_m=0.4):
    """Laser poses at least clearance_m from occupied and unknown cells, any yaw."""
    padded = np.pad(grid.free, 1)
    clearance = (ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * grid.resolution
                 - grid.resolution / math.sqrt(2.0))
    rows, cols = np.nonzero(grid.free & (clearance >= clearance_m))
    pick = rng.choice(len(rows), count, replace=False)
    xy = grid.cell_to_world(rows[pick], cols[pick])
    xy += rng.uniform(-0.5, 0.5, xy.shape) * grid.resolution  # anywhere in the cell
    return np.column_stack([xy, rng.uniform(-np.pi, np.pi, count)])


def _close(pose, truth, distance_m=0.05, yaw_deg=2.0):
    pose = np.asarray(pose)
    return (math.hypot(*(pose[:2] - truth[:2])) <= distance_m
            and abs(se2.wrap_angle(pose[2] - truth[2])) <= math.radians(yaw_deg))


@pytest.fixture(scope="module")
def searches():
    return {name: GlobalSearch(load_map(MAPS / f"{name}.yaml")) for name in ("default", "office")}


def _room(width_m=6.0, height_m=4.0, resolution=0.02, wall_m=0.1, margin_m=0.1, origin_yaw=0.0):
    """An empty width x height rectangle of walls (free inside, unknown beyond), centred at 0."""
    wall, margin = round(wall_m / resolution), round(margin_m / resolution)
    inner_h, inner_w = round(height_m / resolution), round(width_m / resolution)
    rows, cols = inner_h + 2 * (wall + margin), inner_w + 2 * (wall + margin)
    occupancy = np.full((rows, cols), -1, dtype=np.int8)
    occupancy[margin:rows - margin, margin:cols - margin] = 100
    occupancy[margin + wall:rows - margin - wall, margin + wall:cols - margin - wall] = 0
    corner = np.array([-cols * resolution / 2, -rows * resolution / 2])
    c, s = math.cos(origin_yaw), math.sin(origin_yaw)
    corner = np.array([[c, -s], [s, c]]) @ corner  # the room's centre stays at the map origin
    return OccupancyGrid(occupancy, resolution, origin=(corner[0], corner[1], origin_yaw))


# unknown_is_occupied=True: beams stop where the map's free space ends, as the real laser does at
# an obstacle whose outline the laser-built map marks occupied only in part (faces seen at grazing
# angles were left out: free meets unknown there). False: beams cross such obstacles' unknown
# insides to the occupied cells beyond, a scan no real laser makes; on the office map, with its
# thin wedge obstacles, ~3% of those scans are then best fitted 5-6 cm off the true pose.
@pytest.mark.parametrize("name, unknown_is_occupied",
                         [("default", True), ("default", False), ("office", True)])
def test_search_finds_the_true_pose_or_says_it_is_ambiguous(searches, name, unknown_is_occupied):
    search = searches[name]
    rng = np.random.default_rng(20240611 + len(name) + unknown_is_occupied)
    trials = 12
    correct = honest = confident_wrong = 0
    for truth in _random_poses(search.grid, trials, rng):
        result = search.search_detailed(_scan(search.grid, truth, rng, unknown_is_occupied))
        hypotheses = result.hypotheses
        assert hypotheses, truth
        assert all(isinstance(h, Hypothesis) and 0.0 <= h.score <= 1.0 for h in hypotheses)
        assert [h.score for h in hypotheses] == sorted((h.score for h in hypotheses), reverse=True)
        assert result.ambiguous == ambiguous(hypotheses, search.config.ambiguity_margin)
        if _close(hypotheses[0].map_T_laser, truth):
            correct += 1
            assert hypotheses[0].score > 0.85
        elif result.ambiguous and any(_close(h.map_T_laser, truth) for h in hypotheses):
            honest += 1
        elif not result.ambiguous:
            confident_wrong += 1
    assert confident_wrong == 0
    assert correct + honest >= 0.9 * trials, (correct, honest)
    assert correct >= 0.75 * trials, (correct, honest)


def test_hypotheses_are_distinct(searches):
    search = searches["office"]
    rng = np.random.default_rng(3)
    config = search.config
    for truth in _random_poses(search.grid, 3, rng):
        hypotheses = search.search(_scan(search.grid, truth, rng), max_hypotheses=8)
        assert 1 <= len(hypotheses) <= 8
        for i, a in enumerate(hypotheses):
            for b in hypotheses[i + 1:]:
                near = math.hypot(*(a.map_T_laser[:2] - b.map_T_laser[:2])) < config.nms_distance_m
                turned = abs(se2.wrap_angle(a.map_T_laser[2] - b.map_T_laser[2]))
                assert not (near and turned < math.radians(config.nms_yaw_deg))


@pytest.mark.parametrize("origin_yaw", [0.0, 0.4])
def test_symmetric_room_gives_two_equal_hypotheses_and_is_ambiguous(origin_yaw):
    grid = _room(origin_yaw=origin_yaw)
    search = GlobalSearch(grid)
    rng = np.random.default_rng(17)
    for _ in range(3):
        truth = np.array([*rng.uniform(-0.4, 0.4, 2), rng.uniform(-np.pi, np.pi)])
        result = search.search_detailed(_scan(grid, truth, rng))
        hypotheses = result.hypotheses
        assert len(hypotheses) >= 2
        assert result.ambiguous and ambiguous(hypotheses, margin=0.02)
        assert hypotheses[1].score >= hypotheses[0].score - 0.01
        mirrored = se2.compose(np.array([0.0, 0.0, np.pi]), truth)  # 180 deg about the centre
        top_two = [h.map_T_laser for h in hypotheses[:2]]
        assert any(_close(p, truth) for p in top_two), (truth, top_two)
        assert any(_close(p, mirrored) for p in top_two), (mirrored, top_two)


def test_a_scan_from_another_map_scores_low(searches):
    office, default = searches["office"], searches["default"]
    rng = np.random.default_rng(8)
    # Scans from the open middle of the default room, which see several of its obstacles (one
    # that sees a single wall up close fits any straight wall anywhere, rightly).
    foreign = [office.search(_scan(default.grid, truth, rng))
               for truth in _random_poses(default.grid, 5, rng, clearance_m=1.0)]
    best = [hypotheses[0].score if hypotheses else 0.0 for hypotheses in foreign]
    assert max(best) < 0.85, best
    assert np.median(best) < 0.6, best
    # Walls fit here and there (fit 0.5..0.8), but many beams would have to cross office walls.
    assert np.median([hypotheses[0].through_share for hypotheses in foreign]) > 0.2
    # ... while its own map fits it almost perfectly
    truth = _random_poses(default.grid, 1, rng)[0]
    assert default.search(_scan(default.grid, truth, rng))[0].score > 0.95
    # and a shape the office does not have (a half circle of 3 m) fits nowhere
    arc = 3.0 * np.column_stack([np.cos(ANGLES), np.sin(ANGLES)])
    hypotheses = office.search(arc)
    assert hypotheses and hypotheses[0].score < 0.5


def test_map_frame_follows_a_moved_and_rotated_origin(searches):
    base = searches["default"].grid
    grid = OccupancyGrid(base.occupancy, base.resolution, origin=(3.0, -1.0, 0.6))
    search = GlobalSearch(grid)
    rng = np.random.default_rng(5)
    for truth in _random_poses(grid, 3, rng):
        hypotheses = search.search(_scan(grid, truth, rng))
        assert _close(hypotheses[0].map_T_laser, truth)
        assert abs(search.score(_scan(grid, truth, rng), truth) - hypotheses[0].score) < 0.03


def test_degenerate_inputs():
    search = GlobalSearch(_room(), GlobalSearchConfig(levels=3))
    assert search.search(np.zeros((0, 2))) == []
    assert search.search(np.array([[1.0, 0.0], [np.nan, 1.0]])) == []
    assert search.search(np.array([[50.0, 0.0], [50.0, 1.0], [50.0, 2.0], [51.0, 0.0]])) == []
    with pytest.raises(ConfigError):
        GlobalSearch(OccupancyGrid(np.zeros((20, 20), dtype=np.int8), 0.05))
    with pytest.raises(ConfigError):
        GlobalSearchConfig(yaw_step_deg=0.0)


def test_ambiguous():
    def h(score):
        return Hypothesis(np.zeros(3), score, score, 0.0, 1.0, 0.01, score)
    assert not ambiguous([])
    assert not ambiguous([h(0.9)])
    assert ambiguous([h(0.9), h(0.88)], margin=0.05)
    assert not ambiguous([h(0.9), h(0.8)], margin=0.05)
