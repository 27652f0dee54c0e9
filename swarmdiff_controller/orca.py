"""Optimal Reciprocal Collision Avoidance (van den Berg, Guy, Lin, Manocha, ISRR 2011).

`orca_halfplanes` builds, for each (robot, neighbour) pair, the ORCA half-plane of
velocities that keeps the pair collision-free for `time_horizon` seconds when both take
their share of the avoidance; it follows RVO2's `Agent::computeNewVelocity` line by line,
vectorised over pairs. The half-planes are linear constraints `n . v <= b` on the robot's
velocity (m/s) and feed the MPC. `orca_velocity` is RVO2's 2-D linear program: the
velocity closest to a preferred one inside every half-plane and the speed disc, or, when
they do not intersect, the one that violates them least (used by tests and the ORCA-only
baseline).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from swarmdiff_controller.halfplanes import HalfPlanes

_EPS = 1e-9


@dataclass(frozen=True)
class OrcaConfig:
    """ORCA parameters.

    Attributes:
        radius: robot radius plus safety margin [m]; pairs keep 2 * radius apart.
        time_horizon: how long computed velocities stay collision-free [s].
        time_step: control period [s]; sets the response when already overlapping.
        max_speed: speed limit for `orca_velocity` [m/s].
        neighbour_range: neighbours farther than this (centre to centre) are ignored [m].
        max_neighbours: at most this many nearest neighbours are considered.
        responsibility: share of the avoidance this robot takes (0.5: reciprocal).
    """

    radius: float = 0.25
    time_horizon: float = 2.0
    time_step: float = 0.1
    max_speed: float = 1.0
    neighbour_range: float = 4.0
    max_neighbours: int = 8
    responsibility: float = 0.5


def select_neighbours(position: np.ndarray, others: np.ndarray, config: OrcaConfig) -> np.ndarray:
    """Indices into others (K, 2) of the nearest `max_neighbours` within `neighbour_range`.

    Args:
        position: (2,) metres.
        others: (K, 2) metres, other robots' positions (the robot itself excluded).
    Returns:
        (k,) int indices, nearest first, k <= max_neighbours.
    """
    d2 = np.sum((others - position) ** 2, axis=1)
    near = np.flatnonzero(d2 <= config.neighbour_range**2)
    if len(near) > config.max_neighbours:
        near = near[np.argpartition(d2[near], config.max_neighbours - 1)[: config.max_neighbours]]
    return near[np.argsort(d2[near])]


def orca_halfplanes(
    position: np.ndarray,
    velocity: np.ndarray,
    other_positions: np.ndarray,
    other_velocities: np.ndarray,
    config: OrcaConfig,
) -> HalfPlanes:
    """ORCA half-planes `n . v <= b` on the velocity of a robot, one per neighbour.

    All arguments broadcast along the leading axis, so one robot against K neighbours
    ((2,) with (K, 2)) and P (robot, neighbour) pairs ((P, 2) throughout) both work.

    Args:
        position: (..., 2) metres.
        velocity: (..., 2) m/s, the robot's current velocity.
        other_positions: (..., 2) metres.
        other_velocities: (..., 2) m/s.
    Returns:
        HalfPlanes with unit normals (P, 2) and offsets (P,) in m/s.
    """
    rel_pos = np.atleast_2d(np.asarray(other_positions) - position)
    rel_vel = np.atleast_2d(velocity - np.asarray(other_velocities))
    rel_pos, rel_vel = np.broadcast_arrays(rel_pos, rel_vel)
    vel = np.asarray(velocity, dtype=np.float64)
    # Components as separate arrays: a few dozen ufuncs on (P,) arrays, no reductions.
    px, py = rel_pos[:, 0], rel_pos[:, 1]
    rvx, rvy = rel_vel[:, 0], rel_vel[:, 1]
    r = 2.0 * config.radius
    r_sq = r * r
    dist_sq = px * px + py * py
    overlapping = dist_sq <= r_sq
    # Cut-off centre: the VO apex scaled by the horizon, or by one step when overlapping.
    inv_t = np.where(overlapping, 1.0 / config.time_step, 1.0 / config.time_horizon)
    wx, wy = rvx - inv_t * px, rvy - inv_t * py
    w_len_sq = wx * wx + wy * wy
    dot1 = wx * px + wy * py
    on_cutoff = overlapping | ((dot1 < 0.0) & (dot1 * dot1 > r_sq * w_len_sq))

    # Projection on the cut-off circle.
    w_len = np.sqrt(w_len_sq)
    degenerate = w_len <= _EPS  # same place, same velocity: any direction will do
    inv_w = 1.0 / np.maximum(w_len, _EPS)
    uwx = np.where(degenerate, 1.0, wx * inv_w)
    uwy = np.where(degenerate, 0.0, wy * inv_w)
    cut_len = r * inv_t - w_len

    # Projection on the nearer leg of the cone (sign +1: left leg, -1: right leg).
    leg = np.sqrt(np.maximum(dist_sq - r_sq, 0.0))
    inv_d = 1.0 / np.maximum(dist_sq, _EPS)
    sign = np.where(px * wy - py * wx > 0.0, 1.0, -1.0)
    lx = (sign * px * leg - py * r) * inv_d
    ly = (px * r + sign * py * leg) * inv_d
    dot2 = rvx * lx + rvy * ly

    dx = np.where(on_cutoff, uwy, lx)
    dy = np.where(on_cutoff, -uwx, ly)
    ux = np.where(on_cutoff, cut_len * uwx, dot2 * lx - rvx)
    uy = np.where(on_cutoff, cut_len * uwy, dot2 * ly - rvy)
    point_x = vel[..., 0] + config.responsibility * ux
    point_y = vel[..., 1] + config.responsibility * uy
    # Allowed side is left of the line direction d: det(d, v - p) >= 0, i.e.
    # (d_y, -d_x) . v <= (d_y, -d_x) . p
    return HalfPlanes(np.stack([dy, -dx], axis=1), dy * point_x - dx * point_y)


def _det(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def _lp1(
    points: np.ndarray,
    dirs: np.ndarray,
    line: int,
    radius: float,
    opt: np.ndarray,
    direction_opt: bool,
) -> np.ndarray | None:
    """Optimum on line `line` subject to lines before it and the disc; None if infeasible."""
    p, d = points[line], dirs[line]
    dot = float(p @ d)
    disc = dot * dot + radius * radius - float(p @ p)
    if disc < 0.0:
        return None
    sq = np.sqrt(disc)
    t_left, t_right = -dot - sq, -dot + sq
    for i in range(line):
        denom = _det(d, dirs[i])
        numer = _det(dirs[i], p - points[i])
        if abs(denom) <= _EPS:
            if numer < 0.0:
                return None
            continue
        t = numer / denom
        if denom >= 0.0:
            t_right = min(t_right, t)
        else:
            t_left = max(t_left, t)
        if t_left > t_right:
            return None
    if direction_opt:
        t = t_right if float(opt @ d) > 0.0 else t_left
    else:
        t = min(max(float(d @ (opt - p)), t_left), t_right)
    return p + t * d


def _lp2(
    points: np.ndarray, dirs: np.ndarray, radius: float, opt: np.ndarray, direction_opt: bool
) -> tuple[int, np.ndarray]:
    """RVO2 linearProgram2: (index of the first line that could not be met, or M; result)."""
    if direction_opt:
        result = opt * radius
    elif float(opt @ opt) > radius * radius:
        result = opt / np.linalg.norm(opt) * radius
    else:
        result = opt.copy()
    for i in range(len(points)):
        if _det(dirs[i], points[i] - result) > 0.0:
            candidate = _lp1(points, dirs, i, radius, opt, direction_opt)
            if candidate is None:
                return i, result
            result = candidate
    return len(points), result


def _lp3(
    points: np.ndarray, dirs: np.ndarray, begin: int, radius: float, result: np.ndarray
) -> np.ndarray:
    """RVO2 linearProgram3: minimise the largest violation of lines begin.. (no fixed lines)."""
    distance = 0.0
    for i in range(begin, len(points)):
        if _det(dirs[i], points[i] - result) <= distance:
            continue
        proj_p, proj_d = [], []
        for j in range(i):
            det = _det(dirs[i], dirs[j])
            if abs(det) <= _EPS:
                if float(dirs[i] @ dirs[j]) > 0.0:
                    continue
                point = 0.5 * (points[i] + points[j])
            else:
                point = points[i] + (_det(dirs[j], points[i] - points[j]) / det) * dirs[i]
            d = dirs[j] - dirs[i]
            proj_p.append(point)
            proj_d.append(d / np.linalg.norm(d))
        pp = np.array(proj_p).reshape(-1, 2)
        pd = np.array(proj_d).reshape(-1, 2)
        fail, candidate = _lp2(pp, pd, radius, np.array([-dirs[i][1], dirs[i][0]]), True)
        if fail == len(pp):
            result = candidate
        distance = _det(dirs[i], points[i] - result)
    return result


def orca_velocity(
    halfplanes: HalfPlanes, preferred_velocity: np.ndarray, max_speed: float
) -> np.ndarray:
    """Velocity (2,) [m/s] closest to preferred_velocity (2,) with n . v <= b and |v| <= max_speed.

    If the half-planes and the disc do not intersect, returns the velocity of the disc
    that minimises the largest violation (RVO2's linearProgram3).
    """
    norms = np.linalg.norm(halfplanes.normals, axis=1, keepdims=True)
    normals = halfplanes.normals / norms
    offsets = halfplanes.offsets / norms[:, 0]
    # Line form of RVO2: direction with the allowed side on its left, point on the line.
    dirs = np.stack([-normals[:, 1], normals[:, 0]], axis=1)
    points = normals * offsets[:, None]
    preferred = np.asarray(preferred_velocity, dtype=np.float64)
    fail, result = _lp2(points, dirs, max_speed, preferred, False)
    if fail < len(points):
        result = _lp3(points, dirs, fail, max_speed, result)
    return result
