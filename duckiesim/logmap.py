"""``duckiesim map --log``: an occupancy map from a recorded log's scans, placed at a reference's
poses (``--poses REF``: a corrected CARMEN log or a TUM file, matched to the scans as
``reference.py`` says) or, without one, at the poses of the mapping front end (``slam.py``,
seeded by the log's wheel odometry; no loop closure, so a long log drifts).

Writes what ``duckiesim map`` writes: PREFIX.pgm + PREFIX.yaml (map_server), PREFIX.tum (the poses
of the scans in the grid, stamped with the log's times), PREFIX.config.yaml and PREFIX.json (last:
the figures ``map_source`` reads, and what went in).

Policies:
- **Cells**: 0.05 m unless ``--resolution`` (see ``LOG_MAP_RESOLUTION_M``).
- **Range**: returns beyond ``LOG_MAX_MAPPING_RANGE_M`` (15 m unless ``mapping.max_mapping_range``
  in ``--config`` says otherwise) only clear, as gmapping's maxUrange: a 1-degree beam is 26 cm
  wide at 15 m, and far grazing returns smear walls. Grazing returns are left out
  (``mapping.shadow_min_angle_deg``, as ``duckiesim map``).
- **Scans**: a scan the reference has no pose for is skipped and counted. ``scans: even | odd``
  keeps only the scans whose reference pose has an even / odd index in the reference (the log's
  scan index without a reference): a map from the even ones leaves the odd ones for a held-out
  replay (``duckiesim replay --score-on odd``).
- **Figures**: ``laser_noise_stddev_m`` is 0 (no pull-back of the walls, see below); ``surface_points_stddev_m`` is
  estimated from the mapped scans' spread about the map's surface points (point-to-line, through
  each return's nearest map points) less that noise: there is no true geometry to measure against.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from duckiesim import interrupts, outputs, se2, tum
from duckiesim.config import to_dict
from duckiesim.errors import ConfigError
from duckiesim.limits import MAX_GRID_CELLS
from duckiesim.maps import OccupancyGrid, grid_to_points, save_map
from duckiesim.mapping import FrontEndConfig, MappingConfig, OccupancyMapper
from duckiesim.scan import scan_to_points, shadow_filter

LOG_MAX_MAPPING_RANGE_M = 15.0
# GMapping's own cell size. A real log's reference poses are a few cm off (GMapping's, here): on
# 2 cm cells that blur erodes walls seen by few scans, and a full Intel replay on a 2 cm map from
# GMapping's poses scored 36 cm RMSE against 10 cm on a 5 cm one (median 2.5 vs 2.3 cm).
LOG_MAP_RESOLUTION_M = 0.05
GRID_MARGIN_M = 1.0  # around the mapped returns' reach
SPREAD_SAMPLE = 200_000  # returns used to estimate the surface spread
SPREAD_NEIGHBOURS = 6


# No shadow filter: a map from a SLAM solution's few hundred poses needs its grazing returns (on
# Intel, with the simulator's 10-degree filter, corridors seen at a slant thinned out and ekf-icp
# fell from 98.6% to 94.2% of poses within 10 cm of GMapping's).
LOG_SHADOW_MIN_ANGLE_DEG = 0.0


# A real log's odometry drifts metres before the first loop closes: a front end matching against
# every keyframe so far would register against walls that drifted (on Intel, 2.1 m mean relation
# error over the first 7,000 scans against 0.031 m with a local map of the last 40 keyframes).
LOG_LOCAL_MAP_KEYFRAMES = 40


def log_mapping_defaults() -> MappingConfig:
    return MappingConfig(resolution=LOG_MAP_RESOLUTION_M, max_mapping_range=LOG_MAX_MAPPING_RANGE_M,
                         shadow_min_angle_deg=LOG_SHADOW_MIN_ANGLE_DEG,
                         front_end=FrontEndConfig(local_map_keyframes=LOG_LOCAL_MAP_KEYFRAMES))


@dataclass(frozen=True)
class LogMapOptions:
    """What ``map --log`` was asked for (written to PREFIX.config.yaml beside the mapping section)."""

    source: str
    poses: str | None = None  # a reference; None: the front end
    scans: str = "all"  # all | even | odd
    first_scans: int | None = field(default=None, metadata={"range": (1, 10**9)})
    every: int = field(default=1, metadata={"range": (1, 1_000_000)})
    relations: str | None = None
    reference_tolerance_s: float = 0.01
    log_options: dict[str, str] = field(default_factory=dict)  # bag topics and frames


def _parity_keep(numbers: np.ndarray, scans: str) -> np.ndarray:
    if scans == "all":
        return np.ones(len(numbers), dtype=bool)
    return (numbers % 2) == (0 if scans == "even" else 1)


def _crop(grid: OccupancyGrid, margin_cells: int = 10) -> OccupancyGrid:
    rows, cols = np.nonzero(grid.occupancy != -1)
    r0, r1 = max(0, rows.min() - margin_cells), min(grid.height, rows.max() + margin_cells + 1)
    c0, c1 = max(0, cols.min() - margin_cells), min(grid.width, cols.max() + margin_cells + 1)
    x0, y0, yaw = grid.origin
    return OccupancyGrid(occupancy=grid.occupancy[r0:r1, c0:c1].copy(), resolution=grid.resolution,
                         origin=(x0 + c0 * grid.resolution, y0 + r0 * grid.resolution, yaw))


def _bounds(map_T_laser: np.ndarray, reach: float, resolution: float) -> tuple[float, float, float, float]:
    low = map_T_laser[:, :2].min(axis=0) - reach - GRID_MARGIN_M
    high = map_T_laser[:, :2].max(axis=0) + reach + GRID_MARGIN_M
    cells = np.prod(np.ceil((high - low) / resolution))
    if cells > MAX_GRID_CELLS:
        raise ConfigError(f"map: a {resolution:g} m grid over {high[0] - low[0]:.4g} x {high[1] - low[1]:.4g} m (the "
                          f"poses plus the {reach:g} m mapping range) has {cells:.3g} cells, more than "
                          f"{MAX_GRID_CELLS:.3g}: raise --resolution")
    return float(low[0]), float(low[1]), float(high[0]), float(high[1])


def surface_spread(grid: OccupancyGrid, hits_map: np.ndarray, laser_noise_stddev: float,
                   rng_seed: int = 0) -> float | None:
    """The map's surface error as the returns see it: the stddev of each return's distance to the
    line through its nearest map surface points (returns within 5 cells of the surface), less the
    laser's own noise. None with too few returns or surface points."""
    points = grid_to_points(grid, surface_offset_m=laser_noise_stddev)
    if len(points) < SPREAD_NEIGHBOURS or len(hits_map) < 100:
        return None
    if len(hits_map) > SPREAD_SAMPLE:
        hits_map = hits_map[np.random.default_rng(rng_seed).choice(len(hits_map), SPREAD_SAMPLE, replace=False)]
    distance, neighbours = cKDTree(points).query(hits_map, k=SPREAD_NEIGHBOURS)
    near = distance[:, 0] < 5 * grid.resolution
    local = points[neighbours[near]]  # (H, k, 2)
    centre = local.mean(axis=1)
    spread = np.einsum("hki,hkj->hij", local - centre[:, None], local - centre[:, None])
    _, vectors = np.linalg.eigh(spread)
    normal = vectors[:, :, 0]  # the direction the neighbours spread least along
    residual = np.einsum("hi,hi->h", hits_map[near] - centre, normal)
    if len(residual) < 100:
        return None
    low, high = np.percentile(residual, [1, 99])  # stray returns (people, glass) are not the map's error
    residual = residual[(residual >= low) & (residual <= high)]
    return float(np.sqrt(max(residual.var() - laser_noise_stddev ** 2, 0.0)))


