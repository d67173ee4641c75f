"""`airli replay`: golden bags replay within tolerance, replays are identical, changes show.

Every replay runs as the user runs it (`python -m airli_ros.cli replay ...` in a
subprocess, the whole graph in that process in lockstep); the tests read its exit
status and printed table, and check the numbers with `compare_bags` on the bags it
wrote. Bad bags are made from a golden one by cutting, corrupting or rewriting it.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("rclpy")

from mcap.writer import CompressionType, Writer
from rclpy.serialization import serialize_message

from airli_ros.bags import (
    BagWarning,
    BagWriter,
    compare_bags,
    message_definition,
    read_bag,
    read_raw,
    replay_topics,
)
from airli_ros.bags.read import scan_channels
from airli_ros.core.modes import Mode as Behaviour
from airli_ros.core.topics import load_topics
from airli_ros.jobs.replay import plan_replay

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
BAGS = ROOT / "bags"
GOLDEN = ("hit", "defend", "prepare", "match")
TOPICS = load_topics("topics_sim", "iiwa_1")
OUTPUTS = [t for t, _ in replay_topics()[1]]
MODE, COMMAND = TOPICS.mode, TOPICS.joint_command
# the behaviour each golden bag was chosen to show (bags/README.md)
SHOWS = {"hit": Behaviour.SHOOT, "defend": Behaviour.DEFEND, "prepare": Behaviour.PREPARE,
         "match": Behaviour.SHOOT}


def airli(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    """Run ``airli ARGS`` in a subprocess; return its result (text)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "airli_ros.cli", *args], check=False,
                          capture_output=True, text=True, cwd=ROOT, env=env, timeout=timeout)


def _stamp_s(msg: Any) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


@pytest.fixture(scope="module")
def replays(tmp_path_factory: pytest.TempPathFactory) -> Callable[[str], tuple[Any, Path]]:
    """``airli replay bags/NAME.mcap --check``, once per golden bag: (result, output bag)."""
    out_dir = tmp_path_factory.mktemp("replays")
    done: dict[str, tuple[Any, Path]] = {}

    def get(name: str) -> tuple[Any, Path]:
        if name not in done:
            out = out_dir / f"{name}.out.mcap"
            done[name] = (airli("replay", str(BAGS / f"{name}.mcap"), "--check", "--out",
                                str(out)), out)
        return done[name]

    return get


# ------------------------------------------------------------------------ golden bags
@pytest.mark.parametrize("name", GOLDEN)
def test_golden_bag_is_small_and_shows_its_behaviour(name: str) -> None:
    path = BAGS / f"{name}.mcap"
    assert path.stat().st_size < 5e6
    stats = scan_channels(path)
    assert all(stats[t].count > 0 for t in OUTPUTS)  # inputs and outputs of the full graph
    assert stats[TOPICS.joint_states].count > 250  # >= 1 s of the sim profile's 250 Hz joint states
    modes = {m.msg.mode for m in read_bag(path, [MODE])}
    assert int(SHOWS[name]) in modes


@pytest.mark.parametrize("name", GOLDEN)
def test_golden_bag_replays_within_tolerance(name: str, replays: Callable[[str], Any]) -> None:
    res, out = replays(name)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "result: OK (7 topics within tolerance)" in res.stdout
    report = compare_bags(BAGS / f"{name}.mcap", out, topics=OUTPUTS)
    assert report.ok
    for t in report.topics:  # every recorded output has its replayed twin, within tolerance
        assert t.matched == t.reference_count == t.candidate_count > 0, t
        assert t.diverged == 0 and t.first_divergence_ns is None
    by_topic = {t.topic: t for t in report.topics}
    assert by_topic[MODE].matched == by_topic[COMMAND].matched  # one of each per 20 ms tick


def test_two_replays_agree_message_for_message(replays: Callable[[str], Any], tmp_path: Path) -> None:
    res, first = replays("hit")
    assert res.returncode == 0, res.stderr
    second = tmp_path / "again.mcap"
    res = airli("replay", str(BAGS / "hit.mcap"), "--out", str(second))
    assert res.returncode == 0, res.stderr

    def messages(path: Path) -> dict[str, list[tuple[int, bytes]]]:
        out: dict[str, list[tuple[int, bytes]]] = defaultdict(list)
        for m in read_raw(path):
            out[m.topic].append((m.log_time_ns, bytes(m.msg)))
        return out

    a, b = messages(first), messages(second)
    assert set(a) == set(OUTPUTS) and a.keys() == b.keys()
    for topic in a:  # the same messages, logged at the same sim times ...
        assert len(a[topic]) == len(b[topic]) > 0, topic
        assert [t for t, _ in a[topic]] == [t for t, _ in b[topic]], topic
    # ... with the same values to the check tolerance (1e-9): floating-point results may
    # differ in the last bit between processes (SIMD paths depend on memory alignment)
    report = compare_bags(first, second, topics=OUTPUTS)
    assert all(t.diverged == 0 for t in report.topics), [
        (t.topic, t.first_divergence_ns) for t in report.topics if t.diverged]


