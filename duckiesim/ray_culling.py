"""Which static geoms a scan's beams can hit, so that ``mj_multiRay`` tests only those.

``mj_multiRay`` prepares every geom within its cutoff (bounding angles from eight box corners)
and tests each beam against every geom whose angles it falls in, occluded or not: in a building
whose walls are all within the laser's 30 m, most of a scan's cost is walls behind walls (the
Intel lab map as a world, 3,583 geoms: 655 us a scan at random poses, about 190 us cast against
the walls the beams hit only). Before each cast the beams walk a 2D grid of the static geoms'
footprints (``lattice``: a map world's own grid, so its walls fill whole cells), a column at a
time along each beam's major axis, eight neighbouring beams at once as a wedge that splits where a
wall meets it; in each column they take the rows they can cross (with a rounding margin) and the
geoms listed there, jump empty stretches by a distance field, and stop where they pass through a
cell wholly inside an upright box at the box's height, within the cutoff: each beam hits that box
there, or something nearer. The collected geoms keep their groups for the cast; the other static
geoms wait in a group every cast excludes (the robot's own) and get theirs back after it.

A geom a beam can hit is never hidden: the beam crosses the cells of the hit's footprint, the
rounding margin takes both cells at a boundary, the cells around the laser are always taken (a
laser on a box's face hits it at 0), a box beyond the cutoff never stops a walk (the cast may drop
it and hit what is behind), and the walk runs past the cutoff by twice the largest bounding radius
among the geoms reaching at most BIG_GEOM_M from their centre (``mj_multiRay`` reports hits beyond
its cutoff on geoms that reach within it); the bigger ones (a building's long outer walls) are kept whenever a walk ran that
far without a stop. So the cast's distances, geoms and normals are the full cast's, bit for bit
(the laser's effects use distances past its range: mixed pixels, short returns):
``tests/test_ray_culling.py`` holds them equal on buildings at several origins and resolutions,
beams one at a time along grid lines and from box corners, lasers outside the walls, tilted fans,
short cutoffs, low walls with tall geoms behind, moved and removed walls, glass, loose MJCF
primitives, and whole runs.

Moving geoms (mocap bodies, jointed bodies: people, doors, the robot) are never hidden, nor planes
(``mj_multiRay`` takes planes whatever their group). A cast culls only where MIN_STATIC_GEOMS
geoms or more lie within reach of the laser (counted on blocks): the walk costs about 0.1 us a
beam, and a full cast past few geoms costs less (a 200 m hall with 1,500 boxes scattered in it:
100 us full, 220 culled). Without numba (``compiled``) every cast is a full one.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
from scipy import ndimage

from duckiesim import compiled

# Geoms reaching further than this from their centre: the walk runs past the cutoff by twice the
# largest radius of the others only (a building's outer walls, 200 m long, would have every beam
# walk 200 m), and these are kept for a cast whenever a walk ran out that way without a stop
BIG_GEOM_M = 2.0
MIN_STATIC_GEOMS = 500  # below this a full cast is as cheap (250 boxes: 100 us full, 105 culled)
DEFAULT_RESOLUTION_M = 0.05  # the grid of an MJCF world (a map world's is its map's)
MAX_GRID_CELLS = 9_000_000  # 3,000 x 3,000 (150 m at 0.05 m): larger worlds get coarser cells
BLOCK_CELLS = 32  # the geoms in reach of a laser are counted on blocks of this many cells a side
WEDGE_BEAMS = 8  # neighbouring beams walked as one wedge while none of them meets a wall
VERTICAL_COS = 1.0 - 1e-9  # a box whose z axis is this close to world z has a vertical footprint


class RayCulling:
    """The static geoms of a compiled world on a 2D grid (``frame`` = (x, y, yaw, resolution) of
    the grid's corner in the world; a map world's is its map's, so its walls fill whole cells)."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, frame, cullable: np.ndarray,
                 opaque: np.ndarray, hidden_group: int, minimum_geoms: int):
        ox, oy, yaw, resolution = (float(value) for value in frame)
        self.origin = np.array([ox, oy])
        self.cos_yaw, self.sin_yaw = math.cos(yaw), math.sin(yaw)
        self.inv_resolution = 1.0 / resolution
        self.cullable = np.flatnonzero(cullable).astype(np.int32)
        self.hidden_group = int(hidden_group)
        self.minimum_geoms = int(minimum_geoms)
        self.groups = model.geom_group  # a view of the model's array: written in place
        self.saved = np.zeros(len(self.cullable), dtype=np.int32)
        self.seen = np.zeros(model.ngeom, dtype=np.int32)
        self.stamp = 0
        footprints, solid, z_range = _footprints(model, data, self.cullable, opaque, self.origin, yaw, resolution)
        low = np.floor(footprints[:, :2].min(axis=0)).astype(int) - 2
        high = np.ceil(footprints[:, 2:].max(axis=0)).astype(int) + 2
        self.offset = low.astype(float)  # cell (0, 0) of the arrays is grid cell ``low``
        width, height = (high - low).tolist()
        if width * height > MAX_GRID_CELLS:
            raise ValueError(f"{width} x {height} cells")
        self.width, self.height = width, height
        footprints = footprints - np.tile(self.offset, 2)
        self.cell_start, self.cell_entries, self.solid_z = _cell_lists(footprints, solid, z_range, self.cullable,
                                                                       width, height)
        occupied = (np.diff(self.cell_start) > 0).reshape(height, width)
        # cells a beam may cross in a straight line from anywhere in the cell without touching an
        # occupied cell: the distance between centres less a diagonal (both cells' half diagonals)
        clearance = ndimage.distance_transform_edt(~occupied) - math.sqrt(2.0) - 1e-6
        self.clearance = np.clip(np.floor(clearance), 0, 255).astype(np.uint8)  # whole cells: a jump skips columns
        radius = model.geom_rbound[self.cullable]
        self.big = self.cullable[radius > BIG_GEOM_M]
        reach = float(radius[radius <= BIG_GEOM_M].max()) if np.any(radius <= BIG_GEOM_M) else 0.0
        self.walk_beyond_m = 2.0 * reach + 2.0 * resolution
        self.last_candidates = -1  # geoms the last cull kept; -1: it hid none
        # where fewer than ``minimum_geoms`` hideable geoms are in reach, a full cast is cheaper
        # (a big building's few walls within 30 m: the beams would walk the whole range for little)
        self.block_sums = _block_sums(footprints[radius <= BIG_GEOM_M], width, height)
        self.reach_cells = (reach + 2.0 * resolution) / resolution

    @classmethod
    def of(cls, model: mujoco.MjModel, data: mujoco.MjData, hidden_group: int, frame=None, opaque=None,
           minimum_geoms: int | None = None):
        """The culling of a world's static geoms, or None where a full cast is as good: too few
        of them (below ``minimum_geoms``, default MIN_STATIC_GEOMS; a cast culls only where as many
        are in reach), no numba, or a grid too large. ``hidden_group``: a group every cast excludes
        (the robot's), where hidden geoms wait; ``opaque``: (ngeom,) bool, False for geoms a beam
        may pass through."""
        if not compiled.AVAILABLE:
            return None
        cullable = static_geoms(model) & (model.geom_group != hidden_group)
        minimum_geoms = MIN_STATIC_GEOMS if minimum_geoms is None else minimum_geoms
        if cullable.sum() < minimum_geoms:
            return None
        opaque = np.ones(model.ngeom, dtype=bool) if opaque is None else np.asarray(opaque, dtype=bool)
        try:
            return cls(model, data, frame if frame is not None else lattice(model, data, cullable & opaque),
                       cullable, opaque, hidden_group, minimum_geoms)
        except ValueError:
            return None

    def cull(self, origin: np.ndarray, directions: np.ndarray, cutoff: float) -> bool:
        """Hide the static geoms no beam (``directions``: (N, 3) unit, world) from ``origin`` can
        hit within the cutoff; the cast follows, then ``restore``. Where fewer than
        ``minimum_geoms`` of them lie within the cutoff's reach this hides nothing (returns False)."""
        u0 = (self.cos_yaw * (origin[0] - self.origin[0]) + self.sin_yaw * (origin[1] - self.origin[1])) \
            * self.inv_resolution - self.offset[0]
        v0 = (-self.sin_yaw * (origin[0] - self.origin[0]) + self.cos_yaw * (origin[1] - self.origin[1])) \
            * self.inv_resolution - self.offset[1]
        self.stamp += 1
        if self.stamp == np.iinfo(np.int32).max:
            self.seen[:] = 0
            self.stamp = 1
        self.last_candidates = _cull(
            u0, v0, float(origin[2]), directions, self.cos_yaw, self.sin_yaw, self.inv_resolution, cutoff,
            cutoff + self.walk_beyond_m, self.width, self.height, self.clearance.reshape(-1),
            self.solid_z, self.cell_start, self.cell_entries, self.seen, self.stamp, self.groups,
            self.cullable, self.saved, self.hidden_group, WEDGE_BEAMS, self.big, self.block_sums,
            cutoff * self.inv_resolution + self.reach_cells, self.minimum_geoms)
        return self.last_candidates >= 0

    def hidden(self, origin: np.ndarray, directions: np.ndarray, cutoff: float) -> RayCulling:
        """``with culling.hidden(origin, directions, cutoff): <the cast>``: ``cull``, then
        ``restore`` however the cast ends."""
        self.cull(origin, directions, cutoff)
        return self

    def __enter__(self) -> RayCulling:
        return self

    def __exit__(self, *failure) -> None:
        self.restore()

    def geoms_within(self, u: float, v: float, radius_cells: float) -> int:
        """How many hideable geoms have their centre in the blocks the square of ``radius_cells``
        about grid cell (u, v) touches (at least those within the radius)."""
        return _geoms_within(self.block_sums, u, v, radius_cells)

    def restore(self) -> None:
        """The hidden geoms' groups back (after the cast, whatever happened in it)."""
        if self.last_candidates >= 0:  # the last cull hid some
            _restore(self.groups, self.cullable, self.saved)


