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
import math
import re
import signal
import threading
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from xml.parsers.expat import ExpatError

import numpy as np

from duckiesim import limits, resources, se2
from duckiesim.errors import RobotDescriptionError
from duckiesim.scan import LaserSpec

logger = logging.getLogger(__name__)

DEFAULT_WHEEL_TORQUE = 20.0  # N m, when the plugin declares none (Gazebo Sim's drives by velocity)
DEFAULT_LASER_RATE_HZ = 10.0  # a ray sensor without <update_rate>
WHEEL_AXIS_COS = math.cos(math.radians(10.0))  # a drive wheel's axis is within 10 degrees of the robot's y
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
    notices: tuple[str, ...] = ()  # what was read differently from the text, and why (said once as warnings)
    source: str = ""  # the file it was read from, for messages
    wheel_signs: tuple[float, float] = (1.0, 1.0)  # joint rotation sign that rolls each wheel forward
    wheel_acceleration: float | None = None  # rad/s^2 the diff-drive plugin allows (inf: no limit; None: silent)
    torque_declared: bool = False
    mujoco_urdf: str = ""  # the URDF as MuJoCo takes it (see urdf_physics)
    wheel_bottom_z: float = 0.0  # the floor's height in the root link's frame (where the wheels touch it)
    lasers: tuple[str, ...] = ()  # every ray sensor's name
    caster_links: tuple[str, ...] = ()  # links other than the wheels that touch the floor
    outline_xy: np.ndarray = field(default=None, repr=False)  # (K, 2) the collision geometry's outline in the plane

    @property
    def body_radius_m(self) -> float:
        """How far the collision geometry reaches from the root link, in the plane."""
        return float(np.hypot(*self.outline_xy.T).max()) if self.outline_xy is not None and len(self.outline_xy) else 0.0

    @property
    def swept_radius_m(self) -> float:
        """The radius around the root link that the body stays within while it drives and turns in
        place (about the axle's midpoint, which need not be the root link)."""
        if self.outline_xy is None or not len(self.outline_xy):
            return 0.0
        about_axle = float(np.hypot(self.outline_xy[:, 0] - self.axle_x, self.outline_xy[:, 1]).max())
        return max(self.body_radius_m, abs(self.axle_x) + about_axle)

    @property
    def base_T_laser(self) -> np.ndarray:
        """Planar (x, y, yaw) extrinsic of the laser."""
        return se2.from_matrix(self.base_T_laser_3d)

    @property
    def laser_mirrored(self) -> bool:
        """Mounted upside down: its beams sweep clockwise seen from above."""
        return bool(self.base_T_laser_3d[2, 2] < 0)

    @property
    def beam_angles(self) -> np.ndarray:
        """The beams' angles in the planar laser frame (``base_T_laser``): the spec's, negated for a
        laser mounted upside down."""
        return -self.laser.angles if self.laser_mirrored else self.laser.angles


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


@contextlib.contextmanager
def _xacro_arguments(seen: set):
    """Record the xacro arguments a description declares (<xacro:arg>) or reads ($(arg NAME)),
    so that one it never heard of (a typo: ``--arg sample=100``) is an error, not ignored."""
    import xacro
    import xacro.substitution_args as substitution_args

    check_attrs, eval_arg = xacro.check_attrs, substitution_args._eval_arg

    def recording_check_attrs(tag, required, optional):
        result = check_attrs(tag, required, optional)
        if getattr(tag, "tagName", None) == "xacro:arg" and result:
            seen.add(result[0])
        return result

    def recording_eval_arg(name, args):
        seen.add(name)
        return eval_arg(name, args)

    xacro.check_attrs, substitution_args._eval_arg = recording_check_attrs, recording_eval_arg
    try:
        yield
    finally:
        xacro.check_attrs, substitution_args._eval_arg = check_attrs, eval_arg


