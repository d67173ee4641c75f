"""A rule-based goalkeeper for either robot, and the differential IK both built-in opponents use.

:class:`GoalieOpponent` plays from its own base frame: waits at home (0.65, 0);
smashes a slow puck in reach at ``smash_speed`` toward the far goal centre (wind up
behind the puck on the goal line, then drive through it); defends by sliding along a
line just in front of its goal into the puck's predicted path; nudges a puck that
stays slow and out of reach. It sees the true puck state and re-targets every tick,
which makes it a far stronger keeper than the challenge's baseline agent
(:mod:`sim_bridge.baseline_opponent`, the match's default opponent): no shot from our
half gets past it (bench/goalie.py). ``airli puck collect`` uses it as the defender of
its strike episodes; ``airli play --opponent goalie`` plays against it.

The mallet path is a rate- and acceleration-limited point follower; joints come from
:class:`MalletIk` (Jacobian pseudo-inverse, posture in the null space, height
feedback), clipped inside the joint limits. Time comes from the caller.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from airli_ros.core.geometry import RobotParams, TableGeometry
from airli_ros.core.kinematics import IiwaKinematics
from airli_ros.core.params import load_section, param

__all__ = ["GoalieConfig", "GoalieOpponent", "MalletIk", "load_goalie_config"]


@dataclass(frozen=True)
class GoalieConfig:
    """Parameters of the goalkeeper (own base frame, SI units)."""

    home_xy: tuple[float, ...] = param((0.65, 0.0), unit="m", length=2, lo=-2, hi=3)
    smash_speed: float = param(1.2, unit="m/s", lo=0.1, hi=4.0)
    max_ee_speed: float = param(1.6, unit="m/s", lo=0.1, hi=4.0)
    max_ee_acc: float = param(12.0, unit="m/s^2", lo=0.5, hi=100.0)
    position_gain: float = param(12.0, unit="1/s", lo=0.1, hi=100.0)
    slow_puck_speed: float = param(0.5, unit="m/s", lo=0.0, hi=5.0)
    reach_x: tuple[float, ...] = param((0.70, 1.30), unit="m", length=2, lo=0.0, hi=3.0)
    reach_y_abs: float = param(0.40, unit="m", lo=0.0, hi=1.0)
    windup: float = param(0.12, unit="m", lo=0.0, hi=0.5)
    follow_through: float = param(0.10, unit="m", lo=0.0, hi=0.5)
    defend_x: float = param(0.72, unit="m", lo=0.0, hi=3.0)
    defend_vx: float = param(-0.2, unit="m/s", lo=-5.0, hi=0.0)
    stuck_time: float = param(3.0, unit="s", lo=0.1, hi=60.0)
    nudge_speed: float = param(0.5, unit="m/s", lo=0.0, hi=3.0)
    ee_x_margin: float = param(0.02, unit="m", lo=0.0, hi=0.2)
    ee_y_margin: float = param(0.02, unit="m", lo=0.0, hi=0.2)
    joint_margin: float = param(0.03, lo=0.0, hi=0.5)
    joint_speed_fraction: float = param(0.75, lo=0.05, hi=0.95)
    posture_gain: float = param(2.0, unit="1/s", lo=0.0, hi=50.0)
    height_gain: float = param(20.0, unit="1/s", lo=0.0, hi=200.0)


def load_goalie_config(path: str | Path = "opponent_goalie") -> GoalieConfig:
    """Load :class:`GoalieConfig` from params/opponent_goalie.yaml."""
    return load_section(GoalieConfig, path)


class MalletIk:
    """Joint commands that keep the arm's universal joint on a planned mallet path.

    One step moves the commanded joints toward the mallet point ``p`` (velocity ``v``)
    of the next tick: Jacobian pseudo-inverse of the mallet velocity plus position and
    height feedback, a pull toward the home posture in the null space, joint speeds
    scaled into ``joint_speed_fraction`` of their limits and positions clipped inside
    the 0.95 limits less ``joint_margin``.

    Args:
        kinematics: the arm model (shared MJCF).
        position_gain: [1/s] mallet position feedback (half of it is used here).
        posture_gain: [1/s] null-space pull toward the home posture.
        height_gain: [1/s] feedback holding the universal joint's height.
        joint_margin: [-] extra fraction kept inside the 0.95 joint position limits.
        joint_speed_fraction: [-] fraction of the joint velocity limits commanded at most.
    """

    def __init__(self, kinematics: IiwaKinematics, position_gain: float, posture_gain: float,
                 height_gain: float, joint_margin: float, joint_speed_fraction: float) -> None:
        self.kin = kinematics
        robot = kinematics.robot
        self._z = robot.ee_z_base
        self._q_home = robot.q_home_array
        self._gains = (position_gain, posture_gain, height_gain)
        self._q_lim = robot.q_max * (robot.limit_fraction - joint_margin)
        self._dq_lim = robot.dq_max * joint_speed_fraction

    @classmethod
    def of(cls, kinematics: IiwaKinematics, config: object) -> MalletIk:
        """The IK with the gains of an opponent's ``config`` (fields named as the arguments)."""
        c = config
        return cls(kinematics, c.position_gain, c.posture_gain, c.height_gain,  # type: ignore[attr-defined]
                   c.joint_margin, c.joint_speed_fraction)  # type: ignore[attr-defined]

    def step(self, q_cmd: np.ndarray, p: np.ndarray, v: np.ndarray,
             dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(q, dq) one tick ``dt`` after ``q_cmd``, toward mallet point ``p`` moving at ``v``."""
        kp, kn, kz = self._gains
        ee = self.kin.ee_position(q_cmd)
        J = self.kin.ee_jacobian(q_cmd)
        v3 = np.array([*(v + kp * (p - ee[:2]) * 0.5), kz * (self._z - ee[2])])
        J_pinv = np.linalg.pinv(J, rcond=1e-4)
        N = np.eye(7) - J_pinv @ J
        dq = J_pinv @ v3 + N @ (kn * (self._q_home - q_cmd))
        scale = np.max(np.abs(dq) / self._dq_lim)
        if scale > 1.0:
            dq /= scale
        q_next = np.clip(q_cmd + dq * dt, -self._q_lim, self._q_lim)
        return q_next, (q_next - q_cmd) / dt


class GoalieOpponent:
    """The rule-based goalkeeper for either robot, in that robot's own base frame.

    Args:
        config: behaviour parameters.
        kinematics: the arm model (shared MJCF).
        table: table geometry.
        dt: [s] command period.
    """

    def __init__(
        self,
        config: GoalieConfig,
        kinematics: IiwaKinematics,
        table: TableGeometry,
        dt: float = 0.02,
    ) -> None:
        self.cfg = config
        self.kin = kinematics
        self.robot: RobotParams = kinematics.robot
        self.table = table
        self.dt = dt
        xc = table.base_offset_x
        self._x_centre = xc
        self._goal = np.array([xc + table.x_rim, 0.0])
        r = table.mallet_radius + table.puck_radius
        self._contact = r
        self._x_min = self.robot.ee_x_min_base + config.ee_x_margin
        self._y_max = self.robot.ee_y_abs_max_base - config.ee_y_margin
        self._ik = MalletIk.of(kinematics, config)
        self.reset(self.robot.q_home_array, 0.0)

    def reset(self, q: np.ndarray, t: float) -> None:
        """Start from joint positions ``q`` at rest at time ``t``."""
        self._q_cmd = np.asarray(q, dtype=float).copy()
        self._p = self.kin.ee_position(self._q_cmd)[:2].copy()
        self._v = np.zeros(2)
        self.state = "home"
        self._smash_dir = np.array([1.0, 0.0])
        self._smash_target = self._p.copy()
        self._slow_since: float | None = None
        self._t = t

    def _clip_xy(self, p: np.ndarray) -> np.ndarray:
        x = float(np.clip(p[0], self._x_min, self._x_centre - self.table.mallet_radius))
        y = float(np.clip(p[1], -self._y_max, self._y_max))
        return np.array([x, y])

    def _predict_y_at(self, pos: np.ndarray, vel: np.ndarray, x_line: float) -> float:
        """Puck y where it crosses ``x_line``, reflected off the side rims."""
        if vel[0] >= -1e-6:
            return float(pos[1])
        t = (x_line - pos[0]) / vel[0]
        y = pos[1] + vel[1] * t
        w = self.table.y_rim - self.table.puck_radius
        period = 4 * w
        y = (y + w) % period
        y = y if y <= 2 * w else period - y
        return float(y - w)

    def _choose(self, t: float, puck: np.ndarray, puck_v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Target mallet position and feed-forward velocity for this tick."""
        c = self.cfg
        speed = float(np.hypot(*puck_v))
        in_reach = (c.reach_x[0] <= puck[0] <= c.reach_x[1]) and abs(puck[1]) <= c.reach_y_abs
        home = np.array(c.home_xy, dtype=float)
        if self.state == "smash":
            done = float(np.dot(self._p - self._smash_target, self._smash_dir)) > -0.01
            if done or speed > 2.0 * c.smash_speed:
                self.state = "home"
            else:
                return self._smash_target, self._smash_dir * c.smash_speed
        if self.state == "windup":
            d = self._goal - puck
            d /= max(np.linalg.norm(d), 1e-9)
            start = puck - d * (self._contact + c.windup)
            if not in_reach or speed > c.slow_puck_speed:
                self.state = "home"
            elif np.linalg.norm(self._p - start) < 0.015 and np.linalg.norm(self._v) < 0.2:
                self.state = "smash"
                self._smash_dir = d
                self._smash_target = puck + d * c.follow_through
                return self._smash_target, d * c.smash_speed
            else:
                return start, np.zeros(2)
        if puck_v[0] < c.defend_vx and puck[0] < self._x_centre + 0.3:
            self.state = "defend"
            y = self._predict_y_at(puck, puck_v, c.defend_x)
            return np.array([c.defend_x, y]), np.zeros(2)
        if in_reach and speed < c.slow_puck_speed and puck[0] < self._x_centre:
            # do not wind up through the puck: go around behind it first
            self.state = "windup"
            return self._p.copy(), np.zeros(2)
        # a slow puck on our side but out of reach: nudge it after a while
        slow_on_our_side = speed < c.slow_puck_speed and puck[0] < self._x_centre
        if slow_on_our_side:
            if self._slow_since is None:
                self._slow_since = t
            if t - self._slow_since > c.stuck_time:
                self.state = "nudge"
                d = np.array([self._x_centre, 0.0]) - puck
                d /= max(np.linalg.norm(d), 1e-9)
                return puck + d * 0.05, d * c.nudge_speed
        else:
            self._slow_since = None
        self.state = "home"
        return home, np.zeros(2)

    def step(
        self, t: float, puck_pos: np.ndarray, puck_vel: np.ndarray, q: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Joint command (q, dq) for time ``t + dt``.

        Args:
            t: [s] current time.
            puck_pos: (2,) [m] puck position in this robot's base frame.
            puck_vel: (2,) [m/s] puck velocity in this robot's base frame.
            q: (7,) [rad] measured joint positions (used to re-anchor after big drift).

        Returns:
            (q_cmd, dq_cmd) within the joint limits.
        """
        c = self.cfg
        puck = np.asarray(puck_pos, dtype=float)
        pv = np.asarray(puck_vel, dtype=float)
        if not (np.all(np.isfinite(puck)) and np.all(np.isfinite(pv))):
            puck = np.array(c.home_xy, dtype=float) + np.array([2.0, 0.0])
            pv = np.zeros(2)
        q_meas = np.asarray(q, dtype=float)
        if np.all(np.isfinite(q_meas)) and np.max(np.abs(q_meas - self._q_cmd)) > 0.2:
            self.reset(q_meas, t)
        target, v_ff = self._choose(t, puck, pv)
        target = self._clip_xy(target)
        # rate- and acceleration-limited point follower
        v_des = v_ff + c.position_gain * (target - self._p)
        n = np.linalg.norm(v_des)
        vmax = max(c.max_ee_speed, float(np.linalg.norm(v_ff)))
        if n > vmax:
            v_des *= vmax / n
        dv = v_des - self._v
        a = np.linalg.norm(dv) / self.dt
        if a > c.max_ee_acc:
            dv *= c.max_ee_acc / a
        self._v = self._v + dv
        p_next = self._clip_xy(self._p + self._v * self.dt)
        self._v = (p_next - self._p) / self.dt
        self._p = p_next
        q_next, dq = self._ik.step(self._q_cmd, self._p, self._v, self.dt)
        self._q_cmd = q_next
        self._t = t
        return q_next.copy(), dq.copy()
