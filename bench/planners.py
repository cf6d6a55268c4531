"""Benchmark planners on a dataset split, every plan judged by the contract's checker (paper §4.1).

    python -m bench.planners --split test-complex --planners original,augment,ompl:aorrtc --budget 2 \\
        [--scenes DIR] [--out DIR] [--seed 0] [--workers 2] [--margin 0.001] [--limit N] [--summary-only]

Same conditions for every planner of a run:

- every planner plans through `service.planning.context.run_plan` with a `PlanContext` over one
  `WorldProvider` per worker process, built from `WorldConfig(margin=--margin)`: the same collision margin
  (default `PLANNING`'s 1 mm) and the same goal region (the checker's cutting-pose set) for all, the same
  factory, IK and caching as the service's workers (so the service plans what this measured); the augment
  agent retrieves from `--base` (default the shipped `models/experiences.json`, the base the service seeds);
  with `--leave-one-out` a scene's own experiences (built from that very scene) are left out of its base,
  which is how a base's own split can tune a planner that retrieves;
- the harness enforces the budget: a plan that comes back later than budget + 50 ms (`LATE_S`, wall clock
  measured here around the call) counts as `timeout` whatever it claims; reported times are this wall time;
- every planner runs on every scene in one process pool, tasks ordered scene by scene (each scene's
  planners back to back), so every row of a table saw the same machine load (recorded per plan) and worker
  count; compare rows of one run only.

Each plan is judged with `service.sim.checker.check_plan` from its `joint_path` alone; the planner's own
success flag is recorded but never counted. Output, under --out (default `runs/bench/planners/<split>/`,
`--split` defaults to the --scenes folder's name):

- `results.jsonl`: one record per (scene, planner): scene id, planner, seed, budget, margin, workers, the
  full contract plan result (joint_path included), the checker's verdict, the harness's wall time and
  whether it was late, the straight-line distance from the start tool position to k, the 1-minute load
  average when the plan finished. An interrupted run resumes: pairs already in the file are skipped (a
  truncated last line is dropped); a file made with another budget, seed or margin is refused.
- `summary.csv`, `summary.md`, `summary.png`: per planner the checker-judged success rate (late plans are
  failures) with a 95% Wilson interval; median and IQR of path length on successes; median and p95 wall
  time over all attempts; and the ratio of the median path length to the median straight-line distance
  (start tool position to k) over the same successful scenes.

A planner is named by its registry name, optionally with constructor options in brackets, so that variants run in
the same command (an ablation): `--planners 'original[restarts=0],original'` (values read as JSON, else as strings;
a result's `planner` is the whole spec). One option is the harness's, not the planner's: `model=PATH` gives that
planner's context another actor than `--model`, so that two actors are compared in one command, under one load
(`--planners 'augment,augment[model=models/actor-v2-pool.pt]'`); each record keeps the actor it ran with.

Quantiles are NumPy's default (linear interpolation between order statistics).
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from service.threads import single_thread_env

DEFAULT_PLANNERS = ("ompl:rrtconnect", "ompl:rrtstar", "ompl:bitstar", "ompl:aorrtc")
Z95 = 1.959963984540054
RESULTS = "results.jsonl"
LATE_S = 0.05
"""A plan back later than budget + LATE_S (harness wall clock) is a timeout."""


def succeeded(rec: dict) -> bool:
    """A record's verdict: the checker accepted the joint path and the plan was back within the budget."""
    return (rec.get("check") or {}).get("success") is True and not rec.get("late")


def wall_time(rec: dict) -> float | None:
    """The harness's wall time around the plan call (older records: the planner's planning_time_s)."""
    if rec.get("plan_wall_s") is not None:
        return float(rec["plan_wall_s"])
    return float(rec["plan"]["planning_time_s"]) if rec.get("plan") else None


# -- statistics (pure) ---------------------------------------------------------------------------
def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion; (0, 1) when n == 0."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    center = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n))
    return max(0.0, center - half), min(1.0, center + half)


def _q(values: list[float], q: float) -> float | None:
    return float(np.quantile(np.asarray(values, float), q)) if values else None


def read_records(jsonl_path: str | Path) -> list[dict]:
    """Records of a results file; a line that does not parse (an interrupted write) is skipped."""
    records = []
    with open(jsonl_path, encoding="utf-8") as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return records


