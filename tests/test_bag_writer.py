"""``--bag DIR`` on ``run``, ``replay`` and ``map``: a ROS 2 bag (MCAP) whose every message equals
the run's own files, that evo scores as metrics.json does, that ``duckiesim replay`` localizes on
to the run's estimate, that a Ctrl-C leaves whole, and whose path mistakes are one-line errors."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml

from duckiesim.cli import main

ROOT = Path(__file__).resolve().parents[1]
MAP = ROOT / "maps" / "default.yaml"
BAG_SECTION = {"odom_frame": "wheel_odom", "base_frame": "base_footprint", "laser_frame": "front_laser",
               "estimate_topic": "/amcl_pose", "scan_topic": "/front/scan"}
TRANSIENT_LOCAL = ("/tf_static", "/map")


def _messages(bag: Path) -> dict[str, list]:
    """topic -> [(record time ns, message)], and the connections' QoS durability by topic."""
    from rosbags.highlevel import AnyReader

    found: dict[str, list] = {}
    with AnyReader([bag]) as reader:
        for connection, stamp, raw in reader.messages():
            found.setdefault(connection.topic, []).append((stamp, reader.deserialize(raw, connection.msgtype)))
        durability = {c.topic: c.ext.offered_qos_profiles[0].durability.name for c in reader.connections}
        counts = {c.topic: c.msgcount for c in reader.connections}
    return found, durability, counts


def _ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def _yaw(q) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _planar(pose) -> np.ndarray:
    return np.array([pose.position.x, pose.position.y, _yaw(pose.orientation)])


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A 4 s run with --save-scans and --bag, its bag's frames and topics renamed by a config file."""
    folder = tmp_path_factory.mktemp("bagrun")
    config = folder / "run.yaml"
    config.write_text(yaml.safe_dump({"bag": BAG_SECTION}))
    out, bag = folder / "out", folder / "run_bag"
    assert main(["run", "--config", str(config), "--duration", "4", "--save-scans", "--no-progress",
                 "--out", str(out), "--bag", str(bag)]) == 0
    return out, bag


