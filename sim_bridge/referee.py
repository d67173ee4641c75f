"""The referee of the sim bridge: goals, faults, resets, penalties, episode ends.

The referee is a pure function of what it is shown: once per 20 ms agent step the
sim calls :meth:`Referee.update` with the puck state (table frame) and each
robot's checked state (its own base frame); the referee returns the events of
that step and keeps the score in :attr:`Referee.status`. It never reads a clock
and never raises inside :meth:`Referee.update`.

Rules (the challenge's, numbers in params/referee.yaml and params/robot.yaml):

* **Goal**: the puck *centre* crosses a goal line x = +-x_rim inside the goal mouth
  |y| <= goal_half_width. The crossing point is interpolated between the last
  sample in the field and the first one behind the line, so a puck that is
  already deep in the goal pocket still counts where it went in; a puck first
  seen behind a line (no crossing observed) is not a goal but off the table. x > +x_rim is a
  goal for iiwa_1 (ours), x < -x_rim one for iiwa_2. In a match the conceding
  robot's half gets the puck: restart at (-+restart_x_abs, restart_y), both
  robots home.
* **Fault** (match only): the puck stays on one half (sign of x) for more than
  ``fault_time`` and is at |x| >= side_x_min at that moment. The fault is that
  half's robot's; the puck restarts on the other half, robots home. Every
  ``faults_per_point``-th fault of a robot gives the other robot a point
  (a ``fault_point`` event whose side is the robot that *receives* the point).
* **Stuck in the middle** (match only): |x| < side_x_min and |vx| < middle_vx_max
  for ``middle_time`` -> ``puck_reset`` on the half that got the last restart
  (the match start half at first), robots home. A puck that leaves the table
  any other way (beyond a rim outside the mouth, non-finite state) is reset too.
* After a restart event the puck rules pause until the puck is seen within
  ``restart_tolerance`` of the restart point or ``restart_timeout`` has passed.
* **Penalties**, per robot, per chunk of ``chunk_steps`` steps, each type at most
  once per chunk: ee_position, wrist_elbow, joint_position, joint_velocity are
  charged at the first violating step (a non-finite value counts as a
  violation); compute_time is charged when the chunk closes, from the max and
  mean of the times given to :meth:`Referee.record_compute_time` in it. A chunk
  closes every ``chunk_steps`` steps and at the episode / match end.
* **Episodes** (hit, defend, prepare) last ``episode_steps``. Success at the end:
  hit = iiwa_1 scored (the episode ends at the goal); defend = puck in
  success_x_min < x <= success_x_max with vx < success_vx_max; prepare = the same
  and |y| < prepare_y_abs_max. Any goal or a puck leaving the table ends an
  episode. With ``early_end`` the challenge's early ends apply too: hit ends when
  the puck comes back from the opponent's half (x > 0, vx < 0); defend when the
  puck is back on the opponent's half moving away (x > 0, vx > 0) or slower than
  ``defend_stop_speed``; prepare when the puck crosses to x > 0. Success is then
  judged on that step's state.
* **Match**: ``match_steps`` steps; the winner has the higher score and a
  penalty sum <= winner_penalty_max (else a draw).
"""

from __future__ import annotations

import math
import operator
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from airli_ros.core.errors import ConfigError
from airli_ros.core.geometry import RobotParams, TableGeometry
from airli_ros.core.params import load_section, param

__all__ = [
    "TASKS",
    "EPISODE_TASKS",
    "ROBOTS",
    "PENALTY_TYPES",
    "RefereeConfig",
    "load_referee_config",
    "RobotCheckState",
    "GameEvent",
    "GameStatusData",
    "constraint_violations",
    "compute_time_penalty",
    "Referee",
]

TASKS = ("hit", "defend", "prepare", "match")
EPISODE_TASKS = ("hit", "defend", "prepare")
ROBOTS = ("iiwa_1", "iiwa_2")
PENALTY_TYPES = ("ee_position", "wrist_elbow", "joint_position", "joint_velocity", "compute_time")

_F64 = np.dtype(np.float64)
_OTHER = {"iiwa_1": "iiwa_2", "iiwa_2": "iiwa_1"}
# Sign of x of each robot's half in the table frame.
_HALF_SIGN = {"iiwa_1": -1.0, "iiwa_2": 1.0}


