"""Convex free-space polygons around a robot and its next reference segment.

One pass of IRIS-style half-plane inflation (Deits & Tedrake 2015) with the seed segment
itself in place of IRIS's ellipse: obstacle edges near the robot are sorted by their
distance to the seed; the nearest edge not yet excluded contributes the separating
half-plane at its closest point to the seed (for convex sets, the plane through the
closest point, normal to the closest-point pair, separates them), and every edge that
plane excludes is dropped. Working on edges (convex) rather than whole polygons makes
this exact for non-convex obstacles: a convex region that holds a point outside a simple
polygon and meets none of its edges cannot meet the polygon. A box around the robot
bounds the result, and obstacle half-planes are shrunk by the robot radius.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from swarmdiff_controller.halfplanes import HalfPlanes

_EPS = 1e-12


@dataclass(frozen=True)
class PolytopeConfig:
    """Free-space polygon parameters.

    Attributes:
        box_half_size: half side of the axis-aligned box around the robot bounding the
            polygon [m]; obstacles outside it are ignored. Should exceed the distance
            the robot covers over the MPC horizon.
        robot_radius: the obstacle half-planes are moved inwards by this [m].
    """

    box_half_size: float = 2.0
    robot_radius: float = 0.2


@dataclass(frozen=True)
class ObstacleEdges:
    """Every edge of a map's obstacle polygons, for fast nearby-edge queries.

    Attributes:
        starts: (E, 2) float64 metres, first end of each edge.
        ends: (E, 2) float64 metres, second end.
        inward: (E, 2) float64 unit normals pointing into the obstacle.
        lo: (E, 2) float64, lower corner of each edge's bounding box.
        hi: (E, 2) float64, upper corner.
    """

    starts: np.ndarray
    ends: np.ndarray
    inward: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def from_vertices(cls, polygons: Sequence[np.ndarray]) -> ObstacleEdges:
        """Edges of simple polygons given as (V_i, 2) vertex arrays (any orientation), metres.

        `Obstacles.vertices` from swarmdiff_planner.geometry is such a sequence.
        """
        starts, ends, inward = [], [], []
        for vertices in polygons:
            v = np.asarray(vertices, dtype=np.float64).reshape(-1, 2)
            nxt = np.roll(v, -1, axis=0)
            edge = nxt - v
            # Shoelace sign: counter-clockwise polygons have their interior on the left.
            ccw = np.sum(v[:, 0] * nxt[:, 1] - nxt[:, 0] * v[:, 1]) > 0.0
            left = np.stack([-edge[:, 1], edge[:, 0]], axis=1)
            left /= np.maximum(np.linalg.norm(left, axis=1, keepdims=True), _EPS)
            starts.append(v)
            ends.append(nxt)
            inward.append(left if ccw else -left)
        if not starts:
            empty = np.zeros((0, 2))
            return cls(empty, empty, empty, empty, empty)
        s, e = np.concatenate(starts), np.concatenate(ends)
        return cls(s, e, np.concatenate(inward), np.minimum(s, e), np.maximum(s, e))

    def __len__(self) -> int:
        return len(self.starts)


def _project(points: np.ndarray, a: np.ndarray, ab: np.ndarray) -> np.ndarray:
    """Closest points on segments a + t ab, t in [0, 1], to points; all (..., 2) broadcast."""
    t = ((points - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), _EPS)
    return a + np.clip(t, 0.0, 1.0)[..., None] * ab


def _closest_pairs(
    p0: np.ndarray, p1: np.ndarray, e0: np.ndarray, e1: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest points between the segment p0-p1 (2,) and edges e0-e1 (K, 2).

    Returns (segment points (K, 2), edge points (K, 2), distances (K,)); distance 0 where
    they cross.
    """
    d, e = p1 - p0, e1 - e0
    ends = np.stack([e0, e1])
    seg_ends = np.stack([p0, p1])[:, None, :]
    # Disjoint segments in the plane: one of the four endpoint projections is closest.
    seed = np.concatenate([np.broadcast_to(seg_ends, ends.shape), _project(ends, p0, d)])
    edge = np.concatenate([_project(seg_ends, e0, e), ends])
    diff = edge - seed
    dist_sq = (diff * diff).sum(-1)
    best = np.argmin(dist_sq, axis=0)
    cols = np.arange(len(e0))
    seed, edge = seed[best, cols], edge[best, cols]
    dist = np.sqrt(dist_sq[best, cols])
    # Crossing: the edge's ends on opposite sides of the segment and vice versa.
    side_e = d[0] * (ends[..., 1] - p0[1]) - d[1] * (ends[..., 0] - p0[0])
    side_s = e[:, 0] * (seg_ends[..., 1] - e0[:, 1]) - e[:, 1] * (seg_ends[..., 0] - e0[:, 0])
    dist[(side_e[0] * side_e[1] < 0.0) & (side_s[0] * side_s[1] < 0.0)] = 0.0
    return seed, edge, dist


