"""The `swarmdiff` command line (design.md section 3).

User errors (bad files, bad arguments) print one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from swarmdiff_planner import bench_cli, dataset_cli, ros_cli, scenario_cli, train_cli


def _plan(args: argparse.Namespace) -> int:
    from swarmdiff_planner.pipeline import plan_scenario, write_outputs
    from swarmdiff_planner.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    run = plan_scenario(scenario, args.method, seed=args.seed, sim=not args.no_sim,
                        workers=args.workers)
    write_outputs(run, scenario, Path(args.out))
    m = run.metrics
    print(f"{scenario.name}: {args.method} T_sol {m['t_sol_s']:.3f} s "
          f"(macro {m['t_macro_s']:.3f}), "
          f"mean path {m['mean_path_length_m']:.2f} m (lower bound "
          f"{m['lower_bound_path_length_m']:.2f}), success {m['success_rate']:.2f} -> {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from swarmdiff_planner.pipeline import DEFAULT_METHOD, METHODS

    parser = argparse.ArgumentParser(prog="swarmdiff", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    scenario_cli.add_parser(sub)
    dataset_cli.add_parser(sub)
    train_cli.add_parser(sub)
    ros_cli.add_parser(sub)
    bench_cli.add_parser(sub)

    plan = sub.add_parser("plan", help="plan one scenario and write metrics.json, plan.png, "
                          "result.npz")
    plan.add_argument("scenario", type=Path)
    plan.add_argument("--method", choices=METHODS, default=DEFAULT_METHOD)
    plan.add_argument("--seed", type=int, default=0)
    plan.add_argument("--no-sim", action="store_true", help="skip the closed-loop simulation")
    plan.add_argument("--workers", type=int, default=1,
                      help="processes for the robots' controllers in the simulation")
    plan.add_argument("--out", required=True, type=Path)
    plan.set_defaults(func=_plan)
    return parser


def main(argv: list[str] | None = None) -> int:
    from swarmdiff_planner.scenario import ScenarioError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ScenarioError, ValueError, RuntimeError) as exc:
        print(f"swarmdiff {args.command}: error: {exc}".splitlines()[0], file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
