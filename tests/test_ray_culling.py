"""Ray culling: a cast against the static geoms the beams can reach gives the full cast's
distances, geoms and normals, bit for bit, in map worlds (aligned or turned grids, walls moved
or removed, glass) and in MJCF worlds of many loose boxes; the model's groups come back whole."""

import math

import mujoco
import numpy as np
import pytest

from duckiesim import compiled, laser_cost, lidar, ray_culling
from duckiesim.config import RunConfig
from duckiesim.laser_effects import LaserEffects, Material
from duckiesim.maps import OCCUPIED, OccupancyGrid, save_map
from duckiesim.runner import execute, prepare
from duckiesim.world import ROBOT_GEOM_GROUP, build_world

pytestmark = pytest.mark.skipif(not compiled.AVAILABLE, reason="culling needs numba")

BEAMS = 720
LASER_GROUPS = np.array([1, 1, 1, 1, 1, 0], dtype=np.uint8)  # the laser's: all but the robot's


def _cast(model, data, origin, directions, cutoff=30.0):
    ids, dist, normal = np.zeros(len(directions), np.int32), np.zeros(len(directions)), np.zeros(3 * len(directions))
    mujoco.mj_multiRay(model, data, origin, directions.reshape(-1), LASER_GROUPS, 1, -1, ids, dist, normal,
                       len(directions), cutoff)
    return ids, dist, normal


def _fan(yaw, tilt=0.0, roll_rate=0.0):
    angles = yaw + np.linspace(-math.pi, math.pi, BEAMS, endpoint=False)
    elevation = tilt + roll_rate * np.sin(angles - yaw)  # a tilted laser: its fan is not level
    return np.ascontiguousarray(np.column_stack([np.cos(angles) * np.cos(elevation),
                                                 np.sin(angles) * np.cos(elevation), np.sin(elevation)]))


def _assert_same_casts(world, poses, rng, *, tilted=True, opaque=None, cutoffs=(30.0, 3.5)):
    model = world.model
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    culling = ray_culling.RayCulling.of(model, data, ROBOT_GEOM_GROUP, opaque=opaque, minimum_geoms=1)
    assert culling is not None
    groups = model.geom_group.copy()
    candidates = []
    for number, (x, y) in enumerate(poses):
        z = rng.uniform(0.02, 0.48)
        tilt, roll = (rng.normal(0.0, 0.03), rng.normal(0.0, 0.03)) if tilted and number % 2 else (0.0, 0.0)
        directions = _fan(rng.uniform(-math.pi, math.pi), tilt, roll)
        origin = np.array([x, y, z])
        cutoff = cutoffs[number % len(cutoffs)]  # a short-range laser's cast reports hits past its cutoff
        _assert_same_cast(culling, model, data, origin, directions, cutoff,
                          f"pose {number} ({x:.3f}, {y:.3f}, {z:.3f})")
        assert np.array_equal(model.geom_group, groups)
        candidates.append(culling.last_candidates)
    return culling, candidates


def _free_points(grid, count, rng):
    rows, cols = np.nonzero(grid.free)
    pick = rng.choice(len(rows), size=count, replace=False)
    jitter = rng.uniform(-0.5, 0.5, (count, 2)) * grid.resolution
    return grid.cell_to_world(rows[pick], cols[pick]) + jitter


def _map_world(tmp_path, mybot, grid, name="building", **changes):
    return build_world(mybot, save_map(grid, tmp_path / name), **changes)


def _mjcf_world(tmp_path, mybot, name, geoms):
    """A world of ``geoms`` (MJCF lines) on a floor, the robot spawned at the origin."""
    path = tmp_path / f"{name}.xml"
    path.write_text('<mujoco><worldbody><geom name="floor" type="plane" size="20 20 0.1"/>'
                    + "".join(geoms) + '<site name="spawn" pos="0 0 0"/></worldbody></mujoco>')
    return build_world(mybot, path)


