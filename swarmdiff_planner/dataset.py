"""The SwarmPRM training dataset: expert Gaussian trajectories on random maps, in shards.

Maps. Map `i` of a dataset with base seed `S` draws everything from
`numpy.random.SeedSequence([S, i])`: its generator seed, mirror flips, start/goal
placement, endpoint Gaussians and roadmap seed. Its kind (`KINDS`) follows a golden-ratio
(Weyl) sequence over the cumulative `mix` weights, so every prefix of the maps has nearly
the mix's proportions. Kinds: `env1_sparse`, `env1_middle`, `env1_dense`, `env2`
(200 m x 160 m, point robots of 0.2 m) and `scatter`, `maze` (8 m x 6 m lab arenas,
Wheeltec R550 of 0.25 m), all from `generators.generate`. With `flip`, each map is
mirrored in x and/or y (chosen at random), which varies the nearly fixed lab layouts.

Endpoints and experts. Per map: one `Roadmap` (`sim_nodes` or `lab_nodes` nodes) on a
`World` at `sim_resolution` / `lab_resolution` (the roadmap pads the robot radius with
the grid's error). Start and goal Gaussians have means uniform in a region, sigmas
log-uniform in the roadmap's `[sigma_min, sigma_max]`, rho uniform in
`[-rho_max, rho_max]`, and are kept only if CVaR-safe both by `roadmap.margin >= 0` and by
`exact_margins >= 0` (exact polygons: the grid normal is wrong on the ESDF's ridges).
Placement is `across` (starts in a band at one end of a random axis, goals in the band at
the other end; direction random) or, for a `random_placement` fraction of maps, `random`
(anywhere). One `Roadmap.query` of `Ka x Kb` (`Ka = ceil(sqrt(K))`, `Kb = ceil(K / Ka)`)
gives the paths; every state of every path is audited with `exact_margins` and a path with
an unsafe state is dropped; up to `K = pairs_per_map` of the rest are kept (a seeded
choice), so a map yields fewer than K only when more than `Ka * Kb - K` pairs fail.

Files in the output directory:

- `shard_NNNNN.npz`: maps `[N * shard_maps, (N + 1) * shard_maps)`. Per trajectory (M):
  `trajectories (M, 256, 5) float32` Gaussian states `[x, y, sigma_x, sigma_y, rho]` in
  metres, evenly spaced in W2 arc length; `starts`, `goals (M, 5) float32`, equal to the
  first and last state; `lengths (M,) float32` W2 length in metres; `map_index (M,)
  int32`, the global map id. Per map (N): `map_ids (N,) int32`; `kinds (N,) str`;
  `map_seeds (N,) int64` (the `generate` seed); `flips (N, 2) bool` (mirrored in x, y);
  `placements (N,) str`; `bounds (N, 4) float64` `(x_min, x_max, y_min, y_max)` metres;
  `radius (N,) float32` metres; `esdf (N, 64, 64) float32`, see below;
  `pairs_queried`, `pairs_failed`, `pairs_unsafe`, `endpoint_candidates`,
  `endpoint_rejected (N,) int32` (queries made / without a path / dropped by the audit;
  endpoint Gaussians drawn / rejected as unsafe);
  `obstacle_counts (N,) int32` polygons per map, `obstacle_sizes (P,) int32` vertices
  per polygon, `obstacle_xy (V, 2) float64` the vertices in metres, after flipping.
- `metadata.json`: config, code version, counts, per-shard checksums, per-run timing.

Conditioning ESDF: `esdf[n, r, c]` is the map's signed distance (walls included, metres,
negative inside obstacles) at `(x_min + (c + 0.5) * W / 64, y_min + (r + 0.5) * H / 64)`
divided by `max(W, H)` (W, H the workspace width and height): row 0 at `y_min`, the
`World` layout, unit-free so 8 m arenas and 200 m maps share one scale.

Shards are written to a temporary file and renamed, so a shard file exists only once
complete; a rerun with the same config resumes by making the missing shards only. Shard
bytes depend only on the config (fixed zip timestamps), so runs are byte-identical.
Unreadable, truncated or tampered shards raise `DatasetError` naming the file.
"""

from __future__ import annotations

import bisect
import contextlib
import dataclasses
import hashlib
import json
import math
import os
import subprocess
import time
import zipfile
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from datetime import datetime, timezone
from importlib import metadata as importlib_metadata
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from swarmdiff_planner.gaussian import cvar_factor, state_to_cov
from swarmdiff_planner.generators import generate
from swarmdiff_planner.geometry import Obstacles
from swarmdiff_planner.gmm_trajectory import HORIZON
from swarmdiff_planner.swarmprm import Roadmap, RoadmapConfig
from swarmdiff_planner.world import World

FORMAT = "swarmdiff-dataset"
FORMAT_VERSION = 1
METADATA_FILE = "metadata.json"

