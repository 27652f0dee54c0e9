"""Controller node faults: a robot's mocap cut -> its cmd_vel is zero within 0.3 s while the
other robot goes on; a NaN pose stops it; the e-stop stops every robot; `/swarm/poses` cut
(no planner, neighbours unknown) stops every robot; a malformed reference stops its robot,
and so does a robot's controller step that raises, the other going on; fresh data resumes.

The controller node runs in this process (two robots in one node), driven by a test node
that plays mocap, planner (reference, /swarm/poses) and operator (e-stop).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

pytestmark = [pytest.mark.ros, pytest.mark.timeout(120)]

ROBOTS = ["r1", "r2"]
STARTS = np.array([[1.0, 1.0], [1.0, 3.0]])
POSE_TIMEOUT = 0.2  # s; the controller ticks at 20 Hz, so a cut shows within 0.25 s


class Driver:
    """Publishes poses (50 Hz), references and /swarm/poses; records every cmd_vel."""

    def __init__(self, node) -> None:
        from swarmdiff_msgs_py import messages as msgs
        from swarmdiff_msgs_py import topics

        self.node, self.msgs, self.topics = node, msgs, topics
        self.cut: set[str] = set()
        self.nan: set[str] = set()
        self.swarm_cut = False
        self.commands: dict[str, list[tuple[float, float]]] = {r: [] for r in ROBOTS}
        self.lock = threading.Lock()
        self.refs: dict[str, object] = {}
        pub = node.create_publisher
        self.pose_pubs = {r: pub(topics.MOCAP_POSE.message_class(), topics.MOCAP_POSE.topic(r),
                                 topics.MOCAP_POSE.qos.profile()) for r in ROBOTS}
        self.swarm_pub = pub(topics.SWARM_POSES.message_class(), topics.SWARM_POSES.name,
                             topics.SWARM_POSES.qos.profile())
        self.estop_pub = pub(topics.ESTOP.message_class(), topics.ESTOP.name,
                             topics.ESTOP.qos.profile())
        now = node.get_clock().now().nanoseconds
        times = np.linspace(0.0, 20.0, 64)
        for i, r in enumerate(ROBOTS):  # straight east at 0.2 m/s, starting now
            path = STARTS[i] + np.outer(0.2 * times, [1.0, 0.0])
            ref = pub(topics.REFERENCE.message_class(), topics.REFERENCE.topic(r),
                      topics.REFERENCE.qos.profile())
            ref.publish(msgs.ReferenceView.from_times(now, now, times, path).to_msg())
            self.refs[r] = ref  # keeps the latched publisher alive
            node.create_subscription(topics.CMD_VEL.message_class(), topics.CMD_VEL.topic(r),
                                     lambda m, r=r: self._on_cmd(r, m),
                                     topics.CMD_VEL.qos.profile())
        node.create_timer(0.02, self._publish)

    def _publish(self) -> None:
        now = self.node.get_clock().now().nanoseconds
        for i, r in enumerate(ROBOTS):
            if r in self.cut:
                continue
            x, y = (np.nan, np.nan) if r in self.nan else STARTS[i]
            self.pose_pubs[r].publish(self.msgs.PoseView.planar(now, x, y, 0.0).to_msg())
        if self.swarm_cut:
            return
        poses = np.column_stack([STARTS, np.zeros(2)])
        self.swarm_pub.publish(self.msgs.SwarmPosesView(now, "world", poses).to_msg())

    def _on_cmd(self, robot: str, msg) -> None:
        with self.lock:
            self.commands[robot].append((time.monotonic(), msg.linear.x))

    def last(self, robot: str) -> tuple[float, float]:
        with self.lock:
            return self.commands[robot][-1] if self.commands[robot] else (0.0, 0.0)

    def moving(self, robot: str) -> bool:
        return self.last(robot)[1] > 0.01

    def after(self, robot: str, t0: float) -> list[float]:
        """Speeds commanded to robot since t0."""
        with self.lock:
            return [v for t, v in self.commands[robot] if t >= t0]

    def stopped_since(self, robot: str, t0: float) -> float | None:
        """When the first zero command after t0 arrived (None: not yet)."""
        with self.lock:
            for t, v in self.commands[robot]:
                if t >= t0 and v == 0.0:
                    return t
        return None

    def estop(self, on: bool) -> None:
        self.estop_pub.publish(self.topics.ESTOP.message_class()(data=on))


def test_mocap_cut_nan_and_estop_stop_robots(rclpy_context, wait_until,
                                             record_property) -> None:
    import rclpy
    from rclpy.parameter import Parameter

    from swarmdiff_controller.controller_node import ControllerNode

    controller = ControllerNode(parameter_overrides=[
        Parameter("robots", Parameter.Type.STRING_ARRAY, ROBOTS),
        Parameter("robot_model", Parameter.Type.STRING, "point"),
        Parameter("pose_timeout", Parameter.Type.DOUBLE, POSE_TIMEOUT),
        Parameter("neighbours_timeout", Parameter.Type.DOUBLE, POSE_TIMEOUT)])
    node = rclpy.create_node("fault_driver")
    driver = Driver(node)
    rclpy_context.add_node(controller)
    rclpy_context.add_node(node)
    try:
        driver.estop(False)
        assert wait_until(lambda: driver.moving("r1") and driver.moving("r2"), 30.0), \
            "robots never commanded to move"

        t_cut = time.monotonic()
        driver.cut.add("r1")
        assert wait_until(lambda: driver.stopped_since("r1", t_cut) is not None, 5.0)
        t_zero = driver.stopped_since("r1", t_cut)
        record_property("cut_to_zero_s", t_zero - t_cut)
        assert t_zero - t_cut <= 0.3, f"r1 stopped {t_zero - t_cut:.3f} s after the cut"
        assert wait_until(lambda: len(driver.after("r1", t_zero)) >= 5, 5.0)
        assert not any(driver.after("r1", t_zero)), "r1 must stay stopped while cut"
        assert min(driver.after("r2", t_zero)) > 0.0, "r2 must go on"

        driver.cut.discard("r1")  # fresh data returns: r1 resumes by itself
        assert wait_until(lambda: driver.moving("r1"), 10.0), "r1 did not resume"

        t_nan = time.monotonic()
        driver.nan.add("r2")
        assert wait_until(lambda: driver.stopped_since("r2", t_nan) is not None, 1.0)
        driver.nan.discard("r2")
        assert wait_until(lambda: driver.moving("r2"), 10.0), "r2 did not resume"

        t_stop = time.monotonic()
        driver.estop(True)
        assert wait_until(lambda: all(driver.stopped_since(r, t_stop) for r in ROBOTS), 1.0)
        t_held = max(driver.stopped_since(r, t_stop) for r in ROBOTS)
        record_property("estop_to_zero_s", t_held - t_stop)
        assert wait_until(lambda: all(len(driver.after(r, t_held)) >= 5 for r in ROBOTS), 5.0)
        assert not any(v for r in ROBOTS for v in driver.after(r, t_held)), \
            "e-stop must hold every robot"
        driver.estop(False)
        assert wait_until(lambda: driver.moving("r1") and driver.moving("r2"), 10.0)

        t_swarm = time.monotonic()
        driver.swarm_cut = True
        assert wait_until(lambda: all(driver.stopped_since(r, t_swarm) for r in ROBOTS), 5.0)
        t_late = max(driver.stopped_since(r, t_swarm) for r in ROBOTS)
        record_property("swarm_cut_to_zero_s", t_late - t_swarm)
        assert t_late - t_swarm <= 0.3, f"stopped {t_late - t_swarm:.3f} s after the cut"
        assert [r.state for r in controller._robots] == ["neighbours stale"] * 2
        driver.swarm_cut = False
        assert wait_until(lambda: driver.moving("r1") and driver.moving("r2"), 10.0)

        # A robot whose controller step raises stops; the node's other robot goes on.
        class Broken:
            def reset(self) -> None:
                pass

            def step(self, *_args):
                raise RuntimeError("solver crashed")

        robot, mpc = controller._robots[0], controller._robots[0].mpc
        t_err = time.monotonic()
        robot.mpc = Broken()
        assert wait_until(lambda: driver.stopped_since("r1", t_err) is not None, 5.0)
        t_zero = driver.stopped_since("r1", t_err)
        assert wait_until(lambda: len(driver.after("r1", t_zero)) >= 5, 5.0)
        assert not any(driver.after("r1", t_zero)), "r1 must stay stopped while it fails"
        assert min(driver.after("r2", t_zero)) > 0.0, "r2 must go on"
        assert robot.state == "controller error"
        robot.mpc = mpc
        assert wait_until(lambda: driver.moving("r1"), 10.0), "r1 did not resume"

        # A malformed reference (truncated bytes) stops its robot; the other goes on.
        t_bad = time.monotonic()
        now = node.get_clock().now().nanoseconds
        good = driver.msgs.ReferenceView.from_times(
            now, now, np.linspace(0.0, 20.0, 64),
            STARTS[0] + np.outer(0.2 * np.linspace(0.0, 20.0, 64), [1.0, 0.0])).to_cdr()
        driver.refs["r1"].publish(good[:-20])
        assert wait_until(lambda: driver.stopped_since("r1", t_bad) is not None, 1.0)
        t_zero = driver.stopped_since("r1", t_bad)
        assert wait_until(lambda: len(driver.after("r1", t_zero)) >= 5, 5.0)
        assert not any(driver.after("r1", t_zero)), "r1 must stay stopped without a reference"
        assert min(driver.after("r2", t_zero)) > 0.0, "r2 must go on"
        driver.refs["r1"].publish(good)
        assert wait_until(lambda: driver.moving("r1"), 10.0), "r1 did not resume"
    finally:
        # Destroyed with the context: destroying under a spinning executor races its wait.
        rclpy_context.remove_node(controller)
        rclpy_context.remove_node(node)
