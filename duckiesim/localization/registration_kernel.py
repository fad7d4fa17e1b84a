"""The point-to-line registration's per-point arithmetic as compiled loops over the scan (numba).

``registration.ScanToMapRegistration`` linearizes the point-to-line problem two or three times a
scan; in numpy each linearization is about 40 array operations of 1.5-3 us each on 720 points, and
the map-error part of the covariance a dozen more (a bincount over the error groups). Here each is
one pass over the points. The numpy code stays in ``registration`` as the reference the tests hold
these to (tests/test_registration_kernel.py) and as what runs without numba.

The per-map-point table's rows are ``registration``'s (``_NX`` ... ``_NORMAL_STDDEV``).
"""

from __future__ import annotations

import math

import numpy as np

from duckiesim.compiled import AVAILABLE
from duckiesim.compiled import jit as _jit

_NX, _NY, _J_YAW, _TX, _TY, _T_YAW, _OFFSET, _QX, _QY, _MAP_VARIANCE, _NORMAL_STDDEV = range(11)

__all__ = ["AVAILABLE", "valid_points", "refine", "covariance", "warm_up", "FLOAT_ROWS", "FLAG_ROWS", "SETTINGS"]

# the per-point work arrays ``refine`` fills: floats (FLOAT_ROWS, n) and flags (FLAG_ROWS, n)
JACOBIANS = slice(0, 6)  # J (0-2) and the tangent's (3-5): the normal and tangent gathered, the yaw rows filled
RESIDUAL, RANGE_VARIANCE, SIGMA2, MOVED = 6, 7, 8, 9  # MOVED: the residuals a short step moves to
WEIGHTED = slice(10, 13)  # J / sigma^2 where used, else 0
_W0 = WEIGHTED.start
FLOAT_ROWS = 13
MATCHED, IS_LINE, STEEP, INLIER, USE = range(5)
FLAG_ROWS = 5
# ``refine``'s settings vector, in this order (``registration`` builds it once per map)
SETTINGS = ("inlier_gate_m", "refine_max_iterations", "residual_gate_m", "refine_early_stride", "min_points",
            "refine_relinearize_m", "refine_convergence_sigmas", "refine_convergence_m", "yaw_lever_m",
            "residual_gate2", "min_incidence_variance", "max_constrained_information_floor",
            "min_relative_information", "min_information_over_normal_noise")


@_jit
def _store_symmetric(out, s00, s01, s02, s11, s12, s22):
    """A symmetric 3x3 from its upper triangle."""
    out[0, 0], out[0, 1], out[0, 2] = s00, s01, s02
    out[1, 0], out[1, 1], out[1, 2] = s01, s11, s12
    out[2, 0], out[2, 1], out[2, 2] = s02, s12, s22


@_jit
def valid_points(laser, range_variance, valid, compact, range_scale):
    """The (2, N) ``laser`` points that are finite and not at the laser itself: ``valid`` marks
    them, ``compact`` and ``range_scale`` (the range variance over the squared range) hold them
    first. Returns (how many, the sum of their ranges)."""
    count = 0
    range_sum = 0.0
    for i in range(laser.shape[1]):
        x, y = laser[0, i], laser[1, i]
        range2 = x * x + y * y
        ok = range2 > 1e-12 and math.isfinite(range2)
        valid[i] = ok
        if ok:
            compact[0, count], compact[1, count] = x, y
            range_scale[count] = range_variance / range2
            range_sum += math.sqrt(range2)
            count += 1
    return count, range_sum


