"""Scene features of the paper's §2 and §3.1.3 (pure geometry over NumPy; no simulator).

What is computed, for a scene with operation point k and target frame T_k (`service.scene.frames`):

- **p_obs** (§2, "p_obs = V_obs / V_Z"): the share of the cube Z (side `R_CUBE`, centred at k, axes = T_k
  axes) occupied by the union of the obstacles and the main branch (the fruit and the target branch are
  not obstacles). Estimated by deterministic sampling: the cube is cut into `N_VOXEL`^3 equal voxels and a
  voxel counts as occupied when its centre lies inside any obstacle. Each obstacle is only tested on the
  voxels inside its axis-aligned (T_k) bounding box, so hundreds of obstacles stay cheap.
- **M_grid** (§2): Z0 is the robot-facing half of Z (T_k x >= 0; T_k x points toward the robot base).
  From its outer face (x = +R_CUBE/2) an `M_GRID` x `M_GRID` array of parallel rays is emitted along -x,
  one through the centre of each face cell (rows = T_k z from -r/2 to +r/2, columns = T_k y from -r/2
  to +r/2). A ray marks its cell when it meets an obstacle within distance `R0` of the face, i.e. when the
  segment x in [r/2 - R0, r/2] intersects the obstacle. Intersections are **analytic** (exact): sphere =
  point-to-segment distance <= radius, capsule = segment-to-segment distance <= radius, box = slab test in
  the box frame. Obstacles are not clipped to the cube's y/z extent: a ray only exists inside the face.
- **d_ave** (§2): mean Manhattan distance, in cells, from k's cell (the grid centre; `M_GRID` is odd) to
  the marked cells; `inf` when no cell is marked.
- **Hu moments** (§3.1.3) of M_grid: `cv2.moments(grid, binaryImage=True)` then `cv2.HuMoments`, log-scaled
  as `-sign(h) * log10(|h| + HU_EPS)`. `HU_EPS` = 1e-12 keeps an empty grid (all moments 0 -> all 0) and
  vanishing moments finite and bounded by 12 in magnitude; moments below ~1e-12 are noise for a
  31 x 31 binary grid anyway.
- **Clearance fan** (this project's observation extension, `service.agent.observation`; not in the paper):
  free length along `FAN_AZIMUTHS` x `len(FAN_HEIGHTS)` rays that leave the axis of v_b1 near k
  orthogonally to it, i.e. along the cutting approaches the demonstrator chooses among. Sampled every
  `FAN_STEP` against obstacles inflated by FAN_STEP / 2, so a thin wire cannot slip between two samples.
- **Complexity rule** (§2): complex iff `p_obs > P_THRESHOLD and d_ave < GAMMA_THRESHOLD`.

Constants (chosen against the procedural generator `service.dataset.generator`, whose simple regime keeps
clutter >= 0.1 m from k and whose complex regime packs clutter within a few cm of k; see `pickbrain scenes
stats` for the resulting per-split distributions):

- `R_CUBE` = 0.15 m: large enough to hold the hand's final approach (the Panda hand is ~0.2 m wide,
  fingers ~5 cm) and a truss of neighbouring fruits, small enough that thin leaves and twigs near k still
  register in p_obs (a 2 mm-thick 6 x 4 cm leaf is ~0.14 % of Z; a 2.5 cm-radius fruit ~1.9 %).
- `M_GRID` = 31 (cell 4.8 mm, about a twig's diameter; odd so that k has a cell), `R0` = R_CUBE/2 (rays
  cross the whole of Z0 up to k's plane), `N_VOXEL` = 100 (1.5 mm voxels).
- `P_THRESHOLD` and `GAMMA_THRESHOLD`: see their definitions below.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from service.scene.frames import TargetFrame, scene_frame
from service.scene.geometry import quat_to_matrix

R_CUBE = 0.15
"""Side (m) of the cube Z centred at k."""
M_GRID = 31
"""Rays (and grid cells) per side of M_grid; odd so that k's cell is the grid centre."""
R0 = R_CUBE / 2
"""Ray length (m) from Z0's outer face: R_CUBE/2 reaches k's plane, so rays cover all of Z0."""
N_VOXEL = 100
"""Voxels per side of Z used to estimate p_obs."""
P_THRESHOLD = 0.035
"""p: a complex scene's obstacles fill more than 3.5 % of Z. The main branch alone (r 1-2 cm, crossing Z)
fills ~1.5-5.5 %, so p_obs by itself does not separate the regimes (simple scenes reach 0.053); it
guards the rule against a few stray cells in front of k. On a probe batch (seed 1, 25 scenes per
regime, not the checked-in split) complex scenes had p_obs 0.044-0.18 (5th percentile 0.049)."""
GAMMA_THRESHOLD = 14.8
"""gamma (cells): complex iff the robot-side obstacle cells average less than 14.8 cells (~7.2 cm,
Manhattan) from k. Cells spread uniformly over the 31 x 31 grid average 15.5. In simple scenes the only
cells are the main branch's intrusion into Z0 (top rows, above k) and far clutter in the corners; on the
probe batch they averaged 15.4-18.3 (or none: inf) against 11.1-14.3 for complex scenes, and gamma is
the midpoint of that gap."""
HU_EPS = 1e-12
"""Additive epsilon of the log-scaled Hu moments (see the module docstring)."""
FAN_AZIMUTHS = 12
"""Rays per height of the clearance fan, every 360 / 12 = 30 deg about v_b1 from T_k x (toward the robot)."""
FAN_HEIGHTS = (-0.03, 0.0, 0.03)
"""Heights (m) along v_b1 of the fan's ray origins: the hand is ~5 cm tall along the peduncle."""
FAN_RANGE = 0.15
"""Ray length (m): the last 15 cm of an approach, where the hand is inside the clutter around k."""
FAN_STEP = 0.01
"""Sample spacing (m) along a ray."""