def expand_xacro(path: Path | str, args: dict[str, str] | None = None,
                 packages: dict[str, Path] | None = None) -> str:
    """Expand a xacro (or plain URDF) file in-process and return the URDF text.

    ``package://NAME/`` URIs in the result are rewritten to file paths with the same package map.
    """
    import xacro

    path = Path(path)
    if not str(path).strip():
        raise RobotDescriptionError("robot: empty file name")
    from duckiesim.yamlio import read_text

    read_text(path, RobotDescriptionError, "robot description", limits.MAX_XML_BYTES)  # size, UTF-8, not binary
    for name, folder in (packages or {}).items():
        if not Path(folder).is_dir():
            raise RobotDescriptionError(f"package '{name}': folder {folder} not found (--package {name}=DIR)")
    # Absolute: xacro resolves an include's relative path against the including file's folder.
    packages = {**resources.default_packages(), **{name: Path(folder).resolve() for name, folder in (packages or {}).items()}}
    mappings = {str(k): str(v) for k, v in (args or {}).items()}  # xacro writes into the dict
    given, known_args, legacy = set(mappings), set(), set()
    xacro.substitution_args_context["filename"] = str(path)
    try:
        with _xacro_packages(packages), warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()), \
                _deadline(limits.XACRO_SECONDS), _xacro_arguments(known_args), _legacy_xacro(legacy):
            warnings.simplefilter("ignore")
            document = xacro.process_file(str(path), mappings=mappings)
            urdf = document.toprettyxml(indent="  ")
    except RobotDescriptionError:
        raise
    except _Overtime:
        raise RobotDescriptionError(f"{path}: xacro still expanding after {limits.XACRO_SECONDS:g} s "
                                    f"(macros that multiply without end?)") from None
    except ExpatError as error:
        raise RobotDescriptionError(f"{path}: XML error: {error}") from None
    except RecursionError:
        raise RobotDescriptionError(f"{path}: xacro failed: includes or macros recurse without end") from None
    except MemoryError:
        raise RobotDescriptionError(f"{path}: xacro failed: out of memory (macros that multiply without end?)") \
            from None
    except (OSError, xacro.XacroException, Exception) as error:  # xacro raises many kinds
        cause = error
        while cause is not None and not isinstance(cause, RobotDescriptionError):
            cause = cause.__cause__ or cause.__context__  # ours, wrapped by xacro (an unknown $(find))
        if cause is not None:
            raise RobotDescriptionError(f"{path}: {cause}") from None
        text = " ".join(str(error).split())
        if "RecursionError" in text or "maximum recursion depth" in text:
            message = "includes or macros recurse without end"
        else:
            message = text[:300] if text else type(error).__name__
        raise RobotDescriptionError(f"{path}: xacro failed: {message}") from None
    if len(urdf) > limits.MAX_XML_BYTES:
        raise RobotDescriptionError(f"{path}: expands to more than {limits.MAX_XML_BYTES // 2**20} MB of URDF")
    if legacy:
        _warn_once(str(path), f"pre-Noetic xacro ({', '.join(sorted(legacy))} without the xacro: prefix) read as the "
                              f"xacro of its day did; xacro 2 and ROS 2 need <xacro:...>")
    unknown = sorted(given - known_args)
    if unknown:
        declared = f"it has: {', '.join(sorted(known_args))}" if known_args else "it has none"
        raise RobotDescriptionError(f"{path}: no xacro argument '{unknown[0]}' ({declared})")

    def resolve(match: re.Match) -> str:
        package = match.group(1)
        if package not in packages:  # kept: a visual's mesh is never read; a collision's says so (urdf_physics)
            return match.group(0)
        return str(Path(packages[package]).resolve()) + "/"

    return _PACKAGE_URI.sub(resolve, urdf)


LEGACY_XACRO_TAGS = ("macro", "property", "include", "arg", "insert_block", "if", "unless")


@contextlib.contextmanager
def _legacy_xacro(used: set):
    """Read pre-Noetic xacro as the xacro of its day did: the tags above without their ``xacro:``
    prefix, and macros called by their bare name (xacro 2 takes both for plain XML, and a macro's
    parameters then are undefined names). What was read so goes into ``used``."""
    import xacro

    parse, handle_macro_call = xacro.parse, xacro.handle_macro_call

    def legacy_parse(inp, filename=None):
        document = parse(inp, filename)
        for tag in LEGACY_XACRO_TAGS:
            for element in list(document.getElementsByTagName(tag)):
                element.tagName = element.nodeName = "xacro:" + tag
                used.add(f"<{tag}>")
        return document

    def legacy_macro_call(node, macros, symbols):
        if not node.tagName.startswith("xacro:") and node.tagName in macros:
            used.add("bare macro calls")
            node.tagName = node.nodeName = "xacro:" + node.tagName
        return handle_macro_call(node, macros, symbols)

    xacro.parse, xacro.handle_macro_call = legacy_parse, legacy_macro_call
    try:
        yield
    finally:
        xacro.parse, xacro.handle_macro_call = parse, handle_macro_call


class _Overtime(BaseException):  # not an Exception: xacro must not swallow it
    pass


