"""`pickbrain scenes ...`: the procedural dataset.

- `pickbrain scenes generate [--seed 0] [--out data/scenes-v2] [--workers 1] [--split NAME ...] [--limit N]
  [--count N]`: write the paper's split (300 train / 100 experience / 100 test-simple / 100 test-complex) and its
  manifest, with progress lines and a rejections report (`--limit`: the first N scenes of each split; `--count`:
  N scenes per split instead of the paper's, the first ones unchanged).
- `pickbrain scenes crops [--seed 5] [--count 40] [--out data/scenes-crops] [--workers 1]`: write the other-crops
  probe set (`service.dataset.crops`: kiwi pergola, table-top strawberry, apple spindle, sweet pepper, fruit beside
  the robot; `count` simple and `count` complex scenes) and its manifest.
- `pickbrain scenes features SCENE [--no-grid]`: the scene's features (p_obs, M_grid, d_ave, Hu
  moments, branch directions, complexity rule) as JSON.
- `pickbrain scenes stats [--dir data/scenes-v2]`: markdown tables of per-split feature statistics, the
  agreement between each split's generator regime and the complexity rule, and the scene geometry
  (layout shares, branch and peduncle angles, k's range, the approach angle of the verified cutting
  configuration, the witness path's solver).
"""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

DEFAULT_OUT = "data/scenes-v2"
CROPS_OUT, CROPS_SEED, CROPS_COUNT = "data/scenes-crops", 5, 40
"""The checked-in other-crops test set and the command that made it."""


def _generate(args) -> int:
    from service.dataset.generator import SPLITS, generate_split

    splits = args.split or None
    if splits:
        unknown = [s for s in splits if s not in SPLITS]
        if unknown:
            print(f"pickbrain scenes: unknown split(s) {unknown}; known: {list(SPLITS)}", file=sys.stderr)
            return 2
    if args.count is not None and args.count < 1:
        print(f"pickbrain scenes: --count must be >= 1, got {args.count}", file=sys.stderr)
        return 2
    if args.count is not None and Path(args.out).resolve() == Path(DEFAULT_OUT).resolve():
        print(f"pickbrain scenes: --count would rewrite the checked-in split in {DEFAULT_OUT}; give --out",
              file=sys.stderr)
        return 2
    t0 = time.monotonic()

    def progress(line: str) -> None:
        print(f"{time.monotonic() - t0:7.1f}s {line}", flush=True)

    manifest = generate_split(args.seed, args.out, workers=args.workers, splits=splits, progress=progress,
                              limit=args.limit, count=args.count)
    wall = time.monotonic() - t0
    print(f"wrote {manifest['total']} scenes to {args.out} in {wall:.1f} s (seed {args.seed})")
    print("rejections (whole-scene regenerations):")
    for name, st in manifest["splits"].items():
        kinds = ", ".join(f"{k} {n}" for k, n in st["rejections"].items()) or "none"
        print(f"  {name:13s} {st['regime']:8s} {st['count']:4d} scenes  {st['rejected']:4d} rejected "
              f"(max {st['max_rejected_per_scene']} for one scene; {kinds})  mean {st['mean_obstacles']} obstacles")
    print(f"  total {manifest['rejected']} rejected")
    return 0


def _crops(args) -> int:
    from service.dataset.crops import generate_crops

    if args.count < 1:
        print(f"pickbrain scenes: --count must be >= 1, got {args.count}", file=sys.stderr)
        return 2
    if (args.seed, args.count) != (CROPS_SEED, CROPS_COUNT) and Path(args.out).resolve() == Path(CROPS_OUT).resolve():
        print(f"pickbrain scenes: another --seed or --count would rewrite the checked-in test set in {CROPS_OUT}; "
              "give --out", file=sys.stderr)
        return 2
    t0 = time.monotonic()

    def progress(line: str) -> None:
        print(f"{time.monotonic() - t0:7.1f}s {line}", flush=True)

    manifest = generate_crops(args.seed, args.out, args.count, workers=args.workers, progress=progress)
    print(f"wrote {2 * args.count} scenes to {args.out} in {time.monotonic() - t0:.1f} s (seed {args.seed})")
    for regime, st in manifest["regimes"].items():
        kinds = ", ".join(f"{k} {n}" for k, n in sorted(st["rejections"].items())) or "none"
        print(f"  {regime:8s} {st['count']:4d} scenes, rejections: {kinds}")
    return 0


