"""The contact planner node: puck belief + mode + robot state -> ContactPlan at 50 Hz.

A thin wrapper around :class:`airli_ros.core.contact.ModalContactPlanner`, built by
:func:`airli_ros.core.agent.build_contact_planner` exactly as the in-process agent
builds it. Inputs: ``airli_msgs/PuckState`` (our base frame), ``airli_msgs/Mode``,
the robot's ``sensor_msgs/JointState`` (mallet position and velocity by forward
kinematics) and, where shots aim past the opponent (params/contact.yaml ``opponent``,
not in the tasks of agent.yaml ``opponent_ignored_in``; the ``task`` parameter, read at
start), the opponent's mallet from the mocap (``geometry_msgs/PoseStamped`` in the
robot's TableHome). Output: ``airli_msgs/ContactPlan`` on ROS time (use_sim_time).

Bad input never stops the node: NaN/inf, a foreign frame, stamps ahead of the clock,
wrong joint names or stale joint states give an invalid plan (the MPC then goes
home) with the reason, a counter in /diagnostics and a rate-limited log line. A tick
that overruns its period is logged and counted; the timer does not queue ticks.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from airli_msgs.msg import ContactPlan as ContactPlanMsg
from airli_msgs.msg import Mode as ModeMsg
from airli_msgs.msg import PuckState
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from airli_ros.core.agent import (
    TASKS,
    build_contact_planner,
    load_agent_config,
    make_puck_model,
    mallet_state,
    opponent_used,
    pull_used,
)
from airli_ros.core.contact import ContactPlan
from airli_ros.core.geometry import load_robot, load_table
from airli_ros.core.kinematics import IiwaKinematics
from airli_ros.core.modes import Mode
from airli_ros.core.params import load_section, param
from airli_ros.core.topics import TopicsConfig, load_topics
from airli_ros.nodes.common import (
    add_node_arguments,
    QOS_SENSOR_SUB,
    QOS_STATE,
    Diagnostics,
    RateLimitedLog,
    create_control_timer,
    declare_params,
    now_s,
    node_main,
    params_with,
    report_internal_error,
)
from airli_ros.nodes.convert import (
    ContactPlanData,
    contact_plan_to_msg,
    joint_state_from_msg,
    pose_from_msg,
    puck_state_from_msg,
)

__all__ = ["ContactPlannerNodeParams", "ContactPlannerNode", "main"]


@dataclass(frozen=True)
class ContactPlannerNodeParams:
    """ROS-side settings of the contact planner node (params/contact_planner_node.yaml)."""

    rate_hz: float = param(50.0, unit="Hz", lo=1.0, hi=1000.0)
    task: str = param("match", choices=TASKS,
                      doc="task hint (at start): whether shots aim past the opponent's mallet")
    topics_file: str = param("topics_sim")
    robot: str = param("iiwa_1")
    joint_state_timeout_s: float = param(0.1, unit="s", lo=0.001, hi=10.0)
    max_future_s: float = param(0.05, unit="s", lo=0.0, hi=10.0)
    overrun_factor: float = param(0.8, lo=0.1, hi=10.0)
    diagnostics_period_s: float = param(1.0, unit="s", lo=0.05, hi=60.0)
    log_period_s: float = param(2.0, unit="s", lo=0.0, hi=3600.0)


def load_contact_node_params(path: str | Path = "contact_planner_node") -> ContactPlannerNodeParams:
    return load_section(ContactPlannerNodeParams, path)


@dataclass(frozen=True)
class _Belief:
    """What the planners read (matches airli_ros.core.contact.PuckBelief)."""

    t: float
    mean: np.ndarray
    cov: np.ndarray
    valid: bool


class ContactPlannerNode(Node):
    """Publishes the planned contact of one robot (see the module docstring)."""

    def __init__(
        self,
        params: ContactPlannerNodeParams | None = None,
        *,
        topics: TopicsConfig | None = None,
        context: Context | None = None,
        node_name: str = "contact_planner",
        parameter_overrides: Sequence[Parameter] | None = None,
    ) -> None:
        super().__init__(node_name, context=context,
                         parameter_overrides=list(parameter_overrides or []))
        try:
            self._setup(params, topics)
        except BaseException:
            self.destroy_node()
            raise

    def _setup(self, params: ContactPlannerNodeParams | None, topics: TopicsConfig | None) -> None:
        self.params = declare_params(self, params if params is not None else load_contact_node_params())
        p = self.params
        self.topics = topics if topics is not None else load_topics(p.topics_file, p.robot)
        table = load_table()
        self._table = table
        robot = load_robot()
        cfg = load_agent_config()
        self.kin = IiwaKinematics(robot)
        model = make_puck_model(cfg.puck_model, table)
        self.planner = build_contact_planner(cfg, model, table, robot, self.kin)
        self._names = tuple(self.topics.joint_names)
        self._belief: _Belief | None = None
        self._mode = Mode.HOME
        self._joints: tuple[float, np.ndarray, np.ndarray] | None = None
        self._times: list[float] = []
        self._log = RateLimitedLog(self, p.log_period_s)
        self._diag = Diagnostics(self, f"{self.get_fully_qualified_name().lstrip('/')}: contact",
                                 p.diagnostics_period_s, before_publish=self._fill_diagnostics)
        for key in ("ticks", "valid_plans", "invalid_plans", "overruns"):
            self._diag.increment(key, 0)
        self._last_plan: ContactPlan | None = None
        self._pub = self.create_publisher(ContactPlanMsg, self.topics.contact_plan, QOS_STATE)
        self.create_subscription(PuckState, self.topics.puck_state, self._on_puck, QOS_STATE)
        self.create_subscription(ModeMsg, self.topics.mode, self._on_mode, QOS_STATE)
        self.create_subscription(JointState, self.topics.joint_states, self._on_joints, QOS_SENSOR_SUB)
        self.planner.pull_active = pull_used(cfg, p.task)
        tracker = self.planner.opponent
        self.uses_opponent = (tracker is not None and tracker.params.enabled
                              and opponent_used(cfg, p.task))
        if self.uses_opponent:
            self._diag.increment("opponent_samples", 0)
            self.create_subscription(PoseStamped, self.topics.opponent_mallet_pose,
                                     self._on_opponent, QOS_SENSOR_SUB)
        self._timer = create_control_timer(self, 1.0 / p.rate_hz, self._on_tick)
        aim = (f"; shots aim past the opponent ({self.topics.opponent_mallet_pose})"
               if self.uses_opponent else "")
        self.get_logger().info(
            f"contact planner up: {self.topics.puck_state} + {self.topics.mode} -> "
            f"{self.topics.contact_plan} at {p.rate_hz:g} Hz (task {p.task}{aim})")

    @property
    def diagnostics(self) -> Diagnostics:
        return self._diag

    def _bad(self, reason: str, detail: str) -> None:
        self._diag.increment(f"bad_messages/{reason}")
        self._log.warn(f"bad/{reason}", f"input rejected ({reason}: {detail})")

    # ------------------------------------------------------------------ inputs
    def _on_puck(self, msg: PuckState) -> None:
        try:
            d = puck_state_from_msg(msg)
            mean = np.array([*d.pos, *d.vel], dtype=float)
            if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(d.cov))):
                self._bad("nan", "puck state not finite")
                self._belief = None
                return
            if d.frame_id not in (self.topics.base_frame, ""):
                self._bad("frame", f"frame_id {d.frame_id!r}, expected {self.topics.base_frame!r}")
                self._belief = None
                return
            if d.t > now_s(self) + self.params.max_future_s:
                self._bad("future", f"stamp {d.t:.3f} s ahead of the clock")
                self._belief = None
                return
            self._belief = _Belief(t=d.t, mean=mean, cov=np.asarray(d.cov, dtype=float).copy(),
                                   valid=bool(d.valid))
        except Exception as exc:  # noqa: BLE001 -- no input may stop the node
            self._internal("puck_state", exc)
            self._belief = None

    def _on_mode(self, msg: ModeMsg) -> None:
        try:
            self._mode = Mode(int(msg.mode))
        except (ValueError, TypeError):
            self._bad("mode", f"unknown mode {msg.mode!r}")
            self._mode = Mode.HOME

    def _on_joints(self, msg: JointState) -> None:
        try:
            d = joint_state_from_msg(msg, self._names)
            if d is None or d.q.shape != (7,) or d.dq.shape != (7,):
                self._bad("joint_state", "wrong names or sizes")
                return
            if not (np.all(np.isfinite(d.q)) and np.all(np.isfinite(d.dq))):
                self._bad("joint_state_nan", "joint state not finite")
                return
            if d.t > now_s(self) + self.params.max_future_s:  # would never go stale
                self._bad("joint_state_future", f"stamp {d.t:.3f} s ahead of the clock")
                return
            self._joints = (d.t, d.q.copy(), d.dq.copy())
        except Exception as exc:  # noqa: BLE001
            self._internal("joint_state", exc)

    def _on_opponent(self, msg: PoseStamped) -> None:
        try:
            d = pose_from_msg(msg)
            if not np.all(np.isfinite(d.pos)) or not np.isfinite(d.t):
                self._bad("opponent_nan", "opponent mallet pose not finite")
                return
            if d.frame_id not in ("", self.topics.table_frame):
                self._bad("opponent_frame", f"frame_id {d.frame_id!r}, expected "
                                            f"{self.topics.table_frame!r}")
                return
            if d.t > now_s(self) + self.params.max_future_s:
                self._bad("opponent_future", f"stamp {d.t:.3f} s ahead of the clock")
                return
            self._diag.increment("opponent_samples")
            self.planner.observe_opponent(d.t, self._table.table_to_base(d.pos[:2]))
        except Exception as exc:  # noqa: BLE001
            self._internal("opponent", exc)

    # -------------------------------------------------------------------- tick
    def _on_tick(self) -> None:
        t0 = time.perf_counter()
        try:
            self._tick()
        except Exception as exc:  # noqa: BLE001 -- the loop degrades: an invalid plan
            self._internal("tick", exc)
            self._publish(ContactPlan.invalid(Mode.HOME, now_s(self), f"internal error: {exc!r}"),
                          now_s(self))
        el = time.perf_counter() - t0
        self._times.append(el)
        if len(self._times) > 500:
            del self._times[:250]
        if el > self.params.overrun_factor / self.params.rate_hz:
            self._diag.increment("overruns")
            self._log.warn("overrun", f"planning took {1e3 * el:.1f} ms "
                                      f"(period {1e3 / self.params.rate_hz:.0f} ms)")

    def _tick(self) -> None:
        t = now_s(self)
        self._diag.increment("ticks")
        mallet = None
        if self._joints is not None and t - self._joints[0] <= self.params.joint_state_timeout_s:
            mallet = mallet_state(self.kin, self._joints[1], self._joints[2])
        b = self._belief
        if mallet is None:
            plan = ContactPlan.invalid(self._mode, t, "no fresh joint state")
        elif b is None:
            plan = ContactPlan.invalid(self._mode, t, "no usable puck state", mallet.pos)
        else:
            plan = self.planner.plan(self._mode, b, mallet, t)
        self._publish(plan, t)

    def _publish(self, plan: ContactPlan, t: float) -> None:
        self._last_plan = plan
        self._diag.increment("valid_plans" if plan.valid else "invalid_plans")
        data = ContactPlanData(
            t=t, frame_id=self.topics.base_frame, mode=int(plan.mode), valid=bool(plan.valid),
            contact_time=float(plan.t_contact), mallet_pos=np.asarray(plan.mallet_pos, float),
            mallet_vel=np.asarray(plan.mallet_vel, float), puck_pos=np.asarray(plan.puck_pos, float),
            angle=float(plan.angle), p_goal=float(plan.p_goal),
            expected_speed=float(plan.expected_speed), reason=plan.reason)
        self._pub.publish(contact_plan_to_msg(data))

    # ------------------------------------------------------------- diagnostics
    def _internal(self, where: str, exc: BaseException) -> None:
        report_internal_error(self._diag, self._log, where, exc)

    def _fill_diagnostics(self, d: Diagnostics) -> None:
        if self._times:
            arr = np.asarray(self._times)
            d.set("plan_ms_p50", float(1e3 * np.percentile(arr, 50)))
            d.set("plan_ms_max", float(1e3 * arr.max()))
        plan = self._last_plan
        if plan is None:
            d.set_level(DiagnosticStatus.WARN, "no tick yet (waiting for the clock)")
        else:
            d.set("mode", plan.mode.name)
            d.set_level(DiagnosticStatus.OK, f"{plan.mode.name}: {'plan' if plan.valid else 'no plan'}"
                                             f" ({plan.reason})")


def build_arg_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="airli-contact-planner",
        description="Contact planner (SHOOT: energy-model shooting; DEFEND/PREPARE: sampled "
                    "contacts): PuckState + Mode + JointState in, airli_msgs/ContactPlan out at "
                    "rate_hz on ROS time. Run with use_sim_time:=true against the sim bridge; "
                    "any node setting also as --ros-args -p name:=value.")
    add_node_arguments(parser, "contact_planner_node")
    return parser


def _params_from_cli(ns: argparse.Namespace) -> ContactPlannerNodeParams:
    return params_with(load_contact_node_params(ns.params),
                       {"robot": ns.robot, "topics_file": ns.topics})


def main(args: Sequence[str] | None = None) -> int:
    """Console entry point ``airli-contact-planner``."""
    return node_main("airli-contact-planner", args, build_arg_parser(), _params_from_cli,
                     ContactPlannerNode)


if __name__ == "__main__":
    sys.exit(main())
