"""The simulated laser calibrated against a real log: real scans and simulated ones at the same poses.

Issue 12. For each pose of a reference (GMapping's corrected Intel poses, ``intel.gfs.log``) the
log's own scan is compared with the scan the simulator casts at that pose in a MuJoCo world made
from an occupancy map of the place (``world_from_map.spec_from_map``: the occupied cells as boxes),
through ``laser_effects.returns`` with a candidate ``LaserEffects``. Only the static effects are
calibrated: range noise (constant, per metre of range, growing with incidence), incidence
dropouts, detection range by reflectivity, mixed pixels and short returns. The sweep, latency and
angular jitter need motion or are cast-time effects: they are left out (the simulated scans here
are instant, unjittered casts).

Steps (``calibrate``):
1. the reference's poses are paired with the log's scans (``reference.match_reference``: identical
   ranges for a corrected CARMEN log), every ``every``-th of them kept (default: all 910 of the Intel
   reference);
2. each pose is refined by registering its real scan against the map with the project's
   scan-to-map registration (``localization.registration``), started at the reference pose with a
   3 cm / 1 deg prior (so no coarse search), against the map's surface points as the localizers
   take a laser-built grid (``grid_to_points``, convention "overlap": the walls where the cells
   say they are); a pose whose registration fails or moves it more than 0.25 m / 3 deg is dropped.
   Registering against the cell faces instead (the world's boxes, convention "cells") moved the
   poses more (3.5 cm median) and left the residuals wider than the reference poses did (MAD
   2.34 cm against 2.16 cm, every 3rd pose): it fits the cells' staircase, not the laser's pose.
   Against the surface points, on the Intel log (all 910 poses, the README's 0.05 m map from the
   same poses), the refinement moved the poses by a median 2.0 cm and 0.26 deg (p90 4.9 cm, 0.81 deg) and
   tightened the residuals against the world (MAD 2.16 -> 1.93 cm, every 3rd pose); 6
   of the 910 failed and were dropped (``python -m duckiesim.calibration`` prints the figures);
3. the log's beam fan (its ``sensor.angles``, ``range_max``) is cast at each refined laser pose
   with ``mj_multiRay`` for the true distance, the geom and its normal. The incidence is taken
   from the map's smoothed occupancy gradient at the hit (the wall's direction), not from the
   box's normal: a diagonal wall in a grid world is a staircase of axis-aligned boxes whose faces
   are 45 deg off the wall (the box normal is the fallback where the gradient is flat);
4. the statistics (``statistics``), per beam where the map predicts a hit within range: residual
   = measured - true, per range bin and per incidence bin; no-return rate (+inf or NaN where the
   map predicts a hit); short-return rate (more than ``SHORT_M`` short of the map); long-return
   rate (more than ``SHORT_M`` beyond it: open doors, glass, gaps in the map);
5. the distances (``compare``) between the real and the simulated residuals, clipped to
   +-``CLIP_M``: Wasserstein-1 and the Kolmogorov-Smirnov statistic per bin;
6. the fit (``fit``): a deterministic coordinate search (line searches, and Powell's step along each
   round's move) over ``StaticParams`` minimising
   ``objective`` (the per-bin W1 summed over range and incidence bins plus the absolute
   differences of the no-return and short-return rates per bin), every candidate simulated with the
   same random draws (common random numbers, from ``np.random.default_rng(seed)``).

What the real residual carries besides the laser: the map. The world's walls are the occupied
cells of a laser-built 0.05 m grid, whose faces stand in front of the true wall by up to a cell
(about res/2 on average along an axis-aligned wall, res/sqrt(12) of spread between walls) and
follow diagonal walls as staircases. So the fit also takes a range offset (``noise_mean``, the
map's bias, not a property of the laser), and the fitted ``noise_stddev`` is the laser's noise
and the map's surface error together: an upper bound on the laser's own.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np
from scipy import ndimage, stats

from duckiesim import laser_effects, se2
from duckiesim.laser_effects import IDEAL, LaserEffects

RANGE_BINS_M = (0.0, 1.0, 2.0, 4.0, 8.0, math.inf)
INCIDENCE_BINS_DEG = (0.0, 30.0, 60.0, 75.0, 90.0)
SHORT_M = 0.2  # a return more than this short of the map is a short return (people, chairs, spurious)
CLIP_M = 0.2  # residuals are clipped to +-this for the distribution distances
HIST_BINS = np.linspace(-CLIP_M, CLIP_M, 81)
REGISTRATION_PRIOR = (0.03, math.radians(1.0))  # m, rad: the reference's own error, a few cm
MAX_REFINEMENT = (0.25, math.radians(3.0))  # a larger move is a failed registration, not a fix
NORMAL_SIGMA_CELLS = 1.0  # smoothing of the occupancy before its gradient gives the wall's normal


# -- the parameters that are fitted ----------------------------------------------------------------

@dataclass(frozen=True)
class StaticParams:
    """The static effects calibrated here (LaserEffects' knobs plus the sensor's noise), and the
    range offset (the map's bias, see the module docstring). ``detection_range_10pct_m`` None: off."""

    noise_stddev: float = 0.01
    noise_mean: float = 0.0
    range_noise_per_m: float = 0.0
    incidence_noise: float = 0.0
    dropout_incidence_deg: float = 90.0
    detection_range_10pct_m: float | None = None
    short_return_probability: float = 0.0
    mixed_pixel_probability: float = 0.0

    @staticmethod
    def of_profile(name: str = "realistic") -> "StaticParams":
        """A shipped profile's static effects (its noise_stddev, else 0.01 m; no range offset)."""
        profile = laser_effects.profile(name)
        effects = profile.effects
        return StaticParams(
            noise_stddev=profile.noise_stddev if profile.noise_stddev is not None else 0.01, noise_mean=0.0,
            range_noise_per_m=effects.range_noise_per_m, incidence_noise=effects.incidence_noise,
            dropout_incidence_deg=effects.dropout_incidence_deg,
            detection_range_10pct_m=effects.detection_range_10pct_m,
            short_return_probability=effects.short_return_probability,
            mixed_pixel_probability=effects.mixed_pixel_probability)

    def effects(self, base: LaserEffects = IDEAL) -> LaserEffects:
        """``base`` (its reflectivities, mixed-pixel edge, ...) with these knobs; never swept or late."""
        return dataclasses.replace(
            base, sweep=False, latency_s=0.0, angular_jitter_deg=0.0, no_return="inf",
            range_noise_per_m=self.range_noise_per_m, incidence_noise=self.incidence_noise,
            dropout_incidence_deg=self.dropout_incidence_deg, detection_range_10pct_m=self.detection_range_10pct_m,
            short_return_probability=self.short_return_probability,
            mixed_pixel_probability=self.mixed_pixel_probability)


# what the search may take each knob to: (low, high); detection range: above ~200 m it is off here
SEARCH_BOUNDS = {
    "noise_mean": (-0.05, 0.05),
    "noise_stddev": (0.001, 0.05),
    "range_noise_per_m": (0.0, 0.01),
    "incidence_noise": (0.0, 3.0),
    "dropout_incidence_deg": (30.0, 90.0),
    "detection_range_10pct_m": (2.0, 200.0),
    "short_return_probability": (0.0, 0.2),
    "mixed_pixel_probability": (0.0, 0.8),  # with short returns at most 1 (they share a draw)
}
FIT_ORDER = tuple(SEARCH_BOUNDS)


# -- the world and the casts -----------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Casts:
    """The map's answer at each pose: ``true`` (P, B) distance (-1: no hit within range_max),
    ``cos`` (P, B) the cosine of the incidence, ``geomid`` (P, B); ``map_T_laser`` (P, 3)."""

    true: np.ndarray
    cos: np.ndarray
    geomid: np.ndarray
    map_T_laser: np.ndarray
    angles: np.ndarray
    range_max: float
    surfaces: laser_effects.SurfaceTable

    @property
    def predicted(self) -> np.ndarray:
        return self.true >= 0.0


def model_from_map(map_yaml) -> mujoco.MjModel:
    """The MuJoCo world of a ROS map (the occupied cells as 0.5 m boxes in static bodies)."""
    from duckiesim.world_from_map import spec_from_map

    return spec_from_map(map_yaml, walls="bodies").compile()


def laser_height(model: mujoco.MjModel) -> float:
    from duckiesim.world_from_map import WALL_HEIGHT

    return WALL_HEIGHT / 2


def cast_scans(model: mujoco.MjModel, map_T_laser: np.ndarray, angles: np.ndarray, range_max: float,
               grid=None, height: float | None = None, effects: LaserEffects = IDEAL) -> Casts:
    """Cast the fan ``angles`` from every laser pose with ``mj_multiRay`` (distances, geoms, normals).
    With ``grid`` (the occupancy grid the world was made of) the incidence is the wall's, from the
    grid's smoothed gradient (module docstring), else the hit geom's normal."""
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    z = laser_height(model) if height is None else height
    poses = np.asarray(map_T_laser, dtype=float).reshape(-1, 3)
    angles = np.asarray(angles, dtype=float)
    count, beams = len(poses), len(angles)
    true = np.full((count, beams), -1.0)
    cos = np.ones((count, beams))
    geomid = np.full((count, beams), -1, dtype=np.int32)
    dist = np.empty(beams)
    ids = np.empty(beams, dtype=np.int32)
    normal = np.empty(beams * 3)
    for index, (x, y, yaw) in enumerate(poses):
        vec = np.column_stack([np.cos(yaw + angles), np.sin(yaw + angles), np.zeros(beams)])
        mujoco.mj_multiRay(model, data, np.array([x, y, z]), vec.reshape(-1), None, 1, -1, ids, dist, normal,
                           beams, float(range_max))
        true[index] = np.where(ids >= 0, dist, -1.0)
        geomid[index] = ids
        cos[index] = np.abs(np.einsum("ij,ij->i", normal.reshape(-1, 3), vec))
    if grid is not None:
        cos = _wall_incidence(grid, poses, angles, true, cos)
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(model.ngeom)]
    surfaces = laser_effects.SurfaceTable.of(names, effects)
    return Casts(true, np.clip(cos, 1e-3, 1.0), geomid, poses, angles, float(range_max), surfaces)


