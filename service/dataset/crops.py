"""Scenes of crops the v2 generator does not make: a probe of how the planners do on geometry unlike their own.

Issue 11 judges the planners on "contract scenes the project has never seen (other generators, other crops)". The
v2 generator (`service.dataset.generator`) covers tomato stems, trellis walls and open canopies with k within +-60
deg of the robot's front; the foreign set is narrower still (k within +-30 deg). This module draws five other
layouts, each by its own rules (sizes and shapes of its crop, not v2's), and keeps a scene only where v2's neutral
solvability search (`generator.solve`: cutting configurations over the whole circle of approaches, a straight
motion or count-terminated RRT-Connect) finds a path that `generator.verify` accepts (`generator.witnessed`).
Nothing is tuned on these scenes: they are a test set, reported beside the others (README "Other crops").

Layouts (`CropLayout`; scene i of a regime gets layout i mod 5):

- `pergola` (kiwifruit): the fruit hangs 6-9 cm under an overhead canopy of canes and large leaves, k high
  (0.5-0.72 m); the arm comes from below and beside, under the leaves.
- `tabletop` (strawberry): a raised gutter (a 0.8 m long box) beside k, trusses hanging over its edge, the plant's
  crown (the main branch b2, 5-8 cm behind the edge) and leaves above it; k low (about 0.16-0.52 m).
- `spindle` (apple): a trunk of radius 3-5 cm 12-20 cm behind k, laterals, apples of radius 3.5-4.5 cm on spurs of
  3-4.5 cm.
- `pepper` (sweet pepper): a stout stem 3-6 cm behind k, a short thick-set peduncle from a node, large leaves, a
  fruit of radius 3.5-4.5 cm.
- `beside`: branches at any orientation, leaves and fruits, with k beside the robot (azimuth 65-110 deg either
  side, 0.38-0.6 m out): outside both v2's and the foreign set's range.

Regimes: `complex` adds clutter near k (by layout neighbouring fruits and leaves, 4-8 cm from it) to what `simple`
draws, whose own elements (the gutter, a lateral, a neighbouring truss) may still pass 2-5 cm from k. Every obstacle
keeps `generator.PROTECT_CLEARANCE` from the fruit and the peduncle. Start: the ready pose or
the contract's example pose, plus U(-0.1, 0.1) rad per joint; obstacles the arm touches there are dropped
(`generator.clear_start`). Scene i of regime r is drawn from `generator.scene_rng(seed, "crops-" + r, i)` alone and
redrawn from the same stream on a rejection, so a set is identical on rerun.

    pickbrain scenes crops [--seed 5] [--count 40] [--out data/scenes-crops]
"""
from __future__ import annotations

import enum
import json
import math
from pathlib import Path
from typing import Callable

import numpy as np

from service.dataset.generator import (READY, Regime, Rejected, Rejection, Task, capsule, clear_start, fresh_dir,
                                       orthonormal, protected_ok, random_unit, regenerate, round_floats, run_tasks,
                                       scene_dict, scene_rng, scene_to_json, sphere, start_pose, unit, witnessed)
from service.scene.geometry import matrix_to_quat
from service.scene.robots import ROBOTS

FORMAT_MANIFEST = "pickbrain.crops-manifest/1"
STARTS = (READY["panda"], (0.0, -0.5, 0.0, -2.0, 0.0, 1.6, 0.8))
"""Home poses a start is drawn around: the ready pose and the contract's example start."""
MAX_TRIES = 200
"""Draws of one scene before the set is given up."""
UP = np.array([0.0, 0.0, 1.0])


class CropLayout(str, enum.Enum):
    pergola = "pergola"
    tabletop = "tabletop"
    spindle = "spindle"
    pepper = "pepper"
    beside = "beside"


def _box(centre, half_extents, normal, along=None) -> dict:
    """A box with its third axis along `normal` (3,) and its first along `along` projected off it (else any)."""
    n = unit(normal)
    u = orthonormal(n)[0] if along is None else unit(np.asarray(along, float) - np.dot(along, n) * n)
    rot = np.stack([u, np.cross(n, u), n], axis=1)
    return {"kind": "box", "center": np.asarray(centre, float).tolist(),
            "half_extents": [float(h) for h in half_extents], "quaternion": matrix_to_quat(rot).tolist()}


def _leaf(rng, centre, length=(0.03, 0.05)) -> dict:
    half = rng.uniform(*length)
    return _box(centre, [half, rng.uniform(0.6, 0.9) * half, 0.001], random_unit(rng))


