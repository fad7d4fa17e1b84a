"""Visualization behind one interface; every ``rr.log`` call of duckiesim lives in this module.

``NullViz`` does nothing (headless runs); ``RerunViz`` writes a rerun recording (``--rrd``),
streams to a spawned viewer (``--spawn``) or to a served web viewer (``--web``, ``webview``), or
writes and streams at once. What it draws of the localizer comes from the
localizer's ``drawables()`` (``localization.base.Drawables``) and its ``Estimate``; the truth
comes from the simulator's ``SensorFrame``. Static data (the world's obstacles, the map points)
is logged once; each scan logs the poses, paths, scan points (inliers marked), particles,
uncertainty ellipse, error series and the estimate's diagnostics on the ``sim_time`` and ``scan``
timelines.

The map is drawn with 2D archetypes in a ``Spatial2DView``, so it always opens looking straight
down. Rerun's 2D views put +y down the screen (image convention) and ignore ``ViewCoordinates``,
so ``world`` (map frame, all entities below it in map coordinates) carries a mirror transform
y -> -y to its parent ``/``, the view's origin: on screen x runs right and y up, as on a map.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Protocol

import numpy as np

from duckiesim import se2
from duckiesim.localization.base import Drawables
from duckiesim.metrics import NEES_BOUND_99

MAX_PARTICLES_DRAWN = 2000

# draw order in the map view, back to front
_ORDER_MAP, _ORDER_OBSTACLES, _ORDER_PATHS, _ORDER_PARTICLES, _ORDER_SCAN, _ORDER_ELLIPSE, _ORDER_POSES = (
    1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0)
_TRUTH, _ESTIMATE, _ODOMETRY = [40, 200, 40], [230, 60, 60], [150, 150, 150]


class Viz(Protocol):
    draws_localizer: bool  # False: the run loop need not ask the localizer for its drawables each scan

    def log_world(self, world, robot, drawables: Drawables) -> None: ...

    def log_step(self, index: int, frame, estimate, drawables: Drawables) -> None: ...

    def close(self) -> None: ...


class NullViz:
    """The stand-in for headless runs."""

    draws_localizer = False

    def log_world(self, world, robot, drawables: Drawables) -> None:
        pass

    def log_step(self, index: int, frame, estimate, drawables: Drawables) -> None:
        pass

    def close(self) -> None:
        pass


def covariance_ellipse(covariance_xy: np.ndarray, sigma: float = 3.0) -> tuple[np.ndarray, float]:
    """(half axes, angle) of the sigma-ellipse of a 2x2 covariance (the original's marker)."""
    values, vectors = np.linalg.eigh(covariance_xy)
    values = np.clip(values, 0.0, None)
    angle = float(np.arctan2(vectors[1, 1], vectors[0, 1]))
    return sigma * np.sqrt(values[::-1]), angle


def ellipse_polygon(center_xy, half_axes, angle: float, segments: int = 48) -> np.ndarray:
    """(segments + 1, 2) closed outline of an ellipse (2D views have no rotated ellipse)."""
    t = np.linspace(0.0, 2.0 * np.pi, segments + 1)
    local = np.column_stack([half_axes[0] * np.cos(t), half_axes[1] * np.sin(t)])
    return se2.transform_points((float(center_xy[0]), float(center_xy[1]), angle), local)


def particle_subset(count: int, limit: int = MAX_PARTICLES_DRAWN) -> np.ndarray:
    """Indices of at most ``limit`` of ``count`` particles, evenly strided (deterministic: the
    viewer must not draw from the run's random generator)."""
    if count <= limit:
        return np.arange(count)
    return np.unique(np.linspace(0, count - 1, limit).round().astype(int))


def weight_colors(weights: np.ndarray | None, count: int) -> np.ndarray:
    """(count, 3) colors from dim blue (weight 0) to bright magenta (the largest weight)."""
    low, high = np.array([70.0, 90.0, 200.0]), np.array([255.0, 40.0, 230.0])
    if weights is None:
        share = np.full(count, 0.5)
    else:
        w = np.where(np.isfinite(weights), np.asarray(weights, dtype=float), 0.0).clip(0.0, None)
        top = w.max() if len(w) else 0.0
        share = w / top if top > 0 else np.full(count, 0.5)
    return (low + share[:, None] * (high - low)).round().astype(np.uint8)


def _closed(points_xy: np.ndarray) -> np.ndarray:
    return np.vstack([points_xy, points_xy[:1]])


class RerunViz:
    draws_localizer = True

    def __init__(self, rrd_path: Path | None = None, spawn: bool = False, application_id: str = "duckiesim",
                 web_url: str | None = None):
        """``web_url``: a served web viewer's data server (``webview.WebAddress.data_url``) to stream to,
        beside the file ``rrd_path`` if both are given."""
        import rerun as rr

        self.rr = rr
        self.stream = rr.RecordingStream(application_id)
        if rrd_path is not None:
            Path(rrd_path).parent.mkdir(parents=True, exist_ok=True)
        if rrd_path is not None and web_url is not None:
            self.stream.set_sinks(rr.FileSink(str(rrd_path)), rr.GrpcSink(web_url))
        elif web_url is not None:
            self.stream.connect_grpc(web_url)
        elif rrd_path is not None:
            self.stream.save(str(rrd_path))
        elif spawn:
            self._spawn_viewer()
        self._true_path: list = []
        self._estimate_path: list = []
        self._odometry_path: list = []
        self._footprint = None
        self._angles = None
        self._base_T_laser = None
        self._start = None
        self._health = None
        self._particles_shown = False

    def _spawn_viewer(self) -> None:
        """Start the viewer that rerun-sdk installs beside this Python (a venv's bin need not be
        on PATH), or say in one line why not."""
        import os
        import shutil
        import sys

        from duckiesim.errors import DuckiesimError

        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise DuckiesimError("--spawn needs a display (DISPLAY is not set); use --rrd FILE instead")
        beside = Path(sys.executable).parent / "rerun"
        executable = str(beside) if beside.exists() else shutil.which("rerun")
        if executable is None:
            raise DuckiesimError("--spawn: no rerun viewer found (pip install rerun-sdk); use --rrd FILE instead")
        try:
            self.rr.spawn(executable_path=executable, recording=self.stream)
        except (RuntimeError, OSError) as error:
            raise DuckiesimError(f"--spawn: cannot start the rerun viewer: {error}; use --rrd FILE instead") from None

    def _send_layout(self, bounds: tuple[np.ndarray, np.ndarray] | None) -> None:
        """Open on the map seen from above beside the plots, with no fiddling. ``bounds``: the
        map frame's (low, high) corners to frame, if known."""
        import rerun.blueprint as rrb

        visual_bounds = None
        if bounds is not None:
            (x0, y0), (x1, y1) = bounds
            # in the view's frame ("/"), where the map's y is mirrored
            visual_bounds = rrb.VisualBounds2D(x_range=[float(x0), float(x1)], y_range=[float(-y1), float(-y0)])
        self.stream.send_blueprint(rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial2DView(origin="/", contents=["+ /world/**"], name="map (top view)",
                                  visual_bounds=visual_bounds),
                rrb.Vertical(
                    rrb.TimeSeriesView(origin="errors/position", name="position errors (m)"),
                    rrb.TimeSeriesView(origin="errors/yaw", name="yaw error and its 3-sigma bound (deg)"),
                    rrb.TimeSeriesView(origin="consistency", name="NEES and its chi2 99% bound"),
                    rrb.TimeSeriesView(origin="localizer", name="localizer"),
                    rrb.TextLogView(origin="health", name="health"),
                ),
                column_shares=[3, 2],
            ),
            collapse_panels=True,
        ))

    def log_world(self, world, robot, drawables: Drawables) -> None:
        rr, stream = self.rr, self.stream
        strips = []
        for obstacle in world.obstacles:
            if obstacle.kind == "box":
                strips.append(_closed(obstacle.polygon()))
            else:
                t = np.linspace(0, 2 * np.pi, 33)
                strips.append(obstacle.center_xy + obstacle.half_size_xy[0] * np.column_stack([np.cos(t), np.sin(t)]))
        map_points = drawables.map_points
        corners = list(strips)
        if map_points is not None and len(map_points):
            corners.append(np.asarray(map_points, dtype=float)[:, :2])
        bounds = None
        if corners:
            every = np.vstack(corners)
            margin = 0.3
            bounds = (every.min(axis=0) - margin, every.max(axis=0) + margin)
        self._send_layout(bounds)
        stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)  # for a 3D view, if one is opened
        stream.log("world", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)  # y up in the 2D view (see above)
        stream.log("world/obstacles", rr.LineStrips2D(strips, colors=[[200, 200, 190]], radii=0.01,
                                                      draw_order=_ORDER_OBSTACLES), static=True)
        if map_points is not None and len(map_points):
            stream.log("world/map", rr.Points2D(np.asarray(map_points, dtype=float)[:, :2], radii=0.01,
                                                colors=[[120, 120, 255]], draw_order=_ORDER_MAP), static=True)
        for path, name, color in (("errors/position/x", "x", [230, 120, 60]), ("errors/position/y", "y", [60, 160, 230]),
                                  ("errors/position/norm", "|xy|", [200, 60, 200]),
                                  ("errors/yaw/error", "yaw error", [230, 60, 60]),
                                  ("errors/yaw/plus_3sigma", "+3 sigma", [150, 150, 150]),
                                  ("errors/yaw/minus_3sigma", "-3 sigma", [150, 150, 150]),
                                  ("consistency/nees", "NEES", [230, 60, 60]),
                                  ("consistency/chi2_99", "chi2 99%", [150, 150, 150])):
            stream.log(path, rr.SeriesLines(names=name, colors=[color]), static=True)
        self._footprint = robot.footprint_xy
        self._angles = robot.beam_angles
        self._base_T_laser = robot.base_T_laser
        self._start = world.spawn_map_T_base

    def _log_pose(self, path: str, map_T_base, color) -> None:
        rr = self.rr
        x, y, yaw = (float(v) for v in map_T_base)
        self.stream.log(path, rr.Transform3D(translation=[x, y, 0.0], rotation=rr.RotationAxisAngle(axis=[0, 0, 1],
                                                                                                 radians=yaw)))
        if self._footprint is not None:
            self.stream.log(f"{path}/footprint", rr.LineStrips2D([_closed(self._footprint)], colors=[color],
                                                                 radii=0.01, draw_order=_ORDER_POSES))

    def log_step(self, index: int, frame, estimate, drawables: Drawables) -> None:
        rr, stream = self.rr, self.stream
        stream.set_time("sim_time", duration=float(frame.stamp))
        stream.set_time("scan", sequence=index)
        if frame.map_T_base is not None:  # a replay's reference has poses at some scans only
            self._log_pose("world/truth", frame.map_T_base, _TRUTH)
            self._true_path.append(np.asarray(frame.map_T_base[:2], dtype=float))
        self._odometry_path.append(se2.compose(self._start, frame.odom_T_base)[:2])
        if estimate is not None:
            self._estimate_path.append(np.asarray(estimate.map_T_base[:2], dtype=float))
        if index % 10 == 0:
            for path, points, color in (("world/paths/truth", self._true_path, _TRUTH),
                                        ("world/paths/odometry", self._odometry_path, _ODOMETRY),
                                        ("world/paths/estimate", self._estimate_path, _ESTIMATE)):
                if points:
                    stream.log(path, rr.LineStrips2D([np.array(points)], colors=[color], radii=0.01,
                                                     draw_order=_ORDER_PATHS))
        self._log_particles(drawables)
        pose_for_scan = frame.map_T_base
        if estimate is not None:
            pose_for_scan = estimate.map_T_base
            self._log_estimate(frame, estimate)
        map_T_laser = se2.compose(pose_for_scan, self._base_T_laser)
        valid = np.isfinite(frame.ranges)
        ranges = frame.ranges[valid].astype(float)
        points = se2.transform_points(map_T_laser, np.column_stack([ranges * np.cos(self._angles[valid]),
                                                                    ranges * np.sin(self._angles[valid])]))
        colors = np.tile(np.array([[250, 200, 40]], dtype=np.uint8), (len(points), 1))
        inliers = drawables.scan_inliers
        if inliers is not None and len(inliers) == len(points):
            colors[np.asarray(inliers, dtype=bool)] = [40, 220, 220]
        stream.log("world/scan", rr.Points2D(points, radii=0.015, colors=colors, draw_order=_ORDER_SCAN))

    def _log_particles(self, drawables: Drawables) -> None:
        rr, stream = self.rr, self.stream
        particles = drawables.particles
        if particles is None or len(particles) == 0:
            if self._particles_shown:  # the localizer has none now: no stale cloud
                stream.log("world/particles", rr.Clear(recursive=False))
                self._particles_shown = False
            return
        particles = np.asarray(particles, dtype=float)
        weights = drawables.particle_weights
        if weights is not None and len(weights) != len(particles):
            weights = None
        keep = particle_subset(len(particles))
        colors = weight_colors(None if weights is None else np.asarray(weights, dtype=float), len(particles))[keep]
        stream.log("world/particles", rr.Points2D(particles[keep, :2], radii=0.02, colors=colors,
                                                  draw_order=_ORDER_PARTICLES))
        self._particles_shown = True

    def _log_estimate(self, frame, estimate) -> None:
        rr, stream = self.rr, self.stream
        self._log_pose("world/estimate", estimate.map_T_base, _ESTIMATE)
        covariance = np.asarray(estimate.covariance, dtype=float)
        half_axes, angle = covariance_ellipse(covariance[:2, :2])
        stream.log("world/estimate_ellipse", rr.LineStrips2D(
            [ellipse_polygon(estimate.map_T_base[:2], half_axes, angle)], colors=[_ESTIMATE], radii=0.008,
            draw_order=_ORDER_ELLIPSE))
        stream.log("localizer/corrected", rr.Scalars(float(estimate.corrected)))
        stream.log("localizer/tracking", rr.Scalars(float(estimate.health == "tracking")))
        for key, value in estimate.diagnostics.items():
            stream.log(f"localizer/{rr.escape_entity_path_part(str(key))}", rr.Scalars(float(value)))
        if estimate.health != self._health:
            level = {"tracking": "INFO", "uncertain": "WARN", "lost": "ERROR"}.get(estimate.health, "INFO")
            stream.log("health", rr.TextLog(f"{frame.stamp:.3f} s: {estimate.health}", level=level))
            self._health = estimate.health
        if frame.map_T_base is None:  # no true (or reference) pose at this scan: no error to draw
            return
        error = np.asarray(estimate.map_T_base, dtype=float) - np.asarray(frame.map_T_base, dtype=float)
        error[2] = se2.wrap_angle(error[2])
        stream.log("errors/position/x", rr.Scalars(error[0]))
        stream.log("errors/position/y", rr.Scalars(error[1]))
        stream.log("errors/position/norm", rr.Scalars(float(np.hypot(error[0], error[1]))))
        yaw_bound = float(np.degrees(3.0 * np.sqrt(max(covariance[2, 2], 0.0))))
        stream.log("errors/yaw/error", rr.Scalars(float(np.degrees(error[2]))))
        stream.log("errors/yaw/plus_3sigma", rr.Scalars(yaw_bound))
        stream.log("errors/yaw/minus_3sigma", rr.Scalars(-yaw_bound))
        try:
            nees = float(error @ np.linalg.solve(covariance, error))
        except np.linalg.LinAlgError:
            nees = float("nan")
        stream.log("consistency/nees", rr.Scalars(nees))
        stream.log("consistency/chi2_99", rr.Scalars(NEES_BOUND_99))

    def close(self) -> None:
        # bounded, and a viewer that went away (closed, or no GPU) must not cost the run its files
        try:
            self.stream.flush(timeout_sec=10.0)
        except RuntimeError as error:
            logging.getLogger(__name__).warning("the rerun viewer went away before the end of the run (%s)",
                                                str(error).splitlines()[0])
        self.stream.disconnect()


