"""Stochastic optimal shooting: the cost on analytic cases, bank shots, the energy model, the sampler."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from airli_ros.core.energy_model import (
    EnergyModel,
    EnergyModelConfig,
    SamplerConfig,
    sample_argmin,
    train_energy_arrays,
)
from airli_ros.core.errors import ConfigError
from airli_ros.core.geometry import load_robot, load_table
from airli_ros.core.params import PARAMS_DIR
from airli_ros.core.puck_dynamics import (
    PhysicsParams,
    PhysicsPuckModel,
    load_contact_settings,
    load_physics_params,
)
from airli_ros.core.shooting import (
    DEFAULT_WEIGHTS,
    AnalyticSpeedBound,
    MalletBox,
    ShootingPlanner,
    SpeedBoundParams,
    generate_dataset,
    goal_line_crossing,
    load_shooting_params,
    make_puck_model,
    make_speed_bound,
    mallet_contact_batch,
    shot_cost,
    solve_shot,
    train_energy_model,
)

TABLE = load_table()
ROBOT = load_robot()
BOX = MalletBox.from_facts(TABLE, ROBOT)
PARAMS = load_shooting_params()
# a perfect executor: the geometry tests are about the cost, not about our stack's aim
PERFECT = replace(PARAMS.cost, exec_angle_sigma=0.0, exec_angle_sigma_x=(), exec_angle_sigma_by_x=(),
                  exec_speed_scale=1.0, exec_speed_sigma=0.0)
X_END = TABLE.base_offset_x + TABLE.x_rim - TABLE.puck_radius  # end-rim contact line, base frame
NOISELESS = PhysicsParams(
    free_pos_noise=0.0, free_vel_noise=0.0, free_vel_noise_speed=0.0, wall_pos_noise=0.0,
    wall_vel_noise=0.0, wall_normal_noise_speed=0.0, wall_tangential_noise_speed=0.0,
    mallet_pos_noise=0.0, mallet_vel_noise=0.0, mallet_normal_noise_speed=0.0,
    mallet_tangential_noise_speed=0.0)


@pytest.fixture(scope="module")
def quiet_model() -> PhysicsPuckModel:
    return PhysicsPuckModel(TABLE, NOISELESS, load_contact_settings())


@pytest.fixture(scope="module")
def noisy_model():  # type: ignore[no-untyped-def]
    return make_puck_model(PARAMS, TABLE, offline=True)


def _speed(v: float) -> AnalyticSpeedBound:
    return AnalyticSpeedBound(SpeedBoundParams(max_speed=v))


def test_analytic_speed_bound_shape() -> None:
    sb = AnalyticSpeedBound(PARAMS.speed_bound)
    c = PARAMS.speed_bound
    assert sb.max_speed(np.array([0.8, 0.0]), 0.0) == pytest.approx(c.max_speed)
    assert sb.max_speed(np.array([0.5, 0.0]), 0.0) == 0.0                        # below the EE bound
    far = np.array([0.5 * (c.reach_soft + c.reach_max), 0.0])
    assert sb.max_speed(far, 0.0) == pytest.approx(0.5 * c.max_speed)            # outward, half-way
    assert sb.max_speed(far, math.pi / 2) == pytest.approx(c.max_speed)          # tangential keeps it
    out = sb.max_speed(np.array([[0.8, 0.0], [far[0], 0.0]]), np.array([0.0, 0.0]))
    np.testing.assert_allclose(out, [c.max_speed, 0.5 * c.max_speed])


def test_straight_slow_noiseless_shot_is_certain_and_matches_the_slide(quiet_model) -> None:  # type: ignore[no-untyped-def]
    """Puck at rest on the centre line, mallet 1 m/s: a* = 0, P = 1, vx from the exponential slide."""
    v_m = 1.0
    cost = replace(PERFECT, angle_min=-0.3, angle_max=0.3, grid_size=13, refine_size=9, mc_samples=4)
    s = np.array([1.0, 0.0, 0.0, 0.0])
    sol = solve_shot(s, quiet_model, _speed(v_m), cost, table=TABLE, box=BOX)
    e_m = load_physics_params().mallet_restitution
    c = load_physics_params().free_damping
    vx_end = (1.0 + e_m) * v_m - c * (X_END - s[0])  # dv/dx = -c for dv/dt = -c v
    assert abs(math.degrees(sol.a_star)) < 0.3
    assert sol.p_goal == pytest.approx(1.0, abs=1e-6)
    assert sol.vx_goal == pytest.approx(vx_end, abs=0.005)
    assert sol.cost == pytest.approx(-(cost.w_p + cost.w_v * vx_end), abs=0.002)
    # the curve is symmetric and falls off away from the centre line
    curve = sol.curve
    np.testing.assert_allclose(curve.cost, curve.cost[::-1], atol=1e-9)
    assert curve.p_goal[0] < 0.5 and curve.p_goal[-1] < 0.5


def test_vectorised_cost_equals_one_angle_at_a_time(quiet_model) -> None:  # type: ignore[no-untyped-def]
    cost = replace(PARAMS.cost, mc_samples=4)
    s = np.array([1.1, 0.1, 0.2, -0.1])
    angles = np.array([-0.4, -0.05, 0.0, 0.3])
    sb = _speed(1.5)
    many = shot_cost(s, angles, quiet_model, sb, cost, np.random.default_rng(0), table=TABLE, box=BOX)
    for i, a in enumerate(angles):
        one = shot_cost(s, np.array([a]), quiet_model, sb, cost, np.random.default_rng(0), table=TABLE, box=BOX)
        assert one.cost[0] == pytest.approx(many.cost[i], abs=1e-12)


def test_noisy_centre_shot_aims_at_the_goal(noisy_model) -> None:  # type: ignore[no-untyped-def]
    sol = solve_shot(np.array([1.0, 0.0, 0.0, 0.0]), noisy_model, AnalyticSpeedBound(PARAMS.speed_bound),
                     PERFECT, table=TABLE, box=BOX)
    assert abs(math.degrees(sol.a_star)) < 3.0
    assert 0.5 < sol.p_goal <= 1.0
    assert sol.cost < -(PARAMS.cost.w_p * 0.5)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_bank_shot_when_the_mallet_cannot_take_the_direct_line(noisy_model, quiet_model, side: float) -> None:  # type: ignore[no-untyped-def]
    """Puck 2.7 cm from the side rim: every angle aiming at the mouth would put the mallet
    beyond the EE |y| bound, so only the bank off that rim can score."""
    s = np.array([1.0, side * 0.46, 0.0, 0.0])
    sb = AnalyticSpeedBound(PARAMS.speed_bound)
    sol = solve_shot(s, noisy_model, sb, PERFECT, table=TABLE, box=BOX)
    curve = sol.curve
    toward_centre = curve.feasible & (side * curve.angles < 0.0)
    assert toward_centre.any() and curve.p_goal[toward_centre].max() < 0.2
    assert side * sol.a_star > math.radians(10.0)
    assert sol.p_goal > 0.5
    # the chosen shot reaches the goal through a side-rim bounce (noise-free mean path)
    pos = s[:2] - (TABLE.puck_radius + TABLE.mallet_radius) * np.array([math.cos(sol.a_star), math.sin(sol.a_star)])
    vel = sb.max_speed(pos, sol.a_star) * np.array([math.cos(sol.a_star), math.sin(sol.a_star)])
    mean, _, touches = mallet_contact_batch(quiet_model, s[None], np.concatenate([pos, vel])[None])
    assert touches[0]
    traj, modes = quiet_model.simulate(mean, steps=60, dt=0.02, rng=None)
    k_goal = int(np.argmax(traj[0, :, 0] >= X_END))
    assert k_goal > 0 and abs(traj[0, k_goal, 1]) < TABLE.goal_half_width
    assert np.any(modes[0, 1:k_goal + 1] == 1)  # a wall contact before the end


def test_execution_noise_trades_a_bank_for_a_direct_shot(noisy_model) -> None:  # type: ignore[no-untyped-def]
    """For a perfect executor the best shot from (0.9, -0.3) is a bank off the side rim;
    for a sloppy one (aim std 0.06 rad, mallet speed 0.86 +- 0.12 of the plan: what the
    stack did in the sim before its run-up was fixed) the direct shot scores more often,
    at a lower P(goal) than the perfect bank promised."""
    s = np.array([0.9, -0.3, 0.2, 0.0])
    sb = make_speed_bound(PARAMS)  # the max-speed map: the direct line is slow from here
    sloppy = replace(PARAMS.cost, exec_angle_sigma=0.06, exec_angle_sigma_x=(),
                     exec_angle_sigma_by_x=(), exec_speed_scale=0.86, exec_speed_sigma=0.12)
    perfect = solve_shot(s, noisy_model, sb, PERFECT, table=TABLE, box=BOX)
    real = solve_shot(s, noisy_model, sb, sloppy, table=TABLE, box=BOX)
    assert abs(math.degrees(perfect.a_star)) > 25.0
    assert abs(math.degrees(real.a_star)) < 20.0
    assert real.p_goal < perfect.p_goal - 0.1


def test_execution_aim_noise_by_puck_x(noisy_model) -> None:  # type: ignore[no-untyped-def]
    """A knot table of the aim noise: interpolated, held beyond the ends, checked at load;
    a flat table is the constant noise, and more noise where the puck is costs P(goal)."""
    base = replace(PARAMS.cost, exec_angle_sigma=0.03, exec_angle_sigma_x=(),
                   exec_angle_sigma_by_x=(), mc_samples=16)
    table = replace(base, exec_angle_sigma_x=(0.8, 1.2), exec_angle_sigma_by_x=(0.02, 0.06))
    assert [table.exec_angle_sigma_at(x) for x in (0.5, 0.8, 1.0, 1.2, 2.0)] == pytest.approx(
        [0.02, 0.02, 0.04, 0.06, 0.06])
    assert base.exec_angle_sigma_at(1.0) == 0.03
    for xs, sig, why in (((0.8, 1.2), (0.02,), "one value per knot"),
                         ((1.2, 0.8), (0.02, 0.06), "increase strictly")):
        with pytest.raises(ConfigError, match=why):
            replace(base, exec_angle_sigma_x=xs, exec_angle_sigma_by_x=sig).validate()
    sb = make_speed_bound(PARAMS)
    s, a = np.array([0.8, 0.0, 0.0, 0.0]), np.array([0.0, 0.1])

    def curve(params):  # type: ignore[no-untyped-def]
        return shot_cost(s, a, noisy_model, sb, params, np.random.default_rng(5), table=TABLE, box=BOX)

    flat = replace(base, exec_angle_sigma_x=(0.7, 1.3), exec_angle_sigma_by_x=(0.03, 0.03))
    np.testing.assert_array_equal(curve(flat).p_goal, curve(base).p_goal)
    wide = replace(base, exec_angle_sigma_x=(0.7, 1.3), exec_angle_sigma_by_x=(0.12, 0.12))
    assert curve(wide).p_goal[0] < curve(base).p_goal[0] - 0.1


def test_infeasible_angles_cost_the_most(noisy_model) -> None:  # type: ignore[no-untyped-def]
    s = np.array([0.72, 0.0, 0.0, 0.0])  # mallet at a = 0 would be at x = 0.64; at |a| = 90 deg fine
    c = shot_cost(s, np.array([0.0, 1.2]), noisy_model, AnalyticSpeedBound(PARAMS.speed_bound),
                  replace(PARAMS.cost, mc_samples=8), np.random.default_rng(0), table=TABLE, box=BOX)
    assert c.feasible.tolist() == [True, True]
    s = np.array([0.62, 0.0, 0.0, 0.0])  # a = 0 puts the mallet at x = 0.54 < 0.584
    c = shot_cost(s, np.array([0.0]), noisy_model, AnalyticSpeedBound(PARAMS.speed_bound),
                  replace(PARAMS.cost, mc_samples=8), np.random.default_rng(0), table=TABLE, box=BOX)
    assert not c.feasible[0]
    assert c.cost[0] == pytest.approx(PARAMS.cost.w_pen + PARAMS.cost.infeasible_cost)
    assert c.p_goal[0] == 0.0


def test_batched_crossing_agrees_with_sample_rollouts(noisy_model) -> None:  # type: ignore[no-untyped-def]
    """The batched adapter and the model's own Monte Carlo give the same P(goal)."""
    model = PhysicsPuckModel(TABLE, load_physics_params(), load_contact_settings())
    mean = np.array([1.2, 0.05, 2.0, -0.05])
    cov = np.diag([1e-8, 1e-8, 0.01, 0.01])
    n = 1500
    line = TABLE.base_offset_x + TABLE.x_rim
    ref = model.sample_rollouts(mean, cov, n, np.random.default_rng(1), horizon=2.5, dt=0.02, until_x=line)
    rng = np.random.default_rng(2)
    starts = mean + rng.standard_normal((n, 4)) @ np.sqrt(cov)
    reached, goal, _, vx = goal_line_crossing(noisy_model, starts, rng, x_end=line - TABLE.puck_radius,
                                              x_line=line, horizon=2.5, dt=0.08, chunk_steps=3,
                                              stop_speed=0.05)
    assert goal.mean() == pytest.approx(ref.crossed.mean(), abs=0.04)
    assert reached.mean() > 0.95
    assert np.nanmedian(vx[goal]) == pytest.approx(np.nanmedian(ref.v_cross[ref.crossed, 0]), abs=0.03)


