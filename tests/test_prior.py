"""Geodesic prior trajectories and sampling from them (SDEdit)."""

import numpy as np
import torch

from swarmdiff_planner.diffusion import (
    DiffusionConfig,
    NoiseSchedule,
    SamplerConfig,
    context_vector,
    ddim_sample,
    encode_states,
)
from swarmdiff_planner.gaussian import cvar_factor
from swarmdiff_planner.geometry import Obstacles
from swarmdiff_planner.metrics import path_lengths
from swarmdiff_planner.models import build_model
from swarmdiff_planner.prior import _grid_graph, grid_priors, prior_trajectories
from swarmdiff_planner.world import World

BOUNDS = (0.0, 20.0, 0.0, 15.0)
# A wall across the map at x = 9..11 with a door at y = 9..11.
WALL = [np.array([[9.0, 0.0], [11.0, 0.0], [11.0, 9.0], [9.0, 9.0]]),
        np.array([[9.0, 11.0], [11.0, 11.0], [11.0, 15.0], [9.0, 15.0]])]
START = np.array([[3.0, 3.0, 1.0, 0.8, 0.2]])
GOAL = np.array([[17.0, 3.0, 0.9, 1.1, -0.3]])
CLEARANCE = 0.3


def test_prior_goes_through_the_door_with_exact_endpoints_and_capped_sigmas():
    world = World.from_obstacles(BOUNDS, Obstacles(WALL), resolution=0.1)
    prior = prior_trajectories(world, START, GOAL, CLEARANCE, alpha=0.1)
    assert prior.shape == (1, 256, 5)
    np.testing.assert_array_equal(prior[:, 0], START)
    np.testing.assert_array_equal(prior[:, -1], GOAL)
    means = prior[0, :, :2]
    in_wall = (means[:, 0] > 9.0) & (means[:, 0] < 11.0)
    assert in_wall.any() and np.all((means[in_wall, 1] > 9.0) & (means[in_wall, 1] < 11.0))
    assert world.distance(means[1:-1]).min() > 0.0
    # In the 2 m door the sigmas leave room for the CVaR check: at most 1 m / factor.
    assert prior[0, in_wall, 2:4].max() < 1.0 / cvar_factor(0.1)
    assert np.all(prior[0, :, 2:4] > 0) and np.all(np.abs(prior[0, :, 4]) < 1)


def test_nearest_free_cell_is_the_searched_one():
    world = World.from_obstacles(BOUNDS, Obstacles(WALL), resolution=0.1)
    grid = _grid_graph(world, CLEARANCE, 30)
    # Points in free cells, in the wall's cells, off the map.
    points = np.random.default_rng(0).uniform([-2.0, -2.0], [22.0, 17.0], (2000, 2))
    d2 = ((points[:, None] - grid.centres[grid.free][None]) ** 2).sum(-1)
    found = grid.nearest_free(points)
    assert np.isin(found, grid.free).all()
    np.testing.assert_allclose(d2[np.arange(len(points)), np.searchsorted(grid.free, found)],
                               d2.min(axis=1), atol=1e-12)


def test_unreachable_goal_gets_the_straight_line():
    closed = WALL + [np.array([[9.0, 9.0], [11.0, 9.0], [11.0, 11.0], [9.0, 11.0]])]
    world = World.from_obstacles(BOUNDS, Obstacles(closed), resolution=0.1)
    means = prior_trajectories(world, START, GOAL, CLEARANCE, alpha=0.1)[0, :, :2]
    np.testing.assert_allclose(means[:, 1], 3.0, atol=1e-9)
    np.testing.assert_allclose(np.diff(means[:, 0]), 14.0 / 255, atol=1e-9)


