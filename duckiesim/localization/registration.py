"""Scan-to-map registration of a planar laser scan: kiss-icp alignment, then point-to-line refinement.

A scan (points in the ``laser`` frame) is registered against a known map given as a 2D point cloud
in the ``map`` frame. The result is the ABSOLUTE pose ``map_T_laser`` with a covariance and an
information matrix built from the scan's geometry and the noise model (never a hand-tuned scale),
plus the numbers needed to judge it (inlier share, RMS residual, conditioning).

Stages, each only as strong as needed:
1. kiss-icp point-to-point alignment against a coarse (~1 m voxel) static map, only when the
   predicted uncertainty is large (or unknown), and optionally against a fine (~0.1 m voxel) one
   (off by default: the next stage converges from the coarse result on its own);
2. a few vectorized point-to-line Gauss-Newton steps against the map's local surface, fitted once
   per map (PCA frame + least-squares parabola through the nearest map points at every map point:
   a surface point, its normal, and how it depends on the samples' errors). Each point's nearest
   surface point comes from a table precomputed per map (surface_lookup.py: one array lookup, no
   k-d tree query per point and step), and everything a correspondence needs (normal, line,
   variances) from one gather of a per-map-point table; after a short step (a tracked scan's
   first, ~1 mm) the next re-gates and re-weights the same correspondences, and stops at once when
   the same points pass the gates (the last step solved that problem);
3. a closed-form covariance of the linearized estimate, H^-1 M H^-1, where H = sum J^T J / sigma^2
   and M holds each beam's range noise plus the map's surface error, propagated through the
   surface fit and shared by every beam that lands on the same map samples (in the spirit of
   Censi's ICP covariance): many beams on one stretch of map do not make the result overconfident.
   Directions the scan does not constrain (a corridor's axis) get zero information and a huge
   variance, and the estimate keeps the guess along them.

The map error is one realization for the whole run: it is inside each scan's covariance, but two
scans that see the same stretch of map share it, so their errors are correlated.

``get_registration(config, map_points_xy)`` builds all per-map structures once; ``register`` is the
per-scan call and never raises on bad data: it returns a failed result with a reason.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from kiss_icp.mapping import VoxelHashMap
from kiss_icp.registration import Registration
from scipy.linalg.lapack import dsyevd as _dsyevd
from scipy.spatial import cKDTree

from duckiesim import se2
from duckiesim.errors import ConfigError
from duckiesim.localization import registration_kernel
from duckiesim.localization.surface_lookup import MAX_TABLE_CELLS, SurfaceLookup, table_cells

FINE_STAGE_MODES = ("always", "after-coarse", "never")
# the per-point arithmetic as compiled loops (registration_kernel), else numpy (tests switch it off
# to hold the two equal)
USE_KERNEL = registration_kernel.AVAILABLE
SURFACE_LOOKUP_MODES = ("table", "kd-tree")


def default_lookup_cell(map_resolution_m: float) -> float:
    """The lookup table's cell for a map: its resolution up to 0.02 m (on the shipped 0.02 m maps
    every simulated figure is the k-d tree's), a quarter of it for coarser maps: on the Intel log's
    0.05 m map 0.025 m cells cost 98.7% -> 98.1% of poses within 10 cm, 0.0125 m cells gave the
    tree's 98.6%; never below 0.01 m (a finer table costs build time and memory)."""
    cell = map_resolution_m if map_resolution_m <= 0.02 else map_resolution_m / 4.0
    return min(max(cell, 0.01), 0.02)


def _floats(values) -> list:
    """A pose or small vector as Python floats (ndarray.tolist is the quick way)."""
    return values.tolist() if isinstance(values, np.ndarray) else [float(v) for v in values]


_INT_LIMITS = {"kiss_max_iterations": 10_000, "refine_max_iterations": 10_000, "normal_neighbors": 1000}


RMS_LIMIT_SIGMAS = 5.0  # a registration's RMS residual may reach this many range noise stddevs

