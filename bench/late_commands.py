"""Limits under realtime timing: the in-process agent with late ticks, stale joint states and
late commands, against the sim's low-level controller.

In the realtime graph the joint command reaches the robot milliseconds after its stamp,
the joint state the QP planned from is milliseconds old, and the 50 Hz tick itself wanders.
This bench reproduces that in process, deterministically: the physics is stepped 1 ms at a
time; each tick is taken ``tick`` ms after its slot, from the joint state observed ``js`` ms
before the tick, and its command (stamped as the joint QP node stamps it, at the tick plus
the QP's ``lead``; the point due 20 ms after the stamp, as the bridge reads it) is handed
to the controller ``cmd`` ms later (in a last row, 5 % of the commands are held up by a
20-60 ms stall, and those after it wait behind it). Delays are uniform in the ranges of
each row, drawn from the episode's seed. With ``continuation`` the command carries the
joint QP node's second point (``core.joint_qp.continuation``). ``--lead 0`` plans each
command from the tick instead (the controller then joins a late command's path with a
jump). ``--row TEXT`` runs only the rows whose name contains TEXT.

Reported per row: episodes, task successes, referee steps (20 ms) that broke each limit, the
largest observed joint speed over its limit. Target (issue 8): no limit broken in any row.

Usage: .venv/bin/python bench/late_commands.py [--task hit] [--episodes 5] [--quick]
       [--row TEXT]
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
from dataclasses import dataclass, replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from airli_ros.core.agent import AgentPlayer  # noqa: E402
from airli_ros.core.geometry import load_table  # noqa: E402
from airli_ros.core.joint_qp import continuation  # noqa: E402
from airli_ros.jobs.players import player_obs  # noqa: E402
from sim_bridge.sim import AirHockeySim, JointCommand  # noqa: E402

DT = 0.02                   # [s] control period
MAX_T = 12.0                # [s] longest episode
SEED0 = 3000                # first episode seed (held out from the eval seeds)
KINDS = ("ee_position", "joint_position", "joint_velocity", "wrist_elbow")


@dataclass(frozen=True)
class Timing:
    """One row: delay ranges [s] and whether commands carry the continuation point."""

    name: str
    tick: tuple[float, float] = (0.0, 0.0)   # tick taken this long after its slot
    js: tuple[float, float] = (0.0, 0.0)     # joint state this old at the tick
    cmd: tuple[float, float] = (0.0, 0.0)    # command handed over this long after its stamp
    continuation: bool = True
    stall_p: float = 0.0                     # chance that a command is held up by a stall ...
    stall: tuple[float, float] = (0.02, 0.06)  # ... this long (the ones after wait behind it)


ROWS = (
    Timing("on time"),
    Timing("commands 1-14 ms late, one point", cmd=(0.001, 0.014), continuation=False),
    Timing("commands 1-14 ms late", cmd=(0.001, 0.014)),
    Timing("ticks 0-8 ms late, joint states 0-4 ms old", tick=(0.0, 0.008), js=(0.0, 0.004)),
    Timing("all three", tick=(0.0, 0.008), js=(0.0, 0.004), cmd=(0.001, 0.014)),
    Timing("all three, 5 % of commands stalled 20-60 ms", tick=(0.0, 0.008), js=(0.0, 0.004),
           cmd=(0.001, 0.014), stall_p=0.05),
)


def run_episode(sim: AirHockeySim, task: str, seed: int, timing: Timing,
                lead: float | None = None) -> dict[str, float]:
    """One episode under ``timing``; the referee's violation counts, success, worst speed.

    ``lead`` [s] replaces the joint QP's ``lead`` (None: params/control.yaml's).
    """
    table = load_table()
    rng = np.random.default_rng(seed)
    obs = sim.reset(task, seed)
    player = AgentPlayer.default(seed=seed, task=task)
    if lead is not None:
        qp = player.agent.s.qp
        qp.config = replace(qp.config, lead=lead)
    lead = player.command_lead
    player.reset(player_obs(obs, "iiwa_1", table))
    q_lim = sim.robot.limit_fraction * sim.robot.q_max
    dq_lim = sim.robot.limit_fraction * sim.robot.dq_max
    past: collections.deque = collections.deque(maxlen=16)   # (t, observation) per ms
    past.append((sim.t, obs))
    pending: list[tuple[float, JointCommand]] = []
    dq_prev = None
    worst = 0.0
    k = 1
    next_tick = DT + rng.uniform(*timing.tick)
    while obs.status.state != "done" and sim.t < MAX_T:
        sim.step_physics(1)
        obs = sim.observe()
        past.append((sim.t, obs))
        worst = max(worst, float(np.max(np.abs(obs.robots["iiwa_1"].dq) / dq_lim)))
        for item in [p for p in pending if p[0] <= sim.t + 1e-9]:
            sim.set_command("iiwa_1", item[1])
            pending.remove(item)
        if sim.t + 1e-9 < next_tick:
            continue
        t = sim.t
        age = rng.uniform(*timing.js)
        seen = min(past, key=lambda p: abs(p[0] - (t - age)))[1]
        q, dq = player.command(replace(player_obs(seen, "iiwa_1", table), t=t))
        after = continuation(q, dq, dq_prev, DT, q_lim, dq_lim) if timing.continuation else None
        dq_prev = dq
        cmd = JointCommand(q=q, dq=dq, t_target=t + lead + DT, t_start=t + lead,
                           next_q=after[0] if after else None,
                           next_dq=after[1] if after else None, next_t_target=t + lead + 2 * DT)
        delay = rng.uniform(*timing.cmd)
        if timing.stall_p > 0.0 and rng.uniform() < timing.stall_p:
            delay = rng.uniform(*timing.stall)
        # a command never overtakes the one before it (one pipeline)
        handed = max([t + delay] + [p[0] for p in pending])
        if handed <= t:
            sim.set_command("iiwa_1", cmd)
        else:
            pending.append((handed, cmd))
        k += 1
        next_tick = k * DT + rng.uniform(*timing.tick)
    st = obs.status
    out = {kind: float(st.violations["iiwa_1"][kind]) for kind in KINDS}
    out["success"] = float(bool(st.success))
    out["worst"] = worst
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="hit", choices=("hit", "defend", "prepare"))
    parser.add_argument("--episodes", type=int, default=5, help="episodes per row (default 5)")
    parser.add_argument("--quick", action="store_true", help="2 episodes per row")
    parser.add_argument("--row", action="append", metavar="TEXT",
                        help="run only the rows whose name contains TEXT (repeatable)")
    parser.add_argument("--lead", type=float, default=None,
                        help="[s] the joint QP's command lead (default: params/control.yaml)")
    args = parser.parse_args(argv)
    n = 2 if args.quick else args.episodes
    sim = AirHockeySim()
    lead = "control.yaml" if args.lead is None else f"{args.lead * 1e3:.0f} ms"
    print(f"limits under realtime timing: {args.task}, {n} episodes a row, "
          f"seeds {SEED0}..{SEED0 + n - 1}, command lead {lead}; "
          "referee steps (20 ms) that broke each limit")
    print(f"{'timing':44s} {'success':>7s} " + " ".join(f"{k:>14s}" for k in KINDS)
          + f" {'max |dq|/lim':>12s}")
    rows = [r for r in ROWS if not args.row or any(w in r.name for w in args.row)]
    if not rows:
        parser.error(f"no row matches {args.row}; rows: {[r.name for r in ROWS]}")
    met = 0
    for row in rows:
        totals: collections.Counter = collections.Counter()
        worst = 0.0
        for e in range(n):
            res = run_episode(sim, args.task, SEED0 + e, row, args.lead)
            worst = max(worst, res.pop("worst"))
            totals.update(res)
        met += sum(int(totals[kind]) for kind in KINDS) == 0
        print(f"{row.name:44s} {int(totals['success']):>3d}/{n:<3d} "
              + " ".join(f"{int(totals[k]):14d}" for k in KINDS) + f" {worst:12.2f}", flush=True)
    print(f"targets: {met}/{len(rows)} met (no limit broken in a row)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
