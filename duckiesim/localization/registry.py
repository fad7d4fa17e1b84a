"""Which localizers exist, in one place: the CLI's choices, config validation and experiments
all ask here.

A localizer is named by
- a built-in name (``ekf-icp``, ``ekf-icp-original``, ``amcl``; ``ekf-icp-seed`` is the old name
  of ``ekf-icp-original``),
- a name another package registers in the ``duckiesim.localizers`` entry-point group
  (``[project.entry-points."duckiesim.localizers"] my-filter = "my_package.module:MyLocalizer"``),
- or ``module:Class`` (``module.path:Name``; the module must be importable: installed, or on
  PYTHONPATH).
Each names a factory: a callable taking a ``LocalizerContext`` and returning a localizer.
``none`` runs without a localizer.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from importlib import metadata

from duckiesim.errors import ConfigError, caused_by_interrupt

NONE = "none"
ENTRY_POINT_GROUP = "duckiesim.localizers"


@dataclass(frozen=True)
class LocalizerEntry:
    name: str
    target: str  # "module:attribute" of the factory
    description: str


BUILTIN = {entry.name: entry for entry in (
    LocalizerEntry("ekf-icp", "duckiesim.localization.ekf_icp:EkfIcpLocalizer",
                   "EKF on wheel odometry, corrected by scan-to-map registration; recovers by global search"),
    LocalizerEntry("ekf-icp-original", "duckiesim.localization.ekf_icp:OriginalEkfIcpLocalizer",
                   "the original project's method: cmd_vel prediction, Q = I, R = scale x ICP fitness"),
    LocalizerEntry("amcl", "duckiesim.localization.amcl:AmclLocalizer",
                   "Monte Carlo localization as nav2_amcl: likelihood field, KLD sampling, recovery"),
)}
ALIASES = {"ekf-icp-seed": "ekf-icp-original"}


def _entry_points() -> dict[str, LocalizerEntry]:
    found = {}
    for point in metadata.entry_points(group=ENTRY_POINT_GROUP):
        found[point.name] = LocalizerEntry(point.name, point.value, f"from the package {point.dist.name if point.dist else '?'}")
    return found


def available() -> dict[str, LocalizerEntry]:
    """Every localizer selectable by name: built-in first, then installed plug-ins."""
    return {**_entry_points(), **BUILTIN}


def canonical(name: str) -> str:
    """The name a localizer is reported under (an alias becomes the name it stands for)."""
    return ALIASES.get(name, name)


def _target(name: str) -> str:
    name = canonical(name)
    if name in BUILTIN:
        return BUILTIN[name].target
    plugins = _entry_points()
    if name in plugins:
        return plugins[name].target
    if ":" in name:
        return name
    known = ", ".join([NONE, *available(), *ALIASES])
    raise ConfigError(f"unknown localizer {name!r} (known: {known}; or module:Class)")


def check(name: str) -> str:
    """Raise ConfigError unless ``name`` selects a localizer; returns the canonical name. A
    ``module:Class`` is imported here, so a typo fails before the run starts."""
    if name == NONE:
        return name
    if canonical(name) not in BUILTIN:
        factory(name)
    return canonical(name)


def factory(name: str):
    """The callable that builds the localizer ``name`` from a LocalizerContext."""
    target = _target(name)
    module_name, _, attribute = target.partition(":")
    if not module_name or not attribute:
        raise ConfigError(f"localizer {name!r}: expected module:Class, got {target!r}")
    try:
        module = importlib.import_module(module_name)
    except Exception as error:  # noqa: BLE001  (a plug-in's own fault is the user's to fix: one line)
        if caused_by_interrupt(error):  # a Ctrl-C inside the import: not the plug-in's fault
            raise
        raise ConfigError(f"localizer {name!r}: cannot import {module_name!r} "
                          f"({type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''})") from None
    built = module
    for part in attribute.split("."):
        built = getattr(built, part, None)
        if built is None:
            raise ConfigError(f"localizer {name!r}: {module_name!r} has no {attribute!r}")
    if not callable(built):
        raise ConfigError(f"localizer {name!r}: {target!r} is not callable")
    return built
