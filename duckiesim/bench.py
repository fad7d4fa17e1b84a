"""``duckiesim bench``: speed figures measured side by side in one process, as ratios where a
baseline exists (machines here are shared and noisy: ratios travel, absolute times do not).

Each figure is the median over repetitions; the JSON keeps the raw medians too.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import mujoco
import numpy as np

from duckiesim import outputs


def _median_us(function, repetitions: int) -> float:
    samples = []
    for _ in range(repetitions):
        start = time.perf_counter()
        function()
        samples.append(time.perf_counter() - start)
    return float(np.median(samples) * 1e6)


def _interleaved(functions: dict, repetitions: int, rounds: int = 5) -> dict:
    """Median microseconds of each function, measured in alternating rounds so drift hits all."""
    samples = {name: [] for name in functions}
    for _ in range(rounds):
        for name, function in functions.items():
            samples[name].append(_median_us(function, repetitions))
    return {name: float(np.median(values)) for name, values in samples.items()}


def bench_laser(quick: bool) -> dict:
    from duckiesim.robot import load_robot
    from duckiesim.sim import Simulation
    from duckiesim.world import build_world

    robot = load_robot()
    world = build_world(robot, "default")
    simulation = Simulation(world, robot, np.random.default_rng(0))
    model, data, lidar = simulation.model, simulation.data, simulation.lidar
    mujoco.mj_forward(model, data)
    world_T_laser = simulation.world_T_laser()
    samples = robot.laser.samples
    origin = world_T_laser[:3, 3].copy()
    vec = (lidar._directions_laser @ world_T_laser[:3, :3].T).ravel()
    geomid = np.zeros(samples, dtype=np.int32)
    dist = np.zeros(samples)
    geomgroup = lidar._geomgroup

    def raw():
        mujoco.mj_multiRay(model, data, origin, vec, geomgroup, True, -1, geomid, dist, None, samples,
                           robot.laser.range_max)

    single_id = np.zeros(1, dtype=np.int32)
    directions = vec.reshape(-1, 3)

    def python_loop():
        for direction in directions:
            mujoco.mj_ray(model, data, origin, direction, geomgroup, 1, -1, single_id)

    effects_scan = _effects_scan(robot)
    repetitions = 50 if quick else 300
    times = _interleaved({"duckiesim": lambda: lidar.scan(data, world_T_laser), "raw": raw,
                          "effects": effects_scan}, repetitions)
    loop_us = _median_us(python_loop, 3 if quick else 10)

    def physics_steps():
        for _ in range(100):
            mujoco.mj_step(model, data)

    step_us = _median_us(physics_steps, 5 if quick else 30) / 100
    return {
        "laser_scan_us": times["duckiesim"],
        "multiray_raw_us": times["raw"],
        "laser_vs_raw_ratio": times["duckiesim"] / times["raw"],
        # the 'realistic' profile (every effect on), a scan of a moving robot: cast, effects, encoding
        "laser_realistic_scan_us": times["effects"],
        "laser_realistic_vs_raw_ratio": times["effects"] / times["raw"],
        "mj_ray_python_loop_us": loop_us,
        "python_loop_vs_raw_ratio": loop_us / times["raw"],
        "physics_step_us": step_us,
        "beams": samples,
        "world_geoms": int(model.ngeom),
    }


def _effects_scan(robot):
    """One scan of the 'realistic' profile (every effect on) as a run takes it, the robot turning and
    driving (so the sweep's turn and travel are applied): the laser's share of each physics step's
    schedule and the scan's delivery."""
    from duckiesim.laser_effects import PROFILES
    from duckiesim.sim import Simulation
    from duckiesim.world import build_world

    simulation = Simulation(build_world(robot, "default"), robot, np.random.default_rng(0),
                            laser_effects=PROFILES["realistic"].effects)
    model, data, lidar = simulation.model, simulation.data, simulation.lidar
    dof = model.jnt_dofadr[simulation.world.joint_id("root")]
    data.qvel[dof], data.qvel[dof + 5] = 0.5, 1.0
    mujoco.mj_forward(model, data)
    steps, scan, due = simulation.steps_per_scan, [0], lidar.cast_step()

    def one_scan():  # as Simulation.advance_to_next_scan casts: once a period, at its cast step
        lidar.observe(data, scan[0] * steps + (due or steps))
        scan[0] += 1
        lidar.deliver(scan[0])

    return one_scan


def bench_run(quick: bool) -> dict:
    from duckiesim.config import RunConfig
    from duckiesim.runner import execute, prepare

    duration = 10.0 if quick else 60.0
    setup = prepare(RunConfig(duration=duration, localizer="none"))
    log, _, wall = execute(setup, progress=False)
    return {"run_none_sim_seconds": duration, "run_none_wall_seconds": wall,
            "run_none_realtime_factor": duration / wall}


BENCH_LOCALIZERS = ("ekf-icp", "ekf-icp-original", "amcl")


def bench_localizer(quick: bool) -> dict:
    """Per-scan localization time (predict + correct) of each built-in localizer on the same
    nominal run, wall and CPU, in this one process; a whole run's realtime factor; amcl's cost
    as a ratio to ekf-icp's (what travels between machines)."""
    from duckiesim.config import RunConfig
    from duckiesim.runner import prepare

    duration = 10.0 if quick else 60.0
    figures = {}
    for name in BENCH_LOCALIZERS:
        setup = prepare(RunConfig(duration=duration, localizer=name))
        metrics, step_us, wall = _timed_run(setup)
        key = name.replace("-", "_")
        figures.update({f"localize_{key}_us_median": float(np.median(step_us)),
                        f"localize_{key}_us_p95": float(np.percentile(step_us, 95)),
                        # CPU per step (the runner's time.process_time around each step): what the real log's
                        # figures are measured with, so their ratios compare like with like
                        f"localize_{key}_cpu_us_median": 1e3 * metrics["localizer_cpu_ms_median"],
                        f"localize_{key}_cpu_us_p95": 1e3 * metrics["localizer_cpu_ms_p95"],
                        f"localize_{key}_cpu_s_per_sim_s": metrics["localizer_cpu_s_per_sim_s"],
                        f"localize_{key}_cpu_ms_per_correction_median": metrics["localizer_cpu_ms_per_correction_median"],
                        f"localize_{key}_ate_rmse_m": metrics["ate_rmse_m"],
                        f"run_{key}_realtime_factor": duration / wall})
    figures["localize_us_median"] = figures["localize_ekf_icp_us_median"]  # the names bench.json had
    figures["localize_us_p95"] = figures["localize_ekf_icp_us_p95"]
    figures["amcl_update_over_ekf_icp_update"] = (figures["localize_amcl_cpu_ms_per_correction_median"]
                                                   / figures["localize_ekf_icp_cpu_ms_per_correction_median"])
    figures["amcl_over_ekf_icp_us_median"] = figures["localize_amcl_us_median"] / figures["localize_ekf_icp_us_median"]
    figures["amcl_over_ekf_icp_cpu_per_sim_s"] = (figures["localize_amcl_cpu_s_per_sim_s"]
                                                  / figures["localize_ekf_icp_cpu_s_per_sim_s"])
    figures["amcl_over_ekf_icp_ate"] = figures["localize_amcl_ate_rmse_m"] / figures["localize_ekf_icp_ate_rmse_m"]
    return figures


INTEL_LOG, INTEL_REFERENCE = "intel.log.xz", "intel.gfs.log.xz"
REPLAY_QUICK_SCANS = 2000


def intel_data() -> tuple[Path, Path] | None:
    """The Intel Research Lab log and GMapping's corrected log: ``data/intel/`` in the repository,
    else ``$DUCKIESIM_INTEL``, else ``/work/shared/datasets/intel`` (the first folder with both)."""
    import os

    folders = [Path(__file__).resolve().parents[1] / "data" / "intel",
               *([Path(os.environ["DUCKIESIM_INTEL"])] if os.environ.get("DUCKIESIM_INTEL") else []),
               Path("/work/shared/datasets/intel")]
    for folder in folders:
        if (folder / INTEL_LOG).is_file() and (folder / INTEL_REFERENCE).is_file():
            return folder / INTEL_LOG, folder / INTEL_REFERENCE
    return None


def intel_reference_map(found: tuple[Path, Path], folder: Path) -> tuple[Path, float]:
    """The Intel lab's map from GMapping's poses (``intel_data``'s log and reference), written as
    ``folder``/intel.{pgm,yaml}: (its prefix, the wall seconds it took)."""
    from duckiesim.logmap import LogMapOptions, build_log_map, log_mapping_defaults

    prefix = folder / "intel"
    mapped = build_log_map(LogMapOptions(source=str(found[0]), poses=str(found[1])), log_mapping_defaults(), prefix,
                           progress=False)
    if mapped["interrupted"]:
        raise KeyboardInterrupt
    return prefix, mapped["wall_seconds"]


def _ratio(numerator, denominator) -> float | None:
    return None if numerator is None or not denominator else numerator / denominator


def bench_replay(quick: bool, simulated: dict) -> dict:
    """Per-scan localization CPU time on the real Intel log (180 beams), each localizer on a map
    built once from GMapping's poses: the whole log (``--quick``: its first 2,000 scans), timed
    as ``duckiesim replay`` times it (time.process_time around each step). The ratios to the same
    localizer's CPU per simulated scan (``simulated``: ``bench_localizer``'s figures, 720 beams)
    are what travel between machines; ``full_log_*`` extrapolate the stretch to the whole log
    (``full_log_cpu_s``: the localizer's own CPU, i.e. one core's work; ``full_log_wall_s``: the
    replay loop's wall time, log reading and the map excluded)."""
    import tempfile

    from duckiesim.config import RunConfig
    from duckiesim.replay import ReplayOptions, execute_replay, prepare_replay, summarize_replay

    found = intel_data()
    if found is None:
        return {"replay_intel": "skipped: no Intel data (data/intel/, $DUCKIESIM_INTEL)"}
    log_path, reference_path = (str(path) for path in found)
    first_scans = REPLAY_QUICK_SCANS if quick else None
    figures = {}
    with tempfile.TemporaryDirectory(prefix="duckiesim-bench-") as folder:
        prefix, figures["replay_intel_map_wall_seconds"] = intel_reference_map(found, Path(folder))
        for name in BENCH_LOCALIZERS:
            setup = prepare_replay(RunConfig(localizer=name, map=str(prefix.with_suffix(".yaml"))),
                                   ReplayOptions(source=log_path, reference=reference_path, first_scans=first_scans))
            records, interrupted, wall = execute_replay(setup, progress=False)
            if interrupted:
                raise KeyboardInterrupt
            metrics = summarize_replay(setup, records, wall)
            cpu_s = np.asarray(records.localizer_cpu_s, dtype=float)
            scans, in_log = len(cpu_s), len(setup.log)
            key = name.replace("-", "_")
            sim = f"localize_{key}"
            median_us, p95_us = float(np.median(cpu_s) * 1e6), float(np.percentile(cpu_s, 95) * 1e6)
            per_correction = metrics["localizer_cpu_ms_per_correction_median"]
            figures.update({
                f"replay_intel_{key}_cpu_us_median": median_us,
                f"replay_intel_{key}_cpu_us_p95": p95_us,
                f"replay_intel_{key}_cpu_ms_per_correction_median": per_correction,
                f"replay_intel_{key}_scans_per_cpu_s": scans / float(cpu_s.sum()),
                f"replay_intel_{key}_over_sim_cpu_median": median_us / simulated[f"{sim}_cpu_us_median"],
                f"replay_intel_{key}_over_sim_cpu_p95": p95_us / simulated[f"{sim}_cpu_us_p95"],
                f"replay_intel_{key}_over_sim_cpu_per_correction": _ratio(
                    per_correction, simulated[f"{sim}_cpu_ms_per_correction_median"]),
                f"replay_intel_{key}_wall_seconds": wall,
                f"replay_intel_{key}_full_log_cpu_s": float(cpu_s.sum()) * in_log / scans,
                f"replay_intel_{key}_full_log_wall_s": wall * in_log / scans,
                f"replay_intel_{key}_within_10cm_share": metrics.get("within_10cm_share"),
            })
    figures.update({"replay_intel_scans": scans, "replay_intel_scans_in_log": in_log,
                    "replay_intel_beams": int(setup.log.sensor.beams)})
    return figures


def bench_mapping(quick: bool) -> dict:
    """Wall seconds to map the default world from a 120 s exploration, and the per-scan costs."""
    from duckiesim.config import RunConfig
    from duckiesim.mapmaker import build_map

    duration = 30.0 if quick else 120.0
    figures = build_map(RunConfig(world="default", trajectory="explore", duration=duration), None,
                        progress=False)
    back_end = figures["back_end"]
    return {"map_default_sim_seconds": figures["sim_seconds"], "map_default_wall_seconds": figures["wall_seconds"],
            "map_grid_update_us_per_scan": figures["grid_update_us_per_scan"],
            "map_front_end_us_per_scan": figures["front_end_us_per_scan"],
            **_back_end_costs("map_default", back_end, figures["scans_used"])}


def _back_end_costs(prefix: str, back_end: dict, scans: int) -> dict:
    """Per-scan costs of graph SLAM's parts, and per closure search and per optimization."""
    return {f"{prefix}_scan_matching_us_per_scan": 1e6 * back_end["front_end_seconds"] / scans,
            f"{prefix}_closure_search_us_per_scan": 1e6 * back_end["closure_search_seconds"] / scans,
            f"{prefix}_optimization_us_per_scan": 1e6 * back_end["optimization_seconds"] / scans,
            f"{prefix}_ms_per_closure_search": 1e3 * back_end["closure_search_seconds"] / max(back_end["closure_searches"], 1),
            f"{prefix}_ms_per_optimization": 1e3 * back_end["optimization_seconds"] / max(back_end["optimizations"], 1),
            f"{prefix}_nodes": back_end["nodes"], f"{prefix}_closures_accepted": back_end["closures_accepted"]}


LOG_MAPPING_QUICK_SCANS = 1500
LOG_MAPPING_SCANS = 5000


def bench_log_mapping(quick: bool) -> dict:
    """Graph SLAM on the real Intel log's first scans (``map --log`` with its defaults): wall seconds
    against the log's own duration, and the per-scan costs of front end, closure search and
    optimization."""
    from duckiesim.logmap import LogMapOptions, build_log_map, log_mapping_defaults

    found = intel_data()
    if found is None:
        return {"map_intel": "skipped: no Intel data (data/intel/, $DUCKIESIM_INTEL)"}
    log_path, _ = (str(path) for path in found)
    scans = LOG_MAPPING_QUICK_SCANS if quick else LOG_MAPPING_SCANS
    figures = build_log_map(LogMapOptions(source=log_path, first_scans=scans), log_mapping_defaults(), None,
                            progress=False)
    if figures["interrupted"]:
        raise KeyboardInterrupt
    from duckiesim.logs import open_log

    stamps = open_log(log_path).stamps[:scans]
    log_seconds = float(stamps.max() - stamps.min())
    return {"map_intel_scans": figures["scans_used"], "map_intel_wall_seconds": figures["wall_seconds"],
            "map_intel_log_seconds": log_seconds, "map_intel_over_realtime": log_seconds / figures["wall_seconds"],
            **_back_end_costs("map_intel", figures["back_end"], figures["scans_used"])}


def _time_global_search(grid, low_xy, high_xy, count: int) -> tuple[list[float], int]:
    """``count`` global searches from noisy 720-beam scans at random free poses in the box
    ``low_xy``-``high_xy``: (seconds each, how many put their best hypothesis within 0.1 m)."""
    from duckiesim.localization.global_search import GlobalSearch
    from duckiesim.maps import free_spot, raycast_grid

    search = GlobalSearch(grid)
    rng = np.random.default_rng(0)
    angles = np.linspace(-np.pi / 2, np.pi / 2, 720)
    seconds, found = [], 0
    for _ in range(count):
        x, y = free_spot(grid, 0.4, near=rng.uniform(low_xy, high_xy))
        map_T_laser = np.array([x, y, rng.uniform(-np.pi, np.pi)])
        ranges = raycast_grid(grid, map_T_laser, angles, 30.0, unknown_is_occupied=True)
        ranges = ranges + rng.normal(0.0, 0.01, ranges.shape)
        valid = np.isfinite(ranges)
        points = np.column_stack([ranges * np.cos(angles), ranges * np.sin(angles)])[valid]
        began = time.perf_counter()
        hypotheses = search.search(points)
        seconds.append(time.perf_counter() - began)
        found += bool(hypotheses) and float(np.hypot(*(hypotheses[0].map_T_laser[:2] - map_T_laser[:2]))) < 0.1
    return seconds, found


def bench_global_search(quick: bool) -> dict:
    """Wall time of one global search on the office map, from scans at random free poses."""
    from duckiesim import resources
    from duckiesim.maps import load_map

    seconds, _ = _time_global_search(load_map(resources.maps_dir() / "office.yaml"), [-7.5, -5.5], [7.5, 5.5],
                                     5 if quick else 20)
    return {"global_search_office_s_median": float(np.median(seconds)),
            "global_search_office_s_max": float(np.max(seconds))}


def building_50_by_30_m(seed: int = 0):
    """A 50 x 30 m building: laser_cost's synthetic one (5 m rooms, doors, furniture) cut to 30 m
    and closed by a wall there."""
    import dataclasses

    from duckiesim.laser_cost import synthetic_building

    building = synthetic_building(3000, seed=seed)  # 10 x 10 rooms: 50 m square
    rows = int(round(30.0 / building.resolution))
    occupancy = np.array(building.occupancy[:rows + 3])
    occupancy[-3:, :] = occupancy.max()
    return dataclasses.replace(building, occupancy=occupancy)


def bench_global_search_building(quick: bool) -> dict:
    """Wall time of one global search on a 50 x 30 m building map (the issue's size), from
    720-beam scans at random free poses. Its rooms are alike, so some searches find a twin room:
    the time is the figure, and the share found (within 0.1 m) is said beside it."""
    count = 5 if quick else 20
    seconds, found = _time_global_search(building_50_by_30_m(), [2.0, 2.0], [48.0, 28.0], count)
    return {"global_search_50x30m_s_median": float(np.median(seconds)),
            "global_search_50x30m_s_max": float(np.max(seconds)),
            "global_search_50x30m_found_share": found / count}


# ekf-icp's per-scan path, stage by stage: (object, method, stage). Each stage is timed exclusive of
# the stages called inside it, so the stages add up to the whole scan.
EKF_ICP_STAGES = (
    ("localizer", "step", "localizer_glue"),  # health, counters, the estimate: what no other stage holds
    ("localizer", "correct", "localizer_glue"),
    ("localizer", "_scan_points", "scan_to_points"),
    ("localizer", "_predict", "prediction"),
    ("registration", "register", "registration_setup"),  # checks, valid beams, the first gate
    ("registration", "_align", "coarse_alignment"),  # kiss-icp, only when the prediction is uncertain
    ("registration", "_nearest", "nearest_surface_lookup"),  # (numpy path: compiled, it is in gauss_newton)
    ("registration", "_refine", "gauss_newton"),  # the point-to-line steps, less their lookups
    ("registration", "_judge", "covariance_and_judging"),
    ("localizer", "_fuse", "ekf_update"),
    ("localizer", "_reanchor", "ekf_update"),
    ("localizer", "_sees_through_walls", "health_and_see_through"),
    ("localizer", "_after_step", "health_and_see_through"),
    ("localizer", "_relocalize", "recovery"),
)
# ... and the rest of the run loop around it
LOOP_STAGES = (("lidar", "scan", "laser"), ("simulation", "advance_to_next_scan", "physics"),
               ("driver", "command", "driver"))


class StageClock:
    """Wraps methods of objects so that each call's time is added to its stage, less the time of
    the wrapped calls inside it (so nested stages never count twice)."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self._inner: list[float] = []
        self._undo: list = []

    def wrap(self, owner, attribute: str, stage: str) -> None:
        original = getattr(owner, attribute)
        inner, seconds = self._inner, self.seconds
        seconds.setdefault(stage, 0.0)

        def timed(*args, **kwargs):
            began = time.perf_counter()
            inner.append(0.0)
            try:
                return original(*args, **kwargs)
            finally:
                elapsed = time.perf_counter() - began
                seconds[stage] += elapsed - inner.pop()
                if inner:
                    inner[-1] += elapsed

        had = attribute in vars(owner)
        previous = vars(owner).get(attribute)
        setattr(owner, attribute, timed)
        self._undo.append((owner, attribute, had, previous))

    def restore(self) -> None:
        for owner, attribute, had, previous in reversed(self._undo):
            if had:
                setattr(owner, attribute, previous)
            else:
                delattr(owner, attribute)
        self._undo.clear()


def bench_stages(quick: bool) -> dict:
    """Where an ekf-icp scan's time goes (default world, shipped map): the localizer's stages and the
    run loop's (laser, physics, driver, logging), as microseconds per scan, from one run with every
    stage timed (the timers add about a microsecond a call, so this run's total is a little above
    the untimed figures of bench_localizer)."""
    from duckiesim import runner
    from duckiesim.config import RunConfig

    duration = 10.0 if quick else 60.0
    setup = runner.prepare(RunConfig(duration=duration, localizer="ekf-icp"))
    clock = StageClock()
    owners = {"localizer": setup.localizer, "registration": setup.localizer.registration,
              "lidar": setup.simulation.lidar, "simulation": setup.simulation, "driver": setup.driver}
    for owner, attribute, stage in EKF_ICP_STAGES + LOOP_STAGES:
        clock.wrap(owners[owner], attribute, stage)
    clock.wrap(runner.RunLog, "append", "logging")
    try:
        log, _, wall = runner.execute(setup, progress=False)
    finally:
        clock.restore()
    scans = max(len(log.stamps), 1)
    localizer_stages = sorted({stage for _, _, stage in EKF_ICP_STAGES})
    per_scan = {stage: 1e6 * seconds / scans for stage, seconds in clock.seconds.items()}
    localizer_total = sum(per_scan[stage] for stage in localizer_stages)
    figures = {f"stage_{stage}_us_per_scan": per_scan[stage] for stage in localizer_stages}
    figures["stage_localizer_total_us_per_scan"] = localizer_total
    figures.update({f"stage_{stage}_us_per_scan": per_scan[stage] for _, _, stage in LOOP_STAGES})
    figures["stage_logging_us_per_scan"] = per_scan["logging"]
    figures["stage_loop_rest_us_per_scan"] = 1e6 * wall / scans - sum(per_scan.values())
    counters = setup.localizer.counters()
    figures["stage_run_corrections_applied"] = counters["corrections_applied"]
    figures["stage_run_scans"] = scans
    return figures


def map_world(folder: Path, resolution: float = 0.05) -> Path:
    """A world made from a map (world_from_map: occupied cells become boxes): the default world's
    geometry rasterized into a ``resolution`` grid, saved in ``folder``; returns the map's yaml."""
    from duckiesim.maps import save_map
    from duckiesim.robot import load_robot
    from duckiesim.world import build_world, reference_grid

    grid = reference_grid(build_world(load_robot(), "default"), resolution)
    return save_map(grid, Path(folder) / f"default-{resolution:g}m")


def bench_worlds(quick: bool) -> dict:
    """ekf-icp per scan (wall, as bench_localizer) and the whole run's realtime factor on the office
    world (its shipped map, the explore route) and on a world made from a 0.05 m map (localized on
    that map), beside the default world's figures."""
    import tempfile

    from duckiesim.config import RunConfig
    from duckiesim.runner import prepare

    duration = 10.0 if quick else 60.0
    figures = {}
    with tempfile.TemporaryDirectory(prefix="duckiesim-bench-") as folder:
        worlds = {"office": RunConfig(world="office", trajectory="explore", duration=duration, localizer="ekf-icp"),
                  "map005": RunConfig(world=str(map_world(Path(folder))), duration=duration, localizer="ekf-icp")}
        for key, config in worlds.items():
            began = time.perf_counter()
            setup = prepare(config)
            prepare_s = time.perf_counter() - began
            metrics, step_us, wall = _timed_run(setup)
            figures.update({f"world_{key}_localize_ekf_icp_us_median": float(np.median(step_us)),
                            f"world_{key}_localize_ekf_icp_us_p95": float(np.percentile(step_us, 95)),
                            f"world_{key}_run_ekf_icp_realtime_factor": duration / wall,
                            f"world_{key}_prepare_s": prepare_s,
                            f"world_{key}_geoms": int(setup.simulation.model.ngeom),
                            f"world_{key}_map_resolution_m": float(setup.localization_map.grid.resolution),
                            f"world_{key}_surface_lookup": setup.localizer.registration.surface_lookup,
                            f"world_{key}_ekf_icp_ate_rmse_m": metrics["ate_rmse_m"],
                            f"world_{key}_ekf_icp_nees_mean": metrics["nees_mean"],
                            f"world_{key}_ekf_icp_corrections_applied": metrics["corrections_applied"],
                            f"world_{key}_scans": metrics["scans"]})
    return figures


def bench_building(quick: bool) -> dict:
    """A real building as the world: the Intel lab's map (from GMapping's poses, as bench_replay
    builds it) made a world (about 3,600 wall boxes, nearly all within the 30 m laser's reach), the
    planned exploration tour driven without a localizer and with ekf-icp (localized on that map):
    the runs' realtime factors, ekf-icp's per-scan time, its ATE and NEES."""
    import tempfile

    from duckiesim.config import RunConfig
    from duckiesim.runner import execute, prepare

    found = intel_data()
    if found is None:
        return {"building_intel": "skipped: no Intel data (data/intel/, $DUCKIESIM_INTEL)"}
    duration = 10.0 if quick else 60.0
    figures = {}
    with tempfile.TemporaryDirectory(prefix="duckiesim-bench-") as folder:
        world = str(intel_reference_map(found, Path(folder))[0].with_suffix(".yaml"))
        for name in ("none", "ekf-icp"):
            setup = prepare(RunConfig(world=world, trajectory="explore", duration=duration, localizer=name))
            figures["building_intel_geoms"] = int(setup.simulation.model.ngeom)
            key = name.replace("-", "_")
            if name == "none":
                log, _, wall = execute(setup, progress=False)
                figures[f"building_intel_run_{key}_realtime_factor"] = float(log.stamps[-1]) / wall
                continue
            metrics, step_us, wall = _timed_run(setup)
            figures.update({f"building_intel_run_{key}_realtime_factor": metrics["sim_seconds"] / wall,
                            f"building_intel_localize_{key}_us_median": float(np.median(step_us)),
                            f"building_intel_localize_{key}_us_p95": float(np.percentile(step_us, 95)),
                            f"building_intel_{key}_ate_rmse_m": metrics["ate_rmse_m"],
                            f"building_intel_{key}_nees_mean": metrics["nees_mean"],
                            f"building_intel_collisions": metrics["collisions"]})
    return figures


SCAN_COST_QUICK_GEOMS = (250, 2800)  # --quick: two buildings, walls as map worlds build them (boxes)


def bench_scan_cost(quick: bool) -> tuple[dict, str]:
    """Scan time against the world's geom count (synthetic buildings made from maps, beside the
    default world, interleaved in this process): the figures and the table (laser_cost)."""
    from duckiesim.laser_cost import GEOM_COUNTS, scan_cost_table

    table = scan_cost_table(SCAN_COST_QUICK_GEOMS if quick else GEOM_COUNTS,
                            ("boxes",) if quick else ("boxes", "bodies"), quick=quick)
    figures = {"scan_cost_default_geoms": table["default"]["geoms"], "scan_cost_default_us": table["default"]["scan_us"]}
    for row in table["rows"]:
        name = f"scan_cost_{row['geoms']}_geoms_{row['walls']}"
        figures[f"{name}_us"] = row["scan_us"]
        figures[f"{name}_vs_default"] = row["vs_default"]
        figures[f"{name}_max_range_error_m"] = row["max_range_error_m"]
    return figures, table["markdown"]


def run_bench(json_path: Path | None = None, quick: bool = False) -> dict:
    figures = {}
    figures.update(bench_laser(quick))
    figures.update(bench_run(quick))
    figures.update(bench_localizer(quick))
    # the per-scan budget as ratios to the raw 720-beam mj_multiRay of this same process: what travels
    raw = figures["multiray_raw_us"]
    figures["localize_ekf_icp_over_multiray_raw_median"] = figures["localize_ekf_icp_us_median"] / raw
    figures["localize_ekf_icp_over_multiray_raw_p95"] = figures["localize_ekf_icp_us_p95"] / raw
    figures.update(bench_stages(quick))
    figures.update(bench_worlds(quick))
    figures.update(bench_building(quick))
    figures.update(bench_replay(quick, figures))
    figures.update(bench_mapping(quick))
    figures.update(bench_log_mapping(quick))
    figures.update(bench_global_search(quick))
    figures.update(bench_global_search_building(quick))
    scan_cost, table = bench_scan_cost(quick)
    figures.update(scan_cost)
    width = max(32, *(len(name) for name in figures))
    for name, value in figures.items():
        print(f"{name:{width}s} {value:12.3f}" if isinstance(value, float) else f"{name:{width}s} {value!s:>12}")
    print(f"\nScan time against the world's geoms (720 beams, same process, interleaved):\n\n{table}")
    if json_path is not None:
        outputs.write_json(json_path, figures)
    return figures


if __name__ == "__main__":
    print(json.dumps(run_bench(quick=True), indent=2))


def _timed_run(setup):
    """Run a prepared setup with its localizer's steps timed: (metrics, microseconds per step, wall s)."""
    from duckiesim.runner import execute, summarize

    localizer, step_seconds = setup.localizer, []
    original = localizer.step

    def timed_step(measurement):
        began = time.perf_counter()
        estimate = original(measurement)
        step_seconds.append(time.perf_counter() - began)
        return estimate

    localizer.step = timed_step
    log, _, wall = execute(setup, progress=False)
    return summarize(setup, log, wall), np.array(step_seconds) * 1e6, wall
