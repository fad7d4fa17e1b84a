"""One run: build the robot and world, drive, sense, localize, and write the results.

Everything a user can get wrong is checked before ``--out`` is touched; result files are written
whole at the end (or at an interrupt, for the part that ran).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from duckiesim import config as configuration
from duckiesim import interrupts, laser_effects, outputs, preflight, se2, tum
from duckiesim.config import RunConfig
from duckiesim.errors import ConfigError, DuckiesimError, caused_by_interrupt
from duckiesim.events import KidnapEvent, events_from_config
from duckiesim.localization import registry
from duckiesim.localization.base import (HEALTH_STATES, Drawables, Estimate, LocalizationMap, Localizer,
                                         LocalizerContext, Measurement, SensorDescription)
from duckiesim.map_source import resolve_localization_map
from duckiesim.metrics import (collision_metrics, cpu_metrics, health_metrics, kidnap_metrics, relative_drift,
                               recorded_path_metrics, trajectory_metrics)
from duckiesim.robot import RobotDescription, load_robot
from duckiesim.sim import Simulation
from duckiesim.trajectories import Driver, RecordedPathDriver, RouteDriver, bump_driver, make_driver
from duckiesim.viz import NullViz, Viz
from duckiesim.world import World, build_world, clear_distance_ahead, draw_world_changes


class _Column:
    """A growing array, appended one row at a time into a preallocated chunk; full chunks go to an
    anonymous temporary file, so a long run's memory stays flat (an hour at 40 Hz is 144,000
    scans) and the arrays are read back once, at the end."""

    CHUNK = 4096

    def __init__(self, row_shape=(), dtype=float):
        self.row_shape, self.dtype = tuple(row_shape), np.dtype(dtype)
        self._spilled = 0  # rows in the file
        self._file = None
        self._current = np.empty((self.CHUNK, *self.row_shape), self.dtype)
        self._used = 0
        self._cache = None

    def append(self, row) -> None:
        self._current[self._used] = row
        self._used += 1
        self._cache = None
        if self._used == self.CHUNK:
            if self._file is None:
                self._file = tempfile.TemporaryFile(prefix="duckiesim-log-")
            self._file.seek(0, 2)
            self._file.write(self._current.tobytes())
            self._spilled += self.CHUNK
            self._used = 0

    def __len__(self) -> int:
        return self._spilled + self._used

    def array(self) -> np.ndarray:
        if self._cache is None:
            parts = []
            if self._file is not None:
                self._file.seek(0)
                parts.append(np.fromfile(self._file, self.dtype, self._spilled * max(1, int(np.prod(self.row_shape))))
                             .reshape(self._spilled, *self.row_shape))
            parts.append(self._current[:self._used])
            self._cache = np.concatenate(parts)
        return self._cache


class RunLog:
    """Per-scan records of one run. A scan's records are appended together (``append``); each
    attribute reads as an array (N, ...)."""

    def __init__(self, beams: int = 0):
        self._columns = {"stamps": _Column(), "map_T_base": _Column((3,)), "odom_T_base": _Column((3,)),
                         "map_T_laser": _Column((3,)), "ranges": _Column((beams,), np.float32),
                         "estimates": _Column((3,)), "covariances": _Column((3, 3)), "corrected": _Column((), bool),
                         "health": _Column((), np.uint8), "localizer_cpu_s": _Column(), "touching": _Column((), bool)}
        self.first_touched = ""  # the first obstacle the robot touched

    def append(self, frame, estimate, save_scans: bool, cpu_s: float | None = None) -> None:
        columns = self._columns
        columns["stamps"].append(frame.stamp)
        columns["map_T_base"].append(frame.map_T_base)
        columns["odom_T_base"].append(frame.odom_T_base)
        columns["touching"].append(bool(frame.touching))
        if frame.touching and not self.first_touched:
            self.first_touched = frame.touching
        if save_scans:
            columns["ranges"].append(frame.ranges)
            columns["map_T_laser"].append(frame.map_T_laser)
        if estimate is not None:
            columns["estimates"].append(estimate.map_T_base)
            columns["covariances"].append(estimate.covariance)
            columns["corrected"].append(bool(estimate.corrected))
            columns["health"].append(HEALTH_STATES.index(estimate.health))
            columns["localizer_cpu_s"].append(np.nan if cpu_s is None else cpu_s)

    def __len__(self) -> int:
        return len(self._columns["stamps"])

    @property
    def has_estimates(self) -> bool:
        return len(self._columns["estimates"]) > 0

    def __getattr__(self, name: str) -> np.ndarray:
        columns = self.__dict__.get("_columns", {})
        if name not in columns:
            raise AttributeError(name)
        if name == "health":
            return np.array(HEALTH_STATES)[columns["health"].array()]
        return columns[name].array()


@dataclass
class RunResult:
    config: RunConfig
    log: RunLog
    metrics: dict
    interrupted: bool
    out: Path | None


def one_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0]}" if text else type(error).__name__


class LocalizerFaults:
    """A localizer step that raises or returns something malformed costs that scan its estimate
    (the last one is held, "lost"), is counted and reported; the run goes on."""

    def __init__(self):
        self.count = 0
        self.first = None
        self._last = None

    def step(self, localizer, measurement: Measurement) -> Estimate:
        try:
            estimate = localizer.step(measurement)
            _check_estimate(estimate)
        except Exception as error:  # noqa: BLE001
            self.count += 1
            if self.first is None:
                self.first = f"at {measurement.stamp:.3f} s: {one_line(error)}"
                logging.getLogger(__name__).warning("localizer fault %s (counted; the run goes on)", self.first)
            if self._last is None:
                return Estimate(np.zeros(3), np.diag([1e6, 1e6, np.pi ** 2]), False, "lost")
            return Estimate(self._last.map_T_base, self._last.covariance, False, "lost")
        self._last = estimate
        return estimate

    def metrics(self) -> dict:
        return {"localizer_faults": self.count, "localizer_first_fault": self.first}


def _check_estimate(estimate) -> None:
    if not isinstance(estimate, Estimate):
        raise TypeError(f"step returned {type(estimate).__name__}, not an Estimate")
    pose, covariance = np.asarray(estimate.map_T_base, dtype=float), np.asarray(estimate.covariance, dtype=float)
    if pose.shape != (3,) or covariance.shape != (3, 3):
        raise ValueError(f"estimate shapes {pose.shape} and {covariance.shape}, not (3,) and (3, 3)")
    if not (np.isfinite(pose).all() and np.isfinite(covariance).all()):
        raise ValueError("estimate is not finite")
    if estimate.health not in HEALTH_STATES:
        raise ValueError(f"health {estimate.health!r} is not one of {', '.join(HEALTH_STATES)}")


@dataclass
class Setup:
    """Everything a run needs, checked and built before anything is written."""

    config: RunConfig
    robot: RobotDescription
    world: World
    simulation: Simulation
    driver: Driver
    sensor: SensorDescription
    localizer: Localizer | None
    localizer_name: str
    localization_map: LocalizationMap | None
    events: list = field(default_factory=list)
    faults: LocalizerFaults = field(default_factory=LocalizerFaults)

    def odometry_in_map(self, log: "RunLog") -> np.ndarray:
        """(N, 3) odometry in the map frame, anchored at the true start like a ROS odom frame
        whose origin is where the robot was switched on."""
        start = self.world.spawn_map_T_base
        return np.array([se2.compose(start, pose) for pose in log.odom_T_base]).reshape(-1, 3)


def _localizer_name(localizer) -> str:
    """How metrics.json and config.yaml name a localizer object handed in from Python."""
    kind = localizer if isinstance(localizer, type) else type(localizer)
    return getattr(localizer, "name", None) or f"{kind.__module__}:{kind.__qualname__}"


def _initial_pose(config: RunConfig, world: World) -> np.ndarray | None:
    if config.initial_pose == "unknown":
        return None
    return world.spawn_map_T_base if config.initial_pose is None else np.array(config.initial_pose, dtype=float)


def localizer_settings(config: RunConfig, factory):
    """The settings a localizer gets: the run's, with localizer_options typed by the factory's
    ``Config`` dataclass when it declares one (unknown keys are errors there too)."""
    options_type = getattr(factory, "Config", None)
    if options_type is None or not dataclasses.is_dataclass(options_type):
        return config
    options = configuration.from_dict(options_type, config.localizer_options, "localizer_options")
    return dataclasses.replace(config, localizer_options=options)


def build_localizer(config: RunConfig, robot: RobotDescription, world: World, sensor: SensorDescription,
                    rng: np.random.Generator, localizer=None):
    """(localizer, name, map) for a run: ``localizer`` as given (an object with ``step``, or a
    factory taking a LocalizerContext), else the one ``config.localizer`` names."""
    if localizer is None and config.localizer == registry.NONE:
        return None, registry.NONE, None
    if localizer is not None and hasattr(localizer, "step") and not isinstance(localizer, type):
        return localizer, _localizer_name(localizer), None
    factory = localizer if localizer is not None else registry.factory(config.localizer)
    name = _localizer_name(factory) if localizer is not None else config.localizer
    localization_map = resolve_localization_map(config.map, world, robot.laser.noise_stddev)
    context = LocalizerContext(sensor=sensor, map=localization_map, initial_map_T_base=_initial_pose(config, world),
                               initial_odom_T_base=np.zeros(3), settings=localizer_settings(config, factory),
                               rng=rng.spawn(1)[0], name=name)
    try:
        built = factory(context)
    except DuckiesimError:
        raise
    except Exception as error:  # noqa: BLE001  (a plug-in that cannot start is the user's to fix: one line)
        if caused_by_interrupt(error):
            raise
        raise ConfigError(f"localizer {name!r} could not be built: {one_line(error)}") from None
    return built, name, localization_map


def _route_xy(driver) -> np.ndarray | None:
    """The polyline a scripted driver follows (closed if it loops); None for a person driving."""
    path = getattr(driver, "path", None)
    if path is None:
        return None
    return np.vstack([path, path[:1]]) if getattr(driver.route, "loop", False) else np.asarray(path)


def _keep_clear_xy(config: RunConfig, world: World) -> np.ndarray:
    """Where the robot will be besides its route: the start and a kidnap's given target."""
    points = [world.spawn_map_T_base[:2]]
    if config.kidnap is not None and config.kidnap.to is not None:
        points.append(np.asarray(config.kidnap.to[:2], dtype=float))
    return np.array(points, dtype=float)


