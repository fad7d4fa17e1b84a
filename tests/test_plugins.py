"""Bring your own localizer: one written outside the package (examples/odometry_localizer) runs
through the command line, a config file, an experiment, an entry point and the Python API, and
what it is given per scan carries no ground truth."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

import duckiesim
from duckiesim.cli import main
from duckiesim.localization.base import Measurement, SensorDescription

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "odometry_localizer"
SPEC = "odometry_localizer:OdometryLocalizer"


@pytest.fixture
def example_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLE))


def _tum(path: Path) -> np.ndarray:
    return np.loadtxt(path)


def _assert_dead_reckoning(out: Path, name: str) -> None:
    """Odometry alone, started at the true start: its estimate is the odometry, line for line."""
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["localizer"] == name
    assert metrics["odometry_steps"] == metrics["scans"] > 0
    np.testing.assert_allclose(_tum(out / "estimate.tum"), _tum(out / "odometry.tum"), atol=1e-9)


def test_from_the_command_line(tmp_path, example_on_path):
    out = tmp_path / "cli"
    assert main(["run", "--localizer", SPEC, "--duration", "1", "--out", str(out), "--no-progress"]) == 0
    _assert_dead_reckoning(out, SPEC)
    assert duckiesim.load_config(out / "config.yaml").localizer == SPEC  # config.yaml feeds back


def test_from_a_config_file_with_its_own_typed_options(tmp_path, example_on_path, capsys):
    config = tmp_path / "mine.yaml"
    config.write_text(f"localizer: {SPEC}\nduration: 1.0\nlocalizer_options: {{initial_stddev_m: 0.5}}\n")
    out = tmp_path / "config"
    assert main(["run", "--config", str(config), "--out", str(out), "--no-progress"]) == 0
    _assert_dead_reckoning(out, SPEC)
    first_covariance = np.load(out / "estimate.npz")["covariances"][0]
    assert first_covariance[0, 0] >= 0.5 ** 2  # the option reached the localizer
    config.write_text(f"localizer: {SPEC}\nduration: 1.0\nlocalizer_options: {{alpah1: 0.1}}\n")
    capsys.readouterr()
    assert main(["run", "--config", str(config), "--out", str(tmp_path / "bad"), "--no-progress"]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "unknown key 'alpah1'" in error[0] and error[0].startswith("duckiesim: error:")
    assert not (tmp_path / "bad").exists()


def test_in_an_experiment(tmp_path, example_on_path):
    scenario = tmp_path / "plugin.yaml"
    scenario.write_text(f"description: odometry beside ekf-icp\nrun: {{duration: 1.0}}\nseeds: [0]\n"
                        f"variants:\n  - {{name: mine, run: {{localizer: '{SPEC}'}}}}\n"
                        f"  - {{name: ekf, run: {{localizer: ekf-icp}}}}\n")
    assert main(["experiment", str(scenario), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    summary = json.loads((tmp_path / "out" / "plugin" / "summary.json").read_text())
    by_variant = {row["variant"]: row for row in summary["runs"]}
    _assert_dead_reckoning(Path(by_variant["mine"]["folder"]), SPEC)
    assert by_variant["ekf"]["ate_rmse_m"] < 0.02


def test_by_entry_point_name(tmp_path, example_on_path, monkeypatch):
    """As `pip install ./examples/odometry_localizer` registers it: an entry point in the
    duckiesim.localizers group."""
    dist = tmp_path / "site" / "duckiesim_odometry_localizer-0.1.0.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: duckiesim-odometry-localizer\nVersion: 0.1.0\n")
    (dist / "entry_points.txt").write_text(f"[duckiesim.localizers]\nodometry-only = {SPEC}\n")
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    assert "odometry-only" in duckiesim.available_localizers()
    out = tmp_path / "ep"
    assert main(["run", "--localizer", "odometry-only", "--duration", "1", "--out", str(out), "--no-progress"]) == 0
    _assert_dead_reckoning(out, "odometry-only")


def test_from_python_as_class_factory_or_object(tmp_path, example_on_path):
    from odometry_localizer import OdometryLocalizer

    result = duckiesim.run(duckiesim.RunConfig(duration=1.0), tmp_path / "py", progress=False,
                           localizer=OdometryLocalizer)
    _assert_dead_reckoning(tmp_path / "py", "odometry-only")
    assert result.metrics["localizer"] == "odometry-only"


@pytest.mark.parametrize("spec, says", [
    ("no_such_module_here:Thing", "cannot import 'no_such_module_here'"),
    ("json:NoSuchClass", "has no 'NoSuchClass'"),
    ("json:__doc__", "is not callable"),
    ("ekf-icq", "unknown localizer 'ekf-icq'"),
])
def test_a_bad_localizer_name_is_one_line(tmp_path, capsys, spec, says):
    assert main(["run", "--localizer", spec, "--duration", "1", "--out", str(tmp_path / "x"), "--no-progress"]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and says in error[0]
    assert not (tmp_path / "x").exists()


class _Spy(duckiesim.Localizer):
    """Keeps what it is given."""

    seen: list = []
    contexts: list = []

    def __init__(self, context):
        _Spy.contexts.append(context)
        self.pose = np.asarray(context.initial_map_T_base, dtype=float)

    def reset(self, initial_map_T_base):
        self.pose = initial_map_T_base

    def step(self, measurement):
        _Spy.seen.append(measurement)
        return duckiesim.Estimate(self.pose.copy(), np.eye(3), False, "tracking")


def test_the_measurement_carries_no_ground_truth():
    """Field by field: only what the robot has. And by value: started away from the map origin,
    none of the poses it gets is the true pose (the odometry lives in its own frame)."""
    allowed = {"stamp", "dt", "ranges", "sensor", "odom_T_base", "cmd_vel"}
    assert {f.name for f in dataclasses.fields(Measurement)} == allowed
    assert {f.name for f in dataclasses.fields(SensorDescription)} == {  # beam_times: what a driver declares
        "angles", "range_min", "range_max", "noise_stddev", "period", "base_T_laser", "beam_times",
        "noise_stddev_per_m"}
    _Spy.seen.clear()
    result = duckiesim.run(duckiesim.RunConfig(duration=2.0, start=(1.0, -0.5, 0.4)), progress=False, localizer=_Spy)
    truth = np.array(result.log.map_T_base)
    assert len(_Spy.seen) == len(truth)
    for measurement, true_pose in zip(_Spy.seen, truth):
        assert set(vars(measurement)) == allowed
        assert not np.allclose(measurement.odom_T_base, true_pose, atol=0.1)
        assert measurement.dt == pytest.approx(0.025)
        assert measurement.ranges.shape == (720,)
    # the context holds no simulator object either
    context = _Spy.contexts[-1]
    for field in dataclasses.fields(context):
        module = type(getattr(context, field.name)).__module__
        assert not module.startswith(("mujoco", "duckiesim.sim", "duckiesim.world", "duckiesim.runner")), field.name


class _Faulty(duckiesim.Localizer):
    """Raises on every 10th scan and returns a malformed estimate on every 7th."""

    def __init__(self, context):
        self.pose, self.steps = np.asarray(context.initial_map_T_base, dtype=float), 0

    def reset(self, initial_map_T_base):
        pass

    def step(self, measurement):
        self.steps += 1
        if self.steps % 10 == 0:
            raise RuntimeError("my filter diverged")
        if self.steps % 7 == 0:
            return duckiesim.Estimate(np.full(3, np.nan), np.eye(3), False, "tracking")
        return duckiesim.Estimate(self.pose.copy(), np.eye(3), True, "tracking")


def test_a_faulty_localizer_is_counted_not_a_crash(tmp_path):
    result = duckiesim.run(duckiesim.RunConfig(duration=1.0), tmp_path / "faulty", progress=False, localizer=_Faulty)
    metrics = json.loads((tmp_path / "faulty" / "metrics.json").read_text())
    # 40 scans: 4 raise (10, 20, 30, 40), 5 malformed (7, 14, 21, 28, 35)
    assert metrics["localizer_faults"] == 9 and metrics["localizer_first_fault"] == "at 0.175 s: ValueError: estimate is not finite"
    health = np.load(tmp_path / "faulty" / "estimate.npz")["health"]
    assert list(health).count("lost") == 9 and len(health) == 40
    assert np.isfinite(np.array(result.log.estimates)).all()


def test_a_localizer_that_cannot_start_is_one_line(tmp_path, capsys, example_on_path):
    # odometry alone refuses an unknown initial pose
    code = main(["run", "--localizer", SPEC, "--initial-pose", "unknown", "--duration", "1",
                 "--out", str(tmp_path / "x"), "--no-progress"])
    assert code == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "could not be built: ValueError: odometry alone cannot start" in error[0]
    assert not (tmp_path / "x").exists()
