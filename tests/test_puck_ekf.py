"""Puck EKF on synthetic 120 Hz tracks: consistency, accuracy, gating, recovery, bad input."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.stats import chi2

from airli_ros.core.geometry import load_table
from airli_ros.core.params import from_mapping
from airli_ros.core.puck_dynamics import MalletState, Mode, PhysicsPuckModel, load_physics_params
from airli_ros.core.puck_ekf import (
    EstimatorConfig,
    PuckEKF,
    ResetReason,
    UpdateStatus,
    load_estimator_config,
)

TABLE = load_table()
CENTRE = TABLE.table_to_base(np.zeros(2))
SIGMA = 0.0005
DT_TRUE = 1e-3
MOCAP_EVERY = 1 / 120


@pytest.fixture(scope="module")
def model() -> PhysicsPuckModel:
    return PhysicsPuckModel(TABLE, load_physics_params())


@pytest.fixture(scope="module")
def config() -> EstimatorConfig:
    return load_estimator_config()


def _tracks(model: PhysicsPuckModel, rng: np.random.Generator, n: int, seconds: float,
            speed: tuple[float, float] = (0.5, 3.0)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground truth at 1 kHz from the stochastic model: (t [K], states [n, K, 4], modes)."""
    ang = rng.uniform(0, 2 * np.pi, n)
    sp = rng.uniform(*speed, n)
    starts = np.column_stack([CENTRE[0] + rng.uniform(-0.4, 0.4, n), rng.uniform(-0.3, 0.3, n),
                              sp * np.cos(ang), sp * np.sin(ang)])
    steps = round(seconds / DT_TRUE)
    x, modes = model.simulate(starts, steps=steps, dt=DT_TRUE, rng=rng)
    return np.arange(steps + 1) * DT_TRUE, x, modes


def _mocap_indices(seconds: float, offset: float = 0.003) -> np.ndarray:
    """1 kHz indices of 120 Hz samples (stamps rounded to the truth grid)."""
    return np.round(np.arange(offset, seconds, MOCAP_EVERY) / DT_TRUE).astype(int)


def _on_table(s: np.ndarray) -> bool:
    return abs(s[0] - CENTRE[0]) < TABLE.x_rim - TABLE.puck_radius


@pytest.fixture(scope="module")
def monte_carlo(model: PhysicsPuckModel, config: EstimatorConfig) -> dict[str, np.ndarray]:
    return run_monte_carlo(model, config, seed=11)


def run_monte_carlo(model: PhysicsPuckModel, config: EstimatorConfig,
                    seed: int) -> dict[str, np.ndarray]:
    """20 runs of 2 s with rim bounces; errors and NEES per run and mocap sample."""
    rng = np.random.default_rng(seed)
    runs, seconds = 20, 2.0
    t, x, modes = _tracks(model, rng, runs, seconds)
    idx = _mocap_indices(seconds)
    nees = np.full((runs, idx.size), np.nan)
    err = np.full((runs, idx.size, 4), np.nan)
    since = np.full((runs, idx.size), np.inf)  # [s] to the nearest contact (< 0: before it)
    gated = 0
    for r in range(runs):
        ekf = PuckEKF(config, model, TABLE)
        contacts = t[np.flatnonzero(modes[r] > 0)]
        for j, k in enumerate(idx):
            before, after = contacts[contacts <= t[k]], contacts[contacts > t[k]]
            a = t[k] - before[-1] if before.size else np.inf
            b = after[0] - t[k] if after.size else np.inf
            since[r, j] = a if a <= b else -b
            z = x[r, k, :2] + rng.normal(0, SIGMA, 2)
            status = ekf.update(t[k], z)
            gated += status == UpdateStatus.GATED
            b = ekf.belief_at(t[k])
            if b.valid and t[k] > 0.1 and _on_table(x[r, k]):
                e = x[r, k] - b.mean
                err[r, j] = e
                nees[r, j] = e @ np.linalg.solve(b.cov, e)
    return {"nees": nees, "err": err, "since": since, "gated": np.array(gated),
            "bounces": (modes == Mode.WALL).sum()}


