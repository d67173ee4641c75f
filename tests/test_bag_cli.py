"""`airli record` and `airli bag info|echo|recover`, run as the user runs them (subprocesses).

A talker process publishes numbered joint states; `airli record` records them from
another process through DDS, so the bag holds what the wire carried. The lockstep
`airli record --sim` run is checked for its clock grid and one output per tick.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

from airli_ros.bags import bag_info, read_bag

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
JS_TOPIC = "/iiwa_1/joint_states"
NAMES = [f"iiwa_1_joint_{i}" for i in range(1, 8)]

_TALKER = textwrap.dedent("""
    import sys, time, rclpy
    from sensor_msgs.msg import JointState
    rclpy.init()
    node = rclpy.create_node("test_talker")
    pub = node.create_publisher(JointState, "/iiwa_1/joint_states", 100)
    names = [f"iiwa_1_joint_{i}" for i in range(1, 8)]
    print("up", flush=True)
    i = 0
    while rclpy.ok():
        msg = JointState()
        msg.header.stamp.sec, msg.header.stamp.nanosec = 100 + i // 1000, (i % 1000) * 1000000
        msg.name = names
        msg.position = [i + 0.125 * k for k in range(7)]
        msg.velocity = [-0.5 * i] * 7
        pub.publish(msg)
        i += 1
        time.sleep(0.005)
""")


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def airli(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    """Run ``airli ARGS`` in a subprocess; return its result (text)."""
    return subprocess.run([sys.executable, "-m", "airli_ros.cli", *args], check=False,
                          capture_output=True, text=True, cwd=ROOT, env=_env(), timeout=timeout)


@pytest.fixture(scope="module")
def talker() -> Iterator[subprocess.Popen[str]]:
    proc = subprocess.Popen([sys.executable, "-c", _TALKER], stdout=subprocess.PIPE, text=True,
                            cwd=ROOT, env=_env())
    assert proc.stdout is not None and proc.stdout.readline().strip() == "up"
    yield proc
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)
    proc.stdout.close()


@pytest.fixture(scope="module")
def live_bag(talker: subprocess.Popen[str], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``airli record BAG --profile inputs --duration 5`` of the talker's stream."""
    path = tmp_path_factory.mktemp("cli") / "live.mcap"
    res = airli("record", str(path), "--profile", "inputs", "--duration", "5")
    assert res.returncode == 0, res.stderr
    assert "bag written" in res.stdout
    return path


def _positions(path: Path) -> np.ndarray:
    return np.array([list(m.msg.position) for m in read_bag(path, [JS_TOPIC])])


def test_record_keeps_a_contiguous_exact_run_of_the_stream(live_bag: Path) -> None:
    pos = _positions(live_bag)
    assert len(pos) >= 50  # up to 5 s at ~200 Hz, less the time discovery takes
    first = pos[0, 0]
    n = np.arange(len(pos), dtype=float)
    np.testing.assert_array_equal(pos[:, 0], first + n)  # none lost, none doubled
    np.testing.assert_array_equal(pos[:, 6], first + n + 0.75)
    msgs = [m.msg for m in read_bag(live_bag, [JS_TOPIC])]
    assert all(list(m.name) == NAMES for m in msgs)
    np.testing.assert_array_equal([m.velocity[3] for m in msgs], -0.5 * (first + n))
    info = bag_info(live_bag)
    assert info.complete
    assert {t.name for t in info.topics} >= {JS_TOPIC, "/clock", "/tf"}  # the inputs profile
    assert info.topic("/clock").count == 0  # no one published a clock
    assert 0.2 <= info.duration_s <= 5.2  # wall-clock log times, --duration 5


def test_bag_info_prints_counts_duration_and_rates(live_bag: Path) -> None:
    res = airli("bag", "info", str(live_bag))
    assert res.returncode == 0, res.stderr
    info = bag_info(live_bag)
    js = info.topic(JS_TOPIC)
    line = next(x for x in res.stdout.splitlines() if x.startswith(JS_TOPIC))
    _, type_str, count, rate = line.split()
    assert (type_str, int(count)) == ("sensor_msgs/msg/JointState", js.count)
    assert float(rate) == pytest.approx(js.rate_hz, abs=0.01)
    # the rate is the bag's own: messages less one over the span of their log times (the
    # talker's real rate is the loaded machine's, so it is not judged here)
    logs = np.array([m.log_time_ns for m in read_bag(live_bag, [JS_TOPIC])], dtype=float)
    assert len(logs) == js.count and np.all(np.diff(logs) >= 0)
    assert float(rate) == pytest.approx((len(logs) - 1) * 1e9 / (logs[-1] - logs[0]), abs=0.01)
    assert f"duration:  {info.duration_s:.3f} s" in res.stdout
    assert "complete" in res.stdout and "INCOMPLETE" not in res.stdout


