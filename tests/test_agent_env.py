"""The original agent's environment: observation, reward signs, rejection, termination, truncation, seeding."""
from __future__ import annotations

import math

import numpy as np
import pytest

from service.agent import observation as ob
from service.agent.env import SUCCESS_BONUS, PickEnv
from service.dataset.generator import generate_scene, scene_rng
from service.scene.models import Scene


@pytest.fixture(scope="module")
def generated():
    return generate_scene(scene_rng(0, "pytest-agent", 0), "simple", "pytest-agent-0")


@pytest.fixture(scope="module")
def scene(generated) -> Scene:
    return generated.scene


@pytest.fixture(scope="module")
def env(scene):
    e = PickEnv([scene], seed=0, max_steps=50)
    yield e
    e.close()


def hold_action(obs: np.ndarray, dp=(0.0, 0.0, 0.0)) -> np.ndarray:
    """dp in T_k and "keep the current orientation" (the observation's own quaternion)."""
    return np.concatenate([np.asarray(dp, np.float32), obs[ob.QUAT]]).astype(np.float32)


def test_observation_shape_and_bounds(env):
    rng = np.random.default_rng(0)
    obs, info = env.reset()
    assert obs.shape == (20,) and obs.dtype == np.float32
    seen = [obs]
    for _ in range(10):
        obs, *_ = env.step(rng.uniform(-1, 1, 7).astype(np.float32))
        seen.append(obs)
    for o in seen:
        assert np.all(o >= -1.0) and np.all(o <= 1.0), o
        assert env.observation_space.contains(o)
        assert math.isclose(float(np.linalg.norm(o[ob.QUAT])), 1.0, rel_tol=1e-5)
        assert o[ob.QUAT][3] >= 0.0
        assert math.isclose(float(np.linalg.norm(o[ob.VB2])), 1.0, rel_tol=1e-5)
        assert o[ob.COLLISION] in (0.0, 1.0)
    # the position in T_k is -(vector to k), rescaled; d matches it
    p = ob.tool_pos_local(seen[-1])
    assert math.isclose(math.tanh(float(np.linalg.norm(p)) / 0.1), float(seen[-1][ob.DIST]), abs_tol=1e-4)


def test_action_to_world_and_degenerate_quaternion(env):
    env.reset()
    dp, q = ob.action_to_world(env.frame, np.array([2.0, 0, 0, 0, 0, 0, 0]))
    np.testing.assert_allclose(dp, env.frame.rotation[:, 0], atol=1e-9)  # clipped to 1 along T_k's x
    np.testing.assert_allclose(abs(float(np.dot(q, env.frame.quat_to_world(ob.CUT_QUAT_LOCAL)))), 1.0, atol=1e-9)
    hold = np.array([0.0, 0.0, 0.0, 1.0])
    _, q = ob.action_to_world(env.frame, np.zeros(7), hold=hold)
    np.testing.assert_allclose(abs(float(np.dot(q, env.frame.quaternion))), 1.0, atol=1e-9)


def test_reward_terms_are_penalties(env):
    rng = np.random.default_rng(1)
    env.reset()
    for _ in range(15):
        _, r, term, trunc, info = env.step(rng.uniform(-1, 1, 7).astype(np.float32))
        t = info["terms"]
        for name in ("distance", "pos", "traj", "collision", "valid"):
            assert getattr(t, name) <= 0.0, name
        assert math.isclose(r, t.total + (SUCCESS_BONUS if info["success"] else 0.0))
        if term or trunc:
            break


