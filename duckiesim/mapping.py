"""Occupancy mapping from laser scans at known poses (log-odds, inverse sensor model), and map
quality against the true geometry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from duckiesim.errors import ConfigError
from duckiesim.localization.global_search import GlobalSearchConfig
from duckiesim.maps import FREE, OCCUPIED, UNKNOWN, OccupancyGrid


@dataclass(frozen=True)
class FrontEndConfig:
    """The scan-matching front end of ``duckiesim map`` (duckiesim/slam.py)."""

    voxel_size_m: float = 0.05
    max_points_per_voxel: int = 4
    max_correspondence_m: float = 0.25
    kernel_m2: float = 0.002
    max_iterations: int = 30  # from the odometry's guess it converges in a few
    convergence: float = 1e-4
    min_points: int = 30
    scan_voxel_m: float = 0.02  # registration uses one point per voxel of this size (dense near)
    keyframe_distance_m: float = 0.1  # add a scan to the map after this much motion ...
    keyframe_angle_rad: float = 0.1  # ... or this much rotation
    min_relative_information: float = 0.05  # a direction with less (vs the best) keeps odometry
    # normals from the returns within this angle either side (in angle, not beams: 8 beams of a
    # 720-beam 180-degree laser, 2 of a 1-degree SICK)
    normal_window_deg: float = 2.0
    normal_baseline_m: tuple[float, float] = (0.08, 0.5)  # ... if this far apart: one surface
    # before registering, the scan is turned to the yaw within this of the odometry's (steps of
    # the step) where it best overlays the local map, its points scored within 3 sigma of the
    # map's (0: no search; a wheel odometry 2-7 deg off between two scans needs it)
    yaw_search_deg: float = 6.0
    yaw_search_step_deg: float = 0.5
    yaw_search_sigma_m: float = 0.05
    # a Gaussian prior on the turn, about the odometry's yaw: this wide, or twice the odometry's
    # recent yaw error per scan if wider
    yaw_search_prior_deg: float = 6.0
    # the scans are registered against the last this many keyframes (0: all; a log's default is 40,
    # see logmap.LOG_LOCAL_MAP_KEYFRAMES)
    local_map_keyframes: int = 0
    # what one keyframe-to-keyframe edge of the pose graph is worth: along the directions the scan
    # fixes, and along those only the odometry does (a corridor's axis)
    # (per edge, a keyframe apart: 0.1 m or 0.1 rad; on the whole Intel log these gave relations of
    # 0.0286 m and 0.48 deg, against 0.0347 m and 0.51 deg with 0.5 deg, 0.1 m and 3 deg)
    edge_sigma_m: float = 0.02
    edge_sigma_deg: float = 0.3
    odometry_sigma_m: float = 0.03
    odometry_sigma_deg: float = 1.0

    def __post_init__(self):
        for name, low, high in (("max_points_per_voxel", 1, 10_000), ("max_iterations", 1, 10_000),
                                ("min_points", 1, 10**6), ("local_map_keyframes", 0, 100_000)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise ConfigError(f"mapping.front_end.{name} must be an integer in [{low}, {high:,}], not {value!r}")
        for name in ("voxel_size_m", "max_correspondence_m", "kernel_m2", "convergence", "scan_voxel_m",
                     "keyframe_distance_m", "keyframe_angle_rad", "min_relative_information", "normal_window_deg",
                     "edge_sigma_m", "edge_sigma_deg", "odometry_sigma_m", "odometry_sigma_deg",
                     "yaw_search_step_deg", "yaw_search_sigma_m", "yaw_search_prior_deg", *(
                         f"normal_baseline_m[{i}]" for i in range(2))):
            value = self.normal_baseline_m[int(name[-2])] if name.startswith("normal_baseline") else getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
                raise ConfigError(f"mapping.front_end.{name} must be a positive number, not {value!r}")
        if (isinstance(self.yaw_search_deg, bool) or not isinstance(self.yaw_search_deg, (int, float))
                or not 0 <= self.yaw_search_deg <= 45):
            raise ConfigError(f"mapping.front_end.yaw_search_deg must be in [0, 45], not {self.yaw_search_deg!r}")
        if self.yaw_search_deg / self.yaw_search_step_deg > 500:
            raise ConfigError(f"mapping.front_end.yaw_search_deg / yaw_search_step_deg: at most 1,001 yaws are tried "
                              f"per scan, not {2 * int(self.yaw_search_deg / self.yaw_search_step_deg) + 1:,}")
        if not self.normal_baseline_m[0] < self.normal_baseline_m[1]:
            raise ConfigError("mapping.front_end.normal_baseline_m must be (shortest, longest) with shortest < longest")



@dataclass(frozen=True)
class BackEndConfig:
    """The pose-graph back end of ``duckiesim map`` (``mapping.back_end``; graphslam.py says how
    each knob is used)."""

    enabled: bool = True
    submap_nodes: int = 20  # consecutive nodes per submap
    submap_resolution_m: float = 0.05
    submap_range_m: float = 10.0  # returns beyond this do not go into a submap's grid
    min_separation_nodes: int = 60  # a submap that ended this many nodes ago can close a loop
    closure_every_nodes: int = 2  # loop closure is tried on every this many nodes
    search_radius_m: float = 4.0  # candidate submaps have a node this close to the current estimate
    max_candidates: int = 2  # submaps searched per try, nearest first
    min_score: float = 0.5  # global search score of the best hypothesis
    min_inlier_share: float = 0.6
    ambiguity_margin: float = 0.1  # the best must lead every other place in the submap by this
    # the match must lie this close to where the graph puts the node, plus the drift allowed per
    # metre driven since the last accepted closure (the front end's drift; 1-3% on Intel), at most
    # the max ...
    gate_m: float = 0.5
    gate_per_m: float = 0.1
    max_gate_m: float = 5.0
    gate_deg: float = 10.0  # ... and turned by at most this, plus so much per metre, at most the max
    gate_deg_per_m: float = 1.0
    max_gate_deg: float = 45.0
    # a match that moves the node more than this is added only once a second one confirms it ...
    confirm_free_m: float = 0.15
    confirm_free_deg: float = 3.0
    confirm_window_nodes: int = 40  # ... found within this many nodes ...
    confirm_m: float = 0.1  # ... that puts the two nodes this close to the front end's relative pose
    confirm_deg: float = 2.0
    submap_cooldown_nodes: int = 10  # after a closure into a submap, it is searched again this many nodes later
    closure_sigma_m: float = 0.05  # a closure edge's stated precision in x, y ...
    closure_sigma_deg: float = 1.0  # ... and yaw
    cauchy_scale: float = 3.0  # whitened residual at which a closure counts half
    outlier_chi2: float = 60.0  # closures beyond this after optimization are switched off
    optimize_every: int = 4  # closures between optimizations ...
    optimize_innovation_m: float = 0.1  # ... unless one moves the estimate by this much
    global_search: GlobalSearchConfig = field(default_factory=lambda: GlobalSearchConfig(max_hypotheses=5))

    def __post_init__(self):
        for name, low, high in (("submap_nodes", 2, 100_000), ("min_separation_nodes", 1, 10**7),
                                ("closure_every_nodes", 1, 10**7), ("max_candidates", 1, 1000),
                                ("optimize_every", 1, 10**6), ("submap_cooldown_nodes", 0, 10**7),
                                ("confirm_window_nodes", 1, 10**7)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise ConfigError(f"mapping.back_end.{name} must be an integer in [{low}, {high:,}], not {value!r}")
        for name in ("submap_resolution_m", "submap_range_m", "search_radius_m", "gate_m", "gate_deg", "gate_per_m",
                     "max_gate_m", "gate_deg_per_m", "max_gate_deg",
                     "closure_sigma_m", "closure_sigma_deg", "cauchy_scale", "confirm_free_m", "confirm_free_deg",
                     "confirm_m", "confirm_deg", "outlier_chi2", "optimize_innovation_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
                raise ConfigError(f"mapping.back_end.{name} must be a positive number, not {value!r}")
        for name in ("min_score", "min_inlier_share", "ambiguity_margin"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 1:
                raise ConfigError(f"mapping.back_end.{name} must be in [0, 1], not {value!r}")
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"mapping.back_end.enabled must be true or false, not {self.enabled!r}")


@dataclass(frozen=True)
class MappingConfig:
    """``duckiesim map``: the grid, which scans and returns it takes, and the front end."""

    resolution: float = 0.02  # m: at 0.05 a wall's sub-cell offset (14 mm rms) dominates every other error
    poses: str = "slam"  # "slam" (the front end) | "truth" (a reference map)
    scan_stride: int = 4  # use every this many scans (10 Hz at the default 40 Hz laser)
    max_mapping_range: float = 12.0  # like gmapping's maxUrange: farther returns only clear
    shadow_min_angle_deg: float = 10.0  # grazing returns are left out of the grid
    beam_stride: int = 1  # the front end registers every this many beams (halving lost 0.5 deg of yaw)
    front_end: FrontEndConfig = field(default_factory=FrontEndConfig)
    back_end: BackEndConfig = field(default_factory=BackEndConfig)

    def __post_init__(self):
        if self.poses not in ("slam", "truth"):
            raise ConfigError(f"mapping.poses must be slam or truth, not {self.poses!r}")
        for name in ("resolution", "max_mapping_range"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"mapping.{name} must be a positive number, not {value!r}")
        if not (math.isfinite(self.shadow_min_angle_deg) and 0 <= self.shadow_min_angle_deg < 90):
            raise ConfigError(f"mapping.shadow_min_angle_deg must be in [0, 90), not {self.shadow_min_angle_deg!r}")
        for name in ("scan_stride", "beam_stride"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 1_000_000:
                raise ConfigError(f"mapping.{name} must be an integer in [1, 1,000,000], not {value!r}")
        if self.resolution > 1.0:
            raise ConfigError(f"mapping.resolution must be at most 1 m, not {self.resolution!r}")



def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


class OccupancyMapper:
    """Log-odds occupancy grid over fixed bounds (x_min, y_min, x_max, y_max) in ``map``.

    Per beam: every cell it passes through before its return (exact traversal) is observed
    free, the cell of the return occupied. Beams with no return (+inf or >= range_max) clear up
    to ``clearing_range`` (default: range_max) and mark nothing; NaN and below-range_min (-inf)
    beams are skipped. Within one scan each cell gets at most one update (as OctoMap does), and
    a cell that is any beam's return is not also cleared by that scan. Increments default to
    OctoMap's (hit p 0.7, miss p 0.4): one hit marks a cell occupied, four scans through it free.
    Cells that an obstacle only grazes tend to be cleared over many scans; a smaller |l_free|
    keeps more of them (see ``maps.grid_to_points``).
    All beams of a scan are processed at once: ~1.3 ms for 720 beams of ~5 m at 0.05 m cells.
    """

    def __init__(self, resolution: float, bounds, *, l_occ: float = 0.85, l_free: float = -0.4,
                 l_min: float = -2.0, l_max: float = 3.5, clearing_range: float | None = None):
        if not resolution > 0:
            raise ValueError(f"resolution must be > 0, got {resolution}")
        if not (l_occ > 0 > l_free and l_min < 0 < l_max):
            raise ValueError("need l_occ > 0 > l_free and l_min < 0 < l_max")
        self.resolution = float(resolution)
        self.x_min, self.y_min, x_max, y_max = (float(v) for v in bounds)
        self.width = max(1, int(math.ceil((x_max - self.x_min) / resolution - 1e-9)))
        self.height = max(1, int(math.ceil((y_max - self.y_min) / resolution - 1e-9)))
        self.l_occ, self.l_free, self.l_min, self.l_max = l_occ, l_free, l_min, l_max
        self.clearing_range = clearing_range
        self.log_odds = np.zeros((self.height, self.width), dtype=np.float32)
        self._ramp = np.zeros(0)  # 0, 1, 2, ... reused by every scan

    def integrate(self, map_T_laser, ranges, angles, range_max: float,
                  range_min: float = 0.0) -> None:
        """Add one scan taken at ``map_T_laser`` (x, y, yaw)."""
        ranges = np.asarray(ranges, dtype=np.float64)
        angles = np.asarray(angles, dtype=np.float64)
        x, y, yaw = (float(v) for v in map_T_laser)
        # 1. Classify beams: returns, no-return (clearing only), skipped.
        valid = ~np.isnan(ranges) & (ranges >= range_min)
        returned = valid & (ranges < range_max)
        clear_to = range_max if self.clearing_range is None else min(self.clearing_range, range_max)
        length = np.where(returned, ranges, clear_to)[valid] / self.resolution  # in cells
        theta = yaw + angles[valid]
        du, dv = np.cos(theta), np.sin(theta)
        u0, v0 = (x - self.x_min) / self.resolution, (y - self.y_min) / self.resolution

        # 2. Return cells (returns outside the bounds are dropped).
        # The end point is nudged along the beam so that a return exactly on a cell boundary
        # lands in the cell behind the surface, not in the free cell before it.
        hit_beams = returned[valid]
        reach = length[hit_beams] + 1e-6
        hit_u = np.floor(u0 + reach * du[hit_beams]).astype(np.int64)
        hit_v = np.floor(v0 + reach * dv[hit_beams]).astype(np.int64)
        inside = (hit_u >= 0) & (hit_u < self.width) & (hit_v >= 0) & (hit_v < self.height)
        hit_cells = hit_v[inside] * self.width + hit_u[inside]

        # 3. Cells each beam crosses, exactly: the cell where it enters the grid box, plus the
        # cell entered at each crossing of a vertical and of a horizontal grid line.
        t_in, t_out = self._clip_to_box(u0, v0, du, dv, length)
        inside = t_out > t_in
        # Clipped to the box so that float rounding at its edges cannot index outside it.
        u_in = np.clip(u0 + t_in[inside] * du[inside], 0.0, self.width)
        v_in = np.clip(v0 + t_in[inside] * dv[inside], 0.0, self.height)
        u_out = np.clip(u0 + t_out[inside] * du[inside], 0.0, self.width)
        v_out = np.clip(v0 + t_out[inside] * dv[inside], 0.0, self.height)
        start_cells = (np.minimum(v_in.astype(np.intp), self.height - 1) * self.width
                       + np.minimum(u_in.astype(np.intp), self.width - 1))
        free_cells = np.concatenate([
            start_cells,
            self._crossed_cells(u_in, u_out, v_in, v_out, 1, self.width, self.height),
            self._crossed_cells(v_in, v_out, u_in, u_out, self.width, 1, self.width)])

        # 4. Update. Fancy assignment with repeated indices writes each cell once: one update per
        # cell per scan however many samples or beams fell in it. Return cells are then set from
        # their value before this scan, so a beam passing through another's return cell (or its
        # own) does not clear it.
        cells = self.log_odds.reshape(-1)
        before = cells[hit_cells]
        cells[free_cells] = np.maximum(cells[free_cells] + np.float32(self.l_free), self.l_min)
        cells[hit_cells] = np.minimum(before + np.float32(self.l_occ), self.l_max)

    def _crossed_cells(self, a_in, a_out, b_in, b_out, a_stride, b_stride, b_size):
        """Linear indices of the cells entered where each beam crosses an integer line of
        coordinate a (u: vertical lines, v: horizontal ones) strictly between a_in and a_out; all
        beams flattened into one array. Order along a beam does not matter to the update."""
        # Forward, lines a_in < j < a_out; backward, a_out < j <= a_in (a beam starting on a line
        # and going backward enters the cell below it at once; one ending on a line does not).
        forward = a_out > a_in
        first = np.where(forward, np.floor(a_in), np.floor(a_out)) + 1.0
        last = np.where(forward, np.ceil(a_out) - 1.0, np.floor(a_in))
        counts = np.maximum(last - first + 1.0, 0.0).astype(np.intp)
        total = int(counts.sum())
        if self._ramp.size < total:
            self._ramp = np.arange(max(total, 2 * self._ramp.size), dtype=np.float64)
        ramp = self._ramp[:total]
        with np.errstate(divide="ignore", invalid="ignore"):
            slope = np.where(counts > 0, (b_out - b_in) / (a_out - a_in), 0.0)
        # Crossing number i of the flat array is line j = ramp[i] + base of its beam; the cell it
        # enters has a index j going forward, j - 1 going backward, and b index that of b a hair
        # further along the beam (which only matters where the crossing is a grid corner).
        offset = np.cumsum(counts) - counts
        entered = (ramp + np.repeat(first - offset - ~forward, counts)).astype(np.intp)
        # b = b_in + (j - a_in) slope, with j - a_in formed first: exact where a beam starts on
        # a grid line, so that a start on a corner picks its cell by direction, not by rounding.
        nudge = 1e-9 * np.sign(b_out - b_in)
        b = ((ramp + np.repeat((first - a_in) - offset, counts)) * np.repeat(slope, counts)
             + np.repeat(b_in + nudge, counts))
        b_cell = b.astype(np.intp)  # b >= 0 up to rounding: truncation is floor
        np.clip(b_cell, 0, b_size - 1, out=b_cell)  # b is in [0, b_size] up to rounding
        entered *= a_stride
        b_cell *= b_stride
        entered += b_cell
        return entered

    def _clip_to_box(self, u0, v0, du, dv, length):
        """Per beam, the [t_in, t_out) part of [0, length) inside the grid box (in cells)."""
        t_in = np.zeros_like(length)
        t_out = length.copy()
        with np.errstate(divide="ignore", invalid="ignore"):
            for start, direction, size in ((u0, du, self.width), (v0, dv, self.height)):
                lo, hi = (0.0 - start) / direction, (size - start) / direction
                near, far = np.minimum(lo, hi), np.maximum(lo, hi)
                parallel = direction == 0
                inside = 0.0 <= start < size
                near = np.where(parallel, -np.inf if inside else np.inf, near)
                far = np.where(parallel, np.inf if inside else -np.inf, far)
                t_in = np.maximum(t_in, near)
                t_out = np.minimum(t_out, far)
        return t_in, np.minimum(t_out, length)

    def probability(self) -> np.ndarray:
        """(H, W) occupancy probability, 0.5 where never observed."""
        return 1.0 / (1.0 + np.exp(-self.log_odds.astype(np.float64)))

    def to_grid(self, occupied_above: float = 0.65, free_below: float = 0.196) -> OccupancyGrid:
        """Trinary grid: 100 where p > occupied_above, 0 where p < free_below, else -1."""
        occupancy = np.where(self.log_odds > _logit(occupied_above), OCCUPIED,
                             np.where(self.log_odds < _logit(free_below), FREE, UNKNOWN))
        return OccupancyGrid(occupancy=occupancy.astype(np.int8), resolution=self.resolution,
                             origin=(self.x_min, self.y_min, 0.0))


def map_quality(grid: OccupancyGrid, true_surface_points, seen_surface_points=None, *,
                tolerance_m: float | None = None) -> dict:
    """How well a grid's occupied cells match the true obstacle surfaces.

    ``true_surface_points`` (M, 2): the true outlines sampled densely (a few mm apart;
    ``maps.sample_surface_points``). ``seen_surface_points`` (K, 2): those of them the path could
    see (default: all). Tolerance, default resolution * (1 + sqrt(2)/2): a true surface point
    inside an occupied cell is within res * sqrt(2)/2 of its centre; one more cell is allowed.
    Returns the share of occupied cells whose centre is within tolerance of the true surface
    (``occupied_on_surface``, a precision) and the share of seen surface points that have an
    occupied cell centre within tolerance (``surface_covered``, a recall), with the counts.
    """
    tolerance = tolerance_m if tolerance_m is not None else grid.resolution * (1 + math.sqrt(2) / 2)
    truth = np.asarray(true_surface_points, dtype=float).reshape(-1, 2)
    seen = truth if seen_surface_points is None else np.reshape(seen_surface_points, (-1, 2))
    rows, cols = np.nonzero(grid.occupied)
    centres = grid.cell_to_world(rows, cols)
    on_surface = covered = float("nan")
    if len(centres) and len(truth):
        distance, _ = cKDTree(truth).query(centres, distance_upper_bound=tolerance)
        on_surface = float(np.mean(distance <= tolerance))
    if len(seen):
        covered = 0.0
        if len(centres):
            distance, _ = cKDTree(centres).query(seen, distance_upper_bound=tolerance)
            covered = float(np.mean(distance <= tolerance))
    return {
        "occupied_on_surface": on_surface,
        "surface_covered": covered,
        "occupied_cells": int(len(centres)),
        "surface_points": int(len(seen)),
        "tolerance_m": tolerance,
    }
