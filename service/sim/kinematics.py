"""Batched forward kinematics of the tool origin, read from the robot's URDF (the file PyBullet loads).

`World.fk` asks PyBullet one configuration at a time (~70 us: seven joint resets and a link-state query). Pricing
a shortcut needs the tool positions of hundreds of configurations along a segment, so `ToolChain` computes them
all at once with NumPy from the same URDF: the joints from the base link to the tool link (origin xyz/rpy, axis;
revolute and fixed joints), with the base at the world origin as `World` loads it: about ten times faster for 300
configurations. It agrees with `World.fk` to 1e-6 m (PyBullet reports float32; tests/test_sim.py); PyBullet stays
the reference wherever a result is judged.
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
    """Joints from the base to the tool link, in order: each a fixed origin transform (4, 4) and, for the arm's
    revolute joints, the index of its coordinate in q and its unit axis (3,)."""

    origins: tuple[np.ndarray, ...]
    q_index: tuple[int | None, ...]
    axes: tuple[np.ndarray | None, ...]

    def positions(self, qs: np.ndarray) -> np.ndarray:
        """Tool-origin positions (n, 3) of configurations qs (n, dof), in the world frame."""
        qs = np.atleast_2d(np.asarray(qs, float))
        n = len(qs)
        rot = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        pos = np.zeros((n, 3))
        for origin, idx, axis in zip(self.origins, self.q_index, self.axes):
            pos = pos + rot @ origin[:3, 3]
            rot = rot @ origin[:3, :3]
            if idx is not None:
                rot = rot @ _axis_rotations(axis, qs[:, idx])
        return pos


def _axis_rotations(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rodrigues' rotations about the unit `axis` (3,) by `angles` (n,). -> (n, 3, 3)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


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
    origins, q_index, axes = [], [], []
    for joint in reversed(chain):
        el = joint.find("origin")
        xyz = [float(v) for v in (el.get("xyz", "0 0 0") if el is not None else "0 0 0").split()]
        rpy = [float(v) for v in (el.get("rpy", "0 0 0") if el is not None else "0 0 0").split()]
        origin = np.eye(4)
        origin[:3, :3], origin[:3, 3] = _rpy_matrix(*rpy), xyz
        origins.append(origin)
        kind, name = joint.get("type"), joint.get("name")
        if kind == "fixed":
            q_index.append(None)
            axes.append(None)
        elif kind in ("revolute", "continuous") and name in spec.joint_names:
            axis = np.array([float(v) for v in joint.find("axis").get("xyz").split()])
            q_index.append(spec.joint_names.index(name))
            axes.append(axis / np.linalg.norm(axis))
        else:
            raise ValueError(f"{spec.name}: joint {name!r} ({kind}) on the tool chain is not an arm joint")
    return ToolChain(tuple(origins), tuple(q_index), tuple(axes))
