"""Message <-> numpy conversions for the topics of the node graph.

Each message type has a small frozen data class of numpy arrays (SI units,
times in float seconds) and a pair ``X_to_msg(data) -> msg`` /
``X_from_msg(msg) -> data``. ``from_msg(to_msg(d))`` returns ``d`` exactly
(times exactly when they are whole nanoseconds below ~1e6 s, see
:func:`airli_ros.nodes.common.to_stamp`). The ``from_msg`` side never
raises on a malformed message: it returns ``None`` (or a reason for joint
commands), since it runs inside callbacks.

Frames: data classes carry the frame id of their header; puck, plan and
mallet messages are in the robot's base frame, mocap poses in the tracker's
``TableHome`` (see :mod:`airli_ros.core.topics`).
"""

from __future__ import annotations

import array
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from airli_msgs.msg import (
    ContactPlan,
    GameStatus,
    MalletReference,
    MalletTrajectory,
    Mode,
    PuckPrediction,
    PuckState,
)
from geometry_msgs.msg import PoseStamped, TransformStamped
from sensor_msgs.msg import JointState
from tf2_msgs.msg import TFMessage
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from airli_ros.nodes.common import (
    from_duration,
    from_stamp,
    split_seconds,
    to_duration,
    to_stamp,
)

__all__ = [
    "JOINT_COMMAND_REJECTIONS",
    "yaw_to_quat",
    "quat_to_yaw",
    "JointStateData",
    "joint_state_to_msg",
    "joint_state_into",
    "joint_state_from_msg",
    "JointCommandData",
    "joint_command_to_msg",
    "joint_command_from_msg",
    "PoseData",
    "pose_to_msg",
    "pose_from_msg",
    "TransformData",
    "tf_to_msg",
    "tf_from_msg",
    "find_transform",
    "mocap_pose_from_msg",
    "PuckStateData",
    "puck_state_to_msg",
    "puck_state_from_msg",
    "PuckPredictionData",
    "puck_prediction_to_msg",
    "puck_prediction_from_msg",
    "ModeData",
    "mode_to_msg",
    "mode_from_msg",
    "ContactPlanData",
    "contact_plan_to_msg",
    "contact_plan_from_msg",
    "MalletTrajectoryData",
    "mallet_trajectory_to_msg",
    "mallet_trajectory_from_msg",
    "MalletReferenceData",
    "mallet_reference_to_msg",
    "mallet_reference_from_msg",
    "GameStatusView",
    "game_status_to_msg",
    "game_status_from_msg",
    "game_status_view",
]

JOINT_COMMAND_REJECTIONS = ("empty_points", "wrong_names", "wrong_length", "nan", "bad_time")
"""Reasons :func:`joint_command_from_msg` gives for a message it cannot turn into a command."""


def _f64(x: Any) -> array.array:
    """A float64 sequence for a ``float64[]`` message field (fast path of rosidl setters)."""
    return array.array("d", np.ascontiguousarray(x, dtype=np.float64).ravel().tobytes())


def _vec(x: Any) -> np.ndarray:
    return np.array(x, dtype=float)


def _pair(a: float, b: float) -> np.ndarray:
    return np.array([a, b], dtype=float)


def yaw_to_quat(yaw: float) -> np.ndarray:
    """Rotation by ``yaw`` [rad] about z as a quaternion (x, y, z, w)."""
    return np.array([0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)])


def quat_to_yaw(quat: np.ndarray) -> float:
    """Yaw [rad] (rotation about z, in (-pi, pi]) of a quaternion (x, y, z, w)."""
    x, y, z, w = (float(v) for v in quat)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


# ------------------------------------------------------------------- joint state
@dataclass(frozen=True, eq=False)
class JointStateData:
    """Joint measurements of one robot.

    Attributes:
        t: [s] measurement time (header stamp).
        names: joint names, order of the arrays.
        q: (n,) [rad] positions.
        dq: (n,) [rad/s] velocities.
        tau: (n,) [N m] efforts, or (0,) when the source gives none.
        frame_id: header frame id (usually empty).
    """

    t: float
    names: tuple[str, ...]
    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray
    frame_id: str = ""


