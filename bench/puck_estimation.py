"""Puck estimation on held-out MuJoCo episodes: the learned fit against the physics baseline.

Episodes come from `airli puck collect`'s sampler with seeds the committed fit never
saw (``--seed``, default 1000; the fit used 0): free slides, rim shots, strikes by our
moving arm; 1 kHz ground truth, 120 Hz mocap with 0.5 mm noise. An episode is cut at
its first contact with the far robot's mallet (the estimator has no model of it).
For each model (params/puck_dynamics.yaml, params/puck_physics.yaml) the EKF
(params/estimator.yaml) runs over the mocap with our mallet's state at each sample:

* filtered position / velocity RMSE over all valid samples and within 100 ms after the
  end of a rim or a mallet contact (samples inside a contact, the ~7 ms the sim's soft
  contact lasts, are left out of the velocity and NEES rows);
* prediction error of the mean 0.25 s and 0.5 s ahead from every other posterior,
  windows without a mallet contact (its future path is not known to the filter), all
  and those with at least one rim bounce: median and 95th percentile;
* mean NEES against the chi-square 95 % band (samples of one run are correlated over
  about 10 samples, so the band is that of N / 10 independent ones);
* recovery after a 200 ms occlusion and after a teleport (the track continues with
  another episode's): time from the first sample after the event to a valid estimate
  within 3 mm and 0.2 m/s of the truth, worst case;
* latency through ROS with the real node in its own process (as ``airli up`` runs it):
  a PoseStamped published at 120 Hz (wall time, joint states at 1 kHz, the 50 Hz
  prediction rolled out for a subscriber) until this process has received the
  PuckState for it (two hops: an upper bound of mocap -> PuckState publish), and the
  node's own processing time from its diagnostics.

Timing figures come from a shared 2-core machine; other processes disturb them.

Usage: .venv/bin/python bench/puck_estimation.py [--quick] [--seed S] [--episodes N]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(150 + os.getpid() % 80))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from scipy.stats import chi2  # noqa: E402

from airli_ros.core.geometry import TableGeometry, load_table  # noqa: E402
from airli_ros.core.params import PARAMS_DIR  # noqa: E402
from airli_ros.core.puck_dynamics import (  # noqa: E402
    LearnedPuckModel,
    MalletState,
    ModeFit,
    PhysicsPuckModel,
    PiecewiseLinearPuckModel,
    load_contact_settings,
    load_physics_params,
)
from airli_ros.core.puck_ekf import EstimatorConfig, PuckEKF, load_estimator_config  # noqa: E402
from airli_ros.jobs.puck import (  # noqa: E402
    CONTACT_FREE,
    CONTACT_MALLET,
    CONTACT_OTHER,
    CONTACT_RIM,
    Episode,
    collect_episodes,
    load_collect_config,
)

RMSE_POS = 0.001          # [m]
RMSE_VEL = 0.03           # [m/s]
PRED_MEDIAN = {0.25: 0.01, 0.5: 0.02}  # [m] horizon [s] -> median error target
RECOVERY = 0.05           # [s]
LATENCY_P99 = 0.001       # [s]
AFTER_CONTACT = 0.1       # [s] "within 100 ms after a contact"
OCCLUSION = 0.2           # [s]
RECOVERED_POS = 0.003     # [m] a recovered estimate is this close ...
RECOVERED_VEL = 0.2       # [m/s] ... and this close to the truth
NEES_CORRELATION = 10     # [samples] the NEES band counts N / this independent samples
PREDICT_EVERY = 2         # [samples] a prediction window starts at every this many posteriors
PREDICT_SUBSTEP = 0.08    # [s] free sub-step of the prediction rollouts (the flow is exact)
LATENCY_JS_RATE = 1000.0  # [Hz] joint states published during the latency run
MOCAP_RATE = 120.0        # [Hz] mocap samples published during the latency run
MOCAP_LATENCY = 0.005     # [s] their stamps lag the wall clock by this (the tracker's latency)


@dataclass
class FilterRun:
    """One EKF pass over one episode's mocap."""

    k: np.ndarray          # (M,) truth index of each sample
    valid: np.ndarray      # (M,) bool
    mean: np.ndarray       # (M, 4)
    cov: np.ndarray        # (M, 4, 4)