def test_every_message_equals_the_run_files(recorded, mybot):
    from duckiesim import se2, tum
    from duckiesim.maps import load_map
    from duckiesim.world import build_world

    out, bag = recorded
    messages, durability, counts = _messages(bag)
    scans, estimate = np.load(out / "scans.npz"), np.load(out / "estimate.npz")
    stamps_ns = np.array([round(t * 1e9) for t in scans["stamps"]])
    n = len(stamps_ns)
    assert n == 160 and json.loads((out / "metrics.json").read_text())["scans"] == n
    assert {topic: len(items) for topic, items in messages.items()} == {
        "/clock": n, "/tf_static": 1, "/map": 1, "/front/scan": n, "/odom": n, "/tf": n, "/ground_truth": n,
        "/amcl_pose": n}
    assert counts == {topic: len(items) for topic, items in messages.items()}  # the index agrees
    assert {topic: durability[topic] for topic in messages} == {
        topic: "TRANSIENT_LOCAL" if topic in TRANSIENT_LOCAL else "VOLATILE" for topic in messages}

    # scans: the run's float32 ranges bit for bit (+inf / -inf as REP 117), stamps, fan, frame
    laser = mybot.laser
    for index, (record_ns, scan) in enumerate(messages["/front/scan"]):
        assert record_ns == _ns(scan.header) == stamps_ns[index]
        assert scan.header.frame_id == "front_laser"
        assert scan.ranges.dtype == np.float32
        assert np.array_equal(scan.ranges, scans["ranges"][index])
    assert scan.angle_min == np.float32(laser.angle_min) and scan.angle_increment == np.float32(laser.angle_increment)
    assert scan.range_min == np.float32(laser.range_min) and scan.range_max == np.float32(laser.range_max)
    assert scan.scan_time == np.float32(laser.period) and scan.time_increment == 0.0
    assert scan.angle_max == pytest.approx(laser.angle_max, abs=1e-6)
    assert np.array_equal([t.clock.sec * 10**9 + t.clock.nanosec for _, t in messages["/clock"]], stamps_ns)

    # ground truth and estimate, map frame, against groundtruth.tum and estimate.npz
    truth_stamps, truth = tum.read_tum(out / "groundtruth.tum")
    gt = messages["/ground_truth"]
    assert [m.header.frame_id for _, m in gt] == ["map"] * n
    assert np.array_equal([_ns(m.header) for _, m in gt], stamps_ns)
    np.testing.assert_allclose([_planar(m.pose.pose) for _, m in gt], truth, atol=2e-9)  # the file's 9 decimals
    assert not np.any([m.pose.covariance for _, m in gt])
    est = messages["/amcl_pose"]
    assert np.array_equal([_ns(m.header) for _, m in est], np.round(estimate["stamps"] * 1e9).astype(np.int64))
    poses = np.array([_planar(m.pose.pose) for _, m in est])
    assert np.array_equal(poses[:, :2], estimate["poses"][:, :2])
    np.testing.assert_allclose(se2.wrap_angle(poses[:, 2] - estimate["poses"][:, 2]), 0.0, atol=1e-15)
    covariances = np.array([m.pose.covariance.reshape(6, 6) for _, m in est])
    planar = np.ix_(range(n), (0, 1, 5), (0, 1, 5))
    assert np.array_equal(covariances[planar], estimate["covariances"])
    covariances[planar] = 0.0
    assert not covariances.any()  # z, roll, pitch: nothing

    # odometry: odom -> base at each scan, the same as /tf, and (anchored at the start) odometry.tum
    spawn = build_world(mybot, "default").spawn_map_T_base
    odom = messages["/odom"]
    assert {(m.header.frame_id, m.child_frame_id) for _, m in odom} == {("wheel_odom", "base_footprint")}
    odom_poses = np.array([_planar(m.pose.pose) for _, m in odom])
    _, odometry = tum.read_tum(out / "odometry.tum")
    np.testing.assert_allclose([se2.compose(spawn, pose) for pose in odom_poses], odometry, atol=2e-9)
    assert np.diag(odom[0][1].pose.covariance.reshape(6, 6)).tolist() == [0.001] * 5 + [0.01]
    forward = np.array([m.twist.twist.linear.x for _, m in odom])
    assert forward.max() > 0.05  # the robot drives: its odometry's own speed
    for index, (_, message) in enumerate(messages["/tf"]):
        transforms = {(t.header.frame_id, t.child_frame_id): t for t in message.transforms}
        assert set(transforms) == {("wheel_odom", "base_footprint"), ("map", "wheel_odom")}
        step = transforms[("wheel_odom", "base_footprint")].transform
        assert [step.translation.x, step.translation.y] == odom_poses[index, :2].tolist()
        map_odom = transforms[("map", "wheel_odom")].transform
        map_T_odom = np.array([map_odom.translation.x, map_odom.translation.y, _yaw(map_odom.rotation)])
        np.testing.assert_allclose(se2.compose(map_T_odom, odom_poses[index]), estimate["poses"][index], atol=1e-12)

    # tf_static: the description's extrinsic
    (_, static), = messages["/tf_static"]
    (extrinsic,) = static.transforms
    assert (extrinsic.header.frame_id, extrinsic.child_frame_id) == ("base_footprint", "front_laser")
    t = extrinsic.transform.translation
    np.testing.assert_allclose([t.x, t.y, t.z], mybot.base_T_laser_3d[:3, 3], atol=1e-12)
    assert _yaw(extrinsic.transform.rotation) == pytest.approx(mybot.base_T_laser[2], abs=1e-12)

    # the map the localizer used, as nav_msgs has it: row 0 at the origin, -1 / 0 / 100
    (_, grid_message), = messages["/map"]
    grid = load_map(MAP)
    info = grid_message.info
    assert (info.width, info.height) == (grid.width, grid.height)
    assert info.resolution == np.float32(grid.resolution) and grid_message.header.frame_id == "map"
    assert [info.origin.position.x, info.origin.position.y] == list(grid.origin[:2])
    assert np.array_equal(grid_message.data.reshape(grid.height, grid.width), grid.occupancy)
    assert set(np.unique(grid_message.data)) <= {-1, 0, 100}