@dataclass(frozen=True)
class SceneFeatures:
    p_obs: float
    """Obstacle volume ratio in the cube Z of side r around k."""
    grid: np.ndarray
    """M_grid: (m, m) uint8 binary obstacle grid seen from the robot-facing half Z0."""
    d_ave: float
    """Mean Manhattan distance (in grid cells) from k's cell to the obstacle cells (inf if none)."""
    hu: np.ndarray
    """(7,) log-scaled Hu moments of M_grid."""
    v_b1: np.ndarray
    """(3,) unit direction of the target branch, world frame."""
    v_b2: np.ndarray
    """(3,) unit direction of the main branch, world frame."""
    is_complex: bool
    """The complexity rule p_obs > p and d_ave < gamma."""

    def to_dict(self, grid: bool = True) -> dict:
        """JSON-ready dict (d_ave inf becomes null)."""
        out = {
            "p_obs": float(self.p_obs),
            "d_ave": None if math.isinf(self.d_ave) else float(self.d_ave),
            "hu": [float(h) for h in self.hu],
            "v_b1": [float(v) for v in self.v_b1],
            "v_b2": [float(v) for v in self.v_b2],
            "is_complex": bool(self.is_complex),
            "obstacle_cells": int(self.grid.sum()),
        }
        if grid:
            out["grid"] = self.grid.astype(int).tolist()
        return out


# -- primitives ---------------------------------------------------------------------------------------
# A primitive is a tuple: ("sphere", c, r) | ("capsule", a, b, r) | ("box", c, half_extents, R)
# with R the (3, 3) box rotation (columns = box axes), all in one frame.

def _primitives_world(scene) -> list[tuple]:
    """The scene's obstacles plus the main branch, world frame (fruit and target branch excluded)."""
    mb = scene.main_branch
    prims: list[tuple] = [("capsule", np.asarray(mb.a, float), np.asarray(mb.b, float), float(mb.radius))]
    for ob in scene.obstacles:
        if ob.kind == "sphere":
            prims.append(("sphere", np.asarray(ob.center, float), float(ob.radius)))
        elif ob.kind == "capsule":
            prims.append(("capsule", np.asarray(ob.a, float), np.asarray(ob.b, float), float(ob.radius)))
        else:
            prims.append(("box", np.asarray(ob.center, float), np.asarray(ob.half_extents, float),
                          quat_to_matrix(np.asarray(ob.quaternion, float))))
    return prims


def _to_local(prims: list[tuple], frame: TargetFrame) -> list[tuple]:
    out = []
    for p in prims:
        if p[0] == "sphere":
            out.append(("sphere", frame.point_to_local(p[1]), p[2]))
        elif p[0] == "capsule":
            out.append(("capsule", frame.point_to_local(p[1]), frame.point_to_local(p[2]), p[3]))
        else:
            out.append(("box", frame.point_to_local(p[1]), p[2], frame.rotation.T @ p[3]))
    return out


