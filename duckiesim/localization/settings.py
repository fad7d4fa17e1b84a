"""Typed settings of the localizers (kept apart so that config.py need not import the filters).

Each knob has one default, here or in the section type it names (registration, global search).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from duckiesim.errors import ConfigError
from duckiesim.localization.global_search import GlobalSearchConfig
from duckiesim.localization.registration import RegistrationConfig


def _check(section: str, name: str, value, low: float, high: float, *, low_open: bool = False,
           integer: bool = False) -> None:
    """A finite number (an integer if ``integer``) in [low, high] ((low, high] if ``low_open``)."""
    kind = isinstance(value, int) if integer else isinstance(value, (int, float))
    if kind and not isinstance(value, bool) and math.isfinite(value) \
            and (value > low if low_open else value >= low) and value <= high:
        return
    what = "an integer" if integer else "a number"
    bounds = f"({low:g}, {high:g}]" if low_open else f"[{low:g}, {high:g}]"
    raise ConfigError(f"{section}.{name} must be {what} in {bounds}, not {value!r}")


@dataclass(frozen=True)
class MotionNoise:
    """Motion noise in the style of Probabilistic Robotics' odometry model, plus a floor.

    For a motion (rot1, trans, rot2) the independent noise variances are
        var_rot1  = alpha1 rot1^2 + alpha2 trans^2
        var_trans = alpha3 trans^2 + alpha4 (rot1^2 + rot2^2)
        var_rot2  = alpha1 rot2^2 + alpha2 trans^2
    plus ``rotation_xy_var_per_rad2`` (rot1^2 + rot2^2) of isotropic position noise, and the floor adds white noise per second of elapsed time, so the covariance keeps growing
    (never singular) while the robot stands still.
    """

    alpha1: float = 0.05  # rad^2 of rotation noise per rad^2 of rotation
    alpha2: float = 0.01  # rad^2 of rotation noise per m^2 of translation
    alpha3: float = 0.02  # m^2 of translation noise per m^2 of translation
    alpha4: float = 0.01  # m^2 of translation noise per rad^2 of rotation
    floor_position_var_per_s: float = 1e-6  # m^2/s, isotropic in x and y
    floor_yaw_var_per_s: float = 1e-6  # rad^2/s
    # m^2 of position noise, in any direction, per rad^2 of rotation: a real robot turning in place
    # does not turn about its base origin (alpha4 only acts along the direction of travel, which a
    # turn in place does not have); 0.011 measured on the Intel lab's wheel odometry vs GMapping
    rotation_xy_var_per_rad2: float = 0.01
    # random-walk noise, proportional to the distance and the angle (not their squares): a wheel
    # encoder's error grows with the square root of the distance, and the alpha terms above,
    # summed over 40 small steps a second, add up to almost nothing (sum of d^2 -> 0 as the rate
    # grows). Sized for real wheels: 1.4 cm and 4 degrees per sqrt(m), 2.6 degrees per sqrt(rad)
    xy_var_per_m: float = 1e-4  # m^2 per m driven, isotropic
    yaw_var_per_m: float = 0.002  # rad^2 per m driven
    yaw_var_per_rad: float = 0.002  # rad^2 per rad turned

    def __post_init__(self):
        for name, value in vars(self).items():
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"motion noise {name} must be a finite number >= 0, got {value!r}")

    def motion_variances(self, rot1, trans, rot2) -> np.ndarray:
        """(..., 3) variances of (rot1, trans, rot2) for that motion."""
        rot1, trans, rot2 = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (rot1, trans, rot2)))
        return np.stack(
            [
                self.alpha1 * rot1**2 + self.alpha2 * trans**2,
                self.alpha3 * trans**2 + self.alpha4 * (rot1**2 + rot2**2),
                self.alpha1 * rot2**2 + self.alpha2 * trans**2,
            ],
            axis=-1,
        )

    def rotation_covariance(self, rot1, rot2, trans=0.0) -> np.ndarray:
        """(..., 3, 3) the noise added in the state frame: the isotropic position noise of a
        motion's rotation, and the random walks in distance and angle."""
        rot1, rot2, trans = (np.asarray(value, dtype=float) for value in (rot1, rot2, trans))
        turn2 = rot1 ** 2 + rot2 ** 2
        turned, driven = np.abs(rot1) + np.abs(rot2), np.abs(trans)
        xy = self.rotation_xy_var_per_rad2 * turn2 + self.xy_var_per_m * driven
        yaw = self.yaw_var_per_m * driven + self.yaw_var_per_rad * turned
        return xy[..., None, None] * np.diag([1.0, 1.0, 0.0]) + yaw[..., None, None] * np.diag([0.0, 0.0, 1.0])

    def floor_covariance(self, dt) -> np.ndarray:
        """(..., 3, 3) state-space floor noise accumulated over dt seconds."""
        dt = np.asarray(dt, dtype=float)
        diag = np.array([self.floor_position_var_per_s, self.floor_position_var_per_s, self.floor_yaw_var_per_s])
        return dt[..., None, None] * np.diag(diag)


