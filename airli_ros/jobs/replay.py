"""Replay a bag through a fresh node graph in one process, in lockstep; check its outputs.

``airli replay BAG [--check] [--out PATH] [--until S] [--tolerances FILE]
[-p NODE.PARAM:=VALUE ...]``

The graph is the node set of ``airli up`` (params/graph.yaml, profile ``sim``, the clock
source left out), built in this process from each node's ``main()`` as ``airli up
--compose`` builds it, every node with ``use_sim_time``, all on one
:class:`LockstepExecutor`. A player node publishes the bag's inputs (params/bags.yaml
``replay_inputs``: /clock, joint states, mocap TF and poses, game status) one step at a
time (a step is one recorded /clock value and what arrived while the clock showed it;
:class:`airli_ros.bags.BagPlayer`), and after each step the executor *settles* the
graph. The graph's outputs (``check_outputs``: puck state and prediction, mode,
contact plan, mallet trajectory and reference, joint command) are recorded to
``--out`` (default ``STEM.replay.mcap`` beside the bag, replaced on each run).
``--check`` compares them with the recorded ones topic by topic (tolerances from
params/bags.yaml ``compare``, or ``--tolerances FILE``), prints the table and exits 1
beyond tolerance. ``-p NODE.PARAM:=VALUE`` changes a node's ROS parameter for the
replay (``-p mode_selector.modes.shoot_speed_max:=0.3``): the way to see what a change
does on recorded games.

Determinism: two replays of one bag give the same outputs, bit for bit, because the
graph runs the same callbacks on the same data in the same order.

0. The process is alone: it runs with ``ROS_AUTOMATIC_DISCOVERY_RANGE=OFF`` (and no
   static peers), so no other process on the ROS domain (a running ``airli up``, a
   tool) can publish into the graph or receive from it.
1. Delivery inside one process is synchronous: rmw_fastrtps hands a message to every
   matched reader of the process inside ``publish()`` (measured here: every burst of
   messages could be taken right after the publish, KEEP_LAST depths honoured), and
   endpoints of one process match when they are created. Whether a subscription holds
   a message therefore depends only on what was published and taken before.
2. The executor (:class:`LockstepExecutor`) runs one callback at a time in a fixed
   order: batches that visit the nodes in order, each node's subscriptions, each
   taking every queued message, then its due ROS-time timers. Which callback runs
   next is thus a function of the callbacks run before it.
3. Time is the recorded clock only: nodes run on ``/clock``; the player publishes
   the next step only once the graph has settled (a batch found nothing to do); timers
   on wall-clock time (diagnostics) are never run here (they only feed /diagnostics).
4. Work a node does off the executor (the puck estimator's prediction worker) is
   waited for after every callback (a *probe*), so its message is published before
   the next callback, as if the callback had published it.
5. Nodes seed their samplers from parameters and are built afresh for every replay.

``airli record --sim TASK`` records golden bags with the same harness (the sim bridge
in lockstep, its command subscription run only between two settles): the bridge
publishes one control period's inputs and its /clock inside one callback, which is
exactly what the player publishes as one step, so each settle of the replay starts
from the ready set of the recording and the outputs match it exactly. A bag recorded
from separate processes (``airli up``) replays deterministically as well, but agrees
with its recording only as far as the live graph's races allowed.

Exit status: 0 replayed (and, with ``--check``, within tolerance); 1 ``--check`` found
a divergence; 2 the replay or the check could not be made (unreadable or corrupt bag,
a needed topic missing, an unknown or unexpected message type, a bag of another robot,
a bad ``-p``), with a message naming the problem.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import signal
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import yaml

from airli_ros.bags import (
    BagError,
    BagWarning,
    CompareReport,
    ReplayResult,
    compare_bags,
    load_replay_config,
    load_tolerances,
    replay,
    replay_topics,
)
from airli_ros.bags.msgdefs import import_message_type
from airli_ros.bags.read import check_robot, scan_channels
from airli_ros.core.errors import AirliError, ConfigError
from airli_ros.core.params import load_yaml
from airli_ros.core.topics import TopicsConfig, load_topics

__all__ = [
    "ComposedGraph",
    "LockstepError",
    "LockstepExecutor",
    "ParamOverride",
    "ReplayOutcome",
    "ReplayPlan",
    "add_arguments",
    "compose_graph",
    "default_out_path",
    "needed_inputs",
    "parse_override",
    "plan_replay",
    "rename_topics",
    "replay_bag",
    "run",
    "terminate_as_interrupt",
]

_PROBE_POLL_S = 0.0002  # [s] sleep between two looks at an off-executor worker
_ISOLATION = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "OFF", "ROS_STATIC_PEERS": ""}
"""Environment of a lockstep run: no discovery beyond this process ("" = unset)."""


class LockstepError(AirliError):
    """The lockstep graph did not settle (a callback kept work coming, a worker hung)."""


# --------------------------------------------------------------------------- overrides
@dataclass(frozen=True)
class ParamOverride:
    """``-p NODE.PARAM:=VALUE``: one ROS parameter of one graph node, changed for a run."""

    node: str
    name: str
    value: Any
    text: str  # as given on the command line


def parse_override(text: str) -> ParamOverride:
    """Parse ``NODE.PARAM:=VALUE`` (VALUE as YAML: ``0.3``, ``true``, ``[1, 2]``, ``name``).

    Raises:
        ConfigError: not of that form.
    """
    key, sep, value = text.partition(":=")
    node, _, name = key.partition(".")
    if not sep or not node or not name:
        raise ConfigError(f"-p {text!r}: expected NODE.PARAM:=VALUE, e.g. "
                          "mode_selector.modes.shoot_speed_max:=0.3")
    try:
        parsed = yaml.safe_load(value) if value.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"-p {text!r}: the value is not valid YAML ({exc})") from None
    return ParamOverride(node.strip(), name.strip(), parsed, text)


# --------------------------------------------------------------------------- executor
def _sim_time_timers(node: Any) -> list[Any]:
    """The node's control timers under a lockstep clock (nodes/common.py imports rclpy: lazily)."""
    from airli_ros.nodes.common import sim_time_timers

    return sim_time_timers(node)


