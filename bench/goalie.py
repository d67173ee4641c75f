"""Shots past the built-in opponents: how many shots from our half their goalkeeping lets in.

The puck is set at a point of our hit region with a speed toward a point of the
opponent's goal mouth, directly or banked off either side rim (mirror images), and a
built-in opponent plays it from rest at home: the challenge's baseline agent
(``sim_bridge/baseline_opponent.py``, the match's default far robot) and the goalkeeper
(``sim_bridge/opponent.py``: true puck state, re-targeted every tick). Each shot ends
with a goal, a block (the puck comes back, vx < 0) or neither within ``--seconds``
(mostly a puck turned aside that stays in the far half). A last row holds the far
robot still at home (its mallet's cover of the mouth, no reaction), a reference for
how much of the goalkeeping is its motion.

No target: this measures the opponents, not airli (see NOTES.md, sessions 6 and 8).

Usage: .venv/bin/python bench/goalie.py [--quick] [--speeds 1.5,2,3,4] [--seconds 2]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from airli_ros.core.geometry import load_robot, load_table  # noqa: E402
from airli_ros.core.kinematics import IiwaKinematics  # noqa: E402
from airli_ros.jobs.players import BaselinePlayer, Player, player_obs, sim_command  # noqa: E402
from sim_bridge.sim import AirHockeySim  # noqa: E402

STARTS = ((-0.4, 0.0), (-0.4, 0.3), (-0.6, -0.2))  # [m] puck at the shot, table frame
AIMS = (-0.08, 0.0, 0.08)                          # [m] aim point's y on the goal line
BANKS = (-1, 0, 1)                                 # off the -y rim, direct, off the +y rim


class _Still:
    """The far robot holding its home pose."""

    name = "still"
    command_lead = 0.0

    def reset(self, obs) -> None:  # type: ignore[no-untyped-def]
        self._q = obs.q.copy()

    def command(self, obs):  # type: ignore[no-untyped-def]
        return self._q, np.zeros(7)


def shoot(sim: AirHockeySim, opponent: Player, start: tuple[float, float], speed: float,
          aim_y: float, bank: int, seconds: float) -> str:
    """'goal', 'blocked' or 'none' for one shot against ``opponent`` (a player of iiwa_2)."""
    table = sim.table
    obs = sim.reset("match", 0)
    opponent.reset(player_obs(obs, "iiwa_2", table))
    wall = table.y_rim - table.puck_radius
    target_y = aim_y if bank == 0 else 2.0 * wall * bank - aim_y
    d = np.array([table.x_rim - start[0], target_y - start[1]])
    d /= np.linalg.norm(d)
    sim.set_puck(np.array([start[0], start[1], 0.0]), np.array([*(speed * d), 0.0]))
    obs = sim.observe()
    for _ in range(int(round(seconds / sim.agent_dt))):
        q, dq = opponent.command(player_obs(obs, "iiwa_2", table))
        obs = sim.step({"iiwa_2": sim_command(opponent, obs.t, q, dq, sim.agent_dt)})
        if any(ev.kind == "goal" and ev.side == "iiwa_1" for ev in obs.events):
            return "goal"
        if obs.puck_vel_table[0] < 0.0:
            return "blocked"
    return "none"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speeds", default="1.5,2,3,4", help="puck speeds [m/s], comma-separated")
    ap.add_argument("--seconds", type=float, default=2.0, help="longest flight followed [s]")
    ap.add_argument("--quick", action="store_true", help="one speed, one start")
    args = ap.parse_args(argv)
    speeds = [2.0] if args.quick else [float(v) for v in args.speeds.split(",")]
    starts = STARTS[:1] if args.quick else STARTS
    table = load_table()
    sim = AirHockeySim()
    kin = IiwaKinematics(load_robot())
    players = {"baseline": BaselinePlayer(kin, table, style="baseline"),
               "goalie": BaselinePlayer(kin, table, style="goalie"),
               "still at home": _Still()}
    print(f"{'opponent':<18} {'speed':>6}  {'shots':>5} {'goals':>5} {'blocked':>7} {'none':>5}")
    for name, opponent in players.items():
        for speed in speeds:
            res = [shoot(sim, opponent, s, speed, a, b, args.seconds)
                   for s in starts for b in BANKS for a in AIMS]
            print(f"{name:<18} {speed:6.1f}  {len(res):5d} {res.count('goal'):5d} "
                  f"{res.count('blocked'):7d} {res.count('none'):5d}")
    print("starts (table frame): " + ", ".join(f"({x:+.1f}, {y:+.1f})" for x, y in starts)
          + f"; aims y {AIMS} on the goal line, direct and banked off each side rim")
    print("targets: 0/0 met (no target: a measurement of the opponent)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
