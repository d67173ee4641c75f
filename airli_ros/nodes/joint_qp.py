"""The joint QP node: mallet reference + joint states in, the joint command out.

A thin wrapper around :class:`airli_ros.core.joint_qp.JointQpController`, the only
node that publishes the arm's joint command (``trajectory_msgs/JointTrajectory``:
one point (q, dq) at ``time_from_start`` = the controller's dt, 20 ms, and its
continuation 20 ms later; joint names from the topics file; header stamp = the ROS
time of the tick plus ``joint_qp.lead``, 20 ms: each command is planned from the end
of the one in flight and starts there, so a command that reaches the robot up to a
period late still joins the arm's path without a jump). It ticks at
``rate_hz`` on the node's ROS clock (50 Hz; it may run faster, the MPC's
reference is extrapolated to each tick).

Safety (the controller brakes; the node makes sure a command keeps coming):

* watchdog: no fresh reference for ``joint_qp.watchdog_timeout`` (100 ms; by the
  time it was received and by its stamp) -> the controller brakes to rest within
  the limits from the latest joint state, and keeps publishing while the MPC is
  dead; once braked below ``hold_speed_tol_rad_s`` the node holds that position
  (dq = 0) until tracking resumes;
* bad references (NaN/inf, foreign frame, stamped ahead of the clock or out of
  order, outside the reachable table region, absurd speed or acceleration) and bad
  joint states (NaN/inf, wrong names or sizes, stale, stamped ahead): counted
  (``bad_messages/<reason>``), one rate-limited log line per reason, braking
  fallback (a bad reference brakes until the next good one; without a usable joint
  state the QP brakes from the last command sent, the state the low-level
  controller tracks, so the EE and wrist/elbow constraints stay in the QP);
* services (std_srvs/Trigger): ``~/pause`` brakes to rest and holds at the next
  tick; ``~/stop`` brakes at once (a command inside the call, which starts where
  the command in flight ends, at most ``joint_qp.lead`` later) and stays stopped;
  ``~/start`` resumes. After a start the arm first *approaches* at
  ``approach_speed_fraction`` of the joint speed limits until it rests at a resting
  reference (the MPC's go-to home done: mallet within ``approach_pos_tol_m``, joints
  below ``hold_speed_tol_rad_s``, posture reached), then plays at full speed;
  ``start_paused`` (true in the real profile) starts the node paused: it holds the
  arm where it is until ``~/start``;
* exactly one node may command the arm: more than one publisher on the joint
  command topic is an ERROR in diagnostics and a log line (DDS cannot stop another
  process from publishing; the robot side must filter by publisher).

Lockstep sim (the bridge advances one period per command): when the reference of
this tick is not in yet but the MPC is alive, the tick waits for it up to
``reference_sync_s`` of ROS time and ``reference_sync_wall_s`` of wall time, so the
graph computes MPC then QP in one tick like the in-process agent.

``~/reset`` (Trigger) forgets the previous command and the warm start (new
episode); a measured position farther than ``resync_tol_rad`` from the last command
(a sim reset's teleport, the sim's own homing) restarts the controller from the
measurement the same way. ROS time going backwards resets the controller and drops the inputs.
``/diagnostics``: status counts, solve time p50/p99, watchdog trips, bad inputs,
state, command publishers.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
from airli_msgs.msg import MalletReference
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from airli_ros.core.agent import build_joint_qp
from airli_ros.core.geometry import RobotParams, TableGeometry, load_robot, load_table
from airli_ros.core.joint_qp import (
    JointCommandOut,
    JointQpConfig,
    JointQpController,
    JointQpStatus,
    continuation,
)
from airli_ros.core.kinematics import IiwaKinematics
from airli_ros.core.params import load_section, param
from airli_ros.core.topics import TopicsConfig, load_topics
from airli_ros.core.vpsto import MalletRef
from airli_ros.nodes.common import (
    EPS_T,
    PendingTick,
    add_node_arguments,
    QOS_COMMAND,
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
    steady_clock,
)
from airli_ros.nodes.convert import (
    JointCommandData,
    JointStateData,
    joint_command_to_msg,
    joint_state_from_msg,
    mallet_reference_from_msg,
)

__all__ = [
    "BAD_INPUT_REASONS",
    "QpNodeState",
    "JointQpNodeParams",
    "load_joint_qp_node_params",
    "QpTick",
    "JointQpNode",
    "build_arg_parser",
    "main",
]

BAD_INPUT_REASONS = (
    "reference/nan", "reference/frame", "reference/future", "reference/out_of_order",
    "reference/unreachable", "reference/far", "reference/speed", "reference/acceleration",
    "joint_state/names", "joint_state/nan", "joint_state/out_of_order", "joint_state/future",
    "joint_state/jump",
)
"""Reasons a message is rejected (diagnostics ``bad_messages/<reason>``)."""


class QpNodeState(StrEnum):
    """What the node does with the reference."""

    RUNNING = "running"  # tracks the reference at full speed
    APPROACH = "approach"  # tracks it at approach_speed_fraction until close
    PAUSED = "paused"  # brakes to rest and holds (~/pause, start_paused)
    STOPPED = "stopped"  # braked at once by ~/stop; holds until ~/start


@dataclass(frozen=True)
class JointQpNodeParams:
    """Parameters of the joint QP node (``params/joint_qp_node.yaml``)."""

    rate_hz: float = param(50.0, unit="Hz", lo=1.0, hi=1000.0, doc="command rate on the ROS clock")
    topics_file: str = param("topics_sim", doc="topics file (one section per robot)")
    robot: str = param("iiwa_1", doc="section of the topics file this node plays for")
    control_file: str = param("control", doc="QP parameters (section joint_qp)")
    table_file: str = param("table", doc="table geometry (reachable region of references)")
    robot_limits_file: str = param("", doc="robot limits file; empty: params/robot.yaml")
    start_paused: bool = param(False, doc="hold the arm until ~/start (real profile: true)")
    approach_speed_fraction: float = param(
        0.25, lo=0.01, hi=1.0, doc="joint speed limits scale after ~/start (1: no approach)")
    approach_pos_tol_m: float = param(
        0.01, unit="m", lo=0.0001, hi=1.0, doc="approach ends this close to the reference")
    approach_rest_speed_mps: float = param(
        0.02, unit="m/s", lo=0.0, hi=1.0, doc="approach ends at a reference slower than this")
    continuation: bool = param(
        True, doc="a second trajectory point: the command continued one period on")
    resync_tol_rad: float = param(
        0.2, unit="rad", lo=0.01, hi=10.0, doc="measured q this far from the last command: restart")
    hold_speed_tol_rad_s: float = param(
        0.05, unit="rad/s", lo=0.0, hi=1.0, doc="braking below this joint speed: hold position")
    joint_state_timeout_s: float = param(
        0.05, unit="s", lo=0.001, hi=10.0, doc="older joint states are stale")
    joint_state_max_future_s: float = param(
        0.05, unit="s", lo=0.0, hi=10.0, doc="joint states stamped further ahead are unusable")
    joint_state_reject_future_s: float = param(
        0.5, unit="s", lo=0.0, hi=100.0,
        doc="joint states stamped this far ahead of the clock are dropped on arrival (never ordered)")
    joint_state_max_jump_rad: float = param(
        0.05, unit="rad", lo=0.001, hi=10.0,
        doc="a joint state this far (any joint) from the previous one carried forward is a jump")
    joint_state_jump_confirm: int = param(
        5, lo=1, hi=1000, doc="... accepted only once this many states in a row agree with it (a real move)")
    reference_max_future_s: float = param(
        0.1, unit="s", lo=0.0, hi=10.0, doc="references stamped further ahead are rejected")
    reference_period_s: float = param(
        0.02, unit="s", lo=0.001, hi=1.0, doc="the MPC's tick period")
    reference_sync_s: float = param(
        0.01, unit="s", lo=0.0, hi=1.0, doc="ROS time a tick waits for its reference (0: never)")
    reference_sync_wall_s: float = param(
        0.1, unit="s", lo=0.001, hi=10.0, doc="wall time a tick waits for its reference at most")
    reference_bounds_tol_m: float = param(
        0.05, unit="m", lo=0.0, hi=1.0, doc="references this far outside the region are rejected")
    reference_max_distance_m: float = param(
        0.25, unit="m", lo=0.01, hi=10.0, doc="references farther from the mallet: brake")
    reference_max_speed_mps: float = param(
        6.0, unit="m/s", lo=0.1, hi=100.0, doc="faster references are rejected")
    reference_max_acc_mps2: float = param(
        1000.0, unit="m/s^2", lo=0.1, hi=10000.0, doc="references accelerating more are rejected")
    accept_empty_frame: bool = param(True, doc="an empty frame id counts as the base frame")
    stats_window: int = param(2000, lo=10, hi=1000000, doc="ticks in the solve-time figures")
    diagnostics_period_s: float = param(1.0, unit="s", lo=0.05, hi=60.0)
    log_period_s: float = param(2.0, unit="s", lo=0.0, hi=3600.0,
                                doc="one warning per reason per period")


def load_joint_qp_node_params(path: str | Path = "joint_qp_node") -> JointQpNodeParams:
    """Load :class:`JointQpNodeParams` from params/joint_qp_node.yaml (or a given file)."""
    return load_section(JointQpNodeParams, path)


@dataclass(frozen=True)
class QpTick:
    """What one tick did (for the ``on_tick`` hook of tests and benches).

    Attributes:
        t: [s] ROS time of the tick (the command's stamp).
        out: the controller's output (None on a hold tick: the braked arm is held).
        status: the controller's status value, or ``"hold"``.
        state: the node state after the tick.
        published: a command was published.
        compute_s: [s] wall time of the controller step.
        waited_s: [s] wall time the tick waited for its reference.
    """

    t: float
    out: JointCommandOut | None
    status: str
    state: QpNodeState
    published: bool
    compute_s: float
    waited_s: float


@dataclass(frozen=True)
class _Ref:
    """A validated reference and when it came (ROS time)."""

    ref: MalletRef
    received_t: float


class JointQpNode(Node):
    """Publishes the joint command of one robot (see the module docstring)."""

    def __init__(
        self,
        params: JointQpNodeParams | None = None,
        *,
        topics: TopicsConfig | None = None,
        qp_config: JointQpConfig | None = None,
        table: TableGeometry | None = None,
        robot: RobotParams | None = None,
        context: Context | None = None,
        node_name: str = "joint_qp",
        namespace: str | None = None,
        parameter_overrides: Sequence[Parameter] | None = None,
        on_tick: Callable[[QpTick], None] | None = None,
    ) -> None:
        """Build the node.

        Args:
            params: defaults of the node's ROS parameters (default params/joint_qp_node.yaml).
            topics: topic names (default: ``params.robot``'s section of ``params.topics_file``).
            qp_config: QP parameters (default ``control.yaml: joint_qp``); ROS parameters
                ``joint_qp.*`` override them.
            table: table geometry (default ``params.table_file``).
            robot: robot facts and limits (default ``params.robot_limits_file`` or
                params/robot.yaml).
            context: rclpy context (default the global one).
            node_name: ROS node name (services live under it).
            namespace: ROS namespace (default: the one from the command line, if any).
            parameter_overrides: ROS parameter overrides (tests).
            on_tick: called after every tick with what it did; its exceptions are logged.

        Raises:
            ConfigError: bad parameters, topics, table, robot or QP files.
        """
        kwargs: dict[str, Any] = {"context": context,
                                  "parameter_overrides": list(parameter_overrides or [])}
        if namespace is not None:
            kwargs["namespace"] = namespace
        super().__init__(node_name, **kwargs)
        try:
            self._setup(params, topics, qp_config, table, robot, on_tick)
        except BaseException:
            self.destroy_node()
            raise

    def _setup(
        self,
        params: JointQpNodeParams | None,
        topics: TopicsConfig | None,
        qp_config: JointQpConfig | None,
        table: TableGeometry | None,
        robot: RobotParams | None,
        on_tick: Callable[[QpTick], None] | None,
    ) -> None:
        self.params = declare_params(
            self, params if params is not None else load_joint_qp_node_params())
        p = self.params
        self.topics = topics if topics is not None else load_topics(p.topics_file, p.robot)
        base_cfg = qp_config if qp_config is not None else load_section(
            JointQpConfig, p.control_file, "joint_qp")
        self.qp_config = declare_params(self, base_cfg, prefix="joint_qp.")
        # a reference is stamped with the time it is for: lead + dt after the MPC tick that
        # computed it (control.yaml: mpc.lead = joint_qp.lead, mpc.dt = joint_qp.dt)
        self._ref_ahead_s = self.qp_config.lead + self.qp_config.dt
        self.robot = robot if robot is not None else load_robot(p.robot_limits_file or "robot")
        table = table if table is not None else load_table(p.table_file)
        self.kin = IiwaKinematics(self.robot)
        self.controller: JointQpController = build_joint_qp(self.kin, self.qp_config)
        self.approach_controller: JointQpController | None = None
        if p.approach_speed_fraction < 1.0:
            slow = dataclasses.replace(
                self.robot,
                dq_max_deg=tuple(p.approach_speed_fraction * v for v in self.robot.dq_max_deg))
            self.approach_controller = build_joint_qp(IiwaKinematics(slow), self.qp_config)
        self.q_limit = self.robot.limit_fraction * self.robot.q_max
        self.dq_limit = self.robot.limit_fraction * self.robot.dq_max
        tol = p.reference_bounds_tol_m
        self._ref_lo = np.array([self.robot.ee_x_min_base, -self.robot.ee_y_abs_max_base]) - tol
        self._ref_hi = np.array([table.base_offset_x, self.robot.ee_y_abs_max_base]) + tol
        self._frames = {self.topics.base_frame} | ({""} if p.accept_empty_frame else set())
        self._names = tuple(self.topics.joint_names)
        self._on_tick_hook = on_tick
        self._state = QpNodeState.PAUSED if p.start_paused else QpNodeState.RUNNING
        self._js: JointStateData | None = None
        self._js_last_t = -math.inf
        self._jump: tuple[JointStateData, int] | None = None
        self._js_good: JointStateData | None = None
        self._ref: _Ref | None = None
        self._ref_bad: str | None = None  # the newest reference was rejected for this
        self._last_tick_t: float | None = None
        self._last_pub_t: float | None = None
        self._last_cmd: tuple[np.ndarray, np.ndarray] | None = None  # (q, dq) last published
        self._hold_q: np.ndarray | None = None  # braked: the position held
        self._pending = PendingTick()  # a tick waiting for its period's reference
        self._last_status: JointQpStatus | None = None
        self._solve_s: collections.deque[float] = collections.deque(maxlen=p.stats_window)
        self._step_s: collections.deque[float] = collections.deque(maxlen=p.stats_window)
        self._publishers_seen = 1
        self._log = RateLimitedLog(self, p.log_period_s)
        self._diag = Diagnostics(self, f"{self.get_fully_qualified_name().lstrip('/')}: joint qp",
                                 p.diagnostics_period_s, before_publish=self._fill_diagnostics)
        for key in ("ticks", "commands", "references", "joint_states", "watchdog_trips",
                    "no_command", "waits", "wait_timeouts", "clock_jumps", "resets", "resyncs"):
            self._diag.increment(key, 0)
        self._cmd_pub = self.create_publisher(JointTrajectory, self.topics.joint_command,
                                              QOS_COMMAND)
        self.create_subscription(JointState, self.topics.joint_states, self._on_joint_state,
                                 QOS_SENSOR_SUB)
        self.create_subscription(MalletReference, self.topics.mallet_reference,
                                 self._on_reference, QOS_STATE)
        self.create_service(Trigger, "~/pause", self._on_pause)
        self.create_service(Trigger, "~/start", self._on_start)
        self.create_service(Trigger, "~/stop", self._on_stop)
        self.create_service(Trigger, "~/reset", self._on_reset)
        self._timer = create_control_timer(self, 1.0 / p.rate_hz, self._on_tick)
        self._wait_timer = self.create_timer(0.5 * p.reference_sync_wall_s, self._on_wait_timer,
                                             clock=steady_clock())
        self.get_logger().info(
            f"joint QP up: {self.topics.mallet_reference} + {self.topics.joint_states} -> "
            f"{self.topics.joint_command} at {p.rate_hz:g} Hz "
            f"({'sim' if self.get_parameter('use_sim_time').value else 'wall'} time), "
            f"state {self._state.value}, watchdog {1e3 * self.qp_config.watchdog_timeout:.0f} ms"
        )

    # ------------------------------------------------------------------- public
    @property
    def diagnostics(self) -> Diagnostics:
        """The node's diagnostics (counters for tests and tools)."""
        return self._diag

    @property
    def state(self) -> QpNodeState:
        """What the node does now (running, approach, paused, stopped)."""
        return self._state

    def solve_stats(self) -> dict[str, float]:
        """QP solve and controller step time [s] p50 / p99 over the last ``stats_window`` ticks."""
        s = np.array(self._solve_s) if self._solve_s else np.zeros(1)
        c = np.array(self._step_s) if self._step_s else np.zeros(1)
        return {"solve_p50_s": float(np.median(s)), "solve_p99_s": float(np.percentile(s, 99)),
                "step_p50_s": float(np.median(c)), "step_p99_s": float(np.percentile(c, 99))}

    # ------------------------------------------------------------------- inputs
    def _bad_input(self, reason: str, detail: str) -> None:
        self._diag.increment(f"bad_messages/{reason}")
        self._log.warn(f"bad/{reason}", f"{reason.replace('/', ' ')} rejected: {detail}; braking")

    def _on_joint_state(self, msg: JointState) -> None:
        try:
            self._handle_joint_state(msg)
        except Exception as exc:  # noqa: BLE001 -- no input may stop the node
            self._internal_error("joint_state", exc)
            self._js = None

    def _handle_joint_state(self, msg: JointState) -> None:
        self._diag.increment("joint_states")
        data = joint_state_from_msg(msg, self._names)
        if data is None or data.q.shape != (7,) or data.dq.shape != (7,):
            self._bad_input("joint_state/names",
                            f"names {list(msg.name)} / sizes {len(msg.position)}, "
                            f"{len(msg.velocity)}; expected {list(self._names)}")
            self._js = None
            return
        if not (np.all(np.isfinite(data.q)) and np.all(np.isfinite(data.dq))
                and math.isfinite(data.t)):
            self._bad_input("joint_state/nan", f"q {data.q}, dq {data.dq}")
            self._js = None
            return
        t_now = now_s(self)
        if t_now > 0.0 and data.t - t_now > self.params.joint_state_reject_future_s:
            # kept out of the ordering check too: one far-future stamp must not block the real ones
            self._bad_input("joint_state/future",
                            f"stamp {data.t:.4f} s is {data.t - t_now:.3f} s ahead of the clock")
            return
        if data.t < self._js_last_t:
            self._bad_input("joint_state/out_of_order",
                            f"stamp {data.t:.4f} s older than {self._js_last_t:.4f} s")
            return
        if not self._plausible(data):
            return
        self._js_last_t = data.t
        self._js = data
        if self._pending.stamp_passed(data.t, self.params.reference_sync_s):
            self._flush("ros_time")

    def _plausible(self, data: JointStateData) -> bool:
        """False for a state that jumps away from the last one (a wrong message, not the arm).

        A joint cannot move further than ``joint_state_max_jump_rad`` plus its velocity
        limit times the time since the last accepted state; a state beyond that is held back until
        ``joint_state_jump_confirm`` states in a row agree with it (the arm really is
        there, e.g. after a sim reset), so one bad message never steers the arm.
        """
        prev = self._js_good  # the last accepted state (a bad message in between does not clear it)
        if prev is not None and not self._within_reach(data, prev):
            cand = self._jump
            count = cand[1] + 1 if cand is not None and self._within_reach(data, cand[0]) else 1
            moved = float(np.max(np.abs(data.q - prev.q)))
            if count < self.params.joint_state_jump_confirm:
                self._jump = (data, count)
                self._bad_input("joint_state/jump",
                                f"max |q - q_prev| {moved:.3f} rad in {data.t - prev.t:.4f} s")
                return False
            self.get_logger().warning(f"joint state moved {moved:.3f} rad at once and {count} "
                                      "states agree: taking it")
            self._diag.increment("joint_state_jumps_confirmed")
        self._jump = None
        self._js_good = data
        return True

    def _within_reach(self, a: JointStateData, b: JointStateData) -> bool:
        """No joint of ``a`` further from ``b`` than its velocity limit allows in between."""
        reach = self.params.joint_state_max_jump_rad + self.dq_limit * max(a.t - b.t, 0.0)
        return bool(np.all(np.abs(a.q - b.q) <= reach))

    def _on_reference(self, msg: MalletReference) -> None:
        try:
            self._handle_reference(msg)
        except Exception as exc:  # noqa: BLE001 -- no input may stop the node
            self._internal_error("reference", exc)
            self._ref, self._ref_bad = None, "internal"

    def _check_reference(self, ref: MalletRef, frame: str, t: float) -> tuple[str, str] | None:
        """(reason, detail) when ``ref`` is unusable, else None."""
        p = self.params
        if frame not in self._frames:
            return "reference/frame", f"frame_id {frame!r}, expected {self.topics.base_frame!r}"
        numbers = np.concatenate([ref.pos, ref.vel, ref.acc, [ref.t]])
        if not math.isfinite(ref.t) or (not ref.brake and not np.all(np.isfinite(numbers))):
            return "reference/nan", f"pos {ref.pos}, vel {ref.vel}, acc {ref.acc}, t {ref.t}"
        if ref.t > t + p.reference_max_future_s:
            return "reference/future", f"stamp {ref.t:.3f} s is {ref.t - t:.3f} s ahead"
        if self._ref is not None and ref.t < self._ref.ref.t:
            return "reference/out_of_order", f"stamp {ref.t:.4f} s < {self._ref.ref.t:.4f} s"
        if ref.brake:
            return None
        lo, hi = self._ref_lo, self._ref_hi
        js = self._js
        if js is not None:  # a plan may start where the mallet is, even outside the region
            ee = self.kin.ee_position(js.q)[:2]
            tol = p.reference_bounds_tol_m
            lo, hi = np.minimum(lo, ee - tol), np.maximum(hi, ee + tol)
        if np.any(ref.pos < lo) or np.any(ref.pos > hi):
            return "reference/unreachable", f"pos {ref.pos} outside {lo}..{hi}"
        if float(np.linalg.norm(ref.vel)) > p.reference_max_speed_mps:
            return "reference/speed", f"|vel| {np.linalg.norm(ref.vel):.3g} m/s"
        if float(np.linalg.norm(ref.acc)) > p.reference_max_acc_mps2:
            return "reference/acceleration", f"|acc| {np.linalg.norm(ref.acc):.3g} m/s^2"
        return None

    def _handle_reference(self, msg: MalletReference) -> None:
        self._diag.increment("references")
        data = mallet_reference_from_msg(msg)
        ref = MalletRef(data.t, data.pos, data.vel, data.acc, brake=bool(data.brake))
        t = now_s(self)
        if t <= 0.0:  # no clock yet (use_sim_time before the first /clock): nothing to judge by
            self._diag.increment("ignored_before_clock")
            return
        bad = self._check_reference(ref, data.frame_id, t)
        if bad is not None:
            if bad[0] == "reference/out_of_order":  # keep the newer one we have
                self._diag.increment(f"bad_messages/{bad[0]}")
                self._log.warn(f"bad/{bad[0]}", f"reference rejected: {bad[1]}")
                return
            self._bad_input(*bad)
            self._ref, self._ref_bad = None, bad[0]
            return
        self._ref, self._ref_bad = _Ref(ref, t), None
        pending = self._pending.t
        if pending is not None and not self._needs_wait(pending):
            self._flush("reference")

    # ----------------------------------------------------------------- services
    def _on_pause(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        previous = self._state
        if previous in (QpNodeState.RUNNING, QpNodeState.APPROACH):
            self._state = QpNodeState.PAUSED
            self.get_logger().info("pause: braking to rest and holding")
        response.success = True
        response.message = f"{self._state.value} (was {previous.value})"
        return response

    def _on_start(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        previous = self._state
        if previous in (QpNodeState.PAUSED, QpNodeState.STOPPED):
            self._state = (QpNodeState.APPROACH if self.approach_controller is not None
                           else QpNodeState.RUNNING)
            if self.approach_controller is not None:
                self.approach_controller.reset()
            self.get_logger().info(f"start: {self._state.value}")
        response.success = True
        response.message = f"{self._state.value} (was {previous.value})"
        return response

    def _on_stop(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        previous = self._state
        self._state = QpNodeState.STOPPED
        self.get_logger().warning("stop: braking now; stays stopped until ~/start")
        published = False
        try:
            t = now_s(self)
            self._pending.clear()
            if self._last_pub_t is None or t > self._last_pub_t + EPS_T:
                published = self._compute(t, waited_s=0.0)
        except Exception as exc:  # noqa: BLE001 -- a service must answer
            self._internal_error("stop", exc)
        response.success = True
        response.message = (f"stopped (was {previous.value}); "
                            + ("braking command sent" if published
                               else "braking from the next tick"))
        return response

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        try:
            self.controller.reset()
            if self.approach_controller is not None:
                self.approach_controller.reset()
            self._last_status = None
            self._last_cmd = None
            self._hold_q = None
            self._diag.increment("resets")
            response.success, response.message = True, f"controller reset; {self._state.value}"
        except Exception as exc:  # noqa: BLE001
            self._internal_error("reset", exc)
            response.success, response.message = False, f"reset failed: {exc!r}"
        return response

    # --------------------------------------------------------------------- tick
    def _on_tick(self) -> None:
        try:
            self._tick()
        except Exception as exc:  # noqa: BLE001 -- the loop degrades, it never stops
            self._internal_error("tick", exc)

    def _tick(self) -> None:
        t = now_s(self)
        if self._pending.t is not None:  # a period passed while waiting: go with what there is
            self._flush("next_tick")
        if self._last_tick_t is not None and t < self._last_tick_t:
            self._diag.increment("clock_jumps")
            self.get_logger().warning(
                f"ROS time went back from {self._last_tick_t:.3f} s to {t:.3f} s: controller "
                "reset, inputs dropped")
            self.controller.reset()
            if self.approach_controller is not None:
                self.approach_controller.reset()
            self._js, self._ref, self._last_pub_t, self._last_cmd = None, None, None, None
            self._hold_q = None
            self._js_last_t = -math.inf
            self._js_good, self._jump = None, None
        self._last_tick_t = t
        self._diag.increment("ticks")
        if self._needs_wait(t):
            self._diag.increment("waits")
            self._pending.hold(t)
            return
        self._compute(t, waited_s=0.0)

    def _on_wait_timer(self) -> None:
        try:
            if self._pending.overdue(self.params.reference_sync_wall_s):
                self._flush("wall_time")
        except Exception as exc:  # noqa: BLE001
            self._internal_error("wait_timer", exc)

    def _needs_wait(self, t: float) -> bool:
        """Whether the tick at ``t`` should wait for a reference computed for it."""
        p = self.params
        r = self._ref
        if p.reference_sync_s <= 0.0 or r is None or self._ref_bad is not None:
            return False
        if self._state not in (QpNodeState.RUNNING, QpNodeState.APPROACH):
            return False
        if self._ref_stale(r, t):
            return False  # the MPC is silent: the watchdog decides, no waiting
        computed_t = r.ref.t - self._ref_ahead_s
        return computed_t < t - 0.5 * p.reference_period_s - EPS_T

    def _flush(self, why: str) -> None:
        held = self._pending.take()
        if held is None:
            return
        t, waited = held
        if why in ("wall_time", "next_tick", "ros_time"):
            self._diag.increment("wait_timeouts")
            self._log.warn("wait", f"reference for {t:.3f} s not in after {1e3 * waited:.1f} ms "
                                   f"({why}): extrapolating the last one")
        try:
            self._compute(t, waited_s=waited)
        except Exception as exc:  # noqa: BLE001
            self._internal_error("tick", exc)

    def _ref_stale(self, r: _Ref, t: float) -> bool:
        """The watchdog: brake at the last tick before the reference is older than the timeout.

        Ticks need not be in phase with the MPC's, so waiting for an age of the full
        timeout would start the brake up to one tick period after it; braking once the
        age would pass the timeout before the next tick keeps the brake within it.
        """
        period = 1.0 / self.params.rate_hz
        return self._ref_age(r, t) + period > self.qp_config.watchdog_timeout + EPS_T

    def _ref_age(self, r: _Ref, t: float) -> float:
        """[s] age of a reference: since it came, or since its stamp says it was computed."""
        return t - min(r.received_t, r.ref.t - self._ref_ahead_s)

    def _joint_state(self, t: float) -> tuple[np.ndarray, np.ndarray] | str:
        """(q, dq) of the newest usable joint state, or why there is none."""
        js = self._js
        p = self.params
        if js is None:
            return "no_joint_state"
        if t - js.t > p.joint_state_timeout_s:
            return "stale_joint_state"
        if js.t - t > p.joint_state_max_future_s:
            return "future_joint_state"
        return js.q, js.dq

    def _reference_for(self, t: float) -> tuple[MalletRef | None, JointQpController]:
        """The reference handed to the controller this tick, and the controller to use."""
        dt = self.qp_config.dt
        ctl = self.controller
        if self._state in (QpNodeState.PAUSED, QpNodeState.STOPPED):
            return MalletRef(t + dt, np.zeros(2), np.zeros(2), np.zeros(2), brake=True), ctl
        if self._state is QpNodeState.APPROACH and self.approach_controller is not None:
            ctl = self.approach_controller
        if self._ref_bad is not None:  # the controller's bad-reference brake
            nan = np.full(2, math.nan)
            return MalletRef(t + dt, nan, nan, nan), ctl
        r = self._ref
        if r is None or self._ref_stale(r, t):
            return None, ctl  # the controller's watchdog brake
        return r.ref, ctl

    def _compute(self, t: float, waited_s: float) -> bool:
        """Step the controller at ``t`` (or hold) and publish; True when a command went out."""
        state = self._joint_state(t)
        ref, ctl = self._reference_for(t)
        if isinstance(state, str):
            # no measurement: brake (the QP, so every constraint holds) from the state the arm
            # was last commanded to, which the low-level controller tracks
            self._diag.increment(f"brake/{state}")
            self._log.warn(f"brake/{state}", f"no usable joint state ({state}): braking from "
                                              "the last command")
            last = self._last_cmd
            nan7 = np.full(7, math.nan)
            q, dq = last if last is not None else (nan7, nan7)
            ref = MalletRef(t + self.qp_config.dt, np.zeros(2), np.zeros(2), np.zeros(2),
                            brake=True)
        else:
            q, dq = state
            self._check_resync(q, t)
            ref = self._check_distance(q, ref, t)
        braking = ref is None or ref.brake or not bool(np.all(np.isfinite(ref.pos)))
        if not braking:
            self._hold_q = None
        out: JointCommandOut | None = None
        compute_s = 0.0
        if braking and self._hold_q is not None:
            # braked to (almost) rest: hold the position exactly (the QP's posture term
            # would otherwise creep in the null space)
            q_cmd, dq_cmd, status = self._hold_q.copy(), np.zeros(7), "hold"
            self._diag.increment("status/hold")
        else:
            wall0 = time.perf_counter()
            out = ctl.step(q, dq, ref, t)
            compute_s = time.perf_counter() - wall0
            self._step_s.append(compute_s)
            if out.solution is not None:
                self._solve_s.append(out.solution.solve_time)
            self._count_status(out.status, t)
            q_cmd, dq_cmd, status = out.q_cmd, out.dq_cmd, out.status.value
            if not out.valid:
                q_cmd = dq_cmd = np.full(7, math.nan)
            elif braking and float(np.max(np.abs(dq_cmd))) <= self.params.hold_speed_tol_rad_s:
                self._hold_q = q_cmd.copy()
        published = self._publish(t, q_cmd, dq_cmd, no_state=out is not None and not out.valid)
        if (self._state is QpNodeState.APPROACH and not isinstance(state, str) and ref is not None
                and not braking and out is not None and out.status is JointQpStatus.OK):
            self._check_approach_done(q, ref, out)
        hook = self._on_tick_hook
        if hook is not None:
            try:
                hook(QpTick(t=t, out=out, status=status, state=self._state, published=published,
                            compute_s=compute_s, waited_s=waited_s))
            except Exception as exc:  # noqa: BLE001
                self._internal_error("on_tick", exc)
        return published

    def _check_distance(self, q: np.ndarray, ref: MalletRef | None, t: float) -> MalletRef | None:
        """A reference far from the mallet was planned for another arm state: brake instead.

        The MPC plans from the measured mallet, so its next state is within one step of
        it; one farther than ``reference_max_distance_m`` is left over from before a
        teleport, or garbage that happens to lie in the table region.
        """
        if ref is None or ref.brake or not bool(np.all(np.isfinite(ref.pos))):
            return ref
        gap = float(np.linalg.norm(self.kin.ee_position(q)[:2] - ref.pos))
        if gap <= self.params.reference_max_distance_m:
            return ref
        self._diag.increment("bad_messages/reference/far")
        self._log.warn("bad/reference/far", f"reference {gap:.3f} m from the mallet at {t:.3f} s "
                                            "(planned for another state): braking")
        nan = np.full(2, math.nan)
        return MalletRef(t + self.qp_config.dt, nan, nan, nan)

    def _check_resync(self, q: np.ndarray, t: float) -> None:
        """Restart from the measurement when the arm is far from where it was last commanded.

        Tracking lags by hundredths of a radian; a larger gap is a teleport (a sim
        reset, the sim's own homing) or a robot that did not follow: the controllers'
        previous command (its velocity, the held position) no longer describes the arm.
        """
        last = self._last_cmd
        if last is None:
            return
        gap = float(np.max(np.abs(q - last[0])))
        if gap <= self.params.resync_tol_rad:
            return
        self.controller.reset()
        if self.approach_controller is not None:
            self.approach_controller.reset()
        self._hold_q = None
        self._last_cmd = None
        self._diag.increment("resyncs")
        self._log.warn("resync", f"the arm is {gap:.3f} rad from the last command at {t:.3f} s: "
                                 "controller restarted from the measurement")

    def _check_approach_done(self, q: np.ndarray, ref: MalletRef, out: JointCommandOut) -> None:
        """The approach ends with the arm at rest at a resting reference (the go-to done)."""
        p = self.params
        ee = self.kin.ee_position(q)[:2]
        if (float(np.linalg.norm(ee - ref.pos)) <= p.approach_pos_tol_m
                and float(np.linalg.norm(ref.vel)) <= p.approach_rest_speed_mps
                and float(np.max(np.abs(out.dq_cmd))) <= p.hold_speed_tol_rad_s):
            self._state = QpNodeState.RUNNING
            self.get_logger().info("approach done (at the reference, at rest): running at full "
                                   "speed")

    def _publish(self, t: float, q_cmd: np.ndarray, dq_cmd: np.ndarray, no_state: bool) -> bool:
        """Publish (q, dq) for the tick at ``t`` when finite and within 0.95 of the limits.

        The command is stamped ``t + lead`` (control.yaml ``joint_qp.lead``), the start of
        the step the QP planned, with its point due ``dt`` after the stamp: a trajectory
        controller keeps the command in flight until then and joins this one at its end.
        """
        ok = (q_cmd.shape == (7,) and dq_cmd.shape == (7,)
              and bool(np.all(np.isfinite(q_cmd)) and np.all(np.isfinite(dq_cmd)))
              and bool(np.all(np.abs(q_cmd) <= self.q_limit + 1e-12))
              and bool(np.all(np.abs(dq_cmd) <= self.dq_limit + 1e-12)))
        if not ok:
            self._diag.increment("no_command")
            self._log.warn("no_command", "no joint state yet: nothing safe to command" if no_state
                           else f"command outside the limits, not sent: q {q_cmd}, dq {dq_cmd}")
            return False
        dt = self.qp_config.dt
        after = None
        if self.params.continuation:
            # what the robot's controller follows when the next command comes late, in
            # place of a stop or a run-out
            prev = self._last_cmd[1] if self._last_cmd is not None else None
            after = continuation(q_cmd, dq_cmd, prev, dt, self.q_limit, self.dq_limit)
        self._cmd_pub.publish(joint_command_to_msg(JointCommandData(
            t=t + self.qp_config.lead, names=self._names, q=q_cmd, dq=dq_cmd, time_from_start=dt,
            next_q=after[0] if after else None, next_dq=after[1] if after else None,
            next_time_from_start=2.0 * dt)))
        self._last_pub_t = t
        self._last_cmd = (q_cmd.copy(), dq_cmd.copy())
        self._diag.increment("commands")
        return True

    def _count_status(self, status: JointQpStatus, t: float) -> None:
        self._diag.increment(f"status/{status.value}")
        if (status is JointQpStatus.BRAKE_STALE_REFERENCE
                and self._last_status is not None
                and self._last_status is not JointQpStatus.BRAKE_STALE_REFERENCE
                and self._state in (QpNodeState.RUNNING, QpNodeState.APPROACH)):
            self._diag.increment("watchdog_trips")
            self._log.warn("watchdog", f"no fresh reference for "
                                       f"{1e3 * self.qp_config.watchdog_timeout:.0f} ms at "
                                       f"{t:.3f} s: braking")
        if status is JointQpStatus.BRAKE_SOLVER_FAILED:
            self._log.warn("solver", "QP solve failed: braking fallback")
        self._last_status = status

    # -------------------------------------------------------------- diagnostics
    def _internal_error(self, where: str, exc: BaseException) -> None:
        report_internal_error(self._diag, self._log, where, exc)

    def _fill_diagnostics(self, d: Diagnostics) -> None:
        s = self.solve_stats()
        d.set("solve_p50_ms", 1e3 * s["solve_p50_s"])
        d.set("solve_p99_ms", 1e3 * s["solve_p99_s"])
        d.set("step_p50_ms", 1e3 * s["step_p50_s"])
        d.set("step_p99_ms", 1e3 * s["step_p99_s"])
        d.set("state", self._state.value)
        n_pub = self.count_publishers(self.topics.joint_command)
        d.set("command_publishers", n_pub)
        if n_pub > 1 and n_pub != self._publishers_seen:
            d.increment("foreign_command_publishers")
            self._log.warn("publishers", f"{n_pub} publishers on {self.topics.joint_command}: "
                                         "exactly one node may command the arm")
        self._publishers_seen = n_pub
        if n_pub > 1:
            d.set_level(DiagnosticStatus.ERROR,
                        f"{n_pub} publishers on the joint command; {self._state.value}")
        elif self._state is QpNodeState.RUNNING and self._last_status is JointQpStatus.OK:
            d.set_level(DiagnosticStatus.OK, "running")
        else:
            last = self._last_status.value if self._last_status is not None else "no tick yet"
            d.set_level(DiagnosticStatus.WARN, f"{self._state.value}: {last}")


# ----------------------------------------------------------------------- entry point
def build_arg_parser() -> argparse.ArgumentParser:
    """The command line of ``airli-joint-qp`` (ROS arguments go after ``--ros-args``)."""
    parser = argparse.ArgumentParser(
        prog="airli-joint-qp",
        description="Joint QP: MalletReference + JointState in, the joint command "
                    "(JointTrajectory, q and dq 20 ms ahead) out at rate_hz on ROS time; "
                    "watchdog braking; services ~/pause ~/start ~/stop ~/reset. Run with "
                    "use_sim_time:=true against the sim bridge. Any JointQpNodeParams field can "
                    "also be set with --ros-args -p name:=value, QP parameters with "
                    "-p joint_qp.NAME:=value.",
    )
    add_node_arguments(parser, "joint_qp_node")
    parser.add_argument("--rate", type=float, metavar="HZ", help="command rate [Hz] (default 50)")
    parser.add_argument("--limits", metavar="FILE", help="robot limits file (robot.yaml keys)")
    parser.add_argument("--paused", action="store_true", help="start paused (hold until ~/start)")
    return parser


def _params_from_cli(ns: argparse.Namespace) -> JointQpNodeParams:
    changes: dict[str, Any] = {"robot": ns.robot, "topics_file": ns.topics, "rate_hz": ns.rate,
                               "robot_limits_file": ns.limits}
    if ns.paused:
        changes["start_paused"] = True
    return params_with(load_joint_qp_node_params(ns.params), changes)


def main(args: Sequence[str] | None = None) -> int:
    """Console entry point ``airli-joint-qp``."""
    return node_main("airli-joint-qp", args, build_arg_parser(), _params_from_cli, JointQpNode)


if __name__ == "__main__":
    sys.exit(main())
