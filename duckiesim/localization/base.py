"""The localizer interface: what a localizer receives per scan, what it returns, and what it is
built from. Nothing here (nor in any localizer) may see the simulator's ground truth.

A localizer is any object with ``reset``, ``step``, ``counters`` and ``drawables`` (the
``Localizer`` base class gives the last two); it is built by a factory that takes one
``LocalizerContext``: the sensor, the map, the initial pose, the settings and a random generator.
A class whose ``__init__(self, context)`` does that is a factory.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import numpy as np

HEALTH_STATES = ("tracking", "uncertain", "lost")


@dataclass(frozen=True, eq=False)
class SensorDescription:
    """A planar laser as the robot knows it: sensor_msgs/LaserScan's fields plus the extrinsic."""

    angles: np.ndarray  # (B,) beam angles in the laser frame, rad
    range_min: float
    range_max: float
    noise_stddev: float  # range noise the description declares, m (1 sigma)
    period: float  # nominal time between scans, s
    base_T_laser: np.ndarray  # (3,) planar extrinsic: the laser's pose in the base frame
    # (B,) each beam's instant relative to the scan's stamp, s (LaserScan's time_increment spread
    # over the beams); None: all at the stamp (an instant scan). Deskewing a scan needs it.
    beam_times: np.ndarray | None = None
    # range noise growing with range, m per m (a datasheet's "+-x% of the range"), on top of noise_stddev
    noise_stddev_per_m: float = 0.0

    @property
    def beams(self) -> int:
        return len(self.angles)

    def noise_stddev_at(self, range_m: float) -> float:
        """The declared range noise (1 sigma) of a return at this range."""
        return self.noise_stddev + self.noise_stddev_per_m * range_m

    @staticmethod
    def from_laser(laser, base_T_laser, mirrored: bool = False, beam_times=None,
                   noise_stddev_per_m: float = 0.0) -> "SensorDescription":
        """From a ``scan.LaserSpec`` and the planar extrinsic; ``mirrored``: mounted upside down
        (its beams sweep clockwise in the planar frame); ``beam_times`` as the field (all zero: None)."""
        angles = np.asarray(laser.angles, dtype=float)
        if beam_times is not None and not np.any(beam_times):
            beam_times = None
        return SensorDescription(-angles if mirrored else angles, float(laser.range_min),
                                 float(laser.range_max), float(laser.noise_stddev), float(laser.period),
                                 np.asarray(base_T_laser, dtype=float),
                                 None if beam_times is None else np.asarray(beam_times, dtype=float),
                                 float(noise_stddev_per_m))


@dataclass(frozen=True, eq=False)
class Measurement:
    """What the robot has at one scan, and nothing else.

    ``ranges`` follow REP 117 (+inf no return, -inf too close, NaN tolerated); ``odom_T_base`` is
    the wheel odometry's pose in its own frame (not the map's); ``cmd_vel`` is the last command
    sent; ``dt`` is the measured time since the previous scan (not the nominal period: real logs
    have gaps, repeats and backward stamps).
    """

    stamp: float
    dt: float
    ranges: np.ndarray
    sensor: SensorDescription
    odom_T_base: np.ndarray
    cmd_vel: tuple[float, float]


@dataclass(frozen=True, eq=False)
class Estimate:
    """A localizer's answer for one scan."""

    map_T_base: np.ndarray  # (3,) x, y, yaw
    covariance: np.ndarray  # (3, 3)
    corrected: bool  # a scan correction was applied at this step
    health: str  # one of HEALTH_STATES
    diagnostics: dict[str, float] = field(default_factory=dict)  # plotted per scan (inlier_share, ...)


@dataclass(frozen=True, eq=False)
class Drawables:
    """What a viewer or report may draw of a localizer's state; every part optional."""

    map_points: np.ndarray | None = None  # (M, 2) the points the localizer matches against, map frame
    particles: np.ndarray | None = None  # (P, 3) pose hypotheses, map frame
    particle_weights: np.ndarray | None = None  # (P,)
    scan_inliers: np.ndarray | None = None  # (valid beams,) bool: beams the last correction explained


@dataclass(frozen=True, eq=False)
class LocalizationMap:
    """The map a localizer is given, resolved by run preparation (which file, and its figures).

    ``grid`` is a ``maps.OccupancyGrid``. ``built_by_laser_stddev_m`` is the range noise of the
    laser that built the map (a laser-built wall stands about that far into free space), None for
    a map rasterized from exact geometry; ``surface_stddev_m`` is the map's surface error as
    ``duckiesim map`` measured it against the true world, None when unknown; ``surface_offset_m``
    how far its surfaces stand into free space as ``duckiesim map`` measured it (None: take
    ``built_by_laser_stddev_m``, a first guess that a noisier laser's walls fall short of).
    """

    grid: Any
    label: str
    built_by_laser_stddev_m: float | None = None
    surface_stddev_m: float | None = None
    surface_offset_m: float | None = None

    @property
    def surface_pull_back_m(self) -> float:
        """How far the grid's surfaces are moved back into the walls for matching."""
        if self.surface_offset_m is not None:
            return self.surface_offset_m
        return self.built_by_laser_stddev_m or 0.0

    @property
    def rasterized(self) -> bool:
        return self.built_by_laser_stddev_m is None


@dataclass(frozen=True, eq=False)
class LocalizerContext:
    """Everything a localizer factory is given. The settings are the run's typed configuration
    sections: ``settings.localization`` (the EKF family), ``settings.amcl``, and
    ``settings.localizer_options`` (a plain mapping for third-party localizers)."""

    sensor: SensorDescription
    map: LocalizationMap
    initial_map_T_base: np.ndarray | None  # None: no prior at all (--initial-pose unknown)
    initial_odom_T_base: np.ndarray  # the odometry reading at the instant of the initial pose
    settings: Any
    rng: np.random.Generator  # the only randomness a localizer may draw from
    name: str = ""  # the name it was selected by


class Localizer(ABC):
    """Base class of localizers (a duck-typed object with the same methods works too)."""

    @abstractmethod
    def reset(self, initial_map_T_base: np.ndarray | None) -> None:
        """Start over at a pose (None: nowhere known; search the map)."""

    @abstractmethod
    def step(self, measurement: Measurement) -> Estimate:
        """Predict with the odometry and correct with the scan."""

    def counters(self) -> dict:
        """Figures for metrics.json (corrections applied, rejected, ...)."""
        return {}

    def drawables(self) -> Drawables:
        return Drawables()
