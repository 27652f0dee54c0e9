"""Time one full MPC controller step in a realistic setting.

Two groups of Wheeltec R550 robots (25 + 25 by default) drive in opposite directions
through a 24 m x 6 m corridor with pillars, closed loop with the kinematic model, all
controllers in this one process (as `swarmdiff sim` hosts them). Scenarios:

* `lanes` (default): each group in its own two lanes, as a planner would route them; the
  groups pass 2 m apart, pillars stand between and beside the lanes.
* `head-on` (stress): five lanes each, every reference runs straight through the other
  group, so ORCA alone has to resolve a 25-on-25 encounter.

Each timed step is what one controller does per control period: its neighbour query on
the swarm's cKDTree (built once per period, shared, timed apart), ORCA half-planes,
free-space polygon, QP update and OSQP solve. Prints median and p99 in ms, by wall clock
and by thread CPU time (the two differ when the machine is shared), the component split
and the run's safety numbers.

    .venv/bin/python bench/controller_step.py [--scenario lanes|head-on] [--robots 50]
        [--steps 200] [--model wheeltec_r550]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial import cKDTree

from swarmdiff_controller.kinematics import initial_states, make_model, planar_velocities
from swarmdiff_controller.mpc import MpcConfig, MpcController
from swarmdiff_controller.orca import orca_halfplanes
from swarmdiff_controller.polytope import ObstacleEdges, free_polytope
from swarmdiff_planner.geometry import Obstacles
from swarmdiff_planner.robots import load_robot_spec

LENGTH, WIDTH = 24.0, 6.0  # corridor [m]
SPEED = 0.5  # reference speed [m/s]
SCENARIOS = {
    # lanes of group +x, lanes of group -x, pillar centres (x, y, half side)
    "lanes": (
        [1.0, 2.0],
        [4.0, 5.0],
        [(x, 3.0, 0.2) for x in (8.0, 12.0, 16.0)]
        + [(x, y, 0.15) for x in (10.0, 14.0) for y in (1.5, 4.5)],
    ),
    "head-on": (
        [1.0, 2.0, 3.0, 4.0, 5.0],
        [1.0, 2.0, 3.0, 4.0, 5.0],
        [
            (x, y, 0.15)
            for x, y in [(9.0, 1.5), (9.0, 4.5), (12.0, 2.5), (12.0, 3.5), (15.0, 1.5), (15.0, 4.5)]
        ],
    ),
}


def corridor(pillars: list[tuple[float, float, float]]) -> Obstacles:
    """Walls along y = 0 and y = WIDTH, and square pillars (x, y, half side) [m]."""
    walls = [
        np.array([[0.0, -0.5], [LENGTH, -0.5], [LENGTH, 0.0], [0.0, 0.0]]),
        np.array([[0.0, WIDTH], [LENGTH, WIDTH], [LENGTH, WIDTH + 0.5], [0.0, WIDTH + 0.5]]),
    ]
    squares = [
        np.array([[x - h, y - h], [x + h, y - h], [x + h, y + h], [x - h, y + h]])
        for x, y, h in pillars
    ]
    return Obstacles(walls + squares)


def start_poses(robots: int, lanes_pos: list[float], lanes_neg: list[float]) -> np.ndarray:
    """Poses (N, 3): half the robots at the left end heading +x, half at the right end
    heading -x, in columns 1 m apart across their lanes."""

    def group(count: int, lanes: list[float], x0: float, step: float, yaw: float) -> np.ndarray:
        k = np.arange(count)
        lane = np.asarray(lanes)[k % len(lanes)]
        return np.column_stack([x0 + step * (k // len(lanes)), lane, np.full(count, yaw)])

    half = robots // 2
    return np.concatenate(
        [
            group(half, lanes_pos, 1.0, 1.0, 0.0),
            group(robots - half, lanes_neg, LENGTH - 1.0, -1.0, np.pi),
        ]
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", choices=sorted(SCENARIOS), default="lanes")
    parser.add_argument("--robots", type=int, default=50)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--model", default="wheeltec_r550")
    args = parser.parse_args()

    spec = load_robot_spec(args.model)
    config = MpcConfig.for_robot(spec)
    model = make_model(spec)
    lanes_pos, lanes_neg, pillars = SCENARIOS[args.scenario]
    obstacles = corridor(pillars)
    edges = ObstacleEdges.from_vertices(obstacles.vertices)
    poses = start_poses(args.robots, lanes_pos, lanes_neg)
    direction = np.cos(poses[:, 2])
    states = initial_states(poses)
    controllers = [MpcController(spec, config) for _ in range(args.robots)]
    offsets = config.dt * np.arange(config.horizon + 1)
    query_k = config.orca.max_neighbours + 1

    step_ms, cpu_ms, tree_ms, qp_ms, iterations, slack = [], [], [], [], [], []
    orca_ms, poly_ms = [], []
    min_robot, min_obstacle = np.inf, np.inf
    for k in range(args.steps):
        t_now = k * config.dt
        positions = states[:, :2]
        velocities = planar_velocities(states)
        t0 = time.perf_counter()
        tree = cKDTree(positions)
        tree_ms.append((time.perf_counter() - t0) * 1e3)
        commands = np.zeros((args.robots, 2))
        for i, controller in enumerate(controllers):
            x_ref = poses[i, 0] + direction[i] * SPEED * (t_now + offsets)
            reference = np.column_stack([x_ref, np.full_like(x_ref, poses[i, 1])])
            t0, c0 = time.perf_counter(), time.thread_time()
            _, idx = tree.query(
                positions[i], k=query_k, distance_upper_bound=config.orca.neighbour_range
            )
            idx = idx[(idx < args.robots) & (idx != i)]
            neighbours = np.column_stack([positions[idx], velocities[idx]])
            out = controller.step(states[i, :3], reference, neighbours, edges)
            step_ms.append((time.perf_counter() - t0) * 1e3)
            cpu_ms.append((time.thread_time() - c0) * 1e3)
            qp_ms.append(out.diagnostics.qp_time_s * 1e3)
            iterations.append(out.diagnostics.iterations)
            slack.append((out.diagnostics.slack_polytope, out.diagnostics.slack_orca))
            commands[i] = out.command.v, out.command.w
            if i == 0:
                # Component split, measured on the same inputs outside the step.
                t0 = time.perf_counter()
                orca_halfplanes(
                    positions[i], velocities[i], positions[idx], velocities[idx], config.orca
                )
                orca_ms.append((time.perf_counter() - t0) * 1e3)
                t0 = time.perf_counter()
                free_polytope(positions[i], reference[-1], edges, config.polytope)
                poly_ms.append((time.perf_counter() - t0) * 1e3)
        states = model.step(states, commands, config.dt)
        d = np.linalg.norm(states[:, None, :2] - states[None, :, :2], axis=2)
        np.fill_diagonal(d, np.inf)
        min_robot = min(min_robot, float(d.min()))
        min_obstacle = min(min_obstacle, float(obstacles.signed_distance(states[:, :2]).min()))

    step = np.asarray(step_ms)
    events: dict[str, int] = {}
    for controller in controllers:
        for key, count in controller.events.items():
            events[key] = events.get(key, 0) + count
    progress = direction * (states[:, 0] - poses[:, 0]) / (SPEED * args.steps * config.dt)
    slack_max = np.max(slack, axis=0)
    lines = [
        f"scenario {args.scenario}, model {spec.name}, {args.robots} robots, {args.steps} "
        f"steps, horizon {config.horizon} x {config.dt} s: {len(step)} controller steps",
        f"controller step  median {np.median(step):.3f} ms  p99 "
        f"{np.percentile(step, 99):.3f} ms  max {step.max():.3f} ms  (wall clock)",
        f"controller step  median {np.median(cpu_ms):.3f} ms  p99 "
        f"{np.percentile(cpu_ms, 99):.3f} ms  max {max(cpu_ms):.3f} ms  (thread CPU time: "
        "without the time other processes on the machine took the core)",
        f"  QP update + solve  median {np.median(qp_ms):.3f} ms  p99 "
        f"{np.percentile(qp_ms, 99):.3f} ms",
        f"  OSQP iterations  median {np.median(iterations):.0f}  p99 "
        f"{np.percentile(iterations, 99):.0f}  max {max(iterations)}",
        f"  ORCA half-planes (robot 0, outside the step)  median {np.median(orca_ms):.3f} ms",
        f"  free-space polygon (robot 0, outside the step)  median {np.median(poly_ms):.3f} ms",
        f"cKDTree build per period (shared, not in the step)  median {np.median(tree_ms):.3f} ms",
        f"min robot-robot distance {min_robot:.3f} m (2r = {2 * spec.radius:.2f}), "
        f"min robot-obstacle distance {min_obstacle:.3f} m (r = {spec.radius:.2f})",
        f"progress along the reference  mean {progress.mean():.2f}  min {progress.min():.2f}",
        f"largest slack: polytope {slack_max[0]:.3f} m, ORCA {slack_max[1]:.3f} m/s",
        f"events {events}",
    ]
    print("\n".join(lines))


if __name__ == "__main__":
    main()
