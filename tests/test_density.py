"""Density control keeps the swarm distributed as the GMM trajectory and lands on goals."""

import dataclasses

import numpy as np
import pytest

from swarmdiff_planner.density import DensityConfig, density_control, kept_clear, split_counts
from swarmdiff_planner.gaussian import state_to_cov
from swarmdiff_planner.geometry import Obstacles
from swarmdiff_planner.gmm_trajectory import HORIZON, GmmTrajectory
from swarmdiff_planner.paths import SCENARIOS_DIR
from swarmdiff_planner.pipeline import plan_scenario
from swarmdiff_planner.scenario import load_scenario

S = np.linspace(0.0, 1.0, HORIZON)


def straight(a, b, sigma_a, sigma_b, rho=0.0) -> np.ndarray:
    st = np.zeros((HORIZON, 5))
    st[:, :2] = np.asarray(a) + (np.asarray(b) - np.asarray(a)) * S[:, None]
    st[:, 2] = sigma_a[0] + (sigma_b[0] - sigma_a[0]) * S
    st[:, 3] = sigma_a[1] + (sigma_b[1] - sigma_a[1]) * S
    st[:, 4] = rho * S
    return st


@pytest.fixture
def case():
    rng = np.random.default_rng(4)
    traj = GmmTrajectory(
        states=np.stack([
            straight([10, 20], [90, 10], (3, 3), (2, 1.5), 0.5),
            straight([10, 20], [90, 40], (3, 3), (1.5, 2.5)),
            straight([10, 60], [90, 40], (2, 4), (1.5, 2.5), -0.4),
        ]),
        weights=np.array([0.3, 0.2, 0.5]),
        start_index=np.array([0, 0, 1]),
        goal_index=np.array([0, 1, 1]),
        times=np.linspace(0.0, 100.0, HORIZON),
    )
    starts = np.concatenate([
        rng.multivariate_normal([10, 20], 9 * np.eye(2), 250),
        rng.multivariate_normal([10, 60], np.diag([4.0, 16.0]), 250),
    ])
    goals = np.concatenate([
        rng.multivariate_normal([90, 10], np.diag([4.0, 2.25]), 150),
        rng.multivariate_normal([90, 40], np.diag([2.25, 6.25]), 350),
    ])
    return traj, starts, goals


def test_split_counts_largest_remainder():
    np.testing.assert_array_equal(split_counts(np.array([0.3, 0.2, 0.5]), 7), [2, 1, 4])
    assert split_counts(np.array([1 / 3] * 3), 100).sum() == 100


def test_weights_and_moments_reproduced(case):
    traj, starts, goals = case
    ref = density_control(traj, starts, goals, DensityConfig(max_speed=5.0))
    np.testing.assert_array_equal(np.bincount(ref.trajectory), [150, 100, 250])
    means, covs = state_to_cov(traj.states)
    for p in range(3):
        mine = ref.positions[ref.trajectory == p]
        for k in (40, 100, 160):  # before the landing blend
            x0, xk = mine[:, 0], mine[:, k]
            # After take-off the group's own mean and covariance are the Gaussian's, exactly.
            np.testing.assert_allclose(xk.mean(0), means[p, k], atol=1e-9)
            np.testing.assert_allclose(np.cov(xk.T, bias=True), covs[p, k], atol=1e-3)
            assert not np.allclose(x0.mean(0), means[p, k])


def test_lands_on_distinct_goals_within_speed(case):
    traj, starts, goals = case
    cfg = DensityConfig(max_speed=1.5)
    ref = density_control(traj, starts, goals, cfg)
    assert sorted(ref.goal_index.tolist()) == list(range(len(goals)))
    np.testing.assert_allclose(ref.positions[:, -1], goals[ref.goal_index], atol=1e-9)
    np.testing.assert_allclose(ref.positions[:, 0], starts)
    speed = np.linalg.norm(np.diff(ref.positions, axis=1), axis=-1) / np.diff(ref.times)
    assert speed.max() <= cfg.max_speed * cfg.speed_margin + 1e-9
    assert np.all(np.diff(ref.times) > 0)