def build_log_map(options: LogMapOptions, mapping: MappingConfig, prefix: Path | None,
                  progress: bool = True, bag: Path | None = None, rrd: Path | None = None) -> dict:
    """Read the log (and the reference), check what they give (a reference that covers none of the
    scans is an error, before any file), build the grid and write PREFIX.*; returns the figures.
    ``bag``: a ROS 2 bag of the scans the map took (bagwriter), at the poses that placed them
    (``/estimate``, covariance 0), with the map built (``/map``), written once the map is whole.
    ``rrd``: a rerun recording of the pose graph as it grows (front end only; viz.GraphRecording)."""
    from tqdm import tqdm

    from duckiesim.logs import open_log
    from duckiesim.reference import load_reference, match_reference

    log = open_log(options.source, **options.log_options)
    reference = load_reference(options.poses) if options.poses is not None else None
    stop_at = len(log) if options.first_scans is None else min(options.first_scans, len(log))
    selected = np.arange(0, stop_at, options.every)
    figures: dict = {"source": str(options.source), "scans_in_log": len(log), "scans_considered": int(len(selected)),
                     "log_skipped": dict(log.skipped)}
    if reference is not None:
        match = match_reference(reference, log, options.reference_tolerance_s)
        poses_all, numbers = match.poses(reference), match.index
        poses, numbers = poses_all[selected], numbers[selected]
        has_pose = numbers >= 0
        if not has_pose.any():
            raise ConfigError(f"--poses {options.poses}: covers none of the {len(selected)} scans of {options.source} "
                              f"({match.method}: {match.detail})")
        figures.update({"poses": str(options.poses), "reference_match": match.method,
                        "reference_match_detail": match.detail, "reference_stamp_offset_s": match.stamp_offset_s})
    else:
        poses, numbers, has_pose = None, selected, np.ones(len(selected), dtype=bool)
        figures.update({"poses": "front end (scan matching seeded by the log's odometry)"})
    keep = has_pose & _parity_keep(numbers, options.scans)
    sensor, config = log.sensor, mapping
    from duckiesim.graphslam import GraphSlam

    front_end = None if reference is not None else GraphSlam(
        sensor.base_T_laser, log.odom_T_base[selected[0]], config.front_end, config.back_end,
        float(np.median(np.abs(np.diff(sensor.angles)))) if sensor.beams > 1 else np.radians(1.0))
    graph_recording = None
    if rrd is not None and front_end is not None:
        from duckiesim.viz import record_graph_slam

        graph_recording = record_graph_slam(front_end, rrd)
    began = time.perf_counter()
    used_scans, used_poses, hits = [], [], []
    interrupted = False
    mapper = None
    if reference is not None:
        map_T_laser = np.array([se2.compose(pose, sensor.base_T_laser) for pose in poses[keep]])
        mapper = OccupancyMapper(config.resolution, _bounds(map_T_laser, config.max_mapping_range, config.resolution),
                                 clearing_range=config.max_mapping_range)
    bar = tqdm(total=len(selected), unit="scan", delay=2.0, disable=not progress, leave=False, desc="map from log")
    pending = []  # front end: (scan, pose) of the kept scans, into the grid once the extent is known
    with interrupts.deferred() as stop:
        try:
            for position, scan in enumerate(selected):
                ranges = log.ranges[scan].astype(float)
                if front_end is not None:
                    within = np.where(ranges > config.max_mapping_range, np.inf, ranges)
                    front_end.step(float(log.stamps[scan]), log.odom_T_base[scan], scan_to_points(within, sensor.angles))
                    pending.append(scan)
                elif keep[position]:
                    _integrate(mapper, config, sensor, ranges, poses[position], hits)
                    used_scans.append(scan)
                    used_poses.append(poses[position])
                bar.update()
                if stop.requested:
                    interrupted = True
                    break
            if front_end is not None and pending:
                front_end.finish()
                pending = [(scan, pose) for scan, pose, kept in
                           zip(pending, front_end.scan_poses(), keep[:len(pending)]) if kept]
                map_T_laser = np.array([se2.compose(pose, sensor.base_T_laser) for _, pose in pending])
                mapper = OccupancyMapper(config.resolution,
                                         _bounds(map_T_laser, config.max_mapping_range, config.resolution),
                                         clearing_range=config.max_mapping_range)
                for scan, pose in pending:
                    _integrate(mapper, config, sensor, log.ranges[scan].astype(float), pose, hits)
                    used_scans.append(scan)
                    used_poses.append(pose)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            bar.close()
    if not used_scans:
        raise ConfigError(f"map: no scan of {options.source} went into the map (interrupted before the first, or "
                          f"--scans {options.scans} left none)")
    with interrupts.deferred() as stop:  # a signal now marks the map interrupted, and costs no file
        grid = _crop(mapper.to_grid())
        stamps, used_poses = log.stamps[np.array(used_scans)], np.array(used_poses)
        spread = surface_spread(grid, np.vstack(hits), sensor.noise_stddev)
        figures.update({
            "scans": options.scans, "scans_used": len(used_scans),
            "scans_without_pose": int((~has_pose).sum()),
            "scans_left_out": int((has_pose & ~keep).sum()),  # by --scans even / odd
            "resolution": config.resolution, "max_mapping_range_m": config.max_mapping_range,
            "occupied_cells": int(grid.occupied.sum()), "width": grid.width, "height": grid.height,
            # the localizer pulls a laser-built map's walls back by this (its hit cells grow into free
            # space by about the laser's noise); on a real log the noise is a datasheet guess and the
            # pull-back cost ekf-icp 2.5 points of poses within 10 cm on Intel (98.5% -> 96.0%): none
            "laser_noise_stddev_m": 0.0,
            "log_laser_noise_stddev_m": sensor.noise_stddev,
            "surface_points_stddev_m": spread,
            "surface_points_stddev_source": "the mapped returns' point-to-line spread about the map, less the "
                                            "laser's noise (no true geometry)",
            "front_end_failed_scans": front_end.front_end.failed_scans if front_end is not None else None,
            "front_end_rejected_registrations":
                front_end.front_end.rejected_registrations if front_end is not None else None,
            **({"back_end": front_end.figures()} if front_end is not None else {}),
            "wall_seconds": time.perf_counter() - began,
        })
        if options.relations is not None:
            from duckiesim.relations import load_relations, relation_errors

            figures["relations"] = relation_errors(stamps, used_poses, load_relations(options.relations)).summary()
        if bag is not None:
            _write_bag(bag, log, sensor, np.array(used_scans), used_poses, grid)
        if graph_recording is not None:
            from duckiesim.viz import finish_graph_recording

            finish_graph_recording(graph_recording, front_end, grid)
        if prefix is not None:
            prefix = Path(prefix)
            save_map(grid, prefix)
            tum.write_tum(prefix.with_name(prefix.name + ".tum"), stamps, used_poses)
            outputs.write_yaml(prefix.with_name(prefix.name + ".config.yaml"),
                               {"mapping": to_dict(config), "log_map": to_dict(options)})
            if front_end is not None:
                outputs.write_json(prefix.with_name(prefix.name + ".graph.json"), front_end.graph_document())
        figures["interrupted"] = interrupted or stop.requested
        if prefix is not None:
            outputs.write_json(prefix.with_name(prefix.name + ".json"), figures)  # last: it says whether all is there
    return figures


