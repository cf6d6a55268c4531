"""Ablations of the augment agent: the paper's Figure 5b and the size of the experience base.

    python -m bench.ablations similarity --split test-complex            # success vs retrieved similarity
    python -m bench.ablations base-size  --split test-complex            # success vs base size 0/25/50/100
    python -m bench.ablations similarity --split experience --leave-one-out   # for tuning (gate): no test data

Outputs under runs/bench/ablations/ (``--out``): ``<study>_<split>.csv`` (one row per plan), ``.json``
(the aggregated table and the settings) and ``.png`` (the plot).

similarity (Figure 5b): for every scene the base's experiences are ranked by similarity and the augment agent
plans once with each of the experiences at ranks ``--ranks`` (1 = the most similar, i.e. normal retrieval; a
larger rank forces a less similar experience). Plans are binned by the similarity of the experience used and
the success rate per bin is plotted against the original agent's success on the same scenes (a dashed line).
The similarity gate is off here (every experience is used), whatever the planner's default.

base-size: nested random subsets (seeded; the 25 are among the 50, the 50 among the 100) of the base of sizes
``--sizes``; every scene retrieves its most similar experience from the subset. Size 0 is the augment agent
without experience, i.e. the original agent.

``--leave-one-out`` drops, for each scene, the experiences built from that very scene (needed when the
scenes are the `experience` split itself, e.g. to choose the gate or tau without touching the test splits).

Every success is re-judged by the contract's checker (`service.sim.checker.check_plan`) from the joint path
alone; the CSV has both the planner's flag and the checker's verdict, and the tables use the checker's.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from service.experience.experience import Experience
from service.scene.models import Scene, load_scene

OUT = Path("runs/bench/ablations")
RANKS = (1, 2, 3, 5, 10, 20, 40, 70, 100)
SIZES = (0, 25, 50, 100)
BINS = (0.0, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0001)


@dataclass
class PlanRow:
    study: str
    split: str
    scene_id: str
    planner: str
    setting: str
    experience_id: str | None
    similarity: float | None
    success: bool
    checked: bool
    failure: str | None
    steps: int
    path_length_m: float | None
    planning_time_s: float
    in_cell_steps: int
    fusion_steps: int
    experience_steps: int


def scene_paths(split: str, limit: int | None = None, root: str = "data/scenes") -> list[Path]:
    paths = sorted(Path(root, split).glob("*.json"))
    return paths[:limit] if limit else paths


def load_base(path: str | os.PathLike) -> list[Experience]:
    from service.experience.build import load_base_file

    return [Experience.from_dict(d, validate=False) for d in load_base_file(path)]


def _context(model: str, experiences: Sequence[Experience], features, rank: int = 1):
    """A local PlanContext (the harness's planning conditions) retrieving the rank-th most similar of
    `experiences`."""
    from service.planning.context import ExperienceBase, PlanContext

    return PlanContext.local(model, ExperienceBase.from_experiences(experiences), rank=rank, features=features)


def run_plan(planner, scene: Scene, budget_s: float, seed: int, study: str, split: str, setting: str,
             context) -> PlanRow:
    from service.agent.extension import forget_choices
    from service.planning.context import run_plan as plan_in_context
    from service.sim.checker import check_plan

    forget_choices()  # every plan pays for its own approach choice (bench.planners does the same)
    res = plan_in_context(planner, scene, budget_s=budget_s, seed=seed, context=context)
    checked = bool(res.success and check_plan(scene, res.joint_path).success)
    dec = res.details.get("decisions") or []
    srcs = res.details.get("sources") or {}
    return PlanRow(study, split, scene.id, planner.name, setting,
                   res.experience.id if res.experience else None,
                   float(res.experience.similarity) if res.experience else None,
                   bool(res.success), checked, res.failure.value if res.failure else None, int(res.steps or 0),
                   float(res.path_length_m) if res.path_length_m is not None else None,
                   float(res.planning_time_s), sum(1 for d in dec if d.get("in_risk_cell")),
                   int(srcs.get("fusion", 0)), int(srcs.get("experience", 0)))


def write_rows(rows: Sequence[PlanRow], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(PlanRow.__dataclass_fields__))
        w.writeheader()
        for r in rows:
            w.writerow(r.__dict__)


def _rate(rows: Iterable[PlanRow]) -> tuple[float | None, int]:
    """(checker-judged success rate or None when there are no rows, number of rows)"""
    rows = list(rows)
    return (sum(r.checked for r in rows) / len(rows) if rows else None), len(rows)


def _planners(overrides: dict[str, Any]):
    """The original agent and the augment agent with the similarity gate off (every experience is used)."""
    from service.planning.augment import AugmentPlanner
    from service.planning.policy import OriginalPlanner

    return OriginalPlanner(), AugmentPlanner(similarity_gate=None, **overrides)


def _usable(base: Sequence[Experience], scene: Scene, leave_one_out: bool) -> list[Experience]:
    return [e for e in base if not (leave_one_out and e.source_scene_id == scene.id)]


def similarity_study(args, scenes: list[Scene], base: list[Experience]) -> dict[str, Any]:
    from service.scene.features import compute_features

    original, augment = _planners(args.overrides)
    rows: list[PlanRow] = []
    for i, scene in enumerate(scenes):
        feats = compute_features(scene)
        usable = _usable(base, scene, args.leave_one_out)
        rows.append(run_plan(original, scene, args.budget, args.seed, "similarity", args.split, "original",
                             _context(args.model, [], feats)))
        for rank in args.ranks:
            if rank > len(usable):
                continue
            rows.append(run_plan(augment, scene, args.budget, args.seed, "similarity", args.split, f"rank{rank}",
                                 _context(args.model, usable, feats, rank)))
        _progress(i, len(scenes), rows)
    return {"rows": rows, "table": similarity_table(rows, args.ranks)}


def similarity_table(rows: Sequence[PlanRow], ranks: Sequence[int]) -> dict[str, Any]:
    """Success per similarity bin (with the bin's mean similarity) and per forced rank."""
    bins = []
    aug = [r for r in rows if r.planner == "augment"]
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        sel = [r for r in aug if lo <= r.similarity < hi]
        rate, n = _rate(sel)
        # the original agent on the same (scene) population as this bin's plans
        ids = {r.scene_id for r in sel}
        o_rate, _ = _rate(r for r in rows if r.planner == "original" and r.scene_id in ids)
        bins.append({"lo": lo, "hi": min(hi, 1.0), "n": n,
                     "similarity_mean": float(np.mean([r.similarity for r in sel])) if sel else None,
                     "augment_success": rate, "original_success_same_scenes": o_rate})
    by_rank = []
    for rank in ranks:
        sel = [r for r in aug if r.setting == f"rank{rank}"]
        rate, n = _rate(sel)
        sims = [r.similarity for r in sel]
        by_rank.append({"rank": rank, "n": n, "success": rate,
                        "similarity_median": float(np.median(sims)) if sims else None})
    o_rate, o_n = _rate(r for r in rows if r.planner == "original")
    return {"bins": bins, "by_rank": by_rank, "original": {"success": o_rate, "n": o_n}}


def base_size_study(args, scenes: list[Scene], base: list[Experience]) -> dict[str, Any]:
    from service.scene.features import compute_features

    rng = np.random.default_rng(args.seed)
    order = [base[i] for i in rng.permutation(len(base))]
    rows: list[PlanRow] = []
    original, augment = _planners(args.overrides)
    for i, scene in enumerate(scenes):
        feats = compute_features(scene)
        rows.append(run_plan(original, scene, args.budget, args.seed, "base-size", args.split, "original",
                             _context(args.model, [], feats)))
        for size in args.sizes:
            subset = _usable(order[:size], scene, args.leave_one_out)
            rows.append(run_plan(augment, scene, args.budget, args.seed, "base-size", args.split, f"size{size}",
                                 _context(args.model, subset, feats)))
        _progress(i, len(scenes), rows)
    return {"rows": rows, "table": base_size_table(rows, args.sizes)}


def base_size_table(rows: Sequence[PlanRow], sizes: Sequence[int]) -> dict[str, Any]:
    table = []
    for size in sizes:
        sel = [r for r in rows if r.setting == f"size{size}"]
        rate, n = _rate(sel)
        sims = [r.similarity for r in sel if r.similarity is not None]
        table.append({"size": size, "n": n, "success": rate,
                      "similarity_median": float(np.median(sims)) if sims else None})
    o_rate, o_n = _rate(r for r in rows if r.planner == "original")
    return {"sizes": table, "original": {"success": o_rate, "n": o_n}}


def read_rows(path: Path) -> list[PlanRow]:
    """The rows of a study's CSV (as `write_rows` wrote them)."""
    def conv(name: str, v: str):
        typ = PlanRow.__dataclass_fields__[name].type
        if v == "" and "None" in str(typ):
            return None
        if "bool" in str(typ):
            return v == "True"
        if "int" in str(typ):
            return int(v)
        if "float" in str(typ):
            return float(v)
        return v
    with path.open(newline="") as f:
        return [PlanRow(**{k: conv(k, v) for k, v in row.items()}) for row in csv.DictReader(f)]


def _progress(i: int, n: int, rows: list[PlanRow]) -> None:
    if (i + 1) % 10 == 0 or i + 1 == n:
        print(f"  {i + 1}/{n} scenes, {len(rows)} plans", flush=True)


def plot(study: str, result: dict[str, Any], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = result["table"]
    fig, ax = plt.subplots(figsize=(5.5, 3.8), dpi=120)
    if study == "similarity":
        bins = [b for b in t["bins"] if b["n"] > 0]
        x = [b["similarity_mean"] for b in bins]
        ax.plot(x, [100 * b["augment_success"] for b in bins], "o-", label="augment")
        for xi, b in zip(x, bins):
            ax.annotate(f"n={b['n']}", (xi, 100 * b["augment_success"]), textcoords="offset points",
                        xytext=(0, 6), ha="center", fontsize=7)
        ax.plot(x, [100 * (b["original_success_same_scenes"] or 0.0) for b in bins], "s:", color="gray",
                label="original (same scenes)")
        ax.axhline(100 * t["original"]["success"], ls="--", color="k", lw=0.8, label="original (all scenes)")
        ax.set_xlabel("similarity of the experience used")
    else:
        sizes = t["sizes"]
        ax.plot([s["size"] for s in sizes], [100 * s["success"] for s in sizes], "o-", label="augment")
        ax.axhline(100 * t["original"]["success"], ls="--", color="k", lw=0.8, label="original")
        ax.set_xlabel("experience base size")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("study", choices=("similarity", "base-size"))
    ap.add_argument("--split", default="test-complex")
    ap.add_argument("--scenes-root", default="data/scenes")
    ap.add_argument("--limit", type=int, default=None, help="first N scenes of the split")
    ap.add_argument("--model", default="models/actor.pt")
    ap.add_argument("--base", default="models/experiences.json")
    ap.add_argument("--budget", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ranks", type=lambda s: tuple(int(x) for x in s.split(",")), default=RANKS)
    ap.add_argument("--sizes", type=lambda s: tuple(int(x) for x in s.split(",")), default=SIZES)
    ap.add_argument("--leave-one-out", action="store_true")
    ap.add_argument("--tau", type=float, default=None)
    ap.add_argument("--epsilon", type=int, default=None)
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--from-csv", action="store_true",
                    help="recompute the table and plot from the study's existing CSV instead of planning")
    args = ap.parse_args(argv)
    args.overrides = {k: v for k, v in (("tau", args.tau), ("epsilon", args.epsilon)) if v is not None}
    stem = Path(args.out) / f"{args.study.replace('-', '_')}_{args.split}"
    if args.from_csv:
        rows = read_rows(stem.with_suffix(".csv"))
        table = (similarity_table(rows, args.ranks) if args.study == "similarity"
                 else base_size_table(rows, args.sizes))
        result = {"rows": rows, "table": table}
        old = json.loads(stem.with_suffix(".json").read_text()) if stem.with_suffix(".json").exists() else {}
        settings = old.get("settings", {})
        n_scenes = len({r.scene_id for r in rows})
    else:
        scenes = [load_scene(str(p)) for p in scene_paths(args.split, args.limit, args.scenes_root)]
        base = load_base(args.base)
        t0 = time.time()
        print(f"{args.study}: {len(scenes)} scenes of {args.split}, base of {len(base)}", flush=True)
        result = (similarity_study if args.study == "similarity" else base_size_study)(args, scenes, base)
        write_rows(result["rows"], stem.with_suffix(".csv"))
        settings = {k: v for k, v in vars(args).items() if k not in ("overrides",)}
        settings.update(overrides=args.overrides, base_size=len(base), seconds=round(time.time() - t0, 1))
        n_scenes = len(scenes)
    settings["n_scenes"] = n_scenes
    stem.with_suffix(".json").write_text(json.dumps({"settings": settings, "table": result["table"]}, indent=2,
                                                    default=str) + "\n")
    title = (f"{'Success vs similarity (Fig. 5b)' if args.study == 'similarity' else 'Success vs base size'}"
             f" - {args.split}, {n_scenes} scenes, {args.budget:g} s")
    plot(args.study, result, stem.with_suffix(".png"), title)
    print(json.dumps(result["table"], indent=1, default=str))
    print(f"wrote {stem}.csv/.json/.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