def braking_excess(ref, accel: float) -> float:
    """Largest ratio of a reference hop's speed to the braking envelope sqrt(2 a R) at
    the remaining distance R from the hop's start to the robot's end, less 1 (over the
    hops more than 0.3 m from the end: within a sample's length the output's constant
    speed per sample is all there is)."""
    hop = np.linalg.norm(np.diff(ref.positions, axis=1), axis=-1)
    remaining = np.cumsum(hop[:, ::-1], axis=1)[:, ::-1]
    speed = hop / np.diff(ref.times)
    ratio = speed / np.maximum(np.sqrt(2 * accel * remaining), 1e-12)
    return float(np.max(ratio[remaining > 0.3]) - 1)


@pytest.mark.parametrize("spacing", [0.0, 0.6])
def test_robots_brake_into_their_goals(case, spacing):
    """A reference that stops dead from the planned speed is one no robot can follow;
    with max_accel each brakes into its goal point within accel_margin * max_accel, and
    nothing else changes but the time it takes."""
    traj, starts, goals = merging_files() if spacing else case
    plain = DensityConfig(max_speed=2.0, spacing=spacing)
    cfg = DensityConfig(max_speed=2.0, spacing=spacing, max_accel=1.0)
    before, ref = density_control(traj, starts, goals, plain), density_control(
        traj, starts, goals, cfg)
    assert braking_excess(before, cfg.max_accel * cfg.accel_margin) > 0.3
    assert braking_excess(ref, cfg.max_accel * cfg.accel_margin) < 0.02
    np.testing.assert_array_equal(ref.goal_index, before.goal_index)
    np.testing.assert_allclose(ref.positions[:, -1], before.positions[:, -1], atol=1e-9)
    # Braking from 1.6 m/s at 0.5 m/s^2 takes 1.6 s longer than stopping dead.
    assert 0.0 < ref.times[-1] - before.times[-1] < 1.6 + 2 * np.diff(before.times).max()


def test_rejects_goal_count_mismatch(case):
    traj, starts, goals = case
    with pytest.raises(ValueError, match="one goal per robot"):
        density_control(traj, starts, goals[:10])


def leg(a, b, sigma_a: float, sigma_b: float, n: int) -> np.ndarray:
    """(n, 5) states from a to b, round, sigma from sigma_a to sigma_b."""
    s = np.linspace(0.0, 1.0, n)[:, None]
    out = np.zeros((n, 5))
    out[:, :2] = np.asarray(a) + (np.asarray(b) - np.asarray(a)) * s
    out[:, 2:4] = sigma_a + (sigma_b - sigma_a) * s
    return out


def passage(start, end, sigma_end: float) -> np.ndarray:
    """A Gaussian trajectory narrowing from sigma 3 m to 0.1 m at (50, 40), through a 35 m
    passage to (85, 40), then widening to sigma_end at `end`."""
    return np.concatenate([leg(start, [50, 40], 3.0, 0.1, 80),
                           leg([50, 40], [85, 40], 0.1, 0.1, 100),
                           leg([85, 40], end, 0.1, sigma_end, HORIZON - 180)])


def merging_files():
    """Two swarms of 60 whose Gaussians narrow to sigma 0.1 m, meet at (50, 40) and share
    a 35 m passage before widening into one goal area."""
    rng = np.random.default_rng(7)
    traj = GmmTrajectory(states=np.stack([passage([10, 20], [95, 40], 3.0),
                                          passage([10, 60], [95, 40], 3.0)]),
                         weights=np.array([0.5, 0.5]), start_index=np.array([0, 1]),
                         goal_index=np.array([0, 0]), times=np.linspace(0.0, 120.0, HORIZON))
    starts = np.concatenate([rng.multivariate_normal(c, 4 * np.eye(2), 60)
                             for c in ([10, 20], [10, 60])])
    goals = rng.multivariate_normal([95, 40], 9 * np.eye(2), 120)
    return traj, starts, goals


