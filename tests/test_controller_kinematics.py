"""Kinematic models: Wheeltec Twist conversion, rate limits, exact arcs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarmdiff_controller.kinematics import (
    BicycleModel,
    UnicycleModel,
    initial_states,
    make_model,
    planar_velocities,
    wheeltec_steering,
)
from swarmdiff_planner.robots import load_robot_spec

R550 = load_robot_spec("wheeltec_r550")
POINT = load_robot_spec("point")


def test_wheeltec_steering_follows_turning_radius() -> None:
    L, max_steer = R550.wheelbase, R550.max_steer
    # R = v / w = 2 m -> steer = atan(L / 2), within the limit.
    assert wheeltec_steering(0.5, 0.25, L, max_steer) == pytest.approx(math.atan(L / 2.0))
    # Reversing with the same w turns the wheels the other way (R < 0).
    assert wheeltec_steering(-0.5, 0.25, L, max_steer) == pytest.approx(-math.atan(L / 2.0))


def test_wheeltec_steering_clamps_to_min_turning_radius() -> None:
    L, max_steer = R550.wheelbase, R550.max_steer
    r_min = R550.min_turn_radius
    # Asking for R = r_min / 4 gives the minimum radius, on either side.
    v = 0.4
    steer = wheeltec_steering(v, np.array([4.0, -4.0]) * v / r_min, L, max_steer)
    np.testing.assert_allclose(steer, [max_steer, -max_steer])
    assert L / math.tan(steer[0]) == pytest.approx(r_min)


def test_wheeltec_cannot_turn_in_place() -> None:
    L, max_steer = R550.wheelbase, R550.max_steer
    assert wheeltec_steering(0.0, 1.0, L, max_steer) == 0.0
    model = BicycleModel(R550)
    state = initial_states([[1.0, 2.0, 0.3]])
    for _ in range(20):
        state = model.step(state, [[0.0, 1.5]], 0.1)
    np.testing.assert_allclose(state[0, :3], [1.0, 2.0, 0.3])


def test_bicycle_rate_limits_and_bounds() -> None:
    model = BicycleModel(R550)
    dt = 0.1
    states = initial_states(np.zeros((3, 3)))
    # Beyond full speed with R = v / w far below the minimum radius, from rest.
    commands = np.array([[5.0, 50.0], [-5.0, 50.0], [0.3, -5.0]])
    new = model.step(states, commands, dt)
    np.testing.assert_allclose(np.abs(new[:, 3]), R550.max_accel * dt)
    assert np.all(np.abs(new[:, 4]) <= R550.max_steer_rate * dt + 1e-12)
    for _ in range(50):
        new = model.step(new, commands, dt)
    assert np.all(np.abs(new[:, 3]) <= R550.max_speed + 1e-12)
    assert np.all(np.abs(new[:, 4]) <= R550.max_steer + 1e-12)
    np.testing.assert_allclose(np.abs(new[:, 4]), R550.max_steer)


def test_bicycle_drives_exact_circle() -> None:
    """Constant speed and steering: a circle of radius L / tan(steer), closed after 2 pi R / v."""
    model = BicycleModel(R550)
    radius = 1.5
    v = 0.5
    w = v / radius
    state = np.array([[0.0, 0.0, 0.0, v, math.atan(R550.wheelbase / radius)]])
    dt = 0.1
    steps = round(2 * math.pi * radius / v / dt)
    centre = np.array([0.0, radius])
    for _ in range(steps):
        state = model.step(state, [[v, w]], dt)
        assert np.linalg.norm(state[0, :2] - centre) == pytest.approx(radius, abs=1e-9)
    assert np.linalg.norm(state[0, :2]) < v * dt


def test_unicycle_turns_in_place_within_limits() -> None:
    model = UnicycleModel(POINT)
    state = initial_states([[0.0, 0.0, 0.0]])
    state = model.step(state, [[0.0, 10.0]], 0.1)
    assert state[0, 2] == pytest.approx(POINT.max_yaw_rate * 0.1)
    np.testing.assert_allclose(state[0, :2], 0.0)
    state = model.step(state, [[10.0, 0.0]], 0.1)
    assert state[0, 3] == pytest.approx(POINT.max_accel * 0.1)


def test_make_model_and_velocities() -> None:
    assert isinstance(make_model(R550), BicycleModel)
    assert isinstance(make_model(POINT), UnicycleModel)
    with pytest.raises(ValueError):
        BicycleModel(POINT)
    states = np.array([[0.0, 0.0, math.pi / 2, 0.7, 0.0]])
    np.testing.assert_allclose(planar_velocities(states), [[0.0, 0.7]], atol=1e-12)


def test_dead_reckoning_follows_the_twist_arc() -> None:
    """A pose moved on by its age along the Twist in force: straight, and on a turn the
    exact arc's end (0.05 s at 1 m/s, 2 rad/s)."""
    from swarmdiff_controller.kinematics import dead_reckoned

    np.testing.assert_allclose(dead_reckoned(np.array([1.0, 2.0, 0.0]), 1.0, 0.0, 0.1),
                               [1.1, 2.0, 0.0])
    v, w, dt = 1.0, 2.0, 0.05
    radius = v / w
    exact = [radius * np.sin(w * dt), radius * (1 - np.cos(w * dt)), w * dt]
    np.testing.assert_allclose(dead_reckoned(np.zeros(3), v, w, dt), exact, atol=1e-12)
    np.testing.assert_array_equal(dead_reckoned(np.array([3.0, 4.0, 1.0]), 0.0, 0.0, 0.2),
                                  [3.0, 4.0, 1.0])
