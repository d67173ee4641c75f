"""Puck modes: contacts against analytic answers, Jacobians, Monte Carlo, the fit."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy import linalg as sla
from scipy.stats import norm

from airli_ros.core.errors import ModelError
from airli_ros.core.geometry import load_table
from airli_ros.core.puck_dynamics import (
    LearnedPuckModel,
    MalletState,
    Mode,
    ModeFit,
    ModeParams,
    PhysicsParams,
    PhysicsPuckModel,
    PuckModel,
    TransitionDataset,
    contact_flags_from_geometry,
    fit_modes,
    load_contact_settings,
    load_physics_params,
    load_puck_model,
    transitions_from_track,
)
from airli_ros.core.puck_dynamics import _One as OneStep

TABLE = load_table()
CENTRE = TABLE.table_to_base(np.zeros(2))  # (1.51, 0)
X_LIM, Y_LIM = TABLE.puck_bounds_table()  # (0.94235, 0.48735)
R_CONTACT = TABLE.puck_radius + TABLE.mallet_radius
P_SMALL = np.eye(4) * 1e-8


@pytest.fixture(scope="module")
def model() -> PhysicsPuckModel:
    return PhysicsPuckModel(TABLE, load_physics_params(), load_contact_settings())


def _slide(c: float, v0: float, d: float) -> tuple[float, float]:
    """Time to slide distance d from speed v0 under dv/dt = -c v, and the speed there."""
    tau = -math.log(1.0 - c * d / v0) / c
    return tau, v0 * math.exp(-c * tau)


def _fd_jacobian(model: PhysicsPuckModel, s: np.ndarray, dt: float,
                 mallet: MalletState | None) -> np.ndarray:
    jac = np.zeros((4, 4))
    eps = 1e-6
    for j in range(4):
        d = np.zeros(4)
        d[j] = eps
        jac[:, j] = (model.step(s + d, P_SMALL, dt, mallet).mean
                     - model.step(s - d, P_SMALL, dt, mallet).mean) / (2 * eps)
    return jac


def test_physics_model_satisfies_protocol(model: PhysicsPuckModel) -> None:
    assert isinstance(model, PuckModel)
    p = load_physics_params()
    assert (p.free_damping, p.rim_restitution_normal, p.rim_restitution_tangential,
            p.mallet_restitution) == (0.5, 0.72, 0.81, 0.4)


def test_free_slide_matches_exponential_decay(model: PhysicsPuckModel) -> None:
    s = np.array([CENTRE[0], 0.0, 1.0, 0.5])
    res = model.step(s, P_SMALL, 0.2)
    k = (1 - math.exp(-0.5 * 0.2)) / 0.5
    np.testing.assert_allclose(res.mean, [CENTRE[0] + k, 0.5 * k, math.exp(-0.1),
                                          0.5 * math.exp(-0.1)], atol=1e-12)
    assert res.mode == Mode.FREE


@pytest.mark.parametrize("vy", [0.8, 2.0, 4.0])
def test_side_rim_bounce_against_analytic(model: PhysicsPuckModel, vy: float) -> None:
    s = np.array([CENTRE[0], 0.0, 0.3, vy])
    tau, v_hit = _slide(0.5, math.hypot(0.3, vy), Y_LIM / (vy / math.hypot(0.3, vy)))
    dt = tau + 0.1
    res = model.step(s, P_SMALL, dt)
    vx_hit, vy_hit = 0.3 * v_hit / math.hypot(0.3, vy), vy * v_hit / math.hypot(0.3, vy)
    vx_post, vy_post = 0.81 * vx_hit, -0.72 * vy_hit
    rest = dt - tau
    k = (1 - math.exp(-0.5 * rest)) / 0.5
    x_hit = CENTRE[0] + 0.3 * (1 - math.exp(-0.5 * tau)) / 0.5
    expect = [x_hit + vx_post * k, Y_LIM + vy_post * k,
              vx_post * math.exp(-0.5 * rest), vy_post * math.exp(-0.5 * rest)]
    np.testing.assert_allclose(res.mean, expect, atol=1e-10)
    assert res.mode == Mode.WALL
    # a rollout finds the same bounce
    ro = model.rollout(s, P_SMALL, horizon=dt, dt=0.01)
    np.testing.assert_allclose(ro.mean[-1], expect, atol=1e-9)
    assert Mode.WALL in set(ro.modes.tolist())


def test_end_rim_bounces_outside_the_mouth_and_passes_inside(model: PhysicsPuckModel) -> None:
    our_goal_x = CENTRE[0] - TABLE.x_rim
    outside = model.rollout(np.array([CENTRE[0], 0.3, -2.0, 0.0]), P_SMALL, horizon=1.5,
                            dt=0.02, until_x=our_goal_x)
    assert not outside.crossed
    assert outside.mean[-1, 2] > 0.0  # came back after the end rim
    inside = model.rollout(np.array([CENTRE[0], 0.05, -2.0, 0.0]), P_SMALL, horizon=1.5,
                           dt=0.02, until_x=our_goal_x)
    assert inside.crossed
    tau, v = _slide(0.5, 2.0, TABLE.x_rim)
    assert inside.t_cross == pytest.approx(tau, abs=1e-9)
    assert inside.state_cross[2] == pytest.approx(-v, abs=1e-9)


def test_corner_is_two_contacts_in_one_step(model: PhysicsPuckModel) -> None:
    # aimed at the far right corner: side and end rim within one 0.1 s step
    s = np.array([CENTRE[0] + X_LIM - 0.05, Y_LIM - 0.05, 1.5, 1.5])
    res = model.step(s, P_SMALL, 0.1)
    assert res.mode == Mode.WALL
    assert res.mean[2] < 0.0 and res.mean[3] < 0.0
    k = (1 - math.exp(-0.05)) / 0.5
    # with equal incoming components both rims reflect: velocity = decay * (-0.72 * 0.81) each
    np.testing.assert_allclose(res.mean[2:], -0.72 * 0.81 * 1.5 * math.exp(-0.05), atol=1e-9)
    assert abs(res.mean[0] - CENTRE[0]) <= X_LIM and abs(res.mean[1]) <= Y_LIM
    assert k > 0


@pytest.mark.parametrize(
    "s,dt,mallet",
    [
        (np.array([1.4, 0.1, 1.0, 0.5]), 1 / 120, None),
        (np.array([1.51, 0.45, 0.5, 2.0]), 0.05, None),
        (np.array([2.35, 0.40, 2.0, 1.5]), 0.1, None),
        (np.array([1.0, -0.25, -1.0, 0.0]), 0.05, MalletState([0.9, -0.3], [0.5, 0.5])),
        (np.array([1.2, 0.0, -0.5, 0.2]), 0.04, MalletState([1.05, 0.02], [1.5, 0.1])),
    ],
)
def test_step_jacobian_matches_finite_differences(
    model: PhysicsPuckModel, s: np.ndarray, dt: float, mallet: MalletState | None
) -> None:
    res = model.step(s, P_SMALL, dt, mallet)
    np.testing.assert_allclose(res.jacobian, _fd_jacobian(model, s, dt, mallet), atol=1e-7)


def test_mallet_contact_head_on_and_glancing(model: PhysicsPuckModel) -> None:
    mean, cov = model.mallet_contact(np.array([1.0, 0.0, 0.0, 0.0]),
                                     MalletState([1.0 - R_CONTACT, 0.0], [2.0, 0.0]))
    np.testing.assert_allclose(mean, [1.0, 0.0, 2.8, 0.0], atol=1e-12)  # (1 + e) v_m
    assert cov[2, 2] == pytest.approx(4e-4 + 1e-2 * 4.0)
    # puck moving in, mallet still: normal reversed with e, tangential kept by k_t
    mean, _ = model.mallet_contact(np.array([1.0, 0.0, -1.0, 0.5]),
                                   MalletState([1.0 - R_CONTACT, 0.0], [0.0, 0.0]))
    np.testing.assert_allclose(mean[2:], [0.4, 0.85 * 0.5], atol=1e-12)
    # separating: no contact
    mean, cov = model.mallet_contact(np.array([1.0, 0.0, 1.0, 0.0]),
                                     MalletState([1.0 - R_CONTACT, 0.0], [0.0, 0.0]))
    np.testing.assert_allclose(mean[2:], [1.0, 0.0])
    assert np.all(cov == 0.0)


def test_step_with_moving_mallet_hits_at_the_right_time(model: PhysicsPuckModel) -> None:
    puck = np.array([1.2, 0.0, 0.0, 0.0])
    mallet = MalletState([1.2 - R_CONTACT - 0.02, 0.0], [1.0, 0.0])
    res = model.step(puck, P_SMALL, 0.03, mallet)
    assert res.mode == Mode.MALLET
    # contact after 20 ms, then 10 ms of free slide at 1.4 m/s
    k = (1 - math.exp(-0.5 * 0.01)) / 0.5
    np.testing.assert_allclose(res.mean, [1.2 + 1.4 * k, 0.0, 1.4 * math.exp(-0.005), 0.0],
                               atol=1e-9)


def test_covariance_grows_and_stays_symmetric_pd(model: PhysicsPuckModel) -> None:
    ro = model.rollout(np.array([1.3, 0.1, 2.5, 1.7]), np.diag([1e-6, 1e-6, 1e-4, 1e-4]),
                       horizon=3.0, dt=0.01)
    assert (ro.modes == Mode.WALL).sum() >= 3
    for cov in ro.cov:
        np.testing.assert_allclose(cov, cov.T, atol=1e-15)
        assert np.linalg.eigvalsh(cov).min() > 0.0
    assert np.trace(ro.cov[-1][:2, :2]) > np.trace(ro.cov[1][:2, :2])


def test_sample_rollouts_goal_probability_matches_analytic() -> None:
    quiet = PhysicsParams(free_pos_noise=0.0, free_vel_noise=0.0, free_vel_noise_speed=0.0)
    model = PhysicsPuckModel(TABLE, quiet, load_contact_settings())
    rng = np.random.default_rng(3)
    sy, svy, vx = 0.05, 0.1, -2.0
    mean = np.array([CENTRE[0], 0.02, vx, 0.0])
    cov = np.diag([1e-10, sy**2, 1e-12, svy**2])
    goal_x = CENTRE[0] - TABLE.x_rim
    out = model.sample_rollouts(mean, cov, 4000, rng, horizon=1.5, dt=0.02, until_x=goal_x)
    # isotropic damping keeps the path straight: y at the end rim = y0 + (vy / vx) d
    d = TABLE.x_rim - TABLE.puck_radius
    sd = math.hypot(sy, svy * d / abs(vx))
    mouth = TABLE.goal_half_width - load_contact_settings().mouth_clearance
    p_expect = norm.cdf((mouth - 0.02) / sd) - norm.cdf((-mouth - 0.02) / sd)
    assert out.crossed.mean() == pytest.approx(p_expect, abs=0.025)
    assert out.p_cross_within(-0.2, 0.2) == pytest.approx(out.crossed.mean())
    tau, v = _slide(0.5, 2.0, TABLE.x_rim)
    np.testing.assert_allclose(np.nanmedian(out.t_cross[out.crossed]), tau, atol=0.002)
    np.testing.assert_allclose(np.nanmedian(out.v_cross[out.crossed, 0]), -v, atol=0.01)


def test_mode_params_reject_bad_matrices() -> None:
    good = PhysicsParams().to_modes()
    with pytest.raises(ModelError, match="shape"):
        ModeParams(**{**good.__dict__, "wall_map": np.eye(3)})
    with pytest.raises(ModelError, match="position columns"):
        ModeParams(**{**good.__dict__, "wall_map": 2 * np.eye(4)})
    with pytest.raises(ModelError, match="semi-definite"):
        ModeParams(**{**good.__dict__, "free_noise0": -np.eye(4)})
    with pytest.raises(ModelError, match="not found"):
        ModeFit.from_yaml("/nonexistent/puck_dynamics.yaml")


# ------------------------------------------------------------------ fitting

TRUE = PhysicsParams(
    free_damping=0.3, rim_restitution_normal=0.65, rim_restitution_tangential=0.9,
    mallet_restitution=0.5, mallet_tangential=0.7, free_pos_noise=1e-7, free_vel_noise=1e-3,
    free_vel_noise_speed=2e-3, wall_pos_noise=1e-8, wall_vel_noise=1e-3,
    wall_normal_noise_speed=2e-3, wall_tangential_noise_speed=1e-3, mallet_pos_noise=1e-8,
    mallet_vel_noise=1e-3, mallet_normal_noise_speed=5e-3, mallet_tangential_noise_speed=2e-3)
DT = 1e-3


def _synthetic_dataset(rng: np.random.Generator) -> TransitionDataset:
    model = PhysicsPuckModel(TABLE, TRUE)
    parts = []
    n = 1500
    side = rng.integers(0, 4, n)
    ang = rng.uniform(-1.2, 1.2, n)
    speed = rng.uniform(0.3, 3.0, n)
    starts = np.zeros((n, 4))
    normals = np.array([[0.0, -1.0], [0.0, 1.0], [-1.0, 0.0], [1.0, 0.0]])
    for i in range(n):
        n_in = normals[side[i]]
        t_dir = np.array([-n_in[1], n_in[0]])
        if side[i] < 2:
            p = np.array([CENTRE[0] + rng.uniform(-0.8, 0.8), Y_LIM * (1 if side[i] == 0 else -1)])
        else:
            p = np.array([CENTRE[0] + X_LIM * (1 if side[i] == 2 else -1),
                          rng.uniform(0.15, 0.45) * rng.choice([-1, 1])])
        p = p + n_in * rng.uniform(0.0, 0.02)
        v = speed[i] * (-math.cos(ang[i]) * n_in + math.sin(ang[i]) * t_dir)
        starts[i] = [*p, *v]
    x, modes = model.simulate(starts, steps=30, dt=DT, rng=rng)
    t = np.arange(31) * DT
    parts += [transitions_from_track(t, x[i], modes[i]) for i in range(n)]
    # long free slides pin the damping down
    k = 100
    slides = np.column_stack([rng.uniform(CENTRE[0] - 0.3, CENTRE[0] + 0.3, k),
                              rng.uniform(-0.2, 0.2, k), rng.normal(0, 0.15, (k, 2))])
    x, modes = model.simulate(slides, steps=1000, dt=DT, rng=rng)
    t = np.arange(1001) * DT
    parts += [transitions_from_track(t, x[i], modes[i]) for i in range(k)]
    m = 2500
    puck = np.column_stack([rng.uniform(CENTRE[0] - 0.6, CENTRE[0] + 0.6, m),
                            rng.uniform(-0.3, 0.3, m), rng.normal(0, 1.0, (m, 2))])
    phi = rng.uniform(0, 2 * np.pi, m)
    nrm = np.column_stack([np.cos(phi), np.sin(phi)])
    mal = np.concatenate([puck[:, :2] - nrm * (R_CONTACT + rng.uniform(0, 0.01, m))[:, None],
                          nrm * rng.uniform(0.5, 3.0, m)[:, None] + rng.normal(0, 0.5, (m, 2))],
                         axis=1)
    x, modes = model.simulate(puck, steps=20, dt=DT, rng=rng, mallets=mal)
    t = np.arange(21) * DT
    for i in range(m):
        track_m = np.repeat(mal[i][None], 21, axis=0)
        track_m[:, :2] += track_m[:, 2:] * t[:, None]
        parts.append(transitions_from_track(t, x[i], modes[i], track_m))
    return TransitionDataset.concatenate(parts, seed=7)


@pytest.fixture(scope="module")
def fitted() -> tuple[ModeFit, TransitionDataset]:
    ds = _synthetic_dataset(np.random.default_rng(7))
    return fit_modes(ds, TABLE), ds


def _cov_at(s0: np.ndarray, s1: np.ndarray, speed: float) -> np.ndarray:
    return s0 + speed**2 * s1


def test_fit_recovers_free_mode(fitted: tuple[ModeFit, TransitionDataset]) -> None:
    fit, _ = fitted
    true = TRUE.to_modes()
    a_true = sla.expm(true.free_generator * DT)
    np.testing.assert_allclose(fit.free_a, a_true[:4, :4], atol=1e-5)
    np.testing.assert_allclose(fit.free_b, 0.0, atol=1e-5)
    assert fit.dt0 == pytest.approx(DT)
    learned = fit.to_modes()
    np.testing.assert_allclose(learned.free_generator[2:4, 2:4], -0.3 * np.eye(2), atol=0.01)
    for speed in (0.5, 1.5, 3.0):
        got = _cov_at(learned.free_noise0, learned.free_noise1, speed)[2:, 2:]
        want = _cov_at(true.free_noise0, true.free_noise1, speed)[2:, 2:]
        np.testing.assert_allclose(np.diag(got), np.diag(want), rtol=0.05)
        assert abs(got[0, 1]) < 0.05 * want[0, 0]
    assert fit.counts["free"] > 50_000


def test_fit_recovers_wall_and_mallet_modes(fitted: tuple[ModeFit, TransitionDataset]) -> None:
    fit, _ = fitted
    true = TRUE.to_modes()
    np.testing.assert_allclose(fit.wall_a, true.wall_map, atol=0.01)
    np.testing.assert_allclose(fit.mallet_a, true.mallet_a, atol=0.015)
    np.testing.assert_allclose(fit.mallet_b, true.mallet_b, atol=0.015)
    for speed in (1.0, 2.5):
        for got0, got1, want0, want1 in (
            (fit.wall_sigma0, fit.wall_sigma1, true.wall_noise0, true.wall_noise1),
            (fit.mallet_sigma0, fit.mallet_sigma1, true.mallet_noise0, true.mallet_noise1),
        ):
            got = np.diag(_cov_at(got0, got1, speed))[2:]
            want = np.diag(_cov_at(want0, want1, speed))[2:]
            np.testing.assert_allclose(got, want, rtol=0.2)
    assert fit.counts["wall"] > 1000 and fit.counts["mallet"] > 1500


def test_learned_model_round_trips_yaml_and_predicts_like_truth(
    fitted: tuple[ModeFit, TransitionDataset], tmp_path: Path
) -> None:
    fit, ds = fitted
    path = tmp_path / "puck_dynamics.yaml"
    fit.to_yaml(path, {"command": "pytest synthetic", "seed": ds.seed, "size": len(ds)})
    text = path.read_text()
    assert "# command: pytest synthetic" in text and "seed: 7" in text
    back = ModeFit.from_yaml(path)
    np.testing.assert_allclose(back.wall_a, fit.wall_a)
    learned = LearnedPuckModel(TABLE, back, load_contact_settings())
    truth = PhysicsPuckModel(TABLE, TRUE, load_contact_settings())
    assert isinstance(learned, PuckModel)
    s = np.array([1.3, 0.1, 2.5, 1.6])
    mal = MalletState([1.3 + 0.3, 0.1 + 0.27], [0.0, 0.0])
    a = learned.rollout(s, P_SMALL, horizon=1.0, dt=1 / 120)
    b = truth.rollout(s, P_SMALL, horizon=1.0, dt=1 / 120)
    assert (b.modes == Mode.WALL).sum() >= 2
    assert np.abs(a.mean[:, :2] - b.mean[:, :2]).max() < 0.01
    pa, _ = learned.mallet_contact(np.array([1.0, 0.0, -1.0, 0.3]), mal)
    pb, _ = truth.mallet_contact(np.array([1.0, 0.0, -1.0, 0.3]), mal)
    np.testing.assert_allclose(pa, pb, atol=0.03)


def test_transitions_from_state_flags_span_soft_contacts() -> None:
    t = np.arange(8) * DT
    states = np.arange(32, dtype=float).reshape(8, 4)
    flags = np.array([0, 0, 1, 1, 1, 0, 0, 0])
    ds = transitions_from_track(t, states, flags, labels="state")
    np.testing.assert_array_equal(ds.mode, [0, 1, 0, 0])
    np.testing.assert_allclose(ds.dt, [DT, 4 * DT, DT, DT])
    np.testing.assert_allclose(ds.s[1], states[1])
    np.testing.assert_allclose(ds.s_next[1], states[5])


def test_geometric_flags_feed_a_wall_fit(model: PhysicsPuckModel) -> None:
    # a 1 kHz track with rim bounces, labelled from geometry only (as for sim data
    # without contact flags): the flagged runs become wall transitions the fit uses
    rng = np.random.default_rng(4)
    starts = np.column_stack([np.full(60, CENTRE[0]), rng.uniform(-0.2, 0.2, 60),
                              rng.uniform(-0.5, 0.5, 60), rng.choice([-1, 1], 60)
                              * rng.uniform(1.0, 2.5, 60)])
    x, modes = model.simulate(starts, steps=400, dt=DT, rng=None)
    t = np.arange(401) * DT
    parts = []
    for i in range(60):
        flags = contact_flags_from_geometry(x[i], TABLE, margin=0.002)
        assert flags[modes[i] == Mode.WALL].all() or (modes[i] == Mode.WALL).sum() == 0
        parts.append(transitions_from_track(t, x[i], flags, labels="state"))
    ds = TransitionDataset.concatenate(parts)
    assert (ds.mode == Mode.WALL).sum() >= 40
    fit = fit_modes(ds, TABLE)
    np.testing.assert_allclose(np.diag(fit.wall_a)[2:], [-0.72, 0.81], atol=1e-6)


def test_rollout_states_batch_matches_single_rollouts(model: PhysicsPuckModel) -> None:
    starts = np.array([[CENTRE[0], 0.0, -2.0, 0.1], [CENTRE[0], 0.3, -2.0, 0.0],
                       [CENTRE[0] - 0.2, -0.2, -1.0, 1.5]])
    goal_x = CENTRE[0] - TABLE.x_rim
    batch = model.rollout_states(starts, None, horizon=1.5, dt=0.02, until_x=goal_x)
    for i, s in enumerate(starts):
        one = model.rollout(s, P_SMALL, horizon=1.5, dt=0.02, until_x=goal_x)
        assert bool(batch.crossed[i]) == one.crossed
        if one.crossed:
            assert batch.t_cross[i] == pytest.approx(one.t_cross, abs=1e-12)
            np.testing.assert_allclose(batch.v_cross[i], one.state_cross[2:], atol=1e-12)
    assert batch.crossed[0] and not batch.crossed[1]  # into the mouth; off the end rim


# ---- the scalar one-state contact path of step() against the batch engine

SCALAR_RTOL = 1e-12
# after a mallet contact the covariance and Jacobian carry the rounding noise of the
# contact map's central differences (step 1e-7 m: ~1e-16 / 1e-7 relative), in both paths
MALLET_FD_RTOL = 1e-8


def _unit(angle: float) -> np.ndarray:
    return np.array([math.cos(angle), math.sin(angle)])


def _random_cov(rng: np.random.Generator) -> np.ndarray:
    low = rng.standard_normal((4, 4)) * np.array([2e-3, 2e-3, 5e-2, 5e-2])[:, None]
    return low @ low.T + np.diag([1e-7, 1e-7, 1e-5, 1e-5])


def _contact_case(
    rng: np.random.Generator, kind: str
) -> tuple[np.ndarray, np.ndarray, float, MalletState | None]:
    """A puck state about to meet a rim, a corner, the goal mouth or a moving mallet."""
    cx, cy = CENTRE
    speed = rng.uniform(0.2, 4.0)
    mallet = None
    if kind == "side":
        sy = rng.choice([-1.0, 1.0])
        pos = np.array([cx + 0.95 * rng.uniform(-X_LIM, X_LIM),
                        cy + sy * (Y_LIM - rng.uniform(0.0, 0.04))])
        vel = speed * _unit(rng.uniform(0.1, math.pi - 0.1)) * np.array([1.0, sy])
    elif kind == "corner":
        sx, sy = rng.choice([-1.0, 1.0], size=2)
        pos = np.array([cx + sx * (X_LIM - rng.uniform(0.0, 0.06)),
                        cy + sy * (Y_LIM - rng.uniform(0.0, 0.06))])
        vel = speed * _unit(rng.uniform(0.1, math.pi / 2 - 0.1)) * np.array([sx, sy])
    elif kind == "mouth":  # either side of the mouth's edge, some already past the line
        sx = rng.choice([-1.0, 1.0])
        pos = np.array([cx + sx * (X_LIM - rng.uniform(-0.015, 0.04)),
                        cy + rng.uniform(-1.3, 1.3) * TABLE.goal_half_width])
        vel = speed * np.array([sx * rng.uniform(0.3, 1.0), rng.uniform(-0.7, 0.7)])
    else:  # a mallet closing in (kind "mallet_rim": next to a rim as well)
        if kind == "mallet":
            pos = np.array([cx + rng.uniform(-0.7, 0.7) * X_LIM,
                            cy + rng.uniform(-0.7, 0.7) * Y_LIM])
        else:
            sy = rng.choice([-1.0, 1.0])
            pos = np.array([cx + rng.uniform(-0.8, 0.8) * X_LIM,
                            cy + sy * (Y_LIM - rng.uniform(0.0, 0.05))])
        ang = rng.uniform(-math.pi, math.pi)
        m_pos = pos - (R_CONTACT + rng.uniform(0.0, 0.06)) * _unit(ang)
        mallet = MalletState(m_pos, rng.uniform(0.3, 3.0) * _unit(ang + rng.uniform(-0.6, 0.6)))
        vel = speed * rng.uniform(0.0, 1.0) * _unit(rng.uniform(-math.pi, math.pi))
    dt = float(rng.choice([1 / 120, 1 / 120, rng.uniform(0.02, 0.08)]))  # up to 4 sub-steps
    return np.concatenate([pos, vel]), _random_cov(rng), dt, mallet


def _assert_close(actual: np.ndarray, expected: np.ndarray, rtol: float, what: str) -> None:
    scale = max(float(np.abs(expected).max()), 1e-300)
    np.testing.assert_allclose(actual, expected, rtol=rtol, atol=rtol * scale, err_msg=what)


@pytest.mark.parametrize("variant", ["learned", "physics", "physics_one_event"])
def test_scalar_contact_step_matches_batch_engine(variant: str) -> None:
    model = load_puck_model("physics" if variant.startswith("physics") else "learned", TABLE)
    if variant == "physics_one_event":  # the event cap: the rest of a sub-step slides free
        model = PhysicsPuckModel(TABLE, load_physics_params(),
                                 replace(load_contact_settings(), max_events_per_step=1))
    max_substep = model.settings.max_substep
    rng = np.random.default_rng(7)
    seen = {"wall": 0, "mallet": 0, "multi": 0, "substeps": 0, "mixed": 0, "goal": 0}
    for kind in ("side", "corner", "mouth", "mallet", "mallet_rim"):
        for i in range(40):
            s, p, dt, mallet = _contact_case(rng, kind)
            mal = None if mallet is None else mallet.as_vector()
            prop = model._propagate(s[None], dt, mallet=None if mal is None else mal[None],
                                    cov=p[None], want_jac=True)
            ref = OneStep.of(prop)
            one = model._step_one(s, p, dt, mal)
            tag = f"{kind} #{i}: s={s.tolist()}, dt={dt}, mallet={mal}"
            assert one.mode == ref.mode, tag
            fd = MALLET_FD_RTOL if ref.mode == Mode.MALLET else SCALAR_RTOL
            _assert_close(one.mean, ref.mean, SCALAR_RTOL, f"mean, {tag}")
            _assert_close(one.cov, ref.cov, fd, f"cov, {tag}")
            _assert_close(one.jac, ref.jac, fd, f"jacobian, {tag}")
            # the last rim contact, which the filter's mixing reads
            assert math.isfinite(one.wall_tau) == math.isfinite(ref.wall_tau), tag
            if math.isfinite(ref.wall_tau):
                assert one.wall_tau == pytest.approx(ref.wall_tau, rel=SCALAR_RTOL), tag
                np.testing.assert_array_equal(one.wall_normal, ref.wall_normal, err_msg=tag)
                _assert_close(one.wall_pre, ref.wall_pre, SCALAR_RTOL, f"wall_pre, {tag}")
                _assert_close(one.wall_pre_cov, ref.wall_pre_cov, fd, f"wall_pre_cov, {tag}")
            # step() as a whole, with and without the two-branch mixing
            plain = model.step(s, p, dt, mallet)
            for mix in (False, True):
                res = model.step(s, p, dt, mallet, mix_contacts=mix)
                want = model._step_result(ref, dt, mix)
                assert res.mode == want.mode, tag
                _assert_close(res.mean, want.mean, fd if mix else SCALAR_RTOL, f"mix {mix}, {tag}")
                _assert_close(res.cov, want.cov, fd, f"mix {mix} cov, {tag}")
                _assert_close(res.jacobian, want.jacobian, fd, f"mix {mix} jacobian, {tag}")
                if mix and not np.array_equal(res.mean, plain.mean):
                    seen["mixed"] += 1
            seen["wall"] += int(ref.mode == Mode.WALL)
            seen["mallet"] += int(ref.mode == Mode.MALLET)
            seen["multi"] += int(prop.events[0] >= 2)
            seen["substeps"] += int(dt > max_substep and ref.mode != Mode.FREE)
            seen["goal"] += int(abs(s[0] - CENTRE[0]) > X_LIM + 0.01)
    # the draws reach every branch: rims, mallet, several events, sub-steps, mixing, goals
    assert min(seen.values()) >= 5, seen


@pytest.mark.parametrize("kind", ["learned", "physics"])
def test_scalar_building_blocks_match_batch_ones(kind: str) -> None:
    model = load_puck_model(kind, TABLE)
    rng = np.random.default_rng(3)
    for _ in range(50):
        s = np.concatenate([CENTRE + rng.uniform(-0.9, 0.9, 2) * [X_LIM, Y_LIM],
                            rng.uniform(-4.0, 4.0, 2)])
        tau, speed2 = rng.uniform(-0.02, 0.02), float(s[2:] @ s[2:])
        _assert_close(model._flow_one(tau), model._phi(np.array([tau]))[0], SCALAR_RTOL, "phi")
        _assert_close(model._q_one(tau, speed2),
                      model._q_discrete(np.array([tau]), np.array([speed2]))[0], SCALAR_RTOL, "Qd")
        for rim in range(4):
            want = model._wall_jump(s[None], model._normals[rim][None])
            for got, ref in zip(model._rim_jump_one(s, rim), want, strict=True):
                _assert_close(got, ref[0], SCALAR_RTOL, f"rim {rim}")
        # the same contact state: the central differences agree too
        mal = np.concatenate([s[:2] - R_CONTACT * _unit(rng.uniform(-math.pi, math.pi)),
                              rng.uniform(-3.0, 3.0, 2)])
        want = model._mallet_jump(s[None], mal[None])
        for got, ref in zip(model._mallet_jump_one(s, mal), want, strict=True):
            _assert_close(got, ref[0], SCALAR_RTOL, "mallet")
