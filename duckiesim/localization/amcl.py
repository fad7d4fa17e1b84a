"""``amcl``: Monte Carlo localization in the manner of nav2_amcl, written in numpy.

The pieces, and where each follows amcl (nav2_amcl, itself the Player/ROS 1 amcl code) or departs:

- Motion: Probabilistic Robotics' ``sample_motion_model_odometry`` as nav2's
  DifferentialMotionModel (rot1, trans, rot2 from the odometry; rot1 = 0 below 1 cm of travel;
  backward motion as noisy as forward; alpha1..alpha4). amcl applies the model once per filter
  update, to all the odometry since the last one, and publishes map->odom between updates. Here
  the particles follow the odometry every step, without changing amcl's noise: each particle
  keeps its pose at the last update (its anchor) and one standard-normal triple, and every step
  its pose is the motion model applied to the anchor and the whole odometry since the update,
  with that triple. Sampling afresh every step would shrink the noise by the square root of the
  number of steps per update (the model's variances grow with the square of the motion).
- Update thresholds (update_min_d, update_min_a) on the odometry since the last update; the
  first scan and the first after a reset always update. amcl compares |dx| and |dy| in the odom
  frame each against update_min_d; here the Euclidean distance is compared.
- Laser: the likelihood field (nav2 LikelihoodFieldModel) on the Euclidean distance transform of
  the occupied cells, clipped at laser_likelihood_max_dist; points off the map get that maximum
  distance. Per beam pz = z_hit exp(-d^2 / 2 sigma_hit^2) + z_rand / range_max, and the beams
  combine as nav2 does, p = 1 + sum pz^3 (nav2's own comment: "an ad-hoc weighting scheme for
  combining beam probs", instead of the product of Probabilistic Robotics). Since pz^3 depends on
  the cell only, it is tabulated once per range_max, and a beam costs one table look-up. Beams
  are max_beams evenly spaced ones (nav2 steps by (count - 1) // (max_beams - 1), which can take
  up to twice max_beams); readings that are NaN, at or above range_max, or at or below range_min
  (nav2 maps those to range_max) are skipped.
- Resampling: systematic (low-variance) resampling every resample_interval updates, the count by
  KLD sampling (Fox 2003) as amcl's pf_resample_limit over histogram cells of 0.5 m x 0.5 m x
  10 deg (pf_kdtree): amcl draws one sample at a time until the count exceeds the limit for the
  cells filled so far; here a full candidate draw (max_particles, in random order) fixes that
  count at once, then a systematic draw of that many particles replaces it. As in amcl a set in
  one single cell keeps max_particles (the KLD bound is undefined for one cell).
- Recovery: Augmented MCL's w_slow / w_fast averages of the mean likelihood (alphas as
  settings), random particles uniform over the map's FREE cells (anywhere in the cell, any yaw)
  with probability max(0, 1 - w_fast / w_slow). The mean likelihood is taken over the particles
  that were not injected at the last resampling (amcl takes all and then resets both averages
  after an injection; see AmclConfig.recovery_reset_averages, which restores that).
- Global localization (no initial pose): max_particles uniform over the free cells, as amcl's
  global_localization service. Given a pose: max_particles from a Gaussian with initial_cov.
- Estimate: as amcl, the weighted mean of the heaviest cluster, clusters being the connected
  groups of occupied histogram cells (26-neighbourhood; unlike pf_kdtree, yaw cells wrap around
  at +-pi so that a cloud there is not cut in two). Yaw is the circular mean. The cluster is
  found at each update; between updates the pose is, as amcl's map->odom transform makes it,
  the last update's pose composed with the odometry since (the mean of the moving cloud would
  fall behind: particles spread in heading advance less, on average, than the robot). The
  covariance is the full 3 x 3 one of the cluster's particles as they are (amcl: the xy block
  and -2 log R for yaw, no cross terms), so it grows between updates, plus a small floor that
  keeps it positive definite.
- Health (duckiesim's, amcl has none): "lost" when the best cluster holds less than
  lost_max_cluster_weight of the weight, or spreads more than lost_min_position_stddev_m (major
  axis) or lost_min_yaw_stddev_rad, or more than lost_min_injection of the particles is being
  replaced by random ones; else "tracking" when the best cluster holds at least
  tracking_min_cluster_weight with position stddev under tracking_max_position_stddev_m and yaw
  stddev under tracking_max_yaw_stddev_rad; else "uncertain".

All randomness is drawn from the context's generator: one seed, one result.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from duckiesim import se2
from duckiesim.errors import ConfigError
from duckiesim.localization.base import (
    Drawables, Estimate, Localizer, LocalizerContext, Measurement)
from duckiesim.localization.settings import AmclConfig

_MIN_BEARING_TRANS = 0.01  # m: below this nav2 takes rot1 = 0 (no bearing between near poses)
_ABSURD_M = 1e6  # m: odometry jumping this far, or particles this far out, is garbage: skipped
# half of the 26 neighbours of a histogram cell (the graph is undirected: the other half is implied)
_OFFSETS = np.array([(dx, dy, da) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for da in (-1, 0, 1)
                     if (dx, dy, da) > (0, 0, 0)], dtype=np.int64)


def motion_parameters(odom_from, odom_to) -> tuple[float, float, float]:
    """(rot1, trans, rot2) of the odometry motion between two odom poses (PR table 5.6)."""
    dx, dy = odom_to[0] - odom_from[0], odom_to[1] - odom_from[1]
    trans = math.hypot(dx, dy)
    rot1 = 0.0 if trans < _MIN_BEARING_TRANS else se2.wrap_angle(math.atan2(dy, dx) - odom_from[2])
    rot2 = se2.wrap_angle(se2.wrap_angle(odom_to[2] - odom_from[2]) - rot1)
    return rot1, trans, rot2


def motion_stddevs(rot1, trans, rot2, config: AmclConfig) -> np.ndarray:
    """Standard deviations of (rot1, trans, rot2) as nav2's DifferentialMotionModel: a rotation
    counts by its distance from 0 or pi, whichever is nearer, so reversing is as noisy as
    driving forward."""
    rot1_n = min(abs(rot1), abs(se2.wrap_angle(rot1 - math.pi)))
    rot2_n = min(abs(rot2), abs(se2.wrap_angle(rot2 - math.pi)))
    a1, a2, a3, a4 = config.alpha1, config.alpha2, config.alpha3, config.alpha4
    return np.sqrt([a1 * rot1_n**2 + a2 * trans**2,
                    a3 * trans**2 + a4 * (rot1_n**2 + rot2_n**2),
                    a1 * rot2_n**2 + a2 * trans**2])


def sample_motion(anchors: np.ndarray, motion, stddevs, normals: np.ndarray) -> np.ndarray:
    """Particles (N, 3) after ``motion`` = (rot1, trans, rot2) from ``anchors``, with the noise
    ``normals`` (N, 3) standard-normal draws scaled by ``stddevs``."""
    rot1, trans, rot2 = motion
    rot1_hat = rot1 - normals[:, 0] * stddevs[0]
    trans_hat = trans - normals[:, 1] * stddevs[1]
    rot2_hat = rot2 - normals[:, 2] * stddevs[2]
    heading = anchors[:, 2] + rot1_hat
    out = np.empty_like(anchors)
    out[:, 0] = anchors[:, 0] + trans_hat * np.cos(heading)
    out[:, 1] = anchors[:, 1] + trans_hat * np.sin(heading)
    out[:, 2] = se2.wrap_angle(heading + rot2_hat)
    return out


def kld_limit(k: np.ndarray, config: AmclConfig) -> np.ndarray:
    """amcl's pf_resample_limit: samples needed with k occupied histogram cells (Fox 2003)."""
    k = np.asarray(k, dtype=float)
    km1 = np.maximum(k - 1.0, 1.0)
    b = 2.0 / (9.0 * km1)
    x = 1.0 - b + np.sqrt(b) * config.pf_z
    n = np.ceil(km1 / (2.0 * config.pf_err) * x**3)
    n = np.clip(n, config.min_particles, config.max_particles)
    return np.where(k <= 1, config.max_particles, n).astype(np.int64)


