"""`swarmdiff bench`: aggregation and tables, the quick check, resuming, the orca baseline."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from swarmdiff_planner import bench, pipeline
from swarmdiff_planner.bench import (
    BenchConfig,
    BenchError,
    aggregate,
    format_table,
    quick_failures,
    run_bench,
    run_dir,
    write_csv,
)
from swarmdiff_planner.cli import main
from swarmdiff_planner.geometry import Obstacles
from swarmdiff_planner.macro import PlanningError
from swarmdiff_planner.metrics import METRIC_KEYS, obstacle_clearance, path_lengths, walled
from swarmdiff_planner.pipeline import geodesic_paths, path_references
from swarmdiff_planner.scenario import save_scenario, scenario_from_dict

# A 12 m x 8 m room with one block between three robots and their goals.
TINY = {
    "name": "tiny",
    "workspace": {"x_min": 0.0, "x_max": 12.0, "y_min": 0.0, "y_max": 8.0},
    "obstacles": [[[5.0, 2.0], [7.0, 2.0], [7.0, 6.0], [5.0, 6.0]]],
    "robots": {"radius": 0.2, "model": "point",
               "start": {"positions": [[1.0, 3.5], [1.0, 4.0], [1.0, 4.5]]}},
    "goal": {"positions": [[11.0, 3.5], [11.0, 4.0], [11.0, 4.5]]},
}


def _row(scenario: str, method: str, seed: int, **values: float | None) -> dict:
    row = dict.fromkeys(METRIC_KEYS, 1.0)
    row.update(method=method, scenario=scenario, robots=20, seed=seed, pairs=4,
               pairs_fallback=0, robot_obstacle_collisions=0, robot_robot_collisions=0,
               success_rate=1.0, mean_path_length_m=105.0, lower_bound_path_length_m=100.0)
    row.update(values)
    return row


def test_aggregate_and_table_give_mean_and_spread(tmp_path):
    rows = [_row("env2_n20", "swarmprm", 0, t_sol_s=1.0, t_macro_s=0.5, sim_time_s=100.0),
            _row("env2_n20", "swarmprm", 1, t_sol_s=3.0, t_macro_s=1.5,
                 robot_robot_collisions=2, sim_time_s=140.0),
            _row("env2_n20", "orca", 0, pairs=None, pairs_fallback=None, t_sol_s=0.25)]
    cells = aggregate(rows)
    assert [(c.method, len(c.rows)) for c in cells] == [("swarmprm", 2), ("orca", 1)]
    assert cells[0].stat("t_sol_s") == pytest.approx((2.0, math.sqrt(2.0)))
    assert cells[0].ratio() == pytest.approx((1.05, 0.0))
    assert cells[1].stat("t_sol_s") == (0.25, 0.0)
    assert all(math.isnan(v) for v in cells[1].stat("pairs"))
    table = format_table(cells, "T")
    lines = table.splitlines()
    assert lines[0] == "### T" and lines[2].count("|") == lines[3].count("|")
    prm, orca = lines[4], lines[5]
    assert "| 2.00 ± 1.41 (1.00 ± 0.71) |" in prm and "| 0 / 2 |" in prm
    assert "| 1.050 ± 0.000 |" in prm and prm.endswith("| 120 ± 28 |")
    assert "| 0.25 (1.00) |" in orca and "±" not in orca

    write_csv(rows, tmp_path / "runs.csv")
    with (tmp_path / "runs.csv").open() as f:
        back = list(csv.DictReader(f))
    assert list(back[0]) == [*METRIC_KEYS, "error"] and back[2]["pairs"] == ""
    assert float(back[1]["t_sol_s"]) == 3.0


def test_quick_check_names_every_failure():
    clean = [_row("env2_n20", "swarmdiff", 0),
             _row("env2_n20", "orca", 0, pairs=None, pairs_fallback=None)]
    assert quick_failures(clean) == []
    bad = [_row("env1_dense_n20", "swarmprm", 0, robot_obstacle_collisions=1,
                min_obstacle_distance_m=0.19, success_rate=0.95),
           _row("env2_n20", "swarmdiff", 0, t_macro_s=math.nan, pairs=None)]
    reasons = quick_failures(bad)
    assert reasons[0] == ("swarmprm on env1_dense_n20 seed 0: 1 robot-obstacle collisions "
                          "(d_obs 0.190 m), success 0.950")
    assert reasons[1] == "swarmdiff on env2_n20 seed 0: non-finite t_macro_s, pairs"
    no_sim = _row("env2_n20", "swarmprm", 0, mpc_step_ms_median=None, sim_wall_s=None)
    assert quick_failures([no_sim], sim=False) == []
    assert "non-finite" in quick_failures([no_sim], sim=True)[0]


def test_geodesic_paths_keep_clearance_and_references_reach_goals():
    s = scenario_from_dict(TINY, "tiny")
    walls = walled(s.obstacles, (0.0, 12.0, 0.0, 8.0))
    clearance = 0.3
    paths, goal_index = geodesic_paths(s.starts, s.goals, walls, clearance)
    assert sorted(goal_index) == [0, 1, 2]
    for path in paths:
        # Around the block: longer than the straight 10 m, at least `clearance` off it.
        assert len(path) > 2 and path_lengths(path[None])[0] > 10.0
        sub = np.linspace(path[:-1], path[1:], 50).transpose(1, 0, 2).reshape(-1, 2)
        assert s.obstacles.signed_distance(sub).min() >= clearance - 1e-6
    speed = 1.6
    refs = path_references(paths, goal_index, speed, period=0.1)
    np.testing.assert_allclose(refs.positions[:, 0], s.starts)
    np.testing.assert_allclose(refs.positions[:, -1], s.goals[goal_index], atol=1e-12)
    step = np.linalg.norm(np.diff(refs.positions, axis=1), axis=2)
    assert np.all(step <= speed * np.diff(refs.times) + 1e-9)
    assert refs.positions.shape == (3, len(refs.times), 2)
    # Sampled chords cut corners by at most half a step.
    margin, _ = obstacle_clearance(refs.positions, s.obstacles, 0.2)
    assert margin >= clearance - 0.5 * speed * 0.1


def test_geodesic_paths_step_out_of_the_grown_obstacles():
    obstacles = Obstacles([np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])])
    starts, goals = np.array([[-0.1, 1.0]]), np.array([[4.0, 1.0]])
    paths, _ = geodesic_paths(starts, goals, obstacles, clearance=0.5)
    np.testing.assert_allclose(paths[0][:2], [[-0.1, 1.0], [-0.5, 1.0]], atol=1e-9)
    assert obstacles.signed_distance(paths[0][1:]).min() >= 0.5 - 1e-9


def test_orca_plan_without_simulation_reaches_goals():
    s = scenario_from_dict(TINY, "tiny")
    run = pipeline.plan_scenario(s, "orca", sim=False)
    m = run.metrics
    assert run.macro is None and m["pairs"] is None and m["pairs_fallback"] is None
    assert m["success_rate"] == 1.0 and m["robot_obstacle_collisions"] == 0
    assert m["mean_path_length_m"] >= m["lower_bound_path_length_m"]
    assert m["t_sol_s"] == pytest.approx(m["t_macro_s"] + m["t_micro_s"])


@pytest.fixture
def tiny_dir(tmp_path):
    """A scenarios folder holding the quick table's two names (both the tiny room)."""
    folder = tmp_path / "scenarios"
    folder.mkdir()
    for name in bench.TABLES["quick"]:
        save_scenario(scenario_from_dict({**TINY, "name": name}, name), folder / f"{name}.yaml")
    return folder