def _wall_incidence(grid, poses, angles, true, fallback) -> np.ndarray:
    """|cos| between each beam and the wall's normal from the smoothed occupancy gradient at the hit."""
    blocked = (~grid.free).astype(np.float32)
    smooth = ndimage.gaussian_filter(blocked, NORMAL_SIGMA_CELLS, mode="nearest")
    grad_v, grad_u = np.gradient(smooth)
    hit = true >= 0
    heading = poses[:, 2:3] + angles[None, :]
    back = true - 0.25 * grid.resolution  # just in front of the face
    points = np.stack([poses[:, 0:1] + back * np.cos(heading), poses[:, 1:2] + back * np.sin(heading)], axis=-1)
    local = se2.transform_points(se2.inverse(grid.origin), points[hit]) / grid.resolution - 0.5
    where = np.vstack([local[:, 1], local[:, 0]])  # (row, col) index coordinates of cell centres
    gu = ndimage.map_coordinates(grad_u, where, order=1, mode="nearest")
    gv = ndimage.map_coordinates(grad_v, where, order=1, mode="nearest")
    yaw = grid.origin[2]
    nx, ny = math.cos(yaw) * gu - math.sin(yaw) * gv, math.sin(yaw) * gu + math.cos(yaw) * gv
    norm = np.hypot(nx, ny)
    cos = fallback.copy()
    value = np.abs(nx * np.cos(heading[hit]) + ny * np.sin(heading[hit])) / np.maximum(norm, 1e-12)
    cos[hit] = np.where(norm > 1e-3, value, fallback[hit])
    return cos


