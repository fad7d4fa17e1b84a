"""The laser calibration (duckiesim.calibration) on a synthetic room, where the effects are known."""

import dataclasses
import math

import mujoco
import numpy as np
import pytest

from duckiesim import calibration
from duckiesim.calibration import StaticParams
from duckiesim.laser_effects import IDEAL, Material

ANGLES = np.radians(np.arange(-90.0, 90.0, 1.0))  # the Intel log's fan: 180 beams, 1 deg apart
RANGE_MAX = 81.0


def _room() -> mujoco.MjModel:
    """A 16 x 9 m room (walls 0.2 m thick, 0.5 m high) with four pillars, one of them turned 30 deg."""
    spec = mujoco.MjSpec()
    box = mujoco.mjtGeom.mjGEOM_BOX
    for name, pos, size in (("north", (0, 4.6, 0.25), (8.2, 0.1, 0.25)), ("south", (0, -4.6, 0.25), (8.2, 0.1, 0.25)),
                            ("east", (8.1, 0, 0.25), (0.1, 4.7, 0.25)), ("west", (-8.1, 0, 0.25), (0.1, 4.7, 0.25))):
        spec.worldbody.add_geom(name=name, type=box, pos=pos, size=size)
    for index, (x, y, yaw) in enumerate(((-4, 2, 0.0), (3, -2, 0.0), (5, 2.5, 30.0), (-2, -2.5, 0.0))):
        half = math.radians(yaw) / 2
        spec.worldbody.add_geom(name=f"pillar_{index}", type=box, pos=(x, y, 0.25), size=(0.3, 0.3, 0.25),
                                quat=(math.cos(half), 0, 0, math.sin(half)))
    return spec.compile()


@pytest.fixture(scope="module")
def room():
    return _room()


def _poses(count: int, seed: int = 3) -> np.ndarray:
    """Laser poses spread over the room, clear of the pillars."""
    rng = np.random.default_rng(seed)
    poses = []
    pillars = np.array([(-4, 2), (3, -2), (5, 2.5), (-2, -2.5)])
    while len(poses) < count:
        x, y = rng.uniform(-7.3, 7.3), rng.uniform(-3.8, 3.8)
        if np.min(np.hypot(pillars[:, 0] - x, pillars[:, 1] - y)) > 0.8:
            poses.append((x, y, rng.uniform(-math.pi, math.pi)))
    return np.array(poses)


def _casts(room, count=30, effects=IDEAL):
    return calibration.cast_scans(room, _poses(count), ANGLES, RANGE_MAX, effects=effects)


def test_the_casts_see_the_room_as_it_is(room):
    casts = _casts(room, 5)
    assert casts.predicted.all()  # a closed room: every beam hits a wall or a pillar
    # a beam straight along +x from the middle of the room, no pillar in the way, hits the east wall
    straight = calibration.cast_scans(room, np.array([[0.0, 0.0, 0.0]]), np.array([0.0]), RANGE_MAX)
    assert straight.true[0, 0] == pytest.approx(8.0, abs=1e-9)
    assert straight.cos[0, 0] == pytest.approx(1.0, abs=1e-9)
    slanted = calibration.cast_scans(room, np.array([[0.0, 0.0, 0.0]]), np.array([math.radians(20.0)]), RANGE_MAX)
    assert slanted.cos[0, 0] == pytest.approx(math.cos(math.radians(20.0)), abs=1e-9)


def test_identical_scans_are_at_distance_zero(room):
    casts = _casts(room, 10)
    params = StaticParams(noise_stddev=0.02, range_noise_per_m=0.002, short_return_probability=0.01)
    measured = calibration.simulate(casts, params, calibration.draw_beams(np.random.default_rng(5), casts))
    real = calibration.statistics(measured, casts)
    same = calibration.statistics(measured.copy(), casts)
    comparison = calibration.compare(real, same)
    for values in comparison.values():
        assert np.allclose(values, 0.0)
    assert calibration.objective(real, same) == 0.0
    # and a different noise is not at distance zero
    other = calibration.simulate(casts, dataclasses.replace(params, noise_stddev=0.03),
                                 calibration.draw_beams(np.random.default_rng(5), casts))
    assert min(calibration.compare(real, calibration.statistics(other, casts))["range_w1"][1:4]) > 1e-3


