"""Helpers every airli node uses: QoS profiles, time, parameters, diagnostics, spinning.

Spinning: rclpy 7.1.6's ``EventsExecutor.spin()`` (and
``spin_until_future_complete`` without a timeout) never fires timers after the
first one, and does not return on shutdown. With a finite timeout both work,
so :func:`spin_executor` spins in slices of :data:`SPIN_SLICE_S`; use it (or
:func:`run_node` / :class:`BackgroundSpinner`) instead of ``executor.spin()``.
Avoid ``async def`` callbacks with the EventsExecutor.

Control timers: under ``use_sim_time`` the EventsExecutor's ROS-time timers now and
then miss a ``/clock`` sample (the node's clock reads the tick's time, the timer does
not fire, and a re-sent sample does not wake it). With ``clock_mode:=lockstep`` (one
``/clock`` sample per period) :func:`create_control_timer` keeps the schedule itself,
on the clock's jump callback (each sample, once it has set the time), and runs the
node's periodic work from a steady-time relay.

QoS: streams from sensors are published reliable and subscribed best effort,
which matches any publisher (real drivers included) and keeps the newest
samples; commands and internal streams are reliable both ways; the game status
is latched (transient local) so late joiners get the last one.
"""

from __future__ import annotations

import argparse

import collections
import dataclasses
import math
import signal
import sys
import threading
import time
import traceback
import typing
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import rclpy
from builtin_interfaces.msg import Duration, Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType, JumpHandle, JumpThreshold
from rclpy.duration import Duration as RclDuration
from rclpy.context import Context
from rclpy.executors import Executor, ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from airli_ros.core.errors import AirliError, ConfigError
from airli_ros.core.params import from_mapping

__all__ = [
    "add_node_arguments",
    "quiet_interrupted_futures",
    "stop_on_signals",
    "signal_stopped_rclpy",
    "spin_nodes",
    "QOS_SENSOR",
    "QOS_SENSOR_SUB",
    "QOS_COMMAND",
    "QOS_STATE",
    "QOS_LATCHED",
    "QOS_CLOCK",
    "QOS_DIAGNOSTICS",
    "DIAGNOSTICS_TOPIC",
    "SPIN_SLICE_S",
    "split_seconds",
    "to_stamp",
    "from_stamp",
    "stamp_to_ns",
    "ns_to_stamp",
    "to_duration",
    "from_duration",
    "now_s",
    "steady_clock",
    "PendingTick",
    "Diagnostics",
    "CallbackMeter",
    "COMPUTE_METER_PARAM",
    "COMPUTE_METER_BIN_PARAM",
    "parse_meter_bins",
    "RateLimitedLog",
    "declare_params",
    "spin_executor",
    "BackgroundSpinner",
    "run_node",
    "params_with",
    "node_main",
]

T = TypeVar("T")

_NS_PER_S = 1_000_000_000
EPS_T = 1e-9  # [s] float slack of ROS-time comparisons (stamps are whole nanoseconds)

QOS_SENSOR = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
)
"""Publishing joint states and mocap (reliable: best-effort and reliable readers both match)."""

QOS_SENSOR_SUB = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10,
    reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE,
)
"""Subscribing to joint states and mocap (matches any publisher; newest samples kept)."""

QOS_COMMAND = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
)
"""Joint commands, both sides (lockstep counts every command, so none may be lost)."""

QOS_STATE = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
)
"""Internal airli_msgs streams (puck state, mode, plans, references)."""

QOS_LATCHED = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
"""Game status: the last message reaches subscribers that join late (use on both sides)."""

QOS_CLOCK = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
)
"""Publishing /clock (rclpy's time source subscribes best effort, depth 1)."""

QOS_DIAGNOSTICS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
)

DIAGNOSTICS_TOPIC = "/diagnostics"

SPIN_SLICE_S = 1.0
"""[s] Longest single EventsExecutor wait; see the module note on spinning."""


# ---------------------------------------------------------------------------- time
def split_seconds(t_s: float) -> tuple[int, int]:
    """Seconds (float) -> (sec, nanosec), rounded to the nearest nanosecond.

    The fractional part is split off before scaling, so the result is as exact as
    the float itself (sub-nanosecond below ~1e6 s; ~0.2 us for wall-clock epochs).
    """
    sec = math.floor(t_s)
    nsec = round((t_s - sec) * _NS_PER_S)
    if nsec >= _NS_PER_S:
        sec, nsec = sec + 1, nsec - _NS_PER_S
    return int(sec), int(nsec)


def to_stamp(t_s: float) -> Time:
    """Seconds (float) -> builtin_interfaces/Time, nearest nanosecond (see :func:`split_seconds`)."""
    sec, nsec = split_seconds(t_s)
    return Time(sec=sec, nanosec=nsec)


