"""The ROS 2 commands of `swarmdiff`: sim, launch, record, replay.

`add_parser` only declares the commands; rclpy is imported when one runs, so the rest of
the command line works without ROS.

`swarmdiff sim SCENARIO` runs the whole graph on simulated time from
`params/launch/sim.yaml` (fake mocap, planner, every controller in one process, recorder),
sends the scenario's goal once the planner is ready and every robot's pose is on
`/swarm/poses`, waits until every
controller reports its robot arrived or the time limit passes (1.5 x the references'
duration + 30 s of simulated time), shuts the graph down and prints a summary (arrivals,
collisions and path lengths by `compute_metrics` on the recorded mocap poses, timings),
also written to `DIR/summary.json` with a plot `DIR/sim.png`.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from swarmdiff_planner.paths import PARAMS_DIR

LAUNCH_DIR = PARAMS_DIR / "launch"
TIME_LIMIT_FACTOR, TIME_LIMIT_EXTRA_S = 1.5, 30.0  # as SimConfig: of the references' duration
STARTUP_WALL_S = 120.0  # longest wait for every node to come up and see every robot
# Path lengths of recorded mocap poses count moves beyond 2 cm (`metrics.path_lengths`):
# 4.7 x the spread of one 10 Hz sample's step under the fake mocap's 3 mm noise (3 mm x
# sqrt 2 per axis), under the 5 cm an R550 covers in a sample at 0.5 m/s.
MOCAP_PATH_DEADBAND = 0.02


def robot_names(n: int) -> list[str]:
    """Names of the simulated robots: robot_01, robot_02, ..."""
    return [f"robot_{i + 1:02d}" for i in range(n)]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register sim, launch, record and replay."""
    sim = sub.add_parser("sim", help="run the ROS 2 graph with fake mocap on a scenario "
                         "(exit 0: all arrived, 3: some did not in the time limit, 1: failed)")
    sim.add_argument("scenario", type=Path)
    sim.add_argument("--record", type=Path, metavar="BAG", help="MCAP file (default DIR/sim.mcap)")
    sim.add_argument("--rate", type=float, default=1.0,
                     help="simulated seconds per real second (default 1)")
    sim.add_argument("--out", type=Path, metavar="DIR",
                     help="summary.json, sim.png and logs/ (default out/sim/<scenario>)")
    sim.add_argument("--mocap-dropout", type=float, default=0.0, metavar="P",
                     help="probability that the fake mocap drops a pose (default 0)")
    sim.add_argument("--mocap-noise", type=float, default=0.0, metavar="M",
                     help="standard deviation of the fake mocap's position noise [m] (default 0)")
    sim.add_argument("--mocap-yaw-noise", type=float, default=0.0, metavar="RAD",
                     help="standard deviation of its yaw noise [rad] (default 0)")
    sim.add_argument("--mocap-latency", type=float, default=0.0, metavar="S",
                     help="delay between measuring and sending a pose [s] (default 0)")
    sim.add_argument("--seed", type=int, default=0,
                     help="seed of the mocap noise and dropout and of the planner (default 0)")
    sim.add_argument("--launch", type=Path, default=LAUNCH_DIR / "sim.yaml",
                     help="launch description (default params/launch/sim.yaml)")
    sim.set_defaults(func=_sim)

    launch = sub.add_parser("launch", help="run a launch description (params/launch/*.yaml)")
    launch.add_argument("file", type=Path)
    launch.add_argument("arguments", nargs="*", metavar="NAME:=VALUE")
    launch.set_defaults(func=_launch)

    rec = sub.add_parser("record", help="record topics to an MCAP file until Ctrl-C")
    rec.add_argument("-o", "--output", type=Path, required=True, metavar="BAG")
    rec.add_argument("topics", nargs="*", help="names or glob patterns (default: all)")
    rec.add_argument("--exclude", default=None, metavar="REGEX",
                     help="topics not to record when recording all (default /rosout, "
                          "/parameter_events)")
    rec.add_argument("--ros-args", nargs=argparse.REMAINDER, default=[], dest="ros_args")
    rec.set_defaults(func=_record)

    rep = sub.add_parser("replay", help="republish an MCAP recording with its timing")
    rep.add_argument("bag", type=Path)
    rep.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1)")
    rep.add_argument("--topics", nargs="+", default=None, help="names or glob patterns")
    rep.add_argument("--clock", action="store_true", help="publish /clock from the recording")
    rep.add_argument("--wait-subscribers", type=float, default=0.0, metavar="S",
                     help="wait up to S seconds for every replayed topic to have a subscriber "
                          "before starting (default 0: start at once)")
    rep.add_argument("--ros-args", nargs=argparse.REMAINDER, default=[], dest="ros_args")
    rep.set_defaults(func=_replay)