def joint_state_to_msg(data: JointStateData) -> JointState:
    """JointStateData -> sensor_msgs/JointState."""
    return joint_state_into(JointState(), data)


def joint_state_into(msg: JointState, data: JointStateData) -> JointState:
    """Write ``data`` into an existing JointState and return it.

    For 1 kHz publishers: reusing one message (names set once) costs about a
    third of building a new one. Publish it before writing the next sample.
    """
    if tuple(msg.name) != data.names:
        msg.name = list(data.names)
    stamp = msg.header.stamp
    stamp.sec, stamp.nanosec = split_seconds(data.t)
    msg.header.frame_id = data.frame_id
    msg.position = _f64(data.q)
    msg.velocity = _f64(data.dq)
    msg.effort = _f64(data.tau)
    return msg


def joint_state_from_msg(msg: JointState, names: Sequence[str] | None = None) -> JointStateData | None:
    """sensor_msgs/JointState -> JointStateData, reordered to ``names`` when given.

    Returns:
        None when a requested joint is missing or positions/velocities do not
        match the names in length (efforts may be absent: ``tau`` is then (0,)).
    """
    n = len(msg.name)
    if len(msg.position) != n or len(msg.velocity) != n or len(msg.effort) not in (0, n):
        return None
    q, dq, tau = _vec(msg.position), _vec(msg.velocity), _vec(msg.effort)
    got = tuple(msg.name)
    if names is not None and tuple(names) != got:
        index = {name: i for i, name in enumerate(got)}
        try:
            order = [index[name] for name in names]
        except KeyError:
            return None
        q, dq = q[order], dq[order]
        tau = tau[order] if tau.size else tau
        got = tuple(names)
    return JointStateData(t=from_stamp(msg.header.stamp), names=got, q=q, dq=dq, tau=tau,
                          frame_id=msg.header.frame_id)


# ----------------------------------------------------------------- joint command
@dataclass(frozen=True, eq=False)
class JointCommandData:
    """A joint command: reach (q, dq) ``time_from_start`` after the controller receives it.

    Attributes:
        t: [s] header stamp (time of the measurement the command was computed from).
        names: joint names, order of the arrays.
        q: (n,) [rad] target positions.
        dq: (n,) [rad/s] target velocities.
        time_from_start: [s] horizon of the target (the controller's 20 ms period).
        next_q, next_dq, next_time_from_start: an optional second point, the
            continuation the controller follows when the next command is late (None:
            one point).
    """

    t: float
    names: tuple[str, ...]
    q: np.ndarray
    dq: np.ndarray
    time_from_start: float
    next_q: np.ndarray | None = None
    next_dq: np.ndarray | None = None
    next_time_from_start: float = 0.0


def joint_command_to_msg(data: JointCommandData) -> JointTrajectory:
    """JointCommandData -> trajectory_msgs/JointTrajectory with one point (two with a
    continuation)."""
    msg = JointTrajectory()
    msg.header.stamp = to_stamp(data.t)
    msg.joint_names = list(data.names)
    point = JointTrajectoryPoint()
    point.positions = _f64(data.q)
    point.velocities = _f64(data.dq)
    point.time_from_start = to_duration(data.time_from_start)
    msg.points = [point]
    if data.next_q is not None and data.next_dq is not None:
        after = JointTrajectoryPoint()
        after.positions = _f64(data.next_q)
        after.velocities = _f64(data.next_dq)
        after.time_from_start = to_duration(data.next_time_from_start)
        msg.points.append(after)
    return msg


