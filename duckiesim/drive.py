"""Differential-drive kinematics and wheel-encoder odometry (numpy only).

Odometry integrates the encoders' wheel angles with the midpoint (second-order Runge-Kutta)
unicycle model. Encoder noise is Gaussian on each wheel's angle increment, proportional to the
increment's size; a slip-like bias scales the left/right wheel increments (``slip`` = fractional
radius error, positive makes the left wheel look faster), the kind of systematic error real
odometry has.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from duckiesim import se2


@dataclass(frozen=True)
class DiffDriveGeometry:
    wheel_radius: float
    wheel_separation: float
    axle_x: float = 0.0  # the wheel axle's midpoint, ahead of base_link along its x axis

    def wheel_speeds(self, v: float, w: float) -> tuple[float, float]:
        """(left, right) wheel angular velocities in rad/s for a body twist (v, w)."""
        half = 0.5 * w * self.wheel_separation
        return (v - half) / self.wheel_radius, (v + half) / self.wheel_radius

    def twist(self, left_rate: float, right_rate: float) -> tuple[float, float]:
        """Body (v, w) from wheel angular velocities (or increments, giving a displacement)."""
        left, right = left_rate * self.wheel_radius, right_rate * self.wheel_radius
        return 0.5 * (left + right), (right - left) / self.wheel_separation


@dataclass(frozen=True)
class EncoderNoise:
    """Per-increment noise: stddev = ``noise_stddev_per_rad`` x sqrt(|delta angle|) (a random walk)."""

    noise_stddev_per_rad: float = 0.0  # wheel-angle noise, rad per sqrt(rad) turned
    slip: float = 0.0  # fractional radius error: left looks faster, right slower

    def __post_init__(self):
        from duckiesim.errors import ConfigError

        for name, low, high in (("noise_stddev_per_rad", 0.0, 1.0), ("slip", -0.5, 0.5)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high:
                raise ConfigError(f"encoders.{name} must be in [{low:g}, {high:g}], not {value!r}")


class WheelOdometry:
    """Integrates wheel encoder angles into ``odom_T_base``; odom starts at the first reading.

    The unicycle model holds for the axle's midpoint, not for a base_link placed elsewhere (mybot's
    root link is 0.1 m behind its axle): integrate the axle and report the base through it.
    """

    def __init__(self, geometry: DiffDriveGeometry, noise: EncoderNoise, rng: np.random.Generator):
        self.geometry = geometry
        self.noise = noise
        self.rng = rng
        self._base_T_axle = np.array([geometry.axle_x, 0.0, 0.0])
        self._odom_T_axle = self._base_T_axle.copy()
        self._last_angles: np.ndarray | None = None

    @property
    def odom_T_base(self) -> np.ndarray:
        return se2.compose(self._odom_T_axle, se2.inverse(self._base_T_axle))

    def update(self, left_angle: float, right_angle: float) -> np.ndarray:
        angles = np.array([left_angle, right_angle], dtype=float)
        if self._last_angles is None:
            self._last_angles = angles
            return self.odom_T_base
        delta = angles - self._last_angles
        self._last_angles = angles
        if self.noise.noise_stddev_per_rad > 0:
            delta = delta + self.rng.normal(0.0, 1.0, 2) * self.noise.noise_stddev_per_rad * np.sqrt(np.abs(delta))
        delta = delta * np.array([1.0 + self.noise.slip, 1.0 - self.noise.slip])
        distance, rotation = self.geometry.twist(delta[0], delta[1])
        x, y, yaw = self._odom_T_axle
        heading = yaw + 0.5 * rotation
        self._odom_T_axle = np.array([x + distance * np.cos(heading), y + distance * np.sin(heading),
                                      se2.wrap_angle(yaw + rotation)])
        return self.odom_T_base