def _features(args) -> int:
    from service.scene.features import compute_features
    from service.scene.models import load_scene

    try:
        scene = load_scene(args.scene)
    except OSError as e:
        print(f"pickbrain scenes: {args.scene}: cannot read ({e.strerror})", file=sys.stderr)
        return 2
    except ValueError as e:
        print(f"pickbrain scenes: {args.scene}: not a scene: {e}", file=sys.stderr)
        return 2
    out = {"scene_id": scene.id, **compute_features(scene).to_dict(grid=not args.no_grid)}
    print(json.dumps(out))
    return 0


def _angle_deg(u, v) -> float:
    import numpy as np

    return math.degrees(math.acos(float(np.clip(np.dot(u, v), -1.0, 1.0))))


def scene_geometry(scene) -> dict:
    """What the geometry tables report of one scene: layout, b2's elevation above the horizontal, the
    peduncle's angle from gravity and its lean's azimuth relative to the direction to the robot, k's
    horizontal distance / azimuth / height, the approach-circle quadrants with clutter near k, and, where
    the scene carries a verified cutting configuration, its approach angles (`approach_angles_deg`), the
    approach's elevation and the witness path's solver."""
    import numpy as np

    from service.dataset.generator import approach_angles_deg, sector_coverage
    from service.sim.world import World

    k, v_b1, v_b2 = scene.k, scene.v_b1, scene.v_b2
    to_robot = np.array([-k[0], -k[1], 0.0]) / math.hypot(k[0], k[1])
    gen = getattr(scene, "generator", None) or {}
    lean = np.array([v_b1[0], v_b1[1], 0.0])
    row = {
        "layout": gen.get("layout", "-"),
        "main_elevation": 90.0 - _angle_deg(np.abs(v_b2), [0.0, 0.0, 1.0]),
        "peduncle_tilt": _angle_deg(v_b1, [0.0, 0.0, -1.0]),
        "peduncle_azimuth": (_angle_deg(lean / np.linalg.norm(lean), to_robot) if np.linalg.norm(lean) > 1e-6
                             else math.nan),
        "k_rho": math.hypot(k[0], k[1]), "k_azimuth": math.degrees(math.atan2(k[1], k[0])), "k_z": float(k[2]),
        "sectors": sector_coverage([ob.model_dump() for ob in scene.obstacles], k, v_b1),
        "approach_3d": math.nan, "approach_azimuth": math.nan, "approach_elevation": math.nan,
        "solver": (gen.get("solver") or {}).get("method", "-"),
        "rejected": gen.get("rejected", math.nan),
    }
    if "cutting_joints" in gen:
        with World(scene) as world:
            z = world.fk(np.asarray(gen["cutting_joints"], float)).z
        row["approach_3d"], row["approach_azimuth"] = approach_angles_deg(k, z)
        row["approach_elevation"] = math.degrees(math.asin(float(np.clip(-z[2], -1.0, 1.0))))
    return row


def scene_records(directory: str | Path) -> list[dict]:
    """One record per scene under `directory/<split>/`, splits in the paper's order then by name: split,
    regime (the generator's, else the split's), features (p_obs, d_ave, the rule), obstacle count and
    `scene_geometry`."""
    from service.dataset.generator import SPLITS
    from service.scene.features import compute_features
    from service.scene.models import load_scene

    root = Path(directory)
    names = [s for s in SPLITS if (root / s).is_dir()]
    names += sorted(p.name for p in root.iterdir() if p.is_dir() and p.name not in SPLITS) if root.is_dir() else []
    records = []
    for name in names:
        for f in sorted((root / name).glob("*.json")):
            scene = load_scene(str(f))
            feat = compute_features(scene)
            gen = getattr(scene, "generator", None) or {}
            records.append({"split": name,
                            "regime": gen.get("regime") or (SPLITS[name][0].value if name in SPLITS else None),
                            "p_obs": feat.p_obs, "d_ave": feat.d_ave, "rule": bool(feat.is_complex),
                            "obstacles": len(scene.obstacles), **scene_geometry(scene)})
    return records


def _groups(records: list[dict], key) -> dict:
    out: dict = {}
    for r in records:
        out.setdefault(key(r), []).append(r)
    return out


