"""A world from a ROS map: occupied cells extruded into walls, merged into rectangles.

``--world building.yaml`` loads the map (map_server semantics), covers its occupied cells exactly
with axis-aligned rectangles (so a 2000 x 2000 building map stays within a few thousand geoms),
extrudes each into a 0.5 m box, and puts the spawn site at the free spot farthest from any wall or
unknown cell. Unknown cells get no walls: the map says nothing about them.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from duckiesim import se2
from duckiesim.errors import MapError
from duckiesim.limits import MAX_WORLD_GEOMS
from duckiesim.maps import free_spot, load_map, occupied_rectangles

WALL_HEIGHT = 0.5
SPAWN_CLEARANCE_M = 0.35  # the robot's footprint reaches 0.25 m from base_link, plus a margin


def spec_from_map(yaml_path: Path | str) -> mujoco.MjSpec:
    grid = load_map(yaml_path, require_occupied=True)
    spec = mujoco.MjSpec()
    spec.modelname = Path(yaml_path).stem
    x0, y0, yaw = grid.origin
    centre = se2.transform_points(grid.origin, np.array([[grid.width_m / 2, grid.height_m / 2]]))[0]
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE,
                            size=[grid.width_m / 2 + 1, grid.height_m / 2 + 1, 0.1],
                            pos=[centre[0], centre[1], 0.0])
    rectangles = occupied_rectangles(grid)
    if len(rectangles) > MAX_WORLD_GEOMS:
        raise MapError(f"{yaml_path}: its occupied cells make {len(rectangles):,} walls, more than the "
                       f"{MAX_WORLD_GEOMS:,} a world may have (a speckled map? clean it, or give it as --map "
                       f"of a world drawn in MJCF)")
    # with a rotated origin the rectangles are in the grid's own frame: place them through it
    grid_frame = yaw != 0.0
    quat = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    for index, (x_min, y_min, x_max, y_max) in enumerate(rectangles):
        middle = np.array([[0.5 * (x_min + x_max), 0.5 * (y_min + y_max)]])
        if grid_frame:
            middle = se2.transform_points(grid.origin, middle)
        spec.worldbody.add_geom(name=f"cells_{index}", type=mujoco.mjtGeom.mjGEOM_BOX,
                                pos=[middle[0, 0], middle[0, 1], WALL_HEIGHT / 2], quat=quat,
                                size=[0.5 * (x_max - x_min), 0.5 * (y_max - y_min), WALL_HEIGHT / 2])
    spawn_x, spawn_y = free_spot(grid, SPAWN_CLEARANCE_M, source=str(yaml_path))
    spec.worldbody.add_site(name="spawn", pos=[spawn_x, spawn_y, 0.0])
    return spec
