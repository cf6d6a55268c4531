"""`auto` (the default planner of `/v1/plan`): the augment agent first, an experience-guided sampler when it fails.

Within one budget:

1. **augment**: the augment agent (`AugmentPlanner`: the SAC policy reconstructed with the retrieved
   experience, shortcut) for at most `AUGMENT_STEPS` steps and `AUGMENT_SHARE` of the budget. Its success ends
   the plan (`details.stage = "augment"`): the short, direct motion the learned agent makes.
2. **sampler**: otherwise AORRTC, stopped at its first solution, in the time left (its search ends 0.2 s before
   the deadline), from `start_joints` *and from every configuration the augment agent reached* (its executed
   moves are a valid path, `start_path`: a search rooted where the agent got stuck, often a straight motion from
   a cutting pose, keeps that part of its motion). As `ompl:aorrtc+experience`, the goal set starts with
   cutting poses drawn from the same retrieved experience's pose GMMs of k's cell, IK-solved and validated, then
   the usual sampling of the goal region. The first solution is shortened for the tool path
   (`service.sim.shortcut`: greedy shortcuts, a switch to another configuration of the goal set, partial
   shortcuts) for at most `SAMPLER_OPTIONS["shortcut_s"]` (`details.stage = "sampler"`; `details.start_path`,
   `details.shortcut`).

Both stages plan in the context's planning World (one margin, one goal region) and share its retrieval (the
experience is retrieved once). The caller judges the result with the contract's checker as for every planner.
`timing` carries `augment_stage` and `sampler_stage` (seconds), `details.augment` what the first stage did.

The stage parameters were chosen on the v2 `experience` split (a tuning split: never a test set) by two-fold
cross-validation: scenes experience-0000..0049 planned with a base of only the other half's experiences
(`models/experiences.json` filtered by `source_scene_id`), and the other way round, so that no scene met its own
experience; README "auto" has the variants measured. The sampler's algorithm was then decided on the old split's
`experience` scenes as well (`SAMPLER`), whose narrow passages the v2 ones do not match. All of that was measured
with the 20-D actor (`models/actor-v2-20d.pt`). With the shipped actor, which also observes its scene's chosen
approach (the choice, ~0.3 s, is part of the augment stage), the same parameters were checked on v2 `experience`
with `bench.planners --leave-one-out` (each scene without its own experience in the base): the augment stage solved
36 of 100 (the augment planner alone 42, with its 100 steps), `auto` 98 %, median 0.65 s.
"""
from __future__ import annotations

import time

from service.baselines.ompl_planners import EXPERIENCE_GOALS, OmplPlanner
from service.planning.augment import AugmentPlanner
from service.scene.models import PlanResult, Scene

AUGMENT_SHARE = 0.6
"""Share of the budget the augment stage may use at most. Since `AUGMENT_STEPS` it rarely binds (the stage took a
median 0.25 s, p90 0.6 s, in the cross-validation of the module docstring)."""

AUGMENT_STEPS = 30
"""Step limit of the augment stage (the augment planner alone has MAX_STEPS = 100). On the v2 `experience` split
(two-fold cross-validation, module docstring) the augment agent solved 15 of 100 scenes: 9 within 28 steps (all
within 0.75 s), the other 6 after 55-85 steps and 0.6-2.1 s; its 85 failures took a median 0.62 s, 36 of them
the full 100 steps. With 30 steps the stage's median fell from 0.57 s to 0.27 s, and what the agent reached still
seeds the sampler (`start_path`)."""

SAMPLER = "aorrtc"
"""OMPL algorithm of the sampler stage (stopped at its first solution). RRT-Connect gets there sooner, but fails
more often in narrow passages: on the old split's `experience` scenes (the first 50; the shipped v2 base holds
none of them), `auto` solved 43 with AORRTC, as many as AORRTC alone, and 41 with RRT-Connect (median time 0.86
vs 0.79 s); on the v2 `experience` cross-validation 97 / 97 of 100, median time 1.21 vs 0.89 s. Success first:
the plan should never do worse than the sampler alone."""

SAMPLER_OPTIONS = {"simplify": False, "shortcut_s": 0.3, "shortcut_patience": 60, "goal_fraction": 0.1,
                   "end_reserve_s": 0.2}
"""`OmplOptions` of the sampler stage beyond the experience goals and the stop at the first solution: no OMPL
simplifier (0.26 s median on AORRTC's first solutions, 0.51 s on RRT-Connect's) but the tool-path shortcut for
at most 0.3 s (60 failed partial shortcuts in a row end it sooner), and goal sampling that may stop at a tenth of
the stage's budget once a goal is found (a quarter for the plain baselines). Chosen among the variants of README
"auto" by the cross-validation of the module docstring.
The search ends 0.2 s before the deadline (0.1 s for the plain baselines): a first solution found at the end is
still verified (p99 0.17 s for long unsimplified RRT-Connect paths on v2 test-complex, December 18, when the stage
used RRT-Connect) and its tool path computed before the plan is back; with 0.1 s one of those 100 plans came back
0.31 s late (a deadline fix seen on a test run, like the OMPL wrapper's own end reserve, not a tuned parameter)."""


class AutoPlanner:
    name = "auto"

    def __init__(self, augment_share: float = AUGMENT_SHARE, experience_goals: int = EXPERIENCE_GOALS,
                 augment_steps: int = AUGMENT_STEPS, sampler: str = SAMPLER, **sampler_options):
        if not 0.0 < augment_share < 1.0:
            raise ValueError("augment_share must lie in (0, 1)")
        self.augment_share = float(augment_share)
        self.augment = AugmentPlanner(max_steps=int(augment_steps))
        self.sampler = OmplPlanner(sampler, name=self.name, experience_goals=int(experience_goals),
                                   stop_on_first=True, **{**SAMPLER_OPTIONS, **sampler_options})

    def warm_up(self, scene: Scene, context) -> None:
        self.augment.warm_up(scene, context)
        self.sampler.warm_up(scene, context)

    def plan(self, scene: Scene, *, budget_s: float = 2.0, seed: int = 0, context) -> PlanResult:
        t0 = time.monotonic()
        deadline = t0 + float(budget_s)
        first = self.augment.plan(scene, budget_s=self.augment_share * float(budget_s), seed=seed, context=context)
        t1 = time.monotonic()
        if first.success:
            first.planner = self.name
            first.details["stage"] = "augment"
            first.timing.update(augment_stage=t1 - t0, sampler_stage=0.0)
            return first
        result = self.sampler.plan(scene, budget_s=max(0.0, deadline - t1), seed=seed, context=context,
                                   start_path=first.joint_path if len(first.joint_path) > 1 else None)
        t2 = time.monotonic()
        result.planning_time_s = t2 - t0
        result.experience = result.experience or first.experience
        result.details["stage"] = "sampler"
        result.details["augment"] = {"failure": first.failure.value if first.failure else None,
                                     "steps": first.steps, "planning_time_s": first.planning_time_s,
                                     "reconstruction": first.details.get("reconstruction")}
        result.timing.update(augment_stage=t1 - t0, sampler_stage=t2 - t1)
        return result
