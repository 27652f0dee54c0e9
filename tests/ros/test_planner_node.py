"""Planner node threading: a goal sent before the map is ready waits for it (longer than
goal_wait); plans run in the planning process, one at a time, so /swarm/poses keeps its
rate during a plan; goals that arrive during a plan are queued, latest wins; the
/planner/plan service answers at once and replans.

The planner runs in this process (maze_10, ten robots) on the fixture's single-threaded
executor, as `swarmdiff-planner` runs it; a test node plays the mocap and the operator.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.ros, pytest.mark.timeout(180)]

SCENARIO = Path(__file__).resolve().parents[2] / "params" / "scenarios" / "maze_10.yaml"
# A plan takes 1-3 s here: a blocking plan would leave a gap that long; the bar is the
# controllers' pose timeout. This test shares its executor with the planner, so it reads
# the references from their bytes: built by rclpy they took ~7-30 ms each of that executor
# (0.10-0.22 s gaps warm, 0.311 s in a fresh clone); read by numpy 0.061 s beside a
# benchmark. Plans in a thread of the node's process left 0.2-0.52 s.
MAX_POSES_GAP_S = 0.3
GOAL_WAIT_S = 0.05  # s; the map takes 0.5 s or more to be ready (the planning process)


class Operator:
    """Mocap poses at the starts (50 Hz), goals, and what the planner publishes."""

    def __init__(self, node, scenario, robots: list[str]) -> None:
        from swarmdiff_msgs_py import messages as msgs
        from swarmdiff_msgs_py import topics

        self.node, self.msgs, self.scenario, self.robots = node, msgs, scenario, robots
        self.lock = threading.Lock()
        self.poses_t: list[float] = []
        self.refs: dict[str, object] = {}
        self.messages: list[str] = []
        self.ready = False
        self.pubs = [node.create_publisher(topics.MOCAP_POSE.message_class(),
                                           topics.MOCAP_POSE.topic(r),
                                           topics.MOCAP_POSE.qos.profile()) for r in robots]
        self.goal_pub = node.create_publisher(topics.GOAL.message_class(), topics.GOAL.name,
                                              topics.GOAL.qos.profile())
        node.create_subscription(topics.SWARM_POSES.message_class(), topics.SWARM_POSES.name,
                                 self._on_poses, topics.SWARM_POSES.qos.profile(depth=100),
                                 raw=True)
        node.create_subscription(topics.DIAGNOSTICS.message_class(), topics.DIAGNOSTICS.name,
                                 self._on_diag, topics.DIAGNOSTICS.qos.profile(depth=100))
        for r in robots:
            node.create_subscription(topics.REFERENCE.message_class(), topics.REFERENCE.topic(r),
                                     lambda m, r=r: self._on_ref(r, m),
                                     topics.REFERENCE.qos.profile(), raw=True)
        node.create_timer(0.02, self._mocap)

    def _mocap(self) -> None:
        now = self.node.get_clock().now().nanoseconds
        for pub, (x, y) in zip(self.pubs, self.scenario.starts.tolist(), strict=True):
            pub.publish(self.msgs.PoseView.planar(now, x, y, 0.0).to_msg())

    def _on_poses(self, _msg) -> None:
        with self.lock:
            self.poses_t.append(time.monotonic())

    def _on_diag(self, msg) -> None:
        for s in self.msgs.DiagnosticsView.from_msg(msg).statuses:
            if s.name == "swarmdiff_planner":
                with self.lock:
                    self.messages.append(s.message)
                    self.ready = s.values.get("ready") == "true"

    def _on_ref(self, robot: str, msg) -> None:
        with self.lock:
            self.refs[robot] = self.msgs.ReferenceView.from_cdr(msg)

    def send_goal(self, goals: np.ndarray) -> None:
        self.goal_pub.publish(self.msgs.SwarmPosesView(
            self.node.get_clock().now().nanoseconds, "world",
            np.column_stack([goals, np.zeros(len(goals))])).to_msg())

    def ends_at(self, goals: np.ndarray, after_ns: int) -> bool:
        """Every robot's latest reference was made after `after_ns`, and they end at the goal
        points (robots are assigned to goal points by the plan, not by their order)."""
        with self.lock:
            refs = dict(self.refs)
        if len(refs) != len(self.robots) or any(v.stamp_ns < after_ns for v in refs.values()):
            return False
        ends = np.array([v.positions[-1] for v in refs.values()])
        return bool(np.all(np.linalg.norm(ends[:, None] - goals[None], axis=2).min(0) < 1e-6))

    def noted(self, text: str) -> bool:
        with self.lock:
            return any(text in m for m in self.messages)

    def max_gap(self, t0: float, t1: float) -> float:
        with self.lock:
            t = np.array([x for x in self.poses_t if t0 <= x <= t1])
        return float(np.max(np.diff(t))) if len(t) > 1 else float("inf")


def test_plans_never_hold_up_poses_and_latest_goal_wins(rclpy_context, wait_until,
                                                        record_property) -> None:
    import rclpy
    from rclpy.parameter import Parameter
    from std_srvs.srv import Trigger

    from swarmdiff_msgs_py import topics
    from swarmdiff_planner.planner_node import PlannerNode
    from swarmdiff_planner.ros_cli import robot_names
    from swarmdiff_planner.scenario import load_scenario

    scenario = load_scenario(SCENARIO)
    robots = robot_names(scenario.n_robots)
    planner = PlannerNode(parameter_overrides=[
        Parameter("robots", Parameter.Type.STRING_ARRAY, robots),
        Parameter("scenario", Parameter.Type.STRING, str(SCENARIO)),
        Parameter("pose_timeout", Parameter.Type.DOUBLE, 1.0),
        Parameter("goal_wait", Parameter.Type.DOUBLE, GOAL_WAIT_S)])
    node = rclpy.create_node("planner_operator")
    op = Operator(node, scenario, robots)
    client = node.create_client(Trigger, topics.PLAN_SERVICE)
    rclpy_context.add_node(planner)
    rclpy_context.add_node(node)
    try:
        # A goal sent before the map is ready waits for it, however long the build takes
        # (the planning process's start, a compiled sampler's warm-up), not goal_wait.
        early, t_early = scenario.goals - [0.05, 0.0], time.monotonic()
        stamp_early = node.get_clock().now().nanoseconds
        op.send_goal(early)
        assert wait_until(lambda: op.ready and len(op.poses_t) > 10, 60.0), op.messages[-3:]
        assert time.monotonic() - t_early > GOAL_WAIT_S, "the map was ready too soon to tell"
        assert wait_until(lambda: op.ends_at(early, stamp_early) and planner._worker.idle,
                          60.0), op.messages[-5:]
        goals = scenario.goals
        second, third = goals - [0.1, 0.0], goals + [0.1, 0.0]  # other goal sets
        t0, stamp0 = time.monotonic(), node.get_clock().now().nanoseconds
        op.send_goal(goals)
        assert wait_until(lambda: not planner._worker.idle, 10.0), "the plan never started"
        op.send_goal(second)  # during the first plan: queued
        assert wait_until(lambda: op.noted("queued behind the running plan"), 10.0)
        op.send_goal(third)   # replaces the queued one: the latest wins
        assert wait_until(lambda: op.ends_at(third, stamp0) and planner._worker.idle, 90.0), \
            op.messages[-5:]
        t1 = time.monotonic()
        assert op.noted("replaced the queued one"), op.messages
        gap = op.max_gap(t0, t1)
        record_property("plans_s", t1 - t0)
        record_property("max_swarm_poses_gap_s", gap)
        assert gap < MAX_POSES_GAP_S, f"/swarm/poses paused {gap:.3f} s during plans"

        # The service answers at once and replans from the latest poses and goal.
        assert client.wait_for_service(timeout_sec=10.0)
        stamp1 = node.get_clock().now().nanoseconds
        future = client.call_async(Trigger.Request())
        assert wait_until(future.done, 10.0), "the service did not answer"
        assert future.result().success, future.result().message
        assert wait_until(lambda: op.ends_at(third, stamp1), 60.0), op.messages[-5:]
    finally:
        rclpy_context.remove_node(planner)
        rclpy_context.remove_node(node)
        planner.destroy_node()
        node.destroy_node()
