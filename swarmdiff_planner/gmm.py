"""Gaussian mixtures of robot positions: the swarm's macroscopic state.

EM is written here (about 40 lines, vectorized over points and components) rather than
taken from scikit-learn, to keep that dependency out of the ground station.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.cluster.vq import kmeans2
from scipy.special import logsumexp

from swarmdiff_planner.gaussian import cov_to_state


@dataclass(frozen=True)
class GMM:
    """A 2-D Gaussian mixture. weights (K,), means (K, 2) metres, covs (K, 2, 2) m^2."""

    weights: np.ndarray
    means: np.ndarray
    covs: np.ndarray

    def __post_init__(self) -> None:
        k = len(self.weights)
        if self.means.shape != (k, 2) or self.covs.shape != (k, 2, 2):
            raise ValueError(
                f"GMM shapes disagree: weights ({k},), means {self.means.shape}, "
                f"covs {self.covs.shape}"
            )

    @property
    def k(self) -> int:
        return len(self.weights)

    def states(self) -> np.ndarray:
        """Component states (K, 5): [x, y, sigma_x, sigma_y, rho]."""
        return cov_to_state(self.means, self.covs)

    def log_density(self, points: np.ndarray) -> np.ndarray:
        """Log density (N,) at points (N, 2)."""
        return logsumexp(_component_log_pdf(points, self) + np.log(self.weights), axis=1)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n points (n, 2) drawn from the mixture."""
        comp = rng.choice(self.k, size=n, p=self.weights / self.weights.sum())
        chol = np.linalg.cholesky(self.covs)
        z = rng.standard_normal((n, 2))
        return self.means[comp] + np.einsum("nij,nj->ni", chol[comp], z)


def _component_log_pdf(points: np.ndarray, gmm: GMM) -> np.ndarray:
    """(N, K) log N(points | mean_k, cov_k), the 2 x 2 inverse and determinant written out
    (numpy's batched linalg and a three-operand einsum took most of an EM iteration)."""
    dx = points[:, None, 0] - gmm.means[None, :, 0]
    dy = points[:, None, 1] - gmm.means[None, :, 1]
    a, b, c = gmm.covs[:, 0, 0], gmm.covs[:, 0, 1], gmm.covs[:, 1, 1]
    det = a * c - b * b
    maha = (c * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / det
    return -0.5 * (maha + np.log(det) + 2.0 * np.log(2.0 * np.pi))


def _logsumexp_rows(x: np.ndarray) -> np.ndarray:
    """(N,) log sum_k exp(x[n, k]) of finite x (N, K): scipy's logsumexp costs more in
    argument handling than this small array's arithmetic."""
    top = x.max(axis=1)
    return top + np.log(np.exp(x - top[:, None]).sum(axis=1))


def _em(points: np.ndarray, k: int, rng: np.random.Generator, max_iter: int, tol: float,
        reg: float) -> tuple[GMM, float]:
    """One EM run from a k-means++ start. Returns the mixture and its total log-likelihood."""
    n = len(points)
    _, labels = kmeans2(points, k, minit="++", seed=rng)
    resp = np.eye(k)[labels]
    prev = -np.inf
    for _ in range(max_iter):
        nk = resp.sum(0) + 1e-12
        means = resp.T @ points / nk[:, None]
        diff = points[:, None, :] - means[None]
        covs = np.einsum("nki,nkj->kij", resp[:, :, None] * diff, diff) / nk[:, None, None]
        covs += reg * np.eye(2)
        gmm = GMM(nk / n, means, covs)
        joint = _component_log_pdf(points, gmm) + np.log(gmm.weights)
        ll_each = _logsumexp_rows(joint)
        resp = np.exp(joint - ll_each[:, None])
        ll = float(ll_each.sum())
        if ll - prev < tol * n:
            break
        prev = ll
    return gmm, ll


def fit_gmm(
    points: np.ndarray,
    k: int | None = None,
    k_max: int = 4,
    seed: int = 0,
    restarts: int = 3,
    max_iter: int = 200,
    tol: float = 1e-6,
    reg: float = 1e-4,
) -> GMM:
    """EM fit of robot positions (N, 2), metres.

    With `k` None the component count in 1..k_max is chosen by BIC. `reg` (m^2) is added
    to every covariance so a component over a few robots stays well conditioned.
    Deterministic for a given seed.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) == 0:
        raise ValueError(f"points must be (N, 2) with N >= 1, got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError("points contain NaN or infinite values")
    n = len(points)
    candidates = [k] if k is not None else range(1, min(k_max, n) + 1)
    rng = np.random.default_rng(seed)
    best, best_bic = None, np.inf
    for kk in candidates:
        if kk > n:
            raise ValueError(f"cannot fit {kk} components to {n} points")
        gmm, ll = max((_em(points, kk, rng, max_iter, tol, reg) for _ in range(restarts)),
                      key=lambda r: r[1])
        bic = -2.0 * ll + (6 * kk - 1) * np.log(n)
        if bic < best_bic:
            best, best_bic = gmm, bic
    return best


def sample_free(
    gmm: GMM,
    n: int,
    seed: int,
    clearance: Callable[[np.ndarray], np.ndarray],
    min_clearance: float,
    min_separation: float,
    max_draws: int = 200,
) -> np.ndarray:
    """Draw n points (n, 2) from `gmm` that lie in free space and keep apart.

    `clearance(points (M, 2)) -> (M,)` gives each point's distance to the nearest obstacle
    or wall (metres); a point is kept if that is at least `min_clearance` and it lies at
    least `min_separation` from every point kept before it. Deterministic by seed.
    Raises ValueError if `max_draws` batches cannot supply n points, or one adds none.
    """
    rng = np.random.default_rng(seed)
    kept = np.zeros((0, 2))
    for _ in range(max_draws):
        before = len(kept)
        cand = gmm.sample(max(4 * n, 64), rng)
        cand = cand[clearance(cand) >= min_clearance]
        for p in cand:
            if len(kept) == n:
                return kept
            if len(kept) == 0 or np.min(np.sum((kept - p) ** 2, axis=1)) >= min_separation**2:
                kept = np.vstack([kept, p])
        if len(kept) == n:
            return kept
        if len(kept) == before:
            break  # a whole batch added nothing: the mixture is full
    raise ValueError(
        f"could place only {len(kept)} of {n} robots in free space from this GMM "
        f"(clearance {min_clearance} m, separation {min_separation} m): widen the covariances"
    )
