"""Low-level joint controller of the sim: what the robot's own controller does at 1 kHz.

Each 50 Hz command (q, dq to be reached at ``t_target``) becomes a cubic in time
from the current *desired* state to (q, dq) at ``t_target``. Every physics step the
cubic gives (q_des, dq_des, qdd_des), tracked by PD plus inverse-dynamics
feed-forward with MuJoCo's own mass matrix and bias forces:

    tau = M(q) qdd_des + bias(q, dq) + Kp (q_des - q) + Kd (dq_des - dq)

clipped to the torque limits. Once ``t_target`` has passed with no new command the
desired state holds the last target at zero velocity. Observed joint velocities are
low-pass filtered as the challenge sim does (``g`` new + ``1 - g`` old per step).

How it is cheap enough for Python at 1 kHz:

- the PD part and the clipping run inside MuJoCo: each arm joint has an affine
  actuator with force ``kp ctrl - kp q - kd dq`` limited to ``+-tau_max``
  (:class:`sim_bridge.scene.ArmActuation`), so the controller only writes
  ``ctrl = q_des + (kd/kp) dq_des + tau_ff/kp``;
- the cubic's coefficients (already combined with ``kd/kp``) sit in one matrix;
  :meth:`JointTrackingController.advance` evaluates ``q_des + (kd/kp) dq_des`` and
  ``qdd_des`` of every robot for all steps up to the next agent tick (or segment
  end) in one matrix product, so a physics step only adds
  ``(M qdd_des + bias) / kp`` (one ``mj_mulM`` on the mass matrix ``mj_step1``
  factored, three in-place vector operations) and the two servo angles;
- the velocity filter stores each step's ``qvel`` and folds the block in on demand.

:meth:`JointTrackingController.before_step` is the same control law written out
step by step (the reference the fast path is tested against).

The controller also sets the two striker servos of each robot every step so that
the mallet's local z stays along world -z (mallet parallel to the table).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from airli_ros.core.errors import ModelError
from airli_ros.core.params import param
from sim_bridge.scene import ArmActuation, SceneIndex

__all__ = ["ControllerConfig", "JointTrackingController"]

N_ARM = 7
_Point = tuple[np.ndarray, np.ndarray, float]  # (q, dq, time): a trajectory point
# [s] float slack when comparing sim times (k * dt) with segment end times
_TIME_EPS = 1e-9
# coefficients (a0..a3) -> coefficients of the first / second time derivative
_D_VEL = np.array([[0, 0, 0, 0], [1, 0, 0, 0], [0, 2, 0, 0], [0, 0, 3, 0]], dtype=float)
_D_ACC = np.array([[0, 0, 0, 0], [0, 0, 0, 0], [2, 0, 0, 0], [0, 6, 0, 0]], dtype=float)
_POWERS = np.arange(4.0)
# coefficients (a0..a3) -> (a0..a3, those of the first, those of the second derivative)
_DERIVATIVES = np.vstack((np.eye(4), _D_VEL.T, _D_ACC.T))


def _powers(s: float) -> tuple[float, float, float]:
    return s, s * s, s * s * s


def _hermite_to_cubic(T: float) -> np.ndarray:
    """(4, 4) map from (q0, v0, q1, v1) to the cubic's a0..a3 on [0, T] [s]."""
    T2 = T * T
    T3 = T2 * T
    return np.array([
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [-3.0 / T2, -2.0 / T, 3.0 / T2, -1.0 / T],
        [2.0 / T3, 1.0 / T2, -2.0 / T3, 1.0 / T2],
    ])


