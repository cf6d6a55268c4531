"""Scene features of the paper's §2 and §3.1.3 (pure geometry over NumPy; no simulator)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SceneFeatures:
    p_obs: float
    """Obstacle volume ratio in the cube Z of side r around k."""
    grid: np.ndarray
    """M_grid: (m, m) uint8 binary obstacle grid seen from the robot-facing half Z0."""
    d_ave: float
    """Mean Manhattan distance (in grid cells) from k's cell to the obstacle cells (inf if none)."""
    hu: np.ndarray
    """(7,) log-scaled Hu moments of M_grid."""
    v_b1: np.ndarray
    """(3,) unit direction of the target branch, world frame."""
    v_b2: np.ndarray
    """(3,) unit direction of the main branch, world frame."""
    is_complex: bool
    """The complexity rule p_obs > p and d_ave < gamma."""
