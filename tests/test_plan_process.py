"""The planner node's planning process (ROS-free): plans, errors and a restart."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import numpy as np
import pytest

from swarmdiff_planner.macro import PlanningError
from swarmdiff_planner.pipeline import planning_world
from swarmdiff_planner.plan_process import PlanProcess, PlanSetup
from swarmdiff_planner.scenario import load_scenario

MAZE = Path(__file__).resolve().parents[1] / "params" / "scenarios" / "maze_10.yaml"


@pytest.fixture(scope="module")
def maze():
    scenario = load_scenario(MAZE)
    process = PlanProcess(PlanSetup("swarmprm", scenario.robot, scenario.radius,
                                    sampler_nodes=600))
    process.use_world(planning_world(scenario), scenario.clearance)
    yield scenario, process
    process.close()


def test_plans_in_the_child_end_on_the_goals_and_repeat(maze) -> None:
    scenario, process = maze
    first = process.plan(scenario.starts, scenario.goals)
    second = process.plan(scenario.starts, scenario.goals)
    refs = first.references
    assert refs.positions.shape[0] == len(scenario.starts)
    np.testing.assert_allclose(refs.positions[:, 0], scenario.starts, atol=1e-9)
    assert _goal_index(refs.positions[:, -1], scenario.goals) == list(range(10))
    np.testing.assert_array_equal(second.references.positions, refs.positions)
    np.testing.assert_array_equal(second.macro.trajectory.states, first.macro.trajectory.states)
    assert first.t_macro_s > 0.0 and first.t_micro_s > 0.0


def test_an_error_in_the_child_is_raised_here_and_the_child_goes_on(maze) -> None:
    scenario, process = maze
    with pytest.raises((PlanningError, ValueError)):
        process.plan(scenario.starts, scenario.goals[:3])
    assert process.plan(scenario.starts, scenario.goals).references.positions.shape[0] == 10


def test_a_killed_child_is_an_error_then_a_new_one_plans_on_the_last_map(maze) -> None:
    scenario, process = maze
    os.kill(process._proc.pid, signal.SIGKILL)
    process._proc.join(10.0)
    with pytest.raises(RuntimeError, match="planning process ended"):
        process._answer()
    refs = process.plan(scenario.starts, scenario.goals).references
    assert _goal_index(refs.positions[:, -1], scenario.goals) == list(range(10))


def _goal_index(ends: np.ndarray, goals: np.ndarray) -> list[int]:
    """Sorted indices of the goal points the ends (N, 2) stand on (within 1 nm)."""
    d = np.linalg.norm(ends[:, None] - goals[None], axis=2)
    assert np.all(d.min(axis=1) < 1e-9)
    return sorted(int(i) for i in d.argmin(axis=1))


def test_missing_weights_are_an_error_at_start() -> None:
    scenario = load_scenario(MAZE)
    with pytest.raises(ValueError, match="unknown variant"):
        PlanProcess(PlanSetup("no-such-model", scenario.robot, scenario.radius))


@pytest.mark.slow
def test_a_compiling_planner_warms_up_with_the_map_then_plans_at_speed() -> None:
    """sampler_compile: the map's warm-up plan pays the compile (tens of seconds, against
    well under one for a plan), and the plans repeat."""
    scenario = load_scenario(MAZE)
    process = PlanProcess(PlanSetup("swarmdiff", scenario.robot, scenario.radius,
                                    sampler_compile=True))
    try:
        ready_s = process.use_world(planning_world(scenario), scenario.clearance)
        first = process.plan(scenario.starts, scenario.goals)
        second = process.plan(scenario.starts, scenario.goals)
    finally:
        process.close()
    assert ready_s > 2.0 * first.t_macro_s
    assert _goal_index(first.references.positions[:, -1], scenario.goals) == list(range(10))
    np.testing.assert_array_equal(second.macro.trajectory.states,
                                  first.macro.trajectory.states)
