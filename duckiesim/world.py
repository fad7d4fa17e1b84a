"""Worlds: an MJCF file (or a ROS map) plus the robot, composed into one MuJoCo model.

The URDF becomes an MjSpec with a free joint on its root link, attached into the world at the start
pose under the prefix ``<robot name>/``. Wheels get velocity actuators with the plugin's torque
limit; their collision becomes a sphere of the wheel radius (a wide cylinder makes two edge
contacts that scrub when turning); links the description marks frictionless (the caster) get zero
friction. Every robot geom goes into ``ROBOT_GEOM_GROUP`` so that the laser can ignore it.
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from duckiesim import limits, resources, se2
from duckiesim.errors import WorldError
from duckiesim.robot import RobotDescription

ROBOT_GEOM_GROUP = 5
# Contact bits: the world's obstacles (MuJoCo's default contype = conaffinity = 1), its floor
# planes, the robot's parts. The robot meets both, never itself; its wheels meet the floor as
# spheres and obstacles as described.
OBSTACLE_BIT, FLOOR_BIT, ROBOT_CONTYPE = 1, 4, 2
MIN_TIMESTEP_S = 1e-5  # a world's physics step: smaller ones make a scan cost millions of steps
# The wheels' velocity servos: kv = bandwidth x the robot's mass x wheel radius^2 (the inertia the
# wheel drives through the floor), so a 1 kg robot on 33 mm wheels gets a servo as soft as its
# size needs (a fixed 20 N m s/rad made such a robot hop and pitch 40 degrees; mybot, 15.7 kg on
# 0.1 m wheels, tracks within 1 mm at any kv from 2 to 20).
WHEEL_SERVO_BANDWIDTH = 25.0  # 1/s
WHEEL_CONTACT_TIMECONST_S = 0.004  # twice the largest physics step


@dataclass(frozen=True)
class Obstacle:
    """A world geom's footprint at laser height, for ground truth (maps, checks, drawing)."""

    name: str
    kind: str  # "box" | "cylinder" | "sphere"
    center_xy: np.ndarray
    yaw: float
    half_size_xy: np.ndarray  # box half extents, or (radius, radius)

    def polygon(self) -> np.ndarray:
        """(4, 2) corners of a box in map (counter-clockwise)."""
        hx, hy = self.half_size_xy
        corners = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
        return se2.transform_points((*self.center_xy, self.yaw), corners)


@dataclass
class World:
    """A compiled MuJoCo model of one world with one robot in it."""

    name: str
    source: str
    model: mujoco.MjModel
    spawn_map_T_base: np.ndarray
    obstacles: list[Obstacle] = field(default_factory=list)
    routes: dict = field(default_factory=dict)
    robot_prefix: str = ""
    removable: tuple[str, ...] = ()  # obstacles world_changes.remove_fraction may take: not floor, not walls
    robot_reach_m: float = 0.0  # how far the robot's body reaches from base_link, in the plane

    def body_id(self, link: str) -> int:
        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, self.robot_prefix + link)

    def joint_id(self, joint: str) -> int:
        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, self.robot_prefix + joint)


def resolve_world(world: str | Path | None) -> Path:
    """A shipped world's name or a path to an MJCF file (or a ROS map yaml)."""
    if world is None:
        world = "default"
    if not str(world).strip():
        raise WorldError(f"world: empty name (shipped: {', '.join(resources.shipped_worlds())}; or give a path)")
    path = Path(world)
    if path.suffix or path.exists():
        if path.is_dir():
            raise WorldError(f"{path}: is a folder, not a world file")
        if path.exists() and not path.is_file():
            raise WorldError(f"{path}: not a regular file (a world file must be one)")
        if not path.is_file():
            raise WorldError(f"{path}: world file not found")
        if path.stat().st_size > limits.MAX_XML_BYTES:
            raise WorldError(f"{path}: larger than {limits.MAX_XML_BYTES // 2**20} MB")
        return path
    shipped = resources.worlds_dir() / f"{world}.xml"
    if not shipped.is_file():
        raise WorldError(f"unknown world '{world}' (shipped: {', '.join(resources.shipped_worlds())}; or give a path)")
    return shipped