def joint_command_from_msg(
    msg: JointTrajectory, names: Sequence[str]
) -> tuple[JointCommandData | None, str]:
    """Check a JointTrajectory command message and turn its first point (and a second
    one, the continuation, when present) into a command.

    Message-level checks only (what the physics cannot see): points present,
    the joint names are exactly ``names`` (any order), positions and velocities
    one per joint, finite, ``time_from_start`` not negative (and increasing from the
    first point to the second). Limits and timing against the robot are the
    controller's checks. Points after the second are ignored.

    Args:
        msg: the received message.
        names: the robot's joint names; the result is in this order.

    Returns:
        (command, "") when usable, else (None, reason) with reason one of
        :data:`JOINT_COMMAND_REJECTIONS`.
    """
    if not msg.points:
        return None, "empty_points"
    got = list(msg.joint_names)
    if len(got) != len(set(got)) or set(got) != set(names):
        return None, "wrong_names"
    n = len(got)
    order = None
    if got != list(names):
        index = {name: i for i, name in enumerate(got)}
        order = [index[name] for name in names]
    points = []
    for point in msg.points[:2]:
        if len(point.positions) != n or len(point.velocities) != n:
            return None, "wrong_length"
        q, dq = _vec(point.positions), _vec(point.velocities)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))):
            return None, "nan"
        horizon = from_duration(point.time_from_start)
        if horizon < 0.0 or not math.isfinite(horizon) or (points and horizon <= points[0][2]):
            return None, "bad_time"
        if order is not None:
            q, dq = q[order], dq[order]
        points.append((q, dq, horizon))
    q, dq, horizon = points[0]
    nxt = points[1] if len(points) > 1 else (None, None, 0.0)
    return JointCommandData(t=from_stamp(msg.header.stamp), names=tuple(names), q=q, dq=dq,
                            time_from_start=horizon, next_q=nxt[0], next_dq=nxt[1],
                            next_time_from_start=nxt[2]), ""


# ------------------------------------------------------------------ mocap poses
@dataclass(frozen=True, eq=False)
class PoseData:
    """A stamped pose (mocap sample).

    Attributes:
        t: [s] measurement time.
        frame_id: frame the pose is expressed in (``TableHome`` for mocap).
        pos: (3,) [m] position.
        quat: (4,) orientation quaternion (x, y, z, w).
    """

    t: float
    frame_id: str
    pos: np.ndarray
    quat: np.ndarray

    @property
    def yaw(self) -> float:
        """[rad] rotation about z."""
        return quat_to_yaw(self.quat)


def pose_to_msg(data: PoseData) -> PoseStamped:
    """PoseData -> geometry_msgs/PoseStamped."""
    msg = PoseStamped()
    msg.header.stamp = to_stamp(data.t)
    msg.header.frame_id = data.frame_id
    p, o = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z = (float(v) for v in data.pos)
    o.x, o.y, o.z, o.w = (float(v) for v in data.quat)
    return msg


def pose_from_msg(msg: PoseStamped) -> PoseData:
    """geometry_msgs/PoseStamped -> PoseData."""
    p, o = msg.pose.position, msg.pose.orientation
    return PoseData(t=from_stamp(msg.header.stamp), frame_id=msg.header.frame_id,
                    pos=np.array([p.x, p.y, p.z]), quat=np.array([o.x, o.y, o.z, o.w]))


@dataclass(frozen=True, eq=False)
class TransformData:
    """One TF transform: the pose of ``child`` in ``parent``.

    Attributes:
        t: [s] measurement time.
        parent: parent frame (``TableHome`` for mocap).
        child: child frame (``Puck``).
        pos: (3,) [m] translation.
        quat: (4,) rotation quaternion (x, y, z, w).
    """

    t: float
    parent: str
    child: str
    pos: np.ndarray
    quat: np.ndarray

    def as_pose(self) -> PoseData:
        """The same sample as a PoseData in ``parent``."""
        return PoseData(t=self.t, frame_id=self.parent, pos=self.pos.copy(), quat=self.quat.copy())


def _transform_to_msg(data: TransformData) -> TransformStamped:
    tr = TransformStamped()
    tr.header.stamp = to_stamp(data.t)
    tr.header.frame_id = data.parent
    tr.child_frame_id = data.child
    p, o = tr.transform.translation, tr.transform.rotation
    p.x, p.y, p.z = (float(v) for v in data.pos)
    o.x, o.y, o.z, o.w = (float(v) for v in data.quat)
    return tr


def _transform_from_msg(tr: TransformStamped) -> TransformData:
    p, o = tr.transform.translation, tr.transform.rotation
    return TransformData(t=from_stamp(tr.header.stamp), parent=tr.header.frame_id,
                         child=tr.child_frame_id, pos=np.array([p.x, p.y, p.z]),
                         quat=np.array([o.x, o.y, o.z, o.w]))


def tf_to_msg(transforms: Sequence[TransformData]) -> TFMessage:
    """Transforms -> tf2_msgs/TFMessage."""
    return TFMessage(transforms=[_transform_to_msg(d) for d in transforms])


