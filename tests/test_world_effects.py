"""World effects against ground truth: people walking (never in a wall, giving way to the robot,
seen by the laser, in no map) and obstacles moved since the map was made."""

import math

import numpy as np
import pytest

from duckiesim.config import RunConfig, from_dict
from duckiesim.errors import ConfigError, WorldError
from duckiesim.maps import signed_distance
from duckiesim.runner import execute, prepare
from duckiesim.world import build_world, obstacle_shapes


def crowd_config(count, duration=20.0, **run):
    return from_dict(RunConfig, {"duration": duration, "world_changes": {"people": {"count": count}}, **run}, "test")


@pytest.fixture(scope="module")
def crowd_run():
    """20 people in the default world, ekf-icp on figure8 for 20 s; every scan's people and robot."""
    setup = prepare(crowd_config(20, save_scans=True))
    positions, robot = [], []
    original = setup.simulation.advance_to_next_scan

    def recording():
        frame = original()
        positions.append(setup.simulation.crowd.positions.copy())
        robot.append(frame.map_T_base[:2].copy())
        return frame

    setup.simulation.advance_to_next_scan = recording
    log, _, _ = execute(setup, progress=False)
    return setup, log, np.array(positions), np.array(robot)


def test_people_walk_in_the_free_space_and_give_way(crowd_run):
    setup, log, positions, robot = crowd_run
    people = setup.config.world_changes.people
    polygons, circles = obstacle_shapes(setup.world.obstacles)
    clearance = signed_distance(positions.reshape(-1, 2), polygons, circles)
    assert clearance.min() >= people.radius_m  # never in a wall or an obstacle
    walked = np.linalg.norm(positions[-1] - positions[0], axis=1)
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=2)
    assert steps.max() <= people.speed_m_s * setup.robot.laser.period + 1e-9
    assert np.median(walked) > 1.0  # they walk, not stand
    gaps = np.linalg.norm(positions - robot[:, None, :], axis=2)
    assert gaps.min() >= people.keep_away_m - people.speed_m_s * setup.robot.laser.period - 0.3
    apart = np.linalg.norm(positions[:, :, None] - positions[:, None, :], axis=3)
    apart[:, np.arange(20), np.arange(20)] = np.inf
    assert apart.min() >= 2 * people.radius_m


def test_the_laser_sees_the_people_and_ekf_icp_holds(crowd_run):
    setup, log, positions, robot = crowd_run
    # beams ending on a person: a range within 2 cm of the distance to a person's surface
    angles = setup.sensor.angles
    seen = 0
    for index in range(0, len(log.stamps), 20):
        x, y, yaw = log.map_T_base[index]
        lx, ly = x + 0.15 * math.cos(yaw), y + 0.15 * math.sin(yaw)
        ranges = log.ranges[index].astype(float)
        points = np.column_stack([lx + ranges * np.cos(yaw + angles), ly + ranges * np.sin(yaw + angles)])
        finite = np.isfinite(ranges)
        distance = np.linalg.norm(points[finite, None, :] - positions[index][None], axis=2).min(axis=1)
        seen += int(np.sum(np.abs(distance - setup.config.world_changes.people.radius_m) < 0.03))
    assert seen > 100
    truth, estimate = np.array(log.map_T_base), np.array(log.estimates)
    ate = np.sqrt(np.mean(np.sum((truth[:, :2] - estimate[:, :2]) ** 2, axis=1)))
    assert ate <= 0.02
    assert "lost" not in set(log.health)


def test_people_are_in_no_map_and_no_obstacle_list(crowd_run):
    setup, *_ = crowd_run
    assert not any(o.name.startswith("person_") for o in setup.world.obstacles)
    assert setup.localization_map is not None


def test_the_same_seed_walks_the_same_crowd():
    one, two = (prepare(crowd_config(5, duration=2.0)) for _ in range(2))
    for setup in (one, two):
        for _ in range(40):
            setup.simulation.advance_to_next_scan()
    np.testing.assert_array_equal(one.simulation.crowd.positions, two.simulation.crowd.positions)


def test_people_config_errors():
    with pytest.raises(ConfigError, match="people.count must be an integer"):
        from_dict(RunConfig, {"world_changes": {"people": {"count": -1}}}, "test")
    with pytest.raises(ConfigError, match="room for only"):
        prepare(crowd_config(200, duration=1.0))


