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
   also where components merge. Blended-in offsets are straight lines, so every state off
   its trajectory's mean path is then kept radius + margin from obstacles (`kept_clear`).
4. Time: the shared time axis is stretched so no robot's reference exceeds `max_speed`,
   and each robot's last hops so that it brakes into its goal point at no more than a
   fraction of `max_accel` (`braked`): a reference that stops dead from the planned
   speed made cars overshoot their goal rows sideways, where, between parked
   neighbours, they could not manoeuvre back. Before that, cars (`turn_radius` > 0) have
   their last metres replaced by an arc and a straight into the goal point
   (landing.py).
5. File: a Gaussian narrower than its robots need (a narrow passage: 100 robots in a Gaussian of
   sigma 0.2 m) cannot hold them all at once. From the first state where more robots pass (its
   own and those of trajectories that come near, `load`) than it can hold (`capacity` at
   `spacing`), a trajectory's robots leave their OT offsets for its mean path (a smooth ramp of
   `file_ramp` steps) and pass in file: each starts late by the least delay that keeps it
   `spacing` metres from every robot already scheduled wherever their file paths meet (the same
   file, a file it merges into or crosses), robots taken in the order they would enter their
   files, nearest first (prioritised delay planning on fixed paths, `file_delays`); each
   trajectory in file runs on its own clock at the planned speed. After its last crowded state
   each robot spreads to the point that the goal Gaussian's OT map takes to its goal point (a
   point robot with a clear line from the exit to its goal point blends from the mean into that
   point), and the goal points of a goal area go first-come farthest-first (`farthest_first`).
   Robots wait on their start points until their delay is over, so nobody should pass a start
   point (within `clearance`) before its robot has left it: whoever's start point is passed goes
   first (a topological order of "passes the start of"; in a corridor of robots standing in rows,
   the rows leave from the front). Where a file runs through the goal points of another goal
   component (a corridor lined with goal rows), the components form one goal area, filled deepest
   first along that file, first come by the estimated arrival or by the order of leaving, if that
   leaves fewer passes out of order than each on its own (`goal_areas`; in scatter_10 two cars on
   two trajectories reach the goal room 0.1 s apart by their clocks, the second one first by the
   road). Once the references are final, the delays are planned again so that, in addition,
   nobody passes a goal point after its robot has parked there: whoever passes a point goes
   before the point's robot ("passes the goal of" wins over "passes the start of" on a cycle).
   Cars (`goal_swaps`) then swap the goal points of two cars whose pass is left out of order,
   where that leaves fewer such passes: a car cannot squeeze past one still on its start.
   Take-off into a file and the spread after it are left to the controllers' ORCA.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from swarmdiff_controller.simulator import reference_windows
from swarmdiff_planner.gaussian import ot_map, state_to_cov
from swarmdiff_planner.geometry import along, arc_lengths
from swarmdiff_planner.gmm_trajectory import GmmTrajectory
from swarmdiff_planner.landing import arc_landings, extended, held
from swarmdiff_planner.robots import RobotSpec


@dataclass(frozen=True)
class DensityConfig:
    """Density-control parameters."""

    heading_step: int = 16        # state index whose mean decides which trajectory a robot takes
    takeoff_fraction: float = 0.1  # share of the horizon over which robots join their Gaussian
    landing_fraction: float = 0.2  # share of the horizon over which the goal offset is blended in
    max_speed: float = 1.0        # m/s; the reference never asks for more
    speed_margin: float = 0.8     # plan at this fraction of max_speed, leaving headroom for MPC
    spacing: float = 0.0          # m kept between robots in file (0: never in file)
    file_ramp: int = 8            # steps over which robots join and leave a file
    clearance: float = 0.0        # m kept from robots parked on their goals (0: not planned)
    park_slack: float = 2.0       # s between a robot passing a goal point and its robot parking
    max_accel: float = 0.0        # m/s^2 a robot brakes at into its goal (0: no braking planned)
    accel_margin: float = 0.5     # plan braking at this fraction of max_accel
    turn_radius: float = 0.0      # m; > 0: cars land on an arc and a straight (landing.py)
    goal_swaps: int = 0           # rounds of goal swaps that repair passes out of order

    @classmethod
    def for_robot(cls, spec: RobotSpec, control_period: float = 0.1,
                  safety_margin: float = 0.05, **overrides: float) -> DensityConfig:
        """A robot's speed limit, and files spaced 2 (radius + safety_margin + planned
        speed x control_period) [m]: a controller keeps its robot inside its buffered
        Voronoi cell (half-way to the robot ahead, less radius and margin), so a closer
        file could not follow at the planned speed. Cars (Ackermann) park `_CAR_PARK_SLACK`
        seconds after the last robot passes their goal point: their landing and final
        approach take longer than a point robot's stop."""
        base = cls(max_speed=spec.max_speed)
        reach = base.speed_margin * spec.max_speed * control_period
        car = {} if spec.kind != "ackermann" else {
            "turn_radius": _TURN_MARGIN * spec.wheelbase / np.tan(spec.max_steer),
            "park_slack": _CAR_PARK_SLACK, "goal_swaps": _CAR_GOAL_SWAPS}
        return cls(**{"max_speed": spec.max_speed, "max_accel": spec.max_accel, **car,
                      "spacing": 2.0 * (spec.radius + safety_margin + reach),
                      "clearance": 2.0 * (spec.radius + safety_margin), **overrides})


@dataclass
class References:
    """Per-robot references. positions (N, H, 2) metres, times (H,) seconds (H = 256 from
    density control; the orca baseline samples its own paths every 0.1 s), trajectory (N,)
    index of the Gaussian trajectory each robot follows, goal_index (N,)."""

    positions: np.ndarray
    times: np.ndarray
    trajectory: np.ndarray
    goal_index: np.ndarray


