"""Per-step decision time of the original and the augment agent (paper §4.3: "only marginally higher").

    python -m bench.decision_time --split test-complex [--limit 30] [--budget 2]

A step's decision time is what `PolicyRollout.step` takes: the chooser (actor forward pass; for the augment
agent inside a risk cell also the experience samples, the virtual executions of a_theta, a_E and a_mix and the
rejection loop) plus the virtual execution of the chosen action when the chooser did not already do it. That is
the time from an observation to a move that has been checked for IK and collisions, i.e. what a robot waits for
per step. Both agents run the same scenes with the same seed and budget; the augment agent retrieves its
experience from the base once per plan (retrieval is reported separately, it is not a per-step cost), and an actor
with a per-scene observation extension computes it once per plan (`extension_per_plan`: for the shipped actor the
approach choice, `service.agent.extension`).

Writes runs/bench/decision_time_<split>.json and .csv (one row per step: planner, scene, step, seconds,
in_risk_cell, source, rejections) and prints p50/p99 (ms), also for the augment agent's in-cell steps only.
"""
from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from service.agent.rollout import PolicyRollout, policy_chooser
from service.scene.models import load_scene

OUT = Path("runs/bench")


def _stats(x: Sequence[float]) -> dict[str, float]:
    a = np.asarray(x, float) * 1e3
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "mean_ms": float(a.mean()), "p50_ms": float(np.percentile(a, 50)),
            "p90_ms": float(np.percentile(a, 90)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


def main(argv: Sequence[str] | None = None) -> int:
    from service.agent.extension import forget_choices
    from service.planning.augment import AugmentPlanner, augment_chooser
    from service.planning.context import PlanContext

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", default="test-complex")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--model", default="models/actor.pt")
    ap.add_argument("--base", default="models/experiences.json")
    ap.add_argument("--budget", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)
    paths = sorted(Path("data/scenes", args.split).glob("*.json"))[: args.limit or None]
    augment = AugmentPlanner()
    rows = []
    per = {"original": [], "augment": [], "augment_in_cell": [], "augment_outside": []}
    retrieval, extension = [], []
    for p in paths:
        scene = load_scene(str(p))
        context = PlanContext.local(args.model, args.base)
        policy = context.policy()
        retrieved = context.retrieve(scene)
        retrieval.append(context.timing["retrieval"])
        experience = retrieved.experience if retrieved is not None else None
        for name, chooser in (("original", policy_chooser(policy)),
                              ("augment", augment_chooser(policy, experience, augment.params))):
            samples: list[tuple[float, object]] = []
            forget_choices()  # each plan chooses its approach itself (a per-plan cost, reported apart)
            result = PolicyRollout(chooser, name, on_step=lambda dt, d: samples.append((dt, d)),
                                   obs_extension=policy.obs_extension).run(scene, context.world(scene), args.budget,
                                                                           args.seed)
            if name == "original" and policy.obs_extension != "none":
                extension.append(result.timing["extension"])
            for i, (dt, decision) in enumerate(samples):
                rows.append({"planner": name, "scene_id": scene.id, "step": i, "seconds": dt,
                             "in_risk_cell": bool(decision.in_risk_cell), "source": decision.source,
                             "rejections": int(decision.rejections)})
                per[name].append(dt)
                if name == "augment":
                    per["augment_in_cell" if decision.in_risk_cell else "augment_outside"].append(dt)
    table = {k: _stats(v) for k, v in per.items()}
    table["retrieval_per_plan"] = _stats(retrieval)
    table["extension_per_plan"] = _stats(extension)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"decision_time_{args.split}"
    with stem.with_suffix(".csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["planner"])
        w.writeheader()
        w.writerows(rows)
    stem.with_suffix(".json").write_text(json.dumps({"settings": vars(args) | {"n_scenes": len(paths)},
                                                    "table": table}, indent=2) + "\n")
    print(f"{'':18s} {'n':>6s} {'p50 ms':>8s} {'p99 ms':>8s} {'mean ms':>8s}")
    for k, s in table.items():
        if s.get("n"):
            print(f"{k:18s} {s['n']:6d} {s['p50_ms']:8.2f} {s['p99_ms']:8.2f} {s['mean_ms']:8.2f}")
    print(f"wrote {stem}.json/.csv")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
