"""ROS bags (ROS 1 ``.bag``; ROS 2 bag folders, lone ``.mcap`` / ``.db3`` files), read with the
pure-Python ``rosbags`` library: one ``sensor_msgs/LaserScan`` topic with the wheel odometry at
each scan.

What is taken from where:
- **Scans**: the LaserScan topic (``--scan-topic``; by default the bag's only one). The sensor
  description is the first message's fan (``angle_min``, ``angle_increment``, beam count) and
  ``range_min`` / ``range_max``; a scan whose beam count or fan differs later is an error (one
  laser per log). LaserScan has no noise field: ``noise_stddev`` is ``DEFAULT_NOISE_STDDEV_M``.
  The period is the median positive stamp step.
- **Ranges (REP 117)**: NaN and +-inf stay; a finite range beyond ``range_max`` is +inf (no
  return); a range <= 0 is NaN (drivers' error code, not a distance); one in (0, ``range_min``)
  is -inf (too close).
- **Odometry**: a ``nav_msgs/Odometry`` topic (``--odom-topic``; by default the bag's only one),
  else (or with ``--odom-topic tf``) the ``--odom-frame`` -> ``--base-frame`` chain of ``/tf``
  (default ``odom`` -> ``base_link``, or ``base_footprint`` when there is no ``base_link``).
  The pose at each scan is interpolated at the scan's header stamp (x, y linear, yaw on the
  shorter arc); scans before the first or after the last odometry are skipped and counted.
- **cmd_vel**: the twist (linear.x, angular.z) of the last Odometry message at or before the scan;
  with tf, the motion between the two tf samples around the scan divided by their time step.
- **Extrinsic**: ``base_T_laser`` is the transform base frame -> the scan's ``frame_id`` from
  ``/tf_static`` (or ``/tf``, read only when the static transforms lack it), projected on the plane
  (a laser mounted upside down has its beam angles mirrored); identity, with a counted note, if the
  bag has no such transform.
- **Stamps**: the header stamps (the bag's record time for a message whose header stamp is zero),
  in the bag's order; a stamp that steps backwards or repeats is kept (``dt <= 0`` downstream) and
  counted, as ``carmen.py`` does.

Everything a user can get wrong (no LaserScan topic, several, a topic that does not exist, a
corrupt or truncated bag) is a one-line ``ConfigError`` starting ``bag PATH:``.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from duckiesim import se2
from duckiesim.errors import ConfigError
from duckiesim.localization.base import SensorDescription
from duckiesim.logs.base import RecordedLog

DEFAULT_NOISE_STDDEV_M = 0.01  # LaserScan carries no noise figure; 1 cm is a typical planar lidar's 1 sigma
DEFAULT_PERIOD_S = 0.1  # only when the bag has fewer than two distinct scan stamps
ODOMETRY_GAP_S = 1.0  # a scan interpolated across a longer odometry gap is counted (kept)
FAN_TOLERANCE_RAD = 1e-6

LASER_SCAN = "sensor_msgs/msg/LaserScan"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
TF_CHOICE = ("tf", "/tf")  # --odom-topic tf: odometry from the tf tree
MAGIC = {".bag": (b"#ROSBAG V2.0\n", "a ROS 1 bag (format 2.0)"), ".mcap": (b"\x89MCAP0\r\n", "an MCAP file"),
         ".db3": (b"SQLite format 3\x00", "a ROS 2 sqlite3 bag")}


MAX_SWEEP_S = 1.0  # a LaserScan's beams spread over more than this are no sweep (a bad time_increment)


def _frame(name: str) -> str:
    return name.strip().lstrip("/")


def _stamp_ns(header, bag_time: int) -> tuple[int, bool]:
    stamp = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
    return (stamp, True) if stamp > 0 else (int(bag_time), False)


def _seconds(stamp_ns: int) -> str:
    return f"{stamp_ns / 1e9:.6f}"


def _listing(topics: dict) -> str:
    return ", ".join(f"{name} ({info.msgtype})" for name, info in sorted(topics.items())) or "none"


def _quaternion_matrix(q) -> np.ndarray:
    x, y, z, w = q
    norm = math.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _planar_series(times, poses):
    """Sorted, de-duplicated (time ns int64, (M, 3) poses) and how many samples were out of order."""
    times = np.asarray(times, dtype=np.int64)
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    disorder = int(np.sum(np.diff(times) <= 0))
    if disorder:
        order = np.argsort(times, kind="stable")
        times, poses = times[order], poses[order]
        keep = np.append(times[1:] != times[:-1], True)  # the last of equal stamps
        times, poses = times[keep], poses[keep]
    return times, poses, disorder


def _interpolate(times: np.ndarray, poses: np.ndarray, at: np.ndarray):
    """SE(2) poses at ``at`` (ns), x/y linear, yaw on the shorter arc; and which lie inside."""
    inside = (at >= times[0]) & (at <= times[-1])
    upper = np.clip(np.searchsorted(times, at, side="left"), 1, max(len(times) - 1, 1))
    if len(times) == 1:
        return np.repeat(poses[:1], len(at), axis=0), inside
    lower = upper - 1
    span = (times[upper] - times[lower]).astype(float)
    fraction = np.clip((at - times[lower]).astype(float) / span, 0.0, 1.0)
    start, end = poses[lower], poses[upper]
    result = np.empty((len(at), 3))
    result[:, :2] = start[:, :2] + fraction[:, None] * (end[:, :2] - start[:, :2])
    result[:, 2] = se2.wrap_angle(start[:, 2] + fraction * se2.wrap_angle(end[:, 2] - start[:, 2]))
    return result, inside


def _compose_many(a_T_b: np.ndarray, b_T_c: np.ndarray) -> np.ndarray:
    c, s = np.cos(a_T_b[:, 2]), np.sin(a_T_b[:, 2])
    return np.column_stack([a_T_b[:, 0] + c * b_T_c[:, 0] - s * b_T_c[:, 1],
                            a_T_b[:, 1] + s * b_T_c[:, 0] + c * b_T_c[:, 1],
                            se2.wrap_angle(a_T_b[:, 2] + b_T_c[:, 2])])


def _inverse_many(a_T_b: np.ndarray) -> np.ndarray:
    c, s = np.cos(a_T_b[:, 2]), np.sin(a_T_b[:, 2])
    x, y = a_T_b[:, 0], a_T_b[:, 1]
    return np.column_stack([-c * x - s * y, s * x - c * y, se2.wrap_angle(-a_T_b[:, 2])])


class _TfTree:
    """The transforms of /tf and /tf_static: each child frame's parent, its planar samples in time
    (dynamic) or its one value (static), and the first full 3D transform (for the extrinsic)."""

    def __init__(self):
        self.parent: dict[str, str] = {}
        self.static: set[str] = set()
        self.samples: dict[str, list] = defaultdict(list)  # child -> [(ns, x, y, yaw)]
        self.first: dict[str, tuple] = {}  # child -> (translation (3,), quaternion (4,))
        self.reparented: Counter = Counter()

    def add(self, transform, static: bool, bag_time: int) -> None:
        parent, child = _frame(transform.header.frame_id), _frame(transform.child_frame_id)
        if not parent or not child or parent == child:
            return
        if self.parent.setdefault(child, parent) != parent:
            self.reparented[child] += 1  # a frame with two parents: the first one is kept
            return
        t, q = transform.transform.translation, transform.transform.rotation
        quaternion = (q.x, q.y, q.z, q.w)
        self.first.setdefault(child, (np.array([t.x, t.y, t.z]), quaternion))
        if static:
            self.static.add(child)
        stamp, _ = _stamp_ns(transform.header, bag_time)
        self.samples[child].append((stamp, t.x, t.y, se2.yaw_of_quaternion(*quaternion)))

    def frames(self) -> set[str]:
        return set(self.parent) | set(self.parent.values())

    def edges_text(self) -> str:
        return ", ".join(f"{self.parent[child]} -> {child}" for child in sorted(self.parent)) or "none"

    def _ancestry(self, frame: str) -> list[str]:
        chain, seen = [frame], {frame}
        while chain[-1] in self.parent and self.parent[chain[-1]] not in seen:
            chain.append(self.parent[chain[-1]])
            seen.add(chain[-1])
        return chain

    def path(self, source: str, target: str):
        """[(child, +1 / -1)]: the edges from ``source`` to ``target``; +1 walks parent -> child
        (composes the edge), -1 child -> parent (composes its inverse). None if not connected."""
        up, down = self._ancestry(source), self._ancestry(target)
        common = next((frame for frame in up if frame in set(down)), None)
        if common is None:
            return None
        steps = [(frame, -1) for frame in up[:up.index(common)]]
        steps += [(frame, +1) for frame in reversed(down[:down.index(common)])]
        return steps

    def dynamic(self, child: str) -> bool:
        return child not in self.static and len(self.samples[child]) > 1

    def series(self, child: str):
        values = np.array(self.samples[child], dtype=float)
        times = np.array([sample[0] for sample in self.samples[child]], dtype=np.int64)
        return _planar_series(times, values[:, 1:4])

    def spatial(self, steps) -> tuple[np.ndarray, np.ndarray]:
        """(rotation 3x3, translation 3) along ``steps`` from each edge's first transform."""
        rotation, translation = np.eye(3), np.zeros(3)
        for child, direction in steps:
            t, q = self.first[child]
            r = _quaternion_matrix(q)
            if direction < 0:
                r, t = r.T, -r.T @ t
            translation = translation + rotation @ t
            rotation = rotation @ r
        return rotation, translation

    def varies(self, steps) -> bool:
        for child, _ in steps:
            values = np.array([sample[1:] for sample in self.samples[child]])
            moved = np.abs(values - values[0])
            moved[:, 2] = np.abs(se2.wrap_angle(values[:, 2] - values[0, 2]))
            if (moved > 1e-3).any():
                return True
        return False