def _ros_argv(args: argparse.Namespace) -> list[str]:
    return ["swarmdiff", "--ros-args", *args.ros_args] if args.ros_args else ["swarmdiff"]


def _record(args: argparse.Namespace) -> int:
    from swarmdiff_planner import recording

    exclude = recording.DEFAULT_EXCLUDE if args.exclude is None else args.exclude
    return recording.record(args.output, args.topics, exclude, argv=_ros_argv(args))


def _replay(args: argparse.Namespace) -> int:
    from swarmdiff_planner import recording

    return recording.replay(args.bag, args.rate, args.topics, args.clock,
                            wait_subscribers_s=args.wait_subscribers, argv=_ros_argv(args))


def _launch(args: argparse.Namespace) -> int:
    from swarmdiff_planner.launcher import Launcher, load_launch, parse_overrides

    launcher = Launcher(load_launch(args.file, parse_overrides(args.arguments)))
    launcher.start()
    try:
        why = launcher.wait()
    finally:
        codes = launcher.shutdown()
    print(f"launch: {why or 'stopped'}; exit status "
          + ", ".join(f"{k} {v}" for k, v in codes.items()))
    return 1 if why else 0


# ---------------------------------------------------------------------------- sim


# `swarmdiff sim` exit status when the graph ran to its end but not every robot arrived.
SIM_SHORT = 3


def _sim(args: argparse.Namespace) -> int:
    """0: every robot arrived; 1: the run failed (a process, a timeout); SIM_SHORT: it ran
    to the time limit with robots still on their way (see the summary)."""
    from swarmdiff_planner.launcher import Launcher, load_launch
    from swarmdiff_planner.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    if args.rate <= 0:
        raise ValueError(f"--rate must be positive, got {args.rate}")
    if not 0.0 <= args.mocap_dropout < 1.0:
        raise ValueError(f"--mocap-dropout must be in [0, 1), got {args.mocap_dropout}")
    for flag in ("noise", "yaw_noise", "latency"):
        value = getattr(args, f"mocap_{flag}")
        if not (np.isfinite(value) and value >= 0):
            raise ValueError(f"--mocap-{flag.replace('_', '-')} must be >= 0, got {value}")
    out = args.out or Path("out/sim") / scenario.name
    bag = (args.record or out / "sim.mcap").resolve()
    bag.unlink(missing_ok=True)
    robots = robot_names(scenario.n_robots)
    model = Path(scenario.model)
    if model.suffix in (".yaml", ".yml") and scenario.source is not None:
        model = (scenario.source.parent / model).resolve()
    arguments = {"scenario": str(args.scenario.resolve()), "robots": robots,
                 "model": str(model), "rate": float(args.rate), "bag": str(bag)}
    # A launch description of its own need not declare the mocap's faults unless asked for.
    mocap = {"dropout": args.mocap_dropout, "noise": args.mocap_noise,
             "yaw_noise": args.mocap_yaw_noise, "latency": args.mocap_latency,
             "seed": args.seed}
    arguments.update({k: v for k, v in mocap.items() if v})
    desc = load_launch(args.launch, arguments)
    launcher = Launcher(desc, log_dir=out / "logs")
    print(f"sim {scenario.name}: {len(robots)} robots, x{args.rate:g} real time"
          + "".join(f", mocap {k.replace('_', ' ')} {v:g}" for k, v in mocap.items() if v)
          + "; logs in "
          f"{out / 'logs'}", flush=True)
    launcher.start()
    try:
        recording = any(p.name == "recorder" for p in desc.processes)
        run = _supervise(scenario, robots, launcher, args.rate, recording)
    finally:
        codes = launcher.shutdown()
    run["exit_status"] = codes
    summary, traj = _summarize(scenario, robots, bag, run)
    summary.update({f"mocap_{k}": v for k, v in mocap.items()})
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if traj is not None:
        _plot(scenario, summary, traj, out / "sim.png")
    _print_summary(summary, out)
    if run["failure"]:
        return 1
    return 0 if summary["arrived"] == len(robots) else SIM_SHORT