def test_rep_117_ranges_and_the_stamps_go_through_bit_for_bit(tmp_path, mybot):
    """+inf (no return), -inf (too close) and NaN (invalid) stay as they are; a stamp of many
    seconds keeps its nanoseconds."""
    from duckiesim.bagwriter import BagConfig, BagRecorder, LaserFields

    ranges = np.linspace(0.2, 5.0, mybot.laser.samples).astype(np.float32)
    ranges[[0, 5, 9]] = np.inf, -np.inf, np.nan
    recorder = BagRecorder(tmp_path / "b", BagConfig(), LaserFields.of_robot(mybot), mybot.base_T_laser_3d,
                           mybot.laser.link, start_stamp=1234.0)
    recorder.record(1234.000000001, ranges, np.zeros(3), twist=(0.5, 0.1))
    recorder.close()
    messages, _, _ = _messages(tmp_path / "b")
    (stamp, scan), = messages["/scan"]
    assert stamp == 1234_000_000_001 and (scan.header.stamp.sec, scan.header.stamp.nanosec) == (1234, 1)
    assert scan.header.frame_id == mybot.laser.link  # the description's laser frame by default
    np.testing.assert_array_equal(scan.ranges, ranges)  # NaN where NaN, inf where inf, the rest equal
    assert np.isposinf(scan.ranges[0]) and np.isneginf(scan.ranges[5]) and np.isnan(scan.ranges[9])
    (_, odom), = messages["/odom"]
    assert (odom.twist.twist.linear.x, odom.twist.twist.angular.z) == (0.5, 0.1)
    assert "/map" not in messages and "/estimate" not in messages and "/ground_truth" not in messages


def _evo_statistics(bag: Path, reference: str, estimate: str, tmp_path: Path) -> dict:
    results = tmp_path / "ape.zip"
    evo_ape = Path(sys.executable).with_name("evo_ape")
    completed = subprocess.run([str(evo_ape), "bag2", str(bag), reference, estimate, "--save_results", str(results),
                                "--no_warnings"], capture_output=True, text=True, timeout=300,
                               env={**os.environ, "HOME": str(tmp_path), "MPLBACKEND": "Agg"})
    assert completed.returncode == 0, completed.stderr + completed.stdout
    assert "(not aligned)" in completed.stdout  # no -a: an offset from the truth is an error
    with zipfile.ZipFile(results) as archive:
        return json.loads(archive.read("stats.json"))


def test_evo_ape_bag2_gives_the_ate_of_metrics_json(recorded, tmp_path):
    out, bag = recorded
    stats = _evo_statistics(bag, "/ground_truth", "/amcl_pose", tmp_path)
    metrics = json.loads((out / "metrics.json").read_text())
    assert stats["rmse"] == pytest.approx(metrics["ate_rmse_m"], rel=1e-9)  # observed: equal
    assert stats["max"] == pytest.approx(metrics["ate_max_m"], rel=1e-9)


def _first_odometry_in_map(bag: Path, mybot) -> str:
    from duckiesim import se2
    from duckiesim.world import build_world

    messages, _, _ = _messages(bag)
    first = _planar(messages["/odom"][0][1].pose.pose)
    return ",".join(f"{v:.17g}" for v in se2.compose(build_world(mybot, "default").spawn_map_T_base, first))


