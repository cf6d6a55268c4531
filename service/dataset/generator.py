"""Seeded procedural picking scenes in three layouts, kept only when an uninformed planner solves them.

A scene is built in this order, every random draw from one `numpy.random.Generator`:

1. **Task.** k is drawn in the Panda's picking workspace (horizontal distance 0.38-0.68 m from the base,
   azimuth +-60 deg, height 0.15-0.75 m, 0.30-0.75 m from the shoulder). The peduncle (target branch b1,
   from its upper end `a` to the fruit top `b`) leans 0-60 deg from gravity in any azimuth (toward, away
   from or across the robot), 4-9 cm long, k 30-60 % of the way from `b` to `a`; the fruit hangs at `b`.
2. **Layout** (`Layout`; scene i of a split gets layout i mod 3):
   - `tomato`: a near-vertical stem (b2, tilt <= 12 deg) with a truss rachis from the stem through `a`
     (the target's parent, kept in both regimes) carrying 3-7 packed fruits on pedicels, 1-2 more trusses,
     3-5 compound leaves (a petiole with 3-5 large leaflets), and neighbouring stems of the row.
   - `trellis`: a wall facing the robot (+-25 deg); b2 lies in it, horizontal or sloped up to 40 deg;
     parallel laterals, 2-3 horizontal wires, leaf clusters, spurs and apples on the branches.
   - `canopy`: b2 at any orientation (elevation 0-90 deg), other branches at any orientation within
     10-30 cm of k, twigs, leaf clusters and fruits.
   b2 passes through `a`; it is redrawn while it comes within 1.5 cm of k (a peduncle along its branch).
   Obstacles further than `FAR_CUTOFF` from k are dropped (they cost checking time, never a collision).
3. **Regime.** simple: every layout obstacle within `SIMPLE_CLEAR` of k is dropped (the tomato rachis
   stays: the peduncle hangs from it). complex: everything stays, and 6-10 further obstacles (leaves,
   fruits, twigs by layout) are put 1.5-6 cm from k in directions spread over the whole sphere (a randomly
   rotated, jittered Fibonacci set); the scene must then have an obstacle within `NEAR_RADIUS` of k in
   each of the `SECTORS` quadrants of the approach circle around v_b1 (`sector_coverage`). Nothing is
   carved: the clutter does not know where the tool will come from. (Denser local clutter leaves no
   room for the hand: on a probe batch of another seed, 12 obstacles 1-5 cm from k left no collision-free
   hand pose among 72 around v_b1 in 24 of 24 draws, 8 obstacles in 23 of 24.)
   Every obstacle keeps `PROTECT_CLEARANCE` from the fruit and the peduncle (the parent rachis only from
   the fruit).
4. **Start.** The ready pose (0, -pi/4, 0, -3pi/4, 0, pi/2, pi/4) plus U(-0.1, 0.1) rad per joint.
   Obstacles within `START_CLEARANCE` of the robot at the start are dropped (the arm stands there); the
   main branch touching it rejects the scene.
5. **Cutting configurations** over the whole circle of approaches around v_b1: 24 approach angles 15 deg
   apart times 8 rolls 45 deg apart, both offset at random, in a random order; a pose whose hand touches
   an obstacle (`HandProxy`) is skipped, else IK from the start, the rest pose and a random
   configuration. Kept: within limits, `PLAN_MARGIN` clear, tool within `CUT_DELTA` of k,
   |z_tool . v_b1| <= `CUT_EPSILON` (both stricter than the contract's), >= 0.1 rad from kept ones; up to
   `MAX_GOALS`.
6. **Solvability.** A straight joint motion from the start to a goal (nearest in joint space first: a
   planner's least-motion preference, not a side of approach) if one is free,
   else OMPL RRT-Connect (range 0.1 rad, the project's baseline setting) to the goal set. It knows only
   the scene. Its termination is a count of checked configurations (`PLAN_CHECKS`), never a clock, and
   OMPL's seed generator is reseeded from the scene's stream right before the planner is built, so the
   search, and with it the kept/rejected decision and the path, is a function of the seed alone. The path
   is shortened by a greedy deterministic shortcut (`shortcut`).
7. **Verification on the written scene.** The scene is rounded to 6 decimals before steps 4-6 (the
   planner sees the scene as written); the path is rounded, and the contract's checker
   (`service.sim.checker.check_plan`, getClosestPoints at distance 0 at <= 0.01 rad steps, with delta and
   epsilon of step 5) must accept it on the scene re-validated from the final dict, whose start is
   checked by `in_collision` and the checker's exact test.
Any failure regenerates the whole scene from the same stream and counts one rejection of its kind
(`Rejection`).

The written scene carries an optional `generator` field (the contract allows extensions): layout,
regime, the verified cutting configuration, the witness path, how it was found, and the rejections.

Bit-identity: scene i of split s is drawn from `SeedSequence(seed, spawn_key=(crc32(s), i))` and
nothing else (no clock, no global state: each scene builds fresh PyBullet bodies, so Bullet's contact
caches start empty, and OMPL is reseeded per search), so a split is identical on rerun whatever the
number of workers.
"""
from __future__ import annotations

import enum
import json
import math
import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, TypeVar

import numpy as np

from service.scene.features import _segment_segment_dist2
from service.scene.geometry import matrix_to_quat, quat_to_matrix
from service.scene.models import SCENE_FORMAT, Scene
from service.scene.robots import ROBOTS

T = TypeVar("T")

FORMAT_MANIFEST = "pickbrain.scenes-manifest/2"
DECIMALS = 6

READY = {"panda": (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)}
START_NOISE = 0.1
"""Start = ready pose + U(-START_NOISE, START_NOISE) rad per joint."""
SHOULDER = np.array([0.0, 0.0, 0.333])
K_RHO, K_AZIMUTH, K_Z, K_SHOULDER = (0.38, 0.68), math.radians(60), (0.15, 0.75), (0.30, 0.75)
PEDUNCLE_TILT = math.radians(60)
"""Largest angle between v_b1 and gravity."""
PEDUNCLE_LENGTH, K_SHARE = (0.04, 0.09), (0.3, 0.6)
CUT_DELTA = 0.01
CUT_EPSILON = 0.1
PLAN_MARGIN = 0.002
"""Clearance (m) of goals and planned motions; the checker then tests contact at 0."""
START_CLEARANCE = 0.01
PROTECT_CLEARANCE = 0.004
MAIN_BRANCH_CLEAR = 0.015
"""b2's surface keeps this far (m) from k."""
SIMPLE_CLEAR = 0.10
FAR_CUTOFF = 0.40
NEAR_RADIUS = 0.06
SECTORS = 4
LOCAL_COUNT, LOCAL_DISTANCE = (6, 10), (0.015, 0.06)
APPROACHES, ROLLS = 24, 8
MAX_GOALS = 24
"""Goals collected before planning. More goals let the straight-motion test find a nearer one: on 30 simple
probe scenes (another seed) 24 instead of 6 gave 15 instead of 10 straight witnesses and a 18 % shorter
median joint path."""
GOAL_SEPARATION = 0.1
PLAN_CHECKS = 40_000
"""Configurations RRT-Connect may check (state and motion validity) before the scene is rejected."""
PLAN_RANGE = 0.1
IK_REFINEMENTS = 4
MAX_REJECTIONS = 200


