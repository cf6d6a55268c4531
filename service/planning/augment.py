"""The augment agent (paper §3.4): the original agent's policy reconstructed, step by step, with the retrieved
experience of the most similar scene.

    context = PlanContext.local()                       # actor models/actor.pt, base models/experiences.json
    result = AugmentPlanner().plan(scene, budget_s=2.0, seed=0, context=context)
    PlanContext.local(rank=5)                           # retrieve the 5th most similar instead (ablations)

The experience is `context.retrieve(scene)` (the API's workers retrieve from the store, the harness from the
base file; retrieval runs inside the budget). The step loop is `service.agent.rollout.PolicyRollout` (same
acceptance of moves, step limit, patience and timing as the original agent, in the same planning World); only
the per-step chooser differs (`augment_chooser`): outside every risk cell
of the experience it is the original agent's chooser, inside one it is `service.fusion.reconstruct_action`.
Hence with no experience (empty base), or with reconstruction switched off by the similarity gate, the augment
agent takes the original agent's steps for the same seed (only the returned path may be shortcut, below).

Similarity gate. With `similarity_gate=s`, an experience of similarity < s is not used (paper Figure 5b: weak
experiences had little effect or hurt). The default is off (DEFAULT_GATE = None) because that is what was
measured here (`python -m bench.ablations similarity --split experience --leave-one-out`, 100 scenes, forcing
the experience of rank 1, 2, 3, 5, 10, 20, 40, 70, 99): success 0.84 at rank 1 (median similarity 0.99),
0.78-0.86 down to rank 70 (0.67) and 0.73 at rank 99 (0.46), against 0.57 for the original agent; on the
simple `train` split, where the best experience has similarity ~0.7, the augment agent solved 97/100 against
the original's 95/100. No similarity made reconstruction worse than the policy alone, so there is nothing for a
gate to protect against. With a gate set, the retrieved experience is still reported in the result
(`experience: {id, similarity}`) with `details.reconstruction = "gated"`.

Path shortcutting (`smooth`, on by default). A successful plan's joint path is shortened by straight joint-space
shortcuts that are collision-free (checked as every move) and shorten the tool path (`shortcut_result`), in the
budget left, as the OMPL baselines simplify theirs. It changes neither success nor the steps taken, only the
waypoints returned; `details.smoothing` keeps the raw rollout's length and waypoint count. On the `experience`
split it took the median tool path of successes from 0.390 m to 0.301 m (1.38x to 1.09x the straight line; old
split, v1 pair). It is the greedy pass of `service.sim.shortcut`, then its partial shortcuts until
`POLISH_PATIENCE` tries in a row fail or `POLISH_DRAWS` were drawn, both within `POLISH_S` (`polish_s`; 0: the greedy
pass alone, in the budget left). On December 18 the partial shortcuts were left out: they took the median time of
v2 `experience` plans from 0.366 to 0.399 s against the 0.3 s the augment agent is asked to plan in; since the
approach choice costs about half as much (December 24 evening, `bench/choice.py`), they fit (`POLISH_S`).

Determinism: all randomness (actor samples, GMM draws) comes from the rollout's generator seeded by `seed`, so
a plan is reproduced exactly when the budget is not binding (a step's rejection loop also stops at
`FusionParams.max_step_s`, at its share of the time left and at the plan's deadline, which depend on the
clock; shortcutting is bounded by a number of draws, `POLISH_DRAWS`, and by the clock only as a safety net,
`POLISH_S`).

Result extras (`PlanResult.details`): `reconstruction` ("on", "gated", "no_experience"), `decisions`: one
entry per step of the returned rollout `{"source", "rejections", "outcome", "in_risk_cell", "attempt"}` (and `cell`,
the risk cell index), `outcomes`: counts per outcome, plus the rollout's `sources`, `chooser_rejections`,
`rejected_moves`, and with restarts > 0 (not in `auto`'s augment stage) `attempts` and `attempt`
(`service.agent.rollout`);
`smoothing` (above); `timing.fusion` is the time spent choosing actions (virtual executions inside risk cells
included), `timing.smoothing` the shortcutting's and `timing.retrieval` the retrieval's, when the planner
retrieved (the feature computation of the scene and the index query, inside the budget).
"""
from __future__ import annotations

import dataclasses
import time
from typing import Any

from service.agent.extension import warm_up as warm_up_extension
from service.agent.rollout import (MAX_STEPS, PATIENCE, RESTARTS, PolicyRollout, StepContext, StepDecision,
                                   check_restarts)
