"""Shots, defends and prepares of the full control stack, measured in the MuJoCo sim.

The in-process agent (``AgentPlayer``: estimator -> modes -> contact planner -> mallet
MPC -> joint QP, from whatever params are on disk) plays seeded challenge episodes
against ``AirHockeySim``, driven as ``airli eval`` drives it: per 20 ms period the
player sees ``player_obs`` of the latest observation, its compute time is charged to
the referee, and the sim runs the period with its joint command. The period is run in
``SAMPLE_STEPS`` physics steps at a time (5 ms; the same physics as one ``sim.step``)
so that contacts are seen from close by.

Contact of our mallet with the puck (:func:`is_contact`): between two 5 ms samples the
puck velocity (table frame) changes by more than ``DV_MIN`` beyond the free-slide
decay, while our mallet centre (``robots["iiwa_1"].mallet_pos_table``) is within puck
radius + mallet radius + ``MARGIN`` of the puck centre at either sample. Contact
samples closer than ``MERGE_GAP`` in time form one contact; its first sample is the
contact time.

* hit (seeds from ``--seed``, until ``--shots`` shots): a shot is a contact whose
  period's plan (``player.last.plan``, the plan the commanding tick made) is a valid
  SHOOT plan; its predicted P(goal) and E[speed] are that plan's. Outcome: a goal by
  iiwa_1 before our next contact or the episode's end. Realised speed at the line:
  |v| at the last sample before the puck centre reaches the opponent's end-rim line
  (x = x_rim - puck radius, where it enters the goal or meets the end rim), or, flagged
  "short", the last speed seen before our next contact or the episode end. Also the
  planned vs realised post-contact direction (the puck velocity at the first sample
  the puck is ``SEPARATION`` clear of the mallet, at most ``DIR_DELAY_MAX`` after the
  contact, against the plan's ``puck_vel_after``), the mallet speed ratio realised /
  planned (|mallet velocity| at the sample before the contact over |plan.mallet_vel|)
  and the contact time error (realised - plan.t_contact). Calibration: predictions
  sorted into ten equal-count bins (deciles of predicted P(goal)); per bin mean
  predicted vs realised rate, a 95 % Wilson interval of the rate; target |difference|
  <= 0.1 in every bin holding at least ``MIN_BIN`` shots.
* defend (``--defend`` episodes): per episode the first contact; the puck state
  ``DEFEND_EVAL`` (0.1 s) after the contact time (first sample at or after it; the last
  sample if the episode ends sooner, counted as "early") succeeds when its table x is in
  (-x_rim, 0) (our half, not in our goal), |vx| < ``DEFEND_VX_MAX`` and no goal was
  conceded in between. The episode is stopped once that is judged.
* prepare (``--prepare`` episodes): per episode the first contact; the puck centre
  ``PREPARE_EVAL`` (1.5 s) after the contact (or at the episode's end if sooner), in the
  hit region of params/contact.yaml ``shoot`` (base frame x in [x_min, x_max],
  |y| <= y_abs_max; base x = table x + 1.51). Also shown: in the region and no faster
  than ``shoot.speed_max`` (shootable). The episode is stopped once that is judged.

The far robot in the hit episodes is the task's own (the figure eight of
params/referee.yaml) unless ``--opponent`` names another: ``parked`` holds it beside
its goal, off the shot lines, so the goal is empty as the shot model's P(goal)
assumes (the figure eight blocks shots the model knows nothing of).

Targets: calibration within 0.1 per decile and overall (the issue), defend >= 90 % and
prepare >= 80 % of contacts (the puck-model targets of bench/contact.py, now in the
sim). Seeds 5000+ are held out from anything the planners were tuned on. ``--workers K``
runs K processes (each its own sim and agent; seed i goes to worker i mod K, so a run
is reproducible for a given K). Timing is wall time on a shared machine.

    .venv/bin/python bench/contact_sim.py [--quick] [--shots 500] [--defend 500]
        [--prepare 500] [--seed 5000] [--workers 1] [--opponent task|parked|home|figure8|baseline]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from airli_ros.core.geometry import TableGeometry, load_table  # noqa: E402
from airli_ros.core.modes import Mode  # noqa: E402
from sim_bridge.tasks import OPPONENTS  # noqa: E402

__all__ = [
    "Sample", "DetectionSettings", "is_contact", "ContactDetector", "Shot", "ContactOutcome",
    "EpisodeRecord", "CalibrationBin", "wilson_interval", "decile_bins", "HitRegion",
    "HitRecorder", "DefendRecorder", "PrepareRecorder", "run_episode", "run_task", "main",
]

ROBOT = "iiwa_1"
OPPONENT = "iiwa_2"
SAMPLE_STEPS = 5      # [-] physics steps (1 ms) between contact samples
MARGIN = 0.02         # [m] added to puck + mallet radius for "the mallet is at the puck"
DV_MIN = 0.05         # [m/s] puck velocity change (beyond the free slide) that marks a contact
FREE_DECAY = 0.5      # [1/s] free-slide velocity decay (dv/dt = -0.5 v)
MERGE_GAP = 0.1       # [s] contact samples closer than this are one contact
SEPARATION = 0.005    # [m] the puck is clear of the mallet this far beyond touching
DIR_DELAY_MAX = 0.05  # [s] realised direction read at the latest this long after the contact
DEFEND_EVAL = 0.1     # [s] defend outcome judged this long after the contact
DEFEND_VX_MAX = 0.3   # [m/s]
PREPARE_EVAL = 1.5    # [s] prepare outcome judged this long after the contact
N_BINS = 10           # [-] calibration bins (deciles of the predictions)
MIN_BIN = 10          # [-] bins with fewer shots are shown but not judged
CALIB_TOL = 0.1       # [-] |mean predicted - realised rate| target
# goal rates of the report by bin: puck table x [m], puck speed [m/s], |planned
# direction| [deg] (direct shots near 0, banks wide)
X_BINS = ((-1.0, -0.7), (-0.7, -0.55), (-0.55, -0.4), (-0.4, -0.3), (-0.3, -0.2), (-0.2, 0.0))
SPEED_BINS = ((0.0, 0.1), (0.1, 0.3), (0.3, 0.6), (0.6, 10.0))
DIR_BINS = ((0.0, 5.0), (5.0, 15.0), (15.0, 30.0), (30.0, 181.0))
DEFEND_TARGET = 0.9   # [-] fraction of contacts
PREPARE_TARGET = 0.8  # [-]
MAX_PERIODS = 2000    # [-] safety stop of an episode (the referee ends one at 500)
MAX_HIT_EPISODES_PER_SHOT = 4  # [-] at most this many hit episodes per shot asked for


# ----------------------------------------------------------------------------- contacts


@dataclass(frozen=True)
class Sample:
    """One look at the table (table frame, xy only)."""

    t: float                 # [s]
    puck_xy: np.ndarray      # (2,) [m]
    puck_vel: np.ndarray     # (2,) [m/s]
    mallet_xy: np.ndarray    # (2,) [m] our mallet centre
    mallet_vel: np.ndarray   # (2,) [m/s]

    @classmethod
    def from_obs(cls, obs: Any) -> Sample:
        """From a ``SimObservation``."""
        r = obs.robots[ROBOT]
        return cls(float(obs.t), np.array(obs.puck_pos_table[:2], dtype=float),
                   np.array(obs.puck_vel_table[:2], dtype=float),
                   np.array(r.mallet_pos_table[:2], dtype=float),
                   np.array(r.mallet_vel_table[:2], dtype=float))

    def gap(self) -> float:
        """[m] distance between the puck and mallet centres."""
        return float(np.linalg.norm(self.puck_xy - self.mallet_xy))

    def speed(self) -> float:
        """[m/s] puck speed."""
        return float(np.linalg.norm(self.puck_vel))


@dataclass(frozen=True)
class DetectionSettings:
    """When two samples show a contact of our mallet with the puck."""

    r_contact: float               # [m] puck radius + mallet radius
    margin: float = MARGIN         # [m]
    dv_min: float = DV_MIN         # [m/s]
    decay: float = FREE_DECAY      # [1/s]
    merge_gap: float = MERGE_GAP   # [s]

    @classmethod
    def from_table(cls, table: TableGeometry) -> DetectionSettings:
        return cls(r_contact=table.puck_radius + table.mallet_radius)


def is_contact(prev: Sample, cur: Sample, settings: DetectionSettings) -> bool:
    """Did our mallet hit the puck between ``prev`` and ``cur``?

    True when the puck velocity jumped by more than ``dv_min`` beyond the free-slide
    decay and the mallet was within ``r_contact + margin`` of the puck at either sample
    (a rim bounce far from the mallet is no contact).
    """
    dt = max(cur.t - prev.t, 0.0)
    expected = prev.puck_vel * math.exp(-settings.decay * dt)
    jump = float(np.linalg.norm(cur.puck_vel - expected))
    near = min(prev.gap(), cur.gap()) <= settings.r_contact + settings.margin
    return jump > settings.dv_min and near


class ContactDetector:
    """Turns a stream of samples into contacts (runs of contact samples, merged by time).

    Args:
        settings: the thresholds.
    """

    def __init__(self, settings: DetectionSettings) -> None:
        self.settings = settings
        self.prev: Sample | None = None
        self.last_contact_t = -math.inf
        self.count = 0

    def update(self, sample: Sample) -> bool:
        """Feed the next sample; True when it starts a new contact."""
        prev, self.prev = self.prev, sample
        if prev is None or not is_contact(prev, sample, self.settings):
            return False
        new = sample.t - self.last_contact_t > self.settings.merge_gap
        self.last_contact_t = sample.t
        self.count += new
        return new


# ----------------------------------------------------------------------------- records


@dataclass(frozen=True)
class Shot:
    """One shot of the hit task: the plan just before the contact and what happened."""

    seed: int
    t: float                    # [s] contact time (first contact sample)
    p_goal: float               # [-] predicted
    expected_speed: float       # [m/s] predicted puck speed at the goal line
    goal: bool
    speed_at_line: float        # [m/s] realised (see ``reached_line``)
    reached_line: bool          # False: the puck never reached the end-rim line ("short")
    dir_error_deg: float        # [deg] realised - planned post-contact direction (wrapped), NaN if unknown
    mallet_speed_ratio: float   # [-] realised / planned mallet speed at contact, NaN if planned ~0
    time_error: float           # [s] realised - planned contact time
    planned_dir_deg: float = math.nan  # [deg] planned post-contact direction (0: at their goal)
    puck_x: float = math.nan    # [m] table x of the puck at the contact
    puck_speed: float = math.nan  # [m/s] puck speed just before the contact


@dataclass(frozen=True)
class ContactOutcome:
    """The first contact of a defend or prepare episode and its judgement."""

    seed: int
    contact: bool               # False: no contact at all in the episode
    ok: bool                    # the task's criterion (see the module docstring)
    extra: bool                 # prepare: also shootable; defend: same as ok
    early: bool                 # judged on the episode's last sample (it ended sooner)
    x_table: float              # [m] puck x when judged (NaN without contact)
    vx: float                   # [m/s] puck vx when judged


@dataclass
class EpisodeRecord:
    """What one episode gave."""

    task: str
    seed: int
    periods: int
    wall_s: float
    contacts: int
    ended: bool = False         # the referee ended it (False: stopped once judged, or the safety stop)
    success: bool = False       # the referee's verdict (meaningful when ``ended``)
    other_contacts: int = 0     # hit: contacts that were not shots
    shots: list[Shot] = field(default_factory=list)
    outcome: ContactOutcome | None = None


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass
class _PendingShot:
    seed: int
    t: float
    p_goal: float
    expected_speed: float
    planned_dir: float | None
    planned_mallet_speed: float
    mallet_speed: float
    t_plan: float
    puck_x: float = math.nan
    puck_speed: float = math.nan
    realised_dir: float | None = None
    speed_at_line: float | None = None
    last: Sample | None = None

    def close(self, goal: bool) -> Shot:
        err = (math.degrees(_wrap(self.realised_dir - self.planned_dir))
               if self.realised_dir is not None and self.planned_dir is not None else math.nan)
        ratio = self.mallet_speed / self.planned_mallet_speed if self.planned_mallet_speed > 1e-6 else math.nan
        reached = self.speed_at_line is not None
        speed = self.speed_at_line if reached else (self.last.speed() if self.last is not None else math.nan)
        return Shot(seed=self.seed, t=self.t, p_goal=self.p_goal, expected_speed=self.expected_speed,
                    goal=bool(goal), speed_at_line=float(speed), reached_line=reached,
                    dir_error_deg=err, mallet_speed_ratio=float(ratio), time_error=self.t - self.t_plan,
                    planned_dir_deg=(math.degrees(self.planned_dir) if self.planned_dir is not None
                                     else math.nan),
                    puck_x=self.puck_x, puck_speed=self.puck_speed)


class HitRecorder:
    """Shots of one hit episode.

    Args:
        table: table facts (end-rim line, radii).
        seed: the episode's seed (kept in the shots).
    """

    done = False

    def __init__(self, table: TableGeometry, seed: int) -> None:
        self.settings = DetectionSettings.from_table(table)
        self.detector = ContactDetector(self.settings)
        self.line_x = table.x_rim - table.puck_radius
        self.seed = seed
        self.shots: list[Shot] = []
        self.other_contacts = 0
        self._pending: _PendingShot | None = None

    def on_sample(self, s: Sample, plan: Any) -> None:
        """Feed a sample and the plan of the tick that commanded this period (or None)."""
        prev = self.detector.prev
        if self.detector.update(s):
            self._close(goal=False)
            if plan is not None and plan.valid and plan.mode == Mode.SHOOT and prev is not None:
                pv = np.asarray(plan.puck_vel_after, dtype=float)
                self._pending = _PendingShot(
                    seed=self.seed, t=s.t, p_goal=float(plan.p_goal),
                    expected_speed=float(plan.expected_speed),
                    planned_dir=math.atan2(pv[1], pv[0]) if np.linalg.norm(pv) > 1e-6 else None,
                    planned_mallet_speed=float(np.linalg.norm(plan.mallet_vel)),
                    mallet_speed=float(np.linalg.norm(prev.mallet_vel)), t_plan=float(plan.t_contact),
                    puck_x=float(prev.puck_xy[0]), puck_speed=float(np.linalg.norm(prev.puck_vel)),
                    last=s)
            else:
                self.other_contacts += 1
            return
        p = self._pending
        if p is None:
            return
        if p.realised_dir is None and (s.gap() > self.settings.r_contact + SEPARATION
                                       or s.t - p.t >= DIR_DELAY_MAX):
            p.realised_dir = math.atan2(s.puck_vel[1], s.puck_vel[0])
        if p.speed_at_line is None and s.puck_xy[0] >= self.line_x and p.last is not None:
            p.speed_at_line = p.last.speed()
        p.last = s

    def on_events(self, events: Iterable[Any]) -> None:
        for ev in events:
            if ev.kind == "goal":
                self._close(goal=ev.side == ROBOT)

    def finish(self) -> None:
        self._close(goal=False)

    def _close(self, goal: bool) -> None:
        if self._pending is not None:
            self.shots.append(self._pending.close(goal))
            self._pending = None


class _FirstContactRecorder:
    """The first contact of an episode, judged ``eval_after`` seconds after it (or at the
    episode end if that comes sooner: ``early``). Subclasses say how it is judged."""

    eval_after: float = 0.0  # [s]

    def __init__(self, table: TableGeometry, seed: int) -> None:
        self.detector = ContactDetector(DetectionSettings.from_table(table))
        self.seed = seed
        self.t_contact: float | None = None
        self.last: Sample | None = None
        self.outcome: ContactOutcome | None = None

    @property
    def done(self) -> bool:
        return self.outcome is not None

    def on_sample(self, s: Sample, plan: Any) -> None:
        self.last = s
        if self.done:
            return
        if self.detector.update(s) and self.t_contact is None:
            self.t_contact = s.t
        if self.t_contact is not None and s.t >= self.t_contact + self.eval_after - 1e-9:
            self.outcome = self._judge(s, early=False)

    def on_events(self, events: Iterable[Any]) -> None:
        pass

    def finish(self) -> None:
        if self.outcome is not None:
            return
        if self.t_contact is None or self.last is None:
            self.outcome = ContactOutcome(self.seed, False, False, False, False, math.nan, math.nan)
        else:
            self.outcome = self._judge(self.last, early=True)

    def _judge(self, s: Sample, early: bool) -> ContactOutcome:  # pragma: no cover
        raise NotImplementedError


class DefendRecorder(_FirstContactRecorder):
    """The first contact of a defend episode, judged ``DEFEND_EVAL`` after it."""

    eval_after = DEFEND_EVAL

    def __init__(self, table: TableGeometry, seed: int) -> None:
        super().__init__(table, seed)
        self.x_rim = table.x_rim
        self.conceded = False

    def on_events(self, events: Iterable[Any]) -> None:
        for ev in events:
            if ev.kind == "goal" and ev.side == OPPONENT and self.t_contact is not None:
                self.conceded = True

    def _judge(self, s: Sample, early: bool) -> ContactOutcome:
        x, vx = float(s.puck_xy[0]), float(s.puck_vel[0])
        ok = -self.x_rim < x < 0.0 and abs(vx) < DEFEND_VX_MAX and not self.conceded
        return ContactOutcome(self.seed, True, bool(ok), bool(ok), early, x, vx)


@dataclass(frozen=True)
class HitRegion:
    """Where a puck can be shot from (params/contact.yaml ``shoot``), table frame."""

    x_min: float        # [m] table frame
    x_max: float        # [m]
    y_abs_max: float    # [m]
    speed_max: float    # [m/s]

    @classmethod
    def from_params(cls, table: TableGeometry) -> HitRegion:
        from airli_ros.core.contact import load_contact_params

        sh = load_contact_params().shoot
        off = table.base_offset_x
        return cls(sh.x_min - off, sh.x_max - off, sh.y_abs_max, sh.speed_max)

    def contains(self, s: Sample) -> bool:
        return bool(self.x_min <= s.puck_xy[0] <= self.x_max and abs(s.puck_xy[1]) <= self.y_abs_max)


class PrepareRecorder(_FirstContactRecorder):
    """The first contact of a prepare episode, judged ``PREPARE_EVAL`` after it."""

    eval_after = PREPARE_EVAL

    def __init__(self, table: TableGeometry, seed: int, region: HitRegion) -> None:
        super().__init__(table, seed)
        self.region = region

    def _judge(self, s: Sample, early: bool) -> ContactOutcome:
        inside = self.region.contains(s)
        return ContactOutcome(self.seed, True, inside, inside and s.speed() <= self.region.speed_max,
                              early, float(s.puck_xy[0]), float(s.puck_vel[0]))


# ----------------------------------------------------------------------------- episodes


def run_episode(sim: Any, player: Any, task: str, seed: int, table: TableGeometry,
                region: HitRegion | None = None, opponent: str | None = None) -> EpisodeRecord:
    """Play one seeded episode as ``airli eval`` does, sampling every ``SAMPLE_STEPS`` ms.

    Args:
        sim: an ``AirHockeySim``.
        player: the ``AgentPlayer`` for ``task`` (its ``last`` step gives the plan).
        task: hit | defend | prepare.
        seed: the episode's seed.
        table: table facts.
        region: the hit region (prepare; default from params).
        opponent: who plays the far robot (``sim_bridge.tasks.OPPONENTS``); None: the task's own.
    """
    from airli_ros.jobs.players import player_obs, sim_command

    if task == "hit":
        rec: Any = HitRecorder(table, seed)
    elif task == "defend":
        rec = DefendRecorder(table, seed)
    else:
        rec = PrepareRecorder(table, seed, region if region is not None else HitRegion.from_params(table))
    t0 = time.perf_counter()
    obs = sim.reset(task, seed, opponent=opponent)
    player.reset(player_obs(obs, ROBOT, table))
    rec.on_sample(Sample.from_obs(obs), None)
    n_phys = max(1, round(sim.agent_dt / float(sim.model.opt.timestep)))
    k = 0
    while obs.status.state != "done" and k < MAX_PERIODS and not rec.done:
        po = player_obs(obs, ROBOT, table)
        c0 = time.perf_counter()
        q, dq = player.command(po)
        sim.referee.record_compute_time(ROBOT, time.perf_counter() - c0)
        plan = player.last.plan if player.last is not None else None
        sim.set_command(ROBOT, sim_command(player, obs.t, q, dq, sim.agent_dt))
        left = n_phys
        while left > 0:
            n = min(SAMPLE_STEPS, left)
            sim.step_physics(n)
            left -= n
            obs = sim.observe()
            rec.on_sample(Sample.from_obs(obs), plan)
            rec.on_events(obs.events)
        k += 1
    rec.finish()
    st = obs.status
    out = EpisodeRecord(task=task, seed=seed, periods=k, wall_s=time.perf_counter() - t0,
                        contacts=rec.detector.count, ended=st.state == "done", success=bool(st.success))
    if task == "hit":
        out.shots = list(rec.shots)
        out.other_contacts = rec.other_contacts
    else:
        out.outcome = rec.outcome
    return out


def _worker(task: str, seeds: list[int], player_seed: int, queue: Any,
            opponent: str | None) -> None:
    """A worker process: its own sim and agent, its seeds in order, records to ``queue``."""
    os.environ["OMP_NUM_THREADS"] = "1"
    for rec in _episodes(task, seeds, player_seed, opponent):
        queue.put(rec)


def _episodes(task: str, seeds: Iterable[int], player_seed: int,
              opponent: str | None = None) -> Iterator[EpisodeRecord]:
    import torch

    torch.set_num_threads(1)
    from airli_ros.core.agent import AgentPlayer
    from sim_bridge.sim import AirHockeySim

    table = load_table()
    sim = AirHockeySim()
    player = AgentPlayer.default(seed=player_seed, task=task)
    region = HitRegion.from_params(table)
    for s in seeds:
        yield run_episode(sim, player, task, s, table, region, opponent)


def run_task(task: str, seeds: Sequence[int], workers: int = 1, *,
             enough: Callable[[list[EpisodeRecord]], bool] | None = None,
             opponent: str | None = None) -> Iterator[EpisodeRecord]:
    """Episodes of ``task`` for ``seeds``, yielded in seed order.

    Seed ``seeds[i]`` goes to worker ``i mod workers`` (each worker runs its seeds in
    order with one sim and one agent, seeded with its first seed), so the records of
    a seed prefix are the same for a given ``workers`` however far the run goes.

    Args:
        task: hit | defend | prepare.
        seeds: episode seeds.
        workers: processes (1: in this process).
        enough: optional ``f(records) -> bool``; True stops the run (workers ended).
        opponent: who plays the far robot; None: the task's own (params/referee.yaml).
    """
    done: list[EpisodeRecord] = []
    seeds = list(seeds)
    if workers <= 1:
        for rec in _episodes(task, seeds, seeds[0] if seeds else 0, opponent):
            done.append(rec)
            yield rec
            if enough is not None and enough(done):
                return
        return
    import multiprocessing as mp
    from queue import Empty

    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    procs = []
    for w in range(workers):
        mine = seeds[w::workers]
        if mine:
            p = ctx.Process(target=_worker, args=(task, mine, mine[0], queue, opponent),
                            daemon=True)
            p.start()
            procs.append(p)
    got: dict[int, EpisodeRecord] = {}
    try:
        for s in seeds:
            while s not in got:
                if not any(p.is_alive() for p in procs) and queue.empty():
                    raise RuntimeError(f"{task}: the workers ended before seed {s} was played")
                try:
                    rec = queue.get(timeout=1.0)
                except Empty:  # keep waiting while workers live
                    continue
                got[rec.seed] = rec
            rec = got.pop(s)
            done.append(rec)
            yield rec
            if enough is not None and enough(done):
                return
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=5.0)


# ----------------------------------------------------------------------------- statistics


@dataclass(frozen=True)
class CalibrationBin:
    """One bin of predictions and what came of them."""

    lo: float            # [-] smallest prediction in the bin
    hi: float            # [-] largest
    n: int
    mean_pred: float     # [-]
    rate: float          # [-] realised goal rate
    ci_lo: float         # [-] 95 % Wilson interval of the rate
    ci_hi: float

    @property
    def diff(self) -> float:
        return abs(self.mean_pred - self.rate)


def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial rate ``k / n`` (``(0, 1)`` when n = 0)."""
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def decile_bins(p_pred: np.ndarray, outcome: np.ndarray, n_bins: int = N_BINS) -> list[CalibrationBin]:
    """Predictions sorted and cut into ``n_bins`` equal-count bins (sizes differ by <= 1).

    Args:
        p_pred: (n,) predicted probabilities.
        outcome: (n,) bool outcomes.
        n_bins: bins (fewer if there are fewer predictions).
    """
    p = np.asarray(p_pred, dtype=float).reshape(-1)
    y = np.asarray(outcome, dtype=bool).reshape(-1)
    if p.size == 0:
        return []
    order = np.argsort(p, kind="stable")
    out = []
    for idx in np.array_split(order, min(n_bins, p.size)):
        k = int(y[idx].sum())
        lo, hi = wilson_interval(k, idx.size)
        out.append(CalibrationBin(lo=float(p[idx].min()), hi=float(p[idx].max()), n=int(idx.size),
                                  mean_pred=float(p[idx].mean()), rate=k / idx.size, ci_lo=lo, ci_hi=hi))
    return out