@_jit
def _linearize(laser, range_scale, every, x, y, yaw, gate, lookup, lookup_width, origin_cell_x, origin_cell_y,
               inverse_cell, table, is_line_table, min_incidence_variance, lever, index, floats, flags):
    """The point-to-line problem at (x, y, yaw) for every ``every``-th of the (2, n) ``laser``
    points, into the first slots of the work arrays; returns how many. ``table``: the
    per-map-point table a row per point, (M + 1, 11), one cache line's read each; ``lookup`` (flat
    cells -> surface point) as ``surface_lookup.SurfaceLookup.nearest`` reads it."""
    c, s = math.cos(yaw), math.sin(yaw)
    gate2 = gate * gate
    cells = lookup.size
    count = 0
    for i in range(0, laser.shape[1], every):
        j = count
        count += 1
        lx, ly = laser[0, i], laser[1, i]
        ox = c * lx - s * ly  # the point from the laser, map axes
        oy = s * lx + c * ly
        px, py = ox + x, oy + y
        # truncated cell coordinates, the flat index clipped
        flat = int(py * inverse_cell - origin_cell_y) * lookup_width + int(px * inverse_cell - origin_cell_x)
        k = lookup[min(max(flat, 0), cells - 1)]
        index[j] = k
        entry = table[k]
        nx, ny = entry[_NX], entry[_NY]
        floats[_NX, j], floats[_NY, j], floats[_TX, j], floats[_TY, j] = nx, ny, entry[_TX], entry[_TY]
        dx, dy = px - entry[_QX], py - entry[_QY]
        flags[MATCHED, j] = dx * dx + dy * dy <= gate2
        floats[RESIDUAL, j] = (nx * px + ny * py) - entry[_OFFSET]
        along = nx * ox + ny * oy  # range x incidence
        variance = along * along * range_scale[i]
        floats[RANGE_VARIANCE, j] = variance
        floats[SIGMA2, j] = variance + entry[_MAP_VARIANCE]
        flags[IS_LINE, j] = is_line_table[k]
        flags[STEEP, j] = variance >= min_incidence_variance
        floats[_J_YAW, j] = (ny * ox - nx * oy) / lever
        floats[_T_YAW, j] = -(along * entry[_NORMAL_STDDEV]) / lever
    return count


@_jit
def _weigh(count, floats, flags, residual_row, residual_gate, residual_gate2, limits, small, vectors):
    """Gates and weights of the first ``count`` linearized points (their residuals in row
    ``residual_row``): INLIER, USE and WEIGHTED; then in ``small`` the information J^T W J (0),
    the information tilting each normal by its own noise would fake (1, from the tangent rows),
    the eigenvectors (2) and the inverse on the constrained directions (3); in ``vectors`` the
    gradient J^T W r (0), the eigenvalues (1) and which directions are constrained (2, 1 or 0) as
    ``registration._constrained_directions`` judges them (``limits``: the smallest information,
    the least share of the largest, the least ratio to the fake one). Returns how many are."""
    i00 = i01 = i02 = i11 = i12 = i22 = 0.0
    f00 = f01 = f02 = f11 = f12 = f22 = 0.0
    g0 = g1 = g2 = 0.0
    for i in range(count):
        residual = floats[residual_row, i]
        if residual_gate:
            fits = residual * residual <= residual_gate2 * floats[SIGMA2, i]
            inside = flags[MATCHED, i] and (fits or not flags[IS_LINE, i])
        else:
            inside = flags[MATCHED, i]
        used = inside and flags[IS_LINE, i] and flags[STEEP, i]
        flags[INLIER, i] = inside
        flags[USE, i] = used
        if not used:
            floats[_W0, i] = floats[_W0 + 1, i] = floats[_W0 + 2, i] = 0.0
            continue
        weight = 1.0 / floats[SIGMA2, i]
        j0, j1, j2, t0, t1, t2 = floats[0, i], floats[1, i], floats[2, i], floats[3, i], floats[4, i], floats[5, i]
        w0, w1, w2 = j0 * weight, j1 * weight, j2 * weight
        floats[_W0, i], floats[_W0 + 1, i], floats[_W0 + 2, i] = w0, w1, w2
        g0 += w0 * residual
        g1 += w1 * residual
        g2 += w2 * residual
        i00 += w0 * j0
        i01 += w0 * j1
        i02 += w0 * j2
        i11 += w1 * j1
        i12 += w1 * j2
        i22 += w2 * j2
        u0, u1, u2 = t0 * weight, t1 * weight, t2 * weight
        f00 += u0 * t0
        f01 += u0 * t1
        f02 += u0 * t2
        f11 += u1 * t1
        f12 += u1 * t2
        f22 += u2 * t2
    information, fake = small[0], small[1]
    _store_symmetric(information, i00, i01, i02, i11, i12, i22)
    _store_symmetric(fake, f00, f01, f02, f11, f12, f22)
    vectors[0, 0], vectors[0, 1], vectors[0, 2] = g0, g1, g2
    values, eigenvectors = np.linalg.eigh(information)
    floor = max(limits[0], limits[1] * max(values[2], 0.0))
    constrained = 0
    for d in range(3):
        vectors[1, d] = values[d]
        faked = 0.0
        for a in range(3):
            small[2, a, d] = eigenvectors[a, d]
            for b in range(3):
                faked += eigenvectors[a, d] * fake[a, b] * eigenvectors[b, d]
        on = values[d] > floor and values[d] > limits[2] * faked
        vectors[2, d] = 1.0 if on else 0.0
        constrained += on
    for a in range(3):
        for b in range(3):
            total = 0.0
            for d in range(3):
                if vectors[2, d] > 0.0:
                    total += eigenvectors[a, d] * eigenvectors[b, d] / values[d]
            small[3, a, b] = total
    return constrained


