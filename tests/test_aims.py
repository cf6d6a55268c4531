"""Aim points and alternative approaches of the approach choice (`service.agent.scripted`): where the hand cannot
come in onto k itself it may cut from a point short of or beside it inside the goal region, and the RL planners'
restarts go in along the choice's other approaches. Real simulator, a tuning scene, every plan judged by the
checker."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.agent.env import PickEnv
from service.agent.extension import chosen, forget_choices, scene_view, scene_views
from service.agent.observation import POS, POS_SCALE, observe
from service.agent.rollout import PolicyRollout, policy_chooser
from service.agent.scripted import AIM_FRACTION, AIMS, Approach, aim_frame, choose_approach
from service.planning.context import PlanContext
from service.planning.policy import OriginalPlanner
from service.scene.frames import scene_frame
from service.scene.models import Scene
from service.sim.checker import check_plan
from service.sim.world import PLANNING

DATA = Path(__file__).resolve().parents[1] / "data" / "scenes-v2"
BUDGET = 30.0  # a bound, not a race: the plans below are then reproduced exactly


def _scene(split: str, name: str) -> Scene:
    return Scene.model_validate_json((DATA / split / f"{name}.json").read_text())


@pytest.fixture(scope="module")
def blocked() -> Scene:
    # experience-0001 (a tuning scene): at k itself no candidate pose's hand is clear; 1 cm toward the robot
    # several are (found by comparing AORRTC's cutting configurations with the candidates)
    return _scene("experience", "experience-0001")


def test_an_aim_beside_k_is_chosen_where_k_itself_is_blocked(blocked):
    with PLANNING.build(blocked) as world:
        at_k = choose_approach(world, aims=AIMS[:1])
        choice = choose_approach(world)
        assert at_k.clear == 0 and at_k.reachable == 0 and at_k.approach == Approach() and not at_k.reached
        assert choice.reached and choice.reachable > 0
        assert np.allclose(choice.approach.aim, (AIM_FRACTION * world.goal.delta, 0.0, 0.0))
        assert choice.approach not in choice.alternatives and choice.alternatives[-1] == Approach()
        assert all(world.is_cutting_pose(q) for q in choice.cutting_configurations)
    assert check_plan(blocked, choice.dry_path.tolist()).success  # the demonstrator's dry run is a plan


def test_policies_observe_the_scene_from_the_aim_point(blocked):
    frame = scene_frame(blocked)
    forget_choices()
    with PLANNING.build(blocked) as world:
        approach = chosen(world, frame).approach
        extra, obs_frame = scene_view("approach", world, frame)
        aim = frame.origin + frame.rotation @ np.asarray(approach.aim)
        np.testing.assert_allclose(obs_frame.origin, aim, atol=1e-12)
        np.testing.assert_allclose(obs_frame.rotation, frame.rotation)  # actions mean the same in both frames
        q = np.asarray(blocked.start_joints, float)
        obs = observe(world, q, False, obs_frame, extra)
        expected = np.clip(frame.point_to_local(world.fk(q).position) - np.asarray(approach.aim), -POS_SCALE,
                           POS_SCALE) / POS_SCALE
        np.testing.assert_allclose(obs[POS], expected, atol=1e-6)
        assert scene_view("none", world, frame).frame is frame  # without the approach extension: T_k
        views = scene_views("approach", world, frame, n=3)
        assert [v.frame.origin.tolist() for v in views[1:]] == [
            aim_frame(frame, a).origin.tolist() for a in chosen(world, frame).alternatives[:2]]
    env = PickEnv([blocked], obs_extension="approach")
    env.reset(options={"scene": 0})
    np.testing.assert_allclose(env.obs_frame.origin, aim, atol=1e-12)  # what training shows the actor
    env.close()


def test_the_original_agent_cuts_from_the_aim_point_where_k_is_blocked(blocked):
    context = PlanContext.local()
    forget_choices()
    at_k = OriginalPlanner(offset_aims=False).plan(blocked, budget_s=BUDGET, seed=0, context=context)
    forget_choices()
    plan = OriginalPlanner().plan(blocked, budget_s=BUDGET, seed=0, context=context)
    assert not check_plan(blocked, at_k.joint_path).success
    assert plan.success and check_plan(blocked, plan.joint_path).success


def test_restarts_go_in_along_the_alternatives():
    """Each restart observes the next alternative approach (its extension, from its aim point); the planner records
    which (`details.attempts[i]["approach"]`)."""
    scene = _scene("train", "train-0012")  # its first rollouts are refused against an obstacle
    context = PlanContext.local()
    actor = context.policy()
    forget_choices()
    world = context.world(scene)
    frame = scene_frame(scene)
    alternatives = chosen(world, frame).alternatives
    assert len(alternatives) >= 2
    views = scene_views("approach", world, frame, n=3)
    first_obs: dict[int, np.ndarray] = {}

    def choose(ctx):
        first_obs.setdefault(ctx.attempt, ctx.obs.copy())
        return policy_chooser(actor)(ctx)

    plan = PolicyRollout(choose, "original", obs_extension=actor.obs_extension).run(
        scene, world, BUDGET, seed=0, restarts=2)
    attempts = plan.details["attempts"]
    assert len(attempts) >= 2 and attempts[0]["failure"] is not None
    assert [a["approach"] for a in attempts] == list(range(len(attempts)))
    q0 = np.asarray(scene.start_joints, float)
    for i, obs in first_obs.items():
        np.testing.assert_array_equal(obs, observe(world, q0, False, views[i].frame, views[i].extra))
    assert not np.array_equal(first_obs[0][20:], first_obs[1][20:])  # another approach, not the same one again
    forget_choices()
    same = OriginalPlanner(restarts=2, switch_approach=False).plan(scene, budget_s=BUDGET, seed=0, context=context)
    assert {a["approach"] for a in same.details["attempts"]} == {0}


def test_the_choice_goes_on_past_a_dry_run_that_ends_near_k_without_reaching():
    """A dry run that ends within delta of k but outside the cutting orientation has not reached: the choice tries
    the next candidate (until December 21 midnight it stopped there and took the near miss)."""
    # v2 test-complex-0043 (a regression case, nothing is tuned on it): the second dry run ends 9.9 mm from k
    # without the cutting orientation, the third reaches; no tuning-split scene has such a dry run
    scene = _scene("test-complex", "test-complex-0043")
    with PLANNING.build(scene) as world:
        choice = choose_approach(world)
    assert choice.reached and choice.dry_runs >= 3
    assert check_plan(scene, choice.dry_path.tolist()).success
