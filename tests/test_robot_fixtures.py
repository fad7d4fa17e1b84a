"""Robot descriptions in the conventions of the common ROS robots (tests/robots/) drive, sense and
localize as they describe: commanded against achieved motion, encoders against the true path, the
laser against analytic ray casting in a room of known geometry, ekf-icp against ground truth."""

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from duckiesim import resources, se2
from duckiesim.config import RunConfig
from duckiesim.robot import load_robot
from duckiesim.runner import run
from duckiesim.sim import Simulation
from duckiesim.world import build_world

ROBOTS = Path(__file__).parent / "robots"


@dataclass(frozen=True)
class Fixture:
    name: str
    xacro: Path | None  # None: the shipped mybot
    packages: dict
    laser: str | None = None
    # what the description says, by hand from its text
    radius: float = 0.0
    separation: float = 0.0
    signs: tuple = (1.0, 1.0)
    samples: int = 0
    full_turn: bool = False
    laser_xyz: tuple = ()
    laser_yaw: float = 0.0
    mirrored: bool = False  # mounted upside down


def _fixture(name, package, xacro, **values):
    return Fixture(name, ROBOTS / package / "urdf" / xacro, {package: ROBOTS / package}, **values)


FIXTURES = [
    Fixture("mybot", None, {}, radius=0.1, separation=0.3, samples=720, laser_xyz=(0.15, 0.0, 0.2)),
    _fixture("burger_like", "burger_like_description", "burger_like.urdf.xacro", radius=0.033, separation=0.16,
             samples=360, full_turn=True, laser_xyz=(-0.032, 0.0, 0.182)),
    _fixture("ros2_bot", "ros2_bot_description", "ros2_bot.urdf.xacro", radius=0.05, separation=0.28,
             signs=(1.0, -1.0), samples=1081, laser_xyz=(0.09, 0.0, 0.115)),
    _fixture("gz_bot front", "gz_bot_description", "gz_bot.urdf.xacro", radius=0.08, separation=0.42,
             samples=720, full_turn=True, laser_xyz=(0.18, 0.0, 0.21)),
    _fixture("gz_bot rear", "gz_bot_description", "gz_bot.urdf.xacro", laser="rear_lidar", radius=0.08,
             separation=0.42, samples=181, laser_xyz=(-0.22, 0.0, 0.2), laser_yaw=math.pi, mirrored=True),
]
IDS = [f.name for f in FIXTURES]