@_jit
def refine(laser, range_scale, pose, gate, expected_error, settings, lookup, lookup_width, origin_cell_x,
           origin_cell_y, inverse_cell, table, is_line_table, index, floats, flags, small, vectors, out):
    """``registration.ScanToMapRegistration._refine`` for a map with a lookup table, step for step:
    point-to-line Gauss-Newton from ``pose`` (the gate halving down to the inlier gate, every few
    beams while it is wide, a short step's correspondences re-gated rather than looked up again,
    stopped once a step is small against the estimate's own uncertainty). The last linearization
    is left in the work arrays (its residuals at the final pose), ``small`` and ``vectors`` (see
    ``_weigh``); ``out``: the final (x, y, yaw), the iterations, the constrained directions, the
    points used, the inliers and the used residuals' sum of squares."""
    inlier_gate, max_iterations, residual_gate_m = settings[0], int(settings[1]), settings[2]
    stride, min_points, relinearize_m = int(settings[3]), int(settings[4]), settings[5]
    convergence_sigmas, convergence_m, lever = settings[6], settings[7], settings[8]
    residual_gate2, min_incidence_variance = settings[9], settings[10]
    limits = settings[11:14]
    x, y, yaw = pose[0], pose[1], pose[2]
    points = laser.shape[1]
    last_step = expected_error
    fitted = 0  # points in the last linearization (0: none yet)
    fit_gate = 0.0
    constrained = 0
    every = 1
    final = False
    s0 = s1 = s2 = 0.0
    iteration = 0
    solved = False  # a short step's re-gating kept the same points: the last step solved it
    for iteration in range(1, max_iterations + 1):
        early = gate > inlier_gate and iteration < max_iterations
        gate = max(gate, inlier_gate)
        final = not early and last_step < residual_gate_m
        every = stride if early and points >= 3 * min_points else 1
        if every == 1 and fitted == points and fit_gate == gate and last_step < relinearize_m:
            # a short step: the same correspondences, the residuals moved by it, the gates again
            same = True
            for i in range(points):
                moved = floats[RESIDUAL, i] + (s0 * floats[0, i] + s1 * floats[1, i] + s2 * floats[2, i])
                floats[MOVED, i] = moved
                dropped_before = flags[MATCHED, i] and not flags[INLIER, i]
                if final:
                    dropped = moved * moved > residual_gate2 * floats[SIGMA2, i] and flags[IS_LINE, i] \
                        and flags[MATCHED, i]
                else:
                    dropped = False
                if dropped != dropped_before:
                    same = False
            floats[RESIDUAL, :points] = floats[MOVED, :points]
            if same:
                solved = True
                break
            constrained = _weigh(points, floats, flags, RESIDUAL, final, residual_gate2, limits, small, vectors)
        else:
            fitted = _linearize(laser, range_scale, every, x, y, yaw, gate, lookup, lookup_width, origin_cell_x,
                                origin_cell_y, inverse_cell, table, is_line_table, min_incidence_variance, lever,
                                index, floats, flags)
            fit_gate = gate
            constrained = _weigh(fitted, floats, flags, RESIDUAL, final, residual_gate2, limits, small, vectors)
        inverse, gradient = small[3], vectors[0]
        s0 = -(inverse[0, 0] * gradient[0] + inverse[0, 1] * gradient[1] + inverse[0, 2] * gradient[2])
        s1 = -(inverse[1, 0] * gradient[0] + inverse[1, 1] * gradient[1] + inverse[1, 2] * gradient[2])
        s2 = -(inverse[2, 0] * gradient[0] + inverse[2, 1] * gradient[1] + inverse[2, 2] * gradient[2])
        x, y = x + s0, y + s1
        yaw = (yaw + s2 / lever + math.pi) % (2.0 * math.pi) - math.pi
        last_step = math.hypot(s0, s1) + abs(s2)
        if not constrained:
            s0 = s1 = s2 = 0.0
            break
        information = small[0]
        a, b, c = information[0, 0], information[0, 1], information[0, 2]
        d, e, f = information[1, 1], information[1, 2], information[2, 2]
        step_sigmas = math.sqrt(max(a * s0 * s0 + d * s1 * s1 + f * s2 * s2
                                    + 2.0 * (b * s0 * s1 + c * s0 * s2 + e * s1 * s2), 0.0))
        if final and (step_sigmas < convergence_sigmas or last_step < convergence_m):
            break
        gate *= 0.5
    if not solved:
        if every > 1:  # stopped early: judged on all beams
            fitted = _linearize(laser, range_scale, 1, x, y, yaw, gate, lookup, lookup_width, origin_cell_x,
                                origin_cell_y, inverse_cell, table, is_line_table, min_incidence_variance, lever,
                                index, floats, flags)
            constrained = _weigh(fitted, floats, flags, RESIDUAL, final, residual_gate2, limits, small, vectors)
        else:  # linearized at the final pose (unused rows do not count)
            for i in range(fitted):
                floats[RESIDUAL, i] += s0 * floats[0, i] + s1 * floats[1, i] + s2 * floats[2, i]
    used = inliers = 0
    squares = 0.0
    for i in range(points):  # what judging the result needs
        inliers += flags[INLIER, i]
        if flags[USE, i]:
            used += 1
            squares += floats[RESIDUAL, i] * floats[RESIDUAL, i]
    out[0], out[1], out[2], out[3], out[4] = x, y, yaw, iteration, constrained
    out[5], out[6], out[7] = used, inliers, squares


