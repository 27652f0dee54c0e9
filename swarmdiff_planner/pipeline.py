"""`swarmdiff plan`: one scenario through macro planning, density control and (optionally)
the closed-loop simulation, with metrics.json, plan.png and result.npz written to a folder.

Methods: the GMM-trajectory planners (`GMM_METHODS`: SwarmPRM and the diffusion variants)
and `orca`, the practitioners' baseline without macroscopic planning: robots are assigned
to goals by geodesic distance and each follows its own shortest path, with the same
closed loop (MPC + ORCA per robot) and metrics.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import shapely

from swarmdiff_controller.simulator import SimConfig, simulate
from swarmdiff_planner.density import DensityConfig, References, density_control
from swarmdiff_planner.diffusion import LoadedModel, load_weights
from swarmdiff_planner.diffusion_planner import (
    DiffusionPairPlanner,
    DiffusionPlannerConfig,
    default_weights,
)
from swarmdiff_planner.geometry import Obstacles, along, arc_lengths
from swarmdiff_planner.gmm_trajectory import GmmTrajectory
from swarmdiff_planner.macro import MacroResult, PairPlanner, SwarmPrmPlanner, plan_gmm_trajectory
from swarmdiff_planner.metrics import (
    METRIC_KEYS,
    compute_metrics,
    geodesics,
    optimal_assignment,
    walled,
)
from swarmdiff_planner.scenario import Scenario
from swarmdiff_planner.swarmprm import RoadmapConfig
from swarmdiff_planner.world import World, auto_resolution

GMM_METHODS = ("swarmprm", "swarmdiff", "swarmdiff-a", "swarmdiff-b")
METHODS = (*GMM_METHODS, "orca")
# What `swarmdiff plan` and the planner node use unless told otherwise: the paper's method.
DEFAULT_METHOD = "swarmdiff"
# orca's references are sampled at this period [s]; a chord between two samples cuts a
# corner by at most half a step, which the path clearance covers.
ORCA_PERIOD = 0.1
# ESDF size for planning: 0.2 m cells on a 200 m x 160 m map (0.4 s to build), 0.05 m in a lab.
PLANNING_CELLS = 1_000_000


def planning_world(scenario: Scenario) -> World:
    """The occupancy grid and ESDF a scenario is planned on (`PLANNING_CELLS` cells at most)."""
    ws = scenario.workspace
    bounds = (ws.x_min, ws.x_max, ws.y_min, ws.y_max)
    return World.from_scenario(scenario, auto_resolution(bounds, max_cells=PLANNING_CELLS))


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


def inflated(obstacles: Obstacles, clearance: float) -> Obstacles:
    """Every polygon grown by `clearance` metres with mitred corners (a mitre, bevelled at
    twice the clearance, contains the rounded corner: the grown polygon holds every point
    within `clearance` of the original). Holes a polygon closes around are filled."""
    grown = (shapely.Polygon(v).buffer(clearance, join_style="mitre", mitre_limit=2.0)
             for v in obstacles.vertices)
    return Obstacles([np.asarray(g.exterior.coords)[:-1] for g in grown])


def _outside(points: np.ndarray, obstacles: Obstacles) -> np.ndarray:
    """points (P, 2) metres, those strictly inside an obstacle moved to the nearest point
    of the obstacles' union boundary."""
    out = np.array(points, dtype=np.float64)
    inside = np.flatnonzero(obstacles.signed_distance(out) < 0)
    if len(inside):
        boundary = shapely.union_all(obstacles.polygons).boundary
        nearest = shapely.shortest_line(shapely.points(out[inside]), boundary)
        out[inside] = shapely.get_coordinates(nearest).reshape(-1, 2, 2)[:, 1]
    return out


def geodesic_paths(starts: np.ndarray, goals: np.ndarray, obstacles: Obstacles,
                   clearance: float) -> tuple[list[np.ndarray], np.ndarray]:
    """Each robot's own shortest path to its goal, keeping `clearance` metres from obstacles.

    Args:
        starts: (N, 2) metres. goals: (N, 2) distinct goal points, metres.
        obstacles: exact polygons (with the workspace walls if paths must stay inside).
        clearance: metres; paths run on the boundary of the obstacles grown by it. A start
            or goal closer than that first steps straight out to the grown boundary.

    Returns:
        (N polylines (V_i, 2) metres from the start to the goal; (N,) goal index of each
        robot, the assignment minimising the total grown-obstacle geodesic length).
    """
    grown = inflated(obstacles, clearance)
    entry, exit_ = _outside(starts, grown), _outside(goals, grown)
    geo = geodesics(entry, exit_, grown)
    goal_index = optimal_assignment(geo.distance)
    paths = [np.vstack([starts[i], geo.path(i, j), goals[j]]) for i, j in enumerate(goal_index)]
    return paths, goal_index


def path_references(paths: list[np.ndarray], goal_index: np.ndarray, speed: float,
                    period: float = ORCA_PERIOD) -> References:
    """References that move each robot along its own polyline at `speed` m/s from t = 0 and
    hold it at the end.

    Args:
        paths: N polylines (V_i, 2) metres. goal_index: (N,) each robot's goal point.
        speed: m/s. period: sample period of the shared time axis, seconds.

    Returns:
        References with positions (N, H, 2), times (H,) every `period` s until the longest
        path ends, trajectory = arange(N) (each robot its own path).
    """
    arcs = [arc_lengths(p) for p in paths]
    longest = max(a[-1] for a in arcs)
    times = period * np.arange(max(int(np.ceil(longest / speed / period)), 1) + 1)
    positions = np.empty((len(paths), len(times), 2))
    for i, (path, arc) in enumerate(zip(paths, arcs, strict=True)):
        s = np.minimum(speed * times, arc[-1])
        positions[i] = along(path, arc, s)
    return References(positions=positions, times=times, trajectory=np.arange(len(paths)),
                      goal_index=np.asarray(goal_index))