def planned_driver(world: World, robot: RobotDescription, goal=None):
    """A path planned for this robot through the world's free space: to ``goal``, or (None) an
    exploration tour its laser sees the reachable free space from (duckiesim.planner)."""
    from duckiesim import planner
    from duckiesim.maps import load_map
    from duckiesim.trajectories import PurePursuit, Route
    from duckiesim.world import reference_grid

    grid = load_map(world.source) if Path(world.source).suffix in (".yaml", ".yml") else \
        reference_grid(world, resolution=planner.PLAN_RESOLUTION_M)
    start = world.spawn_map_T_base[:2]
    try:
        if goal is not None:
            points = planner.path_to_goal(grid, start, goal, robot.swept_radius_m)
        else:
            points = planner.exploration_tour(grid, start, robot.swept_radius_m, robot.laser.range_max)
    except planner.PlanningError as error:
        raise ConfigError(f"{'goal' if goal is not None else 'trajectory explore'} in {world.source}: {error}") from None
    route = Route(waypoints=tuple(map(tuple, points)), loop=False, frame="map")
    length = float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum()) if len(points) > 1 else 0.0
    logging.getLogger(__name__).info("planned %s: %.1f m, about %.0f s at %g m/s",
                                     "path to the goal" if goal is not None else "exploration tour", length,
                                     length / route.speed, route.speed)
    return PurePursuit(points, route)


