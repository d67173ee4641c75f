"""bench/contact_sim.py: contact detection, shot / defend records, calibration arithmetic, a tiny sim run."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from airli_ros.core.geometry import load_table
from airli_ros.core.modes import Mode
from benches import load_bench

cs = load_bench("contact_sim", "contact_sim")

TABLE = load_table()
R = TABLE.puck_radius + TABLE.mallet_radius
SET = cs.DetectionSettings.from_table(TABLE)
DT = 0.005  # [s] the bench's sample period


def _s(t: float, puck: tuple[float, float], vel: tuple[float, float], mallet: tuple[float, float],
       mallet_vel: tuple[float, float] = (0.0, 0.0)) -> cs.Sample:
    return cs.Sample(t, np.array(puck, float), np.array(vel, float), np.array(mallet, float),
                     np.array(mallet_vel, float))


@pytest.mark.parametrize(("gap_prev", "gap_cur", "v_prev", "v_cur", "expected"), [
    (R + 0.002, R + 0.01, (0.0, 0.0), (1.5, 0.0), True),                 # struck from rest
    (0.30, 0.30, (1.0, 0.5), (1.0, -0.4), False),                        # rim bounce, mallet far
    (R, R, (1.0, 0.0), (math.exp(-0.5 * DT), 0.0), False),               # touching, free slide only
    (R + 0.015, 0.25, (-1.0, 0.0), (1.2, 0.1), True),                    # near before, clear after
    (R, R, (0.0, 0.0), (0.049, 0.0), False),                             # jump below dv_min (0.05)
    (R + 0.021, R + 0.03, (0.0, 0.0), (2.0, 0.0), False),                # just beyond the margin (0.02)
])
def test_is_contact(gap_prev: float, gap_cur: float, v_prev: tuple[float, float],
                    v_cur: tuple[float, float], expected: bool) -> None:
    prev = _s(0.0, (0.0, 0.0), v_prev, (-gap_prev, 0.0))
    cur = _s(DT, (0.0, 0.0), v_cur, (-gap_cur, 0.0))
    assert cs.is_contact(prev, cur, SET) is expected


def test_detector_merges_close_contacts() -> None:
    """Jumps 20 ms apart are one contact; one 0.3 s later is the next."""
    det = cs.ContactDetector(SET)
    speeds = {0.10: 1.0, 0.12: 1.4, 0.42: 0.3}
    v = 0.0
    starts = []
    for k in range(120):
        t = round(k * DT, 6)
        v = speeds.get(t, v * math.exp(-0.5 * DT))
        if det.update(_s(t, (0.0, 0.0), (v, 0.0), (-R, 0.0))):
            starts.append(t)
    assert starts == [0.10, 0.42]
    assert det.count == 2


def test_wilson_interval_numbers() -> None:
    lo, hi = cs.wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    lo, hi = cs.wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    assert cs.wilson_interval(0, 0) == (0.0, 1.0)


def test_decile_bins_exact_arithmetic() -> None:
    p = np.repeat(np.arange(10) / 10 + 0.05, 2)            # two predictions per decile
    y = np.zeros(20, bool)
    y[[1, 3, 4, 5, 19]] = True                              # bins 0, 1, 2 get 1, 1, 2 goals; bin 9 one
    shuffle = np.random.default_rng(3).permutation(20)
    bins = cs.decile_bins(p[shuffle], y[shuffle])
    assert [b.n for b in bins] == [2] * 10
    assert [round(b.mean_pred, 2) for b in bins] == [round(0.05 + 0.1 * i, 2) for i in range(10)]
    assert [b.rate for b in bins] == [0.5, 0.5, 1.0, 0, 0, 0, 0, 0, 0, 0.5]
    assert bins[2].diff == pytest.approx(0.75)
    uneven = cs.decile_bins(np.linspace(0, 1, 23), np.ones(23, bool))
    assert sum(b.n for b in uneven) == 23 and {b.n for b in uneven} == {2, 3}
    assert all(a.hi <= b.lo for a, b in zip(uneven, uneven[1:], strict=False))
    assert len(cs.decile_bins(np.array([0.3, 0.6]), np.array([True, False]))) == 2
    assert cs.decile_bins(np.zeros(0), np.zeros(0, bool)) == []


def test_calibration_of_synthetic_predictions() -> None:
    rng = np.random.default_rng(11)
    p = rng.uniform(0.0, 1.0, 20000)
    calibrated = cs.decile_bins(p, rng.uniform(size=p.size) < p)
    assert max(b.diff for b in calibrated) < 0.03
    assert all(b.ci_lo <= b.mean_pred <= b.ci_hi for b in calibrated)
    over = cs.decile_bins(p, rng.uniform(size=p.size) < p ** 2)  # over-confident by p - p^2
    middle = over[4]                                              # p in [0.4, 0.5]: p - p^2 ~ 0.24
    assert middle.diff == pytest.approx(0.24, abs=0.03)
    assert max(b.diff for b in over) > 0.2


def _shot_plan(p_goal: float = 0.7) -> SimpleNamespace:
    return SimpleNamespace(valid=True, mode=Mode.SHOOT, p_goal=p_goal, expected_speed=2.0,
                           puck_vel_after=np.array([2.0, 0.0]), mallet_vel=np.array([2.0, 0.0]),
                           t_contact=0.095)


def test_hit_recorder_records_a_scoring_shot() -> None:
    rec = cs.HitRecorder(TABLE, seed=1)
    plan = _shot_plan()
    x0 = -0.5
    rec.on_sample(_s(0.095, (x0, 0.0), (0.0, 0.0), (x0 - R - 0.004, 0.0), (1.6, 0.0)), plan)
    heading = math.radians(10.0)
    v = 2.0 * np.array([math.cos(heading), math.sin(heading)])
    line = TABLE.x_rim - TABLE.puck_radius
    t, pos = 0.1, np.array([x0, 0.0])
    before = math.nan  # speed of the last sample short of the end-rim line
    while pos[0] < TABLE.x_rim + 0.01:
        mallet = (x0 - R + 1.6 * (t - 0.1), 0.0)
        rec.on_sample(_s(t, tuple(pos), tuple(v), mallet, (1.6, 0.0)), plan)
        if pos[0] < line:
            before = float(np.linalg.norm(v))
        pos = pos + v * DT
        t += DT
        v = v * math.exp(-0.5 * DT)
    rec.on_events([SimpleNamespace(kind="goal", side="iiwa_1")])
    rec.finish()
    assert len(rec.shots) == 1 and rec.other_contacts == 0
    s = rec.shots[0]
    assert s.goal and s.reached_line and s.p_goal == 0.7
    assert s.speed_at_line == pytest.approx(before, rel=1e-9)
    assert s.dir_error_deg == pytest.approx(10.0, abs=1e-6)
    assert s.mallet_speed_ratio == pytest.approx(0.8)
    assert s.time_error == pytest.approx(0.005)


def test_hit_recorder_non_shot_contact_and_short_shot() -> None:
    rec = cs.HitRecorder(TABLE, seed=2)
    home = SimpleNamespace(valid=False, mode=Mode.HOME)
    rec.on_sample(_s(0.0, (-0.5, 0.0), (0.0, 0.0), (-0.5 - R, 0.0)), home)
    rec.on_sample(_s(DT, (-0.5, 0.0), (0.5, 0.0), (-0.5 - R, 0.0)), home)      # a touch while going home
    rec.on_sample(_s(0.5, (-0.3, 0.0), (0.3, 0.0), (-0.3 - R, 0.0)), _shot_plan(0.4))
    rec.on_sample(_s(0.5 + DT, (-0.3, 0.0), (1.0, 0.0), (-0.3 - R, 0.0)), _shot_plan(0.4))
    rec.on_sample(_s(0.6, (-0.2, 0.0), (0.9, 0.0), (-0.6, 0.0)), None)
    rec.finish()                                                                # episode over, no goal
    assert rec.other_contacts == 1 and rec.detector.count == 2
    (s,) = rec.shots
    assert not s.goal and not s.reached_line and s.speed_at_line == pytest.approx(0.9)


@pytest.mark.parametrize(("vx", "x", "ok"), [(0.1, -0.5, True), (-0.25, -0.3, True), (0.5, -0.5, False),
                                           (0.1, 0.05, False)])
def test_defend_recorder_judges_at_0p1_s(vx: float, x: float, ok: bool) -> None:
    rec = cs.DefendRecorder(TABLE, seed=3)
    rec.on_sample(_s(0.0, (-0.4, 0.0), (-2.0, 0.0), (-0.4 - R, 0.0)), None)
    rec.on_sample(_s(DT, (-0.4, 0.0), (vx, 0.0), (-0.4 - R, 0.0)), None)
    t = DT
    while not rec.done:
        t += DT
        rec.on_sample(_s(t, (x, 0.0), (vx, 0.0), (-0.8, 0.0)), None)
    out = rec.outcome
    assert out is not None and out.contact and not out.early
    assert t == pytest.approx(DT + cs.DEFEND_EVAL)
    assert out.ok is ok


def test_prepare_recorder_region_and_no_contact() -> None:
    region = cs.HitRegion(x_min=-0.81, x_max=-0.11, y_abs_max=0.42, speed_max=0.8)
    rec = cs.PrepareRecorder(TABLE, 4, region)
    rec.on_sample(_s(0.0, (-0.6, 0.45), (0.0, 0.0), (-0.6, 0.45 - R)), None)
    rec.on_sample(_s(DT, (-0.6, 0.45), (0.0, -0.4), (-0.6, 0.45 - R)), None)
    rec.on_sample(_s(1.0, (-0.5, 0.30), (0.1, -0.1), (-0.9, 0.0)), None)
    rec.finish()                                                     # ended before +1.5 s
    out = rec.outcome
    assert out is not None and out.contact and out.early and out.ok and out.extra
    idle = cs.PrepareRecorder(TABLE, 5, region)
    idle.on_sample(_s(0.0, (-0.6, 0.45), (0.0, 0.0), (-0.9, 0.0)), None)
    idle.finish()
    assert idle.outcome is not None and not idle.outcome.contact and not idle.outcome.ok


def test_tiny_hit_run_in_the_sim() -> None:
    """Two held-out hit episodes with the full stack: structural invariants of the records."""
    records = list(cs.run_task("hit", [5000, 5001], workers=1))
    assert [r.seed for r in records] == [5000, 5001]
    for r in records:
        assert r.ended and r.periods > 0
        assert r.contacts == len(r.shots) + r.other_contacts
        goals = sum(s.goal for s in r.shots)
        assert goals <= int(r.success)
        duration = r.periods * 0.02
        times = [s.t for s in r.shots]
        assert times == sorted(times)
        for s in r.shots:
            assert 0.0 <= s.p_goal <= 1.0 and isinstance(s.goal, bool)
            assert 0.0 < s.t <= duration + 1e-9
            assert math.isfinite(s.speed_at_line) and s.speed_at_line >= 0.0
            assert s.expected_speed >= 0.0
    assert sum(len(r.shots) for r in records) >= 1
