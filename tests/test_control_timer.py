"""The nodes' periodic timer under sim time (``create_control_timer`` in nodes/common.py)."""

from __future__ import annotations

import time

import pytest
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter
from rclpy.time import Time
from rosgraph_msgs.msg import Clock

from airli_ros.core.errors import AirliError, ConfigError
from airli_ros.jobs.replay import LockstepExecutor
from airli_ros.nodes.common import (
    QOS_CLOCK,
    BackgroundSpinner,
    Diagnostics,
    SimTimeTimer,
    create_control_timer,
    to_stamp,
)

pytestmark = pytest.mark.ros

PERIOD_NS = 20_000_000


@pytest.fixture()
def context():  # type: ignore[no-untyped-def]
    ctx = Context()
    rclpy.init(args=[], context=ctx)
    yield ctx
    ctx.try_shutdown()


def _node(context: Context, *, sim: bool, meter: bool = False,  # type: ignore[no-untyped-def]
          clock_mode: str | None = None, name: str = "control_timer_test"):
    overrides = [Parameter("use_sim_time", Parameter.Type.BOOL, sim)]
    if meter:
        overrides.append(Parameter("compute_meter", Parameter.Type.BOOL, True))
    if clock_mode is not None:
        overrides.append(Parameter("clock_mode", value=clock_mode))
    return rclpy.create_node(name, context=context, parameter_overrides=overrides)


def _set(node, t_ns: int) -> None:  # type: ignore[no-untyped-def]
    node.get_clock().set_ros_time_override(Time(nanoseconds=t_ns))


def test_a_lockstep_clock_gets_the_sample_driven_timer_and_other_modes_an_rclpy_one(context) -> None:  # type: ignore[no-untyped-def]
    lockstep = _node(context, sim=True, clock_mode="lockstep", name="t_lockstep")
    assert isinstance(create_control_timer(lockstep, 0.02, lambda: None), SimTimeTimer)
    for name, sim, mode in (("t_realtime", True, None), ("t_fast", True, "fast"),
                            ("t_wall", False, None)):
        node = _node(context, sim=sim, clock_mode=mode, name=name)
        timer = create_control_timer(node, 0.02, lambda: None)
        assert not isinstance(timer, SimTimeTimer) and timer in list(node.timers), name
        node.destroy_node()
    for name, sim, mode, why in (("t_bad", True, "stepped", "not one of"),
                                 ("t_nosim", False, "lockstep", "needs use_sim_time")):
        node = _node(context, sim=sim, clock_mode=mode, name=name)
        with pytest.raises(ConfigError, match=why):
            create_control_timer(node, 0.02, lambda: None)
        node.destroy_node()
    with pytest.raises(AirliError, match="period"):
        SimTimeTimer(lockstep, 0.0, lambda: None)
    lockstep.destroy_node()


def _deferred(node, period_s: float = 0.02) -> SimTimeTimer:  # type: ignore[no-untyped-def]
    """A timer whose due calls are taken by hand (no executor spins in these tests)."""
    timer = SimTimeTimer(node, period_s, lambda: None)
    timer.deferred = True
    return timer


def _step(node, timer: SimTimeTimer, t_ns: int, fired: list[int]) -> None:  # type: ignore[no-untyped-def]
    _set(node, t_ns)
    if timer.take_pending():
        fired.append(t_ns)


def test_it_is_due_once_per_period_of_a_1_khz_clock_on_the_period_grid(context) -> None:  # type: ignore[no-untyped-def]
    node = _node(context, sim=True)
    timer, fired = _deferred(node), []
    for ms in range(1, 1001):
        _step(node, timer, ms * 1_000_000, fired)
    assert fired == [k * PERIOD_NS for k in range(1, 51)]
    # a clock that starts late: due at once, then on the grid, never mid-period
    node2, fired2 = _node(context, sim=True), []
    timer2 = _deferred(node2)
    for t_ns in (19_980_000_000, 19_990_000_000, 20_000_000_000, 20_010_000_000, 20_020_000_000):
        _step(node2, timer2, t_ns, fired2)
    assert fired2 == [19_980_000_000, 20_000_000_000, 20_020_000_000]
    node.destroy_node()
    node2.destroy_node()


