"""SwarmPRM paths are CVaR-safe against the exact geometry and go around walls."""

import numpy as np
import pytest

from swarmdiff_planner.gaussian import cvar_factor, state_to_cov, w2_states
from swarmdiff_planner.geometry import Obstacles
from swarmdiff_planner.swarmprm import Roadmap, RoadmapConfig, resample_w2
from swarmdiff_planner.world import World

BOUNDS = (0.0, 40.0, 0.0, 30.0)
# A wall across the middle with one gap near the top (y in [24, 28]).
WALL = [np.array([[19.0, 0.0], [21.0, 0.0], [21.0, 24.0], [19.0, 24.0]]),
        np.array([[19.0, 28.0], [21.0, 28.0], [21.0, 30.0], [19.0, 30.0]])]
RADIUS = 0.2
ALPHA = 0.1


@pytest.fixture(scope="module")
def roadmap() -> Roadmap:
    world = World.from_obstacles(BOUNDS, Obstacles(WALL), resolution=0.05)
    cfg = RoadmapConfig.for_workspace(40.0, 30.0, RADIUS, n_nodes=1500, alpha=ALPHA, seed=3)
    return Roadmap(world, BOUNDS, cfg)


def exact_margin(states: np.ndarray, obstacles: Obstacles, bounds=BOUNDS,
                 radius: float = RADIUS) -> np.ndarray:
    """CVaR margin from exact polygon and wall distances; normal by central differences."""
    def sdf(p):
        walls = np.minimum.reduce([p[:, 0] - bounds[0], bounds[1] - p[:, 0],
                                   p[:, 1] - bounds[2], bounds[3] - p[:, 1]])
        return np.minimum(obstacles.signed_distance(p), walls)

    mu = states[:, :2]
    h = 1e-4
    grad = np.column_stack([
        (sdf(mu + [h, 0]) - sdf(mu - [h, 0])) / (2 * h),
        (sdf(mu + [0, h]) - sdf(mu - [0, h])) / (2 * h),
    ])
    n = grad / np.linalg.norm(grad, axis=1, keepdims=True)
    _, cov = state_to_cov(states)
    std = np.sqrt(np.einsum("mi,mij,mj->m", n, cov, n))
    return sdf(mu) - std * cvar_factor(ALPHA) - radius


def test_nodes_are_safe_and_connected(roadmap):
    assert len(roadmap.states) == 1500
    assert np.all(roadmap.margin(roadmap.states) >= 0)
    assert roadmap.n_edges > 3 * len(roadmap.states)
    assert np.all(np.abs(roadmap.states[:, 4]) < 0.9)


def test_paths_are_exactly_safe_and_go_through_the_gap(roadmap):
    starts = np.array([[5.0, 5.0, 0.8, 0.8, 0.0], [5.0, 20.0, 1.0, 0.6, 0.3]])
    goals = np.array([[35.0, 5.0, 0.8, 0.8, 0.0], [35.0, 15.0, 0.6, 0.6, 0.0]])
    trajs, lengths = roadmap.query(starts, goals)
    assert trajs.shape == (2, 2, 256, 5)
    assert np.all(np.isfinite(lengths))
    flat = trajs.reshape(-1, 5)
    assert exact_margin(flat, Obstacles(WALL)).min() >= 0.0
    for a in range(2):
        for b in range(2):
            path = trajs[a, b]
            np.testing.assert_allclose(path[0], starts[a])
            np.testing.assert_allclose(path[-1], goals[b])
            crossing = path[np.argmin(np.abs(path[:, 0] - 20.0)), :2]
            assert 24.0 < crossing[1] < 28.0  # through the gap, not the wall
    # Shortcutting keeps the path close to the geodesic of the means: via the gap corner.
    geodesic = np.hypot(21 - 5, 24 - 5) + 2 + np.hypot(35 - 21, 24 - 5)
    mean_len = np.linalg.norm(np.diff(trajs[0, 0, :, :2], axis=0), axis=1).sum()
    assert geodesic <= mean_len <= 1.1 * geodesic


def test_unsafe_endpoint_gets_no_path(roadmap):
    inside_wall = np.array([[20.0, 10.0, 0.5, 0.5, 0.0]])
    trajs, lengths = roadmap.query(inside_wall, np.array([[35.0, 5.0, 0.8, 0.8, 0.0]]))
    assert np.isinf(lengths[0, 0]) and np.all(np.isnan(trajs))


def test_resample_even_in_w2():
    path = np.array([[0.0, 0.0, 1.0, 1.0, 0.0], [10.0, 0.0, 1.0, 1.0, 0.0],
                     [10.0, 5.0, 2.0, 1.0, 0.0]])
    states, length = resample_w2(path, 256)
    assert states.shape == (256, 5)
    steps = w2_states(states[:-1], states[1:])
    assert length == pytest.approx(10.0 + np.hypot(5.0, 1.0))
    # Even steps, except the one that cuts the corner between the two segments.
    assert np.ptp(np.sort(steps)[1:]) < 1e-6
    assert steps.min() > 0.8 * steps.mean()


def test_paths_through_narrow_passages_are_exactly_safe():
    """env2's 2-5 m passages put paths on ESDF ridges, where grid normals are unreliable."""
    from swarmdiff_planner.scenario import load_scenario
    from swarmdiff_planner.world import auto_resolution

    s = load_scenario("params/scenarios/env2_n20.yaml")
    ws = s.workspace
    bounds = (ws.x_min, ws.x_max, ws.y_min, ws.y_max)
    world = World.from_scenario(s, auto_resolution(bounds, max_cells=1_000_000))
    rm = Roadmap(world, bounds, RoadmapConfig.for_workspace(ws.width, ws.height, s.radius,
                                                            alpha=ALPHA))
    starts = np.array([[10.0, 30.0, 1.0, 1.0, 0.0], [10.0, 130.0, 2.0, 1.0, 0.3]])
    goals = np.array([[190.0, 60.0, 1.0, 1.5, 0.0], [190.0, 120.0, 1.0, 1.0, 0.0]])
    trajs, lengths = rm.query(starts, goals)
    assert np.all(np.isfinite(lengths))
    assert exact_margin(trajs.reshape(-1, 5), s.obstacles, bounds, s.radius).min() >= 0.0
