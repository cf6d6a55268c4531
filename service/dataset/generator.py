"""Seeded procedural orchard scenes (a tomato-truss-like picking task) and the paper's split (§4.1).

A scene is built in this order, every random draw from one `numpy.random.Generator`:

1. **Task.** The operation point k is drawn in the Panda's comfortable reach (world x 0.42-0.62 m,
   |y| <= 0.25 m, z 0.32-0.65 m). The peduncle (target branch b1) hangs from a point `a` on the main
   branch's robot-facing surface, 6-10 cm above k and 2.5-4 cm behind it (seen from the robot, leaning
   up to 45 deg sideways; 14-32 deg from vertical), through k down to the fruit top `b`; k lies 30-60 % of the way from `b` to
   `a`. The fruit (r 1.2-3 cm) hangs at `b`. The main branch (b2, r 1-2 cm, within 10 deg of vertical,
   `a` below `b`) passes through the peduncle's upper end.
2. **Start.** The Panda's ready pose (0, -pi/4, 0, -3pi/4, 0, pi/2, pi/4) plus N(0, 0.05 rad) noise.
3. **Cutting configuration.** Approach directions z_tool orthogonal to v_b1 are tried from the robot
   side outwards (azimuth phi about v_b1 of 0, +-20, +-40, +-60 deg from -x of T_k, jittered), each with
   8 rolls about z_tool in a random order, IK seeded from the start, the robot's rest pose and random
   configurations (`World.ik`). A candidate must be within joint limits, 3 mm clear of the main branch,
   put the tool within 1 cm of k with |z_tool . v_b1| <= 0.1, and have a **witness path**: start ->
   pre-cut pose 12 cm back along the approach -> 5 cm back -> cut, every straight joint segment
   collision-free (0.01 rad steps). The first that passes is kept.
4. **Clutter** (spheres = neighbouring fruits r 1-3 cm, thin boxes = leaves with half thickness 1 mm,
   capsules = twigs r 3-10 mm), kept 4 mm clear of the fruit and the peduncle.
   - simple: 3-12 obstacles whose surface is 0.10-0.25 m from k;
   - complex: 15-40 obstacles drawn, 80-95 % of them with their surface 0.5-3.5 cm from k (three
     quarters of those on the robot-facing side, T_k x > 0; smaller leaves, twigs 3-8 cm long), the rest
     3-7 cm away. After carving 7-40 remain (mean ~22).
   Candidates that come within a regime margin (complex 3-8 mm, simple 1 cm) of the robot anywhere on
   the witness path (at its 0.01 rad interpolation, the start included) are dropped ("carved"): what is
   left around k is a hand-shaped gap, i.e. a narrow passage, and the scene is solvable by construction.
   A complex scene must keep at least `COMPLEX_MIN_NEAR` obstacles within 5 cm of k on the robot side.
5. **Verification on the rounded scene.** The scene and the joint vectors are rounded to 6 decimals (the
   JSON that is written), re-validated with `Scene`, loaded into a fresh `World` and checked: start
   collision-free (`in_collision` and the contract's `getClosestPoints` test), cutting configuration
   within limits, collision-free at margin 0, tool within 1 cm of k and |z_tool . v_b1| <= 0.1, and the
   witness path collision-free. Any failure (in step 3, 4 or 5) regenerates the whole scene from the same
   random stream and counts one rejection.

The written scene carries an optional `generator` field (the contract allows extensions): the regime,
the verified cutting configuration, the witness path and the rejection count.

The split (`generate_split`): 400 simple + 200 complex scenes; `train` 300 simple, `experience` 100
complex, `test-simple` 100, `test-complex` 100; scene `i` of split `s` is seeded from
`SeedSequence(seed, spawn_key=(crc32(s), i))`, so a split is bit-identical on rerun whatever the number
of workers.
"""
from __future__ import annotations

import enum
import json
import math
import os
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from service.scene.features import _segment_segment_dist2
from service.scene.geometry import matrix_to_quat, quat_to_matrix
from service.scene.models import SCENE_FORMAT, Scene
from service.scene.robots import ROBOTS

FORMAT_MANIFEST = "pickbrain.scenes-manifest/1"
DECIMALS = 6

