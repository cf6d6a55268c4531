"""`auto` (the default planner of `/v1/plan`): the augment agent first, an experience-guided sampler when it fails.

Within one budget:

1. **choice**: the cutting approach the augment agent observes (`service.agent.extension.chosen`, the
   demonstrator's `choose_approach`: hand clearance, IK reachability, then dry runs of its step rule in the
   planning World), made first and memoised, so that the agent's first step finds it. It may take `AUTO_CHOICE_SHARE`
   of the budget, never past `stage_end` (where the augment stage ends: `AUGMENT_SHARE` of a 2 s budget; shorter
   budgets keep `SAMPLER_RESERVE_S` for the sampler, down to `AUGMENT_MIN_SHARE`) (`details.choice`: reached,
   dry_runs, truncated).
2. **augment**: where the choice's dry run reached the cutting pose, the augment agent (`AugmentPlanner`: the SAC
   policy reconstructed with the retrieved experience) for at most `AUGMENT_STEPS` steps, until `stage_end`. Its
   success ends the plan (`details.stage = "augment"`): the learned agent's short, direct motion,
   shortened as the sampler's solution is (below; `details.smoothing`). Where the dry run did not reach (a choice
   out of time before a dry run reached included) the agent is not run (`details.augment.skipped`): it imitates
   that step rule, and on the tuning split it solved 3 of the 38 scenes where the step rule's dry run failed, with
   100 steps and 10 s (39 of the 62 where it reached).
3. **demonstration**: where the agent failed but the dry run reached, the dry run is the plan, shortened the same
   way (`details.stage = "demonstration"`): virtual execution in the planning World, each move checked as the
   agent's are, already paid for by the choice.
4. **sampler**: otherwise AORRTC, stopped 0.6 s after its first solution, in the time left (its search ends 0.2 s before
   the deadline), from `start_joints` *and from every configuration of the executed moves*: the agent's where it
   ran, else the dry run's (`start_path`: a search rooted where the motion got stuck, often a straight motion to
   a cutting pose, keeps that part of it). The goal set starts with the choice's cutting configurations (its
   reachable candidates': valid, with a free straight-in; up to 12 per aim point, so they may fill the 8 goals),
   then, as `ompl:aorrtc+experience`, cutting poses drawn from the retrieved experience's pose GMMs of k's cell,
   IK-solved and validated, then the usual sampling of the goal region. The first solution is shortened for the
   tool path (`service.sim.shortcut`: greedy shortcuts, a switch to another configuration of the goal set, partial
   shortcuts) for at most `SAMPLER_OPTIONS["shortcut_s"]` (`details.stage = "sampler"`; `details.start_path`,
   `details.shortcut`).
   Plans of stages 2 and 3 get the same passes, ended after `POLISH_DRAWS` partial shortcuts (`POLISH_S` a safety
   net), their goal set the choice's cutting configurations (`polish`; before December 21 only the greedy pass: on
   v2 `experience`, `--leave-one-out`, the paths of those stages 3-5 % shorter on average, the median time 0.64 ->
   0.83 s with 0.3 s, docs/auto-tuning.md).

Every stage plans in the context's planning World (one margin, one goal region) and they share its retrieval
(the experience is retrieved once). The caller judges the result with the contract's checker as for every
planner. `timing` carries `choice_stage`, `augment_stage`, `demonstration_stage` and `sampler_stage` (seconds),
`details.augment` what the agent did.

The stage parameters were chosen on the v2 `experience` split (a tuning split: never a test set) by two-fold
cross-validation: scenes experience-0000..0049 planned with a base of only the other half's experiences
(`models/experiences.json` filtered by `source_scene_id`), and the other way round, so that no scene met its own
experience; docs/auto-tuning.md has the variants measured. The sampler's algorithm was then decided on the old split's
`experience` scenes as well (`SAMPLER`), whose narrow passages the v2 ones do not match. All of that was measured
with the 20-D actor (`models/actor-v2-20d.pt`) on a fast machine. The choice, the dry-run gate and the
demonstration stage came with the shipped actor, which observes its scene's chosen approach, on a machine about
three times slower, where an unhurried choice takes a median 0.8 s (1.4 s on simple scenes): measured on v2
`experience` with `bench.planners --leave-one-out`, `auto` and AORRTC in one command each (docs/auto-tuning.md).
"""
from __future__ import annotations

