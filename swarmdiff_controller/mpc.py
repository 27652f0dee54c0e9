"""Linear time-varying MPC tracking a reference with ORCA and free-space constraints.

Prediction model: pose `x = [px, py, yaw]` driven by inputs `u = [v, s]` (speed and
steering angle for Ackermann robots, speed and yaw rate for point robots; see
kinematics.py), discretised by one RK4 step of `dt`. CasADi builds, once per robot type,
a function that rolls the model out along a nominal input sequence (the previous solution
shifted by one step) and returns the Jacobians along it. Each control step then solves
one sparse QP with OSQP whose sparsity pattern is fixed at construction; only its values
change (`update(q, l, u, Ax)`), and OSQP warm-starts from the previous solution.

QP variables, in coordinates relative to the current pose (well scaled anywhere on the
map): x_1..x_N, u_0..u_{N-1}, one polytope slack per step, one ORCA slack per neighbour.
Cost: position tracking, speed deviation from the reference speed, steering effort,
input rates (u_0 against the last command). Constraints: linearised dynamics, input
bounds (reversing down to `min_speed`), input-rate bounds (acceleration, steering rate),
predicted positions inside the free-space polygon cut by the robot's buffered Voronoi
cell among its nearest neighbours (tilted for a right-hand rule, a car's only towards
the neighbours it meets; at step k a plane is moved on by k dt times the speed at which
its neighbour moves away, so that a robot can plan to follow the one ahead instead of
planning to stop in its cell), and the ORCA half-planes on each step velocity
`(p_{k+1} - p_k) / dt` of the first `orca_steps` steps (later steps' velocities can
turn, so a non-holonomic robot is driven to steer out of the way, not only to slow
down). ORCA half-planes that no first-step velocity the robot can reach satisfies are
first loosened by the least violation (RVO2's fallback, on the robot's own reachable
velocities). Slacks, penalised linearly and quadratically, keep the QP feasible; the
hard constraints (inputs and rates) are always satisfiable. Modest slack penalties keep
OSQP's iteration count low; a one-step check on the command then enforces, as hard
constraints, the polygon and the (untilted) cell among every neighbour that could be met
within one period, both widened by half the safety margin (the speed is cut, down to
full braking, until the next position is inside): robots that all keep to their cells
stay 2 radius + margin apart, and radius + margin / 2 off obstacles. Reference points
out of reach at full speed are pulled towards the robot, so that a robot held back does
not build up an unbounded pull against the slack penalties. A car that has stalled away
from its reference (nose against a corner, face to face with another car) backs out
along a reverse arc and tries again. A car whose reference has come to rest near it
tracks a path it can drive to that point instead (approach.py: a goal beside a car is
out of its reach forwards), one that keeps clear of the cars and walls around where one
does. A missing or non-finite pose or reference, or an OSQP
failure, gives the braking command `Twist(0, 0)`; those and the safety cuts are counted
in `MpcController.events`."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp

from swarmdiff_controller.approach import ApproachConfig, plan_approach, sample_path
from swarmdiff_controller.kinematics import Twist, make_model
from swarmdiff_controller.orca import (
    OrcaConfig,
    orca_halfplanes,
    relax_to_feasible,
)
from swarmdiff_controller.polytope import (
    ObstacleEdges,
    PolytopeConfig,
    buffered_voronoi,
    free_polytope,
)
from swarmdiff_planner.robots import RobotSpec

NX, NU = 3, 2
_OK_STATUS = {"solved", "solved inaccurate"}
_MOVING = 0.05  # [m/s] a neighbour closing in faster than this is met (cell_tilt)


@dataclass(frozen=True)
class MpcConfig:
    """MPC parameters. Weights multiply squared errors in the units given.

    Attributes:
        dt: control period and prediction step [s].
        horizon: prediction steps N.
        weight_position: per m^2 of position error, every step.
        weight_terminal: extra factor on the position weight at step N.
        weight_speed: per (m/s)^2 of deviation from the reference speed.
        weight_turn: per rad^2 of steering (Ackermann) or (rad/s)^2 of yaw rate (point).
        weight_speed_rate: per (m/s)^2 of speed change between steps.
        weight_turn_rate: per rad^2 (or (rad/s)^2) of steering change between steps.
        polytope_slack_linear: penalty per m of free-space polygon violation.
        polytope_slack_quadratic: penalty per m^2 of it.
        orca_slack_linear: penalty per m/s of ORCA violation. Larger penalties make the
            slack's dual, and so OSQP's iteration count, grow when a slack is needed.
        orca_slack_quadratic: penalty per (m/s)^2 of it.
        min_speed: lowest speed command [m/s]; negative allows reversing.
        orca_steps: the ORCA half-planes constrain the velocities of the first
            `orca_steps` prediction steps.
        cell_neighbours: the nearest this many neighbours bound every predicted position
            by the robot's buffered Voronoi cell (polytope.buffered_voronoi), cut into the
            free-space polygon: robots that keep to their cells cannot collide. The
            one-step check on the command uses the (untilted) cell among every neighbour
            that could meet the robot within one period (2 (radius + margin + max_speed
            dt)).
        cell_tilt: counter-clockwise turn of the cell planes' normals [rad]: robots meeting
            head-on or crossing keep right instead of stopping face to face. The QP's tilt
            is a preference; the one-step check's cell is plain.
        tilt_all: tilt the planes towards every neighbour; False: only towards those met
            (in the way, within 45 degrees of the direction to the window's end, or closing
            in), so that one standing or moving on beside or behind leaves a plain plane.
            Cars (`for_robot`): False, as the tilted plane towards a car parking beside
            pushed a car on its landing line sideways (lab scenes, 48 batch runs with and
            48 without mocap noise: 869 instead of 844 of 960 cars within 0.1 m of their
            goals, 58 instead of 49 runs complete). Point robots: True; in env1 sparse's
            goal grid 500 of them flowed with it (success 1.000) and jammed without (0.954).
        max_polytope_planes: QP rows reserved per step for the free-space polygon and the
            cell (its bounding box's sides are left out: out of reach); extra half-planes
            (the farthest cell planes first) are dropped from the QP, not from the
            one-step check.
        stall_speed, stall_distance, stall_time: a robot that may reverse (`min_speed` <
            0; a unicycle pressed against a wall by its reference too) and has commanded
            less than `stall_speed` [m/s] for `stall_time` [s] while the end of its
            reference window is farther than `stall_distance` [m] is stuck (e.g. nose
            against a corner it cannot turn around: no short-horizon plan gets closer;
            a car stopped beside its goal point, which it cannot reach sideways: the
            default is the controllers' 0.1 m arrival tolerance, at 0.2 m 105 of 120
            cars of the lab scenes came within it in the batch simulator, 110 at 0.1);
            `stall_time_robot` [s] instead when a neighbour's cell blocks the way ahead (a
            queue that may move on, or two cars face to face) ...
        recovery_time, recovery_speed: ... and backs out: for `recovery_time` [s] it tracks
            a reverse arc at `recovery_speed` [m/s] and nearly full steering that turns its
            nose away from the half-plane blocking its way forward (or towards the
            reference when none does), then resumes tracking.
        approach: final-approach path parameters (approach.py) for a robot that cannot
            turn in place and may reverse; None: track the reference as it is.
        approach_deviation: see approach_range.
        approach_range: a robot within this distance [m] of the point where its
            reference comes to rest within the window, and farther than
            `stall_distance`, tracks an approach path to it until it is within half that
            distance. The path is planned once and tracked in time (like the recovery
            arc); it is planned again when the robot is `approach_deviation` [m] off it,
            or has stopped at its end still out of tolerance.
        osqp_max_iter: OSQP iteration cap per step; reaching it means braking.
        osqp_eps: OSQP absolute and relative tolerance (1e-3: millimetres, mm/s).
        osqp_check_every: OSQP tests for convergence every this many iterations.
        orca: neighbour selection and ORCA parameters (radius includes a margin).
        polytope: free-space polygon parameters (robot_radius includes a margin).
    """

    dt: float = 0.1
    horizon: int = 12
    weight_position: float = 10.0
    weight_terminal: float = 2.0
    weight_speed: float = 1.0
    weight_turn: float = 0.1
    weight_speed_rate: float = 2.0
    weight_turn_rate: float = 1.0
    polytope_slack_linear: float = 10.0
    polytope_slack_quadratic: float = 1e3
    orca_slack_linear: float = 20.0
    orca_slack_quadratic: float = 200.0
    min_speed: float = 0.0
    orca_steps: int = 3
    cell_neighbours: int = 6
    cell_tilt: float = 0.25
    tilt_all: bool = True
    max_polytope_planes: int = 12
    stall_speed: float = 0.02
    stall_distance: float = 0.1
    stall_time: float = 2.0
    stall_time_robot: float = 6.0
    recovery_time: float = 1.5
    recovery_speed: float = 0.3
    approach: ApproachConfig | None = None
    approach_range: float = 1.0
    approach_deviation: float = 0.15
    osqp_max_iter: int = 1000
    osqp_eps: float = 1e-3
    osqp_check_every: int = 5
    orca: OrcaConfig = field(default_factory=OrcaConfig)
    polytope: PolytopeConfig = field(default_factory=PolytopeConfig)

    @classmethod
    def for_robot(
        cls,
        spec: RobotSpec,
        dt: float = 0.1,
        horizon: int = 12,
        safety_margin: float = 0.05,
        reverse_fraction: float = 0.5,
    ) -> MpcConfig:
        """Defaults for a robot: radii spec.radius + safety_margin [m], its speed limit,
        reversing at up to `reverse_fraction` of it (the Wheeltec firmware and a unicycle
        both back up: without it a car can neither back out of a corner nor correct an
        overshoot at its goal, and the linearised model of a robot at rest sees no way
        forward past an obstacle), and a free-space box that holds the distance covered
        over the horizon."""
        radius = spec.radius + safety_margin
        reach = spec.max_speed * dt * horizon
        min_speed = -reverse_fraction * spec.max_speed
        approach = None
        if spec.min_turn_radius > 0.0 and min_speed < 0.0:
            # A quarter above the smallest radius leaves the MPC steering to correct with.
            approach = ApproachConfig(
                radius=1.25 * spec.min_turn_radius,
                tolerance=0.4 * cls.stall_distance,
                speed=min(0.4, spec.max_speed),
                reverse_speed=min(0.3, -min_speed),
                accel=0.5 * spec.max_accel,
            )
        return cls(
            dt=dt,
            horizon=horizon,
            min_speed=min_speed,
            tilt_all=spec.min_turn_radius <= 0.0,
            approach=approach,
            orca=OrcaConfig(radius=radius, time_step=dt, max_speed=spec.max_speed),
            polytope=PolytopeConfig(
                box_half_size=max(2.0, reach + 2.0 * radius), robot_radius=radius
            ),
        )


@dataclass(frozen=True)
class MpcDiagnostics:
    """What one control step did.

    Attributes:
        status: OSQP status text, or "invalid_input" / "solver_failure" when braking.
        braking: the command is the braking command.
        step_time_s: wall time of the whole step [s].
        qp_time_s: wall time of the OSQP update and solve [s].
        iterations: OSQP iterations (0 when not solved).
        slack_polytope: largest polytope slack [m].
        slack_orca: largest ORCA slack [m/s].
        neighbours: neighbours given ORCA half-planes.
        polytope_planes: free-space half-planes used (obstacle, cell and box planes).
        recovering: the robot is backing out of a stall (see MpcConfig.stall_time).
        approaching: the robot tracks its final-approach path (MpcConfig.approach).
    """

    status: str
    braking: bool
    step_time_s: float
    qp_time_s: float = 0.0
    iterations: int = 0
    slack_polytope: float = 0.0
    slack_orca: float = 0.0
    neighbours: int = 0
    polytope_planes: int = 0
    recovering: bool = False
    approaching: bool = False


@dataclass(frozen=True)
class MpcOutput:
    """Result of `MpcController.step`.

    Attributes:
        command: the Twist to send.
        predicted: (N + 1, 3) predicted poses `[x, y, yaw]` from now (metres, rad); only the
            current pose when braking.
        diagnostics: timings, solver status, slack.
    """

    command: Twist
    predicted: np.ndarray
    diagnostics: MpcDiagnostics


_LIN_ROWS = NX * NX + NX * NU + NX  # per step: A_k, B_k (row-major), c_k


@cache
def _linearisation(spec: RobotSpec, dt: float, horizon: int) -> ca.Function:
    """CasADi function (x0 (3,), U (2, N)) -> L (_LIN_ROWS, N), built once per robot type.

    Column k of L holds A_k, B_k (row-major) and c_k of `x_{k+1} ~ A_k x_k + B_k u_k + c_k`
    around the rollout of x0 under U (one RK4 step per dt).
    """
    model = make_model(spec)
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    k1 = model.casadi_rhs(x, u)
    k2 = model.casadi_rhs(x + 0.5 * dt * k1, u)
    k3 = model.casadi_rhs(x + 0.5 * dt * k2, u)
    k4 = model.casadi_rhs(x + dt * k3, u)
    x_next = x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    a, b = ca.jacobian(x_next, x), ca.jacobian(x_next, u)
    step = ca.Function(
        "linear_step",
        [x, u],
        [x_next, ca.vertcat(ca.vec(a.T), ca.vec(b.T), x_next - a @ x - b @ u)],
    )
    x0, us = ca.SX.sym("x0", NX), ca.SX.sym("U", NU, horizon)
    columns, xk = [], x0
    for k in range(horizon):
        xk, column = step(xk, us[:, k])
        columns.append(column)
    return ca.Function("linearise", [x0, us], [ca.densify(ca.horzcat(*columns))])


class _Linearisation:
    """Zero-copy evaluation of the linearisation through CasADi's buffer interface.

    Calling a CasADi Function with numpy arrays costs tens of microseconds of conversion;
    the buffer evaluates in place.
    """

    def __init__(self, function: ca.Function, horizon: int) -> None:
        self._x0 = np.zeros(NX)
        self._u = np.zeros(NU * horizon)
        self._out = np.zeros(_LIN_ROWS * horizon)
        self._horizon = horizon
        self._buffer, self._evaluate = function.buffer()
        self._buffer.set_arg(0, memoryview(self._x0))
        self._buffer.set_arg(1, memoryview(self._u))
        self._buffer.set_res(0, memoryview(self._out))

    def __call__(
        self, x0: np.ndarray, u_nominal: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A (N, 3, 3), B (N, 3, 2), c (N, 3) along pose x0 (3,) and inputs u_nominal (N, 2)."""
        self._x0[:] = x0
        self._u[:] = u_nominal.ravel()  # U (2, N) column-major
        self._evaluate()
        out = self._out.reshape(self._horizon, _LIN_ROWS)
        a = out[:, : NX * NX].reshape(-1, NX, NX)
        b = out[:, NX * NX : NX * (NX + NU)].reshape(-1, NX, NU)
        return a, b, out[:, NX * (NX + NU) :]