def points_in_sphere(points: np.ndarray, center, radius: float) -> np.ndarray:
    """(N, 3) points -> (N,) bool: inside the closed ball."""
    d = np.asarray(points, float) - np.asarray(center, float)
    return np.einsum("ij,ij->i", d, d) <= radius * radius


def points_in_capsule(points: np.ndarray, a, b, radius: float) -> np.ndarray:
    """(N, 3) points -> (N,) bool: within `radius` of the segment a-b."""
    p = np.asarray(points, float)
    a, b = np.asarray(a, float), np.asarray(b, float)
    e = b - a
    ee = float(e @ e)
    t = np.clip(((p - a) @ e) / ee, 0.0, 1.0) if ee > 0 else np.zeros(len(p))
    d = p - (a + t[:, None] * e)
    return np.einsum("ij,ij->i", d, d) <= radius * radius


def points_in_box(points: np.ndarray, center, half_extents, rotation) -> np.ndarray:
    """(N, 3) points -> (N,) bool: inside the oriented box. `rotation` is a (3, 3) matrix whose columns
    are the box axes, or a scalar-last quaternion (4,)."""
    rot = np.asarray(rotation, float)
    if rot.shape == (4,):
        rot = quat_to_matrix(rot)
    local = (np.asarray(points, float) - np.asarray(center, float)) @ rot
    return np.all(np.abs(local) <= np.asarray(half_extents, float), axis=1)


def _prim_contains(points: np.ndarray, prim: tuple) -> np.ndarray:
    if prim[0] == "sphere":
        return points_in_sphere(points, prim[1], prim[2])
    if prim[0] == "capsule":
        return points_in_capsule(points, prim[1], prim[2], prim[3])
    return points_in_box(points, prim[1], prim[2], prim[3])


def _prim_aabb(prim: tuple) -> tuple[np.ndarray, np.ndarray]:
    if prim[0] == "sphere":
        return prim[1] - prim[2], prim[1] + prim[2]
    if prim[0] == "capsule":
        return np.minimum(prim[1], prim[2]) - prim[3], np.maximum(prim[1], prim[2]) + prim[3]
    ext = np.abs(prim[3]) @ prim[2]
    return prim[1] - ext, prim[1] + ext


def occupied(points: np.ndarray, scene) -> np.ndarray:
    """(N, 3) world points -> (N,) bool: inside any obstacle or the main branch (fruit and target branch
    are not obstacles)."""
    points = np.asarray(points, float).reshape(-1, 3)
    mask = np.zeros(len(points), bool)
    for prim in _primitives_world(scene):
        mask |= _prim_contains(points, prim)
    return mask


