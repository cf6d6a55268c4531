"""The scripted demonstrator's approach choice (issue 11, part 2): real simulator, seeded scenes, every plan
judged by the contract checker."""
from __future__ import annotations

import math

import numpy as np
import pytest

from service.agent import observation as ob
from service.agent.rollout import PolicyRollout
from service.agent.scripted import (HOLD_MIN, PRE_CUT, Approach, DemonstratorChooser, choose_approach, scripted_action,
                                    waypoint)
from service.dataset.generator import generate_scene, scene_rng
from service.scene.frames import scene_frame
from service.scene.geometry import matrix_to_quat, slerp, z_axis
from service.scene.models import BoxObstacle, Scene
from service.sim.checker import check_plan
from service.sim.world import PLANNING


@pytest.fixture(scope="module")
def open_scene() -> Scene:
    # a tomato scene whose robot-side approach is clear (choose_approach stays within 15 deg of it)
    return generate_scene(scene_rng(0, "pytest-demo", 4), "simple", "pytest-demo-4").scene


@pytest.fixture(scope="module")
def walled_scene(open_scene) -> Scene:
    """The open scene with a 1 x 8 x 12 cm wall 4.5 cm from k on the robot side (T_k +x), across the -x
    approach."""
    frame = scene_frame(open_scene)
    wall = BoxObstacle(kind="box", center=tuple(frame.point_to_world(np.array([0.045, 0.0, 0.0]))),
                       half_extents=(0.005, 0.04, 0.06), quaternion=tuple(matrix_to_quat(frame.rotation)))
    return open_scene.model_copy(update={"id": "pytest-demo-wall", "obstacles": [*open_scene.obstacles, wall]})


def plan(scene: Scene, choose: bool):
    chooser = DemonstratorChooser(choose)
    with PLANNING.build(scene) as world:
        result = PolicyRollout(chooser, "scripted", max_steps=100).run(scene, world, budget_s=60.0, seed=0)
    return chooser, check_plan(scene, result.joint_path)


def test_fixed_approach_is_the_robot_side_one():
    a = Approach()
    assert np.allclose(a.rolls[0], ob.CUT_QUAT_LOCAL, atol=1e-9)
    assert np.allclose(a.direction, [1.0, 0.0, 0.0], atol=1e-9)
    obs = np.zeros(ob.OBS_DIM, np.float32)
    obs[ob.POS] = np.array([0.4, 0.0, 0.0]) / ob.POS_SCALE
    obs[ob.QUAT] = a.rolls[0]
    act = scripted_action(obs, a)
    assert np.allclose(act[:3], [-1.0, 0.0, 0.0])  # toward the pre-cut point on +x, full step
    obs[ob.COLLISION] = 1.0
    assert np.allclose(scripted_action(obs, a)[:3], [0.5, 0.0, 0.0])  # refused: back off along the approach


def test_a_misaligned_tool_near_the_axis_turns_where_it_is_instead_of_backing_out():
    a = Approach()  # the approach axis is T_k's +x
    assert np.allclose(waypoint(np.array([0.3, 0.1, 0.0]), False, a), [PRE_CUT, 0.0, 0.0])  # from afar
    assert np.allclose(waypoint(np.array([0.05, 0.01, 0.0]), False, a), [0.06, 0.0, 0.0])  # along + lateral
    assert np.allclose(waypoint(np.array([0.05, 0.05, 0.0]), False, a), [PRE_CUT, 0.0, 0.0])  # wide of the axis
    assert np.allclose(waypoint(np.array([0.01, 0.0, 0.0]), False, a), [HOLD_MIN, 0.0, 0.0])  # too near to turn
    assert np.allclose(waypoint(np.array([0.05, 0.01, 0.0]), True, a), 0.0)  # aligned, in the cone: go in
    # the target moves with the tool: no jump between holding and backing out (the clone averaged the two)
    ps = [np.array([x, 0.004, 0.0]) for x in np.linspace(0.0, 0.12, 241)]
    jumps = [np.linalg.norm(waypoint(p1, False, a) - waypoint(p0, False, a)) for p0, p1 in zip(ps, ps[1:])]
    assert max(jumps) <= 0.0006


def test_a_label_quaternion_lies_in_the_observed_orientations_hemisphere_and_moves_as_before():
    rng = np.random.default_rng(0)
    a = Approach(theta=2.0, tilt=0.07, psi=1.0)
    flipped = 0
    for _ in range(200):
        obs = np.zeros(ob.OBS_DIM, np.float32)
        obs[ob.POS] = rng.uniform(-0.3, 0.3, 3) / ob.POS_SCALE
        obs[ob.QUAT] = ob.canonical_quat(rng.normal(size=4))
        obs[ob.COLLISION] = float(rng.random() < 0.2)
        q = scripted_action(obs, a)[3:]
        assert float(np.dot(q, obs[ob.QUAT])) >= 0.0  # continuous in the observation: no w >= 0 flip
        flipped += q[3] < 0
        # the same rotation as its w >= 0 form: SLERP from the tool's orientation turns it the same way
        assert np.allclose(slerp(obs[ob.QUAT], q, ob.GAMMA), slerp(obs[ob.QUAT], ob.canonical_quat(q), ob.GAMMA),
                           atol=1e-6)
    assert flipped > 0  # the case the rule handles occurs


@pytest.mark.parametrize("theta", [math.pi / 2, -math.pi / 3, math.pi])
def test_every_roll_of_an_approach_cuts_along_it(theta):
    a = Approach(theta=theta, psi=0.3)
    for q in a.rolls:
        z = z_axis(q)
        assert np.allclose(z, -a.direction, atol=1e-9)
        assert abs(z[2]) < 1e-9  # orthogonal to v_b1 (T_k's z): the ideal cutting angle
    assert np.allclose(a.direction, [math.cos(theta), -math.sin(theta), 0.0], atol=1e-9)


def test_open_scene_keeps_near_the_robot_side_approach_and_cuts(open_scene):
    chooser, check = plan(open_scene, choose=True)
    assert abs(chooser.approach.theta) <= math.radians(15) and not chooser.choice.fallback
    assert check.success, check.message


def test_a_wall_on_the_robot_side_turns_the_approach(walled_scene):
    with PLANNING.build(walled_scene) as world:
        choice = choose_approach(world)
    assert abs(choice.approach.theta) >= math.radians(30) and not choice.fallback
    chooser, check = plan(walled_scene, choose=True)
    assert chooser.approach == choice.approach  # deterministic
    assert check.success, check.message
    _, fixed = plan(walled_scene, choose=False)
    assert not fixed.success  # the wall does block the -x approach


@pytest.mark.parametrize("planner", ["original", "augment"])
@pytest.mark.parametrize("model, built", [("models/actor.pt", 1), ("models/actor-v2-20d.pt", 0)])
def test_the_learned_planners_warm_up_builds_what_every_approach_choice_shares(open_scene, planner, model, built):
    """The first approach choice of a process would otherwise pay for the candidate orientations (and the hand
    proxy) inside its plan's budget; the planners' warm-up, which the service and the harness run before timed
    plans, builds them where the actor observes the approach (the shipped one), and not for a 20-D actor, which
    never chooses one."""
    from pathlib import Path

    from service.agent import scripted
    from service.planning.augment import AugmentPlanner
    from service.planning.context import PlanContext
    from service.planning.policy import OriginalPlanner

    scripted._candidates.cache_clear()
    planner_ = OriginalPlanner() if planner == "original" else AugmentPlanner()
    planner_.warm_up(open_scene, PlanContext.local(Path(__file__).resolve().parents[1] / model))
    assert scripted._candidates.cache_info().currsize == built