def lattice(model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray):
    """The grid (x, y, yaw, resolution) the upright boxes among ``geoms`` are laid on: their most
    common yaw (modulo 90 degrees), their narrowest side, a corner of one of them. A map world's
    boxes are its map's cells merged, so this is its map's grid and every wall fills whole cells;
    boxes off the grid only take fewer stops. Without boxes: the world's axes, DEFAULT_RESOLUTION_M."""
    boxes = np.flatnonzero(geoms & (model.geom_type == mujoco.mjtGeom.mjGEOM_BOX))
    rotations = data.geom_xmat[boxes].reshape(-1, 3, 3)
    upright = rotations[:, 2, 2] >= VERTICAL_COS
    boxes, rotations = boxes[upright], rotations[upright]
    if len(boxes) == 0:
        return 0.0, 0.0, 0.0, DEFAULT_RESOLUTION_M
    yaws = np.mod(np.arctan2(rotations[:, 1, 0], rotations[:, 0, 0]), math.pi / 2)
    yaws[yaws > math.pi / 2 - 1e-9] = 0.0
    values, counts = np.unique(np.round(yaws, 9), return_counts=True)
    yaw = float(values[np.argmax(counts)])
    aligned = boxes[np.abs(yaws - yaw) < 1e-9]
    resolution = float(2.0 * model.geom_size[aligned, :2].min())
    extent = np.ptp(data.geom_xpos[aligned, :2], axis=0).max() + 2.0 * float(model.geom_rbound[aligned].max())
    resolution = max(resolution, extent / math.sqrt(MAX_GRID_CELLS) * 1.01, 1e-4)
    first = aligned[0]
    cos_yaw, sin_yaw = math.cos(yaw), math.sin(yaw)
    centre = data.geom_xpos[first, :2]
    # the first box's corner with the least grid coordinates, in the world
    half = np.abs(np.array([[cos_yaw, sin_yaw], [-sin_yaw, cos_yaw]]) @ data.geom_xmat[first].reshape(3, 3)[:2, :2]
                  ) @ model.geom_size[first, :2]
    corner = centre + np.array([[cos_yaw, -sin_yaw], [sin_yaw, cos_yaw]]) @ -half
    return float(corner[0]), float(corner[1]), yaw, resolution


