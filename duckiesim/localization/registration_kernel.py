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

from duckiesim.laser_kernel import AVAILABLE, _jit

_NX, _NY, _J_YAW, _TX, _TY, _T_YAW, _OFFSET, _QX, _QY, _MAP_VARIANCE, _NORMAL_STDDEV = range(11)

__all__ = ["AVAILABLE", "linearize", "weigh", "covariance_meat", "warm_up"]


@_jit
def linearize(laser, range_scale, x, y, yaw, gate, lookup, lookup_width, origin_cell_x, origin_cell_y,
              inverse_cell, index, table, is_line_table, min_incidence_variance, lever,
              rows, residual, range_variance, sigma2, matched, is_line, steep):
    """The point-to-line problem at (x, y, yaw) for the (2, n) ``laser`` points, written into the
    output arrays (``rows``: (11, n) gathered table rows with the two yaw Jacobian rows filled;
    ``table``: the per-map-point table a row per point, (M + 1, 11), one cache line's read each).
    ``lookup`` (flat cells -> surface point, ``surface_lookup``'s table) finds each point's
    surface point when it is not empty; else ``index`` holds them already (a k-d tree's answer)."""
    count = laser.shape[1]
    c, s = math.cos(yaw), math.sin(yaw)
    gate2 = gate * gate
    cells = lookup.size
    for i in range(count):
        lx, ly = laser[0, i], laser[1, i]
        ox = c * lx - s * ly  # the point from the laser, map axes
        oy = s * lx + c * ly
        px, py = ox + x, oy + y
        if cells:  # as SurfaceLookup.nearest: truncated cell coordinates, the flat index clipped
            flat = int(py * inverse_cell - origin_cell_y) * lookup_width + int(px * inverse_cell - origin_cell_x)
            flat = min(max(flat, 0), cells - 1)
            k = lookup[flat]
            index[i] = k
        else:
            k = index[i]
        entry = table[k]
        for r in range(entry.shape[0]):
            rows[r, i] = entry[r]
        nx, ny = entry[_NX], entry[_NY]
        dx, dy = px - entry[_QX], py - entry[_QY]
        matched[i] = dx * dx + dy * dy <= gate2
        residual[i] = (nx * px + ny * py) - entry[_OFFSET]
        along = nx * ox + ny * oy  # range x incidence
        variance = along * along * range_scale[i]
        range_variance[i] = variance
        sigma2[i] = variance + entry[_MAP_VARIANCE]
        is_line[i] = is_line_table[k]
        steep[i] = variance >= min_incidence_variance
        rows[_J_YAW, i] = (ny * ox - nx * oy) / lever
        rows[_T_YAW, i] = -(along * entry[_NORMAL_STDDEV]) / lever


@_jit
def weigh(rows, residual, sigma2, matched, is_line, steep, residual_gate, residual_gate2, limits,
          inlier, use, weighted, information, fake, gradient, eigenvalues, eigenvectors, constrained, inverse):
    """Gates and weights of the linearized points (``inlier``, ``use``, ``weighted`` = J / sigma^2
    where used), the information J^T W J, the information tilting each normal by its own noise
    would fake (``fake``, from the tangent rows), the gradient J^T W r, and the directions the
    information constrains as ``registration._constrained_directions`` judges them (``limits``:
    the smallest information, the least share of the largest, the least ratio to the fake one)
    with its inverse on them. Returns how many directions are constrained."""
    for a in range(3):
        gradient[a] = 0.0
        for b in range(3):
            information[a, b] = 0.0
            fake[a, b] = 0.0
    for i in range(residual.shape[0]):
        if residual_gate:
            fits = residual[i] * residual[i] <= residual_gate2 * sigma2[i]
            inside = matched[i] and (fits or not is_line[i])
        else:
            inside = matched[i]
        used = inside and is_line[i] and steep[i]
        inlier[i] = inside
        use[i] = used
        if not used:
            weighted[0, i] = weighted[1, i] = weighted[2, i] = 0.0
            continue
        weight = 1.0 / sigma2[i]
        for a in range(3):
            wa = rows[a, i] * weight
            weighted[a, i] = wa
            gradient[a] += wa * residual[i]
            ta = rows[3 + a, i] * weight
            for b in range(3):
                information[a, b] += wa * rows[b, i]
                fake[a, b] += ta * rows[3 + b, i]
    values, vectors = np.linalg.eigh(information)
    floor = max(limits[0], limits[1] * max(values[2], 0.0))
    count = 0
    for d in range(3):
        eigenvalues[d] = values[d]
        faked = 0.0
        for a in range(3):
            eigenvectors[a, d] = vectors[a, d]
            for b in range(3):
                faked += vectors[a, d] * fake[a, b] * vectors[b, d]
        constrained[d] = values[d] > floor and values[d] > limits[2] * faked
        count += constrained[d]
    for a in range(3):
        for b in range(3):
            total = 0.0
            for d in range(3):
                if constrained[d]:
                    total += vectors[a, d] * vectors[b, d] / values[d]
            inverse[a, b] = total
    return count


