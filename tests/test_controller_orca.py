"""ORCA half-planes and the 2-D linear program, closed loop with holonomic agents."""

from __future__ import annotations

import numpy as np

from swarmdiff_controller.halfplanes import HalfPlanes
from swarmdiff_controller.orca import (
    OrcaConfig,
    orca_halfplanes,
    orca_velocity,
    relax_to_feasible,
)

CONFIG = OrcaConfig(radius=0.25, time_horizon=2.0, time_step=0.1, max_speed=1.0)


def _min_distance_over_horizon(rel_pos: np.ndarray, rel_vel: np.ndarray, tau: float) -> float:
    """Smallest |rel_pos + t rel_vel| for t in [0, tau]."""
    vv = rel_vel @ rel_vel
    t = 0.0 if vv == 0.0 else float(np.clip(-(rel_pos @ rel_vel) / vv, 0.0, tau))
    return float(np.linalg.norm(rel_pos + t * rel_vel))


def test_reciprocal_halfplanes_keep_pairs_apart() -> None:
    """The ORCA guarantee: any velocities inside both robots' half-planes are collision-free
    for the time horizon."""
    rng = np.random.default_rng(0)
    r2 = 2 * CONFIG.radius
    checked = 0
    for _ in range(300):
        pa, pb = rng.uniform(-3, 3, (2, 2))
        if np.linalg.norm(pa - pb) <= r2:
            continue
        va, vb = rng.uniform(-1, 1, (2, 2))
        ha = orca_halfplanes(pa, va, pb[None], vb[None], CONFIG)
        hb = orca_halfplanes(pb, vb, pa[None], va[None], CONFIG)
        cand = rng.uniform(-2, 2, (200, 2))
        ok_a = cand[ha.contains(cand)][:10]
        ok_b = cand[hb.contains(cand)][:10]
        for a in ok_a:
            for b in ok_b:
                d = _min_distance_over_horizon(pb - pa, b - a, CONFIG.time_horizon)
                assert d >= r2 - 1e-6
                checked += 1
    assert checked > 1000


def test_batched_pairs_match_single_calls() -> None:
    rng = np.random.default_rng(1)
    p, v = rng.normal(size=(6, 2)) * 2, rng.normal(size=(6, 2))
    batched = orca_halfplanes(p[:3], v[:3], p[3:], v[3:], CONFIG)
    for k in range(3):
        single = orca_halfplanes(p[k], v[k], p[3 + k][None], v[3 + k][None], CONFIG)
        np.testing.assert_allclose(batched.normals[k], single.normals[0])
        np.testing.assert_allclose(batched.offsets[k], single.offsets[0])
    np.testing.assert_allclose(np.linalg.norm(batched.normals, axis=1), 1.0)


def test_orca_velocity_matches_brute_force() -> None:
    rng = np.random.default_rng(2)
    grid = np.stack(np.meshgrid(*2 * [np.linspace(-1, 1, 201)]), -1).reshape(-1, 2)
    grid = grid[np.linalg.norm(grid, axis=1) <= 1.0]
    for _ in range(60):
        k = int(rng.integers(1, 6))
        n = rng.normal(size=(k, 2))
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        planes = HalfPlanes(n, rng.uniform(-0.3, 1.0, k))
        preferred = rng.normal(size=2)
        v = orca_velocity(planes, preferred, 1.0)
        assert np.linalg.norm(v) <= 1.0 + 1e-9
        feasible = grid[planes.contains(grid)]
        if len(feasible):
            assert planes.contains(v[None], 1e-9)[0]
            best = np.min(np.linalg.norm(feasible - preferred, axis=1))
            assert np.linalg.norm(v - preferred) <= best + 1e-9
        else:
            # No feasible velocity: the least-violating one (grid spacing 0.01).
            assert planes.violation(v[None])[0] <= planes.violation(grid).min() + 1e-9


def test_relax_to_feasible_loosens_only_infeasible_sets() -> None:
    candidates = np.column_stack([np.linspace(-0.5, 0.5, 11), np.zeros(11)])
    feasible = HalfPlanes(np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([0.2, 0.3]))
    assert relax_to_feasible(feasible, candidates) is feasible
    # v_x <= -0.8 and v_x >= 0.6 conflict: least largest violation 0.7, at v_x = -0.1.
    conflicting = HalfPlanes(np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([-0.8, -0.6]))
    relaxed = relax_to_feasible(conflicting, candidates)
    np.testing.assert_allclose(relaxed.offsets, [-0.1, 0.1], atol=1e-9)
    assert relaxed.contains(np.array([[-0.1, 0.0]]), 1e-9)[0]


def test_head_on_holonomic_agents_pass() -> None:
    """Four agents crossing at one point never come closer than 2 r; a head-on pair
    swaps places."""
    dt = CONFIG.time_step
    pos = np.array([[-4.0, 0.0], [4.0, 0.0], [0.0, -4.0], [0.0, 4.0]])
    goal = -pos
    vel = np.zeros_like(pos)
    d_min = np.inf
    for _ in range(250):
        new = np.empty_like(vel)
        for i in range(len(pos)):
            j = np.arange(len(pos)) != i
            planes = orca_halfplanes(pos[i], vel[i], pos[j], vel[j], CONFIG)
            to_goal = goal[i] - pos[i]
            dist = np.linalg.norm(to_goal)
            preferred = to_goal / max(dist, 1e-9) * min(CONFIG.max_speed, dist / dt)
            new[i] = orca_velocity(planes, preferred, CONFIG.max_speed)
        vel = new
        pos = pos + dt * vel
        d = np.linalg.norm(pos[:, None] - pos[None], axis=2) + 1e9 * np.eye(len(pos))
        d_min = min(d_min, d.min())
    assert d_min >= 2 * CONFIG.radius - 1e-6
    # Pure ORCA deadlocks in an exactly symmetric head-on encounter (a known property; the
    # MPC tests cover exact head-on), so this pair is 0.1 m off axis.
    pos, vel = np.array([[-4.0, 0.05], [4.0, -0.05]]), np.zeros((2, 2))
    goal = np.array([[4.0, 0.05], [-4.0, -0.05]])
    for _ in range(150):
        planes = [
            orca_halfplanes(pos[i], vel[i], pos[1 - i][None], vel[1 - i][None], CONFIG)
            for i in range(2)
        ]
        to_goal = goal - pos
        preferred = to_goal / np.maximum(np.linalg.norm(to_goal, axis=1, keepdims=True), dt)
        vel = np.array([orca_velocity(planes[i], preferred[i], 1.0) for i in range(2)])
        pos = pos + dt * vel
        assert np.linalg.norm(pos[0] - pos[1]) >= 2 * CONFIG.radius - 1e-6
    np.testing.assert_allclose(pos, goal, atol=0.05)
