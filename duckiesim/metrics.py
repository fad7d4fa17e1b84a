"""Accuracy and consistency of an estimated trajectory against ground truth, on plain arrays.

Poses are (N, 3) x, y, yaw in `map`, compared at the same timestamps (no association, no alignment):
the localizer knows the map, so an offset from ground truth is an error, not a gauge freedom.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from duckiesim import se2, stamp_matching

NEES_BOUND_99 = float(chi2.ppf(0.99, 3))  # 11.34: 99% of a consistent 3-DoF filter's NEES lies below
WITHIN_M = 0.10  # within_10cm_share: the share of poses this near the reference
BEYOND_M = 0.30  # beyond_30cm: the poses this far from it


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
    corrected_steps counts the steps flagged in ``corrected`` (a scan correction or a relocalization
    changed the estimate); a localizer's own counters say how many corrections it applied.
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
        metrics["corrected_steps"] = int(np.count_nonzero(corrected))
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


RECOVERED_M = 0.05  # "localized": position error under 5 cm
WRONG_M = 0.5  # "wrong": position error over 0.5 m


def _longest_run(mask: np.ndarray, stamps: np.ndarray) -> float:
    """Longest stretch of consecutive True, in seconds (one sample counts one sample period)."""
    if len(stamps) < 2 or not mask.any():
        return 0.0
    period = float(np.median(np.diff(stamps)))
    padded = np.concatenate([[0], mask.astype(np.int8), [0]])
    edges = np.diff(padded)
    return float((np.nonzero(edges == -1)[0] - np.nonzero(edges == 1)[0]).max() * period)


def health_metrics(stamps, true_poses, est_poses, health) -> dict:
    """How the localizer's health matched the truth: time per state, the longest time it said
    "tracking" while more than 0.5 m off, and when it first was tracking within 5 cm."""
    error = trajectory_errors(true_poses, est_poses).position_error_m
    health = np.asarray(health)
    tracking = health == "tracking"
    localized = np.nonzero(tracking & (error < RECOVERED_M))[0]
    period = float(np.median(np.diff(stamps))) if len(stamps) > 1 else 0.0
    return {
        **{f"health_{state}_s": float((health == state).sum() * period) for state in ("tracking", "uncertain", "lost")},
        "tracking_while_wrong_max_s": _longest_run(tracking & (error > WRONG_M), np.asarray(stamps)),
        "localized_after_s": float(stamps[localized[0]] - stamps[0] + period) if len(localized) else None,
    }


def kidnap_metrics(stamps, true_poses, est_poses, health, kidnap_at: float) -> dict:
    """What happened around a kidnapping: the error before it, its peak after, how soon the health
    left "tracking", and when (if ever) the error came back under 5 cm for good."""
    stamps = np.asarray(stamps)
    error = trajectory_errors(true_poses, est_poses).position_error_m
    health = np.asarray(health)
    before, after = stamps < kidnap_at, stamps >= kidnap_at
    recovered = noticed = None
    if after.any():
        above = np.nonzero(after & (error >= RECOVERED_M))[0]
        last_bad = above[-1] if len(above) else np.nonzero(after)[0][0] - 1
        if last_bad + 1 < len(stamps):
            recovered = float(stamps[last_bad + 1] - kidnap_at)
        left = np.nonzero(after & (health != "tracking"))[0]
        noticed = float(stamps[left[0]] - kidnap_at) if len(left) else None
    return {"kidnap_error_before_m": float(error[before].max()) if before.any() else None,
            "kidnap_error_peak_m": float(error[after].max()) if after.any() else None,
            "kidnap_noticed_after_s": noticed,
            "kidnap_recovered_after_s": recovered, "final_error_m": float(error[-1])}


def cpu_metrics(step_cpu_s, corrected, sim_seconds: float) -> dict:
    """CPU time of a localizer's steps (median, p95, ms), of its corrected steps alone (a particle
    filter's sensor updates: what Beluga's benchmark calls the time per update), and per simulated
    second (the share of one core it needs to keep up with real time). Machine-dependent, like
    wall time."""
    step_cpu_s, corrected = np.asarray(step_cpu_s, dtype=float), np.asarray(corrected, dtype=bool)
    if not len(step_cpu_s):
        return {}
    figures = {"localizer_cpu_ms_median": float(1e3 * np.median(step_cpu_s)),
               "localizer_cpu_ms_p95": float(1e3 * np.percentile(step_cpu_s, 95)),
               "localizer_cpu_s_per_sim_s": float(step_cpu_s.sum() / sim_seconds) if sim_seconds > 0 else None,
               "localizer_cpu_ms_per_correction_median": None, "localizer_cpu_ms_per_correction_p95": None}
    if corrected.any():
        figures["localizer_cpu_ms_per_correction_median"] = float(1e3 * np.median(step_cpu_s[corrected]))
        figures["localizer_cpu_ms_per_correction_p95"] = float(1e3 * np.percentile(step_cpu_s[corrected], 95))
    return figures


def collision_metrics(stamps: np.ndarray, touching: np.ndarray, period: float, first_obstacle: str = "") -> dict:
    """Contacts between the robot's body and the world's obstacles (MuJoCo's, ground truth), one
    flag per scan: how many times a contact began, how long it lasted in all, when the first began."""
    touching = np.asarray(touching, dtype=bool)
    onsets = touching & ~np.concatenate([[False], touching[:-1]])
    first = np.flatnonzero(onsets)
    return {"collisions": int(onsets.sum()), "collision_s": float(touching.sum() * period),
            "first_collision_s": float(stamps[first[0]]) if len(first) else None,
            "first_collision_obstacle": first_obstacle or None}


REFERENCE_ERROR_DRAWS = 20
RECORDED_PATH_KEYS = ("path_scored_poses", "path_ate_median_m", "path_within_10cm_share", "path_beyond_30cm",
                      "path_yaw_rmse_deg", "path_ate_median_with_reference_error_m",
                      "path_within_10cm_with_reference_error_share")


def recorded_path_metrics(stamps, true_poses, est_poses, instants, tolerance_s: float, reference_stddev_m: float,
                          rng: np.random.Generator) -> dict:
    """A run along a recorded path scored as a replay of the recording is: at the recording's own
    instants (``instants``, s of the run; each takes the step nearest it within ``tolerance_s``;
    ``stamps`` increasing, as a run's are), against the truth (``path_*``) and against the truth
    plus a reference's own error
    (``path_*_with_reference_error``: Gaussian, ``reference_stddev_m`` per axis, the mean over
    REFERENCE_ERROR_DRAWS draws of ``rng``). A real log's figures are scored against a reference that
    carries such an error (GMapping's poses); a simulated run's truth carries none, so that is the
    like-for-like figure to set beside them."""
    stamps = np.asarray(stamps, dtype=float)
    empty = {**dict.fromkeys(RECORDED_PATH_KEYS), "path_scored_poses": 0}
    if len(stamps) == 0 or len(instants) == 0:
        return empty
    nearest, gap = stamp_matching.nearest(stamps, instants)
    scored = nearest[gap <= tolerance_s]
    if len(scored) == 0:
        return empty
    true_poses, est_poses = np.asarray(true_poses)[scored], np.asarray(est_poses)[scored]
    errors = trajectory_errors(true_poses, est_poses)
    position = errors.position_error_m
    offset = est_poses[:, :2] - true_poses[:, :2]
    medians, shares = [], []
    for _ in range(REFERENCE_ERROR_DRAWS):
        against_reference = np.hypot(*(offset - rng.normal(0.0, reference_stddev_m, offset.shape)).T)
        medians.append(np.median(against_reference))
        shares.append(np.mean(against_reference <= WITHIN_M))
    return {"path_scored_poses": int(len(scored)), "path_ate_median_m": float(np.median(position)),
            "path_within_10cm_share": float(np.mean(position <= WITHIN_M)),
            "path_beyond_30cm": int(np.sum(position > BEYOND_M)),
            "path_yaw_rmse_deg": float(np.degrees(np.sqrt(np.mean(errors.yaw_error_rad ** 2)))),
            "path_ate_median_with_reference_error_m": float(np.mean(medians)),
            "path_within_10cm_with_reference_error_share": float(np.mean(shares))}
