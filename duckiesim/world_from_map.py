"""A world from a ROS map: occupied cells extruded into walls, exactly.

``--world building.yaml`` loads the map (map_server semantics), covers its occupied cells exactly
with axis-aligned rectangles (so a 2000 x 2000 building map stays within a few thousand geoms),
extrudes each into a 0.5 m box, and puts the spawn site at the free spot farthest from any wall or
unknown cell. Unknown cells get no walls: the map says nothing about them.

The boxes stay on the world body (``walls="boxes"``). With MuJoCo 4.2 and the laser's culling
(``duckiesim.ray_culling``: the beams walk the map's own grid, so a cast tests only the walls they
can reach) a 720-beam scan of a 2,800-box building costs 2.0x the default world's (4.0.1: 5.50
ms, 29x), and with sleeping on (``duckiesim.world``) the physics step skips the static geoms'
kinematics: 14 us a step against 45 us for the same boxes grouped 64 to a static body by a k-d
split of their centres (``walls="bodies"``, kept as a measured option). ``duckiesim.laser_cost``
has the measurements. The world's obstacles (``world.World.obstacles``: drawing, mapping, clutter)
are read from the compiled model, the geoms of the world body and of static bodies alike.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from duckiesim import se2
from duckiesim.errors import MapError
from duckiesim.limits import MAX_WORLD_GEOMS
from duckiesim.maps import OccupancyGrid, free_spot, load_map, occupied_rectangles

WALL_HEIGHT = 0.5
SPAWN_CLEARANCE_M = 0.35  # the robot's footprint reaches 0.25 m from base_link, plus a margin
BODY_LEAF = 64  # boxes a body holds at most (measured: 16-512; 64 scans fastest, see laser_cost)
WALLS = ("boxes", "bodies")


def spec_from_map(yaml_path: Path | str, walls: str = "boxes") -> mujoco.MjSpec:
    """The world of a map: ``walls`` "boxes" (all on the world body, the default) or "bodies"
    (grouped into static bodies)."""
    if walls not in WALLS:
        raise ValueError(f"walls must be one of {WALLS}, got {walls!r}")
    grid = load_map(yaml_path, require_occupied=True)
    rectangles = occupied_rectangles(grid)
    if grid.origin[2] == 0.0:  # occupied_rectangles gives these in map: back to the grid's frame
        rectangles = rectangles - np.array([grid.origin[0], grid.origin[1]] * 2)
    if len(rectangles) > MAX_WORLD_GEOMS:
        raise MapError(f"{yaml_path}: its occupied cells make {len(rectangles):,} walls, more than the "
                       f"{MAX_WORLD_GEOMS:,} a world may have (a speckled map? clean it, or give it as --map "
                       f"of a world drawn in MJCF)")
    spawn_x, spawn_y = free_spot(grid, SPAWN_CLEARANCE_M, source=str(yaml_path))
    spec = mujoco.MjSpec()
    spec.modelname = Path(yaml_path).stem
    centre = se2.transform_points(grid.origin, np.array([[grid.width_m / 2, grid.height_m / 2]]))[0]
    half_diagonal = 0.5 * np.hypot(grid.width_m, grid.height_m)  # covers the map at any origin yaw
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE,
                            size=[half_diagonal + 1, half_diagonal + 1, 0.1], pos=[centre[0], centre[1], 0.0])
    groups = kd_groups(rectangles, BODY_LEAF) if walls == "bodies" else [np.arange(len(rectangles))]
    _add_walls(spec, grid, rectangles, groups, in_bodies=walls == "bodies")
    spec.worldbody.add_site(name="spawn", pos=[spawn_x, spawn_y, 0.0])
    return spec


def _add_walls(spec: mujoco.MjSpec, grid: OccupancyGrid, rectangles: np.ndarray, groups, in_bodies: bool) -> None:
    """One box per rectangle (in the grid's frame), named ``cells_<index>``, placed through the
    map's origin; each group of them in a static body posed at the group's middle (or all on the
    world body)."""
    yaw = grid.origin[2]
    quat = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    middles = 0.5 * (rectangles[:, :2] + rectangles[:, 2:])  # grid frame
    halves = 0.5 * (rectangles[:, 2:] - rectangles[:, :2])
    for number, index in enumerate(groups):
        if in_bodies:
            low, high = rectangles[index, :2].min(axis=0), rectangles[index, 2:].max(axis=0)
            anchor = 0.5 * (low + high)
            place = se2.transform_points(grid.origin, anchor[None])[0]
            parent = spec.worldbody.add_body(name=f"walls_{number}", pos=[place[0], place[1], 0.0], quat=quat)
            local, local_quat = middles[index] - anchor, [1.0, 0.0, 0.0, 0.0]
        else:
            parent, local_quat = spec.worldbody, quat
            local = se2.transform_points(grid.origin, middles[index])
        for i, (x, y), (hx, hy) in zip(index.tolist(), local.tolist(), halves[index].tolist()):
            parent.add_geom(name=f"cells_{i}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[x, y, WALL_HEIGHT / 2],
                            quat=local_quat, size=[hx, hy, WALL_HEIGHT / 2])


def kd_groups(rectangles: np.ndarray, leaf: int) -> list[np.ndarray]:
    """Indices of the rectangles in groups of at most ``leaf``: halved at the median of their
    centres along the longer side of each group's extent, recursively (compact groups, so that
    a body's bounding sphere is small)."""
    centres = 0.5 * (rectangles[:, :2] + rectangles[:, 2:])
    pending, groups = [np.arange(len(rectangles))], []
    while pending:
        index = pending.pop()
        if len(index) <= leaf:
            groups.append(index)
            continue
        spread = centres[index].max(axis=0) - centres[index].min(axis=0)
        order = index[np.argsort(centres[index, int(np.argmax(spread))], kind="stable")]
        pending += [order[len(order) // 2:], order[:len(order) // 2]]
    return groups