def free_polytope(
    position: np.ndarray, target: np.ndarray, edges: ObstacleEdges, config: PolytopeConfig
) -> HalfPlanes:
    """Convex obstacle-free polygon `A p <= b` around the robot and its next reference segment.

    Args:
        position: (2,) robot centre, metres.
        target: (2,) end of the seed segment (e.g. the reference at the end of the MPC
            horizon), metres; clipped into the box.
        edges: the map's obstacle edges.
        config: box size and robot radius.
    Returns:
        HalfPlanes: obstacle half-planes first (nearest obstacle first), then the 4 box
        sides. Every point inside is at least `robot_radius` from every obstacle, except
        that a half-plane never cuts off the robot's own centre: when the robot is already
        closer than its radius to an edge, that half-plane passes through the centre.
    """
    p0 = np.asarray(position, dtype=np.float64)
    h, r = config.box_half_size, config.robot_radius
    lo, hi = p0 - h, p0 + h
    box_normals = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    box_offsets = np.concatenate([hi, -lo])

    # Edges just outside the box still come within the radius of its sides.
    near = np.flatnonzero(((edges.hi >= lo - r) & (edges.lo <= hi + r)).all(axis=1))
    if len(near) == 0:
        return HalfPlanes(box_normals, box_offsets)
    e0, e1 = edges.starts[near], edges.ends[near]
    p1 = np.clip(np.asarray(target, dtype=np.float64), lo + r, hi - r)
    seed, edge, dist = _closest_pairs(p0, p1, e0, e1)
    # Where the segment comes within the radius of an edge (or crosses it), a plane
    # tangent there could pass closer than the radius to the robot: separate that edge
    # from the robot's centre instead.
    close = dist < r
    if close.any():
        robot_edge = _project(p0, e0[close], e1[close] - e0[close])
        seed[close] = p0
        edge[close] = robot_edge
        dist[close] = np.linalg.norm(robot_edge - p0, axis=1)
    normals = np.where(
        (dist > _EPS)[:, None],
        (edge - seed) / np.maximum(dist, _EPS)[:, None],
        edges.inward[near],  # the robot's centre touches this edge
    )
    offsets = (normals * edge).sum(-1)

    # excludes[i, j]: plane i leaves edge j entirely on its far side.
    excludes = (normals @ e0.T >= offsets[:, None] - 1e-12) & (
        normals @ e1.T >= offsets[:, None] - 1e-12
    )
    alive = np.ones(len(near), dtype=bool)
    chosen = []
    for i in np.argsort(dist).tolist():
        if alive[i]:
            chosen.append(i)
            alive &= ~excludes[i]
    obs_normals = normals[chosen]
    obs_offsets = np.maximum(offsets[chosen] - r, obs_normals @ p0)
    return HalfPlanes(
        np.concatenate([obs_normals, box_normals]), np.concatenate([obs_offsets, box_offsets])
    )
