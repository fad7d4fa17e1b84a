"""``duckiesim map``: drive a world, estimate the poses with the scan-matching front end (or take
the true ones), build a log-odds occupancy grid, save it in the ROS map_server format, and measure
it against the world's true geometry.

Writes PREFIX.pgm + PREFIX.yaml (the map), PREFIX.tum (the poses the map was built from) and
PREFIX.json (map quality and the front end's drift against the true path).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from duckiesim import config as configuration
from duckiesim import interrupts, outputs, se2, tum
from duckiesim.config import RunConfig
from duckiesim.errors import ConfigError, WorldError
from duckiesim.limits import MAP_GRID_MARGIN_M, MAX_GRID_CELLS, MAX_MAP_RETURNS
from duckiesim.maps import OccupancyGrid, grid_to_points, save_map, signed_distance
from duckiesim.mapping import MappingConfig, OccupancyMapper, map_quality
from duckiesim.runner import execute, prepare
from duckiesim.scan import scan_to_points, shadow_filter
from duckiesim.graphslam import GraphSlam
from duckiesim.world import obstacle_bounds, obstacle_shapes

# A true surface point counts as seen if a return that the grid takes (within the mapping range,
# not grazing), placed with the true pose, lands this close to it. The figure with grazing returns
# counted as seen too is reported beside it.
SEEN_TOLERANCE_M = 0.03


def _crop(grid: OccupancyGrid, margin_cells: int = 10, lattice=None) -> OccupancyGrid:
    """The grid cut to its known cells plus a margin. ``lattice`` (x0, y0, columns, rows): the
    grid's cell (0, 0) is cell (rows, columns) of a lattice whose origin is (x0, y0)."""
    known = grid.occupancy != -1
    rows, cols = np.nonzero(known)
    r0, r1 = max(0, rows.min() - margin_cells), min(grid.height, rows.max() + margin_cells + 1)
    c0, c1 = max(0, cols.min() - margin_cells), min(grid.width, cols.max() + margin_cells + 1)
    x0, y0, yaw = grid.origin
    dc = dr = 0
    if lattice is not None:
        x0, y0, dc, dr = lattice
    return OccupancyGrid(occupancy=grid.occupancy[r0:r1, c0:c1].copy(), resolution=grid.resolution,
                         origin=(x0 + (dc + c0) * grid.resolution, y0 + (dr + r0) * grid.resolution, yaw))


def grid_extent(setup, config: MappingConfig):
    """The mapping grid: (lattice origin x0, y0; first column and row; columns, rows). It spans the
    world's obstacles, the start and the route, plus limits.MAP_GRID_MARGIN_M (beams that leave it
    are clipped: nothing to map out there), on the lattice of cells anchored range_max from the
    start that maps have always used. Refused above limits.MAX_GRID_CELLS, before any work."""
    start, resolution = setup.world.spawn_map_T_base, config.resolution
    if not setup.world.obstacles:
        raise WorldError(f"{setup.world.source}: no obstacle at the laser's height: nothing to map")
    low, high = obstacle_bounds(setup.world.obstacles)
    points = [low, high, start[:2]]
    path = getattr(setup.driver, "path", None)
    if path is not None and len(path):
        points += [np.min(path, axis=0), np.max(path, axis=0)]
    low = np.min(points, axis=0) - MAP_GRID_MARGIN_M
    high = np.max(points, axis=0) + MAP_GRID_MARGIN_M
    x0, y0 = start[0] - setup.robot.laser.range_max, start[1] - setup.robot.laser.range_max
    first_col, first_row = (int(np.floor((low[0] - x0) / resolution)), int(np.floor((low[1] - y0) / resolution)))
    cols = int(np.ceil((high[0] - x0) / resolution)) - first_col
    rows = int(np.ceil((high[1] - y0) / resolution)) - first_row
    if cols * rows > MAX_GRID_CELLS:
        needed = np.sqrt((high[0] - low[0]) * (high[1] - low[1]) / MAX_GRID_CELLS)
        if needed > 1.0:  # the coarsest grid a map may have
            raise ConfigError(f"map: the world, its route and start span {high[0] - low[0]:.4g} x "
                              f"{high[1] - low[1]:.4g} m, more than a map can cover ({MAX_GRID_CELLS:.3g} cells "
                              f"of at most 1 m): keep the start and route near the world")
        raise ConfigError(f"map: a {resolution:g} m grid over {high[0] - low[0]:.4g} x {high[1] - low[1]:.4g} m (the "
                          f"world, its route and start, plus {MAP_GRID_MARGIN_M:g} m) has {cols * rows:.3g} cells, more "
                          f"than {MAX_GRID_CELLS:.3g}: raise --resolution (mapping.resolution) to at least "
                          f"{needed:.2g} m")
    return x0, y0, first_col, first_row, cols, rows