def test_sampling_starts_from_the_prior():
    world = World.from_obstacles(BOUNDS, Obstacles(WALL), resolution=0.1)
    bounds = torch.tensor([BOUNDS], dtype=torch.float32)
    prior = encode_states(torch.as_tensor(prior_trajectories(
        world, START, GOAL, CLEARANCE, alpha=0.1), dtype=torch.float32), bounds)
    start, goal = prior[:, 0], prior[:, -1]
    torch.manual_seed(0)
    model = build_model("DiT-T/4", scene=False).eval()  # adaLN-Zero: predicts zero noise
    states = torch.as_tensor(np.concatenate([START, GOAL]), dtype=torch.float32)
    cond = model.condition(context_vector(states[:1], states[1:], bounds), None)
    schedule = NoiseSchedule(DiffusionConfig())
    near = SamplerConfig(prior_abar=0.999, prior_steps=1, final_steps=0, repair_steps=0)
    x = ddim_sample(model, schedule, cond, start, goal, near,
                    generator=torch.Generator().manual_seed(0), prior=prior)
    assert torch.equal(x[:, 0], start) and torch.equal(x[:, -1], goal)
    assert float((x - prior).abs().mean()) < 0.05
    noise = ddim_sample(model, schedule, cond, start, goal, SamplerConfig(steps=2),
                        generator=torch.Generator().manual_seed(0))
    assert float((noise - prior).abs().mean()) > 0.3


# A 200 m x 150 m map (the paper's scale) with a wall at x = 99..101: a 2.4 m door on the
# straight line at y = 60.5..62.9 and a 6 m door up at y = 120..126. The coarse grid (1.6 m
# cells) reads the ESDF 0.8 m off the narrow door's middle (at y = 60.9 and 62.5), where it
# is below the 0.6 m clearance: the door is lost; the fine grid (0.8 m) reads it at 61.7.
BIG = (0.0, 200.0, 0.0, 150.0)
DOORS = [np.array([[99.0, 0.0], [101.0, 0.0], [101.0, 60.5], [99.0, 60.5]]),
         np.array([[99.0, 62.9], [101.0, 62.9], [101.0, 120.0], [99.0, 120.0]]),
         np.array([[99.0, 126.0], [101.0, 126.0], [101.0, 150.0], [99.0, 150.0]])]
BIG_START = np.array([[20.0, 61.7, 0.5, 0.5, 0.0]])
BIG_GOAL = np.array([[180.0, 61.7, 0.5, 0.5, 0.0]])


def crossing(means: np.ndarray, x: float = 100.0) -> float:
    """y [m] where a mean path (H, 2) passes x."""
    return float(np.interp(x, means[:, 0], means[:, 1]))


def test_a_finer_grid_finds_the_narrow_door_the_coarse_one_loses():
    world = World.from_obstacles(BIG, Obstacles(DOORS), resolution=0.2)
    coarse, fine = (prior_trajectories(world, BIG_START, BIG_GOAL, 0.6, alpha=0.1,
                                       cells=cells)[0] for cells in (120, 240))
    assert 120.0 < crossing(coarse[:, :2]) < 126.0
    assert 60.5 < crossing(fine[:, :2]) < 62.9
    length = path_lengths(np.stack([coarse[:, :2], fine[:, :2]]))
    assert length[1] < 165.0 < length[0]


def test_grid_priors_are_each_grids_prior_and_share_equal_strides():
    world = World.from_obstacles(BOUNDS, Obstacles(WALL), resolution=0.1)  # 200 cells wide
    priors = grid_priors(world, START, GOAL, CLEARANCE, alpha=0.1, grids=(120, 160, 200))
    assert priors.shape == (1, 3, 256, 5)
    for k, cells in enumerate((120, 160, 200)):
        np.testing.assert_array_equal(priors[:, k], prior_trajectories(
            world, START, GOAL, CLEARANCE, alpha=0.1, cells=cells))
    # 160 and 200 cells are both stride 1 here: one grid.
    np.testing.assert_array_equal(priors[:, 1], priors[:, 2])
    assert not np.array_equal(priors[:, 0], priors[:, 1])
