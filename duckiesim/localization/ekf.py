"""Extended Kalman filter on the planar pose [x, y, yaw] of `base_link` in the `map` frame.

Motion is the original's unicycle midpoint model, written in the general odometry form of
Probabilistic Robotics (ch. 5.4): turn ``rot1``, drive ``trans``, turn ``rot2``. The midpoint model
from cmd_vel is the case rot1 = rot2 = w dt / 2, trans = v dt. The measurement is an absolute pose
z = [x, y, yaw] with H = I, given either as a covariance R or as an information matrix R^-1 that may
be rank-deficient (a corridor constrains no motion along its axis).

Every function broadcasts over leading batch dimensions: state (..., 3), cov (..., 3, 3), so many
independent filters can run at once (Monte Carlo, property tests) through the same code.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dgesv as _dgesv
from scipy.linalg.lapack import dsyevd as _dsyevd
from scipy.stats import chi2

from duckiesim import se2
from duckiesim.localization.settings import MotionNoise  # noqa: F401  (the motion model's noise)

YAW = 2


def _floats(values) -> list:
    """A pose or small vector as Python floats (ndarray.tolist is the quick way)."""
    return values.tolist() if isinstance(values, np.ndarray) else [float(v) for v in values]


# --- motion model ---------------------------------------------------------------------------------


def odometry_motion(state, delta) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply a motion delta = (rot1, trans, rot2): returns (new_state, F, V).

    F = d new_state / d state, V = d new_state / d (rot1, trans, rot2), both (..., 3, 3).
    """
    state = np.asarray(state, dtype=float)
    delta = np.asarray(delta, dtype=float)
    x, y, yaw = state[..., 0], state[..., 1], state[..., 2]
    rot1, trans, rot2 = delta[..., 0], delta[..., 1], delta[..., 2]
    heading = yaw + rot1  # the direction of the straight chord driven between the two turns
    c, s = np.cos(heading), np.sin(heading)
    new_state = np.stack(
        np.broadcast_arrays(x + trans * c, y + trans * s, se2.wrap_angle(yaw + rot1 + rot2)), axis=-1
    )
    batch = new_state.shape[:-1]
    F = np.broadcast_to(np.eye(3), batch + (3, 3)).copy()
    F[..., 0, 2] = -trans * s
    F[..., 1, 2] = trans * c
    V = np.zeros(batch + (3, 3))
    V[..., 0, 0] = -trans * s
    V[..., 0, 1] = c
    V[..., 1, 0] = trans * c
    V[..., 1, 1] = s
    V[..., 2, 0] = 1.0
    V[..., 2, 2] = 1.0
    return new_state, F, V


def cmd_vel_delta(v, w, dt) -> np.ndarray:
    """The midpoint model's motion (rot1, trans, rot2) = (w dt / 2, v dt, w dt / 2)."""
    v, w, dt = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (v, w, dt)))
    if np.any(dt < 0.0):
        raise ValueError(f"dt must be >= 0, got {dt}")
    half_turn = 0.5 * w * dt
    return np.stack([half_turn, v * dt, half_turn], axis=-1)


def motion_model(state, v, w, dt) -> np.ndarray:
    """Midpoint unicycle model: x += v dt cos(yaw + w dt/2), y += v dt sin(...), yaw += w dt."""
    return odometry_motion(state, cmd_vel_delta(v, w, dt))[0]


def motion_jacobians(state, v, w, dt) -> tuple[np.ndarray, np.ndarray]:
    """(F, G) of the midpoint model: F = d/d state (..., 3, 3), G = d/d (v, w) (..., 3, 2)."""
    _, F, V = odometry_motion(state, cmd_vel_delta(v, w, dt))
    dt = np.asarray(dt, dtype=float)[..., None]
    # chain rule through (rot1, trans, rot2) = (w dt/2, v dt, w dt/2)
    G = np.stack([dt * V[..., :, 1], 0.5 * dt * (V[..., :, 0] + V[..., :, 2])], axis=-1)
    return F, G


