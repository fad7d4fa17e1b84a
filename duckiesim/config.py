"""Typed configuration: frozen dataclasses built from YAML/CLI values, unknown keys rejected.

``from_dict(RunConfig, data, source)`` checks every key and type and names the file and key in
its error. ``to_dict`` gives the fully resolved configuration that a run writes beside its results.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import reprlib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

from duckiesim import limits, yamlio
from duckiesim.drive import EncoderNoise
from duckiesim.errors import ConfigError

_REPR = reprlib.Repr()
_REPR.maxstring, _REPR.maxother, _REPR.maxlist, _REPR.maxdict, _REPR.maxlevel = 60, 60, 4, 4, 2


def show(value) -> str:
    """A value for an error message: short, whatever the value (a huge or self-similar one too)."""
    return _REPR.repr(value)


def check_number(name: str, value, low: float | None = None, high: float | None = None, *,
                 low_open: bool = False, unit: str = "") -> None:
    """``value`` is a finite number within [low, high] (``low_open``: above low), else a ConfigError
    that names ``name`` and the range."""
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    finite = number and math.isfinite(value)
    below = finite and low is not None and (value <= low if low_open else value < low)
    above = finite and high is not None and value > high
    if finite and not below and not above:
        return
    if low is not None and high is not None:
        rule = f"in ({low:g}, {high:g}]" if low_open else f"in [{low:g}, {high:g}]"
    elif low is not None:
        rule = f"> {low:g}" if low_open else f">= {low:g}"
    elif high is not None:
        rule = f"<= {high:g}"
    else:
        rule = "a finite number"
    rule += f" {unit}" if unit else ""
    shown = f"{value:g}" if finite else show(value)
    raise ConfigError(f"{name} must be {rule}, not {shown}")


def check_pose(name: str, pose) -> None:
    """x, y (m) and yaw (rad), finite and within limits.MAX_COORDINATE_M of the map origin."""
    for label, value in zip(("x", "y", "yaw"), pose):
        check_number(f"{name} {label}", value, -limits.MAX_COORDINATE_M, limits.MAX_COORDINATE_M)


DEFAULT_RIM_ACCELERATION = 1.0  # m/s^2 at the wheels' rim (10 rad/s^2 on mybot's 0.1 m wheels), when nothing says


@dataclass(frozen=True)
class SimulationConfig:
    # rad/s^2; None: what the robot's diff-drive plugin allows, else DEFAULT_RIM_ACCELERATION
    wheel_acceleration: float | None = None
    max_timestep: float = 0.002  # s: the physics step is the largest at most this that divides the laser period
    encoders: EncoderNoise = field(default_factory=EncoderNoise)


@dataclass(frozen=True)
class ExtraObstacle:
    """An obstacle added to the world but not to its map (an unexpected object)."""

    name: str
    x: float
    y: float
    kind: str = "box"  # "box" | "cylinder"
    size: tuple[float, float] = (0.2, 0.2)  # half extents (box) or (radius, radius)
    yaw: float = 0.0

    def __post_init__(self):
        if not self.name.strip():
            raise ConfigError("obstacle: name must not be empty")
        if self.kind not in ("box", "cylinder"):
            raise ConfigError(f"obstacle '{self.name}': kind must be box or cylinder, not {show(self.kind)}")
        check_pose(f"obstacle '{self.name}':", (self.x, self.y, self.yaw))
        for value in self.size:
            check_number(f"obstacle '{self.name}': size", value, 0.0, 1000.0, low_open=True, unit="m")


MAX_CLUTTER = 1000  # random obstacles a run may add (each is a geom, and a placement to search)


@dataclass(frozen=True)
class Clutter:
    """Random unmapped obstacles, drawn from the run's seed (same seed, same clutter), placed in
    the free space the robot starts in, ``min_clearance_m`` from every wall, obstacle and other
    clutter, and off the robot's route: no part of the robot comes within ``route_clearance_m``
    of one as it drives the route (and the start, and a kidnap's target) exactly."""

    count: int = 30
    size: tuple[float, float] = (0.1, 0.3)  # m: half extents (box) or radius (cylinder), drawn between these
    kinds: tuple[str, ...] = ("box", "cylinder")  # each object's kind drawn from these
    min_clearance_m: float = 0.2  # gap to walls, obstacles and each other
    route_clearance_m: float = 0.3  # gap to the robot's body on its route (pure pursuit cuts corners by ~0.1 m)

    def __post_init__(self):
        if isinstance(self.count, bool) or not isinstance(self.count, int) or not 0 <= self.count <= MAX_CLUTTER:
            raise ConfigError(f"clutter.count must be an integer in [0, {MAX_CLUTTER}], not {show(self.count)}")
        for value in self.size:
            check_number("clutter.size", value, 0.0, 5.0, low_open=True, unit="m")
        if not self.size[0] <= self.size[1]:
            raise ConfigError(f"clutter.size must be [smallest, largest], not {list(self.size)}")
        if not self.kinds or any(kind not in ("box", "cylinder") for kind in self.kinds):
            raise ConfigError(f"clutter.kinds must be a non-empty list of box and cylinder, not {show(list(self.kinds))}")
        check_number("clutter.min_clearance_m", self.min_clearance_m, 0.0, 10.0, unit="m")
        check_number("clutter.route_clearance_m", self.route_clearance_m, 0.0, 10.0, unit="m")


MAX_PEOPLE = 200


@dataclass(frozen=True)
class People:
    """People walking in the free space the robot starts in, in no map (duckiesim/crowd.py)."""

    count: int = 5
    speed_m_s: float = 1.0  # walking pace
    radius_m: float = 0.2  # each a cylinder this wide, 1.7 m tall
    keep_away_m: float = 0.8  # from the robot's base_link: people give way to a robot

    def __post_init__(self):
        if isinstance(self.count, bool) or not isinstance(self.count, int) or not 0 <= self.count <= MAX_PEOPLE:
            raise ConfigError(f"people.count must be an integer in [0, {MAX_PEOPLE}], not {show(self.count)}")
        check_number("people.speed_m_s", self.speed_m_s, 0.0, 5.0, unit="m/s")
        check_number("people.radius_m", self.radius_m, 0.05, 1.0, unit="m")
        check_number("people.keep_away_m", self.keep_away_m, 0.0, 10.0, unit="m")


@dataclass(frozen=True)
class Door:
    """A sliding door in no map (duckiesim/doors.py): closed across its doorway at (x, y), turned by yaw."""

    name: str
    x: float
    y: float
    yaw: float = 0.0
    width_m: float = 1.0
    closed_s: float = 10.0
    open_s: float = 10.0
    travel_s: float = 1.5
    phase_s: float = 0.0

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name.strip():
            raise ConfigError("door: name must not be empty")
        check_pose(f"door '{self.name}':", (self.x, self.y, self.yaw))
        check_number(f"door '{self.name}': width_m", self.width_m, 0.1, 20.0, unit="m")
        for key in ("closed_s", "open_s", "phase_s"):
            check_number(f"door '{self.name}': {key}", getattr(self, key), 0.0, 1e6, unit="s")
        check_number(f"door '{self.name}': travel_s", self.travel_s, 0.1, 60.0, unit="s")


@dataclass(frozen=True)
class WorldChanges:
    """How the simulated world differs from the shipped one (its map stays as it was).

    ``remove`` and ``add`` name and place geoms; ``remove_fraction`` removes that share of the
    world's obstacles (its geoms but the floor and walls: a class or name ``wall``; of those left
    after ``remove``, rounded half up, drawn from the run's seed); ``clutter`` adds random ones.
    """

    remove: tuple[str, ...] = ()
    add: tuple[ExtraObstacle, ...] = ()
    remove_fraction: float = 0.0
    clutter: Clutter | None = None
    people: People | None = None
    doors: tuple[Door, ...] = ()
    # obstacles moved since the map was made: geom name -> [dx, dy, dyaw] (m, m, rad)
    move: dict[str, typing.Any] = field(default_factory=dict)

    def __post_init__(self):
        check_number("remove_fraction", self.remove_fraction, 0.0, 1.0)
        for name, offset in self.move.items():
            ok = isinstance(offset, (list, tuple)) and len(offset) == 3 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and abs(v) <= 1000
                for v in offset)
            if not ok:
                raise ConfigError(f"move: {name}: expected [dx, dy, dyaw] (three finite numbers, m, m, rad), "
                                  f"got {show(offset)}")

    @property
    def drawn(self) -> bool:
        """Changes drawn from the seed (see world.draw_world_changes)."""
        return self.remove_fraction > 0 or (self.clutter is not None and self.clutter.count > 0)