def test_crowded_passage_is_run_in_file():
    traj, starts, goals = merging_files()
    cfg = DensityConfig(max_speed=2.0, spacing=0.6)
    ref = density_control(traj, starts, goals, cfg)
    np.testing.assert_allclose(ref.positions[:, 0], starts)
    assert sorted(ref.goal_index.tolist()) == list(range(len(goals)))
    np.testing.assert_allclose(ref.positions[:, -1], goals[ref.goal_index], atol=1e-9)
    speed = np.linalg.norm(np.diff(ref.positions, axis=1), axis=-1) / np.diff(ref.times)
    assert speed.max() <= cfg.max_speed * cfg.speed_margin + 1e-6
    # In the shared passage every robot is on the mean path, `spacing` behind the one ahead.
    inside = (ref.positions[..., 0] > 51) & (ref.positions[..., 0] < 84)
    assert np.abs(ref.positions[..., 1][inside] - 40).max() < 1e-6
    for k in range(ref.positions.shape[1]):
        x = np.sort(ref.positions[inside[:, k], k, 0])
        assert np.all(np.diff(x) >= cfg.spacing - 1e-6), k
    # All 120 robots went through: queued, not squeezed.
    assert inside.any(axis=1).all()
    # Without spacing the same plan squeezes them together.
    squeezed = density_control(traj, starts, goals, DensityConfig(max_speed=2.0))
    mid = squeezed.positions[:, 130]
    assert np.min(np.linalg.norm(mid[:, None] - mid[None], axis=-1)[np.triu_indices(120, 1)]) < 0.1


def file_into_goals(exit_x: float, end_x: float, sigma_end: float, columns: list[float]
                    ) -> tuple[GmmTrajectory, np.ndarray]:
    """One trajectory in file (sigma 0.1 m) from (10, 40) to (exit_x, 40), then widening to
    sigma_end on to (end_x, 40) (60 s in all), and 40 goal points in four columns at x =
    `columns`, y 34-46 m."""
    states = np.concatenate([leg([10, 40], [exit_x, 40], 0.1, 0.1, 200),
                             leg([exit_x, 40], [end_x, 40], 0.1, sigma_end, HORIZON - 200)])
    traj = GmmTrajectory(states=states[None], weights=np.ones(1),
                         start_index=np.zeros(1, int), goal_index=np.zeros(1, int),
                         times=np.linspace(0.0, 60.0, HORIZON))
    goals = np.column_stack([np.repeat(columns, 10), np.tile(np.linspace(34.0, 46.0, 10), 4)])
    return traj, goals


def test_file_queues_at_its_spacing_when_its_leader_starts_ahead():
    """Robot 0, the one whose reference stood for the file's path, starts 10 m ahead of
    its Gaussian's mean and backs up into it during take-off: that way in once made the
    path double back on itself, and every two robots of the file 19 s apart."""
    n = 40
    starts = np.column_stack([np.linspace(20.0, 0.0, n), np.full(n, 40.0)])
    traj, goals = file_into_goals(80.0, 95.0, 3.0, [93.0, 95.0, 97.0, 99.0])
    cfg = DensityConfig(max_speed=2.0, spacing=0.6)
    ref = density_control(traj, starts, goals, cfg)
    speed = cfg.max_speed * cfg.speed_margin
    # 95 m at the planned speed, then one spacing per robot behind the first.
    assert ref.times[-1] < 1.2 * (95.0 / speed + n * cfg.spacing / speed)


def test_point_robots_leave_a_file_for_their_goal_points_without_a_loop():
    """A file runs to (70, 40); the Gaussian then widens as its mean goes on to (90, 40),
    and the goal points lie 2-8 m past the exit, in the open. Each robot's way from where
    it leaves the file's line to its point is at most 1.5 m longer than the straight line,
    under 1 m on average (offset as its point from the mean's end, parallel to the mean
    path, robots went back towards the exit and came forward again: 3.6 m more on
    average, 5.8 at worst)."""
    n = 40
    starts = np.column_stack([np.linspace(0.0, 20.0, n), 40.0 + np.linspace(-3.0, 3.0, n)])
    traj, goals = file_into_goals(70.0, 90.0, 4.0, [72.0, 74.0, 76.0, 78.0])
    p = density_control(traj, starts, goals, DensityConfig(max_speed=2.0, spacing=0.6)).positions
    seg = np.linalg.norm(np.diff(p, axis=1), axis=-1)
    off = (np.abs(p[..., 1] - 40.0) > 1e-6) & (p[..., 0] > 60.0)
    leave = off.argmax(axis=1) - 1                     # the last state on the file's line
    assert off.any(axis=1).all() and (leave > 0).all()
    way = np.array([seg[i, leave[i]:].sum() for i in range(n)])
    excess = way - np.linalg.norm(p[:, -1] - p[np.arange(n), leave], axis=1)
    assert excess.max() < 1.5 and excess.mean() < 1.0, (excess.max(), excess.mean())


