"""Differential-drive kinematics and wheel-encoder odometry (numpy only).

Odometry integrates the encoders' wheel angles with the midpoint (second-order Runge-Kutta)
unicycle model. Its errors (``EncoderNoise``, every one 0 by default: ideal odometry) are those
of real differential-drive odometry (Borenstein & Feng, "Measurement and correction of systematic
odometry errors in mobile robots", IEEE T-RA 1996, the UMBmark paper):
- random: Gaussian noise on each wheel's angle increment, its variance proportional to the
  increment's size (a random walk per wheel);
- systematic, the odometry's belief against the truth: ``slip``, unequal wheel radii (UMBmark's
  E_d = (1 + slip) / (1 - slip)); ``radius_scale_error``, both radii (its scale error E_s:
  a straight drive reads (1 + e) x its true length); ``track_error``, the track width (its E_b:
  a turn reads 1 / (1 + e) of the true angle);
- command-dependent: ``turn_slip_per_rad_s``, wheels that skid in a turn over-count the
  rotation by this fraction per rad/s of yaw rate (turning in place at 1.2 rad/s with 0.02: 2.4%);
  ``accel_slip_per_m_s2``, wheels that spin up faster than the ground moves (and skid braking)
  over-count the distance while accelerating and under-count it while braking, by this fraction
  per m/s^2 (0.05 at 1 m/s^2: 5% of the distance driven meanwhile).
``REAL_ROBOT_ENCODERS`` is a preset of all of them at the size of a small uncalibrated robot.
"""

from __future__ import annotations

import math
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
    """The odometry's errors (see the module's docstring); every default 0: ideal odometry.

    Noise: stddev = ``noise_stddev_per_rad`` x sqrt(|delta angle|) per wheel (a random walk).
    """

    noise_stddev_per_rad: float = 0.0  # wheel-angle noise, rad per sqrt(rad) turned
    slip: float = 0.0  # fractional radius error: left looks faster, right slower
    radius_scale_error: float = 0.0  # both wheels' radius, odometry's belief / truth - 1
    track_error: float = 0.0  # the wheel separation, odometry's belief / truth - 1
    turn_slip_per_rad_s: float = 0.0  # rotation over-counted, fraction per rad/s of yaw rate
    accel_slip_per_m_s2: float = 0.0  # distance over-counted speeding up (under-counted braking), per m/s^2

    RANGES = {"noise_stddev_per_rad": (0.0, 1.0), "slip": (-0.5, 0.5), "radius_scale_error": (-0.5, 0.5),
              "track_error": (-0.5, 0.5), "turn_slip_per_rad_s": (0.0, 0.5), "accel_slip_per_m_s2": (0.0, 0.5)}

    def __post_init__(self):
        from duckiesim.errors import ConfigError

        for name, (low, high) in self.RANGES.items():
            value = getattr(self, name)
            number = not isinstance(value, bool) and isinstance(value, (int, float))
            if not number or not low <= value <= high:  # (NaN fails the comparison)
                raise ConfigError(f"encoders.{name} must be in [{low:g}, {high:g}], not {value!r}")


# A small uncalibrated robot (Pioneer / TurtleBot class), UMBmark's error model at sizes chosen
# for such a robot, not taken from one robot's datasheet: a 1.5% scale error (tyres under load
# roll on a smaller radius than the nominal), the wheels' radii 0.4% apart (E_d = 1.004), an
# effective track 2% wider than the nominal (a wide tyre's contact patch and the caster's scrub:
# turns read 2% more, on top of the scale error's 1.5%), 2% more rotation per rad/s of turn
# (skidding), and per-wheel noise of 0.05 rad per sqrt(rad) (the size the real-data issue tried).
# Measured on mybot, 60 s, seeds 0-2 (tests/test_robustness_world.py checks the first): figure8
# (17.7 m) ends 3.0-11.7% of the distance off (0.5-2.1 m, 8-57 degrees), patrol (20.6 m)
# 4.5-9.9%; the Intel lab's real odometry: about 5% (26 m after its 45 minutes); ideal: 0.04%.
REAL_ROBOT_ENCODERS = EncoderNoise(noise_stddev_per_rad=0.05, slip=0.002, radius_scale_error=0.015,
                                   track_error=-0.02, turn_slip_per_rad_s=0.02)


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
        self._axle_T_base = tuple(se2.inverse(self._base_T_axle).tolist())
        self._last_angles: tuple[float, float] | None = None
        self._last_speed = 0.0  # m/s along the motion, for accel_slip_per_m_s2

    @property
    def odom_T_base(self) -> np.ndarray:
        """se2.compose(odom_T_axle, axle_T_base), in floats (once a scan)."""
        x, y, yaw = self._odom_T_axle.tolist()
        bx, by, byaw = self._axle_T_base
        c, s = math.cos(yaw), math.sin(yaw)
        return np.array([x + c * bx - s * by, y + s * bx + c * by, se2.wrap_angle(yaw + byaw)])

    def update(self, left_angle: float, right_angle: float, dt: float | None = None) -> np.ndarray:
        """The pose after the wheels reached these angles, ``dt`` s after the last reading (needed
        only by ``turn_slip_per_rad_s``, which grows with the yaw rate). In floats: this runs once
        a scan, on two numbers."""
        left, right = float(left_angle), float(right_angle)
        if self._last_angles is None:
            self._last_angles = (left, right)
            return self.odom_T_base
        delta_left, delta_right = left - self._last_angles[0], right - self._last_angles[1]
        self._last_angles = (left, right)
        noise = self.noise
        if noise.noise_stddev_per_rad > 0:
            draw_left, draw_right = self.rng.normal(0.0, 1.0, 2).tolist()
            delta_left += draw_left * noise.noise_stddev_per_rad * math.sqrt(abs(delta_left))
            delta_right += draw_right * noise.noise_stddev_per_rad * math.sqrt(abs(delta_right))
        delta_left, delta_right = delta_left * (1.0 + noise.slip), delta_right * (1.0 - noise.slip)
        distance, rotation = self.geometry.twist(delta_left, delta_right)
        if noise.radius_scale_error:  # the odometry's radius: (1 + e) x the true one
            distance, rotation = distance * (1.0 + noise.radius_scale_error), rotation * (1.0 + noise.radius_scale_error)
        if noise.track_error:  # the odometry's track: (1 + e) x the true one
            rotation = rotation / (1.0 + noise.track_error)
        if noise.turn_slip_per_rad_s and dt is not None and dt > 0:
            rotation = rotation * (1.0 + noise.turn_slip_per_rad_s * abs(rotation) / dt)
        if noise.accel_slip_per_m_s2 and dt is not None and dt > 0:
            speed = distance / dt
            # speeding up (|v| growing) over-counts, braking under-counts; the true speed's change
            acceleration = (abs(speed) - abs(self._last_speed)) / dt
            self._last_speed = speed
            distance = distance * max(0.0, 1.0 + noise.accel_slip_per_m_s2 * acceleration)
        x, y, yaw = self._odom_T_axle.tolist()
        heading = yaw + 0.5 * rotation
        self._odom_T_axle = np.array([x + distance * math.cos(heading), y + distance * math.sin(heading),
                                      se2.wrap_angle(yaw + rotation)])
        return self.odom_T_base