def _ros_time_timer(entity: Any) -> bool:
    from rclpy.clock_type import ClockType

    return bool(entity.clock.clock_type == ClockType.ROS_TIME)


class LockstepExecutor:
    """Runs nodes' callbacks in a fixed order, in batches, until the graph is quiet.

    A batch visits the nodes in the order they were added; for each node, first every
    subscription that holds messages (creation order), taking all of them in arrival
    order, then every timer on the ROS clock that is due (creation order; the nodes'
    :class:`~airli_ros.nodes.common.SimTimeTimer` control timers last). A node's
    tick thus sees everything published before it, as the in-process agent does: the
    period's last joint state and mocap sample (the bridge publishes a whole period's
    samples, then /clock), and the outputs the upstream nodes (added before it)
    computed at this tick. (Taking one message per batch with the timers first made
    every tick run on the period's *first* joint state, 12-16 ms old, and each stage
    on the previous stage's output of the tick before.) A message a callback publishes
    is taken later in the same batch or in the next one, always at the same point for
    the same history (delivery inside one process is synchronous). Subscriptions are
    polled by trying a take, which costs a few microseconds per subscription, where
    building an rclpy wait set costs about 60 us per entity on every wait.

    Only subscriptions and ROS-time timers run: wall-clock timers (diagnostics,
    status) would make the order depend on the wall clock, and nothing in the graph
    calls a service or uses a guard condition, so services, clients, guard conditions
    and QoS-event handlers are not served. With ``subscriptions_only`` timers do not
    run either (the sim bridge of a lockstep recording, whose command subscription is
    what advances the sim). See the module docstring for the determinism argument.

    Args:
        subscriptions_only: run subscriptions only.
        settle_timeout_s: [s] wall time a settle may take before it is abandoned.
        probe_timeout_s: [s] wall time an off-executor worker may take per callback.
    """

    def __init__(self, *, subscriptions_only: bool = False, settle_timeout_s: float = 120.0,
                 probe_timeout_s: float = 30.0) -> None:
        self.subscriptions_only = subscriptions_only
        self._settle_timeout_s = settle_timeout_s
        self._probe_timeout_s = probe_timeout_s
        self._nodes: list[Any] = []
        self._probes: list[tuple[str, Callable[[], bool]]] = []
        self.callbacks = 0  # callbacks run so far
        self.batches = 0    # non-empty batches run so far

    def add_node(self, node: Any) -> None:
        """Add a node; nodes run in the order they were added."""
        self._nodes.append(node)
        for sim_timer in _sim_time_timers(node):  # run here, after the node's inputs
            sim_timer.deferred = True
        probe = _probe_for(node)
        if probe is not None:
            self._probes.append((node.get_fully_qualified_name(), probe))

    def spin_once(self, timeout_sec: float | None = None) -> None:
        """One batch; sleep ``timeout_sec`` when it found nothing (waits before a run)."""
        if self.run_batch() == 0 and timeout_sec:
            time.sleep(timeout_sec)

    def _wait_probes(self) -> None:
        end = time.monotonic() + self._probe_timeout_s
        for name, busy in self._probes:
            while busy():
                if time.monotonic() > end:
                    raise LockstepError(f"{name}: its worker thread did not finish within "
                                        f"{self._probe_timeout_s:g} s")
                time.sleep(_PROBE_POLL_S)

    def _run_timers(self, node: Any) -> int:
        count = 0
        for timer in list(node.timers):
            if not _ros_time_timer(timer) or timer.is_canceled():
                continue
            with timer.handle:
                if not timer.handle.is_timer_ready():
                    continue
                timer.handle.call_timer()
            timer.callback()
            count += 1
            self._wait_probes()
        for sim_timer in _sim_time_timers(node):  # the nodes' control timers under sim time
            if sim_timer.take_pending():
                sim_timer.callback()
                count += 1
                self._wait_probes()
        return count

    def _run_subscriptions(self, node: Any) -> int:
        from rclpy.subscription import Subscription

        count = 0
        for sub in list(node.subscriptions):
            while True:  # every queued message, oldest first (KEEP_LAST depths honoured)
                with sub.handle:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
                if taken is None:
                    break
                if sub._callback_type is Subscription.CallbackType.MessageOnly:
                    sub.callback(taken[0])
                else:
                    sub.callback(*taken)
                count += 1
                self._wait_probes()
        return count

    def run_batch(self) -> int:
        """Visit every node once (see the class docstring).

        Returns:
            The number of callbacks run.

        Raises:
            Exception: whatever a callback raised (nodes catch their own errors, so
                this is a bug worth stopping for).
        """
        count = 0
        for node in self._nodes:
            count += self._run_subscriptions(node)  # inputs (and /clock) first
            if not self.subscriptions_only:
                count += self._run_timers(node)
        if count:
            self.callbacks += count
            self.batches += 1
        return count

    def settle(self) -> int:
        """Run batches until one finds nothing to do.

        Returns:
            The number of callbacks run.

        Raises:
            LockstepError: still busy after ``settle_timeout_s``.
        """
        total = 0
        end = time.monotonic() + self._settle_timeout_s
        while True:
            n = self.run_batch()
            if n == 0:
                return total
            total += n
            if time.monotonic() > end:
                raise LockstepError(f"the graph was still busy after {self._settle_timeout_s:g} s "
                                    f"({total} callbacks): a callback keeps new work coming")


