"""`swarmdiff bench`: the paper's evaluation, every method side by side (ROS-free).

Each (scenario, method, seed) run goes through `pipeline.plan_scenario`, the code path of
`swarmdiff plan`, and writes `OUT/<scenario>/<method>/seed<k>/{metrics.json, plan.png,
result.npz}`; a run whose planner raises (e.g. an infeasible transport LP) writes
`failed.json` (its identity and the error) instead, counts as failed in the tables and
fails the quick check. A run with either file is not run again (metrics.json is written
last), so an interrupted benchmark resumes. From all runs: `OUT/runs.csv` (one row per
run, the keys of design.md section 3), `OUT/table<k>.md` (mean and spread over seeds per
scenario and method), `OUT/timings.png` (T_macro and T_sol against N per method) and
`OUT/figures/<environment>_<method>.png` (the run at the environment's largest N).

Tables: I, swarm size (env1 dense and env2 at N = 20, 50, 100, 500); II, obstacle density
(env1 sparse, middle, dense at N = 500); quick, one N = 20 scenario per environment, which
must be collision-free, reach every goal and give finite metrics (`quick_failures`).
"""

from __future__ import annotations

import csv
import json
import math
import shutil
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from swarmdiff_controller.simulator import SimConfig
from swarmdiff_planner.metrics import METRIC_KEYS
from swarmdiff_planner.paths import SCENARIOS_DIR
from swarmdiff_planner.pipeline import METHODS

TABLES: dict[str, tuple[str, ...]] = {
    # Smallest swarms first: an interrupted run has whole rows of small N.
    "1": tuple(f"{env}_n{n}" for n in (20, 50, 100, 500) for env in ("env1_dense", "env2")),
    "2": tuple(f"env1_{d}_n500" for d in ("sparse", "middle", "dense")),
    "quick": ("env1_dense_n20", "env2_n20"),
}
TITLES = {
    "1": "Table I: performance against swarm size (env1 dense, env2)",
    "2": "Table II: performance against obstacle density (env1, N = 500)",
    "quick": "Quick check: one N = 20 scenario per environment",
}
# Keys that are null by design: a method without GMM pairs, a run without the simulator.
_PAIR_KEYS = ("pairs", "pairs_fallback")
_SIM_KEYS = ("mpc_step_ms_median", "mpc_step_ms_p99", "sim_time_s", "sim_wall_s")


FAILED = "failed.json"


class BenchError(ValueError):
    """A user error: bad arguments or an output folder made with other settings."""


@dataclass(frozen=True)
class BenchConfig:
    """What to run. table: a key of TABLES; seeds: runs per cell (seeds 0..seeds-1);
    sim: closed-loop simulation (else the metrics are of the references); workers:
    processes for the controllers in each simulation (SimConfig.workers); scenarios: the
    table's rows to run (empty: all)."""

    table: str
    out: Path
    methods: tuple[str, ...] = METHODS
    seeds: int = 3
    sim: bool = True
    workers: int = 1
    scenarios: tuple[str, ...] = ()
    scenarios_dir: Path = SCENARIOS_DIR

    def __post_init__(self) -> None:
        if self.table not in TABLES:
            raise BenchError(f"unknown table {self.table!r}; one of {', '.join(TABLES)}")
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown or not self.methods:
            raise BenchError(f"unknown method {unknown[0] if unknown else '(none)'}; "
                             f"available: {', '.join(METHODS)}")
        foreign = [s for s in self.scenarios if s not in TABLES[self.table]]
        if foreign:
            raise BenchError(f"scenario {foreign[0]} is not in table {self.table}; its rows: "
                             f"{', '.join(TABLES[self.table])}")
        if self.seeds < 1:
            raise BenchError(f"--seeds must be at least 1, got {self.seeds}")

    def runs(self) -> list[tuple[str, str, int]]:
        """Every (scenario, method, seed) of the table, scenario-major."""
        rows = [s for s in TABLES[self.table] if not self.scenarios or s in self.scenarios]
        return [(s, m, k) for s in rows for m in self.methods for k in range(self.seeds)]