@_jit
def covariance_meat(weighted, range_variance, normal, index, with_map, parts, keys, key_weight, extra,
                    extra_keys, extra_weights, buffer, touched, noise_meat, map_meat):
    """The covariance's meat, split: each beam's range noise (``noise_meat``: sum of w J J^T w
    times its range variance) and, when ``with_map``, the map error's per unit variance
    (``map_meat``: as ``registration._map_error_meat``, the bincount over error groups summed in
    ``buffer``, whose rows of three ``touched`` marks, zeroed again on the way out)."""
    for a in range(3):
        for b in range(3):
            noise_meat[a, b] = 0.0
            map_meat[a, b] = 0.0
    columns = keys.shape[1]
    part = np.empty(columns)
    rows_touched = np.empty(weighted.shape[1] * columns * (1 + extra_keys.shape[1]), dtype=np.int64)
    count = 0
    for i in range(weighted.shape[1]):
        w0, w1, w2 = weighted[0, i], weighted[1, i], weighted[2, i]
        if w0 == 0.0 and w1 == 0.0 and w2 == 0.0:
            continue  # not used: adds nothing
        v = range_variance[i]
        for a in range(3):
            for b in range(3):
                noise_meat[a, b] += weighted[a, i] * v * weighted[b, i]
        if not with_map:
            continue
        if parts == 2:  # (axis, k): the shared 2D shift reaches the row through its normal
            for a in range(2):
                for k in range(3):
                    part[a * 3 + k] = normal[a, i] * weighted[k, i]
        else:
            for k in range(3):
                part[k] = weighted[k, i]
        m = index[i]
        weight = key_weight[m]
        for column in range(columns):
            key = keys[m, column]
            row = key // 3
            if not touched[row]:
                touched[row] = True
                rows_touched[count] = row
                count += 1
            buffer[key] += part[column] * weight
        if extra[m]:
            for g in range(extra_keys.shape[1]):
                weight = extra_weights[m, g]
                for column in range(columns):
                    key = extra_keys[m, g, column]
                    row = key // 3
                    if not touched[row]:
                        touched[row] = True
                        rows_touched[count] = row
                        count += 1
                    buffer[key] += part[column] * weight
    for j in range(count):
        row = rows_touched[j]
        base = 3 * row
        for a in range(3):
            for b in range(3):
                map_meat[a, b] += buffer[base + a] * buffer[base + b]
        buffer[base] = buffer[base + 1] = buffer[base + 2] = 0.0
        touched[row] = False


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
    laser, scale, index = np.ones((2, 1)), np.ones(1), np.zeros(1, dtype=np.intp)
    rows, values, flags = np.zeros((11, 1)), np.zeros((3, 1)), np.zeros((5, 1), dtype=bool)
    for lookup in (np.zeros(0, dtype=np.int32), np.zeros(1, dtype=np.int32)):
        linearize(laser, scale, 0.0, 0.0, 0.0, 0.1, lookup, 1, 0.0, 0.0, 1.0, index, table, np.zeros(2, bool), 0.0,
                  1.0, rows, values[0], values[1], values[2], flags[0], flags[1], flags[2])
    weighted, small = np.zeros((3, 1)), np.zeros((5, 3, 3))
    weigh(rows, values[0], values[2], flags[0], flags[1], flags[2], True, 9.0, np.ones(3), flags[3], flags[4],
          weighted, small[0], small[1], np.zeros(3), np.zeros(3), small[2], np.zeros(3, bool), small[3])
    for parts in (1, 2):
        columns = 3 * parts
        covariance_meat(weighted, values[1], rows[:2], index, True, parts, np.zeros((2, columns), dtype=np.intp),
                        np.zeros(2), np.zeros(2, bool), np.zeros((2, 1, columns), dtype=np.intp), np.zeros((2, 1)),
                        np.zeros(columns), np.zeros(parts, bool), small[4], np.zeros((3, 3)))
    _warm = True
