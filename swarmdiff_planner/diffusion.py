"""Diffusion over Gaussian trajectories: normalisation, noise schedule, loss, DDIM sampling.

State normalisation (per map, workspace bounds `(x_min, x_max, y_min, y_max)` metres,
centre `c`, size `L = max(W, H)`; one isotropic scale, so W2 geometry and covariance
orientation survive):

    mean  -> 2 (mean - c) / L                    in [-1, 1] inside the workspace
    sigma -> (log(sigma / L) - LOG_SIGMA_C) / LOG_SIGMA_H   (~[-1, 1] for the dataset)
    rho   -> atanh(rho / RHO_MAX) / RHO_SCALE

Decoding inverts this with `sigma = L exp(LOG_SIGMA_C + LOG_SIGMA_H clamp(z, +-Z_CLAMP))`
and `rho = RHO_MAX tanh(RHO_SCALE z)`, so any network output decodes to sigma > 0 and
|rho| <= RHO_MAX < 1. The dataset's sigmas span about [2.5e-4 L, 0.032 L] (SwarmPRM's
`sigma_min = radius / 4`, `sigma_max = 0.04 min(W, H)`), whose logs LOG_SIGMA_C +- LOG_SIGMA_H
covers.

Schedule: cosine (Nichol & Dhariwal 2021, s = 0.008) over `timesteps` = 100 steps, betas
clipped at 0.999; epsilon prediction. Loss (`training_loss`):

    noise MSE  +  lambda_w * mean_t,j[ abar_t W2^2(decode(x0_hat)_j, decode(x0)_j) / (L / 2)^2 ]

with x0_hat the model's estimate of x0 at step t. W2 is normalised by the half-size, the
unit of the mean channels, and weighted by abar_t (x0_hat's error grows as
sqrt((1 - abar_t) / abar_t) times the noise error), so with `lambda_w = 0.5` the W2 term
is at most about as large as the noise MSE of the two mean channels: it shapes the
structure (means and covariances jointly, as the paper's W2 loss intends) without
dominating where x0_hat is meaningless (large t).

Sampling (`ddim_sample`): DDIM (Song et al. 2021) on an evenly spaced subsequence of the
schedule from t = 95 (see `SamplerConfig.start_abar`); start and goal are held fixed by
inpainting (states 0 and 255 are overwritten with the noised conditioning at every step,
and with the exact values at the end). A `Guide` (see `guidance.py`) shifts each step's
mean by Sigma_t g (paper eq. 5), Sigma_t the variance of the DDPM posterior over the jump.
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from torch import nn

from swarmdiff_planner.gaussian import state_to_cov, w2_squared
from swarmdiff_planner.models import build_model
from swarmdiff_planner.models.dit import SCENE_SIZE, Conditioning

LOG_SIGMA_C = -5.85
LOG_SIGMA_H = 2.45
RHO_MAX = 0.95
RHO_SCALE = 2.0
Z_CLAMP = 4.0  # normalised log-sigma clamp on decoding: sigma / L in [1.6e-7, 6.3]
X0_CLAMP = 2.0  # clamp of the predicted x0 in the loss's W2 term (data lie in about +-1.3)


@dataclass(frozen=True)
class DiffusionConfig:
    """The forward process and the loss; stored in every checkpoint."""

    timesteps: int = 100
    cosine_s: float = 0.008
    lambda_w: float = 0.5  # weight of the W2 term of the loss (module docstring)


@dataclass(frozen=True)
class SamplerConfig:
    """DDIM sampling.

    steps: denoising steps (an evenly spaced subsequence of the schedule).
    eta: DDIM noise (0: deterministic given x_T and the inpainting noise; 1: DDPM-like).
    clip_x0: clamp of the predicted x0 in normalised units at each step.
    final_steps: guided steps at t = 0 after the last jump (MPD's steps without noise),
        with Sigma the smallest posterior variance of the schedule. They cost no model
        call, and most collisions left by the last jump are repaired here.
    repair_steps: at most this many more guided steps at t = 0, each only on the samples
        whose collision cost is still positive (`Guide.repair`). On 12 held-out maps
        (bench/macro_planner.py's set, swarmdiff, 8 samples per pair) 20 final steps made
        54.7 % of the pairs valid, 60 final steps 63.0 % (for 1.1 s more per 4 x 4 plan:
        each step on 128 trajectories takes about 27 ms there), and 20 final steps with 40
        repair steps 65.1 % (sampling 1.6 -> 2.3-2.6 s per map of 16 pairs).
    start_abar: sampling starts from pure noise at the last step whose abar is at least
        this. The cosine schedule ends with beta = 0.999 (abar_99 = 2.4e-7): an x0
        estimate there divides the noise error by sqrt(abar) ~ 5e-4, and its garbage
        survives the few DDIM steps. At abar = 0.004 (t = 95 of 100) x_t is 94 % noise,
        so pure noise is a faithful start and the first estimate is 30 times better
        conditioned.
    bf16: run the network under bfloat16 autocast (the guidance and the DDIM update stay
        float32); None: where the device computes bfloat16 natively (`native_bf16`). On
        this VM's AVX512-BF16 cores a DiT-XS forward of 128 trajectories takes about 0.55 x
        the float32 time; the predicted noise differs by 0.4 % (relative norm). Elsewhere
        bfloat16 is emulated, slower than float32.
    prior_abar, prior_steps: where a prior trajectory is given (prior.py), sampling starts from
        it noised to abar = `prior_abar` (SDEdit) with `prior_steps` DDIM steps, instead of from
        pure noise with `steps`. Sampling every pair so, on 12 held-out maps
        (bench/macro_planner.py's set, 192 pairs, swarmdiff, 8 samples, 20 final and 40 repair
        steps) pure noise made 63.0 % of the pairs valid (mean path 1.012 x the expert's, 2.2 s per
        map); the prior at abar 0.95 / 3 steps 79.2 % (1.012, 1.2 s). With a prior whose sigma cap
        kept a fixed 0.3 m more: abar 0.85 / 3 steps 68.2 % (1.011), 0.95 / 3 steps 78.1 % (1.009),
        0.99 / 2 steps 90.6 % (1.022); that prior alone was valid for 54.2 %, and guided without the
        network (the steps at t = 0 only) for 88.0 % (1.041): near abar = 1 the prior and the
        guidance plan and the network only smooths. 0.95 keeps the network planning (the noise there
        is 22 % of the workspace) and gains most where it errs most, at env2's doors (37 -> 63 of 96
        pairs; env1 dense 84 -> 89). But the prior's Gaussians are narrow (capped along a grid
        geodesic) and whole plans from it took the swarm through narrower passages: env1 sparse /
        middle with 500 robots, mean path 174.8 / 177.3 m against 171.3 / 171.4 m from noise,
        success 0.93 / 0.97 against 1.0. So the planner samples from noise first and gives the prior
        only to the pairs left unsafe (`DiffusionPlannerConfig.prior_round`). For that rescue round
        the defaults were chosen on a validation set of 24 maps of their own (dataset seed 2000,
        12 env1 dense and 12 env2, 384 expert pairs; no generator seed shared with the training or
        the held-out maps; swarmdiff, rounds as shipped): valid without the expert, at abar 0.95 /
        3 steps 82.6 % (path 1.010 x the expert's), 0.99 / 2 91.7 % (1.011), 0.995 / 2 94.8 %
        (1.012), 0.995 / 3 93.8 % (1.012), 0.998 / 2 95.6 % (1.013), the first round from noise
        60.2 % in every run. At 0.995 the noise is 7 % of the workspace (7 m on a 200 m map): the
        prior and the guidance find the way, the network reshapes the Gaussians around it.

    The step counts were then cut for speed on the same 24 validation maps (swarmdiff, 8
    samples, the chosen trajectories shortened in 60 steps; DDIM / final / repair / prior
    steps: valid without the expert, mean path / the expert's, plan_pairs per map): 8 / 20 /
    40 / 2 94.8 %, 0.9978, 2.76 s; 4 / 20 / 40 / 2 94.3 %, 0.9961, 1.84 s; 3 / 20 / 40 / 2
    94.0 %, 0.9947; 2 / 20 / 40 / 2 94.0 %, 1.0191 (too few jumps: the paths wander);
    3 / 10 / 20 / 2 95.1 %, 0.9970, 0.88 s; 3 / 10 / 10 / 2 95.6 %, 0.9974; 3 / 10 / 0 / 2
    94.8 %, 1.0001; 3 / 10 / 10 / 1 (shipped) 97.4 %, 0.9985, 0.87 s. The rounds behind
    (prior, expert) catch what a short first round leaves. Fewer samples per pair cost
    length instead: 6 / 4 samples 96.1 / 95.6 %, 1.0010 / 1.0049.
    """

    steps: int = 3
    eta: float = 0.0
    clip_x0: float = 2.0
    final_steps: int = 10
    repair_steps: int = 10
    start_abar: float = 0.0035
    bf16: bool | None = None
    prior_abar: float = 0.995
    prior_steps: int = 1


# ------------------------------------------------------------------ normalisation


def workspace_frame(bounds: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Centre (B, 2) and size L = max(W, H) (B,) in metres of bounds (B, 4)."""
    centre = torch.stack([bounds[:, 0] + bounds[:, 1], bounds[:, 2] + bounds[:, 3]], -1) / 2
    size = torch.maximum(bounds[:, 1] - bounds[:, 0], bounds[:, 3] - bounds[:, 2])
    return centre, size


def encode_states(states: torch.Tensor, bounds: torch.Tensor) -> torch.Tensor:
    """Gaussian states (B, ..., 5) metres -> normalised (B, ..., 5); bounds (B, 4) metres."""
    centre, size = workspace_frame(bounds)
    shape = (len(states),) + (1,) * (states.dim() - 2)
    centre, size = centre.reshape(*shape, 2), size.reshape(*shape, 1)
    mean = 2.0 * (states[..., :2] - centre) / size
    sigma = (torch.log(states[..., 2:4] / size) - LOG_SIGMA_C) / LOG_SIGMA_H
    rho = torch.atanh((states[..., 4:5] / RHO_MAX).clamp(-1 + 1e-6, 1 - 1e-6)) / RHO_SCALE
    return torch.cat([mean, sigma, rho], -1)


def decode_states(z: torch.Tensor, bounds: torch.Tensor) -> torch.Tensor:
    """Normalised (B, ..., 5) -> Gaussian states (B, ..., 5) metres, sigma > 0, |rho| < 1."""
    centre, size = workspace_frame(bounds)
    shape = (len(z),) + (1,) * (z.dim() - 2)
    return torch.stack(_decoded(z.unbind(-1), centre.reshape(*shape, 2).unbind(-1),
                                size.reshape(shape)), -1)


def decode_planes(z: torch.Tensor, bounds: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Channel-first normalised (5, B, ...) -> the states (5, B, ...) metres and d states / d z
    (5, B, ...) (decoding is channel by channel): the guidance's layout, where every
    elementwise op runs on a contiguous plane."""
    centre, size = workspace_frame(bounds)
    shape = (len(bounds),) + (1,) * (z.dim() - 2)
    size = size.reshape(shape)
    states = _decoded(z.unbind(0), centre.reshape(*shape, 2).unbind(-1), size)
    half = (0.5 * size).expand_as(z[0])
    chain = [half, half, *(LOG_SIGMA_H * states[c] * (z[c].abs() < Z_CLAMP) for c in (2, 3)),
             RHO_SCALE * (RHO_MAX - states[4] ** 2 / RHO_MAX)]
    return torch.stack(states), torch.stack(chain)


def _decoded(z: Sequence[torch.Tensor], centre: Sequence[torch.Tensor], size: torch.Tensor
             ) -> list[torch.Tensor]:
    """The five decoded channels from the five normalised ones, centre (x, y) and size L
    broadcasting against them."""
    zx, zy, zsx, zsy, zr = z
    return [centre[0] + 0.5 * size * zx, centre[1] + 0.5 * size * zy,
            *(size * torch.exp(LOG_SIGMA_C + LOG_SIGMA_H * zs.clamp(-Z_CLAMP, Z_CLAMP))
              for zs in (zsx, zsy)),
            RHO_MAX * torch.tanh(RHO_SCALE * zr)]


def context_vector(start: torch.Tensor, goal: torch.Tensor, bounds: torch.Tensor) -> torch.Tensor:
    """Context (B, 12): normalised start and goal (B, 5 each; metres in) and W / L, H / L."""
    _, size = workspace_frame(bounds)
    extent = torch.stack([bounds[:, 1] - bounds[:, 0], bounds[:, 3] - bounds[:, 2]], -1)
    return torch.cat([encode_states(start, bounds), encode_states(goal, bounds),
                      extent / size[:, None]], -1)


def scene_features(esdf: torch.Tensor, bounds: torch.Tensor) -> torch.Tensor:
    """Scene input (B, 3, 64, 64): the ESDF / L (B, 64, 64) (dataset layout, row 0 at
    y_min) and its gradient (d/dx, d/dy, unit-free, |grad| ~ 1 off the medial axis) by
    central differences (one-sided at the border), for bounds (B, 4)."""
    _, size = workspace_frame(bounds)
    n = esdf.shape[-1]
    dx = ((bounds[:, 1] - bounds[:, 0]) / n / size)[:, None, None]
    dy = ((bounds[:, 3] - bounds[:, 2]) / n / size)[:, None, None]
    gy, gx = torch.gradient(esdf, dim=(1, 2))
    return torch.stack([esdf, gx / dx, gy / dy], 1)


def workspace_esdf(distance_fn, bounds: tuple[float, float, float, float],
                   size: int = SCENE_SIZE) -> np.ndarray:
    """(size, size) float32: the dataset's conditioning ESDF of a map, i.e. the signed
    distance (walls included) at the centres of a size x size grid over the workspace,
    divided by max(W, H). `distance_fn(points (..., 2) metres) -> (...)` metres, e.g.
    `World.distance`."""
    x0, x1, y0, y1 = bounds
    xs = x0 + (np.arange(size) + 0.5) * (x1 - x0) / size
    ys = y0 + (np.arange(size) + 0.5) * (y1 - y0) / size
    field = distance_fn(np.stack(np.meshgrid(xs, ys), axis=-1))
    return (field / max(x1 - x0, y1 - y0)).astype(np.float32)


LOCAL_FIELD_SIZE = 256  # cells per side of the local field: 0.78 m on a 200 m map


def local_field(distance_fn, bounds: tuple[float, float, float, float],
                size: int = LOCAL_FIELD_SIZE) -> np.ndarray:
    """(3, size, size) float32: the field local models read at every state
    (`models.dit.local_features`). Over the square of side L = max(W, H) centred on the
    workspace, i.e. the square [-1, 1]^2 of normalised means, at cell centres, row 0 at
    the bottom: the signed distance (walls included) / L and its gradient (unit-free) by
    central differences. `distance_fn` as for `workspace_esdf`."""
    x0, x1, y0, y1 = bounds
    half = 0.5 * max(x1 - x0, y1 - y0)
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    u = (np.arange(size) + 0.5) / size * 2.0 - 1.0
    px, py = np.meshgrid(cx + half * u, cy + half * u)
    # Outside the workspace (the square's margins on a non-square map) the distance to
    # the boundary, negative, rather than the ESDF's clamped border value.
    wall = np.minimum.reduce([px - x0, x1 - px, py - y0, y1 - py])
    d = np.minimum(distance_fn(np.stack([px, py], axis=-1)), wall) / (2 * half)
    gy, gx = np.gradient(d, 1.0 / size)
    return np.stack([d, gx, gy]).astype(np.float32)


@functools.cache
def _cpu_flags() -> frozenset[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    line = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    return frozenset(line.partition(":")[2].split())


def native_bf16(device: torch.device) -> bool:
    """Whether `device` has bfloat16 arithmetic in hardware: a CUDA GPU that supports it,
    or a CPU with AVX512-BF16 or AMX-BF16 (Linux's /proc/cpuinfo flags)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return device.type == "cpu" and bool({"avx512_bf16", "amx_bf16"} & _cpu_flags())


# ------------------------------------------------------------------ schedule and loss


class NoiseSchedule:
    """Cosine schedule: abar (T,) float64 with abar_t = prod_{s<=t} (1 - beta_s)."""

    def __init__(self, config: DiffusionConfig) -> None:
        t, s = config.timesteps, config.cosine_s
        f = np.cos((np.arange(t + 1) / t + s) / (1 + s) * math.pi / 2) ** 2
        betas = np.clip(1.0 - f[1:] / f[:-1], 0.0, 0.999)
        self.timesteps = t
        self.betas = betas
        self.alphas_cumprod = np.cumprod(1.0 - betas)

    def abar(self, t: torch.Tensor) -> torch.Tensor:
        """abar at integer steps t (B,), float32; abar(-1) = 1 (the clean data)."""
        table = torch.as_tensor(np.concatenate([[1.0], self.alphas_cumprod]),
                                dtype=torch.float32, device=t.device)
        return table[t + 1]

    def posterior_variance(self, t: int, t_prev: int) -> float:
        """Variance of q(x_{t_prev} | x_t, x0) for a jump t -> t_prev (t_prev = -1: to x0,
        variance 0)."""
        ab = self.alphas_cumprod[t]
        ab_prev = self.alphas_cumprod[t_prev] if t_prev >= 0 else 1.0
        return float((1.0 - ab_prev) / (1.0 - ab) * (1.0 - ab / ab_prev))


def q_sample(schedule: NoiseSchedule, x0: torch.Tensor, t: torch.Tensor,
             noise: torch.Tensor) -> torch.Tensor:
    """x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise, for x0 (B, ...) and t (B,)."""
    ab = schedule.abar(t).reshape(-1, *([1] * (x0.dim() - 1)))
    return ab.sqrt() * x0 + (1.0 - ab).sqrt() * noise


@dataclass
class Batch:
    """A training batch. x0 (B, 256, 5) normalised, context (B, 12), scene (B, 3, 64, 64)
    or None, bounds (B, 4) metres, field (B, 3, S, S) (`local_field`) or None."""

    x0: torch.Tensor
    context: torch.Tensor
    scene: torch.Tensor | None
    bounds: torch.Tensor
    field: torch.Tensor | None = None


class ConditionedDenoiser(nn.Module):
    """A model with its conditioning in one forward `(x, t, context, scene) -> noise`, so
    one DistributedDataParallel wrapper sees every parameter."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor, t: torch.Tensor, context: torch.Tensor,
                scene: torch.Tensor | None, field: torch.Tensor | None = None) -> torch.Tensor:
        return self.model(x, t, self.model.condition(context, scene), field)


def training_loss(net: nn.Module, schedule: NoiseSchedule, config: DiffusionConfig,
                  batch: Batch, generator: torch.Generator | None = None
                  ) -> tuple[torch.Tensor, dict[str, float]]:
    """Noise MSE + lambda_w * abar-weighted W2^2 (module docstring) of a
    `ConditionedDenoiser` (or its DDP wrapper). Returns the scalar loss and its parts
    {"mse", "w2"} as floats."""
    x0 = batch.x0
    b = len(x0)
    t = torch.randint(0, schedule.timesteps, (b,), generator=generator, device=x0.device)
    noise = torch.randn(x0.shape, generator=generator, device=x0.device)
    xt = q_sample(schedule, x0, t, noise)
    eps = net(xt, t, batch.context, batch.scene, batch.field)
    mse = (eps - noise).pow(2).mean()
    ab = schedule.abar(t)[:, None, None]
    # The clamp keeps the exponential sigma decoding of a wild x0_hat (large t, early
    # training) from dominating; the noise MSE still trains those outputs.
    x0_hat = ((xt - (1 - ab).sqrt() * eps) / ab.sqrt()).clamp(-X0_CLAMP, X0_CLAMP)
    pred, true = decode_states(x0_hat, batch.bounds), decode_states(x0, batch.bounds)
    _, size = workspace_frame(batch.bounds)
    w2 = w2_squared(*state_to_cov(pred), *state_to_cov(true)) / (0.5 * size[:, None]) ** 2
    w2 = (ab[:, :, 0] * w2).mean()
    loss = mse + config.lambda_w * w2
    return loss, {"mse": float(mse.detach()), "w2": float(w2.detach())}


# ------------------------------------------------------------------ sampling


class Guide(Protocol):
    """Cost guidance for the sampler (implemented in `guidance.py`)."""

    def __call__(self, x: torch.Tensor, variance: float, step: int,
                 n_steps: int) -> torch.Tensor | None:
        """The shift Sigma_t g (B, 256, 5) of a step's mean x (B, 256, 5) (normalised),
        g = -sum_i lambda_i grad c_i at x, zero at the endpoints; `variance` is Sigma_t.
        None where guidance is off at sampler step `step` of `n_steps` (counting the
        final steps at t = 0)."""

    def repair(self, x: torch.Tensor, variance: float, steps: int) -> torch.Tensor:
        """Up to `steps` more guided steps on the rows of x (B, 256, 5) that still
        collide; returns x."""


def ddim_timesteps(schedule: NoiseSchedule, steps: int, start_abar: float = 0.0) -> list[int]:
    """`steps` evenly spaced, strictly decreasing integer steps from the last step with
    abar >= start_abar (T - 1 for 0) down to 0."""
    above = np.flatnonzero(schedule.alphas_cumprod >= start_abar)
    if not len(above):
        raise ValueError(f"start abar {start_abar} is above the schedule's largest, "
                         f"{float(schedule.alphas_cumprod[0]):.6f} (t = 0)")
    first = int(above[-1])
    if not 1 <= steps <= first + 1:
        raise ValueError(f"steps must lie in [1, {first + 1}], got {steps}")
    return sorted({int(round(v)) for v in np.linspace(0, first, steps)}, reverse=True)


def _inpaint(x: torch.Tensor, start: torch.Tensor, goal: torch.Tensor, ab: float,
             generator: torch.Generator | None) -> torch.Tensor:
    """Overwrite states 0 and -1 of x (B, 256, 5) by start, goal (B, 5) noised to abar."""
    noise = torch.randn((2, *start.shape), generator=generator, device=x.device)
    x[:, 0] = math.sqrt(ab) * start + math.sqrt(1.0 - ab) * noise[0]
    x[:, -1] = math.sqrt(ab) * goal + math.sqrt(1.0 - ab) * noise[1]
    return x


@torch.inference_mode()
def ddim_sample(model: Callable[..., torch.Tensor], schedule: NoiseSchedule,
                cond: Conditioning | torch.Tensor, start: torch.Tensor, goal: torch.Tensor,
                config: SamplerConfig,
                guide: Guide | None = None,
                generator: torch.Generator | None = None,
                field: torch.Tensor | None = None,
                prior: torch.Tensor | None = None) -> torch.Tensor:
    """Sample trajectories (B, 256, 5), normalised, with states 0 and 255 equal to start
    and goal (B, 5) normalised; cond from `model.condition`, field (B, 3, S, S) the local
    field of a `local` model. With `prior` (B, 256, 5) normalised sampling starts from it
    noised to `config.prior_abar` (`prior_steps` steps), else from pure noise (`steps`).

    Each step: x0_hat from the predicted noise (clamped to +-clip_x0), the DDIM mean mu
    of x_{t_prev}, then mu += Sigma_t g(mu) from `guide` (Sigma_t at least the schedule's
    smallest posterior variance), then the DDIM noise (eta) and the endpoint inpainting.
    `final_steps` more guided steps at t = 0 follow, then up to `repair_steps` on the
    samples that still collide. Runs under inference_mode (the guide's gradients are
    written out).
    """
    b = len(start)
    bf16 = native_bf16(start.device) if config.bf16 is None else config.bf16
    from_prior = prior is not None
    times = ddim_timesteps(schedule, config.prior_steps, config.prior_abar) if from_prior \
        else ddim_timesteps(schedule, config.steps, config.start_abar)
    n_steps = len(times) + config.final_steps
    ab = float(schedule.alphas_cumprod[times[0]])
    x = torch.randn((b, 256, 5), generator=generator, device=start.device)
    if from_prior:
        x = math.sqrt(ab) * prior + math.sqrt(1.0 - ab) * x
    x = _inpaint(x, start, goal, ab, generator)
    floor = schedule.posterior_variance(1, 0)
    for i, t in enumerate(times):
        t_prev = times[i + 1] if i + 1 < len(times) else -1
        ab = float(schedule.alphas_cumprod[t])
        ab_prev = float(schedule.alphas_cumprod[t_prev]) if t_prev >= 0 else 1.0
        with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=bf16):
            eps = model(x, torch.full((b,), t, device=x.device), cond, field).float()
        x0 = ((x - math.sqrt(1 - ab) * eps) / math.sqrt(ab)).clamp(-config.clip_x0,
                                                                    config.clip_x0)
        eps = (x - math.sqrt(ab) * x0) / math.sqrt(1 - ab)  # consistent with the clamp
        var = schedule.posterior_variance(t, t_prev)
        sigma = config.eta * math.sqrt(var)
        mu = math.sqrt(ab_prev) * x0 + math.sqrt(max(1 - ab_prev - sigma**2, 0.0)) * eps
        x = _guided(mu, guide, i, n_steps, max(var, floor))
        if sigma > 0:
            x = x + sigma * torch.randn(x.shape, generator=generator, device=x.device)
        x = _inpaint(x, start, goal, ab_prev, generator)
    for j in range(config.final_steps):
        x = _guided(x, guide, len(times) + j, n_steps, floor)
        x[:, 0], x[:, -1] = start, goal
    if guide is not None and config.repair_steps:
        x = guide.repair(x, floor, config.repair_steps)
        x[:, 0], x[:, -1] = start, goal
    return x


def _guided(mu: torch.Tensor, guide: Guide | None, step: int, n_steps: int,
            variance: float) -> torch.Tensor:
    if guide is None:
        return mu
    shift = guide(mu, variance, step, n_steps)
    return mu if shift is None else mu + shift


# ------------------------------------------------------------------ weights files

WEIGHTS_FORMAT = "swarmdiff-weights"


@dataclass
class LoadedModel:
    """A trained denoiser ready for sampling (eval mode, no gradients)."""

    model: nn.Module
    model_name: str
    scene: bool
    variant: str
    diffusion: DiffusionConfig
    info: dict
    local: bool = False  # reads the local field (`local_field`) at every state
    tokens: bool = False  # cross-attends to the scene tokens (`models.dit`)


def save_weights(path: Path | str, model: nn.Module, model_name: str, scene: bool,
                 variant: str, diffusion: DiffusionConfig, info: dict,
                 local: bool = False, tokens: bool = False) -> None:
    """Write the weights a planner needs (one model's state, float32) atomically; `info`
    holds JSON-like training facts (steps, wall time, losses)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save({"format": WEIGHTS_FORMAT, "model_name": model_name, "scene": scene,
                "local": local, "tokens": tokens, "variant": variant,
                "diffusion": asdict(diffusion),
                "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
                "info": info}, tmp)
    os.replace(tmp, path)


def load_weights(path: Path | str) -> LoadedModel:
    """Read a `save_weights` file (safely: `weights_only`)."""
    data = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(data, dict) or data.get("format") != WEIGHTS_FORMAT:
        raise ValueError(f"{path}: not a {WEIGHTS_FORMAT} file")
    # Files older than the local field or the scene tokens lack the key.
    local, tokens = bool(data.get("local", False)), bool(data.get("tokens", False))
    model = build_model(data["model_name"], scene=data["scene"], local=local, tokens=tokens)
    model.load_state_dict(data["state_dict"])
    model.eval().requires_grad_(False)
    return LoadedModel(model, data["model_name"], data["scene"], data["variant"],
                       DiffusionConfig(**data["diffusion"]), data["info"], local, tokens)
