"""What a laser scan costs against the size of the world, measured side by side in one process.

``scan_cost_table`` builds synthetic buildings from maps (rooms, doors, furniture) whose worlds
hold a given number of geoms as boxes (the world as it was: one box per merged rectangle of
occupied cells), and times the shipped robot's 720-beam scan (``Lidar.scan``: ``mj_multiRay``
plus noise) at the same free poses in each representation of the walls
(``world_from_map.WALLS``), beside the default world's, in interleaved rounds (machines here
are shared: the ratio to the default world is what travels). Each world's true ranges are
checked against the map's exact cell traversal (``maps.raycast_grid``): a representation that
is fast and wrong shows here. Also reported: the physics step (``mj_step``; with sleeping on,
static geoms cost its broad phase, not its kinematics) and the time to build the world.

``speckle_build_seconds``: how long a speckled map (isolated occupied cells) takes to become a
world, or to be refused as one.

Measured here with MuJoCo 4.2.0 (2 shared cores; ``duckiesim bench``'s table, 8 poses, 5 rounds),
scan / physics step (sleeping on: ``duckiesim.world``), the default world (20 geoms) 81 us / 7.9 us.
The laser culls (``duckiesim.ray_culling``: each cast tests only the static geoms a beam can reach,
the same scans to the bit) where 500 static geoms or more are within its reach:

| geoms as boxes | as the laser casts (bench, 2026-12-22) | full cast (``lidar.USE_CULLING`` off), one process |
|---|---|---|
| 250 | 102 us (1.2x) / 9.8 us, not culled | 101 us (1.2x) |
| 1,300 | 147 us (1.8x) / 12.5 us | 142 us (1.8x) |
| 2,800 | 159 us (1.96x) / 13.6 us | 187 us (2.3x) |
| 10,000 | 195 us (2.4x) / 16.9 us | 287 us (3.5x) |

(MuJoCo 4.0.1 took 5.50 ms a scan for the 2,800 boxes, 2.55 ms grouped in bodies.) A full cast
costs ``mj_multiRay``'s pass over the geoms within its cutoff (the laser's range_max), occluded or
not: a building whose walls are all within range costs most. The Intel lab map as a world (3,583
geoms, nearly all within the 30 m range): 655 us a full scan at random poses, 430 culled. Grouping
the boxes in static bodies saves nothing culled and costs the broad phase 3-8x (a step of 45
against 14 us at 2,800), so the walls stay on the world body. Not kept either: merged meshes (the
boxes invisible, the outline as meshes a 10 m tile each) scan no faster (the Intel map) or 3x
slower (the 2,800-box building): the invisible boxes still cost their pass; a height field for
the laser took 4.4 s a scan (``mj_rayHfield`` tests every cell under a ray's bounding box) and
was wrong by up to 5.7 m (its walls are slopes between samples).
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

import mujoco
import numpy as np

from duckiesim import se2
from duckiesim.maps import FREE, OCCUPIED, OccupancyGrid, load_map, occupied_rectangles, raycast_grid, save_map

GEOM_COUNTS = (250, 1300, 2800, 10000)  # besides the default world's


def synthetic_building(rectangles: int, resolution: float = 0.05, seed: int = 0) -> OccupancyGrid:
    """A building whose occupied cells make exactly ``rectangles`` merged rectangles (as
    ``occupied_rectangles`` merges them): 5 m rooms on a square grid with 0.15 m walls and 1 m
    doors, up to 30 rectangles a room (1.2 a square metre; the Intel lab map has about 2), made of
    furniture: a few rotated boxes (cell staircases) and axis-aligned boxes and pillars, every
    piece at least one cell from any other. The middle of the first room stays clear for the
    robot."""
    rng = np.random.default_rng(seed)
    room = int(round(5.0 / resolution))
    wall = max(1, int(round(0.15 / resolution)))
    door = int(round(1.0 / resolution))
    rooms = max(1, int(np.ceil(np.sqrt(rectangles / 30.0))))
    size = rooms * room + wall
    occupied = np.zeros((size, size), dtype=bool)
    for k in range(rooms + 1):
        occupied[k * room:k * room + wall, :] = True
        occupied[:, k * room:k * room + wall] = True
    for k in range(1, rooms):  # a door in every interior wall of every room
        for j in range(rooms):
            middle = j * room + room // 2
            occupied[k * room:k * room + wall, middle - door // 2:middle + door // 2] = False
            occupied[middle - door // 2:middle + door // 2, k * room:k * room + wall] = False
    keep_clear = np.zeros_like(occupied)  # the doors' approaches and the robot's spot
    approach = door // 2
    for k in range(1, rooms):
        for j in range(rooms):
            middle = j * room + room // 2
            keep_clear[k * room - approach:k * room + wall + approach, middle - door // 2:middle + door // 2] = True
            keep_clear[middle - door // 2:middle + door // 2, k * room - approach:k * room + wall + approach] = True
    centre = room // 2
    keep_clear[centre - door:centre + door, centre - door:centre + door] = True
    count = len(_rectangles(occupied, resolution))
    if count > rectangles:
        raise ValueError(f"{rectangles} rectangles are fewer than the walls of {rooms} x {rooms} rooms make ({count})")

    def place(piece: np.ndarray) -> bool:
        """Put a piece (a boolean patch) somewhere free of everything by a cell; True if placed."""
        h, w = piece.shape
        for _ in range(1000):
            r, c = rng.integers(1, size - h - 1), rng.integers(1, size - w - 1)
            if not (occupied[r - 1:r + h + 1, c - 1:c + w + 1].any() or keep_clear[r:r + h, c:c + w].any()):
                occupied[r:r + h, c:c + w] |= piece
                return True
        return False

    # Pieces a cell apart from everything merge with nothing: each adds its own rectangles.
    rotated_budget = count + (rectangles - count) // 4  # about a quarter of them in staircases
    while count < rotated_budget:
        piece = _rotated_box(rng.uniform(0.6, 1.6), rng.uniform(0.3, 0.6), rng.uniform(0.2, np.pi / 2 - 0.2),
                             resolution)
        own = len(_rectangles(piece, resolution))
        if count + own > rotated_budget or not place(piece):
            break
        count += own
    while count < rectangles:  # each axis-aligned box is one rectangle
        h, w = (max(1, int(round(v / resolution))) for v in rng.uniform(0.05, 0.8, 2))
        if not place(np.ones((h, w), dtype=bool)):
            raise ValueError(f"no room for {rectangles} rectangles in {rooms} x {rooms} rooms")
        count += 1
    occupancy = np.where(occupied, OCCUPIED, FREE).astype(np.int8)
    grid = OccupancyGrid(occupancy, resolution, origin=(-room * resolution / 2, -room * resolution / 2, 0.0))
    assert len(occupied_rectangles(grid)) == rectangles
    return grid


def _rectangles(occupied: np.ndarray, resolution: float) -> np.ndarray:
    return occupied_rectangles(OccupancyGrid(np.where(occupied, OCCUPIED, FREE).astype(np.int8), resolution))


def _rotated_box(length: float, depth: float, yaw: float, resolution: float) -> np.ndarray:
    """The cells whose centres lie inside a box turned by yaw (a staircase outline)."""
    extent = int(np.ceil((length + depth) / resolution)) + 1
    u, v = np.meshgrid((np.arange(extent) + 0.5) * resolution, (np.arange(extent) + 0.5) * resolution)
    u, v = u - extent * resolution / 2, v - extent * resolution / 2
    along = np.cos(yaw) * u + np.sin(yaw) * v
    across = -np.sin(yaw) * u + np.cos(yaw) * v
    piece = (np.abs(along) <= length / 2) & (np.abs(across) <= depth / 2)
    rows, cols = np.nonzero(piece)
    return piece[rows.min():rows.max() + 1, cols.min():cols.max() + 1]


WALLS_MEASURED = ("boxes", "bodies", "meshes")


@contextlib.contextmanager
def walls_variant(walls: str):
    """Build map worlds with ``walls`` while inside: "boxes" or "bodies" (``world_from_map.WALLS``)
    or "meshes" (measured, not kept): the boxes invisible to rays (alpha 0: ``mj_multiRay`` skips
    them, for a fraction of a box's cost) and the cells' outline, every face between an occupied
    and a non-occupied cell merged into runs, as vertical quads in static meshes of
    ``MESH_TILE_M`` squares, which rays cross through each mesh's BVH (float32 vertices:
    micrometres)."""
    from duckiesim import world_from_map

    original = world_from_map.spec_from_map
    if walls == "meshes":
        def variant(path):
            spec = original(path, walls="boxes")
            for geom in spec.worldbody.geoms:
                if geom.name.startswith("cells_"):
                    geom.rgba = [0.6, 0.6, 0.6, 0.0]
            add_laser_meshes(spec, load_map(path))
            return spec
    elif walls in world_from_map.WALLS:
        def variant(path):
            return original(path, walls=walls)
    else:
        raise ValueError(f"walls must be one of {WALLS_MEASURED}, got {walls!r}")
    world_from_map.spec_from_map = variant
    try:
        yield
    finally:
        world_from_map.spec_from_map = original


MESH_TILE_M = 10.0  # measured on the Intel map: 5, 10, 20 m and one mesh; 10 m fastest


def cell_faces(grid: OccupancyGrid) -> np.ndarray:
    """(K, 4) segments (x0, y0, x1, y1) in the grid's frame: the outline of the occupied cells,
    every face between an occupied cell and a non-occupied one (or the map's edge), merged into
    maximal runs along each grid line."""
    occupied = grid.occupied
    height, width = occupied.shape
    padded = np.zeros((height, width + 2), dtype=bool)
    padded[:, 1:-1] = occupied
    (lines, firsts), ends = _runs((padded[:, 1:] != padded[:, :-1]).T)  # on x = line, rows [first, end)
    vertical = np.column_stack([lines, firsts, lines, ends])
    padded = np.zeros((height + 2, width), dtype=bool)
    padded[1:-1, :] = occupied
    (lines, firsts), ends = _runs(padded[1:, :] != padded[:-1, :])  # on y = line, columns [first, end)
    horizontal = np.column_stack([firsts, lines, ends, lines])
    return np.vstack([vertical, horizontal]).astype(np.float64) * grid.resolution


def _runs(mask: np.ndarray):
    """Runs of True along each row of ``mask``: ((row, first), one past the last) of each."""
    padded = np.zeros((mask.shape[0], mask.shape[1] + 2), dtype=np.int8)
    padded[:, 1:-1] = mask
    step = np.diff(padded, axis=1)
    rows, firsts = np.nonzero(step == 1)
    _, ends = np.nonzero(step == -1)  # row-major order pairs each end with its start
    return (rows, firsts), ends


def add_laser_meshes(spec: mujoco.MjSpec, grid: OccupancyGrid, tile_m: float = MESH_TILE_M) -> int:
    """The cells' outline as vertical quads in static meshes, one per ``tile_m`` square (by each
    face's middle), seen by rays only (no contacts). Returns the number of meshes."""
    from duckiesim.world_from_map import WALL_HEIGHT

    segments = cell_faces(grid)
    starts = se2.transform_points(grid.origin, segments[:, :2])
    ends = se2.transform_points(grid.origin, segments[:, 2:])
    tiles = np.floor(0.5 * (starts + ends) / tile_m).astype(np.int64)
    _, tile_of, counts = np.unique(tiles, axis=0, return_inverse=True, return_counts=True)
    order = np.argsort(tile_of.reshape(-1), kind="stable")
    bounds = np.concatenate([[0], np.cumsum(counts)])
    quad = np.array([[0, 1, 2], [0, 2, 3]])
    for tile in range(len(counts)):
        chosen = order[bounds[tile]:bounds[tile + 1]]
        a, b = starts[chosen], ends[chosen]
        middle = 0.5 * (np.minimum(a, b).min(axis=0) + np.maximum(a, b).max(axis=0))
        a, b = a - middle, b - middle  # float32 vertices near the tile's middle keep micrometres
        low, high = np.zeros((len(chosen), 1)), np.full((len(chosen), 1), WALL_HEIGHT)
        vertices = np.stack([np.hstack([a, low]), np.hstack([b, low]), np.hstack([b, high]), np.hstack([a, high])],
                            axis=1)
        mesh = spec.add_mesh(name=f"laser_walls_{tile}")
        mesh.uservert = vertices.reshape(-1).astype(np.float32).tolist()
        mesh.userface = (quad[None] + 4 * np.arange(len(chosen))[:, None, None]).reshape(-1).tolist()
        mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL  # open surfaces: no volume
        spec.worldbody.add_geom(name=f"laser_walls_{tile}", type=mujoco.mjtGeom.mjGEOM_MESH,
                                meshname=f"laser_walls_{tile}", pos=[middle[0], middle[1], 0.0],
                                contype=0, conaffinity=0)
    return len(counts)


def _free_poses(grid: OccupancyGrid, count: int, rng: np.random.Generator, clearance_m: float = 0.4) -> np.ndarray:
    from scipy import ndimage

    clear = grid.free & (ndimage.distance_transform_edt(grid.free) * grid.resolution > clearance_m)
    rows, cols = np.nonzero(clear)
    pick = rng.choice(len(rows), size=min(count, len(rows)), replace=False)
    xy = grid.cell_to_world(rows[pick], cols[pick])
    return np.column_stack([xy, rng.uniform(-np.pi, np.pi, len(pick))])


class _Probe:
    """One world with the robot in it: its scan at a laser pose, its physics step."""

    def __init__(self, robot, world):
        from duckiesim.sim import Simulation

        self.world = world
        self.simulation = Simulation(world, robot, np.random.default_rng(0))
        mujoco.mj_forward(self.simulation.model, self.simulation.data)
        self.laser_height = float(self.simulation.world_T_laser()[2, 3])

    def laser_pose(self, map_T_laser) -> np.ndarray:
        x, y, yaw = map_T_laser
        pose = np.eye(4)
        pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        pose[:3, 3] = [x, y, self.laser_height]
        return pose

    def scan_us(self, laser_poses, repetitions: int) -> float:
        lidar, data = self.simulation.lidar, self.simulation.data
        medians = []
        for pose in laser_poses:
            world_T_laser = self.laser_pose(pose)
            samples = []
            for _ in range(repetitions):
                start = time.perf_counter()
                lidar.scan(data, world_T_laser)
                samples.append(time.perf_counter() - start)
            medians.append(np.median(samples))
        return float(np.median(medians) * 1e6)

    def step_us(self, steps: int) -> float:
        model = self.simulation.model
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        start = time.perf_counter()
        for _ in range(steps):
            mujoco.mj_step(model, data)
        return (time.perf_counter() - start) / steps * 1e6

    def range_error(self, grid: OccupancyGrid, laser_poses, robot) -> float:
        """Largest |range - exact cell traversal| over the beams (inf if a beam's return or its
        absence disagrees)."""
        worst = 0.0
        for pose in laser_poses:
            true = self.simulation.lidar.true_ranges(self.simulation.data, self.laser_pose(pose)).copy()
            true[(true < 0) | (true > robot.laser.range_max)] = np.inf
            exact = raycast_grid(grid, pose, robot.laser.angles, robot.laser.range_max)
            if not np.array_equal(np.isinf(true), np.isinf(exact)):
                return float("inf")
            finite = np.isfinite(true)
            worst = max(worst, float(np.abs(true[finite] - exact[finite]).max(initial=0.0)))
        return worst


def scan_cost_table(geom_counts=GEOM_COUNTS, walls=("boxes", "bodies"), *, quick: bool = False,
                    folder: Path | str | None = None, seed: int = 0) -> dict:
    """Scan time against the number of geoms a map world held as boxes, per walls
    representation, beside the default world's. ``quick``: fewer poses and repetitions.
    Returns ``{"default": {...}, "rows": [...], "markdown": table}``; each row: ``geoms`` (as
    boxes), ``rectangles``, ``walls``, ``world_geoms`` (as built), ``scan_us``, ``vs_default``,
    ``step_us``, ``build_s``, ``max_range_error_m``."""
    import tempfile

    from duckiesim.robot import load_robot
    from duckiesim.world import ROBOT_GEOM_GROUP, build_world

    rng = np.random.default_rng(seed)
    poses, repetitions, rounds, steps = (4, 5, 3, 200) if quick else (8, 10, 5, 1000)
    robot = load_robot()
    default = _Probe(robot, build_world(robot, "default"))
    robot_geoms = int(np.sum(default.world.model.geom_group == ROBOT_GEOM_GROUP))
    default_poses = np.array([[0.0, 0.0, 0.3], [1.0, 1.0, 2.0], [-2.0, 1.0, -1.0], [2.0, -2.0, 1.0],
                              [-1.0, -2.0, 3.0], [3.0, 1.0, -2.0], [0.5, 2.5, 0.2], [-3.0, -1.0, 1.5]])[:poses]
    probes = {("default", "mjcf"): (default, default_poses, None, 0.0)}
    with contextlib.ExitStack() as stack:
        where = Path(folder) if folder is not None else Path(stack.enter_context(tempfile.TemporaryDirectory()))
        for geoms in geom_counts:
            rectangles = geoms - 1 - robot_geoms  # the floor, the robot
            grid = synthetic_building(rectangles, seed=seed)
            yaml_path = save_map(grid, where / f"building_{geoms}")
            laser_poses = _free_poses(grid, poses, rng)
            for representation in walls:
                with walls_variant(representation):
                    start = time.perf_counter()
                    world = build_world(robot, yaml_path)
                    built = time.perf_counter() - start
                probes[(geoms, representation)] = (_Probe(robot, world), laser_poses, grid, built)
        scans = {key: [] for key in probes}
        step = {key: [] for key in probes}
        for _ in range(rounds):  # interleaved: drift hits every world alike
            for key, (probe, laser_poses, _, _) in probes.items():
                scans[key].append(probe.scan_us(laser_poses, repetitions))
                step[key].append(probe.step_us(steps // rounds))
    default_scan = float(np.median(scans[("default", "mjcf")]))
    result = {"default": {"geoms": int(default.world.model.ngeom), "scan_us": default_scan,
                          "step_us": float(np.median(step[("default", "mjcf")]))}, "rows": []}
    for key, (probe, laser_poses, grid, built) in probes.items():
        if grid is None:
            continue
        geoms, representation = key
        scan = float(np.median(scans[key]))
        result["rows"].append({
            "geoms": geoms, "rectangles": int(len(occupied_rectangles(grid))), "walls": representation,
            "world_geoms": int(probe.world.model.ngeom), "scan_us": scan, "vs_default": scan / default_scan,
            "step_us": float(np.median(step[key])), "build_s": built,
            "max_range_error_m": probe.range_error(grid, laser_poses, robot)})
    result["markdown"] = format_table(result)
    return result


def format_table(result: dict) -> str:
    walls = sorted({row["walls"] for row in result["rows"]}, key=lambda w: (w != "boxes", w))
    default = result["default"]
    header = ["geoms (as boxes)"] + [f"scan, {w} (vs default)" for w in walls] + [f"physics step, {w}" for w in walls]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines.append("| " + " | ".join([f"{default['geoms']} (default world)"]
                                   + [f"{default['scan_us']:.0f} us (1.0x)"] * len(walls)
                                   + [f"{default['step_us']:.1f} us"] * len(walls)) + " |")
    by_count = {}
    for row in result["rows"]:
        by_count.setdefault(row["geoms"], {})[row["walls"]] = row
    for geoms, rows in by_count.items():
        cells = [f"{geoms:,}"]
        cells += [f"{rows[w]['scan_us']:,.0f} us ({rows[w]['vs_default']:.1f}x)" if w in rows else "" for w in walls]
        cells += [f"{rows[w]['step_us']:.1f} us" if w in rows else "" for w in walls]
        lines.append("| " + " | ".join(cells) + " |")
    worst = max((row["max_range_error_m"] for row in result["rows"]), default=0.0)
    lines.append("")
    lines.append(f"largest range difference from the map's exact cell traversal: {worst:.1e} m")
    return "\n".join(lines)


def speckle_build_seconds(speckle_cells: int = 1_000_000, size: int = 4000, resolution: float = 0.05,
                          folder: Path | str | None = None, seed: int = 0) -> dict:
    """A ``size`` x ``size`` map with ``speckle_cells`` isolated-at-random occupied cells and an
    outer wall, given as a world: seconds until the world is built or refused, and which."""
    import tempfile

    from duckiesim.errors import DuckiesimError
    from duckiesim.robot import load_robot
    from duckiesim.world import build_world

    rng = np.random.default_rng(seed)
    occupancy = np.zeros((size, size), dtype=np.int8)
    occupancy.flat[rng.choice(size * size, size=speckle_cells, replace=False)] = OCCUPIED
    occupancy[:2, :] = occupancy[-2:, :] = occupancy[:, :2] = occupancy[:, -2:] = OCCUPIED
    middle = size // 2
    occupancy[middle - 20:middle + 20, middle - 20:middle + 20] = FREE
    robot = load_robot()
    with contextlib.ExitStack() as stack:
        where = Path(folder) if folder is not None else Path(stack.enter_context(tempfile.TemporaryDirectory()))
        yaml_path = save_map(OccupancyGrid(occupancy, resolution, origin=(-size * resolution / 2,) * 2 + (0.0,)),
                             where / "speckled")
        start = time.perf_counter()
        try:
            world = build_world(robot, yaml_path)
            outcome = f"built: {world.model.ngeom:,} geoms"
        except DuckiesimError as error:
            outcome = f"refused: {error}"
        return {"speckle_cells": speckle_cells, "seconds": time.perf_counter() - start, "outcome": outcome}
