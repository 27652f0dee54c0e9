"""Density control: one reference trajectory per robot from a GMM trajectory.

1. Split: each Gaussian trajectory p gets round(w_p N) robots (largest remainder); robots
   are assigned to trajectories by minimum total squared distance to where each
   trajectory heads (its mean a few steps in), so a start component splitting into
   several trajectories sends each robot down the side it is on.
2. Follow: the robots on trajectory p have empirical moments (mu_e, S_e). A robot at x0
   follows x_k = m_k + A_k (x0 - mu_e), with A_k the Gaussian OT map from S_e to
   Sigma_k: robots keep their relative place while their own mean and covariance are
   exactly (m_k, Sigma_k). Over a short take-off the map and the offset mu_e - m_0 are
   blended in along the W2 geodesic, so step 0 is where the robots stand.
3. Land: final positions are assigned to the distinct goal points (minimum total squared
   distance); the offset to the assigned goal is blended in over the last steps. That is
   also where components merge.
4. Time: the shared time axis is stretched so no robot's reference exceeds `max_speed`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from swarmdiff_planner.gaussian import ot_map, state_to_cov
from swarmdiff_planner.gmm_trajectory import GmmTrajectory


@dataclass(frozen=True)
class DensityConfig:
    """Density-control parameters."""

    heading_step: int = 16        # state index whose mean decides which trajectory a robot takes
    takeoff_fraction: float = 0.1  # share of the horizon over which robots join their Gaussian
    landing_fraction: float = 0.2  # share of the horizon over which the goal offset is blended in
    max_speed: float = 1.0        # m/s; the reference never asks for more
    speed_margin: float = 0.8     # plan at this fraction of max_speed, leaving headroom for MPC


@dataclass
class References:
    """Per-robot references. positions (N, H, 2) metres, times (H,) seconds (H = 256 from
    density control; the orca baseline samples its own paths every 0.1 s), trajectory (N,)
    index of the Gaussian trajectory each robot follows, goal_index (N,)."""

    positions: np.ndarray
    times: np.ndarray
    trajectory: np.ndarray
    goal_index: np.ndarray


# m^2 added to a group's empirical covariance: keeps the OT map finite for 1 or 2 robots.
_COV_FLOOR = 1e-4


def _smoothstep(x: np.ndarray) -> np.ndarray:
    """0 below 0, 1 above 1, C1-smooth in between: no velocity jump at either end."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def split_counts(weights: np.ndarray, n: int) -> np.ndarray:
    """Integer robot counts (P,) summing to n, proportional to weights (largest remainder)."""
    raw = np.asarray(weights, dtype=np.float64) / np.sum(weights) * n
    counts = np.floor(raw).astype(int)
    counts[np.argsort(-(raw - counts), kind="stable")[: n - counts.sum()]] += 1
    return counts


def density_control(gmm_traj: GmmTrajectory, positions: np.ndarray, goals: np.ndarray,
                    config: DensityConfig = DensityConfig()) -> References:
    """References for robots at positions (N, 2) towards distinct goal points (N, 2)."""
    positions = np.asarray(positions, dtype=np.float64)
    goals = np.asarray(goals, dtype=np.float64)
    n = len(positions)
    if goals.shape != positions.shape:
        raise ValueError(
            f"need one goal per robot: positions {positions.shape}, goals {goals.shape}"
        )
    states = gmm_traj.states
    horizon = states.shape[1]
    means, covs = state_to_cov(states)  # (P, H, 2), (P, H, 2, 2)

    # 1. Split by weight, assign by heading.
    slot = np.repeat(np.arange(gmm_traj.pairs), split_counts(gmm_traj.weights, n))
    ahead = means[slot, min(config.heading_step, horizon - 1)]
    rows, cols = linear_sum_assignment(((positions[:, None] - ahead[None]) ** 2).sum(-1))
    traj = slot[cols[np.argsort(rows)]]

    # 2. Follow the OT map from each group's empirical Gaussian, blended in at take-off.
    p_count = gmm_traj.pairs
    size = np.bincount(traj, minlength=p_count).astype(np.float64)
    mu_e = np.zeros((p_count, 2))
    np.add.at(mu_e, traj, positions)
    mu_e /= np.maximum(size, 1)[:, None]
    rel = positions - mu_e[traj]
    s_e = np.zeros((p_count, 2, 2))
    np.add.at(s_e, traj, rel[:, :, None] * rel[:, None, :])
    s_e = s_e / np.maximum(size, 1)[:, None, None] + _COV_FLOOR * np.eye(2)
    a = ot_map(np.broadcast_to(s_e[:, None], covs.shape), covs)  # (P, H, 2, 2)
    u = _smoothstep(np.arange(horizon) / max(config.takeoff_fraction * horizon, 1.0))
    a = (1 - u)[None, :, None, None] * np.eye(2) + u[None, :, None, None] * a
    offset = (1 - u)[None, :, None] * (mu_e - means[:, 0])[:, None, :]  # (P, H, 2)
    ref = (means + offset)[traj] + np.einsum("nhij,nj->nhi", a[traj], rel)

    # 3. Land on distinct goals.
    rows, cols = linear_sum_assignment(((ref[:, -1, None] - goals[None]) ** 2).sum(-1))
    goal_index = cols[np.argsort(rows)]
    land = max(int(round(config.landing_fraction * horizon)), 1)
    ramp = _smoothstep((np.arange(horizon) - (horizon - 1 - land)) / land)
    ref += ramp[None, :, None] * (goals[goal_index] - ref[:, -1])[:, None, :]

    # 4. Time axis: keep the same shape, stretch until every step is within the speed limit.
    times = np.asarray(gmm_traj.times, dtype=np.float64)
    dt = np.diff(times)
    step = np.linalg.norm(np.diff(ref, axis=1), axis=-1).max(axis=0)  # (H-1,) worst robot
    need = step / (config.max_speed * config.speed_margin)
    dt = np.maximum(dt, need)
    times = np.concatenate([[0.0], np.cumsum(dt)])
    return References(positions=ref, times=times, trajectory=traj, goal_index=goal_index)
