"""The fault injector of the chaos harness: a relay between the sim bridge and our nodes.

The bridge of a chaos run publishes our arm's joint states and the mocap TF under a
private prefix (``/chaos/raw``; :mod:`airli_ros.jobs.chaos` writes it a topics file);
this node republishes them on the names our nodes read and applies the active fault on
the way:

* mocap (the ``TableHome -> Puck`` transform only; the opponent's mallet passes): drop a
  fraction of samples, drop all (occlusion), extra Gaussian noise, outliers, duplicates,
  pairwise reordering, an added delay (latency spike);
* joint states: none at all (stale), every other one (half rate);
* ``/clock``: one sample stepped back (:meth:`FaultInjectorNode.jump_clock`), as a
  looping bag does; the bridge's next sample steps forward again;
* fuzzing: :meth:`FaultInjectorNode.publish_on` sends any message on any topic.

It also records, in sim time (the node runs on ``/clock``), what the measures need:
joint commands, mallet references, puck states, modes, contact plans, the game status,
the puck samples it relayed, the latest ``/diagnostics`` counters per node, and the
constraint check of every relayed joint state (the referee's rules:
:func:`sim_bridge.referee.constraint_violations`, at the joint-state rate rather than the
referee's 50 Hz). Callbacks never raise: a bad message is counted in
:attr:`Recording.internal_errors` and skipped.
"""

from __future__ import annotations

import heapq
import math
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from airli_msgs.msg import ContactPlan, GameStatus, MalletReference, PuckState
from airli_msgs.msg import Mode as ModeMsg
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from tf2_msgs.msg import TFMessage
from trajectory_msgs.msg import JointTrajectory

from airli_ros.core.geometry import RobotParams
from airli_ros.core.kinematics import IiwaKinematics
from airli_ros.core.topics import TopicsConfig
from airli_ros.nodes.common import (
    DIAGNOSTICS_TOPIC,
    QOS_CLOCK,
    QOS_COMMAND,
    QOS_DIAGNOSTICS,
    QOS_LATCHED,
    QOS_SENSOR,
    QOS_SENSOR_SUB,
    QOS_STATE,
    from_stamp,
    now_s,
    to_stamp,
)
from sim_bridge.referee import RobotCheckState, constraint_violations

__all__ = [
    "MOCAP_FAULTS",
    "JOINT_FAULTS",
    "MocapFaultParams",
    "Recording",
    "raw_topics",
    "FaultInjectorNode",
]

MOCAP_FAULTS = ("none", "dropout", "occlusion", "noise", "outlier", "duplicate", "reorder",
                "latency")
JOINT_FAULTS = ("none", "stale", "half_rate")
_OWN_JS_KEPT = 4096  # own joint states remembered (fuzzing sends 100 a second)


@dataclass(frozen=True)
class MocapFaultParams:
    """Sizes of the mocap faults (from params/chaos.yaml).

    Attributes:
        dropout: fraction of samples lost.
        noise_sigma_m: [m] sigma of the extra Gaussian noise per axis.
        outlier_m: [m] outlier offset in the table plane.
        outlier_rate: fraction of samples made outliers.
        delay_s: [s] extra delay of the latency spike.
    """

    dropout: float
    noise_sigma_m: float
    outlier_m: float
    outlier_rate: float
    delay_s: float


@dataclass
class Recording:
    """What the injector saw, in sim time [s]; each list holds tuples (see the field comments)."""

    commands: list[tuple[float, float, float]] = field(default_factory=list)  # recv, stamp, max|dq|
    references: list[tuple[float, float, bool]] = field(default_factory=list)  # recv, stamp, brake
    puck: list[tuple[float, float, bool]] = field(default_factory=list)  # recv, stamp, valid
    modes: list[tuple[float, int]] = field(default_factory=list)  # recv, mode
    plans: list[tuple[float, bool]] = field(default_factory=list)  # recv, valid
    status: list[tuple[float, int, float]] = field(default_factory=list)  # recv, theirs, penalty
    samples: list[tuple[float, float]] = field(default_factory=list)  # puck relayed: pub, stamp
    joint_states: list[float] = field(default_factory=list)  # relayed: pub time
    violations: list[tuple[float, str]] = field(default_factory=list)  # stamp, constraint type
    internal_errors: int = 0


