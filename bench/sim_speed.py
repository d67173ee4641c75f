"""Speed of the in-process sim (full two-robot scene, controller, referee) vs real time.

Rows:

* hold: both robots holding home, match rules (referee every 20 ms);
* commanded: both robots tracking a smooth joint trajectory sent at 50 Hz
  through ``step(commands)`` (the lockstep bridge's load); the commands are
  generated before the timed loop, so the figure is the sim's alone;
* hit + figure8: the sim drives iiwa_2 with the hit task's pattern (its IK runs
  every 20 ms; information only);
* a per-part profile per physics step (best of 5): the sim's loop, bare MuJoCo
  stepping of the same scene inside it, the referee tick and the per-tick
  command/observation work spread over its 20 steps, and the per-step reference
  form of the control law (information);
* the bridge node in realtime mode, if ``sim_bridge.bridge_node`` provides
  ``realtime_late_tick_stats(duration_s)``.

The machine is shared: figures are disturbed by other processes. The scored
real-time factor uses this process's CPU time (one core's work per simulated
second, what a free core would give); the wall-clock factor is shown beside it.

Usage: .venv/bin/python bench/sim_speed.py [--quick]
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from sim_bridge.sim import AirHockeySim, JointCommand  # noqa: E402

REALTIME_FACTOR_MIN = 20.0   # [x] physics steps per second / 1000
LATE_FRACTION_MAX = 0.01     # [-] realtime bridge ticks later than their period


def _trajectory(sim: AirHockeySim, t: float, phase: float) -> tuple[np.ndarray, np.ndarray]:
    """Small smooth motion about home (rad, rad/s)."""
    amp = 0.15
    w = 2.0 * math.pi * 0.5
    q = sim.robot.q_home_array + amp * math.sin(w * t + phase) * np.ones(7) * (1.0 - math.exp(-t))
    dq = amp * np.ones(7) * (w * math.cos(w * t + phase) * (1.0 - math.exp(-t))
                             + math.sin(w * t + phase) * math.exp(-t))
    return q, dq


def _commands(sim: AirHockeySim, steps: int) -> list[dict[str, JointCommand]]:
    """The 50 Hz commands of both robots for ``steps`` physics steps, made ahead of time.

    Generating them is the caller's work, not the sim's: the timed loop only sends them.
    """
    dt = sim.model.opt.timestep
    n_agent = int(round(sim.agent_dt / dt))
    out = []
    for tick in range(steps // n_agent):
        t = tick * n_agent * dt  # the sim's own clock (steps * timestep)
        cmds = {}
        for i, name in enumerate(sim.ROBOTS):
            q, dq = _trajectory(sim, t + sim.agent_dt, i * 0.5)
            cmds[name] = JointCommand(q=q, dq=dq, t_target=t + sim.agent_dt)
        out.append(cmds)
    return out


def _run(sim: AirHockeySim, steps: int, mode: str,
         commands: list[dict[str, JointCommand]] | None = None) -> None:
    if mode == "hold":
        sim.reset("match", 1)
        sim.step_physics(steps)
    elif mode == "commanded":
        sim.reset("match", 1)
        for cmds in commands or []:
            sim.step(cmds)
    else:
        sim.reset("hit", 1)
        sim.step_physics(steps)


def _rate(sim: AirHockeySim, steps: int, mode: str) -> tuple[float, float]:
    """Physics steps per second of (wall time, this process's CPU time)."""
    steps = steps // 20 * 20
    commands = _commands(sim, steps) if mode == "commanded" else None
    w0, c0 = time.perf_counter(), time.process_time()
    _run(sim, steps, mode, commands)
    return steps / (time.perf_counter() - w0), steps / (time.process_time() - c0)


def _best_per_step(fn, steps: int, repeats: int = 5) -> float:
    """[us] best mean time per physics step of ``fn()`` (which runs ``steps`` steps)."""
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, (time.perf_counter() - t0) / steps)
    return best * 1e6