@_jit
def covariance(weighted, range_variance, normal, index, map_variance, parts, keys, key_weight, extra, extra_keys,
               extra_weights, buffer, touched, touched_rows, inverse, constrained, lever, meat, result):
    """The covariance's meat ``meat``: each beam's range noise (sum of w J J^T w times its range
    variance) plus, when ``map_variance`` > 0, that times the map error's per unit variance (as
    ``registration._map_error_meat``: the bincount over error groups summed in ``buffer``, whose
    rows of three ``touched`` marks and ``touched_rows`` lists, zeroed again on the way out). With
    every direction ``constrained`` (3), also the covariance H^-1 M H^-1 and its inverse (yaw from
    arc length at ``lever`` back to radians, symmetric) in ``result`` (2, 3, 3), as
    ``registration._radians_covariance_and_information`` gives them: returns True then, False when
    the caller must (fewer directions, or a covariance whose adjugate inverse fails)."""
    map_meat = np.empty((3, 3))
    _meat(weighted, range_variance, normal, index, map_variance > 0.0, parts, keys, key_weight, extra, extra_keys,
          extra_weights, buffer, touched, touched_rows, meat, map_meat)
    for a in range(3):
        for b in range(3):
            meat[a, b] += map_variance * map_meat[a, b]
    if constrained != 3:
        return False
    half = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            half[a, b] = inverse[a, 0] * meat[0, b] + inverse[a, 1] * meat[1, b] + inverse[a, 2] * meat[2, b]
    full = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            full[a, b] = half[a, 0] * inverse[0, b] + half[a, 1] * inverse[1, b] + half[a, 2] * inverse[2, b]
    scale = 1.0 / lever
    a, e = full[0, 0], full[1, 1]
    xy, xyaw = 0.5 * (full[0, 1] + full[1, 0]), 0.5 * (full[0, 2] + full[2, 0]) * scale
    yyaw, yaw = 0.5 * (full[1, 2] + full[2, 1]) * scale, full[2, 2] * scale * scale
    _store_symmetric(result[0], a, xy, xyaw, e, yyaw, yaw)
    # its inverse by the adjugate (registration._inverse_spd3)
    b, c, d, f = xy, xyaw, e, yyaw
    co_a, co_b, co_c = d * yaw - f * f, c * f - b * yaw, b * f - c * d
    determinant = a * co_a + b * co_b + c * co_c
    if not (determinant > 0.0 and math.isfinite(determinant)):
        return False
    _store_symmetric(result[1], co_a / determinant, co_b / determinant, co_c / determinant,
                     (a * yaw - c * c) / determinant, (b * c - a * f) / determinant, (a * d - b * b) / determinant)
    return True


