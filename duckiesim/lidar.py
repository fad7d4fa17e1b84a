"""The simulated planar laser: ``mj_multiRay`` from the laser frame over the spec's beams.

Ranges follow sensor_msgs/LaserScan with REP 117: a true distance beyond ``range_max`` (or no
hit at all) is ``+inf``; a return closer than ``range_min`` is ``-inf``. Valid ranges carry
Gaussian noise with the spec's mean and stddev, then are quantized to the spec's resolution.
The robot's own geoms (``ROBOT_GEOM_GROUP``) are masked out, so the robot never sees itself.

With ``laser_effects`` (duckiesim.laser_effects) the scan goes through a real laser's effects.
A swept or late scan is cast over the physics steps: after each step the beams whose instants
fall nearest that step's state are cast from it, their directions turned by the yaw rate for the
rest of their instant (so only the laser's travel within half a step, 1 mm at 1 m/s, is left out).
"""

from __future__ import annotations

import mujoco
import numpy as np

from duckiesim import laser_effects
from duckiesim.laser_effects import IDEAL, LaserEffects
from duckiesim.scan import LaserSpec
from duckiesim.world import ROBOT_GEOM_GROUP

NOISE_BLOCK = 64
TRANSPARENT_GEOM_GROUP = 4  # geoms a material makes transparent: masked out of the pass-through cast