def from_stamp(stamp: Time) -> float:
    """builtin_interfaces/Time -> seconds (float); exact inverse of :func:`to_stamp` below 1e6 s."""
    return stamp.sec + stamp.nanosec / _NS_PER_S


def stamp_to_ns(stamp: Time) -> int:
    """builtin_interfaces/Time -> integer nanoseconds (exact)."""
    return stamp.sec * _NS_PER_S + stamp.nanosec


def ns_to_stamp(ns: int) -> Time:
    """Integer nanoseconds -> builtin_interfaces/Time (exact)."""
    sec, nsec = divmod(int(ns), _NS_PER_S)
    return Time(sec=sec, nanosec=nsec)


def to_duration(dt_s: float) -> Duration:
    """Seconds (float) -> builtin_interfaces/Duration, nearest nanosecond."""
    st = to_stamp(dt_s)
    return Duration(sec=st.sec, nanosec=st.nanosec)


def from_duration(d: Duration) -> float:
    """builtin_interfaces/Duration -> seconds (float)."""
    return d.sec + d.nanosec / _NS_PER_S


def now_s(node: Node) -> float:
    """The node's current time in seconds (sim time when ``use_sim_time`` is set)."""
    sec, nsec = node.get_clock().now().seconds_nanoseconds()
    return sec + nsec / _NS_PER_S


def steady_clock() -> Clock:
    """A monotonic wall clock for timers that must run whatever ``use_sim_time`` says."""
    return Clock(clock_type=ClockType.STEADY_TIME)


class PendingTick:
    """A control tick held back until the input computed for it comes (the joint QP waits
    for its period's mallet reference, the mallet MPC for its period's contact plan).

    The node :meth:`hold` s the tick's ROS time; the input's arrival, a later input stamp
    past ``sync_s`` (:meth:`stamp_passed`), ``wall_s`` of wall time (:meth:`overdue`, from
    a steady-time timer) or the next tick :meth:`take` s it back, and the node runs it then.
    """

    def __init__(self) -> None:
        self.t: float | None = None  # [s] ROS time of the held tick
        self._wall = 0.0

    def hold(self, t: float) -> None:
        self.t, self._wall = t, time.monotonic()

    def clear(self) -> None:
        self.t = None

    def stamp_passed(self, stamp: float, sync_s: float) -> bool:
        """Whether an input stamped ``stamp`` [s] is ``sync_s`` past the held tick."""
        return self.t is not None and stamp >= self.t + sync_s - EPS_T

    def overdue(self, wall_s: float) -> bool:
        """Whether the held tick has waited ``wall_s`` of wall time."""
        return self.t is not None and time.monotonic() - self._wall >= wall_s

    def take(self) -> tuple[float, float] | None:
        """(ROS time of the held tick, wall seconds it waited), and no tick is held; None if none was."""
        t = self.t
        if t is None:
            return None
        self.t = None
        return t, time.monotonic() - self._wall


RELAY_DELAY_S = 5e-5
"""[s] steady time from a :class:`SimTimeTimer` becoming due to its callback."""