def check_returns(run_config: RunConfig, laser, config: MappingConfig) -> None:
    """The returns kept to measure the map (32 bytes each) stay within limits.MAX_MAP_RETURNS."""
    scans = np.ceil(run_config.duration * laser.update_rate / config.scan_stride)
    returns = scans * laser.samples
    if returns > MAX_MAP_RETURNS:
        raise ConfigError(f"map: {run_config.duration:g} s of {laser.samples} beams at {laser.update_rate:g} Hz, "
                          f"every {config.scan_stride} scans, keeps {returns:.3g} returns to measure the map "
                          f"(~{returns * 32 / 1e9:.1f} GB), more than {MAX_MAP_RETURNS:.3g}: shorten --duration or "
                          f"raise mapping.scan_stride")


class _MapBuilder:
    """Consumes the run loop's scans: estimates the pose (graph SLAM or truth) of every
    ``scan_stride``-th scan; ``finish`` puts them in the grid at their final poses (the back end
    moves them until the last loop closes)."""

    def __init__(self, setup, config: MappingConfig):
        robot, start = setup.robot, setup.world.spawn_map_T_base
        self.config, self.laser, self.base_T_laser = config, robot.laser, robot.base_T_laser
        self.beam_angles = robot.beam_angles
        x0, y0, first_col, first_row, cols, rows = grid_extent(setup, config)
        res = config.resolution
        self.lattice = (x0, y0, first_col, first_row)
        x_min, y_min = x0 + first_col * res, y0 + first_row * res
        self.mapper = OccupancyMapper(res, (x_min, y_min, x_min + cols * res, y_min + rows * res),
                                      clearing_range=config.max_mapping_range)
        self.slam = GraphSlam(robot.base_T_laser, start, config.front_end, config.back_end, robot.laser.angle_increment)
        self.stamps, self.live, self.truth, self.hits, self.grazing_hits, self.mapped = [], [], [], [], [], []
        self.estimated: np.ndarray | None = None  # by finish: every used scan's final pose ...
        self.front_end_only: np.ndarray | None = None  # ... and the one the front end alone gave it
        self.grid_seconds = self.front_end_seconds = 0.0

    def __call__(self, index: int, frame, estimate) -> None:
        config, laser = self.config, self.laser
        if index % config.scan_stride:
            return
        beams = slice(None, None, config.beam_stride)
        began = time.perf_counter()
        if config.poses == "slam":
            map_T_base = self.slam.step(frame.stamp, frame.odom_T_base,
                                        scan_to_points(frame.ranges[beams], self.beam_angles[beams]))
        else:
            map_T_base = frame.map_T_base
        self.front_end_seconds += time.perf_counter() - began
        # Grazing returns from far away smear walls: beyond the mapping range, clear only.
        within = np.where(frame.ranges > config.max_mapping_range, np.inf, frame.ranges)
        mapped = shadow_filter(within, self.beam_angles, config.shadow_min_angle_deg)
        # appended last and together: an interrupt leaves the lists the same length
        hits = se2.transform_points(frame.map_T_laser, scan_to_points(mapped, self.beam_angles))
        grazing_hits = se2.transform_points(frame.map_T_laser, scan_to_points(within, self.beam_angles))
        self.stamps.append(frame.stamp)
        self.live.append(map_T_base)
        self.truth.append(frame.map_T_base)
        self.mapped.append(mapped)
        self.hits.append(hits)
        self.grazing_hits.append(grazing_hits)

    def finish(self) -> None:
        """The last optimization, then every used scan into the grid at its final pose."""
        if self.config.poses == "slam":
            self.slam.finish()
            self.estimated = self.slam.scan_poses()[:len(self.stamps)]
            self.front_end_only = self.slam.scan_poses(without_closures=True)[:len(self.stamps)]
        else:
            self.estimated = np.array(self.truth)
        began = time.perf_counter()
        laser = self.laser
        for map_T_base, mapped in zip(self.estimated, self.mapped):
            self.mapper.integrate(se2.compose(map_T_base, self.base_T_laser), mapped, self.beam_angles,
                                  laser.range_max, laser.range_min)
        self.grid_seconds += time.perf_counter() - began


