"""Geodesic prior Gaussian trajectories: where the sampler starts (SDEdit style).

The shipped denoisers learnt where walls are better than where their doors are: sampled
from pure noise, a trajectory often runs through the middle of a wall (env2), which no
cost gradient can repair (the ESDF pushes each state out sideways, not towards the
door). Sampling can instead start from a plausible trajectory noised to a middle
diffusion step (Meng et al., SDEdit, ICLR 2022): the denoiser then reshapes it, keeping
its way round the obstacles. The prior here is the cheapest such trajectory: its mean
follows a shortest path on a coarse grid of the map's free cells (scipy's Dijkstra, one
call for all start components; grids of three sizes, whose paths may take different
doors), its sigmas and rho go from the start's to the goal's, the sigmas capped where the
path passes near obstacles.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import dijkstra

from swarmdiff_planner.gaussian import cvar_factor
from swarmdiff_planner.world import World

# Cells along the map's longer side of the search grids (1.6 / 1.2 / 1.0 m cells on a
# 200 m map at the ESDF's 0.2 m). A grid loses passages narrower than about two of its
# cells: on the coarsest, env2's paths take its 4-5 m doors, on the finer ones also the
# 2.4-3.3 m doors, through which a sampled Gaussian may not pass the check. The prior round
# samples from all three (`DiffusionPlannerConfig.prior_grids`).
GRID_CELLS = (120, 160, 200)
_NEIGHBOURS = ((0, 1), (1, 0), (1, 1), (1, -1))  # half of the 8-neighbourhood
# Room left beside the capped sigmas, and their floor, as fractions of the map's longer
# side (0.6 m and 0.05 m on a 200 m map): on 12 held-out maps (bench/macro_planner.py's set,
# every pair from the prior) 79.2 % valid, against 73.4 % with no margin and a 0.2 m floor.
CAP_MARGIN = 0.003
SIGMA_FLOOR = 2.5e-4


def _stride(world: World, cells: int) -> int:
    """Map cells per side of a search-grid cell, for a grid `cells` wide."""
    return max(1, int(round(max(world.esdf.shape) / cells)))


class _Grid(NamedTuple):
    """A search grid: its free cells as a graph (CSR, edge weights in metres), the cell
    centres (h * w, 2) metres row by row, the free cells' indices, the shape (h, w) and
    the cell size, metres."""

    graph: csr_matrix
    centres: np.ndarray
    free: np.ndarray
    shape: tuple[int, int]
    res: float

    def nearest_free(self, points: np.ndarray) -> np.ndarray:
        """(M,) index of the free cell whose centre is nearest each of points (M, 2)
        metres: the point's own cell where that is free (a regular grid's cells are its
        centres' Voronoi cells), else by search."""
        h, w = self.shape
        col, row = np.floor((points - (self.centres[0] - 0.5 * self.res)) / self.res).T
        own = np.clip(row, 0, h - 1).astype(int) * w + np.clip(col, 0, w - 1).astype(int)
        out = np.where(np.isin(own, self.free), own, -1)
        far = np.flatnonzero(out < 0)
        if len(far):
            d2 = ((points[far, None] - self.centres[self.free][None]) ** 2).sum(-1)
            out[far] = self.free[d2.argmin(axis=1)]
        return out


def _grid_graph(world: World, clearance: float, cells: int) -> _Grid:
    """The free cells (ESDF > clearance) of a grid `cells` wide (along the map's longer
    side), as a graph whose edges are slightly heavier near obstacles, so paths keep off
    walls."""
    stride = _stride(world, cells)
    esdf = world.esdf[::stride, ::stride]
    res = world.resolution * stride
    h, w = esdf.shape
    x0, x1, y0, y1 = world.bounds
    # Nodes at the centres of the stride x stride blocks, whose ESDF is read at each block's
    # first cell ((stride - 1) / 2 cells off). Read at the nodes instead, on the validation
    # maps of `SamplerConfig.prior_abar`: 95.3 % of the pairs valid against 97.4 % with one
    # grid of 120 cells, 96.1 against 97.9 % with grids of 120 / 180 / 240 (on the held-out
    # maps 98.85 % both), so kept.
    cx, cy = x0 + (np.arange(w) + 0.5) * res, y0 + (np.arange(h) + 0.5) * res
    centres = np.stack(np.meshgrid(cx, cy), -1).reshape(-1, 2)
    free = (esdf > clearance).ravel()
    # Up to 3 x the length next to a wall, about 1 x from 2 % of the map's size away.
    penalty = (1.0 + 2.0 * np.exp(-np.maximum(esdf, 0.0) / (0.02 * max(x1 - x0, y1 - y0)))).ravel()
    index = np.arange(h * w).reshape(h, w)
    rows, cols, weights = [], [], []
    for dy, dx in _NEIGHBOURS:
        a = index[: h - dy, max(0, -dx) : w - max(0, dx)].ravel()
        b = index[dy:, max(0, dx) : w - max(0, -dx)].ravel()
        ok = free[a] & free[b]
        a, b = a[ok], b[ok]
        rows.append(a)
        cols.append(b)
        weights.append(res * np.hypot(dx, dy) * 0.5 * (penalty[a] + penalty[b]))
    graph = coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(h * w, h * w)).tocsr()
    return _Grid(graph, centres, np.flatnonzero(free), (h, w), res)


