"""Scene similarity (paper §3.1.3) and a vectorised top-k index over the experience base.

SIM(a, b) = w_hu cos(H_a, H_b) + w_b1 (v_b1_a . v_b1_b) + w_b2 (v_b2_a . v_b2_b) + w_p (1 - |p_obs_a - p_obs_b|).

The branch terms are the paper's plain dot products of world-frame unit vectors, so they lie in [-1, 1] and a branch
given as b -> a instead of a -> b counts as pointing the other way. cos(H_a, H_b) of a zero Hu vector (an empty
obstacle grid) is defined as 1 against another zero vector and 0 against anything else, so that two obstacle-free
scenes are as alike as two identical cluttered ones.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np

from service.scene.features import SceneFeatures

FEATURE_DIM = 14
"""Row layout of `feature_vector`: Hu moments (7, unit-normalised), v_b1 (3), v_b2 (3), p_obs (1)."""
_HU, _B1, _B2, _P = slice(0, 7), slice(7, 10), slice(10, 13), 13
_CHUNK = 1024


@dataclass(frozen=True)
class SimilarityWeights:
    """w_hu, w_b1, w_b2, w_p of SIM; the paper's values by default. Non-negative and summing to 1."""

    w_hu: float = 0.3
    w_b1: float = 0.2
    w_b2: float = 0.2
    w_p: float = 0.3

    def __post_init__(self) -> None:
        values = (self.w_hu, self.w_b1, self.w_b2, self.w_p)
        if not all(np.isfinite(v) and v >= 0 for v in values):
            raise ValueError(f"similarity weights must be finite and >= 0, got {values}")
        if abs(sum(values) - 1.0) > 1e-9:
            raise ValueError(f"similarity weights must sum to 1, got {sum(values):.12g}")


class RetrievalFeatures(Protocol):
    """What the index reads of a scene: `SceneFeatures`, or a store row that kept only these."""

    @property
    def p_obs(self) -> float: ...
    @property
    def hu(self) -> Sequence[float] | np.ndarray: ...
    @property
    def v_b1(self) -> Sequence[float] | np.ndarray: ...
    @property
    def v_b2(self) -> Sequence[float] | np.ndarray: ...


@dataclass(frozen=True)
class Match:
    id: str
    similarity: float


def _hu_cosine(h_a: np.ndarray, h_b: np.ndarray) -> float:
    na, nb = np.linalg.norm(h_a), np.linalg.norm(h_b)
    if na == 0.0 or nb == 0.0:
        return float(na == nb)
    return float(np.dot(h_a, h_b) / (na * nb))


def similarity(a: SceneFeatures, b: SceneFeatures, weights: SimilarityWeights = SimilarityWeights()) -> float:
    """SIM(a, b) of the paper's §3.1.3; 1.0 for identical features, at most 1."""
    return (weights.w_hu * _hu_cosine(np.asarray(a.hu, float), np.asarray(b.hu, float))
            + weights.w_b1 * float(np.dot(a.v_b1, b.v_b1))
            + weights.w_b2 * float(np.dot(a.v_b2, b.v_b2))
            + weights.w_p * (1.0 - abs(float(a.p_obs) - float(b.p_obs))))


def feature_vector(f: RetrievalFeatures) -> np.ndarray:
    """SceneFeatures -> (14,) row [H/|H| (0 if H = 0), v_b1, v_b2, p_obs]; raises ValueError if not finite."""
    return feature_matrix([f])[0]


def feature_matrix(features: Sequence[RetrievalFeatures]) -> np.ndarray:
    """`feature_vector` of each, stacked: (N, 14)."""
    n = len(features)
    hu = np.array([f.hu for f in features], dtype=float).reshape(n, 7)
    norms = np.linalg.norm(hu, axis=1, keepdims=True)
    rows = np.concatenate([np.divide(hu, norms, out=np.zeros_like(hu), where=norms > 0),
                           np.array([f.v_b1 for f in features], dtype=float).reshape(n, 3),
                           np.array([f.v_b2 for f in features], dtype=float).reshape(n, 3),
                           np.array([f.p_obs for f in features], dtype=float).reshape(n, 1)], axis=1)
    if not (np.all(np.isfinite(rows)) and np.all(np.isfinite(norms))):
        raise ValueError("features: hu, v_b1, v_b2 and p_obs must be finite")
    return rows


