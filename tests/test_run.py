"""Whole runs: the files DESIGN.md promises, determinism, and bad input from the command line."""

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml

from duckiesim import resources
from duckiesim.cli import main
from duckiesim.robot import expand_xacro
from duckiesim.tum import read_tum

WALL_CLOCK_KEYS = {"wall_seconds", "realtime_factor", "localizer_cpu_ms_median", "localizer_cpu_ms_p95",
                   "localizer_cpu_s_per_sim_s", "localizer_cpu_ms_per_correction_median",
                   "localizer_cpu_ms_per_correction_p95"}


def _run(out, *extra):
    return main(["run", "--duration", "3", "--no-progress", "--save-scans", "--out", str(out), *extra])


def _files(folder):
    return {path.name: path.read_bytes() for path in sorted(folder.iterdir())}


def test_run_writes_the_promised_files(tmp_path):
    assert _run(tmp_path / "a") == 0
    files = _files(tmp_path / "a")
    assert {"groundtruth.tum", "odometry.tum", "scans.npz", "metrics.json", "config.yaml", "report.png"} <= set(files)
    stamps, poses = read_tum(tmp_path / "a" / "groundtruth.tum")
    np.testing.assert_allclose(stamps, np.arange(1, 121) / 40.0)
    scans = np.load(tmp_path / "a" / "scans.npz")
    assert scans["ranges"].shape == (120, 720) and scans["ranges"].dtype == np.float32
    np.testing.assert_allclose(scans["laser_poses"][:, :2] - poses[:, :2],
                               0.15 * np.column_stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])]), atol=1e-3)
    metrics = json.loads(files["metrics.json"])
    assert metrics["seed"] == 0 and metrics["sim_seconds"] == pytest.approx(3.0) and metrics["realtime_factor"] > 0
    config = yaml.safe_load(files["config.yaml"])
    assert config["world"] == "default" and config["duration"] == 3.0 and config["trajectory"] == "figure8"


def test_same_seed_same_files_and_other_seed_differs(tmp_path):
    for name, seed in (("a", "7"), ("b", "7"), ("c", "8")):
        assert _run(tmp_path / name, "--seed", seed) == 0
    a, b, c = (_files(tmp_path / name) for name in "abc")
    for files in (a, b, c):
        metrics = json.loads(files.pop("metrics.json"))
        files["metrics.json"] = json.dumps({k: v for k, v in metrics.items() if k not in WALL_CLOCK_KEYS})
    assert a == b
    assert a["scans.npz"] != c["scans.npz"]


BAD_XACRO = '<robot name="r"><link name="a">'
NOT_MJCF = '<robot name="r"/>'


@pytest.mark.parametrize("args, message", [
    (["--world", "no_such_world"], "unknown world 'no_such_world'"),
    (["--world", "{tmp}/missing.xml"], "missing.xml: world file not found"),
    (["--world", "{tmp}/not_mjcf.xml"], "not_mjcf.xml: not an MJCF world"),
    (["--robot", "{tmp}/bad.xacro"], "bad.xacro: XML error"),
    (["--robot", "{tmp}/missing.xacro"], "missing.xacro: robot description not found"),
    (["--start", "1,2"], "expected X,Y,YAW"),
    (["--start", "3.4,-2.8,0"], "inside obstacle 'box_se'"),
    (["--duration", "-1"], "--duration must be in (0, 864000] s"),
    (["--trajectory", "zigzag"], "unknown trajectory 'zigzag'"),
    (["--config", "{tmp}/unknown_key.yaml"], "unknown key 'speeed'"),
    (["--robot", "{tmp}/no_wheels.urdf"], "continuous"),
    (["--robot", "{tmp}/no_laser.urdf"], "no Gazebo ray sensor"),
    (["--robot", "{tmp}/missing_include.xacro"], "nowhere.xacro"),
    (["--robot", "{tmp}/unknown_package.xacro"], "unknown package 'ghost'"),
])
def test_bad_input_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, args, message):
    (tmp_path / "bad.xacro").write_text(BAD_XACRO)
    (tmp_path / "not_mjcf.xml").write_text(NOT_MJCF)
    (tmp_path / "unknown_key.yaml").write_text("speeed: 3\n")
    urdf = expand_xacro(resources.default_robot())
    (tmp_path / "no_wheels.urdf").write_text(urdf.replace('type="continuous"', 'type="fixed"'))
    (tmp_path / "no_laser.urdf").write_text(urdf.replace('type="ray"', 'type="camera"'))
    xacro_ns = 'xmlns:xacro="http://www.ros.org/wiki/xacro"'
    (tmp_path / "missing_include.xacro").write_text(
        f'<robot name="r" {xacro_ns}><xacro:include filename="nowhere.xacro"/></robot>')
    (tmp_path / "unknown_package.xacro").write_text(
        f'<robot name="r" {xacro_ns}><xacro:include filename="$(find ghost)/a.xacro"/></robot>')
    out = tmp_path / "out"
    code = main(["run", "--no-progress", "--out", str(out), *[a.format(tmp=tmp_path) for a in args]])
    error = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert error[-1].startswith("duckiesim: error: ") and message in error[-1], error
    assert not [line for line in error if line.startswith("Traceback")]
    assert not out.exists()


def test_command_line_error_has_no_traceback_in_a_real_process(tmp_path):
    result = subprocess.run([sys.executable, "-m", "duckiesim.cli", "run", "--world", str(tmp_path / "nope.xml")],
                            capture_output=True, text=True)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines()[-1] == f"duckiesim: error: {tmp_path / 'nope.xml'}: world file not found"
    assert "Traceback" not in result.stderr


def test_urdf_command_writes_the_expanded_robot(tmp_path):
    assert main(["urdf", "-o", str(tmp_path / "mybot.urdf"), "--arg", "samples=360"]) == 0
    text = (tmp_path / "mybot.urdf").read_text()
    assert "<samples>360</samples>" in text and "left_wheel_hinge" in text and "xacro:" not in text


def test_ctrl_c_during_a_run_writes_whole_files_of_the_part_that_ran(tmp_path, capsys, monkeypatch):
    from duckiesim.sim import Simulation

    real_advance, calls = Simulation.advance_to_next_scan, []

    def advance_then_interrupt(self):
        calls.append(1)
        if len(calls) == 50:
            raise KeyboardInterrupt
        return real_advance(self)

    monkeypatch.setattr(Simulation, "advance_to_next_scan", advance_then_interrupt)
    code = main(["run", "--duration", "10", "--no-progress", "--out", str(tmp_path / "out")])
    assert code == 130
    assert "files of the part that ran are in" in capsys.readouterr().err
    stamps, _ = read_tum(tmp_path / "out" / "groundtruth.tum")
    assert len(stamps) == 49
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["interrupted"] is True and metrics["scans"] == 49
    assert not [p for p in (tmp_path / "out").iterdir() if p.name.startswith(".")]  # no temporary left


def test_no_command_is_one_line_too(capsys):
    assert main([]) == 2
    assert capsys.readouterr().err.strip() == "duckiesim: error: the following arguments are required: command"