class _Pattern:
    """Fixed sparsity pattern of a matrix assembled from blocks of (row, col) entries."""

    def __init__(self) -> None:
        self._rows: list[np.ndarray] = []
        self._cols: list[np.ndarray] = []
        self.size = 0

    def add(self, rows: np.ndarray, cols: np.ndarray) -> slice:
        """Register entries (broadcast, raveled C-order); returns their slice of the values."""
        rows, cols = np.broadcast_arrays(rows, cols)
        self._rows.append(rows.ravel())
        self._cols.append(cols.ravel())
        start, self.size = self.size, self.size + rows.size
        return slice(start, self.size)

    def csc(self, values: np.ndarray, shape: tuple[int, int]) -> tuple[sp.csc_matrix, np.ndarray]:
        """(CSC matrix with `values`, permutation taking block-order values to CSC order)."""
        rows, cols = np.concatenate(self._rows), np.concatenate(self._cols)
        tags = np.arange(1, self.size + 1, dtype=np.float64)
        tagged = sp.coo_matrix((tags, (rows, cols)), shape=shape).tocsc()
        tagged.sort_indices()
        if tagged.nnz != self.size:
            raise AssertionError("duplicate entries in a QP sparsity pattern")
        perm = tagged.data.astype(np.int64) - 1
        return sp.csc_matrix((values[perm], tagged.indices, tagged.indptr), shape=shape), perm