def _probe_for(node: Any) -> Callable[[], bool] | None:
    """A "busy" probe for a node that works off the executor, else None."""
    estimator = sys.modules.get("airli_ros.nodes.puck_estimator")
    if estimator is not None and isinstance(node, estimator.PuckEstimatorNode):
        return _PredictionProbe(node)
    return None


class _PredictionProbe:
    """Busy while the puck estimator's prediction worker has a tick's job in hand.

    Every call of the estimator's ROS-time timer (the prediction tick; a
    :class:`~airli_ros.nodes.common.SimTimeTimer` under sim time) ends, on the
    executor or on the worker, in exactly one of: a prediction published, an overrun
    (job replaced), a tick skipped with nobody subscribed, an internal error of the
    prediction; the node counts each. The
    probe counts the ticks and compares.
    """

    def __init__(self, node: Any) -> None:
        self._node = node
        self._ticks = 0
        self._settled = 0  # ticks known to be finished
        for timer in [*(t for t in node.timers if _ros_time_timer(t)), *_sim_time_timers(node)]:
            timer.callback = self._counted(timer.callback)

    def _counted(self, inner: Callable[[], Any]) -> Callable[[], Any]:
        def tick() -> Any:
            self._ticks += 1
            return inner()

        return tick

    def __call__(self) -> bool:
        if self._settled == self._ticks:  # no tick since the last look: nothing to wait for
            return False
        c = self._node.counters()
        done = (c.get("predictions_published", 0) + c.get("prediction_overruns", 0)
                + c.get("predictions_unread", 0) + c.get("internal_errors/prediction", 0))
        if done < self._ticks:
            return True
        self._settled = self._ticks
        return False


