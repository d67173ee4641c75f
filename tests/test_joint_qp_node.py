"""The joint QP node in process, in a lockstep loop with a perfect fake robot.

Each test drives sim time itself, like the bridge in lockstep: per 20 ms tick it
publishes the reference (from a script or from ``MalletMPC`` run on the robot's
state), the joint state of a robot that reaches every command exactly, then /clock,
and waits for the node's command. The last test closes the loop through the real
bridge (lockstep) and the mallet MPC node (bench/strike.py's graph harness).
"""

from __future__ import annotations

import dataclasses
import gc
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rclpy
from airli_msgs.msg import MalletReference
from rclpy.context import Context
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from airli_ros.core.agent import build_mallet_mpc
from airli_ros.core.geometry import load_robot, load_table
from airli_ros.core.joint_qp import JointQpConfig
from airli_ros.core.kinematics import IiwaKinematics
from airli_ros.core.params import load_section
from airli_ros.core.topics import TopicsConfig, load_topics
from airli_ros.core.vpsto import ContactTarget, MalletRef, MpcConfig
from airli_ros.nodes.common import (
    QOS_CLOCK,
    QOS_COMMAND,
    QOS_SENSOR,
    QOS_STATE,
    BackgroundSpinner,
    from_duration,
    from_stamp,
    ns_to_stamp,
    stamp_to_ns,
)
from airli_ros.nodes.convert import (
    JointStateData,
    MalletReferenceData,
    joint_state_to_msg,
    mallet_reference_to_msg,
)
from airli_ros.nodes.joint_qp import (
    JointQpNode,
    QpNodeState,
    QpTick,
    load_joint_qp_node_params,
    main,
)
from benches import load_bench

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
ROBOT = load_robot()
TABLE = load_table()
KIN = IiwaKinematics(ROBOT)
QP_CFG = load_section(JointQpConfig, "control", "joint_qp")
MPC_CFG = load_section(MpcConfig, "control", "mpc")
NODE_PARAMS = dataclasses.replace(load_joint_qp_node_params(), log_period_s=0.0,
                                  diagnostics_period_s=0.1)
Q_LIM = ROBOT.limit_fraction * ROBOT.q_max
DQ_LIM = ROBOT.limit_fraction * ROBOT.dq_max
TICK_NS = 20_000_000  # [ns]
T0_NS = 20_000_000_000  # [ns] sim time of the first tick
WAIT_S = 10.0
HOME = np.array(ROBOT.ee_home_base[:2])
_count = iter(range(10**6))