def summarize_records(records: Iterable[dict]) -> list[dict]:
    """Per-planner summary rows (see module docstring): the four OMPL baselines first, then the others
    by name."""
    by_planner: dict[str, list[dict]] = {}
    for r in records:
        by_planner.setdefault(r["planner"], []).append(r)
    order = {name: i for i, name in enumerate(DEFAULT_PLANNERS)}
    rows = []
    for planner in sorted(by_planner, key=lambda name: (order.get(name, len(order)), name)):
        recs = by_planner[planner]
        n = len(recs)
        ok = [r for r in recs if succeeded(r)]
        ok_ids = {id(r) for r in ok}
        k = len(ok)
        lo, hi = wilson_interval(k, n)
        lengths = [float(r["check"]["path_length_m"]) for r in ok]
        straight = [float(r["start_distance_m"]) for r in ok if r.get("start_distance_m") is not None]
        times = [t for t in map(wall_time, recs) if t is not None]
        claimed = [r for r in recs if r.get("plan") and r["plan"].get("success")]
        failures = Counter()
        for r in recs:
            if id(r) in ok_ids:
                continue
            if r.get("error"):
                failures["error"] += 1
            elif r.get("late"):
                failures["timeout"] += 1
            elif r.get("plan") and r["plan"].get("failure"):
                failures[r["plan"]["failure"]] += 1
            else:  # the planner claimed success, the checker disagreed
                failures["rejected:" + str((r.get("check") or {}).get("failure"))] += 1
        med_len, med_straight = _q(lengths, 0.5), _q(straight, 0.5)
        q1, q3 = _q(lengths, 0.25), _q(lengths, 0.75)
        rows.append({
            "planner": planner,
            "n": n,
            "successes": k,
            "success_rate": k / n if n else 0.0,
            "success_ci_low": lo,
            "success_ci_high": hi,
            "claimed_successes": len(claimed),
            "claimed_but_rejected": sum(1 for r in claimed if id(r) not in ok_ids),
            "errors": failures.get("error", 0),
            "length_median_m": med_len,
            "length_q1_m": q1,
            "length_q3_m": q3,
            "length_iqr_m": (q3 - q1) if q1 is not None else None,
            "straight_median_m": med_straight,
            "length_ratio": (med_len / med_straight) if med_len is not None and med_straight else None,
            "time_median_s": _q(times, 0.5),
            "time_p95_s": _q(times, 0.95),
            "failures": dict(sorted(failures.items())),
        })
    return rows


def summarize(jsonl_path: str | Path) -> list[dict]:
    """Per-planner summary of a results file (pure: reads the file, writes nothing)."""
    return summarize_records(read_records(jsonl_path))


def _fmt(x: float | None, digits: int = 3) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def markdown_table(rows: list[dict]) -> str:
    """The summary as a GitHub markdown table."""
    out = ["| planner | n | success (95% CI) | path length m, median [IQR] | length / straight line "
           "| time s, median / p95 | failures |",
           "|---|---:|---|---|---:|---|---|"]
    for r in rows:
        ci = f"{100 * r['success_rate']:.0f}% [{100 * r['success_ci_low']:.0f}, {100 * r['success_ci_high']:.0f}]"
        length = ("—" if r["length_median_m"] is None else
                  f"{r['length_median_m']:.3f} [{r['length_q1_m']:.3f}, {r['length_q3_m']:.3f}]")
        times = f"{_fmt(r['time_median_s'], 2)} / {_fmt(r['time_p95_s'], 2)}"
        fails = ", ".join(f"{k} {v}" for k, v in r["failures"].items()) or "—"
        out.append(f"| {r['planner']} | {r['n']} | {ci} | {length} | {_fmt(r['length_ratio'], 2)} | {times} | {fails} |")
    return "\n".join(out)


CSV_FIELDS = ["planner", "n", "successes", "success_rate", "success_ci_low", "success_ci_high",
              "claimed_successes", "claimed_but_rejected", "errors", "length_median_m", "length_q1_m",
              "length_q3_m", "length_iqr_m", "straight_median_m", "length_ratio", "time_median_s",
              "time_p95_s", "failures"]


def write_csv(rows: list[dict], path: Path) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({**r, "failures": ";".join(f"{k}:{v}" for k, v in r["failures"].items())})


