"""Driving: achieved speeds against commands, and odometry against the true path."""

import numpy as np
import pytest

from duckiesim.config import RunConfig
from duckiesim.metrics import relative_drift
from duckiesim.runner import execute, prepare
from duckiesim.sim import Simulation
from duckiesim.world import build_world


@pytest.fixture(scope="module")
def open_floor(tmp_path_factory):
    path = tmp_path_factory.mktemp("worlds") / "floor.xml"
    path.write_text('<mujoco><worldbody><geom type="plane" size="50 50 0.1"/></worldbody></mujoco>')
    return path


@pytest.mark.parametrize("v, w", [(0.3, 0.0), (0.2, 0.5), (0.0, 1.0), (0.5, -0.3)])
def test_steady_state_twist_within_two_percent(mybot, open_floor, v, w):
    world = build_world(mybot, open_floor)
    simulation = Simulation(world, mybot, np.random.default_rng(0))
    simulation.set_cmd_vel(v, w)
    for _ in range(120):  # 3 s: the ramp and the transient are over
        simulation.advance_to_next_scan()
    achieved = np.array([simulation.base_twist() for _ in range(40) if simulation.advance_to_next_scan()])
    v_achieved, w_achieved = achieved.mean(axis=0)
    # base_link is 0.1 m behind the axle: its forward speed is the axle's, v. 2% of the larger of
    # the commanded speed and the wheels' rim speed from turning (w * separation / 2).
    rim_speed = abs(w) * mybot.wheel_separation / 2
    assert v_achieved == pytest.approx(v, abs=0.02 * max(abs(v), rim_speed))
    assert w_achieved == pytest.approx(w, abs=0.02 * max(abs(w), 0.05))


def test_wheel_odometry_drift_under_one_percent_on_figure8():
    setup = prepare(RunConfig(duration=60.0, trajectory="figure8"))
    log, interrupted, _ = execute(setup, progress=False)
    assert not interrupted
    drift = relative_drift(np.array(log.map_T_base), np.array(log.odom_T_base))
    assert drift["path_length_m"] > 15.0  # it really drove the figure
    assert drift["drift_fraction"] < 0.01


def test_encoder_noise_and_slip_make_odometry_worse():
    from duckiesim.config import SimulationConfig
    from duckiesim.drive import EncoderNoise

    noisy = RunConfig(duration=20.0, simulation=SimulationConfig(encoders=EncoderNoise(0.01, 0.01)))
    clean_setup, noisy_setup = prepare(RunConfig(duration=20.0)), prepare(noisy)
    clean_log, _, _ = execute(clean_setup, progress=False)
    noisy_log, _, _ = execute(noisy_setup, progress=False)
    clean = relative_drift(np.array(clean_log.map_T_base), np.array(clean_log.odom_T_base))
    noisy = relative_drift(np.array(noisy_log.map_T_base), np.array(noisy_log.odom_T_base))
    assert noisy["drift_m"] > 3 * clean["drift_m"]


def test_acceleration_slip_over_counts_speeding_up_and_under_counts_braking():
    """1 m/s^2 up to 1 m/s, 1 s at it, 1 m/s^2 down: each ramp drives 0.5 m, read 5% long (up) and
    5% short (down) with accel_slip_per_m_s2 0.05; the steady second reads true."""
    from duckiesim.drive import DiffDriveGeometry, EncoderNoise, WheelOdometry

    geometry = DiffDriveGeometry(0.1, 0.4)
    odometry = WheelOdometry(geometry, EncoderNoise(accel_slip_per_m_s2=0.05), np.random.default_rng(0))
    dt, travelled, readings = 0.001, 0.0, {}
    odometry.update(0.0, 0.0)
    for step in range(1, 3001):
        t = step * dt
        speed = min(t, 1.0, 3.0 - t)
        travelled += speed * dt
        angle = travelled / geometry.wheel_radius
        pose = odometry.update(angle, angle, dt=dt)
        readings[step] = (travelled, pose[0])
    true_up, read_up = readings[1000]
    assert true_up == pytest.approx(0.5, abs=1e-3) and read_up == pytest.approx(1.05 * true_up, rel=2e-3)
    true_steady, read_steady = readings[2000]
    assert read_steady - read_up == pytest.approx(true_steady - true_up, rel=1e-3)
    true_end, read_end = readings[3000]
    assert read_end - read_steady == pytest.approx(0.95 * (true_end - true_steady), rel=2e-3)
