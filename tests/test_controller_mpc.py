"""MPC closed loop with the kinematic models: tracking, limits, ORCA, obstacles, bad input.

Tolerances: after a 5 s settling phase the robot stays within 5 cm (straight line) and
8 cm (circle of 2 m radius) of the reference point of the same instant.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import pytest

from swarmdiff_controller.kinematics import (
    Twist,
    initial_states,
    make_model,
    planar_velocities,
    wheeltec_steering,
)
from swarmdiff_controller.mpc import MpcConfig, MpcController
from swarmdiff_controller.polytope import ObstacleEdges
from swarmdiff_planner.geometry import Obstacles
from swarmdiff_planner.robots import RobotSpec, load_robot_spec

MODELS = ["wheeltec_r550", "point"]
DT = 0.1


def _track(
    spec: RobotSpec,
    reference: Callable[[np.ndarray], np.ndarray],
    pose: np.ndarray,
    steps: int,
    edges: ObstacleEdges | None = None,
) -> tuple[np.ndarray, np.ndarray, MpcController]:
    """Closed loop; returns executed states (steps + 1, 5), commands (steps, 2), controller."""
    config = MpcConfig.for_robot(spec, dt=DT)
    controller = MpcController(spec, config)
    model = make_model(spec)
    states = [initial_states(pose[None])[0]]
    commands = []
    for k in range(steps):
        window = reference(DT * (k + np.arange(config.horizon + 1)))
        out = controller.step(states[-1][:3], window, None, edges)
        assert not out.diagnostics.braking, out.diagnostics
        commands.append([out.command.v, out.command.w])
        states.append(model.step(states[-1][None], np.array(commands[-1:]), DT)[0])
    return np.array(states), np.array(commands), controller


def _assert_within_limits(spec: RobotSpec, commands: np.ndarray) -> None:
    v, w = commands[:, 0], commands[:, 1]
    tol = 1e-9
    assert np.all(np.abs(v) <= spec.max_speed + tol)
    assert np.all(v >= MpcConfig.for_robot(spec, dt=DT).min_speed - tol)  # reversing limit
    dv = np.diff(np.concatenate([[0.0], v]))
    assert np.all(np.abs(dv) <= spec.max_accel * DT + tol)
    if spec.kind == "ackermann":
        # The steering the firmware derives must be the one planned: no clamping needed.
        steer = wheeltec_steering(v, w, spec.wheelbase, spec.max_steer)
        moving = np.abs(v) > 1e-6
        planned = np.arctan(w * spec.wheelbase / np.where(moving, v, 1.0))
        np.testing.assert_allclose(steer[moving], planned[moving], atol=1e-9)
        assert np.all(np.abs(steer) <= spec.max_steer + tol)
        assert np.all(np.abs(np.diff(steer[moving])) <= spec.max_steer_rate * DT + 1e-6)
    else:
        assert np.all(np.abs(w) <= spec.max_yaw_rate + tol)


@pytest.mark.parametrize("name", MODELS)
def test_tracks_straight_line_within_limits(name: str) -> None:
    spec = load_robot_spec(name)
    speed = 0.5

    def line(t: np.ndarray) -> np.ndarray:
        return np.column_stack([speed * t, np.zeros_like(t)])

    # Start 0.3 m beside the line, at rest.
    states, commands, _ = _track(spec, line, np.array([0.0, 0.3, 0.0]), 150)
    t = DT * np.arange(len(states))
    error = np.linalg.norm(states[:, :2] - line(t), axis=1)
    assert error[50:].max() < 0.05
    _assert_within_limits(spec, commands)


@pytest.mark.parametrize("name", MODELS)
def test_tracks_circle_within_limits(name: str) -> None:
    spec = load_robot_spec(name)
    radius, speed = 2.0, 0.5
    assert radius > spec.min_turn_radius
    rate = speed / radius

    def circle(t: np.ndarray) -> np.ndarray:
        return np.column_stack([radius * np.sin(rate * t), radius * (1.0 - np.cos(rate * t))])

    # Start 0.2 m inside the circle, heading slightly off.
    states, commands, _ = _track(spec, circle, np.array([0.0, 0.2, 0.2]), 250)
    t = DT * np.arange(len(states))
    error = np.linalg.norm(states[:, :2] - circle(t), axis=1)
    assert error[50:].max() < 0.08
    _assert_within_limits(spec, commands)
    # Turning as hard as the circle needs, not harder.
    if spec.kind == "ackermann":
        assert np.abs(states[50:, 4]).max() < spec.max_steer


def test_saturates_at_speed_limit_without_breaking_it() -> None:
    """A reference faster than the robot: full speed, never more."""
    spec = load_robot_spec("wheeltec_r550")

    def fast(t: np.ndarray) -> np.ndarray:
        return np.column_stack([3.0 * spec.max_speed * t, np.zeros_like(t)])

    states, commands, _ = _track(spec, fast, np.zeros(3), 60)
    _assert_within_limits(spec, commands)
    assert commands[-10:, 0].min() > 0.99 * spec.max_speed


# Head-on pairs, exactly symmetric ones included: the tilted buffered Voronoi cells and
# ORCA's side bias make both keep right; a car that still ends nose to nose (it cannot
# turn in place) backs out (MpcConfig.stall_time_robot) and tries again, which takes a
# while.
@pytest.mark.parametrize(
    ("name", "offset", "steps"),
    [
        ("wheeltec_r550", 0.05, 600),
        ("wheeltec_r550", -0.05, 220),
        ("wheeltec_r550", 0.0, 220),
        ("point", 0.05, 220),
        ("point", 0.0, 220),
    ],
)
def test_head_on_pair_passes_without_collision(name: str, offset: float, steps: int) -> None:
    """Two robots facing each other, references through each other: they pass."""
    spec = load_robot_spec(name)
    config = MpcConfig.for_robot(spec, dt=DT)
    model = make_model(spec)
    controllers = [MpcController(spec, config) for _ in range(2)]
    states = initial_states(np.array([[-4.0, offset, 0.0], [4.0, -offset, np.pi]]))
    sign = np.array([1.0, -1.0])
    speed = 0.5
    d_min = np.inf
    for k in range(steps):
        velocities = planar_velocities(states)
        commands = np.zeros((2, 2))
        for i in range(2):
            x_ref = sign[i] * np.minimum(-4.0 + speed * DT * (k + np.arange(13)), 4.0)
            window = np.column_stack([x_ref, np.full_like(x_ref, sign[i] * offset)])
            neighbour = np.concatenate([states[1 - i, :2], velocities[1 - i]])[None]
            out = controllers[i].step(states[i, :3], window, neighbour, None)
            commands[i] = out.command.v, out.command.w
        states = model.step(states, commands, DT)
        d_min = min(d_min, float(np.linalg.norm(states[0, :2] - states[1, :2])))
    # The cells, widened by half the margin in the one-step check, keep 2 r + margin apart.
    margin = config.polytope.robot_radius - spec.radius
    assert d_min >= 2 * spec.radius + margin - 1e-6
    # Both got past each other, to their goal.
    np.testing.assert_allclose(states[:, :2], [[4.0, offset], [-4.0, -offset]], atol=0.1)
    assert sum(c.events["solver_failure"] for c in controllers) == 0


@pytest.mark.parametrize("horizon", [12, 20])
def test_stops_before_obstacle_in_the_reference(horizon: int) -> None:
    """A reference running straight through a wall: the robot stays a radius away, and
    stalled there it backs out (also with a horizon longer than the reverse arc)."""
    spec = load_robot_spec("wheeltec_r550")
    wall = np.array([[3.0, -2.0], [3.5, -2.0], [3.5, 2.0], [3.0, 2.0]])
    obstacles = Obstacles([wall])
    edges = ObstacleEdges.from_vertices(obstacles.vertices)
    config = MpcConfig.for_robot(spec, dt=DT, horizon=horizon)
    controller = MpcController(spec, config)
    model = make_model(spec)
    state = initial_states(np.zeros((1, 3)))
    for k in range(120):
        t = DT * (k + np.arange(config.horizon + 1))
        window = np.column_stack([0.5 * t, np.zeros_like(t)])
        out = controller.step(state[0, :3], window, None, edges)
        state = model.step(state, [[out.command.v, out.command.w]], DT)
        assert obstacles.signed_distance(state[:, :2])[0] >= spec.radius
    assert state[0, 0] > 2.0  # it did drive up to the wall
    assert controller.events["recovery"] >= 1


def _closest_to_wall(wall: np.ndarray, y0: float, steps: int,
                     lane: Callable[[np.ndarray], np.ndarray],
                     neighbour: Callable[[int, np.ndarray], np.ndarray | None] | None = None
                     ) -> tuple[float, float, MpcController]:
    """A point robot from (0, y0) heading +x, closed loop at 0.2 s, tracking x = v_max t,
    y = lane(t) past the polygon `wall`; neighbour(k, state) gives step k's neighbour rows.
    Returns the least distance to the wall [m], the hard bound radius + margin / 2 [m] and
    the controller."""
    spec = load_robot_spec("point")
    obstacles = Obstacles([wall])
    edges = ObstacleEdges.from_vertices(obstacles.vertices)
    config = MpcConfig.for_robot(spec, dt=0.2, horizon=8, safety_margin=0.02)
    controller = MpcController(spec, config)
    model = make_model(spec)
    state = initial_states(np.array([[0.0, y0, 0.0]]))
    least = np.inf
    for k in range(steps):
        t = 0.2 * (k + np.arange(config.horizon + 1))
        window = np.column_stack([spec.max_speed * t, lane(t)])
        others = neighbour(k, state[0]) if neighbour is not None else None
        out = controller.step(state[0, :3], window, others, edges)
        state = model.step(state, [[out.command.v, out.command.w]], 0.2)
        least = min(least, float(obstacles.signed_distance(state[:, :2])[0]))
    margin = config.polytope.robot_radius - spec.radius
    return least, spec.radius + 0.5 * margin, controller


def test_full_speed_at_a_wall_keeps_the_hard_margin() -> None:
    """A point robot sent at full speed into a wall near its corner: the one-step check
    leaves room to brake, so it never comes closer than radius + margin / 2 (without the
    braking distance it braked into the margin: 0.2098 m < 0.21 m)."""
    wall = np.array([[3.0, -2.0], [3.5, -2.0], [3.5, 2.0], [3.0, 2.0]])
    least, bound, controller = _closest_to_wall(wall, 1.8, 60, lambda t: np.full_like(t, 1.8))
    assert least >= bound - 1e-9, least
    assert controller.events["safety_brake"] == 0


def test_braking_while_turning_into_a_wall_keeps_the_hard_margin() -> None:
    """A point robot along a wall at full speed whose reference then dives into the wall,
    squeezed towards it by a neighbour: the one-step check also eases the turn, since
    braking while turning hard towards the wall curls into it (0.2064 m < 0.21 m when
    only the speed was cut)."""
    wall = np.array([[-5.0, -3.0], [20.0, -3.0], [20.0, 0.0], [-5.0, 0.0]])
    speed = load_robot_spec("point").max_speed

    def above(k: int, state: np.ndarray) -> np.ndarray | None:
        return np.array([[state[0] - 0.2, state[1] + 0.5, speed, -0.5]]) if k > 8 else None

    least, bound, _ = _closest_to_wall(wall, 0.3, 40, lambda t: np.where(t < 2.0, 0.3, 2.3 - t),
                                       above)
    assert least >= bound - 1e-9, least


def test_heading_error_does_not_ratchet_a_robot_into_a_wall() -> None:
    """A point robot already inside a wall's band (0.2 m from it: radius + margin / 2 is
    0.21 m), told to drive along the wall, whose measured heading is 0.03 rad off, so that
    it believes it drives parallel while it heads into the wall: the one-step check lets it
    move only out of the band, so it never gets closer (before: 66 mm into the wall's
    radius in 20 steps; in the lab a stuck car crept 25 mm in under pose noise)."""
    spec = load_robot_spec("point")
    wall = Obstacles([np.array([[-5.0, -3.0], [30.0, -3.0], [30.0, 0.0], [-5.0, 0.0]])])
    edges = ObstacleEdges.from_vertices(wall.vertices)
    config = MpcConfig.for_robot(spec, dt=0.2, horizon=8, safety_margin=0.02)
    controller = MpcController(spec, config)
    model = make_model(spec)
    state = initial_states(np.array([[0.0, 0.2, -0.03]]))
    start = float(wall.signed_distance(state[:, :2])[0])
    least = start
    for k in range(20):
        t = 0.2 * (k + np.arange(config.horizon + 1))
        window = np.column_stack([spec.max_speed * t, np.full_like(t, 0.2)])
        measured = state[0, :3] + np.array([0.0, 0.0, 0.03])
        out = controller.step(measured, window, None, edges)
        state = model.step(state, [[out.command.v, out.command.w]], 0.2)
        least = min(least, float(wall.signed_distance(state[:, :2])[0]))
    assert least >= start - 1e-9, least
    assert state[0, 0] > 0.1  # it moves on, out of the band, slowly


@pytest.mark.parametrize("gap", [0.6, 0.8, 1.0])
def test_one_step_check_alone_keeps_two_closing_robots_apart(gap: float) -> None:
    """Two point robots side by side, `gap` apart at the planned 1.6 m/s, whose references
    swap lanes, with ORCA and the cells left out of their QPs: the one-step check alone
    keeps them 2 r + margin apart, since it leaves each room to brake short of its cell
    plane, less what the other's own braking takes it away (checking the step alone,
    they braked too late and came to 0.17-0.36 m)."""
    spec = load_robot_spec("point")
    config = MpcConfig.for_robot(spec, dt=0.2, horizon=8, safety_margin=0.02)
    config = dataclasses.replace(config, cell_neighbours=0,
                                 orca=dataclasses.replace(config.orca, max_neighbours=0))
    controllers = [MpcController(spec, config) for _ in range(2)]
    model = make_model(spec)
    state = initial_states(np.array([[0.0, 0.0, 0.0], [0.0, gap, 0.0]]))
    least = np.inf
    for k in range(40):
        velocity = planar_velocities(state)
        t = 0.2 * (k + np.arange(config.horizon + 1))
        shift = np.clip(0.6 * t, 0.0, gap)
        commands = []
        for i, lane in enumerate([shift, gap - shift]):
            other = np.concatenate([state[1 - i, :2], velocity[1 - i]])[None]
            out = controllers[i].step(state[i, :3], np.column_stack([1.6 * t, lane]), other)
            commands.append([out.command.v, out.command.w])
        state = model.step(state, np.array(commands), 0.2)
        least = min(least, float(np.linalg.norm(state[0, :2] - state[1, :2])))
    assert least >= 2 * spec.radius + 0.02 - 1e-6, least


BAD_INPUTS = [
    (None, np.zeros((13, 2))),
    (np.array([0.0, np.nan, 0.0]), np.zeros((13, 2))),
    (np.array([0.0, 0.0]), np.zeros((13, 2))),
    (np.zeros(3), None),
    (np.zeros(3), np.zeros((0, 2))),
    (np.zeros(3), np.full((13, 2), np.inf)),
    (np.zeros(3), np.zeros((13, 3))),
]


@pytest.mark.parametrize("name", MODELS)
def test_missing_or_nan_input_brakes_and_counts(name: str) -> None:
    spec = load_robot_spec(name)
    controller = MpcController(spec, MpcConfig.for_robot(spec))
    window = np.column_stack([0.5 * DT * np.arange(13), np.zeros(13)])
    assert not controller.step(np.zeros(3), window).diagnostics.braking
    for count, (pose, reference) in enumerate(BAD_INPUTS, start=1):
        out = controller.step(pose, reference)
        assert out.command == Twist(0.0, 0.0)
        assert out.diagnostics.braking and out.diagnostics.status == "invalid_input"
        assert controller.events["invalid_input"] == count
    # Valid input again: back to control.
    assert not controller.step(np.zeros(3), window).diagnostics.braking


def test_solver_failure_brakes_and_counts() -> None:
    spec = load_robot_spec("point")
    config = dataclasses.replace(MpcConfig.for_robot(spec), osqp_max_iter=1)
    controller = MpcController(spec, config)
    window = np.column_stack([0.5 * DT * np.arange(13), np.zeros(13)])
    out = controller.step(np.zeros(3), window)
    assert out.command == Twist(0.0, 0.0) and out.diagnostics.status == "solver_failure"
    assert controller.events["solver_failure"] == 1


def test_short_reference_is_held_and_nan_neighbours_are_dropped() -> None:
    spec = load_robot_spec("point")
    controller = MpcController(spec, MpcConfig.for_robot(spec))
    neighbours = np.array([[1.0, 1.0, 0.0, 0.0], [np.nan, 0.0, 0.0, 0.0]])
    out = controller.step(np.zeros(3), np.array([[0.0, 0.0], [0.05, 0.0]]), neighbours)
    assert not out.diagnostics.braking
    assert out.diagnostics.neighbours == 1
    assert controller.events["invalid_neighbour"] == 1
    assert out.predicted.shape == (controller.config.horizon + 1, 3)


@pytest.mark.parametrize("name", MODELS)
def test_passes_a_parked_neighbour_beside_its_way_on_line(name: str) -> None:
    """A neighbour standing 0.65 m beside a straight reference (2 r + margin is 0.6 m),
    0.4 m on from the robot, with the cell tilted only towards neighbours met (cars'
    default): the robot keeps near the line and its pace. Tilted towards this one too, the
    cell pushed it off by 0.12 (point) and 0.14 m (R550); the plain cell still costs
    0.05-0.06 m while its plane cuts the predicted way."""
    spec = load_robot_spec(name)
    config = dataclasses.replace(MpcConfig.for_robot(spec, dt=DT), tilt_all=False)
    assert MpcConfig.for_robot(spec).tilt_all == (spec.kind != "ackermann")
    controller = MpcController(spec, config)
    model = make_model(spec)
    parked = np.array([[0.4, -0.65, 0.0, 0.0]])
    state = initial_states(np.array([[0.0, 0.0, 0.0]]))[0]
    ys = []
    for k in range(80):
        x_ref = np.minimum(0.5 * DT * (k + np.arange(config.horizon + 1)), 3.0)
        window = np.column_stack([x_ref, np.zeros_like(x_ref)])
        out = controller.step(state[:3], window, parked, None)
        state = model.step(state[None], np.array([[out.command.v, out.command.w]]), DT)[0]
        ys.append(state[1])
    assert np.max(np.abs(ys)) < 0.08
    assert state[0] == pytest.approx(3.0, abs=0.1)
