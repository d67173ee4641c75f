"""Compute time of the mallet MPC and the joint QP on one thread, plus a kinematic closed loop.

Latency: random contact targets, each planned over a strike the way the loop runs it
(the mallet follows the plan, so every tick has a shifted previous best); MPC time
per tick (>= 500 candidates), QP build and proxsuite solve time per tick.

Closed loop without dynamics: the QP's command is taken as reached exactly when it
is due (the command of the tick at t is for t + lead + dt, so the arm is at it two
ticks later) while it tracks the MPC plan to a contact target; position, timing and
velocity errors at the contact time are reported.
The dynamic closed loop in the MuJoCo sim is ``bench/strike.py``.

    .venv/bin/python bench/control_latency.py [--quick]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from airli_ros.core.geometry import load_robot, load_table  # noqa: E402
from airli_ros.core.joint_qp import (  # noqa: E402
    JointQpConfig,
    JointQpController,
    JointQpStatus,
    QpSolverState,
    build_qp,
    solve_qp,
)
from airli_ros.core.kinematics import IiwaKinematics  # noqa: E402
from airli_ros.core.params import load_section  # noqa: E402
from airli_ros.core.speed_map import load_speed_map  # noqa: E402
from airli_ros.core.vpsto import ContactTarget, MalletMPC, MpcConfig, MpcStatus  # noqa: E402

KEYS = ("mpc", "mpc_cpu", "build", "solve", "solve_cpu", "step")
# [s] a strike counts as feasible when the MPC reports a feasible plan this soon
FEASIBLE_WITHIN = 0.06


def draw_contact(rng: np.random.Generator, smap, t0: float) -> ContactTarget:
    pos = np.array([rng.uniform(0.85, 1.3), rng.uniform(-0.35, 0.35)])
    ang = rng.uniform(-1.0, 1.0)
    speed = rng.uniform(0.2, 1.0) * smap.max_speed(pos, ang)
    return ContactTarget(
        pos, speed * np.array([math.cos(ang), math.sin(ang)]), t0 + float(rng.uniform(0.3, 1.0))
    )


def closed_loop(
    mpc: MalletMPC,
    kin: IiwaKinematics,
    qp_cfg: JointQpConfig,
    contact: ContactTarget,
    q0: np.ndarray,
    timings: dict[str, list[float]],
    solver: QpSolverState,
) -> dict[str, float]:
    """One strike with ideal joint tracking; errors at the contact time."""
    robot = kin.robot
    ctl = JointQpController(qp_cfg, kin)
    mpc.reset()
    q, dq = q0.copy(), np.zeros(7)
    due: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # commands by due tick
    t = 0.0
    k = 0
    ts, ps, vs = [], [], []
    violations = 0
    n_candidates = []
    feasible = False
    ahead = round((qp_cfg.lead + qp_cfg.dt) / qp_cfg.dt)  # ticks from a command to its due time
    while t < contact.t + 0.1:
        q, dq = due.pop(k, (q, dq))
        J = kin.ee_jacobian(q)
        p, v = kin.ee_position(q)[:2], (J @ dq)[:2]
        ts.append(t)
        ps.append(p)
        vs.append(v)
        a, a_cpu = time.perf_counter(), time.thread_time()
        res = mpc.plan(p, v, contact, t)
        b, b_cpu = time.perf_counter(), time.thread_time()
        if res.status is MpcStatus.OK:
            timings["mpc"].append(b - a)
            timings["mpc_cpu"].append(b_cpu - a_cpu)
            n_candidates.append(res.n_candidates)
        if t < FEASIBLE_WITHIN - 1e-9:
            feasible = feasible or res.feasible
        # the QP on its own: build, then solve on a warm solver kept across ticks
        q_s, dq_s = ctl._start_state(q, dq, t + qp_cfg.lead)
        c = time.perf_counter()
        prob = build_qp(q_s, dq_s, res.reference, kin, qp_cfg)
        timings["build"].append(time.perf_counter() - c)
        c_cpu = time.thread_time()
        solve_time = solve_qp(prob, solver).solve_time
        c_cpu = time.thread_time() - c_cpu
        if t > 0.0:  # the first tick of a strike jumps from the last strike's end state
            timings["solve"].append(solve_time)
            timings["solve_cpu"].append(c_cpu)
        qp_t0 = time.perf_counter()
        out = ctl.step(q, dq, res.reference, t)
        timings["step"].append(time.perf_counter() - qp_t0)
        due[k + ahead] = (out.q_cmd, out.dq_cmd)
        arm = kin.forward(out.q_cmd)
        violations += int(
            abs(arm.ee_pos[2] - robot.ee_z_base) > robot.ee_z_tol
            or arm.ee_pos[0] < robot.ee_x_min_base
            or abs(arm.ee_pos[1]) > robot.ee_y_abs_max_base
            or min(arm.wrist_pos[2], arm.elbow_pos[2]) < robot.link_z_min_base
            or out.status is JointQpStatus.BRAKE_SOLVER_FAILED
        )
        k += 1
        t = round(k * qp_cfg.dt, 9)
    ts_a, ps_a, vs_a = np.array(ts), np.array(ps), np.array(vs)
    p_at = np.array([np.interp(contact.t, ts_a, ps_a[:, k]) for k in range(2)])
    v_at = np.array([np.interp(contact.t, ts_a, vs_a[:, k]) for k in range(2)])
    fine = np.linspace(ts_a[0], ts_a[-1], 4000)
    path = np.column_stack([np.interp(fine, ts_a, ps_a[:, k]) for k in range(2)])
    t_closest = float(fine[np.argmin(np.linalg.norm(path - contact.pos, axis=1))])
    return {
        "pos": float(np.linalg.norm(p_at - contact.pos)),
        "time": abs(t_closest - contact.t),
        "vel": float(np.linalg.norm(v_at - contact.vel) / np.linalg.norm(contact.vel)),
        "violations": violations,
        "candidates": min(n_candidates) if n_candidates else 0,
        "feasible": feasible,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer strikes")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    n_strikes = 6 if args.quick else 60
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # torch is not used here; only keep other libraries single-threaded
        pass

    robot, table = load_robot(), load_table()
    kin = IiwaKinematics(robot)
    smap = load_speed_map()
    mpc_cfg = load_section(MpcConfig, "control", "mpc")
    qp_cfg = load_section(JointQpConfig, "control", "joint_qp")
    mpc = MalletMPC(mpc_cfg, table, robot, smap, seed=args.seed)
    rng = np.random.default_rng(args.seed)
    q0, _ = kin.inverse_position_nearest(
        np.array([*robot.ee_home_base[:2], robot.ee_z_base]),
        np.asarray(qp_cfg.q_posture),
        robot.q_home_array,
    )

    solver = QpSolverState(qp_cfg)
    # warm-up (imports, first proxsuite init, caches)
    warm: dict[str, list[float]] = {k: [] for k in KEYS}
    closed_loop(mpc, kin, qp_cfg, draw_contact(rng, smap, 0.0), q0, warm, solver)

    timings: dict[str, list[float]] = {k: [] for k in KEYS}
    errors = [
        closed_loop(mpc, kin, qp_cfg, draw_contact(rng, smap, 0.0), q0, timings, solver)
        for _ in range(n_strikes)
    ]

    def pct(x: list[float], p: float) -> float:
        return 1e3 * float(np.percentile(x, p))

    feas = [e for e in errors if e["feasible"]]
    nan = float("nan")
    pos = np.array([e["pos"] for e in feas]) if feas else np.array([nan])
    tim = np.array([e["time"] for e in feas]) if feas else np.array([nan])
    vel = np.array([e["vel"] for e in feas]) if feas else np.array([nan])
    pos_all = np.array([e["pos"] for e in errors])
    tim_all = np.array([e["time"] for e in errors])
    viol = int(sum(e["violations"] for e in errors))
    cand = min(e["candidates"] for e in errors)
    mpc99, solve99 = pct(timings["mpc"], 99), pct(timings["solve"], 99)
    p50, p95 = 1e3 * np.median(pos), 1e3 * np.percentile(pos, 95)
    tmax, v95 = 1e3 * tim.max(), 100 * np.percentile(vel, 95)
    rows = [
        ("MPC candidates per tick (min)", cand, ">= 500", cand >= 500),
        ("MPC plan p50 [ms] (wall)", pct(timings["mpc"], 50), "(info)", None),
        ("MPC plan p99 [ms] (wall)", mpc99, "<= 5", mpc99 <= 5.0),
        ("MPC plan p99 [ms] (thread CPU time)", pct(timings["mpc_cpu"], 99), "(info)", None),
        ("QP build p50 [ms]", pct(timings["build"], 50), "(info)", None),
        ("QP build p99 [ms]", pct(timings["build"], 99), "(info)", None),
        ("QP solve p50 [ms] (warm-started, wall)", pct(timings["solve"], 50), "(info)", None),
        ("QP solve p99 [ms] (warm-started, wall)", solve99, "<= 0.3", solve99 <= 0.3),
        ("QP solve p99 [ms] (thread CPU time)", pct(timings["solve_cpu"], 99), "(info)", None),
        ("QP controller step p99 [ms] (all of it)", pct(timings["step"], 99), "(info)", None),
        (f"kinematic loop: feasible strikes [of {n_strikes}]", len(feas), "(info)", None),
        ("kinematic loop, feasible: position error median [mm]", p50, "<= 5", p50 <= 5),
        ("kinematic loop, feasible: position error p95 [mm]", p95, "<= 15", p95 <= 15),
        ("kinematic loop, feasible: timing error max [ms]", tmax, "<= 20", tmax <= 20),
        ("kinematic loop, feasible: velocity error p95 [%]", v95, "<= 10", v95 <= 10),
        (
            "kinematic loop, all: position error p95 [mm]",
            1e3 * np.percentile(pos_all, 95),
            "(info)",
            None,
        ),
        ("kinematic loop, all: timing error max [ms]", 1e3 * tim_all.max(), "(info)", None),
        ("kinematic loop: constraint violations [steps]", viol, "== 0", viol == 0),
    ]
    print(
        f"control latency: {n_strikes} strikes, {len(timings['mpc'])} MPC ticks, one thread "
        "(shared 2-core machine: timings disturbed by other work)"
    )
    print(f"{'figure':52s} {'measured':>10s}  target")
    for name, value, target, _ in rows:
        print(f"{name:52s} {value:10.3f}  {target}")
    judged = [ok for *_, ok in rows if ok is not None]
    print(f"targets: {sum(bool(ok) for ok in judged)}/{len(judged)} met")
    return 0


if __name__ == "__main__":
    sys.exit(main())