def _assert_same_cast(culling, model, data, origin, directions, cutoff=30.0, context=""):
    """One culled cast against the full one: the same geoms, distances and normals. Returns the full cast."""
    full = _cast(model, data, origin, directions, cutoff)
    with culling.hidden(origin, directions, cutoff):
        culled = _cast(model, data, origin, directions, cutoff)
    for what, a, b in zip(("geoms", "distances", "normals"), full, culled):
        assert np.array_equal(a, b), f"{context}: {what} differ"
    return full


@pytest.mark.parametrize("origin", [(0.0, 0.0, 0.0), (-3.137, 2.021, 0.0), (1.5, -2.25, 0.6)])
def test_culled_casts_equal_full_casts_in_a_building(tmp_path, mybot, origin):
    building = laser_cost.synthetic_building(600, seed=3)
    grid = OccupancyGrid(building.occupancy, building.resolution, origin=origin)
    world = _map_world(tmp_path, mybot, grid)
    rng = np.random.default_rng(7)
    culling, candidates = _assert_same_casts(world, _free_points(grid, 40, rng), rng)
    # the grid is the map's (its walls fill whole cells), and far fewer geoms are cast against
    data = mujoco.MjData(world.model)
    mujoco.mj_forward(world.model, data)
    x, y, yaw, resolution = ray_culling.lattice(world.model, data, ray_culling.static_geoms(world.model))
    assert resolution == pytest.approx(grid.resolution, abs=1e-12)
    assert math.remainder(yaw - origin[2], math.pi / 2) == pytest.approx(0.0, abs=1e-9)
    assert np.median(candidates) < 0.5 * len(culling.cullable)


def test_culled_casts_equal_full_casts_at_the_resolutions_maps_come_in(tmp_path, mybot):
    rng = np.random.default_rng(11)
    for resolution in (0.02, 0.1):
        building = laser_cost.synthetic_building(250, resolution=resolution, seed=5)
        grid = OccupancyGrid(building.occupancy, resolution, origin=(0.37, -0.81, 0.0))
        world = _map_world(tmp_path, mybot, grid, name=f"building_{resolution}")
        _assert_same_casts(world, _free_points(grid, 15, rng), rng)


def test_beams_from_outside_the_walls_and_along_grid_lines(tmp_path, mybot):
    # A room with a pillar whose faces lie on grid lines the laser sits on: beams graze faces
    # exactly, and a laser outside the building looks in.
    occupancy = np.zeros((120, 160), dtype=np.int8)
    occupancy[[0, -1], :] = OCCUPIED
    occupancy[:, [0, -1]] = OCCUPIED
    occupancy[50:60, 70:80] = OCCUPIED
    occupancy[20, 20:140] = OCCUPIED
    occupancy[90:100, 20:21] = OCCUPIED
    grid = OccupancyGrid(occupancy, 0.05, origin=(0.0, 0.0, 0.0))
    world = _map_world(tmp_path, mybot, grid)
    model = world.model
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert ray_culling.RayCulling.of(model, data, ROBOT_GEOM_GROUP) is None  # 7 walls: not worth it
    culling = ray_culling.RayCulling.of(model, data, ROBOT_GEOM_GROUP, minimum_geoms=1)
    assert culling is not None
    poses = [(3.5, 2.5), (3.5, 3.0), (3.0, 2.75), (4.0, 3.0), (1.0, 1.0), (-2.0, 3.0), (10.0, 8.0), (4.0, -1.0),
             (1.0, 1.0 + 1e-13), (3.5 - 1e-13, 2.5)]
    angles = np.radians(np.arange(0.0, 360.0, 7.5))  # along the grid's lines and diagonals among them
    for x, y in poses:
        origin = np.array([x, y, 0.2])
        for angle in angles:  # one beam a cast: no other beam's walk can make up for this one's
            direction = np.array([[math.cos(angle), math.sin(angle), 0.0]])
            _assert_same_cast(culling, model, data, origin, direction, context=f"{x}, {y}, {math.degrees(angle)} deg")