def _profile(sim: AirHockeySim, steps: int) -> dict[str, float]:
    """[us] per physics step: the sim's loop, its parts, and the per-tick work (/ 20)."""
    sim.reset("match", 1)
    m, d, ctl = sim.model, sim.data, sim._ctl  # noqa: SLF001 - bench looks inside
    n = max(steps // 20, 1) * 20
    k0 = [0]

    def fast() -> None:  # the sim's loop: mj_step1, control, mj_step2, filter sample
        for _ in range(n // 20):
            ctl.advance(k0[0], 20)
            k0[0] += 20

    def bare() -> None:
        for _ in range(n):
            mujoco.mj_step1(m, d)
            mujoco.mj_step2(m, d)

    def reference() -> None:  # the same law written out per step (before_step/after_step)
        for _ in range(n):
            mujoco.mj_step1(m, d)
            ctl.before_step(k0[0] * 0.001)
            mujoco.mj_step2(m, d)
            ctl.after_step()
            k0[0] += 1

    def ticks() -> None:  # as after 20 steps: kinematics and check states not yet computed
        for _ in range(n // 20):
            sim._checks_step = -1  # noqa: SLF001
            sim._agent_tick()  # noqa: SLF001

    sim.step_physics(20)
    k0[0] = sim._steps  # noqa: SLF001
    loop = _best_per_step(fast, n)
    physics = _best_per_step(bare, n)
    tick = _best_per_step(ticks, n)
    cmds = _commands(sim, 2 * n)[-1]
    t_now = sim.t

    def command_and_observe() -> None:
        for _ in range(n // 20):
            for name, c in cmds.items():
                sim.validate_command(name, c)
                ctl.set_target(sim.ROBOTS.index(name), c.q, c.dq, t_now + 0.02, t_now)
            sim._fresh_level = 1  # noqa: SLF001 - as after a tick
            sim.observe()

    per_tick = _best_per_step(command_and_observe, n)
    ref = _best_per_step(reference, n)
    return {"sim loop, one step (ctl.advance)": loop,
            "  bare mj_step1 + mj_step2": physics,
            "  control + filter (loop - bare)": loop - physics,
            "referee tick / 20": tick,
            "2 commands + observe / 20": per_tick,
            "reference: per-step law + physics": ref}


def _row(name: str, value: float, target: str, ok: bool | None) -> bool | None:
    mark = "" if ok is None else ("ok" if ok else "MISS")
    print(f"  {name:<52s} {value:12.4g}   {target:>14s}  {mark}")
    return ok


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short runs")
    args = parser.parse_args(argv)
    steps = 2000 if args.quick else 20000
    sim = AirHockeySim()
    results: list[bool | None] = []
    print(f"sim speed ({steps} physics steps per row; shared machine, figures disturbed)")
    print(f"  {'figure':<52s} {'measured':>12s}   {'target':>14s}")
    for mode, label, scored in (("hold", "hold (match rules)", True),
                                ("commanded", "commanded at 50 Hz, both robots", True),
                                ("hit", "hit task, figure8 opponent", False)):
        wall, cpu = _rate(sim, steps, mode)
        _row(f"{label}: steps/s (wall)", wall, "", None)
        _row(f"{label}: x real time (wall)", wall / 1000.0, "(info)", None)
        ok = cpu / 1000.0 >= REALTIME_FACTOR_MIN if scored else None
        results.append(_row(f"{label}: x real time (CPU)", cpu / 1000.0,
                            f">= {REALTIME_FACTOR_MIN:g}" if scored else "(info)", ok))
    for part, us in _profile(sim, steps).items():
        _row(f"profile: {part} [us]", us, "(info)", None)
    try:
        node = importlib.import_module("sim_bridge.bridge_node")
        stats_fn = getattr(node, "realtime_late_tick_stats", None)
    except Exception:  # the bridge node may not exist yet or fail to import without ROS
        stats_fn = None
    if stats_fn is None:
        print(f"  {'bridge node realtime: late tick fraction':<52s} {'not measured':>12s}")
    else:
        stats = stats_fn(2.0 if args.quick else 10.0)
        _row("bridge node realtime: tick rate [Hz]", float(stats["rate_hz"]), "(info)", None)
        late = float(stats["late_fraction"])
        results.append(_row("bridge node realtime: late tick fraction", late,
                            f"<= {LATE_FRACTION_MAX:g}", late <= LATE_FRACTION_MAX))
    scored_rows = [r for r in results if r is not None]
    print(f"targets: {sum(scored_rows)}/{len(scored_rows)} met")
    return 0


if __name__ == "__main__":
    sys.exit(main())
