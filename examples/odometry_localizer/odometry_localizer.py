"""A localizer written outside duckiesim: wheel odometry alone (dead reckoning).

It shows the whole plug-in interface and is the floor any real localizer must beat: its pose is
the initial pose moved by the odometry, its covariance grows with the motion as Probabilistic
Robotics' odometry model says, and it never corrects. Select it without touching duckiesim:

    PYTHONPATH=examples/odometry_localizer duckiesim run --localizer odometry_localizer:OdometryLocalizer
    pip install ./examples/odometry_localizer && duckiesim run --localizer odometry-only

Its settings come from the run configuration's ``localizer_options`` section, checked against
``OdometryLocalizer.Config`` (unknown keys are errors, as everywhere in duckiesim).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from duckiesim.localization.base import Estimate, Localizer, LocalizerContext, Measurement
from duckiesim.localization.ekf import predict_from_odometry
from duckiesim.localization.settings import MotionNoise


@dataclass(frozen=True)
class OdometryConfig:
    alpha1: float = 0.05  # rad^2 of rotation noise per rad^2 of rotation
    alpha2: float = 0.01  # rad^2 per m^2 of translation
    alpha3: float = 0.02  # m^2 per m^2 of translation
    alpha4: float = 0.01  # m^2 per rad^2 of rotation
    initial_stddev_m: float = 0.05
    initial_stddev_rad: float = 0.02


class OdometryLocalizer(Localizer):
    Config = OdometryConfig
    name = "odometry-only"

    def __init__(self, context: LocalizerContext):
        options: OdometryConfig = context.settings.localizer_options
        self.options = options
        self.noise = MotionNoise(options.alpha1, options.alpha2, options.alpha3, options.alpha4)
        self._last_odom = np.asarray(context.initial_odom_T_base, dtype=float)
        self.steps = 0
        self.reset(context.initial_map_T_base)

    def reset(self, initial_map_T_base):
        if initial_map_T_base is None:
            raise ValueError("odometry alone cannot start without an initial pose")
        o = self.options
        self.state = np.asarray(initial_map_T_base, dtype=float).copy()
        self.cov = np.diag([o.initial_stddev_m ** 2, o.initial_stddev_m ** 2, o.initial_stddev_rad ** 2])

    def step(self, measurement: Measurement) -> Estimate:
        self.state, self.cov = predict_from_odometry(self.state, self.cov, self._last_odom, measurement.odom_T_base,
                                                     self.noise, dt=max(measurement.dt, 0.0))
        self._last_odom = np.asarray(measurement.odom_T_base, dtype=float)
        self.steps += 1
        return Estimate(self.state.copy(), self.cov.copy(), corrected=False, health="uncertain")

    def counters(self) -> dict:
        return {"corrections_applied": 0, "odometry_steps": self.steps}