def test_files_into_one_goal_area_take_turns():
    """Two files 20 m apart, never closer than their spacing, end in one goal area: on
    their own both would pour in at once (robots leaving their files 0 s apart); bound
    for one area they take turns there, one robot per spacing's time, as from one file."""
    from swarmdiff_planner.density import file_delays

    k = np.arange(50)
    lanes = [np.column_stack([10.0 + k, np.full(50, y)]) for y in (30.0, 50.0)]
    ref = np.repeat(np.stack(lanes), 10, axis=0)  # robots 0-9 on file 0, 10-19 on file 1
    traj = np.repeat([0, 1], 10)
    clocks = np.tile(k / 1.6, (2, 1))  # 1 m per state at 1.6 m/s
    crowded = np.ones((2, 50), dtype=bool)
    apart, _ = file_delays(ref, clocks, traj, crowded, spacing=0.6)
    assert np.array_equal(np.sort(apart[:10]), np.sort(apart[10:]))
    turns, _ = file_delays(ref, clocks, traj, crowded, spacing=0.6, area=np.array([0, 0]))
    assert np.diff(np.sort(turns)).min() >= 0.99 * 0.6 / 1.6


def test_first_free_skips_every_open_interval():
    from swarmdiff_planner.density import _first_free

    assert _first_free(np.array([[1.0, 2.0]])) == 0.0
    assert _first_free(np.array([[-1.0, 1.0], [0.5, 2.0], [2.0, 3.0]])) == 2.0  # 2 is open
    assert _first_free(np.array([[-1.0, 1.0], [0.5, 2.5], [2.0, 3.0]])) == 3.0


def test_goal_area_fills_from_the_far_side():
    """Out of the file, each robot takes the farthest free goal point: the later a robot
    leaves the passage, the nearer to the passage its goal (no one drives through the
    robots already standing)."""
    traj, starts, goals = merging_files()
    ref = density_control(traj, starts, goals, DensityConfig(max_speed=2.0, spacing=0.6))
    # The file's exit: where the robots leave the mean path (y = 40) for their goals.
    on_path = np.abs(ref.positions[..., 1] - 40.0) < 1e-9
    out_at = on_path.shape[1] - 1 - np.argmax(on_path[:, ::-1], axis=1)  # leaves it
    exit_x = np.where(on_path, ref.positions[..., 0], -np.inf).max()
    assert exit_x > 85.0
    depth = np.linalg.norm(ref.positions[:, -1] - [exit_x, 40.0], axis=1)
    order = np.argsort(out_at, kind="stable")
    # Up to the exit's sampling (one output step at the planned speed, 0.3 m).
    assert np.all(np.diff(depth[order]) <= 0.3)
    assert depth[order[0]] - depth[order[-1]] > 5.0


def passes_of_standing_robots(ref, clearance: float) -> tuple[int, int]:
    """Robots whose reference comes within `clearance` of a start point before that
    point's robot has moved, and of a goal point after that point's robot has parked."""
    pos = ref.positions
    start, goal = pos[:, 0], pos[:, -1]
    leaves = np.argmin(np.linalg.norm(pos - start[:, None], axis=-1) < 1e-9, axis=1)
    at_goal = np.linalg.norm(pos - goal[:, None], axis=-1) < 1e-9
    parked = at_goal.shape[1] - np.argmin(at_goal[:, ::-1], axis=1)  # first step it stays
    counts = [0, 0]
    for j in range(len(pos)):
        for c, (point, steps) in enumerate([(start[j], slice(0, leaves[j])),
                                            (goal[j], slice(parked[j], None))]):
            near = np.linalg.norm(pos[:, steps] - point, axis=-1) < clearance
            near[j] = False
            counts[c] += int(near.any(axis=1).sum())
    return counts[0], counts[1]


