"""One planned pick, timed for the arm: joint positions and velocities over time.

    python -m bench.trajectory [--scene tests/fixtures/orchard-0042.json] [--planner ompl:rrtconnect]
        [--budget 2] [--seed 0] [--rate-hz 250] [--speed-scale 1] [--out docs/results/trajectory.png]
    python -m bench.trajectory --witness-split data/scenes/test-complex [--rate-hz 250]

Plans with the planner (in `PlanContext.local()`, as the benchmark harness does), judges the path with the
contract's checker, times it (`service.sim.trajectory.time_parameterize`), verifies the samples against the
Panda's limits and the path, re-checks every sampled configuration for collisions in the simulator, prints
the numbers and writes the plot (PNG) and the numbers plus the trajectory (JSON, same name).

`--witness-split` does the same checks, without planning or plotting, on the generator's witness path of
every scene of a split (many scenes in seconds) and prints the distribution.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from service.planning.context import PlanContext, run_plan
from service.planning.planners import get_planner
from service.scene.models import load_scene
from service.sim.checker import check_plan
from service.sim.trajectory import DEFAULT_RATE_HZ, time_parameterize, verify_trajectory
from service.sim.world import World

FIXTURE = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "orchard-0042.json"


def _plot(path: Path, title: str, traj, corner_times: list[float], v_max: tuple[float, ...]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, q, qd = np.asarray(traj.t), np.asarray(traj.q), np.asarray(traj.qd)
    fig, (ax_q, ax_v) = plt.subplots(2, 1, sharex=True, figsize=(8, 6), constrained_layout=True)
    colors = plt.cm.tab10(np.arange(q.shape[1]))
    for i, c in enumerate(colors):
        ax_q.plot(t, q[:, i], color=c, label=f"joint {i + 1}")
        ax_v.plot(t, qd[:, i], color=c)
    for v in sorted(set(v_max)):
        ax_v.axhline(v, color="0.5", ls="--", lw=0.8)
        ax_v.axhline(-v, color="0.5", ls="--", lw=0.8)
    for ax in (ax_q, ax_v):
        for tc in corner_times:
            ax.axvline(tc, color="0.3", ls=":", lw=0.8)
    ax_q.set_ylabel("position [rad]")
    ax_v.set_ylabel("velocity [rad/s]\n(dashed: Panda limits)")
    ax_v.set_xlabel("time [s] (dotted: stop at a waypoint)")
    ax_q.legend(ncol=4, fontsize=8, loc="best")
    ax_q.set_title(title, fontsize=10)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _witness_split(split: Path, rate_hz: float) -> None:
    durations, ratios, deviations, ms, samples, colliding = [], [], [], [], 0, 0
    files = sorted(split.glob("*.json"))
    for f in files:
        scene = load_scene(str(f))
        path = scene.model_extra["generator"]["witness_path"]
        t0 = time.perf_counter()
        traj = time_parameterize(path, scene.robot_spec, rate_hz=rate_hz)
        ms.append((time.perf_counter() - t0) * 1e3)
        report = verify_trajectory(traj, path, scene.robot_spec)
        with World(scene) as world:
            colliding += sum(world.in_collision(np.asarray(q)) for q in traj.q)
        durations.append(traj.duration_s)
        ratios.append((report.velocity, report.acceleration, report.jerk))
        deviations.append(report.path_deviation_rad)
        samples += len(traj.t)
    worst = np.max(ratios, axis=0)
    print(f"{len(files)} witness paths of {split} at {rate_hz:g} Hz: duration median {np.median(durations):.3f} s "
          f"[{min(durations):.3f}, {max(durations):.3f}]; worst ratio velocity {worst[0]:.12f}, acceleration "
          f"{worst[1]:.12f}, jerk {worst[2]:.12f}; path deviation max {max(deviations):.2g} rad; "
          f"{colliding} of {samples} samples in collision; parameterisation median {np.median(ms):.2f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default=str(FIXTURE))
    ap.add_argument("--planner", default="ompl:rrtconnect", help="any registered planner (augment needs models/)")
    ap.add_argument("--budget", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rate-hz", type=float, default=DEFAULT_RATE_HZ)
    ap.add_argument("--speed-scale", type=float, default=1.0)
    ap.add_argument("--out", default="docs/results/trajectory.png")
    ap.add_argument("--witness-split", type=Path, help="check the witness paths of this split's scenes instead")
    args = ap.parse_args()
    if args.witness_split is not None:
        _witness_split(args.witness_split, args.rate_hz)
        return

    scene = load_scene(args.scene)
    spec = scene.robot_spec
    planner = get_planner(args.planner)
    warm = getattr(planner, "warm_up", None)
    if callable(warm):  # as the harness does: one-off costs (imports, the actor, the world) before the timed plan
        warm(scene, PlanContext.local())
    plan = run_plan(planner, scene, budget_s=args.budget, seed=args.seed, context=PlanContext.local())
    check = check_plan(scene, plan.joint_path)
    if not (plan.success and check.success):
        raise SystemExit(f"{args.planner} found no checked path for {scene.id}: {plan.failure} / {check.message}")

    t0 = time.perf_counter()
    traj = time_parameterize(plan.joint_path, spec, rate_hz=args.rate_hz, speed_scale=args.speed_scale)
    timing_ms = (time.perf_counter() - t0) * 1e3
    report = verify_trajectory(traj, plan.joint_path, spec)
    with World(scene) as world:
        colliding = sum(world.in_collision(np.asarray(q)) for q in traj.q)
    half = time_parameterize(plan.joint_path, spec, rate_hz=args.rate_hz, speed_scale=args.speed_scale / 2)

    q = np.asarray(traj.q)
    corner_times = [traj.t[int(np.argmin(np.linalg.norm(q - w, axis=1)))] for w in np.asarray(plan.joint_path)[1:-1]]
    summary = {
        "scene": scene.id, "planner": args.planner, "budget_s": args.budget, "seed": args.seed,
        "waypoints": len(plan.joint_path), "path_length_m": check.path_length_m,
        "rate_hz": traj.rate_hz, "speed_scale": traj.speed_scale, "samples": len(traj.t),
        "duration_s": traj.duration_s, "duration_at_half_speed_scale_s": half.duration_s,
        "parameterisation_ms": timing_ms,
        "worst_ratio": {"velocity": report.velocity, "acceleration": report.acceleration, "jerk": report.jerk},
        "path_deviation_rad": report.path_deviation_rad, "colliding_samples": int(colliding),
        "limits_source": spec.limits_source,
    }
    width = max(map(len, summary))
    for k, v in summary.items():
        print(f"{k:{width}s}  {v:.6g}" if isinstance(v, float) else f"{k:{width}s}  {v}")

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    title = (f"{scene.id}, {args.planner} (seed {args.seed}): {len(plan.joint_path)} waypoints, "
             f"{traj.duration_s:.3f} s at speed scale {traj.speed_scale:g}")
    _plot(out, title, traj, corner_times, spec.max_velocity)
    out.with_suffix(".json").write_text(json.dumps(
        {**summary, "joint_path": plan.joint_path, "trajectory": traj.model_dump(mode="json")}))
    print(f"wrote {out} and {out.with_suffix('.json')}")


if __name__ == "__main__":
    main()
