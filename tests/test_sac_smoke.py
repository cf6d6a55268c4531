"""SAC smoke test (a short run lowers the critic loss) and the shipped actor (loads, solves a simple scene)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from service.dataset.generator import generate_scene, scene_rng

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "actor.pt"
FIXED_SCENE = ROOT / "data" / "scenes-v2" / "train" / "train-0000.json"
"""A scene of the shipped actor's own training split (v2 `train`): the test is that the shipped actor loads, observes
what it was trained with and plans deterministically, not how far it generalises (the benchmarks measure that)."""


def test_short_training_run_lowers_the_critic_loss(tmp_path, monkeypatch):
    import torch

    from service.agent.policy import load_actor
    from service.agent.sac import Args, SoftQNetwork, train

    scenes = tmp_path / "scenes"
    scenes.mkdir()
    for i in range(2):
        g = generate_scene(scene_rng(0, "pytest-sac", i), "simple", f"pytest-sac-{i}")
        (scenes / f"{g.scene.id}.json").write_text(g.to_json())
    monkeypatch.chdir(tmp_path)
    # gamma = 0 makes the critic a regression on the scaled rewards, so its loss on the run's own transitions
    # can be compared before and after training. (With bootstrapping the TD loss need not fall in a short
    # run: the values of long rejection runs grow while they propagate.)
    args = Args(run="smoke", seed=0, episodes=4, scenes=str(scenes), eval_sets=(str(scenes),),
                val_sets=(str(scenes),), eval_scenes=1, max_steps=15, num_envs=1, buffer_size=10_000,
                batch_size=64, hidden=(32, 32), gamma=0.0, demo_noisy_passes=0, bc_steps=100,
                critic_warmup_steps=300, updates_per_step=2.0, checkpoint_every=2, eval_every=2,
                log_every_s=1e9)
    run_dir = train(args)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["episodes"] == 4 and summary["global_step"] > 0 and summary["updates"] > 0
    ck = torch.load(run_dir / "ckpt-00004.pt", weights_only=False)
    replay = torch.load(run_dir / "replay.pt", weights_only=False)
    trained, untrained = SoftQNetwork(args.hidden), SoftQNetwork(args.hidden)
    trained.load_state_dict(ck["qf1"])

    def loss(net, *parts):
        obs, act, rew = (torch.as_tensor(np.concatenate([replay[p][k] for p in parts])) for k in ("obs", "act", "rew"))
        with torch.no_grad():
            return torch.nn.functional.mse_loss(net(obs, act), args.reward_scale * rew).item()

    # the critic fits the scripted demonstrations (0.83 against 3.05 untrained when this was written) ...
    assert loss(trained, "demo") < 0.5 * loss(untrained, "demo")
    # ... and everything it saw better than untrained (6.5 against 11.6): whether a move is refused (-100)
    # is not in the observation, so part of that loss is irreducible
    assert loss(trained, "demo", "online") < loss(untrained, "demo", "online")
    assert (run_dir / "ckpt-00002.pt").exists() and (run_dir / "ckpt-00004.pt").exists()
    rows = (run_dir / "curve.csv").read_text().splitlines()
    assert rows[0].startswith("episodes,") and len(rows) == 3  # episode 0 (warm start) and 4
    assert (run_dir / "curve.png").exists()
    policy = load_actor(run_dir / "final-actor.pt")
    a = policy.act(np.zeros(20, np.float32))
    assert a.shape == (7,) and np.all(np.abs(a) <= 1.0)


def test_training_with_the_approach_observed_labels_and_observes_one_choice(tmp_path, monkeypatch):
    import torch

    from service.agent.extension import scene_extension
    from service.agent.observation import OBS_DIM, obs_dim
    from service.agent.policy import load_actor
    from service.agent.sac import Args, train
    from service.scene.frames import scene_frame
    from service.scene.models import load_scene
    from service.sim.world import PLANNING

    scenes = tmp_path / "scenes"
    scenes.mkdir()
    g = generate_scene(scene_rng(0, "pytest-sac", 0), "simple", "pytest-sac-0")
    (scenes / f"{g.scene.id}.json").write_text(g.to_json())
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match="approach_choice"):
        train(Args(run="bad", obs_extension="approach", approach_choice=False, scenes=str(scenes)))
    args = Args(run="smoke-approach", seed=0, episodes=1, scenes=str(scenes), eval_sets=(str(scenes),),
                val_sets=(str(scenes),), eval_scenes=1, max_steps=15, num_envs=1, buffer_size=10_000,
                batch_size=32, hidden=(32, 32), demo_noisy_passes=0, bc_steps=20, critic_warmup_steps=20,
                checkpoint_every=1, eval_every=1, log_every_s=1e9, obs_extension="approach")
    run_dir = train(args)
    replay = torch.load(run_dir / "replay.pt", weights_only=False)
    scene = load_scene(str(scenes / "pytest-sac-0.json"))
    with PLANNING.build(scene) as world:
        expected = scene_extension("approach", world, scene_frame(scene))
    for part in ("demo", "online"):
        obs = replay[part]["obs"]
        assert obs.shape[1] == obs_dim("approach")
        np.testing.assert_array_equal(obs[:, OBS_DIM:], np.broadcast_to(expected, (len(obs), len(expected))))
    policy = load_actor(run_dir / "final-actor.pt")
    assert policy.obs_extension == "approach"


@pytest.mark.skipif(not MODEL.exists() or not FIXED_SCENE.exists(), reason="no shipped actor or scenes yet")
def test_shipped_actor_solves_a_fixed_simple_scene():
    from service.planning.context import PlanContext
    from service.planning.policy import OriginalPlanner
    from service.scene.models import load_scene
    from service.sim.checker import check_plan

    scene = load_scene(str(FIXED_SCENE))
    planner = OriginalPlanner()
    plan = planner.plan(scene, budget_s=10.0, seed=0, context=PlanContext.local(MODEL))
    assert plan.success, plan.failure
    assert check_plan(scene, plan.joint_path).success
    again = planner.plan(scene, budget_s=10.0, seed=0, context=PlanContext.local(MODEL))
    assert again.joint_path == plan.joint_path  # same seed, same plan
