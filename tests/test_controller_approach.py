"""Final approach of a car to a goal point: geometry, timing, and the MPC parking."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from swarmdiff_controller.approach import (
    ApproachConfig,
    cs_length,
    plan_approach,
    sample_path,
)
from swarmdiff_controller.kinematics import initial_states, make_model
from swarmdiff_controller.mpc import MpcConfig, MpcController
from swarmdiff_planner.robots import load_robot_spec

RADIUS = 0.8
CONFIG = ApproachConfig(radius=RADIUS)


def test_cs_length_closed_forms() -> None:
    goals = np.array([[2.0, 0.0], [RADIUS, RADIUS], [0.0, 2 * RADIUS], [0.0, 0.1], [-1.0, 0.0]])
    lengths = cs_length(goals, RADIUS)
    np.testing.assert_allclose(lengths[:3], [2.0, 0.5 * np.pi * RADIUS, np.pi * RADIUS])
    assert lengths[3] == np.inf  # beside the car: inside its turning circle
    # Straight behind: a turn of more than pi, then a line longer than the radius.
    assert lengths[4] > np.pi * RADIUS + RADIUS
    np.testing.assert_allclose(cs_length(goals * [1, -1], RADIUS), lengths)  # mirror image


def _curvature_ok(points: np.ndarray, direction: np.ndarray, radius: float = RADIUS) -> None:
    """Every turn between pieces of one direction is within the approach radius."""
    d = np.diff(points, axis=0)
    length = np.linalg.norm(d, axis=1)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]) + np.where(direction < 0, np.pi, 0.0))
    same = direction[1:] == direction[:-1]
    turn = np.abs(np.diff(heading))[same]
    step = 0.5 * (length[1:] + length[:-1])[same]
    assert np.all(turn <= step / radius * 1.05 + 1e-6)


@pytest.mark.parametrize(
    ("goal", "first", "cusps"),
    [
        ((1.5, 0.0), 1, 0),
        ((-0.5, 0.0), -1, 0),
        ((0.0, 0.15), None, 1),
        ((1.0, 1.2), 1, 0),
        ((-0.3, 0.05), -1, 0),
    ],
)
def test_plan_reaches_the_goal_with_drivable_pieces(
    goal: tuple, first: int | None, cusps: int
) -> None:
    pose = np.array([1.0, 2.0, 0.7])
    heading = np.array([np.cos(0.7), np.sin(0.7)])
    left = np.array([-heading[1], heading[0]])
    world_goal = pose[:2] + goal[0] * heading + goal[1] * left
    path = plan_approach(pose, world_goal, CONFIG)
    np.testing.assert_allclose(path.points[0], pose[:2])
    assert np.linalg.norm(path.points[-1] - world_goal) <= CONFIG.tolerance + 1e-9
    assert int(np.sum(np.diff(path.direction) != 0)) == cusps
    if first is not None:
        assert path.first_direction == first
    _curvature_ok(path.points, path.direction)


def test_current_motion_is_kept_when_it_costs_less_than_a_cusp() -> None:
    """A goal just beside the car: forwards-then-back and back-then-forwards cost about
    the same, so the robot's current motion decides."""
    pose, goal = np.zeros(3), np.array([0.0, 0.15])
    assert plan_approach(pose, goal, CONFIG, moving=1.0).first_direction == 1.0
    assert plan_approach(pose, goal, CONFIG, moving=-1.0).first_direction == -1.0


def test_sampled_path_keeps_speed_and_acceleration_and_stops_at_cusps() -> None:
    dt = 0.1
    path = plan_approach(np.zeros(3), np.array([0.0, 0.15]), CONFIG)
    positions, directions = sample_path(path, CONFIG, dt)
    np.testing.assert_allclose(positions[-1], path.points[-1])
    speed = np.linalg.norm(np.diff(positions, axis=0), axis=1) / dt
    cap = np.where(directions > 0, CONFIG.speed, CONFIG.reverse_speed)
    assert np.all(speed <= cap + 1e-9)
    assert np.all(np.diff(np.concatenate([[0.0], speed])) <= CONFIG.accel * dt + 1e-9)
    cusp = int(np.flatnonzero(np.diff(directions) != 0)[0])
    assert speed[cusp] < 0.1  # slowed into the cusp
    assert set(np.unique(directions)) == {-1.0, 1.0}