@contextlib.contextmanager
def _deadline(seconds: float):
    """Raise _Overtime in this (main) thread after ``seconds`` of wall time: xacro is pure Python,
    so a runaway expansion is stopped between two bytecodes. Elsewhere than the main thread (or
    with a timer already set): no deadline."""
    if threading.current_thread() is not threading.main_thread() or signal.getitimer(signal.ITIMER_REAL)[0] > 0:
        yield
        return

    def expire(signum, frame):
        raise _Overtime()

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def load_robot(path: Path | str | None = None, args: dict[str, str] | None = None,
               packages: dict[str, Path] | None = None, laser: str | None = None) -> RobotDescription:
    """Expand and read a robot description (default: the shipped mybot)."""
    path = Path(path) if path is not None else resources.default_robot()
    return parse_urdf(expand_xacro(path, args, packages), source=str(path), laser=laser)


def _text_number(text: str | None, what: str, source: str) -> float:
    """A finite number from an element's text or an attribute, or an error naming ``what``."""
    try:
        value = float((text or "").strip())
    except ValueError:
        raise RobotDescriptionError(f"{source}: {what} is not a number: {(text or '').strip()[:60]!r}") from None
    if not math.isfinite(value):
        raise RobotDescriptionError(f"{source}: {what} must be finite, not {(text or '').strip()!r}")
    return value


def _float(element: ET.Element | None, tag: str, default: float | None, source: str, where: str = "ray sensor") -> float:
    node = element.find(tag) if element is not None else None
    if node is None or node.text is None or not node.text.strip():
        if default is None:
            raise RobotDescriptionError(f"{source}: {where} lacks <{tag}>")
        return default
    return _text_number(node.text, f"{where}: <{tag}>", source)


def _in_range(value: float, low: float, high: float, what: str, source: str, hint: str = "") -> None:
    if not low <= value <= high:
        raise RobotDescriptionError(f"{source}: {what} {value:g} must be in [{low:g}, {high:g}]{hint}")


FULL_TURN_SLACK_RAD = 1e-3  # a fan written 0 .. 6.28319 (2 pi rounded up) is a full turn, not an error


@dataclass(frozen=True)
class _RaySensor:
    name: str
    link: str
    element: ET.Element


def _ray_sensors(root: ET.Element, source: str) -> list[_RaySensor]:
    """Every planar ray sensor of every Gazebo generation: ``<sensor type="ray|gpu_ray|lidar|gpu_lidar">``
    inside ``<gazebo reference="LINK">``."""
    sensors = []
    for gazebo in root.findall("gazebo"):
        for sensor in gazebo.findall("sensor"):
            if sensor.get("type") not in _RAY_SENSOR_TYPES:
                continue
            link = gazebo.get("reference")
            if not link:
                raise RobotDescriptionError(f"{source}: ray sensor '{sensor.get('name')}' has no link reference "
                                            f"(<gazebo reference=\"LINK\">)")
            sensors.append(_RaySensor(sensor.get("name") or link, link, sensor))
    return sensors


def _choose_laser(sensors: list[_RaySensor], laser: str | None, source: str) -> tuple[_RaySensor, list[str]]:
    """The sensor named ``laser`` (its name or its link's), or the first one with a notice when a
    robot has several and none was asked for."""
    names = [f"{s.name} (on {s.link})" for s in sensors]
    if not sensors:
        raise RobotDescriptionError(f"{source}: no Gazebo ray sensor (<gazebo reference=...><sensor type=\"ray\">)")
    if laser is not None:
        chosen = [s for s in sensors if laser in (s.name, s.link)]
        if not chosen:
            raise RobotDescriptionError(f"{source}: no laser named '{laser}' (--laser); it has: {', '.join(names)}")
        return chosen[0], []
    if len(sensors) > 1:  # the one with the most beams: a planar laser, not a one-beam range finder
        def beams(sensor):
            samples = sensor.element.find("ray/scan/horizontal/samples")
            if samples is None:
                samples = sensor.element.find("lidar/scan/horizontal/samples")
            try:
                return float(samples.text)
            except (AttributeError, TypeError, ValueError):
                return 0.0  # its own reading says what is wrong with it, if it is chosen

        chosen = max(sensors, key=beams)
        return chosen, [f"{len(sensors)} lasers ({', '.join(names)}): using '{chosen.name}', the one with the "
                        f"most beams (--laser NAME to choose)"]
    return sensors[0], []


