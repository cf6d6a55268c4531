"""Hierarchical collaborative exploration (paper §3.1.2, §3.3, Algorithm 1): from one scene to one experience.

Everything geometric is computed and stored in the scene's target frame T_k (method decisions §1,
`service.scene.frames`); only IK and collision checks convert to the world frame.

1. **Workspace decomposition** (Alg. 1 lines 1-2). The box spanning the start tool position and k, grown by
   `margin` on every side, is cut into cubes of edge `cell_size` (default 0.045 m: about the Panda hand's
   finger length and a quarter of its width, so a cell is where one hand pose "is"; the generated scenes'
   starts give Dijkstra paths of 4-9 cells). The grid is aligned with T_k and **centred on k**: cell (i, j, l) has centre
   `cell_size * (i, j, l)` in T_k, so k lies at the centre of cell (0, 0, 0) in every scene and cell indices
   mean the same place relative to k in every experience. OBS of a cell is the share of a regular
   `obs_points`^3 lattice of points (deterministic; default 6^3 = 216, 7.5 mm spacing) that lie inside an
   obstacle or the main branch (`service.scene.features.occupied`; the fruit and target branch are not obstacles).
2. **Roadmap and Dijkstra** (lines 3-4). Nodes are cells; edges join 26-connected neighbours (6-connected with
   `connectivity=6`). Entering cell v from u costs `|u - v| * (1 + obs_weight * OBS(v))` (|u - v| in cell
   edges: 1, sqrt 2, sqrt 3), so the path is the shortest one that avoids cluttered cells where it can, and
   still goes through clutter where it must (nothing is blocked: the goal cell around k is often cluttered).
   `scipy.sparse.csgraph.dijkstra` from R_start (the cell of the start tool position) to R_goal (the cell of k).
3. **Primary exploration** (lines 5-16). In each path cell, `n_primary` tool poses: positions uniform in the
   cube; orientations "cutting-biased" (see `sample_orientations`): z_tool orthogonal to v_b1 (T_k z) with
   its azimuth aimed from the sample at a point `AIM_BEHIND` = 0.1 m behind k (an approach from the robot's
   side) +- U(`approach_spread`), tilted out of that plane by N(0, `tilt_sigma`), and a uniform roll about z_tool. IK is seeded with the last valid solution
   (of this cell or the previous path cell), then the start configuration; a pose is valid when IK succeeds
   (limits and residuals checked by `World.ik`) and the configuration is collision-free
   (`World.in_collision(q, collision_margin)`).
   - VAL(R_j) = valid samples / `n_primary`.
   - CONN(R_j) = share of joint-space segments between a valid sample of R_j and a valid sample of R_{j+1}
     that are collision-free (`World.motion_free`, 0.01 rad steps as the contract's checker). At most
     `max_pairs` pairs per cell pair are checked (a seeded random subset when there are more). The goal cell
     (no next cell) takes the share over its pairs with R_{J-1}; a one-cell path uses pairs within the cell.
     A cell pair in which either cell has no valid sample has CONN 0.
   - Score(R) = exp(alpha VAL) * exp(beta CONN) - gamma OBS^2 (the paper's formula), in [-gamma, e^(alpha+beta)].
   - Risk cells: Score <= eta.
   Defaults alpha = beta = 1, gamma = 20 (a main branch through a cell's middle has OBS ~0.2: penalty ~0.8;
   a twig or leaf ~0.01-0.05: penalty <= 0.05), eta = e^1.6 ~ 4.95: a cell is a risk cell unless VAL + CONN
   >= ~1.6 and it is nearly free of obstacles, e.g. VAL = 0.9 needs CONN >= 0.7. Calibrated on the
   `experience` split (100 complex scenes): 43 % of path cells and 100 % of the path cells within one cell of k
   come out as risk cells, open start-side cells (VAL ~0.9, CONN ~1) do not (`models/EXPERIENCES_CARD.md`).
4. **Deep exploration** (lines 17-27) of each risk cell: poses drawn as in 3 (positions uniform in the cell;
   `deep_approach_spread`, and the wider `deep_tilt_sigma`) in batches until `n_deep` valid poses or
   `max_deep_attempts` draws; invalid poses are discarded without weight. IK is seeded with the nearest (by
   position) valid solution found so far in the cell or its path neighbours (primary or deep), then the start.
   Weights (paper's w = exp(-eta_1 (1 - r_distance) - eta_2 (1 - r_pos)) with the rewards rescaled to [0, 1] by a
   **fixed** map, so a weight means the same in every cell and scene):
       r_distance' = exp(r_distance(d)) = exp(-(d / D_NORM)^2 / 2)   (d = |p - k|, D_NORM = 0.1 m; 1 at k)
       r_pos'      = 1 + r_pos(alpha) / (pi/2)^2 = 1 - ((alpha - pi/2) / (pi/2))^2   (1 at a cutting posture)
   then min-max normalised within the cell (w = (w - w_min) / (w_max - w_min); all 1 when they are equal).
   eta_1 = eta_2 = 5. A weighted position GMM (positions in T_k) and a QuaternionGMM (orientations relative to
   T_k) are fitted per risk cell by weighted EM with BIC over K in `k_range` (capped at one component per
   `SAMPLES_PER_COMPONENT` = 10 valid poses). A risk cell with fewer than `min_valid` valid deep samples gets no
   models and is left out of the experience (its stats say so): there no experience action exists, as
   `service.experience.experience` documents. On the `experience` split this happens to k's own cell in 25 of
   100 scenes (the carved passage at k admits < 6 of 2000 uniform draws); the goal cell's validity is ~2 %.

`explore(scene, seed)` is deterministic given the seed (one NumPy generator per stage, PyBullet's IK and
collision queries being deterministic from a reset state).
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from service.experience.experience import Experience, RiskCell
from service.experience.gmm import QuaternionGMM, WeightedGMM
from service.scene.features import SceneFeatures, compute_features, occupied
from service.scene.frames import TargetFrame, scene_frame
from service.scene.geometry import matrix_to_quat, z_axis
from service.scene.models import Scene
from service.sim.reward import cutting_angle, r_distance, r_pos
from service.sim.world import World

ProgressFn = Callable[[float, str], None]
"""progress(fraction in [0, 1], message)."""


@dataclass(frozen=True)
class ExploreParams:
    """Every constant of the exploration (module docstring explains each)."""

    cell_size: float = 0.045
    margin: float = 0.045
    obs_points: int = 6
    connectivity: int = 26
    obs_weight: float = 20.0
    n_primary: int = 16
    max_pairs: int = 64
    approach_spread: float = math.pi / 3
    tilt_sigma: float = 0.1
    alpha: float = 1.0
    beta: float = 1.0
    gamma: float = 20.0
    eta: float = math.exp(1.6)
    n_deep: int = 120
    max_deep_attempts: int = 2000
    deep_batch: int = 40
    deep_approach_spread: float = math.pi / 3
    deep_tilt_sigma: float = 0.25
    eta_1: float = 5.0
    eta_2: float = 5.0
    min_valid: int = 6
    k_range: tuple[int, int] = (1, 5)
    collision_margin: float = 0.0

    def __post_init__(self) -> None:
        if self.connectivity not in (6, 26):
            raise ValueError(f"connectivity: 6 or 26, got {self.connectivity}")
        if not self.cell_size > 0 or self.margin < 0:
            raise ValueError("cell_size must be > 0 and margin >= 0")
        if self.n_primary < 1 or self.n_deep < 1 or self.min_valid < max(1, self.k_range[0]):
            raise ValueError("n_primary, n_deep >= 1 and min_valid >= k_range[0]")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["k_range"] = list(self.k_range)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ExploreParams":
        d = dict(d)
        if "k_range" in d:
            d["k_range"] = tuple(d["k_range"])
        return cls(**d)


SAMPLES_PER_COMPONENT = 10
"""A risk cell's GMMs get at most (valid deep poses) / 10 components (and at least k_range[0])."""