# ------------------------------------------------------------------ deliberate changes
def test_planner_parameter_change_fails_and_names_the_mode_topic(tmp_path: Path) -> None:
    golden = BAGS / "defend.mcap"
    out = tmp_path / "o.mcap"
    res = airli("replay", str(golden), "--check", "--out", str(out), "--until", "0.9",
                "-p", "mode_selector.modes.shoot_speed_max:=0.3")
    assert res.returncode == 1, res.stdout + res.stderr
    verdict = res.stdout.strip().splitlines()[-1]
    assert verdict.startswith("result: DIVERGED, first at ") and f" s on {MODE}: " in verdict
    report = compare_bags(golden, out, topics=OUTPUTS, until_ns=round(1.9e9) + 1)
    assert report.first_diverging_topic == MODE
    first = report.first_divergence_ns
    assert first is not None and f"first at {first * 1e-9:.6f} s" in verdict
    recorded = {round(_stamp_s(m.msg) * 1e9): m.msg.mode for m in read_bag(golden, [MODE])}
    replayed = {round(_stamp_s(m.msg) * 1e9): m.msg.mode for m in read_bag(out, [MODE])}
    assert replayed[first] != recorded[first]  # another behaviour, not only another reason text
    assert all(replayed[t] == recorded[t] for t in recorded if t < first)
    by_topic = {t.topic: t for t in report.topics}
    assert by_topic[TOPICS.puck_state].ok and by_topic[TOPICS.puck_prediction].ok  # upstream
    for t in report.topics:  # nothing moved before the mode selector decided otherwise
        assert t.ok or (t.first_divergence_ns is not None and t.first_divergence_ns >= first)


def test_controller_weight_change_fails_only_downstream(tmp_path: Path) -> None:
    golden = BAGS / "hit.mcap"
    out = tmp_path / "o.mcap"
    res = airli("replay", str(golden), "--check", "--out", str(out), "--until", "0.3",
                "-p", "joint_qp.joint_qp.w_posture:=0.5")
    assert res.returncode == 1, res.stdout + res.stderr
    assert f"on {COMMAND}:" in res.stdout.strip().splitlines()[-1]
    report = compare_bags(golden, out, topics=OUTPUTS, until_ns=round(1.3e9) + 1)
    assert report.first_diverging_topic == COMMAND
    # the arm's measured motion is replayed, not simulated: nothing upstream can change
    assert all(t.ok for t in report.topics if t.topic != COMMAND)
    assert {t.topic: t for t in report.topics}[COMMAND].matched == 16  # ticks 1.00 .. 1.30


# -------------------------------------------------------------------------- bad input
def _rewrite(src: Path, dst: Path, *, drop: tuple[str, ...] = (),
             edit: Callable[[str, Any], Any] | None = None) -> Path:
    """Copy a bag topic by topic (offered QoS and hashes kept), dropping or editing messages."""
    stats = scan_channels(src)
    with BagWriter(dst) as w:
        for topic, st in stats.items():
            if topic not in drop:
                w.add_topic(topic, st.type_str, offered_qos=st.qos_yaml,
                            type_hash_str=st.type_hash)
        for m in read_bag(src):
            if m.topic in drop:
                continue
            msg = edit(m.topic, m.msg) if edit is not None else m.msg
            w.write(m.topic, bytes(serialize_message(msg)), m.log_time_ns, m.publish_time_ns)
    return dst


def test_corrupt_bag_is_refused_with_the_byte_offset(tmp_path: Path) -> None:
    data = bytearray((BAGS / "hit.mcap").read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(64)
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(data))
    res = airli("replay", str(bad), "--check", "--out", str(tmp_path / "o.mcap"))
    assert res.returncode == 2
    assert "corrupt" in res.stderr and "at byte" in res.stderr and str(bad) in res.stderr
    assert not (tmp_path / "o.mcap").exists()  # nothing was started


def test_truncated_bag_is_checked_up_to_its_last_complete_step(tmp_path: Path) -> None:
    data = (BAGS / "hit.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    res = airli("replay", str(cut), "--check", "--out", str(tmp_path / "o.mcap"))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "incomplete" in res.stdout and "truncated at byte" in res.stdout
    assert "result: OK" in res.stdout
    with pytest.warns(BagWarning, match="incomplete"):
        clocks = [m.log_time_ns for m in read_bag(cut, ["/clock"])]
    assert 0 < len(clocks) < scan_channels(BAGS / "hit.mcap")["/clock"].count
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BagWarning)
        report = compare_bags(cut, tmp_path / "o.mcap", topics=OUTPUTS, until_ns=clocks[-1])
    assert report.ok and all(t.matched > 0 for t in report.topics)


