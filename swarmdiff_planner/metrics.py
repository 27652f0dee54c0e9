"""Run metrics of design.md section 3: path length, clearances, collisions, success, and the
geodesic lower bound on the mean path length.

Distances are between robot centres and the exact obstacle polygons (`Obstacles`), never the
grid. Trajectories are `(N, T, 2)` float64 in metres: N robots, T time steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse.csgraph import csgraph_from_dense, dijkstra
from scipy.spatial import cKDTree

from swarmdiff_planner.geometry import Obstacles

METRIC_KEYS: tuple[str, ...] = (
    "method",
    "scenario",
    "robots",
    "seed",
    "t_macro_s",
    "t_micro_s",
    "t_sol_s",
    "pairs",
    "pairs_fallback",
    "mean_path_length_m",
    "lower_bound_path_length_m",
    "min_obstacle_distance_m",
    "min_robot_distance_m",
    "robot_obstacle_collisions",
    "robot_robot_collisions",
    "success_rate",
    "mpc_step_ms_median",
    "mpc_step_ms_p99",
    "sim_time_s",
    "sim_wall_s",
)
"""Every key of `metrics.json`, in the order of design.md section 3."""

MIN_SUCCESS_TOLERANCE = 0.1  # m, floor of the default success tolerance

# Exact distances are first taken every this many steps; the rest is bounded from them.
_ANCHOR_STRIDE = 32
# Elements per block in the chunked min-plus products (float64: 32 MB).
_MIN_PLUS_BLOCK = 4_000_000


def _check_trajectories(trajectories: np.ndarray) -> np.ndarray:
    traj = np.asarray(trajectories, dtype=np.float64)
    if traj.ndim != 3 or traj.shape[2] != 2 or traj.shape[1] == 0:
        raise ValueError(f"trajectories must have shape (N, T>=1, 2), got {traj.shape}")
    if not np.all(np.isfinite(traj)):
        raise ValueError("trajectories contain NaN or infinite values")
    return traj


def path_lengths(trajectories: np.ndarray, deadband: float = 0.0) -> np.ndarray:
    """(N,) metres: polyline length of each robot's trajectory `(N, T, 2)` metres.

    With `deadband` > 0 (metres), for measured positions: a point counts only once it
    lies more than `deadband` from the last point counted (hysteresis), so that the
    measurement noise of a robot standing still adds no length (3 mm of mocap noise at
    10 Hz adds about 5 mm a sample, 3 m a minute), while a robot moving more than
    `deadband` a sample is measured as without it and a slow one loses at most
    `deadband` at each reversal.
    """
    traj = _check_trajectories(trajectories)
    if deadband <= 0.0:
        return np.linalg.norm(np.diff(traj, axis=1), axis=2).sum(axis=1)
    last, total = traj[:, 0].copy(), np.zeros(len(traj))
    for point in traj.transpose(1, 0, 2)[1:]:
        step = np.linalg.norm(point - last, axis=1)
        moved = step > deadband
        total[moved] += step[moved]
        last[moved] = point[moved]
    return total


def obstacle_clearance(
    trajectories: np.ndarray, obstacles: Obstacles, radius: float
) -> tuple[float, np.ndarray]:
    """Exact minimum signed centre-obstacle distance and who collided.

    Args:
        trajectories: (N, T, 2) float64, metres.
        obstacles: the exact polygons.
        radius: robot radius, metres.

    Returns:
        (min distance in metres over all robots and steps, negative if a centre entered an
        obstacle, +inf without obstacles; (N,) bool, robot's centre came closer than `radius`).

    Exact distances are computed every `_ANCHOR_STRIDE` steps first. The signed distance is
    1-Lipschitz, so a step between two evaluated steps a, b of the same robot has distance at
    least `max(d(a) - |p - p_a|, d(b) - |p - p_b|)`. Steps whose bound is below the current
    threshold (the minimum so far, or `radius` for a robot not yet known to collide) get
    their gap bisected, until every step either is evaluated exactly or provably cannot
    change the minimum or a collision flag. The result is exact, not grid-approximate.
    """
    traj = _check_trajectories(trajectories)
    n, t, _ = traj.shape
    pts = traj.reshape(-1, 2)  # flat index = robot * t + step
    sd = np.full(n * t, np.nan)
    robot_min = np.full(n, np.inf)

    def evaluate(idx: np.ndarray) -> None:
        sd[idx] = obstacles.signed_distance(pts[idx])
        np.minimum.at(robot_min, idx // t, sd[idx])

    anchor_steps = np.unique(np.r_[np.arange(0, t, _ANCHOR_STRIDE), t - 1])
    evaluate((np.arange(n)[:, None] * t + anchor_steps).ravel())
    # Every other step, with the evaluated steps `lo` < it < `hi` around it.
    idx = np.flatnonzero(np.isnan(sd))
    step = idx % t
    lo = idx - step % _ANCHOR_STRIDE
    hi = np.minimum(lo + _ANCHOR_STRIDE, idx - step + t - 1)
    while len(idx):
        bound = np.maximum(
            sd[lo] - np.linalg.norm(pts[idx] - pts[lo], axis=1),
            sd[hi] - np.linalg.norm(pts[idx] - pts[hi], axis=1),
        )
        best = robot_min.min()
        threshold = np.where(robot_min < radius, best, max(radius, best))
        keep = bound < threshold[idx // t]  # thresholds only fall: dropped steps stay decided
        idx, lo, hi = idx[keep], lo[keep], hi[keep]
        mid = (lo + hi) // 2  # bisect each gap that holds a candidate (a gap of 2: itself)
        evaluate(np.unique(mid))
        left, right = idx < mid, idx > mid
        lo, hi = np.where(right, mid, lo), np.where(left, mid, hi)
        idx, lo, hi = idx[left | right], lo[left | right], hi[left | right]
    return float(robot_min.min()), robot_min < radius


def robot_separation(trajectories: np.ndarray, radius: float) -> tuple[float, np.ndarray]:
    """Minimum centre-centre distance between robots at the same step, and colliding pairs.

    Args:
        trajectories: (N, T, 2) float64, metres.
        radius: robot radius, metres; a pair collides if closer than `2 * radius`.

    Returns:
        (min distance in metres, +inf for N < 2; (P, 2) int64, the distinct robot pairs
        `i < j` that were closer than `2 * radius` at some step, sorted).

    All steps share one k-d tree: step k is lifted to height `k * sep` with `sep` larger than
    any distance within a step (and any query radius), so no query pairs two different steps.
    """
    traj = _check_trajectories(trajectories)
    n, t, _ = traj.shape
    if n < 2:
        return math.inf, np.zeros((0, 2), dtype=np.int64)
    flat = traj.reshape(-1, 2)
    span = float(np.linalg.norm(flat.max(axis=0) - flat.min(axis=0)))  # >= any in-step gap
    lifted = np.column_stack([flat, np.tile(np.arange(t) * (span + 1.0), n)])
    tree = cKDTree(lifted, balanced_tree=False, compact_nodes=False)
    reach = min(max(2.0 * radius, 1e-3 * span), span)
    while True:  # widen until some pair is found (at `span` all are); the nearest is among them
        pairs = tree.query_pairs(reach, output_type="ndarray")
        if len(pairs):
            break
        reach = min(2.0 * reach, span)
    dist = np.linalg.norm(flat[pairs[:, 0]] - flat[pairs[:, 1]], axis=1)
    close = pairs[dist < 2.0 * radius] // t
    colliding = np.unique(np.sort(close, axis=1), axis=0).reshape(-1, 2)
    return float(dist.min()), colliding.astype(np.int64)


def success_rate(final: np.ndarray, goals: np.ndarray, tolerance: float) -> float:
    """Fraction of robots within `tolerance` (metres) of a distinct goal point.

    Args:
        final: (N, 2) final robot positions, metres.
        goals: (M, 2) goal points, metres.
        tolerance: metres.

    Robots and goals are matched one-to-one to maximise the number of matches within
    tolerance (an assignment on the 0/1 cost "farther than tolerance"); minimising the
    summed distance instead could trade a success for a shorter total.
    """
    final = np.asarray(final, dtype=np.float64).reshape(-1, 2)
    goals = np.asarray(goals, dtype=np.float64).reshape(-1, 2)
    if len(final) == 0:
        raise ValueError("success rate of zero robots is undefined")
    within = np.linalg.norm(final[:, None] - goals[None], axis=2) <= tolerance
    rows, cols = linear_sum_assignment((~within).astype(np.float64))
    return float(within[rows, cols].sum() / len(final))


class _Corners:
    """The obstacle vertices a shortest path can bend at: convex corners (reflex ones never
    are) that are not strictly inside another obstacle, with unit vectors to their two
    polygon neighbours for the tangency test."""

    def __init__(self, obstacles: Obstacles) -> None:
        points, to_prev, to_next = [], [], []
        for verts in obstacles.vertices:
            v = verts[np.any(verts != np.roll(verts, -1, axis=0), axis=1)]  # drop repeats
            x, y = v[:, 0], v[:, 1]
            if np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y) < 0:
                v = v[::-1]  # counter-clockwise
            e_prev = np.roll(v, 1, axis=0) - v
            e_next = np.roll(v, -1, axis=0) - v
            e_prev /= np.linalg.norm(e_prev, axis=1, keepdims=True)
            e_next /= np.linalg.norm(e_next, axis=1, keepdims=True)
            # For CCW order a convex corner has cross(e_next, e_prev) > 0; keep near-flat ones.
            convex = _cross(e_next, e_prev) > -1e-12
            points.append(v[convex])
            to_prev.append(e_prev[convex])
            to_next.append(e_next[convex])
        if points:
            pts, prv, nxt = (np.concatenate(a) for a in (points, to_prev, to_next))
        else:
            pts = prv = nxt = np.zeros((0, 2))
        keep = obstacles.signed_distance(pts) > -1e-9 if len(pts) else np.zeros(0, dtype=bool)
        self.points, self._to_prev, self._to_next = pts[keep], prv[keep], nxt[keep]

    def __len__(self) -> int:
        return len(self.points)

    def tangent(self, corner: np.ndarray, other: np.ndarray) -> np.ndarray:
        """(K,) bool: the line from corner `corner[k]` to point `other[k]` (K, 2) leaves both
        polygon neighbours of the corner on one side (a shortest path can turn there)."""
        d = other - self.points[corner]
        norm = np.linalg.norm(d, axis=1, keepdims=True)
        d = np.divide(d, norm, out=np.zeros_like(d), where=norm > 0)
        side = _cross(d, self._to_prev[corner]) * _cross(d, self._to_next[corner])
        return side >= -1e-12  # lenient: an extra edge never breaks the bound, a lost one would


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _point_corner_distances(
    points: np.ndarray, corners: _Corners, obstacles: Obstacles
) -> np.ndarray:
    """(P, K) metres: |p - c| where corner c is visible from p and tangent to p-c, else inf."""
    p_idx, c_idx = np.meshgrid(np.arange(len(points)), np.arange(len(corners)), indexing="ij")
    p_idx, c_idx = p_idx.ravel(), c_idx.ravel()
    ok = corners.tangent(c_idx, points[p_idx])
    p_idx, c_idx = p_idx[ok], c_idx[ok]
    ok = ~obstacles.segments_blocked(points[p_idx], corners.points[c_idx])
    p_idx, c_idx = p_idx[ok], c_idx[ok]
    out = np.full((len(points), len(corners)), np.inf)
    out[p_idx, c_idx] = np.linalg.norm(points[p_idx] - corners.points[c_idx], axis=1)
    return out


def _min_plus(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(A, C): min over b of x[a, b] + y[b, c], for x (A, B) mostly inf, y (B, C).

    Only each row's finite entries of x take part (a corner sees few others), padded with
    inf to the widest row; rows go in blocks to bound memory.
    """
    finite = np.isfinite(x)
    width = max(1, int(finite.sum(axis=1).max()))
    cols = np.argsort(~finite, axis=1, kind="stable")[:, :width]
    vals = np.take_along_axis(x, cols, axis=1)
    out = np.empty((x.shape[0], y.shape[1]))
    rows = max(1, _MIN_PLUS_BLOCK // (width * y.shape[1]))
    for r in range(0, x.shape[0], rows):
        out[r : r + rows] = (vals[r : r + rows, :, None] + y[cols[r : r + rows]]).min(axis=1)
    return out


def walled(obstacles: Obstacles, bounds: tuple[float, float, float, float]) -> Obstacles:
    """`obstacles` plus a frame of four slabs just outside the workspace `bounds`
    (x_min, x_max, y_min, y_max), metres, so shortest paths stay inside it."""
    x0, x1, y0, y1 = bounds
    t = max(x1 - x0, y1 - y0)
    slabs = [((x0 - t, y0 - t), (x0, y1 + t)), ((x1, y0 - t), (x1 + t, y1 + t)),
             ((x0, y0 - t), (x1, y0)), ((x0, y1), (x1, y1 + t))]
    frame = [np.array([[a, b], [c, b], [c, d], [a, d]]) for (a, b), (c, d) in slabs]
    return Obstacles([*obstacles.vertices, *frame])


@dataclass
class Geodesics:
    """Exact shortest obstacle-avoiding paths from every start to every goal.

    Attributes:
        starts: (N, 2) metres. goals: (M, 2) metres.
        distance: (N, M) metres, inf where unreachable.
        direct: (N, M) bool, the straight segment is the shortest path.
        corners: (K, 2) metres, the visibility graph's nodes (convex obstacle corners).
        between: (K, K) metres, corner-to-corner shortest distances.
        predecessors: (K, K) int, `predecessors[a, b]` is the corner before b on the
            shortest path from corner a.
        start_corner: (N, K) metres, visible tangent start-to-corner distances, inf elsewhere.
        goal_corner: (M, K) metres, the same for the goals.
    """

    starts: np.ndarray
    goals: np.ndarray
    distance: np.ndarray
    direct: np.ndarray
    corners: np.ndarray
    between: np.ndarray
    predecessors: np.ndarray
    start_corner: np.ndarray
    goal_corner: np.ndarray

    def path(self, i: int, j: int) -> np.ndarray:
        """(V, 2) metres: a shortest path from `starts[i]` to `goals[j]`, both included.

        Raises ValueError if the goal is unreachable.
        """
        if not np.isfinite(self.distance[i, j]):
            raise ValueError(f"goal {j} cannot be reached from start {i}")
        if self.direct[i, j]:
            return np.stack([self.starts[i], self.goals[j]])
        first = np.flatnonzero(np.isfinite(self.start_corner[i]))
        total = (self.start_corner[i, first, None] + self.between[first]
                 + self.goal_corner[j][None])
        a, b = np.unravel_index(np.argmin(total), total.shape)
        a = first[a]
        chain = [b]
        while chain[-1] != a:
            chain.append(self.predecessors[a, chain[-1]])
        return np.vstack([self.starts[i], self.corners[chain[::-1]], self.goals[j]])


def geodesics(starts: np.ndarray, goals: np.ndarray, obstacles: Obstacles) -> Geodesics:
    """Exact shortest obstacle-avoiding paths from each start to each goal.

    Args:
        starts: (N, 2) metres. goals: (M, 2) metres. obstacles: the polygons, unshrunk (paths
            may touch boundaries, so for robot centres these are true lower bounds); pass
            `walled(obstacles, bounds)` to keep paths inside a workspace.

    Visibility graph on the convex obstacle corners, with only edges tangent at both ends
    (a shortest path bends only there); corner-to-corner distances by Dijkstra, then
    start -> corner -> ... -> corner -> goal as two min-plus products, or the straight line
    where it is free.
    """
    starts = np.asarray(starts, dtype=np.float64).reshape(-1, 2)
    goals = np.asarray(goals, dtype=np.float64).reshape(-1, 2)
    corners = _Corners(obstacles)
    k = len(corners)
    via = np.full((len(starts), len(goals)), np.inf)
    between = np.zeros((k, k))
    predecessors = np.zeros((k, k), dtype=np.int32)
    start_corner, goal_corner = np.zeros((len(starts), k)), np.zeros((len(goals), k))
    if k:
        i, j = np.triu_indices(k, 1)
        ok = corners.tangent(i, corners.points[j]) & corners.tangent(j, corners.points[i])
        i, j = i[ok], j[ok]
        ok = ~obstacles.segments_blocked(corners.points[i], corners.points[j])
        i, j = i[ok], j[ok]
        weights = np.full((k, k), np.inf)
        weights[i, j] = np.linalg.norm(corners.points[i] - corners.points[j], axis=1)
        # Dense input with inf as "no edge" keeps zero-length edges (touching polygons).
        between, predecessors = dijkstra(csgraph_from_dense(weights, null_value=np.inf),
                                         directed=False, return_predecessors=True)
        start_corner = _point_corner_distances(starts, corners, obstacles)
        goal_corner = _point_corner_distances(goals, corners, obstacles)
        via = _min_plus(start_corner, _min_plus(goal_corner, between).T)
    straight = np.linalg.norm(starts[:, None] - goals[None], axis=2)
    si, gi = np.nonzero(straight < via)  # elsewhere a corner path is as short anyway
    free = ~obstacles.segments_blocked(starts[si], goals[gi])
    direct = np.zeros(via.shape, dtype=bool)
    direct[si[free], gi[free]] = True
    via[direct] = straight[direct]
    return Geodesics(starts=starts, goals=goals, distance=via, direct=direct,
                     corners=corners.points, between=between, predecessors=predecessors,
                     start_corner=start_corner, goal_corner=goal_corner)


def geodesic_distances(starts: np.ndarray, goals: np.ndarray, obstacles: Obstacles) -> np.ndarray:
    """(N, M) metres: `geodesics(starts, goals, obstacles).distance`."""
    return geodesics(starts, goals, obstacles).distance


def optimal_assignment(distance: np.ndarray) -> np.ndarray:
    """(N,) int: the goal (column) of each start (row) of `distance` (N, M), M >= N, metres,
    minimising the total. Raises ValueError if every assignment has infinite length."""
    if distance.shape[0] > distance.shape[1]:
        raise ValueError(f"{distance.shape[0]} starts but only {distance.shape[1]} goals")
    try:
        rows, cols = linear_sum_assignment(distance)
    except ValueError as err:
        msg = "no assignment of starts to goals has finite length (a point inside an obstacle?)"
        raise ValueError(msg) from err
    return cols[np.argsort(rows)]


def lower_bound_path_length(starts: np.ndarray, goals: np.ndarray, obstacles: Obstacles) -> float:
    """Mean over robots, metres, of the optimal assignment of starts (N, 2) to distinct goals
    (M, 2), M >= N, under `geodesic_distances`: no planner's mean path length can be lower.

    Uses the unshrunk polygons, so it is a true lower bound for robot centres (which must
    in fact keep a radius away). Raises ValueError if no assignment has finite length.
    """
    dist = geodesic_distances(starts, goals, obstacles)
    return float(dist[np.arange(len(dist)), optimal_assignment(dist)].mean())


def compute_metrics(
    trajectories: np.ndarray,
    radius: float,
    obstacles: Obstacles,
    starts: np.ndarray,
    goals: np.ndarray,
    bounds: tuple[float, float, float, float] | None = None,
    tolerance: float | None = None,
    path_deadband: float = 0.0,
) -> dict:
    """The metrics of design.md section 3 that a run's trajectories determine.

    Args:
        trajectories: (N, T, 2) float64 executed robot positions, metres, finite.
        radius: robot radius, metres.
        obstacles: exact obstacle polygons.
        starts: (N, 2) scenario start points, metres. goals: (M, 2) goal points, metres.
        bounds: the workspace (x_min, x_max, y_min, y_max), metres: geodesics for the lower
            bound stay inside it. None lets them leave it.
        tolerance: success tolerance in metres; default `max(radius, 0.1)`: the robot's
            footprint covers its goal point, with a floor for tiny robots.
        path_deadband: metres, `path_lengths`' hysteresis for measured positions (0 for
            simulated ones).

    Returns:
        `robots`, `mean_path_length_m`, `lower_bound_path_length_m`,
        `min_obstacle_distance_m` (None without obstacles), `min_robot_distance_m` (None for
        one robot), `robot_obstacle_collisions`, `robot_robot_collisions`, `success_rate` as
        plain Python numbers; the other `METRIC_KEYS` are the caller's.
    """
    traj = _check_trajectories(trajectories)
    if tolerance is None:
        tolerance = max(radius, MIN_SUCCESS_TOLERANCE)
    min_obstacle, collided = obstacle_clearance(traj, obstacles, radius)
    min_robot, pairs = robot_separation(traj, radius)
    return {
        "robots": int(traj.shape[0]),
        "mean_path_length_m": float(path_lengths(traj, path_deadband).mean()),
        "lower_bound_path_length_m": lower_bound_path_length(
            starts, goals, obstacles if bounds is None else walled(obstacles, bounds)),
        "min_obstacle_distance_m": None if math.isinf(min_obstacle) else min_obstacle,
        "min_robot_distance_m": None if math.isinf(min_robot) else min_robot,
        "robot_obstacle_collisions": int(collided.sum()),
        "robot_robot_collisions": int(len(pairs)),
        "success_rate": success_rate(traj[:, -1], goals, tolerance),
    }
