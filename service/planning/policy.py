"""The original agent as a planner (registry name "original"): the SAC actor alone in the step loop
(`service.agent.rollout.PolicyRollout` with `policy_chooser`), in the context's planning World.

    result = OriginalPlanner().plan(scene, budget_s=2.0, seed=0, context=PlanContext.local())

Same seed, same plan (the actor's deterministic action; a seeded sample right after a rejected move). A rollout
that fails is followed by up to `restarts` (default `RESTARTS`) rollouts sampling the actor's Gaussian at every step
(`PolicyRollout.run`); the first that reaches is the plan.
"""
from __future__ import annotations

import numpy as np

from service.agent.observation import EXTENSIONS, observe
from service.agent.rollout import (MAX_STEPS, PATIENCE, RESTARTS, Chooser, PolicyRollout, check_restarts,
                                   policy_chooser)
from service.scene.models import PlanResult, Scene


class OriginalPlanner:
    """The original agent as a `StepPlanner`."""

    name = "original"

    def __init__(self, max_steps: int = MAX_STEPS, patience: int = PATIENCE, restarts: int = RESTARTS):
        self.max_steps, self.patience, self.restarts = int(max_steps), int(patience), check_restarts(restarts)

    def chooser(self, scene: Scene, context) -> tuple[Chooser, None]:
        return policy_chooser(context.policy()), None

    def plan(self, scene: Scene, *, budget_s: float = 2.0, seed: int = 0, context) -> PlanResult:
        choose, _ = self.chooser(scene, context)
        rollout = PolicyRollout(choose, self.name, self.max_steps, self.patience,
                                obs_extension=context.policy().obs_extension)
        return rollout.run(scene, context.world(scene), budget_s, seed, restarts=self.restarts)

    def warm_up(self, scene: Scene, context) -> None:
        """Pay the per-process costs (robot loading, first forward pass) before the first timed plan."""
        world = context.world(scene)
        policy = context.policy()
        # zeros for the extension (none: zero of them): the first forward pass is what is warmed, and the warm-up
        # scene's approach choice would only cost time here
        extra = np.zeros(EXTENSIONS[policy.obs_extension], np.float32)
        policy.act(observe(world, np.asarray(scene.start_joints, float), False, extra=extra))