def robot_for(config: RunConfig) -> RobotDescription:
    """The run's robot: its description expanded, its laser as the sensor profile and rate say."""
    robot = load_robot(config.robot, config.robot_args, {k: Path(v) for k, v in config.packages.items()},
                       config.laser)
    laser = laser_effects.profile(config.sensor_profile).apply(robot.laser)
    if config.laser_rate_hz is not None:  # scans kept at this rate (a logger's, say), not the sensor's
        laser = dataclasses.replace(laser, update_rate=config.laser_rate_hz)
    return dataclasses.replace(robot, laser=laser)


def prepare(config: RunConfig, driver: Driver | None = None, localizer=None) -> Setup:
    """Build everything a run needs and check what only the parts together can tell (the
    duration against the laser, a kidnap's target): every fault is found here, before any file."""
    robot = robot_for(config)
    effects = laser_effects.resolve_effects(config.sensor_profile, config.laser_effects)
    preflight.check_duration(config, robot.laser)
    start = None if config.start is None else np.array(config.start, dtype=float)
    if driver is None and config.goal is None and not config.teleop:
        from duckiesim.trajectories import recorded_path

        driver = recorded_path(config.trajectory)  # a recorded trajectory starts where it did
        if driver is not None:
            driver.axle_x = robot.axle_x
            if start is None:
                start = driver.pose_at(0)
    changes = (config.world_changes.remove, config.world_changes.add)
    people = config.world_changes.people
    extras = {"move_geoms": config.world_changes.move, "people": people.count if people else 0,
              "person_radius": people.radius_m if people else 0.2, "doors": config.world_changes.doors}
    rng = np.random.default_rng(config.seed)
    start_index = None
    if config.random_start and isinstance(driver, RecordedPathDriver):
        start_index = driver.random_index(rng)
        start = driver.pose_at(start_index)
        driver.resume_at(start_index)
    elif config.random_start:
        if driver is not None or config.trajectory in ("square", "figure8"):
            raise ConfigError("random_start needs a route in the map frame (explore or a waypoint file)")
        probe = build_world(robot, config.world, None, *changes)
        route_driver = make_driver(config.trajectory, probe.spawn_map_T_base, probe.routes, probe.source)
        if route_driver.route.frame != "map":
            raise ConfigError("random_start needs a route in the map frame (explore or a waypoint file)")
        start_index = route_driver.random_index(rng)
        start = route_driver.pose_at(start_index)
    world = build_world(robot, config.world, start, *changes, **extras)
    preflight.check_kidnap(config, robot)
    if driver is None and (config.goal is not None or (config.trajectory == "explore" and "explore" not in world.routes)):
        driver = planned_driver(world, robot, config.goal)
    elif driver is None and config.trajectory == "bump":
        if robot.footprint_xy is None:
            raise ConfigError(f"trajectory bump: robot '{robot.name}' has no box collision to drive into a wall with")
        driver = bump_driver(clear_distance_ahead(world, robot.footprint_xy, world.spawn_map_T_base))
    elif driver is None:
        driver = make_driver(config.trajectory, world.spawn_map_T_base, world.routes, world.source)
        if start_index is not None:
            driver.resume_at(start_index)
    warning = preflight.route_clearance_warning(world, robot, _route_xy(driver), config.trajectory)
    if warning is not None:
        logging.getLogger(__name__).warning("%s", warning)
    if config.world_changes.drawn:  # random clutter and removals, kept off the route
        world = build_world(robot, config.world, start, *draw_world_changes(
            world, config.world_changes, config.seed, _route_xy(driver), _keep_clear_xy(config, world)), **extras)
    crowd = None
    if people is not None and people.count:
        from duckiesim.crowd import Crowd
        from duckiesim.world import reference_grid

        crowd = Crowd.place(reference_grid(world, resolution=0.05), world.spawn_map_T_base[:2], people.count,
                            people.speed_m_s, people.radius_m, people.keep_away_m, config.seed)
    doors = None
    if config.world_changes.doors:
        from duckiesim.doors import DoorTimetable

        doors = DoorTimetable.of(config.world_changes.doors, hold_open_m=world.robot_reach_m + 0.2)
    simulation = Simulation(world, robot, rng, config.simulation, effects, crowd, doors)
    events = events_from_config(config)
    if any(isinstance(event, KidnapEvent) and event.to is None for event in events) \
            and not isinstance(driver, RouteDriver):
        raise ConfigError("a random kidnap needs a scripted trajectory")
    sensor = SensorDescription.from_laser(robot.laser, robot.base_T_laser, robot.laser_mirrored,
                                          simulation.lidar.beam_times(), effects.range_noise_per_m)
    built, name, localization_map = build_localizer(config, robot, world, sensor, rng, localizer)
    return Setup(config, robot, world, simulation, driver, sensor, built, name, localization_map, events)


