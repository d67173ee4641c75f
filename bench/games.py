"""Game strength in process: the challenge's three tasks and matches, against the targets.

Plays the in-process agent in the sim (the fast path, not the ROS node graph) through the
eval and play jobs' own loops, ``airli_ros.jobs.eval.run_episodes`` and
``airli_ros.jobs.play.play_match``; this script only spreads the work and counts.

* Tasks (hit, defend, prepare): N seeded episodes each, seeds SEED .. SEED + N - 1 (held
  out from the tuning seeds 1000-1099). Success rate (targets: hit >= 0.90, defend >= 0.95,
  prepare >= 0.90); penalty points per episode, an episode being one 500-step penalty
  chunk (target <= 0.5); episodes with an EE-position / joint-position violation (target 0)
  and, reported beside them, with a wrist/elbow-height / joint-velocity violation.
* Matches against the built-in opponent, the challenge's baseline agent
  (``sim_bridge/baseline_opponent.py``), M matches of T sim minutes, seeds
  SEED .. SEED + M - 1: won / drawn / lost (target: won >= 90 %, the issue's 9 of 10),
  goals for / against, our penalty points per 500-step chunk (target <= 0.5), steps with an
  EE-position / joint-position violation (target 0; wrist/elbow and joint velocity reported).
* Self-play (airli against airli), K matches from SEED: violation steps of either robot
  (target 0).

Episodes run in chunks of ``CHUNK`` contiguous seeds, one ``run_episodes`` call each (it
builds the agent once and reseeds its noise per episode, so an episode's outcome does not
depend on its chunk). Compute-time penalties are measured on a shared 2-core machine with
the workers competing for it: other processes raise them.

Usage: .venv/bin/python bench/games.py [--quick] [--episodes N] [--matches M] [--minutes T]
       [--self-play K] [--tasks hit,defend,prepare] [--workers W] [--seed S] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tqdm import tqdm  # noqa: E402

from airli_ros.jobs.eval import EpisodeResult, run_episodes, summarize  # noqa: E402
from airli_ros.jobs.play import MatchResult, play_match  # noqa: E402
from sim_bridge.referee import EPISODE_TASKS, ROBOTS, load_referee_config  # noqa: E402

SEED0 = 2000                 # first seed, held out from the tuning seeds 1000-1099
CHUNK = 10                   # [episodes] contiguous seeds per run_episodes call
NO_TRACE = 10**9             # [steps] play_match's trace period: keep only the first step
SUCCESS_MIN = {"hit": 0.90, "defend": 0.95, "prepare": 0.90}  # [-] success rate per task
PENALTY_PER_CHUNK_MAX = 0.5  # [points] mean per 500-step penalty chunk
WIN_FRACTION_MIN = 0.9       # [-] matches won against the baseline (9 of 10)
KINDS = ("ee_position", "joint_position")  # violations whose target is 0 (the issue's)
OTHER_KINDS = ("wrist_elbow", "joint_velocity")  # also limits, shown beside them
DEFAULTS = {"episodes": 100, "matches": 10, "minutes": 3.0, "self_play": 1}
QUICK = {"episodes": 3, "matches": 1, "minutes": 0.3, "self_play": 1}


@dataclass(frozen=True)
class Job:
    """One worker call: ``count`` episodes of a task from ``seed``, or one match at ``seed``.

    ``group`` is a task name, ``baseline`` (a match against the built-in opponent) or
    ``self-play``; ``minutes`` [min] is a match's length.
    """

    group: str
    seed: int
    count: int = 1
    minutes: float = 0.0


@dataclass(frozen=True)
class Row:
    """One line of the table; ``met`` is None for a figure without a target."""

    name: str
    value: str
    target: str
    met: bool | None


def init_worker() -> None:
    """One thread per process: numpy's BLAS (OMP_NUM_THREADS) and torch's own pool."""
    os.environ["OMP_NUM_THREADS"] = "1"
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(1)


def plan_jobs(tasks: Sequence[str], episodes: int, seed: int, matches: int, self_play: int,
              minutes: float) -> list[Job]:
    """The jobs, longest first (self-play, matches, then task chunks) so workers end together."""
    n_self, n_base = (self_play, matches) if minutes > 0 else (0, 0)
    jobs = [Job("self-play", seed + i, minutes=minutes) for i in range(n_self)]
    jobs += [Job("baseline", seed + i, minutes=minutes) for i in range(n_base)]
    for task in tasks:
        jobs += [Job(task, seed + i, min(CHUNK, episodes - i)) for i in range(0, episodes, CHUNK)]
    return jobs


def run_job(job: Job) -> list[EpisodeResult] | list[MatchResult]:
    """A chunk's episode results, or a one-element list with the match's result."""
    if job.group in EPISODE_TASKS:
        results, _ = run_episodes(job.group, job.count, job.seed, "airli", progress=False,
                                  keep_traces=0)
        return results
    opponent = "baseline" if job.group == "baseline" else "airli"
    match, _ = play_match(job.minutes, job.seed, "airli", opponent, progress=False,
                          trace_every=NO_TRACE)
    return [match]


def run_all(jobs: Sequence[Job], workers: int, progress: bool = True) -> list[list[Any]]:
    """Results of ``jobs`` in their order; in this process when ``workers`` <= 1."""
    out: list[list[Any]] = [[] for _ in jobs]
    bar = tqdm(total=len(jobs), unit="job", desc="games", disable=not progress)
    if workers <= 1:
        init_worker()
        for i, job in enumerate(jobs):
            out[i] = run_job(job)
            bar.update()
    else:
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=init_worker) as pool:
            futures = {pool.submit(run_job, job): i for i, job in enumerate(jobs)}
            for fut in as_completed(futures):
                out[futures[fut]] = fut.result()
                bar.update()
    bar.close()
    return out


def task_figures(results: Sequence[EpisodeResult]) -> dict[str, Any]:
    """summarize()'s figures of one task, with the success count, seeds and failed seeds."""
    seeds = [r.seed for r in results]
    return {**summarize(list(results)), "successes": sum(r.success for r in results),
            "seeds": [min(seeds), max(seeds)] if seeds else [],
            "failed_seeds": [r.seed for r in results if not r.success]}