def cut_at_other_contact(ep: Episode) -> Episode:
    """The episode up to its first contact with something the model does not know."""
    bad = np.flatnonzero(ep.contact == CONTACT_OTHER)
    if bad.size == 0:
        return ep
    k = int(bad[0])
    keep = ep.mocap_index() < k
    return dataclasses.replace(ep, t=ep.t[:k], state=ep.state[:k], spin=ep.spin[:k],
                               contact=ep.contact[:k], mallet=ep.mallet[:k],
                               mocap_t=ep.mocap_t[keep], mocap_z=ep.mocap_z[keep])


def run_filter(model: Any, config: EstimatorConfig, table: TableGeometry,
               ep: Episode) -> FilterRun:
    ekf = PuckEKF(config, model, table)
    idx = ep.mocap_index()
    m = idx.size
    out = FilterRun(k=idx, valid=np.zeros(m, bool), mean=np.zeros((m, 4)),
                    cov=np.zeros((m, 4, 4)))
    for j, k in enumerate(idx):
        mallet = MalletState(ep.mallet[k, :2], ep.mallet[k, 2:])
        ekf.update(float(ep.mocap_t[j]), ep.mocap_z[j], mallet=mallet)
        b = ekf.belief_at(float(ep.mocap_t[j]))
        out.valid[j], out.mean[j], out.cov[j] = b.valid, b.mean, b.cov
    return out


def since_contact(ep: Episode, kind: int) -> np.ndarray:
    """(K,) [s] time since the end of the last contact of ``kind`` (inf before any)."""
    c = ep.contact
    ends = np.flatnonzero((c[:-1] == kind) & (c[1:] != kind)) + 1
    out = np.full(c.size, np.inf)
    for e in ends:
        out[e:] = ep.t[e:] - ep.t[e]
    return out