class Regime(str, enum.Enum):
    simple = "simple"
    complex = "complex"


class Layout(str, enum.Enum):
    tomato = "tomato"
    trellis = "trellis"
    canopy = "canopy"


LAYOUTS = tuple(Layout)


class Rejection(str, enum.Enum):
    """Why an attempt was regenerated."""
    start_collision = "start_collision"
    sparse_clutter = "sparse_clutter"
    no_cutting_configuration = "no_cutting_configuration"
    no_path = "no_path"
    verification = "verification"
    structure = "structure"
    """A layout's defining obstacle (`service.dataset.crops`: a gutter, a trunk) would have to be dropped."""


SPLITS: dict[str, tuple[Regime, int]] = {
    "train": (Regime.simple, 300),
    "experience": (Regime.complex, 100),
    "test-simple": (Regime.simple, 100),
    "test-complex": (Regime.complex, 100),
}

FRUIT_RADIUS = {Layout.tomato: (0.02, 0.035), Layout.trellis: (0.025, 0.04), Layout.canopy: (0.012, 0.035)}
MAIN_RADIUS = {Layout.tomato: (0.008, 0.014), Layout.trellis: (0.01, 0.025), Layout.canopy: (0.01, 0.03)}
LOCAL_MIX = {Layout.tomato: {"sphere": 0.35, "box": 0.45, "capsule": 0.2},
             Layout.trellis: {"sphere": 0.2, "box": 0.55, "capsule": 0.25},
             Layout.canopy: {"sphere": 0.25, "box": 0.5, "capsule": 0.25}}
LEAF_HALF = {"small": ((0.01, 0.025), (0.006, 0.015)), "leaf": ((0.025, 0.045), (0.012, 0.022)),
             "leaflet": ((0.03, 0.06), (0.015, 0.03))}
LEAF_THICKNESS = 0.001


def parameters() -> dict:
    """Generator parameters as recorded in the manifest."""
    def conv(v):
        if isinstance(v, dict):
            return {str(getattr(k, "value", k)): conv(x) for k, x in v.items()}
        if isinstance(v, (tuple, list)):
            return [conv(x) for x in v]
        if isinstance(v, np.ndarray):
            return v.tolist()
        return v
    return conv({
        "start_noise": START_NOISE, "k_rho": K_RHO, "k_azimuth_deg": math.degrees(K_AZIMUTH), "k_z": K_Z,
        "k_shoulder": K_SHOULDER, "peduncle_tilt_deg": math.degrees(PEDUNCLE_TILT),
        "peduncle_length": PEDUNCLE_LENGTH, "k_share": K_SHARE, "cut_delta": CUT_DELTA,
        "cut_epsilon": CUT_EPSILON, "plan_margin": PLAN_MARGIN, "start_clearance": START_CLEARANCE,
        "protect_clearance": PROTECT_CLEARANCE, "main_branch_clear": MAIN_BRANCH_CLEAR,
        "simple_clear": SIMPLE_CLEAR, "far_cutoff": FAR_CUTOFF, "near_radius": NEAR_RADIUS,
        "sectors": SECTORS, "local_count": LOCAL_COUNT, "local_distance": LOCAL_DISTANCE,
        "approaches": APPROACHES, "rolls": ROLLS, "max_goals": MAX_GOALS, "plan_checks": PLAN_CHECKS,
        "plan_range": PLAN_RANGE, "planner": "ompl:RRTConnect (count-terminated)", "decimals": DECIMALS,
        "fruit_radius": FRUIT_RADIUS, "main_radius": MAIN_RADIUS, "local_mix": LOCAL_MIX,
        "leaf_half": LEAF_HALF, "layouts": [lay.value for lay in LAYOUTS],
        "splits": {k: [r.value, n] for k, (r, n) in SPLITS.items()},
    })


@dataclass(frozen=True)
class GeneratedScene:
    scene: Scene
    rejected: int
    """Whole-scene regenerations before this one passed."""
    cutting_q: np.ndarray
    """(7,) verified cutting configuration (rounded as written)."""
    witness_path: np.ndarray
    """(n, 7) checker-verified joint path from start_joints to cutting_q (rounded as written)."""
    regime: Regime
    layout: Layout
    rejections: dict[str, int] = field(default_factory=dict)
    """Rejection kind -> count."""
    data: dict | None = None
    """The rounded scene exactly as written (what `scene` was validated and verified from)."""

    def to_json(self) -> str:
        return scene_to_json(self.data if self.data is not None else self.scene)


class Rejected(Exception):
    def __init__(self, kind: Rejection, message: str = ""):
        super().__init__(message or kind.value)
        self.kind = kind


# -- small geometry -----------------------------------------------------------------------------------

def unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _direction(elevation: float, azimuth: float) -> np.ndarray:
    """Unit vector at `elevation` above the horizontal and `azimuth` about z. -> (3,)"""
    return np.array([math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth),
                     math.sin(elevation)])


