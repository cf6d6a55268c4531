"""The target frame T_k (method decisions §1).

Origin at the operation point k; z along v_b1; x along the component of (robot base - k) orthogonal to z
(toward the robot); y = z x x. If base - k is parallel to z, world x is used instead. Observations, actions
and experiences are expressed in T_k so that what was learnt in one scene transfers to a similar one.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from service.scene.geometry import matrix_to_quat, quat_multiply, quat_to_matrix


@dataclass(frozen=True)
class TargetFrame:
    origin: np.ndarray
    """k in the world frame, (3,)."""
    rotation: np.ndarray
    """Columns are T_k's x, y, z axes in the world frame, (3, 3)."""

    @classmethod
    def from_branch(cls, k: np.ndarray, v_b1: np.ndarray, base: np.ndarray | None = None) -> "TargetFrame":
        k = np.asarray(k, float)
        z = np.asarray(v_b1, float) / np.linalg.norm(v_b1)
        to_base = (np.zeros(3) if base is None else np.asarray(base, float)) - k
        x = to_base - np.dot(to_base, z) * z
        if np.linalg.norm(x) < 1e-6:
            x = np.array([1.0, 0.0, 0.0]) - z[0] * z
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        return cls(origin=k, rotation=np.stack([x, y, z], axis=1))

    @cached_property
    def quaternion(self) -> np.ndarray:
        """(4,) T_k's orientation in the world frame (kept, read-only: every `quat_to_world` needs it)."""
        q = matrix_to_quat(self.rotation)
        q.setflags(write=False)
        return q

    def point_to_local(self, p: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> T_k coordinates (..., 3)."""
        return (np.asarray(p, float) - self.origin) @ self.rotation

    def point_to_world(self, p: np.ndarray) -> np.ndarray:
        return np.asarray(p, float) @ self.rotation.T + self.origin

    def vector_to_local(self, v: np.ndarray) -> np.ndarray:
        return np.asarray(v, float) @ self.rotation

    def vector_to_world(self, v: np.ndarray) -> np.ndarray:
        return np.asarray(v, float) @ self.rotation.T

    def quat_to_local(self, q: np.ndarray) -> np.ndarray:
        """World orientation (..., 4) -> orientation relative to T_k: R_local = R_k^T R_world."""
        return matrix_to_quat(self.rotation.T @ quat_to_matrix(q))

    def quat_to_world(self, q: np.ndarray) -> np.ndarray:
        return quat_multiply(self.quaternion, q)


def scene_frame(scene) -> TargetFrame:
    """T_k of a `Scene`."""
    return TargetFrame.from_branch(scene.k, scene.v_b1)