# -- simulated scans -------------------------------------------------------------------------------

def draw_beams(rng: np.random.Generator, casts: Casts):
    """One set of draws for every beam of every pose (plus a separator beam a scan): the common
    random numbers every candidate of a fit is simulated with. The form ``laser_effects.returns``
    takes: (noise, lose, odd) arrays (the ``BeamDraws.next`` tuple), or, for the earlier
    interface that had ``laser_effects.draw``, its ``BeamDraws``."""
    count, beams = casts.true.shape
    samples = count * (beams + 1)
    if hasattr(laser_effects, "draw"):  # the interface of the commit (c7b0873)
        return laser_effects.draw(rng, samples)
    return rng.standard_normal(samples), rng.random(samples), rng.random(samples)


def simulate(casts: Casts, params: StaticParams, draws: laser_effects.BeamDraws, range_resolution: float = 0.0,
             base: LaserEffects = IDEAL) -> np.ndarray:
    """Simulated ranges (P, B), +inf where there is no return (as the log has them): every scan
    through ``laser_effects.returns`` in one call, a no-hit separator beam between scans so that
    the mixed pixels' neighbours never reach into the next scan; then quantized as the sensor is."""
    count, beams = casts.true.shape
    pad = lambda array, value: np.concatenate([array, np.full((count, 1), value, dtype=array.dtype)], axis=1)  # noqa: E731
    true = pad(casts.true, -1.0).reshape(-1)
    cos = pad(casts.cos, 1.0).reshape(-1)
    geomid = pad(casts.geomid.astype(np.int64), -1).reshape(-1)
    ranges = laser_effects.returns(true, cos, geomid, casts.surfaces, params.effects(base), params.noise_stddev,
                                   params.noise_mean, draws)
    ranges = ranges.reshape(count, beams + 1)[:, :beams]
    lost = ~(ranges >= 0.0)  # NaN (lost) and -1 (no hit)
    if range_resolution > 0:
        ranges = np.rint(ranges / range_resolution) * range_resolution
    ranges = np.where(lost | (ranges > casts.range_max), np.inf, ranges)
    return ranges


# -- statistics ------------------------------------------------------------------------------------

@dataclass(eq=False)
class ScanStatistics:
    """Per range bin and per incidence bin: residuals (clipped to +-CLIP_M), beams the map predicts a
    hit for, no returns, short and long returns; and the residuals within +-CLIP_M (the core)."""

    range_residuals: list[np.ndarray]
    incidence_residuals: list[np.ndarray]
    range_beams: np.ndarray
    range_no_return: np.ndarray
    range_short: np.ndarray
    range_long: np.ndarray
    incidence_beams: np.ndarray
    incidence_no_return: np.ndarray
    incidence_short: np.ndarray

    def rate(self, name: str) -> np.ndarray:
        beams = self.incidence_beams if name.startswith("incidence") else self.range_beams
        return getattr(self, name) / np.maximum(beams, 1)

    @staticmethod
    def core(residuals: np.ndarray) -> np.ndarray:
        return residuals[np.abs(residuals) < CLIP_M]


def bin_index(true: np.ndarray, cos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each beam's range bin and incidence bin."""
    range_bin = np.clip(np.digitize(true, RANGE_BINS_M[1:-1]), 0, len(RANGE_BINS_M) - 2)
    incidence = np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))
    incidence_bin = np.clip(np.digitize(incidence, INCIDENCE_BINS_DEG[1:-1]), 0, len(INCIDENCE_BINS_DEG) - 2)
    return range_bin, incidence_bin


