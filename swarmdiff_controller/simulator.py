"""Closed-loop batch simulation: N robots, one MPC + ORCA controller each, shared kinematics.

Every control period each robot's controller gets its (optionally noisy, delayed) pose,
its reference window, its neighbours' positions and velocities and the map's obstacle
edges, exactly as the controller node would; the robots' kinematics then advance all at
once (vectorized). The shared work (reference windows, neighbour search with a k-d tree)
is batched; the controllers stay one per robot, as on the real swarm.

Each robot follows its reference on its own clock (`advance_clocks`): it waits on its
reference when held back. A robot has arrived once its clock has reached the reference's
end and it is within `arrival_tolerance` of its last reference point; it is then
commanded to stop and keeps being simulated; while a robot still on its way comes within
`wake_range`, its controller holds it at its goal again, so that it can make room. A robot
at rest where its reference waits (queued behind others by density control) is parked
the same way until its reference moves on.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from multiprocessing.connection import Connection

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from swarmdiff_controller.kinematics import initial_states, make_model, planar_velocities
from swarmdiff_controller.mpc import MpcConfig, MpcController
from swarmdiff_controller.polytope import ObstacleEdges
from swarmdiff_planner.robots import RobotSpec

# Neighbours handed to each controller: the nearest this many within ORCA's range. The
# one-step safety check needs every robot within 2 (r + margin + v_max dt) (1.24 m for
# point robots at 0.2 s); at the closest packing the cells allow that is about 30.
NEIGHBOURS = 64


@dataclass(frozen=True)
class SimConfig:
    """Simulation parameters.

    Attributes:
        dt: control period and integration step [s].
        horizon: MPC prediction steps.
        time_limit_factor: the run stops at this multiple of the references' duration
            (plus `time_limit_extra`) if some robot has not arrived.
        time_limit_extra: seconds added to the limit.
        arrival_tolerance: distance to the final reference point that counts as arrived [m].
        pose_noise: standard deviation of the position noise on measured poses [m].
        yaw_noise: standard deviation of the yaw noise [rad].
        delay_steps: measured poses are this many control periods old.
        start_yaw: every robot's heading at the start [rad] (as the fake mocap's
            `initial_yaw`: cars put down side by side); None: along its first reference
            motion.
        lag_slow, lag_stop, catch_up_s: each robot follows its reference on its own clock
            (`advance_clocks`): full rate up to `lag_slow` [m] behind the reference point,
            stopped at `lag_stop` [m], jumping ahead (or, astray, back) by up to
            `catch_up_s` [s].
        wake_range: an arrived robot with a robot still on its way within this distance
            [m], or pushed out of the arrival tolerance (the run ends only when every
            robot has arrived and is within it), is
            controlled again, holding its goal: its cell and ORCA let it make room and
            come back; the others stand, uncontrolled.
        safety_margin: added to the robot radius by the controllers (ORCA, cells,
            free-space polygons) [m].
        seed: seed of the noise.
        progress: show a progress bar.
        workers: processes the controllers are spread over (1: all in this one). The
            result does not depend on it, only the wall time does.
    """

    dt: float = 0.1
    horizon: int = 12
    time_limit_factor: float = 1.5
    time_limit_extra: float = 30.0
    arrival_tolerance: float = 0.1
    pose_noise: float = 0.0
    yaw_noise: float = 0.0
    delay_steps: int = 0
    start_yaw: float | None = None
    lag_slow: float = 0.3
    lag_stop: float = 1.0
    catch_up_s: float = 2.0
    wake_range: float = 1.5
    safety_margin: float = 0.05
    seed: int = 0
    progress: bool = False
    workers: int = 1

    @classmethod
    def for_robot(cls, spec: RobotSpec, **overrides: object) -> SimConfig:
        """Defaults for a robot model; `overrides` replace fields.

        Ackermann robots: 0.1 s x 12 steps (the lab's control rate; manoeuvres at a
        0.66 m turning radius need it). Point robots (the paper's 500-robot scale):
        0.2 s x 8 steps, half the controller steps of 0.1 s; 1.6 s of horizon still
        holds a stop from full speed, the one-step check takes every neighbour within
        the period's reach, and cells and polygons are convex, so the straight move
        between two safe samples stays safe (the unicycle's arc leaves the chord by at
        most v dt^2 w_max / 8). A 0.02 m safety margin, as sampled goal points are only
        2 r + 0.05 m apart (scenario.py) and two neighbours' buffers must fit between
        them, and a 0.2 m arrival tolerance (below the metrics' 0.25 m success
        tolerance: in packed goal sets neighbours' cells keep robots a little off).
        """
        point = {"dt": 0.2, "horizon": 8, "safety_margin": 0.02, "arrival_tolerance": 0.2}
        return cls(**{**(point if spec.kind == "point" else {}), **overrides})


@dataclass
class SimResult:
    """What a run produced.

    Attributes:
        positions: (N, T, 2) float64 executed positions [m], T = steps + 1.
        yaw: (N, T) float64 [rad].
        commands: (N, T-1, 2) float64 Twist (v [m/s], w [rad/s]) sent each period.
        step_ms: (N, T-1) float64 controller step wall times [ms] (NaN while a parked
            robot stands uncontrolled).
        arrived: (N,) bool.
        reference_time: (N, T-1) float64 each robot's reference clock [s] each period.
        sim_time_s: simulated seconds.
        wall_s: wall time of the run [s].
        events: controller events (braking, safety cuts, recoveries) summed over the
            controllers, by reason.
    """

    positions: np.ndarray
    yaw: np.ndarray
    commands: np.ndarray
    step_ms: np.ndarray
    arrived: np.ndarray
    reference_time: np.ndarray
    sim_time_s: float
    wall_s: float
    events: dict[str, int]


def reference_windows(
    ref_positions: np.ndarray,
    ref_times: np.ndarray,
    t: float | np.ndarray,
    dt: float,
    count: int,
) -> np.ndarray:
    """Reference positions (N, count, 2) at t, t + dt, ... (linear in time, held at the end).

    ref_positions (N, H, 2) metres sampled at the shared, increasing ref_times (H,) seconds;
    t [s] is one time for every robot or (N,) times, one per robot.
    """
    query = np.clip(
        np.reshape(t, (-1, 1)) + dt * np.arange(count), ref_times[0], ref_times[-1]
    )  # (1 or N, count)
    k = np.clip(np.searchsorted(ref_times, query, side="right") - 1, 0, len(ref_times) - 2)
    span = ref_times[k + 1] - ref_times[k]
    u = np.where(span > 0, (query - ref_times[k]) / np.where(span > 0, span, 1.0), 0.0)
    rows = np.arange(len(ref_positions))[:, None]
    k = np.broadcast_to(k, (len(ref_positions), count))
    before, after = ref_positions[rows, k], ref_positions[rows, k + 1]
    return before + u[..., None] * (after - before)


def initial_yaw(ref_positions: np.ndarray) -> np.ndarray:
    """(N,) headings [rad] along each robot's first reference motion (0 if it never moves)."""
    d = ref_positions - ref_positions[:, :1]
    moved = np.linalg.norm(d, axis=-1) > 1e-6
    first = np.where(moved.any(axis=1), moved.argmax(axis=1), 0)
    step = d[np.arange(len(d)), first]
    return np.arctan2(step[:, 1], step[:, 0])


def advance_clocks(
    clock: np.ndarray,
    positions: np.ndarray,
    ref_positions: np.ndarray,
    ref_times: np.ndarray,
    config: SimConfig,
) -> np.ndarray:
    """Each robot's reference clock (N,) [s] one control period on.

    A clock runs at full rate while its robot is at most `lag_slow` from its reference
    point (not counting how far it is ahead of it along the reference's direction of
    motion), and slows down linearly to a stop at `lag_stop`: a robot held back waits on
    its own reference instead of being pulled along a chord of it. The clock jumps to the
    nearest reference point within the next `catch_up_s` when the robot is already there,
    within `lag_slow` (it cut a loop or a corner), and, for a robot farther than
    `lag_stop` from its reference point (pushed off its way by others), back to the
    nearest point within the last `catch_up_s`: it rejoins its reference where it left
    it, which leads around the obstacles, instead of heading for a point that may lie
    behind one.

    Args:
        clock: (N,) reference times [s] now.
        positions: (N, 2) measured positions [m] (NaN: unknown, the clock stops).
        ref_positions: (N, H, 2) [m] at ref_times (H,) [s].
    """
    reach = max(int(np.ceil(config.catch_up_s / config.dt)), 1)
    # Reference points from catch_up_s before the clock to catch_up_s after it.
    around = reference_windows(
        ref_positions, ref_times, clock - reach * config.dt, config.dt, 2 * reach + 1
    )  # (N, M, 2); column `reach` is the clock's point
    to_ref = around - positions[:, None]
    tangent = around[:, reach + 1] - around[:, reach]
    length = np.linalg.norm(tangent, axis=1)
    along = np.where(
        length > 1e-9,
        np.sum(to_ref[:, reach] * tangent, axis=1) / np.maximum(length, 1e-9),
        0.0,
    )
    distance = np.nan_to_num(np.linalg.norm(to_ref, axis=2), nan=np.inf)
    # Distance to the clock's point, less any part of it by which the robot is ahead.
    lag = np.sqrt(np.maximum(distance[:, reach] ** 2 - np.minimum(along, 0.0) ** 2, 0.0))
    span = max(config.lag_stop - config.lag_slow, 1e-9)
    rate = np.clip((config.lag_stop - lag) / span, 0.0, 1.0)
    best = np.argmin(distance, axis=1)
    nearest = best - reach  # steps from the clock's point
    # Jump ahead only to a point the robot is at (not one seen through a thin wall).
    there = distance[np.arange(len(best)), best] <= config.lag_slow
    astray = distance[:, reach] > config.lag_stop
    shift = np.where(
        nearest > 0,
        np.where(there, np.maximum(rate, nearest), rate),
        np.where(astray, nearest, rate),
    )
    shift = np.where(np.isfinite(positions).all(axis=1), shift, 0.0)
    return np.clip(clock + config.dt * shift, ref_times[0], ref_times[-1])


def simulate(
    spec: RobotSpec,
    ref_positions: np.ndarray,
    ref_times: np.ndarray,
    obstacle_polygons: list[np.ndarray],
    config: SimConfig = SimConfig(),
    mpc_config: MpcConfig | None = None,
    measurement_fault: Callable[[int, np.ndarray], np.ndarray] | None = None,
    initial_poses: np.ndarray | None = None,
) -> SimResult:
    """Run the closed loop from the references' first positions until all robots arrive.

    Args:
        spec: the robots' model (all robots alike).
        ref_positions: (N, H, 2) reference positions [m]; row 0 is where each robot starts.
        ref_times: (H,) seconds, increasing, shared by all robots.
        obstacle_polygons: obstacle vertex arrays (V_i, 2) [m], workspace walls included
            if the robots must see them.
        config: simulation parameters; mpc_config: controller parameters (default
            `MpcConfig.for_robot(spec, config.dt, config.horizon, config.safety_margin)`).
        measurement_fault: optional `(step, poses (N, 3)) -> poses (N, 3)` applied to the
            measured poses before the controllers see them (fault injection, e.g. NaN rows
            for a lost mocap track); neighbours are measured the same way.
        initial_poses: (N, 3) start poses `[x, y, yaw]` (m, rad); default: at the
            references' first points, facing `config.start_yaw`.
    """
    t_start = time.perf_counter()
    n = len(ref_positions)
    mpc_config = mpc_config or MpcConfig.for_robot(
        spec, config.dt, config.horizon, config.safety_margin
    )
    pool = _Controllers(spec, mpc_config, obstacle_polygons, n, config.workers)
    model = make_model(spec)
    rng = np.random.default_rng(config.seed)

    if initial_poses is None:
        yaw = (initial_yaw(ref_positions) if config.start_yaw is None
               else np.full(n, config.start_yaw))
        initial_poses = np.column_stack([ref_positions[:, 0], yaw])
    states = initial_states(initial_poses)
    limit = config.time_limit_factor * float(ref_times[-1]) + config.time_limit_extra
    steps = int(np.ceil(limit / config.dt))
    history = [states.copy()]
    commands, step_ms, clocks = [], [], []
    arrived = np.zeros(n, dtype=bool)
    clock = np.full(n, float(ref_times[0]))
    orca = mpc_config.orca
    nb_count = min(NEIGHBOURS + 1, n)  # the robot itself comes back first
    goal = ref_positions[:, -1]
    woken = np.zeros(n, dtype=bool)

    for k in tqdm(range(steps), disable=not config.progress, desc="simulate", unit="step"):
        seen = history[max(0, len(history) - 1 - config.delay_steps)]
        measured = seen[:, :3] + np.column_stack(
            [rng.normal(0.0, config.pose_noise, (n, 2)), rng.normal(0.0, config.yaw_noise, n)]
        )
        if measurement_fault is not None:
            measured = measurement_fault(k, measured)
        windows = reference_windows(ref_positions, ref_times, clock, config.dt, config.horizon + 1)
        clocks.append(clock)
        velocity = planar_velocities(seen)
        others = np.column_stack([measured[:, :2], velocity])
        visible = np.all(np.isfinite(measured), axis=1)
        # Nearest neighbours of every robot at once; missing ones come back as index n.
        near = np.full((n, nb_count), n)
        near_d = np.full((n, nb_count), np.inf)
        if visible.any():
            seen_idx = np.flatnonzero(visible)
            near_d, idx = cKDTree(measured[seen_idx, :2]).query(
                np.where(visible[:, None], measured[:, :2], 0.0),
                k=nb_count,
                distance_upper_bound=orca.neighbour_range,
            )
            idx, near_d = np.reshape(idx, (n, nb_count)), np.reshape(near_d, (n, nb_count))
            near = np.where(idx < len(seen_idx), seen_idx[np.minimum(idx, len(seen_idx) - 1)], n)
        # Robots parked (arrived, or at rest where their reference waits: a robot queued
        # behind others) stand uncontrolled; with a moving robot close by, or pushed off
        # their place, they hold it actively.
        still = np.abs(windows[:, -1] - windows[:, 0]).max(axis=1) < 1e-9
        at_place = np.linalg.norm(measured[:, :2] - windows[:, 0], axis=1)
        waiting = ~arrived & still & (at_place <= config.arrival_tolerance) & (
            np.linalg.norm(velocity, axis=1) < 1e-3)
        parked = arrived | waiting
        on_way = np.append(~parked, False)[near] & (near_d <= config.wake_range)
        off_goal = np.linalg.norm(measured[:, :2] - goal, axis=1) > config.arrival_tolerance
        awake = parked & (on_way.any(axis=1) | (arrived & off_goal))
        # A robot woken after standing uncontrolled starts from rest.
        cmd, ms = pool.step(measured, windows, others, near, ~parked | awake, awake & ~woken)
        woken = awake
        clock = advance_clocks(clock, measured[:, :2], ref_positions, ref_times, config)
        states = model.step(states, cmd, config.dt)
        history.append(states.copy())
        commands.append(cmd)
        step_ms.append(ms)
        at_goal = np.linalg.norm(states[:, :2] - goal, axis=1) <= config.arrival_tolerance
        arrived |= (clock >= ref_times[-1]) & at_goal
        if arrived.all() and at_goal.all():  # not while a woken robot is off its goal
            break

    traj = np.stack(history, axis=1)
    events = pool.close()
    return SimResult(
        positions=traj[:, :, :2],
        yaw=traj[:, :, 2],
        commands=np.stack(commands, axis=1),
        step_ms=np.stack(step_ms, axis=1),
        arrived=arrived,
        reference_time=np.stack(clocks, axis=1),
        sim_time_s=(len(history) - 1) * config.dt,
        wall_s=time.perf_counter() - t_start,
        events=events,
    )


def _step_all(controllers: dict[int, MpcController], edges: ObstacleEdges | None,
              measured: np.ndarray, windows: np.ndarray | dict[int, np.ndarray],
              others: np.ndarray, near: np.ndarray | dict[int, np.ndarray], run: np.ndarray,
              reset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One control period of the robots `run` (indices; `reset` ones first forget their
    last command). windows and near: each robot's reference window and neighbour rows,
    indexed by robot (the full arrays, or a worker's share of them). Returns their
    commands (len(run), 2) and step times (len(run),) [ms]."""
    n = len(measured)
    for i in reset:
        controllers[i].reset()
    cmd, ms = np.zeros((len(run), 2)), np.zeros(len(run))
    for x, i in enumerate(run):
        row = near[i]
        out = controllers[i].step(measured[i], windows[i], others[row[(row < n) & (row != i)]],
                                  edges)
        cmd[x] = out.command.v, out.command.w
        ms[x] = 1e3 * out.diagnostics.step_time_s
    return cmd, ms


def _events(controllers: dict[int, MpcController]) -> dict[str, int]:
    """Controller events summed by reason."""
    total: dict[str, int] = {}
    for c in controllers.values():
        for key, value in c.events.items():
            total[key] = total.get(key, 0) + value
    return total


def _host(spec: RobotSpec, mpc_config: MpcConfig, polygons: list[np.ndarray],
          robots: Iterable[int]) -> tuple[dict[int, MpcController], ObstacleEdges | None]:
    """The controllers of `robots` (by robot index) and the map's obstacle edges."""
    edges = ObstacleEdges.from_vertices(polygons) if polygons else None
    return {i: MpcController(spec, mpc_config) for i in robots}, edges


def _serve(conn: Connection, spec: RobotSpec, mpc_config: MpcConfig,
           polygons: list[np.ndarray], robots: list[int]) -> None:
    """Worker process: hosts the controllers of `robots`, steps them on request."""
    controllers, edges = _host(spec, mpc_config, polygons, robots)
    while (request := conn.recv()) is not None:
        conn.send(_step_all(controllers, edges, *request))
    conn.send(_events(controllers))


class _Controllers:
    """One MpcController per robot, in this process or spread over `workers` processes
    (robot i in worker i mod workers), stepped together once per control period."""

    def __init__(self, spec: RobotSpec, mpc_config: MpcConfig, polygons: list[np.ndarray],
                 n: int, workers: int) -> None:
        self.n = n
        self._shares = [list(range(w, n, max(workers, 1))) for w in range(max(workers, 1))]
        if workers <= 1:
            self._local, self._edges = _host(spec, mpc_config, polygons, range(n))
            self._conns: list[Connection] = []
            return
        ctx = mp.get_context("spawn")  # no fork of a process that may hold torch threads
        self._conns, self._procs = [], []
        for share in self._shares:
            here, there = ctx.Pipe()
            proc = ctx.Process(target=_serve, args=(there, spec, mpc_config, list(polygons),
                                                    share), daemon=True)
            proc.start()
            self._conns.append(here)
            self._procs.append(proc)

    def step(self, measured: np.ndarray, windows: np.ndarray, others: np.ndarray,
             near: np.ndarray, run: np.ndarray, reset: np.ndarray,
             ) -> tuple[np.ndarray, np.ndarray]:
        """Commands (N, 2) (zero where not run) and step times (N,) [ms] (NaN where not
        run) of the robots with `run` (N,) bool; `reset` (N,) bool ones start from rest."""
        cmd, ms = np.zeros((self.n, 2)), np.full(self.n, np.nan)
        if not self._conns:
            idx = np.flatnonzero(run)
            c, t = _step_all(self._local, self._edges, measured, windows, others, near,
                             idx, np.flatnonzero(reset))
            cmd[idx], ms[idx] = c, t
            return cmd, ms
        jobs = []
        for conn, share in zip(self._conns, self._shares, strict=True):
            mine = np.asarray(share)
            idx, fresh = mine[run[mine]], mine[reset[mine]]
            conn.send((measured, {i: windows[i] for i in idx}, others,
                       {i: near[i] for i in idx}, idx, fresh))
            jobs.append(idx)
        for conn, idx in zip(self._conns, jobs, strict=True):
            cmd[idx], ms[idx] = conn.recv()
        return cmd, ms

    def close(self) -> dict[str, int]:
        """Stop the workers; the controllers' events summed by reason."""
        if not self._conns:
            return _events(self._local)
        total: dict[str, int] = {}
        for conn in self._conns:
            conn.send(None)
            for key, value in conn.recv().items():
                total[key] = total.get(key, 0) + value
        for proc in self._procs:
            proc.join()
        return total