def _load_world_spec(path: Path) -> mujoco.MjSpec:
    if path.suffix in (".yaml", ".yml"):
        from duckiesim.world_from_map import spec_from_map

        return spec_from_map(path)
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as error:
        raise WorldError(f"{path}: not an MJCF world (XML error: {error})") from None
    if root.tag != "mujoco":
        raise WorldError(f"{path}: not an MJCF world (root element <{root.tag}>, expected <mujoco>)")
    _check_mjcf(root, path)
    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except Exception as error:  # mujoco raises ValueError with the parser's message
        raise WorldError(f"{path}: MJCF error: {str(error).strip().splitlines()[0]}") from None
    geoms = len(spec.geoms)
    if geoms > limits.MAX_WORLD_GEOMS:  # with its includes
        raise WorldError(f"{path}: {geoms:,} geoms, above the {limits.MAX_WORLD_GEOMS:,} a world may have")
    return spec


# Numeric attributes of MJCF elements that place or size things (MuJoCo itself takes NaN with a
# warning, and a NaN geom then "contains" every start).
_MJCF_NUMBERS = ("pos", "size", "quat", "euler", "axisangle", "xyaxes", "zaxis", "fromto", "mass", "timestep")


def _geom_count(element: ET.Element) -> int:
    """Geoms the element makes, with <replicate count=N> multiplying what it holds."""
    total = 0
    for child in element:
        if child.tag == "geom":
            total += 1
        elif child.tag == "replicate":
            try:
                count = max(int(child.get("count", "1")), 0)
            except ValueError:
                count = 1  # MuJoCo's parser says what is wrong with it
            total += count * _geom_count(child)
        elif child.tag != "default":
            total += _geom_count(child)
        if total > limits.MAX_WORLD_GEOMS:
            return total
    return total


def _check_mjcf(root: ET.Element, path: Path) -> None:
    """Before MuJoCo parses it: every placing or sizing number finite, and the geom count within
    limits.MAX_WORLD_GEOMS (MuJoCo's time to add geoms grows faster than their number)."""
    for element in root.iter():
        for attribute in _MJCF_NUMBERS:
            text = element.get(attribute)
            if text is None:
                continue
            for word in text.split():
                try:
                    value = float(word)
                except ValueError:
                    continue  # not a number: MuJoCo's own message says so
                if not np.isfinite(value):
                    name = f" name='{element.get('name')}'" if element.get("name") else ""
                    raise WorldError(f"{path}: <{element.tag}{name}> {attribute}='{text.strip()[:60]}' "
                                     f"must be finite numbers")
    for element in root.iter():  # what MuJoCo would allocate for generated assets and elements
        sizes = {"texture": (("width", "height"), limits.MAX_GRID_CELLS, "texels"),
                 "hfield": (("nrow", "ncol"), limits.MAX_GRID_CELLS, "cells"),
                 "flexcomp": (("count",), limits.MAX_WORLD_GEOMS, "elements"),
                 "composite": (("count",), limits.MAX_WORLD_GEOMS, "elements")}.get(element.tag)
        if sizes is None:
            continue
        attributes, limit, unit = sizes
        product = 1.0
        for attribute in attributes:
            for word in (element.get(attribute) or "").split():
                try:
                    product *= max(float(word), 1.0)
                except ValueError:
                    pass  # MuJoCo's parser says what is wrong with it
        if product > limit:
            name = f" name='{element.get('name')}'" if element.get("name") else ""
            raise WorldError(f"{path}: <{element.tag}{name}> makes {product:.3g} {unit}, more than the {limit:,} "
                             f"a world may have")
    geoms = _geom_count(root)
    if geoms > limits.MAX_WORLD_GEOMS:
        raise WorldError(f"{path}: more than the {limits.MAX_WORLD_GEOMS:,} geoms a world may have")


def _spawn_pose(spec: mujoco.MjSpec) -> np.ndarray:
    site = spec.site("spawn")
    if site is None:
        return np.zeros(3)
    quat = np.asarray(site.quat, dtype=float)
    if site.alt.type == mujoco.mjtOrientation.mjORIENTATION_EULER:
        yaw = float(np.deg2rad(site.alt.euler[2]) if spec.compiler.degree else site.alt.euler[2])
    else:
        yaw = float(se2.quaternion_to_yaw([quat[1], quat[2], quat[3], quat[0]]))
    return np.array([site.pos[0], site.pos[1], se2.wrap_angle(yaw)])


