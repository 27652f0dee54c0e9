"""Planning in a child process, for the planner node.

A plan holds the Python interpreter for seconds (EM fits, the roadmap, the sampler, density
control); in a thread of the node's process it would starve the node's pose callbacks and
`/swarm/poses` of the GIL for up to a few hundred milliseconds at a time, longer than the
controllers' pose timeout. `PlanProcess` keeps the planner of the current map (its
network, its SwarmPRM roadmap) in one spawned child process and plans there; the calling
thread waits on a pipe, which leaves the GIL to the node. ROS-free: the child never needs
rclpy.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from swarmdiff_planner.density import DensityConfig, References, density_control
from swarmdiff_planner.diffusion import SamplerConfig, load_weights
from swarmdiff_planner.diffusion_planner import (
    DiffusionPairPlanner,
    DiffusionPlannerConfig,
    default_weights,
)
from swarmdiff_planner.macro import MacroResult, SwarmPrmPlanner, plan_gmm_trajectory
from swarmdiff_planner.pipeline import make_pair_planner
from swarmdiff_planner.robots import RobotSpec
from swarmdiff_planner.swarmprm import RoadmapConfig
from swarmdiff_planner.world import World

Clearance = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class PlanSetup:
    """What the planning process plans with (the planner node's parameters).

    Attributes:
        method: `swarmprm` or a diffusion variant (its shipped weights are loaded).
        robot: the robots' model; radius: their radius [m].
        seed: seed of the GMM fits and the sampler.
        sampler_nodes, sampler_neighbours: SwarmPRM roadmap nodes per map and W2 nearest
            neighbours per node.
        sampler_steps, sampler_samples: DDIM steps (from pure noise) and samples per
            component pair.
        sampler_threads: torch CPU threads of the sampler (0: every core this process
            may run on).
        speed_fraction: the swarm's mean paths are driven at this fraction of max speed.
        control_period: the controllers' MPC period [s] (density control's spacing).
        sampler_prior: pairs left unsafe from noise get a round from the geodesic prior
            (`DiffusionPlannerConfig.prior_round`).
        sampler_shorten: guided steps that shorten each pair's chosen trajectory
            (`DiffusionPlannerConfig.shorten_steps`; 0: off).
        sampler_compile: sample through torch.compile (`DiffusionPlannerConfig.compile`);
            the compile runs in a warm-up plan when a map arrives.
    """

    method: str
    robot: RobotSpec
    radius: float
    seed: int = 0
    sampler_nodes: int = 3000
    sampler_neighbours: int = 12
    sampler_steps: int = SamplerConfig.steps
    sampler_samples: int = DiffusionPlannerConfig.samples
    sampler_threads: int = DiffusionPlannerConfig.threads
    speed_fraction: float = 0.8
    control_period: float = 0.1
    sampler_prior: bool = DiffusionPlannerConfig.prior_round
    sampler_shorten: int = DiffusionPlannerConfig.shorten_steps
    sampler_compile: bool = DiffusionPlannerConfig.compile


@dataclass(frozen=True)
class PlanOutcome:
    """One plan: the GMM trajectory, the robots' references and the times they took [s]."""

    macro: MacroResult
    references: References
    t_macro_s: float
    t_micro_s: float


