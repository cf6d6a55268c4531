"""Quaternion and frame helpers over NumPy arrays. Quaternions are scalar-last [x, y, z, w]."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def normalize(q: np.ndarray) -> np.ndarray:
    """(..., 4) -> unit quaternions."""
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a*b of (..., 4) scalar-last quaternions."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, float), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, float), -1, 0)
    return np.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ], axis=-1)


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, float)
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def slerp(q0: np.ndarray, q1: np.ndarray, t: float) -> np.ndarray:
    """Spherical interpolation from q0 (t=0) to q1 (t=1) along the shorter arc. (4,), (4,) -> (4,)."""
    q0, q1 = normalize(q0), normalize(q1)
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        return normalize(q0 + t * (q1 - q0))
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    s = np.sin(theta)
    return (np.sin((1.0 - t) * theta) / s) * q0 + (np.sin(t * theta) / s) * q1


def align_signs(q: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Each quaternion or its negative (the same rotation), whichever lies in q_ref's hemisphere (q . q_ref >= 0).
    (..., 4), (4,) -> (..., 4)."""
    q = np.asarray(q, dtype=float)
    return np.where((q @ q_ref < 0)[..., None], -q, q)


def quat_angle(q0: np.ndarray, q1: np.ndarray) -> float:
    """Rotation angle (rad) between two orientations, in [0, pi]."""
    dot = abs(float(np.dot(normalize(q0), normalize(q1))))
    return 2.0 * float(np.arccos(np.clip(dot, -1.0, 1.0)))


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(4,) or (N, 4) -> (3, 3) or (N, 3, 3)."""
    return Rotation.from_quat(q).as_matrix()


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """(3, 3) or (N, 3, 3) -> scalar-last quaternion(s)."""
    return Rotation.from_matrix(m).as_quat()


def z_axis(q: np.ndarray) -> np.ndarray:
    """Tool approach axis (third column of the rotation) of (..., 4) quaternions."""
    return quat_to_matrix(q)[..., :, 2]


def unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)