def _robot_spec(robot: RobotDescription) -> tuple[mujoco.MjSpec, float]:
    """The robot as an MjSpec, and its mass; compiled alone first, so that its faults (a missing
    mesh, a bad inertia) are blamed on its description, not on the world it is put in."""
    from duckiesim.errors import RobotDescriptionError

    where = robot.source or f"robot '{robot.name}'"
    urdf = robot.mujoco_urdf or robot.urdf
    try:
        mujoco.MjSpec.from_string(urdf).compile()  # as described: its own faults first
        # free, so that the root and what is fixed to it are not welded into the world (and lost to the
        # sum); a fresh spec, as compiling fuses the first one's static bodies away
        probe = mujoco.MjSpec.from_string(urdf)
        probe.worldbody.first_body().add_freejoint()
        mass = float(probe.compile().body_mass.sum())
        spec = mujoco.MjSpec.from_string(urdf)
    except Exception as error:
        raise RobotDescriptionError(f"{where}: MuJoCo rejects the robot: {_first_line(error)}") from None
    spec.compiler.fusestatic = True
    spec.compiler.discardvisual = True
    root = spec.worldbody.first_body()
    if root is None or root.name != robot.root_link:
        raise WorldError(f"robot '{robot.name}': root link '{robot.root_link}' missing after URDF import")
    root.add_freejoint(name="root")
    for body in spec.bodies:
        for geom in body.geoms:
            geom.group = ROBOT_GEOM_GROUP
            # Collide with the world's obstacles and floor but never with the robot's own parts.
            geom.contype, geom.conaffinity = ROBOT_CONTYPE, OBSTACLE_BIT | FLOOR_BIT
            if body.name in robot.wheel_links:
                geom.conaffinity = OBSTACLE_BIT  # the wheel as described meets obstacles, not the floor
            elif body.name in robot.frictionless_links:
                # Contacts take the max friction of the pair unless one geom has priority.
                geom.friction = [0.0, 0.0, 0.0]
                geom.condim = 1
                geom.priority = 1
        if body.name in robot.wheel_links:
            # A sphere of the wheel radius touches the floor at one point (a wide cylinder makes two
            # edge contacts that scrub when turning); it meets nothing else, so the robot is no wider.
            # A stiff contact (time constant 2 physics steps): a soft one lets a light robot's wheels sink
            # 0.3 mm into the floor, and the rolling radius shrinks by as much (0.6% of odometry on 33 mm wheels).
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[robot.wheel_radius, 0, 0], pos=[0, 0, 0],
                          friction=[1.0, 0.005, 0.0001], condim=3, group=ROBOT_GEOM_GROUP, contype=ROBOT_CONTYPE,
                          conaffinity=FLOOR_BIT, mass=0.0, solref=[WHEEL_CONTACT_TIMECONST_S, 1.0])
    return spec, mass


def check_robot(robot: RobotDescription) -> None:
    """What building a world with this robot would refuse of the robot itself (MuJoCo's compiler)."""
    _robot_spec(robot)


def _first_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return text[0] if text else type(error).__name__


def _obstacles(model: mujoco.MjModel, data: mujoco.MjData, laser_height: float) -> list[Obstacle]:
    obstacles = []
    for geom_id in range(model.ngeom):
        body = model.geom_bodyid[geom_id]
        if model.body_weldid[body] != 0 or model.body_mocapid[body] >= 0 or model.geom_group[geom_id] == ROBOT_GEOM_GROUP:
            continue  # moving things (the robot, people) are no part of the world's fixed geometry
        kind = model.geom_type[geom_id]
        center = data.geom_xpos[geom_id]
        rotation = data.geom_xmat[geom_id].reshape(3, 3)
        size = model.geom_size[geom_id]
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom_id) or f"geom{geom_id}"
        yaw = float(np.arctan2(rotation[1, 0], rotation[0, 0]))
        if kind == mujoco.mjtGeom.mjGEOM_BOX:
            if abs(center[2] - laser_height) <= size[2]:
                obstacles.append(Obstacle(name, "box", center[:2].copy(), yaw, size[:2].copy()))
        elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
            if abs(center[2] - laser_height) <= size[1]:
                obstacles.append(Obstacle(name, "cylinder", center[:2].copy(), 0.0, np.array([size[0], size[0]])))
        elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            dz = abs(center[2] - laser_height)
            if dz < size[0]:
                radius = float(np.sqrt(size[0] ** 2 - dz**2))
                obstacles.append(Obstacle(name, "sphere", center[:2].copy(), 0.0, np.array([radius, radius])))
    return obstacles


