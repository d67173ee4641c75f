"""Compute per node and end-to-end latency of the node graph playing in realtime.

Starts the sim profile with the launcher of ``airli up --sim`` (airli_ros/jobs/up.py:
the sim bridge in realtime mode and the five nodes of params/graph.yaml, each its own
process, or all in one with ``--compose``), every node of ours with the ROS parameters
``compute_meter:=true`` and ``compute_meter_bin_s`` = a quarter agent period
(airli_ros/nodes/common.py ``CallbackMeter``: every callback is timed; /diagnostics
carries per callback the summed compute per bin of the system-wide monotonic clock).
Once every node is up, a probe node of this process resets the bridge to the task
(``~/reset``, seed ``--seed`` and on), lets it play ``--warmup`` s, then measures for
``--seconds`` s, starting the next seed whenever an episode ends.

Figures:

* compute per node per tick: a tick is the interval between two joint commands as
  the probe receives them; a node's compute in it is the wall time of all its
  callbacks (tick, inputs, clock) begun in it (to a bin); p50 / p99 over the ticks.
  Beside it the node's main callback per call (the meter's window, warm-up
  included). Work a node hands to its own threads (the estimator's prediction
  worker) is not in it.
* total compute per tick: the five nodes summed per tick (sum along the chain and
  whatever else the graph did in that period).
* end-to-end latency: from the stamp of the mocap sample a joint command is based on
  to the command's publication, in sim time (the stamps' clock). The probe records
  when every mocap sample, puck state, contact plan, mallet reference and joint
  command reaches it; a stage is taken to use the newest input that reached the
  probe before the stage's output did (optimistic by at most the stage's own
  compute), so the chain command <- reference <- plan <- puck state <- mocap sample
  is traced by arrival. Sim time at the command's arrival is read off the mocap
  arrivals (a sample stamped s is published at sim time s + ``mocap_latency_s``).
  The same in wall time is shown beside it: the two agree while the bridge keeps
  real time (its physics rate is printed; on loaded cores it falls behind, and sim
  time then runs slower than the wall clock).

The 2 cores are shared with other work: every figure is disturbed by it.

    .venv/bin/python bench/pipeline.py [--seconds 60] [--task hit] [--compose] [--quick]
"""

from __future__ import annotations

import argparse
import bisect
import dataclasses
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from airli_ros.jobs import up  # noqa: E402

TARGET_TOTAL_P99_MS = 10.0    # [ms] total compute per tick, p99
TARGET_E2E_P99_MS = 15.0      # [ms] mocap stamp -> joint command, p99
DIAG_WAIT_S = 2.5             # [s] after the measurement: the nodes' last diagnostics come in
RESET_WAIT_S = 10.0           # [s] the bridge's reset service must answer within this
POLL_S = 0.05                 # [s] episode-end polling of the probe
METER_WAIT_S = 60.0           # [s] every node's compute meter must report within this
BINS_PER_TICK = 4             # [-] meter bins per agent period (5 ms: ticks are cut at commands)


# --------------------------------------------------------------------------- probe
@dataclass
class Records:
    """What the probe saw; wall times are ``time.monotonic()`` [s], stamps ROS time [ns]."""

    mocap: dict[int, float] = field(default_factory=dict)             # stamp -> arrival
    puck: list[tuple[float, int]] = field(default_factory=list)       # (arrival, stamp)
    plans: list[tuple[float, int]] = field(default_factory=list)
    refs: list[tuple[float, int]] = field(default_factory=list)
    commands: list[tuple[float, int]] = field(default_factory=list)
    bins: dict[str, dict[str, list[tuple[int, float]]]] = field(default_factory=dict)
    per_call: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    bridge: dict[str, str] = field(default_factory=dict)
    bin_s: float = 0.02
    state: str = ""
    episodes: int = 0


