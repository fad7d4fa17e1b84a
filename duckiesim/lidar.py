"""The simulated planar laser: ``mj_multiRay`` from the laser frame over the spec's beams.

Ranges follow sensor_msgs/LaserScan with REP 117: a true distance beyond ``range_max`` (or no
hit at all) is ``+inf``; a return closer than ``range_min`` is ``-inf``. Valid ranges carry
Gaussian noise with the spec's mean and stddev, then are quantized to the spec's resolution.
The robot's own geoms (``ROBOT_GEOM_GROUP``) are masked out, so the robot never sees itself.
"""

from __future__ import annotations

import mujoco
import numpy as np

from duckiesim.scan import LaserSpec
from duckiesim.world import ROBOT_GEOM_GROUP


class Lidar:
    """Casts one scan per call; reuses its buffers so a scan allocates almost nothing."""

    def __init__(self, model: mujoco.MjModel, spec: LaserSpec, rng: np.random.Generator):
        self.model = model
        self.spec = spec
        self.rng = rng
        angles = spec.angles
        self._directions_laser = np.column_stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)])
        self._geomgroup = np.ones(6, dtype=np.uint8)
        self._geomgroup[ROBOT_GEOM_GROUP] = 0
        self._geomid = np.zeros(spec.samples, dtype=np.int32)
        self._dist = np.zeros(spec.samples, dtype=np.float64)
        self._vec = np.zeros(spec.samples * 3, dtype=np.float64)
        self._ranges = np.zeros(spec.samples, dtype=np.float64)
        self._missed = np.zeros(spec.samples, dtype=bool)

    def true_ranges(self, data: mujoco.MjData, world_T_laser: np.ndarray) -> np.ndarray:
        """Noise-free distances along each beam (-1 where nothing is hit within range_max)."""
        rotation = world_T_laser[:3, :3]
        np.matmul(self._directions_laser, rotation.T, out=self._vec.reshape(-1, 3))
        mujoco.mj_multiRay(self.model, data, world_T_laser[:3, 3].copy(), self._vec, self._geomgroup, True, -1,
                           self._geomid, self._dist, None, self.spec.samples, self.spec.range_max)
        return self._dist

    def scan(self, data: mujoco.MjData, world_T_laser: np.ndarray) -> np.ndarray:
        """One noisy scan (float32, inf/-inf as in the module docstring).

        Written in place on preallocated buffers: this runs 40 times a simulated second.
        """
        spec, ranges = self.spec, self._ranges
        true = self.true_ranges(data, world_T_laser)
        np.less(true, 0.0, out=self._missed)
        self.rng.standard_normal(out=ranges)
        ranges *= spec.noise_stddev
        ranges += true
        ranges += spec.noise_mean
        if spec.range_resolution > 0:
            ranges /= spec.range_resolution
            np.round(ranges, out=ranges)
            ranges *= spec.range_resolution
        np.copyto(ranges, np.inf, where=self._missed)
        np.copyto(ranges, np.inf, where=ranges > spec.range_max)
        np.copyto(ranges, -np.inf, where=ranges < spec.range_min)
        return ranges.astype(np.float32)