def _routes(path: Path) -> dict:
    routes_file = path.with_suffix(".routes.yaml")
    if not routes_file.is_file():
        return {}
    from duckiesim import yamlio

    routes = yamlio.load(routes_file, WorldError, "routes file") or {}
    if not isinstance(routes, dict):
        raise WorldError(f"{routes_file}: expected a mapping of route names")
    return routes


def build_world(robot: RobotDescription, world: str | Path | None = None,
                start: np.ndarray | None = None, remove_geoms: tuple[str, ...] = (),
                add_obstacles: tuple = (), move_geoms: dict | None = None, people: int = 0,
                person_radius: float = 0.2, doors: tuple = ()) -> World:
    """Compose the world and the robot at ``start`` (default: the world's spawn pose).

    ``remove_geoms`` (names) / ``add_obstacles`` (``config.ExtraObstacle``) / ``move_geoms`` (name
    -> (dx, dy, dyaw) in the geom's body frame) change the world without changing its map
    (experiments); ``people`` walking cylinders become mocap bodies ``person_K`` (crowd.py moves them),
    ``doors`` (``config.Door``) sliding panels ``door_NAME`` (doors.py).
    """
    path = resolve_world(world)
    spec = _load_world_spec(path)
    if not spec.option.timestep >= MIN_TIMESTEP_S:
        raise WorldError(f"{path}: <option timestep> {spec.option.timestep:g} s must be at least {MIN_TIMESTEP_S:g} s "
                         f"(duckiesim then steps at most 2 ms)")
    spawn = _spawn_pose(spec)
    map_T_base = spawn if start is None else np.asarray(start, dtype=float)
    for name in remove_geoms:
        geom = spec.geom(name)
        if geom is None:
            raise WorldError(f"{path}: no geom named '{name}' to remove")
        spec.delete(geom)
    for extra in add_obstacles:
        if spec.geom(extra.name) is not None:
            raise WorldError(f"{path}: world_changes.add: obstacle '{extra.name}': the world has a geom of that "
                             f"name already")
        _add_obstacle(spec, extra)
    for name, offset in (move_geoms or {}).items():
        _move_geom(spec, path, name, offset)
    for index in range(people):
        from duckiesim.crowd import PERSON_HEIGHT_M

        body = spec.worldbody.add_body(name=f"person_{index}", mocap=True, pos=[0.0, 0.0, -10.0])
        body.add_geom(name=f"person_{index}", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                      size=[person_radius, PERSON_HEIGHT_M / 2, 0.0], pos=[0.0, 0.0, PERSON_HEIGHT_M / 2])
    for door in doors:
        from duckiesim.doors import DOOR_HEIGHT_M, DOOR_THICKNESS_M

        if spec.body(f"door_{door.name}") is not None or spec.geom(f"door_{door.name}") is not None:
            raise WorldError(f"{path}: world_changes.doors: door '{door.name}': the world has a door_{door.name} already")
        body = spec.worldbody.add_body(name=f"door_{door.name}", mocap=True, pos=[door.x, door.y, 0.0],
                                       quat=[np.cos(door.yaw / 2), 0.0, 0.0, np.sin(door.yaw / 2)])
        body.add_geom(name=f"door_{door.name}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[0.0, 0.0, DOOR_HEIGHT_M / 2],
                      size=[door.width_m / 2, DOOR_THICKNESS_M / 2, DOOR_HEIGHT_M / 2])
    if not any(g.type == mujoco.mjtGeom.mjGEOM_PLANE for g in spec.worldbody.geoms):
        spec.worldbody.add_geom(name="duckiesim_floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 1])
    for geom in spec.geoms:
        if geom.type == mujoco.mjtGeom.mjGEOM_PLANE:
            geom.contype, geom.conaffinity = FLOOR_BIT, FLOOR_BIT
    prefix = f"{robot.name}/"
    # the root link where the wheels stand on the floor (z = 0), wherever the description puts it
    frame = spec.worldbody.add_frame(pos=[map_T_base[0], map_T_base[1], -robot.wheel_bottom_z],
                                     quat=[np.cos(map_T_base[2] / 2), 0, 0, np.sin(map_T_base[2] / 2)])
    robot_spec, robot_mass = _robot_spec(robot)
    spec.attach(robot_spec, frame=frame, prefix=prefix)
    servo_gain = WHEEL_SERVO_BANDWIDTH * robot_mass * robot.wheel_radius ** 2
    for joint in (robot.left_wheel_joint, robot.right_wheel_joint):
        actuator = spec.add_actuator(name=f"{prefix}{joint}_velocity", target=f"{prefix}{joint}",
                                     trntype=mujoco.mjtTrn.mjTRN_JOINT)
        actuator.set_to_velocity(kv=servo_gain)
        actuator.forcelimited = True
        actuator.forcerange = [-robot.max_wheel_torque, robot.max_wheel_torque]
    spec.option.timestep = min(spec.option.timestep, 0.002)
    # The velocity servos' damping (kv) taken implicitly: on a light wheel (a 30 g tyre, 2e-5 kg m^2)
    # the explicit Euler step is unstable at any kv that holds the speed under load.
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    # Sleeping on, with no tree ever allowed to sleep: MuJoCo then skips the static bodies in
    # every step's kinematics (a 2,800-box map world: 24 -> 2 us a step), and nothing that moves
    # is ever frozen.
    spec.option.enableflags |= mujoco.mjtEnableBit.mjENBL_SLEEP
    try:
        model = spec.compile()
    except Exception as error:
        raise WorldError(f"{path}: does not compile with the robot: {str(error).strip().splitlines()[0]}") from None
    model.tree_sleep_policy[:] = mujoco.mjtSleepPolicy.mjSLEEP_NEVER
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    obstacles = _obstacles(model, data, float(robot.base_T_laser_3d[2, 3]))
    for obstacle in obstacles:
        reach = np.abs(obstacle.center_xy).max() + np.abs(obstacle.half_size_xy).max()
        if not reach <= limits.MAX_COORDINATE_M:
            raise WorldError(f"{path}: geom '{obstacle.name}' reaches {reach:.3g} m from the origin; a world must "
                             f"lie within {limits.MAX_COORDINATE_M:g} m of it")
    result = World(name=path.stem, source=str(path), model=model, spawn_map_T_base=map_T_base,
                   obstacles=obstacles, routes=_routes(path), robot_prefix=prefix,
                   removable=_removable(spec, obstacles, {extra.name for extra in add_obstacles}),
                   robot_reach_m=_robot_reach(model, data, prefix + robot.root_link))
    _check_start_is_free(result, data, map_T_base)
    return result


def _removable(spec: mujoco.MjSpec, obstacles: list[Obstacle], added: set[str]) -> tuple[str, ...]:
    """The world's own obstacles at laser height that are not walls (default class or name
    ``wall...``): what world_changes.remove_fraction chooses from."""
    names = []
    for obstacle in obstacles:
        geom = spec.geom(obstacle.name)
        if geom is None or obstacle.name in added:
            continue
        classname = geom.classname.name if geom.classname is not None else ""
        if not (classname.lower().startswith("wall") or obstacle.name.lower().startswith("wall")):
            names.append(obstacle.name)
    return tuple(names)


def _robot_reach(model: mujoco.MjModel, data: mujoco.MjData, root_body: str) -> float:
    """The largest planar distance from the root link's origin to the robot's geoms (each its
    bounding sphere)."""
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, root_body)
    robot = model.geom_group == ROBOT_GEOM_GROUP
    if root < 0 or not robot.any():
        return 0.0
    offsets = np.linalg.norm(data.geom_xpos[robot, :2] - data.xpos[root, :2], axis=1)
    return float(np.max(offsets + model.geom_rbound[robot]))


