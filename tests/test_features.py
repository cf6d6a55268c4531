"""Scene features (§2, §3.1.3): occupancy tests, p_obs, the ray grid, d_ave, Hu moments, the rule."""
from __future__ import annotations

import math

import numpy as np
import pytest

from service.scene import features as F
from service.scene.models import Scene

K = (0.5, 0.0, 0.5)
# Target branch vertical through k, so T_k: x = world -x (toward the base), y = world +y, z = world -z.


def make_scene(obstacles=(), main_branch=None, fruit=None) -> Scene:
    return Scene.model_validate({
        "format": "pickbrain.scene/1", "id": "feat", "robot": "panda",
        "start_joints": [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785],
        "fruit": fruit or {"center": [0.5, 0.0, 0.43], "radius": 0.012},
        "operation_point": list(K),
        "target_branch": {"a": [0.5, 0.0, 0.56], "b": [0.5, 0.0, 0.442], "radius": 0.002},
        # far behind k, outside the cube
        "main_branch": main_branch or {"a": [0.9, 0.0, 0.2], "b": [0.9, 0.0, 0.8], "radius": 0.015},
        "obstacles": list(obstacles),
    })


def test_frame_convention_of_the_helper_scene():
    from service.scene.frames import scene_frame

    R = scene_frame(make_scene()).rotation
    assert np.allclose(R[:, 0], [-1, 0, 0]) and np.allclose(R[:, 1], [0, 1, 0]) and np.allclose(R[:, 2], [0, 0, -1])


def test_point_tests_match_brute_force():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.1, 0.1, size=(2000, 3))
    # sphere
    assert np.array_equal(F.points_in_sphere(pts, [0.01, 0, 0], 0.05), np.linalg.norm(pts - [0.01, 0, 0], axis=1) <= 0.05)
    # capsule vs dense sampling of its axis
    a, b, r = np.array([-0.05, 0.0, 0.0]), np.array([0.05, 0.03, 0.0]), 0.02
    axis = a + np.linspace(0, 1, 2001)[:, None] * (b - a)
    d = np.min(np.linalg.norm(pts[:, None, :] - axis[None], axis=2), axis=1)
    inside = F.points_in_capsule(pts, a, b, r)
    clear = np.abs(d - r) > 1e-4
    assert np.array_equal(inside[clear], (d <= r)[clear])
    # box rotated 90 deg about z: extents swap x <-> y
    q = [0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)]
    inside = F.points_in_box(pts, [0, 0, 0], [0.05, 0.01, 0.02], q)
    expect = (np.abs(pts[:, 0]) <= 0.01) & (np.abs(pts[:, 1]) <= 0.05) & (np.abs(pts[:, 2]) <= 0.02)
    clear = np.min(np.abs(np.abs(pts) - [0.01, 0.05, 0.02]), axis=1) > 1e-9
    assert np.array_equal(inside[clear], expect[clear])


def test_occupied_counts_main_branch_not_fruit_or_target_branch():
    scene = make_scene(main_branch={"a": [0.53, 0.0, 0.3], "b": [0.53, 0.0, 0.7], "radius": 0.01},
                       fruit={"center": [0.5, 0.0, 0.47], "radius": 0.02})
    pts = np.array([[0.53, 0.0, 0.5],    # main branch axis
                    [0.5, 0.0, 0.47],    # fruit centre
                    [0.5, 0.0, 0.52],    # on the target branch
                    [0.45, 0.0, 0.5]])   # free
    assert F.occupied(pts, scene).tolist() == [True, False, False, False]


def test_p_obs_of_a_sphere_matches_its_volume():
    r = 0.03
    scene = make_scene([{"kind": "sphere", "center": [0.48, 0.01, 0.51], "radius": r}])
    expect = (4 / 3 * math.pi * r ** 3) / F.R_CUBE ** 3
    assert F.obstacle_ratio(scene) == pytest.approx(expect, rel=0.02)
    # A sphere half outside the cube counts half.
    half = make_scene([{"kind": "sphere", "center": [0.5, F.R_CUBE / 2, 0.5], "radius": r}])
    assert F.obstacle_ratio(half) == pytest.approx(expect / 2, rel=0.03)
    assert F.obstacle_ratio(make_scene()) == 0.0


