"""Diffusion Transformer (DiT, Peebles & Xie 2023) over Gaussian trajectories.

Reads top to bottom like facebookresearch/DiT `models.py`: embedders (timestep, context,
scene), the adaLN-Zero block, the final layer, the model, then the size registry.

A trajectory (B, 256, 5) (normalised, see `diffusion.py`) is cut into 64 patches of 4
consecutive states; each patch (4 x 5 = 20 values) becomes one token. Tokens get fixed
1-D sin-cos positions. The conditioning vector c (B, hidden) is the sum of the diffusion
time embedding, the context embedding (start and goal Gaussians, workspace extent) and,
unless `scene=False` (variant A, `swarmdiff-a`), the scene embedding of the map's ESDF
and its gradient. Each block modulates its LayerNorms and gates its residual branches
with shift/scale/gate vectors regressed from c (adaLN-Zero).

With `tokens=True` the map is also a set of 16 x 16 scene tokens (the scene CNN's
features at 16 x 16, 12.5 m cells on a 200 m map, with fixed 2-D Fourier positions), and
every other block cross-attends from the trajectory tokens to them (PixArt-alpha style:
self-attention, cross-attention, MLP), each query carrying the Fourier position of its
patch's current mean. A single conditioning vector cannot say where the doors of a wall
are; a token that sits in front of a wall can look them up. Keys and values depend on
the map only, so `condition` computes them once per sampling run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from swarmdiff_planner.gmm_trajectory import HORIZON

STATE_DIM = 5
CONTEXT_DIM = 12  # start (5) + goal (5) normalised states + workspace extent (2)
SCENE_CHANNELS = 3  # ESDF / L, d/dx, d/dy
SCENE_SIZE = 64
LOCAL_DIM = 3  # per-state features of the local field (`local_features`)
LOCAL_SCALE = 0.02  # the distance feature is tanh(d / (LOCAL_SCALE L)): 4 m on a 200 m map
TOKEN_GRID = 16  # scene tokens per side (the scene CNN's second feature map)
TOKEN_DIM = 32  # channels of a scene token (that feature map's width)


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """adaLN: x (B, N, D) * (1 + scale) + shift, with shift and scale (B, D)."""
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


#################################################################################
#               Embedding layers for timesteps, context and scene               #
#################################################################################


class TimestepEmbedder(nn.Module):
    """Embeds diffusion timesteps (B,) (integers or floats in [0, T)) into (B, hidden)."""

    def __init__(self, hidden_size: int, frequency_embedding_size: int = 128) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(frequency_embedding_size, hidden_size),
            nn.SiLU(),
            nn.Linear(hidden_size, hidden_size),
        )
        self.frequency_embedding_size = frequency_embedding_size

    @staticmethod
    def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
        """Sinusoidal embeddings (B, dim) of t (B,), as in GLIDE / DiT."""
        half = dim // 2
        freqs = torch.exp(
            -math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half
        )
        args = t[:, None].float() * freqs[None]
        return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.timestep_embedding(t, self.frequency_embedding_size))


class ContextEncoder(nn.Module):
    """Embeds the task: normalised start and goal states and workspace extent (B, 12)
    into (B, hidden)."""

    def __init__(self, hidden_size: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(CONTEXT_DIM, hidden_size),
            nn.SiLU(),
            nn.Linear(hidden_size, hidden_size),
            nn.SiLU(),
            nn.Linear(hidden_size, hidden_size),
        )

    def forward(self, context: torch.Tensor) -> torch.Tensor:
        return self.mlp(context)


def local_features(x: torch.Tensor, field: torch.Tensor) -> torch.Tensor:
    """The map where each state is: (B, 256, LOCAL_DIM) from noisy states x (B, 256, 5)
    (normalised) and the local field (B, 3, S, S) (`diffusion.local_field`: ESDF / L and
    its gradient over the square [-1, 1]^2 of normalised means, row 0 at the bottom).

    Bilinear lookups at each state's mean (the border value outside the square): the
    distance as tanh(d / (LOCAL_SCALE L)), so metres near obstacles are resolved on every
    map size, and the two gradient components. The 64 x 64 scene embedding says where
    obstacles lie on the whole map; these say, at the resolution of the field, whether
    and how the current estimate of the path runs into one.
    """
    grid = x[:, None, :, :2]                                            # (B, 1, 256, 2)
    out = F.grid_sample(field, grid, mode="bilinear", padding_mode="border",
                        align_corners=False)[:, :, 0].transpose(1, 2)   # (B, 256, 3)
    return torch.cat([torch.tanh(out[..., :1] / LOCAL_SCALE), out[..., 1:]], -1)


def with_local(x: torch.Tensor, field: torch.Tensor | None, local: bool) -> torch.Tensor:
    """x (B, 256, 5), with the local features appended (B, 256, 8) if `local`."""
    if not local:
        return x
    if field is None:
        raise ValueError("this model reads the local field: pass it")
    return torch.cat([x, local_features(x, field)], -1)


def fourier_positions(p: torch.Tensor, dim: int) -> torch.Tensor:
    """Fixed 2-D Fourier features (..., dim) of points p (..., 2) in the unit square
    [-1, 1]^2: sin and cos of each coordinate at dim / 4 frequencies from pi to 64 pi per
    unit, geometrically spaced (the finest wavelength 1/64 of the square's side: 3 m on a
    200 m map)."""
    if dim % 4:
        raise ValueError(f"Fourier position size {dim} is not a multiple of 4")
    freqs = math.pi * torch.logspace(0.0, math.log10(64.0), dim // 4, device=p.device)
    args = (p[..., :, None] * freqs).flatten(-2)                         # (..., dim / 2)
    return torch.cat([torch.sin(args), torch.cos(args)], -1)


def token_centres(device: torch.device | None = None) -> torch.Tensor:
    """(TOKEN_GRID^2, 2) centres of the scene tokens in the unit square of the workspace
    (row-major from y_min, the dataset's ESDF layout)."""
    u = (torch.arange(TOKEN_GRID, dtype=torch.float32, device=device) + 0.5) / TOKEN_GRID
    gy, gx = torch.meshgrid(2 * u - 1, 2 * u - 1, indexing="ij")
    return torch.stack([gx, gy], -1).reshape(-1, 2)


class SceneEncoder(nn.Module):
    """Small CNN: the map's (B, 3, 64, 64) ESDF / L and its gradient -> (B, hidden).

    Four stride-2 convolutions (64 -> 4 cells), then a linear layer on the flattened
    4 x 4 feature map, so where an obstacle lies is kept, not only that there is one.
    The second convolution's 16 x 16 features are the scene tokens' content.
    """

    def __init__(self, hidden_size: int, width: int = 32) -> None:
        super().__init__()
        chans = (SCENE_CHANNELS, width // 2, width, 2 * width, 2 * width)
        layers: list[nn.Module] = []
        for c_in, c_out in zip(chans[:-1], chans[1:], strict=True):
            layers += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.GroupNorm(8, c_out),
                       nn.SiLU()]
        self.conv = nn.Sequential(*layers)
        self.proj = nn.Linear(chans[-1] * (SCENE_SIZE // 16) ** 2, hidden_size)

    def forward(self, scene: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The embedding (B, hidden) and the 16 x 16 features (B, width, 16, 16)."""
        fine = self.conv[:6](scene)
        return self.proj(self.conv[6:](fine).flatten(1)), fine


class Conditioner(nn.Module):
    """The time-independent part of c: context embedding plus (optional) scene embedding.

    Computed once per sampling run (`condition`) and reused at every denoising step.
    """

    def __init__(self, hidden_size: int, scene: bool) -> None:
        super().__init__()
        self.context = ContextEncoder(hidden_size)
        self.scene = SceneEncoder(hidden_size) if scene else None

    def forward(self, context: torch.Tensor, scene: torch.Tensor | None
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """c (B, hidden) and the scene's 16 x 16 features (Bs, 32, 16, 16) (None without
        scene). The scene may have batch 1 for contexts on one map (it broadcasts)."""
        c = self.context(context)
        if self.scene is None:
            return c, None
        if scene is None:
            raise ValueError("this model is scene-conditioned: pass the scene tensor")
        embedding, fine = self.scene(scene)
        return c + embedding, fine


@dataclass
class Conditioning:
    """What `DiT.condition` computes once per sampling run.

    vector: (B, hidden), the time-independent part of c.
    extent: (B, 2) W / L, H / L of each task's workspace (maps a normalised mean into
        the unit square of the scene tokens).
    memory: per block, the cross-attention's keys and values (Bs, heads, 256, head_dim)
        (Bs = 1 for one map), or None for a block without cross-attention; empty for a
        model without scene tokens.
    """

    vector: torch.Tensor
    extent: torch.Tensor
    memory: tuple[tuple[torch.Tensor, torch.Tensor] | None, ...] = ()


#################################################################################
#                                 Core DiT Model                                #
#################################################################################


class Attention(nn.Module):
    """Multi-head self-attention through `F.scaled_dot_product_attention` (flash / memory
    efficient kernels where the backend has them)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"hidden size {dim} is not a multiple of {num_heads} heads")
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, d // self.num_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class CrossAttention(nn.Module):
    """Multi-head attention from trajectory tokens (B, N, dim) to scene tokens
    (Bs, M, TOKEN_DIM); the output projection starts at zero (identity residual)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(TOKEN_DIM, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def memory(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values (Bs, heads, M, head_dim) of scene tokens (Bs, M, TOKEN_DIM)."""
        b, m, _ = tokens.shape
        kv = self.kv(tokens).reshape(b, m, 2, self.num_heads, -1).permute(2, 0, 3, 1, 4)
        return kv[0], kv[1]

    def forward(self, x: torch.Tensor, keys: torch.Tensor, values: torch.Tensor
                ) -> torch.Tensor:
        b, n, d = x.shape
        q = self.q(x).reshape(b, n, self.num_heads, -1)
        if len(keys) == 1:
            # One map for every row (sampling): all rows' queries as one long sequence,
            # the same attention with one large kernel call instead of B small ones.
            out = F.scaled_dot_product_attention(
                q.reshape(b * n, self.num_heads, -1).transpose(0, 1)[None], keys, values)
            return self.proj(out[0].transpose(0, 1).reshape(b, n, d))
        shape = (b, *keys.shape[1:])
        out = F.scaled_dot_product_attention(q.transpose(1, 2), keys.expand(shape),
                                             values.expand(shape))
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class Mlp(nn.Module):
    """Two linear layers with the exact (erf) GELU between them. The shipped weights were
    trained with DiT's tanh approximation; on a 4 x 4 plan's real inputs the float32 noise
    prediction differs by 6e-5 - 3e-4 (relative norm), 15-100 times less than bfloat16
    rounding, and on these CPUs erf is 6 times faster (0.4 against 2.5 ms a call)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class DiTBlock(nn.Module):
    """A DiT block with adaptive layer norm zero (adaLN-Zero) conditioning and, with
    `cross`, a cross-attention to the scene tokens between attention and MLP."""

    def __init__(self, hidden_size: int, num_heads: int, mlp_ratio: float = 4.0,
                 cross: bool = False) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(hidden_size, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(hidden_size, num_heads)
        self.cross = CrossAttention(hidden_size, num_heads) if cross else None
        self.norm_cross = nn.LayerNorm(hidden_size, elementwise_affine=False, eps=1e-6) \
            if cross else None
        self.norm2 = nn.LayerNorm(hidden_size, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(hidden_size, int(hidden_size * mlp_ratio))
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden_size, 6 * hidden_size))

    def forward(self, x: torch.Tensor, c: torch.Tensor,
                memory: tuple[torch.Tensor, torch.Tensor] | None = None,
                where: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, N, hidden), c (B, hidden); for a cross block the keys and values
        (`CrossAttention.memory`) and the queries' Fourier positions where (B, N, hidden)."""
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = (
            self.adaLN_modulation(c).chunk(6, dim=1))
        x = x + gate_msa.unsqueeze(1) * self.attn(modulate(self.norm1(x), shift_msa, scale_msa))
        if self.cross is not None:
            if memory is None or where is None:
                raise ValueError("a cross-attention block needs the scene tokens")
            x = x + self.cross(self.norm_cross(x) + where, *memory)
        x = x + gate_mlp.unsqueeze(1) * self.mlp(modulate(self.norm2(x), shift_mlp, scale_mlp))
        return x


class FinalLayer(nn.Module):
    """adaLN-modulated LayerNorm and a linear map from tokens back to patches."""

    def __init__(self, hidden_size: int, patch_size: int) -> None:
        super().__init__()
        self.norm_final = nn.LayerNorm(hidden_size, elementwise_affine=False, eps=1e-6)
        self.linear = nn.Linear(hidden_size, patch_size * STATE_DIM)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden_size, 2 * hidden_size))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift, scale = self.adaLN_modulation(c).chunk(2, dim=1)
        return self.linear(modulate(self.norm_final(x), shift, scale))