def plot(records: list[dict], rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["planner"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    x = np.arange(len(rows))
    rate = np.array([r["success_rate"] for r in rows])
    # Clipped at 0: at 0 % or 100 % the Wilson bound can sit a rounding error on the wrong side of the rate.
    err = np.clip(np.array([[r["success_rate"] - r["success_ci_low"] for r in rows],
                            [r["success_ci_high"] - r["success_rate"] for r in rows]]), 0.0, None)
    axes[0].bar(x, 100 * rate, yerr=100 * err, capsize=4, color="tab:blue", alpha=0.8)
    axes[0].set_ylim(0, 100)
    axes[0].set_ylabel("success rate, % (checker; 95% Wilson CI)")
    lengths, times = [], []
    for name in names:
        recs = [r for r in records if r["planner"] == name]
        lengths.append([r["check"]["path_length_m"] for r in recs if succeeded(r)])
        times.append([t for t in map(wall_time, recs) if t is not None])
    axes[1].boxplot([v if v else [np.nan] for v in lengths], whis=(5, 95), showfliers=False)
    axes[1].set_ylabel("tool path length on successes, m")
    axes[2].boxplot([v if v else [np.nan] for v in times], whis=(5, 95), showfliers=False)
    for i, r in enumerate(rows):
        if r["time_p95_s"] is not None:
            axes[2].plot(i + 1, r["time_p95_s"], "rv", ms=6, label="p95" if i == 0 else None)
    axes[2].set_ylabel("wall time, s (all attempts)")
    axes[2].legend(loc="upper left", fontsize=8)
    for ax, pos in zip(axes, (x, x + 1, x + 1)):
        ax.set_xticks(pos)
        ax.set_xticklabels(names, rotation=20, ha="right", fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# -- workers -------------------------------------------------------------------------------------
_worker: dict[str, Any] = {}
"""This worker process's WorldProvider, experience base, actor path, planners and each planner's actor path (set by
`_init_worker`)."""


def _context(scene_id: str | None = None, model: str | None = None):
    """A fresh context (one retrieval per plan) with the actor at `model` (default the worker's `--model`); with
    leave-one-out, over the base without `scene_id`'s own experiences (built once per scene and worker)."""
    from service.planning.context import ExperienceBase, PlanContext

    base = _worker["base"]
    if _worker["leave_one_out"] and scene_id is not None:
        if scene_id not in _worker["bases"]:
            _worker["bases"][scene_id] = ExperienceBase.from_experiences(
                base.load(i) for i, source in base.scene_of.items() if source != scene_id)
        base = _worker["bases"][scene_id]
    return PlanContext.local(model or _worker["model"], base, worlds=_worker["worlds"])


def parse_planners(text: str) -> list[str]:
    """`--planners` -> planner specs ("name" or "name[key=value,...]"); commas inside brackets do not split."""
    specs, depth, start = [], 0, 0
    for i, c in enumerate(text + ","):
        depth += (c == "[") - (c == "]")
        if c == "," and depth == 0:
            if text[start:i].strip():
                specs.append(text[start:i].strip())
            start = i + 1
    return specs


def planner_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """"original[restarts=0]" -> ("original", {"restarts": 0}); ValueError naming what is malformed."""
    name, bracket, rest = spec.partition("[")
    if not bracket:
        return spec, {}
    if not rest.endswith("]"):
        raise ValueError(f"planner {spec!r}: options must end with ']'")
    options: dict[str, Any] = {}
    for item in filter(None, (x.strip() for x in rest[:-1].split(","))):
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise ValueError(f"planner {spec!r}: option {item!r} is not key=value")
        try:
            options[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            options[key.strip()] = value.strip()
    return name.strip(), options


def planner_options(spec: str) -> tuple[str, dict[str, Any], str | None]:
    """`planner_spec(spec)` with the harness's own option taken out (`model`, module docstring) -> (name, the
    planner's options, the spec's `model` or None)."""
    name, options = planner_spec(spec)
    model = options.pop("model", None)
    return name, options, None if model is None else str(model)


def _init_worker(warm_scene: str, specs: list[str], margin: float, model: str, base: str | None,
                 leave_one_out: bool = False) -> None:
    """The worker's planning conditions (one WorldProvider over WorldConfig(margin)), planners, actor and base;
    each planner's `warm_up(scene, context)` (where it has one) pays per-process costs (robot loading, imports,
    the base's index) before the first timed plan."""
    from service.planning.context import ExperienceBase, WorldProvider
    from service.planning.planners import get_planner
    from service.scene.models import load_scene
    from dataclasses import replace

    from service.sim.world import PLANNING

    _worker["worlds"] = WorldProvider(replace(PLANNING, margin=margin))
    _worker["model"] = model
    _worker["base"] = ExperienceBase.from_file(base) if base else ExperienceBase.from_experiences([])
    _worker["leave_one_out"], _worker["bases"] = leave_one_out, {}
    _worker["planners"], _worker["models"] = {}, {}
    scene = load_scene(warm_scene)
    for spec in specs:
        name, options, spec_model = planner_options(spec)
        _worker["models"][spec] = spec_model or model
        planner = _worker["planners"][spec] = get_planner(name, **options)
        warm = getattr(planner, "warm_up", None)
        if callable(warm):
            warm(scene, _context(model=_worker["models"][spec]))


def run_one(scene_path: str, planner_name: str, budget_s: float, seed: int) -> dict:
    """Plan one scene with one planner and judge it; never raises (errors are recorded)."""
    import traceback

    from service.agent.extension import forget_choices
    from service.planning.context import run_plan
    from service.scene.models import load_scene
    from service.sim.checker import check_plan

    t0 = time.perf_counter()
    scene = load_scene(scene_path)
    rec: dict[str, Any] = {"scene_id": scene.id, "scene_file": os.path.basename(scene_path),
                           "planner": planner_name, "seed": seed, "budget_s": budget_s,
                           "margin_m": _worker["worlds"].config.margin, "plan": None, "check": None, "error": None}
    try:
        rec["model"] = _worker["models"][planner_name]
        context = _context(scene.id, rec["model"])
        world = context.world(scene)
        rec["start_distance_m"] = float(np.linalg.norm(world.fk(np.asarray(scene.start_joints)).position - scene.k))
        forget_choices()  # every plan pays for its own approach choice, whichever planner made one before
        t_plan = time.perf_counter()
        result = run_plan(_worker["planners"][planner_name], scene, budget_s=budget_s, seed=seed, context=context)
        rec["plan_wall_s"] = time.perf_counter() - t_plan
        rec["late"] = rec["plan_wall_s"] > budget_s + LATE_S
        rec["plan"] = result.model_dump(mode="json")
        t_check = time.perf_counter()
        rec["check"] = check_plan(scene, result.joint_path).to_dict()
        rec["check_time_s"] = time.perf_counter() - t_check
    except Exception:  # noqa: BLE001 (a benchmark records and goes on)
        rec["error"] = traceback.format_exc(limit=8)
        rec["check"] = {"success": False, "failure": "error", "message": "planner raised",
                        "path_length_m": 0.0}
    rec["wall_s"] = time.perf_counter() - t0
    rec["loadavg_1m"] = os.getloadavg()[0]
    return rec


# -- driver --------------------------------------------------------------------------------------
def _load_done(path: Path, budget_s: float, seed: int, margin: float) -> set[tuple[str, str]]:
    """(scene_id, planner) pairs already in `path`; drops an unparsable (interrupted) line; refuses a
    file made with another budget, seed or margin."""
    if not path.exists():
        return set()
    lines = path.read_text(encoding="utf-8").splitlines()
    good, done = [], set()
    for line in lines:
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            continue
        if (float(r["budget_s"]) != float(budget_s) or int(r["seed"]) != int(seed)
                or r.get("margin_m") is None or float(r["margin_m"]) != float(margin)):
            raise SystemExit(f"{path} holds results for budget {r['budget_s']} s / seed {r['seed']} / margin "
                             f"{r.get('margin_m')} m, not {budget_s} s / {seed} / {margin} m: use another --out")
        good.append(line)
        done.add((r["scene_id"], r["planner"]))
    if len(good) != len(lines):
        path.write_text("".join(g + "\n" for g in good), encoding="utf-8")
    return done


def write_summary(out: Path, title: str) -> list[dict]:
    records = read_records(out / RESULTS)
    rows = summarize_records(records)
    write_csv(rows, out / "summary.csv")
    (out / "summary.md").write_text(markdown_table(rows) + "\n", encoding="utf-8")
    if rows:
        plot(records, rows, out / "summary.png", title)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", help="dataset split, e.g. test-simple or test-complex (with --scenes: a label, "
                                    "default the folder's name)")
    ap.add_argument("--planners", default=",".join(DEFAULT_PLANNERS),
                    help="comma-separated registry names, each optionally with options: 'original[restarts=0]'")
    ap.add_argument("--budget", type=float, default=2.0, help="planning budget per plan, s (default 2)")
    ap.add_argument("--scenes", type=Path, help="scene directory (default data/scenes/<split>)")
    ap.add_argument("--out", type=Path, help="output directory (default runs/bench/planners/<split>)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--margin", type=float, default=None, help="collision margin of every planner, m "
                                                               "(default: the service's, PLANNING.margin)")
    ap.add_argument("--model", default="models/actor.pt", help="actor of the RL planners")
    ap.add_argument("--base", default="models/experiences.json",
                    help="experience base file of the augment agent ('' for none)")
    ap.add_argument("--leave-one-out", action="store_true",
                    help="plan each scene without the base's experiences built from it (tuning on a base's split)")
    ap.add_argument("--limit", type=int, help="only the first N scenes (sorted by file name)")
    ap.add_argument("--summary-only", action="store_true", help="summarize the existing results only")
    args = ap.parse_args(argv)
    if args.split is None and args.scenes is None:
        ap.error("give --split or --scenes")
    if args.split is None:
        args.split = args.scenes.resolve().name
    if args.margin is None:
        from service.sim.world import PLANNING

        args.margin = PLANNING.margin

    scenes_dir = args.scenes or Path("data/scenes") / args.split
    out = args.out or Path("runs/bench/planners") / args.split
    out.mkdir(parents=True, exist_ok=True)
    planners = parse_planners(args.planners)
    title = f"{args.split}: budget {args.budget:g} s, seed {args.seed}, margin {1000 * args.margin:g} mm"

    if not args.summary_only:
        from service.planning.planners import get_planner, planner_names

        try:
            parsed = [planner_options(p) for p in planners]
        except ValueError as exc:
            ap.error(str(exc))
        unknown = [name for name, _, _ in parsed if name not in planner_names()]
        if unknown:
            ap.error(f"unknown planners {unknown}; known: {planner_names()}")
        for spec, (name, options, model) in zip(planners, parsed):
            if model is not None and not Path(model).is_file():
                ap.error(f"planner {spec!r}: model {model!r} is not a file")
            if options:
                try:  # a misspelt or invalid option fails here, not in every worker
                    get_planner(name, **options)
                except (TypeError, ValueError) as exc:
                    ap.error(f"planner {spec!r}: {exc}")
        scene_files = sorted(scenes_dir.glob("*.json"))
        if args.limit is not None:
            scene_files = scene_files[: args.limit]
        if not scene_files:
            ap.error(f"no scenes in {scenes_dir}")
        from service.scene.models import load_scene

        ids = {f: load_scene(str(f)).id for f in scene_files}
        done = _load_done(out / RESULTS, args.budget, args.seed, args.margin)
        # Scene by scene, each scene's planners back to back: every planner sees the same machine load.
        tasks = [(str(f), p) for f in scene_files for p in planners if (ids[f], p) not in done]
        total = len(scene_files) * len(planners)
        print(f"{args.split}: {len(scene_files)} scenes x {len(planners)} planners = {total} plans; "
              f"{total - len(tasks)} already in {out / RESULTS}, {len(tasks)} to run on {args.workers} workers",
              file=sys.stderr, flush=True)
        if tasks:
            t_start = time.perf_counter()
            ctx = get_context("spawn")
            try:
                with single_thread_env(), \
                        ProcessPoolExecutor(max_workers=args.workers, mp_context=ctx, initializer=_init_worker,
                                            initargs=(str(scene_files[0]), planners, args.margin, args.model,
                                                      args.base or None, args.leave_one_out)) as pool, \
                        open(out / RESULTS, "a", encoding="utf-8") as sink:
                    futures = {pool.submit(run_one, f, p, args.budget, args.seed): (f, p) for f, p in tasks}
                    for i, fut in enumerate(as_completed(futures), 1):
                        rec = fut.result()
                        rec["split"] = args.split
                        rec["workers"] = args.workers
                        rec["leave_one_out"] = args.leave_one_out
                        sink.write(json.dumps(rec) + "\n")
                        sink.flush()
                        elapsed = time.perf_counter() - t_start
                        eta = elapsed / i * (len(tasks) - i)
                        chk = rec["check"]
                        verdict = (f"ok {chk['path_length_m']:.3f} m" if succeeded(rec) else
                                   "FAIL timeout (late)" if rec.get("late") else
                                   f"FAIL {(rec['plan'] or {}).get('failure') or chk.get('failure')}")
                        t_plan = rec.get("plan_wall_s") or float("nan")
                        print(f"[{total - len(tasks) + i}/{total}] {rec['scene_id']} {rec['planner']}: {verdict}, "
                              f"{t_plan:.2f} s (load {rec['loadavg_1m']:.1f}; eta {eta / 60:.1f} min)",
                              file=sys.stderr, flush=True)
            except BrokenProcessPool:
                print("a worker died; rerun the same command to resume", file=sys.stderr)
                write_summary(out, title)
                return 1
    if not (out / RESULTS).exists():
        print(f"no results in {out}", file=sys.stderr)
        return 1
    rows = write_summary(out, title)
    print(f"\n{title}  ({out / RESULTS})\n")
    print(markdown_table(rows))
    print(f"\nwrote {out / 'summary.csv'}, {out / 'summary.md'}, {out / 'summary.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