@dataclass(frozen=True)
class ControllerConfig:
    """Gains and timing of the low-level controller (``params/bridge.yaml``, ``controller``)."""

    kp: tuple[float, ...] = param((1500, 1500, 1200, 1200, 1000, 1000, 500), unit="N m/rad",
                                  length=7, lo=1e-3, hi=1e5)
    kd: tuple[float, ...] = param((60, 80, 60, 30, 10, 1, 0.5), unit="N m s/rad",
                                  length=7, lo=0.0, hi=1e4)
    velocity_filter_gain: float = param(0.274, lo=0.0, hi=1.0,
                                        doc="weight of the newest joint velocity per step")
    min_horizon: float = param(0.001, unit="s", lo=1e-6, hi=0.1,
                               doc="shortest cubic segment; a closer target is reached in this time")
    home_speed_fraction: float = param(0.5, lo=0.05, hi=1.0,
                                       doc="peak joint speed of a move home, fraction of the limit")
    home_min_duration: float = param(0.5, unit="s", lo=0.02, hi=10.0)
    run_out_decel: tuple[float, ...] = param(
        (8.0, 8.0, 10.0, 10.0, 12.0, 15.0, 15.0), unit="rad/s^2", length=7, lo=0.1, hi=1e3,
        doc="a segment that ends with no next command runs out to rest at this deceleration")

    def actuation(self, tau_max: np.ndarray) -> ArmActuation:
        """The scene's arm actuators for these gains and the torque limits (7,) [N m]."""
        return ArmActuation(kp=tuple(float(k) for k in self.kp),
                            kd=tuple(float(k) for k in self.kd),
                            tau_max=tuple(float(x) for x in tau_max))


