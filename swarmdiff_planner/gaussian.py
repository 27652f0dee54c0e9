"""Batched 2-D Gaussian math: states, W2, optimal transport maps, geodesics, CVaR.

A Gaussian state is `[x, y, sigma_x, sigma_y, rho]` (metres, metres, metres, metres, -),
with covariance `[[sx^2, rho sx sy], [rho sx sy, sy^2]]` (design.md section 5).

Every function takes numpy arrays or torch tensors with any leading batch shape and
returns the same kind. The math is written once, in torch (so it is differentiable for
diffusion guidance); numpy inputs are converted to float64 tensors and back.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import TypeVar

import numpy as np
import torch

Array = TypeVar("Array", np.ndarray, torch.Tensor)

# Floor for determinants and traces, so square roots stay differentiable at degenerate input.
_EPS = 1e-12
# Floor of the W2 cross term's and the matrix root's determinants: sub-millimetre Gaussians
# have det S < _EPS m^4, where _EPS would bias them; 1e-30 is still a float32 normal.
_TINY = 1e-30


def _numpy_or_torch(fn: Callable) -> Callable:
    """Run a torch implementation on numpy input too: convert in, convert out."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if any(isinstance(a, torch.Tensor) for a in (*args, *kwargs.values())):
            return fn(*args, **kwargs)

        def to_torch(a):
            if isinstance(a, (np.ndarray, list, tuple)):
                return torch.from_numpy(np.require(a, dtype=np.float64, requirements="W"))
            return a

        out = fn(*map(to_torch, args), **{k: to_torch(v) for k, v in kwargs.items()})
        if isinstance(out, tuple):
            return tuple(o.numpy() for o in out)
        return out.numpy()

    return wrapper


def _eye2(like: torch.Tensor) -> torch.Tensor:
    return torch.eye(2, dtype=like.dtype, device=like.device)


def _det2(m: torch.Tensor) -> torch.Tensor:
    # Closed form: several times faster than torch.linalg.det on small batched matrices.
    return m[..., 0, 0] * m[..., 1, 1] - m[..., 0, 1] * m[..., 1, 0]


def _inv2(m: torch.Tensor) -> torch.Tensor:
    adj = torch.stack([torch.stack([m[..., 1, 1], -m[..., 0, 1]], -1),
                       torch.stack([-m[..., 1, 0], m[..., 0, 0]], -1)], -2)
    return adj / _det2(m)[..., None, None]


@_numpy_or_torch
def state_to_cov(state: Array) -> tuple[Array, Array]:
    """Split states (..., 5) into means (..., 2) and covariances (..., 2, 2)."""
    sx, sy, rho = state[..., 2], state[..., 3], state[..., 4]
    off = rho * sx * sy
    cov = torch.stack([torch.stack([sx * sx, off], -1), torch.stack([off, sy * sy], -1)], -2)
    return state[..., :2], cov


@_numpy_or_torch
def cov_to_state(mean: Array, cov: Array) -> Array:
    """Join means (..., 2) and covariances (..., 2, 2) into states (..., 5)."""
    sx = torch.sqrt(cov[..., 0, 0].clamp_min(_EPS))
    sy = torch.sqrt(cov[..., 1, 1].clamp_min(_EPS))
    rho = cov[..., 0, 1] / (sx * sy)
    return torch.cat([mean, torch.stack([sx, sy, rho], -1)], -1)


@_numpy_or_torch
def sqrtm_spd(m: Array) -> Array:
    """Principal square root of 2x2 SPD matrices (..., 2, 2), closed form.

    sqrt(M) = (M + sqrt(det M) I) / sqrt(tr M + 2 sqrt(det M)). The floors are `_TINY`:
    `ot_map` takes the root of S1^1/2 S2 S1^1/2, whose determinant is sigma^8 (1e-22 m^4
    for 2 mm Gaussians), so an `_EPS` floor made its root, and the map, wrong by orders of
    magnitude for Gaussians under about 3 cm.
    """
    s = torch.sqrt(_det2(m).clamp_min(_TINY))
    t = torch.sqrt((m[..., 0, 0] + m[..., 1, 1] + 2.0 * s).clamp_min(_TINY))
    return (m + s[..., None, None] * _eye2(m)) / t[..., None, None]


