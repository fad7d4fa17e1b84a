"""One run: build the robot and world, drive, sense, localize, and write the results.

Everything a user can get wrong is checked before ``--out`` is touched; result files are written
whole at the end (or at an interrupt, for the part that ran).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from duckiesim import config as configuration
from duckiesim import outputs, se2, tum
from duckiesim.config import RunConfig
from duckiesim.drive import EncoderNoise
from duckiesim.errors import ConfigError
from duckiesim.metrics import health_metrics, kidnap_metrics, relative_drift, trajectory_metrics
from duckiesim.robot import RobotDescription, load_robot
from duckiesim.sim import SimConfig, Simulation
from duckiesim.trajectories import Driver, make_driver
from duckiesim.viz import NullViz, Viz
from duckiesim.world import World, build_world


@dataclass
class RunLog:
    """Per-scan arrays of one run, grown as it goes."""

    stamps: list = field(default_factory=list)
    map_T_base: list = field(default_factory=list)
    odom_T_base: list = field(default_factory=list)
    map_T_laser: list = field(default_factory=list)
    ranges: list = field(default_factory=list)
    estimates: list = field(default_factory=list)
    covariances: list = field(default_factory=list)
    corrected: list = field(default_factory=list)
    health: list = field(default_factory=list)


@dataclass
class RunResult:
    config: RunConfig
    log: RunLog
    metrics: dict
    interrupted: bool
    out: Path | None


@dataclass
class Setup:
    """Everything a run needs, checked and built before anything is written."""

    config: RunConfig
    robot: RobotDescription
    world: World
    simulation: Simulation
    driver: Driver
    localizer: object | None

    def odometry_in_map(self, log: "RunLog") -> np.ndarray:
        """(N, 3) odometry in the map frame, anchored at the true start like a ROS odom frame
        whose origin is where the robot was switched on."""
        start = self.world.spawn_map_T_base
        return np.array([se2.compose(start, pose) for pose in log.odom_T_base]).reshape(-1, 3)


KIDNAP_MIN_DISTANCE_M = 2.0


def _kidnap_target(kidnap, driver, map_T_base, rng) -> np.ndarray:
    """Where a kidnapped robot is put: as given, or a random point of its path far from here."""
    if kidnap.to is not None:
        return np.array(kidnap.to, dtype=float)
    if not hasattr(driver, "random_index"):
        raise ConfigError("a random kidnap needs a scripted trajectory")
    index = driver.random_index(rng, map_T_base, KIDNAP_MIN_DISTANCE_M)
    driver.resume_at(index)
    return driver.pose_at(index)


def prepare(config: RunConfig, driver: Driver | None = None) -> Setup:
    robot = load_robot(config.robot, config.robot_args, {k: Path(v) for k, v in config.packages.items()})
    start = None if config.start is None else np.array(config.start, dtype=float)
    changes = (config.world_changes.remove, config.world_changes.add)
    rng = np.random.default_rng(config.seed)
    start_index = None
    if config.random_start:
        if driver is not None or config.trajectory in ("square", "figure8"):
            raise ConfigError("random_start needs a route in the map frame (explore or a waypoint file)")
        probe = build_world(robot, config.world, None, *changes)
        route_driver = make_driver(config.trajectory, probe.spawn_map_T_base, probe.routes, probe.source)
        if route_driver.route.frame != "map":
            raise ConfigError("random_start needs a route in the map frame (explore or a waypoint file)")
        start_index = route_driver.random_index(rng)
        start = route_driver.pose_at(start_index)
    world = build_world(robot, config.world, start, *changes)
    encoders = config.simulation.encoders
    sim_config = SimConfig(config.simulation.wheel_acceleration,
                           EncoderNoise(encoders.noise_stddev_per_rad, encoders.slip))
    simulation = Simulation(world, robot, rng, sim_config)
    if driver is None:
        driver = make_driver(config.trajectory, world.spawn_map_T_base, world.routes, world.source)
        if start_index is not None:
            driver.resume_at(start_index)
    localizer = None
    if config.localizer != "none":
        from duckiesim.localizer import make_localizer

        localizer = make_localizer(config, robot, world)
    return Setup(config, robot, world, simulation, driver, localizer)


def execute(setup: Setup, viz: Viz | None = None, progress: bool = True, realtime: bool = False,
            on_step=None) -> tuple[RunLog, bool, float]:
    """The loop: drive, step to the next scan, localize, log. Returns (log, interrupted, wall s)."""
    from tqdm import tqdm

    viz = viz or NullViz()
    config, simulation, driver, localizer = setup.config, setup.simulation, setup.driver, setup.localizer
    log = RunLog()
    period = setup.robot.laser.period
    total_scans = int(round(config.duration / period))
    viz.log_world(setup.world, setup.robot, localizer)
    interrupted = False
    wall_start = time.perf_counter()
    bar = tqdm(total=total_scans, unit="scan", delay=2.0, disable=not progress, leave=False,
               desc=f"run {setup.world.name}")
    try:
        frame = None
        map_T_base = simulation.map_T_base()
        kidnap = config.kidnap
        for index in range(total_scans):
            if kidnap is not None and simulation.time < kidnap.at <= simulation.time + period:
                simulation.teleport(_kidnap_target(kidnap, driver, map_T_base, simulation.rng))
                map_T_base = simulation.map_T_base()
            v, w = driver.command(simulation.time, map_T_base)
            simulation.set_cmd_vel(v, w)
            frame = simulation.advance_to_next_scan()
            map_T_base = frame.map_T_base
            log.stamps.append(frame.stamp)
            log.map_T_base.append(frame.map_T_base)
            log.odom_T_base.append(frame.odom_T_base)
            if config.save_scans:
                log.ranges.append(frame.ranges)
                log.map_T_laser.append(frame.map_T_laser)
            estimate = localizer.step(frame, (v, w), period) if localizer is not None else None
            if estimate is not None:
                log.estimates.append(estimate.map_T_base)
                log.covariances.append(estimate.covariance)
                log.corrected.append(estimate.corrected)
                log.health.append(estimate.health)
            viz.log_step(index, frame, estimate)
            if on_step is not None:
                on_step(index, frame, estimate)
            bar.update()
            if realtime:
                delay = wall_start + frame.stamp - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            if driver.finished and not getattr(driver, "keep_running", False):
                break
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    return log, interrupted, time.perf_counter() - wall_start


def summarize(setup: Setup, log: RunLog, wall_seconds: float) -> dict:
    config = setup.config
    sim_seconds = float(log.stamps[-1]) if log.stamps else 0.0
    metrics = {
        "seed": config.seed,
        "world": setup.world.name,
        "localizer": config.localizer,
        "scans": len(log.stamps),
        "sim_seconds": sim_seconds,
        "wall_seconds": wall_seconds,
        "realtime_factor": sim_seconds / wall_seconds if wall_seconds > 0 else None,
    }
    if log.stamps:
        true = np.array(log.map_T_base)
        odom_in_map = np.array(log.odom_T_base)
        drift = relative_drift(true, odom_in_map)
        metrics.update({f"odometry_{key}": value for key, value in drift.items()})
    if log.estimates:
        metrics.update(trajectory_metrics(np.array(log.stamps), np.array(log.map_T_base), np.array(log.estimates),
                                          np.array(log.covariances), np.array(log.corrected)))
        metrics.update(setup.localizer.counters())
        stamps, true, estimates = np.array(log.stamps), np.array(log.map_T_base), np.array(log.estimates)
        metrics.update(health_metrics(stamps, true, estimates, np.array(log.health)))
        if config.kidnap is not None:
            metrics.update(kidnap_metrics(stamps, true, estimates, np.array(log.health), config.kidnap.at))
    return metrics


def write_outputs(setup: Setup, log: RunLog, metrics: dict, out: Path, report: bool = True) -> None:
    """Every file of a run, each written whole."""
    out.mkdir(parents=True, exist_ok=True)
    stamps = np.array(log.stamps, dtype=float)
    tum.write_tum(out / "groundtruth.tum", stamps, np.array(log.map_T_base).reshape(-1, 3))
    tum.write_tum(out / "odometry.tum", stamps, setup.odometry_in_map(log))
    if log.estimates:
        tum.write_tum(out / "estimate.tum", stamps, np.array(log.estimates))
        outputs.write_npz(out / "estimate.npz", stamps=stamps, poses=np.array(log.estimates),
                          covariances=np.array(log.covariances), corrected=np.array(log.corrected, dtype=bool),
                          health=np.array(log.health, dtype="U9"))
    if setup.config.save_scans:
        laser = setup.robot.laser
        outputs.write_npz(out / "scans.npz", stamps=stamps, ranges=np.array(log.ranges, dtype=np.float32),
                          angle_min=laser.angle_min, angle_increment=laser.angle_increment,
                          range_min=laser.range_min, range_max=laser.range_max,
                          laser_poses=np.array(log.map_T_laser).reshape(-1, 3))
    outputs.write_json(out / "metrics.json", metrics)
    outputs.write_yaml(out / "config.yaml", configuration.to_dict(setup.config))
    if report and log.stamps:
        from duckiesim.report import write_report

        write_report(out / "report.png", setup, log)


def run(config: RunConfig, out: Path | None = None, viz: Viz | None = None, progress: bool = True,
        driver: Driver | None = None, realtime: bool = False) -> RunResult:
    setup = prepare(config, driver)
    log, interrupted, wall_seconds = execute(setup, viz, progress, realtime)
    metrics = summarize(setup, log, wall_seconds)
    metrics["interrupted"] = interrupted
    if viz is not None:
        viz.close()
    if out is not None:
        write_outputs(setup, log, metrics, Path(out))
    return RunResult(config, log, metrics, interrupted, Path(out) if out else None)