def test_rejected_move_keeps_the_arm_and_costs_100(generated):
    data = dict(generated.data, id="pytest-agent-wall")
    probe = PickEnv([generated.scene], seed=0)
    probe.reset()
    p = probe.world.fk(probe.q).position
    probe.close()
    # a sphere 9 cm below the tool (which points down at the start): the second step down hits it
    data["obstacles"] = list(data["obstacles"]) + [
        {"kind": "sphere", "center": [float(p[0]), float(p[1]), float(p[2] - 0.09)], "radius": 0.03}]
    env = PickEnv([Scene.model_validate(data)], seed=0)
    obs, _ = env.reset()
    down = env.frame.vector_to_local(np.array([0.0, 0.0, -1.0]))
    statuses = []
    for _ in range(4):
        q_before = env.q.copy()
        obs, r, term, trunc, info = env.step(hold_action(obs, down / np.abs(down).max()))
        statuses.append(info["status"])
        if info["status"] == "collision":
            np.testing.assert_array_equal(env.q, q_before)
            assert info["terms"].collision == -100.0 and info["terms"].traj == 0.0
            assert r <= -100.0
            assert obs[ob.COLLISION] == 1.0
            assert not term and not trunc
    env.close()
    assert "collision" in statuses


def test_terminates_on_success(env, generated):
    obs, _ = env.reset(options={"start_q": generated.cutting_q})
    obs, r, term, trunc, info = env.step(hold_action(obs))
    assert info["status"] == "valid" and info["success"]
    assert term and not trunc
    assert r > SUCCESS_BONUS - 1.0


def test_truncates_at_the_step_limit(scene):
    env = PickEnv([scene], seed=0, max_steps=3)
    obs, _ = env.reset()
    flags = []
    for _ in range(3):
        obs, r, term, trunc, info = env.step(hold_action(obs))
        flags.append((term, trunc))
    env.close()
    assert flags == [(False, False), (False, False), (False, True)]


def test_seeded_reset_and_step_are_deterministic(scene, generated):
    other = Scene.model_validate(dict(generated.data, id="pytest-agent-copy",
                                      start_joints=list(np.asarray(scene.start_joints) + 0.02)))
    runs = []
    for _ in range(2):
        env = PickEnv([scene, other], seed=7)
        rng = np.random.default_rng(3)
        trace = []
        for _ in range(3):
            obs, info = env.reset()
            trace.append((info["scene_id"], obs.tobytes()))
            for _ in range(3):
                obs, r, *_ = env.step(rng.uniform(-1, 1, 7).astype(np.float32))
                trace.append((obs.tobytes(), r))
        env.close()
        runs.append(trace)
    assert runs[0] == runs[1]
    env = PickEnv([scene, other], seed=0)
    a = env.reset(seed=11)[0]
    b = env.reset(seed=11)[0]
    env.close()
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("kind", ["fan", "approach"])
def test_an_extension_extends_the_observation_without_changing_the_first_20(scene, env, kind):
    """Besides the appended values only the tool position may differ, and only where the approach's aim point is
    not k (tests/test_aims.py observes one that is not)."""
    from service.agent.extension import scene_view
    from service.scene.frames import scene_frame

    ext_env = PickEnv([scene], seed=0, max_steps=50, obs_extension=kind)
    try:
        a, _ = env.reset(seed=3)
        b, _ = ext_env.reset(seed=3)
        assert b.shape == (ob.obs_dim(kind),) and ext_env.observation_space.contains(b)
        expected, obs_frame = scene_view(kind, ext_env.world, scene_frame(scene))
        same = np.ones(ob.OBS_DIM, bool)
        if not np.array_equal(obs_frame.origin, scene_frame(scene).origin):
            same[ob.POS] = False
        rng = np.random.default_rng(1)
        for _ in range(5):
            assert np.array_equal(a[same], b[: ob.OBS_DIM][same]) and np.array_equal(b[ob.OBS_DIM:], expected)
            action = rng.uniform(-1, 1, 7).astype(np.float32)
            a, *_ = env.step(action)
            b, *_ = ext_env.step(action)
    finally:
        ext_env.close()


