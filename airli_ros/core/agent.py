"""The whole airli pipeline in one process: ``Agent.step(obs, t) -> command``.

Estimator -> behaviour modes -> contact planner -> mallet MPC -> joint QP, built by
:func:`build_stack` from the same params the nodes use, so the in-process agent
and the node graph run the same core objects (each node wraps one stage).
Frames: our base frame throughout (table centre at x = 1.51 m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from airli_ros.core.contact import ContactPlan, ModalContactPlanner
from airli_ros.core.geometry import RobotParams, TableGeometry, load_robot, load_table
from airli_ros.core.joint_qp import JointCommandOut, JointQpConfig, JointQpController
from airli_ros.core.kinematics import IiwaKinematics
from airli_ros.core.modes import Mode, ModeDecision, ModeInput, ModeSelector, load_mode_config
from airli_ros.core.params import load_section, param
from airli_ros.core.puck_dynamics import MalletState, PuckModel
from airli_ros.core.puck_ekf import Belief, PuckEKF, load_estimator_config
from airli_ros.core.vpsto import ContactTarget, MalletMPC, MpcConfig, MpcResult

__all__ = ["TASKS", "AgentConfig", "shoot_allowed", "pull_used", "opponent_used", "task_mode", "strikes", "Stack", "build_stack", "build_mallet_mpc", "build_joint_qp", "rest_point",
           "AgentObs", "AgentStep", "Agent", "AgentPlayer", "load_agent_config", "make_puck_model",
           "mallet_state"]


TASKS = ("hit", "defend", "prepare", "match")
"""Values of a task hint (:meth:`Agent.set_task`, the nodes' ``task`` parameter): the referee's tasks."""


@dataclass(frozen=True)
class AgentConfig:
    """Pipeline-level choices (params/agent.yaml)."""

    puck_model: str = param("auto", choices=("auto", "learned", "physics"))
    home_xy: tuple[float, ...] = param((0.65, 0.0), unit="m", length=2, lo=-3, hi=3)
    defend_rest_xy: tuple[float, ...] = param((0.70, 0.0), unit="m", length=2, lo=-3, hi=3)
    use_shooting_model: bool = param(True)
    shoot_in_defend: bool = param(False, doc="defend task: SHOOT plans (False: a SHOOT mode goes home)")
    shoot_in_prepare: bool = param(False, doc="prepare task: SHOOT plans (False: a SHOOT mode goes home)")
    prepare_in_defend: bool = param(True, doc="defend task: PREPARE plans (False: a PREPARE mode goes home)")
    prepare_for_shoot: bool = param(True, doc="prepare task: a SHOOT mode that may not shoot plans PREPARE "
                                              "(False: it goes home)")
    defend_for_shoot: bool = param(True, doc="defend task: a SHOOT mode that may not shoot plans DEFEND while "
                                             "the puck slides toward our end (False: it goes home)")
    defend_for_shoot_vx: float = param(0.05, unit="m/s", lo=0.0, hi=5.0,
                                       doc="... faster than this (puck vx < -this)")
    opponent_ignored_in: tuple[str, ...] = param(
        ("hit",), doc="tasks whose far robot is not fed to the shot planner (contact.yaml opponent)")
    pull_in: tuple[str, ...] = param(("hit",), doc="tasks in which SHOOT first pulls a deep puck (contact.yaml pull)")
    planner_max_substep: float = param(0.08, unit="s", lo=1e-4, hi=0.1,
                                       doc="sub-step of the contact planners' own puck model")


def load_agent_config(path: str | Path = "agent") -> AgentConfig:
    return load_section(AgentConfig, path)


def shoot_allowed(config: AgentConfig, task: str | None) -> bool:
    """Whether SHOOT plans are made in ``task`` (the agent and the mode selector node ask this).

    In the defend and prepare tasks a shot fails the task (the puck must end in our
    half), so they shoot only when ``shoot_in_defend`` / ``shoot_in_prepare`` say so.
    """
    return {"defend": config.shoot_in_defend, "prepare": config.shoot_in_prepare}.get(task or "", True)


def pull_used(config: AgentConfig, task: str | None) -> bool:
    """Whether SHOOT pulls a deep puck toward the hit-region centre first in ``task``
    (contact.yaml ``pull``; the agent and the contact planner node ask this).

    In the hit task (the puck starts still or slow, 10 s to score) it scores deep
    starts that a slow deep shot loses to the figure eight; in a match against the
    baseline agent it loses goals (NOTES.md), so only tasks in ``pull_in`` pull.
    """
    return (task or "") in config.pull_in


def opponent_used(config: AgentConfig, task: str | None) -> bool:
    """Whether shots aim past the opponent's mallet in ``task`` (the agent and the node ask this).

    The shot planner's opponent model (contact.yaml ``opponent``) extrapolates the
    mallet on a straight line. Against the hit task's figure eight it loses shots
    (NOTES.md), so that task is in ``opponent_ignored_in``; a match (or no task)
    uses it when contact.yaml enables it.
    """
    return (task or "") not in config.opponent_ignored_in


def strikes(mode: Mode) -> bool:
    """Whether a contact of ``mode`` is a strike (held to the end and followed through).

    SHOOT and DEFEND strike; PREPARE pushes a slow puck, which a follow-through would
    push on (the agent and the mallet MPC node ask this).
    """
    return mode in (Mode.SHOOT, Mode.DEFEND)


def task_mode(config: AgentConfig, task: str | None, mode: Mode, puck_vx: float = math.nan) -> Mode:
    """The mode the contact planner plans for in ``task`` (the agent and the node ask this).

    A SHOOT the task does not allow (:func:`shoot_allowed`), and a PREPARE in the defend
    task unless ``prepare_in_defend``, go HOME: once the puck is stopped in our half a
    defend episode is won by leaving it there. In the prepare task a SHOOT that is not
    allowed plans PREPARE instead (``prepare_for_shoot``): the selector's hit region is
    wider than the task's success box, and the prepare planner leaves alone a puck that
    comes to rest inside that box. In the defend task a SHOOT whose puck still slides
    toward our end (``puck_vx`` [m/s], base frame, below ``-defend_for_shoot_vx``) plans
    DEFEND (``defend_for_shoot``): left alone, a slow puck drifts past the task's box.
    """
    if mode == Mode.SHOOT and not shoot_allowed(config, task):
        if task == "prepare" and config.prepare_for_shoot:
            return Mode.PREPARE
        if task == "defend" and config.defend_for_shoot and puck_vx < -config.defend_for_shoot_vx:
            return Mode.DEFEND
        return Mode.HOME
    if mode == Mode.PREPARE and task == "defend" and not config.prepare_in_defend:
        return Mode.HOME
    return mode


def make_puck_model(kind: str, table: TableGeometry) -> PuckModel:
    """The estimator's puck model: the learned fit or the physics baseline."""
    from airli_ros.core.puck_dynamics import load_puck_model

    return load_puck_model(kind, table)


@dataclass
class Stack:
    """The core objects of one robot's pipeline."""

    config: AgentConfig
    table: TableGeometry
    robot: RobotParams
    kin: IiwaKinematics
    model: PuckModel
    ekf: PuckEKF
    selector: ModeSelector
    planner: ModalContactPlanner
    mpc: MalletMPC
    qp: JointQpController


def build_contact_planner(cfg: AgentConfig, model: PuckModel, table: TableGeometry,
                          robot: RobotParams, kinematics: IiwaKinematics | None = None
                          ) -> ModalContactPlanner:
    """The SHOOT/DEFEND/PREPARE contact planners (shared by the agent and the node).

    The planners get their own copy of a piecewise-linear ``model`` with the sub-step
    ``cfg.planner_max_substep`` (the free flow is exact for any sub-step and contacts are
    located by their time of impact, so a longer one only saves time); the estimator
    keeps ``model`` as it is.
    """
    from dataclasses import replace

    from airli_ros.core.puck_dynamics import PiecewiseLinearPuckModel
    from airli_ros.core.shooting import ShootingPlanner, load_shooting_params, make_speed_bound

    if isinstance(model, PiecewiseLinearPuckModel) and cfg.planner_max_substep > model.settings.max_substep:
        model = PiecewiseLinearPuckModel(model.table, model.modes,
                                         replace(model.settings, max_substep=cfg.planner_max_substep))

    shoot_params = load_shooting_params()
    speed = make_speed_bound(shoot_params)
    shooter = ShootingPlanner.from_params(shoot_params) if cfg.use_shooting_model else None
    return ModalContactPlanner.from_params(model, speed, shooter, table=table, robot=robot,
                                           kinematics=kinematics)


def build_stack(config: AgentConfig | None = None, *, seed: int = 0) -> Stack:
    """Build every stage from params/ (raises ConfigError/ModelError with what to fix)."""
    cfg = config if config is not None else load_agent_config()
    table = load_table()
    robot = load_robot()
    kin = IiwaKinematics(robot)
    model = make_puck_model(cfg.puck_model, table)
    ekf = PuckEKF(load_estimator_config(), model, table)
    selector = ModeSelector(load_mode_config(), table)
    planner = build_contact_planner(cfg, model, table, robot, kin)
    mpc = build_mallet_mpc(table, robot, seed=seed)
    qp = build_joint_qp(kin)
    return Stack(cfg, table, robot, kin, model, ekf, selector, planner, mpc, qp)


def build_mallet_mpc(
    table: TableGeometry, robot: RobotParams, config: MpcConfig | None = None, *, seed: int = 0
) -> MalletMPC:
    """The mallet MPC as the agent and the ``mallet_mpc`` node build it.

    Args:
        table: table facts; robot: robot facts (EE bounds).
        config: MPC parameters (default ``control.yaml: mpc``).
        seed: seed of the candidate sampler.
    """
    from airli_ros.core.speed_map import load_speed_map

    cfg = config if config is not None else load_section(MpcConfig, "control", "mpc")
    return MalletMPC(cfg, table, robot, load_speed_map(), seed=seed)


def build_joint_qp(kin: IiwaKinematics, config: JointQpConfig | None = None) -> JointQpController:
    """The joint QP controller as the agent and the ``joint_qp`` node build it.

    Args:
        kin: kinematics of the robot (its limits are the controller's).
        config: QP parameters (default ``control.yaml: joint_qp``).
    """
    cfg = config if config is not None else load_section(JointQpConfig, "control", "joint_qp")
    return JointQpController(cfg, kin)


def rest_point(config: AgentConfig, mode: Mode) -> np.ndarray:
    """[m] Where the mallet goes when there is no valid contact plan in ``mode`` (base frame xy)."""
    return np.array(config.defend_rest_xy if mode == Mode.DEFEND else config.home_xy, dtype=float)


def mallet_state(kin: IiwaKinematics, q: np.ndarray, dq: np.ndarray) -> MalletState | None:
    """Mallet centre position and velocity (base frame xy) from joint state, None if bad."""
    q = np.asarray(q, dtype=float)
    dq = np.asarray(dq, dtype=float)
    if q.shape != (7,) or dq.shape != (7,) or not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))):
        return None
    pos = kin.ee_position(q)[:2]
    vel = (kin.ee_jacobian(q) @ dq)[:2]
    return MalletState(pos=pos.copy(), vel=vel.copy(), q=q.copy())