def build_map(run_config: RunConfig, prefix: Path | None, progress: bool = True, driver=None,
              realtime: bool = False, bag: Path | None = None, rrd: Path | None = None) -> dict:
    """Drive ``run_config``'s world (its ``mapping`` section says how to map) through the run loop,
    build the grid and measure it; writes PREFIX.pgm/.yaml/.tum/.json/.config.yaml. ``bag``: a
    ROS 2 bag of the run (bagwriter: ``/estimate`` the front end's poses, ``/map`` the map built);
    ``rrd``: a rerun recording of the pose graph as it grows (viz.GraphRecording)."""
    map_config = run_config.mapping
    run_config = dataclasses.replace(run_config, localizer="none")
    setup = prepare(run_config, driver)
    check_returns(run_config, setup.robot.laser, map_config)
    builder = _MapBuilder(setup, map_config)
    recorder, on_step = None, builder
    graph_recording = None
    if rrd is not None and map_config.poses == "slam":
        from duckiesim.viz import record_graph_slam

        graph_recording = record_graph_slam(builder.slam, rrd)
    if bag is not None:
        from duckiesim import bagwriter

        recorder = bagwriter.recorder_for_run(bag, setup)  # no localizer: no map until the end

        def on_step(index, frame, estimate):
            used = len(builder.stamps)
            builder(index, frame, estimate)
            pose = builder.live[-1] if len(builder.stamps) > used else None  # SLAM's estimate then, at scans it took
            recorder.record(frame.stamp, frame.ranges, frame.odom_T_base, frame.map_T_base, pose,
                            None if pose is None else np.zeros((3, 3)))
    try:
        log, interrupted, wall = execute(setup, progress=progress, realtime=realtime, on_step=on_step)
        with interrupts.deferred() as stop:  # a signal now marks the map interrupted, and costs no file
            figures = _finish(setup, builder, map_config, run_config, prefix, interrupted, wall, stop, recorder,
                              graph_recording)
    except KeyboardInterrupt:
        if recorder is not None:
            recorder.close()
        raise
    except BaseException:
        if recorder is not None:
            recorder.abort()
        raise
    return figures


# A closure whose measured pose is this far from the true one joined two different places.
FALSE_CLOSURE_M = 0.3
FALSE_CLOSURE_DEG = 10.0


def _closures_against_truth(slam, stamps, truth: np.ndarray) -> dict:
    """Each accepted closure's measurement against the true relative pose of its two nodes: how
    far off the worst one is (in all directions, and along those its scan fixes: a closure carries
    next to no information along a corridor's axis), and how many joined different places (the
    simulator knows)."""
    index = {stamp: k for k, stamp in enumerate(stamps)}
    fixed_variance = 2.0 * slam.config.closure_sigma_m ** 2
    errors = []
    for closure in slam.closures:
        if closure.status != "accepted":
            continue
        true = se2.between(truth[index[slam.node_stamps[closure.anchor]]], truth[index[slam.node_stamps[closure.node]]])
        error = se2.between(true, np.array(closure.anchor_T_base))
        # the translation's marginal covariance: the directions it is precise along
        values, vectors = np.linalg.eigh(np.linalg.inv(slam.graph.information(closure.edge))[:2, :2])
        along_fixed = vectors[:, values <= fixed_variance].T @ error[:2]
        errors.append((float(np.hypot(error[0], error[1])), float(np.degrees(abs(error[2]))),
                       float(np.linalg.norm(along_fixed))))
    errors = np.array(errors).reshape(-1, 3)
    return {"closures_true_error_max_m": float(errors[:, 0].max()) if len(errors) else None,
            "closures_true_error_max_fixed_m": float(errors[:, 2].max()) if len(errors) else None,
            "closures_true_error_max_deg": float(errors[:, 1].max()) if len(errors) else None,
            "closures_false_accepted": int(np.sum((errors[:, 0] > FALSE_CLOSURE_M)
                                                  | (errors[:, 1] > FALSE_CLOSURE_DEG)))}


