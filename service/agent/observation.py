"""Observation and action of the original agent, in the target frame T_k (method decisions §1, §6).

Pure functions shared by the training environment (`service.agent.env`) and the planners
(`service.agent.rollout`), so that what the actor sees and does is the same in both.

Observation (20,) float32, every component in [-1, 1]:

==========  ====  ==========================================================================================
index       size  content
==========  ====  ==========================================================================================
0:7         7     joint angles, 2 (q - lower) / (upper - lower) - 1 (robot limits)
7:10        3     tool position in T_k divided by POS_SCALE (= -(vector to k) / POS_SCALE), clipped to [-1, 1];
                  with the "approach" extension relative to the chosen approach's aim point (T_k moved by
                  `scripted.Approach.aim`, same axes; `extension.scene_view`)
10:14       4     tool quaternion in T_k, scalar-last, sign fixed so that w >= 0 (q and -q are one rotation)
14          1     d: tanh(|p - k| / D_NORM) (fine resolution near k; D_NORM as in the reward)
15          1     alpha: (alpha - pi/2) / (pi/2), alpha = angle(z_tool, v_b1); 0 is the ideal cutting angle
16:19       3     v_b2 (main branch direction) in T_k
19          1     collision: 1 if the previous move was rejected (collision, or no valid IK), else 0
20:        ..    optional per-scene extension (`EXTENSIONS`; an actor's `obs_extension`), computed once per
                  scene by `service.agent.extension.scene_extension`:
                  "fan" (36): 2 free / FAN_RANGE - 1 per ray of `service.scene.features.clearance_fan`;
                  "approach" (7): the cutting approach `scripted.choose_approach` picks for the scene, as the
                  unit direction from k to the pre-cut point (3) and the preferred cutting orientation (4),
                  both in T_k (`approach_features`)
==========  ====  ==========================================================================================

The extensions are optional deviations from the paper's 20-D observation (docs/agent-v2.md §4, §6, §7): the
demonstrator chooses its cutting approach by the clearance and reachability around k, which the 20 values do
not show. The fan (what the clearance is) did not help at the behaviour-cloning stage; the approach (what the
demonstrator made of it) is ablated in docs/agent-v2.md §7.

Action (7,) in T_k: dp = action[0:3] is a displacement clipped to [-1, 1]^3 and scaled by LAMBDA
(p' = p + LAMBDA dp); action[3:7] is a target orientation in T_k, normalised here and reached by SLERP
with parameter GAMMA per step (q' = SLERP(q, q_target, GAMMA)). The position part is expressed in T_k's
axes, so "+x" always means "toward the robot" and "+z" always means "along the peduncle".
"""
from __future__ import annotations

import math

import numpy as np

from service.scene.features import FAN_AZIMUTHS, FAN_HEIGHTS, FAN_RANGE, clearance_fan
from service.scene.frames import TargetFrame
from service.scene.geometry import normalize, z_axis
from service.sim.reward import D_NORM, cutting_angle

OBS_DIM = 20
FAN_DIM = FAN_AZIMUTHS * len(FAN_HEIGHTS)
APPROACH_DIM = 7
EXTENSIONS = {"none": 0, "fan": FAN_DIM, "approach": APPROACH_DIM}
"""Observation extensions by name -> their length."""
EXT_OBS_DIM = OBS_DIM + FAN_DIM
ACT_DIM = 7

LAMBDA = 0.03
"""Step size (m): the largest displacement along each T_k axis per step (|dp_i| <= 1)."""
GAMMA = 0.3
"""SLERP parameter per step toward the target orientation (0.7^10 = 3% of a rotation is left after 10 steps)."""
POS_SCALE = 0.5
"""Length (m) that scales the tool position in T_k; the Panda's reach is ~0.85 m, scenes put k within it."""
QUAT_EPS = 1e-3
"""Action quaternions with a norm below this are degenerate (see `action_to_world`)."""

# Observation slices, for readers of the vector (the scripted policy, tests).
JOINTS = slice(0, 7)
POS = slice(7, 10)
QUAT = slice(10, 14)
DIST = 14
ALPHA = 15
VB2 = slice(16, 19)
COLLISION = 19
FAN = slice(OBS_DIM, EXT_OBS_DIM)

CUT_QUAT_LOCAL = np.array([0.0, -math.sqrt(0.5), 0.0, math.sqrt(0.5)])
"""Nominal cutting orientation in T_k: a -90 deg turn about T_k's y, so z_tool = -x (orthogonal to v_b1,
pointing away from the robot) and x_tool = +z (along the peduncle)."""


def canonical_quat(q: np.ndarray) -> np.ndarray:
    """Unit quaternion with w >= 0 (the same rotation; removes the q / -q ambiguity)."""
    q = normalize(q)
    return -q if q[3] < 0 else q


