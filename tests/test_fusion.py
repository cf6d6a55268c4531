"""Policy reconstruction (service.fusion) and the augment planner (service.planning.augment)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from service.agent.observation import CUT_QUAT_LOCAL, canonical_quat
from service.experience.experience import Experience, RiskCell
from service.experience.gmm import QuaternionGMM, WeightedGMM
from service.fusion.reconstruct import (
    Candidate,
    FusionParams,
    Outcome,
    Source,
    experience_action,
    fuse,
    positive_weights,
    reconstruct_action,
    rejection_loop,
    slerp_parameter,
    transition_reward,
)
from service.scene.features import compute_features
from service.scene.geometry import normalize, quat_angle
from service.scene.models import Scene
from service.sim.world import ExecStatus, Execution, Pose


# --- helpers ---------------------------------------------------------------------------------------------------

def _cell(center=(0.0, 0.0, 0.0), size=2.0, p_mean=(0.0, 0.0, 0.0), p_var=1e-5, q_mean=CUT_QUAT_LOCAL,
          q_var=1e-3, index=(0, 0, 0)) -> RiskCell:
    pg = WeightedGMM(np.ones(1), np.asarray(p_mean, float)[None], np.eye(3)[None] * p_var)
    qg = QuaternionGMM(normalize(np.asarray(q_mean, float)), WeightedGMM(np.ones(1), np.zeros((1, 3)),
                                                                          np.eye(3)[None] * q_var))
    return RiskCell(index, np.asarray(center, float), size, 1.0, 0.1, 0.1, 0.0, pg, qg)


def _experience(scene: Scene, cells) -> Experience:
    return Experience("exp-test", "panda", scene.id, compute_features(scene), tuple(cells))


def _execution(valid: bool) -> Execution:
    pose = Pose(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))
    return Execution(ExecStatus.valid if valid else ExecStatus.collision, np.zeros(7), pose)


def _action(p, q=(0.0, 0.0, 0.0, 1.0)) -> np.ndarray:
    return np.concatenate([np.asarray(p, float), normalize(np.asarray(q, float))])


class FakeEvaluator:
    """evaluate(action, source) with rewards and validity per source chosen by the test."""

    def __init__(self, theta=(-1.0, True), expert=(-2.0, True), mix=(-3.0, True)):
        self.table = {Source.policy: theta, Source.experience: expert, Source.fusion: mix}
        self.calls: list[Source] = []

    def __call__(self, action, source):
        self.calls.append(source)
        r, valid = self.table[source]
        r = r(len(self.calls)) if callable(r) else r
        return Candidate(np.asarray(action, float), source, _execution(valid), float(r))


def _loop(ev, epsilon=3, **kw):
    return rejection_loop(lambda i: _action([0.1 * i, 0, 0]), lambda i: _action([0, 0.5, 0], CUT_QUAT_LOCAL),
                          ev, FusionParams(epsilon=epsilon, max_step_s=60.0, **kw))


# --- positive weights -----------------------------------------------------------------------------------------

def test_weights_positive_normalised_and_monotone():
    for r_t, r_e in [(-1.0, -2.0), (-100.0, -0.5), (-0.5, -100.0), (-3.0, -3.0), (-1e4, -1e-3)]:
        w_t, w_e = positive_weights(r_t, r_e, tau=0.25)
        assert w_t > 0 and w_e > 0
        assert w_t + w_e == pytest.approx(1.0)
    assert positive_weights(-2.0, -2.0) == pytest.approx((0.5, 0.5))
    # w_E increases with r_E, decreases with r_theta; the better action gets the larger weight.
    rs = np.linspace(-5, 0, 21)
    w_E = [positive_weights(-2.0, r, 0.5)[1] for r in rs]
    assert np.all(np.diff(w_E) > 0)
    w_E = [positive_weights(r, -2.0, 0.5)[1] for r in rs]
    assert np.all(np.diff(w_E) < 0)
    assert positive_weights(-1.0, -3.0)[0] > positive_weights(-1.0, -3.0)[1]
    # shift invariance, temperature: a larger tau gives more even weights
    assert positive_weights(-1.0, -2.0, 0.3) == pytest.approx(positive_weights(-11.0, -12.0, 0.3))
    assert positive_weights(-1.0, -2.0, 10.0)[1] > positive_weights(-1.0, -2.0, 0.1)[1]
    with pytest.raises(ValueError):
        positive_weights(-1.0, -2.0, 0.0)


# --- fusion and the SLERP parameter ------------------------------------------------------------------------

def test_position_is_the_weighted_mean():
    a_t, a_e = _action([1.0, 0.0, -1.0]), _action([0.0, 1.0, 1.0])
    mix = fuse(a_t, a_e, 0.25, 0.75)
    assert mix[:3] == pytest.approx([0.25, 0.75, 0.5])
    assert np.linalg.norm(mix[3:]) == pytest.approx(1.0)


def test_slerp_more_weight_on_experience_moves_q_toward_q_E():
    q_t = np.array([0.0, 0.0, 0.0, 1.0])
    q_e = canonical_quat(CUT_QUAT_LOCAL)
    a_t, a_e = _action([0, 0, 0], q_t), _action([0, 0, 0], q_e)
    assert slerp_parameter(0.2, 0.8) == pytest.approx(0.8)
    dist_to_e = [quat_angle(fuse(a_t, a_e, 1.0 - w, w)[3:], q_e) for w in (0.01, 0.25, 0.5, 0.75, 0.99)]
    assert np.all(np.diff(dist_to_e) < 0)
    # the endpoints: (almost) all weight on one parent gives (almost) its orientation
    assert quat_angle(fuse(a_t, a_e, 1e-9, 1 - 1e-9)[3:], q_e) < 1e-6
    assert quat_angle(fuse(a_t, a_e, 1 - 1e-9, 1e-9)[3:], q_t) < 1e-6
    # angle split in proportion to the weights (SLERP is uniform in angle)
    total = quat_angle(q_t, q_e)
    assert quat_angle(fuse(a_t, a_e, 0.75, 0.25)[3:], q_t) == pytest.approx(0.25 * total, rel=1e-6)


def test_slerp_takes_the_shorter_arc():
    q_t = np.array([0.0, 0.0, 0.0, 1.0])
    q_e = np.array([0.0, 0.0, math.sin(0.4), math.cos(0.4)])  # 0.8 rad about z
    a_t = _action([0, 0, 0], q_t)
    mix_pos = fuse(a_t, _action([0, 0, 0], q_e), 0.5, 0.5)[3:]
    mix_neg = fuse(a_t, _action([0, 0, 0], -q_e), 0.5, 0.5)[3:]  # same rotation, q_t . q_E < 0
    assert quat_angle(mix_pos, mix_neg) < 1e-9
    assert quat_angle(mix_neg, q_t) == pytest.approx(0.4, abs=1e-9)  # half of 0.8 rad, not of 2 pi - 0.8


# --- experience action ----------------------------------------------------------------------------------

def test_experience_action_is_displacement_to_sample_in_step_units():
    rng = np.random.default_rng(0)
    near = _cell(p_mean=(0.01, -0.02, 0.0), p_var=1e-12)
    a = experience_action(near, np.zeros(3), rng)
    assert a[:3] == pytest.approx(np.array([0.01, -0.02, 0.0]) / 0.03, abs=1e-4)
    far = _cell(p_mean=(0.3, 0.0, -0.15), p_var=1e-12)
    a = experience_action(far, np.zeros(3), rng)
    assert np.max(np.abs(a[:3])) == pytest.approx(1.0)
    assert a[:3] == pytest.approx([1.0, 0.0, -0.5], abs=1e-4)  # direction kept, largest component 1
    assert quat_angle(a[3:], CUT_QUAT_LOCAL) < 0.2
    # seeded
    assert np.array_equal(experience_action(near, np.zeros(3), np.random.default_rng(5)),
                          experience_action(near, np.zeros(3), np.random.default_rng(5)))


# --- the rejection loop -----------------------------------------------------------------------------------

def test_mix_accepted_when_valid_and_better_than_both():
    ev = FakeEvaluator(theta=(-1.0, True), expert=(-2.0, True), mix=(-0.5, True))
    rec = _loop(ev)
    assert rec.outcome is Outcome.fused and rec.source is Source.fusion and rec.rejections == 0
    assert rec.in_risk_cell and ev.calls == [Source.policy, Source.experience, Source.fusion]


def test_after_epsilon_rejections_the_better_valid_parent():
    ev = FakeEvaluator(theta=(-1.0, True), expert=(-2.0, True), mix=(-1.5, True))  # mix never beats theta
    rec = _loop(ev, epsilon=3)
    assert rec.outcome is Outcome.better_parent and rec.rejections == 3 and rec.rounds == 3
    assert rec.source is Source.policy and rec.reward == -1.0
    ev = FakeEvaluator(theta=(-2.0, True), expert=(-1.0, True), mix=(-0.5, False))  # the mix is invalid
    rec = _loop(ev, epsilon=2)
    assert rec.outcome is Outcome.better_parent and rec.rejections == 2 and rec.source is Source.experience


def test_valid_parent_wins_over_a_better_scored_invalid_one():
    ev = FakeEvaluator(theta=(-0.1, False), expert=(-2.0, True), mix=(-5.0, True))
    rec = _loop(ev, epsilon=2)
    assert rec.outcome is Outcome.better_parent and rec.source is Source.experience and rec.execution.valid


def test_neither_parent_valid_is_reported():
    ev = FakeEvaluator(theta=(-100.0, False), expert=(-101.0, False), mix=(-100.5, False))
    rec = _loop(ev, epsilon=2)
    assert rec.outcome is Outcome.no_valid and rec.rejections == 2 and not rec.execution.valid
    assert rec.source is Source.policy  # the better-scored of the two
    assert rec.to_decision().info["outcome"] == "no_valid"


def test_best_parent_over_all_rounds():
    # theta improves with every call: the last round's theta is the best parent
    ev = FakeEvaluator(theta=(lambda n: -10.0 + n, True), expert=(-20.0, True), mix=(-30.0, True))
    rec = _loop(ev, epsilon=3)
    assert rec.source is Source.policy and rec.reward == pytest.approx(-10.0 + 7)  # 7th call: round 3's theta
    assert rec.action[0] == pytest.approx(0.2)


def test_loop_stops_at_the_deadline():
    ev = FakeEvaluator(theta=(-1.0, True), expert=(-2.0, True), mix=(-1.5, True))
    rec = rejection_loop(lambda i: _action([0, 0, 0]), lambda i: _action([0, 0, 0]), ev,
                         FusionParams(epsilon=100, max_step_s=60.0), deadline=-1.0)
    assert rec.outcome is Outcome.deadline and rec.rounds == 1 and rec.source is Source.policy


# --- against a world ---------------------------------------------------------------------------------------

def _ctx(scene, q=None, rng=None):
    from service.agent.observation import observe
    from service.agent.rollout import StepContext
    from service.scene.frames import scene_frame
    from service.sim.world import PLANNING

    world = PLANNING.build(scene)
    frame = scene_frame(scene)
    q = np.asarray(scene.start_joints if q is None else q, float)
    return StepContext(world, frame, q, observe(world, q, False, frame), rng or np.random.default_rng(0), 0, None,
                       float("inf"), {})


def _context(actor_path, experiences, rank=1):
    from service.planning.context import ExperienceBase, PlanContext

    return PlanContext.local(actor_path, ExperienceBase.from_experiences(experiences), rank=rank)


def test_outside_every_risk_cell_the_action_is_a_theta(open_scene, actor_path):
    from service.agent.policy import cached_actor

    policy = cached_actor(actor_path)
    ctx = _ctx(open_scene)
    try:
        a_theta = policy.act(ctx.obs, deterministic=True)
        far = _experience(open_scene, [_cell(center=(0.0, 0.0, 0.0), size=0.02)])  # only around k
        for exp in (far, None):
            rec = reconstruct_action(ctx, policy, exp, FusionParams())
            assert rec.outcome is Outcome.outside and rec.source is Source.policy and not rec.in_risk_cell
            assert np.array_equal(rec.action, a_theta) and rec.rejections == 0 and rec.execution is None
        # inside a risk cell, the candidates are executed and scored with the environment's reward
        near = _experience(open_scene, [_cell(size=2.0)])
        rec = reconstruct_action(ctx, policy, near, FusionParams(max_step_s=60.0))
        assert rec.in_risk_cell and rec.execution is not None and rec.cell == (0, 0, 0)
        assert rec.reward == pytest.approx(transition_reward(ctx.world, ctx.q, rec.execution)[0])
    finally:
        ctx.world.close()


def test_transition_reward_is_the_environments(open_scene):
    from service.agent.env import PickEnv

    env = PickEnv([open_scene], seed=0)
    try:
        env.reset(options={"scene": 0})
        rng = np.random.default_rng(1)
        for _ in range(4):
            q0 = env.q.copy()
            a = rng.uniform(-1, 1, 7).astype(np.float32)
            from service.agent.observation import GAMMA, LAMBDA, action_to_world

            dp, qt = action_to_world(env.frame, a)
            ex = env.world.execute(q0, dp, qt, LAMBDA, GAMMA)
            _, r_env, *_ = env.step(a)
            assert transition_reward(env.world, q0, ex)[0] == pytest.approx(r_env)
    finally:
        env.close()


def test_augment_plan_is_deterministic_and_consistent_with_the_checker(open_scene, actor_path):
    from service.planning.augment import AugmentPlanner
    from service.sim.checker import check_plan

    exp = _experience(open_scene, [_cell(size=2.0)])  # one risk cell over the whole workspace, GMMs at k
    planner = AugmentPlanner(max_steps=20, max_step_s=60.0, polish_s=60.0)  # no clock-bound stop
    a = planner.plan(open_scene, budget_s=120.0, seed=3, context=_context(actor_path, [exp]))
    b = planner.plan(open_scene, budget_s=120.0, seed=3, context=_context(actor_path, [exp]))
    assert a.joint_path == b.joint_path and a.details["decisions"] == b.details["decisions"]
    assert a.experience is not None and a.experience.id == "exp-test" and a.experience.similarity == pytest.approx(1)
    assert len(a.details["decisions"]) == a.steps
    assert all(d["in_risk_cell"] for d in a.details["decisions"])
    assert check_plan(open_scene, a.joint_path).success == a.success
    assert a.success  # the experience leads straight to the cutting pose in the open scene
    sm = a.details["smoothing"]  # shortcutting: never longer, endpoints kept, still passes the checker
    assert a.path_length_m <= sm["raw_path_length_m"] + 1e-12 and len(a.joint_path) == sm["waypoints"]
    assert a.joint_path[0] == pytest.approx(list(open_scene.start_joints))
    raw = AugmentPlanner(max_steps=20, max_step_s=60.0, smooth=False).plan(
        open_scene, budget_s=120.0, seed=3, context=_context(actor_path, [exp]))
    assert raw.joint_path[-1] == pytest.approx(a.joint_path[-1]) and len(raw.joint_path) == sm["raw_waypoints"]
    greedy = AugmentPlanner(max_steps=20, max_step_s=60.0, polish_s=0.0).plan(  # the greedy pass alone
        open_scene, budget_s=120.0, seed=3, context=_context(actor_path, [exp]))
    assert greedy.details["smoothing"]["accepted"]["partial"] == 0 < sm["accepted"]["partial"]
    assert a.path_length_m <= greedy.path_length_m + 1e-12 and check_plan(open_scene, greedy.joint_path).success
    with pytest.raises(ValueError, match="polish"):
        AugmentPlanner(polish_s=-1.0)

    # a random actor without experience does not get there; the result still agrees with the checker
    c = planner.plan(open_scene, budget_s=120.0, seed=3, context=_context(actor_path, []))
    assert c.details["reconstruction"] == "no_experience" and c.experience is None
    assert check_plan(open_scene, c.joint_path).success == c.success
    assert set(c.details["sources"]) == {"policy"}

    # gated: below the similarity gate the plan is the original agent's
    from service.planning.policy import OriginalPlanner

    gated = AugmentPlanner(max_steps=20, similarity_gate=1.01, max_step_s=60.0)  # above any similarity
    g = gated.plan(open_scene, budget_s=120.0, seed=3, context=_context(actor_path, [exp]))
    o = OriginalPlanner(max_steps=20).plan(open_scene, budget_s=120.0, seed=3, context=_context(actor_path, []))
    assert g.details["reconstruction"] == "gated" and g.joint_path == o.joint_path
    assert g.experience.id == "exp-test" and g.experience.similarity == pytest.approx(1)


def test_registry_and_chooser_protocol(open_scene, actor_path):
    from service.agent.policy import cached_actor
    from service.agent.rollout import PolicyRollout
    from service.planning.augment import AugmentChooser, augment_chooser
    from service.planning.planners import StepPlanner, get_planner

    assert isinstance(get_planner("augment"), StepPlanner) and isinstance(get_planner("original"), StepPlanner)
    assert not isinstance(get_planner("ompl:rrtconnect"), StepPlanner)

    chooser = augment_chooser(cached_actor(actor_path), _experience(open_scene, [_cell()]), epsilon=2)
    assert isinstance(chooser, AugmentChooser) and chooser.params.epsilon == 2
    ctx = _ctx(open_scene)
    try:
        decision, ex = PolicyRollout(chooser, "augment").step(ctx)
        assert decision.source in ("policy", "experience", "fusion") and decision.in_risk_cell
        assert decision.execution is ex  # the chooser's own execution is reused
        assert 0 <= decision.rejections <= 2
    finally:
        ctx.world.close()