def tf_from_msg(msg: TFMessage) -> list[TransformData]:
    """tf2_msgs/TFMessage -> its transforms, in order."""
    return [_transform_from_msg(tr) for tr in msg.transforms]


def find_transform(msg: TFMessage, parent: str, child: str) -> TransformData | None:
    """The transform ``parent -> child`` in a TFMessage (the last one if repeated), or None."""
    for tr in reversed(msg.transforms):
        if tr.child_frame_id == child and tr.header.frame_id == parent:
            return _transform_from_msg(tr)
    return None


def mocap_pose_from_msg(msg: PoseStamped | TFMessage, parent: str, child: str) -> PoseData | None:
    """The mocap pose of ``child`` in ``parent`` from either puck source.

    Args:
        msg: a PoseStamped (its frame id must be ``parent`` or empty) or a TFMessage.
        parent: tracker frame (``TableHome``).
        child: tracked body (``Puck``); used for TF only.

    Returns:
        The pose, or None when the message does not carry it.
    """
    if isinstance(msg, TFMessage):
        tr = find_transform(msg, parent, child)
        return None if tr is None else tr.as_pose()
    if msg.header.frame_id not in ("", parent):
        return None
    pose = pose_from_msg(msg)
    return PoseData(t=pose.t, frame_id=parent, pos=pose.pos, quat=pose.quat)


# -------------------------------------------------------------------- puck belief
@dataclass(frozen=True, eq=False)
class PuckStateData:
    """Filtered puck belief.

    Attributes:
        t: [s] time of the mocap sample the belief refers to.
        frame_id: frame of pos/vel (our base frame by default).
        pos: (2,) [m] x, y.
        vel: (2,) [m/s] vx, vy.
        yaw: [rad] puck yaw.
        cov: (4, 4) covariance of (x, y, vx, vy) [SI squared].
        mode: dynamics mode of the last predict (PuckState.MODE_FREE/WALL/MALLET).
        valid: False while the belief is unusable.
        gated_count: mocap samples rejected by the gate since start.
        reset_count: re-initialisations since start.
    """

    t: float
    frame_id: str
    pos: np.ndarray
    vel: np.ndarray
    yaw: float
    cov: np.ndarray
    mode: int
    valid: bool
    gated_count: int
    reset_count: int


def puck_state_to_msg(data: PuckStateData) -> PuckState:
    """PuckStateData -> airli_msgs/PuckState."""
    msg = PuckState()
    msg.header.stamp = to_stamp(data.t)
    msg.header.frame_id = data.frame_id
    msg.x, msg.y = float(data.pos[0]), float(data.pos[1])
    msg.vx, msg.vy = float(data.vel[0]), float(data.vel[1])
    msg.yaw = float(data.yaw)
    msg.covariance = np.asarray(data.cov, dtype=np.float64).reshape(16)
    msg.mode = int(data.mode)
    msg.valid = bool(data.valid)
    msg.gated_count = int(data.gated_count)
    msg.reset_count = int(data.reset_count)
    return msg


def puck_state_from_msg(msg: PuckState) -> PuckStateData:
    """airli_msgs/PuckState -> PuckStateData."""
    return PuckStateData(
        t=from_stamp(msg.header.stamp), frame_id=msg.header.frame_id,
        pos=_pair(msg.x, msg.y), vel=_pair(msg.vx, msg.vy), yaw=msg.yaw,
        cov=np.array(msg.covariance, dtype=float).reshape(4, 4), mode=msg.mode, valid=msg.valid,
        gated_count=msg.gated_count, reset_count=msg.reset_count,
    )


@dataclass(frozen=True, eq=False)
class PuckPredictionData:
    """Puck mean and covariance rolled out from a belief.

    Attributes:
        t: [s] stamp of the belief the rollout starts from.
        frame_id: frame of the positions.
        t_offsets: (N,) [s] times after ``t``.
        pos: (N, 2) [m] mean positions.
        vel: (N, 2) [m/s] mean velocities.
        cov: (N, 4, 4) covariances of (x, y, vx, vy).
        p_goal_ours: probability of crossing our goal mouth within the horizon.
    """

    t: float
    frame_id: str
    t_offsets: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    cov: np.ndarray
    p_goal_ours: float