def _finish(setup, builder: _MapBuilder, map_config: MappingConfig, run_config: RunConfig, prefix: Path | None,
            interrupted: bool, wall: float, stop: interrupts.Stop, recorder=None, graph_recording=None) -> dict:
    if not builder.stamps:
        raise ConfigError(f"map: the run ended before the first scan it would use "
                          f"(duration {run_config.duration:g} s)")
    builder.finish()
    laser, mapper, slam = setup.robot.laser, builder.mapper, builder.slam
    stamps, hits, grazing_hits = builder.stamps, builder.hits, builder.grazing_hits
    grid_seconds, front_end_seconds = builder.grid_seconds, builder.front_end_seconds
    grid = _crop(mapper.to_grid(), lattice=builder.lattice)
    if recorder is not None:  # the map built, at the last scan the grid took; the bag closed whole
        recorder.write_map(grid, stamps[-1])
        recorder.close()
    if graph_recording is not None:
        from duckiesim.viz import finish_graph_recording

        finish_graph_recording(graph_recording, slam, grid)
    polygons, circles = obstacle_shapes(setup.world.obstacles)
    from duckiesim.maps import sample_surface_points

    surface = sample_surface_points(polygons, circles, spacing=0.01)
    seen_distance, _ = cKDTree(np.vstack(hits)).query(surface, distance_upper_bound=SEEN_TOLERANCE_M)
    quality = map_quality(grid, surface, surface[np.isfinite(seen_distance)])
    grazing_distance, _ = cKDTree(np.vstack(grazing_hits)).query(surface, distance_upper_bound=SEEN_TOLERANCE_M)
    quality["surface_covered_incl_grazing"] = map_quality(grid, surface, surface[np.isfinite(grazing_distance)])[
        "surface_covered"]
    # How far the points a localizer matches against lie from the true surfaces: the localizer
    # takes this as the map's surface error (see map_source.py).
    matched = grid_to_points(grid, surface_offset_m=laser.noise_stddev)
    offsets = signed_distance(matched, polygons, circles)
    offsets = offsets[np.abs(offsets) < 5 * map_config.resolution]
    estimated, truth = builder.estimated, np.array(builder.truth)
    errors = np.hypot(*(estimated[:, :2] - truth[:, :2]).T)
    live_errors = np.hypot(*(np.array(builder.live)[:, :2] - truth[:, :2]).T)
    figures = {
        "world": setup.world.name, "poses": map_config.poses, "resolution": map_config.resolution,
        "seed": run_config.seed, "trajectory": run_config.trajectory, "sim_seconds": float(stamps[-1]),
        "wall_seconds": wall, "scans_used": len(stamps),
        **quality,
        "laser_noise_stddev_m": laser.noise_stddev,  # of the laser that built the map
        "surface_points_bias_m": float(offsets.mean()),
        # the pull-back into the walls that puts the points on the true surfaces on average (the
        # laser's stddev is a first guess: a noisier laser's walls stand less than one stddev out)
        "surface_offset_m": float(laser.noise_stddev + offsets.mean()),
        "surface_points_stddev_m": float(offsets.std()),
        # the map's poses (after the back end) against the true ones
        "front_end_end_drift_m": float(errors[-1]),
        "front_end_max_error_m": float(errors.max()),
        "front_end_end_yaw_drift_deg": float(np.degrees(abs(se2.wrap_angle(estimated[-1, 2] - truth[-1, 2])))),
        "ate_rmse_m": float(np.sqrt(np.mean(errors ** 2))),
        # the estimate as it was when each scan came (before later closures moved it)
        "live_ate_rmse_m": float(np.sqrt(np.mean(live_errors ** 2))),
        "live_max_error_m": float(live_errors.max()),
        # graph SLAM's whole step (front end, closure search, optimization); back_end splits it
        "front_end_us_per_scan": 1e6 * front_end_seconds / len(stamps),
        "grid_update_us_per_scan": 1e6 * grid_seconds / len(stamps),
        "front_end_failed_scans": slam.front_end.failed_scans,
        "front_end_rejected_registrations": slam.front_end.rejected_registrations,
        "back_end": None if map_config.poses != "slam" else {
            **slam.figures(),
            "front_end_only_ate_rmse_m": float(np.sqrt(np.mean(np.sum(
                (builder.front_end_only[:, :2] - truth[:, :2]) ** 2, axis=1)))),
            "front_end_only_end_drift_m": float(np.hypot(*(builder.front_end_only[-1, :2] - truth[-1, :2]))),
            **_closures_against_truth(slam, stamps, truth),
        },
        "interrupted": interrupted,
    }
    if prefix is not None:
        prefix = Path(prefix)
        save_map(grid, prefix)
        tum.write_tum(prefix.with_name(prefix.name + ".tum"), np.array(stamps), estimated)
        outputs.write_yaml(prefix.with_name(prefix.name + ".config.yaml"), configuration.to_dict(run_config))
        if map_config.poses == "slam":
            outputs.write_json(prefix.with_name(prefix.name + ".graph.json"), slam.graph_document())
    figures["interrupted"] = interrupted or stop.requested
    if prefix is not None:
        outputs.write_json(prefix.with_name(prefix.name + ".json"), figures)  # last: it says whether all is there
    return figures