# A closed room: inner faces at x = +/-2.5 and y = +/-2, walls 0.6 m tall.
ROOM = """<mujoco model="fixture_room">
  <worldbody>
    <geom name="floor" type="plane" size="4 4 0.1"/>
    <geom name="north" type="box" pos="0 2.1 0.3" size="2.7 0.1 0.3"/>
    <geom name="south" type="box" pos="0 -2.1 0.3" size="2.7 0.1 0.3"/>
    <geom name="east" type="box" pos="2.6 0 0.3" size="0.1 2.0 0.3"/>
    <geom name="west" type="box" pos="-2.6 0 0.3" size="0.1 2.0 0.3"/>
  </worldbody>
</mujoco>
"""
OPEN = """<mujoco model="open_floor">
  <worldbody>
    <geom name="floor" type="plane" size="20 20 0.1"/>
    <geom name="far_wall" type="box" pos="15 0 0.3" size="0.1 5 0.3"/>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module", params=FIXTURES, ids=IDS)
def robot_fixture(request):
    fixture = request.param
    return fixture, load_robot(fixture.xacro, packages=fixture.packages, laser=fixture.laser)


def _world_file(tmp_path_factory, text, name):
    path = tmp_path_factory.mktemp("worlds") / f"{name}.xml"
    path.write_text(text)
    return path


def test_reads_what_the_description_says(robot_fixture):
    fixture, robot = robot_fixture
    assert robot.wheel_radius == pytest.approx(fixture.radius)
    assert robot.wheel_separation == pytest.approx(fixture.separation, abs=1e-4)
    assert robot.wheel_signs == fixture.signs
    laser = robot.laser
    assert laser.samples == fixture.samples and laser.full_turn == fixture.full_turn
    np.testing.assert_allclose(robot.base_T_laser_3d[:3, 3], fixture.laser_xyz, atol=2e-3)
    assert abs(se2.wrap_angle(robot.base_T_laser[2] - fixture.laser_yaw)) < 1e-6
    assert robot.laser_mirrored == fixture.mirrored
    directions = np.mod(laser.angles, 2 * np.pi)
    gaps = np.diff(np.sort(directions))
    assert gaps.min() > 0.5 * laser.angle_increment  # no beam repeats another's direction
    if laser.full_turn:
        assert laser.angle_increment == pytest.approx(2 * np.pi / laser.samples)


def _drive(simulation, v, w, seconds):
    """Hold (v, w) for ``seconds``; the mean true twist over the part after the ramp."""
    simulation.set_cmd_vel(v, w)
    period = simulation.robot.laser.period
    steps = max(1, round(seconds / period))
    settle = min(steps - 1, math.ceil(0.75 / period))
    twists = []
    for index in range(steps):
        simulation.advance_to_next_scan()
        if index >= settle:
            twists.append(simulation.base_twist())
    return np.mean(twists, axis=0)


def test_drives_a_square_as_commanded_and_the_encoders_follow(robot_fixture, tmp_path_factory):
    fixture, robot = robot_fixture
    world = build_world(robot, _world_file(tmp_path_factory, OPEN, "open"), start=np.zeros(3))
    simulation = Simulation(world, robot, np.random.default_rng(0))
    speed, turn_rate, side = 0.25, 0.8, 1.0
    for _ in range(4):
        v, w = _drive(simulation, speed, 0.0, side / speed)
        assert v == pytest.approx(speed, rel=0.02) and abs(w) < 0.02 * turn_rate
        v, w = _drive(simulation, 0.0, turn_rate, (math.pi / 2) / turn_rate)
        assert w == pytest.approx(turn_rate, rel=0.02) and abs(v) < 0.02 * speed
    _drive(simulation, 0.0, 0.0, 1.0)
    true = simulation.map_T_base()
    odometry = simulation.odometry.odom_T_base  # odom starts at the start pose, the map's origin here
    path_length = 4 * side
    assert np.linalg.norm(odometry[:2] - true[:2]) < 0.01 * path_length
    assert abs(se2.wrap_angle(odometry[2] - true[2])) < 0.01 * 2 * np.pi
    root_height = simulation.data.qpos[simulation._root_qpos + 2]
    assert abs(root_height + robot.wheel_bottom_z) < 0.01  # standing on its wheels, not bounced off the floor


def _hand_ranges(map_T_laser, angles, mirrored=False):
    """Distance from the laser to the room's inner faces (x = +/-2.5, y = +/-2)."""
    x, y, yaw = map_T_laser
    bearings = yaw + (-angles if mirrored else angles)
    c, s = np.cos(bearings), np.sin(bearings)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (2.5 - x) / c, (-2.5 - x) / c)
        ty = np.where(s > 0, (2.0 - y) / s, (-2.0 - y) / s)
    return np.minimum(np.abs(tx), np.abs(ty))


def test_the_laser_matches_analytic_ray_casting(robot_fixture, tmp_path_factory):
    fixture, robot = robot_fixture
    start = np.array([0.4, -0.3, 0.5])
    world = build_world(robot, _world_file(tmp_path_factory, ROOM, "room"), start=start)
    simulation = Simulation(world, robot, np.random.default_rng(1))
    laser = robot.laser
    map_T_laser = se2.compose(simulation.map_T_base(), robot.base_T_laser)
    np.testing.assert_allclose(simulation.map_T_base()[:2], start[:2], atol=1e-3)
    expected = _hand_ranges(map_T_laser, laser.angles, mirrored=fixture.mirrored)
    scans = np.array([simulation.lidar.scan(simulation.data, simulation.world_T_laser()) for _ in range(40)],
                     dtype=float)
    sigma = laser.noise_stddev
    margin = 5 * sigma + laser.range_resolution
    inside = (expected > laser.range_min + margin) & (expected < laser.range_max - margin)
    assert inside.sum() > 0.3 * laser.samples
    assert np.isfinite(scans[:, inside]).all()  # every beam that should return does
    beyond = expected > laser.range_max + margin
    assert np.isposinf(scans[:, beyond]).all()  # and none that should not
    residuals = (scans[:, inside] - expected[inside]).ravel()
    assert abs(residuals.mean() - laser.noise_mean) < 1e-3
    described = math.sqrt(sigma**2 + laser.range_resolution**2 / 12)  # the noise, then the quantization
    assert abs(residuals.std() - described) < 0.1 * described