# kind -> (generators.generate env, density); lab kinds are the 8 m x 6 m arenas.
KINDS: dict[str, tuple[str, str | None]] = {
    "env1_sparse": ("env1", "sparse"),
    "env1_middle": ("env1", "middle"),
    "env1_dense": ("env1", "dense"),
    "env2": ("env2", None),
    "scatter": ("scatter", None),
    "maze": ("maze", None),
}
LAB_KINDS = ("scatter", "maze")
PLACEMENTS = ("across", "random")
DEFAULT_MIX: tuple[tuple[str, float], ...] = (
    ("env1_sparse", 0.2), ("env1_middle", 0.2), ("env1_dense", 0.2),
    ("env2", 0.2), ("scatter", 0.1), ("maze", 0.1),
)

_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)
_ENDPOINT_ROUNDS = 20  # batches of candidates tried per endpoint set before giving up
# Grid distance error allowed for in the audit's shortcut: a rasterised ESDF reads up to
# res / sin(angle / 2) too far at an obstacle tip, so 4 cells cover tips down to 29 degrees.
_AUDIT_PAD_CELLS = 4.0

# Shard schema: name -> (dtype, shape after the leading count). Per trajectory, per map.
_TRAJ_FIELDS: dict[str, tuple[str, tuple[int, ...]]] = {
    "trajectories": ("float32", (HORIZON, 5)),
    "starts": ("float32", (5,)),
    "goals": ("float32", (5,)),
    "lengths": ("float32", ()),
    "map_index": ("int32", ()),
}
_MAP_FIELDS: dict[str, tuple[str, tuple[int, ...]]] = {
    "map_ids": ("int32", ()),
    "kinds": ("U", ()),
    "map_seeds": ("int64", ()),
    "flips": ("bool", (2,)),
    "placements": ("U", ()),
    "bounds": ("float64", (4,)),
    "radius": ("float32", ()),
    "esdf": ("float32", (None, None)),
    "pairs_queried": ("int32", ()),
    "pairs_failed": ("int32", ()),
    "pairs_unsafe": ("int32", ()),
    "endpoint_candidates": ("int32", ()),
    "endpoint_rejected": ("int32", ()),
    "obstacle_counts": ("int32", ()),
}
_OBSTACLE_FIELDS: dict[str, tuple[str, tuple[int, ...]]] = {
    "obstacle_sizes": ("int32", ()),
    "obstacle_xy": ("float64", (2,)),
}
# BLAS / OpenMP pools read these at import: one thread per worker, or 2 workers on 2 cores
# run 4+ threads (numpy's batched 2x2 eigvalsh in the roadmap margin measured ~20% slower).
_ONE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
_STAGES = ("generate", "world", "roadmap", "endpoints", "query", "audit", "esdf")


class DatasetError(ValueError):
    """A dataset directory or shard is missing, corrupt, truncated or inconsistent.

    The message is one line naming the file.
    """

    def __init__(self, path: Path | str, problem: str) -> None:
        self.path, self.problem = Path(path), problem
        super().__init__(" ".join(f"{path}: {problem}".split()))