def test_the_approach_extension_is_the_demonstrators_choice(scene):
    from service.agent.extension import chosen, chosen_approach, scene_extension
    from service.agent.scripted import choose_approach
    from service.scene.frames import scene_frame
    from service.sim.world import PLANNING, GoalRegion

    frame = scene_frame(scene)
    with PLANNING.build(scene) as world:
        choice = choose_approach(world, frame).approach
        extra = scene_extension("approach", world, frame)
        assert chosen_approach(world, frame) is chosen_approach(world, frame)  # memoised per scene content
        default = chosen(world, frame)
        world.goal = GoalRegion(delta=0.5 * world.goal.delta, epsilon=world.goal.epsilon)
        # whether a dry run reached depends on the goal region a request asks for: a stricter one is its own entry
        assert chosen(world, frame) is not default and chosen(world, frame) is chosen(world, frame)
    assert extra.shape == (ob.APPROACH_DIM,) and np.all(np.abs(extra) <= 1.0)
    np.testing.assert_allclose(extra[:3], choice.direction, atol=1e-6)
    np.testing.assert_allclose(extra[3:], choice.rolls[0], atol=1e-6)
    assert abs(float(np.linalg.norm(extra[:3])) - 1.0) < 1e-6


@pytest.mark.parametrize("kind", ["fan", "approach"])
def test_planners_feed_the_extension_to_an_actor_trained_with_it(scene, tmp_path, kind):
    import json

    import torch

    from service.agent.policy import Actor, save_actor
    from service.planning.context import PlanContext
    from service.planning.policy import OriginalPlanner

    torch.manual_seed(0)
    path, meta = save_actor(Actor(ob.obs_dim(kind), obs_extension=kind), tmp_path / f"{kind}-actor.pt")
    assert json.loads(meta.read_text())["obs_extension"] == kind
    context = PlanContext.local(str(path))
    assert context.policy().obs_extension == kind
    planner = OriginalPlanner(max_steps=5)
    planner.warm_up(scene, context)
    result = planner.plan(scene, budget_s=5.0, seed=0, context=context)
    # a 20-D observation would not even pass the first layer; five steps (patience is 8) or a success
    assert result.steps == 5 or result.success
    assert ("extension" in result.timing) and (kind != "approach" or result.timing["extension"] > 0.0)


def test_an_actor_saved_without_its_extension_is_told_by_its_input_size():
    from service.agent.policy import Actor

    assert Actor(ob.OBS_DIM).obs_extension == "none" and Actor(ob.EXT_OBS_DIM).obs_extension == "fan"
    with pytest.raises(ValueError, match="obs_extension"):
        Actor(ob.OBS_DIM, obs_extension="approach")


def test_the_approach_choice_stops_at_its_deadline_and_is_not_kept(scene):
    import time

    import torch

    from service.agent import extension
    from service.agent.policy import Actor, ActorPolicy
    from service.agent.rollout import PolicyRollout, policy_chooser
    from service.agent.scripted import choose_approach
    from service.scene.frames import scene_frame
    from service.sim.world import PLANNING

    frame = scene_frame(scene)
    with PLANNING.build(scene) as world:
        full = choose_approach(world, frame)
        assert not full.truncated
        t0 = time.monotonic()
        cut = choose_approach(world, frame, deadline=t0)
        assert cut.truncated and cut.poses == 0 and cut.dry_runs == 0 and cut.approach.theta == 0.0
        assert time.monotonic() - t0 < 0.5 * full.time_s
        extension.forget_choices()
        extension.chosen_approach(world, frame, deadline=time.monotonic())
        assert len(extension._choices) == 0  # a cut-short choice is not memoised
        # a plan whose budget is spent by the choice ends as a timeout, on time
        torch.manual_seed(0)
        policy = ActorPolicy(Actor(ob.obs_dim("approach"), obs_extension="approach"))
        rollout = PolicyRollout(policy_chooser(policy), "original", obs_extension="approach")
        budget = 0.2 * full.time_s
        t0 = time.monotonic()
        plan = rollout.run(scene, world, budget_s=budget, seed=0)
        assert plan.failure.value == "timeout" and time.monotonic() - t0 < budget + 0.1