@dataclass(frozen=True)
class RecoveryConfig:
    """When and how the ekf-icp localizer relocalizes (duckiesim/recovery.py)."""

    enabled: bool = True
    # scans fail or are gated out without a break for this long: "uncertain", and look for the
    # robot elsewhere (in seconds, not scans: 8 scans are 0.2 s at 40 Hz but 1.6 s at 5 Hz)
    uncertain_after_failures_s: float = 0.2
    # ... and a pose found elsewhere replaces the tracked one only after the failures have lasted
    # this long, the found pose has explained this many consecutive scans moved by the odometry,
    # and it explains the scan clearly better than the tracked pose (a wrong room that fits well
    # must not win over a tracked pose whose scans fail for a moment: say "uncertain" instead)
    elsewhere_after_s: float = 1.0
    elsewhere_min_checks: int = 5
    elsewhere_min_share_gain: float = 0.25  # the found pose's inlier share exceeds the tracked pose's by this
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
    # hypotheses that have each explained this many scans, none failing, none leading: the map is
    # symmetric here (a bare room): "uncertain", the estimate the best of them, its covariance spanning all
    symmetric_min_checks: int = 10

    def __post_init__(self):
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"recovery.enabled must be true or false, not {self.enabled!r}")
        for name, high in (("elsewhere_min_checks", 10**6), ("max_hypotheses", 1000), ("max_failures", 10**6),
                           ("symmetric_min_checks", 10**6)):
            _check("recovery", name, getattr(self, name), 1 if name != "max_failures" else 0, high, integer=True)
        for name, low, high, low_open in (
                ("uncertain_after_failures_s", 0.0, 3600.0, False), ("elsewhere_after_s", 0.0, 3600.0, False),
                ("elsewhere_min_share_gain", 0.0, 1.0, False),
                ("search_interval_s", 0.0, 3600.0, False), ("min_search_score", 0.0, 1.0, False),
                ("min_inlier_share", 0.0, 1.0, False), ("evidence_margin", 0.0, 1e6, False),
                ("merge_distance_m", 0.0, 1e5, False), ("merge_yaw_deg", 0.0, 360.0, False),
                ("max_reset_variance", 0.0, 1e12, True), ("min_jump_m", 0.0, 1e5, False),
                ("min_jump_deg", 0.0, 360.0, False)):
            _check("recovery", name, getattr(self, name), low, high, low_open=low_open)


