"""What the learned agents' action space can follow: the step rule and a tool-pose follower on a sampling planner's
own path (issue 11's measured ceiling; reporting only, nothing is tuned by it).

    python -m bench.transit --scenes data/scenes-v2/experience [--failed-in runs/x/results.jsonl --failed-by augment]
                            [--planner ompl:aorrtc] [--limit N] [--out runs/bench/transit]

The agents act in tool space: a position step of at most LAMBDA per T_k axis and a target orientation reached by
SLERP(GAMMA), then IK from the current configuration (`World.execute`, the joint segment checked at the World's
margin); a refused move leaves the arm where it is. On each scene the planner solves (2 s, seed 0), four
followers run move by move in the planning World, at most MAX_STEPS moves:

- `choice`: the step rule with the approach choice's approach (`scripted.choose_approach`, unhurried: its dry run,
  at most `scripted.DRY_STEPS` moves).
- `planner_cut`: the step rule with the planner's cutting pose as the approach (its approach angle, tilt, roll and
  offset from k, `cutting_pose_from_local`): the straight transit to the pre-cut point and in, as the agents go.
- `poses`: the planner's own tool poses, every SPACING m or TURN rad of its tool path and at each of its waypoints,
  each commanded exactly as an action (the displacement to it, and a target quaternion beyond it on the same arc so
  that SLERP(GAMMA) lands on it). Where the planner's path goes round the clutter, so does this follower.
- `poses_posture`: the same, and a refused move tried once more with IK seeded at the planner's configuration of
  that pose: a posture hint that a tool-space action does not carry.

`planner_cut`'s and the pose followers' moves are checked at FOLLOW_MARGIN, the checker's 0 (`--follow-margin`);
the planner plans at the World's margin (1 mm) and `choice` is the agents' own dry run at it. The planner's paths
graze obstacles within that margin, and IK's 1 mm tolerance would refuse a retraced path for that alone
(`--follow-margin 0.001`: docs/what-was-tried.md). So the three are upper bounds of what the agents could do.

A follower stops at the cutting pose (success), after PATIENCE refused moves in a row (the step rule's variants;
the pose followers at their first: the same command would be refused again) or at MAX_STEPS. For every refused
move the links that block it are recorded (the first configuration of its joint segment in contact, by link
name; "ik" where IK found no configuration).

`--failed-in RESULTS --failed-by PLANNER`: only the scenes PLANNER failed in a harness run's results.jsonl
(`bench.planners`). Writes `<out>/transit.jsonl` (per scene and follower), `<out>/transit.csv`,
`<out>/summary.json`, `<out>/transit.png` and prints the table.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
from collections import Counter
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from bench.plots import save_figure

FOLLOWERS = ("choice", "planner_cut", "poses", "poses_posture")
SPACING = 0.02
"""Tool travel (m) between the planner's poses the pose followers command (below LAMBDA on every axis)."""
TURN = math.radians(15.0)
"""Tool rotation (rad) between commanded poses: within what one SLERP(GAMMA) step can land on exactly (the target
beyond the pose must stay within the shorter arc: under GAMMA * 180 deg)."""
PATIENCE = 8
"""The step rule's refused moves in a row before it gives up (the plans' `rollout.PATIENCE`)."""
FOLLOW_MARGIN = 0.0
"""Collision margin (m) of the followers' moves but `choice`'s (module docstring)."""


def _blocking_links(world, q0: np.ndarray, q1: np.ndarray) -> list[str]:
    """Names of the robot links in contact (at the World's margin) at the first configuration of q0 -> q1 that has
    any; [] if none does."""
    from service.sim.world import interpolate

    for q in interpolate(q0, q1)[1:]:
        links = {link for link, _ in world.contacts(q)}
        if links:
            return sorted(world.client.getJointInfo(world.robot.body, j)[12].decode() for j in links)
    return []