def _park(
    goal: tuple[float, float], approach: bool, steps: int = 150,
    parked: tuple[tuple[float, float], ...] = (),
) -> tuple[float | None, float, int]:
    """An R550 at the origin heading +x, its reference standing at `goal` (metres, robot
    frame), cars standing at `parked`; closed loop on the kinematic model. Returns when it
    first came within the 0.1 m arrival tolerance [s] (None: never), its final distance
    [m] and its recoveries (MpcConfig.stall_time)."""
    spec = load_robot_spec("wheeltec_r550")
    config = MpcConfig.for_robot(spec, dt=0.1)
    if not approach:
        config = dataclasses.replace(config, approach=None)
    controller = MpcController(spec, config)
    model = make_model(spec)
    state = initial_states(np.zeros((1, 3)))
    window = np.tile(goal, (config.horizon + 1, 1))
    neighbours = np.array([[x, y, 0.0, 0.0] for x, y in parked]).reshape(-1, 4)
    arrived = None
    for k in range(steps):
        out = controller.step(state[0, :3], window, neighbours)
        assert not out.diagnostics.braking
        assert abs(out.command.v) <= spec.max_speed + 1e-9
        state = model.step(state, [[out.command.v, out.command.w]], 0.1)
        distance = float(np.linalg.norm(state[0, :2] - goal))
        assert distance < 1.2  # no excursion
        if len(parked):
            gap = np.linalg.norm(neighbours[:, :2] - state[0, :2], axis=1).min()
            assert gap >= 2 * spec.radius + 0.5 * (config.polytope.robot_radius - spec.radius)
        if arrived is None and distance <= 0.1:
            arrived = 0.1 * (k + 1)
    return arrived, distance, controller.events["recovery"]


@pytest.mark.parametrize("goal", [(0.0, 0.15), (0.1, -0.25), (0.4, 0.3), (0.0, 0.3)])
def test_car_parks_on_a_goal_it_cannot_reach_forwards(goal: tuple[float, float]) -> None:
    """Goals inside the car's turning circles: the approach path brings it within the
    0.1 m arrival tolerance in under 5 s and it stays there, where the plain tracking MPC
    stalls beside the goal until its stall recovery backs it out (measured 4.7-6.7 s)."""
    arrived, final, recoveries = _park(goal, approach=True)
    assert arrived is not None and arrived < 5.0
    assert final <= 0.1
    assert recoveries == 0
    assert _park(goal, approach=False)[2] >= 1


# scatter_10, seed 14 (batch simulator, 2026-12-25): a car 8 cm behind and 11 cm right of
# its goal point in the goal rows, a parked car 0.61 m behind it, another 0.8 m ahead on
# the left; the path with one arc that reverses 0.26 m first does not fit.
SQUEEZED_GOAL = (0.082, 0.11)
SQUEEZED_PARKED = ((-0.61, -0.13), (0.71, 0.37), (-0.22, 0.81))


def test_approach_among_parked_cars_takes_a_path_that_fits() -> None:
    spec = load_robot_spec("wheeltec_r550")
    config = MpcConfig.for_robot(spec, dt=0.1)
    others = np.array(SQUEEZED_PARKED)
    keep = spec.radius + config.polytope.robot_radius

    def free(points: np.ndarray) -> bool:
        return bool(np.all(np.linalg.norm(points[:, None] - others[None], axis=2) >= keep))

    goal = np.array(SQUEEZED_GOAL)
    plain = plan_approach(np.zeros(3), goal, config.approach)
    assert not free(plain.points)
    path = plan_approach(np.zeros(3), goal, config.approach, free=free)
    assert free(path.points)
    assert np.linalg.norm(path.points[-1] - goal) <= config.approach.tolerance + 1e-9
    _curvature_ok(path.points, path.direction, config.approach.radius)
    # Free space ahead: the first move stays straight (the plain choice).
    np.testing.assert_allclose(plan_approach(np.zeros(3), goal, config.approach,
                                             free=lambda p: True).points, plain.points)


def test_car_parks_between_parked_cars() -> None:
    """It comes within the arrival tolerance in shuffles (a straight-first path: never,
    4 stall recoveries in 30 s)."""
    arrived, final, _ = _park(SQUEEZED_GOAL, approach=True, steps=200, parked=SQUEEZED_PARKED)
    assert arrived is not None and arrived < 15.0
    assert final <= 0.1

