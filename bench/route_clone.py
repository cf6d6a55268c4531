"""Cloning a sampling planner's routes with an observation of the clutter: issue 11's last untried lever for the
learned agents, measured at the imitation stage (reporting only; nothing the service runs depends on it).

    pickbrain scenes generate --seed 11 --split experience --count 600 --out runs/cx11
    python -m bench.route_clone --train runs/cx11/experience --eval data/scenes-v2/experience \\
                                [--rounds 5] [--workers 2] [--work runs/route-clone] [--out docs/results/route-clone]

The shipped actor imitates a step rule whose straight transit cannot go round clutter, and its observation shows
obstacles only as a refused move (docs/what-was-tried.md). Here an actor observes the clutter at every step and
imitates a planner's route round it, on complex scenes:

1. Demonstrations: AORRTC plans each training scene (PLAN_BUDGET, seed 0, at PLAN_MARGIN so that its route keeps
   clear of what a retraced move grazes); its tool poses (`bench.transit.planner_poses`) are commanded move by move
   in the agents' action space at the World's margin (`bench.transit`'s `poses` follower, `follow_commands`); every move of a
   follower that reaches the cutting pose is a sample (observation, action).
2. Observation (`route_observation`, OBS_DIM + CLUTTER_DIM): the paper's 20 values in T_k and the clutter around the
   tool, the signed distance to the nearest obstacle (main branch included) at a 3x3x3 grid of points
   (GRID_SPACING apart, T_k's axes) around each of three points on the tool's axis (AXIS_OFFSETS: the TCP, the hand
   and the wrist), clipped to [0, CLIP] and scaled to [-1, 1]. It changes with every move, unlike the per-scene
   extensions of `service.agent.extension`.
3. Behaviour cloning (round 0), then DAgger rounds: the clone rolls out on every demonstrated training scene (its
   mean action, a sample after a refused move), each state it visits is labelled by a tracking expert
   (`tracking_label`: toward the route pose after the nearest one), and the clone is fitted again on all samples.
4. Evaluation: each round's clone plans every evaluation scene through `PolicyRollout` (the agents' step loop:
   BUDGET_S, RESTARTS restarts sampling it), and the shipped actor's original agent plans them in the same process
   and run (round 0's jobs), both judged by the World's goal test.

AORRTC's routes are clock-bound (PLAN_BUDGET), so the demonstrations differ slightly between runs; the fit, the
rollouts and the plans are seeded. Writes `<out>/rounds.csv`, `<out>/summary.json`, `<out>/eval.jsonl`,
`<out>/route-clone.png` and, under `<work>`, the demonstrations (`demos.npz`, `routes.json`) and each round's clone
(`clone-<round>.pt`); prints the table.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
import zlib
from multiprocessing import Pool
from pathlib import Path
from typing import Sequence

import numpy as np

from bench.plots import save_figure

PLAN_BUDGET = 3.0
"""AORRTC's budget (s) per training scene: longer than the harness's 2 s for shorter, more alike routes."""
PLAN_MARGIN = 0.004
"""Collision margin (m) AORRTC plans the demonstrations at; the follower moves at the World's (1 mm)."""
GRID_SPACING = 0.04
"""Distance (m) between neighbouring points of each clutter grid."""
CLIP = 0.06
"""Clearance (m) beyond which the clutter observation reads "free" (1)."""
AXIS_OFFSETS = (0.0, -0.06, -0.12)
"""Centres of the clutter grids along the tool's z axis (m from the TCP): the fingertips, the hand, the wrist."""
_AXIS = np.array([-1.0, 0.0, 1.0]) * GRID_SPACING
GRID = np.stack(np.meshgrid(_AXIS, _AXIS, _AXIS, indexing="ij"), -1).reshape(-1, 3)
"""(27, 3) offsets of a clutter grid's points from its centre, in T_k's axes."""
CLUTTER_DIM = len(AXIS_OFFSETS) * len(GRID)
NEAR = 0.35
"""Obstacles farther than this (m) from the TCP are left out of the distance query (none can be within CLIP of a
grid point: the farthest lies 0.12 + 0.07 m from it)."""
HIDDEN = (256, 256)
"""Hidden widths of the clone's MLP (the shipped actor's)."""
EPOCHS = 100
"""Passes over the samples per fit (batch 256, Adam 1e-3)."""
EXPLORE_STD = 0.3
"""Std of the pre-tanh Gaussian the clone samples after a refused move and in restarts."""
TRACK_TURN_WEIGHT = 0.05
"""m per rad of orientation in the tracking expert's nearest-pose distance."""
BUDGET_S = 2.0
RESTARTS = 4
"""The evaluation's budget and restarts: the harness's and the RL planners' defaults (`rollout.RESTARTS`)."""


