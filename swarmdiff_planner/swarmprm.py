"""SwarmPRM: a probabilistic roadmap in the space of 2-D Gaussians (Hu et al., 2024).

Nodes are CVaR-safe Gaussians; edges are W2 geodesics (McCann interpolation) that stay
CVaR-safe at a fine sampling; edge cost is their W2 length. One roadmap serves every
start/goal query on its map. A query connects the start and goal Gaussians into the
roadmap, runs Dijkstra, shortcuts the node path greedily, and resamples it to 256 states
evenly spaced in W2 arc length.

Safety of a Gaussian N(mu, Sigma) against a signed distance field s with normal n:
    margin = s(mu) - sqrt(n^T Sigma n) phi(Phi^-1(1 - alpha)) / alpha - clearance >= 0,
i.e. CVaR_alpha(-s) <= -clearance, with clearance the robot radius plus the field's
worst-case error (two cells: a rasterised ESDF reads up to about res / sin(angle / 2)
too far at an acute obstacle tip), so grid-safe implies exact-safe.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from swarmdiff_planner.gaussian import (
    cov_to_state,
    cvar_factor,
    mccann_interpolate,
    ot_map,
    sqrtm_spd,
    state_to_cov,
    w2_distance,
)
from swarmdiff_planner.gmm_trajectory import HORIZON


class SignedDistanceField(Protocol):
    """What the roadmap needs from a map: a batched signed distance and its gradient."""

    resolution: float

    def distance_and_gradient(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points (M, 2) metres -> signed distance (M,) metres, gradient (M, 2)."""


# Points scattered around each bridge midpoint (the passage's mouths).
_MOUTHS = 6
# |grad s| at least this: one obstacle dominates and the grid normal is trusted.
_CLEAN_SLOPE = 0.95
_MAX_SAMPLING_ROUNDS = 50


class NoPathError(RuntimeError):
    """The roadmap holds no safe path between the two Gaussians."""


@dataclass(frozen=True)
class RoadmapConfig:
    """SwarmPRM parameters. Lengths in metres."""

    n_nodes: int = 3000
    k_neighbours: int = 12
    bridge_fraction: float = 0.3  # share of nodes from the bridge test (narrow passages)
    sigma_min: float = 0.3
    sigma_max: float = 6.0
    rho_max: float = 0.9
    alpha: float = 0.1           # CVaR risk level
    clearance: float = 0.2       # robot radius; two ESDF cells are added on top
    edge_step: float = 0.5       # W2 length between safety checks along an edge
    detour_tolerance: float = 0.05  # extra W2 length a roomier (capacity-floored) path may take
    seed: int = 0

    @staticmethod
    def for_workspace(width: float, height: float, radius: float, **overrides) -> RoadmapConfig:
        """Sigma bounds scaled to the workspace, so one config serves labs and 200 m maps."""
        side = min(width, height)
        base = dict(sigma_min=0.25 * radius, sigma_max=0.04 * side,
                    clearance=radius, edge_step=max(0.003 * side, 0.02))
        base.update(overrides)
        return RoadmapConfig(**base)


def _embed(states: np.ndarray) -> np.ndarray:
    """Euclidean embedding [mean, vec(Sigma^1/2)] whose distance bounds W2 from above."""
    mean, cov = state_to_cov(states)
    root = sqrtm_spd(cov)
    return np.column_stack([mean, root[:, 0, 0], np.sqrt(2.0) * root[:, 0, 1], root[:, 1, 1]])


def grid_margin(field: SignedDistanceField, mean: np.ndarray, cov: np.ndarray, factor: float,
                clearance: float) -> np.ndarray:
    """(M,) CVaR margin in metres of Gaussians (means (M, 2), covariances (M, 2, 2)) on the
    grid ESDF: d - factor sqrt(n^T Sigma n) - clearance, >= 0 safe (`Roadmap.margin`)."""
    d, g = field.distance_and_gradient(mean)
    slope = np.linalg.norm(g, axis=1)
    n = g / np.maximum(slope, 1e-9)[:, None]
    std = np.sqrt(np.maximum(np.einsum("mi,mij,mj->m", n, cov, n), 0.0))
    # Near a ridge the grid normal is a blend of two obstacles' normals and may miss the
    # exact one; there the largest principal std bounds n^T Sigma n for every n.
    worst = np.sqrt(np.linalg.eigvalsh(cov)[:, -1])
    std = np.where(slope >= _CLEAN_SLOPE, std, worst)
    return d - std * factor - clearance


