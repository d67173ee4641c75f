"""Commands that come late: the low-level controller follows the plan, not a distorted one.

In realtime the joint command reaches the robot a few milliseconds after its stamp, and
sometimes after the previous command's point was already reached. The controller must
then (1) carry on from where the arm is going (the run-out or the command's continuation,
never the ended segment's end position at rest), and (2) start the late command's cubic
where the command was meant to start, so that the arm moves on the planned path instead of
a compressed one that overshoots the velocity limits.
"""

from __future__ import annotations

import numpy as np
import pytest

from airli_ros.nodes import convert as cv
from sim_bridge.referee import RobotCheckState, describe_violation
from sim_bridge.sim import AirHockeySim, JointCommand

DT = 0.02
NAMES = tuple(f"iiwa_1_joint_{i}" for i in range(1, 8))


@pytest.fixture()
def sim() -> AirHockeySim:
    s = AirHockeySim()
    s.reset("prepare", 0)
    return s


def _steps(sim: AirHockeySim, n: int) -> None:
    sim.step_physics(n)


def _ramp(sim: AirHockeySim, v: np.ndarray) -> np.ndarray:
    """Bring joint motion up to velocity ``v`` over one period (command due at DT)."""
    q0 = sim.desired("iiwa_1")[0]
    assert sim.set_command("iiwa_1", JointCommand(q=q0 + 0.5 * DT * v, dq=v, t_target=DT)).accepted
    return q0


def test_desired_state_after_a_segment_ended_is_the_run_out_not_a_stop(sim: AirHockeySim) -> None:
    v = np.zeros(7)
    v[0] = 0.5
    _ramp(sim, v)
    _steps(sim, 21)  # 1 ms past the end of the segment, no next command
    q_des, dq_des = sim.desired("iiwa_1")
    decel = float(sim.config.controller.run_out_decel[0])
    # running out at decel: 1 ms later the speed is v - decel * 1 ms
    assert dq_des[0] == pytest.approx(0.5 - decel * 0.001, abs=1e-6)


def test_late_command_keeps_the_planned_speed(sim: AirHockeySim) -> None:
    """Constant 0.5 rad/s planned; the second command comes 8 ms after its stamp."""
    v = np.zeros(7)
    v[0] = 0.5
    q0 = _ramp(sim, v)
    _steps(sim, 28)
    cmd = JointCommand(q=q0 + 0.5 * DT * v + DT * v, dq=v, t_target=2 * DT, t_start=DT)
    assert sim.set_command("iiwa_1", cmd).accepted
    worst = 0.0
    for _ in range(12):
        _steps(sim, 1)
        worst = max(worst, abs(float(sim.desired("iiwa_1")[1][0]) - 0.5))
    # started where it was meant to start: only the 8 ms of run-out (8 rad/s^2) is made up
    assert worst < 0.07
    # the same command without its start time is squeezed into 12 ms and overshoots more
    s2 = AirHockeySim()
    s2.reset("prepare", 0)
    q0 = _ramp(s2, v)
    _steps(s2, 28)
    assert s2.set_command("iiwa_1", JointCommand(q=cmd.q, dq=v, t_target=2 * DT)).accepted
    worst_squeezed = 0.0
    for _ in range(12):
        _steps(s2, 1)
        worst_squeezed = max(worst_squeezed, abs(float(s2.desired("iiwa_1")[1][0]) - 0.5))
    assert worst_squeezed > worst


def _desired_path(arrive_ms: int, t_start: float, v: np.ndarray) -> np.ndarray:
    """Desired (q, dq) of joint 1 every ms over 40 ms: a ramp to ``v`` due at DT (its
    continuation at 2 DT), then a command to 1.5 v due at 2 DT, meant to start at
    ``t_start``, handed over ``arrive_ms`` ms in."""
    s = AirHockeySim()
    s.reset("prepare", 0)
    q0 = s.desired("iiwa_1")[0]
    q1 = q0 + 0.5 * DT * v
    assert s.set_command("iiwa_1", JointCommand(q=q1, dq=v, t_target=DT, next_q=q1 + DT * v,
                                                next_dq=v, next_t_target=2 * DT)).accepted
    q2 = q1 + DT * 1.25 * v
    cmd = JointCommand(q=q2, dq=1.5 * v, t_target=2 * DT, t_start=t_start)
    out = []
    for k in range(40):
        if k == arrive_ms:
            assert s.set_command("iiwa_1", cmd).accepted
        q, dq = s.desired("iiwa_1")
        out.append((q[0], dq[0]))
        s.step_physics(1)
    return np.array(out)