import time

from service.agent.extension import chosen
from service.baselines.ompl_planners import EXPERIENCE_GOALS, OmplPlanner
from service.planning.augment import AugmentPlanner
from service.scene.models import PlanResult, Scene
from service.sim.checker import tool_path_length
from service.sim.shortcut import SMOOTH_RESERVE_S, polish_result

AUGMENT_SHARE = 0.6
"""Share of the budget the choice and the augment agent may use together. On a fast machine it rarely bound (the
stage took a median 0.25 s, p90 0.6 s, in the cross-validation of the module docstring); on the slow one 0.4
instead solved 88 against 90 of 100 tuning scenes (docs/auto-tuning.md). Tuned at the 2 s budget; shorter budgets
give the stage less (`stage_end`)."""

SAMPLER_RESERVE_S = 0.8
"""Seconds of the budget the sampler stage keeps where the budget allows (`stage_end`): at 2 s the share binds
(1.2 s either way), at 1 s the choice and the agent get 0.2 s instead of 0.6 s. On v2 `experience`
(`--leave-one-out`, one command per budget, December 24 late night, docs/auto-tuning.md) `auto` with
the share alone solved 97-98 % at 1 s against AORRTC's 100 %: on two scenes a choice that reached nothing took its
0.6 s and left the sampler 0.2 s."""

AUGMENT_MIN_SHARE = 0.2
"""Share of the budget the choice and the agent keep however short the budget (`stage_end`): with none, at 0.5 s
`auto` was the sampler stage alone and solved 94 % of v2 `experience` against 96 % with this share and AORRTC's
97 % (same command)."""


def stage_end(budget_s: float, share: float = AUGMENT_SHARE, sampler_reserve_s: float = SAMPLER_RESERVE_S,
              min_share: float = AUGMENT_MIN_SHARE) -> float:
    """Seconds from the plan's start at which the choice and augment stages end: `share` of the budget, less where
    the sampler would keep under `sampler_reserve_s`, but never under `min_share` of it."""
    return max(min_share * budget_s, min(share * budget_s, budget_s - sampler_reserve_s))


AUTO_CHOICE_SHARE = 0.4
"""Share of the budget the approach choice may use, never past the augment stage's end (`stage_end`): where it is
cut short, the augment agent may still use the stage's rest if a dry run reached, and the sampler gets the rest.
Until December 24, 23:00, the choice had the stage's whole share (0.6); the RL planners' own choice bound is
`service.agent.rollout.CHOICE_SHARE`. A choice that runs long has seldom
found anything: with 0.6, of the 15 choices past 0.8 s on the tuning splits below, 1 reached the cutting pose,
and each of the others left the sampler 0.5-0.8 s. One command per split, 2 s (`runs/s21/cs.sh`, `cs2.sh`, not
committed: `--planners 'auto[choice_share=0.6],auto,auto[choice_share=0.3]'`; v2 `experience` with
`--leave-one-out`, the first 100 v2 `train` scenes, and the 40 + 40 scenes of `pickbrain scenes crops --seed 6 --out
runs/crops-val`): every variant solved 100 % of every split. 0.6 / 0.4 gave the same count of augment,
demonstration and sampler plans on all four (0.3 one demonstration fewer on `experience` and on crops complex) and
the same median tool path (0.398 / 0.399, 0.385, 0.407, 0.324 m); choices past 1.1 s: 10 with 0.6, none with 0.4.
Mean paths differ by the sampler's own clock-bound spread (experience-0063, whose choice no share bounded: 0.321
and 0.749 m). Shorter budgets are bounded by `stage_end` first (up to 1.33 s nothing changes)."""