def _k(rng, azimuth_deg: tuple[float, float], rho=(0.4, 0.65), z=(0.25, 0.7)) -> np.ndarray:
    """k at a horizontal distance `rho` (m) from the base, |azimuth| in `azimuth_deg`, either side."""
    az = math.radians(rng.uniform(*azimuth_deg)) * (1 if rng.random() < 0.5 else -1)
    r = rng.uniform(*rho)
    return np.array([r * math.cos(az), r * math.sin(az), rng.uniform(*z)])


def _outward(k: np.ndarray) -> np.ndarray:
    """(3,) horizontal unit vector from the base toward k."""
    return unit([k[0], k[1], 0.0])


def _on_peduncle(k: np.ndarray, v: np.ndarray, length: float, share_above: float, fruit_radius: float) -> Task:
    """The peduncle through k along gravity-ish v (3,): `share_above` of its length above k."""
    return Task(k=k, a=k - share_above * length * v, b=k + (1 - share_above) * length * v,
                fruit_radius=float(fruit_radius))


def _hanging(top, length, radius) -> list[dict]:
    """A pedicel hanging straight down from `top` and its fruit."""
    end = np.asarray(top) - length * UP
    return [capsule(top, end, 0.002), sphere(end - radius * UP, radius)]


def _pergola(rng, complex_: bool) -> tuple[Task, dict, list[dict], int]:
    k = _k(rng, (0, 60), z=(0.5, 0.72))
    v = unit([rng.normal(0, 0.15), rng.normal(0, 0.15), -1.0])
    task = _on_peduncle(k, v, rng.uniform(0.06, 0.09), 0.7, rng.uniform(0.024, 0.03))
    cane = unit([rng.normal(), rng.normal(), 0.0])
    r = rng.uniform(0.008, 0.014)
    c = task.a + (r + 0.002) * UP
    main = capsule(c - 0.3 * cane, c + 0.3 * cane, r)
    obs = [_box(task.a + [rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.01, 0.04)],
                [rng.uniform(0.04, 0.07), rng.uniform(0.03, 0.06), 0.001],
                [rng.normal(0, 0.3), rng.normal(0, 0.3), 1.0]) for _ in range(int(rng.integers(10, 18)))]
    for _ in range(int(rng.integers(2, 4))):
        d = unit([rng.normal(), rng.normal(), 0.0])
        o = task.a + [rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), 0.005]
        obs.append(capsule(o - 0.25 * d, o + 0.25 * d, rng.uniform(0.006, 0.012)))
    for _ in range(int(rng.integers(3, 7)) + (4 if complex_ else 0)):
        near = rng.uniform(0.045, 0.07) if complex_ else rng.uniform(0.08, 0.16)
        ang = rng.uniform(0, 2 * math.pi)
        obs += _hanging(task.a + near * np.array([math.cos(ang), math.sin(ang), 0.0]),
                        rng.uniform(0.03, 0.05), rng.uniform(0.024, 0.03))
    return task, main, obs, 0


def _tabletop(rng, complex_: bool) -> tuple[Task, dict, list[dict], int]:
    k0 = _k(rng, (0, 50), rho=(0.4, 0.62), z=(0.15, 0.45))
    out = -_outward(k0)
    along = unit(np.cross(UP, out))
    width, depth = rng.uniform(0.08, 0.12), rng.uniform(0.04, 0.08)
    edge = k0 + rng.uniform(0.05, 0.08) * UP - rng.uniform(0.01, 0.03) * out
    gutter = _box(edge - width * out - depth * UP, [0.4, width, depth], UP, along=along)
    a = edge + 0.006 * UP + 0.006 * out  # the truss hangs over the gutter's edge, clear of it; b2 is the crown behind
    lean = math.radians(rng.uniform(20, 55))
    v = unit(math.sin(lean) * out - math.cos(lean) * UP)
    k = a + rng.uniform(0.03, 0.05) * v
    task = Task(k=k, a=a, b=k + rng.uniform(0.015, 0.03) * v, fruit_radius=float(rng.uniform(0.012, 0.02)))
    crown = edge - 0.7 * width * out
    main = capsule(crown, crown + rng.uniform(0.06, 0.1) * UP, rng.uniform(0.008, 0.012))
    obs = [gutter] + [_leaf(rng, crown + [rng.uniform(-0.12, 0.12), rng.uniform(-0.12, 0.12), rng.uniform(0.06, 0.16)])
                      for _ in range(int(rng.integers(6, 12)))]
    for _ in range(int(rng.integers(2, 5)) + (3 if complex_ else 0)):
        s = rng.uniform(0.035, 0.06) if complex_ else rng.uniform(0.07, 0.15)
        top = edge + s * (1 if rng.random() < 0.5 else -1) * along
        lean2 = math.radians(rng.uniform(10, 50))
        d = unit(math.sin(lean2) * out - math.cos(lean2) * UP)
        end = top + rng.uniform(0.04, 0.07) * d
        r = rng.uniform(0.012, 0.02)
        obs += [capsule(top, end, 0.002), sphere(end + r * d, r)]
    if complex_:
        obs += [_leaf(rng, k + rng.uniform(0.04, 0.06) * random_unit(rng), (0.02, 0.035)) for _ in range(3)]
    return task, main, obs, 1