from service.agent.scripted import AIMS
from service.experience.experience import Experience
from service.fusion.reconstruct import FusionParams, reconstruct_action
from service.scene.models import PlanResult, Scene
from service.sim.shortcut import SMOOTH_RESERVE_S, polish_result

DEFAULT_GATE: float | None = None
"""Similarity below which no reconstruction is done; None: off (see the module docstring; measured by the
similarity study of `bench/ablations.py`)."""

DEFAULT_SMOOTH = True
"""Shortcut a successful plan's joint path within the budget left (`shortcut_result`), as the OMPL baselines
simplify theirs; the raw rollout's length stays in details["smoothing"]["raw_path_length_m"]."""
POLISH_S = 0.2
"""Time limit (s) of shortcutting a successful plan (the greedy pass and the partial shortcuts after it): a safety
net for slow machines; `POLISH_DRAWS` ends the partial shortcuts first (on this machine it took a median 0.042 s,
at most 0.125 s, below). The limit was 0.05 s from December 24 evening (on v2 `experience`, `--leave-one-out`, one
command, `python -m bench.planners --scenes data/scenes-v2/experience --split experience --planners
'augment[polish_s=0],augment[polish_s=0.03,polish_patience=60],augment,augment[polish_s=0.05,polish_patience=60]'
--leave-one-out`, on the 85 scenes all four solved: mean tool path 0.4150 / 0.3997 / 0.3979 / 0.3964 m, median time
0.153 / 0.175 / 0.177 / 0.193 s; success 85 % each). It bound on about half of the plans, so the path a plan
returned depended on the clock, and the service's plan could differ from the harness's for the same seed
(`tests/test_plan_parity.py` failed 1 run in 3)."""
POLISH_PATIENCE = 20
"""Partial shortcuts failing in a row after which shortcutting stops (`service.sim.shortcut`)."""
POLISH_DRAWS: int | None = 40
"""Partial shortcuts drawn after which shortcutting stops (None: no limit), so that the returned path depends on
the seed alone where the plan's deadline and `POLISH_S` do not bind. With patience alone the shortcuts drew a median
38 pairs, p90 86 (84 successful plans of old test-complex, v2 `experience` and v2 `train`, 30 scenes each,
unhurried; `runs/s19/polish2.py`, not committed); within 0.05 s they drew a median 30, p90 48. On v2 `experience`
(`--leave-one-out`, one command, `--planners 'augment[polish_s=0.05],augment[polish_s=0.2,polish_draws=40],
augment[polish_s=0]'`, December 24 late night), on the 85 scenes all three solved: mean tool path 0.4006 / 0.3983 /
0.4150 m, shortcutting a median 0.049 / 0.042 / 0.014 s (p90 0.052 / 0.069 / 0.022 s); success 86 / 85 / 85 %,
median time 0.305 / 0.335 / 0.315 s."""


class AugmentChooser:
    """Per-step chooser (`service.planning.policy` protocol) of the augment agent for one experience.

    Records one entry per call in `log` (cleared by `reset`). `experience_ref` is free for callers
    (the API sets it to the retrieved experience's {id, similarity})."""

    def __init__(self, policy, experience: Experience | None, params: FusionParams = FusionParams()):
        self.policy = policy
        self.experience = experience
        self.params = params
        self.log: list[dict[str, Any]] = []
        self.experience_ref: dict[str, Any] | None = None

    def reset(self) -> None:
        self.log = []

    def __call__(self, ctx: StepContext) -> StepDecision:
        rec = reconstruct_action(ctx, self.policy, self.experience, self.params)
        entry = {"source": rec.source.value, "rejections": int(rec.rejections), "outcome": rec.outcome.value,
                 "in_risk_cell": bool(rec.in_risk_cell), "attempt": ctx.attempt}
        if rec.cell is not None:
            entry["cell"] = list(rec.cell)
        self.log.append(entry)
        return rec.to_decision()


def augment_chooser(policy, experience: Experience | None, params: FusionParams | None = None,
                    **overrides: Any) -> AugmentChooser:
    """The augment agent's chooser for `experience` (None: the original agent's behaviour).
    `overrides` are FusionParams fields (tau, epsilon, max_step_s, pace, stop_on_goal)."""
    params = params or FusionParams()
    if overrides:
        params = dataclasses.replace(params, **overrides)
    return AugmentChooser(policy, experience, params)


