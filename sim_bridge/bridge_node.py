"""The sim bridge node: the MuJoCo sim seen through the topics of the real table.

A thin rclpy wrapper around :class:`sim_bridge.sim.AirHockeySim`. It publishes

* ``sensor_msgs/JointState`` of both robots (``joint_state_rate_hz``, 1 kHz);
* the motion capture of the puck and of the opponent's mallet (``mocap_rate_hz``,
  120 Hz) as ``geometry_msgs/PoseStamped`` and/or ``tf2_msgs/TFMessage``
  (``TableHome -> Puck``, ``TableHome -> OpponentMallet``) with Gaussian noise,
  latency and dropout. Each consuming robot gets the poses in its own TableHome,
  as the real tracker gives them: iiwa_1's is the table frame, iiwa_2's (published
  only when the task's opponent is "external") is rotated by pi about z. Nodes
  convert TableHome -> base themselves;
* ``/clock`` (rosgraph_msgs/Clock), ``airli_msgs/GameStatus`` for each robot's view
  (``status_rate_hz`` and on every referee event), diagnostics on ``/diagnostics``.

It takes ``trajectory_msgs/JointTrajectory`` commands (one point: q, dq reached
``time_from_start`` after receipt, 20 ms) of iiwa_1, and of iiwa_2 when the task's
opponent is "external"; services ``~/reset`` (airli_msgs/Reset), ``~/start`` and
``~/pause`` (std_srvs/Trigger).

Time. The bridge is the time source: every stamp is sim time, published on
``/clock``; run the other nodes with ``use_sim_time:=true`` in every clock mode.
ROS time = ``time_origin_s`` + the sim time of the episode, and keeps growing over
resets (a reset starts the next episode one control period after the last
stamp), so consumers never see time go backwards. Stamps are the measurement's:
a mocap sample stamped t is published at sim time t + ``mocap_latency_s``.

Clock modes (``clock_mode``):

* ``realtime``: a 1 kHz steady-clock timer advances the physics 1 ms per due
  slot (catching up at most ``max_catchup_steps`` per tick); a step done more
  than ``late_tick_tolerance_s`` after its slot counts as a late tick.
* ``lockstep``: each command of iiwa_1 (accepted or not) advances one control
  period; the period's observations, then ``/clock``, are published after it.
  When iiwa_2 is external and one of its commands has been accepted this episode (a
  second node set plays it, e.g. self-play), the period advances once both robots
  have sent a command (accepted or not) for it, so neither side's compute time shows
  in the game; a second set that stops commanding then stops the clock, as a silent
  iiwa_1 does. Same seed + same commands give bit-identical states. Nodes started
  after the bridge (``airli up``, separate processes) missed the period's joint
  states and ``/clock``, so nothing would command: after ``lockstep_resend_s`` of
  wall time without a step the bridge publishes them again (joint states and
  ``/clock`` only, no mocap, so no noise is drawn; counter ``lockstep/resent``).
* ``fast``: the physics runs as fast as it can (a zero-period timer, one step per
  call), publishing as it goes; nodes follow on ``/clock``.

Commands. A JointTrajectory's point is due ``time_from_start`` after the header stamp
(a zero stamp: after its arrival), as with a joint trajectory controller: the low-level
controller runs a cubic from its desired state to the point, reached no sooner than
``min_horizon`` from now. A late command is therefore not stretched in time. A command
stamped ahead of the clock (up to ``command_max_lead_s``) starts at its stamp: the
current segment runs on until then, as a joint trajectory controller queues a
trajectory stamped in the future (the joint QP node stamps each command at the end of
the one in flight). A second point is the command's continuation: when the first is
reached before a newer command has come, the arm goes on to it (otherwise it runs out
to rest).

Bad commands (message level: empty points, wrong names or lengths, NaN/inf,
negative or too long ``time_from_start``, stale / future / out-of-order stamps;
physics level, by the sim: beyond limits, stale, out of order, homing) are
rejected with one rate-limited log line and a diagnostics counter
``<robot>/rejected/<reason>``; the robot keeps its last valid target.
"""

from __future__ import annotations

import argparse
import dataclasses
import heapq
import math
import sys
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from airli_msgs.msg import GameStatus
from airli_msgs.srv import Reset
from geometry_msgs.msg import PoseStamped
from rclpy.context import Context
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.task import Future
from rclpy.utilities import remove_ros_args
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from tf2_msgs.msg import TFMessage
from trajectory_msgs.msg import JointTrajectory