def run_dir(out: Path, scenario: str, method: str, seed: int) -> Path:
    """The folder of one run."""
    return out / scenario / method / f"seed{seed}"


# runs.csv columns: the metrics, then why a run failed (empty when it did not).
CSV_KEYS = (*METRIC_KEYS, "error")


def _load_done(path: Path, sim: bool) -> dict:
    metrics = json.loads(path.read_text())
    if path.name == FAILED:
        return metrics
    if (metrics.get("sim_wall_s") is not None) != sim:
        made = "with" if metrics.get("sim_wall_s") is not None else "without"
        raise BenchError(f"{path} was made {made} the simulation; use another --out")
    return metrics


def run_bench(config: BenchConfig, progress: bool = True, run_missing: bool = True
              ) -> list[dict]:
    """Run what is missing from `config.out` (or, without `run_missing`, skip it); the
    metrics of every run made, in `config.runs()` order (a failed run: the keys of
    design.md section 3 null but its identity, and `error`). Raises BenchError if a
    scenario file is missing."""
    from swarmdiff_planner.pipeline import plan_scenario, write_outputs
    from swarmdiff_planner.scenario import load_scenario

    runs = config.runs()
    for name in dict.fromkeys(s for s, _, _ in runs):
        if not (config.scenarios_dir / f"{name}.yaml").exists():
            raise BenchError(f"missing scenario {config.scenarios_dir / name}.yaml "
                             "(params/scenarios/regenerate.sh makes it)")
    rows, scenarios = [], {}
    bar = tqdm(runs, desc="bench", unit="run", disable=not progress)
    for name, method, seed in bar:
        folder = run_dir(config.out, name, method, seed)
        done = [folder / f for f in ("metrics.json", FAILED) if (folder / f).exists()]
        if done:
            rows.append(_load_done(done[0], config.sim))
            continue
        if not run_missing:
            continue
        bar.set_postfix_str(f"{name} {method} seed {seed}")
        if name not in scenarios:
            scenarios = {name: load_scenario(config.scenarios_dir / f"{name}.yaml")}
        try:
            run = plan_scenario(scenarios[name], method, seed=seed, sim=config.sim,
                                workers=config.workers)
        except RuntimeError as exc:  # PlanningError, TransportError: the method failed
            row = {**dict.fromkeys(METRIC_KEYS), "method": method, "scenario": name,
                   "robots": scenarios[name].n_robots, "seed": seed,
                   "error": str(exc).splitlines()[0]}
            folder.mkdir(parents=True, exist_ok=True)
            (folder / FAILED).write_text(json.dumps(row, indent=2) + "\n")
            rows.append(row)
            continue
        write_outputs(run, scenarios[name], folder)
        rows.append(run.metrics)
    return rows


def write_csv(rows: Sequence[dict], path: Path, keys: Sequence[str] = CSV_KEYS) -> None:
    """One line per run, the columns `keys` (default `CSV_KEYS`), empty where null."""
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: "" if row.get(k) is None else row[k] for k in keys})


def _values(rows: Iterable[dict], key: str) -> np.ndarray:
    return np.array([math.nan if r.get(key) is None else float(r[key]) for r in rows])


@dataclass
class Cell:
    """One table row: a scenario and a method, aggregated over seeds."""

    scenario: str
    method: str
    robots: int
    rows: list[dict]

    @property
    def ok(self) -> list[dict]:
        """The runs that did not fail."""
        return [r for r in self.rows if not r.get("error")]

    def stat(self, key: str) -> tuple[float, float]:
        """(mean, sample standard deviation; 0 for one seed) of a metric over the seeds
        that did not fail; nan where it is null or every seed failed."""
        v = _values(self.ok, key)
        if np.isnan(v).any() or len(v) == 0:
            return math.nan, math.nan
        return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0

    def ratio(self) -> tuple[float, float]:
        """(mean, spread) over seeds of mean path length / geodesic lower bound."""
        r = _values(self.ok, "mean_path_length_m") / _values(self.ok,
                                                             "lower_bound_path_length_m")
        if len(r) == 0:
            return math.nan, math.nan
        return float(r.mean()), float(r.std(ddof=1)) if len(r) > 1 else 0.0


