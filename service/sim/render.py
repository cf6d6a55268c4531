"""Headless pictures of a scene (PyBullet TinyRenderer) from two viewpoints, with a plan's tool path."""
from __future__ import annotations

import io

import numpy as np
import pybullet
from PIL import Image, ImageDraw

from service.scene.models import Scene
from service.sim.world import World, interpolate

WIDE_VIEW = {"yaw": 50.0, "pitch": -25.0, "distance": 1.1}
"""Over the robot's shoulder, looking between the base and k."""
CLOSE_UP_ANGLE = np.deg2rad(60.0)
"""The close-up looks at k from the robot's side, turned this far about z so the arm does not hide k."""


def _project(points: np.ndarray, view: np.ndarray, proj: np.ndarray, w: int, h: int) -> np.ndarray:
    """World points (N, 3) -> pixel coordinates (N, 2) with PyBullet's column-major matrices."""
    hom = np.c_[points, np.ones(len(points))]
    clip = hom @ view @ proj
    ndc = clip[:, :3] / clip[:, 3:4]
    return np.c_[(ndc[:, 0] + 1) * 0.5 * w, (1 - ndc[:, 1]) * 0.5 * h]


def _wide_view(c, scene: Scene):
    v = WIDE_VIEW
    return c.computeViewMatrixFromYawPitchRoll(list(0.6 * scene.k), v["distance"], v["yaw"], v["pitch"], 0, 2)


def _close_up_view(c, scene: Scene):
    toward_robot = -scene.k[:2] / max(np.linalg.norm(scene.k[:2]), 1e-6)
    cs, sn = np.cos(CLOSE_UP_ANGLE), np.sin(CLOSE_UP_ANGLE)
    side = np.array([cs * toward_robot[0] - sn * toward_robot[1], sn * toward_robot[0] + cs * toward_robot[1]])
    eye = scene.k + np.r_[0.3 * side, 0.12]
    return c.computeViewMatrix(list(eye), list(scene.k), [0, 0, 1])


def render_png(scene: Scene, joint_path: list[list[float]] | None = None, width: int = 640,
               height: int = 480) -> bytes:
    """PNG bytes: the two views side by side; the robot at the plan's last waypoint (else the start),
    the tool path in blue, k in red."""
    with World(scene, visual=True) as world:
        c = world.client
        q_show = joint_path[-1] if joint_path else scene.start_joints
        world.robot.set(np.asarray(q_show, float))
        tool = []
        if joint_path and len(joint_path) > 1:
            for a, b in zip(joint_path[:-1], joint_path[1:]):
                tool.extend(world.fk(q).position for q in interpolate(a, b, 0.05)[:-1])
            tool.append(world.fk(joint_path[-1]).position)
        world.robot.set(np.asarray(q_show, float))
        panels = []
        for view in (_wide_view(c, scene), _close_up_view(c, scene)):
            proj = c.computeProjectionMatrixFOV(60, width / height, 0.02, 5.0)
            _, _, rgb, _, _ = c.getCameraImage(width, height, view, proj, renderer=pybullet.ER_TINY_RENDERER)
            img = Image.fromarray(np.reshape(np.asarray(rgb, np.uint8), (height, width, 4))[:, :, :3])
            draw = ImageDraw.Draw(img)
            vm, pm = np.reshape(view, (4, 4)), np.reshape(proj, (4, 4))
            if len(tool) > 1:
                px = _project(np.asarray(tool), vm, pm, width, height)
                draw.line([tuple(p) for p in px], fill=(30, 90, 255), width=3)
            kx, ky = _project(scene.k[None], vm, pm, width, height)[0]
            draw.ellipse([kx - 4, ky - 4, kx + 4, ky + 4], outline=(255, 0, 0), width=2)
            panels.append(img)
    out = Image.new("RGB", (width * len(panels), height), "white")
    for i, im in enumerate(panels):
        out.paste(im, (i * width, 0))
    buf = io.BytesIO()
    out.save(buf, format="PNG")
    return buf.getvalue()