def static_geoms(model: mujoco.MjModel) -> np.ndarray:
    """(ngeom,) bool: geoms that never move (the world body's and static bodies'), not planes."""
    body = model.geom_bodyid
    static = (model.body_weldid[body] == 0) & (model.body_mocapid[body] < 0)
    return static & (model.geom_type != mujoco.mjtGeom.mjGEOM_PLANE) & (model.geom_type != mujoco.mjtGeom.mjGEOM_HFIELD)


def _footprints(model, data, geoms, opaque, origin, yaw, resolution):
    """Each geom's footprint in grid cells (K, 4: u_min, v_min, u_max, v_max; the bounding box of
    its AABB's corners, exact for a box along the grid's axes) and which of them are opaque boxes
    standing upright along the grid's axes (K,) bool, with their z ranges (K, 2)."""
    cos_yaw, sin_yaw = math.cos(yaw), math.sin(yaw)
    grid_R_world = np.array([[cos_yaw, sin_yaw], [-sin_yaw, cos_yaw]])
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    rotations = data.geom_xmat[geoms].reshape(-1, 3, 3)
    local = model.geom_aabb[geoms, None, :3] + signs[None] * model.geom_aabb[geoms, None, 3:]
    corners = np.einsum("kij,kcj->kci", rotations, local) + data.geom_xpos[geoms, None, :]
    uv = (corners[:, :, :2] - origin) @ grid_R_world.T / resolution
    footprints = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
    turn = (np.arctan2(rotations[:, 1, 0], rotations[:, 0, 0]) - yaw) / (math.pi / 2)
    solid = (opaque[geoms] & (model.geom_type[geoms] == mujoco.mjtGeom.mjGEOM_BOX)
             & (rotations[:, 2, 2] >= VERTICAL_COS) & (np.abs(turn - np.round(turn)) <= 1e-9))
    z = data.geom_xpos[geoms, 2]
    z_range = np.column_stack([z - model.geom_size[geoms, 2], z + model.geom_size[geoms, 2]])
    return footprints, solid, z_range


