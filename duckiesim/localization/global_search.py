"""Global localization from one laser scan and no prior: where in the map could this scan be?

``GlobalSearch(grid, config)`` precomputes, once per map:
- a signed distance field of the map's surfaces at the grid's resolution (the faces between free
  and other cells are its zero level; negative inside occupied and unknown cells), used for the
  fine refinement and the final score;
- a coarse likelihood field, exp(-d^2 / 2 sigma^2) of that distance sampled on a coarser grid, and
  a pyramid of max-pooled copies of it: level h holds, at each cell, the maximum over the
  2^h x 2^h cells above and to the right of it (Cartographer's precomputation grids, after Olson's
  multi-resolution correlative matching). A scan's mean over level h at the cells its points fall
  in is an upper bound of its mean over level 0 at every position of that 2^h x 2^h block;
- the candidate positions: free cells at least ``min_clearance_m`` from every occupied or unknown
  cell.

``search(points_laser)`` then
1. subsamples the scan (``coarse_points`` points spread evenly along it, ranges up to
   ``coarse_max_range_m``);
2. runs a vectorized branch and bound over (yaw, x, y): every yaw on a ``yaw_step_deg`` circle, all
   blocks of 2^levels cells at the top; level by level, every node whose bound is within
   ``keep_margin`` of the best leaf found so far (beam searches from the best nodes of each level
   find good leaves early) is split into its four children, down to single coarse cells;
3. suppresses non-maxima among the coarse leaves (``nms_distance_m`` / ``nms_yaw_deg``) and refines
   the best ``refine_candidates`` places, each from its ``refine_starts`` best leaves, with robust
   Gauss-Newton on the distance field (all starts at once), to a few millimetres;
4. scores each refined pose on ``refine_points`` scan points: ``fit``, their mean likelihood
   exp(-d^2 / 2 score_sigma^2), times 1 - ``through_share``, the share of ``through_beams`` beams
   that pass through an occupied cell on their way (negative information: a scan from another
   place fits walls here and there, but its beams cross walls); suppresses non-maxima again and
   returns the distinct hypotheses, best first.

``ambiguous(hypotheses, margin)`` tells whether the best is not clearly better than the runner-up:
in a symmetric room, or rooms that look alike, several hypotheses come back with nearly equal
scores, and the caller should not trust the first one alone.

All poses are ``map_T_laser``: the scan's points are in the laser frame. This is numerical core:
numpy and scipy only.

Limits: candidate positions need ``min_clearance_m`` of free space around the laser; points beyond
``coarse_max_range_m`` only take part in the refinement and the score; yaw is searched in
``yaw_step_deg`` steps, which the coarse likelihood's width must cover (points up to ~6 m away
move 8 cm for 0.75 deg); a scan that sees one straight wall, or a corridor, fits many places
equally: they come back as ambiguous, and the true one need not be among ``max_hypotheses``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from duckiesim import se2
from duckiesim.errors import ConfigError
from duckiesim.maps import OccupancyGrid


@dataclass(frozen=True)
class GlobalSearchConfig:
    # coarse stage: branch and bound on a likelihood grid
    coarse_resolution_m: float = 0.05  # cell of the coarse grid (positions and point lookups)
    coarse_sigma_m: float = 0.08  # likelihood width there (covers the yaw and cell quantization)
    yaw_step_deg: float = 1.5  # yaws searched: the full circle in this step
    levels: int = 5  # pyramid levels above the coarse grid: top blocks are 2^levels cells wide
    min_clearance_m: float = 0.2  # candidate laser positions: this far from occupied/unknown cells
    coarse_points: int = 128  # scan points used by the coarse stage, spread along the scan
    coarse_max_range_m: float = 12.0  # ... of at most this range
    beam_width: int = 64  # beam searches that give the branch and bound its lower bounds
    keep_margin: float = 0.2  # keep coarse leaves scoring within this of the best one
    min_coarse_score: float = 0.1  # and never below this
    max_frontier: int = 60_000  # at most this many nodes per level (best bounds first)
    # fine stage: robust Gauss-Newton on the distance field, then the score
    refine_candidates: int = 12  # distinct places (coarse leaves after suppression) refined
    refine_starts: int = 3  # ... each from its best this many leaves
    refine_points: int = 360  # scan points used by the refinement and the score
    refine_iterations: int = 12
    refine_kernel_m: tuple[float, ...] = (0.15, 0.08, 0.04, 0.03)  # Cauchy scale, annealed
    score_sigma_m: float = 0.05  # fit = mean of exp(-d^2 / (2 sigma^2)) over the points
    through_beams: int = 180  # beams checked for passing through occupied cells (0: no check)
    through_margin_m: float = 0.1  # ... before their last this many metres
    inlier_gate_m: float = 0.05  # inlier_share: points within this of a surface
    # hypotheses
    nms_distance_m: float = 0.5  # hypotheses closer than this ...
    nms_yaw_deg: float = 15.0  # ... and this are one
    max_hypotheses: int = 5
    ambiguity_margin: float = 0.05  # ambiguous: runner-up score >= best - this

    def __post_init__(self):
        positive = ("coarse_resolution_m", "coarse_sigma_m", "yaw_step_deg", "coarse_max_range_m",
                    "score_sigma_m", "inlier_gate_m", "nms_distance_m", "nms_yaw_deg")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"localization.global_search.{name} must be > 0, got {value}")
        for name in ("levels", "coarse_points", "beam_width", "max_frontier", "refine_candidates",
                     "refine_starts", "refine_points", "max_hypotheses"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"localization.global_search.{name} must be >= 1")
        for name, high in (("levels", 16), ("coarse_points", 100_000), ("beam_width", 100_000),
                           ("max_frontier", 10_000_000), ("refine_candidates", 10_000), ("refine_starts", 10_000),
                           ("refine_points", 100_000), ("max_hypotheses", 10_000), ("refine_iterations", 10_000),
                           ("through_beams", 100_000)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value > high:
                raise ConfigError(f"localization.global_search.{name} must be an integer of at most {high:,}, "
                                  f"not {value!r}")
        for name in ("min_clearance_m", "keep_margin", "min_coarse_score", "through_margin_m", "ambiguity_margin"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ConfigError(f"localization.global_search.{name} must be a finite number, not {value!r}")
        if not 0.005 <= self.coarse_resolution_m <= 10.0:
            raise ConfigError(f"localization.global_search.coarse_resolution_m must be in [0.005, 10] m, "
                              f"not {self.coarse_resolution_m!r}")
        if not 0.1 <= self.yaw_step_deg <= 90.0:
            raise ConfigError(f"localization.global_search.yaw_step_deg must be in [0.1, 90], not {self.yaw_step_deg!r}")
        if self.through_beams < 0:
            raise ConfigError("localization.global_search.through_beams must be >= 0")
        if any(not (isinstance(k, (int, float)) and math.isfinite(k)) for k in self.refine_kernel_m):
            raise ConfigError("localization.global_search.refine_kernel_m must be finite numbers")
        if self.refine_iterations < 0 or self.min_clearance_m < 0 or self.keep_margin < 0:
            raise ConfigError("refine_iterations, min_clearance_m and keep_margin must be >= 0")
        if not self.refine_kernel_m or min(self.refine_kernel_m) <= 0:
            raise ConfigError("refine_kernel_m must be a non-empty tuple of positive scales")


@dataclass(frozen=True, eq=False)
class Hypothesis:
    """One place the scan fits: ``map_T_laser`` with its score in [0, 1]."""

    map_T_laser: np.ndarray  # (3,)
    score: float  # fit * (1 - through_share): what hypotheses are ranked by
    fit: float  # mean likelihood of the scan's points, exp(-d^2 / 2 score_sigma^2)
    through_share: float  # share of the checked beams that pass through an occupied cell
    inlier_share: float  # share of the points within inlier_gate_m of a map surface
    rms_inlier_m: float  # RMS distance to the surface of those inliers
    coarse_score: float  # the branch and bound's score of the coarse cell it came from


@dataclass(frozen=True, eq=False)
class SearchResult:
    hypotheses: list[Hypothesis]
    ambiguous: bool
    stats: dict = field(default_factory=dict)  # node counts per level, timings


def ambiguous(hypotheses, margin: float = GlobalSearchConfig.ambiguity_margin) -> bool:
    """True if the runner-up scores within ``margin`` of the best (hypotheses best first)."""
    return len(hypotheses) >= 2 and hypotheses[1].score >= hypotheses[0].score - margin


class GlobalSearch:
    """Per-map precomputation (once) and the per-scan ``search``."""

    def __init__(self, grid: OccupancyGrid, config: GlobalSearchConfig = GlobalSearchConfig()):
        self.grid, self.config = grid, config
        self._grid_T_map = se2.inverse(grid.origin)
        res = grid.resolution
        occupied = grid.occupied
        if not occupied.any():
            raise ConfigError("global search needs a map with occupied cells")

        # Signed distance to the surfaces (m): faces between free and other cells are at 0, and
        # unknown cells count as inside (else the back face of a wall would attract points too).
        free = grid.free
        outside = ndimage.distance_transform_edt(free)
        inside = ndimage.distance_transform_edt(~free)
        sdf = np.where(free, outside - 0.5, -(inside - 0.5)) * res
        far = float(np.max(np.abs(sdf))) + 1.0  # beyond the grid: far from everything
        self._sdf = np.pad(sdf, 1, constant_values=far).astype(np.float64)
        self._far = far

        # Candidate laser positions (fine cells), as in maps.free_spot: conservative clearance.
        padded_free = np.pad(grid.free, 1, constant_values=False)
        clearance = ndimage.distance_transform_edt(padded_free)[1:-1, 1:-1] * res
        clearance = np.where(grid.free, clearance - res / math.sqrt(2.0), -np.inf)
        fine_candidates = clearance >= config.min_clearance_m
        self.num_candidate_cells = int(fine_candidates.sum())

        # Coarse grid: cell (i, j) spans [j, j+1) x [i, i+1) * cres in the grid frame.
        cres = config.coarse_resolution_m
        self._cres = cres
        hb = int(math.ceil(grid.height * res / cres))
        wb = int(math.ceil(grid.width * res / cres))
        centres_v = (np.arange(hb) + 0.5) * cres
        centres_u = (np.arange(wb) + 0.5) * cres
        fine_r = np.clip(np.floor(centres_v / res).astype(np.int64), 0, grid.height - 1)
        fine_c = np.clip(np.floor(centres_u / res).astype(np.int64), 0, grid.width - 1)
        coarse_d = np.abs(sdf[np.ix_(fine_r, fine_c)])
        likelihood = np.exp(-0.5 * (coarse_d / config.coarse_sigma_m) ** 2)
        coarse_candidates = np.zeros((hb, wb), dtype=bool)
        rows, cols = np.nonzero(fine_candidates)
        coarse_candidates[np.minimum((rows + 0.5) * res // cres, hb - 1).astype(np.int64),
                          np.minimum((cols + 0.5) * res // cres, wb - 1).astype(np.int64)] = True

        # Padding: a point up to coarse_max_range_m from any cell of the grid stays in the array.
        diagonal = math.hypot(hb, wb) * cres
        self._max_range = min(config.coarse_max_range_m, diagonal)
        pad = int(math.ceil(self._max_range / cres)) + 2
        block = 2 ** config.levels
        hp, wp = hb + 2 * pad + block, wb + 2 * pad + block
        self._pad, self._wp, self._hb, self._wb = pad, wp, hb, wb
        # Likelihood in 1/255 steps: uint8 lookups are cache friendly (sums of <= 257 fit uint16).
        level = np.zeros((hp, wp), dtype=np.uint8)
        level[pad:pad + hb, pad:pad + wb] = np.rint(likelihood * 255.0).astype(np.uint8)
        mask = np.zeros((hp, wp), dtype=bool)
        mask[pad:pad + hb, pad:pad + wb] = coarse_candidates
        self._likelihood_levels, self._candidate_levels = [level.ravel()], [mask.ravel()]
        for h in range(1, config.levels + 1):
            step = 2 ** (h - 1)  # level h = max of level h-1 over a 2x2 block of step cells
            level, mask = _max_pool(level, step), _max_pool(mask, step)
            self._likelihood_levels.append(level.ravel())
            self._candidate_levels.append(mask.ravel())

        # Roots: top-level blocks that hold at least one candidate.
        r0 = np.arange(0, hb, block)
        c0 = np.arange(0, wb, block)
        flat = ((r0[:, None] + pad) * wp + (c0[None, :] + pad)).ravel()
        self._roots = flat[self._candidate_levels[-1][flat]].astype(np.int64)
        n_yaw = int(round(360.0 / config.yaw_step_deg))
        self._yaws = np.arange(n_yaw) * (2.0 * math.pi / n_yaw)

    # --- the search ---------------------------------------------------------------------------

    def search(self, points_laser, max_hypotheses: int | None = None) -> list[Hypothesis]:
        """Distinct hypotheses of ``map_T_laser``, best first.

        ``points_laser``: (N, 2) scan points in the laser frame, in beam order (the subsamples are
        spread along the scan by arc length). Empty if fewer than 3 points lie within
        ``coarse_max_range_m``, or nothing scores ``min_coarse_score``.
        """
        return self.search_detailed(points_laser, max_hypotheses).hypotheses

    def search_detailed(self, points_laser, max_hypotheses: int | None = None, window=None) -> SearchResult:
        """``window`` (map_T_laser guess, radius m, yaw half-width rad): only laser positions within
        the radius of the guess's and yaws within the half-width of its yaw are searched (a loop
        closure's gate); None: everywhere."""
        config = self.config
        max_hypotheses = config.max_hypotheses if max_hypotheses is None else int(max_hypotheses)
        start = time.perf_counter()
        points = np.asarray(points_laser, dtype=float).reshape(-1, 2)
        points = points[np.all(np.isfinite(points), axis=1)]
        stats: dict = {"num_points": len(points)}
        if len(points) < 3 or len(self._roots) == 0:
            return SearchResult([], False, stats)
        ranges = np.hypot(points[:, 0], points[:, 1])
        near = points[ranges <= self._max_range]  # farther points would leave the padding
        if len(near) < 3:
            return SearchResult([], False, stats)
        coarse = _spread_along(near, config.coarse_points)
        fine = _spread_along(points, config.refine_points)

        roots, yaws = self._roots, np.arange(len(self._yaws))
        if window is not None:
            roots, yaws = self._window(*window)
            if len(roots) == 0 or len(yaws) == 0:
                return SearchResult([], False, stats)
        leaves, leaf_scores = self._branch_and_bound(coarse, stats, roots, yaws)
        stats["t_coarse_s"] = time.perf_counter() - start
        if len(leaves) == 0:
            return SearchResult([], False, stats)
        poses = self._leaf_poses(leaves)
        # Gauss-Newton has local minima a few centimetres off (points drawn to the far side of
        # a thin wall, or around a corner): start it from the best few leaves of each place.
        starts = _non_maximum_suppression(poses, leaf_scores, config.nms_distance_m,
                                          math.radians(config.nms_yaw_deg),
                                          config.refine_candidates, config.refine_starts)
        poses, coarse_scores = poses[starts], leaf_scores[starts]
        refined = self._refine(poses, fine)
        fit, inlier_share, rms = self._fit(refined, fine)
        # starts that converged to the same pose need one through-the-wall check
        unique = _non_maximum_suppression(refined, fit, 0.02, math.radians(0.5), len(refined))
        refined, coarse_scores = refined[unique], coarse_scores[unique]
        fit, inlier_share, rms = fit[unique], inlier_share[unique], rms[unique]
        through = self._through_share(refined, fine)
        score = fit * (1.0 - through)
        stats["num_refined"] = len(starts)
        stats["t_refine_s"] = time.perf_counter() - start - stats["t_coarse_s"]
        keep = _non_maximum_suppression(refined, score, config.nms_distance_m,
                                        math.radians(config.nms_yaw_deg), max_hypotheses)
        hypotheses = []
        for k in keep:
            map_T_laser = se2.compose(self.grid.origin, refined[k])
            map_T_laser.flags.writeable = False
            hypotheses.append(Hypothesis(map_T_laser, float(score[k]), float(fit[k]),
                                         float(through[k]), float(inlier_share[k]), float(rms[k]),
                                         float(coarse_scores[k])))
        stats["t_total_s"] = time.perf_counter() - start
        return SearchResult(hypotheses, ambiguous(hypotheses, config.ambiguity_margin), stats)

    def score(self, points_laser, map_T_laser) -> float:
        """The score ``search`` gives a pose (on the same kind of subsample), for comparisons."""
        points = np.asarray(points_laser, dtype=float).reshape(-1, 2)
        points = points[np.all(np.isfinite(points), axis=1)]
        points = _spread_along(points, self.config.refine_points)
        pose = se2.compose(self._grid_T_map, np.asarray(map_T_laser, dtype=float))
        fit = self._fit(pose[None, :], points)[0][0]
        return float(fit * (1.0 - self._through_share(pose[None, :], points)[0]))

    # --- coarse: branch and bound -------------------------------------------------------------

    def _offsets(self, points) -> np.ndarray:
        """(n_yaw, M) flat index offsets of the points rotated by each yaw, in coarse cells."""
        c, s = np.cos(self._yaws)[:, None], np.sin(self._yaws)[:, None]
        x = c * points[None, :, 0] - s * points[None, :, 1]
        y = s * points[None, :, 0] + c * points[None, :, 1]
        dc = np.rint(x / self._cres).astype(np.int64)
        dr = np.rint(y / self._cres).astype(np.int64)
        return dr * self._wp + dc

    def _bounds(self, level: int, yaw_index, flat, offsets) -> np.ndarray:
        """Mean coarse likelihood of the points from the nodes' corner cells, pyramid ``level``."""
        values = self._likelihood_levels[level]
        count = offsets.shape[1]
        total = np.uint16 if count <= 257 else np.uint32
        out = np.empty(len(flat), dtype=total)
        chunk = 16384
        for begin in range(0, len(flat), chunk):
            end = begin + chunk
            index = offsets[yaw_index[begin:end]]
            index += flat[begin:end, None]
            out[begin:end] = values[index].sum(axis=1, dtype=total)
        return out * np.float32(1.0 / (255.0 * count))

    def _children(self, level: int, yaw_index, flat):
        """Children (level - 1) of nodes, those with at least one candidate position."""
        step = 2 ** (level - 1)
        shifts = np.array([0, step, step * self._wp, step * self._wp + step])
        child_flat = (flat[:, None] + shifts[None, :]).ravel()
        child_yaw = np.repeat(yaw_index, 4)
        valid = self._candidate_levels[level - 1][child_flat]
        return child_yaw[valid], child_flat[valid]

    def _window(self, map_T_laser, radius_m: float, yaw_half_rad: float):
        """The top-level blocks that reach within ``radius_m`` of the guess's position, and the yaw
        indices within ``yaw_half_rad`` of its yaw."""
        guess = se2.compose(self._grid_T_map, np.asarray(map_T_laser, dtype=float))
        block = 2 ** self.config.levels * self._cres
        rows, cols = np.divmod(self._roots, self._wp)
        centre_x = (cols - self._pad) * self._cres + 0.5 * block
        centre_y = (rows - self._pad) * self._cres + 0.5 * block
        reach = radius_m + block / math.sqrt(2.0)
        roots = self._roots[np.hypot(centre_x - guess[0], centre_y - guess[1]) <= reach]
        step = self._yaws[1] - self._yaws[0] if len(self._yaws) > 1 else 2 * math.pi
        yaws = np.nonzero(np.abs(se2.wrap_angle(self._yaws - guess[2])) <= yaw_half_rad + 0.5 * step)[0]
        return roots, yaws

    def _branch_and_bound(self, points, stats, roots, yaws):
        config = self.config
        offsets = self._offsets(points)
        top = config.levels
        yaw_index = np.repeat(yaws, len(roots))
        flat = np.tile(roots, len(yaws))
        bounds = self._bounds(top, yaw_index, flat, offsets)
        evaluated = [len(flat)]

        # Level by level, split every node whose bound reaches the threshold: the best leaf found
        # so far less keep_margin. A beam search from the best nodes of each level finds good
        # leaves early (the deeper the level, the better its best nodes, the tighter the bound).
        lower = 0.0
        for level in range(top, 0, -1):
            lower = max(lower, self._beam_descent(level, yaw_index, flat, bounds, offsets))
            threshold = max(lower - config.keep_margin, config.min_coarse_score)
            keep = bounds >= threshold
            yaw_index, flat, bounds = yaw_index[keep], flat[keep], bounds[keep]
            if len(flat) > config.max_frontier:  # safety net: the best bounds first
                order = np.argpartition(bounds, -config.max_frontier)[-config.max_frontier:]
                yaw_index, flat = yaw_index[order], flat[order]
            yaw_index, flat = self._children(level, yaw_index, flat)
            bounds = self._bounds(level - 1, yaw_index, flat, offsets)
            evaluated.append(len(flat))
        lower = max(lower, float(bounds.max(initial=0.0)))
        keep = bounds >= max(lower - config.keep_margin, config.min_coarse_score)
        yaw_index, flat, bounds = yaw_index[keep], flat[keep], bounds[keep]
        stats["best_coarse_score"] = lower
        stats["nodes_evaluated"] = evaluated
        stats["num_leaves"] = len(flat)
        return np.column_stack([yaw_index, flat]), bounds.astype(np.float64)

    def _beam_descent(self, level, yaw_index, flat, bounds, offsets) -> float:
        """Best leaf score reached by keeping the beam_width best nodes of each level below."""
        width = self.config.beam_width
        if len(bounds) > width:
            order = np.argpartition(bounds, -width)[-width:]
            yaw_index, flat = yaw_index[order], flat[order]
        for h in range(level, 0, -1):
            yaw_index, flat = self._children(h, yaw_index, flat)
            bounds = self._bounds(h - 1, yaw_index, flat, offsets)
            if len(bounds) > width:
                order = np.argpartition(bounds, -width)[-width:]
                yaw_index, flat, bounds = yaw_index[order], flat[order], bounds[order]
        return float(bounds.max(initial=0.0))

    def _leaf_poses(self, leaves) -> np.ndarray:
        """Grid-frame poses of coarse leaves (yaw index, flat index): cell centres."""
        rows, cols = np.divmod(leaves[:, 1], self._wp)
        x = (cols - self._pad + 0.5) * self._cres
        y = (rows - self._pad + 0.5) * self._cres
        return np.column_stack([x, y, se2.wrap_angle(self._yaws[leaves[:, 0]])])

    # --- fine: Gauss-Newton on the distance field ---------------------------------------------

    def _distance(self, points_grid):
        """Signed distance (m) and its gradient at (..., 2) grid-frame points (bilinear)."""
        res = self.grid.resolution
        u = points_grid[..., 0] / res + 0.5  # +1 for the padding, -0.5 to cell centres
        v = points_grid[..., 1] / res + 0.5
        h, w = self._sdf.shape
        inside = (u >= 0) & (u < w - 1) & (v >= 0) & (v < h - 1)
        u = np.where(inside, u, 0.0)
        v = np.where(inside, v, 0.0)
        c0, r0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
        fu, fv = u - c0, v - r0
        flat = self._sdf.ravel()
        i00 = r0 * w + c0
        d00, d01 = flat[i00], flat[i00 + 1]
        d10, d11 = flat[i00 + w], flat[i00 + w + 1]
        d = (d00 * (1 - fu) + d01 * fu) * (1 - fv) + (d10 * (1 - fu) + d11 * fu) * fv
        gu = ((d01 - d00) * (1 - fv) + (d11 - d10) * fv) / res
        gv = ((d10 - d00) * (1 - fu) + (d11 - d01) * fu) / res
        d = np.where(inside, d, self._far)
        return d, np.where(inside, gu, 0.0), np.where(inside, gv, 0.0)

    def _refine(self, poses, points) -> np.ndarray:
        """Robust (Cauchy, annealed scale) Gauss-Newton of all poses at once."""
        config = self.config
        poses = poses.copy()
        kernels = np.interp(np.arange(config.refine_iterations),
                            np.linspace(0, max(config.refine_iterations - 1, 1),
                                        len(config.refine_kernel_m)),
                            config.refine_kernel_m)
        for kernel in kernels:
            c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
            rx = c * points[None, :, 0] - s * points[None, :, 1]
            ry = s * points[None, :, 0] + c * points[None, :, 1]
            world = np.stack([rx + poses[:, 0:1], ry + poses[:, 1:2]], axis=-1)
            d, gx, gy = self._distance(world)
            weight = 1.0 / (1.0 + (d / kernel) ** 2)
            # A point in free space whose nearest surface faces away from the laser (the far side
            # of a thin wall, or of an obstacle) cannot be where its beam ended: it pulls the
            # pose through the wall, so it does not count.
            weight[(d > 0) & (gx * rx + gy * ry > 0)] = 0.0
            jacobian = np.stack([gx, gy, gy * rx - gx * ry], axis=-1)  # (K, M, 3)
            wj = jacobian * weight[..., None]
            hessian = np.einsum("kmi,kmj->kij", wj, jacobian)
            gradient = np.einsum("kmi,km->ki", wj, d)
            hessian += np.eye(3)[None] * (1e-6 + 1e-3 * np.trace(hessian, axis1=1, axis2=2)
                                          [:, None, None] / 3.0)
            step = -np.linalg.solve(hessian, gradient[..., None])[..., 0]
            # a step never moves more than a few centimetres or a degree or so
            scale = np.minimum(1.0, np.minimum(0.1 / (np.hypot(step[:, 0], step[:, 1]) + 1e-12),
                                               0.05 / (np.abs(step[:, 2]) + 1e-12)))
            poses += step * scale[:, None]
        poses[:, 2] = se2.wrap_angle(poses[:, 2])
        return poses

    def _fit(self, poses, points):
        config = self.config
        c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
        world = np.stack([c * points[None, :, 0] - s * points[None, :, 1] + poses[:, 0:1],
                          s * points[None, :, 0] + c * points[None, :, 1] + poses[:, 1:2]], axis=-1)
        d = np.abs(self._distance(world)[0])
        score = np.exp(-0.5 * (d / config.score_sigma_m) ** 2).mean(axis=1)
        inlier = d <= config.inlier_gate_m
        share = inlier.mean(axis=1)
        rms = np.sqrt(np.where(inlier, d ** 2, 0.0).sum(axis=1) / np.maximum(inlier.sum(axis=1), 1))
        return score, share, rms

    def _through_share(self, poses, points) -> np.ndarray:
        """Share of (up to through_beams of) the beams that cross an occupied cell before the end.

        Samples each beam every grid resolution, from the laser to through_margin_m short of its
        end; a cell is crossed if a sample falls in it (a beam that clips a cell's corner can slip
        between samples: this undercounts, never overcounts). Unknown cells do not count: beams
        cross them in grids whose obstacles are only partly outlined.
        """
        config = self.config
        if config.through_beams <= 0 or len(points) == 0:
            return np.zeros(len(poses))
        beams = points[np.linspace(0, len(points) - 1, min(config.through_beams, len(points)))
                       .round().astype(np.int64)]
        ranges = np.hypot(beams[:, 0], beams[:, 1])
        step = self.grid.resolution
        counts = np.maximum(np.floor((ranges - config.through_margin_m) / step), 0).astype(np.int64)
        if counts.sum() == 0:
            return np.zeros(len(poses))
        beam = np.repeat(np.arange(len(beams)), counts)
        first = np.cumsum(counts) - counts
        along = (np.arange(counts.sum()) - first[beam] + 1) * step
        samples = beams[beam] * (along / ranges[beam])[:, None]  # (S, 2) in the laser frame
        occupied = self.grid.occupied
        h, w = occupied.shape
        share = np.empty(len(poses))
        for k, pose in enumerate(poses):
            grid_points = se2.transform_points(pose, samples) / step
            cols = np.floor(grid_points[:, 0]).astype(np.int64)
            rows = np.floor(grid_points[:, 1]).astype(np.int64)
            inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
            hit = np.zeros(len(samples), dtype=bool)
            hit[inside] = occupied[rows[inside], cols[inside]]
            share[k] = np.count_nonzero(np.bincount(beam[hit], minlength=len(beams))) / len(beams)
        return share


