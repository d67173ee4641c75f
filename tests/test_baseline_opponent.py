"""The challenge's baseline agent as the built-in opponent: perception, tactics, motion."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from airli_ros.core.geometry import load_robot, load_table
from airli_ros.core.kinematics import IiwaKinematics
from airli_ros.jobs.players import BaselinePlayer, player_obs, sim_command
from sim_bridge.baseline_opponent import BaselineOpponent, _Segment, load_opponent_config
from sim_bridge.sim import AirHockeySim


@pytest.fixture(scope="module")
def sim() -> AirHockeySim:
    return AirHockeySim()


@pytest.fixture(scope="module")
def kin() -> IiwaKinematics:
    return IiwaKinematics(load_robot())


def _opponent(kin: IiwaKinematics, **changes: object) -> BaselineOpponent:
    cfg = dataclasses.replace(load_opponent_config(), **changes)
    return BaselineOpponent(cfg, kin, load_table())


def _play(sim: AirHockeySim, player: BaselinePlayer, puck_xy: tuple[float, float],
          puck_v: tuple[float, float], ticks: int) -> list[dict]:
    """Play the far robot for ``ticks`` from a puck set in the table frame; one row a tick."""
    table = sim.table
    obs = sim.reset("match", 0)
    player.reset(player_obs(obs, "iiwa_2", table))
    sim.set_puck(np.array([*puck_xy, 0.0]), np.array([*puck_v, 0.0]))
    obs = sim.observe()
    rows = []
    for _ in range(ticks):
        po = player_obs(obs, "iiwa_2", table)
        q, dq = player.command(po)
        rows.append({"t": obs.t, "state": player.state, "puck": po.puck_pos[:2].copy(),
                     "puck_v": po.puck_vel.copy(), "mallet": player._impl._p.copy(),
                     "mallet_v": player._impl._v.copy(), "q": q, "dq": dq,
                     "goal": any(e.kind == "goal" for e in obs.events)})
        obs = sim.step({"iiwa_2": sim_command(player, obs.t, q, dq, sim.agent_dt)})
    return rows


def test_segment_meets_both_ends_and_brakes_to_rest_after() -> None:
    p0, v0, p1, v1 = np.array([0.6, 0.1]), np.array([0.2, -0.3]), np.array([0.9, -0.2]), np.array([1.0, 0.5])
    seg = _Segment(2.0, p0, v0, p1, v1, 0.4, brake=10.0)
    for t, (p, v) in ((2.0, (p0, v0)), (2.4, (p1, v1))):
        np.testing.assert_allclose(seg.at(t)[0], p, atol=1e-12)
        np.testing.assert_allclose(seg.at(t)[1], v, atol=1e-12)
    # past the end: braking at 10 m/s^2 stops a 1.118 m/s mallet in 0.112 s, 6.25 cm on
    speed = float(np.linalg.norm(v1))
    p_rest, v_rest = seg.at(2.4 + 0.5)
    np.testing.assert_allclose(v_rest, 0.0, atol=1e-12)
    assert np.linalg.norm(p_rest - p1) == pytest.approx(speed**2 / 20.0, rel=1e-9)
    speed_peak, acc_peak = seg.peaks()
    assert speed_peak >= speed and acc_peak > 0.0


def test_tracker_estimates_a_slide_and_counts_the_approach_after_four_ticks(kin) -> None:
    op = _opponent(kin)
    v = np.array([-1.5, 0.4])
    counts = []
    for k in range(20):
        op._observe(np.array([1.9, 0.0]) + v * 0.02 * k)
        counts.append(op._counts["approaching"])
    np.testing.assert_allclose(op.estimate[1], v, atol=0.05)
    assert counts[:4] == [0, 1, 2, 3]  # the first sample only starts the filter
    assert not op._is("approaching") or counts.index(4) == 4
    assert op._is("approaching")


def test_prediction_stops_at_the_line_and_mirrors_at_a_rim(kin) -> None:
    op = _opponent(kin)
    v = np.array([-1.0, 1.0])
    for k in range(30):
        op._observe(np.array([1.8, 0.3]) + v * 0.02 * (k - 29))
    p, pv, t = op.predict(1.0, stop_x=0.8)
    wall = op.table.y_rim - op.table.puck_radius
    assert t == pytest.approx(1.0, abs=0.02)       # the line is 1.0 m away at 1 m/s
    # 0.3 + 1.0 mirrored at the rim, within the tracker's few cm/s of velocity error
    assert p[1] == pytest.approx(2 * wall - 1.3, abs=0.05)
    assert pv[1] == pytest.approx(-1.0, abs=0.05)


def test_a_straight_shot_is_met_at_the_defence_line(sim, kin) -> None:
    player = BaselinePlayer(kin, sim.table)
    rows = _play(sim, player, (-0.4, 0.05), (2.0, 0.0), 60)
    states = [r["state"] for r in rows]
    first = states.index("defend")
    assert 4 <= first <= 6  # 80 ms of approach seen, then the decision
    assert not any(r["goal"] for r in rows)
    # where the puck reaches the mallet, in the opponent's frame: the puck is turned
    # back or aside (its x velocity no longer toward the goal at 1.8 m/s)
    hit = next(r for r in rows if np.linalg.norm(r["puck"] - r["mallet"]) < 0.085)
    assert 0.78 <= hit["mallet"][0] <= 1.0
    assert rows[-1]["puck_v"][0] > -1.0


def test_a_static_puck_in_range_is_smashed_toward_the_far_goal(sim, kin) -> None:
    player = BaselinePlayer(kin, sim.table)
    rows = _play(sim, player, (0.45, 0.1), (0.0, 0.0), 120)  # opponent frame x = 1.06
    states = [r["state"] for r in rows]
    assert "smash" in states and states.index("smash") <= 6
    after = [r for r in rows if r["puck_v"][0] > 0.3]
    assert after, "the puck never left toward our goal"
    v = after[5]["puck_v"]
    assert np.degrees(abs(np.arctan2(v[1], v[0]))) < 20.0  # roughly at the far goal
    # its mallet reached the baseline's hit speed (1.2 m/s, less where the plan was slowed)
    assert max(np.linalg.norm(r["mallet_v"]) for r in rows) == pytest.approx(1.2, rel=0.15)


def test_a_tactic_holds_for_the_minimum_dwell(sim, kin) -> None:
    player = BaselinePlayer(kin, sim.table)
    rows = _play(sim, player, (-0.4, 0.0), (2.0, 0.0), 150)
    states = [r["state"] for r in rows]
    switches = [k for k in range(1, len(states)) if states[k] != states[k - 1]]
    assert len(switches) >= 2
    cfg = load_opponent_config()
    # a switch back to READY may come at a finished plan; any other waits out the dwell
    for a, b in zip(switches, switches[1:]):
        if states[b] != "ready":
            assert b - a > cfg.switch_min_steps


def test_commands_stay_inside_the_joint_limits(sim, kin) -> None:
    robot = kin.robot
    q_lim = robot.q_max * robot.limit_fraction
    dq_lim = robot.dq_max * load_opponent_config().joint_speed_fraction
    for puck, v in (((-0.4, 0.3), (3.0, -1.0)), ((0.6, -0.35), (0.0, 0.0)), ((0.85, 0.2), (0.0, 0.0))):
        rows = _play(sim, BaselinePlayer(kin, sim.table), puck, v, 150)
        q = np.array([r["q"] for r in rows])
        dq = np.array([r["dq"] for r in rows])
        assert np.all(np.abs(q) <= q_lim + 1e-9)
        assert np.all(np.abs(dq) <= dq_lim + 1e-6)


def test_one_tactic_only_as_in_the_single_skill_tasks(sim, kin) -> None:
    player = BaselinePlayer(kin, sim.table, task="defend")
    rows = _play(sim, player, (0.45, 0.1), (0.0, 0.0), 60)  # a puck it would smash
    assert {r["state"] for r in rows} == {"ready"}


def test_an_unseen_puck_keeps_it_playing_on_its_estimate(kin) -> None:
    op = _opponent(kin)
    q = kin.robot.q_home_array
    for k in range(10):
        q, _ = op.step(0.02 * k, np.array([1.9 - 0.04 * k, 0.0]), None, q)
    for k in range(10, 15):
        q, dq = op.step(0.02 * k, np.array([np.nan, 0.0]), None, q)
        assert np.all(np.isfinite(q)) and np.all(np.isfinite(dq))
    # the estimate ran on at the tracked speed
    assert op.estimate[0][0] == pytest.approx(1.9 - 0.04 * 14, abs=0.01)