@dataclass(frozen=True)
class DatasetConfig:
    """What a dataset contains; equal configs give byte-identical shards.

    Lengths in metres. `mix` is `(kind, weight)` pairs, weights positive (normalised).
    """

    maps: int
    pairs_per_map: int = 42
    seed: int = 0
    shard_maps: int = 25
    mix: tuple[tuple[str, float], ...] = DEFAULT_MIX
    sim_resolution: float = 0.2   # ESDF cell of the 200 m x 160 m maps
    lab_resolution: float = 0.05  # ESDF cell of the 8 m x 6 m arenas
    sim_nodes: int = 6000         # roadmap nodes per 200 m x 160 m map
    lab_nodes: int = 3000         # roadmap nodes per arena
    alpha: float = 0.1            # CVaR risk level
    random_placement: float = 0.25  # fraction of maps with start and goal anywhere
    band: float = 0.25            # `across` bands: this fraction of the axis at each end
    esdf_size: int = 64           # conditioning ESDF is esdf_size x esdf_size
    flip: bool = True             # mirror maps at random

    def __post_init__(self) -> None:
        for name in ("maps", "pairs_per_map", "shard_maps", "sim_nodes", "lab_nodes",
                     "esdf_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: must be a positive integer, got {value!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed: must be a non-negative integer, got {self.seed!r}")
        if not self.mix:
            raise ValueError("mix: needs at least one kind")
        for kind, weight in self.mix:
            if kind not in KINDS:
                raise ValueError(f"mix: unknown kind {kind!r} (one of {', '.join(KINDS)})")
            if not weight > 0.0:
                raise ValueError(f"mix: weight of {kind} must be positive, got {weight}")
        if len({k for k, _ in self.mix}) != len(self.mix):
            raise ValueError("mix: a kind appears twice")
        for name in ("sim_resolution", "lab_resolution"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name}: must be positive, got {getattr(self, name)}")
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha: must be in (0, 1), got {self.alpha}")
        if not 0.0 <= self.random_placement <= 1.0:
            raise ValueError(f"random_placement: must be in [0, 1], got {self.random_placement}")
        if not 0.0 < self.band <= 0.5:
            raise ValueError(f"band: must be in (0, 0.5], got {self.band}")

    @property
    def shards(self) -> int:
        """Number of shard files."""
        return -(-self.maps // self.shard_maps)

    def shard_range(self, shard: int) -> range:
        """Global map ids of shard `shard`."""
        return range(shard * self.shard_maps, min((shard + 1) * self.shard_maps, self.maps))

    def kind(self, index: int) -> str:
        """Kind of map `index`: the Weyl point frac(0.5 + index * golden) in the mix."""
        weights = np.array([w for _, w in self.mix], dtype=np.float64)
        edges = np.cumsum(weights / weights.sum())[:-1].tolist()
        u = (0.5 + index * _GOLDEN) % 1.0
        return self.mix[bisect.bisect_right(edges, u)][0]

    def resolution(self, kind: str) -> float:
        """ESDF cell [m] of a map kind's World: `lab_resolution` for the lab arenas."""
        return self.lab_resolution if kind in LAB_KINDS else self.sim_resolution

    def map_rng(self, index: int) -> np.random.Generator:
        """The generator every random draw of map `index` comes from; its first draw is
        the map's generator seed."""
        return np.random.default_rng(np.random.SeedSequence([self.seed, index]))

    def generator_seeds(self) -> np.ndarray:
        """(maps,) int64: each map's `generate` seed (the `map_seeds` of the dataset this
        config makes), without making the maps: a held-out set is checked against a
        training set that is not on disk."""
        return np.array([self.map_rng(i).integers(2**31) for i in range(self.maps)],
                        dtype=np.int64)

    def to_json(self) -> dict:
        """JSON-ready dict (mix as a list of [kind, weight])."""
        data = dataclasses.asdict(self)
        data["mix"] = [[k, w] for k, w in self.mix]
        return data

    @staticmethod
    def from_json(data: dict) -> DatasetConfig:
        """Inverse of `to_json`."""
        return DatasetConfig(**{**data, "mix": tuple((k, float(w)) for k, w in data["mix"])})


@dataclass(frozen=True)
class Dataset:
    """Arrays of one shard or of a whole dataset (see the module docstring for units).

    Per trajectory (M): trajectories (M, 256, 5), starts, goals (M, 5), lengths (M,),
    map_index (M,) global map ids. Per map (N): the `_MAP_FIELDS` arrays, map_ids (N,).
    Obstacles: obstacle_sizes (P,), obstacle_xy (V, 2). For a whole dataset
    `map_ids == arange(N)`, so `map_index` indexes the per-map arrays directly.
    """

    trajectories: np.ndarray
    starts: np.ndarray
    goals: np.ndarray
    lengths: np.ndarray
    map_index: np.ndarray
    map_ids: np.ndarray
    kinds: np.ndarray
    map_seeds: np.ndarray
    flips: np.ndarray
    placements: np.ndarray
    bounds: np.ndarray
    radius: np.ndarray
    esdf: np.ndarray
    pairs_queried: np.ndarray
    pairs_failed: np.ndarray
    pairs_unsafe: np.ndarray
    endpoint_candidates: np.ndarray
    endpoint_rejected: np.ndarray
    obstacle_counts: np.ndarray
    obstacle_sizes: np.ndarray
    obstacle_xy: np.ndarray

    def __len__(self) -> int:
        return len(self.trajectories)

    @property
    def n_maps(self) -> int:
        """Number of maps N."""
        return len(self.map_ids)

    def arrays(self) -> dict[str, np.ndarray]:
        """Every field by name, as stored in a shard."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def obstacles(self, row: int) -> list[np.ndarray]:
        """Obstacle polygons (V_i, 2) in metres of the map in per-map row `row`."""
        poly = np.concatenate([[0], np.cumsum(self.obstacle_counts)])
        vert = np.concatenate([[0], np.cumsum(self.obstacle_sizes)])
        return [self.obstacle_xy[vert[p]:vert[p + 1]] for p in range(poly[row], poly[row + 1])]


@dataclass(frozen=True)
class GenerationSummary:
    """What one `generate_dataset` call did."""

    directory: Path
    shards_made: tuple[int, ...]
    maps_made: int
    trajectories_made: int
    wall_s: float
    metadata: dict


# ------------------------------------------------------------------------ one map


@dataclass(frozen=True)
class _MapResult:
    """Everything a worker returns for one map; `timing` in CPU seconds per stage."""

    index: int
    trajectories: np.ndarray
    lengths: np.ndarray
    per_map: dict[str, np.ndarray | str | int]
    obstacles: list[np.ndarray]
    timing: dict[str, float]


def _sample_endpoints(rng: np.random.Generator, roadmap: Roadmap,
                      exact: Callable[[np.ndarray], np.ndarray],
                      region: tuple[float, float, float, float],
                      count: int) -> tuple[np.ndarray, int, int]:
    """Up to `count` Gaussian states (count, 5) with means in `region`
    `(x_min, x_max, y_min, y_max)` metres, safe both for the roadmap (grid) and `exact`
    (states (S, 5) -> margins (S,)); also the candidates drawn and rejected."""
    cfg = roadmap.config
    batch = max(64, 4 * count)
    kept: list[np.ndarray] = []
    have = drawn = 0
    for _ in range(_ENDPOINT_ROUNDS):
        mean = rng.uniform([region[0], region[2]], [region[1], region[3]], (batch, 2))
        sigma = np.exp(rng.uniform(np.log(cfg.sigma_min), np.log(cfg.sigma_max), (batch, 2)))
        rho = rng.uniform(-cfg.rho_max, cfg.rho_max, (batch, 1))
        states = np.concatenate([mean, sigma, rho], axis=1)
        # The grid normal is wrong on the ESDF's ridges (between two obstacles it points
        # along the ridge), so an elongated Gaussian can pass the grid check and fail exactly.
        safe = np.flatnonzero((roadmap.margin(states) >= 0) & (exact(states) >= 0))
        safe = safe[: count - have]
        kept.append(states[safe])
        have += len(safe)
        # Count candidates up to the last one used, so the rates do not depend on `batch`.
        drawn += int(safe[-1]) + 1 if have == count else batch
        if have == count:
            break
    states = np.concatenate(kept)
    return states, drawn, drawn - len(states)


def _exactly_safe(states: np.ndarray, world: World,
                  exact: Callable[[np.ndarray], np.ndarray], radius: float,
                  factor: float) -> np.ndarray:
    """(S,) bool: `exact(states) >= 0` for states (S, 5), evaluated only where the grid
    leaves less room than the Gaussian's major axis needs (`factor` its CVaR multiplier)
    plus `_AUDIT_PAD_CELLS` cells of grid error: elsewhere every normal is safe."""
    _, cov = state_to_cov(states)
    half_trace = 0.5 * (cov[:, 0, 0] + cov[:, 1, 1])
    major = half_trace + np.hypot(0.5 * (cov[:, 0, 0] - cov[:, 1, 1]), cov[:, 0, 1])
    room = world.distance(states[:, :2]) - np.sqrt(major) * factor - radius
    near = room < _AUDIT_PAD_CELLS * world.resolution
    safe = np.ones(len(states), dtype=bool)
    safe[near] = exact(states[near]) >= 0
    return safe


def _regions(rng: np.random.Generator, bounds: tuple[float, float, float, float],
             config: DatasetConfig) -> tuple[str, tuple, tuple]:
    """Placement name and the start and goal regions (x_min, x_max, y_min, y_max)."""
    if rng.random() < config.random_placement:
        return "random", bounds, bounds
    axis = int(rng.integers(2))
    lo, hi = bounds[2 * axis], bounds[2 * axis + 1]
    width = config.band * (hi - lo)
    first, last = list(bounds), list(bounds)
    first[2 * axis + 1] = lo + width
    last[2 * axis] = hi - width
    if rng.random() < 0.5:
        first, last = last, first
    return "across", tuple(first), tuple(last)


def _make_map(config: DatasetConfig, index: int) -> _MapResult:
    """Generate map `index`, its endpoints and expert trajectories (float64)."""
    timing = dict.fromkeys(_STAGES, 0.0)
    clock = time.process_time()  # CPU time: stage costs stay comparable on a busy machine

    def lap(stage: str) -> None:
        nonlocal clock
        now = time.process_time()
        timing[stage] += now - clock
        clock = now

    rng = config.map_rng(index)
    kind = config.kind(index)
    env, density = KINDS[kind]
    map_seed = int(rng.integers(2**31))  # first: DatasetConfig.generator_seeds
    roadmap_seed = int(rng.integers(2**31))
    flips = rng.random(2) < 0.5 if config.flip else np.zeros(2, dtype=bool)
    scenario = generate(env, density, 1, map_seed)
    ws = scenario.workspace
    bounds = (ws.x_min, ws.x_max, ws.y_min, ws.y_max)
    centre = np.array([ws.x_min + ws.x_max, ws.y_min + ws.y_max])
    polygons = [np.where(flips, centre - v, v) for v in scenario.obstacle_vertices]
    obstacles = Obstacles(polygons)
    lap("generate")

    lab = kind in LAB_KINDS
    world = World.from_obstacles(bounds, obstacles, config.resolution(kind), walls=True)
    lap("world")
    roadmap = Roadmap(world, bounds, RoadmapConfig.for_workspace(
        ws.width, ws.height, scenario.radius, n_nodes=config.lab_nodes if lab else config.sim_nodes,
        alpha=config.alpha, seed=roadmap_seed))
    lap("roadmap")

    k = config.pairs_per_map
    ka = math.ceil(math.sqrt(k))
    kb = math.ceil(k / ka)
    placement, start_region, goal_region = _regions(rng, bounds, config)

    def exact(states: np.ndarray) -> np.ndarray:
        return exact_margins(states, obstacles, bounds, scenario.radius, config.alpha)

    starts, drawn_a, rejected_a = _sample_endpoints(rng, roadmap, exact, start_region, ka)
    goals, drawn_b, rejected_b = _sample_endpoints(rng, roadmap, exact, goal_region, kb)
    choice = rng.permutation(len(starts) * len(goals))
    lap("endpoints")

    if len(starts) and len(goals):
        trajs, lengths = roadmap.query(starts, goals)
    else:
        trajs = np.zeros((len(starts), len(goals), HORIZON, 5))
        lengths = np.full((len(starts), len(goals)), np.inf)
    trajs = trajs.reshape(-1, HORIZON, 5)
    found = np.isfinite(lengths.ravel())
    lap("query")
    # The roadmap checks its grid margin at points along each edge; audit every state.
    safe = found.copy()
    if found.any():
        states = trajs[found].reshape(-1, 5)
        safe[found] = _exactly_safe(states, world, exact, scenario.radius,
                                    cvar_factor(config.alpha)).reshape(-1, HORIZON).all(axis=1)
    keep = np.sort(choice[safe[choice]][:k])
    lap("audit")

    scale = max(ws.width, ws.height)
    n = config.esdf_size
    xs = ws.x_min + (np.arange(n) + 0.5) * ws.width / n
    ys = ws.y_min + (np.arange(n) + 0.5) * ws.height / n
    esdf = world.distance(np.stack(np.meshgrid(xs, ys), axis=-1)) / scale
    lap("esdf")

    per_map = {
        "map_ids": index, "kinds": kind, "map_seeds": map_seed, "flips": flips,
        "placements": placement, "bounds": np.array(bounds), "radius": scenario.radius,
        "esdf": esdf, "pairs_queried": int(found.size), "pairs_failed": int((~found).sum()),
        "pairs_unsafe": int((found & ~safe).sum()),
        "endpoint_candidates": drawn_a + drawn_b, "endpoint_rejected": rejected_a + rejected_b,
        "obstacle_counts": len(polygons),
    }
    return _MapResult(index, trajs[keep], lengths.ravel()[keep],
                      per_map, polygons, timing)


def _worker_init() -> None:
    torch.set_num_threads(1)


def _worker(task: tuple[DatasetConfig, int]) -> _MapResult:
    return _make_map(*task)


@contextlib.contextmanager
def _environment(values: dict[str, str]) -> Iterator[None]:
    """Set environment variables (processes started meanwhile inherit them), then restore."""
    before = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in before.items():
            if value is None:
                os.environ.pop(key)
            else:
                os.environ[key] = value


@contextlib.contextmanager
def _one_torch_thread() -> Iterator[None]:
    """Run inline with one torch thread (the Gaussian math thrashes with more), then restore."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


# ------------------------------------------------------------------------ shards


def shard_name(shard: int) -> str:
    """File name of shard `shard`."""
    return f"shard_{shard:05d}.npz"


def _assemble(results: list[_MapResult]) -> dict[str, np.ndarray]:
    """Shard arrays from the results of consecutive maps, in schema dtypes."""
    out: dict[str, np.ndarray] = {
        "trajectories": np.concatenate([r.trajectories for r in results]),
        "lengths": np.concatenate([r.lengths for r in results]),
        "map_index": np.concatenate([np.full(len(r.lengths), r.index) for r in results]),
    }
    out["starts"] = out["trajectories"][:, 0]
    out["goals"] = out["trajectories"][:, -1]
    for name in _MAP_FIELDS:
        out[name] = np.array([r.per_map[name] for r in results])
    polygons = [p for r in results for p in r.obstacles]
    out["obstacle_sizes"] = np.array([len(p) for p in polygons])
    out["obstacle_xy"] = np.concatenate(polygons) if polygons else np.zeros((0, 2))
    schema = {**_TRAJ_FIELDS, **_MAP_FIELDS, **_OBSTACLE_FIELDS}
    return {name: np.ascontiguousarray(out[name], dtype=None if schema[name][0] == "U"
                                       else schema[name][0]) for name in schema}


def _write_atomic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write an .npz with fixed timestamps to a temporary file, fsync, then rename."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as archive:
        for name, array in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_TIME)
            with archive.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, array, allow_pickle=False)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _check_schema(path: Path, data: dict[str, np.ndarray]) -> None:
    counts = {"trajectory": len(data["trajectories"]), "map": len(data["map_ids"]),
              "polygon": len(data["obstacle_sizes"]), "vertex": len(data["obstacle_xy"])}
    groups = [(_TRAJ_FIELDS, "trajectory"), (_MAP_FIELDS, "map")]
    groups += [({"obstacle_sizes": _OBSTACLE_FIELDS["obstacle_sizes"]}, "polygon"),
               ({"obstacle_xy": _OBSTACLE_FIELDS["obstacle_xy"]}, "vertex")]
    for fields, per in groups:
        for name, (dtype, shape) in fields.items():
            a = data[name]
            ok_dtype = a.dtype.kind == "U" if dtype == "U" else a.dtype == np.dtype(dtype)
            ok_shape = a.ndim == 1 + len(shape) and len(a) == counts[per] and all(
                s is None or s == t for s, t in zip(shape, a.shape[1:], strict=True))
            if not (ok_dtype and ok_shape):
                raise DatasetError(path, f"array {name} has dtype {a.dtype} shape {a.shape}, "
                                         f"expected {dtype} with {counts[per]} rows per {per}")
    if data["obstacle_counts"].sum() != counts["polygon"]:
        raise DatasetError(path, "obstacle_counts do not add up to the polygons stored")
    if data["obstacle_sizes"].sum() != counts["vertex"]:
        raise DatasetError(path, "obstacle_sizes do not add up to the vertices stored")


