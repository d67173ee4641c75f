"""Via-point basis (against scipy) and the mallet MPC's guarantees."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from airli_ros.core.geometry import load_robot, load_table
from airli_ros.core.params import load_section
from airli_ros.core.speed_map import load_speed_map
from airli_ros.core.vpsto import (
    ContactTarget,
    MalletMPC,
    MpcConfig,
    MpcStatus,
    ViaPointBasis,
)


@pytest.fixture(scope="module")
def mpc_parts() -> tuple[MpcConfig, object, object, object]:
    return load_section(MpcConfig, "control", "mpc"), load_table(), load_robot(), load_speed_map()


def make_mpc(mpc_parts: tuple, seed: int = 0, **overrides: object) -> MalletMPC:
    cfg, table, robot, smap = mpc_parts
    if overrides:
        cfg = MpcConfig(**{**cfg.__dict__, **overrides})
    return MalletMPC(cfg, table, robot, smap, seed=seed)


def _random_inputs(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    p0, v0, pT, vT = rng.normal(size=(4, 2))
    return p0, v0, rng.normal(size=(n, 2)), pT, vT


@pytest.mark.parametrize("n_via", [0, 1, 3, 6])
@pytest.mark.parametrize("T", [0.3, 1.0, 2.5])
def test_basis_equals_scipy_clamped_cubic_spline(n_via: int, T: float) -> None:
    rng = np.random.default_rng(10 * n_via + int(10 * T))
    basis = ViaPointBasis(n_via, 23)
    p0, v0, vias, pT, vT = _random_inputs(rng, n_via)
    u = basis.pack(p0, v0, vias, pT, vT, T)
    knots_t = basis.knots * T
    ref = CubicSpline(knots_t, np.vstack([p0, vias, pT]), bc_type=((1, v0), (1, vT)))
    t_eval = basis.s_eval * T
    for order, (mat, scale) in enumerate(
        ((basis.pos, 1.0), (basis.vel, 1 / T), (basis.acc, 1 / T**2))
    ):
        want = ref(t_eval, order)
        got = mat @ u * scale
        assert np.max(np.abs(got - want)) <= 1e-12 * max(1.0, float(np.max(np.abs(want))))
    # arbitrary times, including the knots themselves
    s = np.concatenate([rng.uniform(0, 1, 50), basis.knots])
    P, V, A = basis.evaluate(u, T, s)
    for order, got in enumerate((P, V, A)):
        want = ref(s * T, order)
        assert np.max(np.abs(got - want)) <= 1e-12 * max(1.0, float(np.max(np.abs(want))))


def test_energy_matrix_is_the_acceleration_integral_and_prior_mean_its_minimum() -> None:
    rng = np.random.default_rng(3)
    basis = ViaPointBasis(4, 10)
    p0, v0, vias, pT, vT = _random_inputs(rng, 4)
    T = 0.7
    u = basis.pack(p0, v0, vias, pT, vT, T)
    s = np.linspace(0.0, 1.0, 400001)
    _, _, A = basis.rows(s)
    a = A @ u
    dense = np.trapezoid(np.sum(a * a, axis=1), s)
    assert np.trace(u.T @ basis.energy @ u) == pytest.approx(dense, rel=1e-8)
    # prior mean: the minimum-acceleration via-points, i.e. the single Hermite cubic
    bnd = np.stack([p0, T * v0, pT, T * vT])
    mean = basis.prior_mean @ bnd
    u_star = basis.pack(p0, v0, mean, pT, vT, T)
    e_star = np.trace(u_star.T @ basis.energy @ u_star)
    hermite = CubicSpline([0, T], np.vstack([p0, pT]), bc_type=((1, v0), (1, vT)))
    np.testing.assert_allclose(mean, hermite(basis.knots[1:-1] * T), atol=1e-12)
    for _ in range(20):
        du = basis.pack(p0, v0, mean + 1e-3 * rng.normal(size=mean.shape), pT, vT, T)
        assert np.trace(du.T @ basis.energy @ du) > e_star
    # prior covariance factor: unit largest marginal variance, positive definite
    cov = basis.prior_chol @ basis.prior_chol.T
    assert np.max(np.diag(cov)) == pytest.approx(1.0)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def _bounded(mpc: MalletMPC, P: np.ndarray, tol: float = 1e-6) -> bool:
    return bool(np.all(mpc.inside_bounds(P, tol=tol)))


def _follow_reference(
    mpc: MalletMPC, start: np.ndarray, contact: ContactTarget, t0: float, dt: float
) -> tuple[list, np.ndarray]:
    """Run the MPC with the mallet on its executed path (perfect tracking).

    Ticks are at ``t``; with the MPC's lead each plan starts at ``t + lead``, and the
    mallet at the next tick is on the path just planned (at its start when the lead is
    one period: the end of the command in flight).
    """
    p = start.copy()
    v = np.zeros(2)
    t = t0
    out = []
    while t < contact.t + 0.1:
        res = mpc.plan(p, v, contact, t)
        path = mpc.executed_path(
            np.linspace(t, max(contact.t, t + dt), 60)
        )  # dense, to the contact
        out.append((t, res, path))
        t = round(t + dt, 9)
        at = mpc.executed_path(np.array([t]))
        assert at is not None
        p, v = at[0][0], at[1][0]
    return out, p


def test_every_executed_candidate_stays_inside_the_table_bounds(mpc_parts: tuple) -> None:
    rng = np.random.default_rng(7)
    mpc = make_mpc(mpc_parts, seed=1)
    dt = mpc.config.dt
    n_ticks = 0
    for _ in range(12):
        mpc.reset()
        start = rng.uniform(mpc.lo, mpc.hi)
        c_pos = rng.uniform(mpc.lo, mpc.hi)
        ang = rng.uniform(-math.pi, math.pi)
        speed = rng.uniform(0.0, 1.2) * mpc.speed_map.max_speed(c_pos, ang)
        contact = ContactTarget(
            c_pos, speed * np.array([math.cos(ang), math.sin(ang)]), float(rng.uniform(0.3, 1.0))
        )
        ticks, _ = _follow_reference(mpc, start, contact, 0.0, dt)
        for t, res, path in ticks:
            n_ticks += 1
            assert res.n_candidates in (0, mpc.config.n_candidates)
            # the executed plan: its samples inside the MPC's bounds (the table bounds minus
            # the margin), the path between samples, densely, inside the table bounds
            assert path is not None
            if t + dt <= contact.t or res.braking:
                assert _bounded(mpc, path[0], tol=mpc.config.bound_margin)
            assert _bounded(mpc, res.samples_pos[res.samples_t <= contact.t + 1e-9])
            assert np.all(np.isfinite(res.reference.pos))
    assert n_ticks > 300


def test_perfect_tracking_reaches_the_contact_state_on_time(mpc_parts: tuple) -> None:
    mpc = make_mpc(mpc_parts, seed=2)
    c_pos = np.array([1.05, 0.12])
    v_c = 0.9 * mpc.speed_map.max_speed(c_pos, 0.2) * np.array([math.cos(0.2), math.sin(0.2)])
    contact = ContactTarget(c_pos, v_c, 0.64)
    ticks, _ = _follow_reference(mpc, np.array([0.7, -0.1]), contact, 0.0, mpc.config.dt)
    last = [(t, res) for t, res, _ in ticks if t + mpc.config.lead < contact.t][-1]
    t_last, res_last = last
    # the path executed at the last tick before contact passes the contact point at t_c
    p_c, v_at_c = mpc_path_at(mpc, ticks, contact.t)
    assert np.linalg.norm(p_c - c_pos) < 2e-3
    assert np.linalg.norm(v_at_c - v_c) / np.linalg.norm(v_c) < 0.05
    statuses = {res.status for _, res, _ in ticks}
    assert MpcStatus.OK in statuses and MpcStatus.BRAKING_PAST_CONTACT in statuses
    assert res_last.status in (MpcStatus.OK, MpcStatus.HOLDING_PLAN)


def mpc_path_at(mpc: MalletMPC, ticks: list, t_abs: float) -> tuple[np.ndarray, np.ndarray]:
    """State of the reference sequence at an absolute time (linear between ticks)."""
    ts = np.array([res.reference.t for _, res, _ in ticks])
    P = np.array([res.reference.pos for _, res, _ in ticks])
    V = np.array([res.reference.vel for _, res, _ in ticks])
    return (
        np.array([np.interp(t_abs, ts, P[:, k]) for k in range(2)]),
        np.array([np.interp(t_abs, ts, V[:, k]) for k in range(2)]),
    )


@pytest.mark.parametrize(
    "pos, vel, contact_t, t",
    [
        ([np.nan, 0.0], [0.0, 0.0], 0.5, 0.0),
        ([0.8, 0.0], [np.inf, 0.0], 0.5, 0.0),
        ([0.8, 0.0, 0.1], [0.0, 0.0], 0.5, 0.0),
        ([0.8, 0.0], [0.0, 0.0], np.nan, 0.0),
        ([0.8, 0.0], [0.0, 0.0], 0.5, np.nan),
    ],
)
def test_bad_inputs_brake_and_never_raise(
    mpc_parts: tuple, pos: list, vel: list, contact_t: float, t: float
) -> None:
    mpc = make_mpc(mpc_parts)
    contact = ContactTarget(np.array([1.0, 0.0]), np.array([1.0, 0.0]), contact_t)
    res = mpc.plan(np.array(pos), np.array(vel), contact, t)
    assert res.braking and res.status is MpcStatus.BRAKING_BAD_INPUT
    # no state ever known: the QP is asked to stop the arm itself
    first_state_bad = (
        not np.all(np.isfinite(pos)) or len(pos) != 2 or not np.isfinite(vel).all() or np.isnan(t)
    )
    assert res.reference.brake == first_state_bad
    # after a good tick, a NaN measurement brakes smoothly from the last reference
    mpc.reset()
    good = mpc.plan(
        np.array([0.8, 0.0]),
        np.array([0.5, 0.0]),
        ContactTarget(np.array([1.0, 0.0]), np.array([1.0, 0.0]), 0.5),
        0.0,
    )
    assert good.status is MpcStatus.OK
    res = mpc.plan(np.array([np.nan, 0.0]), np.zeros(2), contact, 0.02)
    assert res.status is MpcStatus.BRAKING_BAD_INPUT and not res.reference.brake
    assert np.all(np.isfinite(res.reference.pos))
    assert np.linalg.norm(res.reference.vel) <= np.linalg.norm(good.reference.vel) + 1e-9


def test_past_close_far_and_unreachable_contacts_give_the_braking_candidate(
    mpc_parts: tuple,
) -> None:
    mpc = make_mpc(mpc_parts)
    p, v = np.array([0.9, 0.0]), np.array([0.6, 0.2])
    cases = [
        (
            ContactTarget(np.array([1.0, 0.0]), np.array([1.0, 0.0]), -0.1),
            MpcStatus.BRAKING_PAST_CONTACT,
        ),
        (
            ContactTarget(np.array([1.0, 0.0]), np.array([1.0, 0.0]), 0.03),
            MpcStatus.BRAKING_TOO_CLOSE,
        ),
        (
            ContactTarget(np.array([1.0, 0.0]), np.array([1.0, 0.0]), 50.0),
            MpcStatus.BRAKING_TOO_FAR,
        ),
        (
            ContactTarget(np.array([1.7, 0.0]), np.array([1.0, 0.0]), 0.5),
            MpcStatus.BRAKING_UNREACHABLE,
        ),
        (
            ContactTarget(np.array([1.0, 0.6]), np.array([1.0, 0.0]), 0.5),
            MpcStatus.BRAKING_UNREACHABLE,
        ),
    ]
    for contact, status in cases:
        mpc.reset()
        res = mpc.plan(p, v, contact, 0.0)
        assert res.status is status and res.braking
        # constant deceleration along the current velocity
        dv = res.reference.vel - v
        assert abs(dv[0] * v[1] - dv[1] * v[0]) < 1e-9
        assert np.linalg.norm(res.reference.vel) < np.linalg.norm(v)
        assert np.linalg.norm(dv) / mpc.config.dt <= mpc.config.a_brake + 1e-6


def test_braking_toward_a_rim_stops_inside_the_bounds(mpc_parts: tuple) -> None:
    mpc = make_mpc(mpc_parts)
    p = np.array([mpc.lo[0] + 0.05, mpc.hi[1] - 0.04])
    v = np.array([-1.5, 1.5])
    contact = ContactTarget(np.array([1.0, 0.0]), np.array([1.0, 0.0]), -1.0)
    res = mpc.plan(p, v, contact, 0.0)
    path = mpc.executed_path(np.linspace(0.0, 1.0, 200))
    assert res.braking and path is not None
    assert _bounded(mpc, path[0])
    assert np.linalg.norm(path[1][-1]) < 1e-9


def test_go_to_reaches_the_point_and_holds_at_rest(mpc_parts: tuple) -> None:
    mpc = make_mpc(mpc_parts, seed=4)
    p, v = np.array([1.1, 0.3]), np.array([0.4, -0.2])
    target = np.array([0.65, 0.0])
    t = 0.0
    statuses = []
    for _ in range(120):
        res = mpc.go_to(p, v, target, t)
        statuses.append(res.status)
        assert _bounded(mpc, res.samples_pos, tol=1e-6) or not mpc.inside_bounds(p)
        p, v = res.reference.pos, res.reference.vel
        t = round(t + mpc.config.dt, 9)
    assert statuses[0] is MpcStatus.GOTO
    assert statuses[-1] is MpcStatus.HOLDING_POINT
    np.testing.assert_allclose(p, target, atol=1e-9)
    assert np.linalg.norm(v) == 0.0
    first_hold = statuses.index(MpcStatus.HOLDING_POINT)
    assert first_hold * mpc.config.dt < 1.5


def test_feasibility_flag_separates_easy_and_impossible_contacts(mpc_parts: tuple) -> None:
    mpc = make_mpc(mpc_parts, seed=5)
    start = np.array([0.7, 0.0])
    easy = ContactTarget(np.array([0.9, 0.05]), np.array([0.6, 0.0]), 0.8)
    res = mpc.plan(start, np.zeros(2), easy, 0.0)
    assert res.status is MpcStatus.OK and res.feasible
    assert res.timing_error == 0.0 and res.velocity_error <= mpc.config.feasible_vel_tol
    # 0.7 m in 0.3 s, ending at the map's top radial speed: beyond the limits
    mpc.reset()
    c_pos = np.array([1.35, -0.3])
    hard = ContactTarget(c_pos, np.array([mpc.speed_map.max_speed(c_pos, 0.0), 0.0]), 0.3)
    res = mpc.plan(start, np.zeros(2), hard, 0.0)
    assert not res.feasible
    assert res.timing_error > 0.0 or res.velocity_error > mpc.config.feasible_vel_tol or res.braking


def test_a_hit_follows_through_at_its_contact_velocity_then_brakes(mpc_parts: tuple) -> None:
    mpc = make_mpc(mpc_parts, seed=2)
    c_pos = np.array([1.05, 0.12])
    v_c = 0.8 * mpc.speed_map.max_speed(c_pos, 0.0) * np.array([1.0, 0.0])
    contact = ContactTarget(c_pos, v_c, 0.64)
    ticks, _ = _follow_reference(mpc, np.array([0.8, 0.1]), contact, 0.0, mpc.config.dt)
    lead = mpc.config.lead  # a tick at t plans from t + lead
    after = [(t + lead, res) for t, res, _ in ticks if t + lead >= contact.t]
    follow = [res for t, res in after if t - contact.t < mpc.config.follow_through - 1e-9]
    assert follow and all(r.status is MpcStatus.FOLLOW_THROUGH for r in follow)
    for r in follow:  # on along the contact velocity, not braking
        assert np.linalg.norm(r.reference.vel - v_c) / np.linalg.norm(v_c) < 0.1
    later = [res for t, res in after if t - contact.t >= mpc.config.follow_through + 1e-9]
    assert later and all(r.status is MpcStatus.BRAKING_PAST_CONTACT for r in later)


def test_a_push_brakes_at_its_contact_time(mpc_parts: tuple) -> None:
    mpc = make_mpc(mpc_parts, seed=2)
    c_pos = np.array([1.05, 0.12])
    contact = ContactTarget(c_pos, np.array([0.5, 0.0]), 0.64, follow_through=False)
    ticks, _ = _follow_reference(mpc, np.array([0.8, 0.1]), contact, 0.0, mpc.config.dt)
    after = [res for t, res, _ in ticks if t >= contact.t]
    assert after and all(r.status is MpcStatus.BRAKING_PAST_CONTACT for r in after)
