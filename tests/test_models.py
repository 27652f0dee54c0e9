"""Denoiser networks: shapes, adaLN-Zero initialisation, size registry, U-Net parity."""

import pytest
import torch

from swarmdiff_planner.models import MODELS, build_model, count_parameters
from swarmdiff_planner.models.dit import DiTBlock

torch.set_num_threads(1)


@pytest.mark.parametrize("name", ["DiT-T/4", "UNet-T", "DiT-XS/4", "UNet-XS"])
@pytest.mark.parametrize("scene", [True, False])
def test_output_shape(name, scene):
    model = build_model(name, scene=scene)
    x = torch.randn(3, 256, 5)
    cond = model.condition(torch.randn(3, 12), torch.randn(3, 3, 64, 64) if scene else None)
    out = model(x, torch.tensor([0, 50, 99]), cond)
    assert out.shape == (3, 256, 5)
    assert torch.isfinite(out).all()


def test_scene_model_needs_the_scene():
    with pytest.raises(ValueError, match="scene"):
        build_model("DiT-T/4", scene=True).condition(torch.randn(1, 12), None)


def test_adaln_zero_block_is_identity_and_untrained_dit_predicts_zero():
    torch.manual_seed(0)
    model = build_model("DiT-T/4")
    block = model.blocks[0]
    assert isinstance(block, DiTBlock)
    x, c = torch.randn(2, 64, 32), torch.randn(2, 32)
    assert torch.equal(block(x, c), x)
    cond = model.condition(torch.randn(2, 12), torch.randn(2, 3, 64, 64))
    assert torch.equal(model(torch.randn(2, 256, 5), torch.tensor([3, 70]), cond),
                       torch.zeros(2, 256, 5))


@pytest.mark.parametrize("dit,unet", [("DiT-T/4", "UNet-T"), ("DiT-XS/4", "UNet-XS"),
                                      ("DiT-S/4", "UNet-S"), ("DiT-B/4", "UNet-B")])
def test_unet_parameter_count_within_ten_percent_of_dit(dit, unet):
    for scene in (True, False):
        a = count_parameters(build_model(dit, scene))
        b = count_parameters(build_model(unet, scene))
        assert abs(b / a - 1.0) <= 0.10, (dit, unet, scene, a, b)


def test_registry_names_and_unknown_name():
    assert {"DiT-S/4", "DiT-B/4", "UNet-S"} <= set(MODELS)
    with pytest.raises(ValueError, match="unknown model"):
        build_model("DiT-Huge/1")
