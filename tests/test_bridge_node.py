"""The sim bridge node through ROS, in process: rates, noise, lockstep determinism,
services, bad commands, both puck sources, the entry point.

Every bridge here publishes under its own topic prefix, so streams of one test
cannot leak into another; waits are condition waits with timeouts.
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rclpy
from airli_msgs.msg import GameStatus
from airli_msgs.srv import Reset
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.context import Context
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from tf2_msgs.msg import TFMessage
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from airli_ros.core.errors import ConfigError
from airli_ros.core.geometry import load_robot
from airli_ros.core.params import param
from airli_ros.core.topics import TopicsConfig, load_topics
from airli_ros.nodes.common import (
    QOS_LATCHED,
    BackgroundSpinner,
    declare_params,
    from_stamp,
    stamp_to_ns,
    to_duration,
)
from airli_ros.nodes.convert import (
    JointCommandData,
    find_transform,
    joint_command_to_msg,
    pose_from_msg,
)
from sim_bridge.bridge_node import (
    BridgeNode,
    BridgeParams,
    load_bridge_params,
    main,
    realtime_late_tick_stats,
)
from sim_bridge.sim import AirHockeySim, JointCommand

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
ROBOT = load_robot()
Q_HOME = ROBOT.q_home_array
WAIT_S = 10.0
_DEEP = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                   durability=DurabilityPolicy.VOLATILE)
_TOPIC_FIELDS = [f.name for f in dataclasses.fields(TopicsConfig)
                 if isinstance(getattr(load_topics(), f.name), str)
                 and getattr(load_topics(), f.name).startswith("/")]
_count = iter(range(10**6))


# --------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def ctx() -> Iterator[Context]:
    context = Context()
    rclpy.init(args=[], context=context)
    yield context
    context.try_shutdown()


@pytest.fixture(scope="module")
def sim() -> AirHockeySim:
    return AirHockeySim()


def _topics(tag: str) -> dict[str, TopicsConfig]:
    """The sim topics with every name under /<tag> (one prefix per bridge instance)."""
    out = {}
    for robot in AirHockeySim.ROBOTS:
        cfg = load_topics("topics_sim", robot)
        out[robot] = dataclasses.replace(
            cfg, **{k: f"/{tag}{getattr(cfg, k)}" for k in _TOPIC_FIELDS})
    return out


class Probe:
    """A node that records everything the bridge publishes and can command and call it."""

    def __init__(self, ctx: Context, topics: dict[str, TopicsConfig], bridge_name: str) -> None:
        self.node = rclpy.create_node(f"probe_{next(_count)}", context=ctx)
        self.topics = topics
        self.cond = threading.Condition()
        self.msgs: dict[str, list[tuple[float, Any]]] = defaultdict(list)
        n = self.node
        for r, t in topics.items():
            self._sub(JointState, t.joint_states, f"js/{r}")
            self._sub(TFMessage, t.tf_topic, f"tf/{r}")
            self._sub(PoseStamped, t.puck_pose, f"puck/{r}")
            self._sub(PoseStamped, t.opponent_mallet_pose, f"mallet/{r}")
            self._sub(GameStatus, t.game_status, f"status/{r}", QOS_LATCHED)
        self._sub(Clock, "/clock", "clock")
        self._sub(DiagnosticArray, "/diagnostics", "diag")
        self.cmd_pubs = {r: n.create_publisher(JointTrajectory, t.joint_command, _DEEP)
                         for r, t in topics.items()}
        self.reset_cli = n.create_client(Reset, f"/{bridge_name}/reset")
        self.start_cli = n.create_client(Trigger, f"/{bridge_name}/start")
        self.pause_cli = n.create_client(Trigger, f"/{bridge_name}/pause")

    def _sub(self, kind: type, topic: str, key: str, qos: QoSProfile = _DEEP) -> None:
        def cb(msg: Any) -> None:
            with self.cond:
                self.msgs[key].append((time.monotonic(), msg))
                self.cond.notify_all()
        self.node.create_subscription(kind, topic, cb, qos)

    def n(self, key: str) -> int:
        with self.cond:
            return len(self.msgs[key])

    def get(self, key: str) -> list[Any]:
        with self.cond:
            return [m for _, m in self.msgs[key]]

    def clear(self) -> None:
        with self.cond:
            self.msgs.clear()

    def wait(self, predicate: Callable[[], bool], timeout: float = WAIT_S) -> None:
        with self.cond:
            ok = self.cond.wait_for(predicate, timeout)
        assert ok, "timed out waiting for the bridge"

    def wait_count(self, key: str, n: int, timeout: float = WAIT_S) -> None:
        self.wait(lambda: len(self.msgs[key]) >= n, timeout)

    def call(self, client: Any, request: Any) -> Any:
        assert client.wait_for_service(timeout_sec=WAIT_S)
        done = threading.Event()
        future = client.call_async(request)
        future.add_done_callback(lambda _: done.set())
        assert done.wait(WAIT_S), "service call timed out"
        return future.result()

    def latest_js_stamp(self) -> float:
        return from_stamp(self.get("js/iiwa_1")[-1].header.stamp)


@contextmanager
def running(ctx: Context, sim: AirHockeySim, **changes: Any) -> Iterator[tuple[BridgeNode, Probe]]:
    """A bridge (own topic prefix) and a probe, spinning in the background."""
    tag = f"t{os.getpid()}_{next(_count)}"
    name = f"sim_bridge_{tag}"
    # no lockstep re-sends unless a test asks: the module's bridges share one sim and
    # /clock, and a lingering one (the module-scoped lockstep bridge) would publish into
    # the next test's stream
    base = dict(diagnostics_period_s=0.1, log_period_s=0.0, lockstep_resend_s=0.0)
    params = dataclasses.replace(load_bridge_params(), **(base | changes))
    topics = _topics(tag)
    bridge = BridgeNode(params, sim=sim, topics=topics, context=ctx, node_name=name)
    probe = Probe(ctx, topics, name)
    try:
        with BackgroundSpinner([bridge, probe.node], context=ctx):
            deadline = time.monotonic() + WAIT_S
            pubs = [*bridge._js_pubs.values(), bridge._clock_pub, *probe.cmd_pubs.values()]
            while any(p.get_subscription_count() == 0 for p in pubs):
                assert time.monotonic() < deadline, "probe and bridge did not match"
                time.sleep(0.01)
            yield bridge, probe
    finally:
        bridge.destroy_node()
        probe.node.destroy_node()


def command(t: float, q: np.ndarray, dq: np.ndarray | None = None, robot: str = "iiwa_1",
            horizon: float = 0.02) -> JointTrajectory:
    names = load_topics("topics_sim", robot).joint_names
    return joint_command_to_msg(JointCommandData(
        t=t, names=names, q=np.asarray(q, float),
        dq=np.zeros(7) if dq is None else np.asarray(dq, float), time_from_start=horizon))


def lockstep_period(probe: Probe, msg: JointTrajectory) -> None:
    """Send one iiwa_1 command and wait for the period it triggers (one /clock)."""
    n_clock, n_js = probe.n("clock"), probe.n("js/iiwa_1")
    probe.cmd_pubs["iiwa_1"].publish(msg)
    probe.wait(lambda: len(probe.msgs["clock"]) > n_clock and len(probe.msgs["js/iiwa_1"]) >= n_js + 20)


def _reset(probe: Probe, task: str, seed: int) -> Reset.Response:
    n_js = probe.n("js/iiwa_1")
    res = probe.call(probe.reset_cli, Reset.Request(task=task, seed=seed))
    if res.success:
        probe.wait_count("js/iiwa_1", n_js + 1)
    return res


def _wiggle(k: int) -> tuple[np.ndarray, np.ndarray]:
    w = 2.0 * math.pi * 0.5
    phase = np.arange(7) * 0.3
    return Q_HOME + 0.05 * np.sin(w * 0.02 * k + phase), 0.05 * w * np.cos(w * 0.02 * k + phase)


# --------------------------------------------------------------- realtime mode
def test_realtime_rates_noise_and_latency(ctx: Context, sim: AirHockeySim) -> None:
    with running(ctx, sim, clock_mode="realtime", task="prepare") as (bridge, probe):
        with bridge.locked() as s:
            s.set_puck((-0.5, 0.1, 0.0), (0.0, 0.0, 0.0))
            t_set = bridge.ros_time_s()
        probe.clear()
        probe.wait_count("puck/iiwa_1", 250, timeout=20.0)
        stats = bridge.tick_stats()
        msgs = {k: list(v) for k, v in probe.msgs.items()}
    js = msgs["js/iiwa_1"]
    ns = np.array([stamp_to_ns(m.header.stamp) for _, m in js])
    steps = np.diff(ns)
    # stamps: one sample per 1 ms physics step (a few may be lost only if the probe drops)
    assert np.median(steps) == 1_000_000
    assert np.mean(steps == 1_000_000) > 0.99
    # wall rates follow the physics rate the (shared) machine gave the bridge; its 1 kHz
    # target is a benchmark figure (bench/sim_speed.py), here only its order of magnitude
    assert stats["rate_hz"] > 500.0
    wall_rate = (len(js) - 1) / (js[-1][0] - js[0][0])
    assert wall_rate == pytest.approx(stats["rate_hz"], rel=0.1)
    assert len(msgs["js/iiwa_2"]) == pytest.approx(len(js), abs=5)

    puck = [pose_from_msg(m) for _, m in msgs["puck/iiwa_1"]]
    t = np.array([p.t for p in puck])
    sim_rate = (len(t) - 1) / (t[-1] - t[0])
    assert sim_rate == pytest.approx(120.0, rel=0.02)
    wall = [w for w, _ in msgs["puck/iiwa_1"]]
    mocap_wall_rate = (len(wall) - 1) / (wall[-1] - wall[0])
    assert mocap_wall_rate == pytest.approx(stats["rate_hz"] * 0.12, rel=0.15)
    at_rest = [p for p in puck if p.t > t_set]
    xy = np.array([p.pos[:2] for p in at_rest])
    assert len(xy) >= 240
    assert np.allclose(xy.mean(axis=0), (-0.5, 0.1), atol=2e-4)
    sigma = (xy - xy.mean(axis=0)).std()
    assert sigma == pytest.approx(0.0005, rel=0.2)
    yaw = np.array([p.yaw for p in at_rest])
    assert yaw.std() == pytest.approx(0.005, rel=0.2)
    assert all(p.frame_id == "TableHome" for p in puck)
    # TF carries the same samples: TableHome -> Puck and -> OpponentMallet
    tfs = [m for _, m in msgs["tf/iiwa_1"]]
    assert len(tfs) == pytest.approx(len(puck), abs=3)
    assert all(find_transform(m, "TableHome", "Puck") is not None for m in tfs)
    assert all(find_transform(m, "TableHome", "OpponentMallet") is not None for m in tfs)
    # the opponent is not external in "prepare": no mocap for iiwa_2
    assert not msgs.get("puck/iiwa_2") and not msgs.get("tf/iiwa_2")
    # latency: when a sample stamped t arrives, the joint states have reached about t + 5 ms
    lag = []
    i = 0
    for w, m in msgs["puck/iiwa_1"]:
        while i + 1 < len(js) and js[i + 1][0] <= w:
            i += 1
        lag.append(from_stamp(js[i][1].header.stamp) - from_stamp(m.header.stamp))
    assert np.median(lag) == pytest.approx(0.005, abs=0.0015)


def test_realtime_pause_stops_and_start_resumes(ctx: Context, sim: AirHockeySim) -> None:
    with running(ctx, sim, clock_mode="realtime", task="hit") as (bridge, probe):
        probe.wait_count("js/iiwa_1", 50)
        assert probe.call(probe.pause_cli, Trigger.Request()).success
        t_paused = bridge.ros_time_s()
        n = probe.n("js/iiwa_1")
        with pytest.raises(AssertionError):
            probe.wait_count("js/iiwa_1", n + 5, timeout=0.3)  # nothing more while paused
        assert bridge.ros_time_s() == t_paused
        statuses = probe.get("status/iiwa_1")
        assert statuses[-1].state == "paused"
        assert probe.call(probe.start_cli, Trigger.Request()).success
        probe.wait_count("js/iiwa_1", n + 100)
        assert bridge.ros_time_s() > t_paused


def test_realtime_late_tick_stats_runs_in_its_own_context(sim: AirHockeySim) -> None:
    wall0 = time.monotonic()
    stats = realtime_late_tick_stats(1.0, sim=sim)
    wall = time.monotonic() - wall0
    assert set(stats) == {"rate_hz", "late_fraction", "ticks"}
    assert 1.0 <= wall < 5.0
    # a timer that stalls (rclpy's EventsExecutor.spin()) would give a handful of ticks;
    # the 1 kHz / <= 1 % late target itself is bench/sim_speed.py's, on a quiet machine
    assert 500 < stats["ticks"] <= 1005
    assert stats["rate_hz"] == pytest.approx(stats["ticks"] / 1.0, rel=0.1)
    assert 0.0 <= stats["late_fraction"] <= 1.0


# --------------------------------------------------------------- lockstep mode
def _run(probe: Probe, seed: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    assert _reset(probe, "hit", seed).success
    probe.clear()
    probe.wait_count("js/iiwa_1", 0)
    for k in range(n):
        q, dq = _wiggle(k)
        stamp = probe.latest_js_stamp() if probe.n("js/iiwa_1") else 0.0
        lockstep_period(probe, command(stamp, q, dq))
    js1 = np.array([m.position for m in probe.get("js/iiwa_1")])
    js2 = np.array([m.position for m in probe.get("js/iiwa_2")])
    puck = np.array([pose_from_msg(m).pos for m in probe.get("puck/iiwa_1")])
    return js1, js2, puck


def test_lockstep_is_deterministic_through_ros(ctx: Context, sim: AirHockeySim) -> None:
    with running(ctx, sim, clock_mode="lockstep", task="hit") as (bridge, probe):
        a = _run(probe, 5, 25)
        b = _run(probe, 5, 25)
        c = _run(probe, 6, 25)
        assert bridge.rejected("iiwa_1", "stale") == 0
        assert bridge.diagnostics.count("iiwa_1/accepted") == 75
        clocks = [stamp_to_ns(m.clock) for m in probe.get("clock")]
    assert a[0].shape == (25 * 20, 7)
    for x, y in zip(a, b, strict=True):
        assert x.shape == y.shape and np.array_equal(x, y)  # bit-identical
    assert not np.array_equal(a[2], c[2])  # another seed, another puck start
    assert np.ptp(a[0][:, 0]) > 0.01  # the arm did follow the commands
    assert np.all(np.diff(clocks) == 20_000_000)  # one /clock per period


def test_lockstep_waits_for_an_external_far_robot_once_it_commands(
        ctx: Context, sim: AirHockeySim) -> None:
    """Self-play in lockstep: a period advances once both robots have commanded it, but
    a far robot that never commands (nobody plays it) does not hold the clock."""
    with running(ctx, sim, clock_mode="lockstep", task="match", match_opponent="external") as (
            bridge, probe):
        def clocks_after(robot: str, settle_s: float = 0.3) -> int:
            probe.cmd_pubs[robot].publish(command(bridge.ros_time_s(), Q_HOME, robot=robot))
            time.sleep(settle_s)
            return probe.n("clock")

        start = probe.n("clock")
        assert clocks_after("iiwa_1") == start + 1          # iiwa_2 silent: ours alone advances
        assert clocks_after("iiwa_2") == start + 1          # iiwa_2 joins: this period waits for ours
        assert clocks_after("iiwa_1") == start + 2
        assert clocks_after("iiwa_1") == start + 2          # ours again, alone: waits for iiwa_2
        assert clocks_after("iiwa_2") == start + 3
        assert bridge.diagnostics.count("iiwa_2/accepted") == 2


def test_lockstep_re_sends_the_period_to_nodes_that_started_late(
        ctx: Context, sim: AirHockeySim) -> None:
    """Without a command for lockstep_resend_s (wall time) the bridge publishes the present's
    joint states and /clock again (same stamp, no mocap, the sim does not move); a command
    then advances the period as before."""
    with running(ctx, sim, clock_mode="lockstep", lockstep_resend_s=0.2) as (bridge, probe):
        t0 = bridge.ros_time_s()
        n_clock, n_js, n_mocap = probe.n("clock"), probe.n("js/iiwa_1"), probe.n("puck/iiwa_1")
        time.sleep(0.75)
        resent = bridge.diagnostics.count("lockstep/resent")
        assert 2 <= resent <= 4
        assert probe.n("clock") - n_clock == resent
        assert probe.n("js/iiwa_1") - n_js == resent
        assert probe.n("puck/iiwa_1") == n_mocap
        assert bridge.ros_time_s() == t0
        stamps = [m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec
                  for _, m in list(probe.msgs["js/iiwa_1"])[n_js:]]
        assert np.allclose(stamps, t0, atol=1e-9)
        lockstep_period(probe, command(t0, Q_HOME))
        assert bridge.ros_time_s() == pytest.approx(t0 + 0.02)


def test_lockstep_command_stamped_ahead_starts_at_its_stamp(
    ctx: Context, sim: AirHockeySim
) -> None:
    """Commands stamped one period ahead (as the joint QP node stamps them) move the arm as
    the in-process sim's commands meant to start then: queued behind the one in flight."""
    n = 15
    with running(ctx, sim, clock_mode="lockstep", task="hit") as (bridge, probe):
        assert _reset(probe, "hit", 5).success
        probe.clear()
        probe.wait_count("js/iiwa_1", 0)
        for k in range(n):
            q, dq = _wiggle(k)
            # the first one unstamped (due 20 ms after it arrives), then one period ahead
            stamp = probe.latest_js_stamp() + 0.02 if probe.n("js/iiwa_1") else 0.0
            lockstep_period(probe, command(stamp, q, dq))
        assert bridge.diagnostics.count("iiwa_1/accepted") == n
        ros_q = np.array([m.position for m in probe.get("js/iiwa_1")])[19::20]
    own = AirHockeySim()
    obs = own.reset("hit", 5)
    local_q = []
    for k in range(n):
        q, dq = _wiggle(k)
        cmd = (JointCommand(q=q, dq=dq, t_target=obs.t + 0.02) if k == 0 else
               JointCommand(q=q, dq=dq, t_target=obs.t + 0.04, t_start=obs.t + 0.02))
        obs = own.step({"iiwa_1": cmd})
        local_q.append(obs.robots["iiwa_1"].q)
    np.testing.assert_allclose(ros_q, np.array(local_q), rtol=0, atol=1e-9)