def puck_prediction_to_msg(data: PuckPredictionData) -> PuckPrediction:
    """PuckPredictionData -> airli_msgs/PuckPrediction."""
    msg = PuckPrediction()
    msg.header.stamp = to_stamp(data.t)
    msg.header.frame_id = data.frame_id
    pos, vel = np.asarray(data.pos, dtype=float), np.asarray(data.vel, dtype=float)
    msg.t = _f64(data.t_offsets)
    msg.x, msg.y = _f64(pos[:, 0]), _f64(pos[:, 1])
    msg.vx, msg.vy = _f64(vel[:, 0]), _f64(vel[:, 1])
    msg.covariance = _f64(data.cov)
    msg.p_goal_ours = float(data.p_goal_ours)
    return msg


def puck_prediction_from_msg(msg: PuckPrediction) -> PuckPredictionData | None:
    """airli_msgs/PuckPrediction -> PuckPredictionData; None when the arrays disagree in length."""
    n = len(msg.t)
    if any(len(a) != n for a in (msg.x, msg.y, msg.vx, msg.vy)) or len(msg.covariance) != 16 * n:
        return None
    return PuckPredictionData(
        t=from_stamp(msg.header.stamp), frame_id=msg.header.frame_id, t_offsets=_vec(msg.t),
        pos=np.column_stack([_vec(msg.x), _vec(msg.y)]).reshape(n, 2),
        vel=np.column_stack([_vec(msg.vx), _vec(msg.vy)]).reshape(n, 2),
        cov=_vec(msg.covariance).reshape(n, 4, 4), p_goal_ours=msg.p_goal_ours,
    )


# --------------------------------------------------------------------------- mode
@dataclass(frozen=True, eq=False)
class ModeData:
    """Behaviour mode.

    Attributes:
        t: [s] decision time.
        mode: Mode.HOME / SHOOT / DEFEND / PREPARE.
        reason: why the current mode was entered.
        dwell: [s] time spent in the current mode.
    """

    t: float
    mode: int
    reason: str
    dwell: float


def mode_to_msg(data: ModeData) -> Mode:
    """ModeData -> airli_msgs/Mode."""
    msg = Mode(mode=int(data.mode), reason=data.reason, dwell=float(data.dwell))
    msg.header.stamp = to_stamp(data.t)
    return msg


def mode_from_msg(msg: Mode) -> ModeData:
    """airli_msgs/Mode -> ModeData."""
    return ModeData(t=from_stamp(msg.header.stamp), mode=msg.mode, reason=msg.reason, dwell=msg.dwell)


# ------------------------------------------------------------------ contact plan
@dataclass(frozen=True, eq=False)
class ContactPlanData:
    """Planned mallet state at contact (base frame).

    Attributes:
        t: [s] planning time (stamp of the puck belief used).
        frame_id: frame of the positions.
        mode: Mode constant the plan serves.
        valid: False when no feasible contact was found (go home).
        contact_time: [s] absolute time of the contact.
        mallet_pos: (2,) [m] mallet centre at contact.
        mallet_vel: (2,) [m/s] mallet velocity at contact.
        puck_pos: (2,) [m] predicted puck position at contact.
        angle: [rad] contact angle on the contact circle.
        p_goal: predicted probability of scoring.
        expected_speed: [m/s] expected puck speed at the goal line.
        reason: text for logs.
    """

    t: float
    frame_id: str
    mode: int
    valid: bool
    contact_time: float
    mallet_pos: np.ndarray
    mallet_vel: np.ndarray
    puck_pos: np.ndarray
    angle: float
    p_goal: float
    expected_speed: float
    reason: str


def contact_plan_to_msg(data: ContactPlanData) -> ContactPlan:
    """ContactPlanData -> airli_msgs/ContactPlan."""
    msg = ContactPlan()
    msg.header.stamp = to_stamp(data.t)
    msg.header.frame_id = data.frame_id
    msg.mode = int(data.mode)
    msg.valid = bool(data.valid)
    msg.contact_time = to_stamp(data.contact_time)
    msg.mallet_x, msg.mallet_y = float(data.mallet_pos[0]), float(data.mallet_pos[1])
    msg.mallet_vx, msg.mallet_vy = float(data.mallet_vel[0]), float(data.mallet_vel[1])
    msg.puck_x, msg.puck_y = float(data.puck_pos[0]), float(data.puck_pos[1])
    msg.angle = float(data.angle)
    msg.p_goal = float(data.p_goal)
    msg.expected_speed = float(data.expected_speed)
    msg.reason = data.reason
    return msg


