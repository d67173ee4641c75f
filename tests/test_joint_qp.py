"""Joint QP: Jacobians, KKT conditions, limits for any input, fallbacks, closed loop."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from airli_ros.core.geometry import load_robot, load_table
from airli_ros.core.joint_qp import (
    JointQpConfig,
    JointQpController,
    JointQpStatus,
    QpSolverState,
    brake_velocity,
    build_qp,
    kkt_residuals,
    solve_qp,
)
from airli_ros.core.kinematics import IiwaKinematics, null_space_projector
from airli_ros.core.params import load_section
from airli_ros.core.speed_map import load_speed_map
from airli_ros.core.vpsto import ContactTarget, MalletMPC, MalletRef, MpcConfig

ROBOT = load_robot()
KIN = IiwaKinematics(ROBOT)
CFG = load_section(JointQpConfig, "control", "joint_qp")
Q_LIM = ROBOT.limit_fraction * ROBOT.q_max
DQ_LIM = ROBOT.limit_fraction * ROBOT.dq_max
POSTURE = np.asarray(CFG.q_posture)


def arm_at(x: float, y: float, z: float | None = None) -> np.ndarray:
    q, err = KIN.inverse_position_nearest(
        np.array([x, y, ROBOT.ee_z_base if z is None else z]), POSTURE, ROBOT.q_home_array
    )
    assert err < 1e-8
    return q


def referee_ok(q: np.ndarray) -> dict[str, bool]:
    s = KIN.forward(q)
    return {
        "ee_z": abs(s.ee_pos[2] - ROBOT.ee_z_base) <= ROBOT.ee_z_tol,
        "ee_x": s.ee_pos[0] >= ROBOT.ee_x_min_base,
        "ee_y": abs(s.ee_pos[1]) <= ROBOT.ee_y_abs_max_base,
        "links": min(s.wrist_pos[2], s.elbow_pos[2]) >= ROBOT.link_z_min_base,
        "q": bool(np.all(np.abs(q) <= Q_LIM + 1e-12)),
    }


@pytest.mark.parametrize("seed", range(4))
def test_point_jacobians_match_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    q = rng.uniform(-Q_LIM, Q_LIM)
    arm = KIN.forward_with_jacobians(q)
    h = 1e-6
    for name, J in (("ee_pos", arm.ee), ("wrist_pos", arm.wrist), ("elbow_pos", arm.elbow)):
        cols = []
        for e in np.eye(7):
            plus = getattr(KIN.forward(q + h * e), name)
            minus = getattr(KIN.forward(q - h * e), name)
            cols.append((plus - minus) / (2 * h))
        np.testing.assert_allclose(J, np.column_stack(cols), atol=1e-8)
    np.testing.assert_allclose(arm.state.ee_pos, KIN.ee_position(q), atol=1e-14)
    N = null_space_projector(arm.ee)
    np.testing.assert_allclose(arm.ee @ N, 0.0, atol=1e-12)
    np.testing.assert_allclose(N @ N, N, atol=1e-12)
    np.testing.assert_allclose(N, N.T, atol=1e-14)


def _problem(seed: int, brake: bool = False):
    rng = np.random.default_rng(seed)
    q = arm_at(rng.uniform(0.7, 1.2), rng.uniform(-0.3, 0.3))
    dq = rng.uniform(-0.5, 0.5, 7) * DQ_LIM
    ee = KIN.ee_position(q)
    ref = MalletRef(
        0.02, ee[:2] + rng.normal(0, 0.03, 2), rng.normal(0, 1.0, 2), np.zeros(2), brake
    )
    return build_qp(q, dq, ref, KIN, CFG)


@pytest.mark.parametrize("seed", range(6))
def test_qp_solution_satisfies_kkt_and_matches_an_independent_solver(seed: int) -> None:
    prob = _problem(seed, brake=seed == 5)
    assert (
        prob.H.shape == (9, 9) and prob.C.shape[1] == 9 and len(prob.row_names) == prob.C.shape[0]
    )
    np.testing.assert_allclose(prob.H, prob.H.T)
    assert np.all(np.linalg.eigvalsh(prob.H) > 0)
    sol = solve_qp(prob, QpSolverState(CFG))
    assert sol.found, sol.status
    x, z = sol.x, sol.z
    primal, dual = kkt_residuals(prob, x, sol.y, z)
    assert primal < 1e-7 and dual < 1e-6
    assert (primal, dual) == pytest.approx((sol.primal_residual, sol.dual_residual))
    # complementarity: a multiplier is non-zero only on its active bound
    Cx = prob.C @ x
    up = np.where(np.isfinite(prob.u), prob.u - Cx, 1.0)
    lo = np.where(np.isfinite(prob.l), Cx - prob.l, 1.0)
    assert np.max(np.abs(np.maximum(z, 0) * up)) < 1e-6
    assert np.max(np.abs(np.minimum(z, 0) * lo)) < 1e-6
    assert np.all(np.maximum(z, 0)[~np.isfinite(prob.u)] < 1e-12)
    assert np.all(np.minimum(z, 0)[~np.isfinite(prob.l)] > -1e-12)
    # dual feasibility in the sign convention above, and no feasible neighbour does better
    obj = lambda v: 0.5 * v @ prob.H @ v + prob.g @ v  # noqa: E731
    rng = np.random.default_rng(seed)
    better = 0
    tried = 0
    for _ in range(400):
        cand = x + 10 ** rng.uniform(-6, -2) * rng.normal(size=9)
        Cc = prob.C @ cand
        if np.all(Cc >= prob.l - 1e-12) and np.all(Cc <= prob.u + 1e-12):
            tried += 1
            better += obj(cand) < obj(x) - 1e-10
    assert tried > 20 and better == 0


finite = st.floats(-1e3, 1e3, allow_nan=False)
ref_strategy = st.tuples(
    st.one_of(st.tuples(finite, finite), st.just((math.nan, 0.0))),
    st.tuples(finite, finite),
    st.booleans(),
    st.floats(-1.0, 1.0),
)


SMAP = load_speed_map()
GRID = [
    (ix, iy) for ix in range(SMAP.x.size) for iy in range(SMAP.y.size) if SMAP.reachable[ix, iy]
]


@settings(
    max_examples=150,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
@given(
    cell=st.integers(0, len(GRID) - 1),
    self_motion=st.lists(st.floats(-0.3, 0.3), min_size=7, max_size=7),
    dq_frac=st.lists(st.floats(-1.0, 1.0), min_size=7, max_size=7),
    ref=ref_strategy,
)
def test_command_stays_in_the_limits_and_the_height_band_for_any_reference(
    cell: int, self_motion: list, dq_frac: list, ref: tuple
) -> None:
    # a start anywhere over our half: a map configuration moved along its self-motion
    q = SMAP.q[GRID[cell]].astype(float)
    q = np.clip(q + null_space_projector(KIN.ee_jacobian(q)) @ np.array(self_motion), -Q_LIM, Q_LIM)
    assume(all(referee_ok(q).values()))  # a feasible start: the arm breaks no rule already
    dq = np.array(dq_frac) * DQ_LIM
    (px, py), (vx, vy), brake, t_ref = ref
    ctl = JointQpController(CFG, KIN)
    t = 0.0
    for _ in range(3):  # from the start, then from the commanded states
        out = ctl.step(
            q,
            dq,
            MalletRef(t + t_ref, np.array([px, py]), np.array([vx, vy]), np.zeros(2), brake),
            t,
        )
        assert out.valid and out.status is not JointQpStatus.BRAKE_SOLVER_FAILED
        assert np.all(np.abs(out.q_cmd) <= Q_LIM) and np.all(np.abs(out.dq_cmd) <= DQ_LIM)
        after = referee_ok(out.q_cmd)
        assert all(after.values()), (after, KIN.forward(out.q_cmd), out.status)
        q, dq, t = out.q_cmd, out.dq_cmd, t + CFG.dt


def test_limits_hold_even_when_the_solver_fails() -> None:
    cfg = replace(CFG, max_iter=1, eps_abs=1e-14)
    ctl = JointQpController(cfg, KIN)
    q = arm_at(0.9, 0.1)
    dq = 0.9 * DQ_LIM * np.array([1, -1, 1, -1, 1, -1, 1])
    ref = MalletRef(0.02, np.array([5.0, 5.0]), np.array([50.0, -50.0]), np.zeros(2))
    out = ctl.step(q, dq, ref, 0.0)
    assert out.status is JointQpStatus.BRAKE_SOLVER_FAILED
    np.testing.assert_allclose(out.dq_cmd, brake_velocity(q, dq, ROBOT, cfg))
    assert np.all(np.abs(out.dq_cmd) < np.abs(dq))  # decelerating
    assert np.all(np.abs(out.q_cmd) <= Q_LIM) and np.all(np.abs(out.dq_cmd) <= DQ_LIM)


@pytest.mark.parametrize("case", ["stale", "nan", "brake", "none"])
def test_watchdog_and_bad_references_brake_to_rest_within_the_limits(case: str) -> None:
    ctl = JointQpController(CFG, KIN)
    q = arm_at(1.0, -0.2)
    rng = np.random.default_rng(5)
    dq = 0.6 * DQ_LIM * rng.choice([-1.0, 1.0], 7)

    def ref_at(t: float) -> MalletRef | None:
        return {
            "stale": MalletRef(t - 0.2, KIN.ee_position(q)[:2], np.zeros(2), np.zeros(2)),
            "nan": MalletRef(t + CFG.dt, np.array([np.nan, 0.0]), np.zeros(2), np.zeros(2)),
            "brake": MalletRef(t + CFG.dt, np.zeros(2), np.zeros(2), np.zeros(2), brake=True),
            "none": None,
        }[case]

    want = {
        "stale": JointQpStatus.BRAKE_STALE_REFERENCE,
        "nan": JointQpStatus.BRAKE_BAD_REFERENCE,
        "brake": JointQpStatus.BRAKE_REQUESTED,
        "none": JointQpStatus.BRAKE_STALE_REFERENCE,
    }[case]
    t = 0.0
    speeds = []
    for _ in range(30):
        out = ctl.step(q, dq, ref_at(t), t)
        assert out.status is want
        assert np.all(np.abs(out.q_cmd) <= Q_LIM) and np.all(np.abs(out.dq_cmd) <= DQ_LIM)
        assert all(referee_ok(out.q_cmd).values())
        q, dq = out.q_cmd, out.dq_cmd
        speeds.append(float(np.max(np.abs(dq))))
        t = round(t + CFG.dt, 9)
    assert speeds[-1] < 1e-3
    assert max(speeds) <= speeds[0] + 1e-9


def test_with_a_lead_each_command_is_planned_from_the_end_of_the_one_before() -> None:
    """lead = dt: a tick at t plans the step t + dt -> t + 2 dt from the previous command
    (due at t + dt), whatever the measurement lagging behind it says, and the command
    says when it starts."""
    cfg = replace(CFG, lead=CFG.dt)
    ctl = JointQpController(cfg, KIN)
    q = arm_at(0.8, 0.0)
    dq = np.zeros(7)
    t = 0.0
    prev = None
    for k in range(8):
        ref = MalletRef(t + cfg.lead + cfg.dt, np.array([0.8 + 0.02 * (k + 2), 0.0]),
                        np.array([1.0, 0.0]), np.zeros(2))
        out = ctl.step(q, dq, ref, t)
        assert out.status is JointQpStatus.OK
        assert out.t_start == pytest.approx(t + cfg.dt)
        assert out.t_target == pytest.approx(t + 2 * cfg.dt)
        if prev is not None:
            step = cfg.dt * (cfg.theta * out.dq_cmd + (1.0 - cfg.theta) * prev.dq_cmd)
            np.testing.assert_allclose(out.q_cmd, prev.q_cmd + step, rtol=0, atol=1e-12)
            q, dq = prev.q_cmd, prev.dq_cmd  # the arm reaches a command one tick after it
        prev = out
        t = round(t + cfg.dt, 9)
    assert float(np.linalg.norm((KIN.ee_jacobian(prev.q_cmd) @ prev.dq_cmd)[:2])) > 0.5


def test_bad_joint_state_holds_the_last_command() -> None:
    ctl = JointQpController(CFG, KIN)
    bad = np.full(7, np.nan)
    first = ctl.step(bad, np.zeros(7), None, 0.0)
    assert first.status is JointQpStatus.BAD_JOINT_STATE and not first.valid
    q = arm_at(0.8, 0.0)
    good = ctl.step(
        q,
        np.zeros(7),
        MalletRef(0.02, np.array([0.82, 0.0]), np.array([1.0, 0.0]), np.zeros(2)),
        0.0,
    )
    assert good.status is JointQpStatus.OK and np.linalg.norm(good.dq_cmd) > 0.1
    held = ctl.step(q[:5], np.zeros(7), None, 0.02)
    assert held.status is JointQpStatus.BAD_JOINT_STATE and held.valid
    assert np.all(np.abs(held.dq_cmd) <= np.abs(good.dq_cmd) + 1e-12)
    np.testing.assert_allclose(held.q_cmd, good.q_cmd + CFG.dt * 0.5 * (good.dq_cmd + held.dq_cmd))


def test_closed_loop_mpc_and_qp_hit_the_contact() -> None:
    """Kinematic closed loop (the arm is at each command at its time, no dynamics):
    MPC plan -> QP -> contact errors. With the QP's lead a command is reached one lead
    later than the tick after it (the arm holds until the first one is due)."""
    mpc = MalletMPC(
        load_section(MpcConfig, "control", "mpc"), load_table(), ROBOT, load_speed_map(), seed=3
    )
    rng = np.random.default_rng(11)
    for _ in range(3):
        mpc.reset()
        ctl = JointQpController(CFG, KIN)
        q = arm_at(0.65, 0.0)
        dq = np.zeros(7)
        c_pos = np.array([rng.uniform(0.85, 1.2), rng.uniform(-0.3, 0.3)])
        ang = rng.uniform(-0.6, 0.6)
        v_c = 0.9 * mpc.speed_map.max_speed(c_pos, ang) * np.array([math.cos(ang), math.sin(ang)])
        contact = ContactTarget(c_pos, v_c, float(rng.uniform(0.4, 0.9)))
        t = 0.0
        ts, ps, vs = [], [], []
        due: dict[float, tuple[np.ndarray, np.ndarray]] = {}  # commands by their time
        while t < contact.t + 0.06:
            J = KIN.ee_jacobian(q)
            p, v = KIN.ee_position(q)[:2], (J @ dq)[:2]
            ts.append(t)
            ps.append(p)
            vs.append(v)
            res = mpc.plan(p, v, contact, t)
            out = ctl.step(q, dq, res.reference, t)
            assert out.status is JointQpStatus.OK
            due[round(out.t_target, 9)] = (out.q_cmd, out.dq_cmd)
            t = round(t + CFG.dt, 9)
            q, dq = due.pop(t, (q, dq))
            assert all(referee_ok(q).values())
        ps_a, vs_a = np.array(ps), np.array(vs)
        p_at = np.array([np.interp(contact.t, ts, ps_a[:, k]) for k in range(2)])
        v_at = np.array([np.interp(contact.t, ts, vs_a[:, k]) for k in range(2)])
        assert np.linalg.norm(p_at - c_pos) < 5e-3
        assert np.linalg.norm(v_at - v_c) / np.linalg.norm(v_c) < 0.10