def test_ekf_icp_localizes_it_on_a_map_built_for_it(robot_fixture, tmp_path):
    """The default world mapped with this robot's own laser (120 s explore at the true poses), then
    localized on that map."""
    import dataclasses

    from duckiesim.mapmaker import build_map
    from duckiesim.mapping import MappingConfig

    fixture, robot = robot_fixture
    base = RunConfig(robot=str(fixture.xacro) if fixture.xacro else None,
                     packages={k: str(v) for k, v in fixture.packages.items()}, laser=fixture.laser, seed=0)
    build_map(dataclasses.replace(base, trajectory="explore", duration=120.0, mapping=MappingConfig(poses="truth")),
              tmp_path / "map", progress=False)
    metrics = run(dataclasses.replace(base, map=str(tmp_path / "map.yaml"), trajectory="figure8", duration=30.0),
                  progress=False).metrics
    assert metrics["ate_rmse_m"] <= 0.01, {k: v for k, v in metrics.items() if "ate" in k or "nees" in k}
    assert metrics["nees_mean"] <= 6.0 and metrics["health_lost_s"] == 0


def test_a_route_too_tight_for_a_bigger_robot_says_so_before_the_run(tmp_path, caplog):
    from duckiesim.robot import expand_xacro
    from duckiesim.runner import prepare

    urdf = expand_xacro(resources.default_robot())
    chassis = '<box size="0.4 0.2 0.1"/>'
    assert urdf.count(chassis) == 2  # collision and visual
    big = tmp_path / "big.urdf"
    big.write_text(urdf.replace(chassis, '<box size="1.3 1.0 0.1"/>'))
    caplog.set_level("WARNING", logger="duckiesim.runner")
    setup = prepare(RunConfig(robot=str(big), trajectory="explore", duration=1.0, localizer="none"))
    assert setup.robot.body_radius_m == pytest.approx(math.hypot(0.65, 0.5), abs=1e-6)  # the chassis' corner
    warnings = [r.getMessage() for r in caplog.records if "trajectory 'explore' passes" in r.getMessage()]
    assert len(warnings) == 1 and "reaches 0.82 m" in warnings[0]
    caplog.clear()
    prepare(RunConfig(trajectory="explore", duration=1.0, localizer="none"))  # mybot fits the route it was drawn for
    assert not [r for r in caplog.records if "passes" in r.getMessage()]


def test_robots_prints_what_was_read_and_fixed(capsys):
    from duckiesim.cli import main

    ros2 = FIXTURES[2]
    assert main(["robots", str(ros2.xacro), "--package", f"ros2_bot_description={ROBOTS / 'ros2_bot_description'}"]) == 0
    text = capsys.readouterr().out
    assert "ros2_bot (" in text and "radius 0.0500 m, separation 0.2800 m" in text
    assert "right right_wheel_joint - (reversed)" in text
    assert "'utm_laser' on laser_frame: 1081 beams over -135.0..135.0 deg, 0.250 deg apart, 40 Hz, 0.1-30 m" in text
    assert "link 'base_link': inertia's principal moments (0.01, 0.02, 0.06)" in text  # what was fixed, and why
    assert "shell.dae is in a format MuJoCo cannot read" in text
    gz = FIXTURES[3]
    package = f"gz_bot_description={ROBOTS / 'gz_bot_description'}"
    assert main(["urdf", str(gz.xacro), "--package", package, "--summary", "--laser", "rear_lidar"]) == 0
    text = capsys.readouterr().out
    assert "'rear_lidar' on rear_lidar_link: 181 beams" in text and "other lasers  front_lidar" in text
    assert main(["robots", str(gz.xacro), "--package", package, "--laser", "side_lidar"]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert error == [f"duckiesim: error: {gz.xacro}: no laser named 'side_lidar' (--laser); it has: front_lidar (on "
                     f"front_lidar_link), rear_lidar (on rear_lidar_link)"]