def split_statistics(records: list[dict]) -> list[dict]:
    """Per-split feature statistics of `scene_records`."""
    import numpy as np

    rows = []
    for name, rs in _groups(records, lambda r: r["split"]).items():
        p, d, n, rule = (np.asarray([r[key] for r in rs]) for key in ("p_obs", "d_ave", "obstacles", "rule"))
        regimes = [r["regime"] for r in rs]
        finite = d[np.isfinite(d)]
        labelled = [x for x in regimes if x is not None]
        agree = (sum((x == "complex") == bool(c) for x, c in zip(regimes, rule) if x is not None) / len(labelled)
                 if labelled else math.nan)
        rows.append({
            "split": name, "scenes": len(rs), "regime": labelled[0] if labelled and len(set(labelled)) == 1 else "mixed",
            "p_obs_mean": float(p.mean()), "p_obs_sd": float(p.std()), "p_obs_min": float(p.min()), "p_obs_max": float(p.max()),
            "d_ave_median": float(np.median(finite)) if len(finite) else math.inf,
            "d_ave_min": float(finite.min()) if len(finite) else math.inf,
            "d_ave_max": float(finite.max()) if len(finite) else math.inf,
            "d_ave_inf": int((~np.isfinite(d)).sum()),
            "obstacles_mean": float(n.mean()), "obstacles_min": int(n.min()), "obstacles_max": int(n.max()),
            "rule_complex": float(rule.mean()), "agreement": agree, "agree_count": round(agree * len(labelled)) if labelled else 0,
        })
    return rows


def stats_markdown(rows: list[dict]) -> str:
    from service.scene.features import GAMMA_THRESHOLD, M_GRID, P_THRESHOLD, R0, R_CUBE

    def f(x, nd=1):
        return "inf" if math.isinf(x) else f"{x:.{nd}f}"

    lines = [
        f"Features: cube r = {R_CUBE} m, {M_GRID} x {M_GRID} rays, r0 = {R0} m; rule p_obs > {P_THRESHOLD} "
        f"and d_ave < {GAMMA_THRESHOLD} cells.",
        "",
        "| split | regime | scenes | p_obs mean ± sd [min, max] | d_ave median [min, max] (cells) | d_ave = inf | obstacles mean [min, max] | rule: complex | agreement with regime |",
        "|---|---|---:|---|---|---:|---|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['split']} | {r['regime']} | {r['scenes']} | {r['p_obs_mean']:.3f} ± {r['p_obs_sd']:.3f} "
            f"[{r['p_obs_min']:.3f}, {r['p_obs_max']:.3f}] | {f(r['d_ave_median'])} [{f(r['d_ave_min'])}, "
            f"{f(r['d_ave_max'])}] | {r['d_ave_inf']} | {r['obstacles_mean']:.1f} [{r['obstacles_min']}, "
            f"{r['obstacles_max']}] | {100 * r['rule_complex']:.1f} % | {100 * r['agreement']:.1f} % |")
    total = sum(r["scenes"] for r in rows)
    agree = sum(r["agree_count"] for r in rows)
    if total:
        lines += ["", f"Overall agreement between generator regime and complexity rule: {agree}/{total} "
                      f"({100 * agree / total:.1f} %)."]
    return "\n".join(lines)


def _finite(rs: list[dict], key: str):
    import numpy as np

    v = np.asarray([r[key] for r in rs], float)
    return v[np.isfinite(v)]


def _range(v, nd: int = 0) -> str:
    import numpy as np

    return f"{np.min(v):.{nd}f} to {np.max(v):.{nd}f}" if len(v) else "-"


def _median_tail(v, nd: int = 0) -> str:
    import numpy as np

    return f"{np.median(v):.{nd}f} [p90 {np.percentile(v, 90):.{nd}f}, max {np.max(v):.{nd}f}]" if len(v) else "-"


def _shares(values: list[str]) -> str:
    return ", ".join(f"{v} {100 * values.count(v) / len(values):.0f} %" for v in sorted(set(values)))


GEOMETRY_LEGEND = (
    "Angles in degrees. b2 elevation: 0 = horizontal, 90 = vertical. Peduncle tilt: from gravity; its azimuth: "
    "of its lean, from the horizontal direction to the robot (0 = toward, 90 = across, 180 = away). Approach: of "
    "the verified cutting configuration, the direction the tool comes from (-z_tool) against the horizontal "
    "direction from k to the robot, in 3-D and seen from above; its elevation: of -z_tool above the horizontal "
    "(90 = the tool comes from straight above). Sectors: of the 4 quadrants of the approach circle around v_b1, "
    "those with an obstacle within 6 cm of k.")


