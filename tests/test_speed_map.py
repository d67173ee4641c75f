"""Max-speed map: the LP, the interpolation, the committed file and its provenance."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.interpolate import RegularGridInterpolator

from airli_ros.core.errors import ModelError
from airli_ros.core.geometry import load_robot
from airli_ros.core.joint_qp import JointQpConfig
from airli_ros.core.kinematics import IiwaKinematics, null_space_projector
from airli_ros.core.params import PARAMS_DIR, load_section
from airli_ros.core.speed_map import (
    SpeedMap,
    SpeedMapConfig,
    build_speed_map,
    load_speed_map,
    max_speed_lp,
    weighted_speed,
)

ROBOT = load_robot()
KIN = IiwaKinematics(ROBOT)
DQ_LIM = 0.95 * ROBOT.dq_max
MAP_CFG = load_section(SpeedMapConfig, "control", "speed_map")
# the committed map allows what the joint QP allows (0.95 dq_max minus its dq_margin)
MAP_DQ_LIM = MAP_CFG.velocity_fraction * ROBOT.dq_max - MAP_CFG.velocity_margin
POSTURE = np.asarray(load_section(JointQpConfig, "control", "joint_qp").q_posture)


@pytest.fixture(scope="module")
def smap() -> SpeedMap:
    return load_speed_map()


@pytest.mark.parametrize("target", [(0.8, 0.0), (1.06, 0.2), (1.3, -0.3), (0.65, 0.4)])
def test_nearest_posture_ik_is_optimal(target: tuple[float, float]) -> None:
    p = np.array([*target, ROBOT.ee_z_base])
    q, err = KIN.inverse_position_nearest(p, POSTURE, ROBOT.q_home_array)
    assert err < 1e-9
    # first-order optimality of min |q - posture|^2 s.t. ee(q) = p: no null-space descent left
    N = null_space_projector(KIN.ee_jacobian(q))
    assert np.linalg.norm(N @ (POSTURE - q)) < 1e-6
    # and no self-motion brings the arm closer to the posture
    rng = np.random.default_rng(1)
    for _ in range(10):
        step = N @ rng.normal(size=7) * 1e-3
        q2, err2 = KIN.inverse_position(p, q + step, tol=1e-12, posture_gain=0.0)
        assert err2 < 1e-8
        assert np.linalg.norm(q2 - POSTURE) >= np.linalg.norm(q - POSTURE) - 1e-9


@pytest.mark.parametrize("angle", [0.0, 0.7, math.pi / 2, 2.5])
def test_lp_speed_is_feasible_tight_and_symmetric(angle: float) -> None:
    q, _ = KIN.inverse_position_nearest(
        np.array([1.0, 0.1, ROBOT.ee_z_base]), POSTURE, ROBOT.q_home_array
    )
    J = KIN.ee_jacobian(q)
    d = np.array([math.cos(angle), math.sin(angle)])
    s, dq = max_speed_lp(J, d, DQ_LIM)
    assert s > 0.3
    np.testing.assert_allclose(J @ dq, [s * d[0], s * d[1], 0.0], atol=1e-9)
    assert np.all(np.abs(dq) <= DQ_LIM + 1e-9)
    # tight: a dual certificate exists, i.e. scaling the speed up needs more than the limits
    assert np.max(np.abs(dq) / DQ_LIM) == pytest.approx(1.0, abs=1e-7)
    s_neg, _ = max_speed_lp(J, -d, DQ_LIM)
    assert s_neg == pytest.approx(s, rel=1e-7)
    s_double, _ = max_speed_lp(J, d, 2.0 * DQ_LIM)
    assert s_double == pytest.approx(2.0 * s, rel=1e-7)
    # no feasible joint velocity gives 1 % more (LP feasibility at fixed speed)
    from scipy.optimize import linprog

    res = linprog(
        np.zeros(7),
        A_eq=J,
        b_eq=1.01 * s * np.array([d[0], d[1], 0.0]),
        bounds=[(-v, v) for v in DQ_LIM],
        method="highs",
    )
    assert res.status == 2  # infeasible


@pytest.mark.parametrize("angle", [0.0, 0.4, -1.2, 2.6])
def test_weighted_speed_is_feasible_and_below_the_lp(smap: SpeedMap, angle: float) -> None:
    d = np.array([math.cos(angle), math.sin(angle)])
    home = ROBOT.q_home_array
    striking = smap.configuration(KIN.ee_position(home)[:2])
    np.testing.assert_allclose(smap.dq_limit, MAP_DQ_LIM, rtol=1e-12)
    for q in (home, striking):
        J = KIN.ee_jacobian(q)
        s = weighted_speed(J, d, MAP_DQ_LIM)
        lp, _ = max_speed_lp(J, d, MAP_DQ_LIM)
        assert 0.3 < s <= lp + 1e-9
        # the joint velocities it stands for reach the first limit exactly and move along d
        w = MAP_DQ_LIM**2
        dq = s * (J * w).T @ np.linalg.solve((J * w) @ J.T, np.array([d[0], d[1], 0.0]))
        np.testing.assert_allclose(J @ dq, [s * d[0], s * d[1], 0.0], atol=1e-9)
        assert np.max(np.abs(dq) / MAP_DQ_LIM) == pytest.approx(1.0, abs=1e-9)
    # the challenge's start pose is slower straight ahead than the map's striking posture
    if abs(angle) < 1.0:
        ratio = weighted_speed(KIN.ee_jacobian(home), d, MAP_DQ_LIM) / weighted_speed(
            KIN.ee_jacobian(striking), d, MAP_DQ_LIM)
        assert ratio < 0.8
    assert weighted_speed(np.zeros((3, 7)), d, MAP_DQ_LIM) == 0.0


def _synthetic_map(speed_fn) -> SpeedMap:
    x = np.linspace(0.6, 1.4, 9)
    y = np.linspace(-0.4, 0.4, 7)
    na = 12
    a = np.arange(na) * 2 * math.pi / na
    X, Y, A = np.meshgrid(x, y, a, indexing="ij")
    return SpeedMap(x, y, speed_fn(X, Y, A), np.zeros((9, 7, 7)), np.ones((9, 7), bool))


def test_interpolation_is_trilinear_periodic_and_clamped() -> None:
    rng = np.random.default_rng(0)
    m = _synthetic_map(lambda X, Y, A: 1.0 + 2.0 * X - 0.5 * Y + 0.1 * X * Y + 0.3 * np.cos(A))
    # bilinear exact for a + bx + cy + dxy at fixed grid angle
    px, py = rng.uniform(0.6, 1.4, 200), rng.uniform(-0.4, 0.4, 200)
    k = rng.integers(0, 12, 200)
    got = m.max_speed(np.column_stack([px, py]), k * 2 * math.pi / 12)
    want = 1.0 + 2.0 * px - 0.5 * py + 0.1 * px * py + 0.3 * np.cos(k * 2 * math.pi / 12)
    np.testing.assert_allclose(got, want, atol=1e-12)
    # against scipy's trilinear interpolation with the angle axis closed periodically
    ang = np.r_[m.angles, 2 * math.pi]
    ref = RegularGridInterpolator(
        (m.x, m.y, ang), np.concatenate([m.speed, m.speed[:, :, :1]], axis=2)
    )
    a = rng.uniform(-3 * math.pi, 3 * math.pi, 200)
    got = m.max_speed(np.column_stack([px, py]), a)
    np.testing.assert_allclose(
        got, ref(np.column_stack([px, py, np.mod(a, 2 * math.pi)])), atol=1e-12
    )
    np.testing.assert_allclose(
        m.max_speed(np.column_stack([px, py]), a + 2 * math.pi), got, atol=1e-12
    )
    # outside the grid: the nearest edge; scalars give floats; shapes broadcast
    assert m.max_speed([5.0, -5.0], 0.0) == pytest.approx(m.max_speed([1.4, -0.4], 0.0))
    assert isinstance(m.max_speed([1.0, 0.0], 0.3), float)
    assert m.max_speed(np.zeros((4, 3, 2)) + 1.0, np.zeros(3)).shape == (4, 3)


def test_inconsistent_maps_are_rejected(tmp_path: Path) -> None:
    with pytest.raises(ModelError):
        SpeedMap(
            np.array([0.0, 1.0, 3.0]),
            np.array([0.0, 1.0]),
            np.zeros((3, 2, 4)),
            np.zeros((3, 2, 7)),
            np.ones((3, 2), bool),
        )
    with pytest.raises(ModelError, match="rebuild with"):
        SpeedMap.load(tmp_path / "missing.npz")


def test_small_build_round_trips_and_matches_the_lp(tmp_path: Path) -> None:
    cfg = SpeedMapConfig(x_min=0.7, x_max=1.2, y_abs_max=0.3, nx=3, ny=3, n_angles=8)
    m = build_speed_map(KIN, cfg, POSTURE, progress=False)
    assert m.reachable.all()
    path = tmp_path / "map.npz"
    m.save(path)
    m2 = SpeedMap.load(path)
    np.testing.assert_allclose(m2.speed, m.speed, rtol=1e-6)
    assert m2.meta["grid"]["n_angles"] == 8 and m2.meta["q_posture"] == pytest.approx(list(POSTURE))
    for ix in range(3):
        for iy in range(3):
            q = m.q[ix, iy]
            np.testing.assert_allclose(
                KIN.ee_position(q), [m.x[ix], m.y[iy], ROBOT.ee_z_base], atol=1e-6
            )
            for k in (0, 3, 5):
                a = k * 2 * math.pi / 8
                s, _ = max_speed_lp(
                    KIN.ee_jacobian(q), np.array([math.cos(a), math.sin(a)]), DQ_LIM
                )
                assert m.max_speed([m.x[ix], m.y[iy]], a) == pytest.approx(
                    s, rel=1e-6
                )  # LP tolerance


def test_committed_map_is_small_consistent_and_names_its_command(smap: SpeedMap) -> None:
    path = PARAMS_DIR / "speed_map.npz"
    assert path.stat().st_size < 2 * 1024 * 1024
    side = yaml.safe_load((PARAMS_DIR / "speed_map.yaml").read_text())
    assert "python -m airli_ros.core.speed_map" in side["command"] and "seed" in side
    assert side["q_posture"] == pytest.approx(list(POSTURE)), (
        "map built for another posture: rebuild"
    )
    cfg = load_section(SpeedMapConfig, "control", "speed_map")
    assert (smap.x.size, smap.y.size, smap.n_angles) == (cfg.nx, cfg.ny, cfg.n_angles)
    # the hit region is reachable, fast sideways and slower radially; mirror symmetry in y
    centre = np.array([1.06, 0.0])
    assert 1.0 < smap.max_speed(centre, 0.0) < 1.8
    assert smap.max_speed(centre, math.pi / 2) > 3.0
    assert smap.reachable[smap.x < 1.3].all()
    rng = np.random.default_rng(4)
    p = np.column_stack([rng.uniform(0.6, 1.3, 50), rng.uniform(-0.4, 0.4, 50)])
    a = rng.uniform(-math.pi, math.pi, 50)
    np.testing.assert_allclose(smap.max_speed(p * [1, -1], -a), smap.max_speed(p, a), rtol=1e-4)
    # grid points hold the LP value at the stored configuration
    for ix, iy in [(5, 3), (17, 15), (25, 28)]:
        q = smap.q[ix, iy].astype(float)
        s, _ = max_speed_lp(KIN.ee_jacobian(q), np.array([1.0, 0.0]), MAP_DQ_LIM)
        assert smap.max_speed([smap.x[ix], smap.y[iy]], 0.0) == pytest.approx(s, rel=1e-5)


def test_map_margin_is_the_joint_qp_margin() -> None:
    qp = load_section(JointQpConfig, "control", "joint_qp")
    assert MAP_CFG.velocity_fraction == pytest.approx(ROBOT.limit_fraction)
    assert MAP_CFG.velocity_margin == pytest.approx(qp.dq_margin), (
        "control.yaml: speed_map.velocity_margin must equal joint_qp.dq_margin (then rebuild the map)")
