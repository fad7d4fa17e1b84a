"""``duckiesim replay``: a localizer on recorded data (a CARMEN log or a ROS bag), scored against a
reference trajectory where one is given.

The steps: read the log, the map and the reference and check them all (nothing is written before);
build the localizer as a run does (the sensor from the log, the map with what its figures say, the
initial pose from ``--initial-pose``, else the reference's pose at the first scan, else unknown);
feed it the scans in a plain loop (signals stop it between scans, a faulty step costs that scan
its estimate); score it where the reference has poses; write the files a run writes.

Files (``--out``): ``estimate.tum`` / ``estimate.npz`` (one line / row per scan replayed, stamped
with the log's own times; the npz adds ``log_index``, the scan's index in the log),
``odometry.tum`` (the wheel odometry anchored at the initial pose), ``reference.tum`` (the
reference's poses at the scans it covers, stamped with the log's times, so ``evo_ape tum
reference.tum estimate.tum`` compares like with like), ``metrics.json`` (last), ``config.yaml``
(feed it back with ``--config``: the run sections a localizer reads plus ``replay``), ``report.png``.

Scoring against a reference (a SLAM solution, not the truth): the errors are the estimate's
against the reference's poses at the scans it covers; the NEES adds the reference's own
uncertainty (``reference_stddev_m``, ``reference_stddev_deg``) to the filter's covariance; the map
at the reference (``map_agreement``) says at which scored scans the map itself puts the scan far
from the reference's pose.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from duckiesim import interrupts, outputs, se2, tum
from duckiesim.config import RunConfig, to_dict
from duckiesim.errors import ConfigError, DuckiesimError, caused_by_interrupt
from duckiesim.localization import registry
from duckiesim.localization.base import HEALTH_STATES, Drawables, LocalizationMap, LocalizerContext
from duckiesim.metrics import BEYOND_M, RECOVERED_M, WITHIN_M, cpu_metrics, health_metrics, trajectory_metrics
from duckiesim.runner import RESULT_FILES as RUN_RESULT_FILES
from duckiesim.runner import LocalizerFaults, RunLog, localizer_settings, loop_and_write, one_line
from duckiesim.viz import NullViz, Viz

# The reference's own 1-sigma error, added to the filter's covariance for the NEES. For a GMapping
# solution localized against a map built from those same poses, what counts is how far a pose
# sits from where its scan fits that map, not the solution's global error (Kuemmerle et al. 2009
# measure 7 cm per relation on the Intel log, mostly slow drift that the map shares): GMapping's
# scan matcher works on a 5 cm grid (1.4 cm rms sub-cell error) with 1-degree beams, so 2 cm and
# 0.5 degree is about what one of its poses is off from its own map.
REFERENCE_STDDEV_M = 0.02
REFERENCE_STDDEV_DEG = 0.5
# A scored pose beyond WITHIN_M of the reference is put to the relations (ground truth of relative
# motion, independent of the reference): those with an end within RELATION_WINDOW_S of it, if
# at least RELATION_MIN_COUNT, agreeing with the estimate to RELATION_AGREE_M (median) say the
# reference, not the estimate, is the likelier to be off there.
RELATION_WINDOW_S = 1.0
RELATION_MIN_COUNT = 2
RELATION_AGREE_M = 0.05
SCORE_ON = ("all", "even", "odd")

RESULT_FILES = tuple(dict.fromkeys((*RUN_RESULT_FILES, "reference.tum")))


@dataclass(frozen=True)
class ReplayOptions:
    """The replay's own settings (``replay:`` in config.yaml); the localizer's are the RunConfig's."""

    source: str | None = None  # the log: CARMEN (.log/.gz/.xz), ROS 1 .bag, ROS 2 bag folder
    reference: str | None = None  # a corrected CARMEN log or a TUM file
    relations: str | None = None  # Kuemmerle et al. relations (t1 t2 x y z roll pitch yaw)
    reference_tolerance_s: float = 0.01  # matching by stamps (reference.py)
    reference_stddev_m: float = REFERENCE_STDDEV_M
    reference_stddev_deg: float = REFERENCE_STDDEV_DEG
    relations_tolerance_s: float = 1e-4  # the relations' stamps are the log's, to the microsecond
    every: int = field(default=1, metadata={"range": (1, 1_000_000)})  # replay every N-th scan
    first_scans: int | None = field(default=None, metadata={"range": (1, 10**9)})  # of the log only these
    score_on: str = "all"  # all | even | odd: score only the reference poses of that index parity
    scan_topic: str | None = None  # ROS bags: see logs/rosbag.py
    odom_topic: str | None = None
    odom_frame: str | None = None
    base_frame: str | None = None

    def __post_init__(self):
        if self.score_on not in SCORE_ON:
            raise ConfigError(f"score_on must be one of {', '.join(SCORE_ON)}, not {self.score_on!r}")
        for name, high in (("reference_tolerance_s", 3600.0), ("relations_tolerance_s", 3600.0),
                           ("reference_stddev_m", 100.0), ("reference_stddev_deg", 180.0)):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= high):
                raise ConfigError(f"{name} must be a number in [0, {high:g}], not {value!r}")

    @property
    def log_options(self) -> dict:
        names = ("scan_topic", "odom_topic", "odom_frame", "base_frame")
        return {name: getattr(self, name) for name in names if getattr(self, name) is not None}