def test_bag_without_a_needed_topic_is_refused(tmp_path: Path) -> None:
    bag = _rewrite(BAGS / "hit.mcap", tmp_path / "no_tf.mcap", drop=(TOPICS.tf_topic,))
    res = airli("replay", str(bag), "--check")
    assert res.returncode == 2
    assert f"lacks needed input topic(s): {TOPICS.tf_topic}" in res.stderr
    assert "puck" in res.stderr


def test_reference_without_outputs_cannot_be_checked(tmp_path: Path) -> None:
    bag = _rewrite(BAGS / "hit.mcap", tmp_path / "inputs.mcap", drop=tuple(OUTPUTS))
    res = airli("replay", str(bag), "--check")
    assert res.returncode == 2
    assert "holds none of the outputs to compare" in res.stderr


def test_unknown_message_type_is_named(tmp_path: Path) -> None:
    bag = tmp_path / "gadget.mcap"
    with bag.open("wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="test")
        schema = w.register_schema("airli_test_msgs/msg/Gadget", "ros2msg", b"float64 x\n")
        for topic in (TOPICS.joint_states, TOPICS.tf_topic):
            channel = w.register_channel(topic, "cdr", schema)
            w.add_message(channel, log_time=10, publish_time=10, data=bytes(12))
        w.finish()
    res = airli("replay", str(bag), "--check")
    assert res.returncode == 2
    assert (f"topic {TOPICS.joint_states} holds airli_test_msgs/msg/Gadget, but airli expects "
            "sensor_msgs/msg/JointState") in res.stderr
    assert "not installed" in res.stderr
    res = airli("bag", "echo", str(bag), TOPICS.joint_states)
    assert res.returncode == 2 and "unknown message type 'airli_test_msgs/msg/Gadget'" in res.stderr
    res = airli("bag", "info", str(bag))
    assert res.returncode == 0 and "airli_test_msgs/msg/Gadget" in res.stdout


def test_unknown_type_on_another_topic_is_only_a_warning(tmp_path: Path) -> None:
    bag = tmp_path / "extra.mcap"
    stats = scan_channels(BAGS / "hit.mcap")
    with bag.open("wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="test")
        ids: dict[str, int] = {}
        for topic, st in stats.items():
            sid = w.register_schema(st.type_str, "ros2msg",
                                    message_definition(st.type_str).encode())
            ids[topic] = w.register_channel(topic, "cdr", sid)
        gadget = w.register_channel("/lab/gadget", "cdr",
                                    w.register_schema("airli_test_msgs/msg/Gadget", "ros2msg",
                                                      b"float64 x\n"))
        for m in read_raw(BAGS / "hit.mcap"):
            w.add_message(ids[m.topic], log_time=m.log_time_ns, publish_time=m.publish_time_ns,
                          data=bytes(m.msg))
        w.add_message(gadget, log_time=1_000_000_000, publish_time=1_000_000_000, data=bytes(12))
        w.finish()
    plan = plan_replay(bag, TOPICS, check=True)  # the CLI's preflight: what it would replay
    assert any("/lab/gadget is ignored: unknown message type" in n for n in plan.notes)
    assert "/lab/gadget" not in plan.inputs and set(plan.compare) == set(OUTPUTS)


def test_bag_from_another_robot_is_refused(tmp_path: Path) -> None:
    theirs = load_topics("topics_sim", "iiwa_2").joint_names

    def rename(topic: str, msg: Any) -> Any:
        if topic == TOPICS.joint_states:
            msg.name = list(theirs)
        elif topic == COMMAND:
            msg.joint_names = list(theirs)
        return msg

    bag = _rewrite(BAGS / "hit.mcap", tmp_path / "theirs.mcap", edit=rename)
    res = airli("replay", str(bag), "--check")
    assert res.returncode == 2
    assert "is from another robot" in res.stderr and "iiwa_2_joint_1" in res.stderr
    assert "missing ['iiwa_1_joint_1'" in res.stderr
    res = airli("bag", "info", str(bag))
    assert res.returncode == 0 and "warning: bag" in res.stdout and "another robot" in res.stdout


def test_bad_parameter_override_is_refused(tmp_path: Path) -> None:
    res = airli("replay", str(BAGS / "hit.mcap"), "-p", "nosuch.gain:=1")
    assert res.returncode == 2 and "no node 'nosuch' in the graph" in res.stderr
    res = airli("replay", str(BAGS / "hit.mcap"), "-p", "mode_selector.shoot_speed_max=0.3")
    assert res.returncode == 2 and "expected NODE.PARAM:=VALUE" in res.stderr
    res = airli("replay", str(BAGS / "hit.mcap"), "--out", str(BAGS / "hit.mcap"))
    assert res.returncode == 2 and "already exists" in res.stderr