NOTHING_TO_DRAW = Drawables()


def execute(setup: Setup, viz: Viz | None = None, progress: bool = True, realtime: bool = False,
            on_step=None) -> tuple[RunLog, bool, float]:
    """The loop: fire due events, drive, step to the next scan, localize, log. Returns (log,
    interrupted, wall s). ``realtime`` paces simulated time to the wall clock (a person driving);
    ``on_step(index, frame, estimate)`` is called after each scan (mapping builds on it)."""
    from tqdm import tqdm

    viz = viz or NullViz()
    config, simulation, driver, localizer = setup.config, setup.simulation, setup.driver, setup.localizer
    log = RunLog(setup.sensor.beams)
    period = setup.robot.laser.period
    total_scans = int(round(config.duration / period))
    viz.log_world(setup.world, setup.robot, localizer.drawables() if localizer is not None else NOTHING_TO_DRAW)
    pending = list(setup.events)
    interrupted = False
    stop_on_collision = config.on_collision == "stop" and isinstance(driver, RouteDriver)
    wall_start = time.perf_counter()
    bar = tqdm(total=total_scans, unit="scan", delay=2.0, disable=not progress, leave=False,
               desc=f"run {setup.world.name}")
    with interrupts.deferred() as stop:  # a signal stops the loop between scans
        try:
            map_T_base = simulation.map_T_base()
            previous_stamp = simulation.time
            for index in range(total_scans):
                while pending and pending[0].at <= simulation.time + period:
                    pending.pop(0).apply(simulation, driver)
                    map_T_base = simulation.map_T_base()
                v, w = driver.command(simulation.time, map_T_base)
                simulation.set_cmd_vel(v, w)
                frame = simulation.advance_to_next_scan()
                estimate = cpu_s = None
                if localizer is not None:
                    measurement = Measurement(stamp=frame.stamp, dt=frame.stamp - previous_stamp, ranges=frame.ranges,
                                              sensor=setup.sensor, odom_T_base=frame.odom_T_base, cmd_vel=(v, w))
                    began = time.process_time()
                    estimate = setup.faults.step(localizer, measurement)
                    cpu_s = time.process_time() - began
                previous_stamp = frame.stamp
                map_T_base = frame.map_T_base
                log.append(frame, estimate, config.save_scans, cpu_s)  # all of a scan or none of it
                drawn = localizer is not None and viz.draws_localizer
                drawables = localizer.drawables() if drawn else NOTHING_TO_DRAW
                viz.log_step(index, frame, estimate, drawables)
                if on_step is not None:
                    on_step(index, frame, estimate)
                bar.update()
                if realtime:
                    delay = wall_start + frame.stamp - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
                if stop.requested:
                    interrupted = True
                    break
                if driver.finished and not driver.keep_running:
                    break
                if frame.touching and stop_on_collision:
                    break  # a scripted driver would push on against it: the run ends, and says so
        except KeyboardInterrupt:  # raised by code in the loop (a driver, a callback)
            interrupted = True
        finally:
            bar.close()
    return log, interrupted, time.perf_counter() - wall_start