def _pct(a: Sequence[float], q: float) -> float:
    a = [x for x in a if math.isfinite(x)]
    return float(np.percentile(a, q)) if a else math.nan


# ----------------------------------------------------------------------------- report


Row = tuple[str, str, str, "bool | None"]


def _rate_by_bin(shots: list[Shot], bins: tuple[tuple[float, float], ...],
                 key: Callable[[Shot], float], what: str, unit: str) -> list[Row]:
    """Predicted and realised goal rate, and the direction error median / p90, of the
    shots whose ``key`` falls in each bin."""
    rows: list[Row] = []
    for lo, hi in bins:
        sel = [s for s in shots if lo <= key(s) < hi]
        if sel:
            err = [abs(s.dir_error_deg) for s in sel]
            rows.append((f"  {what} in [{lo:g}, {hi:g}){' ' + unit if unit else ''}: n {len(sel)}",
                         f"pred {np.mean([s.p_goal for s in sel]):.2f} real "
                         f"{np.mean([s.goal for s in sel]):.2f}, direction error "
                         f"{_pct(err, 50):.1f} / {_pct(err, 90):.1f} deg", "(explains)", None))
    return rows


def _hit_rows(records: list[EpisodeRecord], wall: float) -> list[Row]:
    shots = [s for r in records for s in r.shots]
    rows: list[Row] = []
    n = len(shots)
    rows.append(("hit episodes / shots / other contacts",
                 f"{len(records)} / {n} / {sum(r.other_contacts for r in records)}", "", None))
    rows.append(("wall time per shot", f"{wall / max(n, 1):.1f} s", "(report)", None))
    if not n:
        return rows
    p = np.array([s.p_goal for s in shots])
    y = np.array([s.goal for s in shots])
    bins = decile_bins(p, y)
    judged = [b for b in bins if b.n >= MIN_BIN]
    for i, b in enumerate(bins):
        mark = "" if b.n >= MIN_BIN else f" (< {MIN_BIN}: not judged)"
        rows.append((f"  decile {i + 1}: P in [{b.lo:.2f}, {b.hi:.2f}], n {b.n}",
                     f"pred {b.mean_pred:.2f} real {b.rate:.2f} [{b.ci_lo:.2f}, {b.ci_hi:.2f}]"
                     f" |d| {b.diff:.2f}{mark}", "", None))
    worst = max((b.diff for b in judged), default=math.nan)
    rows.append(("calibration: max |pred - real| over deciles",
                 f"{worst:.3f} ({len(judged)} judged)" if judged else f"n/a: no decile of >= {MIN_BIN}",
                 f"<= {CALIB_TOL}", bool(judged) and worst <= CALIB_TOL))
    overall = abs(float(p.mean()) - float(y.mean()))
    rows.append(("overall goal rate (mean predicted)", f"{y.mean():.3f} ({p.mean():.3f})",
                 f"|d| <= {CALIB_TOL}", overall <= CALIB_TOL))
    reached = [s.speed_at_line for s in shots if s.reached_line]
    rows.append(("speed at the goal line p10 / median / p90",
                 f"{_pct(reached, 10):.2f} / {_pct(reached, 50):.2f} / {_pct(reached, 90):.2f} m/s",
                 "(report)", None))
    goals = [s for s in shots if s.goal]
    rows.append(("  of goals: realised / predicted E[speed] median",
                 f"{_pct([s.speed_at_line for s in goals], 50):.2f} / "
                 f"{_pct([s.expected_speed for s in goals], 50):.2f} m/s", "", None))
    rows.append(("  shots that never reached the line (short)",
                 f"{sum(not s.reached_line for s in shots)} (last speed median "
                 f"{_pct([s.speed_at_line for s in shots if not s.reached_line], 50):.2f} m/s)", "", None))
    rows += _rate_by_bin(shots, DIR_BINS, lambda s: abs(s.planned_dir_deg),
                         "planned direction |a|", "deg")
    rows += _rate_by_bin(shots, X_BINS, lambda s: s.puck_x, "puck table x at the contact", "")
    rows += _rate_by_bin(shots, SPEED_BINS, lambda s: s.puck_speed,
                         "puck speed before the contact", "m/s")
    err = [abs(s.dir_error_deg) for s in shots]
    rows.append(("direction error |realised - planned| median / p90",
                 f"{_pct(err, 50):.1f} / {_pct(err, 90):.1f} deg", "(explains)", None))
    ratio = [s.mallet_speed_ratio for s in shots]
    rows.append(("mallet speed realised / planned median (p10, p90)",
                 f"{_pct(ratio, 50):.2f} ({_pct(ratio, 10):.2f}, {_pct(ratio, 90):.2f})", "(explains)", None))
    terr = [1e3 * s.time_error for s in shots]
    rows.append(("contact time error median (p10, p90)",
                 f"{_pct(terr, 50):.0f} ({_pct(terr, 10):.0f}, {_pct(terr, 90):.0f}) ms", "(explains)", None))
    return rows