class AugmentPlanner:
    """The augment agent as a `StepPlanner` (registry name "augment").

    similarity_gate: module docstring; params / overrides: `FusionParams` (tau, epsilon, max_step_s); smooth:
    shortcut a successful path, polish_s / polish_patience / polish_draws: how long, how patiently and how many
    partial shortcuts (module docstring);
    restarts: rollouts after a failed one, sampling the actor at every step (`service.agent.rollout`; `auto` runs
    none, its later stages take over), along the approach choice's alternatives where `switch_approach`;
    offset_aims: aim points beside k (`service.agent.scripted.AIMS`; off: k alone)."""

    name = "augment"

    def __init__(self, similarity_gate: float | None = DEFAULT_GATE, max_steps: int = MAX_STEPS,
                 patience: int = PATIENCE, params: FusionParams | None = None, smooth: bool = DEFAULT_SMOOTH,
                 restarts: int = RESTARTS, switch_approach: bool = True, offset_aims: bool = True,
                 polish_s: float = POLISH_S, polish_patience: int = POLISH_PATIENCE,
                 polish_draws: int | None = POLISH_DRAWS, **overrides: Any):
        self.restarts = check_restarts(restarts)
        self.switch_approach = bool(switch_approach)
        self.aims = AIMS if offset_aims else AIMS[:1]
        self.similarity_gate = None if similarity_gate is None else float(similarity_gate)
        self.max_steps, self.patience = int(max_steps), int(patience)
        self.smooth = bool(smooth)
        if polish_s < 0 or polish_patience < 0 or (polish_draws is not None and polish_draws < 0):
            raise ValueError("polish_s, polish_patience and polish_draws must be >= 0")
        self.polish_s, self.polish_patience = float(polish_s), int(polish_patience)
        self.polish_draws = None if polish_draws is None else int(polish_draws)
        params = params or FusionParams()
        self.params = dataclasses.replace(params, **overrides) if overrides else params

    def _mode(self, retrieved) -> str:
        if retrieved is None:
            return "no_experience"
        if self.similarity_gate is not None and retrieved.similarity < self.similarity_gate:
            return "gated"
        return "on"

    def chooser(self, scene: Scene, context) -> tuple[AugmentChooser, Any]:
        """The per-step chooser with the context's retrieved experience (none when gated), and that experience."""
        retrieved = context.retrieve(scene)
        experience = retrieved.experience if self._mode(retrieved) == "on" else None
        return AugmentChooser(context.policy(), experience, self.params), retrieved

    def warm_up(self, scene: Scene, context) -> None:
        """Pay the one-off costs before the first timed plan: the actor, the base's index, the feature code, what
        every approach choice shares (`extension.warm_up`)."""
        warm_up_extension(context.policy().obs_extension, context.world(scene))
        context.retrieve(scene)

    def plan(self, scene: Scene, *, budget_s: float = 2.0, seed: int = 0, context) -> PlanResult:
        """Plan with the context's retrieved experience; retrieval happens inside the budget."""
        t0 = time.monotonic()
        deadline = t0 + float(budget_s)
        chooser, retrieved = self.chooser(scene, context)
        mode = self._mode(retrieved)
        rollout = PolicyRollout(chooser, self.name, self.max_steps, self.patience,
                                obs_extension=context.policy().obs_extension)
        world = context.world(scene)
        result = rollout.run(scene, world, max(0.0, deadline - time.monotonic()), seed, restarts=self.restarts,
                             switch_approach=self.switch_approach, aims=self.aims)
        if result.success and self.smooth:
            polish_result(result, world, deadline - SMOOTH_RESERVE_S, self.polish_s, seed=seed,
                          patience=self.polish_patience, max_draws=self.polish_draws)
        result.planning_time_s = time.monotonic() - t0
        result.timing["total"] = result.planning_time_s
        if retrieved is not None:
            result.experience = retrieved.ref
        outcomes: dict[str, int] = {}
        attempt = result.details.get("attempt", 0)
        decisions = [e for e in chooser.log if e["attempt"] == attempt]  # the returned rollout's
        for e in decisions:
            outcomes[e["outcome"]] = outcomes.get(e["outcome"], 0) + 1
        result.details.update(reconstruction=mode, decisions=decisions, outcomes=outcomes,
                              params={**dataclasses.asdict(self.params), "similarity_gate": self.similarity_gate})
        return result
