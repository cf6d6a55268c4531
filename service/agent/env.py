"""Gymnasium environment of the original agent: one picking scene per episode (paper §3.2).

Observation and action: `service.agent.observation` (20-D, longer with a per-scene extension,
`obs_extension`: `service.agent.extension`; 7-D action; both in the target frame T_k, the observed tool position
relative to the chosen approach's aim point with the "approach" extension, `PickEnv.view_for`).

Reward (method decisions §2): the paper's five terms of `service.sim.reward`, all penalties, with
lambda_1..3 = 1/3 and the distance normalised by D_NORM = 0.1 m, computed at the state after the step:
    r = (r_distance + r_pos + r_traj) / 3 + r_collision + r_valid  (+ SUCCESS_BONUS on success).
SUCCESS_BONUS (+50) is this project's addition: none of the paper's terms rewards arriving, and near k the
distance and posture penalties are already ~0.01, too little to make the last centimetres worth it.

Rejected moves (method decisions §2, option 1): a move whose IK fails or whose joint segment collides is
rejected: the arm stays where it is (r_traj = 0), the -100 penalty applies, the observation's collision
flag is set and the episode goes on. The flag is the paper's "collision detection result" but is raised for
an IK rejection too: otherwise the next observation would equal the last one and a deterministic policy
would repeat the refused move until the step limit. Ending the episode on a collision would make crashing
early score better than trying, since every step costs.

Worlds: built by `world_config.build` (default `service.sim.world.PLANNING`: IK refined up to 12 rounds,
1 mm collision margin, the contract's goal region), the factory every planner uses, so training and planning
execute and judge moves identically.

Termination: success, i.e. an accepted move ends in the contract's cutting pose (`World.is_cutting_pose`:
tool within 0.02 m of k and |z_tool . v_b1| <= 0.15). Truncation: after `max_steps` steps (MAX_STEPS = 50
by default; rejected moves count as steps).

World caching: every World of a process shares the process's PyBullet client, and each contact query then
pays for every body in that client (measured here: 0.07 ms per `in_collision` with one 40-obstacle scene
loaded, 4 ms with 100, 27 ms with 300). So the env keeps the last `world_cache` Worlds built (default 1:
rebuilding one costs ~20-50 ms per episode, far less than what hundreds of loaded scenes would cost per
step) and the parsed scenes and target frames of all of them.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import gymnasium as gym
import numpy as np

from service.agent.extension import View, scene_view
from service.agent.observation import ACT_DIM, GAMMA, LAMBDA, action_to_world, obs_dim, observe
from service.lru import LRU
from service.scene.frames import TargetFrame, scene_frame
from service.scene.geometry import z_axis
from service.scene.models import Scene, load_scene
from service.sim.reward import cutting_angle, reward_terms
from service.sim.world import PLANNING, ExecStatus, Execution, World, WorldConfig

MAX_STEPS = 50
"""Default episode length (steps, rejected moves included)."""
SUCCESS_BONUS = 50.0
"""Added to the step reward when the move reaches the cutting pose (ends the episode)."""


def load_scenes(directory: str | Path) -> list[Scene]:
    """Every `*.json` scene of a directory, sorted by file name (a stable order for seeded sampling)."""
    return [load_scene(str(p)) for p in sorted(Path(directory).glob("*.json"))]


def step_reward(world: World, q_prev: np.ndarray, q: np.ndarray, status: ExecStatus) -> tuple[float, dict]:
    """Reward of a move from q_prev that ended at q (q == q_prev when rejected) with `status`.

    Returns (reward without the success bonus, info with the terms, d and alpha at q).
    """
    scene = world.scene
    pose = world.fk(q)
    d = float(np.linalg.norm(pose.position - scene.k))
    alpha = cutting_angle(z_axis(pose.quaternion), scene.v_b1)
    terms = reward_terms(d, alpha, np.asarray(q) - np.asarray(q_prev),
                         collision=status is ExecStatus.collision, invalid=status is ExecStatus.invalid_ik)
    return terms.total, {"d": d, "alpha": alpha, "terms": terms}


def transition_reward(world: World, q: np.ndarray, ex: Execution, success_bonus: float = SUCCESS_BONUS
                      ) -> tuple[float, bool, dict]:
    """Reward of the executed move `ex` from configuration q, whether it reached the cutting pose, and the
    terms: `step_reward` with the arm left at q for a rejected move, plus `success_bonus` on success.
    The one scoring of a move, for training (`PickEnv.step`) and for fusion's candidates alike."""
    q = np.asarray(q, float)
    q_next = np.asarray(ex.q, float) if ex.valid else q
    reward, info = step_reward(world, q, q_next, ex.status)
    success = bool(ex.valid and world.is_cutting_pose(q_next))
    return (reward + success_bonus if success else reward), success, info


