"""The planning world: occupancy grid, signed ESDF and its gradient, numpy and torch lookups.

Grid layout (shared with `nav_msgs/OccupancyGrid`): arrays are indexed `[row, col]`, row 0
at `y_min`, column 0 at `x_min`; cell `(row, col)` has its centre at
`(x_min + (col + 0.5) * res, y_min + (row + 0.5) * res)`. A cell is occupied if its centre
lies inside or on an obstacle polygon. Lookups interpolate bilinearly between cell centres
and clamp points outside the grid to its border.

Accuracy: around polygons whose corners are 90 degrees or wider (and wider than a cell) the
ESDF is within about one cell of `Obstacles.signed_distance`; an acute tip of angle a reads
up to about `res / sin(a / 2)` too far, and a feature thinner than a cell may hold no cell
centre at all. Inside overlapping polygons the depth is to the boundary of their union.
Metrics never use the grid (see `metrics.py`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np
import shapely
import torch
from scipy.ndimage import distance_transform_edt, map_coordinates

from swarmdiff_msgs_py.messages import OccupancyGrid
from swarmdiff_planner.geometry import Obstacles

Bounds = tuple[float, float, float, float]
"""Workspace `(x_min, x_max, y_min, y_max)` in metres."""

DEFAULT_RESOLUTION = 0.05  # m: four cells across a 0.2 m robot


class _Workspace(Protocol):
    x_min: float
    x_max: float
    y_min: float
    y_max: float


class _Scenario(Protocol):
    workspace: _Workspace
    obstacles: Obstacles


def auto_resolution(
    bounds: Bounds, max_cells: int = 4_000_000, finest: float = DEFAULT_RESOLUTION
) -> float:
    """The finest round resolution (1, 2, 2.5 or 5 times a power of ten, metres), not finer
    than `finest`, whose grid over `bounds` has at most `max_cells` cells.

    A 200 m x 160 m map gets 0.1 m (3.2 M cells); a 20 m x 16 m map gets `finest`.
    """
    x_min, x_max, y_min, y_max = bounds
    res = _round_up(max(finest, math.sqrt((x_max - x_min) * (y_max - y_min) / max_cells)))
    while _cells(bounds, res) > max_cells:  # ceil() overhang can add a row or column
        res = _round_up(res * (1.0 + 1e-6))
    return res


def _round_up(value: float) -> float:
    """The smallest of 1, 2, 2.5, 5 times a power of ten that is >= `value`."""
    decade = 10.0 ** math.floor(math.log10(value))
    return min(s * decade for s in (1.0, 2.0, 2.5, 5.0, 10.0) if s * decade >= value * (1 - 1e-12))


def _cells(bounds: Bounds, res: float) -> int:
    x_min, x_max, y_min, y_max = bounds
    return _count(x_max - x_min, res) * _count(y_max - y_min, res)


def _count(extent: float, res: float) -> int:
    # Tolerate float noise such as 200 / 0.1 = 2000.0000000000002.
    return max(1, math.ceil(extent / res - 1e-9))


class World:
    """Occupancy grid and signed ESDF over a rectangular workspace.

    Args:
        bounds: `(x_min, x_max, y_min, y_max)` in metres. The grid starts at
            `(x_min, y_min)` and has `ceil(extent / resolution)` cells per axis, so it may
            overhang `x_max`, `y_max` by less than a cell.
        resolution: cell size in metres.
        occupancy: (H, W) bool, True where occupied.
        walls: whether the workspace boundary counts as an obstacle in the ESDF. Planning
            wants it (default True); the wall distance is exact, not rasterised.
        obstacles: the exact polygons the grid came from, or None (a grid from a map).

    Attributes:
        esdf: (H, W) float64, metres, signed distance at cell centres, negative inside
            (without any occupied cell or wall: the grid diagonal everywhere).
        gradient: (H, W, 2) float64, `(d/dx, d/dy)` of `esdf` by central differences
            (one-sided at the border), a unit-less slope of length about 1.
    """

    def __init__(
        self,
        bounds: Bounds,
        resolution: float,
        occupancy: np.ndarray,
        walls: bool = True,
        obstacles: Obstacles | None = None,
    ) -> None:
        self.bounds = tuple(float(b) for b in bounds)
        self.resolution = float(resolution)
        self.occupancy = np.asarray(occupancy, dtype=bool)
        # (H, W) cells, rows along y: a plain tuple, which torch.compile reads as constants.
        self.shape: tuple[int, int] = self.occupancy.shape
        self.walls = walls
        self.obstacles = obstacles
        self.esdf = self._signed_distance_field()
        gy, gx = np.gradient(self.esdf, self.resolution)
        self.gradient = np.stack([gx, gy], axis=-1)
        self._torch_fields: dict[tuple[torch.device, torch.dtype], torch.Tensor] = {}
        # The sampler's planes made now: built inside torch.compile'd code from the numpy
        # arrays, they would trip a dynamo guard bug under inference_mode.
        self._torch_field(torch.device("cpu"), torch.float32)

    @classmethod
    def from_obstacles(
        cls,
        bounds: Bounds,
        obstacles: Obstacles,
        resolution: float = DEFAULT_RESOLUTION,
        walls: bool = True,
    ) -> World:
        """Rasterise `obstacles` over `bounds` (metres) at `resolution` (metres per cell)."""
        height = _count(bounds[3] - bounds[2], resolution)
        width = _count(bounds[1] - bounds[0], resolution)
        occupancy = _rasterise(obstacles.polygons, bounds[0], bounds[2], resolution, height, width)
        return cls(bounds, resolution, occupancy, walls=walls, obstacles=obstacles)

    @classmethod
    def from_scenario(
        cls, scenario: _Scenario, resolution: float | None = None, walls: bool = True
    ) -> World:
        """World of a scenario: reads only `scenario.workspace` (x_min, x_max, y_min, y_max)
        and `scenario.obstacles`. `resolution=None` picks `auto_resolution(bounds)`."""
        ws = scenario.workspace
        bounds = (ws.x_min, ws.x_max, ws.y_min, ws.y_max)
        if resolution is None:
            resolution = auto_resolution(bounds)
        return cls.from_obstacles(bounds, scenario.obstacles, resolution, walls)

    @classmethod
    def from_occupancy_grid(
        cls, grid: OccupancyGrid, walls: bool = True, occupied_threshold: int = 50
    ) -> World:
        """World of a map message: a cell is occupied if its value is >= `occupied_threshold`
        or unknown (-1). The exact polygons are not recoverable, so `obstacles` is None and
        every distance comes from the grid (centre-based, error up to about a cell). The
        bounds are the whole grid's extent."""
        if grid.origin_yaw != 0.0:
            raise ValueError(f"rotated maps are not supported (origin yaw {grid.origin_yaw})")
        data = np.asarray(grid.data).reshape(grid.height, grid.width)
        occupancy = (data >= occupied_threshold) | (data < 0)
        bounds = (
            grid.origin_x,
            grid.origin_x + grid.width * grid.resolution,
            grid.origin_y,
            grid.origin_y + grid.height * grid.resolution,
        )
        return cls(bounds, grid.resolution, occupancy, walls=walls)

    def to_occupancy_grid(self) -> OccupancyGrid:
        """The occupancy as a map message layout (0 free, 100 occupied; no unknown cells)."""
        height, width = self.occupancy.shape
        data = np.where(self.occupancy, 100, 0).astype(np.int8).ravel()
        return OccupancyGrid(
            self.resolution, width, height, data, origin_x=self.bounds[0], origin_y=self.bounds[2]
        )

    def cell_centres(self) -> np.ndarray:
        """(H, W, 2) float64, metres: the centre of every cell."""
        height, width = self.shape
        xs = self.bounds[0] + (np.arange(width) + 0.5) * self.resolution
        ys = self.bounds[2] + (np.arange(height) + 0.5) * self.resolution
        return np.stack(np.meshgrid(xs, ys), axis=-1)

    def _signed_distance_field(self) -> np.ndarray:
        # EDT gives centre-to-centre distances (in cells) to the nearest cell of the other
        # class; the true boundary lies between the two centres, so take off half a cell.
        # With nothing to measure to (no occupied / no free cell) use the grid diagonal, an
        # upper bound on any distance on the grid, to keep the field and its gradient finite.
        occ, res = self.occupancy, self.resolution
        far = np.full(occ.shape, float(np.hypot(*occ.shape)))
        outside = distance_transform_edt(~occ) if occ.any() else far
        inside = distance_transform_edt(occ) if not occ.all() else far
        field = np.where(occ, -(inside - 0.5), outside - 0.5) * res
        if self.walls:
            height, width = occ.shape
            x_min, x_max, y_min, y_max = self.bounds
            x = x_min + (np.arange(width) + 0.5) * res
            y = y_min + (np.arange(height) + 0.5) * res
            wall_x = np.minimum(x - x_min, x_max - x)
            wall_y = np.minimum(y - y_min, y_max - y)
            field = np.minimum(field, np.minimum(wall_y[:, None], wall_x[None, :]))
        return field

    def _fractional_index(self, points: np.ndarray) -> np.ndarray:
        """(2, P) (row, col) in cell units, cell centres at integers."""
        pts = points.reshape(-1, 2)
        col = (pts[:, 0] - self.bounds[0]) / self.resolution - 0.5
        row = (pts[:, 1] - self.bounds[2]) / self.resolution - 0.5
        return np.stack([row, col])

    def cells(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) (P,) int of the cells holding `points` (P, 2) metres, clamped."""
        row, col = np.rint(self._fractional_index(points)).astype(int)
        height, width = self.shape
        return row.clip(0, height - 1), col.clip(0, width - 1)

    def interpolate(self, field: np.ndarray, points: np.ndarray) -> np.ndarray:
        """A field (H, W) given at the cell centres, at `points` (..., 2) metres -> (...),
        bilinear, clamped to the grid."""
        points = np.asarray(points, dtype=np.float64)
        out = map_coordinates(field, self._fractional_index(points), order=1, mode="nearest")
        return out.reshape(points.shape[:-1])

    def distance(self, points: np.ndarray) -> np.ndarray:
        """ESDF at `points` (..., 2) metres -> (...) metres, bilinear, clamped to the grid."""
        return self.interpolate(self.esdf, points)

    def distance_and_gradient(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """ESDF (...) metres and its gradient (..., 2) at `points` (..., 2) metres."""
        points = np.asarray(points, dtype=np.float64)
        idx = self._fractional_index(points)
        dist, gx, gy = (
            map_coordinates(f, idx, order=1, mode="nearest").reshape(points.shape[:-1])
            for f in (self.esdf, self.gradient[..., 0], self.gradient[..., 1])
        )
        return dist, np.stack([gx, gy], axis=-1)

    def _torch_field(self, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        """(3, H * W) `(esdf, d/dx, d/dy)` planes, row-major cells, cached per device and
        dtype."""
        key = (device, dtype)
        if key not in self._torch_fields:
            field = np.stack([self.esdf, self.gradient[..., 0], self.gradient[..., 1]])
            self._torch_fields[key] = torch.as_tensor(
                field.reshape(3, -1), dtype=dtype, device=device)
        return self._torch_fields[key]

    def _bilinear_torch(self, points: torch.Tensor, slopes: bool = False
                        ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """(3, ...) `(esdf, d/dx, d/dy)` at `points` (..., 2) metres, differentiable in
        `points`, and with `slopes` their derivatives along x and along y (3, ...) each per
        metre, written out (autograd's backward costs several times the lookup). Points
        outside the cell centres are clamped to the border (zero slope there). Channel
        first: elementwise ops on contiguous planes take half the time of (..., 3) rows."""
        field = self._torch_field(points.device, points.dtype)
        height, width = self.shape
        col = (points[..., 0] - self.bounds[0]) / self.resolution - 0.5
        row = (points[..., 1] - self.bounds[2]) / self.resolution - 0.5
        inside = (col > 0) & (col < width - 1), (row > 0) & (row < height - 1)
        col, row = col.clamp(0, width - 1), row.clamp(0, height - 1)
        c0 = col.detach().floor().clamp(0, max(width - 2, 0)).long()
        r0 = row.detach().floor().clamp(0, max(height - 2, 0)).long()
        u, v = col - c0, row - r0
        i = (r0 * width + c0).reshape(-1)
        right, up = min(1, width - 1), width * min(1, height - 1)
        f00, f01, f10, f11 = (field.index_select(1, i + k).reshape(3, *c0.shape)
                              for k in (0, right, up, up + right))
        bottom, top = f00 + u * (f01 - f00), f10 + u * (f11 - f10)
        values = bottom + v * (top - bottom)
        if not slopes:
            return values, None, None
        along_x = ((f01 - f00) * (1 - v) + (f11 - f10) * v) * (inside[0] / self.resolution)
        along_y = (top - bottom) * (inside[1] / self.resolution)
        return values, along_x, along_y

    def distance_torch(self, points: torch.Tensor) -> torch.Tensor:
        """ESDF at `points` (..., 2) metres -> (...) metres; bilinear, so differentiable in
        `points` (zero gradient where clamped outside the grid). Same values as `distance`."""
        return self._bilinear_torch(points)[0][0]

    def distance_and_gradient_torch(
        self, points: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """ESDF (...) metres and the interpolated central-difference gradient (..., 2) at
        `points` (..., 2) metres; both differentiable in `points`. The gradient is continuous
        across cells, unlike the derivative of the bilinear interpolant."""
        values = self._bilinear_torch(points)[0]
        return values[0], values[1:].movedim(0, -1)

    def field_and_slopes_torch(
        self, points: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """`(ESDF, d/dx, d/dy)` (3, ...) at `points` (..., 2) metres (as
        `distance_and_gradient_torch`, channel first) and their derivatives along x and
        along y (3, ...) each, per metre."""
        return self._bilinear_torch(points, slopes=True)


def _rasterise(
    polygons: Sequence[shapely.Polygon],
    x0: float,
    y0: float,
    res: float,
    height: int,
    width: int,
) -> np.ndarray:
    """(height, width) bool: cell centre inside or on a polygon; one bounding box at a time."""
    occ = np.zeros((height, width), dtype=bool)
    for poly in polygons:
        px0, py0, px1, py1 = poly.bounds
        # One spare cell each side, so rounding never drops a centre on the boundary.
        c0 = max(0, math.floor((px0 - x0) / res - 0.5))
        c1 = min(width, math.ceil((px1 - x0) / res - 0.5) + 1)
        r0 = max(0, math.floor((py0 - y0) / res - 0.5))
        r1 = min(height, math.ceil((py1 - y0) / res - 0.5) + 1)
        if c0 >= c1 or r0 >= r1:
            continue
        xs = x0 + (np.arange(c0, c1) + 0.5) * res
        ys = y0 + (np.arange(r0, r1) + 0.5) * res
        gx, gy = np.meshgrid(xs, ys)
        occ[r0:r1, c0:c1] |= shapely.intersects_xy(poly, gx, gy)
    return occ
