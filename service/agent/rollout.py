"""The step loop of the RL agents: the original agent and the augment agent differ only in their chooser.

`PolicyRollout` runs a per-step action chooser from `scene.start_joints` until the cutting pose (the World's
goal region, the checker's test), a give-up condition, the step limit or the wall-clock budget, and returns
the contract's `PlanResult`. A chooser is any callable `choose(ctx: StepContext) -> StepDecision`:

    ctx.world, ctx.frame      the scene's World and target frame T_k
    ctx.q, ctx.obs            the current configuration (7,) and 20-D observation
    ctx.rng                   the rollout's seeded np.random.Generator (the only randomness allowed)
    ctx.step                  index of the step being decided (0-based)
    ctx.last_status           ExecStatus of the previous move (None before the first)
    ctx.deadline              time.monotonic() value by which the whole plan must be back
    ctx.timing                dict of seconds to add to (e.g. ctx.timing["policy"] += dt)
    ctx.attempt               0 for the plan's first rollout, i > 0 for its i-th restart (below)

    StepDecision(action (7,) in T_k, source="policy"|"experience"|"fusion", rejections=0,
                 execution=None, in_risk_cell=False, info={})

If the chooser already executed its action virtually (fusion's rejection sampling does, to compare
candidates), it returns that `Execution` in `decision.execution` and the rollout accepts or rejects the
move from it without executing again; otherwise the rollout executes `decision.action` with
`World.execute(q, dp, q_target, LAMBDA, GAMMA)` at the World's collision margin. `PolicyRollout.step` does
one decide-and-execute step and is what a stateless `/v1/step` needs; `PolicyRollout.run` is the whole loop.

Budget: the approach choice may take CHOICE_SHARE of it (it then stops with what it has); a step is begun only
if the slowest step so far would still end before the deadline (else the plan stops with `timeout` and the path so
far); the path length is accumulated step by step, so nothing but building the result follows the loop.

Restarts (`run(..., restarts=n)`): a rollout that failed (not out of time) is followed by up to n more from
`scene.start_joints`, in the same planning World and budget, each drawing *every* action from the actor's Gaussian
(`ctx.attempt > 0`; seeded by (seed, attempt)) and, where the actor observes the approach choice
(`switch_approach`), going in along the choice's next alternative (`Choice.alternatives`; with fewer alternatives
than restarts the rollouts cycle through the chosen approach and its alternatives again); the first that reaches is
the plan. They cost no extra choice: the
scene's extension is computed once per plan, and the slowest-step rule carries over from one rollout to the next.
A restart is begun only if the longest rollout so far would still end before the deadline: one that could not
finish would only spend the budget (a failed plan would then always take all of it), at the price of a restart
that might have reached early (on a slower machine, a long first rollout leaves none). If none reaches, the first
rollout's result (deterministic, its failure reason) is returned; with restarts > 0, `details.attempts` lists
every rollout's `{failure, steps, seconds, approach}` (0: the chosen approach, i: its i-th alternative) and
`details.attempt` the one returned. This is planning with the
stochastic policy in simulation, as the augment agent's rejection sampling is; the robot executes the one
returned plan.

Moves are accepted or rejected as in training (`service.agent.env`): a rejected move leaves the arm where
it is and counts as a step. After `patience` consecutive rejections the plan stops with the last rejection's
reason (`collision` or `invalid_ik`); otherwise it ends with success, `max_steps` or `timeout`.

Timing (`PlanResult.timing`, seconds): `policy` (what the chooser reports), `ik` and `collision` (what the
World's `WorldStats` recorded during the run, candidate executions inside a chooser included), `extension`,
`total`; summed over every rollout of the plan, while `steps`, the paths and `details` describe the one returned.

`policy_chooser` is the original agent: the actor's deterministic action, except right after a rejected
move and at every step of a restart (`explores`), where it samples from the actor's Gaussian with the
rollout's seeded generator (the refusal flag changes the observation only once, so a deterministic policy
could repeat a refused move until the step limit). Same seed, same plan, where the budget does not bind.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from service.agent.extension import View, scene_views
from service.agent.observation import GAMMA, LAMBDA, action_to_world, observe
from service.agent.scripted import AIMS
from service.scene.frames import TargetFrame, scene_frame
from service.scene.models import Failure, PlanResult, Scene
from service.sim.kinematics import tool_chain
from service.sim.world import MOTION_RESOLUTION, ExecStatus, Execution, World, interpolate

RESTARTS = 4
"""The RL planners' default number of restarts (module docstring); the training curve and `auto`'s augment stage
use none. Chosen on tuning splits (docs/history.md, "Restarts and aim points as measured on December 21"): 2 on
December 21 night; 4 since restarts go in along the choice's alternatives (v2 `experience`: original 71 -> 75 %,
augment 74 -> 77 %; own validation 94 -> 95 % and 94 -> 94 %)."""
CHOICE_SHARE = 0.5
"""Share of the budget the approach choice (the "approach" extension) may take before it stops with what it has
(`scripted.Choice.truncated`): the rollouts keep the rest."""
MAX_STEPS = 100
"""Default step limit of a plan (rejected moves count). Twice the training episode length: on the
`experience` split it lifted the original agent from 57 % to 63 % and the augment agent from 84 % to 90 %
(the 2 s budget still bounds every plan)."""
PATIENCE = 8
"""Consecutive rejected moves after which a plan gives up with the rejection's reason."""