def geodesic_means(world: World, starts: np.ndarray, goals: np.ndarray, clearance: float,
                   horizon: int = 256, cells: int = GRID_CELLS[0]) -> np.ndarray:
    """Mean paths (P, horizon, 2) metres from starts (P, 2) to goals (P, 2): the shortest
    path on a grid `cells` wide between the free cells nearest each end (cells whose ESDF
    exceeds `clearance` metres), resampled evenly by arc length, ending exactly on the
    points. A pair the grid does not connect gets the straight line."""
    grid = _grid_graph(world, clearance, cells)
    graph, centres = grid.graph, grid.centres
    if not len(grid.free):
        u = np.linspace(0.0, 1.0, horizon)[None, :, None]
        return (1 - u) * starts[:, None] + u * goals[:, None]
    src, dst = grid.nearest_free(starts), grid.nearest_free(goals)
    sources, which = np.unique(src, return_inverse=True)
    _, pred = dijkstra(graph, directed=False, indices=sources, return_predecessors=True)
    out = np.empty((len(starts), horizon, 2))
    for k in range(len(starts)):
        node, path = dst[k], [dst[k]]
        while node != src[k] and node >= 0:
            node = pred[which[k], node]
            path.append(node)
        inner = centres[path[::-1]] if node == src[k] else np.zeros((0, 2))
        points = np.vstack([starts[k], inner, goals[k]])
        arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))]
        s = np.linspace(0.0, arc[-1], horizon)
        out[k] = np.column_stack([np.interp(s, arc, points[:, 0]),
                                  np.interp(s, arc, points[:, 1])])
    return out


def prior_trajectories(world: World, starts: np.ndarray, goals: np.ndarray, clearance: float,
                       alpha: float, horizon: int = 256, cells: int = GRID_CELLS[0]
                       ) -> np.ndarray:
    """Prior Gaussian trajectories (P, horizon, 5) `[x, y, sigma_x, sigma_y, rho]` metres
    for start/goal states (P, 5) each: `geodesic_means` on a grid `cells` wide; sigmas
    geometric and rho linear from start to goal, each sigma capped so that the CVaR_alpha
    check's margin at the mean (ESDF - clearance - factor * sigma) keeps a third of the
    room beyond `CAP_MARGIN`. Endpoints are the given states exactly."""
    starts, goals = np.asarray(starts, np.float64), np.asarray(goals, np.float64)
    means = geodesic_means(world, starts[:, :2], goals[:, :2], clearance, horizon, cells)
    u = np.linspace(0.0, 1.0, horizon)[None, :, None]
    sigmas = np.exp((1 - u) * np.log(starts[:, None, 2:4]) + u * np.log(goals[:, None, 2:4]))
    size = max(world.bounds[1] - world.bounds[0], world.bounds[3] - world.bounds[2])
    room = world.distance(means) - clearance - CAP_MARGIN * size
    cap = np.maximum(room / (1.5 * cvar_factor(alpha)), SIGMA_FLOOR * size)[..., None]
    rho = (1 - u[..., 0]) * starts[:, None, 4] + u[..., 0] * goals[:, None, 4]
    out = np.concatenate([means, np.minimum(sigmas, cap), rho[..., None]], axis=-1)
    out[:, 0], out[:, -1] = starts, goals
    return out


def grid_priors(world: World, starts: np.ndarray, goals: np.ndarray, clearance: float,
                alpha: float, grids: tuple[int, ...] = GRID_CELLS, horizon: int = 256
                ) -> np.ndarray:
    """`prior_trajectories` on each grid of `grids` (cells along the map's longer side):
    (P, len(grids), horizon, 5) metres. Grids that come out at the same stride on this map
    (on an 8 m lab map 160 and 200 cells) are the same grid, searched once."""
    by_stride: dict[int, np.ndarray] = {}
    for cells in grids:
        stride = _stride(world, cells)
        if stride not in by_stride:
            by_stride[stride] = prior_trajectories(world, starts, goals, clearance, alpha,
                                                   horizon, cells)
    return np.stack([by_stride[_stride(world, cells)] for cells in grids], axis=1)
