"""Start the node set of a profile (params/graph.yaml) and watch it until Ctrl-C.

``airli up --sim`` starts the MuJoCo sim bridge (the ``/clock`` source) and our nodes
with ``use_sim_time``; ``airli up --real --topics params/topics_real.yaml --limits
FILE --i-understand-this-moves-the-robot`` starts our nodes against the real table
(no bridge, wall time). Without the limits file (validated as RobotParams) and the
confirmation flag the real profile refuses to start anything (exit status 2).

Real profile, safety: the joint QP node is started with ``start_paused:=true`` and the
limits file; it holds the arm until its ``~/start`` service is called (``airli topics
call /iiwa_1/joint_qp/start``), and ``~/stop`` brakes it. The launcher checks that
those services exist once the node is up and stops the whole set if they do not.
It also warns when the joint command topic has more than one publisher (and stops
the real set then).

Processes: each node is its own process (``python -m MODULE ARGS --ros-args -r
__ns:=NS -p use_sim_time:=... -p KEY:=VALUE``) in its own process group, with a
parent-death signal so that no node outlives a killed launcher; ``--compose`` runs
our nodes in one process on one EventsExecutor (the sim bridge keeps its own).
Readiness, seen by the launcher's own hidden node: a node is *up* once (1) it is in
the ROS graph as a new instance (its /rosout and /parameter_events publishers carry
endpoint GIDs that were not there when the process started, so the lingering graph
entry of a killed instance does not count) and (2) its first ``/diagnostics`` status after the start has arrived (status
names follow ``NODE: what``; the Diagnostics timer runs in the executor, so this
proves the constructor finished and the node spins). A node that publishes no such
status counts as up ``diagnostics_grace_s`` after (1), and the line says so. A node whose
module is not in this checkout is reported ("unavailable: module missing") and the
rest start. A node that dies is reported with its exit code (or signal) and the last
lines of its stderr; the others keep running (``--restart`` starts it again).

Self-play (``airli up --sim --self-play``): the same nodes again for the far robot
(iiwa_2, namespace ``/iiwa_2``, its own section of the topics file), and the bridge
told to take that robot's joint commands (``match_opponent:=external``); the launcher's
lines call those nodes ``iiwa_2/NAME``. With ``--compose`` each robot's nodes share a
process.

Ctrl-C (or SIGTERM): SIGINT to every node's process group, a wait of
``shutdown_timeout_s``, then SIGKILL; a second Ctrl-C kills at once. Health: one
line per ``status_period_s`` from ``/diagnostics`` (``airli up --status`` prints it
once for a graph that is already running). ``--record PATH`` records the profile's
bag topics (params/bags.yaml profiles, renamed to the profile's topics file).

Exit status: 0 when every configured node was present, came up and stopped cleanly;
1 when a node was missing, never came up, died or exited non-zero on shutdown; 2 when
the configuration was refused.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import importlib
import importlib.util
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from airli_ros.core.errors import AirliError, ConfigError
from airli_ros.core.params import from_mapping, load_yaml, param

__all__ = [
    "EXIT_OK",
    "EXIT_FAILED",
    "EXIT_REFUSED",
    "LauncherConfig",
    "ProfileConfig",
    "NodeLaunch",
    "GraphConfig",
    "load_graph",
    "resolve_nodes",
    "self_play_launches",
    "child_command",
    "compose_command",
    "record_topics",
    "compose_main",
    "add_arguments",
    "run",
]

EXIT_OK, EXIT_FAILED, EXIT_REFUSED = 0, 1, 2
DISCOVERY_RANGES = ("SYSTEM_DEFAULT", "LOCALHOST", "SUBNET", "OFF")
CLOCK_MODES = ("realtime", "lockstep", "fast")
PLACEHOLDERS = ("topics_file", "robot", "clock_mode", "task", "seed", "limits_file", "start_paused")
COMPOSE_FAILED = "AIRLI_COMPOSE_FAILED"
"""Marker a composed process prints on stdout for a node it could not build."""

_COMPOSE_MODULE = "airli_ros.jobs.up"  # this module, run as the composed process
_LEVELS = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}
_MESSAGE_CHARS = 60  # health line: characters of a status message shown

# Run in every child: die with the launcher (Linux parent-death signal), then run the
# node module as `python -m MODULE ARGS` would.
_CHILD_SHIM = """\
import ctypes, os, runpy, signal, sys
try:
    ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
except (OSError, AttributeError):
    pass
if os.getppid() != int(os.environ.get("AIRLI_UP_PID", os.getppid())):
    sys.exit(143)  # the launcher is already gone
