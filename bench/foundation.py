"""Timings of the foundation: ESDF build, metrics of a large run, the geodesic lower bound.

Run: .venv/bin/python bench/foundation.py [--seed S]

A 200 m x 160 m map with 90 random convex polygons; 500 robots go from a strip on the left
to a strip on the right in 2000 steps. Two sets of executed trajectories: straight lines
(through obstacles: many collisions) and the same lines pushed out of the obstacles to
0.3 m clearance (every robot hugs obstacles, the hard case for the exact clearance).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import shapely
import torch

from swarmdiff_planner.geometry import Obstacles
from swarmdiff_planner.metrics import (
    compute_metrics,
    lower_bound_path_length,
    obstacle_clearance,
    robot_separation,
)
from swarmdiff_planner.world import World, auto_resolution

BOUNDS = (0.0, 200.0, 0.0, 160.0)
ROBOTS, STEPS, RADIUS, HUG = 500, 2000, 0.2, 0.3


def random_map(rng: np.random.Generator, count: int = 90) -> Obstacles:
    """`count` convex hulls of 8 random points, 3-12 m across, in the middle of the map."""
    centres = rng.uniform([25.0, 5.0], [175.0, 155.0], (count, 2))
    scales = rng.uniform(1.5, 6.0, (count, 1, 1))
    clouds = centres[:, None] + scales * rng.uniform(-1.0, 1.0, (count, 8, 2))
    hulls = shapely.convex_hull(shapely.multipoints(clouds))
    return Obstacles([np.asarray(h.exterior.coords)[:-1] for h in hulls])


def push_out(traj: np.ndarray, obstacles: Obstacles, clearance: float) -> np.ndarray:
    """Move every point closer than `clearance` to an obstacle onto that clearance."""
    grown = shapely.union_all(shapely.buffer(np.asarray(obstacles.polygons), clearance))
    flat = traj.reshape(-1, 2).copy()
    inside = shapely.contains_xy(grown, flat[:, 0], flat[:, 1])
    nearest = shapely.shortest_line(shapely.points(flat[inside]), grown.boundary)
    flat[inside] = shapely.get_coordinates(nearest).reshape(-1, 2, 2)[:, 1]
    return flat.reshape(traj.shape)


def timed(fn: Callable[[], object]) -> tuple[str, object]:
    """('wall s (cpu s)', result): on a shared machine the process CPU time is steadier."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return f"{time.perf_counter() - wall:5.2f} s ({time.process_time() - cpu:5.2f} cpu)", out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    obstacles = random_map(rng)
    print("times: wall (process CPU, both cores counted)")
    print(f"map: 200 m x 160 m, {len(obstacles)} convex polygons, "
          f"{len(obstacles.all_vertices())} vertices; torch threads {torch.get_num_threads()}")

    res = auto_resolution(BOUNDS)
    secs, world = timed(lambda: World.from_obstacles(BOUNDS, obstacles, res))
    print(f"ESDF build      {secs}   resolution {res} m, {world.shape[1]} x "
          f"{world.shape[0]} = {world.esdf.size / 1e6:.1f} M cells")
    queries = rng.uniform([0.0, 0.0], [200.0, 160.0], (1_000_000, 2))
    secs, _ = timed(lambda: world.distance_and_gradient(queries))
    print(f"numpy lookup    {secs}   1 M points, distance and gradient")
    pts = torch.tensor(queries, requires_grad=True)
    secs, _ = timed(lambda: world.distance_torch(pts).sum().backward())
    print(f"torch lookup    {secs}   1 M points float64, forward and backward")

    starts = rng.uniform([2.0, 2.0], [20.0, 158.0], (ROBOTS, 2))
    goals = rng.uniform([180.0, 2.0], [198.0, 158.0], (ROBOTS, 2))
    s = np.linspace(0.0, 1.0, STEPS)[None, :, None]
    straight = starts[:, None] * (1.0 - s) + goals[:, None] * s
    hugging = push_out(straight, obstacles, HUG)
    for name, traj in (("straight", straight), ("hugging", hugging)):
        secs_c, (clear, hits) = timed(lambda t=traj: obstacle_clearance(t, obstacles, RADIUS))
        secs_r, (gap, pairs) = timed(lambda t=traj: robot_separation(t, RADIUS))
        secs_m, _ = timed(lambda t=traj: compute_metrics(t, RADIUS, obstacles, starts, goals))
        print(f"metrics {name:8s}{secs_m}   {ROBOTS} robots x {STEPS} steps; clearance "
              f"{secs_c} (min {clear:.3f} m, {hits.sum()} robots hit), separation "
              f"{secs_r} (min {gap:.3f} m, {len(pairs)} pairs)")
    secs, bound = timed(lambda: lower_bound_path_length(starts, goals, obstacles))
    print(f"lower bound     {secs}   {ROBOTS} starts x {ROBOTS} goals: {bound:.2f} m")


if __name__ == "__main__":
    main()