class SimTimeTimer:
    """A periodic callback on a node's ROS clock while that clock runs on ``/clock``.

    The clock calls :meth:`_on_jump` right after each ``/clock`` sample has set its
    time (inside the time source's subscription callback); when the time has reached
    the next call time the timer becomes pending and starts a one-shot steady-time
    relay timer (:data:`RELAY_DELAY_S`), whose callback runs ``callback``. So the tick
    runs after the ``/clock`` callback, as an rclpy timer's would, and messages sent
    just before the ``/clock`` are in (the EventsExecutor serves no guard conditions,
    and its steady-time timers do not miss). With :attr:`deferred` set nothing is
    started: an executor that runs pending timers itself (:meth:`take_pending`; the
    replay's :class:`airli_ros.jobs.replay.LockstepExecutor`, after a node's
    subscriptions) does. The schedule: calls due on the grid of periods from creation,
    each at the first sample at or after its due time, at most one per period (missed
    ones skipped), and after a jump back past the last call one period from the new
    time. Quacks like an rclpy Timer where :class:`CallbackMeter` looks (``callback``,
    ``timer_period_ns``; the relay is not timed).
    """

    def __init__(self, node: Node, period_s: float, callback: Callable[[], Any]) -> None:
        if not period_s > 0.0:
            raise AirliError(f"a timer period must be > 0 s, got {period_s}")
        self.callback = callback
        self.timer_period_ns = int(round(period_s * _NS_PER_S))
        self._clock = node.get_clock()
        self._last_ns = self._clock.now().nanoseconds
        self._next_ns = self._last_ns + self.timer_period_ns
        self._pending = False
        self._cancelled = False
        self.deferred = False
        self._lock = threading.Lock()
        self.relay = node.create_timer(RELAY_DELAY_S, self._on_relay, clock=steady_clock(),
                                       autostart=False)
        # JumpHandle itself, not Clock.create_jump_callback: its wrapper builds a TimeJump
        # and a Duration per sample (18 us against 3 us a /clock sample, at 1 kHz)
        self._handle = JumpHandle(
            clock=self._clock, pre_callback=None, post_callback=self._on_jump,
            threshold=JumpThreshold(min_forward=RclDuration(nanoseconds=1),
                                    min_backward=RclDuration(nanoseconds=-1),
                                    on_clock_change=False))
        node.__dict__.setdefault("_airli_sim_timers", []).append(self)

    @property
    def next_call_ns(self) -> int:
        """[ns] ROS time at which the timer becomes pending next."""
        return self._next_ns

    def cancel(self) -> None:
        """Stop firing (the jump callback is unregistered, a pending call dropped)."""
        with self._lock:
            if self._cancelled:
                return
            self._cancelled = True
            self._pending = False
        self._handle.unregister()
        self.relay.cancel()

    def take_pending(self) -> bool:
        """Whether a call is pending, clearing it (the caller then runs ``callback``)."""
        with self._lock:
            pending, self._pending = self._pending, False
        return pending

    def _on_jump(self, jump: Mapping[str, Any]) -> None:
        clock = self._clock.handle
        with clock:
            now = clock.get_now().nanoseconds
        period = self.timer_period_ns
        with self._lock:
            if self._cancelled:
                return
            if now < self._last_ns:  # back past the last call: one period from here
                self._last_ns, self._next_ns = now, now + period
                return
            if now < self._next_ns:
                return
            self._last_ns = now
            self._next_ns += ((now - self._next_ns) // period + 1) * period  # first after now
            self._pending = True
            if self.deferred:
                return
        self.relay.reset()

    def _on_relay(self) -> None:
        self.relay.cancel()
        if self.take_pending():
            self.callback()


CLOCK_MODE_PARAM = "clock_mode"
CLOCK_MODES = ("realtime", "lockstep", "fast")


def create_control_timer(node: Node, period_s: float,
                         callback: Callable[[], Any]) -> SimTimeTimer | Any:
    """The node's periodic tick on its clock.

    The ROS parameter ``clock_mode`` (declared here; the sim bridge's mode, which
    ``airli up`` passes on) says how ``/clock`` advances: with ``lockstep`` (one sample
    per period, the next only after the graph's command) a :class:`SimTimeTimer` ticks
    on the samples; otherwise an rclpy timer on the node's clock, which at a 250 Hz-1 kHz
    clock keeps the nodes' ticks spread over the period (on this 2-core machine the
    realtime graph's tick compute p50 was 7.5 ms that way against 11.4 ms with every
    node ticking on the same sample).

    Raises:
        ConfigError: an unknown ``clock_mode``, or ``lockstep`` without ``use_sim_time``.
    """
    if not node.has_parameter(CLOCK_MODE_PARAM):
        node.declare_parameter(CLOCK_MODE_PARAM, "realtime", ParameterDescriptor(
            description="how /clock advances under use_sim_time (the sim bridge's clock mode: "
                        "realtime | lockstep | fast); lockstep: tick on each /clock sample"))
    mode = str(node.get_parameter(CLOCK_MODE_PARAM).value)
    if mode not in CLOCK_MODES:
        raise ConfigError(f"{CLOCK_MODE_PARAM}:={mode!r} is not one of {', '.join(CLOCK_MODES)}")
    if mode != "lockstep":
        return node.create_timer(period_s, callback)
    if not node.get_clock().ros_time_is_active:
        raise ConfigError(f"{CLOCK_MODE_PARAM}:=lockstep needs use_sim_time:=true (the ticks "
                          "follow the /clock samples)")
    return SimTimeTimer(node, period_s, callback)


def sim_time_timers(node: Node) -> list[SimTimeTimer]:
    """The node's :class:`SimTimeTimer` objects (for :class:`CallbackMeter`)."""
    return list(node.__dict__.get("_airli_sim_timers", ()))


# ---------------------------------------------------------------------- diagnostics
class Diagnostics:
    """Counters and values of one node, published as diagnostic_msgs/DiagnosticArray.

    Counters only grow (``increment``); values are overwritten (``set``). The
    array is published every ``period_s`` of steady time (so also while sim time
    is paused) and on :meth:`publish`.
    """

    def __init__(
        self,
        node: Node,
        name: str,
        period_s: float = 1.0,
        *,
        hardware_id: str = "",
        stamp_fn: Callable[[], Time] | None = None,
        before_publish: Callable[[Diagnostics], None] | None = None,
    ) -> None:
        """Create the publisher and its timer.

        Args:
            node: owning node.
            name: DiagnosticStatus name (conventionally ``node_name: what``).
            period_s: [s] steady-time publishing period; 0 disables the timer.
            hardware_id: DiagnosticStatus hardware id.
            stamp_fn: header stamp source; default the node's clock.
            before_publish: called with this object before each timed publish
                (to refresh values); its exceptions are logged, not raised.
        """
        self._node = node
        self._name = name
        self._hardware_id = hardware_id
        self._stamp_fn = stamp_fn or (lambda: node.get_clock().now().to_msg())
        self._before_publish = before_publish
        self._counters: dict[str, int] = {}
        self._values: dict[str, str] = {}
        self._level = DiagnosticStatus.OK
        self._message = "ok"
        self._lock = threading.Lock()
        self._pub = node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, QOS_DIAGNOSTICS)
        self._timer = (
            node.create_timer(period_s, self._on_timer, clock=steady_clock()) if period_s > 0 else None
        )
        self._meter = CallbackMeter.from_parameters(node, exclude=[self._timer])

    @property
    def meter(self) -> CallbackMeter | None:
        """The callback meter (ROS parameter ``compute_meter:=true``), else None."""
        return self._meter

    def _on_timer(self) -> None:
        if self._meter is not None:
            self._meter.install()  # the node is built and spinning: every callback exists
        if self._before_publish is not None:
            try:
                self._before_publish(self)
            except Exception as exc:  # noqa: BLE001 -- diagnostics must not stop a node
                self._node.get_logger().error(f"diagnostics update failed: {exc!r}")
        self.publish()

    def increment(self, key: str, n: int = 1) -> None:
        """Add ``n`` to counter ``key`` (created at 0)."""
        with self._lock:
            self._counters[key] = self._counters.get(key, 0) + n

    def set(self, key: str, value: float | int | str | bool) -> None:
        """Set value ``key`` (floats shown with 6 significant digits)."""
        text = f"{value:.6g}" if isinstance(value, float) else str(value)
        with self._lock:
            self._values[key] = text

    def set_level(self, level: int, message: str) -> None:
        """Set the status level (DiagnosticStatus.OK/WARN/ERROR/STALE) and its message."""
        with self._lock:
            self._level = level
            self._message = message

    def count(self, key: str) -> int:
        """Current value of counter ``key`` (0 if never incremented)."""
        with self._lock:
            return self._counters.get(key, 0)

    def counters(self) -> dict[str, int]:
        """A copy of all counters."""
        with self._lock:
            return dict(self._counters)

    def build(self) -> DiagnosticArray:
        """The DiagnosticArray as it would be published now."""
        with self._lock:
            values = [KeyValue(key=k, value=str(v)) for k, v in sorted(self._counters.items())]
            values += [KeyValue(key=k, value=v) for k, v in sorted(self._values.items())]
            if self._meter is not None:
                values += [KeyValue(key=k, value=v) for k, v in self._meter.key_values()]
            status = DiagnosticStatus(
                level=self._level, name=self._name, message=self._message,
                hardware_id=self._hardware_id, values=values,
            )
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self._stamp_fn()
        return msg

    def publish(self) -> None:
        """Publish the array now."""
        self._pub.publish(self.build())


