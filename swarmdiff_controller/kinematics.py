"""Robot kinematics driven by Twist commands, as the robots' firmware executes them.

Two models share one interface and one state layout, (N, 5) float64 rows
`[x, y, yaw, v, s]` (metres, radians, m/s), where `s` is:

* `BicycleModel` (kind "ackermann", Wheeltec R550): the steering angle of the virtual
  centre wheel [rad]. A Twist (v, w) is turned into a steering angle the way the Wheeltec
  firmware does, `R = v / w`, `steer = atan(L / R)` clamped to `max_steer` (the minimum
  turning radius); v = 0 or w = 0 means straight wheels, so the robot cannot turn in place.
  Speed follows the command at most at `max_accel`, steering at most at `max_steer_rate`.
* `UnicycleModel` (kind "point", the paper's simulation robot): the yaw rate [rad/s],
  applied at once and clamped to `max_yaw_rate`; speed is rate limited by `max_accel`.

Each model also gives the MPC its reduced prediction model: pose `[x, y, yaw]` driven by
inputs `[v, s]`, the limits of those inputs and of their rates, and the input -> Twist map.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from swarmdiff_planner.robots import RobotSpec

STATE_DIM = 5


@dataclass(frozen=True)
class Twist:
    """A velocity command as geometry_msgs/Twist carries it.

    Attributes:
        v: linear.x [m/s].
        w: angular.z, yaw rate [rad/s].
    """

    v: float
    w: float


def wheeltec_steering(
    v: np.ndarray | float, w: np.ndarray | float, wheelbase: float, max_steer: float
) -> np.ndarray:
    """Steering angle [rad] the Wheeltec Ackermann firmware derives from a Twist.

    `R = v / w`, `steer = atan(L / R)` clamped to +-max_steer (|R| >= L / tan(max_steer));
    zero when v == 0 (no turning in place) or w == 0. Broadcasts v, w (any shape, m/s, rad/s).
    """
    v = np.asarray(v, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    turning = (v != 0.0) & (w != 0.0)
    # atan(L / R) = atan(L w / v); the sign handles reversing (v < 0) like the firmware.
    steer = np.arctan(wheelbase * w / np.where(turning, v, 1.0))
    return np.where(turning, np.clip(steer, -max_steer, max_steer), 0.0)


def _integrate_arcs(states: np.ndarray, yaw_rate: np.ndarray, dt: float) -> np.ndarray:
    """Advance poses exactly along arcs of constant speed states[:, 3] and yaw rate over dt."""
    out = states.copy()
    dyaw = yaw_rate * dt
    # Exact arc: chord length v dt sinc(dyaw / 2) along the mid-step heading.
    chord = states[:, 3] * dt * np.sinc(dyaw / (2.0 * np.pi))
    heading = states[:, 2] + 0.5 * dyaw
    out[:, 0] += chord * np.cos(heading)
    out[:, 1] += chord * np.sin(heading)
    out[:, 2] += dyaw
    return out


class _Kinematics:
    """What both models share: the speed follows the command within the acceleration
    limit, the model's second state (steering angle or yaw rate) follows by `_actuate`,
    and the pose moves along arcs at the model's `_yaw_rate`."""

    spec: RobotSpec

    def step(self, states: np.ndarray, commands: np.ndarray, dt: float) -> np.ndarray:
        """Advance robots by dt [s] under Twist commands held constant.

        Args:
            states: (N, 5) `[x, y, yaw, v, steer]` (bicycle) or `[x, y, yaw, v, w]`.
            commands: (N, 2) Twist `[v (m/s), w (rad/s)]`.
        Returns:
            (N, 5) new states.
        """
        s = self.spec
        states = np.asarray(states, dtype=np.float64).reshape(-1, STATE_DIM)
        commands = np.asarray(commands, dtype=np.float64).reshape(-1, 2)
        new = states.copy()
        dv_max = s.max_accel * dt
        v_cmd = np.clip(commands[:, 0], -s.max_speed, s.max_speed)
        new[:, 3] += np.clip(v_cmd - states[:, 3], -dv_max, dv_max)
        new[:, 4] = self._actuate(states, commands, dt)
        return _integrate_arcs(new, self._yaw_rate(new), dt)

    def _actuate(self, states: np.ndarray, commands: np.ndarray, dt: float) -> np.ndarray:
        """(N,) the second state after dt under the commands."""
        raise NotImplementedError

    def _yaw_rate(self, states: np.ndarray) -> np.ndarray:
        """(N,) yaw rate [rad/s] of the new states."""
        raise NotImplementedError