def statistics(measured: np.ndarray, casts: Casts, use: np.ndarray | None = None) -> ScanStatistics:
    """The statistics of scans ``measured`` (P, B; +inf or NaN: no return) against the map's
    distances, over the beams where it predicts a hit (and ``use``, a (P, B) mask, if given)."""
    measured = np.asarray(measured, dtype=float)
    predicted = casts.predicted if use is None else casts.predicted & use
    true, cos, measured = casts.true[predicted], casts.cos[predicted], measured[predicted]
    range_bin, incidence_bin = bin_index(true, cos)
    returned = np.isfinite(measured)
    residual = np.where(returned, measured - true, 0.0)
    short = returned & (residual < -SHORT_M)
    long = returned & (residual > SHORT_M)
    clipped = np.clip(residual, -CLIP_M, CLIP_M)
    ranges, incidences = len(RANGE_BINS_M) - 1, len(INCIDENCE_BINS_DEG) - 1
    count = lambda mask, bins, size: np.bincount(bins[mask], minlength=size)  # noqa: E731
    every = np.ones(len(true), dtype=bool)
    return ScanStatistics(
        range_residuals=[clipped[returned & (range_bin == b)] for b in range(ranges)],
        incidence_residuals=[clipped[returned & (incidence_bin == b)] for b in range(incidences)],
        range_beams=count(every, range_bin, ranges), range_no_return=count(~returned, range_bin, ranges),
        range_short=count(short, range_bin, ranges), range_long=count(long, range_bin, ranges),
        incidence_beams=count(every, incidence_bin, incidences),
        incidence_no_return=count(~returned, incidence_bin, incidences),
        incidence_short=count(short, incidence_bin, incidences))


def _w1(a: np.ndarray, b: np.ndarray) -> float:
    return float(stats.wasserstein_distance(a, b)) if len(a) and len(b) else 0.0


def _ks(a: np.ndarray, b: np.ndarray) -> float:
    return float(stats.ks_2samp(a, b).statistic) if len(a) and len(b) else 0.0


def compare(real: ScanStatistics, sim: ScanStatistics) -> dict:
    """W1 and KS per range bin and per incidence bin, between the clipped residuals."""
    return {
        "range_w1": [_w1(a, b) for a, b in zip(real.range_residuals, sim.range_residuals)],
        "range_ks": [_ks(a, b) for a, b in zip(real.range_residuals, sim.range_residuals)],
        "incidence_w1": [_w1(a, b) for a, b in zip(real.incidence_residuals, sim.incidence_residuals)],
        "incidence_ks": [_ks(a, b) for a, b in zip(real.incidence_residuals, sim.incidence_residuals)],
    }


def objective(real: ScanStatistics, sim: ScanStatistics) -> float:
    """What the fit minimises: over the range bins, W1 of the clipped residuals plus |no-return
    rate difference| plus |short-return rate difference|; the same over the incidence bins (the
    incidence knobs are seen there), each bin with beams in the real scans."""
    total = 0.0
    for kind in ("range", "incidence"):
        has = getattr(real, f"{kind}_beams") > 0
        for a, b, used in zip(getattr(real, f"{kind}_residuals"), getattr(sim, f"{kind}_residuals"), has):
            if used:
                total += _w1(a, b)
        for name in ("no_return", "short"):
            difference = real.rate(f"{kind}_{name}") - sim.rate(f"{kind}_{name}")
            total += float(np.abs(difference[has]).sum())
    return total


# -- the fit ---------------------------------------------------------------------------------------

@dataclass(eq=False)
class FitResult:
    params: StaticParams
    cost: float
    start_cost: float
    evaluations: int
    history: list = field(default_factory=list)  # (round, knob, value, cost) of each accepted change


def fit(real: ScanStatistics, casts: Casts, draws, start: StaticParams, range_resolution: float = 0.0,
        use: np.ndarray | None = None, knobs=FIT_ORDER, rounds: int = 6, points: int = 9,
        base: LaserEffects = IDEAL, bounds=None, tolerance: float = 1e-4) -> FitResult:
    """Coordinate search with line searches, deterministic (the same draws for every candidate).

    Each round, each knob in turn: the best of ``points`` values spread over its whole search range
    (and its current value), then a bounded Brent search within one grid step of it, the others
    held. After each round, a line search along the round's whole move (Powell's step: the noise
    knobs trade off along a valley that knob-by-knob steps only zigzag down). Stops after
    ``rounds`` or when a round gains less than ``tolerance`` (relative)."""
    from scipy.optimize import minimize_scalar

    bounds = {**SEARCH_BOUNDS, **(bounds or {})}
    low = np.array([bounds[k][0] for k in knobs], dtype=float)
    high = np.array([bounds[k][1] for k in knobs], dtype=float)
    evaluations = 0
    cache: dict[tuple, float] = {}

    def params_of(vector) -> StaticParams:
        return dataclasses.replace(start, **{k: float(v) for k, v in zip(knobs, vector)})

    def cost_of(vector) -> float:
        nonlocal evaluations
        vector = np.clip(vector, low, high)
        key = tuple(np.round(vector, 12))
        if key not in cache:
            evaluations += 1
            simulated = simulate(casts, params_of(vector), draws, range_resolution, base)
            cache[key] = objective(real, statistics(simulated, casts, use))
        return cache[key]

    first = [getattr(start, k) for k in knobs]
    first = [high[i] if value is None else value for i, value in enumerate(first)]  # detection off: its far end
    current = np.clip(np.array(first, dtype=float), low, high)
    best = start_cost = cost_of(current)
    history = []
    for round_number in range(rounds):
        round_start, round_cost = current.copy(), best
        for i, knob in enumerate(knobs):
            grid = np.linspace(low[i], high[i], points)
            trials = []
            for value in grid:
                trial = current.copy()
                trial[i] = value
                trials.append((cost_of(trial), value))
            cost, value = min(trials + [(best, current[i])])
            step = grid[1] - grid[0]

            def along(x, i=i):
                trial = current.copy()
                trial[i] = x
                return cost_of(trial)

            found = minimize_scalar(along, bounds=(max(low[i], value - step), min(high[i], value + step)),
                                    method="bounded", options={"xatol": 1e-4 * (high[i] - low[i])})
            if found.fun < cost:
                cost, value = float(found.fun), float(found.x)
            if cost < best - 1e-12:
                best, current = cost, current.copy()
                current[i] = value
                history.append((round_number, knob, float(value), float(best)))
        move = current - round_start
        if np.any(move):
            found = minimize_scalar(lambda t: cost_of(current + t * move), bounds=(0.0, 3.0), method="bounded",
                                    options={"xatol": 1e-3})
            if found.fun < best - 1e-12:
                best, current = float(found.fun), np.clip(current + found.x * move, low, high)
                history.append((round_number, "round move", float(found.x), float(best)))
        if round_cost - best < tolerance * max(round_cost, 1e-12):
            break
    return FitResult(params_of(current), best, start_cost, evaluations, history)


