"""The challenge's baseline agent as the far robot's built-in opponent (the match default).

The behaviour of the Robot Air Hockey Challenge's baseline agent (its tactics,
thresholds and timing), written here, in the playing robot's own base frame (x from
its base toward the table centre at x = 1.51; its goal line at x = 0.536):

* **Perception.** It sees the puck position only, with ``observation_std`` of noise,
  and tracks it with a constant-velocity Kalman filter (filterpy). The puck counts as
  static, approaching, or moving across after more than ``count_threshold`` ticks of
  the same reading (80 ms).
* **Tactics** READY, SMASH, DEFEND, PREPARE. A tactic may change only once
  ``switch_min_steps`` ticks (0.3 s) have passed since the last change, or once it has
  finished; SMASH, DEFEND and PREPARE hand back to READY after more than ``end_steps``
  ticks of their condition failing, or when finished, at the end of a plan chunk.
  - READY: home at ``default_linear_vel``, taking at least ``min_return_time``.
  - SMASH a static puck in ``hit_range``: strike it toward ``goal_xy`` at
    ``max_hit_velocity``, arriving ``max_prediction_time`` after the decision.
  - DEFEND an approaching puck whose predicted position (at most
    ``max_prediction_time`` ahead, stopped at the line x = ``defend_range[0]``) lies in
    ``defend_range`` with |y| <= ``defend_width``, at least ``plan_steps`` ticks away:
    meet it there from the side (the mallet one mallet radius nearer the centre line,
    moving outward at ``defend_velocity``).
  - PREPARE a static puck stuck near its goal (x < ``hit_range[0]``) or a side rim:
    push it out at ``prepare_velocity``.
* **Motion.** A plan is a cubic (Hermite) mallet segment from the commanded state to the
  tactic's target state at its time. One whose peak speed or acceleration exceeds
  ``max_ee_speed`` / ``max_ee_acc`` gets more time (a smash also 10 % less speed), up to
  ten tries, as the baseline does when its trajectory optimiser fails. A tactic replans
  every ``plan_steps`` ticks (100 ms). Joints come from
  :class:`sim_bridge.opponent.MalletIk`, which stands in for the baseline's joint
  trajectory optimiser.

:class:`sim_bridge.opponent.GoalieOpponent` is the stronger keeper (true puck state,
re-targeted every tick).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from airli_ros.core.geometry import TableGeometry
from airli_ros.core.kinematics import IiwaKinematics
from airli_ros.core.params import load_section, param
from sim_bridge.opponent import MalletIk

__all__ = ["BaselineOpponentConfig", "BaselineOpponent", "load_opponent_config", "TACTICS"]

TACTICS = ("ready", "smash", "defend", "prepare")


@dataclass(frozen=True)
class BaselineOpponentConfig:
    """The baseline agent's parameters (own base frame, SI units; params/opponent.yaml)."""

    home_xy: tuple[float, ...] = param((0.65, 0.0), unit="m", length=2, lo=-2, hi=3)
    goal_xy: tuple[float, ...] = param((2.49, 0.0), unit="m", length=2, lo=0, hi=4,
                                       doc="where a smash aims: the far goal's centre")
    hit_range: tuple[float, ...] = param((0.8, 1.3), unit="m", length=2, lo=0.0, hi=3.0)
    defend_range: tuple[float, ...] = param((0.8, 1.0), unit="m", length=2, lo=0.0, hi=3.0)
    defend_width: float = param(0.45, unit="m", lo=0.0, hi=1.0)
    max_hit_velocity: float = param(1.2, unit="m/s", lo=0.1, hi=4.0)
    defend_velocity: float = param(0.05, unit="m/s", lo=0.0, hi=2.0)
    prepare_velocity: float = param(0.2, unit="m/s", lo=0.0, hi=2.0)
    default_linear_vel: float = param(0.6, unit="m/s", lo=0.05, hi=4.0)
    min_return_time: float = param(1.0, unit="s", lo=0.0, hi=10.0)
    max_prediction_time: float = param(1.0, unit="s", lo=0.1, hi=10.0)
    plan_steps: int = param(5, lo=1, hi=100)
    switch_min_steps: int = param(15, lo=0, hi=1000)
    end_steps: int = param(4, lo=0, hi=1000)
    count_threshold: int = param(3, lo=0, hi=100)
    static_speed: float = param(0.15, unit="m/s", lo=0.0, hi=5.0)
    transversal_cos: float = param(0.15, lo=0.0, hi=1.0)
    observation_std: float = param(0.0005, unit="m", lo=0.0, hi=0.1)
    tracker_accel_std: float = param(2.0, unit="m/s^2", lo=1e-3, hi=1000.0)
    tracker_reset_jump: float = param(0.1, unit="m", lo=0.001, hi=3.0)
    max_ee_speed: float = param(1.6, unit="m/s", lo=0.1, hi=5.0)
    max_ee_acc: float = param(12.0, unit="m/s^2", lo=0.5, hi=100.0)
    ee_x_margin: float = param(0.02, unit="m", lo=0.0, hi=0.2)
    ee_y_margin: float = param(0.02, unit="m", lo=0.0, hi=0.2)
    position_gain: float = param(12.0, unit="1/s", lo=0.1, hi=100.0)
    posture_gain: float = param(2.0, unit="1/s", lo=0.0, hi=50.0)
    height_gain: float = param(20.0, unit="1/s", lo=0.0, hi=200.0)
    joint_margin: float = param(0.03, lo=0.0, hi=0.5)
    joint_speed_fraction: float = param(0.75, lo=0.05, hi=0.95)
    seed: int = param(0, lo=0, hi=2**31 - 1, doc="seed of the observation noise")


