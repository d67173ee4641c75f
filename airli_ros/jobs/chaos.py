"""``airli chaos``: inject faults into the playing node graph and measure how it copes.

The sim profile of params/graph.yaml (realtime bridge + our five nodes, each its own
process, started with :mod:`airli_ros.jobs.up`'s launcher classes) plays a match. The
bridge publishes our joint states and the mocap TF under ``harness.raw_prefix``
(a topics file written for it); the fault injector
(:class:`airli_ros.nodes.fault_injector.FaultInjectorNode`, in this process) relays them
to the names our nodes read and records the graph's outputs. One scenario at a time,
for a number of seeded trials each (bridge reset with the trial's seed, play
``settle_s`` plus a seeded jitter, fault, ``recover_s`` of recovery):

* ``kill/NODE``: SIGKILL to the node's process group, restart after ``kill_hold_s``;
* ``freeze/NODE``: SIGSTOP for ``freeze_s``, then SIGCONT;
* ``mocap/KIND``: dropout, occlusion, noise, outlier, duplicate, reorder, latency;
* ``joints/stale``, ``joints/half_rate``;
* ``clock/jump``: one ``/clock`` sample ``clock_jump_s`` back (a looping bag); the bridge's
  next sample goes forward again;
* ``cpu/load``: ``cpu_load_procs`` busy processes during play;
* ``fuzz/TOPIC``: hypothesis-drawn bad messages on every input topic of our nodes.

Measures (:mod:`airli_ros.jobs.fault_metrics`), one row per scenario: trials,
constraint violations (the referee's rules on every relayed joint state), crashes
(node processes that exited without being killed), time to brake and to rest after
the last fresh reference (where the reference stream stops: kill/freeze of the MPC),
time to resume play (after the restarted node is up, or the fault's end), estimator
re-acquisition after an occlusion, the largest lag of commands and references, goals
conceded from the fault to the trial's end, and for fuzzing the growth of the readers'
bad-input counters in ``/diagnostics``. The table ends with ``targets: K/N met``.

Exit status: 0 when it ran (whatever the figures), 2 when it could not (bad options,
the graph did not come up).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import yaml

from airli_ros.core.errors import AirliError, ConfigError
from airli_ros.core.joint_qp import JointQpConfig
from airli_ros.core.params import load_section, load_yaml, param
from airli_ros.core.topics import TopicsConfig, load_topics
from airli_ros.jobs import fault_metrics as fm
from airli_ros.jobs import up

__all__ = [
    "HarnessConfig",
    "MeasureConfig",
    "Scenario",
    "SCENARIOS",
    "ScenarioRow",
    "TrialResult",
    "ChaosGraph",
    "run_trial",
    "aggregate",
    "format_table",
    "run_harness",
    "add_arguments",
    "run",
]

OUR_NODES = ("puck_estimator", "mode_selector", "contact_planner", "mallet_mpc", "joint_qp")
READERS = {
    "tf_topic": ("puck_estimator",),
    "joint_states": ("puck_estimator", "contact_planner", "mallet_mpc", "joint_qp"),
    "puck_state": ("mode_selector", "contact_planner"),
    "mode": ("contact_planner",),
    "contact_plan": ("mallet_mpc",),
    "mallet_reference": ("joint_qp",),
}
"""Fuzzed topic (TopicsConfig field) -> the nodes that read it."""

_REJECT_WORDS = ("bad", "reject", "invalid", "gated", "internal_errors", "ignored", "dropped")
_BUSY_LOOP = "while True:\n    pass\n"


# -------------------------------------------------------------------------- config
@dataclass(frozen=True)
class HarnessConfig:
    """How the harness runs (params/chaos.yaml, section ``harness``)."""

    raw_prefix: str = param("/chaos/raw", doc="bridge-side prefix of the relayed streams")
    task: str = param("match", choices=("hit", "defend", "prepare", "match"))
    trials: int = param(3, lo=1, hi=1000)
    quick_trials: int = param(1, lo=1, hi=1000)
    settle_s: float = param(2.0, unit="s", lo=0.0, hi=60.0)
    quick_settle_s: float = param(1.2, unit="s", lo=0.0, hi=60.0)
    jitter_s: float = param(0.5, unit="s", lo=0.0, hi=60.0)
    recover_s: float = param(2.0, unit="s", lo=0.1, hi=60.0)
    quick_recover_s: float = param(1.2, unit="s", lo=0.1, hi=60.0)
    kill_hold_s: float = param(0.6, unit="s", lo=0.0, hi=60.0)
    freeze_s: float = param(0.3, unit="s", lo=0.001, hi=60.0)
    mocap_window_s: float = param(1.5, unit="s", lo=0.01, hi=60.0)
    occlusion_s: float = param(0.2, unit="s", lo=0.001, hi=60.0)
    mocap_dropout: float = param(0.3, lo=0.0, hi=1.0)
    mocap_noise_factor: float = param(5.0, lo=1.0, hi=1000.0)
    mocap_outlier_m: float = param(0.10, unit="m", lo=0.0, hi=10.0)
    mocap_outlier_rate: float = param(0.1, lo=0.0, hi=1.0)
    latency_spike_s: float = param(0.05, unit="s", lo=0.0, hi=10.0)
    latency_window_s: float = param(0.5, unit="s", lo=0.01, hi=60.0)
    joints_stale_s: float = param(0.1, unit="s", lo=0.001, hi=60.0)
    joints_half_window_s: float = param(1.5, unit="s", lo=0.01, hi=60.0)
    clock_jump_s: float = param(2.0, unit="s", lo=0.001, hi=1e6)
    cpu_load_s: float = param(3.0, unit="s", lo=0.1, hi=600.0)
    cpu_load_procs: int = param(2, lo=1, hi=64)
    fuzz_s: float = param(2.0, unit="s", lo=0.1, hi=600.0)
    fuzz_rate_hz: float = param(100.0, unit="Hz", lo=1.0, hi=10000.0)
    diagnostics_wait_s: float = param(1.5, unit="s", lo=0.0, hi=60.0)
    ready_timeout_s: float = param(90.0, unit="s", lo=1.0, hi=3600.0)
    call_timeout_s: float = param(5.0, unit="s", lo=0.1, hi=600.0)


@dataclass(frozen=True)
class MeasureConfig:
    """Thresholds and targets of the measures (params/chaos.yaml, section ``measures``)."""

    rest_speed_rad_s: float = param(0.05, unit="rad/s", lo=0.0, hi=10.0)
    fresh_window_s: float = param(0.1, unit="s", lo=0.001, hi=10.0)
    brake_within_s: float = param(0.1, unit="s", lo=0.0, hi=10.0)
    rest_within_s: float = param(0.4, unit="s", lo=0.0, hi=10.0)
    resume_within_s: float = param(1.0, unit="s", lo=0.0, hi=60.0)
    reacquire_within_s: float = param(0.05, unit="s", lo=0.0, hi=10.0)
    lag_within_s: float = param(0.1, unit="s", lo=0.0, hi=10.0)
    inflight_s: float = param(0.02, unit="s", lo=0.0, hi=1.0)


def load_chaos_config(path: str | Path = "chaos") -> tuple[HarnessConfig, MeasureConfig]:
    """Both sections of params/chaos.yaml."""
    return load_section(HarnessConfig, path, "harness"), load_section(MeasureConfig, path, "measures")


# ----------------------------------------------------------------------- scenarios
@dataclass(frozen=True)
class Scenario:
    """One fault: ``action`` (kill, freeze, mocap, joints, clock, cpu, fuzz, none) on ``target``."""

    name: str
    action: str
    target: str

    @property
    def needs_relay(self) -> bool:
        """The fault is applied to the relayed streams (mocap, joint states)."""
        return self.action in ("mocap", "joints")

    @property
    def stops_references(self) -> bool:
        """The fault silences the mallet reference stream (the joint QP's watchdog must brake)."""
        return self.action in ("kill", "freeze") and self.target == "mallet_mpc"


def _scenarios() -> tuple[Scenario, ...]:
    out = [Scenario("baseline", "none", "")]
    out += [Scenario(f"kill/{n}", "kill", n) for n in OUR_NODES]
    out += [Scenario(f"freeze/{n}", "freeze", n) for n in OUR_NODES]
    out += [Scenario(f"mocap/{k}", "mocap", k) for k in
            ("dropout", "occlusion", "noise", "outlier", "duplicate", "reorder", "latency")]
    out += [Scenario("joints/stale", "joints", "stale"),
            Scenario("joints/half_rate", "joints", "half_rate"),
            Scenario("clock/jump", "clock", "jump"), Scenario("cpu/load", "cpu", "load")]
    out += [Scenario(f"fuzz/{t}", "fuzz", t) for t in READERS]
    return tuple(out)


SCENARIOS = _scenarios()


def select_scenarios(names: Sequence[str] | None) -> list[Scenario]:
    """The scenarios named (exact names, or a group prefix such as ``kill`` or ``mocap/``)."""
    if not names:
        return list(SCENARIOS)
    out: list[Scenario] = []
    for name in names:
        key = name.rstrip("/")
        found = [s for s in SCENARIOS if s.name == key or s.name.startswith(key + "/")]
        if not found:
            raise ConfigError(f"--scenario {name!r}: unknown; known: "
                              f"{', '.join(s.name for s in SCENARIOS)} (or a group: kill, "
                              "freeze, mocap, joints, clock, cpu, fuzz)")
        out += [s for s in found if s not in out]
    return out


# ---------------------------------------------------------------------- the graph
class ChaosGraph:
    """The sim graph started through up.py's launcher, plus the fault injector in this process.

    Use as a context manager: entering starts every process and waits until each is up;
    leaving stops them (SIGINT, then SIGKILL of each process group) and shuts the
    injector's context down.
    """

    def __init__(self, harness: HarnessConfig, seed: int = 0, log: IO[str] | None = None,
                 graph_file: str = "graph", relay: bool = True) -> None:
        """Resolve the node set; nothing starts yet.

        Args:
            harness: harness parameters.
            seed: the bridge's first seed.
            log: the launcher's lines (default: dropped).
            graph_file: node set file.
            relay: the injector relays joint states and mocap (needed by the stream
                faults); False: the bridge publishes on the real names, the injector listens.

        Raises:
            ConfigError: bad graph or topics file.
        """
        from airli_ros.core.geometry import load_robot
        from airli_ros.nodes.fault_injector import raw_topics

        self.h = harness
        self.relay = relay
        graph = up.load_graph(graph_file)
        prof = graph.profiles["sim"]
        self.topics: TopicsConfig = load_topics(prof.topics_file, prof.robot)
        self.raw = raw_topics(self.topics, harness.raw_prefix)
        self.robot = load_robot()
        self._tmp = tempfile.TemporaryDirectory(prefix="airli_chaos_")
        bridge_topics = Path(self._tmp.name) / "topics_chaos.yaml"
        data = load_yaml(prof.topics_file)
        data[prof.robot] = {**data[prof.robot], **self.raw}
        bridge_topics.write_text(yaml.safe_dump(data, sort_keys=False))
        values = {"topics_file": prof.topics_file, "robot": prof.robot, "clock_mode": "realtime",
                  "task": harness.task, "seed": str(seed), "limits_file": "",
                  "start_paused": "false"}
        launches = []
        for n in up.resolve_nodes(graph, "sim", values):
            if n.name == "sim_bridge" and relay:
                args = list(n.args)
                if "--topics" in args:
                    args[args.index("--topics") + 1] = str(bridge_topics)
                else:
                    args += ["--topics", str(bridge_topics)]
                n = dataclasses.replace(n, args=tuple(args))
            launches.append(n)
        opts = up._Options(
            profile_name="sim", profile=prof, launcher=graph.launcher, launches=launches,
            topics_file=prof.topics_file, robot=prof.robot, compose=False, restart=False,
            record=None, record_profiles=(), status_period_s=0.0, duration_s=None, quiet=True)
        self._devnull = open(os.devnull, "w")  # noqa: SIM115 -- closed in close()
        self.launcher = up._Launcher(opts, up._Printer(log or self._devnull, quiet=log is None))
        self.killed: set[str] = set()
        self.crashes: list[str] = []
        self._context: Any = None
        self._spinner: Any = None
        self.injector: Any = None
        self._health: Any = None
        self._reset_client: Any = None

    # ---------------------------------------------------------------- lifetime
    def __enter__(self) -> ChaosGraph:
        try:
            self._start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _start(self) -> None:
        import rclpy
        from airli_msgs.srv import Reset
        from rclpy.context import Context
        from rclpy.signals import SignalHandlerOptions

        from airli_ros.nodes.common import BackgroundSpinner
        from airli_ros.nodes.fault_injector import FaultInjectorNode, MocapFaultParams

        h = self.h
        lau = self.launcher
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = lau.env["ROS_AUTOMATIC_DISCOVERY_RANGE"]
        if "ROS_DOMAIN_ID" in lau.env:
            os.environ["ROS_DOMAIN_ID"] = lau.env["ROS_DOMAIN_ID"]
        self._context = Context()
        rclpy.init(args=[], context=self._context, signal_handler_options=SignalHandlerOptions.NO)
        nominal = float(load_yaml("bridge_node").get("mocap_noise_pos_m", 0.0))
        mocap = MocapFaultParams(
            dropout=h.mocap_dropout,
            noise_sigma_m=nominal * math.sqrt(max(h.mocap_noise_factor ** 2 - 1.0, 0.0)),
            outlier_m=h.mocap_outlier_m, outlier_rate=h.mocap_outlier_rate,
            delay_s=h.latency_spike_s)
        self.injector = FaultInjectorNode(self.topics, self.raw, self.robot, mocap,
                                          context=self._context, relay=self.relay)
        self._health = up._Health(self.injector)
        self._reset_client = self.injector.create_client(Reset, "/sim_bridge/reset")
        self._spinner = BackgroundSpinner([self.injector], context=self._context)
        self._spinner.__enter__()
        lau._make_procs(lau._split_available())
        missing = [n.name for n in lau.missing]
        if missing:
            raise ConfigError(f"chaos: node module(s) missing: {', '.join(missing)}")
        for proc in lau.procs:
            lau._start(proc, self.injector)
        self._wait_up([p.label for p in lau.procs])

    def close(self) -> None:
        """Stop every process and the injector (safe to call twice)."""
        if self.launcher.procs:
            for proc in self.launcher.procs:
                proc.signal_group(signal.SIGCONT)  # a frozen process cannot stop
            self.launcher._shutdown()
            self.launcher.procs = []
        if self._spinner is not None:
            self._spinner.stop()
            self._spinner = None
        if self.injector is not None:
            self.injector.destroy_node()
            self.injector = None
        if self._context is not None:
            self._context.try_shutdown()
            self._context = None
        self._tmp.cleanup()
        self._devnull.close()

    # ----------------------------------------------------------------- helpers
    def proc(self, name: str) -> Any:
        """The launcher's process of node ``name``."""
        return next(p for p in self.launcher.procs if p.label == name)

    def pid(self, name: str) -> int:
        """PID of node ``name``'s process."""
        return int(self.proc(name).pid)

    def _wait_up(self, names: Sequence[str]) -> None:
        lau = self.launcher
        deadline = time.monotonic() + self.h.ready_timeout_s
        while time.monotonic() < deadline:
            lau._check_exits()
            lau._check_up(self.injector, self._health)
            dead = [n for n in names if not self.proc(n).running()]
            if dead:
                raise AirliError(f"chaos: node(s) {', '.join(dead)} exited while starting "
                                 f"({', '.join(lau.failed.get(n, '?') for n in dead)})")
            if all(n in self.proc(n).up_at for n in names):
                return
            time.sleep(lau.o.launcher.poll_period_s)
        raise AirliError(f"chaos: node(s) {', '.join(names)} not up within "
                         f"{self.h.ready_timeout_s:g} s")

    def now(self) -> float:
        """[s] sim time (the injector's clock)."""
        return float(self.injector.now())

    def wait_sim(self, dt_s: float) -> float:
        """Wait ``dt_s`` of sim time (at most 5x as long plus 5 s of wall time); return now."""
        t_end = self.now() + dt_s
        deadline = time.monotonic() + 5.0 * dt_s + 5.0
        while self.now() < t_end and time.monotonic() < deadline:
            time.sleep(0.002)
        return self.now()

    def reset(self, task: str, seed: int) -> None:
        """Reset the bridge's episode (the trial's seed)."""
        from airli_msgs.srv import Reset

        if not self._reset_client.wait_for_service(timeout_sec=self.h.call_timeout_s):
            raise AirliError("chaos: /sim_bridge/reset is not offered")
        why = "no answer"
        for _ in range(2):  # one retry: a call can be lost while the bridge is busy
            done = threading.Event()
            future = self._reset_client.call_async(Reset.Request(task=task, seed=int(seed)))
            future.add_done_callback(lambda _: done.set())
            if done.wait(self.h.call_timeout_s) and future.result() is not None:
                if future.result().success:
                    return
                why = future.result().message
        raise AirliError(f"chaos: bridge reset to {task} seed {seed} failed: {why}")

    def kill(self, name: str) -> None:
        """SIGKILL node ``name``'s process group and reap it."""
        proc = self.proc(name)
        self.killed.add(name)
        proc.signal_group(signal.SIGKILL)
        if proc.popen is not None:
            proc.popen.wait(timeout=10.0)
        self.launcher._check_exits()

    def restart(self, name: str) -> float:
        """Start node ``name`` again; wait until it is up; returns the sim time it was up."""
        self.launcher._start(self.proc(name), self.injector)
        self._wait_up([name])
        self.killed.discard(name)
        return self.now()

    def freeze(self, name: str, wall_s: float) -> None:
        """SIGSTOP node ``name`` for ``wall_s`` of wall time, then SIGCONT."""
        proc = self.proc(name)
        proc.signal_group(signal.SIGSTOP)
        try:
            time.sleep(wall_s)
        finally:
            proc.signal_group(signal.SIGCONT)

    def collect_crashes(self) -> list[str]:
        """Nodes that exited without being killed since the last call; each is started again."""
        self.launcher._check_exits()
        dead = [p.label for p in self.launcher.procs
                if not p.running() and p.label not in self.killed]
        for name in dead:
            self.crashes.append(name)
            self.restart(name)
        return dead


@contextmanager
def _busy_processes(n: int) -> Iterator[list[int]]:
    """``n`` busy-loop processes (one core each) until the block ends; killed by PID."""
    procs = [subprocess.Popen([sys.executable, "-c", _BUSY_LOOP], start_new_session=True,
                              stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
             for _ in range(n)]
    try:
        yield [p.pid for p in procs]
    finally:
        for p in procs:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(timeout=10.0)


# ------------------------------------------------------------------------- trials
@dataclass
class TrialResult:
    """The figures of one trial (times in seconds; None: not applicable or not seen)."""

    violations: int = 0
    by_type: dict[str, int] = field(default_factory=dict)
    penalty: float = 0.0
    crashes: int = 0
    brake_s: float | None = None
    rest_s: float | None = None
    resume_s: float | None = None
    reacquire_s: float | None = None
    lag_s: float | None = None
    goals: int = 0
    rejects: dict[str, int] | None = None
    held_violations: dict[str, int] | None = None  # while the braked arm was held, by type
    notes: list[str] = field(default_factory=list)


def _reject_count(counters: dict[str, int]) -> int:
    return sum(v for k, v in counters.items() if any(w in k for w in _REJECT_WORDS))


def _fuzz(g: ChaosGraph, sc: Scenario, seed: int) -> dict[str, int]:
    from airli_ros.jobs.fault_fuzz import fuzz, stamp_fuzzed, strategy_for
    from airli_ros.nodes.common import QOS_SENSOR, QOS_STATE

    h = g.h
    topic = getattr(g.topics, sc.target)
    qos = QOS_SENSOR if sc.target in ("tf_topic", "joint_states") else QOS_STATE
    readers = READERS[sc.target]
    owner = {n: f"{g.topics.robot}/{n}" for n in readers}
    before = g.injector.diagnostics()
    n = max(1, round(h.fuzz_s * h.fuzz_rate_hz))

    def send(item: Any) -> None:
        g.injector.publish_on(topic, stamp_fuzzed(item, g.now()), qos)

    fuzz(strategy_for(sc.target, g.topics), send, n, 1.0 / h.fuzz_rate_hz, seed)
    time.sleep(h.diagnostics_wait_s)
    after = g.injector.diagnostics()
    return {n: _reject_count(after.get(owner[n], {})) - _reject_count(before.get(owner[n], {}))
            for n in readers}


def run_trial(g: ChaosGraph, sc: Scenario, seed: int, quick: bool, m: MeasureConfig) -> TrialResult:
    """One seeded trial of ``sc`` on the running graph (see the module docstring)."""
    h = g.h
    rng = np.random.default_rng(seed)
    inj = g.injector
    inj.set_faults()
    inj.reseed(seed)
    g.reset(h.task, seed)
    inj.clear()
    t_reset = g.now()
    g.wait_sim((h.quick_settle_s if quick else h.settle_s) + rng.uniform(0.0, h.jitter_s))
    res = TrialResult()
    t_fault = g.now()
    t_ref = t_fault  # resume is measured from here (fault end / restarted node up)
    gap_end: float | None = None
    if sc.action == "kill":
        g.kill(sc.target)
        g.wait_sim(h.kill_hold_s)
        t_ref = g.restart(sc.target)
    elif sc.action == "freeze":
        g.freeze(sc.target, h.freeze_s)
        t_ref = g.now()
    elif sc.action == "mocap":
        window = {"occlusion": h.occlusion_s, "latency": h.latency_window_s}.get(
            sc.target, h.mocap_window_s)
        inj.set_faults(mocap=sc.target)
        g.wait_sim(window)
        inj.set_faults()
        t_ref = gap_end = g.now()
    elif sc.action == "joints":
        window = h.joints_stale_s if sc.target == "stale" else h.joints_half_window_s
        inj.set_faults(joints=sc.target)
        g.wait_sim(window)
        inj.set_faults()
        t_ref = g.now()
    elif sc.action == "clock":
        t_fault = inj.jump_clock(h.clock_jump_s)
        time.sleep(0.01)
        t_ref = g.now()
    elif sc.action == "cpu":
        with _busy_processes(h.cpu_load_procs):
            g.wait_sim(h.cpu_load_s)
        t_ref = g.now()
    elif sc.action == "fuzz":
        res.rejects = _fuzz(g, sc, seed)
        t_ref = g.now()
    t_end = g.wait_sim(h.quick_recover_s if quick else h.recover_s)
    dead = g.collect_crashes()
    rec = inj.snapshot()
    res.crashes = len(dead)
    res.notes += [f"{n} crashed" for n in dead]
    res.violations = len(rec.violations)
    for _, kind in rec.violations:
        res.by_type[kind] = res.by_type.get(kind, 0) + 1
    pen = [p for t, _, p in rec.status if t >= t_reset]
    res.penalty = (max(pen) - min(pen)) if pen else 0.0
    res.goals = fm.goals_conceded(rec.status, t_fault, t_end)
    if sc.stops_references:
        # a reference in flight at the signal still counts; any after the watchdog's
        # time is the restarted (or resumed) node's
        t_fresh = fm.last_fresh_reference(rec.references, t_fault + m.inflight_s)
        if t_fresh is not None:
            after = [r for r, _, b in rec.references
                     if r > t_fresh + m.brake_within_s + m.inflight_s and not b]
            bt = fm.brake_times(rec.commands, t_fresh, min(after, default=t_end), m.rest_speed_rad_s)
            res.brake_s, res.rest_s = bt.brake_s, bt.rest_s
            if bt.rest_s is not None:
                held = [k for t, k in rec.violations
                        if t_fresh + bt.rest_s <= t <= min(after, default=t_end)]
                res.held_violations = {k: held.count(k) for k in set(held)}
            if bt.brake_s is None:
                res.notes.append("no brake to rest seen")
    if sc.action != "none":
        streams = [[r for r, _, v in rec.puck if v], [r for r, _ in rec.modes],
                   [r for r, _ in rec.plans], [r for r, _, b in rec.references if not b],
                   [r for r, _, _ in rec.commands]]
        res.resume_s = fm.resume_time(streams, t_ref, t_end, m.fresh_window_s)
    if sc.action == "mocap" and sc.target == "occlusion" and gap_end is not None:
        res.reacquire_s = fm.reacquire_time(rec.samples, rec.puck, gap_end)
    if sc.action != "clock":  # a jumped clock stamps one tick seconds off: not a lag
        t_lag0 = t_ref if sc.action == "kill" else t_fault
        # fuzzed references are recorded too: judge the lag by the commands alone then
        refs = [] if sc.target == "mallet_reference" else rec.references
        # stamps: a reference is for lead + dt after its tick, a command starts lead after
        qp = load_section(JointQpConfig, "control", "joint_qp")
        res.lag_s = fm.max_lag(rec.commands, refs, t_lag0, t_end, qp.lead + qp.dt, qp.lead)
    return res


# ------------------------------------------------------------------------- table
@dataclass
class ScenarioRow:
    """One scenario's figures over its trials (worst case of each time, sums of counts)."""

    name: str
    trials: int
    violations: int
    penalty: float
    crashes: int
    brake_s: float | None
    rest_s: float | None
    resume_s: float | None
    reacquire_s: float | None
    lag_s: float | None
    goals: int
    rejects: dict[str, int] | None
    missing: list[str]
    notes: list[str]
    met: bool = False


def _worst(values: Sequence[float | None], wanted: bool) -> tuple[float | None, bool]:
    """(max, any missing) of the trial values; a missing value counts only when wanted."""
    got = [v for v in values if v is not None]
    missing = wanted and len(got) < len(values)
    return (max(got) if got else None), missing


def aggregate(sc: Scenario, trials: Sequence[TrialResult], m: MeasureConfig) -> ScenarioRow:
    """The row of ``sc`` and whether it meets every target that applies to it."""
    brake, no_brake = _worst([t.brake_s for t in trials], sc.stops_references)
    rest, no_rest = _worst([t.rest_s for t in trials], sc.stops_references)
    resume, no_resume = _worst([t.resume_s for t in trials], sc.action != "none")
    reacq, no_reacq = _worst([t.reacquire_s for t in trials], sc.target == "occlusion")
    lag, _ = _worst([t.lag_s for t in trials], False)
    rejects = None
    if sc.action == "fuzz":
        rejects = {}
        for t in trials:
            for k, v in (t.rejects or {}).items():
                rejects[k] = rejects.get(k, 0) + v
    missing = [name for name, flag in (("brake", no_brake), ("rest", no_rest),
                                       ("resume", no_resume), ("reacquire", no_reacq)) if flag]
    row = ScenarioRow(
        name=sc.name, trials=len(trials), violations=sum(t.violations for t in trials),
        penalty=sum(t.penalty for t in trials), crashes=sum(t.crashes for t in trials),
        brake_s=brake, rest_s=rest, resume_s=resume, reacquire_s=reacq, lag_s=lag,
        goals=sum(t.goals for t in trials), rejects=rejects, missing=missing,
        notes=sorted({n for t in trials for n in t.notes}))
    ok = row.violations == 0 and row.penalty == 0.0 and row.crashes == 0 and not missing
    ok &= brake is None or brake <= m.brake_within_s + 1e-9
    ok &= rest is None or rest <= m.rest_within_s + 1e-9
    ok &= resume is None or resume <= m.resume_within_s + 1e-9
    ok &= reacq is None or reacq <= m.reacquire_within_s + 1e-9
    ok &= lag is None or lag <= m.lag_within_s + 1e-9
    ok &= rejects is None or all(v > 0 for v in rejects.values())
    row.met = bool(ok)
    return row


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{1e3 * v:.0f}"


def format_table(rows: Sequence[ScenarioRow], m: MeasureConfig) -> str:
    """The table (one row per scenario, targets in the header), ending with ``targets: K/N met``."""
    head = (f"{'scenario':<24} {'trials':>6} {'viol':>5} {'crash':>5} "
            f"{'brake_ms':>8} {'rest_ms':>8} {'resume_ms':>9} {'reacq_ms':>8} {'lag_ms':>7} "
            f"{'goals':>5} {'rejects':>8}  met")
    target = (f"{'target':<24} {'':>6} {'0':>5} {'0':>5} "
              f"{'<=' + _ms(m.brake_within_s):>8} {'<=' + _ms(m.rest_within_s):>8} "
              f"{'<=' + _ms(m.resume_within_s):>9} {'<=' + _ms(m.reacquire_within_s):>8} "
              f"{'<=' + _ms(m.lag_within_s):>7} {'-':>5} {'>0 each':>8}")
    lines = [head, target, "-" * len(head)]
    for r in rows:
        rej = "-" if r.rejects is None else str(min(r.rejects.values(), default=0))
        lines.append(f"{r.name:<24} {r.trials:>6} {r.violations:>5} {r.crashes:>5} "
                     f"{_ms(r.brake_s):>8} {_ms(r.rest_s):>8} {_ms(r.resume_s):>9} "
                     f"{_ms(r.reacquire_s):>8} {_ms(r.lag_s):>7} {r.goals:>5} {rej:>8}  "
                     f"{'yes' if r.met else 'NO'}")
    notes = [f"  {r.name}: " + "; ".join(
        [*r.notes, *([f"never seen: {', '.join(r.missing)}"] if r.missing else []),
         *([f"referee penalty {r.penalty:g}"] if r.penalty else []),
         *([f"rejects per reader {r.rejects}"] if r.rejects else [])])
        for r in rows if r.notes or r.missing or r.penalty or (r.rejects and not r.met)]
    if notes:
        lines += ["notes:", *notes]
    lines.append(f"targets: {sum(r.met for r in rows)}/{len(rows)} met")
    return "\n".join(lines)


def run_harness(scenarios: Sequence[Scenario], trials: int, seed: int, quick: bool,
                say: Callable[[str], None] = lambda _: None, log: IO[str] | None = None,
                config: tuple[HarnessConfig, MeasureConfig] | None = None,
                ) -> list[ScenarioRow]:
    """Start the graph once, run every scenario's trials, return the rows (graph stopped)."""
    h, m = config if config is not None else load_chaos_config()
    done: dict[str, ScenarioRow] = {}
    relayed = [s for s in scenarios if s.needs_relay]
    base = [s for s in scenarios if s.action == "none"]
    phases = [(False, [s for s in scenarios if not s.needs_relay]),
              (True, base + relayed if relayed else [])]
    for relay, group in phases:
        if not group:
            continue
        how = "relayed" if relay else "direct"
        say(f"starting the graph ({how} streams; {len(group)} scenario(s) x {trials} trial(s))")
        t0 = time.monotonic()
        with ChaosGraph(h, seed=seed, log=log, relay=relay) as g:
            say(f"graph up in {time.monotonic() - t0:.1f} s")
            for sc in group:
                i = SCENARIOS.index(sc)
                results = [run_trial(g, sc, seed + 1000 * i + k, quick, m) for k in range(trials)]
                row = aggregate(sc, results, m)
                if sc.action == "none":
                    row.name = f"{sc.name}/{how}"
                say(f"{row.name}: viol {row.violations} {_types(results)}, crash {row.crashes}, "
                    f"brake {_ms(row.brake_s)}, rest {_ms(row.rest_s)}, resume "
                    f"{_ms(row.resume_s)}, reacq {_ms(row.reacquire_s)}, lag {_ms(row.lag_s)}, "
                    f"goals {row.goals}"
                    f"{', rejects ' + str(row.rejects) if row.rejects is not None else ''}"
                    f" -> {'met' if row.met else 'NOT met'}")
                done[row.name] = row
    return list(done.values())


def _types(results: Sequence[TrialResult]) -> dict[str, int]:
    out: dict[str, int] = {}
    for r in results:
        for k, v in r.by_type.items():
            out[k] = out.get(k, 0) + v
    return out


# ---------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``airli chaos``."""
    p.add_argument("--quick", action="store_true",
                   help="short form: 1 trial each, a few seconds of play per scenario")
    p.add_argument("--scenario", action="append", metavar="NAME",
                   help="scenario or group (kill, freeze, mocap, joints, clock, cpu, fuzz); "
                        "repeatable; default all")
    p.add_argument("--trials", type=int, metavar="N", help="trials per scenario")
    p.add_argument("--seed", type=int, default=0, help="seed of the first trial (default 0)")
    p.add_argument("--list", action="store_true", help="list the scenarios and exit")
    p.add_argument("--log", metavar="FILE",
                   help="write the launcher's lines and every node's output to FILE")


def run(args: argparse.Namespace) -> int:
    """Run ``airli chaos``; see the module docstring for the exit status."""
    if args.list:
        print("\n".join(s.name for s in SCENARIOS))
        return 0
    h, m = load_chaos_config()
    scenarios = select_scenarios(args.scenario)
    trials = args.trials if args.trials is not None else (h.quick_trials if args.quick else h.trials)
    if trials < 1:
        raise ConfigError("--trials must be >= 1")
    log = open(args.log, "w") if args.log else None  # noqa: SIM115 -- closed below
    try:
        rows = run_harness(scenarios, trials, args.seed, args.quick,
                           say=lambda s: print(f"chaos: {s}", file=sys.stderr, flush=True),
                           log=log, config=(h, m))
    finally:
        if log is not None:
            log.close()
    print(format_table(rows, m))
    return 0