def _supervise(scenario, robots: list[str], launcher, rate: float,
               recording: bool) -> dict[str, Any]:
    """The operator's part: e-stop released, the goal sent (once the planner is ready, every
    robot's pose is in and, if `recording`, the recorder subscribes to every topic of the
    table: the markers are volatile, a plan's markers before that would be lost), arrival
    watched. Returns timings and the controllers' and planner's last diagnostics."""
    import rclpy
    from rclpy.parameter import Parameter

    from swarmdiff_controller.controller_node import DIAGNOSTIC_PREFIX
    from swarmdiff_msgs_py import messages as msgs
    from swarmdiff_msgs_py import topics
    from swarmdiff_planner.planner_node import DIAGNOSTIC_NAME
    from swarmdiff_planner.recording import NODE_NAME as RECORDER

    rclpy.init(args=["swarmdiff"])
    node = rclpy.create_node("sim_operator", parameter_overrides=[
        Parameter("use_sim_time", Parameter.Type.BOOL, True)])
    state: dict[str, Any] = {"poses": None, "refs": {}, "controllers": {}, "planner": None}

    def on_diag(msg) -> None:
        for s in msgs.DiagnosticsView.from_msg(msg).statuses:
            if s.name.startswith(DIAGNOSTIC_PREFIX):
                state["controllers"][s.hardware_id] = s
            elif s.name == DIAGNOSTIC_NAME:
                state["planner"] = s

    # Poses and references are read from their bytes (cdr.py), not built by rclpy.
    node.create_subscription(topics.SWARM_POSES.message_class(), topics.SWARM_POSES.name,
                             lambda m: state.update(poses=msgs.SwarmPosesView.from_cdr(m)),
                             topics.SWARM_POSES.qos.profile(), raw=True)
    node.create_subscription(topics.DIAGNOSTICS.message_class(), topics.DIAGNOSTICS.name,
                             on_diag, topics.DIAGNOSTICS.qos.profile(depth=100))
    for r in robots:
        node.create_subscription(topics.REFERENCE.message_class(), topics.REFERENCE.topic(r),
                                 lambda m, r=r: state["refs"].update(
                                     {r: msgs.ReferenceView.from_cdr(m)}),
                                 topics.REFERENCE.qos.profile(), raw=True)
    goal_pub = node.create_publisher(topics.GOAL.message_class(), topics.GOAL.name,
                                     topics.GOAL.qos.profile())
    estop_pub = node.create_publisher(topics.ESTOP.message_class(), topics.ESTOP.name,
                                      topics.ESTOP.qos.profile())
    estop_pub.publish(topics.ESTOP.message_class()(data=False))
    run: dict[str, Any] = {"failure": ""}

    def wait_for(condition, wall_s: float, what: str) -> bool:
        deadline = time.monotonic() + wall_s
        while time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
            why = launcher.failed()
            if why:
                run["failure"] = why
                return False
            if condition():
                return True
        run["failure"] = f"timed out after {wall_s:.0f} s waiting for {what}"
        return False

    def all_poses() -> bool:
        m = state["poses"]
        return m is not None and np.all(np.isfinite(m.poses))

    try:
        wall0 = time.monotonic()
        recorded = list(topics.topic_names(robots)) if recording else []

        def ready() -> bool:
            planner = state["planner"]
            return (all_poses() and planner is not None and planner.values.get("ready") == "true"
                    and all(any(i.node_name == RECORDER
                                for i in node.get_subscriptions_info_by_topic(t))
                            for t in recorded))

        if not wait_for(ready, STARTUP_WALL_S,
                        "the planner, every robot's pose and the recorder"):
            return run
        run["startup_wall_s"] = time.monotonic() - wall0
        goal_ns = node.get_clock().now().nanoseconds
        state["refs"].clear()
        t_goal = time.perf_counter()
        goal_pub.publish(msgs.SwarmPosesView(goal_ns, msgs.WORLD_FRAME, np.column_stack(
            [scenario.goals, np.zeros(len(scenario.goals))])).to_msg())

        def all_refs() -> bool:
            refs = state["refs"]
            return len(refs) == len(robots) and all(
                v.stamp_ns >= goal_ns for v in refs.values())

        if not wait_for(all_refs, STARTUP_WALL_S, "every robot's reference"):
            return run
        run["goal_to_references_s"] = time.perf_counter() - t_goal
        views = [state["refs"][r] for r in robots]
        start_ns = min(int(v.stamps_ns[0]) for v in views)
        end_ns = max(int(v.stamps_ns[-1]) for v in views)
        duration = (end_ns - start_ns) / msgs.NS_PER_S
        limit_ns = start_ns + int((TIME_LIMIT_FACTOR * duration + TIME_LIMIT_EXTRA_S)
                                  * msgs.NS_PER_S)
        run.update(reference_duration_s=duration, goal_ns=goal_ns)
        sim0, wall1 = node.get_clock().now().nanoseconds, time.monotonic()

        def arrived() -> bool:
            c = state["controllers"]
            return len(c) == len(robots) and all(
                s.values.get("arrived") == "true" for s in c.values())

        def done() -> bool:
            return arrived() or node.get_clock().now().nanoseconds > limit_ns

        wall_limit = 3.0 * (limit_ns - sim0) / msgs.NS_PER_S / rate + 60.0
        wait_for(done, wall_limit, "arrival or the simulated time limit")
        sim_s = (node.get_clock().now().nanoseconds - sim0) / msgs.NS_PER_S
        run.update(sim_s=sim_s, wall_s=time.monotonic() - wall1,
                   timed_out=not arrived(), end_ns=node.get_clock().now().nanoseconds)
        return run
    finally:
        run["controllers"] = {r: s.values | {"state": s.message}
                              for r, s in state["controllers"].items()}
        run["planner"] = state["planner"].values if state["planner"] else {}
        node.destroy_node()
        rclpy.try_shutdown()