class JointTrackingController:
    """Cubic interpolation + PD + inverse dynamics for every robot arm of a scene.

    Args:
        model: the compiled scene (built with :meth:`ControllerConfig.actuation`).
        data: the data the controller acts on (its arrays are bound once).
        index: addresses of the robots in ``model``.
        config: gains and timing.
        dq_max: (7,) [rad/s] velocity limits of one arm (used to time moves home).
        block: steps of joint velocity kept before they are folded into the filter,
            and the length of a tabulated run of the law (the sim gives its agent period).

    Raises:
        ModelError: the model's actuators do not follow the dof order.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, index: SceneIndex,
                 config: ControllerConfig, dq_max: np.ndarray, block: int = 20) -> None:
        self.model = model
        self.data = data
        self.index = index
        self.config = config
        nv = model.nv
        n_rob = len(index.robots)
        self._n_robots = n_rob
        self._dt = float(model.opt.timestep)
        self._run_out_decel = np.asarray(config.run_out_decel, dtype=float)
        self._arm = [slice(r.arm_dof, r.arm_dof + N_ARM) for r in index.robots]
        offsets = {r.arm_dof - r.arm_ctrl for r in index.robots}
        offsets |= {r.striker_dof - r.servo_ctrl for r in index.robots}
        if len(offsets) != 1 or model.nu != nv - next(iter(offsets)):
            raise ModelError("scene: actuators must follow the dof order (arm, servos per robot)")
        off = next(iter(offsets))
        self._ctrl_off = off
        kp = np.zeros(nv)
        kd = np.zeros(nv)
        for sl in self._arm:
            kp[sl] = config.kp
            kd[sl] = config.kd
        self._inv_kp = np.divide(1.0, kp, out=np.zeros(nv), where=kp > 0)
        self._rho = kd * self._inv_kp            # kd / kp
        self._dq_max = np.asarray(dq_max, dtype=float).copy()
        # views into data, bound once (attribute access builds a new array each time)
        self._qvel = data.qvel
        self._bias = data.qfrc_bias
        self._xmat = data.xmat
        self._ctrl = data.ctrl
        self._force = data.actuator_force
        # segment of each robot: q(s) = a0 + a1 s + a2 s^2 + a3 s^3, s = t - t0
        self._coef = np.zeros((n_rob, 4, N_ARM))
        self._states = np.zeros((4, N_ARM))      # q0, v0, q1, v1 of a new segment
        self._segment = np.zeros((12, N_ARM))    # its coefficients and their derivatives
        self._pw2 = np.zeros((2, 4))
        self._pw2[0, 0] = 1.0
        # per robot, Python floats (cheaper than numpy scalars in the 1 kHz loop)
        self._t0 = [0.0] * n_rob
        self._t_end = [-math.inf] * n_rob  # -inf: holding
        # points (q, dq, time) to go on to, in order, when the segment ends: a queued
        # command and its continuation, or the current command's continuation
        self._then: list[list[_Point]] = [[] for _ in range(n_rob)]
        self._hermite_T = math.nan
        self._hermite = np.eye(4)
        self._next_switch = math.inf
        # With pow = (1, s, s^2, s^3 of each robot), a row vector:
        #   pow @ self._lin_coef = q_des + (kd/kp) dq_des  on the actuated dofs (ctrl order),
        #   pow @ self._acc_coef = qdd_des                 on every dof.
        self._n_lin = nv - off
        self._coef_all = np.zeros((4 * n_rob, nv - off + nv))
        self._lin_coef = self._coef_all[:, :nv - off]
        self._acc_coef = self._coef_all[:, nv - off:]
        # per robot, views bound once: its coefficients, its blocks of the two
        # evaluation matrices, its kd / kp
        self._rows = [(self._coef[i],
                       self._lin_coef[4 * i:4 * i + 4, sl.start - off:sl.stop - off],
                       self._acc_coef[4 * i:4 * i + 4, sl],
                       self._rho[sl].copy())
                      for i, sl in enumerate(self._arm)]
        # the tabulated run: rows for steps _tab_k0 .. _tab_end - 1 (empty: none yet)
        self._tab_k0 = 0
        self._tab_end = 0
        self._tab_lin: list[np.ndarray] = []
        self._tab_acc: list[np.ndarray] = []
        self._mqdd = np.zeros(nv)
        self._mqdd_ctrl = self._mqdd[off:]
        self._inv_kp_ctrl = self._inv_kp[off:].copy()
        # velocity filter: y <- (1-g) y + g v each step, folded in per block
        g = float(config.velocity_filter_gain)
        self._keep = 1.0 - g
        self._block = np.zeros((block, nv))
        self._block_rows = list(self._block)
        self._n_block = 0
        # weights[n][j]: weight of the j-th stored sample when n are folded in
        self._fold_w = [g * self._keep ** np.arange(n - 1, -1, -1) for n in range(block + 1)]
        self._fold_keep = [self._keep ** n for n in range(block + 1)]
        self._dq_filt = np.zeros(nv)
        self._wrist = [r.wrist_body for r in index.robots]
        self._servo = [r.servo_ctrl for r in index.robots]
        # flat index of R7[2, 0] (third row of link 7's rotation) and the servo ctrl index
        self._servo_rows = [(9 * r.wrist_body + 6, r.servo_ctrl) for r in index.robots]
        self._xmat_flat = data.xmat.reshape(-1)
        self._servo_src = np.array([k + j for k, _ in self._servo_rows for j in range(3)])
        self._servo_dst = [(act, act + 1, 3 * i) for i, (_, act) in enumerate(self._servo_rows)]

    # ------------------------------------------------------------------ targets
    def reset(self, t: float, q_hold: list[np.ndarray]) -> None:
        """Hold robot i at ``q_hold[i]`` with zero velocity; the filter restarts at ``qvel``."""
        for i, q in enumerate(q_hold):
            self._set_hold(i, np.asarray(q, dtype=float))
        self._t0 = [float(t)] * self._n_robots
        self._then = [[] for _ in range(self._n_robots)]
        self._next_switch = math.inf
        self._dq_filt[:] = self._qvel
        self._n_block = 0

    def desired(self, robot: int, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Desired (q, dq) [rad, rad/s] of robot number ``robot`` at time ``t`` [s] (copies)."""
        self._run_out_until(t)
        out = np.empty((2, N_ARM))
        self._desired_into(robot, t, out)
        return out[0], out[1]

    def _run_out_until(self, t: float) -> None:
        """Switch segments that ended before ``t`` to their run-out (then hold) now.

        The switch is otherwise made lazily when the steps reach it; a command or a
        query between steps must see the run-out's state, not the ended segment's
        end position at rest (which would start the next cubic from zero velocity).
        """
        while t > self._next_switch + _TIME_EPS:
            self._switch_holds(t)

    def _desired_into(self, robot: int, t: float, out: np.ndarray) -> None:
        """Write the desired q (row 0) and dq (row 1) at ``t`` into ``out`` (2, 7)."""
        t_end = self._t_end[robot]
        pw = self._pw2                      # rows: (1, s, s^2, s^3), (0, 1, 2 s, 3 s^2)
        if t > t_end + _TIME_EPS:
            # holding, or past the end: the segment's end position at rest
            t = t_end if t_end > -math.inf else self._t0[robot]
            pw[0, 1:] = _powers(t - self._t0[robot])
            pw[1, 1:] = 0.0
        else:
            # at the end time itself the segment's end state holds (velocity continuity
            # when the next command arrives exactly then)
            s1, s2, s3 = _powers(min(t, t_end) - self._t0[robot])
            pw[:, 1:] = ((s1, s2, s3), (1.0, 2.0 * s1, 3.0 * s2))
        np.dot(pw, self._coef[robot], out=out)

    def set_target(self, robot: int, q: np.ndarray, dq: np.ndarray, t_target: float,
                   t_now: float,
                   then: tuple[np.ndarray, np.ndarray, float] | None = None,
                   t_start: float | None = None) -> None:
        """Start a cubic from the desired state at ``t_now`` to (q, dq) at ``t_target``.

        The caller validates the command (finite, within limits, in the future); a
        target closer than ``min_horizon`` is given ``min_horizon``. ``then`` (q, dq,
        time) is the command's continuation: when the segment ends with no newer
        command, a cubic on to it follows (instead of the run-out to rest).
        ``t_start`` is the time the command was meant to start (its stamp):

        * before ``t_now`` (it came late): the cubic starts from the desired state
          then, when the current segment already covered that time, so the arm
          continues on the path the command planned instead of a compressed one;
        * after ``t_now`` (it came early, as a joint trajectory controller takes a
          trajectory stamped in the future): the current segment runs on until
          ``t_start`` (cut there if it lasts longer) and the cubic to (q, dq) starts
          from its state then. A command planned one period ahead from the end of the
          one in flight so joins the arm's path without a jump, however late within
          that period it arrives.
        """
        t_now = float(t_now)
        point = (np.array(q, dtype=float), np.array(dq, dtype=float), float(t_target))
        queue = [point] if then is None else [point, then]
        if t_start is not None and self._queue(robot, queue, float(t_start), t_now):
            return
        self._then[robot] = queue[1:]
        states = self._states                  # rows: q0, v0, q1, v1
        t0, T = self._segment_times(robot, t_target, t_now, t_start)
        self._desired_into(robot, t0, states[:2])
        states[2] = q
        states[3] = dq
        if T != self._hermite_T:  # commands nearly always span the same 20 ms
            self._hermite = _DERIVATIVES @ _hermite_to_cubic(T)
            self._hermite_T = T
        self._t0[robot] = t0
        self._t_end[robot] = t0 + T
        self._load_rows(robot, np.dot(self._hermite, states, out=self._segment))
        self._update_next_switch()

    def _queue_at(self, robot: int, t_start: float, t_now: float) -> tuple[int, np.ndarray] | None:
        """Where a command meant to start at ``t_start`` (ahead of ``t_now``) joins the
        path: (number of queued points kept, desired q then), or None when it cannot
        wait (``t_start`` not ahead, or not on the path: it starts now).

        Inside the current segment the segment is cut there (0 points kept); at a
        queued point's time (a command already waiting for its own start, as in
        lockstep, where the next tick comes exactly at the current segment's end) the
        points up to it are kept.
        """
        self._run_out_until(t_now)
        if not t_start > t_now + _TIME_EPS:
            return None
        if t_start <= self._t_end[robot] + _TIME_EPS:
            out = np.empty((2, N_ARM))
            self._desired_into(robot, t_start, out)
            return 0, out[0]
        for k, (q, _, t_k) in enumerate(self._then[robot]):
            if abs(t_k - t_start) <= _TIME_EPS:
                return k + 1, q
        return None

    def _queue(self, robot: int, points: list[_Point], t_start: float, t_now: float) -> bool:
        """Queue ``points`` to start at ``t_start``; False when they cannot wait (start now)."""
        at = self._queue_at(robot, t_start, t_now)
        if at is None or points[0][2] < t_start + self.config.min_horizon:
            return False
        kept = at[0]
        if kept == 0:
            self._t_end[robot] = t_start
            self._tab_end = self._tab_k0  # the tabulated run is out of date
            self._update_next_switch()
        self._then[robot] = self._then[robot][:kept] + points
        return True

    def _segment_times(self, robot: int, t_target: float, t_now: float,
                       t_start: float | None) -> tuple[float, float]:
        """(start, duration) [s] of the cubic that :meth:`set_target` would start now
        (for a command that does not wait for its start)."""
        self._run_out_until(t_now)
        t0 = t_now
        if (t_start is not None and t_start < t_now - _TIME_EPS
                and t_start >= self._t0[robot] - _TIME_EPS):
            t0 = float(t_start)
        return t0, max(float(t_target) - t0, t_now + self.config.min_horizon - t0)

    def reach_ratio(self, robot: int, q: np.ndarray, t_target: float, t_now: float,
                    t_start: float | None = None) -> float:
        """The mean joint speed the cubic to ``q`` needs, over the velocity limit (max over
        joints): above 1 the point cannot be reached in time from where the arm is."""
        at = None if t_start is None else self._queue_at(robot, float(t_start), float(t_now))
        if at is not None:  # it waits for its start: from the path's state then
            q0, T = at[1], max(float(t_target) - float(t_start), self.config.min_horizon)
        else:
            t0, T = self._segment_times(robot, t_target, float(t_now), t_start)
            out = np.empty((2, N_ARM))
            self._desired_into(robot, t0, out)
            q0 = out[0]
        return float(np.max(np.abs(np.asarray(q, dtype=float) - q0) / (T * self._dq_max)))

    def home_duration(self, robot: int, q_home: np.ndarray, t_now: float) -> float:
        """[s] duration of a smooth move to ``q_home`` within the home speed fraction."""
        q0, v0 = self.desired(robot, t_now)
        # a rest-to-rest cubic peaks at 1.5 * distance / duration; allow for the start speed
        reach = np.abs(np.asarray(q_home) - q0) + np.abs(v0) * self.config.home_min_duration
        peak = 1.5 * reach / (self.config.home_speed_fraction * self._dq_max)
        return max(self.config.home_min_duration, float(np.max(peak)))

    def move_to(self, robot: int, q: np.ndarray, t_now: float, duration: float) -> None:
        """Reach ``q`` [rad] at zero velocity ``duration`` [s] after ``t_now``."""
        self.set_target(robot, q, np.zeros(N_ARM), t_now + duration, t_now)

    def segment_end(self, robot: int) -> float:
        """[s] end time of robot ``robot``'s current segment (-inf when holding)."""
        return self._t_end[robot]

    def _set_hold(self, robot: int, q: np.ndarray) -> None:
        seg = self._segment
        seg[0] = q
        seg[1:] = 0.0
        self._t_end[robot] = -math.inf
        self._load_rows(robot, seg)

    def _load_rows(self, robot: int, seg: np.ndarray) -> None:
        """Take robot ``robot``'s new segment (rows: a0..a3, d/dt, d2/dt2 coefficients).

        ``seg`` is (12, 7): the cubic's coefficients per joint, then those of its
        first and second time derivative.
        """
        coef, lin, acc, rho = self._rows[robot]
        coef[...] = seg[0:4]
        # q + rho dq on the actuator inputs, qdd on the dofs
        np.multiply(seg[4:8], rho, out=lin)
        lin += coef
        acc[...] = seg[8:12]
        self._tab_end = self._tab_k0  # the tabulated run is out of date

    def _hold_target(self, robot: int) -> np.ndarray:
        return self.desired(robot, math.inf)[0]

    def _switch_holds(self, t: float) -> None:
        """Segments that ended before ``t`` with no next command: on to the command's
        continuation point when it has one, else run out to rest, then hold.

        A segment ending in motion (the next command is late) continues as a constant
        deceleration to rest (``run_out_decel``), as the robot's trajectory controller
        would stop, instead of a position hold that stops the arm within a step.
        """
        for i in range(self._n_robots):
            t_end = self._t_end[i]
            if not -math.inf < t_end < t - _TIME_EPS:
                continue
            then = self._then[i]
            while then and then[0][2] <= t_end + _TIME_EPS:
                then.pop(0)
            if then:
                q1, v1, t1 = then.pop(0)
                rest = then
                self.set_target(i, q1, v1, t1, t_end)
                self._then[i] = rest
                continue
            out = np.empty((2, N_ARM))
            self._desired_into(i, t_end, out)
            q1, v1 = out[0], out[1]
            T = float(np.max(np.abs(v1) / self._run_out_decel))
            if T <= self.config.min_horizon:
                self._set_hold(i, q1)
            else:
                self.set_target(i, q1 + 0.5 * T * v1, np.zeros(N_ARM), t_end + T, t_end)
        self._update_next_switch()

    def _update_next_switch(self) -> None:
        ends = [t for t in self._t_end if t > -math.inf]
        self._next_switch = min(ends) if ends else math.inf

    # ------------------------------------------------------------------ per step
    def advance(self, k: int, n: int) -> None:
        """Run ``n`` physics steps (``mj_step1``, control, ``mj_step2``) from step ``k``.

        Step ``j`` is at sim time ``(k + j) * timestep``. Each step writes the same
        ``ctrl`` as :meth:`before_step` and records ``qvel`` as :meth:`after_step`;
        the time-dependent part of the law is evaluated for a run of steps at once
        and kept until the segments change, so one call per step costs little more.
        """
        m, d = self.model, self.data
        step1, step2, mul_m = mujoco.mj_step1, mujoco.mj_step2, mujoco.mj_mulM
        add, multiply = np.add, np.multiply
        mqdd, mqdd_ctrl, inv_kp, bias, ctrl = (self._mqdd, self._mqdd_ctrl, self._inv_kp_ctrl,
                                               self._bias, self._ctrl)
        qvel, rows, n_rows = self._qvel, self._block_rows, len(self._block_rows)
        xm, src, dst = self._xmat_flat, self._servo_src, self._servo_dst
        atan2, asin = math.atan2, math.asin
        while n > 0:
            if not self._tab_k0 <= k < self._tab_end:
                self._tabulate(k)
            j = k - self._tab_k0
            run = min(n, self._tab_end - k)
            nb = self._n_block
            for lin, qdd in zip(self._tab_lin[j:j + run], self._tab_acc[j:j + run], strict=True):
                step1(m, d)
                mul_m(m, d, mqdd, qdd)
                add(mqdd, bias, out=mqdd)
                multiply(mqdd_ctrl, inv_kp, out=mqdd_ctrl)
                add(mqdd_ctrl, lin, out=ctrl)
                # as mallet_servo_targets: R7[2, :] of each robot in one gather
                v = xm[src].tolist()
                for a0, a1, i in dst:
                    r1 = v[i + 1]
                    ctrl[a0] = atan2(-v[i], abs(v[i + 2]))
                    # clipped into asin's domain; NaN goes to -1 instead of raising
                    ctrl[a1] = asin(r1 if -1.0 <= r1 <= 1.0 else (1.0 if r1 > 0.0 else -1.0))
                step2(m, d)
                rows[nb][:] = qvel
                nb += 1
                if nb == n_rows:
                    self._n_block = nb
                    self._fold()
                    nb = 0
            self._n_block = nb
            k += run
            n -= run

    def _tabulate(self, k: int) -> None:
        """Tabulate (q_des + rho dq_des on ctrl, qdd_des) for a run of steps from ``k``.

        The run is ``block`` steps long, or shorter where a segment ends (switches to
        holding) inside it, so that every row is the law :meth:`before_step` would
        use. Runs start where the previous one ended or the segments changed, never
        where a caller splits its steps, so results do not depend on the split.
        """
        dt = self._dt
        if k * dt > self._next_switch + _TIME_EPS:
            self._switch_holds(k * dt)
        n = len(self._block_rows)
        last = self._next_switch + _TIME_EPS
        while n > 1 and (k + n - 1) * dt > last:
            n -= 1
        t = np.arange(k, k + n) * dt           # the same k * dt as the sim's clock
        s = np.subtract.outer(t, self._t0)     # (steps, robots)
        pw = np.power(s[:, :, None], _POWERS).reshape(n, -1)
        tab = pw @ self._coef_all
        self._tab_lin = list(tab[:, :self._n_lin])
        self._tab_acc = list(tab[:, self._n_lin:])
        self._tab_k0 = k
        self._tab_end = k + n

    def before_step(self, t: float) -> None:
        """Write the arm actuator inputs and the striker servo targets to ``ctrl``.

        The control law of one step, written out (the reference of :meth:`advance`).
        Call after ``mj_step1`` (kinematics, mass matrix and bias forces of the
        state at time ``t`` [s]) and before ``mj_step2``.
        """
        if t > self._next_switch + _TIME_EPS:
            self._switch_holds(t)
        nv = self.model.nv
        q_des = np.zeros(nv)
        dq_des = np.zeros(nv)
        qdd_des = np.zeros(nv)
        for i, sl in enumerate(self._arm):
            s = t - self._t0[i]
            c = self._coef[i]
            q_des[sl] = c[0] + s * (c[1] + s * (c[2] + s * c[3]))
            dq_des[sl] = c[1] + s * (2.0 * c[2] + s * 3.0 * c[3])
            qdd_des[sl] = 2.0 * c[2] + 6.0 * s * c[3]
        tau_ff = np.zeros(nv)
        mujoco.mj_mulM(self.model, self.data, tau_ff, qdd_des)
        tau_ff += self._bias
        off = self._ctrl_off
        self._ctrl[:] = (q_des + self._rho * dq_des + self._inv_kp * tau_ff)[off:]
        self.mallet_servo_targets()

    def mallet_servo_targets(self) -> None:
        """Set the striker servos so the mallet z axis is world -z (needs current xmat).

        With v = R7^T (-e_z) (world down in link 7's frame), the universal joint
        (y axis, then x axis) reaches it with alpha = atan2(v_x, v_z),
        beta = -asin(v_y). The striker only points down when v_z > 0 (every
        playing pose); for v_z <= 0 the rod points up, no angle within the joint
        range can level the mallet, and |v_z| keeps the target continuous and
        inside (-pi/2, pi/2) instead of wrapping by 2 pi.
        """
        xmat = self._xmat
        ctrl = self._ctrl
        for body, act in zip(self._wrist, self._servo, strict=True):
            # v = R7^T (-e_z) is minus the third row of link 7's rotation matrix
            vx = -xmat[body, 6]
            vy = -xmat[body, 7]
            vz = -xmat[body, 8]
            ctrl[act] = math.atan2(vx, abs(vz))
            ctrl[act + 1] = -math.asin(max(-1.0, min(1.0, vy)))

    def after_step(self) -> None:
        """Record the new ``qvel`` for the velocity filter (call after ``mj_step2``)."""
        self._block_rows[self._n_block][:] = self._qvel
        self._n_block += 1
        if self._n_block == len(self._block_rows):
            self._fold()

    def _fold(self) -> None:
        n = self._n_block
        if n:
            self._dq_filt *= self._fold_keep[n]
            self._dq_filt += self._fold_w[n] @ self._block[:n]
            self._n_block = 0

    # ------------------------------------------------------------------ readout
    def dq_filtered(self) -> np.ndarray:
        """(nv,) [rad/s] low-pass filtered joint velocities (copy)."""
        self._fold()
        return self._dq_filt.copy()

    def arm_torque(self, robot: int) -> np.ndarray:
        """(7,) [N m] torque applied to robot ``robot``'s arm in the last step (copy)."""
        r = self.index.robots[robot]
        return self._force[r.arm_ctrl:r.arm_ctrl + N_ARM].copy()

    def arm_slice(self, robot: int) -> slice:
        """dof slice of robot number ``robot``'s arm."""
        return self._arm[robot]