# ----------------------------------------------------------------------------- graph
@dataclass
class ComposedGraph:
    """The node set of a graph profile, built in this process (see :func:`compose_graph`).

    Attributes:
        nodes: the graph's nodes (clock source excluded), in params/graph.yaml order.
        names: their names.
        missing: node name -> why it could not be built (module absent, bad config).
        topics: the profile's topic names for its robot.
        profile: the profile's name.
    """

    nodes: list[Any]
    names: list[str]
    missing: dict[str, str]
    topics: TopicsConfig
    profile: str
    _clock_factory: Callable[[], Any] | None = None
    _clock_node: Any = None
    _params_file: str = ""
    _extra: list[Any] = field(default_factory=list)
    _saved_env: dict[str, str | None] = field(default_factory=dict)

    def start_clock_source(self) -> Any:
        """Build the clock source (the sim bridge); it starts publishing at once.

        Raises:
            ConfigError: the graph was composed without one.
        """
        if self._clock_factory is None:
            raise ConfigError("this graph was composed without its clock source")
        if self._clock_node is None:
            self._clock_node = self._clock_factory()
        return self._clock_node

    def create_node(self, name: str, use_sim_time: bool = True) -> Any:
        """A helper node of the harness (player, recorder) in the graph's context."""
        import rclpy
        from rclpy.parameter import Parameter

        node = rclpy.create_node(name, parameter_overrides=[
            Parameter("use_sim_time", Parameter.Type.BOOL, use_sim_time)])
        self._extra.append(node)
        return node

    def destroy(self) -> None:
        """Destroy every node, shut rclpy down, remove the parameter file."""
        import rclpy

        for node in [*self._extra, *self.nodes,
                     *([self._clock_node] if self._clock_node is not None else [])]:
            with contextlib.suppress(Exception):  # tearing down: destroy the others anyway
                node.destroy_node()
        self._extra, self.nodes, self._clock_node = [], [], None
        rclpy.try_shutdown()
        if self._params_file:
            Path(self._params_file).unlink(missing_ok=True)
            self._params_file = ""
        for key, value in self._saved_env.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        self._saved_env = {}


def _declared(node: Any, name: str) -> bool:
    return bool(node.has_parameter(name))