def _write_bag(path: Path, log, sensor, scans: np.ndarray, map_T_base: np.ndarray, grid) -> None:
    """The map's scans in stamp order (a reference may be matched out of order), then the map."""
    from duckiesim import bagwriter
    from duckiesim.config import RunConfig

    order = np.argsort(log.stamps[scans], kind="stable")
    recorder = bagwriter.BagRecorder(path, RunConfig().bag, bagwriter.LaserFields.of_sensor(sensor),
                                     bagwriter.planar_matrix4(sensor.base_T_laser), "laser",
                                     start_stamp=float(log.stamps[scans[order[0]]]))

    def write():
        for index in order:
            scan = scans[index]
            recorder.record(float(log.stamps[scan]), log.ranges[scan], log.odom_T_base[scan],
                            estimate=map_T_base[index], covariance=np.zeros((3, 3)))
        recorder.write_map(grid, float(log.stamps[scans[order[-1]]]))

    bagwriter.recording(recorder, write)  # closed whole, or removed on a fault


def _integrate(mapper: OccupancyMapper, config: MappingConfig, sensor, ranges: np.ndarray, map_T_base, hits: list):
    """One scan into the grid at ``map_T_base``; its mapped returns (map frame) appended to ``hits``."""
    within = np.where(ranges > config.max_mapping_range, np.inf, ranges)
    mapped = shadow_filter(within, sensor.angles, config.shadow_min_angle_deg)
    map_T_laser = se2.compose(map_T_base, sensor.base_T_laser)
    mapper.integrate(map_T_laser, mapped, sensor.angles, sensor.range_max, sensor.range_min)
    hits.append(se2.transform_points(map_T_laser, scan_to_points(mapped, sensor.angles)))
