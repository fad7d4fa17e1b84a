"""Visualization behind one interface; every ``rr.log`` call of duckiesim lives in this module.

``NullViz`` does nothing (headless runs); ``RerunViz`` writes a rerun recording (``--rrd``) or
streams to a spawned viewer (``--spawn``). Static data (the world's obstacles, the map cloud) is
logged once; each scan logs the poses, paths, scan points, uncertainty ellipse and error series on
the ``sim_time`` and ``scan`` timelines.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Protocol

import numpy as np

from duckiesim import se2
from duckiesim.metrics import NEES_BOUND_99


class Viz(Protocol):
    def log_world(self, world, robot, localizer) -> None: ...

    def log_step(self, index: int, frame, estimate) -> None: ...

    def close(self) -> None: ...


class NullViz:
    """The stand-in for headless runs."""

    def log_world(self, world, robot, localizer) -> None:
        pass

    def log_step(self, index: int, frame, estimate) -> None:
        pass

    def close(self) -> None:
        pass


def covariance_ellipse(covariance_xy: np.ndarray, sigma: float = 3.0) -> tuple[np.ndarray, float]:
    """(half axes, angle) of the sigma-ellipse of a 2x2 covariance (the original's marker)."""
    values, vectors = np.linalg.eigh(covariance_xy)
    values = np.clip(values, 0.0, None)
    angle = float(np.arctan2(vectors[1, 1], vectors[0, 1]))
    return sigma * np.sqrt(values[::-1]), angle


def _polygon3(points_xy: np.ndarray, z: float = 0.0, closed: bool = True) -> np.ndarray:
    points = np.column_stack([points_xy, np.full(len(points_xy), z)])
    return np.vstack([points, points[:1]]) if closed else points


class RerunViz:
    def __init__(self, rrd_path: Path | None = None, spawn: bool = False, application_id: str = "duckiesim"):
        import rerun as rr

        self.rr = rr
        self.stream = rr.RecordingStream(application_id)
        if rrd_path is not None:
            Path(rrd_path).parent.mkdir(parents=True, exist_ok=True)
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

    def _spawn_viewer(self) -> None:
        """Start the viewer that rerun-sdk installs beside this Python (a venv's bin need not be
        on PATH), or say in one line why not."""
        import shutil
        import sys

        from duckiesim.errors import DuckiesimError

        import os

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

    def _send_layout(self) -> None:
        """Open on the map beside the plots, with no fiddling."""
        import rerun.blueprint as rrb

        self.stream.send_blueprint(rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial3DView(origin="world", name="map (top view)"),
                rrb.Vertical(
                    rrb.TimeSeriesView(origin="errors", name="errors"),
                    rrb.TimeSeriesView(origin="consistency", name="NEES and its chi2 99% bound"),
                    rrb.TimeSeriesView(origin="localizer", name="localizer"),
                    rrb.TextLogView(origin="health", name="health"),
                ),
                column_shares=[3, 2],
            ),
            collapse_panels=True,
        ))

    def log_world(self, world, robot, localizer) -> None:
        rr, stream = self.rr, self.stream
        self._send_layout()
        stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        strips = []
        for obstacle in world.obstacles:
            if obstacle.kind == "box":
                strips.append(_polygon3(obstacle.polygon()))
            else:
                t = np.linspace(0, 2 * np.pi, 33)
                strips.append(_polygon3(obstacle.center_xy + obstacle.half_size_xy[0] *
                                        np.column_stack([np.cos(t), np.sin(t)]), closed=False))
        stream.log("world/obstacles", rr.LineStrips3D(strips, colors=[[200, 200, 190]]), static=True)
        map_points = getattr(localizer, "map_points", None)
        if map_points is not None:
            stream.log("world/map", rr.Points3D(_polygon3(map_points, closed=False), radii=0.01,
                                                colors=[[120, 120, 255]]), static=True)
        self._footprint = robot.footprint_xy
        self._angles = robot.laser.angles
        self._base_T_laser = robot.base_T_laser
        self._start = world.spawn_map_T_base

    def _log_pose(self, path: str, map_T_base, color) -> None:
        rr = self.rr
        x, y, yaw = map_T_base
        self.stream.log(path, rr.Transform3D(translation=[x, y, 0.0], rotation=rr.RotationAxisAngle(axis=[0, 0, 1],
                                                                                                 radians=yaw)))
        if self._footprint is not None:
            self.stream.log(f"{path}/footprint", rr.LineStrips3D([_polygon3(self._footprint)], colors=[color]))

    def log_step(self, index: int, frame, estimate) -> None:
        rr, stream = self.rr, self.stream
        stream.set_time("sim_time", duration=float(frame.stamp))
        stream.set_time("scan", sequence=index)
        self._log_pose("world/truth", frame.map_T_base, [40, 200, 40])
        self._true_path.append([*frame.map_T_base[:2], 0.0])
        self._odometry_path.append([*se2.compose(self._start, frame.odom_T_base)[:2], 0.0])
        if index % 10 == 0:
            stream.log("world/paths/truth", rr.LineStrips3D([self._true_path], colors=[[40, 200, 40]]))
            stream.log("world/paths/odometry", rr.LineStrips3D([self._odometry_path], colors=[[150, 150, 150]]))
        pose_for_scan = frame.map_T_base
        if estimate is not None:
            pose_for_scan = estimate.map_T_base
            self._log_pose("world/estimate", estimate.map_T_base, [230, 60, 60])
            self._estimate_path.append([*estimate.map_T_base[:2], 0.0])
            if index % 10 == 0:
                stream.log("world/paths/estimate", rr.LineStrips3D([self._estimate_path], colors=[[230, 60, 60]]))
            half_axes, angle = covariance_ellipse(estimate.covariance[:2, :2])
            stream.log("world/estimate_ellipse", rr.Ellipsoids3D(
                centers=[[*estimate.map_T_base[:2], 0.0]], half_sizes=[[*half_axes, 0.001]],
                rotation_axis_angles=[rr.RotationAxisAngle(axis=[0, 0, 1], radians=angle)],
                colors=[[230, 60, 60, 80]], fill_mode="solid"))
            error = estimate.map_T_base - frame.map_T_base
            error[2] = se2.wrap_angle(error[2])
            stream.log("errors/x", rr.Scalars(error[0]))
            stream.log("errors/y", rr.Scalars(error[1]))
            stream.log("errors/yaw", rr.Scalars(error[2]))
            stream.log("errors/position", rr.Scalars(float(np.hypot(error[0], error[1]))))
            stream.log("errors/yaw_sigma3", rr.Scalars(3.0 * np.sqrt(estimate.covariance[2, 2])))
            nees = float(error @ np.linalg.solve(estimate.covariance, error))
            stream.log("consistency/nees", rr.Scalars(nees))
            stream.log("consistency/chi2_99", rr.Scalars(NEES_BOUND_99))
            stream.log("localizer/corrected", rr.Scalars(float(estimate.corrected)))
            if estimate.inlier_share is not None:
                stream.log("localizer/inlier_share", rr.Scalars(float(estimate.inlier_share)))
            stream.log("localizer/tracking", rr.Scalars(float(estimate.health == "tracking")))
            if estimate.health != self._health:
                level = {"tracking": "INFO", "uncertain": "WARN", "lost": "ERROR"}.get(estimate.health, "INFO")
                stream.log("health", rr.TextLog(f"{frame.stamp:.3f} s: {estimate.health}", level=level))
                self._health = estimate.health
        map_T_laser = se2.compose(pose_for_scan, self._base_T_laser)
        valid = np.isfinite(frame.ranges)
        ranges = frame.ranges[valid].astype(float)
        points = se2.transform_points(map_T_laser, np.column_stack([ranges * np.cos(self._angles[valid]),
                                                                    ranges * np.sin(self._angles[valid])]))
        colors = np.tile([[250, 200, 40]], (len(points), 1))
        inliers = getattr(estimate, "inliers", None) if estimate is not None else None
        if inliers is not None and len(inliers) == len(points):
            colors[inliers] = [40, 220, 220]
        stream.log("world/scan", rr.Points3D(_polygon3(points, closed=False), radii=0.015, colors=colors))

    def close(self) -> None:
        # bounded, and a viewer that went away (closed, or no GPU) must not cost the run its files
        try:
            self.stream.flush(timeout_sec=10.0)
        except RuntimeError as error:
            logging.getLogger(__name__).warning("the rerun viewer went away before the end of the run (%s)",
                                                str(error).splitlines()[0])
        self.stream.disconnect()
