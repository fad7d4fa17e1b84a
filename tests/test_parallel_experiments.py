"""Experiments on every core and on a Ray cluster: the same files as one after another, reruns
that keep whole runs, Ctrl-C that keeps finished runs and leaves no worker behind."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from duckiesim.cli import main

SCENARIO = """description: three localizers, two seeds, two noise levels
run: {duration: 3.0, trajectory: figure8}
seeds: [0, 1]
variants:
  - {name: ekf-icp, run: {localizer: ekf-icp}}
  - {name: amcl, run: {localizer: amcl}}
  - {name: original, run: {localizer: ekf-icp-original}}
sweep:
  grid: {robot_args.laser_stddev: ["0.01", "0.03"]}
"""
# what a run measures of its own speed: not the same twice on a shared machine
TIMING = {"wall_seconds", "realtime_factor", "localizer_cpu_ms_median", "localizer_cpu_ms_p95",
          "localizer_cpu_ms_per_correction_median", "localizer_cpu_ms_per_correction_p95",
          "localizer_cpu_s_per_sim_s", "peak_rss_mb"}


def _experiment(tmp_path: Path, name: str, *options: str, text: str = SCENARIO) -> Path:
    path = tmp_path / "grid.yaml"
    path.write_text(text)
    out = tmp_path / name
    assert main(["experiment", str(path), "--out", str(out), "--no-progress", *options]) == 0
    return out / "grid"


def _same_results(first: Path, second: Path) -> int:
    """Every run's files equal byte for byte, metrics.json equal but for timings; returns the runs.
    The two output folders' own paths (a map the experiment built is named by where it lies) are
    the same path in both."""
    names = sorted(str(p.relative_to(first)) for p in first.rglob("*") if p.is_file())
    assert names == sorted(str(p.relative_to(second)) for p in second.rglob("*") if p.is_file())

    def read(root: Path, name: str) -> bytes:
        payload = (root / name).read_bytes()
        return payload.replace(str(root).encode(), b"OUT") if name.endswith((".json", ".yaml")) else payload

    runs = 0
    for name in names:
        if name.startswith("summary") or name.endswith("experiment.json"):
            continue
        if name.endswith("metrics.json") or (name.startswith("maps/") and name.endswith(".json")):
            a, b = (json.loads(read(root, name)) for root in (first, second))
            assert {k: v for k, v in a.items() if k not in TIMING} == {k: v for k, v in b.items() if k not in TIMING}
            runs += name.endswith("metrics.json")  # (a map's figures carry its wall time too)
        else:
            assert read(first, name) == read(second, name), name
    summaries = [json.loads((root / "summary.json").read_text()) for root in (first, second)]
    for a, b in zip(summaries[0]["runs"], summaries[1]["runs"]):
        assert {k: v for k, v in a.items() if k not in TIMING | {"folder"}} == \
            {k: v for k, v in b.items() if k not in TIMING | {"folder"}}
    return runs


def test_workers_give_the_same_files_as_one_after_another(tmp_path):
    serial = _experiment(tmp_path, "serial", "--workers", "1")
    parallel = _experiment(tmp_path, "parallel", "--workers", "2")
    assert _same_results(serial, parallel) == 12
    execution = json.loads((parallel / "summary.json").read_text())["execution"]
    assert execution["workers"] == 2 and execution["runs"] == 12 and execution["resumed"] == 0
    assert json.loads((serial / "summary.json").read_text())["execution"]["workers"] == 1


def test_a_rerun_keeps_whole_runs_and_redoes_changed_or_broken_ones(tmp_path, capsys):
    first = _experiment(tmp_path, "out", "--workers", "2")
    run = first / "ekf-icp" / "laser_stddev=0.01" / "seed0"
    stamps = {p: p.stat().st_mtime_ns for p in first.rglob("*") if p.is_file() and "summary" not in p.name}
    capsys.readouterr()
    _experiment(tmp_path, "out", "--workers", "2")
    assert "0 runs, 12 kept from before" in capsys.readouterr().err
    assert all(p.stat().st_mtime_ns == stamp for p, stamp in stamps.items())  # not one file rewritten
    # a run cut short (its metrics say so), a marker spoilt, a file of a run removed: those three again
    metrics = json.loads((run / "metrics.json").read_text())
    (run / "metrics.json").write_text(json.dumps({**metrics, "interrupted": True}))
    (first / "amcl" / "laser_stddev=0.03" / "seed1" / "experiment.json").write_text("{not json")
    (first / "original" / "laser_stddev=0.01" / "seed1" / "metrics.json").unlink()
    _experiment(tmp_path, "out", "--workers", "2")
    assert "3 runs, 9 kept from before" in capsys.readouterr().err
    again = json.loads((run / "metrics.json").read_text())
    assert {k: v for k, v in again.items() if k not in TIMING} == {k: v for k, v in metrics.items() if k not in TIMING}
    # a changed setting is another run: the cells with it run again, the others are kept
    _experiment(tmp_path, "out", "--workers", "2", text=SCENARIO.replace('"0.03"', '"0.04"'))
    assert "6 runs, 6 kept from before" in capsys.readouterr().err
    _experiment(tmp_path, "out", "--workers", "1", "--fresh")
    assert "12 runs in" in capsys.readouterr().err


def _children(pid: int) -> list[int]:
    found = []
    for status in Path("/proc").glob("[0-9]*/status"):
        try:
            fields = dict(line.split(":\t", 1) for line in status.read_text().splitlines() if ":\t" in line)
        except OSError:
            continue
        if int(fields.get("PPid", "0").strip()) == pid:
            found.append(int(status.parent.name))
    return found


def _wait_for_workers(pid: int, timeout: float = 60.0) -> None:
    """Until a worker process of the pool (multiprocessing's spawn) has started."""
    def workers():
        found = []
        for child in _children(pid):
            try:
                found += [child] if b"spawn_main" in Path(f"/proc/{child}/cmdline").read_bytes() else []
            except OSError:
                pass
        return found

    end = time.monotonic() + timeout
    while not workers() and time.monotonic() < end:
        time.sleep(0.01)


# delays from the experiment's start, or (None) 0.2 s after its first worker process appeared: while
# the workers are still importing, before they can ignore a signal (a worker killed there once
# broke the pool with a traceback)
@pytest.mark.parametrize("number, delay", [(signal.SIGINT, 7.0), (signal.SIGTERM, 9.5), (signal.SIGINT, None),
                                           (signal.SIGTERM, None)])
def test_a_signal_keeps_the_finished_runs_and_leaves_no_worker_behind(tmp_path, number, delay):
    path = tmp_path / "grid.yaml"
    path.write_text(SCENARIO.replace("duration: 3.0", "duration: 12.0"))
    out = tmp_path / "out"
    command = [sys.executable, "-m", "duckiesim.cli", "experiment", str(path), "--out", str(out), "--no-progress",
               "--workers", "2"]
    process = subprocess.Popen(command, stderr=subprocess.PIPE, text=True)
    if delay is None:
        _wait_for_workers(process.pid)
        time.sleep(0.2)
    else:
        time.sleep(delay)
    workers = _children(process.pid)
    process.send_signal(number)
    _, stderr = process.communicate(timeout=180)
    assert "Traceback" not in stderr, stderr
    assert process.returncode == (130 if number == signal.SIGINT else 143), stderr
    time.sleep(0.5)
    assert not [pid for pid in workers if Path(f"/proc/{pid}").exists() and
                "zombie" not in Path(f"/proc/{pid}/status").read_text()], "a worker outlived the experiment"
    assert not [p for p in out.rglob(".*")], "a temporary or lock file left"
    summary = json.loads((out / "grid" / "summary.json").read_text())
    assert summary["interrupted"] and len(summary["runs"]) < 12
    for row in summary["runs"]:  # every run the summary counts is whole
        folder = Path(row["folder"])
        assert json.loads((folder / "metrics.json").read_text())["interrupted"] is False
        assert (folder / "experiment.json").is_file() and (folder / "report.png").read_bytes()[:4] == b"\x89PNG"
    for metrics in out.rglob("metrics.json"):  # a run stopped midway: whole files, marked, not kept
        if json.loads(metrics.read_text())["interrupted"]:
            assert not (metrics.parent / "experiment.json").exists()
    # the rerun runs only what is missing and ends as a run without the interruption would
    finished = len(summary["runs"])
    process = subprocess.run(command, stderr=subprocess.PIPE, text=True, timeout=600)
    assert process.returncode == 0, process.stderr
    kept = f", {finished} kept from before" if finished else ""
    missing = 12 - finished
    assert f"{missing} run{'' if missing == 1 else 's'}{kept} in" in process.stderr
    assert len(json.loads((out / "grid" / "summary.json").read_text())["runs"]) == 12


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def ray_cluster(tmp_path_factory):
    """A real local Ray cluster: a head process started as a user would (``ray start --head``),
    with token authentication (on by default since Ray 2.61): the head and this driver share a
    token file, as every node of a real cluster does. One for the module: a Ray driver keeps the
    first token it read, so a second cluster with another token could not be joined from here."""
    with pytest.MonkeyPatch.context() as monkeypatch:
        yield from _ray_cluster(tmp_path_factory.mktemp("ray"), monkeypatch)


def _ray_cluster(tmp_path, monkeypatch):
    import secrets

    pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'duckiesim[ray]')")
    ray_command = shutil.which("ray", path=str(Path(sys.executable).parent)) or shutil.which("ray")
    assert ray_command, "the ray package is installed but its ray command is not"
    port = _free_port()
    temp = Path("/tmp") / f"ray-test-{os.getpid()}"  # ray's socket paths must stay short
    home = tmp_path / "home"  # the token where every Ray version looks: ~/.ray/auth_token
    (home / ".ray").mkdir(parents=True)
    token = home / ".ray" / "auth_token"
    token.write_text(secrets.token_hex(32))
    for name, value in (("HOME", str(home)), ("RAY_AUTH_MODE", "token"), ("RAY_AUTH_TOKEN_PATH", str(token)),
                        ("RAY_USAGE_STATS_ENABLED", "0")):
        monkeypatch.setenv(name, value)
    environment = dict(os.environ)
    started = subprocess.run([ray_command, "start", "--head", f"--port={port}", "--num-cpus=2",
                              "--include-dashboard=false", f"--temp-dir={temp}", "--disable-usage-stats"],
                             capture_output=True, text=True, timeout=180, env=environment)
    assert started.returncode == 0, started.stdout[-2000:] + started.stderr[-2000:]
    try:
        yield f"127.0.0.1:{port}"
    finally:
        subprocess.run([ray_command, "stop", "--force"], capture_output=True, timeout=120, env=environment)
        shutil.rmtree(temp, ignore_errors=True)


