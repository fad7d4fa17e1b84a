"""A simulated scan's effects as one compiled pass over the beams (numba), for the laser's hot path.

``laser_effects.returns`` says what happens to a return, in numpy, over any number of scans at once
(the calibration runs it on a whole log); here the same, beam by beam, for the one scan the simulator
takes 40 times a simulated second: with every effect on, the numpy version cost 4.6x a raw
``mj_multiRay`` (about 60 small array operations of 1.5 us each), this about 1.45x with the cast
(of which the normals MuJoCo returns for the incidence are 1.13x). The two agree
(tests/test_laser_effects.py); without numba installed, ``lidar`` uses the numpy version.
"""

from __future__ import annotations

import math

import numpy as np

from duckiesim.compiled import AVAILABLE
from duckiesim.compiled import jit as _jit

__all__ = ["AVAILABLE", "cast_frame", "directions", "ideal_scan", "point_velocity", "scan", "settings", "SETTINGS"]


@_jit
def directions(cos_angles, sin_angles, offsets, yaw_rate, jitter_draws, jitter, rotation, out):
    """World directions of the beams (``out``, (B, 3)): each beam's angle (given by its cosine and
    sine) turned by the yaw rate to its own instant (``offsets`` s from the cast) and by its jitter,
    then by the laser's rotation. The turns are small (a 5 Hz sweep's half at 3 rad/s: 0.3 rad): their
    cosine and sine as series (errors under 2e-6 at 0.3 rad), no transcendental call per beam."""
    for i in range(len(cos_angles)):
        turn = yaw_rate * offsets[i] + jitter_draws[i] * jitter
        turn2 = turn * turn
        c_turn = 1.0 - turn2 * (0.5 - turn2 * (1.0 / 24.0))
        s_turn = turn * (1.0 - turn2 * (1.0 / 6.0 - turn2 * (1.0 / 120.0)))
        c = cos_angles[i] * c_turn - sin_angles[i] * s_turn
        s = sin_angles[i] * c_turn + cos_angles[i] * s_turn
        out[i, 0] = rotation[0, 0] * c + rotation[0, 1] * s
        out[i, 1] = rotation[1, 0] * c + rotation[1, 1] * s
        out[i, 2] = rotation[2, 0] * c + rotation[2, 1] * s


@_jit
def cast_frame(xmat, xpos, cvel, subtree_com, body, tree_root, base_T_laser, cos_angles, sin_angles, offsets,
               jitter_draws, jitter, swept, origin, vec, velocity):
    """One cast's frame from MuJoCo's state, in one call (a swept cast's Python bookkeeping cost as
    much as its cast's normals): the laser's origin (``origin``) from the body's pose (``xmat``,
    ``xpos`` rows ``body``) and ``base_T_laser``; the beams' world directions (``vec``, as
    ``directions``: turned by the body's yaw rate if ``swept``); and, if ``swept``, the laser's world
    velocity (``velocity``, as ``point_velocity``, the lever from ``subtree_com[tree_root]``)."""
    rotation = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            rotation[i, j] = (xmat[body, 3 * i] * base_T_laser[0, j] + xmat[body, 3 * i + 1] * base_T_laser[1, j]
                              + xmat[body, 3 * i + 2] * base_T_laser[2, j])
        origin[i] = (xmat[body, 3 * i] * base_T_laser[0, 3] + xmat[body, 3 * i + 1] * base_T_laser[1, 3]
                     + xmat[body, 3 * i + 2] * base_T_laser[2, 3] + xpos[body, i])
    yaw_rate = cvel[body, 2] if swept else 0.0  # world z: the laser's yaw rate is the base's (a planar laser)
    directions(cos_angles, sin_angles, offsets, yaw_rate, jitter_draws, jitter, rotation, vec)
    if swept:
        lever = np.empty(3)
        for i in range(3):
            lever[i] = origin[i] - subtree_com[tree_root, i]
        point_velocity(cvel[body], lever, velocity)
    else:
        velocity[:] = 0.0


@_jit
def ideal_scan(true, noise, noise_stddev, noise_mean, resolution, range_min, range_max, out):
    """The ideal laser's scan (``out``, float32, REP 117) from the true distances (-1: no hit) and
    one standard normal draw per beam: Gaussian noise, quantized to ``resolution`` if it is > 0,
    ``lidar.Lidar.scan``'s numpy arithmetic step for step (the same floats)."""
    for i in range(len(true)):
        if resolution > 0:
            value = np.rint(noise[i] * (noise_stddev / resolution) + (true[i] + noise_mean) * (1.0 / resolution))
            value *= resolution
        else:
            value = noise[i] * noise_stddev + (true[i] + noise_mean)
        if true[i] < 0.0 or value > range_max:
            value = np.inf
        elif value < range_min:
            value = -np.inf
        out[i] = value


# the order of ``scan``'s settings vector (``settings`` builds it once per laser)
SETTINGS = ("noise_stddev", "noise_mean", "range_noise_per_m", "incidence_noise", "fade_cos", "detection_range",
            "softness", "reference_reflectivity", "short_share", "mixed_share", "mixed_edge", "resolution",
            "range_min", "range_max", "no_return", "swept", "use_dropout")