def test_lockstep_services_reset_start_pause(ctx: Context, sim: AirHockeySim) -> None:
    with running(ctx, sim, clock_mode="lockstep", task="hit") as (bridge, probe):
        res = _reset(probe, "defend", 3)
        assert res.success and "defend" in res.message
        with bridge.locked() as s:
            assert s.task == "defend" and s.t == 0.0
        probe.wait(lambda: any(m.task == "defend" for _, m in probe.msgs["status/iiwa_1"]))
        t_reset = probe.latest_js_stamp()
        lockstep_period(probe, command(t_reset, Q_HOME))
        assert probe.latest_js_stamp() == pytest.approx(t_reset + 0.02, abs=1e-9)

        assert probe.call(probe.pause_cli, Trigger.Request()).success
        n_clock = probe.n("clock")
        probe.cmd_pubs["iiwa_1"].publish(command(probe.latest_js_stamp(), Q_HOME))
        probe.wait(lambda: bridge.diagnostics.count("iiwa_1/ignored/paused") == 1)
        assert probe.n("clock") == n_clock  # a paused bridge does not advance
        assert probe.get("status/iiwa_1")[-1].state == "paused"

        assert probe.call(probe.start_cli, Trigger.Request()).success
        lockstep_period(probe, command(probe.latest_js_stamp(), Q_HOME))
        assert probe.latest_js_stamp() == pytest.approx(t_reset + 0.04, abs=1e-9)

        bad = probe.call(probe.reset_cli, Reset.Request(task="curling", seed=0))
        assert not bad.success and "curling" in bad.message
        t_before = probe.latest_js_stamp()
        assert _reset(probe, "hit", 1).success
        assert probe.latest_js_stamp() > t_before  # ROS time never goes back over a reset
        with bridge.locked() as s:
            assert s.t == 0.0


