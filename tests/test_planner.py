"""Driving anywhere: an exploration tour planned for the robot through any world's free space (MJCF
or map) drives without touching anything (MuJoCo's contacts) and its laser sees the free space the
robot can reach (what the simulated scans actually saw); a path to a goal gets there."""

import shutil

import numpy as np
import pytest
from scipy import ndimage

from duckiesim import resources
from duckiesim.config import RunConfig
from duckiesim.maps import OccupancyGrid, save_map
from duckiesim.robot import load_robot
from duckiesim.runner import run
from duckiesim.world import build_world, reference_grid

RESOLUTION = 0.05


def _seen_share(out, world_path, start_xy):
    """Share of the free cells connected to the start that the run's scans passed through or ended in."""
    robot = load_robot()
    grid = reference_grid(build_world(robot, world_path), resolution=RESOLUTION)
    labels, _ = ndimage.label(grid.free, structure=np.ones((3, 3)))
    rows, cols = grid.world_to_cell(np.asarray(start_xy, dtype=float)[None])
    reachable = labels == labels[rows[0], cols[0]]
    scans = np.load(out / "scans.npz")
    every_beam = 2 if len(robot.beam_angles) > 360 else 1
    ranges, poses = scans["ranges"][::10, ::every_beam].astype(float), scans["laser_poses"][::10]  # every 0.25 s
    angles = robot.beam_angles[::every_beam]
    seen = np.zeros_like(reachable)
    reach = np.where(np.isfinite(ranges), ranges, np.where(np.isposinf(ranges), robot.laser.range_max, 0.0))
    for pose, beam_reach in zip(poses, reach):
        counts = np.ceil(beam_reach / (RESOLUTION / 2)).astype(int)
        beam = np.repeat(np.arange(len(angles)), counts)
        t = (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)) * (RESOLUTION / 2)
        bearings = pose[2] + angles[beam]
        points = pose[None, :2] + t[:, None] * np.column_stack([np.cos(bearings), np.sin(bearings)])
        r, c = grid.world_to_cell(points)
        keep = grid.in_bounds(r, c)
        seen[r[keep], c[keep]] = True
    return (seen & reachable).sum() / reachable.sum()


def _room_map(folder):
    """An 8 x 6 m room at 0.05 m cells: a partition with a 1.2 m door, a pillar and a desk."""
    cells = np.zeros((120, 160), dtype=np.int8)
    cells[:3, :], cells[-3:, :], cells[:, :3], cells[:, -3:] = 100, 100, 100, 100
    cells[:, 78:82] = 100
    cells[50:74, 78:82] = 0  # the door, 1.2 m
    cells[20:30, 30:40] = 100  # a pillar
    cells[80:100, 110:140] = 100  # a desk
    save_map(OccupancyGrid(cells, RESOLUTION, (-4.0, -3.0, 0.0)), folder / "room")
    return folder / "room.yaml"


def _copy(world, folder):
    return shutil.copy(resources.worlds_dir() / f"{world}.xml", folder / f"{world}.xml")  # no routes: planned


@pytest.mark.parametrize("kind", ["shipped default", "shipped corridor", "shipped office", "planned default",
                                  "planned office", "planned corridor", "planned map"])
def test_explore_touches_nothing_and_sees_the_reachable_free_space(kind, tmp_path):
    origin, world = kind.split()
    start = None
    if origin == "planned":
        path = _room_map(tmp_path) if world == "map" else _copy(world, tmp_path)
        start = (-2.0, -1.0, 0.0) if world == "map" else None
    else:
        path = resources.worlds_dir() / f"{world}.xml"
    out = tmp_path / "run"
    result = run(RunConfig(world=str(path), trajectory="explore", duration=900.0, localizer="none", save_scans=True,
                           start=start), out, progress=False)
    metrics = result.metrics
    assert metrics["collisions"] == 0, metrics["first_collision_obstacle"]
    if origin == "planned":
        assert metrics["ended_early"] and not metrics["ended_by_collision"]  # the tour ended: it did not get stuck
    spawn = build_world(load_robot(), path, start=None if start is None else np.array(start)).spawn_map_T_base
    share = _seen_share(out, path, spawn[:2])
    if kind == "shipped corridor":  # its explore route keeps 30 m from both ends on purpose (an aperture test)
        assert share >= 0.80
    else:
        assert share >= 0.90


def test_a_goal_is_reached_on_a_path_that_touches_nothing(tmp_path):
    metrics = run(RunConfig(goal=(3.5, 1.0), duration=60.0, localizer="none"), tmp_path / "a", progress=False).metrics
    assert metrics["collisions"] == 0 and metrics["ended_early"]
    from duckiesim.tum import read_tum

    _, poses = read_tum(tmp_path / "a" / "groundtruth.tum")
    assert np.linalg.norm(poses[-1, :2] - [3.5, 1.0]) < 0.25
    # around the default world's box_ne, from the far side of the room
    metrics = run(RunConfig(goal=(3.5, 3.2), start=(-3.0, -1.0, 0.0), duration=120.0, localizer="none"),
                  tmp_path / "b", progress=False).metrics
    assert metrics["collisions"] == 0 and metrics["ended_early"]


@pytest.mark.parametrize("goal, message", [
    ((2.6, 2.4), "goal (2.6, 2.4) is not reachable by a robot reaching 0.42 m (+0.05 m): -0.03 m from a wall there"),
    ((40.0, 0.0), "goal (40, 0) is not reachable by a robot reaching 0.42 m (+0.05 m): outside the map"),
])
def test_an_unreachable_goal_is_a_clear_error(goal, message, tmp_path, capsys):
    from duckiesim.cli import main

    assert main(["run", "--goal", f"{goal[0]},{goal[1]}", "--localizer", "none", "--out", str(tmp_path / "x")]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [f"duckiesim: error: goal in "
                                                           f"{resources.worlds_dir() / 'default.xml'}: {message}"]
    assert not (tmp_path / "x").exists()
