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

Threads and processes: every callback runs on a single-threaded executor (rclpy's
multi-threaded one busy-waits while a mutually exclusive group is busy and another of its
entities is ready, ros2/rclpy#1223); the roadmap builds and the plans are handed one at a
time by a worker thread (`PlanWorker`) to a planning child process (`PlanProcess`, which
holds the network and the map's planner) and published from that thread. The node's process
only waits for a plan, so pose callbacks and `/swarm/poses` never wait for one. A goal (or
`/planner/plan`) that arrives while a plan runs is queued, latest wins: it is planned from
the poses of the moment it starts, and a queued goal that a newer one replaces is dropped
with a WARN diagnostic. A bad goal (wrong count, non-finite, a point in an obstacle, no
fresh pose of some robot within `goal_wait` of the map being ready) or a failed plan is one
ERROR diagnostic and one log line (a goal waits for the map as long as it takes: a compiled
sampler's warm-up takes up to a minute); the last valid plan stays published. The goal is
latched, so a restarted planner replans from where the robots are and publishes its
outputs again.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import numpy as np
from rclpy.node import Node
from std_srvs.srv import Trigger

from swarmdiff_msgs_py import messages as msgs
from swarmdiff_msgs_py import topics
from swarmdiff_msgs_py.nodes import declare, param, run
from swarmdiff_planner.density import DensityConfig, References
from swarmdiff_planner.diffusion import SamplerConfig
from swarmdiff_planner.gaussian import state_to_cov
from swarmdiff_planner.macro import MacroResult, PlanningError
from swarmdiff_planner.pipeline import DEFAULT_METHOD, GMM_METHODS, planning_world
from swarmdiff_planner.plan_process import Clearance, PlanProcess, PlanSetup
from swarmdiff_planner.robots import load_robot_spec
from swarmdiff_planner.scenario import load_scenario
from swarmdiff_planner.world import World

MOVED_WARN_M = 0.1  # a robot that moved farther while its plan was computed: WARN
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
    method: str = param(DEFAULT_METHOD, f"macroscopic planner, one of {', '.join(GMM_METHODS)}")
    seed: int = param(PlanSetup.seed, "seed of the GMM fits and the sampler")
    sampler_nodes: int = param(PlanSetup.sampler_nodes,
                               "swarmprm: roadmap nodes (Gaussians) per map")
    sampler_neighbours: int = param(PlanSetup.sampler_neighbours,
                                    "swarmprm: W2 nearest neighbours joined per node")
    sampler_steps: int = param(PlanSetup.sampler_steps,
                               "swarmdiff*: DDIM denoising steps from pure noise")
    sampler_prior: bool = param(PlanSetup.sampler_prior, "swarmdiff*: pairs left unsafe by "
                                "the samples from noise get a round from the geodesic prior "
                                f"({SamplerConfig.prior_steps} DDIM step(s) from abar "
                                f"{SamplerConfig.prior_abar}) before the expert")
    sampler_shorten: int = param(PlanSetup.sampler_shorten, "swarmdiff*: guided steps that "
                                 "shorten each pair's chosen trajectory, kept where they "
                                 "stay safe; 0: off")
    sampler_compile: bool = param(PlanSetup.sampler_compile, "swarmdiff*: sample through "
                                  "torch.compile: plans in about 0.6 x the time, after a "
                                  "compile of 20-60 s in a warm-up plan when the map arrives")
    sampler_samples: int = param(PlanSetup.sampler_samples,
                                 "swarmdiff*: trajectories sampled per component pair")
    sampler_threads: int = param(PlanSetup.sampler_threads, "swarmdiff*: torch CPU threads "
                                 "of the planning process; 0: every core it may run on")
    speed_fraction: float = param(PlanSetup.speed_fraction, "the swarm's mean paths are "
                                  "driven at this fraction of the robot's max speed")
    pose_timeout: float = param(0.3, "a pose older than this [s] is stale")
    goal_wait: float = param(10.0, "how long [s] a goal waits for every robot's pose")
    start_delay: float = param(1.0, "the references start this long [s] after publication")
    poses_rate: float = param(20.0, "rate [Hz] of /swarm/poses (the control rate)")
    control_period: float = param(PlanSetup.control_period, "the controllers' mpc_dt [s]: "
                                  "robots in file are spaced so that they can follow at the "
                                  "planned speed")
    frame_id: str = param(msgs.WORLD_FRAME, "frame of every published message")


class PlanWorker:
    """One worker thread that runs jobs one at a time. Jobs wait in named slots, taken in the
    slots' order ("map" before "plan"); a job submitted to an occupied slot replaces the
    waiting one (latest wins) and `submit` says so."""

    SLOTS = ("map", "plan")

    def __init__(self, on_error: Callable[[str], None]) -> None:
        self._on_error = on_error
        self._cond = threading.Condition()
        self._waiting: dict[str, Callable[[], None]] = {}
        self._busy = False
        self._stopping = False
        self._thread = threading.Thread(target=self._loop, name="planner-worker", daemon=True)
        self._thread.start()

    def submit(self, slot: str, job: Callable[[], None]) -> str:
        """Queue `job`; returns '' if it runs next, else why it waits or what it replaced."""
        with self._cond:
            replaced = slot in self._waiting
            self._waiting[slot] = job
            busy = self._busy
            self._cond.notify_all()
        if replaced:
            return "replaced the queued one"
        return "queued behind the running plan" if busy else ""

    @property
    def idle(self) -> bool:
        """Nothing running, nothing waiting."""
        with self._cond:
            return not self._busy and not self._waiting

    def stop(self, timeout: float = 5.0) -> None:
        """Drop waiting jobs, let the running one end (up to `timeout`), end the thread."""
        with self._cond:
            self._stopping = True
            self._waiting.clear()
            self._cond.notify_all()
        self._thread.join(timeout)

    def _loop(self) -> None:
        while True:
            with self._cond:
                self._busy = False
                self._cond.wait_for(lambda: self._waiting or self._stopping)
                if self._stopping:
                    return
                slot = next(s for s in self.SLOTS if s in self._waiting)
                job = self._waiting.pop(slot)
                self._busy = True
            try:
                job()
            except Exception as exc:  # a crashed job must not end the thread
                with self._cond:
                    if self._stopping:  # the node is going: its publishers may be gone
                        return
                try:
                    self._on_error(
                        f"{slot} job crashed: {type(exc).__name__}: {exc}".splitlines()[0])
                except Exception:  # noqa: S110 (nothing left to report to)
                    pass


class PlannerNode(Node):
    """Thin shell around `plan_gmm_trajectory` and `density_control` (see module docstring)."""

    def __init__(self, **kwargs) -> None:
        super().__init__("planner", **kwargs)
        self.p = p = declare(self, PlannerParameters)
        if not p.robots:
            raise ValueError("parameter robots: empty; name every robot")
        if p.method not in GMM_METHODS:
            raise ValueError(f"parameter method: {p.method!r} is not one of "
                             f"{', '.join(GMM_METHODS)}")
        self._poses: dict[str, tuple[object, int]] = {}  # robot -> (PoseStamped, its time)
        self._goal: np.ndarray | None = None  # the latest accepted goal (replans use it)
        self._pending: tuple[np.ndarray, int] | None = None  # goal waiting for poses, since ns
        # The clearance function of the map being planned on (set by the worker).
        self._clearance: Clearance | None = None
        self._report_lock = threading.Lock()
        self._ready_ns = 0  # node time [ns] when the first map's planner was built
        self._status = msgs.DiagnosticStatusView(msgs.WARN, DIAGNOSTIC_NAME, "starting")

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
                lambda msg, r=robot: self._on_pose(r, msg), topics.MOCAP_POSE.qos.profile())
        self.create_timer(1.0 / p.poses_rate, self._publish_poses)
        self.create_timer(1.0, self._publish_status)

        scenario = load_scenario(p.scenario) if p.scenario else None
        if scenario is not None:
            self._robot, self._radius = scenario.robot, scenario.radius
        else:
            self._robot = load_robot_spec(p.robot_model)
            self._radius = max(p.radius, self._robot.radius) if p.radius else self._robot.radius
        # The network is loaded at start-up; a missing weights file is a one-line error.
        self._process = PlanProcess(PlanSetup(
            p.method, self._robot, self._radius, p.seed, p.sampler_nodes, p.sampler_neighbours,
            p.sampler_steps, p.sampler_samples, p.sampler_threads, p.speed_fraction,
            p.control_period, p.sampler_prior, p.sampler_shorten, p.sampler_compile))
        self._worker = PlanWorker(lambda message: self._report(msgs.ERROR, message))
        if scenario is not None:
            world = planning_world(scenario)
            self._pub_map = pub(topics.MAP.message_class(), topics.MAP.name,
                                topics.MAP.qos.profile())
            self._pub_map.publish(msgs.MapView.from_grid(
                world.to_occupancy_grid(), self._now_ns(), p.frame_id).to_msg())
            # Density control compares clearances with its config's clearance at most.
            cap = DensityConfig.for_robot(scenario.robot, p.control_period).clearance
            clearance = partial(scenario.clearance, cap=cap)
            self._worker.submit("map", lambda: self._use_world(world, clearance))
        else:
            self._report(msgs.WARN, f"waiting for {topics.MAP.name}")
            self.create_subscription(topics.MAP.message_class(), topics.MAP.name, self._on_map,
                                     topics.MAP.qos.profile())
        self.create_subscription(topics.GOAL.message_class(), topics.GOAL.name, self._on_goal,
                                 topics.GOAL.qos.profile())
        self.create_service(Trigger, topics.PLAN_SERVICE, self._on_plan_service)
        self.create_timer(0.1, self._retry_pending)
        self.get_logger().info(f"planning for {len(p.robots)} robots with {p.method}; map from "
                               f"{p.scenario or topics.MAP.name}")

    # ------------------------------------------------------------------ inputs

    @property
    def ready(self) -> bool:
        """A map's planner is built (its clearance is set with it): goals can be planned."""
        return self._clearance is not None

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
        self._worker.submit("map", lambda: self._use_world(world, world.distance))

    def _use_world(self, world: World, clearance: Clearance) -> None:
        """Worker: the planning process builds the planner of a new map, its SwarmPRM
        roadmap once, before a goal needs it (the diffusion methods build their fallback's
        roadmap only when a pair falls back). Goal points are checked against `clearance`
        here and in the process (the scenario's exact polygons, else the world's ESDF)."""
        seconds = self._process.use_world(world, clearance)
        self._ready_ns = self._now_ns()
        self._clearance = clearance
        self._report(msgs.OK, f"ready in {seconds:.2f} s")

    def _on_goal(self, msg) -> None:
        goals = msgs.SwarmPosesView.from_msg(msg).positions
        problem = self._goal_problem(goals)
        if problem:
            self._report(msgs.ERROR, f"goal rejected: {problem}")
            return
        self._pending = (goals, self._now_ns())
        if not self.ready:
            self._report(msgs.WARN, "goal waits for the map (the planner is not ready yet)")
        self._retry_pending()

    def _goal_problem(self, goals: np.ndarray) -> str:
        """Why a goal cannot be planned ('' if it can; obstacles only once a map is in)."""
        n = len(self.p.robots)
        if len(goals) != n:
            return f"{len(goals)} goal points for {n} robots"
        if not np.all(np.isfinite(goals)):
            return "non-finite goal point"
        if self._clearance is None:
            return ""  # checked again when the map is in (_retry_pending)
        clearance = self._clearance(goals)
        bad = np.flatnonzero(clearance < self._radius)
        if len(bad):
            i = int(bad[0])
            return (f"goal point {i} at ({goals[i, 0]:.3f}, {goals[i, 1]:.3f}) m is "
                    f"{clearance[i]:.3f} m from an obstacle or wall (radius {self._radius} m)"
                    + (f" and {len(bad) - 1} more" if len(bad) > 1 else ""))
        return ""

    def _missing(self, poses: np.ndarray) -> list[str]:
        known = np.isfinite(poses[:, :2]).all(axis=1)
        return [r for r, ok in zip(self.p.robots, known, strict=True) if not ok]

    def _retry_pending(self) -> None:
        """Timer: hand a pending goal to the worker once the map and every pose are in."""
        if self._pending is None or not self.ready:
            return
        goals, since = self._pending
        missing = self._missing(self._fresh_poses())
        if missing:
            if self._now_ns() - max(since, self._ready_ns) > self.p.goal_wait * msgs.NS_PER_S:
                self._pending = None
                self._report(msgs.ERROR, f"goal dropped: no fresh pose of {', '.join(missing)} "
                                         f"within {self.p.goal_wait} s")
            return
        self._pending = None
        problem = self._goal_problem(goals)
        if problem:
            self._report(msgs.ERROR, f"goal rejected: {problem}")
            return
        self._goal = goals
        self._submit_plan(goals, "goal")

    def _submit_plan(self, goals: np.ndarray, what: str) -> str:
        """Queue a plan to `goals` from the poses of the moment it starts; '' or why it waits."""
        note = self._worker.submit("plan", lambda: self._plan(goals))
        if note:
            self._report(msgs.WARN, f"{what} {note}; the latest is planned next")
        return note

    def _on_plan_service(self, _request, response):
        """Replan from the latest poses and goal. Answers at once (the executor must not
        wait for a plan): success means the plan was queued; its outcome goes to
        /diagnostics."""
        if self._goal is None:
            response.success, response.message = False, "no goal received yet"
            return response
        missing = self._missing(self._fresh_poses())
        if missing:
            response.success = False
            response.message = f"no fresh pose of {', '.join(missing)}"
            return response
        note = self._submit_plan(self._goal, "replan")
        response.success = True
        response.message = f"replan {note}" if note else "planning; the outcome goes to " \
                                                        f"{topics.DIAGNOSTICS.name}"
        return response

    # ------------------------------------------------------------------ planning, outputs

    def _plan(self, goals: np.ndarray) -> bool:
        """Worker: one plan from the poses of now to `goals`, published if it succeeds."""
        poses = self._fresh_poses()
        missing = self._missing(poses)
        if missing:
            self._report(msgs.ERROR, f"planning failed: no fresh pose of {', '.join(missing)}")
            return False
        starts = poses[:, :2]
        try:
            outcome = self._process.plan(starts, goals)
        except (PlanningError, ValueError) as exc:
            self._report(msgs.ERROR, f"planning failed: {exc}")
            return False
        macro, refs = outcome.macro, outcome.references
        t2 = time.perf_counter()
        self._publish_plan(macro, refs, goals)
        # The references start where the robots were when planning began: say so when
        # they have moved on since (a replan while they drive).
        moved = np.linalg.norm(self._fresh_poses()[:, :2] - starts, axis=1)
        worst = float(np.max(moved, initial=0.0, where=np.isfinite(moved)))
        level, note = msgs.OK, ""
        if worst > MOVED_WARN_M:
            level = msgs.WARN
            note = (f"; robots moved up to {worst:.2f} m while it was computed, and their "
                    "references start where they were")
        self._report(level, f"plan for {len(starts)} robots, {refs.times[-1]:.1f} s long{note}", {
            "moved_while_planning_m": f"{worst:.3f}",
            "t_macro_s": f"{outcome.t_macro_s:.4f}", "t_micro_s": f"{outcome.t_micro_s:.4f}",
            "t_publish_s": f"{time.perf_counter() - t2:.4f}",
            "pairs": str(macro.trajectory.pairs), "duration_s": f"{refs.times[-1]:.3f}",
            "pairs_fallback": str(sum(bool(r) for r in macro.trajectory.fallback))})
        return True

    def _publish_plan(self, macro: MacroResult, refs: References, goals: np.ndarray) -> None:
        p = self.p
        now = self._now_ns()
        start = now + int(p.start_delay * msgs.NS_PER_S)
        traj = macro.trajectory
        for i, robot in enumerate(p.robots):
            self._pub_refs[robot].publish(msgs.ReferenceView.from_times(
                now, start, refs.times, refs.positions[i], p.frame_id).to_cdr())
        self._pub_gmm.publish(msgs.GmmTrajectoryView(
            start, p.frame_id, traj.states, traj.weights, traj.times).to_msg())
        self._pub_markers.publish(msgs.markers_to_msg(plan_markers(
            traj.states, refs.positions, goals, now, p.frame_id)))

    def _publish_poses(self) -> None:
        self._pub_poses.publish(msgs.SwarmPosesView(
            self._now_ns(), self.p.frame_id, self._fresh_poses()).to_cdr())

    def _report(self, level: int, message: str, values: dict[str, str] | None = None) -> None:
        """One log line and the node's diagnostic status (from any thread)."""
        logger = self.get_logger()  # one call site per severity (rclpy requires it)
        if level == msgs.OK:
            logger.info(message)
        elif level == msgs.WARN:
            logger.warning(message)
        else:
            logger.error(message)
        with self._report_lock:
            values = dict(values or {})
            values["ready"] = str(self.ready).lower()
            values["planning"] = str(not self._worker.idle).lower()
            self._status = msgs.DiagnosticStatusView(level, DIAGNOSTIC_NAME, message,
                                                     self.get_name(), values)
        self._publish_status()

    def _publish_status(self) -> None:
        with self._report_lock:
            status = self._status
        self._pub_diag.publish(msgs.DiagnosticsView(self._now_ns(), [status]).to_msg())

    def destroy_node(self) -> None:
        """Stop the worker and the planning process (a running plan ends first, up to 5 s)
        and destroy the node."""
        self._worker.stop()
        self._process.close()
        super().destroy_node()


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
    return run(PlannerNode, argv=argv)


if __name__ == "__main__":
    raise SystemExit(main())