def compose_graph(*, graph_file: str = "graph", profile: str = "sim",
                  overrides: Sequence[ParamOverride] = (), clock_source: bool = False,
                  task: str | None = None, seed: int | None = None,
                  only: Sequence[str] | None = None) -> ComposedGraph:
    """Initialise rclpy (isolated: no discovery) and build the graph's nodes, all on sim time.

    Args:
        graph_file: the node set (params/graph.yaml).
        profile: its profile (``sim``; ``real`` replays a real-table bag with its names).
        overrides: ``-p`` changes; each must name a node of the graph and a parameter
            that node declares.
        clock_source: also prepare the clock source (the sim bridge, in lockstep; built
            by :meth:`ComposedGraph.start_clock_source`).
        task: the bridge's task (default the profile's).
        seed: the bridge's seed (default the profile's).
        only: build only these graph nodes; None: all.

    Raises:
        ConfigError: a bad graph file or profile, a ``-p`` naming no node or no parameter.
    """
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from airli_ros.jobs import up

    graph = up.load_graph(graph_file)
    if profile not in graph.profiles:
        raise ConfigError(f"{graph.path}: no profile {profile!r}; known: "
                          f"{', '.join(graph.profiles)}")
    prof = graph.profiles[profile]
    topics = load_topics(prof.topics_file, prof.robot)
    values = {"topics_file": prof.topics_file, "robot": prof.robot, "clock_mode": "lockstep",
              "task": task or prof.task, "seed": str(prof.seed if seed is None else seed),
              "limits_file": "", "start_paused": "false"}
    launches = up.resolve_nodes(graph, profile, values)
    sources = {name for name, entry in graph.nodes.items() if entry.get("clock_source")}
    clock_launches = [n for n in launches if n.name in sources]
    nodes = [dataclasses.replace(n, use_sim_time=True) for n in launches if n.name not in sources]
    if only is not None:
        unknown = sorted(set(only) - {n.name for n in nodes})
        if unknown:
            raise ConfigError(f"no node(s) {', '.join(unknown)} in profile {profile}")
        nodes = [n for n in nodes if n.name in only]
    known = {n.name for n in nodes}
    for o in overrides:
        if o.node not in known:
            raise ConfigError(f"-p {o.text}: no node {o.node!r} in the graph; known: "
                              f"{', '.join(sorted(known))}")
    missing: dict[str, str] = {}
    factories = []
    for n in nodes:
        try:
            factories.append((n, up._collect_factory(n.module, n.args)))
        except Exception as exc:  # noqa: BLE001 -- report the node, build the others
            missing[n.name] = f"{type(exc).__name__}: {exc}"
    clock_factory = None
    if clock_source:
        if not clock_launches:
            raise ConfigError(f"profile {profile} has no clock source (sim bridge)")
        clock_factory = up._collect_factory(clock_launches[0].module, clock_launches[0].args)
    params: dict[str, Any] = {}
    for n, _ in factories:
        entries = {k: (yaml.safe_load(v) if v != "''" else "") for k, v in n.params}
        entries.update({o.name: o.value for o in overrides if o.node == n.name})
        params[n.fq_name] = {"ros__parameters": {"use_sim_time": True, **entries}}
    for n in clock_launches if clock_source else []:
        params[n.fq_name] = {"ros__parameters": {"use_sim_time": False,
                                                 **{k: yaml.safe_load(v) for k, v in n.params}}}
    fd, params_file = tempfile.mkstemp(suffix=".yaml", prefix="airli_lockstep_")
    with os.fdopen(fd, "w") as fh:
        yaml.safe_dump(params, fh)
    ros_args = ["--ros-args", "--params-file", params_file]
    for n, _ in factories:
        if n.namespace.strip("/"):
            ros_args += ["-r", f"{n.name}:__ns:={n.namespace}"]
    saved = {key: os.environ.get(key) for key in _ISOLATION}
    os.environ.update({k: v for k, v in _ISOLATION.items() if v})
    for key in (k for k, v in _ISOLATION.items() if not v):
        os.environ.pop(key, None)
    composed = ComposedGraph([], [], missing, topics, profile, clock_factory,
                             _params_file=params_file, _saved_env=saved)
    try:
        # Python's own SIGINT handling (KeyboardInterrupt): the harness closes its bags in
        # finally blocks, which rclpy's handler would pre-empt by shutting the context down
        rclpy.init(args=["airli-lockstep", *ros_args],
                   signal_handler_options=SignalHandlerOptions.NO)
    except BaseException:
        composed.destroy()
        raise
    try:
        for n, factory in factories:
            try:
                built = factory()
            except AirliError as exc:
                missing[n.name] = f"{type(exc).__name__}: {exc}"
                continue
            for node in [built] if not isinstance(built, (list, tuple)) else built:
                composed.nodes.append(node)
            composed.names.append(n.name)
        for o in overrides:
            node = next((x for x, name in zip(composed.nodes, composed.names, strict=True)
                         if name == o.node), None)
            if node is None:
                raise ConfigError(f"-p {o.text}: node {o.node} could not be built "
                                  f"({missing.get(o.node, 'unknown reason')})")
            if not _declared(node, o.name):
                raise ConfigError(f"-p {o.text}: node {o.node} declares no parameter "
                                  f"{o.name!r}")
    except BaseException:
        composed.destroy()
        raise
    return composed


# ------------------------------------------------------------------------ preflight
@dataclass(frozen=True)
class ReplayPlan:
    """What a replay of one bag publishes, records and compares (see :func:`plan_replay`)."""

    inputs: tuple[str, ...]                  # topics of the bag to publish (clock aside)
    outputs: tuple[tuple[str, str], ...]     # (topic, type) to record
    compare: tuple[str, ...]                 # outputs present in the reference
    complete: bool                           # the bag has its summary (not truncated)
    until_ns: int | None                     # compare messages logged before this (truncated)
    start_ns: int                            # first recorded clock value [ns]
    duration_s: float                        # recorded clock span [s]
    notes: tuple[str, ...]                   # warnings for the user


