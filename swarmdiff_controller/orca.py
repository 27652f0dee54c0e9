"""Optimal Reciprocal Collision Avoidance (van den Berg, Guy, Lin, Manocha, ISRR 2011).

`orca_halfplanes` builds, for each (robot, neighbour) pair, the ORCA half-plane of
velocities that keeps the pair collision-free for `time_horizon` seconds when both take
their share of the avoidance; it follows RVO2's `Agent::computeNewVelocity` line by line,
vectorised over pairs. The half-planes are linear constraints `n . v <= b` on the robot's
velocity (m/s) and feed the MPC. `orca_velocity` is RVO2's 2-D linear program: the
velocity closest to a preferred one inside every half-plane and the speed disc, or, when
they do not intersect, the one that violates them least (used by tests and the ORCA-only
baseline); `relax_to_feasible` loosens a set that no reachable velocity satisfies by the
least violation, in the spirit of RVO2's fallback.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from swarmdiff_controller.halfplanes import HalfPlanes, complex_xy

_EPS = 1e-9
_TO_COMPLEX = np.array([1.0, 1j])


@dataclass(frozen=True)
class OrcaConfig:
    """ORCA parameters.

    Attributes:
        radius: robot radius plus safety margin [m]; pairs keep 2 * radius apart.
        time_horizon: how long computed velocities stay collision-free [s].
        time_step: control period [s]; sets the response when already overlapping.
        max_speed: radius of the velocity disc of `orca_velocity` [m/s].
        neighbour_range: neighbours farther than this (centre to centre) are ignored [m].
        max_neighbours: at most this many nearest neighbours are considered.
        responsibility: share of the avoidance this robot takes (0.5: reciprocal).
        side_bias: a relative velocity inside the velocity obstacle and within this share
            of the cone's half-angle left of its axis is projected on the right leg, not the
            nearer left one: both robots of a near head-on pair keep right (0: RVO2).
    """

    radius: float = 0.25
    time_horizon: float = 2.0
    time_step: float = 0.1
    max_speed: float = 1.0
    neighbour_range: float = 4.0
    max_neighbours: int = 8
    responsibility: float = 0.5
    side_bias: float = 0.5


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
    # Vectors as complex numbers x + iy: dot(a, b) = Re(a conj(b)), det(a, b) =
    # Im(conj(a) b), rotation by -90 degrees = multiplication by -1j. Few numpy calls.
    rel_pos = np.atleast_1d((np.asarray(other_positions) - position) @ _TO_COMPLEX)
    rel_vel = np.atleast_1d((velocity - np.asarray(other_velocities)) @ _TO_COMPLEX)
    r = 2.0 * config.radius
    r_sq = r * r
    dist_sq = rel_pos.real**2 + rel_pos.imag**2
    overlapping = dist_sq <= r_sq
    # Cut-off centre: the VO apex scaled by the horizon, or by one step when overlapping.
    inv_t = np.where(overlapping, 1.0 / config.time_step, 1.0 / config.time_horizon)
    w = rel_vel - inv_t * rel_pos
    w_len = np.abs(w)
    dot1 = (w * rel_pos.conj()).real
    on_cutoff = overlapping | ((dot1 < 0.0) & (dot1 * dot1 > r_sq * w_len * w_len))

    # Projection on the cut-off circle (w = 0: same place, same velocity; any direction).
    unit_w = np.where(w_len > _EPS, w / np.maximum(w_len, _EPS), 1.0)
    u_cut = (r * inv_t - w_len) * unit_w

    # Projection on the nearer leg of the cone, sign +1 left, -1 right:
    # leg direction = sign * rel_pos * (leg + i sign r) / |rel_pos|^2.
    leg = np.sqrt(np.maximum(dist_sq - r_sq, 0.0))
    # Right-hand rule: the leg test sees the neighbour turned counter-clockwise by a share
    # of the cone's half-angle, so a near head-on pair (both see the same) keeps right.
    half_angle = np.arcsin(np.minimum(r / np.sqrt(np.maximum(dist_sq, r_sq)), 1.0))
    turned = rel_pos * np.exp(1j * config.side_bias * half_angle)
    sign = np.where((turned.conj() * w).imag > 0.0, 1.0, -1.0)
    leg_dir = sign * rel_pos * (leg + 1j * sign * r) / np.maximum(dist_sq, _EPS)
    u_leg = (rel_vel * leg_dir.conj()).real * leg_dir - rel_vel

    direction = np.where(on_cutoff, -1j * unit_w, leg_dir)
    point = (np.asarray(velocity) @ _TO_COMPLEX) + config.responsibility * np.where(
        on_cutoff, u_cut, u_leg
    )
    # Allowed side is left of the line direction d: det(d, v - p) >= 0, i.e. n . v <= n . p
    # with n = d rotated by -90 degrees.
    normal = -1j * direction
    return HalfPlanes(complex_xy(normal), (normal * point.conj()).real)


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


def relax_to_feasible(halfplanes: HalfPlanes, candidates: np.ndarray) -> HalfPlanes:
    """Half-planes loosened by the least amount that makes one of the candidates feasible.

    The idea of RVO2's linearProgram3 for half-planes that no velocity satisfies: every
    offset moves out by the smallest largest-violation over the candidate velocities, so
    the robots share the unavoidable violation evenly. Candidates should be the velocities
    the robot can actually reach next (for a car: speeds along its heading). Unchanged
    when a candidate is feasible. Unit normals are assumed (as `orca_halfplanes` makes).

    Args:
        halfplanes: (M,) half-planes on the velocity [m/s].
        candidates: (S, 2) velocities [m/s].
    """
    if len(halfplanes) == 0:
        return halfplanes
    excess = float(halfplanes.violation(candidates).min())
    if excess <= 0.0:
        return halfplanes
    return HalfPlanes(halfplanes.normals, halfplanes.offsets + excess)
