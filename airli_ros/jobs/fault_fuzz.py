"""Hypothesis strategies of bad messages for every input of our nodes, and a seeded fuzz loop.

Each strategy draws a :class:`Fuzzed` message: the ROS message plus how to stamp it
(an offset from the clock at publish time, or a zero stamp), so that a message drawn
early still lands "now", "just ahead", "far ahead" or "long ago" when it is sent.
Values come from a pool of bad numbers (NaN, +-inf, +-1e308, +-1e9, 0) mixed with any
float; unbounded arrays get wrong sizes (empty, short, long); frame ids and joint
names are right, wrong, empty or absurd. Fixed-size fields (the puck covariance) keep
their size: rclpy cannot even build a message with a wrong one.

:func:`fuzz` publishes drawn messages from a hypothesis run (generate phase only,
seeded, no database), so a run with the same seed sends the same messages.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from airli_msgs.msg import ContactPlan, MalletReference, PuckState
from airli_msgs.msg import Mode as ModeMsg
from builtin_interfaces.msg import Time
from geometry_msgs.msg import TransformStamped
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import seed as hypothesis_seed
from hypothesis import strategies as st
from sensor_msgs.msg import JointState
from tf2_msgs.msg import TFMessage

from airli_ros.core.topics import TopicsConfig
from airli_ros.nodes.common import to_stamp

__all__ = ["FUZZ_TOPICS", "Fuzzed", "strategy_for", "stamp_fuzzed", "fuzz"]

FUZZ_TOPICS = ("tf_topic", "joint_states", "puck_state", "mode", "contact_plan",
               "mallet_reference")
"""TopicsConfig fields of the inputs of our nodes (every node's every input)."""

_BAD = (math.nan, math.inf, -math.inf, 1e308, -1e308, 1e9, -1e9, 0.0)
_STAMP_OFFSETS = (0.0, -0.02, 0.03, 0.5, 1e3, -10.0, None)  # [s] from now; None: zero stamp


@dataclass
class Fuzzed:
    """A drawn message and its stamp offset [s] from the clock (None: a zero stamp)."""

    msg: Any
    stamp_offset_s: float | None


def _floats() -> st.SearchStrategy[float]:
    return st.one_of(st.sampled_from(_BAD), st.floats(-2.0, 2.0),
                     st.floats(allow_nan=True, allow_infinity=True))


def _arrays(max_size: int = 9) -> st.SearchStrategy[list[float]]:
    return st.lists(_floats(), max_size=max_size)


def _frames(topics: TopicsConfig) -> st.SearchStrategy[str]:
    return st.sampled_from(["", "world", topics.table_frame, topics.base_frame, "iiwa_2_base",
                            topics.puck_frame, "garbage/frame", "x" * 300])


def _offsets() -> st.SearchStrategy[float | None]:
    return st.sampled_from(_STAMP_OFFSETS)


def _joint_state(topics: TopicsConfig) -> st.SearchStrategy[Fuzzed]:
    names = list(topics.joint_names)
    name_lists = st.one_of(st.just(names), st.just(names[:6]), st.just([*names, "extra"]),
                           st.just([]), st.permutations(names),
                           st.lists(st.text(max_size=8), max_size=8))

    @st.composite
    def build(draw: st.DrawFn) -> Fuzzed:
        msg = JointState()
        msg.name = draw(name_lists)
        n = len(msg.name)
        sized = st.lists(_floats(), min_size=n, max_size=n)
        msg.position = draw(st.one_of(sized, _arrays()))
        msg.velocity = draw(st.one_of(sized, _arrays()))
        msg.effort = draw(st.one_of(st.just([]), sized, _arrays()))
        msg.header.frame_id = draw(_frames(topics))
        return Fuzzed(msg, draw(_offsets()))

    return build()


def _tf(topics: TopicsConfig) -> st.SearchStrategy[Fuzzed]:
    children = st.sampled_from([topics.puck_frame, topics.opponent_mallet_frame, "", "other"])

    @st.composite
    def transform(draw: st.DrawFn) -> TransformStamped:
        tr = TransformStamped()
        tr.header.frame_id = draw(_frames(topics))
        tr.child_frame_id = draw(children)
        t, r = tr.transform.translation, tr.transform.rotation
        t.x, t.y, t.z = draw(_floats()), draw(_floats()), draw(_floats())
        r.x, r.y, r.z, r.w = draw(_floats()), draw(_floats()), draw(_floats()), draw(_floats())
        return tr

    @st.composite
    def build(draw: st.DrawFn) -> Fuzzed:
        return Fuzzed(TFMessage(transforms=draw(st.lists(transform(), max_size=3))),
                      draw(_offsets()))

    return build()


def _puck_state(topics: TopicsConfig) -> st.SearchStrategy[Fuzzed]:
    @st.composite
    def build(draw: st.DrawFn) -> Fuzzed:
        msg = PuckState()
        msg.header.frame_id = draw(_frames(topics))
        msg.x, msg.y, msg.vx, msg.vy, msg.yaw = (draw(_floats()) for _ in range(5))
        msg.covariance = draw(st.lists(_floats(), min_size=16, max_size=16))
        msg.mode = draw(st.integers(0, 255))
        msg.valid = draw(st.booleans())
        msg.gated_count = draw(st.integers(0, 2**32 - 1))
        msg.reset_count = draw(st.integers(0, 2**32 - 1))
        return Fuzzed(msg, draw(_offsets()))

    return build()


def _mode(topics: TopicsConfig) -> st.SearchStrategy[Fuzzed]:
    @st.composite
    def build(draw: st.DrawFn) -> Fuzzed:
        msg = ModeMsg()
        msg.header.frame_id = draw(_frames(topics))
        msg.mode = draw(st.integers(0, 255))
        msg.reason = draw(st.text(max_size=40))
        msg.dwell = draw(_floats())
        return Fuzzed(msg, draw(_offsets()))

    return build()


def _contact_plan(topics: TopicsConfig) -> st.SearchStrategy[Fuzzed]:
    @st.composite
    def build(draw: st.DrawFn) -> Fuzzed:
        msg = ContactPlan()
        msg.header.frame_id = draw(_frames(topics))
        msg.mode = draw(st.integers(0, 255))
        msg.valid = draw(st.booleans())
        msg.contact_time = Time(sec=draw(st.integers(0, 2**31 - 1)),
                                nanosec=draw(st.integers(0, 999_999_999)))
        for name in ("mallet_x", "mallet_y", "mallet_vx", "mallet_vy", "puck_x", "puck_y",
                     "angle", "p_goal", "expected_speed"):
            setattr(msg, name, draw(_floats()))
        msg.reason = draw(st.text(max_size=20))
        return Fuzzed(msg, draw(_offsets()))

    return build()


def _mallet_reference(topics: TopicsConfig) -> st.SearchStrategy[Fuzzed]:
    @st.composite
    def build(draw: st.DrawFn) -> Fuzzed:
        msg = MalletReference()
        msg.header.frame_id = draw(_frames(topics))
        msg.x, msg.y, msg.vx, msg.vy, msg.ax, msg.ay = (draw(_floats()) for _ in range(6))
        msg.brake = draw(st.booleans())
        return Fuzzed(msg, draw(_offsets()))

    return build()


_BUILDERS: dict[str, Callable[[TopicsConfig], st.SearchStrategy[Fuzzed]]] = {
    "tf_topic": _tf, "joint_states": _joint_state, "puck_state": _puck_state, "mode": _mode,
    "contact_plan": _contact_plan, "mallet_reference": _mallet_reference,
}


def strategy_for(field_name: str, topics: TopicsConfig) -> st.SearchStrategy[Fuzzed]:
    """The strategy of bad messages for the topic ``field_name`` of :data:`FUZZ_TOPICS`."""
    if field_name not in _BUILDERS:
        raise ValueError(f"no fuzz strategy for {field_name!r}; known: {', '.join(FUZZ_TOPICS)}")
    return _BUILDERS[field_name](topics)


def stamp_fuzzed(item: Fuzzed, now_s: float) -> Any:
    """The message of ``item`` stamped at ``now_s`` + its offset (zero stamp: None)."""
    off = item.stamp_offset_s
    stamp = Time() if off is None else to_stamp(max(now_s + off, 0.0))
    msg = item.msg
    if isinstance(msg, TFMessage):
        for tr in msg.transforms:
            tr.header.stamp = stamp
    else:
        msg.header.stamp = stamp
    return msg


def fuzz(strategy: st.SearchStrategy[Fuzzed], send: Callable[[Fuzzed], None], examples: int,
         period_s: float, seed: int) -> int:
    """Draw ``examples`` messages from ``strategy`` (seeded) and ``send`` each, ``period_s`` apart.

    Returns:
        How many were sent (hypothesis may stop early on a small search space).
    """
    sent = [0]

    @hypothesis_seed(seed)
    @settings(max_examples=examples, database=None, deadline=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(strategy)
    def one(item: Fuzzed) -> None:
        send(item)
        sent[0] += 1
        time.sleep(period_s)

    one()
    return sent[0]
