"""The amcl localizer against ground truth on small synthetic maps (exact ray casts plus seeded
noise), and its parts against direct transcriptions of nav2_amcl's code."""

from __future__ import annotations

import ast
import dataclasses
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from duckiesim import se2
from duckiesim.errors import ConfigError
from duckiesim.localization.amcl import AmclLocalizer, kld_limit, motion_parameters
from duckiesim.localization.base import (
    HEALTH_STATES, LocalizationMap, LocalizerContext, Measurement, SensorDescription)
from duckiesim.localization.settings import AmclConfig
from duckiesim.maps import OccupancyGrid, rasterize_polygons, raycast_grid

SENSOR = SensorDescription(angles=np.linspace(-np.pi, np.pi, 360, endpoint=False), range_min=0.12,
                           range_max=8.0, noise_stddev=0.01, period=0.1,
                           base_T_laser=np.array([0.05, 0.0, 0.0]))


def _box(cx, cy, width, height, yaw=0.0):
    c, s = math.cos(yaw), math.sin(yaw)
    corners = np.array([[-width, -height], [width, -height], [width, height], [-width, height]]) / 2
    return corners @ np.array([[c, -s], [s, c]]).T + [cx, cy]


def _room() -> OccupancyGrid:
    """An L-shaped room, 6 m x 5 m with the corner x > 4, y > 3 cut away (unknown, as is all
    outside), three boxes and a pillar placed so that no pose looks like another."""
    t = 0.1
    walls = [_box(3.0, 0.0, 6.0 + t, t), _box(0.0, 2.5, t, 5.0 + t), _box(2.0, 5.0, 4.0 + t, t),
             _box(4.0, 4.0, t, 2.0 + t), _box(5.0, 3.0, 2.0 + t, t), _box(6.0, 1.5, t, 3.0 + t)]
    boxes = [_box(1.5, 1.2, 0.6, 0.4, 0.3), _box(1.0, 3.8, 0.3, 0.8), _box(4.8, 1.8, 0.5, 0.5, 0.6)]
    grid = rasterize_polygons(walls + boxes, circles=[(3.0, 3.5, 0.2)], resolution=0.05,
                              bounds=(-0.3, -0.3, 6.3, 5.3))
    rows, cols = np.indices(grid.occupancy.shape)
    centres = grid.cell_to_world(rows.ravel(), cols.ravel()).reshape(*rows.shape, 2)
    x, y = centres[..., 0], centres[..., 1]
    outside = ((x > 4.05) & (y > 3.05)) | (x < -0.05) | (y < -0.05) | (x > 6.05) | (y > 5.05)
    occupancy = grid.occupancy.copy()
    occupancy[outside & (occupancy == 0)] = -1
    return OccupancyGrid(occupancy, grid.resolution, grid.origin)


ROOM = _room()


def _context(initial, seed=0, config=None, grid=ROOM, settings="amcl", odom0=(0.0, 0.0, 0.0)):
    if settings == "amcl":
        settings = SimpleNamespace(amcl=config or AmclConfig())
    return LocalizerContext(SENSOR, LocalizationMap(grid, "room"),
                            None if initial is None else np.asarray(initial, dtype=float),
                            np.asarray(odom0, dtype=float), settings, np.random.default_rng(seed))


def _scan(pose, rng, grid=ROOM, noise=0.01):
    ranges = raycast_grid(grid, se2.compose(pose, SENSOR.base_T_laser), SENSOR.angles,
                          SENSOR.range_max)
    return ranges + rng.normal(0.0, noise, ranges.shape)


def _path(corners, step=0.1, turn_step=0.1):
    """True poses along a polyline: straight at ``step`` m, turning on the spot at corners."""
    poses = []
    for a, b in zip(corners[:-1], corners[1:]):
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        yaw = math.atan2(b[1] - a[1], b[0] - a[0])
        if poses:
            previous = poses[-1][2]
            turn = se2.wrap_angle(yaw - previous)
            for k in range(1, int(abs(turn) / turn_step) + 1):
                heading = se2.wrap_angle(previous + math.copysign(turn_step * k, turn))
                poses.append(np.array([a[0], a[1], heading]))
        n = max(1, int(round(np.linalg.norm(b - a) / step)))
        poses.extend(np.array([*(a + (b - a) * k / n), yaw]) for k in range(n + 1))
    return poses