class Probe:
    """A node in its own context that listens to the graph and resets the bridge."""

    def __init__(self, topics: Any, nodes: Sequence[up.NodeLaunch], bridge_name: str) -> None:
        import rclpy
        from airli_msgs.msg import ContactPlan, GameStatus, MalletReference, PuckState
        from airli_msgs.srv import Reset
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped
        from rclpy.context import Context
        from tf2_msgs.msg import TFMessage
        from trajectory_msgs.msg import JointTrajectory

        from airli_ros.nodes.common import (
            DIAGNOSTICS_TOPIC,
            QOS_COMMAND,
            QOS_DIAGNOSTICS,
            QOS_LATCHED,
            QOS_SENSOR_SUB,
            QOS_STATE,
            BackgroundSpinner,
            stamp_to_ns,
        )

        self.rec = Records()
        self._lock = threading.Lock()
        self._owners = {n.fq_name.strip("/"): n.name for n in nodes}
        self._bridge = bridge_name
        self._stamp_ns = stamp_to_ns
        self._puck_frame = topics.puck_frame
        self.context = Context()
        rclpy.init(args=[], context=self.context)
        self.node = rclpy.create_node(f"_bench_pipeline_{os.getpid()}", context=self.context)
        n = self.node
        if topics.puck_source == "tf":
            n.create_subscription(TFMessage, topics.tf_topic, self._on_tf, QOS_SENSOR_SUB)
        else:
            n.create_subscription(PoseStamped, topics.puck_pose, self._on_pose, QOS_SENSOR_SUB)
        n.create_subscription(PuckState, topics.puck_state,
                              lambda m: self._stamped(self.rec.puck, m), QOS_STATE)
        n.create_subscription(ContactPlan, topics.contact_plan,
                              lambda m: self._stamped(self.rec.plans, m), QOS_STATE)
        n.create_subscription(MalletReference, topics.mallet_reference,
                              lambda m: self._stamped(self.rec.refs, m), QOS_STATE)
        n.create_subscription(JointTrajectory, topics.joint_command,
                              lambda m: self._stamped(self.rec.commands, m), QOS_COMMAND)
        n.create_subscription(GameStatus, topics.game_status, self._on_status, QOS_LATCHED)
        n.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics,
                              QOS_DIAGNOSTICS)
        self._reset_type = Reset
        self.reset_client = n.create_client(Reset, f"/{bridge_name}/reset")
        self._spinner = BackgroundSpinner([n], context=self.context)
        self._spinner.__enter__()

    def close(self) -> None:
        self._spinner.stop()
        self.node.destroy_node()
        self.context.try_shutdown()

    # ------------------------------------------------------------------ inputs
    def _on_tf(self, msg: Any) -> None:
        w = time.monotonic()
        for tr in msg.transforms:
            if tr.child_frame_id == self._puck_frame:
                self.rec.mocap[self._stamp_ns(tr.header.stamp)] = w

    def _on_pose(self, msg: Any) -> None:
        self.rec.mocap[self._stamp_ns(msg.header.stamp)] = time.monotonic()

    def _stamped(self, into: list[tuple[float, int]], msg: Any) -> None:
        into.append((time.monotonic(), self._stamp_ns(msg.header.stamp)))

    def _on_status(self, msg: Any) -> None:
        self.rec.state = str(msg.state)

    def _on_diagnostics(self, msg: Any) -> None:
        from airli_ros.nodes.common import parse_meter_bins

        for st in msg.status:
            owner = up._Health.owner(str(st.name))
            values = {kv.key: kv.value for kv in st.values}
            if owner == self._bridge:
                with self._lock:
                    self.rec.bridge.update(values)
                continue
            name = self._owners.get(owner)
            if name is None or "compute/bin_s" not in values:
                continue
            with self._lock:
                bins = self.rec.bins.setdefault(name, {})
                calls = self.rec.per_call.setdefault(name, {})
                for key, value in values.items():
                    if key == "compute/bin_s":
                        self.rec.bin_s = float(value)
                    elif key.startswith("compute/") and key.endswith("/bins_us"):
                        kind = key[len("compute/"):-len("/bins_us")]
                        bins.setdefault(kind, []).extend(parse_meter_bins(value))
                    elif key.startswith("compute/") and key.rsplit("/", 1)[-1] in (
                            "p50_ms", "p99_ms", "calls"):
                        kind, stat = key[len("compute/"):].rsplit("/", 1)
                        calls.setdefault(kind, {})[stat] = float(value)

    # ---------------------------------------------------------------- episodes
    def reset(self, task: str, seed: int) -> str:
        """Reset the bridge to ``task`` / ``seed``; '' when done, else why not."""
        if not self.reset_client.wait_for_service(timeout_sec=RESET_WAIT_S):
            return f"no service /{self._bridge}/reset"
        future = self.reset_client.call_async(self._reset_type.Request(task=task, seed=seed))
        end = time.monotonic() + RESET_WAIT_S
        while not future.done() and time.monotonic() < end:
            time.sleep(0.01)
        if not future.done():
            return "the reset call was not answered"
        res = future.result()
        if not res.success:
            return res.message
        self.rec.state = "playing"
        self.rec.episodes += 1
        return ""


