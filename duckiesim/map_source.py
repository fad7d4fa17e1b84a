"""Which map a localizer is given, and what is known of it: run preparation resolves this, so no
localizer needs to know about worlds or shipped files.

``--map``, else the map a world was made from, else a shipped world's shipped map, else (a world
without one) a grid rasterized from the world's true geometry. A map built by ``duckiesim map``
has PREFIX.json beside it with the noise of the laser that built it and its measured surface error.

A world made from a map (``--world MAP.yaml``, ``world_from_map``) is that map's occupied cells,
exactly: localizing in it against the same map (by default, or ``--map`` naming the same file),
the map is exact for that world whatever made it. Its grid says so (convention "cells": the
points for matching sit on the cell faces) and it carries no laser and no surface error: the
pull-backs meant for laser-built maps (half a cell for "overlap" grids, one range stddev for the
laser's noise) would move every wall into the obstacle, 3.5 cm with 0.05 m cells.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from duckiesim import resources
from duckiesim.limits import MAX_JSON_BYTES
from duckiesim.localization.base import LocalizationMap
from duckiesim.maps import load_map

RASTERIZED_LABEL = "rasterized from the world's geometry"


def resolve_localization_map(map_path: str | None, world, laser_noise_stddev: float) -> LocalizationMap:
    """The map for a run. ``laser_noise_stddev``: assumed for the laser that built a map whose
    figures do not say (the run's own laser)."""
    from duckiesim.world import reference_grid

    if _is_world_map(map_path, world):  # a world made from a map, localized on that map
        return exact_map_of_world(world.source if map_path is None else str(map_path))
    if map_path is not None:
        label = str(map_path)
    else:
        shipped = resources.maps_dir() / f"{world.name}.yaml"
        if Path(world.source).resolve().parent == resources.worlds_dir().resolve() and shipped.is_file():
            label = str(shipped)
        else:
            return LocalizationMap(reference_grid(world, seen_from=world.spawn_map_T_base[:2]), RASTERIZED_LABEL)
    return load_localization_map(label, laser_noise_stddev)


def _is_world_map(map_path: str | None, world) -> bool:
    """The world was made from a map, and the localizer is given that same map file."""
    source = Path(world.source)
    if source.suffix not in (".yaml", ".yml"):
        return False
    if map_path is None:
        return True
    try:
        return Path(map_path).resolve() == source.resolve()
    except OSError:  # an unreadable path is load_map's to report
        return False


def exact_map_of_world(map_yaml: str) -> LocalizationMap:
    """The map a world was made from, for localizing in that world: its cells are the world's
    walls, so its grid has convention "cells", no laser built it, and its surfaces are exact."""
    grid = load_map(map_yaml, require_occupied=True)
    return LocalizationMap(dataclasses.replace(grid, convention="cells"), str(map_yaml),
                           built_by_laser_stddev_m=None, surface_stddev_m=0.0)


def load_localization_map(map_yaml: str, laser_noise_stddev: float | None) -> LocalizationMap:
    """A map file with the figures ``duckiesim map`` wrote beside it (PREFIX.json), where there
    are some; ``laser_noise_stddev``: assumed for the laser that built a map whose figures do not
    say (None: not known to be laser-built)."""
    grid = load_map(map_yaml, require_occupied=True)
    return LocalizationMap(grid, str(map_yaml),
                           built_by_laser_stddev_m=_map_figure(map_yaml, "laser_noise_stddev_m", laser_noise_stddev),
                           surface_stddev_m=_map_figure(map_yaml, "surface_points_stddev_m", None),
                           surface_offset_m=_map_figure(map_yaml, "surface_offset_m", None, low=-1.0))


def _map_figure(map_yaml: str, key: str, default, low: float = 0.0):
    """A figure ``duckiesim map`` wrote beside a map (PREFIX.json), if there is one, in [low, 1) m."""
    figures = Path(map_yaml).with_suffix(".json")
    try:
        small = figures.is_file() and figures.stat().st_size <= MAX_JSON_BYTES
        value = json.loads(figures.read_text()).get(key) if small else None
    except (OSError, ValueError, AttributeError, RecursionError):  # not figures we wrote: none
        value = None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value < 1.0:
        return default  # a map's errors and its laser's noise are well under a metre
    return float(value)