# --- helpers ---------------------------------------------------------------------------------


def _max_pool(array: np.ndarray, step: int) -> np.ndarray:
    """out[r, c] = max of array at (r, c), (r + step, c), (r, c + step), (r + step, c + step)."""
    out = array.copy()
    np.maximum(out[:-step, :], array[step:, :], out=out[:-step, :])
    rows = out.copy()
    np.maximum(out[:, :-step], rows[:, step:], out=out[:, :-step])
    return out


def _spread_along(points: np.ndarray, count: int) -> np.ndarray:
    """At most ``count`` of the (ordered) points, evenly spaced along the scan's outline.

    Spacing is by arc length with jumps capped at 0.3 m, so dense near returns do not crowd out
    far walls, and a gap between objects costs little.
    """
    if len(points) <= count:
        return points
    steps = np.minimum(np.linalg.norm(np.diff(points, axis=0), axis=1), 0.3)
    arc = np.concatenate([[0.0], np.cumsum(steps)])
    targets = (np.arange(count) + 0.5) * (arc[-1] / count)
    index = np.unique(np.clip(np.searchsorted(arc, targets), 0, len(points) - 1))
    return points[index]


def _non_maximum_suppression(poses, scores, distance_m, yaw_rad, limit, per_place=1) -> np.ndarray:
    """Indices of the best poses, best first, none within distance_m and yaw_rad of a better one.

    With per_place > 1, each kept pose brings along the next best (per_place - 1) poses it
    suppressed, right after it.
    """
    order = np.argsort(-np.asarray(scores), kind="stable")
    poses = poses[order]
    alive = np.ones(len(order), dtype=bool)
    keep, places = [], 0
    while places < limit and alive.any():
        i = int(np.argmax(alive))  # the best pose not yet suppressed
        close = (np.hypot(poses[:, 0] - poses[i, 0], poses[:, 1] - poses[i, 1]) < distance_m) & (
            np.abs(se2.wrap_angle(poses[:, 2] - poses[i, 2])) < yaw_rad) & alive
        close[i] = True
        members = np.flatnonzero(close)  # in score order, i first
        keep.extend(order[members[:per_place]])
        alive &= ~close
        places += 1
    return np.array(keep, dtype=np.int64)