def test_beams_over_low_walls_reach_taller_things_behind(tmp_path, mybot):
    # Low boxes (0.2 m) on a 0.1 m grid, tall ones (1 m) behind them, a laser at 0.3 m: a beam
    # stops in a box only at the box's height. A second lattice of taller boxes, turned, too.
    rng = np.random.default_rng(9)
    lines = []
    for k in range(300):
        i, j = rng.integers(-100, 100, 2)
        if abs(i) < 15 and abs(j) < 15:
            continue
        tall = k % 4 == 0
        height = 0.5 if tall else 0.1
        lines.append(f'<geom name="w{k}" type="box" pos="{i * 0.1 + 0.05} {j * 0.1 + 0.05} {height}" '
                     f'size="{0.05 * rng.integers(1, 4)} 0.05 {height}"/>')
    world = _mjcf_world(tmp_path, mybot, "low", lines)
    model = world.model
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    culling = ray_culling.RayCulling.of(model, data, ROBOT_GEOM_GROUP, minimum_geoms=1)
    over = 0
    for number in range(12):
        origin = np.array([*rng.uniform(-1.0, 1.0, 2), 0.3 if number % 2 else 0.15])
        directions = _fan(rng.uniform(-math.pi, math.pi), tilt=rng.normal(0.0, 0.05))
        full = _assert_same_cast(culling, model, data, origin, directions, context=f"pose {number}")
        over += int(np.sum(data.geom_xpos[full[0][full[0] >= 0], 2] > 0.3))
    assert over > 100  # beams that passed over low boxes to hit tall ones


def test_moved_and_removed_walls_and_glass(tmp_path, mybot):
    building = laser_cost.synthetic_building(300, seed=2)
    grid = OccupancyGrid(building.occupancy, building.resolution, origin=(0.0, 0.0, 0.0))
    plain = _map_world(tmp_path, mybot, grid)
    names = [name for name in (mujoco.mj_id2name(plain.model, mujoco.mjtObj.mjOBJ_GEOM, g)
                               for g in range(plain.model.ngeom)) if name and name.startswith("cells_")]
    rng = np.random.default_rng(5)
    chosen = rng.choice(names, size=40, replace=False).tolist()
    moved = {name: (0.013, -0.021, 0.3) for name in chosen[:20]}  # off the grid, turned
    world = _map_world(tmp_path, mybot, grid, name="changed", remove_geoms=tuple(chosen[20:]), move_geoms=moved)
    points = _free_points(grid, 30, rng)
    _assert_same_casts(world, points, rng)
    # glass: the beams walk on through it (a second cast sees what is behind)
    glass = np.zeros(world.model.ngeom, dtype=bool)
    glass[rng.choice(np.flatnonzero([n in names for n in (mujoco.mj_id2name(world.model, mujoco.mjtObj.mjOBJ_GEOM, g)
                                                           for g in range(world.model.ngeom))]), 60)] = True
    _assert_same_casts(world, points, rng, opaque=~glass)


def test_an_mjcf_world_of_loose_boxes(tmp_path, mybot):
    # boxes at random yaws and sizes, cylinders and spheres: nothing lies on one grid
    rng = np.random.default_rng(3)
    lines = []
    for k in range(400):
        x, y = rng.uniform(-12, 12, 2)
        if np.hypot(x, y) < 1.5:
            continue
        kind = k % 3
        if kind == 0:
            lines.append(f'<geom name="b{k}" type="box" pos="{x} {y} 0.4" size="{rng.uniform(0.05, 0.6)} '
                         f'{rng.uniform(0.05, 0.6)} 0.4" euler="0 0 {rng.uniform(0, 180)}"/>')
        elif kind == 1:
            lines.append(f'<geom name="c{k}" type="cylinder" pos="{x} {y} 0.3" size="{rng.uniform(0.05, 0.3)} 0.3"/>')
        else:
            lines.append(f'<geom name="s{k}" type="sphere" pos="{x} {y} {rng.uniform(0.1, 0.5)}" '
                         f'size="{rng.uniform(0.05, 0.3)}"/>')
    world = _mjcf_world(tmp_path, mybot, "boxes", lines)
    points = rng.uniform(-10, 10, (25, 2))
    _assert_same_casts(world, points, rng)