CLUTTER_STREAM = 0x636C7574  # "clut": the world's random changes draw from SeedSequence(seed, spawn_key=(this,))
CLUTTER_BATCH = 256  # candidate places tried at once ...
CLUTTER_BATCHES = 40  # ... and batches before an object is given up on


def draw_world_changes(world: World, changes, seed: int, route_xy: np.ndarray | None = None,
                       keep_clear_xy=()) -> tuple[tuple[str, ...], tuple]:
    """``changes``' (a ``config.WorldChanges``) remove and add lists, with what its
    ``remove_fraction`` and ``clutter`` draw from ``seed`` added; ``world`` is built with the
    explicit ones. The draw has a stream of its own (the sensors' noise is the same with and
    without it). Clutter lands in the free region the robot's start and route are in, its
    bounding circle ``min_clearance_m`` from every remaining wall, obstacle and other clutter,
    and ``robot_reach_m + route_clearance_m`` from the polyline ``route_xy`` and from each of
    ``keep_clear_xy`` (the start, a kidnap's target)."""
    from duckiesim.config import ExtraObstacle
    from duckiesim.errors import ConfigError
    from duckiesim.maps import rasterize_polygons, signed_distance

    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(CLUTTER_STREAM,)))
    remove = tuple(changes.remove)
    if changes.remove_fraction > 0:
        count = int(np.floor(changes.remove_fraction * len(world.removable) + 0.5))
        chosen = np.sort(rng.choice(len(world.removable), size=count, replace=False))
        remove += tuple(world.removable[i] for i in chosen)
    clutter = changes.clutter
    if clutter is None or clutter.count == 0:
        return remove, tuple(changes.add)
    kept = [o for o in world.obstacles if o.name not in remove]
    if not kept:
        raise ConfigError(f"world_changes.clutter: {world.source} has no wall or obstacle left to place it within")
    polygons, circles = obstacle_shapes(kept)
    low, high = obstacle_bounds(kept)
    grid = rasterize_polygons(polygons, circles, 0.05, (*(low - 0.5), *(high + 0.5)))
    from scipy import ndimage

    labels, _ = ndimage.label(grid.free)
    keep_clear = np.asarray(keep_clear_xy, dtype=float).reshape(-1, 2)
    route = keep_clear[:1] if route_xy is None or len(route_xy) == 0 else np.asarray(route_xy, dtype=float)
    segments = (route, route) if len(route) == 1 else (route[:-1], route[1:])

    def region(points):  # the free region (label) each point is in, 0 for none
        rows, cols = grid.world_to_cell(points)
        inside = grid.in_bounds(rows, cols)
        found = np.zeros(len(points), dtype=int)
        found[inside] = labels[rows[inside], cols[inside]]
        return found

    starts = region(np.vstack([keep_clear, route]))
    starts = starts[starts > 0]
    if not len(starts):
        raise ConfigError(f"world_changes.clutter: the start is not in the free space of {world.source}")
    free_region = np.bincount(starts).argmax()  # the robot's region: where most of its route is

    def distance_to_route(points):
        a, b = segments
        ab = b - a
        length2 = np.maximum((ab ** 2).sum(axis=1), 1e-12)
        rel = points[:, None, :] - a[None]
        t = np.clip((rel * ab).sum(axis=-1) / length2, 0.0, 1.0)
        return np.linalg.norm(rel - t[..., None] * ab, axis=-1).min(axis=1)

    shapes = []  # (kind, size, yaw, bounding radius), all drawn before any is placed
    for _ in range(clutter.count):
        kind = str(clutter.kinds[int(rng.integers(len(clutter.kinds)))])
        if kind == "box":
            size = tuple(float(v) for v in rng.uniform(*clutter.size, size=2))
            shapes.append((kind, size, float(rng.uniform(-np.pi, np.pi)), float(np.hypot(*size))))
        else:
            radius = float(rng.uniform(*clutter.size))
            shapes.append((kind, (radius, radius), 0.0, radius))
    added, centres, bounds = {}, np.zeros((0, 2)), np.zeros(0)
    for placed, index in enumerate(sorted(range(clutter.count), key=lambda i: -shapes[i][3])):  # largest first
        kind, size, yaw, bound = shapes[index]
        for _ in range(CLUTTER_BATCHES):
            points = rng.uniform(low, high, size=(CLUTTER_BATCH, 2))
            good = region(points) == free_region
            good &= signed_distance(points, polygons, circles) >= bound + clutter.min_clearance_m
            off_route = bound + world.robot_reach_m + clutter.route_clearance_m
            good &= distance_to_route(points) >= off_route
            if len(keep_clear):
                good &= np.linalg.norm(points[:, None] - keep_clear[None], axis=-1).min(axis=1) >= off_route
            if len(centres):
                gaps = np.linalg.norm(points[:, None] - centres[None], axis=-1) - bounds[None] - bound
                good &= gaps.min(axis=1) >= clutter.min_clearance_m
            if good.any():
                x, y = (float(v) for v in points[np.argmax(good)])
                break
        else:
            raise ConfigError(f"world_changes.clutter: room for only {placed} of {clutter.count} objects in "
                              f"{world.source} off the route: give fewer or smaller ones, or smaller clearances")
        added[index] = ExtraObstacle(name=f"clutter_{index}", x=x, y=y, kind=kind, size=size, yaw=yaw)
        centres, bounds = np.vstack([centres, [[x, y]]]), np.append(bounds, bound)
    return remove, tuple(changes.add) + tuple(added[i] for i in range(clutter.count))