def _cell_lists(footprints, solid, z_range, cullable, width, height):
    """The geoms listed in each cell (CSR: ``cell_start`` (cells + 1,), ``cell_entries``). A cell
    wholly inside an upright opaque box lists -(box number + 1) first, the box's z range in
    ``solid_z``: where a beam at the box's height stops (one array walked per cell, not three: the
    walk is memory-bound)."""
    cells_of, geoms_of = _cells_of_footprints(footprints, width, height)
    entries = cullable[geoms_of]
    boxes = np.flatnonzero(solid)
    inner = np.column_stack([np.ceil(footprints[boxes, :2] - 1e-6), np.floor(footprints[boxes, 2:] + 1e-6)])
    filled = np.all(inner[:, 2:] > inner[:, :2], axis=1)
    boxes, inner = boxes[filled], inner[filled]
    solid_cells, solid_of = _cells_of_footprints(inner, width, height)
    solid_z = np.vstack([z_range[boxes], np.zeros((1, 2))])
    cells_of = np.concatenate([cells_of, solid_cells])
    entries = np.concatenate([entries, -(solid_of + 1)])
    order = np.lexsort((entries, cells_of))  # negative (solid) entries first in each cell
    cells_of, entries = cells_of[order], entries[order]
    first = np.ones(len(cells_of), dtype=bool)
    first[1:] = (cells_of[1:] != cells_of[:-1]) | (entries[1:] >= 0)
    keep = (entries >= 0) | first  # one solid marker a cell
    cells_of, entries = cells_of[keep], entries[keep]
    cell_start = np.searchsorted(cells_of, np.arange(width * height + 1)).astype(np.int32)
    return cell_start, entries.astype(np.int32), solid_z