BAD_COMMANDS: dict[str, Callable[[float], JointTrajectory]] = {
    "nan": lambda t: command(t, np.r_[Q_HOME[:6], math.nan]),
    "inf": lambda t: command(t, Q_HOME, np.r_[np.zeros(6), math.inf]),
    "wrong_length": lambda t: JointTrajectory(
        joint_names=list(load_topics().joint_names),
        points=[JointTrajectoryPoint(positions=list(Q_HOME[:6]), velocities=[0.0] * 7,
                                     time_from_start=to_duration(0.02))]),
    "wrong_names": lambda t: command(t, Q_HOME, robot="iiwa_2"),
    "beyond_limits": lambda t: command(t, np.r_[3.0, Q_HOME[1:]]),
    "stale": lambda t: command(t - 0.5, Q_HOME),
    "future": lambda t: command(t + 1.0, Q_HOME),
    "out_of_order": lambda t: command(t - 0.09, Q_HOME),
    "empty_points": lambda t: JointTrajectory(joint_names=list(load_topics().joint_names)),
    "bad_time": lambda t: command(t, Q_HOME, horizon=2.0),
    "bad_time_negative": lambda t: command(t, Q_HOME, horizon=-0.02),
}
REASON = {"inf": "nan", "bad_time_negative": "bad_time"}


