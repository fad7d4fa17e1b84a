"""Nearest map surface point by table lookup, for the per-scan path of scan-to-map registration.

A k-d tree query per scan point per Gauss-Newton step is most of what registering a scan used to
cost. The map is static, so the answer can be precomputed: the map's extent (grown by the largest
distance a correspondence may have) is cut into square cells, and each cell keeps the surface
point nearest to its centre. A query is then two multiplications, a cast and one array lookup.

What a query returns: the surface point nearest to the centre of the cell the query point falls in
(cell c: at most a diagonal, sqrt(2) c, farther from the query point than the true nearest point).
Along a wall that is a neighbour of the nearest point, on nearly the same fitted line; only where
two surfaces are about equally near (a corner's bisector) may it be the other one, where a
nearest-neighbour association is ambiguous anyway. Callers gate on the exact distance to the
returned point, never on the cell's.

Building it: the exact nearest surface point to each cell of a coarse grid (k-d tree, a sixteenth
of the cells), handed down to the fine cells inside it as a start, then, for the cells within
``exact_reach_m`` (the inlier gate: every final correspondence), improved by walking over the
surface points' own nearest-neighbour graph (each step moves to the neighbour nearest the cell
centre) until nothing moves. Cells between that and the reach (only the wide gates of the first
steps from an uncertain guess look there) keep the coarse cell's point, at most two coarse half
diagonals farther than the nearest. Cells with no surface point within the reach (and that slack)
hold a sentinel index (``len(points)``) that callers map to "no correspondence".
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

COARSE_FACTOR = 4  # coarse cells (the walk's starting points) are this many fine cells wide
MAX_WALK_STEPS = 32  # a walk moves one neighbourhood (<= normal_radius_m) a step
WALK_NEIGHBOURS = 10  # a point and its nearest (fewer leave walks stuck: 2-3% wrong cells with 5)
# a bigger table (4 bytes a cell: 128 MB) is not built; registration then queries its k-d tree.
# Maps are at most limits.MAX_GRID_CELLS (25 million) cells, so at the map's own resolution every
# map a run accepts fits
MAX_TABLE_CELLS = 2**25


def _extent(points: np.ndarray, cell_m: float, reach_m: float):
    margin = reach_m + 2.0 * cell_m
    low = points.min(axis=0) - margin
    width, height = (int(v) for v in np.ceil((points.max(axis=0) + margin - low) / cell_m))
    return low, width, height


def table_cells(points: np.ndarray, cell_m: float, reach_m: float) -> int:
    """How many cells the table for these points would have."""
    _, width, height = _extent(np.asarray(points, dtype=float), cell_m, reach_m)
    return width * height


class SurfaceLookup:
    """``nearest(x, y)`` -> index of the surface point nearest to the query's cell centre, or the
    sentinel ``len(points)`` when no surface point is within ``reach_m`` of the query."""

    def __init__(self, points: np.ndarray, neighbours: np.ndarray, cell_m: float, reach_m: float,
                 tree: cKDTree | None = None, exact_reach_m: float | None = None):
        points = np.asarray(points, dtype=float)
        self.cell_m = float(cell_m)
        self.reach_m = float(reach_m)
        self.sentinel = len(points)
        half_diagonal = self.cell_m / np.sqrt(2.0)
        low, self.width, self.height = _extent(points, self.cell_m, self.reach_m)
        self.origin = low
        self.inverse_cell = 1.0 / self.cell_m
        self._origin_cells = (low * self.inverse_cell)[:, None]
        self.cells = self.width * self.height
        tree = tree if tree is not None else cKDTree(points)
        neighbours = np.asarray(neighbours)
        if not np.array_equal(neighbours[:, 0], np.arange(len(points))):  # the walk may stay where it is
            neighbours = np.column_stack([np.arange(len(points)), neighbours])
        # a cell's answer is needed when the true nearest point of some point inside it is within the
        # reach: its centre is then within reach + half a diagonal of that point
        limit = self.reach_m + half_diagonal
        exact = limit if exact_reach_m is None else min(float(exact_reach_m), self.reach_m) + half_diagonal
        self.table = _build_table(points, neighbours[:, :WALK_NEIGHBOURS], tree, low, self.cell_m, self.width,
                                  self.height, limit, exact)

    def nearest(self, points: np.ndarray) -> np.ndarray:
        """Index per map point of ``points`` (2, n) into the surface points (the sentinel where none
        is within the reach). A point off the table lands on some cell by the index clipping, or
        by wrapping around a row; it is farther than the reach from every surface point either
        way, which the caller's distance gate sees."""
        cells = points * self.inverse_cell
        cells -= self._origin_cells
        cells = cells.astype(np.intp)
        flat = cells[1] * self.width
        flat += cells[0]
        return self.table.take(flat, mode="clip")


def _build_table(points, neighbours, tree, low, cell, width, height, limit, exact) -> np.ndarray:
    sentinel = len(points)
    factor = COARSE_FACTOR
    coarse_cell = cell * factor
    coarse_width, coarse_height = -(-width // factor), -(-height // factor)
    # 1. exact nearest point to every coarse cell centre, far enough to cover its fine cells
    coarse_half_diagonal = coarse_cell / np.sqrt(2.0)
    cu, cv = np.meshgrid(np.arange(coarse_width), np.arange(coarse_height))
    coarse_centres = low + (np.column_stack([cu.ravel(), cv.ravel()]) + 0.5) * coarse_cell
    seed_distance, seed = tree.query(coarse_centres, distance_upper_bound=limit + coarse_half_diagonal)
    seed = seed.reshape(coarse_height, coarse_width)  # == sentinel where nothing is that near
    # a fine cell's nearest point is at least the coarse centre's distance less a coarse half diagonal away
    walk = (seed_distance <= exact + coarse_half_diagonal).reshape(coarse_height, coarse_width)
    # 2. every fine cell starts from its coarse cell's point
    rows, columns = np.nonzero(np.repeat(np.repeat(seed < sentinel, factor, axis=0), factor, axis=1)
                               [:height, :width])
    current = seed[rows // factor, columns // factor]
    centre_x = low[0] + (columns + 0.5) * cell
    centre_y = low[1] + (rows + 0.5) * cell
    point_x, point_y = points[:, 0], points[:, 1]
    # 3. walk over the surface's nearest-neighbour graph toward each fine cell's centre, where the
    # answer must be exact: beyond ``exact`` the coarse cell's point (at most a coarse diagonal
    # farther than the nearest) is kept
    active = np.flatnonzero(walk[rows // factor, columns // factor])
    for _ in range(MAX_WALK_STEPS):
        if len(active) == 0:
            break
        candidates = neighbours[current[active]]  # (active, k); includes the point itself
        dx = point_x[candidates] - centre_x[active, None]
        dy = point_y[candidates] - centre_y[active, None]
        best = candidates[np.arange(len(active)), np.argmin(dx * dx + dy * dy, axis=1)]
        moved = best != current[active]
        current[active] = best
        active = active[moved]
    distance2 = (point_x[current] - centre_x) ** 2 + (point_y[current] - centre_y) ** 2
    table = np.full(width * height, sentinel, dtype=np.int32 if sentinel < 2**31 - 1 else np.int64)
    # a cell not walked may hold a point up to two coarse half diagonals farther than the nearest:
    # keep it that far out, so that no point within the reach goes without an answer
    keep = distance2 <= (limit + 2.0 * coarse_half_diagonal) ** 2
    table[rows[keep] * width + columns[keep]] = current[keep]
    return table