def test_no_return_and_short_return_rates_come_out_as_generated(room):
    dropout, short = 0.1, 0.05
    effects = dataclasses.replace(IDEAL, materials=(Material("*", dropout=dropout),))
    casts = _casts(room, 40, effects)
    params = StaticParams(noise_stddev=0.01, short_return_probability=short)
    measured = calibration.simulate(casts, params, calibration.draw_beams(np.random.default_rng(7), casts),
                                    base=effects)
    stats = calibration.statistics(measured, casts)
    beams = stats.range_beams.sum()
    assert beams == casts.true.size
    # a beam is lost with the surface's dropout unless a short return comes instead (uniform in [0, true))
    no_return = stats.range_no_return.sum() / beams
    expected = dropout * (1.0 - short)
    assert abs(no_return - expected) < 4 * math.sqrt(expected * (1 - expected) / beams)
    true = casts.true.reshape(-1)
    expected_short = short * float(np.mean(np.clip(1.0 - calibration.SHORT_M / np.minimum(true, 30.0), 0.0, 1.0)))
    short_rate = stats.range_short.sum() / beams
    assert abs(short_rate - expected_short) < 4 * math.sqrt(expected_short / beams)
    # and the residuals of the returns kept are the noise: 1 cm (robustly: the short returns within
    # 0.2 m of the wall are in the residuals too), centred on 0
    residuals = calibration.ScanStatistics.core(np.concatenate(stats.range_residuals))
    median = np.median(residuals)
    assert abs(1.4826 * np.median(np.abs(residuals - median)) - 0.01) < 0.0005 and abs(median) < 0.0005


def test_the_fit_recovers_the_noise_it_was_generated_with(room):
    casts = _casts(room, 30)
    truth = StaticParams(noise_stddev=0.015, range_noise_per_m=0.004)
    real = calibration.statistics(
        calibration.simulate(casts, truth, calibration.draw_beams(np.random.default_rng(11), casts)), casts)
    draws = calibration.draw_beams(np.random.default_rng(0), casts)
    start = StaticParams(noise_stddev=0.01, range_noise_per_m=0.0005)
    result = calibration.fit(real, casts, draws, start, knobs=("noise_stddev", "range_noise_per_m"), rounds=5)
    assert result.cost < result.start_cost
    assert result.params.noise_stddev == pytest.approx(truth.noise_stddev, rel=0.2)
    assert result.params.range_noise_per_m == pytest.approx(truth.range_noise_per_m, rel=0.2)
    # deterministic: the same inputs give the same fit
    again = calibration.fit(real, casts, draws, start, knobs=("noise_stddev", "range_noise_per_m"), rounds=5)
    assert again.params == result.params and again.cost == result.cost


def test_the_comparison_is_written(room, tmp_path):
    casts = _casts(room, 8)
    draws = calibration.draw_beams(np.random.default_rng(0), casts)
    real = calibration.statistics(calibration.simulate(casts, StaticParams(noise_stddev=0.02), draws), casts)
    before = StaticParams.of_profile("realistic")
    after = StaticParams(noise_stddev=0.02)
    sims = [calibration.statistics(calibration.simulate(casts, p, draws), casts) for p in (before, after)]
    result = calibration.CalibrationResult(
        before, after, real, sims[0], sims[1], calibration.compare(real, sims[0]), calibration.compare(real, sims[1]),
        calibration.objective(real, sims[0]), calibration.objective(real, sims[1]), {"poses_used": 8})
    png, md = calibration.write_comparison(result, tmp_path / "cal")
    assert png.stat().st_size > 10_000
    text = md.read_text()
    assert "| 0-1 m |" in text and "| 75-90 deg |" in text and "noise_stddev" in text


def test_odometry_errors_per_metre_and_per_radian():
    """A straight drive read 5% long and a turn in place read 10% large: the rates say so."""
    from duckiesim.calibration import odometry_errors

    stamps = np.arange(0.0, 60.0, 0.2)
    straight = np.column_stack([0.5 * stamps, np.zeros_like(stamps), np.zeros_like(stamps)])
    errors = odometry_errors(stamps, straight, straight * [1.05, 1.0, 1.0], window_s=3.0)
    assert errors["translation_error_per_m"] == pytest.approx(0.05, rel=1e-6)
    assert errors["rotation_error_rad_per_m"] == pytest.approx(0.0, abs=1e-12)
    turning = np.column_stack([np.zeros_like(stamps), np.zeros_like(stamps), 0.3 * stamps])
    errors = odometry_errors(stamps, turning, turning * [1.0, 1.0, 1.1], window_s=3.0)
    assert errors["rotation_error_per_rad"] == pytest.approx(0.1, rel=1e-6)
    assert errors["windows"] == 19 and np.isnan(errors["translation_error_per_m"])