def test_nees_inside_chi_square_band(monte_carlo: dict[str, np.ndarray]) -> None:
    nees = monte_carlo["nees"]
    assert monte_carlo["bounces"] >= 20
    counts = np.sum(np.isfinite(nees), axis=0)
    per_step = np.nansum(nees, axis=0) / np.maximum(counts, 1)
    ok = counts >= 10
    lo = chi2.ppf(0.025, 4 * counts[ok]) / counts[ok]
    hi = chi2.ppf(0.975, 4 * counts[ok]) / counts[ok]
    inside = (per_step[ok] >= lo) & (per_step[ok] <= hi)
    # per-time-step average over the runs in its 95 % band: expected 0.95 for Gaussian
    # errors; seeds 11-15 give 0.90-0.97 (contacts make the tails heavier)
    assert inside.mean() >= 0.85
    # the time average: samples of one run are correlated (about 10 in a row), so the
    # band of N independent samples would be too narrow; allow N / 10 of them
    n_eff = int(np.isfinite(nees).sum()) // 10
    mean = float(np.nanmean(nees))
    assert chi2.ppf(0.025, 4 * n_eff) / n_eff <= mean <= chi2.ppf(0.975, 4 * n_eff) / n_eff


def test_rmse_within_targets(monte_carlo: dict[str, np.ndarray]) -> None:
    err, since = monte_carlo["err"], monte_carlo["since"]
    pos = math.sqrt(np.nanmean(np.sum(err[..., :2] ** 2, axis=-1)))
    assert pos <= 0.001
    # the true velocity jumps at a contact: a sample within 2 ms of one is ambiguous for
    # any single-Gaussian belief (the filter reports the two-branch mixture there)
    clear = np.abs(since) > 0.002
    vel = math.sqrt(np.nanmean(np.sum(err[clear][:, 2:] ** 2, axis=-1)))
    assert vel <= 0.03
    after = (since > 0.002) & (since <= 0.1)
    vel_after = math.sqrt(np.nanmean(np.sum(err[after][:, 2:] ** 2, axis=-1)))
    assert after.sum() > 100
    assert vel_after <= 0.06  # right after a rim contact the restitution noise dominates
    assert int(monte_carlo["gated"]) <= 0.005 * err.shape[0] * err.shape[1]


def _run(ekf: PuckEKF, t: np.ndarray, x: np.ndarray, idx: np.ndarray, rng: np.random.Generator,
         outliers: np.ndarray | None = None) -> list[UpdateStatus]:
    statuses = []
    for j, k in enumerate(idx):
        z = x[k, :2] + rng.normal(0, SIGMA, 2)
        if outliers is not None and outliers[j]:
            ang = rng.uniform(0, 2 * np.pi)
            z = x[k, :2] + 0.1 * np.array([math.cos(ang), math.sin(ang)])
        statuses.append(ekf.update(t[k], z))
    return statuses


def test_ten_cm_outliers_are_gated(model: PhysicsPuckModel, config: EstimatorConfig) -> None:
    rng = np.random.default_rng(5)
    t, x, _ = _tracks(model, rng, 1, 3.0, speed=(1.0, 2.0))
    idx = _mocap_indices(3.0)
    outliers = np.zeros(idx.size, bool)
    outliers[20::9] = True  # isolated 10 cm jumps, about 13 per second
    ekf = PuckEKF(config, model, TABLE)
    statuses = _run(ekf, t, x[0], idx, rng, outliers)
    gated = np.array([s == UpdateStatus.GATED for s in statuses])
    np.testing.assert_array_equal(gated, outliers)
    assert ekf.counters.gated == outliers.sum()
    assert ekf.counters.resets == 0
    b = ekf.belief_at(t[idx[-1]])
    assert np.linalg.norm(b.mean[:2] - x[0, idx[-1], :2]) < 0.0015