@dataclass(frozen=True)
class RefereeConfig:
    """Rule numbers of the referee (params/referee.yaml, section ``referee``)."""

    agent_dt: float = param(0.02, unit="s", lo=1e-4, hi=1.0, doc="one agent step")
    chunk_steps: int = param(500, unit="steps", lo=1, hi=1e7, doc="penalty chunk length")
    episode_steps: int = param(500, unit="steps", lo=1, hi=1e7, doc="hit/defend/prepare length")
    match_steps: int = param(45000, unit="steps", lo=1, hi=1e8, doc="match length")
    fault_time: float = param(15.0, unit="s", lo=0.0, hi=1e4, doc="longest stay on one half")
    side_x_min: float = param(0.15, unit="m", lo=0.0, hi=1.0, doc="|x| of the middle band")
    faults_per_point: int = param(3, lo=1, hi=100, doc="faults that give the opponent a point")
    middle_vx_max: float = param(0.025, unit="m/s", lo=0.0, hi=10.0, doc="stuck |vx| bound")
    middle_time: float = param(0.0, unit="s", lo=0.0, hi=1e3, doc="stuck time before a reset")
    winner_penalty_max: float = param(135.0, unit="points", lo=0.0, hi=1e6)
    ee_position_points: float = param(3.0, unit="points", lo=0.0, hi=100.0)
    wrist_elbow_points: float = param(3.0, unit="points", lo=0.0, hi=100.0)
    joint_position_points: float = param(2.0, unit="points", lo=0.0, hi=100.0)
    joint_velocity_points: float = param(1.0, unit="points", lo=0.0, hi=100.0)
    compute_major_max: float = param(0.2, unit="s", lo=0.0, hi=100.0)
    compute_mean_max: float = param(0.02, unit="s", lo=0.0, hi=100.0)
    compute_middle_max: float = param(0.1, unit="s", lo=0.0, hi=100.0)
    compute_minor_max: float = param(0.02, unit="s", lo=0.0, hi=100.0)
    compute_major_points: float = param(2.0, unit="points", lo=0.0, hi=100.0)
    compute_middle_points: float = param(1.0, unit="points", lo=0.0, hi=100.0)
    compute_minor_points: float = param(0.5, unit="points", lo=0.0, hi=100.0)
    restart_x_abs: float = param(0.5, unit="m", lo=0.0, hi=2.0, doc="|x| of the restart point")
    restart_y: float = param(0.0, unit="m", lo=-1.0, hi=1.0, doc="y of the restart point")
    restart_tolerance: float = param(0.05, unit="m", lo=0.0, hi=1.0)
    restart_timeout: float = param(1.0, unit="s", lo=0.0, hi=100.0)
    success_x_min: float = param(-0.8, unit="m", lo=-2.0, hi=2.0)
    success_x_max: float = param(-0.2, unit="m", lo=-2.0, hi=2.0)
    success_vx_max: float = param(0.1, unit="m/s", lo=-10.0, hi=10.0)
    prepare_y_abs_max: float = param(0.39105, unit="m", lo=0.0, hi=2.0)
    early_end: bool = param(True, doc="the challenge's early episode ends")
    defend_stop_speed: float = param(0.1, unit="m/s", lo=0.0, hi=10.0)

    def validate(self) -> None:
        """Check relations between fields.

        Raises:
            ConfigError: a range is empty or the compute-time levels are out of order.
        """
        if self.success_x_min >= self.success_x_max:
            raise ConfigError(
                f"referee.success_x_min ({self.success_x_min}) must be below "
                f"success_x_max ({self.success_x_max})"
            )
        if not self.compute_minor_max <= self.compute_middle_max <= self.compute_major_max:
            raise ConfigError(
                "referee: need compute_minor_max <= compute_middle_max <= compute_major_max, got "
                f"{self.compute_minor_max}, {self.compute_middle_max}, {self.compute_major_max}"
            )
        if self.restart_x_abs < self.side_x_min:
            raise ConfigError(
                f"referee.restart_x_abs ({self.restart_x_abs}) must be at least side_x_min "
                f"({self.side_x_min}), else a restarted puck is at once 'in the middle'"
            )

    def points_of(self, kind: str) -> float:
        """[points] penalty of a constraint type (not compute_time, which has levels)."""
        return {
            "ee_position": self.ee_position_points,
            "wrist_elbow": self.wrist_elbow_points,
            "joint_position": self.joint_position_points,
            "joint_velocity": self.joint_velocity_points,
        }[kind]