READY = {"panda": (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)}
START_NOISE = 0.05
K_BOX = ((0.42, 0.62), (-0.25, 0.25), (0.32, 0.65))
CUT_DELTA = 0.01
CUT_EPSILON = 0.1
CUT_CLEARANCE = 0.003
"""Clearance (m) kept from the main branch by the cutting configuration and witness path."""
RETREATS = (0.12, 0.05)
"""Witness path waypoints: pre-cut poses this far (m) back along the approach axis."""
PROTECT_CLEARANCE = 0.004
COMPLEX_MIN_NEAR = 5
NEAR_RADIUS = 0.05
MAX_REJECTIONS = 200


class Regime(str, enum.Enum):
    simple = "simple"
    complex = "complex"


SPLITS: dict[str, tuple[Regime, int]] = {
    "train": (Regime.simple, 300),
    "experience": (Regime.complex, 100),
    "test-simple": (Regime.simple, 100),
    "test-complex": (Regime.complex, 100),
}

REGIME_PARAMS = {
    Regime.simple: {"count": (3, 12), "near_share": (0.0, 0.0), "far_distance": (0.10, 0.25),
                    "near_distance": None, "robot_side": 0.0, "carve_margin": (0.01, 0.01),
                    "mix": {"sphere": 0.3, "box": 0.45, "capsule": 0.25}, "pool_factor": 1.5},
    Regime.complex: {"count": (15, 40), "near_share": (0.8, 0.95), "far_distance": (0.03, 0.07),
                     "near_distance": (0.005, 0.035), "robot_side": 0.75, "carve_margin": (0.003, 0.008),
                     "mix": {"sphere": 0.4, "box": 0.4, "capsule": 0.2}, "pool_factor": 2.0},
}


def parameters() -> dict:
    """Generator parameters as recorded in the manifest."""
    def conv(v):
        if isinstance(v, dict):
            return {str(getattr(k, "value", k)): conv(x) for k, x in v.items()}
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        return v
    return conv({
        "k_box": K_BOX, "start_noise": START_NOISE, "cut_delta": CUT_DELTA, "cut_epsilon": CUT_EPSILON,
        "cut_clearance": CUT_CLEARANCE, "retreats": RETREATS, "protect_clearance": PROTECT_CLEARANCE,
        "complex_min_near": COMPLEX_MIN_NEAR, "near_radius": NEAR_RADIUS, "decimals": DECIMALS,
        "twig_length": TWIG_LENGTH, "leaf_half_extents": LEAF_HALF,
        "regimes": REGIME_PARAMS, "splits": {k: [r.value, n] for k, (r, n) in SPLITS.items()},
    })


@dataclass(frozen=True)
class GeneratedScene:
    scene: Scene
    rejected: int
    """Whole-scene regenerations before this one passed."""
    cutting_q: np.ndarray
    """(7,) verified cutting configuration (rounded as written)."""
    witness_path: np.ndarray | None = None
    """(n, 7) collision-free joint path from start_joints to cutting_q (rounded as written)."""
    regime: Regime | None = None
    carved: int = 0
    """Clutter candidates dropped because they came too near the robot on the witness path."""
    data: dict | None = None
    """The rounded scene exactly as written (what `scene` was validated and verified from)."""

    def to_json(self) -> str:
        return scene_to_json(self.data if self.data is not None else self.scene)


class _Reject(Exception):
    pass


# -- small geometry -----------------------------------------------------------------------------------

