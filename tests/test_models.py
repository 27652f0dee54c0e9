"""Denoiser networks: shapes, adaLN-Zero initialisation, size registry, U-Net parity,
the local field lookup."""

import numpy as np
import pytest
import torch

from swarmdiff_planner.diffusion import encode_states, local_field
from swarmdiff_planner.geometry import Obstacles
from swarmdiff_planner.models import MODELS, build_model, count_parameters
from swarmdiff_planner.models.dit import LOCAL_SCALE, DiTBlock, local_features
from swarmdiff_planner.world import World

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


@pytest.mark.parametrize("name", ["DiT-T/4", "UNet-T"])
def test_local_model_reads_the_field_and_needs_it(name):
    model = build_model(name, scene=True, local=True)
    x = torch.randn(2, 256, 5)
    cond = model.condition(torch.randn(2, 12), torch.randn(2, 3, 64, 64))
    field = torch.randn(1, 3, 32, 32).expand(2, -1, -1, -1)
    assert model(x, torch.tensor([0, 50]), cond, field).shape == (2, 256, 5)
    with pytest.raises(ValueError, match="local field"):
        model(x, torch.tensor([0, 50]), cond)
    with pytest.raises(ValueError, match="local needs scene"):
        build_model(name, scene=False, local=True)


def test_local_features_give_distance_and_normal_where_each_state_is():
    # A 2 m box in the middle of an 8 m x 6 m arena (walls count; outside is negative).
    bounds = (0.0, 8.0, 0.0, 6.0)
    box = np.array([[3.0, 2.0], [5.0, 2.0], [5.0, 4.0], [3.0, 4.0]])
    world = World.from_obstacles(bounds, Obstacles([box]), 0.05)
    field = torch.from_numpy(local_field(world.distance, bounds))[None]
    points = np.array([[4.0, 3.0], [1.0, 3.0], [4.0, 5.9], [4.0, 6.5], [6.0, 3.0]])
    states = torch.as_tensor(np.column_stack([points, np.full((5, 2), 0.3), np.zeros(5)]),
                             dtype=torch.float32)
    z = encode_states(states[None], torch.tensor([bounds]))
    out = local_features(z, field)[0]
    metres = torch.atanh(out[:, 0].clamp(-1 + 1e-6, 1 - 1e-6)) * LOCAL_SCALE * 8.0
    np.testing.assert_allclose(metres, [-1.0, 1.0, 0.1, -0.5, 1.0], atol=0.05)
    np.testing.assert_allclose(out[:, 1:], [[0, 0], [1, 0], [0, -1], [0, -1], [1, 0]],
                               atol=0.05)


def test_scene_tokens_see_the_map_once_per_run_and_start_as_identity():
    torch.manual_seed(0)
    model = build_model("DiT-T/4", scene=True, tokens=True)
    x, t = torch.randn(3, 256, 5), torch.tensor([3, 40, 90])
    context, scene = torch.randn(3, 12), torch.randn(1, 3, 64, 64)
    # Zero-initialised cross-attention output: an untrained model predicts zero noise.
    assert torch.equal(model(x, t, model.condition(context, scene)), torch.zeros(3, 256, 5))
    for block in model.blocks:
        if block.cross is not None:
            torch.nn.init.normal_(block.cross.proj.weight, std=0.5)
    torch.nn.init.normal_(model.final_layer.linear.weight, std=0.5)
    torch.nn.init.normal_(model.final_layer.adaLN_modulation[-1].bias, std=0.5)
    out = model(x, t, model.condition(context, scene))
    # One map for every task: its tokens broadcast, as if the scene were repeated.
    torch.testing.assert_close(out, model(x, t, model.condition(context,
                                                                scene.expand(3, -1, -1, -1))))
    other = scene.clone()
    other[..., :8, :8] += 1.0  # one corner of the map changes
    assert not torch.allclose(out, model(x, t, model.condition(context, other)))
    assert [b.cross is not None for b in model.blocks] == [False, True]
    with pytest.raises(ValueError, match="tokens needs scene"):
        build_model("DiT-T/4", scene=False, tokens=True)
    with pytest.raises(ValueError, match="U-Net has none"):
        build_model("UNet-T", scene=True, tokens=True)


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
    for scene, local, tokens in ((True, True, True), (True, True, False),
                                 (True, False, False), (False, False, False)):
        a = count_parameters(build_model(dit, scene, local, tokens))
        b = count_parameters(build_model(unet, scene, local))
        assert abs(b / a - 1.0) <= 0.10, (dit, unet, scene, local, tokens, a, b)


def test_registry_names_and_unknown_name():
    assert {"DiT-S/4", "DiT-B/4", "UNet-S"} <= set(MODELS)
    with pytest.raises(ValueError, match="unknown model"):
        build_model("DiT-Huge/1")