# 30 m round the room. It ends with a turn and a short leg: on a long straight amcl's estimate
# lags ~0.1 m behind (a cloud 0.3 rad wide in yaw, as nav2's default alphas keep it, advances
# less on average than the robot, and the likelihood field pulls weakly along the track).
LOOP = [(0.7, 0.6), (3.5, 0.6), (3.5, 2.3), (5.3, 2.3), (5.3, 0.6), (2.5, 1.5), (2.5, 4.2),
        (0.6, 4.5), (0.6, 2.6), (1.6, 2.6)]


def _drive(localizer, truth, rng, odometry=None, teleports=()):
    """Step through the true poses; odometry integrates the true motion (none across a teleport)
    unless ``odometry(k, odom_before, true_motion)`` says otherwise. Returns the estimates."""
    estimates, odom = [], np.zeros(3)
    for k, pose in enumerate(truth):
        motion = np.zeros(3) if k == 0 or k in teleports else se2.between(truth[k - 1], pose)
        odom = se2.compose(odom, motion) if odometry is None else odometry(k, odom, motion)
        estimates.append(localizer.step(Measurement(0.1 * k, 0.1, _scan(pose, rng), SENSOR, odom,
                                                    (0.0, 0.0))))
    return estimates


def _errors(estimate, pose):
    return (float(np.hypot(*(estimate.map_T_base[:2] - pose[:2]))),
            abs(math.degrees(se2.wrap_angle(estimate.map_T_base[2] - pose[2]))))


# --- against ground truth --------------------------------------------------------------------


def test_tracks_a_driven_path():
    truth = _path(LOOP)
    localizer = AmclLocalizer(_context(truth[0] + np.array([0.2, -0.15, 0.1]), seed=3))
    estimates = _drive(localizer, truth, np.random.default_rng(1))
    errors = np.array([_errors(e, p) for e, p in zip(estimates, truth)])
    position, yaw = _errors(estimates[-1], truth[-1])
    assert position < 0.1 and yaw < 3.0
    assert np.sqrt(np.mean(errors[20:, 0] ** 2)) < 0.08
    assert np.all(errors[20:, 0] < 0.2) and np.all(errors[20:, 1] < 6.0)
    assert estimates[-1].health == "tracking"
    counters = localizer.counters()
    # an update every 0.25 m or 0.2 rad, the first scan always
    assert 0.2 * len(truth) < counters["corrections_applied"] < 0.6 * len(truth)
    assert counters["corrections_applied"] + counters["corrections_skipped"] == len(truth)
    assert counters["resamples"] == counters["corrections_applied"]
    assert counters["corrections_rejected"] == 0


def test_tracks_with_biased_odometry():
    """Wheels that read 5 % long and drift 0.02 rad per m: the scans keep the estimate right."""
    truth = _path(LOOP)

    def biased(k, odom, motion):
        distance = math.hypot(motion[0], motion[1])
        return se2.compose(odom, np.array([1.05 * motion[0], 1.05 * motion[1],
                                           motion[2] + 0.02 * distance]))

    localizer = AmclLocalizer(_context(truth[0], seed=4))
    estimates = _drive(localizer, truth, np.random.default_rng(2), odometry=biased)
    position, yaw = _errors(estimates[-1], truth[-1])
    assert position < 0.1 and yaw < 3.0
    # the odometry alone goes far astray on the way
    odom, astray = np.zeros(3), []
    for a, b in zip(truth[:-1], truth[1:]):
        odom = biased(0, odom, se2.between(a, b))
        astray.append(np.hypot(*(se2.compose(truth[0], odom)[:2] - b[:2])))
    assert max(astray) > 0.5