class FeatureIndex:
    """The experience base's features as one (N, 14) matrix, so that a query is one mat-vec plus an arg-partition.

    Rows live in a buffer that doubles when full; `remove` moves the last row into the hole, so ids have no stable
    row. The buffer is column-major: the mat-vec runs as well and the p_obs column is contiguous for the |p_a - p_b|
    term. float32 halves the memory (56 MB at 10^6 rows) and changes similarities by ~1e-7. Safe for concurrent use
    from threads (one lock around every read and write).

    The mat-vec is memory-bound, so BLAS threads buy little, and on a loaded host OpenBLAS's threaded gemv has
    medians jump from 0.2 to 16 ms at 10^5 rows: run the service with OPENBLAS_NUM_THREADS=1."""

    def __init__(self, weights: SimilarityWeights = SimilarityWeights(), dtype: type = np.float32,
                 capacity: int = 1024) -> None:
        self.weights = weights
        self._rows = np.zeros((max(capacity, 1), FEATURE_DIM), dtype=dtype, order="F")
        self._ids: list[str] = []
        self._row_of: dict[str, int] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._ids)

    def __contains__(self, id_: str) -> bool:
        return id_ in self._row_of

    @property
    def ids(self) -> list[str]:
        return list(self._ids)

    @property
    def matrix(self) -> np.ndarray:
        """(N, 14) view of the live rows (read-only)."""
        view = self._rows[: len(self._ids)]
        view.flags.writeable = False
        return view

    def add(self, id_: str, features: RetrievalFeatures) -> None:
        """Insert, or replace the features of an id already present."""
        self.add_many([id_], [features])

    def add_many(self, ids: Sequence[str], features: Sequence[RetrievalFeatures]) -> None:
        """Insert, or replace the features of ids already present; ids must not repeat within one call."""
        if len(ids) != len(features):
            raise ValueError(f"add_many: {len(ids)} ids for {len(features)} feature sets")
        if len(set(ids)) != len(ids):
            raise ValueError("add_many: repeated ids")
        rows = feature_matrix(features)
        with self._lock:
            slots = np.empty(len(ids), dtype=np.int64)
            for j, id_ in enumerate(ids):
                i = self._row_of.get(id_)
                if i is None:
                    i = self._row_of[id_] = len(self._ids)
                    self._ids.append(id_)
                slots[j] = i
            if len(self._ids) > len(self._rows):
                grown = np.zeros((max(len(self._ids), 2 * len(self._rows)), FEATURE_DIM), dtype=self._rows.dtype,
                                 order="F")
                grown[: len(self._rows)] = self._rows
                self._rows = grown
            self._rows[slots] = rows

    def remove(self, id_: str) -> None:
        """Drop an id; KeyError if absent."""
        with self._lock:
            i = self._row_of.pop(id_)
            last = len(self._ids) - 1
            if i != last:
                moved = self._ids[last]
                self._rows[i] = self._rows[last]
                self._ids[i] = moved
                self._row_of[moved] = i
            self._ids.pop()

    def similarities(self, query: RetrievalFeatures) -> np.ndarray:
        """SIM(query, row) for every row, in `ids` order. -> (N,)"""
        with self._lock:
            return self._similarities(feature_vector(query))

    def top_k(self, query: RetrievalFeatures, k: int = 1) -> list[Match]:
        """The min(k, N) most similar experiences, most similar first; [] for an empty index."""
        if k < 1:
            raise ValueError(f"k: must be >= 1, got {k}")
        q = feature_vector(query)
        with self._lock:
            n = len(self._ids)
            if n == 0:
                return []
            s = self._similarities(q)
            return [Match(self._ids[i], float(s[i])) for i in _top_indices(s, k)]

    def _similarities(self, q: np.ndarray) -> np.ndarray:
        w = self.weights
        rows = self._rows[: len(self._ids)]
        linear = np.concatenate([w.w_hu * q[_HU], w.w_b1 * q[_B1], w.w_b2 * q[_B2], [0.0]]).astype(rows.dtype)
        s = rows @ linear
        # w_p (1 - |p - p_q|) in place: at 10^6 rows every fresh temporary costs about as much as the arithmetic.
        gap = np.subtract(rows[:, _P], rows.dtype.type(q[_P]))
        np.abs(gap, out=gap)
        gap *= -w.w_p
        gap += w.w_p
        s += gap
        if not np.any(q[_HU]):
            # A zero query Hu vector matches zero rows with cosine 1 (module docstring); the mat-vec gave 0.
            s += w.w_hu * ~np.any(rows[:, _HU], axis=1)
        return s


def _top_indices(s: np.ndarray, k: int) -> np.ndarray:
    """Indices of the min(k, N) largest entries of s, largest first. (N,) -> (min(k, N),)"""
    if k == 1:
        return np.array([int(np.argmax(s))])
    n = len(s)
    m = n // _CHUNK
    if k < n and m >= k:
        # The k-th largest chunk maximum bounds the k-th largest entry from below (k chunks each reach it), so the
        # entries at or above it are a small candidate set: much cheaper than arg-partitioning all N.
        threshold = np.partition(s[: m * _CHUNK].reshape(m, _CHUNK).max(axis=1), m - k)[m - k]
        candidates = np.flatnonzero(s >= threshold)
    else:
        candidates = np.arange(n)
    if len(candidates) > k:
        candidates = candidates[np.argpartition(-s[candidates], k - 1)[:k]]
    return candidates[np.argsort(-s[candidates], kind="stable")]
