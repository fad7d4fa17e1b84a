"""Paths through a world's free space for a robot of a given size: an exploration tour that lets
the laser see the reachable free space, and a path to a goal (numpy and scipy only).

The configuration space is the free cells at least the robot's reach plus a clearance from every
occupied or unknown cell (a Euclidean distance transform). Paths are shortest paths in it
(Dijkstra over the 8-connected cells, scipy.sparse.csgraph) with a cost that grows near walls,
so they keep to the middle of passages. The tour: viewpoints on a lattice of the reachable
configuration space, chosen greedily by how much not-yet-seen free space each one's laser would
see (ray casting on the grid), visited nearest first by path cost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from duckiesim import se2
from duckiesim.maps import OccupancyGrid, raycast_grid

PLAN_RESOLUTION_M = 0.05  # finer grids are planned on at this cell size (blocked if any part is)
CLEARANCE_MARGIN_M = 0.05  # beyond the radius the robot sweeps turning in place: pure pursuit cuts corners
WALL_COST_M = 0.3  # a cell this far beyond the margin costs twice as much to cross as one far away
COVERAGE_GOAL = 0.97  # viewpoints are added until they see this share of the reachable free space
VISIBILITY_RAYS = 180


class PlanningError(ValueError):
    pass


@dataclass(frozen=True)
class _Space:
    grid: OccupancyGrid  # the planning grid
    clearance: np.ndarray  # (H, W) m from each cell's centre to the nearest blocked cell's boundary
    drivable: np.ndarray  # (H, W) the configuration space
    start: int  # flat index of the start cell


def _planning_grid(grid: OccupancyGrid) -> OccupancyGrid:
    """The grid at PLAN_RESOLUTION_M or coarser: a coarse cell is occupied if any fine one is,
    unknown if any is (and none occupied)."""
    factor = int(PLAN_RESOLUTION_M / grid.resolution + 1e-9)
    if factor <= 1:
        return grid
    height, width = -(-grid.height // factor) * factor, -(-grid.width // factor) * factor
    padded = np.full((height, width), -1, dtype=np.int8)
    padded[:grid.height, :grid.width] = np.where(grid.occupied, 100, np.where(grid.free, 0, -1))
    blocks = padded.reshape(height // factor, factor, width // factor, factor)
    occupied = (blocks == 100).any(axis=(1, 3))
    unknown = (blocks == -1).any(axis=(1, 3))
    return OccupancyGrid(np.where(occupied, 100, np.where(unknown, -1, 0)).astype(np.int8),
                         grid.resolution * factor, grid.origin)


def _cell_centres(grid: OccupancyGrid, flat: np.ndarray) -> np.ndarray:
    rows, cols = np.divmod(np.asarray(flat), grid.width)
    local = (np.column_stack([cols, rows]) + 0.5) * grid.resolution
    return se2.transform_points(grid.origin, local)


def _space(grid: OccupancyGrid, start_xy, robot_radius_m: float) -> _Space:
    grid = _planning_grid(grid)
    blocked = grid.occupied | grid.unknown
    padded = np.pad(~blocked, 1, constant_values=False)  # beyond the grid: blocked
    clearance = (ndimage.distance_transform_edt(padded)[1:-1, 1:-1] - 0.5) * grid.resolution
    drivable = clearance >= robot_radius_m + CLEARANCE_MARGIN_M
    rows, cols = grid.world_to_cell(np.asarray(start_xy, dtype=float)[None])
    if not drivable.any():
        raise PlanningError(f"no place in the map is {robot_radius_m + CLEARANCE_MARGIN_M:.2f} m from every wall "
                            f"(the robot's reach {robot_radius_m:.2f} m + {CLEARANCE_MARGIN_M:g} m)")
    labels, _ = ndimage.label(drivable, structure=np.ones((3, 3)))
    candidates = np.flatnonzero(drivable)
    centres = _cell_centres(grid, candidates)
    nearest = candidates[np.argmin(np.linalg.norm(centres - np.asarray(start_xy)[None, :2], axis=1))]
    gap = float(np.linalg.norm(_cell_centres(grid, [nearest])[0] - np.asarray(start_xy)[:2]))
    if gap > max(robot_radius_m, 0.5):
        raise PlanningError(f"the start ({start_xy[0]:.2f}, {start_xy[1]:.2f}) is {gap:.2f} m from any place with "
                            f"room for the robot (its reach {robot_radius_m:.2f} m + {CLEARANCE_MARGIN_M:g} m)")
    region = labels.ravel() == labels.ravel()[nearest]
    return _Space(grid, clearance, region.reshape(drivable.shape), int(nearest))


def _graph(space: _Space):
    """The 8-connected graph of the configuration space; an edge costs its length times
    1 + WALL_COST_M / (clearance beyond the margin) of the cell it enters."""
    height, width = space.drivable.shape
    index = np.arange(height * width).reshape(height, width)
    cost_factor = 1.0 + WALL_COST_M / np.maximum(space.clearance - space.clearance[space.drivable].min() + 0.05, 0.05)
    rows, cols, weights = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):  # each undirected neighbour pair once
        a = (slice(0, height - dr), slice(max(0, -dc), width - max(0, dc)))
        b = (slice(dr, height), slice(max(0, dc), width - max(0, -dc)))
        both = space.drivable[a] & space.drivable[b]
        src, dst = index[a][both], index[b][both]
        weight = math.hypot(dr, dc) * space.grid.resolution * 0.5 * (cost_factor.ravel()[src] + cost_factor.ravel()[dst])
        rows += [src, dst]
        cols += [dst, src]
        weights += [weight, weight]
    size = height * width
    return coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(size, size)).tocsr()


def _path(predecessors: np.ndarray, target: int) -> list[int]:
    path = [target]
    while predecessors[path[-1]] >= 0:
        path.append(int(predecessors[path[-1]]))
    return path[::-1]


def _simplify(points: np.ndarray, spacing_m: float = 0.25) -> np.ndarray:
    """Every ``spacing_m`` along the path, with its ends (pure pursuit densifies it again)."""
    if len(points) < 3:
        return points
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    keep = np.unique(np.searchsorted(along, np.arange(0.0, along[-1], spacing_m)))
    return np.vstack([points[keep], points[-1:]])


def path_to_goal(grid: OccupancyGrid, start_xy, goal_xy, robot_radius_m: float) -> np.ndarray:
    """(N, 2) waypoints from the start to the goal through the configuration space."""
    space = _space(grid, start_xy, robot_radius_m)
    rows, cols = space.grid.world_to_cell(np.asarray(goal_xy, dtype=float)[None])
    inside = space.grid.in_bounds(rows, cols)[0]
    goal = int(rows[0] * space.grid.width + cols[0]) if inside else -1
    if goal < 0 or not space.drivable.ravel()[goal]:
        room = space.clearance.ravel()[goal] if goal >= 0 else float("nan")
        raise PlanningError(f"goal ({goal_xy[0]:g}, {goal_xy[1]:g}) is not reachable by a robot reaching "
                            f"{robot_radius_m:.2f} m (+{CLEARANCE_MARGIN_M:g} m): "
                            + ("outside the map" if goal < 0 else f"{room:.2f} m from a wall there" if
                               room < robot_radius_m + CLEARANCE_MARGIN_M else "no way there from the start"))
    _, predecessors = dijkstra(_graph(space), indices=space.start, return_predecessors=True)
    path = _cell_centres(space.grid, _path(predecessors, goal))
    return _simplify(np.vstack([np.asarray(start_xy, dtype=float)[None, :2], path, np.asarray(goal_xy)[None]]))


def _visible_cells(grid: OccupancyGrid, xy: np.ndarray, range_m: float) -> np.ndarray:
    """Flat indices of the cells a full-turn laser at ``xy`` sees (up to the walls it hits)."""
    angles = np.linspace(-math.pi, math.pi, VISIBILITY_RAYS, endpoint=False)
    ranges = np.minimum(raycast_grid(grid, (xy[0], xy[1], 0.0), angles, range_m, unknown_is_occupied=True), range_m)
    step = 0.5 * grid.resolution
    t = np.arange(0.0, float(ranges.max()) + step, step)
    inside = t[None, :] <= ranges[:, None]
    points = xy[None, None, :] + t[None, :, None] * np.stack([np.cos(angles), np.sin(angles)], axis=-1)[:, None, :]
    rows, cols = grid.world_to_cell(points[inside])
    keep = grid.in_bounds(rows, cols)
    return np.unique(rows[keep] * grid.width + cols[keep])


def exploration_tour(grid: OccupancyGrid, start_xy, robot_radius_m: float, laser_range_m: float) -> np.ndarray:
    """(N, 2) waypoints of a tour from the start whose laser sees COVERAGE_GOAL of the free space
    the robot can reach (within ``laser_range_m``), through the configuration space."""
    space = _space(grid, start_xy, robot_radius_m)
    plan = space.grid
    reach = min(laser_range_m, 30.0)
    # the free space to see: the free cells connected to the robot's region
    labels, _ = ndimage.label(plan.free, structure=np.ones((3, 3)))
    region_labels = np.unique(labels.ravel()[np.flatnonzero(space.drivable)])
    target = np.isin(labels.ravel(), region_labels[region_labels > 0])
    spacing = float(np.clip(reach / 4.0, 0.4, 1.5))
    lattice = max(1, int(round(spacing / plan.resolution)))
    rows, cols = np.nonzero(space.drivable)
    key = (rows // lattice) * (plan.width // lattice + 1) + cols // lattice
    clearance = space.clearance[rows, cols]
    order = np.lexsort((-clearance, key))  # per lattice block, the cell with the most room
    first = np.concatenate([[True], key[order][1:] != key[order][:-1]])
    candidates = (rows[order][first] * plan.width + cols[order][first]).astype(np.int64)
    centres = _cell_centres(plan, candidates)
    seen_by = [_visible_cells(plan, xy, reach) for xy in centres]
    seen_by = [cells[target[cells]] for cells in seen_by]
    covered = np.zeros(plan.width * plan.height, dtype=bool)
    covered[_visible_cells(plan, np.asarray(start_xy, dtype=float)[:2], reach)] = True
    goal = COVERAGE_GOAL * target.sum()
    chosen = []
    while (covered & target).sum() < goal:
        gains = np.array([np.count_nonzero(~covered[cells]) for cells in seen_by])
        best = int(np.argmax(gains))
        if gains[best] < max(3, 0.002 * target.sum()):
            break  # what is left is seen from nowhere the robot fits (behind furniture, say)
        chosen.append(best)
        covered[seen_by[best]] = True
    graph = _graph(space)
    current, remaining, path = space.start, [int(candidates[i]) for i in chosen], [np.asarray(start_xy, float)[:2]]
    while remaining:
        costs, predecessors = dijkstra(graph, indices=current, return_predecessors=True)
        reachable = [cell for cell in remaining if np.isfinite(costs[cell])]
        if not reachable:
            break
        nearest = min(reachable, key=lambda cell: costs[cell])
        path.extend(_cell_centres(plan, _path(predecessors, nearest)[1:]))
        remaining.remove(nearest)
        current = nearest
    return _simplify(np.vstack(path))
