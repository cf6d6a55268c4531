"""Restarts of the RL planners (`service.agent.rollout`): a failed rollout is followed by rollouts sampling the
shipped actor's Gaussian at every step; the first that reaches is the plan, judged by the checker."""
from __future__ import annotations

import time
from pathlib import Path

import pytest

from service.agent.extension import chosen, forget_choices
from service.agent.rollout import PolicyRollout, StepDecision, policy_chooser
from service.fusion.reconstruct import reconstruct_action
from service.planning.augment import AugmentPlanner
from service.planning.auto import AutoPlanner
from service.planning.context import PlanContext
from service.planning.policy import OriginalPlanner
from service.scene.models import Scene
from service.sim.checker import check_plan

TRAIN = Path(__file__).resolve().parents[1] / "data" / "scenes-v2" / "train"
BUDGET = 30.0  # a bound, not a race: the plans below are then reproduced exactly


def _scene(name: str) -> Scene:
    return Scene.model_validate_json((TRAIN / f"{name}.json").read_text())


def _plan(planner, scene: Scene):
    forget_choices()
    return planner.plan(scene, budget_s=BUDGET, seed=0, context=PlanContext.local())


class RecordingActor:
    """The shipped actor, recording for each action it gives whether it was asked for its mean (`deterministic`)."""

    def __init__(self, actor):
        self.actor, self.calls = actor, []

    def __getattr__(self, name):
        return getattr(self.actor, name)

    def act(self, obs, deterministic=True, rng=None):
        self.calls.append(deterministic)
        return self.actor.act(obs, deterministic, rng)


def test_a_restart_reaches_where_the_deterministic_rollout_failed():
    # train-0018: the shipped actor's deterministic rollout is refused against an obstacle, a sampled one reaches
    # (found by running the planner over the first 120 v2 train scenes)
    scene = _scene("train-0018")
    first = _plan(OriginalPlanner(restarts=0), scene)
    assert not first.success and first.failure.value == "collision"
    plan = _plan(OriginalPlanner(restarts=2), scene)
    assert plan.success and check_plan(scene, plan.joint_path).success
    attempts = plan.details["attempts"]
    assert attempts[0] == {**attempts[0], "failure": "collision", "steps": first.steps}
    assert plan.details["attempt"] == len(attempts) - 1 >= 1 and attempts[-1]["failure"] is None
    assert plan.steps == attempts[-1]["steps"] and plan.joint_path[0] == list(scene.start_joints)
    again = _plan(OriginalPlanner(restarts=2), scene)
    assert again.joint_path == plan.joint_path  # seeded by (seed, attempt)
    # a sampled rollout wanders: the plan a restart won is shortcut, and measured as the checker measures it
    raw = _plan(OriginalPlanner(restarts=2, smooth_restarts=False), scene)
    assert plan.details["smoothing"]["raw_path_length_m"] == pytest.approx(raw.path_length_m)
    assert plan.path_length_m < raw.path_length_m and raw.joint_path[0] == plan.joint_path[0]
    assert check_plan(scene, plan.joint_path).path_length_m == pytest.approx(plan.path_length_m, abs=1e-6)


def test_a_plan_that_reaches_first_time_is_not_restarted_and_all_failed_returns_the_first():
    reached = _plan(OriginalPlanner(restarts=2), _scene("train-0000"))
    assert reached.success and reached.details["attempts"] == [
        {**reached.details["attempts"][0], "failure": None}] and reached.details["attempt"] == 0
    assert "smoothing" not in reached.details  # the first rollout's plan is the actor's own path
    scene = _scene("train-0014")  # every rollout refused against the same obstacle
    first = _plan(OriginalPlanner(restarts=0), scene)
    plan = _plan(OriginalPlanner(restarts=2), scene)
    assert not plan.success and len(plan.details["attempts"]) == 3 and plan.details["attempt"] == 0
    assert plan.failure == first.failure and plan.joint_path == first.joint_path


def test_the_augment_agent_reports_the_decisions_of_the_rollout_it_returns():
    scene = _scene("train-0018")
    plan = _plan(AugmentPlanner(restarts=2, smooth=False), scene)
    attempt = plan.details["attempt"]
    assert attempt >= 1  # a restart won, so the first rollout's decisions had to be left out
    assert {d["attempt"] for d in plan.details["decisions"]} == {attempt}
    assert len(plan.details["decisions"]) == plan.details["attempts"][attempt]["steps"] == plan.steps


@pytest.mark.parametrize("planner", [OriginalPlanner, AugmentPlanner])
def test_negative_restarts_are_refused(planner):
    with pytest.raises(ValueError, match="restarts"):
        planner(restarts=-1)


@pytest.mark.parametrize("agent", ["original", "augment"])
def test_a_restart_samples_the_actor_at_every_step(agent):
    """Attempt 0 takes the actor's mean until a move is refused; a restart samples from its first step on (the
    original agent's chooser and the augment agent's reconstruction outside risk cells alike)."""
    scene = _scene("train-0018")
    context = PlanContext.local()
    actor = RecordingActor(context.policy())
    per_attempt: dict[int, list[bool]] = {}

    def choose(ctx):
        before = len(actor.calls)
        decision = (policy_chooser(actor)(ctx) if agent == "original" else
                    reconstruct_action(ctx, actor, None).to_decision())
        per_attempt.setdefault(ctx.attempt, []).extend(actor.calls[before:])
        return decision

    forget_choices()
    plan = PolicyRollout(choose, agent, obs_extension=actor.obs_extension).run(
        scene, context.world(scene), BUDGET, seed=0, restarts=2)
    assert plan.success and plan.details["attempt"] >= 1
    assert per_attempt[0][0] is True  # the mean first
    assert all(flag is False for i, flags in per_attempt.items() if i > 0 for flag in flags)


def test_no_restart_is_begun_that_the_budget_cannot_hold():
    """A rollout whose steps are slow leaves no time for a restart: the plan stops on time with one attempt."""
    scene = _scene("train-0012")  # its rollouts are refused within ~13 steps
    context = PlanContext.local()
    actor = context.policy()

    def slow(ctx):
        time.sleep(0.02)
        return StepDecision(actor.act(ctx.obs, deterministic=ctx.attempt == 0, rng=ctx.rng))

    forget_choices()
    world = context.world(scene)
    chosen(world)  # the choice is paid before the clock starts: only the rollouts share the budget below
    first = PolicyRollout(slow, "slow", obs_extension=actor.obs_extension).run(scene, world, BUDGET, seed=0)
    budget = 1.5 * first.planning_time_s
    t0 = time.monotonic()
    plan = PolicyRollout(slow, "slow", obs_extension=actor.obs_extension).run(scene, world, budget, seed=0,
                                                                              restarts=2)
    assert time.monotonic() - t0 <= budget + 0.05
    assert not plan.success and len(plan.details["attempts"]) == 1 and plan.failure == first.failure


def test_auto_runs_its_augment_stage_without_restarts_unless_asked():
    assert AutoPlanner().augment.restarts == 0 and AutoPlanner(augment_restarts=1).augment.restarts == 1
