"""The in-process air-hockey sim: scene, low-level control, built-in opponent, referee.

:class:`AirHockeySim` steps MuJoCo at 1 kHz. Robot ``iiwa_1`` (ours) always takes
joint commands from :meth:`AirHockeySim.set_command`; ``iiwa_2`` does too when the
task's opponent is ``"external"``, otherwise the sim drives it (``"figure8"``: the
hit task's pattern, ``"home"``: holds the home pose, ``"baseline"``: the challenge's
baseline agent, :mod:`sim_bridge.baseline_opponent`, from the true puck position,
``"parked"``: starts and holds with its mallet beside its goal, an empty goal).
Every ``agent_dt`` of sim time the referee judges the step; its events place the puck
(``restart_puck_table``) and send both robots home (``robots_home``).

Time is the sim's own: ``t = steps * timestep``. The sim never reads a clock, and
the same seed with the same commands gives bit-identical states (lockstep
determinism). Commands are validated; a rejected one leaves the last valid target
in force, and nothing a caller sends can raise inside the loop or push a torque
beyond its limit (the actuators clip).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from airli_ros.core.errors import ConfigError
from airli_ros.core.geometry import RobotParams, TableGeometry, load_robot, load_table
from airli_ros.core.kinematics import IiwaKinematics
from airli_ros.core.params import from_mapping, load_yaml, param
from sim_bridge.controller import N_ARM, ControllerConfig, JointTrackingController
from sim_bridge.opponent_pattern import FigureEightConfig, FigureEightOpponent
from sim_bridge.referee import (
    GameEvent,
    GameStatusData,
    Referee,
    RefereeConfig,
    RobotCheckState,
    load_referee_config,
)
from sim_bridge.scene import PhysicsConfig, build_model, scene_index
from sim_bridge.tasks import OPPONENTS, TaskConfig, load_task_config, sample_task_start

__all__ = [
    "SimSettings",
    "SimConfig",
    "load_sim_config",
    "JointCommand",
    "CommandResult",
    "REJECT_REASONS",
    "RobotObs",
    "SimObservation",
    "AirHockeySim",
]


@dataclass(frozen=True)
class SimSettings:
    """Timing of the sim (``params/bridge.yaml``, section ``sim``)."""

    agent_dt: float = param(0.02, unit="s", lo=1e-3, hi=1.0,
                            doc="control period; referee and built-in opponent run at it")
    block_commands_while_homing: bool = param(True, doc="reject commands during a move home")
    max_reach_ratio: float = param(
        1.5, lo=0.1, hi=1000.0,
        doc="reject a point whose cubic needs a mean joint speed above this x the limit")


@dataclass(frozen=True)
class SimConfig:
    """Everything :class:`AirHockeySim` needs besides table and robot facts.

    ``referee``, ``tasks`` and ``figure8`` default to params/referee.yaml when None.
    """

    sim: SimSettings = field(default_factory=SimSettings)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    referee: RefereeConfig | None = None
    tasks: TaskConfig | None = None
    figure8: FigureEightConfig | None = None


_SECTIONS = {"sim": SimSettings, "physics": PhysicsConfig, "controller": ControllerConfig}


def load_sim_config(path: str | Path = "bridge") -> SimConfig:
    """Load the sim's sections (sim, physics, controller) of params/bridge.yaml.

    Any other top-level section is left to its owner (the simulated motion capture
    is the bridge node's, in params/bridge_node.yaml).

    Raises:
        ConfigError: a section is missing or a value is invalid.
    """
    data = load_yaml(path)
    where = f"{Path(str(path)).stem}.yaml"
    parts: dict[str, Any] = {}
    for name, cls in _SECTIONS.items():
        if name not in data:
            raise ConfigError(f"{where}: missing section '{name}'")
        parts[name] = from_mapping(cls, data[name], where=f"{where}:{name}")
    return SimConfig(**parts)


@dataclass(frozen=True)
class JointCommand:
    """One 50 Hz joint command of a robot."""

    q: np.ndarray        # (7,) [rad] target position at t_target
    dq: np.ndarray       # (7,) [rad/s] target velocity at t_target
    t_target: float      # [s] sim time at which (q, dq) is to be reached (stamp + time_from_start)
    # an optional continuation: reached at next_t_target if no newer command came by then
    next_q: np.ndarray | None = None
    next_dq: np.ndarray | None = None
    next_t_target: float = math.inf
    # [s] when the command was meant to start (its stamp); None: now. A late command's
    # cubic starts from the desired state then (see JointTrackingController.set_target)
    t_start: float | None = None


@dataclass(frozen=True)
class CommandResult:
    """Whether a command was taken; ``reason`` says why not."""

    accepted: bool
    reason: str          # "" when accepted; else "nan", "wrong_length", "beyond_limits", ...


@dataclass
class RobotObs:
    """One robot's state as the bridge publishes it."""

    q: np.ndarray                # (7,) [rad] observed joint positions
    dq: np.ndarray               # (7,) [rad/s] observed, low-pass filtered
    q_true: np.ndarray           # (7,) [rad]
    dq_true: np.ndarray          # (7,) [rad/s]
    tau: np.ndarray              # (7,) [N m] applied torque
    ee_pos_base: np.ndarray      # (3,) [m] universal joint, own base frame
    wrist_pos_base: np.ndarray   # (3,) [m] link 7 origin, own base frame
    elbow_pos_base: np.ndarray   # (3,) [m] link 4 origin, own base frame
    mallet_pos_table: np.ndarray  # (3,) [m] mallet face centre, table frame
    mallet_vel_table: np.ndarray  # (3,) [m/s]


@dataclass
class SimObservation:
    """Everything observable at one instant."""

    t: float                     # [s] sim time
    robots: dict[str, RobotObs]
    puck_pos_table: np.ndarray   # (3,) x, y [m], yaw [rad]
    puck_vel_table: np.ndarray   # (3,) vx, vy [m/s], yaw rate [rad/s]
    status: GameStatusData
    events: list[GameEvent]      # events since the previous observation


# Why set_command can refuse a command: unknown robot name; fields missing or not numbers;
# not (7,) arrays; a NaN/inf; |q| or |dq| beyond the limits; t_target not after the sim
# time; t_target before the last accepted one; iiwa_2 while the sim drives it; a robot
# still on its way home after a goal or fault; a point too far from where the arm is to
# reach in time (planned for another arm state, e.g. from before a reset).
REJECT_REASONS = ("unknown_robot", "invalid", "wrong_length", "nan", "beyond_limits", "stale",
                  "out_of_order", "not_external", "homing", "unreachable")


class AirHockeySim:
    """Two iiwa14 robots, the puck, the referee; stepped at 1 kHz in process.

    Args:
        config: sim configuration (default: params/bridge.yaml and params/referee.yaml).
        table: table facts (default: params/table.yaml).
        robot: robot facts (default: params/robot.yaml).

    Raises:
        ConfigError: inconsistent timing (agent_dt not a multiple of the timestep,
            or different from the referee's).
        ModelError: the scene cannot be built.
    """

    ROBOTS = ("iiwa_1", "iiwa_2")

    def __init__(self, config: SimConfig | None = None, *, table: TableGeometry | None = None,
                 robot: RobotParams | None = None) -> None:
        self.config = load_sim_config() if config is None else config
        self.table = load_table() if table is None else table
        self.robot = load_robot() if robot is None else robot
        cfg = self.config
        self._referee_config = load_referee_config() if cfg.referee is None else cfg.referee
        self._task_config = load_task_config() if cfg.tasks is None else cfg.tasks
        dt = cfg.physics.timestep
        n_agent = int(round(cfg.sim.agent_dt / dt))
        if n_agent < 1 or abs(n_agent * dt - cfg.sim.agent_dt) > 1e-9:
            raise ConfigError(
                f"bridge.yaml: sim.agent_dt ({cfg.sim.agent_dt}) must be a multiple of "
                f"physics.timestep ({dt})")
        if abs(self._referee_config.agent_dt - cfg.sim.agent_dt) > 1e-12:
            raise ConfigError(
                f"bridge.yaml sim.agent_dt ({cfg.sim.agent_dt}) differs from referee.yaml "
                f"referee.agent_dt ({self._referee_config.agent_dt}); make them equal")
        self._dt = dt
        self._n_agent = n_agent
        self.model = build_model(cfg.physics, self.table,
                                 cfg.controller.actuation(self.robot.tau_limits))
        self.index = scene_index(self.model)
        self.data = mujoco.MjData(self.model)
        self._ctl = JointTrackingController(self.model, self.data, self.index, cfg.controller,
                                            self.robot.dq_max, block=n_agent)
        self.referee = Referee(self._referee_config, self.table, self.robot)
        self.kinematics = IiwaKinematics(self.robot)
        self._figure8 = FigureEightOpponent(self.kinematics, self.table, cfg.figure8)
        self._baseline = None
        self._q_home = self.robot.q_home_array.copy()
        self._q_parked: np.ndarray | None = None
        self._homes = [self._q_home] * len(self.ROBOTS)  # where each robot is sent home to
        self._q_lim = self.robot.q_max.copy()
        self._dq_lim = self.robot.dq_max.copy()
        self._qdq_lim = np.concatenate((self._q_lim, self._dq_lim))
        self._robot_no = {name: i for i, name in enumerate(self.ROBOTS)}
        self._arm_q = [slice(r.arm_qpos, r.arm_qpos + N_ARM) for r in self.index.robots]
        p = self.index.puck_qpos
        self._puck_q = slice(p, p + 3)
        self._puck_v = slice(self.index.puck_dof, self.index.puck_dof + 3)
        robots = self.index.robots
        # gather indices of both robots at once (observation and referee checks)
        self._arm_q_idx = np.concatenate([np.arange(r.arm_qpos, r.arm_qpos + N_ARM)
                                          for r in robots])
        self._arm_v_idx = np.concatenate([np.arange(r.arm_dof, r.arm_dof + N_ARM)
                                          for r in robots])
        self._arm_u_idx = np.concatenate([np.arange(r.arm_ctrl, r.arm_ctrl + N_ARM)
                                          for r in robots])
        self._mallet_sites = np.array([r.mallet_site for r in robots])
        # flat indices of the checked points: the EE sites of all robots, then wrist and
        # elbow bodies per robot (rows of the (points, 3) array _pts)
        xyz = np.arange(3)
        self._ee_flat = (3 * np.array([r.ee_site for r in robots])[:, None] + xyz).ravel()
        self._link_flat = (3 * np.array([[r.wrist_body, r.elbow_body] for r in robots])
                           .reshape(-1, 1) + xyz).ravel()
        n_ee = 3 * len(robots)
        self._pts = np.zeros(3 * n_ee)
        self._pts_ee = self._pts[:n_ee]
        self._pts_link = self._pts[n_ee:]
        # views into data, bound once (attribute access builds a new array each time)
        self._site_xpos_flat = self.data.site_xpos.reshape(-1)
        self._xpos_flat = self.data.xpos.reshape(-1)
        self._steps = 0
        self._task = "match"
        self._opponent = "external"
        self._last_t_target = [-math.inf] * len(self.ROBOTS)
        self._homing_until = [-math.inf] * len(self.ROBOTS)
        self._opponent_paused = False
        self._pending: list[GameEvent] = []
        self._fresh_level = 0
        self.reject_counts: dict[str, dict[str, int]] = {}
        # base frames are fixed: world (= table) -> base of each robot
        mujoco.mj_kinematics(self.model, self.data)
        base_pos = np.array([self.data.xpos[r.base_body] for r in robots])
        base_rot = np.array([self.data.xmat[r.base_body].reshape(3, 3) for r in robots])
        # the robot of each row of _pts: EE of every robot, then wrist, elbow per robot
        owner = np.concatenate((np.arange(len(robots)), np.repeat(np.arange(len(robots)), 2)))
        # p_base = R^T (p_world - base) = p_world @ R - base @ R, one rotation per row
        self._pts_rot = base_rot[owner]
        self._pts_off = np.einsum("pi,pij->pj", base_pos[owner], self._pts_rot)
        # the last check states and the arrays they view (q, dq, points in base frames)
        self._checks: dict[str, RobotCheckState] = {}
        self._check_arrays = (np.zeros((len(robots), N_ARM)), np.zeros((len(robots), N_ARM)),
                              np.zeros((3 * len(robots), 3)))
        self.reset()

    # ------------------------------------------------------------------ set-up
    @property
    def t(self) -> float:
        """[s] sim time."""
        return self._steps * self._dt

    @property
    def task(self) -> str:
        return self._task

    @property
    def opponent(self) -> str:
        """How iiwa_2 is driven in the current task: one of tasks.OPPONENTS."""
        return self._opponent

    @property
    def agent_dt(self) -> float:
        """[s] the control period."""
        return self._n_agent * self._dt

    def reset(self, task: str = "match", seed: int = 0,
              opponent: str | None = None) -> SimObservation:
        """Start ``task`` from its sampled start state; both robots settled at home.

        With opponent "parked" the far robot is settled at its park instead
        (``tasks.parked_ee_base``), and a restart sends it back there.

        Args:
            task: hit | defend | prepare | match.
            seed: seed of the start state.
            opponent: who plays iiwa_2 (one of tasks.OPPONENTS); None: the task's own.

        Raises:
            ConfigError: unknown task or opponent.
        """
        if opponent is not None and opponent not in OPPONENTS:
            raise ConfigError(f"unknown opponent {opponent!r}; use one of {', '.join(OPPONENTS)}")
        rng = np.random.default_rng(seed)
        start = sample_task_start(task, rng, self.table, self._task_config, self._referee_config)
        if opponent is not None:
            start = replace(start, opponent=opponent)
        homes = [self._q_home, self._parked_q() if start.opponent == "parked" else self._q_home]
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        for sl, q_home in zip(self._arm_q, homes, strict=True):
            d.qpos[sl] = q_home
        mujoco.mj_kinematics(m, d)
        self._ctl.mallet_servo_targets()
        for r in self.index.robots:
            d.qpos[r.striker_qpos:r.striker_qpos + 2] = d.ctrl[r.servo_ctrl:r.servo_ctrl + 2]
        d.qpos[self._puck_q] = (start.puck_pos_table[0], start.puck_pos_table[1], 0.0)
        d.qvel[self._puck_v] = (start.puck_vel_table[0], start.puck_vel_table[1], start.puck_spin)
        mujoco.mj_forward(m, d)
        self._fresh_level = 2
        self._steps = 0
        self._checks_step = -1
        self._ctl.reset(0.0, homes)
        self._homes = homes
        self._task = task
        self._opponent = start.opponent
        self._last_t_target = [-math.inf] * len(self.ROBOTS)
        self._homing_until = [-math.inf] * len(self.ROBOTS)
        self._opponent_paused = False
        self._pending = []
        self.reject_counts = {name: {} for name in self.ROBOTS}
        self.referee.reset(task, 0.0)
        if self._opponent == "figure8":
            self._figure8.reset(self._q_home, 0.0)
            self._drive_opponent(0.0)
        elif self._opponent == "baseline":
            self._baseline_opponent().reset(self._q_home, 0.0)
        return self.observe()

    def _parked_q(self) -> np.ndarray:
        """The far robot's joint positions for opponent "parked" (made on first use).

        Raises:
            ConfigError: ``tasks.parked_ee_base`` is outside the EE box or not reached.
        """
        if self._q_parked is None:
            x, y = self._task_config.parked_ee_base
            r = self.robot
            if x < r.ee_x_min_base or abs(y) > r.ee_y_abs_max_base:
                raise ConfigError(
                    f"tasks.parked_ee_base ({x}, {y}) is outside the EE box (x >= "
                    f"{r.ee_x_min_base}, |y| <= {r.ee_y_abs_max_base}); move it inside")
            target = np.array([x, y, r.ee_z_base])
            q, err = self.kinematics.inverse_position_nearest(target, self._q_home, self._q_home)
            if not (np.all(np.isfinite(q)) and err < 1e-4
                    and np.all(np.abs(q) <= r.limit_fraction * self._q_lim)):
                raise ConfigError(f"tasks.parked_ee_base ({x}, {y}): no joint configuration within "
                                  f"the limits reaches it (IK error {err:.4f} m); move it")
            self._q_parked = q
        return self._q_parked.copy()

    def _baseline_opponent(self):  # type: ignore[no-untyped-def]
        """The baseline agent playing iiwa_2, made on first use."""
        if self._baseline is None:
            from sim_bridge.baseline_opponent import BaselineOpponent, load_opponent_config

            self._baseline = BaselineOpponent(load_opponent_config(), self.kinematics,
                                              self.table, dt=self.agent_dt)
        return self._baseline

    # ---------------------------------------------------------------- commands
    def validate_command(self, robot: str, cmd: JointCommand) -> CommandResult:
        """Check ``cmd`` for ``robot`` without applying it; never raises."""
        i = self._robot_no.get(robot) if isinstance(robot, str) else None
        if i is None:
            return CommandResult(False, "unknown_robot")
        try:
            raw = (cmd.q, cmd.dq, cmd.t_target)
        except Exception:  # whatever a caller sends, validation answers instead of raising
            return CommandResult(False, "invalid")
        if raw[0] is None or raw[1] is None:
            return CommandResult(False, "invalid")
        first = self._point(*raw)
        if isinstance(first, str):
            return CommandResult(False, first)
        q, dq, t_target = first
        if cmd.next_q is not None or cmd.next_dq is not None:
            after = self._point(cmd.next_q, cmd.next_dq, cmd.next_t_target)
            if isinstance(after, str):
                return CommandResult(False, after)
            reason = self._values_reason(*after)
            if reason:
                return CommandResult(False, reason)
            if not after[2] > t_target:
                return CommandResult(False, "out_of_order")
        reason = self._values_reason(q, dq, t_target)
        if reason:
            return CommandResult(False, reason)
        if t_target <= self.t:
            return CommandResult(False, "stale")
        if t_target < self._last_t_target[i]:
            return CommandResult(False, "out_of_order")
        if i == 1 and self._opponent != "external":
            return CommandResult(False, "not_external")
        return CommandResult(True, "")

    @staticmethod
    def _point(q_raw: Any, dq_raw: Any,
               t_raw: Any) -> tuple[np.ndarray, np.ndarray, float] | str:
        """A command point as (q, dq, t), or why it cannot be one ("invalid", "wrong_length")."""
        try:
            q = np.asarray(q_raw, dtype=float)
            dq = np.asarray(dq_raw, dtype=float)
            t = float(t_raw)
        except Exception:  # whatever a caller sends, validation answers instead of raising
            return "invalid"
        if q.shape != (N_ARM,) or dq.shape != (N_ARM,):
            return "wrong_length"
        return q, dq, t

    def _values_reason(self, q: np.ndarray, dq: np.ndarray, t: float) -> str:
        """"" for a finite point within the limits, else "nan" or "beyond_limits"."""
        both = np.concatenate((q, dq))
        # one comparison passes every valid point (NaN fails it); the reasons only on failure
        if (np.abs(both) <= self._qdq_lim).all() and math.isfinite(t):
            return ""
        if not (np.isfinite(both).all() and math.isfinite(t)):
            return "nan"
        return "beyond_limits"

    def set_command(self, robot: str, cmd: JointCommand) -> CommandResult:
        """Take ``cmd`` as ``robot``'s new target, or reject it and keep the last valid one."""
        res = self.validate_command(robot, cmd)
        if res.accepted:
            i = self._robot_no[robot]
            if self.config.sim.block_commands_while_homing and self.t < self._homing_until[i]:
                res = CommandResult(False, "homing")
            elif (self._ctl.reach_ratio(i, cmd.q, float(cmd.t_target), self.t, cmd.t_start)
                  > self.config.sim.max_reach_ratio):
                res = CommandResult(False, "unreachable")
            else:
                then = None
                if cmd.next_q is not None and cmd.next_dq is not None:
                    then = (np.asarray(cmd.next_q, dtype=float),
                            np.asarray(cmd.next_dq, dtype=float), float(cmd.next_t_target))
                self._apply(i, np.asarray(cmd.q, dtype=float), np.asarray(cmd.dq, dtype=float),
                            float(cmd.t_target), then, cmd.t_start)
        if not res.accepted:
            counts = self.reject_counts.setdefault(robot if isinstance(robot, str) else "?", {})
            counts[res.reason] = counts.get(res.reason, 0) + 1
        return res

    def _apply(self, i: int, q: np.ndarray, dq: np.ndarray, t_target: float,
               then: tuple[np.ndarray, np.ndarray, float] | None = None,
               t_start: float | None = None) -> None:
        self._ctl.set_target(i, q, dq, t_target, self.t, then=then, t_start=t_start)
        self._last_t_target[i] = t_target

    # ----------------------------------------------------------------- stepping
    def step_physics(self, n: int = 1) -> list[GameEvent]:
        """Advance ``n`` physics steps; the referee runs at every ``agent_dt`` boundary.

        Returns:
            The referee's events of these steps (also kept for :meth:`observe`).
        """
        advance, n_agent = self._ctl.advance, self._n_agent
        k = self._steps
        n = int(n)
        events: list[GameEvent] = []
        while n > 0:
            run = min(n, n_agent - k % n_agent)  # up to the next agent tick
            advance(k, run)
            k += run
            n -= run
            if k % n_agent == 0:
                self._steps = k
                events.extend(self._agent_tick())
        self._steps = k
        self._fresh_level = 0
        return events

    def step(self, commands: Mapping[str, JointCommand] | None = None) -> SimObservation:
        """Set ``commands`` (robot -> command), advance one control period, observe."""
        if commands:
            for robot, cmd in commands.items():
                self.set_command(robot, cmd)
        self.step_physics(self._n_agent)
        return self.observe()

    def _refresh(self, full: bool = True) -> None:
        """Recompute derived quantities for the current qpos/qvel.

        After ``mj_step2`` the state is integrated but positions of bodies and sites
        are still those of the step's start. ``full=False`` recomputes the
        kinematics (what the referee needs), ``full=True`` also the velocities of
        bodies and sites.
        """
        m, d = self.model, self.data
        if self._fresh_level < 1:
            mujoco.mj_kinematics(m, d)
            self._fresh_level = 1
        if full and self._fresh_level < 2:
            mujoco.mj_comPos(m, d)
            mujoco.mj_comVel(m, d)
            self._fresh_level = 2

    def _agent_tick(self) -> list[GameEvent]:
        self._fresh_level = 0
        self._refresh(full=False)
        t = self.t
        d = self.data
        checks = self._check_states()
        puck_pos = d.qpos[self._puck_q].copy()
        puck_vel = d.qvel[self._puck_v].copy()
        events = self.referee.update(t, puck_pos, puck_vel, checks)
        for ev in events:
            self._act_on(ev, t)
        self._drive_opponent(t)
        self._pending.extend(events)
        return events

    def _act_on(self, ev: GameEvent, t: float) -> None:
        if ev.restart_puck_table is not None:
            x, y = ev.restart_puck_table
            self._place_puck(np.array([x, y, 0.0]), np.zeros(3))
        if ev.robots_home:
            for i, q_home in enumerate(self._homes):
                duration = self._ctl.home_duration(i, q_home, t)
                self._ctl.move_to(i, q_home, t, duration)
                self._homing_until[i] = t + duration
            self._opponent_paused = True

    def _drive_opponent(self, t: float) -> None:
        if self._opponent not in ("figure8", "baseline"):
            return
        if t < self._homing_until[1]:
            return
        q_meas = self.data.qpos[self._arm_q[1]].copy()
        if self._opponent == "figure8":
            if self._opponent_paused:
                self._figure8.reset(self._q_home, t)
            q, dq = self._figure8.command(t, q_meas)
            lead = self._figure8.config.command_lead
        else:
            player = self._baseline_opponent()
            if self._opponent_paused:
                player.reset(q_meas, t)
            puck = self.table.table_to_opponent_base(self.data.qpos[self._puck_q][:2])
            q, dq = player.step(t, puck[:2], None, q_meas)
            lead = self.agent_dt
        self._opponent_paused = False
        cmd = JointCommand(q=q, dq=dq, t_target=t + lead)
        ok = (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))
              and np.all(np.abs(q) <= self._q_lim) and np.all(np.abs(dq) <= self._dq_lim))
        if ok:
            self._apply(1, cmd.q, cmd.dq, cmd.t_target)

    # ------------------------------------------------------------- observation
    def _check_states(self) -> dict[str, RobotCheckState]:
        """Check states of both robots now (cached per step; robot states only change
        when the sim steps)."""
        if self._checks_step != self._steps:
            self._refresh(full=False)
            d = self.data
            n_rob = len(self.ROBOTS)
            # EE, wrist, elbow of both robots in one go
            # mode="clip" writes straight into the views (indices are valid by
            # construction); the default mode buffers ``out`` through a copy
            np.take(self._site_xpos_flat, self._ee_flat, out=self._pts_ee, mode="clip")
            np.take(self._xpos_flat, self._link_flat, out=self._pts_link, mode="clip")
            # fresh arrays each time (the referee and observe read views of them)
            pts = np.matmul(self._pts.reshape(-1, 1, 3), self._pts_rot).reshape(-1, 3)
            pts -= self._pts_off
            ee = pts[:n_rob]
            links = pts[n_rob:].reshape(n_rob, 2, 3)
            q = d.qpos[self._arm_q_idx].reshape(n_rob, N_ARM)
            dq = self._ctl.dq_filtered()[self._arm_v_idx].reshape(n_rob, N_ARM)
            self._check_arrays = (q, dq, pts)
            self._checks = {
                name: RobotCheckState(q=q[i], dq=dq[i], ee_pos_base=ee[i],
                                      wrist_pos_base=links[i, 0], elbow_pos_base=links[i, 1])
                for i, name in enumerate(self.ROBOTS)
            }
            self._checks_step = self._steps
        return self._checks

    def observe(self) -> SimObservation:
        """The current state; ``events`` are those since the previous call."""
        self._refresh()
        m, d = self.model, self.data
        n_rob = len(self.ROBOTS)
        # one fresh array per quantity for both robots; each RobotObs gets views of them
        self._check_states()
        q, dq, pts = (a.copy() for a in self._check_arrays)
        ee = pts[:n_rob]
        links = pts[n_rob:].reshape(n_rob, 2, 3)
        q_true = d.qpos[self._arm_q_idx].reshape(n_rob, N_ARM)
        dq_true = d.qvel[self._arm_v_idx].reshape(n_rob, N_ARM)
        tau = d.actuator_force[self._arm_u_idx].reshape(n_rob, N_ARM)
        mallet_pos = d.site_xpos[self._mallet_sites]
        vel6 = np.empty((n_rob, 6))
        site = mujoco.mjtObj.mjOBJ_SITE
        robots = {}
        for i, name in enumerate(self.ROBOTS):
            mujoco.mj_objectVelocity(m, d, site, int(self._mallet_sites[i]), vel6[i], 0)
            robots[name] = RobotObs(
                q=q[i],
                dq=dq[i],
                q_true=q_true[i],
                dq_true=dq_true[i],
                tau=tau[i],
                ee_pos_base=ee[i],
                wrist_pos_base=links[i, 0],
                elbow_pos_base=links[i, 1],
                mallet_pos_table=mallet_pos[i],
                mallet_vel_table=vel6[i, 3:6],
            )
        events, self._pending = self._pending, []
        return SimObservation(
            t=self.t,
            robots=robots,
            puck_pos_table=d.qpos[self._puck_q].copy(),
            puck_vel_table=d.qvel[self._puck_v].copy(),
            status=self.referee.status,
            events=events,
        )

    # ------------------------------------------------------------ test support
    def set_puck(self, pos_table: Any, vel_table: Any, spin: float = 0.0) -> None:
        """Place the puck at ``pos_table`` (x, y [, yaw]) moving with ``vel_table``.

        ``vel_table`` is (vx, vy) [m/s] with yaw rate ``spin`` [rad/s], or (vx, vy, spin).

        Raises:
            ConfigError: a non-finite or misshaped value.
        """
        p = np.asarray(pos_table, dtype=float).reshape(-1)
        v = np.asarray(vel_table, dtype=float).reshape(-1)
        if p.size not in (2, 3) or v.size not in (2, 3):
            raise ConfigError("set_puck: pos_table and vel_table take 2 or 3 values")
        pos = np.array([p[0], p[1], p[2] if p.size == 3 else 0.0])
        vel = np.array([v[0], v[1], v[2] if v.size == 3 else float(spin)])
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
            raise ConfigError("set_puck: values must be finite")
        self._place_puck(pos, vel)

    def _place_puck(self, pos: np.ndarray, vel: np.ndarray) -> None:
        self.data.qpos[self._puck_q] = pos
        self.data.qvel[self._puck_v] = vel
        self._fresh_level = 0

    def check_state(self, robot: str) -> RobotCheckState:
        """What the referee checks of ``robot`` now (copies)."""
        c = self._check_states()[robot]
        return RobotCheckState(q=c.q.copy(), dq=c.dq.copy(), ee_pos_base=c.ee_pos_base.copy(),
                               wrist_pos_base=c.wrist_pos_base.copy(),
                               elbow_pos_base=c.elbow_pos_base.copy())

    def desired(self, robot: str) -> tuple[np.ndarray, np.ndarray]:
        """The low-level controller's desired (q, dq) of ``robot`` now (copies)."""
        return self._ctl.desired(self._robot_no[robot], self.t)