# ------------------------------------------------------------------------ launcher
class _BenchLauncher(up._Launcher):
    """``airli up``'s launcher, telling the bench when every node is up."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.all_up = threading.Event()

    def _on_all_up(self, node: Any, t0: float) -> Any:
        out = super()._on_all_up(node, t0)
        self.all_up.set()
        return out


@dataclass
class Window:
    """The measured interval [s] (monotonic) and what went wrong, if anything."""

    start: float = 0.0
    end: float = 0.0
    error: str = ""


def _measure(launcher: _BenchLauncher, opts: Any, args: argparse.Namespace, window: Window,
             holder: list[Probe]) -> None:
    """Bench thread: wait for the graph, reset, warm up, measure, then stop the launcher."""
    try:
        if not launcher.all_up.wait(opts.launcher.ready_timeout_s + 30.0):
            window.error = "the node set did not come up"
            return
        if launcher.failed or launcher.missing:
            window.error = f"nodes failed: {launcher.failed or [n.name for n in launcher.missing]}"
            return
        from airli_ros.core.topics import load_topics

        bridge = next(n for n in opts.launches if n.module == "sim_bridge.bridge_node")
        ours = [n for n in opts.launches if n is not bridge]
        probe = Probe(load_topics(opts.topics_file, opts.robot), ours, bridge.name)
        holder.append(probe)
        seed = args.seed
        why = probe.reset(args.task, seed)
        if why:
            window.error = f"reset refused: {why}"
            return
        # a node's meter starts with its first timed diagnostics: measure once all have
        end = time.monotonic() + METER_WAIT_S
        while set(probe.rec.per_call) < {n.name for n in ours} and time.monotonic() < end:
            time.sleep(POLL_S)
        lacking = sorted({n.name for n in ours} - set(probe.rec.per_call))
        if lacking:
            window.error = f"no compute figures from {', '.join(lacking)} (compute_meter)"
            return
        t_warm = time.monotonic() + args.warmup
        window.start = t_warm
        window.end = t_warm + args.seconds
        while time.monotonic() < window.end and not launcher.signals:
            if probe.rec.state == "done":
                seed += 1
                why = probe.reset(args.task, seed)
                if why:
                    window.error = f"reset refused: {why}"
                    return
            time.sleep(POLL_S)
        time.sleep(DIAG_WAIT_S)
    except Exception as exc:  # noqa: BLE001 -- report it; the launcher must still stop
        window.error = f"{type(exc).__name__}: {exc}"
    finally:
        launcher.on_signal(int(signal.SIGINT))


# ------------------------------------------------------------------------ analysis
def _newest_before(arrivals: list[tuple[float, int]], keys: list[float], w: float
                   ) -> tuple[float, int] | None:
    i = bisect.bisect_left(keys, w)
    return arrivals[i - 1] if i > 0 else None


STAGES = ("mocap sample -> puck state", "puck state -> contact plan",
          "contact plan -> mallet reference", "mallet reference -> joint command")


def e2e_latencies(rec: Records, window: Window, mocap_latency_s: float
                  ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """[s] of the window's commands: (mocap stamp -> command in sim time, the same in wall
    time, the wall time between the arrivals of each traced stage's input and output).

    Sim time at a wall instant is read off the mocap arrivals (a sample stamped s is
    published at sim time s + ``mocap_latency_s``), interpolated. A stage's time is its
    compute plus the wait for its tick (a stage on a timer uses an input that came
    before the tick), so the stages show where the chain waits.
    """
    chains = [sorted(x) for x in (rec.refs, rec.plans, rec.puck)]
    keys = [[a for a, _ in c] for c in chains]
    clock = sorted((w, s * 1e-9 + mocap_latency_s) for s, w in rec.mocap.items())
    clock_w = np.asarray([w for w, _ in clock])
    clock_s = np.asarray([s for _, s in clock])
    e2e, wall = [], []
    stages: dict[str, list[float]] = {name: [] for name in STAGES}
    for w_cmd, _ in sorted(rec.commands):
        if not window.start <= w_cmd < window.end:
            continue
        arrivals = [w_cmd]
        found = None
        for chain, k in zip(chains, keys, strict=True):
            found = _newest_before(chain, k, arrivals[-1])
            if found is None:
                break
            arrivals.append(found[0])
        if found is None:
            continue
        w_mocap = rec.mocap.get(found[1])
        if w_mocap is None:
            continue
        arrivals.append(w_mocap)
        wall.append(w_cmd - w_mocap + mocap_latency_s)
        e2e.append(float(np.interp(w_cmd, clock_w, clock_s)) - found[1] * 1e-9)
        for name, later, earlier in zip(STAGES, arrivals[-2::-1], arrivals[:0:-1], strict=True):
            stages[name].append(later - earlier)
    return np.asarray(e2e), np.asarray(wall), {k: np.asarray(v) for k, v in stages.items()}


def _group(kind: str) -> str:
    """The family of a callback: ``tick`` (timers), ``input`` (/clock, joint states), ``chain``."""
    if kind.startswith("timer:"):
        return "tick"
    if kind == "sub:/clock" or kind.endswith("joint_states"):
        return "input"
    return "chain"


def tick_compute(rec: Records, window: Window, names: Sequence[str],
                 group: str | None = None) -> dict[str, np.ndarray]:
    """[s] per node, the compute of each tick of the window (one array entry per tick).

    A tick is the interval between two joint commands as the probe received them; a
    node's compute in it is the sum of its meter bins that begin in it (only the
    callbacks of ``group``, see :func:`_group`, when given).
    """
    cmds = sorted(w for w, _ in rec.commands if window.start <= w < window.end)
    edges = np.asarray(cmds, dtype=float)
    out: dict[str, np.ndarray] = {}
    for name in names:
        per_tick = np.zeros(max(len(cmds) - 1, 0))
        for kind, pairs in rec.bins.get(name, {}).items():
            if group is not None and _group(kind) != group:
                continue
            if not pairs or per_tick.size == 0:
                continue
            arr = np.asarray(pairs, dtype=float)
            idx = np.searchsorted(edges, arr[:, 0] * rec.bin_s, side="right") - 1
            ok = (idx >= 0) & (idx < per_tick.size)
            np.add.at(per_tick, idx[ok].astype(int), arr[ok, 1])
        out[name] = per_tick
    return out


def _short(kind: str) -> str:
    """``sub:/iiwa_1/puck_estimator/puck/state`` -> ``sub .../puck/state``."""
    if kind.startswith("sub:"):
        parts = kind[4:].strip("/").split("/")
        return "sub " + ("/".join(parts[-2:]) if len(parts) > 2 else "/" + "/".join(parts))
    return kind.replace(":", " ")


def _pct(x: Sequence[float] | np.ndarray, p: float) -> float:
    arr = np.asarray(x, dtype=float)
    return 1e3 * float(np.percentile(arr, p)) if arr.size else float("nan")


def report(rec: Records, window: Window, opts: Any, args: argparse.Namespace,
           mocap_latency_s: float) -> None:
    ours = [n.name for n in opts.launches if n.module != "sim_bridge.bridge_node"]
    per_tick = tick_compute(rec, window, ours)
    seconds = window.end - window.start
    print(f"pipeline: {args.task} from seed {args.seed}, {seconds:.0f} s measured after "
          f"{args.warmup:g} s warm-up, {rec.episodes} episode(s), bridge realtime, "
          f"{'one composed process' if args.compose else 'one process per node'} "
          "(2 shared cores: figures disturbed by other work)")
    print(f"{'figure':58s} {'p50':>8s} {'p99':>8s}  target")
    rows: list[tuple[str, float, float, str, bool | None]] = []
    for name in ours:
        values = per_tick[name]
        rows.append((f"{name}: compute per tick [ms]", _pct(values, 50), _pct(values, 99),
                     "(info)", None))
        calls = rec.per_call.get(name, {})
        if calls:
            main = max(calls, key=lambda k: calls[k].get("p50_ms", 0.0) * calls[k].get("calls", 0))
            c = calls[main]
            rows.append((f"  {_short(main)}: per call [ms]", c.get("p50_ms", float("nan")),
                         c.get("p99_ms", float("nan")), "(info; incl. warm-up)", None))
    totals = np.sum([per_tick[n] for n in ours], axis=0) if ours else np.zeros(0)
    total99 = _pct(totals, 99)
    rows.append(("total compute per tick, 5 nodes [ms]", _pct(totals, 50), total99,
                 f"p99 <= {TARGET_TOTAL_P99_MS:g}", bool(total99 <= TARGET_TOTAL_P99_MS)))
    for group, text in (("tick", "timer callbacks (the 50 Hz ticks)"),
                        ("chain", "puck state / mode / plan / reference inputs"),
                        ("input", "/clock and joint-state callbacks (1 kHz)")):
        part = np.sum(list(tick_compute(rec, window, ours, group).values()), axis=0)
        rows.append((f"  of it: {text} [ms]", _pct(part, 50), _pct(part, 99), "(info)", None))
    e2e, wall, stages = e2e_latencies(rec, window, mocap_latency_s)
    e2e99 = _pct(e2e, 99)
    rows.append(("end-to-end: mocap stamp -> joint command, sim time [ms]", _pct(e2e, 50),
                 e2e99, f"p99 <= {TARGET_E2E_P99_MS:g}", bool(e2e99 <= TARGET_E2E_P99_MS)))
    rows.append(("  the same in wall time (+ mocap latency) [ms]", _pct(wall, 50),
                 _pct(wall, 99), "(info)", None))
    for name, values in stages.items():
        rows.append((f"  of it: {name}, wall [ms]", _pct(values, 50), _pct(values, 99),
                     "(info; wait + compute)", None))
    for name, value, p99, target, _ in rows:
        print(f"{name:58s} {value:8.2f} {p99:8.2f}  {target}")
    in_window = sum(window.start <= w < window.end for w, _ in rec.commands)
    print(f"{'joint commands per second':58s} {in_window / max(seconds, 1e-9):8.1f} {'':8s}  "
          "(info; 50 = one per agent period)")
    print(f"{'commands traced to a mocap sample':58s} {len(e2e):8d} {'':8s}  (info)")
    print(f"{'ticks (intervals between joint commands)':58s} {totals.size:8d} {'':8s}  (info)")
    rate = rec.bridge.get("realtime_rate_hz")
    late = rec.bridge.get("realtime_late_fraction")
    if rate is not None:
        print(f"{'bridge physics rate [Hz] (since start)':58s} {float(rate):8.1f} {'':8s}  "
              "(info; 1000 = realtime)")
    if late is not None:
        print(f"{'bridge late or skipped physics steps [fraction]':58s} {float(late):8.3f} "
              f"{'':8s}  (info)")
    judged = [ok for *_, ok in rows if ok is not None]
    print(f"targets: {sum(bool(ok) for ok in judged)}/{len(judged)} met")


# ---------------------------------------------------------------------------- main
def _options(args: argparse.Namespace) -> Any:
    from sim_bridge.sim import load_sim_config

    parser = argparse.ArgumentParser()
    up.add_arguments(parser)
    argv = ["--sim", "--clock-mode", "realtime", "--task", args.task, "--seed", str(args.seed),
            "--status-every", "0"]
    if args.compose:
        argv.append("--compose")
    if not args.verbose:
        argv.append("--quiet")
    opts = up._resolve_options(parser.parse_args(argv))
    bin_s = load_sim_config().sim.agent_dt / BINS_PER_TICK
    metered = (("compute_meter", "true"), ("compute_meter_bin_s", f"{bin_s!r}"))
    opts.launches = [n if n.module == "sim_bridge.bridge_node"
                     else dataclasses.replace(n, params=n.params + metered)
                     for n in opts.launches]
    return opts


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=60.0, help="[s] measured play (default 60)")
    p.add_argument("--warmup", type=float, default=3.0, help="[s] play before measuring")
    p.add_argument("--task", choices=("hit", "defend", "prepare", "match"), default="hit")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    p.add_argument("--compose", action="store_true", help="all nodes in one process")
    p.add_argument("--verbose", action="store_true", help="echo the nodes' output")
    p.add_argument("--quick", action="store_true", help="short form: 8 s measured")
    args = p.parse_args(argv)
    if args.quick:
        args.seconds, args.warmup = 8.0, 2.0
    # a private ROS domain: no other graph on this machine talks to this one
    os.environ["ROS_DOMAIN_ID"] = os.environ.get("AIRLI_BENCH_DOMAIN_ID",
                                                 str(1 + os.getpid() % 100))
    from airli_ros.core.errors import AirliError
    from sim_bridge.bridge_node import load_bridge_params

    try:
        opts = _options(args)
    except AirliError as exc:
        print(f"pipeline: cannot start: {exc}", file=sys.stderr)
        return 2
    launcher = _BenchLauncher(opts, up._Printer(sys.stdout, opts.quiet))
    window = Window()
    holder: list[Probe] = []
    worker = threading.Thread(target=_measure, args=(launcher, opts, args, window, holder),
                              daemon=True, name="bench-pipeline")
    worker.start()
    rc = launcher.run()
    worker.join(5.0)
    probe = holder[0] if holder else None
    if probe is not None:
        probe.close()
    if window.error or probe is None:
        print(f"pipeline: could not measure: {window.error or 'no probe'} (launcher exit {rc})",
              file=sys.stderr)
        return 1
    report(probe.rec, window, opts, args, load_bridge_params().mocap_latency_s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