def test_the_bag_replays_to_the_run_estimate(recorded, tmp_path, mybot, monkeypatch):
    """The replay starts where the run's filter stood at its first scan (the odometry's pose there:
    the run's prediction). LaserScan carries float32 angles: the beams' directions differ from the
    simulator's by up to 1.4e-7 rad (float32 angle_min and angle_increment over 720 beams), which
    moves a return at r metres by 1.4e-7 r (4 um at 30 m). With the simulator's own float64 angles
    put back the replay is the run to 1e-9: nothing else in the bag differs."""
    out, bag = recorded
    initial = _first_odometry_in_map(bag, mybot)
    replayed = tmp_path / "replay"
    assert main(["replay", str(bag), "--map", str(MAP), "--initial-pose", initial, "--no-progress",
                 "--out", str(replayed)]) == 0
    run, replay = np.load(out / "estimate.npz"), np.load(replayed / "estimate.npz")
    assert np.array_equal(run["stamps"].shape, replay["stamps"].shape)
    np.testing.assert_allclose(replay["stamps"], run["stamps"], rtol=0, atol=1e-12)
    difference = replay["poses"] - run["poses"]
    assert np.abs(difference[:, :2]).max() < 1e-5  # observed 1.7e-6 m
    assert np.abs(difference[:, 2]).max() < 2e-6  # observed 5e-7 rad
    assert np.array_equal(run["health"], replay["health"]) and np.array_equal(run["corrected"], replay["corrected"])

    # the same replay with the simulator's float64 beam angles: the run's estimate to 1e-9
    import duckiesim.logs as logs
    from duckiesim.config import RunConfig
    from duckiesim.replay import ReplayOptions, prepare_replay, run_replay

    reader = logs.open_log

    def with_exact_angles(path, **options):
        log = reader(path, **options)
        assert np.abs(log.sensor.angles - mybot.beam_angles).max() < 2e-7
        return dataclasses.replace(log, sensor=dataclasses.replace(log.sensor, angles=mybot.beam_angles))

    monkeypatch.setattr(logs, "open_log", with_exact_angles)
    config = RunConfig(map=str(MAP), initial_pose=tuple(float(v) for v in initial.split(",")))
    result = run_replay(prepare_replay(config, ReplayOptions(source=str(bag))), None, progress=False)
    assert np.abs(np.array(result.log.estimates) - run["poses"]).max() < 1e-9


def test_a_replay_and_a_map_write_bags_too(recorded, tmp_path, mybot):
    from duckiesim import tum
    from duckiesim.maps import load_map

    out, bag = recorded
    replay_bag = tmp_path / "replay_bag"
    assert main(["replay", str(bag), "--map", str(MAP), "--initial-pose", _first_odometry_in_map(bag, mybot),
                 "--first-scans", "40", "--no-progress", "--out", str(tmp_path / "replay"),
                 "--bag", str(replay_bag)]) == 0
    messages, durability, _ = _messages(replay_bag)
    source, _, _ = _messages(bag)
    assert len(messages["/scan"]) == len(messages["/estimate"]) == 40 and "/ground_truth" not in messages
    for (stamp, scan), (source_stamp, original) in zip(messages["/scan"], source["/front/scan"]):
        assert stamp == source_stamp and np.array_equal(scan.ranges, original.ranges)  # the log's own stamps
    estimate = np.load(tmp_path / "replay" / "estimate.npz")
    assert np.array_equal([_planar(m.pose.pose)[:2] for _, m in messages["/estimate"]], estimate["poses"][:, :2])
    assert durability["/map"] == "TRANSIENT_LOCAL"

    prefix = tmp_path / "maps" / "m"
    map_bag = tmp_path / "map_bag"
    assert main(["map", "--duration", "3", "--no-progress", "--out", str(prefix), "--bag", str(map_bag)]) == 0
    messages, _, _ = _messages(map_bag)
    assert len(messages["/scan"]) == len(messages["/ground_truth"]) == 120
    front_end_stamps, front_end = tum.read_tum(prefix.with_name("m.tum"))
    assert len(messages["/estimate"]) == len(front_end) == 30  # every 4th scan: those the grid took
    assert np.array_equal([_ns(m.header) for _, m in messages["/estimate"]], np.round(front_end_stamps * 1e9))
    np.testing.assert_allclose([_planar(m.pose.pose) for _, m in messages["/estimate"]], front_end, atol=2e-9)
    (_, grid_message), = messages["/map"]
    grid = load_map(prefix.with_name("m.yaml"))
    assert np.array_equal(grid_message.data.reshape(grid.height, grid.width), grid.occupancy)
    assert grid_message.info.origin.position.x == pytest.approx(grid.origin[0], abs=1e-6)


