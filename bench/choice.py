"""Time of the demonstrator's approach choice (`service.agent.scripted.choose_approach`), by phase.

    python -m bench.choice --scenes data/scenes-v2/experience [--limit 100] [--out runs/bench/choice]

The choice is the largest single cost of an RL plan with the shipped actor (its observation extension,
`service.agent.extension`: about half of an augment plan's time at the median on v2 `experience`). Every scene is
chosen unhurried (no deadline) in one planning World of this process, one after the other, so that the phases are
timed without a second process beside them. Phases (wall seconds, nested in `total`):
- `hand`: the hand proxy's Bullet contact passes (`HandProxy.penetrations`, straight-in and transit; the
  pre-filter `HandProxy.surely_touching` before them counts in `total` only),
- `ik`: every IK the choice made, its dry runs' included (`WorldStats.ik`),
- `collision`: every collision check, dry runs included (`WorldStats.collision`),
- `dry_run`: the dry runs of the step rule (`_dry_run`, their IK and collision checks included).

Then, per scene, the hand pre-filter against Bullet on the choice's candidate poses at k (`HandProxy.surely_touching`
against `HandProxy.touches` at the World's margin): poses flagged, poses Bullet finds touching, flagged ones Bullet
finds clear (must be 0), and the time of each over all candidates.

Writes `<out>/choice.jsonl` (one record per scene: the phases, the counts of `scripted.Choice` and the chosen
approach, so that two trees' choices can be compared scene by scene), `<out>/choice.csv` (the same without the
approach), `<out>/choice.png` (box plots of the phases) and `<out>/summary.json`, and prints the table (median, mean
and p90 of each phase, ms).
"""
from __future__ import annotations

import argparse
import csv
import json
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Sequence

import numpy as np

from bench.plots import save_figure

PHASES = ("total", "hand", "ik", "collision", "dry_run")


@contextmanager
def _timed(acc: dict[str, float], name: str, owner, attr: str):
    """Accumulate the wall time of `owner.attr` calls into acc[name] while the block runs."""
    original = getattr(owner, attr)

    def wrapper(*args, **kwargs):
        t = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            acc[name] += time.perf_counter() - t

    setattr(owner, attr, wrapper)
    try:
        yield
    finally:
        setattr(owner, attr, original)


def _hand_check(world) -> dict:
    """The hand pre-filter against Bullet on the choice's candidate poses at k (module docstring)."""
    from service.agent.scripted import THETAS, TILTS, _candidates
    from service.baselines.ompl_planners import hand_proxy
    from service.scene.features import ObstacleArrays
    from service.scene.frames import scene_frame
    from service.scene.geometry import quat_multiply, quat_to_matrix

    proxy, k = hand_proxy(world), np.asarray(world.scene.k, float)
    quats = quat_multiply(scene_frame(world.scene).quaternion, _candidates(THETAS, TILTS)[1])
    t = time.perf_counter()
    flagged = proxy.surely_touching(np.broadcast_to(k, (len(quats), 3)), quat_to_matrix(quats),
                                    ObstacleArrays.of_scene(world.scene), world.margin)
    t_filter = time.perf_counter() - t
    obstacles = frozenset(world.obstacle_bodies)
    t = time.perf_counter()
    with world.robot_parked():
        touching = np.array([proxy.touches(k, q, obstacles, world.margin) for q in quats])
    proxy.park()
    return {"hand_poses": len(quats), "hand_flagged": int(flagged.sum()), "hand_touching": int(touching.sum()),
            "hand_false_flags": int((flagged & ~touching).sum()), "hand_filter_s": round(t_filter, 5),
            "hand_bullet_s": round(time.perf_counter() - t, 5)}


def _write_csv(rows: list[dict], path: Path) -> None:
    fields = [k for k in rows[0] if k != "approach"] if rows else ["scene_id"]
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)