@dataclass(frozen=True)
class AgentObs:
    """What the agent sees each tick (our base frame).

    Attributes:
        puck_pos: (3,) x, y [m], yaw [rad] of the latest mocap sample.
        puck_stamp: [s] time of that sample (NaN: none this tick).
        q: (7,) [rad]; dq: (7,) [rad/s] measured joint state.
        opponent_mallet: (2,) [m] or None.
    """

    puck_pos: np.ndarray
    puck_stamp: float
    q: np.ndarray
    dq: np.ndarray
    opponent_mallet: np.ndarray | None = None


@dataclass(frozen=True)
class AgentStep:
    """Everything one tick produced (for logs, pictures and the node outputs)."""

    command: JointCommandOut
    belief: Belief
    decision: ModeDecision
    plan: ContactPlan
    mpc: MpcResult


@dataclass
class AgentCounters:
    ticks: int = 0
    bad_joint_state: int = 0
    invalid_plans: int = 0
    by_mode: dict[str, int] = field(default_factory=lambda: {m.name: 0 for m in Mode})


class Agent:
    """The whole pipeline for one robot.

    Args:
        stack: the core objects (see :func:`build_stack`).
    """

    def __init__(self, stack: Stack) -> None:
        self.s = stack
        self.counters = AgentCounters()
        self._home = np.array(stack.config.home_xy, dtype=float)
        self._last_step: AgentStep | None = None
        self._task: str | None = None

    def set_task(self, task: str | None) -> None:
        """The episode's task (``hit`` | ``defend`` | ``prepare`` | ``match`` | None).

        In the defend and prepare tasks a shot fails the task (the puck must end in
        our half), so SHOOT plans are made there only when ``shoot_in_defend`` /
        ``shoot_in_prepare`` say so; otherwise a SHOOT mode sends the mallet home. Only
        the tasks of ``pull_in`` pull a deep puck before the shot.
        """
        self._task = task
        self.s.planner.pull_active = pull_used(self.s.config, task)

    @classmethod
    def from_params(cls, seed: int = 0) -> Agent:
        return cls(build_stack(seed=seed))

    def reset(self, t: float) -> None:
        """Forget all state (new episode) at time ``t``."""
        self.s.ekf.reset()
        self.s.selector.reset(t)
        self.s.planner.reset()
        self.s.mpc.reset()
        self.s.qp.reset()
        self.counters = AgentCounters()

    def step(self, obs: AgentObs, t: float) -> AgentStep:
        """One 50 Hz tick; never raises. The command is for ``t + dt``."""
        s = self.s
        self.counters.ticks += 1
        mallet = mallet_state(s.kin, obs.q, obs.dq)
        if mallet is None:
            self.counters.bad_joint_state += 1
        if math.isfinite(obs.puck_stamp):
            s.ekf.update(obs.puck_stamp, np.asarray(obs.puck_pos, dtype=float)[:2], mallet=mallet,
                         t_now=t)
        belief = s.ekf.belief_at(t, mallet)
        if obs.opponent_mallet is not None and opponent_used(s.config, self._task):
            s.planner.observe_opponent(obs.puck_stamp if math.isfinite(obs.puck_stamp) else t,
                                       obs.opponent_mallet)
        decision = s.selector.update(ModeInput(t=t, puck_valid=belief.valid, puck_stamp=belief.t,
                                               puck_pos=belief.mean[:2], puck_vel=belief.mean[2:]))
        self.counters.by_mode[decision.mode.name] += 1
        m_now = mallet if mallet is not None else MalletState(self._home.copy(), np.zeros(2))
        plan_mode = task_mode(s.config, self._task, decision.mode,
                              float(belief.mean[2]) if belief.valid else math.nan)
        plan = s.planner.plan(plan_mode, belief, m_now, t)
        if plan.valid:
            res = s.mpc.plan(m_now.pos, m_now.vel,
                             ContactTarget(plan.mallet_pos, plan.mallet_vel, plan.t_contact,
                                           follow_through=strikes(plan.mode)), t)
        else:
            self.counters.invalid_plans += decision.mode != Mode.HOME
            res = s.mpc.go_to(m_now.pos, m_now.vel, rest_point(s.config, decision.mode), t)
        cmd = s.qp.step(obs.q, obs.dq, res.reference, t)
        step = AgentStep(command=cmd, belief=belief, decision=decision, plan=plan, mpc=res)
        self._last_step = step
        return step


