"""Headless pictures of a scene (PyBullet TinyRenderer) from two viewpoints, with a plan's tool path."""
from __future__ import annotations

import io

import numpy as np
import pybullet
from PIL import Image, ImageDraw

from service.scene.models import Scene
from service.sim.world import World, interpolate

VIEWS = (
    {"yaw": 50.0, "pitch": -25.0, "distance": 1.1},   # over the robot's shoulder
    {"yaw": 140.0, "pitch": -15.0, "distance": 0.4},  # close-up of the operation point from the side
)


def _project(points: np.ndarray, view: np.ndarray, proj: np.ndarray, w: int, h: int) -> np.ndarray:
    """World points (N, 3) -> pixel coordinates (N, 2) with PyBullet's column-major matrices."""
    hom = np.c_[points, np.ones(len(points))]
    clip = hom @ view @ proj
    ndc = clip[:, :3] / clip[:, 3:4]
    return np.c_[(ndc[:, 0] + 1) * 0.5 * w, (1 - ndc[:, 1]) * 0.5 * h]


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
        for i, v in enumerate(VIEWS):
            # The wide view looks between the robot base and k; the close-up looks at k.
            target = scene.k if i == 1 else 0.6 * scene.k
            view = c.computeViewMatrixFromYawPitchRoll(list(target), v["distance"], v["yaw"], v["pitch"], 0, 2)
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