def filter_metrics(runs: list[FilterRun], episodes: list[Episode]) -> dict[str, float]:
    rows: dict[str, list[np.ndarray]] = {k: [] for k in
                                         ("pos", "vel", "pos_rim", "vel_rim", "pos_mal",
                                          "vel_mal", "nees")}
    n_valid = n_all = 0
    for run, ep in zip(runs, episodes, strict=True):
        k = run.k
        n_all += k.size
        n_valid += int(run.valid.sum())
        err = run.mean - ep.state[k]
        free = ep.contact[k] == CONTACT_FREE
        s_rim, s_mal = since_contact(ep, CONTACT_RIM)[k], since_contact(ep, CONTACT_MALLET)[k]
        rim = (s_rim > 0) & (s_rim <= AFTER_CONTACT) & (s_rim <= s_mal)
        mal = (s_mal > 0) & (s_mal <= AFTER_CONTACT) & (s_mal < s_rim)
        v = run.valid
        rows["pos"].append(err[v, :2])
        rows["vel"].append(err[v & free, 2:])
        rows["pos_rim"].append(err[v & rim, :2])
        rows["vel_rim"].append(err[v & rim & free, 2:])
        rows["pos_mal"].append(err[v & mal, :2])
        rows["vel_mal"].append(err[v & mal & free, 2:])
        sel = v & free
        e = err[sel]
        p_inv_e = np.linalg.solve(run.cov[sel], e[..., None])[..., 0]
        rows["nees"].append(np.einsum("ni,ni->n", e, p_inv_e))
    out: dict[str, float] = {"valid_fraction": n_valid / max(n_all, 1)}
    for key in ("pos", "vel", "pos_rim", "vel_rim", "pos_mal", "vel_mal"):
        e = np.concatenate(rows[key])
        out[key] = math.sqrt(float(np.mean(np.sum(e**2, axis=1)))) if e.size else math.nan
        out[f"n_{key}"] = float(e.shape[0])
    nees = np.concatenate(rows["nees"])
    out["nees"] = float(np.mean(nees))
    out["nees_median"] = float(np.median(nees))
    n_eff = max(nees.size // NEES_CORRELATION, 1)
    out["nees_lo"] = float(chi2.ppf(0.025, 4 * n_eff) / n_eff)
    out["nees_hi"] = float(chi2.ppf(0.975, 4 * n_eff) / n_eff)
    return out


def prediction_metrics(model: Any, runs: list[FilterRun],
                       episodes: list[Episode]) -> dict[str, float]:
    """Mean prediction errors [m] at the horizons (all windows, windows with a bounce)."""
    fast = PiecewiseLinearPuckModel(model.table, model.modes,
                                    dataclasses.replace(model.settings,
                                                        max_substep=PREDICT_SUBSTEP))
    hs = sorted(PRED_MEDIAN)
    errs: dict[tuple[float, bool], list[float]] = {(h, b): [] for h in hs for b in (False, True)}
    dt = 1e-3
    for run, ep in zip(runs, episodes, strict=True):
        c = ep.contact
        rim_start = np.flatnonzero((c[1:] == CONTACT_RIM) & (c[:-1] != CONTACT_RIM)) + 1
        mallet_any = np.cumsum((c == CONTACT_MALLET) | (c == CONTACT_OTHER))
        for j in range(0, run.k.size, PREDICT_EVERY):
            if not run.valid[j]:
                continue
            k = int(run.k[j])
            roll = fast.rollout(run.mean[j], run.cov[j], horizon=hs[-1], dt=hs[0])
            for i, h in enumerate(hs, start=1):
                kh = k + int(round(h / dt))
                if kh >= c.size or i >= roll.t.size:
                    continue
                if mallet_any[kh] - mallet_any[k] > 0:
                    continue
                e = float(np.linalg.norm(roll.mean[i, :2] - ep.state[kh, :2]))
                bounced = bool(np.any((rim_start > k) & (rim_start <= kh)))
                errs[(h, False)].append(e)
                if bounced:
                    errs[(h, True)].append(e)
    out: dict[str, float] = {}
    for (h, b), e in errs.items():
        arr = np.array(e)
        tag = f"{h}{'_bounce' if b else ''}"
        out[f"med_{tag}"] = float(np.median(arr)) if arr.size else math.nan
        out[f"p95_{tag}"] = float(np.percentile(arr, 95)) if arr.size else math.nan
        out[f"n_{tag}"] = float(arr.size)
    return out


def _recovered_after(ekf: PuckEKF, stamps: np.ndarray, z: np.ndarray, truth: np.ndarray,
                     t_event: float) -> float:
    for t, zi, x in zip(stamps, z, truth, strict=True):
        ekf.update(float(t), zi)
        b = ekf.belief_at(float(t))
        if (b.valid and np.linalg.norm(b.mean[:2] - x[:2]) < RECOVERED_POS
                and np.linalg.norm(b.mean[2:] - x[2:]) < RECOVERED_VEL):
            return float(t) - t_event
    return math.inf


def recovery_metrics(model: Any, config: EstimatorConfig, table: TableGeometry,
                     episodes: list[Episode], rng: np.random.Generator,
                     trials: int) -> dict[str, float]:
    """Worst and median time to a good estimate after an occlusion and a teleport."""
    long = [e for e in episodes if e.t.size > 1000]
    occ, tel = [], []
    for i in range(trials):
        ep = long[i % len(long)]
        k_m = ep.mocap_index()
        t_end = float(ep.t[-1])
        t_occ = float(rng.uniform(0.3, t_end - OCCLUSION - 0.15))
        ekf = PuckEKF(config, model, table)
        before = ep.mocap_t < t_occ
        for t, zi in zip(ep.mocap_t[before], ep.mocap_z[before], strict=True):
            ekf.update(float(t), zi)
        after = ep.mocap_t >= t_occ + OCCLUSION
        if after.sum() < 6:
            continue
        occ.append(_recovered_after(ekf, ep.mocap_t[after], ep.mocap_z[after],
                                    ep.state[k_m[after]], float(ep.mocap_t[after][0])))
        # teleport: from t_occ on the samples come from another episode's track
        other = long[(i + 1 + int(rng.integers(len(long) - 1))) % len(long)]
        ko = other.mocap_index()
        ekf = PuckEKF(config, model, table)
        for t, zi in zip(ep.mocap_t[before], ep.mocap_z[before], strict=True):
            ekf.update(float(t), zi)
        t_last = float(ep.mocap_t[before][-1]) if before.any() else 0.0
        later = other.mocap_t > t_last
        if later.sum() < 6:
            continue
        tel.append(_recovered_after(ekf, other.mocap_t[later], other.mocap_z[later],
                                    other.state[ko[later]], float(other.mocap_t[later][0])))
    return {"occlusion_max": float(np.max(occ)), "occlusion_median": float(np.median(occ)),
            "teleport_max": float(np.max(tel)), "teleport_median": float(np.median(tel)),
            "n_occlusion": float(len(occ)), "n_teleport": float(len(tel))}


# ------------------------------------------------------------------------ latency
# The transport floor: a node that republishes each pose as a PuckState at once (same
# topics, QoS and executor as the estimator), in its own process.
ECHO_NODE = """
import sys
import rclpy
from airli_msgs.msg import PuckState
from geometry_msgs.msg import PoseStamped
from rclpy.experimental import EventsExecutor
from sensor_msgs.msg import JointState
from airli_ros.core.topics import load_topics
from airli_ros.nodes.common import QOS_SENSOR_SUB, QOS_STATE, spin_executor
rclpy.init()
t = load_topics(sys.argv[1], "iiwa_1")
node = rclpy.create_node(sys.argv[2])
pub = node.create_publisher(PuckState, t.puck_state, QOS_STATE)
def on_pose(msg):
    out = PuckState()
    out.header = msg.header
    pub.publish(out)
node.create_subscription(PoseStamped, t.puck_pose, on_pose, QOS_SENSOR_SUB)
node.create_subscription(JointState, t.joint_states, lambda msg: None, QOS_SENSOR_SUB)
ex = EventsExecutor()
ex.add_node(node)
spin_executor(ex)
"""


def latency_metrics(kind: str, episodes: list[Episode], seconds: float, *,
                    js_rate: float = LATENCY_JS_RATE) -> dict[str, float]:
    """Mocap PoseStamped -> PuckState latency through ROS, the node in its own process.

    The node runs as ``airli-puck-estimator`` does under ``airli up`` (its own process,
    wall time, its 50 Hz prediction rolled out for a subscriber). This process publishes
    the mocap poses at 120 Hz and joint states at ``js_rate`` from one thread and
    receives the PuckStates on another. Publish and receive times are CLOCK_MONOTONIC,
    so the figure is mocap publish -> PuckState received: two hops, an upper bound of
    mocap -> PuckState publish. The node's own processing time comes from its
    diagnostics.

    Args:
        kind: puck model of the node, or "echo" for the transport floor (:data:`ECHO_NODE`).
        episodes: their mocap positions are replayed back to back at 120 Hz.
        seconds: [s] how long.
        js_rate: [Hz] joint states published meanwhile (0: none).
    """
    import subprocess
    import tempfile

    import rclpy
    import yaml
    from airli_msgs.msg import PuckPrediction, PuckState
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped
    from rclpy.context import Context
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from airli_ros.core.geometry import load_robot
    from airli_ros.core.topics import load_topics
    from airli_ros.nodes.common import (
        DIAGNOSTICS_TOPIC,
        QOS_DIAGNOSTICS,
        QOS_SENSOR,
        BackgroundSpinner,
        from_stamp,
    )
    from airli_ros.nodes.convert import (
        JointStateData,
        PoseData,
        joint_state_to_msg,
        pose_to_msg,
        yaw_to_quat,
    )

    table = load_table()
    topics = load_topics("topics_sim", "iiwa_1")
    node_name = f"puck_estimator_lat_{kind}"
    with tempfile.TemporaryDirectory() as tmp:
        raw = yaml.safe_load((PARAMS_DIR / "topics_sim.yaml").read_text())
        for section in raw.values():
            if isinstance(section, dict) and "puck_source" in section:
                section["puck_source"] = "pose"
        topics_file = Path(tmp) / "topics_pose.yaml"
        topics_file.write_text(yaml.safe_dump(raw))
        env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        if kind == "echo":
            cmd = [sys.executable, "-c", ECHO_NODE, str(topics_file), node_name]
        else:
            cmd = [sys.executable, "-m", "airli_ros.nodes.puck_estimator", "--model", kind,
                   "--topics", str(topics_file), "--ros-args", "-r", f"__node:={node_name}",
                   "-p", "log_period_s:=60.0"]
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True)
        ctx = Context()
        rclpy.init(args=[], context=ctx)
        probe = rclpy.create_node(f"probe_lat_{kind}", context=ctx)
        received: dict[float, float] = {}
        predictions = [0]
        node_diag: dict[str, float] = {}

        def on_state(msg: PuckState) -> None:
            received[from_stamp(msg.header.stamp)] = time.perf_counter()

        def on_prediction(msg: PuckPrediction) -> None:
            predictions[0] += len(msg.t) > 0

        def on_diagnostics(msg: DiagnosticArray) -> None:
            for st in msg.status:
                if node_name in st.name:
                    for kv in st.values:
                        if kv.key.startswith("processing_ms"):
                            node_diag[kv.key] = float(kv.value)

        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        probe.create_subscription(PuckState, topics.puck_state, on_state, reliable)
        probe.create_subscription(PuckPrediction, topics.puck_prediction, on_prediction, reliable)
        probe.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, on_diagnostics,
                                  QOS_DIAGNOSTICS)
        pose_pub = probe.create_publisher(PoseStamped, topics.puck_pose, QOS_SENSOR)
        js_pub = probe.create_publisher(JointState, topics.joint_states, QOS_SENSOR)
        sent: dict[float, float] = {}
        q_home = load_robot().q_home_array
        try:
            with BackgroundSpinner([probe], context=ctx):
                deadline = time.monotonic() + 30.0
                while (pose_pub.get_subscription_count() == 0
                       or probe.count_publishers(topics.puck_state) == 0):
                    if time.monotonic() > deadline or proc.poll() is not None:
                        raise RuntimeError("the puck estimator node did not come up: "
                                           + (proc.stderr.read() if proc.poll() is not None
                                              else "timeout"))
                    time.sleep(0.05)
                time.sleep(0.5)
                track = np.concatenate([ep.mocap_z for ep in episodes])  # base frame
                n = int(seconds * MOCAP_RATE)
                t0 = time.perf_counter()
                js_period = 1.0 / js_rate if js_rate > 0.0 else math.inf
                next_js, i = t0, 0
                while i < n:
                    next_pose = t0 + i / MOCAP_RATE
                    now = time.perf_counter()
                    if now >= next_pose:
                        z = table.base_to_table(track[i % len(track)])
                        msg = pose_to_msg(PoseData(t=time.time() - MOCAP_LATENCY,
                                                   frame_id="TableHome", pos=np.array([*z, 0.0]),
                                                   quat=yaw_to_quat(0.0)))
                        sent[from_stamp(msg.header.stamp)] = time.perf_counter()
                        pose_pub.publish(msg)
                        i += 1
                    if now >= next_js:
                        js_pub.publish(joint_state_to_msg(JointStateData(
                            t=time.time(), names=topics.joint_names, q=q_home, dq=np.zeros(7),
                            tau=np.zeros(0))))
                        next_js += js_period
                    time.sleep(max(0.0, min(next_pose, next_js) - time.perf_counter()))
                time.sleep(1.5)  # the node's next diagnostics carry the whole run
        finally:
            probe.destroy_node()
            ctx.try_shutdown()
            proc.terminate()
            try:
                proc.wait(10.0)
            except subprocess.TimeoutExpired:
                proc.kill()
    sub = np.array([received[t] - t_pub for t, t_pub in sent.items() if t in received])
    if sub.size == 0:
        raise RuntimeError("no PuckState received from the node")
    return {"sub_p50": float(np.percentile(sub, 50)), "sub_p99": float(np.percentile(sub, 99)),
            "sub_max": float(sub.max()),
            "proc_p50": node_diag.get("processing_ms_p50", math.nan) * 1e-3,
            "proc_p99": node_diag.get("processing_ms_p99", math.nan) * 1e-3,
            "predictions": float(predictions[0]), "n": float(sub.size),
            "lost": float(len(sent) - sub.size)}


