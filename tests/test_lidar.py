"""The laser against hand-computed distances in a box room (inner faces at x = +/-2, y = +/-1.5)."""

import dataclasses

import numpy as np
import pytest

from duckiesim.lidar import Lidar
from duckiesim.sim import Simulation
from duckiesim.world import build_world

BOX_ROOM = """<mujoco model="box_room">
  <worldbody>
    <geom name="floor" type="plane" size="3 3 0.1"/>
    <geom name="north" type="box" pos="0 1.6 0.25" size="2.2 0.1 0.25"/>
    <geom name="south" type="box" pos="0 -1.6 0.25" size="2.2 0.1 0.25"/>
    <geom name="east" type="box" pos="2.1 0 0.25" size="0.1 1.5 0.25"/>
    <geom name="west" type="box" pos="-2.1 0 0.25" size="0.1 1.5 0.25"/>
  </worldbody>
</mujoco>
"""
START = np.array([0.3, -0.2, 0.4])


def hand_ranges(map_T_base, angles):
    """Distance from the laser (0.15 m ahead of base_link) to the room's inner faces."""
    x, y, yaw = map_T_base
    lx, ly = x + 0.15 * np.cos(yaw), y + 0.15 * np.sin(yaw)
    c, s = np.cos(yaw + angles), np.sin(yaw + angles)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (2.0 - lx) / c, (-2.0 - lx) / c)
        ty = np.where(s > 0, (1.5 - ly) / s, (-1.5 - ly) / s)
    return np.minimum(np.abs(tx), np.abs(ty))


@pytest.fixture(scope="module")
def room(tmp_path_factory, mybot):
    path = tmp_path_factory.mktemp("worlds") / "box_room.xml"
    path.write_text(BOX_ROOM)
    return build_world(mybot, path, start=START)


def test_scan_matches_hand_computed_distances(room, mybot):
    simulation = Simulation(room, mybot, np.random.default_rng(3))
    expected = hand_ranges(START, mybot.laser.angles)
    residuals = []
    for _ in range(30):  # the robot stands still at its start pose: same truth, fresh noise
        ranges = simulation.lidar.scan(simulation.data, simulation.world_T_laser())
        assert np.isfinite(ranges).all()
        residuals.append(ranges.astype(float) - expected)
    residuals = np.concatenate(residuals)
    assert abs(residuals.mean()) < 1e-3
    stddev = mybot.laser.noise_stddev
    assert abs(residuals.std() - stddev) < 0.1 * stddev
    # quantized to the spec's resolution
    np.testing.assert_allclose(np.round(ranges / 0.01) * 0.01, ranges, atol=1e-6)


def test_noise_free_ranges_are_exact(room, mybot):
    simulation = Simulation(room, mybot, np.random.default_rng(0))
    true = simulation.lidar.true_ranges(simulation.data, simulation.world_T_laser())
    np.testing.assert_allclose(true, hand_ranges(START, mybot.laser.angles), atol=1e-9)


def test_beyond_range_max_is_inf_and_below_range_min_is_minus_inf(room, mybot):
    spec = dataclasses.replace(mybot.laser, range_max=2.0, range_min=1.6, noise_stddev=0.0)
    simulation = Simulation(room, mybot, np.random.default_rng(0))
    lidar = Lidar(room.model, spec, np.random.default_rng(0))
    ranges = lidar.scan(simulation.data, simulation.world_T_laser())
    expected = hand_ranges(START, spec.angles)
    far, near = expected > 2.0 + 0.01, expected < 1.6 - 0.01
    assert far.sum() > 50 and near.sum() > 50
    assert np.all(ranges[far] == np.inf)
    assert np.all(ranges[near] == -np.inf)
    inside = ~far & ~near & (np.abs(expected - 2.0) > 0.01) & (np.abs(expected - 1.6) > 0.01)
    np.testing.assert_allclose(ranges[inside], expected[inside], atol=0.0051)
