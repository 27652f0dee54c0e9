"""Generation rate of the training dataset, extrapolated to the full-size target.

Run: .venv/bin/python bench/dataset_rate.py [--maps 24] [--workers 2] [--seed S] [--out DIR]

Generates `--maps` maps with the default `DatasetConfig` (the default kind mix, 42 pairs
per map) into a fresh directory, reports trajectories/s and maps/s with `--workers`
processes, where the worker CPU time goes (per stage), and the time the target (at least
20,000 trajectories over at least 500 maps) would take at that rate against its budget
of 30 minutes; also at the measured CPU cost per map with every worker on its own core
(what an idle machine gives; the wall figure includes other users' load). Prints one JSON
object.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import tempfile
from pathlib import Path

from swarmdiff_planner.dataset import DatasetConfig, generate_dataset

TARGET_TRAJECTORIES = 20_000
TARGET_MAPS = 500
BUDGET_S = 1800.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--maps", type=int, default=24)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--out", type=Path, default=None,
                        help="keep the dataset here (default: a temporary directory)")
    args = parser.parse_args()

    directory = args.out or Path(tempfile.mkdtemp(prefix="dataset_rate_"))
    config = DatasetConfig(maps=args.maps, seed=args.seed, shard_maps=args.maps)
    try:
        summary = generate_dataset(directory, config, workers=args.workers, progress=False)
    finally:
        if args.out is None:
            shutil.rmtree(directory, ignore_errors=True)
    if summary.maps_made != args.maps:
        raise SystemExit(f"{directory} already held part of this dataset; use an empty --out")
    traj_rate = summary.trajectories_made / summary.wall_s
    map_rate = summary.maps_made / summary.wall_s
    per_map = summary.trajectories_made / summary.maps_made
    maps_needed = max(TARGET_MAPS, math.ceil(TARGET_TRAJECTORIES / per_map))
    projected = maps_needed / map_rate
    counts = summary.metadata["counts"]
    stages = summary.metadata["runs"][-1]["stage_cpu_s"]
    total_cpu = sum(stages.values())
    cpu_per_map = total_cpu / summary.maps_made
    print(json.dumps({
        "maps": summary.maps_made, "trajectories": summary.trajectories_made,
        "workers": args.workers, "wall_s": round(summary.wall_s, 2),
        "trajectories_per_s": round(traj_rate, 2), "maps_per_s": round(map_rate, 4),
        "trajectories_per_map": round(per_map, 2),
        "failed_query_rate": round(counts["pairs_failed"] / counts["pairs_queried"], 4),
        "unsafe_path_rate": round(counts["pairs_unsafe"] / counts["pairs_queried"], 4),
        "worker_cpu_s_per_map": round(cpu_per_map, 3),
        "worker_cpu_share": {k: round(v / total_cpu, 3) for k, v in stages.items()},
        "target": {"trajectories": TARGET_TRAJECTORIES, "maps": TARGET_MAPS,
                   "maps_needed": maps_needed, "projected_s": round(projected, 1),
                   "projected_idle_s": round(maps_needed * cpu_per_map / args.workers, 1),
                   "budget_s": BUDGET_S, "meets_budget": projected < BUDGET_S},
    }, indent=2))


if __name__ == "__main__":
    main()