def summarize(setup: Setup, log: RunLog, wall_seconds: float) -> dict:
    config = setup.config
    sim_seconds = float(log.stamps[-1]) if len(log) else 0.0
    period = setup.robot.laser.period
    stops_on_collision = config.on_collision == "stop" and isinstance(setup.driver, RouteDriver)
    collided = stops_on_collision and len(log) > 0 and bool(log.touching[-1])
    metrics = {
        "seed": config.seed,
        "world": setup.world.name,
        "localizer": setup.localizer_name,
        "scans": len(log.stamps),
        "sim_seconds": sim_seconds,
        "requested_seconds": config.duration,
        # the driver finished (a route without a loop), or the robot hit something, before the duration asked for
        "ended_early": bool((setup.driver.finished or collided) and sim_seconds < config.duration - period / 2),
        "ended_by_collision": bool(collided),
        "wall_seconds": wall_seconds,
        "realtime_factor": sim_seconds / wall_seconds if wall_seconds > 0 else None,
    }
    metrics.update(collision_metrics(np.array(log.stamps), np.array(log.touching), period, log.first_touched))
    if len(log):
        true = np.array(log.map_T_base)
        odom_in_map = np.array(log.odom_T_base)
        drift = relative_drift(true, odom_in_map)
        metrics.update({f"odometry_{key}": value for key, value in drift.items()})
    if log.has_estimates:
        metrics.update(trajectory_metrics(np.array(log.stamps), np.array(log.map_T_base), np.array(log.estimates),
                                          np.array(log.covariances), np.array(log.corrected)))
        metrics.update(setup.localizer.counters())
        metrics.update(setup.faults.metrics())
        metrics.update(cpu_metrics(log.localizer_cpu_s, log.corrected, sim_seconds))
        stamps, true, estimates = np.array(log.stamps), np.array(log.map_T_base), np.array(log.estimates)
        metrics.update(health_metrics(stamps, true, estimates, np.array(log.health)))
        if config.kidnap is not None:
            metrics.update(kidnap_metrics(stamps, true, estimates, np.array(log.health), config.kidnap.at))
        elif isinstance(setup.driver, RecordedPathDriver):  # (a kidnap moves the run to another instant of it)
            metrics.update(_recorded_path_metrics(setup, stamps, true, estimates))
    return metrics