@dataclass
class ReplaySetup:
    """Everything a replay needs, read and checked before anything is written."""

    config: RunConfig
    options: ReplayOptions
    log: object  # logs.RecordedLog
    indices: np.ndarray  # (N,) the log's scans replayed, in order
    localizer: object
    localizer_name: str
    localization_map: LocalizationMap
    initial_pose: np.ndarray | None
    initial_pose_source: str
    reference: object | None = None  # reference.ReferenceTrajectory
    match: object | None = None  # reference.ReferenceMatch
    reference_poses: np.ndarray | None = None  # (N, 3) at the replayed scans, NaN where none
    reference_index: np.ndarray | None = None  # (N,) the reference pose's index, -1 where none
    relations: object | None = None
    faults: LocalizerFaults = field(default_factory=LocalizerFaults)

    def odometry_anchor(self) -> np.ndarray | None:
        """Where the odometry starts in the map: the initial pose, else the reference's pose at the
        first scan, else nowhere known (the odometry is written in its own frame)."""
        if self.initial_pose is not None:
            return self.initial_pose
        if self.reference_poses is not None:
            from duckiesim.reference import pose_at_first

            found = pose_at_first(self.reference_poses, self.log.odom_T_base[self.indices])
            return None if found is None else found[0]
        return None

    def odometry_in_map(self) -> np.ndarray:
        odom = self.log.odom_T_base[self.indices]
        anchor = self.odometry_anchor()
        if anchor is None:
            return odom.copy()
        start = odom[0]
        return np.array([se2.compose(anchor, se2.between(start, pose)) for pose in odom]).reshape(-1, 3)

    def scored(self) -> np.ndarray:
        """(N,) the replayed scans scored: a reference pose there, of the parity asked for."""
        if self.reference_index is None:
            return np.zeros(len(self.indices), dtype=bool)
        scored = self.reference_index >= 0
        if self.options.score_on != "all":
            scored &= (self.reference_index % 2) == (0 if self.options.score_on == "even" else 1)
        return scored


@dataclass
class ReplayResult:
    setup: ReplaySetup
    log: RunLog
    metrics: dict
    interrupted: bool
    out: Path | None


@dataclass(frozen=True, eq=False)
class _Frame:
    """One replayed scan as the run log and the viewer take it; ``map_T_base`` is the reference's
    pose (NaN in the log, None for the viewer, where it has none)."""

    stamp: float
    map_T_base: np.ndarray | None
    odom_T_base: np.ndarray
    ranges: np.ndarray
    map_T_laser: np.ndarray | None = None
    touching: str = ""  # a log knows no contacts


@dataclass(frozen=True)
class _ReplayLaser:
    angles: np.ndarray


@dataclass(frozen=True)
class _ReplayRobot:
    """What the viewer draws of a robot it knows only from its log."""

    laser: _ReplayLaser
    base_T_laser: np.ndarray
    footprint_xy: np.ndarray = field(default_factory=lambda: np.array(
        [[0.25, 0.0], [-0.2, 0.18], [-0.2, -0.18]]))  # a heading arrow of a Pioneer's size

    @property
    def beam_angles(self) -> np.ndarray:  # a log's beams are given in the planar laser frame
        return self.laser.angles


@dataclass(frozen=True)
class _ReplayWorld:
    name: str
    spawn_map_T_base: np.ndarray  # with the log's odometry composed on it: the anchored odometry
    obstacles: tuple = ()