def test_resume_skips_runs_that_have_metrics(tiny_dir, tmp_path, monkeypatch):
    out = tmp_path / "out"
    config = BenchConfig(table="quick", out=out, methods=("orca",), seeds=2, sim=False,
                         scenarios_dir=tiny_dir)
    done = run_dir(out, "env2_n20", "orca", 1)
    done.mkdir(parents=True)
    marker = _row("env2_n20", "orca", 1, sim_wall_s=None, t_sol_s=123.0)
    (done / "metrics.json").write_text(json.dumps(marker))
    assert run_bench(config, progress=False, run_missing=False) == [marker]
    calls = []
    real = pipeline.plan_scenario
    monkeypatch.setattr(pipeline, "plan_scenario",
                        lambda *a, **k: calls.append(a[1:]) or real(*a, **k))
    rows = run_bench(config, progress=False)
    assert len(rows) == 4 and len(calls) == 3 and rows[3]["t_sol_s"] == 123.0
    assert (run_dir(out, "env1_dense_n20", "orca", 0) / "plan.png").exists()
    assert run_bench(config, progress=False) == rows and len(calls) == 3
    table = bench.write_report(rows, config)
    assert (out / "tablequick.md").read_text() == table
    assert (out / "timings.png").exists() and (out / "figures" / "env2_orca.png").exists()
    with pytest.raises(BenchError, match="made without the simulation"):
        run_bench(BenchConfig(table="quick", out=out, methods=("orca",), seeds=1,
                              scenarios_dir=tiny_dir), progress=False)