def load_shard(path: Path | str) -> Dataset:
    """Read and check one shard file. Raises DatasetError (one line, naming the file) if it
    is missing, truncated, corrupt (zip CRC) or does not follow the schema."""
    path = Path(path)
    names = set(_TRAJ_FIELDS) | set(_MAP_FIELDS) | set(_OBSTACLE_FIELDS)
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = names - set(npz.files)
            if missing:
                raise DatasetError(path, f"not a dataset shard: missing {sorted(missing)}")
            data = {name: npz[name] for name in names}
    except DatasetError:
        raise
    except FileNotFoundError:
        raise DatasetError(path, "shard file is missing") from None
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        raise DatasetError(path, f"corrupt or truncated shard ({exc})") from None
    _check_schema(path, data)
    return Dataset(**data)


def _concat(parts: list[Dataset]) -> Dataset:
    return Dataset(**{f.name: np.concatenate([getattr(p, f.name) for p in parts])
                      for f in dataclasses.fields(Dataset)})


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _read_metadata(directory: Path) -> dict | None:
    path = directory / METADATA_FILE
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(path, f"unreadable metadata ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise DatasetError(path, f"not a {FORMAT} metadata file")
    if data.get("format_version") != FORMAT_VERSION:
        raise DatasetError(path, f"format version {data.get('format_version')}, "
                                 f"this code reads {FORMAT_VERSION}")
    return data


def _write_metadata(directory: Path, data: dict) -> None:
    path = directory / METADATA_FILE
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


def load_dataset(directory: Path | str) -> Dataset:
    """All shards of a complete dataset, concatenated, checked against the metadata's
    checksums. Raises DatasetError naming the offending file."""
    directory = Path(directory)
    meta = _read_metadata(directory)
    if meta is None:
        raise DatasetError(directory / METADATA_FILE, "missing: not a dataset directory")
    if not meta.get("complete"):
        raise DatasetError(directory / METADATA_FILE,
                           "dataset incomplete: rerun `swarmdiff dataset` to resume it")
    parts = []
    for entry in meta["shards"]:
        path = directory / entry["file"]
        if not path.exists():
            raise DatasetError(path, "shard file is missing")
        if _sha256(path) != entry["sha256"]:
            raise DatasetError(path, "checksum differs from metadata.json (corrupt or replaced)")
        parts.append(load_shard(path))
    return _concat(parts)


# ------------------------------------------------------------------------ generation


def _code_version() -> dict[str, str | None]:
    try:
        package = importlib_metadata.version("swarmdiff")
    except importlib_metadata.PackageNotFoundError:
        package = None
    try:
        git = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"],
                             cwd=Path(__file__).parent, capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        git = None
    return {"package": package, "git": git}


def _counts(config: DatasetConfig, shards: list[Dataset]) -> dict:
    ds = _concat(shards)
    per_kind = {}
    for kind in KINDS:
        rows = ds.kinds == kind
        if rows.any():
            per_kind[kind] = {"maps": int(rows.sum()),
                              "trajectories": int(np.isin(ds.map_index, ds.map_ids[rows]).sum())}
    return {
        "maps": ds.n_maps, "trajectories": len(ds), "shards": len(shards),
        "per_kind": per_kind,
        "maps_short": int((np.bincount(ds.map_index, minlength=config.maps)
                           < config.pairs_per_map).sum()),
        "pairs_queried": int(ds.pairs_queried.sum()), "pairs_failed": int(ds.pairs_failed.sum()),
        "pairs_unsafe": int(ds.pairs_unsafe.sum()),
        "endpoint_candidates": int(ds.endpoint_candidates.sum()),
        "endpoint_rejected": int(ds.endpoint_rejected.sum()),
    }


def _prepare(directory: Path, config: DatasetConfig) -> dict:
    """Create or reopen `directory`; the metadata, whose config must equal `config`."""
    directory.mkdir(parents=True, exist_ok=True)
    for stale in directory.glob(".*.tmp"):
        stale.unlink()
    meta = _read_metadata(directory)
    if meta is None:
        if any(directory.glob("shard_*.npz")):
            raise DatasetError(directory, f"holds shards but no {METADATA_FILE}; "
                                          "use an empty directory")
        meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "config": config.to_json(),
                "code_version": _code_version(), "complete": False, "runs": []}
        _write_metadata(directory, meta)
        return meta
    if meta.get("config") != config.to_json():
        old = meta.get("config") or {}
        diff = [k for k in config.to_json() if old.get(k) != config.to_json()[k]]
        raise DatasetError(directory / METADATA_FILE,
                           f"was made with other parameters ({', '.join(diff) or 'unknown'}); "
                           "use another output directory")
    return meta


