"""Batched forward kinematics of the tool origin, read from the robot's URDF (the file PyBullet loads).

`World.fk` asks PyBullet one configuration at a time (~70 us: seven joint resets and a link-state query). Pricing
a shortcut needs the tool positions of hundreds of configurations along a segment, so `ToolChain` computes them
all at once with NumPy from the same URDF: the joints from the base link to the tool link (origin xyz/rpy, axis;
revolute and fixed joints), with the base at the world origin as `World` loads it: about thirty times faster for
300 configurations. It agrees with `World.fk` to 1e-6 m (PyBullet reports float32; tests/test_shortcut.py);
PyBullet stays the reference wherever a result is judged.
"""
from __future__ import annotations

import functools
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

from service.scene.robots import RobotSpec


def _rpy_matrix(r: float, p: float, y: float) -> np.ndarray:
    """URDF's fixed-axis roll-pitch-yaw: R = Rz(y) Ry(p) Rx(r). -> (3, 3)."""
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


@dataclass(frozen=True)
class ToolChain:
    """The arm's revolute joints from the base to the tool link, in order: each with the fixed transform (4, 4)
    from the previous joint's frame (fixed joints folded in), the index of its coordinate in q and its unit axis
    (3,) with that axis's cross-product matrix (3, 3); `tip` (3,) is the tool origin in the last joint's frame."""

    origins: tuple[np.ndarray, ...]
    q_index: tuple[int, ...]
    axes: tuple[np.ndarray, ...]
    skews: tuple[np.ndarray, ...]
    tip: np.ndarray

    def positions(self, qs: np.ndarray) -> np.ndarray:
        """Tool-origin positions (n, 3) of configurations qs (n, dof), in the world frame.

        The tool origin is carried from the last joint back to the base, point by point (each joint: its axis
        rotation by Rodrigues' formula, then its origin transform), so only (n, 3) arrays are formed."""
        qs = np.atleast_2d(np.asarray(qs, float))
        v = np.broadcast_to(self.tip, (len(qs), 3))
        for origin, idx, axis, skew in zip(reversed(self.origins), reversed(self.q_index), reversed(self.axes),
                                           reversed(self.skews)):
            c, s = np.cos(qs[:, idx])[:, None], np.sin(qs[:, idx])[:, None]
            v = v * c + (v @ skew.T) * s + np.outer(v @ axis, axis) * (1.0 - c)
            v = v @ origin[:3, :3].T + origin[:3, 3]
        return v

    def path_length(self, qs: np.ndarray) -> float:
        """Tool-origin path length (m) through configurations qs (n, dof), in order."""
        return float(np.sum(np.linalg.norm(np.diff(self.positions(qs), axis=0), axis=1)))


@functools.lru_cache(maxsize=None)
def tool_chain(spec: RobotSpec) -> ToolChain:
    """The chain of `spec.urdf` (relative to pybullet_data, or absolute) from its root to `spec.tool_link`."""
    import pybullet_data

    path = spec.urdf if os.path.isabs(spec.urdf) else os.path.join(pybullet_data.getDataPath(), spec.urdf)
    joints = {j.find("child").get("link"): j for j in ET.parse(path).getroot().iter("joint")}
    chain, link = [], spec.tool_link
    while link in joints:
        chain.append(joints[link])
        link = joints[link].find("parent").get("link")
    origins, q_index, axes, pending = [], [], [], np.eye(4)
    for joint in reversed(chain):
        el = joint.find("origin")
        xyz = [float(v) for v in (el.get("xyz", "0 0 0") if el is not None else "0 0 0").split()]
        rpy = [float(v) for v in (el.get("rpy", "0 0 0") if el is not None else "0 0 0").split()]
        origin = np.eye(4)
        origin[:3, :3], origin[:3, 3] = _rpy_matrix(*rpy), xyz
        pending = pending @ origin  # a fixed joint folds into the next joint's origin (or the tip)
        kind, name = joint.get("type"), joint.get("name")
        if kind == "fixed":
            continue
        if kind not in ("revolute", "continuous") or name not in spec.joint_names:
            raise ValueError(f"{spec.name}: joint {name!r} ({kind}) on the tool chain is not an arm joint")
        axis = np.array([float(v) for v in joint.find("axis").get("xyz").split()])
        origins.append(pending)
        q_index.append(spec.joint_names.index(name))
        axes.append(axis / np.linalg.norm(axis))
        pending = np.eye(4)
    skews = [np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]]) for a in axes]
    return ToolChain(tuple(origins), tuple(q_index), tuple(axes), tuple(skews), pending[:3, 3].copy())
