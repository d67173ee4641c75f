"""The puck estimator node: mocap puck samples in, filtered puck state and prediction out.

A thin wrapper around :class:`airli_ros.core.puck_ekf.PuckEKF` over a puck model
(the learned fit ``params/puck_dynamics.yaml`` or the physics baseline,
``puck_model``). Inputs, from the robot's topics file:

* the mocap puck pose in that robot's ``TableHome`` frame, as a
  ``geometry_msgs/PoseStamped`` (``puck_source: pose``) or as the transform
  ``TableHome -> Puck`` in a ``tf2_msgs/TFMessage`` (``puck_source: tf``), converted
  to our base frame;
* ``sensor_msgs/JointState`` of our arm: the mallet's position and velocity by forward
  kinematics (:class:`~airli_ros.core.kinematics.IiwaKinematics`), extrapolated to
  each mocap sample's stamp, feed the filter's mallet mode.

Outputs: ``airli_msgs/PuckState`` once per mocap sample, stamped with the sample's
stamp (never older than the last one published), in our base frame; one more with
``valid = false`` stamped at the node clock when the belief is lost (no valid sample
for the filter's loss timeout); ``airli_msgs/PuckPrediction`` at
``prediction_rate_hz`` on the node's ROS clock: the mean and covariance rolled out with
rim contacts from the latest posterior (stamped with its time) until our goal line or
the horizon, with the probability of crossing our goal mouth; an empty prediction
(no points) while the belief is unusable. Rollouts (5-10 ms each) run in a child
process (``prediction_process``), handed over by a worker thread that waits on a pipe
without holding the GIL, so that a mocap sample never waits behind one; if the child
dies, the thread rolls out itself (``prediction_process_failures``). They run only
while the prediction topic has a subscriber (``predictions_unread`` counts the ticks
skipped; no node of the graph reads it, viewers and recorders do).

Time: stamps are the measurement's; the node clock (``use_sim_time`` honoured) only
rejects samples stamped in the future and drives the prediction timer and the loss
announcement. Bad input never raises in a callback: NaN/inf, a wrong frame id,
duplicate, out-of-order and future stamps, positions off the table, jumps (gated,
then re-initialised when they persist), long occlusions (re-initialised) are counted
in ``/diagnostics`` (``rejected/<reason>``, ``gated``, ``resets/<reason>``) with one
rate-limited log line per reason, and never turn into a NaN on a topic.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import math
import multiprocessing
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
from airli_msgs.msg import PuckPrediction, PuckState
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from scipy.special import ndtr
from sensor_msgs.msg import JointState
from tf2_msgs.msg import TFMessage

from airli_ros.core.errors import AirliError
from airli_ros.core.geometry import TableGeometry, load_robot, load_table
from airli_ros.core.kinematics import IiwaKinematics
from airli_ros.core.params import load_section, param
from airli_ros.core.puck_dynamics import (
    LearnedPuckModel,
    MalletState,
    PiecewiseLinearPuckModel,
    load_puck_model,
)
from airli_ros.core.puck_ekf import (
    Belief,
    EstimatorConfig,
    PuckEKF,
    UpdateStatus,
    load_estimator_config,
)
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
    PuckPredictionData,
    PuckStateData,
    find_transform,
    joint_state_from_msg,
    pose_from_msg,
    puck_prediction_to_msg,
    puck_state_to_msg,
    quat_to_yaw,
)

__all__ = [
    "MODEL_CHOICES",
    "NODE_REJECTIONS",
    "PuckEstimatorParams",
    "load_puck_estimator_params",
    "make_puck_model",
    "PuckEstimatorNode",
    "build_arg_parser",
    "main",
]

MODEL_CHOICES = ("auto", "learned", "physics")
NODE_REJECTIONS = ("wrong_frame", "joint_state")
"""Reasons the node itself rejects a message (the filter's are UpdateStatus values)."""

_TIME_REJECTIONS = (UpdateStatus.REJECTED_DUPLICATE, UpdateStatus.REJECTED_OUT_OF_ORDER,
                    UpdateStatus.REJECTED_FUTURE)
_RESTARTS = (UpdateStatus.INITIALISING, UpdateStatus.INITIALISED)


@dataclass(frozen=True)
class PuckEstimatorParams:
    """Parameters of the puck estimator node (``params/puck_estimator_node.yaml``)."""

    topics_file: str = param("topics_sim", doc="topics file (one section per robot)")
    robot: str = param("iiwa_1", doc="section of the topics file this node plays for")
    puck_model: str = param("auto", choices=MODEL_CHOICES,
                            doc="learned fit, physics baseline, or learned when the fit exists")
    dynamics_file: str = param("puck_dynamics", doc="learned fit (params/ stem or path)")
    physics_file: str = param("puck_physics", doc="physics constants and contact settings")
    estimator_file: str = param("estimator", doc="EKF parameters")
    table_file: str = param("table", doc="table geometry")
    robot_file: str = param("robot", doc="robot facts (mallet kinematics)")
    prediction_rate_hz: float = param(50.0, unit="Hz", lo=0.0, hi=1000.0,
                                      doc="PuckPrediction rate on ROS time (0: none)")
    prediction_horizon_s: float = param(1.0, unit="s", lo=0.0, hi=10.0)
    prediction_dt_s: float = param(0.04, unit="s", lo=0.001, hi=1.0)
    prediction_max_substep_s: float = param(0.08, unit="s", lo=1e-4, hi=0.1)
    goal_samples: int = param(0, lo=0, hi=100000,
                              doc="Monte-Carlo rollouts for p_goal_ours (0: Gaussian at the line)")
    goal_seed: int = param(0, lo=0, hi=2**31 - 1)
    mallet_max_age_s: float = param(0.05, unit="s", lo=0.0, hi=10.0,
                                    doc="older joint states give the filter no mallet")
    diagnostics_period_s: float = param(1.0, unit="s", lo=0.05, hi=60.0)
    log_period_s: float = param(2.0, unit="s", lo=0.0, hi=3600.0,
                                doc="one warning per bad-input reason per period")
    switch_interval_s: float = param(0.0002, unit="s", lo=1e-5, hi=0.1,
                                     doc="Python thread switch interval while predicting")
    prediction_process: bool = param(
        True, doc="roll out predictions in a child process (false: on the worker thread)")
    prediction_timeout_s: float = param(
        2.0, unit="s", lo=0.01, hi=60.0,
        doc="a child that has not answered a rollout in this long is taken for dead")
    timing_window: int = param(2000, lo=10, hi=1000000,
                               doc="samples kept for the processing-time figures")


def load_puck_estimator_params(path: str | Path = "puck_estimator_node") -> PuckEstimatorParams:
    """Load :class:`PuckEstimatorParams` from params/puck_estimator_node.yaml (or a file)."""
    return load_section(PuckEstimatorParams, path)


def make_puck_model(
    params: PuckEstimatorParams, table: TableGeometry, *, max_substep: float | None = None
) -> PiecewiseLinearPuckModel:
    """The puck model ``params.puck_model`` selects.

    Args:
        params: node parameters (model choice and files).
        table: table geometry.
        max_substep: [s] override of the contact settings' longest sub-step.

    Raises:
        ConfigError / ModelError: a missing or bad file (``learned`` without a fit).
    """
    return load_puck_model(params.puck_model, table, physics_file=params.physics_file,
                           dynamics_file=params.dynamics_file, max_substep=max_substep)


@dataclass(frozen=True)
class _PredictionJob:
    """A posterior to roll out on the worker thread."""

    t: float
    mean: np.ndarray
    cov: np.ndarray


@dataclass(frozen=True)
class _Rollout:
    """What a prediction rollout needs besides the posterior (picklable: it goes to the
    child process whole)."""

    model: PiecewiseLinearPuckModel
    horizon: float
    dt: float
    goal_x: float
    goal_y: float
    goal_half: float
    goal_samples: int
    frame_id: str

    def __call__(self, job: _PredictionJob, rng: np.random.Generator) -> PuckPredictionData:
        m = self.model
        roll = m.rollout(job.mean, job.cov, horizon=self.horizon, dt=self.dt,
                         until_x=self.goal_x)
        if self.goal_samples > 0:
            mc = m.sample_rollouts(job.mean, job.cov, self.goal_samples, rng,
                                   horizon=self.horizon, dt=self.dt, until_x=self.goal_x)
            p_goal = mc.p_cross_within(self.goal_y - self.goal_half, self.goal_y + self.goal_half)
        else:
            p_goal = self._p_goal_gaussian(roll.crossed, roll.state_cross, roll.cov_cross)
        ok = bool(np.all(np.isfinite(roll.mean)) and np.all(np.isfinite(roll.cov)))
        n = roll.t.size if ok else 0
        return PuckPredictionData(
            t=job.t, frame_id=self.frame_id, t_offsets=roll.t[:n],
            pos=roll.mean[:n, :2], vel=roll.mean[:n, 2:], cov=roll.cov[:n],
            p_goal_ours=p_goal if math.isfinite(p_goal) else 0.0)

    def _p_goal_gaussian(self, crossed: bool, state: np.ndarray, cov: np.ndarray) -> float:
        """P(|y| <= goal half width) for the mean's crossing of our goal line, else 0."""
        if not crossed or not (np.all(np.isfinite(state)) and np.all(np.isfinite(cov))):
            return 0.0
        sd = math.sqrt(max(float(cov[1, 1]), 0.0))
        y = float(state[1]) - self.goal_y
        if sd <= 0.0:
            return float(abs(y) <= self.goal_half)
        return float(ndtr((self.goal_half - y) / sd) - ndtr((-self.goal_half - y) / sd))


def _rollout_server(conn: Connection, rollout: _Rollout, seed: int) -> None:
    """Child process: answer each posterior sent on ``conn`` with its rollout, until
    ``None`` or the parent's end of the pipe closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    rng = np.random.default_rng(seed)
    conn.send("ready")
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        try:
            conn.send(rollout(job, rng))
        except Exception as exc:  # noqa: BLE001 -- reported to the parent, never fatal
            conn.send(exc)


class _RolloutProcess:
    """A child process that rolls out predictions (see :func:`_rollout_server`)."""

    def __init__(self, rollout: _Rollout, seed: int, timeout: float) -> None:
        ctx = multiprocessing.get_context("spawn")  # never fork a process holding DDS threads
        self._conn, child = ctx.Pipe()
        self._timeout = timeout
        self._proc = ctx.Process(target=_rollout_server, args=(child, rollout, seed),
                                 name="puck-prediction-rollouts", daemon=True)
        self._proc.start()
        child.close()
        self._ready = False  # the child says so once its imports are done

    @property
    def ready(self) -> bool:
        """Whether the child has started (until then the caller rolls out itself)."""
        if not self._ready and self._conn.poll(0):
            try:
                self._ready = self._conn.recv() == "ready"
            except (EOFError, OSError):
                return False
        return self._ready

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    def predict(self, job: _PredictionJob) -> PuckPredictionData:
        """The rollout of ``job`` (the child must be :attr:`ready`); raises RuntimeError
        when the child does not answer."""
        try:
            self._conn.send(job)
            if not self._conn.poll(self._timeout):
                raise RuntimeError(f"no answer from the rollout process in {self._timeout:g} s")
            out = self._conn.recv()
        except (EOFError, OSError) as exc:
            raise RuntimeError(f"rollout process gone ({exc})") from exc
        if isinstance(out, Exception):
            raise RuntimeError(f"rollout failed in the child: {out!r}")
        return out

    def close(self) -> None:
        try:
            self._conn.send(None)
        except (OSError, BrokenPipeError):
            pass
        self._proc.join(timeout=2.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout=2.0)
        self._conn.close()


class PuckEstimatorNode(Node):
    """Filters the mocap puck of one robot's view (see the module docstring)."""

    def __init__(
        self,
        params: PuckEstimatorParams | None = None,
        *,
        topics: TopicsConfig | None = None,
        model: PiecewiseLinearPuckModel | None = None,
        estimator: EstimatorConfig | None = None,
        table: TableGeometry | None = None,
        context: Context | None = None,
        node_name: str = "puck_estimator",
        namespace: str | None = None,
        parameter_overrides: Sequence[Parameter] | None = None,
    ) -> None:
        """Build the node.

        Args:
            params: defaults of the node's ROS parameters (default
                params/puck_estimator_node.yaml).
            topics: topic names (default: ``params.robot``'s section of ``params.topics_file``).
            model: the puck model (default: :func:`make_puck_model`).
            estimator: EKF parameters (default ``params.estimator_file``).
            table: table geometry (default ``params.table_file``).
            context: rclpy context (default the global one).
            node_name: ROS node name.
            namespace: ROS namespace (default: the one from the command line, if any).
            parameter_overrides: ROS parameter overrides (tests).

        Raises:
            ConfigError / ModelError: bad parameters, topics, model or table files.
        """
        kwargs: dict[str, Any] = {"context": context,
                                  "parameter_overrides": list(parameter_overrides or [])}
        if namespace is not None:
            kwargs["namespace"] = namespace
        super().__init__(node_name, **kwargs)
        self._worker: threading.Thread | None = None
        self._remote: _RolloutProcess | None = None
        try:
            self._setup(params, topics, model, estimator, table)
        except BaseException:
            self.destroy_node()
            raise

    def _setup(
        self,
        params: PuckEstimatorParams | None,
        topics: TopicsConfig | None,
        model: PiecewiseLinearPuckModel | None,
        estimator: EstimatorConfig | None,
        table: TableGeometry | None,
    ) -> None:
        self.params = declare_params(
            self, params if params is not None else load_puck_estimator_params())
        p = self.params
        self.topics = topics if topics is not None else load_topics(p.topics_file, p.robot)
        self.table = table if table is not None else load_table(p.table_file)
        self.model = model if model is not None else make_puck_model(p, self.table)
        self.estimator = estimator if estimator is not None else load_estimator_config(
            p.estimator_file)
        self.ekf = PuckEKF(self.estimator, self.model, self.table)
        self._prediction_model = self._make_prediction_model()
        self.kinematics = IiwaKinematics(load_robot(p.robot_file))
        goal_x = self.table.base_offset_x - (self.table.x_rim - self.table.puck_radius)
        self._rollout = _Rollout(
            model=self._prediction_model, horizon=p.prediction_horizon_s,
            dt=p.prediction_dt_s, goal_x=goal_x,
            goal_y=float(self.table.table_to_base(np.zeros(2))[1]),
            goal_half=self.table.goal_half_width, goal_samples=p.goal_samples,
            frame_id=self.topics.base_frame)
        self._rng = np.random.default_rng(p.goal_seed)
        # joint state of our arm: (stamp, q, dq); mallet from it, cached per stamp
        self._joints: tuple[float, np.ndarray, np.ndarray] | None = None
        self._mallet_cache: tuple[float, np.ndarray, np.ndarray] | None = None
        self._last_pub_t: float | None = None
        self._loss_announced = True  # nothing to announce before the first valid state
        self._yaw = 0.0
        self._timings: collections.deque[tuple[float, float, float]] = collections.deque(
            maxlen=p.timing_window)
        self._rate_mark = (time.monotonic(), 0)
        self._log = RateLimitedLog(self, p.log_period_s)
        self._diag = Diagnostics(self, f"{self.get_fully_qualified_name().lstrip('/')}: puck",
                                 p.diagnostics_period_s, before_publish=self._fill_diagnostics)
        for key in ("samples", "states_published", "predictions_published", "losses_announced"):
            self._diag.increment(key, 0)
        self._state_pub = self.create_publisher(PuckState, self.topics.puck_state, QOS_STATE)
        self._pred_pub = self.create_publisher(PuckPrediction, self.topics.puck_prediction,
                                               QOS_STATE)
        t = self.topics
        if t.puck_source == "pose":
            self.create_subscription(PoseStamped, t.puck_pose, self._on_pose, QOS_SENSOR_SUB)
            source = f"{t.puck_pose} (PoseStamped in {t.table_frame})"
        else:
            self.create_subscription(TFMessage, t.tf_topic, self._on_tf, QOS_SENSOR_SUB)
            source = f"{t.tf_topic} ({t.table_frame} -> {t.puck_frame})"
        self.create_subscription(JointState, t.joint_states, self._on_joints, QOS_SENSOR_SUB)
        self._job: _PredictionJob | None = None
        self._job_cond = threading.Condition()
        self._stopping = False
        if p.prediction_rate_hz > 0.0:
            if p.prediction_process:
                self._remote = _RolloutProcess(self._rollout, p.goal_seed,
                                               p.prediction_timeout_s)
            # a rollout on the worker (no child, or after it died) holds the GIL for up
            # to the switch interval while a mocap sample waits: keep that wait short
            # (process-wide, never lengthened)
            sys.setswitchinterval(min(sys.getswitchinterval(), p.switch_interval_s))
            self._worker = threading.Thread(target=self._prediction_worker, daemon=True,
                                            name="puck-prediction")
            self._worker.start()
            self._timer = create_control_timer(self, 1.0 / p.prediction_rate_hz,
                                               self._on_prediction_tick)
        clock = "sim" if self.get_parameter("use_sim_time").value else "wall"
        self.get_logger().info(
            f"puck estimator up: {source} -> {t.puck_state}, {t.puck_prediction} at "
            f"{p.prediction_rate_hz:g} Hz ({clock} time), {self.model_kind} puck model, "
            f"frame {t.base_frame}")

    # ----------------------------------------------------------------- read side
    @property
    def diagnostics(self) -> Diagnostics:
        """The node's diagnostics (node-level counters; see :meth:`counters`)."""
        return self._diag

    @property
    def model_kind(self) -> str:
        """"learned" or "physics"."""
        return "learned" if isinstance(self.model, LearnedPuckModel) else "physics"

    def counters(self) -> dict[str, int]:
        """Node and filter counters: samples, updates, gated, resets[/reason],
        rejected/<reason>, published states and predictions, internal errors."""
        c = self.ekf.counters
        out = self._diag.counters()
        out.update({"updates": c.updates, "gated": c.gated, "resets": c.resets,
                    "initialisations": c.initialisations, "mallet_ignored": c.mallet_ignored,
                    "inflated": c.inflated})
        out.update({f"resets/{k}": v for k, v in c.resets_by_reason.items()})
        out.update({f"rejected/{k}": v for k, v in c.rejected.items()})
        return out

    def timings(self) -> list[tuple[float, float, float]]:
        """Recent published mocap samples as (stamp [s], callback entry [s], after the
        publish [s]), the last two in ``time.perf_counter`` time (processing-time
        figures, latency benchmarks)."""
        return list(self._timings)

    # -------------------------------------------------------------------- inputs
    def _internal_error(self, where: str, exc: BaseException) -> None:
        report_internal_error(self._diag, self._log, where, exc)

    def _reject(self, reason: str, detail: str) -> None:
        self._diag.increment(f"rejected/{reason}")
        self._log.warn(f"rejected/{reason}", f"mocap sample rejected ({reason}: {detail})")

    def _on_pose(self, msg: PoseStamped) -> None:
        t_in = time.perf_counter()
        try:
            frame = msg.header.frame_id
            if frame not in ("", self.topics.table_frame):
                self._diag.increment("samples")
                self._reject("wrong_frame", f"frame_id {frame!r}, expected "
                                            f"{self.topics.table_frame!r}")
                return
            pose = pose_from_msg(msg)
            self._process(pose.t, pose.pos, pose.quat, t_in)
        except Exception as exc:  # noqa: BLE001 -- no input may stop the node
            self._internal_error("mocap", exc)

    def _on_tf(self, msg: TFMessage) -> None:
        t_in = time.perf_counter()
        try:
            t = self.topics
            tr = find_transform(msg, t.table_frame, t.puck_frame)
            if tr is None:
                others = [x.header.frame_id for x in msg.transforms
                          if x.child_frame_id == t.puck_frame]
                if others:  # the puck, but in another frame
                    self._diag.increment("samples")
                    self._reject("wrong_frame", f"{others[-1]!r} -> {t.puck_frame}, expected "
                                                f"{t.table_frame!r}")
                return  # other bodies only (the opponent's mallet)
            self._process(tr.t, tr.pos, tr.quat, t_in)
        except Exception as exc:  # noqa: BLE001 -- no input may stop the node
            self._internal_error("mocap", exc)

    def _on_joints(self, msg: JointState) -> None:
        try:
            data = joint_state_from_msg(msg, self.topics.joint_names)
            if data is None or not (np.all(np.isfinite(data.q)) and np.all(np.isfinite(data.dq))):
                self._diag.increment("rejected/joint_state")
                self._log.warn("rejected/joint_state",
                               "joint state rejected (names, lengths or NaN/inf)")
                return
            self._joints = (data.t, data.q, data.dq)
        except Exception as exc:  # noqa: BLE001
            self._internal_error("joint_state", exc)

    def mallet_at(self, t: float) -> MalletState | None:
        """Our mallet at ``t`` [s] from the latest joint state, or None when too old."""
        js = self._joints
        if js is None or not math.isfinite(t) or abs(t - js[0]) > self.params.mallet_max_age_s:
            return None
        if self._mallet_cache is None or self._mallet_cache[0] != js[0]:
            arm = self.kinematics.forward_with_jacobians(js[1])
            self._mallet_cache = (js[0], arm.state.mallet_pos[:2].copy(), arm.ee[:2] @ js[2])
        _, pos, vel = self._mallet_cache
        return MalletState(pos + vel * (t - js[0]), vel)

    def _process(self, t: float, pos: np.ndarray, quat: np.ndarray, t_in: float) -> None:
        try:
            self._process_sample(t, pos, quat, t_in)
        finally:  # counted once done, published state included
            self._diag.increment("samples")

    def _process_sample(self, t: float, pos: np.ndarray, quat: np.ndarray, t_in: float) -> None:
        z = self.table.table_to_base(np.asarray(pos, dtype=float)[:2])
        yaw = quat_to_yaw(quat) if np.all(np.isfinite(quat)) else math.nan
        if math.isfinite(yaw):
            self._yaw = yaw
        clock = now_s(self)
        status = self.ekf.update(t, z, mallet=self.mallet_at(t),
                                 t_now=clock if clock > 0.0 else None)
        self._note(status, t, z)
        if status in _TIME_REJECTIONS or not math.isfinite(t):
            return
        if self._last_pub_t is not None and t <= self._last_pub_t and status not in _RESTARTS:
            return
        self._publish_state(self.ekf.belief_at(t), t)
        self._timings.append((t, t_in, time.perf_counter()))

    def _note(self, status: UpdateStatus, t: float, z: np.ndarray) -> None:
        if status.rejected:
            self._log.warn(f"rejected/{status.value}",
                           lambda: f"mocap sample rejected ({status.value}: stamp {t:.6f} s, "
                                   f"z {z})")
        elif status == UpdateStatus.GATED:
            self._log.warn("gated", lambda: f"mocap sample gated (stamp {t:.6f} s, z {z}); "
                                            f"{self.ekf.counters.gated} so far")
        elif status == UpdateStatus.INITIALISED and self.ekf.counters.resets:
            self._log.warn("reset", f"puck re-acquired at {t:.6f} s "
                                    f"(resets {self.ekf.counters.resets_by_reason})")

    # ------------------------------------------------------------------- outputs
    def _publish_state(self, b: Belief, t: float) -> None:
        mean, cov = b.mean, b.cov
        valid = b.valid
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
            self._diag.increment("nonfinite_belief")
            mean = np.concatenate([self.table.table_to_base(np.zeros(2)), np.zeros(2)])
            cov = np.diag(self.estimator.unknown_cov_diag)
            valid = False
        c = self.ekf.counters
        self._state_pub.publish(puck_state_to_msg(PuckStateData(
            t=t, frame_id=self.topics.base_frame, pos=mean[:2], vel=mean[2:], yaw=self._yaw,
            cov=cov, mode=int(b.mode), valid=valid, gated_count=c.gated,
            reset_count=c.resets)))
        self._last_pub_t = t
        self._diag.increment("states_published")
        if valid:
            self._loss_announced = False

    def _on_prediction_tick(self) -> None:
        try:
            self._prediction_tick()
        except Exception as exc:  # noqa: BLE001 -- the loop degrades: no prediction this tick
            self._internal_error("prediction", exc)

    def _prediction_tick(self) -> None:
        now = now_s(self)
        ekf = self.ekf
        stale = (not ekf.valid or not math.isfinite(ekf.t_state)
                 or (now > 0.0 and now - ekf.t_state > self.estimator.loss_timeout))
        if stale:
            if not self._loss_announced and ekf.valid and (self._last_pub_t is None
                                                           or now > self._last_pub_t):
                b = ekf.belief_at(now)  # invalid: older than the loss timeout
                self._publish_state(Belief(t=now, mean=b.mean, cov=b.cov, valid=False,
                                           mode=b.mode), now)
                self._diag.increment("losses_announced")
                self._log.warn("lost", f"puck lost: no valid mocap sample since "
                                       f"{ekf.t_state:.3f} s (now {now:.3f} s)")
                self._loss_announced = True
            if not self._prediction_read():
                return
            self._pred_pub.publish(puck_prediction_to_msg(PuckPredictionData(
                t=now, frame_id=self.topics.base_frame, t_offsets=np.zeros(0),
                pos=np.zeros((0, 2)), vel=np.zeros((0, 2)), cov=np.zeros((0, 4, 4)),
                p_goal_ours=0.0)))
            self._diag.increment("predictions_published")
            return
        if not self._prediction_read():
            return
        b = ekf.belief_at(ekf.t_state)
        with self._job_cond:
            if self._job is not None:
                self._diag.increment("prediction_overruns")
            self._job = _PredictionJob(t=b.t, mean=b.mean.copy(), cov=b.cov.copy())
            self._job_cond.notify()

    def _prediction_read(self) -> bool:
        """Whether anyone subscribes to the prediction (a rollout nobody reads is skipped:
        no node of the graph reads it, a viewer or a recorder does)."""
        if self._pred_pub.get_subscription_count() > 0:
            return True
        self._diag.increment("predictions_unread")
        return False

    def _make_prediction_model(self) -> PiecewiseLinearPuckModel:
        """The filter's model with the prediction's (longer) free sub-step, if it allows."""
        try:
            settings = dataclasses.replace(self.model.settings,
                                           max_substep=self.params.prediction_max_substep_s)
            return PiecewiseLinearPuckModel(self.model.table, self.model.modes, settings)
        except (AirliError, ValueError):
            return self.model

    def _prediction_worker(self) -> None:
        while True:
            with self._job_cond:
                while self._job is None and not self._stopping:
                    self._job_cond.wait()
                if self._stopping:
                    return
                job, self._job = self._job, None
            try:
                self._pred_pub.publish(puck_prediction_to_msg(self._predict(job)))
                self._diag.increment("predictions_published")
            except Exception as exc:  # noqa: BLE001 -- the worker must survive
                self._internal_error("prediction", exc)

    def _predict(self, job: _PredictionJob) -> PuckPredictionData:
        """The rollout of ``job``: by the child process while it answers, else here."""
        remote = self._remote
        if remote is not None and (remote.ready or not remote.alive):
            try:
                return remote.predict(job)
            except RuntimeError as exc:
                self._remote = None
                self._diag.increment("prediction_process_failures")
                self.get_logger().error(f"prediction rollouts move to the node's own thread: "
                                        f"{exc}")
                remote.close()
        return self._rollout(job, self._rng)

    # ---------------------------------------------------------------- life cycle
    def destroy_node(self) -> None:
        """Stop the prediction worker, then destroy the node."""
        worker = self._worker
        if worker is not None:
            with self._job_cond:
                self._stopping = True
                self._job_cond.notify_all()
            worker.join(timeout=5.0)
            self._worker = None
        remote, self._remote = self._remote, None
        if remote is not None:
            remote.close()
        super().destroy_node()

    def _fill_diagnostics(self, d: Diagnostics) -> None:
        c = self.ekf.counters
        now = time.monotonic()
        t0, n0 = self._rate_mark
        d.set("update_rate_hz", float((c.updates - n0) / max(now - t0, 1e-9)))
        self._rate_mark = (now, c.updates)
        for key, value in (("updates", c.updates), ("gated", c.gated), ("resets", c.resets),
                           ("initialisations", c.initialisations), ("inflated", c.inflated)):
            d.set(f"filter/{key}", value)
        for k, v in c.resets_by_reason.items():
            d.set(f"filter/resets/{k}", v)
        for k, v in c.rejected.items():
            d.set(f"filter/rejected/{k}", v)
        proc = np.array([b - a for _, a, b in self._timings]) * 1e3
        if proc.size:
            d.set("processing_ms_p50", float(np.percentile(proc, 50)))
            d.set("processing_ms_p99", float(np.percentile(proc, 99)))
        d.set("model", self.model_kind)
        d.set("valid", bool(self.ekf.valid))
        if self.ekf.valid:
            d.set_level(DiagnosticStatus.OK, "tracking")
        else:
            d.set_level(DiagnosticStatus.WARN, "no valid puck belief")


# ----------------------------------------------------------------------- entry point
def build_arg_parser() -> argparse.ArgumentParser:
    """The command line of ``airli-puck-estimator`` (ROS arguments go after ``--ros-args``)."""
    parser = argparse.ArgumentParser(
        prog="airli-puck-estimator",
        description="Puck EKF: mocap puck pose (PoseStamped or TF, per the topics file) and "
                    "joint states in, airli_msgs/PuckState at every mocap sample and "
                    "airli_msgs/PuckPrediction at prediction_rate_hz out. Run with "
                    "use_sim_time:=true against the sim bridge. Any PuckEstimatorParams "
                    "field can also be set with --ros-args -p name:=value.",
    )
    add_node_arguments(parser, "puck_estimator_node")
    parser.add_argument("--model", choices=MODEL_CHOICES,
                        help="puck model: learned fit, physics baseline, or auto (default)")
    return parser


def _params_from_cli(ns: argparse.Namespace) -> PuckEstimatorParams:
    changes: dict[str, Any] = {"robot": ns.robot, "topics_file": ns.topics, "puck_model": ns.model}
    return params_with(load_puck_estimator_params(ns.params), changes)


def main(args: Sequence[str] | None = None) -> int:
    """Console entry point ``airli-puck-estimator``."""
    return node_main("airli-puck-estimator", args, build_arg_parser(), _params_from_cli, PuckEstimatorNode)


if __name__ == "__main__":
    sys.exit(main())
