"""Exact polygon geometry of a map: validity, signed distances, visibility.

Obstacles are simple polygons (vertices in metres, any orientation). shapely (GEOS) does
the exact work; this module batches it over points and segments and adds the sign.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely
from shapely import STRtree

# Segments may touch an obstacle's boundary (a shortest path grazes vertices); only the
# interior blocks. The interior is approximated by the polygon shrunk by this much.
_VISIBILITY_EPS = 1e-7


def arc_lengths(path: np.ndarray) -> np.ndarray:
    """(M,) metres along the polyline path (M, 2) from its first point."""
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))]


def along(path: np.ndarray, arc: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points (K, 2) at arc lengths s (K,) [m] along path (M, 2) whose `arc_lengths` are
    arc (M,), linear between its points and held at its ends."""
    return np.column_stack([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])])


def polygon_problem(vertices: np.ndarray) -> str | None:
    """Why `vertices` (V, 2) is not a simple polygon of positive area, or None if it is."""
    if vertices.ndim != 2 or vertices.shape[1] != 2:
        return "must be a list of [x, y] vertices"
    if len(vertices) < 3:
        return f"needs at least 3 vertices, got {len(vertices)}"
    if not np.all(np.isfinite(vertices)):
        return "vertices must be finite numbers"
    if shapely.MultiPoint(vertices).convex_hull.area <= 0.0:
        return "has zero area"
    if not shapely.Polygon(vertices).is_valid:
        return "is self-intersecting"
    return None


class Obstacles:
    """A set of polygonal obstacles with batched exact queries.

    Args:
        polygons: sequence of (V_i, 2) vertex arrays, metres.
    """

    def __init__(self, polygons: Sequence[np.ndarray]) -> None:
        self.vertices = [np.asarray(p, dtype=np.float64) for p in polygons]
        self.polygons = [shapely.Polygon(v) for v in self.vertices]
        self._polygon_array = np.asarray(self.polygons, dtype=object)
        self._tree = STRtree(self.polygons)
        # The union is shrunk, not each polygon, so touching obstacles leave no seam to slip
        # through; one prepared geometry is also about ten times faster than a tree of
        # polygons on long segments (visibility graphs test hundreds of thousands).
        self._union = shapely.union_all(self.polygons)
        self._blocker = self._union.buffer(-_VISIBILITY_EPS, join_style="mitre")
        shapely.prepare(self._blocker)
        self._grown: dict[float, shapely.Geometry] = {}  # cap -> the union grown by a bit more

    def __len__(self) -> int:
        return len(self.polygons)

    def signed_distance(self, points: np.ndarray, cap: float = np.inf) -> np.ndarray:
        """Exact signed distance (N,) in metres from points (N, 2): negative inside an obstacle,
        and `cap` where it is larger (a finite cap is several times faster where most
        points are far: only the points inside the obstacles grown by it are measured).

        With no obstacles every distance is `cap` (+inf by default).
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if len(self.polygons) == 0 or len(points) == 0:
            return np.full(len(points), cap)
        if np.isfinite(cap):
            if cap not in self._grown:
                # 1 % more: the buffer's polygonal corners lie inside the round ones.
                grown = self._union.buffer(1.01 * cap + 1e-9)
                shapely.prepare(grown)
                self._grown[cap] = grown
            near = shapely.intersects_xy(self._grown[cap], points[:, 0], points[:, 1])
            out = np.full(len(points), float(cap))
            out[near] = np.minimum(self.signed_distance(points[near]), cap)
            return out
        return self._measured(points)[0]

    def signed_distance_and_normal(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact signed distance (N,) metres and its gradient (N, 2), a unit vector (zero on a
        boundary), from points (N, 2): away from the nearest boundary point outside an
        obstacle, towards it inside. With no obstacles: +inf and zero."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if len(self.polygons) == 0 or len(points) == 0:
            return np.full(len(points), np.inf), np.zeros((len(points), 2))
        dist, geoms, targets = self._measured(points)
        nearest = shapely.get_coordinates(shapely.shortest_line(geoms, targets)).reshape(-1, 2, 2)
        away = points - nearest[:, 1]
        norm = np.linalg.norm(away, axis=1, keepdims=True)
        normal = np.sign(dist)[:, None] * away / np.maximum(norm, 1e-12)
        return dist, normal

    def _measured(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Signed distances (N,) of points (N, 2), the points as shapely geometries and what
        each distance is measured to (N,): the nearest polygon outside, the boundary of the
        polygon holding the point deepest inside (or on) one."""
        geoms = shapely.points(points)
        polygons = self._polygon_array
        idx, dist = self._tree.query_nearest(geoms, return_distance=True, all_matches=False)
        out = np.empty(len(points))
        out[idx[0]] = dist
        targets = np.empty(len(points), dtype=object)
        targets[idx[0]] = polygons[idx[1]]
        inside = np.flatnonzero(out == 0.0)
        if len(inside):
            hit_pt, hit_poly = self._tree.query(geoms[inside], predicate="intersects")
            boundaries = shapely.boundary(polygons[hit_poly])
            depth = shapely.distance(geoms[inside][hit_pt], boundaries)
            # The deepest holding polygon of each point: sort by (point, depth), keep the last.
            order = np.lexsort((depth, hit_pt))
            last = np.r_[hit_pt[order][1:] != hit_pt[order][:-1], True]
            pick = order[last]
            out[inside[hit_pt[pick]]] = -depth[pick]
            targets[inside[hit_pt[pick]]] = boundaries[pick]
        return out, geoms, targets

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: point lies inside or on an obstacle."""
        return self.signed_distance(points) <= 0.0

    def segments_blocked(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(N,) bool: segment a[i]-b[i] (each (N, 2)) passes through an obstacle's interior."""
        a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
        b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
        if len(self.polygons) == 0 or len(a) == 0:
            return np.zeros(len(a), dtype=bool)
        return shapely.intersects(self._blocker, shapely.linestrings(np.stack([a, b], axis=1)))

    def all_vertices(self) -> np.ndarray:
        """(V, 2) every obstacle vertex, metres."""
        if not self.vertices:
            return np.zeros((0, 2))
        return np.concatenate(self.vertices, axis=0)
