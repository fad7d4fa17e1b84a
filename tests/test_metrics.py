"""Metrics against hand-worked numbers and against evo; TUM files round trip and fail clearly."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from duckiesim import metrics, se2
from duckiesim.errors import DuckiesimError
from duckiesim.tum import TrajectoryFileError, read_tum, write_tum

# Three poses; position errors (0, 0), (3, 4), (0, 1) -> 0, 5, 1 m.
STAMPS = np.array([0.0, 0.1, 0.2])
TRUE = np.array([[0.0, 0.0, 3.1], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
EST = np.array([[0.0, 0.0, -3.1], [4.0, 4.0, 0.1], [2.0, 1.0, -0.2]])
COV = np.array([np.diag([1.0, 4.0, 0.01])] * 3)
YAW_WRAP = 2 * math.pi - 6.2  # -3.1 - 3.1 the short way round: +0.0832 rad


def test_trajectory_metrics_hand_computed():
    result = metrics.trajectory_metrics(STAMPS, TRUE, EST, COV, [False, True, True])
    # ATE: sqrt((0 + 25 + 1) / 3), max 5, mean 6 / 3
    assert result["ate_rmse_m"] == pytest.approx(math.sqrt(26 / 3), abs=1e-12)
    assert result["ate_max_m"] == pytest.approx(5.0, abs=1e-12)
    assert result["ate_mean_m"] == pytest.approx(2.0, abs=1e-12)
    # yaw errors 0.0832, 0.1, -0.2 rad
    yaw_rms = math.sqrt((YAW_WRAP**2 + 0.1**2 + 0.2**2) / 3)
    assert result["yaw_rmse_deg"] == pytest.approx(math.degrees(yaw_rms), abs=1e-9)
    assert result["yaw_max_deg"] == pytest.approx(math.degrees(0.2), abs=1e-9)
    # NEES with P = diag(1, 4, 0.01): 0.0832^2/0.01; 9 + 16/4 + 0.01/0.01 = 14; 1/4 + 0.04/0.01 = 4.25
    first = YAW_WRAP**2 / 0.01
    assert result["nees_mean"] == pytest.approx((first + 14.0 + 4.25) / 3, abs=1e-9)
    assert result["nees_frac_below_chi2_99"] == pytest.approx(2 / 3)
    assert result["corrected_steps"] == 2
    assert result["num_poses"] == 3 and result["duration_s"] == pytest.approx(0.2)


def test_trajectory_errors_per_step():
    errors = metrics.trajectory_errors(TRUE, EST, COV)
    np.testing.assert_allclose(errors.position_error_m, [0.0, 5.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(errors.yaw_error_rad, [YAW_WRAP, 0.1, -0.2], atol=1e-12)
    np.testing.assert_allclose(errors.nees, [YAW_WRAP**2 / 0.01, 14.0, 4.25], atol=1e-9)
    assert metrics.trajectory_errors(TRUE, EST).nees is None
    assert metrics.NEES_BOUND_99 == pytest.approx(11.345, abs=1e-3)


def test_metrics_without_covariances_and_bad_shapes():
    result = metrics.trajectory_metrics(STAMPS, TRUE, EST)
    assert result["nees_mean"] is None and result["nees_frac_below_chi2_99"] is None
    with pytest.raises(ValueError):
        metrics.trajectory_metrics(STAMPS[:2], TRUE, EST)
    with pytest.raises(ValueError):
        metrics.trajectory_errors(TRUE, EST[:2])


def random_trajectories(n=200, seed=0):
    rng = np.random.default_rng(seed)
    stamps = np.arange(n) * 0.025 + 3.0
    true = np.column_stack([np.cumsum(rng.normal(0, 0.05, n)), np.cumsum(rng.normal(0, 0.05, n)),
                            se2.wrap_angle(np.cumsum(rng.normal(0, 0.3, n)))])
    est = true + rng.normal(0, [0.1, 0.1, 0.2], size=(n, 3))
    est[:, 2] = se2.wrap_angle(est[:, 2])
    return stamps, true, est


def test_ate_equals_evo_ape_without_alignment(tmp_path):
    from evo.core import metrics as evo_metrics
    from evo.core import sync
    from evo.tools import file_interface

    stamps, true, est = random_trajectories()
    write_tum(tmp_path / "groundtruth.tum", stamps, true)
    write_tum(tmp_path / "estimate.tum", stamps, est)
    traj_ref = file_interface.read_tum_trajectory_file(str(tmp_path / "groundtruth.tum"))
    traj_est = file_interface.read_tum_trajectory_file(str(tmp_path / "estimate.tum"))
    traj_ref, traj_est = sync.associate_trajectories(traj_ref, traj_est)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    ape_yaw = evo_metrics.APE(evo_metrics.PoseRelation.rotation_angle_deg)
    ape_yaw.process_data((traj_ref, traj_est))

    # ours on exactly the numbers evo read from the same files
    _, true_read = read_tum(tmp_path / "groundtruth.tum")
    _, est_read = read_tum(tmp_path / "estimate.tum")
    ours = metrics.trajectory_metrics(stamps, true_read, est_read)
    assert ours["ate_rmse_m"] == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.rmse), abs=1e-9)
    assert ours["ate_max_m"] == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.max), abs=1e-9)
    assert ours["ate_mean_m"] == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.mean), abs=1e-9)
    # evo's rotation angle goes through arccos, less precise for small angles: 1e-6 deg
    assert ours["yaw_rmse_deg"] == pytest.approx(ape_yaw.get_statistic(evo_metrics.StatisticsType.rmse), abs=1e-6)
    assert ours["yaw_max_deg"] == pytest.approx(ape_yaw.get_statistic(evo_metrics.StatisticsType.max), abs=1e-6)


def test_relative_drift_is_independent_of_the_odometry_frame():
    # 10 m straight along x; odometry starts in its own frame and ends (0.3, 0.4) off, i.e. 0.5 m
    # of drift over 10 m of path: 5 %.
    true = np.column_stack([np.linspace(0.0, 10.0, 11), np.zeros(11), np.zeros(11)])
    relative = true.copy()
    relative[-1] = [10.3, 0.4, 0.1]
    odom_T_map = np.array([5.0, -2.0, 1.2])
    est = np.array([se2.compose(odom_T_map, pose) for pose in relative])
    drift = metrics.relative_drift(true, est)
    assert drift["drift_m"] == pytest.approx(0.5, abs=1e-12)
    assert drift["path_length_m"] == pytest.approx(10.0, abs=1e-12)
    assert drift["drift_fraction"] == pytest.approx(0.05, abs=1e-12)
    assert drift["drift_yaw_deg"] == pytest.approx(math.degrees(0.1), abs=1e-9)
    assert metrics.relative_drift(np.zeros((3, 3)), np.zeros((3, 3)))["drift_fraction"] is None


# --- TUM files -----------------------------------------------------------------------------------


def test_tum_exact_bytes(tmp_path):
    path = tmp_path / "t.tum"
    write_tum(path, [1.5], [[1.0, -2.0, math.pi / 2]])
    # yaw pi/2 -> (qz, qw) = (sin pi/4, cos pi/4) = 0.707106781...
    assert path.read_bytes() == (
        b"1.500000000 1.000000000 -2.000000000 0.000000000 0.000000000 0.000000000 0.707106781 0.707106781\n"
    )


def test_tum_round_trip_and_stable_bytes(tmp_path):
    stamps, true, _ = random_trajectories(n=500, seed=4)
    true[0, 2] = -math.pi  # the wrap boundary survives the quaternion
    path = tmp_path / "gt.tum"
    write_tum(path, stamps, true)
    first = path.read_bytes()
    stamps_read, poses_read = read_tum(path)
    np.testing.assert_allclose(stamps_read, stamps, atol=1e-9)
    np.testing.assert_allclose(poses_read[:, :2], true[:, :2], atol=1e-9)
    np.testing.assert_allclose(se2.wrap_angle(poses_read[:, 2] - true[:, 2]), 0.0, atol=1e-8)
    assert np.all((poses_read[:, 2] >= -math.pi) & (poses_read[:, 2] < math.pi))
    write_tum(path, stamps, true)  # overwrite: same data, same bytes, no temporary left behind
    assert path.read_bytes() == first
    assert os.listdir(tmp_path) == ["gt.tum"]


def test_tum_skips_comments_and_blank_lines(tmp_path):
    path = tmp_path / "c.tum"
    path.write_text("# timestamp tx ty tz qx qy qz qw\n\n0 1 2 0 0 0 0 1\n1 3 4 0 0 0 1 0\n")
    stamps, poses = read_tum(path)
    np.testing.assert_allclose(stamps, [0.0, 1.0])
    np.testing.assert_allclose(poses, [[1.0, 2.0, 0.0], [3.0, 4.0, -math.pi]], atol=1e-12)


@pytest.mark.parametrize(
    "text, line, words",
    [
        ("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 1\n", 2, "expected 8"),
        ("0 0 0 0 0 0 0 1\n\n1 0 0 0 0 0 0 1 9\n", 3, "expected 8"),
        ("0 0 0 0 0 0 0 1\n1 x 0 0 0 0 0 1\n", 2, "not a number"),
        ("0 nan 0 0 0 0 0 1\n", 1, "non-finite"),
        ("0 0 0 0 0 0 0 0\n", 1, "zero quaternion"),
        ("0 0 0 0 0 0 0 1\n0 0 0 0 0 0 0 1\n", 2, "does not increase"),
    ],
)
def test_tum_malformed_lines_name_file_and_line(tmp_path, text, line, words):
    path = tmp_path / "bad.tum"
    path.write_text(text)
    with pytest.raises(TrajectoryFileError) as caught:
        read_tum(path)
    message = str(caught.value)
    assert message.startswith(f"{path}:{line}: ") and words in message
    assert "\n" not in message
    assert isinstance(caught.value, DuckiesimError)


def test_tum_empty_missing_and_unwritable(tmp_path):
    (tmp_path / "empty.tum").write_text("# nothing\n")
    with pytest.raises(TrajectoryFileError, match="no poses"):
        read_tum(tmp_path / "empty.tum")
    with pytest.raises(TrajectoryFileError, match="cannot read"):
        read_tum(tmp_path / "missing.tum")
    with pytest.raises(TrajectoryFileError, match="cannot write"):
        (tmp_path / "a_file").write_text("x")
        write_tum(tmp_path / "a_file" / "below_a_file.tum", [0.0], [[0.0, 0.0, 0.0]])


def test_recorded_path_metrics_score_the_steps_nearest_the_recordings_instants():
    """Each of the recording's instants takes the run's step nearest it (within the tolerance): the
    steps' errors are 1 cm x their index, so a wrong pick shows; instants beyond the run's steps or
    between them by more than the tolerance are not scored."""
    stamps = np.arange(0, 100) * 0.2
    true = np.zeros((100, 3))
    est = true.copy()
    est[:, 0] = 0.01 * np.arange(100)  # step k is k cm off
    instants = np.array([0.25, 0.35, 4.0, 7.05, 7.15, 19.8, 19.85, 25.0, 5.5])  # 5.5: 0.1 from 5.4 and 5.6
    figures = metrics.recorded_path_metrics(stamps, true, est, instants, 0.06, 0.0, np.random.default_rng(0))
    picked = np.array([1, 2, 20, 35, 36, 99, 99])  # 19.85 is within 0.06 of 19.8; 25.0 and 5.5 are not scored
    assert figures["path_scored_poses"] == len(picked)
    assert figures["path_ate_median_m"] == pytest.approx(np.median(0.01 * picked))
    assert figures["path_within_10cm_share"] == pytest.approx(np.mean(0.01 * picked <= 0.10))
    assert figures["path_beyond_30cm"] == int(np.sum(0.01 * picked > 0.30))
    # no reference error: the same figures
    assert figures["path_ate_median_with_reference_error_m"] == pytest.approx(figures["path_ate_median_m"])
    assert figures["path_within_10cm_with_reference_error_share"] == pytest.approx(figures["path_within_10cm_share"])
    empty = metrics.recorded_path_metrics(stamps, true, est, np.array([100.0]), 0.06, 0.02, np.random.default_rng(0))
    assert empty["path_scored_poses"] == 0 and empty["path_ate_median_m"] is None


def test_a_reference_error_alone_gives_the_rayleigh_median():
    """An exact estimate scored against the truth plus Gaussian error of sigma per axis: the error's
    median is sigma sqrt(2 ln 2) (Rayleigh), its share within 10 cm 1 - exp(-0.01 / (2 sigma^2))."""
    stamps = np.arange(5000) * 0.1
    poses = np.zeros((5000, 3))
    sigma = 0.05
    figures = metrics.recorded_path_metrics(stamps, poses, poses, stamps, 0.01, sigma, np.random.default_rng(1))
    assert figures["path_ate_median_m"] == 0.0 and figures["path_within_10cm_share"] == 1.0
    assert figures["path_ate_median_with_reference_error_m"] == pytest.approx(sigma * math.sqrt(2 * math.log(2)),
                                                                              rel=0.01)
    assert figures["path_within_10cm_with_reference_error_share"] == pytest.approx(
        1 - math.exp(-0.01 / (2 * sigma ** 2)), abs=0.005)