def load_referee_config(path: str | Path = "referee") -> RefereeConfig:
    """Load :class:`RefereeConfig` from the ``referee`` section of params/referee.yaml."""
    return load_section(RefereeConfig, path, "referee")


@dataclass(frozen=True)
class RobotCheckState:
    """What the referee checks, per robot, once per 20 ms agent step."""

    q: np.ndarray               # (7,) [rad] observed joint positions
    dq: np.ndarray              # (7,) [rad/s] observed (filtered) joint velocities
    ee_pos_base: np.ndarray     # (3,) [m] universal joint, own base frame
    wrist_pos_base: np.ndarray  # (3,) [m] link 7 origin, own base frame
    elbow_pos_base: np.ndarray  # (3,) [m] link 4 origin, own base frame


@dataclass(frozen=True)
class GameEvent:
    """Something the referee decided; the sim acts on ``restart_puck_table``/``robots_home``."""

    kind: str     # "goal" | "fault" | "fault_point" | "puck_reset" | "penalty" | "episode_end"
    side: str     # robot the event is about ("iiwa_1"/"iiwa_2"; for "goal": the scorer), or ""
    t: float      # [s] sim time
    detail: str = ""          # e.g. penalty type "ee_position", or reason text
    points: float = 0.0       # penalty points, or 1 for goal/fault_point
    # where the sim must place the puck at rest
    restart_puck_table: tuple[float, float] | None = None
    robots_home: bool = False # sim must send both robots back home (goal, fault)


@dataclass
class GameStatusData:
    """The score board (a copy; changing it does not change the referee)."""

    task: str
    state: str                                   # "playing" | "done"
    step: int                                    # agent steps since reset
    score: dict[str, int]
    faults: dict[str, int]
    penalty: dict[str, float]                    # robot -> penalty sum [points]
    penalty_by_type: dict[str, dict[str, float]]  # robot -> type -> points
    violations: dict[str, dict[str, int]]        # robot -> type -> count of steps violating
    last_event: str
    success: bool | None                         # episode tasks only, set at the end


def _vector(value: object, n: int) -> np.ndarray:
    """``value`` as a float (n,) array; NaNs where it cannot be one (counts as violating)."""
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return np.full(n, np.nan)
    if arr.shape != (n,):
        return np.full(n, np.nan)
    return arr


@dataclass(frozen=True)
class _Limits:
    """The constraint bounds of :func:`constraint_violations`, as Python floats."""

    ee_x_min: float
    ee_y_abs_max: float
    ee_z: float
    ee_z_tol: float
    link_z_min: float
    q_max: tuple[float, ...]    # (7,) [rad] limit_fraction * q_max
    dq_max: tuple[float, ...]   # (7,) [rad/s] limit_fraction * dq_max

    @classmethod
    def of(cls, robot: RobotParams) -> _Limits:
        return cls(
            ee_x_min=float(robot.ee_x_min_base),
            ee_y_abs_max=float(robot.ee_y_abs_max_base),
            ee_z=float(robot.ee_z_base),
            ee_z_tol=float(robot.ee_z_tol),
            link_z_min=float(robot.link_z_min_base),
            q_max=tuple((robot.limit_fraction * robot.q_max).tolist()),
            dq_max=tuple((robot.limit_fraction * robot.dq_max).tolist()),
        )


def _floats(value: object, n: int) -> list[float]:
    """``value`` as n Python floats (NaNs where it cannot be an (n,) vector)."""
    if type(value) is np.ndarray and value.shape == (n,) and value.dtype is _F64:
        return value.tolist()  # the sim's own arrays: skip the conversions
    return _vector(value, n).tolist()


def _within(values: list[float], bounds: tuple[float, ...]) -> bool:
    """|v| <= bound for every entry (False on NaN)."""
    return all(map(operator.le, map(abs, values), bounds))


