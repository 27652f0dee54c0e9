"""Temporal U-Net over Gaussian trajectories (variant B, `swarmdiff-b`).

Diffuser (Janner et al. 2022) / MPD (Carvalho et al. 2023) style: residual blocks of
Conv1d + GroupNorm + Mish over the 256 time steps, halving the length per level on the
way down and doubling it on the way up, with skip connections. The conditioning vector
(time + context + scene embeddings, the same encoders as the DiT) enters every residual
block by FiLM (a per-channel scale and shift). The widths of each named size are chosen so
its parameter count is within 10 % of the DiT of the same size (`tests/test_models.py`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from swarmdiff_planner.models.dit import (
    LOCAL_DIM,
    STATE_DIM,
    Conditioner,
    TimestepEmbedder,
    with_local,
)


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish on (B, C, 256)."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, groups: int = 8) -> None:
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(groups, c_out),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class ResidualTemporalBlock(nn.Module):
    """Two Conv1d blocks with FiLM from the conditioning vector between them."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int = 5) -> None:
        super().__init__()
        self.block1 = Conv1dBlock(c_in, c_out, kernel_size)
        self.block2 = Conv1dBlock(c_out, c_out, kernel_size)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        scale, shift = self.film(c).unsqueeze(-1).chunk(2, dim=1)
        h = self.block1(x) * (1 + scale) + shift
        return self.block2(h) + self.residual(x)


class TemporalUnet(nn.Module):
    """Noise prediction (B, 256, 5) by a 1-D U-Net; the same call signature as `DiT`.

    Args:
        dim: channels of the first level; level i has dim * dim_mults[i].
        dim_mults: width multipliers, one level each (the length halves between levels).
        cond_dim: size of the conditioning vector (the encoders' hidden size).
        scene: condition on the map.
        local: also read the local field at every state (`dit.local_features`, extra
            input channels); needs `scene`.
    """

    def __init__(self, dim: int = 32, dim_mults: tuple[int, ...] = (1, 2, 4),
                 cond_dim: int = 128, scene: bool = True, local: bool = False) -> None:
        super().__init__()
        if local and not scene:
            raise ValueError("local features are part of the scene input: local needs scene")
        self.local = local
        dims = [STATE_DIM + (LOCAL_DIM if local else 0), *(dim * m for m in dim_mults)]
        levels = list(zip(dims[:-1], dims[1:], strict=True))
        self.t_embedder = TimestepEmbedder(cond_dim)
        self.conditioner = Conditioner(cond_dim, scene)
        self.downs = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(levels):
            last = i == len(levels) - 1
            self.downs.append(nn.ModuleList([
                ResidualTemporalBlock(c_in, c_out, cond_dim),
                ResidualTemporalBlock(c_out, c_out, cond_dim),
                nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, stride=2, padding=1),
            ]))
        mid = dims[-1]
        self.mid1 = ResidualTemporalBlock(mid, mid, cond_dim)
        self.mid2 = ResidualTemporalBlock(mid, mid, cond_dim)
        # As in Diffuser: each up level joins the skip of equal length and doubles the
        # length, so the first level's skip (full length) is not used.
        self.ups = nn.ModuleList()
        for c_in, c_out in reversed(levels[1:]):
            self.ups.append(nn.ModuleList([
                ResidualTemporalBlock(2 * c_out, c_in, cond_dim),
                ResidualTemporalBlock(c_in, c_in, cond_dim),
                nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1),
            ]))
        self.final = nn.Sequential(Conv1dBlock(dim, dim, 5), nn.Conv1d(dim, STATE_DIM, 1))

    def condition(self, context: torch.Tensor, scene: torch.Tensor | None) -> torch.Tensor:
        """Time-independent conditioning (B, cond_dim); see `DiT.condition`."""
        return self.conditioner(context, scene)[0]

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor,
                field: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, 256, 5), t (B,), cond (B, cond_dim), field (B, 3, S, S) for a `local`
        model -> (B, 256, 5)."""
        c = self.t_embedder(t) + cond
        h = with_local(x, field, self.local).transpose(1, 2)
        skips = []
        for res1, res2, down in self.downs:
            h = res2(res1(h, c), c)
            skips.append(h)
            h = down(h)
        h = self.mid2(self.mid1(h, c), c)
        for res1, res2, up in self.ups:
            h = res2(res1(torch.cat([h, skips.pop()], dim=1), c), c)
            h = up(h)
        return self.final(h).transpose(1, 2)


@dataclass(frozen=True)
class UNetConfig:
    """A named U-Net size; `cond_dim` equals the hidden size of its DiT partner."""

    dim: int
    dim_mults: tuple[int, ...]
    cond_dim: int

    def build(self, scene: bool, local: bool = False, tokens: bool = False) -> TemporalUnet:
        if tokens:
            raise ValueError("scene tokens are a DiT input; the U-Net has none")
        return TemporalUnet(self.dim, self.dim_mults, self.cond_dim, scene=scene, local=local)


# Partner of each: DiT-T/4, DiT-XS/4, DiT-S/4, DiT-B/4 (parameter counts within 10 %).
UNET_MODELS: dict[str, UNetConfig] = {
    "UNet-T": UNetConfig(dim=8, dim_mults=(1, 2, 2), cond_dim=32),
    "UNet-XS": UNetConfig(dim=24, dim_mults=(1, 2, 4), cond_dim=96),
    "UNet-S": UNetConfig(dim=40, dim_mults=(1, 2, 4), cond_dim=128),
    "UNet-B": UNetConfig(dim=96, dim_mults=(1, 2, 4), cond_dim=256),
}
