"""Collisions are ground truth: MuJoCo's contacts between the robot's body and the world's obstacles,
counted in metrics.json; scripted drivers stop at one; the bump scenario pushes on purpose."""

import numpy as np
import pytest

from duckiesim.config import RunConfig
from duckiesim.robot import load_robot
from duckiesim.runner import run
from duckiesim.world import build_world, clear_distance_ahead

BUMP_START = (3.8, 0.0, 0.0)  # facing the default world's east wall, whose inner face is at x = 5.0


def test_clear_distance_ahead_is_the_gap_to_the_wall(mybot):
    world = build_world(mybot, "default", start=np.array(BUMP_START))
    # mybot's chassis reaches 0.2 m ahead of its footprint link: 5.0 - 3.8 - 0.2
    assert clear_distance_ahead(world, mybot.footprint_xy, np.array(BUMP_START)) == pytest.approx(1.0, abs=0.006)
    # facing into the room, the first thing ahead is the west wall's cylinder beyond the spawn's free space
    assert clear_distance_ahead(world, mybot.footprint_xy, np.array([0.0, 0.0, np.pi])) == pytest.approx(
        4.2 - 0.2 - 0.2, abs=0.006)  # cylinder_w (r 0.2 at x = -4.2), chassis front at 0.2


def test_bump_reports_the_collision_and_the_localizer_holds():
    metrics = run(RunConfig(trajectory="bump", start=BUMP_START, duration=12.0, seed=0), progress=False).metrics
    assert metrics["collisions"] == 1 and metrics["first_collision_obstacle"] == "wall_east"
    # 1.0 m at 0.2 m/s after a 0.2 s ramp; then 3 s of pushing before it backs off
    assert metrics["first_collision_s"] == pytest.approx(5.1, abs=0.3)
    assert 3.0 <= metrics["collision_s"] <= 4.2
    assert metrics["odometry_drift_m"] > 0.05  # the wheels slipped: the odometry lied
    assert metrics["ate_max_m"] <= 0.05 and metrics["health_lost_s"] == 0
    assert not metrics["ended_by_collision"]


def test_a_scripted_driver_stops_at_a_collision_unless_told_to_go_on():
    stopped = run(RunConfig(world="corridor", trajectory="square", duration=30.0, localizer="none"),
                  progress=False)
    metrics = stopped.metrics
    assert metrics["ended_by_collision"] and metrics["ended_early"] and metrics["collisions"] == 1
    assert metrics["sim_seconds"] < 15.0 and metrics["first_collision_s"] == pytest.approx(metrics["sim_seconds"])
    pushed = run(RunConfig(world="corridor", trajectory="square", duration=30.0, localizer="none",
                           on_collision="continue"), progress=False).metrics
    assert not pushed["ended_by_collision"] and pushed["sim_seconds"] == pytest.approx(30.0)
    assert pushed["collision_s"] > 1.0 and pushed["first_collision_s"] == pytest.approx(metrics["first_collision_s"])


def test_a_bigger_robot_than_the_route_collides_and_says_so(tmp_path):
    from duckiesim import resources
    from duckiesim.robot import expand_xacro

    urdf = expand_xacro(resources.default_robot())
    big = tmp_path / "big.urdf"
    big.write_text(urdf.replace('<box size="0.4 0.2 0.1"/>', '<box size="1.3 1.0 0.1"/>'))
    assert load_robot(big).body_radius_m > 0.8
    metrics = run(RunConfig(robot=str(big), trajectory="explore", duration=60.0, localizer="none"),
                  progress=False).metrics
    assert metrics["collisions"] >= 1 and metrics["ended_by_collision"]
