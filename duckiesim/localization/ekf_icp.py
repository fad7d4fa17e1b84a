"""EKF localizers on [x, y, yaw] corrected by registering each scan against the map.

``ekf-icp`` (``EkfIcpLocalizer``): predicted from wheel odometry; each scan is put in the map
frame through the predicted pose and the laser's extrinsic, registered, and the registered laser
pose becomes a base pose measurement with the registration's information matrix (zero along
directions the scan does not constrain), fused with a chi-square gate. Sustained failures start a
global search (recovery.py); a pose found elsewhere restarts the filter with the registration's
covariance. Once lost (or with no initial pose), the covariance spans the map until a
relocalization succeeds.

``ekf-icp-original`` (``OriginalEkfIcpLocalizer``): the original project's method for comparison:
cmd_vel prediction with Q = I per step, prior I, R = icp_score_scale x fitness, no gate, no recovery
(with correct time steps and the absolute registered pose, which the original got wrong).

Faults (no valid beam, too few correspondences, beams through mapped walls, a rejected innovation)
skip the correction and are counted by reason; the filter keeps predicting. On real data three
things keep ekf-icp on track: odometry noise as random walks in distance and angle; a run of
gated-out registrations that agree with each other through the odometry, by an
error the odometry could have made, re-anchors the filter (turns in place with real wheels); and a
registration that explains little of the scan is kept unless its beams see through mapped walls
(clutter shortens beams, a wrong pose does not). ``soft_gate`` (off by default) lets a gated-out
registration still pull, scaled down to the gate. Health (tracking / uncertain / lost) comes from
sustained evidence: how long since the last accepted correction, and how many consecutive scans
failed or were gated out.
"""

from __future__ import annotations

import math
import re
from collections import Counter

import numpy as np
from scipy.linalg.lapack import dsyevd as _dsyevd

from duckiesim import se2
from duckiesim.errors import ConfigError
from duckiesim.localization import ekf, ekf_kernel
from duckiesim.localization.base import Drawables, Estimate, Localizer, LocalizerContext, Measurement
from duckiesim.localization.deskew import deskew
from duckiesim.localization.registration import RegistrationConfig, ScanToMapRegistration, get_registration
from duckiesim.localization.settings import LocalizerConfig
from duckiesim.maps import beams_through_walls, grid_to_points
from duckiesim.scan import scan_to_points

# the fully measured update as one compiled call (ekf_kernel), else numpy (tests switch it off to
# hold the two equal)
USE_KERNEL = ekf_kernel.AVAILABLE


def _floats(values) -> list:
    """A pose or small vector as Python floats (ndarray.tolist is the quick way)."""
    return values.tolist() if isinstance(values, np.ndarray) else [float(v) for v in values]


def map_registration(config: RegistrationConfig, sensor, localization_map,
                     reuse=None) -> tuple[ScanToMapRegistration, np.ndarray]:
    """(registration, map points (M, 2)): the scan-to-map registration on ``localization_map`` (a
    ``base.LocalizationMap``) for ``sensor``'s scans, as ekf-icp registers them; ``reuse`` if it is
    that registration already (building one takes seconds on a building's map)."""
    grid = localization_map.grid
    # a grid built from laser scans has its surfaces about one range stddev (of the laser that
    # built it) toward free space
    map_points = grid_to_points(grid, surface_offset_m=localization_map.surface_pull_back_m)
    # one noise figure for every beam: the declared noise at half the range (a noise growing with
    # range sized at 1 cm gated a low-cost unit's far half out: lost for 7 s of 60)
    resolved = config.resolved(sensor.noise_stddev_at(0.5 * sensor.range_max), grid.resolution,
                               localization_map.surface_stddev_m)
    if isinstance(reuse, ScanToMapRegistration) and reuse.config == resolved \
            and np.array_equal(reuse.map_points, map_points):
        return reuse, map_points
    return get_registration(resolved, map_points), map_points