@_jit
def _meat(weighted, range_variance, normal, index, with_map, parts, keys, key_weight, extra,
          extra_keys, extra_weights, buffer, touched, touched_rows, noise_meat, map_meat):
    """The meat's two parts: each beam's range noise and the map error's per unit variance."""
    n00 = n01 = n02 = n11 = n12 = n22 = 0.0
    part = np.empty(6)
    count = 0
    for i in range(weighted.shape[1]):
        w0, w1, w2 = weighted[0, i], weighted[1, i], weighted[2, i]
        if w0 == 0.0 and w1 == 0.0 and w2 == 0.0:
            continue  # not used: adds nothing
        v = range_variance[i]
        n00 += w0 * v * w0
        n01 += w0 * v * w1
        n02 += w0 * v * w2
        n11 += w1 * v * w1
        n12 += w1 * v * w2
        n22 += w2 * v * w2
        if not with_map:
            continue
        if parts == 2:  # (axis, k): the shared 2D shift reaches the row through its normal
            nx, ny = normal[0, i], normal[1, i]
            part[0], part[1], part[2], part[3], part[4], part[5] = nx * w0, nx * w1, nx * w2, ny * w0, ny * w1, ny * w2
        else:
            part[0], part[1], part[2] = w0, w1, w2
        m = index[i]
        for g in range(1 + extra_keys.shape[1] if extra[m] else 1):
            weight = key_weight[m] if g == 0 else extra_weights[m, g - 1]
            if weight == 0.0:
                continue  # (a padding slot: adds nothing)
            for h in range(parts):  # each (group, axis) row's three columns are consecutive keys
                row = (keys[m, 3 * h] if g == 0 else extra_keys[m, g - 1, 3 * h]) // 3
                if not touched[row]:
                    touched[row] = True
                    touched_rows[count] = row
                    count += 1
                base = 3 * row
                buffer[base] += part[3 * h] * weight
                buffer[base + 1] += part[3 * h + 1] * weight
                buffer[base + 2] += part[3 * h + 2] * weight
    _store_symmetric(noise_meat, n00, n01, n02, n11, n12, n22)
    m00 = m01 = m02 = m11 = m12 = m22 = 0.0
    for j in range(count):
        row = touched_rows[j]
        base = 3 * row
        a, b, c = buffer[base], buffer[base + 1], buffer[base + 2]
        m00 += a * a
        m01 += a * b
        m02 += a * c
        m11 += b * b
        m12 += b * c
        m22 += c * c
        buffer[base] = buffer[base + 1] = buffer[base + 2] = 0.0
        touched[row] = False
    _store_symmetric(map_meat, m00, m01, m02, m11, m12, m22)


_warm = False


def warm_up() -> None:
    """Each kernel called once on a one-point problem with the registration's argument types: numba's
    start-up and the loading of the compiled code (a few tenths of a second, once a process) happen
    when the registration is built rather than in the first scan."""
    global _warm
    if _warm or not AVAILABLE:
        return
    table = np.zeros((2, 11))
    table[1, _QX] = table[1, _QY] = np.inf
    table[:, _MAP_VARIANCE] = 1.0
    settings = np.array([0.1, 3, 0.03, 2, 20, 0.01, 0.1, 1e-4, 1.0, 9.0, 0.0, 1.0, 1e-6, 1.0])
    floats, flags, index = np.zeros((FLOAT_ROWS, 1)), np.zeros((FLAG_ROWS, 1), dtype=bool), np.zeros(1, dtype=np.intp)
    small, vectors = np.zeros((4, 3, 3)), np.zeros((3, 3))
    refine(np.ones((2, 1)), np.ones(1), np.zeros(3), 0.1, 0.0, settings, np.zeros(1, dtype=np.int32), 1, 0.0, 0.0,
           1.0, table, np.zeros(2, bool), index, floats, flags, small, vectors, np.zeros(8))
    valid_points(np.ones((2, 1)), 1.0, np.zeros(1, bool), np.zeros((2, 1)), np.zeros(1))
    for parts in (1, 2):
        columns = 3 * parts
        covariance(floats[WEIGHTED], floats[RANGE_VARIANCE], floats[:2], index, 1.0, parts,
                   np.zeros((2, columns), dtype=np.intp), np.zeros(2), np.zeros(2, bool),
                   np.zeros((2, 1, columns), dtype=np.intp), np.zeros((2, 1)), np.zeros(columns), np.zeros(parts, bool),
                   np.zeros(parts, dtype=np.int64), np.eye(3), 3, 1.0, np.zeros((3, 3)), np.zeros((2, 3, 3)))
    _warm = True