def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _rot_z(v: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def _random_quat(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _point_distance(prim: dict, p: np.ndarray) -> float:
    """Distance from point p to the obstacle's surface (negative inside)."""
    if prim["kind"] == "sphere":
        return float(np.linalg.norm(p - np.asarray(prim["center"])) - prim["radius"])
    if prim["kind"] == "capsule":
        a, b = np.asarray(prim["a"]), np.asarray(prim["b"])
        e = b - a
        t = float(np.clip(np.dot(p - a, e) / np.dot(e, e), 0, 1))
        return float(np.linalg.norm(p - (a + t * e)) - prim["radius"])
    rot = quat_to_matrix(np.asarray(prim["quaternion"]))
    q = np.abs((p - np.asarray(prim["center"])) @ rot) - np.asarray(prim["half_extents"])
    return float(np.linalg.norm(np.maximum(q, 0)) + min(float(q.max()), 0.0))


def _segment_distance(prim: dict, a: np.ndarray, b: np.ndarray, radius: float) -> float:
    """Distance between a capsule (a, b, radius) and the obstacle (sampled for boxes)."""
    if prim["kind"] == "capsule":
        pa, pb = np.asarray(prim["a"]), np.asarray(prim["b"])
        d2 = _segment_segment_dist2(a[None], (b - a)[None], pa[None], (pb - pa)[None])[0]
        return float(math.sqrt(max(d2, 0.0)) - prim["radius"] - radius)
    n = max(2, int(np.linalg.norm(b - a) / 0.002) + 1)
    return min(_point_distance(prim, a + t * (b - a)) for t in np.linspace(0, 1, n)) - radius


# -- the task -----------------------------------------------------------------------------------------

def _sample_task(rng) -> dict:
    k = np.array([rng.uniform(*K_BOX[0]), rng.uniform(*K_BOX[1]), rng.uniform(*K_BOX[2])])
    u = _unit([-k[0], -k[1], 0.0])                       # horizontal, toward the robot base
    h = _rot_z(u, rng.uniform(-math.pi / 4, math.pi / 4))  # the peduncle's lean, seen from above
    a = k + np.array([0.0, 0.0, rng.uniform(0.06, 0.10)]) - rng.uniform(0.025, 0.04) * h
    v_b1 = _unit(k - a)
    t = rng.uniform(0.3, 0.6)                            # k's share of the way from b to a
    length = float(np.linalg.norm(k - a)) / (1.0 - t)
    b = a + length * v_b1
    r_f = rng.uniform(0.012, 0.03)
    fruit = b + r_f * v_b1
    r_mb = rng.uniform(0.01, 0.02)
    tilt, az = rng.uniform(0.0, math.radians(10)), rng.uniform(-math.pi, math.pi)
    v_b2 = _unit([math.tan(tilt) * math.cos(az), math.tan(tilt) * math.sin(az), 1.0])
    n = h - np.dot(h, v_b2) * v_b2
    c = a - r_mb * _unit(n)                              # `a` on the main branch's robot-facing surface
    mb_a = c - rng.uniform(0.15, 0.3) * v_b2
    mb_b = c + rng.uniform(0.1, 0.25) * v_b2
    return {
        "fruit": {"center": fruit.tolist(), "radius": float(r_f)},
        "operation_point": k.tolist(),
        "target_branch": {"a": a.tolist(), "b": b.tolist(), "radius": 0.002},
        "main_branch": {"a": mb_a.tolist(), "b": mb_b.tolist(), "radius": float(r_mb)},
    }


def _start(rng, spec) -> np.ndarray:
    q = np.asarray(READY.get(spec.name, spec.rest), float) + rng.normal(0.0, START_NOISE, spec.dof)
    return np.clip(q, spec.lower_array + 0.01, spec.upper_array - 0.01)


def _scene_dict(scene_id: str, robot: str, q0, task: dict, obstacles: list[dict], extra: dict | None = None) -> dict:
    d = {"format": SCENE_FORMAT, "id": scene_id, "robot": robot, "start_joints": list(map(float, q0)),
         **task, "obstacles": obstacles}
    if extra is not None:
        d["generator"] = extra
    return d


def _round(obj):
    if isinstance(obj, float):
        r = round(obj, DECIMALS)
        return 0.0 if r == 0 else r
    if isinstance(obj, dict):
        return {k: _round(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_round(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _round(obj.tolist())
    if isinstance(obj, np.floating):
        return _round(float(obj))
    return obj


# -- cutting configuration ----------------------------------------------------------------------------

def _cut_orientations(frame, rng):
    x, y = frame.rotation[:, 0], frame.rotation[:, 1]
    v = frame.rotation[:, 2]
    rolls = rng.permutation(8) * (math.pi / 4) + rng.uniform(-0.2, 0.2)
    for phi_deg in (0, 20, -20, 40, -40, 60, -60):
        phi = math.radians(phi_deg) + rng.uniform(-0.08, 0.08)
        z = -(math.cos(phi) * x + math.sin(phi) * y)
        w = np.cross(z, v)
        for psi in rolls:
            xt = math.cos(psi) * v + math.sin(psi) * w
            yield z, matrix_to_quat(np.stack([xt, np.cross(z, xt), z], axis=1))


def _cut_ok(world, q, k, v_b1, margin: float) -> bool:
    if not world.spec.within_limits(q) or world.in_collision(q, margin):
        return False
    pose = world.fk(q)
    return (float(np.linalg.norm(pose.position - k)) <= CUT_DELTA
            and abs(float(np.dot(pose.z, v_b1))) <= CUT_EPSILON)


def _find_cut(world, q0, rng, max_attempts: int = 160):
    """(cutting q, witness path) against the main branch, or _Reject."""
    from service.scene.frames import scene_frame

    scene, spec = world.scene, world.spec
    frame = scene_frame(scene)
    k, v_b1 = scene.k, scene.v_b1
    orientations = list(_cut_orientations(frame, rng))
    randoms = [rng.uniform(spec.lower_array, spec.upper_array) for _ in range(2)]
    attempts = 0
    for seeds in ([q0, np.asarray(spec.rest, float)], randoms):
        for z, quat in orientations:
            for seed in seeds:
                attempts += 1
                if attempts > max_attempts:
                    raise _Reject("no cutting configuration")
                sol = world.ik(k, quat, seed=seed)
                if not sol.success or not _cut_ok(world, sol.q, k, v_b1, CUT_CLEARANCE):
                    continue
                path = [sol.q]
                for back in sorted(RETREATS):
                    s = world.ik(k - back * z, quat, seed=path[-1])
                    if not s.success or world.in_collision(s.q, CUT_CLEARANCE):
                        break
                    path.append(s.q)
                else:
                    path.append(np.asarray(q0, float))
                    path = path[::-1]
                    if all(world.motion_free(path[i], path[i + 1], margin=CUT_CLEARANCE)
                           for i in range(len(path) - 1)):
                        return sol.q, np.asarray(path)
    raise _Reject("no cutting configuration")


# -- clutter ------------------------------------------------------------------------------------------

def _pick(rng, mix: dict) -> str:
    kinds = list(mix)
    return kinds[int(rng.choice(len(kinds), p=np.asarray([mix[c] for c in kinds]) / sum(mix.values())))]


TWIG_LENGTH = {"near": (0.03, 0.08), "far": (0.05, 0.2)}
LEAF_HALF = {"near": ((0.01, 0.025), (0.006, 0.015)), "far": ((0.012, 0.035), (0.008, 0.02))}


def _sample_obstacle(rng, kind: str, k: np.ndarray, rot: np.ndarray, dist: float, robot_side: float,
                     size: str = "far") -> dict:
    """An obstacle whose surface is about `dist` from k, in a random direction (T_k x > 0 preferred with
    probability `robot_side` when the draw falls on the far side)."""
    u = _unit(rng.normal(size=3))
    if u[0] < 0 and rng.random() < robot_side:
        u[0] = -u[0]
    u = rot @ u
    if kind == "sphere":
        r = rng.uniform(0.01, 0.03)
        return {"kind": "sphere", "center": (k + u * (dist + r)).tolist(), "radius": float(r)}
    if kind == "capsule":
        r = rng.uniform(0.003, 0.01)
        p = k + u * (dist + r)
        w = np.cross(u, _unit(rng.normal(size=3)))
        w = _unit(w)
        length = rng.uniform(*TWIG_LENGTH[size])
        s = rng.uniform(-0.4, 0.4) * length
        return {"kind": "capsule", "a": (p - (length / 2 + s) * w).tolist(),
                "b": (p + (length / 2 - s) * w).tolist(), "radius": float(r)}
    he = [rng.uniform(*LEAF_HALF[size][0]), rng.uniform(*LEAF_HALF[size][1]), 0.001]
    q = _random_quat(rng)
    box = {"kind": "box", "center": [0.0, 0.0, 0.0], "half_extents": he, "quaternion": q.tolist()}
    # Put the leaf's nearest point about `dist` from k along u.
    centre = k + u * (dist + he[0])
    box["center"] = centre.tolist()
    gap = _point_distance(box, k)
    box["center"] = (centre + u * (dist - gap)).tolist()
    return box


def _protected_ok(ob: dict, task: dict, regime: Regime, k: np.ndarray) -> bool:
    fr = task["fruit"]
    if _point_distance(ob, np.asarray(fr["center"])) - fr["radius"] < PROTECT_CLEARANCE:
        return False
    tb = task["target_branch"]
    if _segment_distance(ob, np.asarray(tb["a"]), np.asarray(tb["b"]), tb["radius"]) < PROTECT_CLEARANCE:
        return False
    if regime is Regime.simple and _point_distance(ob, k) < REGIME_PARAMS[Regime.simple]["far_distance"][0]:
        return False
    return True


def _clutter_pool(rng, regime: Regime, task: dict, frame) -> tuple[list[dict], int]:
    prm = REGIME_PARAMS[regime]
    k = np.asarray(task["operation_point"])
    n = int(rng.integers(prm["count"][0], prm["count"][1] + 1))
    n_near = int(round(rng.uniform(*prm["near_share"]) * n))
    pool: list[dict] = []
    for i in range(int(math.ceil(n * prm["pool_factor"]))):
        near = i < math.ceil(n_near * prm["pool_factor"])
        for _ in range(20):
            kind = _pick(rng, prm["mix"])
            dist = rng.uniform(*(prm["near_distance"] if near else prm["far_distance"]))
            ob = _sample_obstacle(rng, kind, k, frame.rotation, dist, prm["robot_side"] if near else 0.0,
                                  "near" if near else "far")
            if _protected_ok(ob, task, regime, k):
                pool.append(ob)
                break
    return pool, n


def _carve(world, path: np.ndarray, margin: float) -> set[int]:
    """Indices of the world's scene obstacles within `margin` of the robot anywhere along `path`."""
    from service.sim.world import interpolate

    body_index = {b: i for i, b in enumerate(world.obstacle_bodies[1:])}
    bad: set[int] = set()
    configs = [path[0]] + [q for i in range(len(path) - 1) for q in interpolate(path[i], path[i + 1])[1:]]
    c = world.client
    for q in configs:
        world.robot.set(q)
        c.performCollisionDetection()
        for cp in c.getContactPoints(bodyA=world.robot.body):
            if cp[8] <= margin and cp[2] in body_index:
                bad.add(body_index[cp[2]])
    return bad


def _near_robot_side(ob: dict, k: np.ndarray, frame) -> bool:
    if _point_distance(ob, k) > NEAR_RADIUS:
        return False
    centre = np.asarray(ob["center"]) if "center" in ob else (np.asarray(ob["a"]) + np.asarray(ob["b"])) / 2
    return float(frame.point_to_local(centre)[0]) > 0.0


# -- verification -------------------------------------------------------------------------------------

def verify(scene: Scene, cutting_q, witness_path=None) -> str | None:
    """Independent check of a generated scene: None when it passes, else the reason."""
    from service.sim.world import World

    with World(scene) as world:
        q0 = np.asarray(scene.start_joints, float)
        if world.in_collision(q0, 0.0) or world.in_contact_exact(q0):
            return "start in collision"
        q = np.asarray(cutting_q, float)
        if not world.spec.within_limits(q):
            return "cutting configuration outside joint limits"
        if world.in_collision(q, 0.0) or world.in_contact_exact(q):
            return "cutting configuration in collision"
        pose = world.fk(q)
        if float(np.linalg.norm(pose.position - scene.k)) > CUT_DELTA:
            return "tool not within delta of k"
        if abs(float(np.dot(pose.z, scene.v_b1))) > CUT_EPSILON:
            return "cutting posture violated"
        if witness_path is not None:
            path = np.asarray(witness_path, float)
            if np.max(np.abs(path[0] - q0)) > 1e-9 or np.max(np.abs(path[-1] - q)) > 1e-9:
                return "witness path does not join start and cut"
            if not all(world.spec.within_limits(p) for p in path):
                return "witness path outside joint limits"
            if not all(world.motion_free(path[i], path[i + 1]) for i in range(len(path) - 1)):
                return "witness path in collision"
    return None


# -- one scene ----------------------------------------------------------------------------------------

def _attempt(rng, regime: Regime, scene_id: str, robot: str, rejected: int) -> GeneratedScene:
    from service.scene.frames import scene_frame
    from service.sim.world import World

    spec = ROBOTS[robot]
    task = _sample_task(rng)
    q0 = _start(rng, spec)
    bare = Scene.model_validate(_scene_dict(scene_id, robot, q0, task, []))
    frame = scene_frame(bare)
    k = bare.k
    with World(bare) as world:
        if world.in_collision(q0, CUT_CLEARANCE):
            raise _Reject("start touches the main branch")
        cut_q, path = _find_cut(world, q0, rng)
    prm = REGIME_PARAMS[regime]
    obstacles: list[dict] = []
    carved = 0
    for _ in range(3):
        pool, n = _clutter_pool(rng, regime, task, frame)
        margin = rng.uniform(*prm["carve_margin"])
        with World(Scene.model_validate(_scene_dict(scene_id, robot, q0, task, pool))) as world:
            bad = _carve(world, path, margin)
        kept = [ob for i, ob in enumerate(pool) if i not in bad][:n]
        carved = len(bad)
        if regime is Regime.simple or sum(_near_robot_side(ob, k, frame) for ob in kept) >= COMPLEX_MIN_NEAR:
            obstacles = kept
            break
    else:
        raise _Reject("too few obstacles near k")
    extra = {"regime": regime.value, "cutting_joints": cut_q, "witness_path": path, "rejected": rejected}
    data = _round(_scene_dict(scene_id, robot, q0, task, obstacles, extra))
    scene = Scene.model_validate(data)
    cut_r = np.asarray(data["generator"]["cutting_joints"])
    path_r = np.asarray(data["generator"]["witness_path"])
    reason = verify(scene, cut_r, path_r)
    if reason is not None:
        raise _Reject(reason)
    return GeneratedScene(scene, rejected, cut_r, path_r, regime, carved, data)


def generate_scene(rng: np.random.Generator, regime: Regime | str, scene_id: str, robot: str = "panda") -> GeneratedScene:
    """One verified scene of `regime`; failed attempts are regenerated from the same stream and counted."""
    regime = Regime(regime)
    for rejected in range(MAX_REJECTIONS + 1):
        try:
            return _attempt(rng, regime, scene_id, robot, rejected)
        except _Reject:
            continue
    raise RuntimeError(f"{scene_id}: no valid scene after {MAX_REJECTIONS} rejections")


def scene_rng(seed: int, split: str, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(zlib.crc32(split.encode()), int(index))))


def scene_to_json(scene: Scene | dict) -> str:
    """The text written for a scene: sorted keys, floats rounded to `DECIMALS`, trailing newline. Pass the
    rounded dict the scene was validated from (`GeneratedScene.data`) so that the file is exactly what was
    verified (a `Scene` re-dumps box quaternions after normalisation)."""
    data = scene if isinstance(scene, dict) else _round(scene.model_dump(mode="json"))
    return json.dumps(data, sort_keys=True, indent=1) + "\n"


# -- the split ----------------------------------------------------------------------------------------

def _work(task: tuple) -> tuple:
    seed, split, index, regime, robot = task
    scene_id = f"{split}-{index:04d}"
    g = generate_scene(scene_rng(seed, split, index), regime, scene_id, robot)
    return split, index, scene_id, g.to_json(), g.rejected, g.carved, len(g.scene.obstacles)


def generate_split(seed: int = 0, out_dir: str | os.PathLike = "data/scenes", workers: int = 2,
                   splits: list[str] | None = None, progress: Callable[[str], None] | None = None,
                   robot: str = "panda") -> dict:
    """Write `out_dir/<split>/<id>.json` for the paper's split and `out_dir/manifest.json`; returns the
    manifest. `splits` restricts the run to some splits (the manifest then lists only those)."""
    out = Path(out_dir)
    names = list(SPLITS) if splits is None else list(splits)
    tasks = [(int(seed), s, i, SPLITS[s][0].value, robot) for s in names for i in range(SPLITS[s][1])]
    for s in names:
        d = out / s
        d.mkdir(parents=True, exist_ok=True)
        for old in d.glob("*.json"):
            old.unlink()
    stats = {s: {"regime": SPLITS[s][0].value, "count": 0, "rejected": 0, "carved": 0, "obstacles": 0,
                 "max_rejected": 0} for s in names}
    done = 0

    def record(res):
        nonlocal done
        split, index, scene_id, text, rejected, carved, n_obs = res
        (out / split / f"{scene_id}.json").write_text(text)
        st = stats[split]
        st["count"] += 1
        st["rejected"] += rejected
        st["max_rejected"] = max(st["max_rejected"], rejected)
        st["carved"] += carved
        st["obstacles"] += n_obs
        done += 1
        if progress and (done % 25 == 0 or done == len(tasks) or index == SPLITS[split][1] - 1):
            progress(f"[{done}/{len(tasks)}] {scene_id} ({split}: {st['count']}/{SPLITS[split][1]}, "
                     f"{st['rejected']} rejected)")

    if workers <= 1:
        for t in tasks:
            record(_work(t))
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers) as pool:
            for res in pool.imap(_work, tasks, chunksize=1):
                record(res)
    manifest = {
        "format": FORMAT_MANIFEST,
        "seed": int(seed),
        "robot": robot,
        "parameters": parameters(),
        "splits": {s: {"regime": st["regime"], "count": st["count"], "rejected": st["rejected"],
                       "max_rejected_per_scene": st["max_rejected"], "carved_candidates": st["carved"],
                       "mean_obstacles": round(st["obstacles"] / max(st["count"], 1), 3)}
                   for s, st in stats.items()},
        "total": sum(st["count"] for st in stats.values()),
        "rejected": sum(st["rejected"] for st in stats.values()),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, sort_keys=True, indent=1) + "\n")
    return manifest