def generate_dataset(directory: Path | str, config: DatasetConfig, workers: int = 1,
                     progress: bool = True) -> GenerationSummary:
    """Make the missing shards of the dataset `config` in `directory` and its metadata.

    Args:
        directory: output directory; created, or an earlier run with the same config (and
            the same code) to resume: complete shards are checked and kept.
        config: what to generate.
        workers: worker processes (spawned, one torch thread each); 1 runs inline.
        progress: show a tqdm bar of maps on stderr.

    Raises:
        DatasetError: the directory holds another config or an unreadable shard.
    """
    directory = Path(directory)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: must be a positive integer, got {workers!r}")
    started = time.perf_counter()
    started_at = datetime.now(timezone.utc).isoformat(timespec="seconds")
    meta = _prepare(directory, config)
    todo = [s for s in range(config.shards) if not (directory / shard_name(s)).exists()]
    for s in set(range(config.shards)) - set(todo):
        load_shard(directory / shard_name(s))  # a complete shard must read back
    tasks = [(config, i) for s in todo for i in config.shard_range(s)]
    pending = {s: {} for s in todo}
    timing = dict.fromkeys(_STAGES, 0.0)
    made_traj = 0
    with contextlib.ExitStack() as stack:
        bar = stack.enter_context(tqdm(total=len(tasks), unit="map", desc=f"dataset {directory}",
                                       disable=not (progress and tasks)))
        if workers == 1 or not tasks:
            stack.enter_context(_one_torch_thread())
            results: Iterator[_MapResult] = map(_worker, tasks)
        else:
            pool = stack.enter_context(ProcessPoolExecutor(
                workers, mp_context=get_context("spawn"), initializer=_worker_init))
            stack.callback(pool.shutdown, wait=True, cancel_futures=True)  # on interrupt
            with _environment(_ONE_THREAD_ENV):  # the workers start during the submissions
                futures = [pool.submit(_worker, t) for t in tasks]
            results = (f.result() for f in as_completed(futures))
        for result in results:
            shard = result.index // config.shard_maps
            pending[shard][result.index] = result
            for stage, seconds in result.timing.items():
                timing[stage] += seconds
            made_traj += len(result.lengths)
            bar.set_postfix(trajectories=made_traj, refresh=False)
            bar.update(1)
            if len(pending[shard]) == len(config.shard_range(shard)):
                maps = pending.pop(shard)
                _write_atomic(directory / shard_name(shard), _assemble(
                    [maps[i] for i in sorted(maps)]))
    wall = time.perf_counter() - started
    shards = [load_shard(directory / shard_name(s)) for s in range(config.shards)]
    meta["complete"] = True
    meta["counts"] = _counts(config, shards)
    meta["shards"] = [{"file": shard_name(s), "maps": [r.start, r.stop],
                       "trajectories": len(shards[s]), "sha256": _sha256(directory / shard_name(s))}
                      for s, r in ((s, config.shard_range(s)) for s in range(config.shards))]
    meta["runs"].append({
        "started": started_at, "workers": workers, "wall_s": round(wall, 3),
        "shards_made": len(todo), "maps_made": len(tasks), "trajectories_made": made_traj,
        "maps_per_s": round(len(tasks) / wall, 4) if tasks else None,
        "trajectories_per_s": round(made_traj / wall, 3) if tasks else None,
        "stage_cpu_s": {k: round(v, 3) for k, v in timing.items()},
    })
    _write_metadata(directory, meta)
    return GenerationSummary(directory, tuple(todo), len(tasks), made_traj, wall, meta)


