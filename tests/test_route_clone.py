"""The route-clone study's observation, expert and clone (`bench.route_clone`) on the hand-made fixture scene."""
from __future__ import annotations

import numpy as np

from bench.route_clone import CLUTTER_DIM, GRID, Clone, clutter_features, fit_clone, tracking_label
from service.agent.observation import LAMBDA
from service.scene.features import ObstacleArrays
from service.scene.frames import scene_frame
from service.scene.geometry import normalize
from service.scene.models import Scene
from service.sim.world import Pose

ORIENTATION = normalize(np.array([0.3, -0.2, 0.1, 0.9]))


def _tool_pose(scene: Scene) -> Pose:
    """A tool pose 10 cm in front of k toward the robot (+x of T_k)."""
    frame = scene_frame(scene)
    return Pose(np.asarray(scene.k, float) + frame.vector_to_world(np.array([0.10, 0.0, 0.0])), ORIENTATION)


def test_clutter_reads_an_obstacle_at_its_grid_point(scene_dict):
    open_dict = {**scene_dict, "obstacles": []}
    open_scene = Scene.model_validate(open_dict)
    frame = scene_frame(open_scene)
    pose = _tool_pose(open_scene)
    j = 5
    centre = pose.position + frame.vector_to_world(GRID[j])
    cluttered = Scene.model_validate({**open_dict, "obstacles": [
        {"kind": "sphere", "center": centre.tolist(), "radius": 0.01}]})
    free = clutter_features(ObstacleArrays.of_scene(open_scene), pose, frame)
    blocked = clutter_features(ObstacleArrays.of_scene(cluttered), pose, frame)
    assert free.shape == blocked.shape == (CLUTTER_DIM,)
    assert np.all((-1.0 <= blocked) & (blocked <= 1.0))
    assert blocked[j] == -1.0 and free[j] > -1.0
    assert np.all(blocked <= free)  # an added obstacle only brings the clutter closer
    assert np.count_nonzero(blocked < free) < CLUTTER_DIM  # and only near itself


def test_tracking_expert_heads_for_the_pose_after_the_nearest(scene):
    frame = scene_frame(scene)
    pose = _tool_pose(scene)
    step = frame.vector_to_world(np.array([-0.02, 0.0, 0.0]))
    route = np.array([np.concatenate([pose.position + i * step, ORIENTATION]) for i in range(4)])
    observed = frame.quat_to_local(ORIENTATION)
    for observed_sign in (1.0, -1.0):
        label = tracking_label(frame, pose, route, observed_sign * observed)
        np.testing.assert_allclose(label[:3], [-0.02 / LAMBDA, 0.0, 0.0], atol=1e-9)
        np.testing.assert_allclose(label[3:], observed_sign * observed, atol=1e-6)
    beyond = Pose(route[2, :3] + 0.05 * step, ORIENTATION)  # 1 mm past route[2], its nearest: head for route[3]
    np.testing.assert_allclose(tracking_label(frame, beyond, route, observed)[:3], [-0.019 / LAMBDA, 0, 0],
                               atol=1e-6)
    end = Pose(route[3, :3], ORIENTATION)  # at the last pose: stay
    np.testing.assert_allclose(tracking_label(frame, end, route, observed)[:3], 0.0, atol=1e-9)


def test_clone_in_numpy_is_the_fitted_network(tmp_path):
    import torch

    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (64, 20 + CLUTTER_DIM)).astype(np.float32)
    act = np.tanh(obs[:, :7]).astype(np.float32)
    net = fit_clone(obs, act, epochs=3, hidden=(16, 16))
    torch.save(net.state_dict(), tmp_path / "clone.pt")
    clone = Clone.load(tmp_path / "clone.pt")
    with torch.no_grad():
        expected = torch.tanh(net(torch.tensor(obs[:4]))).numpy()
    np.testing.assert_allclose([clone.act(x) for x in obs[:4]], expected, atol=1e-5)
    sample = clone.act(obs[0], deterministic=False, rng=np.random.default_rng(1))
    assert sample.shape == (7,) and not np.allclose(sample, expected[0])
