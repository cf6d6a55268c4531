"""Restarts of the RL planners (`service.agent.rollout`): a failed rollout is followed by rollouts sampling the
shipped actor's Gaussian at every step; the first that reaches is the plan, judged by the checker."""
from __future__ import annotations

from pathlib import Path

import pytest

from service.agent.extension import forget_choices
from service.planning.augment import AugmentPlanner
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


def test_a_restart_reaches_where_the_deterministic_rollout_failed():
    # train-0002: the shipped actor's deterministic rollout ends in a run of refused moves (found by running the
    # planner over the first 40 v2 train scenes)
    scene = _scene("train-0002")
    first = _plan(OriginalPlanner(restarts=0), scene)
    assert not first.success and first.failure.value == "invalid_ik"
    plan = _plan(OriginalPlanner(restarts=2), scene)
    assert plan.success and check_plan(scene, plan.joint_path).success
    attempts = plan.details["attempts"]
    assert attempts[0] == {**attempts[0], "failure": "invalid_ik", "steps": first.steps}
    assert plan.details["attempt"] == len(attempts) - 1 >= 1 and attempts[-1]["failure"] is None
    assert plan.steps == attempts[-1]["steps"] and plan.joint_path[0] == list(scene.start_joints)
    again = _plan(OriginalPlanner(restarts=2), scene)
    assert again.joint_path == plan.joint_path  # seeded by (seed, attempt)


def test_a_plan_that_reaches_first_time_is_not_restarted_and_all_failed_returns_the_first():
    reached = _plan(OriginalPlanner(restarts=2), _scene("train-0000"))
    assert reached.success and reached.details["attempts"] == [
        {**reached.details["attempts"][0], "failure": None}] and reached.details["attempt"] == 0
    scene = _scene("train-0012")  # every rollout refused against the same obstacle
    first = _plan(OriginalPlanner(restarts=0), scene)
    plan = _plan(OriginalPlanner(restarts=2), scene)
    assert not plan.success and len(plan.details["attempts"]) == 3 and plan.details["attempt"] == 0
    assert plan.failure == first.failure and plan.joint_path == first.joint_path


def test_the_augment_agent_reports_the_decisions_of_the_rollout_it_returns():
    scene = _scene("train-0002")
    plan = _plan(AugmentPlanner(restarts=2, smooth=False), scene)
    attempt = plan.details["attempt"]
    assert {d["attempt"] for d in plan.details["decisions"]} == {attempt}
    assert len(plan.details["decisions"]) == plan.details["attempts"][attempt]["steps"] == plan.steps


@pytest.mark.parametrize("planner", [OriginalPlanner, AugmentPlanner])
def test_negative_restarts_are_refused(planner):
    with pytest.raises(ValueError, match="restarts"):
        planner(restarts=-1)