def _pick_topic(path: Path, topics: dict, wanted: str | None, msgtypes: tuple, kind: str, option: str):
    """The topic named ``wanted`` (checked to be of ``msgtypes``), or the only one of those types;
    None if there is none and none was asked for."""
    if wanted is not None:
        rooted = "/" + wanted.strip().lstrip("/")
        name = wanted if wanted in topics else (rooted if rooted in topics else None)
        if name is None:
            raise ConfigError(f"bag {path}: no topic {wanted!r}; the bag has: {_listing(topics)}")
        if topics[name].msgtype not in msgtypes:
            raise ConfigError(f"bag {path}: topic {name} is {topics[name].msgtype}, not {kind}")
        return name
    candidates = {name: info for name, info in topics.items() if info.msgtype in msgtypes}
    if len(candidates) > 1:
        raise ConfigError(f"bag {path}: several {kind} topics ({', '.join(sorted(candidates))}); "
                          f"pick one with {option}")
    return next(iter(candidates), None)


def _open_reader(path: Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    target = path
    if path.is_dir() and not (path / "metadata.yaml").exists():
        storage = sorted(list(path.glob("*.mcap")) + list(path.glob("*.db3")))
        if len(storage) != 1:
            raise ConfigError(f"bag {path}: a folder without metadata.yaml (not a ROS 2 bag)"
                              + (f" and with {len(storage)} .mcap/.db3 files" if storage else ""))
        target = storage[0]
    if target.is_file():
        if target.suffix not in MAGIC:
            raise ConfigError(f"bag {path}: not a ROS bag (.bag, .mcap, .db3 or a ROS 2 bag folder)")
        with open(target, "rb") as handle:
            head = handle.read(16)
        if not head:
            raise ConfigError(f"bag {path}: the file is empty")
        if not head.startswith(MAGIC[target.suffix][0]):
            raise ConfigError(f"bag {path}: not {MAGIC[target.suffix][1]} (wrong signature at the start of the file)")
    return AnyReader([target], default_typestore=get_typestore(Stores.LATEST))


def _reading_errors() -> tuple:
    import sqlite3
    import struct
    import zlib

    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError as Reader2Error
    from rosbags.serde import SerdeError
    from rosbags.typesys import TypesysError

    # what a damaged file makes rosbags (and the decompressors and sqlite under it) raise
    return (AnyReaderError, Reader1Error, Reader2Error, SerdeError, TypesysError, OSError, EOFError,
            struct.error, zlib.error, sqlite3.Error, ValueError, IndexError, KeyError, TypeError,
            AttributeError, RuntimeError, AssertionError, MemoryError, OverflowError)


class _Collected:
    def __init__(self):
        self.scan_stamps: list[int] = []
        self.ranges: list[np.ndarray] = []
        self.fan = None  # (angle_min, angle_increment, angle_max, beams, range_min, range_max, frame_id)
        self.time_increment = 0.0  # the first scan's LaserScan.time_increment (s between beams)
        self.odom_stamps: list[int] = []
        self.odom_poses: list[tuple] = []
        self.odom_twists: list[tuple] = []
        self.odom_frames = None  # (frame_id, child_frame_id) of the first message
        self.tf = _TfTree()
        self.skipped: Counter = Counter()


def _tf_topics(reader) -> dict[str, bool]:
    """The bag's tf topics, each True if static."""
    return {name: name.rstrip("/").endswith("tf_static")
            for name, info in reader.topics.items() if info.msgtype in TF_TYPES}


def _collect(path: Path, reader, data: _Collected, topics: set, scan_topic: str | None, odom_topic: str | None):
    """Reads ``topics`` (the scan, odometry and tf topics among them) into ``data``."""
    tf_topics = _tf_topics(reader)
    wanted = [connection for connection in reader.connections if connection.topic in topics]
    for connection, bag_time, raw in reader.messages(connections=wanted):
        message = reader.deserialize(raw, connection.msgtype)
        topic = connection.topic
        if topic == scan_topic:
            _add_scan(path, data, message, bag_time)
        elif topic == odom_topic:
            stamp, stamped = _stamp_ns(message.header, bag_time)
            if not stamped:
                data.skipped["odometry messages without a header stamp (bag time used)"] += 1
            pose = message.pose.pose
            q = pose.orientation
            data.odom_stamps.append(stamp)
            data.odom_poses.append((pose.position.x, pose.position.y, se2.yaw_of_quaternion(q.x, q.y, q.z, q.w)))
            twist = message.twist.twist
            data.odom_twists.append((twist.linear.x, twist.angular.z))
            if data.odom_frames is None:
                data.odom_frames = (_frame(message.header.frame_id), _frame(message.child_frame_id))
        elif topic in tf_topics:
            for transform in message.transforms:
                data.tf.add(transform, tf_topics[topic], bag_time)


def _needs_dynamic_tf(data: _Collected, base_frame: str | None) -> bool:
    """With an odometry topic, /tf is read only when the static transforms do not give the
    extrinsic (base -> laser) and the base frame (odometry child -> base)."""
    child = data.odom_frames[1] if data.odom_frames else ""
    base = _frame(base_frame) if base_frame is not None else (child or "base_link")
    laser = data.fan[6] if data.fan else ""
    needed = [(child, base), (base, laser)]
    return any(a and b and a != b and data.tf.path(a, b) is None for a, b in needed)


def _add_scan(path: Path, data: _Collected, message, bag_time: int) -> None:
    stamp, stamped = _stamp_ns(message.header, bag_time)
    if not stamped:
        data.skipped["scans without a header stamp (bag time used)"] += 1
    ranges = np.array(message.ranges, dtype=np.float32)
    beams = len(ranges)
    if beams == 0:
        data.skipped["scans with no beams"] += 1
        return
    if data.fan is None:
        data.fan = (float(message.angle_min), float(message.angle_increment), float(message.angle_max), beams,
                    float(message.range_min), float(message.range_max), _frame(message.header.frame_id))
        data.time_increment = float(getattr(message, "time_increment", 0.0) or 0.0)
    else:
        angle_min, increment, _, count = data.fan[:4]
        if beams != count:
            raise ConfigError(f"bag {path}: the scan at stamp {_seconds(stamp)} has {beams} beams, after scans "
                              f"of {count} (one laser per log)")
        if (abs(message.angle_min - angle_min) > FAN_TOLERANCE_RAD
                or abs(message.angle_increment - increment) > FAN_TOLERANCE_RAD):
            raise ConfigError(f"bag {path}: the scan at stamp {_seconds(stamp)} starts at {message.angle_min:.6f} rad "
                              f"in steps of {message.angle_increment:.6f}, after scans from {angle_min:.6f} in "
                              f"steps of {increment:.6f} (one laser per log)")
    data.scan_stamps.append(stamp)
    data.ranges.append(ranges)


def read_bag(path, scan_topic=None, odom_topic=None, odom_frame=None, base_frame=None) -> RecordedLog:
    """One LaserScan topic of a ROS 1 or ROS 2 bag with its odometry (see the module docstring)."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"bag {path}: no such file or folder")
    try:
        errors = _reading_errors()
    except ImportError:
        raise ConfigError(f"bag {path}: reading ROS bags needs the rosbags package (pip install rosbags)") from None
    try:
        reader = _open_reader(path)
        with reader:
            topics = reader.topics
            scan_name = _pick_topic(path, topics, scan_topic, (LASER_SCAN,), "sensor_msgs/LaserScan", "--scan-topic")
            if scan_name is None:
                raise ConfigError(f"bag {path}: no sensor_msgs/LaserScan topic; the bag has: {_listing(topics)}")
            use_tf = (odom_topic is not None and odom_topic.strip() in TF_CHOICE
                      and getattr(topics.get(odom_topic.strip()), "msgtype", None) != ODOMETRY)
            odom_name = None if use_tf else _pick_topic(path, topics, odom_topic, (ODOMETRY,),
                                                         "nav_msgs/Odometry", "--odom-topic")
            data = _Collected()
            tf_topics = _tf_topics(reader)
            static = {name for name, is_static in tf_topics.items() if is_static}
            _collect(path, reader, data, {scan_name, odom_name} | (static if odom_name else set(tf_topics)),
                     scan_name, odom_name)
            if odom_name and _needs_dynamic_tf(data, base_frame):
                _collect(path, reader, data, set(tf_topics) - static, None, None)
    except ConfigError:
        raise
    except errors as error:
        detail = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        hint = "; `rosbag reindex` repairs a ROS 1 bag cut short" if "index" in detail.lower() else ""
        raise ConfigError(f"bag {path}: cannot be read, corrupt or truncated? ({detail}){hint}") from None
    if not data.scan_stamps:
        raise ConfigError(f"bag {path}: topic {scan_name} has no scans")
    return _assemble(path, scan_name, odom_name, data, odom_frame, base_frame)


def _odometry_chain(path: Path, tf: _TfTree, odom_frame: str, base_frame: str, scan_stamps: np.ndarray):
    steps = tf.path(odom_frame, base_frame)
    if steps is None or not steps:
        raise ConfigError(f"bag {path}: no odometry: no nav_msgs/Odometry topic, and no {odom_frame} -> {base_frame} "
                          f"chain in tf (transforms: {tf.edges_text()}); name the frames with --odom-frame / "
                          f"--base-frame or the topic with --odom-topic")
    dynamic = [child for child, _ in steps if tf.dynamic(child)]
    if not dynamic:
        raise ConfigError(f"bag {path}: the {odom_frame} -> {base_frame} chain in tf never moves (static "
                          f"transforms only); no odometry")
    series = {child: tf.series(child) for child in dynamic}

    def chain_at(at: np.ndarray):
        pose = np.zeros((len(at), 3))
        inside = np.ones(len(at), dtype=bool)
        for child, direction in steps:
            if child in series:
                times, poses, _ = series[child]
                edge, edge_inside = _interpolate(times, poses, at)
                inside &= edge_inside
            else:
                edge = np.repeat(np.array(tf.samples[child][0][1:4])[None, :], len(at), axis=0)
            pose = _compose_many(pose, edge if direction > 0 else _inverse_many(edge))
        return pose, inside

    poses, inside = chain_at(scan_stamps)
    # velocities: the chain's motion between the densest edge's two samples around each scan
    times = max((series[child][0] for child in dynamic), key=len)
    upper = np.clip(np.searchsorted(times, scan_stamps, side="left"), 1, max(len(times) - 1, 1))
    before, after = times[upper - 1], times[upper]
    start, _ = chain_at(before)
    end, _ = chain_at(after)
    step = np.maximum((after - before).astype(float) / 1e9, 1e-9)
    c, s = np.cos(start[:, 2]), np.sin(start[:, 2])
    forward = c * (end[:, 0] - start[:, 0]) + s * (end[:, 1] - start[:, 1])
    cmd_vel = np.column_stack([forward / step, se2.wrap_angle(end[:, 2] - start[:, 2]) / step])
    disorder = sum(series[child][2] for child in dynamic)
    gaps = (after - before).astype(float) / 1e9 > ODOMETRY_GAP_S
    return poses, inside, cmd_vel, disorder, gaps, (times[0], times[-1])


def _extrinsic(tf: _TfTree, base_frame: str, laser_frame: str, skipped: Counter):
    """(base_T_laser, mirrored): the planar pose of the laser in the base frame."""
    if not laser_frame or laser_frame == base_frame:
        return np.zeros(3), False
    steps = tf.path(base_frame, laser_frame)
    if steps is None:
        skipped[f"no tf {base_frame} -> {laser_frame} (base_T_laser = identity)"] = 1
        return np.zeros(3), False
    if tf.varies(steps):
        skipped[f"tf {base_frame} -> {laser_frame} moves in the bag (its first value used)"] = 1
    rotation, translation = tf.spatial(steps)
    mirrored = rotation[2, 2] < 0  # the laser's z axis points down: it sweeps clockwise in the base frame
    if abs(rotation[2, 2]) < math.cos(math.radians(10.0)):
        skipped[f"laser {laser_frame} tilted more than 10 degrees from the base plane (projected)"] = 1
    yaw = math.atan2(rotation[1, 0], rotation[0, 0])
    return np.array([translation[0], translation[1], se2.wrap_angle(yaw)]), mirrored


def _assemble(path: Path, scan_name: str, odom_name: str | None, data: _Collected, odom_frame, base_frame) -> RecordedLog:
    skipped = data.skipped
    tf = data.tf
    angle_min, increment, angle_max, beams, range_min, range_max, laser_frame = data.fan
    if not (math.isfinite(range_max) and range_max > 0):
        raise ConfigError(f"bag {path}: topic {scan_name} has range_max {range_max} (not a positive number)")
    if not (math.isfinite(range_min) and 0 <= range_min < range_max):
        range_min = 0.0
        skipped["range_min not in [0, range_max) (0 used)"] = 1
    if not (math.isfinite(increment) and increment != 0) and beams > 1:
        increment = (angle_max - angle_min) / (beams - 1)
        skipped["angle_increment missing (from angle_min/max)"] = 1
    stamps_ns = np.array(data.scan_stamps, dtype=np.int64)
    ranges = np.vstack(data.ranges).astype(np.float32)

    for child, count in tf.reparented.items():
        skipped[f"tf {child} with a second parent (ignored)"] = count
    if odom_name is not None:
        if not data.odom_stamps:
            raise ConfigError(f"bag {path}: odometry topic {odom_name} has no messages")
        frame, child = data.odom_frames
        if odom_frame is not None and _frame(odom_frame) != frame:
            raise ConfigError(f"bag {path}: --odom-frame {odom_frame}: odometry topic {odom_name} is in frame {frame!r}")
        base = _frame(base_frame) if base_frame is not None else (child or "base_link")
        times, poses, disorder = _planar_series(data.odom_stamps, data.odom_poses)
        odom, inside = _interpolate(times, poses, stamps_ns)
        if base != child:
            steps = tf.path(child, base)
            if steps is None:
                raise ConfigError(f"bag {path}: --base-frame {base}: odometry topic {odom_name} is of frame "
                                  f"{child!r} and tf has no {child} -> {base} (transforms: {tf.edges_text()})")
            rotation, translation = tf.spatial(steps)
            child_T_base = np.array([translation[0], translation[1], math.atan2(rotation[1, 0], rotation[0, 0])])
            odom = _compose_many(odom, np.repeat(child_T_base[None, :], len(odom), axis=0))
        twist_times = np.asarray(data.odom_stamps, dtype=np.int64)
        order = np.argsort(twist_times, kind="stable")
        twists = np.asarray(data.odom_twists, dtype=float)[order]
        last = np.searchsorted(twist_times[order], stamps_ns, side="right") - 1
        cmd_vel = np.where((last >= 0)[:, None], twists[np.clip(last, 0, None)], 0.0)
        upper = np.clip(np.searchsorted(times, stamps_ns, side="left"), 1, max(len(times) - 1, 1))
        gaps = (times[upper] - times[upper - 1]).astype(float) / 1e9 > ODOMETRY_GAP_S if len(times) > 1 else \
            np.zeros(len(stamps_ns), dtype=bool)
        span = (times[0], times[-1])
        odometry_label = f"{odom_name} ({frame} -> {child})"
    else:
        frames = tf.frames()
        frame = _frame(odom_frame) if odom_frame is not None else "odom"
        if base_frame is not None:
            base = _frame(base_frame)
        else:
            base = next((name for name in ("base_link", "base_footprint") if name in frames), "base_link")
        odom, inside, cmd_vel, disorder, gaps, span = _odometry_chain(path, tf, frame, base, stamps_ns)
        odometry_label = f"tf {frame} -> {base}"
    if disorder:
        skipped["odometry stamps not increasing (sorted)"] = disorder

    before, after = stamps_ns < span[0], stamps_ns > span[1]
    if before.any():
        skipped["scans before the first odometry"] = int(before.sum())
    if after.any():
        skipped["scans after the last odometry"] = int(after.sum())
    keep = inside & ~before & ~after
    if (~inside & ~before & ~after).any():
        skipped["scans outside a tf edge's time span"] = int((~inside & ~before & ~after).sum())
    if (gaps & keep).any():
        skipped[f"scans interpolated across an odometry gap over {ODOMETRY_GAP_S:g} s (kept)"] = int((gaps & keep).sum())
    if not keep.any():
        raise ConfigError(f"bag {path}: no scan of {scan_name} lies within the odometry's time span ({odometry_label}, "
                          f"{_seconds(span[0])} .. {_seconds(span[1])})")
    stamps_ns, ranges, odom, cmd_vel = stamps_ns[keep], ranges[keep], odom[keep], cmd_vel[keep]

    with np.errstate(invalid="ignore"):
        finite = np.isfinite(ranges)
        ranges[finite & (ranges > range_max)] = np.inf
        ranges[finite & (ranges <= 0)] = np.nan
        ranges[finite & (ranges > 0) & (ranges < range_min)] = -np.inf

    base_T_laser, mirrored = _extrinsic(tf, base, laser_frame, skipped)
    angles = angle_min + increment * np.arange(beams)
    if mirrored:
        angles = -angles
        skipped[f"laser {laser_frame} upside down (beam angles mirrored)"] = 1
    stamps = (stamps_ns // 1_000_000_000).astype(float) + (stamps_ns % 1_000_000_000) / 1e9  # one rounding
    steps = np.diff(stamps)
    positive = steps[steps > 0]
    period = float(np.median(positive)) if len(positive) else DEFAULT_PERIOD_S
    not_increasing = int(np.sum(steps <= 0))
    if not_increasing:
        skipped["stamps_not_increasing (kept, dt <= 0)"] = not_increasing
    # ROS stamps a scan at its first beam; beam i follows time_increment x i later (deskew needs it)
    sweep = data.time_increment * (beams - 1)
    beam_times = None
    if data.time_increment > 0 and math.isfinite(sweep) and sweep <= MAX_SWEEP_S:
        beam_times = data.time_increment * np.arange(beams)
    elif data.time_increment != 0:
        skipped[f"time_increment {data.time_increment:g} s (not a sweep of at most {MAX_SWEEP_S:g} s: beams "
                f"taken as simultaneous)"] = 1
    sensor = SensorDescription(angles=angles, range_min=range_min, range_max=range_max,
                               noise_stddev=DEFAULT_NOISE_STDDEV_M, period=period, base_T_laser=base_T_laser,
                               beam_times=beam_times)
    return RecordedLog(source=str(path), sensor=sensor, stamps=stamps, ranges=ranges, odom_T_base=odom,
                       cmd_vel=np.asarray(cmd_vel, dtype=float), log_map_T_base=None, skipped=skipped,
                       stamp_policy=(f"{scan_name} header stamps (bag time where a header has none) in bag order; "
                                     f"backward or repeated stamps kept with dt <= 0; odometry from {odometry_label} "
                                     f"interpolated at each scan's stamp"))
