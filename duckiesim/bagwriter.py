"""ROS 2 bags (MCAP storage) of a run, a replay or a mapping run (``--bag DIR``), written with the
pure-Python ``rosbags`` library while the run goes (streamed: a long run holds no more than one
MCAP chunk of 1 MB in memory).

Topics (names and frames from the ``bag`` configuration section, REP 105 defaults):
- ``/scan`` sensor_msgs/LaserScan in the laser frame: the description's fan (``angle_min``,
  ``angle_increment``, ``angle_max``), ``range_min`` / ``range_max``, ``scan_time`` = the period,
  ``time_increment`` = 0 for the ideal laser (it casts every beam at the scan's instant: a
  non-zero per-beam time would make a de-skewing consumer move beams that were not taken apart in
  time); a swept laser (``laser_effects.sweep``) gives its own, and the header's stamp is then its
  first beam's instant, as ROS drivers stamp a scan (the odometry and tf stay at the scan's end);
  ranges float32 as REP 117 (+inf no return, -inf closer than range_min, NaN invalid), exactly the
  run's own (scans.npz's) values.
- ``/odom`` nav_msgs/Odometry (odom -> base): the wheel odometry at each scan; the twist is the
  odometry's motion over the last period in the base frame (what a diff-drive controller
  publishes), a replay's the log's own. duckiesim's odometry has no covariance of its own: the
  diagonals are ``odom_pose_covariance_diagonal`` / ``odom_twist_covariance_diagonal`` (ros2_controllers'
  diff_drive_controller example values by default), the rest 0.
- ``/tf``: odom -> base at each scan, and map -> odom from the estimate where there is one (as a
  localizer publishes it: map_T_odom = map_T_base(estimate) * inverse(odom_T_base)).
- ``/tf_static`` (transient local): base -> laser, the description's 3D extrinsic.
- ``/map`` nav_msgs/OccupancyGrid (transient local): the map the localizer uses (none for
  ``--localizer none``; a mapping run: the map it built, written once at the end), map_server values (0 free, 100 occupied, -1
  unknown, 1..99 of a scale map kept), row 0 at the origin, as nav_msgs wants.
- ``/ground_truth`` and ``/estimate`` geometry_msgs/PoseWithCovarianceStamped in the map frame:
  the true pose (covariance 0) and the localizer's estimate, its 3x3 (x, y, yaw) covariance at
  rows/columns 0, 1, 5 of the 6x6 (z, roll, pitch: 0, the motion is planar). A replay's
  ``/ground_truth`` is its reference where one covers the scan; a mapping run's ``/estimate`` is
  the front end's pose at each scan the grid takes (every ``mapping.scan_stride``-th), covariance
  0 (the front end states none).
- ``/clock`` rosgraph_msgs/Clock at each scan.

Stamps: simulated seconds as ROS time (a replay: the log's own stamps), the same in each header
and as the bag's record time. Static messages are stamped at the start (0 s simulated).

Written whole: into a hidden folder beside DIR, renamed to DIR when the writer has closed (an
interrupted run closes it too: every message up to the interruption); a bag path that exists is
refused, never overwritten (``--overwrite`` concerns ``--out`` only).
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from duckiesim import se2
from duckiesim.errors import ConfigError

# ros2_controllers' diff_drive_controller example (diffbot) covariance diagonals: x y z roll pitch yaw
ODOM_POSE_COVARIANCE_DIAGONAL = (0.001, 0.001, 0.001, 0.001, 0.001, 0.01)
ODOM_TWIST_COVARIANCE_DIAGONAL = (0.001, 0.001, 0.001, 0.001, 0.001, 0.01)
PLANAR = (0, 1, 5)  # x, y, yaw in a 6x6 pose covariance (x y z roll pitch yaw)


@dataclass(frozen=True)
class BagConfig:
    """``bag:`` in config.yaml: topic and frame names of ``--bag`` (REP 105 frames)."""

    map_frame: str = "map"
    odom_frame: str = "odom"
    base_frame: str = "base_link"
    laser_frame: str | None = None  # None: the laser's link in the robot description (a replay: "laser")
    scan_topic: str = "/scan"
    odom_topic: str = "/odom"
    tf_topic: str = "/tf"
    tf_static_topic: str = "/tf_static"
    map_topic: str = "/map"
    ground_truth_topic: str = "/ground_truth"
    estimate_topic: str = "/estimate"
    clock_topic: str = "/clock"
    odom_pose_covariance_diagonal: tuple[float, float, float, float, float, float] = ODOM_POSE_COVARIANCE_DIAGONAL
    odom_twist_covariance_diagonal: tuple[float, float, float, float, float, float] = ODOM_TWIST_COVARIANCE_DIAGONAL

    def __post_init__(self):
        frames = [self.map_frame, self.odom_frame, self.base_frame] + ([self.laser_frame] if self.laser_frame else [])
        for name in ("map_frame", "odom_frame", "base_frame", "laser_frame"):
            value = getattr(self, name)
            if value is None and name == "laser_frame":
                continue
            if not value.strip() or value != value.strip() or value.startswith("/"):
                raise ConfigError(f"bag.{name} must be a frame name (no spaces, no leading '/'), not {value!r}")
        if len(set(frames)) != len(frames):
            raise ConfigError(f"bag: the frames must differ, not {', '.join(frames)}")
        topics = [getattr(self, name) for name in self.topic_fields()]
        for name in self.topic_fields():
            value = getattr(self, name)
            if not value.startswith("/") or len(value) < 2 or any(c.isspace() for c in value):
                raise ConfigError(f"bag.{name} must be a topic name starting with '/', not {value!r}")
        if len(set(topics)) != len(topics):
            raise ConfigError("bag: two topics have the same name")
        for name in ("odom_pose_covariance_diagonal", "odom_twist_covariance_diagonal"):
            if not all(math.isfinite(v) and v >= 0 for v in getattr(self, name)):
                raise ConfigError(f"bag.{name} must be six variances >= 0, not {list(getattr(self, name))}")

    @classmethod
    def topic_fields(cls) -> tuple[str, ...]:
        return ("scan_topic", "odom_topic", "tf_topic", "tf_static_topic", "map_topic", "ground_truth_topic",
                "estimate_topic", "clock_topic")


def check_bag_path(path, option: str = "--bag") -> Path:
    """A new bag folder: absent (a bag is never overwritten), in a folder that exists or can be made."""
    from duckiesim.paths import check_out_dir

    if not str(path).strip():
        raise ConfigError(f"{option}: empty path")
    target = Path(os.path.abspath(path))
    if target.suffix == ".bag":
        raise ConfigError(f"{option} {target}: a ROS 2 bag is a folder, and one named *.bag is taken for a ROS 1 "
                          "bag file by readers (rosbags, duckiesim replay): name it without .bag")
    if target.exists() or target.is_symlink():
        raise ConfigError(f"{option} {target}: exists already; a bag is never overwritten: remove it or name another")
    try:
        check_out_dir(target.parent, option)
    except ConfigError as error:
        where = str(error)[len(option):].strip()  # "PARENT: why"
        raise ConfigError(f"{option} {target}: cannot be written: {where}") from None
    return target


@dataclass(frozen=True)
class LaserFields:
    """What a LaserScan message says of the laser (all but the ranges)."""

    angle_min: float
    angle_increment: float
    beams: int
    range_min: float
    range_max: float
    period: float
    time_increment: float = 0.0  # s between beams (a swept laser's)
    first_beam_s: float = 0.0  # the first beam's instant relative to the scan's stamp (<= 0)

    @classmethod
    def of_robot(cls, robot, beam_times=None) -> "LaserFields":
        laser = robot.laser
        return cls(laser.angle_min, laser.angle_increment, laser.samples, laser.range_min, laser.range_max,
                   laser.period, *_timing(beam_times))

    @classmethod
    def of_sensor(cls, sensor) -> "LaserFields":
        """A log's SensorDescription (its beam angles in the planar laser frame, evenly spaced)."""
        angles = np.asarray(sensor.angles, dtype=float)
        increment = float(angles[1] - angles[0]) if len(angles) > 1 else 0.0
        return cls(float(angles[0]), increment, len(angles), float(sensor.range_min), float(sensor.range_max),
                   float(sensor.period), *_timing(sensor.beam_times))


