"""The contact planner node in process: plans from a scripted puck/mode/joint stream."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterator

import numpy as np
import pytest
import rclpy
from airli_msgs.msg import ContactPlan, Mode, PuckState
from rclpy.context import Context
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import JointState

from airli_ros.core.geometry import load_robot
from airli_ros.core.topics import load_topics
from airli_ros.nodes.common import QOS_STATE, BackgroundSpinner, now_s, to_stamp
from airli_ros.nodes.contact_planner import ContactPlannerNode, load_contact_node_params
from airli_ros.nodes.convert import PoseData, PuckStateData, pose_to_msg, puck_state_to_msg

pytestmark = pytest.mark.ros

TOPICS = load_topics()
ROBOT = load_robot()


@pytest.fixture(scope="module")
def graph() -> Iterator[tuple[ContactPlannerNode, object, list]]:
    ctx = Context()
    rclpy.init(args=[], context=ctx)
    node = ContactPlannerNode(context=ctx)
    drv = rclpy.create_node("contact_test_driver", context=ctx)
    got: list[ContactPlan] = []
    drv.create_subscription(ContactPlan, TOPICS.contact_plan, got.append, QOS_STATE)
    with BackgroundSpinner([node, drv], ctx):
        yield node, drv, got
    node.destroy_node()
    drv.destroy_node()
    rclpy.shutdown(context=ctx)


def _drive(node, drv, got, *, pos, vel, mode, seconds=1.0, valid=True, frame=None) -> list:
    pubs = drv.__dict__.setdefault("_pubs", {})
    if not pubs:
        pubs["puck"] = drv.create_publisher(PuckState, TOPICS.puck_state, QOS_STATE)
        pubs["mode"] = drv.create_publisher(Mode, TOPICS.mode, QOS_STATE)
        pubs["js"] = drv.create_publisher(JointState, TOPICS.joint_states, 10)
        time.sleep(1.0)  # discovery
    start = len(got)
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        t = now_s(drv)
        d = PuckStateData(t=t, frame_id=frame if frame is not None else TOPICS.base_frame,
                          pos=np.array(pos, float), vel=np.array(vel, float), yaw=0.0,
                          cov=np.diag([1e-7, 1e-7, 1e-4, 1e-4]), mode=0, valid=valid,
                          gated_count=0, reset_count=0)
        pubs["puck"].publish(puck_state_to_msg(d))
        m = Mode()
        m.mode = int(mode)
        pubs["mode"].publish(m)
        js = JointState()
        js.header.stamp = drv.get_clock().now().to_msg()
        js.name = list(TOPICS.joint_names)
        js.position = [float(v) for v in ROBOT.q_home]
        js.velocity = [0.0] * 7
        pubs["js"].publish(js)
        time.sleep(0.01)
    return got[start:]


def test_shootable_puck_gives_valid_plans_inside_the_table(graph) -> None:
    node, drv, got = graph
    plans = _drive(node, drv, got, pos=(0.95, 0.05), vel=(0.0, 0.0), mode=Mode.SHOOT)
    late = plans[len(plans) // 2:]
    assert len(late) >= 10
    valid = [p for p in late if p.valid]
    assert len(valid) >= 0.8 * len(late), [p.reason for p in late[:5]]
    for p in valid:
        vals = [p.mallet_x, p.mallet_y, p.mallet_vx, p.mallet_vy, p.p_goal]
        assert all(math.isfinite(v) for v in vals)
        assert p.mallet_x >= ROBOT.ee_x_min_base - 1e-9
        assert abs(p.mallet_y) <= ROBOT.ee_y_abs_max_base + 1e-9
        # the mallet sits on the contact circle behind the puck and moves toward it
        d = math.hypot(p.puck_x - p.mallet_x, p.puck_y - p.mallet_y)
        assert d == pytest.approx(0.03165 + 0.04815, abs=2e-3)
        assert p.mallet_vx > 0.0


@pytest.mark.parametrize(
    ("case", "kwargs", "counter"),
    [
        ("nan", {"pos": (math.nan, 0.0), "vel": (0.0, 0.0)}, "bad_messages/nan"),
        ("frame", {"pos": (0.95, 0.0), "vel": (0.0, 0.0), "frame": "TableHome"},
         "bad_messages/frame"),
    ],
)
def test_bad_puck_input_gives_invalid_plans_and_counts(graph, case, kwargs, counter) -> None:
    node, drv, got = graph
    before = node.diagnostics.count(counter)
    plans = _drive(node, drv, got, mode=Mode.SHOOT, seconds=0.6, **kwargs)
    late = plans[len(plans) // 2:]
    assert late and not any(p.valid for p in late)
    assert all(math.isfinite(p.mallet_x) and math.isfinite(p.contact_time.sec) for p in late)
    assert node.diagnostics.count(counter) > before


def test_home_mode_gives_no_plan(graph) -> None:
    node, drv, got = graph
    plans = _drive(node, drv, got, pos=(0.95, 0.0), vel=(0.0, 0.0), mode=Mode.HOME, seconds=0.5)
    late = plans[len(plans) // 2:]
    assert late and not any(p.valid for p in late)
    assert all(p.mode == Mode.HOME for p in late)


def _publish_opponent(drv, xy_table, frame, seconds=0.4) -> None:
    pubs = drv.__dict__.setdefault("_pubs", {})
    if "opp" not in pubs:
        pubs["opp"] = drv.create_publisher(PoseStamped, TOPICS.opponent_mallet_pose, 10)
        time.sleep(1.0)  # discovery
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        pubs["opp"].publish(pose_to_msg(PoseData(t=now_s(drv), frame_id=frame,
                                                 pos=np.array([*xy_table, 0.0]),
                                                 quat=np.array([0.0, 0.0, 0.0, 1.0]))))
        time.sleep(0.01)


def test_the_opponents_mallet_feeds_the_shot_planner(graph) -> None:
    node, drv, got = graph
    assert node.uses_opponent  # contact.yaml enables it, and a match uses it
    before = node.diagnostics.count("opponent_samples")
    _publish_opponent(drv, (0.86, 0.05), TOPICS.table_frame)
    assert node.diagnostics.count("opponent_samples") - before >= 20
    t = now_s(drv)
    pred = node.planner.opponent.predict(t, t + 0.3)
    assert pred is not None
    # the mallet stands at table (0.86, 0.05): base (2.37, 0.05), still
    np.testing.assert_allclose(np.asarray(pred)[:2], [2.37, 0.05], atol=0.01)
    bad = node.diagnostics.count("bad_messages/opponent_frame")
    _publish_opponent(drv, (0.86, 0.05), "world", seconds=0.2)
    assert node.diagnostics.count("bad_messages/opponent_frame") > bad


def test_the_hit_task_ignores_the_opponent() -> None:
    ctx = Context()
    rclpy.init(args=[], context=ctx)
    try:
        node = ContactPlannerNode(dataclasses.replace(load_contact_node_params(), task="hit"),
                                  context=ctx)
        assert not node.uses_opponent
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def test_a_joint_state_stamped_far_ahead_is_not_used(graph) -> None:
    node, drv, got = graph
    _drive(node, drv, got, pos=(0.95, 0.0), vel=(0.0, 0.0), mode=Mode.HOME, seconds=0.1)
    pub = drv.__dict__["_pubs"]["js"]
    before = node.diagnostics.count("bad_messages/joint_state_future")
    js = JointState()
    js.header.stamp = to_stamp(now_s(drv) + 1000.0)
    js.name = list(TOPICS.joint_names)
    js.position = [float(v) for v in ROBOT.q_home]
    js.velocity = [0.0] * 7
    pub.publish(js)
    deadline = time.monotonic() + 2.0
    while node.diagnostics.count("bad_messages/joint_state_future") == before:
        assert time.monotonic() < deadline, "the far-future joint state was not rejected"
        time.sleep(0.01)
    # the stored joint state is still a real one (not 1000 s ahead)
    assert node._joints is None or node._joints[0] < now_s(drv) + 1.0
