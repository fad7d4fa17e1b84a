"""Robot descriptions: xacro -> URDF -> what duckiesim needs (wheels, laser spec, extrinsics).

Everything comes from the description, never from constants in code: the wheel joints from the
Gazebo diff-drive plugin block (or the two continuous joints), wheel radius and separation from the
URDF geometry, the laser from a Gazebo ``<sensor type="ray">`` (or ``gpu_ray``/``lidar``) block.
"""

from __future__ import annotations

import contextlib
import functools
import io
import logging
import re
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from xml.parsers.expat import ExpatError

import numpy as np

from duckiesim import resources, se2
from duckiesim.errors import RobotDescriptionError
from duckiesim.scan import LaserSpec

logger = logging.getLogger(__name__)

_PACKAGE_URI = re.compile(r"package://([^/\"'\s]+)/")
_RAY_SENSOR_TYPES = ("ray", "gpu_ray", "lidar", "gpu_lidar")


@dataclass(frozen=True)
class RobotDescription:
    """A differential-drive robot with a planar laser, as read from its URDF."""

    name: str
    urdf: str
    root_link: str
    left_wheel_joint: str
    right_wheel_joint: str
    wheel_links: tuple[str, str]
    wheel_radius: float
    wheel_separation: float
    axle_x: float  # the wheel axle's midpoint along the root link's x axis
    laser: LaserSpec
    base_T_laser_3d: np.ndarray = field(repr=False)  # 4x4, laser frame in the root link's frame
    frictionless_links: tuple[str, ...] = ()
    footprint_xy: np.ndarray = field(default=None, repr=False)  # (4, 2) chassis box corners in base
    max_wheel_torque: float = 20.0
    notices: tuple[str, ...] = ()

    @property
    def base_T_laser(self) -> np.ndarray:
        """Planar (x, y, yaw) extrinsic of the laser."""
        return se2.from_matrix(self.base_T_laser_3d)


@contextlib.contextmanager
def _xacro_packages(packages: dict[str, Path]):
    """Resolve ``$(find NAME)`` from a user-given package map instead of ament (no ROS here)."""
    import xacro.substitution_args as substitution_args

    original = substitution_args._eval_find

    def eval_find(package: str) -> str:
        if package not in packages:
            raise RobotDescriptionError(
                f"unknown package '{package}' in $(find {package}); pass --package {package}=DIR"
            )
        return str(packages[package])

    substitution_args._eval_find = eval_find
    try:
        yield
    finally:
        substitution_args._eval_find = original


def expand_xacro(path: Path | str, args: dict[str, str] | None = None,
                 packages: dict[str, Path] | None = None) -> str:
    """Expand a xacro (or plain URDF) file in-process and return the URDF text.

    ``package://NAME/`` URIs in the result are rewritten to file paths with the same package map.
    """
    import xacro

    path = Path(path)
    if not path.is_file():
        raise RobotDescriptionError(f"{path}: robot description not found")
    packages = {**resources.default_packages(), **(packages or {})}
    mappings = {str(k): str(v) for k, v in (args or {}).items()}  # xacro writes into the dict
    xacro.substitution_args_context["filename"] = str(path)
    try:
        with _xacro_packages(packages), warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
            warnings.simplefilter("ignore")
            document = xacro.process_file(str(path), mappings=mappings)
        urdf = document.toprettyxml(indent="  ")
    except RobotDescriptionError:
        raise
    except ExpatError as error:
        raise RobotDescriptionError(f"{path}: XML error: {error}") from None
    except (OSError, xacro.XacroException, Exception) as error:  # xacro raises many kinds
        message = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise RobotDescriptionError(f"{path}: xacro failed: {message}") from None

    def resolve(match: re.Match) -> str:
        package = match.group(1)
        if package not in packages:
            raise RobotDescriptionError(f"{path}: unknown package '{package}' in package://{package}/")
        return str(Path(packages[package]).resolve()) + "/"

    return _PACKAGE_URI.sub(resolve, urdf)


def load_robot(path: Path | str | None = None, args: dict[str, str] | None = None,
               packages: dict[str, Path] | None = None) -> RobotDescription:
    """Expand and read a robot description (default: the shipped mybot)."""
    path = Path(path) if path is not None else resources.default_robot()
    return parse_urdf(expand_xacro(path, args, packages), source=str(path))


def _float(element: ET.Element | None, tag: str, default: float | None, source: str) -> float:
    node = element.find(tag) if element is not None else None
    if node is None or node.text is None:
        if default is None:
            raise RobotDescriptionError(f"{source}: ray sensor lacks <{tag}>")
        return default
    try:
        return float(node.text.strip())
    except ValueError:
        raise RobotDescriptionError(f"{source}: <{tag}> is not a number: {node.text.strip()!r}") from None