def clutter_features(obstacles, pose, frame) -> np.ndarray:
    """(CLUTTER_DIM,) float32 in [-1, 1]: the clearance at the clutter grids of the tool at `pose` (module docstring);
    `obstacles` is the scene's `ObstacleArrays`, `frame` T_k."""
    from service.scene.geometry import z_axis

    z = z_axis(pose.quaternion)
    centres = np.array([pose.position + o * z for o in AXIS_OFFSETS])
    offsets = GRID @ np.stack([frame.vector_to_world(e) for e in np.eye(3)])
    points = (centres[:, None, :] + offsets[None]).reshape(-1, 3)
    d = obstacles.near(pose.position, NEAR).signed_distance(points)
    return (2.0 * np.clip(d, 0.0, CLIP) / CLIP - 1.0).astype(np.float32)


def route_observation(world, q: np.ndarray, refused: bool, frame, obstacles) -> np.ndarray:
    """(OBS_DIM + CLUTTER_DIM,) float32: the 20-D observation at q in T_k and the clutter around the tool."""
    from service.agent.observation import observe

    return np.concatenate([observe(world, q, refused, frame), clutter_features(obstacles, world.fk(q), frame)])


def _label(action: np.ndarray, observed_quat: np.ndarray) -> np.ndarray:
    """An action (7,) as a clone's target in [-1, 1]: dp clipped, the quaternion unit and on the hemisphere of the
    observed orientation (the observation's w >= 0 form), so that labels along a route do not flip sign."""
    a = np.asarray(action, float).copy()
    a[:3] = np.clip(a[:3], -1.0, 1.0)
    a[3:] /= np.linalg.norm(a[3:])
    if float(np.dot(a[3:], observed_quat)) < 0.0:
        a[3:] = -a[3:]
    return a.astype(np.float32)


def tracking_label(frame, pose, route: np.ndarray, observed_quat: np.ndarray) -> np.ndarray:
    """The DAgger expert's action (7,) at tool `pose`: toward the pose of `route` ((n, 7) positions and scalar-last
    quaternions, world frame) after the nearest one (position distance + TRACK_TURN_WEIGHT per rad); where the
    orientation is too far off for `pose_action`'s arc beyond the target, the target orientation itself."""
    from bench.transit import pose_action
    from service.agent.observation import GAMMA, LAMBDA
    from service.scene.geometry import quat_angle
    from service.sim.world import Pose

    turn = np.array([quat_angle(pose.quaternion, r[3:]) for r in route])
    j = min(int(np.argmin(np.linalg.norm(route[:, :3] - pose.position, axis=1) + TRACK_TURN_WEIGHT * turn)) + 1,
            len(route) - 1)
    a = pose_action(frame, pose, Pose(route[j, :3], route[j, 3:]), GAMMA, LAMBDA)
    if turn[j] / GAMMA > 0.9 * np.pi:
        a[3:] = frame.quat_to_local(route[j, 3:])
    return _label(a, observed_quat)


