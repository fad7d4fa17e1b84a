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


NOISE_BLOCK = 64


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
        self._origin = np.zeros(3)
        self._noise = np.zeros((NOISE_BLOCK, spec.samples))
        self._noise_row = NOISE_BLOCK
        self._mask = np.zeros(spec.samples, dtype=bool)
        self._beyond = np.zeros(spec.samples, dtype=bool)

    def _next_noise(self) -> np.ndarray:
        """Standard normal draws for one scan, drawn NOISE_BLOCK scans at a time (30% cheaper)."""
        if self._noise_row == len(self._noise):
            self.rng.standard_normal(out=self._noise)
            self._noise_row = 0
        self._noise_row += 1
        return self._noise[self._noise_row - 1]

    def true_ranges(self, data: mujoco.MjData, world_T_laser: np.ndarray) -> np.ndarray:
        """Noise-free distances along each beam (-1 where nothing is hit within range_max)."""
        rotation = world_T_laser[:3, :3]
        np.matmul(self._directions_laser, rotation.T, out=self._vec.reshape(-1, 3))
        np.copyto(self._origin, world_T_laser[:3, 3])
        mujoco.mj_multiRay(self.model, data, self._origin, self._vec, self._geomgroup, True, -1,
                           self._geomid, self._dist, None, self.spec.samples, self.spec.range_max)
        return self._dist

    def scan(self, data: mujoco.MjData, world_T_laser: np.ndarray) -> np.ndarray:
        """One noisy scan (float32, inf/-inf as in the module docstring).

        Written in place on preallocated buffers: this runs 40 times a simulated second.
        """
        spec, ranges, mask = self.spec, self._ranges, self._mask
        true = self.true_ranges(data, world_T_laser)
        np.copyto(ranges, self._next_noise())
        if spec.range_resolution > 0:  # quantize: round((true + noise) / res) * res
            ranges *= spec.noise_stddev / spec.range_resolution
            ranges += (true + spec.noise_mean) * (1.0 / spec.range_resolution)
            np.rint(ranges, out=ranges)
            ranges *= spec.range_resolution
        else:
            ranges *= spec.noise_stddev
            ranges += true + spec.noise_mean
        np.less(true, 0.0, out=mask)  # no hit within range_max
        np.greater(ranges, spec.range_max, out=self._beyond)
        mask |= self._beyond
        np.copyto(ranges, np.inf, where=mask)
        np.less(ranges, spec.range_min, out=mask)
        np.copyto(ranges, -np.inf, where=mask)
        return ranges.astype(np.float32)