def rename_topics(pairs: Sequence[tuple[str, str]], topics: TopicsConfig
                  ) -> list[tuple[str, str]]:
    """params/bags.yaml names (topics_sim, iiwa_1) -> the same fields of ``topics``."""
    reference = load_topics("topics_sim", "iiwa_1")
    rename = {}
    for f in dataclasses.fields(TopicsConfig):
        ref = getattr(reference, f.name)
        if isinstance(ref, str) and ref.startswith("/"):
            rename[ref] = getattr(topics, f.name)
    return [(rename.get(t, t), ty) for t, ty in pairs]


def needed_inputs(topics: TopicsConfig) -> dict[str, str]:
    """Input topics without which the graph cannot run: topic -> what needs it."""
    puck = topics.tf_topic if topics.puck_source == "tf" else topics.puck_pose
    return {topics.joint_states: "joint states of our arm (every node's robot state)",
            puck: f"the puck's mocap ({topics.puck_source} source of the puck estimator)"}


def plan_replay(bag: str | Path, topics: TopicsConfig, *, check: bool,
                bags_file: str = "bags") -> ReplayPlan:
    """Check a bag before any node is built; say what will be published and compared.

    Raises:
        BagError: unreadable or corrupt bag; a needed input missing or empty; an input
            of another type than airli's (or not installed here); a bag of another
            robot; with ``check``, a reference holding none of the outputs.
    """
    notes: list[str] = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", BagWarning)
        stats = scan_channels(bag)
    truncation = [str(w.message) for w in caught if issubclass(w.category, BagWarning)]
    notes.extend(truncation)
    ins, outs = (rename_topics(pairs, topics) for pairs in replay_topics(bags_file))
    clock_topic = load_yaml(bags_file).get("replay", {}).get("clock_topic", "/clock")
    for topic, st in sorted(stats.items()):
        try:
            import_message_type(st.type_str)
        except BagError as exc:
            notes.append(f"topic {topic} is ignored: {exc}")
    expected = dict(ins) | dict(outs)
    for topic, type_str in expected.items():
        if topic in stats and stats[topic].type_str != type_str:
            found = stats[topic].type_str
            try:
                import_message_type(found)
                why = ""
            except BagError:
                why = f" ({found} is not installed here)"
            raise BagError(f"bag {bag}: topic {topic} holds {found}, but airli expects "
                           f"{type_str} there; the replay cannot use this bag{why}")
    needed = needed_inputs(topics)
    lacking = [f"{t} ({why})" for t, why in needed.items()
               if t not in stats or stats[t].count == 0]
    if lacking:
        raise BagError(f"bag {bag} lacks needed input topic(s): {'; '.join(lacking)}. It has: "
                       f"{', '.join(sorted(stats)) or 'nothing'}")
    check_robot(bag, topics.joint_names)
    inputs = tuple(t for t, _ in ins if t in stats and stats[t].count and t != clock_topic)
    absent = [t for t, _ in ins if t not in stats and t != clock_topic]
    if absent:
        notes.append(f"inputs not in the bag (not published): {', '.join(absent)}")
    if clock_topic not in stats:
        notes.append(f"no {clock_topic} in the bag: the clock is made from the log times")
    compare: tuple[str, ...] = ()
    if check:
        compare = tuple(t for t, _ in outs if t in stats)
        if not compare:
            raise BagError(f"bag {bag} holds none of the outputs to compare "
                           f"({', '.join(t for t, _ in outs)}); record with the profiles "
                           "internal and commands to make it a reference")
        not_compared = [t for t, _ in outs if t not in stats]
        if not_compared:
            notes.append(f"not in the reference, so not compared: {', '.join(not_compared)}")
    clock = stats.get(clock_topic)
    spans = [(s.first_ns, s.last_ns)
             for s in ([clock] if clock is not None and clock.count else stats.values())
             if s.first_ns is not None and s.last_ns is not None]
    first = min((a for a, _ in spans), default=0)
    last = max((b for _, b in spans), default=0)
    until_ns = None
    if truncation and check:
        until_ns = last  # the last step may have lost outputs with the missing chunk
        notes.append(f"the bag is incomplete: messages logged at or after {last * 1e-9:.6f} s "
                     "(its last step) are not compared")
    return ReplayPlan(inputs, tuple(outs), compare, not truncation, until_ns, first,
                      (last - first) * 1e-9, tuple(notes))