@_numpy_or_torch
def w2_squared(m1: Array, s1: Array, m2: Array, s2: Array) -> Array:
    """Squared 2-Wasserstein distance (...,) in m^2 between N(m1, s1) and N(m2, s2).

    |m1 - m2|^2 + tr(S1 + S2 - 2 (S1^1/2 S2 S1^1/2)^1/2), with the cross term in closed
    form for 2 x 2: tr(M^1/2) = sqrt(tr M + 2 sqrt(det M)) (the square roots of M's two
    eigenvalues summed), tr M = tr(S1 S2) and det M = det S1 det S2, so no matrix root.
    """
    tr_prod = (s1 * s2.transpose(-1, -2)).sum((-1, -2))
    root_det = torch.sqrt(_det2(s1).clamp_min(_TINY)) * torch.sqrt(_det2(s2).clamp_min(_TINY))
    cross = torch.sqrt((tr_prod + 2.0 * root_det).clamp_min(_TINY))
    trace = s1[..., 0, 0] + s1[..., 1, 1] + s2[..., 0, 0] + s2[..., 1, 1]
    return ((m1 - m2) ** 2).sum(-1) + (trace - 2.0 * cross).clamp_min(0.0)


@_numpy_or_torch
def w2_distance(m1: Array, s1: Array, m2: Array, s2: Array) -> Array:
    """2-Wasserstein distance (...,) in metres."""
    return torch.sqrt(w2_squared(m1, s1, m2, s2).clamp_min(_EPS))


@_numpy_or_torch
def w2_states(a: Array, b: Array) -> Array:
    """2-Wasserstein distance (...,) in metres between Gaussian states (..., 5)."""
    m1, s1 = state_to_cov(a)
    m2, s2 = state_to_cov(b)
    return w2_distance(m1, s1, m2, s2)


def w2_lengths(trajectories: np.ndarray) -> np.ndarray:
    """(...,) metres: W2 lengths of Gaussian trajectories (..., T, 5), the sums of the W2
    distances between consecutive states."""
    return w2_states(trajectories[..., :-1, :], trajectories[..., 1:, :]).sum(-1)


