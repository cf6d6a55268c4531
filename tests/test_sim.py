"""Simulation world: kinematics, collision, motion checks, virtual execution, reward and checker."""
from __future__ import annotations

import numpy as np
import pytest

from service.scene.models import Scene
from service.sim.checker import CheckFailure, check_plan
from service.sim.reward import cutting_angle, reward_terms
from service.sim.world import ExecStatus, IKReason, World, interpolate


@pytest.fixture
def world(empty_scene):
    with World(empty_scene) as w:
        yield w


def _with_obstacles(scene: Scene, obstacles: list[dict]) -> Scene:
    d = scene.model_dump()
    d["obstacles"] = obstacles
    return Scene.model_validate(d)


def test_client_binds_each_function_once_and_still_disconnects():
    import pybullet
    import pybullet_data

    from service.sim.client import Client

    client = Client(connection_mode=pybullet.DIRECT)
    assert client.getNumBodies is client.getNumBodies  # bound on first use, then an instance attribute
    assert client.getNumBodies() == 0
    client.disconnect()
    assert client._client == -1  # the base class's mark of a closed client, so its __del__ does not disconnect twice
    other = Client(connection_mode=pybullet.DIRECT)  # PyBullet may give it the closed client's id
    try:
        other.setAdditionalSearchPath(pybullet_data.getDataPath())
        other.loadURDF("plane.urdf")
        assert other.getNumBodies() == 1
        with pytest.raises(pybullet.error):  # not the other client's world through a function bound to the old id
            client.getNumBodies()
    finally:
        other.disconnect()


def test_fk_ik_round_trip_on_reachable_poses(world):
    rng = np.random.default_rng(0)
    rest = np.asarray(world.spec.rest)
    solved = 0
    for _ in range(40):
        q = np.clip(rest + rng.normal(0, 0.4, 7), world.spec.lower_array, world.spec.upper_array)
        pose = world.fk(q)
        sol = world.ik(pose.position, pose.quaternion, seed=np.clip(q + rng.normal(0, 0.05, 7),
                                                                    world.spec.lower_array, world.spec.upper_array))
        if sol.success:
            solved += 1
            back = world.fk(sol.q)
            assert np.linalg.norm(back.position - pose.position) < 1e-3
            assert world.spec.within_limits(sol.q)
    assert solved >= 36


def test_ik_reports_unreachable_pose(world):
    sol = world.ik(np.array([2.0, 0.0, 0.5]), np.array([0, 0, 0, 1.0]))
    assert not sol.success and sol.reason is IKReason.not_converged and sol.position_error > 0.5


def test_collision_true_and_false(empty_scene):
    q = np.asarray(empty_scene.start_joints)
    with World(empty_scene) as w:
        tool = w.fk(q).position
        assert not w.in_collision(q)
    blocked = _with_obstacles(empty_scene, [{"kind": "sphere", "center": list(tool), "radius": 0.03}])
    with World(blocked) as w:
        assert w.in_collision(q) and w.in_contact_exact(q)
    aside = _with_obstacles(empty_scene, [{"kind": "sphere", "center": list(tool + [0, 0.4, 0]), "radius": 0.03}])
    with World(aside) as w:
        assert not w.in_collision(q) and not w.in_contact_exact(q)


def test_fruit_and_target_branch_are_not_obstacles(empty_scene):
    q = np.asarray(empty_scene.start_joints)
    with World(empty_scene) as w:
        tool = w.fk(q).position
    d = empty_scene.model_dump()
    d["fruit"] = {"center": list(tool), "radius": 0.03}
    d["target_branch"] = {"a": list(tool - 0.05), "b": list(tool + 0.05), "radius": 0.01}
    with World(Scene.model_validate(d)) as w:
        assert not w.in_collision(q) and not w.in_contact_exact(q)


def test_fast_collision_check_agrees_with_contract_check(scene):
    rng = np.random.default_rng(1)
    with World(scene) as w:
        for _ in range(150):
            q = rng.uniform(w.spec.lower_array, w.spec.upper_array)
            assert w.in_collision(q) == w.in_contact_exact(q)


def test_contacts_name_the_links_and_bodies_that_make_a_configuration_collide(scene):
    rng = np.random.default_rng(3)
    touching = 0
    with World(scene) as w:
        for _ in range(400):
            q = rng.uniform(w.spec.lower_array, w.spec.upper_array)
            pairs = w.contacts(q)
            assert bool(pairs) == w.in_collision(q)
            touching += bool(pairs)
            for link, body in pairs:
                assert body in w.obstacle_bodies
                assert w.client.getClosestPoints(w.robot.body, body, w.margin + 1e-6, linkIndexA=link)
    assert touching >= 5  # enough touching configurations for the check to mean something