# Landing arcs are this many times the car's smallest turning radius: steering headroom.
_TURN_MARGIN = 1.2
# s between the last pass of a car's goal point and the car parking there. Lab scenes,
# 96 batch runs (SwarmPRM plans, seeds 0-23 of maze_10 and scatter_10, with and without
# 3 mm / 0.03 rad pose noise): cars within 0.1 m of their goals 869 of 960 at 2 s (the
# default), 898 at 4 s, 912 at 6 s; complete runs 58 / 71 / 78 of 96; the last arrival
# 40-45 / 48-50 / 55-56 s after the start in the complete ones. With 2 s a car still
# turning into its place had the next one close in behind it and, pushed on by its ORCA
# plane, could not back into line.
_CAR_PARK_SLACK = 6.0
# Rounds of goal swaps for cars (`goal_swaps`): a car cannot squeeze past one standing in
# its way as a point robot's ORCA lets it; point swarms of 500 leave more passes out of
# order than a few swaps would mend (each swap is one more delay planning).
_CAR_GOAL_SWAPS = 4
# m: `kept_clear` stops looking at a segment this much farther than required from obstacles.
_NEAR = 0.2
# m: `kept_clear` looks at least this often along a segment (and at least three times).
_PROBE = 0.25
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
                    config: DensityConfig = DensityConfig(),
                    clearance: Callable[[np.ndarray], np.ndarray] | None = None) -> References:
    """References for robots at positions (N, 2) towards distinct goal points (N, 2).

    `clearance` (points (M, 2) [m] -> distance to the nearest obstacle (M,) [m]) keeps
    the references out of obstacles (`kept_clear`) and lets cars (`config.turn_radius`
    > 0) land on an arc and a straight (landing.py)."""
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
    land = max(int(round(config.landing_fraction * horizon)), 1)
    a = (1 - u)[None, :, None, None] * np.eye(2) + u[None, :, None, None] * a
    offset = (1 - u)[None, :, None] * (mu_e - means[:, 0])[:, None, :]  # (P, H, 2)
    spread = np.ones((p_count, horizon))  # 0 where a trajectory's robots go in file
    crowded = np.zeros((p_count, horizon), dtype=bool)
    if config.spacing > 0:
        crowded = load(means, covs, size, config.spacing) > capacity(covs, config.spacing)
        spread = np.maximum(file_spread(crowded, config.file_ramp), 1 - u)
    ref = (means + offset)[traj] + spread[traj][..., None] * np.einsum(
        "nhij,nj->nhi", a[traj], rel)

    # 3. Land on distinct goals (in file: the first out of the file the farthest).
    rows, cols = linear_sum_assignment(((ref[:, -1, None] - goals[None]) ** 2).sum(-1))
    goal_index = cols[np.argsort(rows)]
    speed = config.max_speed * config.speed_margin
    dt = np.diff(gmm_traj.times)

    def into_goals(ref: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The last metres: cars' landings, then braking into the goal points."""
        if config.turn_radius > 0.0 and clearance is not None:
            ref, times = arc_landings(ref, times, config.turn_radius, speed, clearance,
                                      0.5 * config.clearance, config.clearance,
                                      config.park_slack)
        return braked(ref, times, config.max_accel * config.accel_margin)
    if not crowded.any():
        ref = _landed(ref, goals[goal_index], land)
        if clearance is not None:
            ref = kept_clear(ref, clearance, 0.5 * config.clearance)
        # 4. Time axis: the same shape, stretched until every step is within the speed limit.
        times, _ = _clocks(ref, dt, traj, crowded, speed)
        ref, times = into_goals(ref, times)
        return References(positions=ref, times=times, trajectory=traj, goal_index=goal_index)
    _, clocks = _clocks(ref, dt, traj, crowded, speed)
    area = gmm_traj.goal_index
    delay, _ = file_delays(ref, clocks, traj, crowded, config.spacing, config.clearance,
                           config.park_slack, area=area)
    last = np.array([np.flatnonzero(c)[-1] if c.any() else -1 for c in crowded])
    exits = ref[np.arange(n), last[traj]]
    # When each reaches its goal area: out of its file, then on to the area's centre.
    arrival = (delay + clocks[traj, np.maximum(last[traj], 0)]
               + np.linalg.norm(means[traj, -1] - exits, axis=1) / speed)
    component = gmm_traj.goal_index[traj]
    joined = goal_areas(ref, crowded, traj, component, goals[goal_index], config.clearance)

    def finish(order: np.ndarray) -> tuple[References, np.ndarray]:
        out = ref.copy()
        # Out of the file each spreads to the point of its Gaussian that the OT map from
        # the goal component takes to its goal point: at the last state, the goal point.
        for p in np.flatnonzero(last >= 0):
            mine = np.flatnonzero(traj == p)
            k = np.arange(last[p] + 1, horizon)
            back = ot_map(np.broadcast_to(covs[p, -1], (len(k), 2, 2)), covs[p, k])
            rise = _smoothstep((k - last[p]) / max(config.file_ramp, 1))
            # Point robots with a clear line from the exit to their goal point blend from
            # the mean's states into the point instead. Offset as the point from the mean's
            # end, a robot whose point lies near an exit metres before the mean's end went
            # back by that offset and came forward again with the mean: in env2_n500 5-6 m
            # loops for points 0.6-1.4 m from the exit, through the ways of the others
            # leaving the file, and its last four knotted at the exit until the time limit.
            # (Without the line's check robots went straight at env2's walls.)
            line = np.zeros(len(mine), dtype=bool) if config.turn_radius > 0.0 else \
                _clear_lines(ref[mine, last[p]], goals[order[mine]], clearance,
                             0.5 * config.clearance)
            free, offset = mine[line], mine[~line]
            out[free[:, None], k] = means[p, k] + rise[:, None] * (
                goals[order[free]][:, None] - means[p, k][None])
            out[offset[:, None], k] = means[p, k] + rise[:, None] * np.einsum(
                "kij,nj->nki", back, goals[order[offset]] - means[p, -1])
        out = _landed(out, goals[order], land)
        if clearance is not None:
            # On its mean path a trajectory's robots are as safe as its Gaussians.
            out = kept_clear(out, clearance, 0.5 * config.clearance,
                             np.linalg.norm(out - means[traj], axis=-1) > 1e-9)
        # 4. Time axis, each file on its own clock, and the final delays.
        times, clk = _clocks(out, dt, traj, crowded, speed)
        wait, missed = file_delays(out, clk, traj, crowded, config.spacing, config.clearance,
                                   config.park_slack, parked=True, area=area)
        # Output samples close enough that a chord cuts a file's corner by little.
        step = min(float(np.diff(times).min()), 0.5 * config.spacing / speed)
        out, times = delayed(out, clk, traj, wait, step)
        return References(positions=out, times=times, trajectory=traj, goal_index=order), missed

    # Goal points filled per component, first come by the estimated arrival, or across
    # components (joined areas), by the arrival or by the order of leaving: robots of
    # other trajectories meet there, whose clocks differ, and on one road they arrive in
    # the order they leave it. Whichever leaves the fewest passes out of order, in this
    # order of preference.
    candidates = [(component, arrival)]
    if not np.array_equal(np.unique(joined, return_inverse=True)[1],
                          np.unique(component, return_inverse=True)[1]):
        candidates += [(joined, arrival), (joined, delay)]
    filed = np.flatnonzero(last[traj] >= 0)
    refs, missed, tried = None, np.zeros((0, 2), dtype=np.int64), set()

    def attempt(order: np.ndarray) -> None:
        nonlocal refs, missed
        if order.tobytes() in tried:
            return
        tried.add(order.tobytes())
        other, out_of_order = finish(order)
        if refs is None or len(out_of_order) < len(missed):
            refs, missed = other, out_of_order

    for area, when in candidates:
        attempt(farthest_first(ref, last[traj], when, goal_index, goals, area, filed, traj,
                               component, config.clearance))
        if not len(missed):
            break
    # A pass left out of order is often a cycle: b must leave before a passes its start
    # point, but a must park before b, as a's way to its goal passes b's (maze_10: the
    # rear car of a start row drew the deepest goal point; it squeezed past the front car
    # and jammed the U-turn). With their goal points swapped both passes run one way.
    for _ in range(config.goal_swaps):
        if not len(missed):
            break
        before = len(missed)
        for a, b in missed:
            swapped = refs.goal_index.copy()  # the goal points of the best plan so far
            swapped[[a, b]] = swapped[[b, a]]
            attempt(swapped)
            if len(missed) < before:
                break
        else:
            break
    refs.positions, refs.times = into_goals(refs.positions, refs.times)
    return refs


def _clear_lines(a: np.ndarray, b: np.ndarray,
                 clearance: Callable[[np.ndarray], np.ndarray] | None, wall: float
                 ) -> np.ndarray:
    """(M,) bool: the segments from a (M, 2) to b (M, 2) [m] keep `wall` [m] from obstacles
    by `clearance` (points -> distances), looked at every `_PROBE` metres or less; all True
    without a clearance."""
    if clearance is None or not len(a):
        return np.ones(len(a), dtype=bool)
    count = max(int(np.ceil(np.linalg.norm(b - a, axis=1).max() / _PROBE)), 1) + 1
    frac = np.linspace(0.0, 1.0, count)
    probes = a[:, None] + frac[None, :, None] * (b - a)[:, None]
    return clearance(probes.reshape(-1, 2)).reshape(len(a), count).min(axis=1) >= wall


def _landed(ref: np.ndarray, goal: np.ndarray, land: int) -> np.ndarray:
    """ref (N, H, 2) [m] with the offset to each robot's goal point (goal (N, 2)) blended
    in over the last `land` states."""
    horizon = ref.shape[1]
    ramp = _smoothstep((np.arange(horizon) - (horizon - 1 - land)) / land)
    return ref + ramp[None, :, None] * (goal - ref[:, -1])[:, None, :]


def kept_clear(ref: np.ndarray, clearance: Callable[[np.ndarray], np.ndarray], wall: float,
               check: np.ndarray | None = None, iterations: int = 10) -> np.ndarray:
    """ref (N, H, 2) [m] with its inner states moved so that the polyline keeps `wall` [m]
    from obstacles by `clearance` (points (M, 2) -> (M,) [m]), or as far as its robot's
    start and goal points are if they are nearer (endpoints stay). Only the states where
    `check` (N, H) is True move (default all inner ones), and only the segments next to
    them are looked at: at each state and every `_PROBE` metres or less to the next (at
    1/3 and 2/3 at least), as the references are followed on straight lines between
    states. A point too near moves its segment's ends up the distance's gradient
    (central differences) by what it lacks. Why: the OT offsets are blended in on
    straight lines, and where a goal Gaussian was shrunk to be CVaR-safe its goal points
    lie metres from its mean, so a landing can cut an obstacle's corner (in env1 dense
    with 500 robots 34 references did, and 6 robots stood against a corner until the time
    limit; with three looks per segment two robots still did, on a 7.3 m hop out of a
    file that passed 0.78 m into a corner between its looked-at points)."""
    n, horizon = ref.shape[:2]
    movable = np.zeros((n, horizon), dtype=bool)
    movable[:, 1:-1] = True if check is None else check[:, 1:-1]
    rows, cols = np.nonzero(movable[:, :-1] | movable[:, 1:])  # segments (k, k + 1)
    if not len(rows):
        return ref
    ends = clearance(np.concatenate([ref[:, 0], ref[:, -1]]))
    need = np.minimum(wall, np.minimum(ends[:n], ends[n:]))[rows]
    out = ref.copy()
    h = 0.01
    probe = np.array([[h, 0.0], [-h, 0.0], [0.0, h], [0.0, -h]])
    for _ in range(iterations):
        a, b = out[rows, cols], out[rows, cols + 1]
        # The looks: seg (L,) their segment, frac (L,) how far along it (pushes can
        # lengthen a segment, so they are counted anew each time).
        count = np.maximum(3, np.ceil(np.linalg.norm(b - a, axis=1) / _PROBE).astype(int))
        seg = np.repeat(np.arange(len(rows)), count)
        first = np.cumsum(count) - count
        frac = (np.arange(len(seg)) - first[seg]) / count[seg]
        pts = a[seg] + frac[:, None] * (b - a)[seg]  # (L, 2)
        short = need[seg] - clearance(pts)
        top = np.maximum.reduceat(short, first)
        bad = np.flatnonzero(top > 0)
        if not len(bad):
            break
        # Each bad segment's worst look (its first, on ties).
        at_top = np.flatnonzero(short == top[seg])
        worst = at_top[np.unique(seg[at_top], return_index=True)[1]][bad]
        f, q = frac[worst], pts[worst]
        side = clearance((q[None] + probe[:, None]).reshape(-1, 2)).reshape(4, -1)
        grad = np.stack([side[0] - side[1], side[2] - side[3]], axis=-1) / (2 * h)
        norm = np.linalg.norm(grad, axis=1, keepdims=True)
        push = np.where(norm > 0.1, (short[worst] + 1e-3)[:, None] * grad
                        / np.maximum(norm, 1e-9) ** 2, 0.0)
        # Shares of the two ends in the point; an end that may not move leaves it all to
        # the other, which moves so that the point moves by `push`.
        r, k = rows[bad], cols[bad]
        wa = np.where(movable[r, k], 1.0 - f, 0.0)
        wb = np.where(movable[r, k + 1], f, 0.0)
        scale = 1.0 / np.maximum(wa**2 + wb**2, 1e-9)
        np.add.at(out, (r, k), (wa * scale)[:, None] * push)
        np.add.at(out, (r, k + 1), (wb * scale)[:, None] * push)
        # Pushes go away from obstacles: segments well clear stay so, and leave the check.
        near = top > -_NEAR
        rows, cols, need = rows[near], cols[near], need[near]
    return out


def _clocks(ref: np.ndarray, dt: np.ndarray, traj: np.ndarray, crowded: np.ndarray,
            speed: float) -> tuple[np.ndarray, np.ndarray]:
    """Times [s] of the states: shared (H,), the plan's steps dt (H-1,) stretched so no
    robot exceeds `speed` m/s, and per trajectory (P, H): the shared ones, but a
    trajectory in file (crowded (P, H) any) has its own, on which its fastest robot
    always moves at `speed` (once its robots are on its mean path, the mean's pace, not
    the W2 arc length's)."""
    hop = np.linalg.norm(np.diff(ref, axis=1), axis=-1)  # (N, H-1) metres
    shared = np.r_[0.0, np.cumsum(np.maximum(dt, hop.max(axis=0) / speed))]
    clocks = np.broadcast_to(shared, crowded.shape).copy()
    for p in np.flatnonzero(crowded.any(axis=1)):
        worst = hop[traj == p].max(axis=0, initial=0.0)
        clocks[p] = np.r_[0.0, np.cumsum(np.maximum(worst / speed, 1e-6))]
    return shared, clocks


def farthest_first(paths: np.ndarray, exits: np.ndarray, arrival: np.ndarray,
                   goal_index: np.ndarray, goals: np.ndarray, area: np.ndarray,
                   filed: np.ndarray, traj: np.ndarray, component: np.ndarray,
                   clearance: float = 0.0) -> np.ndarray:
    """goal_index (N,) with the goal points of the robots `filed` (indices) permuted among
    those bound for the same goal area (area (N,)), so that later robots stop short of
    those already standing: first come by `arrival` (N,) [s] (the estimated arrival at
    the area, or the time of leaving), each takes the
    remaining point farthest from its file exit (paths (N, H, 2) metres, exit states
    exits (N,)). An area that joins goal components (component (N,), see `goal_areas`),
    or whose files run in file to its end (the exit is the goal Gaussian's mean, amid the
    points: the farthest from it lie at both ends of a goal row, the near end too), is
    filled deepest first along its spine, the way (up to its exit) of the file among
    traj (N,) that passes most of its points within `clearance` metres: the arc length
    to the spine's point nearest a goal point plus the distance from there. (In maze_10
    at seed 7, where each goal row is one component, the rows' near ends went to the
    first cars out, which then parked last: 18 passes of standing cars' start points,
    3 with the spine.)"""
    out = goal_index.copy()
    arc = np.concatenate([np.zeros((len(paths), 1)), np.cumsum(
        np.linalg.norm(np.diff(paths, axis=1), axis=-1), axis=1)], axis=1)
    for g in np.unique(area[filed]):
        mine = filed[area[filed] == g]
        mine = mine[np.argsort(arrival[mine], kind="stable")]
        free = list(goal_index[mine])
        if len(np.unique(component[mine])) == 1 and (exits[mine] < paths.shape[1] - 1).all():
            for i in mine:
                gap = np.linalg.norm(goals[free] - paths[i, exits[i]], axis=1)
                out[i] = free.pop(int(np.argmax(gap)))
            continue
        best = None
        for i in mine[np.unique(traj[mine], return_index=True)[1]]:  # one robot per file
            gap = np.linalg.norm(goals[free][:, None] - paths[i, : exits[i] + 1][None], axis=-1)
            passed = int((gap.min(axis=1) <= clearance).sum())
            if best is None or (passed, arc[i, exits[i]]) > best[:2]:
                best = (passed, arc[i, exits[i]], i, gap)
        _, _, i, gap = best
        k = gap.argmin(axis=1)
        depth = arc[i, k] + gap[np.arange(len(free)), k]
        out[mine] = np.asarray(free)[np.argsort(-depth, kind="stable")]
    return out


def goal_areas(ref: np.ndarray, crowded: np.ndarray, traj: np.ndarray, component: np.ndarray,
               goal: np.ndarray, clearance: float) -> np.ndarray:
    """(N,) goal areas for `farthest_first`: the robots' goal components (component (N,)),
    joined wherever a file (a trajectory's crowded states (P, H) on ref (N, H, 2) [m])
    passes within `clearance` [m] of a goal point (goal (N, 2), each robot's) of another
    component. Robots of one file then fill the goal points it passes farthest first,
    whichever component those belong to, instead of parking in the way of robots behind
    them that are bound deeper."""
    labels, comp = np.unique(component, return_inverse=True)
    link = np.eye(len(labels), dtype=bool)
    if clearance > 0:
        tree = cKDTree(goal)
        for p in np.flatnonzero(crowded.any(axis=1) & np.isin(np.arange(len(crowded)), traj)):
            i = int(np.argmax(traj == p))
            near = tree.query_ball_point(ref[i, crowded[p]], clearance)
            hit = np.unique(np.concatenate([np.asarray(h, dtype=int) for h in near]))
            link[comp[i], comp[hit]] = True
    _, merged = connected_components(link, directed=False)
    return merged[comp]


def capacity(covs: np.ndarray, spacing: float) -> np.ndarray:
    """Robots a Gaussian holds at once (...,): its 2-sigma ellipse (covariances (..., 2, 2)
    m^2) packed hexagonally at `spacing` metres."""
    area = 4.0 * np.pi * np.sqrt(np.maximum(np.linalg.det(covs), 0.0))
    return area / (0.5 * np.sqrt(3.0) * spacing**2)


def load(means: np.ndarray, covs: np.ndarray, size: np.ndarray, spacing: float) -> np.ndarray:
    """(P, H) robots that pass through each state: those of its own trajectory and of every
    trajectory whose mean path comes within 2 sigma (major axis) + `spacing` of it at any
    time. means (P, H, 2) m, covs (P, H, 2, 2) m^2, size (P,) robots per trajectory."""
    reach = 2.0 * np.sqrt(np.linalg.eigvalsh(covs)[..., -1]) + spacing  # (P, H) metres
    out = np.zeros(reach.shape)
    for q in range(len(means)):
        gap = cKDTree(means[q]).query(means.reshape(-1, 2))[0].reshape(reach.shape)
        out += size[q] * (gap <= reach)
    return out


def file_spread(crowded: np.ndarray, ramp: int) -> np.ndarray:
    """(P, H) weight of the OT offsets: 0 from a trajectory's first crowded state (crowded
    (P, H) bool) on (its robots stay on the mean path until they land), 1 `ramp` steps
    before it, smoothstep between."""
    k = np.arange(crowded.shape[1])
    spread = np.ones(crowded.shape)
    for p in np.flatnonzero(crowded.any(axis=1)):
        first = np.flatnonzero(crowded[p])[0]
        spread[p] = _smoothstep((first - k).clip(min=0) / max(ramp, 1))
    return spread


def file_delays(ref: np.ndarray, clocks: np.ndarray, traj: np.ndarray, crowded: np.ndarray,
                spacing: float, clearance: float = 0.0, slack: float = 0.0,
                parked: bool = False, area: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """(N,) start delays [s] so that robots in file keep `spacing` metres apart, and the
    passes of start or goal points (below) that the delays leave out of order, (M, 2)
    rows (the robot that passes, the robot whose point it passes).

    ref (N, H, 2) references [m]; clocks (P, H) [s] each trajectory's times; traj (N,)
    each robot's trajectory; crowded (P, H) bool, the states run in file (a trajectory's
    first to last crowded state, or to where its robots begin to land on their goals),
    where all its robots are at one point f_p(k). Robot i on p is at f_p(k) at time
    d_i + t_p(k): it meets robot j on q wherever f_p(k) and f_q(k') are closer than
    `spacing` and d_i - d_j = t_q(k') - t_p(k). Robots are scheduled in the order they
    would reach their file, each with the least d_i >= 0 outside every such set. Between
    two files the take-off (from the first crowded state to where the robots are
    together) counts too, one robot's way in standing for its file's. With `area` (P,), the
    goal component of each trajectory, files bound for one goal area also take turns
    where they end, as if they merged there: two robots of two such files leave their
    files at least one spacing's time apart (an area fed by two full files at once
    jammed in front of its goal points with 57 of 500 robots).

    With `clearance` > 0 robots also keep clear of the robots that wait on their start
    points: robot j stands on ref[j, 0] until its delay is over and it has moved
    `clearance` away, and nobody should come within `clearance` of that point (on its way
    in, its file or its way out) before. Whoever passes a start point is scheduled after
    the point's robot, and its delay is at least what lets that robot leave first. With
    `parked` the references are final: robot i reaches its goal ref[i, -1] at
    d_i + t_p(H-1) and stays, and the same holds the other way round for goal points:
    whoever passes a goal point comes before the point's robot, which parks at least
    `slack` seconds after the last pass. The order is topological in "passes the start of"
    and "passes the goal of" (ties broken by the order above; cycles as `_passing_order`
    breaks them, goal passes kept over start passes).
    """
    delay = np.zeros(len(ref))
    filed = np.flatnonzero(crowded.any(axis=1) & (np.bincount(traj, minlength=len(crowded)) > 0))
    # Each file's mean path sampled every spacing / 4 metres (at most), with its times.
    paths, stamps, reach, first, joined, last = {}, {}, {}, {}, {}, {}
    for p in filed:
        k0, k1 = np.flatnonzero(crowded[p])[[0, -1]]
        # In file all its robots are at one point (its mean, shifted during take-off),
        # from where the last of them has joined it until their landing on their own
        # goals begins.
        together = np.ptp(ref[traj == p, k0 : k1 + 1], axis=0).max(axis=-1) <= 1e-9
        joined[p] = k0
        if together.any():  # the first run of states where they are together
            c0 = int(np.argmax(together))
            joined[p] = k0 + c0
            k1 = k0 + c0 + (int(np.argmin(together[c0:])) if not together[c0:].all()
                            else len(together) - c0) - 1
        # Before that each robot is on its own way in; one of them (`reach`) stands for
        # the file's take-off where other files cross it, not for its own robots (its way
        # in can double back on the file and would keep them all far apart in time).
        i = np.argmax(traj == p)
        paths[p], stamps[p] = _sampled(ref[i, joined[p] : k1 + 1],
                                       clocks[p, joined[p] : k1 + 1], spacing / 4)
        reach[p] = _sampled(ref[i, k0 : k1 + 1], clocks[p, k0 : k1 + 1], spacing / 4)
        first[p], last[p] = k0, k1
    # Forbidden d_i - d_j per pair of files, as merged open intervals [s].
    forbidden = {}
    for p in filed:
        for q in filed:
            (a, ta), (b, tb) = ((paths[p], stamps[p]), (paths[q], stamps[q])) if p == q else (
                reach[p], reach[q])
            close = cKDTree(a).sparse_distance_matrix(cKDTree(b), spacing, output_type="ndarray")
            if len(close):
                step = max(np.diff(ta).max(initial=0), np.diff(tb).max(initial=0))
                forbidden[p, q] = _intervals(tb[close["j"]] - ta[close["i"]], step)
    pace = {p: 4.0 * np.diff(stamps[p]).mean() for p in filed}  # s per spacing
    if area is not None:
        for p in filed:
            for q in filed[(area[filed] == area[p]) & (filed != p)]:
                lag, turn = stamps[q][-1] - stamps[p][-1], max(pace[p], pace[q])
                forbidden[p, q] = np.vstack([forbidden.get((p, q), np.zeros((0, 2))),
                                             [[lag - turn, lag + turn]]])
    members = np.flatnonzero(np.isin(traj, filed))
    k_first = np.array([first[p] for p in traj[members]])
    hop = np.linalg.norm(np.diff(ref[members], axis=1), axis=-1)
    way = np.where(np.arange(hop.shape[1])[None] < k_first[:, None], hop, 0.0).sum(axis=1)
    # Order: when each would enter its file with its own file's spacing alone, nearest first
    # (files that merge take turns).
    rank = np.empty(len(members))
    for p in filed:
        mine = np.flatnonzero(traj[members] == p)
        rank[mine[np.argsort(way[mine], kind="stable")]] = np.arange(len(mine))
    paces = np.array([pace[p] for p in traj[members]])
    order = members[np.lexsort((way, clocks[traj[members], k_first] + rank * paces))]
    none = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0))
    starts, goals = none, none
    if clearance > 0 and len(members):
        fastest = np.linalg.norm(np.diff(ref, axis=1), axis=-1) / np.maximum(
            np.diff(clocks, axis=1)[traj], 1e-9)
        dt = 0.25 * clearance / max(float(fastest.max()), 1e-9)  # clearance / 4 apart at most
        horizon = ref.shape[1]
        k0 = np.array([joined[p] for p in traj[members]])
        k1 = np.array([last[p] for p in traj[members]])
        ways = [_ways(ref, clocks, traj, members, np.zeros_like(k0), k0, dt),
                _ways(ref, clocks, traj, members, k1, np.full_like(k1, horizon - 1), dt)]
        points, times, owner = (np.concatenate(a) for a in zip(*ways, strict=True))
        # ~10^5 points: one tree for both kinds of passes, unbalanced (3 x faster to build),
        # 64 a leaf (a quarter faster to build and query than 16).
        near = cKDTree(points, leafsize=64, balanced_tree=False, compact_nodes=False)
        starts = _passes(ref[members, 0], traj, members, near, times, owner, paths, stamps,
                         clearance, latest=False)
        if parked:
            goals = _passes(ref[members, -1], traj, members, near, times, owner, paths,
                            stamps, clearance, latest=True)
        strong = np.r_[np.zeros(len(starts[0]), dtype=bool), np.ones(len(goals[0]), dtype=bool)]
        order = _passing_order(order, np.r_[starts[1], goals[0]], np.r_[starts[0], goals[1]],
                               strong, len(ref))
    moved = np.linalg.norm(ref - ref[:, :1], axis=-1) > clearance
    leave = clocks[traj, np.where(moved.any(axis=1), moved.argmax(axis=1), ref.shape[1] - 1)]
    park = clocks[traj, -1]  # when each robot parks, before its delay [s]
    done = np.zeros(len(ref), dtype=bool)
    # The delays scheduled so far per file, and each robot's rows of `starts` (as passer)
    # and of `goals` (as the one passed): found once, not by a scan per robot.
    scheduled = {int(q): np.empty(np.count_nonzero(traj == q)) for q in filed}
    count = dict.fromkeys(scheduled, 0)
    as_passer, as_passed = _rows_of(starts[0], len(ref)), _rows_of(goals[1], len(ref))
    for i in order:
        p = int(traj[i])
        spans = [np.add.outer(scheduled[q][:count[q]], forbidden[p, q]).reshape(-1, 2)
                 for q in scheduled if count[q] and (p, q) in forbidden]
        # i passes the start points of scheduled robots after they have left them ...
        rows = as_passer[i][done[starts[1][as_passer[i]]]]
        j = starts[1][rows]
        early = delay[j] + leave[j] - starts[2][rows]
        # ... and scheduled robots that pass i's goal point do so before i parks.
        rows = as_passed[i][done[goals[0][as_passed[i]]]]
        late = delay[goals[0][rows]] + goals[2][rows] + slack - park[i]
        bound = np.empty((len(early) + len(late), 2))
        bound[:, 0] = -np.inf
        bound[:, 1] = np.concatenate((early, late))
        spans.append(bound)
        delay[i] = _first_free(np.concatenate(spans))
        scheduled[p][count[p]] = delay[i]
        count[p] += 1
        done[i] = True
    i, j, t = starts
    early = delay[i] + t < delay[j] + leave[j] - 1e-6
    gi, gj, gt = goals
    late = delay[gi] + gt + slack > delay[gj] + park[gj] + 1e-6
    return delay, np.column_stack([np.r_[i[early], gi[late]], np.r_[j[early], gj[late]]])