def _laser_spec(sensor: _RaySensor, source: str) -> tuple[LaserSpec, list[str]]:
    link, element = sensor.link, sensor.element
    where = f"ray sensor '{sensor.name}' on '{link}'"
    notices = []
    ray = element.find("ray")
    if ray is None:
        ray = element.find("lidar")  # Gazebo Sim (gz) names the block <lidar>
    if ray is None:
        raise RobotDescriptionError(f"{source}: {where} has no <ray> (or <lidar>) block")
    horizontal = ray.find("scan/horizontal")
    if horizontal is None:
        raise RobotDescriptionError(f"{source}: {where} lacks <scan><horizontal>")
    range_block = ray.find("range")
    noise = ray.find("noise")
    samples_value = _float(horizontal, "samples", None, source, where)
    # Gazebo returns samples x resolution readings (the horizontal <resolution>, 1 by default)
    multiplier = _float(horizontal, "resolution", 1.0, source, where)
    if not 0 < multiplier <= limits.MAX_LASER_SAMPLES:
        raise RobotDescriptionError(f"{source}: {where}: horizontal <resolution> {multiplier:g} must be positive")
    if samples_value != int(samples_value) or not 1 <= samples_value * multiplier <= limits.MAX_LASER_SAMPLES:
        raise RobotDescriptionError(f"{source}: {where}: <samples> must be a whole number in "
                                    f"[1, {limits.MAX_LASER_SAMPLES:,}], not {samples_value:g}")
    samples = max(1, int(round(samples_value * multiplier)))
    if element.find("update_rate") is None or not (element.findtext("update_rate") or "").strip():
        notices.append(f"{where} declares no <update_rate> (Gazebo's 0: every physics step): "
                       f"{DEFAULT_LASER_RATE_HZ:g} Hz assumed")
    vertical = ray.find("scan/vertical")
    if vertical is not None and _float(vertical, "samples", 1.0, source, where) > 1:
        notices.append(f"{where} is a 3D lidar (vertical samples > 1): duckiesim casts its horizontal plane only")
    if noise is not None and (noise.findtext("type") or noise.get("type") or "gaussian").strip() not in (
            "gaussian", "gaussian_quantized", "none"):
        notices.append(f"{where}: noise type {(noise.findtext('type') or noise.get('type')).strip()!r} "
                       f"simulated as gaussian")
    spec = LaserSpec(
        samples=samples,
        angle_min=_float(horizontal, "min_angle", None, source, where),
        angle_max=_float(horizontal, "max_angle", None, source, where),
        range_min=_float(range_block, "min", None, source, where),
        range_max=_float(range_block, "max", None, source, where),
        range_resolution=_float(range_block, "resolution", 0.0, source, where),
        noise_mean=_float(noise, "mean", 0.0, source, where) if noise is not None else 0.0,
        noise_stddev=_float(noise, "stddev", 0.0, source, where) if noise is not None else 0.0,
        update_rate=_float(element, "update_rate", DEFAULT_LASER_RATE_HZ, source, where),
        link=link,
        name=sensor.name,
    )
    _in_range(spec.update_rate, limits.MIN_LASER_RATE_HZ, limits.MAX_LASER_RATE_HZ,
              f"{where}: <update_rate>", source, " Hz")
    beams_per_s = spec.samples * spec.update_rate
    if beams_per_s > limits.MAX_LASER_BEAMS_PER_S:
        raise RobotDescriptionError(
            f"{source}: {where}: {spec.samples} <samples> at {spec.update_rate:g} Hz is {beams_per_s:.3g} "
            f"beams/s, above the {limits.MAX_LASER_BEAMS_PER_S:.3g} a simulation takes (real lidars: "
            f"at most ~250k); lower <samples> or <update_rate>")
    turn = 2 * math.pi + FULL_TURN_SLACK_RAD
    for tag, value in (("min_angle", spec.angle_min), ("max_angle", spec.angle_max)):
        _in_range(value, -turn, turn, f"{where}: <{tag}>", source, " rad")
    if not spec.angle_max > spec.angle_min or spec.angle_max - spec.angle_min > turn:
        raise RobotDescriptionError(f"{source}: {where}: <max_angle> must be above <min_angle>, by at most "
                                    f"2 pi (got {spec.angle_min:g} .. {spec.angle_max:g})")
    _in_range(spec.range_max, 0.0, limits.MAX_LASER_RANGE_M, f"{where}: range <max>", source, " m")
    if not spec.range_max > spec.range_min >= 0:
        raise RobotDescriptionError(f"{source}: {where}: range <min> {spec.range_min:g} must be >= 0 and "
                                    f"below <max> {spec.range_max:g}")
    _in_range(spec.range_resolution, 0.0, spec.range_max, f"{where}: range <resolution>", source, " m")
    _in_range(spec.noise_stddev, 0.0, spec.range_max, f"{where}: noise <stddev>", source, " m")
    _in_range(spec.noise_mean, -spec.range_max, spec.range_max, f"{where}: noise <mean>", source, " m")
    return spec, notices