@dataclass(frozen=True)
class RegistrationConfig:
    """Everything that tunes scan-to-map registration. Lengths in m, angles in rad."""

    # --- kiss-icp stages (point-to-point, 3D with z = 0) ---
    coarse_voxel_size_m: float = 1.0
    coarse_max_correspondence_m: float = 1.0
    coarse_kernel_m2: float = 0.1  # kiss-icp weight = k^2 / (k + r^2)^2, so k is in m^2
    coarse_scan_voxel_m: float = 0.2  # scan downsampling for the coarse stage
    coarse_map_voxel_m: float = 0.1  # map thinning before it fills the coarse voxels
    fine_voxel_size_m: float = 0.1
    fine_max_correspondence_m: float = 0.2
    fine_kernel_m2: float = 0.01
    fine_scan_voxel_m: float = 0.05
    # GN converges from the coarse result on its own (measured: 100% from 0.3 m / 15 deg), and the
    # fine stage costs ~2 ms a scan, so it is off unless asked for
    fine_stage: str = "never"  # "always" | "after-coarse" | "never"
    max_points_per_voxel: int = 200
    kiss_max_iterations: int = 50
    kiss_convergence_criterion: float = 1e-4
    # the coarse stage runs when guess_cov is None or the guess is at least this uncertain:
    coarse_trigger_position_stddev_m: float = 0.05
    coarse_trigger_yaw_stddev_rad: float = float(np.deg2rad(3.0))

    # --- point-to-line Gauss-Newton refinement ---
    refine_max_iterations: int = 10
    refine_convergence_sigmas: float = 0.5  # stop when a step's Mahalanobis length is below this ...
    refine_convergence_m: float = 1e-6  # ... or |dxy| + yaw_lever * |dyaw| is below this
    refine_initial_gate_m: float = 0.3  # correspondence gate of the first step; halves each step
    refine_early_stride: int = 3  # steps before the last ones use every this many beams
    # a step shorter than this (m; yaw as arc length at yaw_lever_m) keeps the last step's
    # correspondences and Jacobian: the next step only re-gates and re-weights the points with
    # their residuals moved by the step (exact for the fixed correspondences, to first order in
    # yaw). Off (0: always search again): 0.01 m saved ~15% of a simulated scan with the same
    # figures there, but on the Intel log it cost 98.6% -> 98.0% of poses within 10 cm (max 20 -> 27 cm)
    refine_relinearize_m: float = 0.0
    normal_neighbors: int = 10  # map points in the PCA that fits each map point's line
    normal_radius_m: float = 0.15  # ... and no farther than this
    max_line_flatness: float = 0.2  # sqrt(lambda_min / lambda_max) of that PCA; above: no line
    smooth_map_surface: bool = True  # fit a local parabola to the map points (else: trust each point)
    max_surface_misfit_m: float = 0.0005  # rms scatter about that fit allowed beyond ...
    max_surface_misfit_sigmas: float = 2.0  # ... this many map surface stddevs
    min_incidence_cos: float = 0.1  # drop beams that graze a surface more than this
    # how a scan point finds its nearest map surface point: "table" looks it up in a grid
    # precomputed once per map (surface_lookup.py; maps too big for one fall back to the tree),
    # "kd-tree" queries a k-d tree for every point at every step (what the table replaces)
    surface_lookup: str = "table"
    surface_lookup_cell_m: float | None = None  # the table's cell; None: default_lookup_cell(map resolution)

    # --- noise model ---
    range_noise_stddev_m: float | None = None  # the laser's range noise (1 sigma); None: the sensor's
    map_resolution_m: float | None = None  # map point spacing or grid cell size; None: the map's
    map_surface_stddev_m: float | None = None  # map surface position error; None: as measured, else resolution/sqrt(12)
    # The map's surface error is shared by the points of a stretch of wall (its sub-cell offset):
    # registration NEES 2.7 on the shipped default map with 1 m (0: independent per point)
    map_error_correlation_m: float = 1.0

    # --- judging the result ---
    inlier_gate_m: float = 0.1  # nearest map point at most this far ...
    inlier_residual_sigmas: float = 4.0  # ... and point-to-line residual within this many sigma
    min_points: int = 30
    min_correspondences: int = 20  # an absolute floor for a 3-DoF fit (shares judge the rest: 60 rejected 180-beam corridor scans)
    min_inlier_share: float = 0.2  # unmapped clutter and people take a share of the beams; the gate judges the rest
    max_rms_residual_m: float = 0.05  # (or RMS_LIMIT_SIGMAS range noise stddevs, if more: a noisier laser)

    # --- conditioning / unconstrained directions ---
    yaw_lever_m: float = 1.0  # yaw is compared with translation as arc length at this radius
    max_constrained_stddev_m: float = 0.5  # a direction with a larger stddev is unconstrained
    # ... as is one with eigenvalue below this x the largest: on a real grid a corridor's walls look
    # slightly tilted and leak ~4e-4 along the axis, which 40 updates a second would add up into
    # false certainty
    min_relative_information: float = 3e-3
    # ... or with less than this x the information that the map normals' own noise would fake
    # (a corridor on a noisy map: tilted normals seem to constrain the axis a little)
    min_information_over_normal_noise: float = 10.0
    unconstrained_variance: float = 1e6  # variance reported along unconstrained directions

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            number = isinstance(value, (int, float, np.number)) and not isinstance(value, bool)
            if "float" in str(field.type) and value is not None and not number:
                raise ConfigError(f"registration.{field.name}: {value!r} is not a number")
            if field.type in ("bool", bool):
                if not isinstance(value, bool):
                    raise ConfigError(f"registration.{field.name}: {value!r} must be true or false")
            elif field.type in ("int", int):
                high = _INT_LIMITS.get(field.name, 1_000_000)
                if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 1 <= value <= high:
                    raise ConfigError(f"registration.{field.name}: {value!r} must be an integer in [1, {high:,}]")
            elif field.name == "fine_stage":
                if value not in FINE_STAGE_MODES:
                    raise ConfigError(f"registration.fine_stage: {value!r} is not one of {FINE_STAGE_MODES}")
            elif field.name == "surface_lookup":
                if value not in SURFACE_LOOKUP_MODES:
                    raise ConfigError(f"registration.surface_lookup: {value!r} is not one of {SURFACE_LOOKUP_MODES}")
            elif field.name == "surface_lookup_cell_m":
                if value is not None and not (np.isfinite(value) and 0.001 <= value <= 1.0):
                    raise ConfigError(f"registration.surface_lookup_cell_m: {value!r} must be in [0.001, 1] m or None")
            elif field.name in ("map_surface_stddev_m", "range_noise_stddev_m", "map_resolution_m"):
                if value is not None and not (np.isfinite(value) and value >= 0):
                    raise ConfigError(f"registration.{field.name}: {value!r} must be >= 0 or None")
            elif field.name in ("map_error_correlation_m", "min_relative_information", "refine_convergence_sigmas",
                                "refine_relinearize_m"):
                if not (np.isfinite(value) and value >= 0):
                    raise ConfigError(f"registration.{field.name}: {value!r} must be >= 0")
            elif field.name in ("min_inlier_share", "min_incidence_cos"):
                if not (0.0 <= value <= 1.0):
                    raise ConfigError(f"registration.{field.name}: {value!r} must be in [0, 1]")
            elif not (np.isfinite(value) and value > 0):
                raise ConfigError(f"registration.{field.name}: {value!r} must be > 0")

    def resolved(self, range_noise_stddev_m: float, map_resolution_m: float,
                 map_surface_stddev_m: float | None = None) -> "RegistrationConfig":
        """Fill the sensor and map fields left None: the laser's noise, the map's cell and its
        measured surface error (kept None when unknown: resolution / sqrt(12))."""
        surface = self.map_surface_stddev_m if self.map_surface_stddev_m is not None else map_surface_stddev_m
        return dataclasses.replace(
            self,
            range_noise_stddev_m=self.range_noise_stddev_m if self.range_noise_stddev_m is not None
            else max(float(range_noise_stddev_m), 1e-4),
            map_resolution_m=self.map_resolution_m if self.map_resolution_m is not None else float(map_resolution_m),
            map_surface_stddev_m=surface)

    @property
    def map_surface_stddev(self) -> float:
        """The map's surface-position error (1 sigma), from its resolution unless given."""
        if self.map_surface_stddev_m is not None:
            return self.map_surface_stddev_m
        return self.map_resolution_m / np.sqrt(12.0)


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """One scan's registration. On failure, map_T_laser is the guess and information is zero."""

    success: bool
    reason: str  # "ok" or why it failed
    map_T_laser: np.ndarray  # (3,) x, y, yaw
    covariance: np.ndarray  # (3, 3), huge variance along unconstrained directions
    information: np.ndarray  # (3, 3), zero along unconstrained directions
    inlier_share: float  # inliers / valid points
    rms_residual_m: float  # point-to-line RMS over the correspondences
    num_correspondences: int
    iterations: int  # point-to-line Gauss-Newton steps
    inlier_mask: np.ndarray  # (N,) bool over the input points
    weakest_eigenvalue: float  # of the information, yaw scaled to arc length (1/m^2)
    condition_number: float  # largest / smallest eigenvalue of that information
    num_unconstrained: int  # directions reported as unconstrained
    used_coarse: bool = False
    used_fine: bool = False


