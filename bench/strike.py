"""Strike accuracy in the MuJoCo sim, closed loop through the mallet MPC and the joint QP.

Each trial resets the sim (arm at home, at rest), draws a contact target (mallet
position in our hit region, direction, speed up to the max-speed map's value, contact
0.3-1.0 s ahead) and runs the 50 Hz loop: joint state -> FK -> ``MalletMPC.plan`` ->
``JointQpController.step`` -> ``AirHockeySim.set_command``. At the contact time
(between ticks, reached with 1 ms physics steps) the mallet's true position and
velocity are compared with the target. The puck is parked far away on the
opponent's side so that nothing touches the mallet.

Figures: position error at the contact time (median, p95), timing error (time of
closest approach minus contact time), relative velocity error, constraint violations
as the referee counts them, and the highest mallet speed reached at the centre of the
hit region (directions swept, speed asked = the map's maximum).

With ``--graph`` the same trials run through the node graph instead: the sim bridge
node in lockstep (physics advances 20 ms per joint command), the ``mallet_mpc`` and
``joint_qp`` nodes, all in this process on one EventsExecutor with real rclpy (own
ROS domain, localhost discovery), and a test publisher of ``airli_msgs/ContactPlan``
(invalid, i.e. go home, while the arm settles; then the trial's target). Mallet
figures are read from the sim inside the bridge at 1 ms, as in process.

    .venv/bin/python bench/strike.py [--quick] [--n 200] [--seed 0] [--graph]
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from airli_ros.core.geometry import load_robot, load_table  # noqa: E402
from airli_ros.core.joint_qp import JointQpConfig, JointQpController, JointQpStatus  # noqa: E402
from airli_ros.core.kinematics import IiwaKinematics  # noqa: E402
from airli_ros.core.params import load_section  # noqa: E402
from airli_ros.core.speed_map import load_speed_map  # noqa: E402
from airli_ros.core.vpsto import ContactTarget, MalletMPC, MpcConfig  # noqa: E402
from sim_bridge.sim import AirHockeySim, JointCommand  # noqa: E402

ROBOT_NAME = "iiwa_1"
# hit region (DESIGN.md section 5, hit task puck start), table frame -> base frame x + 1.51
HIT_X_TABLE = (-0.7, -0.2)
HIT_Y_ABS = 0.39125
PUCK_PARK_TABLE = (0.75, 0.4)  # [m] far corner of the opponent's half, at rest
CONTACT_AHEAD = (0.3, 1.0)  # [s]
FOLLOW_THROUGH = 0.1  # [s] run on after the contact (violations still count)
CENTRE_CONTACT_AHEAD = 0.7  # [s] for the max-speed sweep at the region centre
# [s] the mallet is sampled every 1 ms this close to the contact time (timing error range)
TRACK_WINDOW = 0.1
# [s] a target counts as feasible when the MPC reports a feasible plan within this of the
# start (it refines its samples from tick to tick)
FEASIBLE_WITHIN = 0.06
# [m/s] velocity errors are relative to max(|v_c|, this): 1 cm/s on a 2 cm/s push is no miss
VEL_ERR_FLOOR = 0.5
# [s] hold the home point first: the QP's posture term brings the arm from the reset pose
# to its working (speed-map) posture
READY_SETTLE = 2.0


@dataclass
class Trial:
    pos_err: float  # [m]
    time_err: float  # [s] closest approach - contact time
    vel_err: float  # [-] |v - v_c| / |v_c|
    speed: float  # [m/s] achieved at contact
    speed_asked: float  # [m/s]
    feasible: bool  # the MPC planned within every limit, on time, at the asked velocity, early on
    violations: int  # referee-counted violating steps (all constraint types)
    z_dev: float  # [m] largest |EE z - nominal| seen at the 50 Hz ticks
    fallbacks: int  # QP ticks that braked for a failed solve
    mpc_ms: list[float]
    qp_ms: list[float]


class StrikeBench:
    """Sim + controllers, reused across trials."""

    def __init__(self, seed: int) -> None:
        self.robot = load_robot()
        self.table = load_table()
        self.kin = IiwaKinematics(self.robot)
        self.smap = load_speed_map()
        self.mpc = MalletMPC(
            load_section(MpcConfig, "control", "mpc"), self.table, self.robot, self.smap, seed=seed
        )
        self.qp_cfg = load_section(JointQpConfig, "control", "joint_qp")
        self.sim = AirHockeySim()
        self.dt = self.sim.agent_dt

    def _mallet_now(self) -> tuple[np.ndarray, np.ndarray]:
        obs = self.sim.observe().robots[ROBOT_NAME]
        p = self.table.table_to_base(obs.mallet_pos_table)[:2]
        return p, obs.mallet_vel_table[:2].copy()

    def run(self, c_pos: np.ndarray, c_vel: np.ndarray, ahead: float, seed: int) -> Trial:
        sim = self.sim
        sim.reset("match", seed=seed)
        sim.set_puck(PUCK_PARK_TABLE, (0.0, 0.0))
        self.mpc.reset()
        ctl = JointQpController(self.qp_cfg, self.kin)
        obs = sim.observe()
        home = np.asarray(self.robot.ee_home_base[:2])
        while obs.t < READY_SETTLE - 1e-9:
            r = obs.robots[ROBOT_NAME]
            p = self.kin.ee_position(r.q)[:2]
            v = (self.kin.ee_jacobian(r.q) @ r.dq)[:2]
            out = ctl.step(r.q, r.dq, self.mpc.go_to(p, v, home, obs.t).reference, obs.t)
            sim.set_command(ROBOT_NAME, JointCommand(out.q_cmd, out.dq_cmd, out.t_target,
                                                     t_start=out.t_start))
            obs = sim.step()
        self.mpc.reset()
        t0 = obs.t
        contact = ContactTarget(c_pos, c_vel, t0 + ahead)
        mpc_ms: list[float] = []
        qp_ms: list[float] = []
        fallbacks = 0
        track_t: list[float] = []
        track_p: list[np.ndarray] = []
        p_c = v_c = None
        z_dev = 0.0
        feasible = False
        while obs.t < contact.t + FOLLOW_THROUGH:
            t = obs.t
            r = obs.robots[ROBOT_NAME]
            z_dev = max(z_dev, abs(float(r.ee_pos_base[2]) - self.robot.ee_z_base))
            J = self.kin.ee_jacobian(r.q)
            p = self.kin.ee_position(r.q)[:2]
            v = (J @ r.dq)[:2]
            a = time.perf_counter()
            res = self.mpc.plan(p, v, contact, t)
            b = time.perf_counter()
            if t - t0 < FEASIBLE_WITHIN - 1e-9:
                feasible = feasible or res.feasible
            out = ctl.step(r.q, r.dq, res.reference, t)
            c = time.perf_counter()
            mpc_ms.append(1e3 * (b - a))
            qp_ms.append(1e3 * (c - b))
            fallbacks += out.status is JointQpStatus.BRAKE_SOLVER_FAILED
            sim.set_command(ROBOT_NAME, JointCommand(out.q_cmd, out.dq_cmd, out.t_target,
                                                     t_start=out.t_start))
            n_steps = int(round(self.dt / sim.model.opt.timestep))
            for _ in range(n_steps):  # 1 ms steps: the contact time falls between ticks
                sim.step_physics(1)
                if abs(sim.t - contact.t) <= TRACK_WINDOW:
                    pm, _ = self._mallet_now()
                    track_t.append(sim.t)
                    track_p.append(pm)
                if p_c is None and sim.t >= contact.t - 1e-9:
                    p_c, v_c = self._mallet_now()
            obs = sim.observe()
        if p_c is None or v_c is None:
            raise RuntimeError("the contact time was never reached")
        tt = np.array(track_t)
        dist = np.linalg.norm(np.array(track_p) - c_pos, axis=1)
        t_closest = float(tt[np.argmin(dist)])
        viol = obs.status.violations[ROBOT_NAME]
        n_viol = int(sum(v for k, v in viol.items() if k != "compute_time"))
        speed_asked = float(np.linalg.norm(c_vel))
        return Trial(
            pos_err=float(np.linalg.norm(p_c - c_pos)),
            time_err=t_closest - contact.t,
            vel_err=float(np.linalg.norm(v_c - c_vel) / max(speed_asked, 1e-9)),
            speed=float(np.linalg.norm(v_c)),
            speed_asked=speed_asked,
            feasible=bool(feasible),
            violations=n_viol,
            z_dev=z_dev,
            fallbacks=fallbacks,
            mpc_ms=mpc_ms,
            qp_ms=qp_ms,
        )


# ------------------------------------------------------------------------ graph mode
GRAPH_WAIT_S = 120.0  # [s] wall time a graph trial may take before the bench gives up
GRAPH_SERVICE_WAIT_S = 10.0  # [s] wall time for a service answer / graph discovery


@dataclass
class _Watch:
    """What the sim hook measures during one graph trial (sim time, bridge thread)."""

    c_pos: np.ndarray
    contact_sim_t: float  # [s] contact time, sim clock
    t0_sim: float  # [s] start of the contact phase, sim clock
    end_sim_t: float  # [s] the trial ends here (violations read)
    track_t: list[float] = field(default_factory=list)
    track_p: list[np.ndarray] = field(default_factory=list)
    p_c: np.ndarray | None = None
    v_c: np.ndarray | None = None
    z_dev: float = 0.0
    violations: int | None = None
    violation_kinds: dict[str, int] = field(default_factory=dict)
    done: threading.Event = field(default_factory=threading.Event)


class _TrackedSim(AirHockeySim):
    """The sim with a per-physics-step hook: mallet samples near contact, violations at the end.

    ``on_period`` is called at the first physics step of each control period with the
    sim time the period ends at (the next tick), before the bridge publishes that
    tick's /clock, so what it publishes reaches the nodes before their tick.
    """

    watch: _Watch | None = None
    on_period: Any = None
    table_base: Any = None  # callable table -> base frame

    def step_physics(self, n: int = 1) -> list[Any]:
        events: list[Any] = []
        for _ in range(int(n)):
            k = int(round(self.t / self._dt))
            if k % self._n_agent == 0 and self.on_period is not None:
                self.on_period(self.t + self._n_agent * self._dt)
            events.extend(super().step_physics(1))
            w = self.watch
            if w is not None and not w.done.is_set():
                self._observe_for(w)
        return events

    def _observe_for(self, w: _Watch) -> None:
        t = self.t
        at_tick = int(round(t / self._dt)) % self._n_agent == 0
        near = abs(t - w.contact_sim_t) <= TRACK_WINDOW
        crossing = w.p_c is None and t >= w.contact_sim_t - 1e-9
        if not (near or crossing or (at_tick and t >= w.t0_sim - 1e-9)):
            return
        obs = self.observe()
        r = obs.robots[ROBOT_NAME]
        pm = self.table_base(r.mallet_pos_table)[:2]
        if at_tick and t >= w.t0_sim - 1e-9:  # the 50 Hz state the controllers see next
            w.z_dev = max(w.z_dev, abs(float(r.ee_pos_base[2]) - self.robot.ee_z_base))
        if near:
            w.track_t.append(t)
            w.track_p.append(pm)
        if crossing:
            w.p_c, w.v_c = pm, r.mallet_vel_table[:2].copy()
        if t >= w.end_sim_t - 1e-9:
            viol = obs.status.violations[ROBOT_NAME]
            w.violation_kinds = {k: int(v) for k, v in viol.items() if k != "compute_time" and v}
            w.violations = int(sum(w.violation_kinds.values()))
            w.done.set()


class GraphStrikeBench:
    """The strike trials through the node graph (see the module docstring).

    Same interface as :class:`StrikeBench` (``run``, ``table``, ``smap``, ``mpc`` with
    its bounds): the bridge (lockstep), ``MalletMpcNode`` and ``JointQpNode`` run in
    this process on one background EventsExecutor; this thread resets the bridge
    through its ``~/reset`` service and the nodes through theirs.
    """

    def __init__(self, seed: int) -> None:
        # an own ROS graph: nothing of other runs on this machine can reach these nodes
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        os.environ.setdefault("ROS_DOMAIN_ID", str(150 + os.getpid() % 80))
        import rclpy
        from airli_msgs.msg import ContactPlan
        from airli_msgs.srv import Reset
        from rclpy.context import Context
        from rclpy.parameter import Parameter
        from std_srvs.srv import Trigger

        from airli_ros.core.topics import load_topics
        from airli_ros.nodes.common import QOS_STATE, BackgroundSpinner
        from airli_ros.nodes.joint_qp import JointQpNode
        from airli_ros.nodes.mallet_mpc import MalletMpcNode, load_mallet_mpc_node_params
        from sim_bridge.bridge_node import BridgeNode, load_bridge_params

        self._Reset, self._Trigger = Reset, Trigger
        self.robot = load_robot()
        self.table = load_table()
        self.kin = IiwaKinematics(self.robot)
        self.smap = load_speed_map()
        self.topics = load_topics("topics_sim", ROBOT_NAME)
        self.ctx = Context()
        rclpy.init(args=[], context=self.ctx)
        self.sim = _TrackedSim()
        self.sim.table_base = self.table.table_to_base
        self.dt = self.sim.agent_dt
        bridge_params = dataclasses.replace(load_bridge_params(), clock_mode="lockstep",
                                            task="match", seed=seed, autostart=True)
        sim_time = [Parameter("use_sim_time", Parameter.Type.BOOL, True)]
        self.bridge = BridgeNode(bridge_params, sim=self.sim, context=self.ctx)
        mpc_params = dataclasses.replace(load_mallet_mpc_node_params(), seed=seed)
        self._lock = threading.Lock()
        self._trial: dict[str, Any] | None = None
        self.mpc_node = MalletMpcNode(mpc_params, context=self.ctx, namespace=f"/{ROBOT_NAME}",
                                      parameter_overrides=sim_time, on_tick=self._on_mpc_tick)
        self.qp_node = JointQpNode(context=self.ctx, namespace=f"/{ROBOT_NAME}",
                                   parameter_overrides=sim_time, on_tick=self._on_qp_tick)
        self.mpc = self.mpc_node.mpc  # bounds for the target draw
        self.probe = rclpy.create_node("strike_bench", context=self.ctx)
        self._plan_pub = self.probe.create_publisher(ContactPlan, self.topics.contact_plan,
                                                     QOS_STATE)
        self._reset_cli = self.probe.create_client(Reset, "/sim_bridge/reset")
        self._mpc_reset = self.probe.create_client(Trigger, f"/{ROBOT_NAME}/mallet_mpc/reset")
        self._qp_reset = self.probe.create_client(Trigger, f"/{ROBOT_NAME}/joint_qp/reset")
        self.sim.on_period = self._on_period
        self._spinner = BackgroundSpinner([self.bridge, self.mpc_node, self.qp_node, self.probe],
                                          context=self.ctx)
        self._spinner.__enter__()
        self._wait_graph()

    # -------------------------------------------------------------- plumbing
    def _wait_graph(self) -> None:
        deadline = time.monotonic() + GRAPH_SERVICE_WAIT_S
        t = self.topics
        while (self.probe.count_subscribers(t.contact_plan) < 1
               or self.probe.count_subscribers(t.mallet_reference) < 1
               or self.probe.count_subscribers(t.joint_command) < 1
               or self.probe.count_subscribers(t.joint_states) < 2):
            if time.monotonic() > deadline:
                raise RuntimeError("the bench graph did not connect")
            time.sleep(0.02)

    def _call(self, client: Any, request: Any) -> Any:
        if not client.wait_for_service(timeout_sec=GRAPH_SERVICE_WAIT_S):
            raise RuntimeError(f"service {client.srv_name} not offered")
        done = threading.Event()
        future = client.call_async(request)
        future.add_done_callback(lambda _: done.set())
        if not done.wait(GRAPH_SERVICE_WAIT_S):
            raise RuntimeError(f"service {client.srv_name} did not answer")
        return future.result()

    def close(self) -> None:
        """Stop the spin, destroy the nodes, shut the context down."""
        self._spinner.stop()
        for n in (self.bridge, self.mpc_node, self.qp_node, self.probe):
            n.destroy_node()
        self.ctx.try_shutdown()
        # drop the nodes (and the solvers they hold) before interpreter teardown
        del self.bridge, self.mpc_node, self.qp_node, self.probe, self.mpc, self._spinner
        gc.collect()

    # -------------------------------------------------------------- hooks (spin thread)
    def _on_period(self, sim_t_next: float) -> None:
        """Publish the plan for the tick at ``sim_t_next`` (bridge thread, before its /clock)."""
        from airli_ros.core.modes import Mode
        from airli_ros.nodes.convert import ContactPlanData, contact_plan_to_msg

        with self._lock:
            trial = self._trial
        if trial is None:
            return
        offset = trial["ros_offset"]
        valid = sim_t_next >= trial["t0_sim"] - 1e-9
        c_pos, c_vel = trial["c_pos"], trial["c_vel"]
        data = ContactPlanData(
            t=offset + sim_t_next, frame_id=self.topics.base_frame,
            mode=int(Mode.SHOOT if valid else Mode.HOME), valid=bool(valid),
            contact_time=offset + trial["contact_sim_t"], mallet_pos=c_pos.copy(),
            mallet_vel=c_vel.copy(), puck_pos=c_pos.copy(), angle=0.0, p_goal=0.0,
            expected_speed=0.0, reason="strike bench target" if valid else "settling")
        self._plan_pub.publish(contact_plan_to_msg(data))

    def _on_mpc_tick(self, tick: Any) -> None:
        with self._lock:
            trial = self._trial
        if trial is None or tick.result is None or tick.plan_used is None:
            return
        t_sim = tick.t - trial["ros_offset"]
        trial["mpc_ms"].append(1e3 * tick.compute_s)
        if t_sim - trial["t0_sim"] < FEASIBLE_WITHIN - 1e-9:
            trial["feasible"] = trial["feasible"] or bool(tick.result.feasible)

    def _on_qp_tick(self, tick: Any) -> None:
        with self._lock:
            trial = self._trial
        if trial is None or tick.out is None:
            return
        if tick.t - trial["ros_offset"] >= trial["t0_sim"] - 1e-9:
            trial["qp_ms"].append(1e3 * tick.compute_s)
            trial["fallbacks"] += tick.out.status is JointQpStatus.BRAKE_SOLVER_FAILED

    # -------------------------------------------------------------- trials
    def run(self, c_pos: np.ndarray, c_vel: np.ndarray, ahead: float, seed: int) -> Trial:
        """One trial through the graph: reset, settle at home, strike (as ``StrikeBench.run``)."""
        with self._lock:
            self._trial = None
        self.sim.watch = None
        res = self._call(self._reset_cli, self._Reset.Request(task="match", seed=int(seed)))
        if not res.success:
            raise RuntimeError(f"bridge reset refused: {res.message}")
        self._call(self._mpc_reset, self._Trigger.Request())
        self._call(self._qp_reset, self._Trigger.Request())
        with self.bridge.locked() as sim:
            sim.set_puck(PUCK_PARK_TABLE, (0.0, 0.0))
            offset = self.bridge.ros_time_s() - sim.t
            t_now = sim.t
            # the strike starts at the first tick after the settle time (as in process)
            t0 = self.dt * math.ceil((max(READY_SETTLE, t_now) - 1e-9) / self.dt)
            watch = _Watch(c_pos=np.asarray(c_pos, float).copy(), contact_sim_t=t0 + ahead,
                           t0_sim=t0, end_sim_t=t0 + ahead + FOLLOW_THROUGH)
            trial = {"ros_offset": offset, "t0_sim": t0, "contact_sim_t": t0 + ahead,
                     "c_pos": watch.c_pos, "c_vel": np.asarray(c_vel, float).copy(),
                     "mpc_ms": [], "qp_ms": [], "fallbacks": 0, "feasible": False}
            with self._lock:
                self._trial = trial
            sim.watch = watch
        self.last_watch = watch
        if not watch.done.wait(GRAPH_WAIT_S):
            raise RuntimeError("the graph trial did not reach its end (lockstep stalled?)")
        with self._lock:
            self._trial = None
        if watch.p_c is None or watch.v_c is None or watch.violations is None:
            raise RuntimeError("the contact time was never reached")
        tt = np.array(watch.track_t)
        dist = np.linalg.norm(np.array(watch.track_p) - watch.c_pos, axis=1)
        speed_asked = float(np.linalg.norm(c_vel))
        return Trial(
            pos_err=float(np.linalg.norm(watch.p_c - watch.c_pos)),
            time_err=float(tt[np.argmin(dist)]) - watch.contact_sim_t,
            vel_err=float(np.linalg.norm(watch.v_c - c_vel) / max(speed_asked, 1e-9)),
            speed=float(np.linalg.norm(watch.v_c)),
            speed_asked=speed_asked,
            feasible=bool(trial["feasible"]),
            violations=watch.violations,
            z_dev=watch.z_dev,
            fallbacks=int(trial["fallbacks"]),
            mpc_ms=list(trial["mpc_ms"]),
            qp_ms=list(trial["qp_ms"]),
        )

    def graph_counters(self) -> dict[str, dict[str, int]]:
        """Diagnostics counters of the two nodes (what the graph did besides the figures)."""
        return {"mallet_mpc": self.mpc_node.diagnostics.counters(),
                "joint_qp": self.qp_node.diagnostics.counters()}


def draw_target(
    rng: np.random.Generator, bench: StrikeBench | GraphStrikeBench
) -> tuple[np.ndarray, np.ndarray, float]:
    x0 = bench.table.base_offset_x
    lo, hi = bench.mpc.lo, bench.mpc.hi
    while True:
        pos = np.array([x0 + rng.uniform(*HIT_X_TABLE), rng.uniform(-HIT_Y_ABS, HIT_Y_ABS)])
        pos = np.clip(pos, lo, hi)
        ang = rng.uniform(-math.pi / 2, math.pi / 2)  # toward the opponent
        vmax = bench.smap.max_speed(pos, ang)
        if vmax > 0.2:
            break
    speed = rng.uniform(0.0, 1.0) * vmax
    return pos, speed * np.array([math.cos(ang), math.sin(ang)]), float(rng.uniform(*CONTACT_AHEAD))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="20 targets, 4 directions")
    parser.add_argument("--n", type=int, default=200, help="random contact targets")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--graph", action="store_true",
                        help="through the node graph: bridge (lockstep) + mallet_mpc + joint_qp")
    args = parser.parse_args(argv)
    n = 20 if args.quick else args.n
    n_dirs = 4 if args.quick else 12

    bench: StrikeBench | GraphStrikeBench = (GraphStrikeBench(args.seed) if args.graph
                                             else StrikeBench(args.seed))
    try:
        return _run_and_report(bench, args, n, n_dirs)
    finally:
        if isinstance(bench, GraphStrikeBench):
            bench.close()


def _run_and_report(bench: StrikeBench | GraphStrikeBench, args: argparse.Namespace, n: int,
                    n_dirs: int) -> int:
    rng = np.random.default_rng(args.seed)
    t_start = time.perf_counter()
    trials = []
    for k in range(n):
        pos, vel, ahead = draw_target(rng, bench)
        trials.append(bench.run(pos, vel, ahead, seed=args.seed + k))
    # max speed at the centre of the hit region: directions over the forward half-circle
    centre = np.array([bench.table.base_offset_x + 0.5 * sum(HIT_X_TABLE), 0.0])
    sweep = []
    for ang in np.linspace(-math.pi / 2, math.pi / 2, n_dirs + 1)[:-1] + math.pi / (2 * n_dirs):
        vmax = bench.smap.max_speed(centre, ang)
        tr = bench.run(
            centre,
            vmax * np.array([math.cos(ang), math.sin(ang)]),
            CENTRE_CONTACT_AHEAD,
            seed=args.seed,
        )
        sweep.append((ang, vmax, tr))
    fwd_vmax = bench.smap.max_speed(centre, 0.0)
    fwd = bench.run(centre, np.array([fwd_vmax, 0.0]), CENTRE_CONTACT_AHEAD, seed=args.seed)
    wall = time.perf_counter() - t_start

    def stats(ts: list[Trial]) -> dict[str, float]:
        pos = np.array([t.pos_err for t in ts])
        tim = np.abs(np.array([t.time_err for t in ts]))
        dv = np.array([t.vel_err * t.speed_asked for t in ts])  # |v - v_c| [m/s]
        rel = np.array([t.vel_err for t in ts])
        rel_floor = dv / np.maximum([t.speed_asked for t in ts], VEL_ERR_FLOOR)
        return {
            "n": len(ts),
            "pos50": 1e3 * np.median(pos),
            "pos95": 1e3 * np.percentile(pos, 95),
            "tmax": 1e3 * tim.max(),
            "t95": 1e3 * np.percentile(tim, 95),
            "v95": 100 * np.percentile(rel_floor, 95),
            "vmax": 100 * rel_floor.max(),
            "rel95": 100 * np.percentile(rel, 95),
            "relmed": 100 * np.median(rel),
        }

    feas = [t for t in trials if t.feasible]
    f = stats(feas) if feas else None
    a = stats(trials)
    viol = sum(t.violations for t in trials) + sum(s[2].violations for s in sweep) + fwd.violations
    fallbacks = sum(t.fallbacks for t in trials)
    mpc_ms = np.concatenate([t.mpc_ms for t in trials])
    qp_ms = np.concatenate([t.qp_ms for t in trials])
    best = max(sweep, key=lambda s: s[2].speed)
    max_speed = max(best[2].speed, fwd.speed)
    nan = float("nan")
    g = f or {k: nan for k in a}
    rows = [
        (f"feasible targets (MPC plan in the first 60 ms) [of {n}]", g["n"], "(info)", None),
        ("feasible: position error median [mm]", g["pos50"], "<= 5", g["pos50"] <= 5),
        ("feasible: position error p95 [mm]", g["pos95"], "<= 15", g["pos95"] <= 15),
        ("feasible: timing error max [ms]", g["tmax"], "<= 20", g["tmax"] <= 20),
        ("feasible: velocity error p95 [%]", g["v95"], "<= 10", g["v95"] <= 10),
        ("feasible: velocity error max [%]", g["vmax"], "(info)", None),
        ("all: position error median [mm]", a["pos50"], "(info)", None),
        ("all: position error p95 [mm]", a["pos95"], "(info)", None),
        ("all: timing error p95 / max [ms]", a["t95"], f"(info; max {a['tmax']:.1f})", None),
        ("all: velocity error p95 [%]", a["v95"], f"(info; max {a['vmax']:.0f})", None),
        (
            "all: strict relative velocity error p95 [%]",
            a["rel95"],
            f"(info; median {a['relmed']:.1f})",
            None,
        ),
        ("constraint violations, all runs [steps]", viol, "== 0", viol == 0),
        ("max mallet speed at hit-region centre [m/s]", max_speed, ">= 2.0", max_speed >= 2.0),
        ("  ... toward the opponent (+x) [m/s]", fwd.speed, f"(map {fwd_vmax:.2f})", None),
        (
            "EE height deviation, max [mm]",
            1e3 * max(t.z_dev for t in trials),
            "(info; band 20)",
            None,
        ),
        ("QP solver fallbacks [ticks]", fallbacks, "(info)", None),
        ("MPC compute p99 in the loop [ms]", np.percentile(mpc_ms, 99), "(info)", None),
        ("QP step p99 in the loop [ms]", np.percentile(qp_ms, 99), "(info)", None),
    ]
    where = ("node graph (bridge lockstep + mallet_mpc + joint_qp, rclpy in process)"
             if args.graph else "sim closed loop in process")
    print(
        f"strike bench: {n} random targets + {n_dirs + 1} at the centre, {where}, "
        f"{wall:.0f} s wall (shared 2-core machine: timings disturbed)"
    )
    print(f"{'figure':48s} {'measured':>10s}  target")
    for name, value, target, _ in rows:
        print(f"{name:48s} {value:10.3f}  {target}")
    print(
        f"best centre direction: {math.degrees(best[0]):+.0f} deg, asked {best[1]:.2f} m/s, "
        f"got {best[2].speed:.2f} m/s"
    )
    if isinstance(bench, GraphStrikeBench):
        c = bench.graph_counters()
        qp, mp = c["joint_qp"], c["mallet_mpc"]
        print("graph: joint_qp " + ", ".join(
            f"{k} {qp.get(k, 0)}" for k in ("commands", "waits", "wait_timeouts", "watchdog_trips",
                                            "status/brake_solver_failed")))
        print("graph: mallet_mpc " + ", ".join(
            f"{k} {mp.get(k, 0)}" for k in ("ticks", "overruns", "slow_ticks", "skipped_ticks")))
        bad = {k: v for k, v in (qp | mp).items()
               if (k.startswith(("bad_messages", "internal_errors")) and v)}
        print(f"graph: bad inputs / internal errors: {bad or 'none'}")
    judged = [ok for *_, ok in rows if ok is not None]
    print(f"targets: {sum(bool(ok) for ok in judged)}/{len(judged)} met")
    return 0


if __name__ == "__main__":
    sys.exit(main())