def test_robots_pass_goal_points_before_their_robots_park():
    """One passage leads to two goal areas, the far one behind the near one: robots bound
    for the far area cross the near one, so the near area's robots wait for them."""
    traj = GmmTrajectory(states=np.stack([passage([10, 20], [90, 40], 1.5),
                                          passage([10, 60], [97, 40], 1.5)]),
                         weights=np.array([0.5, 0.5]), start_index=np.array([0, 1]),
                         goal_index=np.array([0, 1]), times=np.linspace(0.0, 120.0, HORIZON))
    rng = np.random.default_rng(3)
    starts = np.concatenate([rng.multivariate_normal(c, 4 * np.eye(2), 36)
                             for c in ([10, 20], [10, 60])])
    grid = np.stack(np.meshgrid(np.arange(6) * 0.8, np.arange(6) * 0.8), -1).reshape(-1, 2)
    goals = np.concatenate([grid + [88.0, 38.0], grid + [95.0, 38.0]])
    cfg = DensityConfig(max_speed=2.0, spacing=0.6, clearance=0.44)
    ref = density_control(traj, starts, goals, cfg)
    np.testing.assert_allclose(ref.positions[:, -1], goals[ref.goal_index], atol=1e-9)
    # (1 here: two robots that each pass the other's goal point, a cycle no order breaks)
    assert passes_of_standing_robots(ref, cfg.clearance)[1] <= 2
    # Scheduled for the passage alone, far-bound robots drive through parked ones.
    unordered = density_control(traj, starts, goals, DensityConfig(max_speed=2.0, spacing=0.6))
    assert passes_of_standing_robots(unordered, cfg.clearance)[1] > 50


@pytest.mark.parametrize("name", ["maze_10", "scatter_10"])
def test_lab_robots_leave_their_starts_before_others_pass_them(name: str):
    """maze_10: ten R550s in two rows in a corridor too narrow to pass a standing robot,
    goal points in two rows along another; scatter_10: the same rows, a wall, a goal room
    of three rows. The rows leave from the front and the goal rows fill from the far end
    across the goal components, so (nearly) no reference passes a robot standing on its
    start or goal point. Start passes at seeds 0 / 1 / 2: maze 0 / 1 / 0, scatter
    0 / 1 / 0 (before goal points went by the order of leaving in joined areas: 0 / 1 / 1
    and 1 / 1 / 0; at the commit before the start order maze counted 5 / 12 / 17); no goal
    pass either way."""
    from swarmdiff_planner.paths import SCENARIOS_DIR
    from swarmdiff_planner.pipeline import plan_scenario
    from swarmdiff_planner.scenario import load_scenario

    scenario = load_scenario(SCENARIOS_DIR / f"{name}.yaml")
    counts = [passes_of_standing_robots(plan_scenario(scenario, "swarmprm", seed=seed,
                                                      sim=False).references,
                                        2 * (scenario.radius + 0.05)) for seed in range(3)]
    assert sum(c[0] for c in counts) <= 1
    assert all(c[1] == 0 for c in counts)


def test_goal_rows_reached_in_file_fill_from_the_far_end():
    """maze_10 at seed 7: each goal row is a goal component that its file runs to the end
    of. Filled by the distance from the file's exit (the row's mean) the first cars out
    took the rows' near ends and had to park last, after everyone had passed them, so
    they left last and the cars behind them in the start rows drove through them: 18
    start passes. Filled along the file's way, 3."""
    from swarmdiff_planner.paths import SCENARIOS_DIR
    from swarmdiff_planner.pipeline import plan_scenario
    from swarmdiff_planner.scenario import load_scenario

    scenario = load_scenario(SCENARIOS_DIR / "maze_10.yaml")
    ref = plan_scenario(scenario, "swarmprm", seed=7, sim=False).references
    starts, goals = passes_of_standing_robots(ref, 2 * (scenario.radius + 0.05))
    assert starts <= 3
    assert goals == 0