module = sys.argv[1]
sys.argv = [module, *sys.argv[2:]]
runpy.run_module(module, run_name="__main__", alter_sys=True)
"""


# ------------------------------------------------------------------------- config
@dataclass(frozen=True)
class LauncherConfig:
    """Timings of the launcher (params/graph.yaml, section ``launcher``)."""

    ready_timeout_s: float = param(60.0, unit="s", lo=0.1, hi=3600.0,
                                   doc="a node not in the graph this long after its start fails")
    shutdown_timeout_s: float = param(5.0, unit="s", lo=0.1, hi=600.0,
                                      doc="SIGINT -> SIGKILL delay")
    poll_period_s: float = param(0.1, unit="s", lo=0.01, hi=5.0)
    status_period_s: float = param(5.0, unit="s", lo=0.0, hi=3600.0, doc="0: no health lines")
    diagnostics_stale_s: float = param(3.0, unit="s", lo=0.1, hi=3600.0)
    status_listen_s: float = param(2.5, unit="s", lo=0.1, hi=600.0)
    diagnostics_grace_s: float = param(5.0, unit="s", lo=0.0, hi=600.0,
                                       doc="in the graph but no diagnostics this long: up anyway")
    stderr_tail_lines: int = param(12, lo=0, hi=10000)
    restart_delay_s: float = param(1.0, unit="s", lo=0.0, hi=600.0)
    max_restarts: int = param(3, lo=0, hi=1000)


@dataclass(frozen=True)
class ProfileConfig:
    """One profile of the node set (params/graph.yaml, section ``profiles``)."""

    description: str = param("", doc="one line for humans")
    topics_file: str = param("topics_sim", doc="topics file of the profile")
    robot: str = param("iiwa_1", doc="section of the topics file")
    bridge: bool = param(False, doc="the sim bridge is part of the profile (the /clock source)")
    use_sim_time: bool = param(False, doc="nodes other than the clock source use /clock")
    discovery_range: str = param("LOCALHOST", choices=DISCOVERY_RANGES,
                                 doc="ROS_AUTOMATIC_DISCOVERY_RANGE of every process")
    domain_id: int = param(-1, lo=-1, hi=232, doc="ROS_DOMAIN_ID; -1 keeps the environment's")
    clock_mode: str = param("realtime", choices=CLOCK_MODES)
    task: str = param("match")
    seed: int = param(0, lo=0, hi=2**31 - 1)
    requires_confirmation: bool = param(False, doc="needs --limits and the confirmation flag")
    start_paused: bool = param(False, doc="passed to the nodes as start_paused")
    paused_node: str = param("", doc="node that must offer required_services")
    required_services: tuple[str, ...] = param((), doc="~/NAME Trigger services of paused_node")
    record_profiles: tuple[str, ...] = param((), doc="params/bags.yaml profiles for --record")


@dataclass(frozen=True)
class NodeLaunch:
    """One node, resolved for a profile.

    Attributes:
        name: the node's ROS name (the name it gives itself).
        module: Python module run as ``python -m``.
        namespace: ROS namespace (``""`` or ``/ns``).
        args: command-line options before ``--ros-args``.
        params: ROS parameters (name, value as YAML text).
        use_sim_time: run on ``/clock``.
        clock_source: publishes ``/clock`` (the sim bridge); ``--compose`` keeps it in a
            process of its own, as the robot it stands in for is.
        label: what the launcher's lines call it (default ``name``; the second robot's
            nodes of ``--self-play`` are ``iiwa_2/NAME``).
    """

    name: str
    module: str
    namespace: str
    args: tuple[str, ...]
    params: tuple[tuple[str, str], ...]
    use_sim_time: bool
    clock_source: bool = False
    label: str = ""

    def __post_init__(self) -> None:
        if not self.label:
            object.__setattr__(self, "label", self.name)

    @property
    def fq_name(self) -> str:
        """Fully qualified node name, e.g. ``/iiwa_1/mode_selector``."""
        return f"{self.namespace.rstrip('/')}/{self.name}"


@dataclass(frozen=True)
class GraphConfig:
    """The contents of params/graph.yaml (nodes kept as parsed YAML until resolved)."""

    path: str
    launcher: LauncherConfig
    profiles: Mapping[str, ProfileConfig]
    nodes: Mapping[str, Mapping[str, Any]]


def load_graph(file: str | Path = "graph") -> GraphConfig:
    """Load and check params/graph.yaml (or a given file).

    Raises:
        ConfigError: a section is missing, a key unknown, a value out of range.
    """
    data = load_yaml(file)
    stem = f"{Path(str(file)).stem}.yaml"
    launcher = from_mapping(LauncherConfig, data.get("launcher"), where=f"{stem}:launcher")
    raw_profiles = data.get("profiles")
    if not isinstance(raw_profiles, Mapping) or not raw_profiles:
        raise ConfigError(f"{stem}: 'profiles' must map profile names (sim, real) to settings")
    profiles = {str(k): from_mapping(ProfileConfig, v, where=f"{stem}:profiles.{k}")
                for k, v in raw_profiles.items()}
    raw_nodes = data.get("nodes")
    if not isinstance(raw_nodes, Mapping) or not raw_nodes:
        raise ConfigError(f"{stem}: 'nodes' must map node names to module and profiles")
    known = {"module", "namespace", "clock_source", "profiles"}
    for name, entry in raw_nodes.items():
        where = f"{stem}:nodes.{name}"
        if not isinstance(entry, Mapping):
            raise ConfigError(f"{where}: expected a mapping with module, namespace, profiles")
        unknown = sorted(set(entry) - known)
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; known: "
                              f"{', '.join(sorted(known))}")
        if not isinstance(entry.get("module"), str) or not entry["module"]:
            raise ConfigError(f"{where}.module: the Python module of the node is required")
        per_profile = entry.get("profiles") or {}
        if not isinstance(per_profile, Mapping):
            raise ConfigError(f"{where}.profiles: expected profile -> {{args, params}}")
        for prof, spec in per_profile.items():
            if prof not in profiles:
                raise ConfigError(f"{where}.profiles.{prof}: no such profile; known: "
                                  f"{', '.join(profiles)}")
            spec = spec or {}
            if not isinstance(spec, Mapping) or set(spec) - {"args", "params"}:
                raise ConfigError(f"{where}.profiles.{prof}: expected keys args (list) and "
                                  "params (mapping)")
            if not isinstance(spec.get("args", []), list):
                raise ConfigError(f"{where}.profiles.{prof}.args: expected a list")
            if not isinstance(spec.get("params", {}), Mapping):
                raise ConfigError(f"{where}.profiles.{prof}.params: expected a mapping")
    return GraphConfig(path=str(file), launcher=launcher, profiles=profiles,
                       nodes={str(k): v for k, v in raw_nodes.items()})


def _fill(text: Any, values: Mapping[str, str], where: str) -> str:
    try:
        return str(text).format_map(values)
    except (KeyError, IndexError, ValueError) as exc:
        raise ConfigError(f"{where}: placeholder {exc} unknown; use {{{'}, {'.join(PLACEHOLDERS)}}}"
                          ) from None


def _yaml_text(value: Any) -> str:
    """A parameter value as the YAML text rcl parses (``-p name:=TEXT``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    text = str(value)
    return text if text else "''"


def resolve_nodes(graph: GraphConfig, profile: str, values: Mapping[str, str]
                  ) -> list[NodeLaunch]:
    """The nodes of ``profile`` with placeholders filled in, in file order.

    Args:
        graph: the loaded graph file.
        profile: ``sim`` or ``real``.
        values: placeholder values (:data:`PLACEHOLDERS`).

    Raises:
        ConfigError: unknown profile or placeholder.
    """
    if profile not in graph.profiles:
        raise ConfigError(f"unknown profile {profile!r}; known: {', '.join(graph.profiles)}")
    prof = graph.profiles[profile]
    out = []
    for name, entry in graph.nodes.items():
        spec = (entry.get("profiles") or {}).get(profile, False)
        if spec is False:
            continue
        spec = spec or {}
        where = f"nodes.{name}.profiles.{profile}"
        clock_source = bool(entry.get("clock_source", False))
        namespace = _fill(entry.get("namespace", ""), values, f"nodes.{name}.namespace")
        if namespace and not namespace.startswith("/"):
            namespace = "/" + namespace
        args = tuple(_fill(a, values, f"{where}.args") for a in spec.get("args", []))
        params = tuple((str(k), _yaml_text(_fill(v, values, f"{where}.params.{k}")))
                       for k, v in (spec.get("params") or {}).items())
        out.append(NodeLaunch(name=name, module=str(entry["module"]), namespace=namespace,
                              args=args, params=params,
                              use_sim_time=prof.use_sim_time and not clock_source,
                              clock_source=clock_source))
    return out


_OTHER_ROBOT = {"iiwa_1": "iiwa_2", "iiwa_2": "iiwa_1"}  # the sim's two robots


def self_play_launches(graph: GraphConfig, profile: str, values: Mapping[str, str],
                       launches: Sequence[NodeLaunch]) -> list[NodeLaunch]:
    """``launches`` plus a second set of our nodes that plays the far robot (``--self-play``).

    The second set is the same nodes resolved for the other robot (its own namespace,
    topics-file section and TableHome frame), labelled ``ROBOT/NAME``; the clock source
    (the sim bridge) gets ``match_opponent:=external``, so that the far robot takes the
    second set's joint commands instead of being driven by the sim.

    Raises:
        ConfigError: the profile has no sim bridge, the task is not a match, or the
            topics file has no section for the other robot.
    """
    from airli_ros.core.topics import load_topics

    if not graph.profiles[profile].bridge:
        raise ConfigError(f"--self-play needs a profile with the sim bridge (--sim), not "
                          f"{profile}: the bridge runs both robots")
    if values["task"] != "match":
        raise ConfigError(f"--self-play plays a match; the {values['task']} task has the sim's own "
                          "opponent (leave --task out, or --task match)")
    robot = values["robot"]
    other = _OTHER_ROBOT.get(robot)
    if other is None:
        raise ConfigError(f"--self-play: robot {robot!r} is not one of the sim's "
                          f"({', '.join(_OTHER_ROBOT)})")
    load_topics(values["topics_file"], other)  # fail here, not in every node
    wanted = {n.name for n in launches if not n.clock_source}
    out = [dataclasses.replace(n, params=(*((k, v) for k, v in n.params if k != "match_opponent"),
                                          ("match_opponent", "external")))
           if n.clock_source else n for n in launches]
    out += [dataclasses.replace(n, label=f"{other}/{n.name}")
            for n in resolve_nodes(graph, profile, {**values, "robot": other})
            if not n.clock_source and n.name in wanted]
    return out


def child_command(launch: NodeLaunch, python: str = sys.executable) -> list[str]:
    """The command line of one node's process."""
    ros = ["--ros-args"]
    if launch.namespace.strip("/"):
        ros += ["-r", f"__ns:={launch.namespace}"]
    ros += ["-p", f"use_sim_time:={_yaml_text(launch.use_sim_time)}"]
    for key, value in launch.params:
        ros += ["-p", f"{key}:={value}"]
    return [python, "-c", _CHILD_SHIM, launch.module, *launch.args, *ros]


def compose_command(launches: Sequence[NodeLaunch], python: str = sys.executable) -> list[str]:
    """The command line of the one process that runs ``launches`` composed."""
    spec = [dataclasses.asdict(n) for n in launches]
    return [python, "-c", _CHILD_SHIM, _COMPOSE_MODULE, "--compose-child", json.dumps(spec)]


def record_topics(profile: ProfileConfig, topics_file: str, robot: str,
                  names: Sequence[str]) -> list[tuple[str, str]]:
    """The bag topics of ``names`` (params/bags.yaml profiles) in this profile's topic names.

    params/bags.yaml names topics as topics_sim.yaml does for iiwa_1; each is renamed to
    the same field of the profile's topics file (e.g. /iiwa_1/joint_states becomes
    /iiwa_front/joint_states on the real table).
    """
    from airli_ros.bags.record import profile_topics
    from airli_ros.core.topics import TopicsConfig, load_topics

    reference = load_topics("topics_sim", "iiwa_1")
    target = load_topics(topics_file, robot)
    rename = {}
    for f in dataclasses.fields(TopicsConfig):
        ref = getattr(reference, f.name)
        if isinstance(ref, str) and ref.startswith("/"):
            rename[ref] = getattr(target, f.name)
    return [(rename.get(t, t), ty) for t, ty in profile_topics(list(names))]


# --------------------------------------------------------------------- processes
class _Printer:
    """Line-atomic output shared by the launcher and the child readers."""

    def __init__(self, stream: IO[str], quiet: bool) -> None:
        self._stream = stream
        self._lock = threading.Lock()
        self.quiet = quiet
        self._broken = False

    def _write(self, text: str) -> None:
        if self._broken:
            return
        try:
            self._stream.write(text)
            self._stream.flush()
        except (OSError, ValueError):  # reader gone (`airli up | head`): keep the nodes running
            self._broken = True

    def say(self, text: str) -> None:
        with self._lock:
            self._write("".join(f"airli up: {line}\n" for line in text.splitlines() or [""]))

    def child(self, label: str, line: str) -> None:
        if self.quiet:
            return
        with self._lock:
            self._write(f"[{label}] {line}\n")


def _signal_text(rc: int) -> str:
    if rc < 0:
        try:
            return f"exit code {rc} (killed by {signal.Signals(-rc).name})"
        except ValueError:
            return f"exit code {rc} (killed by signal {-rc})"
    return f"exit code {rc}"


@dataclass
class _Proc:
    """One child process: one node, or every node when composed."""

    label: str
    launches: list[NodeLaunch]
    argv: list[str]
    tail_lines: int
    popen: subprocess.Popen[str] | None = None
    started_at: float = 0.0
    up_at: dict[str, float] = field(default_factory=dict)
    in_graph_at: dict[str, float] = field(default_factory=dict)
    old_gids: dict[str, set[str]] = field(default_factory=dict)
    late_reported: bool = False
    stderr_tail: collections.deque[str] = field(default_factory=collections.deque)
    stdout_tail: collections.deque[str] = field(default_factory=collections.deque)
    readers: list[threading.Thread] = field(default_factory=list)
    compose_failures: dict[str, str] = field(default_factory=dict)
    restarts: int = 0
    restart_at: float | None = None
    failures: int = 0
    exit_code: int | None = None

    @property
    def pid(self) -> int:
        return self.popen.pid if self.popen is not None else -1

    def running(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    def start(self, env: Mapping[str, str], printer: _Printer) -> None:
        self.stderr_tail = collections.deque(maxlen=max(self.tail_lines, 1))
        self.stdout_tail = collections.deque(maxlen=max(self.tail_lines, 1))
        self.up_at = {}
        self.in_graph_at = {}
        self.late_reported = False
        self.exit_code = None
        self.started_at = time.monotonic()
        self.popen = subprocess.Popen(
            self.argv, env=dict(env), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True, errors="replace", bufsize=1,
            start_new_session=True,
        )
        out, err = self.popen.stdout, self.popen.stderr
        if out is None or err is None:
            raise AirliError(f"{self.label}: no pipes to the child process")
        self.readers = [
            threading.Thread(target=self._read, args=(out, self.stdout_tail, printer),
                             daemon=True, name=f"up-{self.label}-out"),
            threading.Thread(target=self._read, args=(err, self.stderr_tail, printer),
                             daemon=True, name=f"up-{self.label}-err"),
        ]
        for t in self.readers:
            t.start()

    def _read(self, pipe: IO[str], tail: collections.deque[str], printer: _Printer) -> None:
        try:
            for raw in iter(pipe.readline, ""):
                line = raw.rstrip("\n")
                if line.startswith(COMPOSE_FAILED):
                    name, _, why = line[len(COMPOSE_FAILED):].strip().partition(":")
                    self.compose_failures[name.strip()] = why.strip()
                tail.append(line)
                printer.child(self.label, line)
        except (OSError, ValueError):
            pass
        finally:
            pipe.close()

    def signal_group(self, sig: int) -> None:
        if self.popen is None or self.popen.poll() is not None:
            return
        try:
            os.killpg(self.popen.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def join_readers(self, timeout_s: float) -> None:
        for t in self.readers:
            t.join(timeout_s)

    def last_error_lines(self) -> tuple[str, list[str]]:
        """("stderr" or "output", its last lines): stdout when nothing came on stderr."""
        which, lines = ("stderr", list(self.stderr_tail)) if self.stderr_tail else (
            "output", list(self.stdout_tail))
        return which, (lines[-self.tail_lines:] if self.tail_lines else [])


# ------------------------------------------------------------------------ health
class _Health:
    """Latest /diagnostics status per name, summarised per node."""

    def __init__(self, node: Any) -> None:
        from diagnostic_msgs.msg import DiagnosticArray

        from airli_ros.nodes.common import DIAGNOSTICS_TOPIC, QOS_DIAGNOSTICS

        self._lock = threading.Lock()
        self._latest: dict[str, tuple[float, int, str]] = {}
        node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics,
                                 QOS_DIAGNOSTICS)

    def _on_diagnostics(self, msg: Any) -> None:
        try:
            now = time.monotonic()
            with self._lock:
                for status in msg.status:
                    level = status.level
                    level = level[0] if isinstance(level, (bytes, bytearray)) else int(level)
                    self._latest[str(status.name)] = (now, int(level), str(status.message))
        except Exception:  # noqa: BLE001 -- a callback must not raise; a bad message is skipped
            pass

    def last_seen(self, launch: NodeLaunch) -> float:
        """Monotonic receive time of the node's latest status (-inf when none)."""
        keys = {launch.fq_name.strip("/"), launch.name}
        times = [t for name, (t, _, _) in self.statuses().items() if self.owner(name) in keys]
        return max(times, default=-float("inf"))

    def statuses(self) -> dict[str, tuple[float, int, str]]:
        with self._lock:
            return dict(self._latest)

    @staticmethod
    def owner(status_name: str) -> str:
        """The node part of a status name.

        ``"/iiwa_1/mode_selector: modes"`` gives ``iiwa_1/mode_selector``.
        """
        return status_name.split(":", 1)[0].strip().strip("/")

    def node_summary(self, launch: NodeLaunch, stale_s: float) -> tuple[str, str]:
        """(level word, message) of the node's statuses: the worst one, or ``-`` when none."""
        keys = {launch.fq_name.strip("/"), launch.name}
        now = time.monotonic()
        found = [(t, lvl, m) for name, (t, lvl, m) in self.statuses().items()
                 if self.owner(name) in keys]
        if not found:
            return "-", ""
        age = now - max(t for t, _, _ in found)
        if age > stale_s:
            return "STALE", f"no diagnostics for {age:.1f} s"
        worst = max(found, key=lambda x: x[1])
        return _LEVELS.get(worst[1], str(worst[1])), worst[2]


def _health_line(health: _Health, launches: Sequence[NodeLaunch], stale_s: float,
                 down: frozenset[str] = frozenset()) -> str:
    parts = []
    for n in launches:
        if n.label in down:
            parts.append(f"{n.label} DOWN")
            continue
        word, message = health.node_summary(n, stale_s)
        text = f"{n.label} {word}"
        if word not in ("OK", "-") and message:
            text += f" ({message[:_MESSAGE_CHARS]})"
        parts.append(text)
    return "health: " + " | ".join(parts)


# ---------------------------------------------------------------------- launcher
_NEVER_UP = "never came up"
_ENTITY_TOPICS = ("/rosout", "/parameter_events")  # every rclpy node publishes on these


def _node_gids(node: Any, launch: NodeLaunch) -> set[str]:
    """Endpoint GIDs of the node's /rosout and /parameter_events publishers in the graph.

    A restarted node has new GIDs, while the graph may still list the dead instance for a
    while (until DDS notices), so readiness waits for a GID that was not there at start.
    """
    gids = set()
    ns = launch.namespace.rstrip("/")
    for topic in _ENTITY_TOPICS:
        try:
            infos = node.get_publishers_info_by_topic(topic)
        except Exception:  # noqa: BLE001 -- graph queries may fail during shutdown
            continue
        for info in infos:
            if info.node_name == launch.name and info.node_namespace.rstrip("/") == ns:
                gids.add(bytes(info.endpoint_gid).hex())
    return gids


@dataclass
class _Options:
    """What the command line asked for, resolved."""

    profile_name: str
    profile: ProfileConfig
    launcher: LauncherConfig
    launches: list[NodeLaunch]
    topics_file: str
    robot: str
    compose: bool
    restart: bool
    record: str | None
    record_profiles: tuple[str, ...]
    status_period_s: float
    duration_s: float | None
    quiet: bool


class _Launcher:
    """Starts, watches and stops the node set (see the module docstring)."""

    def __init__(self, opts: _Options, printer: _Printer) -> None:
        self.o = opts
        self.p = printer
        self.signals = 0
        self.procs: list[_Proc] = []
        self.missing: list[NodeLaunch] = []
        self.failed: dict[str, str] = {}
        self.refused = ""
        self.all_up_reported = False
        self.paused_checked = not opts.profile.requires_confirmation
        self.env = self._child_env()

    # ------------------------------------------------------------------ set-up
    def _child_env(self) -> dict[str, str]:
        env = dict(os.environ)
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = self.o.profile.discovery_range
        if self.o.profile.domain_id >= 0:
            env["ROS_DOMAIN_ID"] = str(self.o.profile.domain_id)
        env.setdefault("OMP_NUM_THREADS", "1")
        env.setdefault("MKL_NUM_THREADS", "1")
        env["PYTHONUNBUFFERED"] = "1"
        env["RCUTILS_COLORIZED_OUTPUT"] = "0"
        env["RCUTILS_LOGGING_BUFFERED_STREAM"] = "1"
        env["AIRLI_UP_PID"] = str(os.getpid())
        return env

    def on_signal(self, signum: int) -> None:
        self.signals += 1

    def _split_available(self) -> list[NodeLaunch]:
        available = []
        for n in self.o.launches:
            try:
                found = importlib.util.find_spec(n.module) is not None
            except (ImportError, ValueError):
                found = False
            if found:
                available.append(n)
            else:
                self.missing.append(n)
                self.p.say(f"node {n.label} unavailable: module missing ({n.module})")
        return available

    def _make_procs(self, available: list[NodeLaunch]) -> None:
        tail = self.o.launcher.stderr_tail_lines
        if self.o.compose and available:
            # each robot's nodes share one process; the clock source (the sim bridge, which
            # stands in for the robots and the tracker) keeps its own
            own = [n for n in available if n.clock_source]
            self.procs = [_Proc(n.label, [n], child_command(n), tail) for n in own]
            groups: dict[str, list[NodeLaunch]] = {}
            for n in available:
                if not n.clock_source:
                    groups.setdefault(n.namespace, []).append(n)
            for k, (ns, ours) in enumerate(groups.items()):
                label = "composed" if k == 0 else f"composed {ns.strip('/')}"
                self.procs.append(_Proc(label, ours, compose_command(ours), tail))
        else:
            self.procs = [_Proc(n.label, [n], child_command(n), tail) for n in available]

    def _start(self, proc: _Proc, node: Any) -> None:
        proc.old_gids = {n.label: _node_gids(node, n) for n in proc.launches}
        proc.start(self.env, self.p)
        names = ", ".join(n.label for n in proc.launches)
        shown = " ".join(proc.argv[3:]) if len(proc.argv) > 3 else ""
        if proc.label.startswith("composed"):
            shown = f"{len(proc.launches)} nodes in one process"
        self.p.say(f"starting {names} (pid {proc.pid}): {shown}")

    # -------------------------------------------------------------------- loop
    def _check_up(self, node: Any, health: _Health) -> None:
        """Readiness: in the graph as a new instance, then its first diagnostics (or a grace)."""
        now = time.monotonic()
        grace = self.o.launcher.diagnostics_grace_s
        for proc in self.procs:
            if not proc.running():
                continue
            for n in proc.launches:
                if n.label in proc.up_at:
                    continue
                if n.label not in proc.in_graph_at:
                    if _node_gids(node, n) - proc.old_gids.get(n.label, set()):
                        proc.in_graph_at[n.label] = now
                    else:
                        continue
                spinning = health.last_seen(n) > proc.started_at
                if spinning or now - proc.in_graph_at[n.label] >= grace:
                    proc.up_at[n.label] = now
                    if self.failed.get(n.label) == _NEVER_UP:
                        del self.failed[n.label]
                    how = "" if spinning else (f"; in the ROS graph, but no diagnostics named "
                                               f"'{n.label}: ...' within {grace:g} s")
                    self.p.say(f"node {n.label} up (pid {proc.pid}, "
                               f"{now - proc.started_at:.1f} s{how})")
            for name, why in list(proc.compose_failures.items()):
                if name not in self.failed:
                    self.failed[name] = f"could not be built: {why}"
                    self.p.say(f"node {name} FAILED in the composed process: {why}")
            waiting = [n.label for n in proc.launches
                       if n.label not in proc.up_at and n.label not in proc.compose_failures]
            if (waiting and not proc.late_reported
                    and now - proc.started_at > self.o.launcher.ready_timeout_s):
                proc.late_reported = True
                for name in waiting:
                    self.failed[name] = _NEVER_UP
                self.p.say(f"node(s) {', '.join(waiting)} not up "
                           f"{self.o.launcher.ready_timeout_s:g} s after the start "
                           f"(pid {proc.pid}, still running): counted as failed unless they "
                           "come up")

    def _check_exits(self) -> None:
        now = time.monotonic()
        for proc in self.procs:
            if proc.popen is None or proc.exit_code is not None:
                continue
            rc = proc.popen.poll()
            if rc is None:
                continue
            proc.exit_code = rc
            proc.failures += 1
            proc.join_readers(0.5)
            names = ", ".join(n.label for n in proc.launches)
            for n in proc.launches:
                self.failed[n.label] = _signal_text(rc)
            which, lines = proc.last_error_lines()
            head = (f"node {names} FAILED: {_signal_text(rc)}, {now - proc.started_at:.1f} s "
                    f"after its start (pid {proc.pid})")
            head += f"; last {which} lines:" if lines else "; no output"
            self.p.say("\n".join([head, *[f"  | {line}" for line in lines]]))
            if self.o.restart and proc.restarts < self.o.launcher.max_restarts:
                proc.restart_at = now + self.o.launcher.restart_delay_s
                self.p.say(f"restarting {names} in {self.o.launcher.restart_delay_s:g} s "
                           f"({proc.restarts + 1}/{self.o.launcher.max_restarts})")

    def _do_restarts(self, node: Any) -> None:
        now = time.monotonic()
        for proc in self.procs:
            if proc.restart_at is not None and now >= proc.restart_at:
                proc.restart_at = None
                proc.restarts += 1
                self._start(proc, node)

    def _all_up(self) -> bool:
        """Every node is up, or has failed (died, or could not be composed)."""
        return all(n.label in p.up_at or n.label in p.compose_failures or p.exit_code is not None
                   for p in self.procs for n in p.launches)

    def _on_all_up(self, node: Any, t0: float) -> Any:
        """Once every started node is up: report, check the safety rules, start recording."""
        self.all_up_reported = True
        ups = sum(len(p.up_at) for p in self.procs)
        text = f"{ups} node(s) up in {time.monotonic() - t0:.1f} s"
        if self.missing:
            text += f"; unavailable: {', '.join(n.label for n in self.missing)}"
        self.p.say(text)
        self._report_services(node)
        self._check_command_publishers(node)
        if self.o.record and not self.refused:
            return self._start_recorder(node)
        return None

    def _node_services(self, node: Any, launch: NodeLaunch) -> list[tuple[str, str]]:
        try:
            found = node.get_service_names_and_types_by_node(launch.name, launch.namespace or "/")
        except Exception:  # noqa: BLE001 -- the node may have gone in between
            return []
        return [(s, t[0]) for s, t in found
                if t and not t[0].startswith(("rcl_interfaces/", "type_description_interfaces/"))
                and "/_" not in s]

    def _report_services(self, node: Any) -> None:
        for p in self.procs:
            for n in p.launches:
                services = self._node_services(node, n)
                if services:
                    self.p.say(f"services of {n.label}: "
                               + ", ".join(f"{s} [{t}]" for s, t in sorted(services))
                               + "  (call: airli topics call NAME)")

    def _check_command_publishers(self, node: Any) -> None:
        from airli_ros.core.topics import load_topics

        topic = load_topics(self.o.topics_file, self.o.robot).joint_command
        pubs = [f"{i.node_namespace.rstrip('/')}/{i.node_name}"
                for i in node.get_publishers_info_by_topic(topic)]
        if len(pubs) > 1:
            self.p.say(f"WARNING: joint command {topic} has {len(pubs)} publishers "
                       f"({', '.join(pubs)}); exactly one node may command the arm")
            if self.o.profile.requires_confirmation:
                self.refused = f"{len(pubs)} publishers of the joint command {topic}"

    def _paused_node_up(self) -> bool:
        """The node that must hold the arm is up, or is not part of this run."""
        name = self.o.profile.paused_node
        procs = [p for p in self.procs if any(n.name == name for n in p.launches)]
        return not procs or any(name in p.up_at for p in procs)

    def _check_paused_node(self, node: Any) -> None:
        name = self.o.profile.paused_node
        launch = next((n for p in self.procs for n in p.launches if n.name == name), None)
        if launch is None:
            self.p.say(f"no {name} node is running: nothing commands the arm")
            return
        # the services exist once the node is up (constructed); allow for their discovery
        deadline = time.monotonic() + self.o.launcher.diagnostics_grace_s
        while True:
            offered = {s for s, _ in self._node_services(node, launch)}
            want = {f"{launch.fq_name}/{s}" for s in self.o.profile.required_services}
            if want <= offered or time.monotonic() >= deadline or self.signals:
                break
            time.sleep(self.o.launcher.poll_period_s)
        lacking = sorted(want - offered)
        if lacking:
            self.refused = (f"{name} offers no {', '.join(lacking)}: it cannot hold the arm "
                            "paused until a start call")
            return
        self.p.say(f"the arm is held by {name} (started paused). Play: airli topics call "
                   f"{launch.fq_name}/start   Brake: airli topics call {launch.fq_name}/stop")

    def _start_recorder(self, node: Any) -> Any:
        from airli_ros.bags.record import BagRecorder

        topics = record_topics(self.o.profile, self.o.topics_file, self.o.robot,
                               self.o.record_profiles)
        try:
            recorder = BagRecorder(node, self.o.record, topics)
        except AirliError as exc:
            self.p.say(f"recording not started: {exc}")
            self.failed["recorder"] = str(exc)
            return None
        self.p.say(f"recording {len(topics)} topics to {recorder.path}")
        return recorder

    def run(self) -> int:
        from airli_ros.jobs.topics import ros_session

        o = self.o
        prof = o.profile
        self.p.say(f"profile {o.profile_name} ({prof.description}); topics {o.topics_file} "
                   f"({o.robot}); ROS_DOMAIN_ID {self.env.get('ROS_DOMAIN_ID', '0')}, discovery "
                   f"{prof.discovery_range}{'; composed' if o.compose else ''}"
                   f"{'; self-play' if any(n.label != n.name for n in o.launches) else ''}")
        available = self._split_available()
        self._make_procs(available)
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = self.env["ROS_AUTOMATIC_DISCOVERY_RANGE"]
        if "ROS_DOMAIN_ID" in self.env:
            os.environ["ROS_DOMAIN_ID"] = self.env["ROS_DOMAIN_ID"]
        recorder = None
        use_sim_time = prof.use_sim_time and o.record is not None
        session = ros_session("airli_up", use_sim_time=use_sim_time, on_signal=self.on_signal)
        with session as (node, _):
            health = _Health(node)
            t0 = time.monotonic()
            for proc in self.procs:
                self._start(proc, node)
            if not self.procs:
                self.p.say("no node to start")
            next_status = t0 + o.status_period_s
            while not self.signals and not self.refused:
                now = time.monotonic()
                if o.duration_s is not None and now - t0 >= o.duration_s:
                    self.p.say(f"duration of {o.duration_s:g} s reached")
                    break
                self._check_exits()
                self._do_restarts(node)
                self._check_up(node, health)
                if not self.paused_checked and self._paused_node_up():
                    self.paused_checked = True
                    self._check_paused_node(node)
                if not self.all_up_reported and self.procs and self._all_up():
                    recorder = self._on_all_up(node, t0)
                some_up = any(p.up_at for p in self.procs)
                if o.status_period_s > 0 and now >= next_status and some_up:
                    next_status = now + o.status_period_s
                    down = frozenset(n.label for p in self.procs for n in p.launches
                                     if not p.running() or n.label in p.compose_failures)
                    self.p.say(_health_line(health, [n for p in self.procs for n in p.launches],
                                            o.launcher.diagnostics_stale_s, down))
                if all(p.exit_code is not None and p.restart_at is None for p in self.procs):
                    if self.procs:
                        self.p.say("every node has exited")
                    break
                time.sleep(o.launcher.poll_period_s)
            if self.refused:
                self.p.say(f"REFUSED: {self.refused}; stopping the node set")
            self._shutdown()
            if recorder is not None:
                try:
                    path = recorder.stop()
                    self.p.say(f"bag written: {path} ({recorder.writer.message_count} messages)")
                except AirliError as exc:
                    self.p.say(f"bag not closed cleanly: {exc}")
        return self._summary()

    # ---------------------------------------------------------------- shutdown
    def _shutdown(self) -> None:
        running = [p for p in self.procs if p.running()]
        for p in self.procs:
            p.restart_at = None
        if running:
            self.p.say(f"stopping {len(running)} process(es) (SIGINT)")
        stop_at = {id(p): time.monotonic() for p in running}
        for p in running:
            p.signal_group(signal.SIGINT)
        signals_at_start = self.signals
        deadline = time.monotonic() + self.o.launcher.shutdown_timeout_s
        while any(p.running() for p in running):
            if time.monotonic() >= deadline or self.signals > signals_at_start:
                break
            time.sleep(self.o.launcher.poll_period_s)
        for p in running:
            if p.running():
                self.p.say(f"{p.label} did not stop within {self.o.launcher.shutdown_timeout_s:g} s"
                           " (or a second Ctrl-C): SIGKILL")
                p.signal_group(signal.SIGKILL)
        for p in running:
            if p.popen is None:
                continue
            try:
                rc = p.popen.wait(timeout=self.o.launcher.shutdown_timeout_s)
            except subprocess.TimeoutExpired:
                rc = -int(signal.SIGKILL)
            p.exit_code = rc
            p.join_readers(1.0)
            took = time.monotonic() - stop_at[id(p)]
            names = ", ".join(n.label for n in p.launches)
            if rc == 0:
                self.p.say(f"{names} stopped ({_signal_text(rc)}, {took:.1f} s)")
            else:
                which, lines = p.last_error_lines()
                self.p.say("\n".join([f"{names} stopped with {_signal_text(rc)} ({took:.1f} s)"
                                      + (f"; last {which} lines:" if lines else ""),
                                      *[f"  | {line}" for line in lines]]))
                for n in p.launches:
                    self.failed.setdefault(n.label, f"{_signal_text(rc)} on shutdown")
        for p in self.procs:  # processes that had died before: reap their group too
            p.signal_group(signal.SIGKILL)

    def _summary(self) -> int:
        if self.refused:
            return EXIT_REFUSED
        for p in self.procs:
            for n in p.launches:
                if n.label not in p.up_at and n.label not in self.failed and p.failures == 0:
                    self.failed[n.label] = _NEVER_UP
        problems = []
        if self.missing:
            names = ", ".join(n.label for n in self.missing)
            problems.append(f"{len(self.missing)} unavailable ({names})")
        if self.failed:
            problems.append(f"{len(self.failed)} failed ("
                            + ", ".join(f"{k}: {v}" for k, v in self.failed.items()) + ")")
        if problems:
            self.p.say("done: " + "; ".join(problems))
            return EXIT_FAILED
        self.p.say("done: every node stopped cleanly")
        return EXIT_OK


# -------------------------------------------------------------------- compose child
class _NotComposable(Exception):
    """A node module cannot be composed (its main does not go through run_node)."""


def _collect_factory(module_name: str, args: Sequence[str]) -> Callable[[], Any]:
    """Run the module's ``main(args)`` with ``run_node`` intercepted; return its node factory."""
    import rclpy

    from airli_ros.nodes import common

    module = importlib.import_module(module_name)
    main = getattr(module, "main", None)
    if not callable(main):
        raise _NotComposable(f"{module_name} has no main(args)")
    collected: list[Callable[[], Any]] = []

    def collector(node_factory: Callable[[], Any], argv: Sequence[str] | None = None) -> int:
        collected.append(node_factory)
        return 0

    def no_init(*_: Any, **__: Any) -> None:
        raise _NotComposable(f"{module_name}.main() initialises rclpy itself instead of "
                             "calling airli_ros.nodes.common.run_node")

    saved_common, saved_init = common.run_node, rclpy.init
    saved_module = getattr(module, "run_node", None)
    common.run_node, rclpy.init = collector, no_init  # type: ignore[assignment]
    if saved_module is not None:
        module.run_node = collector  # type: ignore[attr-defined]
    try:
        rc = main(list(args))
    except SystemExit as exc:
        rc = exc.code
    finally:
        common.run_node, rclpy.init = saved_common, saved_init  # type: ignore[assignment]
        if saved_module is not None:
            module.run_node = saved_module  # type: ignore[attr-defined]
    if not collected:
        raise _NotComposable(f"{module_name}.main() returned {rc!r} without starting a node")
    return collected[0]


def compose_main(argv: Sequence[str]) -> int:
    """Entry of the composed process: every node of the spec on one EventsExecutor.

    Args:
        argv: ``["--compose-child", JSON]`` where JSON lists :class:`NodeLaunch` fields.

    Returns:
        0 when the spin ended cleanly (nodes that could not be built were reported on
        stdout with :data:`COMPOSE_FAILED`), 1 when no node could be built.
    """
    import yaml
    from rclpy.node import Node

    from airli_ros.nodes.common import signal_stopped_rclpy, spin_nodes

    if len(argv) != 2 or argv[0] != "--compose-child":
        print("usage: python -m airli_ros.jobs.up --compose-child JSON", file=sys.stderr)
        return 2
    launches = [NodeLaunch(**{**d, "args": tuple(d["args"]),
                              "params": tuple(tuple(kv) for kv in d["params"])})
                for d in json.loads(argv[1])]
    def fail(name: str, why: str) -> None:
        print(f"{COMPOSE_FAILED} {name}: {why}", flush=True)

    factories: list[tuple[NodeLaunch, Callable[[], Any]]] = []
    for n in launches:
        try:
            factories.append((n, _collect_factory(n.module, n.args)))
        except Exception as exc:  # noqa: BLE001 -- report the node, compose the others
            fail(n.label, f"{type(exc).__name__}: {exc}")
    params = {n.fq_name: {"ros__parameters": {"use_sim_time": n.use_sim_time,
                                              **{k: (yaml.safe_load(v) if v != "''" else "")
                                                 for k, v in n.params}}}
              for n, _ in factories}
    with tempfile.NamedTemporaryFile("w", suffix=".yaml", prefix="airli_compose_",
                                     delete=False) as fh:
        yaml.safe_dump(params, fh)
        params_file = fh.name
    ros_args = ["--ros-args", "--params-file", params_file]
    for n, _ in factories:
        if n.namespace.strip("/"):
            ros_args += ["-r", f"{n.name}:__ns:={n.namespace}"]
    # as each node's own process does (airli_ros.nodes.common.run_node): Ctrl-C / SIGTERM
    # ends the spin after the running callback, and only then is the context shut down
    try:
        with signal_stopped_rclpy(["airli-compose", *ros_args]) as (stop, nodes):
            for n, factory in factories:
                try:
                    built = factory()
                except Exception as exc:  # noqa: BLE001 -- report the node, run the others
                    fail(n.label, f"{type(exc).__name__}: {exc}")
                    continue
                nodes += [built] if isinstance(built, Node) else list(built)
            if not nodes:
                return 1
            spin_nodes(nodes, stop)
    finally:
        os.unlink(params_file)
    return 0


# ------------------------------------------------------------------------ status
def _status_once(opts: _Options, printer: _Printer) -> int:
    """Listen to /diagnostics of a running graph for a while and print one table."""
    from airli_ros.jobs.topics import ros_session

    with ros_session("airli_up_status") as (node, stop):
        health = _Health(node)
        stop.wait(opts.launcher.status_listen_s)
        names = {f"{ns.rstrip('/')}/{n}" for n, ns in node.get_node_names_and_namespaces()}
        statuses = health.statuses()
    bad = 0
    for n in opts.launches:
        word, message = health.node_summary(n, opts.launcher.diagnostics_stale_s)
        in_graph = "in graph" if n.fq_name in names else "NOT in graph"
        bad += word != "OK"
        printer.say(f"{n.label:<16} {in_graph:<13} {word:<5} {message}")
    known = {k for n in opts.launches for k in (n.fq_name.strip("/"), n.name)}
    for name, (_, level, message) in sorted(statuses.items()):
        if _Health.owner(name) not in known:
            printer.say(f"{name:<30} {_LEVELS.get(level, level)} {message} (not in the profile)")
    return EXIT_OK if bad == 0 else EXIT_FAILED


# ---------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``airli up``."""
    which = p.add_mutually_exclusive_group()
    which.add_argument("--sim", action="store_const", const="sim", dest="profile",
                       help="the sim profile (default): bridge + nodes on sim time")
    which.add_argument("--real", action="store_const", const="real", dest="profile",
                       help="the real table: no bridge; needs --limits and the confirmation flag")
    p.add_argument("--graph", default="graph", metavar="FILE",
                   help="node set file (default params/graph.yaml)")
    p.add_argument("--topics", metavar="FILE", help="topics file (default: the profile's)")
    p.add_argument("--robot", help="robot section of the topics file (default iiwa_1)")
    p.add_argument("--clock-mode", choices=CLOCK_MODES, help="sim: the bridge's clock mode")
    p.add_argument("--task", help="sim: the bridge's first task (hit, defend, prepare, match)")
    p.add_argument("--seed", type=int, help="sim: the first episode's seed")
    p.add_argument("--limits", metavar="FILE",
                   help="real: the robot's limits file (keys of params/robot.yaml)")
    p.add_argument("--i-understand-this-moves-the-robot", action="store_true",
                   dest="confirm_real", help="real: confirm that this commands the robot arm")
    p.add_argument("--compose", action="store_true",
                   help="run our nodes in one process on one executor (the sim bridge keeps "
                        "its own)")
    p.add_argument("--only", metavar="NAMES", help="start only these nodes (comma separated)")
    p.add_argument("--self-play", action="store_true",
                   help="sim match: a second set of our nodes plays the far robot (iiwa_2, in "
                        "its own namespace) instead of the bridge's baseline agent")
    p.add_argument("--restart", action="store_true", help="start a node again when it dies")
    p.add_argument("--record", metavar="PATH", help="record the profile's bag topics to PATH")
    p.add_argument("--record-profiles", metavar="NAMES",
                   help="params/bags.yaml profiles to record (default: the profile's)")
    p.add_argument("--status", action="store_true",
                   help="print the health of an already running node set once, then exit")
    p.add_argument("--status-every", type=float, metavar="S",
                   help="[s] health line period (default 5; 0: none)")
    p.add_argument("--duration", type=float, metavar="S", help="[s] stop after S seconds")
    p.add_argument("--quiet", action="store_true", help="do not echo the nodes' output")


def _existing_path(value: str) -> str:
    """An absolute path when ``value`` names an existing file, else ``value`` (a params stem)."""
    path = Path(value)
    return str(path.resolve()) if path.exists() else value


def _resolve_options(args: argparse.Namespace) -> _Options:
    from airli_ros.core.geometry import load_robot
    from airli_ros.core.topics import load_topics

    graph = load_graph(_existing_path(args.graph))
    name = args.profile or "sim"
    if name not in graph.profiles:
        raise ConfigError(f"{graph.path}: no profile {name!r}; known: {', '.join(graph.profiles)}")
    prof = graph.profiles[name]
    if prof.requires_confirmation and not args.status:
        problems = []
        if not args.confirm_real:
            problems.append("--i-understand-this-moves-the-robot is required: this profile "
                            "commands the real robot arm")
        if not args.limits:
            problems.append("--limits FILE is required: the robot's limits file (the keys of "
                            "params/robot.yaml), validated before anything starts")
        else:
            try:
                load_robot(_existing_path(args.limits))
            except ConfigError as exc:
                problems.append(f"--limits {args.limits} is not a valid robot limits file: {exc}")
        if problems:
            raise ConfigError(f"refusing to start the {name} profile:\n  - "
                              + "\n  - ".join(problems))
    topics_file = _existing_path(args.topics) if args.topics else prof.topics_file
    robot = args.robot or prof.robot
    load_topics(topics_file, robot)  # fail here, not in every node
    values = {
        "topics_file": topics_file, "robot": robot,
        "clock_mode": args.clock_mode or prof.clock_mode,
        "task": args.task or prof.task,
        "seed": str(prof.seed if args.seed is None else args.seed),
        "limits_file": _existing_path(args.limits) if args.limits else "",
        "start_paused": _yaml_text(prof.start_paused),
    }
    launches = resolve_nodes(graph, name, values)
    if args.only:
        wanted = [s.strip() for s in args.only.split(",") if s.strip()]
        unknown = sorted(set(wanted) - {n.name for n in launches})
        if unknown:
            raise ConfigError(f"--only: no node(s) {', '.join(unknown)} in profile {name}; "
                              f"known: {', '.join(n.name for n in launches)}")
        launches = [n for n in launches if n.name in wanted]
    if args.self_play:
        launches = self_play_launches(graph, name, values, launches)
    record_profiles = (tuple(s.strip() for s in args.record_profiles.split(",") if s.strip())
                       if args.record_profiles else prof.record_profiles)
    if args.record:
        from airli_ros.bags.record import bag_file_path

        if Path(args.record).exists() or bag_file_path(args.record).exists():
            raise ConfigError(f"--record {args.record}: already exists; choose another path")
        record_topics(prof, topics_file, robot, record_profiles)  # validates the profiles
    if args.status_every is not None and args.status_every < 0:
        raise ConfigError("--status-every must be >= 0")
    if args.duration is not None and args.duration <= 0:
        raise ConfigError("--duration must be > 0")
    return _Options(
        profile_name=name, profile=prof, launcher=graph.launcher, launches=launches,
        topics_file=topics_file, robot=robot, compose=args.compose, restart=args.restart,
        record=args.record, record_profiles=record_profiles,
        status_period_s=(graph.launcher.status_period_s if args.status_every is None
                         else args.status_every),
        duration_s=args.duration, quiet=args.quiet,
    )


def run(args: argparse.Namespace) -> int:
    """Run ``airli up``; see the module docstring for the exit status."""
    opts = _resolve_options(args)
    printer = _Printer(sys.stdout, opts.quiet)
    if args.status:
        return _status_once(opts, printer)
    return _Launcher(opts, printer).run()


if __name__ == "__main__":
    sys.exit(compose_main(sys.argv[1:]))
