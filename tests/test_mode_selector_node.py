"""The mode selector node in process, on sim time driven by a test /clock.

One scripted run (module fixture) drives /clock in 5 ms steps at about the wall
rate and publishes a puck state every step, phase by phase: shootable, approaching
fast, invalid, NaN, shootable, wrong frame, silence (stale), then /clock jumps
back. The tests read the Mode messages and the node's diagnostics of that run.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import pytest
import rclpy
from airli_msgs.msg import Mode, PuckState
from rclpy.context import Context
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock

from airli_ros.core.modes import Mode as Behaviour
from airli_ros.core.modes import load_mode_config
from airli_ros.core.topics import load_topics
from airli_ros.nodes.common import QOS_CLOCK, QOS_STATE, BackgroundSpinner, from_stamp, ns_to_stamp
from airli_ros.nodes.convert import PuckStateData, puck_state_to_msg
from airli_ros.nodes.mode_selector import ModeSelectorNode, load_mode_node_params, main

pytestmark = pytest.mark.ros

STEP_NS = 5_000_000  # [ns] /clock step of the test (200 Hz of sim time)
T0_NS = 10_000_000_000  # [ns] sim time at the start of the script
PHASE_S = 0.6  # [s] sim time per phase
BASE = load_topics().base_frame
CONFIG = load_mode_config()
RATE_HZ = load_mode_node_params().rate_hz


@dataclass(frozen=True)
class Phase:
    """One part of the script: what the puck estimator publishes, what the mode must become."""

    name: str
    expected: Behaviour
    pos: tuple[float, float] | None  # None: publish nothing (estimator silent)
    vel: tuple[float, float] = (0.0, 0.0)
    valid: bool = True
    frame: str = BASE


PHASES = (
    Phase("shootable", Behaviour.SHOOT, (0.90, 0.10), (0.10, 0.0)),
    Phase("approaching fast", Behaviour.DEFEND, (1.30, 0.0), (-1.5, 0.1)),
    Phase("invalid", Behaviour.HOME, (0.90, 0.10), valid=False),
    Phase("nan", Behaviour.HOME, (math.nan, 0.10)),
    Phase("shootable again", Behaviour.SHOOT, (0.95, -0.05)),
    Phase("wrong frame", Behaviour.HOME, (0.95, -0.05), frame="TableHome"),
    Phase("shootable before silence", Behaviour.SHOOT, (0.95, -0.05)),
    Phase("stale", Behaviour.HOME, None),
)


@dataclass
class Run:
    """What one scripted run produced."""

    modes: list[tuple[float, int, str, float]]  # (stamp [s], mode, reason, dwell [s])
    phase_start: dict[str, float]  # [s] sim time each phase began
    counters: dict[str, int]
    after_jump: list[tuple[float, int, str, float]]


@pytest.fixture(scope="module")
def run() -> Iterator[Run]:
    ctx = Context()
    rclpy.init(args=[], context=ctx)
    topics = dataclasses.replace(load_topics(), puck_state="/msn_test/puck/state",
                                 mode="/msn_test/mode")
    node = ModeSelectorNode(topics=topics, context=ctx, parameter_overrides=[
        Parameter("use_sim_time", Parameter.Type.BOOL, True),
        Parameter("clock_mode", value="lockstep")])
    probe = rclpy.create_node("msn_probe", context=ctx)
    clock_pub = probe.create_publisher(Clock, "/clock", QOS_CLOCK)
    puck_pub = probe.create_publisher(PuckState, topics.puck_state, QOS_STATE)
    lock = threading.Lock()
    modes: list[tuple[float, int, str, float]] = []

    def on_mode(msg: Mode) -> None:
        with lock:
            modes.append((from_stamp(msg.header.stamp), msg.mode, msg.reason, msg.dwell))

    probe.create_subscription(Mode, topics.mode, on_mode, QOS_STATE)
    phase_start: dict[str, float] = {}
    try:
        with BackgroundSpinner([node, probe], context=ctx):
            _wait_for(lambda: puck_pub.get_subscription_count() > 0
                      and probe.count_publishers(topics.mode) > 0, 5.0)
            ns = T0_NS
            clock_pub.publish(Clock(clock=ns_to_stamp(ns)))
            time.sleep(0.2)
            wall0 = time.monotonic()
            steps = 0

            def step(publish: Callable[[float], None] | None) -> None:
                nonlocal ns, steps
                ns += STEP_NS
                steps += 1
                clock_pub.publish(Clock(clock=ns_to_stamp(ns)))
                if publish is not None:
                    publish(ns / 1e9)
                time.sleep(max(0.0, wall0 + steps * STEP_NS / 1e9 - time.monotonic()))

            for ph in PHASES:
                phase_start[ph.name] = (ns + STEP_NS) / 1e9
                for _ in range(round(PHASE_S * 1e9 / STEP_NS)):
                    step(None if ph.pos is None else _puck_publisher(puck_pub, ph))
            time.sleep(0.1)
            with lock:
                n_before = len(modes)
            # /clock jumps back by 2 s (a looping bag); the node must reset and carry on
            ns -= 2_000_000_000
            for _ in range(round(0.4e9 / STEP_NS)):
                step(_puck_publisher(puck_pub, PHASES[0]))
            time.sleep(0.1)
            counters = node.diagnostics.counters()
        with lock:
            yield Run(modes=modes[:n_before], phase_start=phase_start, counters=counters,
                      after_jump=modes[n_before:])
    finally:
        node.destroy_node()
        probe.destroy_node()
        ctx.try_shutdown()


def _wait_for(cond: Callable[[], bool], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "timed out waiting for the graph"
        time.sleep(0.02)


def _puck_publisher(pub: object, ph: Phase) -> Callable[[float], None]:
    def publish(t: float) -> None:
        assert ph.pos is not None
        data = PuckStateData(t=t, frame_id=ph.frame, pos=np.array(ph.pos), vel=np.array(ph.vel),
                             yaw=0.0, cov=np.eye(4) * 1e-6, mode=PuckState.MODE_FREE,
                             valid=ph.valid, gated_count=0, reset_count=0)
        pub.publish(puck_state_to_msg(data))  # type: ignore[attr-defined]
    return publish


def _in_phase(run: Run, name: str) -> list[tuple[float, int, str, float]]:
    start = run.phase_start[name]
    return [m for m in run.modes if start <= m[0] < start + PHASE_S - 1e-9]


# ------------------------------------------------------------------------- tests
def test_publishes_at_50_hz_of_sim_time(run: Run) -> None:
    stamps = np.array([m[0] for m in run.modes])
    span = stamps[-1] - stamps[0]
    rate = (len(stamps) - 1) / span
    periods = np.diff(stamps)
    assert span > 0.9 * len(PHASES) * PHASE_S
    assert abs(rate - RATE_HZ) <= 0.1 * RATE_HZ, f"{rate:.2f} Hz over {span:.2f} s"
    assert abs(float(np.median(periods)) - 1.0 / RATE_HZ) <= 0.1 / RATE_HZ
    # every phase (silent one included) is covered at the rate: no tick lost to bad input
    for ph in PHASES:
        n = len(_in_phase(run, ph.name))
        assert abs(n - PHASE_S * RATE_HZ) <= 0.1 * PHASE_S * RATE_HZ, (ph.name, n)


@pytest.mark.parametrize("phase", PHASES, ids=[p.name for p in PHASES])
def test_scripted_puck_gives_the_expected_mode(run: Run, phase: Phase) -> None:
    msgs = _in_phase(run, phase.name)
    settle = phase.name == "stale" and CONFIG.stale_timeout or CONFIG.min_dwell
    settled = [m for m in msgs if m[0] >= run.phase_start[phase.name] + settle + 2.0 / RATE_HZ]
    assert settled, phase.name
    assert {Behaviour(m[1]) for m in settled} == {phase.expected}, (phase.name, settled[:3])
    first = next(m for m in msgs if m[1] == phase.expected)
    delay = first[0] - run.phase_start[phase.name]
    if phase.expected in (Behaviour.DEFEND, Behaviour.HOME) and phase.name != "stale":
        assert delay <= 2.0 / RATE_HZ + 1e-9, f"urgent switch took {delay:.3f} s"
    elif phase.name == "stale":  # the last sample was one clock step before the phase
        low = CONFIG.stale_timeout - STEP_NS / 1e9 - 1e-9
        assert low <= delay <= CONFIG.stale_timeout + 2.0 / RATE_HZ + 1e-9
    else:  # non-urgent: at most the minimum dwell (counted from the node's first tick)
        assert delay <= CONFIG.min_dwell + 3.0 / RATE_HZ


def test_reasons_and_dwell_are_published(run: Run) -> None:
    defend = [m for m in _in_phase(run, "approaching fast") if m[1] == Behaviour.DEFEND]
    assert "approaching" in defend[0][2] and defend[0][3] == 0.0
    assert defend[-1][3] == pytest.approx(defend[-1][0] - defend[0][0], abs=1e-6)
    stale = [m for m in _in_phase(run, "stale") if m[1] == Behaviour.HOME]
    assert "stale" in stale[-1][2]
    invalid = [m for m in _in_phase(run, "invalid") if m[1] == Behaviour.HOME]
    assert "no valid puck" in invalid[-1][2]


def test_diagnostics_count_switches_and_bad_input(run: Run) -> None:
    c = run.counters
    expected_switches = sum(1 for a, b in zip(PHASES, PHASES[1:]) if a.expected != b.expected) + 1
    assert c["switches"] >= expected_switches
    assert c["bad_messages/nan"] == round(PHASE_S * 1e9 / STEP_NS)
    assert c["bad_messages/frame"] == round(PHASE_S * 1e9 / STEP_NS)
    assert c["stale_ticks"] >= 0.8 * (PHASE_S - CONFIG.stale_timeout) * RATE_HZ
    assert c["clock_jumps"] == 1
    assert not any(k.startswith("internal_errors") for k in c)


def test_clock_jump_back_resets_and_keeps_publishing(run: Run) -> None:
    jumped = run.after_jump
    assert len(jumped) >= 0.8 * 0.4 * RATE_HZ
    assert jumped[0][0] < run.modes[-1][0] - 1.5
    assert jumped[0][1] == Behaviour.HOME
    assert jumped[-1][1] == Behaviour.SHOOT


def test_help_lists_the_options(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for option in ("--robot", "--topics", "--params", "--modes", "--rate"):
        assert option in out
