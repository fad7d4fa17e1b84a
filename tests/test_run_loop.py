"""The one run loop: events fire at their time, drivers are used through their protocol only, and
`duckiesim map` drives through the same loop (so teleop mapping is paced for a person)."""

import json

import numpy as np

from duckiesim.cli import main
from duckiesim.config import Kidnap, RunConfig
from duckiesim.events import KidnapEvent
from duckiesim.runner import execute, prepare
from duckiesim.trajectories import Driver, RouteDriver, make_driver


class ForwardThenQuit:
    """A stand-in for the keyboard: forward for ``seconds`` of simulated time, then 'q'."""

    def __init__(self, seconds: float = 1.0):
        self.seconds, self._quit, self.closed = seconds, False, False

    @property
    def finished(self) -> bool:
        return self._quit

    @property
    def keep_running(self) -> bool:
        return not self._quit

    def command(self, t, map_T_base):
        self._quit = t >= self.seconds
        return (0.0, 0.0) if self._quit else (0.3, 0.0)

    def close(self) -> None:
        self.closed = True


def test_map_teleop_runs_in_real_time(tmp_path, monkeypatch):
    """`map --teleop` is paced to the wall clock like `run --teleop` (it used to race through
    10 s of driving in 3.6 s); the loop ends when the user quits."""
    import duckiesim.teleop

    drivers = []
    monkeypatch.setattr(duckiesim.teleop, "KeyboardTeleop", lambda: drivers.append(ForwardThenQuit(1.0)) or drivers[-1])
    prefix = tmp_path / "paced"
    assert main(["map", "--teleop", "--duration", "30", "--out", str(prefix), "--no-progress"]) == 0
    figures = json.loads(prefix.with_suffix(".json").read_text())
    assert 1.0 <= figures["sim_seconds"] <= 1.1  # ended by the driver, not the duration
    assert figures["wall_seconds"] >= figures["sim_seconds"] - 0.03  # paced: never ahead of the clock
    assert drivers[0].closed
    config = (tmp_path / "paced.config.yaml").read_text()
    assert "teleop: true" in config and "resolution: 0.02" in config


def test_map_config_file_reaches_the_mapper(tmp_path):
    config = tmp_path / "coarse.yaml"
    config.write_text("duration: 2.0\nmapping: {resolution: 0.05, scan_stride: 8, front_end: {voxel_size_m: 0.1}}\n")
    prefix = tmp_path / "coarse"
    assert main(["map", "--config", str(config), "--out", str(prefix), "--no-progress"]) == 0
    figures = json.loads(prefix.with_suffix(".json").read_text())
    assert figures["resolution"] == 0.05 and figures["scans_used"] == 10  # 80 scans, every 8th
    assert "resolution: 0.05" in (tmp_path / "coarse.yaml").read_text()
    assert "voxel_size_m: 0.1" in (tmp_path / "coarse.config.yaml").read_text()


class _Recorder:
    def __init__(self, at: float):
        self.at, self.fired_at = at, []

    def apply(self, simulation, driver) -> None:
        self.fired_at.append(simulation.time)


def test_events_fire_once_before_the_scan_interval_that_holds_them():
    setup = prepare(RunConfig(duration=1.0, localizer="none"))
    early, late, never = _Recorder(0.0), _Recorder(0.51), _Recorder(5.0)
    setup.events = [early, late, never]
    execute(setup, progress=False)
    assert early.fired_at == [0.0]
    assert late.fired_at == [0.5]  # the interval (0.5, 0.525] holds 0.51
    assert never.fired_at == []


def test_a_kidnap_moves_the_true_pose_at_its_time():
    setup = prepare(RunConfig(duration=1.0, localizer="none", kidnap=Kidnap(at=0.5, to=(2.0, -1.0, 1.0))))
    assert [type(event) for event in setup.events] == [KidnapEvent]
    log, _, _ = execute(setup, progress=False)
    stamps, truth = np.array(log.stamps), np.array(log.map_T_base)
    before, after = truth[stamps < 0.5][-1], truth[stamps >= 0.5][0]  # the scan at 0.5 s is after it
    assert np.hypot(*(before[:2] - setup.world.spawn_map_T_base[:2])) < 0.3
    assert np.hypot(after[0] - 2.0, after[1] + 1.0) < 0.02


def test_scripted_drivers_are_route_drivers():
    driver = make_driver("figure8", np.zeros(3), {}, "test")
    assert isinstance(driver, RouteDriver)
    assert not driver.keep_running
    driver.close()
    assert not isinstance(ForwardThenQuit(), RouteDriver)
    named = [name for name in ("finished", "keep_running", "command", "close") if name in dir(Driver)]
    assert len(named) == 4 and all(hasattr(ForwardThenQuit(), name) for name in named)  # the whole protocol


def test_the_log_keeps_every_record_across_chunks():
    """Past a chunk the records live in a temporary file; read back, they are the ones appended."""
    from types import SimpleNamespace

    from duckiesim.localization.base import Estimate
    from duckiesim.runner import RunLog, _Column

    rng = np.random.default_rng(3)
    count = 2 * _Column.CHUNK + 17
    poses, covariances = rng.normal(size=(count, 3)), rng.normal(size=(count, 3, 3))
    log = RunLog(beams=4)
    for index in range(count):
        frame = SimpleNamespace(stamp=0.025 * index, map_T_base=poses[index], odom_T_base=-poses[index],
                                ranges=np.full(4, index, np.float32), map_T_laser=poses[index] + 1,
                                touching="wall" if index % 3 == 0 else "")
        estimate = Estimate(poses[index] * 2, covariances[index], index % 2 == 0, ("tracking", "lost")[index % 2])
        log.append(frame, estimate, save_scans=True, cpu_s=1e-3 * index)
    assert len(log) == count
    np.testing.assert_array_equal(log.map_T_base, poses)
    np.testing.assert_array_equal(log.odom_T_base, -poses)
    np.testing.assert_array_equal(log.estimates, poses * 2)
    np.testing.assert_array_equal(log.covariances, covariances)
    np.testing.assert_array_equal(log.ranges[:, 0], np.arange(count, dtype=np.float32))
    assert list(log.health[:3]) == ["tracking", "lost", "tracking"] and log.corrected.sum() == (count + 1) // 2
    np.testing.assert_allclose(log.stamps, 0.025 * np.arange(count))
    np.testing.assert_array_equal(log.touching, np.arange(count) % 3 == 0)


def test_a_route_that_ends_before_the_duration_says_so(tmp_path, capsys):
    route = tmp_path / "short.yaml"
    route.write_text("waypoints: [[0.0, 0.0], [0.6, 0.0]]\nframe: start\n")
    assert main(["run", "--localizer", "none", "--trajectory", str(route), "--duration", "30",
                 "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["ended_early"] is True and metrics["sim_seconds"] < 10 and metrics["requested_seconds"] == 30
    assert "the route ended after" in capsys.readouterr().err