def roadmap_clearance(field: SignedDistanceField, config: RoadmapConfig) -> float:
    """The clearance a roadmap keeps [m]: the config's plus two ESDF cells (the grid's
    error bound), so that grid-safe implies exact-safe."""
    return config.clearance + 2.0 * field.resolution


class Roadmap:
    """A CVaR-safe roadmap over Gaussians on one map.

    Args:
        field: signed distance field of the map (walls included).
        bounds: (x_min, x_max, y_min, y_max) of the workspace, metres.
        config: sampling and connection parameters.
    """

    def __init__(self, field: SignedDistanceField, bounds: tuple[float, float, float, float],
                 config: RoadmapConfig) -> None:
        self.field = field
        self.bounds = bounds
        self.config = config
        self._factor = cvar_factor(config.alpha)
        self._clearance = roadmap_clearance(field, config)
        self.states = self._sample_nodes(np.random.default_rng(config.seed))
        self._tree = cKDTree(_embed(self.states))
        # det(Sigma)^(1/4), metres: the size of each node's Gaussian, for capacity floors.
        self._scale = np.linalg.det(state_to_cov(self.states)[1]) ** 0.25
        self._edges_i, self._edges_j, self._edges_w = self._connect(self.states, self._tree)

    # -- safety -------------------------------------------------------------------------

    def margin(self, states: np.ndarray) -> np.ndarray:
        """(M,) CVaR safety margin in metres of states (M, 5); >= 0 means safe."""
        return self._margin(*state_to_cov(states))

    def _margin(self, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
        return grid_margin(self.field, mean, cov, self._factor, self._clearance)

    def _sample_nodes(self, rng: np.random.Generator) -> np.ndarray:
        """Safe nodes: up to a `bridge_fraction` share from the bridge test (the midpoint of
        two points inside obstacles a short way apart, when free, lies in a narrow passage,
        which uniform sampling rarely hits), the rest uniform over the workspace."""
        c = self.config
        parts: list[np.ndarray] = []
        for source, want, rounds in ((self._bridges, round(c.bridge_fraction * c.n_nodes), 10),
                                     (self._uniform, c.n_nodes, _MAX_SAMPLING_ROUNDS)):
            for _ in range(rounds):
                have = sum(len(p) for p in parts)
                if have >= want:
                    break
                states = self._random_sigmas(rng, source(rng, 20 * c.n_nodes))
                parts.append(states[: want - have])
        nodes = np.concatenate(parts)
        if len(nodes) < c.n_nodes:
            raise NoPathError(f"only {len(nodes)} of {c.n_nodes} roadmap nodes are CVaR-safe: "
                              "the map has too little free space for these sigma bounds")
        return nodes

    def _uniform(self, rng: np.random.Generator, m: int) -> np.ndarray:
        x0, x1, y0, y1 = self.bounds
        return np.column_stack([rng.uniform(x0, x1, m), rng.uniform(y0, y1, m)])

    def _bridges(self, rng: np.random.Generator, m: int) -> np.ndarray:
        """Free midpoints of bridges whose two ends lie inside obstacles, each with
        `_MOUTHS` points scattered around it by half the bridge length (the passage's mouths, where
        edges into it start). Returns (k, 2) metres; the caller drops unsafe ones."""
        x0, x1, y0, y1 = self.bounds
        a = self._uniform(rng, m)
        a = a[self.field.distance_and_gradient(a)[0] < 0]
        # Short bridges only: a narrow passage is a few robot sizes, at most 5 % of the map.
        lo = 2.0 * self.config.clearance
        hi = max(0.05 * min(x1 - x0, y1 - y0), 10.0 * self.config.clearance)
        length = np.exp(rng.uniform(np.log(lo), np.log(hi), len(a)))
        angle = rng.uniform(0.0, 2.0 * np.pi, len(a))
        b = a + length[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
        inside = self.field.distance_and_gradient(b)[0] < 0
        mid, half = 0.5 * (a[inside] + b[inside]), 0.5 * length[inside, None]
        free = self.field.distance_and_gradient(mid)[0] > self._clearance
        mid, half = mid[free], half[free]
        mouths = mid[:, None] + half[:, None] * rng.standard_normal((len(mid), _MOUTHS, 2))
        return np.concatenate([mid, mouths.reshape(-1, 2)])

    def _random_sigmas(self, rng: np.random.Generator, means: np.ndarray) -> np.ndarray:
        """Safe states at the given means: sigmas log-uniform up to the largest that could
        be safe there, rho uniform; unsafe draws are dropped."""
        c = self.config
        d, _ = self.field.distance_and_gradient(means)
        cap = np.minimum(c.sigma_max, (d - self._clearance) / self._factor)
        keep = cap > c.sigma_min
        means, cap = means[keep], cap[keep]
        lo = np.log(c.sigma_min)
        sig = np.exp(lo + (np.log(cap)[:, None] - lo) * rng.uniform(0, 1, (len(cap), 2)))
        rho = rng.uniform(-c.rho_max, c.rho_max, len(cap))
        states = np.column_stack([means, sig, rho])
        return states[self.margin(states) >= 0]

    def edges_safe(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(E,) bool: the W2 geodesic from states a (E, 5) to b (E, 5) stays safe."""
        if len(a) == 0:
            return np.zeros(0, dtype=bool)
        length = w2_distance(*state_to_cov(a), *state_to_cov(b))
        steps = np.maximum(np.ceil(length / self.config.edge_step).astype(int), 1)
        edge = np.repeat(np.arange(len(a)), steps + 1)
        # Fraction along each edge: 0, 1/steps, ..., 1 for every edge, flattened.
        offsets = np.arange(len(edge)) - np.repeat(np.cumsum(steps + 1) - (steps + 1), steps + 1)
        t = offsets / steps[edge]
        ma, sa = state_to_cov(a)
        mb, sb = state_to_cov(b)
        transport = ot_map(sa, sb)
        mean, cov = mccann_interpolate(ma[edge], sa[edge], mb[edge], sb[edge], t,
                                       a=transport[edge])
        safe = self._margin(mean, cov) >= 0
        return np.logical_and.reduceat(safe, np.cumsum(steps + 1) - (steps + 1))

    # -- graph --------------------------------------------------------------------------

    def _neighbours(self, states: np.ndarray, tree: cKDTree, k: int,
                    skip_self: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Up to k nearest roadmap nodes under W2 of each state; returns (i, j, w2)."""
        kq = min(2 * k + int(skip_self), len(self.states))
        _, idx = tree.query(_embed(states), k=kq)
        idx = idx.reshape(len(states), kq)
        i = np.repeat(np.arange(len(states)), kq)
        j = idx.ravel()
        w = w2_distance(*state_to_cov(states[i]), *state_to_cov(self.states[j]))
        if skip_self:
            w[i == j] = np.inf
        w = w.reshape(len(states), kq)
        order = np.argsort(w, axis=1)[:, :k]
        rows = np.arange(len(states))[:, None]
        w, j = w[rows, order].ravel(), idx[rows, order].ravel()
        i = np.repeat(np.arange(len(states)), k)
        keep = np.isfinite(w)
        return i[keep], j[keep], w[keep]

    def _connect(self, states: np.ndarray, tree: cKDTree):
        i, j, w = self._neighbours(states, tree, self.config.k_neighbours, skip_self=True)
        lo, hi = np.minimum(i, j), np.maximum(i, j)
        pairs, first = np.unique(np.column_stack([lo, hi]), axis=0, return_index=True)
        w = w[first]
        safe = self.edges_safe(states[pairs[:, 0]], states[pairs[:, 1]])
        return pairs[safe, 0], pairs[safe, 1], w[safe]

    @property
    def n_edges(self) -> int:
        return len(self._edges_w)

    # -- queries ------------------------------------------------------------------------

    def query(self, starts: np.ndarray, goals: np.ndarray,
              min_scale: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Shortest safe Gaussian paths for every start/goal pair.

        starts (Ka, 5), goals (Kb, 5) Gaussian states. `min_scale` (Ka, Kb), metres, asks
        that a pair's path only uses roadmap nodes with det(Sigma)^(1/4) at least that
        (a swarm needs room). The first of floor x 1, 1/2, 1/4 whose path is at most
        `detour_tolerance` longer than the unfloored shortest path is taken, else the
        shortest. Along a W2 geodesic sqrt(det Sigma) is concave, so edges between kept
        nodes respect the floor too.

        Returns trajectories (Ka, Kb, 256, 5) resampled evenly in W2 arc length, and their
        W2 lengths (Ka, Kb) in metres, +inf (with NaN states) for pairs with no safe path.
        """
        n = len(self.states)
        ka, kb = len(starts), len(goals)
        ends = np.concatenate([starts, goals])
        unsafe = self.margin(ends) < 0
        ei, ej, ew = self._neighbours(ends, self._tree, self.config.k_neighbours, skip_self=False)
        ok = self.edges_safe(ends[ei], self.states[ej])
        ei, ej, ew = ei[ok] + n, ej[ok], ew[ok]
        # Direct start-goal edges, so an open map needs no detour through the nodes.
        si, gi = np.repeat(np.arange(ka), kb), np.tile(np.arange(kb), ka)
        direct = self.edges_safe(starts[si], goals[gi])
        dw = w2_distance(*state_to_cov(starts[si]), *state_to_cov(goals[gi]))
        i = np.concatenate([self._edges_i, ei, si[direct] + n])
        j = np.concatenate([self._edges_j, ej, gi[direct] + n + ka])
        w = np.maximum(np.concatenate([self._edges_w, ew, dw[direct]]), 1e-12)
        scale = np.concatenate([self._scale, np.full(len(ends), np.inf)])  # ends always allowed
        all_states = np.concatenate([self.states, ends])
        floor = np.zeros((ka, kb)) if min_scale is None else np.asarray(min_scale, float)

        trajs = np.full((ka, kb, HORIZON, 5), np.nan)
        lengths = np.full((ka, kb), np.inf)
        valid = ~(unsafe[:ka, None] | unsafe[None, ka:])
        # Unfloored first: the shortest path sets the detour budget for the roomier ones.
        for level in (0.0, 1.0, 0.5, 0.25):
            todo = valid & (floor * level > 0) if level else valid.copy()
            budget = lengths * (1.0 + self.config.detour_tolerance)
            for f in np.unique(floor[todo] * level):
                keep = (scale[i] >= f) & (scale[j] >= f)
                graph = coo_matrix((w[keep], (i[keep], j[keep])), shape=(len(scale),) * 2)
                mine = todo & (floor * level == f)
                rows = np.flatnonzero(mine.any(axis=1))
                dist, pred = dijkstra(graph.tocsr(), directed=False, indices=rows + n,
                                      return_predecessors=True)
                for r, a in enumerate(rows):
                    for b in np.flatnonzero(mine[a]):
                        goal = n + ka + b
                        if not np.isfinite(dist[r, goal]):
                            continue
                        nodes = [goal]
                        while nodes[-1] != n + a:
                            nodes.append(pred[r, nodes[-1]])
                        path, length = resample_w2(self._shortcut(all_states[nodes[::-1]]),
                                                   HORIZON)
                        if level == 0.0 or length <= budget[a, b]:
                            trajs[a, b], lengths[a, b] = path, length
                            valid[a, b] = level == 0.0  # a floored path that fits is final
        return trajs, lengths

    def _shortcut(self, path: np.ndarray) -> np.ndarray:
        """Greedy shortcutting: from each kept node jump to the farthest safely reachable one
        among the next node, the last one and a geometric ladder between (O(log M) checks
        per jump instead of O(M))."""
        kept = [0]
        while kept[-1] < len(path) - 1:
            i = kept[-1]
            ladder = np.unique(np.concatenate([
                i + 2 ** np.arange(int(np.log2(len(path) - 1 - i)) + 1), [len(path) - 1]]))
            safe = self.edges_safe(np.repeat(path[i : i + 1], len(ladder), axis=0), path[ladder])
            kept.append(int(ladder[np.flatnonzero(safe).max()]) if safe.any() else i + 1)
        return path[kept]


def resample_w2(path: np.ndarray, count: int) -> tuple[np.ndarray, float]:
    """States (count, 5) evenly spaced in W2 arc length along a piecewise-geodesic path.

    path: (M, 5) waypoint states, M >= 1. Returns the states and the total W2 length.
    """
    if len(path) == 1:
        return np.repeat(path, count, axis=0), 0.0
    seg = w2_distance(*state_to_cov(path[:-1]), *state_to_cov(path[1:]))
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.linspace(0.0, cum[-1], count)
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    t = np.clip((s - cum[k]) / np.maximum(seg[k], 1e-12), 0.0, 1.0)
    m1, s1 = state_to_cov(path[k])
    m2, s2 = state_to_cov(path[k + 1])
    mean, cov = mccann_interpolate(m1, s1, m2, s2, t)
    out = cov_to_state(mean, cov)
    out[0], out[-1] = path[0], path[-1]
    return out, float(cum[-1])
