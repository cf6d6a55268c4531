"""Path shortcutting for the tool path (service.sim.shortcut) and the batched FK it prices with."""
from __future__ import annotations

import time

import numpy as np
import pytest

from service.sim.checker import tool_path_length
from service.sim.kinematics import tool_chain
from service.sim.shortcut import shortcut_tool_path
from service.sim.world import World


@pytest.fixture
def world(empty_scene):
    with World(empty_scene) as w:
        yield w


def test_tool_chain_agrees_with_pybullet_fk(world):
    rng = np.random.default_rng(0)
    qs = rng.uniform(world.spec.lower_array, world.spec.upper_array, (50, world.spec.dof))
    expected = np.array([world.fk(q).position for q in qs])
    assert np.abs(tool_chain(world.spec).positions(qs) - expected).max() < 1e-6


def _detour(world) -> np.ndarray:
    """start -> a wide swing of joint 1 and back -> a nearby end: valid, with an obvious shortcut."""
    start = np.asarray(world.scene.start_joints, float)
    end = start.copy()
    end[3] += 0.3
    swing = start.copy()
    swing[0] += 0.8
    swing[1] += 0.3
    path = np.stack([start, swing, 0.5 * (swing + end), end])
    assert all(world.motion_free(a, b) for a, b in zip(path[:-1], path[1:]))
    return path


def _valid(world, path: np.ndarray) -> bool:
    return all(world.motion_free(a, b) for a, b in zip(path[:-1], path[1:]))


def test_shortcut_shortens_the_tool_path_and_keeps_endpoints_and_validity(world):
    path = _detour(world)
    out = shortcut_tool_path(world, path, time.monotonic() + 5.0)
    assert np.array_equal(out.joint_path[0], path[0]) and np.array_equal(out.joint_path[-1], path[-1])
    assert _valid(world, out.joint_path) and out.accepted["greedy"] >= 1
    measured = tool_path_length(world, out.joint_path)
    assert measured < 0.5 * tool_path_length(world, path)
    assert out.length_m == pytest.approx(measured, abs=1e-5)  # priced with the batched FK, as the checker measures


def test_shortcut_switches_to_a_nearer_goal_configuration(world):
    path = _detour(world)
    near = path[0].copy()
    near[3] += 0.05  # another valid configuration; the caller vouches it is a goal
    out = shortcut_tool_path(world, path, time.monotonic() + 5.0, goals=[path[-1], near])
    assert out.accepted["goal"] == 1 and np.array_equal(out.joint_path[-1], near)
    assert out.length_m < tool_path_length(world, np.stack([path[0], path[-1]]))


def test_partial_shortcuts_cut_corners_between_waypoints(empty_scene):
    start = np.asarray(empty_scene.start_joints, float)
    corner = start.copy()
    corner[0] += 0.8
    end = corner.copy()
    end[1] += 0.4
    path = np.stack([start, corner, end])  # an L in joint space
    with World(empty_scene) as w:
        tool_mid = w.fk(0.5 * (start + end)).position
    d = empty_scene.model_dump()
    d["obstacles"] = [{"kind": "sphere", "center": list(tool_mid), "radius": 0.03}]  # blocks the direct segment
    with World(type(empty_scene).model_validate(d)) as w:
        assert _valid(w, path) and not w.motion_free(start, end)
        greedy = shortcut_tool_path(w, path, time.monotonic() + 5.0)
        assert np.array_equal(greedy.joint_path, path)  # no waypoint-to-waypoint shortcut exists
        partial = shortcut_tool_path(w, path, time.monotonic() + 5.0, rng=np.random.default_rng(0), patience=30)
        assert partial.accepted["partial"] >= 1 and partial.length_m < greedy.length_m - 0.01
        assert _valid(w, partial.joint_path)
        assert np.array_equal(partial.joint_path[0], start) and np.array_equal(partial.joint_path[-1], end)


def test_shortcut_stops_at_its_deadline(world):
    path = _detour(world)
    out = shortcut_tool_path(world, path, time.monotonic() - 1.0, rng=np.random.default_rng(0), patience=50)
    assert sum(out.tried.values()) == 0 and np.array_equal(out.joint_path, path)


def test_partial_shortcuts_stop_after_max_draws_with_the_same_path_every_time(world):
    path = _detour(world)

    def run(max_draws):
        return shortcut_tool_path(world, path, time.monotonic() + 30.0, rng=np.random.default_rng(3), patience=1000,
                                  max_draws=max_draws)

    few, again, more = run(5), run(5), run(60)
    assert few.draws == 5 and more.draws == 60  # patience alone would have gone on
    assert np.array_equal(few.joint_path, again.joint_path)  # a draw bound, not the clock, ended it
    assert more.length_m <= few.length_m
