"""Bag replay: the committed recording `bags/maze_10_sim.mcap` (a `swarmdiff sim` of maze_10,
see bags/README.md) replayed into the nodes reproduces what they recorded.

(a) Planner: the recorded robot poses (the last of each robot before the goal) and the
recorded goal, published into a planner node with the recording's parameters (scenario
maze_10, seed 0), give the recorded GMM trajectory and the recorded /map. The plan is
deterministic for a seed; the tolerance only covers float32 in the message and BLAS
rounding across machines.

(b) Controller: one robot's recorded inputs (its mocap pose, its reference, /swarm/poses,
/map, /swarm/estop) fed into its controller in the recorded order, with the node's clock
set to each message's log time (the recorder's simulated clock, which follows the same
/clock as the controller's), give its recorded cmd_vel. Each recorded command is replayed
as a tick at its own log time L (the controller's clock when it ran the tick, to the 10 ms
of a /clock step: a tick runs late under load, 0-40 ms of simulated time in the committed
bag, and the controller reads its clock when it runs) after the inputs logged before L.
This is deterministic but not exact: whether the pose or the /swarm/poses message of the
tick's own 10 ms step had reached the controller is not recorded, and one such difference
changes a solve, which is held for two ticks, and now and then (a stall recovery or braking
that starts one solve earlier or later) the controller's state for a few seconds. So a
command matches within V_TOL and W_TOL, and most, not all, must match: measured on the
committed bag 87 % of 1328 ticks of robot_03 (80 % within 0.02 m/s and 0.1 rad/s, 90 %
within 0.1 m/s and 0.3 rad/s), median error 0.002 m/s.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.ros, pytest.mark.timeout(300)]

ROOT = Path(__file__).resolve().parents[2]
BAG = ROOT / "bags" / "maze_10_sim.mcap"
SCENARIO = ROOT / "params" / "scenarios" / "maze_10.yaml"
ROBOT = "robot_03"
GMM_ATOL = 1e-4  # [m] states, weights and times (float32 on the wire)
V_TOL, W_TOL = 0.05, 0.2  # [m/s], [rad/s]: one replayed command matches a recorded one
MATCHING = 0.8  # of the ticks (module docstring: 0.87 measured)
MEDIAN_V_ERROR = 0.01  # [m/s]


@pytest.fixture(scope="module")
def bag() -> Path:
    pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")
    if not BAG.is_file():
        pytest.fail(f"{BAG} missing: regenerate it with bags/regenerate.sh")
    return BAG


def _robots() -> list[str]:
    from swarmdiff_planner.ros_cli import robot_names
    from swarmdiff_planner.scenario import load_scenario

    return robot_names(load_scenario(SCENARIO).n_robots)


def test_planner_replay_reproduces_gmm_trajectory(bag, rclpy_context, wait_until) -> None:
    import rclpy
    from rclpy.parameter import Parameter

    from swarmdiff_msgs_py import messages as msgs
    from swarmdiff_msgs_py import topics
    from swarmdiff_planner.planner_node import PlannerNode
    from swarmdiff_planner.recording import iter_messages

    robots = _robots()
    poses: dict[str, object] = {}
    goal = recorded_gmm = recorded_map = None
    for topic, _log, msg in iter_messages(bag):
        if topic == topics.GOAL.name and goal is None:
            goal = msg
        elif topic.startswith("/vrpn_mocap/") and goal is None:
            poses[topic] = msg
        elif topic == topics.GMM_TRAJECTORY.name and recorded_gmm is None:
            recorded_gmm = msgs.GmmTrajectoryView.from_msg(msg)
        elif topic == topics.MAP.name and recorded_map is None:
            recorded_map = msg
    assert goal is not None and recorded_gmm is not None and recorded_map is not None
    starts = [msgs.PoseView.from_msg(poses[topics.MOCAP_POSE.topic(r)]).pose2d for r in robots]

    # Latched /map and GMM trajectories of planners from earlier tests (removed from the
    # executor, not destroyed) may still be delivered: keep only this planner's.
    born_ns = time.time_ns()
    planner = PlannerNode(parameter_overrides=[
        Parameter("robots", Parameter.Type.STRING_ARRAY, robots),
        Parameter("scenario", Parameter.Type.STRING, str(SCENARIO)),
        Parameter("seed", Parameter.Type.INTEGER, 0)])
    node = rclpy.create_node("replay_planner_inputs")
    got: dict[str, object] = {}
    lock = threading.Lock()
    pubs = [node.create_publisher(topics.MOCAP_POSE.message_class(), topics.MOCAP_POSE.topic(r),
                                  topics.MOCAP_POSE.qos.profile()) for r in robots]

    def mocap() -> None:  # the recorded positions, stamped now (fresh)
        now = node.get_clock().now().nanoseconds
        for pub, (x, y, yaw) in zip(pubs, starts, strict=True):
            pub.publish(msgs.PoseView.planar(now, x, y, yaw).to_msg())

    def keep(key: str):
        def on(msg) -> None:
            if msgs.stamp_to_ns(msg.header.stamp) >= born_ns:
                with lock:
                    got[key] = msg
        return on

    node.create_timer(0.02, mocap)
    node.create_subscription(topics.GMM_TRAJECTORY.message_class(), topics.GMM_TRAJECTORY.name,
                             keep("gmm"), topics.GMM_TRAJECTORY.qos.profile())
    node.create_subscription(topics.MAP.message_class(), topics.MAP.name, keep("map"),
                             topics.MAP.qos.profile())
    goal_pub = node.create_publisher(topics.GOAL.message_class(), topics.GOAL.name,
                                     topics.GOAL.qos.profile())
    rclpy_context.add_node(planner)
    rclpy_context.add_node(node)
    try:
        assert wait_until(lambda: planner.ready and len(planner._poses) == len(robots), 60.0)
        goal_pub.publish(goal)
        assert wait_until(lambda: "gmm" in got, 60.0), planner._status.message
        with lock:
            gmm = msgs.GmmTrajectoryView.from_msg(got["gmm"])
            grid = got.get("map")
        assert gmm.states.shape == recorded_gmm.states.shape
        np.testing.assert_allclose(gmm.weights, recorded_gmm.weights, atol=GMM_ATOL)
        np.testing.assert_allclose(gmm.times, recorded_gmm.times, atol=GMM_ATOL)
        np.testing.assert_allclose(gmm.states, recorded_gmm.states, atol=GMM_ATOL)
        assert grid is not None and list(grid.data) == list(recorded_map.data)
        assert grid.info.resolution == pytest.approx(recorded_map.info.resolution)
    finally:
        rclpy_context.remove_node(planner)
        rclpy_context.remove_node(node)
        planner._worker.stop()


class _Capture:
    """Stands in for the cmd_vel publisher: keeps the last command."""

    last: tuple[float, float] | None = None

    def publish(self, msg) -> None:
        self.last = (msg.linear.x, msg.angular.z)


def replay_controller(bag: Path, robot: str) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(recorded (K, 2), replayed (K, 2) commands, replayed states) of `robot`, one row per
    recorded cmd_vel, from its recorded inputs (module docstring)."""
    from rclpy.parameter import Parameter
    from rclpy.serialization import deserialize_message
    from rclpy.time import Time

    from swarmdiff_controller.controller_node import ControllerNode
    from swarmdiff_msgs_py import messages as msgs
    from swarmdiff_msgs_py import topics
    from swarmdiff_planner.recording import iter_raw, read_channels

    robots = _robots()
    ctl = ControllerNode(parameter_overrides=[
        Parameter("robots", Parameter.Type.STRING_ARRAY, [robot]),
        Parameter("swarm", Parameter.Type.STRING_ARRAY, robots),
        Parameter("use_sim_time", Parameter.Type.BOOL, True)])
    try:
        state = ctl._robots[0]
        state.pub = capture = _Capture()
        inputs = {topics.MOCAP_POSE.topic(robot): lambda m: ctl._on_pose(state, m),
                  topics.REFERENCE.topic(robot): lambda m: ctl._on_reference(state, m),
                  topics.SWARM_POSES.name: ctl._on_swarm, topics.MAP.name: ctl._on_map,
                  topics.ESTOP.name: ctl._on_estop}
        cmd_topic = topics.CMD_VEL.topic(robot)
        # The controller subscribes to these raw: it gets the recorded bytes.
        raw = {topics.REFERENCE.topic(robot), topics.SWARM_POSES.name}
        classes = {t: topics.message_class(name) for t, (name, _) in read_channels(bag).items()}
        # (time ns, 0 tick | 1 input, order, topic, message): a tick at L before the inputs
        # logged at L (module docstring).
        events = [(log, int(topic != cmd_topic), k, topic,
                   data if topic in raw else deserialize_message(data, classes[topic]))
                  for k, (topic, log, data) in enumerate(iter_raw(bag, [*inputs, cmd_topic]))]
        events.sort(key=lambda e: e[:3])
        clock = ctl.get_clock()
        recorded, replayed, states = [], [], []
        for t, kind, _k, topic, msg in events:
            clock.set_ros_time_override(Time(nanoseconds=int(t)))
            if kind == 1:
                inputs[topic](msg)
                continue
            ctl._tick()
            recorded.append(msgs.twist_from_msg(msg))
            replayed.append(capture.last)
            states.append(state.state)
        return np.array(recorded), np.array(replayed), states
    finally:
        ctl.destroy_node()


