"""The planner node under a plan: its process CPU and the /swarm/poses publish intervals
while it plans, and the time from a goal to every robot's reference.

Starts `swarmdiff-planner` (wall clock, the scenario's map) as a subprocess; this process
plays the mocap (every robot's pose at 100 Hz, at the scenario's starts), sends the
scenario's goal `--plans` times (each after the previous plan's references), and measures:

- goal -> all references received [s] (wall clock, the operator's view);
- the planner's CPU [% of one core] from /proc/<pid>/stat, the node's process and its
  planning child process together, idle (before the first goal) and during each plan
  (goal -> references);
- the /swarm/poses arrival intervals [ms] idle and during the plans (median, p99, max):
  a planner whose plan holds up its pose timer shows gaps of the plan's length.

    python bench/ros_planner.py params/scenarios/maze_10.yaml --plans 3
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process, its reaped children and its live ones."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    own = sum(int(f) for f in fields[11:15]) / os.sysconf("SC_CLK_TCK")
    children = [int(c) for t in Path(f"/proc/{pid}/task").iterdir()
                for c in (t / "children").read_text().split()]
    return own + sum(cpu_s(c) for c in children)


def stats(ms: list[float]) -> dict[str, float]:
    if not ms:
        return {}
    a = np.asarray(ms)
    return {"n": len(a), "median_ms": round(float(np.median(a)), 2),
            "p99_ms": round(float(np.percentile(a, 99)), 2), "max_ms": round(float(a.max()), 2)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", type=Path)
    ap.add_argument("--plans", type=int, default=3)
    ap.add_argument("--method", default="swarmprm")
    ap.add_argument("--idle-s", type=float, default=3.0, help="idle window before the goal")
    ap.add_argument("--out", type=Path, help="JSON of the figures")
    args = ap.parse_args()
    os.environ.setdefault("ROS_DOMAIN_ID", str(50 + os.getpid() % 50))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from swarmdiff_msgs_py import messages as msgs
    from swarmdiff_msgs_py import topics
    from swarmdiff_planner.ros_cli import robot_names
    from swarmdiff_planner.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    robots = robot_names(scenario.n_robots)
    exe = Path(sys.executable).parent / "swarmdiff-planner"
    planner = subprocess.Popen(
        [str(exe), "--ros-args", "-p", f"robots:=[{','.join(robots)}]",
         "-p", f"scenario:={args.scenario.resolve()}", "-p", f"method:={args.method}"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rclpy.init()
    node = rclpy.create_node("bench_planner")
    pubs = [node.create_publisher(topics.MOCAP_POSE.message_class(), topics.MOCAP_POSE.topic(r),
                                  topics.MOCAP_POSE.qos.profile()) for r in robots]
    goal_pub = node.create_publisher(topics.GOAL.message_class(), topics.GOAL.name,
                                     topics.GOAL.qos.profile())
    state = {"poses": [], "refs": {}, "ready": False, "plan_s": []}

    def mocap() -> None:
        now = node.get_clock().now().nanoseconds
        for pub, (x, y) in zip(pubs, scenario.starts.tolist(), strict=True):
            pub.publish(msgs.PoseView.planar(now, x, y, 0.0).to_msg())

    def on_diag(msg) -> None:
        for s in msgs.DiagnosticsView.from_msg(msg).statuses:
            if s.name == "swarmdiff_planner":
                state["ready"] = s.values.get("ready") == "true"
                if "t_macro_s" in s.values:
                    state["last_values"] = s.values

    node.create_timer(0.01, mocap)
    node.create_subscription(topics.SWARM_POSES.message_class(), topics.SWARM_POSES.name,
                             lambda _m: state["poses"].append(time.monotonic()),
                             topics.SWARM_POSES.qos.profile(depth=100), raw=True)
    node.create_subscription(topics.DIAGNOSTICS.message_class(), topics.DIAGNOSTICS.name,
                             on_diag, topics.DIAGNOSTICS.qos.profile(depth=100))
    for r in robots:
        node.create_subscription(topics.REFERENCE.message_class(), topics.REFERENCE.topic(r),
                                 lambda m, r=r: state["refs"].update(
                                     {r: msgs.ReferenceView.from_cdr(m)}),
                                 topics.REFERENCE.qos.profile(), raw=True)
    executor = SingleThreadedExecutor()
    executor.add_node(node)

    def spin_until(cond, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.005)
            if cond():
                return True
        return False

    def intervals(t0: float, t1: float) -> list[float]:
        t = np.array([x for x in state["poses"] if t0 <= x <= t1])
        return (np.diff(t) * 1e3).tolist()

    result: dict = {"scenario": scenario.name, "robots": len(robots), "method": args.method,
                    "plans": []}
    try:
        if not spin_until(lambda: state["ready"] and len(state["poses"]) > 20, 120.0):
            raise SystemExit("planner never became ready")
        t0, c0 = time.monotonic(), cpu_s(planner.pid)
        spin_until(lambda: False, args.idle_s)
        t1, c1 = time.monotonic(), cpu_s(planner.pid)
        result["idle"] = {"cpu_pct": round(100 * (c1 - c0) / (t1 - t0), 1),
                          "poses": stats(intervals(t0, t1))}
        during: list[float] = []
        for _ in range(args.plans):
            goal_ns = node.get_clock().now().nanoseconds
            state["refs"].clear()
            tg, cg = time.monotonic(), cpu_s(planner.pid)
            goal_pub.publish(msgs.SwarmPosesView(goal_ns, msgs.WORLD_FRAME, np.column_stack(
                [scenario.goals, np.zeros(len(robots))])).to_msg())

            def all_refs(goal_ns=goal_ns) -> bool:
                return len(state["refs"]) == len(robots) and all(
                    v.stamp_ns >= goal_ns for v in state["refs"].values())

            if not spin_until(all_refs, 120.0):
                raise SystemExit("no references within 120 s")
            tr, cr = time.monotonic(), cpu_s(planner.pid)
            during += intervals(tg, tr)
            spin_until(lambda: "last_values" in state, 2.0)
            result["plans"].append({
                "goal_to_references_s": round(tr - tg, 3),
                "cpu_pct": round(100 * (cr - cg) / (tr - tg), 1),
                "t_macro_s": float(state.pop("last_values", {}).get("t_macro_s", "nan"))})
            spin_until(lambda: False, 1.0)  # the poses settle before the next goal
        result["during_plans_poses"] = stats(during)
    finally:
        planner.send_signal(2)
        try:
            planner.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            planner.kill()
        node.destroy_node()
        rclpy.try_shutdown()
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