AUGMENT_STEPS = 30
"""Step limit of the augment stage (the augment planner alone has MAX_STEPS = 100). On the v2 `experience` split
(two-fold cross-validation, module docstring) the augment agent solved 15 of 100 scenes: 9 within 28 steps (all
within 0.75 s), the other 6 after 55-85 steps and 0.6-2.1 s; its 85 failures took a median 0.62 s, 36 of them
the full 100 steps. With 30 steps the stage's median fell from 0.57 s to 0.27 s, and what the agent reached still
seeds the sampler (`start_path`). (Measured before the choice, the gate and the demonstration stage existed.)"""

SAMPLER = "aorrtc"
"""OMPL algorithm of the sampler stage (stopped 0.6 s after its first solution, `SAMPLER_OPTIONS`). RRT-Connect
gets there sooner, but fails more often in narrow passages: on the old split's `experience` scenes (the first 50;
the shipped v2 base holds none of them), `auto` solved 43 with AORRTC, as many as AORRTC alone, and 41 with
RRT-Connect (median time 0.86 vs 0.79 s); on the v2 `experience` cross-validation 97 / 97 of 100, median time 1.21
vs 0.89 s. Success first: the plan should never do worse than the sampler alone."""

SAMPLER_OPTIONS = {"simplify": False, "shortcut_s": 0.3, "shortcut_patience": 60, "goal_fraction": 0.1,
                   "end_reserve_s": 0.2, "improve_s": 0.6}
"""`OmplOptions` of the sampler stage beyond the experience goals and the stop at the first solution: AORRTC goes
on improving its first solution for up to 0.6 s, and not past its search's end less `shortcut_s` (`improve_s`; on
v2 `experience`, `--leave-one-out`, December 21: the sampler stage's tool paths a mean 0.612 -> 0.559 m over its 37
successes, as long as AORRTC's with its whole budget (median 0.471 vs 0.474 m on the scenes both solved; 0.517 m
when stopped at the first), success unchanged, `auto`'s median time 0.72 -> 0.75 s; 0.3 s gave 0.595 m; README
"auto"), no OMPL
simplifier (0.26 s median on AORRTC's first solutions, 0.51 s on RRT-Connect's) but the tool-path shortcut for
at most 0.3 s (60 failed partial shortcuts in a row end it sooner), and goal sampling that may stop at a tenth of
the stage's budget once a goal is found (a quarter for the plain baselines). Chosen among the variants of README
"auto" by the cross-validation of the module docstring.
The search ends 0.2 s before the deadline (0.1 s for the plain baselines): a first solution found at the end is
still verified (p99 0.17 s for long unsimplified RRT-Connect paths on v2 test-complex, December 18, when the stage
used RRT-Connect) and its tool path computed before the plan is back; with 0.1 s one of those 100 plans came back
0.31 s late (a deadline fix seen on a test run, like the OMPL wrapper's own end reserve, not a tuned parameter)."""


POLISH_S = 0.3
"""Time limit (s) of `polish`, a safety net for slow machines since December 24 late night (`POLISH_DRAWS` ends it
first: unlimited by draws, 0.3 s bound 4 of 82 and 7 of 93 polishes on this machine, below; with 60 draws none).
Shortening an augment or demonstration plan with the sampler's passes (the sampler's own first solution keeps
`SAMPLER_OPTIONS["shortcut_s"]`); until December 24 late night within 0.1 s, chosen on v2 `experience`,
`--leave-one-out`, December 21 evening, one command beside AORRTC (docs/auto-tuning.md), on the 61 scenes that all
three variants planned in stage 2 or 3: 0.3 s (the sampler's limit, shipped that morning) gave a mean 0.3854 m,
0.1 s 0.3885 m (longer on 35, shorter on none), the greedy pass alone 0.4051 m; `auto`'s median time 0.68, 0.57 and
0.50 s, success 97 % each. On a slow machine the 0.3 s bound nearly every polish; its last 0.2 s bought 0.8 % of path."""
POLISH_DRAWS: int | None = 60
"""Partial-shortcut draws after which `polish` ends (None: the patience and `POLISH_S` alone), so that where the
deadline and `POLISH_S` do not bind a plan depends on its seed, not on the machine's speed: the 0.1 s limit bound
60 of 82 polishes on v2 `experience` and 55 of 93 on the first 100 v2 `train` scenes. December 24 late night, one
command per split, `runs/s20/autopolish.sh` (not committed: `--planners 'auto,auto[polish_s=0.3,polish_draws=60],
auto[polish_s=0.3,polish_draws=100],auto[polish_s=0.3,polish_draws=150],auto[polish_s=0.3]'`, `--leave-one-out` on
`experience`, `--limit 100` on `train`, 2 s): every variant solved 100 % of both; on the scenes every variant polished
in stage 2 or 3 (82 / 93) the mean tool path was 0.3905 / 0.3914 m with 0.1 s, 0.3907 / 0.3916 m with 60 draws
(polish median 0.078 / 0.065 s, p90 0.111 / 0.121 s), 0.3900 / 0.3909 m with 100, 0.3892 / 0.3898 m with 150 and
0.3884 / 0.3890 m with the patience alone (p90 0.26 / 0.28 s); `auto`'s median time 0.314 / 0.356 s with 0.1 s,
0.292 / 0.341 s with 60 draws."""