@pytest.mark.parametrize("command", [["run", "--duration", "1"], ["map", "--duration", "1", "--out", "{tmp}/m"],
                                     ["replay", "{bag}", "--map", str(MAP)]])
def test_bag_path_mistakes_are_one_line_errors(recorded, tmp_path, capsys, command):
    _, bag = recorded
    words = [word.format(tmp=tmp_path, bag=bag) for word in command]
    a_file = tmp_path / "file"
    a_file.write_text("")
    for target, expected in ((bag, "exists already"), (tmp_path, "exists already"),
                             (a_file / "bag", f"{a_file}: exists and is not a folder"), (Path("/proc/duckiesim-bag"), "cannot"),
                             (tmp_path / "new.bag", "named *.bag")):
        assert main([*words, "--no-progress", "--bag", str(target)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("duckiesim: error: ") and err.count("\n") == 1, err
        assert f"--bag {target}" in err and expected in err, err
    assert not (tmp_path / "m.pgm").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_an_unknown_bag_key_is_a_one_line_error(tmp_path, capsys):
    config = tmp_path / "c.yaml"
    config.write_text(yaml.safe_dump({"bag": {"scan_topc": "/scan"}}))
    assert main(["run", "--config", str(config), "--duration", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown key 'scan_topc'" in err


def test_ctrl_c_leaves_a_whole_bag_with_every_scan(tmp_path):
    """SIGINT at a random instant of the run loop (once the bag is open): the bag is closed, renamed
    into place and holds every scan of the run files, up to the interruption."""
    rng = np.random.default_rng()
    out, bag = tmp_path / "out", tmp_path / "run_bag"
    process = subprocess.Popen([sys.executable, "-m", "duckiesim.cli", "run", "--duration", "300", "--save-scans",
                                "--no-progress", "--out", str(out), "--bag", str(bag)],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob(".run_bag.partial-*")) and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.02)
    assert list(tmp_path.glob(".run_bag.partial-*")), "the bag was never opened"
    delay = float(rng.uniform(0.0, 3.0))
    time.sleep(delay)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "run_bag"]  # no partial folder left
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interrupted"] is True and metrics["sim_seconds"] < 300
    messages, _, counts = _messages(bag)
    scans = np.load(out / "scans.npz")
    assert len(messages["/scan"]) == len(scans["stamps"]) == metrics["scans"] > 0, delay
    assert all(np.array_equal(m.ranges, r) for (_, m), r in zip(messages["/scan"], scans["ranges"]))
    assert messages["/scan"][-1][0] == round(scans["stamps"][-1] * 1e9)
    assert len(messages["/estimate"]) == len(messages["/odom"]) == len(messages["/tf"]) == metrics["scans"]
    assert counts["/scan"] == metrics["scans"]
    metadata = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert metadata["message_count"] == sum(len(items) for items in messages.values())


def test_the_bag_is_a_pure_consumer_of_the_run(recorded, tmp_path):
    """The same run without --bag writes the same estimate and scans, byte for byte."""
    out, _ = recorded
    config = tmp_path / "run.yaml"
    config.write_text(yaml.safe_dump({"bag": BAG_SECTION}))
    again = tmp_path / "out"
    assert main(["run", "--config", str(config), "--duration", "4", "--save-scans", "--no-progress",
                 "--out", str(again)]) == 0
    for name in ("estimate.npz", "scans.npz", "groundtruth.tum", "odometry.tum", "config.yaml"):
        assert (again / name).read_bytes() == (out / name).read_bytes(), name


def test_a_map_from_a_log_writes_its_scans_poses_and_map(tmp_path):
    """map --log --bag: the scans the map took, in the log's stamps, at the poses that placed them
    (PREFIX.tum), and the map built (PREFIX.yaml); the log's own ranges, bit for bit."""
    import itertools
    import lzma

    from duckiesim import tum
    from duckiesim.logs import open_log
    from duckiesim.maps import load_map

    source = ROOT / "data" / "intel" / "intel.gfs.log.xz"
    if not source.is_file():
        pytest.skip("no checkout with data/intel")
    head = tmp_path / "intel.gfs.log"
    with lzma.open(source, "rt", encoding="latin-1") as log, open(head, "w") as target:
        target.writelines(itertools.islice(log, 2000))
    prefix, bag = tmp_path / "maps" / "m", tmp_path / "map_bag"
    assert main(["map", "--log", str(head), "--poses", str(head), "--scans", "even", "--no-progress",
                 "--out", str(prefix), "--bag", str(bag)]) == 0
    messages, durability, _ = _messages(bag)
    stamps, poses = tum.read_tum(prefix.with_name("m.tum"))
    assert len(messages["/scan"]) == len(messages["/estimate"]) == len(poses) > 20 and "/ground_truth" not in messages
    assert np.array_equal([_ns(m.header) for _, m in messages["/estimate"]], np.round(stamps * 1e9))
    np.testing.assert_allclose([_planar(m.pose.pose) for _, m in messages["/estimate"]], poses, atol=2e-9)
    log = open_log(str(head))
    by_stamp = {round(float(s) * 1e9): index for index, s in enumerate(log.stamps)}
    for stamp, scan in messages["/scan"]:
        assert np.array_equal(scan.ranges, log.ranges[by_stamp[stamp]].astype(np.float32))
    (_, grid_message), = messages["/map"]
    grid = load_map(prefix.with_name("m.yaml"))
    assert np.array_equal(grid_message.data.reshape(grid.height, grid.width), grid.occupancy)
    assert durability["/map"] == "TRANSIENT_LOCAL"
    assert main(["map", "--log", str(head), "--no-progress", "--out", str(tmp_path / "again"),
                 "--bag", str(bag)]) == 2  # an existing bag is never overwritten


def test_a_swept_laser_is_stamped_at_its_first_beam_and_read_back_with_its_beam_times(tmp_path):
    """ROS's convention: header.stamp is the first beam's instant and beam i is time_increment x i
    later; the bag reader turns that back into the run's beam times (what deskew uses)."""
    from duckiesim.logs.rosbag import read_bag

    config = tmp_path / "swept.yaml"
    config.write_text(yaml.safe_dump({"laser_effects": {"sweep": True}}))
    bag, out = tmp_path / "bag", tmp_path / "run"
    assert main(["run", "--config", str(config), "--duration", "1", "--out", str(out), "--bag", str(bag),
                 "--save-scans", "--no-progress", "--localizer", "none"]) == 0
    scans = np.load(out / "scans.npz")
    times = scans["beam_times"]
    assert times[-1] == 0.0 and times[0] < -0.01  # mybot's 180 deg of a mirror turning once in 25 ms
    found, _, _ = _messages(bag)
    messages = [m for _, m in found["/scan"]]
    increment = messages[0].time_increment
    assert increment == pytest.approx(times[1] - times[0], rel=1e-6)
    stamps_ns = np.array([_ns(m.header) for m in messages])
    expected_ns = np.round((scans["stamps"] + times[0]) * 1e9).astype(np.int64)
    np.testing.assert_array_equal(stamps_ns, expected_ns)
    log = read_bag(bag)
    np.testing.assert_allclose(log.sensor.beam_times, times - times[0], atol=1e-9)
