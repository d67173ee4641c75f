"""The low-level controller: cubic interpolation, hold, tracking, velocity filter, mallet servos."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from sim_bridge.sim import load_sim_config, AirHockeySim, JointCommand

TASK = "prepare"   # puck at rest beside our half, iiwa_2 holds home


@pytest.fixture(scope="module")
def sim() -> AirHockeySim:
    return AirHockeySim()


def _smoothstep(u: float) -> tuple[float, float]:
    if u <= 0.0:
        return 0.0, 0.0
    if u >= 1.0:
        return 1.0, 0.0
    return u**3 * (10 - 15 * u + 6 * u * u), 30 * u * u * (1 - u) ** 2


def _joint_trajectory(sim: AirHockeySim, seed: int, fraction: float, blend: float = 1.5):
    """Smooth random joint motion blended in from home, within ``fraction`` of the limits.

    Sums of three sines about a random centre; amplitudes and frequencies are scaled
    so that |q| <= fraction q_max and |dq| <= fraction dq_max (blend included).
    """
    rng = np.random.default_rng(seed)
    q_max, dq_max = sim.robot.q_max, sim.robot.dq_max
    amp_total = 0.4 * fraction * q_max
    centre = rng.uniform(-1, 1, 7) * (fraction * q_max - amp_total)
    weights = rng.uniform(0.3, 1.0, size=(3, 7))
    amps = amp_total * weights / weights.sum(0)
    w = 2 * math.pi * rng.uniform(0.2, 0.5, size=(3, 7))
    w *= min(1.0, float(np.min(0.5 * fraction * dq_max / (amps * w).sum(0))))
    phases = rng.uniform(0, 2 * math.pi, size=(3, 7))
    home = sim.robot.q_home_array

    def raw(t: float) -> tuple[np.ndarray, np.ndarray]:
        q = centre + (amps * np.sin(w * t + phases)).sum(0)
        dq = (amps * w * np.cos(w * t + phases)).sum(0)
        b, db = _smoothstep(t / blend)
        return home + b * (q - home), b * dq + db / blend * (q - home)

    # slow time down where the blend from home would be too fast
    peak = max(float(np.max(np.abs(raw(t)[1]) / dq_max)) for t in np.arange(0.0, 10.0, 0.01))
    slow = max(1.0, peak / fraction)

    def traj(t: float) -> tuple[np.ndarray, np.ndarray]:
        q, dq = raw(t / slow)
        return q, dq / slow

    return traj


def _run_commands(sim: AirHockeySim, traj, duration: float):
    """Command iiwa_1 along ``traj`` at 50 Hz; per-step joint error and torque of iiwa_1."""
    r = sim.index.robot("iiwa_1")
    errs, taus = [], []
    for _ in range(int(round(duration / sim.agent_dt))):
        t = sim.t
        q, dq = traj(t + sim.agent_dt)
        assert sim.set_command("iiwa_1", JointCommand(q, dq, t + sim.agent_dt)).accepted
        for _ in range(sim._n_agent):
            sim.step_physics(1)
            errs.append(sim.data.qpos[r.arm_qpos:r.arm_qpos + 7] - traj(sim.t)[0])
            taus.append(sim.data.actuator_force[r.arm_ctrl:r.arm_ctrl + 7].copy())
    return np.array(errs), np.array(taus)


def test_robots_hold_home_without_drift(sim: AirHockeySim) -> None:
    sim.reset(TASK, 0)
    sim.step_physics(1000)
    obs = sim.observe()
    for name in sim.ROBOTS:
        np.testing.assert_allclose(obs.robots[name].q, sim.robot.q_home_array, atol=1e-6)
        assert np.max(np.abs(obs.robots[name].dq_true)) < 1e-5


def test_cubic_reaches_the_command_then_runs_out_to_rest_and_holds(sim: AirHockeySim) -> None:
    sim.reset(TASK, 0)
    sim.step_physics(20)
    t0 = sim.t
    q0, v0 = sim.desired("iiwa_1")
    q1 = sim.robot.q_home_array + np.array([0.005, -0.0025, 0.0075, 0.0025, -0.005, 0.0025, 0.0125])
    dq1 = np.array([0.3, -0.2, 0.1, 0.0, 0.2, -0.1, 0.4])
    assert sim.set_command("iiwa_1", JointCommand(q1, dq1, t0 + 0.02)).accepted
    qs, vs = sim.desired("iiwa_1")
    np.testing.assert_allclose(qs, q0, atol=1e-12)      # continuous in position ...
    np.testing.assert_allclose(vs, v0, atol=1e-12)      # ... and velocity
    sim.step_physics(20)
    qe, ve = sim.desired("iiwa_1")
    np.testing.assert_allclose(qe, q1, atol=1e-10)
    np.testing.assert_allclose(ve, dq1, atol=1e-8)
    # no next command (it is late): constant deceleration to rest, then a hold there
    decel = np.asarray(load_sim_config().controller.run_out_decel)
    T = float(np.max(np.abs(dq1) / decel))
    q_rest = q1 + 0.5 * T * dq1
    sim.step_physics(5)
    _, vm = sim.desired("iiwa_1")
    np.testing.assert_allclose(vm, dq1 * (1.0 - 0.005 / T), atol=1e-8)  # slowing down, not stopped
    sim.step_physics(int(np.ceil(T / 0.001)) + 5)
    qh, vh = sim.desired("iiwa_1")
    np.testing.assert_allclose(qh, q_rest, atol=1e-10)  # holds where it came to rest ...
    np.testing.assert_array_equal(vh, np.zeros(7))      # ... at zero velocity
    sim.step_physics(1000)
    np.testing.assert_allclose(sim.observe().robots["iiwa_1"].q, q_rest, atol=1e-4)


def test_smooth_trajectory_is_tracked_within_bounds(sim: AirHockeySim) -> None:
    sim.reset(TASK, 0)
    traj = _joint_trajectory(sim, seed=3, fraction=0.8)
    errs, taus = _run_commands(sim, traj, 5.0)
    rms = np.sqrt(np.mean(errs ** 2, axis=0))
    assert np.all(rms < 3e-3), rms
    assert np.max(np.abs(errs)) < 1e-2
    assert np.all(np.max(np.abs(taus), axis=0) <= sim.robot.tau_limits + 1e-9)


def test_velocity_filter_is_the_exponential_filter_of_qvel(sim: AirHockeySim) -> None:
    sim.reset(TASK, 0)
    traj = _joint_trajectory(sim, seed=5, fraction=0.5)
    r = sim.index.robot("iiwa_1")
    g = sim.config.controller.velocity_filter_gain
    y = np.zeros(7)
    for k in range(60):
        if k % 20 == 0:
            q, dq = traj(sim.t + 0.02)
            sim.set_command("iiwa_1", JointCommand(q, dq, sim.t + 0.02))
        sim.step_physics(1)
        y = g * sim.data.qvel[r.arm_dof:r.arm_dof + 7] + (1 - g) * y
        if k in (7, 33, 59):  # mid-block and at a block boundary
            np.testing.assert_allclose(sim.observe().robots["iiwa_1"].dq, y, rtol=1e-10, atol=1e-14)
    assert np.max(np.abs(y)) > 1e-3  # the robot really moved


def test_servo_angles_put_the_mallet_axis_straight_down(sim: AirHockeySim) -> None:
    """The controller's analytic universal-joint angles, on random arm poses."""
    rng = np.random.default_rng(11)
    m, d = sim.model, sim.data
    sim.reset(TASK, 0)
    checked = 0
    for _ in range(40):
        for r in sim.index.robots:
            d.qpos[r.arm_qpos:r.arm_qpos + 7] = rng.uniform(-0.8, 0.8, 7) * sim.robot.q_max
        mujoco.mj_kinematics(m, d)
        sim._ctl.mallet_servo_targets()
        for r in sim.index.robots:
            d.qpos[r.striker_qpos:r.striker_qpos + 2] = d.ctrl[r.servo_ctrl:r.servo_ctrl + 2]
            assert np.all(np.abs(d.ctrl[r.servo_ctrl:r.servo_ctrl + 2]) <= math.pi / 2)
        mujoco.mj_kinematics(m, d)
        for r in sim.index.robots:
            rod_down = d.xmat[r.wrist_body].reshape(3, 3)[2, 2] < 0.0  # link 7 z points down
            if rod_down:
                z_axis = d.xmat[m.body(f"{r.name}/mallet").id].reshape(3, 3)[:, 2]
                np.testing.assert_allclose(z_axis, [0.0, 0.0, -1.0], atol=1e-9)
                checked += 1
    assert checked >= 20
    sim.reset(TASK, 0)