def test_a_run_scans_and_localizes_the_same_culled_or_not(tmp_path, monkeypatch):
    monkeypatch.setattr(ray_culling, "MIN_STATIC_GEOMS", 100)
    building = laser_cost.synthetic_building(400, seed=4)
    world = str(save_map(building, tmp_path / "building"))
    logs = {}
    for culled in (True, False):
        monkeypatch.setattr(lidar, "USE_CULLING", culled)
        setup = prepare(RunConfig(world=world, trajectory="explore", duration=3.0, localizer="ekf-icp", seed=3,
                                  save_scans=True))
        assert (setup.simulation.lidar.culling is not None) == culled
        logs[culled], _, _ = execute(setup, progress=False)
    for column in ("ranges", "map_T_base", "estimates", "covariances"):
        assert np.array_equal(getattr(logs[True], column), getattr(logs[False], column)), column
    assert np.isfinite(logs[True].ranges).sum() > 0.5 * logs[True].ranges.size


def test_a_scheduled_laser_with_glass_scans_the_same_culled_or_not(tmp_path, mybot, monkeypatch):
    monkeypatch.setattr(ray_culling, "MIN_STATIC_GEOMS", 100)
    building = laser_cost.synthetic_building(300, seed=6)
    world_path = save_map(building, tmp_path / "building")
    effects = LaserEffects(sweep=True, materials=(Material(geoms="cells_1*", transparent=True),))
    scans = {}
    for culled in (True, False):
        monkeypatch.setattr(lidar, "USE_CULLING", culled)
        world = build_world(mybot, world_path)
        data = mujoco.MjData(world.model)
        mujoco.mj_forward(world.model, data)
        root = world.body_id(mybot.root_link)
        laser = lidar.Lidar(world.model, mybot.laser, np.random.default_rng(0), effects, 10, root,
                            mybot.base_T_laser_3d, data=data)
        assert (laser.culling is not None) == culled
        for snapshot in range(0, 40):
            laser.observe(data, snapshot)
        scans[culled] = np.stack([laser.deliver(k) for k in range(1, 4)])
    np.testing.assert_array_equal(scans[True], scans[False])


def test_small_worlds_and_no_numba_take_the_full_cast(mybot, monkeypatch):
    world = build_world(mybot, "default")
    data = mujoco.MjData(world.model)
    mujoco.mj_forward(world.model, data)
    assert ray_culling.RayCulling.of(world.model, data, ROBOT_GEOM_GROUP) is None
    assert ray_culling.RayCulling.of(world.model, data, ROBOT_GEOM_GROUP, minimum_geoms=1) is not None
    monkeypatch.setattr(compiled, "AVAILABLE", False)
    assert ray_culling.RayCulling.of(world.model, data, ROBOT_GEOM_GROUP, minimum_geoms=1) is None


def test_a_lidar_in_a_building_scans_the_same_culled_or_not(tmp_path, mybot, monkeypatch):
    monkeypatch.setattr(ray_culling, "MIN_STATIC_GEOMS", 100)
    world = build_world(mybot, save_map(laser_cost.synthetic_building(500, seed=8), tmp_path / "b"))
    data = mujoco.MjData(world.model)
    mujoco.mj_forward(world.model, data)
    root = world.body_id(mybot.root_link)
    scans = {}
    for culled in (True, False):
        monkeypatch.setattr(lidar, "USE_CULLING", culled)
        laser = lidar.Lidar(world.model, mybot.laser, np.random.default_rng(0), data=data, root_body=root,
                            base_T_laser_3d=mybot.base_T_laser_3d)
        world_T_laser = np.eye(4)
        world_T_laser[:3, 3] = [*world.spawn_map_T_base[:2], 0.15]
        scans[culled] = np.stack([laser.scan(data, world_T_laser) for _ in range(30)])
    np.testing.assert_array_equal(scans[True], scans[False])