def test_a_parked_robot_comes_back_where_it_was(scene):
    rng = np.random.default_rng(2)
    with World(scene) as w:
        qs = [rng.uniform(w.spec.lower_array, w.spec.upper_array) for _ in range(60)]
        tools = [w.fk(q).position for q in qs]
        for q, tool in zip(qs, tools):
            w.in_collision(q)  # the same configuration before and after: the robot does not set its joints again
            with w.robot_parked():
                w.client.performCollisionDetection()
                assert w.client.getBasePositionAndOrientation(w.robot.body)[0][2] < -50
            assert np.allclose(w.fk(q).position, tool, atol=1e-9)
            assert w.in_collision(q) == w.in_contact_exact(q)


def test_motion_check_finds_thin_obstacle_a_coarse_check_misses(empty_scene):
    with World(empty_scene) as w:
        q0 = np.asarray(empty_scene.start_joints)
        q1 = q0.copy()
        q1[0] += 1.0  # swing the arm about its base
        mid = interpolate(q0, q1, 0.01)
        tool_mid = w.fk(mid[len(mid) // 2]).position
    wire = _with_obstacles(empty_scene, [{"kind": "capsule", "a": list(tool_mid - [0, 0, 0.3]),
                                          "b": list(tool_mid + [0, 0, 0.3]), "radius": 0.002}])
    with World(wire) as w:
        assert not w.in_collision(q0) and not w.in_collision(q1)
        assert w.motion_free(q0, q1, resolution=1.0)  # endpoints only: misses the wire
        assert not w.motion_free(q0, q1, resolution=0.01)


def test_interpolate_respects_resolution():
    q0, q1 = np.zeros(7), np.array([0.1, -0.05, 0, 0, 0, 0, 0.033])
    path = interpolate(q0, q1, 0.01)
    assert np.all(np.abs(np.diff(path, axis=0)) <= 0.01 + 1e-12)
    assert np.allclose(path[0], q0) and np.allclose(path[-1], q1)


def test_virtual_execution_statuses(empty_scene):
    q = np.asarray(empty_scene.start_joints)
    with World(empty_scene) as w:
        pose = w.fk(q)
        ok = w.execute(q, np.array([0.0, 0.0, -1.0]), pose.quaternion, lam=0.03, gamma=0.3)
        assert ok.status is ExecStatus.valid
        assert np.linalg.norm(ok.pose.position - (pose.position + [0, 0, -0.03])) < 2e-3
        far = w.execute(q, np.array([10.0, 0, 0]), pose.quaternion, lam=1.0, gamma=0.3)
        assert far.status is ExecStatus.invalid_ik and np.array_equal(far.q, q)
    below = _with_obstacles(empty_scene, [{"kind": "box", "center": list(pose.position - [0, 0, 0.045]),
                                           "half_extents": [0.1, 0.1, 0.002], "quaternion": [0, 0, 0, 1]}])
    with World(below) as w:
        hit = w.execute(q, np.array([0.0, 0.0, -1.0]), pose.quaternion, lam=0.06, gamma=0.3)
        assert hit.status is ExecStatus.collision and np.array_equal(hit.q, q)


def test_reward_signs():
    for d, alpha, dq in [(0.0, np.pi / 2, np.zeros(7)), (0.3, 0.1, np.full(7, 0.1)), (0.05, 3.0, np.ones(7))]:
        t = reward_terms(d, alpha, dq, collision=False, invalid=False)
        assert t.distance <= 0 and t.pos <= 0 and t.traj <= 0 and t.collision == 0 and t.valid == 0
        assert t.total <= 0
    assert reward_terms(0, np.pi / 2, np.zeros(7), False, False).total == 0.0
    bad = reward_terms(0.1, 1.0, np.zeros(7), collision=True, invalid=True)
    assert bad.collision == -100 and bad.valid == -100
    assert cutting_angle(np.array([1, 0, 0.0]), np.array([0, 0, 1.0])) == pytest.approx(np.pi / 2)


def test_checker_verdicts(empty_scene):
    q0 = list(empty_scene.start_joints)
    assert check_plan(empty_scene, []).failure is CheckFailure.empty_path
    assert check_plan(empty_scene, [[0.1] * 7]).failure is CheckFailure.wrong_start
    assert check_plan(empty_scene, [q0, q0[:3] + [0.5] + q0[4:]]).failure is CheckFailure.joint_limits
    far = check_plan(empty_scene, [q0])
    assert far.failure is CheckFailure.not_at_target and far.final_distance_m > 0.02
    with pytest.raises(ValueError):
        check_plan(empty_scene, [q0], delta=0.05)