FAST_PARAMS = ExploreParams(n_primary=8, max_pairs=24, n_deep=40, max_deep_attempts=120, min_valid=8,
                            k_range=(1, 3))
"""Reduced sample counts for tests and quick looks."""


@dataclass
class CellStats:
    index: tuple[int, int, int]
    center: np.ndarray
    obs: float
    val: float = 0.0
    conn: float = 0.0
    score: float = 0.0
    risk: bool = False
    n_pairs: int = 0
    deep: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        d = {"index": list(self.index), "center": [round(float(c), 6) for c in self.center],
             "obs": round(self.obs, 6), "val": round(self.val, 6), "conn": round(self.conn, 6),
             "score": round(self.score, 6), "risk": self.risk, "n_pairs": self.n_pairs}
        if self.deep is not None:
            d["deep"] = self.deep
        return d


@dataclass
class ExplorationResult:
    experience: Experience
    stats: dict[str, Any] = field(default_factory=dict)
    """JSON-ready: seed, params, grid shape, the path cells with OBS/VAL/CONN/Score/risk (and deep-exploration
    counts for risk cells), risk share, timings (s) and IK/collision query counts."""


# -- workspace decomposition ------------------------------------------------------------------------------

@dataclass(frozen=True)
class Workspace:
    """The cell grid: cell (i, j, l) for i in [lo[0], hi[0]] etc., centre cell_size * (i, j, l) in T_k."""

    lo: np.ndarray
    """(3,) int, smallest cell index per axis."""
    hi: np.ndarray
    """(3,) int, largest cell index per axis (inclusive)."""
    cell_size: float
    obs: np.ndarray
    """OBS per cell, shape `self.shape`."""

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(v) for v in self.hi - self.lo + 1)  # type: ignore[return-value]

    def cell_of(self, p_local: np.ndarray) -> tuple[int, int, int]:
        """Index of the cell holding a T_k point (k-centred grid: round(p / size))."""
        return tuple(int(v) for v in np.floor(np.asarray(p_local, float) / self.cell_size + 0.5))  # type: ignore

    def center(self, index) -> np.ndarray:
        return self.cell_size * np.asarray(index, float)

    def flat(self, index) -> int:
        return int(np.ravel_multi_index(tuple(np.asarray(index) - self.lo), self.shape))

    def unflat(self, n: int) -> tuple[int, int, int]:
        return tuple(int(v) for v in np.asarray(np.unravel_index(n, self.shape)) + self.lo)  # type: ignore


