"""The puck estimator node in process with real rclpy: scripted mocap streams on sim time.

A probe publishes ``/clock`` and mocap samples of a seeded physics-model track (1 kHz
truth, 120 Hz samples with 0.5 mm noise) one at a time and waits for the node to
have taken each one; the node runs with ``use_sim_time``. Every node gets its own
topic prefix, so streams of one test cannot reach another.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rclpy
from airli_msgs.msg import PuckPrediction, PuckState
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, TransformStamped
from rclpy.context import Context
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from tf2_msgs.msg import TFMessage

from airli_ros.core.geometry import load_robot, load_table
from airli_ros.core.kinematics import IiwaKinematics
from airli_ros.core.puck_dynamics import (
    LearnedPuckModel,
    PhysicsPuckModel,
    load_contact_settings,
    load_physics_params,
)
from airli_ros.core.topics import TopicsConfig, load_topics
from airli_ros.nodes.common import BackgroundSpinner, from_stamp, to_stamp
from airli_ros.nodes.convert import (
    JointStateData,
    PoseData,
    joint_state_to_msg,
    pose_to_msg,
    puck_prediction_from_msg,
    puck_state_from_msg,
    yaw_to_quat,
)
from airli_ros.nodes.puck_estimator import (
    PuckEstimatorNode,
    PuckEstimatorParams,
    load_puck_estimator_params,
    main,
    make_puck_model,
)

pytestmark = pytest.mark.ros

TABLE = load_table()
MODEL = PhysicsPuckModel(TABLE, load_physics_params(), load_contact_settings())
SIGMA = 0.0005
T0 = 100.0  # [s] sim time of the first sample
LATENCY = 0.005  # [s] the clock runs this far ahead of each sample's stamp (mocap latency)
WAIT_S = 10.0
_DEEP = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                   durability=DurabilityPolicy.VOLATILE)
_count = iter(range(10**6))


@pytest.fixture(scope="module")
def ctx() -> Iterator[Context]:
    context = Context()
    rclpy.init(args=[], context=context)
    yield context
    context.try_shutdown()


def _topics(tag: str, source: str) -> TopicsConfig:
    cfg = load_topics("topics_sim", "iiwa_1")
    names = {k: f"/{tag}{getattr(cfg, k)}" for k in
             ("joint_states", "tf_topic", "puck_pose", "puck_state", "puck_prediction")}
    return dataclasses.replace(cfg, puck_source=source, **names)


def track(seed: int, start_table: tuple[float, ...],
          seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """(stamps [s], truth states in the base frame) at 120 Hz from a 1 kHz physics track."""
    rng = np.random.default_rng(seed)
    s0 = np.array([*TABLE.table_to_base(np.array(start_table[:2])), *start_table[2:]])
    steps = int(round(seconds * 1000))
    x, _ = MODEL.simulate(s0, steps=steps, dt=1e-3, rng=rng)
    idx = np.ceil(np.arange(0.0, steps, 1000 / 120) - 1e-9).astype(int)
    return T0 + idx * 1e-3, x[0, idx]


class Probe:
    """Publishes clock and mocap, records what the node publishes."""

    def __init__(self, ctx: Context, topics: TopicsConfig) -> None:
        self.node = rclpy.create_node(f"puck_probe_{next(_count)}", context=ctx)
        self.topics = topics
        self.cond = threading.Condition()
        self.states: list[Any] = []
        self.predictions: list[Any] = []
        self.diagnostics: list[Any] = []
        n = self.node
        n.create_subscription(DiagnosticArray, "/diagnostics", self._keep(self.diagnostics), _DEEP)
        n.create_subscription(PuckState, topics.puck_state, self._keep(self.states), _DEEP)
        n.create_subscription(PuckPrediction, topics.puck_prediction,
                              self._keep(self.predictions), _DEEP)
        self.clock_pub = n.create_publisher(Clock, "/clock", _DEEP)
        self.pose_pub = n.create_publisher(PoseStamped, topics.puck_pose, _DEEP)
        self.tf_pub = n.create_publisher(TFMessage, topics.tf_topic, _DEEP)
        self.js_pub = n.create_publisher(JointState, topics.joint_states, _DEEP)

    def _keep(self, store: list[Any]) -> Callable[[Any], None]:
        def cb(msg: Any) -> None:
            with self.cond:
                store.append(msg)
                self.cond.notify_all()
        return cb

    def wait(self, predicate: Callable[[], bool], timeout: float = WAIT_S) -> None:
        deadline = time.monotonic() + timeout
        with self.cond:
            while not predicate():
                left = deadline - time.monotonic()
                assert left > 0, "timed out waiting for the puck estimator"
                self.cond.wait(min(left, 0.005))

    def clock(self, t: float) -> None:
        self.clock_pub.publish(Clock(clock=to_stamp(t)))


class Stream:
    """A node under test and its probe; sends samples one at a time."""

    def __init__(self, node: PuckEstimatorNode, probe: Probe) -> None:
        self.node = node
        self.probe = probe

    def _wait_taken(self, n_before: int) -> None:
        """Until the node has processed one more sample and its states have arrived."""
        self.probe.wait(lambda: self.node.counters().get("samples", 0) > n_before)
        self.probe.wait(lambda: len(self.probe.states)
                        >= self.node.counters().get("states_published", 0))

    def send(self, t: float, z_table: np.ndarray, *, frame: str = "TableHome",
             stamp: float | None = None, tick_clock: bool = True) -> list[Any]:
        """One sample; returns the PuckStates it produced (empty when rejected)."""
        n_states = len(self.probe.states)
        n_samples = self.node.counters().get("samples", 0)
        if tick_clock:
            self.probe.clock(t + LATENCY)
        stamp_t = t if stamp is None else stamp
        pose = PoseData(t=stamp_t, frame_id=frame, pos=np.array([*z_table[:2], 0.01]),
                        quat=yaw_to_quat(0.3))
        msg = pose_to_msg(pose)
        if self.probe.topics.puck_source == "tf":
            tr = TransformStamped()
            tr.header = msg.header
            tr.child_frame_id = self.probe.topics.puck_frame
            p, o = tr.transform.translation, tr.transform.rotation
            p.x, p.y, p.z = float(pose.pos[0]), float(pose.pos[1]), float(pose.pos[2])
            o.z, o.w = float(pose.quat[2]), float(pose.quat[3])
            mallet = TransformStamped()
            mallet.header = msg.header
            mallet.child_frame_id = self.probe.topics.opponent_mallet_frame
            self.probe.tf_pub.publish(TFMessage(transforms=[mallet, tr]))
        else:
            self.probe.pose_pub.publish(msg)
        self._wait_taken(n_samples)
        with self.probe.cond:
            return list(self.probe.states[n_states:])

    def run(self, stamps: np.ndarray, truth_base: np.ndarray, rng: np.random.Generator,
            ) -> list[tuple[float, np.ndarray, Any]]:
        """Send noisy samples of a truth track; (stamp, truth, [states]) per sample."""
        out = []
        for t, s in zip(stamps, truth_base, strict=True):
            z = TABLE.base_to_table(s[:2]) + rng.normal(0.0, SIGMA, 2)
            out.append((float(t), s, self.send(float(t), z)))
        return out


@contextmanager
def running(ctx: Context, source: str = "pose", model: Any = MODEL,
            **changes: Any) -> Iterator[Stream]:
    tag = f"pe{os.getpid()}_{next(_count)}"
    topics = _topics(tag, source)
    params = dataclasses.replace(load_puck_estimator_params(), log_period_s=0.0,
                                 diagnostics_period_s=0.1, **changes)
    node = PuckEstimatorNode(params, topics=topics, model=model, context=ctx,
                             node_name=f"puck_estimator_{tag}",
                             parameter_overrides=[Parameter("use_sim_time", value=True)])
    probe = Probe(ctx, topics)
    try:
        with BackgroundSpinner([node, probe.node], context=ctx):
            deadline = time.monotonic() + WAIT_S
            pubs = [probe.pose_pub if source == "pose" else probe.tf_pub, probe.clock_pub,
                    node._state_pub]
            while any(p.get_subscription_count() == 0 for p in pubs):
                assert time.monotonic() < deadline, "probe and node did not match"
                time.sleep(0.01)
            probe.clock(T0 - 0.05)
            yield Stream(node, probe)
    finally:
        node.destroy_node()
        probe.node.destroy_node()


def _all_finite(msgs: list[Any]) -> bool:
    for m in msgs:
        d = puck_state_from_msg(m)
        if not (np.all(np.isfinite(d.pos)) and np.all(np.isfinite(d.vel))
                and np.all(np.isfinite(d.cov)) and math.isfinite(d.yaw)):
            return False
    return True


# ------------------------------------------------------------------------ tests
@pytest.mark.parametrize("source", ["pose", "tf"])
def test_valid_estimates_from_a_scripted_stream(ctx: Context, source: str) -> None:
    stamps, truth = track(1, (-0.3, 0.2, 1.2, 1.6), 1.2)  # bounces off the +y rim
    with running(ctx, source) as st:
        rows = st.run(stamps, truth, np.random.default_rng(2))
        # the worker is done when every tick has either published or been overtaken
        st.probe.wait(lambda: len(st.probe.predictions) == st.node.counters().get(
            "predictions_published", -1))
        time.sleep(0.05)
        preds = list(st.probe.predictions)
        counters = st.node.counters()
    # one PuckState per sample, stamped with the sample's stamp
    assert all(len(s) == 1 for _, _, s in rows)
    assert all(from_stamp(s[0].header.stamp) == pytest.approx(t, abs=1e-9) for t, _, s in rows)
    data = [(t, x, puck_state_from_msg(s[0])) for t, x, s in rows]
    assert all(d.frame_id == "iiwa_1_base" for _, _, d in data)
    assert [d.valid for _, _, d in data[:2]] == [False, False] and data[2][2].valid
    after = [(t, x, d) for t, x, d in data if t >= T0 + 0.1]
    assert all(d.valid for _, _, d in after)
    pos_err = np.array([d.pos - x[:2] for _, x, d in after])
    vel_err = np.array([d.vel - x[2:] for _, x, d in after])
    assert math.sqrt(np.mean(np.sum(pos_err**2, axis=1))) < 0.001
    assert math.sqrt(np.mean(np.sum(vel_err**2, axis=1))) < 0.05
    assert counters["resets"] == 0 and counters["gated"] == 0
    # prediction ticks at 50 Hz of sim time: 1.2 s of stream gives about 60; the stream
    # runs faster than real time, so a tick whose rollout is still running replaces it
    ticks = counters["predictions_published"] + counters.get("prediction_overruns", 0)
    assert 55 <= ticks <= 65
    full = [p for p in (puck_prediction_from_msg(m) for m in preds)
            if p is not None and p.t_offsets.size]
    assert len(full) >= 5
    last_state_t = data[-1][0]
    for p in full:
        assert p.t <= last_state_t + 1e-9 and p.t_offsets[0] == 0.0
        assert np.all(np.isfinite(p.pos)) and 0.0 <= p.p_goal_ours <= 1.0
        assert np.all(np.abs(p.pos[:, 1]) <= TABLE.puck_bounds_table()[1] + 1e-6)


def test_bad_input_is_counted_and_never_published_as_nan(ctx: Context) -> None:
    stamps, truth = track(3, (-0.2, -0.1, 0.8, 0.3), 1.0)
    rng = np.random.default_rng(4)
    with running(ctx) as st:
        good = st.run(stamps[:40], truth[:40], rng)
        t_last = float(stamps[39])
        z_last = TABLE.base_to_table(truth[39, :2])
        dt = 1 / 120
        cases = {
            "nonfinite": st.send(t_last + 0.2 * dt, np.array([math.nan, 0.1])),
            "inf": st.send(t_last + 0.4 * dt, np.array([0.2, math.inf])),
            "wrong_frame": st.send(t_last + 0.5 * dt, z_last, frame="World"),
            "duplicate": st.send(t_last, z_last, tick_clock=False),
            "out_of_order": st.send(t_last - 3 * dt, z_last, tick_clock=False),
            "future": st.send(t_last + 0.6 * dt, z_last, stamp=t_last + 2.0),
            "out_of_table": st.send(t_last + 0.8 * dt, np.array([3.0, 0.0])),
        }
        rest = st.run(stamps[40:], truth[40:], rng)
        counters = st.node.counters()
        states = list(st.probe.states)
        name = st.node.get_fully_qualified_name().lstrip("/")
        n_diag = len(st.probe.diagnostics)
        st.probe.wait(lambda: len(st.probe.diagnostics) > n_diag + 2)
        diag = [s for m in st.probe.diagnostics[n_diag:] for s in m.status
                if s.name.startswith(name)][-1]
    assert counters["rejected/nonfinite"] == 2
    for reason in ("wrong_frame", "duplicate", "out_of_order", "future", "out_of_table"):
        assert counters[f"rejected/{reason}"] == 1, reason
    # time-rejected samples publish nothing; a bad position with a good stamp publishes
    # the prediction to that stamp (still valid), never a NaN
    for reason in ("wrong_frame", "duplicate", "out_of_order", "future"):
        assert cases[reason] == [], reason
    for reason in ("nonfinite", "inf", "out_of_table"):
        assert len(cases[reason]) == 1 and puck_state_from_msg(cases[reason][0]).valid, reason
    assert _all_finite(states)
    stamps_pub = [from_stamp(m.header.stamp) for m in states]
    assert all(b > a for a, b in zip(stamps_pub, stamps_pub[1:], strict=False))
    assert counters["resets"] == 0
    values = {kv.key: kv.value for kv in diag.values}
    for key in ("filter/rejected/duplicate", "filter/rejected/future", "rejected/wrong_frame"):
        assert values[key] == "1", key
    assert values["filter/rejected/nonfinite"] == "2" and values["filter/gated"] == "0"
    assert float(values["update_rate_hz"]) >= 0.0 and values["model"] == "physics"
    assert float(values["processing_ms_p50"]) > 0.0
    # the filter carries on as if nothing happened
    assert all(puck_state_from_msg(s[0]).valid for _, _, s in rest)
    err = [np.linalg.norm(puck_state_from_msg(s[0]).pos - x[:2]) for _, x, s in good[20:] + rest]
    assert max(err) < 0.003


def test_jump_is_gated_then_reacquired(ctx: Context) -> None:
    stamps, truth = track(5, (-0.4, 0.0, 0.6, 0.2), 0.8)
    _, other = track(6, (0.1, -0.25, -0.5, 0.4), 0.8)  # put down elsewhere, moving
    k_jump = 50
    moved = truth.copy()
    moved[k_jump:] = other[k_jump:]
    with running(ctx) as st:
        rows = st.run(stamps, moved, np.random.default_rng(7))
        counters = st.node.counters()
    data = [(t, x, puck_state_from_msg(s[0])) for t, x, s in rows]
    assert counters["gated"] >= 1 and counters["resets/teleport"] == 1
    assert _all_finite([s[0] for _, _, s in rows])
    t_jump = data[k_jump][0]
    back = next(t for t, x, d in data[k_jump:] if d.valid and np.linalg.norm(d.pos - x[:2]) < 0.003
                and np.linalg.norm(d.vel - x[2:]) < 0.2)
    assert back - t_jump <= 0.05


def test_occlusion_invalidates_then_reacquires_within_50_ms(ctx: Context) -> None:
    stamps, truth = track(8, (-0.5, 0.1, 0.5, -0.2), 1.0)
    gap = (stamps >= T0 + 0.4) & (stamps < T0 + 0.6)  # 200 ms without samples
    with running(ctx) as st:
        rng = np.random.default_rng(9)
        before = st.run(stamps[stamps < T0 + 0.4], truth[stamps < T0 + 0.4], rng)
        n_states = len(st.probe.states)
        for t in stamps[gap]:  # the clock runs on, no mocap
            st.probe.clock(float(t) + LATENCY)
            time.sleep(0.003)
        st.probe.wait(lambda: st.node.counters().get("losses_announced", 0) >= 1)
        during = [puck_state_from_msg(m) for m in st.probe.states[n_states:]]
        late = stamps >= T0 + 0.6
        after = st.run(stamps[late], truth[late], rng)
        counters = st.node.counters()
    assert puck_state_from_msg(before[-1][2][0]).valid
    assert len(during) == 1 and not during[0].valid  # the loss, announced once
    assert T0 + 0.4 + 0.09 < during[0].t < T0 + 0.6
    assert counters["resets/loss"] == 1
    first = after[0][0]
    assert not puck_state_from_msg(after[0][2][0]).valid
    back = next(t for t, x, s in after if puck_state_from_msg(s[0]).valid
                and np.linalg.norm(puck_state_from_msg(s[0]).pos - x[:2]) < 0.003)
    assert back - first <= 0.05
    assert _all_finite(list(st.probe.states))


def test_mallet_from_joint_states(ctx: Context) -> None:
    robot = load_robot()
    kin = IiwaKinematics(robot)
    q = robot.q_home_array + np.array([0.2, 0.1, 0.0, -0.1, 0.0, 0.1, 0.0])
    dq = np.array([0.3, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0])
    with running(ctx) as st:
        names = st.probe.topics.joint_names
        st.probe.js_pub.publish(joint_state_to_msg(JointStateData(
            t=T0, names=names, q=q, dq=dq, tau=np.zeros(0))))
        st.probe.wait(lambda: st.node.mallet_at(T0) is not None)
        m = st.node.mallet_at(T0 + 0.01)
        bad = joint_state_to_msg(JointStateData(t=T0 + 0.001, names=names[::-1][:6], q=q[:6],
                                                dq=dq[:6], tau=np.zeros(0)))
        st.probe.js_pub.publish(bad)
        st.probe.wait(lambda: st.node.counters().get("rejected/joint_state", 0) == 1)
        stale = st.node.mallet_at(T0 + 1.0)
    arm = kin.forward_with_jacobians(q)
    vel = arm.ee[:2] @ dq
    np.testing.assert_allclose(m.vel, vel, atol=1e-9)
    np.testing.assert_allclose(m.pos, arm.state.mallet_pos[:2] + 0.01 * vel, atol=1e-9)
    assert stale is None  # older than mallet_max_age_s


def test_model_choice_defaults_to_learned_when_the_fit_exists(tmp_path: Path) -> None:
    params = load_puck_estimator_params()
    assert params == PuckEstimatorParams()  # the code's defaults are the file's values
    assert isinstance(make_puck_model(dataclasses.replace(params, puck_model="physics"), TABLE),
                      PhysicsPuckModel)
    missing = dataclasses.replace(params, dynamics_file=str(tmp_path / "none.yaml"))
    assert isinstance(make_puck_model(missing, TABLE), PhysicsPuckModel)
    if (Path(__file__).resolve().parents[1] / "params" / "puck_dynamics.yaml").exists():
        assert isinstance(make_puck_model(params, TABLE), LearnedPuckModel)


def test_main_help_and_bad_parameters(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    assert "PuckState" in capsys.readouterr().out
    assert main(["--params", "/nonexistent/puck_estimator_node.yaml"]) == 2


def test_prediction_is_not_rolled_out_while_nobody_subscribes(ctx: Context) -> None:
    stamps, truth = track(5, (-0.3, 0.1, 0.5, -0.2), 0.5)
    rng = np.random.default_rng(6)
    with running(ctx) as st:
        st.run(stamps[:30], truth[:30], rng)
        t = float(stamps[29]) + LATENCY
        for k in range(1, 6):  # 50 Hz timer on sim time: read ticks
            st.probe.clock(t + 0.02 * k)
            time.sleep(0.01)
        st.probe.wait(lambda: st.node.counters().get("predictions_published", 0) >= 2)
        sub = next(s for s in st.probe.node.subscriptions
                   if s.topic_name == st.probe.topics.puck_prediction)
        st.probe.node.destroy_subscription(sub)
        deadline = time.monotonic() + WAIT_S
        while st.node._pred_pub.get_subscription_count() > 0:
            assert time.monotonic() < deadline, "the prediction subscriber did not go away"
            time.sleep(0.01)
        published = st.node.counters().get("predictions_published", 0)
        for k in range(6, 16):
            st.probe.clock(t + 0.02 * k)
            time.sleep(0.01)
        st.probe.wait(lambda: st.node.counters().get("predictions_unread", 0) >= 3)
        time.sleep(0.05)  # a rollout already queued would land now
        late = st.node.counters().get("predictions_published", 0)
    assert late - published <= 1  # at most the one queued before the subscriber left


def test_predictions_go_on_when_the_rollout_process_dies(ctx: Context) -> None:
    """Rollouts run in a child process; kill it mid-stream and the node's worker rolls
    out itself, counts the failure once, and every prediction stays finite."""
    stamps, truth = track(1, (-0.3, 0.2, 1.2, 1.6), 2.4)
    half = stamps.size // 2
    with running(ctx, "pose") as st:
        remote = st.node._remote
        assert remote is not None
        deadline = time.monotonic() + 30.0
        while not remote.ready:  # the child's imports
            assert time.monotonic() < deadline, "rollout process never became ready"
            time.sleep(0.05)
        rng = np.random.default_rng(4)
        st.run(stamps[:half], truth[:half], rng)
        published_before = st.node.counters().get("predictions_published", 0)
        remote._proc.kill()
        remote._proc.join(5.0)
        st.run(stamps[half:], truth[half:], rng)
        st.probe.wait(lambda: len(st.probe.predictions) == st.node.counters().get(
            "predictions_published", -1))
        counters = st.node.counters()
        preds = [puck_prediction_from_msg(m) for m in list(st.probe.predictions)]
    assert published_before >= 10
    assert counters.get("prediction_process_failures", 0) == 1
    assert st.node._remote is None
    # the second half (1.2 s at 50 Hz) still publishes rollouts, from the worker thread
    assert counters["predictions_published"] - published_before >= 20
    full = [p for p in preds if p is not None and p.t_offsets.size]
    assert all(np.all(np.isfinite(p.pos)) and np.all(np.isfinite(p.cov)) for p in full)