def _timing(beam_times) -> tuple[float, float]:
    """(time_increment, first beam's offset) of evenly timed beams (zeros: an instant scan)."""
    if beam_times is None or len(beam_times) < 2:
        return 0.0, 0.0
    return float(beam_times[1] - beam_times[0]), float(beam_times[0])


def ros_time_ns(stamp: float) -> int:
    """Seconds as integer nanoseconds (the one rounding of a stamp)."""
    return int(round(float(stamp) * 1e9))


def _rotation_quaternion(rotation: np.ndarray) -> tuple[float, float, float, float]:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(rotation, dtype=float)).as_quat()
    return float(x), float(y), float(z), float(w)


def planar_matrix4(pose) -> np.ndarray:
    return se2.to_matrix4(np.asarray(pose, dtype=float))


class BagRecorder:
    """Streams one run's messages into a ROS 2 bag (see the module docstring). ``record`` after
    each scan, ``write_map`` where the map becomes known, ``close`` at the end (``abort`` on a
    fault: nothing is left)."""

    def __init__(self, path, config: BagConfig, laser: LaserFields, base_T_laser_3d: np.ndarray,
                 laser_frame: str, grid=None, start_stamp: float = 0.0):
        from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(os.path.abspath(path))
        self.config, self.laser = config, laser
        self.laser_frame = config.laser_frame or laser_frame
        if self.laser_frame in (config.map_frame, config.odom_frame, config.base_frame):
            raise ConfigError(f"bag: the laser frame {self.laser_frame!r} is also the map, odom or base frame; "
                              "name another with bag.laser_frame")
        check_bag_path(self.path)
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self.types = self.typestore.types
        self._parent = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.partial-", dir=self.path.parent))
        infinite = QosTime(2147483647, 4294967295)
        latched = Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL, infinite,
                      infinite, QosLiveliness.AUTOMATIC, infinite, False)
        volatile = Qos(QosHistory.KEEP_LAST, 10, QosReliability.RELIABLE, QosDurability.VOLATILE, infinite,
                       infinite, QosLiveliness.AUTOMATIC, infinite, False)
        self._writer = Writer(self._parent / self.path.name, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._connections = {}
        for field_name, msgtype, qos in (
                ("clock_topic", "rosgraph_msgs/msg/Clock", volatile),
                ("tf_static_topic", "tf2_msgs/msg/TFMessage", latched),
                ("map_topic", "nav_msgs/msg/OccupancyGrid", latched),
                ("scan_topic", "sensor_msgs/msg/LaserScan", volatile),
                ("odom_topic", "nav_msgs/msg/Odometry", volatile),
                ("tf_topic", "tf2_msgs/msg/TFMessage", volatile),
                ("ground_truth_topic", "geometry_msgs/msg/PoseWithCovarianceStamped", volatile),
                ("estimate_topic", "geometry_msgs/msg/PoseWithCovarianceStamped", volatile)):
            self._connections[field_name] = self._writer.add_connection(
                getattr(config, field_name), msgtype, typestore=self.typestore, offered_qos_profiles=[qos])
        self._previous = None  # (stamp, odom_T_base) of the last scan, for the odometry's twist
        self._start_stamp = float(start_stamp)
        self._closed = False
        self.messages = 0
        self._odom_covariance = (np.diag(config.odom_pose_covariance_diagonal).ravel(),
                                 np.diag(config.odom_twist_covariance_diagonal).ravel())
        start_ns = ros_time_ns(start_stamp)
        self._write("tf_static_topic", start_ns, self._tf_message([
            self._transform(start_ns, config.base_frame, self.laser_frame, base_T_laser_3d)]))
        if grid is not None:
            self.write_map(grid, start_stamp)

    # -- messages
    def _time(self, ns: int):
        return self.types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    def _header(self, ns: int, frame: str):
        return self.types["std_msgs/msg/Header"](stamp=self._time(ns), frame_id=frame)

    def _pose(self, matrix4: np.ndarray):
        types = self.types
        x, y, z, w = _rotation_quaternion(matrix4[:3, :3])
        return types["geometry_msgs/msg/Pose"](
            position=types["geometry_msgs/msg/Point"](x=float(matrix4[0, 3]), y=float(matrix4[1, 3]),
                                                       z=float(matrix4[2, 3])),
            orientation=types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))

    def _planar_pose(self, pose):
        types = self.types
        x, y, yaw = (float(v) for v in pose)
        qx, qy, qz, qw = (float(v) for v in se2.yaw_to_quaternion(yaw))
        return types["geometry_msgs/msg/Pose"](position=types["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                                               orientation=types["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz,
                                                                                                w=qw))

    def _transform(self, ns: int, parent: str, child: str, matrix4: np.ndarray):
        types = self.types
        pose = self._pose(matrix4)
        return types["geometry_msgs/msg/TransformStamped"](
            header=self._header(ns, parent), child_frame_id=child,
            transform=types["geometry_msgs/msg/Transform"](
                translation=types["geometry_msgs/msg/Vector3"](x=pose.position.x, y=pose.position.y,
                                                               z=pose.position.z),
                rotation=pose.orientation))

    def _planar_transform(self, ns: int, parent: str, child: str, pose):
        types = self.types
        planar = self._planar_pose(pose)
        return types["geometry_msgs/msg/TransformStamped"](
            header=self._header(ns, parent), child_frame_id=child,
            transform=types["geometry_msgs/msg/Transform"](
                translation=types["geometry_msgs/msg/Vector3"](x=planar.position.x, y=planar.position.y, z=0.0),
                rotation=planar.orientation))

    def _tf_message(self, transforms):
        return self.types["tf2_msgs/msg/TFMessage"](transforms=transforms)

    def _pose_with_covariance(self, ns: int, pose, covariance3=None):
        types = self.types
        covariance = np.zeros((6, 6))
        if covariance3 is not None:
            covariance[np.ix_(PLANAR, PLANAR)] = np.asarray(covariance3, dtype=float)
        return types["geometry_msgs/msg/PoseWithCovarianceStamped"](
            header=self._header(ns, self.config.map_frame),
            pose=types["geometry_msgs/msg/PoseWithCovariance"](pose=self._planar_pose(pose),
                                                               covariance=covariance.ravel()))

    def _write(self, field_name: str, ns: int, message) -> None:
        connection = self._connections[field_name]
        self._writer.write(connection, ns, self.typestore.serialize_cdr(message, connection.msgtype))
        self.messages += 1

    # -- what a run calls
    def write_map(self, grid, stamp: float) -> None:
        """The occupancy grid (a maps.OccupancyGrid) on the map topic."""
        types, ns = self.types, ros_time_ns(stamp)
        info = types["nav_msgs/msg/MapMetaData"](
            map_load_time=self._time(ns), resolution=float(grid.resolution), width=int(grid.width),
            height=int(grid.height), origin=self._planar_pose(grid.origin))
        data = np.ascontiguousarray(grid.occupancy, dtype=np.int8).ravel()  # row-major, row 0 at the origin
        self._write("map_topic", ns, types["nav_msgs/msg/OccupancyGrid"](
            header=self._header(ns, self.config.map_frame), info=info, data=data))

    def record(self, stamp: float, ranges, odom_T_base, map_T_base=None, estimate=None, covariance=None,
               twist=None) -> None:
        """One scan's messages. ``map_T_base``: the true pose (None or NaN: unknown);
        ``estimate``/``covariance``: the localizer's; ``twist`` (v, w): the odometry's velocity
        (None: its motion since the previous scan over the time between)."""
        config, types, laser = self.config, self.types, self.laser
        ns = ros_time_ns(stamp)
        odom_T_base = np.asarray(odom_T_base, dtype=float)
        if twist is None:
            previous_stamp, previous = self._previous if self._previous is not None else (self._start_stamp,
                                                                                          np.zeros(3))
            dt = float(stamp) - previous_stamp
            motion = se2.between(previous, odom_T_base)
            twist = (motion[0] / dt, motion[2] / dt) if dt > 0 else (0.0, 0.0)
        self._previous = (float(stamp), odom_T_base)
        self._write("clock_topic", ns, types["rosgraph_msgs/msg/Clock"](clock=self._time(ns)))
        ranges = np.asarray(ranges, dtype=np.float32)
        self._write("scan_topic", ns, types["sensor_msgs/msg/LaserScan"](
            header=self._header(ros_time_ns(stamp + laser.first_beam_s), self.laser_frame),
            angle_min=laser.angle_min, angle_max=laser.angle_min + laser.angle_increment * (laser.beams - 1),
            angle_increment=laser.angle_increment, time_increment=laser.time_increment, scan_time=laser.period,
            range_min=laser.range_min, range_max=laser.range_max, ranges=ranges,
            intensities=np.zeros(0, dtype=np.float32)))
        vector = types["geometry_msgs/msg/Vector3"]
        pose_covariance, twist_covariance = self._odom_covariance
        self._write("odom_topic", ns, types["nav_msgs/msg/Odometry"](
            header=self._header(ns, config.odom_frame), child_frame_id=config.base_frame,
            pose=types["geometry_msgs/msg/PoseWithCovariance"](pose=self._planar_pose(odom_T_base),
                                                               covariance=pose_covariance),
            twist=types["geometry_msgs/msg/TwistWithCovariance"](
                twist=types["geometry_msgs/msg/Twist"](linear=vector(x=float(twist[0]), y=0.0, z=0.0),
                                                       angular=vector(x=0.0, y=0.0, z=float(twist[1]))),
                covariance=twist_covariance)))
        transforms = [self._planar_transform(ns, config.odom_frame, config.base_frame, odom_T_base)]
        if estimate is not None:
            map_T_odom = se2.compose(np.asarray(estimate, dtype=float), se2.inverse(odom_T_base))
            transforms.append(self._planar_transform(ns, config.map_frame, config.odom_frame, map_T_odom))
        self._write("tf_topic", ns, self._tf_message(transforms))
        if map_T_base is not None and np.isfinite(np.asarray(map_T_base, dtype=float)).all():
            self._write("ground_truth_topic", ns, self._pose_with_covariance(ns, map_T_base))
        if estimate is not None:
            self._write("estimate_topic", ns, self._pose_with_covariance(ns, estimate, covariance))

    def close(self) -> Path:
        """Finish the bag (index, metadata.yaml) and move it to its path, whole."""
        if self._closed:
            return self.path
        self._closed = True
        self._writer.close()
        if self.path.exists() or self.path.is_symlink():
            raise ConfigError(f"--bag {self.path}: appeared while the run went on; the bag is left in {self._parent}")
        os.rename(self._parent / self.path.name, self.path)
        os.rmdir(self._parent)
        return self.path

    def abort(self) -> None:
        """A fault: the partial bag is removed."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.abort()
        finally:
            shutil.rmtree(self._parent, ignore_errors=True)

    # -- a run's scans
    def on_step(self, index: int, frame, estimate) -> None:
        """``runner.execute``'s per-scan callback: a simulated scan and its estimate."""
        self.record(frame.stamp, frame.ranges, frame.odom_T_base, frame.map_T_base,
                    None if estimate is None else estimate.map_T_base,
                    None if estimate is None else estimate.covariance)


