"""Guidance costs: values on known trajectories, and guidance lowers each cost."""

import numpy as np
import pytest
import torch

from swarmdiff_planner.diffusion import decode_states, encode_states
from swarmdiff_planner.gaussian import w2_states
from swarmdiff_planner.geometry import Obstacles
from swarmdiff_planner.guidance import (
    CollisionCost,
    CostGuide,
    GuidanceConfig,
    SmoothnessCost,
    TransportCost,
)
from swarmdiff_planner.world import World

torch.set_num_threads(1)
BOUNDS = (0.0, 20.0, 0.0, 15.0)
BLOCK = [np.array([[8.0, 5.0], [12.0, 5.0], [12.0, 10.0], [8.0, 10.0]])]


@pytest.fixture(scope="module")
def world() -> World:
    return World.from_obstacles(BOUNDS, Obstacles(BLOCK), resolution=0.1)


def line(a, b, n: int = 256) -> torch.Tensor:
    s = torch.linspace(0, 1, n)[:, None]
    return (torch.tensor(a) * (1 - s) + torch.tensor(b) * s)[None].float()


def test_costs_on_known_trajectories(world):
    free = line([2.0, 2.0, 0.3, 0.3, 0.0], [18.0, 2.0, 0.3, 0.3, 0.0])
    through = line([2.0, 7.5, 0.3, 0.3, 0.0], [18.0, 7.5, 0.3, 0.3, 0.0])
    collision = CollisionCost(world, 20.0, alpha=0.1, clearance=0.4)
    assert float(collision(free)) == 0.0
    assert float(collision(through)) > 1.0
    transport = TransportCost(20.0)
    expected = w2_states(free[0, :-1].double().numpy(), free[0, 1:].double().numpy()).sum() / 20
    assert float(transport(free)) == pytest.approx(expected, rel=1e-4)
    smooth = SmoothnessCost()
    z = encode_states(free.double(), torch.tensor([BOUNDS], dtype=torch.float64))
    assert float(smooth(z)) == pytest.approx(0.0, abs=1e-3)  # float32 line, 12 / dt^3 = 2e8
    wiggly = z.clone()
    wiggly[0, 1:-1, 1] += 0.005 * torch.sin(torch.arange(254.0))
    assert float(smooth(wiggly)) > 1.0
    # The cost is the quadratic form of its Hessian, and the proximal step lowers it.
    quad = 0.5 * torch.einsum("bic,ij,bjc->b", wiggly, smooth.hessian, wiggly)
    assert float(smooth(wiggly)) == pytest.approx(float(quad), rel=1e-9)
    smoothed = smooth.prox(wiggly.float(), 5e-6)
    assert float(smooth(smoothed.double())) < 0.01 * float(smooth(wiggly))
    assert torch.equal(smoothed[:, [0, -1]], wiggly.float()[:, [0, -1]])


@pytest.mark.parametrize("which", ["collision", "transport"])
def test_written_out_gradients_match_autograd(world, which):
    """The guide's gradients are written out; they must be autograd's of the cost values,
    through the decoding, on trajectories that graze and cross the block (float64)."""
    gen = torch.Generator().manual_seed(1)
    bounds = torch.tensor([BOUNDS] * 16, dtype=torch.float64)
    base = line([2.0, 7.0, 0.4, 0.3, 0.1], [18.0, 8.0, 0.3, 0.4, -0.1]).double()
    x = encode_states(base.expand(16, -1, -1), bounds)
    x = x + 0.3 * torch.randn(x.shape, generator=gen, dtype=torch.float64)
    x[:4, :, 1] = x[:4, :, 1] - 1.0  # below the block, partly clear of it
    config = GuidanceConfig(collision=float(which == "collision"),
                            transport=float(which == "transport"), grad_clip=1e9)
    guide = CostGuide.for_world(world, bounds, clearance=0.4, config=config)
    cost = guide.costs[0][1]
    z = x.clone().requires_grad_(True)
    (auto,) = torch.autograd.grad(cost(decode_states(z, bounds)).sum(), z)
    auto[..., 2:] *= config.shape_gain
    auto[:, [0, -1]] = 0.0
    written = -guide.gradient(x)  # weight 1
    assert float(auto.abs().max()) > 0.01
    torch.testing.assert_close(written, auto, rtol=1e-6, atol=1e-9)
    if which == "collision":  # the repair's one-lookup pass gives the same cost
        value, _ = cost.cost_and_gradient(decode_states(x, bounds).permute(2, 0, 1))
        assert torch.equal(value, cost(decode_states(x, bounds)))


