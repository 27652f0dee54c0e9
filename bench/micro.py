"""Microscopic-control benchmark: density control, one controller step, closed loops.

(a) Density control (`density_control`) for the 500 robots of env1_dense_n500 on its
    SwarmPRM and its SwarmDiff GMM trajectory (256 steps, planned first; `--plans`):
    median of `--repeats` runs; target < 1.0 s.
(b) One MPC controller step, from `bench/controller_step.py` (lanes, R550, 50 robots,
    200 periods): median and p99 by wall clock and by thread CPU time; target median
    <= 1 ms, p99 <= 5 ms.
(c) Closed loop (`swarmdiff plan --method swarmprm`, i.e. `plan_scenario`) on the lab
    scenes (R550) and the paper's point-robot scenes, with the simulator's defaults for
    each model (`SimConfig.for_robot`): collisions, success, clearances, mean path
    against the lower bound, controller step times, simulated and wall time.

Prints the load (`os.getloadavg`) before and after, and a markdown table per part.

    .venv/bin/python bench/micro.py [--scenarios maze_10 scatter_10 env1_dense_n100 ...]
        [--skip-step] [--repeats 5] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from swarmdiff_controller.simulator import SimConfig
from swarmdiff_planner.pipeline import plan_scenario, scenario_references
from swarmdiff_planner.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "params" / "scenarios"
DEFAULT_SCENARIOS = [
    "maze_10",
    "scatter_10",
    "env1_dense_n20",
    "env1_dense_n50",
    "env1_dense_n100",
    "env2_n100",
    "env1_dense_n500",
]


def load() -> str:
    """The 1, 5 and 15 minute load averages, as `uptime` prints them."""
    return ", ".join(f"{x:.2f}" for x in os.getloadavg()) + f" on {os.cpu_count()} CPUs"


def controller_step() -> dict[str, float]:
    """(b): run bench/controller_step.py, parse its median and p99 lines [ms]."""
    out = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "controller_step.py")],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    found = re.findall(r"controller step\s+median ([\d.]+) ms\s+p99 ([\d.]+) ms", out)
    (wall_med, wall_p99), (cpu_med, cpu_p99) = found[:2]
    iters = re.search(r"OSQP iterations\s+median (\d+)\s+p99 (\d+)", out)
    return {
        "wall_median_ms": float(wall_med),
        "wall_p99_ms": float(wall_p99),
        "cpu_median_ms": float(cpu_med),
        "cpu_p99_ms": float(cpu_p99),
        "osqp_iterations_median": float(iters.group(1)),
        "osqp_iterations_p99": float(iters.group(2)),
    }


def closed_loop(name: str) -> dict:
    """(c): one scenario through plan_scenario; its metrics plus the model, period, horizon
    and whole-run wall and CPU times."""
    scenario = load_scenario(SCENARIOS / f"{name}.yaml")
    config = SimConfig.for_robot(scenario.robot)
    cpu0, t0 = time.process_time(), time.perf_counter()
    run = plan_scenario(scenario, "swarmprm", seed=0, sim=True, sim_config=config)
    metrics = dict(run.metrics)
    metrics.update(
        model=scenario.robot.name,
        dt=config.dt,
        horizon=config.horizon,
        total_wall_s=time.perf_counter() - t0,
        total_cpu_s=time.process_time() - cpu0,
    )
    return metrics


def density_timing(scenario_name: str, method: str, repeats: int) -> dict[str, float]:
    """(a): density control on the scenario's GMM trajectory from `method` (planned here)."""
    scenario = load_scenario(SCENARIOS / f"{scenario_name}.yaml")
    run = plan_scenario(scenario, method, seed=0, sim=False)
    sim = SimConfig.for_robot(scenario.robot)
    wall, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        scenario_references(run.macro.trajectory, scenario, sim)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {
        "robots": len(scenario.starts),
        "steps": int(run.references.positions.shape[1]),
        "duration_s": float(run.references.times[-1]),
        "wall_median_s": float(np.median(wall)),
        "cpu_median_s": float(np.median(cpu)),
    }


def table(rows: list[dict]) -> str:
    """Markdown table of the closed-loop rows."""
    head = (
        "| scenario | model | N | dt x H | obst. coll. | robot coll. | success | "
        "min d_obs [m] | min d_rob [m] | path / LB [m] | step ms med / p99 | "
        "sim s | sim wall s | run wall / CPU s |"
    )
    lines = [head, "|" + "---|" * 14]
    for m in rows:
        d_obs = m["min_obstacle_distance_m"]
        lines.append(
            f"| {m['scenario']} | {m['model']} | {m['robots']} | {m['dt']:g} x {m['horizon']} "
            f"| {m['robot_obstacle_collisions']} | {m['robot_robot_collisions']} "
            f"| {m['success_rate']:.2f} | {'-' if d_obs is None else f'{d_obs:.3f}'} "
            f"| {m['min_robot_distance_m']:.3f} "
            f"| {m['mean_path_length_m']:.1f} / {m['lower_bound_path_length_m']:.1f} "
            f"| {m['mpc_step_ms_median']:.2f} / {m['mpc_step_ms_p99']:.2f} "
            f"| {m['sim_time_s']:.1f} | {m['sim_wall_s']:.1f} "
            f"| {m['total_wall_s']:.0f} / {m['total_cpu_s']:.0f} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", nargs="+", default=DEFAULT_SCENARIOS)
    parser.add_argument("--skip-step", action="store_true", help="skip part (b)")
    parser.add_argument("--repeats", type=int, default=5, help="density-control repeats")
    parser.add_argument("--plans", nargs="+", default=["swarmprm", "swarmdiff"],
                        help="methods whose plans part (a) times density control on")
    parser.add_argument("--json", type=Path, help="also write every figure here")
    args = parser.parse_args()

    report: dict = {"load_before": load()}
    print(f"load average before: {report['load_before']}")
    report["density_control"] = {m: density_timing("env1_dense_n500", m, args.repeats)
                                 for m in args.plans}
    if not args.skip_step:
        step = controller_step()
        report["controller_step"] = step
        print("\n(b) one controller step (bench/controller_step.py: lanes, R550, 50 robots)\n")
        print("| clock | median ms | p99 ms |\n|---|---|---|")
        print(f"| wall | {step['wall_median_ms']:.3f} | {step['wall_p99_ms']:.3f} |")
        print(f"| thread CPU | {step['cpu_median_ms']:.3f} | {step['cpu_p99_ms']:.3f} |")
        print(
            f"OSQP iterations median {step['osqp_iterations_median']:.0f}, "
            f"p99 {step['osqp_iterations_p99']:.0f}"
        )
    rows = []
    for name in args.scenarios:
        metrics = closed_loop(name)
        rows.append(metrics)
        print(f"  {name}: done in {metrics['total_wall_s']:.0f} s wall", flush=True)
    report["closed_loop"] = rows
    report["load_after"] = load()
    print("\n(a) density control, env1_dense_n500\n")
    print("| plan | robots x output steps | references [s] | wall median s | CPU median s |")
    print("|---|---|---|---|---|")
    for method, d in report["density_control"].items():
        print(f"| {method} | {d['robots']} x {d['steps']} | {d['duration_s']:.0f} "
              f"| {d['wall_median_s']:.3f} | {d['cpu_median_s']:.3f} |")
    print("\n(c) closed loop, swarmprm references, seed 0\n")
    print(table(rows))
    print(f"\nload average after: {report['load_after']}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2, default=float) + "\n")


if __name__ == "__main__":
    main()
