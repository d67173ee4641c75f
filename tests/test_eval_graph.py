"""``airli eval --graph``: episodes through the node graph in lockstep, and the task hint.

The mode selector test drives one node in lockstep (its own context, /clock and puck
states published by a probe, :class:`LockstepExecutor` settling after each step), so
the published modes are a function of the script only. The eval test plays two hit
episodes through the whole graph and the sim bridge and checks the figures against
the referee's outcome and against each other.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import rclpy
from airli_msgs.msg import Mode, PuckState
from rclpy.context import Context
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock

from airli_ros.core.topics import load_topics
from airli_ros.jobs.eval import summarize
from airli_ros.jobs.replay import LockstepExecutor
from airli_ros.nodes.common import QOS_CLOCK, QOS_STATE, ns_to_stamp
from airli_ros.nodes.convert import PuckStateData, puck_state_to_msg
from airli_ros.nodes.mode_selector import ModeSelectorNode
from sim_bridge.referee import load_referee_config
from sim_bridge.tasks import load_task_config

pytestmark = pytest.mark.ros

STEP_NS = 10_000_000          # [ns] /clock step of the mode selector script (100 Hz)
T0_NS = 5_000_000_000         # [ns] sim time at the script's start
PHASE_STEPS = 60              # [-] steps per phase (0.6 s: well beyond the dwell time)
SHOOTABLE = ((0.90, 0.10), (0.10, 0.0))  # [m], [m/s] base frame: slow puck in our hit region
CONSTRAINTS = ("ee_position", "wrist_elbow", "joint_position", "joint_velocity")


@dataclasses.dataclass
class HintRun:
    """Modes published per phase of one scripted run."""

    modes: dict[str, list[tuple[int, str]]]
    held: int
    rejected: bool
    task_after_reject: str


def _script(initial_task: str, puck: tuple[tuple[float, float], tuple[float, float]] = SHOOTABLE
            ) -> HintRun:
    ctx = Context()
    rclpy.init(args=[], context=ctx)
    topics = dataclasses.replace(load_topics(), puck_state="/evg_test/puck/state",
                                 mode="/evg_test/mode")
    node = ModeSelectorNode(topics=topics, context=ctx, node_name="evg_mode_selector",
                            parameter_overrides=[
                                Parameter("use_sim_time", Parameter.Type.BOOL, True),
                                Parameter("task", Parameter.Type.STRING, initial_task)])
    probe = rclpy.create_node("evg_probe", context=ctx)
    try:
        clock_pub = probe.create_publisher(Clock, "/clock", QOS_CLOCK)
        puck_pub = probe.create_publisher(PuckState, topics.puck_state, QOS_STATE)
        got: list[tuple[int, str]] = []
        probe.create_subscription(Mode, topics.mode, lambda m: got.append((m.mode, m.reason)),
                                  QOS_STATE)
        executor = LockstepExecutor()
        executor.add_node(node)
        executor.add_node(probe)
        ns = T0_NS
        modes: dict[str, list[tuple[int, str]]] = {}

        def phase(name: str) -> None:
            nonlocal ns
            got.clear()
            for _ in range(PHASE_STEPS):
                ns += STEP_NS
                clock_pub.publish(Clock(clock=ns_to_stamp(ns)))
                puck_pub.publish(puck_state_to_msg(PuckStateData(
                    t=ns / 1e9, frame_id=topics.base_frame, pos=np.array(puck[0]),
                    vel=np.array(puck[1]), yaw=0.0, cov=np.eye(4) * 1e-6,
                    mode=PuckState.MODE_FREE, valid=True, gated_count=0, reset_count=0)))
                executor.settle()
            modes[name] = list(got)

        phase(initial_task)
        held = node.diagnostics.count("shoot_held")
        node.set_parameters([Parameter("task", Parameter.Type.STRING, "hit")])
        phase("hit")
        result = node.set_parameters([Parameter("task", Parameter.Type.STRING, "golf")])[0]
        phase("after golf")
        return HintRun(modes, held, not result.successful, node.task)
    finally:
        node.destroy_node()
        probe.destroy_node()
        ctx.try_shutdown()


@pytest.mark.parametrize("task", ["defend", "prepare"])
def test_mode_selector_holds_shoot_back_in_defend_and_prepare(task: str) -> None:
    r = _script(task)
    hinted = r.modes[task]
    assert len(hinted) >= PHASE_STEPS // 2 - 1  # 50 Hz ticks on a 100 Hz clock
    assert all(m != Mode.SHOOT for m, _ in hinted)
    # the state machine did decide SHOOT: the node held it back, saying so
    assert r.held > 0
    assert any(reason.startswith(f"SHOOT held back (task {task})") for _, reason in hinted)
    # a run-time parameter set lifts the hint: the same puck is shot at
    assert any(m == Mode.SHOOT for m, _ in r.modes["hit"])
    # a value that is no task is refused and the hint stays
    assert r.rejected and r.task_after_reject == "hit"
    assert all(m == Mode.SHOOT for m, _ in r.modes["after golf"])


def test_mode_selector_defends_a_sliding_puck_the_defend_task_may_not_shoot() -> None:
    """The node applies the agent's rule: in the defend task a SHOOT whose puck still slides
    toward our end (vx -0.3 m/s, below -defend_for_shoot_vx) is published as DEFEND."""
    r = _script("defend", ((0.90, 0.10), (-0.3, 0.0)))
    hinted = r.modes["defend"]
    assert len(hinted) >= PHASE_STEPS // 2 - 1 and r.held > 0
    held = [(m, reason) for m, reason in hinted if reason.startswith("SHOOT held back (task defend)")]
    assert held and all(m == Mode.DEFEND for m, _ in held)
    assert all(m != Mode.SHOOT for m, _ in hinted)


@pytest.fixture(scope="module")
def graph_eval(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    # the real command in its own process: the whole graph and its rclpy context stay there
    out = tmp_path_factory.mktemp("eval_graph")
    cmd = [sys.executable, "-m", "airli_ros.cli", "eval", "--task", "hit", "--episodes", "2",
           "--seed", "0", "--graph", "--quiet", "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    yield out


def test_graph_episodes_agree_with_the_referee(graph_eval: Path) -> None:
    episodes = json.loads((graph_eval / "episodes.json").read_text())
    ref = load_referee_config()
    starts = load_task_config()
    assert [e["seed"] for e in episodes] == [0, 1]
    for e in episodes:
        # the referee ended each episode and its verdict is the success flag
        assert e["reason"].startswith(("success", "failure")), e["reason"]
        assert e["success"] == e["reason"].startswith("success")
        assert 0 < e["steps"] <= ref.episode_steps + 1
        assert starts.hit_x_range[0] <= e["start_xy"][0] <= starts.hit_x_range[1]
        assert sum(e["penalty_by_type"].values()) == pytest.approx(e["penalty"])
        assert all(e["violations"][k] == 0 for k in CONSTRAINTS), e["violations"]
        assert all(e["penalty_by_type"][k] == 0.0 for k in CONSTRAINTS)
        assert 0.0 < e["compute_mean_ms"] <= e["compute_max_ms"]


def test_graph_report_has_the_in_process_figures(graph_eval: Path) -> None:
    from airli_ros.jobs.eval import EpisodeResult

    episodes = json.loads((graph_eval / "episodes.json").read_text())
    results = [EpisodeResult(**{**e, "start_xy": tuple(e["start_xy"])}) for e in episodes]
    summary = summarize(results)
    report = (graph_eval / "report.md").read_text()
    assert "node graph over ROS" in report
    assert summary["success_rate"] == pytest.approx(sum(e["success"] for e in episodes) / 2)
    for key in ("success_rate", "penalty_per_episode", "compute_mean_ms", "compute_max_ms",
                "penalty_compute_time", "episodes_violating_ee_position"):
        assert f"| {key} |" in report
    assert (graph_eval / "hit_episodes.png").stat().st_size > 0
