"""The mallet MPC node: contact plan + joint states in, mallet reference out, at 50 Hz.

A thin wrapper around :class:`airli_ros.core.vpsto.MalletMPC`, wired as the
in-process agent wires it (:mod:`airli_ros.core.agent`): each tick on the node's
ROS clock (``rate_hz``; sim time under ``use_sim_time``) takes the mallet state from
the latest joint state (FK and Jacobian of the universal joint, base frame xy),
then

* a valid, fresh ``airli_msgs/ContactPlan`` -> ``MalletMPC.plan`` toward its contact;
* an invalid, stale or absent plan -> ``MalletMPC.go_to`` the rest point of the
  plan's mode (:func:`airli_ros.core.agent.rest_point`: home, or the defend rest
  point in DEFEND);
* no usable joint state (none, stale, stamped ahead of the clock, NaN, wrong
  names/sizes) -> a braking reference (``brake: true``), and the MPC forgets its
  plan.

It publishes ``airli_msgs/MalletReference`` (the state for t + lead + dt, stamped
with that time; control.yaml ``mpc.lead``: plans start where the arm's command in
flight ends) and ``airli_msgs/MalletTrajectory`` (the executed path, for viewing).

Load: a tick whose compute lets ROS time run past the next tick's slot is an
overrun (logged, counted): the next tick is skipped and the last reference
stands (the joint QP extrapolates it; its watchdog brakes when nothing fresh
comes), so work never queues up. A tick slower than ``compute_budget_s`` of wall
time is counted as slow (in lockstep sim time waits for the node, so only wall
time shows it).

Plan sync: when the contact planner is alive (its newest plan is from the period
before) but this period's plan is not in yet, the tick waits for it, up to
``plan_sync_s`` of ROS time (read off the joint-state stamps) and ``plan_sync_wall_s``
of wall time, then plans for the tick's time. On the bridge's lockstep clock this
runs planner then MPC in one tick, as the in-process agent does; in realtime the
MPC's tick falls in just behind the planner's instead of up to a period after it
(the joint QP waits for the MPC's reference in the same way).

ROS time going backwards (a looping bag, a sim restart) resets the MPC and drops
the inputs. ``~/reset`` (std_srvs/Trigger) resets the MPC (new episode).
``/diagnostics``: ticks, status counts, compute time p50/max, candidates,
bad messages per reason, stale ticks, overruns, clock jumps, internal errors.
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
from pathlib import Path
from typing import Any

import numpy as np
from airli_msgs.msg import ContactPlan, MalletReference, MalletTrajectory
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from airli_ros.core.agent import (
    AgentConfig,
    build_mallet_mpc,
    load_agent_config,
    mallet_state,
    rest_point,
    strikes,
)
from airli_ros.core.geometry import RobotParams, TableGeometry, load_robot, load_table
from airli_ros.core.kinematics import IiwaKinematics
from airli_ros.core.modes import Mode as Behaviour
from airli_ros.core.params import load_section, param
from airli_ros.core.topics import TopicsConfig, load_topics
from airli_ros.core.vpsto import ContactTarget, MalletRef, MpcConfig, MpcResult
from airli_ros.nodes.common import (
    EPS_T,
    PendingTick,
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
    steady_clock,
)
from airli_ros.nodes.convert import (
    ContactPlanData,
    JointStateData,
    MalletReferenceData,
    MalletTrajectoryData,
    contact_plan_from_msg,
    joint_state_from_msg,
    mallet_reference_to_msg,
    mallet_trajectory_to_msg,
)

__all__ = [
    "BAD_INPUT_REASONS",
    "BRAKE_REASONS",
    "MalletMpcNodeParams",
    "load_mallet_mpc_node_params",
    "MpcTick",
    "MalletMpcNode",
    "build_arg_parser",
    "main",
]

BAD_INPUT_REASONS = ("joint_state/names", "joint_state/nan", "joint_state/future",
                     "joint_state/out_of_order", "plan/nan", "plan/frame", "plan/future", "plan/out_of_order")
"""Reasons a message is rejected (diagnostics ``bad_messages/<reason>``)."""

BRAKE_REASONS = ("no_joint_state", "stale_joint_state", "future_joint_state", "bad_joint_state")
"""Why a tick published a braking reference (diagnostics ``brake/<reason>``)."""


@dataclass(frozen=True)
class MalletMpcNodeParams:
    """Parameters of the mallet MPC node (``params/mallet_mpc_node.yaml``)."""

    rate_hz: float = param(50.0, unit="Hz", lo=1.0, hi=1000.0, doc="tick rate on the ROS clock")
    topics_file: str = param("topics_sim", doc="topics file (one section per robot)")
    robot: str = param("iiwa_1", doc="section of the topics file this node plays for")
    control_file: str = param("control", doc="MPC parameters (section mpc)")
    agent_file: str = param("agent", doc="rest points (home_xy, defend_rest_xy)")
    table_file: str = param("table", doc="table geometry")
    robot_limits_file: str = param("", doc="robot limits file; empty: params/robot.yaml")
    seed: int = param(0, lo=0, hi=2**31 - 1, doc="seed of the candidate sampler")
    joint_state_timeout_s: float = param(
        0.05, unit="s", lo=0.001, hi=10.0, doc="older joint states are stale: brake")
    joint_state_max_future_s: float = param(
        0.05, unit="s", lo=0.0, hi=10.0, doc="joint states stamped further ahead: brake")
    plan_max_age_s: float = param(
        0.2, unit="s", lo=0.001, hi=10.0, doc="older contact plans are ignored (go home)")
    plan_max_future_s: float = param(
        0.1, unit="s", lo=0.0, hi=10.0, doc="plans stamped further ahead are rejected")
    plan_period_s: float = param(
        0.02, unit="s", lo=0.001, hi=1.0, doc="the contact planner's tick period")
    plan_sync_s: float = param(
        0.01, unit="s", lo=0.0, hi=1.0, doc="ROS time a tick waits for its period's plan (0: never)")
    plan_sync_wall_s: float = param(
        0.1, unit="s", lo=0.001, hi=10.0, doc="wall time a tick waits for it at most")
    accept_empty_frame: bool = param(True, doc="an empty frame id counts as the base frame")
    compute_budget_s: float = param(
        0.02, unit="s", lo=0.0001, hi=10.0, doc="wall time per tick; slower ticks are counted")
    stats_window: int = param(500, lo=10, hi=100000, doc="ticks in the compute-time figures")
    diagnostics_period_s: float = param(1.0, unit="s", lo=0.05, hi=60.0)
    log_period_s: float = param(2.0, unit="s", lo=0.0, hi=3600.0,
                                doc="one warning per reason per period")


def load_mallet_mpc_node_params(path: str | Path = "mallet_mpc_node") -> MalletMpcNodeParams:
    """Load :class:`MalletMpcNodeParams` from params/mallet_mpc_node.yaml (or a given file)."""
    return load_section(MalletMpcNodeParams, path)


@dataclass(frozen=True)
class MpcTick:
    """What one tick did (for the ``on_tick`` hook of tests and benches).

    Attributes:
        t: [s] ROS time of the tick.
        result: the MPC result (None when the tick braked for want of a joint state).
        reference: the reference published.
        compute_s: [s] wall time of the tick.
        plan_used: the contact plan the tick planned toward (None: go-to or brake).
        mallet_pos: (2,) [m] measured mallet position used (None when braking).
        mallet_vel: (2,) [m/s] measured mallet velocity used (None when braking).
    """

    t: float
    result: MpcResult | None
    reference: MalletRef
    compute_s: float
    plan_used: ContactTarget | None
    mallet_pos: np.ndarray | None
    mallet_vel: np.ndarray | None


class MalletMpcNode(Node):
    """Publishes the mallet reference of one robot (see the module docstring)."""

    def __init__(
        self,
        params: MalletMpcNodeParams | None = None,
        *,
        topics: TopicsConfig | None = None,
        mpc_config: MpcConfig | None = None,
        agent_config: AgentConfig | None = None,
        table: TableGeometry | None = None,
        robot: RobotParams | None = None,
        context: Context | None = None,
        node_name: str = "mallet_mpc",
        namespace: str | None = None,
        parameter_overrides: Sequence[Parameter] | None = None,
        on_tick: Callable[[MpcTick], None] | None = None,
    ) -> None:
        """Build the node.

        Args:
            params: defaults of the node's ROS parameters (default params/mallet_mpc_node.yaml).
            topics: topic names (default: ``params.robot``'s section of ``params.topics_file``).
            mpc_config: MPC parameters (default ``control.yaml: mpc``); ROS parameters
                ``mpc.*`` override them.
            agent_config: rest points (default ``params.agent_file``).
            table: table geometry (default ``params.table_file``).
            robot: robot facts (default ``params.robot_limits_file`` or params/robot.yaml).
            context: rclpy context (default the global one).
            node_name: ROS node name.
            namespace: ROS namespace (default: the one from the command line, if any).
            parameter_overrides: ROS parameter overrides (tests).
            on_tick: called after every tick with what it did (tests, benches); its
                exceptions are logged, not raised.

        Raises:
            ConfigError: bad parameters, topics, table, robot or MPC files.
        """
        kwargs: dict[str, Any] = {"context": context,
                                  "parameter_overrides": list(parameter_overrides or [])}
        if namespace is not None:
            kwargs["namespace"] = namespace
        super().__init__(node_name, **kwargs)
        try:
            self._setup(params, topics, mpc_config, agent_config, table, robot, on_tick)
        except BaseException:
            self.destroy_node()
            raise

    def _setup(
        self,
        params: MalletMpcNodeParams | None,
        topics: TopicsConfig | None,
        mpc_config: MpcConfig | None,
        agent_config: AgentConfig | None,
        table: TableGeometry | None,
        robot: RobotParams | None,
        on_tick: Callable[[MpcTick], None] | None,
    ) -> None:
        self.params = declare_params(
            self, params if params is not None else load_mallet_mpc_node_params())
        p = self.params
        self.topics = topics if topics is not None else load_topics(p.topics_file, p.robot)
        base_cfg = mpc_config if mpc_config is not None else load_section(
            MpcConfig, p.control_file, "mpc")
        self.mpc_config = declare_params(self, base_cfg, prefix="mpc.")
        self.agent_config = agent_config if agent_config is not None else load_agent_config(
            p.agent_file)
        self.table = table if table is not None else load_table(p.table_file)
        self.robot = robot if robot is not None else load_robot(p.robot_limits_file or "robot")
        self.kin = IiwaKinematics(self.robot)
        self.mpc = build_mallet_mpc(self.table, self.robot, self.mpc_config, seed=p.seed)
        self._period = 1.0 / p.rate_hz
        self._frames = {self.topics.base_frame} | ({""} if p.accept_empty_frame else set())
        self._on_tick_hook = on_tick
        self._js: JointStateData | None = None
        self._js_last_t = -math.inf
        self._js_bad: str | None = None  # reason the newest joint state was unusable
        self._plan: ContactPlanData | None = None
        self._last_tick_t: float | None = None
        self._skip_next = False
        self._braking = False
        self._pending = PendingTick()  # a tick waiting for its period's plan
        self._last_ref: MalletRef | None = None
        self._compute_s: collections.deque[float] = collections.deque(maxlen=p.stats_window)
        self._candidates: collections.deque[int] = collections.deque(maxlen=p.stats_window)
        self._log = RateLimitedLog(self, p.log_period_s)
        self._diag = Diagnostics(self, f"{self.get_fully_qualified_name().lstrip('/')}: mpc",
                                 p.diagnostics_period_s, before_publish=self._fill_diagnostics)
        for key in ("ticks", "plans", "joint_states", "overruns", "skipped_ticks", "slow_ticks",
                    "clock_jumps", "resets", "plan_waits", "plan_wait_timeouts"):
            self._diag.increment(key, 0)
        self._ref_pub = self.create_publisher(MalletReference, self.topics.mallet_reference,
                                              QOS_STATE)
        self._traj_pub = self.create_publisher(MalletTrajectory, self.topics.mallet_trajectory,
                                               QOS_STATE)
        self.create_subscription(JointState, self.topics.joint_states, self._on_joint_state,
                                 QOS_SENSOR_SUB)
        self.create_subscription(ContactPlan, self.topics.contact_plan, self._on_plan, QOS_STATE)
        self.create_service(Trigger, "~/reset", self._on_reset)
        self._timer = create_control_timer(self, self._period, self._on_tick)
        self._wait_timer = self.create_timer(0.5 * p.plan_sync_wall_s, self._on_wait_timer,
                                             clock=steady_clock())
        self.get_logger().info(
            f"mallet MPC up: {self.topics.contact_plan} + {self.topics.joint_states} -> "
            f"{self.topics.mallet_reference} at {p.rate_hz:g} Hz "
            f"({'sim' if self.get_parameter('use_sim_time').value else 'wall'} time), "
            f"{self.mpc_config.n_candidates} candidates, robot {self.topics.robot}"
        )

    # ------------------------------------------------------------------- inputs
    @property
    def diagnostics(self) -> Diagnostics:
        """The node's diagnostics (counters for tests and tools)."""
        return self._diag

    def _bad_input(self, reason: str, detail: str) -> None:
        self._diag.increment(f"bad_messages/{reason}")
        self._log.warn(f"bad/{reason}", f"{reason.replace('/', ' ')} rejected: {detail}")

    def _on_joint_state(self, msg: JointState) -> None:
        try:
            self._handle_joint_state(msg)
        except Exception as exc:  # noqa: BLE001 -- no input may stop the node
            self._internal_error("joint_state", exc)
            self._js, self._js_bad = None, "bad_joint_state"

    def _handle_joint_state(self, msg: JointState) -> None:
        self._diag.increment("joint_states")
        data = joint_state_from_msg(msg, self.topics.joint_names)
        if data is None or data.q.shape != (7,) or data.dq.shape != (7,):
            self._bad_input("joint_state/names",
                            f"names {list(msg.name)} / sizes {len(msg.position)}, "
                            f"{len(msg.velocity)}; expected {list(self.topics.joint_names)}")
            self._js, self._js_bad = None, "bad_joint_state"
            return
        if not (np.all(np.isfinite(data.q)) and np.all(np.isfinite(data.dq))
                and math.isfinite(data.t)):
            self._bad_input("joint_state/nan", f"q {data.q}, dq {data.dq}")
            self._js, self._js_bad = None, "bad_joint_state"
            return
        t_now = now_s(self)
        if t_now > 0.0 and data.t - t_now > self.params.joint_state_max_future_s:
            # kept out of the ordering check: one far-future stamp must not hold back every
            # real state after it; the last good one goes stale (brake) if no more come
            self._bad_input("joint_state/future",
                            f"stamp {data.t:.4f} s is {data.t - t_now:.3f} s ahead of the clock")
            return
        if data.t < self._js_last_t:
            self._bad_input("joint_state/out_of_order",
                            f"stamp {data.t:.4f} s older than {self._js_last_t:.4f} s")
            return
        self._js_last_t = data.t
        self._js, self._js_bad = data, None
        if self._pending.stamp_passed(data.t, self.params.plan_sync_s):
            self._flush("ros_time")

    def _on_plan(self, msg: ContactPlan) -> None:
        try:
            self._handle_plan(msg)
        except Exception as exc:  # noqa: BLE001 -- no input may stop the node
            self._internal_error("plan", exc)
            self._plan = None

    def _handle_plan(self, msg: ContactPlan) -> None:
        self._diag.increment("plans")
        data = contact_plan_from_msg(msg)
        if data.frame_id not in self._frames:
            self._bad_input("plan/frame", f"frame_id {data.frame_id!r}, expected "
                                          f"{self.topics.base_frame!r}")
            self._plan = None
            return
        numbers = np.concatenate([data.mallet_pos, data.mallet_vel, [data.contact_time, data.t]])
        if data.valid and not np.all(np.isfinite(numbers)):
            self._bad_input("plan/nan", f"pos {data.mallet_pos}, vel {data.mallet_vel}, "
                                        f"contact time {data.contact_time}")
            self._plan = None
            return
        t = now_s(self)
        if t <= 0.0:  # no clock yet (use_sim_time before the first /clock): nothing to judge by
            self._diag.increment("ignored_before_clock")
            return
        if data.t > t + self.params.plan_max_future_s:
            self._bad_input("plan/future",
                            f"stamp {data.t:.3f} s is {data.t - t:.3f} s ahead of the clock")
            self._plan = None
            return
        if self._plan is not None and data.t < self._plan.t:
            self._bad_input("plan/out_of_order",
                            f"stamp {data.t:.4f} s older than {self._plan.t:.4f} s")
            return
        self._plan = data
        pending = self._pending.t
        if pending is not None and not self._needs_plan(pending):
            self._flush("plan")

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        try:
            self.mpc.reset()
            self._last_ref = None
            self._braking = False
            self._diag.increment("resets")
            response.success, response.message = True, "MPC reset"
        except Exception as exc:  # noqa: BLE001 -- a service must answer
            self._internal_error("reset", exc)
            response.success, response.message = False, f"reset failed: {exc!r}"
        return response

    # --------------------------------------------------------------------- tick
    def _on_tick(self) -> None:
        self._guarded(self._tick)

    def _guarded(self, run: Callable[[], None]) -> None:
        """Run a tick; an exception in it is reported and a braking reference goes out."""
        try:
            run()
        except Exception as exc:  # noqa: BLE001 -- the loop degrades: brake
            self._internal_error("tick", exc)
            try:
                self._publish_brake(now_s(self), "internal")
            except Exception as exc2:  # noqa: BLE001
                self._internal_error("publish", exc2)

    def _tick(self) -> None:
        t = now_s(self)
        if self._pending.t is not None:  # a period passed while waiting: go with what there is
            self._flush("next_tick")
        if self._last_tick_t is not None and t < self._last_tick_t:
            self._diag.increment("clock_jumps")
            self.get_logger().warning(
                f"ROS time went back from {self._last_tick_t:.3f} s to {t:.3f} s: "
                "MPC reset, inputs dropped")
            self.mpc.reset()
            self._js, self._plan, self._last_ref = None, None, None
            self._js_last_t = -math.inf
        self._last_tick_t = t
        if self._skip_next:  # the previous tick overran: let the executor catch up
            self._skip_next = False
            self._diag.increment("skipped_ticks")
            return
        if self._needs_plan(t):
            self._diag.increment("plan_waits")
            self._pending.hold(t)
            return
        self._run_tick(t)

    def _needs_plan(self, t: float) -> bool:
        """Whether the tick at ``t`` should wait for the plan of its period: the planner
        is alive (its newest plan is from the period before) and this period's is not in."""
        p = self.params
        plan = self._plan
        if p.plan_sync_s <= 0.0 or plan is None:
            return False
        period = p.plan_period_s
        return t - 1.5 * period - EPS_T <= plan.t < t - 0.5 * period - EPS_T

    def _on_wait_timer(self) -> None:
        try:
            if self._pending.overdue(self.params.plan_sync_wall_s):
                self._flush("wall_time")
        except Exception as exc:  # noqa: BLE001
            self._internal_error("wait_timer", exc)

    def _flush(self, why: str) -> None:
        """Run the waiting tick now (its plan came, or the wait is over)."""
        held = self._pending.take()
        if held is None:
            return
        t, waited = held
        if why != "plan":
            self._diag.increment("plan_wait_timeouts")
            self._log.warn("plan_wait", f"plan for {t:.3f} s not in after {1e3 * waited:.1f} ms "
                                        f"({why}): planning with the last one")
        self._guarded(lambda: self._run_tick(t))

    def _run_tick(self, t: float) -> None:
        """Plan and publish for the tick at ROS time ``t``."""
        wall0 = time.perf_counter()
        self._diag.increment("ticks")
        tick = self._plan_tick(t)
        compute_s = time.perf_counter() - wall0
        self._compute_s.append(compute_s)
        if tick.result is not None:
            self._candidates.append(tick.result.n_candidates)
            self._diag.increment(f"status/{tick.result.status.value}")
        if compute_s > self.params.compute_budget_s:
            self._diag.increment("slow_ticks")
            self._log.warn("slow", f"tick took {1e3 * compute_s:.1f} ms of wall time "
                                   f"(budget {1e3 * self.params.compute_budget_s:.1f} ms)")
        t_end = now_s(self)
        if t_end - t > self._period:
            self._diag.increment("overruns")
            self._skip_next = True
            self._log.warn("overrun", f"tick at {t:.3f} s ran {1e3 * (t_end - t):.1f} ms of ROS "
                                      "time: next tick skipped, last reference kept")
        hook = self._on_tick_hook
        if hook is not None:
            try:
                hook(dataclasses.replace(tick, compute_s=compute_s))
            except Exception as exc:  # noqa: BLE001
                self._internal_error("on_tick", exc)

    def _mallet(self, t: float) -> tuple[np.ndarray, np.ndarray] | str:
        """Mallet (pos, vel) from the newest joint state, or why there is none usable."""
        js = self._js
        if js is None:
            return self._js_bad or "no_joint_state"
        if t - js.t > self.params.joint_state_timeout_s:
            return "stale_joint_state"
        if js.t - t > self.params.joint_state_max_future_s:
            return "future_joint_state"
        m = mallet_state(self.kin, js.q, js.dq)
        if m is None:
            return "bad_joint_state"
        return m.pos, m.vel

    def _plan_tick(self, t: float) -> MpcTick:
        mallet = self._mallet(t)
        if isinstance(mallet, str):
            ref = self._publish_brake(t, mallet)
            return MpcTick(t, None, ref, 0.0, None, None, None)
        if self._braking:
            self.get_logger().info("joint states usable again: planning")
            self._braking = False
        pos, vel = mallet
        plan = self._plan
        fresh = plan is not None and t - plan.t <= self.params.plan_max_age_s
        target: ContactTarget | None = None
        if fresh and plan is not None and plan.valid:
            target = ContactTarget(plan.mallet_pos.copy(), plan.mallet_vel.copy(),
                                   plan.contact_time, follow_through=strikes(_behaviour(plan.mode)))
            res = self.mpc.plan(pos, vel, target, t)
        else:
            mode = _behaviour(plan.mode) if (fresh and plan is not None) else Behaviour.HOME
            res = self.mpc.go_to(pos, vel, rest_point(self.agent_config, mode), t)
        self._publish(t, res)
        return MpcTick(t, res, res.reference, 0.0, target, pos.copy(), vel.copy())

    # ------------------------------------------------------------------ outputs
    def _publish(self, t: float, res: MpcResult) -> None:
        ref = res.reference
        frame = self.topics.base_frame
        self._ref_pub.publish(mallet_reference_to_msg(MalletReferenceData(
            t=ref.t, frame_id=frame, pos=ref.pos, vel=ref.vel, acc=ref.acc, brake=ref.brake)))
        self._last_ref = ref
        samples_t = np.asarray(res.samples_t, dtype=float)
        self._traj_pub.publish(mallet_trajectory_to_msg(MalletTrajectoryData(
            t=t, frame_id=frame, t_offsets=samples_t - t, pos=res.samples_pos,
            vel=res.samples_vel, cost=float(res.cost), candidates=int(res.n_candidates),
            braking=bool(res.braking))))

    def _publish_brake(self, t: float, reason: str) -> MalletRef:
        """A braking reference (no usable mallet state); the MPC forgets its plan."""
        self._diag.increment(f"brake/{reason}")
        if not self._braking:
            self._log.warn(f"brake/{reason}", f"no usable joint state ({reason}): braking")
            self._braking = True
        self.mpc.reset()
        last = self._last_ref
        pos = last.pos.copy() if last is not None and np.all(np.isfinite(last.pos)) else np.zeros(2)
        cfg = self.mpc_config
        ref = MalletRef(t + cfg.lead + cfg.dt, pos, np.zeros(2), np.zeros(2), brake=True)
        frame = self.topics.base_frame
        self._ref_pub.publish(mallet_reference_to_msg(MalletReferenceData(
            t=ref.t, frame_id=frame, pos=ref.pos, vel=ref.vel, acc=ref.acc, brake=True)))
        self._traj_pub.publish(mallet_trajectory_to_msg(MalletTrajectoryData(
            t=t, frame_id=frame, t_offsets=np.array([ref.t - t]), pos=pos[None],
            vel=np.zeros((1, 2)), cost=math.inf, candidates=0, braking=True)))
        return ref

    # -------------------------------------------------------------- diagnostics
    def _internal_error(self, where: str, exc: BaseException) -> None:
        report_internal_error(self._diag, self._log, where, exc)

    def compute_stats(self) -> dict[str, float]:
        """Compute time [s] p50 / p99 / max and mean candidates over the last ``stats_window``."""
        c = np.array(self._compute_s) if self._compute_s else np.zeros(1)
        n = np.array(self._candidates) if self._candidates else np.zeros(1)
        return {"compute_p50_s": float(np.median(c)), "compute_p99_s": float(np.percentile(c, 99)),
                "compute_max_s": float(c.max()), "candidates_mean": float(n.mean())}

    def _fill_diagnostics(self, d: Diagnostics) -> None:
        s = self.compute_stats()
        d.set("compute_p50_ms", 1e3 * s["compute_p50_s"])
        d.set("compute_p99_ms", 1e3 * s["compute_p99_s"])
        d.set("compute_max_ms", 1e3 * s["compute_max_s"])
        d.set("candidates_mean", s["candidates_mean"])
        d.set("candidates_last", int(self._candidates[-1]) if self._candidates else 0)
        plan = self._plan
        t = self._last_tick_t
        d.set("plan_age_s", float(t - plan.t) if (plan is not None and t is not None) else math.inf)
        if t is None:
            d.set_level(DiagnosticStatus.WARN, "no tick yet (waiting for the clock)")
        elif self._braking:
            d.set_level(DiagnosticStatus.WARN, "braking: no usable joint state")
        else:
            d.set_level(DiagnosticStatus.OK, "planning")


def _behaviour(mode: int) -> Behaviour:
    try:
        return Behaviour(int(mode))
    except ValueError:
        return Behaviour.HOME


# ----------------------------------------------------------------------- entry point
def build_arg_parser() -> argparse.ArgumentParser:
    """The command line of ``airli-mallet-mpc`` (ROS arguments go after ``--ros-args``)."""
    parser = argparse.ArgumentParser(
        prog="airli-mallet-mpc",
        description="Mallet MPC (VP-STO): ContactPlan + JointState in, MalletReference and "
                    "MalletTrajectory out at rate_hz on ROS time. Run with use_sim_time:=true "
                    "against the sim bridge. Any MalletMpcNodeParams field can also be set with "
                    "--ros-args -p name:=value, MPC parameters with -p mpc.NAME:=value.",
    )
    add_node_arguments(parser, "mallet_mpc_node")
    parser.add_argument("--rate", type=float, metavar="HZ", help="tick rate [Hz] (default 50)")
    parser.add_argument("--seed", type=int, help="seed of the candidate sampler")
    return parser


def _params_from_cli(ns: argparse.Namespace) -> MalletMpcNodeParams:
    changes: dict[str, Any] = {"robot": ns.robot, "topics_file": ns.topics, "rate_hz": ns.rate, "seed": ns.seed}
    return params_with(load_mallet_mpc_node_params(ns.params), changes)


def main(args: Sequence[str] | None = None) -> int:
    """Console entry point ``airli-mallet-mpc``."""
    return node_main("airli-mallet-mpc", args, build_arg_parser(), _params_from_cli, MalletMpcNode)


if __name__ == "__main__":
    sys.exit(main())