def match_figures(played: Sequence[tuple[int, MatchResult]]) -> dict[str, Any]:
    """Totals over ``(seed, result)`` matches; ours is iiwa_1, penalty per referee chunk."""
    ref = load_referee_config()
    chunks = sum(math.ceil(round(m.seconds / ref.agent_dt) / ref.chunk_steps) for _, m in played)
    pen = sum(m.penalty["iiwa_1"] for _, m in played)
    pen_compute = sum(m.penalty_by_type["iiwa_1"].get("compute_time", 0.0) for _, m in played)
    return {
        "matches": len(played),
        "wins": sum(m.winner == "iiwa_1" for _, m in played),
        "draws": sum(m.winner == "" for _, m in played),
        "losses": sum(m.winner == "iiwa_2" for _, m in played),
        "goals_for": sum(m.score["iiwa_1"] for _, m in played),
        "goals_against": sum(m.score["iiwa_2"] for _, m in played),
        "chunks": chunks,
        "penalty": pen,
        "penalty_per_chunk": pen / chunks if chunks else 0.0,
        "penalty_compute_time_per_chunk": pen_compute / chunks if chunks else 0.0,
        "violations": {r: {k: sum(m.violations[r].get(k, 0) for _, m in played)
                           for k in played[0][1].violations[r]} if played else {}
                       for r in ROBOTS},
        "per_match": [{"seed": s, "seconds": m.seconds, "score": m.score, "winner": m.winner,
                       "faults": m.faults, "penalty": m.penalty} for s, m in played],
    }


def collect(jobs: Sequence[Job], results: Sequence[list[Any]], tasks: Sequence[str]
            ) -> dict[str, Any]:
    """The figures of all groups from the jobs' results (a task or group may be empty)."""
    by_group: dict[str, list[Any]] = {}
    for job, res in zip(jobs, results, strict=True):
        if job.group in EPISODE_TASKS:
            by_group.setdefault(job.group, []).extend(res)
        else:
            by_group.setdefault(job.group, []).extend((job.seed, m) for m in res)
    return {"tasks": {t: task_figures(by_group.get(t, [])) for t in tasks},
            "baseline": match_figures(by_group.get("baseline", [])),
            "self_play": match_figures(by_group.get("self-play", []))}


def _pair(values: Sequence[int]) -> str:
    return " / ".join(str(v) for v in values)


def rows(figs: dict[str, Any]) -> list[Row]:
    """The table's rows; a task or match group with no runs has no rows."""
    out: list[Row] = []
    pen_target = f"<= {PENALTY_PER_CHUNK_MAX:g}"
    for task, f in figs.get("tasks", {}).items():
        n = f["episodes"]
        if n == 0:
            continue
        lo = SUCCESS_MIN[task]
        rate, pen = f["success_rate"], f["penalty_per_episode"]
        vio = [f.get(f"episodes_violating_{k}", 0) for k in KINDS]
        out += [
            Row(f"{task}: success rate", f"{rate:.3f} ({f['successes']}/{n})", f">= {lo:.2f}",
                rate >= lo),
            Row(f"{task}: penalty points / episode",
                f"{pen:.3f} (compute {f.get('penalty_compute_time', 0.0):.3f})", pen_target,
                pen <= PENALTY_PER_CHUNK_MAX),
            Row(f"{task}: episodes with EE / joint-pos violations", _pair(vio), "0 / 0",
                not any(vio)),
            Row(f"{task}: episodes with wrist-elbow / joint-vel violations",
                _pair([f.get(f"episodes_violating_{k}", 0) for k in OTHER_KINDS]), "(report)",
                None),
        ]
    m = figs.get("baseline", {})
    if m.get("matches", 0):
        n, pen = m["matches"], m["penalty_per_chunk"]
        vio = [m["violations"]["iiwa_1"].get(k, 0) for k in KINDS]
        out += [
            Row("vs baseline: won / drawn / lost", f"{m['wins']} / {m['draws']} / {m['losses']}"
                f" of {n}", f">= {WIN_FRACTION_MIN:.0%} won", m["wins"] / n >= WIN_FRACTION_MIN),
            Row("vs baseline: goals for / against", _pair([m["goals_for"], m["goals_against"]]),
                "", None),
            Row("vs baseline: penalty points / chunk",
                f"{pen:.3f} (compute {m['penalty_compute_time_per_chunk']:.3f})", pen_target,
                pen <= PENALTY_PER_CHUNK_MAX),
            Row("vs baseline: EE / joint-pos violation steps", _pair(vio), "0 / 0", not any(vio)),
            Row("vs baseline: wrist-elbow / joint-vel violation steps",
                _pair([m["violations"]["iiwa_1"].get(k, 0) for k in OTHER_KINDS]), "(report)",
                None),
        ]
    s = figs.get("self_play", {})
    if s.get("matches", 0):
        vio = [sum(s["violations"][r].get(k, 0) for r in ROBOTS) for k in KINDS]
        out.append(Row("self-play: EE / joint-pos violation steps, both robots", _pair(vio),
                       "0 / 0", not any(vio)))
    return out