def odometry_delta(odom_T_prev, odom_T_curr) -> np.ndarray:
    """(rot1, trans, rot2) that takes base_link from odom_T_prev to odom_T_curr exactly.

    A backward step is a negative trans with |rot1| <= pi/2, not a half-turn, so reversing does not
    look like a large rotation to the noise model.
    """
    dx, dy, dyaw = between(odom_T_prev, odom_T_curr)
    trans = math.hypot(dx, dy)
    if dx < 0.0:
        trans = -trans
        rot1 = math.atan2(-dy, -dx)
    else:
        rot1 = math.atan2(dy, dx)
    return np.array([rot1, trans, _wrap(dyaw - rot1)])


def _wrap(angle: float) -> float:
    """se2.wrap_angle of one float."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def between(a_T_b, a_T_c) -> tuple[float, float, float]:
    """se2.between of two poses, in floats (the per-scan path calls it twice a scan)."""
    ax, ay, ayaw = _floats(a_T_b)
    cx, cy, cyaw = _floats(a_T_c)
    c, s = math.cos(ayaw), math.sin(ayaw)
    dx, dy = cx - ax, cy - ay
    # compose(inverse(a_T_b), a_T_c), with inverse's yaw wrapped first as se2 does
    return c * dx + s * dy, -s * dx + c * dy, _wrap(_wrap(-ayaw) + cyaw)


# --- prediction ----------------------------------------------------------------------------------


def _symmetrize(cov: np.ndarray) -> np.ndarray:
    return 0.5 * (cov + np.swapaxes(cov, -1, -2))


def _propagate(state, cov, delta, motion_variances, floor) -> tuple[np.ndarray, np.ndarray]:
    new_state, F, V = odometry_motion(state, delta)
    cov = np.asarray(cov, dtype=float)
    motion_cov = (V * motion_variances[..., None, :]) @ np.swapaxes(V, -1, -2)
    new_cov = F @ cov @ np.swapaxes(F, -1, -2) + motion_cov + floor
    return new_state, _symmetrize(new_cov)


def predict(state, cov, v, w, dt, noise: MotionNoise) -> tuple[np.ndarray, np.ndarray]:
    """Predict with cmd_vel (v [m/s], w [rad/s]) held for dt >= 0 s; dt = 0 changes nothing."""
    delta = cmd_vel_delta(v, w, dt)
    variances = noise.motion_variances(delta[..., 0], delta[..., 1], delta[..., 2])
    additive = noise.floor_covariance(dt) + noise.rotation_covariance(delta[..., 0], delta[..., 2], delta[..., 1])
    return _propagate(state, cov, delta, variances, additive)


def predict_from_odometry(
    state, cov, odom_T_prev, odom_T_curr, noise: MotionNoise, *, dt: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Predict with the wheel-odometry motion between two odom poses (x, y, yaw).

    The mean moves by exactly the odometry's relative pose. The noise magnitudes use the midpoint
    split (rot1 = rot2 = dyaw / 2) rather than the chord's own angle, which is ill-defined for tiny
    steps: a 1 um sideways jitter must not count as a quarter turn. Pass dt (s since the previous
    prediction) so that the per-second floor applies.
    """
    if dt < 0.0:
        raise ValueError(f"dt must be >= 0, got {dt}")
    delta = odometry_delta(odom_T_prev, odom_T_curr)
    half_turn = 0.5 * (delta[0] + delta[2])
    state, cov = np.asarray(state, dtype=float), np.asarray(cov, dtype=float)
    if state.shape == (3,) and cov.shape == (3, 3):
        return _predict_one(state, cov, delta, half_turn, noise, float(dt))
    variances = noise.motion_variances(half_turn, delta[1], half_turn)
    additive = noise.floor_covariance(dt) + noise.rotation_covariance(half_turn, half_turn, delta[1])
    return _propagate(state, cov, delta, variances, additive)