def aggregate(rows: Sequence[dict]) -> list[Cell]:
    """Rows grouped by (scenario, method), in first-seen order (`write_report` sorts them
    by environment and N, stably)."""
    cells: dict[tuple[str, str], Cell] = {}
    for r in rows:
        key = (r["scenario"], r["method"])
        if key not in cells:
            cells[key] = Cell(r["scenario"], r["method"], int(r["robots"]), [])
        cells[key].rows.append(r)
    return list(cells.values())


def _fmt(stat: tuple[float, float], digits: int, spread: bool) -> str:
    mean, std = stat
    if math.isnan(mean):
        return "–"
    return f"{mean:.{digits}f} ± {std:.{digits}f}" if spread else f"{mean:.{digits}f}"


def format_table(cells: Sequence[Cell], title: str) -> str:
    """Markdown table: the paper's columns (T_sol with T_macro in brackets, mean path
    length, d_obs, d_rob) and success, collisions, path / lower bound, MPC step time and
    T_task, the simulated time of the run; mean ± sample standard deviation over seeds
    where a cell has more than one; the seeds column counts failed runs, which the
    statistics leave out."""
    head = ("| scenario | N | method | seeds | T_sol [s] (T_macro) | mean path [m] | "
            "path / LB | d_obs [m] | d_rob [m] | success | collisions obs / rob | "
            "MPC step [ms] median (p99) | T_task [s] |")
    lines = [f"### {title}", "", head, "|" + "---|" * head.count(" | ") + "---|"]
    for c in cells:
        s = len(c.ok) > 1
        obs = _values(c.ok, "robot_obstacle_collisions").sum()
        rob = _values(c.ok, "robot_robot_collisions").sum()
        failed = len(c.rows) - len(c.ok)
        seeds = f"{len(c.rows)} ({failed} failed)" if failed else str(len(c.rows))
        lines.append(
            f"| {c.scenario} | {c.robots} | {c.method} | {seeds} | "
            f"{_fmt(c.stat('t_sol_s'), 2, s)} ({_fmt(c.stat('t_macro_s'), 2, s)}) | "
            f"{_fmt(c.stat('mean_path_length_m'), 1, s)} | {_fmt(c.ratio(), 3, s)} | "
            f"{_fmt(c.stat('min_obstacle_distance_m'), 3, s)} | "
            f"{_fmt(c.stat('min_robot_distance_m'), 3, s)} | "
            f"{_fmt(c.stat('success_rate'), 3, s)} | {obs:.0f} / {rob:.0f} | "
            f"{_fmt(c.stat('mpc_step_ms_median'), 2, False)} "
            f"({_fmt(c.stat('mpc_step_ms_p99'), 1, False)}) | "
            f"{_fmt(c.stat('sim_time_s'), 0, s)} |")
    lines += ["", "Sums of collisions over seeds (distinct robots / pairs per run); d_obs, "
              "d_rob: minimum centre distances over the run; LB: geodesic lower bound; "
              "T_task: simulated seconds until every robot has arrived (the time limit, "
              f"{SimConfig.time_limit_factor} x the references' duration + "
              f"{SimConfig.time_limit_extra:.0f} s, where success < 1)."]
    return "\n".join(lines) + "\n"