def tally(table: Sequence[Row]) -> tuple[int, int]:
    """(rows meeting their target, rows with a target)."""
    scored = [r.met for r in table if r.met is not None]
    return sum(scored), len(scored)


def _seed_range(first: int, n: int) -> str:
    return "none" if n <= 0 else str(first) if n == 1 else f"{first}-{first + n - 1}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="3 episodes a task, one 0.3-minute match and one self-play match")
    ap.add_argument("--episodes", type=int, default=None,
                    help=f"episodes per task (default {DEFAULTS['episodes']})")
    ap.add_argument("--seed", type=int, default=SEED0, help=f"first seed (default {SEED0})")
    ap.add_argument("--matches", type=int, default=None,
                    help=f"matches against the baseline (default {DEFAULTS['matches']})")
    ap.add_argument("--minutes", type=float, default=None,
                    help=f"sim minutes per match (default {DEFAULTS['minutes']:g})")
    ap.add_argument("--self-play", type=int, default=None,
                    help=f"self-play matches (default {DEFAULTS['self_play']})")
    ap.add_argument("--tasks", default=",".join(EPISODE_TASKS), help="comma-separated tasks")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None, help="write all figures to this file")
    args = ap.parse_args(argv)
    tasks = [t for t in args.tasks.split(",") if t]
    if any(t not in EPISODE_TASKS for t in tasks):
        ap.error(f"--tasks: use some of {','.join(EPISODE_TASKS)}")
    base = QUICK if args.quick else DEFAULTS
    opt = {k: base[k] if getattr(args, k) is None else getattr(args, k) for k in base}
    n_ep, n_match, n_self = (max(0, int(opt[k])) for k in ("episodes", "matches", "self_play"))
    if opt["minutes"] <= 0:
        n_match = n_self = 0
    print(f"seeds: tasks {_seed_range(args.seed, n_ep)} (each of {', '.join(tasks)}); "
          f"vs baseline {_seed_range(args.seed, n_match)}; "
          f"self-play {_seed_range(args.seed, n_self)}; {opt['minutes']:g} min a match")
    jobs = plan_jobs(tasks, n_ep, args.seed, n_match, n_self, opt["minutes"])
    t0 = time.perf_counter()
    figs = collect(jobs, run_all(jobs, args.workers), tasks)
    wall = time.perf_counter() - t0
    for label, group in (("vs baseline", "baseline"), ("self-play", "self_play")):
        for m in figs[group]["per_match"]:
            sc, pen = m["score"], m["penalty"]
            print(f"{label}, seed {m['seed']}: {sc['iiwa_1']}:{sc['iiwa_2']}, winner "
                  f"{m['winner'] or 'draw'}, penalty {pen['iiwa_1']:g}:{pen['iiwa_2']:g}, "
                  f"{m['seconds']:.0f} s sim")
    table = rows(figs)
    met, scored = tally(table)
    w = max([len(r.name) for r in table] + [6])
    print(f"{'figure':<{w}}  {'measured':>28}  target")
    for r in table:
        print(f"{r.name:<{w}}  {r.value:>28}  {r.target}")
    print(f"(in process, {len(jobs)} jobs on {args.workers} workers in {wall:.0f} s; compute-time "
          "penalties on a shared 2-core machine)")
    if args.json is not None:
        figs |= {"seed": args.seed, "options": opt, "workers": args.workers, "wall_s": wall,
                 "rows": [asdict(r) for r in table], "targets": [met, scored]}
        args.json.write_text(json.dumps(figs, indent=1))
    print(f"targets: {met}/{scored} met")
    return 0


if __name__ == "__main__":
    sys.exit(main())