@dataclass(frozen=True)
class LocalizerConfig:
    initial_stddev: tuple[float, float, float] = (0.3, 0.3, 0.2)  # m, m, rad: the prior's spread
    gate_probability: float = 0.999
    motion_noise: MotionNoise = field(default_factory=MotionNoise)
    icp_score_scale: float = 1.0  # ekf-icp-original: R = scale x fitness (the report gives no value)
    original_process_variance: float = 1.0  # ekf-icp-original: Q = I per prediction, as the original
    # a swept scan (the sensor declares beam times) is deskewed by the odometry's motion before registration
    deskew: bool = True
    uncertain_after_s: float = 0.5  # no accepted correction for this long: "uncertain"
    # ... for this long, or corrections rejected without a break for lost_after_rejections_s: "lost";
    # either needs at least lost_min_failed_scans failed scans in a row (a real log's gap of a
    # second between two scans is not a second of failures)
    lost_after_s: float = 5.0
    lost_after_rejections_s: float = 5.0
    lost_min_failed_scans: int = 4
    # the prediction, not the scan, is wrong when the gate keeps rejecting registrations that
    # explain this share of the scan and agree with each other through the odometry for
    # reanchor_after_s: the covariance is widened by the observed innovation and the scan fused
    # (real odometry turning in place drifts faster than any motion model a gate can trust)
    # a registration that explains less than this share of the scan is kept only if at most
    # max_see_through_share of its beams pass through a mapped wall more than see_through_margin_m
    # before their return (clutter shortens beams; a wrong pose sees through walls)
    see_through_check_below_share: float = 0.5
    max_see_through_share: float = 0.25
    see_through_margin_m: float = 0.3  # a SLAM map's walls are a few cm off and doors open
    # a gated-out registration still pulls, scaled down to the gate (ekf_icp._soft_update). Off: on
    # Intel it walked the estimate onto a corridor's consistent but wrong registrations (max error
    # 57 cm with it, 20 cm without; 98.4% / 98.7% of poses within 10 cm); in simulation no scan is
    # gated out since the odometry noise became a random walk, so it changes nothing there
    soft_gate: bool = False
    reanchor_after_s: float = 0.3
    reanchor_min_inlier_share: float = 0.6  # a gated-out scan explained less than this neither joins nor cuts a streak
    reanchor_max_disagreement_m: float = 0.05  # consecutive registrations agree within this ...
    reanchor_max_disagreement_deg: float = 2.0  # ... and this, after the odometry between them
    # ... and only for an error the odometry could have made since the last accepted correction:
    # position reanchor_max_error_m + per_m x distance + m_per_rad x rotation, yaw likewise
    # (Intel's wheel odometry against GMapping: 5.5% of distance, up to 9 cm over a turn in place;
    # at the end of one fast turn it reported a few degrees while registrations explaining 97% of
    # the scan, consistent with each other, walked 3.5 to 10.7 deg off the prediction in 3 s: half
    # its reported turn, not a fifth, so that the gate does not hold the estimate 11 deg off)
    reanchor_max_error_m: float = 0.05
    reanchor_error_per_m: float = 0.15
    reanchor_error_m_per_rad: float = 0.1
    reanchor_max_error_deg: float = 2.0
    reanchor_error_rad_per_m: float = 0.1
    reanchor_error_rad_per_rad: float = 0.5
    # ... or for any error up to reanchor_better_max_error_m / _deg when the registrations explain
    # reanchor_min_share_gain more of the scan than the corrections accepted lately (their moving
    # mean): the estimate, walked onto a wrong minimum by poorly mapped scans, is the one at fault.
    # (Intel, held out: accepted registrations explaining 50-70% of the scans led the estimate 20 cm
    # off, then ones explaining 80-89% said so for 4 s and were gated out.) A corridor's aliased
    # registrations fit no better than the tracked pose, and a kidnapping moves the robot farther
    reanchor_min_share_gain: float = 0.15
    reanchor_better_max_error_m: float = 0.5
    reanchor_better_max_error_deg: float = 10.0
    recovery: RecoveryConfig = field(default_factory=RecoveryConfig)
    # scan-to-map registration; its noise model's sensor and map fields left None are filled from
    # the robot's laser and the map at run preparation
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    global_search: GlobalSearchConfig = field(default_factory=GlobalSearchConfig)

    def __post_init__(self):
        if len(self.initial_stddev) != 3:
            raise ConfigError(f"localization.initial_stddev must be 3 numbers (m, m, rad), not {self.initial_stddev!r}")
        for value in self.initial_stddev:
            _check("localization", "initial_stddev", value, 0.0, 1e5, low_open=True)
        _check("localization", "gate_probability", self.gate_probability, 0.0, 1.0, low_open=True)
        if self.gate_probability == 1.0:
            raise ConfigError("localization.gate_probability must be below 1 (1 gates nothing: use 0.999999)")
        for name in ("icp_score_scale", "original_process_variance"):
            _check("localization", name, getattr(self, name), 0.0, 1e12, low_open=True)
        for name in ("uncertain_after_s", "lost_after_s", "lost_after_rejections_s"):
            _check("localization", name, getattr(self, name), 0.0, 1e6, low_open=True)
        if not isinstance(self.soft_gate, bool):
            raise ConfigError(f"localization.soft_gate must be true or false, not {self.soft_gate!r}")
        _check("localization", "lost_min_failed_scans", self.lost_min_failed_scans, 1, 10**9, integer=True)
        for name, high in (("see_through_check_below_share", 1.0), ("max_see_through_share", 1.0),
                           ("see_through_margin_m", 1e3), ("reanchor_after_s", 1e6), ("reanchor_min_inlier_share", 1.0),
                           ("reanchor_max_disagreement_m", 1e3), ("reanchor_max_disagreement_deg", 180.0),
                           ("reanchor_max_error_m", 1e3), ("reanchor_error_per_m", 1e3),
                           ("reanchor_error_m_per_rad", 1e3), ("reanchor_max_error_deg", 180.0),
                           ("reanchor_error_rad_per_m", 1e3), ("reanchor_error_rad_per_rad", 1e3),
                           ("reanchor_min_share_gain", 1.0), ("reanchor_better_max_error_m", 1e3),
                           ("reanchor_better_max_error_deg", 180.0)):
            _check("localization", name, getattr(self, name), 0.0, high)


