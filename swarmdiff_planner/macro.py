"""Macroscopic planning: robot positions + map + goal points -> GMM trajectory.

The swarm's start and goal are EM fits of the robot and goal positions; one Gaussian
trajectory is planned per start/goal component pair by a pair planner (the SwarmPRM
expert here, the diffusion sampler in `diffusion_planner.py`); the transport LP sets the
pair weights. Pairs with zero weight are dropped.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from swarmdiff_planner.gaussian import cvar_factor, state_to_cov
from swarmdiff_planner.gmm import GMM, fit_gmm
from swarmdiff_planner.gmm_trajectory import HORIZON, GmmTrajectory
from swarmdiff_planner.swarmprm import Roadmap, RoadmapConfig, grid_margin, roadmap_clearance
from swarmdiff_planner.transport import transport_plan
from swarmdiff_planner.world import World

# Pairs whose LP weight is below this carry no robot and are not planned further.
MIN_PAIR_WEIGHT = 1e-6


class PlanningError(RuntimeError):
    """The macroscopic planner cannot produce a safe GMM trajectory."""


class PairPlanner(Protocol):
    """Plans a Gaussian trajectory for every (start, goal) component pair."""

    def plan_pairs(self, starts: np.ndarray, goals: np.ndarray,
                   min_scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """starts (Ka, 5), goals (Kb, 5) -> trajectories (Ka, Kb, 256, 5), costs (Ka, Kb).

        min_scale (Ka, Kb): the det(Sigma)^(1/4) in metres a pair's Gaussians should keep
        so its robots fit (a soft floor the planner may relax in tight spots)."""


@dataclass
class MacroResult:
    """A GMM trajectory with what it took to make it."""

    trajectory: GmmTrajectory
    start_gmm: GMM
    goal_gmm: GMM
    timings: dict[str, float] = field(default_factory=dict)


def peak_density(radius: float, spacing_margin: float = 0.1, fill: float = 0.25) -> float:
    """Robots per m^2 a Gaussian may hold at its mean: `fill` times hexagonal packing of
    discs of radius + spacing_margin / 2 (robots in motion need room to pass)."""
    r = radius + 0.5 * spacing_margin
    return fill / (2.0 * np.sqrt(3.0) * r * r)


def capacity_scale(start_weights: np.ndarray, goal_weights: np.ndarray, robots: int,
                   density: float) -> np.ndarray:
    """(Ka, Kb) det(Sigma)^(1/4) floor, metres, for each pair's largest possible load.

    A pair carries at most min(a_i, b_j) N robots; N(mu, Sigma) holding n robots peaks at
    n / (2 pi sqrt(det Sigma)) per m^2, which must stay below `density`.
    """
    load = np.minimum(start_weights[:, None], goal_weights[None, :]) * robots
    return np.sqrt(load / (2.0 * np.pi * density))


def shrink_to_safe(states: np.ndarray, margin_fn, steps: int = 30) -> np.ndarray:
    """Scale each state's covariance down (mean kept) until its CVaR margin is >= 0.

    states (K, 5); margin_fn(states) -> (K,). A swarm squeezed against a wall still gets
    a safe start or goal Gaussian; its robots are placed by density control anyway.
    Raises PlanningError if even a near-point Gaussian at the mean is unsafe.
    """
    out = states.copy()
    unsafe = np.flatnonzero(margin_fn(out) < 0)
    if not len(unsafe):
        return out
    lo, hi = np.zeros(len(unsafe)), np.ones(len(unsafe))
    for _ in range(steps):  # bisection on the sigma scale, the unsafe components at once
        mid = 0.5 * (lo + hi)
        trial = states[unsafe].copy()
        trial[:, 2:4] *= np.maximum(mid, 1e-3)[:, None]
        ok = margin_fn(trial) >= 0
        lo = np.where(ok, mid, lo)
        hi = np.where(ok, hi, mid)
    out[unsafe, 2:4] *= np.maximum(lo, 1e-3)[:, None]
    bad = unsafe[margin_fn(out[unsafe]) < 0]
    if len(bad):
        raise PlanningError(
            f"component(s) {bad.tolist()} at {np.round(states[bad, :2], 2).tolist()} m have no "
            "CVaR-safe Gaussian: the mean is too close to an obstacle"
        )
    return out


def assemble(start_gmm: GMM, goal_gmm: GMM, trajs: np.ndarray, costs: np.ndarray,
             speed: float, fallback: np.ndarray | None = None) -> GmmTrajectory:
    """LP weights over the planned pairs, then the used pairs as one GmmTrajectory.

    trajs (Ka, Kb, 256, 5), costs (Ka, Kb) (inf where a pair failed). The time axis is
    set so the longest used mean path is driven at `speed` m/s.
    """
    plan = transport_plan(start_gmm.weights, goal_gmm.weights, costs)
    ia, ib = np.nonzero(plan > MIN_PAIR_WEIGHT)
    states = trajs[ia, ib]
    weights = plan[ia, ib] / plan[ia, ib].sum()
    lengths = np.linalg.norm(np.diff(states[:, :, :2], axis=1), axis=-1).sum(-1)
    duration = max(float(lengths.max()) / speed, 1e-3)
    reasons = list(fallback[ia, ib]) if fallback is not None else []
    return GmmTrajectory(states=states, weights=weights, start_index=ia, goal_index=ib,
                         times=np.linspace(0.0, duration, HORIZON), fallback=reasons)


class SwarmPrmPlanner:
    """The SwarmPRM expert as a pair planner: one roadmap per map, built on first use."""

    def __init__(self, world: World, radius: float, config: RoadmapConfig | None = None) -> None:
        x0, x1, y0, y1 = world.bounds
        self.world = world
        self.config = config or RoadmapConfig.for_workspace(x1 - x0, y1 - y0, radius)
        self._roadmap: Roadmap | None = None

    @property
    def roadmap(self) -> Roadmap:
        if self._roadmap is None:
            self._roadmap = Roadmap(self.world, self.world.bounds, self.config)
        return self._roadmap

    def plan_pairs(self, starts: np.ndarray, goals: np.ndarray,
                   min_scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.roadmap.query(starts, goals, min_scale)

    def margin(self, states: np.ndarray) -> np.ndarray:
        """(M,) the roadmap's CVaR margin of states (M, 5) in metres (`Roadmap.margin`),
        without building the roadmap: the endpoints a query accepts have margin >= 0."""
        mean, cov = state_to_cov(np.asarray(states, dtype=np.float64))
        return grid_margin(self.world, mean, cov, cvar_factor(self.config.alpha),
                           roadmap_clearance(self.world, self.config))


def plan_gmm_trajectory(
    planner: PairPlanner,
    margin_fn,
    robot_positions: np.ndarray,
    goal_points: np.ndarray,
    speed: float,
    radius: float,
    seed: int = 0,
    k: int | None = None,
) -> MacroResult:
    """The whole macroscopic stage. Positions (N, 2) and goal points (M, 2) in metres.

    `margin_fn(states (K, 5)) -> (K,)` is the CVaR safety margin used to make the fitted
    endpoints safe (e.g. `Roadmap.margin`). `speed` (m/s) sets the time axis; `radius`
    (m) the robots' size, hence how large each pair's Gaussians must stay.
    """
    t0 = time.perf_counter()
    start_gmm = fit_gmm(robot_positions, k=k, seed=seed)
    goal_gmm = fit_gmm(goal_points, k=k, seed=seed + 1)
    starts = shrink_to_safe(start_gmm.states(), margin_fn)
    goals = shrink_to_safe(goal_gmm.states(), margin_fn)
    t1 = time.perf_counter()
    floor = capacity_scale(start_gmm.weights, goal_gmm.weights, len(robot_positions),
                           peak_density(radius))
    trajs, costs = planner.plan_pairs(starts, goals, floor)
    t2 = time.perf_counter()
    if not np.isfinite(costs).any():
        raise PlanningError("no start/goal component pair has a safe Gaussian path")
    # A planner may say why pairs fell back (DiffusionPairPlanner.last_fallback, (Ka, Kb)).
    traj = assemble(start_gmm, goal_gmm, trajs, costs, speed,
                    fallback=getattr(planner, "last_fallback", None))
    t3 = time.perf_counter()
    start_gmm = GMM(start_gmm.weights, *state_to_cov(starts))
    goal_gmm = GMM(goal_gmm.weights, *state_to_cov(goals))
    return MacroResult(traj, start_gmm, goal_gmm,
                       {"fit_s": t1 - t0, "pairs_s": t2 - t1, "weights_s": t3 - t2})

