"""Typed configuration: frozen dataclasses built from YAML/CLI values, unknown keys rejected.

``from_dict(RunConfig, data, source)`` checks every key and type and names the file and key in
its error. ``to_dict`` gives the fully resolved configuration that a run writes beside its results.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from duckiesim.drive import EncoderNoise
from duckiesim.errors import ConfigError

@dataclass(frozen=True)
class SimulationConfig:
    wheel_acceleration: float = 10.0  # rad/s^2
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
        if self.kind not in ("box", "cylinder"):
            raise ConfigError(f"obstacle '{self.name}': kind must be box or cylinder, not {self.kind!r}")
        if min(self.size) <= 0:
            raise ConfigError(f"obstacle '{self.name}': size must be positive")


@dataclass(frozen=True)
class WorldChanges:
    """How the simulated world differs from the shipped one (its map stays as it was)."""

    remove: tuple[str, ...] = ()
    add: tuple[ExtraObstacle, ...] = ()


@dataclass(frozen=True)
class Kidnap:
    """Move the robot at simulated time ``at`` to ``to`` without telling the localizer."""

    at: float
    to: tuple[float, float, float] | None = None  # None: a random point of the path, ...
    min_distance_m: float = 2.0  # ... at least this far from where the robot is


from duckiesim.localization.settings import AmclConfig, LocalizerConfig  # noqa: E402
from duckiesim.mapping import MappingConfig  # noqa: E402


@dataclass(frozen=True)
class RunConfig:
    world: str = "default"
    robot: str | None = None  # xacro path; None: the shipped mybot
    robot_args: dict[str, str] = field(default_factory=dict)
    packages: dict[str, str] = field(default_factory=dict)
    map: str | None = None  # ROS map yaml; None: the world's shipped map
    trajectory: str = "figure8"
    teleop: bool = False
    duration: float = 60.0
    seed: int = 0
    start: tuple[float, float, float] | None = None
    random_start: bool = False  # start at a random point of the route (map-frame routes only)
    initial_pose: tuple[float, float, float] | str | None = None  # "unknown": no prior at all
    localizer: str = "ekf-icp"  # a registered name or module:Class (duckiesim/localization/registry.py)
    save_scans: bool = False
    simulation: SimulationConfig = field(default_factory=SimulationConfig)
    localization: LocalizerConfig = field(default_factory=LocalizerConfig)  # ekf-icp and ekf-icp-original
    amcl: AmclConfig = field(default_factory=AmclConfig)
    # settings of a third-party localizer: checked against its ``Config`` dataclass if it has one
    localizer_options: dict[str, typing.Any] = field(default_factory=dict)
    mapping: MappingConfig = field(default_factory=MappingConfig)  # duckiesim map
    world_changes: WorldChanges = field(default_factory=WorldChanges)
    kidnap: Kidnap | None = None

    def __post_init__(self):
        if self.duration <= 0:
            raise ConfigError(f"duration must be positive, not {self.duration:g}")
        from duckiesim.localization import registry

        object.__setattr__(self, "localizer", registry.check(self.localizer))  # an alias: its name
        if isinstance(self.initial_pose, str) and self.initial_pose != "unknown":
            raise ConfigError(f"initial_pose must be X,Y,YAW or 'unknown', not {self.initial_pose!r}")
        if self.random_start and self.start is not None:
            raise ConfigError("give either start or random_start, not both")
        if self.simulation.wheel_acceleration <= 0:
            raise ConfigError("simulation.wheel_acceleration must be positive")
        if not 0 < self.simulation.max_timestep <= 0.1:
            raise ConfigError("simulation.max_timestep must be in (0, 0.1] s")
        if self.simulation.encoders.noise_stddev_per_rad < 0:
            raise ConfigError("simulation.encoders.noise_stddev_per_rad must not be negative")


def _convert(value, annotation, where: str):
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for option in (a for a in args if a is not type(None)):
            try:
                return _convert(value, option, where)
            except ConfigError as error:
                errors.append(str(error))
        raise ConfigError(errors[0])
    if dataclasses.is_dataclass(annotation):
        return from_dict(annotation, value, where)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return tuple(_convert(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
    if origin is tuple:
        if not isinstance(value, (list, tuple)) or len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {value!r}")
        return tuple(_convert(v, a, where) for v, a in zip(value, args))
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        if args and args[1] is typing.Any:  # checked later by whoever reads it
            return {str(k): v for k, v in value.items()}
        return {str(k): str(v) for k, v in value.items()}
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config annotation {annotation!r}")


def from_dict(cls, data, source: str):
    """Build dataclass ``cls`` from a mapping; every key must be a field of ``cls``."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        if key not in names:
            raise ConfigError(f"{source}: unknown key '{key}' (known: {', '.join(sorted(names))})")
    values = {key: _convert(value, hints[key], f"{source}: {key}") for key, value in data.items()}
    try:
        return cls(**values)
    except ConfigError as error:
        raise ConfigError(f"{source}: {error}") from None


def load_yaml(path: Path) -> dict:
    if not path.is_file():
        raise ConfigError(f"{path}: file not found")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML: {str(error).splitlines()[0]}") from None
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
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
