"""bench/games.py: job chunks, figures counted from the runs, rows scored against the targets."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest

from benches import load_bench

games = load_bench("games")


def _task(episodes: int, successes: int, penalty: float, ee: int = 0, jp: int = 0
          ) -> dict[str, Any]:
    return {"episodes": episodes, "successes": successes,
            "success_rate": successes / episodes if episodes else 0.0,
            "penalty_per_episode": penalty, "penalty_compute_time": 0.0,
            "episodes_violating_ee_position": ee, "episodes_violating_joint_position": jp}


def _matches(n: int, wins: int, draws: int, penalty: float,
             vio: dict[str, dict[str, int]] | None = None) -> dict[str, Any]:
    zero = {"ee_position": 0, "joint_position": 0}
    return {"matches": n, "wins": wins, "draws": draws, "losses": n - wins - draws,
            "goals_for": 2 * wins, "goals_against": 1, "penalty_per_chunk": penalty,
            "penalty_compute_time_per_chunk": 0.0,
            "violations": vio or {"iiwa_1": dict(zero), "iiwa_2": dict(zero)}}


def test_chunks_cover_contiguous_seeds_and_do_not_depend_on_workers() -> None:
    jobs = games.plan_jobs(["hit", "defend"], 25, 2000, matches=2, self_play=1, minutes=3.0)
    assert [(j.group, j.seed) for j in jobs[:3]] == [("self-play", 2000), ("baseline", 2000),
                                                      ("baseline", 2001)]
    hit = [(j.seed, j.count) for j in jobs if j.group == "hit"]
    assert hit == [(2000, 10), (2010, 10), (2020, 5)]
    assert sum(j.count for j in jobs if j.group == "defend") == 25
    assert all(j.minutes == 3.0 for j in jobs[:3])
    # no match is played when matches have no length
    assert {j.group for j in games.plan_jobs(["hit"], 3, 0, 2, 1, 0.0)} == {"hit"}


def test_rows_score_a_hand_made_figures_dict() -> None:
    figs = {
        "tasks": {
            "hit": _task(50, 46, 0.2),                  # 0.92 >= 0.90, 0.2 <= 0.5, no violation
            "defend": _task(100, 94, 0.6, ee=1),        # 0.94 < 0.95, 0.6 > 0.5, one EE episode
            "prepare": _task(0, 0, 0.0),                # no episodes: skipped
        },
        "baseline": _matches(10, 9, 1, 0.5),            # 9 of 10 won, 0.5 per chunk: all met
        "self_play": _matches(1, 0, 1, 0.0, {"iiwa_1": {"ee_position": 0, "joint_position": 0},
                                              "iiwa_2": {"ee_position": 0, "joint_position": 3}}),
    }
    table = games.rows(figs)
    met = {r.name for r in table if r.met}
    failed = {r.name for r in table if r.met is False}
    assert not any(r.name.startswith("prepare") for r in table)
    assert met == {"hit: success rate", "hit: penalty points / episode",
                   "hit: episodes with EE / joint-pos violations",
                   "vs baseline: won / drawn / lost", "vs baseline: penalty points / chunk",
                   "vs baseline: EE / joint-pos violation steps"}
    assert failed == {"defend: success rate", "defend: penalty points / episode",
                      "defend: episodes with EE / joint-pos violations",
                      "self-play: EE / joint-pos violation steps, both robots"}
    assert [r.met for r in table if r.name.startswith("vs baseline: goals")] == [None]
    assert games.tally(table) == (6, 10)
    # 8 of 10 won misses the target; no matches at all gives no match rows
    figs["baseline"] = _matches(10, 8, 2, 0.1)
    assert games.tally(games.rows(figs)) == (5, 10)
    figs["baseline"] = _matches(0, 0, 0, 0.0)
    figs["self_play"] = _matches(0, 0, 0, 0.0)
    assert games.tally(games.rows(figs)) == (3, 6)


def test_quick_run_counts_what_it_played(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                         ) -> None:
    out = tmp_path / "games.json"
    assert games.main(["--quick", "--workers", "1", "--json", str(out)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    figs = json.loads(out.read_text())
    for task in ("hit", "defend", "prepare"):
        f = figs["tasks"][task]
        assert f["episodes"] == 3 and f["seeds"] == [2000, 2002]
        assert 0.0 <= f["success_rate"] <= 1.0
        assert f["success_rate"] == pytest.approx(f["successes"] / f["episodes"])
        assert len(f["failed_seeds"]) == f["episodes"] - f["successes"]
        assert f["penalty_per_episode"] >= 0.0
    for group in ("baseline", "self_play"):
        m = figs[group]
        assert m["matches"] == 1 and len(m["per_match"]) == 1
        assert m["wins"] + m["draws"] + m["losses"] == m["matches"]
        assert m["goals_for"] == sum(p["score"]["iiwa_1"] for p in m["per_match"])
        assert m["per_match"][0]["seconds"] == pytest.approx(18.0)
        assert m["chunks"] == 2  # 900 steps of 500
    assert sum(ln.startswith("vs baseline, seed 2000: ") for ln in lines) == 1
    assert lines[0].startswith("seeds: tasks 2000-2002")
    last = re.fullmatch(r"targets: (\d+)/(\d+) met", lines[-1])
    assert last is not None
    k, n = int(last[1]), int(last[2])
    table = games.rows(figs)
    assert (k, n) == games.tally(table) == tuple(figs["targets"])
    assert n == 13  # 3 rows a task, 4 against the baseline, 1 of self-play
