"""`swarmdiff plan`: one scenario through macro planning, density control and (optionally)
the closed-loop simulation, with metrics.json, plan.png and result.npz written to a folder.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from swarmdiff_controller.simulator import SimConfig, simulate
from swarmdiff_planner.density import DensityConfig, References, density_control
from swarmdiff_planner.diffusion import LoadedModel, load_weights
from swarmdiff_planner.diffusion_planner import (
    DiffusionPairPlanner,
    DiffusionPlannerConfig,
    default_weights,
)
from swarmdiff_planner.macro import MacroResult, PairPlanner, SwarmPrmPlanner, plan_gmm_trajectory
from swarmdiff_planner.metrics import METRIC_KEYS, compute_metrics, walled
from swarmdiff_planner.scenario import Scenario
from swarmdiff_planner.swarmprm import RoadmapConfig
from swarmdiff_planner.world import World, auto_resolution

METHODS = ("swarmprm", "swarmdiff", "swarmdiff-a", "swarmdiff-b")
# ESDF size for planning: 0.2 m cells on a 200 m x 160 m map (0.4 s to build), 0.05 m in a lab.
PLANNING_CELLS = 1_000_000


def make_pair_planner(
    world: World,
    radius: float,
    weights: LoadedModel | None,
    roadmap: RoadmapConfig | None = None,
    diffusion: DiffusionPlannerConfig | None = None,
) -> tuple[PairPlanner, Callable[[np.ndarray], np.ndarray]]:
    """The pair planner of a method and its CVaR margin function, for `plan_gmm_trajectory`.

    `weights` None means the SwarmPRM expert; otherwise the diffusion sampler with that
    network, falling back to the same expert (its roadmap built only when a pair needs it).
    """
    expert = SwarmPrmPlanner(world, radius, roadmap)
    if weights is None:
        return expert, lambda states: expert.roadmap.margin(states)
    planner = DiffusionPairPlanner(weights, world, radius, diffusion, expert=expert)
    return planner, planner.margin


@dataclass
class PlanRun:
    """Everything one `plan` run produced."""

    metrics: dict
    macro: MacroResult
    references: References
    executed: np.ndarray  # (N, T, 2) metres: simulated, or the references with --no-sim


def plan_scenario(scenario: Scenario, method: str, seed: int = 0, sim: bool = True,
                  sim_config: SimConfig | None = None) -> PlanRun:
    """Run one method on one scenario; timings per design.md section 3.

    With `sim` the robots run closed loop (MPC + ORCA per robot) and the metrics are of
    the executed paths; without it they are of the density-control references.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; available: {', '.join(METHODS)}")
    robot = scenario.robot
    # Loading the network is start-up, like importing: not part of T_macro.
    weights = None if method == "swarmprm" else load_weights(default_weights(method))
    t0 = time.perf_counter()
    bounds = (scenario.workspace.x_min, scenario.workspace.x_max, scenario.workspace.y_min,
              scenario.workspace.y_max)
    world = World.from_scenario(scenario, auto_resolution(bounds, max_cells=PLANNING_CELLS))
    # For SwarmPRM the margin builds the roadmap: a new map's roadmap is part of T_macro.
    planner, margin = make_pair_planner(world, scenario.radius, weights,
                                        diffusion=DiffusionPlannerConfig(seed=seed))
    macro = plan_gmm_trajectory(planner, margin, scenario.starts,
                                scenario.goals, speed=0.8 * robot.max_speed,
                                radius=scenario.radius, seed=seed)
    t1 = time.perf_counter()
    refs = density_control(macro.trajectory, scenario.starts, scenario.goals,
                           DensityConfig(max_speed=robot.max_speed))
    t2 = time.perf_counter()
    metrics = dict.fromkeys(METRIC_KEYS)
    if sim:
        walls = walled(scenario.obstacles, bounds).vertices
        result = simulate(robot, refs.positions, refs.times, walls,
                          sim_config or SimConfig.for_robot(robot))
        executed = result.positions
        finite = result.step_ms[np.isfinite(result.step_ms)]
        metrics.update(mpc_step_ms_median=float(np.median(finite)),
                       mpc_step_ms_p99=float(np.percentile(finite, 99)),
                       sim_time_s=result.sim_time_s, sim_wall_s=result.wall_s)
    else:
        executed = refs.positions
    metrics.update(compute_metrics(executed, scenario.radius, scenario.obstacles,
                                   scenario.starts, scenario.goals, bounds=bounds))
    metrics.update(
        method=method, scenario=scenario.name, seed=seed,
        t_macro_s=t1 - t0, t_micro_s=t2 - t1, t_sol_s=t2 - t0,
        pairs=int(len(macro.start_gmm.weights) * len(macro.goal_gmm.weights)),
        pairs_fallback=int(sum(bool(r) for r in macro.trajectory.fallback)),
    )
    return PlanRun(metrics=metrics, macro=macro, references=refs, executed=executed)


def write_outputs(run: PlanRun, scenario: Scenario, out: Path) -> None:
    """metrics.json, plan.png and result.npz in `out` (created)."""
    from swarmdiff_planner.plotting import draw_gaussians, draw_obstacles, new_figure

    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(run.metrics, indent=2) + "\n")
    traj = run.macro.trajectory
    np.savez_compressed(
        out / "result.npz", gmm_states=traj.states, gmm_weights=traj.weights,
        gmm_times=traj.times, reference_positions=run.references.positions,
        reference_times=run.references.times, executed=run.executed,
    )
    fig, ax = new_figure(scenario.workspace)
    draw_obstacles(ax, scenario.obstacle_vertices, scenario.workspace)
    from swarmdiff_planner.gaussian import state_to_cov

    for p in range(traj.pairs):
        m, c = state_to_cov(traj.states[p, ::32])
        draw_gaussians(ax, m, c, color="tab:purple", alpha=0.5)
    ax.plot(run.executed[:, :, 0].T, run.executed[:, :, 1].T, lw=0.4, color="tab:blue", alpha=0.5)
    ax.scatter(*scenario.starts.T, s=4, color="tab:blue", label="start")
    ax.scatter(*scenario.goals.T, s=4, color="tab:red", label="goal")
    m = run.metrics
    ax.set_title(f"{scenario.name} · {m['method']} · T_sol {m['t_sol_s']:.2f} s · "
                 f"path {m['mean_path_length_m']:.1f} m (LB {m['lower_bound_path_length_m']:.1f})")
    ax.legend(loc="upper right", fontsize=7)
    fig.savefig(out / "plan.png", dpi=130)