# -------------------------------------------------------------------------- table
class Table:
    """Rows of learned | physics | target; counts targets met by the learned model."""

    def __init__(self) -> None:
        self.met = 0
        self.total = 0
        self.worse: list[str] = []
        print(f"{'figure':<46s} {'learned':>11s} {'physics':>11s} {'target':>14s}  met  >=phys")

    def row(self, name: str, learned: float, physics: float, target: str, ok: bool | None,
            unit: str = "", scale: float = 1.0, lower_is_better: bool | None = True,
            fmt: str = "{:.3f}") -> None:
        a, b = learned * scale, physics * scale
        if ok is not None:
            self.total += 1
            self.met += int(ok)
        cmp = ""
        if lower_is_better is not None and math.isfinite(a) and math.isfinite(b):
            good = a <= b * (1 + 1e-9) if lower_is_better else a >= b * (1 - 1e-9)
            cmp = "yes" if good else "NO"
            if not good:
                self.worse.append(name)
        mark = "" if ok is None else ("yes" if ok else "NO")
        print(f"{name + (' [' + unit + ']' if unit else ''):<46s} {fmt.format(a):>11s} "
              f"{fmt.format(b):>11s} {target:>14s}  {mark:<4s} {cmp}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short form (fewer episodes)")
    ap.add_argument("--seed", type=int, default=1000, help="held-out collection seed")
    ap.add_argument("--episodes", type=int, default=None, help="episodes (default 60; quick 12)")
    ap.add_argument("--no-latency", action="store_true", help="skip the ROS latency rows")
    args = ap.parse_args(argv)
    n_ep = args.episodes or (12 if args.quick else 60)
    table = load_table()
    settings = load_contact_settings()
    fit_path = PARAMS_DIR / "puck_dynamics.yaml"
    models = {"learned": LearnedPuckModel(table, ModeFit.from_yaml(fit_path), settings),
              "physics": PhysicsPuckModel(table, load_physics_params(), settings)}
    config = load_estimator_config()
    t0 = time.perf_counter()
    raw = collect_episodes(n_ep, args.seed, load_collect_config())
    episodes = [cut_at_other_contact(e) for e in raw]
    cut = sum(a.t.size != b.t.size for a, b in zip(raw, episodes, strict=True))
    t_collect = time.perf_counter() - t0
    res: dict[str, dict[str, float]] = {}
    for name, model in models.items():
        runs = [run_filter(model, config, table, ep) for ep in episodes]
        r = filter_metrics(runs, episodes)
        r.update(prediction_metrics(model, runs, episodes))
        r.update(recovery_metrics(model, config, table, episodes, np.random.default_rng(args.seed),
                                  trials=6 if args.quick else 30))
        res[name] = r
    echo: dict[str, float] = {}
    if not args.no_latency:
        for name in models:
            res[name].update({f"lat_{k}": v for k, v in
                              latency_metrics(name, episodes, 3.0 if args.quick else 10.0).items()})
        echo = latency_metrics("echo", episodes, 3.0 if args.quick else 10.0)
    t_total = time.perf_counter() - t0
    kinds = {k: sum(e.kind == k for e in raw) for k in ("slide", "rim", "strike")}
    L, P = res["learned"], res["physics"]
    print(f"held-out seed {args.seed}: {n_ep} episodes {kinds}, {cut} cut at a far-mallet contact; "
          f"mocap 120 Hz, sigma 0.5 mm; fit {fit_path.name}")
    print(f"samples: {int(L['n_pos'])} valid ({100 * L['valid_fraction']:.1f} % learned, "
          f"{100 * P['valid_fraction']:.1f} % physics); within 100 ms after a rim contact "
          f"{int(L['n_vel_rim'])}, a mallet contact {int(L['n_vel_mal'])}")
    t = Table()
    for key, label in (("pos", "position RMSE, all"),
                       ("pos_rim", "position RMSE, <=100 ms after rim"),
                       ("pos_mal", "position RMSE, <=100 ms after mallet")):
        t.row(label, L[key], P[key], "<= 1.0", L[key] <= RMSE_POS, "mm", 1e3)
    for key, label in (("vel", "velocity RMSE, all"),
                       ("vel_rim", "velocity RMSE, <=100 ms after rim"),
                       ("vel_mal", "velocity RMSE, <=100 ms after mallet")):
        t.row(label, L[key], P[key], "<= 3.0", L[key] <= RMSE_VEL, "cm/s", 1e2)
    for h in sorted(PRED_MEDIAN):
        for b in ("", "_bounce"):
            what = f"prediction {h:g} s{', >=1 rim bounce' if b else ''}"
            tag = f"{h}{b}"
            t.row(f"{what}: median", L[f"med_{tag}"], P[f"med_{tag}"],
                  f"<= {100 * PRED_MEDIAN[h]:.1f}", L[f"med_{tag}"] <= PRED_MEDIAN[h], "cm", 1e2)
            t.row(f"{what}: p95 (n={int(L[f'n_{tag}'])})", L[f"p95_{tag}"], P[f"p95_{tag}"],
                  "(report)", None, "cm", 1e2)
    lo, hi = L["nees_lo"], L["nees_hi"]
    t.row("mean NEES (4 dof)", L["nees"], P["nees"], f"[{lo:.2f}, {hi:.2f}]",
          lo <= L["nees"] <= hi, lower_is_better=None, fmt="{:.2f}")
    t.row("  |mean NEES - 4| (closer is better)", abs(L["nees"] - 4), abs(P["nees"] - 4),
          "(report)", None, fmt="{:.2f}")
    t.row("median NEES", L["nees_median"], P["nees_median"], "(report)", None,
          lower_is_better=None, fmt="{:.2f}")
    t.row(f"recovery after 200 ms occlusion, worst (n={int(L['n_occlusion'])})",
          L["occlusion_max"], P["occlusion_max"], "<= 50", L["occlusion_max"] <= RECOVERY,
          "ms", 1e3, fmt="{:.1f}")
    t.row("recovery after 200 ms occlusion, median", L["occlusion_median"], P["occlusion_median"],
          "(report)", None, "ms", 1e3, fmt="{:.1f}")
    t.row(f"recovery after a teleport, worst (n={int(L['n_teleport'])})", L["teleport_max"],
          P["teleport_max"], "<= 50", L["teleport_max"] <= RECOVERY, "ms", 1e3, fmt="{:.1f}")
    t.row("recovery after a teleport, median", L["teleport_median"], P["teleport_median"],
          "(report)", None, "ms", 1e3, fmt="{:.1f}")
    if not args.no_latency:
        t.row(f"latency mocap -> PuckState received p50 (n={int(L['lat_n'])})",
              L["lat_sub_p50"], P["lat_sub_p50"], "(report)", None, "ms", 1e3)
        t.row("latency mocap -> PuckState received p99", L["lat_sub_p99"], P["lat_sub_p99"],
              "<= 1.0", L["lat_sub_p99"] <= LATENCY_P99, "ms", 1e3)
        t.row("  max", L["lat_sub_max"], P["lat_sub_max"], "(report)", None, "ms", 1e3)
        t.row("node processing only p50 (its diagnostics)", L["lat_proc_p50"],
              P["lat_proc_p50"], "(report)", None, "ms", 1e3)
        t.row("node processing only p99", L["lat_proc_p99"], P["lat_proc_p99"], "(report)", None,
              "ms", 1e3)
        print(f"transport floor (a node republishing each pose at once, same topics and "
              f"load): p50 {1e3 * echo['sub_p50']:.3f} ms, p99 {1e3 * echo['sub_p99']:.3f} ms, "
              f"max {1e3 * echo['sub_max']:.3f} ms")
        print(f"latency run: node in its own process, {LATENCY_JS_RATE:g} Hz joint states, "
              f"predictions received {int(L['lat_predictions'])} (learned) / "
              f"{int(P['lat_predictions'])} (physics), samples lost {int(L['lat_lost'])} / "
              f"{int(P['lat_lost'])}")
    print(f"collect {t_collect:.0f} s, total {t_total:.0f} s (shared 2-core machine: timings "
          "are disturbed by other processes)")
    print("learned not at least as good as physics on: " + (", ".join(t.worse) or "none"))
    print(f"targets: {t.met}/{t.total} met")
    return 0


if __name__ == "__main__":
    sys.exit(main())