def load_opponent_config(path: str | Path = "opponent") -> BaselineOpponentConfig:
    """Load :class:`BaselineOpponentConfig` from params/opponent.yaml."""
    return load_section(BaselineOpponentConfig, path)


class _Segment:
    """Cubic mallet path from (p0, v0) at ``t0`` to (p1, v1) at ``t0 + T``.

    Past its end the mallet runs on from (p1, v1), braking at ``brake``.
    """

    def __init__(self, t0: float, p0: np.ndarray, v0: np.ndarray, p1: np.ndarray,
                 v1: np.ndarray, T: float, brake: float) -> None:
        T = max(T, 1e-3)
        d = p1 - p0
        self.t0, self.T, self.p1, self.v1, self.brake = t0, T, p1, v1, brake
        self._c = (p0, v0, (3 * d - (2 * v0 + v1) * T) / T**2, (-2 * d + (v0 + v1) * T) / T**3)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        c0, c1, c2, c3 = self._c
        s = t - self.t0
        if s <= self.T:
            s = max(s, 0.0)
            return c0 + s * (c1 + s * (c2 + s * c3)), c1 + s * (2 * c2 + 3 * s * c3)
        speed = float(np.linalg.norm(self.v1))
        if speed < 1e-9:
            return self.p1.copy(), np.zeros(2)
        tau = min(s - self.T, speed / self.brake)
        return (self.p1 + self.v1 * (tau - self.brake * tau**2 / (2 * speed)),
                self.v1 * (1.0 - self.brake * tau / speed))

    def peaks(self) -> tuple[float, float]:
        """Largest speed (sampled) and acceleration (at an end: it is linear in time)."""
        _, c1, c2, c3 = self._c
        s = np.linspace(0.0, self.T, 21)[:, None]
        v = c1 + s * (2 * c2 + 3 * s * c3)
        a0, a1 = 2 * c2, 2 * c2 + 6 * c3 * self.T
        return float(np.max(np.linalg.norm(v, axis=1))), float(max(np.linalg.norm(a0),
                                                                   np.linalg.norm(a1)))


