"""The whole pipeline in one process against the MuJoCo sim: limits, bad input, a shot."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from airli_ros.core.agent import AgentObs, AgentPlayer, load_agent_config, task_mode
from airli_ros.core.geometry import load_robot, load_table
from airli_ros.core.modes import Mode
from airli_ros.jobs.players import player_obs, sim_command
from sim_bridge.sim import AirHockeySim

ROBOT = load_robot()
TABLE = load_table()
Q_LIM = ROBOT.limit_fraction * ROBOT.q_max
DQ_LIM = ROBOT.limit_fraction * ROBOT.dq_max


@pytest.fixture(scope="module")
def player() -> AgentPlayer:
    return AgentPlayer.default(seed=0)


def _play(player: AgentPlayer, sim: AirHockeySim, steps: int) -> tuple[list, list, float]:
    obs = sim.observe()
    cmds, modes = [], []
    vx_max = 0.0
    for _ in range(steps):
        q, dq = player.command(player_obs(obs, "iiwa_1", TABLE))
        cmds.append((q.copy(), dq.copy()))
        modes.append(player.last.decision.mode)
        obs = sim.step({"iiwa_1": sim_command(player, obs.t, q, dq, sim.agent_dt)})
        vx_max = max(vx_max, float(obs.puck_vel_table[0]))
        if obs.status.state == "done":
            break
    return cmds, modes, vx_max


def test_a_resting_puck_is_shot_toward_the_opponent_within_limits(player: AgentPlayer) -> None:
    sim = AirHockeySim()
    obs = sim.reset("hit", 3)
    sim.set_puck((-0.45, 0.05), (0.0, 0.0))
    player.reset(player_obs(sim.observe(), "iiwa_1", TABLE))
    cmds, modes, vx_max = _play(player, sim, 150)
    obs = sim.observe()
    assert Mode.SHOOT in modes
    assert vx_max > 0.5  # [m/s] the shot sent the puck toward the opponent
    for q, dq in cmds:
        assert np.all(np.abs(q) <= Q_LIM + 1e-9) and np.all(np.abs(dq) <= DQ_LIM + 1e-9)
    v = obs.status.violations["iiwa_1"]
    assert v["ee_position"] == v["joint_position"] == v["joint_velocity"] == v["wrist_elbow"] == 0


def test_bad_observations_never_break_a_limit(player: AgentPlayer) -> None:
    sim = AirHockeySim()
    obs = sim.reset("defend", 5)
    player.reset(player_obs(obs, "iiwa_1", TABLE))
    agent = player.agent
    rng = np.random.default_rng(0)
    q = ROBOT.q_home_array.copy()
    dq = np.zeros(7)
    bad_cases = [
        (np.array([math.nan, 0.0, 0.0]), q, dq),
        (np.array([1.0, 0.0, 0.0]), np.full(7, math.nan), dq),
        (np.array([1.0, 0.0, 0.0]), q, np.full(7, math.inf)),
        (np.array([50.0, -50.0, 0.0]), q, dq),
        (np.array([1.0, 0.0, 0.0]), q[:5], dq),
    ]
    t = 1.0
    for k in range(60):
        pos, qq, dqq = bad_cases[k % len(bad_cases)]
        pos = pos + rng.normal(0, 1e-3, 3)
        step = agent.step(AgentObs(puck_pos=pos, puck_stamp=t, q=qq, dq=dqq), t)
        assert np.all(np.isfinite(step.command.q_cmd)) and np.all(np.isfinite(step.command.dq_cmd))
        assert np.all(np.abs(step.command.q_cmd) <= Q_LIM + 1e-9)
        assert np.all(np.abs(step.command.dq_cmd) <= DQ_LIM + 1e-9)
        t += 0.02
    assert agent.counters.bad_joint_state > 0


def test_eval_job_writes_a_consistent_report(tmp_path) -> None:
    from airli_ros.cli import main

    out = tmp_path / "ev"
    assert main(["eval", "--task", "defend", "--episodes", "2", "--player", "baseline",
                 "--quiet", "--out", str(out)]) == 0
    episodes = json.loads((out / "episodes.json").read_text())
    assert len(episodes) == 2
    rate = sum(e["success"] for e in episodes) / 2
    report = (out / "report.md").read_text()
    assert f"| success_rate | {rate:.4g} |" in report
    assert (out / "defend_episodes.png").stat().st_size > 10_000


def test_an_episode_does_not_depend_on_the_episodes_before_it() -> None:
    from airli_ros.jobs.eval import run_episodes

    after, _ = run_episodes("hit", 3, 2000, "airli", progress=False, keep_traces=0)
    alone, _ = run_episodes("hit", 1, 2002, "airli", progress=False, keep_traces=0)
    assert after[2].seed == alone[0].seed == 2002
    assert (after[2].steps, after[2].success, after[2].reason) == (alone[0].steps, alone[0].success,
                                                                   alone[0].reason)
    assert after[2].compute_mean_ms > 0.0 and after[2].steps > 20


@pytest.mark.parametrize("task, mode, planned", [
    ("prepare", Mode.SHOOT, Mode.PREPARE),  # the selector's hit region is wider than the task's box
    ("prepare", Mode.PREPARE, Mode.PREPARE),
    ("defend", Mode.SHOOT, Mode.HOME),
    ("defend", Mode.PREPARE, Mode.PREPARE),
    ("hit", Mode.SHOOT, Mode.SHOOT),
    (None, Mode.DEFEND, Mode.DEFEND),
])
def test_task_mode_table(task: str | None, mode: Mode, planned: Mode) -> None:
    cfg = load_agent_config()
    assert cfg.prepare_for_shoot and not cfg.shoot_in_prepare and not cfg.shoot_in_defend
    assert task_mode(cfg, task, mode) == planned
    # without prepare_for_shoot a SHOOT the prepare task may not make goes home, as in defend
    assert task_mode(replace(cfg, prepare_for_shoot=False), "prepare", Mode.SHOOT) == Mode.HOME


@pytest.mark.parametrize("vx, planned", [
    (-0.3, Mode.DEFEND),   # a slow puck still sliding toward our end is stopped
    (-0.04, Mode.HOME),    # within defend_for_shoot_vx of rest: left alone
    (0.2, Mode.HOME),      # moving away
    (math.nan, Mode.HOME),  # no valid belief
])
def test_a_sliding_puck_the_defend_task_may_not_shoot_is_defended(vx: float, planned: Mode) -> None:
    cfg = load_agent_config()
    assert cfg.defend_for_shoot and cfg.defend_for_shoot_vx == pytest.approx(0.05)
    assert task_mode(cfg, "defend", Mode.SHOOT, vx) == planned
    assert task_mode(replace(cfg, defend_for_shoot=False), "defend", Mode.SHOOT, vx) == Mode.HOME
    assert task_mode(cfg, "hit", Mode.SHOOT, vx) == Mode.SHOOT  # the other tasks as before
    assert task_mode(cfg, "prepare", Mode.SHOOT, vx) == Mode.PREPARE


def _still_puck_steps(agent, task: str | None, puck_xy: list[float], n: int,  # type: ignore[no-untyped-def]
                      opponent_mallet: np.ndarray | None = None) -> list:
    """``n`` agent ticks of 20 ms (after a reset, with ``task``) with the puck still at
    ``puck_xy`` and the arm held at home: (t, AgentStep) pairs."""
    agent.reset(0.0)
    agent.set_task(task)
    q = ROBOT.q_home_array.copy()
    out = []
    for k in range(n):
        t = 0.02 * k
        out.append((t, agent.step(AgentObs(puck_pos=np.array([*puck_xy, 0.0]), puck_stamp=t, q=q,
                                           dq=np.zeros(7), opponent_mallet=opponent_mallet), t)))
    return out


@pytest.mark.parametrize(("task", "fed"), [("hit", False), ("match", True), (None, True)])
def test_the_opponents_mallet_reaches_the_shot_planner_except_in_the_hit_task(
        player: AgentPlayer, task: str | None, fed: bool) -> None:
    agent = player.agent
    steps = _still_puck_steps(agent, task, [1.0, 0.0], 10, opponent_mallet=np.array([2.37, 0.05]))
    t = steps[-1][0] + 0.02
    pred = agent.s.planner.opponent.predict(t, t + 0.3)
    assert (pred is not None) == fed
    if fed:
        np.testing.assert_allclose(pred, [2.37, 0.05], atol=1e-9)
    agent.set_task(None)


@pytest.mark.parametrize(("task", "pulls"), [("hit", True), ("match", False), (None, False)])
def test_a_deep_resting_puck_is_pulled_before_the_shot_only_in_the_hit_task(
        player: AgentPlayer, task: str | None, pulls: bool) -> None:
    agent = player.agent
    reasons = [(s.decision.mode, s.plan.mode, s.plan.reason)
               for _, s in _still_puck_steps(agent, task, [1.26, 0.02], 15)]
    shoot = [r for r in reasons if r[0] == Mode.SHOOT]
    assert len(shoot) >= 5  # the selector calls the deep resting puck shootable
    assert all(r[2].startswith("pull: ") and r[1] == Mode.PREPARE for r in shoot) is pulls, shoot[-1]
    assert any(r[2].startswith("pull: ") for r in shoot) is pulls
    agent.set_task(None)
