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
        return logsumexp(_log_pdf(*_offsets(points, self.means), self.covs)
                         + np.log(self.weights), axis=1)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n points (n, 2) drawn from the mixture."""
        comp = rng.choice(self.k, size=n, p=self.weights / self.weights.sum())
        chol = np.linalg.cholesky(self.covs)
        z = rng.standard_normal((n, 2))
        return self.means[comp] + np.einsum("nij,nj->ni", chol[comp], z)


def _offsets(points: np.ndarray, means: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x and y offsets (..., N, K) of points (N, 2) from component means (..., K, 2)."""
    return (points[:, None, 0] - means[..., None, :, 0],
            points[:, None, 1] - means[..., None, :, 1])


def _log_pdf(dx: np.ndarray, dy: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """(..., N, K) log N of offsets dx, dy (..., N, K) under covariances (..., K, 2, 2), the
    2 x 2 inverse and determinant written out (numpy's batched linalg and a three-operand
    einsum took most of an EM iteration)."""
    a, b, c = (v[..., None, :] for v in (covs[..., 0, 0], covs[..., 0, 1], covs[..., 1, 1]))
    det = a * c - b * b
    maha = (c * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / det
    return -0.5 * (maha + np.log(det) + 2.0 * np.log(2.0 * np.pi))


def _logsumexp_rows(x: np.ndarray) -> np.ndarray:
    """(...,) log sum_k exp(x[..., k]) of finite x (..., K): scipy's logsumexp costs more in
    argument handling than this small array's arithmetic."""
    top = x.max(axis=-1)
    return top + np.log(np.exp(x - top[..., None]).sum(axis=-1))


def _em(points: np.ndarray, k: int, rng: np.random.Generator, restarts: int, max_iter: int,
        tol: float, reg: float) -> tuple[GMM, float]:
    """EM from `restarts` k-means++ starts, run side by side (one iteration of all of them
    costs little more than one of one: at 500 points numpy's call overhead dominates), each
    until its own log-likelihood gain falls below tol * N. Returns the mixture of highest
    total log-likelihood (the first of equals) and that log-likelihood."""
    n = len(points)
    resp = np.stack([np.eye(k)[kmeans2(points, k, minit="++", seed=rng)[1]]
                     for _ in range(restarts)])  # (R, N, K)
    live = np.arange(restarts)  # the restarts still iterating, rows of resp
    prev = np.full(restarts, -np.inf)
    done: dict[int, tuple[GMM, float]] = {}
    for it in range(max_iter):
        nk = resp.sum(1) + 1e-12
        means = resp.transpose(0, 2, 1) @ points / nk[..., None]
        dx, dy = _offsets(points, means)
        rdx, rdy = resp * dx, resp * dy
        # The four sums of the batched einsum "rnki,rnkj->rkij", term for term (so the same
        # floats), at a tenth of its time.
        covs = np.stack([np.einsum("rnk,rnk->rk", u, v) for u in (rdx, rdy) for v in (dx, dy)],
                        -1).reshape(-1, k, 2, 2)
        covs = covs / nk[..., None, None] + reg * np.eye(2)
        joint = _log_pdf(dx, dy, covs) + np.log(nk / n)[:, None]
        ll_each = _logsumexp_rows(joint)
        resp = np.exp(joint - ll_each[..., None])
        ll = ll_each.sum(-1)
        stop = (ll - prev < tol * n) | (it == max_iter - 1)
        for j in np.flatnonzero(stop):
            done[int(live[j])] = GMM(nk[j] / n, means[j], covs[j]), float(ll[j])
        live, resp, prev = live[~stop], resp[~stop], ll[~stop]
        if not len(live):
            break
    return max((done[r] for r in range(restarts)), key=lambda r: r[1])


def fit_gmm(
    points: np.ndarray,
    k: int | None = None,
    k_max: int = 4,
    seed: int = 0,
    restarts: int = 3,
    max_iter: int = 100,
    tol: float = 1e-6,
    reg: float = 1e-4,
) -> GMM:
    """EM fit of robot positions (N, 2), metres.

    With `k` None the component count in 1..k_max is chosen by BIC. `reg` (m^2) is added
    to every covariance so a component over a few robots stays well conditioned.
    Deterministic for a given seed. `max_iter` 100 (scikit-learn's default) rather than
    200: the fits with more components than a swarm has clusters creep on to the cap (a
    500-robot goal grid: k = 3 and 4 for 0.3 s of a 0.45 s fit), and on the 108 start and
    goal sets of params/scenarios with seeds 0-2 the chosen mixture is the same to the bit.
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
        gmm, ll = _em(points, kk, rng, restarts, max_iter, tol, reg)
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