class BicycleModel(_Kinematics):
    """Kinematic bicycle for Ackermann robots (RobotSpec kind "ackermann").

    Args:
        spec: limits; uses wheelbase [m], max_speed [m/s], max_accel [m/s^2],
            max_steer [rad], max_steer_rate [rad/s].
    """

    def __init__(self, spec: RobotSpec) -> None:
        if spec.kind != "ackermann":
            raise ValueError(f"BicycleModel needs an ackermann robot, got kind {spec.kind!r}")
        self.spec = spec
        self.input_max = np.array([spec.max_speed, spec.max_steer])
        self.input_rate_max = np.array([spec.max_accel, spec.max_steer_rate])

    def _actuate(self, states: np.ndarray, commands: np.ndarray, dt: float) -> np.ndarray:
        s = self.spec
        steer_cmd = wheeltec_steering(commands[:, 0], commands[:, 1], s.wheelbase, s.max_steer)
        dsteer_max = s.max_steer_rate * dt
        return states[:, 4] + np.clip(steer_cmd - states[:, 4], -dsteer_max, dsteer_max)

    def _yaw_rate(self, states: np.ndarray) -> np.ndarray:
        return states[:, 3] * np.tan(states[:, 4]) / self.spec.wheelbase

    def casadi_rhs(self, pose: ca.SX, inputs: ca.SX) -> ca.SX:
        """Pose rate (3,) of the prediction model for pose `[x, y, yaw]`, inputs `[v, steer]`."""
        v, steer = inputs[0], inputs[1]
        return ca.vertcat(
            v * ca.cos(pose[2]), v * ca.sin(pose[2]), v * ca.tan(steer) / self.spec.wheelbase
        )

    def pose_rate(self, pose: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """numpy `casadi_rhs`: pose rate (3, ...) for pose `[x, y, yaw]` (3,), inputs
        `[v, steer]` (2, ...) (trailing axes broadcast)."""
        v, steer = inputs[0], inputs[1]
        return np.array(
            [v * np.cos(pose[2]), v * np.sin(pose[2]), v * np.tan(steer) / self.spec.wheelbase]
        )

    def twist(self, inputs: np.ndarray) -> Twist:
        """Twist making the firmware apply inputs `[v (m/s), steer (rad)]`: w = v tan(steer) / L."""
        v, steer = float(inputs[0]), float(inputs[1])
        return Twist(v, v * float(np.tan(steer)) / self.spec.wheelbase)


class UnicycleModel(_Kinematics):
    """Unicycle for the paper's point robots (RobotSpec kind "point"): turns in place.

    Args:
        spec: limits; uses max_speed [m/s], max_accel [m/s^2], max_yaw_rate [rad/s].
    """

    def __init__(self, spec: RobotSpec) -> None:
        if spec.kind != "point":
            raise ValueError(f"UnicycleModel needs a point robot, got kind {spec.kind!r}")
        self.spec = spec
        self.input_max = np.array([spec.max_speed, spec.max_yaw_rate])
        # The spec gives no yaw acceleration limit: the yaw rate may jump.
        self.input_rate_max = np.array([spec.max_accel, np.inf])

    def _actuate(self, states: np.ndarray, commands: np.ndarray, dt: float) -> np.ndarray:
        return np.clip(commands[:, 1], -self.spec.max_yaw_rate, self.spec.max_yaw_rate)

    def _yaw_rate(self, states: np.ndarray) -> np.ndarray:
        return states[:, 4]

    def casadi_rhs(self, pose: ca.SX, inputs: ca.SX) -> ca.SX:
        """Pose rate (3,) of the prediction model for pose `[x, y, yaw]`, inputs `[v, w]`."""
        return ca.vertcat(inputs[0] * ca.cos(pose[2]), inputs[0] * ca.sin(pose[2]), inputs[1])

    def pose_rate(self, pose: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """numpy `casadi_rhs`: pose rate (3, ...) for pose `[x, y, yaw]` (3,), inputs
        `[v, w]` (2, ...) (trailing axes broadcast)."""
        v, w = np.asarray(inputs[0]), np.asarray(inputs[1])
        if v.shape != w.shape:
            v, w = np.broadcast_arrays(v, w)
        return np.array([v * np.cos(pose[2]), v * np.sin(pose[2]), w])

    def twist(self, inputs: np.ndarray) -> Twist:
        """Twist for MPC inputs `[v (m/s), w (rad/s)]`: the same numbers."""
        return Twist(float(inputs[0]), float(inputs[1]))


KinematicModel = BicycleModel | UnicycleModel


def make_model(spec: RobotSpec) -> KinematicModel:
    """The kinematic model for a robot spec: BicycleModel (ackermann) or UnicycleModel (point)."""
    return BicycleModel(spec) if spec.kind == "ackermann" else UnicycleModel(spec)


def dead_reckoned(pose: np.ndarray, v: float, w: float, dt: float) -> np.ndarray:
    """Pose (3,) `[x, y, yaw]` (metres, rad) moved on by dt [s] at Twist v [m/s], w [rad/s],
    along the exact arc (both models follow their Twist so)."""
    state = np.array([[pose[0], pose[1], pose[2], v, 0.0]])
    return _integrate_arcs(state, np.array([w]), dt)[0, :3]


def initial_states(poses: np.ndarray) -> np.ndarray:
    """States (N, 5) at rest from poses (N, 3) `[x, y, yaw]`."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    return np.concatenate([poses, np.zeros((len(poses), 2))], axis=1)


def planar_velocities(states: np.ndarray) -> np.ndarray:
    """World-frame velocities (N, 2) [m/s] of robots in states (N, 5)."""
    states = np.asarray(states, dtype=np.float64).reshape(-1, STATE_DIM)
    return states[:, 3:4] * np.stack([np.cos(states[:, 2]), np.sin(states[:, 2])], axis=1)
