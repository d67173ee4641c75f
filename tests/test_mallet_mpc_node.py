"""The mallet MPC node in process, on sim time driven by a test /clock.

One scripted run (module fixture): the test steps /clock by 5 ms and, at every step,
publishes a fake joint state (the arm held still, mallet off home) and a contact
plan, phase by phase: a valid plan, an invalid HOME plan, an invalid DEFEND plan, no
plan, silence of the joint states (stale), NaN joint states, wrong joint names, a
valid plan again. At each 20 ms tick the test waits for the node's reference before
going on (lockstep), so the run is deterministic. The tests compare the references
with ``MalletMPC`` run directly on the same inputs and check the fallbacks.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
import rclpy
from airli_msgs.msg import ContactPlan, MalletReference, MalletTrajectory
from rclpy.context import Context
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from airli_ros.core.agent import build_mallet_mpc, load_agent_config
from airli_ros.core.geometry import load_robot, load_table
from airli_ros.core.kinematics import IiwaKinematics
from airli_ros.core.modes import Mode
from airli_ros.core.params import load_section
from airli_ros.core.topics import load_topics
from airli_ros.core.vpsto import ContactTarget, MpcConfig
from airli_ros.nodes.common import (
    QOS_CLOCK,
    QOS_SENSOR,
    QOS_STATE,
    BackgroundSpinner,
    from_stamp,
    ns_to_stamp,
)
from airli_ros.nodes.convert import (
    ContactPlanData,
    JointStateData,
    contact_plan_to_msg,
    joint_state_to_msg,
    mallet_reference_from_msg,
    mallet_trajectory_from_msg,
)
from airli_ros.nodes.mallet_mpc import MalletMpcNode, MpcTick, load_mallet_mpc_node_params, main

pytestmark = pytest.mark.ros

STEP_NS = 5_000_000  # [ns] /clock step
TICK_STEPS = 4  # clock steps per 50 Hz tick
T0_NS = 10_000_000_000  # [ns] sim time of the first /clock
WAIT_S = 10.0  # [s] wall time any wait may take
ROBOT = load_robot()
TABLE = load_table()
KIN = IiwaKinematics(ROBOT)
AGENT = load_agent_config()
MPC_CFG = load_section(MpcConfig, "control", "mpc")
REF_AHEAD = MPC_CFG.lead + MPC_CFG.dt  # [s] a reference is stamped this long after its tick
NODE_PARAMS = dataclasses.replace(load_mallet_mpc_node_params(), seed=7, log_period_s=0.0,
                                  diagnostics_period_s=0.1)
# the arm held still with the mallet at (0.95, 0.15), away from every rest point
Q_HELD, _ = KIN.inverse_position(np.array([0.95, 0.15, ROBOT.ee_z_base]), ROBOT.q_home_array)
MALLET_HELD = KIN.ee_position(Q_HELD)[:2]
TARGET_POS = np.array([1.10, -0.05])  # [m] contact (base frame)
TARGET_VEL = np.array([1.2, -0.2])  # [m/s]


@dataclass(frozen=True)
class Phase:
    """One part of the script: what the test publishes each clock step."""

    name: str
    duration_s: float
    plan: str  # "valid" | "home" | "defend" | "none"
    joint_state: str = "ok"  # "ok" | "silent" | "nan" | "names" | "future_once"
    contact_in_s: float = 0.6  # [s] contact time of the valid plan after the run's start


PHASES = (
    Phase("valid plan", 0.8, "valid"),
    Phase("invalid HOME plan", 0.5, "home"),
    Phase("invalid DEFEND plan", 0.5, "defend"),
    Phase("no plan", 0.5, "none"),
    Phase("stale joint states", 0.2, "valid", "silent"),
    Phase("NaN joint states", 0.1, "valid", "nan"),
    Phase("wrong joint names", 0.1, "valid", "names"),
    Phase("one joint state far ahead", 0.2, "valid", "future_once"),
    Phase("valid plan again", 0.3, "valid", contact_in_s=4.0),
)


@dataclass
class Run:
    """What the scripted run produced."""

    refs: list[tuple[float, MalletReference]]  # (planning time [s], message)
    trajs: list[MalletTrajectory]
    ticks: list[MpcTick]
    phase_start: dict[str, float]  # [s] sim time of each phase's first step
    contact_t: float  # [s] absolute contact time of the first valid plan
    last_js_t: float  # [s] stamp of the last joint state before the silence
    counters: dict[str, int]


def make_context(tag: str) -> Context:
    """A context whose /clock is private to this test (remapped), so no other clock leaks in."""
    ctx = Context()
    rclpy.init(args=["test", "--ros-args", "-r", f"/clock:=/{tag}/clock"], context=ctx)
    return ctx


def _wait_for(cond: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.001)


@dataclass
class Rig:
    """The node under test on a private /clock, and a probe node with its input publishers."""

    ctx: Context
    topics: Any
    node: MalletMpcNode
    probe: Any
    clock_pub: Any
    js_pub: Any
    plan_pub: Any


def make_rig(tag: str, params: Any, ticks: list[MpcTick]) -> Rig:
    """The MPC node (lockstep sim time, topics under ``/tag``) and a probe publishing to it."""
    ctx = make_context(tag)
    topics = dataclasses.replace(
        load_topics(), joint_states=f"/{tag}/joint_states", contact_plan=f"/{tag}/contact_plan",
        mallet_reference=f"/{tag}/reference", mallet_trajectory=f"/{tag}/trajectory")
    node = MalletMpcNode(params, topics=topics, context=ctx, on_tick=ticks.append,
                         parameter_overrides=[Parameter("use_sim_time", Parameter.Type.BOOL, True),
                                              Parameter("clock_mode", value="lockstep")])
    probe = rclpy.create_node(f"{tag}_probe", context=ctx)
    return Rig(ctx, topics, node, probe, probe.create_publisher(Clock, "/clock", QOS_CLOCK),
               probe.create_publisher(JointState, topics.joint_states, QOS_SENSOR),
               probe.create_publisher(ContactPlan, topics.contact_plan, QOS_STATE))


@pytest.fixture(scope="module")
def run() -> Iterator[Run]:
    tag = f"mpcn{os.getpid()}"
    ticks: list[MpcTick] = []
    rig = make_rig(tag, NODE_PARAMS, ticks)
    ctx, topics, node, probe = rig.ctx, rig.topics, rig.node, rig.probe
    clock_pub, js_pub, plan_pub = rig.clock_pub, rig.js_pub, rig.plan_pub
    lock = threading.Lock()
    refs: list[tuple[float, MalletReference]] = []
    trajs: list[MalletTrajectory] = []

    def on_ref(msg: MalletReference) -> None:
        with lock:
            refs.append((from_stamp(msg.header.stamp), msg))

    def on_traj(msg: MalletTrajectory) -> None:
        with lock:
            trajs.append(msg)

    probe.create_subscription(MalletReference, topics.mallet_reference, on_ref, QOS_STATE)
    probe.create_subscription(MalletTrajectory, topics.mallet_trajectory, on_traj, QOS_STATE)
    contact_t = T0_NS / 1e9 + 0.6
    ns = T0_NS
    phase_start: dict[str, float] = {}
    last_js_t = math.nan

    def publish_js(t: float, kind: str) -> None:
        if kind == "future":  # a stamp 1000 s ahead, the state itself fine
            t += 1000.0
        names = topics.joint_names
        q = Q_HELD.copy()
        if kind == "nan":
            q[2] = math.nan
        if kind == "names":
            names = tuple(f"other_joint_{i}" for i in range(7))
        js_pub.publish(joint_state_to_msg(JointStateData(t=t, names=names, q=q, dq=np.zeros(7),
                                                         tau=np.zeros(0))))

    def publish_plan(t: float, kind: str, contact: float = contact_t) -> None:
        if kind == "none":
            return
        mode = {"valid": Mode.SHOOT, "home": Mode.HOME, "defend": Mode.DEFEND}[kind]
        plan_pub.publish(contact_plan_to_msg(ContactPlanData(
            t=t, frame_id=topics.base_frame, mode=int(mode), valid=kind == "valid",
            contact_time=contact, mallet_pos=TARGET_POS, mallet_vel=TARGET_VEL,
            puck_pos=TARGET_POS + np.array([0.08, 0.0]), angle=0.0, p_goal=0.5,
            expected_speed=1.0, reason="test")))

    try:
        with BackgroundSpinner([node, probe], context=ctx):
            _wait_for(lambda: js_pub.get_subscription_count() > 0
                      and plan_pub.get_subscription_count() > 0
                      and probe.count_publishers(topics.mallet_reference) > 0
                      and clock_pub.get_subscription_count() > 0, "discovery")
            # first tick: no joint state yet -> a braking reference (and an MPC reset)
            clock_pub.publish(Clock(clock=ns_to_stamp(ns)))
            _wait_for(lambda: len(refs) >= 1, "the first reference")
            publish_js(ns / 1e9, "ok")
            publish_plan(ns / 1e9, "valid")
            _wait_for(lambda: node.diagnostics.count("plans") >= 1
                      and node.diagnostics.count("joint_states") >= 1, "the first inputs")
            last_ok = math.nan
            for ph in PHASES:
                phase_start[ph.name] = (ns + STEP_NS) / 1e9
                if ph.joint_state == "silent":
                    last_js_t = last_ok
                for k in range(round(ph.duration_s * 1e9 / STEP_NS)):
                    ns += STEP_NS
                    t = ns / 1e9
                    kind = ph.joint_state
                    if kind == "future_once":
                        kind = "future" if k == 0 else "ok"
                    if kind != "silent":
                        publish_js(t, kind)
                        if kind == "ok":
                            last_ok = t
                    publish_plan(t, ph.plan, T0_NS / 1e9 + ph.contact_in_s)
                    with lock:
                        n_refs = len(refs)
                    clock_pub.publish(Clock(clock=ns_to_stamp(ns)))
                    if (ns - T0_NS) % (TICK_STEPS * STEP_NS) == 0:  # a tick: wait for its output
                        _wait_for(lambda n=n_refs: len(refs) > n, f"the reference of {t:.3f} s")
            time.sleep(0.05)
            counters = node.diagnostics.counters()
        with lock:
            yield Run(refs=list(refs), trajs=list(trajs), ticks=list(ticks),
                      phase_start=phase_start, contact_t=contact_t, last_js_t=last_js_t,
                      counters=counters)
    finally:
        node.destroy_node()
        probe.destroy_node()
        ctx.try_shutdown()


def _in_phase(run: Run, name: str) -> list[tuple[float, MalletReference]]:
    start = run.phase_start[name]
    ph = next(p for p in PHASES if p.name == name)
    return [r for r in run.refs if start - 1e-9 <= r[0] - REF_AHEAD < start + ph.duration_s - 1e-9]


def _planning_times(run: Run, name: str) -> list[float]:
    return [r[0] - REF_AHEAD for r in _in_phase(run, name)]


# ------------------------------------------------------------------------- tests
def test_references_at_50_hz_of_sim_time(run: Run) -> None:
    stamps = np.array([r[0] for r in run.refs])
    span = stamps[-1] - stamps[0]
    rate = (len(stamps) - 1) / span
    assert span >= 0.95 * sum(p.duration_s for p in PHASES)
    assert abs(rate - NODE_PARAMS.rate_hz) <= 0.1 * NODE_PARAMS.rate_hz, f"{rate:.2f} Hz"
    assert float(np.median(np.diff(stamps))) == pytest.approx(1.0 / NODE_PARAMS.rate_hz, abs=1e-6)
    assert len(run.trajs) == len(run.refs)  # one trajectory per reference
    # every phase is covered at the rate, the fallbacks included
    for ph in PHASES:
        n = len(_in_phase(run, ph.name))
        expected = ph.duration_s * NODE_PARAMS.rate_hz
        assert abs(n - expected) <= 0.1 * expected + 1


def test_references_equal_the_mpc_run_directly(run: Run) -> None:
    """Same inputs (held mallet, the plan, the tick times) -> the same references, exactly."""
    mpc = build_mallet_mpc(TABLE, ROBOT, MPC_CFG, seed=NODE_PARAMS.seed)
    target = ContactTarget(TARGET_POS.copy(), TARGET_VEL.copy(), run.contact_t)
    phase = _in_phase(run, "valid plan")
    assert len(phase) >= 0.9 * 0.8 * NODE_PARAMS.rate_hz
    traj_by_t = {from_stamp(m.header.stamp): m for m in run.trajs}
    statuses = set()
    for t_ref, msg in phase:
        t = t_ref - REF_AHEAD
        traj = traj_by_t[min(traj_by_t, key=lambda s: abs(s - t))]
        t_plan = from_stamp(traj.header.stamp)
        assert abs(t_plan - t) < 1e-9
        res = mpc.plan(MALLET_HELD, np.zeros(2), target, t_plan)
        statuses.add(res.status.value)
        got = mallet_reference_from_msg(msg)
        assert got.t == pytest.approx(res.reference.t, abs=1e-9)
        np.testing.assert_allclose(got.pos, res.reference.pos, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got.vel, res.reference.vel, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got.acc, res.reference.acc, rtol=0, atol=1e-12)
        assert got.brake is False
        path = mallet_trajectory_from_msg(traj)
        assert path is not None and path.candidates == res.n_candidates
        np.testing.assert_allclose(path.pos, res.samples_pos, rtol=0, atol=1e-12)
        np.testing.assert_allclose(path.t_offsets, res.samples_t - t_plan, rtol=0, atol=1e-9)
    # the phase went through planning toward the contact and braking after it
    assert {"ok", "braking_past_contact"} <= statuses
    ticks = [k for k in run.ticks if k.plan_used is not None]
    np.testing.assert_allclose(ticks[0].mallet_pos, MALLET_HELD, atol=1e-12)


@pytest.mark.parametrize("phase, rest", [("invalid HOME plan", AGENT.home_xy),
                                         ("invalid DEFEND plan", AGENT.defend_rest_xy),
                                         ("no plan", AGENT.home_xy)])
def test_no_valid_plan_goes_to_the_rest_point(
    run: Run, phase: str, rest: tuple[float, ...]
) -> None:
    times = _planning_times(run, phase)
    delay = NODE_PARAMS.plan_max_age_s if phase == "no plan" else 0.0
    settled = [t for t in times if t >= run.phase_start[phase] + delay + 2 * MPC_CFG.dt]
    assert settled
    ends = []
    for m in run.trajs:
        t = from_stamp(m.header.stamp)
        if settled[0] <= t <= settled[-1] + 1e-9:
            path = mallet_trajectory_from_msg(m)
            assert path is not None
            ends.append(path.pos[-1])
    assert ends
    np.testing.assert_allclose(np.array(ends), np.tile(rest, (len(ends), 1)), atol=1e-6)
    for t_ref, msg in _in_phase(run, phase):
        ref = mallet_reference_from_msg(msg)
        assert not ref.brake and np.all(np.isfinite(ref.pos))
        # the first step leaves the held mallet toward the rest point
        if t_ref - REF_AHEAD >= settled[0]:
            to_rest = np.asarray(rest) - MALLET_HELD
            assert float(np.dot(ref.pos - MALLET_HELD, to_rest)) > 0.0


def test_stale_joint_states_give_a_braking_reference(run: Run) -> None:
    phase = _in_phase(run, "stale joint states")
    braking = [t - REF_AHEAD for t, m in phase if m.brake]
    planning = [t - REF_AHEAD for t, m in phase if not m.brake]
    timeout = NODE_PARAMS.joint_state_timeout_s
    assert braking and planning
    # braking from the first tick past the timeout, and every tick after
    assert braking[0] <= run.last_js_t + timeout + MPC_CFG.dt + 1e-9
    assert braking[0] > run.last_js_t + timeout - 1e-9
    assert max(planning) < braking[0]
    assert run.counters["brake/stale_joint_state"] == len(braking)


@pytest.mark.parametrize("phase, reason", [("NaN joint states", "joint_state/nan"),
                                           ("wrong joint names", "joint_state/names")])
def test_bad_joint_states_brake_at_the_next_tick(run: Run, phase: str, reason: str) -> None:
    refs = _in_phase(run, phase)
    assert refs and all(m.brake for _, m in refs), [m.brake for _, m in refs]
    assert run.counters[f"bad_messages/{reason}"] == round(0.1 * 1e9 / STEP_NS)
    assert all(math.isfinite(v) for _, m in refs for v in (m.x, m.y, m.vx, m.vy))


def test_a_joint_state_stamped_far_ahead_is_dropped_and_planning_goes_on(run: Run) -> None:
    refs = _in_phase(run, "one joint state far ahead")
    # the first tick may still brake (the wrong names of the phase before); then it plans
    assert refs and not any(m.brake for _, m in refs[1:]), [m.brake for _, m in refs]
    assert run.counters["bad_messages/joint_state/future"] == 1
    assert run.counters.get("bad_messages/joint_state/out_of_order", 0) == 0


def test_planning_resumes_and_counts_are_published(run: Run) -> None:
    again = _in_phase(run, "valid plan again")
    assert not any(m.brake for _, m in again[1:])
    t_again = _planning_times(run, "valid plan again")
    statuses = [k.result.status.value for k in run.ticks
                if k.result is not None and t_again[1] - 1e-9 <= k.t <= t_again[-1] + 1e-9]
    assert statuses and set(statuses) == {"ok"}
    c = run.counters
    assert c["ticks"] == len(run.refs)  # one reference per tick, fallbacks included
    assert c["status/ok"] > 0 and c["status/goto"] > 0
    assert c["overruns"] == 0 and c["skipped_ticks"] == 0 and c["clock_jumps"] == 0
    assert not any(k.startswith("internal_errors") for k in c)
    compute = [k.compute_s for k in run.ticks if k.result is not None]
    assert max(compute) > 0.0
    assert all(k.result.n_candidates in (0, MPC_CFG.n_candidates) for k in run.ticks
               if k.result is not None)


def test_help_lists_the_options(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for option in ("--robot", "--topics", "--params", "--rate", "--seed"):
        assert option in out


def test_a_tick_waits_for_the_plan_of_its_period_while_the_planner_is_alive() -> None:
    """Plan sync: a tick whose period's plan is not in (the planner's newest is from the
    period before) waits; the plan's arrival runs it, planned toward that plan for the
    tick's time; a joint state stamped ``plan_sync_s`` past the tick ends the wait with
    the last plan; a silent planner (newest plan two periods old) is not waited for."""
    tag = f"mpcs{os.getpid()}"
    params = dataclasses.replace(NODE_PARAMS, plan_sync_wall_s=5.0)  # the wall limit stays out
    ticks: list[MpcTick] = []
    rig = make_rig(tag, params, ticks)
    ctx, topics, node, probe = rig.ctx, rig.topics, rig.node, rig.probe
    clock_pub, js_pub, plan_pub = rig.clock_pub, rig.js_pub, rig.plan_pub
    refs: list[float] = []
    probe.create_subscription(MalletReference, topics.mallet_reference,
                              lambda m: refs.append(from_stamp(m.header.stamp)), QOS_STATE)
    period = 1.0 / params.rate_hz
    contact = T0_NS / 1e9 + 0.6
    aims = {0: np.array([1.10, -0.05]), 1: np.array([1.05, 0.10])}  # plan of tick k aims here

    def plan(t: float, k: int) -> None:
        plan_pub.publish(contact_plan_to_msg(ContactPlanData(
            t=t, frame_id=topics.base_frame, mode=int(Mode.SHOOT), valid=True,
            contact_time=contact, mallet_pos=aims[k], mallet_vel=TARGET_VEL,
            puck_pos=aims[k] + np.array([0.08, 0.0]), angle=0.0, p_goal=0.5,
            expected_speed=1.0, reason="test")))

    def step(ns: int) -> None:  # the bridge's order: joint state, then /clock
        js_pub.publish(joint_state_to_msg(JointStateData(
            t=ns / 1e9, names=topics.joint_names, q=Q_HELD, dq=np.zeros(7), tau=np.zeros(0))))
        clock_pub.publish(Clock(clock=ns_to_stamp(ns)))

    tick_ns = [T0_NS + round(k * period * 1e9) for k in range(4)]
    try:
        with BackgroundSpinner([node, probe], context=ctx):
            _wait_for(lambda: js_pub.get_subscription_count() > 0
                      and plan_pub.get_subscription_count() > 0
                      and probe.count_publishers(topics.mallet_reference) > 0
                      and clock_pub.get_subscription_count() > 0, "discovery")
            # tick 0: its plan is in before its clock -> planned at once (the node takes
            # plans only once it has a clock)
            step(tick_ns[0] - STEP_NS)
            _wait_for(lambda: node.diagnostics.count("joint_states") >= 1, "the first clock")
            time.sleep(0.05)
            plan(tick_ns[0] / 1e9, 0)
            _wait_for(lambda: node.diagnostics.count("plans") >= 1, "the first plan")
            n0 = len(refs)  # a first sample may tick too (no plan then)
            step(tick_ns[0])
            _wait_for(lambda: len(refs) > n0, "tick 0's reference")
            assert node.diagnostics.count("plan_waits") == 0
            np.testing.assert_allclose(ticks[-1].plan_used.pos, aims[0], atol=0)
            refs[:] = refs[-1:]
            # tick 1: no plan yet -> it waits; the plan comes -> planned toward it, for tick 1
            step(tick_ns[1])
            _wait_for(lambda: node.diagnostics.count("plan_waits") >= 1, "tick 1's wait")
            time.sleep(0.2)
            assert len(refs) == 1  # nothing while it waits
            plan(tick_ns[1] / 1e9, 1)
            _wait_for(lambda: len(refs) >= 2, "tick 1's reference")
            assert refs[1] == pytest.approx(tick_ns[1] / 1e9 + REF_AHEAD, abs=1e-9)
            np.testing.assert_allclose(ticks[-1].plan_used.pos, aims[1], atol=0)
            assert ticks[-1].t == pytest.approx(tick_ns[1] / 1e9, abs=1e-9)
            # tick 2: no plan; a joint state plan_sync_s later ends the wait, with plan 1
            step(tick_ns[2])
            _wait_for(lambda: node.diagnostics.count("plan_waits") >= 2, "tick 2's wait")
            sync_ns = round(params.plan_sync_s * 1e9)
            for ns in range(tick_ns[2] + STEP_NS, tick_ns[2] + sync_ns, STEP_NS):
                step(ns)
            time.sleep(0.2)
            assert len(refs) == 2
            step(tick_ns[2] + sync_ns)
            _wait_for(lambda: len(refs) >= 3, "tick 2's reference after the wait")
            assert refs[2] == pytest.approx(tick_ns[2] / 1e9 + REF_AHEAD, abs=1e-9)
            np.testing.assert_allclose(ticks[-1].plan_used.pos, aims[1], atol=0)
            assert node.diagnostics.count("plan_wait_timeouts") == 1
            # tick 3: the newest plan is two periods old (a silent planner): no wait
            step(tick_ns[3])
            _wait_for(lambda: len(refs) >= 4, "tick 3's reference")
            assert node.diagnostics.count("plan_waits") == 2
            assert refs[3] == pytest.approx(tick_ns[3] / 1e9 + REF_AHEAD, abs=1e-9)
    finally:
        node.destroy_node()
        probe.destroy_node()
        ctx.try_shutdown()