def _spindle(rng, complex_: bool) -> tuple[Task, dict, list[dict], int]:
    k = _k(rng, (0, 55), z=(0.3, 0.7))
    trunk_at = k + rng.uniform(0.12, 0.2) * _outward(k)
    obs = [capsule(trunk_at - 0.5 * UP, trunk_at + 0.5 * UP, rng.uniform(0.03, 0.05))]
    v = unit([rng.normal(0, 0.3), rng.normal(0, 0.3), -1.0])
    task = _on_peduncle(k, v, rng.uniform(0.03, 0.045), 0.6, rng.uniform(0.035, 0.045))
    r = rng.uniform(0.01, 0.018)
    top = task.a + (r + 0.002) * UP
    root = np.array([trunk_at[0], trunk_at[1], top[2]])
    main = capsule(root, top + 0.15 * unit(top - root), r)
    for dz in (-0.25, -0.12, 0.13, 0.26):
        ang = rng.uniform(0, 2 * math.pi)
        o = trunk_at + (dz + rng.uniform(-0.03, 0.03)) * UP
        obs.append(capsule(o, o + 0.35 * unit([math.cos(ang), math.sin(ang), rng.uniform(-0.2, 0.2)]),
                           rng.uniform(0.008, 0.015)))
    for _ in range(int(rng.integers(2, 5)) + (3 if complex_ else 0)):
        near = rng.uniform(0.085, 0.11) if complex_ else rng.uniform(0.11, 0.2)
        obs.append(sphere(task.b + near * random_unit(rng) - task.fruit_radius * UP, rng.uniform(0.035, 0.045)))
    for _ in range(int(rng.integers(2, 4)) + (3 if complex_ else 0)):
        dist = rng.uniform(0.045, 0.07) if complex_ else rng.uniform(0.1, 0.2)
        obs.append(_leaf(rng, task.a + dist * random_unit(rng), (0.03, 0.045)))
    return task, main, obs, 1


def _pepper(rng, complex_: bool) -> tuple[Task, dict, list[dict], int]:
    k = _k(rng, (0, 55), z=(0.25, 0.65))
    back = _outward(k)
    side = unit(np.cross(UP, back)) * (1 if rng.random() < 0.5 else -1)
    stem_at = k + rng.uniform(0.03, 0.06) * back + rng.uniform(-0.03, 0.03) * side
    main = capsule(stem_at - 0.4 * UP, stem_at + 0.3 * UP, rng.uniform(0.01, 0.014))
    node = np.array([stem_at[0], stem_at[1], k[2] + rng.uniform(0.02, 0.04)])
    a = node + 0.012 * unit(k - node)
    v = unit(k - a)
    task = Task(k=k, a=a, b=k + rng.uniform(0.01, 0.02) * v, fruit_radius=float(rng.uniform(0.035, 0.045)))
    obs = []
    for dz in (-0.2, -0.08, 0.1, 0.22):
        n = stem_at + dz * UP
        ang = rng.uniform(0, 2 * math.pi)
        d = unit([math.cos(ang), math.sin(ang), 0.3])
        obs.append(capsule(n, n + 0.06 * d, 0.003))
        obs.append(_box(n + 0.12 * d, [rng.uniform(0.05, 0.08), rng.uniform(0.03, 0.045), 0.001],
                        [rng.normal(0, 0.4), rng.normal(0, 0.4), 1.0], along=d))
    fruit = task.b + task.fruit_radius * v
    for _ in range(int(rng.integers(1, 3)) + (2 if complex_ else 0)):
        near = rng.uniform(0.085, 0.1) if complex_ else rng.uniform(0.12, 0.2)
        obs.append(sphere(fruit + near * random_unit(rng), rng.uniform(0.035, 0.045)))
    if complex_:
        obs += [_leaf(rng, k + rng.uniform(0.04, 0.06) * random_unit(rng)) for _ in range(3)]
    return task, main, obs, 0


