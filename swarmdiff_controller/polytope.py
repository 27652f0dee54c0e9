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

`buffered_voronoi` gives the robot's buffered Voronoi cell among its neighbours (Zhou,
Wang, Bandyopadhyay, Schwager, RA-L 2017): robots that all stay in their own cells keep
twice the buffer apart whatever the others do; the MPC intersects it with the
free-space polygon.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from swarmdiff_controller.halfplanes import HalfPlanes, complex_xy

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


class ObstacleEdges:
    """Every edge of a map's obstacle polygons, for fast nearby-edge queries.

    Build with `ObstacleEdges.from_vertices(polygons)`.

    Args:
        starts: (E, 2) float64 metres, first end of each edge.
        ends: (E, 2) float64 metres, second end.
        inward: (E, 2) float64 unit normals pointing into the obstacle.
    """

    def __init__(self, starts: np.ndarray, ends: np.ndarray, inward: np.ndarray) -> None:
        self.starts, self.ends, self.inward = starts, ends, inward
        self._lo = np.minimum(starts, ends)
        self._hi = np.maximum(starts, ends)
        # Points as complex numbers x + iy: dot(a, b) = Re(a conj(b)), cross(a, b) =
        # Im(conj(a) b). Far fewer numpy calls than (K, 2) arrays, which matters at K ~ 20.
        to_complex = np.array([1.0, 1j])
        self._a, self._b, self._inward = starts @ to_complex, ends @ to_complex, inward @ to_complex

    @classmethod
    def from_vertices(cls, polygons: Sequence[np.ndarray]) -> ObstacleEdges:
        """Edges of simple polygons given as (V_i, 2) vertex arrays (any orientation), metres.

        `Obstacles.vertices` from swarmdiff_planner.geometry is such a sequence.
        """
        starts, ends, inward = [np.zeros((0, 2))], [np.zeros((0, 2))], [np.zeros((0, 2))]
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
        return cls(np.concatenate(starts), np.concatenate(ends), np.concatenate(inward))

    def __len__(self) -> int:
        return len(self.starts)

    def near(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Indices of edges whose bounding box meets the box [lo, hi] ((2,) each, metres)."""
        return np.flatnonzero(((self._hi >= lo) & (self._lo <= hi)).all(axis=1))

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(M,) metres from points (M, 2) [m] to the nearest edge (inf without edges)."""
        if not len(self):
            return np.full(len(points), np.inf)
        z = (np.asarray(points, dtype=np.float64) @ np.array([1.0, 1j]))[:, None]
        ab = self._b - self._a
        closest = _project(z, self._a, ab, np.maximum(ab.real**2 + ab.imag**2, _EPS))
        return np.abs(z - closest).min(axis=1)

    def subset(self, index: np.ndarray) -> ObstacleEdges:
        """The edges `index` (in this order) as a collection of their own."""
        return ObstacleEdges(self.starts[index], self.ends[index], self.inward[index])


def _project(points: np.ndarray, a: np.ndarray, ab: np.ndarray, ab_sq: np.ndarray) -> np.ndarray:
    """Closest points on segments a + t ab, t in [0, 1] (|ab|^2 = ab_sq), to points; complex."""
    t = ((points - a) * np.conj(ab)).real / ab_sq
    return a + np.minimum(np.maximum(t, 0.0), 1.0) * ab


def _closest_pairs(
    z0: complex, z1: complex, a: np.ndarray, b: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest points between the segment z0-z1 and edges a-b ((K,) complex).

    Returns (segment points, edge points, distances), each (K,); distance 0 where they
    cross.
    """
    d, e = z1 - z0, b - a
    e_sq = np.maximum(e.real * e.real + e.imag * e.imag, _EPS)
    seg = np.array([[z0], [z1]])
    # Disjoint segments in the plane: one of the four endpoint projections is closest.
    # Rows: the segment's two ends against each edge, each edge's two ends on the segment.
    seed = np.empty((4, len(a)), dtype=complex)
    edge = np.empty_like(seed)
    edge[2], edge[3] = a, b
    ends = edge[2:]
    seed[:2] = seg
    seed[2:] = _project(ends, z0, d, max(abs(d) ** 2, _EPS))
    edge[:2] = _project(seg, a, e, e_sq)
    dist = np.abs(edge - seed)
    best = dist.argmin(axis=0)
    cols = np.arange(len(a))
    seed, edge, dist = seed[best, cols], edge[best, cols], dist[best, cols]
    # Crossing: the edge's ends on opposite sides of the segment and vice versa.
    side_e = ((ends - z0) * d.conjugate()).imag
    side_s = ((seg - a) * np.conj(e)).imag
    dist[(side_e[0] * side_e[1] < 0.0) & (side_s[0] * side_s[1] < 0.0)] = 0.0
    return seed, edge, dist


_BOX_NORMALS = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])


def free_polytope(
    position: np.ndarray,
    target: np.ndarray,
    edges: ObstacleEdges,
    config: PolytopeConfig,
    clamp: bool = True,
) -> HalfPlanes:
    """Convex obstacle-free polygon `A p <= b` around the robot and its next reference segment.

    Args:
        position: (2,) robot centre, metres.
        target: (2,) end of the seed segment (e.g. the reference at the end of the MPC
            horizon), metres; clipped into the box.
        edges: the map's obstacle edges.
        config: box size and robot radius.
        clamp: keep the robot's own centre inside (see Returns); False gives the exact
            radius-shrunk half-planes, which cut it off where it is too close.
    Returns:
        HalfPlanes: obstacle half-planes first (nearest obstacle first), then the 4 box
        sides. Every point inside is at least `robot_radius` from every obstacle, except
        that (with `clamp`) a half-plane never cuts off the robot's own centre: when the
        robot is already closer than its radius to an edge, that half-plane passes through
        the centre.
    """
    p0 = np.asarray(position, dtype=np.float64)
    h, r = config.box_half_size, config.robot_radius
    lo, hi = p0 - h, p0 + h
    box_offsets = np.concatenate([hi, -lo])
    # Edges just outside the box still come within the radius of its sides.
    near = edges.near(lo - r, hi + r)
    if len(near) == 0:
        return HalfPlanes(_BOX_NORMALS, box_offsets)
    a, b = edges._a[near], edges._b[near]
    z0 = complex(p0[0], p0[1])
    p1 = np.minimum(np.maximum(target, lo + r), hi - r)
    seed, edge, dist = _closest_pairs(z0, complex(p1[0], p1[1]), a, b)
    # Where the segment comes within the radius of an edge (or crosses it), a plane
    # tangent there could pass closer than the radius to the robot: separate that edge
    # from the robot's centre instead.
    close = dist < r
    if close.any():
        seed[close] = z0
        e = b[close] - a[close]
        edge[close] = _project(z0, a[close], e, np.maximum(np.abs(e) ** 2, _EPS))
        dist[close] = np.abs(edge[close] - z0)
    touching = dist <= _EPS  # the robot's centre on an edge: use the edge's own normal
    normals = np.where(touching, edges._inward[near], (edge - seed) / np.where(touching, 1.0, dist))
    offsets = (normals * edge.conj()).real

    # excludes[i, j]: plane i leaves edge j entirely on its far side.
    nc = normals[:, None]
    bound = offsets[:, None] - 1e-12
    excludes = ((nc * a.conj()).real >= bound) & ((nc * b.conj()).real >= bound)
    alive = np.ones(len(near), dtype=bool)
    chosen = []
    for i in np.argsort(dist, kind="stable").tolist():  # ties: in edge order, in any subset
        if alive[i]:
            chosen.append(i)
            alive &= ~excludes[i]
    n = normals[chosen]
    obs_offsets = offsets[chosen] - r
    if clamp:
        obs_offsets = np.maximum(obs_offsets, (n * np.conj(z0)).real)
    return HalfPlanes(
        np.concatenate([complex_xy(n), _BOX_NORMALS]), np.concatenate([obs_offsets, box_offsets])
    )


def buffered_voronoi(
    position: np.ndarray,
    others: np.ndarray,
    buffer: float,
    tilt: float = 0.0,
    clamp: bool = True,
) -> HalfPlanes:
    """Buffered, tilted Voronoi cell `n . p <= n . (p0 + q) / 2 - buffer` among others.

    `n` is the unit vector towards a neighbour turned counter-clockwise by `tilt`. Both
    robots of a pair turn theirs the same way, so their two planes stay parallel, 2 * buffer
    apart along `n`: the guarantee holds for any tilt below pi / 2, and a positive tilt
    opens each cell to the right of the line towards the neighbour, so robots meeting
    head-on both keep right (a right-hand rule that breaks the symmetric deadlock of plain
    cells).

    Args:
        position: (2,) robot centre p0, metres.
        others: (K, 2) neighbour centres q, metres (distinct from p0).
        buffer: robot radius plus margin [m]; two robots in their own cells keep 2 * buffer
            apart.
        tilt: counter-clockwise turn of the normals [rad], in [0, pi / 2).
        clamp: keep the robot's own centre inside (see Returns); False gives the exact
            cell, which cuts it off where the pair is too close.
    Returns:
        HalfPlanes (K,), unit normals, offsets in metres. With `clamp` a plane never cuts
        off the robot's own centre: where the pair is too close for its cell to hold it,
        the plane passes through the centre (the robot may not move towards the
        neighbour).
    """
    p0 = np.asarray(position, dtype=np.float64)
    rel = np.asarray(others, dtype=np.float64).reshape(-1, 2) - p0
    dist = np.maximum(np.sqrt(np.sum(rel * rel, axis=1)), _EPS)
    cos, sin = np.cos(tilt), np.sin(tilt)
    ux, uy = rel[:, 0] / dist, rel[:, 1] / dist
    normals = np.empty_like(rel)
    normals[:, 0] = cos * ux - sin * uy
    normals[:, 1] = sin * ux + cos * uy
    base = normals @ p0
    gap = 0.5 * cos * dist - buffer
    return HalfPlanes(normals, base + (np.maximum(gap, 0.0) if clamp else gap))