def contact_plan_from_msg(msg: ContactPlan) -> ContactPlanData:
    """airli_msgs/ContactPlan -> ContactPlanData."""
    return ContactPlanData(
        t=from_stamp(msg.header.stamp), frame_id=msg.header.frame_id, mode=msg.mode,
        valid=msg.valid, contact_time=from_stamp(msg.contact_time),
        mallet_pos=_pair(msg.mallet_x, msg.mallet_y), mallet_vel=_pair(msg.mallet_vx, msg.mallet_vy),
        puck_pos=_pair(msg.puck_x, msg.puck_y), angle=msg.angle, p_goal=msg.p_goal,
        expected_speed=msg.expected_speed, reason=msg.reason,
    )


# ------------------------------------------------------------------ mallet plans
@dataclass(frozen=True, eq=False)
class MalletTrajectoryData:
    """Planned mallet path (base frame).

    Attributes:
        t: [s] planning time.
        frame_id: frame of the positions.
        t_offsets: (N,) [s] times after ``t``.
        pos: (N, 2) [m].
        vel: (N, 2) [m/s].
        cost: cost of the chosen candidate.
        candidates: candidates evaluated this tick.
        braking: True when the braking candidate was chosen.
    """

    t: float
    frame_id: str
    t_offsets: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    cost: float
    candidates: int
    braking: bool


def mallet_trajectory_to_msg(data: MalletTrajectoryData) -> MalletTrajectory:
    """MalletTrajectoryData -> airli_msgs/MalletTrajectory."""
    msg = MalletTrajectory()
    msg.header.stamp = to_stamp(data.t)
    msg.header.frame_id = data.frame_id
    pos, vel = np.asarray(data.pos, dtype=float), np.asarray(data.vel, dtype=float)
    msg.t = _f64(data.t_offsets)
    msg.x, msg.y = _f64(pos[:, 0]), _f64(pos[:, 1])
    msg.vx, msg.vy = _f64(vel[:, 0]), _f64(vel[:, 1])
    msg.cost = float(data.cost)
    msg.candidates = int(data.candidates)
    msg.braking = bool(data.braking)
    return msg


def mallet_trajectory_from_msg(msg: MalletTrajectory) -> MalletTrajectoryData | None:
    """airli_msgs/MalletTrajectory -> MalletTrajectoryData; None when the arrays disagree."""
    n = len(msg.t)
    if any(len(a) != n for a in (msg.x, msg.y, msg.vx, msg.vy)):
        return None
    return MalletTrajectoryData(
        t=from_stamp(msg.header.stamp), frame_id=msg.header.frame_id, t_offsets=_vec(msg.t),
        pos=np.column_stack([_vec(msg.x), _vec(msg.y)]).reshape(n, 2),
        vel=np.column_stack([_vec(msg.vx), _vec(msg.vy)]).reshape(n, 2),
        cost=msg.cost, candidates=msg.candidates, braking=msg.braking,
    )


@dataclass(frozen=True, eq=False)
class MalletReferenceData:
    """Mallet state the joint QP should track at ``t`` (base frame).

    Attributes:
        t: [s] time the reference applies to.
        frame_id: frame of the vectors.
        pos: (2,) [m].
        vel: (2,) [m/s].
        acc: (2,) [m/s^2].
        brake: True when there is no plan and the arm should come to rest.
    """

    t: float
    frame_id: str
    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    brake: bool


def mallet_reference_to_msg(data: MalletReferenceData) -> MalletReference:
    """MalletReferenceData -> airli_msgs/MalletReference."""
    msg = MalletReference()
    msg.header.stamp = to_stamp(data.t)
    msg.header.frame_id = data.frame_id
    msg.x, msg.y = float(data.pos[0]), float(data.pos[1])
    msg.vx, msg.vy = float(data.vel[0]), float(data.vel[1])
    msg.ax, msg.ay = float(data.acc[0]), float(data.acc[1])
    msg.brake = bool(data.brake)
    return msg


