"""The paper's five reward terms (§3.2.3) with the signs of method decisions §2: all are penalties.

r_distance = -(d / D_NORM)^2 / 2   (d normalised by D_NORM, else posture dominates distance)
r_pos      = -(alpha - pi/2)^2     (alpha: angle between z_tool and v_b1)
r_traj     = -sum_i (theta_t^i - theta_{t-1}^i)^2
r_collision = -100 on collision, r_valid = -100 when IK fails
r = lambda_1 r_distance + lambda_2 r_pos + lambda_3 r_traj + r_collision + r_valid, lambda = 1/3.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

D_NORM = 0.1
"""Length (m) that normalises the distance term."""
LAMBDAS = (1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0)
COLLISION_PENALTY = -100.0
INVALID_PENALTY = -100.0


@dataclass(frozen=True)
class RewardTerms:
    distance: float
    pos: float
    traj: float
    collision: float
    valid: float

    @property
    def total(self) -> float:
        l1, l2, l3 = LAMBDAS
        return l1 * self.distance + l2 * self.pos + l3 * self.traj + self.collision + self.valid


def cutting_angle(z_tool: np.ndarray, v_b1: np.ndarray) -> float:
    """alpha = arccos(z . v_b1 / (|z||v_b1|)) in [0, pi]."""
    c = float(np.dot(z_tool, v_b1) / (np.linalg.norm(z_tool) * np.linalg.norm(v_b1)))
    return math.acos(max(-1.0, min(1.0, c)))


def r_distance(d: float) -> float:
    return -0.5 * (d / D_NORM) ** 2


def r_pos(alpha: float) -> float:
    return -((alpha - math.pi / 2) ** 2)


def r_traj(dq: np.ndarray) -> float:
    return -float(np.sum(np.square(dq)))


def reward_terms(d: float, alpha: float, dq: np.ndarray, collision: bool, invalid: bool) -> RewardTerms:
    return RewardTerms(
        distance=r_distance(d),
        pos=r_pos(alpha),
        traj=r_traj(dq),
        collision=COLLISION_PENALTY if collision else 0.0,
        valid=INVALID_PENALTY if invalid else 0.0,
    )