def recorded_trajectories(bag: Path, robots: list[str], t0_ns: int, t1_ns: int,
                          hz: float = 10.0) -> tuple[np.ndarray, dict[str, float]]:
    """(N, T, 2) robot positions from the recorded mocap poses between t0 and t1 (their
    stamps, ns) resampled at `hz` (linear, held at the ends), and each robot's pose rate [Hz]
    over its recorded stamps."""
    from swarmdiff_msgs_py.topics import MOCAP_POSE
    from swarmdiff_planner.recording import iter_messages

    names = {MOCAP_POSE.topic(r): i for i, r in enumerate(robots)}
    samples: list[list[tuple[int, float, float]]] = [[] for _ in robots]
    for topic, _log, msg in iter_messages(bag, list(names)):
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        samples[names[topic]].append((stamp, msg.pose.position.x, msg.pose.position.y))
    grid = np.arange(t0_ns, t1_ns + 1, int(1e9 / hz), dtype=np.int64)
    traj = np.zeros((len(robots), len(grid), 2))
    rates = {}
    for i, s in enumerate(samples):
        if len(s) < 2:
            raise ValueError(f"{bag}: fewer than 2 poses of {robots[i]}")
        a = np.array(s, dtype=np.float64)
        traj[i, :, 0] = np.interp(grid, a[:, 0], a[:, 1])
        traj[i, :, 1] = np.interp(grid, a[:, 0], a[:, 2])
        rates[robots[i]] = (len(a) - 1) / ((a[-1, 0] - a[0, 0]) / 1e9)
    return traj, rates


