"""The controller node (`swarmdiff-controller`): MPC + ORCA tracking of each robot's reference.

One node hosts one robot (in its namespace, `robots: []`) or several (`robots: [a, b, ...]`,
one process for a whole simulated swarm). The node ticks at a fixed `rate` and publishes
every hosted robot's `/<robot>/cmd_vel` each tick. Every `mpc_dt` (the MPC's step, as in
the batch simulator; the robots' solves staggered over the ticks) a robot gets one
`MpcController.step` from its own mocap pose (full rate, sensor QoS), its reference window
at `mpc_dt` steps from its reference clock, its neighbours (`/swarm/poses` in `swarm`
order, velocities by differencing consecutive messages) and the map's obstacles (`/map`
as rectangles, plus the map's border as walls); between solves the command is held. The
pose is moved on by its age (its stamp to now) with the command in force before a solve.

Reference clock (the simulator's `advance_clocks`): each robot follows its reference
(`/<robot>/reference`, Path with absolute stamps) on its own clock, which starts at the
reference's time and runs at full rate while the robot keeps up, slows to a stop when it is
held back, and rejoins when it was pushed off: a robot in a jam waits on its reference
instead of being pulled along a chord of it through the maze.

Safe state: zero velocity whenever the e-stop (`/swarm/estop`) is set, the pose is older
than `pose_timeout` (by its stamp: mocap and controller clocks must agree) or not finite,
`/swarm/poses` is older than `neighbours_timeout` (the neighbours unknown: the planner
gone), there is no usable reference (none yet, not finite, or it has not started), or the
MPC brakes, and for a robot whose step raised (logged; the node's other robots go on);
the checks run every tick, the controller is reset and resumes by itself when fresh
data returns. A robot whose reference clock has reached the end and that is within
`arrival_tolerance` of its last point has arrived and stops; it holds its goal actively
again (as in the simulator) while a moving neighbour is within `wake_range` or when it was
pushed out of the tolerance. Per-robot state, arrival and step times
(since start: median, p99) go to `/diagnostics` once a second.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from rclpy.node import Node

from swarmdiff_controller.kinematics import dead_reckoned
from swarmdiff_controller.mpc import MpcConfig, MpcController
from swarmdiff_controller.polytope import ObstacleEdges
from swarmdiff_controller.simulator import SimConfig, advance_clocks, reference_windows
from swarmdiff_msgs_py import messages as msgs
from swarmdiff_msgs_py import topics
from swarmdiff_msgs_py.nodes import declare, param, run
from swarmdiff_planner.geometry import Obstacles
from swarmdiff_planner.metrics import walled
from swarmdiff_planner.robots import load_robot_spec

DIAGNOSTIC_PREFIX = "swarmdiff_controller"
# Stops that need a person (a robot the mocap lost, no planner): ERROR; other stops WARN.
ERROR_STATES = ("pose stale", "pose not finite", "neighbours stale", "controller error")
_KEEP = 100_000  # step and tick times kept for the run's statistics (over 80 min at 20 Hz)
MOVING_SPEED = 0.05  # [m/s] a neighbour faster than this is on its way (wakes arrived robots)


@dataclass(frozen=True)
class ControllerParameters:
    """Parameters of the controller node (params/controller.yaml)."""

    robots: list[str] = param([], "robots hosted by this node; empty: the node's namespace")
    swarm: list[str] = param([], "every robot, in /swarm/poses order; empty: robots")
    robot_model: str = param("wheeltec_r550", "robot model (params/robots/)")
    mocap_topic: str = param(topics.MOCAP_POSE.name, "pose topic pattern, {robot} is replaced")
    rate: float = param(20.0, "control rate [Hz]: cmd_vel and the safety checks")
    mpc_dt: float = param(0.1, "MPC prediction step and solve period [s] (the batch "
                          "simulator's control period); commands held between solves")
    horizon: int = param(12, "MPC prediction steps")
    pose_timeout: float = param(0.3, "a pose older than this [s] means zero velocity")
    neighbours_timeout: float = param(0.5, "/swarm/poses older than this [s] (neighbours "
                                      "unknown) means zero velocity")
    arrival_tolerance: float = param(
        0.1,
        "distance [m] to the last reference point that "
        "counts as arrived once the reference has ended",
    )
    safety_margin: float = param(0.05, "added to the robot radius for ORCA and obstacles [m]")
    wake_range: float = param(1.5, "an arrived robot holds its goal actively while a moving "
                              "neighbour is this close [m]")


@dataclass
class _Robot:
    """One hosted robot's inputs and controller."""

    name: str
    index: int  # row in /swarm/poses
    mpc: MpcController
    pub: object
    pose: object | None = None  # latest PoseStamped
    pose_ns: int = 0  # when it was measured (node clock)
    reference: msgs.ReferenceView | None = None
    clock: float | None = None  # reference clock [s from the reference's first stamp]
    arrived: bool = False
    state: str = "no pose yet"
    active: bool = False  # the MPC ran last solve (a restart resets it)
    command: tuple[float, float] = (0.0, 0.0)  # held between solves
    solve_ns: int | None = None  # when the MPC last ran (node clock; None: stopped)
    clock_ns: int | None = None  # when the reference clock last advanced
    step_ms: deque[float] = field(default_factory=lambda: deque(maxlen=_KEEP))


