"""`swarmdiff bench --table 3`: the paper's real-world table (Table III) in sim-in-the-loop.

Each (scenario, seed) runs `swarmdiff sim` in a subprocess: the whole ROS 2 graph (fake
mocap with position and yaw noise and latency, the planner node, every controller, the
recorder) on the scenario's robot model (the lab scenarios: Wheeltec R550), writing
`OUT/<scenario>/seed<k>/{summary.json, sim.png, sim.mcap}`. A run with a summary.json is
not run again, so an interrupted table resumes. From all runs: `OUT/runs3.csv` and
`OUT/table3.md` with the paper's columns (mean path length, d_obs, d_rob, MPC time per
step, task completion time) and arrivals and collisions.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from swarmdiff_planner.bench import write_csv
from swarmdiff_planner.paths import SCENARIOS_DIR

SCENARIOS = ("scatter_10", "maze_10")
TITLE = "Table III: lab scenarios through the ROS 2 graph (fake mocap, Wheeltec R550)"
# The fake mocap's faults: a motion-capture system's sub-centimetre noise and tens of
# milliseconds from the cameras to the controller.
MOCAP = {"noise": 0.003, "yaw_noise": 0.01, "latency": 0.02}
# Simulated seconds per real second: half real time keeps every controller's 20 Hz on a
# 2-core machine (as the ROS tests).
RATE = 0.5
COLUMNS = ("scenario", "seed", "robots", "arrived", "success_rate", "mean_path_length_m",
           "lower_bound_path_length_m", "min_obstacle_distance_m", "min_robot_distance_m",
           "robot_obstacle_collisions", "robot_robot_collisions", "mpc_step_ms_median",
           "mpc_step_ms_p99", "completion_s", "sim_s", "wall_s", "failure")


def run_ros_table(out: Path, seeds: int, scenarios: Sequence[str] = (),
                  progress: bool = True, run_missing: bool = True) -> list[dict]:
    """Run what is missing of Table III in `out`; one row (COLUMNS) per run made, in
    scenario-major order. `scenarios`: a subset of SCENARIOS (empty: both)."""
    rows = []
    runs = [(s, k) for s in (scenarios or SCENARIOS) for k in range(seeds)]
    for name, seed in tqdm(runs, desc="bench ros", unit="run", disable=not progress):
        folder = out / name / f"seed{seed}"
        summary = folder / "summary.json"
        if not summary.exists() and run_missing:
            cmd = [sys.executable, "-m", "swarmdiff_planner.cli", "sim",
                   str(SCENARIOS_DIR / f"{name}.yaml"), "--out", str(folder),
                   "--seed", str(seed), "--rate", str(RATE),
                   *(a for k, v in MOCAP.items() for a in (f"--mocap-{k.replace('_', '-')}",
                                                            str(v)))]
            subprocess.run(cmd, check=False, stdout=subprocess.DEVNULL)
        if summary.exists():
            rows.append(table_row(json.loads(summary.read_text()), seed))
    return rows


def table_row(summary: dict, seed: int) -> dict:
    """The COLUMNS of one `swarmdiff sim` summary. completion_s: simulated seconds from
    the goal until every robot had arrived (None when some did not)."""
    row = {k: summary.get(k) for k in COLUMNS}
    row["seed"] = seed
    done = summary.get("arrived") == summary.get("robots") and not summary.get("failure")
    row["completion_s"] = summary.get("sim_s") if done else None
    return row


def _stat(rows: Sequence[dict], key: str, digits: int) -> str:
    values = np.array([r[key] for r in rows if r.get(key) is not None], dtype=float)
    if not len(values):
        return "–"
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{values.mean():.{digits}f} ± {values.std(ddof=1):.{digits}f}"


def format_table3(rows: Sequence[dict]) -> str:
    """Markdown: per scenario, mean ± standard deviation over seeds."""
    head = ("| scenario | N | seeds | arrived | mean path [m] (LB) | d_obs [m] | d_rob [m] | "
            "collisions obs / rob | MPC step [ms] median (p99) | completion [s] |")
    lines = [f"### {TITLE}", "", head, "|" + "---|" * head.count(" | ") + "---|"]
    for name in dict.fromkeys(r["scenario"] for r in rows):
        mine = [r for r in rows if r["scenario"] == name]
        arrived = "/".join(str(r.get("arrived")) for r in mine)
        done = sum(r["completion_s"] is not None for r in mine)
        obs = sum(r.get("robot_obstacle_collisions") or 0 for r in mine)
        rob = sum(r.get("robot_robot_collisions") or 0 for r in mine)
        lines.append(
            f"| {name} | {mine[0].get('robots')} | {len(mine)} | {arrived} | "
            f"{_stat(mine, 'mean_path_length_m', 2)} "
            f"({_stat(mine, 'lower_bound_path_length_m', 2)}) | "
            f"{_stat(mine, 'min_obstacle_distance_m', 3)} | "
            f"{_stat(mine, 'min_robot_distance_m', 3)} | {obs} / {rob} | "
            f"{_stat(mine, 'mpc_step_ms_median', 2)} ({_stat(mine, 'mpc_step_ms_p99', 1)}) | "
            f"{_stat(mine, 'completion_s', 1)} ({done} of {len(mine)} complete) |")
    noise = ", ".join(f"{k.replace('_', ' ')} {v:g}" for k, v in MOCAP.items())
    lines += ["", f"Fake mocap: {noise} (m, rad, s). arrived: robots per seed. Completion: "
              "simulated seconds from the goal to the last arrival, over the seeds where "
              "every robot arrived. Collisions summed over seeds."]
    return "\n".join(lines) + "\n"


def write_ros_report(rows: Sequence[dict], out: Path) -> str:
    """runs3.csv and table3.md in `out`; returns the table."""
    write_csv(rows, out / "runs3.csv", COLUMNS)
    table = format_table3(rows)
    (out / "table3.md").write_text(table)
    return table