def _move_geom(spec: mujoco.MjSpec, path: Path, name: str, offset) -> None:
    geom = spec.geom(name)
    if geom is None:
        raise WorldError(f"{path}: world_changes.move: no geom named '{name}'")
    dx, dy, dyaw = (float(v) for v in offset)
    geom.pos = [geom.pos[0] + dx, geom.pos[1] + dy, geom.pos[2]]
    if not dyaw:
        return
    if geom.alt.type == mujoco.mjtOrientation.mjORIENTATION_EULER and not np.any(geom.alt.euler[:2]):
        # a turn about z only (a planar obstacle's): the turn adds to it, in the file's unit
        geom.alt.euler = [0.0, 0.0, geom.alt.euler[2] + (np.degrees(dyaw) if spec.compiler.degree else dyaw)]
    elif geom.alt.type != mujoco.mjtOrientation.mjORIENTATION_QUAT:
        raise WorldError(f"{path}: world_changes.move: geom '{name}' has its orientation as "
                         f"{geom.alt.type.name.split('_')[-1].lower()}: move it by dx, dy only")
    else:
        turn = np.array([np.cos(dyaw / 2), 0.0, 0.0, np.sin(dyaw / 2)])
        result = np.zeros(4)
        mujoco.mju_mulQuat(result, turn, np.asarray(geom.quat, dtype=float))
        geom.quat = result


