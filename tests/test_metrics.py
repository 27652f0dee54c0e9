"""Metrics: exact clearances, distinct collision counts, distinct-goal success, geodesic bound."""

import itertools
import json
import math

import numpy as np
import pytest
from scipy.sparse.csgraph import csgraph_from_dense, dijkstra

from swarmdiff_planner.geometry import Obstacles
from swarmdiff_planner.metrics import (
    METRIC_KEYS,
    compute_metrics,
    geodesic_distances,
    lower_bound_path_length,
    obstacle_clearance,
    path_lengths,
    robot_separation,
    success_rate,
    walled,
)


def _rect(x0, y0, x1, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def _line(a, b, steps):
    s = np.linspace(0.0, 1.0, steps)[:, None]
    return np.asarray(a) * (1 - s) + np.asarray(b) * s


@pytest.fixture(scope="module")
def clutter():
    """Convex, non-convex (an L, clockwise), overlapping and touching polygons."""
    rng = np.random.default_rng(4)
    polys = []
    for _ in range(8):
        c = rng.uniform([2.0, 2.0], [18.0, 13.0])
        ang = np.sort(rng.uniform(0, 2 * np.pi, rng.integers(3, 7)))
        polys.append(c + rng.uniform(0.5, 1.5) * np.c_[np.cos(ang), np.sin(ang)])
    polys.append(np.array([[9.0, 5.0], [9.0, 9.0], [12.0, 9.0], [12.0, 8.0], [10.0, 8.0], [10, 5]]))
    polys.append(_rect(4.0, 10.0, 7.0, 11.0))
    polys.append(_rect(6.0, 9.5, 6.5, 12.5))
    polys += [_rect(14.0, 0.5, 15.0, 1.5), _rect(15.0, 1.5, 16.0, 2.5)]  # touching corners
    return Obstacles(polys)


def _brute_geodesic(starts, goals, obstacles):
    """Full visibility graph on every vertex and point via `segments_blocked`, no pruning."""
    nodes = np.concatenate([starts, goals, obstacles.all_vertices()])
    i, j = np.triu_indices(len(nodes), 1)
    free = ~obstacles.segments_blocked(nodes[i], nodes[j])
    weights = np.full((len(nodes), len(nodes)), np.inf)
    weights[i[free], j[free]] = np.linalg.norm(nodes[i[free]] - nodes[j[free]], axis=1)
    dist = dijkstra(csgraph_from_dense(weights, null_value=np.inf), directed=False)
    n = len(starts)
    return dist[:n, n : n + len(goals)]


def test_metric_keys_follow_design():
    assert METRIC_KEYS[:4] == ("method", "scenario", "robots", "seed")
    assert METRIC_KEYS[-1] == "sim_wall_s" and len(METRIC_KEYS) == len(set(METRIC_KEYS)) == 20


def test_path_lengths_and_nan():
    traj = np.stack([_line([0, 0], [3, 4], 11), _line([1, 1], [1, 1], 11)])
    np.testing.assert_allclose(path_lengths(traj), [5.0, 0.0])
    traj[1, 3, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        path_lengths(traj)


def test_path_deadband_ignores_measurement_noise_not_motion():
    # 60 s at 10 Hz with 3 mm mocap noise: a car standing, one driving 20 m at 0.5 m/s
    # for 40 s and standing 20 s, and one creeping 0.5 m at 1 cm a sample, then back.
    rng = np.random.default_rng(0)
    standing = np.zeros((601, 2))
    driving = np.vstack([_line([0, 0], [20, 0], 401), np.full((200, 2), [20.0, 0.0])])
    creep = np.vstack([_line([0, 0], [0.5, 0], 51), _line([0.5, 0], [0, 0], 51)[1:],
                       np.zeros((500, 2))])
    true = np.stack([standing, driving, creep])
    measured = true + rng.normal(0.0, 0.003, true.shape)
    raw = path_lengths(measured)
    assert raw[0] > 2.5  # the noise alone: about 5 mm a sample
    assert raw[1] > 20.8
    filtered = path_lengths(measured, deadband=0.02)
    assert filtered[0] < 0.05
    assert filtered[1] == pytest.approx(20.0, abs=0.1)  # noise across the motion: +0.07 m
    assert filtered[2] == pytest.approx(1.0, abs=0.05)
    np.testing.assert_allclose(path_lengths(true, deadband=0.02)[:2], [0.0, 20.0], atol=0.05)


def test_obstacle_clearance_is_exact(clutter):
    rng = np.random.default_rng(5)
    starts = rng.uniform([0.0, 0.0], [20.0, 15.0], (30, 2))
    traj = starts[:, None] + np.cumsum(rng.normal(0.0, 0.05, (30, 400, 2)), axis=1)
    exact = clutter.signed_distance(traj.reshape(-1, 2)).reshape(30, 400)
    for radius in (0.05, 0.3, 1.0):
        best, collided = obstacle_clearance(traj, clutter, radius)
        assert best == exact.min()
        np.testing.assert_array_equal(collided, exact.min(axis=1) < radius)
    assert obstacle_clearance(traj[:, :1], clutter, 0.3)[0] == exact[:, 0].min()
    # Collision-free robots only: the minimum must still be exact.
    safe = traj[exact.min(axis=1) > 0.3]
    assert obstacle_clearance(safe, clutter, 0.2)[0] == exact[exact.min(axis=1) > 0.3].min()


def test_obstacle_collisions_count_distinct_robots():
    obs = Obstacles([_rect(0.0, 0.0, 1.0, 1.0)])
    through = _line([-0.49, 0.5], [2.48, 0.5], 100)  # enters once; step 33 at the centre
    there, back = _line([-0.5, 0.5], [-0.1, 0.5], 50), _line([-0.1, 0.5], [-0.5, 0.5], 50)
    twice = np.concatenate([there, back, there, back])[::2]  # 0.1 m from the left edge, twice
    graze = _line([-1.0, 1.1], [2.0, 1.1], 100)  # 0.1 m from the top edge
    clear = _line([-1.0, 1.25], [2.0, 1.25], 100)  # exactly 0.25 m from it
    best, collided = obstacle_clearance(np.stack([through, twice, graze, clear]), obs, 0.2)
    assert collided.tolist() == [True, True, True, False]
    assert best == pytest.approx(-0.5)
    best, collided = obstacle_clearance(np.stack([graze, clear]), obs, 0.25)
    assert collided.tolist() == [True, False] and best == pytest.approx(0.1)
    assert obstacle_clearance(np.stack([clear]), Obstacles([]), 0.2)[0] == math.inf


def test_robot_collisions_count_distinct_pairs():
    steps = 20
    traj = np.zeros((4, steps, 2))
    traj[:, :, 0] = [[0.0], [10.0], [20.0], [30.0]]
    traj[1, 3] = [0.3, 0.0]  # pair (0, 1) closer than 0.4 at steps 3 and 7
    traj[1, 7] = [0.1, 0.0]
    traj[3, 12] = [20.0, 0.35]  # pair (2, 3) once
    traj[3, 5] = traj[2, 6] = [50.0, 50.0]  # same place at different steps: no collision
    best, pairs = robot_separation(traj, 0.2)
    assert pairs.tolist() == [[0, 1], [2, 3]]
    assert best == pytest.approx(0.1)
    best, pairs = robot_separation(traj[[0, 2]], 0.2)  # no pair ever close
    assert len(pairs) == 0 and best == pytest.approx(20.0)
    assert robot_separation(traj[:1], 0.2)[0] == math.inf


def test_robot_separation_matches_brute_force():
    traj = np.random.default_rng(6).uniform(0.0, 5.0, (12, 30, 2))
    gaps = np.linalg.norm(traj[:, None] - traj[None], axis=3)  # (N, N, T)
    i, j = np.triu_indices(12, 1)
    best, pairs = robot_separation(traj, 0.3)
    assert best == pytest.approx(gaps[i, j].min())
    close = (gaps[i, j] < 0.6).any(axis=1)
    assert pairs.tolist() == np.c_[i[close], j[close]].tolist()


def test_success_needs_distinct_goals():
    goals = np.array([[0.0, 0.0], [5.0, 0.0]])
    assert success_rate(np.array([[0.05, 0.0], [0.0, 0.05]]), goals, 0.2) == 0.5
    assert success_rate(np.array([[5.0, 0.1], [0.1, 0.0]]), goals, 0.2) == 1.0
    # Min total distance would pair A with the far goal; counting successes must not.
    final = np.array([[0.0, 0.0], [2.5, 0.0]])
    assert success_rate(final, np.array([[0.9, 0.0], [-5.0, 0.0]]), 1.0) == 0.5


def test_geodesic_around_a_square():
    obs = Obstacles([_rect(-1.0, -1.0, 1.0, 1.0)])
    d = geodesic_distances(np.array([[-3.0, 0.0], [-3.0, 2.0]]), np.array([[3.0, 0.0]]), obs)
    # Over the top corners; from (-3, 2) the corner (-1, 1) is passed by, (1, 1) seen directly.
    expected = [2.0 + 2.0 * math.sqrt(5.0), math.sqrt(17.0) + math.sqrt(5.0)]
    np.testing.assert_allclose(d[:, 0], expected)


def test_geodesic_matches_unpruned_graph(clutter):
    rng = np.random.default_rng(8)
    pts = rng.uniform([0.0, 0.0], [20.0, 15.0], (80, 2))
    pts = pts[clutter.signed_distance(pts) > 0.01][:24]
    starts, goals = pts[:12], pts[12:]
    np.testing.assert_allclose(
        geodesic_distances(starts, goals, clutter), _brute_geodesic(starts, goals, clutter)
    )


def test_lower_bound_without_obstacles_is_optimal_assignment():
    rng = np.random.default_rng(9)
    starts, goals = rng.uniform(0, 10, (5, 2)), rng.uniform(0, 10, (5, 2))
    brute = min(
        np.linalg.norm(starts - goals[list(p)], axis=1).mean()
        for p in itertools.permutations(range(5))
    )
    assert lower_bound_path_length(starts, goals, Obstacles([])) == pytest.approx(brute)


def test_lower_bound_grows_with_a_wall():
    starts = np.c_[np.zeros(5), np.linspace(0.0, 4.0, 5)]
    goals = starts + [10.0, 0.0]
    assert lower_bound_path_length(starts, goals, Obstacles([])) == pytest.approx(10.0)
    wall = Obstacles([_rect(4.9, -1.0, 5.1, 5.0)])
    with_wall = lower_bound_path_length(starts, goals, wall)
    assert with_wall > 10.5
    brute = _brute_geodesic(starts, goals, wall)
    assert with_wall == pytest.approx(np.diag(brute).mean())  # straight across is optimal


def test_lower_bound_rejects_unreachable():
    obs = Obstacles([_rect(0.0, 0.0, 1.0, 1.0)])
    with pytest.raises(ValueError, match="inside an obstacle"):
        lower_bound_path_length(np.array([[0.5, 0.5]]), np.array([[3.0, 3.0]]), obs)


def test_compute_metrics(clutter):
    starts = np.array([[0.2, 0.5], [19.8, 0.5]])  # clear of the clutter (x in [0.5, 19.5])
    goals = np.array([[0.2, 14.5], [19.8, 14.5]])
    traj = np.stack([_line(starts[0], goals[0], 50), _line(starts[1], goals[1], 50)])
    traj[1, -1] += [0.0, 0.3]  # misses its goal: tolerance max(0.2, 0.1)
    out = compute_metrics(traj, 0.2, clutter, starts, goals)
    assert set(out) <= set(METRIC_KEYS)
    assert out["robots"] == 2 and out["success_rate"] == 0.5
    assert out["mean_path_length_m"] == pytest.approx(14.15)
    assert out["lower_bound_path_length_m"] == pytest.approx(14.0)
    assert out["robot_robot_collisions"] == 0 and out["min_robot_distance_m"] == pytest.approx(19.6)
    json.dumps(out)
    alone = compute_metrics(traj[:1], 0.2, Obstacles([]), starts[:1], goals)
    assert alone["min_robot_distance_m"] is None and alone["min_obstacle_distance_m"] is None


def test_lower_bound_stays_inside_the_workspace():
    # A wall from the left edge to x = 8 in a 10 x 10 room: around its free end, not outside.
    wall = Obstacles([_rect(0.0, 4.5, 8.0, 5.5)])
    starts, goals = np.array([[1.0, 1.0]]), np.array([[1.0, 9.0]])
    inside = lower_bound_path_length(starts, goals, walled(wall, (0.0, 10.0, 0.0, 10.0)))
    expected = 2 * np.hypot(7.0, 3.5) + 1.0
    assert inside == pytest.approx(expected)
    assert lower_bound_path_length(starts, goals, wall) < inside
