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
class RecoveryConfig:
    """When and how the ekf-icp localizer relocalizes (duckiesim/recovery.py)."""

    enabled: bool = True
    uncertain_after_failures: int = 8  # consecutive failed or gated corrections (0.2 s at 40 Hz)
    search_interval_s: float = 0.25  # at most one global search per this much simulated time
    max_hypotheses: int = 6
    min_search_score: float = 0.3
    min_inlier_share: float = 0.7  # a hypothesis's registration must explain this much of the scan
    max_failures: int = 2  # a hypothesis that failed more often than this is dropped
    evidence_margin: float = 1.5  # adopt the leader once it is this far ahead (in summed inlier shares)
    merge_distance_m: float = 0.2
    merge_yaw_deg: float = 10.0
    max_reset_variance: float = 1.0  # caps the variance of an unconstrained direction after a reset
    min_jump_m: float = 0.2  # a relocalization this far from the estimate replaces it ...
    min_jump_deg: float = 10.0  # ... as does one this far in yaw


@dataclass(frozen=True)
class LocalizerConfig:
    initial_stddev: tuple[float, float, float] = (0.3, 0.3, 0.2)  # m, m, rad: the prior's spread
    gate_probability: float = 0.999
    motion_noise: MotionNoiseConfig = field(default_factory=MotionNoiseConfig)
    icp_score_scale: float = 1.0  # ekf-icp-seed: R = scale x fitness (the report gives no value)
    seed_process_variance: float = 1.0  # ekf-icp-seed: Q = I per prediction, as the original
    uncertain_after_s: float = 0.5  # no accepted correction for this long: "uncertain"
    lost_after_s: float = 1.0  # ... for this long, or this many consecutive rejections: "lost"
    lost_after_rejections: int = 40
    # The map's surface error is shared by the points of a stretch of wall (its sub-cell offset):
    map_error_correlation_m: float = 1.0  # m: registration NEES 2.7 on the shipped default map
    map_surface_stddev_m: float | None = None  # None: resolution / sqrt(12)
    # A direction with less information than this share of the best one counts as unmeasured: on
    # a real grid a corridor's walls look slightly tilted and leak ~4e-4 along the axis, which
    # 40 updates a second would add up into false certainty.
    min_relative_information: float = 3e-3
    recovery: RecoveryConfig = field(default_factory=RecoveryConfig)