def w2_states_and_slopes(a: torch.Tensor, b: torch.Tensor
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """`w2_states` (...,) metres between states a and b, given channel first (5, ...) each,
    and its derivatives in a's and b's five values, channel first (5, ...) each, written
    out (`TransportCost.gradient`: autograd through `w2_distance` costs several times the
    arithmetic; and each channel a contiguous plane, as elementwise ops on stride-5
    channels take twice as long).

    In state values, with q = sx sy sqrt(1 - rho^2) = sqrt(det S): W2^2 = |ma - mb|^2 +
    sx_a^2 + sy_a^2 + sx_b^2 + sy_b^2 - 2 sqrt(P + 2 q_a q_b), P = tr(S_a S_b) =
    sx_a^2 sx_b^2 + sy_a^2 sy_b^2 + 2 rho_a rho_b sx_a sy_a sx_b sy_b; the floors of
    `w2_squared` and `w2_distance` are kept (zero slope where one holds)."""
    mxa, mya, sxa, sya, ra = a
    mxb, myb, sxb, syb, rb = b
    dx, dy = mxa - mxb, mya - myb
    pa, pb = sxa * sya, sxb * syb
    ca, cb = 1 - ra * ra, 1 - rb * rb
    det_a, det_b = pa * pa * ca, pb * pb * cb
    qa, qb = det_a.clamp_min(_TINY).sqrt(), det_b.clamp_min(_TINY).sqrt()
    sxa2, sya2, sxb2, syb2 = sxa * sxa, sya * sya, sxb * sxb, syb * syb
    inner = sxa2 * sxb2 + sya2 * syb2 + 2.0 * (ra * rb * pa * pb + qa * qb)
    cross = inner.clamp_min(_TINY).sqrt()
    tail = sxa2 + sya2 + sxb2 + syb2 - 2.0 * cross
    w2sq = dx * dx + dy * dy + tail.clamp_min(0.0)
    w2 = w2sq.clamp_min(_EPS).sqrt()
    # d W2 / d W2^2, then d W2^2 / d cross, d cross / d inner, d q / d det.
    outer = (w2sq > _EPS) / (2.0 * w2)
    on_tail = outer * (tail > 0)
    d_inner = -on_tail * (inner > _TINY) / cross

    def side(sx, sy, r, det, q, rest, prod, sx2, sy2, r_o, q_o, prod_o, sxo2, syo2):
        d_q = d_inner * q_o * (det > _TINY) / q
        coupled = r * r_o * prod_o
        shrink = d_q * rest
        return (2.0 * (on_tail * sx + d_inner * (sx * sxo2 + coupled * sy) + shrink * sx * sy2),
                2.0 * (on_tail * sy + d_inner * (sy * syo2 + coupled * sx) + shrink * sy * sx2),
                2.0 * prod * (d_inner * r_o * prod_o - d_q * r * prod))

    gx, gy = 2.0 * outer * dx, 2.0 * outer * dy
    d_a = torch.stack([gx, gy, *side(sxa, sya, ra, det_a, qa, ca, pa, sxa2, sya2,
                                     rb, qb, pb, sxb2, syb2)])
    d_b = torch.stack([-gx, -gy, *side(sxb, syb, rb, det_b, qb, cb, pb, sxb2, syb2,
                                       ra, qa, pa, sxa2, sya2)])
    return w2, d_a, d_b


@_numpy_or_torch
def ot_map(s1: Array, s2: Array) -> Array:
    """Linear part A (..., 2, 2) of the optimal transport map T(x) = m2 + A (x - m1).

    A = S1^-1/2 (S1^1/2 S2 S1^1/2)^1/2 S1^-1/2, symmetric positive definite; it pushes
    N(m1, S1) exactly onto N(m2, S2).
    """
    r1 = sqrtm_spd(s1)
    r1_inv = _inv2(r1)
    return r1_inv @ sqrtm_spd(r1 @ s2 @ r1) @ r1_inv


@_numpy_or_torch
def mccann_interpolate(
    m1: Array, s1: Array, m2: Array, s2: Array, t: Array | float, a: Array | None = None
) -> tuple[Array, Array]:
    """Point at fraction t in [0, 1] of the W2 geodesic from N(m1, s1) to N(m2, s2).

    McCann interpolation: mean (1-t) m1 + t m2, covariance C S1 C with C = (1-t) I + t A.
    `t` broadcasts against the batch shape. `a` is `ot_map(s1, s2)` if the caller has it
    (many points on one geodesic). Returns means (..., 2), covariances (..., 2, 2).
    """
    t = torch.as_tensor(t, dtype=m1.dtype, device=m1.device)
    if a is None:
        a = ot_map(s1, s2)
    c = (1.0 - t)[..., None, None] * _eye2(a) + t[..., None, None] * a
    mean = (1.0 - t)[..., None] * m1 + t[..., None] * m2
    return mean, c @ s1 @ c.transpose(-1, -2)


def cvar_factor(alpha: float) -> float:
    """phi(Phi^-1(1 - alpha)) / alpha: the CVaR multiplier of a standard normal's tail."""
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must lie in (0, 1), got {alpha}")
    z = torch.special.ndtri(torch.tensor(1.0 - alpha, dtype=torch.float64)).item()
    return math.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi) / alpha


@_numpy_or_torch
def cvar_collision(distance: Array, normal: Array, cov: Array, alpha: float) -> Array:
    """CVaR_alpha of eta = -s(p) for p ~ N(mu, cov), with s linearised at mu.

    distance: (...,) signed distance s(mu), metres; normal: (..., 2) its gradient (unit);
    cov: (..., 2, 2). Returns (...,) metres: -s(mu) + sqrt(n^T cov n) phi(Phi^-1(1-a)) / a.
    A state is safe at level alpha when this is at most -(robot radius) (or a margin).
    """
    var = (normal[..., None, :] @ cov @ normal[..., :, None])[..., 0, 0]
    return -distance + torch.sqrt(var.clamp_min(_EPS)) * cvar_factor(alpha)
