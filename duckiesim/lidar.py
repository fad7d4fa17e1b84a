"""The simulated planar laser: ``mj_multiRay`` from the laser frame over the spec's beams.

Ranges follow sensor_msgs/LaserScan with REP 117: a true distance beyond ``range_max`` (or no
hit at all) is ``+inf``; a return closer than ``range_min`` is ``-inf``. Valid ranges carry
Gaussian noise with the spec's mean and stddev, then are quantized to the spec's resolution.
The robot's own geoms (``ROBOT_GEOM_GROUP``) are masked out, so the robot never sees itself.

With ``laser_effects`` (duckiesim.laser_effects) the scan goes through a real laser's effects. A
swept or late scan is cast once, from the physics state nearest the middle of its sweep (see
``_Schedule``), its beams' directions and ranges moved to each beam's own instant; the effects
then run as one compiled pass over the beams (``laser_kernel``), or in numpy without numba.
"""

from __future__ import annotations

import contextlib
import math

import mujoco
import numpy as np

from duckiesim import laser_effects, laser_kernel
from duckiesim.laser_effects import IDEAL, LaserEffects
from duckiesim.ray_culling import RayCulling
from duckiesim.scan import LaserSpec
from duckiesim.world import ROBOT_GEOM_GROUP

NOISE_BLOCK = 64
USE_KERNEL = laser_kernel.AVAILABLE  # (tests switch it off to check the two agree)
USE_CULLING = True  # cast against the static geoms a beam can reach only (ray_culling; the same scans)
TRANSPARENT_GEOM_GROUP = 4  # geoms a material makes transparent: masked out of the pass-through cast


def _hidden(culling: RayCulling | None, origin, directions, cutoff):
    """The context a cast runs in: the static geoms its beams cannot reach hidden, or nothing."""
    return contextlib.nullcontext() if culling is None else culling.hidden(origin, directions, cutoff)


class Lidar:
    """Casts one scan per call; reuses its buffers so a scan allocates almost nothing."""

    def __init__(self, model: mujoco.MjModel, spec: LaserSpec, rng: np.random.Generator,
                 effects: LaserEffects = IDEAL, steps_per_scan: int = 1, root_body: int = -1,
                 base_T_laser_3d: np.ndarray | None = None, data: mujoco.MjData | None = None):
        """``data``: the world's state after ``mj_forward``, where its static geoms stand (for
        ``ray_culling``; without it every cast tests every geom)."""
        self.model = model
        self.spec = spec
        self.rng = rng
        self.effects = effects
        self.scheduled = effects.active  # cast by the schedule below, not by ``scan``
        if self.scheduled:
            self._schedule = _Schedule(model, spec, effects, steps_per_scan, root_body, base_T_laser_3d, rng)
        self.culling = None
        if USE_CULLING and data is not None:
            opaque = ~self._schedule.surfaces.transparent[:-1] if self.scheduled else None
            self.culling = RayCulling.of(model, data, ROBOT_GEOM_GROUP, opaque=opaque)
        if self.scheduled:
            self._schedule.culling = self.culling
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
        self._ideal_settings = tuple(float(value) for value in (spec.noise_stddev, spec.noise_mean,
                                                                spec.range_resolution, spec.range_min, spec.range_max))
        if USE_KERNEL and not self.scheduled:  # numba's start-up here, not in the first scan
            laser_kernel.ideal_scan(np.zeros(1), np.zeros(1), *self._ideal_settings, np.empty(1, dtype=np.float32))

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
        with _hidden(self.culling, self._origin, self._vec.reshape(-1, 3), self.spec.range_max):
            mujoco.mj_multiRay(self.model, data, self._origin, self._vec, self._geomgroup, True, -1,
                               self._geomid, self._dist, None, self.spec.samples, self.spec.range_max)
        return self._dist

    def scan(self, data: mujoco.MjData, world_T_laser: np.ndarray) -> np.ndarray:
        """One noisy scan (float32, inf/-inf as in the module docstring).

        Written in place on preallocated buffers: this runs 40 times a simulated second.
        """
        spec, ranges, mask = self.spec, self._ranges, self._mask
        true = self.true_ranges(data, world_T_laser)
        if USE_KERNEL:  # one compiled pass, the same floats as below
            scan = np.empty(spec.samples, dtype=np.float32)
            laser_kernel.ideal_scan(true, self._next_noise(), *self._ideal_settings, scan)
            return scan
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

    def observe(self, data: mujoco.MjData, snapshot: int) -> None:
        """Cast the beams due at this state: ``snapshot`` counts physics steps (its instant is
        snapshot x the physics step; after ``mj_step`` the kinematics are those of the step's start)."""
        self._schedule.observe(data, snapshot)

    def cast_step(self) -> int:
        """Which physics step of each scan period (0: its end) a scan is cast after."""
        return (-self._schedule.lag) % self._schedule.steps

    def deliver(self, scan_index: int) -> np.ndarray:
        """The scan stamped at ``scan_index`` laser periods, its beams all cast (float32, REP 117)."""
        return self._schedule.deliver(scan_index)

    def beam_times(self) -> np.ndarray:
        """Each beam's instant relative to the stamp as the sensor declares it (no latency)."""
        if not self.scheduled:
            return np.zeros(self.spec.samples)
        return laser_effects.declared_beam_times(self.spec.samples, self.spec.angle_increment, self.spec.period,
                                                 self.effects)


