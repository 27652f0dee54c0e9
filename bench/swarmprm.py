"""SwarmPRM expert: roadmap build, single-pair query time, and path quality.

Run: .venv/bin/python bench/swarmprm.py [--maps 3] [--pairs 12]

For env1 dense and env2 maps (generator seeds 1..maps): build the roadmap (timed), time a
single-pair query (median of 20 after a warm-up), then plan `pairs` random CVaR-safe
start/goal Gaussians from the left to the right side in one batched query and compare each
mean path's length with the geodesic lower bound between its end means (exact shortest
path among the polygons, inside the workspace).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from swarmdiff_planner.generators import generate
from swarmdiff_planner.metrics import geodesic_distances, walled
from swarmdiff_planner.pipeline import planning_world
from swarmdiff_planner.swarmprm import Roadmap, RoadmapConfig


def random_safe(rm: Roadmap, rng: np.random.Generator, x: tuple[float, float],
                y: tuple[float, float], count: int) -> np.ndarray:
    """count CVaR-safe Gaussian states with means in the box x * y, sigmas 0.5-3 m."""
    out = np.zeros((0, 5))
    while len(out) < count:
        m = 8 * count
        cand = np.column_stack([rng.uniform(*x, m), rng.uniform(*y, m), rng.uniform(0.5, 3, m),
                                rng.uniform(0.5, 3, m), rng.uniform(-0.5, 0.5, m)])
        out = np.concatenate([out, cand[rm.margin(cand) >= 0]])
    return out[:count]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", type=int, default=3)
    ap.add_argument("--pairs", type=int, default=12)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    print("| map | build s | nodes | edges | query ms (1 pair, median wall / CPU) | "
          "pairs found | path / geodesic (mean, max) |")
    print("|---|---|---|---|---|---|---|")
    for env, density in (("env1", "dense"), ("env2", None)):
        for seed in range(1, args.maps + 1):
            s = generate(env, density, 20, seed)
            ws = s.workspace
            bounds = (ws.x_min, ws.x_max, ws.y_min, ws.y_max)
            t0 = time.perf_counter()
            world = planning_world(s)
            rm = Roadmap(world, bounds, RoadmapConfig.for_workspace(ws.width, ws.height,
                                                                    s.radius))
            build = time.perf_counter() - t0
            starts = random_safe(rm, rng, (5, 40), (10, 150), args.pairs)
            goals = random_safe(rm, rng, (160, 195), (10, 150), args.pairs)
            rm.query(starts[:1], goals[:1])
            times, cpu = [], []
            for i in range(20):
                k = slice(i % args.pairs, i % args.pairs + 1)
                t, c = time.perf_counter(), time.process_time()
                rm.query(starts[k], goals[k])
                times.append(time.perf_counter() - t)
                cpu.append(time.process_time() - c)
            trajs, lengths = rm.query(starts, goals)
            idx = np.arange(args.pairs)
            paths = trajs[idx, idx]
            ok = np.isfinite(lengths[idx, idx])
            mean_len = np.linalg.norm(np.diff(paths[ok, :, :2], axis=1), axis=-1).sum(-1)
            geo = np.diag(geodesic_distances(starts[:, :2], goals[:, :2],
                                             walled(s.obstacles, bounds)))[ok]
            ratio = mean_len / geo
            print(f"| {s.name.rsplit('_n', 1)[0]} seed {seed} | {build:.2f} | {len(rm.states)} | "
                  f"{rm.n_edges} | {1e3 * statistics.median(times):.1f} / "
                  f"{1e3 * statistics.median(cpu):.1f} | {ok.sum()}/{args.pairs} "
                  f"| {ratio.mean():.3f}, {ratio.max():.3f} |")


if __name__ == "__main__":
    main()