def test_bag_echo_prints_the_first_n_messages(live_bag: Path) -> None:
    res = airli("bag", "echo", str(live_bag), JS_TOPIC, "--n", "3")
    assert res.returncode == 0, res.stderr
    blocks = res.stdout.split("--- ")[1:]
    assert len(blocks) == 3
    pos = _positions(live_bag)[:3]
    for block, row in zip(blocks, pos, strict=True):
        assert block.startswith("sensor_msgs/msg/JointState")
        line = next(x for x in block.splitlines() if x.startswith("position:"))
        assert [float(v) for v in line.split("[")[1].rstrip("]").split(",")] == list(row)
    assert "(3 messages of /iiwa_1/joint_states)" in res.stderr


def test_bag_echo_of_a_missing_topic_names_it(live_bag: Path) -> None:
    res = airli("bag", "echo", str(live_bag), "/no/such/topic")
    assert res.returncode == 2
    assert "/no/such/topic" in res.stderr and "it has:" in res.stderr


def test_truncated_bag_info_warns_and_recover_keeps_the_readable_part(live_bag: Path,
                                                                     tmp_path: Path) -> None:
    data = live_bag.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    res = airli("bag", "info", str(cut))
    assert res.returncode == 0, res.stderr
    assert "INCOMPLETE (recording interrupted)" in res.stdout
    assert "warning: bag file" in res.stdout and "is incomplete" in res.stdout
    assert "BagWarning" not in res.stderr  # said once, in the table
    with pytest.warns(UserWarning, match="incomplete"):
        readable = _positions(cut)
    assert 0 < len(readable) < len(_positions(live_bag))
    res = airli("bag", "recover", str(cut))
    assert res.returncode == 0, res.stderr
    assert "recovered" in res.stdout
    assert bag_info(cut).complete
    np.testing.assert_array_equal(_positions(cut), readable)


def test_bag_info_of_a_file_that_is_not_a_bag(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all" * 10)
    res = airli("bag", "info", str(junk))
    assert res.returncode == 2
    assert "not an MCAP file" in res.stderr
    res = airli("bag", "info", str(tmp_path / "absent.mcap"))
    assert res.returncode == 2 and "does not exist" in res.stderr


def test_record_refuses_an_existing_bag_and_an_unknown_profile(live_bag: Path) -> None:
    res = airli("record", str(live_bag), "--duration", "1")
    assert res.returncode == 2 and "already exists" in res.stderr
    res = airli("record", str(live_bag.with_name("x.mcap")), "--profile", "nosuch")
    assert res.returncode == 2 and "unknown bag profile 'nosuch'" in res.stderr


def test_record_closes_the_bag_on_ctrl_c(talker: subprocess.Popen[str], tmp_path: Path) -> None:
    path = tmp_path / "interrupted"
    proc = subprocess.Popen([sys.executable, "-m", "airli_ros.cli", "record", str(path),
                             "--profile", "inputs"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT, env=_env())
    assert proc.stdout is not None
    assert proc.stdout.readline().startswith("recording ")
    end = time.monotonic() + 20.0
    while time.monotonic() < end and not _has_messages(path):
        time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "stopped by signal" in out
    info = bag_info(path)
    assert info.complete and (path / "metadata.yaml").exists()  # a rosbag2 directory
    assert info.topic(JS_TOPIC).count > 0


def _has_messages(path: Path) -> bool:
    """True once the recording's first chunk (flushed every 0.5 s of log time) is on disk."""
    file = path / f"{path.name}_0.mcap"
    return file.exists() and file.stat().st_size > 4096


def test_record_sim_is_a_lockstep_run_of_the_whole_graph(tmp_path: Path) -> None:
    path = tmp_path / "hit.mcap"
    res = airli("record", str(path), "--sim", "hit", "--seed", "3", "--duration", "0.2",
                timeout=300)
    assert res.returncode == 0, res.stderr
    clock = [m.msg.clock.sec + m.msg.clock.nanosec * 1e-9 for m in read_bag(path, ["/clock"])]
    np.testing.assert_allclose(clock, 1.0 + 0.02 * np.arange(11), atol=1e-12)  # 50 Hz, from 1 s
    info = bag_info(path)
    assert info.topic(JS_TOPIC).count == 51  # 250 Hz (the sim profile), t = 1.000 .. 1.200
    # 120 Hz mocap sampled at the first 1 ms step of each slot, published 5 ms later: the
    # sample of 200 ms comes after the end
    tf = [m.msg.transforms[0].header.stamp for m in read_bag(path, ["/tf"])]
    slots_ms = [math.ceil(k * 25 / 3) for k in range(24)]
    assert [(s.sec - 1) * 1000 + s.nanosec // 1_000_000 for s in tf] == slots_ms
    for topic in ("/iiwa_1/mode_selector/mode", "/iiwa_1/contact_planner/contact_plan",
                  "/iiwa_1/mallet_mpc/mallet/reference",
                  "/iiwa_1/adrc_trajectory_controller/joint_trajectory"):
        stamps = [m.msg.header.stamp.sec + m.msg.header.stamp.nanosec * 1e-9
                  for m in read_bag(path, [topic])]
        assert len(stamps) == 11, topic  # one per 20 ms tick, the last tick's included
    assert "11 periods" not in res.stdout and "(10 periods)" in res.stdout