def test_global_initialization_converges():
    truth = _path(LOOP)
    localizer = AmclLocalizer(_context(None, seed=5))
    assert len(localizer.particles) == AmclConfig().max_particles
    estimates = _drive(localizer, truth, np.random.default_rng(6))
    assert estimates[0].health == "lost"
    position, yaw = _errors(estimates[-1], truth[-1])
    assert position < 0.1 and yaw < 3.0
    assert estimates[-1].health == "tracking"
    # the particles started over the free cells only
    fresh = AmclLocalizer(_context(None, seed=5))
    rows, cols = ROOM.world_to_cell(fresh.particles[:, :2])
    assert ROOM.free[rows, cols].all()
    assert np.ptp(fresh.particles[:, 2]) > 6.0


def test_kidnapped_robot_is_found_again():
    before = _path([(0.7, 0.6), (3.5, 0.6)])
    after = _path([(2.5, 1.6), (2.5, 4.3), (0.6, 4.5), (0.6, 2.6), (3.2, 2.6), (3.2, 0.6),
                   (5.3, 0.6), (5.3, 2.3), (5.3, 1.0)])
    truth = before + after
    localizer = AmclLocalizer(_context(truth[0], seed=7))
    estimates = _drive(localizer, truth, np.random.default_rng(8), teleports={len(before)})
    assert _errors(estimates[len(before) - 1], before[-1])[0] < 0.15  # tracking when taken
    assert _errors(estimates[len(before) + 5], after[5])[0] > 1.0  # then lost ...
    assert localizer.counters()["random_particles_injected"] > 0  # ... and searching
    assert any(e.health == "lost" for e in estimates[len(before):])
    position, yaw = _errors(estimates[-1], truth[-1])
    assert position < 0.15 and yaw < 5.0  # found again
    assert estimates[-1].health in ("tracking", "uncertain")


# --- determinism and robustness ----------------------------------------------------------------


def _short_run(seed, steps=25):
    truth = _path([(0.7, 0.6), (3.5, 0.6)])[:steps]
    localizer = AmclLocalizer(_context(truth[0], seed=seed))
    estimates = _drive(localizer, truth, np.random.default_rng(0))
    return localizer, estimates


def test_same_seed_same_output_other_seed_other_particles():
    a, estimates_a = _short_run(11)
    b, estimates_b = _short_run(11)
    c, estimates_c = _short_run(12)
    assert all(np.array_equal(x.map_T_base, y.map_T_base) and np.array_equal(x.covariance, y.covariance)
               for x, y in zip(estimates_a, estimates_b))
    assert np.array_equal(a.particles, b.particles) and a.counters() == b.counters()
    assert a.particles.shape != c.particles.shape or not np.allclose(a.particles, c.particles)
    assert not np.array_equal(estimates_a[-1].map_T_base, estimates_c[-1].map_T_base)


def test_the_global_random_state_is_not_used():
    np.random.seed(1)
    _, first = _short_run(13, steps=8)
    np.random.seed(2)
    _, second = _short_run(13, steps=8)
    assert np.array_equal(first[-1].map_T_base, second[-1].map_T_base)


def test_bad_odometry_scans_and_stamps_are_survived_and_counted():
    pose = np.array([1.0, 0.6, 0.0])
    rng = np.random.default_rng(0)
    localizer = AmclLocalizer(_context(pose, seed=1))
    scan = _scan(pose, rng)
    steps = [
        (0.1, np.zeros(3), scan),
        (0.0, np.zeros(3), scan),                               # repeated stamp
        (-0.1, np.zeros(3), scan),                              # backward stamp
        (0.1, np.array([np.nan, 0.0, 0.0]), scan),              # NaN odometry
        (0.1, np.array([0.0, np.inf, 0.0]), scan),              # inf odometry
        (0.1, np.array([1e300, 0.0, 0.0]), scan),               # absurd jump
        (0.1, np.array([0.3, 0.0, 0.0]), np.full(360, np.inf)),  # no return at all: update due
        (np.nan, np.array([0.3, 0.0, 0.0]), np.full(360, np.nan)),
        (0.1, np.array([0.3, 0.0, 0.0]), np.full(360, -np.inf)),  # all too close
    ]
    for k, (dt, odom, ranges) in enumerate(steps):
        estimate = localizer.step(Measurement(0.1 * k, dt, ranges, SENSOR, odom, (0.0, 0.0)))
        assert np.all(np.isfinite(estimate.map_T_base)) and np.all(np.isfinite(estimate.covariance))
        assert np.all(np.isfinite(localizer.particles))
        assert estimate.health in HEALTH_STATES
    counters = localizer.counters()
    assert counters["motion_skipped_non_finite"] == 3
    assert counters["non_positive_dt_steps"] == 3
    assert counters["scans_without_valid_beams"] == 3
    assert counters["corrections_applied"] == 1 and counters["corrections_skipped"] == len(steps) - 1
    # The odometry moved 0.3 m: the particles moved with it though no scan could correct them.
    assert abs(estimate.map_T_base[0] - 1.3) < 0.1
    # A usable scan at last: the pending update runs.
    truth = np.array([1.3, 0.6, 0.0])
    estimate = localizer.step(Measurement(1.0, 0.1, _scan(truth, rng), SENSOR,
                                          np.array([0.3, 0.0, 0.0]), (0.0, 0.0)))
    assert estimate.corrected and localizer.counters()["corrections_applied"] == 2


