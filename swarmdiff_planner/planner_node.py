"""The planner node (`swarmdiff-planner`): robot poses + map + goal points -> a GMM trajectory
and one reference trajectory per robot.

Inputs: every robot's mocap pose (`mocap_topic`, sensor QoS), `/swarm/goal` (PoseArray,
transient local), and `/map` when no `scenario` is given. Outputs: `/map` (from the
scenario, latched), `/swarm/gmm_trajectory`, `/<robot>/reference` (Path, each pose stamped
with the absolute time it is due; latched, so a restarted controller gets it again),
`/swarm/poses` (PoseArray in `robots` order at `poses_rate`, NaN rows for stale robots),
`/swarm/markers` and `/diagnostics` (value `ready` once the sampler's roadmap of the map is
built: goals sent before are planned after it). Service `/planner/plan` (std_srvs/Trigger) replans
from the latest poses and goal.

Planning runs in its own callback group on a multi-threaded executor, so pose callbacks and
`/swarm/poses` never wait for it. A bad goal (wrong count, non-finite, a point in an
obstacle, no fresh pose of some robot within `goal_wait`) or a failed plan is one ERROR
diagnostic and one log line; the last valid plan stays published. The goal is latched, so a
restarted planner replans from where the robots are and publishes its outputs again.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from std_srvs.srv import Trigger

from swarmdiff_msgs_py import messages as msgs
from swarmdiff_msgs_py import topics
from swarmdiff_msgs_py.nodes import declare, param, run
from swarmdiff_planner.density import DensityConfig, References, density_control
from swarmdiff_planner.diffusion import SamplerConfig, load_weights
from swarmdiff_planner.diffusion_planner import (
    DiffusionPairPlanner,
    DiffusionPlannerConfig,
    default_weights,
)
from swarmdiff_planner.gaussian import state_to_cov
from swarmdiff_planner.macro import MacroResult, PlanningError, SwarmPrmPlanner, plan_gmm_trajectory
from swarmdiff_planner.pipeline import METHODS, PLANNING_CELLS, make_pair_planner
from swarmdiff_planner.robots import load_robot_spec
from swarmdiff_planner.scenario import load_scenario
from swarmdiff_planner.swarmprm import RoadmapConfig
from swarmdiff_planner.world import World, auto_resolution

DIAGNOSTIC_NAME = "swarmdiff_planner"


@dataclass(frozen=True)
class PlannerParameters:
    """Parameters of the planner node (params/planner.yaml)."""

    robots: list[str] = param([], "robot names; the order of /swarm/poses and of the goal")
    mocap_topic: str = param(topics.MOCAP_POSE.name, "pose topic pattern, {robot} is replaced")
    scenario: str = param("", "scenario YAML: map, robot model and radius from it; empty: "
                          "subscribe to /map and use robot_model")
    robot_model: str = param("wheeltec_r550", "robot model (params/robots/) without a scenario")
    radius: float = param(0.0, "robot radius [m] without a scenario; 0: the model's")
    method: str = param(METHODS[0], f"macroscopic planner, one of {', '.join(METHODS)}")
    seed: int = param(0, "seed of the GMM fits and the sampler")
    sampler_nodes: int = param(3000, "swarmprm: roadmap nodes (Gaussians) per map")
    sampler_neighbours: int = param(12, "swarmprm: W2 nearest neighbours joined per node")
    sampler_steps: int = param(8, "swarmdiff*: DDIM denoising steps")
    sampler_samples: int = param(2, "swarmdiff*: trajectories sampled per component pair")
    speed_fraction: float = param(0.8, "the swarm's mean paths are driven at this fraction "
                                  "of the robot's max speed")
    pose_timeout: float = param(0.3, "a pose older than this [s] is stale")
    goal_wait: float = param(10.0, "how long [s] a goal waits for every robot's pose")
    start_delay: float = param(1.0, "the references start this long [s] after publication")
    poses_rate: float = param(20.0, "rate [Hz] of /swarm/poses (the control rate)")
    frame_id: str = param(msgs.WORLD_FRAME, "frame of every published message")


class PlannerNode(Node):
    """Thin shell around `plan_gmm_trajectory` and `density_control` (see module docstring)."""

    def __init__(self, **kwargs) -> None:
        super().__init__("planner", **kwargs)
        self.p = p = declare(self, PlannerParameters)
        if not p.robots:
            raise ValueError("parameter robots: empty; name every robot")
        if p.method not in METHODS:
            raise ValueError(f"parameter method: {p.method!r} is not one of {', '.join(METHODS)}")
        self._poses: dict[str, tuple[object, int]] = {}  # robot -> (PoseStamped, its time)
        self._goal: np.ndarray | None = None
        self._pending: tuple[np.ndarray, int] | None = None  # goal waiting for poses, since ns
        self._world: World | None = None
        self._pair_planner: SwarmPrmPlanner | DiffusionPairPlanner | None = None
        # The network is loaded at start-up; a missing weights file is a one-line error.
        self._weights = None if p.method == "swarmprm" else load_weights(
            default_weights(p.method))
        self._ready = False  # the sampler's roadmap of the current map is built
        self._status = msgs.DiagnosticStatusView(msgs.WARN, DIAGNOSTIC_NAME, "starting")
        io = MutuallyExclusiveCallbackGroup()
        planning = MutuallyExclusiveCallbackGroup()

        pub = self.create_publisher
        self._pub_gmm = pub(topics.GMM_TRAJECTORY.message_class(), topics.GMM_TRAJECTORY.name,
                            topics.GMM_TRAJECTORY.qos.profile())
        self._pub_refs = {r: pub(topics.REFERENCE.message_class(), topics.REFERENCE.topic(r),
                                 topics.REFERENCE.qos.profile()) for r in p.robots}
        self._pub_poses = pub(topics.SWARM_POSES.message_class(), topics.SWARM_POSES.name,
                              topics.SWARM_POSES.qos.profile())
        self._pub_markers = pub(topics.MARKERS.message_class(), topics.MARKERS.name,
                                topics.MARKERS.qos.profile())
        self._pub_diag = pub(topics.DIAGNOSTICS.message_class(), topics.DIAGNOSTICS.name,
                             topics.DIAGNOSTICS.qos.profile())
        for robot in p.robots:
            self.create_subscription(
                topics.MOCAP_POSE.message_class(), p.mocap_topic.format(robot=robot),
                lambda msg, r=robot: self._on_pose(r, msg), topics.MOCAP_POSE.qos.profile(),
                callback_group=io)
        self.create_timer(1.0 / p.poses_rate, self._publish_poses, callback_group=io)
        self.create_timer(1.0, self._publish_status, callback_group=io)

        if p.scenario:
            scenario = load_scenario(p.scenario)
            self._robot, self._radius = scenario.robot, scenario.radius
            ws = scenario.workspace
            bounds = (ws.x_min, ws.x_max, ws.y_min, ws.y_max)
            self._set_world(World.from_scenario(scenario, auto_resolution(
                bounds, max_cells=PLANNING_CELLS)), scenario.clearance)
            self._pub_map = pub(topics.MAP.message_class(), topics.MAP.name,
                                topics.MAP.qos.profile())
            self._pub_map.publish(msgs.MapView.from_grid(
                self._world.to_occupancy_grid(), self._now_ns(), p.frame_id).to_msg())
        else:
            self._robot = load_robot_spec(p.robot_model)
            self._radius = max(p.radius, self._robot.radius) if p.radius else self._robot.radius
            self.create_subscription(topics.MAP.message_class(), topics.MAP.name, self._on_map,
                                     topics.MAP.qos.profile(), callback_group=planning)
        self.create_subscription(topics.GOAL.message_class(), topics.GOAL.name, self._on_goal,
                                 topics.GOAL.qos.profile(), callback_group=planning)
        self.create_service(Trigger, topics.PLAN_SERVICE, self._on_plan_service,
                            callback_group=planning)
        self.create_timer(0.1, self._retry_pending, callback_group=planning)
        self._warm_up = self.create_timer(0.0, self._build_roadmap, callback_group=planning)
        self.get_logger().info(f"planning for {len(p.robots)} robots with {p.method}; map from "
                               f"{p.scenario or topics.MAP.name}")

    # ------------------------------------------------------------------ inputs

    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def _on_pose(self, robot: str, msg) -> None:
        # Age from the stamp, or from arrival if earlier (clocks in sync, as for controllers).
        self._poses[robot] = (msg, min(self._now_ns(), msgs.stamp_to_ns(msg.header.stamp)))

    def _fresh_poses(self) -> np.ndarray:
        """(N, 3) latest poses in robots order, NaN where stale or never seen."""
        now, limit = self._now_ns(), int(self.p.pose_timeout * msgs.NS_PER_S)
        out = np.full((len(self.p.robots), 3), np.nan)
        for i, robot in enumerate(self.p.robots):
            entry = self._poses.get(robot)
            if entry is not None and now - entry[1] <= limit:
                out[i] = msgs.PoseView.from_msg(entry[0]).pose2d
        return out

    def _on_map(self, msg) -> None:
        try:
            world = World.from_occupancy_grid(msgs.MapView.from_msg(msg))
        except ValueError as exc:
            self._report(msgs.ERROR, f"map rejected: {exc}")
            return
        self._set_world(world, world.distance)
        self._build_roadmap()

    def _set_world(self, world: World, clearance) -> None:
        p = self.p
        x0, x1, y0, y1 = world.bounds
        config = RoadmapConfig.for_workspace(x1 - x0, y1 - y0, self._radius,
                                             n_nodes=p.sampler_nodes,
                                             k_neighbours=p.sampler_neighbours, seed=p.seed)
        self._world, self._clearance = world, clearance
        self._pair_planner, self._margin = make_pair_planner(
            world, self._radius, self._weights, config, DiffusionPlannerConfig(
                samples=p.sampler_samples, sampler=SamplerConfig(steps=p.sampler_steps),
                seed=p.seed))

    def _build_roadmap(self) -> None:
        """Build SwarmPRM's roadmap once per map, before a goal needs it (the diffusion
        methods build their fallback's roadmap only when a pair falls back)."""
        self._warm_up.cancel()
        if self._pair_planner is None:
            self._report(msgs.WARN, f"waiting for {topics.MAP.name}")
            return
        t0 = time.perf_counter()
        if isinstance(self._pair_planner, SwarmPrmPlanner):
            self._pair_planner.roadmap  # noqa: B018 (builds and caches it)
        self._ready = True
        self._report(msgs.OK, f"ready in {time.perf_counter() - t0:.2f} s")

    def _on_goal(self, msg) -> None:
        goals = msgs.SwarmPosesView.from_msg(msg).positions
        problem = self._goal_problem(goals)
        if problem:
            self._report(msgs.ERROR, f"goal rejected: {problem}")
            return
        self._pending = (goals, self._now_ns())
        self._retry_pending()

    def _goal_problem(self, goals: np.ndarray) -> str:
        n = len(self.p.robots)
        if len(goals) != n:
            return f"{len(goals)} goal points for {n} robots"
        if not np.all(np.isfinite(goals)):
            return "non-finite goal point"
        if self._world is None:
            return "no map yet"
        clearance = self._clearance(goals)
        bad = np.flatnonzero(clearance < self._radius)
        if len(bad):
            i = int(bad[0])
            return (f"goal point {i} at ({goals[i, 0]:.3f}, {goals[i, 1]:.3f}) m is "
                    f"{clearance[i]:.3f} m from an obstacle or wall (radius {self._radius} m)"
                    + (f" and {len(bad) - 1} more" if len(bad) > 1 else ""))
        return ""

    def _retry_pending(self) -> None:
        if self._pending is None:
            return
        goals, since = self._pending
        poses = self._fresh_poses()
        missing = [r for r, ok in zip(self.p.robots, np.isfinite(poses[:, 0]), strict=True)
                   if not ok]
        if missing:
            if self._now_ns() - since > self.p.goal_wait * msgs.NS_PER_S:
                self._pending = None
                self._report(msgs.ERROR, f"goal dropped: no fresh pose of {', '.join(missing)} "
                                         f"within {self.p.goal_wait} s")
            return
        self._pending = None
        self._goal = goals
        self._plan(poses[:, :2], goals)

    def _on_plan_service(self, _request, response):
        if self._goal is None:
            response.success, response.message = False, "no goal received yet"
            return response
        poses = self._fresh_poses()
        if not np.all(np.isfinite(poses)):
            response.success, response.message = False, "some robot has no fresh pose"
            return response
        response.success = self._plan(poses[:, :2], self._goal)
        response.message = self._status.message
        return response

    # ------------------------------------------------------------------ planning, outputs

    def _plan(self, starts: np.ndarray, goals: np.ndarray) -> bool:
        p, spec = self.p, self._robot
        t0 = time.perf_counter()
        try:
            macro = plan_gmm_trajectory(
                self._pair_planner, self._margin, starts, goals,
                speed=p.speed_fraction * spec.max_speed, radius=self._radius, seed=p.seed)
            t1 = time.perf_counter()
            refs = density_control(macro.trajectory, starts, goals,
                                   DensityConfig(max_speed=spec.max_speed))
        except (PlanningError, ValueError) as exc:
            self._report(msgs.ERROR, f"planning failed: {exc}")
            return False
        t2 = time.perf_counter()
        self._publish_plan(macro, refs)
        self._report(msgs.OK, f"plan for {len(starts)} robots, {refs.times[-1]:.1f} s long", {
            "t_macro_s": f"{t1 - t0:.4f}", "t_micro_s": f"{t2 - t1:.4f}",
            "t_publish_s": f"{time.perf_counter() - t2:.4f}",
            "pairs": str(macro.trajectory.pairs), "duration_s": f"{refs.times[-1]:.3f}",
            "pairs_fallback": str(sum(bool(r) for r in macro.trajectory.fallback))})
        return True

    def _publish_plan(self, macro: MacroResult, refs: References) -> None:
        p = self.p
        now = self._now_ns()
        start = now + int(p.start_delay * msgs.NS_PER_S)
        traj = macro.trajectory
        for i, robot in enumerate(p.robots):
            self._pub_refs[robot].publish(msgs.ReferenceView.from_times(
                now, start, refs.times, refs.positions[i], p.frame_id).to_msg())
        self._pub_gmm.publish(msgs.GmmTrajectoryView(
            start, p.frame_id, traj.states, traj.weights, traj.times).to_msg())
        self._pub_markers.publish(msgs.markers_to_msg(plan_markers(
            traj.states, refs.positions, self._goal, now, p.frame_id)))

    def _publish_poses(self) -> None:
        self._pub_poses.publish(msgs.SwarmPosesView(
            self._now_ns(), self.p.frame_id, self._fresh_poses()).to_msg())

    def _report(self, level: int, message: str, values: dict[str, str] | None = None) -> None:
        log = {msgs.OK: self.get_logger().info, msgs.WARN: self.get_logger().warning}.get(
            level, self.get_logger().error)
        log(message)
        self._status = msgs.DiagnosticStatusView(level, DIAGNOSTIC_NAME, message,
                                                 self.get_name(), values or {})
        self._status.values["ready"] = str(self._ready).lower()
        self._publish_status()

    def _publish_status(self) -> None:
        self._pub_diag.publish(msgs.DiagnosticsView(self._now_ns(), [self._status]).to_msg())