def _predict_one(state, cov, delta, half_turn, noise: MotionNoise, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """predict_from_odometry for one filter, in floats: the same model as the batched path
    (MotionNoise.motion_variances, rotation_covariance and floor_covariance of the midpoint split,
    then _propagate), written out for the 3x3 case that runs once a scan (tests check they agree)."""
    rot1, trans, rot2 = _floats(delta)
    half2 = half_turn * half_turn
    trans2 = trans * trans
    var_rot = noise.alpha1 * half2 + noise.alpha2 * trans2  # rot1 and rot2 alike
    var_trans = noise.alpha3 * trans2 + noise.alpha4 * (half2 + half2)
    driven = abs(trans)
    xy = noise.rotation_xy_var_per_rad2 * (half2 + half2) + noise.xy_var_per_m * driven \
        + dt * noise.floor_position_var_per_s
    yaw_noise = noise.yaw_var_per_m * driven + noise.yaw_var_per_rad * (abs(half_turn) + abs(half_turn)) \
        + dt * noise.floor_yaw_var_per_s
    x, y, yaw = _floats(state)
    heading = yaw + rot1
    c, s = math.cos(heading), math.sin(heading)
    a, b = -trans * s, trans * c  # F = I + [[0, 0, a], [0, 0, b], [0, 0, 0]]
    (p00, p01, p02), (p10, p11, p12), (p20, p21, p22) = cov.tolist()
    # F P F^T
    f0 = (p00 + a * p20, p01 + a * p21, p02 + a * p22)
    f1 = (p10 + b * p20, p11 + b * p21, p12 + b * p22)
    m00, m01, m02 = f0[0] + a * f0[2], f0[1] + b * f0[2], f0[2]
    m10, m11, m12 = f1[0] + a * f1[2], f1[1] + b * f1[2], f1[2]
    m20, m21, m22 = p20 + a * p22, p21 + b * p22, p22
    # + V diag(var_rot, var_trans, var_rot) V^T with V = [[a, c, 0], [b, s, 0], [1, 0, 1]], + the additive part
    q00 = a * a * var_rot + c * c * var_trans + xy
    q01 = a * b * var_rot + c * s * var_trans
    q02 = a * var_rot
    q11 = b * b * var_rot + s * s * var_trans + xy
    q12 = b * var_rot
    q22 = var_rot + var_rot + yaw_noise
    n01 = 0.5 * ((m01 + q01) + (m10 + q01))
    n02 = 0.5 * ((m02 + q02) + (m20 + q02))
    n12 = 0.5 * ((m12 + q12) + (m21 + q12))
    new_cov = np.array([[m00 + q00, n01, n02], [n01, m11 + q11, n12], [n02, n12, m22 + q22]])
    return np.array([x + trans * c, y + trans * s, _wrap(yaw + rot1 + rot2)]), new_cov


@dataclass(frozen=True)
class SeedMotion:
    """The original system's prediction, kept for comparison.

    Midpoint model from cmd_vel (now multiplied by dt, which the original forgot) and a constant
    Q = process_variance * I added at every prediction, whatever dt or the motion: the original's
    Q = I per update, deliberately not scaled. The prior is N(initial pose, prior_variance * I).
    """

    process_variance: float = 1.0
    prior_variance: float = 1.0

    def prior_covariance(self) -> np.ndarray:
        return self.prior_variance * np.eye(3)

    def predict(self, state, cov, v, w, dt) -> tuple[np.ndarray, np.ndarray]:
        delta = cmd_vel_delta(v, w, dt)
        new_state, F, _ = odometry_motion(state, delta)
        new_cov = F @ np.asarray(cov, dtype=float) @ np.swapaxes(F, -1, -2) + self.process_variance * np.eye(3)
        return new_state, _symmetrize(new_cov)


# --- correction ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class PoseUpdate:
    """Result of one pose update. When rejected by the gate, state and cov are the prior's."""

    state: np.ndarray  # (..., 3) posterior [x, y, yaw], yaw wrapped
    cov: np.ndarray  # (..., 3, 3)
    innovation: np.ndarray  # (..., 3) z - state with the yaw difference wrapped
    mahalanobis_sq: float | np.ndarray  # innovation' S^-1 innovation (in the constrained subspace)
    accepted: bool | np.ndarray
    gate_threshold: float | np.ndarray  # chi-square bound the d^2 was compared with (inf: no gate)
    dof: int | np.ndarray  # measured degrees of freedom (rank of the information)


@functools.lru_cache(maxsize=64)
def _chi2_bound(probability: float, dof: int) -> float:
    return float(chi2.ppf(probability, dof)) if dof > 0 else math.inf


def update_pose(
    state,
    cov,
    z,
    R=None,
    *,
    information=None,
    gate_probability: float | None = 0.999,
    gate_threshold: float | None = None,
    information_rank: int | None = None,
) -> PoseUpdate:
    """Correct with an absolute pose measurement z = [x, y, yaw] in `map` (H = I).

    Give exactly one of R (measurement covariance, positive definite) or ``information`` (R^-1,
    positive semi-definite; a zero direction is unmeasured and contributes nothing). The update
    is skipped when the innovation's squared Mahalanobis distance exceeds ``gate_threshold`` or,
    if that is None, chi2.ppf(gate_probability, dof); gate_probability=None disables the gate.
    """
    if (R is None) == (information is None):
        raise ValueError("give exactly one of R or information")
    # information_rank: the caller's np.linalg.matrix_rank(information, hermitian=True), when it
    # has the eigenvalues already (see rank_of_eigenvalues); else it is computed here
    if gate_probability is not None and not 0.0 < gate_probability < 1.0:
        raise ValueError(f"gate_probability must be in (0, 1), got {gate_probability}")
    state = np.asarray(state, dtype=float)
    cov = np.asarray(cov, dtype=float)
    z = np.asarray(z, dtype=float)
    if information is not None and state.shape == (3,) and cov.shape == (3, 3) and z.shape == (3,):
        info = np.asarray(information, dtype=float)
        if info.shape == (3, 3):
            if not math.isfinite(float(np.abs(info).sum())):  # any inf or NaN makes the sum so
                raise ValueError("information must be finite")
            return _update_one(state, cov, z, info, gate_probability, gate_threshold, information_rank)
    eye = np.eye(3)

    # Innovation, with the yaw difference taken the short way round.
    innovation = z - state
    innovation[..., YAW] = se2.wrap_angle(z[..., YAW] - state[..., YAW])
    column = innovation[..., None]

    if R is not None:
        R = np.asarray(R, dtype=float)
        if not np.all(np.isfinite(R)):
            raise ValueError("R must be finite; pass an information matrix for unmeasured directions")
        S = cov + R
        S_inv_P = np.linalg.solve(S, cov)
        gain = np.swapaxes(S_inv_P, -1, -2)  # K = P S^-1 = (S^-1 P)' as P and S are symmetric
        mahalanobis_sq = (column * np.linalg.solve(S, column)).sum(axis=(-2, -1))
        measurement_term = gain @ R @ np.swapaxes(gain, -1, -2)
        dof = np.full(mahalanobis_sq.shape, 3, dtype=int)
    else:
        info = np.asarray(information, dtype=float)
        if not np.all(np.isfinite(info)):
            raise ValueError("information must be finite")
        # Information form: posterior cov M = (P^-1 + L)^-1 = P (I + L P)^-1 and gain K = M L; no
        # inverse of L is needed, so a rank-deficient L is fine. K R K' becomes M L M'.
        A = eye + info @ cov
        posterior = np.swapaxes(np.linalg.solve(np.swapaxes(A, -1, -2), cov), -1, -2)
        gain = posterior @ info
        # S^-1 = L - L M L = L (I - K) by the matrix inversion lemma (the limit as R^-1 -> L).
        mahalanobis_sq = (column * (info @ (eye - gain) @ column)).sum(axis=(-2, -1))
        measurement_term = posterior @ info @ np.swapaxes(posterior, -1, -2)
        dof = np.linalg.matrix_rank(info, hermitian=True)

    # Joseph form: symmetric and positive definite by construction, robust to rounding in K.
    I_K = eye - gain
    posterior_cov = _symmetrize(I_K @ cov @ np.swapaxes(I_K, -1, -2) + measurement_term)
    posterior_state = state + (gain @ column)[..., 0]
    posterior_state[..., YAW] = se2.wrap_angle(posterior_state[..., YAW])

    # Chi-square gate on the innovation.
    if gate_threshold is not None:
        threshold = np.full(mahalanobis_sq.shape, float(gate_threshold))
    elif gate_probability is None:
        threshold = np.full(mahalanobis_sq.shape, math.inf)
    else:
        threshold = np.vectorize(lambda d: _chi2_bound(gate_probability, int(d)), otypes=[float])(dof)
    accepted = mahalanobis_sq <= threshold
    posterior_state = np.where(accepted[..., None], posterior_state, state)
    posterior_cov = np.where(accepted[..., None, None], posterior_cov, cov)

    if state.ndim == 1:
        return PoseUpdate(
            posterior_state, posterior_cov, innovation, float(mahalanobis_sq), bool(accepted),
            float(threshold), int(dof),
        )
    return PoseUpdate(posterior_state, posterior_cov, innovation, mahalanobis_sq, accepted, threshold, dof)


_EYE3 = np.eye(3)


_EPS = float(np.finfo(float).eps)


def rank_of_eigenvalues(values) -> int:
    """np.linalg.matrix_rank(A, hermitian=True) of a symmetric 3x3 A from its eigenvalues (the same
    tolerance: 3 eps times the largest magnitude)."""
    magnitudes = [abs(float(value)) for value in values]
    tolerance = max(magnitudes) * 3 * _EPS
    return sum(1 for magnitude in magnitudes if magnitude > tolerance)


def _information_rank(info: np.ndarray) -> int:
    values, _, status = _dsyevd(info, compute_v=0, lower=1)
    return rank_of_eigenvalues(values) if status == 0 else int(np.linalg.matrix_rank(info, hermitian=True))


def gated_mean_update(state, cov, z, information, *, gate_probability: float | None = 0.999,
                      information_rank: int | None = None) -> PoseUpdate:
    """update_pose in information form for one filter, without the posterior covariance (``cov`` of
    the result is None): for a caller that replaces it anyway (ekf_icp's floor, which lifts a fully
    measured posterior to the measurement's own covariance). The gate and the mean are update_pose's."""
    return _update_one(np.asarray(state, dtype=float), np.asarray(cov, dtype=float), np.asarray(z, dtype=float),
                       np.asarray(information, dtype=float), gate_probability, None, information_rank,
                       with_covariance=False)


def _update_one(state, cov, z, info, gate_probability, gate_threshold, dof=None, with_covariance=True) -> PoseUpdate:
    """update_pose in information form for one filter: the same steps as the batched path, with
    LAPACK called directly (numpy's per-call checks cost more than a 3x3 solve)."""
    innovation = z - state
    innovation[YAW] = _wrap(float(z[YAW]) - float(state[YAW]))
    A = _EYE3 + info @ cov
    # posterior M = P (I + L P)^-1 = (A^-T P)^T
    _, _, solved, status = _dgesv(A.T, cov)
    posterior = solved.T if status == 0 else np.swapaxes(np.linalg.solve(A.T, cov), -1, -2)
    gain = posterior @ info
    I_K = _EYE3 - gain
    mahalanobis_sq = float(innovation @ (info @ (I_K @ innovation)))
    if dof is None:
        dof = _information_rank(info)
    posterior_cov = None
    if with_covariance:
        joseph = I_K @ cov @ I_K.T + gain @ posterior.T  # + the measurement term M L M'
        posterior_cov = 0.5 * (joseph + joseph.T)
    posterior_state = state + gain @ innovation
    posterior_state[YAW] = _wrap(float(posterior_state[YAW]))
    if gate_threshold is not None:
        threshold = float(gate_threshold)
    elif gate_probability is None:
        threshold = math.inf
    else:
        threshold = _chi2_bound(gate_probability, dof)
    accepted = mahalanobis_sq <= threshold
    if not accepted:
        posterior_state, posterior_cov = state.copy(), cov.copy() if with_covariance else None
    return PoseUpdate(posterior_state, posterior_cov, innovation, mahalanobis_sq, bool(accepted), threshold, dof)
