"""AirHockeySim: resets, observations, command validation, determinism, referee events."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pytest

from airli_ros.core.errors import ConfigError
from sim_bridge.sim import AirHockeySim, JointCommand, load_sim_config
from sim_bridge.tasks import sample_task_start


@pytest.fixture(scope="module")
def sim() -> AirHockeySim:
    return AirHockeySim()


def _hold(sim: AirHockeySim, robot: str = "iiwa_1") -> JointCommand:
    return JointCommand(sim.robot.q_home_array.copy(), np.zeros(7), sim.t + 0.02)


@pytest.mark.parametrize("task", ["hit", "defend", "prepare", "match"])
def test_reset_places_the_sampled_puck_and_settled_robots(sim: AirHockeySim, task: str) -> None:
    obs = sim.reset(task, seed=4)
    start = sample_task_start(task, np.random.default_rng(4), sim.table)
    np.testing.assert_allclose(obs.puck_pos_table[:2], start.puck_pos_table, atol=1e-12)
    np.testing.assert_allclose(obs.puck_vel_table, (*start.puck_vel_table, start.puck_spin),
                               atol=1e-12)
    assert sim.opponent == start.opponent
    assert obs.t == 0.0 and obs.status.task == task and obs.status.state == "playing"
    for name in sim.ROBOTS:
        r = obs.robots[name]
        np.testing.assert_array_equal(r.q, sim.robot.q_home_array)
        np.testing.assert_array_equal(r.dq, np.zeros(7))
        # each robot in its own base frame: the EE home point (0.65, 0, 0.1645)
        np.testing.assert_allclose(r.ee_pos_base, sim.robot.ee_home_base, atol=1e-3)
        assert r.wrist_pos_base[2] > sim.robot.link_z_min_base
        assert abs(r.mallet_pos_table[2]) < 1e-3  # mallet face on the surface
    assert obs.robots["iiwa_1"].mallet_pos_table[0] == pytest.approx(-1.51 + 0.65, abs=1e-3)
    assert obs.robots["iiwa_2"].mallet_pos_table[0] == pytest.approx(1.51 - 0.65, abs=1e-3)


def test_referee_runs_every_agent_step_and_time_is_exact(sim: AirHockeySim) -> None:
    sim.reset("match", 0)
    for _ in range(10):
        obs = sim.step({"iiwa_1": _hold(sim)})
    assert obs.status.step == 10
    assert obs.t == pytest.approx(0.2, abs=1e-12)
    sim.step_physics(7)
    assert sim.observe().status.step == 10
    sim.step_physics(13)
    assert sim.observe().status.step == 11


@dataclass
class _Loose:
    """A command-like object with arbitrary fields (what a buggy caller could send)."""

    q: object
    dq: object
    t_target: object


def _bad_commands(sim: AirHockeySim) -> dict[str, object]:
    q, dq, t = sim.robot.q_home_array, np.zeros(7), sim.t + 0.02
    over_q = q.copy()
    over_q[3] = -sim.robot.q_max[3] - 1e-6
    over_dq = dq.copy()
    over_dq[6] = sim.robot.dq_max[6] * 1.001
    nan_q = q.copy()
    nan_q[2] = np.nan
    inf_dq = dq.copy()
    inf_dq[0] = np.inf
    return {
        "nan": [JointCommand(nan_q, dq, t), JointCommand(q, inf_dq, t),
                JointCommand(q, dq, float("nan")), JointCommand(q, dq, float("inf"))],
        "wrong_length": [JointCommand(q[:6], dq[:6], t), JointCommand(np.r_[q, 0.0], dq, t),
                         JointCommand(q.reshape(7, 1), dq, t), JointCommand(q, dq[:3], t)],
        "beyond_limits": [JointCommand(over_q, dq, t), JointCommand(q, over_dq, t)],
        "stale": [JointCommand(q, dq, sim.t), JointCommand(q, dq, sim.t - 0.5)],
        "invalid": [_Loose(["a"] * 7, dq, t), _Loose(q, None, t), _Loose(q, dq, "soon"), None],
    }


def test_each_bad_command_is_rejected_and_the_target_kept(sim: AirHockeySim) -> None:
    sim.reset("match", 0)
    good_q = sim.robot.q_home_array + 0.05
    assert sim.set_command("iiwa_1", JointCommand(good_q, np.zeros(7), sim.t + 0.04)).accepted
    sim.step_physics(10)
    for reason, cmds in _bad_commands(sim).items():
        for cmd in cmds:
            before = sim.desired("iiwa_1")
            res = sim.set_command("iiwa_1", cmd)  # type: ignore[arg-type]
            assert (res.accepted, res.reason) == (False, reason), (reason, cmd)
            after = sim.desired("iiwa_1")
            np.testing.assert_array_equal(before[0], after[0])
            np.testing.assert_array_equal(before[1], after[1])
    # older than the last accepted one, though still in the future
    res = sim.set_command("iiwa_1", JointCommand(good_q, np.zeros(7), sim.t + 0.005))
    assert (res.accepted, res.reason) == (False, "out_of_order")
    assert sim.set_command("nobody", _hold(sim)).reason == "unknown_robot"
    assert sim.reject_counts["iiwa_1"]["nan"] == 4
    sim.step_physics(500)  # the last valid target is still the one tracked
    np.testing.assert_allclose(sim.observe().robots["iiwa_1"].q, good_q, atol=1e-3)


def test_opponent_driven_by_the_sim_takes_no_commands(sim: AirHockeySim) -> None:
    sim.reset("hit", 1)
    assert sim.opponent == "figure8"
    res = sim.set_command("iiwa_2", _hold(sim))
    assert (res.accepted, res.reason) == (False, "not_external")
    y0 = sim.observe().robots["iiwa_2"].ee_pos_base[1]
    for _ in range(50):
        sim.step()
    ee = sim.observe().robots["iiwa_2"].ee_pos_base
    assert abs(ee[1] - y0) > 0.1               # the figure eight moves it (lobe at 1 s)
    assert abs(ee[2] - sim.robot.ee_z_base) < 0.01
    sim.reset("match", 1)
    assert sim.set_command("iiwa_2", _hold(sim)).accepted


def test_a_parked_opponent_holds_its_mallet_beside_its_goal(sim: AirHockeySim) -> None:
    from sim_bridge.tasks import load_task_config

    x, y = load_task_config().parked_ee_base
    park_table = np.array([sim.table.base_offset_x - x, -y])  # far base: rotated by pi
    obs = sim.reset("hit", 5, opponent="parked")
    assert sim.opponent == "parked"
    assert sim.set_command("iiwa_2", _hold(sim)).reason == "not_external"
    np.testing.assert_allclose(obs.robots["iiwa_2"].mallet_pos_table[:2], park_table, atol=1e-3)
    for _ in range(100):  # 2 s
        obs = sim.step()
    np.testing.assert_allclose(obs.robots["iiwa_2"].mallet_pos_table[:2], park_table, atol=2e-3)
    assert abs(park_table[1]) - sim.table.mallet_radius > 0.3   # clear of the goal mouth (0.125)
    assert obs.status.violations["iiwa_2"] == dict.fromkeys(obs.status.violations["iiwa_2"], 0)
    cfg = load_sim_config()
    bad = AirHockeySim(dataclasses.replace(
        cfg, tasks=dataclasses.replace(load_task_config(), parked_ee_base=(0.3, 0.0))))
    with pytest.raises(ConfigError, match="parked_ee_base"):
        bad.reset("hit", 5, opponent="parked")


def test_garbage_commands_never_raise_or_exceed_torque_limits() -> None:
    # the reach check would refuse the bang-bang points; this test is about the torques
    cfg = load_sim_config()
    sim = AirHockeySim(dataclasses.replace(
        cfg, sim=dataclasses.replace(cfg.sim, max_reach_ratio=1000.0)))
    sim.reset("match", 2)
    rng = np.random.default_rng(2)
    lim_q, lim_dq = sim.robot.q_max, sim.robot.dq_max
    tau_max = sim.robot.tau_limits
    worst = 0.0
    for k in range(150):
        t = sim.t
        kind = k % 5
        if kind == 0:    # bang-bang between the position limits, full speed
            q = np.where(rng.uniform(size=7) < 0.5, -lim_q, lim_q)
            cmd = JointCommand(q, rng.choice([-1.0, 1.0], 7) * lim_dq, t + rng.uniform(1e-9, 0.02))
        elif kind == 1:  # far future target
            cmd = JointCommand(rng.uniform(-lim_q, lim_q), np.zeros(7), t + 1e12)
        elif kind == 2:  # a heap of garbage values
            cmd = JointCommand(rng.normal(0, 1e6, 7), rng.normal(0, 1e6, 7), t + 0.02)
        elif kind == 3:
            cmd = _Loose(rng.normal(size=int(rng.integers(0, 10))), [np.nan] * 7, object())  # type: ignore
        else:
            cmd = JointCommand(rng.uniform(-lim_q, lim_q), rng.uniform(-lim_dq, lim_dq),
                               t + rng.uniform(-0.1, 0.1))
        sim.set_command("iiwa_1", cmd)  # type: ignore[arg-type]
        for _ in range(20):
            sim.step_physics(1)
            for r in sim.index.robots:
                tau = sim.data.actuator_force[r.arm_ctrl:r.arm_ctrl + 7]
                worst = max(worst, float(np.max(np.abs(tau) / tau_max)))
    assert worst <= 1.0 + 1e-12
    assert worst > 0.99   # the bang-bang commands did saturate
    assert np.all(np.isfinite(sim.data.qpos)) and np.all(np.isfinite(sim.data.qvel))


def _play(sim: AirHockeySim, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A seeded episode with commands and a mallet-puck contact; final qpos, qvel."""
    sim.reset("hit", seed)
    sim.set_puck((-0.6, 0.05), (-0.8, 0.0), 3.0)   # into our mallet
    home = sim.robot.q_home_array
    for k in range(120):
        t = sim.t
        q = home + 0.2 * math.sin(0.1 * k) * np.array([1, 0.5, 0, -0.5, 0, 0.5, 1])
        sim.step({"iiwa_1": JointCommand(q, np.zeros(7), t + 0.02)})
    return sim.data.qpos.copy(), sim.data.qvel.copy()