from airli_ros.core.errors import AirliError, ConfigError
from airli_ros.core.params import from_mapping, load_section, param
from airli_ros.core.topics import TopicsConfig, load_topics
from airli_ros.nodes.common import (
    QOS_CLOCK,
    QOS_COMMAND,
    QOS_LATCHED,
    QOS_SENSOR,
    Diagnostics,
    RateLimitedLog,
    declare_params,
    report_internal_error,
    run_node,
    steady_clock,
    to_stamp,
)
from airli_ros.nodes.convert import (
    JointStateData,
    PoseData,
    TransformData,
    game_status_to_msg,
    game_status_view,
    joint_command_from_msg,
    joint_state_into,
    joint_state_to_msg,
    pose_to_msg,
    tf_to_msg,
    yaw_to_quat,
)
from sim_bridge.referee import TASKS, describe_violation
from sim_bridge.sim import AirHockeySim, JointCommand, SimObservation, load_sim_config
from sim_bridge.tasks import OPPONENTS

__all__ = [
    "CLOCK_MODES",
    "MOCAP_OUTPUTS",
    "BridgeParams",
    "load_bridge_params",
    "BridgeNode",
    "realtime_late_tick_stats",
    "build_arg_parser",
    "main",
]

CLOCK_MODES = ("realtime", "lockstep", "fast")
MOCAP_OUTPUTS = ("pose", "tf", "both")
ROBOTS = AirHockeySim.ROBOTS
OURS, THEIRS = ROBOTS

# A command stamped at most this long before the sim's present counts as on time (the
# stamp's nanosecond rounding); later ones are due time_from_start after their stamp.
_ON_TIME_S = 1e-6

# Independent random streams of one episode seed (identifiers, not tuned values).
_MOCAP_STREAM = 1


@dataclass(frozen=True)
class BridgeParams:
    """Parameters of the bridge node (``params/bridge_node.yaml``)."""

    clock_mode: str = param("realtime", choices=CLOCK_MODES, doc="how the physics advances")
    task: str = param("match", choices=TASKS, doc="task of the first episode")
    seed: int = param(0, lo=0, hi=2**31 - 1, doc="seed of the first episode")
    match_opponent: str = param("task", choices=("task", *OPPONENTS),
                                doc="who plays iiwa_2 in a match: task (referee.yaml's "
                                    "match_opponent), external, baseline, home")
    autostart: bool = param(True, doc="play right after start-up and after each reset")
    topics_file: str = param("topics_sim", doc="topics file (one section per robot)")
    sim_params_file: str = param("bridge", doc="sim parameter file (sim, physics, controller)")
    time_origin_s: float = param(1.0, unit="s", lo=0.0, hi=1e6,
                                 doc="ROS time of the first episode's start (0 reads as 'no clock')")
    joint_state_rate_hz: float = param(1000.0, unit="Hz", lo=1.0, hi=1000.0)
    joint_state_latency_s: float = param(0.0, unit="s", lo=0.0, hi=1.0)
    mocap_rate_hz: float = param(120.0, unit="Hz", lo=1.0, hi=1000.0)
    mocap_output: str = param("both", choices=MOCAP_OUTPUTS, doc="PoseStamped, TF or both")
    mocap_noise_pos_m: float = param(0.0005, unit="m", lo=0.0, hi=0.1, doc="sigma per axis")
    mocap_noise_yaw_rad: float = param(0.005, unit="rad", lo=0.0, hi=1.0, doc="sigma of yaw")
    mocap_latency_s: float = param(0.005, unit="s", lo=0.0, hi=1.0, doc="publish time - stamp")
    mocap_dropout: float = param(0.0, lo=0.0, hi=1.0, doc="probability a sample is lost")
    mocap_opponent_mallet: bool = param(True, doc="also track the opponent's mallet")
    clock_rate_hz: float = param(1000.0, unit="Hz", lo=1.0, hi=1000.0,
                                 doc="/clock rate in sim time (realtime, fast)")
    status_rate_hz: float = param(10.0, unit="Hz", lo=0.1, hi=100.0, doc="game status (steady)")
    diagnostics_period_s: float = param(1.0, unit="s", lo=0.05, hi=60.0)
    command_max_age_s: float = param(0.1, unit="s", lo=0.0, hi=10.0,
                                     doc="older header stamps are stale (0 stamp: unchecked)")
    command_max_lead_s: float = param(0.1, unit="s", lo=0.0, hi=10.0,
                                      doc="stamps further in the future are rejected")
    command_max_horizon_s: float = param(0.5, unit="s", lo=0.001, hi=10.0,
                                         doc="largest time_from_start accepted")
    late_tick_tolerance_s: float = param(0.001, unit="s", lo=0.0, hi=0.1,
                                         doc="a step later than this after its slot is late")
    max_catchup_steps: int = param(5, lo=1, hi=1000, doc="physics steps per realtime tick at most")
    lockstep_resend_s: float = param(1.0, unit="s", lo=0.0, hi=60.0,
                                     doc="lockstep: re-send the period's joint states and /clock "
                                         "after this long (wall time) without a step; 0: never")
    log_period_s: float = param(2.0, unit="s", lo=0.0, hi=3600.0,
                                doc="one log line per rejection reason per period")


def load_bridge_params(path: str | Path = "bridge_node") -> BridgeParams:
    """Load :class:`BridgeParams` from params/bridge_node.yaml (or a given file)."""
    return load_section(BridgeParams, path)