class _ScanToMapEkf(Localizer):
    """What both EKF localizers share: the map, the registration, the counters and the health."""

    supports_unknown_start = False

    def __init__(self, context: LocalizerContext):
        config: LocalizerConfig = context.settings.localization
        self.config = config
        self.sensor = context.sensor
        self.base_T_laser = context.sensor.base_T_laser
        self.angles = context.sensor.angles
        self._beam_directions = np.vstack([np.cos(self.angles), np.sin(self.angles)])  # (2, beams)
        self._laser_T_base = se2.inverse(self.base_T_laser)
        times = context.sensor.beam_times
        self._beam_times = times if config.deskew and times is not None and np.any(times) else None
        self._twist = np.zeros(3)  # the base's (vx, vy, w) by the odometry over the last step
        self._range_max = float(context.sensor.range_max)
        localization_map = context.map
        self.grid = localization_map.grid
        self.registration, self.map_points = map_registration(config.registration, context.sensor, localization_map)
        self._extent = _map_extent(self.map_points)
        self._last_odom = np.asarray(context.initial_odom_T_base, dtype=float)
        self.applied = 0
        self.rejected = 0
        self.skipped = Counter()
        self.non_positive_dt_steps = 0
        self._inliers = None
        self.reset(context.initial_map_T_base)

    # -- the interface ----------------------------------------------------------------------------

    def reset(self, initial_map_T_base: np.ndarray | None) -> None:
        if initial_map_T_base is None and not self.supports_unknown_start:
            raise ConfigError(f"the {type(self).__name__} localizer needs an initial pose "
                              "(an unknown one needs ekf-icp with recovery enabled)")
        self.lost = initial_map_T_base is None
        self.state = self._extent[0].copy() if self.lost else np.asarray(initial_map_T_base, dtype=float).copy()
        self.cov = self._initial_covariance()
        self._since_accepted = 0.0
        self._consecutive_failures = 0
        self._failing_s = 0.0  # how long the current run of failed scans has lasted
        self._rejecting_s = 0.0  # ... of gate rejections
        self._step_dt = 0.0
        self._last_inlier_share = 0.0
        self._accepted_share = None  # the inlier share of the corrections accepted lately (a moving mean)
        self._travel_m = self._turn_rad = 0.0  # odometry since the last accepted correction

    def step(self, measurement: Measurement) -> Estimate:
        dt = self._checked_dt(measurement.dt)
        self._step_dt = dt
        motion = self._predict(measurement, dt)
        if self._beam_times is not None:  # (only a swept scan's deskew needs the twist)
            self._twist = np.asarray(motion, dtype=float) / dt if dt > 0.0 else np.zeros(3)
        rejected_before = self.rejected
        self._travel_m += math.hypot(motion[0], motion[1])
        self._turn_rad += abs(float(motion[2]))
        accepted, result = self._correct_or_relocalize(measurement.ranges, motion)
        self._last_inlier_share = 0.0 if result is None else float(result.inlier_share)
        if accepted:
            if result is not None:  # (a relocalization has none)
                share = self._last_inlier_share
                self._accepted_share = share if self._accepted_share is None else \
                    (1.0 - ACCEPTED_SHARE_WEIGHT) * self._accepted_share + ACCEPTED_SHARE_WEIGHT * share
            self._since_accepted, self._consecutive_failures = 0.0, 0
            self._failing_s = self._rejecting_s = 0.0
            self._travel_m = self._turn_rad = 0.0
        else:
            self._since_accepted += dt
            self._consecutive_failures += 1
            if self._consecutive_failures > 1:
                self._failing_s += dt
            self._rejecting_s = self._rejecting_s + dt if self.rejected > rejected_before else 0.0
        self._after_step(measurement.ranges, motion)
        self._inliers = None if result is None else result.inlier_mask
        diagnostics = {} if result is None else {"inlier_share": float(result.inlier_share)}
        return Estimate(self.state.copy(), self.cov.copy(), accepted, self.health(), diagnostics)

    def counters(self) -> dict:
        return {"corrections_applied": self.applied, "corrections_rejected": self.rejected,
                "corrections_skipped": int(sum(self.skipped.values())),
                "corrections_skipped_by_reason": dict(sorted(self.skipped.items())),
                "non_positive_dt_steps": self.non_positive_dt_steps}

    def drawables(self) -> Drawables:
        return Drawables(map_points=self.map_points, scan_inliers=self._inliers)

    def health(self) -> str:
        if self.lost:
            return "lost"
        if self._since_accepted >= self.config.uncertain_after_s or self._failing_long():
            return "uncertain"
        return "tracking"

    def _failing_long(self) -> bool:
        """Scans have failed without a break for recovery.uncertain_after_failures_s (and at least
        two of them: one scan is no trend)."""
        return self._consecutive_failures >= 2 and self._failing_s >= self.config.recovery.uncertain_after_failures_s

    # -- the parts the two methods differ in -------------------------------------------------------

    def _initial_covariance(self) -> np.ndarray:
        raise NotImplementedError

    def _predict(self, measurement: Measurement, dt: float) -> np.ndarray:
        """Predict; returns the base motion the odometry reports since the last step."""
        raise NotImplementedError

    def _fuse(self, measured_map_T_base: np.ndarray, result, jacobian: np.ndarray) -> bool:
        """Fuse a registered pose; True if accepted."""
        raise NotImplementedError

    def _correct_or_relocalize(self, ranges: np.ndarray, motion: np.ndarray):
        return self.correct(ranges)

    def _after_step(self, ranges: np.ndarray, motion: np.ndarray) -> None:
        pass

    # -- shared machinery ---------------------------------------------------------------------------

    def _checked_dt(self, dt: float) -> float:
        """Real logs have repeated and backward stamps: no time passes there (counted)."""
        if not (math.isfinite(dt) and dt > 0.0):
            self.non_positive_dt_steps += 1
            return 0.0
        return float(dt)

    def _odometry_motion(self, odom_T_base: np.ndarray) -> np.ndarray:
        return np.array(ekf.between(self._last_odom, odom_T_base))  # se2.between, in floats

    def _laser_jacobian(self, map_T_base: np.ndarray) -> np.ndarray:
        return se2.compose_jacobian(map_T_base, self.base_T_laser)  # d(map_T_laser) / d(map_T_base)

    def _scan_points(self, ranges: np.ndarray) -> np.ndarray:
        """scan.scan_to_points with the beams' directions computed once; (M, 2), stored as (2, M)
        (a transposed view), the layout registration works in. A reading at range_max is a driver's
        "no return" (LaserScan: values beyond [range_min, range_max] are not measurements). A swept
        scan is deskewed: each beam moved to the stamp's laser frame by the odometry's motion."""
        ranges = np.asarray(ranges, dtype=float)
        if ranges.shape != self.angles.shape:
            return scan_to_points(ranges, self.angles)
        valid = np.isfinite(ranges) & (ranges < self._range_max)
        if self._beam_times is None and valid.all():
            return (self._beam_directions * ranges).T
        points = (self._beam_directions[:, valid] * ranges[valid]).T
        if self._beam_times is not None:
            points = deskew(points, self._beam_times[valid], self._twist, self.base_T_laser)
        return points

    def correct(self, ranges: np.ndarray):
        """Register the scan and update; returns (accepted, registration result)."""
        points_laser = self._scan_points(ranges)
        guess = _compose(self.state, self.base_T_laser)
        jacobian = self._laser_jacobian(self.state)
        result = self.registration.register(points_laser, guess, jacobian @ self.cov @ jacobian.T)
        if not result.success:
            self.skipped[re.sub(r"-?\d+(\.\d+)?", "N", result.reason.split(" (")[0])] += 1
            return False, result
        if self._sees_through_walls(ranges, result):
            self.skipped["beams through mapped walls"] += 1
            return False, result
        measured_map_T_base = _compose(result.map_T_laser, self._laser_T_base)
        if not self._fuse(measured_map_T_base, result, jacobian):
            if not self._reanchor(measured_map_T_base, result, jacobian):
                self.rejected += 1
                self._soft_update(measured_map_T_base, result, jacobian)
                return False, result
        self.applied += 1
        return True, result

    def _sees_through_walls(self, ranges, result) -> bool:
        """A registration that explains little of the scan (clutter, or a wrong pose) is kept only
        if few of its beams pass through mapped walls (LocalizerConfig.see_through_*)."""
        config = self.config
        if not self.checks_see_through or result.inlier_share >= config.see_through_check_below_share:
            return False
        through = beams_through_walls(self.grid, result.map_T_laser, ranges, self.angles, config.see_through_margin_m)
        return len(through) > 0 and float(np.mean(through)) > config.max_see_through_share

    checks_see_through = False

    def _soft_update(self, measured_map_T_base, result, jacobian) -> None:
        """What a gated-out registration may still do (nothing, unless a localizer says)."""

    def _reanchor(self, measured_map_T_base, result, jacobian) -> bool:
        """Fuse a gated-out registration anyway when the prediction is the one at fault (see
        LocalizerConfig.reanchor_*); True if it was fused."""
        return False

    def _no_knowledge(self) -> np.ndarray:
        """The covariance of a pose anywhere in the map, facing anywhere."""
        half_extent = self._extent[1]
        return np.diag([half_extent[0] ** 2, half_extent[1] ** 2, np.pi ** 2])


