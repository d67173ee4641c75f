"""Mallet-level MPC in the VP-STO style: via-point splines, sampled each tick.

A 2-D mallet path from the current state (p0, v0) at t to a target state (pT, vT)
at t + T is a clamped cubic spline through N via-points at uniform knots. For given
knots it is the minimum-acceleration path through those points, and every sample of
position, velocity and acceleration is a linear map of

    u = [p0, T v0, via_1 .. via_N, pT, T vT]           (N + 4 rows, x and y columns)

in normalised time s = (t' - t) / T (velocities scale by 1/T, accelerations by
1/T^2). :class:`ViaPointBasis` computes those maps once. :class:`MalletMPC` samples
hundreds of candidates each tick (final velocity around the planned one, via-points
from the smoothness prior or around the shifted previous best, plus a braking
candidate), scores them vectorised in numpy and returns the reference for the next
step. All positions are the mallet centre (= EE xy) in our base frame [m].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from airli_ros.core.errors import ConfigError
from airli_ros.core.geometry import RobotParams, TableGeometry
from airli_ros.core.params import param
from airli_ros.core.speed_map import SpeedMap

__all__ = [
    "ViaPointBasis",
    "MpcConfig",
    "MpcStatus",
    "ContactTarget",
    "MalletRef",
    "MpcResult",
    "MalletMPC",
]


# --------------------------------------------------------------------------- basis


class ViaPointBasis:
    """Linear maps from spline inputs to positions/velocities/accelerations (normalised time).

    Args:
        n_via: number of via-points N (>= 0).
        n_eval: number of evaluation points K, at s = k / K for k = 1..K (the start is given).

    Attributes:
        s_eval: (K,) normalised evaluation times.
        pos, vel, acc: (K, N + 4) maps; multiply ``u`` to get p, dp/ds, d2p/ds2.
        energy: (N + 4, N + 4) ``Q`` with ``integral_0^1 |d2p/ds2|^2 ds = tr(u^T Q u)``.
        prior_mean: (N, 4) map from the boundary rows ``[p0, T v0, pT, T vT]`` to the
            via-points of the minimum-acceleration path.
        prior_chol: (N, N) Cholesky factor of the smoothness prior's covariance of the
            via-points (inverse of the energy restricted to them), scaled so that its
            largest marginal variance is 1.
    """

    def __init__(self, n_via: int, n_eval: int) -> None:
        if n_via < 0 or n_eval < 1:
            raise ConfigError(
                f"via-point basis: need n_via >= 0 and n_eval >= 1, got {n_via}, {n_eval}"
            )
        self.n_via = int(n_via)
        self.n_eval = int(n_eval)
        self.n_in = self.n_via + 4
        n_knots = self.n_via + 2
        self.h = 1.0 / (n_knots - 1)
        self.knots = np.linspace(0.0, 1.0, n_knots)
        self._values, self._slopes = self._knot_maps()
        self.s_eval = np.arange(1, self.n_eval + 1) / self.n_eval
        self.pos, self.vel, self.acc = self.rows(self.s_eval)
        self.energy = self._energy()
        self.prior_mean, self.prior_chol = self._prior()

    # input index layout: 0 p0, 1 T v0, 2..N+1 vias, N+2 pT, N+3 T vT
    def _knot_maps(self) -> tuple[np.ndarray, np.ndarray]:
        n, nk = self.n_via, self.n_via + 2
        values = np.zeros((nk, self.n_in))
        values[0, 0] = 1.0
        for i in range(1, n + 1):
            values[i, 1 + i] = 1.0
        values[nk - 1, n + 2] = 1.0
        slopes = np.zeros((nk, self.n_in))
        slopes[0, 1] = 1.0
        slopes[nk - 1, n + 3] = 1.0
        if n > 0:
            # C2 continuity at interior knots: m_{i-1} + 4 m_i + m_{i+1} = 3 (y_{i+1} - y_{i-1}) / h
            tri = 4.0 * np.eye(n) + np.eye(n, k=1) + np.eye(n, k=-1)
            rhs = 3.0 / self.h * (values[2:nk] - values[0 : nk - 2])
            rhs[0] -= slopes[0]
            rhs[-1] -= slopes[nk - 1]
            slopes[1 : nk - 1] = np.linalg.solve(tri, rhs)
        return values, slopes

    def rows(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows (len(s), N + 4) of p, dp/ds, d2p/ds2 at normalised times ``s`` (clipped to 0..1)."""
        sv = np.clip(np.atleast_1d(np.asarray(s, dtype=float)), 0.0, 1.0)
        h = self.h
        seg = np.minimum((sv / h).astype(np.intp), self.n_via)
        tau = (sv - seg * h) / h
        t2, t3 = tau * tau, tau * tau * tau
        y0, y1 = self._values[seg], self._values[seg + 1]
        m0, m1 = self._slopes[seg], self._slopes[seg + 1]

        def comb(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
            return a[:, None] * y0 + b[:, None] * h * m0 + c[:, None] * y1 + d[:, None] * h * m1

        pos = comb(2 * t3 - 3 * t2 + 1, t3 - 2 * t2 + tau, -2 * t3 + 3 * t2, t3 - t2)
        vel = comb(6 * t2 - 6 * tau, 3 * t2 - 4 * tau + 1, -6 * t2 + 6 * tau, 3 * t2 - 2 * tau) / h
        acc = comb(12 * tau - 6, 6 * tau - 4, -12 * tau + 6, 6 * tau - 2) / (h * h)
        return pos, vel, acc

    def _energy(self) -> np.ndarray:
        # d2p/ds2 is linear on each segment: Simpson's rule is exact for its square.
        q = np.zeros((self.n_in, self.n_in))
        for j in range(self.n_via + 1):
            s0 = self.knots[j]
            _, _, a = self.rows(np.array([s0, s0 + 0.5 * self.h, s0 + self.h]))  # C2: knots agree
            q += (
                self.h
                / 6.0
                * (np.outer(a[0], a[0]) + 4.0 * np.outer(a[1], a[1]) + np.outer(a[2], a[2]))
            )
        return 0.5 * (q + q.T)

    def _prior(self) -> tuple[np.ndarray, np.ndarray]:
        n = self.n_via
        if n == 0:
            return np.zeros((0, 4)), np.zeros((0, 0))
        via = np.arange(2, n + 2)
        bnd = np.array([0, 1, n + 2, n + 3])
        q_vv = self.energy[np.ix_(via, via)]
        q_vb = self.energy[np.ix_(via, bnd)]
        mean = -np.linalg.solve(q_vv, q_vb)
        cov = np.linalg.inv(q_vv)
        cov = 0.5 * (cov + cov.T) / float(np.max(np.diag(cov)))
        return mean, np.linalg.cholesky(cov)

    def pack(
        self,
        p0: np.ndarray,
        v0: np.ndarray,
        vias: np.ndarray,
        pT: np.ndarray,
        vT: np.ndarray,
        T: np.ndarray | float,
    ) -> np.ndarray:
        """Stack inputs into ``u`` (..., N + 4, 2); leading dimensions broadcast.

        Args:
            p0, v0: start position [m] and velocity [m/s] (..., 2).
            vias: via-points (..., N, 2) [m].
            pT, vT: end position and velocity (..., 2).
            T: duration(s) [s] (...).
        """
        T = np.asarray(T, dtype=float)[..., None]
        p0, v0, pT, vT = (np.asarray(a, dtype=float) for a in (p0, v0, pT, vT))
        vias = np.asarray(vias, dtype=float)
        lead = np.broadcast_shapes(
            p0.shape[:-1],
            v0.shape[:-1],
            pT.shape[:-1],
            vT.shape[:-1],
            vias.shape[:-2],
            T.shape[:-1],
        )
        u = np.empty(lead + (self.n_in, 2))
        u[..., 0, :] = p0
        u[..., 1, :] = T * v0
        u[..., 2 : self.n_via + 2, :] = vias
        u[..., self.n_via + 2, :] = pT
        u[..., self.n_via + 3, :] = T * vT
        return u

    def evaluate(
        self, u: np.ndarray, T: float, s: np.ndarray | float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position [m], velocity [m/s] and acceleration [m/s^2] (len(s), 2) of one spline."""
        P, V, A = self.rows(s)
        return P @ u, V @ u / T, A @ u / (T * T)


# --------------------------------------------------------------------------- config and types


@dataclass(frozen=True)
class MpcConfig:
    """Mallet MPC parameters (``control.yaml: mpc``)."""

    dt: float = param(
        0.02, unit="s", lo=0.001, hi=0.2, doc="control period; reference is for t + lead + dt"
    )
    lead: float = param(
        0.0, unit="s", lo=0.0, hi=0.2,
        doc="plans start this long after the tick (= joint_qp.lead: the command in flight ends then)",
    )
    n_via: int = param(3, lo=0, hi=12, doc="via-points per candidate")
    n_eval: int = param(20, lo=4, hi=200, doc="evaluation points per candidate")
    n_candidates: int = param(600, lo=8, hi=20000, doc="candidates per tick, special ones included")
    frac_around_previous: float = param(
        0.5, lo=0.0, hi=1.0, doc="share sampled around the previous best"
    )
    via_std: float = param(0.08, unit="m", lo=0.0, hi=1.0, doc="prior spread of the via-points")
    via_std_previous: float = param(
        0.02, unit="m", lo=0.0, hi=1.0, doc="spread around the previous best"
    )
    speed_frac_lo: float = param(
        0.6, lo=0.0, hi=1.0, doc="sampled final speed, lowest fraction of planned"
    )
    speed_frac_hi: float = param(1.0, lo=0.0, hi=1.5, doc="sampled final speed, highest fraction")
    angle_std: float = param(
        0.05, unit="rad", lo=0.0, hi=1.0, doc="direction noise of the final velocity"
    )
    vel_std_abs: float = param(
        0.005, unit="m/s", lo=0.0, hi=1.0, doc="additive final-velocity noise"
    )
    vel_std_rel: float = param(
        0.03, lo=0.0, hi=1.0, doc="final-velocity noise around the previous best, relative"
    )
    horizon_frac: float = param(
        0.2, lo=0.0, hi=1.0, doc="share with a sampled (shifted) contact time"
    )
    horizon_std: float = param(
        0.04, unit="s", lo=0.0, hi=1.0, doc="spread of the sampled contact time"
    )
    t_min: float = param(
        0.06, unit="s", lo=0.0, hi=1.0, doc="shortest horizon replanned; below it the plan is held"
    )
    t_max: float = param(3.0, unit="s", lo=0.1, hi=30.0, doc="longest horizon planned")
    follow_through: float = param(
        0.04, unit="s", lo=0.0, hi=0.5,
        doc="after the contact time the hit goes on at its contact velocity this long, then brakes",
    )
    x_max: float = param(
        1.45, unit="m", lo=0.5, hi=2.0, doc="mallet x upper bound (our half), base frame"
    )
    bound_margin: float = param(0.008, unit="m", lo=0.0, hi=0.1, doc="kept inside the table bounds")
    v_max: float = param(5.0, unit="m/s", lo=0.1, hi=20.0, doc="Cartesian speed limit")
    a_max: float = param(20.0, unit="m/s^2", lo=0.1, hi=200.0, doc="Cartesian acceleration limit")
    n_speed_checks: int = param(
        10, lo=1, hi=200, doc="evaluation points checked against the speed map"
    )
    map_speed_factor: float = param(
        0.98, lo=0.1, hi=1.5, doc="fraction of the speed-map value allowed"
    )
    w_vel: float = param(10.0, lo=0.0, doc="relative final-velocity error weight")
    vel_scale: float = param(
        0.1, unit="m/s", lo=1e-3, hi=10.0, doc="added to |v_c| when normalising"
    )
    timing_jitter: float = param(
        0.01,
        unit="s",
        lo=0.0,
        hi=0.2,
        doc="contact timing uncertainty; acceleration at contact times it counts as velocity error",
    )
    feasible_vel_tol: float = param(
        0.05, lo=0.0, hi=1.0, doc="planned velocity error a feasible plan may have (relative)"
    )
    w_time: float = param(400.0, unit="1/s^2", lo=0.0, doc="contact timing error weight")
    w_smooth: float = param(1e-3, unit="s^3/m^2", lo=0.0, doc="acceleration energy weight")
    w_speed: float = param(5.0, unit="s/m", lo=0.0, doc="penalty per m/s above the speed limits")
    w_acc: float = param(
        0.2, unit="s^2/m", lo=0.0, doc="penalty per m/s^2 above the acceleration limit"
    )
    w_brake: float = param(
        50.0, lo=0.0, doc="cost of the braking candidate (chosen when all else is worse)"
    )
    a_brake: float = param(
        8.0, unit="m/s^2", lo=0.1, hi=200.0, doc="deceleration of the braking candidate"
    )
    t_brake_min: float = param(0.1, unit="s", lo=0.01, hi=2.0, doc="shortest braking duration")
    hold_pos_tol: float = param(
        0.03, unit="m", lo=0.0, hi=1.0, doc="previous plan still aimed at the target"
    )
    hold_time_tol: float = param(0.06, unit="s", lo=0.0, hi=1.0, doc="previous plan still on time")
    start_tol_pos: float = param(
        0.02, unit="m", lo=0.0, hi=1.0, doc="plan from the last reference within this"
    )
    start_tol_vel: float = param(
        0.3, unit="m/s", lo=0.0, hi=10.0, doc="... and within this speed error"
    )
    goto_pos_tol: float = param(0.005, unit="m", lo=0.0, hi=0.5, doc="go-to target reached")
    goto_vel_tol: float = param(
        0.05, unit="m/s", lo=0.0, hi=5.0, doc="go-to target reached at rest"
    )
    goto_t_min: float = param(0.3, unit="s", lo=0.02, hi=10.0, doc="shortest go-to duration")
    goto_duration_lo: float = param(
        0.8, lo=0.1, hi=10.0, doc="sampled go-to duration, lowest multiple of the estimate"
    )
    goto_duration_hi: float = param(
        2.0, lo=0.1, hi=10.0, doc="sampled go-to duration, highest multiple"
    )
    w_goto_time: float = param(1.0, unit="1/s", lo=0.0, doc="go-to duration weight")

    def validate(self) -> None:
        if self.speed_frac_lo > self.speed_frac_hi:
            raise ConfigError("mpc.speed_frac_lo must not exceed mpc.speed_frac_hi")
        if self.goto_duration_lo > self.goto_duration_hi:
            raise ConfigError("mpc.goto_duration_lo must not exceed mpc.goto_duration_hi")
        if self.n_candidates < 4:
            raise ConfigError("mpc.n_candidates must leave room for sampled candidates (>= 4)")


class MpcStatus(StrEnum):
    """Outcome of one MPC tick."""

    OK = "ok"  # best sampled candidate toward the contact
    HOLDING_PLAN = "holding_plan"  # contact too close to replan: previous plan followed
    FOLLOW_THROUGH = "follow_through"  # just past the contact: on at the contact velocity
    GOTO = "goto"  # moving to a point, final velocity zero
    HOLDING_POINT = "holding_point"  # at the go-to point, at rest
    BRAKING_NO_FEASIBLE = (
        "braking_no_feasible"  # every candidate broke the table bounds or cost more
    )
    BRAKING_BAD_INPUT = "braking_bad_input"  # NaN/inf or wrong-size input
    BRAKING_PAST_CONTACT = "braking_past_contact"
    BRAKING_TOO_CLOSE = "braking_contact_too_close"
    BRAKING_TOO_FAR = "braking_contact_too_far"
    BRAKING_UNREACHABLE = "braking_target_unreachable"


@dataclass(frozen=True)
class ContactTarget:
    """What the contact planner asks of the mallet (base frame).

    Attributes:
        pos: mallet centre at contact (2,) [m].
        vel: mallet velocity at contact (2,) [m/s].
        t: absolute contact time [s] (the caller's clock).
        follow_through: past the contact time, go on at the contact velocity for
            ``MpcConfig.follow_through`` (strikes); False: brake at once (pushes).
    """

    pos: np.ndarray
    vel: np.ndarray
    t: float
    follow_through: bool = True


@dataclass(frozen=True)
class MalletRef:
    """Mallet state the joint QP should reach at time ``t`` (base frame).

    Attributes:
        t: [s] time the state refers to.
        pos: (2,) [m]; vel: (2,) [m/s]; acc: (2,) [m/s^2].
        brake: no usable plan: the QP should bring the arm to rest.
    """

    t: float
    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    brake: bool = False


@dataclass(frozen=True)
class MpcResult:
    """One MPC tick.

    Attributes:
        reference: the state for t + dt (what the QP tracks).
        status: what happened.
        braking: the braking candidate is executed.
        cost: cost of the executed candidate (inf when none was scored).
        n_candidates: candidates evaluated.
        n_in_bounds: candidates inside the table bounds.
        horizon: [s] duration of the executed candidate.
        samples_t: (K + 1,) absolute times of the executed path samples [s].
        samples_pos: (K + 1, 2) [m]; samples_vel: (K + 1, 2) [m/s].
        feasible: the executed plan keeps every limit (bounds, speed map, Cartesian
            speed and acceleration) and reaches the target on time with a planned
            velocity error within ``feasible_vel_tol`` (what a contact planner can trust).
        timing_error: [s] planned arrival minus the contact time.
        velocity_error: [-] planned |v_T - v_c| / max(|v_c|, vel_scale).
    """

    reference: MalletRef
    status: MpcStatus
    braking: bool
    cost: float
    n_candidates: int
    n_in_bounds: int
    horizon: float
    samples_t: np.ndarray
    samples_pos: np.ndarray
    samples_vel: np.ndarray
    feasible: bool = False
    timing_error: float = 0.0
    velocity_error: float = 0.0


@dataclass
class _Trajectory:
    """A spline in absolute time: starts at t0, lasts T; holds its last state after."""

    t0: float
    T: float
    u: np.ndarray  # (N + 4, 2)
    kind: str  # "hit" | "goto" | "brake"
    feasible: bool = False
    timing_error: float = 0.0
    velocity_error: float = 0.0

    @property
    def t_end(self) -> float:
        return self.t0 + self.T


@dataclass
class _Batch:
    """Candidates of one tick (arrays over M candidates)."""

    u: np.ndarray  # (N + 4, 2, M)
    T: np.ndarray  # (M,)


# --------------------------------------------------------------------------- MPC


class MalletMPC:
    """Sampling MPC over via-point splines for the mallet (base frame, mallet centre).

    Args:
        config: MPC parameters.
        table: table facts (rims, mallet radius).
        robot: robot facts (the EE bounds, which equal the rims minus the mallet radius).
        speed_map: max mallet speed per position and direction (joint-speed feasibility).
        seed: seed of the candidate sampler.

    Raises:
        ConfigError: inconsistent bounds.
    """

    def __init__(
        self,
        config: MpcConfig,
        table: TableGeometry,
        robot: RobotParams,
        speed_map: SpeedMap,
        seed: int = 0,
    ) -> None:
        self.config = config
        self.speed_map = speed_map
        self.basis = ViaPointBasis(config.n_via, config.n_eval)
        self._stacked = np.vstack([self.basis.pos, self.basis.vel, self.basis.acc])
        step = max(1, config.n_eval // config.n_speed_checks)
        self._speed_check_rows = np.arange(config.n_eval - 1, -1, -step)[::-1]  # always the end
        x_rim_base = table.base_offset_x - table.x_rim
        x_lo = max(x_rim_base + table.mallet_radius, robot.ee_x_min_base) + config.bound_margin
        y_abs = (
            min(table.y_rim - table.mallet_radius, robot.ee_y_abs_max_base) - config.bound_margin
        )
        x_hi = min(config.x_max, table.base_offset_x - table.mallet_radius) - config.bound_margin
        if x_hi <= x_lo or y_abs <= 0:
            raise ConfigError(
                f"mpc bounds are empty: x in [{x_lo:.3f}, {x_hi:.3f}], |y| <= {y_abs:.3f}"
            )
        self.lo = np.array([x_lo, -y_abs])
        self.hi = np.array([x_hi, y_abs])
        self._rng = np.random.default_rng(seed)
        self._seed = seed
        self._prev: _Trajectory | None = None
        self._executed: _Trajectory | None = None
        self._last_ref: MalletRef | None = None
        self.reset()

    # ------------------------------------------------------------------ public

    def reset(self) -> None:
        """Forget the previous plan and reference (e.g. after a teleport or a new episode)."""
        self._rng = np.random.default_rng(self._seed)
        self._prev = None
        self._executed = None
        self._last_ref = None

    def executed_path(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Positions and velocities (len(times), 2) of the last executed path at absolute times.

        None before the first plan or after a tick without a path (bad input with no
        known state). Past its end a hit continues at its final velocity.
        """
        traj = self._executed
        if traj is None:
            return None
        states = [self._state_at(traj, float(ti)) for ti in np.atleast_1d(times)]
        return np.array([st[0] for st in states]), np.array([st[1] for st in states])

    def inside_bounds(self, pos: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        """Whether mallet positions (..., 2) lie inside the MPC's table bounds."""
        p = np.asarray(pos, dtype=float)
        return np.all((p >= self.lo - tol) & (p <= self.hi + tol), axis=-1)

    def plan(
        self, mallet_pos: np.ndarray, mallet_vel: np.ndarray, contact: ContactTarget, t: float
    ) -> MpcResult:
        """One tick toward a contact: sample, score, return the reference for t + lead + dt.

        Never raises: bad inputs, past or too-close contacts and unreachable targets
        give the braking candidate with a status.

        Args:
            mallet_pos: measured mallet centre (2,) [m], base frame.
            mallet_vel: measured mallet velocity (2,) [m/s].
            contact: target mallet state and absolute contact time.
            t: current time [s] (of the measurement); the plan starts at t + lead.
        """
        cfg = self.config
        start = self._start_state(mallet_pos, mallet_vel, t)
        t = t + cfg.lead  # from here on: the plan's start
        if start is None:
            return self._bad_input(t)
        p0, v0 = start
        c_pos = _vec2(contact.pos)
        c_vel = _vec2(contact.vel)
        c_t = _finite_float(contact.t)
        if c_pos is None or c_vel is None or c_t is None:
            return self._brake(p0, v0, t, MpcStatus.BRAKING_BAD_INPUT)
        T_c = c_t - t
        if T_c <= 0.0:
            prev = self._prev
            if (
                contact.follow_through
                and prev is not None
                and prev.kind == "hit"
                and -T_c < cfg.follow_through
                and abs(prev.t_end - c_t) <= cfg.hold_time_tol
            ):
                return self._follow(prev, t, MpcStatus.FOLLOW_THROUGH, cost=0.0)
            return self._brake(p0, v0, t, MpcStatus.BRAKING_PAST_CONTACT)
        if T_c > cfg.t_max:
            return self._brake(p0, v0, t, MpcStatus.BRAKING_TOO_FAR)
        if not self._reachable(c_pos, math.atan2(c_vel[1], c_vel[0])):
            return self._brake(p0, v0, t, MpcStatus.BRAKING_UNREACHABLE)
        if T_c < cfg.t_min:
            prev = self._prev
            if (
                prev is not None
                and prev.kind == "hit"
                and abs(prev.t_end - c_t) <= cfg.hold_time_tol
                and float(np.linalg.norm(prev.u[-2] - c_pos)) <= cfg.hold_pos_tol
            ):
                return self._follow(prev, t, MpcStatus.HOLDING_PLAN, cost=0.0)
            return self._brake(p0, v0, t, MpcStatus.BRAKING_TOO_CLOSE)
        batch = self._sample_hit(p0, v0, c_pos, c_vel, T_c, t)
        return self._choose(batch, p0, v0, t, c_vel, T_c, goto=False)

    def go_to(
        self, mallet_pos: np.ndarray, mallet_vel: np.ndarray, target_pos: np.ndarray, t: float
    ) -> MpcResult:
        """One tick toward a point at rest (home, defend position); the duration is sampled.

        Args:
            mallet_pos: measured mallet centre (2,) [m], base frame.
            mallet_vel: measured mallet velocity (2,) [m/s].
            target_pos: point to rest at (2,) [m].
            t: current time [s] (of the measurement); the plan starts at t + lead.
        """
        cfg = self.config
        start = self._start_state(mallet_pos, mallet_vel, t)
        t = t + cfg.lead  # from here on: the plan's start
        if start is None:
            return self._bad_input(t)
        p0, v0 = start
        target = _vec2(target_pos)
        if target is None:
            return self._brake(p0, v0, t, MpcStatus.BRAKING_BAD_INPUT)
        if not self._reachable(target, 0.0):
            return self._brake(p0, v0, t, MpcStatus.BRAKING_UNREACHABLE)
        dist = float(np.linalg.norm(target - p0))
        speed = float(np.linalg.norm(v0))
        if dist <= cfg.goto_pos_tol and speed <= cfg.goto_vel_tol:
            ref = MalletRef(t + cfg.dt, target.copy(), np.zeros(2), np.zeros(2))
            self._last_ref = ref
            self._prev = None
            self._executed = _Trajectory(
                t,
                cfg.dt,
                self.basis.pack(
                    target,
                    np.zeros(2),
                    np.repeat(target[None], self.basis.n_via, 0),
                    target,
                    np.zeros(2),
                    cfg.dt,
                ),
                "goto",
            )
            ts = np.array([t, t + cfg.dt])
            return MpcResult(
                ref,
                MpcStatus.HOLDING_POINT,
                False,
                0.0,
                0,
                0,
                0.0,
                ts,
                np.vstack([p0, target]),
                np.zeros((2, 2)),
                feasible=True,
            )
        prev = self._prev
        if (
            prev is not None
            and prev.kind == "goto"
            and prev.t_end - t < cfg.t_min
            and float(np.linalg.norm(prev.u[-2] - target)) <= cfg.goto_pos_tol
        ):
            return self._follow(prev, t, MpcStatus.GOTO, cost=0.0)
        batch = self._sample_goto(p0, v0, target, dist, speed, t)
        return self._choose(batch, p0, v0, t, np.zeros(2), 0.0, goto=True)

    # ------------------------------------------------------------------ sampling

    def _reachable(self, pos: np.ndarray, angle: float) -> bool:
        """Inside the bounds, and the arm can move there (the speed map is not zero)."""
        return bool(self.inside_bounds(pos)) and float(self.speed_map.max_speed(pos, angle)) > 0.0

    def _start_state(
        self, pos: np.ndarray, vel: np.ndarray, t: float
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """The state to plan from, at ``t + lead``: the executed path's when the measurement
        at ``t`` agrees with the path at ``t``, else the measurement moved on as the path.

        With a lead the arm's command in flight, planned from the executed path, ends at
        ``t + lead``: the new plan starts there, where the joint QP starts its step. The
        path is evaluated at the tick's own time, so a tick that comes late (or early)
        starts where the mallet is meant to be then; starting from the last reference
        (due at its slot) would lose the tick's offset of motion, and the joint QP,
        which moves its own start on by the offset, would see the reference fall behind
        and back off.
        """
        p = _vec2(pos)
        v = _vec2(vel)
        if p is None or v is None or _finite_float(t) is None:
            return None
        ref = self._last_ref
        traj = self._executed
        cfg = self.config
        t0 = t + cfg.lead
        if (ref is not None and traj is not None and not ref.brake
                and abs(ref.t - t0) <= 0.5 * cfg.dt):
            p_now, v_now, _ = self._state_at(traj, t)
            p_plan, v_plan, _ = self._state_at(traj, t0)
            if (
                float(np.linalg.norm(p_now - p)) <= cfg.start_tol_pos
                and float(np.linalg.norm(v_now - v)) <= cfg.start_tol_vel
            ):
                return p_plan, v_plan
            # the arm is off the path (a hard stroke it lags): the measurement, moved on
            # as the path moves on to the plan's start
            return p + (p_plan - p_now), v + (v_plan - v_now)
        return p, v

    def _shifted_vias(self, prev: _Trajectory, t: float, T: float) -> np.ndarray:
        """Via-points (N, 2) that follow the previous plan over the knots of a new horizon T."""
        s_prev = (t + T * self.basis.knots[1:-1] - prev.t0) / prev.T
        P, _, _ = self.basis.rows(s_prev)
        return P @ prev.u

    def _braking_trajectory(self, p0: np.ndarray, v0: np.ndarray, t: float) -> _Trajectory:
        """Constant deceleration along the current velocity, stopping inside the bounds."""
        cfg = self.config
        speed = float(np.linalg.norm(v0))
        T = max(cfg.t_brake_min, speed / cfg.a_brake)
        lo = np.minimum(self.lo, p0)
        hi = np.maximum(self.hi, p0)
        for k in range(2):  # shorten the stop so p0 + v0 T / 2 stays in the box
            if v0[k] > 1e-12:
                T = min(T, 2.0 * (hi[k] - p0[k]) / v0[k])
            elif v0[k] < -1e-12:
                T = min(T, 2.0 * (lo[k] - p0[k]) / v0[k])
        T = max(
            T, 1e-6
        )  # at the bound moving outward: stop at once (the QP limits the deceleration)
        p_stop = p0 + 0.5 * T * v0
        # the cubic Hermite from (p0, v0) to (p_stop, 0) is this constant-deceleration parabola
        s = self.basis.knots[1:-1]
        vias = p0[None] + T * v0[None] * (s - 0.5 * s * s)[:, None]
        u = self.basis.pack(p0, v0, vias, p_stop, np.zeros(2), T)
        return _Trajectory(t, T, u, "brake")

    def _batch(
        self,
        p0: np.ndarray,
        v0: np.ndarray,
        pT: np.ndarray,
        vT: np.ndarray,
        T: np.ndarray,
        via_std: np.ndarray,
        prev_slots: slice,
        prev_vias: np.ndarray | None,
        t: float,
    ) -> _Batch:
        """Candidates in the layout (N + 4, 2, M); slot 0 is the braking candidate.

        Via-points are the smoothness prior's mean for each candidate's boundary states
        (the minimum-acceleration path), replaced by the shifted previous best in
        ``prev_slots``, plus prior-shaped noise of spread ``via_std`` (M,) [m].
        """
        b = self.basis
        n = b.n_via
        M = T.shape[0]
        U = np.empty((b.n_in, 2, M))
        U[0] = p0[:, None]
        U[1] = v0[:, None] * T
        U[n + 2] = pT[:, None]
        U[n + 3] = vT.T * T
        if n:
            bnd = np.stack([U[0], U[1], U[n + 2], U[n + 3]]).reshape(4, 2 * M)
            vias = (b.prior_mean @ bnd).reshape(n, 2, M)
            if prev_vias is not None:
                vias[:, :, prev_slots] = prev_vias[:, :, None]
            z = self._rng.standard_normal((n, 2 * M))
            vias += (b.prior_chol @ z).reshape(n, 2, M) * via_std
            U[2 : n + 2] = vias
        brake = self._braking_trajectory(p0, v0, t)
        U[:, :, 0] = brake.u
        T = T.copy()
        T[0] = brake.T
        return _Batch(U, T)

    def _sample_hit(
        self,
        p0: np.ndarray,
        v0: np.ndarray,
        c_pos: np.ndarray,
        c_vel: np.ndarray,
        T_c: float,
        t: float,
    ) -> _Batch:
        """Slots: 0 braking, 1 nominal, [2 shifted previous best, around it], then the prior."""
        cfg = self.config
        M = cfg.n_candidates
        rng = self._rng
        prev = self._prev if (self._prev is not None and self._prev.kind == "hit") else None
        # final velocities: planned direction, sampled magnitude, small direction noise
        speed_c = float(np.linalg.norm(c_vel))
        ang_c = math.atan2(c_vel[1], c_vel[0]) if speed_c > 0 else 0.0
        mag = speed_c * rng.uniform(cfg.speed_frac_lo, cfg.speed_frac_hi, M)
        ang = ang_c + cfg.angle_std * rng.standard_normal(M)
        vT = np.column_stack([mag * np.cos(ang), mag * np.sin(ang)])
        vT += cfg.vel_std_abs * rng.standard_normal((M, 2))
        T = np.full(M, T_c)
        shifted = rng.uniform(size=M) < cfg.horizon_frac
        T[shifted] = np.maximum(
            cfg.t_min, T_c + cfg.horizon_std * rng.standard_normal(int(shifted.sum()))
        )
        via_std = np.full(M, cfg.via_std)
        vT[1], T[1], via_std[:2] = c_vel, T_c, 0.0
        prev_slots = slice(0, 0)
        prev_vias = None
        if prev is not None:
            n_prev = 1 + int(round(cfg.frac_around_previous * (M - 3)))
            prev_slots = slice(2, 2 + n_prev)
            T_p = max(prev.t_end - t, cfg.t_min)
            T[prev_slots] = np.where(shifted[prev_slots], T[prev_slots], T_p)
            T[2] = T_p
            v_prev = prev.u[-1] / prev.T
            spread = cfg.vel_std_abs + cfg.vel_std_rel * float(np.linalg.norm(v_prev))
            vT[prev_slots] = v_prev + spread * rng.standard_normal((n_prev, 2))
            vT[2] = v_prev
            via_std[prev_slots] = cfg.via_std_previous
            via_std[2] = 0.0
            prev_vias = self._shifted_vias(prev, t, T_p)
        return self._batch(p0, v0, c_pos, vT, T, via_std, prev_slots, prev_vias, t)

    def _sample_goto(
        self,
        p0: np.ndarray,
        v0: np.ndarray,
        target: np.ndarray,
        dist: float,
        speed: float,
        t: float,
    ) -> _Batch:
        """As :meth:`_sample_hit` with zero final velocity and a sampled duration."""
        cfg = self.config
        M = cfg.n_candidates
        rng = self._rng
        # rest-to-rest cubic: peak acceleration 6 d / T^2, peak speed 1.5 d / T
        t_est = max(
            cfg.goto_t_min,
            math.sqrt(6.0 * dist / cfg.a_max),
            1.5 * dist / cfg.v_max,
            2.0 * speed / cfg.a_max,
        )
        prev = self._prev
        if prev is not None and (
            prev.kind != "goto" or float(np.linalg.norm(prev.u[-2] - target)) > cfg.goto_pos_tol
        ):
            prev = None
        T = t_est * rng.uniform(cfg.goto_duration_lo, cfg.goto_duration_hi, M)
        T[1] = t_est
        via_std = np.full(M, cfg.via_std)
        via_std[:2] = 0.0
        prev_slots = slice(0, 0)
        prev_vias = None
        if prev is not None:
            n_prev = 1 + int(round(cfg.frac_around_previous * (M - 3)))
            prev_slots = slice(2, 2 + n_prev)
            T_p = max(prev.t_end - t, cfg.t_min)
            T[prev_slots] = np.maximum(
                cfg.t_min, T_p + cfg.horizon_std * rng.standard_normal(n_prev)
            )
            T[2] = T_p
            via_std[prev_slots] = cfg.via_std_previous
            via_std[2] = 0.0
            prev_vias = self._shifted_vias(prev, t, T_p)
        return self._batch(p0, v0, target, np.zeros((M, 2)), T, via_std, prev_slots, prev_vias, t)

    # ------------------------------------------------------------------ scoring

    def score(
        self,
        batch_u: np.ndarray,
        batch_T: np.ndarray,
        p0: np.ndarray,
        c_vel: np.ndarray,
        T_c: float,
        goto: bool,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Score candidates ``u`` (N + 4, 2, M) of durations ``T`` (M,).

        Bounds are hard (candidates outside cost inf); speed (Cartesian and the
        joint-speed map), acceleration and timing are penalties.

        Returns:
            cost (M,), inside the bounds (M,), within the speed and acceleration limits (M,).
        """
        cfg = self.config
        K = self.basis.n_eval
        M = batch_T.shape[0]
        # one matmul for positions, velocities and accelerations: (3K, J) @ (J, 2M)
        U = batch_u.reshape(self.basis.n_in, 2 * M)
        R = (self._stacked @ U).reshape(3, K, 2, M)
        inv_T = 1.0 / batch_T
        Px, Py = R[0, :, 0], R[0, :, 1]
        Vx, Vy = R[1, :, 0] * inv_T, R[1, :, 1] * inv_T
        inv_T2 = inv_T * inv_T
        Ax, Ay = R[2, :, 0] * inv_T2, R[2, :, 1] * inv_T2
        lo = np.minimum(self.lo, p0)  # a start inside the margin may not go further out
        hi = np.maximum(self.hi, p0)
        viol = np.maximum.reduce(
            [
                (lo[0] - Px).max(axis=0),
                (Px - hi[0]).max(axis=0),
                (lo[1] - Py).max(axis=0),
                (Py - hi[1]).max(axis=0),
            ]
        )
        feasible = viol <= 1e-9
        speed = np.sqrt(Vx * Vx + Vy * Vy)
        chk = self._speed_check_rows
        map_lim = self.speed_map.max_speed_xy(Px[chk], Py[chk], np.arctan2(Vy[chk], Vx[chk]))
        v_lim = np.minimum(cfg.v_max, cfg.map_speed_factor * map_lim)
        speed_excess = np.maximum(speed[chk] - v_lim, 0.0).max(axis=0)
        speed_excess = np.maximum(speed_excess, (speed - cfg.v_max).max(axis=0))
        acc2 = Ax * Ax + Ay * Ay
        acc_excess = np.maximum(np.sqrt(acc2.max(axis=0)) - cfg.a_max, 0.0)
        effort = acc2.mean(axis=0) * batch_T
        cost = cfg.w_smooth * effort + cfg.w_speed * speed_excess + cfg.w_acc * acc_excess
        if goto:
            cost = cost + cfg.w_goto_time * batch_T
        else:
            vTx, vTy = batch_u[-1, 0] * inv_T, batch_u[-1, 1] * inv_T
            denom = (float(np.linalg.norm(c_vel)) + cfg.vel_scale) ** 2
            # velocity error at contact, plus the error a contact timing error would add
            jitter = cfg.timing_jitter**2 * acc2[-1]
            cost = (
                cost + cfg.w_vel * ((vTx - c_vel[0]) ** 2 + (vTy - c_vel[1]) ** 2 + jitter) / denom
            )
            cost = cost + cfg.w_time * (batch_T - T_c) ** 2
        cost = np.where(feasible, cost, np.inf)
        return cost, feasible, (speed_excess <= 0.0) & (acc_excess <= 0.0)

    def _choose(
        self,
        batch: _Batch,
        p0: np.ndarray,
        v0: np.ndarray,
        t: float,
        c_vel: np.ndarray,
        T_c: float,
        goto: bool,
    ) -> MpcResult:
        cfg = self.config
        cost, feasible, limits_ok = self.score(batch.u, batch.T, p0, c_vel, T_c, goto)
        cost[0] = cfg.w_brake if feasible[0] else np.inf  # the braking candidate
        best = int(np.argmin(cost))
        n = int(cost.size)
        n_feas = int(feasible.sum())
        if not np.isfinite(cost[best]) or best == 0:
            res = self._brake(p0, v0, t, MpcStatus.BRAKING_NO_FEASIBLE)
            return MpcResult(
                res.reference,
                res.status,
                True,
                float(cost[0]),
                n,
                n_feas,
                res.horizon,
                res.samples_t,
                res.samples_pos,
                res.samples_vel,
            )
        T_best = float(batch.T[best])
        u_best = batch.u[:, :, best].copy()
        timing = 0.0 if goto else T_best - T_c
        v_err = 0.0
        if not goto:
            speed_c = float(np.linalg.norm(c_vel))
            v_err = float(np.linalg.norm(u_best[-1] / T_best - c_vel)) / max(speed_c, cfg.vel_scale)
        ok = bool(limits_ok[best]) and abs(timing) < 1e-9 and v_err <= cfg.feasible_vel_tol
        traj = _Trajectory(t, T_best, u_best, "goto" if goto else "hit", ok, timing, v_err)
        self._prev = traj
        return self._follow(
            traj, t, MpcStatus.GOTO if goto else MpcStatus.OK, float(cost[best]), n, n_feas
        )

    # ------------------------------------------------------------------ outputs

    def _state_at(
        self, traj: _Trajectory, t_abs: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity, acceleration of a trajectory at an absolute time.

        Past the end a hit continues at its final velocity (follow-through); a go-to or
        a braking path holds its end point.
        """
        if t_abs <= traj.t_end:
            s = max(0.0, (t_abs - traj.t0) / traj.T)  # before its start: its start state
            P, V, A = self.basis.evaluate(traj.u, traj.T, s)
            return P[0], V[0], A[0]
        p_end = traj.u[-2].copy()
        v_end = traj.u[-1] / traj.T
        if traj.kind == "hit":  # follow-through, kept inside the bounds
            p = p_end + v_end * (t_abs - traj.t_end)
            p = np.clip(p, np.minimum(self.lo, p_end), np.maximum(self.hi, p_end))
            return p, v_end.copy(), np.zeros(2)
        return p_end, np.zeros(2), np.zeros(2)

    def _follow(
        self,
        traj: _Trajectory,
        t: float,
        status: MpcStatus,
        cost: float,
        n: int = 0,
        n_feas: int = 0,
    ) -> MpcResult:
        cfg = self.config
        t_ref = t + cfg.dt
        self._executed = traj
        p, v, a = self._state_at(traj, t_ref)
        braking = traj.kind == "brake"
        ref = MalletRef(t_ref, p, v, a, brake=False)
        self._last_ref = ref
        t_rel = max(traj.t_end - t, 0.0)
        s = np.concatenate([[0.0], self.basis.s_eval])
        ts = t + s * t_rel if t_rel > 0 else np.array([t, t_ref])
        if t_rel > 0 and t >= traj.t0:
            P, V, _ = self.basis.evaluate(traj.u, traj.T, (ts - traj.t0) / traj.T)
        else:
            P = np.vstack([p, p])
            V = np.vstack([v, v])
            ts = np.array([t, t_ref])
        return MpcResult(
            ref,
            status,
            braking,
            cost,
            n,
            n_feas,
            traj.T,
            ts,
            P,
            V,
            traj.feasible,
            traj.timing_error,
            traj.velocity_error,
        )

    def _brake(self, p0: np.ndarray, v0: np.ndarray, t: float, status: MpcStatus) -> MpcResult:
        traj = self._braking_trajectory(p0, v0, t)
        self._prev = None
        return self._follow(traj, t, status, cost=self.config.w_brake)

    def _bad_input(self, t: float) -> MpcResult:
        """No usable mallet state: brake from the last reference, or ask the QP to stop the arm."""
        last = self._last_ref
        t_ok = _finite_float(t)
        if last is not None and t_ok is not None:
            return self._brake(last.pos.copy(), last.vel.copy(), t_ok, MpcStatus.BRAKING_BAD_INPUT)
        t_ref = (t_ok if t_ok is not None else 0.0) + self.config.dt
        pos = last.pos.copy() if last is not None else np.full(2, np.nan)
        ref = MalletRef(t_ref, pos, np.zeros(2), np.zeros(2), brake=True)
        self._prev = None
        self._executed = None
        return MpcResult(
            ref,
            MpcStatus.BRAKING_BAD_INPUT,
            True,
            math.inf,
            0,
            0,
            0.0,
            np.array([t_ref]),
            pos[None].copy(),
            np.zeros((1, 2)),
        )


def _vec2(x: object) -> np.ndarray | None:
    """A finite (2,) float copy of ``x``, or None."""
    try:
        a = np.array(x, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        return None
    return a


def _finite_float(x: object) -> float | None:
    try:
        v = float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None
