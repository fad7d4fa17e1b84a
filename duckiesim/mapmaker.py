"""``duckiesim map``: drive a world, estimate the poses with the scan-matching front end (or take
the true ones), build a log-odds occupancy grid, save it in the ROS map_server format, and measure
it against the world's true geometry.

Writes PREFIX.pgm + PREFIX.yaml (the map), PREFIX.tum (the poses the map was built from) and
PREFIX.json (map quality and the front end's drift against the true path).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from duckiesim import outputs, se2, tum
from duckiesim.config import RunConfig
from duckiesim.maps import OccupancyGrid, grid_to_points, save_map, signed_distance
from duckiesim.mapping import OccupancyMapper, map_quality
from duckiesim.run import prepare
from duckiesim.scan import scan_to_points, shadow_filter
from duckiesim.slam import ScanMatchingFrontEnd
from duckiesim.world import obstacle_shapes

# A true surface point counts as seen if a return that the grid takes (within the mapping range,
# not grazing), placed with the true pose, lands this close to it. The figure with grazing returns
# counted as seen too is reported beside it.
SEEN_TOLERANCE_M = 0.03


@dataclass(frozen=True)
class MapConfig:
    resolution: float = 0.02
    poses: str = "slam"  # "slam" | "truth"
    scan_stride: int = 4  # use every this many scans (10 Hz at the default 40 Hz laser)
    max_mapping_range: float = 12.0  # like gmapping's maxUrange: farther returns only clear
    shadow_min_angle_deg: float = 10.0  # grazing returns are left out of the grid
    beam_stride: int = 1  # the front end registers every this many beams (halving lost 0.5 deg of yaw)


def _crop(grid: OccupancyGrid, margin_cells: int = 10) -> OccupancyGrid:
    known = grid.occupancy != -1
    rows, cols = np.nonzero(known)
    r0, r1 = max(0, rows.min() - margin_cells), min(grid.height, rows.max() + margin_cells + 1)
    c0, c1 = max(0, cols.min() - margin_cells), min(grid.width, cols.max() + margin_cells + 1)
    x0, y0, yaw = grid.origin
    return OccupancyGrid(occupancy=grid.occupancy[r0:r1, c0:c1].copy(), resolution=grid.resolution,
                         origin=(x0 + c0 * grid.resolution, y0 + r0 * grid.resolution, yaw))


def build_map(run_config: RunConfig, map_config: MapConfig, prefix: Path | None, progress: bool = True,
              driver=None) -> dict:
    from tqdm import tqdm

    setup = prepare(run_config, driver)
    simulation, robot, driver = setup.simulation, setup.robot, setup.driver
    laser = robot.laser
    start = setup.world.spawn_map_T_base
    reach = laser.range_max
    mapper = OccupancyMapper(map_config.resolution, (start[0] - reach, start[1] - reach,
                                                     start[0] + reach, start[1] + reach),
                             clearing_range=map_config.max_mapping_range)
    front_end = ScanMatchingFrontEnd(robot.base_T_laser, start)
    beams = slice(None, None, map_config.beam_stride)
    stamps, estimated, truth, hits, grazing_hits = [], [], [], [], []
    grid_seconds = front_end_seconds = 0.0
    wall_start = time.perf_counter()
    total = int(round(run_config.duration / laser.period))
    pose = simulation.map_T_base()
    interrupted = False
    with tqdm(total=total, unit="scan", delay=1.0, disable=not progress, leave=False, desc="map") as bar:
        try:
            for index in range(total):
                v, w = driver.command(simulation.time, pose)
                simulation.set_cmd_vel(v, w)
                frame = simulation.advance_to_next_scan()
                pose = frame.map_T_base
                bar.update()
                if index % map_config.scan_stride == 0:
                    began = time.perf_counter()
                    if map_config.poses == "slam":
                        map_T_base = front_end.step(frame.odom_T_base,
                                                    scan_to_points(frame.ranges[beams], laser.angles[beams]))
                    else:
                        map_T_base = frame.map_T_base
                    middle = time.perf_counter()
                    # Grazing returns from far away smear walls: beyond the mapping range, clear only.
                    mapped = np.where(frame.ranges > map_config.max_mapping_range, np.inf, frame.ranges)
                    mapped = shadow_filter(mapped, laser.angles, map_config.shadow_min_angle_deg)
                    mapper.integrate(se2.compose(map_T_base, robot.base_T_laser), mapped, laser.angles,
                                     laser.range_max, laser.range_min)
                    grid_seconds += time.perf_counter() - middle
                    front_end_seconds += middle - began
                    stamps.append(frame.stamp)
                    estimated.append(map_T_base)
                    truth.append(frame.map_T_base)
                    hits.append(se2.transform_points(frame.map_T_laser, scan_to_points(mapped, laser.angles)))
                    within = np.where(frame.ranges > map_config.max_mapping_range, np.inf, frame.ranges)
                    grazing_hits.append(se2.transform_points(frame.map_T_laser, scan_to_points(within, laser.angles)))
                if driver.finished and not getattr(driver, "keep_running", False):
                    break
        except KeyboardInterrupt:
            interrupted = True
    wall = time.perf_counter() - wall_start
    grid = _crop(mapper.to_grid())
    polygons, circles = obstacle_shapes(setup.world.obstacles)
    from duckiesim.maps import sample_surface_points

    surface = sample_surface_points(polygons, circles, spacing=0.01)
    seen_distance, _ = cKDTree(np.vstack(hits)).query(surface, distance_upper_bound=SEEN_TOLERANCE_M)
    quality = map_quality(grid, surface, surface[np.isfinite(seen_distance)])
    grazing_distance, _ = cKDTree(np.vstack(grazing_hits)).query(surface, distance_upper_bound=SEEN_TOLERANCE_M)
    quality["surface_covered_incl_grazing"] = map_quality(grid, surface, surface[np.isfinite(grazing_distance)])[
        "surface_covered"]
    # How far the points a localizer matches against lie from the true surfaces: the localizer
    # takes this as the map's surface error (see localizer.make_localizer).
    matched = grid_to_points(grid, surface_offset_m=laser.noise_stddev)
    offsets = signed_distance(matched, polygons, circles)
    offsets = offsets[np.abs(offsets) < 5 * map_config.resolution]
    estimated, truth = np.array(estimated), np.array(truth)
    errors = np.hypot(*(estimated[:, :2] - truth[:, :2]).T)
    figures = {
        "world": setup.world.name, "poses": map_config.poses, "resolution": map_config.resolution,
        "seed": run_config.seed, "trajectory": run_config.trajectory, "sim_seconds": float(stamps[-1]),
        "wall_seconds": wall, "scans_used": len(stamps),
        **quality,
        "laser_noise_stddev_m": laser.noise_stddev,  # of the laser that built the map
        "surface_points_bias_m": float(offsets.mean()),
        "surface_points_stddev_m": float(offsets.std()),
        "front_end_end_drift_m": float(errors[-1]),
        "front_end_max_error_m": float(errors.max()),
        "front_end_end_yaw_drift_deg": float(np.degrees(abs(se2.wrap_angle(estimated[-1, 2] - truth[-1, 2])))),
        "front_end_us_per_scan": 1e6 * front_end_seconds / len(stamps),
        "grid_update_us_per_scan": 1e6 * grid_seconds / len(stamps),
        "front_end_failed_scans": front_end.failed_scans,
        "interrupted": interrupted,
    }
    if prefix is not None:
        prefix = Path(prefix)
        save_map(grid, prefix)
        tum.write_tum(prefix.with_name(prefix.name + ".tum"), np.array(stamps), estimated)
        outputs.write_json(prefix.with_name(prefix.name + ".json"), figures)
    return figures