@pytest.fixture(scope="module")
def lockstep_bridge(ctx: Context, sim: AirHockeySim) -> Iterator[tuple[BridgeNode, Probe]]:
    with running(ctx, sim, clock_mode="lockstep", task="hit") as pair:
        yield pair


@pytest.mark.parametrize("case", list(BAD_COMMANDS))
def test_bad_command_is_rejected_and_the_target_held(
    lockstep_bridge: tuple[BridgeNode, Probe], case: str
) -> None:
    bridge, probe = lockstep_bridge
    reason = REASON.get(case, case)
    assert _reset(probe, "hit", 0).success
    q_a = Q_HOME + 0.03
    lockstep_period(probe, command(probe.latest_js_stamp(), q_a))
    lockstep_period(probe, command(probe.latest_js_stamp(), q_a))
    before = bridge.rejected("iiwa_1", reason)
    lockstep_period(probe, BAD_COMMANDS[case](probe.latest_js_stamp()))
    assert bridge.rejected("iiwa_1", reason) == before + 1
    lockstep_period(probe, BAD_COMMANDS[case](probe.latest_js_stamp()))
    assert bridge.rejected("iiwa_1", reason) == before + 2
    with bridge.locked() as s:
        q_des, dq_des = s.desired("iiwa_1")
        q_meas = s.observe().robots["iiwa_1"].q
    np.testing.assert_allclose(q_des, q_a, atol=1e-9)
    np.testing.assert_allclose(dq_des, 0.0, atol=1e-9)
    np.testing.assert_allclose(q_meas, q_a, atol=0.01)
    # the counter is on /diagnostics too
    key = f"iiwa_1/rejected/{reason}"

    def published() -> bool:
        for _, arr in probe.msgs["diag"]:
            for status in arr.status:
                if status.name.startswith(bridge.get_name()):
                    values = {kv.key: kv.value for kv in status.values}
                    if int(values.get(key, "0")) >= before + 2:
                        return True
        return False

    probe.wait(published)


