"""SwarmDiff's pair planner: guided diffusion samples, an exact safety check, and the
SwarmPRM expert as the fallback.

`DiffusionPairPlanner.plan_pairs` (the `macro.PairPlanner` protocol) samples S Gaussian
trajectories for each of the Ka x Kb start/goal pairs, all Ka * Kb * S in one batch (one
model call per denoising step), guided by the paper's costs (`guidance.py`). Every sample
is checked CVaR-safe along its whole length (`SafetyCheck`); per pair the safe sample of
least W2 length wins. Pairs without a safe sample are sampled again with stronger guidance
(`retries`) and from the geodesic prior (`prior_round`), and those still unsafe are planned
by the SwarmPRM expert, whose roadmap is built only then. The winners are shortened by a
few guided steps with half the sampling's safety buffer, kept where they stay safe
(`DiffusionPairPlanner.shorten`). Why a pair fell back is in `last_fallback` (Ka, Kb) (""
if it did not), and the sampling round that found each pair's trajectory in `last_round`
(Ka, Kb) (0 the first, -1 the expert).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely
import torch
from scipy.ndimage import distance_transform_edt

from swarmdiff_planner.compiled import compiled
from swarmdiff_planner.diffusion import (
    LoadedModel,
    NoiseSchedule,
    SamplerConfig,
    context_vector,
    ddim_sample,
    decode_states,
    encode_states,
    load_weights,
    local_field,
    scene_features,
    workspace_esdf,
)
from swarmdiff_planner.gaussian import (
    cvar_factor,
    mccann_interpolate,
    ot_map,
    state_to_cov,
    w2_distance,
    w2_lengths,
)
from swarmdiff_planner.guidance import CostGuide, GuidanceConfig
from swarmdiff_planner.macro import PairPlanner, SwarmPrmPlanner
from swarmdiff_planner.prior import GRID_CELLS, grid_priors
from swarmdiff_planner.world import World

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
VARIANTS = ("swarmdiff", "swarmdiff-a", "swarmdiff-b")


def default_weights(variant: str) -> Path:
    """The shipped weights of a variant: `swarmdiff_planner/weights/<variant>.pt`."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; one of {', '.join(VARIANTS)}")
    path = WEIGHTS_DIR / f"{variant}.pt"
    if not path.exists():
        raise ValueError(f"no weights for {variant} at {path}; make them with `swarmdiff "
                         f"train --variant {variant} ... --export {WEIGHTS_DIR}`")
    return path


# ------------------------------------------------------------------ safety