def _plot(rows: list[dict], path: Path, title: str) -> None:
    """Box plots (5-95 %) of each phase's time per scene, ms."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.boxplot([[1e3 * r[k] for r in rows] for k in PHASES], whis=(5, 95), showfliers=False)
    ax.set_xticks(range(1, len(PHASES) + 1))
    ax.set_xticklabels(PHASES)
    ax.set_ylabel("ms per scene (unhurried choice)")
    ax.grid(axis="y", alpha=0.3)
    ax.set_title(title, fontsize=9)
    save_figure(fig, path)


def main(argv: Sequence[str] | None = None) -> int:
    from service.agent import scripted
    from service.baselines.ompl_planners import HandProxy, hand_proxy
    from service.scene.models import load_scene
    from service.sim.world import PLANNING

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="data/scenes-v2/experience", help="scene directory (a tuning split)")
    ap.add_argument("--limit", type=int, default=None, help="only the first N scenes (sorted by file name)")
    ap.add_argument("--out", default="runs/bench/choice")
    args = ap.parse_args(argv)
    paths = sorted(Path(args.scenes).glob("*.json"))[: args.limit or None]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, path in enumerate(paths):
        scene = load_scene(str(path))
        acc = dict.fromkeys(PHASES, 0.0)
        with PLANNING.build(scene) as world:
            hand_proxy(world)  # built once per process: not the first scene's cost
            with _timed(acc, "hand", HandProxy, "penetrations"), _timed(acc, "dry_run", scripted, "_dry_run"):
                t = time.perf_counter()
                choice = scripted.choose_approach(world)
                acc["total"] = time.perf_counter() - t
            acc["ik"], acc["collision"] = world.stats.ik, world.stats.collision
            hand = _hand_check(world)
        a = choice.approach
        rows.append({"scene_id": scene.id, **{k: round(v, 5) for k, v in acc.items()}, **hand,
                     "poses": choice.poses, "clear": choice.clear, "ik_tried": choice.ik_tried,
                     "reachable": choice.reachable, "dry_runs": choice.dry_runs, "reached": choice.reached,
                     "approach": [round(a.theta, 6), round(a.tilt, 6), None if a.psi is None else round(a.psi, 6),
                                  list(a.aim)]})
        print(f"[{i + 1}/{len(paths)}] {scene.id}: {1e3 * acc['total']:.0f} ms, reached {choice.reached}",
              flush=True)
    (out / "choice.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    _write_csv(rows, out / "choice.csv")
    table = {k: {"median_ms": 1e3 * float(np.median([r[k] for r in rows])),
                 "mean_ms": 1e3 * float(np.mean([r[k] for r in rows])),
                 "p90_ms": 1e3 * float(np.percentile([r[k] for r in rows], 90))} for k in PHASES}
    flagged, touching, false_flags = (sum(r[f"hand_{k}"] for r in rows) for k in ("flagged", "touching", "false_flags"))
    summary = {"scenes": args.scenes, "n": len(rows), "reached": sum(r["reached"] for r in rows), "table": table,
               "hand": {"flagged": flagged, "touching": touching, "false_flags": false_flags}}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    _plot(rows, out / "choice.png", f"approach choice by phase, {args.scenes} ({len(rows)} scenes)")
    print(f"\n{args.scenes}: {len(rows)} scenes, the dry run reached on {summary['reached']}\n")
    print("| phase | median ms | mean ms | p90 ms |\n|---|---:|---:|---:|")
    for k, v in table.items():
        print(f"| {k} | {v['median_ms']:.1f} | {v['mean_ms']:.1f} | {v['p90_ms']:.1f} |")
    print(f"\nhand pre-filter on the candidate poses at k ({sum(r['hand_poses'] for r in rows)} poses): flagged "
          f"{flagged} of the {touching} Bullet finds touching ({100 * flagged / max(1, touching):.0f} %), "
          f"{false_flags} flagged that Bullet finds clear; per scene (median) "
          f"{1e3 * np.median([r['hand_filter_s'] for r in rows]):.1f} ms against Bullet's "
          f"{1e3 * np.median([r['hand_bullet_s'] for r in rows]):.1f} ms")
    print(f"\nwrote {out / 'choice.jsonl'}, {out / 'choice.csv'}, {out / 'choice.png'}, {out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