def test_same_seed_and_commands_give_bit_identical_states(sim: AirHockeySim) -> None:
    q1, v1 = _play(sim, 5)
    other = AirHockeySim()
    q2, v2 = _play(other, 5)
    q3, v3 = _play(sim, 5)
    np.testing.assert_array_equal(q1, q2)
    np.testing.assert_array_equal(v1, v2)
    np.testing.assert_array_equal(q1, q3)
    np.testing.assert_array_equal(v1, v3)
    q4, _ = _play(sim, 6)  # another seed, another opponent pattern start is still the same
    assert q4.shape == q1.shape


@pytest.mark.parametrize("block", [True, False])
def test_goal_through_the_sim_restarts_the_puck_and_sends_robots_home(block: bool) -> None:
    cfg = load_sim_config()
    sim = AirHockeySim(dataclasses.replace(
        cfg, sim=dataclasses.replace(cfg.sim, block_commands_while_homing=block)))
    sim.reset("match", 0)
    sim.set_puck((0.6, 0.088), (2.0, 0.0))  # beside iiwa_2's mallet, into its goal
    events = []
    for _ in range(50):
        events += sim.step({"iiwa_1": _hold(sim)}).events
        if any(e.kind == "goal" for e in events):
            break
    goals = [e for e in events if e.kind == "goal"]
    assert len(goals) == 1 and goals[0].side == "iiwa_1"
    obs = sim.observe()
    assert obs.status.score["iiwa_1"] == 1
    restart = goals[0].restart_puck_table
    np.testing.assert_allclose(obs.puck_pos_table[:2], restart, atol=1e-9)
    np.testing.assert_array_equal(obs.puck_vel_table, np.zeros(3))
    assert restart[0] > 0.0  # the conceding robot's (iiwa_2's) half gets the puck
    # both robots are on their way home; with blocking, commands wait until they are
    # there (else a command ends the move home at once)
    res = sim.set_command("iiwa_1", _hold(sim))
    assert (res.accepted, res.reason) == ((False, "homing") if block else (True, ""))
    for _ in range(60):
        sim.step()
    assert sim.set_command("iiwa_1", _hold(sim)).accepted