class _Linearization:
    """The point-to-line problem linearized at the refined pose (yaw scaled by the lever).

    Every per-point array keeps all n points (no compaction per step): a point that is not used
    has zero weight, so it adds nothing to the sums, and an unmatched one points at the sentinel
    map row (zero normal)."""

    __slots__ = ("map_T_laser", "iterations", "use", "inlier", "residual", "jacobian", "weighted_jacobian",
                 "gradient", "range_variance", "map_index", "normal", "information", "eigenvalues", "eigenvectors",
                 "constrained", "num_constrained", "inverse", "gate", "matched", "is_line", "sigma2", "steep", "rows",
                 "stats")

    def __init__(self, use, inlier, residual, jacobian, weighted_jacobian, gradient, range_variance, map_index,
                 normal, information, eigenvalues, eigenvectors, constrained, num_constrained, inverse):
        self.map_T_laser = None  # (3,) the pose the refinement ended at
        self.iterations = 0  # Gauss-Newton steps
        self.use = use  # (n,) correspondences used in the estimate
        self.inlier = inlier  # (n,) within the gates
        self.residual = residual  # (n,) point-to-line residuals (at the final pose once refined)
        self.jacobian = jacobian  # (3, n) J_i^T = d residual / d (x, y, yaw * lever)
        self.weighted_jacobian = weighted_jacobian  # (3, n) J_i / sigma_i^2, zero where not used
        self.gradient = gradient  # (3,) J^T W r
        self.range_variance = range_variance  # (n,) range noise variance projected on each normal
        self.map_index = map_index  # (n,) matched surface point (the sentinel where none)
        self.normal = normal  # (2, n) its normal
        self.information = information  # J^T W J (yaw scaled by the lever)
        self.eigenvalues, self.eigenvectors = eigenvalues, eigenvectors  # of that information
        self.constrained = constrained  # (3,) bool, per eigenvector
        self.num_constrained = num_constrained
        self.inverse = inverse  # pseudo-inverse of the information on the constrained directions
        # what a re-weighting step (ScanToMapRegistration._reweight) reuses: the distance gate and who
        # passed it, line or not, each point's variance and incidence test, the gathered map rows
        self.gate = self.matched = self.is_line = self.sigma2 = self.steep = self.rows = None
        self.stats = None  # (used, inliers, used residuals' sum of squares) where already counted


def get_registration(config: RegistrationConfig, map_points_xy: np.ndarray) -> ScanToMapRegistration:
    """Build the scan-to-map registration for one map (the expensive per-map part runs here once)."""
    return ScanToMapRegistration(config, map_points_xy)


# rows of the per-map-point table one gather brings per scan point (see ScanToMapRegistration):
# the normal and the tangent (scaled by the normal angle's stddev) with a free row each for the
# yaw column of their Jacobian, so that rows 0-5 are the two Jacobians (J and the tangent's)
_NX, _NY, _J_YAW, _TX, _TY, _T_YAW, _OFFSET, _QX, _QY, _MAP_VARIANCE, _NORMAL_STDDEV = range(11)
_TABLE_ROWS = 11