@dataclass(frozen=True)
class Kidnap:
    """Move the robot at simulated time ``at`` to ``to`` without telling the localizer."""

    at: float
    to: tuple[float, float, float] | None = None  # None: a random point of the path, ...
    min_distance_m: float = 2.0  # ... at least this far from where the robot is

    def __post_init__(self):
        check_number("at", self.at, 0.0, limits.MAX_DURATION_S, unit="s")
        if self.to is not None:
            check_pose("to", self.to)
        check_number("min_distance_m", self.min_distance_m, 0.0, limits.MAX_COORDINATE_M, unit="m")


from duckiesim.localization.settings import AmclConfig, LocalizerConfig  # noqa: E402
from duckiesim.mapping import MappingConfig  # noqa: E402
from duckiesim.bagwriter import BagConfig  # noqa: E402


@dataclass(frozen=True)
class RunConfig:
    world: str = "default"
    robot: str | None = None  # xacro path; None: the shipped mybot
    robot_args: dict[str, str] = field(default_factory=dict)
    packages: dict[str, str] = field(default_factory=dict)
    laser: str | None = None  # of a robot with several ray sensors: this one (sensor or link name)
    # a named sensor (duckiesim/laser_effects.py PROFILES): its beams, rate, range and effects
    sensor_profile: str = "ideal"
    # the profile's effects, key by key (laser_effects.LaserEffects; every default: the ideal laser)
    laser_effects: dict[str, typing.Any] = field(default_factory=dict)
    laser_rate_hz: float | None = None  # scans at this rate instead of the sensor's (None: its own)
    map: str | None = None  # ROS map yaml; None: the world's shipped map
    trajectory: str = "figure8"
    goal: tuple[float, float] | None = None  # drive there on a path planned for the robot (instead of trajectory)
    teleop: bool = False
    duration: float = 60.0
    seed: int = field(default=0, metadata={"range": (0, limits.MAX_SEED),
                                           "why": "numpy's generators take no negative seed"})
    start: tuple[float, float, float] | None = None
    random_start: bool = False  # start at a random point of the route (map-frame routes only)
    initial_pose: tuple[float, float, float] | str | None = None  # "unknown": no prior at all
    localizer: str = "ekf-icp"  # a registered name or module:Class (duckiesim/localization/registry.py)
    # a scripted driver whose robot touches an obstacle: "stop" ends the run there (and says so),
    # "continue" drives on (a bump test); a person driving always goes on
    on_collision: str = "stop"
    save_scans: bool = False
    simulation: SimulationConfig = field(default_factory=SimulationConfig)
    localization: LocalizerConfig = field(default_factory=LocalizerConfig)  # ekf-icp and ekf-icp-original
    amcl: AmclConfig = field(default_factory=AmclConfig)
    # settings of a third-party localizer: checked against its ``Config`` dataclass if it has one
    localizer_options: dict[str, typing.Any] = field(default_factory=dict)
    mapping: MappingConfig = field(default_factory=MappingConfig)  # duckiesim map
    world_changes: WorldChanges = field(default_factory=WorldChanges)
    kidnap: Kidnap | None = None
    bag: BagConfig = field(default_factory=BagConfig)  # --bag DIR: topic and frame names

    def __post_init__(self):
        check_number("duration", self.duration, 0.0, limits.MAX_DURATION_S, low_open=True,
                     unit=f"s (at most {limits.MAX_DURATION_S / 86400:g} days of simulated time)")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed <= limits.MAX_SEED:
            raise ConfigError(f"seed must be an integer in [0, 2**64 - 1] (numpy's generators take no "
                              f"negative seeds), not {show(self.seed)}")
        for name, what in (("world", "a shipped world (default, corridor, office), an MJCF file or a map yaml"),
                           ("trajectory", "square, figure8, a route of the world or a waypoint file"),
                           ("localizer", "a localizer or none")):
            if not isinstance(getattr(self, name), str) or not getattr(self, name).strip():
                raise ConfigError(f"{name} must name {what}, not {show(getattr(self, name))}")
        for name in ("robot", "map"):
            if getattr(self, name) is not None and not str(getattr(self, name)).strip():
                raise ConfigError(f"{name} must name a file, not {show(getattr(self, name))}")
        if self.goal is not None:
            if self.teleop:
                raise ConfigError("give either goal or teleop, not both")
            for label, value in zip(("x", "y"), self.goal):
                check_number(f"goal {label}", value, -limits.MAX_COORDINATE_M, limits.MAX_COORDINATE_M)
        if self.on_collision not in ("stop", "continue"):
            raise ConfigError(f"on_collision must be stop or continue, not {show(self.on_collision)}")
        from duckiesim import laser_effects

        laser_effects.resolve_effects(self.sensor_profile, self.laser_effects)  # every key checked here
        if self.laser_rate_hz is not None:
            check_number("laser_rate_hz", self.laser_rate_hz, 0.1, 1000.0, unit="Hz")
        if self.laser is not None and (not isinstance(self.laser, str) or not self.laser.strip()):
            raise ConfigError(f"laser must name one of the robot's ray sensors, not {show(self.laser)}")
        from duckiesim.localization import registry

        object.__setattr__(self, "localizer", registry.check(self.localizer))  # an alias: its name
        if isinstance(self.localizer_options, dict) and self.localizer_options \
                and self.localizer != registry.NONE and self.localizer not in registry.BUILTIN:
            options_type = getattr(registry.factory(self.localizer), "Config", None)
            if dataclasses.is_dataclass(options_type):  # checked here, where the file is known
                from_dict(options_type, self.localizer_options, "localizer_options")
        if isinstance(self.initial_pose, str) and self.initial_pose != "unknown":
            raise ConfigError(f"initial_pose must be X,Y,YAW or 'unknown', not {show(self.initial_pose)}")
        if self.start is not None:
            check_pose("start", self.start)
        if self.initial_pose is not None and not isinstance(self.initial_pose, str):
            check_pose("initial_pose", self.initial_pose)
        if self.random_start and self.start is not None:
            raise ConfigError("give either start or random_start, not both")
        if self.simulation.wheel_acceleration is not None:
            check_number("simulation.wheel_acceleration", self.simulation.wheel_acceleration, 0.0, 1e6,
                         low_open=True, unit="rad/s^2")
        check_number("simulation.max_timestep", self.simulation.max_timestep, 1e-5, 0.1, unit="s")
        if self.kidnap is not None and not self.kidnap.at < self.duration:
            raise ConfigError(f"kidnap.at {self.kidnap.at:g} s is not within the run's duration "
                              f"{self.duration:g} s: the kidnap would never happen")


