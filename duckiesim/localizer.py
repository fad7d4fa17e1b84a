"""The localizer: an EKF on [x, y, yaw] predicted from motion and corrected by registering each
scan against the map (``ekf-icp``), or the original system's method for comparison
(``ekf-icp-seed``).

Per scan: predict, put the scan in the map frame through the predicted pose and the laser's
extrinsic, register it, turn the registered laser pose into a base pose measurement with the
registration's information matrix (zero along directions the scan does not constrain), update with
a chi-square gate. Faults (no valid beam, too few correspondences, a rejected innovation) skip the
correction and are counted by reason; the filter keeps predicting.

Health (tracking / uncertain / lost) comes from sustained evidence: how long since the last
accepted correction, and how many consecutive scans failed or were gated out. With ``ekf-icp``,
sustained failures start a global search (duckiesim/recovery.py); a pose found elsewhere restarts
the filter with the registration's covariance. Once lost (or with ``--initial-pose unknown``), the
reported covariance spans the whole map until a relocalization succeeds.
"""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass

import numpy as np

from duckiesim import ekf, se2
from duckiesim.errors import ConfigError
from duckiesim.localizer_config import LocalizerConfig
from duckiesim.registration import RegistrationConfig, get_registration
from duckiesim.scan import scan_to_points


@dataclass(frozen=True)
class Estimate:
    map_T_base: np.ndarray
    covariance: np.ndarray
    corrected: bool
    health: str
    inlier_share: float | None = None
    inliers: np.ndarray | None = None  # per valid beam, for drawing