def test_garbage_on_every_input_never_stops_the_bridge(
    lockstep_bridge: tuple[BridgeNode, Probe]
) -> None:
    bridge, probe = lockstep_bridge
    assert _reset(probe, "match", 0).success  # iiwa_2 external: its commands are checked too
    t = probe.latest_js_stamp()
    garbage = [
        JointTrajectory(),
        JointTrajectory(joint_names=["a"] * 7, points=[JointTrajectoryPoint()]),
        command(t, np.full(7, 1e300)),
        command(t, Q_HOME, np.full(7, -1e300)),
    ]
    for msg in garbage:
        probe.cmd_pubs["iiwa_2"].publish(msg)
        lockstep_period(probe, msg)
    n_ok = bridge.diagnostics.count("iiwa_1/accepted")
    lockstep_period(probe, command(probe.latest_js_stamp(), Q_HOME))
    assert bridge.diagnostics.count("iiwa_1/accepted") == n_ok + 1

    def rejected(robot: str) -> int:
        return sum(v for k, v in bridge.diagnostics.counters().items()
                   if k.startswith(f"{robot}/rejected/"))

    probe.wait(lambda: rejected("iiwa_2") >= 4)
    assert rejected("iiwa_1") >= 4
    assert not any(k.endswith("/internal") for k in bridge.diagnostics.counters())


