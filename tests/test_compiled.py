"""torch.compile of the sampler: the same steps as eager, and eager where compiling fails."""

import logging

import numpy as np
import pytest
import torch

from swarmdiff_planner.compiled import Compiled
from swarmdiff_planner.diffusion import encode_states, load_weights
from swarmdiff_planner.diffusion_planner import (
    DiffusionPairPlanner,
    DiffusionPlannerConfig,
    SafetyCheck,
    default_weights,
)
from swarmdiff_planner.geometry import Obstacles
from swarmdiff_planner.guidance import CostGuide, GuidanceConfig
from swarmdiff_planner.macro import SwarmPrmPlanner
from swarmdiff_planner.swarmprm import RoadmapConfig
from swarmdiff_planner.world import World

BOUNDS = (0.0, 20.0, 0.0, 15.0)
BLOCK = [np.array([[8.0, 4.0], [12.0, 4.0], [12.0, 11.0], [8.0, 11.0]])]
RADIUS = 0.2


@pytest.fixture(scope="module")
def world() -> World:
    return World.from_obstacles(BOUNDS, Obstacles(BLOCK), resolution=0.1)


def test_a_failing_compiler_falls_back_to_eager_with_one_warning(caplog):
    def broken(graph, inputs):
        raise RuntimeError("no C++ compiler")

    f = Compiled(lambda x: x * 2.0 + 1.0, backend=broken)
    with caplog.at_level(logging.WARNING, logger="swarmdiff_planner.compiled"):
        assert torch.equal(f(torch.ones(3)), torch.full((3,), 3.0))
        assert torch.equal(f(torch.zeros(4)), torch.ones(4))
    assert f.failed
    assert len([r for r in caplog.records if "running it eagerly" in r.message]) == 1


def test_compiled_guidance_takes_the_eager_steps(world):
    """A guided step and the repair steps through torch.compile equal the eager ones to
    float rounding, on a batch that straddles the block (collision, transport, GP)."""
    s = np.linspace(0.0, 1.0, 256)
    rows = [np.column_stack([2.0 + 16.0 * s, np.full(256, y), np.full(256, 0.5),
                             np.full(256, 0.4), np.full(256, 0.1)]) for y in (3.0, 6.0, 9.0)]
    bounds = torch.tensor([BOUNDS] * 3, dtype=torch.float32)
    x = encode_states(torch.as_tensor(np.stack(rows), dtype=torch.float32), bounds)
    guides = [CostGuide.for_world(world, bounds, RADIUS + 0.2, GuidanceConfig(), compile=c)
              for c in (False, True)]
    eager, compiled = (g.shift(x, 1e-3, bounds) for g in guides)
    assert eager.abs().max() > 1e-3  # the rows through the block are pushed
    torch.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-6)
    eager, compiled = (g.repair(x.clone(), 1e-4, 5) for g in guides)
    torch.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_compiled_planner_warms_up_and_plans_deterministically(world):
    """The shipped model through torch.compile: the warm-up compiles it; its plans keep the
    endpoints, pass the exact check, and come out the same twice."""
    expert = SwarmPrmPlanner(world, RADIUS, RoadmapConfig.for_workspace(
        20.0, 15.0, RADIUS, n_nodes=400, seed=0))
    p = DiffusionPairPlanner(load_weights(default_weights("swarmdiff")), world, RADIUS,
                             DiffusionPlannerConfig(compile=True), expert=expert)
    assert p.warm_up() > 0
    starts = np.array([[2.0, 3.0, 0.5, 0.4, 0.0], [2.0, 12.0, 0.4, 0.4, 0.2]])
    goals = np.array([[18.0, 3.0, 0.4, 0.5, 0.0], [18.0, 12.0, 0.4, 0.4, -0.2]])
    first = p.plan_pairs(starts, goals, np.zeros((2, 2)))
    again = p.plan_pairs(starts, goals, np.zeros((2, 2)))
    np.testing.assert_array_equal(first[0], again[0])
    assert np.all(np.isfinite(first[1]))
    assert np.array_equal(first[0][:, :, 0], np.repeat(starts[:, None], 2, axis=1))
    assert np.all(SafetyCheck(world, RADIUS, 0.1, 0.05).trajectory_margin(
        first[0].reshape(-1, 256, 5)) >= 0)