class Lidar:
    """Casts one scan per call; reuses its buffers so a scan allocates almost nothing."""

    def __init__(self, model: mujoco.MjModel, spec: LaserSpec, rng: np.random.Generator,
                 effects: LaserEffects = IDEAL, steps_per_scan: int = 1, root_body: int = -1,
                 base_T_laser_3d: np.ndarray | None = None):
        self.model = model
        self.spec = spec
        self.rng = rng
        self.effects = effects
        self.scheduled = effects.active  # cast by the schedule below, not by ``scan``
        if self.scheduled:
            self._schedule = _Schedule(model, spec, effects, steps_per_scan, root_body, base_T_laser_3d, rng)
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

    @property
    def timed(self) -> bool:
        """Beams are cast during the physics steps (``observe`` after each), not at the scan's end."""
        return self.scheduled and self.effects.timed

    def observe(self, data: mujoco.MjData, snapshot: int) -> None:
        """Cast the beams due at this state: ``snapshot`` counts physics steps (its instant is
        snapshot x the physics step; after ``mj_step`` the kinematics are those of the step's start)."""
        self._schedule.observe(data, snapshot)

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
    """Which beams are cast at which physics step, the scans being cast, and what becomes of them."""

    def __init__(self, model, spec: LaserSpec, effects: LaserEffects, steps_per_scan: int, root_body: int,
                 base_T_laser_3d, rng: np.random.Generator):
        self.model, self.spec, self.effects, self.rng = model, spec, effects, rng
        self.steps = steps_per_scan
        self.root_body = root_body
        self.base_T_laser = np.eye(4) if base_T_laser_3d is None else np.asarray(base_T_laser_3d, dtype=float)
        dt = spec.period / steps_per_scan
        times = laser_effects.beam_times(spec.samples, spec.angle_increment, spec.period, effects)
        lag = np.maximum(0, np.rint(-times / dt)).astype(int)  # snapshots before the stamp
        self.max_lag = int(lag.max()) if len(lag) else 0
        self.groups = []  # (lag, beam indices, seconds from the snapshot to each beam's instant)
        for value in np.unique(lag):
            beams = np.flatnonzero(lag == value)
            self.groups.append((int(value), beams, times[beams] + value * dt))
        self.angles = spec.angles
        self.jitter = np.radians(effects.angular_jitter_deg)
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(model.ngeom)]
        self.surfaces = laser_effects.SurfaceTable.of(names, effects)
        robot = model.geom_group == ROBOT_GEOM_GROUP
        self.surfaces.transparent &= ~robot
        self.glass = bool(self.surfaces.transparent.any())
        if self.glass:
            model.geom_group[self.surfaces.transparent] = TRANSPARENT_GEOM_GROUP
        self.geomgroup = np.ones(6, dtype=np.uint8)
        self.geomgroup[ROBOT_GEOM_GROUP] = 0
        self.through_glass = self.geomgroup.copy()
        self.through_glass[TRANSPARENT_GEOM_GROUP] = 0
        self.pending: dict[int, _ScanCast] = {}
        self.started = False

    def observe(self, data, snapshot: int) -> None:
        first = not self.started  # the run's first state: also every beam due before it (none earlier)
        self.started = True
        for lag, beams, delta in self.groups:
            last = (snapshot + lag) // self.steps  # the scan whose beams of this lag fall here
            if first:
                scans = range(1, last + 1)
            elif (snapshot + lag) % self.steps == 0 and last >= 1:
                scans = (last,)
            else:
                continue
            for scan_index in scans:
                self._cast(data, self._pending(scan_index), beams, delta)

    def _pending(self, scan_index: int) -> "_ScanCast":
        cast = self.pending.get(scan_index)
        if cast is None:
            samples = self.spec.samples
            jitter = self.rng.standard_normal(samples) * self.jitter if self.jitter else None
            cast = self.pending[scan_index] = _ScanCast(samples, jitter, self.glass)
        return cast

    def _cast(self, data, cast: "_ScanCast", beams: np.ndarray, delta: np.ndarray) -> None:
        world_T_base = np.eye(4)
        world_T_base[:3, :3] = data.xmat[self.root_body].reshape(3, 3)
        world_T_base[:3, 3] = data.xpos[self.root_body]
        world_T_laser = world_T_base @ self.base_T_laser
        angles = self.angles[beams] if cast.jitter is None else self.angles[beams] + cast.jitter[beams]
        local = np.column_stack([np.cos(angles), np.sin(angles), np.zeros(len(beams))])
        vec = local @ world_T_laser[:3, :3].T
        yaw_rate = float(data.cvel[self.root_body][2])  # world z, at this state
        if yaw_rate and np.any(delta):
            turn = yaw_rate * delta
            c, s = np.cos(turn), np.sin(turn)
            vec[:, 0], vec[:, 1] = c * vec[:, 0] - s * vec[:, 1], s * vec[:, 0] + c * vec[:, 1]
        count = len(beams)
        origin = np.ascontiguousarray(world_T_laser[:3, 3])
        flat = np.ascontiguousarray(vec).reshape(-1)
        geomid = np.empty(count, dtype=np.int32)
        dist = np.empty(count)
        normal = np.empty(count * 3)
        mujoco.mj_multiRay(self.model, data, origin, flat, self.geomgroup, True, -1, geomid, dist, normal,
                           count, self.spec.range_max)
        cast.dist[beams], cast.geomid[beams] = dist, geomid
        cast.cos[beams] = np.abs(np.einsum("ij,ij->i", normal.reshape(-1, 3), vec))
        if self.glass:
            mujoco.mj_multiRay(self.model, data, origin, flat, self.through_glass, True, -1, geomid, dist, normal,
                               count, self.spec.range_max)
            cast.through[beams], cast.through_geomid[beams] = dist, geomid
            cast.through_cos[beams] = np.abs(np.einsum("ij,ij->i", normal.reshape(-1, 3), vec))
        cast.count += count

    def deliver(self, scan_index: int) -> np.ndarray:
        cast = self.pending.pop(scan_index, None)
        if cast is None or cast.count < self.spec.samples:  # cannot happen: every beam's state precedes its stamp
            raise RuntimeError(f"laser scan {scan_index} was not cast whole")
        spec, effects = self.spec, self.effects
        draws = laser_effects.draw(self.rng, spec.samples)
        dist, geomid, cos = cast.dist, cast.geomid, cast.cos
        if self.glass:
            on_glass = (geomid >= 0) & self.surfaces.transparent[np.maximum(geomid, 0)]
            specular = cos > np.cos(np.radians(laser_effects.SPECULAR_DEG))
            reflects = draws.short_at < self.surfaces.reflectivity[np.maximum(geomid, 0)]
            passes = on_glass & ~(specular & reflects)
            dist = np.where(passes, cast.through, dist)
            geomid = np.where(passes, cast.through_geomid, geomid)
            cos = np.where(passes, cast.through_cos, cos)
        ranges = laser_effects.returns(dist, cos, geomid, self.surfaces, effects, spec.noise_stddev,
                                       spec.noise_mean, draws)
        lost = ~(ranges >= 0.0)  # NaN (lost) and -1 (no hit)
        if spec.range_resolution > 0:
            ranges = np.rint(ranges / spec.range_resolution) * spec.range_resolution
        no_return = spec.range_max if effects.no_return == "max" else np.inf
        ranges[lost | (ranges > spec.range_max)] = no_return
        ranges[ranges < spec.range_min] = -np.inf
        return ranges.astype(np.float32)


class _ScanCast:
    """One scan's beams as they are cast, over one or more physics steps."""

    def __init__(self, samples: int, jitter, glass: bool):
        self.jitter = jitter
        self.dist = np.full(samples, -1.0)
        self.geomid = np.full(samples, -1, dtype=np.int32)
        self.cos = np.ones(samples)
        if glass:
            self.through = np.full(samples, -1.0)
            self.through_geomid = np.full(samples, -1, dtype=np.int32)
            self.through_cos = np.ones(samples)
        self.count = 0
