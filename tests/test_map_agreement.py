"""map_agreement: scans ray-cast at known true poses in a known room, registered from a reference
that is right at some poses and off by a known amount at others, come back to the true poses."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from duckiesim import se2
from duckiesim.localization.base import LocalizationMap, SensorDescription
from duckiesim.localization.ekf_icp import map_registration
from duckiesim.localization.settings import LocalizerConfig
from duckiesim.map_agreement import map_at_reference
from duckiesim.maps import rasterize_polygons, raycast_grid

BEAMS = 360
RANGE_MAX = 12.0
BASE_T_LASER = np.array([0.12, -0.03, 0.0])  # off the base's centre: the extrinsic must be undone
REFERENCE_COV = np.diag([0.02 ** 2, 0.02 ** 2, np.radians(0.5) ** 2])


def _box(cx, cy, w, h):
    return np.array([[cx - w / 2, cy - h / 2], [cx + w / 2, cy - h / 2], [cx + w / 2, cy + h / 2],
                     [cx - w / 2, cy + h / 2]])


@pytest.fixture(scope="module")
def room():
    """An 8 x 6 m room of 0.1 m walls with three pillars (every direction constrained)."""
    walls = [_box(4.0, 0.0, 8.2, 0.1), _box(4.0, 6.0, 8.2, 0.1), _box(0.0, 3.0, 0.1, 6.2), _box(8.0, 3.0, 0.1, 6.2)]
    pillars = [_box(2.0, 4.5, 0.4, 0.4), _box(6.0, 1.5, 0.6, 0.3), _box(5.5, 4.8, 0.3, 0.8)]
    # the grid is the world (convention "cells"): the scans are cast on its cells, exactly
    grid = dataclasses.replace(rasterize_polygons(walls + pillars, resolution=0.05, bounds=(-0.5, -0.5, 8.5, 6.5)),
                               convention="cells")
    angles = np.linspace(-np.pi, np.pi, BEAMS, endpoint=False)
    sensor = SensorDescription(angles, 0.05, RANGE_MAX, 0.01, 0.1, BASE_T_LASER)
    registration, _ = map_registration(LocalizerConfig().registration, sensor, LocalizationMap(grid, "room"))
    return grid, sensor, registration


def _scans(grid, sensor, truth, rng):
    ranges = np.array([raycast_grid(grid, se2.compose(pose, BASE_T_LASER), sensor.angles, RANGE_MAX)
                       for pose in truth])
    return ranges + rng.normal(0.0, 0.01, ranges.shape)


def test_scans_come_back_to_their_true_poses_from_a_reference_that_is_off(room):
    grid, sensor, registration = room
    rng = np.random.default_rng(7)
    truth = np.array([[2.0, 2.0, 0.3], [4.5, 3.0, 2.0], [6.5, 3.5, -1.2], [3.0, 1.2, 3.0]])
    reference = truth.copy()
    reference[1] = se2.compose(truth[1], [0.15, 0.0, 0.0])  # 15 cm ahead of the truth
    reference[2] = se2.compose(truth[2], [0.0, -0.06, np.radians(1.5)])  # 6 cm to the right, turned 1.5 deg
    found = map_at_reference(registration, BASE_T_LASER, sensor.angles, RANGE_MAX, reference,
                             _scans(grid, sensor, truth, rng), REFERENCE_COV)
    expected = np.array([se2.between(ref, true) for ref, true in zip(reference, truth)])
    np.testing.assert_allclose(found.offsets[:, :2], expected[:, :2], atol=0.015)
    np.testing.assert_allclose(found.offsets[:, 2], expected[:, 2], atol=np.radians(0.3))
    assert found.offsets[1, 0] == pytest.approx(-0.15, abs=0.015)  # forward is the reference pose's own x
    summary = found.summary(np.array([True, True, False, False]))
    assert summary["map_at_reference_scans"] == 4 and summary["map_at_reference_failed"] == 0
    assert summary["map_at_reference_beyond_10cm"] == 1 and summary["map_at_reference_within_10cm_share"] == 0.75
    # the estimate is far at poses 0 and 1: only at 1 does the map put the scan far from the reference too
    assert summary["beyond_10cm_where_map_at_reference_is_too"] == 1
    assert summary["map_at_reference_median_m"] == pytest.approx(np.median(np.hypot(*expected[:, :2].T)), abs=0.01)


def test_a_scan_without_returns_or_a_pose_is_counted_as_failed_not_scored(room):
    grid, sensor, registration = room
    truth = np.array([[2.0, 2.0, 0.3], [4.5, 3.0, 2.0], [6.5, 3.5, -1.2]])
    ranges = _scans(grid, sensor, truth, np.random.default_rng(3))
    ranges[0] = np.inf  # no echo anywhere
    ranges[1, :] = RANGE_MAX  # every beam at range_max: a driver's "no return"
    reference = truth.copy()
    reference[2] = np.nan
    found = map_at_reference(registration, BASE_T_LASER, sensor.angles, RANGE_MAX, reference, ranges, REFERENCE_COV)
    assert np.isnan(found.offsets).all()
    assert found.reasons[0].startswith("only 0 valid points") and found.reasons[2] == "no reference pose"
    summary = found.summary(np.array([True, True, True]))
    assert summary["map_at_reference_failed"] == 3 and summary["map_at_reference_median_m"] is None
    assert summary["map_at_reference_within_10cm_share"] is None and summary["beyond_10cm_where_map_at_reference_is_too"] == 0
    with pytest.raises(ValueError, match="3 reference poses and 2 scans"):
        map_at_reference(registration, BASE_T_LASER, sensor.angles, RANGE_MAX, truth, ranges[:2], REFERENCE_COV)


def test_compose_jacobian_is_the_derivative_of_compose():
    rng = np.random.default_rng(2)
    for _ in range(20):
        a_T_b, b_T_c = rng.uniform(-3.0, 3.0, 3), rng.uniform(-0.5, 0.5, 3)
        step = 1e-6
        numeric = np.column_stack([
            se2.wrap_angle(se2.compose(a_T_b + step * unit, b_T_c) - se2.compose(a_T_b - step * unit, b_T_c))
            / (2 * step) for unit in np.eye(3)])
        np.testing.assert_allclose(se2.compose_jacobian(a_T_b, b_T_c), numeric, atol=1e-6)


def test_map_registration_reuses_only_the_very_registration_it_would_build(room):
    grid, sensor, registration = room
    settings = LocalizerConfig().registration
    localization_map = LocalizationMap(grid, "room")
    assert map_registration(settings, sensor, localization_map, reuse=registration)[0] is registration
    other = dataclasses.replace(settings, min_correspondences=settings.min_correspondences + 1)
    assert map_registration(other, sensor, localization_map, reuse=registration)[0] is not registration
    moved = LocalizationMap(dataclasses.replace(grid, origin=(-0.45, -0.5, 0.0)), "room, moved")
    assert map_registration(settings, sensor, moved, reuse=registration)[0] is not registration
    assert map_registration(settings, sensor, localization_map, reuse=object())[0] is not registration


def test_a_map_too_bare_to_register_on_leaves_a_note_not_a_failed_replay():
    from types import SimpleNamespace

    from duckiesim.config import RunConfig
    from duckiesim.replay import ReplayOptions, map_at_reference_figures

    bare = rasterize_polygons([_box(1.0, 1.0, 0.05, 0.05)], resolution=0.05, bounds=(0.0, 0.0, 2.0, 2.0))
    angles = np.linspace(-np.pi, np.pi, BEAMS, endpoint=False)
    sensor = SensorDescription(angles, 0.05, RANGE_MAX, 0.01, 0.1, BASE_T_LASER)
    setup = SimpleNamespace(log=SimpleNamespace(sensor=sensor, ranges=np.full((1, BEAMS), 1.0)), config=RunConfig(),
                            localization_map=LocalizationMap(bare, "one cell"), localizer=object(),
                            indices=np.array([0]), options=ReplayOptions())
    figures = map_at_reference_figures(setup, np.array([0]), np.array([[0.5, 0.5, 0.0]]), np.array([False]))
    assert figures["map_at_reference_scans"] == 0
    assert figures["map_at_reference_note"].startswith("not measured: registration: the map has only")
