"""What duckiesim read from a robot description, in a few lines a user can check at a glance."""

from __future__ import annotations

import math

from duckiesim.config import DEFAULT_RIM_ACCELERATION
from duckiesim.robot import RobotDescription


def summary(robot: RobotDescription) -> str:
    laser = robot.laser
    x, y, z = robot.base_T_laser_3d[:3, 3]
    yaw = math.degrees(robot.base_T_laser[2])
    span = "a full turn" if laser.full_turn else f"{math.degrees(laser.angle_min):.1f}..{math.degrees(laser.angle_max):.1f} deg"
    signs = ["+" if s > 0 else "- (reversed)" for s in robot.wheel_signs]
    torque = f"{robot.max_wheel_torque:g} N m" + ("" if robot.torque_declared else " (none declared: duckiesim's default)")
    if robot.wheel_acceleration is None:
        acceleration = f"{DEFAULT_RIM_ACCELERATION / robot.wheel_radius:.3g} rad/s^2 (none declared: {DEFAULT_RIM_ACCELERATION:g} m/s^2 at the rim)"
    elif math.isinf(robot.wheel_acceleration):
        acceleration = "no limit (the plugin's 0)"
    else:
        acceleration = (f"{robot.wheel_acceleration:.3g} rad/s^2 (the plugin's "
                        f"{robot.wheel_acceleration * robot.wheel_radius:.3g} m/s^2)")
    lines = [
        f"{robot.name} ({robot.source})",
        f"  root link     {robot.root_link} (the robot's 2D pose; the floor at z = {robot.wheel_bottom_z:+.3f} m in it)",
        f"  wheels        left {robot.left_wheel_joint} {signs[0]}, right {robot.right_wheel_joint} {signs[1]}: radius "
        f"{robot.wheel_radius:.4f} m, separation {robot.wheel_separation:.4f} m, axle {robot.axle_x:+.3f} m along x",
        f"  drive         max torque {torque}, wheel acceleration {acceleration}",
        f"  casters       {', '.join(robot.caster_links) or 'none'}"
        + (f"; frictionless: {', '.join(robot.frictionless_links)}" if robot.frictionless_links else ""),
        f"  body          reaches {robot.body_radius_m:.3f} m from the root link in the plane, {robot.swept_radius_m:.3f} m "
        f"turning in place",
        f"  laser         '{laser.name}' on {laser.link}: {laser.samples} beams over {span}, "
        f"{math.degrees(laser.angle_increment):.3f} deg apart, {laser.update_rate:g} Hz, {laser.range_min:g}-{laser.range_max:g} m, "
        f"noise {laser.noise_stddev:g} m (mean {laser.noise_mean:g}), resolution {laser.range_resolution:g} m",
        f"  laser pose    x {x:+.3f} y {y:+.3f} z {z:+.3f} m, yaw {yaw:+.1f} deg in {robot.root_link}",
    ]
    others = [name for name in robot.lasers if name != laser.name]
    if others:
        lines.append(f"  other lasers  {', '.join(others)} (--laser NAME)")
    if robot.notices:
        lines.append("  read as       " + robot.notices[0])
        lines += ["                " + notice for notice in robot.notices[1:]]
    else:
        lines.append("  read as       written (nothing fixed)")
    return "\n".join(lines) + "\n"
