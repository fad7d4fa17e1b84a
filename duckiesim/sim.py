"""The simulation: physics stepping, wheel commands, true pose, encoders and laser scans.

The physics step is the largest step of at most the world's timestep (and at most 2 ms) that
divides the laser period exactly, so scans fall on exact multiples of 1/rate in simulated time.
Wheel targets follow cmd_vel through an acceleration ramp (a step command would spin the wheels).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from duckiesim import se2
from duckiesim.config import SimulationConfig
from duckiesim.drive import DiffDriveGeometry, WheelOdometry
from duckiesim.laser_effects import IDEAL, LaserEffects
from duckiesim.lidar import Lidar
from duckiesim.robot import RobotDescription
from duckiesim.world import World

SERVO_INTEGRAL_LIMIT = 0.2  # the integral's correction, at most this fraction of the speed (+ 1 rad/s)


@dataclass(frozen=True)
class SensorFrame:
    """What the robot has at one laser instant, and the ground truth beside it."""

    stamp: float
    ranges: np.ndarray
    odom_T_base: np.ndarray
    map_T_base: np.ndarray  # ground truth
    map_T_laser: np.ndarray  # ground truth, planar
    touching: str = ""  # ground truth: the obstacle the robot's body touches at this instant ("" none)


class Simulation:
    def __init__(self, world: World, robot: RobotDescription, rng: np.random.Generator,
                 config: SimulationConfig | None = None, laser_effects: LaserEffects = IDEAL, crowd=None,
                 doors=None):
        self.world = world
        self.robot = robot
        self._base_R_laser = np.ascontiguousarray(robot.base_T_laser_3d[:3, :3])
        self._base_t_laser = np.ascontiguousarray(robot.base_T_laser_3d[:3, 3])
        config = config if config is not None else SimulationConfig()
        self.config = config
        self.model = world.model
        period = robot.laser.period
        timestep = min(self.model.opt.timestep, config.max_timestep)
        self.steps_per_scan = max(1, math.ceil(period / timestep - 1e-9))
        self.model.opt.timestep = period / self.steps_per_scan
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)
        self.geometry = DiffDriveGeometry(robot.wheel_radius, robot.wheel_separation, robot.axle_x)
        self.rng = rng  # the run's one generator: sensors, encoders and scripted events draw from it
        self._root_body = world.body_id(robot.root_link)
        self.lidar = Lidar(self.model, robot.laser, rng, laser_effects, self.steps_per_scan, self._root_body,
                           robot.base_T_laser_3d, data=self.data)
        self.odometry = WheelOdometry(self.geometry, config.encoders, rng)
        root_joint = world.joint_id("root")
        self._root_qpos = self.model.jnt_qposadr[root_joint]
        self._root_dof = self.model.jnt_dofadr[root_joint]
        self._wheel_qpos = [self.model.jnt_qposadr[world.joint_id(j)]
                            for j in (robot.left_wheel_joint, robot.right_wheel_joint)]
        self._wheel_signs = np.asarray(robot.wheel_signs, dtype=float)
        from duckiesim.config import DEFAULT_RIM_ACCELERATION

        self.wheel_acceleration = next(a for a in (config.wheel_acceleration, robot.wheel_acceleration,
                                                   DEFAULT_RIM_ACCELERATION / robot.wheel_radius) if a is not None)
        from duckiesim.world import ROBOT_GEOM_GROUP

        self._robot_geom = (self.model.geom_group == ROBOT_GEOM_GROUP).tolist()
        # what the robot may collide with: any geom but its own and the floor
        self._obstacle_geom = ((self.model.geom_group != ROBOT_GEOM_GROUP)
                               & (self.model.geom_type != mujoco.mjtGeom.mjGEOM_PLANE)).tolist()
        self._target = np.zeros(2)  # wheel joint velocities commanded, rad/s
        self._ramped = np.zeros(2)  # ... as the acceleration limit lets them follow
        self._servo_integral = np.zeros(2)
        self._wheel_dof = [self.model.jnt_dofadr[world.joint_id(j)]
                           for j in (robot.left_wheel_joint, robot.right_wheel_joint)]
        self._scan_index = 0
        self.odometry.update(*self.wheel_angles())
        self.crowd = crowd  # crowd.Crowd: people walking (mocap bodies person_K), moved once a scan
        self.doors = doors  # doors.DoorTimetable: sliding doors (mocap bodies door_NAME), moved once a scan
        if doors is not None:
            self._doors = [self._mocap(f"door_{name}") for name in doors.names]
            self.data.mocap_pos[self._doors, :2] = doors.panel_centres()
        if crowd is not None:
            self._people = [self._mocap(f"person_{k}") for k in range(len(crowd.positions))]
            self._place_people(crowd.positions)
        if crowd is not None or doors is not None:
            mujoco.mj_forward(self.model, self.data)
        if self.lidar.scheduled:
            self.lidar.observe(self.data, 0)
        # the physics step within a scan period after which a scan is cast (0: at the period's end)
        self._cast_step = self.lidar.cast_step() if self.lidar.scheduled else 0

    @property
    def time(self) -> float:
        return self._scan_index * self.robot.laser.period

    @property
    def timestep(self) -> float:
        return self.model.opt.timestep

    def set_cmd_vel(self, v: float, w: float) -> None:
        self._target = np.array(self.geometry.wheel_speeds(v, w)) * self._wheel_signs

    def map_T_base(self) -> np.ndarray:
        """True planar pose of the root link (from qpos: no lag after a step)."""
        px, py, _, w, x, y, z = self.data.qpos[self._root_qpos:self._root_qpos + 7].tolist()
        return np.array([px, py, se2.yaw_of_quaternion(x, y, z, w)])

    def base_twist(self) -> tuple[float, float]:
        """True (v, w) of the root link in its own frame."""
        qvel = self.data.qvel[self._root_dof:self._root_dof + 6]
        yaw = self.map_T_base()[2]
        v = math.cos(yaw) * qvel[0] + math.sin(yaw) * qvel[1]
        return v, float(qvel[5])

    def wheel_angles(self) -> tuple[float, float]:
        """(left, right) wheel angles, positive forward (as the encoders count them)."""
        left, right = self._wheel_signs
        return left * float(self.data.qpos[self._wheel_qpos[0]]), right * float(self.data.qpos[self._wheel_qpos[1]])

    def world_T_laser(self) -> np.ndarray:
        """world_T_base @ base_T_laser_3d from the root body's kinematics."""
        rotation = self.data.xmat[self._root_body].reshape(3, 3)
        world_T_laser = np.empty((4, 4))
        np.matmul(rotation, self._base_R_laser, out=world_T_laser[:3, :3])
        world_T_laser[:3, 3] = rotation @ self._base_t_laser
        world_T_laser[:3, 3] += self.data.xpos[self._root_body]
        world_T_laser[3] = (0.0, 0.0, 0.0, 1.0)
        return world_T_laser

    def teleport(self, map_T_base: np.ndarray) -> None:
        """Move the robot (at rest) to a pose; encoders and odometry are not told (kidnapping)."""
        q = self._root_qpos
        x, y, yaw = map_T_base
        self.data.qpos[q:q + 7] = [x, y, self.data.qpos[q + 2], np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        self.data.qvel[self._root_dof:self._root_dof + 6] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def _mocap(self, body: str) -> int:
        return int(self.model.body_mocapid[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, body)])

    def _place_people(self, positions: np.ndarray) -> None:
        self.data.mocap_pos[self._people, :2] = positions
        self.data.mocap_pos[self._people, 2] = 0.0

    def _step(self, count: int) -> None:
        """``count`` physics steps, the wheel targets ramping one step at a time while they change."""
        ctrl, remaining = self.data.ctrl, count
        (left, right), (left_target, right_target) = self._ramped.tolist(), self._target.tolist()
        if left != left_target or right != right_target:  # (floats, not arrays: this runs every step of a ramp)
            max_change = self.wheel_acceleration * self.timestep
            left_integral, right_integral = self._servo_integral.tolist()
            while remaining and (left != left_target or right != right_target):
                left += min(max(left_target - left, -max_change), max_change)
                right += min(max(right_target - right, -max_change), max_change)
                ctrl[0], ctrl[1] = left + left_integral, right + right_integral
                mujoco.mj_step(self.model, self.data)
                remaining -= 1
            self._ramped[:] = left, right
        if remaining:
            mujoco.mj_step(self.model, self.data, remaining)  # at the target: no ramp to apply

    def advance_to_next_scan(self) -> SensorFrame:
        """Step the physics one laser period and return the scan and odometry at its end."""
        if self.crowd is not None:
            self._place_people(self.crowd.step(self.robot.laser.period, self.map_T_base()[:2]))
        if self.doors is not None:
            self.doors.step(self.time, self.robot.laser.period, self.map_T_base()[:2])
            self.data.mocap_pos[self._doors, :2] = self.doors.panel_centres()
        ctrl, ramped = self.data.ctrl, self._ramped
        if self._cast_step:  # a swept or late scan is cast from a state within the period
            # (after n steps the kinematics are the state n - 1 steps in: MuJoCo's one-step lag)
            self._step(self._cast_step + 1)
            self.lidar.observe(self.data, self._scan_index * self.steps_per_scan + self._cast_step)
            self._step(self.steps_per_scan - self._cast_step - 1)
        else:
            self._step(self.steps_per_scan)
        # The servos' integral action, once a scan: a load (the yaw moment of a centre of mass off
        # the axle, which a free-swivelling caster cannot take) costs a velocity servo a steady
        # error of load / kv; a motor controller's integrator removes it, as this does.
        qvel, integral = self.data.qvel, self._servo_integral
        for side, (speed, dof) in enumerate(zip(ramped.tolist(), self._wheel_dof)):  # two floats: no arrays
            limit = SERVO_INTEGRAL_LIMIT * (abs(speed) + 1.0)
            integral[side] = min(max(float(integral[side]) + (speed - float(qvel[dof])), -limit), limit)
            ctrl[side] = speed + integral[side]
        self._scan_index += 1
        mujoco.mj_kinematics(self.model, self.data)  # xpos/xmat lag qpos by one step otherwise
        world_T_laser = self.world_T_laser()
        if self.lidar.scheduled:
            if self._cast_step == 0:
                self.lidar.observe(self.data, self._scan_index * self.steps_per_scan)
            ranges = self.lidar.deliver(self._scan_index)
        else:
            ranges = self.lidar.scan(self.data, world_T_laser)
        odom_T_base = self.odometry.update(*self.wheel_angles(), dt=self.robot.laser.period)
        map_T_laser = se2.from_matrix(world_T_laser)
        return SensorFrame(self.time, ranges, odom_T_base, self.map_T_base(), map_T_laser, self.touching())

    def touching(self) -> str:
        """The name of an obstacle (any world geom but the floor) a part of the robot touches now, or
        "" (MuJoCo's contacts: ground truth of a collision)."""
        count = self.data.ncon
        if not count:
            return ""
        robot, obstacle = self._robot_geom, self._obstacle_geom
        for first, second in self.data.contact.geom[:count].tolist():  # a few contacts: ints, not arrays
            other = second if robot[first] and obstacle[second] else first if robot[second] and obstacle[first] else -1
            if other >= 0:
                return mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, other) or f"geom {other}"
        return ""
