"""Car landings: the end of each reference as a turn and a straight into the goal point.

Density control blends each robot's goal offset in over the last states, a curve a
point robot follows but a car often cannot: a sideways jog of 0.2 m within a metre, as
into a goal row beside the lane the cars come along, needs a tighter turn than an R550
has (0.66 m), and a car that arrives beside its goal point between parked neighbours
cannot manoeuvre back (measured: 1 to 5 of 10 cars stop 0.1-0.35 m off, sideways, in
the lab scenes). Here a car's last metres are replaced, where that is clear of the walls
and of the cars already parked, by the shortest path of one arc (at least the car's
turning radius, tangent to its reference) and one straight segment ending on the goal
point: the car arrives on a straight line, whatever heading that leaves it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from swarmdiff_planner.geometry import along, arc_lengths

# Reference arc length [m] before the end from which a landing is tried, shortest first.
SPLICE_DISTANCES = (0.5, 0.75, 1.0, 1.5, 2.0, 2.5, 3.0)
_SAMPLE = 0.02  # m between the points of a landing path


def turn_and_straight(pose: np.ndarray, goal: np.ndarray, radius: float) -> np.ndarray | None:
    """Shortest path (M, 2) [m] from `pose` (3,) `[x, y, yaw]` to the point `goal` (2,):
    an arc of `radius` [m] left or right, tangent to the heading and under half a turn,
    then a straight segment to the goal; None if the goal lies inside both circles."""
    heading = np.array([np.cos(pose[2]), np.sin(pose[2])])
    left = np.array([-heading[1], heading[0]])
    best, best_length = None, np.inf
    for side in (1.0, -1.0):
        centre = pose[:2] + side * radius * left
        to_goal = goal - centre
        d = float(np.hypot(*to_goal))
        if d <= radius * (1.0 + 1e-9):
            continue
        start = np.arctan2(*(pose[:2] - centre)[::-1])
        tangent = np.arctan2(to_goal[1], to_goal[0]) - side * np.arccos(radius / d)
        sweep = (side * (tangent - start)) % (2.0 * np.pi)
        if sweep > np.pi:
            continue
        straight = np.sqrt(d * d - radius * radius)
        length = radius * sweep + straight
        if length < best_length:
            count = max(int(radius * sweep / _SAMPLE), 1) + 1
            angles = start + side * np.linspace(0.0, sweep, count)
            arc = centre + radius * np.column_stack([np.cos(angles), np.sin(angles)])
            u = np.linspace(0.0, 1.0, max(int(straight / _SAMPLE), 1) + 1)[1:, None]
            best, best_length = np.concatenate([arc, arc[-1] + u * (goal - arc[-1])]), length
    return best


def arc_landings(ref: np.ndarray, times: np.ndarray, radius: float, speed: float,
                 clearance: Callable[[np.ndarray], np.ndarray], wall_clearance: float,
                 robot_clearance: float, park_slack: float) -> tuple[np.ndarray, np.ndarray]:
    """References with car landings (module docstring).

    ref (N, H, 2) [m] at times (H,) [s], each robot ending on its goal point. For each
    robot, from the nearest `SPLICE_DISTANCES` before its end on, the first landing
    (`turn_and_straight` at `radius`) whose points keep `wall_clearance` [m] by
    `clearance` (points (M, 2) -> distances (M,) [m]) and `robot_clearance` [m] from the
    goal points whose robots park before it passes them (`park_slack` [s] earlier)
    replaces the reference from there, at `speed` [m/s] (braking is left to
    `density.braked`). Robots with no such landing keep theirs. Returns positions
    (N, H', 2) on times (H',): the same axis, extended at its last step if a landing ends
    later than the reference.
    """
    hop = np.linalg.norm(np.diff(ref, axis=1), axis=-1)  # (N, H-1)
    travelled = np.concatenate([np.zeros((len(ref), 1)), np.cumsum(hop, axis=1)], axis=1)
    goals = ref[:, -1]
    moving = hop > 1e-9
    parked_at = times[np.where(moving.any(axis=1),
                               len(times) - 1 - np.argmax(moving[:, ::-1], axis=1), 0)]
    landings: list[tuple[int, int, np.ndarray, np.ndarray]] = []  # robot, splice, path, s
    for i in range(len(ref)):
        for distance in SPLICE_DISTANCES:
            k = int(np.searchsorted(travelled[i], travelled[i, -1] - distance))
            behind = np.flatnonzero(moving[i, :k])
            if k == 0 or len(behind) == 0:
                break
            j = behind[-1]  # the last hop into the splice point: its heading
            step = ref[i, j + 1] - ref[i, j]
            path = turn_and_straight(np.r_[ref[i, k], np.arctan2(step[1], step[0])],
                                     goals[i], radius)
            if path is None:
                continue
            length = arc_lengths(path)
            when = times[k] + length / speed
            others = np.linalg.norm(path[:, None] - goals[None], axis=-1)  # (M, N)
            others[:, i] = np.inf
            blocked = (others < robot_clearance) & (
                parked_at[None] < when[:, None] + park_slack)
            if np.all(clearance(path) >= wall_clearance) and not blocked.any():
                landings.append((i, k, path, length))
                break
    if not landings:
        return ref, times
    out_times = extended(times, max(times[k] + length[-1] / speed for _, k, _, length in landings))
    out = held(ref, len(out_times))
    for i, k, path, length in landings:
        s = np.clip((out_times[k:] - times[k]) * speed, 0.0, length[-1])
        out[i, k:] = along(path, length, s)
    return out, out_times


def extended(times: np.ndarray, end: float) -> np.ndarray:
    """times (H,) [s], continued at their last step until they reach `end` [s]."""
    last = times[-1] - times[-2]
    extra = np.arange(1, int(np.ceil((end - times[-1]) / last - 1e-9)) + 1)
    return np.r_[times, times[-1] + last * extra]


def held(ref: np.ndarray, length: int) -> np.ndarray:
    """ref (N, H, 2), each robot held at its last point up to `length` >= H states."""
    return np.concatenate([ref, np.repeat(ref[:, -1:], length - ref.shape[1], axis=1)], axis=1)
