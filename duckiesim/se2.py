"""SE(2) poses and angles: the one place where planar geometry is written down.

Poses are (x, y, yaw) with yaw wrapped to [-pi, pi). ``a_T_b`` maps points from frame b into
frame a; ``compose(a_T_b, b_T_c) == a_T_c``.
"""

from __future__ import annotations

import math

import numpy as np


_TWO_PI = 2.0 * math.pi


def wrap_angle(angle):
    """Wrap an angle (scalar or array) to [-pi, pi)."""
    if isinstance(angle, float):  # (np.float64 too) Python's float modulo is numpy's, without an array
        return (float(angle) + math.pi) % _TWO_PI - math.pi
    wrapped = (np.asarray(angle, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


def compose(a_T_b, b_T_c) -> np.ndarray:
    """a_T_c = a_T_b * b_T_c for (x, y, yaw) poses."""
    ax, ay, ayaw = a_T_b
    bx, by, byaw = b_T_c
    c, s = np.cos(ayaw), np.sin(ayaw)
    return np.array([ax + c * bx - s * by, ay + s * bx + c * by, wrap_angle(ayaw + byaw)])


def compose_jacobian(a_T_b, b_T_c) -> np.ndarray:
    """(3, 3) d compose(a_T_b, b_T_c) / d a_T_b, for a fixed b_T_c (a base pose's to its laser's)."""
    bx, by = float(b_T_c[0]), float(b_T_c[1])
    c, s = math.cos(a_T_b[2]), math.sin(a_T_b[2])
    return np.array([[1.0, 0.0, -s * bx - c * by], [0.0, 1.0, c * bx - s * by], [0.0, 0.0, 1.0]])


def inverse(a_T_b) -> np.ndarray:
    """b_T_a from a_T_b."""
    x, y, yaw = a_T_b
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([-c * x - s * y, s * x - c * y, wrap_angle(-yaw)])


def between(a_T_b, a_T_c) -> np.ndarray:
    """b_T_c: the pose of c seen from b."""
    return compose(inverse(a_T_b), a_T_c)


def transform_points(a_T_b, points_b: np.ndarray) -> np.ndarray:
    """Map (N, 2) points from frame b into frame a."""
    x, y, yaw = a_T_b
    c, s = np.cos(yaw), np.sin(yaw)
    rotation = np.array([[c, -s], [s, c]])
    return np.asarray(points_b, dtype=float) @ rotation.T + np.array([x, y])


def to_matrix(a_T_b) -> np.ndarray:
    """3x3 homogeneous matrix of a pose."""
    x, y, yaw = a_T_b
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def from_matrix(matrix: np.ndarray) -> np.ndarray:
    """(x, y, yaw) from a 3x3 planar or 4x4 spatial homogeneous matrix (rotation about z)."""
    matrix = np.asarray(matrix, dtype=float)
    translation = matrix[:2, -1]
    return np.array([translation[0], translation[1], wrap_angle(np.arctan2(matrix[1, 0], matrix[0, 0]))])


def to_matrix4(a_T_b) -> np.ndarray:
    """4x4 homogeneous matrix of a planar pose (z = 0), as kiss-icp wants."""
    matrix = np.eye(4)
    matrix[:2, :2] = to_matrix(a_T_b)[:2, :2]
    matrix[:2, 3] = a_T_b[:2]
    return matrix


def yaw_to_quaternion(yaw) -> np.ndarray:
    """(qx, qy, qz, qw) of a rotation about z; works on arrays of yaw."""
    half = 0.5 * np.asarray(yaw, dtype=float)
    zeros = np.zeros_like(half)
    return np.stack([zeros, zeros, np.sin(half), np.cos(half)], axis=-1)


def yaw_of_quaternion(x: float, y: float, z: float, w: float) -> float:
    """``quaternion_to_yaw`` for one quaternion, in floats (per scan, per message: no arrays)."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quaternion_to_yaw(quaternion) -> np.ndarray:
    """Yaw of (qx, qy, qz, qw) quaternions (any roll/pitch is ignored)."""
    q = np.asarray(quaternion, dtype=float)
    qx, qy, qz, qw = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