def test_a_cast_culls_only_where_enough_geoms_are_in_reach(tmp_path, mybot):
    building = laser_cost.synthetic_building(600, seed=12)
    world = _map_world(tmp_path, mybot, building)
    model = world.model
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    culling = ray_culling.RayCulling.of(model, data, ROBOT_GEOM_GROUP, minimum_geoms=1)
    small = culling.cullable[model.geom_rbound[culling.cullable] <= ray_culling.BIG_GEOM_M]
    assert 0 < len(small) < len(culling.cullable)  # the building's long walls are big
    centres = data.geom_xpos[small, :2]
    rng = np.random.default_rng(2)
    for _ in range(200):  # the block count covers every small geom whose centre is within the radius
        x, y = rng.uniform(centres.min(axis=0) - 5.0, centres.max(axis=0) + 5.0)
        radius = rng.uniform(0.1, 20.0)
        u = (x - culling.origin[0]) * culling.inv_resolution - culling.offset[0]
        v = (y - culling.origin[1]) * culling.inv_resolution - culling.offset[1]
        within = int(np.sum(np.hypot(*(centres - [x, y]).T) <= radius - 0.05))
        counted = culling.geoms_within(u, v, radius * culling.inv_resolution)
        assert within <= counted <= len(small)
    # too few in reach: the cast is the full one and nothing is hidden
    strict = ray_culling.RayCulling.of(model, data, ROBOT_GEOM_GROUP, minimum_geoms=len(culling.cullable) + 1)
    assert strict is None
    sparse = ray_culling.RayCulling.of(model, data, ROBOT_GEOM_GROUP, minimum_geoms=len(culling.cullable))
    groups = model.geom_group.copy()
    origin, directions = np.array([*centres.max(axis=0) + 40.0, 0.2]), _fan(0.0)  # far outside: few in reach
    assert not sparse.cull(origin, directions, 3.5)
    assert np.array_equal(model.geom_group, groups)
    sparse.restore()
    assert np.array_equal(model.geom_group, groups)
    inside = np.array([*np.median(centres, axis=0), 0.2])
    assert culling.cull(inside, directions, 30.0)
    assert not np.array_equal(model.geom_group, groups)
    culling.restore()
    assert np.array_equal(model.geom_group, groups)


def test_hostile_origins_and_directions_neither_raise_nor_leave_geoms_hidden(tmp_path, mybot):
    world = _map_world(tmp_path, mybot, laser_cost.synthetic_building(600, seed=13))
    model = world.model
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    culling = ray_culling.RayCulling.of(model, data, ROBOT_GEOM_GROUP, minimum_geoms=1)
    groups = model.geom_group.copy()
    fan = _fan(0.3)
    inside = np.array([*world.spawn_map_T_base[:2], 0.2])
    cases = [(np.array([np.nan, 0.0, 0.2]), fan), (np.array([1e9, -1e9, 0.2]), fan),
             (np.array([-1e300, 5.0, 0.2]), fan), (inside, np.full_like(fan, np.nan)),
             (inside, np.full_like(fan, np.inf)), (inside, np.full_like(fan, 1e300)),
             (inside, np.vstack([fan[:700], np.full((20, 3), np.nan)]))]
    for origin, directions in cases:
        culling.cull(origin, np.ascontiguousarray(directions), 30.0)
        culling.restore()
        assert np.array_equal(model.geom_group, groups)
    # the finite beams of a fan with NaN ones still see what the full cast sees
    full = _cast(model, data, inside, fan[:700])
    with culling.hidden(inside, np.vstack([fan[:700], np.full((20, 3), np.nan)]), 30.0):
        culled = _cast(model, data, inside, fan[:700])
    for a, b in zip(full, culled):
        assert np.array_equal(a, b)