def _contact_rows(task: str, records: list[EpisodeRecord], wall: float) -> list[Row]:
    outs = [r.outcome for r in records if r.outcome is not None]
    hit = [o for o in outs if o.contact]
    n, m = len(outs), len(hit)
    rows: list[Row] = [(f"{task} episodes / with a contact / no contact",
                        f"{n} / {m} / {n - m} ({(n - m) / max(n, 1) * 100:.1f} %)", "", None)]
    rate = sum(o.ok for o in hit) / m if m else math.nan
    early = sum(o.early for o in hit)
    if task == "defend":
        rows.append((f"defend: our half, |vx| < {DEFEND_VX_MAX} at +{DEFEND_EVAL:g} s",
                     f"{rate * 100:.1f} % of contacts ({early} early)", f">= {DEFEND_TARGET * 100:.0f} %",
                     m > 0 and rate >= DEFEND_TARGET))
        vx = [abs(o.vx) for o in hit]
        rows.append(("  |vx| then, median / p90", f"{_pct(vx, 50):.2f} / {_pct(vx, 90):.2f} m/s", "", None))
    else:
        rows.append((f"prepare: in the hit region at +{PREPARE_EVAL:g} s",
                     f"{rate * 100:.1f} % of contacts ({early} at the episode end)",
                     f">= {PREPARE_TARGET * 100:.0f} %", m > 0 and rate >= PREPARE_TARGET))
        shoot = sum(o.extra for o in hit) / m if m else math.nan
        rows.append(("  ... and no faster than shoot.speed_max", f"{shoot * 100:.1f} %", "", None))
    rows.append((f"  wall time per {task} episode", f"{wall / max(n, 1):.1f} s", "", None))
    return rows