def _add_obstacle(spec: mujoco.MjSpec, extra) -> None:
    """A 0.6 m tall box or cylinder standing on the floor."""
    box = extra.kind == "box"
    spec.worldbody.add_geom(name=extra.name, type=mujoco.mjtGeom.mjGEOM_BOX if box else mujoco.mjtGeom.mjGEOM_CYLINDER,
                            pos=[extra.x, extra.y, 0.3],
                            size=[extra.size[0], extra.size[1], 0.3] if box else [extra.size[0], 0.3, 0.0],
                            quat=[np.cos(extra.yaw / 2), 0.0, 0.0, np.sin(extra.yaw / 2)])


def _check_start_is_free(world: World, data: mujoco.MjData, map_T_base: np.ndarray) -> None:
    """A start inside an obstacle is a user error, found through MuJoCo's own contacts."""
    model = world.model
    for contact in data.contact[: data.ncon]:
        groups = {model.geom_group[contact.geom1], model.geom_group[contact.geom2]}
        kinds = {model.geom_type[contact.geom1], model.geom_type[contact.geom2]}
        if ROBOT_GEOM_GROUP in groups and len(groups) == 2 and mujoco.mjtGeom.mjGEOM_PLANE not in kinds:
            other = contact.geom1 if model.geom_group[contact.geom1] != ROBOT_GEOM_GROUP else contact.geom2
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, other) or f"geom {other}"
            x, y, yaw = map_T_base
            raise WorldError(f"{world.source}: start {x:g},{y:g},{yaw:g} puts the robot inside obstacle '{name}'")


