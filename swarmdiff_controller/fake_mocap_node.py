"""Fake motion capture (`swarmdiff-fake-mocap`): the robots' firmware and the mocap system in
one loopback simulator.

Each robot's `/<robot>/cmd_vel` (Twist, Wheeltec semantics) drives its kinematic model
(`swarmdiff_controller.kinematics`); the poses go out exactly as vrpn_mocap sends them:
geometry_msgs/PoseStamped on `mocap_topic`, frame `world`, sensor QoS, at `rate`, so no
subscriber can tell it from the real system. Optional Gaussian noise, random dropout and a
fixed latency make it less perfect. With `use_sim_time` this node is the clock: it publishes
`/clock`, advancing `1 / rate` seconds of simulated time per step at `rate_factor` times
real time, so a slow machine runs the same simulation, only slower. A robot keeps executing
its last command until a new one arrives, as the firmware does.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from swarmdiff_controller.kinematics import initial_states, make_model
from swarmdiff_msgs_py import messages as msgs
from swarmdiff_msgs_py import topics
from swarmdiff_msgs_py.nodes import declare, param, run
from swarmdiff_planner.robots import load_robot_spec
from swarmdiff_planner.scenario import load_scenario


@dataclass(frozen=True)
class FakeMocapParameters:
    """Parameters of the fake mocap node (params/fake_mocap.yaml)."""

    robots: list[str] = param([], "robot names, in the order of the start positions")
    scenario: str = param("", "scenario YAML whose start positions and robot model to use")
    initial_poses: list[float] = param(
        [], "x [m], y [m], yaw [rad] per robot; overrides the scenario's starts"
    )
    initial_yaw: list[float] = param(
        [0.0], "yaw [rad] at the scenario's starts: one value for all robots or one per robot"
    )
    robot_model: str = param("", "robot model (params/robots/); empty: the scenario's")
    mocap_topic: str = param(topics.MOCAP_POSE.name, "pose topic pattern, {robot} is replaced")
    frame_id: str = param(msgs.WORLD_FRAME, "frame of the poses")
    rate: float = param(100.0, "pose rate and integration rate [Hz]")
    position_noise: float = param(0.0, "standard deviation of the position noise [m]")
    yaw_noise: float = param(0.0, "standard deviation of the yaw noise [rad]")
    dropout: float = param(0.0, "probability that a pose is not sent")
    latency: float = param(0.0, "delay [s] between measuring and sending a pose")
    rate_factor: float = param(1.0, "simulated seconds per real second (with use_sim_time)")
    seed: int = param(0, "seed of the noise and dropout")


class FakeMocapNode(Node):
    """Integrates cmd_vel into poses and publishes them like vrpn_mocap (module docstring)."""

    def __init__(self, **kwargs) -> None:
        super().__init__("fake_mocap", **kwargs)
        self.p = p = declare(self, FakeMocapParameters)
        poses, spec = self._initial(p)
        self._model = make_model(spec)
        self._states = initial_states(poses)
        self._commands = np.zeros((len(p.robots), 2))
        self._rng = np.random.default_rng(p.seed)
        self._queue: deque[tuple[int, list[tuple[int, object]]]] = deque()
        self._dt = 1.0 / p.rate
        self._sim = bool(self.get_parameter("use_sim_time").value)
        self._sim_ns = 0
        self._last_ns: int | None = None
        self._pubs = [
            self.create_publisher(
                topics.MOCAP_POSE.message_class(),
                p.mocap_topic.format(robot=r),
                topics.MOCAP_POSE.qos.profile(),
            )
            for r in p.robots
        ]
        for i, robot in enumerate(p.robots):
            self.create_subscription(
                topics.CMD_VEL.message_class(),
                topics.CMD_VEL.topic(robot),
                lambda msg, i=i: self._on_cmd(i, msg),
                topics.CMD_VEL.qos.profile(),
            )
        if self._sim:
            self._pub_clock = self.create_publisher(
                topics.CLOCK.message_class(), topics.CLOCK.name, topics.CLOCK.qos.profile()
            )
            # The clock source cannot wait on its own clock: step on the steady clock.
            self.create_timer(
                self._dt / p.rate_factor, self._step, clock=Clock(clock_type=ClockType.STEADY_TIME)
            )
        else:
            self.create_timer(self._dt, self._step)
        self.get_logger().info(
            f"{len(p.robots)} robots ({spec.name}) at {p.rate:g} Hz"
            + (f", sim time x{p.rate_factor:g}" if self._sim else "")
        )

    @staticmethod
    def _initial(p: FakeMocapParameters):
        """(N, 3) start poses and the robot model."""
        if not p.robots:
            raise ValueError("parameter robots: empty; name every robot")
        scenario = load_scenario(p.scenario) if p.scenario else None
        if p.robot_model:
            spec = load_robot_spec(p.robot_model)
        elif scenario is not None:
            spec = scenario.robot
        else:
            raise ValueError("parameters scenario and robot_model: one is needed")
        n = len(p.robots)
        if p.initial_poses:
            if len(p.initial_poses) != 3 * n:
                raise ValueError(
                    f"parameter initial_poses: {len(p.initial_poses)} values for "
                    f"{n} robots (x, y, yaw each)"
                )
            return np.asarray(p.initial_poses, dtype=np.float64).reshape(n, 3), spec
        if scenario is None:
            raise ValueError("parameters scenario and initial_poses: one is needed")
        if scenario.n_robots != n:
            raise ValueError(
                f"parameter robots: {n} names for the scenario's {scenario.n_robots} robots"
            )
        if len(p.initial_yaw) not in (1, n):
            raise ValueError(f"parameter initial_yaw: {len(p.initial_yaw)} values for {n} robots")
        yaw = np.broadcast_to(np.asarray(p.initial_yaw, dtype=np.float64), (n,))
        return np.column_stack([scenario.starts, yaw]), spec

    def _on_cmd(self, i: int, msg) -> None:
        v, w = msgs.twist_from_msg(msg)
        if np.isfinite(v) and np.isfinite(w):
            self._commands[i] = v, w

    def _step(self) -> None:
        p = self.p
        if self._sim:
            self._sim_ns += int(round(self._dt * msgs.NS_PER_S))
            now, dt = self._sim_ns, self._dt
            self._pub_clock.publish(msgs.clock_to_msg(now))
        else:
            now = self.get_clock().now().nanoseconds
            dt = self._dt if self._last_ns is None else (now - self._last_ns) / msgs.NS_PER_S
            self._last_ns = now
        self._states = self._model.step(self._states, self._commands, dt)
        n = len(p.robots)
        measured = (
            self._states[:, :3]
            + np.column_stack(
                [
                    self._rng.normal(0.0, p.position_noise, (n, 2)),
                    self._rng.normal(0.0, p.yaw_noise, n),
                ]
            )
            if (p.position_noise or p.yaw_noise)
            else self._states[:, :3]
        )
        sent = self._rng.random(n) >= p.dropout if p.dropout else np.ones(n, dtype=bool)
        batch = [
            (i, msgs.PoseView.planar(now, x, y, yaw, p.frame_id).to_msg())
            for i, (x, y, yaw) in enumerate(measured.tolist())
            if sent[i]
        ]
        self._queue.append((now + int(p.latency * msgs.NS_PER_S), batch))
        while self._queue and self._queue[0][0] <= now:
            for i, msg in self._queue.popleft()[1]:
                self._pubs[i].publish(msg)


def main(argv: list[str] | None = None) -> int:
    """Console script `swarmdiff-fake-mocap`."""
    return run(FakeMocapNode, argv=argv)


if __name__ == "__main__":
    raise SystemExit(main())