def geometry_markdown(records: list[dict]) -> str:
    """Per-split geometry table of `scene_records`."""
    import numpy as np

    lines = [
        GEOMETRY_LEGEND, "",
        "| split | scenes | layouts | b2 elevation | peduncle tilt | peduncle azimuth median [range] | k: distance (m) / azimuth / height (m) | approach 3-D median [p90, max] | approach from above median [p90, max] | approach elevation median [range] | within 30 deg (3-D) | sectors mean | witness: solver |",
        "|---|---:|---|---|---|---|---|---|---|---|---:|---:|---|",
    ]
    for name, rs in _groups(records, lambda r: r["split"]).items():
        ap, az, el = _finite(rs, "approach_3d"), _finite(rs, "peduncle_azimuth"), _finite(rs, "approach_elevation")
        approach = (f"{_median_tail(ap)} | {_median_tail(_finite(rs, 'approach_azimuth'))} | "
                    f"{np.median(el):.0f} [{_range(el)}] | {100 * np.mean(ap <= 30):.0f} %") if len(ap) else "- | - | - | -"
        lines.append(
            f"| {name} | {len(rs)} | {_shares([r['layout'] for r in rs])} | {_range(_finite(rs, 'main_elevation'))} | "
            f"{_range(_finite(rs, 'peduncle_tilt'))} | {np.median(az):.0f} [{_range(az)}] | "
            f"{_range(_finite(rs, 'k_rho'), 2)} / {_range(_finite(rs, 'k_azimuth'))} / {_range(_finite(rs, 'k_z'), 2)} | "
            f"{approach} | {np.mean(_finite(rs, 'sectors')):.1f} | {_shares([r['solver'] for r in rs])} |")
    return "\n".join(lines)


def layout_markdown(records: list[dict]) -> str:
    """Per regime and layout (all splits together) table of `scene_records`."""
    import numpy as np

    lines = [
        "| regime | layout | scenes | obstacles mean [min, max] | p_obs mean [min, max] | d_ave median (cells) | rule agrees | b2 elevation median [range] | approach 3-D median [p90] | rejections per scene mean [max] |",
        "|---|---|---:|---|---|---:|---:|---|---|---|",
    ]
    groups = _groups(records, lambda r: (r["regime"] or "-", r["layout"]))
    for (regime, layout), rs in sorted(groups.items()):
        n, p, d = _finite(rs, "obstacles"), _finite(rs, "p_obs"), _finite(rs, "d_ave")
        agree = np.mean([(r["regime"] == "complex") == r["rule"] for r in rs])
        ap, rej, el = _finite(rs, "approach_3d"), _finite(rs, "rejected"), _finite(rs, "main_elevation")
        lines.append(
            f"| {regime} | {layout} | {len(rs)} | {np.mean(n):.1f} [{_range(n)}] | {np.mean(p):.3f} [{_range(p, 3)}] | "
            f"{np.median(d):.1f} | {100 * agree:.0f} % | {np.median(el):.0f} [{_range(el)}] | "
            + (f"{np.median(ap):.0f} [{np.percentile(ap, 90):.0f}]" if len(ap) else "-") + " | "
            + (f"{np.mean(rej):.1f} [{np.max(rej):.0f}]" if len(rej) else "-") + " |")
    return "\n".join(lines)


def _stats(args) -> int:
    root = Path(args.dir)
    if not root.is_dir():
        print(f"pickbrain scenes: {root}: no such directory", file=sys.stderr)
        return 2
    records = scene_records(root)
    if not records:
        print(f"pickbrain scenes: no scenes under {root}", file=sys.stderr)
        return 1
    print(stats_markdown(split_statistics(records)))
    print()
    print(geometry_markdown(records))
    print()
    print(layout_markdown(records))
    return 0


def register(sub) -> None:
    p = sub.add_parser("scenes", help="generate the procedural scene split, print features and statistics")
    ss = p.add_subparsers(dest="scenes_command", required=True)

    g = ss.add_parser("generate", help="write the paper's split (400 simple + 200 complex scenes)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--out", default=DEFAULT_OUT)
    g.add_argument("--workers", type=int, default=1)
    g.add_argument("--split", action="append", help="only this split (repeatable); default all four")
    g.add_argument("--limit", type=int, help="only the first N scenes of each split")
    g.add_argument("--count", type=int, help="N scenes per split instead of the paper's (the first ones unchanged)")
    g.set_defaults(func=_generate)

    c = ss.add_parser("crops", help="write the other-crops probe set (service.dataset.crops)")
    c.add_argument("--seed", type=int, default=CROPS_SEED)
    c.add_argument("--out", default=CROPS_OUT)
    c.add_argument("--count", type=int, default=CROPS_COUNT, help="scenes per regime (layout i mod 5)")
    c.add_argument("--workers", type=int, default=1)
    c.set_defaults(func=_crops)

    f = ss.add_parser("features", help="print a scene's features as JSON")
    f.add_argument("scene")
    f.add_argument("--no-grid", action="store_true", help="leave M_grid out")
    f.set_defaults(func=_features)

    s = ss.add_parser("stats", help="markdown table of per-split feature statistics")
    s.add_argument("--dir", default="data/scenes-v2")
    s.set_defaults(func=_stats)
