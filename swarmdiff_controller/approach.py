"""Final approach of a car-like robot to a goal point: a path it can drive.

An Ackermann robot cannot move sideways: a goal point inside one of its turning circles
is out of reach forwards, and a short-horizon MPC that tracks the point directly stops
beside it (measured in the lab scenes: 0.12 m off, a 0.1 m tolerance). Once its
reference has come to rest near the robot, the controller tracks this path instead:
the cheapest of "straight move (forward or reverse, possibly none), then an arc of the
approach radius, then a straight line to the goal" (Dubins' CS path to a point with a
free final heading, driven forwards or backwards), with a cusp and reversing
penalised. The path may end anywhere within `tolerance` of the goal: a goal just behind
a car and a little to the side is then reached by reversing straight, not by a shuffle
of centimetre moves forth and back. Written here: scipy has no path planner, and
Reeds-Shepp libraries need a final heading. All candidates are scored at once in closed
form.

Frames: poses `[x, y, yaw]` (metres, rad) in the world; the candidates are scored in
the robot's frame (x ahead, y left).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

# Spacing of the geometric path's points [m] (the MPC samples it by arc length).
_RESOLUTION = 0.01


@dataclass(frozen=True)
class ApproachConfig:
    """Parameters of the final approach.

    Attributes:
        radius: turning radius of the path's arc [m]; above the robot's smallest so that
            the tracking MPC keeps steering authority.
        tolerance: the path ends at the goal or at one of 8 points this far [m] around it.
        speed: forward speed along the path [m/s]; reverse_speed: backwards [m/s].
        accel: acceleration along the path and braking into a cusp and the goal [m/s^2].
        reverse_weight: each metre driven backwards counts this much.
        cusp_penalty: each change of direction (including against the robot's current
            motion) counts as this many metres.
        max_straight: longest straight first move considered [m].
        min_speed: lowest speed of the profile away from a stop [m/s] (no stall short of
            a cusp or the goal).
    """

    radius: float
    tolerance: float = 0.04
    speed: float = 0.4
    reverse_speed: float = 0.3
    accel: float = 0.5
    reverse_weight: float = 1.5
    cusp_penalty: float = 0.3
    max_straight: float = 1.0
    min_speed: float = 0.05


def _cs_turn(goal: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Turn [rad] of the arc and length [m] of the straight of the forward
    arc-then-straight path from the origin heading +x to goal points (..., 2) [m] (arc on
    the goal's side); the length is NaN where a goal lies inside that turning circle."""
    x, y = goal[..., 0], np.abs(goal[..., 1])
    dy = y - radius
    d = np.hypot(x, dy)
    tangent = np.arctan2(dy, x) - np.arccos(np.clip(radius / np.maximum(d, 1e-12), -1.0, 1.0))
    turn = np.mod(tangent + 0.5 * np.pi, 2.0 * np.pi)
    # A goal straight ahead gives a turn of 2 pi - epsilon by rounding: no turn.
    turn = np.where(turn > 2.0 * np.pi - 1e-9, 0.0, turn)
    straight = np.sqrt(np.maximum(d * d - radius * radius, 0.0))
    return turn, np.where(d < radius * (1.0 - 1e-9), np.nan, straight)


def cs_length(goal: np.ndarray, radius: float) -> np.ndarray:
    """Length [m] of the forward arc-then-straight path from the origin heading +x to
    goal points (..., 2) [m] with a turning radius [m]; inf where a goal lies inside the
    turning circle on its side (out of reach forwards). Returns (...) float64."""
    turn, straight = _cs_turn(goal, radius)
    return np.where(np.isnan(straight), np.inf, radius * turn + straight)


def _cs_points(goal: np.ndarray, radius: float) -> np.ndarray:
    """Points (M, 2) [m] of the forward arc-then-straight path from the origin heading +x
    to goal (2,) [m], every _RESOLUTION metres, the goal last (robot frame)."""
    side = 1.0 if goal[1] >= 0.0 else -1.0
    end = np.array([goal[0], side * goal[1]])
    turn = float(_cs_turn(end, radius)[0])
    phi = np.linspace(0.0, turn, max(int(np.ceil(radius * turn / _RESOLUTION)), 1) + 1)
    arc = np.column_stack([radius * np.sin(phi), radius * (1.0 - np.cos(phi))])
    straight = float(np.linalg.norm(end - arc[-1]))
    line = np.linspace(arc[-1], end, max(int(np.ceil(straight / _RESOLUTION)), 1) + 1)
    points = np.concatenate([arc, line[1:]])
    return points * np.array([1.0, side])