def systematic_indices(weights: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Low-variance resampling (PR table 4.4): ``count`` indices into ``weights``."""
    cumulative = np.cumsum(weights)
    cumulative /= cumulative[-1]
    positions = (rng.random() + np.arange(count)) / count
    return np.minimum(np.searchsorted(cumulative, positions, side="right"), len(weights) - 1)


class AmclLocalizer(Localizer):
    """Adaptive Monte Carlo localization (see the module docstring)."""

    supports_unknown_start = True

    def __init__(self, context: LocalizerContext):
        settings = context.settings
        config = getattr(settings, "amcl", None) if settings is not None else None
        self.config: AmclConfig = config if config is not None else AmclConfig()
        self.rng = context.rng
        self.sensor = context.sensor
        self.grid = context.map.grid
        self._build_map()
        self._tables: dict[float, np.ndarray] = {}
        self._beam_cache: dict[int, np.ndarray] = {}
        initial_odom = np.asarray(context.initial_odom_T_base, dtype=float)
        self._odom_last = initial_odom.copy() if np.all(np.isfinite(initial_odom)) else None
        # counters
        self.applied = 0
        self.skipped = 0
        self.resamples = 0
        self.injected = 0
        self.motion_skipped = 0
        self.non_positive_dt_steps = 0
        self.scans_without_beams = 0
        self._particle_count_sum = 0
        self._steps = 0
        self.reset(context.initial_map_T_base)

    # -- the map ---------------------------------------------------------------------------------

    def _build_map(self) -> None:
        grid = self.grid
        occupied = np.asarray(grid.occupied, dtype=bool)
        max_dist = self.config.laser_likelihood_max_dist
        if occupied.any():
            distance = ndimage.distance_transform_edt(~occupied) * grid.resolution
        else:
            distance = np.full(occupied.shape, max_dist)
        # One cell of border all round: points off the map look it up at the maximum distance.
        padded = np.full((grid.height + 2, grid.width + 2), max_dist, dtype=np.float32)
        padded[1:-1, 1:-1] = np.minimum(distance, max_dist)
        self._distance = padded
        self._grid_T_map = se2.inverse(np.asarray(grid.origin, dtype=float))
        rows, cols = np.nonzero(occupied)
        self.map_points = grid.cell_to_world(rows, cols) if rows.size else np.zeros((0, 2))
        free = np.asarray(grid.free, dtype=bool)
        if not free.any():  # nothing marked free: anywhere that is not a wall
            free = ~occupied if (~occupied).any() else np.ones_like(occupied)
        self._free_rows, self._free_cols = np.nonzero(free)

    def _table(self, range_max: float) -> np.ndarray:
        """Flat (H+2)(W+2) float32 table of pz^3 per cell for a sensor of this range_max."""
        table = self._tables.get(range_max)
        if table is None:
            c = self.config
            d = self._distance.astype(np.float64)
            pz = c.z_hit * np.exp(-d * d / (2.0 * c.sigma_hit**2)) + c.z_rand / range_max
            table = (pz**3).astype(np.float32).ravel()
            self._tables[range_max] = table
        return table

    def _beams(self, count: int) -> np.ndarray:
        beams = self._beam_cache.get(count)
        if beams is None:
            wanted = min(count, self.config.max_beams)
            beams = np.unique(np.round(np.linspace(0, count - 1, wanted)).astype(np.int64))
            self._beam_cache[count] = beams
        return beams

    def _random_poses(self, count: int) -> np.ndarray:
        """Poses uniform over the free cells (anywhere inside the cell) with uniform yaw."""
        pick = self.rng.integers(0, len(self._free_rows), size=count)
        jitter = self.rng.random((count, 2))
        grid_points = np.column_stack([self._free_cols[pick] + jitter[:, 0],
                                       self._free_rows[pick] + jitter[:, 1]]) * self.grid.resolution
        poses = np.empty((count, 3))
        poses[:, :2] = se2.transform_points(self.grid.origin, grid_points)
        poses[:, 2] = self.rng.uniform(-np.pi, np.pi, size=count)
        return poses

    # -- the interface ----------------------------------------------------------------------------

    def reset(self, initial_map_T_base: np.ndarray | None) -> None:
        c = self.config
        n = c.max_particles
        if initial_map_T_base is None:
            particles = self._random_poses(n)
        else:
            mean = np.asarray(initial_map_T_base, dtype=float)
            if mean.shape != (3,) or not np.all(np.isfinite(mean)):
                raise ConfigError(f"amcl: the initial pose must be three finite numbers, got {mean}")
            stddev = np.sqrt([c.initial_cov_xx, c.initial_cov_yy, c.initial_cov_aa])
            particles = mean + self.rng.standard_normal((n, 3)) * stddev
            particles[:, 2] = se2.wrap_angle(particles[:, 2])
        self.particles = particles
        self.weights = np.full(n, 1.0 / n)
        self._injected_mask = np.zeros(n, dtype=bool)
        self._w_slow = self._w_fast = 0.0
        self._w_diff = 0.0
        self._updates_since_resample = 0
        self._force_update = True
        self._corrected = False
        self._anchor(self._odom_last)
        self._cluster()

    def step(self, measurement: Measurement) -> Estimate:
        self._steps += 1
        dt = measurement.dt
        if not (dt is not None and np.isfinite(dt) and dt > 0.0):
            self.non_positive_dt_steps += 1  # the odometry model needs no dt: only counted
        odom = np.asarray(measurement.odom_T_base, dtype=float)
        moved = self._move(odom)
        corrected = False
        if moved and self._update_due(odom):
            corrected = self._sensor_update(measurement)
            if corrected:
                self._anchor(odom)
                self._cluster()
                self._force_update = False
        if corrected:
            self.applied += 1
        else:
            self.skipped += 1
        self._corrected = corrected
        self._particle_count_sum += len(self.particles)
        return self.estimate()

    def counters(self) -> dict:
        return {"corrections_applied": self.applied,
                "corrections_rejected": 0,  # a particle filter weighs every scan, rejects none
                "corrections_skipped": self.skipped,
                "resamples": self.resamples,
                "random_particles_injected": self.injected,
                "particles_mean": (self._particle_count_sum / self._steps if self._steps
                                   else float(len(self.particles))),
                "motion_skipped_non_finite": self.motion_skipped,
                "non_positive_dt_steps": self.non_positive_dt_steps,
                "scans_without_valid_beams": self.scans_without_beams}

    def drawables(self) -> Drawables:
        return Drawables(map_points=self.map_points, particles=self.particles.copy(),
                         particle_weights=self.weights.copy())

    # -- estimate ---------------------------------------------------------------------------------

    def estimate(self) -> Estimate:
        cluster_mean, cov, share = self._cluster_statistics()
        if self._reported is None or self._odom_anchor is None or self._odom_last is None:
            self._reported = cluster_mean  # at an update (or a reset): the cluster's mean
            mean = cluster_mean
        else:  # between updates, as amcl's map->odom: the last update's pose plus the odometry
            mean = se2.compose(self._reported, se2.between(self._odom_anchor, self._odom_last))
        neff = 1.0 / float(np.sum(self.weights**2))
        count = len(self.particles)
        ratio = self._w_fast / self._w_slow if self._w_slow > 0 else 1.0
        diagnostics = {"particles": float(count), "neff": neff / count,
                       "w_fast_over_slow": float(ratio), "cluster_weight": float(share)}
        return Estimate(mean, cov, self._corrected, self._health(cov, share), diagnostics)

    def _cluster_statistics(self) -> tuple[np.ndarray, np.ndarray, float]:
        members = self._members
        poses, w = self.particles[members], self.weights[members]
        total = float(w.sum())
        share = total / float(self.weights.sum())
        w = w / total
        yaw = math.atan2(float(w @ np.sin(poses[:, 2])), float(w @ np.cos(poses[:, 2])))
        mean = np.array([float(w @ poses[:, 0]), float(w @ poses[:, 1]), yaw])
        deviation = poses - mean
        deviation[:, 2] = se2.wrap_angle(deviation[:, 2])
        cov = (deviation * w[:, None]).T @ deviation
        cov = 0.5 * (cov + cov.T) + np.diag([self.config.covariance_floor_xy,
                                             self.config.covariance_floor_xy,
                                             self.config.covariance_floor_yaw])
        return mean, cov, share

    def _health(self, cov: np.ndarray, share: float) -> str:
        c = self.config
        position_stddev = math.sqrt(max(float(np.linalg.eigvalsh(cov[:2, :2])[-1]), 0.0))
        yaw_stddev = math.sqrt(float(cov[2, 2]))
        if (share < c.lost_max_cluster_weight or position_stddev > c.lost_min_position_stddev_m
                or yaw_stddev > c.lost_min_yaw_stddev_rad or self._w_diff > c.lost_min_injection):
            return "lost"
        if (share >= c.tracking_min_cluster_weight
                and position_stddev < c.tracking_max_position_stddev_m
                and yaw_stddev < c.tracking_max_yaw_stddev_rad):
            return "tracking"
        return "uncertain"

    # -- motion -----------------------------------------------------------------------------------

    def _anchor(self, odom) -> None:
        """Start a new update interval: the particles as they are, at this odometry reading."""
        self._reported = None
        self._anchors = self.particles.copy()
        self._normals = self.rng.standard_normal(self.particles.shape)
        self._odom_anchor = None if odom is None else np.array(odom, dtype=float)

    def _move(self, odom: np.ndarray) -> bool:
        """Move the particles by the odometry since the anchor; False if it is unusable."""
        if not np.all(np.isfinite(odom)):
            self.motion_skipped += 1
            return False
        if self._odom_anchor is None:  # no usable odometry yet: this reading is where we start
            self._odom_anchor = odom.copy()
        if np.abs(odom[:2] - self._odom_anchor[:2]).max() >= _ABSURD_M:
            self.motion_skipped += 1
            return False
        motion = motion_parameters(self._odom_anchor, odom)
        particles = sample_motion(self._anchors, motion,
                                  motion_stddevs(*motion, self.config), self._normals)
        if not np.all(np.isfinite(particles)) or np.abs(particles[:, :2]).max() >= _ABSURD_M:
            self.motion_skipped += 1
            return False
        self.particles = particles
        self._odom_last = odom.copy()
        return True

    def _update_due(self, odom: np.ndarray) -> bool:
        if self._force_update:
            return True
        trans = math.hypot(odom[0] - self._odom_anchor[0], odom[1] - self._odom_anchor[1])
        turn = abs(se2.wrap_angle(odom[2] - self._odom_anchor[2]))
        return trans > self.config.update_min_d or turn > self.config.update_min_a

    # -- sensor update and resampling ---------------------------------------------------------------

    def likelihoods(self, particles: np.ndarray, ranges: np.ndarray, sensor=None) -> np.ndarray | None:
        """nav2's likelihood-field p = 1 + sum pz^3 per particle (N,), None if no beam is usable."""
        sensor = self.sensor if sensor is None else sensor
        c = self.config
        range_max = min(sensor.range_max, c.laser_max_range) if c.laser_max_range > 0 \
            else sensor.range_max
        range_min = max(sensor.range_min, c.laser_min_range) if c.laser_min_range > 0 \
            else sensor.range_min
        ranges = np.asarray(ranges, dtype=float)
        beams = self._beams(len(ranges))
        r = ranges[beams]
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(r) & (r > range_min) & (r < range_max)
        if not valid.any():
            return None
        r, a = r[valid], np.asarray(sensor.angles, dtype=float)[beams][valid]
        resolution = self.grid.resolution
        px = (r * np.cos(a) / resolution).astype(np.float32)
        py = (r * np.sin(a) / resolution).astype(np.float32)
        # the lasers' poses in the grid frame, in cells (+1: the table's border)
        base_T_laser = np.asarray(sensor.base_T_laser, dtype=float)
        g = self._grid_T_map
        yaw = particles[:, 2] + g[2]
        cg, sg = math.cos(g[2]), math.sin(g[2])
        c_p, s_p = np.cos(particles[:, 2]), np.sin(particles[:, 2])
        lx = particles[:, 0] + c_p * base_T_laser[0] - s_p * base_T_laser[1]
        ly = particles[:, 1] + s_p * base_T_laser[0] + c_p * base_T_laser[1]
        gx = (g[0] + cg * lx - sg * ly) / resolution + 1.0
        gy = (g[1] + sg * lx + cg * ly) / resolution + 1.0
        yaw = yaw + base_T_laser[2]
        # Beam end points in cells, u = gx + cos(yaw) px - sin(yaw) py (v alike), as two small
        # float32 matrix products: (N, 3) x (3, B)
        poses_u = np.column_stack([gx, np.cos(yaw), np.sin(yaw)]).astype(np.float32)
        poses_v = poses_u[:, [0, 2, 1]]
        poses_v[:, 0] = gy
        ones = np.ones_like(px)
        u = poses_u @ np.vstack([ones, px, -py])
        v = poses_v @ np.vstack([ones, px, py])
        height, width = self._distance.shape
        # clip into the border cells, then truncate (== floor, the values being >= 0)
        np.clip(u, 0.0, width - 1, out=u)
        np.clip(v, 0.0, height - 1, out=v)
        index = v.astype(np.int64 if height * width >= 2**31 else np.int32)
        index *= width
        index += u.astype(index.dtype)
        table = self._table(float(range_max))
        return 1.0 + (np.take(table, index) @ ones).astype(np.float64)

    def _sensor_update(self, measurement: Measurement) -> bool:
        c = self.config
        p = self.likelihoods(self.particles, measurement.ranges, measurement.sensor)
        if p is None:
            self.scans_without_beams += 1
            return False
        prior = self.weights
        weights = prior * p
        total = float(weights.sum())
        if not (np.isfinite(total) and total > 0.0):
            return False
        survivors = ~self._injected_mask
        if not survivors.any():
            survivors = np.ones_like(survivors)
        # The mean likelihood (amcl: of all particles; here of those not just injected), and its
        # running averages (Probabilistic Robotics p. 258; zero means "not started", as amcl's)
        w_avg = float(np.sum(weights[survivors]) / np.sum(prior[survivors]))
        if self._w_slow == 0.0:
            self._w_slow = w_avg
        else:
            self._w_slow += c.recovery_alpha_slow * (w_avg - self._w_slow)
        if self._w_fast == 0.0:
            self._w_fast = w_avg
        else:
            self._w_fast += c.recovery_alpha_fast * (w_avg - self._w_fast)
        self.weights = weights / total
        self._updates_since_resample += 1
        if self._updates_since_resample >= c.resample_interval:
            self._resample()
            self._updates_since_resample = 0
        return True

    def _bin_keys(self, poses: np.ndarray) -> np.ndarray:
        c = self.config
        keys = np.empty((len(poses), 3), dtype=np.int64)
        keys[:, :2] = np.floor(poses[:, :2] / c.kld_bin_xy_m)
        keys[:, 2] = np.floor(poses[:, 2] / math.radians(c.kld_bin_yaw_deg))
        keys[:, 2] %= self._yaw_bins
        return keys

    @property
    def _yaw_bins(self) -> int:
        return max(1, int(math.ceil(360.0 / self.config.kld_bin_yaw_deg - 1e-9)))

    def _codes(self, keys: np.ndarray, low: np.ndarray, span: np.ndarray) -> np.ndarray:
        shifted = keys[:, :2] - low + 1
        return (shifted[:, 0] * (span[1] + 3) + shifted[:, 1]) * self._yaw_bins + keys[:, 2]

    def _resample(self) -> None:
        c = self.config
        w_diff = max(0.0, 1.0 - self._w_fast / self._w_slow) if self._w_slow > 0 else 0.0
        self._w_diff = w_diff
        m = c.max_particles
        # The candidate draw that fixes the count: what amcl's sampling loop would produce.
        random_slot = self.rng.random(m) < w_diff
        n_random = int(random_slot.sum())
        drawn = self.rng.permutation(systematic_indices(self.weights, m, self.rng))[:m - n_random]
        candidates = np.empty((m, 3))
        candidates[~random_slot] = self.particles[drawn]
        if n_random:
            candidates[random_slot] = self._random_poses(n_random)
        keys = self._bin_keys(candidates)
        low = keys[:, :2].min(axis=0)
        span = keys[:, :2].max(axis=0) - low
        _, first = np.unique(self._codes(keys, low, span), return_index=True)
        new_cell = np.zeros(m, dtype=bool)
        new_cell[first] = True
        limits = kld_limit(np.cumsum(new_cell), c)
        over = np.flatnonzero(np.arange(1, m + 1) > limits)
        count = int(over[0]) + 1 if over.size else m
        # The set itself: a systematic draw of the resampled share, plus the random particles.
        keep_random = random_slot[:count]
        n_random = int(keep_random.sum())
        resampled = self.particles[systematic_indices(self.weights, count - n_random, self.rng)]
        self.particles = np.vstack([resampled, candidates[:count][keep_random]])
        self.weights = np.full(count, 1.0 / count)
        self._injected_mask = np.zeros(count, dtype=bool)
        self._injected_mask[count - n_random:] = True
        self.injected += n_random
        self.resamples += 1
        if c.recovery_reset_averages and w_diff > 0.0:
            self._w_slow = self._w_fast = 0.0

    def _cluster(self) -> None:
        """Best cluster of the histogram cells (26-connected, yaw wrapping): its members."""
        keys = self._bin_keys(self.particles)
        low = keys[:, :2].min(axis=0)
        span = keys[:, :2].max(axis=0) - low
        yaw_bins = self._yaw_bins
        used_yaw = np.zeros(yaw_bins, dtype=bool)
        used_yaw[keys[:, 2]] = True
        if not used_yaw.all() and (span[0] + 1) * (span[1] + 1) * yaw_bins <= 2**18:
            # Small and not all round in yaw: label a dense volume, rolled in yaw so that an empty
            # yaw cell is last (nothing then connects across the wrap).
            empty = int(np.flatnonzero(~used_yaw)[0])
            x, y = keys[:, 0] - low[0], keys[:, 1] - low[1]
            a = (keys[:, 2] - empty - 1) % yaw_bins
            volume = np.zeros((span[0] + 1, span[1] + 1, yaw_bins), dtype=bool)
            volume[x, y, a] = True
            labels, _ = ndimage.label(volume, structure=np.ones((3, 3, 3), dtype=bool))
            label = labels[x, y, a]
        else:
            label = self._cluster_labels_sparse(keys, low, span)
        best = int(np.argmax(np.bincount(label, weights=self.weights)))
        self._members = label == best

    def _cluster_labels_sparse(self, keys: np.ndarray, low: np.ndarray, span: np.ndarray) -> np.ndarray:
        """Cluster label per particle from the graph of occupied cells and their neighbours."""
        codes = self._codes(keys, low, span)
        cells, first, inverse = np.unique(codes, return_index=True, return_inverse=True)
        k = len(cells)
        if k == 1:
            return np.zeros(len(keys), dtype=np.int64)
        neighbours = keys[first][:, None, :] + _OFFSETS[None, :, :]  # (K, 13, 3)
        neighbours[:, :, 2] %= self._yaw_bins
        neighbour_codes = self._codes(neighbours.reshape(-1, 3), low, span)
        at = np.minimum(np.searchsorted(cells, neighbour_codes), k - 1)
        hit = cells[at] == neighbour_codes
        source = np.repeat(np.arange(k), len(_OFFSETS))[hit]
        graph = coo_matrix((np.ones(int(hit.sum())), (source, at[hit])), shape=(k, k))
        _, cell_label = connected_components(graph, directed=False)
        return cell_label[np.ravel(inverse)]