class OriginalEkfIcpLocalizer(_ScanToMapEkf):
    """``ekf-icp-original``: the original project's filter (see the module docstring)."""

    def __init__(self, context: LocalizerContext):
        config = context.settings.localization
        self.seed_motion = ekf.SeedMotion(config.original_process_variance, 1.0)
        super().__init__(context)

    def _initial_covariance(self) -> np.ndarray:
        return self.seed_motion.prior_covariance()

    def _predict(self, measurement: Measurement, dt: float) -> np.ndarray:
        motion = self._odometry_motion(measurement.odom_T_base)
        v, w = measurement.cmd_vel
        self.state, self.cov = self.seed_motion.predict(self.state, self.cov, v, w, dt)
        self._last_odom = np.asarray(measurement.odom_T_base, dtype=float)
        return motion

    def _fuse(self, measured_map_T_base, result, jacobian) -> bool:
        fitness = result.rms_residual_m ** 2
        R = self.config.icp_score_scale * max(fitness, 1e-12) * np.eye(3)
        update = ekf.update_pose(self.state, self.cov, measured_map_T_base, R, gate_probability=None)
        if update.accepted:
            self.state, self.cov = update.state, update.cov
        return update.accepted


class EkfIcpLocalizer(_ScanToMapEkf):
    """``ekf-icp``: duckiesim's filter (see the module docstring)."""

    checks_see_through = True

    def __init__(self, context: LocalizerContext):
        self._relocalizer = None
        self._since_search = np.inf
        self._reanchor_streak = None
        self.reanchors = 0
        self.soft_updates = 0
        self.ambiguous_relocalizations = 0
        self.relocalizations = 0
        self._relocalized = False
        self._symmetric = 0  # candidates now, when the map is symmetric about the robot
        self.symmetric_max = 0
        self.symmetric_poses: list[np.ndarray] = []
        super().__init__(context)
        probability = self.config.gate_probability  # the gate for 0-3 measured degrees of freedom
        self._gate_thresholds = np.array([math.inf if probability is None else ekf._chi2_bound(probability, dof)
                                          for dof in range(4)])
        ekf_kernel.warm_up()

    @property
    def supports_unknown_start(self) -> bool:
        return self.config.recovery.enabled

    @property
    def _recovering(self) -> bool:
        return self.config.recovery.enabled

    def reset(self, initial_map_T_base: np.ndarray | None) -> None:
        super().reset(initial_map_T_base)
        self._relocalized = False
        self._symmetric = 0
        if self._relocalizer is not None:
            self._relocalizer.reset()

    def _initial_covariance(self) -> np.ndarray:
        return self._no_knowledge() if self.lost else np.diag(np.square(self.config.initial_stddev))

    def _predict(self, measurement: Measurement, dt: float) -> np.ndarray:
        motion = self._odometry_motion(measurement.odom_T_base)
        self.state, self.cov = ekf.predict_from_odometry(self.state, self.cov, self._last_odom,
                                                         measurement.odom_T_base, self.config.motion_noise, dt=dt)
        self._last_odom = np.asarray(measurement.odom_T_base, dtype=float)
        self._since_search += dt
        return motion

    def _fuse(self, measured_map_T_base, result, jacobian) -> bool:
        if USE_KERNEL:  # every direction measured: one compiled call (else 0, and the general path)
            state, cov = np.empty(3), np.empty((3, 3))
            outcome = ekf_kernel.fuse_fully_measured(self.state, self.cov, measured_map_T_base, jacobian,
                                                     result.information, self._gate_thresholds, state, cov)
            if outcome:
                if outcome == 1:
                    self.state, self.cov = state, cov
                return outcome == 1
        # the laser pose is a function of the base pose: information maps as J^T I J
        information = jacobian.T @ result.information @ jacobian
        directions = _directions(information)
        values, vectors, measured = directions
        rank = ekf.rank_of_eigenvalues(values)
        if np.count_nonzero(measured) == 3:
            # Every direction measured: the posterior (P^-1 + L)^-1 is below one scan's covariance
            # L^-1 in every direction, so _floor_covariance lifts it to exactly L^-1 (to rounding);
            # only the gate and the mean are needed
            update = ekf.gated_mean_update(self.state, self.cov, measured_map_T_base, information,
                                           gate_probability=self.config.gate_probability, information_rank=rank)
            if not update.accepted:
                return False
            floor = (vectors / values) @ vectors.T
            self.state, self.cov = update.state, 0.5 * (floor + floor.T)
            return True
        update = ekf.update_pose(self.state, self.cov, measured_map_T_base, information=information,
                                 gate_probability=self.config.gate_probability, information_rank=rank)
        if not update.accepted:
            return False
        self.state, self.cov = _no_news_where_unmeasured(self.state, self.cov, update.state,
                                                         _floor_covariance(update.cov, directions), directions)
        return True

    def _correct_or_relocalize(self, ranges, motion):
        if not self.lost:
            accepted, result = self.correct(ranges)
            if accepted:
                self._relocalized = False  # confirmed by a regular correction
            return accepted, result
        accepted = self._relocalize(ranges, motion)
        candidates = self._relocalizer.candidates if self._relocalizer is not None and not accepted else []
        self._symmetric = len(candidates) if len(candidates) >= 2 else 0
        if self._symmetric:
            self._show_symmetric(candidates)
        elif not accepted:
            # keep dead-reckoning from the last pose (the prediction moved it) rather than show an
            # unconfirmed hypothesis: a "lost" estimate that jumps to another room misleads
            # whoever reads it, one that drifts with the odometry does not
            self.cov = self._no_knowledge()
        return accepted, None

    def _show_symmetric(self, candidates) -> None:
        """Several poses explain every scan equally well (a symmetric room): show the best, with a
        covariance spanning them all (their spread about it, plus its own), and say "uncertain"."""
        best = candidates[0].map_T_base
        offsets = np.array([se2.between(best, c.map_T_base) for c in candidates])
        spread = offsets.T @ offsets / len(candidates)
        spread += np.diag(np.diag(spread))  # a half turn is +pi or -pi: no single direction holds it
        jacobian_inverse = np.linalg.inv(self._laser_jacobian(best))
        own = jacobian_inverse @ candidates[0].covariance_laser @ jacobian_inverse.T
        self.state, self.cov = best.copy(), 0.5 * (spread + spread.T + own + own.T)
        self.symmetric_max = max(self.symmetric_max, len(candidates))
        self.symmetric_poses = [c.map_T_base.copy() for c in candidates]

    def _after_step(self, ranges, motion) -> None:
        if self._consecutive_failures == 0:
            self._reanchor_streak = None
            if self._relocalizer is not None and self._relocalizer.hypotheses:
                self._relocalizer.reset()  # tracking again: hypotheses from the failures are stale
        if not self._recovering or self.lost:
            return
        config = self.config
        if self._failing_long():
            # Sustained failures: look for the robot elsewhere (it may have been moved).
            if self._relocalize(ranges, motion, only_if_elsewhere=True):
                self._since_accepted, self._consecutive_failures = 0.0, 0
                self._failing_s = self._rejecting_s = 0.0
        long = self._since_accepted >= config.lost_after_s or self._rejecting_s >= config.lost_after_rejections_s
        if long and self._consecutive_failures >= config.lost_min_failed_scans:
            self.lost = True  # say so, and stop claiming a pose the scans no longer support
            self.cov = self._no_knowledge()
            # the dead-reckoned pose is the first hypothesis, with a head start over the map's
            self._recovery().seed(self.state, config.recovery.evidence_margin)

    def _soft_update(self, measured_map_T_base, result, jacobian) -> None:
        """A gated-out registration still pulls, as a measurement whose information is scaled down
        until it sits on the gate (a robust, Huber-like update): one wild registration moves the
        estimate by at most a gate's width of its own uncertainty, a run of consistent ones walks
        it over (the scan is right and the prediction drifted); the step still counts as rejected."""
        if not self.config.soft_gate:
            return
        information = jacobian.T @ result.information @ jacobian
        probe = ekf.update_pose(self.state, self.cov, measured_map_T_base, information=information,
                                gate_probability=self.config.gate_probability)
        if not np.isfinite(probe.mahalanobis_sq) or probe.mahalanobis_sq <= 0:
            return
        scale = float(probe.gate_threshold) / float(probe.mahalanobis_sq)
        update = ekf.update_pose(self.state, self.cov, measured_map_T_base, information=scale * information,
                                 gate_probability=None)
        directions = _directions(information)
        self.state, self.cov = _no_news_where_unmeasured(self.state, self.cov, update.state, update.cov, directions)
        self.soft_updates += 1

    def _reanchor(self, measured_map_T_base, result, jacobian) -> bool:
        config = self.config
        if result.inlier_share < config.reanchor_min_inlier_share or result.num_unconstrained:
            if self._reanchor_streak is not None:  # a scan the map explains poorly gives no verdict: the
                self._reanchor_streak[2] += self._step_dt  # streak goes on, its time with it
            return False
        odom = self._last_odom.copy()  # the odometry at this scan (the prediction just read it)
        streak = self._reanchor_streak
        if streak is not None:
            expected = se2.compose(streak[0], se2.between(streak[1], odom))
            gap = se2.between(expected, measured_map_T_base)
            if np.hypot(gap[0], gap[1]) > config.reanchor_max_disagreement_m \
                    or abs(gap[2]) > np.radians(config.reanchor_max_disagreement_deg):
                streak = None  # the registrations disagree with each other: no verdict yet
        if streak is None:
            self._reanchor_streak = [measured_map_T_base, odom, 0.0]
            return False
        self._reanchor_streak = streak = [measured_map_T_base, odom, streak[2] + self._step_dt]
        if streak[2] < config.reanchor_after_s:
            return False
        innovation = measured_map_T_base - self.state
        innovation[2] = se2.wrap_angle(innovation[2])
        # only an error the odometry could have made since the last correction: a corridor's repeated
        # door frames register consistently a metre off, which no straight drive of a metre explains
        allowed_m = config.reanchor_max_error_m + config.reanchor_error_per_m * self._travel_m \
            + config.reanchor_error_m_per_rad * self._turn_rad
        allowed_rad = np.radians(config.reanchor_max_error_deg) + config.reanchor_error_rad_per_m * self._travel_m \
            + config.reanchor_error_rad_per_rad * self._turn_rad
        distance, turn = float(np.hypot(innovation[0], innovation[1])), abs(float(innovation[2]))
        odometry_explains = distance <= allowed_m and turn <= allowed_rad
        # ... or the estimate, not the odometry, went astray: registrations that explain the scan
        # clearly better than the corrections it accepted lately (a stretch of poorly mapped scans
        # walked it onto a wrong minimum, which the better-fitting ones now disagree with)
        explains_better = (self._accepted_share is not None
                           and result.inlier_share >= self._accepted_share + config.reanchor_min_share_gain
                           and distance <= config.reanchor_better_max_error_m
                           and turn <= np.radians(config.reanchor_better_max_error_deg))
        if not (odometry_explains or explains_better):
            return False
        prior_cov = self.cov
        self.cov = self.cov + np.diag(np.square(innovation))  # the error the prediction has shown
        if not self._fuse(measured_map_T_base, result, jacobian):
            self.cov = prior_cov
            return False
        self.reanchors += 1
        self._reanchor_streak = None
        return True

    def health(self) -> str:
        if self.lost and self._symmetric:
            return "uncertain"  # several poses fit, equally: not lost, and not one pose either
        health = super().health()
        return "uncertain" if health == "tracking" and self._relocalized else health

    def counters(self) -> dict:
        return {**super().counters(), "relocalizations": self.relocalizations, "reanchors": self.reanchors,
                "soft_updates": self.soft_updates,
                "relocalizations_declined_as_ambiguous": self.ambiguous_relocalizations,
                "symmetric_candidates_max": self.symmetric_max,
                "symmetric_candidates_last": [[round(float(v), 3) for v in pose] for pose in self.symmetric_poses],
                "global_searches": 0 if self._relocalizer is None else self._relocalizer.searches}

    def _recovery(self):
        if self._relocalizer is None:
            from duckiesim.localization.global_search import GlobalSearch
            from duckiesim.localization.recovery import Relocalizer

            self._relocalizer = Relocalizer(GlobalSearch(self.grid, self.config.global_search), self.registration,
                                            self.base_T_laser, self.config.recovery)
        return self._relocalizer

    def _relocalize(self, ranges: np.ndarray, motion: np.ndarray, only_if_elsewhere: bool = False) -> bool:
        """One relocalization step; True if the filter was restarted from a found pose."""
        recovery = self.config.recovery
        search_allowed = self._since_search >= recovery.search_interval_s
        relocalizer = self._recovery()
        searches = relocalizer.searches
        min_checks = 1
        if only_if_elsewhere:  # replacing a tracked pose takes time and repeated evidence
            min_checks = recovery.elsewhere_min_checks if self._failing_s >= recovery.elsewhere_after_s else 10**9
        found = relocalizer.step(self._scan_points(ranges), motion, search_allowed, min_checks)
        if relocalizer.searches != searches:
            self._since_search = 0.0
        if found is None:
            return False
        jump = se2.between(self.state, found.map_T_base)
        if only_if_elsewhere and np.hypot(jump[0], jump[1]) < recovery.min_jump_m \
                and abs(jump[2]) < np.radians(recovery.min_jump_deg):
            return False  # the search agrees with the filter: the failures were something else
        if only_if_elsewhere and found.inlier_share < self._last_inlier_share + recovery.elsewhere_min_share_gain:
            self.ambiguous_relocalizations += 1
            return False  # elsewhere fits no better than here: ambiguous, stay ("uncertain")
        # Restart the filter at the found pose with the registration's own covariance.
        jacobian_inverse = np.linalg.inv(self._laser_jacobian(found.map_T_base))
        self.state = found.map_T_base.copy()
        self.cov = jacobian_inverse @ found.covariance_laser @ jacobian_inverse.T
        self.cov = 0.5 * (self.cov + self.cov.T)
        self.lost = False
        self._relocalized = True  # "uncertain" until a regular correction confirms it
        self.relocalizations += 1
        return True


