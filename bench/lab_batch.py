"""The lab cars' arrivals in the batch simulator: `maze_10` and `scatter_10`, many seeds.

Each run is `plan_scenario` (the planner's default method, SwarmDiff, closed loop of ten
Wheeltec R550 with MPC + ORCA, `SimConfig.for_robot`) at plan and noise seed S, once
without pose noise and once with `--noise` metres / `--yaw-noise` rad on every measured
pose. As in `swarmdiff sim`, the cars start facing along x (the fake mocap's
`initial_yaw`), and with noise the plan is made from the noisy start positions (the
planner node plans from the mocap's poses; 3 mm there changes the plan). Reported per
scene and noise: cars that ended within the controllers' arrival
tolerance (0.1 m) of their goal points, runs where every car did, collisions, the least
distances, and the simulated time; a CSV row per run.

    .venv/bin/python bench/lab_batch.py [--seeds 24] [--processes 2] [--out out/lab_batch]

The README's lab figures ("928 of 960 cars within 0.1 m, 87 of 96 runs complete") are
this batch at its defaults (10 min on the 2-core VM with two processes; its output of
2026-12-25 at 785c32d is docs/results/lab_batch/).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from swarmdiff_controller.simulator import SimConfig
from swarmdiff_planner.paths import SCENARIOS_DIR
from swarmdiff_planner.pipeline import plan_scenario
from swarmdiff_planner.scenario import load_scenario

SCENES = ("maze_10", "scatter_10")


def run_one(scene: str, seed: int, noise: float, yaw_noise: float, method: str) -> dict:
    """One closed loop; its row of the CSV."""
    scenario = load_scenario(SCENARIOS_DIR / f"{scene}.yaml")
    measured = np.random.default_rng(seed).normal(0.0, noise, scenario.starts.shape)
    scenario = dataclasses.replace(scenario, starts=scenario.starts + measured)
    config = SimConfig.for_robot(scenario.robot, pose_noise=noise, yaw_noise=yaw_noise,
                                 seed=seed, start_yaw=0.0)
    run = plan_scenario(scenario, method, seed=seed, sim_config=config)
    miss = np.linalg.norm(run.executed[:, -1] - run.references.positions[:, -1], axis=1)
    m = run.metrics
    return {"scene": scene, "seed": seed, "noise_m": noise, "yaw_noise_rad": yaw_noise,
            "cars": len(miss), "within_tolerance": int(np.sum(miss <= config.arrival_tolerance)),
            "worst_miss_m": round(float(miss.max()), 4),
            "success_rate": m["success_rate"],
            "robot_obstacle_collisions": m["robot_obstacle_collisions"],
            "robot_robot_collisions": m["robot_robot_collisions"],
            "min_obstacle_distance_m": round(m["min_obstacle_distance_m"], 4),
            "min_robot_distance_m": round(m["min_robot_distance_m"], 4),
            "sim_time_s": m["sim_time_s"]}


def summary(rows: list[dict]) -> dict:
    """Totals per (scene, noise) and over all runs."""
    def total(group: list[dict]) -> dict:
        return {"runs": len(group),
                "cars_within_tolerance": sum(r["within_tolerance"] for r in group),
                "cars": sum(r["cars"] for r in group),
                "runs_complete": sum(r["within_tolerance"] == r["cars"] for r in group),
                "collisions": sum(r["robot_obstacle_collisions"] + r["robot_robot_collisions"]
                                  for r in group),
                "min_obstacle_distance_m": min(r["min_obstacle_distance_m"] for r in group),
                "min_robot_distance_m": min(r["min_robot_distance_m"] for r in group)}
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(f"{r['scene']} noise {r['noise_m']:g} m", []).append(r)
    return {"all": total(rows), **{k: total(v) for k, v in groups.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=24)
    parser.add_argument("--noise", type=float, default=0.003, help="pose noise [m]")
    parser.add_argument("--yaw-noise", type=float, default=0.03, help="yaw noise [rad]")
    parser.add_argument("--method", default="swarmdiff")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("out/lab_batch"))
    args = parser.parse_args()
    jobs = [(scene, seed, noise, yaw)
            for scene in SCENES for noise, yaw in ((0.0, 0.0), (args.noise, args.yaw_noise))
            for seed in range(args.seeds)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.processes) as pool:
        rows = list(pool.map(run_one, *zip(*jobs, strict=True),
                             [args.method] * len(jobs)))
    args.out.mkdir(parents=True, exist_ok=True)
    with (args.out / "runs.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    result = {"method": args.method, "seeds": args.seeds, "wall_s": round(time.perf_counter() - t0),
              **summary(rows)}
    (args.out / "summary.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
