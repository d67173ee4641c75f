"""bench/goalie.py: a shot's outcome against the built-in opponents and one standing still."""

from __future__ import annotations

import dataclasses

import pytest

from airli_ros.core.geometry import load_robot, load_table
from airli_ros.core.kinematics import IiwaKinematics
from airli_ros.jobs.players import BaselinePlayer
from benches import load_bench
from sim_bridge.baseline_opponent import BaselineOpponent, load_opponent_config
from sim_bridge.sim import AirHockeySim

goalie = load_bench("goalie")


@pytest.fixture(scope="module")
def sim() -> AirHockeySim:
    return AirHockeySim()


def test_still_goalie_covers_the_middle_and_a_bank_gets_past(sim: AirHockeySim) -> None:
    still = goalie._Still()
    # straight at the middle of the mouth: the mallet at home is in the way
    assert goalie.shoot(sim, still, (-0.4, 0.0), 2.0, 0.0, 0, 2.0) == "blocked"
    # banked off the +y rim into the middle of the mouth: it comes in past the mallet's edge
    assert goalie.shoot(sim, still, (-0.4, 0.0), 2.0, 0.0, 1, 2.0) == "goal"


def test_the_moving_goalie_blocks_that_bank(sim: AirHockeySim) -> None:
    opponent = BaselinePlayer(IiwaKinematics(load_robot()), load_table(), style="goalie")
    assert goalie.shoot(sim, opponent, (-0.4, 0.0), 2.0, 0.0, 1, 2.0) == "blocked"


def test_a_fast_shot_from_the_side_beats_the_baseline_at_times_never_the_goalie(
        sim: AirHockeySim) -> None:
    kin, table = IiwaKinematics(load_robot()), load_table()
    shot = ((-0.4, 0.3), 4.0, 0.0, 0, 2.0)  # 4 m/s straight at the middle of the mouth
    baseline = []
    for seed in range(8):  # the baseline's observation noise decides some of its blocks
        player = BaselinePlayer(kin, table)
        player._impl = BaselineOpponent(dataclasses.replace(load_opponent_config(), seed=seed),
                                        kin, table)
        baseline.append(goalie.shoot(sim, player, *shot))
    assert 1 <= baseline.count("goal") <= 4
    assert goalie.shoot(sim, BaselinePlayer(kin, table, style="goalie"), *shot) == "blocked"