RECORDED_PATH_STREAM = 7  # the reference errors' draws: a generator of their own, from the run's seed


def _recorded_path_metrics(setup: Setup, stamps, true, estimates) -> dict:
    """A run along a recorded path scored at the recording's instants, as a replay of it would be."""
    from duckiesim.replay import REFERENCE_STDDEV_M

    driver = setup.driver
    instants = driver.stamps - driver.offset
    instants = instants[instants >= 0.0]
    rng = np.random.default_rng([setup.config.seed, RECORDED_PATH_STREAM])
    # a reference's 2 cm is its error's rms in the plane: GMapping's sub-cell error on its 5 cm grid,
    # 5 / sqrt(12) = 1.4 cm per axis (replay adds the 2 cm to each axis' variance, a bound for the NEES)
    return recorded_path_metrics(stamps, true, estimates, instants, setup.robot.laser.period / 2,
                                 REFERENCE_STDDEV_M / math.sqrt(2.0), rng)


def write_outputs(setup: Setup, log: RunLog, metrics: dict, out: Path, report: bool = True,
                  stop: interrupts.Stop | None = None) -> None:
    """Every file of a run, each written whole, metrics.json last: a signal during the writing
    (``stop``) marks the run interrupted there, and no file is lost to it."""
    out.mkdir(parents=True, exist_ok=True)
    stamps = np.array(log.stamps, dtype=float)
    tum.write_tum(out / "groundtruth.tum", stamps, np.array(log.map_T_base).reshape(-1, 3))
    tum.write_tum(out / "odometry.tum", stamps, setup.odometry_in_map(log))
    if log.has_estimates:
        tum.write_tum(out / "estimate.tum", stamps, np.array(log.estimates))
        outputs.write_npz(out / "estimate.npz", stamps=stamps, poses=np.array(log.estimates),
                          covariances=np.array(log.covariances), corrected=np.array(log.corrected, dtype=bool),
                          health=np.array(log.health, dtype="U9"))
    if setup.config.save_scans:
        laser = setup.robot.laser
        outputs.write_npz(out / "scans.npz", stamps=stamps, ranges=np.array(log.ranges, dtype=np.float32),
                          angle_min=laser.angle_min, angle_increment=laser.angle_increment,
                          range_min=laser.range_min, range_max=laser.range_max,
                          laser_poses=np.array(log.map_T_laser).reshape(-1, 3),
                          # each beam's instant relative to its scan's stamp (zeros: an instant scan)
                          beam_times=(np.zeros(laser.samples) if setup.sensor.beam_times is None
                                      else np.asarray(setup.sensor.beam_times)))
    resolved = configuration.to_dict(setup.config)
    resolved["localizer"] = setup.localizer_name  # a localizer handed in from Python, by name
    outputs.write_yaml(out / "config.yaml", resolved)
    if report and len(log):
        from duckiesim.report import write_report

        write_report(out / "report.png", setup, log)
    if stop is not None and stop.requested:
        metrics["interrupted"] = True
    outputs.write_json(out / "metrics.json", metrics)


