"""`swarmdiff scenario generate|check` (design.md section 3).

    swarmdiff scenario generate --env {env1,env2,scatter,maze} [--density {sparse,middle,dense}]
                                --robots N --seed S -o FILE.yaml
    swarmdiff scenario check FILE.yaml [FILE.yaml ...]

A bad file or argument prints one line to stderr and exits with status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from swarmdiff_planner.generators import DENSITIES, ENVS, generate
from swarmdiff_planner.scenario import (
    Scenario,
    load_scenario,
    obstacle_union_area,
    save_scenario,
)


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register the `scenario` command (with `generate` and `check`) on `subparsers`."""
    parser = subparsers.add_parser("scenario", help="generate or check scenario files")
    sub = parser.add_subparsers(dest="scenario_command", required=True,
                                metavar="{generate,check}")
    gen = sub.add_parser("generate", help="write a generated scenario (deterministic by seed)")
    gen.add_argument("--env", required=True, choices=ENVS)
    gen.add_argument("--density", choices=DENSITIES,
                     help="obstacle density, env1 only (default dense)")
    gen.add_argument("--robots", required=True, type=int, metavar="N", help="number of robots")
    gen.add_argument("--seed", required=True, type=int, metavar="S")
    gen.add_argument("-o", "--output", required=True, type=Path, metavar="FILE.yaml",
                     help="scenario file to write")
    check = sub.add_parser("check", help="validate scenario files")
    check.add_argument("files", nargs="+", type=Path, metavar="FILE.yaml")
    parser.set_defaults(func=run)
    return parser


def _summary(s: Scenario) -> str:
    occupied = obstacle_union_area(s) / s.workspace.area
    return (f"{s.name}, {s.n_robots} robots, {len(s.obstacle_vertices)} obstacles "
            f"({occupied:.1%} of the workspace)")


def run(args: argparse.Namespace) -> int:
    """Run `scenario generate` or `scenario check`; 0 on success, 2 on a user error."""
    if args.scenario_command == "generate":
        try:
            scenario = generate(args.env, args.density, args.robots, args.seed)
            save_scenario(scenario, args.output)
        except (ValueError, OSError) as exc:
            print(f"swarmdiff scenario generate: error: {exc}".splitlines()[0], file=sys.stderr)
            return 2
        print(f"wrote {args.output}: {_summary(scenario)}")
        return 0
    status = 0
    for path in args.files:
        try:
            scenario = load_scenario(path)
        except ValueError as exc:  # ScenarioError: already one line naming file and field
            print(str(exc), file=sys.stderr)
            status = 2
            continue
        print(f"OK {path}: {_summary(scenario)}")
    return status
