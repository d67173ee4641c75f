"""`airli up`: the node set of a profile, the real profile's refusals, and the launcher
as a real process (start, readiness, a node killed, Ctrl-C, no child left, --compose).

The process tests use a copy of params/graph.yaml limited to the sim bridge (lockstep:
no physics runs without commands), the mode selector and a node whose module does not
exist, so they do not depend on which other nodes have landed in the checkout.
"""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from airli_ros.cli import main as airli
from airli_ros.core.errors import ConfigError
from airli_ros.jobs.up import (
    child_command,
    load_graph,
    record_topics,
    resolve_nodes,
    self_play_launches,
)

ROOT = Path(__file__).resolve().parents[1]
UP_WAIT_S = 60.0  # [s] cold start of the bridge (mujoco + rclpy) on 2 busy cores
VALUES = {"topics_file": "topics_sim", "robot": "iiwa_1", "clock_mode": "lockstep",
          "task": "hit", "seed": "3", "limits_file": "", "start_paused": "false"}


# ----------------------------------------------------------------- configuration
def test_sim_profile_resolves_the_design_node_set() -> None:
    nodes = resolve_nodes(load_graph(), "sim", VALUES)
    assert [n.name for n in nodes] == ["sim_bridge", "puck_estimator", "mode_selector",
                                       "contact_planner", "mallet_mpc", "joint_qp"]
    bridge, *ours = nodes
    assert not bridge.use_sim_time and bridge.namespace == ""
    assert bridge.args == ("--clock-mode", "lockstep", "--task", "hit", "--seed", "3",
                           "--topics", "topics_sim")
    for n in ours:
        assert n.use_sim_time and n.namespace == "/iiwa_1" and n.fq_name == f"/iiwa_1/{n.name}"
        assert dict(n.params)["topics_file"] == "topics_sim"
        assert dict(n.params)["clock_mode"] == "lockstep"  # the bridge's: the nodes tick on /clock
    cmd = child_command(ours[1])
    tail = cmd[cmd.index("--ros-args"):]
    assert cmd[3] == "airli_ros.nodes.mode_selector"
    assert tail == ["--ros-args", "-r", "__ns:=/iiwa_1", "-p", "use_sim_time:=true",
                    "-p", "topics_file:=topics_sim", "-p", "robot:=iiwa_1",
                    "-p", "clock_mode:=lockstep"]


def test_real_profile_has_no_bridge_and_starts_paused() -> None:
    values = dict(VALUES, topics_file="topics_real", limits_file="/x/limits.yaml",
                  start_paused="true")
    nodes = {n.name: n for n in resolve_nodes(load_graph(), "real", values)}
    assert "sim_bridge" not in nodes and len(nodes) == 5
    assert not any(n.use_sim_time for n in nodes.values())
    assert not any("clock_mode" in dict(n.params) for n in nodes.values())  # wall time
    qp = dict(nodes["joint_qp"].params)
    assert qp["start_paused"] == "true" and qp["robot_limits_file"] == "/x/limits.yaml"
    assert qp["topics_file"] == "topics_real"
    real = load_graph().profiles["real"]
    assert real.requires_confirmation and set(real.required_services) == {"start", "stop"}
    assert load_graph().profiles["sim"].discovery_range == "LOCALHOST"


def test_record_topics_are_renamed_to_the_profile_topics() -> None:
    real = load_graph().profiles["real"]
    topics = dict(record_topics(real, "topics_real", "iiwa_1", ["inputs", "commands"]))
    assert topics["/iiwa_front/joint_states"] == "sensor_msgs/msg/JointState"
    assert "/iiwa_front/adrc_trajectory_controller/joint_trajectory" in topics
    assert "/iiwa_1/joint_states" not in topics and "/clock" in topics


