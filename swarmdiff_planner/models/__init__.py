"""Denoising networks: the DiT (`dit.py`) and the temporal U-Net (`unet.py`), by name.

`build_model("DiT-S/4", scene=True)` makes a model; every model has the same interface:
`condition(context (B, 12), scene (B or 1, 3, 64, 64) | None) -> cond` (the DiT's
`Conditioning`, the U-Net's (B, hidden) vector) and
`forward(x (B, 256, 5), t (B,), cond, field=None) -> predicted noise (B, 256, 5)`, where
`field` (B, 3, S, S) is the local field a `local=True` model reads at every state; a
`tokens=True` DiT also cross-attends to scene tokens.
"""

from __future__ import annotations

from torch import nn

from swarmdiff_planner.models.dit import DIT_MODELS, DiT, DiTConfig
from swarmdiff_planner.models.unet import UNET_MODELS, TemporalUnet, UNetConfig

MODELS: dict[str, DiTConfig | UNetConfig] = {**DIT_MODELS, **UNET_MODELS}


def build_model(name: str, scene: bool = True, local: bool = False,
                tokens: bool = False) -> nn.Module:
    """A freshly initialised model of the named size; `scene=False` drops the map input,
    `local=True` adds the local field at every state, `tokens=True` the scene tokens."""
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; available: {', '.join(MODELS)}")
    return MODELS[name].build(scene, local, tokens)


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


__all__ = ["MODELS", "DiT", "TemporalUnet", "build_model", "count_parameters"]