def obs_dim(extension: str = "none") -> int:
    """Length of the observation with the named extension (`EXTENSIONS`)."""
    if extension not in EXTENSIONS:
        raise ValueError(f"unknown observation extension {extension!r}; known: {sorted(EXTENSIONS)}")
    return OBS_DIM + EXTENSIONS[extension]


def extension_of(dim: int) -> str:
    """The extension of an observation of length `dim` (actors saved before `obs_extension` was recorded)."""
    for name, n in EXTENSIONS.items():
        if OBS_DIM + n == dim:
            return name
    raise ValueError(f"no observation extension gives {dim} inputs")


def fan_features(scene, frame: TargetFrame) -> np.ndarray:
    """(FAN_DIM,) float32 in [-1, 1]: the scene's clearance fan as observed (1 = free over FAN_RANGE)."""
    return (2.0 * clearance_fan(scene, frame) / FAN_RANGE - 1.0).astype(np.float32)


def approach_features(direction: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(APPROACH_DIM,) float32 in [-1, 1]: a cutting approach as observed, its unit direction (3,) from k to the
    pre-cut point and its preferred cutting orientation (4,, scalar-last), both in T_k."""
    return np.concatenate([normalize(np.asarray(direction, float)),
                           canonical_quat(np.asarray(roll, float))]).astype(np.float32)


def observe(world, q: np.ndarray, collision: bool, frame: TargetFrame | None = None,
            extra: np.ndarray | None = None) -> np.ndarray:
    """The observation at configuration q of `world`'s scene (table in the module docstring): (20,), or
    (20 + len(extra),) when `extra` (the scene's extension, `service.agent.extension.scene_extension`) is given.

    `frame`: the frame the tool pose is observed in, T_k (`scene_frame(world.scene)`, the default) or, with the
    "approach" extension, T_k moved to the aim point (`extension.scene_view`); d and alpha are always to k and v_b1.
    """
    from service.scene.frames import scene_frame

    scene = world.scene
    frame = frame or scene_frame(scene)
    spec = world.spec
    q = np.asarray(q, float)
    lo, hi = spec.lower_array, spec.upper_array
    pose = world.fk(q)
    p_local = frame.point_to_local(pose.position)
    q_local = canonical_quat(frame.quat_to_local(pose.quaternion))
    d = float(np.linalg.norm(pose.position - scene.k))
    alpha = cutting_angle(z_axis(pose.quaternion), scene.v_b1)
    obs = np.empty(OBS_DIM + (0 if extra is None else len(extra)), dtype=np.float32)
    obs[JOINTS] = 2.0 * (q - lo) / (hi - lo) - 1.0
    obs[POS] = np.clip(p_local / POS_SCALE, -1.0, 1.0)
    obs[QUAT] = q_local
    obs[DIST] = math.tanh(d / D_NORM)
    obs[ALPHA] = (alpha - math.pi / 2) / (math.pi / 2)
    obs[VB2] = frame.vector_to_local(scene.v_b2)
    obs[COLLISION] = 1.0 if collision else 0.0
    if extra is not None:
        obs[OBS_DIM:] = extra
    return obs


def action_quat_local(action: np.ndarray, hold: np.ndarray | None = None) -> np.ndarray:
    """The action's target orientation in T_k, unit length.

    Fallback for a degenerate quaternion (norm < QUAT_EPS, e.g. an all-zero action): `hold` (the current
    tool orientation in T_k, i.e. "do not rotate") when given, else the nominal cutting orientation
    CUT_QUAT_LOCAL. Both keep the step well defined instead of dividing by ~0.
    """
    qa = np.asarray(action, float)[3:7]
    if float(np.linalg.norm(qa)) < QUAT_EPS:
        return normalize(hold) if hold is not None else CUT_QUAT_LOCAL.copy()
    return normalize(qa)


def action_to_world(frame: TargetFrame, action: np.ndarray, hold: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """7-D action in T_k -> (dp_world (3,), q_target_world (4,)) for `World.execute(q, dp, q_t, LAMBDA, GAMMA)`.

    dp is clipped to [-1, 1]^3 in T_k (not yet multiplied by LAMBDA; `World.execute` does that);
    the quaternion is normalised, with the fallback of `action_quat_local` (`hold` is in T_k).
    """
    a = np.asarray(action, float)
    dp_world = frame.vector_to_world(np.clip(a[:3], -1.0, 1.0))
    q_world = normalize(frame.quat_to_world(action_quat_local(a, hold)))
    return dp_world, q_world


def tool_pos_local(obs: np.ndarray) -> np.ndarray:
    """Tool position in T_k (m) read back from an observation (exact unless it was clipped)."""
    return np.asarray(obs[POS], float) * POS_SCALE