@pytest.mark.parametrize("extra, says", [
    ([], ["--i-understand-this-moves-the-robot is required", "--limits FILE is required"]),
    (["--i-understand-this-moves-the-robot"], ["--limits FILE is required"]),
    (["--limits", "params/robot.yaml"], ["--i-understand-this-moves-the-robot is required"]),
    (["--i-understand-this-moves-the-robot", "--limits", "BAD"], ["not a valid robot limits file",
                                                                  "q_max_deg"]),
    (["--i-understand-this-moves-the-robot", "--limits", "MISSING"], ["not found"]),
], ids=["nothing", "flag only", "limits only", "bad limits", "missing limits"])
def test_real_refuses_without_limits_and_confirmation(
        extra: list[str], says: list[str], tmp_path: Path,
        capfd: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "limits.yaml"
    bad.write_text((ROOT / "params" / "robot.yaml").read_text().replace(
        "q_max_deg: [170, 120, 170, 120, 170, 120, 175]", "q_max_deg: [170, 120, 170]"))
    extra = [str(bad) if x == "BAD" else str(tmp_path / "none.yaml") if x == "MISSING" else x
             for x in extra]
    rc = airli(["up", "--real", "--topics", str(ROOT / "params" / "topics_real.yaml"), *extra])
    out, err = capfd.readouterr()
    assert rc == 2
    assert "refusing to start the real profile" in err
    for text in says:
        assert text in err
    assert "starting" not in out


def test_self_play_adds_the_far_robots_node_set_and_frees_it_from_the_bridge() -> None:
    graph = load_graph()
    values = dict(VALUES, task="match")
    first = resolve_nodes(graph, "sim", values)
    nodes = self_play_launches(graph, "sim", values, first)
    assert len(nodes) == 11 and nodes[1:6] == first[1:]
    bridge = nodes[0]
    assert [v for k, v in bridge.params if k == "match_opponent"] == ["external"]
    assert dict(first[0].params)["match_opponent"] == "baseline"
    for ours, far in zip(first[1:], nodes[6:], strict=True):
        assert far.name == ours.name and far.label == f"iiwa_2/{ours.name}"
        assert far.namespace == "/iiwa_2" and far.fq_name == f"/iiwa_2/{ours.name}"
        assert dict(far.params)["robot"] == "iiwa_2" and far.use_sim_time
    assert len({n.label for n in nodes}) == len({n.fq_name for n in nodes}) == 11
    real = dict(values, topics_file="topics_real")
    for bad_profile, bad_values, why in (("real", real, "sim bridge"),
                                         ("sim", VALUES, "plays a match")):
        with pytest.raises(ConfigError, match=why):
            self_play_launches(graph, bad_profile, bad_values,
                               resolve_nodes(graph, bad_profile, bad_values))


# ----------------------------------------------------------------------- processes
class Launcher:
    """`airli up` as a child process, its stdout collected line by line."""

    def __init__(self, args: list[str]) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen([sys.executable, "-m", "airli_ros.cli", "up", *args],
                                     cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self._q: queue.Queue[str] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._q.put(line.rstrip("\n"))

    def wait_for(self, pattern: str, timeout_s: float = UP_WAIT_S, since: int = 0
                 ) -> re.Match[str]:
        """The first line (from line ``since`` on, seen so far or to come) matching ``pattern``."""
        rx = re.compile(pattern)
        for line in self.lines[since:]:
            if m := rx.search(line):
                return m
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self._q.get(timeout=0.1)
            except queue.Empty:
                assert self.proc.poll() is None or not self._q.empty(), self.text()
                continue
            self.lines.append(line)
            if m := rx.search(line):
                return m
        raise AssertionError(f"no line matching {pattern!r} in:\n{self.text()}")

    def finish(self, timeout_s: float = 30.0) -> int:
        rc = self.proc.wait(timeout=timeout_s)
        self._reader.join(5.0)
        while not self._q.empty():
            self.lines.append(self._q.get())
        return rc

    def text(self) -> str:
        while not self._q.empty():
            self.lines.append(self._q.get())
        return "\n".join(self.lines)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture
def launch() -> Iterator[list[Launcher]]:
    started: list[Launcher] = []
    yield started
    for lau in started:
        lau.kill()


def _graph_file(tmp_path: Path, ghost: bool) -> Path:
    data = yaml.safe_load((ROOT / "params" / "graph.yaml").read_text())
    data["launcher"].update(status_period_s=1.0, shutdown_timeout_s=8.0, restart_delay_s=2.0)
    nodes = {k: data["nodes"][k] for k in ("sim_bridge", "mode_selector")}
    if ghost:
        nodes["ghost"] = {"module": "airli_ros.nodes.no_such_node", "namespace": "/iiwa_1",
                          "profiles": {"sim": {}}}
    data["nodes"] = nodes
    path = tmp_path / "graph_test.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.exists() and stat.read_text().split(")")[-1].split()[0] == "Z")


def test_sim_up_reports_missing_and_killed_nodes_and_leaves_no_child(
        tmp_path: Path, launch: list[Launcher]) -> None:
    lau = Launcher(["--sim", "--graph", str(_graph_file(tmp_path, ghost=True)),
                    "--clock-mode", "lockstep", "--task", "hit", "--restart"])
    launch.append(lau)
    lau.wait_for(r"node ghost unavailable: module missing \(airli_ros\.nodes\.no_such_node\)")
    bridge_pid = int(lau.wait_for(r"node sim_bridge up \(pid (\d+), [\d.]+ s\)").group(1))
    mode_pid = int(lau.wait_for(r"node mode_selector up \(pid (\d+), [\d.]+ s\)").group(1))
    assert bridge_pid != mode_pid and _alive(bridge_pid) and _alive(mode_pid)
    lau.wait_for(r"health: sim_bridge OK \| mode_selector (OK|WARN)")
    os.kill(mode_pid, signal.SIGKILL)
    lau.wait_for(r"node mode_selector FAILED: exit code -9 \(killed by SIGKILL\)", 10.0)
    mark = len(lau.lines)
    lau.wait_for(r"health: sim_bridge OK \| mode_selector DOWN", 10.0, since=mark)
    assert _alive(bridge_pid), "the other nodes keep running"
    lau.wait_for(r"restarting mode_selector in 2 s \(1/3\)", since=mark)
    new_pid = int(lau.wait_for(r"starting mode_selector \(pid (\d+)\)", since=mark).group(1))
    assert new_pid != mode_pid
    # up only once the new instance is in the graph and has published its diagnostics
    up = lau.wait_for(rf"node mode_selector up \(pid {new_pid}, ([\d.]+) s\)")
    assert float(up.group(1)) > 0.2
    lau.wait_for(r"health: sim_bridge OK \| mode_selector (OK|WARN)", 10.0,
                 since=len(lau.lines))
    lau.proc.send_signal(signal.SIGINT)
    rc = lau.finish()
    text = lau.text()
    assert rc == 1, text
    assert re.search(r"sim_bridge stopped \(exit code 0, [\d.]+ s\)", text), text
    assert re.search(r"done: 1 unavailable \(ghost\); 1 failed \(mode_selector: exit code -9", text)
    assert "Traceback" not in text
    assert not any(_alive(pid) for pid in (bridge_pid, mode_pid, new_pid))


def test_compose_runs_the_set_in_one_process_and_stops_cleanly(
        tmp_path: Path, launch: list[Launcher]) -> None:
    lau = Launcher(["--sim", "--graph", str(_graph_file(tmp_path, ghost=False)), "--compose",
                    "--clock-mode", "lockstep", "--task", "hit", "--quiet"])
    launch.append(lau)
    pids = {int(lau.wait_for(rf"node {name} up \(pid (\d+),").group(1))
            for name in ("sim_bridge", "mode_selector")}
    # our nodes share one process; the bridge (the robot's stand-in) keeps its own
    assert len(pids) == 2
    assert re.search(r"starting mode_selector \(pid \d+\): 1 nodes in one process", lau.text())
    lau.wait_for(r"2 node\(s\) up in [\d.]+ s$")
    lau.proc.send_signal(signal.SIGINT)
    rc = lau.finish()
    assert rc == 0, lau.text()
    assert "done: every node stopped cleanly" in lau.text()
    assert not any(_alive(pid) for pid in pids)


def test_self_play_composes_each_robots_nodes_in_a_process_of_its_own(
        tmp_path: Path, launch: list[Launcher]) -> None:
    lau = Launcher(["--sim", "--graph", str(_graph_file(tmp_path, ghost=False)), "--compose",
                    "--self-play", "--clock-mode", "lockstep", "--quiet"])
    launch.append(lau)
    lau.wait_for(r"; composed; self-play$")
    pids = {name: int(lau.wait_for(rf"node {name} up \(pid (\d+),").group(1))
            for name in ("sim_bridge", "mode_selector", "iiwa_2/mode_selector")}
    assert len(set(pids.values())) == 3
    lau.wait_for(r"3 node\(s\) up in [\d.]+ s$")
    lau.wait_for(r"health: sim_bridge OK \| mode_selector (OK|WARN)[^|]*"
                 r"\| iiwa_2/mode_selector (OK|WARN)")
    lau.proc.send_signal(signal.SIGINT)
    rc = lau.finish()
    assert rc == 0, lau.text()
    assert not any(_alive(pid) for pid in pids.values())


def test_a_killed_launcher_takes_its_nodes_along(tmp_path: Path, launch: list[Launcher]) -> None:
    lau = Launcher(["--sim", "--graph", str(_graph_file(tmp_path, ghost=False)),
                    "--only", "mode_selector", "--quiet"])
    launch.append(lau)
    pid = int(lau.wait_for(r"node mode_selector up \(pid (\d+),").group(1))
    lau.proc.kill()  # SIGKILL: no clean-up in the launcher; the parent-death signal acts
    lau.finish()
    deadline = time.monotonic() + 10.0
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(pid)


_FAKE_QP = """\
import sys
from rclpy.node import Node
from std_srvs.srv import Trigger
from airli_ros.nodes.common import Diagnostics, run_node


class FakeQp(Node):
    def __init__(self):
        super().__init__("joint_qp")
        paused = self.declare_parameter("start_paused", False).value
        limits = self.declare_parameter("robot_limits_file", "").value
        self.diag = Diagnostics(self, f"{self.get_fully_qualified_name().strip('/')}: qp", 0.2)
        if self.declare_parameter("offer_services", False).value:
            self.create_service(Trigger, "~/start", lambda q, r: r)
            self.create_service(Trigger, "~/stop", lambda q, r: r)
        self.get_logger().info(f"fake qp: start_paused={paused} limits={limits}")


def main(args=None):
    return run_node(FakeQp, ["fake_qp", *(sys.argv[1:] if args is None else args)])


if __name__ == "__main__":
    sys.exit(main())
"""


@pytest.mark.parametrize("offer", [False, True], ids=["no services: refused", "paused"])
def test_real_profile_holds_the_arm_paused_or_stops(offer: bool, tmp_path: Path,
                                                     launch: list[Launcher]) -> None:
    (tmp_path / "fake_qp_node.py").write_text(_FAKE_QP)
    data = yaml.safe_load((ROOT / "params" / "graph.yaml").read_text())
    data["profiles"]["real"]["discovery_range"] = "LOCALHOST"  # a test stays on this machine
    data["launcher"]["diagnostics_grace_s"] = 1.5
    qp = data["nodes"]["joint_qp"]
    qp["module"] = "fake_qp_node"
    qp["profiles"]["real"]["params"]["offer_services"] = offer
    data["nodes"] = {"joint_qp": qp}
    graph = tmp_path / "graph_real.yaml"
    graph.write_text(yaml.safe_dump(data, sort_keys=False))
    os.environ["PYTHONPATH"] = os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])
    try:
        lau = Launcher(["--real", "--graph", str(graph), "--topics",
                        str(ROOT / "params" / "topics_real.yaml"), "--limits",
                        str(ROOT / "params" / "robot.yaml"), "--i-understand-this-moves-the-robot"])
    finally:
        os.environ["PYTHONPATH"] = os.environ["PYTHONPATH"].split(os.pathsep, 1)[1]
    launch.append(lau)
    lau.wait_for(rf"fake qp: start_paused=True limits={ROOT / 'params' / 'robot.yaml'}")
    lau.wait_for(r"node joint_qp up \(pid \d+")
    if offer:
        lau.wait_for(r"the arm is held by joint_qp \(started paused\). Play: airli topics call "
                     r"/iiwa_1/joint_qp/start   Brake: airli topics call /iiwa_1/joint_qp/stop")
        lau.proc.send_signal(signal.SIGINT)
        assert lau.finish() == 0, lau.text()
    else:
        lau.wait_for(r"REFUSED: joint_qp offers no /iiwa_1/joint_qp/start, /iiwa_1/joint_qp/stop")
        assert lau.finish() == 2, lau.text()
        assert re.search(r"joint_qp stopped \(exit code 0", lau.text())
