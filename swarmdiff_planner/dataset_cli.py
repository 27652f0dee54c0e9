"""`swarmdiff dataset` and `swarmdiff dataset-report`: the SwarmPRM training dataset.

    swarmdiff dataset --out DIR --maps N [--pairs-per-map K] [--seed S] [--workers W]
                      [--shard-maps M] [--mix KIND=WEIGHT,...] [--sim-nodes N]
                      [--lab-nodes N] [--sim-resolution M] [--lab-resolution M]
                      [--no-progress]
    swarmdiff dataset-report DIR [--out REPORT_DIR] [--audit-stride N]

`dataset` makes the shards missing from DIR (an interrupted run resumes; the same
arguments give byte-identical shards) and prints one summary line. `dataset-report`
writes `report.json`, `path_lengths.png`, `sigmas.png` (default `DIR/report`) and prints
one line per map kind. Bad arguments, a corrupt shard or a DIR made with other parameters
print one line and exit with status 2. Without the main CLI:
`python -m swarmdiff_planner.dataset_cli dataset ...`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from swarmdiff_planner.dataset import (
    KINDS,
    DatasetConfig,
    DatasetError,
    dataset_report,
    generate_dataset,
)

_DEFAULTS = DatasetConfig(maps=1)


def _mix(text: str) -> tuple[tuple[str, float], ...]:
    """`env1_dense=0.5,env2=0.5` -> (("env1_dense", 0.5), ("env2", 0.5))."""
    pairs = []
    for item in text.split(","):
        kind, sep, weight = item.partition("=")
        if not sep or kind.strip() not in KINDS:
            raise argparse.ArgumentTypeError(
                f"expected KIND=WEIGHT,... with KIND in {', '.join(KINDS)}, got {item!r}")
        try:
            pairs.append((kind.strip(), float(weight)))
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"weight of {kind} is not a number: {weight!r}") from None
    return tuple(pairs)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register `dataset` and `dataset-report` on the `swarmdiff` subparsers."""
    gen = subparsers.add_parser("dataset", help="generate the SwarmPRM training dataset "
                                "(resumable, deterministic by seed)")
    gen.add_argument("--out", required=True, type=Path, help="output directory")
    gen.add_argument("--maps", required=True, type=int, help="number of maps")
    gen.add_argument("--pairs-per-map", type=int, default=_DEFAULTS.pairs_per_map,
                     help="expert trajectories per map (default %(default)s)")
    gen.add_argument("--seed", type=int, default=_DEFAULTS.seed)
    gen.add_argument("--workers", type=int, default=1, help="worker processes")
    gen.add_argument("--shard-maps", type=int, default=_DEFAULTS.shard_maps,
                     help="maps per shard file (default %(default)s)")
    gen.add_argument("--mix", type=_mix, default=_DEFAULTS.mix,
                     help="map kinds and weights, e.g. env1_dense=0.5,maze=0.5 (default: "
                     + ",".join(f"{k}={w}" for k, w in _DEFAULTS.mix) + ")")
    gen.add_argument("--sim-nodes", type=int, default=_DEFAULTS.sim_nodes,
                     help="roadmap nodes per 200 m x 160 m map (default %(default)s)")
    gen.add_argument("--lab-nodes", type=int, default=_DEFAULTS.lab_nodes,
                     help="roadmap nodes per 8 m x 6 m arena (default %(default)s)")
    gen.add_argument("--sim-resolution", type=float, default=_DEFAULTS.sim_resolution,
                     help="ESDF cell of the 200 m maps, metres (default %(default)s)")
    gen.add_argument("--lab-resolution", type=float, default=_DEFAULTS.lab_resolution,
                     help="ESDF cell of the arenas, metres (default %(default)s)")
    gen.add_argument("--no-progress", action="store_true", help="no progress bar")
    gen.set_defaults(func=run)

    rep = subparsers.add_parser("dataset-report", help="counts, statistics and histograms "
                                "of a dataset")
    rep.add_argument("directory", type=Path)
    rep.add_argument("--out", type=Path, default=None, help="default DIR/report")
    rep.add_argument("--audit-stride", type=int, default=16,
                     help="exact safety check of every N-th state, 0 to skip (default 16)")
    rep.set_defaults(func=run_report)


def run(args: argparse.Namespace) -> int:
    """`swarmdiff dataset`: exit status 0, 2 on a user error, 130 when interrupted."""
    try:
        config = DatasetConfig(
            maps=args.maps, pairs_per_map=args.pairs_per_map, seed=args.seed,
            shard_maps=args.shard_maps, mix=args.mix, sim_nodes=args.sim_nodes,
            lab_nodes=args.lab_nodes, sim_resolution=args.sim_resolution,
            lab_resolution=args.lab_resolution)
        summary = generate_dataset(args.out, config, workers=args.workers,
                                   progress=not args.no_progress)
    except (DatasetError, ValueError) as exc:
        print(f"swarmdiff dataset: error: {exc}".splitlines()[0], file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"swarmdiff dataset: interrupted; rerun the same command to resume {args.out}",
              file=sys.stderr)
        return 130
    counts = summary.metadata["counts"]
    rate = (f", {summary.trajectories_made / summary.wall_s:.1f} trajectories/s"
            if summary.maps_made else "")
    print(f"{args.out}: {counts['maps']} maps, {counts['trajectories']} trajectories in "
          f"{counts['shards']} shards; made {len(summary.shards_made)} shards "
          f"({summary.maps_made} maps) in {summary.wall_s:.1f} s{rate}")
    return 0


def run_report(args: argparse.Namespace) -> int:
    """`swarmdiff dataset-report`: exit status 0, 2 on a user error."""
    try:
        report = dataset_report(args.directory, args.out, audit_stride=args.audit_stride)
    except (DatasetError, ValueError) as exc:
        print(f"swarmdiff dataset-report: error: {exc}".splitlines()[0], file=sys.stderr)
        return 2
    for kind, entry in report["kinds"].items():
        length = entry["mean_path_length_m"]["mean"]
        safety = entry.get("exact_safety")
        unsafe = f", unsafe states {safety['unsafe_fraction']:.2%}" if safety else ""
        print(f"{kind}: {entry['maps']} maps, {entry['trajectories']} trajectories, "
              f"mean path {length} m, failed queries {entry['failed_query_rate']:.1%}, "
              f"paths dropped as unsafe {entry['unsafe_path_rate']:.1%}{unsafe}")
    print(f"report -> {args.out or args.directory / 'report'}")
    return 0