INT_RANGE = (-10**9, 10**9)  # any integer setting but the seed (declared with metadata "range")


def _int_text(value: int) -> str:
    return "2**64 - 1" if value == 2**64 - 1 else f"{value:,}"


def _convert(value, annotation, where: str, metadata=None):
    """``value`` (from YAML or the command line) as ``annotation``; numbers must be finite (a
    field whose metadata has ``allow_nonfinite`` may hold inf/nan) and integers within
    ``INT_RANGE`` (or the field's metadata ``range``)."""
    metadata = metadata or {}
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for option in (a for a in args if a is not type(None)):
            try:
                return _convert(value, option, where, metadata)
            except ConfigError as error:
                errors.append(str(error))
        raise ConfigError(errors[0])
    if dataclasses.is_dataclass(annotation):
        return from_dict(annotation, value, where)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {show(value)}")
        return tuple(_convert(v, args[0], f"{where}[{i}]", metadata) for i, v in enumerate(value))
    if origin is tuple:
        if not isinstance(value, (list, tuple)) or len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {show(value)}")
        return tuple(_convert(v, a, f"{where}[{i}]", metadata) for i, (v, a) in enumerate(zip(value, args)))
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {show(value)}")
        for key in value:
            if not isinstance(key, (str, int, float)) or isinstance(key, bool):
                raise ConfigError(f"{where}: keys must be names, got {show(key)}")
        if args and args[1] is typing.Any:  # checked later by whoever reads it
            return {str(k): v for k, v in value.items()}
        for key, item in value.items():
            if not isinstance(item, (str, int, float, bool)):
                raise ConfigError(f"{where}: {key}: expected a single value (text or a number), got {show(item)}")
        return {str(k): str(v) for k, v in value.items()}
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {show(value)}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {show(value)}")
        low, high = metadata.get("range", INT_RANGE)
        if not low <= value <= high:
            why = f" ({metadata['why']})" if "why" in metadata else ""
            raise ConfigError(f"{where}: expected an integer in [{_int_text(low)}, {_int_text(high)}]{why}, "
                              f"got {show(value)}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {show(value)}")
        try:
            number = float(value)
        except OverflowError:
            raise ConfigError(f"{where}: expected a finite number, got an integer of "
                              f"{len(str(abs(value)))} digits") from None
        if not math.isfinite(number) and not metadata.get("allow_nonfinite"):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return number
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {show(value)}")
        return value
    if annotation is typing.Any:
        return value
    raise TypeError(f"unsupported config annotation {annotation!r}")