def test_p_obs_union_not_sum_and_main_branch_counts():
    r = 0.02
    one = make_scene([{"kind": "sphere", "center": [0.48, 0.0, 0.5], "radius": r}])
    two = make_scene([{"kind": "sphere", "center": [0.48, 0.0, 0.5], "radius": r}] * 2)
    assert F.obstacle_ratio(two) == F.obstacle_ratio(one)
    mb = make_scene(main_branch={"a": [0.54, 0.0, 0.3], "b": [0.54, 0.0, 0.7], "radius": 0.015})
    expect = math.pi * 0.015 ** 2 * F.R_CUBE / F.R_CUBE ** 3     # a cylinder across the whole cube
    assert F.obstacle_ratio(mb) == pytest.approx(expect, rel=0.03)


def wall(x_local: float, half=(0.001, 0.2, 0.2)) -> dict:
    """A thin box wall perpendicular to T_k x at T_k x = x_local (world x = 0.5 - x_local)."""
    return {"kind": "box", "center": [K[0] - x_local, 0.0, K[2]], "half_extents": list(half),
            "quaternion": [0, 0, 0, 1]}


def test_ray_grid_marks_a_wall_in_front_of_k():
    grid = F.ray_grid(make_scene([wall(0.04)]))
    assert grid.shape == (F.M_GRID, F.M_GRID) and grid.dtype == np.uint8
    assert grid.all()
    # behind k (outside Z0): nothing
    assert not F.ray_grid(make_scene([wall(-0.04)])).any()
    # beyond r0 from the outer face: nothing
    assert not F.ray_grid(make_scene([wall(0.04)]), r0=0.02).any()
    assert F.ray_grid(make_scene([wall(0.065)]), r0=0.02).all()


def test_ray_grid_cells_follow_the_obstacle():
    # A small sphere in front of k, offset +2 cm along T_k y (world +y) and +2 cm along T_k z (world -z).
    scene = make_scene([{"kind": "sphere", "center": [0.47, 0.02, 0.48], "radius": 0.006}])
    grid = F.ray_grid(scene)
    ii, jj = np.nonzero(grid)
    cell = F.R_CUBE / F.M_GRID
    c = F.M_GRID // 2
    assert len(ii) > 0
    assert np.mean(ii) == pytest.approx(c + 0.02 / cell, abs=0.6)
    assert np.mean(jj) == pytest.approx(c + 0.02 / cell, abs=0.6)


def test_ray_grid_capsule_and_sphere_exact():
    # A twig parallel to T_k y, 2 cm in front of k, 1 cm above (world): one row of cells.
    cap = make_scene([{"kind": "capsule", "a": [0.48, -0.2, 0.51], "b": [0.48, 0.2, 0.51], "radius": 0.002}])
    grid = F.ray_grid(cap)
    rows = np.nonzero(grid.any(axis=1))[0]
    assert len(rows) == 1 and grid[rows[0]].all()
    assert rows[0] == F.M_GRID // 2 - 2    # 1 cm up = -1 cm in T_k z = 2 cells (4.8 mm) above the centre


def test_d_ave():
    assert math.isinf(F.mean_manhattan(np.zeros((31, 31), np.uint8)))
    g = np.zeros((31, 31), np.uint8)
    g[15 + 2, 15 - 3] = 1
    assert F.mean_manhattan(g) == 5.0
    g[15, 15] = 1
    assert F.mean_manhattan(g) == 2.5
    assert math.isinf(F.compute_features(make_scene()).d_ave)