def _build_localizer(config: RunConfig, sensor, localization_map: LocalizationMap, initial_pose, initial_odom,
                     rng: np.random.Generator):
    """As ``runner.build_localizer`` does, from a log's sensor: (localizer, name)."""
    factory = registry.factory(config.localizer)
    context = LocalizerContext(sensor=sensor, map=localization_map, initial_map_T_base=initial_pose,
                               initial_odom_T_base=np.asarray(initial_odom, dtype=float),
                               settings=localizer_settings(config, factory), rng=rng.spawn(1)[0], name=config.localizer)
    try:
        return factory(context), config.localizer
    except DuckiesimError:
        raise
    except Exception as error:  # noqa: BLE001  (a plug-in that cannot start is the user's to fix: one line)
        if caused_by_interrupt(error):
            raise
        raise ConfigError(f"localizer {config.localizer!r} could not be built: {one_line(error)}") from None


def prepare_replay(config: RunConfig, options: ReplayOptions) -> ReplaySetup:
    """Read and check the log, the map, the reference and the relations, and build the localizer:
    every fault a user can make is found here, before any file."""
    from duckiesim.logs import open_log
    from duckiesim.map_source import load_localization_map
    from duckiesim.reference import load_reference, match_reference, pose_at_first

    if options.source is None:
        raise ConfigError("replay: name the log to replay (SOURCE: a CARMEN log, a ROS 1 .bag or a ROS 2 bag folder)")
    if config.map is None:
        raise ConfigError("replay: --map MAP.yaml is required (the map to localize in)")
    if config.localizer == registry.NONE:
        raise ConfigError("replay: --localizer none has nothing to replay; name a localizer")
    log = open_log(options.source, **options.log_options)
    stop = len(log) if options.first_scans is None else min(options.first_scans, len(log))
    indices = np.arange(0, stop, options.every)
    # a map duckiesim built says which laser built it (PREFIX.json); of any other, nothing is known
    localization_map = load_localization_map(config.map, None)
    reference = match = reference_poses = reference_index = None
    if options.reference is not None:
        reference = load_reference(options.reference)
        match = match_reference(reference, log, options.reference_tolerance_s)
        reference_index = match.index[indices]
        if not (reference_index >= 0).any():
            raise ConfigError(f"--reference {options.reference}: covers none of the {len(indices)} scans replayed "
                              f"({match.method}: {match.detail})")
        reference_poses = match.poses(reference)[indices]
    relations = None
    if options.relations is not None:
        from duckiesim.relations import load_relations

        relations = load_relations(options.relations)
    if config.initial_pose == "unknown":
        initial_pose, source = None, "unknown (--initial-pose unknown)"
    elif config.initial_pose is not None:
        initial_pose, source = np.array(config.initial_pose, dtype=float), "given"
    elif reference_poses is not None:
        initial_pose, first = pose_at_first(reference_poses, log.odom_T_base[indices])
        source = ("the reference's pose at the first scan" if first == 0 else
                  f"the reference's first pose (replayed scan {first}), carried back to the first scan by the odometry")
    else:
        initial_pose, source = None, "unknown (no --initial-pose and no reference)"
    rng = np.random.default_rng(config.seed)
    localizer, name = _build_localizer(config, log.sensor, localization_map, initial_pose,
                                       log.odom_T_base[indices[0]], rng)
    return ReplaySetup(config, options, log, indices, localizer, name, localization_map, initial_pose, source,
                       reference, match, reference_poses, reference_index, relations)


NOTHING_TO_DRAW = Drawables()


