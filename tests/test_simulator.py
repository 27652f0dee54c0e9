"""Closed-loop batch simulator: reference windows and clocks, swaps through each other
without collisions, a car parking behind itself, a robot losing its pose.

Collisions are judged as in metrics.json (centre distances against radius and 2 * radius,
exact obstacle polygons), arrival with the simulator's own tolerance.
"""

from __future__ import annotations

import numpy as np
import pytest

from swarmdiff_controller.simulator import (
    SimConfig,
    advance_clocks,
    reference_windows,
    simulate,
)
from swarmdiff_planner.geometry import Obstacles
from swarmdiff_planner.metrics import compute_metrics, walled
from swarmdiff_planner.robots import load_robot_spec

BOUNDS = (0.0, 8.0, 0.0, 6.0)  # x_min, x_max, y_min, y_max [m]
PILLAR = np.array([[3.85, 0.8], [4.15, 0.8], [4.15, 1.1], [3.85, 1.1]])


def _lines(starts: np.ndarray, goals: np.ndarray, duration: float) -> tuple[np.ndarray, np.ndarray]:
    """Straight references (N, 256, 2) from starts to goals (N, 2), smooth at both ends,
    on a shared axis of 256 times over `duration` seconds."""
    s = np.linspace(0.0, 1.0, 256)
    u = s * s * (3.0 - 2.0 * s)
    positions = starts[:, None] + u[None, :, None] * (goals - starts)[:, None]
    return positions, duration * s


def _run(model: str, starts: np.ndarray, goals: np.ndarray, duration: float, **kwargs):
    spec = load_robot_spec(model)
    obstacles = Obstacles([PILLAR])
    ref, times = _lines(starts, goals, duration)
    result = simulate(spec, ref, times, walled(obstacles, BOUNDS).vertices, **kwargs)
    metrics = compute_metrics(result.positions, spec.radius, obstacles, starts, goals, BOUNDS)
    return spec, result, metrics


def test_reference_windows_per_robot_times_match_shared_time() -> None:
    rng = np.random.default_rng(0)
    ref = rng.uniform(0.0, 5.0, (3, 20, 2))
    times = np.cumsum(rng.uniform(0.1, 0.5, 20))
    shared = reference_windows(ref, times, 1.7, 0.1, 6)
    per_robot = reference_windows(ref, times, np.full(3, 1.7), 0.1, 6)
    np.testing.assert_allclose(per_robot, shared)
    mixed = reference_windows(ref, times, np.array([0.0, 1.7, 99.0]), 0.1, 6)
    np.testing.assert_allclose(mixed[1], shared[1])
    np.testing.assert_allclose(mixed[0, 0], ref[0, 0])  # before the start: held
    np.testing.assert_allclose(mixed[2], np.repeat(ref[2, -1:], 6, axis=0))  # held at end


def test_clock_waits_for_a_robot_held_back_and_jumps_for_one_ahead() -> None:
    config = SimConfig(dt=0.1)
    times = np.linspace(0.0, 10.0, 256)
    ref = np.stack([np.column_stack([times, np.zeros(256)])] * 4)  # 1 m/s along x
    clock = np.full(4, 5.0)
    # On track; 0.65 m behind (slowed); 1 m ahead (jumps); 1.5 m behind and 0.5 m aside
    # (astray: back to where it is).
    positions = np.array([[5.0, 0.0], [4.35, 0.0], [6.0, 0.0], [3.5, 0.5]])
    new = advance_clocks(clock, positions, ref, times, config)
    slowed = (config.lag_stop - 0.65) / (config.lag_stop - config.lag_slow)
    np.testing.assert_allclose(new[:2], [5.1, 5.0 + 0.1 * slowed], atol=1e-9)
    np.testing.assert_allclose(new[2:], [6.0, 3.5], atol=0.05)
    lost = advance_clocks(clock, np.full((4, 2), np.nan), ref, times, config)
    np.testing.assert_allclose(lost, clock)


def test_point_robots_swap_head_on_through_each_other() -> None:
    """Six robots, two groups of three meeting head-on lane by lane (exactly symmetric),
    a pillar beside the lower lane, walls around: every robot reaches its own goal."""
    left = np.array([[1.0, 2.0], [1.0, 3.0], [1.0, 4.0]])
    right = left + [6.0, 0.0]
    starts, goals = np.concatenate([left, right]), np.concatenate([right, left])
    spec, result, metrics = _run("point", starts, goals, 8.0, config=SimConfig(dt=0.1))
    assert result.arrived.all(), result.positions[:, -1]
    assert metrics["robot_robot_collisions"] == 0 and metrics["robot_obstacle_collisions"] == 0
    assert metrics["success_rate"] == 1.0
    assert metrics["min_robot_distance_m"] >= 2 * spec.radius
    assert result.events["solver_failure"] == 0


