"""Collect puck trajectories in the MuJoCo sim and fit the puck model from them.

``airli puck collect --out DIR --seed S --n-episodes N`` runs the in-process sim and
records, per episode, the puck's ground truth at 1 kHz (base frame), per-sample contact
labels from the simulator's contact list (free, rim, our mallet, other), our mallet's
state, and the 120 Hz noisy mocap a tracker would give (params/puck_collect.yaml).
Episodes are free slides, rim shots at sampled speeds and angles, and strikes by our
robot's mallet with the arm really moving: scripted straight runs through a resting
puck at sampled speeds, directions and offsets (differential IK, so the speed reached
is what the arm gives), and the rule-based baseline defending against an incoming puck.

``airli puck fit --data DIR --out params/puck_dynamics.yaml`` cuts the tracks into
labelled transitions, drops contacts the model cannot represent (with the far robot's
mallet, two bodies at once, runs longer than ``max_contact_duration``), fits the three
modes by least squares (:func:`airli_ros.core.puck_dynamics.fit_modes`), refits without
the contact outliers of the fit, and writes it with the command, seed, dataset size and
residuals in its header.

Both are seeded: the same commands give the same file.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from airli_ros.core.errors import ConfigError, ModelError
from airli_ros.core.params import load_section, param

if TYPE_CHECKING:
    from airli_ros.core.geometry import TableGeometry
    from airli_ros.core.puck_dynamics import ModeFit, TransitionDataset
    from sim_bridge.sim import AirHockeySim

__all__ = [
    "CONTACT_FREE",
    "CONTACT_RIM",
    "CONTACT_MALLET",
    "CONTACT_OTHER",
    "KINDS",
    "CollectConfig",
    "Episode",
    "SimCollector",
    "add_arguments",
    "collect_episodes",
    "contact_outliers",
    "fit_episodes",
    "fit_summary",
    "load_collect_config",
    "load_episodes",
    "run",
    "save_episodes",
    "transitions_from_episodes",
]

CONTACT_FREE = 0    # no contact
CONTACT_RIM = 1     # the puck touches a rim (= Mode.WALL)
CONTACT_MALLET = 2  # ... our mallet (= Mode.MALLET)
CONTACT_OTHER = 3   # ... the far robot's mallet, or two bodies at once: not in our model
KINDS = ("slide", "rim", "strike")
_DATA_FILE = "episodes.npz"
_META_FILE = "meta.json"
_SEED_SPAN = 2**31  # range of the per-episode sim seeds drawn from the episode rng
_START_TRIES = 50  # draws of a start point clear of the mallets before taking the last one
_START_CLEARANCE = 0.01  # [m] gap between a start point and a mallet at home
_COV_JITTER = 1e-12  # [m^2/s^2] added to predicted velocity covariances before inverting


@dataclass(frozen=True)
class CollectConfig:
    """How episodes are sampled and recorded (``params/puck_collect.yaml``)."""

    kind_weights: tuple[float, ...] = param((0.3, 0.3, 0.4), length=3, lo=0.0, hi=1.0,
                                            doc="proportions of slide, rim, strike episodes")
    task: str = param("defend", choices=("defend", "prepare"), doc="sim task of the scene")
    slide_duration: float = param(2.0, unit="s", lo=0.05, hi=30.0)
    slide_speed: tuple[float, ...] = param((0.1, 3.0), unit="m/s", length=2, lo=0.0, hi=10.0)
    slide_margin: float = param(0.1, unit="m", lo=0.0, hi=0.4)
    spin_abs_max: float = param(10.0, unit="rad/s", lo=0.0, hi=100.0)
    rim_duration: float = param(0.6, unit="s", lo=0.05, hi=30.0)
    rim_speed: tuple[float, ...] = param((0.3, 4.0), unit="m/s", length=2, lo=0.01, hi=10.0)
    rim_angle_max_deg: float = param(75.0, unit="deg", lo=0.0, hi=89.0)
    rim_distance: tuple[float, ...] = param((0.02, 0.3), unit="m", length=2, lo=0.001, hi=1.0)
    rim_end_fraction: float = param(0.35, lo=0.0, hi=1.0)
    strike_duration: float = param(2.0, unit="s", lo=0.1, hi=30.0)
    strike_defend_fraction: float = param(0.4, lo=0.0, hi=1.0)
    strike_puck_x_base: tuple[float, ...] = param((0.8, 1.25), unit="m", length=2, lo=0.5, hi=1.5)
    strike_puck_y_abs: float = param(0.3, unit="m", lo=0.0, hi=0.45)
    strike_puck_speed_max: float = param(0.05, unit="m/s", lo=0.0, hi=0.5)
    strike_angle_max_deg: float = param(80.0, unit="deg", lo=0.0, hi=180.0)
    strike_offset_max: float = param(0.7, lo=0.0, hi=1.0)
    strike_speed: tuple[float, ...] = param((0.3, 3.0), unit="m/s", length=2, lo=0.05, hi=6.0)
    strike_acc: tuple[float, ...] = param((5.0, 30.0), unit="m/s^2", length=2, lo=0.5, hi=200.0)
    strike_runup: tuple[float, ...] = param((0.08, 0.3), unit="m", length=2, lo=0.01, hi=0.6)
    strike_follow_through: float = param(0.15, unit="m", lo=0.0, hi=0.5)
    strike_approach_speed: float = param(0.6, unit="m/s", lo=0.05, hi=3.0)
    strike_settle: float = param(0.15, unit="s", lo=0.0, hi=2.0)
    strike_box_x_base: tuple[float, ...] = param((0.62, 1.45), unit="m", length=2, lo=0.3, hi=2.0)
    strike_box_y_abs: float = param(0.45, unit="m", lo=0.05, hi=0.5)
    ik_position_gain: float = param(10.0, unit="1/s", lo=0.0, hi=100.0)
    ik_height_gain: float = param(20.0, unit="1/s", lo=0.0, hi=200.0)
    ik_posture_gain: float = param(2.0, unit="1/s", lo=0.0, hi=50.0)
    ik_joint_speed_fraction: float = param(0.95, lo=0.05, hi=0.95)
    defend_start_x: tuple[float, ...] = param((-0.1, 0.5), unit="m", length=2, lo=-0.9, hi=0.9)
    defend_start_y_abs: float = param(0.35, unit="m", lo=0.0, hi=0.45)
    defend_target_y_abs: float = param(0.45, unit="m", lo=0.0, hi=0.48)
    defend_speed: tuple[float, ...] = param((1.0, 3.0), unit="m/s", length=2, lo=0.1, hi=10.0)
    mocap_rate_hz: float = param(120.0, unit="Hz", lo=1.0, hi=1000.0)
    mocap_sigma: float = param(0.0005, unit="m", lo=0.0, hi=0.1)
    max_contact_duration: float = param(0.03, unit="s", lo=0.001, hi=1.0)
    fit_mallet_lag: float = param(0.0, unit="s", lo=0.0, hi=0.1)
    fit_outlier_probability: float = param(0.9999, lo=0.9, hi=1.0 - 1e-12)
    fit_trim_iterations: int = param(3, lo=0, hi=20)

    def validate(self) -> None:
        if sum(self.kind_weights) <= 0.0:
            raise ConfigError("puck_collect.yaml: kind_weights must not all be zero")
        for name in ("slide_speed", "rim_speed", "rim_distance", "strike_puck_x_base",
                     "strike_speed", "strike_acc", "strike_runup", "strike_box_x_base",
                     "defend_start_x", "defend_speed"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ConfigError(f"puck_collect.yaml: {name} = [{lo}, {hi}] must be [low, high]")


def load_collect_config(path: str | Path = "puck_collect") -> CollectConfig:
    """Load :class:`CollectConfig` from params/puck_collect.yaml (or a given file)."""
    return load_section(CollectConfig, path)


@dataclass(frozen=True, eq=False)
class Episode:
    """One recorded episode (base frame, times from the episode start).

    Attributes:
        index: episode number within its collection.
        kind: one of :data:`KINDS`.
        t: (K,) [s] ground-truth sample times (1 kHz).
        state: (K, 4) puck x, y [m], vx, vy [m/s].
        spin: (K,) [rad/s] puck yaw rate.
        contact: (K,) int, ``CONTACT_*`` of each sample's state (what the simulator's
            collision detection found at that state).
        mallet: (K, 4) our mallet centre x, y [m] and velocity [m/s].
        mocap_t: (M,) [s] mocap sample stamps (on the 1 kHz grid).
        mocap_z: (M, 2) [m] noisy mocap positions.
        strike_speed: [m/s] the planned mallet speed of a scripted strike, else nan.
    """

    index: int
    kind: str
    t: np.ndarray
    state: np.ndarray
    spin: np.ndarray
    contact: np.ndarray
    mallet: np.ndarray
    mocap_t: np.ndarray
    mocap_z: np.ndarray
    strike_speed: float = math.nan

    def mocap_index(self) -> np.ndarray:
        """(M,) indices of the mocap samples into the ground-truth arrays."""
        dt = float(self.t[1] - self.t[0]) if self.t.size > 1 else 1.0
        return np.rint(self.mocap_t / dt).astype(int)


@dataclass(frozen=True, eq=False)
class StrikePlan:
    """A straight strike of our mallet through a (nearly) resting puck, base frame.

    Attributes:
        puck_base: (2,) [m] puck position at the start.
        puck_vel: (2,) [m/s] its (small) velocity, extrapolated to aim.
        direction: (2,) unit direction of the mallet's run.
        offset: lateral offset of the run from the puck centre, in contact distances
            (0 head-on, +-1 grazing).
        speed: [m/s] cruise speed of the run.
        acc: [m/s^2] acceleration (and braking) of the run.
        runup: [m] gap between the mallet at the run's start and the contact.
    """

    puck_base: np.ndarray
    puck_vel: np.ndarray
    direction: np.ndarray
    offset: float
    speed: float
    acc: float
    runup: float


class StrikePlayer:
    """Drives iiwa_1 through a :class:`StrikePlan` with differential IK (50 Hz commands).

    The mallet goes from where it is to the run's start with a minimum-jerk move, waits
    ``strike_settle``, runs along the direction (accelerate, cruise, brake after the
    follow-through), then holds. Targets are clipped to the strike box; joint speeds to
    ``ik_joint_speed_fraction`` of the limits, so the mallet speed reached is what the
    arm can give there (it is recorded, not assumed).
    """

    def __init__(self, plan: StrikePlan, config: CollectConfig, kinematics: Any,
                 table: TableGeometry, dt: float) -> None:
        self.plan = plan
        self.config = config
        self.kin = kinematics
        self.robot = kinematics.robot
        self.dt = dt
        self._contact = table.puck_radius + table.mallet_radius
        self._q_lim = self.robot.q_max * self.robot.limit_fraction
        self._dq_lim = self.robot.dq_max * config.ik_joint_speed_fraction
        self._q_cmd = self.robot.q_home_array.copy()
        self._t0 = 0.0
        self._p0 = np.zeros(2)
        self._start = np.zeros(2)
        self._t_move = dt
        self._t_run = 0.0
        self._length = 0.0

    def reset(self, q: np.ndarray, t: float) -> None:
        """Start from joint positions ``q`` (at rest) at time ``t`` [s]."""
        c, pl = self.config, self.plan
        self._q_cmd = np.asarray(q, dtype=float).copy()
        self._t0 = t
        self._p0 = self.kin.ee_position(self._q_cmd)[:2].copy()
        d = pl.direction
        lateral = np.array([-d[1], d[0]]) * pl.offset * self._contact
        along = math.sqrt(max(self._contact**2 - (pl.offset * self._contact) ** 2, 0.0))
        self._start = self._clip(pl.puck_base - d * (along + pl.runup) + lateral)
        t_move = float(np.linalg.norm(self._start - self._p0)) / c.strike_approach_speed
        self._t_move = max(t_move, self.dt)
        self._t_run = t + self._t_move + c.strike_settle
        # aim where the slowly moving puck will be when the run reaches it
        t_reach = self._t_run + math.sqrt(2.0 * pl.runup / pl.acc)
        self._start = self._clip(self._start + pl.puck_vel * (t_reach - t))
        self._length = along + pl.runup + c.strike_follow_through

    def _clip(self, p: np.ndarray) -> np.ndarray:
        c = self.config
        return np.array([np.clip(p[0], *c.strike_box_x_base),
                         np.clip(p[1], -c.strike_box_y_abs, c.strike_box_y_abs)])

    def _reference(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Mallet position and velocity targets at ``t`` [s]."""
        pl = self.plan
        if t < self._t0 + self._t_move:
            s = (t - self._t0) / self._t_move
            h = 10 * s**3 - 15 * s**4 + 6 * s**5
            dh = (30 * s**2 - 60 * s**3 + 30 * s**4) / self._t_move
            delta = self._start - self._p0
            return self._p0 + h * delta, dh * delta
        tau = t - self._t_run
        if tau <= 0.0:
            return self._start.copy(), np.zeros(2)
        # trapezoid along the run: accelerate to speed, cruise, brake to rest at the end
        v, a, length = pl.speed, pl.acc, self._length
        t_acc = v / a
        if a * t_acc**2 > length:  # never reaches cruise: triangle
            t_acc = math.sqrt(length / a)
            v = a * t_acc
        t_cruise = (length - a * t_acc**2) / v
        if tau < t_acc:
            s, ds = 0.5 * a * tau**2, a * tau
        elif tau < t_acc + t_cruise:
            s, ds = 0.5 * a * t_acc**2 + v * (tau - t_acc), v
        elif tau < 2 * t_acc + t_cruise:
            r = 2 * t_acc + t_cruise - tau
            s, ds = length - 0.5 * a * r**2, a * r
        else:
            s, ds = length, 0.0
        p = self._start + pl.direction * s
        clipped = self._clip(p)
        vel = pl.direction * ds if np.allclose(clipped, p) else np.zeros(2)
        return clipped, vel

    def step(self, t: float, puck_pos: np.ndarray, puck_vel: np.ndarray,
             q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Joint command (q, dq) for ``t + dt`` (same call as the baseline player)."""
        c = self.config
        p_ref, v_ref = self._reference(t + self.dt)
        ee = self.kin.ee_position(self._q_cmd)
        jac = self.kin.ee_jacobian(self._q_cmd)
        v3 = np.array([*(v_ref + c.ik_position_gain * (p_ref - ee[:2])),
                       c.ik_height_gain * (self.robot.ee_z_base - ee[2])])
        j_pinv = np.linalg.pinv(jac, rcond=1e-4)
        null = np.eye(7) - j_pinv @ jac
        dq = j_pinv @ v3 + null @ (c.ik_posture_gain * (self.robot.q_home_array - self._q_cmd))
        scale = float(np.max(np.abs(dq) / self._dq_lim))
        if scale > 1.0:
            dq /= scale
        q_next = np.clip(self._q_cmd + dq * self.dt, -self._q_lim, self._q_lim)
        dq = (q_next - self._q_cmd) / self.dt
        self._q_cmd = q_next
        return q_next.copy(), dq


class SimCollector:
    """Runs episodes in one :class:`~sim_bridge.sim.AirHockeySim` and records them.

    Args:
        config: sampling settings.
        sim: the sim (default: a new one from params/bridge.yaml).
    """

    def __init__(self, config: CollectConfig, sim: AirHockeySim | None = None) -> None:
        from airli_ros.core.puck_dynamics import load_contact_settings
        from sim_bridge.opponent import load_goalie_config
        from sim_bridge.sim import AirHockeySim

        self.config = config
        self.sim = sim if sim is not None else AirHockeySim()
        self.table: TableGeometry = self.sim.table
        m = self.sim.model
        self._puck_geom = self.sim.index.puck_geom
        self._our_mallet = self.sim.index.robot("iiwa_1").mallet_geom
        self._mallet_site = self.sim.index.robot("iiwa_1").mallet_site
        self._rims = np.array([i for i in range(m.ngeom) if m.geom(i).name.startswith("rim_")])
        self._dt = float(m.opt.timestep)
        self._n_agent = int(round(self.sim.agent_dt / self._dt))
        self._player_config = load_goalie_config()
        self._x_lim, self._y_lim = self.table.puck_bounds_table()
        settings = load_contact_settings()
        self._x_goal = self._x_lim + settings.out_tolerance
        self._mouth = self.table.goal_half_width - settings.mouth_clearance
        self._contact_dist = self.table.puck_radius + self.table.mallet_radius
        obs = self.sim.reset(config.task, 0)
        self._mallets_home = np.array([obs.robots[r].mallet_pos_table[:2]
                                       for r in self.sim.ROBOTS])

    # ------------------------------------------------------------------ sampling
    def _clear_of_mallets(self, p_table: np.ndarray) -> bool:
        gap = np.linalg.norm(self._mallets_home - p_table[None], axis=1) - self._contact_dist
        return bool(np.all(gap > _START_CLEARANCE))

    def _spin(self, rng: np.random.Generator) -> float:
        return float(rng.uniform(-1.0, 1.0) * self.config.spin_abs_max)

    def _sample_slide(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        p = np.array([rng.uniform(-1, 1) * (self._x_lim - c.slide_margin),
                      rng.uniform(-1, 1) * (self._y_lim - c.slide_margin)])
        a = rng.uniform(0.0, 2.0 * math.pi)
        return p, rng.uniform(*c.slide_speed) * np.array([math.cos(a), math.sin(a)])

    def _sample_rim(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        xl, yl = self._x_lim, self._y_lim
        if rng.random() < c.rim_end_fraction:
            sx = rng.choice([-1.0, 1.0])
            y_lo = self.table.goal_half_width + self.table.puck_radius
            point = np.array([sx * xl, rng.choice([-1.0, 1.0]) * rng.uniform(y_lo, yl)])
            normal = np.array([-sx, 0.0])
        else:
            sy = rng.choice([-1.0, 1.0])
            point = np.array([rng.uniform(-1, 1) * (xl - c.slide_margin), sy * yl])
            normal = np.array([0.0, -sy])
        tangent = np.array([-normal[1], normal[0]])
        a = math.radians(rng.uniform(-1, 1) * c.rim_angle_max_deg)
        direction = -math.cos(a) * normal + math.sin(a) * tangent
        dist = rng.uniform(*c.rim_distance)
        # shorten the run-up until the start lies on the table
        while dist > c.rim_distance[0]:
            p = point - direction * dist
            if abs(p[0]) < xl and abs(p[1]) < yl:
                break
            dist *= 0.5
        speed = math.exp(rng.uniform(math.log(c.rim_speed[0]), math.log(c.rim_speed[1])))
        p = point - direction * max(dist, c.rim_distance[0])
        p = np.clip(p, [-xl, -yl], [xl, yl])
        return p, speed * direction

    def _sample_defend(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        p = np.array([rng.uniform(*c.defend_start_x), rng.uniform(-1, 1) * c.defend_start_y_abs])
        target = np.array([-self._x_lim + 0.07, rng.uniform(-1, 1) * c.defend_target_y_abs])
        d = target - p
        return p, rng.uniform(*c.defend_speed) * d / np.linalg.norm(d)

    def _sample_strike(
        self, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, StrikePlan]:
        """A slow puck in reach (table frame) and the plan of a straight strike through it."""
        c = self.config
        p_base = np.array([rng.uniform(*c.strike_puck_x_base),
                           rng.uniform(-1, 1) * c.strike_puck_y_abs])
        a = rng.uniform(0.0, 2.0 * math.pi)
        v = rng.uniform(0.0, c.strike_puck_speed_max) * np.array([math.cos(a), math.sin(a)])
        ang = math.radians(rng.uniform(-1, 1) * c.strike_angle_max_deg)
        plan = StrikePlan(
            puck_base=p_base, puck_vel=v, direction=np.array([math.cos(ang), math.sin(ang)]),
            offset=float(rng.uniform(-1, 1) * c.strike_offset_max),
            speed=float(rng.uniform(*c.strike_speed)), acc=float(rng.uniform(*c.strike_acc)),
            runup=float(rng.uniform(*c.strike_runup)))
        return self.table.base_to_table(p_base), v, plan

    # ------------------------------------------------------------------ recording
    def _contact_code(self) -> int:
        d = self.sim.data
        if d.ncon == 0:
            return CONTACT_FREE
        g = d.contact.geom[: d.ncon]
        mine = (g[:, 0] == self._puck_geom) | (g[:, 1] == self._puck_geom)
        if not mine.any():
            return CONTACT_FREE
        other = np.where(g[mine, 0] == self._puck_geom, g[mine, 1], g[mine, 0])
        rim = np.isin(other, self._rims)
        mallet = other == self._our_mallet
        if rim.all():
            return CONTACT_RIM
        if mallet.all():
            return CONTACT_MALLET
        return CONTACT_OTHER

    def _in_goal(self, x_table: float, y_table: float) -> bool:
        return abs(x_table) > self._x_goal or (abs(x_table) > self._x_lim
                                               and abs(y_table) <= self._mouth)

    def episode(self, index: int, kind: str, rng: np.random.Generator) -> Episode:
        """Run and record one episode of ``kind`` with draws from ``rng``."""
        import mujoco

        from sim_bridge.opponent import GoalieOpponent
        from sim_bridge.sim import JointCommand

        c, sim, table = self.config, self.sim, self.table
        sim.reset(c.task, int(rng.integers(_SEED_SPAN)))
        player: StrikePlayer | GoalieOpponent | None = None
        speed = math.nan
        durations = {"slide": c.slide_duration, "rim": c.rim_duration,
                     "strike": c.strike_duration}
        if kind not in durations:
            raise ConfigError(f"unknown episode kind {kind!r}; one of {KINDS}")
        duration = durations[kind]
        if kind == "strike" and rng.random() >= c.strike_defend_fraction:
            p0, v0, plan = self._sample_strike(rng)
            speed = plan.speed
            player = StrikePlayer(plan, c, sim.kinematics, table, dt=sim.agent_dt)
        else:
            sampler = {"slide": self._sample_slide, "rim": self._sample_rim,
                       "strike": self._sample_defend}[kind]
            for _ in range(_START_TRIES):  # not on top of a mallet at home
                p0, v0 = sampler(rng)
                if self._clear_of_mallets(p0):
                    break
            if kind == "strike":
                player = GoalieOpponent(self._player_config, sim.kinematics, table,
                                          dt=sim.agent_dt)
        sim.set_puck(p0, v0, self._spin(rng))
        if player is not None:
            player.reset(sim.observe().robots["iiwa_1"].q, sim.t)
        m, d = sim.model, sim.data
        pq, pv = sim.index.puck_qpos, sim.index.puck_dof
        n = int(round(duration / self._dt)) + 1
        raw = np.zeros((n, 6))  # x, y, vx, vy, spin (table frame), contact
        mallet_xy = np.zeros((n, 2))
        k_end = n
        for k in range(n):
            if player is not None and k % self._n_agent == 0:
                obs = sim.observe()
                pos_b = table.table_to_base(obs.puck_pos_table[:2])
                q, dq = player.step(obs.t, pos_b, obs.puck_vel_table[:2], obs.robots["iiwa_1"].q)
                sim.set_command("iiwa_1", JointCommand(q=q, dq=dq, t_target=obs.t + sim.agent_dt))
            mujoco.mj_kinematics(m, d)
            raw[k, 0:2] = d.qpos[pq:pq + 2]
            raw[k, 2:5] = d.qvel[pv:pv + 3]
            mallet_xy[k] = d.site_xpos[self._mallet_site][:2]
            if not np.all(np.isfinite(raw[k, :5])) or self._in_goal(raw[k, 0], raw[k, 1]):
                k_end = k
                break
            sim.step_physics(1)  # collision detection of this step sees state k
            raw[k, 5] = self._contact_code()
        raw, mallet_xy = raw[:k_end], mallet_xy[:k_end]
        t = np.arange(k_end) * self._dt
        state = np.column_stack([table.table_to_base(raw[:, 0:2]), raw[:, 2:4]])
        mallet_b = table.table_to_base(mallet_xy)
        vel = (np.gradient(mallet_b, self._dt, axis=0) if k_end > 1
               else np.zeros_like(mallet_b))
        # mocap: one sample per slot of the tracker clock (random phase), the first
        # physics step at or after the slot, as the bridge samples it
        period_steps = 1.0 / (c.mocap_rate_hz * self._dt)
        phase = rng.uniform(0.0, period_steps)
        slots = np.ceil(phase + np.arange(int(k_end / period_steps) + 2) * period_steps - 1e-9)
        idx = slots[slots < k_end].astype(int)
        z = state[idx, :2] + c.mocap_sigma * rng.standard_normal((idx.size, 2))
        return Episode(index=index, kind=kind, t=t, state=state, spin=raw[:, 4].copy(),
                       contact=raw[:, 5].astype(np.int8), mallet=np.column_stack([mallet_b, vel]),
                       mocap_t=idx * self._dt, mocap_z=z, strike_speed=speed)


def _kinds(n: int, weights: Sequence[float], rng: np.random.Generator) -> list[str]:
    """``n`` episode kinds in the given proportions (rounded, then shuffled)."""
    w = np.asarray(weights, float) / float(np.sum(weights))
    counts = np.floor(w * n).astype(int)
    for i in np.argsort(-(w * n - counts))[: n - counts.sum()]:
        counts[i] += 1
    out = [k for k, cnt in zip(KINDS, counts, strict=True) for _ in range(cnt)]
    rng.shuffle(out)
    return out


def collect_episodes(
    n_episodes: int,
    seed: int,
    config: CollectConfig | None = None,
    *,
    kinds: Sequence[str] | None = None,
    progress: bool = False,
    collector: SimCollector | None = None,
) -> list[Episode]:
    """Run ``n_episodes`` seeded episodes.

    Args:
        n_episodes: number of episodes.
        seed: seed of the whole collection (episode i draws from ``(seed, i)``).
        config: sampling settings (default: params/puck_collect.yaml).
        kinds: the kind of each episode (default: drawn in ``config.kind_weights``).
        progress: show a tqdm progress bar.
        collector: reuse an existing collector (and its sim).

    Returns:
        The episodes, in order.
    """
    from tqdm import tqdm

    config = config if config is not None else load_collect_config()
    col = collector if collector is not None else SimCollector(config)
    plan = list(kinds) if kinds is not None else _kinds(
        n_episodes, config.kind_weights, np.random.default_rng([seed, n_episodes]))
    if len(plan) != n_episodes or any(k not in KINDS for k in plan):
        raise ConfigError(f"kinds must be {n_episodes} names out of {KINDS}")
    return [col.episode(i, plan[i], np.random.default_rng([seed, i]))
            for i in tqdm(range(n_episodes), desc="collect", unit="episode", disable=not progress)]


_ARRAYS = ("t", "state", "spin", "contact", "mallet", "mocap_t", "mocap_z")


def save_episodes(out: Path, episodes: Sequence[Episode], meta: dict[str, Any]) -> Path:
    """Write episodes to ``out/episodes.npz`` and ``meta`` to ``out/meta.json``.

    Returns:
        The data file.
    """
    out.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {}
    for name in _ARRAYS:
        parts = [getattr(e, name) for e in episodes]
        arrays[name] = np.concatenate(parts) if parts else np.zeros(0)
        arrays[f"{name}_len"] = np.array([len(p) for p in parts], dtype=np.int64)
    arrays["kind"] = np.array([KINDS.index(e.kind) for e in episodes], dtype=np.int8)
    arrays["strike_speed"] = np.array([e.strike_speed for e in episodes])
    path = out / _DATA_FILE
    np.savez_compressed(path, **arrays)
    (out / _META_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return path


def load_episodes(data: Path) -> tuple[list[Episode], dict[str, Any]]:
    """Read what :func:`save_episodes` wrote (``data``: the directory or the npz file).

    Raises:
        ConfigError: missing or unreadable files.
    """
    path = data / _DATA_FILE if data.is_dir() else data
    meta_path = path.parent / _META_FILE
    if not path.exists():
        raise ConfigError(f"no collected data at {path}; run `airli puck collect --out {data}`")
    try:
        arrays = np.load(path)
        meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
        split = {n: np.split(arrays[n], np.cumsum(arrays[f"{n}_len"])[:-1]) for n in _ARRAYS}
        kinds, speed = arrays["kind"], arrays["strike_speed"]
    except (OSError, KeyError, ValueError) as exc:
        raise ConfigError(f"{path}: unreadable collected data ({exc}); collect it again") from exc
    episodes = [Episode(index=i, kind=KINDS[int(kinds[i])], strike_speed=float(speed[i]),
                        **{n: split[n][i] for n in _ARRAYS}) for i in range(len(kinds))]
    return episodes, meta


def transitions_from_episodes(
    episodes: Sequence[Episode], max_contact_duration: float, mallet_lag: float = 0.0
) -> tuple[TransitionDataset, dict[str, int]]:
    """Labelled transitions of the episodes the fit can use, and what was dropped.

    Free transitions are the 1 ms steps between two free samples; each contact run
    becomes one transition from the last free sample before it to the first free sample
    after it (as ``transitions_from_track(..., labels="state")``). Dropped: runs with a
    contact the model does not know (``CONTACT_OTHER``), runs longer than
    ``max_contact_duration`` [s], runs cut by the episode end, samples before the first
    free one.

    The mallet of a mallet transition is the one the filter sees: the mallet state
    ``mallet_lag`` [s] after the contact run (a joint-state sample arriving with the
    next mocap sample), carried back at its velocity to the transition's start.
    """
    from airli_ros.core.puck_dynamics import Mode, TransitionDataset

    parts = []
    dropped = {"other_contact": 0, "long_contact": 0}
    for ep in episodes:
        c = ep.contact.astype(int)
        n = c.size
        free = np.flatnonzero(c == CONTACT_FREE)
        if free.size < 2:
            continue
        # consecutive free samples: (free[i], free[i + 1]); a gap between them is a contact run
        k0, k1 = free[:-1], free[1:]
        mode = np.zeros(k0.size, dtype=int)
        run = k1 > k0 + 1
        for i in np.flatnonzero(run):
            mode[i] = int(c[k0[i] + 1:k1[i]].max())
        dt = ep.t[k1] - ep.t[k0]
        other = mode > int(Mode.MALLET)
        long = run & ~other & (dt > max_contact_duration + 1e-9)
        dropped["other_contact"] += int(other.sum())
        dropped["long_contact"] += int(long.sum())
        keep = ~(other | long)
        mallet = ep.mallet[k0].copy()
        hit = np.flatnonzero(keep & (mode == int(Mode.MALLET)))
        if hit.size:
            dt_s = float(ep.t[1] - ep.t[0])
            j = np.minimum(k1[hit] + int(round(mallet_lag / dt_s)), n - 1)
            back = (ep.t[j] - ep.t[k0[hit]])[:, None]
            mallet[hit] = np.column_stack([ep.mallet[j, :2] - ep.mallet[j, 2:] * back,
                                           ep.mallet[j, 2:]])
        parts.append(TransitionDataset(s=ep.state[k0[keep]], s_next=ep.state[k1[keep]],
                                       dt=dt[keep], mode=mode[keep], mallet=mallet[keep]))
    return TransitionDataset.concatenate(parts), dropped


def contact_outliers(model: Any, ds: TransitionDataset, probability: float) -> np.ndarray:
    """(N,) True for contact transitions the model's noise cannot explain.

    Each wall / mallet transition is predicted from its start with ``model`` (zero
    initial covariance, so the predicted covariance is the contact noise); it is an
    outlier when its velocity error's Mahalanobis distance exceeds the chi-square
    (2 dof) quantile ``probability``, or when the model finds no contact in it.
    """
    from scipy.stats import chi2

    from airli_ros.core.puck_dynamics import Mode

    out = np.zeros(len(ds), dtype=bool)
    limit = float(chi2.ppf(probability, 2))
    for mode in (Mode.WALL, Mode.MALLET):
        rows = np.flatnonzero(ds.mode == int(mode))
        for dt in np.unique(ds.dt[rows]):
            r = rows[ds.dt[rows] == dt]
            mal = ds.mallet[r] if mode == Mode.MALLET else None
            mean, cov, got = model.step_batch(ds.s[r], np.zeros((r.size, 4, 4)), float(dt), mal)
            err = mean[:, 2:] - ds.s_next[r, 2:]
            c = cov[:, 2:, 2:] + _COV_JITTER * np.eye(2)
            d2 = np.einsum("ni,ni->n", err, np.linalg.solve(c, err[..., None])[..., 0])
            out[r] = (d2 > limit) | (got < int(mode)) | ~np.isfinite(d2)
    return out


def fit_episodes(
    episodes: Sequence[Episode], config: CollectConfig, table: TableGeometry
) -> tuple[ModeFit, dict[str, int]]:
    """Fit the three modes on the episodes' ground truth, trimming contact outliers.

    Least squares is refitted up to ``fit_trim_iterations`` times without the contact
    transitions the previous fit calls outliers (:func:`contact_outliers`), so that a
    few contacts the model cannot represent (the arm yielding, a second touch) do
    not bend the maps of all the others.

    Returns:
        (the fit, counts of transitions per mode and dropped per reason).
    """
    from airli_ros.core.puck_dynamics import (
        LearnedPuckModel,
        Mode,
        TransitionDataset,
        fit_modes,
        load_contact_settings,
    )

    settings = load_contact_settings()
    ds, dropped = transitions_from_episodes(episodes, config.max_contact_duration,
                                            config.fit_mallet_lag)
    keep = np.ones(len(ds), dtype=bool)
    fit = fit_modes(ds, table, settings)
    for _ in range(config.fit_trim_iterations):
        bad = contact_outliers(LearnedPuckModel(table, fit, settings), ds,
                               config.fit_outlier_probability)
        if not np.any(bad & keep):
            break
        trial = keep & ~bad
        sub = TransitionDataset(s=ds.s[trial], s_next=ds.s_next[trial], dt=ds.dt[trial],
                                mode=ds.mode[trial], mallet=ds.mallet[trial])
        try:
            fit = fit_modes(sub, table, settings)
        except ModelError:  # trimming would leave too few contacts: keep the last fit
            break
        keep = trial
    counts = {f"transitions_{m.name.lower()}": int((ds.mode[keep] == int(m)).sum()) for m in Mode}
    counts.update({f"dropped_{k}": v for k, v in dropped.items()})
    for m in (Mode.WALL, Mode.MALLET):
        counts[f"dropped_{m.name.lower()}_outlier"] = int(((ds.mode == int(m)) & ~keep).sum())
    return fit, counts


def fit_summary(fit: ModeFit) -> dict[str, float]:
    """The physical figures a fit implies (for headers and reports)."""
    gen = fit.free_generator()
    return {
        "free_decay_rate_per_s": float(-0.5 * (gen[2, 2] + gen[3, 3])),
        "rim_restitution_normal": float(-fit.wall_a[2, 2]),
        "rim_tangential_kept": float(fit.wall_a[3, 3]),
        "mallet_restitution": float(-fit.mallet_a[2, 2]),
        "mallet_tangential_kept": float(fit.mallet_a[3, 3]),
    }


# ----------------------------------------------------------------------- command
def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="puck_command", metavar="SUBCOMMAND")
    c = sub.add_parser("collect", help="run the sim and record puck episodes",
                       description="Record puck episodes in the MuJoCo sim (1 kHz ground truth, "
                                   "contact labels, our mallet, 120 Hz noisy mocap).")
    c.add_argument("--out", type=Path, required=True, help="output directory")
    c.add_argument("--seed", type=int, default=0, help="seed of the collection (default 0)")
    c.add_argument("--n-episodes", type=int, default=400, help="number of episodes (default 400)")
    c.add_argument("--config", default="puck_collect",
                   help="collection settings file (default params/puck_collect.yaml)")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    f = sub.add_parser("fit", help="fit the puck model on collected episodes",
                       description="Least-squares fit of the free, wall and mallet modes; writes "
                                   "the fit with its provenance.")
    f.add_argument("--data", type=Path, required=True, help="directory written by `collect`")
    f.add_argument("--out", type=Path, default=Path("params/puck_dynamics.yaml"),
                   help="fit file (default params/puck_dynamics.yaml)")
    f.add_argument("--config", default=None,
                   help="settings file for the fit's cuts (default: the one used to collect)")


def _command_line(args: argparse.Namespace) -> str:
    if args.puck_command == "collect":
        return (f"airli puck collect --out {args.out} --seed {args.seed} "
                f"--n-episodes {args.n_episodes}")
    return f"airli puck fit --data {args.data} --out {args.out}"


def run(args: argparse.Namespace) -> int:
    """Dispatch ``airli puck collect|fit``."""
    if args.puck_command == "collect":
        return _run_collect(args)
    if args.puck_command == "fit":
        return _run_fit(args)
    print("usage: airli puck {collect,fit} ... (see airli puck --help)", file=sys.stderr)
    return 2


def _run_collect(args: argparse.Namespace) -> int:
    if args.n_episodes < 1:
        raise ConfigError("--n-episodes must be at least 1")
    config = load_collect_config(args.config)
    episodes = collect_episodes(args.n_episodes, args.seed, config, progress=not args.quiet)
    kinds = {k: sum(e.kind == k for e in episodes) for k in KINDS}
    contacts = np.concatenate([e.contact for e in episodes])
    meta = {"command": _command_line(args), "seed": args.seed, "n_episodes": args.n_episodes,
            "config": args.config, "episodes_by_kind": kinds,
            "samples": int(contacts.size),
            "mocap_samples": int(sum(e.mocap_t.size for e in episodes)),
            "samples_in_contact": {n: int((contacts == v).sum()) for n, v in
                                   (("rim", CONTACT_RIM), ("mallet", CONTACT_MALLET),
                                    ("other", CONTACT_OTHER))}}
    path = save_episodes(args.out, episodes, meta)
    print(f"wrote {path}: {args.n_episodes} episodes {kinds}, {meta['samples']} samples at 1 kHz, "
          f"{meta['mocap_samples']} mocap samples")
    return 0


def _run_fit(args: argparse.Namespace) -> int:
    from airli_ros.core.geometry import load_table

    episodes, meta = load_episodes(args.data)
    if not episodes:
        raise ConfigError(f"{args.data}: no episodes")
    config = load_collect_config(args.config or meta.get("config", "puck_collect"))
    fit, counts = fit_episodes(episodes, config, load_table())
    summary = fit_summary(fit)
    size = sum(v for k, v in counts.items() if k.startswith("transitions_"))
    data_cmd = meta.get("command", f"(data in {args.data})")
    header = {"command": f"{data_cmd} && {_command_line(args)}", "seed": meta.get("seed", "?"),
              "size": size, "data": data_cmd, "episodes": len(episodes), **counts,
              **{k: round(v, 6) for k, v in summary.items()}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fit.to_yaml(args.out, header)
    print(f"wrote {args.out}: {size} transitions from {len(episodes)} episodes "
          f"(seed {header['seed']})")
    for k, v in summary.items():
        print(f"  {k:<26s} {v:8.4f}")
    for k, v in fit.residual_rms.items():
        print(f"  residual rms {k:<13s} " + " ".join(f"{x:.3g}" for x in v))
    return 0