class SafetyCheck:
    """CVaR safety of Gaussian states and trajectories against the exact map.

    The margin of SwarmPRM (`Roadmap.margin`): s(mu) - sqrt(n^T Sigma n) phi(Phi^-1(1 -
    alpha)) / alpha - radius >= 0 means safe. The grid ESDF d is within two cells of the
    exact distance s (the bound SwarmPRM's clearance relies on), but its normal is wrong
    on the ESDF's ridges, so the grid decides only where it can for every normal:

        d - 2 cells - f sqrt(lambda_max(Sigma)) - radius >= 0   -> safe,
        d + 2 cells - f sqrt(lambda_min(Sigma)) - radius <  0   -> unsafe,

    and the exact margin (polygon distance and its normal by central differences, walls
    included) decides the states in between. The two-cell bound fails for a polygon the
    grid does not hold (a sliver thinner than a cell, an acute tip: the held-out audit
    found a state 0.36 m from a needle whose grid distance read 0.96 m). The boundary of
    every polygon, sampled every half cell, marks the cells it passes through where the
    grid distance there exceeds one cell; d is replaced by the smaller of d and the
    distance field of those cells (scipy's EDT), both read bilinearly: the marked cells'
    centres lie within half a diagonal of the polygon, and interpolation errs by at most
    as much again, so the two-cell slack still holds and the grid's "safe" stays sound.
    A world without polygons (from a map message) uses the grid margin with the grid
    normal and a clearance of radius + 2 cells, as SwarmPRM does.

    Trajectories are checked along the W2 geodesic between consecutive states, every
    `edge_step` metres of W2 length (as SwarmPRM checks its edges); a segment longer than
    `max_subdivisions` steps counts as unsafe.
    """

    def __init__(self, world: World, radius: float, alpha: float, edge_step: float,
                 max_subdivisions: int = 64) -> None:
        self.world = world
        self.radius = radius
        self.factor = cvar_factor(alpha)
        self.slack = 2.0 * world.resolution
        self.edge_step = edge_step
        self.max_subdivisions = max_subdivisions
        self._missed = _missed_field(world)

    def _exact_margin(self, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """(M,) CVaR margin in metres of Gaussians (M, 2), (M, 2, 2) against the exact
        polygons and, with walls, the workspace's edges, linearised along the exact
        distance's gradient at the mean."""
        d, n = self.world.obstacles.signed_distance_and_normal(mean)
        if self.world.walls:
            x0, x1, y0, y1 = self.world.bounds
            edges = np.column_stack([mean[:, 0] - x0, x1 - mean[:, 0], mean[:, 1] - y0,
                                     y1 - mean[:, 1]])
            wall = edges.argmin(1)
            closer = np.flatnonzero(edges[np.arange(len(mean)), wall] < d)
            d[closer] = edges[closer, wall[closer]]
            n[closer] = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])[wall[closer]]
        std = np.sqrt(np.maximum(np.einsum("mi,mij,mj->m", n, cov, n), 0.0))
        return d - std * self.factor - self.radius

    def _bounds(self, mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M,) lower and upper bounds in metres on the exact margin, from the grid."""
        d = self.world.distance(mean)
        half_tr = 0.5 * (cov[:, 0, 0] + cov[:, 1, 1])
        disc = np.sqrt(np.maximum(0.25 * (cov[:, 0, 0] - cov[:, 1, 1]) ** 2
                                  + cov[:, 0, 1] ** 2, 0.0))
        if self._missed is not None:
            d = np.minimum(d, self.world.interpolate(self._missed, mean))
        lower = d - self.slack - self.factor * np.sqrt(half_tr + disc) - self.radius
        upper = d + self.slack - self.factor * np.sqrt(np.maximum(half_tr - disc, 0.0)) \
            - self.radius
        return lower, upper

    def margin_cov(self, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """(M,) metres for means (M, 2), covariances (M, 2, 2); >= 0 exactly when safe."""
        if self.world.obstacles is None:
            d, g = self.world.distance_and_gradient(mean)
            n = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-9)
            std = np.sqrt(np.maximum(np.einsum("mi,mij,mj->m", n, cov, n), 0.0))
            return d - std * self.factor - self.radius - self.slack
        lower, upper = self._bounds(mean, cov)
        out = np.where(lower >= 0, lower, upper)
        open_ = np.flatnonzero((lower < 0) & (upper >= 0))
        if len(open_):
            out[open_] = self._exact_margin(mean[open_], cov[open_])
        return out

    def margin(self, states: np.ndarray) -> np.ndarray:
        """(M,) metres for states (M, 5); >= 0 exactly when safe (`plan_gmm_trajectory`'s
        margin_fn)."""
        return self.margin_cov(*state_to_cov(np.asarray(states, dtype=np.float64)))

    def _least(self, mean: np.ndarray, cov: np.ndarray, group: np.ndarray,
               groups: int) -> np.ndarray:
        """(groups,) least margin over the states of each group (group (M,) ids), with the
        exact margin computed only in groups that the grid does not already fail."""
        out = np.full(groups, np.inf)
        if self.world.obstacles is None:
            np.minimum.at(out, group, self.margin_cov(mean, cov))
            return out
        lower, upper = self._bounds(mean, cov)
        np.minimum.at(out, group, np.where(lower >= 0, lower, upper))
        open_ = np.flatnonzero((lower < 0) & (upper >= 0) & (out[group] >= 0))
        if len(open_):
            np.minimum.at(out, group[open_], self._exact_margin(mean[open_], cov[open_]))
        return out

    def trajectory_margin(self, trajs: np.ndarray) -> np.ndarray:
        """(P,) least margin in metres along trajectories (P, 256, 5): over the states,
        and where those are all safe, along the segments between them (-inf where a
        segment is too long to check). Where a trajectory fails, the value is a bound
        on how badly, not the exact least margin."""
        m, s = state_to_cov(trajs.astype(np.float64))
        p, h = m.shape[:2]
        out = self._least(m.reshape(-1, 2), s.reshape(-1, 2, 2), np.repeat(np.arange(p), h), p)
        rows = np.flatnonzero(out >= 0)
        if len(rows):
            out[rows] = np.minimum(out[rows], self._segment_margin(m[rows], s[rows]))
        return out

    def _segment_margin(self, m: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(P,) least margin strictly inside the segments of means (P, H, 2), covariances
        (P, H, 2, 2), sampled every `edge_step` of W2 length along each geodesic."""
        p, h = m.shape[:2]
        a_m, a_s = m[:, :-1].reshape(-1, 2), s[:, :-1].reshape(-1, 2, 2)
        b_m, b_s = m[:, 1:].reshape(-1, 2), s[:, 1:].reshape(-1, 2, 2)
        length = w2_distance(a_m, a_s, b_m, b_s)
        steps = np.ceil(length / self.edge_step).astype(int).clip(1, self.max_subdivisions)
        # Fractions 1/k, ..., (k-1)/k of a segment cut in k (none when k = 1); the
        # segment's index stands in (margin +inf) so every segment has an entry.
        inner = np.maximum(steps - 1, 0)
        seg = np.repeat(np.arange(len(steps)), inner)
        first = np.cumsum(inner) - inner
        frac = (np.arange(len(seg)) - first[seg] + 1) / steps[seg]
        out = np.full(p, np.inf)
        if len(seg):
            mean, cov = mccann_interpolate(a_m[seg], a_s[seg], b_m[seg], b_s[seg], frac,
                                           a=ot_map(a_s, b_s)[seg])
            out = self._least(mean, cov, seg // (h - 1), p)
        too_long = (length > self.edge_step * self.max_subdivisions).reshape(p, h - 1)
        out[too_long.any(1)] = -np.inf
        return out


def _missed_field(world: World) -> np.ndarray | None:
    """(H, W) metres: distance from every cell centre to the nearest cell that a polygon's
    boundary passes through where the grid distance exceeds one cell (what the grid
    misses: slivers, acute tips); None where there are no such cells or no polygons."""
    if world.obstacles is None:
        return None
    rings = [polygon.exterior for polygon in world.obstacles.polygons]
    step = 0.5 * world.resolution
    points = np.concatenate([shapely.get_coordinates(shapely.line_interpolate_point(
        ring, np.arange(0.0, ring.length, step))) for ring in rings] + [np.zeros((0, 2))])
    points = points[world.distance(points) > world.resolution]
    if not len(points):
        return None
    marked = np.zeros(world.shape, dtype=bool)
    marked[world.cells(points)] = True
    return distance_transform_edt(~marked) * world.resolution


# ------------------------------------------------------------------ the planner


@dataclass(frozen=True)
class DiffusionPlannerConfig:
    """SwarmDiff pair planning.

    samples: trajectories sampled per pair (the safe one of least W2 length wins). On the 60
        held-out maps of bench/macro_planner.py (2026-12-21; samples / shortening steps): 8 / 40
        98.5 % of the pairs valid without the expert, mean path 0.9946 x the expert's;
        6 / 40 98.1 %, 0.9957; 6 / 30 98.1 %, 0.9969; 5 / 30 97.8 %, 0.9968;
        4 / 30 97.4 %, 0.9990. 6 / 30 take a 4 x 4 plan from 1.27 to 0.96 x the expert's
        time (medians of 10 alternating plans, SwarmPRM's roadmap built in each), but in the
        500-robot closed loops (seed 0) env1 middle lost 20 robots to a jam (success 0.96,
        mean path 174.5 against 172.9 m with 8 / 40) and env2 8 (0.984), and env1 dense /
        sparse came out 1.6 / 0.7 m longer: 8 / 40 kept.
    retries: guidance strength factors of the re-sampling rounds for unsafe pairs (see
        `GuidanceConfig.scaled`); then the prior round; then the expert. On 10 held-out maps (160
        pairs, bench/macro_planner.py's set) 8 samples in one round made 52.5 % of the pairs valid
        in 2.2 s per map, against 42.5 % in 3.8 s for 2 samples and two stronger rounds, and 55.6 %
        in 3.4 s with one: a round costs more than it finds.
    prior_round: after the rounds from pure noise, one more for the pairs still unsafe,
        sampled from the geodesic prior (prior.py; `SamplerConfig.prior_abar`): on the 60
        held-out maps of bench/macro_planner.py it takes the pairs valid without the expert
        from 54.2 % to 98.3 % (env1 dense 97.9 %, env2 98.8 %: mostly env2's, whose samples
        from noise cross walls away from the doors); with the 8-step sampler of f2bd2b5
        from 62.8 % to 98.1 %, paths 1.015 x the expert's before the shortening (from abar
        0.95 in 3 steps: 87.5 %, paths 1.011 x).
    prior_grids: the prior round's search grids (prior.py's `GRID_CELLS`, cells along the
        map's longer side); each pair's samples are split evenly between their priors. One
        grid of 120 cells (shipped until 2026-12-21) lost env2's narrow doors: in
        `env2_n500` the pair from the upper start cluster to the upper goal cluster went
        round through the wide doors (the GMM mean path 193 m, the geodesic 173 m). On
        the validation maps (valid without the expert, mean path over the expert's):
        (120) 97.4 %, 0.9939; (120, 240) 96.4 %, 0.9910; (120, 180) 96.9 %, 0.9913;
        (180, 240) 96.9 %, 0.9890; (120, 200) 96.9 %, 0.9928; (120, 180, 240) 97.9 %,
        0.9894; (120, 160, 200) 97.7 %, 0.9898, at 42 ms of Dijkstra more than (120) for a
        4 x 4 plan's prior round against 71 ms. On the held-out maps (120) 98.3 %, 0.9984,
        (120, 160, 200) 98.9 %, 0.9949. The scenarios' references (`swarmdiff plan
        --no-sim`, seed 0): `env2_n20` / `n50` / `n100` / `n500` 182.0 / 183.1 / 185.5 /
        188.5 m -> 175.8 / 178.1 / 185.5 / 181.5 m (`n100` 179.7 / 179.9 m at seeds 1 / 2),
        env1 unchanged.
    shorten, shorten_steps, shorten_every, shorten_momentum: after the rounds every sampled
        pair's trajectory takes `shorten_steps` more guided steps at t = 0 under the
        `shorten` guidance (half the sampling's buffer, transport weight 100), with heavy-ball
        momentum (each step's move is the guided shift plus `shorten_momentum` times the last
        move), checkpointed every `shorten_every` steps: the shortest checkpoint that passes
        the check replaces the trajectory if it is shorter (0 steps: off). The buffer that
        helps the samples clear the check keeps them 0.5 m (on a 200 m map) off the walls, a
        detour the expert, at a margin of about 0, does not make; without any buffer in the
        shortening one robot of env1 dense with 500 robots was pinned on a corner 26 m short
        of its goal. The W2 length falls like a curve-shortening flow, slowly without
        momentum. Validation maps of `SamplerConfig.prior_abar` (24 maps, 374 pairs found,
        mean path over the expert's; 1.0139 unshortened): without momentum 60 steps checked
        every 10 0.9985, 120 / 20 0.9964 (shipped until 2026-12-21), 180 / 20 0.9949
        (transport and collision weights 200 at 60 / 100 / 120 steps: 0.9974 / 0.9965 /
        0.9958; the GP's tau 2e-5 or 1e-6 instead of 5e-6: worse); momentum 0.8: 30 / 10
        0.9958, 40 / 10 0.9947, 40 / 5 0.9939, 60 / 10 0.9930, 80 / 10 0.9924, 120 / 20
        0.9919 (0.5 / 0.7 / 0.9 at 60 / 10: 0.9949 / 0.9937 / 0.9938); on the held-out maps
        with 6 samples 40 / 5 0.9957, 30 / 5 0.9969. A step costs about 1.2-1.5 ms
        for a 4 x 4 plan (small-op overhead). Tried and not kept: visibility
        shortcuts between 17 waypoints of each trajectory (W2 geodesics checked with the
        buffer, the shortest chain by dynamic programming): 1.0026 alone, 0.9943 followed by
        40 steps without momentum, 0.9921 by 120 (+0.29 s per map).
    alpha: CVaR risk level of the safety check (and of the collision cost).
    edge_step: W2 spacing of the safety check along a trajectory, as a fraction of
        min(W, H), at least 0.02 m (SwarmPRM's edge step).
    seed: sampling seed; the same seed gives the same plan.
    compile: run the network and the guidance through torch.compile (`compiled.py`; the
        plans differ from eager ones by float rounding). A 4 x 4 plan on the 2-core VM
        (bench/macro_planner.py's T_macro, 2026-12-25): 0.40-0.43 s against 0.71-0.72 s
        eager, after a one-time compile of about 60 s in the first plan of a process
        (about 20 s with inductor's on-disk cache warm). Off by default: tests and short
        runs would pay the compile, and in `swarmdiff sim` it would compete with the
        controllers for the cores; a ground station that plans many times turns it on.
    threads: torch CPU threads while sampling; 0: every core this process may run on
        (`os.sched_getaffinity`). A 4 x 4 plan on the 2-core VM: 1.7 s with one, 1.1 s
        with two (the network's matrix products scale, the guidance's small ops less),
        but 6.0 s with two beside one busy process (1.9 s with one): where other work
        shares the cores (`swarmdiff sim`), one.
    """

    samples: int = 8
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    retries: tuple[float, ...] = ()
    prior_round: bool = True
    prior_grids: tuple[int, ...] = GRID_CELLS
    shorten: GuidanceConfig = field(
        default_factory=lambda: GuidanceConfig(transport=100.0, buffer=0.00125))
    shorten_steps: int = 40
    shorten_every: int = 5
    shorten_momentum: float = 0.8
    alpha: float = 0.1
    edge_step: float = 0.003
    seed: int = 0
    compile: bool = False
    threads: int = 0

    @property
    def torch_threads(self) -> int:
        """The threads sampling runs on: `threads`, or for 0 this process's cores."""
        return self.threads or len(os.sched_getaffinity(0))


class DiffusionPairPlanner:
    """A `PairPlanner` that samples Gaussian trajectories from a trained denoiser.

    Args:
        loaded: the model (`diffusion.load_weights`).
        world: the map (ESDF for guidance and conditioning, polygons for the check).
        radius: robot radius, metres.
        config: sampling, guidance, check.
        expert: the fallback pair planner; default a `SwarmPrmPlanner` on `world`, whose
            roadmap is built on its first fallback.
    """

    def __init__(self, loaded: LoadedModel, world: World, radius: float,
                 config: DiffusionPlannerConfig | None = None,
                 expert: PairPlanner | None = None) -> None:
        self.loaded = loaded
        self.world = world
        self.radius = radius
        self.config = config or DiffusionPlannerConfig()
        self.expert = expert or SwarmPrmPlanner(world, radius)
        self.schedule = NoiseSchedule(loaded.diffusion)
        x0, x1, y0, y1 = world.bounds
        self.check = SafetyCheck(world, radius, self.config.alpha,
                                 max(self.config.edge_step * min(x1 - x0, y1 - y0), 0.02))
        self._bounds = torch.tensor([world.bounds], dtype=torch.float32)
        esdf = torch.from_numpy(workspace_esdf(world.distance, world.bounds))[None]
        self._scene = scene_features(esdf, self._bounds) if loaded.scene else None
        self._field = torch.from_numpy(local_field(world.distance, world.bounds))[None] \
            if loaded.local else None
        self._denoiser = compiled(loaded.model) if self.config.compile else loaded.model
        self.last_fallback = np.zeros((0, 0), dtype=object)
        self.last_round = np.zeros((0, 0), dtype=int)

    @classmethod
    def from_variant(cls, variant: str, world: World, radius: float,
                     config: DiffusionPlannerConfig | None = None) -> DiffusionPairPlanner:
        """The planner with a variant's shipped weights (`default_weights`)."""
        return cls(load_weights(default_weights(variant)), world, radius, config)

    def margin(self, states: np.ndarray) -> np.ndarray:
        """(M,) CVaR margin of states (M, 5), metres, >= 0 safe: the exact check's
        (`SafetyCheck`), and where the expert has a margin of its own (SwarmPRM's grid
        margin is more conservative on ESDF ridges) the smaller of the two, so that
        endpoints made safe with it are ones the fallback accepts too."""
        own = self.check.margin(states)
        expert = getattr(self.expert, "margin", None)
        return own if expert is None else np.minimum(own, expert(states))

    def sample(self, starts: np.ndarray, goals: np.ndarray, guidance: GuidanceConfig,
               generator: torch.Generator, from_prior: bool = False) -> np.ndarray:
        """Trajectories (P, S, 256, 5) float64 metres for start/goal pairs (P, 5) each,
        S = config.samples, endpoints exactly the given states; from pure noise, or with
        `from_prior` from each pair's geodesic prior (prior.py)."""
        s = self.config.samples
        b = len(starts) * s
        start = torch.as_tensor(np.repeat(starts, s, axis=0), dtype=torch.float32)
        goal = torch.as_tensor(np.repeat(goals, s, axis=0), dtype=torch.float32)
        bounds = self._bounds.expand(b, 4)
        scene = self._scene  # batch 1: one map, its encoding broadcasts
        field = None if self._field is None else self._field.expand(b, -1, -1, -1)
        with torch.no_grad():
            cond = self.loaded.model.condition(context_vector(start, goal, bounds), scene)
        clearance = self.radius + self.check.slack
        guide = CostGuide.for_world(self.world, bounds, clearance, guidance, group=s,
                                    compile=self.config.compile)
        prior = None
        if from_prior:
            grids = self.config.prior_grids
            paths = grid_priors(self.world, starts, goals, clearance, self.config.alpha,
                                grids)                                 # (P, grids, 256, 5)
            # The pair's samples split evenly between the grids' priors, in order.
            paths = paths[:, np.arange(s) * len(grids) // s].reshape(b, -1, 5)
            prior = encode_states(torch.as_tensor(paths, dtype=torch.float32), bounds)
        x = ddim_sample(self._denoiser, self.schedule, cond, encode_states(start, bounds),
                        encode_states(goal, bounds), self.config.sampler, guide, generator,
                        field, prior)
        trajs = decode_states(x, bounds).double().numpy().reshape(len(starts), s, -1, 5)
        trajs[:, :, 0] = starts[:, None]
        trajs[:, :, -1] = goals[:, None]
        return trajs

    @torch.inference_mode()
    def shorten(self, trajs: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Safe trajectories (P, 256, 5) metres with their W2 lengths (P,) metres, each
        replaced by the shortest of its checkpoints along the `config.shorten` steps that
        pass the check, if shorter (`DiffusionPlannerConfig`); returns the trajectories and
        their lengths. Each row's checkpoints are checked shortest first, and only until
        one passes: mostly one check a row instead of one a checkpoint."""
        steps, every = self.config.shorten_steps, max(self.config.shorten_every, 1)
        trajs, lengths = trajs.copy(), lengths.copy()
        if not len(trajs) or steps <= 0:
            return trajs, lengths
        bounds = self._bounds.expand(len(trajs), 4)
        guide = CostGuide.for_world(self.world, bounds, self.radius + self.check.slack,
                                    self.config.shorten, compile=self.config.compile)
        x = encode_states(torch.as_tensor(trajs, dtype=torch.float32), bounds)
        ends = x[:, [0, -1]].clone()
        variance = self.schedule.posterior_variance(1, 0)
        velocity = torch.zeros_like(x)
        checkpoints = []
        for step in range(1, steps + 1):
            velocity = self.config.shorten_momentum * velocity + guide.shift(x, variance, bounds)
            x += velocity
            x[:, [0, -1]] = ends
            if step % every == 0 or step == steps:
                checkpoints.append(decode_states(x, bounds).double().numpy())
        cands = np.stack(checkpoints)                                   # (C, P, 256, 5)
        cands[:, :, [0, -1]] = trajs[None, :, [0, -1]]
        cand_lengths = w2_lengths(cands)                                # (C, P)
        order = np.argsort(cand_lengths, axis=0, kind="stable")
        rows = np.arange(len(trajs))
        for rank in range(len(cands)):
            pick = order[rank, rows]
            shorter = cand_lengths[pick, rows] < lengths[rows]
            rows, pick = rows[shorter], pick[shorter]
            if not len(rows):
                break
            safe = self.check.trajectory_margin(cands[pick, rows]) >= 0
            trajs[rows[safe]] = cands[pick[safe], rows[safe]]
            lengths[rows[safe]] = cand_lengths[pick[safe], rows[safe]]
            rows = rows[~safe]
        return trajs, lengths

    def warm_up(self) -> float:
        """Plan one 4 x 4 problem on this map and discard it, so that a compiled planner
        (`DiffusionPlannerConfig.compile`) compiles before its first real plan; returns the
        seconds it took. Starts and goals are the points of greatest clearance in four
        horizontal bands of the map's left and right thirds, each a Gaussian a quarter of
        that clearance wide."""
        height, width = self.world.shape
        centres = self.world.cell_centres()
        points = []
        for c0, c1 in ((0, width // 3), (width - width // 3, width)):
            for band in np.array_split(np.arange(height), 4):
                esdf = self.world.esdf[band[0]:band[-1] + 1, c0:c1]
                r, c = np.unravel_index(np.argmax(esdf), esdf.shape)
                sigma = max(0.25 * float(esdf[r, c]), 1e-3)
                points.append([*centres[band[0] + r, c0 + c], sigma, sigma, 0.0])
        states = np.array(points)
        t0 = time.perf_counter()
        self.plan_pairs(states[:4], states[4:], np.zeros((4, 4)))
        return time.perf_counter() - t0

    def plan_pairs(self, starts: np.ndarray, goals: np.ndarray,
                   min_scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """starts (Ka, 5), goals (Kb, 5) -> trajectories (Ka, Kb, 256, 5) metres and W2
        lengths (Ka, Kb) metres (+inf, NaN states, where even the expert failed).

        `min_scale` is only passed on to the expert (the model learnt unfloored paths).
        Sets `last_fallback` (Ka, Kb) of str and `last_round` (Ka, Kb).
        """
        before = torch.get_num_threads()
        torch.set_num_threads(self.config.torch_threads)
        try:
            return self._plan_pairs(np.asarray(starts, dtype=np.float64),
                                    np.asarray(goals, dtype=np.float64), min_scale)
        finally:
            torch.set_num_threads(before)

    def _plan_pairs(self, starts: np.ndarray, goals: np.ndarray,
                    min_scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ka, kb = len(starts), len(goals)
        ia, ib = np.divmod(np.arange(ka * kb), kb)
        trajs = np.full((ka * kb, 256, 5), np.nan)
        costs = np.full(ka * kb, np.inf)
        worst = np.full(ka * kb, -np.inf)  # best sample's least margin, for the reason
        found_in = np.full(ka * kb, -1)
        todo = np.arange(ka * kb)
        rounds = [(factor, False) for factor in (1.0, *self.config.retries)]
        rounds += [(1.0, True)] if self.config.prior_round else []
        for round_, (factor, from_prior) in enumerate(rounds):
            gen = torch.Generator().manual_seed(self.config.seed * 7919 + round_)
            guidance = self.config.guidance if factor == 1.0 else \
                self.config.guidance.scaled(factor)
            cand = self.sample(starts[ia[todo]], goals[ib[todo]], guidance, gen, from_prior)
            p, s = cand.shape[:2]
            margin = self.check.trajectory_margin(cand.reshape(p * s, 256, 5)).reshape(p, s)
            length = w2_lengths(cand)
            score = np.where(margin >= 0, length, np.inf)
            best = score.argmin(1)
            ok = np.isfinite(score[np.arange(p), best])
            trajs[todo[ok]] = cand[np.flatnonzero(ok), best[ok]]
            costs[todo[ok]] = score[np.flatnonzero(ok), best[ok]]
            found_in[todo[ok]] = round_
            worst[todo] = np.maximum(worst[todo], margin.max(1))
            todo = todo[~ok]
            if not len(todo):
                break
        found = np.flatnonzero(found_in >= 0)
        trajs[found], costs[found] = self.shorten(trajs[found], costs[found])
        reasons = np.full(ka * kb, "", dtype=object)
        if len(todo):
            rows, cols = np.unique(ia[todo]), np.unique(ib[todo])
            sub_t, sub_c = self.expert.plan_pairs(starts[rows], goals[cols],
                                                  np.asarray(min_scale)[np.ix_(rows, cols)])
            r, c = np.searchsorted(rows, ia[todo]), np.searchsorted(cols, ib[todo])
            trajs[todo], costs[todo] = sub_t[r, c], sub_c[r, c]
            for k, pair in enumerate(todo):
                found = "SwarmPRM expert" if np.isfinite(sub_c[r[k], c[k]]) else \
                    "SwarmPRM expert found no path either"
                reasons[pair] = (f"unsafe after {len(rounds)} sampling rounds (best least "
                                 f"CVaR margin {worst[pair]:.2f} m); {found}")
        self.last_fallback = reasons.reshape(ka, kb)
        self.last_round = found_in.reshape(ka, kb)
        return trajs.reshape(ka, kb, 256, 5), costs.reshape(ka, kb)
