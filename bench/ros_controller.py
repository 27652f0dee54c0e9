"""Controller tick time with every robot of a recording in one controller node, from the
recorded inputs (no DDS, no other process: the MPC work of a tick, as `swarmdiff sim` hosts
ten R550 controllers in one process).

Replays `bags/maze_10_sim.mcap` (see tests/ros/test_replay.py for the method): every input
message at its log time, a tick at every recorded tick time (robot_01's cmd_vel log times),
and times each tick (all hosted robots: safety checks, due MPC solves, publish).

    python bench/ros_controller.py [BAG]
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


class _Null:
    def publish(self, _msg) -> None:
        pass


def main() -> int:
    bag = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "bags" / "maze_10_sim.mcap"
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.time import Time

    from swarmdiff_controller.controller_node import ControllerNode
    from swarmdiff_msgs_py import topics
    from swarmdiff_planner.recording import iter_messages
    from swarmdiff_planner.ros_cli import robot_names

    robots = robot_names(10)
    rclpy.init()
    ctl = ControllerNode(parameter_overrides=[
        Parameter("robots", Parameter.Type.STRING_ARRAY, robots),
        Parameter("use_sim_time", Parameter.Type.BOOL, True)])
    inputs = {topics.SWARM_POSES.name: ctl._on_swarm, topics.MAP.name: ctl._on_map,
              topics.ESTOP.name: ctl._on_estop}
    for r in ctl._robots:
        r.pub = _Null()
        inputs[topics.MOCAP_POSE.topic(r.name)] = lambda m, r=r: ctl._on_pose(r, m)
        inputs[topics.REFERENCE.topic(r.name)] = lambda m, r=r: ctl._on_reference(r, m)
    tick_topic = topics.CMD_VEL.topic(robots[0])
    events = [(log, int(t != tick_topic), k, t, m) for k, (t, log, m)
              in enumerate(iter_messages(bag, [*inputs, tick_topic]))]
    events.sort(key=lambda e: e[:3])
    clock = ctl.get_clock()
    ms, active = [], []
    for t, kind, _k, topic, msg in events:
        clock.set_ros_time_override(Time(nanoseconds=int(t)))
        if kind:
            inputs[topic](msg)
            continue
        t0 = time.perf_counter()
        ctl._tick()
        ms.append(1e3 * (time.perf_counter() - t0))
        active.append(sum(r.state in ("tracking", "holding its goal") or
                          r.state.startswith("braking") for r in ctl._robots))
    steps = np.concatenate([np.asarray(r.step_ms) for r in ctl._robots])
    a, act = np.asarray(ms), np.asarray(active)
    busy = a[act >= 5]
    busy_stats = ([round(float(np.median(busy)), 3), round(float(np.percentile(busy, 99)), 3)]
                  if len(busy) else None)
    out = {"bag": str(bag), "robots": len(robots), "ticks": len(a),
           "tick_ms_median": round(float(np.median(a)), 3),
           "tick_ms_p99": round(float(np.percentile(a, 99)), 3),
           "tick_ms_median_p99_with_5plus_controlled": busy_stats,
           "mpc_step_ms_median": round(float(np.median(steps)), 3),
           "mpc_step_ms_p99": round(float(np.percentile(steps, 99)), 3),
           "mpc_solves": len(steps)}
    print(json.dumps(out, indent=2))
    ctl.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