def test_reinitialises_after_a_200_ms_occlusion(model: PhysicsPuckModel,
                                                config: EstimatorConfig) -> None:
    rng = np.random.default_rng(6)
    t, x, _ = _tracks(model, rng, 1, 1.5, speed=(1.0, 2.0))
    idx = _mocap_indices(1.5)
    ekf = PuckEKF(config, model, TABLE)
    for k in idx[t[idx] <= 0.5]:
        ekf.update(t[k], x[0, k, :2] + rng.normal(0, SIGMA, 2))
    assert ekf.belief_at(0.55).valid
    assert not ekf.belief_at(0.69).valid  # older than the loss timeout
    after = idx[t[idx] >= 0.7]
    t_back = float(t[after[0]])
    lag = math.inf
    for k in after:
        ekf.update(t[k], x[0, k, :2] + rng.normal(0, SIGMA, 2))
        b = ekf.belief_at(t[k])
        if (b.valid and np.linalg.norm(b.mean[:2] - x[0, k, :2]) < 0.003
                and np.linalg.norm(b.mean[2:] - x[0, k, 2:]) < 0.2):
            lag = t[k] - t_back
            break
    assert lag <= 0.05
    assert ekf.counters.resets_by_reason == {"loss": 1}


def test_reinitialises_after_a_teleport(model: PhysicsPuckModel, config: EstimatorConfig) -> None:
    rng = np.random.default_rng(8)
    t, x, _ = _tracks(model, rng, 2, 1.2, speed=(0.5, 1.5))
    idx = _mocap_indices(1.2)
    track = x[0].copy()
    jump = t >= 0.6
    track[jump] = x[1, jump]  # picked up and put down elsewhere, moving
    assert np.linalg.norm(x[0, 600, :2] - x[1, 600, :2]) > 0.1
    ekf = PuckEKF(config, model, TABLE)
    t_first = float(t[idx[t[idx] >= 0.6][0]])
    statuses = _run(ekf, t, track, idx, rng)
    assert UpdateStatus.GATED in statuses
    assert ekf.counters.resets_by_reason == {"teleport": 1}
    ekf2 = PuckEKF(config, model, TABLE)
    for k in idx[t[idx] < 0.6]:
        ekf2.update(t[k], track[k, :2] + rng.normal(0, SIGMA, 2))
    lag = math.inf
    for k in idx[t[idx] >= 0.6]:
        ekf2.update(t[k], track[k, :2] + rng.normal(0, SIGMA, 2))
        b = ekf2.belief_at(t[k])
        if (b.valid and np.linalg.norm(b.mean[:2] - track[k, :2]) < 0.003
                and np.linalg.norm(b.mean[2:] - track[k, 2:]) < 0.2):
            lag = t[k] - t_first
            break
    assert lag <= 0.05


def _tracking_filter(model: PhysicsPuckModel, config: EstimatorConfig) -> PuckEKF:
    ekf = PuckEKF(config, model, TABLE)
    for k in range(4):
        ekf.update(k / 120, np.array([1.5 + 0.01 * k, 0.0]))
    assert ekf.valid
    return ekf


@pytest.mark.parametrize(
    "t,z,t_now,status",
    [
        (0.05, [math.nan, 0.0], None, UpdateStatus.REJECTED_NONFINITE),
        (0.05, [1.5, math.inf], None, UpdateStatus.REJECTED_NONFINITE),
        (math.nan, [1.5, 0.0], None, UpdateStatus.REJECTED_NONFINITE),
        (3 / 120, [1.53, 0.0], None, UpdateStatus.REJECTED_DUPLICATE),
        (0.01, [1.5, 0.0], None, UpdateStatus.REJECTED_OUT_OF_ORDER),
        (0.5, [1.54, 0.0], 0.03, UpdateStatus.REJECTED_FUTURE),
        (0.04, [4.0, 0.0], None, UpdateStatus.REJECTED_OUT_OF_TABLE),
        (0.04, "not a position", None, UpdateStatus.REJECTED_NONFINITE),
    ],
)
def test_bad_input_is_rejected_and_counted(
    model: PhysicsPuckModel, config: EstimatorConfig, t: float, z: object,
    t_now: float | None, status: UpdateStatus
) -> None:
    ekf = _tracking_filter(model, config)
    before = ekf.belief_at(ekf.t_state)
    got = ekf.update(t, z, t_now=t_now)  # type: ignore[arg-type]
    assert got == status and got.rejected
    assert ekf.counters.rejected == {status.value: 1}
    after = ekf.belief_at(ekf.t_state)
    np.testing.assert_array_equal(before.mean, after.mean)
    assert ekf.valid and ekf.counters.updates == 1
    # the filter carries on
    assert ekf.update(4 / 120, np.array([1.54, 0.0]), t_now=4 / 120) == UpdateStatus.ACCEPTED