def execute_replay(setup: ReplaySetup, viz: Viz | None = None, progress: bool = True,
                   recorder=None) -> tuple[RunLog, bool, float]:
    """The loop: each scan to the localizer, its estimate and CPU time logged (and to ``recorder``,
    a bagwriter.BagRecorder, if given). Returns (log, interrupted, wall s); a signal stops it
    between scans."""
    from tqdm import tqdm

    viz = viz or NullViz()
    log, localizer, indices = setup.log, setup.localizer, setup.indices
    records = RunLog(log.sensor.beams)
    anchor = setup.odometry_anchor()
    start = log.odom_T_base[indices[0]]
    world = _ReplayWorld(Path(str(log.source)).name, np.zeros(3) if anchor is None else
                         se2.compose(anchor, se2.inverse(start)))
    viz.log_world(world, _ReplayRobot(_ReplayLaser(log.sensor.angles), log.sensor.base_T_laser),
                  localizer.drawables() if hasattr(localizer, "drawables") else NOTHING_TO_DRAW)
    no_pose = np.full(3, np.nan)
    interrupted = False
    wall_start = time.perf_counter()
    bar = tqdm(total=len(indices), unit="scan", delay=2.0, disable=not progress, leave=False,
               desc=f"replay {world.name}")
    with interrupts.deferred() as stop:  # a signal stops the loop between scans
        try:
            for step, measurement in enumerate(log.measurements(0, int(indices[-1]) + 1, setup.options.every)):
                began = time.process_time()
                estimate = setup.faults.step(localizer, measurement)
                cpu_s = time.process_time() - began
                reference = None if setup.reference_poses is None else setup.reference_poses[step]
                known = reference is not None and np.isfinite(reference[0])
                frame = _Frame(measurement.stamp, reference if known else no_pose, measurement.odom_T_base,
                               measurement.ranges)
                records.append(frame, estimate, False, cpu_s)  # all of a scan or none of it
                if recorder is not None:
                    recorder.record(measurement.stamp, measurement.ranges, measurement.odom_T_base,
                                    reference if known else None, estimate.map_T_base, estimate.covariance,
                                    twist=measurement.cmd_vel)
                drawables = localizer.drawables() if viz.draws_localizer else NOTHING_TO_DRAW
                viz.log_step(step, dataclasses.replace(frame, map_T_base=frame.map_T_base if known else None),
                             estimate, drawables)
                bar.update()
                if stop.requested:
                    interrupted = True
                    break
        except KeyboardInterrupt:  # raised by code in the loop (a plug-in)
            interrupted = True
        finally:
            bar.close()
    return records, interrupted, time.perf_counter() - wall_start


def reference_covariance(options: ReplayOptions) -> np.ndarray:
    return np.diag([options.reference_stddev_m ** 2, options.reference_stddev_m ** 2,
                    math.radians(options.reference_stddev_deg) ** 2])


def score_against_reference(stamps, reference, estimates, covariances, health, options: ReplayOptions) -> dict:
    """The estimate's errors at the scored scans (``reference`` (K, 3) there), with the reference's
    own uncertainty added to the filter's covariance for the NEES."""
    figures = trajectory_metrics(stamps, reference, estimates, covariances + reference_covariance(options))
    position = np.hypot(*(estimates[:, :2] - reference[:, :2]).T)
    figures["scored_poses"] = figures.pop("num_poses")
    figures.pop("duration_s")
    tracking = np.asarray(health) == "tracking"
    wrong = health_metrics(stamps, reference, estimates, health) if len(stamps) > 1 else {}
    figures.update({
        "ate_median_m": float(np.median(position)),
        "within_10cm_share": float(np.mean(position <= WITHIN_M)),
        "beyond_30cm": int(np.sum(position > BEYOND_M)),
        "tracking_while_wrong_max_s": wrong.get("tracking_while_wrong_max_s", 0.0),
        "tracking_while_beyond_30cm": int(np.sum(tracking & (position > BEYOND_M))),
    })
    return figures