# ----------------------------------------------------------------------------- energy model


def _synthetic(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    s = np.stack([rng.uniform(0.7, 1.4, n), rng.uniform(-0.4, 0.4, n),
                  rng.uniform(-0.5, 0.5, n), rng.uniform(-0.5, 0.5, n)], axis=1)
    a = -1.5 * s[:, 1] + 0.3 * s[:, 3]  # a smooth, known argmin
    p = 0.9 - 0.5 * (s[:, 0] - 0.7)     # quality targets, even in y (the mirror keeps them)
    v = 1.0 + np.abs(s[:, 1])
    return s, a, p, v


@pytest.fixture(scope="module")
def tiny_model() -> EnergyModel:
    s, a, p, v = _synthetic(400, np.random.default_rng(0))
    cfg = EnergyModelConfig(hidden=(32, 32), quality_hidden=(16,), negatives=64, epochs=25,
                            batch_size=64, lr=5e-3, mirror=True)
    model, hist = train_energy_arrays(s, a, (-1.2, 1.2), cfg, seed=0, p_star=p, vx_star=v, progress=False)
    assert hist.train_loss[-1] < hist.train_loss[0]
    return model


def test_energy_model_recovers_the_argmin_of_a_synthetic_problem(tiny_model: EnergyModel) -> None:
    s, a, p, v = _synthetic(200, np.random.default_rng(1))
    grid = np.linspace(-1.2, 1.2, 961)
    a_hat = grid[np.argmin(tiny_model.energy(s, grid), axis=1)]
    assert np.median(np.degrees(np.abs(a_hat - a))) < 2.0
    assert np.percentile(np.degrees(np.abs(a_hat - a)), 90) < 6.0
    p_hat, v_hat = tiny_model.quality(s)
    assert np.mean(np.abs(p_hat - p)) < 0.05 and np.mean(np.abs(v_hat - v)) < 0.1


def test_energy_model_round_trips_through_a_file(tiny_model: EnergyModel, tmp_path: Path) -> None:
    path = tmp_path / "e.pt"
    tiny_model.save(path)
    back = EnergyModel.load(path)
    s = _synthetic(5, np.random.default_rng(2))[0]
    grid = np.linspace(-1.0, 1.0, 11)
    np.testing.assert_allclose(back.energy(s, grid), tiny_model.energy(s, grid), atol=1e-5)
    np.testing.assert_allclose(back.quality(s)[0], tiny_model.quality(s)[0], atol=1e-6)


def test_sampler_converges_on_a_known_energy() -> None:
    def energy(a: np.ndarray) -> np.ndarray:  # global minimum at 0.3, a worse one at -0.7
        return np.minimum(((a - 0.3) / 0.05) ** 2, 4.0 + ((a + 0.7) / 0.05) ** 2)

    cfg = SamplerConfig()
    errs = [abs(sample_argmin(energy, (-1.2, 1.2), cfg, np.random.default_rng(k))[0] - 0.3) for k in range(20)]
    assert np.max(errs) < math.radians(1.0)
    assert np.median(errs) < math.radians(0.3)
    # warm start at the optimum stays there; a wrong warm start does not trap it
    a, _ = sample_argmin(energy, (-1.2, 1.2), cfg, np.random.default_rng(0), warm_start=0.3)
    assert abs(a - 0.3) < math.radians(0.2)
    a, _ = sample_argmin(energy, (-1.2, 1.2), cfg, np.random.default_rng(0), warm_start=-0.7)
    assert abs(a - 0.3) < math.radians(1.0)


def test_planner_bad_inputs_and_blocked_angles(tiny_model: EnergyModel) -> None:
    planner = ShootingPlanner(tiny_model, SamplerConfig(), TABLE, BOX, seed=0)
    for bad in (np.array([np.nan, 0.0, 0.0, 0.0]), np.array([1.0, 0.0, np.inf, 0.0]), np.zeros(3)):
        c = planner.plan(bad)
        assert not c.valid and c.reason and c.p_goal == 0.0
    # puck in our corner: no angle in the model's range keeps the mallet in the box
    c = planner.plan(np.array([0.59, 0.48, 0.0, 0.0]))
    assert not c.valid and "feasible" in c.reason
    c = planner.plan(np.array([1.0, 0.2, 0.0, 0.0]))
    assert c.valid and math.isfinite(c.angle) and 0.0 <= c.p_goal <= 1.0
    assert c.angle == pytest.approx(-1.5 * 0.2, abs=math.radians(3.0))
    r = TABLE.puck_radius + TABLE.mallet_radius
    assert BOX.contains(np.array([1.0, 0.2]) - r * np.array([math.cos(c.angle), math.sin(c.angle)]))


def test_generate_and_train_pipeline_is_seeded(tmp_path: Path) -> None:
    data = yaml.safe_load((PARAMS_DIR / "shooting.yaml").read_text())
    data["cost"].update(grid_size=9, refine_size=3, mc_samples=4, angle_min=-0.6, angle_max=0.6)
    data["energy_model"].update(hidden=[16], quality_hidden=[8], epochs=2, negatives=16, eval_grid=50)
    pfile = tmp_path / "shooting_small.yaml"
    pfile.write_text(yaml.safe_dump(data))
    a = generate_dataset(6, seed=3, workers=1, out=tmp_path / "d.npz", params_path=pfile, progress=False)
    b = generate_dataset(6, seed=3, workers=1, params_path=pfile, progress=False)
    np.testing.assert_array_equal(a["a_star"], b["a_star"])
    assert a["cost"].shape == (6, 9) and np.all((a["p_goal"] >= 0) & (a["p_goal"] <= 1))
    assert np.all(np.abs(a["a_star"]) <= 0.6 + 1e-12)
    assert np.all(a["cost_star"] <= a["cost"].min(axis=1) + 1e-12)
    out = tmp_path / "e.pt"
    model, _ = train_energy_model(tmp_path / "d.npz", seed=1, out=out, params_path=pfile,
                                     command="test", progress=False)
    side = yaml.safe_load(out.with_suffix(".yaml").read_text())
    assert side["command"] == "test" and side["seed"] == 1 and side["dataset_size"] == 6
    assert (tmp_path / "e_curve.png").stat().st_size > 1000
    again, _ = train_energy_model(tmp_path / "d.npz", seed=1, params_path=pfile, progress=False)
    grid = np.linspace(-0.6, 0.6, 7)
    np.testing.assert_allclose(again.energy(a["states"], grid), model.energy(a["states"], grid), atol=1e-6)


def test_committed_weights_load_and_aim_at_the_goal() -> None:
    side = yaml.safe_load(DEFAULT_WEIGHTS.with_suffix(".yaml").read_text())
    assert "python -m airli_ros.core.shooting train" in side["command"]
    assert DEFAULT_WEIGHTS.stat().st_size < 5 * 2**20
    planner = ShootingPlanner.from_params(PARAMS)
    c = planner.plan(np.array([1.0, 0.0, 0.0, 0.0]))
    assert c.valid and abs(math.degrees(c.angle)) < 5.0 and c.p_goal > 0.4
    left = planner.plan(np.array([1.1, 0.3, 0.0, 0.0]))
    planner.reset()
    right = planner.plan(np.array([1.1, -0.3, 0.0, 0.0]))
    assert left.valid and right.valid
    assert left.angle == pytest.approx(-right.angle, abs=math.radians(4.0))
