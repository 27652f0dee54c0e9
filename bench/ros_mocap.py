"""Achieved fake-mocap rate: `swarmdiff-fake-mocap` with the robots of a scenario on
simulated time at a rate factor, alone, for a wall-clock window; counts /clock and one
robot's poses here.

    python bench/ros_mocap.py params/scenarios/maze_10.yaml --rate-factor 1 4 --seconds 10
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", type=Path)
    ap.add_argument("--rate-factor", type=float, nargs="+", default=[1.0])
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    os.environ.setdefault("ROS_DOMAIN_ID", str(50 + os.getpid() % 50))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from swarmdiff_msgs_py import topics
    from swarmdiff_planner.ros_cli import robot_names
    from swarmdiff_planner.scenario import load_scenario

    robots = robot_names(load_scenario(args.scenario).n_robots)
    rclpy.init()
    results = []
    for factor in args.rate_factor:
        proc = subprocess.Popen(
            [str(Path(sys.executable).parent / "swarmdiff-fake-mocap"), "--ros-args",
             "-p", f"robots:=[{','.join(robots)}]", "-p", f"scenario:={args.scenario.resolve()}",
             "-p", "use_sim_time:=true", "-p", f"rate_factor:={factor}"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        node = rclpy.create_node("bench_mocap")
        seen = {"clock": [], "pose": 0}
        node.create_subscription(topics.CLOCK.message_class(), topics.CLOCK.name,
                                 lambda m, seen=seen: seen["clock"].append(
                                     (time.monotonic(), m.clock.sec * 10**9 + m.clock.nanosec)),
                                 topics.CLOCK.qos.profile(depth=1000))
        node.create_subscription(topics.MOCAP_POSE.message_class(),
                                 topics.MOCAP_POSE.topic(robots[0]),
                                 lambda _m, seen=seen: seen.__setitem__("pose",
                                                                        seen["pose"] + 1),
                                 topics.MOCAP_POSE.qos.profile(depth=1000))
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        deadline = time.monotonic() + 60.0
        while not seen["clock"] and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        c0, p0 = len(seen["clock"]), seen["pose"]
        t0 = time.monotonic()
        while time.monotonic() - t0 < args.seconds:
            ex.spin_once(timeout_sec=0.01)
        wall = time.monotonic() - t0
        clocks = seen["clock"][c0:]
        sim_s = (clocks[-1][1] - clocks[0][1]) / 1e9 if len(clocks) > 1 else 0.0
        poses = seen["pose"] - p0
        results.append({"rate_factor": factor, "wall_s": round(wall, 2),
                        "steps_per_wall_s": round(len(clocks) / wall, 1),
                        "real_time_factor": round(sim_s / wall, 3),
                        "poses_per_sim_s": round(poses / sim_s, 1) if sim_s else None})
        ex.remove_node(node)
        node.destroy_node()
        proc.send_signal(2)
        proc.wait(timeout=10)
    print(json.dumps(results, indent=2))
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
