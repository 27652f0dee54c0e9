"""Cost guidance for the diffusion sampler (paper section 3.2, MPD style).

Each cost is a small class with one job: `cost(states (B, 256, 5) metres) -> (B,)`,
differentiable in the states. Costs are measured in workspace units (metres divided by
the workspace size L = max(W, H)), so one set of weights serves an 8 m arena and a 200 m
map:

- `CollisionCost`: sum_j max(0, CVaR_alpha(-s(xi_j)) + clearance) / L (paper c_obs with
  epsilon = -clearance), s the ESDF through `World.distance_and_gradient_torch`.
- `TransportCost`: sum_j W2(xi_j, xi_j+1) / L, the W2 length of the trajectory (c_dis).
- `SmoothnessCost`: the GP cost of design.md section 5 on the 10-D state (5 values and
  their rates) with a constant-velocity prior, time normalised to [0, 1].

`CostGuide` composes them: at a sampler step it decodes the step's mean mu to metres and
returns g = -sum_i lambda_i clip(grad c_i(mu)) in normalised units (each cost's gradient
clipped per state to `grad_clip`, so no cost's scale can swamp the others), zero at the
fixed endpoints; the sampler moves mu by Sigma_t g (paper eq. 5), each state by at most
`max_step`. Weights, which steps are guided and the clips are `GuidanceConfig` fields.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Protocol

import torch

from swarmdiff_planner.diffusion import decode_states, workspace_frame
from swarmdiff_planner.gaussian import cvar_factor, state_to_cov, w2_distance


class Cost(Protocol):
    """A differentiable trajectory cost."""

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        """states (B, 256, 5) metres -> cost (B,) in workspace units."""


class DistanceField(Protocol):
    """What `CollisionCost` needs from a map (`World` has it)."""

    def distance_and_gradient_torch(self, points: torch.Tensor
                                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """points (..., 2) metres -> signed distance (...) metres, gradient (..., 2)."""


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

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        mean, cov = state_to_cov(states)
        dist, grad = self.field.distance_and_gradient_torch(mean)
        n = grad / grad.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        var = (n[..., None, :] @ cov @ n[..., :, None])[..., 0, 0]
        cvar = -dist + var.clamp_min(1e-12).sqrt() * self.factor
        return torch.relu(cvar + self.clearance).sum(-1) / self.scale


class TransportCost:
    """W2 length sum_j W2(xi_j, xi_j+1) of the trajectory, divided by L."""

    def __init__(self, scale: float) -> None:
        self.scale = scale

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        m, s = state_to_cov(states)
        return w2_distance(m[:, :-1], s[:, :-1], m[:, 1:], s[:, 1:]).sum(-1) / self.scale


class SmoothnessCost:
    """GP prior cost 1/2 sum_t |Phi s_t - s_{t+1}|^2_{Q^-1} (design.md section 5).

    s_t = [v_t, dv_t/dt] for v = [x, y, sigma_x, sigma_y] / L and rho, time t in [0, 1]
    (dt = 1 / 255), rates by central differences; Phi = [[I, dt I], [0, I]],
    Q^-1 = [[12/dt^3, -6/dt^2], [-6/dt^2, 4/dt]] (x) Qc^-1, Qc = diag(qc) (5,).
    """

    def __init__(self, scale: float, qc: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0)) -> None:
        self.scale = scale
        self.qc_inv = torch.tensor([1.0 / q for q in qc])

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        value = torch.cat([states[..., :4] / self.scale, states[..., 4:]], -1)
        dt = 1.0 / (states.shape[1] - 1)
        rate = torch.gradient(value, spacing=dt, dim=1)[0]
        r_pos = value[:, :-1] + dt * rate[:, :-1] - value[:, 1:]
        r_vel = rate[:, :-1] - rate[:, 1:]
        quad = (12 / dt**3 * r_pos**2 - 12 / dt**2 * r_pos * r_vel + 4 / dt * r_vel**2)
        return 0.5 * (quad * self.qc_inv.to(states)).sum((-1, -2))


@dataclass(frozen=True)
class GuidanceConfig:
    """Cost guidance. Weights are the paper's lambda_i.

    collision, transport, smoothness: weights of c_obs, c_dis, c_GP.
    alpha: CVaR risk level; buffer: metres of clearance beyond the check's (so guided
        samples clear the safety check with room to spare).
    start_fraction: guidance is on from this fraction of the sampler steps on (0: every
        step; the final steps at t = 0 are always guided).
    grad_clip: per-state norm clip of each cost's gradient (normalised units).
    max_step: per-state bound on one step's displacement Sigma_t g (normalised units;
        0.01 is 1 m on a 200 m map).
    qc: the GP's Qc diagonal for [x, y, sigma_x, sigma_y, rho].
    """

    collision: float = 100.0
    transport: float = 5.0
    smoothness: float = 5.0
    alpha: float = 0.1
    buffer: float = 0.0
    start_fraction: float = 0.5
    grad_clip: float = 1.0
    max_step: float = 0.01
    qc: tuple[float, float, float, float, float] = (1.0, 1.0, 1.0, 1.0, 1.0)

    def scaled(self, factor: float) -> GuidanceConfig:
        """Stronger (factor > 1) guidance: every weight and the step bound times factor,
        guidance from earlier steps on."""
        return replace(self, collision=self.collision * factor,
                       transport=self.transport * factor, smoothness=self.smoothness * factor,
                       max_step=self.max_step * factor,
                       start_fraction=self.start_fraction / factor)


class CostGuide:
    """The weighted sum of costs as a sampler `Guide` (see `diffusion.Guide`).

    Args:
        costs: (weight, cost) pairs.
        bounds: (B, 4) metres, the workspace of every sample (decoding).
        config: schedule and clips.
    """

    def __init__(self, costs: list[tuple[float, Cost]], bounds: torch.Tensor,
                 config: GuidanceConfig) -> None:
        self.costs = [(w, c) for w, c in costs if w > 0]
        self.bounds = bounds
        self.config = config

    @staticmethod
    def for_world(world: DistanceField, bounds: torch.Tensor, clearance: float,
                  config: GuidanceConfig) -> CostGuide:
        """The three paper costs on one map: bounds (B, 4) all the same workspace,
        `clearance` metres (radius + grid error; config.buffer is added)."""
        _, size = workspace_frame(bounds[:1])
        scale = float(size[0])
        return CostGuide([
            (config.collision, CollisionCost(world, scale, config.alpha,
                                             clearance + config.buffer)),
            (config.transport, TransportCost(scale)),
            (config.smoothness, SmoothnessCost(scale, config.qc)),
        ], bounds, config)

    def total(self, states: torch.Tensor) -> torch.Tensor:
        """(B,) weighted cost of states (B, 256, 5) metres."""
        return sum(w * c(states) for w, c in self.costs)

    def gradient(self, x: torch.Tensor) -> torch.Tensor:
        """g = -sum_i lambda_i clip(grad c_i) (B, 256, 5) at x (B, 256, 5) normalised,
        zero at the endpoints."""
        with torch.enable_grad():
            x = x.detach().requires_grad_(True)
            states = decode_states(x, self.bounds)
            g = torch.zeros_like(x)
            for weight, cost in self.costs:
                (grad,) = torch.autograd.grad(cost(states).sum(), x, retain_graph=True)
                norm = grad.norm(dim=-1, keepdim=True).clamp_min(1e-12)
                g -= weight * grad * (self.config.grad_clip / norm).clamp_max(1.0)
        g[:, 0] = 0.0
        g[:, -1] = 0.0
        return g

    def __call__(self, x: torch.Tensor, variance: float, step: int,
                 n_steps: int) -> torch.Tensor | None:
        if step < self.config.start_fraction * n_steps or not self.costs:
            return None
        shift = variance * self.gradient(x)
        norm = shift.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return shift * (self.config.max_step / norm).clamp_max(1.0)
