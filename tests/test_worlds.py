"""Every shipped world compiles with the robot and steps with zero MuJoCo warnings."""

import mujoco
import numpy as np
import pytest

from duckiesim import resources
from duckiesim.sim import Simulation
from duckiesim.world import build_world


@pytest.mark.parametrize("name", resources.shipped_worlds())
def test_world_steps_one_second_without_warnings(mybot, name):
    world = build_world(mybot, name)
    simulation = Simulation(world, mybot, np.random.default_rng(0))
    simulation.set_cmd_vel(0.2, 0.3)
    for _ in range(40):
        frame = simulation.advance_to_next_scan()
    assert simulation.data.time == pytest.approx(1.0)
    warnings = {mujoco.mjtWarning(i).name: simulation.data.warning[i].number for i in range(len(simulation.data.warning))}
    assert not any(warnings.values()), warnings
    assert np.isfinite(frame.ranges).sum() > 100  # it sees its world
    assert abs(frame.map_T_base[2] - world.spawn_map_T_base[2]) > 0.1  # and it turned


def test_shipped_worlds_are_the_documented_ones():
    assert {"default", "corridor", "office"} <= set(resources.shipped_worlds())
    world_geoms = lambda name: sum(1 for _ in open(resources.worlds_dir() / f"{name}.xml") if "<geom " in _)
    assert world_geoms("office") > 40


def test_start_pose_and_spawn_site(mybot):
    assert np.allclose(build_world(mybot, "office").spawn_map_T_base, [0.0, -3.0, 0.0])
    world = build_world(mybot, "default", start=np.array([1.0, -1.0, 0.5]))
    simulation = Simulation(world, mybot, np.random.default_rng(0))
    np.testing.assert_allclose(simulation.map_T_base(), [1.0, -1.0, 0.5], atol=1e-9)


def test_wheel_data_links_point_at_the_shipped_folders():
    import pathlib

    package = pathlib.Path(resources.__file__).parent
    for kind in ("models", "worlds", "maps", "experiments"):
        link = package / "_data" / kind
        assert link.resolve() == (package.parent / kind).resolve()


def test_world_changes_reach_the_simulation_but_not_the_map(mybot):
    from duckiesim.config import ExtraObstacle

    world = build_world(mybot, "default", remove_geoms=("box_ne",),
                        add_obstacles=(ExtraObstacle(name="crate", x=1.0, y=0.0, size=(0.2, 0.2)),))
    names = {o.name for o in world.obstacles}
    assert "box_ne" not in names and "crate" in names
    simulation = Simulation(world, mybot, np.random.default_rng(0))
    true = simulation.lidar.true_ranges(simulation.data, simulation.world_T_laser())
    ahead = np.argmin(np.abs(mybot.laser.angles))
    # laser 0.15 m ahead of the spawn at the origin, the crate's face at x = 0.8
    assert true[ahead] == pytest.approx(0.65 / np.cos(mybot.laser.angles[ahead]), abs=1e-6)
