"""Macroscopic planner benchmark: SwarmDiff variants against the SwarmPRM expert.

Run: .venv/bin/python bench/macro_planner.py [--maps 60] [--runs 10] [--threads 0]
     [--samples 8] [--steps 3] [--final-steps 10] [--no-prior] [--compile]
     [--out out/bench_macro] [--train-data out/dataset_2000] [--cards DIR]
     [--variants swarmdiff ...] [--weights VARIANT=PATH ...]

1. T_macro on a 4 x 4 component problem (`plan_gmm_trajectory(k=4)` on
   params/scenarios/env1_dense_n100.yaml, World built once, as a planner node holds it):
   median of `--runs` runs after one warm-up, for each shipped variant and for the expert
   including its roadmap build, the methods in turn within each run (the VM's speed
   swings), with the machine's matrix-product speed before and after. With `--compile`
   each variant is also timed through torch.compile (`<variant>+compile`; its compile is
   the warm-up run's, reported apart), and the quality pass runs compiled.
2. Quality on held-out maps: a fresh expert dataset (env1_dense and env2, dataset seed
   1000, 16 pairs per map = one 4 x 4 start/goal grid each), whose generator seeds are
   checked to be disjoint from the training dataset's (`--train-data`, or where it is not
   on disk the seeds `TRAINING` gives, computed without the maps). Per variant, every
   map's 4 x 4 grid is planned in one `plan_pairs` call, without the expert fallback (a
   pair the model cannot make safe counts as a failure). Reported: % of the expert's
   pairs valid without fallback, per pass (the first sampling round, from noise, or after
   the re-sampling and prior rounds) and per map kind, the mean ratio of Gaussian
   mean-path length and of W2 length to the expert's on the pairs both solved, an
   exact-geometry audit of the chosen trajectories (`dataset.exact_margins`), and the
   planning time per map.

Prints one JSON object and writes it to OUT/results.json (and, with `--cards DIR`, a
section into each model card DIR/<variant>.md).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from swarmdiff_planner.dataset import (
    KINDS,
    DatasetConfig,
    exact_margins,
    generate_dataset,
    load_dataset,
    mean_path_lengths,
)
from swarmdiff_planner.diffusion import LoadedModel, SamplerConfig, load_weights
from swarmdiff_planner.diffusion_planner import (
    VARIANTS,
    DiffusionPairPlanner,
    DiffusionPlannerConfig,
    default_weights,
)
from swarmdiff_planner.gaussian import w2_lengths
from swarmdiff_planner.geometry import Obstacles
from swarmdiff_planner.macro import SwarmPrmPlanner, plan_gmm_trajectory
from swarmdiff_planner.paths import SCENARIOS_DIR
from swarmdiff_planner.pipeline import planning_world
from swarmdiff_planner.scenario import load_scenario
from swarmdiff_planner.world import World

HELD_OUT_SEED = 1000
HELD_OUT_KINDS = ("env1_dense", "env2")  # the issue's; --kinds maze scatter: the lab arenas
# The shipped swarmdiff's training maps (out/dataset_2000; dataset_main is its first 500).
TRAINING = DatasetConfig(maps=2000)


class NoFallback:
    """An expert that never finds a path: isolates what the model itself achieves."""

    def plan_pairs(self, starts: np.ndarray, goals: np.ndarray,
                   min_scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (np.full((len(starts), len(goals), 256, 5), np.nan),
                np.full((len(starts), len(goals)), np.inf))


def matmul_gflops(threads: int) -> float:
    """GFLOP/s of a float32 1024 x 1024 matrix product on `threads` torch threads: how
    fast the machine was when the times beside it were taken (the VM's speed swings)."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    a = torch.randn(1024, 1024)
    a @ a
    t0 = time.perf_counter()
    for _ in range(20):
        a @ a
    torch.set_num_threads(before)
    return round(20 * 2 * 1024**3 / (time.perf_counter() - t0) / 1e9, 1)


def time_macro(runs: int, weights: dict[str, LoadedModel], config: DiffusionPlannerConfig,
               compile: bool = False) -> dict:
    scenario = load_scenario(SCENARIOS_DIR / "env1_dense_n100.yaml")
    t = time.perf_counter()
    world = planning_world(scenario)
    out: dict = {"scenario": scenario.name, "components": "4 x 4", "runs": runs,
                 "world_build_s": round(time.perf_counter() - t, 4),
                 "matmul_gflops_before": {n: matmul_gflops(n) for n in (1, 2)}}
    speed = 0.8 * scenario.robot.max_speed

    def plan(planner, margin_fn) -> tuple[float, float, int]:
        t0 = time.perf_counter()
        result = plan_gmm_trajectory(planner, margin_fn, scenario.starts, scenario.goals,
                                     speed=speed, radius=scenario.radius, seed=0, k=4)
        fallback = int(np.sum(getattr(planner, "last_fallback", np.zeros(0)) != ""))
        return time.perf_counter() - t0, result.timings["pairs_s"], fallback

    def expert_run() -> tuple[float, float, int]:
        t0 = time.perf_counter()
        planner = SwarmPrmPlanner(world, scenario.radius)  # fresh: roadmap built in the run
        _, pairs, fallback = plan(planner, planner.roadmap.margin)
        return time.perf_counter() - t0, pairs, fallback

    # One planner per variant for all runs, as a planner node keeps it: a roadmap built for
    # a fallback is reused.
    planners = {v: DiffusionPairPlanner(loaded, world, scenario.radius,
                                        replace(config, compile=False))
                for v, loaded in weights.items()}
    if compile:
        planners |= {f"{v}+compile": DiffusionPairPlanner(
            loaded, world, scenario.radius, replace(config, compile=True))
            for v, loaded in weights.items()}
    runners = {v: (lambda p=p: plan(p, p.margin)) for v, p in planners.items()}
    runners["swarmprm"] = expert_run
    warm_up = {}
    for name, run in runners.items():
        warm_up[name] = round(run()[0], 2)
    out["warm_up_s"] = warm_up
    # Round-robin, so that every method sees the same states of the VM (its speed swings).
    samples = {name: [] for name in runners}
    for _ in range(runs):
        for name, run in runners.items():
            samples[name].append(run())
    for name, rows in samples.items():
        times, pairs, falls = zip(*rows, strict=True)
        out[name] = {"t_macro_median_s": round(float(np.median(times)), 4),
                     "t_macro_min_s": round(float(np.min(times)), 4)}
        if name in planners:
            out[name].update(plan_pairs_median_s=round(float(np.median(pairs)), 4),
                             pairs_fallback_per_run=list(falls),
                             roadmap_built=planners[name].expert._roadmap is not None)
    out["matmul_gflops_after"] = {n: matmul_gflops(n) for n in (1, 2)}
    return out


def quality(maps: int, directory: Path, train_data: Path,
            loaded: dict[str, LoadedModel], sampling: DiffusionPlannerConfig,
            first: int | None = None, kinds: tuple[str, ...] = HELD_OUT_KINDS) -> dict:
    config = DatasetConfig(maps=maps, pairs_per_map=16, seed=HELD_OUT_SEED, shard_maps=maps,
                           mix=tuple((k, 1.0) for k in kinds))
    generate_dataset(directory, config, workers=2, progress=False)
    ds = load_dataset(directory)
    if (train_data / "metadata.json").exists():
        seen, checked = load_dataset(train_data).map_seeds, str(train_data)
    else:  # not on disk: the shipped swarmdiff's data (its model card), seeds computed
        seen = TRAINING.generator_seeds()
        checked = f"dataset seed {TRAINING.seed}, {TRAINING.maps} maps (computed)"
    overlap = len(set(seen.tolist()) & set(ds.map_seeds.tolist()))
    if overlap:
        raise RuntimeError(f"{overlap} held-out maps share a generator seed with training")
    rows = {}
    stats = {v: {"pairs": 0, "valid_first_round": 0, "valid": 0, "mean_ratio": [],
                 "w2_ratio": [], "unsafe_states": 0, "states": 0, "seconds": [], "kinds": {}}
             for v in loaded}
    for row in range(ds.n_maps if first is None else min(first, ds.n_maps)):
        mine = ds.map_index == ds.map_ids[row]
        if not mine.any():
            continue
        bounds = tuple(ds.bounds[row])
        obstacles = Obstacles(ds.obstacles(row))
        radius = float(ds.radius[row])
        world = World.from_obstacles(bounds, obstacles, config.resolution(str(ds.kinds[row])))
        starts = np.unique(ds.starts[mine].astype(np.float64), axis=0)
        goals = np.unique(ds.goals[mine].astype(np.float64), axis=0)
        ia = np.array([np.flatnonzero((starts == s).all(1))[0] for s in ds.starts[mine]])
        ib = np.array([np.flatnonzero((goals == g).all(1))[0] for g in ds.goals[mine]])
        expert = ds.trajectories[mine].astype(np.float64)
        rows[int(ds.map_ids[row])] = str(ds.kinds[row])
        for variant in loaded:
            st = stats[variant]
            planner = DiffusionPairPlanner(loaded[variant], world, radius, sampling,
                                           expert=NoFallback())
            t0 = time.perf_counter()
            trajs, _ = planner.plan_pairs(starts, goals, np.zeros((len(starts), len(goals))))
            st["seconds"].append(time.perf_counter() - t0)
            ok = planner.last_fallback[ia, ib] == ""
            st["pairs"] += len(ia)
            st["valid"] += int(ok.sum())
            kind = st["kinds"].setdefault(str(ds.kinds[row]), [0, 0])
            kind[0] += int(ok.sum())
            kind[1] += len(ia)
            st["valid_first_round"] += int((planner.last_round[ia, ib] == 0).sum())
            chosen = trajs[ia[ok], ib[ok]]
            if len(chosen):
                st["mean_ratio"] += list(mean_path_lengths(chosen)
                                         / mean_path_lengths(expert[ok]))
                st["w2_ratio"] += list(w2_lengths(chosen) / w2_lengths(expert[ok]))
                margins = exact_margins(chosen.reshape(-1, 5), obstacles, bounds, radius,
                                        config.alpha)
                st["unsafe_states"] += int((margins < 0).sum())
                st["states"] += margins.size
    kinds = list(rows.values())
    out = {"held_out_maps": len(rows), "dataset_seed": HELD_OUT_SEED,
           "per_kind": {k: kinds.count(k) for k in sorted(set(kinds))},
           "expert_pairs": int(next(iter(stats.values()))["pairs"]),
           "generator_seed_overlap_with_training": overlap, "training_seeds": checked}
    for variant, st in stats.items():
        out[variant] = {
            "valid_without_fallback_pct": round(100.0 * st["valid"] / max(st["pairs"], 1), 2),
            "valid_first_round_pct": round(100.0 * st["valid_first_round"]
                                           / max(st["pairs"], 1), 2),
            "valid_by_kind_pct": {k: round(100.0 * v / n, 2) for k, (v, n) in
                                  sorted(st["kinds"].items())},
            "mean_path_ratio_vs_expert": round(float(np.mean(st["mean_ratio"])), 4)
            if st["mean_ratio"] else None,
            "w2_length_ratio_vs_expert": round(float(np.mean(st["w2_ratio"])), 4)
            if st["w2_ratio"] else None,
            "exact_audit_unsafe_state_fraction": st["unsafe_states"] / max(st["states"], 1),
            "plan_pairs_s_per_map_median": round(float(np.median(st["seconds"])), 4),
        }
    return out


CARD_SECTION = "## Held-out benchmark (bench/macro_planner.py)"


def update_cards(results: dict, directory: Path) -> None:
    """Write (or replace) the benchmark section of each variant's model card."""
    q, t = results["quality"], results.get("timing", {})
    for variant in VARIANTS:
        path = directory / f"{variant}.md"
        if not path.exists() or variant not in q:
            continue
        r = q[variant]
        lines = [CARD_SECTION, "",
                 f"{q['held_out_maps']} maps never seen in training ({q['per_kind']}, dataset "
                 f"seed {q['dataset_seed']}, no generator seed shared with the training maps: "
                 f"{q.get('training_seeds', 'the training set')}), "
                 f"{q['expert_pairs']} expert pairs, planned without the expert fallback "
                 f"({results['threads']} CPU thread(s)), {results['samples']} samples per pair "
                 + f"from pure noise ({results['steps']} DDIM step(s))"
                 + (f", then for the pairs left unsafe from the geodesic prior noised to "
                    f"abar {results['prior']['abar']} ({results['prior']['steps']} DDIM "
                    "step(s))" if results.get("prior") else "")
                 + f", {results['final_steps']} guided steps at t = 0"
                 + (f", the chosen trajectories shortened ({results['shorten_steps']} steps)"
                    if results.get("shorten_steps") else "") + ":", "",
                 f"- valid without fallback: {r['valid_without_fallback_pct']} % "
                 f"(first sampling round, from noise: {r['valid_first_round_pct']} %; by "
                 f"kind: {r['valid_by_kind_pct']})",
                 f"- mean-path length / expert's on the same pairs: "
                 f"{r['mean_path_ratio_vs_expert']}; W2 length / expert's: "
                 f"{r['w2_length_ratio_vs_expert']}",
                 f"- exact-geometry audit of the chosen trajectories: unsafe state fraction "
                 f"{r['exact_audit_unsafe_state_fraction']:.2e}",
                 f"- plan_pairs per map (median): {r['plan_pairs_s_per_map_median']} s"]
        if variant in t:
            lines.append(f"- T_macro, 4 x 4 components on {t['scenario']} (median of "
                         f"{t['runs']}): {t[variant]['t_macro_median_s']} s (SwarmPRM expert "
                         f"with its roadmap: {t['swarmprm']['t_macro_median_s']} s)")
        text = path.read_text()
        head = text.split(CARD_SECTION)[0].rstrip("\n")
        path.write_text(head + "\n\n" + "\n".join(lines) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--maps", type=int, default=60)
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--threads", type=int, default=0,
                        help="torch threads while sampling (0: every core)")
    parser.add_argument("--samples", type=int, default=DiffusionPlannerConfig.samples,
                        help="trajectories sampled per pair")
    parser.add_argument("--steps", type=int, default=SamplerConfig.steps,
                        help="DDIM steps")
    parser.add_argument("--final-steps", type=int, default=SamplerConfig.final_steps,
                        help="guided steps at t = 0 after the DDIM steps")
    parser.add_argument("--compile", action="store_true",
                        help="time each variant through torch.compile too; quality compiled")
    parser.add_argument("--no-prior", action="store_true",
                        help="no round from the geodesic prior for the pairs left unsafe")
    parser.add_argument("--out", type=Path, default=Path("out/bench_macro"))
    parser.add_argument("--train-data", type=Path, default=Path("out/dataset_2000"))
    parser.add_argument("--skip-timing", action="store_true")
    parser.add_argument("--cards", type=Path, default=None,
                        help="write the results into the model cards in this directory")
    parser.add_argument("--first", type=int, default=None,
                        help="plan only the first FIRST held-out maps (a quick look)")
    parser.add_argument("--kinds", nargs="+", choices=KINDS, default=list(HELD_OUT_KINDS),
                        help="map kinds of the held-out maps (equal shares)")
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    parser.add_argument("--weights", nargs="+", default=[], metavar="VARIANT=PATH",
                        help="a candidate weights file instead of a variant's shipped one")
    args = parser.parse_args()
    paths = {v: default_weights(v) for v in args.variants}
    for item in args.weights:
        variant, _, path = item.partition("=")
        if variant not in paths or not path:
            parser.error(f"--weights {item}: want VARIANT=PATH with VARIANT in --variants")
        paths[variant] = Path(path)
    loaded = {v: load_weights(p) for v, p in paths.items()}
    sampling = DiffusionPlannerConfig(samples=args.samples, threads=args.threads,
                                      sampler=SamplerConfig(steps=args.steps,
                                                            final_steps=args.final_steps),
                                      prior_round=not args.no_prior, compile=args.compile)
    torch.set_flush_denormal(True)
    args.out.mkdir(parents=True, exist_ok=True)
    results = {"threads": sampling.torch_threads, "compile": args.compile,
               "samples": args.samples, "steps": args.steps, "final_steps": args.final_steps,
               "prior": None if args.no_prior else {
                   "abar": sampling.sampler.prior_abar, "steps": sampling.sampler.prior_steps},
               "shorten_steps": sampling.shorten_steps,
               "weights": {v: str(p) for v, p in paths.items()}}
    if not args.skip_timing:
        results["timing"] = time_macro(args.runs, loaded, sampling, args.compile)
        (args.out / "timing.json").write_text(json.dumps(results, indent=2) + "\n")
    results["quality"] = quality(args.maps, args.out / "held_out", args.train_data, loaded,
                                 sampling, args.first, tuple(args.kinds))
    text = json.dumps(results, indent=2)
    (args.out / "results.json").write_text(text + "\n")
    if args.cards is not None:
        update_cards(results, args.cards)
    print(text)


if __name__ == "__main__":
    main()
