"""Car landings: an arc at the turning radius and a straight into the goal point."""

import numpy as np
import pytest

from swarmdiff_planner.landing import arc_landings, turn_and_straight

RADIUS = 0.8


def cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def turning_radii(path: np.ndarray) -> np.ndarray:
    """Radius [m] of the circle through each three consecutive points (inf when straight)."""
    a, b, c = path[:-2], path[1:-1], path[2:]
    area = np.abs(cross(b - a, c - a))
    sides = (np.linalg.norm(b - a, axis=1) * np.linalg.norm(c - b, axis=1)
             * np.linalg.norm(c - a, axis=1))
    return np.where(area > 1e-12, sides / (2 * np.maximum(area, 1e-12)), np.inf)


@pytest.mark.parametrize("goal", [(1.5, 0.6), (1.2, -0.9), (0.3, 2.0), (3.0, 0.05)])
def test_turn_and_straight_is_a_car_path_to_the_goal(goal):
    pose = np.array([1.0, 2.0, 0.3])
    rot = np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])
    goal = pose[:2] + rot @ np.asarray(goal)
    path = turn_and_straight(pose, goal, RADIUS)
    np.testing.assert_allclose(path[0], pose[:2], atol=1e-12)
    np.testing.assert_allclose(path[-1], goal, atol=1e-12)
    first = path[1] - path[0]
    assert abs(np.arctan2(first[1], first[0]) - pose[2]) < 0.02  # tangent to the heading
    assert turning_radii(path).min() >= RADIUS * 0.99
    # It ends straight: the last leg's points lie on the line into the goal.
    tail = path[-5:] - goal
    assert np.abs(cross(tail[0], tail[1:])).max() < 1e-9


def test_a_goal_beside_the_car_is_out_of_reach():
    """Inside the left circle, and behind the right one's half turn."""
    assert turn_and_straight(np.zeros(3), np.array([0.0, 0.3]), RADIUS) is None


def test_the_shorter_side_is_taken():
    path = turn_and_straight(np.zeros(3), np.array([2.0, -1.0]), RADIUS)
    assert np.all(path[1:20, 1] < 0)  # turns right, towards the goal


def lane_into_slot(n_steps=60, dt=0.1, speed=0.8, jog=0.4):
    """One car along y = 0 at 0.8 m/s whose last 0.6 m jog `jog` m sideways (a goal row
    beside the lane: too sharp for a car)."""
    x = np.minimum(np.arange(n_steps) * dt * speed, 4.0)
    y = jog * np.clip((x - 3.4) / 0.6, 0.0, 1.0) ** 2
    return np.stack([x, y], axis=1)[None], np.arange(n_steps) * dt


def free(points):
    return np.full(len(points), np.inf)


def test_landing_replaces_a_sideways_jog():
    ref, times = lane_into_slot()
    out, out_times = arc_landings(ref, times, RADIUS, 0.8, free, 0.3, 0.6, 2.0)
    np.testing.assert_allclose(out[0, -1], ref[0, -1])
    assert out_times[0] == times[0] and np.all(np.diff(out_times) > 0)
    moving = np.linalg.norm(np.diff(out[0], axis=0), axis=1) > 1e-9
    path = out[0, : np.flatnonzero(moving)[-1] + 2]
    assert turning_radii(path).min() >= RADIUS * 0.95
    assert turning_radii(ref[0]).min() < 0.7 * RADIUS  # what the car could not follow
    # Up to the splice the reference is the same.
    same = np.all(np.isclose(out[0, : len(times)], ref[0]), axis=1)
    assert same[:20].all() and not same.all()


def test_landing_keeps_off_walls_and_parked_robots():
    ref, times = lane_into_slot()
    # A post just inside the jog, clear of the reference: every landing cuts it.
    def post(points):
        x, y = points[:, 0], points[:, 1]
        return np.where((np.abs(x - 3.6) < 0.05) & (y > 0.08) & (y < 0.38), 0.0, 1.0)

    assert np.all(post(ref[0]) > 0.5)
    out, _ = arc_landings(ref, times, RADIUS, 0.8, post, 0.5, 0.6, 2.0)
    np.testing.assert_array_equal(out[:, : len(times)], ref)
    # A second robot parked early on the landing's way; none if it parks after.
    landing, _ = arc_landings(ref, times, RADIUS, 0.8, free, 0.3, 0.6, 2.0)
    crossing = landing[0, np.argmax(np.abs(landing[0, :len(times), 1] - ref[0, :, 1]))]
    for parks_at, stays in ((0.5, True), (100.0, False)):
        other = np.repeat(crossing[None, None], len(times), axis=1)
        other[0, times < parks_at] += [0.0, -5.0]
        both = np.concatenate([ref, other])
        out, _ = arc_landings(both, times, RADIUS, 0.8, free, 0.3, 0.6, 2.0)
        assert np.array_equal(out[0, : len(times)], ref[0]) == stays


def test_lab_cars_park_on_their_goal_points():
    """maze_10 (seeds 0-2) in the batch simulator, R550 model: at least 26 of the 30 cars
    end within the 0.1 m arrival tolerance of their goal points, none collides (the closed
    loop is chaotic, so one seed says little: 27 when this was written, over seeds 0-15 of maze_10
    and scatter_10 286 of 320; 7 of 10 on seed 0 before landings and braking, over seeds
    0-5 of both scenes 93 of 120)."""
    from swarmdiff_planner.paths import SCENARIOS_DIR
    from swarmdiff_planner.pipeline import plan_scenario
    from swarmdiff_planner.scenario import load_scenario

    parked = 0
    for seed in range(3):
        run = plan_scenario(load_scenario(SCENARIOS_DIR / "maze_10.yaml"), "swarmprm", seed=seed)
        off = np.linalg.norm(run.executed[:, -1] - run.references.positions[:, -1], axis=1)
        parked += int((off <= 0.1).sum())
        assert run.metrics["robot_robot_collisions"] == 0, seed
        assert run.metrics["robot_obstacle_collisions"] == 0, seed
    assert parked >= 26, parked