class PlanProcess:
    """One child process that holds the planner of the current map and plans in it.

    Calls block the calling thread until the child answers and are meant for one thread
    at a time (the node's plan worker). An exception raised in the child is raised again
    here; a child that died (killed, out of memory) is a RuntimeError, and the next call
    starts a new one with the last map.
    """

    def __init__(self, setup: PlanSetup) -> None:
        """Start the child and wait until it is up (imports, weights: a few seconds).
        Raises the child's error, e.g. a ValueError for missing weights."""
        self._setup = setup
        self._world: tuple[World, Clearance] | None = None  # the last use_world arguments
        self._start()

    def _start(self) -> None:
        ctx = mp.get_context("spawn")  # no fork of a process that holds rclpy's threads
        here, there = ctx.Pipe()
        self._conn = here
        self._proc = ctx.Process(target=_serve, args=(there, self._setup),
                                 name="swarmdiff-planning", daemon=True)
        self._proc.start()
        there.close()
        self._answer()

    def use_world(self, world: World, clearance: Clearance) -> float:
        """Build the planner of `world`, its SwarmPRM roadmap included for the swarmprm
        method; density control keeps the robots' goal approaches `clearance` (points
        (M, 2) -> distances (M,) [m], picklable: `Scenario.clearance` for the exact
        polygons, `World.distance` for a map) off the obstacles. Returns the seconds it
        took."""
        self._world = (world, clearance)
        return self._call("world", world, clearance)

    def plan(self, starts: np.ndarray, goals: np.ndarray) -> PlanOutcome:
        """GMM trajectory and references from starts (N, 2) to goals (N, 2) [m] on the
        current map. Raises PlanningError or ValueError as `plan_gmm_trajectory` and
        `density_control` do."""
        return self._call("plan", np.asarray(starts), np.asarray(goals))

    def close(self, timeout: float = 5.0) -> None:
        """End the child: at once when idle, else after its running call (up to `timeout`
        seconds, then it is terminated)."""
        try:
            self._conn.send(None)
        except OSError:
            pass
        self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout)
        self._conn.close()

    def _call(self, what: str, *args: Any) -> Any:
        if not self._proc.is_alive():
            self._restart()
        self._conn.send((what, args))
        return self._answer()

    def _restart(self) -> None:
        self._conn.close()
        self._start()
        if self._world is not None:
            self._conn.send(("world", self._world))
            self._answer()

    def _answer(self) -> Any:
        try:
            ok, value = self._conn.recv()
        except (EOFError, OSError):
            self._proc.join(1.0)
            raise RuntimeError(f"planning process ended (exit code {self._proc.exitcode})"
                               ) from None
        if not ok:
            raise value
        return value


def _serve(conn: Connection, setup: PlanSetup) -> None:
    """Child: answer `(True, result)` or `(False, exception)` to each request until None
    or the parent's end of the pipe closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the node shuts its child down itself
    try:
        planner = _Planner(setup)
    except Exception as exc:
        conn.send((False, exc))
        return
    conn.send((True, None))
    while True:
        try:
            request = conn.recv()
        except EOFError:
            return
        if request is None:
            return
        what, args = request
        try:
            conn.send((True, getattr(planner, what)(*args)))
        except Exception as exc:
            conn.send((False, exc))


class _Planner:
    """The child's state: the network, and the planner of the current map."""

    def __init__(self, setup: PlanSetup) -> None:
        self.setup = setup
        self.weights = None if setup.method == "swarmprm" else load_weights(
            default_weights(setup.method))
        self.current: tuple | None = None  # (clearance function, pair planner, margin)

    def world(self, world: World, clearance: Clearance) -> float:
        s = self.setup
        t0 = time.perf_counter()
        x0, x1, y0, y1 = world.bounds
        config = RoadmapConfig.for_workspace(x1 - x0, y1 - y0, s.radius,
                                             n_nodes=s.sampler_nodes,
                                             k_neighbours=s.sampler_neighbours, seed=s.seed)
        pair_planner, margin = make_pair_planner(
            world, s.radius, self.weights, config, DiffusionPlannerConfig(
                samples=s.sampler_samples, sampler=SamplerConfig(steps=s.sampler_steps),
                prior_round=s.sampler_prior, shorten_steps=s.sampler_shorten,
                seed=s.seed, compile=s.sampler_compile, threads=s.sampler_threads))
        if isinstance(pair_planner, SwarmPrmPlanner):
            pair_planner.roadmap  # noqa: B018 (builds and caches it)
        elif isinstance(pair_planner, DiffusionPairPlanner) and s.sampler_compile:
            pair_planner.warm_up()
        self.current = (clearance, pair_planner, margin)
        return time.perf_counter() - t0

    def plan(self, starts: np.ndarray, goals: np.ndarray) -> PlanOutcome:
        if self.current is None:
            raise ValueError("no map yet")
        s, (clearance, pair_planner, margin) = self.setup, self.current
        t0 = time.perf_counter()
        macro = plan_gmm_trajectory(pair_planner, margin, starts, goals,
                                    speed=s.speed_fraction * s.robot.max_speed,
                                    radius=s.radius, seed=s.seed)
        t1 = time.perf_counter()
        refs = density_control(macro.trajectory, starts, goals,
                               DensityConfig.for_robot(s.robot, s.control_period), clearance)
        return PlanOutcome(macro, refs, t1 - t0, time.perf_counter() - t1)