# ---------------------------------------------------------------- mocap sources
@pytest.mark.parametrize("output", ["tf", "pose"])
def test_mocap_source_frames_and_latency(ctx: Context, sim: AirHockeySim, output: str) -> None:
    with running(ctx, sim, clock_mode="lockstep", task="match", mocap_output=output,
                 mocap_noise_pos_m=0.0, mocap_noise_yaw_rad=0.0) as (bridge, probe):
        assert _reset(probe, "match", 0).success
        with bridge.locked() as s:
            s.set_puck((0.3, 0.1, 0.2), (0.0, 0.0, 0.0))
            mallets = {r: s.observe().robots[r].mallet_pos_table.copy() for r in s.ROBOTS}
            origin = bridge.ros_time_s()
        probe.clear()
        for _ in range(6):
            lockstep_period(probe, command(bridge.ros_time_s(), Q_HOME))
        t_end = bridge.ros_time_s()
        # samples whose latency has passed: stamps on the 1 kHz steps of the 120 Hz slots
        expected = [k for k in (math.ceil(i * 1000 / 120) for i in range(40))
                    if k * 1e-3 + 0.005 <= t_end - origin + 1e-9]
        key = "tf" if output == "tf" else "puck"
        for robot in sim.ROBOTS:
            probe.wait_count(f"{key}/{robot}", len(expected))
        msgs = {k: [m for _, m in v] for k, v in probe.msgs.items()}
    z = 0.5 * sim.table.puck_height
    other = {"iiwa_1": "iiwa_2", "iiwa_2": "iiwa_1"}
    for robot, sign, yaw in (("iiwa_1", 1.0, 0.2), ("iiwa_2", -1.0, 0.2 - math.pi)):
        if output == "tf":
            assert not msgs.get(f"puck/{robot}") and not msgs.get(f"mallet/{robot}")
            samples = [(find_transform(m, "TableHome", "Puck"),
                        find_transform(m, "TableHome", "OpponentMallet")) for m in msgs[f"tf/{robot}"]]
            pucks = [a.as_pose() for a, _ in samples]
            mals = [b.as_pose() for _, b in samples]
        else:
            assert not msgs.get(f"tf/{robot}")
            pucks = [pose_from_msg(m) for m in msgs[f"puck/{robot}"]]
            mals = [pose_from_msg(m) for m in msgs[f"mallet/{robot}"]]
        got = [round((p.t - origin) * 1000) for p in pucks]
        assert got == expected
        for p in pucks[1:]:  # the step-0 sample was taken before the puck was placed
            np.testing.assert_allclose(p.pos, (sign * 0.3, sign * 0.1, z), atol=1e-6)
            assert p.yaw == pytest.approx(yaw, abs=1e-6)
        m_other = mallets[other[robot]]
        for p in mals:
            np.testing.assert_allclose(p.pos[:2], sign * m_other[:2], atol=2e-3)


