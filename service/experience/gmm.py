"""Weighted Gaussian mixtures of the paper's §3.3: positions in R^3 and orientations through a tangent space of S^3.

Weighted EM. The paper's E-step folds the sample weight into the responsibility (gamma_ik = w_i pi_k N / sum_j ...)
and its M-step multiplies by w_i again, which would count each weight twice. Here the responsibility is the plain
posterior r_ik = pi_k N_ik / sum_j pi_j N_ij and every M-step sum carries the normalised weight w_i / S once:
    pi_k = sum_i w_i r_ik,   mu_k = sum_i w_i r_ik x_i / sum_i w_i r_ik,
    Sigma_k = sum_i w_i r_ik (x_i - mu_k)(x_i - mu_k)^T / sum_i w_i r_ik + lambda I.
With this form, integer weights give exactly the fit of the data repeated that many times, which is what "the weight
reflects the importance of the point" should mean.

Model order. `fit_bic` tries K = 1..5 (both ends included by default) and keeps the lowest weighted BIC. A risk cell
is a few centimetres wide and holds a few hundred samples, so more than a handful of modes is noise; 5 full-covariance
components in R^3 already have 49 parameters.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from service.scene.geometry import align_signs, normalize, quat_conjugate, quat_multiply

DEFAULT_REG = 1e-6
"""lambda of the covariance regulariser lambda*I, in squared data units: a floor of (1 mm)^2 on position variances
(metres) and (1 mrad)^2 on tangent-space variances (radians). Far below a cell's spread, so it only stops a component
from collapsing onto one sample."""
DEFAULT_K_RANGE = (1, 5)
WEIGHT_SUM_TOL = 1e-6
QUAT_NORM_TOL = 1e-6


def _normalised_weights(x: np.ndarray, w: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(n, d) samples and (n,) non-negative weights -> (x, w / S) with S = sum(w)."""
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"x: expected a non-empty (n, d) array, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("x: non-finite values")
    w = np.ones(len(x)) if w is None else np.asarray(w, dtype=float)
    if w.shape != (len(x),):
        raise ValueError(f"w: expected shape ({len(x)},), got {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError("w: weights must be finite and >= 0")
    s = w.sum()
    if not s > 0:
        raise ValueError("w: weights sum to 0")
    return x, w / s


def _draw(rng: np.random.Generator, p: np.ndarray) -> int:
    """Index drawn with probability proportional to p by inverting the cumulative sum.

    Inverting the CDF with one uniform (rather than rng.choice) makes the draw on weighted data land on the same
    point as the draw on the same data repeated by integer weights."""
    c = np.cumsum(p)
    return int(min(np.searchsorted(c, rng.random() * c[-1], side="right"), len(p) - 1))


def _kmeans_pp_means(x: np.ndarray, w: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Weighted k-means++ seeds: each next seed drawn with probability ~ w_i * D_i^2. (n, d) -> (k, d)."""
    idx = [_draw(rng, w)]
    d2 = np.sum((x - x[idx[0]]) ** 2, axis=1)
    for _ in range(1, k):
        p = w * d2
        idx.append(_draw(rng, p if p.sum() > 0 else w))
        d2 = np.minimum(d2, np.sum((x - x[idx[-1]]) ** 2, axis=1))
    return x[idx].copy()


def _log_gaussians(x: np.ndarray, means: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """log N(x_i; mu_k, Sigma_k) for (n, d) x, (K, d) means, (K, d, d) covariances -> (n, K).

    Whitens with the inverse Cholesky factor and a plain matmul: LAPACK's triangular solve is multi-threaded in
    OpenBLAS and, on a loaded machine, 40x slower than this for the tiny systems of a risk cell."""
    d = x.shape[1]
    chol = np.linalg.cholesky(covariances)
    whiten_t = np.swapaxes(np.linalg.inv(chol), 1, 2)
    log_det = 2.0 * np.sum(np.log(np.diagonal(chol, axis1=1, axis2=2)), axis=1)
    maha = np.stack([np.sum(((x - mu) @ wt) ** 2, axis=1) for mu, wt in zip(means, whiten_t)], axis=1)
    return -0.5 * (d * np.log(2.0 * np.pi) + log_det + maha)


def _logsumexp(a: np.ndarray) -> np.ndarray:
    """log sum_k exp(a_ik) over the last axis without overflow. (n, K) -> (n,)"""
    m = np.max(a, axis=1, keepdims=True)
    return (m + np.log(np.sum(np.exp(a - m), axis=1, keepdims=True)))[:, 0]


def _array(d: dict[str, Any], key: str, ndim: int) -> np.ndarray:
    if key not in d:
        raise ValueError(f"{key}: missing")
    try:
        a = np.asarray(d[key], dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{key}: not a numeric array ({e})") from None
    if a.ndim != ndim:
        raise ValueError(f"{key}: expected {ndim} dimensions, got shape {a.shape}")
    return a


@dataclass(frozen=True, eq=False)
class WeightedGMM:
    """A full-covariance Gaussian mixture in R^d fitted by weighted EM."""

    weights: np.ndarray
    """(K,) mixing weights pi_k, summing to 1."""
    means: np.ndarray
    """(K, d) component means."""
    covariances: np.ndarray
    """(K, d, d) symmetric positive definite covariances (lambda*I included)."""
    n_iter: int | None = None
    """EM iterations of the fit; None for a model loaded with `from_dict`."""
    converged: bool | None = None
    """Whether the mean weighted log-likelihood changed by less than tol; None for a loaded model."""

    @property
    def n_components(self) -> int:
        return len(self.weights)

    @property
    def dim(self) -> int:
        return self.means.shape[1]

    @cached_property
    def _chol(self) -> np.ndarray:
        return np.linalg.cholesky(self.covariances)

    @classmethod
    def fit(cls, x: np.ndarray, w: np.ndarray | None, n_components: int, seed: int = 0, reg: float = DEFAULT_REG,
            tol: float = 1e-6, max_iter: int = 500) -> "WeightedGMM":
        """Weighted EM from k-means++ seeds. x: (n, d); w: (n,) >= 0 (None: all 1); tol on the change of the mean
        weighted log-likelihood (nats per unit weight). Components whose weight underflows to 0 are dropped."""
        x, w = _normalised_weights(x, w)
        if n_components < 1 or np.count_nonzero(w) < n_components:
            raise ValueError(f"n_components: need 1 <= K <= {np.count_nonzero(w)} (samples with weight > 0)")
        d = x.shape[1]
        rng = np.random.default_rng(seed)
        means = _kmeans_pp_means(x, w, n_components, rng)
        centred = x - w @ x
        cov0 = (w[:, None] * centred).T @ centred + reg * np.eye(d)
        covs = np.repeat(cov0[None], n_components, axis=0)
        pis = np.full(n_components, 1.0 / n_components)
        ll_old, converged, it = -np.inf, False, 0
        for it in range(1, max_iter + 1):
            with np.errstate(divide="ignore"):
                log_p = np.log(pis) + _log_gaussians(x, means, covs)
            lse = _logsumexp(log_p)
            ll = float(w @ lse)
            wr = w[:, None] * np.exp(log_p - lse[:, None])
            nk = wr.sum(axis=0)
            alive = nk > 0
            pis = nk / nk.sum()
            means = np.where(alive[:, None], (wr.T @ x) / np.where(alive, nk, 1.0)[:, None], means)
            for k in np.flatnonzero(alive):
                c = x - means[k]
                s = (wr[:, k, None] * c).T @ c / nk[k]
                covs[k] = 0.5 * (s + s.T) + reg * np.eye(d)
            if abs(ll - ll_old) < tol:
                converged = True
                break
            ll_old = ll
        keep = pis > 0
        return cls(weights=pis[keep] / pis[keep].sum(), means=means[keep], covariances=covs[keep],
                   n_iter=it, converged=converged)

    @classmethod
    def fit_bic(cls, x: np.ndarray, w: np.ndarray | None, k_range: tuple[int, int] = DEFAULT_K_RANGE, seed: int = 0,
                reg: float = DEFAULT_REG, tol: float = 1e-6, max_iter: int = 500) -> "WeightedGMM":
        """The fit with the lowest `bic` over K in [k_range[0], k_range[1]] (inclusive), K capped at the number of
        distinct samples of positive weight; ties go to the smaller K."""
        x, wn = _normalised_weights(x, w)
        k_max = min(k_range[1], len(np.unique(x[wn > 0], axis=0)))
        if k_range[0] < 1 or k_max < k_range[0]:
            raise ValueError(f"k_range: {k_range} is empty for {k_max} distinct weighted samples")
        fits = [cls.fit(x, wn, k, seed=seed, reg=reg, tol=tol, max_iter=max_iter) for k in range(k_range[0], k_max + 1)]
        scores = [g.bic(x, wn) for g in fits]
        return fits[int(np.argmin(scores))]

    def bic(self, x: np.ndarray, w: np.ndarray | None = None) -> float:
        """Weighted BIC = -2 n_eff sum_i (w_i/S) log p(x_i) + n_params ln(n_eff).

        n_eff is Kish's effective sample size S^2 / sum w_i^2: invariant to the weights' scale (the paper min-max
        normalises them to [0, 1], an arbitrary scale) and equal to n for uniform weights."""
        x, w = _normalised_weights(x, w)
        n_eff = 1.0 / float(np.sum(w * w))
        k, d = self.n_components, self.dim
        n_params = (k - 1) + k * d + k * d * (d + 1) // 2
        return -2.0 * n_eff * float(w @ self.log_pdf(x)) + n_params * np.log(n_eff)

    def log_pdf(self, x: np.ndarray) -> np.ndarray:
        """(n, d) -> (n,) log density of the mixture."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        with np.errstate(divide="ignore"):
            return _logsumexp(np.log(self.weights) + _log_gaussians(x, self.means, self.covariances))

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n draws -> (n, d)."""
        # validate() lets weights sum to 1 +- 1e-6; rng.choice demands ~1e-8.
        comp = rng.choice(self.n_components, size=n, p=self.weights / self.weights.sum())
        z = rng.standard_normal((n, self.dim))
        return self.means[comp] + np.einsum("nij,nj->ni", self._chol[comp], z)

    def to_dict(self) -> dict[str, Any]:
        return {"weights": self.weights.tolist(), "means": self.means.tolist(),
                "covariances": self.covariances.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any], validate: bool = True) -> "WeightedGMM":
        g = cls(weights=_array(d, "weights", 1), means=_array(d, "means", 2), covariances=_array(d, "covariances", 3))
        if validate:
            g.validate()
        return g

    def validate(self) -> None:
        """Raise ValueError naming the field unless shapes agree, all is finite, weights are >= 0 and sum to 1
        (tol 1e-6), and every covariance is symmetric positive definite."""
        k = len(self.weights)
        if self.weights.ndim != 1 or k == 0:
            raise ValueError(f"weights: expected a non-empty (K,) array, got shape {self.weights.shape}")
        if self.means.ndim != 2 or self.means.shape[0] != k or self.means.shape[1] == 0:
            raise ValueError(f"means: expected shape ({k}, d), got {self.means.shape}")
        d = self.means.shape[1]
        if self.covariances.shape != (k, d, d):
            raise ValueError(f"covariances: expected shape ({k}, {d}, {d}), got {self.covariances.shape}")
        for name in ("weights", "means", "covariances"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"{name}: non-finite values")
        if np.any(self.weights < 0):
            raise ValueError("weights: negative weight")
        if abs(self.weights.sum() - 1.0) > WEIGHT_SUM_TOL:
            raise ValueError(f"weights: sum {self.weights.sum():.9g} is not 1 (tol {WEIGHT_SUM_TOL})")
        for i, c in enumerate(self.covariances):
            if not np.allclose(c, c.T, rtol=1e-9, atol=1e-12 * max(1.0, float(np.abs(c).max()))):
                raise ValueError(f"covariances[{i}]: not symmetric")
            try:
                np.linalg.cholesky(c)
            except np.linalg.LinAlgError:
                raise ValueError(f"covariances[{i}]: not positive definite") from None


# --- Orientations: a WeightedGMM in the tangent space of S^3 at the weighted Karcher mean. ---
#
# Tangent convention: v = log_{q_ref}(q) is the rotation vector of the relative rotation q_ref^{-1} * q (axis times
# angle, radians, in q_ref's own frame), and exp_{q_ref}(v) = q_ref * [sin(|v|/2) v/|v|, cos(|v|/2)]. The paper's
# Eq. 17 writes the embedded S^3 log map theta/sin(theta) (q - q_ref cos theta), theta = arccos(q_ref . q): a 4-vector
# orthogonal to q_ref of length theta = half the rotation angle. Ours is the same tangent vector written in a fixed
# 3-D basis and doubled, so |v| is the rotation angle itself: that makes the data genuinely 3-D as the paper's GMM
# needs, and lambda and the covariances read in rad^2 of rotation. Each sample is first sign-aligned so that
# q_ref . q >= 0, because q and -q are one rotation and only the aligned one lies within pi of q_ref.


def log_map(q_ref: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Rotation vectors of q_ref^{-1} q (shortest arc). (4,), (n, 4) -> (n, 3), norms in [0, pi]."""
    r = quat_multiply(quat_conjugate(q_ref), normalize(q))
    r = np.where((r[:, 3] < 0)[:, None], -r, r)
    s = np.linalg.norm(r[:, :3], axis=1)
    # 2 atan2(s, w) / s -> 2 / w as s -> 0 (w -> 1): the rotation-vector limit without 0/0.
    scale = np.where(s > 1e-12, 2.0 * np.arctan2(s, r[:, 3]) / np.maximum(s, 1e-12),
                     2.0 / np.maximum(r[:, 3], 1e-12))
    return r[:, :3] * scale[:, None]


def exp_map(q_ref: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Unit quaternions q_ref * exp(v / 2). (4,), (n, 3) -> (n, 4)."""
    v = np.asarray(v, dtype=float)
    angle = np.linalg.norm(v, axis=1)
    # sin(angle/2) / angle written with np.sinc so that angle -> 0 needs no special case.
    r = np.concatenate([v * (0.5 * np.sinc(angle / (2.0 * np.pi)))[:, None], np.cos(angle / 2.0)[:, None]], axis=1)
    return normalize(quat_multiply(q_ref, r))


def karcher_mean(q: np.ndarray, w: np.ndarray, tol: float = 1e-10, max_iter: int = 100) -> np.ndarray:
    """Weighted Karcher mean (Eq. 16): q_ref <- exp_{q_ref}(sum_i w_i log_{q_ref}(q_i) / sum_i w_i) until the step is
    below tol (rad). (n, 4), (n,) -> (4,) unit, w > 0 hemisphere.

    Started at the principal eigenvector of sum_i w_i q_i q_i^T (Markley's average): it ignores the signs of q_i, so
    data straddling the q/-q seam starts next to its true mean."""
    q = normalize(q)
    w = np.asarray(w, dtype=float) / np.sum(w)
    q_ref = np.linalg.eigh((w[:, None] * q).T @ q)[1][:, -1]
    for _ in range(max_iter):
        step = w @ log_map(q_ref, q)
        q_ref = exp_map(q_ref, step[None])[0]
        if np.linalg.norm(step) < tol:
            break
    return q_ref if q_ref[3] >= 0 else -q_ref


@dataclass(frozen=True, eq=False)
class QuaternionGMM:
    """A distribution of orientations: a 3-D WeightedGMM over log_{mean}(q) (see the tangent convention above)."""

    mean: np.ndarray
    """(4,) unit quaternion [x, y, z, w], the weighted Karcher mean: the tangent space's base point."""
    tangent: WeightedGMM
    """The GMM over rotation vectors v = log_mean(q), d = 3."""

    @classmethod
    def fit(cls, q: np.ndarray, w: np.ndarray | None, n_components: int, seed: int = 0, reg: float = DEFAULT_REG,
            tol: float = 1e-6, max_iter: int = 500) -> "QuaternionGMM":
        """q: (n, 4) quaternions in any sign; w: (n,) >= 0 (None: all 1). See `WeightedGMM.fit`."""
        q, w = cls._prepare(q, w)
        mean = karcher_mean(q[w > 0], w[w > 0])
        v = log_map(mean, q)
        return cls(mean=mean, tangent=WeightedGMM.fit(v, w, n_components, seed, reg, tol, max_iter))

    @classmethod
    def fit_bic(cls, q: np.ndarray, w: np.ndarray | None, k_range: tuple[int, int] = DEFAULT_K_RANGE, seed: int = 0,
                reg: float = DEFAULT_REG, tol: float = 1e-6, max_iter: int = 500) -> "QuaternionGMM":
        q, w = cls._prepare(q, w)
        mean = karcher_mean(q[w > 0], w[w > 0])
        v = log_map(mean, q)
        return cls(mean=mean, tangent=WeightedGMM.fit_bic(v, w, k_range, seed, reg, tol, max_iter))

    @staticmethod
    def _prepare(q: np.ndarray, w: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        q = np.asarray(q, dtype=float)
        if q.ndim != 2 or q.shape[1] != 4:
            raise ValueError(f"q: expected (n, 4) quaternions, got shape {q.shape}")
        _, wn = _normalised_weights(q, w)
        norms = np.linalg.norm(q, axis=1)
        if np.any(norms < 1e-9):
            raise ValueError("q: zero quaternion")
        return q / norms[:, None], wn

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n draws -> (n, 4) unit quaternions, each on the mean's hemisphere (q . mean >= 0)."""
        return align_signs(exp_map(self.mean, self.tangent.sample(n, rng)), self.mean)

    def to_dict(self) -> dict[str, Any]:
        return {"mean": self.mean.tolist(), "tangent": self.tangent.to_dict()}

    @classmethod
    def from_dict(cls, d: dict[str, Any], validate: bool = True) -> "QuaternionGMM":
        if not isinstance(d.get("tangent"), dict):
            raise ValueError("tangent: missing or not an object")
        try:
            tangent = WeightedGMM.from_dict(d["tangent"], validate=False)
        except ValueError as e:
            raise ValueError(f"tangent.{e}") from None
        g = cls(mean=_array(d, "mean", 1), tangent=tangent)
        if validate:
            g.validate()
        return g

    def validate(self) -> None:
        """Raise ValueError naming the field unless the mean is a finite unit quaternion (tol 1e-6) and the tangent
        GMM is valid and 3-D."""
        if self.mean.shape != (4,) or not np.all(np.isfinite(self.mean)):
            raise ValueError(f"mean: expected 4 finite numbers, got {self.mean.tolist()}")
        if abs(np.linalg.norm(self.mean) - 1.0) > QUAT_NORM_TOL:
            raise ValueError(f"mean: norm {np.linalg.norm(self.mean):.9g} is not 1 (tol {QUAT_NORM_TOL})")
        try:
            self.tangent.validate()
        except ValueError as e:
            raise ValueError(f"tangent.{e}") from None
        if self.tangent.dim != 3:
            raise ValueError(f"tangent.means: expected d = 3, got {self.tangent.dim}")