class Clone:
    """The clone's MLP in NumPy: observation -> tanh(mean) or tanh of a sample (EXPLORE_STD) drawn with `rng`."""

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]]):
        self.layers = layers

    @classmethod
    def load(cls, path: str | Path) -> "Clone":
        import torch

        state = torch.load(path)
        ids = sorted({int(k.split(".")[0]) for k in state})
        return cls([(state[f"{i}.weight"].numpy().astype(np.float64), state[f"{i}.bias"].numpy().astype(np.float64))
                    for i in ids])

    def act(self, x: np.ndarray, deterministic: bool = True, rng: np.random.Generator | None = None) -> np.ndarray:
        h = np.asarray(x, np.float64)
        for j, (w, b) in enumerate(self.layers):
            h = w @ h + b
            if j < len(self.layers) - 1:
                h = np.maximum(h, 0.0)
        if not deterministic:
            h = h + EXPLORE_STD * rng.standard_normal(h.shape)
        return np.tanh(h).astype(np.float32)


def fit_clone(obs: np.ndarray, act: np.ndarray, epochs: int = EPOCHS, hidden: Sequence[int] = HIDDEN, seed: int = 0):
    """(N, D) observations, (N, 7) labels in [-1, 1] -> the fitted torch MLP (mean squared error of tanh(output))."""
    import torch
    from torch import nn

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    x, y = torch.tensor(obs), torch.tensor(act)
    dims = [obs.shape[1], *hidden, act.shape[1]]
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers += [nn.Linear(dims[i], dims[i + 1])] + ([nn.ReLU()] if i < len(dims) - 2 else [])
    net = nn.Sequential(*layers)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(epochs):
        perm = rng.permutation(len(obs))
        for j in range(0, len(perm), 256):
            b = perm[j:j + 256]
            loss = ((torch.tanh(net(x[b])) - y[b]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    return net


def _scene_world(path: str):
    from service.planning.context import PlanContext
    from service.scene.features import ObstacleArrays
    from service.scene.frames import scene_frame
    from service.scene.models import load_scene

    scene = load_scene(path)
    context = PlanContext.local()
    return scene, context, context.world(scene), scene_frame(scene), ObstacleArrays.of_scene(scene)


def _demonstrate(path: str) -> dict:
    """Step 1 on one scene -> {"planned", "reached", "obs", "act", "route"} (samples and route only if reached)."""
    from bench.transit import follow_commands, planner_poses, pose_action
    from service.agent.observation import GAMMA, LAMBDA
    from service.planning.planners import get_planner

    scene, context, world, frame, obstacles = _scene_world(path)
    margin, world.margin = world.margin, PLAN_MARGIN
    try:
        plan = get_planner("ompl:aorrtc").plan(scene, budget_s=PLAN_BUDGET, seed=0, context=context)
    finally:
        world.margin = margin
    if not plan.success:
        return {"planned": False, "reached": False, "obs": [], "act": [], "route": []}
    poses, _ = planner_poses(world, np.asarray(plan.joint_path, float))
    obs, act = [], []

    def command(q, i, refused):
        # the `poses` follower's command, recorded; a refused move ends the follower unreached (patience 1), so
        # every sample of a follower that reached is a move it made
        if i >= len(poses):
            return None
        a = pose_action(frame, world.fk(q), poses[i], GAMMA, LAMBDA)
        x = route_observation(world, q, refused, frame, obstacles)
        obs.append(x)
        act.append(_label(a, x[10:14]))
        return a

    reached = follow_commands(world, command, None, 1, len(poses))["reached"]
    route = [np.concatenate([p.position, p.quaternion]).tolist() for p in poses]
    return {"planned": True, "reached": reached, "obs": obs if reached else [], "act": act if reached else [],
            "route": route if reached else []}


def _dagger_rollout(job: tuple) -> dict:
    """Step 3 on one scene: the clone's rollout with every visited state labelled by the tracking expert."""
    from service.agent.observation import GAMMA, LAMBDA, action_to_world
    from service.agent.rollout import MAX_STEPS, PATIENCE

    path, route, model, round_ = job
    clone = _clone(model)
    scene, _, world, frame, obstacles = _scene_world(path)
    route = np.asarray(route, float)
    rng = np.random.default_rng([zlib.crc32(path.encode()), round_])
    q = np.asarray(scene.start_joints, float)
    refused, run, obs, act = False, 0, [], []
    for _ in range(MAX_STEPS):
        if world.is_cutting_pose(q):
            break
        x = route_observation(world, q, refused, frame, obstacles)
        obs.append(x)
        act.append(tracking_label(frame, world.fk(q), route, x[10:14]))
        ex = world.execute(q, *action_to_world(frame, clone.act(x, not refused, rng)), LAMBDA, GAMMA)
        if ex.valid:
            q, refused, run = np.asarray(ex.q, float), False, 0
        else:
            refused, run = True, run + 1
            if run >= PATIENCE:
                break
    return {"obs": obs, "act": act, "reached": bool(world.is_cutting_pose(q))}


_clones: dict[str, Clone] = {}


def _clone(model: str) -> Clone:
    """The clone at `model`, loaded once per worker process."""
    if model not in _clones:
        _clones.clear()
        _clones[model] = Clone.load(model)
    return _clones[model]


def _evaluate(job: tuple) -> dict:
    """Step 4 on one scene -> {"scene", "clone", "clone_failure"[, "original"]}."""
    from service.agent.policy import cached_actor
    from service.agent.rollout import PolicyRollout, StepDecision, explores, policy_chooser

    path, model, with_original = job
    clone = _clone(model)
    scene, _, world, frame, obstacles = _scene_world(path)

    def choose(ctx):
        x = np.concatenate([ctx.obs, clutter_features(obstacles, ctx.world.fk(ctx.q), ctx.frame)])
        return StepDecision(clone.act(x, deterministic=not explores(ctx), rng=ctx.rng))

    plan = PolicyRollout(choose, "route-clone").run(scene, world, budget_s=BUDGET_S, seed=0, restarts=RESTARTS)
    row = {"scene": scene.id, "clone": bool(plan.success), "clone_failure": plan.failure.value if plan.failure else None}
    if with_original:
        actor = cached_actor()
        original = PolicyRollout(policy_chooser(actor), "original", obs_extension=actor.obs_extension).run(
            scene, world, budget_s=BUDGET_S, seed=0, restarts=RESTARTS)
        row["original"] = bool(original.success)
    return row


def _plot(rows: list[dict], original: int, n: int, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    rounds = [r["round"] for r in rows]
    ax.plot(rounds, [100.0 * r["eval_reached"] / n for r in rows], "o-", label="route clone, evaluation scenes")
    ax.plot(rounds, [100.0 * r["train_reached"] / r["train_scenes"] if r["train_scenes"] else np.nan for r in rows],
            "s--", label="route clone, its training scenes (one rollout)")
    ax.axhline(100.0 * original / n, color="#3a6", label="shipped actor's original agent, evaluation scenes")
    ax.set_xlabel("round (0: behaviour cloning, then DAgger)")
    ax.set_ylabel("reached the cutting pose (%)")
    ax.set_ylim(0, 105)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, path)


def main(argv: Sequence[str] | None = None) -> int:
    import torch

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--train", required=True, help="complex training scenes (not a test set)")
    ap.add_argument("--eval", default="data/scenes-v2/experience", help="evaluation scenes (a tuning split)")
    ap.add_argument("--rounds", type=int, default=5, help="DAgger rounds after behaviour cloning")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--limit", type=int, default=None, help="only the first N training and evaluation scenes")
    ap.add_argument("--work", default="runs/route-clone", help="demonstrations and clones")
    ap.add_argument("--out", default="docs/results/route-clone")
    args = ap.parse_args(argv)
    train = sorted(str(p) for p in Path(args.train).glob("*.json"))[: args.limit or None]
    evals = sorted(str(p) for p in Path(args.eval).glob("*.json"))[: args.limit or None]
    work, out = Path(args.work), Path(args.out)
    work.mkdir(parents=True, exist_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    with Pool(args.workers) as pool:
        demos = []
        for i, d in enumerate(pool.imap(_demonstrate, train)):
            demos.append(d)
            if (i + 1) % 50 == 0 or i + 1 == len(train):
                print(f"{time.time() - t0:7.0f} s demonstrations {i + 1}/{len(train)}: planned "
                      f"{sum(x['planned'] for x in demos)}, reached {sum(x['reached'] for x in demos)}, samples "
                      f"{sum(len(x['obs']) for x in demos)}", file=sys.stderr, flush=True)
        routes = {p: d["route"] for p, d in zip(train, demos) if d["reached"]}
        obs = [np.asarray(d["obs"], np.float32) for d in demos if d["reached"]]
        act = [np.asarray(d["act"], np.float32) for d in demos if d["reached"]]
        np.savez(work / "demos.npz", obs=np.concatenate(obs), act=np.concatenate(act))
        (work / "routes.json").write_text(json.dumps(routes))
        rows, records, original = [], [], 0
        for round_ in range(args.rounds + 1):
            samples = int(sum(len(o) for o in obs))
            model = str(work / f"clone-{round_}.pt")
            torch.save(fit_clone(np.concatenate(obs), np.concatenate(act)).state_dict(), model)
            results = list(pool.imap(_evaluate, [(p, model, round_ == 0) for p in evals]))
            records += [{"round": round_, **r} for r in results]
            if round_ == 0:
                original = sum(r["original"] for r in results)
            row = {"round": round_, "samples": samples, "eval_scenes": len(evals),
                   "eval_reached": sum(r["clone"] for r in results), "train_scenes": 0, "train_reached": 0}
            if round_ < args.rounds:
                labelled = list(pool.imap(_dagger_rollout, [(p, routes[p], model, round_) for p in routes]))
                row.update(train_scenes=len(routes), train_reached=sum(r["reached"] for r in labelled))
                obs += [np.asarray(r["obs"], np.float32) for r in labelled if r["obs"]]
                act += [np.asarray(r["act"], np.float32) for r in labelled if r["act"]]
            rows.append(row)
            print(f"{time.time() - t0:7.0f} s round {round_}: {samples} samples; the clone reached "
                  f"{row['eval_reached']}/{len(evals)} evaluation scenes (the shipped original agent {original}), "
                  f"{row['train_reached']}/{row['train_scenes']} of its training scenes", file=sys.stderr, flush=True)
    with (out / "rounds.csv").open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    (out / "eval.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    summary = {"train": args.train, "eval": args.eval, "train_scenes": len(train),
               "planned": sum(d["planned"] for d in demos), "demonstrated": len(routes),
               "eval_scenes": len(evals), "original_reached": original, "rounds": rows,
               "budget_s": BUDGET_S, "restarts": RESTARTS, "seconds": round(time.time() - t0)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    _plot(rows, original, len(evals), out / "route-clone.png")
    print(f"\n{args.train}: {len(train)} scenes, AORRTC planned {summary['planned']}, its route followed to the cut "
          f"on {len(routes)}; evaluation on {args.eval} ({len(evals)} scenes, {BUDGET_S:g} s, {RESTARTS} restarts; "
          f"the shipped actor's original agent: {original})\n")
    print("| round | samples | evaluation scenes reached | its training scenes reached (one rollout) |\n"
          "|---:|---:|---:|---:|")
    for r in rows:
        train_col = f"{r['train_reached']} / {r['train_scenes']}" if r["train_scenes"] else "-"
        print(f"| {r['round']} | {r['samples']} | {r['eval_reached']} / {len(evals)} | {train_col} |")
    print(f"\nwrote {out / 'rounds.csv'}, {out / 'summary.json'}, {out / 'eval.jsonl'}, {out / 'route-clone.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