def test_a_failed_run_is_recorded_and_not_rerun(tiny_dir, tmp_path, monkeypatch):
    config = BenchConfig(table="quick", out=tmp_path / "out", methods=("swarmprm", "orca"),
                         seeds=1, sim=False, scenarios_dir=tiny_dir)
    calls = []
    real = pipeline.plan_scenario

    def fake(scenario, method, **kwargs):
        calls.append(method)
        if method == "swarmprm":
            raise PlanningError("no safe start Gaussian\nsecond line")
        return real(scenario, method, **kwargs)

    monkeypatch.setattr(pipeline, "plan_scenario", fake)
    rows = run_bench(config, progress=False)
    assert calls == ["swarmprm", "orca"] * 2
    assert rows[0]["error"] == "no safe start Gaussian" and rows[0]["robots"] == 3
    assert (run_dir(config.out, "env2_n20", "swarmprm", 0) / bench.FAILED).exists()
    assert run_bench(config, progress=False) == rows and len(calls) == 4
    table = bench.write_report(rows, config)
    prm = next(line for line in table.splitlines() if "| swarmprm |" in line)
    assert "| 1 (1 failed) | – (–) |" in prm
    # (orca's references, without the closed loop, cross at the block's corners)
    assert [f for f in quick_failures(rows, sim=False) if f.startswith("swarmprm")] == [
        f"swarmprm on {name} seed 0: failed: no safe start Gaussian"
        for name in bench.TABLES["quick"]]
    assert not (config.out / "figures" / "env2_swarmprm.png").exists()


@pytest.mark.parametrize("argv, message", [
    (["--table", "3", "--scenarios", "env2_n20"], "scenario env2_n20 is not in table 3"),
    (["--table", "3", "--methods", "orca"], "table 3 runs the planner node's method"),
    (["--table", "3", "--report-only"], "no runs in "),
    (["--quick", "--table", "1"], "give exactly one of --table and --quick"),
    (["--quick", "--methods", "orca", "rrt"], "unknown method rrt; available: "),
    (["--table", "1", "--seeds", "0"], "--seeds must be at least 1"),
    (["--table", "2", "--report-only"], "no runs in "),
    (["--table", "2", "--scenarios", "env2_n500"], "scenario env2_n500 is not in table 2"),
])
def test_cli_errors_are_one_line(argv, message, tmp_path, capsys):
    assert main(["bench", *argv, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"swarmdiff bench: error: {message}")


def test_scenarios_pick_rows_of_the_table(tmp_path):
    config = BenchConfig(table="1", out=tmp_path, methods=("orca",), seeds=2,
                         scenarios=("env2_n500", "env1_dense_n20"))
    assert config.runs() == [("env1_dense_n20", "orca", 0), ("env1_dense_n20", "orca", 1),
                             ("env2_n500", "orca", 0), ("env2_n500", "orca", 1)]


def test_missing_scenario_is_a_bench_error(tmp_path):
    config = BenchConfig(table="2", out=tmp_path, scenarios_dir=tmp_path)
    with pytest.raises(BenchError, match="missing scenario .*env1_sparse_n500.yaml"):
        run_bench(config, progress=False)


def test_table3_from_sim_summaries(tmp_path):
    """Table III rows come from `swarmdiff sim` summaries already in the folder (none is
    run with --report-only): arrivals per seed, completion only where all arrived."""
    from swarmdiff_planner.bench_ros import run_ros_table, write_ros_report

    base = {"scenario": "maze_10", "robots": 10, "failure": "", "mean_path_length_m": 15.0,
            "lower_bound_path_length_m": 12.1, "min_obstacle_distance_m": 0.3,
            "min_robot_distance_m": 0.55, "robot_obstacle_collisions": 0,
            "robot_robot_collisions": 0, "mpc_step_ms_median": 2.0, "mpc_step_ms_p99": 6.0,
            "sim_s": 50.0, "wall_s": 100.0}
    for seed, arrived, sim_s in ((0, 10, 48.0), (1, 7, 90.0)):
        folder = tmp_path / "maze_10" / f"seed{seed}"
        folder.mkdir(parents=True)
        (folder / "summary.json").write_text(json.dumps({**base, "arrived": arrived,
                                                         "sim_s": sim_s}))
    rows = run_ros_table(tmp_path, seeds=3, progress=False, run_missing=False)
    assert [(r["seed"], r["completion_s"]) for r in rows] == [(0, 48.0), (1, None)]
    table = write_ros_report(rows, tmp_path)
    line = next(x for x in table.splitlines() if x.startswith("| maze_10 "))
    assert "| 10/7 |" in line and "| 48.0 (1 of 2 complete) |" in line
    assert "15.00 ± 0.00 (12.10 ± 0.00)" in line
    with (tmp_path / "runs3.csv").open() as f:
        assert [r["completion_s"] for r in csv.DictReader(f)] == ["48.0", ""]