class BaselineOpponent:
    """The challenge's baseline agent for either robot, in that robot's own base frame.

    Args:
        config: the agent's parameters.
        kinematics: the arm model (shared MJCF).
        table: table geometry.
        dt: [s] command period.
        only: the one tactic READY may start (``"smash"``, ``"defend"`` or ``"prepare"``),
            as the baseline plays the challenge's single-skill tasks; None: all three.
    """

    def __init__(self, config: BaselineOpponentConfig, kinematics: IiwaKinematics,
                 table: TableGeometry, dt: float = 0.02, only: str | None = None) -> None:
        if only is not None and only not in TACTICS[1:]:
            raise ValueError(f"only must be one of {TACTICS[1:]} or None, not {only!r}")
        c = config
        self.cfg, self.kin, self.table, self.dt = c, kinematics, table, dt
        self._allowed = TACTICS[1:] if only is None else (only,)
        robot = kinematics.robot
        self._ik = MalletIk.of(kinematics, c)
        self._x_lim = (robot.ee_x_min_base + c.ee_x_margin, table.base_offset_x - table.mallet_radius)
        self._y_max = robot.ee_y_abs_max_base - c.ee_y_margin
        self._y_hit = table.width / 2 - table.puck_radius - 2 * table.mallet_radius
        self._wall = table.y_rim - table.puck_radius
        self._rng = np.random.default_rng(c.seed)
        kf = KalmanFilter(dim_x=4, dim_z=2)  # state (x, vx, y, vy)
        kf.F = np.kron(np.eye(2), np.array([[1.0, dt], [0.0, 1.0]]))
        kf.H = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
        kf.R = np.eye(2) * max(c.observation_std, 1e-4) ** 2
        kf.Q = Q_discrete_white_noise(dim=2, dt=dt, var=c.tracker_accel_std**2, block_size=2)
        self._kf = kf
        self.reset(robot.q_home_array, 0.0)

    def reset(self, q: np.ndarray, t: float) -> None:
        """Start from joint positions ``q`` at rest at time ``t``; forget the puck."""
        self._q_cmd = np.asarray(q, dtype=float).copy()
        self._p = self.kin.ee_position(self._q_cmd)[:2].copy()
        self._v = np.zeros(2)
        self._tracking = False
        self._counts = {"static": 0, "approaching": 0, "transversal": 0}
        self.state = "ready"
        self._switch = self.cfg.switch_min_steps  # the gate opens on the next tick
        self._new = True
        self._finished = True
        self._end = 0
        self._seg: _Segment | None = None
        self._since_plan = 0
        self._time_left = self.cfg.max_prediction_time

    # ----------------------------------------------------------------- perception
    @property
    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """The tracked puck position and velocity (own base frame)."""
        x = self._kf.x[:, 0]
        return np.array([x[0], x[2]]), np.array([x[1], x[3]])

    def _observe(self, puck_xy: np.ndarray) -> None:
        c, kf = self.cfg, self._kf
        if not np.all(np.isfinite(puck_xy)):
            if self._tracking:
                kf.predict()
            return
        z = puck_xy + self._rng.normal(0.0, c.observation_std, 2)
        if self._tracking:
            kf.predict()
        if not self._tracking or np.linalg.norm(z - self.estimate[0]) > c.tracker_reset_jump:
            kf.x = np.array([[z[0]], [0.0], [z[1]], [0.0]])
            kf.P = np.diag([c.observation_std**2 + 1e-8, 1.0, c.observation_std**2 + 1e-8, 1.0])
            self._tracking = True
        else:
            kf.update(z)
        p, v = self.estimate
        speed = float(np.linalg.norm(v))
        n = self._counts
        if speed < c.static_speed:
            n["static"] += 1
            n["approaching"] = n["transversal"] = 0
            return
        n["static"] = 0
        if abs(v[0]) / speed < c.transversal_cos:
            n["transversal"] += 1
            n["approaching"] = 0
        elif v[0] < 0.0 and p[0] > c.defend_range[0]:
            n["approaching"] += 1

    def _is(self, reading: str) -> bool:
        return self._counts[reading] > self.cfg.count_threshold

    def predict(self, horizon: float, stop_x: float | None = None
                ) -> tuple[np.ndarray, np.ndarray, float]:
        """The tracked puck ``horizon`` [s] ahead, or where it crosses x = ``stop_x`` first.

        Straight lines, mirrored at the side rims. Returns (position, velocity, time).
        """
        p, v = self.estimate
        t = max(horizon, 0.0)
        if stop_x is not None and v[0] < 0.0 and p[0] > stop_x:
            t = min(t, (stop_x - p[0]) / v[0])
        w = self._wall
        y = (p[1] + v[1] * t + w) % (4 * w)
        sign = 1.0
        if y > 2 * w:
            y, sign = 4 * w - y, -1.0
        return np.array([p[0] + v[0] * t, y - w]), np.array([v[0], sign * v[1]]), t

    # ------------------------------------------------------------------- tactics
    def _prediction(self, horizon: float) -> tuple[np.ndarray, np.ndarray, float]:
        """The puck ``horizon`` ahead, stopped at the defence line while it is before it."""
        c = self.cfg
        stop = c.defend_range[0] if self.estimate[0][0] >= c.defend_range[0] else None
        return self.predict(horizon, stop)

    def _can_smash(self, puck: np.ndarray) -> bool:
        lo, hi = self.cfg.hit_range
        return self._is("static") and lo < puck[0] < hi and abs(puck[1]) < self._y_hit

    def _is_stuck(self, puck: np.ndarray) -> bool:
        lo, hi = self.cfg.hit_range
        return self._is("static") and (puck[0] < lo or (puck[0] < hi and abs(puck[1]) > self._y_hit))

    def _should_defend(self, puck: np.ndarray, t_hit: float) -> bool:
        c = self.cfg
        return (self._is("approaching") and c.defend_range[0] <= puck[0] <= c.defend_range[1]
                and abs(puck[1]) <= c.defend_width and t_hit >= c.plan_steps * self.dt)

    def _set(self, tactic: str) -> None:
        if tactic == self.state:
            return
        self.state, self._switch, self._new, self._end = tactic, 0, True, 0
        self._finished = False
        self._time_left = self.cfg.max_prediction_time
        if tactic == "ready":
            far = float(np.linalg.norm(np.asarray(self.cfg.home_xy) - self._p))
            self._time_left = max(far / self.cfg.default_linear_vel, self.cfg.min_return_time)

    def _update_tactic(self) -> None:
        c = self.cfg
        if not (self._switch > c.switch_min_steps or self._finished):
            self._switch += 1
            return
        if self.state == "ready":
            puck, _, t_hit = self._prediction(c.max_prediction_time)
            ok = self._allowed
            if "smash" in ok and self._can_smash(puck):
                self._set("smash")
            elif "defend" in ok and self._should_defend(puck, t_hit):
                self._set("defend")
            elif "prepare" in ok and self._is_stuck(puck):
                self._set("prepare")
            return
        puck, _, t_hit = self._prediction(self._time_left)
        chunk_done = self._seg is None or self._since_plan >= c.plan_steps
        if self.state == "defend":
            failing = not self._should_defend(puck, t_hit)
        elif self.state == "smash":
            failing = not self._can_smash(puck) or self._finished
        else:
            failing = not self._is_stuck(puck)
        self._end = self._end + 1 if failing else 0
        over = self._end > c.end_steps or (self._finished and self.state != "smash")
        if over and chunk_done:
            self._set("ready")

    def _target(self, t: float) -> tuple[np.ndarray, np.ndarray, float]:
        """The tactic's mallet target (position, velocity) and its time from now."""
        c, r = self.cfg, self.table.mallet_radius
        if self.state == "ready":
            return np.asarray(c.home_xy, dtype=float), np.zeros(2), self._time_left
        puck, _, t_hit = self._prediction(self._time_left)
        if self.state == "smash":
            d = np.asarray(c.goal_xy) - puck
            d /= max(float(np.linalg.norm(d)), 1e-9)
            return puck - d * r, d * c.max_hit_velocity, self._time_left
        side = 1.0 if puck[1] + 1e-6 >= 0.0 else -1.0
        if self.state == "defend":
            d = np.array([0.0, side])
            return puck - d * r, d * c.defend_velocity, t_hit
        if puck[0] < c.hit_range[0]:
            d = np.array([-1.0, 0.2 * side])
        elif abs(puck[0]) > np.mean(c.hit_range):
            d = np.array([-0.5, side])
        else:
            d = np.array([0.0, side])
        d /= np.linalg.norm(d)
        if self._new:
            far = float(np.linalg.norm(self._p - puck))
            self._time_left = max(far / c.default_linear_vel, 1.0)
        return puck - d * (r + self.table.puck_radius), d * c.prepare_velocity, self._time_left

    def _plan(self, t: float) -> None:
        """A new segment for the next ``plan_steps`` ticks (as the baseline's ``apply``)."""
        c = self.cfg
        p1, v1, T = self._target(t)
        self._new = False
        if T < 2 * self.dt:  # nothing left to plan
            self._finished = True
            return
        p1 = self._clip(p1)
        for _ in range(10):
            seg = _Segment(t, self._p, self._v, p1, v1, T, c.max_ee_acc)
            speed, acc = seg.peaks()
            if speed <= c.max_ee_speed and acc <= c.max_ee_acc:
                break
            if self.state == "smash":
                T += 2 * self.dt
                v1 = v1 * 0.9
            else:
                T += c.plan_steps * self.dt
        self._seg, self._since_plan = seg, 0
        if T < 2 * c.plan_steps * self.dt:
            self._finished = True
        self._time_left = max(T - c.plan_steps * self.dt, 0.0)

    def _clip(self, p: np.ndarray) -> np.ndarray:
        return np.array([np.clip(p[0], *self._x_lim), np.clip(p[1], -self._y_max, self._y_max)])

    # ---------------------------------------------------------------------- step
    def step(self, t: float, puck_pos: np.ndarray, puck_vel: np.ndarray | None,
             q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Joint command (q, dq) for time ``t + dt``.

        Args:
            t: [s] current time.
            puck_pos: (2,) [m] puck position in this robot's base frame (a non-finite one
                counts as not seen).
            puck_vel: unused: the baseline estimates the velocity itself.
            q: (7,) [rad] measured joint positions (used to re-anchor after big drift).

        Returns:
            (q_cmd, dq_cmd) within the joint limits.
        """
        q_meas = np.asarray(q, dtype=float)
        if np.all(np.isfinite(q_meas)) and np.max(np.abs(q_meas - self._q_cmd)) > 0.2:
            self.reset(q_meas, t)
        self._observe(np.asarray(puck_pos, dtype=float)[:2])
        if self._tracking:
            self._update_tactic()
            if self._new or self._seg is None or self._since_plan >= self.cfg.plan_steps:
                self._plan(t)
        if self._seg is not None:
            p, v = self._seg.at(t + self.dt)
            p_next = self._clip(p)
            self._v = v if np.allclose(p, p_next) else (p_next - self._p) / self.dt
            self._p = p_next
        self._since_plan += 1
        q_next, dq = self._ik.step(self._q_cmd, self._p, self._v, self.dt)
        self._q_cmd = q_next
        return q_next.copy(), dq.copy()