def _print(rows: list[Row], title: str) -> None:
    w = max(len(r[0]) for r in rows) + 2
    v = max(len(r[1]) for r in rows) + 2
    print(f"\n{title}")
    print(f"{'figure':<{w}}{'measured':<{v}}target")
    for name, val, target, met in rows:
        tick = "" if met is None else ("  ok" if met else "  MISSED")
        print(f"{name:<{w}}{val:<{v}}{target}{tick}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="30 shots, 30 defend and 30 prepare episodes")
    parser.add_argument("--shots", type=int, default=500, help="hit-task shots (default 500)")
    parser.add_argument("--defend", type=int, default=500, help="defend episodes (default 500)")
    parser.add_argument("--prepare", type=int, default=500, help="prepare episodes (default 500)")
    parser.add_argument("--seed", type=int, default=5000, help="first seed of each task (held out)")
    parser.add_argument("--workers", type=int, default=1, help="processes (default 1)")
    # "external" is left out: nobody here would command the far robot
    parser.add_argument("--opponent", choices=("task", *(o for o in OPPONENTS if o != "external")),
                        default="task",
                        help="far robot in the hit episodes (default task: the hit task's own "
                             "figure eight); parked: held beside its goal, an empty goal, which "
                             "is what P(goal) predicts; home: standing in front of its goal")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    hit_opponent = None if args.opponent == "task" else args.opponent
    if args.quick:
        args.shots, args.defend, args.prepare = 30, 30, 30
    from tqdm import tqdm

    rows: list[Row] = []
    print(f"contact_sim: {args.shots} shots, {args.defend} defend, {args.prepare} prepare episodes, "
          f"seeds from {args.seed}, {args.workers} worker(s), far robot in the hit episodes: "
          f"{args.opponent}; params as on disk")
    if args.shots > 0:
        t0 = time.perf_counter()
        bar = tqdm(total=args.shots, desc="hit shots", unit="shot", disable=args.no_progress)
        recs: list[EpisodeRecord] = []
        seeds = range(args.seed, args.seed + MAX_HIT_EPISODES_PER_SHOT * args.shots)
        for rec in run_task("hit", seeds, args.workers, opponent=hit_opponent,
                            enough=lambda done: sum(len(r.shots) for r in done) >= args.shots):
            recs.append(rec)
            bar.update(min(len(rec.shots), max(args.shots - bar.n, 0)))
        bar.close()
        hit_rows = _hit_rows(recs, time.perf_counter() - t0)
        shots = sum(len(r.shots) for r in recs)
        hit_rows.insert(1, ("shots fired by the full stack", str(shots), f">= {args.shots}", shots >= args.shots))
        _print(hit_rows, f"hit (in sim, seeds {args.seed}..{args.seed + len(recs) - 1})")
        rows += hit_rows
    for task, n in (("defend", args.defend), ("prepare", args.prepare)):
        if n <= 0:
            continue
        t0 = time.perf_counter()
        recs = list(tqdm(run_task(task, range(args.seed, args.seed + n), args.workers), total=n,
                         desc=task, unit="ep", disable=args.no_progress))
        task_rows = _contact_rows(task, recs, time.perf_counter() - t0)
        _print(task_rows, f"{task} (in sim, seeds {args.seed}..{args.seed + n - 1})")
        rows += task_rows
    judged = [r[3] for r in rows if r[3] is not None]
    print("\nTiming is wall time on a shared machine.")
    print(f"targets: {sum(bool(j) for j in judged)}/{len(judged)} met")
    return 0


if __name__ == "__main__":
    sys.exit(main())