def test_mocap_dropout_fraction(ctx: Context, sim: AirHockeySim) -> None:
    with running(ctx, sim, clock_mode="lockstep", task="prepare", mocap_output="pose",
                 mocap_dropout=0.3) as (bridge, probe):
        assert _reset(probe, "prepare", 2).success
        probe.clear()
        for _ in range(50):
            lockstep_period(probe, command(bridge.ros_time_s(), Q_HOME))
        n = probe.n("puck/iiwa_1")
        dropped = bridge.diagnostics.count("iiwa_1/mocap_dropped/puck")
    total = n + dropped
    assert total == pytest.approx(121, abs=3)
    assert n / total == pytest.approx(0.7, abs=0.12)


# ------------------------------------------------------------------- fast mode
def test_fast_mode_advances_on_its_own_with_contiguous_stamps(ctx: Context, sim: AirHockeySim) -> None:
    with running(ctx, sim, clock_mode="fast", task="hit", mocap_output="tf") as (bridge, probe):
        probe.clear()
        wall0 = time.monotonic()
        probe.wait_count("js/iiwa_1", 500)
        probe.wait_count("clock", 500)
        wall = time.monotonic() - wall0
        js = [stamp_to_ns(m.header.stamp) for m in probe.get("js/iiwa_1")]
        clocks = [stamp_to_ns(m.clock) for m in probe.get("clock")]
    assert np.all(np.diff(js) == 1_000_000)
    assert np.all(np.diff(clocks) > 0)
    assert (js[-1] - js[0]) * 1e-9 > 0.0 and wall > 0.0


# ------------------------------------------------------------------- parameters
def test_ros_parameters_override_and_are_validated(ctx: Context, sim: AirHockeySim) -> None:
    params = dataclasses.replace(load_bridge_params(), clock_mode="lockstep")
    node = BridgeNode(params, sim=sim, topics=_topics("param_ok"), context=ctx,
                      node_name="sim_bridge_params",
                      parameter_overrides=[Parameter("mocap_rate_hz", value=60),
                                           Parameter("mocap_output", value="tf")])
    try:
        assert node.params.mocap_rate_hz == 60.0 and isinstance(node.params.mocap_rate_hz, float)
        assert node.params.mocap_output == "tf"
        assert node.get_parameter("mocap_noise_pos_m").value == 0.0005
    finally:
        node.destroy_node()
    with pytest.raises(ConfigError, match="mocap_dropout"):
        BridgeNode(params, sim=sim, topics=_topics("param_bad"), context=ctx,
                   node_name="sim_bridge_params_bad",
                   parameter_overrides=[Parameter("mocap_dropout", value=2.0)])
    assert BridgeParams().clock_mode == "realtime"