def summarize_replay(setup: ReplaySetup, records: RunLog, wall_seconds: float) -> dict:
    options, log = setup.options, setup.log
    stamps = np.array(records.stamps)
    count = len(stamps)
    log_seconds = float(stamps[-1] - stamps[0]) if count > 1 else 0.0
    metrics = {
        "seed": setup.config.seed, "localizer": setup.localizer_name, "source": str(log.source),
        "scans_in_log": len(log), "scans": count, "every": options.every, "first_scans": options.first_scans,
        "log_skipped": dict(log.skipped), "stamp_policy": log.stamp_policy,
        "map": setup.localization_map.label,
        "map_laser_noise_stddev_m": setup.localization_map.built_by_laser_stddev_m,
        "map_surface_stddev_m": setup.localization_map.surface_stddev_m,
        "initial_pose": None if setup.initial_pose is None else [float(v) for v in setup.initial_pose],
        "initial_pose_source": setup.initial_pose_source,
        "log_seconds": log_seconds,
        "sim_seconds": log_seconds,  # a run's name for it: here the log's own time
        "wall_seconds": wall_seconds,
        "realtime_factor": log_seconds / wall_seconds if wall_seconds > 0 else None,
    }
    if not count:
        return metrics
    health = np.array(records.health)
    estimates, covariances, corrected = np.array(records.estimates), np.array(records.covariances), np.array(
        records.corrected, dtype=bool)
    metrics["corrected_steps"] = int(corrected.sum())
    metrics.update({f"health_{state}_share": float(np.mean(health == state)) for state in HEALTH_STATES})
    metrics.update(setup.localizer.counters() if hasattr(setup.localizer, "counters") else {})
    metrics.update(setup.faults.metrics())
    metrics.update(cpu_metrics(records.localizer_cpu_s, corrected, log_seconds))
    if setup.reference is not None:
        match = setup.match
        scored = setup.scored()[:count]
        reference = np.array(records.map_T_base)
        metrics.update({"reference": setup.reference.label, "reference_match": match.method,
                        "reference_match_detail": match.detail, "reference_stamp_offset_s": match.stamp_offset_s,
                        "reference_stddev_m": options.reference_stddev_m,
                        "reference_stddev_deg": options.reference_stddev_deg, "score_on": options.score_on,
                        "reference_scans_covered": int(np.isfinite(reference[:, 0]).sum())})
        if scored.any():
            metrics.update(score_against_reference(stamps[scored], reference[scored], estimates[scored],
                                                   covariances[scored], health[scored], options))
            error = np.hypot(*(estimates[scored, :2] - reference[scored, :2]).T)
            good = np.nonzero((health[scored] == "tracking") & (error < RECOVERED_M))[0]
            metrics["localized_after_s"] = float(stamps[scored][good[0]] - stamps[0]) if len(good) else None
            metrics.update(map_at_reference_figures(setup, np.flatnonzero(scored), reference[scored], error > WITHIN_M))
            odometry = setup.odometry_in_map()[:count]
            odometry_error = np.hypot(*(odometry[scored, :2] - reference[scored, :2]).T)
            metrics.update({"odometry_ate_rmse_m": float(np.sqrt(np.mean(odometry_error ** 2))),
                            "odometry_ate_max_m": float(odometry_error.max())})
        else:
            metrics.update({"scored_poses": 0, "note": "the replay stopped before the first scored scan"})
    if setup.relations is not None:
        from duckiesim.relations import relation_errors

        tolerance = options.relations_tolerance_s
        estimate_relations = relation_errors(stamps, estimates, setup.relations, tolerance)
        metrics["relations_estimate"] = estimate_relations.summary()
        if setup.reference is not None:
            reference = np.array(records.map_T_base)
            scored = setup.scored()[:count]
            if scored.any():
                error = np.hypot(*(estimates[scored, :2] - reference[scored, :2]).T)
                metrics.update(relations_at_far_poses(stamps[scored][error > WITHIN_M], estimate_relations))
            have = np.isfinite(reference[:, 0])
            if have.any():  # the reference has poses at some scans only: the estimate there too, like for like
                metrics["relations_reference"] = relation_errors(stamps[have], reference[have], setup.relations,
                                                                 tolerance).summary()
                metrics["relations_estimate_at_reference_scans"] = relation_errors(
                    stamps[have], estimates[have], setup.relations, tolerance).summary()
    return metrics


def map_at_reference_figures(setup: ReplaySetup, steps: np.ndarray, reference_poses: np.ndarray,
                             far: np.ndarray) -> dict:
    """map_agreement at the scored scans (``steps``, replayed scans' numbers, with the reference's
    ``reference_poses`` there): where the map puts each of them started at the reference's pose
    (with the registration of the run's ``localization.registration`` settings, whatever the
    localizer), and at how many of the estimate's far poses (``far``, over them) it is far too."""
    from duckiesim.localization.ekf_icp import map_registration
    from duckiesim.map_agreement import map_at_reference

    sensor = setup.log.sensor
    try:
        registration, _ = map_registration(setup.config.localization.registration, sensor, setup.localization_map,
                                           reuse=getattr(setup.localizer, "registration", None))
    except ConfigError as error:  # a map too bare to register on (amcl runs on it): say so, keep the run
        return {"map_at_reference_scans": 0, "map_at_reference_note": f"not measured: {error}"}
    found = map_at_reference(registration, sensor.base_T_laser, sensor.angles, float(sensor.range_max),
                             reference_poses, setup.log.ranges[setup.indices[steps]],
                             reference_covariance(setup.options))
    return found.summary(far)