def orca_clearance(radius: float, safety_margin: float, speed: float) -> float:
    """Metres orca's paths keep from obstacles: the robot radius plus the controllers'
    safety margin (m), plus half a reference step at `speed` (m/s) for the chords that cut
    corners between samples."""
    return radius + safety_margin + 0.5 * speed * ORCA_PERIOD


@dataclass
class PlanRun:
    """Everything one `plan` run produced (`macro` None for orca, which has no GMM)."""

    metrics: dict
    macro: MacroResult | None
    references: References
    executed: np.ndarray  # (N, T, 2) metres: simulated, or the references with --no-sim


def scenario_references(trajectory: GmmTrajectory, scenario: Scenario,
                        sim_config: SimConfig) -> References:
    """Density control of a scenario's robots along a GMM trajectory, configured for its
    robot model and the controllers' period and safety margin."""
    config = DensityConfig.for_robot(scenario.robot, sim_config.dt, sim_config.safety_margin)
    # Density control compares clearances with config.clearance at most.
    return density_control(trajectory, scenario.starts, scenario.goals, config,
                           partial(scenario.clearance, cap=config.clearance))


def plan_scenario(scenario: Scenario, method: str, seed: int = 0, sim: bool = True,
                  sim_config: SimConfig | None = None, workers: int = 1) -> PlanRun:
    """Run one method on one scenario; timings per design.md section 3.

    With `sim` the robots run closed loop (MPC + ORCA per robot) and the metrics are of
    the executed paths; without it they are of the references (density control's, or
    for orca the time-parameterised shortest paths). `workers`: processes the default
    simulation spreads the controllers over (SimConfig.workers).
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; available: {', '.join(METHODS)}")
    robot = scenario.robot
    sim_config = sim_config or SimConfig.for_robot(robot, workers=workers)
    speed = 0.8 * robot.max_speed
    bounds = (scenario.workspace.x_min, scenario.workspace.x_max, scenario.workspace.y_min,
              scenario.workspace.y_max)
    walls = walled(scenario.obstacles, bounds)
    macro = None
    if method == "orca":
        t0 = time.perf_counter()
        paths, goal_index = geodesic_paths(scenario.starts, scenario.goals, walls,
                                           orca_clearance(scenario.radius,
                                                          sim_config.safety_margin, speed))
        t1 = time.perf_counter()
        refs = path_references(paths, goal_index, speed)
    else:
        # Loading the network is start-up, like importing: not part of T_macro.
        weights = None if method == "swarmprm" else load_weights(default_weights(method))
        t0 = time.perf_counter()
        world = planning_world(scenario)
        # For SwarmPRM the margin builds the roadmap: a new map's roadmap is part of T_macro.
        planner, margin = make_pair_planner(world, scenario.radius, weights,
                                            diffusion=DiffusionPlannerConfig(seed=seed))
        macro = plan_gmm_trajectory(planner, margin, scenario.starts, scenario.goals,
                                    speed=speed, radius=scenario.radius, seed=seed)
        t1 = time.perf_counter()
        refs = scenario_references(macro.trajectory, scenario, sim_config)
    t2 = time.perf_counter()
    metrics = dict.fromkeys(METRIC_KEYS)
    if sim:
        result = simulate(robot, refs.positions, refs.times, walls.vertices, sim_config)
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
    )
    if macro is not None:
        metrics.update(
            pairs=int(len(macro.start_gmm.weights) * len(macro.goal_gmm.weights)),
            pairs_fallback=int(sum(bool(r) for r in macro.trajectory.fallback)))
    return PlanRun(metrics=metrics, macro=macro, references=refs, executed=executed)


def write_outputs(run: PlanRun, scenario: Scenario, out: Path) -> None:
    """result.npz, plan.png and, last (a run is complete once it exists), metrics.json in
    `out` (created). orca runs have no GMM arrays in result.npz and no ellipses."""
    import matplotlib.pyplot as plt

    from swarmdiff_planner.gaussian import state_to_cov
    from swarmdiff_planner.plotting import draw_gaussians, draw_obstacles, new_figure

    out.mkdir(parents=True, exist_ok=True)
    traj = None if run.macro is None else run.macro.trajectory
    gmm = {} if traj is None else dict(gmm_states=traj.states, gmm_weights=traj.weights,
                                       gmm_times=traj.times)
    np.savez_compressed(
        out / "result.npz", **gmm, reference_positions=run.references.positions,
        reference_times=run.references.times, executed=run.executed,
    )
    fig, ax = new_figure(scenario.workspace)
    draw_obstacles(ax, scenario.obstacle_vertices, scenario.workspace)
    for p in range(0 if traj is None else traj.pairs):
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
    plt.close(fig)
    partial = out / "metrics.json.partial"  # renamed: never a half-written metrics.json
    partial.write_text(json.dumps(run.metrics, indent=2) + "\n")
    partial.replace(out / "metrics.json")