class _Schedule:
    """When each scan is cast, the scans cast and not yet stamped, and what becomes of them.

    A scan is cast once, at the physics state nearest the middle of its sweep: each beam's direction
    is turned by the yaw rate to its own instant, and its range moved by the laser's travel to that
    instant along the surface's normal (exact on a flat surface; a beam within the travel, about
    6 mm at 1 m/s, of an edge is the one it misplaces). A cast per physics step instead cost 3.6x
    as much, for the same ATE.
    """

    def __init__(self, model, spec: LaserSpec, effects: LaserEffects, steps_per_scan: int, root_body: int,
                 base_T_laser_3d, rng: np.random.Generator):
        self.model, self.spec, self.effects, self.rng = model, spec, effects, rng
        self.steps = steps_per_scan
        self.root_body = root_body
        self.base_T_laser = np.eye(4) if base_T_laser_3d is None else np.asarray(base_T_laser_3d, dtype=float)
        dt = spec.period / steps_per_scan
        times = laser_effects.beam_times(spec.samples, spec.angle_increment, spec.period, effects)
        middle = 0.5 * (times.min() + times.max()) if len(times) else 0.0
        self.lag = max(0, int(np.rint(-middle / dt)))  # physics steps from the cast to the stamp
        self.offsets = times + self.lag * dt  # s from the cast to each beam's instant
        self.swept = bool(np.any(self.offsets))
        self.angles = spec.angles
        self.jitter = np.radians(effects.angular_jitter_deg)
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(model.ngeom)]
        self.surfaces = laser_effects.SurfaceTable.of(names, effects)
        self.surfaces.transparent[:-1] &= model.geom_group != ROBOT_GEOM_GROUP
        self.glass = bool(self.surfaces.transparent.any())
        if self.glass:
            model.geom_group[self.surfaces.transparent[:-1]] = TRANSPARENT_GEOM_GROUP
        self.geomgroup = np.ones(6, dtype=np.uint8)
        self.geomgroup[ROBOT_GEOM_GROUP] = 0
        self.through_glass = self.geomgroup.copy()
        self.through_glass[TRANSPARENT_GEOM_GROUP] = 0
        self.pending: dict[int, tuple] = {}
        self.culling = None  # the Lidar's RayCulling, set after construction
        self.started = False
        self._local = np.zeros((spec.samples, 3))
        if not self.jitter:
            self._local[:, 0], self._local[:, 1] = np.cos(self.angles), np.sin(self.angles)
        self._world_T_base = np.eye(4)
        self._origin = np.zeros(3)
        self._draws = laser_effects.BeamDraws(rng, spec.samples, jitter=bool(self.jitter))
        self._no_jitter = np.zeros(spec.samples)
        self._cos, self._sin = np.cos(self.angles), np.sin(self.angles)
        self.compiled = USE_KERNEL  # the effects as one compiled pass (laser_kernel), else numpy
        self._tree_root = int(model.body_rootid[root_body]) if root_body >= 0 else 0
        self._lever = np.zeros(3)
        self._free: list[tuple] = []  # cast buffers of delivered scans
        self._work = np.empty((2, spec.samples))
        self._hit = np.empty(spec.samples, dtype=bool)
        self._settings = laser_kernel.settings(
            noise_stddev=spec.noise_stddev, noise_mean=spec.noise_mean, range_noise_per_m=effects.range_noise_per_m,
            incidence_noise=effects.incidence_noise,
            fade_cos=math.cos(math.radians(effects.dropout_incidence_deg)) if effects.dropout_incidence_deg < 90.0
            else 0.0, detection_range=effects.detection_range_10pct_m or 0.0,
            softness=laser_effects.DETECTION_SOFTNESS, reference_reflectivity=laser_effects.REFERENCE_REFLECTIVITY,
            short_share=effects.short_return_probability, mixed_share=effects.mixed_pixel_probability,
            mixed_edge=effects.mixed_pixel_edge_m, resolution=spec.range_resolution, range_min=spec.range_min,
            range_max=spec.range_max, no_return=spec.range_max if effects.no_return == "max" else np.inf,
            swept=self.swept, use_dropout=bool(effects.materials and self.surfaces.dropout.any()))

    def observe(self, data, snapshot: int) -> None:
        first = not self.started  # the run's first state: also the scans due before it (none earlier)
        self.started = True
        due, early = divmod(snapshot + self.lag, self.steps)
        if first:
            for scan_index in range(1, due + 1):
                self.pending[scan_index] = self._cast(data)
        elif not early and due >= 1:
            self.pending[due] = self._cast(data)

    def _buffers(self) -> tuple:
        """(dist, geomid, normal, vec, velocity) arrays for one cast: a delivered scan's, reused."""
        if self._free:
            return self._free.pop()
        samples = self.spec.samples
        return (np.empty(samples), np.empty(samples, dtype=np.int32), np.empty((samples, 3)), np.empty((samples, 3)),
                np.zeros(3))

    def _cast(self, data) -> tuple:
        """(dist, geomid, normal, vec, velocity) of one cast: what ``deliver`` makes the scan of."""
        spec, samples = self.spec, self.spec.samples
        dist, geomid, normal, vec, velocity = cast = self._buffers()
        jitter = self._draws.next_jitter() if self.jitter else self._no_jitter
        if self.compiled:
            laser_kernel.cast_frame(data.xmat, data.xpos, data.cvel, data.subtree_com, self.root_body, self._tree_root,
                                    self.base_T_laser, self._cos, self._sin, self.offsets, jitter, self.jitter,
                                    self.swept, self._origin, vec, velocity)
        else:
            world_T_base = self._world_T_base
            world_T_base[:3, :3] = data.xmat[self.root_body].reshape(3, 3)
            world_T_base[:3, 3] = data.xpos[self.root_body]
            world_T_laser = world_T_base @ self.base_T_laser
            self._origin[:] = world_T_laser[:3, 3]
            yaw_rate = float(data.cvel[self.root_body][2]) if self.swept else 0.0  # world z, at this state
            local = self._local
            if self.jitter or self.swept:  # (a reused buffer may hold the last cast's turned beams)
                angles = self.angles + yaw_rate * self.offsets + jitter * self.jitter
                np.cos(angles, out=local[:, 0])
                np.sin(angles, out=local[:, 1])
            np.matmul(local, world_T_laser[:3, :3].T, out=vec)  # the laser's yaw rate is the base's: planar
            if self.swept:
                np.subtract(self._origin, data.subtree_com[self._tree_root], out=self._lever)
                laser_kernel.point_velocity(data.cvel[self.root_body], self._lever, velocity)
        through = None
        with _hidden(self.culling, self._origin, vec, spec.range_max):  # both casts: the walk goes on through glass
            mujoco.mj_multiRay(self.model, data, self._origin, vec.reshape(-1), self.geomgroup, True, -1, geomid,
                               dist, normal.reshape(-1), samples, spec.range_max)
            if self.glass and self.surfaces.transparent[geomid].any():
                through = (np.empty(samples, dtype=np.int32), np.empty(samples), np.empty((samples, 3)))
                mujoco.mj_multiRay(self.model, data, self._origin, vec.reshape(-1), self.through_glass, True, -1,
                                   through[0], through[1], through[2].reshape(-1), samples, spec.range_max)
        if through is not None:
            reflects = self.rng.random(samples)  # drawn only when glass is in sight
            on_glass = self.surfaces.transparent[geomid]
            specular = np.abs(np.einsum("ij,ij->i", normal, vec)) > np.cos(np.radians(laser_effects.SPECULAR_DEG))
            passes = on_glass & ~(specular & (reflects < self.surfaces.reflectivity[geomid]))
            geomid[passes], dist[passes], normal[passes] = through[0][passes], through[1][passes], through[2][passes]
        return cast

    def deliver(self, scan_index: int) -> np.ndarray:
        cast = self.pending.pop(scan_index, None)
        if cast is None:  # cannot happen: every scan's cast state precedes its stamp
            raise RuntimeError(f"laser scan {scan_index} was not cast")
        dist, geomid, normal, vec, velocity = cast
        spec, effects = self.spec, self.effects
        draws = self._draws.next()
        no_return = spec.range_max if effects.no_return == "max" else np.inf
        if self.compiled:
            out = np.empty(spec.samples, dtype=np.float32)
            laser_kernel.scan(dist, geomid, normal, vec, self.offsets, velocity, self.surfaces.reflectivity,
                              self.surfaces.dropout, self._settings, *draws, self._work, self._hit, out)
            self._free.append(cast)
            return out
        facing = np.einsum("ij,ij->i", normal, vec)  # cos of the incidence, negative (the normal faces the beam)
        if self.swept:
            # the laser's travel from the cast to each beam's instant, projected on the hit surface's
            # normal, shortens or lengthens the beam by that over the incidence's cosine
            along = normal @ velocity
            along *= self.offsets
            np.divide(along, facing, out=along, where=dist >= 0.0)
            dist = dist - along * (dist >= 0.0)  # r' = r - (n . travel) / (n . u)
        ranges = laser_effects.returns(dist, np.abs(facing), geomid, self.surfaces, effects, spec.noise_stddev,
                                       spec.noise_mean, draws)
        self._free.append(cast)
        lost = ~(ranges >= 0.0)  # NaN (lost) and -1 (no hit)
        if spec.range_resolution > 0:
            ranges = np.rint(ranges / spec.range_resolution) * spec.range_resolution
        ranges[lost | (ranges > spec.range_max)] = no_return
        ranges[ranges < spec.range_min] = -np.inf
        return ranges.astype(np.float32)


