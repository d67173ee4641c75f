"""bench/goalie.py: a shot's outcome against the built-in opponent and one standing still."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

from airli_ros.core.geometry import load_robot, load_table
from airli_ros.core.kinematics import IiwaKinematics
from airli_ros.jobs.players import BaselinePlayer
from sim_bridge.sim import AirHockeySim

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("goalie_bench", ROOT / "bench" / "goalie.py")
assert _spec is not None and _spec.loader is not None
goalie = importlib.util.module_from_spec(_spec)
sys.modules["goalie_bench"] = goalie
_spec.loader.exec_module(goalie)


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
    opponent = BaselinePlayer(IiwaKinematics(load_robot()), load_table())
    assert goalie.shoot(sim, opponent, (-0.4, 0.0), 2.0, 0.0, 1, 2.0) == "blocked"