def test_time_going_back_resets_after_a_run(model: PhysicsPuckModel,
                                            config: EstimatorConfig) -> None:
    ekf = _tracking_filter(model, config)
    statuses = [ekf.update(0.001 * k, np.array([1.5, 0.0])) for k in range(1, 8)]
    n = config.time_reset_samples
    assert statuses[: n - 1] == [UpdateStatus.REJECTED_OUT_OF_ORDER] * (n - 1)
    assert ekf.counters.resets_by_reason == {"time_reset": 1}
    assert statuses[-1] == UpdateStatus.INITIALISED


def test_an_external_reset_starts_a_new_clock(model: PhysicsPuckModel,
                                             config: EstimatorConfig) -> None:
    ekf = _tracking_filter(model, config)
    ekf.reset()  # a new episode whose clock starts again from 0
    s = [ekf.update(k / 120, np.array([1.5 + 0.01 * k, 0.1])) for k in range(3)]
    assert s == [UpdateStatus.INITIALISING, UpdateStatus.INITIALISING, UpdateStatus.INITIALISED]
    assert ekf.counters.resets_by_reason == {ResetReason.EXTERNAL.value: 1}
    assert ekf.t_state == pytest.approx(2 / 120)


def test_invalid_until_velocity_initialised(model: PhysicsPuckModel,
                                            config: EstimatorConfig) -> None:
    ekf = PuckEKF(config, model, TABLE)
    b = ekf.belief_at(0.0)
    assert not b.valid and np.all(np.isfinite(b.mean)) and np.all(np.isfinite(b.cov))
    s = [ekf.update(k / 120, np.array([1.5 + 0.02 * k, 0.1])) for k in range(3)]
    assert s == [UpdateStatus.INITIALISING, UpdateStatus.INITIALISING, UpdateStatus.INITIALISED]
    b = ekf.belief_at(2 / 120)
    assert b.valid
    np.testing.assert_allclose(b.mean[2:], [0.02 * 120 * math.exp(0), 0.0], atol=0.02)
    ekf.reset()
    assert not ekf.valid and ekf.counters.resets_by_reason == {ResetReason.EXTERNAL.value: 1}


def test_covariance_stays_pd_over_a_long_run(model: PhysicsPuckModel,
                                             config: EstimatorConfig) -> None:
    rng = np.random.default_rng(9)
    # truth stepped at the mocap rate (contacts are split exactly at any step length)
    steps = 120 * 30
    start = np.array([CENTRE[0] + 0.3, 0.1, 2.5, 2.0])
    x, modes = model.simulate(start, steps=steps, dt=1 / 120, rng=rng)
    assert (modes == Mode.WALL).sum() >= 4  # then it slows to rest: both regimes
    t = np.arange(steps + 1) / 120
    ekf = PuckEKF(config, model, TABLE)
    worst = math.inf
    for k in range(steps + 1):
        if not _on_table(x[0, k]):
            break
        ekf.update(t[k], x[0, k, :2] + rng.normal(0, SIGMA, 2))
        cov = ekf.belief_at(t[k]).cov
        assert np.array_equal(cov, cov.T)
        worst = min(worst, float(np.linalg.eigvalsh(cov).min()))
    assert worst > 0.0
    far = ekf.belief_at(ekf.t_state + 20.0)
    assert np.linalg.eigvalsh(far.cov).min() > 0.0 and not far.valid