COMPUTE_METER_PARAM = "compute_meter"
"""ROS parameter (bool, default false): time every callback of the node (see CallbackMeter)."""

COMPUTE_METER_BIN_PARAM = "compute_meter_bin_s"
"""ROS parameter [s]: the meter's period bins (the agent period, 20 ms, by default)."""

_METER_DEFAULT_BIN_S = 0.02   # [s] one agent step of the challenge (50 Hz)
_METER_WINDOW = 3000          # [-] durations per callback kept for the percentiles


class CallbackMeter:
    """Wall time of every subscription and timer callback of one node.

    Enabled per node by the ROS parameter ``compute_meter:=true`` (off by default: it
    costs a few microseconds per callback). Once installed (by the node's
    :class:`Diagnostics`, at its first timed publish, when every callback exists) each
    callback is wrapped; its duration goes (1) into a window per callback for the
    percentiles and (2) into the bin of ``compute_meter_bin_s`` of ``time.monotonic()``
    in which the callback began (the clock is system-wide, so bins of several
    processes line up). ``/diagnostics`` then carries, per callback kind
    (``sub:TOPIC`` or ``timer:PERIODms``): ``calls``, ``p50_ms``, ``p99_ms``,
    ``max_ms`` over the window, and ``bins_us``: ``BIN:US`` pairs (bin index, summed
    microseconds of the calls begun in it) of the bins closed since the last publish.
    The node's :class:`SimTimeTimer` callbacks are timer kinds too (their relay timers
    are not timed).
    The bins summed over kinds and nodes give the compute of the graph per agent
    period (``bench/pipeline.py``). Callbacks are timed on the executor thread; work a
    node hands to its own threads is not seen.
    """

    def __init__(self, node: Node, bin_s: float = _METER_DEFAULT_BIN_S, *,
                 exclude: Sequence[Any] = (), window: int = _METER_WINDOW) -> None:
        """Prepare the meter (nothing is wrapped before :meth:`install`).

        Args:
            node: the node whose callbacks are timed.
            bin_s: [s] bin width (> 0).
            exclude: timers / subscriptions not to time (the diagnostics timer).
            window: durations kept per callback for the percentiles.

        Raises:
            AirliError: ``bin_s`` <= 0.
        """
        if not bin_s > 0.0:
            raise AirliError(f"{COMPUTE_METER_BIN_PARAM} must be > 0 s, got {bin_s}")
        self._node = node
        self._bin_s = float(bin_s)
        self._exclude = {id(e) for e in exclude if e is not None}
        self._window = int(window)
        self._lock = threading.Lock()
        self._installed = False
        self._durations: dict[str, collections.deque[float]] = {}
        self._calls: dict[str, int] = {}
        self._open: dict[str, tuple[int, float]] = {}     # kind -> (bin, summed s)
        self._closed: dict[str, list[tuple[int, float]]] = {}

    @classmethod
    def from_parameters(cls, node: Node, exclude: Sequence[Any] = ()) -> CallbackMeter | None:
        """A meter when the node's ``compute_meter`` parameter is true, else None."""
        if not node.has_parameter(COMPUTE_METER_PARAM):
            node.declare_parameter(COMPUTE_METER_PARAM, False, ParameterDescriptor(
                description="time every callback; figures in /diagnostics under compute/"))
        if not bool(node.get_parameter(COMPUTE_METER_PARAM).value):
            return None
        if not node.has_parameter(COMPUTE_METER_BIN_PARAM):
            node.declare_parameter(COMPUTE_METER_BIN_PARAM, _METER_DEFAULT_BIN_S,
                                   ParameterDescriptor(description="[s] compute meter bins"))
        return cls(node, float(node.get_parameter(COMPUTE_METER_BIN_PARAM).value),
                   exclude=exclude)

    @property
    def bin_s(self) -> float:
        """[s] bin width."""
        return self._bin_s

    def install(self) -> None:
        """Wrap every subscription and timer callback of the node (once)."""
        if self._installed:
            return
        self._installed = True
        taken: set[str] = set()

        def unique(kind: str) -> str:
            name, i = kind, 1
            while name in taken:
                i += 1
                name = f"{kind}#{i}"
            taken.add(name)
            return name

        for sub in list(self._node.subscriptions):
            if id(sub) not in self._exclude:
                sub.callback = self._timed(unique(f"sub:{sub.topic_name}"), sub.callback)
        sim_timers = sim_time_timers(self._node)
        relays = {id(t.relay) for t in sim_timers}
        for timer in [*self._node.timers, *sim_timers]:
            if id(timer) not in self._exclude and id(timer) not in relays:
                period_ms = timer.timer_period_ns / 1e6
                timer.callback = self._timed(unique(f"timer:{period_ms:g}ms"), timer.callback)

    def _timed(self, kind: str, inner: Callable[..., Any]) -> Callable[..., Any]:
        self._durations[kind] = collections.deque(maxlen=self._window)
        self._calls[kind] = 0
        self._closed[kind] = []

        def timed(*args: Any) -> Any:
            t0 = time.monotonic()
            try:
                return inner(*args)
            finally:
                self.record(kind, t0, time.monotonic() - t0)

        return timed

    def record(self, kind: str, start_s: float, duration_s: float) -> None:
        """Account one call of ``kind`` that began at ``start_s`` (monotonic) and took ``duration_s``."""
        b = math.floor(start_s / self._bin_s)
        with self._lock:
            if kind not in self._durations:
                self._durations[kind] = collections.deque(maxlen=self._window)
                self._calls[kind] = 0
                self._closed[kind] = []
            self._durations[kind].append(duration_s)
            self._calls[kind] += 1
            open_bin = self._open.get(kind)
            if open_bin is None or open_bin[0] != b:
                if open_bin is not None:
                    self._closed[kind].append(open_bin)
                self._open[kind] = (b, duration_s)
            else:
                self._open[kind] = (b, open_bin[1] + duration_s)

    def key_values(self) -> list[tuple[str, str]]:
        """The ``compute/...`` diagnostics entries; hands out (and forgets) the closed bins."""
        now_bin = math.floor(time.monotonic() / self._bin_s)
        out: list[tuple[str, str]] = [("compute/bin_s", f"{self._bin_s:.6g}")]
        with self._lock:
            for kind in sorted(self._durations):
                open_bin = self._open.get(kind)
                if open_bin is not None and open_bin[0] < now_bin:
                    self._closed[kind].append(open_bin)
                    del self._open[kind]
                arr = np.asarray(self._durations[kind], dtype=float) * 1e3
                out.append((f"compute/{kind}/calls", str(self._calls[kind])))
                if arr.size:
                    p50, p99 = np.percentile(arr, [50, 99])
                    out += [(f"compute/{kind}/p50_ms", f"{p50:.4g}"),
                            (f"compute/{kind}/p99_ms", f"{p99:.4g}"),
                            (f"compute/{kind}/max_ms", f"{arr.max():.4g}")]
                bins = self._closed[kind]
                out.append((f"compute/{kind}/bins_us",
                            " ".join(f"{b}:{round(s * 1e6)}" for b, s in bins)))
                self._closed[kind] = []
        return out


