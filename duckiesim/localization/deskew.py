"""Deskewing a swept scan: each beam, taken at its own instant while the robot moved, brought into
the laser frame at the scan's stamp (numpy only; any localizer may use it).

The motion during the sweep is the base's constant planar twist over the last step (from the
odometry): SE(2)'s exponential gives the base's pose at each beam's instant, and the extrinsic
turns that into the laser's. The beam instants come from ``SensorDescription.beam_times`` (the
driver's time_increment; a latency no driver reports is not in them).
"""

from __future__ import annotations

import numpy as np

from duckiesim import se2


def body_motion_at(twist: np.ndarray, times: np.ndarray) -> np.ndarray:
    """(N, 3) poses x, y, yaw of a body moving at a constant planar ``twist`` (vx, vy, w in its own
    frame), after ``times`` s (negative: before), relative to where it is at time 0: SE(2)'s exp."""
    vx, vy, w = (float(v) for v in twist)
    theta = w * times
    small = np.abs(theta) < 1e-6
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta ** 2 / 6.0, np.sin(safe) / safe)  # sin(t) / t
    b = np.where(small, theta / 2.0, (1.0 - np.cos(safe)) / safe)  # (1 - cos t) / t
    return np.column_stack([(a * vx - b * vy) * times, (b * vx + a * vy) * times, theta])


def deskew(points_laser: np.ndarray, times: np.ndarray, base_twist: np.ndarray, base_T_laser: np.ndarray) -> np.ndarray:
    """Scan points (M, 2) each taken at its own instant ``times`` (s, relative to the stamp), moved into
    the laser frame at the stamp, assuming the base moved at ``base_twist`` (vx, vy, w) meanwhile."""
    points_laser = np.asarray(points_laser, dtype=float)
    if not len(points_laser) or not np.any(times) or not np.any(base_twist):
        return points_laser
    base_then = body_motion_at(base_twist, np.asarray(times, dtype=float))  # stamp base -> base at t
    # (3, N) poses of the laser at each beam's instant in the laser frame at the stamp
    lx, ly, lyaw = se2.compose(se2.compose(se2.inverse(base_T_laser), base_then.T), base_T_laser)
    c, s = np.cos(lyaw), np.sin(lyaw)
    x, y = points_laser[:, 0], points_laser[:, 1]
    return np.column_stack([c * x - s * y + lx, s * x + c * y + ly])