def _violations(state: RobotCheckState, lim: _Limits) -> tuple[str, ...]:
    ee_x, ee_y, ee_z = _floats(state.ee_pos_base, 3)
    wrist_z = _floats(state.wrist_pos_base, 3)[2]
    elbow_z = _floats(state.elbow_pos_base, 3)[2]
    out = []
    if not (ee_x >= lim.ee_x_min and abs(ee_y) <= lim.ee_y_abs_max
            and abs(ee_z - lim.ee_z) <= lim.ee_z_tol):
        out.append("ee_position")
    if not (wrist_z >= lim.link_z_min and elbow_z >= lim.link_z_min):
        out.append("wrist_elbow")
    if not _within(_floats(state.q, 7), lim.q_max):
        out.append("joint_position")
    if not _within(_floats(state.dq, 7), lim.dq_max):
        out.append("joint_velocity")
    return tuple(out)


def constraint_violations(state: RobotCheckState, robot: RobotParams) -> tuple[str, ...]:
    """The constraint types ``state`` violates, in :data:`PENALTY_TYPES` order.

    Bounds are inclusive (a value on the bound is allowed); a non-finite or
    misshaped value violates. The checks are written as ``not (allowed)`` so
    that NaN fails them.

    Args:
        state: one robot's checked state (its own base frame).
        robot: limits and the EE box.

    Returns:
        A subset of ("ee_position", "wrist_elbow", "joint_position", "joint_velocity").
    """
    return _violations(state, _Limits.of(robot))


def describe_violation(state: RobotCheckState, robot: RobotParams, kind: str) -> str:
    """What of ``state`` breaks the ``kind`` constraint, in words (for a log line)."""
    lim = _Limits.of(robot)
    ee = _vector(state.ee_pos_base, 3)
    if kind == "ee_position":
        return (f"EE at ({ee[0]:.3f}, {ee[1]:.3f}, {ee[2]:.3f}) m: x >= {lim.ee_x_min:.3f}, "
                f"|y| <= {lim.ee_y_abs_max:.3f}, |z - {lim.ee_z:.3f}| <= {lim.ee_z_tol:.3f}")
    if kind == "wrist_elbow":
        wz, ez = _vector(state.wrist_pos_base, 3)[2], _vector(state.elbow_pos_base, 3)[2]
        return f"wrist z {wz:.3f} m, elbow z {ez:.3f} m: both >= {lim.link_z_min:.3f}"
    if kind in ("joint_position", "joint_velocity"):
        values = _vector(state.q if kind == "joint_position" else state.dq, 7)
        bounds = np.array(lim.q_max if kind == "joint_position" else lim.dq_max)
        bad = [i for i in range(7) if not abs(values[i]) <= bounds[i]]
        unit = "rad" if kind == "joint_position" else "rad/s"
        return ", ".join(f"joint {i + 1} {values[i]:+.3f} {unit} (limit {bounds[i]:.3f})"
                         for i in bad)
    return kind


def compute_time_penalty(times_s: Sequence[float], config: RefereeConfig) -> float:
    """[points] compute-time penalty of one chunk from the agent's compute times [s].

    Major if max > compute_major_max or mean > compute_mean_max, else middle if
    max > compute_middle_max, else minor if max > compute_minor_max, else 0.
    No recorded time means no penalty.
    """
    if len(times_s) == 0:
        return 0.0
    arr = np.asarray(times_s, dtype=float)
    worst = float(np.max(arr))
    mean = float(np.mean(arr))
    if worst > config.compute_major_max or mean > config.compute_mean_max:
        return config.compute_major_points
    if worst > config.compute_middle_max:
        return config.compute_middle_points
    if worst > config.compute_minor_max:
        return config.compute_minor_points
    return 0.0


@dataclass
class _Restart:
    """A restart the referee waits for: puck rules pause until it happened."""

    point: np.ndarray
    deadline: float


@dataclass
class _MatchState:
    side: str | None = None            # half the puck is on now
    side_since: float = 0.0            # [s] first sample on that half
    middle_since: float | None = None  # [s] first sample stuck in the middle
    restart_side: str | None = None    # half that got the last restart (start half at first)
    restart: _Restart | None = None


@dataclass
class _Board:
    score: dict[str, int] = field(default_factory=lambda: {r: 0 for r in ROBOTS})
    faults: dict[str, int] = field(default_factory=lambda: {r: 0 for r in ROBOTS})
    penalty_by_type: dict[str, dict[str, float]] = field(
        default_factory=lambda: {r: {k: 0.0 for k in PENALTY_TYPES} for r in ROBOTS}
    )
    violations: dict[str, dict[str, int]] = field(
        default_factory=lambda: {r: {k: 0 for k in PENALTY_TYPES} for r in ROBOTS}
    )


