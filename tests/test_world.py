"""World: rasterisation, ESDF accuracy and sign, gradient, numpy/torch lookups, map layout."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from swarmdiff_planner.geometry import Obstacles
from swarmdiff_planner.world import OccupancyGrid, World, auto_resolution

BOUNDS = (0.0, 10.0, 0.0, 8.0)
RES = 0.05


def _rect(x0, y0, x1, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def _hexagon(cx, cy, r, phase):
    ang = phase + np.arange(6) * np.pi / 3
    return np.c_[cx + r * np.cos(ang), cy + r * np.sin(ang)]


@pytest.fixture(scope="module")
def obstacles():
    # Corners of at least 90 degrees: there a centre-based grid is within a cell.
    rot = np.array([[np.cos(0.4), -np.sin(0.4)], [np.sin(0.4), np.cos(0.4)]])
    tilted = (_rect(-0.8, -0.3, 0.8, 0.3) @ rot.T) + [7.0, 2.0]
    return Obstacles(
        [_rect(1.0, 1.0, 3.0, 2.5), _hexagon(5.0, 5.5, 1.2, 0.3), tilted, _rect(1.5, 6.0, 1.9, 7.0)]
    )


@pytest.fixture(scope="module")
def world(obstacles):
    return World.from_obstacles(BOUNDS, obstacles, RES, walls=False)


def test_occupancy_is_cell_centre_inside(world, obstacles):
    centres = world.cell_centres()
    assert world.shape == (160, 200)
    np.testing.assert_array_equal(
        world.occupancy, obstacles.contains(centres.reshape(-1, 2)).reshape(world.shape)
    )


def test_esdf_within_a_cell_of_exact(world, obstacles):
    pts = np.random.default_rng(0).uniform([0.5, 0.5], [9.5, 7.5], (4000, 2))
    exact = obstacles.signed_distance(pts)
    err = world.distance(pts) - exact
    assert np.abs(err).max() < RES
    assert abs(err.mean()) < 0.25 * RES  # the half-cell correction removes the bias


def test_esdf_sign(world, obstacles):
    pts = np.random.default_rng(1).uniform([0.0, 0.0], [10.0, 8.0], (4000, 2))
    exact = obstacles.signed_distance(pts)
    grid = world.distance(pts)
    assert np.all(grid[exact < -RES] < 0)
    assert np.all(grid[exact > RES] > 0)
    assert (exact < -RES).sum() > 100


def test_gradient_points_away_from_obstacle(world):
    # Around the square [1, 3] x [1, 2.5]: left, right, below, above, and off a corner.
    pts = np.array([[0.6, 1.7], [3.5, 1.7], [2.0, 0.6], [2.0, 3.0], [3.4, 2.9]])
    away = pts - np.clip(pts, [1.0, 1.0], [3.0, 2.5])
    away /= np.linalg.norm(away, axis=1, keepdims=True)
    _, grad = world.distance_and_gradient(pts)
    np.testing.assert_allclose(np.linalg.norm(grad, axis=1), 1.0, atol=0.05)
    assert np.all(np.sum(grad * away, axis=1) > 0.98)


def test_walls_count_as_obstacles(obstacles):
    walled = World.from_obstacles(BOUNDS, obstacles, RES, walls=True)
    pts = np.array([[0.3, 4.0], [9.8, 4.0], [8.5, 0.1], [8.5, 7.75]])
    np.testing.assert_allclose(walled.distance(pts), [0.3, 0.2, 0.1, 0.25], atol=1e-9)
    inner = np.array([[4.0, 4.0]])
    assert walled.distance(inner) == pytest.approx(
        World.from_obstacles(BOUNDS, obstacles, RES, walls=False).distance(inner)
    )


def test_outside_points_clamp_to_border(world):
    inside = np.array([[0.025, 4.0], [9.975, 7.975], [3.0, 0.025]])
    outside = np.array([[-5.0, 4.0], [30.0, 9.0], [3.0, -1.0]])
    np.testing.assert_allclose(world.distance(outside), world.distance(inside))
    t = torch.tensor(outside, requires_grad=True)
    np.testing.assert_allclose(world.distance_torch(t).detach().numpy(), world.distance(inside))


def test_torch_matches_numpy(world):
    pts = np.random.default_rng(2).uniform([-0.5, -0.5], [10.5, 8.5], (3, 50, 2))
    d_np, g_np = world.distance_and_gradient(pts)
    d_t, g_t = world.distance_and_gradient_torch(torch.tensor(pts))
    assert d_t.shape == (3, 50) and g_t.shape == (3, 50, 2)
    np.testing.assert_allclose(d_t.numpy(), d_np, atol=1e-12)
    np.testing.assert_allclose(g_t.numpy(), g_np, atol=1e-12)
    d32 = world.distance_torch(torch.tensor(pts, dtype=torch.float32))
    assert d32.dtype == torch.float32
    np.testing.assert_allclose(d32.numpy(), d_np, atol=1e-4)


def test_torch_lookup_is_differentiable(world):
    # Off cell boundaries so the bilinear pieces are smooth where gradcheck probes.
    pts = torch.tensor([[0.61, 1.73], [3.52, 1.68], [2.03, 0.61], [5.02, 3.91]])
    pts = pts.double().requires_grad_(True)
    assert torch.autograd.gradcheck(world.distance_torch, (pts,), eps=1e-6, atol=1e-6)
    assert torch.autograd.gradcheck(
        lambda p: world.distance_and_gradient_torch(p)[1], (pts,), eps=1e-6, atol=1e-5
    )
    # The autograd slope of the ESDF agrees with its stored gradient field within a cell.
    (auto,) = torch.autograd.grad(world.distance_torch(pts).sum(), pts)
    _, field = world.distance_and_gradient_torch(pts.detach())
    np.testing.assert_allclose(auto.numpy(), field.numpy(), atol=0.1)


def test_written_out_slopes_match_autograd(world):
    pts = torch.tensor(np.random.default_rng(5).uniform([0.1, 0.1], [9.9, 7.9], (200, 2)))
    pts = torch.cat([pts, torch.tensor([[-3.0, 4.0], [5.0, 30.0]])]).requires_grad_(True)
    values, along_x, along_y = world.field_and_slopes_torch(pts)
    dist, grad = world.distance_and_gradient_torch(pts)
    torch.testing.assert_close(values, torch.cat([dist[None], grad.T]))
    slopes = torch.stack([along_x, along_y], -1)  # (3, P, 2)
    for channel, value in enumerate(values):
        (auto,) = torch.autograd.grad(value.sum(), pts, retain_graph=True)
        torch.testing.assert_close(slopes[channel].detach(), auto, rtol=1e-9, atol=1e-9)
    assert torch.equal(along_x[:, -2], torch.zeros(3, dtype=pts.dtype))  # clamped in x
    assert torch.equal(along_y[:, -1], torch.zeros(3, dtype=pts.dtype))  # clamped in y


def test_occupancy_grid_layout():
    # One cell occupied: centre (0.75, 0.15) is row 1 (y), column 7 (x).
    w = World.from_obstacles((0.0, 1.0, 0.0, 0.5), Obstacles([_rect(0.72, 0.12, 0.78, 0.18)]), 0.1)
    grid = w.to_occupancy_grid()
    assert (grid.width, grid.height, grid.resolution) == (10, 5, 0.1)
    assert (grid.origin_x, grid.origin_y, grid.origin_yaw) == (0.0, 0.0, 0.0)
    assert grid.data.dtype == np.int8 and grid.data.shape == (50,)
    assert np.flatnonzero(grid.data).tolist() == [1 * 10 + 7]
    assert grid.data[17] == 100


def test_occupancy_grid_round_trip(world):
    grid = world.to_occupancy_grid()
    back = World.from_occupancy_grid(grid, walls=False)
    assert back.obstacles is None
    assert back.bounds == world.bounds
    np.testing.assert_array_equal(back.occupancy, world.occupancy)
    np.testing.assert_allclose(back.esdf, world.esdf)


def test_occupancy_grid_unknown_is_occupied_and_yaw_rejected():
    data = np.array([0, -1, 100, 49, 50, 0], dtype=np.int8)
    w = World.from_occupancy_grid(OccupancyGrid(0.5, 3, 2, data, origin_x=-1.0, origin_y=2.0))
    assert w.occupancy.tolist() == [[False, True, True], [False, True, False]]
    assert w.bounds == (-1.0, 0.5, 2.0, 3.0)
    with pytest.raises(ValueError, match="yaw"):
        World.from_occupancy_grid(OccupancyGrid(0.5, 3, 2, data, origin_yaw=0.1))


def test_from_scenario_and_auto_resolution(obstacles):
    scenario = SimpleNamespace(
        workspace=SimpleNamespace(x_min=0.0, x_max=10.0, y_min=0.0, y_max=8.0), obstacles=obstacles
    )
    w = World.from_scenario(scenario)
    assert w.resolution == 0.05 and w.walls
    assert auto_resolution((0.0, 200.0, 0.0, 160.0)) == pytest.approx(0.1)
    assert auto_resolution((0.0, 200.0, 0.0, 160.0), max_cells=1_000_000) == pytest.approx(0.2)
    assert World.from_scenario(scenario, resolution=0.2, walls=False).shape == (40, 50)
    overhang = World.from_scenario(scenario, resolution=0.3)  # 10 / 0.3 = 33.3 columns
    assert overhang.shape == (27, 34)
    # The last column's centre (10.05) lies past x_max: the wall distance there is negative.
    edge = overhang.distance(np.array([[9.95, 4.0], [10.04, 4.0]]))
    np.testing.assert_allclose(edge, [0.05, -0.04])


def test_empty_world():
    w = World.from_obstacles(BOUNDS, Obstacles([]), 0.5, walls=False)
    assert np.all(w.distance(np.array([[1.0, 1.0], [9.0, 7.0]])) > 12.0)  # beyond any point
    assert np.all(w.gradient == 0.0)
    walled = World.from_obstacles(BOUNDS, Obstacles([]), 0.5)
    assert walled.distance(np.array([[1.25, 4.25]]))[0] == pytest.approx(1.25)