# -------------------------------------------------------------------------- replay
@dataclass(frozen=True)
class ReplayOutcome:
    """What :func:`replay_bag` did."""

    plan: ReplayPlan
    result: ReplayResult
    report: CompareReport | None
    nodes: tuple[str, ...]
    missing: Mapping[str, str]
    wall_s: float             # [s] graph build excluded
    build_s: float            # [s] composing the graph
    callbacks: int


def default_out_path(bag: str | Path) -> Path:
    """``DIR/STEM.replay.mcap`` beside ``bag`` (a file or a rosbag2 directory)."""
    bag = Path(bag)
    stem = bag.stem if bag.suffix == ".mcap" else bag.name
    return bag.parent / f"{stem}.replay.mcap"


@contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM into KeyboardInterrupt (main thread), so bags are closed on the way out."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_term(signum: int, frame: FrameType | None) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _settle(executor: LockstepExecutor) -> None:
    executor.settle()


@contextmanager
def _quiet_bag_warnings() -> Iterator[None]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BagWarning)
        yield


def replay_bag(bag: str | Path, out: str | Path, *, check: bool = False,
               tolerances_file: str | None = None, overrides: Sequence[ParamOverride] = (),
               graph_file: str = "graph", profile: str = "sim", overwrite: bool = True,
               until_s: float | None = None, only: Sequence[str] | None = None,
               say: Callable[[str], None] = lambda _: None) -> ReplayOutcome:
    """Replay ``bag`` through a fresh lockstep graph, record its outputs to ``out``, compare.

    Args:
        bag: the recorded bag.
        out: the output bag.
        check: compare the outputs with the bag's.
        tolerances_file: params file with a ``compare`` section (default params/bags.yaml).
        overrides: ``-p`` parameter changes.
        graph_file: node set file.
        profile: node set profile (its topics file names the topics).
        overwrite: replace an existing ``out``.
        until_s: [s] replay (and compare) only this much recorded time from the start.
        only: build only these graph nodes; None: all (the others' outputs are missing).
        say: progress lines.

    Raises:
        BagError / ConfigError / LockstepError: the replay or the check cannot be made.
    """
    from airli_ros.jobs import up

    bag, out = Path(bag), Path(out)
    if out.resolve() == bag.resolve():
        raise BagError(f"--out {out} is the bag itself; choose another path")
    graph = up.load_graph(graph_file)
    if profile not in graph.profiles:
        raise ConfigError(f"{graph.path}: no profile {profile!r}")
    prof = graph.profiles[profile]
    topics = load_topics(prof.topics_file, prof.robot)
    plan = plan_replay(bag, topics, check=check)
    if until_s is not None and until_s < 0:
        raise ConfigError(f"--until must be >= 0 s, got {until_s}")
    until_ns = None if until_s is None else plan.start_ns + round(until_s * 1e9)
    compare_until = plan.until_ns
    if until_ns is not None:  # the last replayed step's outputs are logged at its time
        compare_until = until_ns + 1 if compare_until is None else min(compare_until, until_ns + 1)
    tolerances = load_tolerances(tolerances_file) if tolerances_file else load_tolerances()
    for note in plan.notes:
        say(f"warning: {note}")
    t0 = time.monotonic()
    composed = compose_graph(graph_file=graph_file, profile=profile, overrides=overrides,
                             only=only)
    try:
        for name, why in composed.missing.items():
            say(f"warning: node {name} could not be built ({why}); its outputs will be missing")
        if not composed.nodes:
            raise ConfigError("no node of the graph could be built; nothing to replay into")
        build_s = time.monotonic() - t0
        executor = LockstepExecutor()
        for node in composed.nodes:
            executor.add_node(node)
        player = composed.create_node("airli_replay")
        executor.add_node(player)
        say(f"replaying {bag} ({plan.duration_s:.2f} s) into {', '.join(composed.names)} "
            f"(lockstep, one process); outputs to {out}")
        t1 = time.monotonic()
        # endpoints of one process match on creation: no waiting for discovery
        config = dataclasses.replace(load_replay_config(), match_timeout=0.0)
        with _quiet_bag_warnings():
            result = replay(player, executor, bag, out, input_topics=plan.inputs,
                            output_topics=plan.outputs,
                            barrier=lambda _recorder: _settle(executor), config=config,
                            joint_names=topics.joint_names, overwrite=overwrite,
                            until_ns=until_ns)
        wall_s = time.monotonic() - t1
    finally:
        composed.destroy()
    say(f"replayed {result.steps} steps in {wall_s:.2f} s wall ({executor.callbacks} callbacks)")
    if result.unmatched_inputs:
        say(f"inputs no node subscribes to: {', '.join(result.unmatched_inputs)}")
    if only is None:
        for t in result.silent_outputs:
            say(f"warning: no node publishes {t}")
    report = None
    if check:
        compared = list(plan.compare)
        if only is not None:  # outputs of the nodes left out are not the question
            skipped = [t for t in compared if t in result.silent_outputs]
            compared = [t for t in compared if t not in skipped]
            if skipped:
                say(f"not compared (no node of --only publishes them): {', '.join(skipped)}")
            if not compared:
                raise ConfigError(f"--only {','.join(only)}: these nodes publish none of the "
                                  "outputs to compare")
        with _quiet_bag_warnings():
            report = compare_bags(bag, out, tolerances, topics=compared,
                                  until_ns=compare_until)
    return ReplayOutcome(plan, result, report, tuple(composed.names), dict(composed.missing),
                         wall_s, build_s, executor.callbacks)