def _wrap(angle: float) -> float:
    """Angle [rad] wrapped to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class _RateGate:
    """Which physics steps carry a sample of a stream at ``rate_hz`` (exact, no drift)."""

    def __init__(self, rate_hz: float, physics_hz: int) -> None:
        self._ratio = Fraction(physics_hz) / Fraction(rate_hz).limit_denominator(1_000_000)
        self._i = 0
        self._next = 0

    def reset(self) -> None:
        self._i, self._next = 0, 0

    def due(self, step: int) -> bool:
        """True once per sample: at the first step at or after the sample's slot."""
        if step < self._next:
            return False
        while self._next <= step:
            self._i += 1
            self._next = math.ceil(self._i * self._ratio)
        return True


@dataclass
class _Consumer:
    """The mocap stream of one robot, in its own TableHome."""

    robot: str
    topics: TopicsConfig
    mirrored: bool
    tf_pub: Publisher
    puck_pub: Publisher
    mallet_pub: Publisher


class BridgeNode(Node):
    """The sim bridge (see the module docstring for topics, clock modes and frames)."""

    def __init__(
        self,
        params: BridgeParams | None = None,
        *,
        sim: AirHockeySim | None = None,
        topics: Mapping[str, TopicsConfig] | None = None,
        context: Context | None = None,
        node_name: str = "sim_bridge",
        parameter_overrides: Sequence[Parameter] | None = None,
    ) -> None:
        """Build the node; the first episode starts from ``params.task`` / ``params.seed``.

        Args:
            params: defaults of the ROS parameters (default: params/bridge_node.yaml);
                ``--ros-args -p name:=value`` overrides them.
            sim: the sim to wrap (default: built from ``params.sim_params_file``).
            topics: per-robot topics (default: from ``params.topics_file``).
            context: rclpy context (default: the global one).
            node_name: ROS node name (services live under it).
            parameter_overrides: ROS parameter overrides (tests).

        Raises:
            ConfigError: bad parameters, topics or sim files.
        """
        super().__init__(node_name, context=context,
                         parameter_overrides=list(parameter_overrides or []))
        try:
            self._setup(params, sim, topics, node_name)
        except BaseException:
            self.destroy_node()
            raise

    def _setup(
        self,
        params: BridgeParams | None,
        sim: AirHockeySim | None,
        topics: Mapping[str, TopicsConfig] | None,
        node_name: str,
    ) -> None:
        self.params = declare_params(self, params if params is not None else load_bridge_params())
        p = self.params
        self.sim = sim if sim is not None else AirHockeySim(load_sim_config(p.sim_params_file))
        self.topics = dict(topics) if topics is not None else {
            r: load_topics(p.topics_file, r) for r in ROBOTS
        }
        missing = [r for r in ROBOTS if r not in self.topics]
        if missing:
            raise ConfigError(f"{p.topics_file}.yaml: missing section(s) {', '.join(missing)}")
        self._lock = threading.RLock()
        self._dt = float(self.sim.config.physics.timestep)
        self._physics_hz = round(1.0 / self._dt)
        if abs(self._physics_hz * self._dt - 1.0) > 1e-9:
            raise ConfigError(f"physics.timestep {self._dt} s must divide 1 s into whole steps")
        self._period_steps = round(self.sim.agent_dt / self._dt)
        self._js_gate = _RateGate(p.joint_state_rate_hz, self._physics_hz)
        self._mocap_gate = _RateGate(p.mocap_rate_hz, self._physics_hz)
        self._clock_gate = _RateGate(p.clock_rate_hz, self._physics_hz)
        self._puck_z = 0.5 * self.sim.table.puck_height
        self._rng = np.random.default_rng()
        self._queue: list[tuple[float, int, Publisher, Any]] = []
        self._seq = 0
        self._state = "paused"
        self._lockstep_seen: set[str] = set()  # robots whose command this period has come
        self._external_commanded = False  # an iiwa_2 (external) command was accepted this episode
        self._origin_s = p.time_origin_s
        self._steps = 0
        self._episodes = 0
        self._last_stamp: dict[str, float] = {}
        self._diag = Diagnostics(self, f"{node_name}: bridge", p.diagnostics_period_s,
                                 hardware_id="mujoco", stamp_fn=self._stamp_now,
                                 before_publish=self._update_diagnostics)
        self._log = RateLimitedLog(self, p.log_period_s)
        # realtime bookkeeping
        self._wall_origin: float | None = None
        self._rt_first_wall: float | None = None
        self._rt_steps = 0
        self._rt_late = 0
        self._rt_skipped = 0
        self._rt_step_index = 0

        self._js_pubs = {
            r: self.create_publisher(JointState, self.topics[r].joint_states, QOS_SENSOR)
            for r in ROBOTS
        }
        self._js_msgs = {r: JointState() for r in ROBOTS}
        self._status_pubs = {
            r: self.create_publisher(GameStatus, self.topics[r].game_status, QOS_LATCHED)
            for r in ROBOTS
        }
        self._clock_pub = self.create_publisher(Clock, "/clock", QOS_CLOCK)
        self._consumers = [self._make_consumer(r) for r in ROBOTS]
        for r in ROBOTS:
            self.create_subscription(
                JointTrajectory, self.topics[r].joint_command,
                lambda msg, robot=r: self._on_command(robot, msg), QOS_COMMAND,
            )
        self.create_service(Reset, "~/reset", self._on_reset)
        self.create_service(Trigger, "~/start", self._on_start)
        self.create_service(Trigger, "~/pause", self._on_pause)
        self.create_timer(1.0 / p.status_rate_hz, self._on_status_timer, clock=steady_clock())
        self._last_advance_wall = time.monotonic()
        if p.clock_mode == "lockstep" and p.lockstep_resend_s > 0.0:
            self.create_timer(p.lockstep_resend_s / 4.0, self._on_lockstep_watch, clock=steady_clock())
        self._tick_timer = None
        if p.clock_mode == "realtime":
            self._tick_timer = self.create_timer(self._dt, self._on_realtime_tick, clock=steady_clock())
        elif p.clock_mode == "fast":
            self._tick_timer = self.create_timer(0.0, self._on_fast_tick, clock=steady_clock())
        ok, message = self._reset_episode(p.task, p.seed)
        if not ok:
            raise ConfigError(f"sim_bridge: cannot start task {p.task!r}: {message}")
        self.get_logger().info(
            f"sim bridge up: clock_mode={p.clock_mode}, task={p.task}, seed={p.seed}, "
            f"state={self._state}, mocap={p.mocap_output} at {p.mocap_rate_hz:g} Hz"
        )

    # ------------------------------------------------------------------- helpers
    @contextmanager
    def locked(self) -> Iterator[AirHockeySim]:
        """Hold the node's lock (callbacks wait) and give the sim, e.g. to inspect it in tests."""
        with self._lock:
            yield self.sim

    @property
    def diagnostics(self) -> Diagnostics:
        """The node's diagnostics (counters ``<robot>/rejected/<reason>``, ``late_ticks``, ...)."""
        return self._diag

    @property
    def state(self) -> str:
        """paused | playing | done."""
        return self._state

    def ros_time_s(self) -> float:
        """[s] ROS time of the sim's present instant."""
        return self._origin_s + self.sim.t

    def _stamp_now(self) -> Any:
        return to_stamp(self.ros_time_s())

    def rejected(self, robot: str, reason: str) -> int:
        """How many commands of ``robot`` were rejected for ``reason``."""
        return self._diag.count(f"{robot}/rejected/{reason}")

    def tick_stats(self) -> dict[str, float]:
        """Realtime figures so far: rate_hz (physics steps per wall second), late_fraction, ticks."""
        with self._lock:
            ticks = self._rt_steps
            elapsed = 0.0 if self._rt_first_wall is None else time.monotonic() - self._rt_first_wall
            return {
                "rate_hz": ticks / elapsed if elapsed > 0 else 0.0,
                "late_fraction": (self._rt_late + self._rt_skipped) / (ticks + self._rt_skipped)
                if ticks else 0.0,
                "ticks": float(ticks),
            }

    def _make_consumer(self, robot: str) -> _Consumer:
        t = self.topics[robot]
        return _Consumer(
            robot=robot, topics=t, mirrored=robot != OURS,
            tf_pub=self.create_publisher(TFMessage, t.tf_topic, QOS_SENSOR),
            puck_pub=self.create_publisher(PoseStamped, t.puck_pose, QOS_SENSOR),
            mallet_pub=self.create_publisher(PoseStamped, t.opponent_mallet_pose, QOS_SENSOR),
        )

    def _enqueue(self, due_s: float, pub: Publisher, msg: Any) -> None:
        heapq.heappush(self._queue, (due_s, self._seq, pub, msg))
        self._seq += 1

    def _flush(self) -> None:
        """Publish everything due by now (sim time), in due order."""
        t = self.sim.t + 0.5 * self._dt  # half a step absorbs float rounding of due times
        q = self._queue
        while q and q[0][0] <= t:
            _, _, pub, msg = heapq.heappop(q)
            pub.publish(msg)

    def _publish_clock(self) -> None:
        msg = Clock()
        msg.clock = self._stamp_now()
        self._clock_pub.publish(msg)

    # ---------------------------------------------------------------- sampling
    def _sample(self, step: int) -> None:
        """Sample the streams due at ``step`` (the sim's present) into the delay line."""
        js_due = self._js_gate.due(step)
        mocap_due = self._mocap_gate.due(step)
        if not (js_due or mocap_due):
            return
        obs = self.sim.observe()
        stamp = self._origin_s + obs.t
        if js_due:
            latency = self.params.joint_state_latency_s
            for r in ROBOTS:
                data = self._joint_state(obs, r, stamp)
                if latency > 0.0:
                    self._enqueue(obs.t + latency, self._js_pubs[r], joint_state_to_msg(data))
                else:  # published right away: one reused message per robot
                    self._js_pubs[r].publish(joint_state_into(self._js_msgs[r], data))
        if mocap_due:
            self._sample_mocap(obs, stamp)

    def _joint_state(self, obs: SimObservation, robot: str, stamp: float) -> JointStateData:
        ro = obs.robots[robot]
        return JointStateData(t=stamp, names=self.topics[robot].joint_names, q=ro.q, dq=ro.dq,
                              tau=ro.tau)

    def _sample_mocap(self, obs: SimObservation, stamp: float) -> None:
        p = self.params
        due = obs.t + p.mocap_latency_s
        external = self.sim.opponent == "external"
        for c in self._consumers:
            # the same draws for every consumer every time: streams do not depend on the task
            lost = self._rng.random(2) < p.mocap_dropout
            z = self._rng.standard_normal(7)
            if c.robot != OURS and not external:
                continue
            other = THEIRS if c.robot == OURS else OURS
            sign = -1.0 if c.mirrored else 1.0
            x, y, yaw = (float(v) for v in obs.puck_pos_table)
            puck_pos = np.array([sign * x, sign * y, self._puck_z]) + p.mocap_noise_pos_m * z[0:3]
            puck_yaw = _wrap(yaw + (math.pi if c.mirrored else 0.0) + p.mocap_noise_yaw_rad * z[3])
            m = obs.robots[other].mallet_pos_table
            mallet_pos = np.array([sign * m[0], sign * m[1], m[2]]) + p.mocap_noise_pos_m * z[4:7]
            self._emit_mocap(c, stamp, due, None if lost[0] else (puck_pos, puck_yaw),
                             None if lost[1] or not p.mocap_opponent_mallet else mallet_pos)
            if lost[0]:
                self._diag.increment(f"{c.robot}/mocap_dropped/puck")

    def _emit_mocap(
        self, c: _Consumer, stamp: float, due: float,
        puck: tuple[np.ndarray, float] | None, mallet: np.ndarray | None,
    ) -> None:
        t = c.topics
        out = self.params.mocap_output
        transforms = []
        if puck is not None:
            pose = PoseData(t=stamp, frame_id=t.table_frame, pos=puck[0], quat=yaw_to_quat(puck[1]))
            if out in ("pose", "both"):
                self._enqueue(due, c.puck_pub, pose_to_msg(pose))
            transforms.append(TransformData(t=stamp, parent=t.table_frame, child=t.puck_frame,
                                            pos=pose.pos, quat=pose.quat))
        if mallet is not None:
            pose = PoseData(t=stamp, frame_id=t.table_frame, pos=mallet, quat=yaw_to_quat(0.0))
            if out in ("pose", "both"):
                self._enqueue(due, c.mallet_pub, pose_to_msg(pose))
            transforms.append(TransformData(t=stamp, parent=t.table_frame,
                                            child=t.opponent_mallet_frame, pos=pose.pos, quat=pose.quat))
        if transforms and out in ("tf", "both"):
            self._enqueue(due, c.tf_pub, tf_to_msg(transforms))

    # ---------------------------------------------------------------- stepping
    def _step_once(self) -> None:
        """One physics step, its events, its samples; publish what is due."""
        events = self.sim.step_physics(1)
        self._steps += 1
        if events:
            self._on_events(events)
        self._sample(self._steps)
        self._flush()

    def _on_events(self, events: Sequence[Any]) -> None:
        for ev in events:
            self._diag.increment(f"events/{ev.kind}")
            if ev.kind in ("goal", "fault", "fault_point", "episode_end"):
                self.get_logger().info(f"t={ev.t:.3f}s {ev.kind} {ev.side} {ev.detail}".rstrip())
            elif ev.kind == "penalty" and ev.detail != "compute_time" and ev.side in ROBOTS:
                what = describe_violation(self.sim.check_state(ev.side), self.sim.robot, ev.detail)
                self.get_logger().warn(
                    f"t={ev.t:.3f}s {ev.side} broke the {ev.detail} limit: {what} (first time "
                    f"this episode; later steps are counted in the diagnostics, "
                    f"{ev.side}/violations/{ev.detail})")
        status = self.sim.observe().status
        if status.state == "done":
            self._state = "done"
            self._pause_ticks()
        self._publish_status(status)

    def _advance_period(self) -> None:
        for _ in range(self._period_steps):
            if self._state != "playing":
                break
            self._step_once()
        self._publish_clock()
        self._last_advance_wall = time.monotonic()

    def _on_lockstep_watch(self) -> None:
        """Lockstep: re-send the present's joint states and /clock after a wall-time stall."""
        with self._lock:
            if self._state != "playing" \
                    or time.monotonic() - self._last_advance_wall < self.params.lockstep_resend_s:
                return
            try:
                obs = self.sim.observe()
                stamp = self.ros_time_s()
                for r in ROBOTS:
                    self._js_pubs[r].publish(joint_state_to_msg(self._joint_state(obs, r, stamp)))
                self._publish_clock()
            except Exception as exc:  # noqa: BLE001
                self._internal_error("lockstep_resend", exc)
                return
            self._last_advance_wall = time.monotonic()
            self._diag.increment("lockstep/resent")
            self._log.warn("lockstep/resent",
                           f"lockstep: no command for {self.params.lockstep_resend_s:g} s (wall "
                           f"time); re-sent the joint states and /clock of t={obs.t:.3f} s")

    def _on_realtime_tick(self) -> None:
        with self._lock:
            try:
                self._realtime_tick()
            except Exception as exc:  # noqa: BLE001 -- the clock must keep running
                self._internal_error("realtime_tick", exc)

    def _realtime_tick(self) -> None:
        if self._state != "playing":
            return
        now = time.monotonic()
        if self._wall_origin is None:
            self._wall_origin = now - self._dt  # the step ending now is due now
            if self._rt_first_wall is None:
                self._rt_first_wall = self._wall_origin
        due = int((now - self._wall_origin) / self._dt) - self._rt_step_index
        if due <= 0:
            return
        p = self.params
        if due > p.max_catchup_steps:
            skipped = due - p.max_catchup_steps
            self._wall_origin += skipped * self._dt  # give up the backlog; sim falls behind
            self._rt_skipped += skipped
            self._diag.increment("skipped_steps", skipped)
            due = p.max_catchup_steps
        clock_due = False
        for _ in range(due):
            self._rt_step_index += 1
            slot = self._wall_origin + self._rt_step_index * self._dt
            if time.monotonic() - slot > p.late_tick_tolerance_s:
                self._rt_late += 1
                self._diag.increment("late_ticks")
            self._rt_steps += 1
            self._step_once()
            clock_due |= self._clock_gate.due(self._steps)
            if self._state != "playing":
                break
        if clock_due:
            self._publish_clock()

    def _on_fast_tick(self) -> None:
        with self._lock:
            if self._state != "playing":
                self._pause_ticks()
                return
            try:
                self._step_once()
                if self._clock_gate.due(self._steps):
                    self._publish_clock()
            except Exception as exc:  # noqa: BLE001
                self._internal_error("fast_tick", exc)

    def _pause_ticks(self) -> None:
        if self.params.clock_mode == "fast" and self._tick_timer is not None:
            self._tick_timer.cancel()
        self._wall_origin = None

    def _resume_ticks(self) -> None:
        self._wall_origin = None
        self._rt_step_index = 0
        if self.params.clock_mode == "fast" and self._tick_timer is not None:
            self._tick_timer.reset()

    def _internal_error(self, where: str, exc: BaseException) -> None:
        """Count and log (rate-limited) an unexpected exception; the node carries on."""
        report_internal_error(self._diag, self._log, where, exc)

    # ---------------------------------------------------------------- commands
    def _reject(self, robot: str, reason: str, detail: str = "") -> None:
        self._diag.increment(f"{robot}/rejected/{reason}")
        self._log.warn(f"{robot}/{reason}",
                       f"{robot}: joint command rejected ({reason}{': ' + detail if detail else ''}); "
                       "holding the last valid target")

    def _on_command(self, robot: str, msg: JointTrajectory) -> None:
        with self._lock:
            try:
                self._handle_command(robot, msg)
            except Exception as exc:  # noqa: BLE001 -- no input may stop the bridge
                self._reject(robot, "internal", repr(exc))
            if self.params.clock_mode == "lockstep" and self._state == "playing" \
                    and self._lockstep_due(robot):
                try:
                    self._advance_period()
                except Exception as exc:  # noqa: BLE001
                    self._internal_error("lockstep", exc)

    def _lockstep_due(self, robot: str) -> bool:
        """Whether ``robot``'s command completes the period's set (ours, and iiwa_2 when external)."""
        waits_for = {OURS, THEIRS} if self._external_commanded else {OURS}
        if robot not in waits_for:
            return False
        self._lockstep_seen.add(robot)
        if self._lockstep_seen < waits_for:
            return False
        self._lockstep_seen.clear()
        return True

    def _handle_command(self, robot: str, msg: JointTrajectory) -> None:
        if self._state != "playing":
            self._diag.increment(f"{robot}/ignored/{self._state}")
            return
        if robot != OURS and self.sim.opponent != "external":
            self._diag.increment(f"{robot}/ignored/not_external")
            return
        data, reason = joint_command_from_msg(msg, self.topics[robot].joint_names)
        if data is None:
            self._reject(robot, reason)
            return
        p = self.params
        if data.t != 0.0:  # a zero stamp means "unstamped": no timing checks
            age = self.ros_time_s() - data.t
            if age > p.command_max_age_s:
                self._reject(robot, "stale", f"stamp {age * 1e3:.1f} ms old")
                return
            if -age > p.command_max_lead_s:
                self._reject(robot, "future", f"stamp {-age * 1e3:.1f} ms ahead; is use_sim_time set?")
                return
            if data.t < self._last_stamp.get(robot, -math.inf):
                self._reject(robot, "out_of_order")
                return
            if data.t < self._origin_s - 0.5 * self._dt:  # computed in the previous episode
                self._reject(robot, "stale", "stamped before this episode began")
                return
        horizon = data.time_from_start if data.time_from_start > 0.0 else self.sim.agent_dt
        if horizon > p.command_max_horizon_s:
            self._reject(robot, "bad_time", f"time_from_start {horizon:.3f} s")
            return
        t_target = self.sim.t + horizon
        t_start = None
        if data.t != 0.0:
            # as a joint trajectory controller does: the point is due time_from_start after
            # the header stamp, so a command that comes late is not stretched (and two that
            # come bunched together do not ask for twice the speed); one stamped ahead
            # (late < 0) starts at its stamp
            late = self.ros_time_s() - data.t
            if abs(late) > _ON_TIME_S:
                t_target -= late
                t_start = self.sim.t - late
        cmd = JointCommand(q=data.q, dq=data.dq, t_target=t_target, t_start=t_start)
        if data.next_q is not None:
            cmd = dataclasses.replace(cmd, next_q=data.next_q, next_dq=data.next_dq,
                                      next_t_target=t_target + data.next_time_from_start - horizon)
        res = self.sim.set_command(robot, cmd)
        if not res.accepted:
            self._reject(robot, res.reason)
            return
        if data.t != 0.0:
            self._last_stamp[robot] = data.t
        self._diag.increment(f"{robot}/accepted")
        if robot == THEIRS:
            self._external_commanded = True

    # ---------------------------------------------------------------- episodes
    def _reset_episode(self, task: str, seed: int) -> tuple[bool, str]:
        if task not in TASKS:
            return False, f"unknown task {task!r}; use one of {', '.join(TASKS)}"
        if self._episodes > 0:  # the next episode starts one period after the last stamp
            self._origin_s += self.sim.t + self.sim.agent_dt
        try:
            opponent = None if task != "match" or self.params.match_opponent == "task" \
                else self.params.match_opponent
            self.sim.reset(task, int(seed), opponent)
        except (AirliError, ValueError, TypeError) as exc:
            return False, f"sim reset failed: {exc}"
        self._rng = np.random.default_rng([int(seed), _MOCAP_STREAM])
        self._queue.clear()
        self._lockstep_seen.clear()
        self._external_commanded = False
        self._steps = 0
        for gate in (self._js_gate, self._mocap_gate, self._clock_gate):
            gate.reset()
        self._last_stamp.clear()
        self._rt_step_index = 0
        self._state = "playing" if self.params.autostart else "paused"
        self._publish_status(self.sim.observe().status, state="reset")
        self._sample(0)
        self._flush()
        self._clock_gate.due(0)
        self._publish_clock()
        if self._state == "playing":
            self._resume_ticks()
        else:
            self._pause_ticks()
        self._episodes += 1
        self._last_advance_wall = time.monotonic()
        self._diag.increment("resets")
        return True, f"task {task}, seed {seed}, {self._state}"

    def _on_reset(self, request: Reset.Request, response: Reset.Response) -> Reset.Response:
        with self._lock:
            try:
                ok, message = self._reset_episode(request.task, request.seed)
            except Exception as exc:  # noqa: BLE001 -- a service must answer, not stop the node
                ok, message = False, f"reset failed: {exc!r}"
                self._internal_error("reset", exc)
        response.success, response.message = ok, message
        if ok:
            self.get_logger().info(f"reset: {message}")
        else:
            self._log.warn("reset", f"reset refused: {message}")
        return response

    def _on_start(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        with self._lock:
            if self._state == "done":
                response.success, response.message = False, "the episode is over; call reset"
                return response
            if self._state != "playing":
                self._state = "playing"
                self._resume_ticks()
            self._publish_status(self.sim.observe().status)
            self._publish_clock()
        response.success, response.message = True, "playing"
        return response

    def _on_pause(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        with self._lock:
            if self._state == "playing":
                self._state = "paused"
                self._pause_ticks()
            self._publish_status(self.sim.observe().status)
            response.success, response.message = True, self._state
        return response

    # ------------------------------------------------------------------ status
    def _publish_status(self, status: Any, state: str | None = None) -> None:
        shown = state or ("paused" if self._state == "paused" else status.state)
        t = self.ros_time_s()
        for r in ROBOTS:
            other = THEIRS if r == OURS else OURS
            view = game_status_view(status, t, ours=r, theirs=other, state=shown)
            self._status_pubs[r].publish(game_status_to_msg(view))

    def _on_status_timer(self) -> None:
        with self._lock:
            try:
                self._publish_status(self.sim.observe().status)
            except Exception as exc:  # noqa: BLE001
                self._internal_error("status", exc)

    def _update_diagnostics(self, d: Diagnostics) -> None:
        with self._lock:
            self._fill_diagnostics(d)

    def _fill_diagnostics(self, d: Diagnostics) -> None:
        stats = self.tick_stats()
        d.set("clock_mode", self.params.clock_mode)
        d.set("state", self._state)
        d.set("task", self.sim.task)
        d.set("sim_time_s", float(self.sim.t))
        d.set("ros_time_s", float(self.ros_time_s()))
        if self.params.clock_mode == "realtime":
            d.set("realtime_rate_hz", stats["rate_hz"])
            d.set("realtime_late_fraction", stats["late_fraction"])
        board = self.sim.referee.status
        for robot in ROBOTS:
            for kind, steps in board.violations[robot].items():
                d.set(f"{robot}/violations/{kind}", int(steps))


# ----------------------------------------------------------------------- entry points
def realtime_late_tick_stats(
    duration_s: float,
    *,
    params: BridgeParams | None = None,
    sim: AirHockeySim | None = None,
) -> dict[str, float]:
    """Run the bridge in realtime mode in this process for ``duration_s``; measure its ticks.

    The node publishes everything it normally does (joint states, mocap, /clock,
    status) in its own rclpy context, so a caller's context is not disturbed.

    Args:
        duration_s: [s] wall time to run.
        params: bridge parameters (default params/bridge_node.yaml); clock_mode
            and autostart are forced to realtime / true.
        sim: the sim to wrap (default: built from the params).

    Returns:
        ``rate_hz`` (physics steps per wall second), ``late_fraction`` (steps done
        more than ``late_tick_tolerance_s`` after their slot, or skipped, over all
        slots) and ``ticks`` (physics steps done).
    """
    base = params if params is not None else load_bridge_params()
    base = dataclasses.replace(base, clock_mode="realtime", autostart=True)
    context = Context()
    rclpy.init(args=[], context=context)
    node: BridgeNode | None = None
    try:
        node = BridgeNode(base, sim=sim, context=context, node_name="sim_bridge_bench")
        executor = EventsExecutor(context=context)
        executor.add_node(node)
        # finite timeout: see airli_ros.nodes.common on EventsExecutor spinning
        executor.spin_until_future_complete(Future(), timeout_sec=float(duration_s))
        executor.remove_node(node)
        return node.tick_stats()
    finally:
        if node is not None:
            node.destroy_node()
        context.try_shutdown()


def build_arg_parser() -> argparse.ArgumentParser:
    """The command line of ``airli-sim-bridge`` (ROS arguments go after ``--ros-args``)."""
    parser = argparse.ArgumentParser(
        prog="airli-sim-bridge",
        description="MuJoCo air-hockey sim behind the real table's topics (joint states, "
                    "mocap, /clock, game status). Other nodes should run with use_sim_time:=true. "
                    "Any BridgeParams field can also be set with --ros-args -p name:=value.",
    )
    parser.add_argument("--clock-mode", choices=CLOCK_MODES,
                        help="realtime (1 kHz wall timer), lockstep (one control period per "
                             "iiwa_1 command) or fast (as fast as the physics runs)")
    parser.add_argument("--task", choices=TASKS, help="task of the first episode")
    parser.add_argument("--seed", type=int, help="seed of the first episode")
    parser.add_argument("--paused", action="store_true",
                        help="start paused; call ~/start (std_srvs/Trigger) to play")
    parser.add_argument("--params", default="bridge_node", metavar="FILE",
                        help="bridge node parameter file (default params/bridge_node.yaml)")
    parser.add_argument("--topics", metavar="FILE",
                        help="topics file, one section per robot (default: topics_file param)")
    parser.add_argument("--sim-params", metavar="FILE",
                        help="sim parameter file (default: sim_params_file param, bridge.yaml)")
    return parser


def _params_from_cli(ns: argparse.Namespace) -> BridgeParams:
    base = load_bridge_params(ns.params)
    changes: dict[str, Any] = {}
    if ns.clock_mode is not None:
        changes["clock_mode"] = ns.clock_mode
    if ns.task is not None:
        changes["task"] = ns.task
    if ns.seed is not None:
        changes["seed"] = ns.seed
    if ns.paused:
        changes["autostart"] = False
    if ns.topics is not None:
        changes["topics_file"] = ns.topics
    if ns.sim_params is not None:
        changes["sim_params_file"] = ns.sim_params
    data = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)} | changes
    return from_mapping(BridgeParams, data, where="command line")


def main(args: Sequence[str] | None = None) -> int:
    """Console entry point ``airli-sim-bridge``."""
    argv = list(sys.argv[1:] if args is None else args)
    ns = build_arg_parser().parse_args(remove_ros_args(["airli-sim-bridge", *argv])[1:])
    try:
        params = _params_from_cli(ns)
    except AirliError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return run_node(lambda: BridgeNode(params), ["airli-sim-bridge", *argv])


if __name__ == "__main__":
    sys.exit(main())