class DiT(nn.Module):
    """Diffusion model with a Transformer backbone: predicts the noise (B, 256, 5).

    Args:
        hidden_size, depth, num_heads, mlp_ratio: transformer width, blocks, heads, MLP
            width as a multiple of `hidden_size`.
        patch_size: states per token; 256 / patch_size tokens.
        scene: condition on the map (False is variant A).
        local: also read the local field at every state (`local_features`, appended to
            the state before patchifying); needs `scene`.
        tokens: cross-attend to the 16 x 16 scene tokens in every other block (the
            second, fourth, ...); needs `scene`.
    """

    def __init__(self, hidden_size: int = 128, depth: int = 4, num_heads: int = 4,
                 patch_size: int = 4, mlp_ratio: float = 4.0, scene: bool = True,
                 local: bool = False, tokens: bool = False) -> None:
        super().__init__()
        if HORIZON % patch_size:
            raise ValueError(f"patch size {patch_size} does not divide the horizon {HORIZON}")
        if local and not scene:
            raise ValueError("local features are part of the scene input: local needs scene")
        if tokens and not scene:
            raise ValueError("scene tokens are part of the scene input: tokens needs scene")
        self.patch_size = patch_size
        self.num_tokens = HORIZON // patch_size
        self.local = local
        self.tokens = tokens
        in_dim = STATE_DIM + (LOCAL_DIM if local else 0)
        self.x_embedder = nn.Linear(patch_size * in_dim, hidden_size)
        self.t_embedder = TimestepEmbedder(hidden_size)
        self.conditioner = Conditioner(hidden_size, scene)
        # Fixed (not learned) sin-cos positions.
        self.register_buffer("pos_embed", torch.zeros(1, self.num_tokens, hidden_size),
                             persistent=False)
        self.blocks = nn.ModuleList(
            [DiTBlock(hidden_size, num_heads, mlp_ratio, cross=tokens and i % 2 == 1)
             for i in range(depth)])
        self.final_layer = FinalLayer(hidden_size, patch_size)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        def _basic_init(module: nn.Module) -> None:
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                if module.bias is not None:
                    nn.init.constant_(module.bias, 0)

        self.apply(_basic_init)
        pos = get_1d_sincos_pos_embed(self.pos_embed.shape[-1], self.num_tokens)
        self.pos_embed.copy_(torch.from_numpy(pos).float().unsqueeze(0))
        nn.init.normal_(self.t_embedder.mlp[0].weight, std=0.02)
        nn.init.normal_(self.t_embedder.mlp[2].weight, std=0.02)
        # Zero-out the adaLN modulation of every block: the gates start at 0, so each
        # block is the identity and the network starts as a shallow, stable map (the
        # "-Zero" of adaLN-Zero, which trained best in the DiT paper).
        for block in self.blocks:
            nn.init.constant_(block.adaLN_modulation[-1].weight, 0)
            nn.init.constant_(block.adaLN_modulation[-1].bias, 0)
        # Zero-out the output layer: the untrained model predicts zero noise.
        nn.init.constant_(self.final_layer.adaLN_modulation[-1].weight, 0)
        nn.init.constant_(self.final_layer.adaLN_modulation[-1].bias, 0)
        nn.init.constant_(self.final_layer.linear.weight, 0)
        nn.init.constant_(self.final_layer.linear.bias, 0)
        # Cross-attention starts as the identity too (zero output projection).
        for block in self.blocks:
            if block.cross is not None:
                nn.init.constant_(block.cross.proj.weight, 0)
                nn.init.constant_(block.cross.proj.bias, 0)

    def condition(self, context: torch.Tensor, scene: torch.Tensor | None) -> Conditioning:
        """Time-independent conditioning from context (B, 12) and scene (B or 1, 3, 64,
        64) (ignored, may be None, for a model without scene input; batch 1 when every
        task lies on one map, so the scene tokens are encoded once)."""
        vector, fine = self.conditioner(context, scene)
        extent = context[:, -2:]
        if not self.tokens:  # (a token model has a scene: `fine` is set)
            return Conditioning(vector, extent)
        tokens = fine.flatten(2).transpose(1, 2) + fourier_positions(
            token_centres(fine.device), TOKEN_DIM)
        memory = tuple(None if block.cross is None else block.cross.memory(tokens)
                       for block in self.blocks)
        return Conditioning(vector, extent, memory)

    def patchify(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 256, C) -> (B, 64, 4 C) for patch size 4."""
        return x.reshape(x.shape[0], self.num_tokens, self.patch_size * x.shape[-1])

    def unpatchify(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 64, 20) -> (B, 256, 5)."""
        return x.reshape(x.shape[0], HORIZON, STATE_DIM)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: Conditioning,
                field: torch.Tensor | None = None) -> torch.Tensor:
        """Noise prediction (B, 256, 5) for noisy trajectories x (B, 256, 5), timesteps
        t (B,), `condition`'s output and, for a `local` model, the local field
        (B, 3, S, S)."""
        h = self.x_embedder(self.patchify(with_local(x, field, self.local))) + self.pos_embed
        c = self.t_embedder(t) + cond.vector
        where = None
        if self.tokens:
            # Each patch's mean position in the scene's unit square (clamped: noise).
            centre = x[..., :2].reshape(len(x), self.num_tokens, self.patch_size, 2).mean(2)
            square = (centre / cond.extent[:, None]).clamp(-1.5, 1.5)
            where = fourier_positions(square, h.shape[-1])
        memory = cond.memory or (None,) * len(self.blocks)
        for block, mem in zip(self.blocks, memory, strict=True):
            h = block(h, c, mem, where)
        return self.unpatchify(self.final_layer(h, c))