def _ee_path(sim: AirHockeySim, t: float) -> tuple[np.ndarray, np.ndarray]:
    """EE path in the base frame at the table height: from home onto an ellipse (<= ~0.9 m/s)."""
    home = np.array(sim.robot.ee_home_base)
    w = 2 * math.pi / 1.6
    c = np.array([0.85, 0.0, home[2]])
    ell = c + np.array([0.2 * math.cos(w * t) , 0.3 * math.sin(w * t), 0.0])
    dell = np.array([-0.2 * w * math.sin(w * t), 0.3 * w * math.cos(w * t), 0.0])
    b, db = _smoothstep(t / 1.0)
    return home + b * (ell - home), b * dell + db * (ell - home)


def test_mallet_stays_parallel_and_at_table_height_while_moving(sim: AirHockeySim) -> None:
    sim.reset(TASK, 0)
    kin = sim.kinematics
    r = sim.index.robot("iiwa_1")
    mallet = sim.model.body("iiwa_1/mallet").id
    q = sim.robot.q_home_array.copy()
    tilts, heights, speeds = [], [], []
    for _ in range(150):  # 3 s
        t = sim.t
        p, v = _ee_path(sim, t + 0.02)
        # the solution nearest home: no drift along the arm's redundancy between ticks
        q, err = kin.inverse_position_nearest(p, sim.robot.q_home_array, q)
        assert err < 1e-5
        dq = np.linalg.pinv(kin.ee_jacobian(q)) @ v
        assert sim.set_command("iiwa_1", JointCommand(q, dq, t + 0.02)).accepted
        for _ in range(20):
            sim.step_physics(1)
            if sim._steps % 5 == 0:
                sim._refresh(full=False)
                z_axis = sim.data.xmat[mallet].reshape(3, 3)[:, 2]
                tilts.append(math.degrees(math.acos(min(1.0, -z_axis[2]))))
                heights.append(sim.data.site_xpos[r.mallet_site][2])
        speeds.append(np.linalg.norm(sim.observe().robots["iiwa_1"].mallet_vel_table[:2]))
    assert max(speeds) > 0.7           # it really moved fast
    assert max(tilts) < 2.0
    assert max(abs(h) for h in heights) < 0.005  # face on the surface (table z = 0)


