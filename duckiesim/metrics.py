"""Accuracy and consistency of an estimated trajectory against ground truth, on plain arrays.

Poses are (N, 3) x, y, yaw in `map`, compared at the same timestamps (no association, no alignment):
the localizer knows the map, so an offset from ground truth is an error, not a gauge freedom.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from duckiesim import se2

NEES_BOUND_99 = float(chi2.ppf(0.99, 3))  # 11.34: 99% of a consistent 3-DoF filter's NEES lies below


@dataclass(frozen=True)
class TrajectoryErrors:
    """Per-step errors of an estimate."""

    position_error_m: np.ndarray  # (N,) |est - true| in x, y
    yaw_error_rad: np.ndarray  # (N,) est - true, wrapped to [-pi, pi)
    nees: np.ndarray | None  # (N,) e' P^-1 e with e = est - true (yaw wrapped); None without covariances


def _poses(name: str, poses) -> np.ndarray:
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != 3 or len(poses) == 0:
        raise ValueError(f"{name} must be a non-empty (N, 3) array of x, y, yaw, got shape {poses.shape}")
    return poses


def trajectory_errors(true_poses, est_poses, covariances=None) -> TrajectoryErrors:
    """Position error, wrapped yaw error and (with covariances (N, 3, 3)) the NEES at every step."""
    true_poses = _poses("true_poses", true_poses)
    est_poses = _poses("est_poses", est_poses)
    if true_poses.shape != est_poses.shape:
        raise ValueError(f"true and estimated poses differ in shape: {true_poses.shape} vs {est_poses.shape}")
    error = est_poses - true_poses
    error[:, 2] = se2.wrap_angle(est_poses[:, 2] - true_poses[:, 2])
    nees = None
    if covariances is not None:
        covariances = np.asarray(covariances, dtype=float)
        if covariances.shape != (len(error), 3, 3):
            raise ValueError(f"covariances must be ({len(error)}, 3, 3), got {covariances.shape}")
        nees = np.einsum("ni,ni->n", error, np.linalg.solve(covariances, error[:, :, None])[:, :, 0])
    return TrajectoryErrors(np.hypot(error[:, 0], error[:, 1]), error[:, 2], nees)


def trajectory_metrics(stamps, true_poses, est_poses, covariances=None, corrected=None) -> dict:
    """Summary metrics (plain floats, ready for metrics.json).

    ate_* are on position (m), yaw_* in degrees; nees_* are None without covariances;
    corrections_applied counts the steps flagged in ``corrected``.
    """
    stamps = np.asarray(stamps, dtype=float)
    errors = trajectory_errors(true_poses, est_poses, covariances)
    if stamps.shape != errors.position_error_m.shape:
        raise ValueError(f"stamps must be ({len(errors.position_error_m)},), got {stamps.shape}")
    position, yaw_deg = errors.position_error_m, np.degrees(np.abs(errors.yaw_error_rad))
    metrics = {
        "num_poses": int(len(position)),
        "duration_s": float(stamps[-1] - stamps[0]),
        "ate_rmse_m": float(np.sqrt(np.mean(position**2))),
        "ate_max_m": float(np.max(position)),
        "ate_mean_m": float(np.mean(position)),
        "yaw_rmse_deg": float(np.sqrt(np.mean(yaw_deg**2))),
        "yaw_max_deg": float(np.max(yaw_deg)),
        "nees_mean": None,
        "nees_frac_below_chi2_99": None,
    }
    if errors.nees is not None:
        metrics["nees_mean"] = float(np.mean(errors.nees))
        metrics["nees_frac_below_chi2_99"] = float(np.mean(errors.nees <= NEES_BOUND_99))
    if corrected is not None:
        corrected = np.asarray(corrected, dtype=bool)
        if corrected.shape != position.shape:
            raise ValueError(f"corrected must be ({len(position)},), got {corrected.shape}")
        metrics["corrections_applied"] = int(np.count_nonzero(corrected))
    return metrics


def path_length(poses) -> float:
    """Length (m) of the polyline through the poses' positions."""
    poses = _poses("poses", poses)
    return float(np.sum(np.hypot(*np.diff(poses[:, :2], axis=0).T)))


def relative_drift(true_poses, est_poses) -> dict:
    """End-of-run drift of a dead-reckoned estimate (odometry), relative to where each started.

    Each trajectory is taken relative to its own first pose (odometry's frame is arbitrary), so
    drift is the error of the start-to-end motion: ``drift_m`` in position, ``drift_yaw_deg``, and
    ``drift_fraction`` = drift_m / true path length (None when the robot did not move).
    """
    true_poses = _poses("true_poses", true_poses)
    est_poses = _poses("est_poses", est_poses)
    if true_poses.shape != est_poses.shape:
        raise ValueError(f"true and estimated poses differ in shape: {true_poses.shape} vs {est_poses.shape}")
    true_start_T_end = se2.between(true_poses[0], true_poses[-1])
    est_start_T_end = se2.between(est_poses[0], est_poses[-1])
    end_error = se2.between(true_start_T_end, est_start_T_end)
    drift = float(np.hypot(end_error[0], end_error[1]))
    length = path_length(true_poses)
    return {
        "drift_m": drift,
        "drift_yaw_deg": float(np.degrees(abs(end_error[2]))),
        "path_length_m": length,
        "drift_fraction": drift / length if length > 0.0 else None,
    }
