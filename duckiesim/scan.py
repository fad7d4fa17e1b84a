"""Laser specifications and scans, following sensor_msgs/LaserScan conventions (no mujoco here).

Ranges follow REP 117: ``+inf`` where a beam has no return within ``range_max``, ``-inf`` where
the return is closer than ``range_min`` (too close to measure), NaN never produced by the
simulator but tolerated by every consumer (``np.isfinite`` selects the valid beams).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


FULL_TURN_TOLERANCE_RAD = 1e-3  # 6.28319 and 6.2832 are 2 pi written short; -3.14 .. 3.14 is Gazebo's spread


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
    name: str = ""  # the Gazebo sensor's name

    @property
    def full_turn(self) -> bool:
        """A fan over the whole circle (0 to 2 pi, say): its two ends are the same direction."""
        return self.samples > 1 and self.angle_max - self.angle_min >= 2 * np.pi - FULL_TURN_TOLERANCE_RAD

    @property
    def angle_increment(self) -> float:
        """Angle between beams: Gazebo spreads `samples` beams with both ends included; over a full
        turn the last beam would repeat the first, so the turn is split into `samples` steps."""
        if self.full_turn:
            return 2 * np.pi / self.samples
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


def shadow_filter(ranges: np.ndarray, angles: np.ndarray, min_angle_deg: float = 10.0,
                  neighbors: int = 2) -> np.ndarray:
    """Ranges with grazing and veiling returns set to NaN, like ROS laser_filters' ScanShadowsFilter.

    A return is dropped when the line to one of its ``neighbors`` beams on either side makes an
    angle under ``min_angle_deg`` (or over 180 - that) with the beam itself: the beam grazes a
    surface, or straddles an edge. Such returns put walls where there are none and, cleared
    along their length, wear walls away.
    """
    ranges = np.asarray(ranges, dtype=float)
    result = ranges.copy()
    valid = np.isfinite(ranges)
    points = np.column_stack([np.where(valid, ranges, 0.0) * np.cos(angles),
                              np.where(valid, ranges, 0.0) * np.sin(angles)])
    limit = np.cos(np.radians(min_angle_deg))
    drop = np.zeros(len(ranges), dtype=bool)
    for offset in range(1, neighbors + 1):
        for shift in (offset, -offset):
            other = np.roll(points, shift, axis=0)
            other_valid = np.roll(valid, shift)
            if shift > 0:
                other_valid[:shift] = False
            else:
                other_valid[shift:] = False
            to_other = other - points
            length = np.hypot(to_other[:, 0], to_other[:, 1])
            # angle between the beam (from the point back to the sensor) and the line to the neighbour
            reach = np.where(valid, ranges, 1.0)
            cosine = np.abs((-points * to_other).sum(axis=1)) / np.maximum(length * reach, 1e-12)
            drop |= valid & other_valid & (length > 0) & (cosine > limit)
    result[drop] = np.nan
    return result