ACCEPTED_SHARE_WEIGHT = 0.2  # a new accepted correction's weight in the moving mean of their inlier shares


def _compose(a_T_b, b_T_c) -> np.ndarray:
    """se2.compose in floats (twice a scan)."""
    ax, ay, ayaw = _floats(a_T_b)
    bx, by, byaw = _floats(b_T_c)
    c, s = math.cos(ayaw), math.sin(ayaw)
    return np.array([ax + c * bx - s * by, ay + s * bx + c * by, (ayaw + byaw + math.pi) % (2.0 * math.pi) - math.pi])


def _map_extent(map_points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centre pose, half extents) of the map's points."""
    low, high = map_points.min(axis=0), map_points.max(axis=0)
    return np.array([*(0.5 * (low + high)), 0.0]), 0.5 * (high - low)


def _eigh(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """np.linalg.eigh of a symmetric 3x3 (the same LAPACK routine, without numpy's per-call checks)."""
    values, vectors, status = _dsyevd(matrix, compute_v=1, lower=1)
    return (values, vectors) if status == 0 else np.linalg.eigh(matrix)


def _directions(information: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eigen-decomposition of a measurement's information and which directions it measures."""
    values, vectors = _eigh(information)
    return values, vectors, values > 1e-9 * max(values[-1], 1e-300)


def _no_news_where_unmeasured(prior_state, prior_cov, state, cov, directions):
    """No update may move the estimate or shrink its variance along a direction the scan does
    not measure.

    The information is exactly zero along each scan's unmeasured direction (a corridor's axis),
    but on a real grid that direction tilts a little from scan to scan with the map's noise, and
    40 updates a second would add those slivers up into a confident, wrong position along the axis.
    """
    _, vectors, measured = directions
    if np.count_nonzero(measured) == 3:
        return state, cov
    unmeasured = vectors[:, ~measured]
    change = state - prior_state
    change[2] = se2.wrap_angle(change[2])
    change = change - unmeasured @ (unmeasured.T @ change)
    state = prior_state + change
    state[2] = se2.wrap_angle(state[2])
    for direction in unmeasured.T:
        lost = direction @ prior_cov @ direction - direction @ cov @ direction
        if lost > 0:
            cov = cov + lost * np.outer(direction, direction)
    return state, cov


def _floor_covariance(cov: np.ndarray, directions) -> np.ndarray:
    """Keep the posterior no more certain than one scan's registration, in the directions it measures.

    Most of a registration's error comes from the map (a wall's sub-cell offset), and that error is
    the same for every scan that sees the same walls: fusing 40 scans a second as if independent
    would shrink the covariance far below the true error (a NEES in the hundreds here). Perfectly
    correlated measurements add no knowledge, so one scan's covariance is the floor.
    """
    values, vectors, measured = directions
    if not measured.any():
        return cov
    basis = vectors[:, measured]
    measurement_cov = np.diag(1.0 / values[measured])  # in the measured basis
    deficit = measurement_cov - basis.T @ cov @ basis
    deficit_values, deficit_vectors = _eigh(0.5 * (deficit + deficit.T))
    positive = np.clip(deficit_values, 0.0, None)
    raised = basis @ (deficit_vectors * positive) @ deficit_vectors.T @ basis.T
    result = cov + raised
    return 0.5 * (result + result.T)
