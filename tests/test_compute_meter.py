"""The callback meter of airli_ros/nodes/common.py (``-p compute_meter:=true``)."""

from __future__ import annotations

import re
import time

import pytest
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter
from std_msgs.msg import String

from airli_ros.core.errors import AirliError
from airli_ros.nodes.common import (
    QOS_STATE,
    CallbackMeter,
    Diagnostics,
    RateLimitedLog,
    parse_meter_bins,
    raised_at,
    report_internal_error,
)
from airli_ros.jobs.replay import LockstepExecutor

pytestmark = pytest.mark.ros

BIN_S = 0.005  # [s]


@pytest.fixture()
def node():  # type: ignore[no-untyped-def]
    ctx = Context()
    rclpy.init(args=[], context=ctx)
    n = rclpy.create_node("meter_test", context=ctx, parameter_overrides=[
        Parameter("compute_meter", Parameter.Type.BOOL, True),
        Parameter("compute_meter_bin_s", Parameter.Type.DOUBLE, BIN_S)])
    yield n
    n.destroy_node()
    ctx.try_shutdown()


def test_bins_sum_the_calls_begun_in_them(node) -> None:  # type: ignore[no-untyped-def]
    meter = CallbackMeter(node, BIN_S)
    # bin 100: two calls (1 ms + 2 ms); bin 101: one call (4 ms); bin 103 stays open
    for start, dur in ((100.2 * BIN_S, 0.001), (100.7 * BIN_S, 0.002), (101.1 * BIN_S, 0.004),
                       (time.monotonic() + 10.0, 0.003)):
        meter.record("sub:/x", start, dur)
    kv = dict(meter.key_values())
    assert parse_meter_bins(kv["compute/sub:/x/bins_us"]) == [(100, pytest.approx(0.003)),
                                                             (101, pytest.approx(0.004))]
    assert kv["compute/sub:/x/calls"] == "4"
    assert float(kv["compute/sub:/x/max_ms"]) == pytest.approx(4.0)
    assert float(kv["compute/sub:/x/p50_ms"]) == pytest.approx(2.5)
    # closed bins are handed out once
    assert dict(meter.key_values())["compute/sub:/x/bins_us"] == ""


def test_bad_bin_width_is_refused(node) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(AirliError, match="compute_meter_bin_s"):
        CallbackMeter(node, 0.0)


def test_diagnostics_time_every_callback_but_their_own(node) -> None:  # type: ignore[no-untyped-def]
    diag = Diagnostics(node, "meter_test: x", period_s=0.0)
    assert diag.meter is not None and diag.meter.bin_s == BIN_S
    got: list[str] = []
    pub = node.create_publisher(String, "/meter_test/x", QOS_STATE)
    node.create_subscription(String, "/meter_test/x", lambda m: got.append(m.data), QOS_STATE)
    diag.meter.install()
    executor = LockstepExecutor()
    executor.add_node(node)
    for i in range(5):
        pub.publish(String(data=str(i)))
        executor.settle()
    assert got == ["0", "1", "2", "3", "4"]  # the wrapped callback still runs
    values = {kv.key: kv.value for kv in diag.build().status[0].values}
    assert values["compute/sub:/meter_test/x/calls"] == "5"
    assert float(values["compute/sub:/meter_test/x/max_ms"]) >= 0.0


def test_meter_is_off_unless_asked() -> None:
    ctx = Context()
    rclpy.init(args=[], context=ctx)
    n = rclpy.create_node("meter_off", context=ctx)
    try:
        diag = Diagnostics(n, "meter_off: x", period_s=0.0)
        assert diag.meter is None
        assert not any(kv.key.startswith("compute/") for kv in diag.build().status[0].values)
    finally:
        n.destroy_node()
        ctx.try_shutdown()


def _fail_deep(depth: int) -> None:
    if depth == 0:
        raise ValueError("deep")
    _fail_deep(depth - 1)


def test_internal_errors_are_counted_and_logged_with_where_they_were_raised(
        node) -> None:  # type: ignore[no-untyped-def]
    diag = Diagnostics(node, "meter_test: x", period_s=0.0)
    log = RateLimitedLog(node, period_s=10.0)
    lines: list[str] = []
    log._logger = type("L", (), {"warning": staticmethod(lines.append)})()
    for _ in range(3):
        try:
            _fail_deep(4)
        except ValueError as exc:
            report_internal_error(diag, log, "tick", exc)
            where = raised_at(exc)
    values = {kv.key: kv.value for kv in diag.build().status[0].values}
    assert values["internal_errors/tick"] == "3"
    assert len(lines) == 1  # rate-limited per key
    line = r"test_compute_meter.py:\d+ in _fail_deep"
    assert re.fullmatch(" <- ".join([line] * 3), where)
    assert lines[0].startswith("tick: unexpected ValueError('deep') at test_compute_meter.py:")