class ControllerNode(Node):
    """Thin shell around `MpcController` (see module docstring)."""

    def __init__(self, **kwargs) -> None:
        super().__init__("controller", **kwargs)
        self.p = p = declare(self, ControllerParameters)
        names = p.robots or [self.get_namespace().strip("/").split("/")[-1]]
        if not names[0]:
            raise ValueError("parameter robots: empty and the node has no namespace")
        swarm = p.swarm or names
        missing = [r for r in names if r not in swarm]
        if missing:
            raise ValueError(f"parameter swarm: does not list {', '.join(missing)}")
        spec = load_robot_spec(p.robot_model)
        if p.rate <= 0 or p.mpc_dt <= 0:
            raise ValueError(f"parameters rate and mpc_dt: must be positive, got {p.rate}, "
                             f"{p.mpc_dt}")
        self._period = 1.0 / p.rate
        config = MpcConfig.for_robot(
            spec, dt=p.mpc_dt, horizon=p.horizon, safety_margin=p.safety_margin
        )
        self._clock_config = SimConfig(dt=p.mpc_dt)
        self._mpc_ns = int(round(p.mpc_dt * msgs.NS_PER_S))
        self._period_ns = int(round(self._period * msgs.NS_PER_S))
        self._robots = [
            _Robot(
                r,
                swarm.index(r),
                MpcController(spec, config),
                self.create_publisher(
                    topics.CMD_VEL.message_class(),
                    topics.CMD_VEL.topic(r),
                    topics.CMD_VEL.qos.profile(),
                ),
            )
            for r in names
        ]
        self._swarm = len(swarm)
        self._neighbours = np.full((self._swarm, 4), np.nan)  # [x, y, vx, vy]
        self._last_swarm: tuple[int, np.ndarray] | None = None
        self._swarm_ns: int | None = None  # when the neighbours were last known (as pose_ns)
        self._edges: ObstacleEdges | None = None
        self._estop = False
        self._tick_ms: deque[float] = deque(maxlen=_KEEP)

        for robot in self._robots:
            self.create_subscription(
                topics.MOCAP_POSE.message_class(),
                p.mocap_topic.format(robot=robot.name),
                lambda msg, r=robot: self._on_pose(r, msg),
                topics.MOCAP_POSE.qos.profile(),
            )
            self.create_subscription(
                topics.REFERENCE.message_class(),
                topics.REFERENCE.topic(robot.name),
                lambda data, r=robot: self._on_reference(r, data),
                topics.REFERENCE.qos.profile(),
                raw=True,  # read by numpy (cdr.py): rclpy's Path of 400 poses costs ~7 ms
            )
        sub = self.create_subscription
        sub(
            topics.SWARM_POSES.message_class(),
            topics.SWARM_POSES.name,
            self._on_swarm,
            topics.SWARM_POSES.qos.profile(),
            raw=True,
        )
        sub(topics.MAP.message_class(), topics.MAP.name, self._on_map, topics.MAP.qos.profile())
        sub(
            topics.ESTOP.message_class(),
            topics.ESTOP.name,
            self._on_estop,
            topics.ESTOP.qos.profile(),
        )
        self._pub_diag = self.create_publisher(
            topics.DIAGNOSTICS.message_class(),
            topics.DIAGNOSTICS.name,
            topics.DIAGNOSTICS.qos.profile(),
        )
        self.create_timer(self._period, self._tick)
        self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info(f"controlling {', '.join(names)} ({spec.name}) at {p.rate:g} Hz")

    # ------------------------------------------------------------------ inputs

    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def _on_pose(self, robot: _Robot, msg) -> None:
        # A pose's age counts from its stamp (or from its arrival, if that is earlier): one
        # that waited in a queue is as old as it is (mocap and controller clocks in sync).
        robot.pose, robot.pose_ns = msg, min(self._now_ns(), msgs.stamp_to_ns(msg.header.stamp))

    def _on_reference(self, robot: _Robot, data: bytes) -> None:
        try:
            ref = msgs.ReferenceView.from_cdr(data)
            ok = (
                len(ref.stamps_ns) >= 2
                and np.all(np.isfinite(ref.positions))
                and np.all(np.diff(ref.stamps_ns) > 0)
            )
            why = "" if ok else "fewer than 2 poses, non-finite or non-increasing stamps"
        except ValueError as exc:
            ref, why = None, str(exc)
        if why:
            self.get_logger().error(f"{robot.name}: reference rejected ({why}); stopping")
        robot.reference = None if why else ref
        robot.clock = robot.clock_ns = None
        robot.arrived = False

    def _on_swarm(self, data: bytes) -> None:
        try:
            view = msgs.SwarmPosesView.from_cdr(data)
        except ValueError as exc:
            self.get_logger().error(f"/swarm/poses ignored: {exc}", throttle_duration_sec=5)
            return
        if len(view.poses) != self._swarm:
            self.get_logger().error(
                f"/swarm/poses has {len(view.poses)} poses for a swarm of "
                f"{self._swarm}; neighbours ignored",
                throttle_duration_sec=5,
            )
            return
        pos = view.positions
        velocity = np.zeros_like(pos)
        if self._last_swarm is not None and view.stamp_ns > self._last_swarm[0]:
            dt = (view.stamp_ns - self._last_swarm[0]) / msgs.NS_PER_S
            velocity = (pos - self._last_swarm[1]) / dt  # NaN where either pose is unknown
        self._last_swarm = (view.stamp_ns, pos)
        self._neighbours = np.column_stack([pos, velocity])
        self._swarm_ns = min(self._now_ns(), view.stamp_ns)

    def _on_map(self, msg) -> None:
        try:
            grid = msgs.MapView.from_msg(msg)
            boxes = grid.occupied_rectangles()
        except ValueError as exc:
            self.get_logger().error(f"map rejected: {exc}; keeping the previous one")
            return
        frame = walled(Obstacles([]), grid.bounds).vertices  # the map's border as walls
        self._edges = ObstacleEdges.from_vertices(boxes + frame)

    def _on_estop(self, msg) -> None:
        self._estop = bool(msg.data)
        self.get_logger().warning(f"e-stop {'SET' if self._estop else 'released'}")

    # ------------------------------------------------------------------ control

    def _tick(self) -> None:
        t0 = time.perf_counter()
        now = self._now_ns()
        for robot in self._robots:
            try:
                v, w = self.command(robot, now)
            except Exception as exc:  # noqa: BLE001 - one robot's fault must not stop the rest
                self.get_logger().error(f"{robot.name}: controller step failed "
                                        f"({type(exc).__name__}: {exc}); stopping",
                                        throttle_duration_sec=5)
                v, w = self._stop(robot, "controller error")
            robot.pub.publish(msgs.twist_to_msg(v, w))
        self._tick_ms.append(1e3 * (time.perf_counter() - t0))

    def _solve_due(self, robot: _Robot, now: int) -> bool:
        """Every mpc_dt (half a tick early at most)."""
        return robot.solve_ns is None or now - robot.solve_ns >= self._mpc_ns - self._period_ns // 2

    def command(self, robot: _Robot, now: int) -> tuple[float, float]:
        """(v, w) for one robot at node time `now` [ns]; zero and a reason in robot.state
        for every safe stop. Called by the tick (public for replaying recorded inputs)."""
        pose = None if robot.pose is None else msgs.PoseView.from_msg(robot.pose).pose2d
        ref = robot.reference
        reason = ""
        if self._estop:
            reason = "e-stop"
        elif pose is None:
            reason = "no pose yet"
        elif now - robot.pose_ns > self.p.pose_timeout * msgs.NS_PER_S:
            reason = "pose stale"
        elif not np.all(np.isfinite(pose)):
            reason = "pose not finite"
        elif (self._swarm_ns is None
              or now - self._swarm_ns > self.p.neighbours_timeout * msgs.NS_PER_S):
            reason = "neighbours stale"
        elif ref is None:
            reason = "no reference"
        elif now < ref.stamps_ns[0]:
            reason = "waiting for the reference to start"
        elif robot.arrived and not self._awake(robot, pose, ref):
            reason = "arrived"
        if reason:
            return self._stop(robot, reason)
        if robot.active and not self._solve_due(robot, now):
            return robot.command  # held between solves
        # The pose is as old as its stamp (mocap latency, dropped poses): move it on to now
        # with the command in force, since the MPC plans (and checks its step) from now.
        pose = dead_reckoned(pose, *robot.command, (now - robot.pose_ns) / msgs.NS_PER_S)
        times = ref.times_from(int(ref.stamps_ns[0]))  # seconds of the reference
        if robot.clock is None:  # a new reference: its clock starts at the time of now
            robot.clock = float(np.clip((now - ref.stamps_ns[0]) / msgs.NS_PER_S, 0.0,
                                        times[-1]))
        if (
            not robot.arrived
            and robot.clock >= times[-1]
            and np.hypot(*(pose[:2] - ref.positions[-1])) <= self.p.arrival_tolerance
        ):
            robot.arrived = True
            return self._stop(robot, "arrived")
        if not robot.active:
            robot.mpc.reset()
        window = reference_windows(
            ref.positions[None], times, robot.clock, self.p.mpc_dt, self.p.horizon + 1
        )[0]
        others = np.delete(self._neighbours, robot.index, axis=0)
        out = robot.mpc.step(pose, window, others, self._edges)
        elapsed = self.p.mpc_dt if robot.clock_ns is None else float(np.clip(
            (now - robot.clock_ns) / msgs.NS_PER_S, self._period, 5.0 * self.p.mpc_dt))
        robot.clock_ns = now
        # The first solve after a stop brings robot i's next one i ticks (mod the ticks per
        # solve) earlier: the hosted robots' solves are staggered over the ticks.
        ticks = max(int(round(self._mpc_ns / self._period_ns)), 1)
        robot.solve_ns = now - (robot.index % ticks if robot.solve_ns is None else 0) * \
            self._period_ns
        config = dataclasses.replace(self._clock_config, dt=elapsed)
        robot.clock = float(advance_clocks(np.array([robot.clock]), pose[None, :2],
                                           ref.positions[None], times, config)[0])
        robot.step_ms.append(1e3 * out.diagnostics.step_time_s)
        robot.active = not out.diagnostics.braking
        robot.state = (
            f"braking ({out.diagnostics.status})" if out.diagnostics.braking
            else ("holding its goal" if robot.arrived else "tracking")
        )
        robot.command = (out.command.v, out.command.w)
        return robot.command

    def _awake(self, robot: _Robot, pose: np.ndarray, ref: msgs.ReferenceView) -> bool:
        """An arrived robot holds its goal actively while a moving neighbour is within
        wake_range or when it was pushed off its goal (the simulator's rule)."""
        tol = self.p.arrival_tolerance
        if np.hypot(*(pose[:2] - ref.positions[-1])) > tol:
            return True
        others = np.delete(self._neighbours, robot.index, axis=0)
        near = np.hypot(*(others[:, :2] - pose[:2]).T) <= self.p.wake_range
        moving = np.hypot(others[:, 2], others[:, 3]) > MOVING_SPEED
        return bool(np.any(near & moving))  # NaN rows compare False

    @staticmethod
    def _stop(robot: _Robot, reason: str) -> tuple[float, float]:
        robot.state, robot.active, robot.command = reason, False, (0.0, 0.0)
        robot.solve_ns = robot.clock_ns = None  # the reference clock waits too
        return 0.0, 0.0

    def _publish_diagnostics(self) -> None:
        statuses = []
        ticks = {}
        if self._tick_ms:  # one tick serves every hosted robot
            ticks = {
                "tick_ms_median": f"{np.median(self._tick_ms):.3f}",
                "tick_ms_p99": f"{np.percentile(self._tick_ms, 99):.3f}",
            }
        for robot in self._robots:
            steps = robot.step_ms
            level = (
                msgs.OK
                if robot.state in ("tracking", "arrived", "holding its goal")
                else (msgs.ERROR if robot.state in ERROR_STATES else msgs.WARN)
            )
            values = {"arrived": str(robot.arrived).lower(), "steps": str(len(steps)), **ticks}
            if steps:
                values.update(
                    step_ms_median=f"{np.median(steps):.3f}",
                    step_ms_p99=f"{np.percentile(steps, 99):.3f}",
                )
            statuses.append(
                msgs.DiagnosticStatusView(
                    level, f"{DIAGNOSTIC_PREFIX}: {robot.name}", robot.state, robot.name, values
                )
            )
        self._pub_diag.publish(msgs.DiagnosticsView(self._now_ns(), statuses).to_msg())


def main(argv: list[str] | None = None) -> int:
    """Console script `swarmdiff-controller`."""
    return run(ControllerNode, argv=argv)


if __name__ == "__main__":
    raise SystemExit(main())