def _summarize(scenario, robots: list[str], bag: Path, run: dict[str, Any]
               ) -> tuple[dict[str, Any], np.ndarray | None]:
    """The summary, and the recorded trajectories (N, T, 2) from the goal on (if any)."""
    from swarmdiff_planner.metrics import compute_metrics, path_lengths

    summary: dict[str, Any] = {
        "scenario": scenario.name, "robots": len(robots), "failure": run["failure"],
        "bag": str(bag), "arrived": sum(c.get("arrived") == "true"
                                         for c in run.get("controllers", {}).values()),
        "timed_out": run.get("timed_out"), "exit_status": run["exit_status"],
        "goal_to_references_s": run.get("goal_to_references_s"),
        "reference_duration_s": run.get("reference_duration_s"),
        "sim_s": run.get("sim_s"), "wall_s": run.get("wall_s"),
        "planner": run.get("planner", {}), "controllers": run.get("controllers", {}),
    }
    if run.get("sim_s") and run.get("wall_s"):
        summary["real_time_factor"] = run["sim_s"] / run["wall_s"]
    steps = [c for c in run.get("controllers", {}).values() if "step_ms_median" in c]
    if steps:
        summary["mpc_step_ms_median"] = float(np.median([float(c["step_ms_median"])
                                                         for c in steps]))
        summary["mpc_step_ms_p99"] = float(np.max([float(c["step_ms_p99"]) for c in steps]))
        summary["tick_ms_median"] = float(steps[0]["tick_ms_median"])
        summary["tick_ms_p99"] = float(steps[0]["tick_ms_p99"])
    if "goal_ns" not in run or not bag.is_file():
        return summary, None
    traj, rates = recorded_trajectories(bag, robots, run["goal_ns"], run["end_ns"])
    ws = scenario.workspace
    metrics = compute_metrics(traj, scenario.radius, scenario.obstacles, scenario.starts,
                              scenario.goals, bounds=(ws.x_min, ws.x_max, ws.y_min, ws.y_max),
                              path_deadband=MOCAP_PATH_DEADBAND)
    summary.update(metrics)
    summary["path_length_m"] = dict(zip(
        robots, path_lengths(traj, MOCAP_PATH_DEADBAND).round(3).tolist(), strict=True))
    summary["mocap_rate_hz_sim"] = float(np.mean(list(rates.values())))
    if summary.get("real_time_factor"):
        summary["mocap_rate_hz_wall"] = summary["mocap_rate_hz_sim"] * summary["real_time_factor"]
    return summary, traj


def _plot(scenario, summary: dict[str, Any], traj: np.ndarray, path: Path) -> None:
    """Obstacles, the executed paths, where the robots ended and the goals."""
    from swarmdiff_planner.plotting import draw_obstacles, draw_robots, new_figure

    fig, ax = new_figure(scenario.workspace)
    draw_obstacles(ax, scenario.obstacle_vertices, scenario.workspace)
    ax.plot(traj[:, :, 0].T, traj[:, :, 1].T, lw=0.8, color="tab:blue", alpha=0.7)
    draw_robots(ax, traj[:, -1], "tab:blue", scenario.radius, "end")
    ax.scatter(*scenario.goals.T, s=12, marker="x", color="tab:red", label="goal")
    ax.set_title(f"{scenario.name} · ROS 2 sim · arrived {summary['arrived']}/"
                 f"{summary['robots']} · "
                 f"collisions {summary['robot_robot_collisions']} robot-robot, "
                 f"{summary['robot_obstacle_collisions']} robot-obstacle")
    ax.legend(loc="upper right", fontsize=7)
    fig.savefig(path, dpi=130)


def _print_summary(s: dict[str, Any], out: Path) -> None:
    def f(key: str, fmt: str = ".3f") -> str:
        v = s.get(key)
        return "n/a" if v is None else format(v, fmt)

    print(f"sim {s['scenario']}: arrived {s['arrived']}/{s['robots']}"
          + (f" (failure: {s['failure']})" if s["failure"] else "")
          + (" (time limit)" if s.get("timed_out") else ""))
    print(f"  collisions: robot-robot {f('robot_robot_collisions', 'd')}, robot-obstacle "
          f"{f('robot_obstacle_collisions', 'd')}; min distances robot {f('min_robot_distance_m')}"
          f" m, obstacle {f('min_obstacle_distance_m')} m; success rate {f('success_rate')}")
    print(f"  path length: mean {f('mean_path_length_m')} m (lower bound "
          f"{f('lower_bound_path_length_m')} m)")
    print(f"  timings: goal -> all references {f('goal_to_references_s')} s; references "
          f"{f('reference_duration_s', '.1f')} s; ran {f('sim_s', '.1f')} s simulated in "
          f"{f('wall_s', '.1f')} s (x{f('real_time_factor', '.2f')})")
    print(f"  controllers: MPC step median {f('mpc_step_ms_median')} ms, p99 "
          f"{f('mpc_step_ms_p99')} ms; tick (all robots) median {f('tick_ms_median')} ms, "
          f"p99 {f('tick_ms_p99')} ms; mocap {f('mocap_rate_hz_sim', '.1f')} Hz")
    print(f"  -> {out / 'summary.json'}, {out / 'sim.png'}")