def parse_meter_bins(text: str) -> list[tuple[int, float]]:
    """``"BIN:US BIN:US"`` (a ``compute/.../bins_us`` value) -> [(bin, seconds)]; bad pairs skipped."""
    out = []
    for pair in text.split():
        b, sep, us = pair.partition(":")
        try:
            out.append((int(b), int(us) * 1e-6))
        except ValueError:
            continue
    return out


class RateLimitedLog:
    """Warn once per ``period_s`` per key, counting what was suppressed in between.

    rclpy's ``throttle_duration_sec`` throttles per call site; this throttles per
    key, so one call site can report several reasons (e.g. one per rejection
    reason) without hiding the rarer ones.
    """

    def __init__(self, node: Node, period_s: float) -> None:
        self._logger = node.get_logger()
        self._period_s = period_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warn(self, key: str, message: str | Callable[[], str]) -> bool:
        """Log ``message`` unless ``key`` was logged less than ``period_s`` ago.

        ``message`` may be a callable, called only when the line is written (a flood
        of bad input then costs no formatting).

        Returns:
            True when the line was written.
        """
        now = time.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < self._period_s:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return False
        n = self._suppressed.pop(key, 0)
        self._last[key] = now
        text = message() if callable(message) else message
        self._logger.warning(text + (f" ({n} more since the last such line)" if n else ""))
        return True