def relations_at_far_poses(far_stamps, estimate_relations) -> dict:
    """For the scored poses beyond WITHIN_M of the reference (``far_stamps``): how many the
    relations near them check (at least RELATION_MIN_COUNT relations with an end within
    RELATION_WINDOW_S) and at how many of those they agree with the estimate (median
    translational error within RELATION_AGREE_M): there the reference is the likelier one off."""
    relations = estimate_relations.relations
    errors = estimate_relations.translational_m
    checked = agree = 0
    for stamp in np.asarray(far_stamps, dtype=float):
        near = estimate_relations.used & ((np.abs(relations.t1 - stamp) <= RELATION_WINDOW_S)
                                          | (np.abs(relations.t2 - stamp) <= RELATION_WINDOW_S))
        if near.sum() < RELATION_MIN_COUNT:
            continue
        checked += 1
        agree += int(np.median(errors[near]) <= RELATION_AGREE_M)
    return {"beyond_10cm": int(len(far_stamps)), "beyond_10cm_checked_by_relations": checked,
            "beyond_10cm_relations_agree_with_estimate": agree}


def _resolved_config(setup: ReplaySetup) -> dict:
    """config.yaml: the sections of a run's configuration a localizer reads, and the replay's."""
    config = to_dict(setup.config)
    resolved = {key: config[key] for key in ("seed", "localizer", "initial_pose", "map", "localization", "amcl",
                                             "localizer_options", "bag")}
    resolved["localizer"] = setup.localizer_name
    resolved["replay"] = to_dict(setup.options)
    return resolved


def write_replay_outputs(setup: ReplaySetup, records: RunLog, metrics: dict, out: Path, report: bool = True,
                         stop: interrupts.Stop | None = None) -> None:
    """Every file of a replay, each written whole, metrics.json last."""
    out.mkdir(parents=True, exist_ok=True)
    count = len(records)
    stamps = np.array(records.stamps, dtype=float)
    if count:
        estimates = np.array(records.estimates)
        tum.write_tum(out / "estimate.tum", stamps, estimates)
        outputs.write_npz(out / "estimate.npz", stamps=stamps, poses=estimates,
                          covariances=np.array(records.covariances), corrected=np.array(records.corrected, dtype=bool),
                          health=np.array(records.health, dtype="U9"), log_index=setup.indices[:count])
        tum.write_tum(out / "odometry.tum", stamps, setup.odometry_in_map()[:count])
        if setup.reference is not None:
            reference = np.array(records.map_T_base)
            have = np.isfinite(reference[:, 0])
            tum.write_tum(out / "reference.tum", stamps[have], reference[have])
    outputs.write_yaml(out / "config.yaml", _resolved_config(setup))
    if report and count:
        from duckiesim.report import write_replay_report

        write_replay_report(out / "report.png", setup, records, metrics)
    if stop is not None and stop.requested:
        metrics["interrupted"] = True
    outputs.write_json(out / "metrics.json", metrics)


def run_replay(setup: ReplaySetup, out: Path | None = None, viz: Viz | None = None, progress: bool = True,
               overwrite: bool = False, bag: Path | None = None) -> ReplayResult:
    """The prepared replay, its files in ``out`` (held for this replay alone; a previous run's or
    replay's results refused unless ``overwrite``); ``bag``: a new ROS 2 bag of it (bagwriter)."""

    def loop():
        if bag is None:
            return execute_replay(setup, viz, progress)
        from duckiesim import bagwriter

        recorder = bagwriter.recorder_for_replay(bag, setup)
        return bagwriter.recording(recorder, lambda: execute_replay(setup, viz, progress, recorder))

    records, metrics, interrupted = loop_and_write(
        out, RESULT_FILES, overwrite, viz, loop,
        lambda records, wall_seconds: summarize_replay(setup, records, wall_seconds),
        lambda records, metrics, folder, stop: write_replay_outputs(setup, records, metrics, folder, stop=stop))
    return ReplayResult(setup, records, metrics, interrupted, Path(out) if out else None)


def replay(config: RunConfig, options: ReplayOptions, out: Path | None = None, viz: Viz | None = None,
           progress: bool = True, overwrite: bool = False) -> ReplayResult:
    """One replay (from Python): ``prepare_replay`` then ``run_replay``."""
    return run_replay(prepare_replay(config, options), out, viz, progress, overwrite)