class GraphRecording:
    """A mapping run's pose graph in a rerun recording as it grows (``duckiesim map --rrd``): on the
    ``scan_time`` timeline (seconds since the first scan; rerun keeps ``log_time`` for its own wall
    clock), the nodes' path as the graph has them
    (``graph/nodes``), the current scan at its node (``graph/scan``), accepted loop closures as
    segments between their two nodes (``graph/closures``, green) and those switched off
    (``graph/closures_off``, red), each time the graph changes; the map built, at the end
    (``graph/map``: its occupied cells)."""

    def __init__(self, rrd_path: Path, application_id: str = "duckiesim-map"):
        import rerun as rr

        self.rr = rr
        Path(rrd_path).parent.mkdir(parents=True, exist_ok=True)
        self.stream = rr.RecordingStream(application_id)
        self.stream.save(str(rrd_path))
        self.stream.log("graph", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)  # y up in the 2D view
        self._first_stamp: float | None = None

    def log_graph(self, stamp: float, node_poses: np.ndarray, closures: np.ndarray, enabled: np.ndarray,
                  scan_points_map: np.ndarray | None = None) -> None:
        """``closures`` (K, 2) node pairs, ``enabled`` (K,) whether each is still in the graph."""
        rr, stream = self.rr, self.stream
        if self._first_stamp is None:
            self._first_stamp = float(stamp)
        stream.set_time("scan_time", duration=float(stamp) - self._first_stamp)
        stream.log("graph/nodes", rr.LineStrips2D([node_poses[:, :2]], colors=[_ESTIMATE], radii=0.02))
        for path, chosen, color in (("graph/closures", enabled, [40, 200, 40]),
                                    ("graph/closures_off", ~enabled, [230, 60, 60])):
            pairs = closures[chosen]
            segments = np.stack([node_poses[pairs[:, 0], :2], node_poses[pairs[:, 1], :2]], axis=1) if len(pairs) \
                else np.zeros((0, 2, 2))
            stream.log(path, rr.LineStrips2D(segments, colors=[color], radii=0.01))
        if scan_points_map is not None:
            stream.log("graph/scan", rr.Points2D(scan_points_map, colors=[[250, 200, 40]], radii=0.02))

    def log_map(self, occupied_xy: np.ndarray) -> None:
        self.stream.log("graph/map", self.rr.Points2D(occupied_xy, colors=[[120, 120, 255]], radii=0.02))

    def close(self) -> None:
        self.stream.flush(timeout_sec=10.0)
        self.stream.disconnect()


def record_graph_slam(slam, rrd_path: Path) -> GraphRecording:
    """A GraphRecording fed by ``slam`` (graphslam.GraphSlam) as its graph grows; ``finish_graph_recording``
    closes it with the map."""
    recording = GraphRecording(rrd_path)

    def listener(graph_slam) -> None:
        recording.log_graph(graph_slam.node_stamps[-1], graph_slam.graph.poses, *graph_slam.loop_edges(),
                            graph_slam.latest_scan_in_map())

    slam.listener = listener
    return recording


def finish_graph_recording(recording: GraphRecording, slam, grid) -> None:
    """The optimized graph and the map, then the file closed."""
    if len(slam.graph):
        recording.log_graph(slam.node_stamps[-1], slam.graph.poses, *slam.loop_edges())
    rows, cols = np.nonzero(grid.occupied)
    recording.log_map(grid.cell_to_world(rows, cols))
    recording.close()