class ScanToMapRegistration:
    """Registers scans against one static map. Build with ``get_registration``."""

    def __init__(self, config: RegistrationConfig, map_points_xy: np.ndarray):
        if config.range_noise_stddev_m is None or config.map_resolution_m is None:
            raise ConfigError("registration: range_noise_stddev_m and map_resolution_m must be set "
                              "(RegistrationConfig.resolved fills them from the sensor and the map)")
        map_points = np.asarray(map_points_xy, dtype=float)
        if map_points.ndim != 2 or map_points.shape[1] != 2:
            raise ConfigError(f"registration: map points must be (N, 2), got {map_points.shape}")
        map_points = map_points[np.isfinite(map_points).all(axis=1)]
        if len(map_points) < config.normal_neighbors:
            raise ConfigError(f"registration: the map has only {len(map_points)} valid points")
        self.config = config
        self.map_points = map_points
        self._surface = surface = _fit_map_surface(cKDTree(map_points), map_points, config)
        # correspondences are searched among the fitted surface points, not the raw samples: the
        # sample nearest to a scan point is the one whose error leans towards it, which would pull
        # every residual towards zero and make the result look more certain than it is
        self._tree = cKDTree(surface.point, balanced_tree=False)
        self.map_normals, self.map_is_line = surface.normal, surface.is_line
        self._normal_variance = surface.normal_variance
        self._sigma_range2 = config.range_noise_stddev_m ** 2
        # variance of each surface point's offset: the map samples' errors through the fit (all
        # the same error when they share a correlation cell)
        shared = config.map_error_correlation_m > 0
        leverage2 = np.ones(len(map_points)) if shared else (surface.leverage ** 2).sum(axis=1)
        self._map_variance = config.map_surface_stddev ** 2 * leverage2 + 1e-12
        self._residual_gate2 = config.inlier_residual_sigmas ** 2
        self._residual_gate_m = config.inlier_residual_sigmas * config.range_noise_stddev_m
        self._max_rms_m = max(config.max_rms_residual_m, RMS_LIMIT_SIGMAS * config.range_noise_stddev_m)
        self._min_incidence_variance = self._sigma_range2 * config.min_incidence_cos ** 2
        self._map_groups = _error_groups(map_points, config.map_error_correlation_m)
        self._num_groups = int(self._map_groups.max()) + 1
        # an independent sample error moves the sample along its own normal, so it reaches the
        # surface at map point m through n_m . n_sample (the normals' signs are arbitrary)
        self._signed_leverage = surface.leverage * np.einsum(
            "md,mkd->mk", surface.normal, surface.normal[surface.neighbours])
        self._build_per_point_tables(surface, shared)
        # the nearest surface point of a scan point: a precomputed table (no k-d tree query per point
        # and step) reaching as far as the widest correspondence gate
        reach = max(config.refine_initial_gate_m, config.inlier_gate_m)
        self._lookup = None
        if config.surface_lookup == "table":
            cell = config.surface_lookup_cell_m or default_lookup_cell(config.map_resolution_m)
            if table_cells(surface.point, cell, reach) <= MAX_TABLE_CELLS:
                self._lookup = SurfaceLookup(surface.point, surface.neighbours, cell, reach, tree=self._tree,
                                             exact_reach_m=config.inlier_gate_m)
        self._coarse_map = _voxel_map(
            _voxel_down_sample(map_points, config.coarse_map_voxel_m), config.coarse_voxel_size_m, config
        )
        self._fine_map = (None if config.fine_stage == "never"
                          else _voxel_map(map_points, config.fine_voxel_size_m, config))
        self._kiss = Registration(
            max_num_iterations=config.kiss_max_iterations,
            convergence_criterion=config.kiss_convergence_criterion,
            max_num_threads=1,
        )
        if self._lookup is not None:  # what the compiled refinement (registration_kernel.refine) is given
            self._lookup_origin = tuple(float(value) for value in self._lookup._origin_cells[:, 0])
            self._refine_settings = np.array([float(value) for value in (
                config.inlier_gate_m, config.refine_max_iterations, self._residual_gate_m, config.refine_early_stride,
                config.min_points, config.refine_relinearize_m, config.refine_convergence_sigmas,
                config.refine_convergence_m, config.yaw_lever_m, self._residual_gate2, self._min_incidence_variance,
                1.0 / config.max_constrained_stddev_m ** 2, config.min_relative_information,
                config.min_information_over_normal_noise)])
            assert len(self._refine_settings) == len(registration_kernel.SETTINGS)
        if USE_KERNEL:
            registration_kernel.warm_up()  # numba's start-up (~0.3 s) and its cached code, here, not in a scan
        lever = config.yaw_lever_m
        self._to_radians = np.outer([1.0, 1.0, 1.0 / lever], [1.0, 1.0, 1.0 / lever])  # yaw arc length -> rad

    @property
    def surface_lookup(self) -> str:
        """How correspondences are found: "table" (precomputed) or "kd-tree" (a query per point)."""
        return "table" if self._lookup is not None else "kd-tree"

    def _build_per_point_tables(self, surface, shared: bool) -> None:
        """What a correspondence needs of its map point, gathered in one take per step: normal,
        tangent, fitted line, surface point, variances, with one sentinel row (index M, no point
        within the gate: zero normal, infinitely far) for scan points without one."""
        count = len(surface.point)
        normal, point = surface.normal, surface.point
        table = np.zeros((_TABLE_ROWS, count + 1))
        table[_NX, :count], table[_NY, :count] = normal[:, 0], normal[:, 1]
        normal_stddev = np.sqrt(np.maximum(self._normal_variance, 0.0))
        table[_TX, :count], table[_TY, :count] = normal[:, 1] * normal_stddev, -normal[:, 0] * normal_stddev
        table[_OFFSET, :count] = np.einsum("ij,ij->i", normal, point)  # residual = n . p - n . q
        table[_QX, :count], table[_QY, :count] = point[:, 0], point[:, 1]
        table[_QX, count] = table[_QY, count] = np.inf
        table[_MAP_VARIANCE, :count], table[_MAP_VARIANCE, count] = self._map_variance, 1.0
        table[_NORMAL_STDDEV, :count] = normal_stddev
        self._table = table
        self._table_by_point = np.ascontiguousarray(table.T)  # the compiled linearization's layout
        self._is_line = np.append(surface.is_line, False)
        # the map error's reach into each surface point, summed per error group: with shared
        # errors each group's 2D shift reaches the surface point through its normal, with
        # independent ones each sample moves along its own normal (the signed leverage)
        groups = self._map_groups[surface.neighbours] if shared else surface.neighbours
        leverage = surface.leverage if shared else self._signed_leverage
        ids, weights = _sum_per_group(groups, leverage)
        self._meat_parts = 2 if shared else 1
        columns = 3 * self._meat_parts
        # the group that takes most of each surface point's leverage, and the others (most points
        # have one: all their samples lie in one correlation cell), one more row for the sentinel
        order = np.argsort(-np.abs(weights), axis=1, kind="stable")
        ids, weights = np.take_along_axis(ids, order, axis=1), np.take_along_axis(weights, order, axis=1)
        pad = lambda array: np.concatenate([array, np.zeros((1, *array.shape[1:]), dtype=array.dtype)])  # noqa: E731
        column = np.arange(columns)
        # the bincount keys of each surface point's row: group * columns + column
        self._meat_keys = pad(ids[:, 0, None] * columns + column)  # (M + 1, columns)
        self._meat_weight = pad(weights[:, 0])
        self._meat_extra = pad((weights[:, 1:] != 0).any(axis=1)) if ids.shape[1] > 1 else np.zeros(count + 1, bool)
        self._meat_extra_keys = pad(ids[:, 1:, None] * columns + column)  # (M + 1, G - 1, columns)
        self._meat_extra_weights = pad(weights[:, 1:])
        self._meat_size = self._num_groups if shared else count
        self._meat_columns = columns
        # the compiled meat's sums and their marks, made at first use
        self._meat_buffer = self._meat_touched = self._meat_touched_rows = None

    def register(self, points_laser: np.ndarray, map_T_laser_guess, guess_cov=None) -> RegistrationResult:
        """Register one scan (N, 2) in the laser frame, starting from map_T_laser_guess (3,)."""
        config = self.config
        points_laser = np.asarray(points_laser, dtype=float)
        guess = np.asarray(map_T_laser_guess, dtype=float).reshape(-1)
        if points_laser.size == 0:
            points_laser = points_laser.reshape(0, 2)
        if points_laser.ndim != 2 or points_laser.shape[1] != 2:
            return self._failed(f"points must be (N, 2), got {points_laser.shape}", guess, 0)
        if guess.shape != (3,) or not all(map(math.isfinite, guess.tolist())):
            return self._failed(f"the guess must be 3 finite numbers, got {guess}", guess, len(points_laser))
        # 1. keep only valid points (finite, and not at the laser itself)
        laser = points_laser.T  # (2, N): a copy only if the points are not stored that way already
        if not laser.flags.c_contiguous:
            laser = np.ascontiguousarray(laser)
        valid, count, laser, range_scale, mean_range = self._valid_points(laser)
        if count < config.min_points:
            return self._failed(f"only {count} valid points (< {config.min_points})", guess, len(valid))
        points = laser.T  # (n, 2) valid points
        # 2. kiss-icp point-to-point alignment: coarse only when the guess is uncertain, then fine
        pose = guess
        used_coarse = self._needs_coarse(guess_cov)
        if used_coarse:
            pose = self._align(points, pose, self._coarse_map, config.coarse_scan_voxel_m,
                               config.coarse_max_correspondence_m, config.coarse_kernel_m2)
        used_fine = config.fine_stage == "always" or (config.fine_stage == "after-coarse" and used_coarse)
        if used_fine:
            pose = self._align(points, pose, self._fine_map, config.fine_scan_voxel_m,
                               config.fine_max_correspondence_m, config.fine_kernel_m2)
        # 3. point-to-line Gauss-Newton refinement against the map's local lines
        if used_coarse or used_fine:
            gate, expected_error = config.refine_initial_gate_m, np.inf
        else:
            expected_error = self._expected_error(mean_range, guess_cov)
            gate = min(max(expected_error, config.inlier_gate_m), config.refine_initial_gate_m)
        fit = self._refine(laser, range_scale, pose, gate, expected_error)
        # 4-5. judge it, and give the covariance and information of the geometry and noise
        return self._judge(fit, guess, valid, count, used_coarse, used_fine)

    def _valid_points(self, laser):
        """Of the (2, N) points: which are valid, how many, the valid ones (2, n), their range
        variance over the squared range, and their mean range (one compiled pass, or numpy)."""
        total = laser.shape[1]
        if USE_KERNEL:
            valid, compact, range_scale = np.empty(total, dtype=bool), np.empty((2, total)), np.empty(total)
            count, range_sum = registration_kernel.valid_points(laser, self._sigma_range2, valid, compact, range_scale)
            if count < total:
                compact, range_scale = np.ascontiguousarray(compact[:, :count]), range_scale[:count]
            return valid, count, compact, range_scale, range_sum / max(count, 1)
        x, y = laser
        range2 = x * x  # (non-finite points give inf or NaN here, which the test below drops)
        range2 += y * y
        valid = range2 > 1e-12
        valid &= np.isfinite(range2)  # (NaN compares False above; inf does not)
        count = int(np.count_nonzero(valid))
        if count < total:
            laser, range2 = np.ascontiguousarray(laser[:, valid]), range2[valid]
        mean_range = float(np.sqrt(range2).sum()) / max(count, 1)
        return valid, count, laser, self._sigma_range2 / range2, mean_range

    # ------------------------------------------------------------------------------------------
    def _needs_coarse(self, guess_cov) -> bool:
        if guess_cov is None:
            return True
        cov = np.asarray(guess_cov, dtype=float)
        if cov.shape != (3, 3) or not math.isfinite(float(cov.sum())):  # inf, NaN or inf - inf
            return True
        position_std = math.sqrt(_largest_eigenvalue_2x2(cov))
        yaw_std = math.sqrt(max(float(cov[2, 2]), 0.0))
        return bool(position_std > self.config.coarse_trigger_position_stddev_m
                    or yaw_std > self.config.coarse_trigger_yaw_stddev_rad)

    @staticmethod
    def _expected_error(mean_range: float, guess_cov) -> float:
        """How far (3 sigma) a typical scan point may land from its true place, given the guess."""
        cov = np.asarray(guess_cov, dtype=float)
        position_std = math.sqrt(_largest_eigenvalue_2x2(cov))
        return float(3.0 * (position_std + math.sqrt(max(float(cov[2, 2]), 0.0)) * mean_range))

    def _align(self, points, map_T_laser, voxel_map, scan_voxel, max_distance, kernel) -> np.ndarray:
        points = _voxel_down_sample(points, scan_voxel)
        points_xyz = np.column_stack([points, np.zeros(len(points))])
        matrix = self._kiss.align_points_to_map(points_xyz, voxel_map, se2.to_matrix4(map_T_laser),
                                                max_distance, kernel)
        aligned = se2.from_matrix(matrix)
        return aligned if np.isfinite(aligned).all() else np.array(map_T_laser, dtype=float)

    def _refine(self, laser, range_scale, map_T_laser, gate, expected_error) -> _Linearization:
        """Point-to-line Gauss-Newton from map_T_laser; the gate (m) halves each step down to the
        inlier gate; expected_error (m) is how far points may be off at the start. Returns the
        last step's linearization, which judging and covariance use."""
        if USE_KERNEL and self._lookup is not None:
            return self._refine_compiled(laser, range_scale, map_T_laser, gate, expected_error)
        config = self.config
        lever = config.yaw_lever_m
        x, y, yaw = _floats(map_T_laser)
        last_step = expected_error
        points = laser.shape[1]
        fit, step = None, None
        for iteration in range(1, config.refine_max_iterations + 1):
            # while the gate shrinks towards the inlier gate, every few beams are enough; the
            # residual gate starts once the last step was within it: earlier, it would drop the
            # far points that carry the correction
            early = gate > config.inlier_gate_m and iteration < config.refine_max_iterations
            gate = max(gate, config.inlier_gate_m)
            final = not early and last_step < self._residual_gate_m
            every = config.refine_early_stride if early and points >= 3 * config.min_points else 1
            if every > 1:
                fit = self._linearize(np.ascontiguousarray(laser[:, ::every]), np.ascontiguousarray(range_scale[::every]),
                                      (x, y, yaw), gate, final)
            elif fit is not None and fit.gate == gate and len(fit.residual) == points \
                    and last_step < config.refine_relinearize_m:
                fit = self._reweight(fit, step, final)  # a short step: same correspondences, re-gated
                if fit is None:  # ... and the same points pass the gates: the last step solved it
                    fit = previous
                    fit.residual += step @ fit.jacobian
                    fit.map_T_laser = np.array([x, y, yaw])
                    fit.iterations = iteration
                    return fit
            else:
                fit = self._linearize(laser, range_scale, (x, y, yaw), gate, final)
            step = fit.inverse @ -fit.gradient
            previous = fit
            dx, dy, dyaw = step.tolist()
            x, y, yaw = x + dx, y + dy, _wrap(yaw + dyaw / lever)
            last_step = math.hypot(dx, dy) + abs(dyaw)
            if not fit.num_constrained:
                step[:] = 0.0
                break
            # converged once the step is small against the estimate's own uncertainty, in every direction
            (a, b, c), (_, d, e), (_, _, f) = fit.information.tolist()
            step_sigmas = math.sqrt(max(a * dx * dx + d * dy * dy + f * dyaw * dyaw
                                        + 2.0 * (b * dx * dy + c * dx * dyaw + e * dy * dyaw), 0.0))
            if final and (step_sigmas < config.refine_convergence_sigmas or last_step < config.refine_convergence_m):
                break
            gate *= 0.5
        if every > 1:  # stopped early: judge on all beams
            fit = self._linearize(laser, range_scale, (x, y, yaw), gate, final)
        else:
            fit.residual += step @ fit.jacobian  # linearized at the final pose (unused rows do not count)
        fit.map_T_laser = np.array([x, y, yaw])
        fit.iterations = iteration
        return fit

    def _refine_compiled(self, laser, range_scale, map_T_laser, gate, expected_error) -> _Linearization:
        """``_refine`` as one compiled call (registration_kernel.refine), for a map with a lookup table."""
        kernel, lookup, count = registration_kernel, self._lookup, laser.shape[1]
        floats, flags = np.empty((kernel.FLOAT_ROWS, count)), np.empty((kernel.FLAG_ROWS, count), dtype=bool)
        index, small, vectors, out = np.empty(count, dtype=np.intp), np.empty((4, 3, 3)), np.empty((3, 3)), np.empty(8)
        kernel.refine(laser, range_scale, np.asarray(map_T_laser, dtype=float), float(gate), float(expected_error),
                      self._refine_settings, lookup.table, lookup.width, self._lookup_origin[0], self._lookup_origin[1],
                      lookup.inverse_cell, self._table_by_point, self._is_line, index, floats, flags, small, vectors,
                      out)
        fit = _Linearization(flags[kernel.USE], flags[kernel.INLIER], floats[kernel.RESIDUAL], floats[_NX:_J_YAW + 1],
                             floats[kernel.WEIGHTED], vectors[0], floats[kernel.RANGE_VARIANCE], index,
                             floats[_NX:_NY + 1], small[0], vectors[1], small[2], vectors[2] > 0.0, int(out[4]),
                             small[3])
        fit.matched, fit.is_line, fit.steep = flags[kernel.MATCHED], flags[kernel.IS_LINE], flags[kernel.STEEP]
        fit.sigma2 = floats[kernel.SIGMA2]  # (no fit.rows: the compiled refinement re-gates by itself)
        fit.map_T_laser, fit.iterations = out[:3].copy(), int(out[3])
        fit.stats = (int(out[5]), int(out[6]), float(out[7]))
        return fit

    def _nearest(self, points_map: np.ndarray, gate: float) -> np.ndarray:
        """Index of each point's (2, n) nearest map surface point (the sentinel where none is near)."""
        if self._lookup is not None:
            return self._lookup.nearest(points_map)
        _, index = self._tree.query(points_map.T, distance_upper_bound=gate)
        return index  # the tree answers len(points) == the sentinel where none is within the gate

    def _linearize(self, laser, range_scale, map_T_laser, gate, residual_gate) -> _Linearization:
        """The point-to-line problem at map_T_laser: one nearest-surface lookup, all vectorized.
        ``laser``: (2, n) points in the laser frame; ``range_scale``: (n,) range variance / range^2."""
        config = self.config
        x, y, yaw = map_T_laser
        c, s = math.cos(yaw), math.sin(yaw)
        offset = np.array([[c, -s], [s, c]]) @ laser  # (2, n): the points from the laser, map axes
        points_map = offset + np.array([[x], [y]])
        index = self._nearest(points_map, gate)
        rows = self._table.take(index, axis=1)  # (rows, n): everything each correspondence needs
        normal = rows[_NX:_NY + 1]
        apart = points_map - rows[_QX:_QY + 1]
        apart *= apart
        matched = apart[0] + apart[1] <= gate * gate
        # each map point carries its fitted line: residual = n . p - n . q
        product = normal * points_map
        residual = product[0] + product[1]
        residual -= rows[_OFFSET]
        product = normal * offset
        along = product[0] + product[1]  # n . (p - laser) = range x incidence
        range_variance = along * along
        range_variance *= range_scale  # range noise projected on the normal
        sigma2 = range_variance + rows[_MAP_VARIANCE]
        is_line = self._is_line.take(index)
        # incidence >= min_incidence_cos, as range variances: noise^2 incidence^2 >= noise^2 min^2
        steep = range_variance >= self._min_incidence_variance
        # J = d residual / d (x, y, yaw * lever), and the same with the tangent in place of the normal
        product = normal[::-1] * offset
        np.subtract(product[0], product[1], out=rows[_J_YAW])  # ny ox - nx oy
        np.multiply(along, rows[_NORMAL_STDDEV], out=rows[_T_YAW])
        np.negative(rows[_T_YAW], out=rows[_T_YAW])  # -(nx ox + ny oy), scaled as the tangent is
        if config.yaw_lever_m != 1.0:
            rows[_J_YAW] /= config.yaw_lever_m
            rows[_T_YAW] /= config.yaw_lever_m
        fit = self._weigh(rows, residual, range_variance, sigma2, matched, is_line, steep, index, residual_gate)
        fit.gate = gate
        return fit

    def _reweight(self, fit: _Linearization, step: np.ndarray, residual_gate: bool) -> _Linearization | None:
        """The next Gauss-Newton step after a short one: the last lookup's correspondences, Jacobian
        and variances, the residuals moved by the step, the gates applied again. None when the same
        points pass the gates as before: then this step's problem is the last one's, which that
        step solved (its gradient at the moved pose is zero on the constrained directions)."""
        residual = fit.residual + step @ fit.jacobian
        # the points the residual gate drops now, against those it dropped last time (none if it was off)
        dropped_before = fit.matched & ~fit.inlier
        if residual_gate:
            dropped = residual * residual > self._residual_gate2 * fit.sigma2
            dropped &= fit.is_line
            dropped &= fit.matched
            if np.array_equal(dropped, dropped_before):
                return None
        elif not dropped_before.any():
            return None
        new = self._weigh(fit.rows, residual, fit.range_variance, fit.sigma2, fit.matched, fit.is_line, fit.steep,
                          fit.map_index, residual_gate)
        new.gate = fit.gate
        return new

    def _weigh(self, rows, residual, range_variance, sigma2, matched, is_line, steep, index,
               residual_gate) -> _Linearization:
        """Gates, weights, information and the directions it constrains, for residuals against the
        gathered map rows."""
        if residual_gate:
            fits = residual * residual <= self._residual_gate2 * sigma2
            inlier = matched & (fits | ~is_line)
            use = inlier & is_line
            use &= steep
        else:
            inlier = matched
            use = matched & is_line
            use &= steep
        weight = use / sigma2
        # J^T W J, and the information that tilting each normal by its own noise would fake (the
        # tangent's Jacobian, scaled by that noise's stddev), as the two diagonal blocks of one product
        both = rows[_NX:_T_YAW + 1]
        weighted_both = both * weight
        product = weighted_both @ both.T
        jacobian, weighted = rows[_NX:_J_YAW + 1], weighted_both[:3]
        information, fake = product[:3, :3], product[3:, 3:]
        eigenvalues, eigenvectors, constrained, count = self._constrained_directions(information, fake)
        if count == 3:
            inverse = (eigenvectors / eigenvalues) @ eigenvectors.T
        else:  # pseudo-inverse on the constrained part
            basis = eigenvectors[:, constrained]
            inverse = (basis / eigenvalues[constrained]) @ basis.T
        fit = _Linearization(use, inlier, residual, jacobian, weighted, weighted @ residual, range_variance, index,
                             rows[_NX:_NY + 1], information, eigenvalues, eigenvectors, constrained, count, inverse)
        fit.matched, fit.is_line, fit.sigma2, fit.steep, fit.rows = matched, is_line, sigma2, steep, rows
        return fit

    def _constrained_directions(self, information, fake_information):
        """Eigen-directions of the information, and which of them the scan really constrains."""
        config = self.config
        eigenvalues, eigenvectors = _eigh3(information)
        values = eigenvalues.tolist()
        fake = ((fake_information @ eigenvectors) * eigenvectors).sum(axis=0).tolist()
        floor = max(1.0 / config.max_constrained_stddev_m ** 2, config.min_relative_information * max(values[2], 0.0))
        ratio = config.min_information_over_normal_noise
        flags = [value > floor and value > ratio * noise for value, noise in zip(values, fake)]
        return eigenvalues, eigenvectors, np.array(flags), sum(flags)

    def _judge(self, fit: _Linearization, guess, valid, num_valid, used_coarse, used_fine) -> RegistrationResult:
        config = self.config
        if fit.stats is not None:  # counted by the compiled refinement
            num, inliers, squares = fit.stats
        else:
            num, inliers = int(np.count_nonzero(fit.use)), int(np.count_nonzero(fit.inlier))
            used_residual = fit.residual[fit.use]
            squares = float(used_residual @ used_residual)
        if num_valid == len(valid):
            inlier_mask = fit.inlier
        else:
            inlier_mask = np.zeros(len(valid), dtype=bool)
            inlier_mask[valid] = fit.inlier
        inlier_share = inliers / max(num_valid, 1)
        rms = math.sqrt(squares / num) if num else float("inf")
        eigenvalues = fit.eigenvalues.tolist()
        weakest = max(eigenvalues[0], 0.0)
        condition = eigenvalues[-1] / weakest if weakest > 0 else float("inf")
        constrained = fit.num_constrained
        common = dict(inlier_share=float(inlier_share), rms_residual_m=rms, num_correspondences=num,
                      iterations=fit.iterations, inlier_mask=inlier_mask, weakest_eigenvalue=weakest,
                      condition_number=condition, num_unconstrained=3 - constrained,
                      used_coarse=used_coarse, used_fine=used_fine)
        if num < config.min_correspondences:
            reason = f"only {num} correspondences (< {config.min_correspondences})"
        elif inlier_share < config.min_inlier_share:
            reason = f"inlier share {inlier_share:.2f} < {config.min_inlier_share:.2f}"
        elif rms > self._max_rms_m:
            reason = f"RMS residual {rms:.3f} m > {self._max_rms_m:.3f} m"
        elif not constrained:
            reason = "the scan constrains no direction"
        else:
            covariance, information, pose = self._covariance(fit, guess)
            return RegistrationResult(success=True, reason="ok", map_T_laser=pose, covariance=covariance,
                                      information=information, **common)
        return self._failed(reason, guess, len(valid), **common)

    def _covariance(self, fit: _Linearization, guess):
        """Covariance, information and pose in (x, y, yaw) from the linearized point-to-line problem.

        The estimate is x = -H^+ sum_i w_i J_i r_i, so its covariance is H^+ M H^+ with M the
        covariance of sum_i w_i J_i r_i: each beam's own range noise, plus each map cell's surface
        error, which is common to every beam matched into that cell.
        """
        config = self.config
        weighted = fit.weighted_jacobian
        pose = fit.map_T_laser
        if USE_KERNEL:
            meat, result = np.empty((3, 3)), np.empty((2, 3, 3))
            if self._meat_buffer is None:
                self._meat_buffer = np.zeros(self._meat_size * self._meat_columns)
                self._meat_touched = np.zeros(self._meat_size * self._meat_parts, dtype=bool)
                self._meat_touched_rows = np.zeros(self._meat_size * self._meat_parts, dtype=np.int64)
            if registration_kernel.covariance(
                    weighted, fit.range_variance, fit.normal, fit.map_index, float(config.map_surface_stddev ** 2),
                    self._meat_parts, self._meat_keys, self._meat_weight, self._meat_extra, self._meat_extra_keys,
                    self._meat_extra_weights, self._meat_buffer, self._meat_touched, self._meat_touched_rows,
                    fit.inverse, fit.num_constrained, float(config.yaw_lever_m), meat, result):
                return result[0], result[1], pose
        else:
            meat = (weighted * fit.range_variance) @ weighted.T
            if config.map_surface_stddev > 0:
                meat += config.map_surface_stddev ** 2 * self._map_error_meat(fit)
        if fit.num_constrained == 3:
            # on every direction: covariance H^-1 M H^-1, information its inverse (yaw back from arc
            # length to radians, symmetric), in floats
            return (*_radians_covariance_and_information(fit.inverse @ meat @ fit.inverse, config.yaw_lever_m),
                    pose)
        else:
            basis = fit.eigenvectors[:, fit.constrained]
            weak = fit.eigenvectors[:, ~fit.constrained]
            # on the constrained directions: covariance H^-1 M H^-1, information its inverse; along
            # the others: zero information, huge variance
            inverse = np.diag(1.0 / fit.eigenvalues[fit.constrained])
            constrained_covariance = inverse @ (basis.T @ meat @ basis) @ inverse
            information = basis @ np.linalg.inv(constrained_covariance) @ basis.T
            covariance = basis @ constrained_covariance @ basis.T + config.unconstrained_variance * weak @ weak.T
            # along unconstrained directions the estimate keeps the guess
            lever = config.yaw_lever_m
            delta = np.array([pose[0] - guess[0], pose[1] - guess[1], se2.wrap_angle(pose[2] - guess[2]) * lever])
            delta -= weak @ (weak.T @ delta)
            pose = np.array([guess[0] + delta[0], guess[1] + delta[1], se2.wrap_angle(guess[2] + delta[2] / lever)])
        # yaw back from arc length to radians
        covariance = covariance * self._to_radians
        information = information / self._to_radians
        return 0.5 * (covariance + covariance.T), 0.5 * (information + information.T), pose

    def _map_error_meat(self, fit: _Linearization) -> np.ndarray:
        """sum over map errors e of (d g / d e)(d g / d e)^T per unit variance, g = sum_i w_i J_i r_i.

        Each used row's surface point is a weighted sum (the leverage) of its map samples' errors,
        summed per error group once per map (``_sum_per_group``). Independent samples (no
        correlation cell): each moves along its own normal. Samples in one correlation cell: all
        share one 2D shift d, which reaches row i through n_i . d.
        """
        weighted = fit.weighted_jacobian  # (3, n), zero where not used
        if self._meat_parts == 2:
            parts = (fit.normal[:, None, :] * weighted[None, :, :]).reshape(6, -1)  # (axis, k) rows
        else:
            parts = weighted
        index = fit.map_index
        parts = parts.T  # (n, columns)
        keys = [self._meat_keys[index].ravel()]  # (n, columns): group * columns + column
        values = [(parts * self._meat_weight.take(index)[:, None]).ravel()]
        extra = np.flatnonzero(self._meat_extra.take(index))
        if len(extra):  # the points whose samples reach into other groups too
            extra_index = index[extra]
            keys.append(self._meat_extra_keys[extra_index].ravel())  # (extra, G - 1, columns)
            values.append((parts[extra][:, None, :] * self._meat_extra_weights[extra_index][:, :, None]).ravel())
        keys, values = np.concatenate(keys), np.concatenate(values)
        size = self._meat_size
        width = self._meat_columns
        if size > 4 * len(keys):  # a big map: renumber the groups in reach
            groups, group = np.unique(keys // width, return_inverse=True)
            keys = group.reshape(-1) * width + keys % width
            size = len(groups)
        summed = np.bincount(keys, weights=values, minlength=size * width).reshape(-1, 3)  # (group, axis) rows
        return summed.T @ summed

    def _failed(self, reason, guess, num_points, **fields) -> RegistrationResult:
        defaults = dict(inlier_share=0.0, rms_residual_m=float("inf"), num_correspondences=0, iterations=0,
                        inlier_mask=np.zeros(num_points, dtype=bool), weakest_eigenvalue=0.0,
                        condition_number=float("inf"), num_unconstrained=3)
        defaults.update(fields)
        guess = np.array(guess, dtype=float).reshape(-1)
        return RegistrationResult(
            success=False, reason=reason, map_T_laser=guess if guess.shape == (3,) else np.full(3, np.nan),
            covariance=np.eye(3) * self.config.unconstrained_variance, information=np.zeros((3, 3)),
            **defaults)


def _wrap(angle: float) -> float:
    """se2.wrap_angle for one float."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _largest_eigenvalue_2x2(cov) -> float:
    """Largest eigenvalue (>= 0) of the symmetric 2x2 block cov[:2, :2], in closed form."""
    (a, b, _), (c, d, _) = cov[:2].tolist()
    b = 0.5 * (b + c)
    return max(0.5 * (a + d) + math.hypot(0.5 * (a - d), b), 0.0)


def _eigh3(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """np.linalg.eigh of a symmetric 3x3 (the same LAPACK routine, without numpy's per-call checks)."""
    values, vectors, info = _dsyevd(matrix, compute_v=1, lower=1)
    if info != 0:
        return np.linalg.eigh(matrix)
    return values, vectors


def _radians_covariance_and_information(covariance: np.ndarray, lever: float) -> tuple[np.ndarray, np.ndarray]:
    """A covariance with yaw as arc length at ``lever`` -> (covariance, information) in (x, y, yaw
    rad), both symmetrized: what the general path does with matrix operations, for 3x3 floats."""
    (a, b, c), (d, e, f), (g, h, i) = covariance.tolist()
    scale = 1.0 / lever
    xy, xyaw, yyaw, yaw = 0.5 * (b + d), 0.5 * (c + g) * scale, 0.5 * (f + h) * scale, i * scale * scale
    symmetric = np.array([[a, xy, xyaw], [xy, e, yyaw], [xyaw, yyaw, yaw]])
    return symmetric, _inverse_spd3(symmetric)


def _inverse_spd3(matrix: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive definite 3x3 by its adjugate (np.linalg.inv costs 5x more)."""
    (a, b, c), (_, d, e), (_, _, f) = matrix.tolist()
    co_a, co_b, co_c = d * f - e * e, c * e - b * f, b * e - c * d
    determinant = a * co_a + b * co_b + c * co_c
    if not determinant > 0.0 or not math.isfinite(determinant):
        return np.linalg.inv(matrix)
    return np.array([[co_a, co_b, co_c], [co_b, a * f - c * c, b * c - a * e],
                     [co_c, b * c - a * e, a * d - b * b]]) / determinant


def _sum_per_group(groups: np.ndarray, leverage: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, k) group of each neighbour and its leverage -> (M, G) distinct groups and summed leverage
    (padded with group 0 and weight 0), G the most distinct groups any row has."""
    order = np.argsort(groups, axis=1, kind="stable")
    groups = np.take_along_axis(groups, order, axis=1)
    leverage = np.take_along_axis(leverage, order, axis=1)
    first = np.ones(groups.shape, dtype=bool)
    first[:, 1:] = groups[:, 1:] != groups[:, :-1]
    slot = np.cumsum(first, axis=1) - 1
    width = int(slot.max()) + 1 if slot.size else 1
    rows = np.repeat(np.arange(len(groups)), groups.shape[1])
    ids = np.zeros((len(groups), width), dtype=np.intp)
    weights = np.zeros((len(groups), width))
    ids[rows, slot.ravel()] = groups.ravel()
    np.add.at(weights, (rows, slot.ravel()), leverage.ravel())
    return ids, weights

@dataclass(frozen=True, eq=False)
class _MapSurface:
    """The map's local surface at each map point, fitted once per map."""

    point: np.ndarray  # (M, 2) surface point at each map point (smoothed, or the point itself)
    normal: np.ndarray  # (M, 2) unit normal there
    is_line: np.ndarray  # (M,) the neighbourhood is a curve, not a corner or a blob
    normal_variance: np.ndarray  # (M,) variance of the normal's angle from the map's scatter (rad^2)
    neighbours: np.ndarray  # (M, k) indices of the map points the surface point is made of
    leverage: np.ndarray  # (M, k) d(surface point offset) / d(each neighbour's offset); rows sum to 1


def _fit_map_surface(tree: cKDTree, map_points: np.ndarray, config: RegistrationConfig) -> _MapSurface:
    """Fit a local curve at every map point: PCA of its nearest map points gives the tangent frame,
    then (if config.smooth_map_surface) a least-squares parabola in that frame gives the surface
    point and normal at the map point, averaging the map's scatter instead of trusting one sample
    (a scan point's nearest sample is biased towards it). All vectorized over the map."""
    k = min(config.normal_neighbors, len(map_points))
    distance, index = tree.query(map_points, k=k, distance_upper_bound=config.normal_radius_m)
    near = np.isfinite(distance)
    index = np.where(near, index, np.arange(len(map_points))[:, None])
    weight = near.astype(float)
    neighbours = map_points[index]
    count = weight.sum(axis=1)
    mean = (neighbours * weight[..., None]).sum(axis=1) / count[:, None]
    centred = (neighbours - mean[:, None, :]) * weight[..., None]
    sxx = (centred[..., 0] ** 2).sum(axis=1)
    syy = (centred[..., 1] ** 2).sum(axis=1)
    sxy = (centred[..., 0] * centred[..., 1]).sum(axis=1)
    # closed-form 2x2 eigen-decomposition: the tangent is at angle theta
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    tangent = np.column_stack([np.cos(theta), np.sin(theta)])
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    half_trace = 0.5 * (sxx + syy)
    spread = np.sqrt((0.5 * (sxx - syy)) ** 2 + sxy ** 2)
    lambda_max, lambda_min = half_trace + spread, np.maximum(half_trace - spread, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        flatness = np.sqrt(lambda_min / lambda_max)
    is_line = (count >= 3) & (lambda_max > 0) & (flatness <= config.max_line_flatness)
    # v = a + b u + c u^2 in the tangent frame (u along, v across); c only with 5+ points
    u = np.einsum("mkd,md->mk", neighbours - mean[:, None, :], tangent)
    v = np.einsum("mkd,md->mk", neighbours - mean[:, None, :], normal)
    u_here = np.einsum("md,md->m", map_points - mean, tangent)
    degree = 2 if config.smooth_map_surface else 1
    basis = np.stack([np.ones_like(u), u, u * u], axis=-1)[..., : degree + 1]  # (M, k, d)
    basis_here = np.stack([np.ones_like(u_here), u_here, u_here ** 2], axis=-1)[:, : degree + 1]
    weighted_basis = basis * weight[..., None]
    normal_matrix = weighted_basis.transpose(0, 2, 1) @ basis
    normal_matrix += np.eye(degree + 1) * 1e-12
    if degree == 2:  # no curvature from fewer than 5 points
        normal_matrix[:, 2, 2] += np.where(count >= 5, 0.0, 1e6)
    inverse = np.linalg.inv(normal_matrix)
    coefficients = (inverse @ (weighted_basis * v[..., None]).sum(axis=1)[..., None])[..., 0]
    fit = (basis @ coefficients[..., None])[..., 0]
    scatter = ((v - fit) ** 2 * weight).sum(axis=1) / np.maximum(count - (degree + 1), 1)
    if config.smooth_map_surface:
        v_here = np.einsum("mi,mi->m", basis_here, coefficients)
        slope = coefficients[:, 1] + 2.0 * coefficients[:, 2] * u_here
        point = mean + u_here[:, None] * tangent + v_here[:, None] * normal
        leverage = (weighted_basis @ (inverse @ basis_here[..., None]))[..., 0]
    else:  # the map point itself, with the PCA normal
        slope = np.zeros(len(map_points))
        point = map_points.copy()
        leverage = (index == np.arange(len(map_points))[:, None]) & near
        leverage = leverage / np.maximum(leverage.sum(axis=1, keepdims=True), 1)
    surface_normal = normal - slope[:, None] * tangent
    surface_normal /= np.linalg.norm(surface_normal, axis=1, keepdims=True)
    # variance of the slope at the map point from the neighbours' scatter about the fit
    slope_basis = np.stack([np.zeros_like(u_here), np.ones_like(u_here), 2.0 * u_here], axis=-1)[:, : degree + 1]
    normal_variance = scatter * ((inverse @ slope_basis[..., None])[..., 0] * slope_basis).sum(axis=1)
    # a corner or a blob leaves more scatter about the fitted curve than the map's noise explains
    misfit2 = (config.max_surface_misfit_sigmas * config.map_surface_stddev) ** 2 + config.max_surface_misfit_m ** 2
    is_line &= scatter <= misfit2
    normal_variance = np.where(is_line, normal_variance, 0.0)
    return _MapSurface(point=point, normal=surface_normal, is_line=is_line, normal_variance=normal_variance,
                       neighbours=index, leverage=leverage * weight)


def _error_groups(map_points: np.ndarray, cell_m: float) -> np.ndarray:
    """Id of the cell whose map points share one surface error (each point its own when cell is 0)."""
    if cell_m <= 0:
        return np.arange(len(map_points))
    keys = np.floor(map_points / cell_m).astype(np.int64)
    _, group = np.unique(keys, axis=0, return_inverse=True)
    return group.reshape(-1)


def _voxel_down_sample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """The first point in each voxel."""
    keys = np.floor(points / voxel_m).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


def _voxel_map(points_xy: np.ndarray, voxel_size: float, config: RegistrationConfig) -> VoxelHashMap:
    voxel_map = VoxelHashMap(voxel_size=voxel_size, max_distance=1e9,
                             max_points_per_voxel=config.max_points_per_voxel)
    voxel_map.add_points(np.column_stack([points_xy, np.zeros(len(points_xy))]))
    return voxel_map