def test_known_mallet_hit_is_tracked_without_reset(model: PhysicsPuckModel,
                                                   config: EstimatorConfig) -> None:
    rng = np.random.default_rng(10)
    r = TABLE.puck_radius + TABLE.mallet_radius
    mallet0 = np.array([1.1 - r - 0.1, 0.01, 2.0, 0.0])  # hits the resting puck after ~50 ms
    x, modes = model.simulate(np.array([1.1, 0.0, 0.0, 0.0]), steps=600, dt=DT_TRUE, rng=rng,
                              mallets=mallet0[None])
    assert (modes == Mode.MALLET).sum() == 1
    t = np.arange(601) * DT_TRUE
    ekf = PuckEKF(config, model, TABLE)
    statuses = []
    for k in _mocap_indices(0.6):
        m = MalletState(mallet0[:2] + mallet0[2:] * t[k], mallet0[2:])
        statuses.append(ekf.update(t[k], x[0, k, :2] + rng.normal(0, SIGMA, 2), mallet=m))
    assert ekf.counters.resets == 0 and ekf.counters.gated == 0
    b = ekf.belief_at(t[_mocap_indices(0.6)[-1]])
    np.testing.assert_allclose(b.mean[2:], x[0, _mocap_indices(0.6)[-1], 2:], atol=0.05)


def test_config_values_and_validation() -> None:
    cfg = load_estimator_config()
    assert cfg.mocap_sigma == 0.0005 and cfg.loss_timeout == 0.1
    assert cfg.gate_threshold == pytest.approx(13.8155, abs=1e-3)
    with pytest.raises(Exception, match="gate_probability"):
        from_mapping(EstimatorConfig, {"gate_probability": 1.5}, where="estimator.yaml")


def _bounce_track(model: PhysicsPuckModel, tangential_error: float) -> tuple[np.ndarray, np.ndarray]:
    """1 kHz truth of a puck hitting the side rim at 0.25 s, whose tangential velocity
    after the bounce is ``tangential_error`` [m/s] off what the model predicts (spin)."""
    y_wall = TABLE.y_rim - TABLE.puck_radius
    s = np.array([CENTRE[0] - 0.3, y_wall - 0.25 * 1.0, 0.8, 1.0])
    zero = np.zeros((4, 4))
    states, bounced = [s], False
    for _ in range(600):
        res = model.step(s, zero, DT_TRUE)
        s = res.mean.copy()
        if res.mode == Mode.WALL and not bounced:
            s[2] += tangential_error  # the side rim's tangent is x
            bounced = True
        states.append(s)
    assert bounced
    return np.arange(601) * DT_TRUE, np.array(states)


def _velocity_errors_after_bounce(model: PhysicsPuckModel, config: EstimatorConfig,
                                  x: np.ndarray, t: np.ndarray, indices: np.ndarray | None = None,
                                  rng: np.random.Generator | None = None
                                  ) -> tuple[PuckEKF, np.ndarray]:
    """One filter over the track's mocap samples (default: 120 Hz over 0.6 s, seed 21):
    rows (time, velocity error, belief valid)."""
    rng = np.random.default_rng(21) if rng is None else rng
    ekf = PuckEKF(config, model, TABLE)
    errs = []
    for k in _mocap_indices(0.6) if indices is None else indices:
        ekf.update(t[k], x[k, :2] + rng.normal(0, SIGMA, 2))
        b = ekf.belief_at(t[k])
        errs.append((t[k], float(np.linalg.norm(b.mean[2:] - x[k, 2:])), float(b.valid)))
    return ekf, np.array(errs)