# --------------------------------------------------------------------- harness
class Loop:
    """A joint QP node, a perfect robot that reaches every command, a lockstep clock."""

    def __init__(self, start_paused: bool = False, **changes: Any) -> None:
        tag = f"jqp{os.getpid()}_{next(_count)}"
        self.ctx = Context()
        rclpy.init(args=["test", "--ros-args", "-r", f"/clock:=/{tag}/clock"], context=self.ctx)
        base = load_topics()
        self.topics: TopicsConfig = dataclasses.replace(
            base, joint_states=f"/{tag}/joint_states", joint_command=f"/{tag}/joint_command",
            mallet_reference=f"/{tag}/reference")
        params = dataclasses.replace(NODE_PARAMS, start_paused=start_paused, **changes)
        self.ticks: list[QpTick] = []
        self.node = JointQpNode(params, topics=self.topics, context=self.ctx, node_name=f"qp_{tag}",
                                on_tick=self.ticks.append, parameter_overrides=[
                                    Parameter("use_sim_time", Parameter.Type.BOOL, True),
                                    Parameter("clock_mode", value="lockstep")])
        self.probe = rclpy.create_node(f"probe_{tag}", context=self.ctx)
        p = self.probe
        self.clock_pub = p.create_publisher(Clock, "/clock", QOS_CLOCK)
        self.js_pub = p.create_publisher(JointState, self.topics.joint_states, QOS_SENSOR)
        self.ref_pub = p.create_publisher(MalletReference, self.topics.mallet_reference, QOS_STATE)
        self.cond = threading.Condition()
        self.commands: list[JointTrajectory] = []
        p.create_subscription(JointTrajectory, self.topics.joint_command, self._on_cmd,
                              QOS_COMMAND)
        name = self.node.get_fully_qualified_name()
        self.clients = {s: p.create_client(Trigger, f"{name}/{s}")
                        for s in ("pause", "start", "stop", "reset")}
        self.q = ROBOT.q_home_array.copy()
        self.dq = np.zeros(7)
        self._due: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # commands by due time [ns]
        self.ns = T0_NS - TICK_NS
        self.spinner = BackgroundSpinner([self.node, self.probe], context=self.ctx)

    def __enter__(self) -> Loop:
        self.spinner.__enter__()
        deadline = time.monotonic() + WAIT_S
        while (self.js_pub.get_subscription_count() < 1 or self.ref_pub.get_subscription_count() < 1
               or self.clock_pub.get_subscription_count() < 1
               or self.probe.count_publishers(self.topics.joint_command) < 1):
            assert time.monotonic() < deadline, "discovery timed out"
            time.sleep(0.01)
        self.clock(self.ns)
        return self

    def __exit__(self, *exc: object) -> None:
        self.spinner.stop()
        self.node.destroy_node()
        self.probe.destroy_node()
        self.ctx.try_shutdown()
        # free the node's solvers now, not at interpreter exit (proxsuite reports late frees)
        self.ticks.clear()
        del self.node, self.spinner
        gc.collect()

    def _on_cmd(self, msg: JointTrajectory) -> None:
        with self.cond:
            self.commands.append(msg)
            self.cond.notify_all()

    @property
    def t(self) -> float:
        """[s] the current sim time."""
        return self.ns / 1e9

    def clock(self, ns: int) -> None:
        self.ns = ns
        self.clock_pub.publish(Clock(clock=ns_to_stamp(ns)))

    def publish_ref(self, ref: MalletRef, frame: str | None = None) -> None:
        self.ref_pub.publish(mallet_reference_to_msg(MalletReferenceData(
            t=ref.t, frame_id=self.topics.base_frame if frame is None else frame,
            pos=np.asarray(ref.pos, float), vel=np.asarray(ref.vel, float),
            acc=np.asarray(ref.acc, float), brake=ref.brake)))

    def publish_js(self, t: float, names: tuple[str, ...] | None = None,
                   q: np.ndarray | None = None) -> None:
        self.js_pub.publish(joint_state_to_msg(JointStateData(
            t=t, names=self.topics.joint_names if names is None else names,
            q=self.q if q is None else q, dq=self.dq[:len(self.q if q is None else q)],
            tau=np.zeros(0))))

    def step(self, ref: Callable[[float], None] | None = None, js: bool = True,
             step_ns: int = TICK_NS) -> JointTrajectory:
        """One lockstep tick: reference (``ref(t_tick)``), joint state, /clock, then the command."""
        t_next_ns = self.ns + step_ns
        t_next = t_next_ns / 1e9
        if ref is not None:
            ref(t_next)
        if js:
            self.publish_js(t_next)
        with self.cond:
            n = len(self.commands)
        self.clock(t_next_ns)
        with self.cond:
            ok = self.cond.wait_for(lambda: len(self.commands) > n, WAIT_S)
        assert ok, f"no command for {t_next:.3f} s"
        with self.cond:
            cmd = self.commands[-1]
        # the perfect robot: it is where a command said, when it said; at the next tick
        # (with the QP's lead, the command of the tick before this one is due then)
        ahead_s = from_duration(cmd.points[0].time_from_start)
        due_ns = stamp_to_ns(cmd.header.stamp) + round(ahead_s * 1e9)
        self._due[due_ns] = (np.array(cmd.points[0].positions), np.array(cmd.points[0].velocities))
        now = self._due.pop(t_next_ns + step_ns, None)
        if now is not None:
            self.q, self.dq = now
        self._due = {k: v for k, v in self._due.items() if k > t_next_ns + step_ns}
        return cmd

    def call(self, service: str) -> Trigger.Response:
        client = self.clients[service]
        assert client.wait_for_service(timeout_sec=WAIT_S)
        done = threading.Event()
        future = client.call_async(Trigger.Request())
        future.add_done_callback(lambda _: done.set())
        assert done.wait(WAIT_S), f"{service} timed out"
        return future.result()

    def mallet(self) -> tuple[np.ndarray, np.ndarray]:
        return KIN.ee_position(self.q)[:2], (KIN.ee_jacobian(self.q) @ self.dq)[:2]