def follow_commands(world, command: Callable, hint: Callable | None, patience: int, max_steps: int) -> dict:
    """Move by move from the start: command(q, i, refused) -> the action (7,) in T_k or None (nothing left to
    command), i counting the valid moves; hint(i) -> a configuration to seed a refused move's IK with, or None.
    -> {"reached", "moves", "refused", "links"}."""
    from service.agent.observation import GAMMA, LAMBDA, action_to_world
    from service.scene.frames import scene_frame
    from service.sim.world import ExecStatus, Execution

    frame = scene_frame(world.scene)
    q = np.asarray(world.scene.start_joints, float)
    links: Counter = Counter()
    valid = refused = run = 0
    last_refused = False
    for _ in range(max_steps):
        if world.is_cutting_pose(q):
            break
        action = command(q, valid, last_refused)
        if action is None:
            break
        dp, q_target = action_to_world(frame, action)
        ex = world.execute(q, dp, q_target, LAMBDA, GAMMA)
        seed = None if ex.valid or hint is None else hint(valid)
        if seed is not None:
            sol = world.ik(ex.pose.position, ex.pose.quaternion, seed=seed)
            if sol.success and world.motion_free(q, sol.q):
                ex = Execution(ExecStatus.valid, sol.q, world.fk(sol.q))
        last_refused = not ex.valid
        if ex.valid:
            q, valid, run = np.asarray(ex.q, float), valid + 1, 0
            continue
        refused, run = refused + 1, run + 1
        if ex.status is ExecStatus.invalid_ik:
            links["ik"] += 1
        else:
            sol = world.ik(ex.pose.position, ex.pose.quaternion, seed=q)
            links.update(_blocking_links(world, q, sol.q) if sol.success else ["ik"])
        if run >= patience:
            break
    return {"reached": bool(world.is_cutting_pose(q)), "moves": valid + refused, "refused": refused,
            "links": dict(links)}


def planner_poses(world, joint_path: np.ndarray, spacing: float = SPACING, turn: float = TURN
                  ) -> tuple[list, np.ndarray]:
    """The tool poses a pose follower commands along a planner's (m, 7) joint path and the planner's configuration
    of each ((n, 7)): every `spacing` m or `turn` rad of tool motion through the path's 0.01 rad interpolation, and
    every waypoint (a shortcut past a waypoint could cut the corner the planner went round)."""
    from service.scene.geometry import quat_angle
    from service.sim.world import interpolate

    parts = [interpolate(joint_path[j], joint_path[j + 1])[:-1] for j in range(len(joint_path) - 1)]
    dense = np.concatenate(parts + [joint_path[-1:]])
    corners = set(np.cumsum([len(p) for p in parts]).tolist())
    poses, configs, last = [], [], world.fk(dense[0])
    for j in range(1, len(dense)):
        pose = world.fk(dense[j])
        if (j in corners or float(np.linalg.norm(pose.position - last.position)) >= spacing
                or quat_angle(pose.quaternion, last.quaternion) >= turn):
            poses.append(pose)
            configs.append(dense[j])
            last = pose
    return poses, np.asarray(configs)


def pose_action(frame, pose_now, target, gamma: float, lam: float) -> np.ndarray:
    """The action (7,) in T_k that moves the tool from `pose_now` onto `target` in one step: the displacement in
    step units, and the quaternion on the arc from the current orientation through the target's at 1 / gamma, so that
    `World.execute`'s SLERP(gamma) ends on the target's."""
    from service.scene.geometry import slerp

    a = np.empty(7)
    a[:3] = frame.vector_to_local(target.position - pose_now.position) / lam
    a[3:] = frame.quat_to_local(slerp(pose_now.quaternion, target.quaternion, 1.0 / gamma))
    return a


def follow(world, joint_path: np.ndarray, max_steps: int, margin: float = FOLLOW_MARGIN) -> dict[str, dict]:
    """The four followers (module docstring) on `world`'s scene, a planner's successful `joint_path` given; all but
    `choice` move at `margin`."""
    from service.agent import scripted
    from service.scene.frames import scene_frame

    frame = scene_frame(world.scene)
    choice = scripted.choose_approach(world)
    out = {"choice": {"reached": bool(choice.reached), "moves": None if choice.dry_path is None
                      else len(choice.dry_path) - 1, "refused": None, "links": {}}}
    world_margin, world.margin = world.margin, margin
    try:
        out.update(_follow_planner(world, frame, joint_path, max_steps))
    finally:
        world.margin = world_margin
    return out


def _follow_planner(world, frame, joint_path: np.ndarray, max_steps: int) -> dict[str, dict]:
    """`planner_cut`, `poses` and `poses_posture` in `world` as it is."""
    from service.agent import scripted
    from service.agent.observation import GAMMA, LAMBDA, observe
    from service.baselines.ompl_planners import cutting_pose_from_local

    out = {}
    end = world.fk(joint_path[-1])
    cut = cutting_pose_from_local(frame.point_to_local(end.position), frame.quat_to_local(end.quaternion), world.goal)
    approach = scripted.Approach(cut.theta, cut.tilt, cut.psi, aim=tuple(cut.offset))
    view = scripted.aim_frame(frame, approach)
    out["planner_cut"] = follow_commands(world, lambda q, i, refused: scripted.scripted_action(
        observe(world, q, refused, view), approach), None, PATIENCE, max_steps)
    poses, configs = planner_poses(world, joint_path)

    def command(q, i, refused):
        return None if i >= len(poses) else pose_action(frame, world.fk(q), poses[i], GAMMA, LAMBDA)

    out["poses"] = follow_commands(world, command, None, 1, max_steps)
    out["poses_posture"] = follow_commands(world, command, lambda i: configs[i] if i < len(configs) else None, 1, max_steps)
    return out


