"""`auto`: the approach choice, the augment agent where its dry run reached, that dry run as a plan, the
experience-guided sampler otherwise; and the sampler's goal hints drawn from an experience's pose GMMs of k's
cell."""
from __future__ import annotations

import math

import numpy as np
import pytest
from test_fusion import _cell, _experience

from service.baselines.ompl_planners import (CuttingPose, cutting_pose_from_local, experience_cutting_poses,
                                             region_limits)
from service.planning.auto import (AUGMENT_MIN_SHARE, AUGMENT_SHARE, POLISH_S, SAMPLER_RESERVE_S, AutoPlanner,
                                   stage_end)
from service.planning.context import ExperienceBase, PlanContext, run_plan
from service.scene.frames import scene_frame
from service.sim.checker import check_plan
from service.sim.world import GoalRegion


def _context(actor, experiences):
    return PlanContext.local(actor, ExperienceBase.from_experiences(experiences))


def test_a_cutting_pose_survives_the_round_trip_through_the_target_frame(open_scene):
    frame = scene_frame(open_scene)
    pose = CuttingPose(theta=0.7, psi=-1.2, tilt=0.05, offset=(0.004, -0.006, 0.003))
    position, quat = pose.tool_pose(frame, open_scene.k)
    back = cutting_pose_from_local(frame.point_to_local(position), frame.quat_to_local(quat), GoalRegion())
    assert back.theta == pytest.approx(pose.theta, abs=1e-9) and back.tilt == pytest.approx(pose.tilt, abs=1e-9)
    assert math.remainder(back.psi - pose.psi, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    assert np.allclose(back.offset, pose.offset, atol=1e-12)


def test_experience_hints_follow_the_cell_models_inside_the_goal_region(open_scene):
    goal = GoalRegion()
    r_max, tilt_max = region_limits(goal)
    far = _experience(open_scene, [_cell(size=0.05, p_mean=(0.05, 0.0, 0.0))])  # poses 5 cm out: clipped
    hints = experience_cutting_poses(far, 32, np.random.default_rng(0), goal)
    assert len(hints) == 32
    for h in hints:
        assert np.linalg.norm(h.offset) <= r_max + 1e-12 and abs(h.tilt) <= tilt_max + 1e-12
        assert abs(h.theta) < 0.3  # the cell's orientation model approaches from the robot's side (-x of T_k)
    assert np.mean([h.offset[0] for h in hints]) > 0.8 * r_max  # toward the cell's positions
    near = _experience(open_scene, [_cell(center=(0.06, 0.0, 0.0), size=0.045)])  # no model for k's cell
    assert len(experience_cutting_poses(near, 8, np.random.default_rng(0), goal)) == 8  # the nearest guides
    beside = _experience(open_scene, [_cell(center=(0.2, 0.0, 0.0), size=0.05)])  # too far from k to guide
    assert experience_cutting_poses(beside, 8, np.random.default_rng(0), goal) == []
    assert experience_cutting_poses(None, 8, np.random.default_rng(0), goal) == []


def test_auto_ends_with_the_augment_stage_when_the_agent_succeeds(open_scene, actor_path):
    exp = _experience(open_scene, [_cell(size=2.0)])  # leads the agent straight to the cutting pose
    result = run_plan(AutoPlanner(), open_scene, budget_s=60.0, seed=3, context=_context(actor_path, [exp]))
    assert result.success and result.planner == "auto" and result.details["stage"] == "augment"
    assert result.experience.id == "exp-test" and result.timing["sampler_stage"] == 0.0
    assert check_plan(open_scene, result.joint_path).success


def test_auto_falls_back_to_the_sampler_within_the_same_budget(open_scene, actor_path):
    """An untrained actor with no experience does not get there (test_fusion); without the demonstration stage
    the sampler does, from start and from where the agent got."""
    from service.agent.extension import chosen, forget_choices

    budget = 3.0
    context = _context(actor_path, [])
    forget_choices()
    chosen(context.world(open_scene))  # unhurried: the choice's share would not hold it on a slow machine
    result = run_plan(AutoPlanner(demonstration=False), open_scene, budget_s=budget, seed=3, context=context)
    assert result.success and result.details["stage"] == "sampler", result.details
    assert result.details["choice"]["reached"] and result.details["augment"]["failure"] is not None
    assert result.details["goal_sampling"]["known"] >= 1  # the choice's cutting configurations start the goal set
    assert result.joint_path[0] == pytest.approx(list(open_scene.start_joints))
    # The agent's executed moves are start states of the search: the plan keeps the part it used.
    start_path = result.details["start_path"]
    assert start_path["configurations"] >= 1 and 1 <= start_path["used"] <= start_path["configurations"]
    assert result.details["shortcut"]["path_length_m"] <= result.details["shortcut"]["raw_path_length_m"]
    assert check_plan(open_scene, result.joint_path).success
    stages = result.timing["choice_stage"] + result.timing["augment_stage"]
    assert stages <= AUGMENT_SHARE * budget + 0.1 and result.timing["demonstration_stage"] == 0.0
    assert result.planning_time_s <= budget + 0.05


def test_auto_takes_the_demonstrators_dry_run_when_the_agent_fails(open_scene, tmp_path):
    """An untrained actor that observes the chosen approach fails; the choice its first step made ran the
    demonstrator's step rule to the cutting pose, and that dry run is the plan, judged like any other."""
    import torch

    from service.agent.extension import chosen, forget_choices
    from service.agent.observation import obs_dim
    from service.agent.policy import Actor, save_actor

    torch.manual_seed(0)
    actor = tmp_path / "approach-actor.pt"
    save_actor(Actor(obs_dim=obs_dim("approach"), obs_extension="approach"), actor)
    context = _context(str(actor), [])
    forget_choices()
    result = run_plan(AutoPlanner(augment_steps=2), open_scene, budget_s=30.0, seed=3, context=context)
    assert result.success and result.details["stage"] == "demonstration", result.details
    assert result.details["choice"] == {"reached": True, "dry_runs": 1, "truncated": False}
    assert result.details["augment"]["steps"] == 2
    choice = chosen(context.world(open_scene))
    assert choice is chosen(context.world(open_scene))  # memoised: the agent's first step found the same choice
    assert choice.reached and len(result.joint_path) <= len(choice.dry_path)
    assert result.timing["sampler_stage"] == 0.0 and result.timing["demonstration_stage"] < 1.0
    assert check_plan(open_scene, result.joint_path).success
    # polished as the sampler's plans (goal switching, partial shortcuts), within its own time limit, never longer
    # than the greedy pass alone, which it begins with
    assert result.timing["smoothing"] <= POLISH_S + 0.15
    assert result.details["smoothing"]["accepted"]["partial"] > 0
    greedy = run_plan(AutoPlanner(augment_steps=2, polish=False), open_scene, budget_s=30.0, seed=3, context=context)
    assert greedy.details["stage"] == "demonstration" and greedy.details["smoothing"]["accepted"]["partial"] == 0
    assert result.details["smoothing"]["raw_path_length_m"] == greedy.details["smoothing"]["raw_path_length_m"]
    assert result.path_length_m < greedy.path_length_m
    without = run_plan(AutoPlanner(augment_steps=2, demonstration=False), open_scene, budget_s=30.0, seed=3,
                       context=context)
    assert without.details["stage"] == "sampler"


def test_auto_skips_the_agent_where_the_demonstrators_dry_run_did_not_reach(tmp_path):
    """v2 experience-0096 (a tuning scene): no candidate approach is reachable, so the fixed approach is taken
    without a dry run, nothing reached the cutting pose, the agent (which imitates that step rule) is not run and
    the sampler gets the time, from the start."""
    import torch

    from service.agent.extension import forget_choices
    from service.agent.observation import obs_dim
    from service.agent.policy import Actor, save_actor
    from service.scene.models import load_scene

    scene = load_scene("data/scenes-v2/experience/experience-0096.json")
    torch.manual_seed(0)
    actor = tmp_path / "approach-actor.pt"
    save_actor(Actor(obs_dim=obs_dim("approach"), obs_extension="approach"), actor)
    forget_choices()
    result = run_plan(AutoPlanner(), scene, budget_s=30.0, seed=0, context=_context(str(actor), []))
    assert result.details["choice"] == {"reached": False, "dry_runs": 0, "truncated": False}
    assert "skipped" in result.details["augment"] and result.timing["augment_stage"] == 0.0
    assert result.success and result.details["stage"] == "sampler", result.details
    assert "start_path" not in result.details
    assert check_plan(scene, result.joint_path).success


@pytest.mark.parametrize("options", [{"augment_share": 0.0}, {"augment_share": 1.0}, {"polish_s": 0.0},
                                     {"polish_s": -0.1}, {"sampler_reserve_s": -0.1}, {"polish_draws": -1},
                                     {"choice_share": 0.0}, {"choice_share": 1.5}])
def test_auto_refuses_stage_limits_that_leave_nothing(options):
    with pytest.raises(ValueError, match=next(iter(options))):
        AutoPlanner(**options)


def test_the_sampler_keeps_its_reserve_of_short_budgets_and_the_share_binds_long_ones():
    assert stage_end(2.0) == pytest.approx(AUGMENT_SHARE * 2.0)  # the budget the share was tuned at
    assert stage_end(4.0) == pytest.approx(AUGMENT_SHARE * 4.0)
    assert stage_end(1.0) == pytest.approx(1.0 - SAMPLER_RESERVE_S)
    assert stage_end(0.5) == pytest.approx(AUGMENT_MIN_SHARE * 0.5)  # the reserve would leave the stages nothing
    assert stage_end(1.0, sampler_reserve_s=0.0) == pytest.approx(AUGMENT_SHARE)
    budgets = np.linspace(0.1, 5.0, 50)
    ends = [stage_end(b) for b in budgets]
    assert all(AUGMENT_MIN_SHARE * b - 1e-12 <= e <= AUGMENT_SHARE * b + 1e-12 for b, e in zip(budgets, ends))
    assert all(e1 <= e2 for e1, e2 in zip(ends, ends[1:]))  # a longer budget never shortens the stages