def raw_topics(topics: TopicsConfig, prefix: str) -> dict[str, str]:
    """The bridge-side names of the relayed streams: field of TopicsConfig -> private name."""
    fields = ("joint_states", "tf_topic", "puck_pose", "opponent_mallet_pose")
    return {f: f"{prefix.rstrip('/')}{getattr(topics, f)}" for f in fields}


def _joint_state_key(msg: JointState) -> bytes:
    """A joint state's stamp, positions and velocities as bytes (NaN compares equal)."""
    stamp = np.array([msg.header.stamp.sec, msg.header.stamp.nanosec], dtype=np.int64)
    return b"|".join((stamp.tobytes(), np.asarray(msg.position, dtype=float).tobytes(),
                      np.asarray(msg.velocity, dtype=float).tobytes()))


def _counters(status: Any) -> dict[str, int]:
    out = {}
    for kv in status.values:
        try:
            out[str(kv.key)] = int(kv.value)
        except ValueError:
            continue
    return out


class FaultInjectorNode(Node):
    """Relays joint states and mocap with the active fault, records the graph's outputs."""

    def __init__(
        self,
        topics: TopicsConfig,
        raw: Mapping[str, str],
        robot: RobotParams,
        mocap: MocapFaultParams,
        *,
        context: Context | None = None,
        node_name: str = "chaos_injector",
        seed: int = 0,
        relay: bool = True,
    ) -> None:
        """Create the relay and the recorders.

        Args:
            topics: our robot's topic names (the names our nodes read).
            raw: the bridge-side names (:func:`raw_topics`).
            robot: limits and the EE box of the constraint check.
            mocap: sizes of the mocap faults.
            context: rclpy context.
            node_name: ROS node name.
            seed: seed of the fault draws (:meth:`reseed` per trial).
            relay: False: the bridge publishes on the real names; the node only listens
                (process, clock, load and fuzz faults need no relay), and
                :meth:`set_faults` accepts only ``"none"``.
        """
        super().__init__(node_name, context=context, start_parameter_services=False,
                         parameter_overrides=[Parameter("use_sim_time", Parameter.Type.BOOL, True)])
        self.topics = topics
        self.relay = relay
        self._robot = robot
        self._kin = IiwaKinematics(robot)
        self._mocap = mocap
        self._lock = threading.Lock()
        self._rng = np.random.default_rng(seed)
        self.rec = Recording()
        self._diag: dict[str, dict[str, int]] = {}
        self._mocap_fault = "none"
        self._joint_fault = "none"
        self._half_toggle = False
        self._held: TFMessage | None = None
        self._delayed: list[tuple[float, int, TFMessage]] = []
        self._seq = 0
        self._names = tuple(topics.joint_names)
        self._js_pub = self.create_publisher(JointState, topics.joint_states, QOS_SENSOR)
        self._tf_pub = self.create_publisher(TFMessage, topics.tf_topic, QOS_SENSOR)
        self._clock_pub = self.create_publisher(Clock, "/clock", QOS_CLOCK)
        self._fuzz_pubs: dict[tuple[str, type], Publisher] = {}
        # joint states this node published itself (fuzzing, direct mode: it listens on
        # the same topic); they are not the arm's, so the constraint check skips them
        self._own_js: dict[bytes, None] = {}  # insertion-ordered: the oldest goes first
        sub = self.create_subscription
        js_in = raw["joint_states"] if relay else topics.joint_states
        sub(JointState, js_in, self._on_joint_state, QOS_SENSOR_SUB)
        sub(TFMessage, raw["tf_topic"] if relay else topics.tf_topic, self._on_tf, QOS_SENSOR_SUB)
        sub(JointTrajectory, topics.joint_command, self._on_command, QOS_COMMAND)
        sub(MalletReference, topics.mallet_reference, self._on_reference, QOS_STATE)
        sub(PuckState, topics.puck_state, self._on_puck, QOS_STATE)
        sub(ModeMsg, topics.mode, self._on_mode, QOS_STATE)
        sub(ContactPlan, topics.contact_plan, self._on_plan, QOS_STATE)
        sub(GameStatus, topics.game_status, self._on_status, QOS_LATCHED)
        sub(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics, QOS_DIAGNOSTICS)

    # ------------------------------------------------------------------ control
    def now(self) -> float:
        """[s] the node's sim time."""
        return now_s(self)

    def reseed(self, seed: int) -> None:
        """New fault draws (one trial)."""
        with self._lock:
            self._rng = np.random.default_rng(seed)

    def set_faults(self, mocap: str = "none", joints: str = "none") -> None:
        """Activate a mocap and a joint-state fault (``"none"``: relay as is)."""
        if mocap not in MOCAP_FAULTS or joints not in JOINT_FAULTS:
            raise ValueError(f"unknown fault {mocap!r} / {joints!r}")
        if not self.relay and (mocap, joints) != ("none", "none"):
            raise ValueError("stream faults need the relay (relay=True)")
        with self._lock:
            self._mocap_fault, self._joint_fault = mocap, joints
            held, self._held = self._held, None
        if held is not None and mocap != "reorder":
            self._tf_pub.publish(held)

    def jump_clock(self, back_s: float) -> float:
        """Publish one ``/clock`` sample ``back_s`` before now; returns the time it jumped from."""
        t = self.now()
        self._clock_pub.publish(Clock(clock=to_stamp(max(t - back_s, 1e-3))))
        return t

    def publish_on(self, topic: str, msg: Any, qos: QoSProfile) -> None:
        """Publish ``msg`` on ``topic`` (a publisher per topic and type, made once)."""
        key = (topic, type(msg))
        pub = self._fuzz_pubs.get(key)
        if pub is None:
            pub = self._fuzz_pubs[key] = self.create_publisher(type(msg), topic, qos)
        if isinstance(msg, JointState) and not self.relay and topic == self.topics.joint_states:
            with self._lock:
                self._own_js[_joint_state_key(msg)] = None
                if len(self._own_js) > _OWN_JS_KEPT:
                    del self._own_js[next(iter(self._own_js))]
        pub.publish(msg)

    def snapshot(self) -> Recording:
        """A copy of the recording so far."""
        with self._lock:
            r = self.rec
            return Recording(list(r.commands), list(r.references), list(r.puck), list(r.modes),
                             list(r.plans), list(r.status), list(r.samples),
                             list(r.joint_states), list(r.violations), r.internal_errors)

    def clear(self) -> None:
        """Forget the recording (a new trial)."""
        with self._lock:
            self.rec = Recording()

    def diagnostics(self) -> dict[str, dict[str, int]]:
        """Latest /diagnostics counters per node (``iiwa_1/joint_qp`` -> key -> count)."""
        with self._lock:
            return {k: dict(v) for k, v in self._diag.items()}

    # ---------------------------------------------------------------- relaying
    def _on_joint_state(self, msg: JointState) -> None:
        try:
            t = self.now()
            with self._lock:
                fault = self._joint_fault
                self._half_toggle = not self._half_toggle
                drop = fault == "stale" or (fault == "half_rate" and self._half_toggle)
                if not drop:
                    self.rec.joint_states.append(t)
            self._check(msg)
            if not drop and self.relay:
                self._js_pub.publish(msg)
            self._flush_delayed(t)
        except Exception:  # noqa: BLE001 -- a relay must keep relaying
            self._count_error()

    def _check(self, msg: JointState) -> None:
        if tuple(msg.name) != self._names:
            return
        if self._own_js:
            with self._lock:
                own = _joint_state_key(msg) in self._own_js
            if own:
                return
        q = np.asarray(msg.position, dtype=float)
        dq = np.asarray(msg.velocity, dtype=float)
        arm = self._kin.forward(q)
        kinds = constraint_violations(
            RobotCheckState(q=q, dq=dq, ee_pos_base=arm.ee_pos, wrist_pos_base=arm.wrist_pos,
                            elbow_pos_base=arm.elbow_pos), self._robot)
        if kinds:
            stamp = from_stamp(msg.header.stamp)
            with self._lock:
                self.rec.violations.extend((stamp, k) for k in kinds)

    def _on_tf(self, msg: TFMessage) -> None:
        try:
            self._relay_tf(msg)
        except Exception:  # noqa: BLE001
            self._count_error()

    def _relay_tf(self, msg: TFMessage) -> None:
        t = self.now()
        puck_frame = self.topics.puck_frame
        idx = next((i for i, tr in enumerate(msg.transforms) if tr.child_frame_id == puck_frame),
                   None)
        if idx is None:
            if self.relay:
                self._tf_pub.publish(msg)
            return
        if not self.relay:
            with self._lock:
                self.rec.samples.append((t, from_stamp(msg.transforms[idx].header.stamp)))
            return
        p = self._mocap
        with self._lock:
            fault, rng = self._mocap_fault, self._rng
            lost = fault == "occlusion" or (fault == "dropout" and rng.random() < p.dropout)
            kick = np.zeros(2)
            if fault == "noise":
                kick = p.noise_sigma_m * rng.standard_normal(2)
            elif fault == "outlier" and rng.random() < p.outlier_rate:
                a = rng.uniform(-math.pi, math.pi)
                kick = p.outlier_m * np.array([math.cos(a), math.sin(a)])
        tr = msg.transforms[idx]
        if lost:
            msg.transforms = [x for i, x in enumerate(msg.transforms) if i != idx]
            if msg.transforms:
                self._tf_pub.publish(msg)
            return
        tr.transform.translation.x += float(kick[0])
        tr.transform.translation.y += float(kick[1])
        stamp = from_stamp(tr.header.stamp)
        if fault == "latency":
            with self._lock:
                heapq.heappush(self._delayed, (t + p.delay_s, self._seq, msg))
                self._seq += 1
            return
        if fault == "reorder":
            with self._lock:
                held, self._held = self._held, (None if self._held is not None else msg)
            if held is None:
                return  # wait for the next one, then send both in swapped order
            self._emit(msg, t, stamp)
            self._emit(held, t, from_stamp(self._puck_of(held).header.stamp))
            return
        self._emit(msg, t, stamp)
        if fault == "duplicate":
            self._emit(msg, t, stamp)

    def _puck_of(self, msg: TFMessage) -> Any:
        return next(tr for tr in msg.transforms if tr.child_frame_id == self.topics.puck_frame)

    def _emit(self, msg: TFMessage, t: float, stamp: float) -> None:
        self._tf_pub.publish(msg)
        with self._lock:
            self.rec.samples.append((t, stamp))

    def _flush_delayed(self, t: float) -> None:
        due = []
        with self._lock:
            while self._delayed and self._delayed[0][0] <= t:
                due.append(heapq.heappop(self._delayed)[2])
        for msg in due:
            self._emit(msg, t, from_stamp(self._puck_of(msg).header.stamp))

    # --------------------------------------------------------------- recording
    def _count_error(self) -> None:
        with self._lock:
            self.rec.internal_errors += 1

    def _on_command(self, msg: JointTrajectory) -> None:
        try:
            dq = np.asarray(msg.points[0].velocities, dtype=float) if msg.points else np.zeros(0)
            speed = float(np.max(np.abs(dq))) if dq.size else math.nan
            row = (self.now(), from_stamp(msg.header.stamp), speed)
            with self._lock:
                self.rec.commands.append(row)
        except Exception:  # noqa: BLE001
            self._count_error()

    def _on_reference(self, msg: MalletReference) -> None:
        row = (self.now(), from_stamp(msg.header.stamp), bool(msg.brake))
        with self._lock:
            self.rec.references.append(row)

    def _on_puck(self, msg: PuckState) -> None:
        row = (self.now(), from_stamp(msg.header.stamp), bool(msg.valid))
        with self._lock:
            self.rec.puck.append(row)

    def _on_mode(self, msg: ModeMsg) -> None:
        row = (self.now(), int(msg.mode))
        with self._lock:
            self.rec.modes.append(row)

    def _on_plan(self, msg: ContactPlan) -> None:
        row = (self.now(), bool(msg.valid))
        with self._lock:
            self.rec.plans.append(row)

    def _on_status(self, msg: GameStatus) -> None:
        row = (self.now(), int(msg.score_theirs), float(msg.penalty_ours))
        with self._lock:
            self.rec.status.append(row)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        try:
            for status in msg.status:
                owner = str(status.name).split(":", 1)[0].strip().strip("/")
                counters = _counters(status)
                with self._lock:
                    self._diag[owner] = counters
        except Exception:  # noqa: BLE001
            self._count_error()