class EkfIcpLocalizer:
    def __init__(self, method: str, config: LocalizerConfig, robot, map_points: np.ndarray,
                 registration_config: RegistrationConfig, initial_map_T_base: np.ndarray | None,
                 initial_odom_T_base: np.ndarray | None = None, grid=None):
        if method not in ("ekf-icp", "ekf-icp-seed"):
            raise ConfigError(f"unknown localizer method {method!r}")
        self.method = method
        self.config = config
        self.map_points = np.asarray(map_points, dtype=float)
        self.registration = get_registration(registration_config, self.map_points)
        self.base_T_laser = robot.base_T_laser
        self.angles = robot.laser.angles
        self.grid = grid
        self._extent = _map_extent(self.map_points)
        self.lost = initial_map_T_base is None  # --initial-pose unknown: no prior at all
        if self.lost and (method != "ekf-icp" or grid is None or not config.recovery.enabled):
            raise ConfigError("an unknown initial pose needs the ekf-icp localizer with recovery enabled")
        self.state = self._extent[0].copy() if self.lost else np.asarray(initial_map_T_base, dtype=float).copy()
        if method == "ekf-icp-seed":
            self.seed_motion = ekf.SeedMotion(config.seed_process_variance, 1.0)
            self.cov = self.seed_motion.prior_covariance()
        else:
            self.cov = self._no_knowledge() if self.lost else np.diag(np.square(config.initial_stddev))
        self._relocalizer = None
        self._since_search = np.inf
        self.relocalizations = 0
        self._relocalized = False
        noise = config.motion_noise
        self.motion_noise = ekf.MotionNoise(noise.alpha1, noise.alpha2, noise.alpha3, noise.alpha4,
                                            noise.floor_position_var_per_s, noise.floor_yaw_var_per_s)
        self._last_odom = None if initial_odom_T_base is None else np.asarray(initial_odom_T_base, dtype=float)
        self._since_accepted = 0.0
        self._consecutive_failures = 0
        self.applied = 0
        self.rejected = 0
        self.skipped = Counter()

    def _laser_jacobian(self, map_T_base: np.ndarray) -> np.ndarray:
        """d(map_T_laser) / d(map_T_base) for a fixed extrinsic."""
        lx, ly, _ = self.base_T_laser
        c, s = np.cos(map_T_base[2]), np.sin(map_T_base[2])
        return np.array([[1.0, 0.0, -s * lx - c * ly], [0.0, 1.0, c * lx - s * ly], [0.0, 0.0, 1.0]])

    def predict(self, odom_T_base: np.ndarray, cmd_vel: tuple[float, float], dt: float) -> np.ndarray:
        """Predict; returns the base motion the odometry reports since the last step."""
        motion = np.zeros(3) if self._last_odom is None else se2.between(self._last_odom, odom_T_base)
        if self.method == "ekf-icp-seed":
            self.state, self.cov = self.seed_motion.predict(self.state, self.cov, cmd_vel[0], cmd_vel[1], dt)
        elif self._last_odom is not None:
            self.state, self.cov = ekf.predict_from_odometry(self.state, self.cov, self._last_odom, odom_T_base,
                                                             self.motion_noise, dt=dt)
        self._last_odom = np.asarray(odom_T_base, dtype=float)
        return motion

    def correct(self, ranges: np.ndarray):
        """Register the scan and update; returns (accepted, registration result or None)."""
        points_laser = scan_to_points(ranges, self.angles)
        guess = se2.compose(self.state, self.base_T_laser)
        jacobian = self._laser_jacobian(self.state)
        result = self.registration.register(points_laser, guess, jacobian @ self.cov @ jacobian.T)
        if not result.success:
            self.skipped[re.sub(r"-?\d+(\.\d+)?", "N", result.reason.split(" (")[0])] += 1
            return False, result
        measured_map_T_base = se2.compose(result.map_T_laser, se2.inverse(self.base_T_laser))
        if self.method == "ekf-icp-seed":
            fitness = result.rms_residual_m ** 2
            R = self.config.icp_score_scale * max(fitness, 1e-12) * np.eye(3)
            update = ekf.update_pose(self.state, self.cov, measured_map_T_base, R, gate_probability=None)
        else:
            # the laser pose is a function of the base pose: information maps as J^T I J
            information = jacobian.T @ result.information @ jacobian
            update = ekf.update_pose(self.state, self.cov, measured_map_T_base, information=information,
                                     gate_probability=self.config.gate_probability)
        if not update.accepted:
            self.rejected += 1
            return False, result
        if self.method == "ekf-icp":
            directions = _directions(information)
            state, cov = _no_news_where_unmeasured(self.state, self.cov, update.state,
                                                   _floor_covariance(update.cov, directions), directions)
        else:
            state, cov = update.state, update.cov
        self.state, self.cov = state, cov
        self.applied += 1
        return True, result

    def step(self, frame, cmd_vel: tuple[float, float], dt: float) -> Estimate:
        motion = self.predict(frame.odom_T_base, cmd_vel, dt)
        self._since_search += dt
        recovery = self.config.recovery
        recovering = self.method == "ekf-icp" and recovery.enabled and self.grid is not None
        if self.lost:
            accepted, result = self._relocalize(frame.ranges, motion), None
            if not accepted:
                best = self._recovery().best_pose
                self.state = best if best is not None else self.state
                self.cov = self._no_knowledge()
        else:
            accepted, result = self.correct(frame.ranges)
            if accepted:
                self._relocalized = False  # confirmed by a regular correction
        if accepted:
            self._since_accepted, self._consecutive_failures = 0.0, 0
        else:
            self._since_accepted += dt
            self._consecutive_failures += 1
        if recovering and not self.lost and self._consecutive_failures >= recovery.uncertain_after_failures:
            # Sustained failures: look for the robot elsewhere (it may have been moved).
            if self._relocalize(frame.ranges, motion, only_if_elsewhere=True):
                self._since_accepted, self._consecutive_failures = 0.0, 0
        if recovering and not self.lost and (self._since_accepted >= self.config.lost_after_s
                                             or self._consecutive_failures >= self.config.lost_after_rejections):
            self.lost = True  # say so, and stop claiming a pose the scans no longer support
            self.cov = self._no_knowledge()
        return Estimate(self.state.copy(), self.cov.copy(), accepted, self.health(),
                        None if result is None else float(result.inlier_share),
                        None if result is None else result.inlier_mask)

    def _recovery(self):
        if self._relocalizer is None:
            from duckiesim.global_search import GlobalSearch
            from duckiesim.recovery import Relocalizer

            self._relocalizer = Relocalizer(GlobalSearch(self.grid), self.registration, self.base_T_laser,
                                            self.config.recovery)
        return self._relocalizer

    def _relocalize(self, ranges: np.ndarray, motion: np.ndarray, only_if_elsewhere: bool = False) -> bool:
        """One relocalization step; True if the filter was restarted from a found pose."""
        recovery = self.config.recovery
        search_allowed = self._since_search >= recovery.search_interval_s
        relocalizer = self._recovery()
        searches = relocalizer.searches
        found = relocalizer.step(scan_to_points(ranges, self.angles), motion, search_allowed)
        if relocalizer.searches != searches:
            self._since_search = 0.0
        if found is None:
            return False
        jump = se2.between(self.state, found.map_T_base)
        if only_if_elsewhere and np.hypot(jump[0], jump[1]) < recovery.min_jump_m \
                and abs(jump[2]) < np.radians(recovery.min_jump_deg):
            return False  # the search agrees with the filter: the failures were something else
        # Restart the filter at the found pose with the registration's own covariance.
        jacobian_inverse = np.linalg.inv(self._laser_jacobian(found.map_T_base))
        self.state = found.map_T_base.copy()
        self.cov = jacobian_inverse @ found.covariance_laser @ jacobian_inverse.T
        self.cov = 0.5 * (self.cov + self.cov.T)
        self.lost = False
        self._relocalized = True  # "uncertain" until a regular correction confirms it
        self.relocalizations += 1
        return True

    def _no_knowledge(self) -> np.ndarray:
        """The covariance of a pose anywhere in the map, facing anywhere."""
        half_extent = self._extent[1]
        return np.diag([half_extent[0] ** 2, half_extent[1] ** 2, np.pi ** 2])

    def health(self) -> str:
        config = self.config
        if self.lost:
            return "lost"
        if (self._relocalized or self._since_accepted >= config.uncertain_after_s
                or self._consecutive_failures >= config.recovery.uncertain_after_failures):
            return "uncertain"
        return "tracking"

    def counters(self) -> dict:
        return {"corrections_applied": self.applied, "corrections_rejected": self.rejected,
                "relocalizations": self.relocalizations,
                "global_searches": 0 if self._relocalizer is None else self._relocalizer.searches,
                "corrections_skipped": int(sum(self.skipped.values())),
                "corrections_skipped_by_reason": dict(sorted(self.skipped.items()))}