def _sensor_pose(sensor: _RaySensor, source: str = "<urdf>") -> np.ndarray:
    """4x4 of the sensor's <pose> inside its link (identity when absent); SDF's
    ``degrees="true"`` gives the angles in degrees."""
    pose = sensor.element.find("pose")
    if pose is None or not pose.text or not pose.text.strip():
        return np.eye(4)
    words = pose.text.split()
    what = f"ray sensor '{sensor.name}' on '{sensor.link}': <pose>"
    if len(words) != 6:
        raise RobotDescriptionError(f"{source}: {what} must be 6 numbers (x y z roll pitch yaw), "
                                    f"got {len(words)}: {pose.text.strip()[:60]!r}")
    x, y, z, roll, pitch, yaw = (_text_number(v, what, source) for v in words)
    if abs(max(x, y, z, key=abs)) > _LENGTH:
        raise RobotDescriptionError(f"{source}: {what} must be within +-{_LENGTH:g} m")
    from scipy.spatial.transform import Rotation

    matrix = np.eye(4)
    degrees = (pose.get("degrees") or "").strip().lower() in ("true", "1")
    matrix[:3, :3] = Rotation.from_euler("xyz", [roll, pitch, yaw], degrees=degrees).as_matrix()
    matrix[:3, 3] = [x, y, z]
    return matrix


