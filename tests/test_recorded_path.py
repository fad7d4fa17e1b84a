"""``--trajectory`` a recorded path (a TUM file or a corrected CARMEN log): the robot starts at its
first pose and is where the recording was at each instant (stops and turns in place included)."""

import math

import numpy as np
import pytest

from duckiesim import se2
from duckiesim.config import RunConfig, from_dict
from duckiesim.errors import ConfigError
from duckiesim.runner import execute, prepare
from duckiesim.trajectories import RecordedPathDriver


def recording(stamp0=1000.0):
    """0-10 s east at 0.3 m/s, 10-12 s standing, 12-15 s a quarter turn in place, 15-30 s north at 0.2 m/s."""
    rows = []
    for t in np.arange(0.0, 30.01, 0.1):
        if t < 10:
            pose = (-1.5 + 0.3 * t, -1.0, 0.0)
        elif t < 12:
            pose = (1.5, -1.0, 0.0)
        elif t < 15:
            pose = (1.5, -1.0, (t - 12) / 3 * math.pi / 2)
        else:
            pose = (1.5, -1.0 + 0.2 * (t - 15), math.pi / 2)
        rows.append((stamp0 + t, *pose))
    return np.array(rows)


def write_tum(path, rows):
    with open(path, "w") as out:
        for t, x, y, yaw in rows:
            out.write(f"{t:.3f} {x:.4f} {y:.4f} 0 0 0 {math.sin(yaw / 2):.6f} {math.cos(yaw / 2):.6f}\n")


def test_the_robot_drives_the_recording_in_time(tmp_path):
    rows = recording()
    write_tum(tmp_path / "path.tum", rows)
    setup = prepare(from_dict(RunConfig, {"trajectory": str(tmp_path / "path.tum"), "duration": 40.0,
                                          "localizer": "none"}, "test"))
    axle = np.array([setup.robot.axle_x, 0.0, 0.0])  # the recording is of the centre of rotation
    np.testing.assert_allclose(se2.compose(setup.world.spawn_map_T_base, axle), rows[0, 1:], atol=1e-9)
    log, _, _ = execute(setup, progress=False)
    truth = np.array([se2.compose(pose, axle) for pose in log.map_T_base])
    assert log.stamps[-1] == pytest.approx(30.0, abs=0.1)  # it ends with the recording
    recorded_at = np.array([setup.driver.reference_at(t)[0] for t in log.stamps])
    error = np.linalg.norm(truth[:, :2] - recorded_at[:, :2], axis=1)
    steady = (log.stamps > 1.0) & ((log.stamps < 9.5) | (log.stamps > 12.0))  # not the start, not the stop
    assert np.percentile(error[steady], 95) < 0.03  # (steps in speed: the wheels ramp, the heading overshoots)
    assert error.max() < 0.05  # (the stop: 3 cm of overshoot while the wheels brake)
    heading = np.abs(np.degrees(np.angle(np.exp(1j * (truth[:, 2] - recorded_at[:, 2])))))
    assert np.percentile(heading[steady], 95) < 3.0
    standing = (log.stamps > 11.4) & (log.stamps < 11.95)  # (after the braking overshoot is taken back)
    assert np.ptp(truth[standing, 0]) < 0.005  # it stood when the recording did


def test_a_random_start_on_a_recording_starts_there_in_its_time(tmp_path):
    write_tum(tmp_path / "path.tum", recording())
    setup = prepare(from_dict(RunConfig, {"trajectory": str(tmp_path / "path.tum"), "duration": 5.0,
                                          "random_start": True, "seed": 3, "localizer": "none"}, "test"))
    driver = setup.driver
    start = setup.world.spawn_map_T_base
    index = int(np.argmin([np.linalg.norm(driver.pose_at(i) - start) for i in range(len(driver.poses))]))
    np.testing.assert_allclose(driver.pose_at(index), start)
    assert driver._offset == pytest.approx(driver.stamps[index])


def test_a_recording_needs_two_distinct_stamps(tmp_path):
    with pytest.raises(ConfigError, match="at least two poses"):
        RecordedPathDriver(np.array([5.0, 5.0]), np.zeros((2, 3)), "x.tum")
    bad = tmp_path / "bad.tum"
    bad.write_text("1.0 0 0 0 0 0 0\n")
    with pytest.raises(ConfigError, match="trajectory"):
        prepare(from_dict(RunConfig, {"trajectory": str(bad), "duration": 1.0}, "test"))
