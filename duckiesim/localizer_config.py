"""Typed settings of the localizer (kept apart so that config.py need not import the filter)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class MotionNoiseConfig:
    alpha1: float = 0.05
    alpha2: float = 0.01
    alpha3: float = 0.02
    alpha4: float = 0.01
    floor_position_var_per_s: float = 1e-6
    floor_yaw_var_per_s: float = 1e-6


@dataclass(frozen=True)
class LocalizerConfig:
    initial_stddev: tuple[float, float, float] = (0.3, 0.3, 0.2)  # m, m, rad: the prior's spread
    gate_probability: float = 0.999
    motion_noise: MotionNoiseConfig = field(default_factory=MotionNoiseConfig)
    icp_score_scale: float = 1.0  # ekf-icp-seed: R = scale x fitness (the report gives no value)
    seed_process_variance: float = 1.0  # ekf-icp-seed: Q = I per prediction, as the original
    uncertain_after_s: float = 0.5  # no accepted correction for this long: "uncertain"
    lost_after_s: float = 2.0  # ... for this long, or this many consecutive rejections: "lost"
    lost_after_rejections: int = 20
    # The map's surface error is shared by the points of a stretch of wall (its sub-cell offset):
    map_error_correlation_m: float = 1.5  # m; 1.0 gave a registration NEES of 5.0, 1.5 gives 3.9
    map_surface_stddev_m: float | None = None  # None: resolution / sqrt(12)
    # A direction with less information than this share of the best one counts as unmeasured: on
    # a real grid a corridor's walls look slightly tilted and leak ~4e-4 along the axis, which
    # 40 updates a second would add up into false certainty.
    min_relative_information: float = 3e-3
