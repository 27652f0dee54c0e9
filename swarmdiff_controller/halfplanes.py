"""Sets of 2-D half-planes `n . x <= b`: the common currency of ORCA, polytopes and the MPC."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely


def complex_xy(z: np.ndarray) -> np.ndarray:
    """(K,) complex x + iy as (K, 2) float64 `[x, y]` (a view where z is contiguous)."""
    return np.ascontiguousarray(z, dtype=complex).view(np.float64).reshape(-1, 2)


@dataclass(frozen=True)
class HalfPlanes:
    """The convex set `{x : normals @ x <= offsets}`.

    Attributes:
        normals: (M, 2) float64, outward normals (unit length where produced by this package).
        offsets: (M,) float64, in the units of `x` (metres for positions, m/s for velocities).
    """

    normals: np.ndarray
    offsets: np.ndarray

    def __len__(self) -> int:
        return len(self.offsets)

    def violation(self, points: np.ndarray) -> np.ndarray:
        """Largest violation `max_m (n_m . p - b_m)` for points (P, 2) -> (P,); <= 0 is inside.

        With no half-planes every point is inside (-inf).
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if len(self.offsets) == 0:
            return np.full(len(points), -np.inf)
        return np.max(points @ self.normals.T - self.offsets, axis=1)

    def contains(self, points: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        """(P,) bool: points (P, 2) satisfy every half-plane up to `tol`."""
        return self.violation(points) <= tol

    def polygon(self, bound: float = 1e4) -> np.ndarray:
        """Vertices (V, 2) of the set clipped to the square `[-bound, bound]^2`; (0, 2) if empty."""
        region = shapely.box(-bound, -bound, bound, bound)
        for n, b in zip(self.normals, self.offsets, strict=True):
            norm = float(np.hypot(n[0], n[1]))
            if norm == 0.0:
                if b < 0.0:
                    return np.zeros((0, 2))
                continue
            # A huge rectangle on the allowed side of the line, built from the line's frame.
            u = n / norm
            t = np.array([-u[1], u[0]])
            base = u * (b / norm)
            big = 4.0 * bound
            corners = [
                base + t * big,
                base - t * big,
                base - t * big - u * big,
                base + t * big - u * big,
            ]
            region = region.intersection(shapely.Polygon(corners))
            if region.is_empty:
                return np.zeros((0, 2))
        return np.asarray(region.exterior.coords)[:-1]