def raised_at(exc: BaseException, frames: int = 3) -> str:
    """Where ``exc`` was raised: its innermost ``frames`` frames, "file:line in function",
    innermost last (a log line's worth of traceback)."""
    tb = traceback.extract_tb(exc.__traceback__)[-frames:]
    return " <- ".join(f"{Path(f.filename).name}:{f.lineno} in {f.name}" for f in reversed(tb))


def report_internal_error(diag: Diagnostics, log: RateLimitedLog, where: str,
                          exc: BaseException) -> None:
    """Count (``internal_errors/<where>``) and log, rate-limited and with where it was
    raised, an unexpected exception a node catches to carry on."""
    diag.increment(f"internal_errors/{where}")
    log.warn(f"internal/{where}",
             lambda: f"{where}: unexpected {exc!r} at {raised_at(exc)}; carrying on")


# ----------------------------------------------------------------------- parameters
def _flatten(config: Any, prefix: str) -> Iterator[tuple[str, Any, Any, Mapping[str, Any]]]:
    hints = typing.get_type_hints(type(config))
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            yield from _flatten(value, name + ".")
        else:
            yield name, value, hints[f.name], f.metadata


def _describe(meta: Mapping[str, Any]) -> str:
    parts = [meta.get("doc") or ""]
    if meta.get("unit"):
        parts.append(f"[{meta['unit']}]")
    if meta.get("choices"):
        parts.append("one of " + ", ".join(meta["choices"]))
    if meta.get("lo") is not None or meta.get("hi") is not None:
        parts.append(f"range [{meta.get('lo')}, {meta.get('hi')}]")
    return " ".join(p for p in parts if p)


_EMPTY_ARRAY_TYPES = {
    float: Parameter.Type.DOUBLE_ARRAY,
    int: Parameter.Type.INTEGER_ARRAY,
    str: Parameter.Type.STRING_ARRAY,
    bool: Parameter.Type.BOOL_ARRAY,
}