class AutoPlanner:
    name = "auto"

    def __init__(self, augment_share: float = AUGMENT_SHARE, sampler_reserve_s: float = SAMPLER_RESERVE_S,
                 choice_share: float = AUTO_CHOICE_SHARE, experience_goals: int = EXPERIENCE_GOALS,
                 augment_steps: int = AUGMENT_STEPS, sampler: str = SAMPLER, demonstration: bool = True,
                 dry_run_gate: bool = True, polish: bool = True, polish_s: float = POLISH_S,
                 polish_draws: int | None = POLISH_DRAWS, augment_restarts: int = 0, **sampler_options):
        """`augment_share`, `sampler_reserve_s`: where the choice and augment stages end (`stage_end`; a
        `sampler_reserve_s` of 0 gives the share alone, as before December 24 late night); `choice_share`: the
        budget's share after which the choice stops with what it has (never past that end); `demonstration`: a dry
        run of the choice that reached the cutting pose is the plan when the agent fails; `dry_run_gate`: the
        augment agent runs only where that dry run reached; `polish`: the augment and demonstration plans are
        shortened as the sampler's are (greedy, goal switching among the choice's cutting configurations, partial
        shortcuts until `polish_draws` were drawn, for at most `polish_s`; else the greedy pass only);
        `augment_restarts`: the augment stage's restarts (`service.agent.rollout`), none by default: where the agent
        fails the dry run is already a plan, and the stages were tuned without them (module docstring)."""
        if not AUGMENT_MIN_SHARE <= augment_share < 1.0:
            raise ValueError(f"augment_share must lie in [{AUGMENT_MIN_SHARE}, 1)")
        if not sampler_reserve_s >= 0.0:
            raise ValueError("sampler_reserve_s must be >= 0 (0: the share alone)")
        self.sampler_reserve_s = float(sampler_reserve_s)
        if not 0.0 < choice_share <= 1.0:
            raise ValueError("choice_share must lie in (0, 1]")
        self.choice_share = float(choice_share)
        if not polish_s > 0.0:
            raise ValueError("polish_s must be positive (polish=False for the greedy pass alone)")
        if polish_draws is not None and polish_draws < 0:
            raise ValueError("polish_draws must be >= 0 (None: no limit but the patience and polish_s)")
        self.polish_draws = None if polish_draws is None else int(polish_draws)
        self.augment_share = float(augment_share)
        self.demonstration, self.dry_run_gate, self.polish = bool(demonstration), bool(dry_run_gate), bool(polish)
        self.polish_s = float(polish_s)
        self.augment = AugmentPlanner(max_steps=int(augment_steps), smooth=False, restarts=augment_restarts)
        self.sampler = OmplPlanner(sampler, name=self.name, experience_goals=int(experience_goals),
                                   stop_on_first=True, **{**SAMPLER_OPTIONS, **sampler_options})

    def warm_up(self, scene: Scene, context) -> None:
        self.augment.warm_up(scene, context)
        self.sampler.warm_up(scene, context)

    def plan(self, scene: Scene, *, budget_s: float = 2.0, seed: int = 0, context) -> PlanResult:
        t0 = time.monotonic()
        deadline = t0 + float(budget_s)
        share_end = t0 + stage_end(float(budget_s), self.augment_share, self.sampler_reserve_s)
        world = context.world(scene)
        # the approach the augment agent observes (memoised: its first step finds it made)
        choice = chosen(world, deadline=min(share_end, t0 + self.choice_share * float(budget_s)))
        timing = {"choice_stage": time.monotonic() - t0, "augment_stage": 0.0, "demonstration_stage": 0.0,
                  "sampler_stage": 0.0}
        details = {"choice": {"reached": choice.reached, "dry_runs": choice.dry_runs,
                              "truncated": choice.truncated}}

        def finish(result: PlanResult, stage: str) -> PlanResult:
            result.planner = self.name
            result.planning_time_s = time.monotonic() - t0
            result.details.update(details, stage=stage, margin_m=world.margin)  # the demonstration stage's too
            result.timing.update(timing, total=result.planning_time_s)
            return result

        first = None
        if choice.reached or not self.dry_run_gate:
            t1 = time.monotonic()
            first = self.augment.plan(scene, budget_s=max(0.0, share_end - t1), seed=seed, context=context)
            if first.success:
                self._shorten(first, world, choice, deadline, seed)
                timing["augment_stage"] = time.monotonic() - t1
                return finish(first, "augment")
            timing["augment_stage"] = time.monotonic() - t1
            details["augment"] = {"failure": first.failure.value if first.failure else None,
                                  "steps": first.steps, "planning_time_s": first.planning_time_s,
                                  "reconstruction": first.details.get("reconstruction")}
        else:
            details["augment"] = {"skipped": "the demonstrator's dry run did not reach the cutting pose"}
        # the dry run ended in the goal region of this World (the memo is keyed by it); checked, not assumed
        if self.demonstration and choice.reached and world.is_cutting_pose(choice.dry_path[-1]):
            t2 = time.monotonic()
            demo = self._demonstration(scene, choice, world, deadline, seed)
            timing["demonstration_stage"] = time.monotonic() - t2
            demo.experience = first.experience  # a reached dry run lets the agent run
            return finish(demo, "demonstration")
        # a search rooted on executed moves keeps them: the agent's where it ran, else the demonstrator's
        moves = first.joint_path if first is not None else (choice.dry_path if choice.dry_path is not None else [])
        t3 = time.monotonic()
        result = self.sampler.plan(scene, budget_s=max(0.0, deadline - t3), seed=seed, context=context,
                                   start_path=moves if len(moves) > 1 else None, goals=choice.cutting_configurations)
        timing["sampler_stage"] = time.monotonic() - t3
        if result.experience is None and first is not None:
            result.experience = first.experience
        return finish(result, "sampler")

    def _shorten(self, result: PlanResult, world, choice, deadline: float, seed: int) -> None:
        """Shortcut an augment or demonstration plan in place: with `polish` as the sampler stage shortens its
        first solution (its patience, for at most `polish_s`), else the augment agent's greedy pass."""
        polish_result(result, world, deadline - SMOOTH_RESERVE_S, self.polish_s if self.polish else 0.0,
                      goals=choice.cutting_configurations, seed=seed, patience=self.sampler.options.shortcut_patience,
                      max_draws=self.polish_draws)

    def _demonstration(self, scene: Scene, choice, world, deadline: float, seed: int) -> PlanResult:
        """The choice's dry run that reached the cutting pose as a plan, shortened (`_shorten`)."""
        path = choice.dry_path
        result = PlanResult(scene_id=scene.id, planner=AutoPlanner.name, success=True, failure=None,
                            joint_path=path.tolist(), tool_path=[world.fk(q).as_list() for q in path],
                            path_length_m=tool_path_length(world, path), planning_time_s=0.0,
                            steps=len(path) - 1)
        self._shorten(result, world, choice, deadline, seed)
        return result
