"""Opponent mallet tracking and the shot-blocking energy."""

from __future__ import annotations

import math

import numpy as np
import pytest

from airli_ros.core.geometry import load_table
from airli_ros.core.opponent_model import OpponentParams, OpponentTracker, blocking_energy

TABLE = load_table()
PAR = OpponentParams()


def test_tracker_recovers_position_and_velocity_from_noisy_samples() -> None:
    rng = np.random.default_rng(3)
    tr = OpponentTracker(PAR)
    v = np.array([0.1, -0.4])
    for k in range(20):
        t = 0.02 * k
        tr.update(t, np.array([2.1, 0.2]) + v * t + rng.normal(0.0, 5e-4, 2))
    p = tr.predict(0.38, 0.38 + 0.3)
    expected = np.array([2.1, 0.2]) + v * 0.68
    assert np.linalg.norm(p - expected) < 0.01
    # extrapolation stops at max_horizon; an old track gives nothing
    far = tr.predict(0.38, 10.0)
    assert np.linalg.norm(far - (np.array([2.1, 0.2]) + v * (0.38 + PAR.max_horizon))) < 0.02
    assert tr.predict(0.38 + PAR.max_age + 0.01, 1.0) is None


def test_tracker_ignores_bad_samples_and_restarts_on_a_clock_jump() -> None:
    tr = OpponentTracker(PAR)
    tr.update(0.0, np.array([2.0, 0.0]))
    for bad in (np.array([np.nan, 0.0]), np.array([1.0]), None):
        tr.update(0.02, bad)
    assert tr.rejected == 2
    tr.update(0.02, np.array([2.0, 0.01]))
    tr.update(0.01, np.array([5.0, 5.0]))  # out of order, within max_age: dropped
    np.testing.assert_allclose(tr.predict(0.02, 0.02), [2.0, 0.01], atol=1e-9)
    tr.update(-5.0, np.array([2.2, 0.1]))  # clock went back: start over
    np.testing.assert_allclose(tr.predict(-5.0, -5.0), [2.2, 0.1], atol=1e-12)


def test_blocking_energy_marks_the_lines_through_the_mallet_only() -> None:
    tr = OpponentTracker(PAR)
    for k in range(6):
        tr.update(0.02 * k, np.array([2.2, 0.1]))
    puck = np.array([1.0, 0.0])
    a = np.radians(np.linspace(-40.0, 40.0, 161))
    e = blocking_energy(a, puck, np.full(a.size, 1.5), 0.3, 0.1, tr, TABLE)
    line = math.atan2(0.1, 1.2)
    # blocking distance: radii + clearance, grown over the ~1 s until the puck gets there
    reach = TABLE.puck_radius + TABLE.mallet_radius + PAR.clearance + PAR.spread_rate * 1.0
    assert e[np.argmin(np.abs(a - line))] == pytest.approx(PAR.w_block, rel=1e-3)
    clear = np.abs(np.sin(a - line)) * 1.2 > reach + 0.06  # outside the blocking distance
    assert np.all(e[clear & (np.abs(a) < math.radians(20.0))] < 1e-2 * PAR.w_block)
    assert np.all(e[np.abs(np.sin(a - line)) * 1.2 < 0.05] > 0.99 * PAR.w_block)
    # a bank off the +y rim whose mirror image passes through the mallet is blocked too
    wall = TABLE.y_rim - TABLE.puck_radius
    bank = math.atan2(2.0 * wall - 0.1, 1.2)
    eb = blocking_energy(np.array([bank]), puck, np.array([1.5]), 0.3, 0.1, tr, TABLE)
    assert eb[0] > 0.5 * PAR.w_block
    # no fresh track: nothing is blocked
    assert np.all(blocking_energy(a, puck, np.full(a.size, 1.5), 0.3, 5.0, tr, TABLE) == 0.0)