def plan_markers(states: np.ndarray, references: np.ndarray, goals: np.ndarray, stamp_ns: int,
                 frame_id: str, ellipse_every: int = 32,
                 n_std: float = 2.0) -> list[msgs.MarkerView]:
    """RViz markers of a plan: n_std-sigma ellipses of every Gaussian trajectory every
    `ellipse_every` steps, the robots' reference paths and the goal points."""
    out = [msgs.MarkerView.delete_all(stamp_ns, frame_id)]
    angle = np.linspace(0.0, 2.0 * np.pi, 33)
    circle = np.stack([np.cos(angle), np.sin(angle)], axis=-1)  # (33, 2)
    means, covs = state_to_cov(states[:, ::ellipse_every])
    roots = np.linalg.cholesky(covs + 1e-12 * np.eye(2))
    rings = means[..., None, :] + n_std * np.einsum("pkij,sj->pksi", roots, circle)
    purple, blue, red = [0.5, 0.2, 0.7, 0.8], [0.1, 0.4, 0.9, 0.8], [0.9, 0.1, 0.1, 0.9]
    width = np.array([0.02, 0.0, 0.0])
    for k, ring in enumerate(rings.reshape(-1, len(angle), 2)):
        out.append(msgs.MarkerView("gmm", k, "line_strip", _xyz(ring), width,
                                   np.array(purple), stamp_ns=stamp_ns, frame_id=frame_id))
    for i, path in enumerate(references):
        out.append(msgs.MarkerView("references", i, "line_strip", _xyz(path[::4]), width,
                                   np.array(blue), stamp_ns=stamp_ns, frame_id=frame_id))
    out.append(msgs.MarkerView("goals", 0, "sphere_list", _xyz(goals), np.full(3, 0.1),
                               np.array(red), stamp_ns=stamp_ns, frame_id=frame_id))
    return out


def _xyz(points: np.ndarray) -> np.ndarray:
    return np.column_stack([points, np.zeros(len(points))])


def main(argv: list[str] | None = None) -> int:
    """Console script `swarmdiff-planner`."""
    return run(PlannerNode, threads=2, argv=argv)


if __name__ == "__main__":
    raise SystemExit(main())