@dataclasses.dataclass(frozen=True)
class _Inner:
    gains: tuple[float, ...] = param((1.0, 2.0), unit="N m/rad", length=2, lo=0.0)
    name: str = param("a", choices=("a", "b"))


@dataclasses.dataclass(frozen=True)
class _Outer:
    rate_hz: float = param(50.0, unit="Hz", lo=1.0, hi=100.0)
    names: tuple[str, ...] = param(("x", "y"))
    inner: _Inner = dataclasses.field(default_factory=_Inner)


def test_declare_params_handles_nested_sections_and_sequences(ctx: Context) -> None:
    node = rclpy.create_node("declare_ok", context=ctx, parameter_overrides=[
        Parameter("rate_hz", value=20), Parameter("inner.gains", value=[3.0, 4.5])])
    try:
        got = declare_params(node, _Outer())
        assert got == _Outer(rate_hz=20.0, inner=_Inner(gains=(3.0, 4.5)))
        assert node.get_parameter("names").value == ["x", "y"]
        assert "[Hz]" in node.describe_parameter("rate_hz").description
    finally:
        node.destroy_node()
    for bad in (Parameter("inner.name", value="c"), Parameter("inner.gains", value=[1.0]),
                Parameter("rate_hz", value=500.0)):
        node = rclpy.create_node("declare_bad", context=ctx, parameter_overrides=[bad])
        try:
            with pytest.raises(ConfigError, match=bad.name.split(".")[-1]):
                declare_params(node, _Outer())
        finally:
            node.destroy_node()


# ------------------------------------------------------------------ entry point
def test_help_lists_the_options(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for option in ("--clock-mode", "--task", "--seed", "--params", "--topics", "--sim-params"):
        assert option in out


def test_a_future_cut_short_by_ctrl_c_is_not_reported() -> None:
    """A Ctrl-C can land inside rclpy's ``Future.__init__``; the half-built Future's failing
    ``__del__`` is dropped (no traceback on a clean stop), other unraisables still reach the
    previous hook."""
    import gc

    from rclpy.task import Future

    from airli_ros.nodes.common import quiet_interrupted_futures

    previous = sys.unraisablehook
    seen: list[object] = []
    try:
        sys.unraisablehook = seen.append
        quiet_interrupted_futures()
        quiet_interrupted_futures()  # idempotent: one wrapper
        assert getattr(sys.unraisablehook, "_airli_quiet_futures", False)
        half = Future.__new__(Future)  # as if __init__ was interrupted before its first field
        del half
        gc.collect()
        assert seen == []

        class Other:
            def __del__(self) -> None:
                raise AttributeError("a real bug")

        other = Other()
        del other
        gc.collect()
        assert len(seen) == 1 and "a real bug" in str(getattr(seen[0], "exc_value", ""))
    finally:
        sys.unraisablehook = previous


@pytest.mark.parametrize("clock_mode", ["lockstep", "realtime"])
def test_console_entry_point_stops_cleanly_on_ctrl_c(clock_mode: str) -> None:
    """In realtime mode the 1 kHz timer is nearly always running when the signal comes:
    the spin stops after that callback, so nothing publishes into a shut-down context."""
    env = dict(os.environ, ROS_DOMAIN_ID=str((int(os.environ.get("ROS_DOMAIN_ID", "0")) + 50) % 200))
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge.bridge_node", "--clock-mode", clock_mode, "--task", "hit",
         "--ros-args", "-p", "log_period_s:=1.0"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        deadline = time.monotonic() + 30.0
        assert proc.stdout is not None
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if "sim bridge up" in line or not line:
                break
        assert any("sim bridge up" in x for x in lines), "".join(lines)
        time.sleep(1.0)  # playing
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10.0) == 0
        assert time.monotonic() - t0 < 2.0  # the spin slice is 1 s; the stop wakes it at once
        rest = proc.stdout.read()
        assert "Traceback" not in rest and "FATAL" not in rest, rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
