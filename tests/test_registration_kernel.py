"""The compiled point-to-line arithmetic (registration_kernel) gives what the numpy reference gives:
the same pose, covariance, information, inliers and iterations, on every path a scan can take
(tracked, from an uncertain guess with kiss-icp first, the k-d tree instead of the lookup table,
map errors shared in cells or independent, beams missing, a corridor with an unconstrained axis, a
scan that fails)."""

import numpy as np
import pytest

from duckiesim.localization import registration, registration_kernel
from duckiesim.localization.registration import RegistrationConfig, get_registration
from tests.test_registration import (RANGE_NOISE_M, SYNTHETIC_MAP, corridor_world, free_poses, perturb, ray_cast,
                                     room_world, sample_map, scan_points, shifted_cells_map, uniform_cov)

pytestmark = pytest.mark.skipif(not registration_kernel.AVAILABLE, reason="numba is not installed")


def _both(monkeypatch, registration_object, points, guess, cov):
    results = {}
    for compiled in (False, True):
        monkeypatch.setattr(registration, "USE_KERNEL", compiled)
        results[compiled] = registration_object.register(points, guess, cov)
    return results[False], results[True]


def _assert_same(reference, compiled):
    assert compiled.success == reference.success and compiled.reason == reference.reason
    assert compiled.num_correspondences == reference.num_correspondences
    assert compiled.iterations == reference.iterations
    assert compiled.num_unconstrained == reference.num_unconstrained
    np.testing.assert_array_equal(compiled.inlier_mask, reference.inlier_mask)
    np.testing.assert_allclose(compiled.map_T_laser, reference.map_T_laser, rtol=0, atol=1e-10)
    np.testing.assert_allclose(compiled.covariance, reference.covariance, rtol=1e-7, atol=1e-15)
    scale = max(np.abs(reference.information).max(), 1.0)
    np.testing.assert_allclose(compiled.information, reference.information, rtol=1e-7, atol=1e-9 * scale)
    assert compiled.rms_residual_m == pytest.approx(reference.rms_residual_m, rel=1e-9, abs=1e-15)


@pytest.mark.parametrize("lookup", ["table", "kd-tree"])
@pytest.mark.parametrize("correlation_m", [0.0, 0.2])
def test_compiled_registration_equals_numpy(monkeypatch, lookup, correlation_m):
    room = room_world()
    rng = np.random.default_rng(7)
    if correlation_m:
        map_points = shifted_cells_map(room, 0.01, 0.01, correlation_m, rng)
    else:
        map_points = sample_map(room, 0.01, 0.02 / np.sqrt(12), rng)
    config = RegistrationConfig(map_resolution_m=0.02, map_surface_stddev_m=0.01, range_noise_stddev_m=RANGE_NOISE_M,
                                surface_lookup=lookup, **{**SYNTHETIC_MAP, "map_error_correlation_m": correlation_m})
    registration_object = get_registration(config, map_points)
    assert registration_object.surface_lookup == lookup
    poses = free_poses(room, rng, 12)
    for trial, truth in enumerate(poses):
        ranges = ray_cast(room, truth, rng)
        if trial % 3 == 1:
            ranges[rng.random(len(ranges)) < 0.3] = np.inf  # missing beams
        points = scan_points(ranges)
        if trial % 4 == 2:
            guess, cov = perturb(truth, rng, 0.5, np.deg2rad(10.0)), None  # kiss-icp first
        else:
            guess, cov = perturb(truth, rng, 0.03, np.deg2rad(1.0)), uniform_cov(0.03, np.deg2rad(1.0))
        reference, compiled = _both(monkeypatch, registration_object, points, guess, cov)
        assert reference.success, reference.reason
        _assert_same(reference, compiled)


def test_compiled_registration_equals_numpy_in_a_corridor_and_on_failure(monkeypatch):
    corridor = corridor_world()
    rng = np.random.default_rng(3)
    config = RegistrationConfig(map_resolution_m=0.05, map_surface_stddev_m=0.05 / np.sqrt(12),
                                range_noise_stddev_m=RANGE_NOISE_M, **SYNTHETIC_MAP)
    registration_object = get_registration(config, sample_map(corridor, 0.025, 0.05 / np.sqrt(12), rng))
    for truth in free_poses(corridor, rng, 5, min_clearance=0.5):
        guess = perturb(truth, rng, 0.1, np.deg2rad(2.0))
        reference, compiled = _both(monkeypatch, registration_object, scan_points(ray_cast(corridor, truth, rng)),
                                    guess, uniform_cov(0.1, np.deg2rad(2.0)))
        assert reference.success and reference.num_unconstrained == 1
        _assert_same(reference, compiled)
    # a scan of another place entirely: both fail, for the same reason
    far = np.column_stack([np.full(200, 40.0), np.linspace(-1, 1, 200)])
    reference, compiled = _both(monkeypatch, registration_object, far, np.zeros(3), np.eye(3) * 1e-4)
    assert not reference.success
    _assert_same(reference, compiled)


def test_the_meat_buffer_is_left_clean(monkeypatch):
    """The compiled map-error sums reuse one buffer: registering a scan twice gives the same
    covariance, and the buffer holds zeros between scans."""
    room = room_world()
    rng = np.random.default_rng(5)
    config = RegistrationConfig(map_resolution_m=0.02, map_surface_stddev_m=0.01, range_noise_stddev_m=RANGE_NOISE_M,
                                **{**SYNTHETIC_MAP, "map_error_correlation_m": 0.2})
    registration_object = get_registration(config, shifted_cells_map(room, 0.01, 0.01, 0.2, rng))
    monkeypatch.setattr(registration, "USE_KERNEL", True)
    truth = free_poses(room, rng, 1)[0]
    points = scan_points(ray_cast(room, truth, rng))
    first = registration_object.register(points, truth, uniform_cov(0.02, 0.01))
    second = registration_object.register(points, truth, uniform_cov(0.02, 0.01))
    np.testing.assert_array_equal(first.covariance, second.covariance)
    assert not registration_object._meat_buffer.any() and not registration_object._meat_touched.any()


def test_compiled_short_steps_regate_as_numpy_does(monkeypatch):
    """With refine_relinearize_m on, a short step re-gates the same correspondences instead of
    looking them up again, and stops at once when the same points pass: the compiled refinement
    takes both turns as the numpy one does (which is watched taking them)."""
    room = room_world()
    rng = np.random.default_rng(11)
    config = RegistrationConfig(map_resolution_m=0.02, map_surface_stddev_m=0.01, range_noise_stddev_m=RANGE_NOISE_M,
                                refine_relinearize_m=0.01, **SYNTHETIC_MAP)
    registration_object = get_registration(config, sample_map(room, 0.01, 0.02 / np.sqrt(12), rng))
    turns = {"regated": 0, "solved": 0}
    original = type(registration_object)._reweight

    def watched(self, fit, step, residual_gate):
        new = original(self, fit, step, residual_gate)
        turns["solved" if new is None else "regated"] += 1
        return new

    monkeypatch.setattr(type(registration_object), "_reweight", watched)
    for truth in free_poses(room, rng, 12):
        guess = perturb(truth, rng, 0.004, np.deg2rad(0.2))  # tracking: the first step is short
        reference, compiled = _both(monkeypatch, registration_object, scan_points(ray_cast(room, truth, rng)), guess,
                                    uniform_cov(0.004, np.deg2rad(0.2)))
        assert reference.success, reference.reason
        _assert_same(reference, compiled)
    assert turns["regated"] > 0 and turns["solved"] > 0, turns