def test_the_first_scan_updates_then_only_after_enough_motion():
    pose = np.array([1.0, 0.6, 0.0])
    rng = np.random.default_rng(0)
    localizer = AmclLocalizer(_context(pose, seed=1))
    corrected = []
    for k, dx in enumerate([0.0, 0.0, 0.1, 0.2, 0.26, 0.3, 0.4, 0.52]):
        odom = np.array([dx, 0.0, 0.0])
        estimate = localizer.step(Measurement(0.1 * k, 0.1, _scan(pose + odom, rng), SENSOR, odom,
                                              (0.0, 0.0)))
        corrected.append(estimate.corrected)
        # between updates the estimate follows the odometry
        assert abs(estimate.map_T_base[0] - (pose[0] + dx)) < 0.15
    assert corrected == [True, False, False, False, True, False, False, True]
    turned = localizer.step(Measurement(1.0, 0.1, _scan(pose + [0.52, 0, 0.25], rng), SENSOR,
                                        np.array([0.52, 0.0, 0.25]), (0.0, 0.0)))
    assert turned.corrected  # 0.25 rad > update_min_a
    localizer.reset(pose + [0.52, 0.0, 0.25])
    again = localizer.step(Measurement(1.1, 0.1, _scan(pose + [0.52, 0, 0.25], rng), SENSOR,
                                       np.array([0.52, 0.0, 0.25]), (0.0, 0.0)))
    assert again.corrected  # the first scan after a reset


def test_covariance_is_symmetric_positive_definite():
    config = AmclConfig(initial_cov_xx=0.0, initial_cov_yy=0.0, initial_cov_aa=0.0)  # all alike
    localizer = AmclLocalizer(_context([1.0, 0.6, 0.0], config=config))
    estimates = [localizer.estimate()]
    _, more = _short_run(14, steps=15)
    global_start = AmclLocalizer(_context(None, seed=2))
    for estimate in estimates + more + [global_start.estimate()]:
        cov = estimate.covariance
        assert cov.shape == (3, 3) and np.array_equal(cov, cov.T)
        assert np.linalg.eigvalsh(cov).min() > 0.0
    assert global_start.estimate().health == "lost"


def test_kld_sampling_shrinks_a_converged_set():
    """With good odometry (small alphas) and nav2's pf_err 0.05 the converged set falls to
    near min_particles; it never leaves [min_particles, max_particles]."""
    config = AmclConfig(alpha1=0.02, alpha2=0.02, alpha3=0.02, alpha4=0.02, pf_err=0.05)
    truth = _path(LOOP[:4])
    localizer = AmclLocalizer(_context(truth[0], seed=9, config=config))
    counts = []
    for estimate in _drive(localizer, truth, np.random.default_rng(3)):
        counts.append(estimate.diagnostics["particles"])
    assert counts[0] == config.max_particles
    assert min(counts) >= config.min_particles and max(counts) <= config.max_particles
    assert np.mean(counts[-20:]) < 800
    assert localizer.counters()["particles_mean"] == pytest.approx(np.mean(counts))