def _laser_spec(root: ET.Element, source: str) -> LaserSpec:
    for gazebo in root.findall("gazebo"):
        for sensor in gazebo.findall("sensor"):
            if sensor.get("type") not in _RAY_SENSOR_TYPES:
                continue
            link = gazebo.get("reference")
            if not link:
                raise RobotDescriptionError(f"{source}: ray sensor '{sensor.get('name')}' has no link reference")
            ray = sensor.find("ray")
            if ray is None:
                ray = sensor.find("lidar")
            if ray is None:
                raise RobotDescriptionError(f"{source}: ray sensor on '{link}' has no <ray> block")
            horizontal = ray.find("scan/horizontal")
            range_block = ray.find("range")
            noise = ray.find("noise")
            samples = int(_float(horizontal, "samples", None, source))
            if samples < 1:
                raise RobotDescriptionError(f"{source}: ray sensor on '{link}' has {samples} samples")
            spec = LaserSpec(
                samples=samples,
                angle_min=_float(horizontal, "min_angle", None, source),
                angle_max=_float(horizontal, "max_angle", None, source),
                range_min=_float(range_block, "min", None, source),
                range_max=_float(range_block, "max", None, source),
                range_resolution=_float(range_block, "resolution", 0.0, source),
                noise_mean=_float(noise, "mean", 0.0, source) if noise is not None else 0.0,
                noise_stddev=_float(noise, "stddev", 0.0, source) if noise is not None else 0.0,
                update_rate=_float(sensor, "update_rate", 10.0, source),
                link=link,
            )
            if not (spec.angle_max > spec.angle_min and spec.range_max > spec.range_min >= 0
                    and spec.update_rate > 0 and spec.noise_stddev >= 0):
                raise RobotDescriptionError(f"{source}: ray sensor on '{link}' has inconsistent numbers: {spec}")
            return spec
    raise RobotDescriptionError(f"{source}: no Gazebo ray sensor (<gazebo reference=...><sensor type=\"ray\">)")


def _sensor_pose(root: ET.Element, link: str) -> np.ndarray:
    """4x4 of the sensor's <pose> inside its link (identity when absent)."""
    for gazebo in root.findall("gazebo"):
        if gazebo.get("reference") != link:
            continue
        for sensor in gazebo.findall("sensor"):
            pose = sensor.find("pose")
            if sensor.get("type") in _RAY_SENSOR_TYPES and pose is not None and pose.text:
                x, y, z, roll, pitch, yaw = (float(v) for v in pose.text.split())
                from scipy.spatial.transform import Rotation

                matrix = np.eye(4)
                matrix[:3, :3] = Rotation.from_euler("xyz", [roll, pitch, yaw]).as_matrix()
                matrix[:3, 3] = [x, y, z]
                return matrix
    return np.eye(4)


def _plugin_value(plugin: ET.Element, *tags: str) -> str | None:
    for tag in tags:
        node = plugin.find(tag)
        if node is not None and node.text:
            return node.text.strip()
    return None


def _diff_drive_plugin(root: ET.Element) -> ET.Element | None:
    for gazebo in root.findall("gazebo"):
        for plugin in gazebo.findall("plugin"):
            if "diff_drive" in (plugin.get("filename", "") + plugin.get("name", "")).lower():
                return plugin
    return None


def _wheel_joints(urdf_model, plugin: ET.Element | None, source: str) -> tuple[str, str]:
    joints = urdf_model.joint_map
    continuous = [name for name, joint in joints.items() if joint.type == "continuous"]
    if plugin is not None:
        left = _plugin_value(plugin, "leftJoint", "left_joint")
        right = _plugin_value(plugin, "rightJoint", "right_joint")
        for side, name in (("left", left), ("right", right)):
            if name is None:
                raise RobotDescriptionError(f"{source}: diff-drive plugin names no {side} joint")
            if name not in continuous:
                raise RobotDescriptionError(
                    f"{source}: diff-drive {side} joint '{name}' is not a continuous joint of the URDF"
                )
        return left, right
    if len(continuous) != 2:
        raise RobotDescriptionError(
            f"{source}: needs two continuous wheel joints (or a diff-drive plugin naming them), found {len(continuous)}"
        )
    # Without a plugin: the wheel further along +y (the robot's left) is the left wheel.
    by_y = sorted(continuous, key=lambda name: urdf_model.get_transform(joints[name].child, urdf_model.base_link)[1, 3])
    return by_y[1], by_y[0]


def _wheel_radius(urdf_model, link_name: str, source: str) -> float:
    link = urdf_model.link_map[link_name]
    for element in list(link.collisions) + list(link.visuals):
        geometry = element.geometry
        if geometry.cylinder is not None:
            return float(geometry.cylinder.radius)
        if geometry.sphere is not None:
            return float(geometry.sphere.radius)
    raise RobotDescriptionError(f"{source}: wheel link '{link_name}' has no cylinder or sphere geometry")


