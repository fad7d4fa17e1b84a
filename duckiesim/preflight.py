"""Everything a run or a map would find wrong, found before any work or any file: the robot,
the world, the start, the route, the map, the localizer and its options (all built by
``runner.prepare``, nothing stepped), then what only they together can tell: the duration
against the laser's period, the mapping grid and the returns a map keeps.
"""

from __future__ import annotations

import dataclasses

from duckiesim import limits
from duckiesim.config import RunConfig
from duckiesim.errors import ConfigError


def check_duration(config: RunConfig, laser) -> None:
    """At least one scan; at most limits.MAX_RUN_SCANS of them (and, with --save-scans, at most
    limits.MAX_SAVED_RANGES ranges to keep)."""
    if config.duration < laser.period - 1e-12:
        raise ConfigError(f"duration {config.duration:g} s is shorter than one laser period ({laser.period:g} s at "
                          f"{laser.update_rate:g} Hz): the run would have no scan to write")
    scans = config.duration * laser.update_rate
    if scans > limits.MAX_RUN_SCANS:
        raise ConfigError(f"duration {config.duration:g} s at {laser.update_rate:g} Hz is {scans:.3g} scans, more "
                          f"than {limits.MAX_RUN_SCANS:.3g} (10 days at 40 Hz): shorten the duration or lower the "
                          f"laser rate")
    ranges = scans * laser.samples
    if config.save_scans and ranges > limits.MAX_SAVED_RANGES:
        raise ConfigError(f"save_scans: {scans:.3g} scans of {laser.samples} beams are {ranges * 4 / 1e9:.1f} GB of "
                          f"ranges, more than {limits.MAX_SAVED_RANGES * 4 / 1e9:g} GB: shorten the duration or do "
                          f"not save the scans")


def check_kidnap(config: RunConfig, robot) -> None:
    """A kidnap to a given pose must not put the robot inside an obstacle."""
    from duckiesim.errors import WorldError
    from duckiesim.world import build_world

    if config.kidnap is None or config.kidnap.to is None:
        return
    try:
        build_world(robot, config.world, config.kidnap.to, config.world_changes.remove, config.world_changes.add)
    except WorldError as error:
        message = str(error)
        if "puts the robot inside" not in message:
            raise
        x, y, yaw = config.kidnap.to
        raise ConfigError(f"kidnap.to {x:g},{y:g},{yaw:g}{message[message.index(' puts the robot'):]}") from None


def check_map(config: RunConfig, driver=None) -> None:
    """What ``mapmaker.build_map`` would refuse, without driving."""
    from duckiesim.mapmaker import check_returns, grid_extent
    from duckiesim.runner import prepare

    setup = prepare(dataclasses.replace(config, localizer="none"), driver)
    check_duration(config, setup.robot.laser)
    grid_extent(setup, config.mapping)
    check_returns(config, setup.robot.laser, config.mapping)


def route_clearance_warning(world, robot, path_map, trajectory: str) -> str | None:
    """A warning when the route passes closer to the world's obstacles than the robot's body
    reaches from its root link (its collision geometry, ``robot.body_radius_m``): a bigger robot
    than the route was drawn for touches the walls."""
    import numpy as np

    from duckiesim.maps import signed_distance
    from duckiesim.world import obstacle_shapes

    if path_map is None or not len(path_map) or not world.obstacles or not robot.body_radius_m > 0:
        return None
    polygons, circles = obstacle_shapes(world.obstacles)
    distances = signed_distance(np.asarray(path_map, dtype=float), polygons, circles)
    closest = int(np.argmin(distances))
    needed = robot.body_radius_m
    if distances[closest] >= needed:
        return None
    x, y = path_map[closest]
    return (f"trajectory '{trajectory}' passes {max(distances[closest], 0.0):.2f} m from an obstacle at ({x:.2f}, "
            f"{y:.2f}) in {world.source}; robot '{robot.name}' reaches {robot.body_radius_m:.2f} m from its "
            f"{robot.root_link}: it will touch it (a route with more room, or another start)")