def _map_extent(map_points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centre pose, half extents) of the map's points."""
    low, high = map_points.min(axis=0), map_points.max(axis=0)
    return np.array([*(0.5 * (low + high)), 0.0]), 0.5 * (high - low)


def _directions(information: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eigen-decomposition of a measurement's information and which directions it measures."""
    values, vectors = np.linalg.eigh(information)
    return values, vectors, values > 1e-9 * max(values[-1], 1e-300)


def _no_news_where_unmeasured(prior_state, prior_cov, state, cov, directions):
    """No update may move the estimate or shrink its variance along a direction the scan does
    not measure.

    The information is exactly zero along each scan's unmeasured direction (a corridor's axis),
    but on a real grid that direction tilts a little from scan to scan with the map's noise, and
    40 updates a second would add those slivers up into a confident, wrong position along the axis.
    """
    _, vectors, measured = directions
    unmeasured = vectors[:, ~measured]
    if unmeasured.shape[1] == 0:
        return state, cov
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
    deficit_values, deficit_vectors = np.linalg.eigh(0.5 * (deficit + deficit.T))
    positive = np.clip(deficit_values, 0.0, None)
    raised = basis @ (deficit_vectors * positive) @ deficit_vectors.T @ basis.T
    result = cov + raised
    return 0.5 * (result + result.T)


def load_localization_map(map_path: str | None, world):
    """The map the localizer matches against: ``--map``, else the world's shipped map, else (for a
    world without one) a grid rasterized from the world's true geometry. Returns (grid, label)."""
    from pathlib import Path

    from duckiesim import resources
    from duckiesim.maps import load_map
    from duckiesim.world import reference_grid

    if map_path is not None:
        return load_map(map_path, require_occupied=True), str(map_path)
    if Path(world.source).suffix in (".yaml", ".yml"):  # a world made from a map: that map
        return load_map(world.source, require_occupied=True), world.source
    shipped = resources.maps_dir() / f"{world.name}.yaml"
    if Path(world.source).resolve().parent == resources.worlds_dir().resolve() and shipped.is_file():
        return load_map(shipped, require_occupied=True), str(shipped)
    return reference_grid(world), REFERENCE_LABEL


REFERENCE_LABEL = "rasterized from the world's geometry"


def _map_surface_stddev(config, label: str, rasterized: bool) -> float | None:
    """The map's surface error: as configured; else as ``duckiesim map`` measured it against the
    world's true geometry (PREFIX.json beside the map); else resolution / sqrt(12)."""
    if config.localization.map_surface_stddev_m is not None or rasterized:
        return config.localization.map_surface_stddev_m
    return _map_figure(label, "surface_points_stddev_m", None)


def _map_figure(map_yaml: str, key: str, default):
    """A figure ``duckiesim map`` wrote beside a map (PREFIX.json), if there is one."""
    import json
    from pathlib import Path

    figures = Path(map_yaml).with_suffix(".json")
    try:
        value = json.loads(figures.read_text()).get(key) if figures.is_file() else None
    except (OSError, ValueError, AttributeError):
        value = None
    return float(value) if isinstance(value, (int, float)) and value >= 0 else default


def make_localizer(config, robot, world) -> EkfIcpLocalizer:
    from duckiesim.maps import grid_to_points

    grid, label = load_localization_map(config.map, world)
    rasterized = label == REFERENCE_LABEL
    # a grid built from laser scans has its surfaces about one range stddev (of the laser that
    # built it) toward free space
    offset = 0.0 if rasterized else _map_figure(label, "laser_noise_stddev_m", robot.laser.noise_stddev)
    registration = RegistrationConfig(range_noise_stddev_m=max(robot.laser.noise_stddev, 1e-4),
                                      map_resolution_m=grid.resolution,
                                      min_relative_information=config.localization.min_relative_information,
                                      map_error_correlation_m=config.localization.map_error_correlation_m,
                                      map_surface_stddev_m=_map_surface_stddev(config, label, rasterized))
    if config.initial_pose == "unknown":
        initial = None
    else:
        initial = world.spawn_map_T_base if config.initial_pose is None else np.array(config.initial_pose, dtype=float)
    return EkfIcpLocalizer(config.localizer, config.localization, robot,
                           grid_to_points(grid, surface_offset_m=offset), registration,
                           initial, initial_odom_T_base=np.zeros(3), grid=grid)