def test_fast_loop_equals_the_per_step_law() -> None:
    """``advance`` (tabulated cubic, fused loop) gives the states of the written-out law.

    Two sims from the same start: one runs ``advance`` per agent period, the other
    ``mj_step1``, ``before_step``, ``mj_step2``, ``after_step`` per step. Both robots
    get the same 50 Hz commands, a gap of three periods (hold switch), and a move
    home that ends between two ticks.
    """
    fast, ref = AirHockeySim(), AirHockeySim()
    traj = [_joint_trajectory(fast, seed=s, fraction=0.6) for s in (7, 8)]
    for s in (fast, ref):
        s.reset(TASK, 0)
    dt = fast.model.opt.timestep
    k = 0
    worst_q = worst_ctrl = worst_dq = 0.0
    for tick in range(60):
        t = k * dt
        for s in (fast, ref):
            ctl = s._ctl
            if tick < 30 and not 20 <= tick < 23:
                for i in range(2):
                    q, dq = traj[i](t + 0.02)
                    ctl.set_target(i, q, dq, t + 0.02, t)
            elif tick == 30:
                ctl.move_to(0, s.robot.q_home_array, t, 0.4375)  # ends mid-period
        fast._ctl.advance(k, 20)
        for j in range(20):
            mujoco.mj_step1(ref.model, ref.data)
            ref._ctl.before_step((k + j) * dt)
            mujoco.mj_step2(ref.model, ref.data)
            ref._ctl.after_step()
        k += 20
        worst_q = max(worst_q, float(np.max(np.abs(fast.data.qpos - ref.data.qpos))))
        worst_ctrl = max(worst_ctrl, float(np.max(np.abs(fast.data.ctrl - ref.data.ctrl))))
        worst_dq = max(worst_dq, float(np.max(np.abs(fast._ctl.dq_filtered()
                                                      - ref._ctl.dq_filtered()))))
    assert worst_q < 1e-10
    assert worst_ctrl < 1e-10
    assert worst_dq < 1e-8
    assert fast._ctl.segment_end(0) == -math.inf  # the move home ended and holds
    moved = np.max(np.abs(fast.data.qpos[:3 + 7] - ref.data.qpos[:3 + 7]))
    assert moved < 1e-10


@pytest.mark.parametrize("n", [1, 7, 20, 33])
def test_advance_in_pieces_equals_one_run(n: int) -> None:
    """Splitting a run of steps into pieces of any length changes nothing (bit-identical)."""
    one, pieces = AirHockeySim(), AirHockeySim()
    traj = _joint_trajectory(one, seed=2, fraction=0.5)
    for s in (one, pieces):
        s.reset(TASK, 0)
        q, dq = traj(0.1)
        s._ctl.set_target(0, q, dq, 0.1, 0.0)  # a 100 ms segment: ends inside the run
    one._ctl.advance(0, 140)
    k = 0
    while k < 140:
        m = min(n, 140 - k)
        pieces._ctl.advance(k, m)
        k += m
    np.testing.assert_array_equal(one.data.qpos, pieces.data.qpos)
    np.testing.assert_array_equal(one._ctl.dq_filtered(), pieces._ctl.dq_filtered())

