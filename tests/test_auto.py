"""`auto`: the augment agent first, the experience-guided sampler when it fails; and the sampler's goal hints
drawn from an experience's pose GMMs of k's cell."""
from __future__ import annotations

import math

import numpy as np
import pytest
from test_fusion import _cell, _experience

from service.baselines.ompl_planners import (CuttingPose, cutting_pose_from_local, experience_cutting_poses,
                                             region_limits)
from service.planning.auto import AUGMENT_SHARE, AutoPlanner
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
    """An untrained actor with no experience does not get there (test_fusion); the sampler does, from start."""
    budget = 3.0
    result = run_plan(AutoPlanner(), open_scene, budget_s=budget, seed=3, context=_context(actor_path, []))
    assert result.success and result.details["stage"] == "sampler", result.details
    assert result.details["augment"]["failure"] is not None
    assert result.joint_path[0] == pytest.approx(list(open_scene.start_joints))
    # The agent's executed moves are start states of the search: the plan keeps the part it used.
    start_path = result.details["start_path"]
    assert start_path["configurations"] >= 1 and 1 <= start_path["used"] <= start_path["configurations"]
    assert result.details["shortcut"]["path_length_m"] <= result.details["shortcut"]["raw_path_length_m"]
    assert check_plan(open_scene, result.joint_path).success
    assert result.timing["augment_stage"] <= AUGMENT_SHARE * budget + 0.1
    assert result.planning_time_s <= budget + 0.05
