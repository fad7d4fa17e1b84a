"""ekf-icp's update for a scan that measures every direction, as one compiled call (numba).

``ekf_icp.EkfIcpLocalizer._fuse`` takes a registration's information to the base's pose, finds
which directions it measures, gates the innovation and, when every direction is measured, keeps
the mean and the measurement's own covariance (its floor). In numpy that is about 30 small 3x3
operations a scan; here one call, with the same LAPACK routines (``dsyevd`` for the directions,
``dgesv`` for the gain) and the same steps (tests/test_ekf_fast_paths.py holds the two equal).
"""

from __future__ import annotations

import math

import numpy as np

from duckiesim.compiled import AVAILABLE
from duckiesim.compiled import jit as _jit

_EPS = float(np.finfo(float).eps)


@_jit
def fuse_fully_measured(state, cov, measured, jacobian, laser_information, thresholds, out_state, out_cov):
    """The update of ``state`` / ``cov`` by a measured base pose ``measured`` whose laser-frame
    information maps through ``jacobian`` (J^T L J). Returns 0 when it does not measure every
    direction (``out_*`` untouched: the caller's general path), 1 when the gate accepts it
    (``out_state``: the posterior mean; ``out_cov``: the measurement's covariance, symmetric), 2 when
    the gate rejects it. ``thresholds[d]``: the gate for d measured degrees of freedom."""
    information = jacobian.T @ laser_information @ jacobian
    values, vectors = np.linalg.eigh(information)
    largest = max(values[2], 1e-300)
    for d in range(3):
        if not values[d] > 1e-9 * largest:
            return 0
    # the rank as np.linalg.matrix_rank(hermitian=True) counts it: 3 eps times the largest magnitude
    tolerance = max(abs(values[0]), abs(values[1]), abs(values[2])) * 3.0 * _EPS
    rank = 0
    for d in range(3):
        rank += abs(values[d]) > tolerance
    innovation = np.empty(3)
    innovation[0], innovation[1] = measured[0] - state[0], measured[1] - state[1]
    innovation[2] = (measured[2] - state[2] + math.pi) % (2.0 * math.pi) - math.pi
    # posterior P (I + L P)^-1 = (A^-T P)^T with A = I + L P, the gain M L
    a = np.eye(3) + information @ cov
    posterior = np.linalg.solve(a.T, cov).T
    gain = posterior @ information
    i_k = np.eye(3) - gain
    mahalanobis_sq = innovation @ (information @ (i_k @ innovation))
    if not mahalanobis_sq <= thresholds[rank]:
        return 2
    moved = state + gain @ innovation
    out_state[0], out_state[1] = moved[0], moved[1]
    out_state[2] = (moved[2] + math.pi) % (2.0 * math.pi) - math.pi
    floor = (vectors / values) @ vectors.T
    for r in range(3):
        for c in range(3):
            out_cov[r, c] = 0.5 * (floor[r, c] + floor[c, r])
    return 1


def warm_up() -> None:
    """Compile or load once, when the localizer is built, not in its first scan."""
    if AVAILABLE:
        fuse_fully_measured(np.zeros(3), np.eye(3), np.zeros(3), np.eye(3), np.eye(3), np.full(4, np.inf),
                            np.zeros(3), np.zeros((3, 3)))
