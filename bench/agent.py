"""Per-step cost of the original agent: actor inference and one environment step.

    python -m bench.agent [--model models/actor.pt] [--scenes data/scenes/train] [--episodes 10] [--calls 5000]

Prints the actor's per-step latency (NumPy path `ActorPolicy.act`, used by the planners, and the plain
torch forward pass for comparison; median and p99 over --calls single-observation calls) and the cost of
one environment step (`PickEnv.step`: IK, collision check of the joint segment, reward, observation),
split into IK and collision time by the World's `WorldStats`, over --episodes actor episodes.
Timings are wall-clock on a shared machine: the 1-minute load average is printed with them.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np


def _stats(xs: list[float]) -> str:
    a = np.asarray(xs) * 1e3
    return f"median {np.median(a):.3f} ms, p99 {np.quantile(a, 0.99):.3f} ms, mean {a.mean():.3f} ms (n={len(a)})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="models/actor.pt")
    ap.add_argument("--scenes", default="data/scenes/train")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--calls", type=int, default=5000)
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from service.agent.env import PickEnv, load_scenes
    from service.agent.policy import load_actor
    from service.sim.world import WorldStats

    policy = load_actor(args.model)
    rng = np.random.default_rng(0)
    obs_batch = rng.uniform(-1, 1, (args.calls, policy.actor.obs_dim)).astype(np.float32)
    for o in obs_batch[:100]:
        policy.act(o)
    t_np = []
    for o in obs_batch:
        t = time.perf_counter()
        policy.act(o)
        t_np.append(time.perf_counter() - t)
    t_torch = []
    with torch.no_grad():
        for o in obs_batch[: min(args.calls, 2000)]:
            t = time.perf_counter()
            mean, _ = policy.actor(torch.as_tensor(o)[None])
            torch.tanh(mean)
            t_torch.append(time.perf_counter() - t)
    print(f"load average (1 min): {os.getloadavg()[0]:.2f}")
    print(f"actor per step, NumPy (ActorPolicy.act, what the planners call): {_stats(t_np)}")
    print(f"actor per step, torch forward (for comparison):                 {_stats(t_torch)}")

    scenes = load_scenes(args.scenes)[: args.episodes]
    env = PickEnv(scenes, seed=0, obs_extension=policy.obs_extension)  # its approach choice is made in reset
    t_step, stats, n = [], WorldStats(), 0
    for i in range(len(scenes)):
        obs, _ = env.reset(options={"scene": i})
        env.world.stats = stats
        while True:
            a = policy.act(obs)
            t = time.perf_counter()
            obs, r, term, trunc, info = env.step(a)
            t_step.append(time.perf_counter() - t)
            n += 1
            if term or trunc:
                break
    env.close()
    print(f"environment step (PickEnv.step): {_stats(t_step)}")
    print(f"  of which IK {1e3 * stats.ik / n:.3f} ms/step, collision checks "
          f"{1e3 * stats.collision / n:.3f} ms/step (means over {n} steps, {len(scenes)} episodes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
