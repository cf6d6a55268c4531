"""Per-call cost of the simulator primitives on this machine.

    python -m bench.sim [--n 500]

Prints a table and writes runs/bench/sim.json.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from service.scene.models import load_scene
from service.sim.world import World

FIXTURE = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "orchard-0042.json"


def _time(fn, args_list) -> float:
    t = time.perf_counter()
    for a in args_list:
        fn(*a)
    return (time.perf_counter() - t) / len(args_list)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=500)
    ap.add_argument("--scene", default=str(FIXTURE))
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    with World(load_scene(args.scene)) as w:
        rest = np.asarray(w.spec.rest)
        qs = np.clip(rest + rng.normal(0, 0.4, (args.n, 7)), w.spec.lower_array, w.spec.upper_array)
        poses = [w.fk(q) for q in qs]
        steps = qs + rng.normal(0, 0.05, qs.shape)
        rows = {
            "fk": _time(w.fk, [(q,) for q in qs]),
            "ik (seeded near)": _time(lambda p, q: w.ik(p.position, p.quaternion, seed=q),
                                      list(zip(poses, steps))),
            "configuration check": _time(w.in_collision, [(q,) for q in qs]),
            "configuration check (contract, getClosestPoints)": _time(w.in_contact_exact, [(q,) for q in qs]),
            "motion check (0.05 rad max joint step, 0.01 res)": _time(w.motion_free, list(zip(qs, steps))),
        }
        n_obstacles = len(w.obstacle_bodies)
    print(f"{'call':52s} {'us/call':>10s}   ({n_obstacles} obstacle bodies, n={args.n})")
    for k, v in rows.items():
        print(f"{k:52s} {v * 1e6:10.1f}")
    out = Path("runs/bench")
    out.mkdir(parents=True, exist_ok=True)
    (out / "sim.json").write_text(json.dumps({k: v * 1e6 for k, v in rows.items()} | {"n": args.n}, indent=2))


if __name__ == "__main__":
    main()