@pytest.mark.parametrize("which", ["collision", "transport", "smoothness"])
def test_guidance_lowers_each_cost(world, which):
    gen = torch.Generator().manual_seed(0)
    base = line([2.0, 7.0, 0.4, 0.3, 0.1], [18.0, 8.0, 0.3, 0.4, -0.1])
    bounds = torch.tensor([BOUNDS]).float()
    x = encode_states(base, bounds) + 0.02 * torch.randn(1, 256, 5, generator=gen)
    x[:, 0], x[:, -1] = encode_states(base, bounds)[:, [0, -1]].unbind(1)
    weights = {"collision": 0.0, "transport": 0.0, "smoothness": 0.0,
               which: 5e-6 if which == "smoothness" else 1.0}
    config = GuidanceConfig(**weights, start_fraction=0.0, max_step=0.02)
    guide = CostGuide.for_world(world, bounds, clearance=0.4, config=config)
    if which == "smoothness":
        def cost(z):
            return guide.smoothness(z)
    else:
        def cost(z):
            return guide.costs[0][1](decode_states(z, bounds))
    before = float(cost(x))
    endpoints = x[:, [0, -1]].clone()
    for step in range(30):
        x = x + guide(x, variance=1.0, step=step, n_steps=30)
    after = float(cost(x))
    assert after < 0.7 * before, (which, before, after)
    assert torch.equal(x[:, [0, -1]], endpoints)


def test_guidance_schedule_and_step_bound(world):
    bounds = torch.tensor([BOUNDS]).float()
    x = encode_states(line([2.0, 7.5, 0.3, 0.3, 0.0], [18.0, 7.5, 0.3, 0.3, 0.0]), bounds)
    guide = CostGuide.for_world(world, bounds, 0.4, GuidanceConfig(
        start_fraction=0.5, max_step=0.01, smoothness=0.0))
    assert guide(x, 1.0, step=2, n_steps=10) is None
    shift = guide(x, 1.0, step=5, n_steps=10)
    assert shift.norm(dim=-1).max() <= 0.01 + 1e-6
    stronger = GuidanceConfig().scaled(3.0)
    assert stronger.collision == 3 * GuidanceConfig().collision
    assert stronger.start_fraction < GuidanceConfig().start_fraction


def test_repair_works_only_on_pairs_without_a_clear_sample(world):
    # Rows: pair 0 = (through the block, clear), pair 1 = (through, through).
    bounds = torch.tensor([BOUNDS] * 4).float()
    through = line([2.0, 7.5, 0.3, 0.3, 0.0], [18.0, 7.2, 0.3, 0.3, 0.0])
    free = line([2.0, 2.0, 0.3, 0.3, 0.0], [18.0, 2.0, 0.3, 0.3, 0.0])
    x = encode_states(torch.cat([through, free, through, through]), bounds)
    guide = CostGuide.for_world(world, bounds, 0.4, GuidanceConfig(), group=2)
    collision = guide.trigger
    before = collision(decode_states(x, bounds))
    original = x.clone()
    x = guide.repair(x, variance=1e-3, steps=200)
    after = collision(decode_states(x, bounds))
    assert torch.equal(x[:2], original[:2])  # pair 0 has a clear sample: left alone
    assert float(after[2:].max()) < 0.2 * float(before[2:].min())
    assert torch.equal(x[2:, [0, -1]], original[2:, [0, -1]])
    with pytest.raises(ValueError, match="group must divide"):
        CostGuide.for_world(world, bounds[:3], 0.4, GuidanceConfig(), group=2)


@pytest.mark.timeout(60)
def test_smoothness_prox_solves_its_system_with_two_threads():
    # torch's batched CPU LU hung with more than one thread (pytorch/pytorch#141358).
    smooth = SmoothnessCost(qc=(1.0, 2.0, 1.0, 1.0, 0.5))
    z = torch.randn(3, 256, 5, generator=torch.Generator().manual_seed(0))
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        y = smooth.prox(z, 1e-5)
    finally:
        torch.set_num_threads(before)
    assert torch.equal(y[:, [0, -1]], z[:, [0, -1]])
    # Optimality: y - z + tau H y / qc vanishes on the inner states.
    h = smooth.hessian.float()
    residual = y - z + 1e-5 * torch.einsum("ij,bjc->bic", h, y) / smooth.qc.float()
    assert residual[:, 1:-1].abs().max() < 1e-3 * z.abs().max()
