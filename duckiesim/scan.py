"""Laser specifications and scans, following sensor_msgs/LaserScan conventions (no mujoco here).

Ranges follow REP 117: ``+inf`` where a beam has no return within ``range_max``, ``-inf`` where
the return is closer than ``range_min`` (too close to measure), NaN never produced by the
simulator but tolerated by every consumer (``np.isfinite`` selects the valid beams).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LaserSpec:
    """A planar laser as a Gazebo `ray` sensor describes it."""

    samples: int
    angle_min: float
    angle_max: float
    range_min: float
    range_max: float
    range_resolution: float
    noise_mean: float
    noise_stddev: float
    update_rate: float
    link: str

    @property
    def angle_increment(self) -> float:
        """Angle between beams: Gazebo spreads `samples` beams with both ends included."""
        return (self.angle_max - self.angle_min) / (self.samples - 1) if self.samples > 1 else 0.0

    @property
    def angles(self) -> np.ndarray:
        return self.angle_min + self.angle_increment * np.arange(self.samples)

    @property
    def period(self) -> float:
        return 1.0 / self.update_rate


def scan_to_points(ranges: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(M, 2) points in the laser frame from the valid (finite) beams."""
    ranges = np.asarray(ranges, dtype=float)
    valid = np.isfinite(ranges)
    r, a = ranges[valid], np.asarray(angles)[valid]
    return np.column_stack([r * np.cos(a), r * np.sin(a)])