def _footprint(urdf_model, root_link: str) -> np.ndarray | None:
    """Corners of the largest box collision (the chassis) in the root frame, for drawing."""
    best, best_area = None, 0.0
    for name, link in urdf_model.link_map.items():
        for collision in link.collisions:
            box = collision.geometry.box
            if box is None:
                continue
            sx, sy = box.size[0], box.size[1]
            if sx * sy <= best_area:
                continue
            origin = collision.origin if collision.origin is not None else np.eye(4)
            root_T_box = urdf_model.get_transform(name, root_link) @ origin
            corners = np.array([[sx, sy], [-sx, sy], [-sx, -sy], [sx, -sy]]) / 2.0
            best = corners @ root_T_box[:2, :2].T + root_T_box[:2, 3]
            best_area = sx * sy
    return best


@functools.lru_cache(maxsize=None)
def _warn_once(source: str, notice: str) -> None:
    """Say a description's disagreement once per process, not once per run of an experiment."""
    logger.warning("%s: %s", source, notice)


def parse_urdf(urdf: str, source: str = "<urdf>") -> RobotDescription:
    """Read a URDF string into a RobotDescription, checking what duckiesim needs."""
    import yourdfpy

    try:
        root = ET.fromstring(urdf)
    except ET.ParseError as error:
        raise RobotDescriptionError(f"{source}: URDF is not valid XML: {error}") from None
    if root.tag != "robot":
        raise RobotDescriptionError(f"{source}: not a URDF (root element <{root.tag}>, expected <robot>)")
    try:
        logging.getLogger("yourdfpy").setLevel(logging.ERROR)
        urdf_model = yourdfpy.URDF.load(io.StringIO(urdf), load_meshes=False, build_collision_scene_graph=False,
                                        build_scene_graph=True)
    except Exception as error:  # yourdfpy raises several kinds on malformed URDF
        raise RobotDescriptionError(f"{source}: URDF could not be read: {error}") from None

    plugin = _diff_drive_plugin(root)
    left, right = _wheel_joints(urdf_model, plugin, source)
    base = urdf_model.base_link
    left_link = urdf_model.joint_map[left].child
    right_link = urdf_model.joint_map[right].child
    radius = _wheel_radius(urdf_model, left_link, source)
    right_radius = _wheel_radius(urdf_model, right_link, source)
    if abs(radius - right_radius) > 1e-9:
        raise RobotDescriptionError(f"{source}: wheels differ in radius ({radius} vs {right_radius})")
    base_T_left = urdf_model.get_transform(left_link, base)
    base_T_right = urdf_model.get_transform(right_link, base)
    separation = float(abs(base_T_left[1, 3] - base_T_right[1, 3]))
    axle_x = float(0.5 * (base_T_left[0, 3] + base_T_right[0, 3]))
    if separation <= 0:
        raise RobotDescriptionError(f"{source}: wheel joints '{left}' and '{right}' are not apart along y")

    notices = []
    torque = 20.0
    if plugin is not None:
        declared_separation = _plugin_value(plugin, "wheelSeparation", "wheel_separation")
        declared_diameter = _plugin_value(plugin, "wheelDiameter", "wheel_diameter")
        declared_torque = _plugin_value(plugin, "torque", "max_wheel_torque")
        if declared_torque is not None:
            torque = float(declared_torque)
        if declared_separation is not None and abs(float(declared_separation) - separation) > 1e-6:
            notices.append(f"diff-drive plugin declares wheelSeparation {float(declared_separation):g} m but the "
                           f"URDF geometry gives {separation:g} m; using the geometry")
        if declared_diameter is not None and abs(float(declared_diameter) - 2 * radius) > 1e-6:
            notices.append(f"diff-drive plugin declares wheelDiameter {float(declared_diameter):g} m but the "
                           f"URDF geometry gives {2 * radius:g} m; using the geometry")

    for notice in notices:
        _warn_once(source, notice)
    laser = _laser_spec(root, source)
    if laser.link not in urdf_model.link_map:
        raise RobotDescriptionError(f"{source}: ray sensor references unknown link '{laser.link}'")
    base_T_laser = urdf_model.get_transform(laser.link, base) @ _sensor_pose(root, laser.link)

    frictionless = []
    for gazebo in root.findall("gazebo"):
        reference = gazebo.get("reference")
        mu1, mu2 = gazebo.find("mu1"), gazebo.find("mu2")
        if reference and mu1 is not None and mu2 is not None and float(mu1.text) == 0 and float(mu2.text) == 0:
            frictionless.append(reference)

    return RobotDescription(
        name=root.get("name", "robot"),
        urdf=urdf,
        root_link=base,
        left_wheel_joint=left,
        right_wheel_joint=right,
        wheel_links=(left_link, right_link),
        wheel_radius=radius,
        wheel_separation=separation,
        axle_x=axle_x,
        laser=laser,
        base_T_laser_3d=base_T_laser,
        frictionless_links=tuple(frictionless),
        footprint_xy=_footprint(urdf_model, base),
        max_wheel_torque=torque,
        notices=tuple(notices),
    )
