"""A scan-matching front end for mapping: each scan is registered with kiss-icp against a local map
(the last ``local_map_keyframes`` keyframes; 0: every keyframe so far), starting from the previous
estimate moved by the wheel odometry and turned, within a few degrees, to where the scan best
overlays the local map (a correlative yaw search: wheel odometry can turn degrees wrong between two
scans, beyond what a robust registration recovers from). It never sees the simulator's true pose (only the start pose
it is told, which fixes where the map frame is). The back end (``graphslam.py``) moves its
keyframes when loops close and re-anchors it (``reanchor``).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from kiss_icp.mapping import VoxelHashMap
from scipy.spatial import cKDTree
from kiss_icp.registration import Registration

from duckiesim import se2
from duckiesim.mapping import FrontEndConfig


def voxel_thin(points: np.ndarray, voxel: float) -> np.ndarray:
    """The first point of each voxel: near returns are dense, far ones keep their weight."""
    if voxel <= 0 or len(points) == 0:
        return points
    _, first = np.unique(np.floor(points / voxel).astype(np.int64), axis=0, return_index=True)
    return points[np.sort(first)]


def xyz(points_xy: np.ndarray) -> np.ndarray:
    return np.column_stack([points_xy, np.zeros(len(points_xy))])


# the yaw search scores at most this many of the scan's points (spread along it)
YAW_SEARCH_POINTS = 150
# the odometry's recent yaw error is averaged over about this many scans
ODOMETRY_ERROR_SCANS = 50


class ScanMatchingFrontEnd:
    def __init__(self, base_T_laser: np.ndarray, start_map_T_base: np.ndarray, config: FrontEndConfig = FrontEndConfig(),
                 beam_increment_rad: float = np.radians(0.25)):
        self.config = config
        # the normal window in beams of this laser (at least one beam either side)
        self._normal_beams = max(1, int(round(np.radians(config.normal_window_deg) / max(abs(beam_increment_rad), 1e-9))))
        self.base_T_laser = np.asarray(base_T_laser, dtype=float)
        self.map_T_base = np.asarray(start_map_T_base, dtype=float).copy()
        self._map = VoxelHashMap(config.voxel_size_m, 1e6, config.max_points_per_voxel)
        self._registration = Registration(max_num_iterations=config.max_iterations,
                                          convergence_criterion=config.convergence, max_num_threads=1)
        self._last_odom: np.ndarray | None = None
        self._last_keyframe: np.ndarray | None = None
        # the local map's keyframes: [map_T_laser, points_laser], newest last
        self._window: deque = deque(maxlen=config.local_map_keyframes or None)
        self._map_tree: cKDTree | None = None  # the local map's points, for the yaw search; None: stale
        # the yaw offsets the search tries about the odometry's, nearest first (0 wins a tie)
        half = int(np.floor(config.yaw_search_deg / config.yaw_search_step_deg + 1e-9))
        offsets = np.radians(config.yaw_search_step_deg) * np.arange(-half, half + 1)
        self._yaw_offsets = offsets[np.argsort(np.abs(offsets), kind="stable")]
        # mean square of the odometry's yaw error per scan, as the registrations found it lately: the
        # prior on the search's turn widens for an odometry that has been degrees off
        self._odometry_yaw_error_ms = 0.0
        self.failed_scans = 0
        self.rejected_registrations = 0  # registrations that slid off, the guess kept instead
        self.keyframe = False  # whether the last scan became a keyframe
        # information (x, y, yaw in the laser frame) the last scan's registration carried, the
        # odometry's where the scan fixed nothing; zero when it was not registered
        self.information = np.zeros((3, 3))

    def step(self, odom_T_base: np.ndarray, points_laser: np.ndarray) -> np.ndarray:
        """Register one scan; returns the estimated map_T_base."""
        config = self.config
        if self._last_odom is not None:
            self.map_T_base = se2.compose(self.map_T_base, se2.between(self._last_odom, odom_T_base))
        self._last_odom = np.asarray(odom_T_base, dtype=float)
        self.keyframe, self.information = False, np.zeros((3, 3))
        if len(points_laser) < config.min_points:
            self.failed_scans += 1
            return self.map_T_base.copy()
        guess = se2.compose(self.map_T_base, self.base_T_laser)
        if not self._map.empty():
            thinned = voxel_thin(points_laser, config.scan_voxel_m)
            odometry_yaw = guess[2]
            guess = self._search_yaw(guess, thinned)
            aligned = self._registration.align_points_to_map(xyz(thinned),
                                                             self._map, se2.to_matrix4(guess),
                                                             config.max_correspondence_m, config.kernel_m2)
            aligned = se2.from_matrix(np.asarray(aligned))
            moved = se2.between(guess, aligned)
            if math.hypot(moved[0], moved[1]) > config.max_correspondence_m:
                # it slid farther than any correspondence it had reached: along a look-alike, not onto a match
                self.rejected_registrations += 1
                aligned = guess
            map_T_laser = self._keep_odometry_where_unconstrained(guess, aligned, points_laser)
            self.map_T_base = se2.compose(map_T_laser, se2.inverse(self.base_T_laser))
            yaw_error = se2.wrap_angle(map_T_laser[2] - odometry_yaw)
            self._odometry_yaw_error_ms += (yaw_error ** 2 - self._odometry_yaw_error_ms) / ODOMETRY_ERROR_SCANS
        else:
            map_T_laser = guess
        if self._is_keyframe():
            self._add_keyframe(map_T_laser, points_laser)
            self._last_keyframe = self.map_T_base.copy()
            self.keyframe = True
        return self.map_T_base.copy()

    def _search_yaw(self, guess: np.ndarray, points_laser: np.ndarray) -> np.ndarray:
        """The guess turned to the yaw, within ``yaw_search_deg`` of the odometry's, at which the
        scan best overlays the local map (a correlative search, as Cartographer's real-time
        scan matcher or Olson's): wheel odometry can be degrees off between two scans, and a
        robust registration started that far off stays there (its kernel sees no match)."""
        if len(self._yaw_offsets) < 2:
            return guess
        if self._map_tree is None:
            self._map_tree = cKDTree(np.asarray(self._map.point_cloud())[:, :2])
        sample = points_laser[::max(1, len(points_laser) // YAW_SEARCH_POINTS)]
        # coarse to fine: every third yaw, then the ones beside the best of those
        step = np.radians(self.config.yaw_search_step_deg)
        coarse = self._yaw_offsets[np.round(self._yaw_offsets / step).astype(int) % 3 == 0]
        # the odometry's word as a prior: a turn it did not see must overlay clearly better
        prior_rad = max(np.radians(self.config.yaw_search_prior_deg), 2.0 * np.sqrt(self._odometry_yaw_error_ms))
        scores = self._overlay_scores(guess, sample, coarse, prior_rad)
        best = coarse[int(np.argmax(scores))]  # the first of equals: the smallest turn
        fine = self._yaw_offsets[(np.abs(self._yaw_offsets - best) < 2.5 * step) & (self._yaw_offsets != best)]
        if len(fine):
            fine_scores = self._overlay_scores(guess, sample, fine, prior_rad)
            if fine_scores.max() > scores.max():
                best = fine[int(np.argmax(fine_scores))]
        return np.array([guess[0], guess[1], se2.wrap_angle(guess[2] + best)])

    def _overlay_scores(self, guess: np.ndarray, sample: np.ndarray, offsets: np.ndarray,
                        prior_rad: float) -> np.ndarray:
        """How well the scan's points overlay the local map at each yaw offset from the guess (a sum
        of Gaussians of their distances to the map's nearest points), times a Gaussian prior on the
        offset ``prior_rad`` wide."""
        sigma = self.config.yaw_search_sigma_m
        yaws = guess[2] + offsets
        c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
        candidates = np.stack([guess[0] + c * sample[:, 0] - s * sample[:, 1],
                               guess[1] + s * sample[:, 0] + c * sample[:, 1]], axis=-1)
        distances, _ = self._map_tree.query(candidates.reshape(-1, 2), distance_upper_bound=3 * sigma)
        overlap = np.zeros(distances.shape)
        near = np.isfinite(distances)  # inf: none within 3 sigma, nothing
        overlap[near] = np.exp(-0.5 * (distances[near] / sigma) ** 2)
        return overlap.reshape(len(yaws), -1).sum(axis=1) * np.exp(-0.5 * (offsets / prior_rad) ** 2)

    def _add_keyframe(self, map_T_laser: np.ndarray, points_laser: np.ndarray) -> None:
        full = self._window.maxlen is not None and len(self._window) == self._window.maxlen
        self._window.append([np.asarray(map_T_laser, dtype=float), np.asarray(points_laser, dtype=float)])
        if full:  # the oldest fell out: the local map is rebuilt from those left
            self._rebuild_map()
        else:
            self._map.add_points(xyz(se2.transform_points(map_T_laser, points_laser)))
            self._map_tree = None

    def _rebuild_map(self) -> None:
        self._map.clear()
        self._map.add_points(xyz(np.vstack([se2.transform_points(pose, points) for pose, points in self._window])))
        self._map_tree = None

    def reanchor(self, map_T_base: np.ndarray, keyframe_poses: list[np.ndarray]) -> None:
        """The back end moved things: the robot is now at ``map_T_base`` and the local map's
        keyframes (oldest first, base poses) at ``keyframe_poses``."""
        self.map_T_base = np.asarray(map_T_base, dtype=float).copy()
        if keyframe_poses:
            self._last_keyframe = np.asarray(keyframe_poses[-1], dtype=float).copy()
            for entry, pose in zip(self._window, keyframe_poses):
                entry[0] = se2.compose(pose, self.base_T_laser)
            self._rebuild_map()

    @property
    def window_size(self) -> int:
        return len(self._window)

    def _keep_odometry_where_unconstrained(self, guess: np.ndarray, aligned: np.ndarray,
                                           points_laser: np.ndarray) -> np.ndarray:
        """Apply the registration's correction only along directions the scan's geometry fixes.

        In a corridor point-to-point ICP slides freely along the axis (it drifted metres here);
        there the odometry is the better guess. The scan's point-to-line information, with normals
        from neighbouring beams, tells which directions are constrained.
        """
        config = self.config
        constraint = self.constraint_directions(aligned, points_laser)
        if constraint is None:
            return guess
        vectors, strong = constraint
        self.information = self.information_along(vectors, strong, aligned[2], (config.edge_sigma_m, config.edge_sigma_deg),
                                                  (config.odometry_sigma_m, config.odometry_sigma_deg))
        constrained = vectors[:, strong]
        correction = aligned - guess
        correction[2] = se2.wrap_angle(correction[2])
        kept = constrained @ (constrained.T @ correction)
        return np.array([guess[0] + kept[0], guess[1] + kept[1], se2.wrap_angle(guess[2] + kept[2])])

    def constraint_directions(self, map_T_laser: np.ndarray, points_laser: np.ndarray):
        """The scan's point-to-line analysis at ``map_T_laser``: the eigenvectors (columns, over map
        x, y and yaw in metres at 1 m) and which of them the scan's surfaces fix; None when too few
        returns lie on surfaces to tell."""
        config = self.config
        points = se2.transform_points(map_T_laser, points_laser)
        k = self._normal_beams
        if len(points) <= 2 * k:
            return None
        tangent = points[2 * k:] - points[:-2 * k]
        length = np.hypot(tangent[:, 0], tangent[:, 1])
        same = (length > config.normal_baseline_m[0]) & (length < config.normal_baseline_m[1])
        if same.sum() < config.min_points:
            return None
        normal = np.column_stack([-tangent[same, 1], tangent[same, 0]]) / length[same, None]
        lever = points[k:-k][same] - map_T_laser[:2]  # rotation about the laser (yaw in metres at 1 m)
        jacobian = np.column_stack([normal, normal[:, 1] * lever[:, 0] - normal[:, 0] * lever[:, 1]])
        values, vectors = np.linalg.eigh(jacobian.T @ jacobian)
        return vectors, values >= config.min_relative_information * values[-1]

    @staticmethod
    def information_along(vectors: np.ndarray, strong: np.ndarray, map_yaw: float, fixed_sigmas, free_sigmas) -> np.ndarray:
        """Information over (x, y, yaw) in the laser frame: ``fixed_sigmas`` (m, deg) along the
        directions the scan fixes, ``free_sigmas`` along those it leaves free (a corridor's axis)."""
        rotation = np.eye(3)
        c, s = np.cos(map_yaw), np.sin(map_yaw)
        rotation[:2, :2] = [[c, s], [-s, c]]  # map -> laser for the x, y part
        basis = rotation @ vectors
        share_xy = basis[0] ** 2 + basis[1] ** 2  # of each unit direction: in x, y (m) and in yaw (rad)
        def precision(sigmas):
            return share_xy * sigmas[0] ** -2 + basis[2] ** 2 * np.radians(sigmas[1]) ** -2
        return (basis * np.where(strong, precision(fixed_sigmas), precision(free_sigmas))) @ basis.T

    def _is_keyframe(self) -> bool:
        if self._last_keyframe is None:
            return True
        motion = se2.between(self._last_keyframe, self.map_T_base)
        return bool(np.hypot(motion[0], motion[1]) >= self.config.keyframe_distance_m
                    or abs(motion[2]) >= self.config.keyframe_angle_rad)
