"""The precomputed nearest-surface table against a k-d tree, and registration through it against
registration through the tree (the table replaces a tree query per point and step)."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from duckiesim.localization import registration as registration_module
from duckiesim.localization import surface_lookup
from duckiesim.localization.registration import RegistrationConfig, get_registration
from duckiesim.localization.surface_lookup import SurfaceLookup

from test_registration import (free_poses, map_config, perturb, pose_error, ray_cast, room_world, sample_map,
                               scan_points)


def _room_points(spacing=0.02, jitter=0.004, seed=0):
    return sample_map(room_world(), spacing, jitter, np.random.default_rng(seed))


def _lookup(points, cell=0.02, reach=0.3, exact=0.1):
    tree = cKDTree(points)
    _, neighbours = tree.query(points, k=10)
    return SurfaceLookup(points, neighbours, cell, reach, tree=tree, exact_reach_m=exact), tree


def _cell_centres(lookup):
    rows, columns = np.divmod(np.arange(lookup.cells), lookup.width)
    return np.vstack([lookup.origin[0] + (columns + 0.5) * lookup.cell_m,
                      lookup.origin[1] + (rows + 0.5) * lookup.cell_m])


def test_each_cell_holds_the_surface_point_nearest_its_centre():
    points = _room_points()
    lookup, tree = _lookup(points)
    centres = _cell_centres(lookup)
    distance, nearest = tree.query(centres.T)
    held = lookup.table
    assert held.dtype.kind == "i" and held.shape == (lookup.cells,)
    found = held < len(points)
    held_distance = np.full(lookup.cells, np.inf)
    held_distance[found] = np.hypot(*(points[held[found]] - centres.T[found]).T)
    near = distance <= 0.1  # within the exact reach: the nearest point, but for ties and rare stuck walks
    assert np.mean(held_distance[near] <= distance[near] + 1e-12) > 0.998
    assert np.all(held_distance[near] <= distance[near] + 2 * lookup.cell_m * 4 / np.sqrt(2))
    # out to the reach: a surface point, never more than a coarse cell's diagonal off the nearest
    within = distance <= 0.3
    assert found[within].all()
    assert np.all(held_distance[within] <= distance[within] + 2 * lookup.cell_m * surface_lookup.COARSE_FACTOR)
    # beyond the reach (and the slack of a cell and two coarse cells' half diagonals): the sentinel
    slack = (1 + 2 * surface_lookup.COARSE_FACTOR) * lookup.cell_m / np.sqrt(2)
    assert not found[distance > 0.3 + slack].any()


def test_queries_land_in_their_cell_and_far_points_find_nothing_near():
    points = _room_points()
    lookup, tree = _lookup(points)
    rng = np.random.default_rng(1)
    queries = rng.uniform([-1.0, -1.0], [11.0, 9.0], (5000, 2))
    answer = lookup.nearest(np.ascontiguousarray(queries.T))
    distance, _ = tree.query(queries)
    found = answer < len(points)
    # near a surface: the answer is at most a cell's diagonal farther than the nearest point
    near = distance <= 0.1
    assert found[near].all()
    assert np.all(np.hypot(*(points[answer[near]] - queries[near]).T) <= distance[near] + np.sqrt(2) * lookup.cell_m)
    # far off the table (clipped or wrapped into some cell): whatever it holds is far away
    far = np.array([[-50.0, 3.0], [60.0, 3.0], [5.0, -40.0], [5.0, 70.0], [1e4, -1e4]])
    held = lookup.nearest(np.ascontiguousarray(far.T))
    for query, index in zip(far, held):
        assert index == len(points) or np.hypot(*(points[index] - query)) > 0.3


def test_registration_through_the_table_agrees_with_the_tree():
    """The table's correspondence for a point may be a neighbour of the tree's (the nearest to its
    cell's centre): the two answers differ by about a third of their own stddev (rms), and are as
    consistent."""
    room = room_world()
    rng = np.random.default_rng(7)
    map_points = sample_map(room, 0.01, 0.02 / np.sqrt(12), rng)
    table = get_registration(map_config("grid-0.02"), map_points)
    tree = get_registration(map_config("grid-0.02", surface_lookup="kd-tree"), map_points)
    assert table.surface_lookup == "table" and tree.surface_lookup == "kd-tree"
    guess_cov = np.diag([0.003 ** 2, 0.003 ** 2, 0.002 ** 2])
    nees, apart = {"table": [], "tree": []}, []
    for truth in free_poses(room, rng, 20):
        points = scan_points(ray_cast(room, truth, rng))
        guess = perturb(truth, rng, 0.005, 0.003)
        a, b = table.register(points, guess, guess_cov), tree.register(points, guess, guess_cov)
        assert a.success and b.success
        stddev = np.sqrt(np.diag(b.covariance))
        apart.append(pose_error(a.map_T_laser, b.map_T_laser) / stddev)
        np.testing.assert_allclose(np.sqrt(np.diag(a.covariance)), stddev, rtol=0.1)
        assert abs(a.inlier_share - b.inlier_share) < 0.01
        for name, result in (("table", a), ("tree", b)):
            error = pose_error(result.map_T_laser, truth)
            nees[name].append(error @ np.linalg.solve(result.covariance, error))
    apart = np.abs(apart)
    assert np.all(np.sqrt(np.mean(apart ** 2, axis=0)) < 0.5) and apart.max() < 1.5
    assert 0.7 < np.mean(nees["table"]) / np.mean(nees["tree"]) < 1.4


def test_a_map_too_big_for_a_table_uses_the_tree(monkeypatch):
    monkeypatch.setattr(registration_module, "MAX_TABLE_CELLS", 1000)
    registration = get_registration(map_config("grid-0.02"), _room_points())
    assert registration.surface_lookup == "kd-tree"
    truth = np.array([3.0, 4.0, 0.3])
    result = registration.register(scan_points(ray_cast(room_world(), truth, np.random.default_rng(2))),
                                   truth + [0.003, -0.002, 0.002], np.diag([1e-5, 1e-5, 1e-5]))
    assert result.success and np.hypot(*(result.map_T_laser[:2] - truth[:2])) < 0.003


def test_short_steps_reuse_correspondences_without_changing_the_answer():
    """refine_relinearize_m (off by default): after a short step the next one re-gates the same
    correspondences instead of looking them up again. Gating and nearest neighbours make a registration's answer
    unique only to about a third of its own stddev (with the k-d tree too: looking them up again
    from a pose a millimetre away moves it about as much): the two agree to that, and are as
    consistent."""
    room = room_world()
    rng = np.random.default_rng(11)
    map_points = sample_map(room, 0.01, 0.02 / np.sqrt(12), rng)
    reuse = get_registration(map_config("grid-0.02", refine_relinearize_m=0.01), map_points)
    fresh = get_registration(map_config("grid-0.02", refine_relinearize_m=0.0), map_points)
    guess_cov = np.diag([0.003 ** 2, 0.003 ** 2, 0.002 ** 2])
    nees, apart = {"reuse": [], "fresh": []}, []
    for truth in free_poses(room, rng, 20):
        points = scan_points(ray_cast(room, truth, rng))
        guess = perturb(truth, rng, 0.004, 0.003)
        a, b = reuse.register(points, guess, guess_cov), fresh.register(points, guess, guess_cov)
        assert a.success and b.success
        apart.append(pose_error(a.map_T_laser, b.map_T_laser) / np.sqrt(np.diag(b.covariance)))
        for name, result in (("reuse", a), ("fresh", b)):
            error = pose_error(result.map_T_laser, truth)
            nees[name].append(error @ np.linalg.solve(result.covariance, error))
    apart = np.abs(apart)
    assert np.all(np.sqrt(np.mean(apart ** 2, axis=0)) < 0.5) and apart.max() < 1.5
    assert 0.7 < np.mean(nees["reuse"]) / np.mean(nees["fresh"]) < 1.4


@pytest.mark.parametrize("overrides", [{"surface_lookup": "octree"}, {"surface_lookup_cell_m": 0.0},
                                       {"surface_lookup_cell_m": "0.02"}, {"refine_relinearize_m": -1.0}])
def test_lookup_settings_are_checked(overrides):
    from duckiesim.errors import ConfigError

    with pytest.raises(ConfigError, match="registration"):
        RegistrationConfig(**overrides)


def test_the_map_error_of_a_big_map_is_summed_over_the_groups_in_reach_only():
    """On a map with far more error groups than a scan reaches, the groups in reach are numbered
    afresh before summing (the same covariance, without a bin per group of the whole map)."""
    room = room_world()
    rng = np.random.default_rng(5)
    registration = get_registration(map_config("grid-0.02", map_error_correlation_m=1.0),
                                    sample_map(room, 0.01, 0.004, rng))
    truth = free_poses(room, rng, 1)[0]
    points = scan_points(ray_cast(room, truth, rng))
    guess_cov = np.diag([1e-5, 1e-5, 1e-5])
    small = registration.register(points, truth, guess_cov)
    registration._meat_size = 10**7  # as if the map had ten million correlation cells
    big = registration.register(points, truth, guess_cov)
    assert small.success and big.success
    np.testing.assert_allclose(big.covariance, small.covariance, rtol=1e-9)