class Referee:
    """Judges a task from the states the sim shows it, once per agent step.

    Args:
        config: the rule numbers.
        table: table geometry (goal lines, mouth, rims).
        robot: constraint values (EE box, wrist/elbow height, joint limits).
    """

    def __init__(self, config: RefereeConfig, table: TableGeometry, robot: RobotParams) -> None:
        self.config = config
        self.table = table
        self.robot = robot
        self._limits = _Limits.of(robot)
        # Half a step of slack, so "more than 15 s" on a 20 ms grid is robust to rounding.
        self._half_step = 0.5 * config.agent_dt
        self.reset("match")

    # ------------------------------------------------------------------ set-up
    def reset(self, task: str, t: float = 0.0) -> None:
        """Start judging ``task`` from sim time ``t`` with a clean board.

        Raises:
            ConfigError: ``task`` is not one of :data:`TASKS`.
        """
        if task not in TASKS:
            raise ConfigError(f"unknown task {task!r}; use one of {', '.join(TASKS)}")
        self._task = task
        self._t0 = float(t)
        self._steps = self.config.match_steps if task == "match" else self.config.episode_steps
        self._state = "playing"
        self._step = 0
        self._chunk_start = 0
        self._board = _Board()
        self._charged: dict[str, set[str]] = {r: set() for r in ROBOTS}
        self._compute_times: dict[str, list[float]] = {r: [] for r in ROBOTS}
        self._last_event = ""
        self._success: bool | None = None
        self._prev_puck: np.ndarray | None = None
        self._match = _MatchState()

    def record_compute_time(self, robot: str, seconds: float) -> None:
        """Record one agent step's compute time [s] of ``robot`` for the current chunk.

        Unknown robots and non-finite or negative times are ignored.
        """
        if robot not in ROBOTS or self._state == "done":
            return
        s = float(seconds)
        if not math.isfinite(s) or s < 0.0:
            return
        self._compute_times[robot].append(s)
        if s > self.config.compute_minor_max:
            self._board.violations[robot]["compute_time"] += 1

    # ------------------------------------------------------------------- loop
    def update(
        self,
        t: float,
        puck_pos_table: np.ndarray,
        puck_vel_table: np.ndarray,
        robots: Mapping[str, RobotCheckState],
    ) -> list[GameEvent]:
        """Judge one agent step; returns its events (empty once the task is done).

        Args:
            t: [s] sim time of the samples.
            puck_pos_table: (2,) or (3,) puck x, y [m] (yaw ignored), table frame.
            puck_vel_table: (2,) or (3,) puck vx, vy [m/s] (yaw rate ignored).
            robots: checked state per robot name; missing robots are not checked.
        """
        if self._state == "done":
            return []
        events: list[GameEvent] = []
        t = float(t)
        self._step += 1
        self._check_robots(t, robots, events)
        p = _planar(puck_pos_table)
        v = _planar(puck_vel_table)
        if self._task == "match":
            self._match_rules(t, p, v, events)
        else:
            self._episode_rules(t, p, v, events)
        if self._state == "playing":
            if self._step - self._chunk_start >= self.config.chunk_steps:
                self._close_chunk(t, events)
            if self._step >= self._steps:
                self._finish(t, p, v, "time", events)
        self._prev_puck = p if _finite(p) else None
        if events:
            e = events[-1]
            self._last_event = f"{e.kind} {e.side} {e.detail}".strip()
        return events

    @property
    def status(self) -> GameStatusData:
        """A copy of the score board."""
        b = self._board
        return GameStatusData(
            task=self._task,
            state=self._state,
            step=self._step,
            score=dict(b.score),
            faults=dict(b.faults),
            penalty={r: float(sum(b.penalty_by_type[r].values())) for r in ROBOTS},
            penalty_by_type={r: dict(b.penalty_by_type[r]) for r in ROBOTS},
            violations={r: dict(b.violations[r]) for r in ROBOTS},
            last_event=self._last_event,
            success=self._success,
        )

    @property
    def winner(self) -> str:
        """Match winner so far: the higher score with penalty <= winner_penalty_max, else ""."""
        b = self._board
        pen = {r: sum(b.penalty_by_type[r].values()) for r in ROBOTS}
        a, o = ROBOTS
        for first, second in ((a, o), (o, a)):
            if b.score[first] > b.score[second] and pen[first] <= self.config.winner_penalty_max:
                return first
        return ""

    # -------------------------------------------------------------- penalties
    def _check_robots(
        self, t: float, robots: Mapping[str, RobotCheckState], events: list[GameEvent]
    ) -> None:
        for name, state in robots.items():
            if name not in ROBOTS:
                continue
            for kind in _violations(state, self._limits):
                self._board.violations[name][kind] += 1
                if kind in self._charged[name]:
                    continue
                self._charged[name].add(kind)
                self._charge(name, kind, self.config.points_of(kind), t, events)

    def _charge(
        self, robot: str, kind: str, points: float, t: float, events: list[GameEvent]
    ) -> None:
        self._board.penalty_by_type[robot][kind] += points
        events.append(GameEvent("penalty", robot, t, detail=kind, points=points))

    def _close_chunk(self, t: float, events: list[GameEvent]) -> None:
        for robot in ROBOTS:
            points = compute_time_penalty(self._compute_times[robot], self.config)
            if points > 0.0:
                self._charge(robot, "compute_time", points, t, events)
            self._compute_times[robot] = []
            self._charged[robot] = set()
        self._chunk_start = self._step

    # ------------------------------------------------------------ puck rules
    def _goal_scorer(self, p: np.ndarray) -> str | None:
        """The robot that scores with the puck centre at ``p``, or None."""
        line = self.table.x_rim
        if abs(p[0]) <= line:
            return None
        prev = self._prev_puck
        if prev is None or abs(prev[0]) > line:
            return None  # no crossing seen: the puck was already behind the line
        y_cross = p[1]
        if np.sign(prev[0]) == np.sign(p[0]):
            s = (line - abs(prev[0])) / (abs(p[0]) - abs(prev[0]))
            y_cross = prev[1] + s * (p[1] - prev[1])
        if abs(y_cross) > self.table.goal_half_width:
            return None
        return "iiwa_1" if p[0] > 0.0 else "iiwa_2"

    def _off_table(self, p: np.ndarray) -> bool:
        return not (abs(p[0]) <= self.table.x_rim and abs(p[1]) <= self.table.y_rim)

    def _restart_point(self, robot: str) -> tuple[float, float]:
        return (_HALF_SIGN[robot] * self.config.restart_x_abs, self.config.restart_y)

    def _restart(self, robot: str, t: float) -> tuple[float, float]:
        point = self._restart_point(robot)
        m = self._match
        m.restart_side = robot
        m.restart = _Restart(np.asarray(point), t + self.config.restart_timeout)
        m.side = None
        m.middle_since = None
        return point

    def _match_rules(self, t: float, p: np.ndarray, v: np.ndarray, events: list[GameEvent]) -> None:
        m = self._match
        finite = _finite(p) and _finite(v)
        if m.restart is not None:
            gap = float(np.linalg.norm(p - m.restart.point)) if finite else math.inf
            near = gap <= self.config.restart_tolerance
            if not (near or t >= m.restart.deadline - self._half_step):
                return
            m.restart = None
        if m.restart_side is None:
            m.restart_side = "iiwa_2" if finite and p[0] > 0.0 else "iiwa_1"
        if not finite:
            self._puck_reset(t, "puck state not finite", events)
            return
        scorer = self._goal_scorer(p)
        if scorer is not None:
            self._board.score[scorer] += 1
            point = self._restart(_OTHER[scorer], t)
            events.append(GameEvent("goal", scorer, t, detail=f"goal by {scorer}", points=1.0,
                                    restart_puck_table=point, robots_home=True))
            return
        if self._off_table(p):
            self._puck_reset(t, "puck left the table", events)
            return
        side = "iiwa_1" if p[0] < 0.0 else ("iiwa_2" if p[0] > 0.0 else m.side)
        if side != m.side:
            m.side = side
            m.side_since = t
        if (
            m.side is not None
            and t - m.side_since > self.config.fault_time + self._half_step
            and abs(p[0]) >= self.config.side_x_min
        ):
            self._fault(m.side, t, events)
            return
        if abs(p[0]) < self.config.side_x_min and abs(v[0]) < self.config.middle_vx_max:
            if m.middle_since is None:
                m.middle_since = t
            if t - m.middle_since >= self.config.middle_time - self._half_step:
                self._puck_reset(t, "puck stuck in the middle", events)
        else:
            m.middle_since = None

    def _fault(self, robot: str, t: float, events: list[GameEvent]) -> None:
        b = self._board
        b.faults[robot] += 1
        point = self._restart(_OTHER[robot], t)
        events.append(GameEvent(
            "fault", robot, t,
            detail=f"puck on {robot}'s half for more than {self.config.fault_time:g} s",
            restart_puck_table=point, robots_home=True))
        if b.faults[robot] % self.config.faults_per_point == 0:
            other = _OTHER[robot]
            b.score[other] += 1
            events.append(GameEvent("fault_point", other, t,
                                    detail=f"fault {b.faults[robot]} of {robot}", points=1.0))

    def _puck_reset(self, t: float, reason: str, events: list[GameEvent]) -> None:
        robot = self._match.restart_side or "iiwa_1"
        point = self._restart(robot, t)
        events.append(GameEvent("puck_reset", "", t, detail=reason,
                                restart_puck_table=point, robots_home=True))

    # ---------------------------------------------------------- episode rules
    def _episode_rules(
        self, t: float, p: np.ndarray, v: np.ndarray, events: list[GameEvent]
    ) -> None:
        if not (_finite(p) and _finite(v)):
            self._end(t, False, "puck state not finite", events)
            return
        scorer = self._goal_scorer(p)
        if scorer is not None:
            self._board.score[scorer] += 1
            events.append(GameEvent("goal", scorer, t, detail=f"goal by {scorer}", points=1.0))
            self._finish(t, p, v, f"goal by {scorer}", events, scorer=scorer)
            return
        if self._off_table(p):
            self._end(t, False, "puck left the table", events)
            return
        if not self.config.early_end:
            return
        reason = ""
        if self._task == "hit" and p[0] > 0.0 and v[0] < 0.0:
            reason = "puck came back from the opponent's half"
        elif self._task == "defend" and p[0] > 0.0 and v[0] > 0.0:
            reason = "puck went back to the opponent's half"
        elif self._task == "defend" and float(np.linalg.norm(v)) < self.config.defend_stop_speed:
            reason = "puck stopped"
        elif self._task == "prepare" and p[0] > 0.0:
            reason = "puck left our half"
        if reason:
            self._finish(t, p, v, reason, events)

    def end_state_success(self, p: np.ndarray, v: np.ndarray) -> bool:
        """Defend / prepare success of a final puck state (table frame); False for hit/match."""
        c = self.config
        in_zone = c.success_x_min < p[0] <= c.success_x_max and v[0] < c.success_vx_max
        if self._task == "defend":
            return bool(in_zone)
        if self._task == "prepare":
            return bool(in_zone and abs(p[1]) < c.prepare_y_abs_max)
        return False

    def _finish(
        self, t: float, p: np.ndarray, v: np.ndarray, reason: str, events: list[GameEvent],
        scorer: str | None = None,
    ) -> None:
        if self._task == "match":
            self._state = "done"
            if self._step > self._chunk_start:
                self._close_chunk(t, events)
            w = self.winner
            events.append(GameEvent("episode_end", w, t, detail=f"winner {w}" if w else "draw"))
            return
        if self._task == "hit":
            success = scorer == "iiwa_1"
        else:
            success = self.end_state_success(p, v)
        self._end(t, success, reason, events)

    def _end(self, t: float, success: bool, reason: str, events: list[GameEvent]) -> None:
        self._state = "done"
        self._success = bool(success)
        if self._step > self._chunk_start:
            self._close_chunk(t, events)
        verdict = "success" if success else "failure"
        events.append(GameEvent("episode_end", "", t, detail=f"{verdict}: {reason}"))


def _finite(a: np.ndarray) -> bool:
    """Every entry of the small vector ``a`` is finite (floats: no numpy reduction)."""
    return all(map(math.isfinite, a.tolist()))


def _planar(value: object) -> np.ndarray:
    """The first two components of a puck vector as floats; NaNs if it has fewer."""
    if type(value) is np.ndarray and value.ndim == 1 and value.dtype is _F64 and value.size >= 2:
        return value[:2].copy()  # the sim's own arrays: skip the conversions
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return np.full(2, np.nan)
    if arr.size < 2:
        return np.full(2, np.nan)
    return arr[:2].copy()
