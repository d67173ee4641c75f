"""Play a match against the built-in opponent in the MuJoCo sim.

Prints the score, faults and penalty points, writes a summary (summary.json), a
picture (match.png: top view with puck and mallet traces, score over time) and an
mcap bag of the game (game.mcap) into the output directory.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["add_arguments", "run", "MatchResult", "play_match", "PLAYERS"]

PLAYERS = ("airli", "baseline", "goalie")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--minutes", type=float, default=3.0,
                   help="match length in sim minutes (default 3; 15 is the full match)")
    p.add_argument("--seed", type=int, default=0, help="seed of the match start")
    p.add_argument("--ours", choices=PLAYERS, default="airli",
                   help="who plays our robot (iiwa_1): the airli agent, the challenge's "
                        "baseline agent, or the goalkeeper")
    p.add_argument("--opponent", choices=PLAYERS, default="baseline",
                   help="who plays the far robot (iiwa_2); 'goalie' is a keeper far stronger "
                        "than the baseline (true puck state, re-targets every tick)")
    p.add_argument("--out", type=Path, default=None,
                   help="output directory (default runs/play-<time>)")
    p.add_argument("--record", type=Path, default=None, metavar="PATH",
                   help="where to write the game's mcap bag (default OUT/game.mcap)")
    p.add_argument("--no-bag", action="store_true", help="do not write the mcap bag")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


@dataclass
class MatchResult:
    """Outcome of one match."""

    seconds: float
    score: dict[str, int]
    faults: dict[str, int]
    penalty: dict[str, float]
    penalty_by_type: dict[str, dict[str, float]]
    violations: dict[str, dict[str, int]]
    compute_ms: dict[str, dict[str, float]]
    events: list[dict] = field(default_factory=list)
    winner: str = ""

    def table(self) -> str:
        lines = [f"{'':10s} {'iiwa_1 (ours)':>14s} {'iiwa_2 (opp)':>14s}"]
        for key, val in (("goals", self.score), ("faults", self.faults), ("penalty", self.penalty)):
            lines.append(f"{key:10s} {val['iiwa_1']:>14} {val['iiwa_2']:>14}")
        for k in ("mean", "max"):
            lines.append(f"{'ms ' + k:10s} {self.compute_ms['iiwa_1'][k]:>14.2f} "
                         f"{self.compute_ms['iiwa_2'][k]:>14.2f}")
        lines.append(f"winner: {self.winner or 'draw'}")
        return "\n".join(lines)


def _make_player(kind: str, kin, table):  # type: ignore[no-untyped-def]
    from airli_ros.jobs.players import BaselinePlayer

    if kind == "airli":
        from airli_ros.core.agent import AgentPlayer  # the full pipeline

        return AgentPlayer.default()
    return BaselinePlayer(kin, table, style=kind)


def play_match(
    minutes: float,
    seed: int,
    ours: str = "airli",
    opponent: str = "baseline",
    *,
    progress: bool = True,
    trace_every: int = 1,
    recorder: object | None = None,
) -> tuple[MatchResult, dict[str, np.ndarray]]:
    """Run one match in process; return the result and traces (table frame)."""
    from tqdm import tqdm

    from airli_ros.core.geometry import load_robot, load_table
    from airli_ros.core.kinematics import IiwaKinematics
    from airli_ros.jobs.players import player_obs, sim_command
    from sim_bridge.sim import AirHockeySim

    table = load_table()
    kin = IiwaKinematics(load_robot())
    sim = AirHockeySim()
    obs = sim.reset("match", seed)
    players = {"iiwa_1": _make_player(ours, kin, table), "iiwa_2": _make_player(opponent, kin, table)}
    for name, pl in players.items():
        pl.reset(player_obs(obs, name, table))
    steps = int(round(minutes * 60.0 / sim.agent_dt))
    dt = sim.agent_dt
    compute: dict[str, list[float]] = {n: [] for n in players}
    traces: dict[str, list] = {"t": [], "puck": [], "m1": [], "m2": []}
    events: list[dict] = []
    bar = tqdm(total=steps, disable=not progress, unit="step", desc="match")
    for k in range(steps):
        cmds = {}
        for name, pl in players.items():
            po = player_obs(obs, name, table)
            t0 = time.perf_counter()
            q, dq = pl.command(po)
            elapsed = time.perf_counter() - t0
            compute[name].append(elapsed)
            sim.referee.record_compute_time(name, elapsed)
            cmds[name] = sim_command(pl, obs.t, q, dq, dt)
        if recorder is not None:
            recorder.record(obs, cmds)  # type: ignore[attr-defined]
        obs = sim.step(cmds)
        for ev in obs.events:
            if ev.kind in ("goal", "fault", "fault_point", "puck_reset", "episode_end"):
                events.append({"t": round(ev.t, 3), "kind": ev.kind, "side": ev.side,
                               "detail": ev.detail})
                if ev.kind in ("goal", "fault_point", "fault") or ev.kind == "puck_reset":
                    s = obs.status.score
                    bar.set_postfix_str(f"{s['iiwa_1']}:{s['iiwa_2']}")
        if k % trace_every == 0:
            traces["t"].append(obs.t)
            traces["puck"].append(obs.puck_pos_table[:2].copy())
            traces["m1"].append(obs.robots["iiwa_1"].mallet_pos_table[:2].copy())
            traces["m2"].append(obs.robots["iiwa_2"].mallet_pos_table[:2].copy())
        bar.update(1)
        if obs.status.state == "done":
            break
    bar.close()
    st = obs.status
    winner = sim.referee.winner  # the higher score, and a penalty sum within the rule's bound
    result = MatchResult(
        seconds=float(obs.t),
        score=dict(st.score), faults=dict(st.faults), penalty=dict(st.penalty),
        penalty_by_type={k: dict(v) for k, v in st.penalty_by_type.items()},
        violations={k: dict(v) for k, v in st.violations.items()},
        compute_ms={n: {"mean": 1e3 * float(np.mean(c)) if c else 0.0,
                        "max": 1e3 * float(np.max(c)) if c else 0.0}
                    for n, c in compute.items()},
        events=events, winner=winner,
    )
    arr = {k: np.asarray(v) for k, v in traces.items()}
    return result, arr


def draw_match(result: MatchResult, traces: dict[str, np.ndarray], path: Path,
               title: str = "") -> None:
    """Top view of the table with the last 20 s of traces, and the score over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from airli_ros.core.geometry import load_table

    tab = load_table()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 5), gridspec_kw={"width_ratios": [2.2, 1]})
    ax.add_patch(Rectangle((-tab.x_rim, -tab.y_rim), tab.length, tab.width, fill=False, lw=2))
    for sx in (-1, 1):
        ax.plot([sx * tab.x_rim] * 2, [-tab.goal_half_width, tab.goal_half_width], "g", lw=5)
    ax.axvline(0, color="0.7", lw=1)
    t = traces["t"]
    sel = t >= (t[-1] - 20.0) if len(t) else slice(None)
    ax.plot(*traces["puck"][sel].T, ".", ms=1.5, color="k", label="puck (last 20 s)")
    ax.plot(*traces["m1"][sel].T, "-", lw=0.8, color="tab:red", label="our mallet (iiwa_1)")
    ax.plot(*traces["m2"][sel].T, "-", lw=0.8, color="tab:blue", label="opponent mallet (iiwa_2)")
    ax.set_aspect("equal")
    ax.set_xlim(-1.05, 1.05)
    ax.set_ylim(-0.6, 0.6)
    ax.set_xlabel("x [m] (table frame, toward the opponent)")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper center", fontsize=8, ncol=3, bbox_to_anchor=(0.5, 1.12))
    s1 = [0]
    s2 = [0]
    ts = [0.0]
    for ev in result.events:
        if ev["kind"] in ("goal", "fault_point"):
            ts.append(ev["t"])
            s1.append(s1[-1] + (ev["side"] == "iiwa_1"))
            s2.append(s2[-1] + (ev["side"] == "iiwa_2"))
    ts.append(result.seconds)
    s1.append(s1[-1])
    s2.append(s2[-1])
    ax2.step(ts, s1, where="post", color="tab:red", label="ours")
    ax2.step(ts, s2, where="post", color="tab:blue", label="opponent")
    ax2.set_xlabel("time [s]")
    ax2.set_ylabel("points")
    ax2.legend()
    ax2.set_title(f"score {result.score['iiwa_1']}:{result.score['iiwa_2']}  "
                  f"penalty {result.penalty['iiwa_1']:.1f}:{result.penalty['iiwa_2']:.1f}")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    out = args.out or Path("runs") / time.strftime("play-%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    recorder = None
    if not args.no_bag:
        from airli_ros.jobs.game_bag import GameBagRecorder

        bag_path = args.record or out / "game.mcap"
        recorder = GameBagRecorder(bag_path)
    t0 = time.perf_counter()
    try:
        result, traces = play_match(args.minutes, args.seed, args.ours, args.opponent,
                                    progress=not args.quiet, recorder=recorder)
    finally:
        if recorder is not None:
            recorder.close()
    wall = time.perf_counter() - t0
    draw_match(result, traces, out / "match.png",
               title=f"{args.ours} (iiwa_1) vs {args.opponent} (iiwa_2), seed {args.seed}")
    (out / "summary.json").write_text(json.dumps(result.__dict__, indent=2))
    print(f"match: {args.ours} (iiwa_1) vs {args.opponent} (iiwa_2), seed {args.seed}, "
          f"{result.seconds:.0f} s sim in {wall:.0f} s wall")
    print(result.table())
    for robot in ("iiwa_1", "iiwa_2"):
        v = {k: n for k, n in result.violations[robot].items() if n}
        print(f"violations {robot}: {v or 'none'}")
    print(f"wrote {out / 'match.png'}, {out / 'summary.json'}"
          + ("" if args.no_bag else f", {args.record or out / 'game.mcap'}"))
    return 0