def decompose(scene: Scene, frame: TargetFrame, start_local: np.ndarray, params: ExploreParams) -> Workspace:
    """Alg. 1 line 1: the k-centred cell grid over the box spanning start and k (+ margin), with OBS per cell."""
    c = params.cell_size
    pts = np.stack([np.zeros(3), np.asarray(start_local, float)])
    lo = np.floor((pts.min(axis=0) - params.margin) / c + 0.5).astype(int)
    hi = np.floor((pts.max(axis=0) + params.margin) / c + 0.5).astype(int)
    shape = tuple(int(v) for v in hi - lo + 1)
    n = params.obs_points
    offs = ((np.arange(n) + 0.5) / n - 0.5) * c
    lattice = np.stack(np.meshgrid(offs, offs, offs, indexing="ij"), axis=-1).reshape(-1, 3)
    idx = np.stack(np.meshgrid(*[np.arange(lo[a], hi[a] + 1) for a in range(3)], indexing="ij"),
                   axis=-1).reshape(-1, 3)
    centers = c * idx.astype(float)
    obs = np.empty(len(idx))
    chunk = max(1, 200_000 // len(lattice))
    for s in range(0, len(idx), chunk):
        local = (centers[s:s + chunk, None, :] + lattice[None]).reshape(-1, 3)
        inside = occupied(frame.point_to_world(local), scene).reshape(-1, len(lattice))
        obs[s:s + chunk] = inside.mean(axis=1)
    return Workspace(lo=lo, hi=hi, cell_size=c, obs=obs.reshape(shape))


_OFFSETS_26 = np.array([(a, b, d) for a in (-1, 0, 1) for b in (-1, 0, 1) for d in (-1, 0, 1)
                        if (a, b, d) != (0, 0, 0)])
_OFFSETS_6 = np.array([o for o in _OFFSETS_26 if np.abs(o).sum() == 1])


def roadmap_path(ws: Workspace, start: tuple[int, int, int], goal: tuple[int, int, int],
                 params: ExploreParams) -> list[tuple[int, int, int]]:
    """Alg. 1 lines 2-4: Dijkstra over the cell roadmap from `start` to `goal`; the cells in order."""
    shape = np.asarray(ws.shape)
    local = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), axis=-1).reshape(-1, 3)
    obs_flat = ws.obs.ravel()
    rows, cols, weights = [], [], []
    for off in (_OFFSETS_26 if params.connectivity == 26 else _OFFSETS_6):
        nb = local + off
        ok = np.all((nb >= 0) & (nb < shape), axis=1)
        u = np.ravel_multi_index(tuple(local[ok].T), tuple(shape))
        v = np.ravel_multi_index(tuple(nb[ok].T), tuple(shape))
        rows.append(u)
        cols.append(v)
        weights.append(float(np.linalg.norm(off)) * (1.0 + params.obs_weight * obs_flat[v]))
    n = int(np.prod(shape))
    graph = coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    s, g = ws.flat(start), ws.flat(goal)
    dist, pred = dijkstra(graph, directed=True, indices=s, return_predecessors=True)
    if not np.isfinite(dist[g]):  # cannot happen on a full grid; kept as a guard
        raise RuntimeError("roadmap: goal cell unreachable")
    path = [g]
    while path[-1] != s:
        path.append(int(pred[path[-1]]))
    return [ws.unflat(i) for i in reversed(path)]