def _sampled(points: np.ndarray, times: np.ndarray, step: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """A path (K, 2) [m] with its times (K,) [s] resampled every `step` metres at most."""
    arc = arc_lengths(points)
    s = np.linspace(0.0, arc[-1], max(int(np.ceil(arc[-1] / step)), 1) + 1)
    return along(points, arc, s), np.interp(s, arc, times)


def _ways(ref: np.ndarray, clocks: np.ndarray, traj: np.ndarray, members: np.ndarray,
          k0: np.ndarray, k1: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The references of robots `members` from state k0 to k1 ((M,) each, on their
    trajectory's clock), sampled every `dt` seconds: points (L, 2) m, times (L,) s (before
    the delays), owner (L,) robot index."""
    xs, ys = np.ascontiguousarray(ref[..., 0]), np.ascontiguousarray(ref[..., 1])
    own = clocks[traj[members]]  # (M, H) each member's trajectory clock
    times = [np.arange(c[a], c[b] + dt, dt).clip(max=c[b])
             for c, a, b in zip(own, k0, k1, strict=True)]
    points = np.empty((sum(map(len, times)), 2))
    at = 0
    for i, c, t in zip(members, own, times, strict=True):
        points[at : at + len(t), 0] = np.interp(t, c, xs[i])
        points[at : at + len(t), 1] = np.interp(t, c, ys[i])
        at += len(t)
    return points, np.concatenate(times), np.repeat(members, list(map(len, times)))


def _passes(targets: np.ndarray, traj: np.ndarray, members: np.ndarray, points: cKDTree,
            times: np.ndarray, owner: np.ndarray, paths: dict, stamps: dict,
            clearance: float, latest: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Who passes whose point: robots i (K,), j (K,) and the time t (K,) [s, before i's
    delay], the latest (`latest`) or the earliest, that i's way (its own ways in and out:
    a tree of the points, times, owner as from `_ways`, and its file's path) comes within
    `clearance` metres of targets[j] ((M, 2), one per robot of `members`); filed robots
    only."""
    m = len(members)
    local = np.full(int(members.max()) + 1, -1)
    local[members] = np.arange(m)
    pick, none = (np.maximum, -np.inf) if latest else (np.minimum, np.inf)
    best = np.full((m, m), none)  # best[i, j]: when i passes the target of j [s]
    tree = cKDTree(targets)
    close = points.sparse_distance_matrix(tree, clearance, output_type="ndarray")
    pick.at(best, (local[owner[close["i"]]], close["j"]), times[close["i"]])
    for p, path in paths.items():
        close = cKDTree(path).sparse_distance_matrix(tree, clearance, output_type="ndarray")
        # Every robot in file passes where its file's path does, at the same clock time.
        passed = np.full(m, none)
        pick.at(passed, close["j"], stamps[p][close["i"]])
        mine = np.flatnonzero(traj[members] == p)
        best[mine] = pick(best[mine], passed)
    np.fill_diagonal(best, none)
    i, j = np.nonzero(np.isfinite(best))
    return members[i], members[j], best[i, j]


def _passing_order(order: np.ndarray, before: np.ndarray, after: np.ndarray,
                   strong: np.ndarray, n: int) -> np.ndarray:
    """`order` (M,) robot indices rearranged so that each robot `before[k]` comes ahead of
    `after[k]` (a topological order; among the robots free to go, the earliest in `order`).
    On a cycle, of those left that only weak edges hold back (strong (K,) bool marks the
    others), or else of all those left, the one held back by the fewest edges goes (the
    earliest of them)."""
    rank = np.full(n, -1)
    rank[order] = np.arange(len(order))
    waiting = np.zeros((2, n), dtype=np.int64)  # weak, strong edges still to be met
    np.add.at(waiting, (strong.astype(int), after), 1)
    by = np.argsort(before, kind="stable")  # successors of robot b: heads[row[b]:row[b + 1]]
    heads, kinds = after[by], strong.astype(int)[by]
    row = np.searchsorted(before[by], np.arange(n + 1))
    ready = [(rank[i], i) for i in order if not waiting[:, i].any()]
    heapq.heapify(ready)
    placed = np.zeros(n, dtype=bool)
    out = []
    while len(out) < len(order):
        if not ready:  # a cycle: of those left, the one held back by the fewest edges
            left = order[~placed[order]]  # goes (weak ones only if that will do)
            free = left[waiting[1, left] == 0]
            pool = free if len(free) else left
            i = int(pool[np.argmin(waiting[:, pool].sum(axis=0))])
            heapq.heappush(ready, (rank[i], i))
            waiting[:, i] = 0
        _, i = heapq.heappop(ready)
        if placed[i]:
            continue
        placed[i] = True
        out.append(i)
        a = heads[row[i] : row[i + 1]]
        waiting[kinds[row[i] : row[i + 1]], a] -= 1  # (a, kind) pairs are unique
        for j in a[~waiting[:, a].any(axis=0) & ~placed[a]].tolist():
            heapq.heappush(ready, (rank[j], j))
    return np.array(out, dtype=np.int64)


def _rows_of(keys: np.ndarray, n: int) -> list[np.ndarray]:
    """For each of n robots the indices of `keys` (K,) equal to it, in ascending order."""
    by = np.argsort(keys, kind="stable")
    return np.split(by, np.searchsorted(keys[by], np.arange(1, n)))


def _intervals(values: np.ndarray, step: float) -> np.ndarray:
    """(M, 2) intervals covering `values` sampled at most `step` apart: runs closer than
    two steps joined, each widened by a step either side."""
    values = np.sort(values)
    cut = np.flatnonzero(np.diff(values) > 2.0 * step)
    lo = values[np.r_[0, cut + 1]]
    hi = values[np.r_[cut, len(values) - 1]]
    return np.column_stack([lo - step, hi + step])


def _first_free(spans: np.ndarray) -> float:
    """Smallest t >= 0 inside none of the open intervals spans (M, 2)."""
    lo, hi = spans[:, 0], spans[:, 1]
    if not np.any((lo < 0) & (hi > 0)):
        return 0.0
    order = np.argsort(lo, kind="stable")
    lo, ends = lo[order], np.maximum.accumulate(hi[order])
    block_end = ends[np.append(lo[1:] >= ends[:-1], True)]  # ends of the merged blocks
    return float(block_end[block_end > 0][0])


def delayed(ref: np.ndarray, clocks: np.ndarray, traj: np.ndarray, delay: np.ndarray,
            step: float) -> tuple[np.ndarray, np.ndarray]:
    """References on one shared time axis from per-trajectory clocks and start delays.

    ref (N, H, 2) metres, robot i at ref[i, k] at time delay[i] + clocks[traj[i], k] [s]
    (held at its start before); returns (positions (N, H', 2), times (H',)) sampled every
    `step` seconds until the last robot's end.
    """
    end = clocks[traj, -1] + delay
    out_times = np.arange(0.0, end.max() + step, step)
    out = np.empty((len(ref), len(out_times), 2))
    for p in np.unique(traj):
        rows = np.flatnonzero(traj == p)
        # Each robot's own clock starts at -delay on its trajectory's axis.
        out[rows] = reference_windows(ref[rows], clocks[p], -delay[rows], step, len(out_times))
    return out, out_times


def braked(ref: np.ndarray, times: np.ndarray, accel: float) -> tuple[np.ndarray, np.ndarray]:
    """References (ref (N, H, 2) [m] at times (H,) [s]) retimed so that every robot comes
    to rest on its last point decelerating at no more than `accel` [m/s^2] (0: unchanged).

    A hop from remaining distance R_k to R_{k+1} before the end takes at least what the
    braking envelope v = sqrt(2 a R) takes over it, sqrt(2 R_k / a) - sqrt(2 R_{k+1} / a);
    only the hops near the end that are faster than that change. Returns positions
    (N, H', 2) on the same time axis, extended at its last step until the latest robot
    has come to rest.
    """
    if accel <= 0.0:
        return ref, times
    hop = np.linalg.norm(np.diff(ref, axis=1), axis=-1)  # (N, H-1)
    remaining = np.cumsum(hop[:, ::-1], axis=1)[:, ::-1]  # from state k to the end
    after = np.concatenate([remaining[:, 1:], np.zeros((len(ref), 1))], axis=1)
    envelope = np.sqrt(2.0 * remaining / accel) - np.sqrt(2.0 * after / accel)
    steps = np.diff(times)
    stretched = envelope > steps
    clocks = times[0] + np.concatenate(
        [np.zeros((len(ref), 1)), np.cumsum(np.maximum(steps, envelope), axis=1)], axis=1)
    out_times = extended(times, clocks[:, -1].max())
    out = held(ref, len(out_times))
    # Only from a robot's first stretched hop on does its clock differ from the axis.
    for i in np.flatnonzero(stretched.any(axis=1)):  # np.interp has no batched form
        k = int(np.argmax(stretched[i]))
        for axis in range(2):
            out[i, k + 1:, axis] = np.interp(out_times[k + 1:], clocks[i, k:], ref[i, k:, axis])
    return out, out_times