@dataclass(frozen=True)
class ApproachPath:
    """A geometric approach path in the world frame.

    Attributes:
        points: (M, 2) float64 positions [m], the robot's position first, the goal last.
        direction: (M - 1,) +1 (forwards) or -1 (backwards) for each piece between points.
    """

    points: np.ndarray
    direction: np.ndarray

    @property
    def first_direction(self) -> float:
        """+1 or -1: how the path starts."""
        return float(self.direction[0]) if len(self.direction) else 1.0


def _first_moves(config: ApproachConfig) -> tuple[np.ndarray, np.ndarray]:
    """Signed lengths (S,) [m] and curvatures (S,) [1/m] of the first moves: straight
    (the zero-length move among them) and both arcs of the approach radius, forwards and
    backwards, every _RESOLUTION * 5 m up to max_straight."""
    n_side = int(round(config.max_straight / (5 * _RESOLUTION)))
    s = np.linspace(-config.max_straight, config.max_straight, 2 * n_side + 1)
    s = s[s != 0.0]
    kappa = np.array([0.0, 1.0, -1.0]) / config.radius
    return np.concatenate([[0.0], np.tile(s, 3)]), np.concatenate([[0.0], np.repeat(kappa, len(s))])


def _move_end(s: np.ndarray, kappa: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position (..., 2) [m] and heading (...) [rad] after moving s [m] at curvature
    kappa [1/m] from the origin heading +x."""
    theta = kappa * s
    safe = np.where(kappa == 0.0, 1.0, kappa)
    x = np.where(kappa == 0.0, s, np.sin(theta) / safe)
    y = np.where(kappa == 0.0, 0.0, (1.0 - np.cos(theta)) / safe)
    return np.stack([x, y], axis=-1), theta


def _move_points(s: float, kappa: float) -> np.ndarray:
    """Points (M, 2) [m] of the first move from the origin, every _RESOLUTION metres."""
    u = np.linspace(0.0, s, int(np.ceil(abs(s) / _RESOLUTION)) + 1)
    return _move_end(u, np.full_like(u, kappa))[0]


def plan_approach(
    pose: np.ndarray, goal: np.ndarray, config: ApproachConfig, moving: float = 0.0,
    free: Callable[[np.ndarray], bool] | None = None,
) -> ApproachPath:
    """The cheapest approach path from pose (3,) `[x, y, yaw]` to goal (2,) [m].

    Candidates: a first move s in [-max_straight, max_straight] (every _RESOLUTION * 5 m)
    straight or along an arc of the approach radius, then a forward or a backward
    arc-then-straight path to the goal or to a point `tolerance` around it. Cost: metres,
    backwards ones times reverse_weight, plus cusp_penalty per change of direction;
    `moving` (+1 forwards, -1 backwards, 0 at rest) is the robot's current motion, which a
    first move against it counts as a cusp. The first move is straight; only with `free`
    (world points (M, 2) [m] -> whether a robot centred on every one of them is clear of
    the cars and walls around: a test of each point, so one of part of a path decides for
    every path through that part), where none of the `_CHECKED` cheapest such paths stays
    free, may it be an arc: the cheapest free path wins, else the cheapest straight-first
    one (the MPC's constraints then hold the robot back). A short arc backwards, then
    forwards, shifts a car sideways in the little room parked neighbours leave it, where
    the straight move a path with one arc needs does not fit.
    """
    c = config
    heading = np.array([np.cos(pose[2]), np.sin(pose[2])])
    left = np.array([-heading[1], heading[0]])
    rel = np.asarray(goal, dtype=np.float64) - pose[:2]
    angles = np.linspace(0.0, 2.0 * np.pi, 8, endpoint=False)
    around = c.tolerance * np.column_stack([np.cos(angles), np.sin(angles)])
    targets = np.concatenate([[rel], rel + around]) @ np.stack([heading, left]).T  # (T, 2)
    s, kappa = _first_moves(c)
    end, theta = _move_end(s, kappa)                                      # (S, 2), (S,)
    cos, sin = np.cos(theta), np.sin(theta)
    d = targets[:, None] - end[None]                                      # (T, S, 2)
    after = np.stack([cos * d[..., 0] + sin * d[..., 1], -sin * d[..., 0] + cos * d[..., 1]],
                     axis=-1)                                             # first move's frame
    # Backwards: the forward path of a robot facing the other way (frame turned by pi).
    lengths = np.stack([cs_length(after, c.radius), cs_length(-after, c.radius)])  # (2, T, S)
    signs = np.array([1.0, -1.0])[:, None, None]
    weight = np.where(signs > 0, 1.0, c.reverse_weight)
    first = np.where(s == 0.0, signs, np.sign(s))  # direction of the first motion
    cost = (
        np.abs(s) * np.where(s < 0, c.reverse_weight, 1.0)
        + weight * lengths
        + c.cusp_penalty * ((s != 0.0) & (np.sign(s) != signs))
        + c.cusp_penalty * ((moving != 0.0) & (first != moving))
    )

    def to_world(local: np.ndarray) -> np.ndarray:
        return pose[:2] + local[:, :1] * heading + local[:, 1:] * left

    @functools.cache
    def first_move(j: int) -> np.ndarray:
        """Points (M, 2) [m] of first move j, robot frame."""
        return _move_points(float(s[j]), float(kappa[j]))

    def candidate(k: int, t: int, j: int) -> ApproachPath:
        """Direction k (0 forwards), target t, first move j as a path, world frame."""
        sign = 1.0 if k == 0 else -1.0
        rot = np.array([[np.cos(theta[j]), -np.sin(theta[j])],
                        [np.sin(theta[j]), np.cos(theta[j])]])
        rest = end[j] + (sign * _cs_points(sign * (rot.T @ (targets[t] - end[j])), c.radius)
                         ) @ rot.T
        if s[j] == 0.0:
            return ApproachPath(to_world(rest), np.full(len(rest) - 1, sign))
        move = first_move(j)
        return ApproachPath(to_world(np.concatenate([move, rest[1:]])), np.concatenate(
            [np.full(len(move) - 1, np.sign(s[j])), np.full(len(rest) - 1, sign)]))

    arc_first = np.broadcast_to(kappa != 0.0, cost.shape).ravel()
    flat_cost = cost.ravel()
    groups = (np.flatnonzero(~arc_first),
              np.flatnonzero(arc_first) if free is not None else np.zeros(0, dtype=int))
    cheapest = None
    first_free: dict[int, bool] = {}  # `free` of each first move's own points
    for group in groups:
        ranked = group[np.argsort(flat_cost[group], kind="stable")][:_CHECKED]
        for flat in ranked[np.isfinite(flat_cost[ranked])]:
            k, t, j = (int(i) for i in np.unravel_index(int(flat), cost.shape))
            if cheapest is not None and s[j] != 0.0:
                # A path whose first move is blocked is not free: skip building the rest.
                if j not in first_free:
                    first_free[j] = free(to_world(first_move(j)))
                if not first_free[j]:
                    continue
            path = candidate(k, t, j)
            cheapest = cheapest or path
            if free is None or free(path.points):
                return path
    if cheapest is None:
        raise ValueError("no approach path: every candidate has an infinite cost")
    return cheapest


_CHECKED = 64  # cheapest candidates tried against `free` before the cheapest is taken


def sample_path(
    path: ApproachPath, config: ApproachConfig, dt: float, start_speed: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """The path as a timed reference, to its end: positions (K + 1, 2) [m] every dt [s]
    from now (row 0: the path's start) and each step's direction (K,) (+1 / -1), at the
    configured speeds, accelerating at `accel` from start_speed [m/s] (along the first
    piece) and from rest after each cusp, braking at `accel` into each cusp and the end."""
    c = config
    seg = np.linalg.norm(np.diff(path.points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    # Arc length of each stop: the cusps (direction changes) and the end.
    change = np.flatnonzero(np.diff(path.direction) != 0) + 1
    stops = np.append(arc[change], arc[-1])
    s, v, out, dirs = 0.0, abs(start_speed), [0.0], []
    while s < arc[-1] - 1e-9:
        stop = float(stops[np.searchsorted(stops, s + 1e-9)])
        piece = min(int(np.searchsorted(arc, s + 1e-9)), len(seg)) - 1
        d = float(path.direction[piece])
        cap = c.speed if d > 0 else c.reverse_speed
        brake = np.sqrt(2.0 * c.accel * (stop - s))
        v = min(cap, v + c.accel * dt, max(brake, c.min_speed))
        s = min(s + v * dt, stop)
        v = 0.0 if s >= stop else v
        out.append(s)
        dirs.append(d)
    positions = np.column_stack([np.interp(out, arc, path.points[:, i]) for i in range(2)])
    return positions, np.array(dirs)