def test_a_ray_cluster_gives_the_same_results_as_this_machine(tmp_path, ray_cluster):
    import ray

    try:
        remote = _experiment(tmp_path, "ray", "--ray", ray_cluster)
    finally:
        ray.shutdown()
    local = _experiment(tmp_path, "local", "--workers", "2")
    assert _same_results(local, remote) == 12
    execution = json.loads((remote / "summary.json").read_text())["execution"]
    assert execution["executor"] == f"Ray cluster at {ray_cluster}" and execution["runs"] == 12


def test_an_unreachable_ray_cluster_is_a_clear_error(tmp_path, capsys):
    pytest.importorskip("ray", reason="the ray extra is not installed")
    import ray

    path = tmp_path / "grid.yaml"
    path.write_text(SCENARIO)
    try:
        code = main(["experiment", str(path), "--out", str(tmp_path / "out"), "--no-progress",
                     "--ray", f"127.0.0.1:{_free_port()}"])
    finally:
        ray.shutdown()
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 2 and error.startswith("duckiesim: error: --ray 127.0.0.1:") and "cannot reach" in error


@pytest.mark.parametrize("value", ["0", "-3", "two", "100000"])
def test_a_bad_workers_count_exits_2(tmp_path, capsys, value):
    assert main(["experiment", "nominal", "--out", str(tmp_path / "out"), "--workers", value]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "--workers" in error[0]


def test_a_ray_cluster_replays_and_simulates_in_a_map_built_from_a_log_as_this_machine(tmp_path, ray_cluster):
    """A mixed scenario (a replay and a simulated run, both in a map the scenario builds from the
    Intel log): the map's files go along to the node with each task, replay and run alike, and the
    results are this machine's."""
    import ray

    from duckiesim import resources
    from tests.test_experiments import SIM_VS_REAL

    root = resources.checkout_dir()
    if root is None or not (root / "data" / "intel" / "intel.gfs.log.xz").is_file():
        pytest.skip("no checkout with data/intel")
    try:
        remote = _experiment(tmp_path, "ray", "--ray", ray_cluster, text=SIM_VS_REAL)
    finally:
        ray.shutdown()
    local = _experiment(tmp_path, "local", "--workers", "1", text=SIM_VS_REAL)
    assert _same_results(local, remote) == 2
    summary = json.loads((remote / "summary.json").read_text())
    assert summary["execution"]["executor"] == f"Ray cluster at {ray_cluster}"
    assert {entry["real_column"] for entry in summary["comparison"]} == {"ate_median_m", "within_10cm_share"}