def test_command_stamped_ahead_waits_for_the_one_in_flight_whenever_it_arrives() -> None:
    """A command meant to start where the one in flight ends (the joint QP's lead) gives
    the same desired path whether it arrives 1, 10 or 19 ms before its start, that path
    follows the command in flight up to its end, and its velocity has no jump there."""
    v = np.zeros(7)
    v[0] = 0.5
    paths = [_desired_path(k, DT, v) for k in (1, 10, 19)]
    for other in paths[1:]:
        np.testing.assert_allclose(other, paths[0], rtol=0, atol=1e-12)
    alone = _desired_path(99, DT, v)  # never sent: the ramp and its continuation
    np.testing.assert_allclose(paths[0][:21], alone[:21], rtol=0, atol=1e-12)
    assert paths[0][20, 1] == pytest.approx(0.5, abs=1e-12)
    assert np.max(np.abs(np.diff(paths[0][:, 1]))) < 0.03  # <= 30 rad/s^2 over 1 ms steps
    assert paths[0][39, 1] == pytest.approx(1.5 * 0.5, abs=0.02)


def test_lockstep_commands_stamped_ahead_are_each_reached_at_their_time(sim: AirHockeySim) -> None:
    """Lockstep with a lead: at each tick t the command for t + 2 DT, meant to start at
    t + DT, arrives while the one due at t + DT is still queued behind the current
    segment; the arm's desired state passes through every command at its time."""
    q0 = sim.desired("iiwa_1")[0]
    w = 2.0 * np.pi
    cmds = []
    for k in range(12):
        t = sim.t
        tk = t + 2 * DT
        q = q0 + 0.05 * np.sin(w * tk) * np.ones(7)
        dq = 0.05 * w * np.cos(w * tk) * np.ones(7)
        cmd = JointCommand(q=q, dq=dq, t_target=tk, t_start=t + DT)
        assert sim.set_command("iiwa_1", cmd).accepted
        cmds.append((tk, q, dq))
        sim.step_physics(20)
        due = [c for c in cmds if abs(c[0] - sim.t) < 1e-9]
        if k >= 1:
            q_des, dq_des = sim.desired("iiwa_1")
            np.testing.assert_allclose(q_des, due[0][1], rtol=0, atol=1e-12)
            np.testing.assert_allclose(dq_des, due[0][2], rtol=0, atol=1e-12)


def test_command_stamped_ahead_inside_the_segment_cuts_it_there() -> None:
    """Meant to start 5 ms before the segment in flight ends: the segment is cut at that
    time and the command's cubic starts from the state there (no jump)."""
    v = np.zeros(7)
    v[0] = 0.5
    early = _desired_path(3, 0.015, v)
    alone = _desired_path(99, DT, v)
    np.testing.assert_allclose(early[:16], alone[:16], rtol=0, atol=1e-12)
    assert not np.allclose(early[17:21], alone[17:21], atol=1e-9)
    assert np.max(np.abs(np.diff(early[:, 1]))) < 0.03


def test_continuation_is_followed_when_no_command_comes(sim: AirHockeySim) -> None:
    v = np.zeros(7)
    v[3] = 0.4
    q0 = sim.desired("iiwa_1")[0]
    q1 = q0 + 0.5 * DT * v
    cmd = JointCommand(q=q1, dq=v, t_target=DT, next_q=q1 + DT * v, next_dq=v,
                       next_t_target=2 * DT)
    assert sim.set_command("iiwa_1", cmd).accepted
    _steps(sim, 30)  # 10 ms into the continuation
    q_des, dq_des = sim.desired("iiwa_1")
    assert dq_des[3] == pytest.approx(0.4, abs=1e-9)
    assert q_des[3] == pytest.approx(q1[3] + 0.010 * 0.4, abs=1e-9)
    _steps(sim, 20)  # past the continuation: it runs out
    assert abs(float(sim.desired("iiwa_1")[1][3])) < 0.4


def test_continuation_beyond_the_limits_is_rejected(sim: AirHockeySim) -> None:
    q0 = sim.desired("iiwa_1")[0]
    bad = q0.copy()
    bad[1] = 10.0
    res = sim.set_command("iiwa_1", JointCommand(q=q0, dq=np.zeros(7), t_target=DT, next_q=bad,
                                                 next_dq=np.zeros(7), next_t_target=2 * DT))
    assert (res.accepted, res.reason) == (False, "beyond_limits")
    res = sim.set_command("iiwa_1", JointCommand(q=q0, dq=np.zeros(7), t_target=DT, next_q=q0,
                                                 next_dq=np.zeros(7), next_t_target=DT))
    assert (res.accepted, res.reason) == (False, "out_of_order")