@dataclass(frozen=True)
class ObstacleArrays:
    """The scene's obstacles and main branch (world frame) as arrays per kind, for signed distances of many
    points at once: capsules (a, b (M, 3), radius (M,)), spheres (centre (M, 3), radius (M,)), boxes (centre
    (M, 3), rotation (M, 3, 3) whose columns are the box axes, half extents (M, 3)). Built by `of_scene`."""

    capsule_a: np.ndarray
    capsule_b: np.ndarray
    capsule_r: np.ndarray
    sphere_c: np.ndarray
    sphere_r: np.ndarray
    box_c: np.ndarray
    box_rot: np.ndarray
    box_half: np.ndarray

    @classmethod
    def of_scene(cls, scene) -> "ObstacleArrays":
        prims = _primitives_world(scene)

        def stack(kind: str, i: int, shape: tuple[int, ...]) -> np.ndarray:
            return np.array([p[i] for p in prims if p[0] == kind], float).reshape(-1, *shape)

        return cls(stack("capsule", 1, (3,)), stack("capsule", 2, (3,)), stack("capsule", 3, ()),
                   stack("sphere", 1, (3,)), stack("sphere", 2, ()),
                   stack("box", 1, (3,)), stack("box", 3, (3, 3)), stack("box", 2, (3,)))

    def near(self, point: np.ndarray, reach: float) -> "ObstacleArrays":
        """The obstacles that may come within `reach` (m) of `point` (3,): capsules and spheres by their exact
        distance, boxes by their bounding sphere."""
        p = np.asarray(point, float)
        e = self.capsule_b - self.capsule_a
        t = np.clip(np.einsum("mi,mi->m", p - self.capsule_a, e) / np.einsum("mi,mi->m", e, e), 0.0, 1.0)
        cap = np.linalg.norm(self.capsule_a + t[:, None] * e - p, axis=1) - self.capsule_r <= reach
        sph = np.linalg.norm(self.sphere_c - p, axis=1) - self.sphere_r <= reach
        box = np.linalg.norm(self.box_c - p, axis=1) - np.linalg.norm(self.box_half, axis=1) <= reach
        return ObstacleArrays(self.capsule_a[cap], self.capsule_b[cap], self.capsule_r[cap], self.sphere_c[sph],
                              self.sphere_r[sph], self.box_c[box], self.box_rot[box], self.box_half[box])

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) points -> (N,) distance to the nearest obstacle surface, negative inside; inf with none."""
        p = np.asarray(points, float).reshape(-1, 3)
        out = np.full(len(p), np.inf)
        if len(self.capsule_r):
            e = self.capsule_b - self.capsule_a
            w = p[:, None, :] - self.capsule_a[None]
            t = np.clip(np.einsum("nmi,mi->nm", w, e) / np.einsum("mi,mi->m", e, e), 0.0, 1.0)
            w -= t[..., None] * e[None]
            out = np.minimum(out, (np.sqrt(np.einsum("nmi,nmi->nm", w, w)) - self.capsule_r).min(axis=1))
        if len(self.sphere_r):
            w = p[:, None, :] - self.sphere_c[None]
            out = np.minimum(out, (np.sqrt(np.einsum("nmi,nmi->nm", w, w)) - self.sphere_r).min(axis=1))
        if len(self.box_half):
            q = np.abs(np.einsum("mji,nmj->nmi", self.box_rot, p[:, None, :] - self.box_c[None])) - self.box_half
            inside = np.minimum(q.max(axis=2), 0.0)
            np.maximum(q, 0.0, out=q)
            out = np.minimum(out, (np.sqrt(np.einsum("nmi,nmi->nm", q, q)) + inside).min(axis=1))
        return out


# -- p_obs --------------------------------------------------------------------------------------------

def _block_contains(prim: tuple, xs: np.ndarray, ys: np.ndarray, zs: np.ndarray) -> np.ndarray:
    """Occupancy of the voxel-centre block xs x ys x zs, (nx, ny, nz) bool. The same tests as the
    `points_in_*` functions, written with separable broadcasting so no point array is built."""
    if prim[0] == "sphere":
        c, r = prim[1], prim[2]
        d2 = ((xs - c[0]) ** 2)[:, None, None] + ((ys - c[1]) ** 2)[None, :, None] + ((zs - c[2]) ** 2)[None, None, :]
        return d2 <= r * r
    if prim[0] == "capsule":
        a, b, r = prim[1], prim[2], prim[3]
        e = b - a
        ee = float(e @ e)
        X, Y, Z = xs - a[0], ys - a[1], zs - a[2]
        proj = (X * e[0])[:, None, None] + (Y * e[1])[None, :, None] + (Z * e[2])[None, None, :]
        w2 = (X * X)[:, None, None] + (Y * Y)[None, :, None] + (Z * Z)[None, None, :]
        t = np.clip(proj / ee, 0.0, 1.0)
        return w2 - 2.0 * t * proj + t * t * ee <= r * r
    c, h, rot = prim[1], prim[2], prim[3]
    X, Y, Z = xs - c[0], ys - c[1], zs - c[2]
    inside = np.ones((len(xs), len(ys), len(zs)), bool)
    for i in range(3):
        li = (X * rot[0, i])[:, None, None] + (Y * rot[1, i])[None, :, None] + (Z * rot[2, i])[None, None, :]
        inside &= np.abs(li) <= h[i]
    return inside


def obstacle_ratio(scene, r: float = R_CUBE, n: int = N_VOXEL) -> float:
    """V_obs / V_Z: occupied share of the cube of side r centred at k (T_k axes), from n^3 voxel centres."""
    frame = scene_frame(scene)
    prims = _to_local(_primitives_world(scene), frame)
    s = r / n
    centres = -r / 2 + (np.arange(n) + 0.5) * s
    occ = np.zeros((n, n, n), bool)
    for prim in prims:
        lo, hi = _prim_aabb(prim)
        i0 = np.maximum(np.ceil((lo + r / 2) / s - 0.5).astype(int), 0)
        i1 = np.minimum(np.floor((hi + r / 2) / s - 0.5).astype(int), n - 1)
        if np.any(i1 < i0):
            continue
        sl = tuple(slice(i0[a], i1[a] + 1) for a in range(3))
        occ[sl] |= _block_contains(prim, centres[sl[0]], centres[sl[1]], centres[sl[2]])
    return float(occ.mean())


# -- ray grid -----------------------------------------------------------------------------------------

def _segment_segment_dist2(p0: np.ndarray, d1: np.ndarray, q0: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """Squared distance between segments p0 + s d1 and q0 + t d2 (s, t in [0, 1]), broadcast over leading
    axes (Ericson, Real-Time Collision Detection §5.1.9)."""
    r = p0 - q0
    a = np.sum(d1 * d1, -1)
    e = np.sum(d2 * d2, -1)
    f = np.sum(d2 * r, -1)
    c = np.sum(d1 * r, -1)
    b = np.sum(d1 * d2, -1)
    a, e, f, c, b = np.broadcast_arrays(a, e, f, c, b)
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > 1e-18 * np.maximum(a * e, 1e-30), np.clip((b * f - c * e) / denom, 0, 1), 0.0)
        t = (b * s + f) / e
        t_c = np.clip(t, 0.0, 1.0)
        s = np.where(t < 0, np.clip(-c / a, 0, 1), np.where(t > 1, np.clip((b - c) / a, 0, 1), s))
    t = t_c
    diff = (p0 + s[..., None] * d1) - (q0 + t[..., None] * d2)
    return np.sum(diff * diff, -1)


def _ray_hits(origins: np.ndarray, direction: np.ndarray, prim: tuple) -> np.ndarray:
    """(R, 3) segment starts, (3,) segment vector (start + s * direction, s in [0, 1]) -> (R,) bool."""
    if prim[0] == "sphere":
        c, rad = prim[1], prim[2]
        dd = float(direction @ direction)
        s = np.clip(((c - origins) @ direction) / dd, 0.0, 1.0)
        diff = origins + s[:, None] * direction - c
        return np.einsum("ij,ij->i", diff, diff) <= rad * rad
    if prim[0] == "capsule":
        a, b, rad = prim[1], prim[2], prim[3]
        d2 = _segment_segment_dist2(origins, direction[None, :], a[None, :], (b - a)[None, :])
        return d2 <= rad * rad
    c, h, rot = prim[1], prim[2], prim[3]
    o = (origins - c) @ rot
    d = direction @ rot
    t_lo = np.zeros(len(o))
    t_hi = np.ones(len(o))
    ok = np.ones(len(o), bool)
    for i in range(3):
        if abs(d[i]) < 1e-15:
            ok &= np.abs(o[:, i]) <= h[i]
            continue
        t1 = (-h[i] - o[:, i]) / d[i]
        t2 = (h[i] - o[:, i]) / d[i]
        t_lo = np.maximum(t_lo, np.minimum(t1, t2))
        t_hi = np.minimum(t_hi, np.maximum(t1, t2))
    return ok & (t_lo <= t_hi)


def ray_grid(scene, r: float = R_CUBE, m: int = M_GRID, r0: float = R0) -> np.ndarray:
    """M_grid, (m, m) uint8: cell [i, j] (row i along T_k z, column j along T_k y, both from -r/2 to r/2)
    is 1 when the ray through the cell centre from Z0's outer face x = r/2 along -x meets an obstacle
    within r0 of the face."""
    frame = scene_frame(scene)
    prims = _to_local(_primitives_world(scene), frame)
    c = -r / 2 + (np.arange(m) + 0.5) * r / m
    zz, yy = np.meshgrid(c, c, indexing="ij")
    origins = np.stack([np.full(zz.size, r / 2), yy.ravel(), zz.ravel()], axis=1)
    direction = np.array([-r0, 0.0, 0.0])
    x_lo, x_hi = r / 2 - r0, r / 2
    hit = np.zeros(len(origins), bool)
    for prim in prims:
        lo, hi = _prim_aabb(prim)
        if hi[0] < x_lo or lo[0] > x_hi or hi[1] < -r / 2 or lo[1] > r / 2 or hi[2] < -r / 2 or lo[2] > r / 2:
            continue
        sel = ((origins[:, 1] >= lo[1]) & (origins[:, 1] <= hi[1]) & (origins[:, 2] >= lo[2])
               & (origins[:, 2] <= hi[2]) & ~hit)
        if sel.any():
            idx = np.flatnonzero(sel)
            hit[idx] = _ray_hits(origins[idx], direction, prim)
    return hit.reshape(m, m).astype(np.uint8)


def mean_manhattan(grid: np.ndarray) -> float:
    """d_ave: mean Manhattan distance (cells) from the grid centre to the marked cells; inf if none."""
    grid = np.asarray(grid)
    ii, jj = np.nonzero(grid)
    if len(ii) == 0:
        return math.inf
    ci, cj = grid.shape[0] // 2, grid.shape[1] // 2
    return float(np.mean(np.abs(ii - ci) + np.abs(jj - cj)))


def hu_moments(grid: np.ndarray) -> np.ndarray:
    """(7,) log-scaled Hu moments of a binary grid: -sign(h) * log10(|h| + HU_EPS)."""
    m = cv2.moments(np.ascontiguousarray(np.asarray(grid), dtype=np.uint8), binaryImage=True)
    h = cv2.HuMoments(m).ravel()
    return -np.sign(h) * np.log10(np.abs(h) + HU_EPS)


def complexity_rule(p_obs: float, d_ave: float, p: float = P_THRESHOLD, gamma: float = GAMMA_THRESHOLD) -> bool:
    return bool(p_obs > p and d_ave < gamma)


def compute_features(scene) -> SceneFeatures:
    p_obs = obstacle_ratio(scene)
    grid = ray_grid(scene)
    d_ave = mean_manhattan(grid)
    return SceneFeatures(p_obs=p_obs, grid=grid, d_ave=d_ave, hu=hu_moments(grid),
                         v_b1=np.asarray(scene.v_b1, float), v_b2=np.asarray(scene.v_b2, float),
                         is_complex=complexity_rule(p_obs, d_ave))


def fan_directions() -> np.ndarray:
    """(FAN_AZIMUTHS, 3) unit vectors in T_k, orthogonal to z (v_b1), azimuth 0 = +x (toward the robot)."""
    theta = np.arange(FAN_AZIMUTHS) * (2 * math.pi / FAN_AZIMUTHS)
    return np.stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)], axis=1)


def _inflated(prim: tuple, delta: float) -> tuple:
    if prim[0] == "sphere":
        return ("sphere", prim[1], prim[2] + delta)
    if prim[0] == "capsule":
        return ("capsule", prim[1], prim[2], prim[3] + delta)
    return ("box", prim[1], prim[2] + delta, prim[3])


def clearance_fan(scene, frame: TargetFrame | None = None) -> np.ndarray:
    """(len(FAN_HEIGHTS) * FAN_AZIMUTHS,) free length (m) of each fan ray, in [0, FAN_RANGE]; index
    h * FAN_AZIMUTHS + j is the ray of height FAN_HEIGHTS[h] and azimuth j. A ray's free length is the
    distance of its last sample before the first one inside an (inflated) obstacle or the main branch."""
    frame = frame or scene_frame(scene)
    prims = [_inflated(p, FAN_STEP / 2) for p in _to_local(_primitives_world(scene), frame)]
    n = int(round(FAN_RANGE / FAN_STEP))
    dist = FAN_STEP * np.arange(1, n + 1)
    dirs = fan_directions()
    origins = np.array([[0.0, 0.0, h] for h in FAN_HEIGHTS])
    points = (origins[:, None, None, :] + dirs[None, :, None, :] * dist[None, None, :, None]).reshape(-1, 3)
    lo_all, hi_all = points.min(axis=0), points.max(axis=0)
    hit = np.zeros(len(points), bool)
    for prim in prims:
        lo, hi = _prim_aabb(prim)
        if np.any(hi < lo_all) or np.any(lo > hi_all):
            continue
        hit |= _prim_contains(points, prim)
    hit = hit.reshape(len(FAN_HEIGHTS) * FAN_AZIMUTHS, n)
    first = np.where(hit.any(axis=1), hit.argmax(axis=1), n)
    return np.concatenate([[0.0], dist])[first]