def test_a_bounce_the_model_gets_wrong_inflates_instead_of_gating(
        model: PhysicsPuckModel, config: EstimatorConfig) -> None:
    """A rim bounce 0.5 m/s off the model (what spin does) is absorbed by the next
    sample, with no gated sample and no reset; without the post-contact inflation the
    samples are gated until the teleport logic re-initialises (3 samples, 25 ms)."""
    t, x = _bounce_track(model, 0.5)
    ekf, errs = _velocity_errors_after_bounce(model, config, x, t)
    assert ekf.counters.inflated >= 1
    assert ekf.counters.gated == 0 and ekf.counters.resets == 0
    late = errs[(errs[:, 0] > 0.29) & (errs[:, 0] < 0.6)]
    assert late[:, 1].max() < 0.05
    plain = dataclasses.replace(config, contact_window=0.0)
    ekf0, errs0 = _velocity_errors_after_bounce(model, plain, x, t)
    assert ekf0.counters.inflated == 0
    assert ekf0.counters.gated >= 2 and ekf0.counters.resets == 1
    after = (errs[:, 0] > 0.25) & (errs[:, 0] <= 0.35)
    rmse = math.sqrt(float(np.mean(errs[after, 1] ** 2)))
    rmse0 = math.sqrt(float(np.mean(errs0[after, 1] ** 2)))
    assert rmse < 0.7 * rmse0


def test_an_outlier_right_after_a_bounce_is_still_gated(
        model: PhysicsPuckModel, config: EstimatorConfig) -> None:
    t, x = _bounce_track(model, 0.0)
    k_bounce = int(np.flatnonzero(np.diff(np.sign(x[:, 3])) != 0)[0])
    rng = np.random.default_rng(22)
    ekf = PuckEKF(config, model, TABLE)
    statuses = {}
    for k in _mocap_indices(0.6):
        z = x[k, :2] + rng.normal(0, SIGMA, 2)
        if k_bounce + 5 < k <= k_bounce + 30 and "outlier" not in statuses:
            statuses["outlier"] = ekf.update(t[k], z + np.array([0.0, -0.1]))
            continue
        ekf.update(t[k], z)
    assert statuses["outlier"] == UpdateStatus.GATED
    assert ekf.counters.inflated == 0 and ekf.counters.resets == 0


def test_time_going_back_forgets_the_last_contact(model: PhysicsPuckModel,
                                                  config: EstimatorConfig) -> None:
    """A looping bag: after the time reset, the contact of the first pass (now in the
    future) must not make ordinary samples inflate the covariance."""
    t, x = _bounce_track(model, 0.0)
    rng = np.random.default_rng(23)
    ekf = PuckEKF(config, model, TABLE)
    idx = _mocap_indices(0.6)
    for _ in range(2):
        for k in idx:
            ekf.update(t[k], x[k, :2] + rng.normal(0, SIGMA, 2))
    assert ekf.counters.resets_by_reason.get(ResetReason.TIME_RESET.value) == 1
    assert ekf.counters.inflated == 0 and ekf.counters.gated == 0


def _valid_errors_across_a_bounce(model: PhysicsPuckModel, config: EstimatorConfig
                                  ) -> tuple[np.ndarray, int]:
    """Velocity errors [m/s] of every valid belief in the 0.1 s after filters started 2-12
    ms before a side-rim bounce (their first fit may straddle it), 240 seeded starts; and
    the ``bad_init`` restarts."""
    t, x = _bounce_track(model, 0.0)
    k_bounce = int(np.flatnonzero(np.diff(np.sign(x[:, 3])) != 0)[0])
    errs, restarts = [], 0
    for seed in range(40):
        rng = np.random.default_rng(100 + seed)
        for lead in (12, 10, 8, 6, 4, 2):
            ks = k_bounce - lead + np.round(np.arange(0.0, 0.1, MOCAP_EVERY) / DT_TRUE).astype(int)
            ekf, rows = _velocity_errors_after_bounce(model, config, x, t, ks, rng)
            errs.append(rows[rows[:, 2] > 0.5, 1])
            restarts += ekf.counters.resets_by_reason.get(ResetReason.BAD_INIT.value, 0)
    return np.concatenate(errs), restarts


