"""Scripted policy: the environment's sanity check (method decisions §2b) and the demonstrator whose
episodes seed SAC's replay buffer.

It reads only the 20-D observation (so whatever it does, a policy network could do too):
- orientation: target a cutting orientation with z_tool = -x of T_k (orthogonal to v_b1, pointing away
  from the robot): of the N_ROLLS rolls about z_tool, the one nearest to the current orientation (the
  smallest turn); SLERP (GAMMA per step) turns the tool gradually.
- after a rejected move (the observation's flag): back off BACKOFF * LAMBDA toward the robot and head for
  the roll 90 deg further on. The rule is memoryless but sticky: one step turns the tool past the midpoint,
  so the nearest-roll rule keeps the new roll afterwards. (Obstacles are not in the observation, so trying
  another roll is all a policy over it can do once a move was refused.)
- position: go first to a pre-cut point PRE_CUT m from k on the robot side ((PRE_CUT, 0, 0) in T_k), then
  along -x of T_k onto k, so the hand comes in along its own approach axis instead of sweeping sideways
  through the peduncle and the main branch. The final approach starts once the tool is inside a cone
  around T_k's +x axis (lateral offset <= CONE * x + CONE_R) and the tool is nearly in the cutting posture.
- step: the displacement to the current waypoint divided by LAMBDA, scaled down uniformly (not clipped per
  axis) so that its largest component is 1.
"""
from __future__ import annotations

import numpy as np

from service.agent.observation import (ACT_DIM, ALPHA, COLLISION, CUT_QUAT_LOCAL, LAMBDA, QUAT, canonical_quat,
                                       tool_pos_local)
from service.scene.geometry import quat_multiply

PRE_CUT = 0.08
"""Distance (m) of the pre-cut point from k toward the robot."""
CONE = 0.35
"""Slope of the approach cone (lateral offset allowed per metre of x)."""
CONE_R = 0.008
"""Lateral offset (m) allowed at the tip of the cone."""
ALIGN_OK = 0.25
"""|alpha - pi/2| / (pi/2) below which the final approach may start (~22 deg from orthogonal)."""

N_ROLLS = 8
"""Cutting orientations considered: rolls about z_tool every 360 / N_ROLLS deg."""
SWITCH = 2
"""After a rejected move, head for the roll SWITCH candidates further on (90 deg): one SLERP step turns the
tool ~27 deg, past the midpoint to the next candidate, so the nearest-candidate rule then keeps the new roll."""
BACKOFF = 0.5
"""After a rejected move, also step this fraction of LAMBDA back toward the robot (+x of T_k)."""


def _roll(angle: float) -> np.ndarray:
    return np.array([0.0, 0.0, np.sin(angle / 2), np.cos(angle / 2)])


CUT_CHOICES = tuple(canonical_quat(quat_multiply(CUT_QUAT_LOCAL, _roll(2 * np.pi * i / N_ROLLS)))
                    for i in range(N_ROLLS))
"""Cutting orientations in T_k: z_tool = -x, roll i * 45 deg about z_tool (roll 0: x_tool = +z)."""


def nearest_cut(q_local: np.ndarray) -> int:
    """Index of the cutting orientation nearest to q_local (T_k, scalar-last)."""
    return int(np.argmax([abs(float(np.dot(c, q_local))) for c in CUT_CHOICES]))


def waypoint(p: np.ndarray, aligned: bool, pre_cut: float = PRE_CUT) -> np.ndarray:
    """Where to head from tool position p (T_k): k itself once inside the approach cone, else the pre-cut point."""
    lateral = float(np.linalg.norm(p[1:]))
    if aligned and p[0] > -0.005 and lateral <= CONE * max(p[0], 0.0) + CONE_R:
        return np.zeros(3)
    return np.array([pre_cut, 0.0, 0.0])


def scripted_action(obs: np.ndarray, pre_cut: float = PRE_CUT) -> np.ndarray:
    """(20,) observation -> (7,) action in T_k, float32."""
    obs = np.asarray(obs, float)
    p = tool_pos_local(obs)
    q_local = obs[QUAT]
    aligned = abs(float(obs[ALPHA])) <= ALIGN_OK
    step = (waypoint(p, aligned, pre_cut) - p) / LAMBDA
    m = float(np.max(np.abs(step)))
    if m > 1.0:
        step = step / m
    i = nearest_cut(q_local)
    if obs[COLLISION] > 0.5:  # the previous move was rejected: back off and change the roll
        i = (i + SWITCH) % N_ROLLS
        step = np.array([BACKOFF, 0.0, 0.0])
    a = np.empty(ACT_DIM, dtype=np.float32)
    a[:3] = step
    a[3:] = CUT_CHOICES[i]
    return a