def test_kld_limit_is_amcls():
    config = AmclConfig(min_particles=1, max_particles=100000)
    # pf_resample_limit by hand for k = 11: b = 2 / 90, x = 1 - b + sqrt(b) z
    b = 2.0 / 90.0
    expected = math.ceil(10 / (2 * 0.01) * (1 - b + math.sqrt(b) * 0.99) ** 3)
    assert kld_limit(np.array([11]), config)[0] == expected
    assert kld_limit(np.array([1]), config)[0] == 100000  # one cell: amcl keeps max_samples
    limits = kld_limit(np.arange(2, 500), config)
    assert np.all(np.diff(limits) >= 0)
    clamped = kld_limit(np.array([2, 100000]), AmclConfig())
    assert list(clamped) == [500, 2000]


# --- the parts against nav2's code ---------------------------------------------------------------


def _nav2_likelihood(grid, distance, pose, ranges, config, sensor=SENSOR):
    """nav2 LikelihoodFieldModel::sensorFunction for one sample, transcribed loop by loop."""
    laser = se2.compose(pose, sensor.base_T_laser)
    beams = np.unique(np.round(np.linspace(0, len(ranges) - 1, config.max_beams)).astype(int))
    p = 1.0
    for i in beams:
        r = ranges[i]
        if r <= sensor.range_min:
            r = sensor.range_max
        if r >= sensor.range_max or r != r:
            continue
        hit = laser[:2] + r * np.array([math.cos(laser[2] + sensor.angles[i]),
                                        math.sin(laser[2] + sensor.angles[i])])
        row, col = (int(v[0]) for v in grid.world_to_cell(hit))
        z = distance[row, col] if grid.in_bounds(row, col) else config.laser_likelihood_max_dist
        pz = config.z_hit * math.exp(-z * z / (2 * config.sigma_hit**2)) + config.z_rand / sensor.range_max
        p += pz**3
    return p


def test_likelihood_field_matches_nav2s_sensor_function():
    from scipy import ndimage

    config = AmclConfig()
    distance = np.minimum(ndimage.distance_transform_edt(~ROOM.occupied) * ROOM.resolution,
                          config.laser_likelihood_max_dist)
    rng = np.random.default_rng(0)
    truth = np.array([2.0, 1.0, 0.3])
    ranges = _scan(truth, rng)
    ranges[::7] = np.inf
    ranges[3::11] = np.nan
    ranges[5::13] = 0.05  # under range_min: nav2 makes them max range, then skips them
    localizer = AmclLocalizer(_context(truth))
    particles = np.vstack([truth, truth + rng.normal(0, [0.3, 0.3, 0.2], (30, 3)),
                           [[-3.0, 9.0, 1.0], [6.2, 5.2, -2.0]]])  # the last two off the map
    ours = localizer.likelihoods(particles, ranges)
    reference = [_nav2_likelihood(ROOM, distance, p, ranges, config) for p in particles]
    np.testing.assert_allclose(ours, reference, rtol=1e-5)
    assert ours[0] == max(ours)
    assert localizer.likelihoods(particles, np.full(360, np.inf)) is None


def test_likelihood_does_not_depend_on_the_maps_origin():
    """The same grid placed with a rotated, shifted origin: the same poses relative to it score
    the same."""
    origin = (1.5, -2.0, 0.7)
    moved = OccupancyGrid(ROOM.occupancy, ROOM.resolution, origin)
    to_moved = se2.compose(origin, se2.inverse(ROOM.origin))
    rng = np.random.default_rng(1)
    truth = np.array([2.0, 1.0, 0.3])
    ranges = _scan(truth, rng)
    particles = truth + rng.normal(0, [0.3, 0.3, 0.2], (40, 3))
    moved_particles = np.array([se2.compose(to_moved, p) for p in particles])
    a = AmclLocalizer(_context(truth)).likelihoods(particles, ranges)
    b = AmclLocalizer(_context(se2.compose(to_moved, truth), grid=moved)).likelihoods(moved_particles, ranges)
    np.testing.assert_allclose(a, b, rtol=1e-4)