# -- the Intel calibration -------------------------------------------------------------------------

@dataclass(eq=False)
class CalibrationResult:
    before_params: StaticParams
    after_params: StaticParams
    real: ScanStatistics
    before: ScanStatistics
    after: ScanStatistics
    before_compare: dict
    after_compare: dict
    before_cost: float
    after_cost: float
    meta: dict


def refine_poses(grid, ranges: np.ndarray, map_T_laser: np.ndarray, angles: np.ndarray,
                 noise_stddev: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Each pose registered, with its real scan, against the map's surface points (convention
    "overlap", see the module docstring), from the pose with a small prior. (refined poses, success mask)."""
    from duckiesim.localization.registration import RegistrationConfig, get_registration
    from duckiesim.maps import grid_to_points

    points = grid_to_points(grid, convention="overlap")
    registration = get_registration(RegistrationConfig().resolved(noise_stddev, grid.resolution), points)
    prior = np.diag([REGISTRATION_PRIOR[0] ** 2, REGISTRATION_PRIOR[0] ** 2, REGISTRATION_PRIOR[1] ** 2])
    refined = np.array(map_T_laser, dtype=float)
    ok = np.zeros(len(refined), dtype=bool)
    for index, (scan, guess) in enumerate(zip(ranges, map_T_laser)):
        finite = np.isfinite(scan)
        xy = np.column_stack([scan[finite] * np.cos(angles[finite]), scan[finite] * np.sin(angles[finite])])
        result = registration.register(xy, guess, prior)
        if not result.success:
            continue
        move = se2.between(guess, result.map_T_laser)
        if math.hypot(move[0], move[1]) <= MAX_REFINEMENT[0] and abs(move[2]) <= MAX_REFINEMENT[1]:
            refined[index], ok[index] = result.map_T_laser, True
    return refined, ok


def calibrate(log_path, reference_path, map_yaml, every: int = 1, seed: int = 0, rounds: int = 6,
              refine: bool = True, progress=None) -> CalibrationResult:
    """The whole calibration on a real log (module docstring); ``every``: every n-th reference pose."""
    from duckiesim.logs.base import open_log
    from duckiesim.maps import load_map
    from duckiesim.reference import load_reference, match_reference

    say = progress or (lambda message: None)
    started = time.perf_counter()
    log = open_log(log_path)
    reference = load_reference(reference_path)
    match = match_reference(reference, log)
    scans = np.flatnonzero(match.matched)
    scans = scans[np.argsort(match.index[scans], kind="stable")][::every]
    map_T_base = reference.map_T_base[match.index[scans]]
    base_T_laser = np.asarray(log.sensor.base_T_laser, dtype=float)
    map_T_laser = np.array([se2.compose(pose, base_T_laser) for pose in map_T_base])
    real = np.array(log.ranges[scans], dtype=float)
    angles = np.asarray(log.sensor.angles, dtype=float)
    say(f"{len(scans)} reference poses paired with the log's scans ({match.method}), every {every}")
    paired = np.flatnonzero(match.matched)
    paired = paired[np.argsort(match.index[paired], kind="stable")]
    odometry = [odometry_errors(log.stamps[paired], reference.map_T_base[match.index[paired]],
                                log.odom_T_base[paired], window) for window in ODOMETRY_WINDOWS_S]
    grid = load_map(map_yaml)
    timings = {"read": time.perf_counter() - started}
    meta = {"odometry": odometry, "log": str(log_path), "reference": str(reference_path), "map": str(map_yaml),
            "every": every,
            "seed": seed, "reference_poses": int(len(reference)), "poses_paired": int(len(scans)),
            "beams": int(len(angles)), "range_max_m": float(log.sensor.range_max)}
    if refine:
        mark = time.perf_counter()
        refined, ok = refine_poses(grid, real, map_T_laser, angles, float(log.sensor.noise_stddev) or 0.01)
        moves = np.array([se2.between(a, b) for a, b in zip(map_T_laser[ok], refined[ok])])
        shift = np.hypot(moves[:, 0], moves[:, 1])
        turn = np.degrees(np.abs(moves[:, 2]))
        meta["refinement"] = {
            "registered": int(ok.sum()), "dropped": int((~ok).sum()),
            "median_shift_m": float(np.median(shift)), "p90_shift_m": float(np.percentile(shift, 90)),
            "median_turn_deg": float(np.median(turn)), "p90_turn_deg": float(np.percentile(turn, 90))}
        map_T_laser, real = refined[ok], real[ok]
        timings["refine"] = time.perf_counter() - mark
        say(f"pose refinement: {meta['refinement']}")
    meta["poses_used"] = int(len(map_T_laser))
    mark = time.perf_counter()
    model = model_from_map(map_yaml)
    casts = cast_scans(model, map_T_laser, angles, float(log.sensor.range_max), grid=grid,
                       effects=laser_effects.PROFILES["realistic"].effects)
    timings["cast"] = time.perf_counter() - mark
    meta["geoms"] = int(model.ngeom)
    meta["beams_predicted"] = int(casts.predicted.sum())
    meta["beams_unpredicted_with_return"] = int((~casts.predicted & np.isfinite(real)).sum())
    real_stats = statistics(real, casts)
    resolution = _range_resolution(real)
    meta["range_resolution_m"] = resolution
    draws = draw_beams(np.random.default_rng(seed), casts)
    base = laser_effects.PROFILES["realistic"].effects
    before_params = StaticParams.of_profile("realistic")
    before = statistics(simulate(casts, before_params, draws, resolution, base), casts)
    mark = time.perf_counter()
    result = fit(real_stats, casts, draws, before_params, resolution, rounds=rounds, base=base)
    timings["fit"] = time.perf_counter() - mark
    after = statistics(simulate(casts, result.params, draws, resolution, base), casts)
    meta["fit"] = {"evaluations": result.evaluations, "history": result.history}
    timings["total"] = time.perf_counter() - started
    meta["seconds"] = timings
    return CalibrationResult(before_params, result.params, real_stats, before, after, compare(real_stats, before),
                             compare(real_stats, after), objective(real_stats, before), result.cost, meta)


ODOMETRY_WINDOWS_S = (3.0, 30.0)  # the reference's own few cm weigh on the short window, hardly on the long


def odometry_errors(stamps: np.ndarray, map_T_base: np.ndarray, odom_T_base: np.ndarray,
                    window_s: float) -> dict:
    """The odometry's error over windows of about ``window_s`` (consecutive poses that far apart):
    the relative motion it reports against the reference's (or the truth's). Translation error per
    metre driven, rotation error per radian turned and per metre driven (sums over the windows
    that move at least 5 cm, or turn at least 0.05 rad)."""
    stamps = np.asarray(stamps, dtype=float)
    keep = [0]
    for index in range(1, len(stamps)):
        if stamps[index] - stamps[keep[-1]] >= window_s:
            keep.append(index)
    moved = turned = shift_error = turn_error = 0.0
    moved_turn_error = 0.0
    for a, b in zip(keep[:-1], keep[1:]):
        true = se2.between(map_T_base[a], map_T_base[b])
        measured = se2.between(odom_T_base[a], odom_T_base[b])
        distance, rotation = math.hypot(true[0], true[1]), abs(float(true[2]))
        error_xy = math.hypot(measured[0] - true[0], measured[1] - true[1])
        error_yaw = abs(float(se2.wrap_angle(measured[2] - true[2])))
        if distance >= 0.05:
            moved, shift_error, moved_turn_error = moved + distance, shift_error + error_xy, moved_turn_error + error_yaw
        if rotation >= 0.05:
            turned, turn_error = turned + rotation, turn_error + error_yaw
    return {"window_s": window_s, "windows": len(keep) - 1, "driven_m": moved, "turned_rad": turned,
            "translation_error_per_m": shift_error / moved if moved else float("nan"),
            "rotation_error_per_rad": turn_error / turned if turned else float("nan"),
            "rotation_error_rad_per_m": moved_turn_error / moved if moved else float("nan")}


def run_odometry_errors(run_dir) -> list[dict]:
    """``odometry_errors`` of a duckiesim run (its groundtruth.tum and odometry.tum)."""
    from duckiesim.tum import read_tum

    stamps, truth = read_tum(Path(run_dir) / "groundtruth.tum")
    _, odometry = read_tum(Path(run_dir) / "odometry.tum")
    return [odometry_errors(stamps, truth, odometry, window) for window in ODOMETRY_WINDOWS_S]


def odometry_table(real: list[dict], simulated: list[dict] | None = None) -> str:
    rows = ["| window | translation error per metre, real" + (" / simulated" if simulated else "")
            + " | rotation error per radian | rotation error per metre driven |", "|---|---|---|---|"]
    for index, stats_ in enumerate(real):
        others = [stats_] + ([simulated[index]] if simulated else [])

        def pair(key, scale=1.0, digits=3):
            return " / ".join(f"{scale * s[key]:.{digits}f}" for s in others)

        rows.append(f"| {stats_['window_s']:g} s ({stats_['windows']} windows, {stats_['driven_m']:.0f} m) | "
                    f"{pair('translation_error_per_m', 100, 1)}% | {pair('rotation_error_per_rad', 100, 1)}% | "
                    f"{pair('rotation_error_rad_per_m')} rad/m |")
    return "\n".join(rows)


def _range_resolution(ranges: np.ndarray) -> float:
    """The log's range step: 0.01 m where every finite range is a whole number of centimetres,
    0.001 m of millimetres, else 0 (not quantized)."""
    finite = ranges[np.isfinite(ranges)]
    for step in (0.01, 0.001):
        if len(finite) and np.all(np.abs(finite / step - np.rint(finite / step)) < 1e-3):
            return step
    return 0.0


# -- outputs ---------------------------------------------------------------------------------------

def _bin_labels(edges, unit) -> list[str]:
    return [f"{a:g}-{b:g} {unit}" if math.isfinite(b) else f"{a:g}+ {unit}" for a, b in zip(edges[:-1], edges[1:])]


def _mean_std(residuals: np.ndarray) -> tuple[float, float]:
    core = ScanStatistics.core(residuals)
    return (float(core.mean()), float(core.std())) if len(core) else (math.nan, math.nan)


def comparison_table(result: CalibrationResult) -> str:
    """The markdown table of the comparison (see ``write_comparison``)."""
    lines = []
    p = lambda x: f"{100 * x:.2f}%"  # noqa: E731
    cm = lambda x: f"{100 * x:+.2f}" if math.isfinite(x) else "-"  # noqa: E731
    cs = lambda x: f"{100 * x:.2f}" if math.isfinite(x) else "-"  # noqa: E731
    for kind, edges, unit in (("range", RANGE_BINS_M, "m"), ("incidence", INCIDENCE_BINS_DEG, "deg")):
        labels = _bin_labels(edges, unit)
        lines += [f"### Per {kind} bin", "",
                  "| bin | beams | real mean / std (cm) | before: mean / std | W1 (mm) | KS | after: mean / std "
                  "| W1 (mm) | KS | no return real / before / after | short real / before / after |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for b, label in enumerate(labels):
            real_res = getattr(result.real, f"{kind}_residuals")[b]
            row = [label, f"{int(getattr(result.real, f'{kind}_beams')[b]):,}"]
            mean, std = _mean_std(real_res)
            row.append(f"{cm(mean)} / {cs(std)}")
            for stats_, comparison in ((result.before, result.before_compare), (result.after, result.after_compare)):
                mean, std = _mean_std(getattr(stats_, f"{kind}_residuals")[b])
                row += [f"{cm(mean)} / {cs(std)}", f"{1000 * comparison[f'{kind}_w1'][b]:.2f}",
                        f"{comparison[f'{kind}_ks'][b]:.3f}"]
            row.append(" / ".join(p(s.rate(f"{kind}_no_return")[b]) for s in (result.real, result.before, result.after)))
            row.append(" / ".join(p(s.rate(f"{kind}_short")[b]) for s in (result.real, result.before, result.after)))
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
    long_rates = " / ".join(p(float(s.range_long.sum() / max(s.range_beams.sum(), 1)))
                            for s in (result.real, result.before, result.after))
    lines += [f"Long returns (more than {SHORT_M:g} m beyond the map), real / before / after: {long_rates}.", ""]
    return "\n".join(lines)


def _params_table(result: CalibrationResult) -> str:
    rows = ["| parameter | before (`realistic`) | after (fitted) |", "|---|---|---|"]
    for f in dataclasses.fields(StaticParams):
        a, b = getattr(result.before_params, f.name), getattr(result.after_params, f.name)
        rows.append(f"| {f.name} | {_fmt(a)} | {_fmt(b)} |")
    return "\n".join(rows)


def _fmt(value) -> str:
    return "off" if value is None else f"{value:.4g}"


def write_comparison(result: CalibrationResult, out_prefix) -> tuple[Path, Path]:
    """``out_prefix.png`` (histograms per range bin, real beside simulated before and after the fit;
    the incidence dependence; the rates per range bin) and ``out_prefix.md`` (the parameters and
    the tables, before and after the fit)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    prefix = Path(out_prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    labels = _bin_labels(RANGE_BINS_M, "m")
    ranges = len(labels)
    figure, axes = plt.subplots(2, ranges, figsize=(4 * ranges, 7.5))
    centres = 0.5 * (HIST_BINS[1:] + HIST_BINS[:-1])
    for b in range(ranges):
        ax = axes[0, b]
        for stats_, name, style in ((result.real, "real", dict(color="0.55", alpha=0.6)),
                                    (result.before, "before fit", dict(color="tab:red")),
                                    (result.after, "after fit", dict(color="tab:blue"))):
            values = stats_.range_residuals[b]
            density, _ = np.histogram(values, HIST_BINS)
            density = density / max(len(values), 1)
            if name == "real":
                ax.bar(centres, density, width=HIST_BINS[1] - HIST_BINS[0], label=name, **style)
            else:
                ax.step(centres, density, where="mid", label=name, **style)
        ax.set_yscale("log")
        ax.set_title(f"{labels[b]}  (W1 {1000 * result.before_compare['range_w1'][b]:.1f} -> "
                     f"{1000 * result.after_compare['range_w1'][b]:.1f} mm)", fontsize=9)
        ax.set_xlabel("measured - map (m), clipped")
        if b == 0:
            ax.set_ylabel("share of returns")
            ax.legend(fontsize=8)
    incidence_labels = _bin_labels(INCIDENCE_BINS_DEG, "deg")
    x = np.arange(len(incidence_labels))
    ax = axes[1, 0]
    for stats_, name, color in ((result.real, "real", "0.3"), (result.before, "before", "tab:red"),
                                (result.after, "after", "tab:blue")):
        ax.plot(x, [100 * _mean_std(r)[1] for r in stats_.incidence_residuals], "o-", color=color, label=name)
    ax.set_xticks(x, incidence_labels, fontsize=8)
    ax.set_ylabel("residual std, |r| < 0.2 m (cm)")
    ax.set_title("incidence: residual std", fontsize=9)
    ax.legend(fontsize=8)
    for ax, kind, edges_labels, title in (
            (axes[1, 1], "incidence_no_return", incidence_labels, "incidence: no-return rate"),
            (axes[1, 2], "range_no_return", labels, "range: no-return rate"),
            (axes[1, 3], "range_short", labels, f"range: short-return rate (> {SHORT_M:g} m short)")):
        positions = np.arange(len(edges_labels))
        for offset, (stats_, name, color) in zip((-0.27, 0.0, 0.27), (
                (result.real, "real", "0.45"), (result.before, "before", "tab:red"),
                (result.after, "after", "tab:blue"))):
            ax.bar(positions + offset, 100 * stats_.rate(kind), width=0.27, color=color, label=name)
        ax.set_xticks(positions, edges_labels, fontsize=8)
        ax.set_ylabel("%")
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=8)
    ax = axes[1, 4]
    ax.axis("off")
    text = "\n".join(f"{f.name}: {_fmt(getattr(result.before_params, f.name))} -> "
                     f"{_fmt(getattr(result.after_params, f.name))}" for f in dataclasses.fields(StaticParams))
    ax.text(0.0, 1.0, f"fitted (realistic -> fit)\n\n{text}\n\ncost {result.before_cost:.4f} -> "
            f"{result.after_cost:.4f}\nposes {result.meta.get('poses_used')}", va="top", family="monospace",
            fontsize=8)
    figure.suptitle("Simulated laser against the Intel lab log at the same poses: residuals per range bin "
                    "(real grey, simulated before the fit red, after it blue)", fontsize=11)
    figure.tight_layout()
    png = prefix.with_name(prefix.name + ".png")
    figure.savefig(png, dpi=90)
    plt.close(figure)
    md = prefix.with_name(prefix.name + ".md")
    meta = result.meta
    summary = [f"# Laser calibration: {meta.get('log', '')} at {meta.get('poses_used')} poses", "",
               f"Reference {meta.get('reference', '')}, map {meta.get('map', '')}; residual = measured - map "
               f"distance over the beams the map predicts a hit for; mean / std over |residual| < {CLIP_M:g} m; "
               f"W1 and KS between the real and simulated residuals clipped to +-{CLIP_M:g} m. "
               f"Before: the shipped `realistic` profile; after: the fit. Cost (fit objective) "
               f"{result.before_cost:.4f} -> {result.after_cost:.4f}.", "",
               _params_table(result), "", comparison_table(result)]
    if meta.get("odometry"):
        summary += ["### The log's odometry against the reference"
                    + (" (and a simulated run's against its truth)" if meta.get("run_odometry") else ""), "",
                    odometry_table(meta["odometry"], meta.get("run_odometry")), ""]
    recorded = {**{k: v for k, v in meta.items() if k != "fit"}, "fit_evaluations": meta.get("fit", {}).get("evaluations")}
    summary += ["```json", json.dumps(recorded, indent=1, default=float), "```", ""]
    md.write_text("\n".join(summary))
    return png, md


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m duckiesim.calibration", description=__doc__.splitlines()[0])
    parser.add_argument("--log", required=True, help="the raw log (CARMEN .log/.gz/.xz or a bag)")
    parser.add_argument("--reference", required=True, help="the corrected poses (e.g. intel.gfs.log.xz)")
    parser.add_argument("--map", required=True, help="the map yaml (duckiesim map --log ... --poses ...)")
    parser.add_argument("--out", required=True, help="writes OUT.png and OUT.md")
    parser.add_argument("--every", type=int, default=1, help="every n-th reference pose (default 1: all)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rounds", type=int, default=6, help="coordinate-search rounds")
    parser.add_argument("--no-refine", action="store_true", help="keep the reference poses as they are")
    options = parser.parse_args(argv)
    if options.every < 1:
        parser.error("--every must be >= 1")
    result = calibrate(options.log, options.reference, options.map, every=options.every, seed=options.seed,
                       rounds=options.rounds, refine=not options.no_refine,
                       progress=lambda message: print(message, file=sys.stderr))
    png, md = write_comparison(result, options.out)
    print(_params_table(result))
    print(f"wrote {png} and {md} ({result.meta['seconds']['total']:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