def test_observe_reports_events_once(sim: AirHockeySim) -> None:
    sim.reset("defend", 3)
    seen = []
    for _ in range(600):
        obs = sim.step()
        seen += obs.events
        if obs.status.state == "done":
            break
    assert [e.kind for e in seen].count("episode_end") == 1
    assert sim.observe().events == []


def test_every_rejection_reason_is_documented(sim: AirHockeySim) -> None:
    from sim_bridge.sim import REJECT_REASONS

    sim.reset("hit", 0)
    sim.set_command("iiwa_2", _hold(sim))
    sim.set_command("iiwa_1", JointCommand(np.zeros(3), np.zeros(3), 1.0))
    seen = {reason for counts in sim.reject_counts.values() for reason in counts}
    assert seen == {"not_external", "wrong_length"}
    assert seen <= set(REJECT_REASONS)


def _violations_reference(state, robot) -> tuple[str, ...]:
    """The constraint checks written with numpy, as DESIGN.md section 3 states them."""
    ee = np.asarray(state.ee_pos_base, dtype=float)
    out = []
    if not (ee[0] >= robot.ee_x_min_base and abs(ee[1]) <= robot.ee_y_abs_max_base
            and abs(ee[2] - robot.ee_z_base) <= robot.ee_z_tol):
        out.append("ee_position")
    if not (state.wrist_pos_base[2] >= robot.link_z_min_base
            and state.elbow_pos_base[2] >= robot.link_z_min_base):
        out.append("wrist_elbow")
    if not np.all(np.abs(state.q) <= robot.limit_fraction * robot.q_max):
        out.append("joint_position")
    if not np.all(np.abs(state.dq) <= robot.limit_fraction * robot.dq_max):
        out.append("joint_velocity")
    return tuple(out)