def orthonormal(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing unit v to a right-handed basis. (3,) -> (3,), (3,)"""
    helper = np.array([1.0, 0.0, 0.0]) if abs(v[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = unit(np.cross(v, helper))
    return e1, np.cross(v, e1)


def random_unit(rng) -> np.ndarray:
    return unit(rng.normal(size=3))


def _random_rotation(rng) -> np.ndarray:
    return quat_to_matrix(unit(rng.normal(size=4)))


def _fibonacci_sphere(n: int) -> np.ndarray:
    """n roughly evenly spread unit vectors. -> (n, 3)"""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _point_distance(prim: dict, p: np.ndarray) -> float:
    """Distance from point p (3,) to the obstacle's surface (negative inside)."""
    if prim["kind"] == "sphere":
        return float(np.linalg.norm(p - np.asarray(prim["center"])) - prim["radius"])
    if prim["kind"] == "capsule":
        a, b = np.asarray(prim["a"]), np.asarray(prim["b"])
        e = b - a
        t = float(np.clip(np.dot(p - a, e) / np.dot(e, e), 0, 1))
        return float(np.linalg.norm(p - (a + t * e)) - prim["radius"])
    rot = quat_to_matrix(unit(prim["quaternion"]))
    q = np.abs((p - np.asarray(prim["center"])) @ rot) - np.asarray(prim["half_extents"])
    return float(np.linalg.norm(np.maximum(q, 0)) + min(float(q.max()), 0.0))


def closest_point(prim: dict, p: np.ndarray) -> np.ndarray:
    """The obstacle's surface point nearest to p (for p outside it). (3,) -> (3,)"""
    p = np.asarray(p, float)
    if prim["kind"] == "sphere":
        c = np.asarray(prim["center"])
        return c + prim["radius"] * unit(p - c)
    if prim["kind"] == "capsule":
        a, b = np.asarray(prim["a"]), np.asarray(prim["b"])
        e = b - a
        axis = a + float(np.clip(np.dot(p - a, e) / np.dot(e, e), 0, 1)) * e
        return axis + prim["radius"] * unit(p - axis)
    rot = quat_to_matrix(unit(prim["quaternion"]))
    c, he = np.asarray(prim["center"]), np.asarray(prim["half_extents"])
    return c + rot @ np.clip((p - c) @ rot, -he, he)


def _segment_distance(prim: dict, a: np.ndarray, b: np.ndarray, radius: float) -> float:
    """Distance between a capsule (a, b, radius) and the obstacle (sampled for boxes)."""
    if prim["kind"] == "capsule":
        pa, pb = np.asarray(prim["a"]), np.asarray(prim["b"])
        d2 = _segment_segment_dist2(a[None], (b - a)[None], pa[None], (pb - pa)[None])[0]
        return float(math.sqrt(max(d2, 0.0)) - prim["radius"] - radius)
    n = max(2, int(np.linalg.norm(b - a) / 0.002) + 1)
    return min(_point_distance(prim, a + t * (b - a)) for t in np.linspace(0, 1, n)) - radius


def capsule(a, b, r: float) -> dict:
    return {"kind": "capsule", "a": np.asarray(a, float).tolist(), "b": np.asarray(b, float).tolist(),
            "radius": float(r)}


def sphere(c, r: float) -> dict:
    return {"kind": "sphere", "center": np.asarray(c, float).tolist(), "radius": float(r)}


def _leaf(rng, centre, size: str, long_axis=None) -> dict:
    """A thin box, its long side along `long_axis` (3,) or at random, its normal at random about it."""
    (lo_l, hi_l), (lo_w, hi_w) = LEAF_HALF[size]
    u = random_unit(rng) if long_axis is None else unit(long_axis)
    e1, e2 = orthonormal(u)
    ang = rng.uniform(0, 2 * math.pi)
    w = math.cos(ang) * e1 + math.sin(ang) * e2
    rot = np.stack([u, w, np.cross(u, w)], axis=1)
    return {"kind": "box", "center": np.asarray(centre, float).tolist(),
            "half_extents": [float(rng.uniform(lo_l, hi_l)), float(rng.uniform(lo_w, hi_w)), LEAF_THICKNESS],
            "quaternion": matrix_to_quat(rot).tolist()}


def _hanging_fruit(rng, point, radius_range, stalk=(0.02, 0.045)) -> list[dict]:
    """A pedicel from `point` within 40 deg of gravity and the fruit at its end."""
    d = _direction(-math.pi / 2 + rng.uniform(0, math.radians(40)), rng.uniform(0, 2 * math.pi))
    end = np.asarray(point) + rng.uniform(*stalk) * d
    r = rng.uniform(*radius_range)
    return [capsule(point, end, 0.002), sphere(end + r * d, r)]


def _leaf_cluster(rng, point, count=(3, 7), spread=0.05) -> list[dict]:
    n = int(rng.integers(count[0], count[1] + 1))
    return [_leaf(rng, np.asarray(point) + rng.uniform(0.01, spread) * random_unit(rng), "leaf")
            for _ in range(n)]


def _on_segment(rng, a, b, lo=0.0, hi=1.0) -> np.ndarray:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return a + rng.uniform(lo, hi) * (b - a)


# -- the task -----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Task:
    k: np.ndarray
    """(3,) operation point."""
    a: np.ndarray
    """(3,) peduncle's upper end (on its parent branch)."""
    b: np.ndarray
    """(3,) peduncle's lower end, the fruit top."""
    fruit_radius: float

    @property
    def v_b1(self) -> np.ndarray:
        return unit(self.b - self.a)

    @property
    def to_robot(self) -> np.ndarray:
        """(3,) horizontal unit vector from k toward the robot base."""
        return unit([-self.k[0], -self.k[1], 0.0])

    def fields(self, main: dict) -> dict:
        return {"fruit": {"center": (self.b + self.fruit_radius * self.v_b1).tolist(),
                          "radius": float(self.fruit_radius)},
                "operation_point": self.k.tolist(),
                "target_branch": {"a": self.a.tolist(), "b": self.b.tolist(), "radius": 0.002},
                "main_branch": {"a": main["a"], "b": main["b"], "radius": main["radius"]}}


def _sample_k(rng) -> np.ndarray:
    while True:
        rho, az = rng.uniform(*K_RHO), rng.uniform(-K_AZIMUTH, K_AZIMUTH)
        k = np.array([rho * math.cos(az), rho * math.sin(az), rng.uniform(*K_Z)])
        if K_SHOULDER[0] <= np.linalg.norm(k - SHOULDER) <= K_SHOULDER[1]:
            return k


def _sample_task(rng, layout: Layout) -> Task:
    k = _sample_k(rng)
    v_b1 = _direction(-math.pi / 2 + rng.uniform(0, PEDUNCLE_TILT), rng.uniform(0, 2 * math.pi))
    length, t = rng.uniform(*PEDUNCLE_LENGTH), rng.uniform(*K_SHARE)
    return Task(k=k, a=k - (1 - t) * length * v_b1, b=k + t * length * v_b1,
                fruit_radius=float(rng.uniform(*FRUIT_RADIUS[layout])))


def _branch_through(point, v_b1, d, r: float, below: float, above: float) -> dict:
    """b2 along unit d (3,) with `point` (3,) on its surface where the peduncle (direction v_b1) leaves it."""
    w = v_b1 - np.dot(v_b1, d) * d
    w = unit(w) if np.linalg.norm(w) > 1e-6 else orthonormal(d)[0]
    c = np.asarray(point) - r * w
    return capsule(c - below * d, c + above * d, r)


def _main_clear(main: dict, k: np.ndarray) -> bool:
    return _point_distance(main, k) >= MAIN_BRANCH_CLEAR


@dataclass(frozen=True)
class LayoutDraw:
    main: dict
    """b2 as a capsule dict."""
    obstacles: list[dict]
    parent: list[dict]
    """Obstacles the peduncle hangs from (kept in every regime, exempt from the peduncle's clearance)."""


def _row_direction(rng, task: Task) -> np.ndarray:
    return _rot_z(np.cross([0.0, 0.0, 1.0], task.to_robot), rng.uniform(-math.radians(20), math.radians(20)))


def _rot_z(v, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def _truss(rng, start, direction, length: float, fruits: tuple[int, int]) -> list[dict]:
    """A rachis capsule from `start` along unit `direction` with fruits on pedicels along it."""
    end = np.asarray(start) + length * direction
    out = [capsule(start, end, rng.uniform(0.003, 0.005))]
    for _ in range(int(rng.integers(fruits[0], fruits[1] + 1))):
        out += _hanging_fruit(rng, _on_segment(rng, start, end, 0.15, 1.0), FRUIT_RADIUS[Layout.tomato])
    return out


def _compound_leaf(rng, base) -> list[dict]:
    """A petiole from `base` and 3-5 large leaflets along it, alternating sides."""
    d = _direction(rng.uniform(-math.radians(30), math.radians(20)), rng.uniform(0, 2 * math.pi))
    end = np.asarray(base) + rng.uniform(0.2, 0.4) * d
    out = [capsule(base, end, rng.uniform(0.003, 0.005))]
    side = unit(np.cross(d, [0.0, 0.0, 1.0]))
    for j in range(int(rng.integers(3, 6))):
        p = _on_segment(rng, base, end, 0.25, 1.0)
        sign = 1.0 if j % 2 == 0 else -1.0
        axis = unit(sign * side + rng.normal(0, 0.3, 3))
        leaf = _leaf(rng, p, "leaflet", long_axis=axis)
        leaf["center"] = (p + axis * (leaf["half_extents"][0] + 0.005)).tolist()
        out.append(leaf)
    return out


def _tomato(rng, task: Task) -> LayoutDraw:
    r_stem = rng.uniform(*MAIN_RADIUS[Layout.tomato])
    while True:
        d_r = _direction(rng.uniform(-math.radians(35), math.radians(5)),
                         math.atan2(task.to_robot[1], task.to_robot[0]) + rng.uniform(-1.75, 1.75))
        r_r = rng.uniform(0.003, 0.005)
        axis_a = task.a - r_r * unit(task.v_b1 - np.dot(task.v_b1, d_r) * d_r)
        s = axis_a - rng.uniform(0.05, 0.14) * d_r
        tilt = _direction(math.pi / 2 - rng.uniform(0, math.radians(12)), rng.uniform(0, 2 * math.pi))
        stem = capsule(s - rng.uniform(0.3, 0.45) * tilt, s + rng.uniform(0.2, 0.35) * tilt, r_stem)
        if _main_clear(stem, task.k):
            break
    rachis_end = axis_a + rng.uniform(0.02, 0.08) * d_r
    rachis = capsule(s, rachis_end, r_r)
    obstacles: list[dict] = []
    for _ in range(int(rng.integers(3, 8))):
        obstacles += _hanging_fruit(rng, _on_segment(rng, s, rachis_end, 0.2, 1.0), FRUIT_RADIUS[Layout.tomato])
    for _ in range(int(rng.integers(1, 3))):
        base = s + rng.choice([-1.0, 1.0]) * rng.uniform(0.15, 0.3) * tilt
        d = _direction(rng.uniform(-math.radians(35), 0), rng.uniform(0, 2 * math.pi))
        obstacles += _truss(rng, base, d, rng.uniform(0.08, 0.16), (3, 6))
    for _ in range(int(rng.integers(3, 6))):
        obstacles += _compound_leaf(rng, s + rng.uniform(-0.3, 0.3) * tilt)
    row = _row_direction(rng, task)
    for sign in (-1.0, 1.0):
        c = s + sign * rng.uniform(0.25, 0.45) * row
        up = _direction(math.pi / 2 - rng.uniform(0, math.radians(12)), rng.uniform(0, 2 * math.pi))
        obstacles.append(capsule(c - 0.4 * up, c + 0.3 * up, rng.uniform(*MAIN_RADIUS[Layout.tomato])))
        for _ in range(int(rng.integers(1, 3))):
            obstacles += _compound_leaf(rng, c + rng.uniform(-0.25, 0.25) * up)
    return LayoutDraw(main=stem, obstacles=obstacles, parent=[rachis])


def _trellis(rng, task: Task) -> LayoutDraw:
    normal = _rot_z(task.to_robot, rng.uniform(-math.radians(25), math.radians(25)))
    along = unit(np.cross([0.0, 0.0, 1.0], normal))
    r_main = rng.uniform(*MAIN_RADIUS[Layout.trellis])
    while True:
        slope = rng.uniform(-math.radians(40), math.radians(40))
        d = math.cos(slope) * along + math.sin(slope) * np.array([0.0, 0.0, 1.0])
        main = _branch_through(task.a, task.v_b1, d, r_main, rng.uniform(0.3, 0.5), rng.uniform(0.3, 0.5))
        if _main_clear(main, task.k):
            break
    c = (np.asarray(main["a"]) + np.asarray(main["b"])) / 2
    up_in_plane = np.array([0.0, 0.0, 1.0])
    branches = [(np.asarray(main["a"]), np.asarray(main["b"]))]
    obstacles: list[dict] = []
    for _ in range(int(rng.integers(2, 4))):
        s = slope + rng.uniform(-math.radians(15), math.radians(15))
        dl = math.cos(s) * along + math.sin(s) * up_in_plane
        mid = c + rng.choice([-1.0, 1.0]) * rng.uniform(0.18, 0.35) * up_in_plane + rng.uniform(-0.1, 0.1) * along
        half = rng.uniform(0.3, 0.45)
        branches.append((mid - half * dl, mid + half * dl))
        obstacles.append(capsule(*branches[-1], rng.uniform(0.008, 0.02)))
    z0, spacing = rng.uniform(-0.25, 0.25), rng.uniform(0.3, 0.45)
    behind = -rng.uniform(0.0, 0.03) * normal
    for j in range(int(rng.integers(2, 4))):
        p = c + behind + (z0 + (j - 1) * spacing) * up_in_plane
        obstacles.append(capsule(p - 0.45 * along, p + 0.45 * along, rng.uniform(0.0015, 0.002)))
    for _ in range(int(rng.integers(4, 8))):
        a, b = branches[int(rng.integers(len(branches)))]
        obstacles += _leaf_cluster(rng, _on_segment(rng, a, b, 0.2, 0.8))
    for _ in range(int(rng.integers(2, 5))):
        a, b = branches[int(rng.integers(len(branches)))]
        p = _on_segment(rng, a, b, 0.2, 0.8)
        obstacles.append(capsule(p, p + rng.uniform(0.05, 0.12) * random_unit(rng), rng.uniform(0.003, 0.006)))
    for _ in range(int(rng.integers(2, 6))):
        a, b = branches[int(rng.integers(len(branches)))]
        obstacles += _hanging_fruit(rng, _on_segment(rng, a, b, 0.2, 0.8), FRUIT_RADIUS[Layout.trellis])
    return LayoutDraw(main=main, obstacles=obstacles, parent=[])


def _canopy(rng, task: Task) -> LayoutDraw:
    r_main = rng.uniform(*MAIN_RADIUS[Layout.canopy])
    while True:
        d = _direction(rng.uniform(0, math.pi / 2), rng.uniform(0, 2 * math.pi))
        main = _branch_through(task.a, task.v_b1, d, r_main, rng.uniform(0.2, 0.4), rng.uniform(0.15, 0.35))
        if _main_clear(main, task.k):
            break
    branches = [(np.asarray(main["a"]), np.asarray(main["b"]))]
    obstacles: list[dict] = []
    for _ in range(int(rng.integers(3, 7))):
        p = task.k + rng.uniform(0.1, 0.3) * random_unit(rng)
        dl, half = random_unit(rng), rng.uniform(0.12, 0.25)
        branches.append((p - half * dl, p + half * dl))
        obstacles.append(capsule(*branches[-1], rng.uniform(0.006, 0.02)))
    twig_ends = []
    for _ in range(int(rng.integers(3, 7))):
        a, b = branches[int(rng.integers(len(branches)))]
        p = _on_segment(rng, a, b, 0.1, 0.9)
        end = p + rng.uniform(0.05, 0.15) * random_unit(rng)
        twig_ends.append(end)
        obstacles.append(capsule(p, end, rng.uniform(0.003, 0.006)))
    for j in range(int(rng.integers(4, 9))):
        if j < len(twig_ends):
            point = twig_ends[j]
        else:
            a, b = branches[int(rng.integers(len(branches)))]
            point = _on_segment(rng, a, b, 0.1, 0.9)
        obstacles += _leaf_cluster(rng, point)
    for _ in range(int(rng.integers(2, 7))):
        a, b = branches[int(rng.integers(len(branches)))]
        obstacles += _hanging_fruit(rng, _on_segment(rng, a, b, 0.1, 0.9), FRUIT_RADIUS[Layout.canopy])
    return LayoutDraw(main=main, obstacles=obstacles, parent=[])


LAYOUT_BUILDERS: dict[Layout, Callable] = {Layout.tomato: _tomato, Layout.trellis: _trellis, Layout.canopy: _canopy}


# -- clutter and regimes ------------------------------------------------------------------------------

def protected_ok(ob: dict, task: Task, parent: bool = False) -> bool:
    """Does the obstacle keep PROTECT_CLEARANCE from the fruit (and, unless a parent, the peduncle)?"""
    fruit = task.b + task.fruit_radius * task.v_b1
    if _point_distance(ob, fruit) - task.fruit_radius < PROTECT_CLEARANCE:
        return False
    return parent or _segment_distance(ob, task.a, task.b, 0.002) >= PROTECT_CLEARANCE


def _local_obstacle(rng, kind: str, k: np.ndarray, u: np.ndarray, dist: float) -> dict:
    """An obstacle whose surface point nearest to k is about `dist` (m) from k along unit u (3,)."""
    if kind == "sphere":
        r = rng.uniform(0.01, 0.03)
        return sphere(k + u * (dist + r), r)
    if kind == "capsule":
        r = rng.uniform(0.003, 0.008)
        p = k + u * (dist + r)
        w = unit(np.cross(u, random_unit(rng)))
        length = rng.uniform(0.03, 0.08)
        s = rng.uniform(-0.4, 0.4) * length
        return capsule(p - (length / 2 + s) * w, p + (length / 2 - s) * w, r)
    box = _leaf(rng, k, "small")
    centre = k + u * (dist + box["half_extents"][0])
    box["center"] = centre.tolist()
    box["center"] = (centre + u * (dist - _point_distance(box, k))).tolist()
    return box


def _pick(rng, mix: dict) -> str:
    kinds = list(mix)
    return kinds[int(rng.choice(len(kinds), p=np.asarray([mix[c] for c in kinds]) / sum(mix.values())))]


def _local_clutter(rng, task: Task, layout: Layout) -> list[dict]:
    """Dense clutter 0.5-4 cm from k in directions spread over the whole sphere (no side preferred)."""
    n = int(rng.integers(LOCAL_COUNT[0], LOCAL_COUNT[1] + 1))
    dirs = _fibonacci_sphere(n) @ _random_rotation(rng).T
    out = []
    for u0 in dirs:
        for _ in range(8):
            u = unit(u0 + rng.normal(0.0, 0.15, 3))
            ob = _local_obstacle(rng, _pick(rng, LOCAL_MIX[layout]), task.k, u, rng.uniform(*LOCAL_DISTANCE))
            if protected_ok(ob, task):
                out.append(ob)
                break
    return out


def sector_coverage(obstacles: list[dict], k: np.ndarray, v_b1: np.ndarray, radius: float = NEAR_RADIUS,
                    sectors: int = SECTORS) -> int:
    """In how many of `sectors` equal sectors of the approach circle around v_b1 (the plane through k
    orthogonal to it) some obstacle has its point nearest to k within `radius` of k. obstacles: contract
    dicts; k, v_b1: (3,)."""
    e1, e2 = orthonormal(unit(v_b1))
    hit = set()
    for ob in obstacles:
        p = closest_point(ob, k) - k
        dist = float(np.linalg.norm(p))
        if dist > radius or dist < 1e-9:
            continue
        if abs(float(np.dot(p, v_b1))) > 0.8 * dist:  # straight above or below k: no approach blocked
            continue
        ang = math.atan2(float(np.dot(p, e2)), float(np.dot(p, e1))) % (2 * math.pi)
        hit.add(int(ang / (2 * math.pi / sectors)) % sectors)
    return len(hit)


def _regime_obstacles(rng, regime: Regime, layout: Layout, task: Task, draw: LayoutDraw) -> list[dict]:
    parent = [ob for ob in draw.parent if protected_ok(ob, task, parent=True)]
    rest = [ob for ob in draw.obstacles if protected_ok(ob, task)]
    if regime is Regime.simple:
        rest = [ob for ob in rest if _point_distance(ob, task.k) >= SIMPLE_CLEAR]
    else:
        rest += _local_clutter(rng, task, layout)
    kept = parent + [ob for ob in rest if _point_distance(ob, task.k) <= FAR_CUTOFF]
    if regime is Regime.complex and sector_coverage(kept, task.k, task.v_b1) < SECTORS:
        raise Rejected(Rejection.sparse_clutter)
    return kept


def approach_angles_deg(k, z_tool) -> tuple[float, float]:
    """Angle (deg) between the direction the tool comes from (-z_tool) and the horizontal direction from
    k to the robot base, in 3-D and seen from above (horizontal projections). (3,), (3,) -> (3-D, azimuth)"""
    h = unit([-k[0], -k[1], 0.0])
    back = -np.asarray(z_tool, float)
    flat = np.array([back[0], back[1], 0.0])
    az = math.degrees(math.acos(float(np.clip(np.dot(unit(flat), h), -1, 1)))) if np.linalg.norm(flat) > 1e-9 \
        else 90.0
    return math.degrees(math.acos(float(np.clip(np.dot(back, h), -1, 1)))), az


# -- scene dicts ----------------------------------------------------------------------------------

def scene_dict(scene_id: str, robot: str, q0, task: Task, main: dict, obstacles: list[dict],
               extra: dict | None = None) -> dict:
    d = {"format": SCENE_FORMAT, "id": scene_id, "robot": robot, "start_joints": list(map(float, q0)),
         **task.fields(main), "obstacles": obstacles}
    if extra is not None:
        d["generator"] = extra
    return d


def round_floats(obj):
    if isinstance(obj, float):
        r = round(obj, DECIMALS)
        return 0.0 if r == 0 else r
    if isinstance(obj, dict):
        return {k: round_floats(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [round_floats(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return round_floats(obj.tolist())
    if isinstance(obj, np.floating):
        return round_floats(float(obj))
    return obj


def start_pose(rng, spec, home=None) -> np.ndarray:
    """`home` (dof,) (default: the robot's ready pose) plus U(-START_NOISE, START_NOISE) per joint, inside the limits."""
    home = READY.get(spec.name, spec.rest) if home is None else home
    q = np.asarray(home, float) + rng.uniform(-START_NOISE, START_NOISE, spec.dof)
    return np.clip(q, spec.lower_array + 0.01, spec.upper_array - 0.01)


def _start_clear(world, q0) -> list[int]:
    """Indices (into scene.obstacles) of the obstacles within START_CLEARANCE of the robot at q0;
    Rejected when the main branch is."""
    index = {b: i - 1 for i, b in enumerate(world.obstacle_bodies)}  # the main branch is body 0 -> -1
    bad = {index[body] for _, body in world.contacts(q0, START_CLEARANCE)}
    if -1 in bad:
        raise Rejected(Rejection.start_collision, "main branch at the start")
    return sorted(bad)


# -- cutting configurations ---------------------------------------------------------------------------

def _approach_grid(rng) -> list[tuple[float, float]]:
    """(approach angle about v_b1, roll) pairs over the whole circle, in a random order."""
    t0, p0 = rng.uniform(0, 2 * math.pi / APPROACHES), rng.uniform(0, 2 * math.pi / ROLLS)
    grid = [(t0 + i * 2 * math.pi / APPROACHES, p0 + j * 2 * math.pi / ROLLS)
            for i in range(APPROACHES) for j in range(ROLLS)]
    return [grid[i] for i in rng.permutation(len(grid))]


def _valid(world, q) -> bool:
    return world.spec.within_limits(q) and not world.in_collision(q, PLAN_MARGIN)


def _is_cut(world, q) -> bool:
    pose = world.fk(q)
    return (float(np.linalg.norm(pose.position - world.scene.k)) <= CUT_DELTA
            and abs(float(np.dot(pose.z, world.scene.v_b1))) <= CUT_EPSILON)


def cutting_goals(world, rng) -> list[np.ndarray]:
    """Up to MAX_GOALS valid cutting configurations (7,), from approaches all around v_b1."""
    from service.baselines.ompl_planners import cutting_quaternion, hand_proxy
    from service.scene.frames import scene_frame

    scene, spec = world.scene, world.spec
    frame = scene_frame(scene)
    proxy = hand_proxy(world)
    bodies = frozenset(world.obstacle_bodies)
    start, rest = np.asarray(scene.start_joints, float), np.asarray(spec.rest, float)
    goals: list[np.ndarray] = []
    try:
        for theta, psi in _approach_grid(rng):
            if len(goals) >= MAX_GOALS:
                break
            quat = cutting_quaternion(frame, theta, psi)
            random_seed = rng.uniform(spec.lower_array, spec.upper_array)
            if proxy.touches(scene.k, quat, bodies, PLAN_MARGIN):
                continue
            for seed_q in (start, rest, random_seed):
                sol = world.ik(scene.k, quat, seed=seed_q, refinements=IK_REFINEMENTS)
                if (sol.success and _is_cut(world, sol.q) and _valid(world, sol.q)
                        and not any(np.linalg.norm(sol.q - g) < GOAL_SEPARATION for g in goals)):
                    goals.append(sol.q)
                    break
    finally:
        proxy.park()
    return goals


# -- solvability --------------------------------------------------------------------------------------

class _Exhausted(Exception):
    """The planner checked PLAN_CHECKS configurations without a solution."""


def _motion_free(world, q0, q1, counter: list[int] | None = None) -> bool:
    """The checker's configurations of q0 -> q1 (q0 excluded), coarse to fine, PLAN_MARGIN clear."""
    from service.sim.world import bisection_order, interpolate

    qs = interpolate(q0, q1)
    for i in bisection_order(len(qs) - 1):
        if counter is not None:
            counter[0] += 1
            if counter[0] > PLAN_CHECKS:
                raise _Exhausted
        if not _valid(world, qs[i]):
            return False
    return True


def shortcut(path: np.ndarray, free: Callable[[np.ndarray, np.ndarray], bool]) -> np.ndarray:
    """Greedy shortcut: from each kept waypoint jump to the farthest later one a free straight motion
    reaches, trying the last, then halving the jump. Deterministic. (n, 7) -> (m, 7), m <= n."""
    out, i, n = [path[0]], 0, len(path)
    while i < n - 1:
        j = n - 1
        while j > i + 1 and not free(path[i], path[j]):
            j = i + (j - i) // 2
        out.append(path[j])
        i = j
    return np.asarray(out)


def _rrt_connect(world, start: np.ndarray, goals: list[np.ndarray], ompl_seed: int) -> np.ndarray | None:
    """RRT-Connect from start to the goal set, ended by a count of checked configurations. -> (n, 7)"""
    from service.baselines.ompl_planners import _ompl

    ob, og, ou = _ompl()
    spec = world.spec
    dof = spec.dof
    space = ob.RealVectorStateSpace(dof)
    bounds = ob.RealVectorBounds(dof)
    for j in range(dof):
        bounds.setLow(j, float(spec.lower_array[j]))
        bounds.setHigh(j, float(spec.upper_array[j]))
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)
    si = ss.getSpaceInformation()
    counter = [0]

    def as_array(s) -> np.ndarray:
        return np.fromiter((s[j] for j in range(dof)), float, dof)

    def state_valid(s) -> bool:
        counter[0] += 1
        if counter[0] > PLAN_CHECKS:
            raise _Exhausted
        return _valid(world, as_array(s))

    class _Motion(ob.MotionValidator):
        def checkMotion(self, s1, s2) -> bool:  # noqa: N802 (OMPL's name)
            return _motion_free(world, as_array(s1), as_array(s2), counter)

    ss.setStateValidityChecker(state_valid)
    motion = _Motion(si)
    si.setMotionValidator(motion)

    def state(q):
        s = space.allocState()
        for j in range(dof):
            s[j] = float(q[j])
        return s

    ss.setStartState(state(start))
    goal = ob.GoalStates(si)
    for q in goals:
        goal.addState(state(q))
    ss.setGoal(goal)
    # Reseed right before the planner and its sampler exist: their draws then depend on this seed only.
    ou.setLogLevel(ou.LOG_NONE)
    ou.RNG.setSeed(int(ompl_seed))
    ou.setLogLevel(ou.LOG_WARN)
    planner = og.RRTConnect(si)
    planner.setRange(PLAN_RANGE)
    ss.setPlanner(planner)
    ss.setup()
    ptc = ob.PlannerTerminationCondition(lambda: counter[0] >= PLAN_CHECKS)
    try:
        ss.solve(ptc)
    except _Exhausted:
        return None
    if not ss.haveExactSolutionPath():
        return None
    path = ss.getSolutionPath()
    return np.array([as_array(path.getState(i)) for i in range(path.getStateCount())])


def solve(world, rng) -> tuple[np.ndarray, dict]:
    """A witness path (n, 7) from the start to a cutting configuration and how it was found; Rejected."""
    start = np.asarray(world.scene.start_joints, float)
    goals = cutting_goals(world, rng)
    if not goals:
        raise Rejected(Rejection.no_cutting_configuration)
    ompl_seed = int(rng.integers(1, 2**31 - 1))
    for g in sorted(goals, key=lambda g: float(np.linalg.norm(g - start))):
        if _motion_free(world, start, g):
            return np.stack([start, g]), {"method": "direct", "goals": len(goals)}
    raw = _rrt_connect(world, start, goals, ompl_seed)
    if raw is None:
        raise Rejected(Rejection.no_path)
    raw[0] = start
    path = shortcut(shortcut(raw, lambda a, b: _motion_free(world, a, b))[::-1],
                    lambda a, b: _motion_free(world, a, b))[::-1]
    return path, {"method": "ompl:rrtconnect", "goals": len(goals), "ompl_seed": ompl_seed,
                  "raw_waypoints": len(raw)}


# -- verification -------------------------------------------------------------------------------------

def verify(scene: Scene, witness_path) -> str | None:
    """Independent check of a generated scene: None when it passes, else the reason. The start must be
    clear by both collision tests; the witness path must pass the contract's checker with this
    generator's stricter delta and epsilon, ending at the stored cutting configuration."""
    from service.sim.checker import check_plan
    from service.sim.world import World

    q0 = np.asarray(scene.start_joints, float)
    with World(scene) as world:
        if world.in_collision(q0, 0.0) or world.in_contact_exact(q0):
            return "start in collision"
    path = np.asarray(witness_path, float)
    gen = getattr(scene, "generator", None) or {}
    if "cutting_joints" in gen and not np.array_equal(path[-1], np.asarray(gen["cutting_joints"], float)):
        return "witness path does not end at the cutting configuration"
    res = check_plan(scene, path, delta=CUT_DELTA, epsilon=CUT_EPSILON, start_tol=0.0)
    return None if res.success else f"checker: {res.message}"


# -- one scene ----------------------------------------------------------------------------------------

def clear_start(base: dict) -> set[int]:
    """Drop from the rounded scene dict `base`, in place, the obstacles within START_CLEARANCE of the robot at its
    start -> their indices among the obstacles as drawn; Rejected when the main branch is there."""
    from service.sim.world import World

    with World(Scene.model_validate(base)) as world:
        drop = set(_start_clear(world, np.asarray(base["start_joints"])))
    base["obstacles"] = [ob for i, ob in enumerate(base["obstacles"]) if i not in drop]
    return drop


def witnessed(base: dict, rng, extra: dict) -> tuple[dict, Scene, np.ndarray]:
    """Keep the rounded scene dict `base` only where it is solvable: a witness path (`solve`), rounded, written with
    `extra` into the scene's `generator` field, and the written scene verified (`verify`) -> (its dict, its Scene,
    the path (n, dof)); Rejected otherwise."""
    from service.sim.world import World

    with World(Scene.model_validate(base)) as world:
        path, how = solve(world, rng)
    path = np.asarray(round_floats(path))
    data = round_floats({**base, "generator": {**extra, "cutting_joints": path[-1].tolist(),
                                               "witness_path": path.tolist(), "solver": how}})
    scene = Scene.model_validate(data)
    reason = verify(scene, path)
    if reason is not None:
        raise Rejected(Rejection.verification, reason)
    return data, scene, path


def _attempt(rng, regime: Regime, layout: Layout, scene_id: str, robot: str,
             rejections: dict[str, int]) -> GeneratedScene:
    spec = ROBOTS[robot]
    task = _sample_task(rng, layout)
    draw = LAYOUT_BUILDERS[layout](rng, task)
    obstacles = _regime_obstacles(rng, regime, layout, task, draw)
    q0 = start_pose(rng, spec)
    base = round_floats(scene_dict(scene_id, robot, q0, task, draw.main, obstacles))
    drop = clear_start(base)
    if regime is Regime.complex and sector_coverage(base["obstacles"], task.k, task.v_b1) < SECTORS:
        raise Rejected(Rejection.sparse_clutter, "clutter near k stood where the arm starts")
    kinds = dict(sorted(rejections.items()))
    data, scene, path = witnessed(base, rng, {"layout": layout.value, "regime": regime.value,
                                              "start_dropped": len(drop), "rejected": sum(kinds.values()),
                                              "rejections": kinds})
    return GeneratedScene(scene, sum(kinds.values()), path[-1], path, regime, layout, dict(kinds), data)


def generate_scene(rng: np.random.Generator, regime: Regime | str, scene_id: str, robot: str = "panda",
                   layout: Layout | str | None = None) -> GeneratedScene:
    """One verified scene of `regime` (and `layout`, else drawn from `rng`); failed attempts are
    regenerated from the same stream and counted by kind."""
    regime = Regime(regime)
    layout = Layout(layout) if layout is not None else LAYOUTS[int(rng.integers(len(LAYOUTS)))]
    scene, _ = regenerate(lambda rejections: _attempt(rng, regime, layout, scene_id, robot, rejections),
                          MAX_REJECTIONS + 1, scene_id)
    return scene


def regenerate(attempt: Callable[[dict[str, int]], T], tries: int, label: str) -> tuple[T, dict[str, int]]:
    """`attempt(rejections)` until it returns, at most `tries` times, counting each `Rejected` by kind in
    `rejections` (the attempt may record them); -> (its result, the counts). RuntimeError after `tries`."""
    rejections: dict[str, int] = {}
    for _ in range(tries):
        try:
            return attempt(rejections), rejections
        except Rejected as e:
            rejections[e.kind.value] = rejections.get(e.kind.value, 0) + 1
    raise RuntimeError(f"{label}: no valid scene in {tries} tries ({rejections})")


def scene_rng(seed: int, split: str, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(zlib.crc32(split.encode()), int(index))))


def scene_to_json(scene: Scene | dict) -> str:
    """The text written for a scene: sorted keys, floats rounded to `DECIMALS`, trailing newline. Pass the
    rounded dict the scene was validated from (`GeneratedScene.data`) so that the file is exactly what was
    verified (a `Scene` re-dumps box quaternions after normalisation)."""
    data = scene if isinstance(scene, dict) else round_floats(scene.model_dump(mode="json"))
    return json.dumps(data, sort_keys=True, indent=1) + "\n"


# -- the split ----------------------------------------------------------------------------------------

def run_tasks(work: Callable[[tuple], tuple], tasks: list[tuple], workers: int,
              record: Callable[[tuple], None]) -> None:
    """`record(work(task))` for every task, in order: in this process, or in `workers` spawned processes (`work` a
    module-level function; each scene depends on its task alone, so the files are the same either way)."""
    if workers <= 1:
        for t in tasks:
            record(work(t))
        return
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(workers) as pool:
        for res in pool.imap(work, tasks, chunksize=1):
            record(res)


def fresh_dir(d: Path) -> None:
    """`d` created if missing, its scene files (*.json) of an earlier run removed."""
    d.mkdir(parents=True, exist_ok=True)
    for old in d.glob("*.json"):
        old.unlink()


def _work(task: tuple) -> tuple:
    seed, split, index, regime, robot = task
    scene_id = f"{split}-{index:04d}"
    layout = LAYOUTS[index % len(LAYOUTS)]
    g = generate_scene(scene_rng(seed, split, index), regime, scene_id, robot, layout)
    return split, index, scene_id, g.to_json(), g.layout.value, g.rejections, len(g.scene.obstacles)


def generate_split(seed: int = 0, out_dir: str | os.PathLike = "data/scenes-v2", workers: int = 1,
                   splits: list[str] | None = None, progress: Callable[[str], None] | None = None,
                   robot: str = "panda", limit: int | None = None, count: int | None = None) -> dict:
    """Write `out_dir/<split>/<id>.json` for the paper's split and `out_dir/manifest.json`; returns the
    manifest. `splits` restricts the run to some splits, `limit` to the first scenes of each (the
    manifest then lists only those). `count` (>= 1) replaces the paper's number of scenes of every split
    written (all four without `splits`): scene i depends only on (seed, split, i), so a larger count extends a
    split by new scenes behind the same first ones (a training pool larger than the paper's 300,
    `service.agent.sac`)."""
    if count is not None and (int(count) != count or count < 1):
        raise ValueError(f"count must be a whole number >= 1, got {count!r}")
    out = Path(out_dir)
    names = list(SPLITS) if splits is None else list(splits)
    sizes = {s: SPLITS[s][1] if count is None else int(count) for s in names}
    counts = {s: sizes[s] if limit is None else min(limit, sizes[s]) for s in names}
    tasks = [(int(seed), s, i, SPLITS[s][0].value, robot) for s in names for i in range(counts[s])]
    for s in names:
        fresh_dir(out / s)
    stats = {s: {"regime": SPLITS[s][0].value, "count": 0, "rejections": {}, "layouts": {}, "obstacles": 0,
                 "max_rejected": 0} for s in names}
    done = 0

    def record(res):
        nonlocal done
        split, index, scene_id, text, layout, rejections, n_obs = res
        (out / split / f"{scene_id}.json").write_text(text)
        st = stats[split]
        st["count"] += 1
        for kind, n in rejections.items():
            st["rejections"][kind] = st["rejections"].get(kind, 0) + n
        st["layouts"][layout] = st["layouts"].get(layout, 0) + 1
        st["max_rejected"] = max(st["max_rejected"], sum(rejections.values()))
        st["obstacles"] += n_obs
        done += 1
        if progress:
            progress(f"[{done}/{len(tasks)}] {scene_id} {layout} ({sum(rejections.values())} rejected; "
                     f"{split}: {st['count']}/{counts[split]}, {sum(st['rejections'].values())} rejected)")

    run_tasks(_work, tasks, workers, record)
    manifest = {
        "format": FORMAT_MANIFEST,
        "seed": int(seed),
        "robot": robot,
        "parameters": parameters(),
        "splits": {s: {"regime": st["regime"], "count": st["count"], "layouts": dict(sorted(st["layouts"].items())),
                       "rejected": sum(st["rejections"].values()),
                       "rejections": dict(sorted(st["rejections"].items())),
                       "max_rejected_per_scene": st["max_rejected"],
                       "mean_obstacles": round(st["obstacles"] / max(st["count"], 1), 3)}
                   for s, st in stats.items()},
        "total": sum(st["count"] for st in stats.values()),
        "rejected": sum(sum(st["rejections"].values()) for st in stats.values()),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, sort_keys=True, indent=1) + "\n")
    return manifest
