"""Cost guidance for the diffusion sampler (paper section 3.2, MPD style).

Each cost is a small class with one job: its value, differentiable in the states, and
its gradient written out (`gradient`: autograd's backward cost more than the costs
themselves on a sampler step; the tests check one against the other):

- `CollisionCost` (metres in, workspace units out: metres / L, L = max(W, H)):
  sum_j max(0, CVaR_alpha(-s(xi_j)) + clearance) / L (paper c_obs with epsilon =
  -clearance), s the ESDF through `World.distance_and_gradient_torch`.
- `TransportCost` (metres in, workspace units out): sum_j W2(xi_j, xi_j+1) / L, the W2
  length of the trajectory (c_dis).
- `SmoothnessCost`: the GP cost of design.md section 5 on the 10-D state (the 5
  normalised values of `diffusion.encode_states` and their rates) with a constant-velocity
  prior, time normalised to [0, 1]. In normalised values it is a fixed quadratic
  1/2 z^T H z per channel, so one set of weights serves an 8 m arena and a 200 m map.

`CostGuide` composes them. At a sampler step it decodes the step's mean mu to metres and
moves it by Sigma_t g with g = -sum_i lambda_i clip(grad c_i(mu)) over collision and
transport (paper eq. 5; each cost's gradient clipped per state to `grad_clip`, so no cost
swamps the others; each state moved by at most `max_step`), then applies the GP term as
a proximal step z <- argmin_z' |z' - z|^2 / 2 + tau c_GP(z') with tau = `smoothness` (a
linear solve; smoothing before the push instead halved the valid samples in tuning).
The GP term is a stiff quadratic (curvatures from 0.4 for the path's shape
to 8e8 for a state-to-state zig-zag): an explicit step Sigma_t lambda grad c_GP would be
unstable at the early steps' Sigma_t and ineffective at the late ones, while the proximal
step is the same first-order move for small tau and stable for any. With tau = 5e-6
wiggles shorter than about ten states are damped by over 90 % per step and the path's
shape (wavelengths of 50 states and more) by under 3 %. Endpoints stay fixed.
Weights, which steps are guided and the clips are `GuidanceConfig` fields. After the
sampler's steps, `CostGuide.repair` goes on guiding only the samples that still collide.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np
import torch

from swarmdiff_planner.compiled import compiled
from swarmdiff_planner.diffusion import decode_planes, workspace_frame
from swarmdiff_planner.gaussian import (
    cvar_factor,
    state_to_cov,
    w2_distance,
    w2_states_and_slopes,
)


class Cost(Protocol):
    """A differentiable trajectory cost."""

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        """states (B, 256, 5) metres -> cost (B,) in workspace units."""

    def gradient(self, states: torch.Tensor) -> torch.Tensor:
        """Channel-first states (5, B, 256) metres -> d cost / d states (5, B, 256),
        workspace units per state unit."""


class DistanceField(Protocol):
    """What `CollisionCost` needs from a map (`World` has it)."""

    def distance_and_gradient_torch(self, points: torch.Tensor
                                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """points (..., 2) metres -> signed distance (...) metres, gradient (..., 2)."""

    def field_and_slopes_torch(self, points: torch.Tensor
                               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(distance, d/dx, d/dy) channel first (3, ...), and their derivatives along x
        and along y (3, ...) each, per metre."""


