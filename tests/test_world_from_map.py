"""Worlds made from ROS maps, and bad maps given on the command line."""

import mujoco
import numpy as np
import pytest
import yaml

import duckiesim
from duckiesim import resources, se2
from duckiesim.cli import main
from duckiesim.config import RunConfig
from duckiesim.laser_cost import walls_variant
from duckiesim.localization.base import SensorDescription
from duckiesim.map_source import resolve_localization_map
from duckiesim.maps import FREE, OCCUPIED, UNKNOWN, OccupancyGrid, load_map, occupied_rectangles, raycast_grid, save_map
from duckiesim.runner import build_localizer
from duckiesim.scan import scan_to_points
from duckiesim.sim import Simulation
from duckiesim.world import build_world, reference_grid
from duckiesim.world_from_map import kd_groups, spec_from_map


def test_world_from_a_shipped_map_steps_and_scans_like_the_grid(mybot):
    path = resources.maps_dir() / "office.yaml"
    world = build_world(mybot, path)
    simulation = Simulation(world, mybot, np.random.default_rng(0))
    simulation.set_cmd_vel(0.2, 0.2)
    for _ in range(40):
        frame = simulation.advance_to_next_scan()
    assert not any(w.number for w in simulation.data.warning)
    grid = load_map(path)
    true = simulation.lidar.true_ranges(simulation.data, simulation.world_T_laser())
    true = np.where(true < 0, np.inf, true)
    expected = raycast_grid(grid, frame.map_T_laser, mybot.laser.angles, mybot.laser.range_max)
    assert np.array_equal(np.isinf(true), np.isinf(expected))
    finite = np.isfinite(true)
    assert finite.sum() > 600
    assert np.abs(true[finite] - expected[finite]).max() < grid.resolution


def _building(size=2000, resolution=0.05):
    """A synthetic building: outer walls, a grid of rooms with doors, some pillars."""
    occupancy = np.zeros((size, size), dtype=np.int8)
    occupancy[:4, :] = occupancy[-4:, :] = occupancy[:, :4] = occupancy[:, -4:] = 100
    for k in range(100, size - 100, 200):
        occupancy[k:k + 4, :] = 100
        occupancy[:, k:k + 4] = 100
        for door in range(150, size, 200):
            occupancy[k:k + 4, door:door + 20] = 0
            occupancy[door:door + 20, k:k + 4] = 0
    for r in range(50, size, 97):
        occupancy[r:r + 6, (r * 7) % size:(r * 7) % size + 6] = 100
    return OccupancyGrid(occupancy=occupancy, resolution=resolution, origin=(-50.0, -50.0, 0.0))


def test_a_2000_by_2000_map_stays_within_a_few_thousand_geoms(mybot, tmp_path):
    save_map(_building(), tmp_path / "building")
    world = build_world(mybot, tmp_path / "building.yaml")
    assert world.model.ngeom < 5000
    data = mujoco.MjData(world.model)
    mujoco.mj_step(world.model, data)
    assert not any(w.number for w in data.warning)


def _write_map(folder, name, yaml_text, image=b"P5\n3 2\n255\n" + bytes([0, 254, 254, 254, 254, 254])):
    (folder / f"{name}.pgm").write_bytes(image)
    (folder / f"{name}.yaml").write_text(yaml_text.format(image=f"{name}.pgm"))
    return folder / f"{name}.yaml"


GOOD = "image: {image}\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"


@pytest.mark.parametrize("name, yaml_text, image, message", [
    ("no_resolution", GOOD.replace("resolution: 0.05\n", ""), None, "resolution"),
    ("absent_image", GOOD.replace("{image}", "nowhere.pgm"), None, "nowhere.pgm"),
    ("truncated", GOOD, b"P5\n3 2\n255\n" + bytes([0, 254]), "truncated.pgm"),
    ("not_pgm", GOOD, b"hello, I am not an image", "not_pgm.pgm"),
    ("zero_resolution", GOOD.replace("0.05", "0"), None, "resolution"),
    ("two_origin", GOOD.replace("[0, 0, 0]", "[0, 0]"), None, "origin"),
    ("thresholds", GOOD.replace("0.196", "0.9"), None, "thresh"),
    ("empty", GOOD, b"P5\n3 2\n255\n" + bytes([254] * 6), "no occupied cell"),
    ("no_room", GOOD, None, "no free cell to start in"),
])
def test_bad_maps_exit_2_with_one_line_naming_the_file(tmp_path, capsys, name, yaml_text, image, message):
    path = _write_map(tmp_path, name, yaml_text, image) if image else _write_map(tmp_path, name, yaml_text)
    if name == "absent_image":
        (tmp_path / f"{name}.pgm").unlink()
    code = main(["run", "--no-progress", "--world", str(path), "--duration", "1", "--out", str(tmp_path / "out")])
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 2
    assert error.startswith("duckiesim: error: ") and message in error and name in error, error
    assert not (tmp_path / "out").exists()


