"""Values on the command line: poses with negative numbers (`--start -1,2,0`), non-finite poses
refused in one line; and the shipped robot, whose diff-drive plugin now agrees with its geometry
(a user's robot that disagrees still gets the warnings)."""

from __future__ import annotations

import logging
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from duckiesim import resources
from duckiesim.cli import _build_parser, main
from duckiesim.robot import load_robot

# free in worlds/default.xml: the nearest obstacles are box_nw at (-3.4, 2.6) and cylinder_n at (0.4, 3.3)
START = [-1.0, 2.0, 0.0]
FAST = ["--localizer", "none", "--duration", "0.5", "--no-progress"]


def _config(out: Path) -> dict:
    return yaml.safe_load((out / "config.yaml").read_text())


@pytest.mark.parametrize("words", [["--start", "-1,2,0"], ["--start=-1,2,0"], ["--start", "-1.0,2,-0"]])
def test_run_start_with_a_negative_number(tmp_path, words):
    out = tmp_path / "out"
    assert main(["run", *words, *FAST, "--out", str(out)]) == 0
    assert _config(out)["start"] == START
    first = np.loadtxt(out / "groundtruth.tum", ndmin=2)[0]
    assert first[1:3] == pytest.approx(START[:2], abs=0.01)  # 25 ms of driving from the start


def test_run_initial_pose_with_negative_numbers(tmp_path):
    out = tmp_path / "out"
    assert main(["run", "--start", "-1,2,0", "--initial-pose", "-1.05,2,-0.1", *FAST, "--out", str(out)]) == 0
    config = _config(out)
    assert config["start"] == START and config["initial_pose"] == [-1.05, 2.0, -0.1]


def test_parser_takes_negative_poses_and_still_knows_a_missing_value():
    parser = _build_parser()
    args = parser.parse_args(["run", "--start", "-1,-2,-0.5", "--initial-pose", "-.5,0,3"])
    assert args.start == (-1.0, -2.0, -0.5) and args.initial_pose == (-0.5, 0.0, 3.0)
    assert parser.parse_args(["run", "--initial-pose", "unknown"]).initial_pose == "unknown"
    assert parser.parse_args(["map", "--start", "-1,2,0", "--out", "x"]).start == (-1.0, 2.0, 0.0)
    assert parser.parse_args(["-v", "run", "--start", "-1,2,0"]).start == (-1.0, 2.0, 0.0)


@pytest.mark.parametrize("argv, expected", [
    (["run", "--start", "--duration", "1"], "argument --start: expected one argument"),
    (["run", "--start", "-1,2"], "expected X,Y,YAW (three numbers), got '-1,2'"),
    (["run", "--bogus", "-1"], "unrecognized arguments: --bogus -1"),
])
def test_other_mistakes_stay_one_line_errors(capsys, argv, expected):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("duckiesim: error: ") and expected in err, err


def test_map_start_with_a_negative_number(tmp_path):
    prefix = tmp_path / "m"
    assert main(["map", "--start", "-1,2,0", "--duration", "0.5", "--no-progress", "--out", str(prefix)]) == 0
    assert yaml.safe_load(prefix.with_name("m.config.yaml").read_text())["start"] == START
    assert np.loadtxt(prefix.with_name("m.tum"), ndmin=2)[0, 1:3] == pytest.approx(START[:2], abs=0.01)


@pytest.mark.parametrize("argv", [
    ["run", "--start", "nan,0,0"], ["run", "--start", "-inf,0,0"], ["run", "--start", "0,2,inf"],
    ["run", "--initial-pose", "0,NaN,0"], ["run", "--initial-pose=-Infinity,0,0"],
    ["map", "--start", "0,0,nan", "--out", "PREFIX"],
])
def test_non_finite_poses_are_one_line_errors(tmp_path, capsys, monkeypatch, argv):
    monkeypatch.chdir(tmp_path)
    extra = [*FAST, "--out", str(tmp_path / "out")] if argv[0] == "run" else []
    assert main([*argv, *extra]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert re.fullmatch(r"duckiesim: error: (run|map): argument --(start|initial-pose): expected X,Y,YAW "
                        r"\(three finite numbers\), got '[^']+'\n", err), err
    assert not any(tmp_path.iterdir())  # nothing written


# -- the shipped robot's diff-drive plugin --------------------------------------------------------

def _robot_warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "duckiesim.robot" and r.levelno == logging.WARNING]


def test_the_shipped_robot_is_self_consistent(caplog):
    caplog.set_level(logging.WARNING, logger="duckiesim.robot")
    robot = load_robot()
    assert robot.notices == ()
    assert not _robot_warnings(caplog)
    # the geometry the shipped maps were built with, unchanged
    assert robot.wheel_radius == pytest.approx(0.1, abs=1e-12)
    assert robot.wheel_separation == pytest.approx(0.3, abs=1e-12)
    assert robot.axle_x == pytest.approx(0.1, abs=1e-12)
    assert robot.max_wheel_torque == 20.0
    plugin = re.search(r"<wheelSeparation>(.*?)</wheelSeparation>\s*<wheelDiameter>(.*?)</wheelDiameter>", robot.urdf)
    assert plugin and float(plugin[1]) == pytest.approx(0.3) and float(plugin[2]) == pytest.approx(0.2)


def test_a_robot_whose_plugin_disagrees_still_warns(tmp_path, caplog):
    copy = tmp_path / "mybot"
    shutil.copytree(resources.default_robot().parent, copy)
    gazebo = copy / "mybot.gazebo"
    text, count = re.subn(r"<wheelSeparation>.*?</wheelSeparation>", "<wheelSeparation>0.4</wheelSeparation>",
                          gazebo.read_text())
    text, count2 = re.subn(r"<wheelDiameter>.*?</wheelDiameter>", "<wheelDiameter>0.1</wheelDiameter>", text)
    assert count == count2 == 1
    gazebo.write_text(text)
    caplog.set_level(logging.WARNING, logger="duckiesim.robot")
    robot = load_robot(copy / "mybot.xacro")
    joined = " ".join(robot.notices)
    assert "wheel separation of 0.4 m" in joined and "gives 0.3" in joined
    assert "wheel diameter of 0.1 m" in joined and "gives 0.2" in joined
    warnings = _robot_warnings(caplog)
    assert len(warnings) == 2 and all(str(copy / "mybot.xacro") in w and "using the geometry" in w for w in warnings)
    # the geometry wins
    assert (robot.wheel_radius, robot.wheel_separation) == pytest.approx((0.1, 0.3))