def test_motion_parameters_as_nav2s_differential_model():
    assert motion_parameters([0, 0, 0], [0.005, 0.0, 0.3]) == (0.0, 0.005, pytest.approx(0.3))
    rot1, trans, rot2 = motion_parameters([1.0, 1.0, np.pi / 2], [1.0, 2.0, np.pi / 2 + 0.1])
    assert (rot1, trans, rot2) == (pytest.approx(0.0), pytest.approx(1.0), pytest.approx(0.1))
    rot1, trans, rot2 = motion_parameters([0, 0, 0], [-1.0, 0.0, 0.0])  # reversing
    assert abs(abs(rot1) - np.pi) < 1e-12 and trans == 1.0 and abs(abs(rot2) - np.pi) < 1e-12


def test_motion_noise_spreads_as_alpha_says():
    """Straight 1 m from a point cloud: along-track stddev sqrt(alpha3) * 1 m, heading stddev
    sqrt(2 alpha2) * 1 m (rot1 and rot2 each get sqrt(alpha2) * trans)."""
    config = AmclConfig(initial_cov_xx=0.0, initial_cov_yy=0.0, initial_cov_aa=0.0,
                        min_particles=2000, max_particles=2000, update_min_d=100.0)
    localizer = AmclLocalizer(_context([1.0, 0.6, 0.0], config=config, seed=3))
    localizer.step(Measurement(0.0, 0.1, np.full(360, np.inf), SENSOR, np.zeros(3), (0.0, 0.0)))
    for k in range(1, 11):  # ten steps of 0.1 m: the noise is that of one 1 m motion, as amcl's
        localizer.step(Measurement(0.1 * k, 0.1, np.full(360, np.inf), SENSOR,
                                   np.array([0.1 * k, 0.0, 0.0]), (0.0, 0.0)))
    x, yaw = localizer.particles[:, 0], localizer.particles[:, 2]
    assert np.std(x) == pytest.approx(math.sqrt(0.2), rel=0.1)
    assert np.std(yaw) == pytest.approx(math.sqrt(0.4), rel=0.1)
    # E[cos(rot1 noise)] = exp(-alpha2 / 2): a cloud spread in heading advances less
    assert np.mean(x) == pytest.approx(1.0 + math.exp(-0.1), abs=0.03)
    # ... while the reported pose follows the odometry exactly, as amcl's map->odom
    assert localizer.estimate().map_T_base[0] == pytest.approx(2.0)


# --- the interface -------------------------------------------------------------------------------


def test_settings_without_an_amcl_section_use_the_defaults():
    localizer = AmclLocalizer(_context([1.0, 0.6, 0.0], settings=SimpleNamespace()))
    assert localizer.config == AmclConfig()
    localizer = AmclLocalizer(_context([1.0, 0.6, 0.0], settings=None))
    assert localizer.config == AmclConfig()


def test_counters_drawables_and_diagnostics():
    localizer, estimates = _short_run(15, steps=12)
    counters = localizer.counters()
    for key in ("corrections_applied", "corrections_skipped", "corrections_rejected", "resamples",
                "random_particles_injected", "particles_mean", "motion_skipped_non_finite"):
        assert key in counters
    drawables = localizer.drawables()
    assert drawables.map_points.shape == (int(ROOM.occupied.sum()), 2)
    assert drawables.particles.shape == (len(localizer.particles), 3)
    assert drawables.particle_weights.shape == (len(localizer.particles),)
    assert drawables.particle_weights.sum() == pytest.approx(1.0)
    rows, cols = ROOM.world_to_cell(drawables.map_points)
    assert ROOM.occupied[rows, cols].all()
    diagnostics = estimates[-1].diagnostics
    assert set(diagnostics) >= {"particles", "neff", "w_fast_over_slow"}
    assert 0.0 < diagnostics["neff"] <= 1.0