def _beside(rng, complex_: bool) -> tuple[Task, dict, list[dict], int]:
    k = _k(rng, (65, 110), rho=(0.38, 0.6), z=(0.25, 0.65))
    lean, az = math.radians(rng.uniform(0, 50)), rng.uniform(0, 2 * math.pi)
    v = np.array([math.sin(lean) * math.cos(az), math.sin(lean) * math.sin(az), -math.cos(lean)])
    task = _on_peduncle(k, v, rng.uniform(0.04, 0.07), 0.5, rng.uniform(0.015, 0.03))
    d = random_unit(rng)
    d = unit(d - np.dot(d, v) * v)
    r = rng.uniform(0.008, 0.02)
    c = task.a - (r + 0.002) * v
    main = capsule(c - 0.3 * d, c + 0.3 * d, r)
    obs = []
    for _ in range(int(rng.integers(2, 5))):
        o, e = k + rng.uniform(0.12, 0.25) * random_unit(rng), random_unit(rng)
        obs.append(capsule(o - 0.2 * e, o + 0.2 * e, rng.uniform(0.006, 0.015)))
    for _ in range(int(rng.integers(4, 9)) + (3 if complex_ else 0)):
        p = k + (rng.uniform(0.05, 0.08) if complex_ else rng.uniform(0.1, 0.2)) * random_unit(rng)
        obs.append(_leaf(rng, p) if rng.random() < 0.6 else sphere(p, rng.uniform(0.012, 0.025)))
    return task, main, obs, 0


LAYOUT_BUILDERS: dict[CropLayout, Callable] = {  # each -> (task, main branch, obstacles, n): the first n must stay
    CropLayout.pergola: _pergola, CropLayout.tabletop: _tabletop, CropLayout.spindle: _spindle,
    CropLayout.pepper: _pepper, CropLayout.beside: _beside}
LAYOUTS = tuple(CropLayout)


def _attempt(rng, regime: Regime, layout: CropLayout, scene_id: str) -> dict:
    task, main, obstacles, required = LAYOUT_BUILDERS[layout](rng, regime is Regime.complex)
    if not all(protected_ok(ob, task) for ob in obstacles[:required]):
        raise Rejected(Rejection.structure, "the layout's gutter or trunk grows into the fruit or peduncle")
    obstacles = obstacles[:required] + [ob for ob in obstacles[required:] if protected_ok(ob, task)]
    q0 = start_pose(rng, ROBOTS["panda"], STARTS[int(rng.integers(len(STARTS)))])
    base = round_floats(scene_dict(scene_id, "panda", q0, task, main, obstacles))
    drop = clear_start(base)
    if drop & set(range(required)):
        raise Rejected(Rejection.structure, "the arm starts in the layout's gutter or trunk")
    data, _, _ = witnessed(base, rng, {"name": "crops", "layout": layout.value, "regime": regime.value,
                                       "start_dropped": len(drop)})
    return data


def crop_scene(seed: int, regime: Regime | str, index: int) -> tuple[dict, dict[str, int]]:
    """Scene `index` of a regime (its rounded dict, as written) and the rejections on the way. RuntimeError after
    MAX_TRIES rejections."""
    regime = Regime(regime)
    layout = LAYOUTS[index % len(LAYOUTS)]
    rng = scene_rng(seed, f"crops-{regime.value}", index)
    scene_id = f"crops-{regime.value}-{index:04d}"
    return regenerate(lambda _: _attempt(rng, regime, layout, scene_id), MAX_TRIES, scene_id)


def _work(task: tuple) -> tuple:
    seed, regime, index = task
    data, rejections = crop_scene(seed, regime, index)
    return regime, data, rejections


def generate_crops(seed: int = 5, out_dir: str | Path = "data/scenes-crops", count: int = 40, workers: int = 1,
                   progress: Callable[[str], None] | None = None) -> dict:
    """Write `out_dir/{simple,complex}/<id>.json` (`count` scenes each) and `out_dir/manifest.json`; returns the
    manifest."""
    out = Path(out_dir)
    regimes = (Regime.simple.value, Regime.complex.value)
    for r in regimes:
        fresh_dir(out / r)
    tasks = [(int(seed), r, i) for r in regimes for i in range(int(count))]
    stats = {r: {"count": 0, "rejections": {}, "layouts": {}} for r in regimes}

    def record(res):
        regime, data, rejections = res
        (out / regime / f"{data['id']}.json").write_text(scene_to_json(data))
        st = stats[regime]
        st["count"] += 1
        layout = data["generator"]["layout"]
        st["layouts"][layout] = st["layouts"].get(layout, 0) + 1
        for kind, n in rejections.items():
            st["rejections"][kind] = st["rejections"].get(kind, 0) + n
        if progress:
            progress(f"[{sum(s['count'] for s in stats.values())}/{len(tasks)}] {data['id']} {layout} "
                     f"({sum(rejections.values())} rejected)")

    run_tasks(_work, tasks, workers, record)
    manifest = {"format": FORMAT_MANIFEST, "seed": int(seed), "count": int(count), "regimes": stats}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return manifest