@dataclass
class StepContext:
    world: World
    frame: TargetFrame
    q: np.ndarray
    obs: np.ndarray
    rng: np.random.Generator
    step: int
    last_status: ExecStatus | None
    deadline: float
    timing: dict[str, float]
    attempt: int = 0


@dataclass
class StepDecision:
    action: np.ndarray
    """(7,) action in T_k (dp in [-1, 1]^3, target quaternion)."""
    source: str = "policy"
    """Which generated the action: "policy", "experience" or "fusion"."""
    rejections: int = 0
    """Candidate actions the chooser discarded before this one (fusion's rejection loop)."""
    execution: Execution | None = None
    """The chooser's own virtual execution of `action` from ctx.q, if it did one (then it is reused)."""
    in_risk_cell: bool = False
    info: dict[str, Any] = field(default_factory=dict)


Chooser = Callable[[StepContext], StepDecision]


class PolicyRollout:
    """The step loop of the RL planners; `choose` picks each step's action (module docstring)."""

    def __init__(self, choose: Chooser, planner: str, max_steps: int = MAX_STEPS, patience: int = PATIENCE,
                 on_step: Callable[[float, StepDecision], None] | None = None, obs_extension: str = "none"):
        """on_step(seconds, decision), if given, is called after every step of `run` with the step's wall time
        (decide and execute: what a robot waits for per step; `bench.decision_time` records it). `obs_extension`:
        the observations carry the scene's extension (`service.agent.extension`; an actor's
        `ActorPolicy.obs_extension`); its time is `timing["extension"]`."""
        self.choose = choose
        self.planner = planner
        self.max_steps = int(max_steps)
        self.patience = int(patience)
        self.on_step = on_step
        self.obs_extension = obs_extension

    def step(self, ctx: StepContext) -> tuple[StepDecision, Execution]:
        """Decide and virtually execute one step from ctx.q."""
        decision = self.choose(ctx)
        ex = decision.execution
        if ex is None:
            dp, q_target = action_to_world(ctx.frame, decision.action)
            ex = ctx.world.execute(ctx.q, dp, q_target, LAMBDA, GAMMA)
        return decision, ex

    def run(self, scene: Scene, world: World, budget_s: float = 2.0, seed: int = 0,
            frame: TargetFrame | None = None, restarts: int = 0, switch_approach: bool = True,
            aims=AIMS) -> PlanResult:
        """Plan from `scene.start_joints` in `world` (a planning World of `scene`, `WorldConfig.build`), with up to
        `restarts` restarts after a failed rollout, along the choice's alternative approaches where
        `switch_approach` and the actor observes one (module docstring); `aims`: the approach choice's aim points
        (`service.agent.scripted.AIMS`)."""
        t0 = time.monotonic()
        deadline = t0 + float(budget_s)
        timing: dict[str, float] = {"policy": 0.0}
        ik0, col0 = world.stats.ik, world.stats.collision
        restarts = check_restarts(restarts)
        frame = frame or scene_frame(scene)
        t_ext = time.monotonic()
        views = scene_views(self.obs_extension, world, frame, t0 + CHOICE_SHARE * float(budget_s),
                            1 + restarts if switch_approach else 1, aims)
        timing["extension"] = time.monotonic() - t_ext
        result, attempts, longest, slowest = None, [], 0.0, 0.0
        while len(attempts) <= restarts:
            t = time.monotonic()
            if attempts and t + longest >= deadline:
                break
            i = len(attempts)
            plan, slowest = self._loop(scene, world, frame, deadline, seed, timing, views[i % len(views)], i, slowest)
            seconds = time.monotonic() - t
            longest = max(longest, seconds)
            attempts.append({"failure": plan.failure.value if plan.failure else None, "steps": plan.steps,
                             "seconds": round(seconds, 4), "approach": i % len(views)})
            if result is None or plan.success:
                result = plan
            if plan.success or plan.failure is Failure.timeout:
                break
        if restarts:
            result.details.update(attempts=attempts, attempt=len(attempts) - 1 if result.success else 0)
        timing["ik"] = world.stats.ik - ik0
        timing["collision"] = world.stats.collision - col0
        result.planning_time_s = time.monotonic() - t0
        result.timing["total"] = result.planning_time_s
        return result

    def _loop(self, scene: Scene, world: World, frame: TargetFrame, deadline: float, seed: int,
              timing: dict[str, float], view: View, attempt: int,
              slowest: float) -> tuple[PlanResult, float]:
        """One rollout -> (its result, the slowest step so far, `slowest` the earlier rollouts')."""
        rng = np.random.default_rng(seed if attempt == 0 else [seed, attempt])
        q = np.asarray(scene.start_joints, float)
        joint_path = [q.copy()]
        tool_path = [world.fk(q).as_list()]
        obs = observe(world, q, False, view.frame, view.extra)
        last: ExecStatus | None = None
        run_of_rejections = 0
        rejected_moves = 0
        chooser_rejections = 0
        sources: dict[str, int] = {}
        success, failure, steps = False, None, 0
        length = 0.0
        chain = tool_chain(world.spec)
        while True:
            if world.is_cutting_pose(q):
                success = True
                break
            if steps >= self.max_steps:
                failure = Failure.max_steps
                break
            t_step = time.monotonic()
            if t_step + slowest >= deadline:
                failure = Failure.timeout
                break
            ctx = StepContext(world, frame, q, obs, rng, steps, last, deadline, timing, attempt)
            decision, ex = self.step(ctx)
            if self.on_step is not None:
                self.on_step(time.monotonic() - t_step, decision)
            steps += 1
            sources[decision.source] = sources.get(decision.source, 0) + 1
            chooser_rejections += decision.rejections
            last = ex.status
            if ex.valid:
                # path length through the configurations the checker samples, segment by segment (no tail work
                # after the loop), by the batched FK (within 1e-6 m of PyBullet's; a tenth of its time)
                length += chain.path_length(interpolate(q, ex.q, MOTION_RESOLUTION))
                q = np.asarray(ex.q, float)
                joint_path.append(q.copy())
                tool_path.append(ex.pose.as_list())
                run_of_rejections = 0
            else:
                rejected_moves += 1
                run_of_rejections += 1
                if run_of_rejections >= self.patience:
                    failure = Failure.collision if ex.status is ExecStatus.collision else Failure.invalid_ik
                    break
            obs = observe(world, q, not ex.valid, view.frame, view.extra)
            slowest = max(slowest, time.monotonic() - t_step)
        return PlanResult(
            scene_id=scene.id, planner=self.planner, success=success, failure=failure,
            joint_path=[list(map(float, x)) for x in joint_path], tool_path=tool_path,
            path_length_m=length, planning_time_s=0.0, steps=steps,
            timing=timing,
            details={"seed": seed, "rejected_moves": rejected_moves, "chooser_rejections": chooser_rejections,
                     "sources": sources, "margin_m": world.margin}), slowest


def check_restarts(restarts: int) -> int:
    """`restarts` as an int; ValueError if negative (a planner's option, checked where it is given)."""
    if int(restarts) < 0:
        raise ValueError(f"restarts must be >= 0, got {restarts}")
    return int(restarts)


def explores(ctx: StepContext) -> bool:
    """Whether the original agent's choice at `ctx` is a sample of the actor's Gaussian rather than its mean: right
    after a rejected move and at every step of a restart."""
    return ctx.attempt > 0 or (ctx.last_status is not None and ctx.last_status is not ExecStatus.valid)


def policy_chooser(policy) -> Chooser:
    """The original agent's chooser: deterministic action, a seeded sample right after a rejected move and at every
    step of a restart."""
    def choose(ctx: StepContext) -> StepDecision:
        t = time.perf_counter()
        action = policy.act(ctx.obs, deterministic=not explores(ctx), rng=ctx.rng)
        ctx.timing["policy"] = ctx.timing.get("policy", 0.0) + time.perf_counter() - t
        return StepDecision(action, "policy")
    return choose