@pytest.mark.parametrize("changes, key", [
    ({"max_particles": 100}, "amcl.max_particles must be >= min_particles"),
    ({"min_particles": 0}, "amcl.min_particles"),
    ({"pf_err": 0.0}, "amcl.pf_err"),
    ({"pf_err": float("nan")}, "amcl.pf_err"),
    ({"pf_z": float("inf")}, "amcl.pf_z"),
    ({"alpha1": -0.1}, "amcl.alpha1"),
    ({"sigma_hit": 0.0}, "amcl.sigma_hit"),
    ({"max_beams": 1}, "amcl.max_beams"),
    ({"max_particles": 2000.5}, "amcl.max_particles"),
    ({"update_min_d": -1.0}, "amcl.update_min_d"),
    ({"recovery_alpha_fast": 1.5}, "amcl.recovery_alpha_fast"),
    ({"recovery_alpha_slow": 0.2}, "amcl.recovery_alpha_slow"),
    ({"laser_min_range": 5.0, "laser_max_range": 4.0}, "amcl.laser_max_range"),
    ({"laser_likelihood_max_dist": 0.0}, "amcl.laser_likelihood_max_dist"),
    ({"initial_cov_aa": -0.01}, "amcl.initial_cov_aa"),
    ({"recovery_reset_averages": 1}, "amcl.recovery_reset_averages"),
    ({"z_hit": True}, "amcl.z_hit"),
])
def test_config_rejects_bad_values(changes, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")) as error:
        dataclasses.replace(AmclConfig(), **changes)
    assert "\n" not in str(error.value)


def test_config_accepts_the_sensors_own_ranges_and_nav2s_recovery_off():
    config = AmclConfig(laser_min_range=-1.0, laser_max_range=100.0, recovery_alpha_slow=0.0,
                        recovery_alpha_fast=0.0)
    assert config.laser_max_range == 100.0


def test_numerical_core_imports_no_simulator():
    forbidden = {"mujoco", "rerun", "matplotlib"}
    simulator = {f"duckiesim.{name}"
                 for name in ("sim", "world", "lidar", "run", "viz", "robot", "resources")}
    source = Path(__file__).parents[1] / "duckiesim" / "localization" / "amcl.py"
    for node in ast.walk(ast.parse(source.read_text())):
        names = ([alias.name for alias in node.names] if isinstance(node, ast.Import)
                 else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
        for name in names:
            assert name.split(".")[0] not in forbidden and not any(
                name == s or name.startswith(s + ".") for s in simulator), name


def test_reset_to_nowhere_and_to_a_pose():
    localizer, _ = _short_run(16, steps=12)
    localizer.reset(None)
    assert len(localizer.particles) == AmclConfig().max_particles
    assert localizer.estimate().health == "lost"
    pose = np.array([1.3, 0.6, 0.0])
    odom = np.array([1.2, 0.0, 0.0])  # wherever the odometry is now
    assert localizer.step(Measurement(2.0, 0.1, _scan(pose, np.random.default_rng(0)), SENSOR, odom,
                                      (0.0, 0.0))).corrected  # the first scan after a reset
    localizer.reset(pose)
    spread = localizer.particles - pose
    assert np.std(spread[:, 0]) == pytest.approx(0.5, rel=0.1)
    assert np.std(se2.wrap_angle(spread[:, 2])) == pytest.approx(np.pi / 12, rel=0.1)
    with pytest.raises(ConfigError, match="initial pose"):
        localizer.reset(np.array([np.nan, 0.0, 0.0]))


def test_amcls_reset_of_the_averages_is_available():
    """recovery_reset_averages: after an update that injects, both averages restart from the
    next update's mean likelihood (their ratio is 1 then), as amcl's pf_update_resample."""
    config = AmclConfig(recovery_reset_averages=True)
    truth = _path([(0.7, 0.6), (3.5, 0.6)])[:12] + _path([(2.5, 1.6), (2.5, 4.0)])
    localizer = AmclLocalizer(_context(truth[0], seed=17, config=config))
    rng, odom, injected, ratios_after_injection = np.random.default_rng(4), np.zeros(3), 0, []
    pending = False
    for k, pose in enumerate(truth):
        if 0 < k != 12:
            odom = se2.compose(odom, se2.between(truth[k - 1], pose))
        estimate = localizer.step(Measurement(0.1 * k, 0.1, _scan(pose, rng), SENSOR, odom, (0.0, 0.0)))
        if estimate.corrected and pending:
            ratios_after_injection.append(estimate.diagnostics["w_fast_over_slow"])
            pending = False
        if localizer.counters()["random_particles_injected"] > injected:
            injected, pending = localizer.counters()["random_particles_injected"], True
    assert ratios_after_injection and all(r == 1.0 for r in ratios_after_injection)