def _met(p0: np.ndarray, target: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """(K,) whether a robot at p0 (2,) [m] bound for target (2,) [m] meets each of
    neighbours (K, 4) `[x, y, vx, vy]`: in its way (within 45 degrees of the direction to
    the target) or closing in faster than _MOVING."""
    rel, aim = neighbours[:, :2] - p0, target - p0
    gap = np.linalg.norm(rel, axis=1)
    return ((rel @ aim > np.cos(np.pi / 4) * gap * np.linalg.norm(aim))
            | (np.sum(neighbours[:, 2:4] * rel, axis=1) < -_MOVING * gap))


def _toward_zero(value: np.ndarray, step: np.ndarray) -> np.ndarray:
    return np.sign(value) * np.maximum(np.abs(value) - step, 0.0)


class MpcController:
    """One robot's MPC. Not thread-safe; one instance per robot.

    Args:
        spec: the robot's limits (kind "ackermann" or "point").
        config: MPC parameters, e.g. `MpcConfig.for_robot(spec)`.
    """

    def __init__(self, spec: RobotSpec, config: MpcConfig) -> None:
        if not 1 <= config.orca_steps <= config.horizon:
            raise ValueError("orca_steps must lie in 1..horizon")
        self.spec = spec
        self.config = config
        self.model = make_model(spec)
        self.events = {
            "invalid_input": 0,
            "solver_failure": 0,
            "invalid_neighbour": 0,
            "recovery": 0,
            "safety_cut": 0,
            "safety_brake": 0,
        }
        self._linearise = _Linearisation(
            _linearisation(spec, config.dt, config.horizon), config.horizon
        )
        self._u_max = self.model.input_max
        self._u_min = np.array([config.min_speed, -self._u_max[1]])
        self._du_max = self.model.input_rate_max * config.dt
        self._reach = spec.max_speed * config.dt * np.arange(1, config.horizon + 1)
        # Two robots this far apart can meet within one period [m].
        self._cell_reach = 2.0 * (config.polytope.robot_radius + spec.max_speed * config.dt)
        self._u_prev = np.zeros(NU)
        self._u_nominal: np.ndarray | None = None
        self._can_recover = config.min_speed < 0.0
        self._stall_steps = max(int(round(config.stall_time / config.dt)), 1)
        self._stall_steps_robot = max(int(round(config.stall_time_robot / config.dt)), 1)
        self._recovery_steps = max(int(round(config.recovery_time / config.dt)), 1)
        self._stalled = 0
        # The map's edges near the robot (`_near_edges`): the map, the centre and the set.
        self._edges: tuple[ObstacleEdges | None, np.ndarray, ObstacleEdges] = (
            None, np.full(2, np.inf), _NO_EDGES)
        self._recovery: np.ndarray | None = None  # reverse arc being tracked (M, 2) [m]
        self._recovery_step = 0
        # The approach path being tracked: positions (K + 1, 2) [m], directions (K,), the
        # point it leads to (2,) [m] and the current step.
        self._approach: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._approach_step = 0
        self._planes = (np.zeros((0, 2)), np.zeros(0))  # last free-space rows, relative
        # The one-step check's planes (obstacles first), their offsets and each plane's
        # neighbour's |v| (v . n), 0 on obstacle planes (see _set_polytope).
        self._hard: tuple[np.ndarray, np.ndarray, np.ndarray] = (
            np.zeros((0, 2)), np.zeros(0), np.zeros(0))
        self._obstacle_planes = 0  # how many of them come from obstacles (the first ones)
        self._build_qp()

    def reset(self) -> None:
        """Forget the last command and the warm start (robot known to be at rest)."""
        self._u_prev = np.zeros(NU)
        self._u_nominal = None
        self._stalled = 0
        self._recovery = None
        self._approach = None
        self._qp.warm_start(x=np.zeros(self._n), y=np.zeros(self._m))

    # ------------------------------------------------------------------ QP structure
    def _build_qp(self) -> None:
        c = self.config
        n_steps, n_planes = c.horizon, c.max_polytope_planes
        n_nb = c.orca.max_neighbours
        ix = np.arange(NX * n_steps).reshape(n_steps, NX)  # x_1..x_N
        iu = NX * n_steps + np.arange(NU * n_steps).reshape(n_steps, NU)  # u_0..u_{N-1}
        i_sp = NX * n_steps + NU * n_steps + np.arange(n_steps)
        i_so = i_sp[-1] + 1 + np.arange(n_nb)
        n = int(i_so[-1]) + 1 if n_nb else int(i_sp[-1]) + 1

        r_dyn = np.arange(NX * n_steps).reshape(n_steps, NX)
        r_ubox = r_dyn.size + np.arange(NU * n_steps).reshape(n_steps, NU)
        r_rate = r_ubox.size + r_dyn.size + np.arange(NU * n_steps).reshape(n_steps, NU)
        r_slack = 2 * r_ubox.size + r_dyn.size + np.arange(n_steps + n_nb)
        r_poly = r_slack[-1] + 1 + np.arange(n_steps * n_planes).reshape(n_steps, n_planes)
        n_orca = c.orca_steps
        r_orca = r_poly.size + r_slack[-1] + 1 + np.arange(n_orca * n_nb).reshape(n_orca, n_nb)
        m = r_orca.size + r_slack[-1] + 1 + r_poly.size

        pat = _Pattern()
        self._s_dyn_a = pat.add(r_dyn[1:, :, None], ix[:-1, None, :])  # -A_k x_k, k >= 1
        self._s_dyn_b = pat.add(r_dyn[:, :, None], iu[:, None, :])  # -B_k u_k
        fixed = [
            (pat.add(r_dyn, ix), 1.0),  # x_{k+1}
            (pat.add(r_ubox, iu), 1.0),
            (pat.add(r_rate, iu), 1.0),  # u_k - u_{k-1}
            (pat.add(r_rate[1:], iu[:-1]), -1.0),
            (pat.add(r_slack, np.concatenate([i_sp, i_so])), 1.0),
            (pat.add(r_poly, i_sp[:, None]), -1.0),
        ]
        self._s_poly = pat.add(r_poly[:, :, None], ix[:, None, :2])
        # Step velocity (p'_{k+1} - p'_k) / dt, k = 0..K-1 (p'_0 = 0 is no variable).
        self._s_orca_next = pat.add(r_orca[:, :, None], ix[:n_orca, None, :2])
        self._s_orca_prev = pat.add(r_orca[1:, :, None], ix[: n_orca - 1, None, :2])
        s_orca_slack = pat.add(r_orca, i_so[None, :])
        self._ax = np.ones(pat.size)
        for s, value in fixed:
            self._ax[s] = value
        self._ax[s_orca_slack] = -c.dt
        a_mat, self._a_perm = pat.csc(self._ax, (m, n))

        # Cost 0.5 z'Pz + q'z; P is constant.
        diag = np.zeros(n)
        w_pos = np.full(n_steps, 2.0 * c.weight_position)
        w_pos[-1] *= c.weight_terminal
        diag[ix[:, 0]] = w_pos
        diag[ix[:, 1]] = w_pos
        rate_w = 2.0 * np.array([c.weight_speed_rate, c.weight_turn_rate])
        diag[iu] = 2.0 * np.array([c.weight_speed, c.weight_turn]) + rate_w
        diag[iu[:-1]] += rate_w  # u_k appears in the rates into and out of step k
        diag[i_sp] = 2.0 * c.polytope_slack_quadratic
        diag[i_so] = 2.0 * c.orca_slack_quadratic
        off = sp.coo_matrix(
            (np.broadcast_to(-rate_w, iu[1:].shape).ravel(), (iu[:-1].ravel(), iu[1:].ravel())),
            shape=(n, n),
        )
        p_mat = sp.triu(sp.diags(diag) + off, format="csc")
        self._w_pos, self._rate_w, self._w_speed = w_pos, rate_w, 2.0 * c.weight_speed

        self._q = np.zeros(n)
        self._q[i_sp] = c.polytope_slack_linear
        self._q[i_so] = c.orca_slack_linear
        self._l = np.full(m, -np.inf)
        self._u = np.full(m, np.inf)
        self._l[r_ubox] = self._u_min
        self._u[r_ubox] = self._u_max
        self._l[r_rate] = -self._du_max
        self._u[r_rate] = self._du_max
        self._l[r_slack] = 0.0

        self._ix, self._iu, self._i_sp, self._i_so = ix, iu, i_sp, i_so
        self._r_dyn, self._r_rate, self._r_poly, self._r_orca = r_dyn, r_rate, r_poly, r_orca
        self._n, self._m = n, m
        self._qp = osqp.OSQP()
        self._qp.setup(
            p_mat,
            self._q,
            a_mat,
            self._l,
            self._u,
            verbose=False,
            warm_starting=True,
            polishing=False,
            eps_abs=c.osqp_eps,
            eps_rel=c.osqp_eps,
            max_iter=c.osqp_max_iter,
            check_termination=c.osqp_check_every,
            # OSQP's default picks the rho update interval from measured setup time, which
            # makes runs irreproducible; a fixed interval does not.
            adaptive_rho_interval=25,
        )

    # ------------------------------------------------------------------ control step
    def step(
        self,
        pose: np.ndarray | None,
        reference: np.ndarray | None,
        neighbours: np.ndarray | None = None,
        obstacles: ObstacleEdges | None = None,
    ) -> MpcOutput:
        """One control step.

        Args:
            pose: (3,) `[x, y, yaw]` (metres, rad) from mocap, or None if unknown.
            reference: (K, 2) reference positions [m] at t, t + dt, ..., t + (K-1) dt
                (row 0 is now); rows beyond N + 1 are ignored, a short window is padded
                with its last row. None or empty if unknown.
            neighbours: (J, 4) other robots `[x, y, vx, vy]` (metres, m/s), any number;
                those within ORCA's range are used (ORCA and the QP's cell: the nearest;
                the one-step check: all that could meet the robot within one period),
                rows with NaN are dropped.
            obstacles: the map's obstacle edges; None for free space.
        Returns:
            MpcOutput; `Twist(0, 0)` when braking.
        """
        t0 = time.perf_counter()
        c = self.config
        pose_ok = pose is not None and np.shape(pose) == (3,) and np.all(np.isfinite(pose))
        ref = None if reference is None else np.asarray(reference, dtype=np.float64)
        ref_ok = (
            ref is not None
            and ref.ndim == 2
            and ref.shape[0] >= 1
            and ref.shape[1] == 2
            and np.all(np.isfinite(ref))
        )
        if not (pose_ok and ref_ok):
            return self._brake("invalid_input", pose if pose_ok else None, t0)
        x0 = np.asarray(pose, dtype=np.float64)
        p0 = x0[:2]
        n_steps = c.horizon
        ref = ref[: n_steps + 1]
        if len(ref) < n_steps + 1:
            ref = np.concatenate([ref, np.repeat(ref[-1:], n_steps + 1 - len(ref), axis=0)])
        far = float(np.linalg.norm(ref[-1] - p0)) > c.stall_distance
        nb = self._select(x0, neighbours)
        speed_sign: float | np.ndarray = 1.0
        recovering = self._recovery is not None
        if recovering:
            ref = self._recovery[self._recovery_step : self._recovery_step + n_steps + 1]
            self._recovery_step += 1
            speed_sign = -1.0
        elif self._approach_window(p0, ref):
            ref, speed_sign = self._approach_reference(
                x0, ref[-1].copy(), lambda: self._free(p0, nb, obstacles))
        v_ref = speed_sign * np.minimum(
            np.linalg.norm(np.diff(ref, axis=0), axis=1) / c.dt, self._u_max[0]
        )
        # Reference governor: pull reference points that are out of reach at full speed
        # towards the robot, so a robot held back (by ORCA, in a jam) is not pulled with an
        # ever growing force that would outweigh the slack penalties.
        ref_local = ref[1:] - p0
        dist = np.linalg.norm(ref_local, axis=1)
        ref_local *= np.minimum(1.0, self._reach / np.maximum(dist, 1e-9))[:, None]

        # Linearisation along the shifted previous solution (cold start: reference speed).
        if self._u_nominal is None:
            self._u_nominal = np.stack([v_ref, np.zeros(n_steps)], axis=1)
        a, b, cc = self._linearise(x0, self._u_nominal)
        self._ax[self._s_dyn_a] = -a[1:].ravel()
        self._ax[self._s_dyn_b] = -b.ravel()
        # The QP works in coordinates relative to the current pose x0 (well scaled wherever
        # the robot is): x'_{k+1} = A_k x'_k + B_k u_k + c_k + (A_k - I) x0, x'_0 = 0.
        dyn = cc + a @ x0 - x0
        self._l[self._r_dyn] = dyn
        self._u[self._r_dyn] = dyn

        # Input rate of u_0 against the last command.
        self._l[self._r_rate[0]] = self._u_prev - self._du_max
        self._u[self._r_rate[0]] = self._u_prev + self._du_max

        # Cost: tracking and speed reference, rate of u_0 against the last command.
        q = self._q
        q[self._ix[:, :2]] = -self._w_pos[:, None] * ref_local
        q[self._iu[:, 0]] = -self._w_speed * v_ref
        q[self._iu[:, 1]] = 0.0
        q[self._iu[0]] -= self._rate_w * self._u_prev

        n_planes = self._set_polytope(p0, p0 + ref_local[-1], obstacles, nb)
        n_nb = self._set_orca(x0, nb[: c.orca.max_neighbours])

        t_qp = time.perf_counter()
        self._qp.update(q=q, l=self._l, u=self._u, Ax=self._ax[self._a_perm])
        result = self._qp.solve(raise_error=False)
        qp_time = time.perf_counter() - t_qp
        z = result.x
        status = result.info.status
        if status not in _OK_STATUS or z is None or not np.all(np.isfinite(z)):
            self._qp.warm_start(x=np.zeros(self._n), y=np.zeros(self._m))
            return self._brake("solver_failure", x0, t0)

        u_seq = z[self._iu]
        # Clip away solver tolerance so the command never breaks a limit.
        u0 = np.clip(u_seq[0], self._u_prev - self._du_max, self._u_prev + self._du_max)
        u0 = np.clip(u0, self._u_min, self._u_max)
        u0 = self._safe_command(x0, u0)
        self._u_prev = u0
        self._u_nominal = np.concatenate([u_seq[1:], u_seq[-1:]])
        if recovering and self._recovery_step >= self._recovery_steps:
            self._recovery, self._u_nominal = None, None  # resume: cold start
        elif self._can_recover and not recovering:
            self._stalled = self._stalled + 1 if far and abs(u0[0]) < c.stall_speed else 0
            first = self._blocking_plane(x0[2]) if self._stalled else None
            # Held up by a neighbour's cell: most likely a queue that will move on.
            by_robot = first is not None and first >= self._obstacle_planes
            if self._stalled >= (self._stall_steps_robot if by_robot else self._stall_steps):
                self._start_recovery(x0, ref[-1])
        predicted = np.concatenate([x0[None], x0 + z[self._ix]])
        diagnostics = MpcDiagnostics(
            status=status,
            braking=False,
            step_time_s=time.perf_counter() - t0,
            qp_time_s=qp_time,
            iterations=int(result.info.iter),
            slack_polytope=float(np.max(z[self._i_sp])),
            slack_orca=float(np.max(z[self._i_so], initial=0.0)),
            neighbours=n_nb,
            polytope_planes=n_planes,
            recovering=recovering,
            approaching=self._approach is not None,
        )
        return MpcOutput(self.model.twist(u0), predicted, diagnostics)

    def _safe_command(self, x0: np.ndarray, u0: np.ndarray) -> np.ndarray:
        """The command (2,), its speed cut (and if need be its turn straightened) so that
        the position after one period stays inside this step's free-space polygon and
        buffered Voronoi cell, both widened by half the safety margin, as hard
        constraints; the distance needed to brake from that speed (v^2 / 2 a along the new
        heading) must fit too, against a neighbour's plane less what the neighbour's own
        braking takes it away, so full braking is always left safe: a robot that met a
        wall at speed would otherwise brake into it (measured 6 mm past the margin in the
        orca baseline), and two robots closing in on each other side by side at 1 m/s
        came to 0.372 m (2 r = 0.4 m) in env1 dense at 500 robots.

        The QP's slack lets it leave them by a little; this one-step check, on the exact
        (not centre-clamped) planes, makes the guarantee hard: robots whose next positions
        are in their widened cells stay 2 * radius + margin apart, and no robot comes
        closer than radius + margin / 2 to an obstacle; the margin left over lets a robot
        that touches a plane still steer away from it. Keeps the QP's command where it is
        safe; otherwise the fastest safe speed with the QP's turn, then with the turn
        eased towards straight (as far as its rate limit allows; braking along the
        heading assumes it: a robot braking while it keeps turning hard towards a wall
        curls into it, measured 48 mm past the radius in the orca baseline at 500
        robots), down to full braking, which is kept even if it is not safe.
        """
        normals, offsets, away = self._hard
        v0 = float(u0[0])
        if len(offsets) == 0 or v0 == 0.0:
            return u0
        dt = self.config.dt
        per_v2 = dt / (2.0 * self._du_max[0])  # braking distance per (m/s)^2: 1 / 2a [s^2/m]
        # Quick accept (most steps): the step and the stop after it fit even if both went
        # straight at every plane, so the check below would keep the command as it is.
        reach = dt * abs(v0) + np.maximum((v0 * v0 - away) * per_v2, 0.0)
        if bool(np.all(reach < offsets)):
            return u0
        brake = float(_toward_zero(self._u_prev[:1], self._du_max[:1])[0])
        brake = brake if brake * v0 > 0.0 else 0.0
        speeds = v0 + (brake - v0) * _SAFETY_FRACTIONS  # from v0 down to full braking
        straighter = float(_toward_zero(self._u_prev[1:], self._du_max[1:])[0])
        turns = [float(u0[1])] + ([straighter] if straighter != u0[1] else [])
        for turn in turns:
            rate = self.model.pose_rate(x0, np.stack([speeds, np.full_like(speeds, turn)]))[2]
            yaw = x0[2] + 0.5 * dt * rate
            step = (dt * speeds)[:, None] * np.column_stack([np.cos(yaw), np.sin(yaw)])
            excess = step @ normals.T - offsets
            # A robot already inside a plane's band (offset 0) may only leave it, at a slope
            # of at least _ESCAPE_SLOPE: moving along the plane by its measured pose, heading
            # noise ratcheted a car stuck beside a wall 25 mm into its radius (lab batch run,
            # 3 mm / 0.03 rad pose noise).
            excess[:, offsets <= 0.0] += _ESCAPE_SLOPE * dt * np.abs(speeds)[:, None]
            heading = x0[2] + dt * rate
            # Both the position after the step and where braking from there ends (v |v| / 2a
            # along the new heading): past an obstacle plane, or past a neighbour's plane
            # by more than the neighbour's own stop takes it away (a file's follower and
            # its leader stop alike).
            stop = (speeds * np.abs(speeds) * per_v2)[:, None] * (
                np.column_stack([np.cos(heading), np.sin(heading)]) @ normals.T)
            stop -= away * per_v2
            excess += np.maximum(stop, 0.0)
            ok = np.flatnonzero(excess.max(axis=1) <= 0.0)
            if len(ok):
                if ok[0] > 0 or turn != u0[1]:
                    self.events["safety_cut"] += 1
                return np.array([speeds[ok[0]], turn])
        self.events["safety_brake"] += 1
        return np.array([brake, turns[-1]])

    def _approach_window(self, p0: np.ndarray, window: np.ndarray) -> bool:
        """Whether this step tracks an approach path to window's last point (the window
        (N + 1, 2) [m] comes to rest there near p0 (2,) [m]; see MpcConfig.approach)."""
        c = self.config
        dist = float(np.linalg.norm(window[-1] - p0))
        resting = float(np.abs(window[-1] - window[-2]).max()) < 1e-9
        if (c.approach is None or not resting or dist > c.approach_range
                or dist <= 0.5 * c.stall_distance):
            self._approach = None
            return False
        # Between half the stall distance and it, an approach under way goes on.
        return dist > c.stall_distance or self._approach is not None

    def _approach_reference(self, x0: np.ndarray, goal: np.ndarray,
                            free: Callable[[], Callable[[np.ndarray], bool]]
                            ) -> tuple[np.ndarray, np.ndarray]:
        """This step's window of the approach path to goal (2,) [m], planned from pose x0
        (3,) where there is none yet (see MpcConfig.approach_deviation), among the paths
        that `free()`'s test (`_free`) passes where one does: positions (N + 1, 2) [m] and
        each step's direction (N,) (+1 / -1)."""
        c = self.config
        n = c.horizon
        speed = float(self._u_prev[0])
        if self._approach is not None:
            points, _, target = self._approach
            k = min(self._approach_step, len(points) - 1)
            ended = k == len(points) - 1 and abs(speed) < c.stall_speed
            off = float(np.linalg.norm(points[k] - x0[:2])) > c.approach_deviation
            if ended or off or float(np.abs(target - goal).max()) > 1e-9:
                self._approach = None
        if self._approach is None:
            moving = float(np.sign(speed)) if abs(speed) > c.stall_speed else 0.0
            path = plan_approach(x0, goal, c.approach, moving, free())
            along = speed if np.sign(speed) == path.first_direction else 0.0
            points, directions = sample_path(path, c.approach, c.dt, along)
            self._approach, self._approach_step = (points, directions, goal.copy()), 0
            self._u_nominal = None  # linearise along the path's own speeds
        points, directions, _ = self._approach
        k = self._approach_step
        self._approach_step += 1
        rows = np.minimum(np.arange(k, k + n + 1), len(points) - 1)
        steps = np.minimum(np.arange(k, k + n), max(len(directions) - 1, 0))
        return points[rows], (directions[steps] if len(directions) else np.ones(n))

    def _free(self, p0: np.ndarray, neighbours: np.ndarray, obstacles: ObstacleEdges | None
              ) -> Callable[[np.ndarray], bool]:
        """Whether a path's points (M, 2) [m] keep the robot 2 radius + margin from the
        neighbours (k, 4) and radius + margin from the obstacles, or where it is closer
        already at p0 (2,) [m], no closer than it is."""
        buffer = self.config.polytope.robot_radius
        others = neighbours[:, :2]
        edges = self._near_edges(p0, obstacles)
        keep_robots = np.minimum(np.linalg.norm(others - p0, axis=1) - 1e-3,
                                 self.spec.radius + buffer)
        keep_walls = min(float(edges.distance(p0[None])[0]) - 1e-3, buffer)

        def free(points: np.ndarray) -> bool:
            if len(others) and np.any(np.linalg.norm(points[:, None] - others[None], axis=2)
                                      < keep_robots):
                return False
            return bool(np.all(edges.distance(points) >= keep_walls))

        return free

    def _blocking_plane(self, yaw: float) -> int | None:
        """Index of the free-space row that driving straight ahead along yaw [rad] meets
        first, or None."""
        normals, offsets = self._planes
        towards = normals @ np.array([np.cos(yaw), np.sin(yaw)])
        ahead = np.flatnonzero(towards > 1e-6)
        if len(ahead) == 0:
            return None
        return int(ahead[np.argmin(offsets[ahead] / towards[ahead])])

    def _start_recovery(self, x0: np.ndarray, target: np.ndarray) -> None:
        """Back out of a stall: a reverse arc (world frame) whose turn points the nose away
        from the free-space plane that blocks driving straight ahead first (or towards
        `target` (2,) [m] when none blocks); see MpcConfig.stall_time."""
        c = self.config
        heading = np.array([np.cos(x0[2]), np.sin(x0[2])])
        left = np.array([-heading[1], heading[0]])
        first = self._blocking_plane(x0[2])
        if first is not None:
            turn = -np.sign(self._planes[0][first] @ left)  # +1: the nose turns left
        else:
            turn = np.sign((target - x0[:2]) @ left)
        turn = turn if turn != 0.0 else 1.0
        # Reversing (v < 0) turns the nose left (yaw rate > 0) with the wheels to the right.
        steer = -turn * 0.9 * self._u_max[1]
        inputs = np.tile([-c.recovery_speed, steer], (self._recovery_steps, 1))
        poses = [x0]
        for u in inputs:
            poses.append(poses[-1] + c.dt * np.asarray(self.model.pose_rate(poses[-1], u)))
        arc = np.array(poses)[:, :2]
        self._recovery = np.concatenate([arc, np.repeat(arc[-1:], c.horizon, axis=0)])
        self._recovery_step = 0
        self._stalled = 0
        # The arc stands still at its end, which a horizon longer than the arc reaches.
        standing = np.tile([0.0, steer], (max(c.horizon - len(inputs), 0), 1))
        self._u_nominal = np.concatenate([inputs, standing])[: c.horizon]
        self.events["recovery"] += 1

    def _select(self, x0: np.ndarray, neighbours: np.ndarray | None) -> np.ndarray:
        """Neighbours (k, 4) `[x, y, vx, vy]` the step uses: finite rows within ORCA's
        neighbour range, nearest first (all of them: ORCA and the QP take the nearest,
        the one-step check every one within reach)."""
        if neighbours is None or len(neighbours) == 0:
            return np.zeros((0, 4))
        nb = np.asarray(neighbours, dtype=np.float64).reshape(-1, 4)
        finite = np.all(np.isfinite(nb), axis=1)
        if not finite.all():
            self.events["invalid_neighbour"] += 1
            nb = nb[finite]
        d2 = np.sum((nb[:, :2] - x0[:2]) ** 2, axis=1)
        near = np.flatnonzero(d2 <= self.config.orca.neighbour_range**2)
        return nb[near[np.argsort(d2[near], kind="stable")]]

    def _set_polytope(
        self,
        p0: np.ndarray,
        target: np.ndarray,
        obstacles: ObstacleEdges | None,
        neighbours: np.ndarray,
    ) -> int:
        """Free-space rows of the QP for this step: the free-space polygon (obstacle planes,
        nearest first) cut by the tilted buffered Voronoi cell among the nearest
        `cell_neighbours` of neighbours (k, 4) (nearest first); returns the number of
        half-planes used. Also sets the one-step check's planes: every obstacle plane and
        the untilted cell among every neighbour that could meet the robot within a period
        (untilted, the pairwise distance itself is what each step keeps, so the bound
        carries over from step to step; the tilt is the QP's preference only)."""
        c = self.config
        poly = free_polytope(p0, target, self._near_edges(p0, obstacles), c.polytope,
                             clamp=False)
        buffer = c.polytope.robot_radius
        near = neighbours[: c.cell_neighbours]
        tilt = c.cell_tilt if c.tilt_all else np.where(_met(p0, target, near), c.cell_tilt, 0.0)
        cell = buffered_voronoi(p0, near[:, :2], buffer, tilt)
        # free_polytope puts the 4 box sides last; the box holds more than the horizon's
        # reach, so its sides never bind and are left out.
        box = len(poly) - 4
        normals_qp = np.concatenate([poly.normals[:box], cell.normals])
        exact_qp = np.concatenate([poly.offsets[:box], cell.offsets]) - normals_qp @ p0
        k = min(len(exact_qp), c.max_polytope_planes)
        normals = np.zeros((c.max_polytope_planes, 2))
        offsets = np.full(c.max_polytope_planes, np.inf)
        normals[:k] = normals_qp[:k]
        offsets[:k] = np.maximum(exact_qp[:k], 0.0)  # the QP's rows never cut off the centre
        # Step s's cell planes move on by s dt times the neighbour's speed away from us.
        away = np.zeros(c.max_polytope_planes)
        n_cell = max(k - box, 0)
        away[box : box + n_cell] = np.maximum(
            np.sum(cell.normals * near[:, 2:4], axis=1), 0.0)[:n_cell]
        rows = offsets + c.dt * np.arange(1, c.horizon + 1)[:, None] * away
        self._planes = (normals[:k], offsets[:k])
        self._obstacle_planes = min(box, k)
        # Neighbours come nearest first: those within reach of a period are the first ones.
        within = int(np.count_nonzero(
            np.sum((neighbours[:, :2] - p0) ** 2, axis=1) <= self._cell_reach**2))
        hard_normals, hard_offsets = poly.normals[:box], poly.offsets[:box]
        away = np.zeros(box)
        if within:
            hard_cell = buffered_voronoi(p0, neighbours[:within, :2], buffer, clamp=False)
            hard_normals = np.concatenate([hard_normals, hard_cell.normals])
            hard_offsets = np.concatenate([hard_offsets, hard_cell.offsets])
            # |v| (v . n) [m^2/s^2] of each neighbour: 2a times how far its braking takes
            # it away along the plane's normal.
            nb_v = neighbours[:within, 2:4]
            away = np.concatenate([away, np.linalg.norm(nb_v, axis=1)
                                   * np.sum(hard_cell.normals * nb_v, axis=1)])
        exact = hard_offsets - hard_normals @ p0
        # The one-step check allows half the safety margin beyond the exact planes: never
        # closer than radius + margin / 2 to an obstacle, 2 radius + margin to a robot.
        margin = buffer - self.spec.radius
        self._hard = (hard_normals, np.maximum(exact + 0.5 * margin, 0.0), away)
        self._ax[self._s_poly].reshape(c.horizon, -1)[:] = normals.ravel()
        self._u[self._r_poly] = rows
        return k

    def _near_edges(self, p0: np.ndarray, obstacles: ObstacleEdges | None) -> ObstacleEdges:
        """The edges of `obstacles` that a free-space polygon around p0 (2,) [m] may use:
        those within the polygon's box (plus the radius) of a centre kept until the robot
        has moved `_EDGE_PAD` from it (the map's edge search is a scan of every edge; the
        polygon does not depend on which superset it gets)."""
        source, centre, near = self._edges
        if obstacles is None:
            return _NO_EDGES
        if obstacles is not source or np.abs(p0 - centre).max() > _EDGE_PAD:
            reach = self.config.polytope.box_half_size + self.config.polytope.robot_radius \
                + _EDGE_PAD
            near = obstacles.subset(obstacles.near(p0 - reach, p0 + reach))
            self._edges = (obstacles, p0.copy(), near)
        return near

    def _set_orca(self, x0: np.ndarray, nb: np.ndarray) -> int:
        """ORCA rows of the QP for neighbours nb (k, 4); returns the number used."""
        c = self.config
        normals = np.zeros((c.orca.max_neighbours, 2))
        bounds = np.full(c.orca.max_neighbours, np.inf)
        k = len(nb)
        if k:
            heading = np.array([np.cos(x0[2]), np.sin(x0[2])])
            velocity = self._u_prev[0] * heading
            # First-step velocities the robot can reach: along its heading, within the
            # speed bounds and the acceleration limit.
            v_lo = max(self._u_min[0], self._u_prev[0] - self._du_max[0])
            v_hi = min(self._u_max[0], self._u_prev[0] + self._du_max[0])
            reachable = (v_lo + (v_hi - v_lo) * _REACH_FRACTIONS)[:, None] * heading
            planes = relax_to_feasible(
                orca_halfplanes(x0[:2], velocity, nb[:, :2], nb[:, 2:], c.orca), reachable
            )
            normals[:k] = planes.normals
            # n . (p'_{k+1} - p'_k) / dt <= b + slack, for k = 0..orca_steps-1
            bounds[:k] = c.dt * planes.offsets
        steps = c.orca_steps
        self._ax[self._s_orca_next].reshape(steps, -1)[:] = normals.ravel()
        self._ax[self._s_orca_prev].reshape(steps - 1, -1)[:] = -normals.ravel()
        self._u[self._r_orca] = bounds
        return k

    def _brake(self, reason: str, pose: np.ndarray | None, t0: float) -> MpcOutput:
        """Braking command; the firmware ramps speed (and steering) down at its limits."""
        self.events[reason] += 1
        self._u_prev = _toward_zero(self._u_prev, self._du_max)
        self._u_nominal = None
        self._recovery = None
        predicted = np.full((1, NX), np.nan) if pose is None else np.asarray(pose)[None]
        diagnostics = MpcDiagnostics(
            status=reason, braking=True, step_time_s=time.perf_counter() - t0
        )
        return MpcOutput(Twist(0.0, 0.0), predicted, diagnostics)


_NO_EDGES = ObstacleEdges.from_vertices([])
_EDGE_PAD = 0.5  # m a robot moves before its nearby edges are searched again
# First-step speeds ORCA's relaxation tries, as fractions from the slowest to the fastest.
_REACH_FRACTIONS = np.linspace(0.0, 1.0, 11)
# Candidate speeds of the one-step safety check, as fractions of the way to full braking.
_SAFETY_FRACTIONS = np.linspace(0.0, 1.0, 9)
_ESCAPE_SLOPE = 0.05  # sin of the least angle [rad] a move out of a plane's band must make
