"""Players that drive one robot of the in-process sim from its own observations.

A player sees what the real robot would: the puck pose and velocity estimate in
its own base frame (from the sim's mocap truth here), its own joint positions and
velocities, and time; it returns the joint command for t + 20 ms.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from airli_ros.core.geometry import TableGeometry
from airli_ros.core.kinematics import IiwaKinematics

__all__ = ["PlayerObs", "Player", "BaselinePlayer", "player_obs", "sim_command"]


@dataclass(frozen=True)
class PlayerObs:
    """One robot's view of the table, in its own base frame."""

    t: float                    # [s]
    puck_pos: np.ndarray        # (3,) x, y [m], yaw [rad]
    puck_vel: np.ndarray        # (2,) [m/s]
    q: np.ndarray               # (7,) [rad]
    dq: np.ndarray              # (7,) [rad/s]
    opponent_mallet: np.ndarray  # (2,) [m] the other robot's mallet


class Player(Protocol):
    """A player of the in-process sim.

    ``command`` returns (q, dq) for ``obs.t + command_lead + agent_dt``, to be
    reached from the state at ``obs.t + command_lead`` (0: from the state now; see
    :func:`sim_command`).
    """

    name: str
    command_lead: float

    def reset(self, obs: PlayerObs) -> None: ...

    def command(self, obs: PlayerObs) -> tuple[np.ndarray, np.ndarray]: ...


def player_obs(sim_obs: object, robot: str, table: TableGeometry) -> PlayerObs:
    """Convert a sim observation to one robot's own-frame view."""
    o = sim_obs  # SimObservation; typed loosely to keep this module free of mujoco
    r = o.robots[robot]  # type: ignore[attr-defined]
    other = "iiwa_2" if robot == "iiwa_1" else "iiwa_1"
    p = np.asarray(o.puck_pos_table, dtype=float)  # type: ignore[attr-defined]
    v = np.asarray(o.puck_vel_table[:2], dtype=float)  # type: ignore[attr-defined]
    m_other = np.asarray(o.robots[other].mallet_pos_table, dtype=float)  # type: ignore[attr-defined]
    if robot == "iiwa_1":
        pos = np.array([*table.table_to_base(p[:2]), p[2]])
        vel = v.copy()
        mo = table.table_to_base(m_other[:2])
    else:
        pos = np.array([*table.table_to_opponent_base(p[:2]), p[2] + np.pi])
        vel = -v
        mo = table.table_to_opponent_base(m_other[:2])
    return PlayerObs(t=float(o.t), puck_pos=pos, puck_vel=vel, q=r.q.copy(), dq=r.dq.copy(),  # type: ignore[attr-defined]
                     opponent_mallet=mo)


def sim_command(  # type: ignore[no-untyped-def]
    player: Player, t: float, q: np.ndarray, dq: np.ndarray, dt: float
):
    """The sim's joint command for ``player``'s (q, dq) of the tick at ``t`` [s].

    Due at ``t + command_lead + dt`` and meant to start at ``t + command_lead``: with a
    lead the command queues behind the one in flight, as the joint QP node's stamp asks
    the robot's controller to.
    """
    from sim_bridge.sim import JointCommand  # here: this module stays free of mujoco

    lead = float(player.command_lead)
    return JointCommand(q=q, dq=dq, t_target=t + lead + dt, t_start=t + lead)


class BaselinePlayer:
    """A built-in rule-based player: the challenge's baseline agent, or the goalkeeper.

    Args:
        kinematics: the arm model.
        table: table geometry.
        style: ``"baseline"`` (:mod:`sim_bridge.baseline_opponent`, params/opponent.yaml)
            or ``"goalie"`` (:class:`sim_bridge.opponent.GoalieOpponent`,
            params/opponent_goalie.yaml).
        task: a single-skill task (``"hit"``, ``"defend"``, ``"prepare"``) the baseline
            plays with that tactic only, as in the challenge; None: all tactics.
    """

    command_lead = 0.0

    def __init__(self, kinematics: IiwaKinematics, table: TableGeometry,
                 style: str = "baseline", task: str | None = None) -> None:
        if style == "baseline":
            from sim_bridge.baseline_opponent import BaselineOpponent, load_opponent_config

            only = {"hit": "smash", "defend": "defend", "prepare": "prepare"}.get(task or "")
            self._impl = BaselineOpponent(load_opponent_config(), kinematics, table, only=only)
        elif style == "goalie":
            from sim_bridge.opponent import GoalieOpponent, load_goalie_config

            self._impl = GoalieOpponent(load_goalie_config(), kinematics, table)
        else:
            raise ValueError(f"style must be 'baseline' or 'goalie', not {style!r}")
        self.name = style

    def reset(self, obs: PlayerObs) -> None:
        self._impl.reset(obs.q, obs.t)

    def command(self, obs: PlayerObs) -> tuple[np.ndarray, np.ndarray]:
        return self._impl.step(obs.t, obs.puck_pos[:2], obs.puck_vel, obs.q)

    @property
    def state(self) -> str:
        return self._impl.state