def _to_ros(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def _from_ros(got: Any, default: Any) -> Any:
    if got is None:
        return default
    if isinstance(got, (str, bytes)):
        return got
    if isinstance(got, Sequence) or hasattr(got, "tolist"):
        return tuple(got)
    return got


def _unflatten(flat: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, value in flat.items():
        head, *rest = name.split(".")
        node = out
        for part in [head, *rest][:-1]:
            node = node.setdefault(part, {})
        node[([head, *rest])[-1]] = value
    return out


def declare_params(node: Node, config: T, prefix: str = "") -> T:
    """Declare one ROS parameter per field of a frozen params dataclass; return the effective config.

    Defaults come from ``config`` (normally loaded from params/*.yaml); values
    given on the command line (``--ros-args -p name:=value``) or in a ROS
    parameter file override them and are validated like the YAML (range,
    choices, length). Nested dataclasses become dotted names (``section.key``).
    Parameters are read once, at construction; later changes are not applied.

    Args:
        node: node that owns the parameters.
        config: frozen dataclass instance declared with ``airli_ros.core.params.param``.
        prefix: optional name prefix (``"bridge."``).

    Returns:
        A new instance of ``type(config)`` with the effective values.

    Raises:
        ConfigError: an override is out of range or of the wrong type.
    """
    effective: dict[str, Any] = {}
    for name, value, hint, meta in _flatten(config, prefix):
        if value is None:
            continue
        descriptor = ParameterDescriptor(description=_describe(meta), dynamic_typing=True)
        if isinstance(value, tuple) and not value:
            elem = (typing.get_args(hint) or (float,))[0]
            descriptor.dynamic_typing = False
            param = node.declare_parameter(name, _EMPTY_ARRAY_TYPES.get(elem, Parameter.Type.STRING_ARRAY),
                                           descriptor)
        else:
            param = node.declare_parameter(name, _to_ros(value), descriptor)
        effective[name[len(prefix):]] = _from_ros(param.value, value)
    return from_mapping(type(config), _unflatten(effective), where=f"{node.get_name()} parameters")


# ------------------------------------------------------------------------- spinning

def add_node_arguments(parser: argparse.ArgumentParser, params_file: str) -> None:
    """The options every node's command line has: ``--robot``, ``--topics``, ``--params``.

    Args:
        parser: the node's parser.
        params_file: default node parameter file (stem under params/).
    """
    parser.add_argument("--robot", help="robot (section of the topics file), default iiwa_1")
    parser.add_argument("--topics", metavar="FILE",
                        help="topics file: topics_sim (default) or topics_real, or a path")
    parser.add_argument("--params", default=params_file, metavar="FILE",
                        help=f"node parameter file (default params/{params_file}.yaml)")

def spin_executor(executor: Executor, stop: Future | None = None) -> None:
    """Spin until ``stop`` is done or the executor's context shuts down (Ctrl-C).

    Args:
        executor: an ``EventsExecutor`` (or any rclpy executor).
        stop: completing this future from any thread ends the spin.
    """
    stop = stop if stop is not None else Future()
    context = executor.context
    try:
        while context.ok() and not stop.done():
            executor.spin_until_future_complete(stop, timeout_sec=SPIN_SLICE_S)
    except ExternalShutdownException:
        pass
    except RuntimeError:
        # the EventsExecutor's binding raises RuntimeError when Ctrl-C shuts the context
        # down mid-wait; that is a clean stop. Any other RuntimeError is a real error.
        if context.ok():
            raise


class BackgroundSpinner:
    """Spin nodes with an EventsExecutor in a background thread (tests, composed runs).

    Use as a context manager; leaving it stops the spin and joins the thread.
    Create the nodes' entities before entering.
    """

    def __init__(self, nodes: Sequence[Node], context: Context | None = None) -> None:
        self.executor = EventsExecutor(context=context)
        for n in nodes:
            self.executor.add_node(n)
        self._stop = Future()
        self._thread = threading.Thread(target=spin_executor, args=(self.executor, self._stop),
                                        daemon=True, name="airli-spin")

    def __enter__(self) -> BackgroundSpinner:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self, timeout_s: float = 5.0) -> None:
        """End the spin and wait for the thread (at most ``timeout_s``)."""
        if not self._stop.done():
            self._stop.set_result(True)
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        if self._thread.is_alive():
            # a callback still runs: its node must not be destroyed under it (and a test
            # that reuses the node's objects would share them with that callback)
            raise RuntimeError(f"the spin thread did not stop within {timeout_s:g} s")
        for n in list(self.executor.get_nodes()):
            self.executor.remove_node(n)


def _is_interrupted_future(unraisable: Any) -> bool:
    """Whether an unraisable exception is rclpy's ``Future.__del__`` failing on a Future whose
    ``__init__`` a Ctrl-C interrupted (its ``_exception`` was never set)."""
    obj = getattr(unraisable, "object", None)
    return (isinstance(getattr(unraisable, "exc_value", None), AttributeError)
            and getattr(obj, "__qualname__", "") == "Future.__del__"
            and getattr(obj, "__module__", "") == Future.__module__)


def quiet_interrupted_futures() -> None:
    """Drop the "Exception ignored in Future.__del__" report of a Future cut short by Ctrl-C.

    rclpy's signal handler chains to Python's, so the KeyboardInterrupt of a Ctrl-C can land
    inside ``rclpy.task.Future.__init__`` (one is made per spin slice); the half-built
    Future then fails in ``__del__`` and Python prints a traceback on an otherwise clean
    stop. Every other unraisable exception still goes to the previous hook. Idempotent.
    """
    previous = sys.unraisablehook
    if getattr(previous, "_airli_quiet_futures", False):
        return

    def hook(unraisable: Any) -> None:
        if not _is_interrupted_future(unraisable):
            previous(unraisable)

    hook._airli_quiet_futures = True  # type: ignore[attr-defined]
    sys.unraisablehook = hook


def stop_on_signals(stop: Future) -> Callable[[], None]:
    """Make SIGINT / SIGTERM complete ``stop``; return a function that restores the old handlers.

    The handler runs in the main thread between two bytecodes, often inside a node's
    callback: it only hands ``stop.set_result`` to a thread (the Future's lock is not
    reentrant), so the callback runs to its end and the spin stops after it, before the
    context is shut down. A second signal raises KeyboardInterrupt (a hung callback).
    """
    seen = [0]

    def handler(signum: int, frame: object) -> None:
        seen[0] += 1
        if seen[0] > 1:
            raise KeyboardInterrupt
        threading.Thread(target=lambda: stop.done() or stop.set_result(signum),
                         name="airli-stop", daemon=True).start()

    old = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}

    def restore() -> None:
        for sig, h in old.items():
            signal.signal(sig, h)

    return restore