def settings(**values) -> np.ndarray:
    return np.array([float(values[name]) for name in SETTINGS])


@_jit
def point_velocity(cvel, lever, out):
    """World velocity of a point of a body: MuJoCo's cvel (rot; lin at the tree's centre of mass) and
    the point's offset from that centre."""
    out[0] = cvel[3] + cvel[1] * lever[2] - cvel[2] * lever[1]
    out[1] = cvel[4] + cvel[2] * lever[0] - cvel[0] * lever[2]
    out[2] = cvel[5] + cvel[0] * lever[1] - cvel[1] * lever[0]


@_jit
def scan(dist, geomid, normal, vec, offsets, velocity, reflectivity, dropout, setting, noise, lose, odd, work,
         hit, out):
    """The delivered scan (``out``, float32, REP 117) from one cast: ``dist`` (-1 no hit), ``geomid``
    (-1 none), ``normal`` and ``vec`` (B, 3); ``setting`` as SETTINGS orders it (the effects' sizes
    as ``laser_effects.returns`` takes them; ``fade_cos`` 0: no incidence fade; ``detection_range``
    <= 0: none); ``work`` (2, B) and ``hit`` (B,) are work arrays."""
    (noise_stddev, noise_mean, range_noise_per_m, incidence_noise, fade_cos, detection_range, softness,
     reference_reflectivity, short_share, mixed_share, mixed_edge, resolution, range_min, range_max, no_return,
     swept, use_dropout) = (setting[0], setting[1], setting[2], setting[3], setting[4], setting[5], setting[6],
                            setting[7], setting[8], setting[9], setting[10], setting[11], setting[12], setting[13],
                            setting[14], setting[15] > 0.0, setting[16] > 0.0)
    true, ranges = work[0], work[1]
    count = len(dist)
    # (d / reach)^2 below this (reach at reflectivity 0.1 and normal incidence 1) is certainly seen: the
    # ramp's top is at d / reach = 1 - softness; 0.999 keeps rounding on the side of the exact formula
    sure_squared = 0.999 * (detection_range * max(1.0 - softness, 0.0)) ** 2
    for i in range(count):
        d = dist[i]
        facing = normal[i, 0] * vec[i, 0] + normal[i, 1] * vec[i, 1] + normal[i, 2] * vec[i, 2]
        hit[i] = d >= 0.0
        if swept and d >= 0.0:  # the laser's travel to the beam's instant, along the surface normal
            along = normal[i, 0] * velocity[0] + normal[i, 1] * velocity[1] + normal[i, 2] * velocity[2]
            d -= offsets[i] * along / facing
        true[i] = d
        cos = max(abs(facing), 1e-3)
        sigma = noise_stddev + range_noise_per_m * d
        if incidence_noise != 0.0:
            sigma *= 1.0 + incidence_noise * (1.0 / cos - 1.0)
        r = sigma * noise[i] + (d + noise_mean)
        keep = 1.0
        lossy = False
        if fade_cos > 0.0:
            keep = min(cos * (1.0 / fade_cos), 1.0)
            lossy = True
        if detection_range > 0.0:
            g = geomid[i]
            surface = reflectivity[g if g >= 0 else len(reflectivity) - 1]
            if d * d * reference_reflectivity < surface * cos * sure_squared:
                seen = 1.0  # well inside its reach, at the ramp's top: no square root and division
            else:
                reach = math.sqrt(surface * cos * (1.0 / reference_reflectivity)) * detection_range
                seen = min(max(0.5 - (d / reach - 1.0) * (0.5 / softness), 0.0), 1.0)
            keep = seen if not lossy else keep * seen
            lossy = True
        if use_dropout:
            g = geomid[i]
            stays = 1.0 - dropout[g if g >= 0 else len(dropout) - 1]
            keep = stays if not lossy else keep * stays
            lossy = True
        if lossy and lose[i] >= keep and d >= 0.0:
            r = math.nan
        ranges[i] = r
    if mixed_share > 0.0 and count > 2:
        # the next beam behind, then the previous one (returns' order: the second wins)
        for pass_ in range(2):
            for i in range(count):
                j = i + 1 if pass_ == 0 else i - 1
                if j < 0 or j >= count:
                    continue
                near = true[i] if hit[i] else math.inf
                far = true[j] if hit[j] else math.inf
                if not (far - near > mixed_edge) or not hit[i] or math.isnan(ranges[i]) or not math.isfinite(far):
                    continue
                if odd[i] > 1.0 - mixed_share:
                    ranges[i] = near + (1.0 - odd[i]) / mixed_share * (far - near)
    if short_share > 0.0:
        for i in range(count):
            if odd[i] < short_share:
                reach = true[i] if hit[i] else 30.0
                ranges[i] = min(reach, 30.0) * (odd[i] / short_share)
                hit[i] = True
    for i in range(count):
        r = ranges[i] if hit[i] else -1.0
        if not (r >= 0.0):  # lost (NaN) or no hit
            out[i] = no_return
            continue
        if resolution > 0.0:
            r = np.rint(r / resolution) * resolution
        if r > range_max:
            out[i] = no_return
        elif r < range_min:
            out[i] = -math.inf
        else:
            out[i] = r