def test_a_moved_obstacle_is_where_it_was_moved(mybot):
    before = {o.name: o for o in build_world(mybot, "default").obstacles}
    name = next(n for n in before if n.startswith("box"))
    after = {o.name: o for o in build_world(mybot, "default", move_geoms={name: (0.4, -0.2, 0.3)}).obstacles}
    np.testing.assert_allclose(after[name].center_xy, before[name].center_xy + [0.4, -0.2], atol=1e-9)
    assert math.remainder(after[name].yaw - before[name].yaw - 0.3, math.pi / 2) == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(WorldError, match="no geom named 'sofa'"):
        build_world(mybot, "default", move_geoms={"sofa": (1, 0, 0)})
    with pytest.raises(ConfigError, match="expected \\[dx, dy, dyaw\\]"):
        from_dict(RunConfig, {"world_changes": {"move": {name: [1, 2]}}}, "test")


def door_config(start, duration=3.0):
    return from_dict(RunConfig, {"world": "office", "duration": duration, "start": list(start), "localizer": "none",
                                 "world_changes": {"doors": [{"name": "middle", "x": 0.0, "y": 0.0, "width_m": 1.0,
                                                              "closed_s": 1.0, "open_s": 1.0, "travel_s": 0.5}]}},
                     "test")


def test_a_door_shuts_and_opens_its_doorway_on_its_timetable():
    """The office's middle door (x -0.5..0.5 on the y = 0 wall), seen from 2 m south: the beam straight
    ahead ends on the panel while it is shut (0-1 s), passes into the north room while it is open
    (1.5-2.5 s)."""
    setup = prepare(door_config((0.0, -2.0, math.pi / 2)))
    ahead = int(np.argmin(np.abs(setup.sensor.angles)))
    simulation, ranges = setup.simulation, {}
    for _ in range(120):
        frame = simulation.advance_to_next_scan()
        ranges[round(frame.stamp, 3)] = float(frame.ranges[ahead])
    panel = 2.0 - 0.15 - 0.02  # the laser 0.15 m ahead of base_link; half the panel's thickness
    assert ranges[0.5] == pytest.approx(panel, abs=0.04)
    assert ranges[2.0] > 4.0  # through the open doorway, to the north room's far side
    assert ranges[2.95] < ranges[2.0]  # shutting again after 2.5 s
    assert not any(o.name.startswith("door_") for o in setup.world.obstacles)  # in no map


def test_a_door_does_not_shut_on_the_robot():
    from duckiesim.doors import DoorTimetable

    doors = DoorTimetable(("d",), np.zeros((1, 2)), np.zeros(1), np.ones(1), np.ones(1), np.ones(1),
                          np.full(1, 0.5), np.zeros(1), hold_open_m=0.5)
    # shut 0-1 s, opening to 1.5, open to 2.5, due shut by 3: the robot stands in the doorway from 1 s
    for step in range(1, 121):
        doors.step(step * 0.025, 0.025, np.array([0.0, 0.1]) if step > 40 else np.array([5.0, 5.0]))
    assert doors.opening[0] == 1.0  # held open
    for step in range(121, 151):  # the robot leaves at 3 s: it shuts within its travel time (0.5 s)
        doors.step(step * 0.025, 0.025, np.array([5.0, 5.0]))
    assert doors.opening[0] == 0.0


def test_ekf_icp_tracks_through_the_office_while_its_middle_door_shuts_and_opens():
    """The office's explore route with the middle doorway's door cycling (shut 4 s, open 4 s), in no
    map: the scans see the door (they differ from the same seed's without it, where the doorway is),
    and ekf-icp's estimate stays within 2 cm of the truth, never lost nor uncertain."""
    from duckiesim.runner import summarize

    def scans_and_metrics(doors: bool):
        settings = {"world": "office", "trajectory": "explore", "duration": 98.0, "localizer": "ekf-icp",
                    "save_scans": True}
        if doors:
            settings["world_changes"] = {"doors": [{"name": "middle", "x": 0.0, "y": 0.0, "width_m": 1.0,
                                                    "closed_s": 4.0, "open_s": 4.0, "travel_s": 1.0}]}
        setup = prepare(from_dict(RunConfig, settings, "test"))
        log, interrupted, wall = execute(setup, progress=False)
        assert not interrupted
        return np.array(log.ranges), summarize(setup, log, wall)

    with_door, metrics = scans_and_metrics(True)
    without, _ = scans_and_metrics(False)
    changed = np.any(with_door != without, axis=1)
    assert 0.1 < changed.mean() < 0.9  # the scans with the doorway in sight, the door shut or moving
    assert metrics["ate_max_m"] < 0.02 and metrics["ate_rmse_m"] < 0.01
    assert metrics["health_lost_s"] == 0.0 and metrics["health_uncertain_s"] == 0.0
    assert metrics["collisions"] == 0
