"""The mode selector node: the behaviour state machine on ROS.

A thin wrapper around :class:`airli_ros.core.modes.ModeSelector`. It subscribes to
the puck estimator's ``airli_msgs/PuckState`` (our base frame) and publishes
``airli_msgs/Mode`` (mode, the reason the mode was entered, dwell) at ``rate_hz``
on the node's ROS clock, so under ``use_sim_time`` it ticks on ``/clock`` (50 Hz of
sim time, whatever the wall rate). Topic names come from the topics file of the
robot (``params/topics_sim.yaml`` / ``topics_real.yaml``), the node's own settings
from ``params/modes_node.yaml``, the thresholds from ``params/modes.yaml`` (also ROS
parameters under ``modes.``).

Bad input never stops the node: a puck state with NaN/inf, a foreign frame id or a
stamp ahead of the clock replaces the belief by "unusable", so the next tick goes
HOME with the state machine's reason; an older stamp than the last one is ignored;
no or stale input goes HOME the same way (the state machine's ``stale_timeout``).
ROS time going backwards (a looping bag, a sim reset to an earlier origin) resets
the state machine and forgets the belief. Every switch is logged with its reason;
``/diagnostics`` carries the counters (switches, stale and invalid ticks, bad
messages per reason, clock jumps, internal errors) and the current mode.

Task hint: the ROS parameter ``task`` (hit | defend | prepare | match, default
match; ``-p task:=defend`` at start, or a parameter set at run time) is applied as
the in-process agent applies :meth:`airli_ros.core.agent.Agent.set_task`: in the
defend and prepare tasks a shot fails the task, so unless params/agent.yaml says
``shoot_in_defend`` / ``shoot_in_prepare``, a SHOOT decision of the state machine is
published as HOME (reason ``SHOOT held back (task ...)``; counter ``shoot_held``), or
as PREPARE in the prepare task with ``prepare_for_shoot``, or as DEFEND in the defend
task while the puck slides toward our end (``defend_for_shoot``), and likewise a PREPARE in
the defend task goes HOME unless ``prepare_in_defend`` (``prepare_held``):
:func:`airli_ros.core.agent.task_mode` decides for all of them.
The state machine itself runs unchanged.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from airli_msgs.msg import Mode, PuckState
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.context import Context
from rclpy.node import Node
from rcl_interfaces.msg import SetParametersResult
from rclpy.parameter import Parameter

from airli_ros.core.agent import TASKS, load_agent_config, shoot_allowed, task_mode
from airli_ros.core.geometry import TableGeometry, load_table
from airli_ros.core.modes import Mode as Behaviour
from airli_ros.core.modes import ModeConfig, ModeInput, ModeSelector, load_mode_config
from airli_ros.core.params import load_section, param
from airli_ros.core.topics import TopicsConfig, load_topics
from airli_ros.nodes.common import (
    add_node_arguments,
    QOS_STATE,
    Diagnostics,
    RateLimitedLog,
    create_control_timer,
    declare_params,
    now_s,
    node_main,
    params_with,
    report_internal_error,
)
from airli_ros.nodes.convert import ModeData, mode_to_msg, puck_state_from_msg

__all__ = [
    "BAD_INPUT_REASONS",
    "TASKS",
    "ModeNodeParams",
    "load_mode_node_params",
    "ModeSelectorNode",
    "build_arg_parser",
    "main",
]

BAD_INPUT_REASONS = ("nan", "frame", "future", "out_of_order")
"""Reasons a PuckState message is rejected (diagnostics ``bad_messages/<reason>``)."""



@dataclass(frozen=True)
class ModeNodeParams:
    """Parameters of the mode selector node (``params/modes_node.yaml``)."""

    rate_hz: float = param(50.0, unit="Hz", lo=1.0, hi=1000.0,
                           doc="Mode publishing rate (ROS time)")
    topics_file: str = param("topics_sim", doc="topics file (one section per robot)")
    robot: str = param("iiwa_1", doc="section of the topics file this node plays for")
    modes_file: str = param("modes", doc="state machine thresholds")
    table_file: str = param("table", doc="table geometry")
    max_future_s: float = param(0.05, unit="s", lo=0.0, hi=10.0,
                                doc="puck states stamped further ahead of the clock are rejected")
    accept_empty_frame: bool = param(True, doc="an empty frame id counts as the base frame")
    diagnostics_period_s: float = param(1.0, unit="s", lo=0.05, hi=60.0)
    log_period_s: float = param(2.0, unit="s", lo=0.0, hi=3600.0,
                                doc="one warning per bad-input reason per period")
    task: str = param("match", choices=TASKS,
                      doc="task hint: defend/prepare hold SHOOT back (settable at run time)")
    agent_file: str = param("agent", doc="pipeline choices (shoot_in_defend, shoot_in_prepare)")


def load_mode_node_params(path: str | Path = "modes_node") -> ModeNodeParams:
    """Load :class:`ModeNodeParams` from params/modes_node.yaml (or a given file)."""
    return load_section(ModeNodeParams, path)


@dataclass(frozen=True)
class _Belief:
    """The last accepted puck state (base frame)."""

    stamp: float
    valid: bool
    pos: np.ndarray
    vel: np.ndarray


_NO_PUCK = np.full(2, np.nan)


class ModeSelectorNode(Node):
    """Publishes the behaviour mode of one robot (see the module docstring)."""

    def __init__(
        self,
        params: ModeNodeParams | None = None,
        *,
        topics: TopicsConfig | None = None,
        mode_config: ModeConfig | None = None,
        table: TableGeometry | None = None,
        context: Context | None = None,
        node_name: str = "mode_selector",
        namespace: str | None = None,
        parameter_overrides: Sequence[Parameter] | None = None,
    ) -> None:
        """Build the node.

        Args:
            params: defaults of the node's ROS parameters (default params/modes_node.yaml).
            topics: topic names (default: ``params.robot``'s section of ``params.topics_file``).
            mode_config: thresholds (default ``params.modes_file``); ROS parameters ``modes.*``
                override them.
            table: table geometry (default ``params.table_file``).
            context: rclpy context (default the global one).
            node_name: ROS node name.
            namespace: ROS namespace (default: the one from the command line, if any).
            parameter_overrides: ROS parameter overrides (tests).

        Raises:
            ConfigError: bad parameters, topics, thresholds or table files.
        """
        kwargs: dict[str, Any] = {"context": context,
                                  "parameter_overrides": list(parameter_overrides or [])}
        if namespace is not None:
            kwargs["namespace"] = namespace
        super().__init__(node_name, **kwargs)
        try:
            self._setup(params, topics, mode_config, table)
        except BaseException:
            self.destroy_node()
            raise

    def _setup(
        self,
        params: ModeNodeParams | None,
        topics: TopicsConfig | None,
        mode_config: ModeConfig | None,
        table: TableGeometry | None,
    ) -> None:
        self.params = declare_params(
            self, params if params is not None else load_mode_node_params())
        p = self.params
        self.topics = topics if topics is not None else load_topics(p.topics_file, p.robot)
        config = mode_config if mode_config is not None else load_mode_config(p.modes_file)
        self.mode_config = declare_params(self, config, prefix="modes.")
        self.selector = ModeSelector(self.mode_config,
                                     table if table is not None else load_table(p.table_file))
        self._frames = {self.topics.base_frame} | ({""} if p.accept_empty_frame else set())
        self.agent_config = load_agent_config(p.agent_file)
        self._task = p.task
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._belief: _Belief | None = None
        self._last_tick_t: float | None = None
        self._entered_t: float | None = None
        self._last_input_ok = False
        self._log = RateLimitedLog(self, p.log_period_s)
        self._diag = Diagnostics(self, f"{self.get_fully_qualified_name().lstrip('/')}: modes",
                                 p.diagnostics_period_s, before_publish=self._fill_diagnostics)
        for key in ("ticks", "messages", "switches", "stale_ticks", "invalid_ticks", "clock_jumps",
                    "shoot_held", "prepare_held"):
            self._diag.increment(key, 0)
        self._pub = self.create_publisher(Mode, self.topics.mode, QOS_STATE)
        self.create_subscription(PuckState, self.topics.puck_state, self._on_puck, QOS_STATE)
        self._timer = create_control_timer(self, 1.0 / p.rate_hz, self._on_tick)
        self.get_logger().info(
            f"mode selector up: {self.topics.puck_state} -> {self.topics.mode} at {p.rate_hz:g} Hz "
            f"({'sim' if self.get_parameter('use_sim_time').value else 'wall'} time), "
            f"robot {self.topics.robot}, frame {self.topics.base_frame}"
        )

    # ---------------------------------------------------------------- task hint
    @property
    def task(self) -> str:
        """The task hint in force (``task`` parameter)."""
        return self._task

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """Apply a run-time change of ``task``; refuse values that are not a task."""
        for prm in params:
            if prm.name != "task":
                continue
            if prm.value not in TASKS:
                return SetParametersResult(
                    successful=False,
                    reason=f"task must be one of {', '.join(TASKS)}, got {prm.value!r}")
        for prm in params:
            if prm.name == "task" and prm.value != self._task:
                self._task = str(prm.value)
                shoot = shoot_allowed(self.agent_config, self._task)
                self.get_logger().info(f"task hint {self._task}: SHOOT "
                                       f"{'allowed' if shoot else 'held back'}")
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------- inputs
    @property
    def diagnostics(self) -> Diagnostics:
        """The node's diagnostics (counters for tests and tools)."""
        return self._diag

    def _bad_input(self, reason: str, detail: str) -> None:
        self._diag.increment(f"bad_messages/{reason}")
        self._log.warn(f"bad/{reason}", f"puck state rejected ({reason}: {detail})")

    def _on_puck(self, msg: PuckState) -> None:
        try:
            self._handle_puck(msg)
        except Exception as exc:  # noqa: BLE001 -- no input may stop the node
            self._internal_error("puck_state", exc)
            self._belief = None

    def _handle_puck(self, msg: PuckState) -> None:
        self._diag.increment("messages")
        data = puck_state_from_msg(msg)
        if not (np.all(np.isfinite(data.pos)) and np.all(np.isfinite(data.vel))):
            self._bad_input("nan", f"pos {data.pos}, vel {data.vel}")
            self._belief = None
            return
        if data.frame_id not in self._frames:
            self._bad_input("frame", f"frame_id {data.frame_id!r}, "
                                     f"expected {self.topics.base_frame!r}")
            self._belief = None
            return
        t = now_s(self)
        if data.t > t + self.params.max_future_s:
            self._bad_input("future",
                            f"stamp {data.t:.3f} s is {data.t - t:.3f} s ahead of the clock")
            self._belief = None
            return
        if self._belief is not None and data.t < self._belief.stamp:
            self._bad_input("out_of_order",
                            f"stamp {data.t:.3f} s older than the last one "
                            f"{self._belief.stamp:.3f} s")
            return
        self._belief = _Belief(stamp=data.t, valid=bool(data.valid), pos=data.pos.copy(),
                               vel=data.vel.copy())

    # --------------------------------------------------------------------- tick
    def _on_tick(self) -> None:
        try:
            self._tick()
        except Exception as exc:  # noqa: BLE001 -- the loop degrades: publish HOME
            self._internal_error("tick", exc)
            try:
                home = ModeData(t=now_s(self), mode=int(Behaviour.HOME),
                                reason=f"internal error: {exc!r}", dwell=0.0)
                self._pub.publish(mode_to_msg(home))
            except Exception as exc2:  # noqa: BLE001
                self._internal_error("publish", exc2)

    def _tick(self) -> None:
        t = now_s(self)
        if self._last_tick_t is not None and t < self._last_tick_t:
            self._diag.increment("clock_jumps")
            self.get_logger().warning(
                f"ROS time went back from {self._last_tick_t:.3f} s to {t:.3f} s: "
                "state machine reset, puck belief dropped")
            self.selector.reset(t)
            self._belief = None
            self._entered_t = t
        if self._last_tick_t is None:  # dwell counts from the first tick, not from time 0
            self.selector.reset(t)
            self._entered_t = t
        self._last_tick_t = t
        b = self._belief
        if b is not None:
            inp = ModeInput(t=t, puck_valid=b.valid, puck_stamp=b.stamp, puck_pos=b.pos,
                            puck_vel=b.vel)
        else:
            inp = ModeInput(t=t, puck_valid=False, puck_stamp=t, puck_pos=_NO_PUCK,
                            puck_vel=_NO_PUCK)
        self._diag.increment("ticks")
        stale = b is not None and t - b.stamp > self.mode_config.stale_timeout
        invalid = b is None or not b.valid
        self._diag.increment("stale_ticks", int(stale))
        self._diag.increment("invalid_ticks", int(invalid))
        self._last_input_ok = not (stale or invalid)
        previous = self.selector.mode
        decision = self.selector.update(inp)
        if decision.changed:
            self._diag.increment("switches")
            held = t - (self._entered_t if self._entered_t is not None else t)
            self.get_logger().info(f"mode {previous.name} -> {decision.mode.name} after "
                                   f"{held:.3f} s: {decision.reason}")
            self._entered_t = t
        mode, reason = decision.mode, decision.reason
        vx = float(b.vel[0]) if b is not None and b.valid else math.nan
        planned = task_mode(self.agent_config, self._task, mode, vx)  # as Agent.step
        if planned != mode:
            self._diag.increment(f"{mode.name.lower()}_held")
            mode, reason = planned, f"{mode.name} held back (task {self._task}): {reason}"
        self._pub.publish(mode_to_msg(ModeData(t=t, mode=int(mode), reason=reason,
                                               dwell=decision.dwell)))

    # -------------------------------------------------------------- diagnostics
    def _internal_error(self, where: str, exc: BaseException) -> None:
        report_internal_error(self._diag, self._log, where, exc)

    def _fill_diagnostics(self, d: Diagnostics) -> None:
        sel = self.selector
        d.set("mode", sel.mode.name)
        d.set("reason", sel.reason)
        d.set("task", self._task)
        b = self._belief
        t = self._last_tick_t
        d.set("input_age_s", float(t - b.stamp) if (b is not None and t is not None) else math.inf)
        if self._last_tick_t is None:
            d.set_level(DiagnosticStatus.WARN, "no tick yet (waiting for the clock)")
        elif self._last_input_ok:
            d.set_level(DiagnosticStatus.OK, f"{sel.mode.name}: {sel.reason}")
        else:
            d.set_level(DiagnosticStatus.WARN,
                        f"no usable puck state; {sel.mode.name}: {sel.reason}")


# ----------------------------------------------------------------------- entry point
def build_arg_parser() -> argparse.ArgumentParser:
    """The command line of ``airli-mode-selector`` (ROS arguments go after ``--ros-args``)."""
    parser = argparse.ArgumentParser(
        prog="airli-mode-selector",
        description="Behaviour state machine (HOME/SHOOT/DEFEND/PREPARE): PuckState in, "
                    "airli_msgs/Mode out at rate_hz on ROS time. Run with use_sim_time:=true "
                    "against the sim bridge. Any ModeNodeParams field can also be set with "
                    "--ros-args -p name:=value, thresholds with -p modes.NAME:=value.",
    )
    add_node_arguments(parser, "modes_node")
    parser.add_argument("--modes", metavar="FILE",
                        help="thresholds file (default params/modes.yaml)")
    parser.add_argument("--rate", type=float, metavar="HZ",
                        help="publishing rate [Hz] (default 50)")
    return parser


def _params_from_cli(ns: argparse.Namespace) -> ModeNodeParams:
    changes: dict[str, Any] = {"robot": ns.robot, "topics_file": ns.topics, "modes_file": ns.modes, "rate_hz": ns.rate}
    return params_with(load_mode_node_params(ns.params), changes)


def main(args: Sequence[str] | None = None) -> int:
    """Console entry point ``airli-mode-selector``."""
    return node_main("airli-mode-selector", args, build_arg_parser(), _params_from_cli, ModeSelectorNode)


if __name__ == "__main__":
    sys.exit(main())
