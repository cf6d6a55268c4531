"""The original agent as a planner (registry name "original"): the SAC actor alone in the step loop
(`service.agent.rollout.PolicyRollout` with `policy_chooser`), in the context's planning World.

    result = OriginalPlanner().plan(scene, budget_s=2.0, seed=0, context=PlanContext.local())

Same seed, same plan (the actor's deterministic action; a seeded sample right after a rejected move). A rollout
that fails is followed by up to `restarts` (default `RESTARTS`) rollouts sampling the actor's Gaussian at every step,
along the approach choice's alternatives (`PolicyRollout.run`); the first that reaches is the plan. A plan a restart
won is shortcut as the augment agent's plans are (`service.sim.shortcut.shortcut_result`, in the budget left;
`smooth_restarts`): a sampled rollout wanders (a median 0.93 m of tool path against 0.43 m for the first rollout's
successes on v2 test-complex, December 21 night), while the first rollout's plan stays the actor's own path, the
paper's original agent.
"""
from __future__ import annotations

import time

import numpy as np

from service.agent.extension import warm_up as warm_up_extension
from service.agent.observation import EXTENSIONS, observe
from service.agent.rollout import (MAX_STEPS, PATIENCE, RESTARTS, Chooser, PolicyRollout, check_restarts,
                                   policy_chooser)
from service.agent.scripted import AIMS
from service.scene.models import PlanResult, Scene
from service.sim.shortcut import SMOOTH_RESERVE_S, shortcut_result


class OriginalPlanner:
    """The original agent as a `StepPlanner`. restarts, switch_approach (restarts along the choice's alternatives),
    offset_aims (aim points beside k, `service.agent.scripted.AIMS`; off: k alone): `PolicyRollout.run`;
    smooth_restarts: shortcut a plan a restart won (module docstring)."""

    name = "original"

    def __init__(self, max_steps: int = MAX_STEPS, patience: int = PATIENCE, restarts: int = RESTARTS,
                 switch_approach: bool = True, offset_aims: bool = True, smooth_restarts: bool = True):
        self.max_steps, self.patience, self.restarts = int(max_steps), int(patience), check_restarts(restarts)
        self.switch_approach = bool(switch_approach)
        self.aims = AIMS if offset_aims else AIMS[:1]
        self.smooth_restarts = bool(smooth_restarts)

    def chooser(self, scene: Scene, context) -> tuple[Chooser, None]:
        return policy_chooser(context.policy()), None

    def plan(self, scene: Scene, *, budget_s: float = 2.0, seed: int = 0, context) -> PlanResult:
        t0 = time.monotonic()
        choose, _ = self.chooser(scene, context)
        rollout = PolicyRollout(choose, self.name, self.max_steps, self.patience,
                                obs_extension=context.policy().obs_extension)
        world = context.world(scene)
        result = rollout.run(scene, world, budget_s, seed, restarts=self.restarts,
                             switch_approach=self.switch_approach, aims=self.aims)
        if result.success and result.details.get("attempt", 0) > 0 and self.smooth_restarts:
            shortcut_result(result, world, t0 + float(budget_s) - SMOOTH_RESERVE_S)
            result.planning_time_s = time.monotonic() - t0
            result.timing["total"] = result.planning_time_s
        return result

    def warm_up(self, scene: Scene, context) -> None:
        """Pay the per-process costs (robot loading, first forward pass, what every approach choice shares) before
        the first timed plan."""
        world = context.world(scene)
        policy = context.policy()
        # zeros for the extension (none: zero of them): the first forward pass is what is warmed, and the warm-up
        # scene's approach choice would only cost time here; its shared parts are built (`extension.warm_up`)
        extra = np.zeros(EXTENSIONS[policy.obs_extension], np.float32)
        policy.act(observe(world, np.asarray(scene.start_joints, float), False, extra=extra))
        warm_up_extension(policy.obs_extension, world)