# Numeric attributes of URDF elements: (tag, attribute) -> (count, positive, largest magnitude).
# Checked before any URDF reader sees them, so that a mistake is named by its link or joint. The
# bounds are far beyond any robot (1 km, 1000 t) and far below what breaks the physics' floats.
_LENGTH, _ANGLE, _MASS, _INERTIA, _ANY = 1e3, 1e3, 1e6, 1e9, 1e12
_URDF_NUMBERS = {
    ("origin", "xyz"): (3, False, _LENGTH), ("origin", "rpy"): (3, False, _ANGLE), ("axis", "xyz"): (3, False, _LENGTH),
    ("box", "size"): (3, True, _LENGTH), ("cylinder", "radius"): (1, True, _LENGTH),
    ("cylinder", "length"): (1, True, _LENGTH), ("sphere", "radius"): (1, True, _LENGTH),
    ("mesh", "scale"): (3, False, _LENGTH), ("mass", "value"): (1, False, _MASS),
    **{("inertia", name): (1, False, _INERTIA) for name in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")},
    **{("limit", name): (1, False, _ANY) for name in ("lower", "upper", "effort", "velocity")},
    **{("dynamics", name): (1, False, _ANY) for name in ("damping", "friction")},
}


def _check_urdf_numbers(root: ET.Element, source: str) -> None:
    for top in root:
        if not isinstance(top.tag, str):
            continue
        owner = f"{top.tag} '{top.get('name')}'" if top.get("name") else f"<{top.tag}>"
        for element in top.iter():
            for attribute, text in element.attrib.items():
                rule = _URDF_NUMBERS.get((element.tag, attribute))
                if rule is None:
                    continue
                count, positive, largest = rule
                what = f"{owner}: <{element.tag} {attribute}={text.strip()[:60]!r}>"
                words = text.split()
                if len(words) != count:
                    raise RobotDescriptionError(f"{source}: {what} must be {count} number{'s' * (count > 1)}")
                for word in words:
                    value = _text_number(word, what, source)
                    if positive and not value > 0:
                        raise RobotDescriptionError(f"{source}: {what} must be positive")
                    if abs(value) > largest:
                        raise RobotDescriptionError(f"{source}: {what} must be within +-{largest:g}")
                    if element.tag == "mass" and value < 0:
                        raise RobotDescriptionError(f"{source}: {what} must not be negative")


def _tag_value(node: ET.Element) -> str | None:
    """An element's text, or its ``value`` attribute (``<mu1 value="0.1"/>``, as Gazebo reads it)."""
    text = (node.text or "").strip()
    return text if text else node.get("value")


def _plugin_value(plugin: ET.Element, *tags: str) -> str | None:
    for tag in tags:
        node = plugin.find(tag)
        value = _tag_value(node) if node is not None else None
        if value is not None and value.strip():
            return value.strip()
    return None


def _diff_drive_plugin(root: ET.Element) -> ET.Element | None:
    """The diff-drive plugin of any Gazebo generation: gazebo_ros (``libgazebo_ros_diff_drive.so``,
    ROS 1 and 2) and Gazebo Sim's system (``gz-sim-diff-drive-system``, ``gz::sim::systems::DiffDrive``,
    ``ignition-gazebo-diff-drive-system``)."""
    for gazebo in root.findall("gazebo"):
        for plugin in gazebo.findall("plugin"):
            words = (plugin.get("filename", "") + " " + plugin.get("name", "")).lower().replace("_", "").replace("-", "")
            if "diffdrive" in words or "skidsteer" in words:
                return plugin
    return None


@dataclass(frozen=True)
class _DriveDeclaration:
    """What a diff-drive plugin declares, in SI units (None where it is silent)."""

    left: str | None = None
    right: str | None = None
    separation: float | None = None
    radius: float | None = None
    torque: float | None = None
    rim_acceleration: float | None = None  # m/s^2 of the wheels' rim (gazebo_ros), or the body's (gz)


def _drive_declaration(plugin: ET.Element | None, source: str) -> tuple[_DriveDeclaration, list[str]]:
    if plugin is None:
        return _DriveDeclaration(), []
    notices = []

    def number(tags, low, high, unit, zero_means=None):
        text = _plugin_value(plugin, *tags)
        if text is None:
            return None
        what = f"diff-drive plugin: <{next(t for t in tags if _plugin_value(plugin, t) is not None)}>"
        value = _text_number(text, what, source)
        if value == 0 and zero_means is not None:
            return zero_means
        if not low < value <= high:
            raise RobotDescriptionError(f"{source}: {what} {value:g} must be in ({low:g}, {high:g}] {unit}")
        return value

    # gazebo_ros' skid steer names four (leftFrontJoint ...); diff drive with num_wheel_pairs and Gazebo
    # Sim's DiffDrive repeat left_joint / right_joint
    lefts = list(dict.fromkeys(n.text.strip() for tag in ("leftJoint", "left_joint", "leftFrontJoint", "leftRearJoint")
                               for n in plugin.findall(tag) if n.text and n.text.strip()))
    rights = list(dict.fromkeys(n.text.strip() for tag in ("rightJoint", "right_joint", "rightFrontJoint",
                                                            "rightRearJoint")
                                for n in plugin.findall(tag) if n.text and n.text.strip()))
    if len(lefts) > 1 or len(rights) > 1:
        raise RobotDescriptionError(_skid_steer_message(source, lefts + rights))
    diameter = number(("wheelDiameter", "wheel_diameter"), 0.0, 200.0, "m")
    radius = number(("wheel_radius",), 0.0, 100.0, "m")
    # 0 (gazebo_ros' default) is no limit: the wheels take the speed asked for, as the torque allows
    acceleration = number(("wheelAcceleration", "max_wheel_acceleration", "max_linear_acceleration"), 0.0, 1e6,
                          "m/s^2", zero_means=math.inf)
    declared = _DriveDeclaration(
        left=lefts[0] if lefts else None, right=rights[0] if rights else None,
        separation=number(("wheelSeparation", "wheel_separation"), 0.0, 1000.0, "m"),
        radius=radius if radius is not None else (diameter / 2 if diameter is not None else None),
        torque=number(("wheelTorque", "torque", "max_wheel_torque"), 0.0, 1e6, "N m"),
        rim_acceleration=acceleration)
    return declared, notices


def _wheel_joints(urdf_model, declared: _DriveDeclaration, source: str) -> tuple[str, str]:
    """(left, right) wheel joints: the plugin's, or the two continuous joints."""
    joints = urdf_model.joint_map
    continuous = [name for name, joint in joints.items() if joint.type == "continuous"]
    if declared.left is not None or declared.right is not None:
        for side, name in (("left", declared.left), ("right", declared.right)):
            if name is None:
                raise RobotDescriptionError(f"{source}: diff-drive plugin names no {side} joint")
            if name not in joints:
                raise RobotDescriptionError(f"{source}: diff-drive {side} joint '{name}' is not a joint of the URDF "
                                            f"(continuous joints: {', '.join(continuous) or 'none'})")
            if joints[name].type != "continuous":
                raise RobotDescriptionError(f"{source}: joint '{name}' (diff-drive {side} wheel) is {joints[name].type}, "
                                            f"not continuous: a wheel must turn without limits")
        return declared.left, declared.right
    if len(continuous) > 2:  # the wheels among them: those turning about the robot's y axis (not a spinning lidar)
        continuous = [name for name in continuous if abs(_axis_in_base(urdf_model, name)[1]) >= WHEEL_AXIS_COS]
        if len(continuous) > 2:
            raise RobotDescriptionError(_skid_steer_message(source, continuous))
    if len(continuous) != 2:
        raise RobotDescriptionError(
            f"{source}: needs two continuous wheel joints (or a diff-drive plugin naming them), found {len(continuous)}"
        )
    # Without a plugin: the wheel further along +y (the robot's left) is the left wheel.
    by_y = sorted(continuous, key=lambda name: urdf_model.get_transform(joints[name].child, urdf_model.base_link)[1, 3])
    return by_y[1], by_y[0]


def _skid_steer_message(source: str, joints: list[str]) -> str:
    return (f"{source}: {len(joints)} driven wheel joints ({', '.join(joints)}): a skid steer; duckiesim simulates "
            f"differential drives (two driven wheels, casters free) only")


def _axis_in_base(urdf_model, joint_name: str) -> np.ndarray:
    """The joint's axis in the root frame (zero if the description gives a zero axis)."""
    joint = urdf_model.joint_map[joint_name]
    axis = np.asarray(joint.axis if joint.axis is not None else [1.0, 0.0, 0.0], dtype=float)
    norm = np.linalg.norm(axis)
    return urdf_model.get_transform(joint.child, urdf_model.base_link)[:3, :3] @ (axis / norm if norm > 0 else axis)


def _wheel_radius(urdf_model, link_name: str, declared_radius: float | None, source: str) -> float | None:
    """The wheel's radius from its collision (else visual) cylinder or sphere; None if it has neither."""
    link = urdf_model.link_map[link_name]
    for element in list(link.collisions) + list(link.visuals):
        geometry = element.geometry
        shape = geometry.cylinder if geometry.cylinder is not None else geometry.sphere
        if shape is not None:
            radius = float(shape.radius) if shape.radius is not None else float("nan")
            if not (math.isfinite(radius) and 0 < radius <= 100):
                raise RobotDescriptionError(f"{source}: wheel link '{link_name}': radius {radius:g} must be in "
                                            f"(0, 100] m")
            return radius
    return declared_radius


def _wheel_sign(urdf_model, joint_name: str, source: str) -> float:
    """+1 if turning the joint positively rolls the robot forward, -1 if backward: whatever the
    joint's frame and axis, a wheel rolling on the floor moves its hub at omega x (hub - contact),
    forward when the spin axis, in the root frame, points to +y."""
    axis_base = _axis_in_base(urdf_model, joint_name)
    if not np.linalg.norm(axis_base) > 0:
        raise RobotDescriptionError(f"{source}: joint '{joint_name}': <axis xyz> must not be zero")
    if abs(axis_base[1]) < WHEEL_AXIS_COS:
        raise RobotDescriptionError(
            f"{source}: joint '{joint_name}': its axis points ({axis_base[0]:.2f}, {axis_base[1]:.2f}, "
            f"{axis_base[2]:.2f}) in '{urdf_model.base_link}', not across the robot (along y): not a drive wheel")
    return 1.0 if axis_base[1] > 0 else -1.0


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


def parse_urdf(urdf: str, source: str = "<urdf>", laser: str | None = None) -> RobotDescription:
    """Read a URDF string into a RobotDescription, checking what duckiesim needs; ``laser`` picks
    one of several ray sensors by its name or its link's."""
    import yourdfpy

    from duckiesim import urdf_physics

    try:
        root = ET.fromstring(urdf)
    except ET.ParseError as error:
        raise RobotDescriptionError(f"{source}: URDF is not valid XML: {error}") from None
    if root.tag != "robot":
        raise RobotDescriptionError(f"{source}: not a URDF (root element <{root.tag}>, expected <robot>)")
    _check_urdf_numbers(root, source)
    try:
        logging.getLogger("yourdfpy").setLevel(logging.ERROR)
        urdf_model = yourdfpy.URDF.load(io.StringIO(urdf), load_meshes=False, build_collision_scene_graph=False,
                                        build_scene_graph=True)
    except Exception as error:  # yourdfpy raises several kinds on malformed URDF
        raise RobotDescriptionError(f"{source}: URDF could not be read: {error}") from None
    if urdf_model.base_link is None or urdf_model.base_link not in urdf_model.link_map:
        raise RobotDescriptionError(f"{source}: URDF has no single root link")

    declared, notices = _drive_declaration(_diff_drive_plugin(root), source)
    left, right = _wheel_joints(urdf_model, declared, source)
    base = urdf_model.base_link
    left_link = urdf_model.joint_map[left].child
    right_link = urdf_model.joint_map[right].child
    base_T_left = urdf_model.get_transform(left_link, base)
    base_T_right = urdf_model.get_transform(right_link, base)
    if base_T_left[1, 3] < base_T_right[1, 3]:
        notices.append(f"the left wheel joint '{left}' is on the robot's right (y {base_T_left[1, 3]:g} m < "
                       f"{base_T_right[1, 3]:g} m): the two are swapped so that positive yaw turns left")
        left, right, left_link, right_link = right, left, right_link, left_link
        base_T_left, base_T_right = base_T_right, base_T_left
    radius = _wheel_radius(urdf_model, left_link, declared.radius, source)
    right_radius = _wheel_radius(urdf_model, right_link, declared.radius, source)
    if radius is None or right_radius is None:
        raise RobotDescriptionError(f"{source}: wheel link '{left_link if radius is None else right_link}' has no "
                                    f"cylinder or sphere geometry and the diff-drive plugin declares no wheel "
                                    f"diameter or radius")
    if abs(radius - right_radius) > 1e-9:
        raise RobotDescriptionError(f"{source}: wheels differ in radius ({radius} vs {right_radius})")
    separation = float(abs(base_T_left[1, 3] - base_T_right[1, 3]))
    axle_x = float(0.5 * (base_T_left[0, 3] + base_T_right[0, 3]))
    if not separation > 1e-3:
        raise RobotDescriptionError(f"{source}: wheel joints '{left}' and '{right}' are not apart along y")
    signs = (_wheel_sign(urdf_model, left, source), _wheel_sign(urdf_model, right, source))
    for joint, sign in zip((left, right), signs):
        if sign < 0:
            notices.append(f"wheel joint '{joint}' turns backward for a positive rotation (its axis points to the "
                           f"robot's right): driven and read with the sign reversed")
    if declared.separation is not None and abs(declared.separation - separation) > 1e-3:
        notices.append(f"diff-drive plugin declares a wheel separation of {declared.separation:g} m but the "
                       f"URDF geometry gives {separation:g} m; using the geometry")
    if declared.radius is not None and abs(declared.radius - radius) > 5e-4:
        notices.append(f"diff-drive plugin declares a wheel diameter of {2 * declared.radius:g} m but the "
                       f"URDF geometry gives {2 * radius:g} m; using the geometry")
    wheel_acceleration = declared.rim_acceleration / radius if declared.rim_acceleration is not None else None

    sensors = _ray_sensors(root, source)
    chosen, laser_notices = _choose_laser(sensors, laser, source)
    spec, spec_notices = _laser_spec(chosen, source)
    notices += laser_notices + spec_notices
    if spec.link not in urdf_model.link_map:
        raise RobotDescriptionError(f"{source}: ray sensor '{chosen.name}' references unknown link '{spec.link}'")
    base_T_laser = urdf_model.get_transform(spec.link, base) @ _sensor_pose(chosen, source)
    if not np.isfinite(base_T_laser).all():
        raise RobotDescriptionError(f"{source}: the laser link '{spec.link}' has no finite pose in '{base}'")
    tilt = math.degrees(math.acos(min(1.0, abs(base_T_laser[2, 2]))))
    if tilt > 10.0:
        raise RobotDescriptionError(f"{source}: ray sensor '{chosen.name}' is tilted {tilt:.0f} degrees from the "
                                    f"floor's plane: duckiesim needs a planar (horizontal) laser")
    if base_T_laser[2, 2] < 0:
        notices.append(f"ray sensor '{chosen.name}' is mounted upside down: its beams sweep clockwise seen from above")

    frictionless = []
    for gazebo in root.findall("gazebo"):
        reference = gazebo.get("reference")
        mu1, mu2 = gazebo.find("mu1"), gazebo.find("mu2")
        if reference and mu1 is not None and mu2 is not None:
            where = f"<gazebo reference='{reference}'>"
            # Gazebo takes <mu1>0.1</mu1> and <mu1 value="0.1"/> alike
            if _text_number(_tag_value(mu1), f"{where} <mu1>", source) == 0 \
                    and _text_number(_tag_value(mu2), f"{where} <mu2>", source) == 0:
                frictionless.append(reference)
    wheel_bottom_z = 0.5 * (base_T_left[2, 3] + base_T_right[2, 3]) - radius
    physics = urdf_physics.prepare(root, urdf_model, (left_link, right_link), wheel_bottom_z, tuple(frictionless),
                                    source)
    notices += physics.notices
    frictionless += [link for link in physics.caster_links if link not in frictionless]

    for notice in notices:
        _warn_once(source, notice)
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
        laser=spec,
        base_T_laser_3d=base_T_laser,
        frictionless_links=tuple(frictionless),
        footprint_xy=_footprint(urdf_model, base),
        max_wheel_torque=declared.torque if declared.torque is not None else DEFAULT_WHEEL_TORQUE,
        torque_declared=declared.torque is not None,
        notices=tuple(notices),
        source=source,
        wheel_signs=signs,
        wheel_acceleration=wheel_acceleration,
        mujoco_urdf=physics.urdf,
        wheel_bottom_z=float(wheel_bottom_z),
        lasers=tuple(s.name for s in sensors),
        caster_links=physics.caster_links,
        outline_xy=physics.outline_xy,
    )