# -- sampling -----------------------------------------------------------------------------------------------

def sample_positions(center: np.ndarray, size: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """n positions uniform in the cube of edge `size` around `center` (T_k). -> (n, 3)"""
    return np.asarray(center, float) + rng.uniform(-0.5 * size, 0.5 * size, (n, 3))


AIM_BEHIND = 0.1
"""Distance (m) behind k (along T_k's -x) of the point that nominal approach directions aim at."""


def sample_orientations(p_local: np.ndarray, rng: np.random.Generator, approach_spread: float,
                        tilt_sigma: float) -> np.ndarray:
    """Cutting-biased tool orientations in T_k for positions (n, 3) -> (n, 4) quaternions relative to T_k.

    z_tool lies in the plane orthogonal to v_b1 (T_k's z) with azimuth phi = phi_0 + U(-spread, spread), where
    phi_0 points from the sample (projected on T_k's xy-plane) toward the point `AIM_BEHIND` behind k on T_k's -x
    axis: an approach from the robot's side (T_k x points toward the robot), turned toward k for samples off
    to the side; -x exactly for samples at k. Then z_tool is tilted out of the plane by N(0, tilt_sigma) rad,
    and the roll about z_tool is uniform in [-pi, pi).
    """
    p = np.atleast_2d(np.asarray(p_local, float))
    n = len(p)
    phi0 = np.arctan2(-p[:, 1], -AIM_BEHIND - p[:, 0])
    phi = phi0 + rng.uniform(-approach_spread, approach_spread, n)
    tilt = rng.normal(0.0, tilt_sigma, n)
    roll = rng.uniform(-math.pi, math.pi, n)
    z = np.stack([np.cos(tilt) * np.cos(phi), np.cos(tilt) * np.sin(phi), np.sin(tilt)], axis=1)
    # Reference x: T_k z (the branch) made orthogonal to z_tool; never parallel since |tilt| < pi/2 a.s.
    ref = np.array([0.0, 0.0, 1.0]) - z[:, 2:3] * z
    bad = np.linalg.norm(ref, axis=1) < 1e-6
    ref[bad] = np.array([1.0, 0.0, 0.0]) - z[bad, 0:1] * z[bad]
    x0 = ref / np.linalg.norm(ref, axis=1, keepdims=True)
    y0 = np.cross(z, x0)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    x = c * x0 + s * y0
    y = np.cross(z, x)
    return matrix_to_quat(np.stack([x, y, z], axis=2))


def deep_weights(p_local: np.ndarray, q_world: np.ndarray, v_b1: np.ndarray, eta_1: float,
                 eta_2: float) -> tuple[np.ndarray, np.ndarray]:
    """(raw, normalised) weights of valid deep samples: positions (n, 3) in T_k (|p| = d), world orientations."""
    d = np.linalg.norm(np.atleast_2d(p_local), axis=1)
    zs = z_axis(np.atleast_2d(q_world))
    rd = np.exp([r_distance(float(x)) for x in d])
    rp = np.array([1.0 + r_pos(cutting_angle(z, v_b1)) / (math.pi / 2) ** 2 for z in zs])
    raw = np.exp(-eta_1 * (1.0 - rd) - eta_2 * (1.0 - rp))
    span = raw.max() - raw.min()
    norm = (raw - raw.min()) / span if span > 1e-12 * raw.max() else np.ones_like(raw)
    return raw, norm


# -- BLAS threads -------------------------------------------------------------------------------------------

_BLAS_SYMBOLS = (("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
                 ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
                 ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
                 ("openblas_set_num_threads", "openblas_get_num_threads"))


def _blas_controls() -> list[tuple[Any, Any]]:
    """(set, get) thread-count functions of every OpenBLAS loaded in this process (NumPy and SciPy each ship
    one), found through /proc/self/maps; [] where that is unavailable."""
    import ctypes
    try:
        with open("/proc/self/maps") as f:
            paths = sorted({line.split()[-1] for line in f if "openblas" in line.lower() and "/" in line})
    except OSError:
        return []
    out = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for set_name, get_name in _BLAS_SYMBOLS:
            if hasattr(lib, set_name) and hasattr(lib, get_name):
                out.append((getattr(lib, set_name), getattr(lib, get_name)))
                break
    return out


class single_threaded_blas:
    """Context manager: OpenBLAS at one thread inside, the previous counts restored after.

    The GMM fits solve (3 x n) triangular systems; with OpenBLAS's threads on a loaded 2-core machine each call
    costs ~1.7 ms instead of ~0.05 ms (measured: 14 s vs 0.6 s for the two BIC fits of one risk cell). The
    setting is process-wide, so BLAS work in other threads also runs single-threaded meanwhile."""

    def __enter__(self) -> "single_threaded_blas":
        self._saved = []
        for set_fn, get_fn in _blas_controls():
            try:
                self._saved.append((set_fn, int(get_fn())))
                set_fn(1)
            except Exception:  # pragma: no cover - best effort
                pass
        return self

    def __exit__(self, *exc) -> None:
        for set_fn, n in self._saved:
            set_fn(n)


# -- exploration --------------------------------------------------------------------------------------------

class _Prober:
    """IK + collision validity with query counters."""

    def __init__(self, world: World, frame: TargetFrame, q_start: np.ndarray, margin: float):
        self.world, self.frame, self.q_start, self.margin = world, frame, q_start, margin
        self.n_ik = self.n_motion = 0
        self.t_ik = self.t_motion = 0.0

    def solve(self, p_local: np.ndarray, q_local: np.ndarray, seeds: list[np.ndarray]) -> np.ndarray | None:
        """Valid joint configuration for a T_k pose, or None."""
        t = time.perf_counter()
        pw, qw = self.frame.point_to_world(p_local), self.frame.quat_to_world(q_local)
        q = None
        for s in seeds:
            self.n_ik += 1
            sol = self.world.ik(pw, qw, seed=s)
            # A redundant arm may reach the pose collision-free from another seed: try them all.
            if sol.success and not self.world.in_collision(sol.q, self.margin):
                q = sol.q
                break
        self.t_ik += time.perf_counter() - t
        return q

    def connected(self, q0: np.ndarray, q1: np.ndarray) -> bool:
        t = time.perf_counter()
        self.n_motion += 1
        ok = self.world.motion_free(q0, q1, margin=self.margin)
        self.t_motion += time.perf_counter() - t
        return ok


def _seeds(*qs: np.ndarray | None) -> list[np.ndarray]:
    out: list[np.ndarray] = []
    for q in qs:
        if q is not None and not any(np.array_equal(q, o) for o in out):
            out.append(q)
    return out


def _conn(prober: _Prober, a: list[np.ndarray], b: list[np.ndarray], max_pairs: int,
          rng: np.random.Generator, same: bool = False) -> tuple[float, int]:
    if same:
        pairs = [(i, j) for i in range(len(a)) for j in range(i + 1, len(a))]
    else:
        pairs = [(i, j) for i in range(len(a)) for j in range(len(b))]
    if not pairs:
        return 0.0, 0
    if len(pairs) > max_pairs:
        pairs = [pairs[i] for i in np.sort(rng.choice(len(pairs), max_pairs, replace=False))]
    other = a if same else b
    free = sum(prober.connected(a[i], other[j]) for i, j in pairs)
    return free / len(pairs), len(pairs)


def score(val: float, conn: float, obs: float, params: ExploreParams) -> float:
    """Score(R) = exp(alpha VAL) exp(beta CONN) - gamma OBS^2."""
    return math.exp(params.alpha * val) * math.exp(params.beta * conn) - params.gamma * obs * obs


def experience_id(scene_id: str) -> str:
    """`exp-<scene id>`, shortened with a digest when that would exceed the 64-character id limit."""
    eid = f"exp-{scene_id}"
    if len(eid) <= 64:
        return eid
    import hashlib
    return f"exp-{scene_id[:50]}-{hashlib.sha256(scene_id.encode()).hexdigest()[:9]}"


def explore(scene: Scene, seed: int = 0, params: ExploreParams = ExploreParams(),
            progress: ProgressFn | None = None, features: SceneFeatures | None = None,
            exp_id: str | None = None) -> ExplorationResult:
    """Algorithm 1 on one scene -> the experience E = (G, R_risk, [G_p], [G_q]) in T_k, plus statistics.

    `features` (the scene's, else computed) become the experience's retrieval key; `exp_id` defaults to
    `experience_id(scene.id)`. Runs with single-threaded BLAS (`single_threaded_blas`)."""
    with single_threaded_blas():
        return _explore(scene, seed, params, progress, features, exp_id)


def _explore(scene: Scene, seed: int, params: ExploreParams, progress: ProgressFn | None,
             features: SceneFeatures | None, exp_id: str | None) -> ExplorationResult:
    t0 = time.perf_counter()
    say = progress or (lambda f, m: None)
    ss = np.random.SeedSequence(seed)
    rng_primary, rng_conn, rng_deep = (np.random.default_rng(s) for s in ss.spawn(3))
    frame = scene_frame(scene)
    features = features if features is not None else compute_features(scene)
    q_start = np.asarray(scene.start_joints, float)
    timing: dict[str, float] = {}

    with World(scene) as world:
        start_world = world.fk(q_start).position
        start_local = frame.point_to_local(start_world)
        t = time.perf_counter()
        ws = decompose(scene, frame, start_local, params)
        start_cell, goal_cell = ws.cell_of(start_local), (0, 0, 0)
        path = roadmap_path(ws, start_cell, goal_cell, params)
        timing["decompose_s"] = time.perf_counter() - t
        say(0.05, f"{len(path)} path cells over a {ws.shape} grid")

        prober = _Prober(world, frame, q_start, params.collision_margin)
        cells = [CellStats(index=c, center=ws.center(c), obs=float(ws.obs[tuple(np.asarray(c) - ws.lo)]))
                 for c in path]

        # Primary exploration: sample and validate (Alg. 1 lines 5-11).
        t = time.perf_counter()
        valid: list[list[tuple[np.ndarray, np.ndarray]]] = []  # per cell: (p_local, q_joint)
        last_q: np.ndarray | None = q_start
        for j, cs in enumerate(cells):
            p = sample_positions(cs.center, params.cell_size, params.n_primary, rng_primary)
            o = sample_orientations(p, rng_primary, params.approach_spread, params.tilt_sigma)
            found = []
            for pi, oi in zip(p, o):
                q = prober.solve(pi, oi, _seeds(last_q, q_start))
                if q is not None:
                    found.append((pi, q))
                    last_q = q
            valid.append(found)
            cs.val = len(found) / params.n_primary
            say(0.05 + 0.25 * (j + 1) / len(cells), f"primary {j + 1}/{len(cells)}: VAL {cs.val:.2f}")
        timing["primary_sample_s"] = time.perf_counter() - t

        # Connections between adjacent path cells (lines 12-16), scores and risk cells (line 17).
        t = time.perf_counter()
        qs = [[q for _, q in f] for f in valid]
        if len(cells) == 1:
            cells[0].conn, cells[0].n_pairs = _conn(prober, qs[0], qs[0], params.max_pairs, rng_conn, same=True)
        else:
            for j in range(len(cells) - 1):
                cells[j].conn, cells[j].n_pairs = _conn(prober, qs[j], qs[j + 1], params.max_pairs, rng_conn)
            cells[-1].conn, cells[-1].n_pairs = cells[-2].conn, cells[-2].n_pairs
        for cs in cells:
            cs.score = score(cs.val, cs.conn, cs.obs, params)
            cs.risk = cs.score <= params.eta
        timing["primary_connect_s"] = time.perf_counter() - t
        risky = [j for j, cs in enumerate(cells) if cs.risk]
        say(0.4, f"{len(risky)}/{len(cells)} risk cells")

        # Deep exploration of each risk cell (lines 18-27) and weighted EM.
        t = time.perf_counter()
        t_fit = 0.0
        risk_cells: list[RiskCell] = []
        for r, j in enumerate(risky):
            cs = cells[j]
            # Seeds: valid primary solutions of this cell and its path neighbours, nearest first per sample.
            pool = [item for jj in (j - 1, j, j + 1) if 0 <= jj < len(valid) for item in valid[jj]]
            pool_p = np.array([pp for pp, _ in pool]).reshape(-1, 3)
            ps, qs_local, qs_world = [], [], []
            attempts = 0
            while len(ps) < params.n_deep and attempts < params.max_deep_attempts:
                b = min(params.deep_batch, params.max_deep_attempts - attempts)
                p = sample_positions(cs.center, params.cell_size, b, rng_deep)
                o = sample_orientations(p, rng_deep, params.deep_approach_spread, params.deep_tilt_sigma)
                attempts += b
                for pi, oi in zip(p, o):
                    near = pool[int(np.argmin(np.sum((pool_p - pi) ** 2, axis=1)))][1] if pool else None
                    q = prober.solve(pi, oi, _seeds(near, q_start))
                    if q is not None:
                        ps.append(pi)
                        qs_local.append(oi)
                        qs_world.append(frame.quat_to_world(oi))
                        # Valid deep solutions seed later samples of the cell as well.
                        pool.append((pi, q))
                        pool_p = np.vstack([pool_p, pi[None]])
                        if len(ps) >= params.n_deep:
                            break
            deep: dict[str, Any] = {"attempts": attempts, "valid": len(ps)}
            if len(ps) >= params.min_valid:
                ps_a, ql_a = np.array(ps), np.array(qs_local)
                _, w = deep_weights(ps_a, np.array(qs_world), scene.v_b1, params.eta_1, params.eta_2)
                tf = time.perf_counter()
                # At most one component per `SAMPLES_PER_COMPONENT` valid poses (a 3-D full Gaussian has 9 parameters).
                k_range = (params.k_range[0], max(params.k_range[0],
                                                  min(params.k_range[1], len(ps) // SAMPLES_PER_COMPONENT)))
                try:
                    gp = WeightedGMM.fit_bic(ps_a, w, k_range, seed=seed)
                    gq = QuaternionGMM.fit_bic(ql_a, w, k_range, seed=seed)
                except ValueError as e:  # e.g. too few distinct weighted samples
                    deep["dropped"] = f"fit failed: {e}"
                else:
                    rc = RiskCell(index=cs.index, center=cs.center, size=params.cell_size, score=cs.score,
                                  val=cs.val, conn=cs.conn, obs=cs.obs, position_gmm=gp, orientation_gmm=gq)
                    rc.validate()
                    risk_cells.append(rc)
                    deep.update(k_position=gp.n_components, k_orientation=gq.tangent.n_components,
                                weight_mean=round(float(w.mean()), 4))
                t_fit += time.perf_counter() - tf
            else:
                deep["dropped"] = f"only {len(ps)} valid poses (< {params.min_valid})"
            cs.deep = deep
            say(0.4 + 0.6 * (r + 1) / max(1, len(risky)), f"deep {r + 1}/{len(risky)}: {len(ps)} valid")
        timing["deep_s"] = time.perf_counter() - t
        timing["gmm_fit_s"] = t_fit

    eid = exp_id or experience_id(scene.id)
    exp = Experience(id=eid, robot=scene.robot, source_scene_id=scene.id, features=features,
                     cells=tuple(risk_cells))
    timing["total_s"] = time.perf_counter() - t0
    near_k = [cs for cs in cells if max(abs(i) for i in cs.index) <= 1]
    stats = {
        "seed": int(seed),
        "params": params.to_dict(),
        "grid_shape": list(ws.shape),
        "start_cell": list(start_cell),
        "path_length_cells": len(cells),
        "path": [cs.to_dict() for cs in cells],
        "n_risk": len(risky),
        "n_risk_cells_with_models": len(risk_cells),
        "risk_share": len(risky) / len(cells),
        "risk_share_near_k": (sum(cs.risk for cs in near_k) / len(near_k)) if near_k else None,
        "goal_cell_is_risk": cells[-1].risk,
        "ik_calls": prober.n_ik,
        "motion_checks": prober.n_motion,
        "ik_time_s": round(prober.t_ik, 3),
        "motion_time_s": round(prober.t_motion, 3),
        "timing": {k: round(v, 3) for k, v in timing.items()},
    }
    say(1.0, f"done in {timing['total_s']:.1f} s")
    return ExplorationResult(experience=exp, stats=stats)


def experience_document(result: ExplorationResult, digits: int = 8) -> dict[str, Any]:
    """The experience's `pickbrain.experience/1` document with floats rounded to `digits` significant digits
    (keeps a 100-experience base at a few MB) and the exploration statistics under the optional key
    `exploration` (provenance; `Experience.from_dict` ignores it). Falls back to unrounded numbers for a cell
    whose rounded GMM would not validate."""
    doc = result.experience.to_dict()
    rounded = _round(doc, digits)
    try:
        Experience.from_dict(rounded)
        doc = rounded
    except ValueError:
        pass
    doc["exploration"] = dict(result.stats)
    return doc


def _round(x: Any, digits: int) -> Any:
    if isinstance(x, float):
        return float(f"{x:.{digits}g}")
    if isinstance(x, list):
        return [_round(v, digits) for v in x]
    if isinstance(x, dict):
        return {k: _round(v, digits) for k, v in x.items()}
    return x