def quick_failures(rows: Sequence[dict], sim: bool = True) -> list[str]:
    """Why runs fail the quick check, one entry per failing run (empty: all pass).

    A run fails if its planner failed, a robot collides (with an obstacle or a robot),
    success is below 1, or a metric is non-finite or null where the method has the stage
    that makes it.
    """
    out = []
    for r in rows:
        if r.get("error"):
            out.append(f"{r['method']} on {r['scenario']} seed {r['seed']}: failed: "
                       f"{r['error']}")
            continue
        why = []
        nullable = (*(_PAIR_KEYS if r["method"] == "orca" else ()), *(() if sim else _SIM_KEYS))
        bad = [k for k in METRIC_KEYS if k not in ("method", "scenario")
               and (r.get(k) is None and k not in nullable
                    or r.get(k) is not None and not math.isfinite(float(r[k])))]
        if bad:
            why.append(f"non-finite {', '.join(bad)}")
        if r.get("robot_obstacle_collisions"):
            why.append(f"{r['robot_obstacle_collisions']} robot-obstacle collisions "
                       f"(d_obs {r['min_obstacle_distance_m']:.3f} m)")
        if r.get("robot_robot_collisions"):
            why.append(f"{r['robot_robot_collisions']} robot-robot collisions "
                       f"(d_rob {r['min_robot_distance_m']:.3f} m)")
        if r.get("success_rate") is not None and r["success_rate"] < 1.0:
            why.append(f"success {r['success_rate']:.3f}")
        if why:
            out.append(f"{r['method']} on {r['scenario']} seed {r['seed']}: {', '.join(why)}")
    return out


def environment(scenario: str) -> str:
    """`env1_dense_n500` -> `env1_dense`."""
    return scenario.rsplit("_n", 1)[0]


def plot_timings(cells: Sequence[Cell], path: Path) -> None:
    """T_macro and T_sol (mean over seeds, spread as error bars) against N, one line per
    method and environment, log-log, PNG."""
    from swarmdiff_planner.plotting import plt  # with the file-only backend

    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2), layout="constrained")
    envs = list(dict.fromkeys(environment(c.scenario) for c in cells))
    methods = list(dict.fromkeys(c.method for c in cells))
    styles = ["-o", "--s", ":^", "-.v"]
    for ax, key, label in zip(axes, ("t_macro_s", "t_sol_s"), ("T_macro [s]", "T_sol [s]"),
                              strict=True):
        for mi, method in enumerate(methods):
            for ei, env in enumerate(envs):
                line = sorted((c for c in cells if c.method == method
                               and environment(c.scenario) == env), key=lambda c: c.robots)
                if not line:
                    continue
                mean, std = np.array([c.stat(key) for c in line]).T
                ax.errorbar([c.robots for c in line], mean, yerr=std,
                            fmt=styles[ei % len(styles)], color=f"C{mi}", ms=4, capsize=2,
                            label=f"{method} · {env}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("robots N")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside right upper", fontsize=7)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def collect_figures(cells: Sequence[Cell], out: Path) -> list[Path]:
    """Copy each environment's largest-N run (its first seed that did not fail) of every
    method, the plan.png of `pipeline.write_outputs`, to
    `out/figures/<environment>_<method>.png`."""
    largest: dict[str, int] = {}
    for c in cells:
        largest[environment(c.scenario)] = max(largest.get(environment(c.scenario), 0),
                                               c.robots)
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    made = []
    for c in cells:
        env = environment(c.scenario)
        if c.robots != largest[env] or not c.ok:
            continue
        src = run_dir(out, c.scenario, c.method, int(c.ok[0]["seed"])) / "plan.png"
        if src.exists():
            made.append(figures / f"{env}_{c.method}.png")
            shutil.copyfile(src, made[-1])
    return made


def write_report(rows: Sequence[dict], config: BenchConfig) -> str:
    """runs.csv, table<k>.md, timings.png and figures/ in `config.out`; the table text."""
    cells = sorted(aggregate(rows), key=lambda c: (environment(c.scenario), c.robots))
    write_csv(rows, config.out / "runs.csv")
    table = format_table(cells, TITLES[config.table])
    (config.out / f"table{config.table}.md").write_text(table)
    plot_timings(cells, config.out / "timings.png")
    collect_figures(cells, config.out)
    return table