def recorder_for_run(path, setup) -> BagRecorder:
    """The recorder of a simulated run (runner.Setup): its laser, extrinsic and localization map."""
    robot = setup.robot
    grid = setup.localization_map.grid if setup.localization_map is not None else None
    return BagRecorder(path, setup.config.bag, LaserFields.of_robot(robot, setup.sensor.beam_times),
                       robot.base_T_laser_3d, robot.laser.link,
                       grid, start_stamp=0.0)


def recorder_for_replay(path, setup) -> BagRecorder:
    """The recorder of a replay (replay.ReplaySetup): the log's sensor, planar extrinsic, the map."""
    sensor = setup.log.sensor
    first = float(setup.log.stamps[setup.indices[0]])
    return BagRecorder(path, setup.config.bag, LaserFields.of_sensor(sensor), planar_matrix4(sensor.base_T_laser),
                       "laser", setup.localization_map.grid, start_stamp=first)


def recording(recorder: BagRecorder | None, loop):
    """Run ``loop()`` (a run loop returning (records, interrupted, wall s)) with ``recorder`` fed by
    it: closed whole when the loop returns (an interrupted loop returns too) or is interrupted,
    removed on a fault."""
    if recorder is None:
        return loop()
    try:
        result = loop()
    except KeyboardInterrupt:
        recorder.close()
        raise
    except BaseException:
        recorder.abort()
        raise
    recorder.close()
    return result