def run(config: RunConfig, out: Path | None = None, viz: Viz | None = None, progress: bool = True,
        driver: Driver | None = None, realtime: bool = False, localizer=None, overwrite: bool = False,
        bag: Path | None = None) -> RunResult:
    """One run. ``driver``: drive with this instead of ``config.trajectory``; ``localizer``: localize
    with this object (or factory of a LocalizerContext) instead of ``config.localizer``. ``out``
    may not hold another run's results unless ``overwrite`` (which removes them first), and only
    one run writes to it at a time; ``bag``: a new ROS 2 bag folder (see run_setup)."""
    if bag is not None:
        from duckiesim.bagwriter import check_bag_path

        check_bag_path(bag)
    return run_setup(prepare(config, driver, localizer), out, viz, progress, realtime, overwrite, bag)


def run_setup(setup: Setup, out: Path | None = None, viz: Viz | None = None, progress: bool = True,
              realtime: bool = False, overwrite: bool = False, bag: Path | None = None) -> RunResult:
    """``run`` of a prepared setup (the command line prepares first, so that a fault opens no
    recording). ``bag``: also stream a ROS 2 bag there (duckiesim.bagwriter), closed whole when the
    loop ends, before the result files."""

    def loop():
        if bag is None:
            return execute(setup, viz, progress, realtime)
        from duckiesim import bagwriter

        recorder = bagwriter.recorder_for_run(bag, setup)
        return bagwriter.recording(recorder, lambda: execute(setup, viz, progress, realtime, on_step=recorder.on_step))

    log, metrics, interrupted = loop_and_write(
        out, RESULT_FILES, overwrite, viz, loop,
        lambda log, wall_seconds: summarize(setup, log, wall_seconds),
        lambda log, metrics, folder, stop: write_outputs(setup, log, metrics, folder, stop=stop))
    return RunResult(setup.config, log, metrics, interrupted, Path(out) if out else None)


def loop_and_write(out: Path | None, result_files: tuple[str, ...], overwrite: bool, viz: Viz | None,
                   loop, summarize_records, write_records):
    """What a run and a replay share: hold ``out`` (a previous result refused unless ``overwrite``),
    run ``loop() -> (records, interrupted, wall s)``, summarize, close the viewer and write the files,
    a signal from the loop's end to the last file marking the result interrupted. Returns
    (records, metrics, interrupted)."""
    with contextlib.ExitStack() as stack:
        if out is not None:
            stack.enter_context(outputs.claim_run_folder(Path(out), result_files, overwrite))
        stop = stack.enter_context(interrupts.deferred())  # from the loop's end to the last file
        records, interrupted, wall_seconds = loop()
        metrics = summarize_records(records, wall_seconds)
        metrics["interrupted"] = interrupted
        if viz is not None:
            viz.close()
        if out is not None:
            write_records(records, metrics, Path(out), stop)
        interrupted = interrupted or stop.requested
        metrics["interrupted"] = interrupted
    return records, metrics, interrupted


RESULT_FILES = ("groundtruth.tum", "odometry.tum", "estimate.tum", "estimate.npz", "scans.npz", "metrics.json",
                "config.yaml", "report.png")