def test_an_initialisation_across_a_bounce_is_restarted(model: PhysicsPuckModel,
                                                        config: EstimatorConfig) -> None:
    """A first fit through samples on both sides of a rim bounce gives a velocity up to
    1 m/s off, valid until the gated samples re-initialise the filter. The committed
    consistency tolerance rejects most such fits and the probation restarts the rest at
    their first gated sample: valid beliefs more than 0.2 m/s off fall from about a fifth
    (0.002 m, no probation) to under 5 %."""
    assert config.init_probation >= 1 and config.init_consistency <= 0.001
    errs, restarts = _valid_errors_across_a_bounce(model, config)
    old, _ = _valid_errors_across_a_bounce(
        model, dataclasses.replace(config, init_consistency=0.002, init_probation=0))
    assert np.mean(errs > 0.2) < 0.05 and np.mean(old > 0.2) > 0.15
    assert math.sqrt(np.mean(errs**2)) < 0.5 * math.sqrt(np.mean(old**2))
    assert restarts >= 10


def test_noise_alone_initialises_at_the_third_sample(model: PhysicsPuckModel,
                                                     config: EstimatorConfig) -> None:
    """The tighter consistency tolerance costs free slides nothing: 200 seeded starts at
    0.2-3 m/s away from the rims all initialise at their third sample."""
    rng = np.random.default_rng(31)
    late = 0
    for _ in range(200):
        speed, ang = rng.uniform(0.2, 3.0), rng.uniform(0, 2 * np.pi)
        s = np.array([CENTRE[0] + rng.uniform(-0.2, 0.2), rng.uniform(-0.1, 0.1),
                      speed * math.cos(ang), speed * math.sin(ang)])
        ekf = PuckEKF(config, model, TABLE)
        for j in range(3):
            a, b = model.free_transition(j * MOCAP_EVERY)
            status = ekf.update(j * MOCAP_EVERY, (a @ s + b)[:2] + rng.normal(0, SIGMA, 2))
        late += status != UpdateStatus.INITIALISED
    assert late == 0


def test_an_outlier_right_after_an_initialisation_restarts_it_safely(
        model: PhysicsPuckModel, config: EstimatorConfig) -> None:
    """A 10 cm outlier as the first sample after an initialisation is taken for a fit that
    straddled a contact: the initialisation restarts (reset reason bad_init, belief
    invalid but finite), the outlier drops out of the new fit, and three good samples
    later the estimate is valid and right again."""
    rng = np.random.default_rng(41)
    v = np.array([1.2, -0.5])
    p0 = np.array([CENTRE[0], 0.0])
    ekf = PuckEKF(config, model, TABLE)

    def truth(k: int) -> np.ndarray:
        a, b = model.free_transition(k * MOCAP_EVERY)
        return a @ np.r_[p0, v] + b

    statuses = [ekf.update(k * MOCAP_EVERY, truth(k)[:2] + rng.normal(0, SIGMA, 2)) for k in range(3)]
    assert statuses[-1] == UpdateStatus.INITIALISED
    status = ekf.update(3 * MOCAP_EVERY, truth(3)[:2] + np.array([0.1, 0.0]))
    assert status == UpdateStatus.INITIALISING
    assert ekf.counters.resets_by_reason == {ResetReason.BAD_INIT.value: 1}
    b = ekf.belief_at(3 * MOCAP_EVERY)
    assert not b.valid and np.all(np.isfinite(b.mean)) and np.all(np.isfinite(b.cov))
    statuses = [ekf.update(k * MOCAP_EVERY, truth(k)[:2] + rng.normal(0, SIGMA, 2)) for k in range(4, 7)]
    assert statuses[-1] == UpdateStatus.INITIALISED
    b = ekf.belief_at(6 * MOCAP_EVERY)
    assert b.valid and np.linalg.norm(b.mean[2:] - truth(6)[2:]) < 0.1