class PickEnv(gym.Env):
    """Episodes over `scenes` (a list of `Scene`s, sampled uniformly per episode).

    `reset(options=...)` accepts `scene` (an index into `scenes` or a scene id) and `start_q` (start from
    this configuration instead of the scene's `start_joints`, e.g. for a curriculum).
    """

    metadata = {"render_modes": []}

    def __init__(self, scenes: Sequence[Scene], seed: int | None = None, max_steps: int = MAX_STEPS,
                 world_cache: int = 1, success_bonus: float = SUCCESS_BONUS, world_config: WorldConfig = PLANNING,
                 obs_extension: str = "none"):
        if not scenes:
            raise ValueError("PickEnv needs at least one scene")
        self.scenes = list(scenes)
        self._index = {s.id: i for i, s in enumerate(self.scenes)}
        self.max_steps = int(max_steps)
        self.success_bonus = float(success_bonus)
        self.world_config = world_config
        self.obs_extension = obs_extension
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (obs_dim(obs_extension),), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)
        self._worlds: LRU[str, World] = LRU(max(1, int(world_cache)), on_evict=World.close)
        self._frames: dict[str, TargetFrame] = {}
        self._views: dict[str, View] = {}
        self.extra_obs: np.ndarray | None = None
        self.obs_frame: TargetFrame | None = None
        self.world: World | None = None
        self.frame: TargetFrame | None = None
        self.q: np.ndarray | None = None
        self.steps = 0
        self._seed = seed
        self.np_random, _ = gym.utils.seeding.np_random(seed)

    # -- scene bookkeeping ------------------------------------------------------------------------
    def world_for(self, scene: Scene) -> World:
        return self._worlds.get_or(scene.id, lambda: self.world_config.build(scene))

    def frame_for(self, scene: Scene) -> TargetFrame:
        if scene.id not in self._frames:
            self._frames[scene.id] = scene_frame(scene)
        return self._frames[scene.id]

    def view_for(self, scene: Scene) -> View:
        """The scene's observation extension (None without one) and observation frame, computed once per scene
        (`service.agent.extension.scene_view`)."""
        if scene.id not in self._views:
            self._views[scene.id] = scene_view(self.obs_extension, self.world_for(scene), self.frame_for(scene))
        return self._views[scene.id]

    @property
    def scene(self) -> Scene:
        return self.world.scene

    # -- gym API ----------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        which = options.get("scene")
        if which is None:
            i = int(self.np_random.integers(len(self.scenes)))
        elif isinstance(which, str):
            i = self._index[which]
        else:
            i = int(which)
        scene = self.scenes[i]
        self.world = self.world_for(scene)
        self.frame = self.frame_for(scene)
        self.extra_obs, self.obs_frame = self.view_for(scene)
        start = options.get("start_q")
        self.q = np.asarray(scene.start_joints if start is None else start, float).copy()
        self.steps = 0
        obs = observe(self.world, self.q, False, self.obs_frame, self.extra_obs)
        return obs, {"scene_id": scene.id, "scene_index": i, "q": self.q.copy()}

    def step(self, action):
        assert self.world is not None, "call reset() first"
        dp, q_target = action_to_world(self.frame, action)
        ex = self.world.execute(self.q, dp, q_target, LAMBDA, GAMMA)
        reward, success, info = transition_reward(self.world, self.q, ex, self.success_bonus)
        if ex.valid:
            self.q = np.asarray(ex.q, float).copy()
        self.steps += 1
        terminated = success
        truncated = (not terminated) and self.steps >= self.max_steps
        obs = observe(self.world, self.q, not ex.valid, self.obs_frame, self.extra_obs)
        info.update(status=ex.status.value, success=success, scene_id=self.scene.id, q=self.q.copy())
        return obs, float(reward), terminated, truncated, info

    def close(self) -> None:
        self._worlds.clear()
        self.world = None
