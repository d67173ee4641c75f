"""Evaluate a player on the challenge's episode tasks (hit, defend, prepare) in the sim.

Runs N seeded episodes in process (fast) and reports the success rate, penalty
points by type, constraint violations and compute time per tick (mean, max); writes
report.md with pictures: a top view of sample episodes with puck and mallet traces,
and success by start position.

``--graph`` plays the same tasks and seeds through the full node graph over ROS
instead (params/graph.yaml, profile ``sim``): the five nodes and the sim bridge in
lockstep in this process, as ``airli record --sim`` runs them
(:mod:`airli_ros.jobs.replay` explains the harness). Each episode gets a fresh graph
whose bridge starts the task with the episode's seed, so episodes are independent
and each one is what ``airli record --sim TASK --seed N`` records. The mode selector
and the contact planner get the task hint (``-p mode_selector.task:=TASK``, the same
for ``contact_planner``), as the in-process agent gets ``set_task``. Compute per tick
is the wall time the graph takes to settle after the bridge published a period's
observations (every callback that period caused, ROS
message handling included); it is charged to the referee like the in-process
agent's step time, so the compute-time penalty means the same in both paths.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

__all__ = ["add_arguments", "run", "EpisodeResult", "run_episodes", "run_graph_episodes",
           "summarize"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", choices=("hit", "defend", "prepare"), required=True)
    p.add_argument("--episodes", type=int, default=20, help="number of episodes (default 20)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    p.add_argument("--player", choices=("airli", "baseline", "goalie"), default="airli",
                   help="who plays our robot: the airli agent, the challenge's baseline agent "
                        "(with the task's one tactic, as in the challenge), or the goalkeeper")
    p.add_argument("--out", type=Path, default=None, help="output directory (default runs/eval-...)")
    p.add_argument("--graph", action="store_true",
                   help="play through the node graph over ROS (bridge in lockstep) instead of "
                        "the in-process agent")
    p.add_argument("--quiet", action="store_true")


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    steps: int
    reason: str
    start_xy: tuple[float, float]
    penalty: float
    penalty_by_type: dict[str, float]
    violations: dict[str, int]
    compute_mean_ms: float
    compute_max_ms: float


_MAX_STEPS = 2000  # [-] periods: an episode is 500; a safety stop if the referee never ends it


def _make_player(kind: str, kin, table, task: str | None = None):  # type: ignore[no-untyped-def]
    from airli_ros.jobs.players import BaselinePlayer

    if kind == "airli":
        from airli_ros.core.agent import AgentPlayer

        return AgentPlayer.default(task=task)
    return BaselinePlayer(kin, table, style=kind, task=task)


def run_episodes(task: str, episodes: int, seed: int, player_kind: str, *, progress: bool = True,
                 keep_traces: int = 6) -> tuple[list[EpisodeResult], list[dict[str, np.ndarray]]]:
    """Run ``episodes`` seeded episodes of ``task``; return results and a few traces."""
    from tqdm import tqdm

    from airli_ros.core.geometry import load_robot, load_table
    from airli_ros.core.kinematics import IiwaKinematics
    from airli_ros.jobs.players import player_obs, sim_command
    from sim_bridge.sim import AirHockeySim

    table = load_table()
    kin = IiwaKinematics(load_robot())
    sim = AirHockeySim()
    player = _make_player(player_kind, kin, table, task)
    results: list[EpisodeResult] = []
    traces: list[dict[str, np.ndarray]] = []
    for i in tqdm(range(episodes), disable=not progress, desc=task, unit="ep"):
        s = seed + i
        obs = sim.reset(task, s)
        start = (float(obs.puck_pos_table[0]), float(obs.puck_pos_table[1]))
        if hasattr(player, "reseed"):  # the episode's noise from its own seed
            player.reseed(s)
        player.reset(player_obs(obs, "iiwa_1", table))
        times: list[float] = []
        tr: dict[str, list] = {"puck": [], "mallet": []}
        reason = ""
        k = 0
        while obs.status.state != "done" and k < _MAX_STEPS:
            po = player_obs(obs, "iiwa_1", table)
            t0 = time.perf_counter()
            q, dq = player.command(po)
            el = time.perf_counter() - t0
            times.append(el)
            sim.referee.record_compute_time("iiwa_1", el)
            obs = sim.step({"iiwa_1": sim_command(player, obs.t, q, dq, sim.agent_dt)})
            for ev in obs.events:
                if ev.kind == "episode_end":
                    reason = ev.detail
            if len(traces) < keep_traces:
                tr["puck"].append(obs.puck_pos_table[:2].copy())
                tr["mallet"].append(obs.robots["iiwa_1"].mallet_pos_table[:2].copy())
            k += 1
        st = obs.status
        results.append(EpisodeResult(
            seed=s, success=bool(st.success), steps=k, reason=reason, start_xy=start,
            penalty=float(st.penalty["iiwa_1"]),
            penalty_by_type={a: float(b) for a, b in st.penalty_by_type["iiwa_1"].items()},
            violations={a: int(b) for a, b in st.violations["iiwa_1"].items()},
            compute_mean_ms=1e3 * float(np.mean(times)) if times else 0.0,
            compute_max_ms=1e3 * float(np.max(times)) if times else 0.0,
        ))
        if len(traces) < keep_traces:
            traces.append({k2: np.asarray(v) for k2, v in tr.items()} | {"success": np.array(bool(st.success))})
    return results, traces


def run_graph_episodes(task: str, episodes: int, seed: int, *, progress: bool = True,
                       keep_traces: int = 6, max_steps: int | None = None,
                       graph_file: str = "graph", profile: str = "sim"
                       ) -> tuple[list[EpisodeResult], list[dict[str, np.ndarray]]]:
    """Run ``episodes`` seeded episodes of ``task`` through the node graph (lockstep).

    Per episode: a fresh graph (:func:`airli_ros.jobs.replay.compose_graph`, the mode
    selector told the task) and sim bridge started on ``task`` with the seed; then per
    control period the graph settles (timed: the compute of that tick), the bridge
    takes the joint command and advances one period, until the referee ends the
    episode (or ``max_steps`` periods).

    Args:
        task: hit | defend | prepare.
        episodes: number of episodes (seeds ``seed`` .. ``seed + episodes - 1``).
        seed: seed of the first episode.
        progress: show a progress bar.
        keep_traces: puck / mallet traces kept for the first episodes.
        max_steps: stop an episode after this many periods (None: the referee's end).
        graph_file: node set file.
        profile: node set profile.

    Raises:
        ConfigError / LockstepError: the graph cannot run (a node cannot be built, no
            joint command comes).
    """
    from tqdm import tqdm

    from airli_ros.core.errors import ConfigError
    from airli_ros.jobs.replay import LockstepError, LockstepExecutor, ParamOverride, compose_graph

    hints = [ParamOverride(node, "task", task, f"{node}.task:={task}")
             for node in ("mode_selector", "contact_planner")]
    _quiet_loggers(graph_file, profile)  # node INFO lines (mode switches, ...) would drown the bar
    results: list[EpisodeResult] = []
    traces: list[dict[str, np.ndarray]] = []
    limit = _MAX_STEPS if max_steps is None else max_steps
    for i in tqdm(range(episodes), disable=not progress, desc=f"{task} (graph)", unit="ep"):
        s = seed + i
        composed = compose_graph(graph_file=graph_file, profile=profile, overrides=hints,
                                 clock_source=True, task=task, seed=s)
        try:
            if composed.missing:
                raise ConfigError("node(s) of the graph could not be built: " + "; ".join(
                    f"{k}: {v}" for k, v in composed.missing.items()))
            executor = LockstepExecutor()
            for node in composed.nodes:
                executor.add_node(node)
            bridge = composed.start_clock_source()
            bridge_exec = LockstepExecutor(subscriptions_only=True)
            bridge_exec.add_node(bridge)
            sim = bridge.sim
            ends: list[str] = []
            inner = sim.step_physics

            def step_physics(n: int = 1, _inner=inner, _ends=ends):  # type: ignore[no-untyped-def]
                events = _inner(n)
                _ends.extend(ev.detail for ev in events if ev.kind == "episode_end")
                return events

            sim.step_physics = step_physics  # the episode's end reason, as the bridge sees it
            with bridge.locked():
                obs = sim.observe()
            start = (float(obs.puck_pos_table[0]), float(obs.puck_pos_table[1]))
            tracing = len(traces) < keep_traces
            tr: dict[str, list] = {"puck": [], "mallet": []}
            times: list[float] = []
            k = 0
            while bridge.state == "playing" and k < limit:
                t0 = time.perf_counter()
                executor.settle()
                el = time.perf_counter() - t0
                times.append(el)
                with bridge.locked():
                    sim.referee.record_compute_time("iiwa_1", el)
                if bridge_exec.run_batch() == 0:
                    raise LockstepError(f"{task} seed {s}, period {k}: no joint command from the "
                                        "graph, so the lockstep sim cannot advance")
                k += 1
                if tracing:
                    with bridge.locked():
                        o = sim.observe()
                    tr["puck"].append(o.puck_pos_table[:2].copy())
                    tr["mallet"].append(o.robots["iiwa_1"].mallet_pos_table[:2].copy())
            with bridge.locked():
                st = sim.observe().status
        finally:
            composed.destroy()
        results.append(EpisodeResult(
            seed=s, success=bool(st.success), steps=k, reason=ends[-1] if ends else "",
            start_xy=start, penalty=float(st.penalty["iiwa_1"]),
            penalty_by_type={a: float(b) for a, b in st.penalty_by_type["iiwa_1"].items()},
            violations={a: int(b) for a, b in st.violations["iiwa_1"].items()},
            compute_mean_ms=1e3 * float(np.mean(times)) if times else 0.0,
            compute_max_ms=1e3 * float(np.max(times)) if times else 0.0,
        ))
        if tracing:
            traces.append({k2: np.asarray(v) for k2, v in tr.items()}
                          | {"success": np.array(bool(st.success))})
    return results, traces


def _quiet_loggers(graph_file: str, profile: str) -> None:
    """Log only warnings and errors of the graph's nodes (and the bridge) in this process."""
    from rclpy.logging import LoggingSeverity, set_logger_level

    from airli_ros.jobs import up

    graph = up.load_graph(graph_file)
    prof = graph.profiles.get(profile)
    if prof is None:
        return  # compose_graph reports the unknown profile
    values = {"topics_file": prof.topics_file, "robot": prof.robot, "clock_mode": "lockstep",
              "task": prof.task, "seed": str(prof.seed), "limits_file": "", "start_paused": "false"}
    for n in up.resolve_nodes(graph, profile, values):
        set_logger_level(n.fq_name.strip("/").replace("/", "."), LoggingSeverity.WARN)


def summarize(results: list[EpisodeResult]) -> dict[str, float]:
    n = max(len(results), 1)
    pen_types: dict[str, float] = {}
    vio: dict[str, int] = {}
    for r in results:
        for a, b in r.penalty_by_type.items():
            pen_types[a] = pen_types.get(a, 0.0) + b
        for a, b in r.violations.items():
            vio[a] = vio.get(a, 0) + (1 if b else 0)
    return {
        "episodes": len(results),
        "success_rate": sum(r.success for r in results) / n,
        "penalty_per_episode": sum(r.penalty for r in results) / n,
        **{f"penalty_{a}": b / n for a, b in pen_types.items()},
        **{f"episodes_violating_{a}": b for a, b in vio.items()},
        "compute_mean_ms": float(np.mean([r.compute_mean_ms for r in results])) if results else 0.0,
        "compute_max_ms": float(np.max([r.compute_max_ms for r in results])) if results else 0.0,
    }


def draw_report(task: str, results: list[EpisodeResult], traces: list[dict[str, np.ndarray]],
                out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from airli_ros.core.geometry import load_table

    tab = load_table()
    paths = []
    fig, ax = plt.subplots(figsize=(9, 5))
    ax.add_patch(Rectangle((-tab.x_rim, -tab.y_rim), tab.length, tab.width, fill=False, lw=2))
    for sx in (-1, 1):
        ax.plot([sx * tab.x_rim] * 2, [-tab.goal_half_width, tab.goal_half_width], "g", lw=5)
    for i, tr in enumerate(traces):
        c = f"C{i}"
        ok = bool(tr["success"])
        if len(tr["puck"]):
            ax.plot(*tr["puck"].T, "-", color=c, lw=1.2, label=f"puck ep {i} ({'ok' if ok else 'fail'})")
            ax.plot(*tr["puck"][0], "o", color=c)
            ax.plot(*tr["mallet"].T, ":", color=c, lw=1)
    ax.set_aspect("equal")
    ax.set_xlim(-1.05, 1.05)
    ax.set_ylim(-0.6, 0.6)
    ax.set_title(f"{task}: sample episodes (solid puck, dotted our mallet, dot = start)")
    ax.legend(fontsize=7, loc="lower right")
    p = out / f"{task}_episodes.png"
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    fig, ax = plt.subplots(figsize=(9, 5))
    ax.add_patch(Rectangle((-tab.x_rim, -tab.y_rim), tab.length, tab.width, fill=False, lw=2))
    xy = np.array([r.start_xy for r in results]) if results else np.zeros((0, 2))
    ok = np.array([r.success for r in results], dtype=bool)
    ax.scatter(xy[ok, 0], xy[ok, 1], c="tab:green", s=14, label="success")
    ax.scatter(xy[~ok, 0], xy[~ok, 1], c="tab:red", s=14, marker="x", label="failure")
    ax.set_aspect("equal")
    ax.set_xlim(-1.05, 1.05)
    ax.set_ylim(-0.6, 0.6)
    ax.set_title(f"{task}: success by puck start position ({ok.mean() if len(ok) else 0:.0%})")
    ax.legend()
    p = out / f"{task}_success_by_start.png"
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def run(args: argparse.Namespace) -> int:
    graph = bool(getattr(args, "graph", False))
    if graph:
        from airli_ros.core.errors import ConfigError
        from airli_ros.jobs.replay import terminate_as_interrupt

        if args.player != "airli":
            raise ConfigError("--graph plays the airli node graph; --player baseline runs in "
                              "process only")
        with terminate_as_interrupt():
            results, traces = run_graph_episodes(args.task, args.episodes, args.seed,
                                                 progress=not args.quiet)
    else:
        results, traces = run_episodes(args.task, args.episodes, args.seed, args.player,
                                       progress=not args.quiet)
    stem = f"eval-{args.task}{'-graph' if graph else ''}"
    out = args.out or Path("runs") / time.strftime(f"{stem}-%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(results)
    pics = draw_report(args.task, results, traces, out)
    (out / "episodes.json").write_text(json.dumps([asdict(r) for r in results], indent=1))
    lines = [f"# eval: {args.task}, {args.episodes} episodes from seed {args.seed}, "
             f"player {args.player}" + (" (node graph over ROS, lockstep)" if graph else ""), "",
             "| figure | value |", "|---|---|"]
    for k, v in summary.items():
        lines.append(f"| {k} | {v:.4g} |" if isinstance(v, float) else f"| {k} | {v} |")
    lines.append("")
    for p in pics:
        lines.append(f"![{p.stem}]({p.name})")
    fails = [r for r in results if not r.success][:10]
    if fails:
        lines += ["", "## failures (first 10)", ""]
        lines += [f"- seed {r.seed}: {r.reason or 'time out'}" for r in fails]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:len(summary) + 4]))
    print(f"wrote {out / 'report.md'}")
    return 0