def _failed_scenes(results: str, planner: str) -> set[str]:
    rows = [json.loads(line) for line in Path(results).read_text().splitlines() if line.strip()]
    return {r["scene_id"] for r in rows if r["planner"] == planner and not (r.get("check") or {}).get("success")}


def _plot(summary: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    n = summary["n"]
    shares = [100.0 * summary["followers"][f]["reached"] / max(1, n) for f in FOLLOWERS]
    ax.bar(FOLLOWERS, shares, color=["#888", "#c66", "#69c", "#3a6"])
    for x, s in enumerate(shares):
        ax.text(x, s + 1, f"{s:.0f} %", ha="center", fontsize=9)
    ax.set_ylim(0, 105)
    ax.set_ylabel(f"reached the cutting pose (% of {n} scenes)")
    ax.set_title(title, fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    save_figure(fig, path)


def main(argv: Sequence[str] | None = None) -> int:
    from service.agent.rollout import MAX_STEPS
    from service.planning.context import PlanContext
    from service.planning.planners import get_planner
    from service.scene.models import load_scene

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="data/scenes-v2/experience", help="scene directory (a tuning split)")
    ap.add_argument("--planner", default="ompl:aorrtc", help="the sampling planner whose paths are followed")
    ap.add_argument("--budget", type=float, default=2.0)
    ap.add_argument("--failed-in", default=None, help="a harness run's results.jsonl: only scenes failed there")
    ap.add_argument("--failed-by", default="augment", help="with --failed-in: the planner whose failures count")
    ap.add_argument("--limit", type=int, default=None, help="only the first N scenes (sorted by file name)")
    ap.add_argument("--follow-margin", type=float, default=FOLLOW_MARGIN,
                    help="collision margin (m) of every follower but choice (default the checker's 0)")
    ap.add_argument("--out", default="runs/bench/transit")
    args = ap.parse_args(argv)
    paths = sorted(Path(args.scenes).glob("*.json"))
    if args.failed_in:
        failed = _failed_scenes(args.failed_in, args.failed_by)
        paths = [p for p in paths if load_scene(str(p)).id in failed]
    paths = paths[: args.limit or None]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    context = PlanContext.local()
    planner = get_planner(args.planner)
    rows, unsolved = [], []
    for i, path in enumerate(paths):
        scene = load_scene(str(path))
        plan = planner.plan(scene, budget_s=args.budget, seed=0, context=context)
        if not plan.success:
            unsolved.append(scene.id)
            print(f"[{i + 1}/{len(paths)}] {scene.id}: {args.planner} found no path, skipped", flush=True)
            continue
        result = follow(context.world(scene), np.asarray(plan.joint_path, float), MAX_STEPS, args.follow_margin)
        for name, r in result.items():
            rows.append({"scene_id": scene.id, "follower": name, **r})
        print(f"[{i + 1}/{len(paths)}] {scene.id}: " + ", ".join(
            f"{name} {'reached' if r['reached'] else 'no'}" for name, r in result.items()), flush=True)
    n = len(rows) // len(FOLLOWERS)
    followers = {}
    for name in FOLLOWERS:
        mine = [r for r in rows if r["follower"] == name]
        links: Counter = Counter()
        for r in mine:
            links.update(r["links"])
        followers[name] = {"reached": sum(r["reached"] for r in mine), "refused_links": dict(links.most_common())}
    summary = {"scenes": args.scenes, "planner": args.planner, "follow_margin_m": args.follow_margin,
               "failed_in": args.failed_in,
               "failed_by": args.failed_by if args.failed_in else None, "n": n, "unsolved_by_planner": unsolved,
               "followers": followers}
    (out / "transit.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    with (out / "transit.csv").open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=["scene_id", "follower", "reached", "moves", "refused"], extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    what = f"{args.scenes}" + (f", scenes {args.failed_by} failed" if args.failed_in else "")
    _plot(summary, out / "transit.png", f"following {args.planner}'s path, {what} ({n} scenes)")
    print(f"\n{what}: {n} scenes {args.planner} solved ({len(unsolved)} it did not)\n")
    print("| follower | reached | links blocking the refused moves |\n|---|---:|---|")
    for name, s in followers.items():
        top = ", ".join(f"{k} {v}" for k, v in list(s["refused_links"].items())[:6]) or "-"
        print(f"| {name} | {s['reached']} / {n} | {top} |")
    print(f"\nwrote {out / 'transit.jsonl'}, {out / 'transit.csv'}, {out / 'transit.png'}, {out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