def test_a_bad_localization_map_exits_2(tmp_path, capsys):
    path = _write_map(tmp_path, "broken", GOOD.replace("[0, 0, 0]", "[0, zero, 0]"))
    code = main(["run", "--no-progress", "--localizer", "ekf-icp", "--map", str(path), "--duration", "1"])
    assert code == 2 and "broken.yaml" in capsys.readouterr().err


def test_map_command_rejects_a_bad_resolution(tmp_path, capsys):
    assert main(["map", "--resolution", "0", "--out", str(tmp_path / "m"), "--no-progress"]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "--resolution: mapping.resolution must be a positive number" in error[0]
    assert not list(tmp_path.iterdir())


# --- worlds from maps agree with the localizer's map ---------------------------------------------


def _hand_made_map(resolution, origin):
    """An 8 x 6 m room (grid frame) with 0.1 m walls, boxes, staircases (walls at 30 and 45 deg), a
    free-standing wall two cells thick, a lone cell, unknown outside and an unknown pocket in a
    wall face."""
    width, height = int(round(8.0 / resolution)), int(round(6.0 / resolution))
    occupancy = np.full((height + 4, width + 4), UNKNOWN, dtype=np.int8)
    room = occupancy[2:-2, 2:-2]
    room[:] = FREE
    wall = max(1, int(round(0.1 / resolution)))
    room[:wall, :] = room[-wall:, :] = room[:, :wall] = room[:, -wall:] = OCCUPIED

    def cells(x0, y0, x1, y1):  # a block given in metres
        room[int(round(y0 / resolution)):int(round(y1 / resolution)),
             int(round(x0 / resolution)):int(round(x1 / resolution))] = OCCUPIED

    cells(1.0, 1.0, 1.6, 1.4)
    cells(5.5, 4.0, 6.0, 5.0)
    cells(6.5, 1.0, 6.8, 1.3)
    cells(2.0, 4.5, 2.3, 5.2)
    for t in np.linspace(0.0, 1.2, int(1.2 / resolution) * 2):  # staircase along 30 deg
        room[int((3.0 + t * np.sin(np.pi / 6)) / resolution), int((3.5 + t * np.cos(np.pi / 6)) / resolution)] = OCCUPIED
    room[int(2.0 / resolution), int(4.5 / resolution)] = OCCUPIED
    for i in range(int(1.0 / resolution)):  # a 45-degree staircase (its face midpoints are collinear)
        room[int(2.5 / resolution) + i, int(1.0 / resolution) + i] = OCCUPIED
    room[int(2.0 / resolution):int(3.5 / resolution), int(6.0 / resolution):int(6.0 / resolution) + 2] = OCCUPIED  # thin
    room[wall, int(4.0 / resolution):int(4.0 / resolution) + 2] = UNKNOWN  # a pocket in the south wall
    return OccupancyGrid(occupancy, resolution, origin=origin)


def _laser_at(robot, map_yaml, map_T_base):
    """The world made from the map with the robot at map_T_base: (world, simulation, true laser pose)."""
    world = build_world(robot, map_yaml, start=np.asarray(map_T_base, dtype=float))
    simulation = Simulation(world, robot, np.random.default_rng(0))
    mujoco.mj_forward(simulation.model, simulation.data)
    world_T_laser = simulation.world_T_laser()
    truth = np.array([world_T_laser[0, 3], world_T_laser[1, 3], np.arctan2(world_T_laser[1, 0], world_T_laser[0, 0])])
    return world, simulation, world_T_laser, truth


GRID_POSES = ((2.6, 2.2, 0.3), (5.0, 3.2, 2.4), (4.3, 1.6, -1.9))  # base poses in the grid's frame, clear of walls


@pytest.mark.parametrize("resolution, origin", [
    (0.01, (-4.0, -3.0, 0.0)), (0.02, (3.013, -7.31, 0.0)), (0.05, (-1.3, 2.7, 0.5)),
    (0.1, (-123.45, -67.8, -2.9)), (0.07, (17.2, 0.4, 1.2))])
def test_registered_pose_on_a_world_from_its_map_is_the_true_pose(mybot, tmp_path, resolution, origin):
    # The localizer's map points (as ekf-icp builds them from the map a run resolves) against the
    # world made from the same map: noise-free scans register to the true pose within 1 mm.
    map_yaml = save_map(_hand_made_map(resolution, origin), tmp_path / "room")
    sensor = SensorDescription.from_laser(mybot.laser, mybot.base_T_laser)
    localizer = None
    for grid_pose in GRID_POSES:
        world, simulation, world_T_laser, truth = _laser_at(mybot, map_yaml, se2.compose(origin, grid_pose))
        if localizer is None:
            localizer, _, localization_map = build_localizer(RunConfig(world=str(map_yaml)), mybot, world, sensor,
                                                             np.random.default_rng(0))
            assert localization_map.grid.convention == "cells"
        ranges = simulation.lidar.true_ranges(simulation.data, world_T_laser).copy()
        ranges[(ranges < mybot.laser.range_min) | (ranges > mybot.laser.range_max)] = np.inf
        points = scan_to_points(ranges, mybot.laser.angles)
        guess = truth + np.array([0.03, -0.02, np.deg2rad(1.0)])
        result = localizer.registration.register(points, guess)
        assert result.success, result.reason
        error = result.map_T_laser - truth
        assert np.hypot(error[0], error[1]) < 1e-3, (grid_pose, error)
        assert abs(se2.wrap_angle(error[2])) < np.deg2rad(0.01), (grid_pose, error)


@pytest.mark.parametrize("walls", ["bodies", "boxes", "meshes"])
@pytest.mark.parametrize("resolution, origin", [(0.03, (-2.0, 1.5, 0.0)), (0.05, (-1.3, 2.7, 0.5)),
                                                (0.1, (40.0, -25.0, -2.9))])
def test_a_world_from_a_map_is_the_maps_cells(mybot, tmp_path, resolution, origin, walls):
    # MuJoCo's ranges in the world equal the exact cell traversal of the map (the map's occupied
    # cells are the walls, unknown cells are empty), rotated origins included, whichever way the
    # walls are built (meshes, measured and not kept, hold float32 vertices: micrometres).
    grid = _hand_made_map(resolution, origin)
    map_yaml = save_map(grid, tmp_path / "room")
    for grid_pose in GRID_POSES:
        with walls_variant(walls):
            _, simulation, world_T_laser, truth = _laser_at(mybot, map_yaml, se2.compose(origin, grid_pose))
        true = simulation.lidar.true_ranges(simulation.data, world_T_laser).copy()
        true[(true < 0) | (true > mybot.laser.range_max)] = np.inf
        expected = raycast_grid(grid, truth, mybot.laser.angles, mybot.laser.range_max)
        assert np.array_equal(np.isinf(true), np.isinf(expected))
        finite = np.isfinite(true)
        assert finite.sum() > 600
        assert np.abs(true[finite] - expected[finite]).max() < 1e-5


@pytest.mark.parametrize("origin", [(-1.0, 2.0, 0.0), (5.0, -3.0, 2.1)])
def test_a_map_worlds_obstacles_are_its_rectangles(mybot, tmp_path, origin):
    # However the walls are built, the world's obstacles (drawing, mapping, clutter) are the
    # map's rectangles, one box each, in the map frame.
    grid = _hand_made_map(0.05, origin)
    world = build_world(mybot, save_map(grid, tmp_path / "room"))
    rectangles = occupied_rectangles(grid)
    if origin[2] == 0.0:
        rectangles = rectangles - np.array([origin[0], origin[1]] * 2)
    expected = se2.transform_points(origin, 0.5 * (rectangles[:, :2] + rectangles[:, 2:]))
    walls = sorted((o for o in world.obstacles if o.name.startswith("cells_")), key=lambda o: int(o.name[6:]))
    assert len(walls) == len(rectangles) == len(world.obstacles)
    np.testing.assert_allclose([o.center_xy for o in walls], expected, atol=1e-9)
    np.testing.assert_allclose([o.half_size_xy for o in walls], 0.5 * (rectangles[:, 2:] - rectangles[:, :2]), atol=1e-12)
    np.testing.assert_allclose([np.cos(o.yaw - origin[2]) for o in walls], 1.0)
    # the walls on the world body by default; grouped in static bodies, the same obstacles
    assert not any(body.name.startswith("walls_") for body in spec_from_map(save_map(grid, tmp_path / "again")).bodies)
    with walls_variant("bodies"):
        grouped = build_world(mybot, save_map(grid, tmp_path / "grouped"))
    assert any(mujoco.mj_id2name(grouped.model, mujoco.mjtObj.mjOBJ_BODY, b).startswith("walls_")
               for b in range(1, grouped.model.nbody) if mujoco.mj_id2name(grouped.model, mujoco.mjtObj.mjOBJ_BODY, b))
    by_name = {o.name: o for o in grouped.obstacles}
    assert set(by_name) == {o.name for o in world.obstacles}
    for obstacle in world.obstacles:
        np.testing.assert_allclose(by_name[obstacle.name].center_xy, obstacle.center_xy, atol=1e-9)
        np.testing.assert_allclose(by_name[obstacle.name].half_size_xy, obstacle.half_size_xy, atol=1e-12)


def test_walls_are_grouped_in_compact_bodies():
    rng = np.random.default_rng(3)
    corners = rng.uniform(-20, 20, (1000, 2))
    rectangles = np.hstack([corners, corners + rng.uniform(0.05, 1.0, (1000, 2))])
    groups = kd_groups(rectangles, 64)
    assert sorted(np.concatenate(groups).tolist()) == list(range(1000))
    assert all(len(g) <= 64 for g in groups) and len(groups) == 16  # 1000 halved 4 times: 62 or 63 each
    # compact: each group spans about a 16th of the square (10 x 10 m), not the whole of it
    spans = [np.ptp(0.5 * (rectangles[g, :2] + rectangles[g, 2:]), axis=0) for g in groups]
    assert max(max(s) for s in spans) < 16.0


def test_the_map_of_a_world_made_from_it_is_exact(mybot, tmp_path):
    map_yaml = save_map(_hand_made_map(0.05, (-1.0, -1.0, 0.0)), tmp_path / "room")
    (tmp_path / "room.json").write_text('{"laser_noise_stddev_m": 0.01, "surface_points_stddev_m": 0.008}')
    world = build_world(mybot, map_yaml, start=np.array([1.6, 1.2, 0.0]))
    for given in (None, str(map_yaml), str(tmp_path / "." / "room.yaml")):
        exact = resolve_localization_map(given, world, 0.01)
        assert exact.grid.convention == "cells" and exact.built_by_laser_stddev_m is None
        assert exact.surface_stddev_m == 0.0
    # another map for the same world is what its figures say it is
    other = save_map(_hand_made_map(0.05, (-1.0, -1.0, 0.0)), tmp_path / "other")
    (tmp_path / "other.json").write_text('{"laser_noise_stddev_m": 0.01, "surface_points_stddev_m": 0.008}')
    given = resolve_localization_map(str(other), world, 0.01)
    assert given.grid.convention == "overlap" and given.built_by_laser_stddev_m == 0.01
    assert given.surface_stddev_m == 0.008


def _explore_route(robot, world_name, folder):
    """The shipped world's explore route as a waypoint file, and the world's spawn pose."""
    world = build_world(robot, world_name)
    route = dict(world.routes["explore"], frame="map")
    path = folder / f"{world_name}.route.yaml"
    path.write_text(yaml.safe_dump(route))
    return path, tuple(float(v) for v in world.spawn_map_T_base)


def test_ekf_icp_on_worlds_made_from_maps_is_as_exact_as_on_the_shipped_worlds(mybot, tmp_path):
    # Each shipped map, and the office world's geometry written as maps of 0.02, 0.05 and 0.1 m
    # cells, used as the world and localized on with ekf-icp: millimetres and a consistent
    # covariance (a world's walls are its map's cells). 6 s each (240 scans) along the shipped
    # world's explore route from its spawn. The corridor's axis is unobservable by design (no end
    # wall within the laser's range): its ATE there is odometry drift, which ekf-icp reports.
    cases = []
    for name in ("default", "office", "corridor"):
        route, start = _explore_route(mybot, name, tmp_path)
        cases.append((name, resources.maps_dir() / f"{name}.yaml", route, start))
    route, start = _explore_route(mybot, "office", tmp_path)
    office = build_world(mybot, "office")
    for resolution in (0.02, 0.05, 0.1):
        written = save_map(reference_grid(office, resolution), tmp_path / f"office_{resolution}")
        cases.append((f"office at {resolution} m", written, route, start))
    for name, map_yaml, route, start in cases:
        result = duckiesim.run(RunConfig(world=str(map_yaml), start=start, trajectory=str(route), duration=6.0),
                               progress=False)
        metrics = result.metrics
        assert metrics["corrections_applied"] > 200, name
        assert metrics["ate_rmse_m"] <= 0.005, (name, metrics["ate_rmse_m"])
        assert 1.0 <= metrics["nees_mean"] <= 6.0, (name, metrics["nees_mean"])