#################################################################################
#                          Sine/Cosine Positional Embedding                     #
#################################################################################


def get_1d_sincos_pos_embed(embed_dim: int, length: int) -> np.ndarray:
    """(length, embed_dim) float64: sin on the first half of the channels, cos on the other."""
    if embed_dim % 2:
        raise ValueError(f"embedding size {embed_dim} must be even")
    omega = 1.0 / 10000 ** (np.arange(embed_dim // 2, dtype=np.float64) / (embed_dim / 2.0))
    out = np.arange(length, dtype=np.float64)[:, None] * omega[None]
    return np.concatenate([np.sin(out), np.cos(out)], axis=1)


#################################################################################
#                                   DiT Configs                                 #
#################################################################################


@dataclass(frozen=True)
class DiTConfig:
    """A named DiT size."""

    hidden_size: int
    depth: int
    num_heads: int
    patch_size: int

    def build(self, scene: bool, local: bool = False, tokens: bool = False) -> DiT:
        return DiT(self.hidden_size, self.depth, self.num_heads, self.patch_size, scene=scene,
                   local=local, tokens=tokens)


DIT_MODELS: dict[str, DiTConfig] = {
    "DiT-T/4": DiTConfig(hidden_size=32, depth=2, num_heads=2, patch_size=4),  # tests
    "DiT-XS/4": DiTConfig(hidden_size=96, depth=4, num_heads=4, patch_size=4),
    "DiT-S/4": DiTConfig(hidden_size=128, depth=6, num_heads=4, patch_size=4),
    "DiT-S/8": DiTConfig(hidden_size=128, depth=6, num_heads=4, patch_size=8),
    "DiT-B/4": DiTConfig(hidden_size=256, depth=8, num_heads=8, patch_size=4),
    "DiT-L/4": DiTConfig(hidden_size=512, depth=12, num_heads=8, patch_size=4),
}