@dataclass(frozen=True)
class AmclConfig:
    """Settings of the ``amcl`` localizer (duckiesim/localization/amcl.py).

    Names and defaults follow nav2_amcl's documented parameters (docs.nav2.org, "Configuring
    AMCL") unless a comment says otherwise; ROS 1 amcl's wiki names differ by a prefix
    (``odom_alpha1``, ``laser_z_hit``, ``kld_err``, ...).
    """

    # -- the particle filter --
    min_particles: int = 500  # nav2 min_particles 500
    max_particles: int = 2000  # nav2 max_particles 2000
    pf_err: float = 0.01  # ROS 1 amcl kld_err 0.01 (nav2's pf_err default is 0.05)
    pf_z: float = 0.99  # nav2 pf_z 0.99
    kld_bin_xy_m: float = 0.5  # amcl's pf_kdtree cell size, hard-coded (pf.c: 0.50 m) ...
    kld_bin_yaw_deg: float = 10.0  # ... and 10 deg; not a parameter in amcl
    resample_interval: int = 1  # nav2 resample_interval 1
    # -- the odometry motion model (nav2 DifferentialMotionModel, ROS 1 odom_model_type "diff") --
    alpha1: float = 0.2  # nav2 alpha1 0.2: rotation noise from rotation
    alpha2: float = 0.2  # nav2 alpha2 0.2: rotation noise from translation
    alpha3: float = 0.2  # nav2 alpha3 0.2: translation noise from translation
    alpha4: float = 0.2  # nav2 alpha4 0.2: translation noise from rotation
    update_min_d: float = 0.25  # nav2 update_min_d 0.25 m (here: Euclidean; nav2 tests |dx|, |dy| apart)
    update_min_a: float = 0.2  # nav2 update_min_a 0.2 rad
    # -- the likelihood-field laser model (nav2 laser_model_type "likelihood_field") --
    laser_likelihood_max_dist: float = 2.0  # nav2 laser_likelihood_max_dist 2.0 m
    laser_min_range: float = -1.0  # nav2 laser_min_range -1.0: <= 0 uses the sensor's range_min
    laser_max_range: float = -1.0  # ROS 1 laser_max_range -1.0 (nav2's default is 100.0): the sensor's
    max_beams: int = 60  # nav2 max_beams 60
    z_hit: float = 0.5  # nav2 z_hit 0.5
    z_rand: float = 0.5  # nav2 z_rand 0.5
    sigma_hit: float = 0.2  # nav2 sigma_hit 0.2 m
    # -- recovery (Augmented MCL). nav2's defaults are 0.0 and 0.0 (recovery off); these are the
    # values ROS 1 amcl's wiki suggests ("a good value might be 0.001" / "0.1"), so that a kidnapped
    # robot is found again --
    recovery_alpha_slow: float = 0.001
    recovery_alpha_fast: float = 0.1
    # amcl zeroes w_slow and w_fast after every injection "to avoid spiraling off into complete
    # randomness"; that also ends injection one update after a kidnap. duckiesim instead averages
    # the likelihood over the particles that were not just injected (no spiral) and keeps the
    # averages, as Probabilistic Robotics' Augmented_MCL (table 8.3). True: amcl's reset.
    recovery_reset_averages: bool = False
    # -- the initial pose's spread --
    initial_cov_xx: float = 0.25  # nav2 initial_cov_xx 0.5 * 0.5 m^2
    initial_cov_yy: float = 0.25  # nav2 initial_cov_yy 0.5 * 0.5 m^2
    initial_cov_aa: float = 0.06853891945200942  # nav2 initial_cov_aa (pi/12)^2 rad^2
    # -- duckiesim's own (amcl has no health or covariance floor) --
    covariance_floor_xy: float = 1e-6  # m^2 added to x and y variance: SPD even if particles coincide
    covariance_floor_yaw: float = 1e-6  # rad^2 added to yaw variance
    tracking_min_cluster_weight: float = 0.8  # "tracking": the best cluster holds this share, ...
    tracking_max_position_stddev_m: float = 0.5  # ... its position stddev (major axis) is under this ...
    tracking_max_yaw_stddev_rad: float = 0.5  # ... and its yaw stddev under this (amcl's default alphas
    # keep a tracking cloud at 0.25-0.35 rad: 0.2 rad of odometry noise per 0.25 m)
    lost_max_cluster_weight: float = 0.5  # "lost": the best cluster holds less than this share, ...
    lost_min_position_stddev_m: float = 1.0  # ... or spreads more than this (a global start) ...
    lost_min_yaw_stddev_rad: float = 1.0  # ... or this in yaw ...
    lost_min_injection: float = 0.5  # ... or more than this share of particles is being injected

    def __post_init__(self):
        import math

        from duckiesim.errors import ConfigError

        def _amcl_error(key: str, rule: str) -> ConfigError:
            return ConfigError(f"amcl.{key} {rule}")

        for name, value in vars(self).items():
            if name == "recovery_reset_averages":
                if not isinstance(value, bool):
                    raise _amcl_error(name, f"must be true or false, got {value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise _amcl_error(name, f"must be a number, got {value!r}")
            if not math.isfinite(value):
                raise _amcl_error(name, f"must be finite, got {value!r}")
            if name not in ("laser_min_range", "laser_max_range") and value < 0:
                raise _amcl_error(name, f"must be >= 0, got {value!r}")
        for name in ("min_particles", "max_particles", "resample_interval", "max_beams"):
            if not isinstance(getattr(self, name), int):
                raise _amcl_error(name, f"must be an integer, got {getattr(self, name)!r}")
        if self.min_particles < 1:
            raise _amcl_error("min_particles", "must be >= 1")
        if self.max_particles > 1_000_000:
            raise _amcl_error("max_particles", f"must be at most 1,000,000 (nav2's default is 2000), "
                                               f"not {self.max_particles}")
        if self.max_beams > 100_000:
            raise _amcl_error("max_beams", f"must be at most 100,000 (a laser's beams), not {self.max_beams}")
        if self.resample_interval > 10**6:
            raise _amcl_error("resample_interval", f"must be at most 1,000,000, not {self.resample_interval}")
        if self.max_particles < self.min_particles:
            raise _amcl_error("max_particles", "must be >= min_particles")
        if self.resample_interval < 1:
            raise _amcl_error("resample_interval", "must be >= 1")
        if self.max_beams < 2:
            raise _amcl_error("max_beams", "must be >= 2 (nav2 skips the laser update below 2)")
        for name in ("pf_err", "kld_bin_xy_m", "kld_bin_yaw_deg", "laser_likelihood_max_dist",
                     "sigma_hit"):
            if not getattr(self, name) > 0:
                raise _amcl_error(name, f"must be > 0, got {getattr(self, name)!r}")
        if not 0 < self.pf_z < 1:
            raise _amcl_error("pf_z", f"must be in (0, 1), got {self.pf_z!r}")
        if not self.pf_err < 1:
            raise _amcl_error("pf_err", f"must be < 1, got {self.pf_err!r}")
        if self.kld_bin_yaw_deg > 360:
            raise _amcl_error("kld_bin_yaw_deg", f"must be <= 360, got {self.kld_bin_yaw_deg!r}")
        if not self.z_hit + self.z_rand > 0:
            raise _amcl_error("z_hit", "plus z_rand must be > 0")
        for name in ("recovery_alpha_slow", "recovery_alpha_fast", "tracking_min_cluster_weight",
                     "lost_max_cluster_weight", "lost_min_injection"):
            if getattr(self, name) > 1:
                raise _amcl_error(name, f"must be <= 1, got {getattr(self, name)!r}")
        if self.recovery_alpha_slow > self.recovery_alpha_fast:
            raise _amcl_error("recovery_alpha_slow", "must be <= recovery_alpha_fast")
        if 0 < self.laser_max_range <= self.laser_min_range:
            raise _amcl_error("laser_max_range", "must be > laser_min_range (or <= 0: the sensor's)")