def mallet_reference_from_msg(msg: MalletReference) -> MalletReferenceData:
    """airli_msgs/MalletReference -> MalletReferenceData."""
    return MalletReferenceData(
        t=from_stamp(msg.header.stamp), frame_id=msg.header.frame_id, pos=_pair(msg.x, msg.y),
        vel=_pair(msg.vx, msg.vy), acc=_pair(msg.ax, msg.ay), brake=msg.brake,
    )


# -------------------------------------------------------------------- game status
@dataclass(frozen=True)
class GameStatusView:
    """The referee's score board seen by one robot ("ours" = that robot).

    Attributes:
        t: [s] stamp.
        task: hit | defend | prepare | match.
        state: paused | playing | reset | done.
        step: 20 ms agent steps since reset.
        score_ours, score_theirs: goals.
        faults_ours, faults_theirs: faults.
        penalty_ours, penalty_theirs: accumulated penalty points.
        last_event: e.g. ``goal_ours``, ``penalty_theirs ee_position``, or "".
        success: task success so far (episode tasks; False otherwise).
    """

    t: float
    task: str
    state: str
    step: int
    score_ours: int
    score_theirs: int
    faults_ours: int
    faults_theirs: int
    penalty_ours: float
    penalty_theirs: float
    last_event: str
    success: bool


def game_status_to_msg(data: GameStatusView) -> GameStatus:
    """GameStatusView -> airli_msgs/GameStatus."""
    msg = GameStatus(
        task=data.task, state=data.state, step=int(data.step),
        score_ours=int(data.score_ours), score_theirs=int(data.score_theirs),
        faults_ours=int(data.faults_ours), faults_theirs=int(data.faults_theirs),
        penalty_ours=float(data.penalty_ours), penalty_theirs=float(data.penalty_theirs),
        last_event=data.last_event, success=bool(data.success),
    )
    msg.header.stamp = to_stamp(data.t)
    return msg


def game_status_from_msg(msg: GameStatus) -> GameStatusView:
    """airli_msgs/GameStatus -> GameStatusView."""
    return GameStatusView(
        t=from_stamp(msg.header.stamp), task=msg.task, state=msg.state, step=msg.step,
        score_ours=msg.score_ours, score_theirs=msg.score_theirs, faults_ours=msg.faults_ours,
        faults_theirs=msg.faults_theirs, penalty_ours=msg.penalty_ours,
        penalty_theirs=msg.penalty_theirs, last_event=msg.last_event, success=msg.success,
    )


def _relabel_event(text: str, ours: str, theirs: str) -> str:
    """'goal iiwa_1 detail' -> 'goal_ours detail' from the view of ``ours``."""
    parts = text.split(" ", 2)
    if len(parts) >= 2 and parts[1] in (ours, theirs):
        side = "ours" if parts[1] == ours else "theirs"
        return " ".join([f"{parts[0]}_{side}", *parts[2:]])
    return text


def game_status_view(
    status: Any, t: float, ours: str = "iiwa_1", theirs: str = "iiwa_2", state: str | None = None
) -> GameStatusView:
    """The referee's GameStatusData (per-robot dicts) seen from robot ``ours``.

    Args:
        status: an object with the GameStatusData attributes (task, state, step,
            score, faults, penalty dicts keyed by robot, last_event, success).
        t: [s] stamp.
        ours: robot whose view this is.
        theirs: the other robot.
        state: override of ``status.state`` (the bridge's "paused" / "reset").
    """
    return GameStatusView(
        t=t, task=status.task, state=state if state is not None else status.state,
        step=int(status.step),
        score_ours=int(status.score.get(ours, 0)), score_theirs=int(status.score.get(theirs, 0)),
        faults_ours=int(status.faults.get(ours, 0)), faults_theirs=int(status.faults.get(theirs, 0)),
        penalty_ours=float(status.penalty.get(ours, 0.0)),
        penalty_theirs=float(status.penalty.get(theirs, 0.0)),
        last_event=_relabel_event(status.last_event, ours, theirs),
        success=bool(status.success),
    )