def obstacle_shapes(obstacles: list[Obstacle]) -> tuple[list[np.ndarray], list[tuple[float, float, float]]]:
    """(polygons, circles) of the obstacles at laser height, as duckiesim.maps takes them."""
    polygons = [o.polygon() for o in obstacles if o.kind == "box"]
    circles = [(float(o.center_xy[0]), float(o.center_xy[1]), float(o.half_size_xy[0]))
               for o in obstacles if o.kind != "box"]
    return polygons, circles


def reference_grid(world: World, resolution: float = 0.02, margin: float = 0.5, seen_from=None):
    """An occupancy grid rasterized from the world's true geometry (a reference, not a SLAM map).

    ``seen_from`` (x, y): the free space not connected to that point becomes unknown, as a map a
    laser built from there would have it: the outside of a closed room is not free space the robot
    saw, and the walls' outer faces are no surfaces it can meet (beside the inner ones, 0.1 m away,
    they would blur every wall's line)."""
    from duckiesim.maps import rasterize_polygons

    from duckiesim.errors import MapError

    polygons, circles = obstacle_shapes(world.obstacles)
    if not polygons and not circles:
        raise WorldError(f"{world.source}: no obstacle at the laser's height, nothing to localize against "
                         f"(add walls, give --map MAP.yaml, or use --localizer none)")
    low, high = obstacle_bounds(world.obstacles)
    low, high = low - margin, high + margin
    cells = np.prod(np.ceil((high - low) / resolution))
    if cells > limits.MAX_GRID_CELLS:
        raise MapError(f"{world.source}: the world spans {high[0] - low[0]:.4g} x {high[1] - low[1]:.4g} m: a "
                       f"{resolution:g} m grid of it would have {cells:.3g} cells, more than "
                       f"{limits.MAX_GRID_CELLS:.3g}; give a map (--map MAP.yaml) or make the world smaller")
    grid = rasterize_polygons(polygons, circles, resolution, (*low, *high))
    if seen_from is None:
        return grid
    from scipy import ndimage

    labels, _ = ndimage.label(grid.free, structure=np.ones((3, 3), dtype=bool))
    rows, cols = grid.world_to_cell(np.asarray(seen_from, dtype=float)[None, :2])
    if not grid.in_bounds(rows, cols)[0] or labels[rows[0], cols[0]] == 0:
        return grid  # a start outside the free space is refused elsewhere, with its own message
    occupancy = np.where(grid.free & (labels != labels[rows[0], cols[0]]), -1, grid.occupancy)
    return dataclasses.replace(grid, occupancy=occupancy.astype(np.int8))


def obstacle_bounds(obstacles: list[Obstacle]) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) corners of the box holding every obstacle's footprint."""
    polygons, circles = obstacle_shapes(obstacles)
    extents = [p for p in polygons] + [np.array([[cx - r, cy - r], [cx + r, cy + r]]) for cx, cy, r in circles]
    corners = np.vstack(extents)
    return corners.min(axis=0), corners.max(axis=0)


def clear_distance_ahead(world: World, footprint_xy: np.ndarray, map_T_base: np.ndarray, reach_m: float = 20.0,
                         step_m: float = 0.005) -> float:
    """How far the robot (its footprint polygon, in the base frame) can drive straight ahead from
    ``map_T_base`` before it touches an obstacle (``reach_m`` if nothing is in the way)."""
    from duckiesim.maps import signed_distance

    polygons, circles = obstacle_shapes(world.obstacles)
    if not polygons and not circles:
        return reach_m
    steps = np.arange(0.0, reach_m, step_m)
    x, y, yaw = map_T_base
    heading = np.array([np.cos(yaw), np.sin(yaw)])
    corners = se2.transform_points(map_T_base, np.asarray(footprint_xy, dtype=float))
    # the footprint's edges sampled (a wall corner can meet an edge between two corners)
    edges = np.vstack([corners + t * (np.roll(corners, -1, axis=0) - corners) for t in np.linspace(0, 1, 9)[:-1]])
    for start in range(0, len(steps), 256):
        chunk = steps[start:start + 256]
        points = (edges[None, :, :] + chunk[:, None, None] * heading).reshape(-1, 2)
        touching = (signed_distance(points, polygons, circles).reshape(len(chunk), -1) <= 0).any(axis=1)
        if touching.any():
            return float(chunk[np.argmax(touching)])
    return reach_m
