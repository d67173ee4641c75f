"""Joint-level QP: the joint velocity for the next step that tracks the mallet reference.

Decision variable ``z = [x, s_hard, s_soft]``: ``x`` (7,) [rad/s] is the joint velocity
commanded for t + dt; the joints move over the step by

    dq_step = dt * (theta * x + (1 - theta) * dq_model)

(``theta`` = 0.5: velocity linear in time from the model velocity ``dq_model``, the
previous command, to ``x``). Objective: mallet xy position and velocity tracking, EE
height hold, a posture in the null space of the EE task (the high-manipulability
configuration of the speed map), small regularisation. Constraints:

* hard (box on x): joint velocity limits (0.95 dq_max - margin), next-step joint
  positions within 0.95 q_max - margin, and a braking-distance bound near the
  position limits; always feasible from a state within the limits;
* referee (slack ``s_hard``, heavily penalised): EE height band, EE x/y table bounds,
  wrist/elbow height, linearised at q;
* comfort (slack ``s_soft``): joint acceleration |x - dq_model| <= ddq_max dt.

With slacks the QP is feasible whenever the box is non-empty, and the slack is zero
whenever the linearised referee constraints can be met. :func:`build_qp` builds the
matrices (no solver), :func:`solve_qp` solves them with proxsuite (dense,
warm-started), :class:`JointQpController` wraps both with the braking fallback and a
last clip to the limits.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from proxsuite import proxqp

from airli_ros.core.errors import ConfigError
from airli_ros.core.geometry import RobotParams
from airli_ros.core.kinematics import IiwaKinematics, null_space_projector
from airli_ros.core.params import param
from airli_ros.core.vpsto import MalletRef

__all__ = [
    "JointQpConfig",
    "CartesianRow",
    "QpProblem",
    "QpSolution",
    "QpSolverState",
    "JointQpStatus",
    "JointCommandOut",
    "JointQpController",
    "build_qp",
    "solve_qp",
    "brake_velocity",
    "continuation",
]

N_JOINTS = 7
N_VAR = N_JOINTS + 2  # x, hard slack, soft slack
I_HARD = N_JOINTS
I_SOFT = N_JOINTS + 1
_BOX_NAMES = tuple(f"box_{i + 1}" for i in range(N_JOINTS))
_ACC_LO_NAMES = tuple(f"acc_{i + 1}_lo" for i in range(N_JOINTS))
_ACC_HI_NAMES = tuple(f"acc_{i + 1}_hi" for i in range(N_JOINTS))
# A tick this close to the previous command's time is on its slot (clock-stamp rounding).
_ON_SLOT_S = 1e-6


@dataclass(frozen=True)
class JointQpConfig:
    """Joint QP parameters (``control.yaml: joint_qp``)."""

    dt: float = param(0.02, unit="s", lo=0.001, hi=0.2, doc="step to the commanded state")
    theta: float = param(0.5, lo=0.5, hi=1.0, doc="weight of x in the step's mean velocity")
    lead: float = param(
        0.0, unit="s", lo=0.0, hi=0.2,
        doc="the planned step starts this long after the tick (0: at the tick)",
    )
    w_pos_xy: float = param(1.0, lo=0.0, doc="xy position tracking (residual in m/s)")
    w_vel_xy: float = param(0.3, lo=0.0, doc="xy velocity tracking")
    w_pos_z: float = param(1.0, lo=0.0, doc="EE height hold (residual in m/s)")
    w_vel_z: float = param(0.1, lo=0.0, doc="EE vertical velocity toward zero")
    w_posture: float = param(0.01, lo=0.0, doc="posture in the null space (residual in rad/s)")
    posture_gain: float = param(2.0, unit="1/s", lo=0.0, hi=100.0, doc="posture error to velocity")
    q_posture: tuple[float, ...] = param(
        (0.0, 1.5, 0.0, -1.2, 0.0, 1.5, 0.0),
        unit="rad",
        length=7,
        lo=-math.pi,
        hi=math.pi,
        doc="reference posture (the speed map uses the same)",
    )
    max_pos_error: float = param(
        0.1, unit="m", lo=0.001, hi=10.0, doc="tracked position error is clipped to this"
    )
    max_ref_speed: float = param(
        5.0, unit="m/s", lo=0.1, hi=100.0, doc="tracked reference speed is clipped to this"
    )
    w_reg: float = param(1e-5, lo=0.0, doc="|x|^2 regularisation")
    w_smooth: float = param(1e-4, lo=0.0, doc="|x - dq_model|^2 regularisation")
    w_brake: float = param(1.0, lo=1e-6, doc="|x|^2 weight when braking")
    w_slack_hard: float = param(1e6, lo=0.0, doc="linear weight of the referee slack (per m/s)")
    w_slack_hard_quad: float = param(1e4, lo=0.0, doc="quadratic weight of the referee slack")
    w_slack_soft: float = param(
        10.0, lo=0.0, doc="linear weight of the acceleration slack (per rad/s)"
    )
    w_slack_soft_quad: float = param(10.0, lo=0.0, doc="quadratic weight of the acceleration slack")
    q_margin: float = param(0.02, unit="rad", lo=0.0, hi=0.5, doc="inside 0.95 q_max")
    dq_margin: float = param(0.04, unit="rad/s", lo=0.0, hi=0.5, doc="inside 0.95 dq_max")
    ddq_max: tuple[float, ...] = param(
        (30.0, 30.0, 40.0, 40.0, 50.0, 60.0, 60.0),
        unit="rad/s^2",
        length=7,
        lo=0.1,
        hi=1000.0,
        doc="joint acceleration bound (soft)",
    )
    ddq_brake: tuple[float, ...] = param(
        (8.0, 8.0, 10.0, 10.0, 12.0, 15.0, 15.0),
        unit="rad/s^2",
        length=7,
        lo=0.1,
        hi=1000.0,
        doc="deceleration for braking and the braking-distance bound",
    )
    z_margin: float = param(0.006, unit="m", lo=0.0, hi=0.05, doc="inside the EE height band")
    xy_margin: float = param(0.002, unit="m", lo=0.0, hi=0.1, doc="inside the EE x/y bounds")
    link_z_margin: float = param(
        0.01, unit="m", lo=0.0, hi=0.2, doc="wrist/elbow above the minimum"
    )
    start_from_command_tol: float = param(
        0.05,
        unit="rad",
        lo=0.0,
        hi=1.0,
        doc="plan from the previous command when the measurement is this close",
    )
    linearisation_passes: int = param(
        2, lo=0, hi=10, doc="re-solves when the exact step breaks a bound"
    )
    watchdog_timeout: float = param(
        0.1, unit="s", lo=0.0, hi=10.0, doc="reference age that triggers braking"
    )
    eps_abs: float = param(1e-8, lo=1e-14, hi=1e-2, doc="proxsuite absolute tolerance")
    eps_infeasibility: float = param(
        1e-12, lo=0.0, hi=1.0, doc="proxsuite infeasibility tolerances"
    )
    max_iter: int = param(200, lo=1, hi=100000, doc="proxsuite iteration limit")
    residual_tol: float = param(
        1e-5, lo=0.0, hi=1.0, doc="accept a solution with residuals below this"
    )

    def validate(self) -> None:
        if self.w_pos_xy + self.w_vel_xy <= 0:
            raise ConfigError("joint_qp: w_pos_xy + w_vel_xy must be positive")


@dataclass(frozen=True)
class CartesianRow:
    """A linearised referee constraint: ``lo <= value + coef @ dq_step <= hi`` [m]."""

    name: str
    coef: np.ndarray  # (7,) [m/rad] Jacobian row of the point coordinate
    value: float  # [m] coordinate at q
    lo: float
    hi: float


@dataclass(frozen=True)
class QpProblem:
    """min 1/2 z^T H z + g^T z  s.t.  A z = b,  l <= C z <= u  (numpy, no solver).

    Attributes:
        H (n, n), g (n,), A (0, n), b (0,), C (m, n), l (m,), u (m,).
        dq_model: (7,) [rad/s] velocity assumed at the start of the step.
        q: (7,) [rad] joint positions the problem was built at.
        dt: [s] step; theta: step weight of x.
        row_names: meaning of each row of C.
        cartesian: the linearised referee constraints (for checking the exact step).
    """

    H: np.ndarray
    g: np.ndarray
    A: np.ndarray
    b: np.ndarray
    C: np.ndarray
    l: np.ndarray  # noqa: E741 (the standard QP name)
    u: np.ndarray
    dq_model: np.ndarray
    q: np.ndarray
    dt: float
    theta: float
    row_names: tuple[str, ...] = field(default_factory=tuple)
    cartesian: tuple[CartesianRow, ...] = field(default_factory=tuple)

    def joint_step(self, x: np.ndarray) -> np.ndarray:
        """Joint displacement [rad] over the step for commanded velocity ``x``."""
        return self.dt * (self.theta * x + (1.0 - self.theta) * self.dq_model)


@dataclass(frozen=True)
class QpSolution:
    """Result of :func:`solve_qp` (qpsolvers-style).

    Attributes:
        found: solved to tolerance.
        x: (n,) primal solution (joint velocities then slacks); zeros when not found.
        y: (n_eq,) equality multipliers; z: (n_in,) inequality multipliers.
        solve_time: [s] wall time of the solver call (``time.perf_counter``; diagnostics only).
        primal_residual, dual_residual: infinity norms of the KKT residuals.
        iterations: solver iterations.
        status: solver status text.
    """

    found: bool
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    solve_time: float
    primal_residual: float
    dual_residual: float
    iterations: int
    status: str


class QpSolverState:
    """A proxsuite dense QP kept across ticks for warm starts (sizes fixed by the first problem)."""

    def __init__(self, config: JointQpConfig) -> None:
        self.config = config
        self._qp: proxqp.dense.QP | None = None
        self._shape: tuple[int, int, int] | None = None
        self.solves = 0
        self.retries = 0  # warm starts that had to be redone cold

    def _setup(self, problem: QpProblem) -> tuple[proxqp.dense.QP, bool]:
        """The solver loaded with ``problem``; True when warm-started."""
        shape = (problem.H.shape[0], problem.A.shape[0], problem.C.shape[0])
        if self._qp is None or shape != self._shape:
            qp = proxqp.dense.QP(*shape)
            qp.settings.eps_abs = self.config.eps_abs
            qp.settings.eps_rel = 0.0
            qp.settings.max_iter = self.config.max_iter
            # the problem is feasible by construction (slacks, non-empty box): proxsuite's
            # infeasibility test otherwise fires on some feasible, badly scaled instances
            qp.settings.eps_primal_inf = self.config.eps_infeasibility
            qp.settings.eps_dual_inf = self.config.eps_infeasibility
            qp.settings.verbose = False
            qp.settings.initial_guess = proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS
            qp.init(
                problem.H,
                problem.g,
                _none_if_empty(problem.A),
                _none_if_empty(problem.b),
                problem.C,
                problem.l,
                problem.u,
            )
            self._qp = qp
            self._shape = shape
            return qp, False
        self._qp.settings.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        self._qp.update(
            problem.H,
            problem.g,
            _none_if_empty(problem.A),
            _none_if_empty(problem.b),
            problem.C,
            problem.l,
            problem.u,
        )
        return self._qp, True

    def reset(self) -> None:
        """Drop the warm start (next solve starts cold)."""
        self._qp = None
        self._shape = None


def _none_if_empty(a: np.ndarray) -> np.ndarray | None:
    return None if a.size == 0 else a


def kkt_residuals(
    problem: QpProblem, x: np.ndarray, y: np.ndarray, z: np.ndarray
) -> tuple[float, float]:
    """(primal, dual) infinity-norm KKT residuals (proxsuite's sign convention for z)."""
    Cx = problem.C @ x
    primal = float(
        np.max(np.maximum(problem.l - Cx, 0.0) + np.maximum(Cx - problem.u, 0.0), initial=0.0)
    )
    if problem.A.size:
        primal = max(primal, float(np.max(np.abs(problem.A @ x - problem.b))))
    dual_vec = problem.H @ x + problem.g + problem.C.T @ z
    if problem.A.size:
        dual_vec = dual_vec + problem.A.T @ y
    return primal, float(np.max(np.abs(dual_vec)))


def solve_qp(problem: QpProblem, solver_state: QpSolverState) -> QpSolution:
    """Solve with proxsuite (dense, warm-started from the previous solve). Never raises.

    A warm start that does not converge (proxsuite occasionally reports a feasible
    problem as primal infeasible from a poor previous iterate) is retried cold once.
    """
    n = problem.H.shape[0]
    t0 = time.perf_counter()
    try:
        qp, warm = solver_state._setup(problem)
        qp.solve()
        if warm and qp.results.info.status != proxqp.QPSolverOutput.PROXQP_SOLVED:
            solver_state.retries += 1
            solver_state.reset()
            qp, _ = solver_state._setup(problem)
            qp.solve()
    except (RuntimeError, ValueError) as exc:  # malformed data: the caller falls back
        solver_state.reset()
        return QpSolution(
            False,
            np.zeros(n),
            np.zeros(problem.A.shape[0]),
            np.zeros(problem.C.shape[0]),
            time.perf_counter() - t0,
            math.inf,
            math.inf,
            0,
            f"error: {exc}",
        )
    elapsed = time.perf_counter() - t0
    solver_state.solves += 1
    res = qp.results
    x = np.array(res.x)
    y = np.array(res.y)
    z = np.array(res.z)
    status = str(res.info.status).split(".")[-1]
    finite = bool(np.all(np.isfinite(x)) and np.all(np.isfinite(z)))
    primal, dual = kkt_residuals(problem, x, y, z) if finite else (math.inf, math.inf)
    tol = solver_state.config.residual_tol
    found = (
        finite
        and res.info.status == proxqp.QPSolverOutput.PROXQP_SOLVED
        and primal <= tol
        and dual <= tol
    )
    if not found:
        solver_state.reset()
    return QpSolution(
        found, x if finite else np.zeros(n), y, z, elapsed, primal, dual, int(res.info.iter), status
    )


def _velocity_box(
    q: np.ndarray, dq_model: np.ndarray, robot: RobotParams, config: JointQpConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Hard bounds on x: velocity limits, next-step position limits, braking distance.

    Lower-priority bounds give way when they conflict with higher ones, so the box is
    never empty (for a state within the limits it always contains a feasible x).
    """
    dt, th = config.dt, config.theta
    v_lim = robot.limit_fraction * robot.dq_max - config.dq_margin
    q_lim = robot.limit_fraction * robot.q_max - config.q_margin
    a_brake = np.asarray(config.ddq_brake)
    # next-step position: q + dt (th x + (1 - th) dq_model) within +-q_lim
    p_lo = ((-q_lim - q) / dt - (1.0 - th) * dq_model) / th
    p_hi = ((q_lim - q) / dt - (1.0 - th) * dq_model) / th
    # braking distance from the current position to the limit
    b_hi = np.sqrt(2.0 * a_brake * np.maximum(q_lim - q, 0.0))
    b_lo = -np.sqrt(2.0 * a_brake * np.maximum(q + q_lim, 0.0))
    lo = np.maximum.reduce([-v_lim, p_lo, b_lo])
    hi = np.minimum.reduce([v_lim, p_hi, b_hi])
    bad = lo > hi
    if np.any(bad):  # drop the braking-distance bound
        lo2 = np.maximum(-v_lim, p_lo)
        hi2 = np.minimum(v_lim, p_hi)
        lo = np.where(bad, lo2, lo)
        hi = np.where(bad, hi2, hi)
    bad = lo > hi
    if np.any(
        bad
    ):  # position step unreachable within the velocity limits: go as far inward as allowed
        inward = np.where(p_lo > v_lim, v_lim, -v_lim)
        lo = np.where(bad, inward, lo)
        hi = np.where(bad, inward, hi)
    return lo, hi


def build_qp(
    q: np.ndarray,
    dq_model: np.ndarray,
    ref: MalletRef,
    kin: IiwaKinematics,
    config: JointQpConfig,
    tighten: Mapping[str, float] | None = None,
) -> QpProblem:
    """Build the QP for one step (no solver involved).

    Args:
        q: joint positions (7,) [rad], within the limits.
        dq_model: joint velocity at the start of the step (7,) [rad/s] (the previous command).
        ref: mallet reference for t + dt (base frame); ``ref.brake`` switches tracking off.
        kin: kinematics; its robot facts give the limits and the referee's EE bounds.
        config: QP parameters.
        tighten: extra inward shift [m] of referee bounds by row name (``"ee_z_hi"``,
            ``"ee_x_lo"``, ...), used to absorb a measured linearisation error.

    Returns:
        The problem; variables ``[x (7), s_hard, s_soft]``.
    """
    robot = kin.robot
    dt, th = config.dt, config.theta
    q = np.asarray(q, dtype=float)
    dq_model = np.asarray(dq_model, dtype=float)
    arm = kin.forward_with_jacobians(q)
    J = arm.ee
    ee = arm.state.ee_pos
    c0 = dt * (1.0 - th) * dq_model  # part of the step not set by x
    H = np.zeros((N_VAR, N_VAR))
    g = np.zeros(N_VAR)
    Hx = H[:N_JOINTS, :N_JOINTS]

    def add(w: float, A_: np.ndarray, b_: np.ndarray) -> None:
        # w |A_ x - b_|^2 in the 1/2 z^T H z + g^T z form
        Hx[...] += 2.0 * w * A_.T @ A_
        g[:N_JOINTS] += -2.0 * w * A_.T @ b_

    # EE height hold: predicted z after the step toward ee_z_base
    add(config.w_pos_z, th * J[2:3], np.atleast_1d(((robot.ee_z_base - ee[2]) - J[2] @ c0) / dt))
    add(config.w_vel_z, J[2:3], np.zeros(1))
    if ref.brake or not (np.all(np.isfinite(ref.pos)) and np.all(np.isfinite(ref.vel))):
        add(config.w_brake, np.eye(N_JOINTS), np.zeros(N_JOINTS))
    else:
        # absurd references must not outweigh the referee slack: bound what is tracked
        err = np.asarray(ref.pos, dtype=float) - ee[:2]
        err_n = float(np.linalg.norm(err))
        if err_n > config.max_pos_error:
            err = err * (config.max_pos_error / err_n)
        vel = np.asarray(ref.vel, dtype=float)
        vel_n = float(np.linalg.norm(vel))
        if vel_n > config.max_ref_speed:
            vel = vel * (config.max_ref_speed / vel_n)
        add(config.w_pos_xy, th * J[:2], (err - J[:2] @ c0) / dt)
        add(config.w_vel_xy, J[:2], vel)
    N = null_space_projector(J, damping=1e-8)
    posture_vel = config.posture_gain * (np.asarray(config.q_posture) - q)
    Hx[...] += 2.0 * config.w_posture * N
    g[:N_JOINTS] += -2.0 * config.w_posture * N @ posture_vel
    Hx[...] += 2.0 * config.w_reg * np.eye(N_JOINTS)
    add(config.w_smooth, np.eye(N_JOINTS), dq_model)
    H[I_HARD, I_HARD] = 2.0 * config.w_slack_hard_quad + 1e-9
    g[I_HARD] = config.w_slack_hard
    H[I_SOFT, I_SOFT] = 2.0 * config.w_slack_soft_quad + 1e-9
    g[I_SOFT] = config.w_slack_soft
    H[...] = 0.5 * (H + H.T)

    # referee constraints, linearised: point(q + step) ~ point(q) + J (dt th x + c0)
    shift = dict(tighten or {})
    cart_rows: list[CartesianRow] = []
    cart_c: list[np.ndarray] = []
    cart_l: list[float] = []
    cart_u: list[float] = []
    cart_names: list[str] = []

    def cart(coef_J: np.ndarray, value: float, lo: float, hi: float, name: str) -> None:
        lo = lo + shift.get(name + "_lo", 0.0)
        hi = hi - shift.get(name + "_hi", 0.0)
        cart_rows.append(CartesianRow(name, coef_J.copy(), float(value), lo, hi))
        # rows in velocity units (divided by dt), so the slack is in m/s
        off = float(value + coef_J @ c0) / dt
        for bound, sign, side in ((lo, 1.0, "_lo"), (hi, -1.0, "_hi")):
            if not math.isfinite(bound):
                continue
            r = np.zeros(N_VAR)
            r[:N_JOINTS] = th * coef_J
            r[I_HARD] = sign
            cart_c.append(r)
            cart_l.append(bound / dt - off if sign > 0 else -math.inf)
            cart_u.append(math.inf if sign > 0 else bound / dt - off)
            cart_names.append(name + side)

    z_tol = robot.ee_z_tol - config.z_margin
    cart(J[2], ee[2], robot.ee_z_base - z_tol, robot.ee_z_base + z_tol, "ee_z")
    cart(J[0], ee[0], robot.ee_x_min_base + config.xy_margin, math.inf, "ee_x")
    y_max = robot.ee_y_abs_max_base - config.xy_margin
    cart(J[1], ee[1], -y_max, y_max, "ee_y")
    link_min = robot.link_z_min_base + config.link_z_margin
    cart(arm.wrist[2], arm.state.wrist_pos[2], link_min, math.inf, "wrist_z")
    cart(arm.elbow[2], arm.state.elbow_pos[2], link_min, math.inf, "elbow_z")

    # rows: hard box on x (7), slacks >= 0 (2), referee (linearised), soft acceleration (14)
    n_cart = len(cart_c)
    n_in = N_JOINTS + 2 + n_cart + 2 * N_JOINTS
    C = np.zeros((n_in, N_VAR))
    lo_a = np.empty(n_in)
    hi_a = np.empty(n_in)
    eye = np.eye(N_JOINTS)
    C[:N_JOINTS, :N_JOINTS] = eye
    lo_a[:N_JOINTS], hi_a[:N_JOINTS] = _velocity_box(q, dq_model, robot, config)
    C[N_JOINTS, I_HARD] = 1.0
    C[N_JOINTS + 1, I_SOFT] = 1.0
    lo_a[N_JOINTS : N_JOINTS + 2] = 0.0
    hi_a[N_JOINTS : N_JOINTS + 2] = math.inf
    k = N_JOINTS + 2
    if n_cart:
        C[k : k + n_cart] = np.vstack(cart_c)
        lo_a[k : k + n_cart] = cart_l
        hi_a[k : k + n_cart] = cart_u
    k += n_cart
    a_lim = np.asarray(config.ddq_max) * dt
    C[k : k + N_JOINTS, :N_JOINTS] = eye
    C[k : k + N_JOINTS, I_SOFT] = 1.0
    lo_a[k : k + N_JOINTS] = dq_model - a_lim
    hi_a[k : k + N_JOINTS] = math.inf
    k += N_JOINTS
    C[k : k + N_JOINTS, :N_JOINTS] = eye
    C[k : k + N_JOINTS, I_SOFT] = -1.0
    lo_a[k : k + N_JOINTS] = -math.inf
    hi_a[k : k + N_JOINTS] = dq_model + a_lim
    names = (
        _BOX_NAMES
        + ("slack_hard", "slack_soft")
        + tuple(cart_names)
        + _ACC_LO_NAMES
        + _ACC_HI_NAMES
    )
    return QpProblem(
        H=H,
        g=g,
        A=np.zeros((0, N_VAR)),
        b=np.zeros(0),
        C=C,
        l=lo_a,
        u=hi_a,
        dq_model=dq_model.copy(),
        q=q.copy(),
        dt=dt,
        theta=th,
        row_names=names,
        cartesian=tuple(cart_rows),
    )


def continuation(
    q: np.ndarray, dq: np.ndarray, dq_prev: np.ndarray | None, dt: float,
    q_lim: np.ndarray, dq_lim: np.ndarray,
) -> tuple[np.ndarray, np.ndarray] | None:
    """A command's continuation: (q, dq) one period after it, at its own acceleration.

    The acceleration is the change from the previous command's velocity ``dq_prev``
    (none: zero); the velocity is clipped to ``dq_lim`` and the position follows the
    mean velocity. The robot's controller follows this point while the next command
    is late. None when it would leave ``q_lim``.
    """
    acc = (dq - dq_prev) / dt if dq_prev is not None else np.zeros_like(dq)
    dq_next = np.clip(dq + dt * acc, -dq_lim, dq_lim)
    q_next = q + 0.5 * dt * (dq + dq_next)
    if not bool(np.all(np.abs(q_next) <= q_lim)):
        return None
    return q_next, dq_next


def brake_velocity(
    q: np.ndarray, dq_model: np.ndarray, robot: RobotParams, config: JointQpConfig
) -> np.ndarray:
    """Joint velocity for t + dt that decelerates toward rest within the hard bounds (no solver)."""
    step = np.asarray(config.ddq_brake) * config.dt
    x = dq_model - np.clip(dq_model, -step, step)
    lo, hi = _velocity_box(q, dq_model, robot, config)
    return np.clip(x, lo, hi)


class JointQpStatus(StrEnum):
    """Outcome of one controller step."""

    OK = "ok"
    BRAKE_REQUESTED = "brake_requested"  # the reference asked for braking (solved)
    BRAKE_STALE_REFERENCE = "brake_stale_reference"
    BRAKE_BAD_REFERENCE = "brake_bad_reference"
    BRAKE_SOLVER_FAILED = "brake_solver_failed"
    BAD_JOINT_STATE = "bad_joint_state"  # NaN/inf or wrong size: hold the last command


@dataclass(frozen=True)
class JointCommandOut:
    """Joint command for ``t_target`` (= t + lead + dt), from the state at ``t_start``.

    Attributes:
        q_cmd: (7,) [rad]; dq_cmd: (7,) [rad/s]; both within 0.95 of the limits.
        t_target: [s] time at which the command is to be reached.
        status: what happened.
        valid: false only when no joint state was ever valid (nothing safe to send).
        solution: the QP solution (None when the solver was not run).
        slack_hard: referee-constraint slack [m/s] (0 when all were met, linearised).
    """

    q_cmd: np.ndarray
    dq_cmd: np.ndarray
    t_target: float
    status: JointQpStatus
    valid: bool
    solution: QpSolution | None
    slack_hard: float = 0.0
    t_start: float = math.nan  # [s] start of the planned step (t + lead; the command's stamp)


class JointQpController:
    """Joint QP around a controller state: warm start, watchdog, fallback and last clip.

    Args:
        config: QP parameters.
        kin: kinematics (robot limits and the referee's bounds).
    """

    def __init__(self, config: JointQpConfig, kin: IiwaKinematics) -> None:
        self.config = config
        self.kin = kin
        self.solver = QpSolverState(config)
        robot = kin.robot
        self._q_lim = robot.limit_fraction * robot.q_max
        self._dq_lim = robot.limit_fraction * robot.dq_max
        self._dq_cmd: np.ndarray | None = None
        self._q_cmd: np.ndarray | None = None
        self._t_cmd: float | None = None
        self.counters: dict[str, int] = {s.value: 0 for s in JointQpStatus}
        self.linearisation_corrections = 0  # re-solves with tightened bounds

    def reset(self) -> None:
        """Forget the previous command and the warm start."""
        self._dq_cmd = None
        self._q_cmd = None
        self._t_cmd = None
        self.solver.reset()

    def _start_state(
        self, q: np.ndarray, dq: np.ndarray, t: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """The (q, dq) the step starts from.

        ``t`` is the step's start (the tick plus ``lead``). The previous command when it
        is for (about) then and the measurement agrees with it: the low-level controller
        interpolates from its own desired state, so planning from it keeps consecutive
        commands consistent (with a lead of one period the previous command is the end
        of the one in flight, where this one is queued). A tick off its slot by
        ``t - t_cmd`` starts from the command moved on at its velocity by that much: a
        tick that comes early would otherwise ask for more than one step of motion in
        one step. Otherwise the measurement: an arm this far from its last command did
        not follow it (a sim reset or move home, commands the robot rejected), and
        sending it on at the commanded speed from where it is would jerk it.
        """
        cfg = self.config
        if (
            self._q_cmd is not None
            and self._dq_cmd is not None
            and self._t_cmd is not None
            and abs(self._t_cmd - t) <= 0.5 * cfg.dt
            and float(np.max(np.abs(q - self._q_cmd))) <= cfg.start_from_command_tol
        ):
            q0 = self._q_cmd.copy()
            off = t - self._t_cmd
            if abs(off) > _ON_SLOT_S:
                q0 = np.clip(q0 + off * self._dq_cmd, -self._q_lim, self._q_lim)
            return q0, self._dq_cmd.copy()
        return q, np.clip(dq, -self._dq_lim, self._dq_lim)

    def step(
        self, q: np.ndarray, dq: np.ndarray, ref: MalletRef | None, t: float
    ) -> JointCommandOut:
        """Joint command for t + lead + dt, from the state at t + lead. Never raises.

        Args:
            q: measured joint positions (7,) [rad].
            dq: measured joint velocities (7,) [rad/s].
            ref: latest mallet reference (None: none yet).
            t: current time [s].
        """
        cfg = self.config
        t = t + cfg.lead  # from here on: the start of the planned step
        t_target = (t if math.isfinite(t) else (self._t_cmd or 0.0)) + cfg.dt
        q_a = _vec7(q)
        dq_a = _vec7(dq)
        if q_a is None or dq_a is None or not math.isfinite(t):
            return self._hold(t_target)
        q_a, dq_m = self._start_state(np.clip(q_a, -self._q_lim, self._q_lim), dq_a, t)
        status = JointQpStatus.OK
        ref_use = self._extrapolate(ref, t)
        if ref is None or t + cfg.dt - ref.t > cfg.watchdog_timeout:
            status = JointQpStatus.BRAKE_STALE_REFERENCE
        elif ref_use is None:
            status = JointQpStatus.BRAKE_BAD_REFERENCE
        elif ref.brake:
            status = JointQpStatus.BRAKE_REQUESTED
        if ref_use is None or status is not JointQpStatus.OK:
            ref_use = MalletRef(t + cfg.dt, np.zeros(2), np.zeros(2), np.zeros(2), brake=True)
        problem: QpProblem | None
        sol: QpSolution | None
        try:
            problem = build_qp(q_a, dq_m, ref_use, self.kin, cfg)
            first = solve_qp(problem, self.solver)
            problem, sol = self._correct_linearisation(q_a, dq_m, ref_use, problem, first)
        except (np.linalg.LinAlgError, ValueError, FloatingPointError):
            problem, sol = None, None
        if problem is not None and sol is not None and sol.found:
            x = sol.x[:N_JOINTS]
            slack = float(sol.x[I_HARD])
            step = problem.joint_step(x)
        else:
            status = JointQpStatus.BRAKE_SOLVER_FAILED
            x = brake_velocity(q_a, dq_m, self.kin.robot, cfg)
            slack = 0.0
            step = cfg.dt * (cfg.theta * x + (1.0 - cfg.theta) * dq_m)
        # last guard: inside 0.95 of the limits whatever happened above
        dq_cmd = np.clip(x, -self._dq_lim, self._dq_lim)
        q_cmd = np.clip(q_a + step, -self._q_lim, self._q_lim)
        self._dq_cmd = dq_cmd.copy()
        self._q_cmd = q_cmd.copy()
        self._t_cmd = t_target
        self.counters[status.value] += 1
        return JointCommandOut(q_cmd, dq_cmd, t_target, status, True, sol, slack, t)

    def _exact_values(self, q_next: np.ndarray) -> dict[str, float]:
        arm = self.kin.forward(q_next)
        return {
            "ee_z": float(arm.ee_pos[2]),
            "ee_x": float(arm.ee_pos[0]),
            "ee_y": float(arm.ee_pos[1]),
            "wrist_z": float(arm.wrist_pos[2]),
            "elbow_z": float(arm.elbow_pos[2]),
        }

    def _correct_linearisation(
        self, q: np.ndarray, dq_m: np.ndarray, ref: MalletRef, problem: QpProblem, sol: QpSolution
    ) -> tuple[QpProblem, QpSolution]:
        """Re-solve with bounds tightened by the linearisation error the exact FK shows.

        The referee constraints are linearised at q; a long step (fast lateral
        motion swings the EE on an arc) can miss a bound the linear model meets. When
        the exact forward kinematics of the step breaks a bound, the bound is moved
        inward by the error seen and the QP solved again (``linearisation_passes``).
        """
        tighten: dict[str, float] = {}
        for _ in range(self.config.linearisation_passes):
            if not sol.found:
                break
            step = problem.joint_step(sol.x[:N_JOINTS])
            exact = self._exact_values(q + step)
            changed = False
            for r in problem.cartesian:
                pred = r.value + float(r.coef @ step)
                act = exact[r.name]
                if act < r.lo - 1e-9 and pred > act:
                    tighten[r.name + "_lo"] = tighten.get(r.name + "_lo", 0.0) + (pred - act) + 1e-6
                    changed = True
                if act > r.hi + 1e-9 and act > pred:
                    tighten[r.name + "_hi"] = tighten.get(r.name + "_hi", 0.0) + (act - pred) + 1e-6
                    changed = True
            if not changed:
                break
            self.linearisation_corrections += 1
            problem2 = build_qp(q, dq_m, ref, self.kin, self.config, tighten)
            sol2 = solve_qp(problem2, self.solver)
            if not sol2.found:
                break
            problem, sol = problem2, sol2
        return problem, sol

    def _extrapolate(self, ref: MalletRef | None, t: float) -> MalletRef | None:
        """The reference moved to t + dt (the QP may run faster than the MPC); None if unusable."""
        if ref is None:
            return None
        pos, vel, acc = _vec2(ref.pos), _vec2(ref.vel), _vec2(ref.acc)
        if ref.brake:
            return ref
        if pos is None or vel is None or acc is None or not math.isfinite(ref.t):
            return None
        tau = t + self.config.dt - ref.t
        if abs(tau) < 1e-12:
            return ref
        return MalletRef(
            t + self.config.dt, pos + vel * tau + 0.5 * acc * tau * tau, vel + acc * tau, acc
        )

    def _hold(self, t_target: float) -> JointCommandOut:
        """Bad joint state: decelerate the last command (or report nothing valid to send)."""
        self.counters[JointQpStatus.BAD_JOINT_STATE.value] += 1
        if self._q_cmd is None or self._dq_cmd is None:
            return JointCommandOut(
                np.zeros(N_JOINTS),
                np.zeros(N_JOINTS),
                t_target,
                JointQpStatus.BAD_JOINT_STATE,
                False,
                None,
                t_start=t_target - self.config.dt,
            )
        x = brake_velocity(self._q_cmd, self._dq_cmd, self.kin.robot, self.config)
        step = self.config.dt * (self.config.theta * x + (1.0 - self.config.theta) * self._dq_cmd)
        dq_cmd = np.clip(x, -self._dq_lim, self._dq_lim)
        q_cmd = np.clip(self._q_cmd + step, -self._q_lim, self._q_lim)
        self._q_cmd, self._dq_cmd, self._t_cmd = q_cmd.copy(), dq_cmd.copy(), t_target
        return JointCommandOut(q_cmd, dq_cmd, t_target, JointQpStatus.BAD_JOINT_STATE, True, None,
                               t_start=t_target - self.config.dt)


def _vec7(x: object) -> np.ndarray | None:
    try:
        a = np.array(x, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
    if a.shape != (N_JOINTS,) or not np.all(np.isfinite(a)):
        return None
    return a


def _vec2(x: object) -> np.ndarray | None:
    try:
        a = np.array(x, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        return None
    return a