def from_dict(cls, data, source: str):
    """Build dataclass ``cls`` from a mapping; every key must be a field of ``cls``."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in data:
        if key not in fields:
            raise ConfigError(f"{source}: unknown key {show(key)} (known: {', '.join(sorted(fields))})")
    values = {key: _convert(value, hints[key], f"{source}: {key}", fields[key].metadata)
              for key, value in data.items()}
    try:
        return cls(**values)
    except ConfigError as error:
        raise ConfigError(f"{source}: {error}") from None
    except TypeError as error:  # a required field left out
        raise ConfigError(f"{source}: {_missing(error)}") from None


def _missing(error: TypeError) -> str:
    text = str(error)
    if "missing" in text and "argument" in text:
        return "missing key " + text.split(":", 1)[-1].strip().replace("' and '", "' and key '")
    return text


def load_yaml(path: Path) -> dict:
    """A YAML file of keys (config, scenario, waypoints), read within yamlio's limits."""
    data = yamlio.load(path, ConfigError)
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data or {}


def to_dict(config) -> dict:
    """Plain YAML-able dict (tuples become lists)."""

    def plain(value):
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, (tuple, list)):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value

    return plain(config)


def override(config, values: dict, names: dict[str, str] | None = None):
    """``config`` with untyped ``values`` (the command line's) converted and checked exactly as a
    file's are; a nested dataclass takes a mapping of its keys. One value at a time, so that a
    bad one is named by ``names[key]`` (its option) whatever check finds it."""
    hints = typing.get_type_hints(type(config))
    fields = {f.name: f for f in dataclasses.fields(config)}
    names = names or {}
    for key, value in values.items():
        where = names.get(key, key)
        current = getattr(config, key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            typed = from_dict(type(current), {**to_dict(current), **value}, where)
        else:
            typed = _convert(value, hints[key], where, fields[key].metadata)
        try:
            config = dataclasses.replace(config, **{key: typed})
        except ConfigError as error:
            message = str(error)
            if message.startswith(f"{key} "):  # "duration must be ..." -> "--duration must be ..."
                raise ConfigError(f"{where}{message[len(key):]}") from None
            raise ConfigError(f"{where}: {message}") from None
    return config


def merged(defaults: dict, update: dict) -> dict:
    """``defaults`` (a ``to_dict``) with ``update`` (a file's section) laid over it, key by key in
    nested mappings: a file that sets one front-end key keeps the defaults' other ones."""
    out = copy.deepcopy(defaults)
    for key, value in update.items():
        out[key] = merged(out[key], value) if isinstance(out.get(key), dict) and isinstance(value, dict) else value
    return out


def replace_nested(config, overrides: dict):
    """Apply overrides (already typed) to a config; nested dataclasses merge key by key."""
    changes = {}
    for key, value in overrides.items():
        current = getattr(config, key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            changes[key] = replace_nested(current, value)
        else:
            changes[key] = value
    return dataclasses.replace(config, **changes)


def load_run_config(path=None, **overrides) -> RunConfig:
    """A run configuration from a YAML file (None: the defaults), with keyword overrides."""
    data = load_yaml(Path(path)) if path is not None else {}
    base = from_dict(RunConfig, data, str(path) if path is not None else "defaults")
    return replace_nested(base, overrides) if overrides else base