class FakeMpc:
    """The mallet MPC run on the perfect robot's state (what the MPC node would send)."""

    def __init__(self, loop: Loop) -> None:
        self.loop = loop
        self.mpc = build_mallet_mpc(TABLE, ROBOT, MPC_CFG, seed=3)
        self.target: ContactTarget | np.ndarray = HOME
        self.last_sent_t = math.nan  # [s] ROS time when the last reference went out

    def __call__(self, t_tick: float) -> None:
        pos, vel = self.loop.mallet()
        if isinstance(self.target, ContactTarget):
            res = self.mpc.plan(pos, vel, self.target, t_tick)
        else:
            res = self.mpc.go_to(pos, vel, self.target, t_tick)
        self.loop.publish_ref(res.reference)
        self.last_sent_t = self.loop.t


def check_command(
    cmd: JointTrajectory, t: float, names: tuple[str, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """The message is a point 20 ms ahead (and its continuation 40 ms ahead), stamped with
    the tick plus the QP's lead, every point within 0.95 of every limit."""
    assert from_stamp(cmd.header.stamp) == pytest.approx(t + QP_CFG.lead, abs=1e-9)
    assert tuple(cmd.joint_names) == names and len(cmd.points) in (1, 2)
    for k, pt in enumerate(cmd.points):
        assert from_duration(pt.time_from_start) == pytest.approx((k + 1) * QP_CFG.dt, abs=1e-9)
        q, dq = np.array(pt.positions), np.array(pt.velocities)
        assert q.shape == (7,) and dq.shape == (7,)
        assert np.all(np.isfinite(q)) and np.all(np.isfinite(dq))
        assert np.all(np.abs(q) <= Q_LIM + 1e-12), q
        assert np.all(np.abs(dq) <= DQ_LIM + 1e-12), dq
    pt = cmd.points[0]
    return np.array(pt.positions), np.array(pt.velocities)


def check_referee(q: np.ndarray) -> None:
    """The commanded posture keeps the referee's EE and wrist/elbow constraints."""
    arm = KIN.forward(q)
    assert abs(arm.ee_pos[2] - ROBOT.ee_z_base) <= ROBOT.ee_z_tol
    assert arm.ee_pos[0] >= ROBOT.ee_x_min_base - 1e-9
    assert abs(arm.ee_pos[1]) <= ROBOT.ee_y_abs_max_base + 1e-9
    assert arm.wrist_pos[2] >= ROBOT.link_z_min_base and arm.elbow_pos[2] >= ROBOT.link_z_min_base


def speed(cmd: JointTrajectory) -> float:
    return float(np.linalg.norm(np.array(cmd.points[0].velocities)))


def check_braking(speeds: np.ndarray) -> None:
    """Joint speed [rad/s] of consecutive braking commands: down at once, then to rest.

    The QP brakes at its joint acceleration bound (from ~2 rad/s to a few per cent in
    two ticks); the EE height hold then undoes the small dip the hard stop caused
    (a few hundredths of a rad/s), the speed decays, and below the hold speed the
    node holds the position (dq = 0).
    """
    v0 = float(speeds[0])
    floor = 0.1 * v0
    assert np.all((np.diff(speeds) <= 1e-9) | (speeds[1:] <= floor)), speeds  # monotone above 10 %
    assert float(speeds[3:].max()) <= floor, speeds  # below 10 % within 60 ms
    assert np.all(np.diff(speeds[-20:]) <= 1e-9), speeds  # monotone to rest
    assert speeds[-1] == 0.0, speeds  # held


def settle_at_home(loop: Loop, mpc: FakeMpc, seconds: float) -> None:
    """Track the fake MPC's go-to home (the QP moves the arm into its working posture)."""
    mpc.target = HOME
    for _ in range(round(seconds / 0.02)):
        loop.step(mpc)


# ------------------------------------------------------------------------- tests
GARBAGE = ("valid", "valid", "valid", "nan", "inf", "huge_pos", "huge_vel", "huge_acc", "frame",
           "future", "old", "brake", "edge", "far", "js_names", "js_size", "js_nan", "js_future",
           "js_jump")


def test_commands_stay_within_limits_for_garbage_references() -> None:
    rng = np.random.default_rng(11)
    with Loop() as loop:
        rogue = loop.probe.create_publisher(JointTrajectory, loop.topics.joint_command, QOS_COMMAND)
        kinds: list[str] = []

        def garbage(t: float) -> None:
            kind = str(rng.choice(GARBAGE))
            kinds.append(kind)
            dt = MPC_CFG.dt
            # near the mallet (an MPC's next state is), anywhere in the region for "far"
            pos = loop.mallet()[0] + rng.uniform(-0.1, 0.1, 2)
            if kind == "far":
                pos = np.array([rng.uniform(0.62, 1.35), rng.uniform(-0.45, 0.45)])
            vel = rng.uniform(-2.0, 2.0, 2)
            acc = rng.uniform(-15.0, 15.0, 2)
            ref = MalletRef(t + dt, pos, vel, acc)
            frame = None
            if kind == "nan":
                ref = MalletRef(t + dt, np.array([math.nan, 0.0]), vel, acc)
            elif kind == "inf":
                ref = MalletRef(t + dt, pos, np.array([math.inf, 0.0]), acc)
            elif kind == "huge_pos":
                ref = MalletRef(t + dt, pos * 1e9, vel, acc)
            elif kind == "huge_vel":
                ref = MalletRef(t + dt, pos, vel * 1e6, acc)
            elif kind == "huge_acc":
                ref = MalletRef(t + dt, pos, vel, acc * 1e6)
            elif kind == "frame":
                frame = "TableHome"
            elif kind == "future":
                ref = MalletRef(t + 10.0, pos, vel, acc)
            elif kind == "old":
                ref = MalletRef(t - 10.0, pos, vel, acc)
            elif kind == "brake":
                ref = MalletRef(t + dt, pos, np.zeros(2), np.zeros(2), brake=True)
            elif kind == "edge":  # just inside the rejection margin, past the EE bounds
                ref = MalletRef(t + dt, np.array([ROBOT.ee_x_min_base - 0.04,
                                                  ROBOT.ee_y_abs_max_base + 0.04]), vel, acc)
            if kind.startswith("js_"):
                loop.publish_ref(MalletRef(t + dt, pos, vel, acc))
                names = loop.topics.joint_names
                if kind == "js_names":
                    loop.publish_js(t, names=tuple(reversed(names))[:6] + ("bogus",))
                elif kind == "js_size":
                    loop.publish_js(t, q=loop.q[:6])
                elif kind == "js_jump":  # a plausible-looking state 0.3 rad off: never steers the arm
                    loop.publish_js(t - 0.001, q=loop.q + 0.3 * rng.choice([-1.0, 1.0], 7))
                    loop.publish_js(t)
                elif kind == "js_future":  # far ahead, then the real one: it must still count
                    loop.publish_js(t + 10.0)
                    loop.publish_js(t)
                else:
                    loop.publish_js(t, q=np.full(7, math.nan))
                return
            loop.publish_ref(ref, frame)
            loop.publish_js(t)

        n = 250
        for _ in range(n):
            t = loop.t + 0.02
            cmd = loop.step(garbage, js=False)
            q, _ = check_command(cmd, t, loop.topics.joint_names)
            check_referee(q)
        time.sleep(0.25)  # one more diagnostics period
        c = loop.node.diagnostics.counters()
    assert c["commands"] == n and c["ticks"] == n + c["no_command"]  # + a tick before any state
    for kind, reason in (("nan", "reference/nan"), ("inf", "reference/nan"),
                         ("huge_pos", "reference/unreachable"), ("huge_vel", "reference/speed"),
                         ("huge_acc", "reference/acceleration"), ("frame", "reference/frame"),
                         ("future", "reference/future"), ("far", "reference/far"),
                         ("js_names", "joint_state/names"),
                         ("js_size", "joint_state/names"), ("js_nan", "joint_state/nan"),
                         ("js_future", "joint_state/future"), ("js_jump", "joint_state/jump")):
        assert kinds.count(kind) > 0 and c.get(f"bad_messages/{reason}", 0) > 0, kind
    assert c["status/brake_bad_reference"] > 0 and c["brake/no_joint_state"] > 0
    assert c["status/ok"] > 0.1 * n  # the good references (3 in 17) are tracked
    assert c["foreign_command_publishers"] >= 1  # the rogue publisher was noticed
    assert not any(k.startswith("internal_errors") for k in c)
    del rogue


def test_watchdog_brakes_within_100_ms_of_the_last_reference() -> None:
    with Loop() as loop:
        mpc = FakeMpc(loop)
        settle_at_home(loop, mpc, 1.0)
        mpc.target = ContactTarget(np.array([1.05, 0.25]), np.array([1.0, 1.0]), loop.t + 0.6)
        for _ in range(24):  # into the stroke, moving fast
            loop.step(mpc)
        t_last = mpc.last_sent_t  # the node received it at this ROS time
        cmds: list[tuple[float, JointTrajectory]] = []
        for _ in range(40):  # the MPC is dead from here on
            cmds.append((loop.t + 0.02, loop.step(None)))
        trips = loop.node.diagnostics.count("watchdog_trips")
        ticks = {k.t: k for k in loop.ticks}
    timeout = QP_CFG.watchdog_timeout
    status = [(t, ticks[min(ticks, key=lambda s: abs(s - t))].status) for t, _ in cmds]
    first_brake = next(t for t, s in status if s == "brake_stale_reference")
    assert t_last + timeout - 1e-9 <= first_brake <= t_last + timeout + 1e-9
    assert all(s == "ok" for t, s in status if t < first_brake)
    # braking, then holding the braked position
    after = [s for t, s in status if t >= first_brake]
    assert set(after) == {"brake_stale_reference", "hold"} and after[-1] == "hold"
    braking = [c for t, c in cmds if t >= first_brake]
    speeds = np.array([speed(c) for c in braking])
    assert speeds[0] > 0.5, "the arm was moving when the references stopped"
    check_braking(speeds)
    for t, c in cmds:
        q, _ = check_command(c, t, loop.topics.joint_names)
        check_referee(q)
    assert trips == 1


def test_pause_start_stop_services() -> None:
    with Loop(start_paused=True) as loop:
        mpc = FakeMpc(loop)
        q0 = loop.q.copy()
        # started paused: the arm is held whatever the MPC sends
        for _ in range(10):
            loop.step(mpc)
        assert loop.node.state is QpNodeState.PAUSED
        assert np.max(np.abs(loop.q - q0)) < 1e-3 and speed(loop.commands[-1]) == 0.0
        held = np.array(loop.commands[-1].points[0].positions)
        assert all(np.array_equal(np.array(c.points[0].positions), held)
                   for c in loop.commands[-8:])
        res = loop.call("start")
        assert res.success and loop.node.state is QpNodeState.APPROACH
        frac = NODE_PARAMS.approach_speed_fraction
        approach = []
        while loop.node.state is QpNodeState.APPROACH:
            cmd = loop.step(mpc)
            approach.append(np.array(cmd.points[0].velocities))
            assert np.all(np.abs(approach[-1]) <= frac * DQ_LIM + 1e-12), approach[-1]
            assert loop.t < T0_NS / 1e9 + 20.0, "the approach never ended"
        assert loop.node.state is QpNodeState.RUNNING
        # the slow approach did move the arm (home pose -> working posture), at the slow limit
        assert len(approach) > 20
        assert float(np.max(np.abs(np.array(approach)) / DQ_LIM)) > 0.5 * frac
        assert np.linalg.norm(KIN.ee_position(loop.q)[:2] - HOME) <= NODE_PARAMS.approach_pos_tol_m
        settle_at_home(loop, mpc, 0.5)
        # moving fast toward a contact, then pause: brake to rest and hold
        mpc.target = ContactTarget(np.array([1.05, -0.25]), np.array([1.2, -1.0]), loop.t + 0.6)
        for _ in range(15):
            loop.step(mpc)
        v_before = speed(loop.commands[-1])
        assert v_before > 0.5
        assert loop.call("pause").success and loop.node.state is QpNodeState.PAUSED
        paused = [loop.step(mpc) for _ in range(40)]
        check_braking(np.array([v_before] + [speed(c) for c in paused]))
        q_end = [np.array(c.points[0].positions) for c in paused[-5:]]
        assert max(float(np.max(np.abs(a - b))) for a, b in zip(q_end, q_end[1:])) < 1e-3
        # start again, strike, and stop mid-stroke: a braking command inside the call
        assert loop.call("start").success
        while loop.node.state is QpNodeState.APPROACH:
            loop.step(mpc)
            assert loop.t < T0_NS / 1e9 + 40.0, "the approach never ended"
        mpc.mpc.reset()
        mpc.target = ContactTarget(np.array([1.05, 0.25]), np.array([1.2, 1.0]), loop.t + 0.6)
        for _ in range(15):
            loop.step(mpc)
        v_run = speed(loop.commands[-1])
        assert v_run > 0.5
        loop.clock(loop.ns + TICK_NS // 2)  # mid-period: no tick due
        time.sleep(0.05)
        n_before = len(loop.commands)
        res = loop.call("stop")
        with loop.cond:
            assert loop.cond.wait_for(lambda: len(loop.commands) > n_before, WAIT_S)
            immediate = loop.commands[-1]
        assert res.success and "braking command sent" in res.message
        # sent at once, starting where the command in flight ends
        assert from_stamp(immediate.header.stamp) == pytest.approx(loop.t + QP_CFG.lead, abs=1e-9)
        assert speed(immediate) < v_run
        stopped = [loop.step(mpc, step_ns=TICK_NS // 2)]  # back on the tick grid
        stopped += [loop.step(mpc) for _ in range(39)]
        assert loop.node.state is QpNodeState.STOPPED
        check_braking(np.array([v_run, speed(immediate)] + [speed(c) for c in stopped]))
        # stays stopped until start, whatever the MPC sends; then plays again
        assert loop.call("start").success and loop.node.state is QpNodeState.APPROACH
        for _ in range(5):
            loop.step(mpc)
        c = loop.node.diagnostics.counters()
    assert c["status/brake_requested"] + c["status/hold"] >= 10 + 40 + 40
    assert c["status/hold"] >= 10
    assert not any(k.startswith("internal_errors") for k in c)


def test_lockstep_closed_loop_with_the_bridge_hits_a_target() -> None:
    strike = load_bench("strike")
    bench = strike.GraphStrikeBench(seed=0)
    try:
        c_pos = np.array([TABLE.base_offset_x - 0.45, 0.1])
        direction = np.array([math.cos(0.2), math.sin(0.2)])
        c_vel = 0.7 * float(bench.smap.max_speed(c_pos, 0.2)) * direction  # a feasible strike
        assert np.linalg.norm(c_vel) > 0.8
        trial = bench.run(c_pos, c_vel, 0.6, seed=0)
        counters = bench.graph_counters()
    finally:
        bench.close()
        sys.modules.pop("strike_bench", None)
    assert trial.pos_err <= 0.015, f"{1e3 * trial.pos_err:.1f} mm"
    assert abs(trial.time_err) <= 0.02
    assert trial.vel_err <= 0.1
    assert trial.violations == 0 and trial.fallbacks == 0
    qp = counters["joint_qp"]
    assert qp["ticks"] == qp["commands"] + qp["no_command"] and qp["no_command"] <= 1
    assert counters["mallet_mpc"]["overruns"] == 0


def test_help_lists_the_options(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for option in ("--robot", "--topics", "--params", "--rate", "--limits", "--paused"):
        assert option in out


def test_node_yaml_documents_the_start_state() -> None:
    text = (ROOT / "params" / "joint_qp_node.yaml").read_text()
    assert load_joint_qp_node_params().start_paused is False
    assert "start_paused:=true" in text and "real profile" in text