def test_referee_fast_checks_equal_the_numpy_formula(sim: AirHockeySim) -> None:
    """Random states about every bound (some on it, some NaN): same verdicts."""
    from sim_bridge.referee import RobotCheckState, constraint_violations

    rng = np.random.default_rng(4)
    rb = sim.robot
    q_lim = rb.limit_fraction * rb.q_max
    dq_lim = rb.limit_fraction * rb.dq_max
    seen: set[tuple[str, ...]] = set()

    def near(bound: np.ndarray | float, shape: tuple[int, ...] = ()) -> np.ndarray:
        """Inside, on or just beyond +-bound; 2 % NaN."""
        v = np.asarray(bound) * rng.choice([0.5, 0.999, 1.0, 1.001], size=shape)
        return np.where(rng.random(shape) < 0.02, np.nan, v) * rng.choice([-1, 1], size=shape)

    for _ in range(2000):
        state = RobotCheckState(
            q=near(q_lim, (7,)),
            dq=near(dq_lim, (7,)),
            ee_pos_base=np.array([rb.ee_x_min_base + rng.choice([-1e-4, 0.0, 0.1]),
                                  float(near(rb.ee_y_abs_max_base)),
                                  rb.ee_z_base + float(near(rb.ee_z_tol))]),
            wrist_pos_base=np.array([0.3, 0.0, rb.link_z_min_base + rng.choice([-1e-4, 0.0, 0.3])]),
            elbow_pos_base=np.array([0.2, 0.0, rb.link_z_min_base + rng.choice([-1e-4, 0.0, 0.4])]),
        )
        got = constraint_violations(state, rb)
        assert got == _violations_reference(state, rb)
        seen.add(got)
    assert len(seen) >= 12  # most combinations of the four types occurred


def test_the_sim_can_drive_the_baseline_agent_as_the_far_robot(sim: AirHockeySim) -> None:
    with pytest.raises(ConfigError, match="unknown opponent"):
        sim.reset("match", 0, opponent="nobody")
    obs = sim.reset("match", 0, opponent="baseline")
    assert sim.opponent == "baseline"
    # a puck at rest in the far robot's hit range: the baseline smashes it toward us
    sim.set_puck(np.array([0.45, 0.1, 0.0]), np.zeros(3))
    vx = []
    for _ in range(150):
        obs = sim.step({"iiwa_1": _hold(sim)})
        vx.append(obs.puck_vel_table[0])
    assert min(vx) < -0.5
    # iiwa_2 takes no commands from outside while the sim drives it
    assert not sim.validate_command("iiwa_2", _hold(sim)).accepted
    assert sim.validate_command("iiwa_2", _hold(sim)).reason == "not_external"
    # the task's own opponent again without the override
    sim.reset("match", 0)
    assert sim.opponent == "external"