class CollisionCost:
    """Hinge on the CVaR of the linearised signed distance (paper eq. c_obs).

    Args:
        field: the map's ESDF (walls included).
        scale: workspace size L in metres.
        alpha: CVaR risk level.
        clearance: metres the CVaR must stay below -0 by: the robot radius, the grid's
            error and any extra buffer.
    """

    def __init__(self, field: DistanceField, scale: float, alpha: float,
                 clearance: float) -> None:
        self.field = field
        self.scale = scale
        self.factor = cvar_factor(alpha)
        self.clearance = clearance

    def _cvar(self, shape: Sequence[torch.Tensor], dist: torch.Tensor,
              grad: Sequence[torch.Tensor]) -> tuple[torch.Tensor, ...]:
        """CVaR (B, T) metres and the terms `cost_and_gradient` reuses, from the states'
        sigma_x, sigma_y, rho (B, T) each, the distance (B, T) and its gradient's x and y
        (B, T) each."""
        sx, sy, rho = shape
        gx, gy = grad
        norm = torch.sqrt((gx * gx + gy * gy).clamp_min(1e-12))  # clamp inside: sqrt'(0) = inf
        nx, ny = gx / norm, gy / norm
        # n^T Sigma n, written out: batched 2 x 2 products cost more than the arithmetic.
        a, b = nx * sx, ny * sy
        var = a * a + b * b + 2.0 * rho * a * b
        root = var.clamp_min(1e-12).sqrt()
        return -dist + root * self.factor, nx, ny, norm, a, b, var, root

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        dist, grad = self.field.distance_and_gradient_torch(states[..., :2])
        cvar = self._cvar(states[..., 2:].unbind(-1), dist, grad.unbind(-1))[0]
        return torch.relu(cvar + self.clearance).sum(-1) / self.scale

    def gradient(self, states: torch.Tensor) -> torch.Tensor:
        """d cost / d states (5, B, T) of channel-first states (5, B, T), written out. The
        normal n = grad s / |grad s| turns with the mean, so the sigma term's slope in the
        mean runs through the gradient field's slopes:
        d sqrt(n^T S n) = (I - n n^T) S n / (|grad s| sqrt(.)) . d grad s."""
        return self.cost_and_gradient(states)[1]

    def cost_and_gradient(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The cost (B,) and `gradient` (5, B, T) of channel-first states (5, B, T) from one
        lookup of the field."""
        _, _, sx, sy, rho = states
        values, along_x, along_y = self.field.field_and_slopes_torch(states[:2].movedim(0, -1))
        cvar, nx, ny, norm, a, b, var, root = self._cvar((sx, sy, rho), values[0], values[1:])
        hinge = cvar + self.clearance
        cost = torch.relu(hinge).sum(-1) / self.scale
        # d cost / d sqrt(n^T S n) where the hinge is on, then d(n^T S n) / d n.
        on = (hinge > 0) / self.scale
        d_root = on * self.factor * (var > 1e-12) / (2.0 * root)
        vn_x, vn_y = 2.0 * sx * (a + rho * b), 2.0 * sy * (b + rho * a)
        along = vn_x * nx + vn_y * ny
        vg_x, vg_y = d_root * (vn_x - along * nx) / norm, d_root * (vn_y - along * ny) / norm
        d_mean = [-on * slope[0] + vg_x * slope[1] + vg_y * slope[2]
                  for slope in (along_x, along_y)]
        d_shape = [d_root * 2.0 * nx * (a + rho * b), d_root * 2.0 * ny * (b + rho * a),
                   d_root * 2.0 * a * b]
        return cost, torch.stack([*d_mean, *d_shape])


class TransportCost:
    """W2 length sum_j W2(xi_j, xi_j+1) of the trajectory, divided by L."""

    def __init__(self, scale: float) -> None:
        self.scale = scale

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        m, s = state_to_cov(states)
        return w2_distance(m[:, :-1], s[:, :-1], m[:, 1:], s[:, 1:]).sum(-1) / self.scale

    def gradient(self, states: torch.Tensor) -> torch.Tensor:
        """d cost / d states (5, B, T) of channel-first states (5, B, T), written out
        (`w2_states_and_slopes`)."""
        _, d_from, d_to = w2_states_and_slopes(states[..., :-1], states[..., 1:])
        out = torch.zeros_like(states)
        out[..., :-1] = d_from
        out[..., 1:] += d_to
        return out / self.scale


class SmoothnessCost:
    """GP prior cost 1/2 sum_t |Phi s_t - s_{t+1}|^2_{Q^-1} (design.md section 5) of
    normalised trajectories z (B, 256, 5).

    s_t = [z_t, dz_t/dt] per channel, time t in [0, 1] (dt = 1 / 255), rates by central
    differences (one-sided at the ends); Phi = [[I, dt I], [0, I]],
    Q^-1 = [[12/dt^3, -6/dt^2], [-6/dt^2, 4/dt]] (x) Qc^-1, Qc = diag(qc) (5,). The cost is
    1/2 sum_c z_c^T H z_c / qc_c with the constant `hessian` H (256, 256).
    """

    def __init__(self, qc: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0),
                 horizon: int = 256) -> None:
        self.qc = torch.tensor(qc, dtype=torch.float64)
        self.horizon = horizon
        self.hessian = _gp_hessian(horizon)

    def __call__(self, z: torch.Tensor) -> torch.Tensor:
        dt = 1.0 / (z.shape[1] - 1)
        rate = torch.gradient(z, spacing=dt, dim=1)[0]
        r_pos = z[:, :-1] + dt * rate[:, :-1] - z[:, 1:]
        r_vel = rate[:, :-1] - rate[:, 1:]
        quad = 12 / dt**3 * r_pos**2 - 12 / dt**2 * r_pos * r_vel + 4 / dt * r_vel**2
        return 0.5 * (quad / self.qc.to(z)).sum((-1, -2))

    def prox(self, z: torch.Tensor, tau: float) -> torch.Tensor:
        """argmin_y |y - z|^2 / 2 + tau c(y) over y (B, 256, 5) with y's endpoints equal
        to z's: y_inner = (I + tau H_ii / qc)^-1 (z_inner - tau H_ie z_ends / qc) per
        channel, with the inverse computed once per tau."""
        return self.prox_planes(z.permute(2, 0, 1), self.operators(tau)).permute(1, 2, 0)

    def operators(self, tau: float) -> tuple[torch.Tensor, torch.Tensor]:
        """`prox`'s float32 inverse (C, H-2, H-2) and end terms (C, H-2, 2) for tau,
        computed once per process."""
        return _prox_operators(tuple(self.qc.tolist()), tau, self.horizon)

    def prox_planes(self, z: torch.Tensor, operators: tuple[torch.Tensor, torch.Tensor]
                    ) -> torch.Tensor:
        """`prox` of channel-first z (5, B, 256) with `operators(tau)`."""
        inverse, ends = (a.to(z.device) for a in operators)
        out = z.clone()
        out[..., 1:-1] = z[..., 1:-1] @ inverse.mT - z[..., [0, -1]] @ ends.mT
        return out


@functools.lru_cache(maxsize=8)
def _prox_operators(qc: tuple[float, ...], tau: float, horizon: int
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """float32 (I + tau H_ii / qc)^-1 (C, H-2, H-2) and its product with tau H_ie / qc
    (C, H-2, 2) of `SmoothnessCost.prox`, computed once per process."""
    h = _gp_hessian(horizon)
    scale = (tau / torch.tensor(qc, dtype=torch.float64))[:, None, None]     # (C, 1, 1)
    eye = torch.eye(horizon - 2, dtype=h.dtype)
    # numpy, not torch.linalg.inv: torch's batched CPU LU hangs in MKL ("Parameter 6 was
    # incorrect on entry to DLASWP") with more than one thread (pytorch/pytorch#141358).
    inverse = torch.from_numpy(np.linalg.inv((eye + scale * h[1:-1, 1:-1]).numpy()))
    return inverse.float(), (inverse @ (scale * h[1:-1, [0, -1]])).float()


@functools.lru_cache(maxsize=4)
def _gp_hessian(horizon: int) -> torch.Tensor:
    """(H, H) float64 Hessian of `SmoothnessCost` for one channel with qc = 1 (shared:
    not to be modified)."""
    dt = 1.0 / (horizon - 1)
    eye = torch.eye(horizon, dtype=torch.float64)
    diff = torch.gradient(eye, spacing=dt, dim=0)[0]   # rates = diff @ z
    a = eye[:-1] + dt * diff[:-1] - eye[1:]             # r_pos = a @ z
    b = diff[:-1] - diff[1:]                            # r_vel = b @ z
    return 12 / dt**3 * a.T @ a - 6 / dt**2 * (a.T @ b + b.T @ a) + 4 / dt * b.T @ b


@dataclass(frozen=True)
class GuidanceConfig:
    """Cost guidance. `collision` and `transport` are the paper's lambda_i.

    smoothness: tau of the GP term's proximal step (normalised units, module docstring).
    alpha: CVaR risk level.
    buffer: clearance beyond the safety check's, as a fraction of the workspace size L
        (0.0025: 0.5 m on a 200 m map), so guided samples clear the check with room: the
        experts the model imitates run at a margin of about 0.
    start_fraction: guidance is on from this fraction of the sampler steps on (0: every
        step; the final steps at t = 0 are always guided).
    grad_clip: per-state norm clip of each cost's gradient (normalised units).
    shape_gain: factor on g's sigma and rho channels. A cost's sensitivity to the
        normalised log-sigma is 2.45 sigma / (L / 2) of its sensitivity to the normalised
        mean (1/40 for sigma = 1 m on a 200 m map), so without a gain guidance would
        only move Gaussians, never shrink one through a gap.
    max_step: per-state bound on one step's displacement Sigma_t g (normalised units;
        0.02 is 2 m on a 200 m map).
    qc: the GP's Qc diagonal for the normalised [x, y, sigma_x, sigma_y, rho].
    """

    collision: float = 100.0
    transport: float = 5.0
    smoothness: float = 5e-6
    alpha: float = 0.1
    buffer: float = 0.0025
    start_fraction: float = 0.25
    grad_clip: float = 1.0
    shape_gain: float = 80.0
    max_step: float = 0.02
    qc: tuple[float, float, float, float, float] = (1.0, 1.0, 1.0, 1.0, 1.0)

    def scaled(self, factor: float) -> GuidanceConfig:
        """Stronger (factor > 1) guidance for a re-sampling round: the collision and
        transport weights and the step bound times factor, guidance from earlier steps
        on; the GP term is kept (more would straighten the path through obstacles)."""
        return replace(self, collision=self.collision * factor,
                       transport=self.transport * factor, max_step=self.max_step * factor,
                       start_fraction=self.start_fraction / factor)


class CostGuide:
    """The weighted costs as a sampler `Guide` (see `diffusion.Guide`).

    Args:
        costs: (weight, cost) pairs of metric costs (collision, transport), explicit steps.
        smoothness: the GP term, applied by its proximal step (None: off).
        bounds: (B, 4) metres, the workspace of every sample (decoding).
        config: weights, schedule and clips.
        trigger: the cost whose rows `repair` works on while it is positive (None: no
            repair steps).
        group: the batch's rows come in consecutive groups of this many samples of one
            start/goal pair; `repair` stops on a group once one of its rows is clear.
        compile: run the steps through torch.compile (`compiled.py`): the same steps to
            float rounding, in about half the time once compiled.
    """

    def __init__(self, costs: list[tuple[float, Cost]], smoothness: SmoothnessCost | None,
                 bounds: torch.Tensor, config: GuidanceConfig,
                 trigger: CollisionCost | None = None, group: int = 1,
                 compile: bool = False) -> None:
        self.costs = [(w, c) for w, c in costs if w > 0]
        self.smoothness = smoothness if config.smoothness > 0 else None
        # Computed here, outside any compiled step (a numpy inverse behind a cache).
        self._prox = None if self.smoothness is None else \
            self.smoothness.operators(config.smoothness)
        self.bounds = bounds
        self.config = config
        self.trigger = trigger
        if group < 1 or len(bounds) % group:
            raise ValueError(f"group must divide the batch ({len(bounds)} rows), got {group}")
        self.group = group
        # (planes of x, a step's shift, the trigger's cost and gradient)
        self._kernels = tuple(compiled(f) if compile else f for f in (
            _planes, CostGuide._shift, CollisionCost.cost_and_gradient))

    @staticmethod
    def for_world(world: DistanceField, bounds: torch.Tensor, clearance: float,
                  config: GuidanceConfig, group: int = 1, compile: bool = False) -> CostGuide:
        """The three paper costs on one map: bounds (B, 4) all the same workspace,
        `clearance` metres (radius + grid error; config.buffer * L is added); repair steps
        while the collision cost is positive, `group` samples per pair; `compile` as in
        `CostGuide`."""
        _, size = workspace_frame(bounds[:1])
        scale = float(size[0])
        collision = CollisionCost(world, scale, config.alpha, clearance + config.buffer * scale)
        return CostGuide([(config.collision, collision), (config.transport, TransportCost(scale))],
                         SmoothnessCost(config.qc), bounds, config, trigger=collision,
                         group=group, compile=compile)

    def gradient(self, x: torch.Tensor, bounds: torch.Tensor | None = None) -> torch.Tensor:
        """g = -sum_i lambda_i clip(grad c_i) (B, 256, 5) over the metric costs at x
        (B, 256, 5) normalised, zero at the endpoints; bounds (B, 4) of x's rows (default
        `self.bounds`)."""
        return self._gradient(*_planes(x, self.bounds if bounds is None else bounds)
                              ).permute(1, 2, 0)

    def _gradient(self, x: torch.Tensor, states: torch.Tensor, chain: torch.Tensor,
                  trigger_gradient: torch.Tensor | None = None) -> torch.Tensor:
        """`gradient` channel first: x, its decoded states and d states / d x (5, B, 256)
        each; the trigger's gradient at the states where the caller has it already."""
        g = torch.zeros_like(x)
        for weight, cost in self.costs:
            known = trigger_gradient is not None and cost is self.trigger
            grad = (trigger_gradient if known else cost.gradient(states)) * chain
            norm = _state_norm(grad)
            g -= weight * grad * (self.config.grad_clip / norm).clamp_max_(1.0)
        g[2:] *= self.config.shape_gain
        g[..., [0, -1]] = 0.0
        return g

    def __call__(self, x: torch.Tensor, variance: float, step: int,
                 n_steps: int) -> torch.Tensor | None:
        if step < self.config.start_fraction * n_steps:
            return None
        return self.shift(x, variance, self.bounds)

    def shift(self, x: torch.Tensor, variance: float, bounds: torch.Tensor) -> torch.Tensor:
        """One guided step's displacement (B, 256, 5) of x (B, 256, 5) normalised with
        Sigma = variance: Sigma g bounded by `max_step` per state, then the GP term's
        proximal step; bounds (B, 4) of x's rows."""
        planes_of, shift_of, _ = self._kernels
        planes, states, chain = planes_of(x, bounds)
        return shift_of(self, planes, variance, states, chain).permute(1, 2, 0)

    def _shift(self, x: torch.Tensor, variance: float, states: torch.Tensor,
               chain: torch.Tensor, trigger_gradient: torch.Tensor | None = None
               ) -> torch.Tensor:
        """`shift` channel first, the arguments as in `_gradient`."""
        shift = variance * self._gradient(x, states, chain, trigger_gradient)
        norm = _state_norm(shift)
        moved = x + shift * (self.config.max_step / norm).clamp_max_(1.0)
        if self.smoothness is not None:
            moved = self.smoothness.prox_planes(moved, self._prox)
        return moved - x

    def repair(self, x: torch.Tensor, variance: float, steps: int) -> torch.Tensor:
        """Up to `steps` more guided steps (Sigma = variance) on the rows of x (B, 256, 5)
        normalised whose `trigger` cost (the collision hinge, with its clearance and
        buffer) is still positive, re-checked before every step, in the groups (pairs)
        none of whose rows is clear yet: the steps cost only where they are needed. x is
        updated in place and returned."""
        if self.trigger is None:
            return x
        planes_of, shift_of, cost_and_gradient = self._kernels
        active = torch.arange(len(x), device=x.device)
        done = torch.zeros(len(x) // self.group, dtype=torch.bool, device=x.device)
        for _ in range(steps):
            planes, states, chain = planes_of(x[active], self.bounds[active])
            # The check and the step's collision gradient from one lookup of the field.
            cost, grad = cost_and_gradient(self.trigger, states)
            hit = cost > 0
            done[active[~hit] // self.group] = True
            keep = hit & ~done[active // self.group]
            active = active[keep]
            if not len(active):
                break
            rows = planes[:, keep]
            x[active] = (rows + shift_of(self, rows, variance, states[:, keep],
                                         chain[:, keep], grad[:, keep])).permute(1, 2, 0)
        return x


def _planes(x: torch.Tensor, bounds: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """x (B, 256, 5) normalised as contiguous channel planes (5, B, 256), with its decoded
    states and d states / d x in the same layout (`decode_planes`); bounds (B, 4)."""
    planes = x.permute(2, 0, 1).contiguous()
    return (planes, *decode_planes(planes, bounds))


def _state_norm(planes: torch.Tensor) -> torch.Tensor:
    """(B, 256) Euclidean norm over the five channels of planes (5, B, 256), at least 1e-12."""
    return (planes * planes).sum(0).sqrt_().clamp_min_(1e-12)
