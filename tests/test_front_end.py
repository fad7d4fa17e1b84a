"""The scan-matching front end of ``duckiesim map`` (slam.py) against known geometry: a rectangular
room seen by a 720-beam laser, with a wheel odometry whose yaw is degrees off between two scans."""

import numpy as np
import pytest

from duckiesim import se2
from duckiesim.errors import ConfigError
from duckiesim.mapping import FrontEndConfig
from duckiesim.slam import ScanMatchingFrontEnd
from test_loop_closure import _room_scan

ROOM_HALF = (3.0, 2.0)
ANGLES = np.radians(np.arange(-90.0, 90.0, 0.25))


def _scan(pose):
    """The room's walls seen from ``pose`` (laser = base), in the laser frame: exact ranges."""
    reach = np.hypot(*_room_scan(pose[:2], ANGLES + pose[2], ROOM_HALF).T)
    return np.column_stack([np.cos(ANGLES), np.sin(ANGLES)]) * reach[:, None]


def _drive(config: FrontEndConfig, yaw_noise_deg: float, steps: int = 400, seed: int = 3):
    """Back and forth across the room while weaving; the odometry's yaw random-walks
    ``yaw_noise_deg`` per scan. Returns the true and estimated poses."""
    rng = np.random.default_rng(seed)
    truth = [np.array([-1.5 + 3.0 * abs((k % 200) - 100) / 100, 0.5 * np.sin(k / 30), 0.4 * np.sin(k / 25)])
             for k in range(steps)]
    odometry = [truth[0].copy()]
    for k in range(1, steps):
        motion = se2.between(truth[k - 1], truth[k]) + [0.0, 0.0, np.radians(rng.normal(0.0, yaw_noise_deg))]
        odometry.append(se2.compose(odometry[-1], motion))
    front_end = ScanMatchingFrontEnd(np.zeros(3), truth[0], config, np.radians(0.25))
    estimated = [front_end.step(odom, _scan(pose)) for odom, pose in zip(odometry, truth)]
    return np.array(truth), np.array(estimated)


def test_yaw_search_holds_the_pose_when_the_odometry_turns_degrees_wrong():
    truth, estimated = _drive(FrontEndConfig(), yaw_noise_deg=3.0)
    yaw_error = np.degrees(np.abs(se2.wrap_angle(estimated[:, 2] - truth[:, 2])))
    position_error = np.hypot(*(estimated[:, :2] - truth[:, :2]).T)
    assert yaw_error.max() < 0.3 and position_error.max() < 0.02
    # the same run without the search: the registration, started degrees off, stays off
    truth, estimated = _drive(FrontEndConfig(yaw_search_deg=0.0), yaw_noise_deg=3.0)
    assert np.degrees(np.abs(se2.wrap_angle(estimated[:, 2] - truth[:, 2]))).max() > 1.0


def test_yaw_search_leaves_a_good_odometry_alone():
    truth, estimated = _drive(FrontEndConfig(), yaw_noise_deg=0.0)
    assert np.degrees(np.abs(se2.wrap_angle(estimated[:, 2] - truth[:, 2]))).max() < 0.1
    assert np.hypot(*(estimated[:, :2] - truth[:, :2]).T).max() < 0.005
    # where the odometry is right, the search turns nothing: the same poses as without it
    np.testing.assert_array_equal(estimated, _drive(FrontEndConfig(yaw_search_deg=0.0), yaw_noise_deg=0.0)[1])


@pytest.mark.parametrize("values, message", [
    ({"yaw_search_deg": -1.0}, r"yaw_search_deg must be in \[0, 45\]"),
    ({"yaw_search_deg": float("nan")}, r"yaw_search_deg must be in \[0, 45\]"),
    ({"yaw_search_step_deg": 0.0}, "yaw_search_step_deg must be a positive number"),
    ({"yaw_search_deg": 45.0, "yaw_search_step_deg": 0.001}, "at most 1,001 yaws"),
    ({"yaw_search_sigma_m": float("inf")}, "yaw_search_sigma_m must be a positive number"),
])
def test_yaw_search_settings_are_checked(values, message):
    with pytest.raises(ConfigError, match=message):
        FrontEndConfig(**values)