# ------------------------------------------------------------------------ report


def mean_path_lengths(trajectories: np.ndarray) -> np.ndarray:
    """(M,) metres: length of the polyline of the means of trajectories (M, 256, 5)."""
    steps = np.diff(trajectories[..., :2].astype(np.float64), axis=1)
    return np.linalg.norm(steps, axis=-1).sum(axis=1)


def exact_margins(states: np.ndarray, obstacles: Obstacles,
                  bounds: tuple[float, float, float, float], radius: float,
                  alpha: float) -> np.ndarray:
    """(S,) metres: CVaR margin of states (S, 5) against the exact polygons and the walls
    of `bounds`, linearised at the mean with the normal from central differences of the
    exact distance (0.1 mm); >= 0 means safe."""
    x0, x1, y0, y1 = bounds

    def distance(p: np.ndarray) -> np.ndarray:
        walls = np.minimum.reduce([p[:, 0] - x0, x1 - p[:, 0], p[:, 1] - y0, y1 - p[:, 1]])
        return np.minimum(obstacles.signed_distance(p), walls)

    states = states.astype(np.float64)
    mu, h = states[:, :2], 1e-4
    grad = np.column_stack([distance(mu + [h, 0.0]) - distance(mu - [h, 0.0]),
                            distance(mu + [0.0, h]) - distance(mu - [0.0, h])])
    normal = grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)
    _, cov = state_to_cov(states)
    std = np.sqrt(np.maximum(np.einsum("si,sij,sj->s", normal, cov, normal), 0.0))
    return distance(mu) - std * cvar_factor(alpha) - radius


