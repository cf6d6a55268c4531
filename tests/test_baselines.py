"""OMPL baselines behind the planner registry, every plan judged by the contract's checker.

The planners run with `stop_on_first` and a generous but bounded budget, so that the file stays well
under 90 s on two busy cores; the 2 s benchmark itself is `python -m bench.planners`.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet
import pytest

from service.baselines.ompl_planners import OmplOptions, sample_cutting_goals
from service.planning.context import PlanContext
from service.planning.planners import (Planner, UnknownPlanner, get_planner, planner_names, register,
                                       unregister)
from service.scene.features import ObstacleArrays
from service.scene.models import Failure, Scene, load_scene
from service.sim.checker import CheckFailure, check_plan
from service.sim.world import PLANNING, GoalRegion, World

OMPL = ["ompl:rrtconnect", "ompl:rrtstar", "ompl:bitstar", "ompl:aorrtc"]
BUDGET_S = 25.0
"""Generous but bounded: with stop_on_first the planners return at their first solution (1-5 s here)."""
WALL = {"kind": "box", "center": [0.45, 0.0, 0.58], "half_extents": [0.004, 0.12, 0.04],
        "quaternion": [0, 0, 0, 1]}
"""A thin wall between the start tool position and k: no straight joint motion reaches a cutting pose."""


def _with_obstacles(scene: Scene, obstacles: list[dict]) -> Scene:
    d = scene.model_dump()
    d["obstacles"] = obstacles
    return Scene.model_validate(d)


@pytest.fixture(scope="module")
def wall_scene() -> Scene:
    return _with_obstacles(load_scene(str(Path(__file__).parent / "fixtures" / "orchard-0042.json")), [WALL])


def _planner(name: str) -> Planner:
    return get_planner(name, stop_on_first=True, max_goals=4)


def _plan(planner, scene: Scene, budget_s: float, seed: int = 0):
    return planner.plan(scene, budget_s=budget_s, seed=seed, context=PlanContext.local())


def _assert_valid_plan(scene: Scene, result, name: str):
    assert result.planner == name and result.scene_id == scene.id
    assert result.success and result.failure is None, result.details.get("reason")
    assert np.allclose(result.joint_path[0], scene.start_joints, atol=0, rtol=0)
    assert len(result.tool_path) == len(result.joint_path) and len(result.tool_path[0]) == 7
    check = check_plan(scene, result.joint_path)
    assert check.success, check.message
    assert result.path_length_m == pytest.approx(check.path_length_m, rel=1e-9)
    assert 0.0 < result.planning_time_s < BUDGET_S + 1.0
    return check


def test_registry_lists_and_builds_the_ompl_planners():
    names = planner_names()
    assert set(OMPL) <= set(names) and {"original", "augment"} <= set(names)
    for name in OMPL:
        p = get_planner(name)
        assert isinstance(p, Planner) and p.name == name
    with pytest.raises(UnknownPlanner, match="unknown planner 'nope'"):
        get_planner("nope")


def test_register_a_custom_planner(empty_scene):
    class Fixed:
        def __init__(self, scale=1.0):
            self.name, self.scale = "test:fixed", scale

        def plan(self, scene, *, budget_s=2.0, seed=0, context):
            raise NotImplementedError

    register("test:fixed", Fixed)
    try:
        p = get_planner("test:fixed", scale=2.0)
        assert isinstance(p, Planner) and p.scale == 2.0 and "test:fixed" in planner_names()
    finally:
        unregister("test:fixed")
    assert "test:fixed" not in planner_names()


@pytest.mark.parametrize("name", OMPL)
def test_solves_empty_scene(name, empty_scene):
    result = _plan(_planner(name), empty_scene, BUDGET_S)
    _assert_valid_plan(empty_scene, result, name)
    assert result.details["goal_states"] >= 1 and "simplified" in result.details


@pytest.mark.parametrize("name", OMPL)
def test_detours_around_a_wall(name, wall_scene):
    result = _plan(_planner(name), wall_scene, BUDGET_S)
    check = _assert_valid_plan(wall_scene, result, name)
    start, final = np.asarray(wall_scene.start_joints), np.asarray(result.joint_path[-1])
    with World(wall_scene) as w:
        assert not w.motion_free(start, final), "the straight motion to this goal should hit the wall"
    assert len(result.joint_path) >= 3 and check.path_length_m > 0.05


def test_reruns_reproduce(wall_scene):
    a = _plan(_planner("ompl:rrtconnect"), wall_scene, BUDGET_S, seed=3)
    b = _plan(_planner("ompl:rrtconnect"), wall_scene, BUDGET_S, seed=3)
    assert a.success and b.success
    assert np.array_equal(np.asarray(a.joint_path), np.asarray(b.joint_path))


def test_a_first_solution_is_improved_for_improve_s_then_the_search_stops(wall_scene):
    """The same seed finds the same first solution; going on for 0.5 s never makes it longer (joint space, OMPL's
    objective; on this scene AORRTC finds nothing shorter in that time) and the search then stops instead of running
    to its budget. Improving never eats the tool-path shortcut's time: with `improve_s` longer than the budget the
    search stops `shortcut_s` before its end, and the shortcut runs."""
    options = dict(stop_on_first=True, max_goals=4, simplify=False)
    first = _plan(get_planner("ompl:aorrtc", **options), wall_scene, BUDGET_S)
    improved = _plan(get_planner("ompl:aorrtc", improve_s=0.5, **options), wall_scene, BUDGET_S)
    for result in (first, improved):
        _assert_valid_plan(wall_scene, result, "ompl:aorrtc")
    assert improved.details["cost_raw_rad"] <= first.details["cost_raw_rad"] + 1e-9
    assert 0.5 <= improved.timing["solve_s"] <= first.timing["solve_s"] + 0.5 + 2.0
    budget = first.planning_time_s + 1.5
    capped = _plan(get_planner("ompl:aorrtc", improve_s=60.0, shortcut_s=0.5, **options), wall_scene, budget)
    _assert_valid_plan(wall_scene, capped, "ompl:aorrtc")
    assert capped.timing["solve_s"] <= budget - 0.5 and sum(capped.details["shortcut"]["tried"].values()) > 0
    with pytest.raises(ValueError, match="improve_s"):
        get_planner("ompl:rrtstar", improve_s=0.5, **options)  # RRT* reports its solution only when it returns


def test_goal_samples_are_cutting_configurations(wall_scene):
    import time

    with PLANNING.build(wall_scene) as w:
        t = time.perf_counter()
        gs = sample_cutting_goals(w, np.random.default_rng(0), t + 5.0, t + 5.0, OmplOptions(max_goals=3),
                                  lambda q: not w.in_collision(q))
        assert len(gs.goals) == 3
        for q in gs.goals:
            assert w.spec.within_limits(q) and w.is_cutting_pose(q) and not w.in_contact_exact(q)


def test_known_cutting_configurations_start_the_goal_set_where_they_pass_its_tests(wall_scene):
    """A configuration known beforehand (the approach choice's) is kept first; one outside the goal region, or
    too near one kept, is not, whoever supplied it."""
    import time

    with PLANNING.build(wall_scene) as w:
        t = time.perf_counter()
        valid = lambda q: not w.in_collision(q)  # noqa: E731
        found = sample_cutting_goals(w, np.random.default_rng(0), t + 5.0, t + 5.0, OmplOptions(max_goals=2),
                                     valid).goals
        start = np.asarray(wall_scene.start_joints, float)
        assert not w.is_cutting_pose(start)
        t = time.perf_counter()
        gs = sample_cutting_goals(w, np.random.default_rng(1), t + 5.0, t + 5.0, OmplOptions(max_goals=2), valid,
                                  known=[found[1], start, found[1] + 1e-3])
        assert gs.known == 1 and np.array_equal(gs.goals[0], found[1]) and len(gs.goals) == 2
        for q in gs.goals:
            assert w.is_cutting_pose(q) and valid(q)


def test_known_configurations_alone_do_not_end_goal_sampling_at_its_soft_deadline(wall_scene):
    """The approach choice's configurations can be out of a path's reach: past the soft deadline sampling goes on
    until it found one of its own, unless `known_goals_suffice`."""
    import time

    with PLANNING.build(wall_scene) as w:
        valid = lambda q: not w.in_collision(q)  # noqa: E731
        t = time.perf_counter()
        known = sample_cutting_goals(w, np.random.default_rng(0), t + 5.0, t + 5.0, OmplOptions(max_goals=1),
                                     valid).goals
        for suffice, expected in ((False, 2), (True, 1)):
            t = time.perf_counter()
            gs = sample_cutting_goals(w, np.random.default_rng(1), t, t + 5.0,
                                      OmplOptions(max_goals=8, known_goals_suffice=suffice), valid, known=known)
            assert gs.known == 1 and len(gs.goals) == expected, suffice


def test_a_local_search_the_arm_cannot_follow_starts_afresh():
    """On experience-0035 (v2) with the shipped base's experience as hints, the local search around the least-blocked
    poses once drifted among poses the hand clears and no IK reaches: its first cutting configuration came after
    3,535 poses (2.2 s). Dropping the kept poses after ELITE_MISSES such poses in a row finds one within 900."""
    import time

    from service.baselines.ompl_planners import experience_cutting_poses

    scene = load_scene(str(Path(__file__).parent.parent / "data" / "scenes-v2" / "experience" / "experience-0035.json"))
    context = PlanContext.local()
    w = context.world(scene)
    rng = np.random.default_rng(0)
    hints = experience_cutting_poses(context.retrieve(scene).experience, 16, rng, w.goal)
    t = time.perf_counter()
    gs = sample_cutting_goals(w, rng, t + 20.0, t + 20.0, OmplOptions(max_goals=1), lambda q: not w.in_collision(q),
                              hints)
    assert len(gs.goals) == 1 and gs.poses < 1500


def test_goal_samples_cover_the_checkers_region_not_only_its_centre(empty_scene):
    """After the grid at the region's centre, goals are drawn from the whole tolerance region: tools off k and
    approaches tilted toward v_b1, every one inside the region the checker accepts (and a stricter one when the
    World has it)."""
    import time

    from service.baselines.ompl_planners import random_cutting_pose, region_limits
    from service.scene.frames import scene_frame

    rng = np.random.default_rng(0)
    goal = GoalRegion()
    r_max, tilt_max = region_limits(goal)
    poses = [random_cutting_pose(rng, goal) for _ in range(2000)]
    offsets = np.array([np.linalg.norm(p.offset) for p in poses])
    tilts = np.abs([p.tilt for p in poses])
    assert offsets.max() <= r_max + 1e-12 and np.mean(offsets > r_max / 2) > 0.8  # uniform in the ball
    assert tilts.max() <= tilt_max + 1e-12 and np.mean(tilts > tilt_max / 2) > 0.4
    frame = scene_frame(empty_scene)
    for p in poses[:50]:
        pos, quat = p.tool_pose(frame, empty_scene.k)
        from service.scene.geometry import z_axis

        assert np.linalg.norm(pos - empty_scene.k) <= goal.delta and \
            abs(float(np.dot(z_axis(quat), empty_scene.v_b1))) <= goal.epsilon
    strict = GoalRegion(delta=0.005, epsilon=0.05)
    with World(empty_scene, ik_refinements=12, goal=strict) as w:
        t = time.perf_counter()
        gs = sample_cutting_goals(w, rng, t + 10.0, t + 10.0, OmplOptions(max_goals=150, goal_min_separation=0.01),
                                  lambda q: not w.in_collision(q))
        assert len(gs.goals) == 150 and gs.poses > 96  # past the 96-pose grid at the centre
        poses = [w.fk(q) for q in gs.goals]
    dist = [float(np.linalg.norm(p.position - empty_scene.k)) for p in poses]
    align = [abs(float(np.dot(p.z, empty_scene.v_b1))) for p in poses]
    assert max(dist) <= 0.005 and max(align) <= 0.05  # inside the stricter region asked for
    assert max(dist) > 0.002 and max(align) > 0.01  # not all at its centre: the sampler used its freedom


def test_unreachable_target_is_a_failure(scene_dict):
    scene_dict["operation_point"] = [1.6, 0.0, 0.5]
    scene_dict["target_branch"] = {"a": [1.6, 0.0, 0.55], "b": [1.6, 0.0, 0.45], "radius": 0.002}
    scene_dict["obstacles"] = []
    scene = Scene.model_validate(scene_dict)
    planner = get_planner("ompl:rrtconnect")
    planner.warm_up(scene, PlanContext.local())  # the robot's and HandProxy's first loading are not budgeted
    result = _plan(planner, scene, 0.3)
    assert not result.success and result.failure is Failure.invalid_ik
    assert result.joint_path == [list(scene.start_joints)]
    assert result.planning_time_s < 0.3 + 0.5
    assert not check_plan(scene, result.joint_path).success


def test_checker_rejects_a_path_through_an_obstacle(empty_scene):
    start = np.asarray(empty_scene.start_joints)
    target = start + np.array([0.6, 0.3, 0.0, 0.3, 0.0, -0.2, 0.0])
    with World(empty_scene) as w:
        mid_tool = w.fk((start + target) / 2).position
        assert np.linalg.norm(w.fk(start).position - mid_tool) > 0.08
    blocked = _with_obstacles(empty_scene, [{"kind": "sphere", "center": list(mid_tool), "radius": 0.03}])
    path = [start.tolist(), target.tolist()]
    verdict = check_plan(blocked, path)
    assert not verdict.success and verdict.failure is CheckFailure.collision
    # the same path without the sphere is collision-free (it fails only for not reaching k)
    assert check_plan(empty_scene, path).failure is CheckFailure.not_at_target


def test_start_already_cutting_is_a_one_waypoint_success(empty_scene, scene_dict):
    import time

    with PLANNING.build(empty_scene) as w:
        t = time.perf_counter()
        q = sample_cutting_goals(w, np.random.default_rng(0), t + 5.0, t + 5.0, OmplOptions(max_goals=1),
                                 lambda q: not w.in_collision(q)).goals[0]
    scene_dict["obstacles"] = []
    scene_dict["start_joints"] = [float(v) for v in q]
    scene = Scene.model_validate(scene_dict)
    result = _plan(get_planner("ompl:bitstar"), scene, 1.0)
    assert result.success and result.joint_path == [list(scene.start_joints)] and result.path_length_m == 0.0
    assert check_plan(scene, result.joint_path).success


@pytest.mark.parametrize("name", ["ompl:rrtconnect", "ompl:aorrtc"])
def test_a_start_path_is_reused_when_the_search_goes_on_from_it(name, wall_scene):
    """A valid path that got around the wall but stopped short (e.g. the augment agent's moves): its end connects
    to a cutting configuration, and the plan is that path plus the connection, judged by the checker."""
    first = _plan(_planner(name), wall_scene, BUDGET_S)
    assert first.success and len(first.joint_path) >= 3
    prefix = first.joint_path[:-1]
    result = _planner(name).plan(wall_scene, budget_s=BUDGET_S, seed=0, context=PlanContext.local(),
                                 start_path=prefix)
    _assert_valid_plan(wall_scene, result, name)
    used = result.details["start_path"]["used"]
    assert result.details["start_path"]["configurations"] == len(prefix) and used >= 2
    assert np.allclose(result.joint_path[:used], prefix[:used], atol=0, rtol=0)
    with pytest.raises(ValueError, match="start_joints"):
        _planner(name).plan(wall_scene, budget_s=BUDGET_S, seed=0, context=PlanContext.local(),
                            start_path=prefix[1:])


# --- the hand's pre-filter: spheres inside the hand against the scene's primitives -----------------------

DENSE = Path(__file__).parent.parent / "data" / "scenes-v2" / "experience" / "experience-0000.json"
"""A dense-clutter scene of the v2 `experience` split (60 obstacles: capsules, spheres and boxes)."""


def _probe(client, radius: float = 1e-3) -> int:
    return client.createMultiBody(0, client.createCollisionShape(pybullet.GEOM_SPHERE, radius=radius), -1)


def test_signed_distance_to_the_scene_primitives_matches_bullet():
    scene = load_scene(str(DENSE))
    arrays = ObstacleArrays.of_scene(scene)
    rng = np.random.default_rng(0)
    centres = [np.add(o.a, o.b) / 2 if o.kind == "capsule" else o.center for o in scene.obstacles]
    points = np.vstack([np.asarray(scene.k) + rng.uniform(-0.12, 0.12, (150, 3)),
                        np.asarray(centres) + rng.normal(0.0, 0.004, (len(centres), 3))])
    ours = arrays.signed_distance(points)
    with World(scene) as w:
        probe = _probe(w.client)
        try:
            theirs = []
            for p in points:
                w.client.resetBasePositionAndOrientation(probe, list(p), [0, 0, 0, 1])
                theirs.append(min((cp[8] for b in w.obstacle_bodies for cp in w.client.getClosestPoints(probe, b, 0.5)),
                                  default=np.inf) + 1e-3)
        finally:
            w.client.removeBody(probe)
    theirs = np.asarray(theirs)
    assert (ours < 0).sum() >= 10 and (ours > 0).sum() >= 10  # both sides of the surfaces are tested
    # Bullet rounds a box's edges and corners by its 1 mm collision margin: up to (sqrt(3) - 1) mm farther there
    assert np.all(ours <= theirs + 1e-6) and np.allclose(ours, theirs, atol=0.75e-3)
    near = arrays.near(scene.k, 0.05)
    close = np.linalg.norm(points - np.asarray(scene.k), axis=1) < 0.02
    assert len(near.capsule_r) + len(near.sphere_r) + len(near.box_half) < len(scene.obstacles) + 1
    assert np.allclose(np.minimum(near.signed_distance(points[close]), 0.03), np.minimum(ours[close], 0.03))


def test_inner_spheres_lie_inside_the_hand_and_flag_only_poses_bullet_finds_touching():
    from service.agent.scripted import THETAS, TILTS, _candidates
    from service.baselines.ompl_planners import hand_proxy
    from service.scene.frames import scene_frame
    from service.scene.geometry import quat_multiply, quat_to_matrix

    scene = load_scene(str(DENSE))
    with PLANNING.build(scene) as world:
        proxy, c = hand_proxy(world), world.client
        spheres = proxy.inner_spheres
        assert len(spheres) >= 8 and spheres[:, 3].min() > 0.005
        probe = _probe(c)
        try:
            proxy.place([0, 0, 0], [0, 0, 0, 1])  # tool frame = world frame
            for x, y, z, r in spheres:
                c.resetBasePositionAndOrientation(probe, [x, y, z], [0, 0, 0, 1])
                depth = min(cp[8] for link in proxy.rigid_links
                            for cp in c.getClosestPoints(probe, proxy.body, 0.0, -1, link))
                assert depth + 1e-3 <= -r + 2e-4  # the centre is at least r inside a tool-rigid link
        finally:
            c.removeBody(probe)
            proxy.park()
        _, local = _candidates(THETAS, TILTS)
        quats = quat_multiply(scene_frame(scene).quaternion, local)
        k = np.asarray(scene.k, float)
        flagged = proxy.surely_touching(np.broadcast_to(k, (len(quats), 3)), quat_to_matrix(quats),
                                        ObstacleArrays.of_scene(scene), world.margin)
        obstacles = frozenset(world.obstacle_bodies)
        with world.robot_parked():
            touching = np.array([proxy.touches(k, q, obstacles, world.margin) for q in quats])
        proxy.park()
    assert touching[flagged].all()  # never a pose Bullet finds clear
    assert flagged.sum() >= 0.8 * touching.sum() > 0