class AgentPlayer:
    """The agent as a player of the in-process sim (see airli_ros/jobs/players.py)."""

    name = "airli"

    def __init__(self, agent: Agent, mocap_sigma: float = 0.0005, seed: int = 0,
                 task: str | None = None) -> None:
        self.agent = agent
        agent.set_task(task)
        self._sigma = mocap_sigma
        self._rng = np.random.default_rng(seed)
        self.last: AgentStep | None = None

    @classmethod
    def default(cls, seed: int = 0, task: str | None = None) -> AgentPlayer:
        """The agent from params/; ``task`` as in :meth:`Agent.set_task`."""
        return cls(Agent.from_params(seed=seed), seed=seed, task=task)

    def reset(self, obs) -> None:  # type: ignore[no-untyped-def]
        self.agent.reset(obs.t)

    def reseed(self, seed: int) -> None:
        """Restart the mocap-noise draws from ``seed`` (an episode's seed: episodes then do
        not depend on the ones run before them)."""
        self._rng = np.random.default_rng(seed)

    def command(self, obs) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
        pos = np.asarray(obs.puck_pos, dtype=float).copy()
        pos[:2] += self._rng.normal(0.0, self._sigma, size=2)
        step = self.agent.step(AgentObs(puck_pos=pos, puck_stamp=float(obs.t), q=obs.q, dq=obs.dq,
                                        opponent_mallet=obs.opponent_mallet), float(obs.t))
        self.last = step
        return step.command.q_cmd, step.command.dq_cmd

    @property
    def command_lead(self) -> float:
        """[s] the (q, dq) of :meth:`command` are for ``t + command_lead + dt``, from the state
        at ``t + command_lead`` (the joint QP's ``lead``)."""
        return self.agent.s.qp.config.lead

    @property
    def state(self) -> str:
        return self.last.decision.mode.name if self.last else "HOME"