def test_kept_clear_takes_landings_round_an_obstacle_corner():
    # Straight blends from (0, 0) to goal points beyond a square's corner cut through it;
    # kept clear, every point between the states keeps the wall distance.
    box = Obstacles([np.array([[1.0, 0.5], [3.0, 0.5], [3.0, 3.0], [1.0, 3.0]])])
    goals = np.array([[3.5, 1.5], [4.0, 2.5], [3.2, 3.5]])
    s = np.linspace(0.0, 1.0, 40)[None, :, None]
    ref = np.array([[0.0, 0.0]])[:, None] * (1 - s) + goals[:, None] * s  # (3, 40, 2)
    assert (box.signed_distance(ref.reshape(-1, 2)) < 0).any()
    check = np.ones(ref.shape[:2], dtype=bool)
    check[:, 5] = False  # held: on its mean path
    out = kept_clear(ref, box.signed_distance, 0.3, check)
    u = np.linspace(0, 1, 11)[None, None, :, None]
    fine = out[:, :-1, None] + u * np.diff(out, axis=1)[:, :, None]
    assert box.signed_distance(fine.reshape(-1, 2)).min() >= 0.3 - 0.02
    np.testing.assert_array_equal(out[:, [0, 5, -1]], ref[:, [0, 5, -1]])
    # A reference already clear is left as it is.
    clear = ref + np.array([0.0, -5.0])
    np.testing.assert_array_equal(kept_clear(clear, box.signed_distance, 0.3), clear)


def test_kept_clear_looks_along_segments_its_pushes_lengthen():
    # A blend straight through an obstacle of env1 dense (its polygon, rounded), in 0.7 m
    # steps: pushed out to both sides, its states leave a segment of 7-8 m across the
    # obstacle, which three looks per segment (counted from the start) did not see: the
    # reference passed 0.72 m into it (two robots of a 500-robot run stuck there).
    quad = Obstacles([np.array([[166.1, 33.6], [158.8, 36.1], [164.3, 42.6], [166.8, 38.7]])])
    s = np.linspace(0.0, 1.0, 18)[:, None]
    ref = ((1 - s) * np.array([157.3, 42.0]) + s * np.array([169.2, 32.7]))[None]
    assert quad.signed_distance(ref[0]).min() < -2.0
    out = kept_clear(ref, quad.signed_distance, 0.22)
    u = np.linspace(0, 1, 41)[None, None, :, None]
    fine = out[:, :-1, None] + u * np.diff(out, axis=1)[:, :, None]
    assert quad.signed_distance(fine.reshape(-1, 2)).min() > 0.0


# maze_10's start points as the planner node saw them through the fake mocap (3 mm noise,
# Table III seed 0 at 67d4294): their plan drew the deepest goal point for the rear car
# of the front start row.
MAZE_STARTS_SEEN = np.array([  # [m], as recorded (the plan changes with the last digits)
    [0.6468908899367815, 0.5573608001590092], [1.2724082949214353, 0.5750562686888346],
    [1.9631677355140351, 0.605312481420403], [2.708957121336472, 0.6188724601688773],
    [3.365509980885664, 0.5517870389441263], [4.071177884781722, 0.6276316937971457],
    [0.5853034374088413, 1.3093932545024358], [1.3326244216626868, 1.2833307408257462],
    [1.984770838312512, 1.3231073464860321], [2.694781889920113, 1.2874123084261555]])


def test_cars_pass_no_start_point_before_its_car_has_left() -> None:
    """The maze plan from those starts had robot_05 squeeze past robot_06's start point
    (9 cm from it) 6 s before robot_06 left: a start pass against a goal pass (robot_05's
    way to the deepest goal point passes robot_06's). Swapping their goal points runs
    both passes one way: no reference comes within three quarters of the clearance of a
    start point before that point's car has left it."""
    scenario = load_scenario(SCENARIOS_DIR / "maze_10.yaml")
    scenario = dataclasses.replace(scenario, starts=MAZE_STARTS_SEEN)
    refs = plan_scenario(scenario, "swarmdiff", seed=0, sim=False).references
    p, t = refs.positions, refs.times
    clearance = DensityConfig.for_robot(scenario.robot).clearance
    moved = np.linalg.norm(p - p[:, :1], axis=-1) > 0.05
    left = t[moved.argmax(axis=1)]
    for j in range(len(p)):
        near = np.linalg.norm(p - p[j, 0], axis=-1) < 0.75 * clearance  # (N, H)
        near[j] = False
        assert not np.any(near & (t < left[j])), f"robot {j}'s start is passed before it left"