def _block_sums(footprints, width, height):
    """A summed-area table of the footprints' centres on BLOCK_CELLS blocks (offset by one)."""
    centres = ((footprints[:, :2] + footprints[:, 2:]) / 2.0 // BLOCK_CELLS).astype(int)
    counts = np.zeros((height // BLOCK_CELLS + 2, width // BLOCK_CELLS + 2), dtype=np.int64)
    np.add.at(counts, (centres[:, 1] + 1, centres[:, 0] + 1), 1)
    return counts.cumsum(axis=0).cumsum(axis=1)


def _cells_of_footprints(footprints, width, height):
    """(cell index, footprint index) of every cell each footprint overlaps (edges on a cell
    boundary, to rounding, do not take the cell beyond: the walk takes both cells there)."""
    lo = np.floor(footprints[:, :2] + 1e-9).astype(np.int64)
    hi = np.maximum(np.ceil(footprints[:, 2:] - 1e-9).astype(np.int64) - 1, lo)
    lo, hi = np.clip(lo, 0, [width - 1, height - 1]), np.clip(hi, 0, [width - 1, height - 1])
    counts = (hi[:, 0] - lo[:, 0] + 1) * (hi[:, 1] - lo[:, 1] + 1)
    owner = np.repeat(np.arange(len(footprints)), counts)
    within = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    span = (hi[:, 0] - lo[:, 0] + 1)[owner]
    cols = lo[owner, 0] + within % span
    rows = lo[owner, 1] + within // span
    return rows * width + cols, owner


@compiled.jit
def _geoms_within(block_sums, u, v, radius_cells):
    """The hideable geoms centred in the blocks the square of ``radius_cells`` about (u, v)
    touches (a summed-area table of BLOCK_CELLS blocks, offset by one)."""
    rows, cols = block_sums.shape
    low_col = min(max(int((u - radius_cells) // BLOCK_CELLS), 0), cols - 2)
    high_col = min(max(int((u + radius_cells) // BLOCK_CELLS) + 1, low_col + 1), cols - 1)
    low_row = min(max(int((v - radius_cells) // BLOCK_CELLS), 0), rows - 2)
    high_row = min(max(int((v + radius_cells) // BLOCK_CELLS) + 1, low_row + 1), rows - 1)
    return (block_sums[high_row, high_col] - block_sums[low_row, high_col] - block_sums[high_row, low_col]
            + block_sums[low_row, low_col])


@compiled.jit
def _beam_axis(du, dv):
    """0 / 1: along +u / -u, 2 / 3: along +v / -v (the major axis and its sense); -1: vertical (or
    not a direction: a NaN from a state gone wrong; the cells around the laser are all it takes)."""
    if not (math.isfinite(du) and math.isfinite(dv)) or (abs(du) < 1e-12 and abs(dv) < 1e-12):
        return -1
    if abs(du) >= abs(dv):
        return 0 if du > 0 else 1
    return 2 if dv > 0 else 3


@compiled.jit
def _cull(u0, v0, z0, directions, cos_yaw, sin_yaw, inv_resolution, cutoff, t_limit, width, height, clearance,
          solid_z, cell_start, cell_entries, seen, stamp, groups, cullable, saved, hidden_group, wedge_beams,
          big, block_sums, reach_cells, minimum_geoms):
    """Collect the geoms of every cell a beam crosses, up to where it is inside a box, and hide the
    other cullable geoms. Beams are walked a column at a time along their major axis, a wedge of
    up to ``wedge_beams`` neighbours at once (same major axis and sense): in each column the rows
    any of them can cross (the corners of the slopes' and the column's ranges, with a rounding
    margin) are taken; the wedge ends where every such cell is inside a box at the beams' heights
    (within the cutoff), splits in two where only some are, and jumps empty stretches by the
    clearance. A single beam ends where it passes through a box's cell. The walk also ends past
    ``t_limit`` along the beams or off the grid. Where fewer than ``minimum_geoms`` geoms lie
    within ``reach_cells`` (``block_sums``) nothing is hidden and the result is -1; else the
    number of geoms kept."""
    if _geoms_within(block_sums, u0, v0, reach_cells) < minimum_geoms:
        return -1
    beams = directions.shape[0]
    count = 0
    ran_out = False
    # the cells around the laser's: it may stand on a boundary (a cast from a box's face hits it at 0)
    home_col, home_row = int(math.floor(u0)), int(math.floor(v0))
    for row in range(max(home_row - 1, 0), min(home_row + 2, height)):
        for col in range(max(home_col - 1, 0), min(home_col + 2, width)):
            cell = row * width + col
            for k in range(cell_start[cell], cell_start[cell + 1]):
                g = cell_entries[k]
                if g >= 0 and seen[g] != stamp:
                    seen[g] = stamp
                    count += 1
    du = np.empty(beams)
    dv = np.empty(beams)
    axis = np.empty(beams, dtype=np.int64)
    for i in range(beams):
        du[i] = (cos_yaw * directions[i, 0] + sin_yaw * directions[i, 1]) * inv_resolution  # cells per metre
        dv[i] = (-sin_yaw * directions[i, 0] + cos_yaw * directions[i, 1]) * inv_resolution
        axis[i] = _beam_axis(du[i], dv[i])
    on_grid = 0.0 <= u0 < width and 0.0 <= v0 < height
    # work: (first beam, last beam, first column); a wedge that splits pushes its halves
    first = np.empty(2 * beams + 2, dtype=np.int64)
    last = np.empty(2 * beams + 2, dtype=np.int64)
    start = np.empty(2 * beams + 2, dtype=np.int64)
    top = 0
    i = beams - 1
    while i >= 0:  # pushed last to first: walked in order
        j = i
        if axis[i] >= 0 and on_grid:
            while j - 1 >= 0 and i - (j - 1) < wedge_beams and axis[j - 1] == axis[i]:
                j -= 1
        if axis[i] >= 0:
            first[top], last[top], start[top] = j, i, -1
            top += 1
        i = j - 1
    while top > 0:
        top -= 1
        lo, hi, column = first[top], last[top], start[top]
        on_u = axis[lo] <= 1
        step = 1 if axis[lo] == 0 or axis[lo] == 2 else -1
        m0, n0 = (u0, v0) if on_u else (v0, u0)
        major_stride, minor_stride = (1, width) if on_u else (width, 1)
        major_size, minor_size = (width, height) if on_u else (height, width)
        slope_low, slope_high = np.inf, -np.inf  # minor cells per major cell
        rate_low, rate_high = np.inf, -np.inf  # height per metre
        fast, slow = 0.0, np.inf  # major cells per metre
        ratio = np.inf  # major cells per cell travelled, the least
        for b in range(lo, hi + 1):
            dm, dn = (du[b], dv[b]) if on_u else (dv[b], du[b])
            slope = dn / dm
            slope_low, slope_high = min(slope_low, slope), max(slope_high, slope)
            rate_low, rate_high = min(rate_low, directions[b, 2]), max(rate_high, directions[b, 2])
            fast, slow = max(fast, abs(dm)), min(slow, abs(dm))
            ratio = min(ratio, abs(dm) / math.sqrt(du[b] * du[b] + dv[b] * dv[b]))
        t_end = t_limit
        if column < 0:
            if on_grid:
                column = int(math.floor(m0))
            else:  # one beam from off the grid: from where it enters (slab method)
                t_in, t_out = 0.0, t_limit
                for origin, d, size in ((u0, du[lo], width), (v0, dv[lo], height)):
                    if abs(d) < 1e-12:
                        if origin < 0.0 or origin >= size:
                            t_out = -1.0
                    else:
                        entry, leave = (0.0 - origin) / d, (size - origin) / d
                        if entry > leave:
                            entry, leave = leave, entry
                        t_in, t_out = max(t_in, entry), min(t_out, leave)
                if t_out < t_in:
                    continue
                dm_lo = du[lo] if on_u else dv[lo]
                column = min(max(int(math.floor(m0 + t_in * dm_lo)), 0), major_size - 1)
                t_end = t_out
        while 0 <= column < major_size:
            near = max(float(column), m0) if step > 0 else min(float(column + 1), m0)
            far = float(column + 1) if step > 0 else float(column)
            near_offset, far_offset = near - m0, far - m0
            t_near = abs(near_offset) / fast  # the least along any of the beams
            if t_near > t_end:
                ran_out = True  # past the cutoff without a stop: a big geom may be hit further on
                break
            t_far = abs(far_offset) / slow  # the most
            corners = (near_offset * slope_low, near_offset * slope_high, far_offset * slope_low,
                       far_offset * slope_high)
            minor_low, minor_high = n0 + min(corners), n0 + max(corners)
            row_low, row_high = int(math.floor(minor_low - 1e-6)), int(math.floor(minor_high + 1e-6))
            clipped = row_low < 0 or row_high >= minor_size
            row_low, row_high = max(row_low, 0), min(row_high, minor_size - 1)
            if row_low > row_high:
                break  # off the grid's side: the beams only go further off
            free = 255
            for minor in range(row_low, row_high + 1):
                free = min(free, clearance[column * major_stride + minor * minor_stride])
            if free > 0:  # nothing within ``free`` cells of any beam here: skip the columns in reach
                column += step * (int(free * ratio) + 1)
                continue
            heights = (t_near * rate_low, t_near * rate_high, t_far * rate_low, t_far * rate_high)
            z_low, z_high = z0 + min(heights), z0 + max(heights)
            blocked = not clipped and t_far <= cutoff  # every row a box's inside at the beams' heights
            some = False  # some row is
            for minor in range(row_low, row_high + 1):
                cell = column * major_stride + minor * minor_stride
                inside = False
                for k in range(cell_start[cell], cell_start[cell + 1]):
                    g = cell_entries[k]
                    if g < 0:
                        inside = solid_z[-g - 1, 0] <= z_low and z_high <= solid_z[-g - 1, 1]
                        if inside and hi == lo:  # one beam: through the cell, not along its edge
                            inside = (minor_high > minor + 1e-6 and minor_low < minor + 1.0 - 1e-6
                                      and t_far > t_near and t_far <= cutoff)
                    elif seen[g] != stamp:
                        seen[g] = stamp
                        count += 1
                some = some or inside
                blocked = blocked and inside
            if hi == lo:
                if some:
                    break
            elif blocked:
                break
            elif some:  # the wedge's edge meets a wall: its halves from this column on
                middle = (lo + hi) // 2
                first[top], last[top], start[top] = middle + 1, hi, column
                first[top + 1], last[top + 1], start[top + 1] = lo, middle, column
                top += 2
                break
            column += step
    if ran_out:
        for k in range(big.shape[0]):
            if seen[big[k]] != stamp:
                seen[big[k]] = stamp
                count += 1
    for k in range(cullable.shape[0]):  # ``saved`` holds each group, by position in cullable
        g = cullable[k]
        saved[k] = groups[g]
        if seen[g] != stamp:
            groups[g] = hidden_group
    return count


@compiled.jit
def _restore(groups, cullable, saved):
    for k in range(cullable.shape[0]):
        groups[cullable[k]] = saved[k]