def test_two_point_command_round_trip() -> None:
    rng = np.random.default_rng(4)
    d = cv.JointCommandData(t=12.5, names=NAMES, q=rng.normal(size=7), dq=rng.normal(size=7),
                            time_from_start=0.02, next_q=rng.normal(size=7),
                            next_dq=rng.normal(size=7), next_time_from_start=0.04)
    msg = cv.joint_command_to_msg(d)
    assert len(msg.points) == 2
    got, reason = cv.joint_command_from_msg(msg, NAMES)
    assert reason == ""
    np.testing.assert_array_equal(got.next_q, d.next_q)
    np.testing.assert_array_equal(got.next_dq, d.next_dq)
    assert got.next_time_from_start == pytest.approx(0.04, abs=1e-9)
    # the second point must come after the first
    msg.points[1].time_from_start = msg.points[0].time_from_start
    assert cv.joint_command_from_msg(msg, NAMES) == (None, "bad_time")
    msg.points[1].positions = [float("nan")] * 7
    assert cv.joint_command_from_msg(msg, NAMES)[1] == "nan"


def test_violation_is_described_with_the_offending_values() -> None:
    sim = AirHockeySim()
    robot = sim.robot
    dq = np.zeros(7)
    dq[3] = 1.5 * robot.dq_max[3]
    state = RobotCheckState(q=np.zeros(7), dq=dq, ee_pos_base=np.array([0.9, 0.0, 0.10]),
                            wrist_pos_base=np.array([0.0, 0.0, 0.2]),
                            elbow_pos_base=np.array([0.0, 0.0, 0.5]))
    text = describe_violation(state, robot, "joint_velocity")
    assert text.startswith("joint 4 ")
    assert f"{dq[3]:+.3f}" in text and f"{robot.limit_fraction * robot.dq_max[3]:.3f}" in text
    assert "0.100" in describe_violation(state, robot, "ee_position")
    assert "wrist z 0.200" in describe_violation(state, robot, "wrist_elbow")


def test_continuation_carries_the_command_on_at_its_acceleration() -> None:
    from airli_ros.core.joint_qp import continuation

    q_lim, dq_lim = np.full(7, 2.0), np.full(7, 1.5)
    q, dq, dq_prev = np.zeros(7), np.full(7, 1.0), np.full(7, 0.8)  # 10 rad/s^2
    q_next, dq_next = continuation(q, dq, dq_prev, DT, q_lim, dq_lim)
    np.testing.assert_allclose(dq_next, 1.2, atol=1e-12)
    np.testing.assert_allclose(q_next, DT * 1.1, atol=1e-12)  # mean of 1.0 and 1.2
    # the velocity is clipped to the limit, the position follows the clipped one
    q_next, dq_next = continuation(q, np.full(7, 1.4), np.full(7, 1.0), DT, q_lim, dq_lim)
    np.testing.assert_allclose(dq_next, 1.5, atol=1e-12)
    np.testing.assert_allclose(q_next, DT * 1.45, atol=1e-12)
    # no previous command: constant velocity; a point beyond the position limit: none
    np.testing.assert_allclose(continuation(q, dq, None, DT, q_lim, dq_lim)[1], 1.0)
    assert continuation(np.full(7, 1.99), dq, None, DT, q_lim, dq_lim) is None


def test_point_out_of_reach_is_rejected_and_the_arm_holds(sim: AirHockeySim) -> None:
    """A point planned for another arm state (e.g. from joint states before a reset)."""
    q0 = sim.desired("iiwa_1")[0]
    far = q0.copy()
    far[0] += 0.2  # 0.2 rad in 20 ms: 10 rad/s, about 7x joint 1's limit
    res = sim.set_command("iiwa_1", JointCommand(q=far, dq=np.zeros(7), t_target=DT))
    assert (res.accepted, res.reason) == (False, "unreachable")
    _steps(sim, 10)
    np.testing.assert_allclose(sim.desired("iiwa_1")[0], q0, atol=1e-12)
    # within reach (0.02 rad in 20 ms: 1 rad/s) it is taken
    near = q0.copy()
    near[0] += 0.02
    assert sim.set_command("iiwa_1", JointCommand(q=near, dq=np.zeros(7), t_target=0.03)).accepted
    ratio = sim._ctl.reach_ratio(0, near, 0.03, sim.t)
    assert ratio == pytest.approx(0.02 / (0.02 * sim.robot.dq_max[0]), rel=1e-9)