def test_controller_replay_reproduces_cmd_vel(bag, rclpy_context, record_property) -> None:
    recorded, replayed, states = replay_controller(bag, ROBOT)
    assert len(recorded) > 100
    moving = np.abs(recorded).sum(axis=1) > 0
    assert moving.sum() > 50, "the robot never moved in the recording"
    match = (np.abs(recorded[:, 0] - replayed[:, 0]) <= V_TOL) & (
        np.abs(recorded[:, 1] - replayed[:, 1]) <= W_TOL)
    record_property("ticks", len(recorded))
    record_property("matching", float(match.mean()))
    record_property("matching_while_moving", float(match[moving].mean()))
    median_v = float(np.median(np.abs(recorded[:, 0] - replayed[:, 0])))
    record_property("median_v_error", median_v)
    assert median_v <= MEDIAN_V_ERROR, f"median speed error {median_v:.4f} m/s"
    # The safe stops agree exactly: zero where the recording is zero before the reference
    # starts (e-stop, no reference, waiting for it).
    first_move = int(np.argmax(moving))
    assert not np.any(replayed[:first_move]), "replay moved before the recording did"
    assert match.mean() >= MATCHING, (
        f"{match.mean():.2%} of {len(match)} commands match (while moving "
        f"{match[moving].mean():.2%}); first mismatch at tick "
        f"{int(np.argmin(match))}: recorded {recorded[np.argmin(match)]}, replayed "
        f"{replayed[np.argmin(match)]} ({states[int(np.argmin(match))]})")