# ------------------------------------------------------------------------------ CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    """``airli replay`` options."""
    p.add_argument("bag", metavar="BAG", help="the recorded bag (.mcap file or rosbag2 directory)")
    p.add_argument("--check", action="store_true",
                   help="compare the outputs with the recorded ones; exit 1 beyond tolerance")
    p.add_argument("--out", metavar="PATH",
                   help="output bag (default STEM.replay.mcap beside BAG, replaced each run)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out bag")
    p.add_argument("--until", type=float, metavar="S",
                   help="replay (and compare) only the first S seconds of recorded time")
    p.add_argument("--tolerances", metavar="FILE",
                   help="params file with a 'compare' section (default params/bags.yaml)")
    p.add_argument("-p", dest="overrides", action="append", default=[],
                   metavar="NODE.PARAM:=VALUE",
                   help="change a node's ROS parameter for this replay (repeatable), e.g. "
                        "-p mode_selector.modes.shoot_speed_max:=0.3")
    p.add_argument("--only", metavar="NODES",
                   help="comma-separated graph nodes to build (default all), e.g. puck_estimator")
    p.add_argument("--graph", default="graph", metavar="FILE",
                   help="node set file (default params/graph.yaml)")
    p.add_argument("--profile", default="sim", help="node set profile (default sim)")


def run(args: argparse.Namespace) -> int:
    """Run ``airli replay``; see the module docstring for the exit status."""
    overrides = [parse_override(text) for text in args.overrides]
    only = [n.strip() for n in args.only.split(",") if n.strip()] if args.only else None
    bag = Path(args.bag)
    if args.out:
        out = Path(args.out)
        if out.exists() and not args.overwrite:
            raise BagError(f"--out {out} already exists; choose another path or add --overwrite")
    else:
        out = default_out_path(bag)

    def say(line: str) -> None:
        print(line, flush=True)

    with terminate_as_interrupt():
        outcome = replay_bag(bag, out, check=args.check, tolerances_file=args.tolerances,
                             overrides=overrides, graph_file=args.graph, profile=args.profile,
                             until_s=args.until, only=only, say=say)
    counts = ", ".join(f"{t} {n}" for t, n in sorted(_counts(outcome.result.out_path).items()))
    print(f"outputs: {outcome.result.out_path} ({counts or 'no messages'})")
    if outcome.report is None:
        return 0
    print(outcome.report.table())
    return 0 if outcome.report.ok else 1


def _counts(path: Path) -> dict[str, int]:
    with _quiet_bag_warnings():
        return {t: s.count for t, s in scan_channels(path).items()}


if __name__ == "__main__":
    from airli_ros.cli import main

    sys.exit(main(["replay", *sys.argv[1:]]))