def test_late_samples_skip_missed_periods_and_a_jump_back_restarts_one_period_on(context) -> None:  # type: ignore[no-untyped-def]
    node = _node(context, sim=True)
    timer, fired = _deferred(node), []
    _step(node, timer, 10_000_000, fired)    # before the first call (20 ms): nothing
    _step(node, timer, 105_000_000, fired)   # 85 ms late: one call, the grid kept (next at 120 ms)
    assert fired == [105_000_000] and timer.next_call_ns == 120_000_000
    _step(node, timer, 119_000_000, fired)
    _step(node, timer, 120_000_000, fired)
    assert fired[-1] == 120_000_000 and timer.next_call_ns == 140_000_000
    _step(node, timer, 50_000_000, fired)    # back past the last call (a looping bag)
    assert fired[-1] == 120_000_000 and timer.next_call_ns == 70_000_000
    _step(node, timer, 70_000_000, fired)
    assert fired[-1] == 70_000_000 and len(fired) == 3
    timer.cancel()
    _step(node, timer, 200_000_000, fired)
    assert len(fired) == 3
    node.destroy_node()


def _metered_tick(node, work_s: float) -> tuple[list[int], Diagnostics]:  # type: ignore[no-untyped-def]
    """A 20 ms control timer on ``node`` whose tick records its time and works ``work_s``,
    and the node's diagnostics with the callback meter installed."""
    fired: list[int] = []

    def tick() -> None:
        fired.append(node.get_clock().now().nanoseconds)
        time.sleep(work_s)

    create_control_timer(node, 0.02, tick)
    diag = Diagnostics(node, "control_timer_test: x", period_s=0.0)
    assert diag.meter is not None
    diag.meter.install()
    return fired, diag


def test_the_lockstep_executor_runs_the_tick_after_the_inputs_and_the_meter_counts_it_as_a_timer(context) -> None:  # type: ignore[no-untyped-def]
    node = _node(context, sim=True, meter=True, clock_mode="lockstep")
    pub = node.create_publisher(Clock, "/clock", QOS_CLOCK)
    work_s = 0.003
    fired, diag = _metered_tick(node, work_s)
    executor = LockstepExecutor()
    executor.add_node(node)
    n = 200
    for k in range(1, n + 1):
        pub.publish(Clock(clock=to_stamp(k * 0.02)))
        executor.settle()
    assert fired == [k * PERIOD_NS for k in range(1, n + 1)]
    values = {kv.key: kv.value for kv in diag.build().status[0].values}
    assert values["compute/timer:20ms/calls"] == str(n)
    assert float(values["compute/timer:20ms/p50_ms"]) >= 1e3 * work_s
    # the lockstep executor runs the tick after the /clock callback, not inside it
    assert values["compute/sub:/clock/calls"] == str(n)
    assert float(values["compute/sub:/clock/p50_ms"]) < 0.5 * 1e3 * work_s
    node.destroy_node()


def test_an_events_executor_runs_the_tick_once_for_every_lockstep_clock(context) -> None:  # type: ignore[no-untyped-def]
    """The executor the nodes spin in: every /clock at a 20 ms step gives one tick at
    that time, sample by sample, as the lockstep bridge waits for each command; the
    tick runs after the /clock callback (the steady-time relay), timed as a timer."""
    node = _node(context, sim=True, meter=True, clock_mode="lockstep")
    feeder = rclpy.create_node("control_timer_clock", context=context)
    pub = feeder.create_publisher(Clock, "/clock", QOS_CLOCK)
    work_s = 0.002
    fired, diag = _metered_tick(node, work_s)
    spinner = BackgroundSpinner([node], context=context).__enter__()
    try:
        deadline = time.monotonic() + 10.0
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        n = 300
        for k in range(1, n + 1):
            pub.publish(Clock(clock=to_stamp(k * 0.02)))
            step_end = time.monotonic() + 2.0
            while len(fired) < k and time.monotonic() < step_end:
                time.sleep(0.0005)
            assert len(fired) == k, f"no tick for the /clock of {k * 0.02:.2f} s"
        assert fired == [k * PERIOD_NS for k in range(1, n + 1)]
        time.sleep(0.1)  # the last tick's work and its record
        values = {kv.key: kv.value for kv in diag.build().status[0].values}
        assert values["compute/timer:20ms/calls"] == str(n)
        assert float(values["compute/timer:20ms/p50_ms"]) >= 1e3 * work_s
        assert float(values["compute/sub:/clock/p50_ms"]) < 0.5 * 1e3 * work_s
    finally:
        spinner.stop()
        feeder.destroy_node()
        node.destroy_node()