def _quantiles(values: np.ndarray) -> dict[str, float | None]:
    if len(values) == 0:
        return {"mean": None, "p5": None, "p50": None, "p95": None}
    p5, p50, p95 = np.percentile(values, [5, 50, 95])
    return {"mean": round(float(values.mean()), 4), "p5": round(float(p5), 4),
            "p50": round(float(p50), 4), "p95": round(float(p95), 4)}


def _rate(part: np.ndarray, whole: np.ndarray) -> float:
    return round(float(part.sum() / max(whole.sum(), 1)), 4)


def dataset_report(directory: Path | str, out: Path | str | None = None,
                   audit_stride: int = 16) -> dict:
    """Counts and statistics of a dataset; writes `report.json`, `path_lengths.png` and
    `sigmas.png` into `out` (default `directory/report`).

    Per kind: maps, trajectories, failed queries, rejected endpoint candidates, the mean
    path length (polyline of the means, metres) and its detour ratio over the straight
    start-goal distance, sigma quantiles (metres), and an exact safety audit of every
    `audit_stride`-th state (`exact_margins`, 0 skips it). Returns the report dict.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    if isinstance(audit_stride, bool) or not isinstance(audit_stride, int) or audit_stride < 0:
        raise ValueError(f"audit_stride: must be a non-negative integer, got {audit_stride!r}")
    directory = Path(directory)
    out = directory / "report" if out is None else Path(out)
    ds = load_dataset(directory)
    meta = _read_metadata(directory)
    alpha = meta["config"]["alpha"]
    lengths = mean_path_lengths(ds.trajectories)
    straight = np.linalg.norm(ds.goals[:, :2] - ds.starts[:, :2], axis=1).astype(np.float64)
    kind_of = ds.kinds[ds.map_index]
    kinds = [k for k in KINDS if np.any(ds.kinds == k)]
    report: dict = {"directory": str(directory), "counts": meta["counts"], "kinds": {}}
    for kind in kinds:
        maps, rows = ds.kinds == kind, kind_of == kind
        sigmas = ds.trajectories[rows][:, ::8, 2:4].ravel()
        entry = {
            "maps": int(maps.sum()), "trajectories": int(rows.sum()),
            "failed_query_rate": _rate(ds.pairs_failed[maps], ds.pairs_queried[maps]),
            "unsafe_path_rate": _rate(ds.pairs_unsafe[maps], ds.pairs_queried[maps]),
            "endpoint_rejection_rate": _rate(ds.endpoint_rejected[maps],
                                             ds.endpoint_candidates[maps]),
            "mean_path_length_m": _quantiles(lengths[rows]),
            "detour_ratio": _quantiles(lengths[rows] / np.maximum(straight[rows], 1e-9)),
            "endpoint_sigma_m": _quantiles(np.concatenate([ds.starts[rows, 2:4].ravel(),
                                                           ds.goals[rows, 2:4].ravel()])),
            "state_sigma_m": _quantiles(sigmas),
            "placements": {p: int((ds.placements[maps] == p).sum()) for p in PLACEMENTS},
        }
        if audit_stride:
            margins = np.concatenate([exact_margins(
                ds.trajectories[ds.map_index == row, ::audit_stride].reshape(-1, 5),
                Obstacles(ds.obstacles(row)), tuple(ds.bounds[row]), float(ds.radius[row]),
                alpha) for row in np.flatnonzero(maps)])
            entry["exact_safety"] = {
                "states_checked": len(margins),
                "unsafe_fraction": round(float((margins < 0).mean()), 6) if len(margins) else None,
                "min_margin_m": round(float(margins.min()), 4) if len(margins) else None}
        report["kinds"][kind] = entry
    out.mkdir(parents=True, exist_ok=True)
    plotted = [k for k in kinds if np.any(kind_of == k)]  # kinds with trajectories
    cols = max(1, min(3, len(plotted)))
    panels = max(1, -(-len(plotted) // cols))
    for name, title in (("path_lengths", "mean path length [m]"), ("sigmas", "sigma [m]")):
        fig, axes = plt.subplots(panels, cols, figsize=(4.0 * cols, 3.0 * panels),
                                 squeeze=False)
        for ax, kind in zip(axes.ravel(), plotted, strict=False):
            rows = kind_of == kind
            if name == "path_lengths":
                ax.hist(lengths[rows], bins=40, color="tab:blue")
            else:
                states = ds.trajectories[rows][:, ::8]
                bins = np.geomspace(max(float(states[..., 2:4].min()), 1e-3),
                                    float(states[..., 2:4].max()) * 1.001, 40)
                ax.hist(states[..., 2].ravel(), bins=bins, alpha=0.6, label="sigma_x")
                ax.hist(states[..., 3].ravel(), bins=bins, alpha=0.6, label="sigma_y")
                ax.set_xscale("log")
                ax.xaxis.set_minor_formatter(NullFormatter())
                ax.legend(fontsize=7)
            ax.set_title(f"{kind} ({int(rows.sum())} trajectories)", fontsize=9)
            ax.set_xlabel(title)
        for ax in axes.ravel()[len(plotted):]:
            ax.axis("off")
        fig.tight_layout()
        fig.savefig(out / f"{name}.png", dpi=110)
        plt.close(fig)
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    return report