@contextmanager
def signal_stopped_rclpy(args: Sequence[str] | None) -> Iterator[tuple[Future, list[Node]]]:
    """``rclpy.init`` without rclpy's signal handler, for a process that spins nodes.

    SIGINT / SIGTERM complete the yielded future (:func:`stop_on_signals`), so the spin
    stops after the callback that is running; on leaving, the nodes put in the yielded
    list are destroyed, then the context is shut down (no callback publishes into a
    context that is gone) and the old signal handlers come back. A second Ctrl-C
    (KeyboardInterrupt) or an external shutdown ends the block quietly.

    Args:
        args: command line for ``rclpy.init`` (``--ros-args ...``); None: ``sys.argv``.
    """
    quiet_interrupted_futures()
    stop = Future()
    restore = stop_on_signals(stop)
    nodes: list[Node] = []
    try:
        rclpy.init(args=list(args) if args is not None else None,
                   signal_handler_options=SignalHandlerOptions.NO)
        yield stop, nodes
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown()
        restore()


def spin_nodes(nodes: Sequence[Node], stop: Future) -> None:
    """Spin ``nodes`` on one EventsExecutor until ``stop`` is done (see :func:`spin_executor`)."""
    if stop.done():  # stopped while the nodes were being built
        return
    executor = EventsExecutor()
    for n in nodes:
        executor.add_node(n)
    spin_executor(executor, stop)


def run_node(
    node_factory: Callable[[], Node | Sequence[Node]], args: Sequence[str] | None = None
) -> int:
    """Init rclpy, build the node(s), spin them with an EventsExecutor, stop on Ctrl-C
    (:func:`signal_stopped_rclpy`).

    Args:
        node_factory: builds the node (or several nodes, to compose them in one
            process) after ``rclpy.init``; may raise :class:`AirliError` for bad
            configuration, which is printed without a traceback.
        args: command line for ``rclpy.init`` (``--ros-args ...``); default ``sys.argv``.

    Returns:
        Process exit status: 0 on a clean stop (Ctrl-C, SIGTERM, shutdown), 2 when
        the configuration was rejected.
    """
    with signal_stopped_rclpy(args) as (stop, nodes):
        try:
            built = node_factory()
        except AirliError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        nodes += [built] if isinstance(built, Node) else list(built)
        spin_nodes(nodes, stop)
    return 0


def params_with(base: T, changes: Mapping[str, Any], where: str = "command line") -> T:
    """``base`` (a frozen params dataclass) with the non-None ``changes``, validated like YAML.

    Raises:
        ConfigError: a change is of the wrong type or out of range.
    """
    data = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)}  # type: ignore[arg-type]
    data |= {k: v for k, v in changes.items() if v is not None}
    return from_mapping(type(base), data, where=where)


def node_main(
    prog: str,
    args: Sequence[str] | None,
    parser: Any,
    make_params: Callable[[Any], T],
    make_node: Callable[[T], Node],
) -> int:
    """The shared console entry point of a node.

    Parses the node's own options (ROS arguments after ``--ros-args`` are left to
    rclpy), builds its params with ``make_params(namespace)`` and runs
    ``make_node(params)`` with :func:`run_node`. A bad option value is printed as
    ``error: ...`` with exit status 2 before anything starts.
    """
    from rclpy.utilities import remove_ros_args

    argv = list(sys.argv[1:] if args is None else args)
    ns = parser.parse_args(remove_ros_args([prog, *argv])[1:])
    try:
        params = make_params(ns)
    except AirliError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return run_node(lambda: make_node(params), [prog, *argv])