def test_cars_swap_lanes_head_on_and_park() -> None:
    """Four R550s, two per side in two lanes 1.2 m apart, swap sides: they pass each other
    (cars cannot turn in place) and stop within the arrival tolerance of their goals."""
    left = np.array([[1.0, 2.4], [1.0, 3.6]])
    right = left + [6.0, 0.0]
    starts, goals = np.concatenate([left, right]), np.concatenate([right, left])
    spec, result, metrics = _run("wheeltec_r550", starts, goals, 14.0, config=SimConfig())
    assert result.arrived.all(), result.positions[:, -1]
    assert metrics["robot_robot_collisions"] == 0 and metrics["robot_obstacle_collisions"] == 0
    assert metrics["success_rate"] == 1.0


def test_car_backs_into_a_goal_behind_it() -> None:
    """A goal 0.6 m straight behind a car (inside its turning circle): it reverses to it."""
    spec = load_robot_spec("wheeltec_r550")
    start, goal = np.array([[4.0, 3.0]]), np.array([[3.4, 3.0]])
    ref = np.concatenate([np.repeat(start[:, None], 10, axis=1), goal[:, None]], axis=1)
    times = np.arange(11.0) * 0.1
    facing_away = np.array([[4.0, 3.0, 0.0]])
    config = SimConfig(time_limit_extra=15.0)
    result = simulate(spec, ref, times, [], config, initial_poses=facing_away)
    assert result.arrived.all()
    assert np.linalg.norm(result.positions[0, -1] - goal[0]) <= config.arrival_tolerance
    assert result.commands[0, :, 0].min() < 0.0  # it backed up


@pytest.mark.parametrize("lost_from", [0, 15])
def test_robot_without_pose_brakes_while_the_others_arrive(lost_from: int) -> None:
    """Robot 0's pose turns NaN (mocap track lost): its controller brakes (zero command,
    counted as invalid input) from then on; the other robots still arrive."""
    starts = np.array([[1.0, 1.0], [1.0, 5.0], [2.0, 3.0]])
    goals = starts + [5.0, 0.0]

    def lose_robot_0(step: int, poses: np.ndarray) -> np.ndarray:
        if step >= lost_from:
            poses = poses.copy()
            poses[0] = np.nan
        return poses

    config = SimConfig(time_limit_factor=1.0, time_limit_extra=5.0)
    spec, result, metrics = _run(
        "point", starts, goals, 8.0, config=config, measurement_fault=lose_robot_0
    )
    np.testing.assert_array_equal(result.commands[0, lost_from:], 0.0)
    assert result.events["invalid_input"] == result.commands.shape[1] - lost_from
    assert not result.arrived[0] and result.arrived[1:].all()
    # Braked at the acceleration limit: it comes to rest within v / a.
    assert np.linalg.norm(result.positions[0, -1] - result.positions[0, -20]) < 1e-9
    assert metrics["robot_robot_collisions"] == 0


def test_crowd_through_one_point_keeps_the_margin() -> None:
    """12 point robots on a 2.5 m circle, each bound for the opposite point (every reference
    runs through the centre at once), with the point-robot defaults: the
    one-step check keeps every pair 2 r + margin apart. (They do not get through: an
    exactly symmetric crowd deadlocks in the middle, a known weakness.)"""
    angle = np.linspace(0.0, 2.0 * np.pi, 12, endpoint=False)
    starts = np.column_stack([4.0 + 2.5 * np.cos(angle), 3.0 + 2.5 * np.sin(angle)])
    goals = np.array([8.0, 6.0]) - starts
    spec = load_robot_spec("point")
    config = SimConfig.for_robot(spec, time_limit_extra=5.0)
    ref, times = _lines(starts, goals, 5.0)
    result = simulate(spec, ref, times, walled(Obstacles([]), BOUNDS).vertices, config)
    gaps = np.linalg.norm(result.positions[:, None] - result.positions[None], axis=-1)
    gaps[np.arange(12), np.arange(12)] = np.inf
    assert gaps.min() >= 2 * spec.radius + config.safety_margin - 1e-6
    # They did close in on the centre (the check is not trivially met by standing still).
    assert np.linalg.norm(result.positions[:, -1] - [4.0, 3.0], axis=1).max() < 2.0


def test_worker_processes_give_the_same_run() -> None:
    """The controllers spread over two processes drive exactly as in one."""
    starts = np.array([[1.0, 1.0], [7.0, 1.2], [1.0, 4.0], [7.0, 4.2], [4.0, 5.0]])
    goals = np.array([[7.0, 1.0], [1.0, 1.2], [7.0, 4.0], [1.0, 4.2], [4.0, 0.5]])
    spec = load_robot_spec("point")
    ref, times = _lines(starts, goals, 8.0)
    runs = [simulate(spec, ref, times, walled(Obstacles([PILLAR]), BOUNDS).vertices,
                     SimConfig.for_robot(spec, workers=w)) for w in (1, 2)]
    np.testing.assert_array_equal(runs[0].positions, runs[1].positions)
    np.testing.assert_array_equal(runs[0].commands, runs[1].commands)
    assert runs[0].events == runs[1].events
    assert runs[0].arrived.all()
