"""The robot description: numbers from the seed's xacro, and clear errors for broken ones."""

import math
from pathlib import Path

import numpy as np
import pytest

from duckiesim import resources
from duckiesim.errors import RobotDescriptionError
from duckiesim.robot import expand_xacro, load_robot, parse_urdf


def test_mybot_matches_the_seed(mybot):
    assert (mybot.left_wheel_joint, mybot.right_wheel_joint) == ("left_wheel_hinge", "right_wheel_hinge")
    assert mybot.wheel_radius == pytest.approx(0.1)
    assert mybot.wheel_separation == pytest.approx(0.3)
    assert mybot.axle_x == pytest.approx(0.1)
    laser = mybot.laser
    assert (laser.samples, laser.update_rate, laser.link) == (720, 40.0, "hokuyo")
    assert laser.angle_min == pytest.approx(-math.pi / 2, abs=1e-6)
    assert laser.angle_max == pytest.approx(math.pi / 2, abs=1e-6)
    assert (laser.range_min, laser.range_max, laser.range_resolution) == (0.1, 30.0, 0.01)
    assert (laser.noise_mean, laser.noise_stddev) == (0.0, 0.01)
    # hokuyo at (0.15, 0, 0.1) from the chassis, whose origin is 0.1 m above the footprint
    np.testing.assert_allclose(mybot.base_T_laser_3d[:3, 3], [0.15, 0.0, 0.2], atol=1e-12)
    assert mybot.frictionless_links == ("caster_wheel",)
    assert mybot.max_wheel_torque == 20.0


def test_the_shipped_robot_is_self_consistent(mybot):
    """Its plugin numbers agree with its geometry: no notice on every run (a user's robot that
    disagrees still gets one, see test_cli_values.py)."""
    assert mybot.notices == ()


def test_xacro_arguments_reach_the_laser_spec():
    robot = load_robot(args={"samples": "360", "laser_stddev": "0.02"})
    assert robot.laser.samples == 360 and robot.laser.noise_stddev == 0.02


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_find_and_package_uris_resolve_from_the_package_map(tmp_path):
    package = tmp_path / "my_pkg"
    package.mkdir()
    (package / "part.xacro").write_text(
        '<robot xmlns:xacro="http://www.ros.org/wiki/xacro"><link name="extra">'
        '<visual><geometry><mesh filename="package://my_pkg/mesh.stl"/></geometry></visual></link></robot>')
    main = _write(tmp_path / "robot.xacro",
                  '<robot name="r" xmlns:xacro="http://www.ros.org/wiki/xacro">'
                  '<xacro:include filename="$(find my_pkg)/part.xacro"/></robot>')
    urdf = expand_xacro(main, packages={"my_pkg": package})
    assert f"{package.resolve()}/mesh.stl" in urdf and "package://" not in urdf


ROBOT_WITHOUT = {
    "wheels": lambda text: text.replace('type="continuous"', 'type="fixed"'),
    "laser": lambda text: text.replace('type="ray"', 'type="camera"'),
}


def _shipped_urdf():
    return expand_xacro(resources.default_robot())


@pytest.mark.parametrize("missing, message", [("wheels", "continuous"), ("laser", "ray sensor")])
def test_a_urdf_without_what_duckiesim_needs_is_rejected(missing, message):
    with pytest.raises(RobotDescriptionError, match=message):
        parse_urdf(ROBOT_WITHOUT[missing](_shipped_urdf()), "broken.urdf")


@pytest.mark.parametrize("body, message", [
    ('<robot name="r"><link name="a">', "XML error"),
    ('<robot name="r" xmlns:xacro="http://www.ros.org/wiki/xacro"><xacro:include filename="nope.xacro"/></robot>',
     "nope.xacro"),
    ('<robot name="r" xmlns:xacro="http://www.ros.org/wiki/xacro"><xacro:include filename="$(find ghost)/a.xacro"/>'
     '</robot>', "unknown package 'ghost'"),
])
def test_broken_xacro_files_give_one_clear_error(tmp_path, body, message):
    path = _write(tmp_path / "bad.xacro", body)
    with pytest.raises(RobotDescriptionError, match=message) as error:
        expand_xacro(path)
    assert str(path) in str(error.value) and "\n" not in str(error.value)