def test_hu_moments_translation_invariant_and_finite():
    g = np.zeros((31, 31), np.uint8)
    g[5:9, 4:12] = 1
    g[9:14, 6:8] = 1
    shifted = np.roll(np.roll(g, 9, axis=0), 13, axis=1)
    h1, h2 = F.hu_moments(g), F.hu_moments(shifted)
    assert h1.shape == (7,)
    assert np.allclose(h1, h2, atol=1e-9)
    assert not np.allclose(h1, F.hu_moments(np.eye(31, dtype=np.uint8)))
    empty = F.hu_moments(np.zeros((31, 31), np.uint8))
    assert np.all(np.isfinite(empty)) and np.all(empty == 0)
    full = F.hu_moments(np.ones((31, 31), np.uint8))
    assert np.all(np.isfinite(full)) and np.all(np.abs(full) <= -math.log10(F.HU_EPS) + 1e-9)


def test_complexity_rule_on_hand_built_scenes():
    # Simple: nothing but a far main branch.
    simple = F.compute_features(make_scene())
    assert not simple.is_complex and simple.p_obs == 0.0
    # Complex: a truss of fruits and leaves packed in front of k, leaving k itself free.
    clutter = []
    for dy, dz in [(0.03, 0.0), (-0.03, 0.0), (0.0, 0.035), (0.0, -0.035), (0.03, 0.03), (-0.03, -0.03)]:
        clutter.append({"kind": "sphere", "center": [0.47, dy, 0.5 + dz], "radius": 0.02})
    clutter.append(wall(0.05, half=(0.001, 0.02, 0.015)))
    complex_ = F.compute_features(make_scene(clutter))
    assert complex_.p_obs > F.P_THRESHOLD and complex_.d_ave < F.GAMMA_THRESHOLD
    assert complex_.is_complex
    # The same clutter behind k (away from the robot) fills Z but not Z0: not complex.
    behind = [{**c, "center": [1.0 - c["center"][0], *c["center"][1:]]} for c in clutter]
    f = F.compute_features(make_scene(behind))
    assert f.p_obs > F.P_THRESHOLD and math.isinf(f.d_ave) and not f.is_complex
    # Obstacles only in the far corners of Z0: d_ave too large.
    corners = [{"kind": "sphere", "center": [0.44, sy * 0.07, 0.5 + sz * 0.07], "radius": 0.03}
               for sy in (-1, 1) for sz in (-1, 1)]
    f = F.compute_features(make_scene(corners))
    assert f.d_ave > F.GAMMA_THRESHOLD and not f.is_complex
    assert F.complexity_rule(0.5, 1.0) and not F.complexity_rule(0.0, 1.0) and not F.complexity_rule(0.5, math.inf)


def test_features_dict_is_json_ready():
    import json

    d = F.compute_features(make_scene()).to_dict()
    json.dumps(d)
    assert d["d_ave"] is None and len(d["hu"]) == 7 and len(d["grid"]) == F.M_GRID


def test_clearance_fan_measures_free_length_along_each_approach():
    # T_k of the helper scene: azimuth 0 = world -x, azimuth 90 deg = world +y, height + = world -z.
    sphere = {"kind": "sphere", "center": [0.44, 0.0, 0.5], "radius": 0.01}          # 6 cm along azimuth 0
    wire = {"kind": "capsule", "a": [0.3, 0.073, 0.5], "b": [0.7, 0.073, 0.5], "radius": 0.001}  # thin, 7.3 cm at 90 deg
    fan = F.clearance_fan(make_scene([sphere, wire])).reshape(len(F.FAN_HEIGHTS), F.FAN_AZIMUTHS)
    mid = F.FAN_HEIGHTS.index(0.0)
    assert fan[mid, 0] == pytest.approx(0.04)       # surface at 5 cm, inflated by FAN_STEP / 2
    assert fan[mid, 3] == pytest.approx(0.06)       # a 1 mm wire does not slip between the 1 cm samples
    assert fan[mid, 6] == pytest.approx(F.FAN_RANGE)  # away from the robot: free
    assert fan[0, 0] == pytest.approx(F.FAN_RANGE) and fan[2, 0] == pytest.approx(F.FAN_RANGE)  # 3 cm above/below
    assert np.all((fan >= 0) & (fan <= F.FAN_RANGE))
    assert np.array_equal(F.clearance_fan(make_scene()), np.full(F.FAN_AZIMUTHS * len(F.FAN_HEIGHTS), F.FAN_RANGE))
