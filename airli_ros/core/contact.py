"""Contact planning: where, when and how the mallet meets the puck (shoot / defend / prepare).

Every planner answers ``plan(puck_belief, robot_state, t) -> ContactPlan`` in our base
frame: the contact time (absolute, the caller's clock), the mallet centre and velocity
at the contact, the predicted puck position there, the contact angle, and for shots
P(goal) and E[speed at the goal line]. The puck path comes from the puck model's
noise-free simulation of the belief mean; the post-contact puck (mean and covariance)
from the model's mallet mode. A planner keeps its previous contact time while it is
at least ``commit_min`` ahead, so the contact does not recede tick after tick.

* **Shoot**: the contact time is the first on the predicted path, within
  ``[t_min, t_max]`` from now (``t_max_resting`` for a resting puck), at which the puck
  is inside the hit region and the mallet can get there in time (with ``reach_accel``:
  also reach the contact state time-optimally, else a later contact); with
  ``quality_margin`` a new contact is moreover no earlier than the first whose predicted
  P(goal) is within the margin of the window's best; the angle comes from :class:`ShootingPlanner`
  (energy model) and the mallet speed from the speed bound, scaled (``posture_speed``)
  by what the arm's present configuration gives against the map's striking posture;
  the run-up's acceleration is scaled by the same ratio.
* **Defend**: candidates are intercept times on the path in our half x contact
  normals facing the incoming puck x mallet velocities (a polar grid); each is scored
  on the mallet mode's post-contact puck: vx near a small positive target, small vy,
  a penalty on the probability of vx < -vx_tolerance (toward our goal) and on a rest
  position (free slide of the mean) outside our half's middle band, and a cost
  ``w_unreached`` on a contact state (position and the retreating velocity that
  absorbs the puck) the mallet cannot reach time-optimally at ``reach_accel`` (scaled,
  ``posture_reach``, by what the arm's present configuration gives): met with the
  mallet still coming forward, the puck rebounds toward the opponent.
* **Prepare**: candidates (contact times x contact angles x mallet speeds along the
  normal) are scored by where the post-contact puck comes to rest (:class:`RestSlide`:
  free slide with rim bounces, at a few speed factors) against the task's box, with a
  failure cost for a slide into a goal, past the centre line or back into the stopped
  mallet; a heuristic target velocity (toward the hit-region centre, banked off the
  near side rim or our end rim) centres the local angles and adds a small pull. A puck
  already coming to rest in the box is left alone; a contact whose straight approach
  runs through the puck is reached by first walking the mallet around the puck.

Bad input (invalid or stale belief, NaN, a puck off the table), an unreachable puck or
no feasible candidate give ``valid=False`` with a reason; no plan ever carries NaN or
puts the mallet outside the allowed box (rims minus the mallet radius and the EE
bounds). Nothing here raises after construction.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from airli_ros.core.errors import ConfigError
from airli_ros.core.geometry import RobotParams, TableGeometry, load_robot, load_table
from airli_ros.core.modes import Mode
from airli_ros.core.opponent_model import OpponentParams, OpponentTracker, blocking_energy
from airli_ros.core.params import load_section, param
from airli_ros.core.puck_dynamics import MalletState, PuckModel
from airli_ros.core.shooting import (
    MalletBox,
    ShootingPlanner,
    SpeedBound,
    contact_mallet_state,
    mallet_contact_batch,
)
from airli_ros.core.speed_map import weighted_speed

if TYPE_CHECKING:
    from airli_ros.core.kinematics import IiwaKinematics

__all__ = [
    "CommonContactParams",
    "ShootContactParams",
    "DefendParams",
    "PrepareParams",
    "ContactParams",
    "load_contact_params",
    "PuckBelief",
    "ContactPlan",
    "ContactPlanner",
    "ShootContactPlanner",
    "DefendPlanner",
    "PreparePlanner",
    "ModalContactPlanner",
    "prepare_target_velocity",
    "RestSlide",
    "min_time_double_integrator",
]


# ----------------------------------------------------------------------------- params


@dataclass(frozen=True)
class CommonContactParams:
    """Shared by all contact planners (``contact.yaml: common``)."""

    stale_timeout: float = param(0.1, unit="s", lo=0.001, hi=5.0, doc="belief older than this: no plan")
    max_position_std: float = param(0.05, unit="m", lo=1e-4, hi=1.0, doc="belief position std above this: no plan")
    path_dt: float = param(0.02, unit="s", lo=0.001, hi=0.2, doc="puck path prediction step")
    reach_speed: float = param(1.5, unit="m/s", lo=0.05, hi=10.0, doc="mean mallet speed for 'reachable in time'")
    reach_slack: float = param(0.02, unit="m", lo=0.0, hi=1.0, doc="distance reachable at once")
    commit_min: float = param(0.04, unit="s", lo=0.0, hi=1.0,
                              doc="keep the previous contact time while it is at least this far ahead")
    mallet_margin: float = param(0.005, unit="m", lo=0.0, hi=0.2, doc="kept inside the mallet box")
    lock_time: float = param(0.12, unit="s", lo=0.0, hi=1.0,
                             doc="a valid plan whose contact is closer than this is held unchanged")
    lock_tolerance: float = param(0.02, unit="m", lo=0.0, hi=0.5,
                                  doc="... while the puck still arrives within this of the planned point")
    follow_through: float = param(0.04, unit="s", lo=0.0, hi=0.5,
                                  doc="... and for this long after the contact time")


@dataclass(frozen=True)
class ShootContactParams:
    """Shot contact time (``contact.yaml: shoot``)."""

    t_min: float = param(0.25, unit="s", lo=0.0, hi=5.0, doc="earliest contact, from now")
    t_max: float = param(1.0, unit="s", lo=0.0, hi=5.0, doc="latest contact, from now")
    x_min: float = param(0.70, unit="m", lo=0.0, hi=3.0, doc="hit region (puck centre), base frame")
    x_max: float = param(1.40, unit="m", lo=0.0, hi=3.0)
    y_abs_max: float = param(0.42, unit="m", lo=0.0, hi=1.0)
    speed_max: float = param(0.8, unit="m/s", lo=0.0, hi=10.0, doc="puck faster than this is not shot")
    speed_fraction: float = param(1.0, unit="-", lo=0.1, hi=1.0,
                                  doc="mallet speed at the contact, fraction of the speed bound")
    reach_accel: float = param(
        0.0, unit="m/s^2", lo=0.0, hi=100.0,
        doc="> 0: the shot's contact state must be reachable time-optimally with this "
            "acceleration from the mallet's state; an earlier contact that is not waits for a "
            "later one (0: off)")
    reach_time_fraction: float = param(0.8, unit="-", lo=0.1, hi=1.0,
                                       doc="... within this fraction of the time left")
    posture_speed: bool = param(
        False, doc="scale the shot's mallet speed by the speed the arm's present configuration "
                   "gives at the mallet against the speed map's configuration there (below 1 "
                   "until the arm is in its striking posture); the run-up's reach_accel is "
                   "scaled by the same ratio")
    t_max_resting: float = param(
        0.0, unit="s", lo=0.0, hi=5.0,
        doc="> t_max: latest contact for a puck slower than resting_speed (a resting puck has "
            "no hurry; its run-up may need more than t_max)")
    resting_speed: float = param(0.05, unit="m/s", lo=0.0, hi=1.0, doc="... see t_max_resting")
    quality_margin: float = param(
        -1.0, unit="-", lo=-1.0, hi=1.0,
        doc=">= 0: a new contact (none committed) is the first whose predicted P(goal) of the "
            "best shot (the energy model's quality head) is within this of the window's "
            "best (a deep puck coming closer is shot closer, where the aim is better); "
            "< 0: the first feasible contact")

    def validate(self) -> None:
        if self.t_max <= self.t_min or self.x_max <= self.x_min:
            raise ConfigError("contact.yaml: shoot.t_max > t_min and x_max > x_min are required")


@dataclass(frozen=True)
class DefendParams:
    """Defend candidates and score (``contact.yaml: defend``)."""

    t_min: float = param(0.1, unit="s", lo=0.0, hi=5.0)
    t_max: float = param(1.0, unit="s", lo=0.0, hi=5.0)
    x_min: float = param(0.64, unit="m", lo=0.0, hi=3.0, doc="intercept zone (puck centre x), our half")
    x_max: float = param(1.35, unit="m", lo=0.0, hi=3.0)
    n_times: int = param(8, lo=1, hi=200, doc="intercept times sampled on the path")
    n_normals: int = param(7, lo=1, hi=200, doc="contact normals around the incoming direction")
    normal_spread: float = param(0.6, unit="rad", lo=0.0, hi=1.5, doc="+- range of the normals")
    n_speeds: int = param(6, lo=1, hi=100, doc="mallet speeds in (0, speed_max] (0 is added)")
    n_directions: int = param(12, lo=1, hi=360, doc="mallet velocity directions")
    speed_max: float = param(1.2, unit="m/s", lo=0.0, hi=5.0)
    vx_target: float = param(0.1, unit="m/s", lo=-1.0, hi=1.0, doc="post-contact vx aimed at")
    vx_tolerance: float = param(0.05, unit="m/s", lo=0.0, hi=1.0, doc="vx below -this counts as toward our goal")
    w_vx: float = param(1.0, unit="s^2/m^2", lo=0.0, hi=1e4)
    w_vy: float = param(0.3, unit="s^2/m^2", lo=0.0, hi=1e4)
    w_toward: float = param(2.0, unit="-", lo=0.0, hi=1e4, doc="weight of P(vx < -vx_tolerance)")
    vx_max: float = param(0.3, unit="m/s", lo=0.0, hi=5.0, doc="post-contact vx above this is too fast")
    w_fast: float = param(0.0, unit="-", lo=0.0, hi=1e4, doc="weight of P(vx > vx_max)")
    w_effort: float = param(0.01, unit="s^2/m^2", lo=0.0, hi=1e4, doc="weight of the mallet speed^2")
    w_late: float = param(0.05, unit="1/s", lo=0.0, hi=1e4, doc="cost per second of waiting for the intercept")
    rest_x_min: float = param(0.75, unit="m", lo=0.0, hi=3.0, doc="where the puck should come to rest: x from ...")
    rest_x_max: float = param(1.30, unit="m", lo=0.0, hi=3.0, doc="... to this (our half)")
    rest_time: float = param(4.0, unit="s", lo=0.1, hi=30.0, doc="slide time for the rest position (free mode)")
    w_rest: float = param(20.0, unit="1/m^2", lo=0.0, hi=1e6, doc="weight of the rest x outside its range, squared")
    n_refine: int = param(5, lo=1, hi=50, doc="refinement grid per velocity component (odd)")
    path_dt: float = param(0.02, unit="s", lo=0.001, hi=0.2, doc="puck path step of this planner")
    reach_accel: float = param(0.0, unit="m/s^2", lo=0.0, hi=100.0,
                               doc="> 0: a defend contact state not reachable with this acceleration "
                                   "(time-optimal per axis from the mallet's state) costs w_unreached more; "
                                   "0: off")
    reach_time_fraction: float = param(0.8, unit="-", lo=0.1, hi=1.0,
                                       doc="... within this fraction of the time left")
    w_unreached: float = param(10.0, unit="-", lo=0.0, hi=1e6,
                               doc="cost of a contact state the mallet reaches only in position in time")
    posture_reach: bool = param(
        False, doc="scale reach_accel by the speed the arm's present configuration gives at the "
                   "mallet against the speed map's configuration there (mean along x and y)")

    def validate(self) -> None:
        if self.t_max <= self.t_min or self.x_max <= self.x_min or self.rest_x_max <= self.rest_x_min:
            raise ConfigError("contact.yaml: defend.t_max > t_min, x_max > x_min and "
                              "rest_x_max > rest_x_min are required")


@dataclass(frozen=True)
class PrepareParams:
    """Prepare target and candidates (``contact.yaml: prepare``)."""

    t_min: float = param(0.25, unit="s", lo=0.0, hi=5.0)
    t_max: float = param(1.0, unit="s", lo=0.0, hi=5.0)
    target_x: float = param(1.05, unit="m", lo=0.0, hi=3.0, doc="where the puck should come to rest (hit-region centre)")
    target_y: float = param(0.0, unit="m", lo=-1.0, hi=1.0)
    bank_y_min: float = param(0.25, unit="m", lo=0.0, hi=1.0, doc="|y| above which the puck is banked off the near rim")
    end_bank_x_max: float = param(0.66, unit="m", lo=0.0, hi=3.0,
                                  doc="x below which the mallet cannot get behind the puck: bank off our end rim")
    end_bank_y_min: float = param(0.20, unit="m", lo=0.0, hi=1.0,
                                  doc="... only with |y| above this (the bounce must miss our goal mouth)")
    n_times: int = param(5, lo=1, hi=100, doc="contact times spread over the window")
    w_late: float = param(0.1, unit="m^2/s^3", lo=0.0, hi=100.0, doc="cost per second of waiting for the contact")
    speed_gain: float = param(0.7, unit="1/s", lo=0.0, hi=10.0, doc="target speed per metre of path to the target")
    speed_min: float = param(0.25, unit="m/s", lo=0.0, hi=5.0)
    speed_max: float = param(1.2, unit="m/s", lo=0.0, hi=5.0)
    n_angles: int = param(36, lo=1, hi=720, doc="contact angles over the full circle")
    n_local: int = param(15, lo=0, hi=720, doc="extra angles around the target direction")
    local_spread: float = param(0.6, unit="rad", lo=0.0, hi=3.2)
    n_speeds: int = param(10, lo=1, hi=200,
                          doc="mallet speeds along the normal, geometric in [mallet_speed_min, mallet_speed_max]")
    mallet_speed_min: float = param(0.06, unit="m/s", lo=0.001, hi=5.0)
    mallet_speed_max: float = param(1.5, unit="m/s", lo=0.0, hi=5.0)
    w_var: float = param(1.0, unit="-", lo=0.0, hi=100.0, doc="weight of the post-contact velocity variance")
    w_vel: float = param(0.1, unit="s^2/m^2", lo=0.0, hi=100.0,
                         doc="weight of the squared error against the heuristic target velocity")
    hold_x_min: float = param(0.73, unit="m", lo=0.0, hi=3.0,
                              doc="a puck whose predicted rest lies in this box is left alone: x from ...")
    hold_x_max: float = param(1.29, unit="m", lo=0.0, hi=3.0, doc="... to this ...")
    hold_y_abs_max: float = param(0.37, unit="m", lo=0.0, hi=1.0, doc="... and |y| up to this")
    aim_x_min: float = param(0.80, unit="m", lo=0.0, hi=3.0, doc="box the predicted rest is aimed into: x from ...")
    aim_x_max: float = param(1.22, unit="m", lo=0.0, hi=3.0, doc="... to this ...")
    aim_y_abs_max: float = param(0.30, unit="m", lo=0.0, hi=1.0, doc="... and |y| up to this")
    w_rest: float = param(50.0, unit="1/m^2", lo=0.0, hi=1e6,
                          doc="weight of the rest's squared distance outside the aim box")
    w_target: float = param(1.0, unit="1/m^2", lo=0.0, hi=1e6,
                            doc="weight of the rest's squared distance to the target")
    w_fail: float = param(10.0, unit="-", lo=0.0, hi=1e6,
                          doc="cost of a slide into a goal, into the opponent half or back into the mallet")
    rest_speed_scales: tuple[float, ...] = param((0.75, 1.0, 1.25), unit="-", lo=0.1, hi=3.0,
                                                 doc="post-contact speed factors the rest cost is averaged over "
                                                     "(the executed push is not exact)")
    max_bounces: int = param(3, lo=0, hi=10, doc="rim bounces followed in the slide to rest")
    approach_cos_min: float = param(0.2, unit="-", lo=-1.0, hi=1.0,
                                    doc="cosine between the straight approach to the contact point and the "
                                        "contact normal, at least (below: the mallet would run into the puck)")
    mallet_x_max: float = param(1.43, unit="m", lo=0.0, hi=3.0,
                                doc="contact mallet x at most (the mallet MPC's reach, control.yaml mpc.x_max, "
                                    "less its bound margin)")
    stage_gain: float = param(0.3, unit="-", lo=0.0, hi=1e6,
                              doc="a contact behind the puck (approach blocked) this much cheaper than the best "
                                  "clear one: the mallet walks around the puck to it first")
    stage_clearance: float = param(0.05, unit="m", lo=0.0, hi=0.5,
                                   doc="walking around: kept this far outside the contact circle")
    stage_step: float = param(1.2, unit="rad", lo=0.1, hi=1.6, doc="walking around: angle gained per plan, at most")
    stage_speed: float = param(0.8, unit="m/s", lo=0.05, hi=5.0, doc="walking around: mean mallet speed")
    path_dt: float = param(0.02, unit="s", lo=0.001, hi=0.2, doc="puck path step of this planner")
    own_slide_wins: bool = param(True, doc="no push when the puck's own slide to rest costs no more than "
                                           "the best push (a pull pushes anyway)")

    def validate(self) -> None:
        if self.t_max <= self.t_min or self.speed_max < self.speed_min:
            raise ConfigError("contact.yaml: prepare.t_max > t_min and speed_max >= speed_min are required")
        if self.mallet_speed_max <= self.mallet_speed_min:
            raise ConfigError("contact.yaml: prepare.mallet_speed_max > mallet_speed_min is required")
        if self.hold_x_max <= self.hold_x_min or self.aim_x_max <= self.aim_x_min:
            raise ConfigError("contact.yaml: prepare.hold_x_max > hold_x_min and aim_x_max > aim_x_min are required")
        if not self.rest_speed_scales:
            raise ConfigError("contact.yaml: prepare.rest_speed_scales needs at least one factor")


@dataclass(frozen=True)
class PullParams:
    """A deep puck that stays deep is pushed toward the hit-region centre before the shot
    (``contact.yaml: pull``): from there the shot is faster than the speed map allows deep."""

    enabled: bool = param(False, doc="SHOOT plans a pull (the prepare planner with the boxes below) first")
    x_min: float = param(1.18, unit="m", lo=0.0, hi=3.0, doc="puck x above this ...")
    vx_min: float = param(-0.1, unit="m/s", lo=-5.0, hi=5.0,
                          doc="... with vx above this (not coming our way on its own) ...")
    speed_max: float = param(0.5, unit="m/s", lo=0.0, hi=5.0, doc="... and slower than this ...")
    y_abs_max: float = param(0.3, unit="m", lo=0.0, hi=1.0,
                             doc="... with |y| up to this is pulled (nearer a side rim the mallet cannot "
                                 "walk round the puck without touching it)")
    hysteresis: float = param(0.05, unit="m or m/s", lo=0.0, hi=1.0,
                              doc="added to the four bounds while a pull is on")
    target_x: float = param(1.0, unit="m", lo=0.0, hi=3.0, doc="where the pulled puck should come to rest")
    target_y: float = param(0.0, unit="m", lo=-1.0, hi=1.0)
    aim_x_min: float = param(0.88, unit="m", lo=0.0, hi=3.0, doc="box the pulled puck's rest is aimed into")
    aim_x_max: float = param(1.12, unit="m", lo=0.0, hi=3.0)
    aim_y_abs_max: float = param(0.25, unit="m", lo=0.0, hi=1.0)
    no_shot_s: float = param(0.3, unit="s", lo=0.0, hi=10.0,
                             doc="a SHOOT puck with no shot this long while it slides toward our end ...")
    no_shot_vx_max: float = param(-0.05, unit="m/s", lo=-5.0, hi=5.0,
                                  doc="... at vx below this is pulled too (pushed back toward the centre)")

    def validate(self) -> None:
        if self.aim_x_max <= self.aim_x_min:
            raise ConfigError("contact.yaml: pull.aim_x_max > aim_x_min is required")

    def prepare_params(self, prepare: PrepareParams) -> PrepareParams:
        """The prepare planner's settings for a pull: its target and boxes (a puck that
        rests in the aim box is left alone)."""
        return replace(
            prepare, target_x=self.target_x, target_y=self.target_y,
            aim_x_min=self.aim_x_min, aim_x_max=self.aim_x_max, aim_y_abs_max=self.aim_y_abs_max,
            hold_x_min=self.aim_x_min, hold_x_max=self.aim_x_max, hold_y_abs_max=self.aim_y_abs_max,
            own_slide_wins=False)


@dataclass(frozen=True)
class ContactParams:
    """Everything in ``params/contact.yaml``."""

    common: CommonContactParams = field(default_factory=CommonContactParams)
    shoot: ShootContactParams = field(default_factory=ShootContactParams)
    defend: DefendParams = field(default_factory=DefendParams)
    prepare: PrepareParams = field(default_factory=PrepareParams)
    pull: PullParams = field(default_factory=PullParams)
    opponent: OpponentParams = field(default_factory=OpponentParams)


def load_contact_params(path: str | Path = "contact") -> ContactParams:
    """Load :class:`ContactParams` from params/contact.yaml (or a given file)."""
    return load_section(ContactParams, path)


# ----------------------------------------------------------------------------- types


class PuckBelief(Protocol):
    """What the planners read from the estimator's belief (``puck_ekf.Belief`` fits)."""

    t: float
    mean: np.ndarray
    cov: np.ndarray
    valid: bool


@dataclass(frozen=True)
class ContactPlan:
    """A planned contact, base frame (all numbers finite, also when not valid).

    Attributes:
        mode: the behaviour mode this plan is for.
        valid: False: no feasible contact (go home); ``reason`` says why.
        t_contact: [s] absolute contact time (the caller's clock; ``t`` when invalid).
        mallet_pos: (2,) [m] mallet centre at the contact.
        mallet_vel: (2,) [m/s] mallet velocity at the contact.
        puck_pos: (2,) [m] predicted puck centre at the contact.
        angle: [rad] contact normal angle (mallet -> puck).
        p_goal: predicted probability of scoring (shots; 0 otherwise).
        expected_speed: [m/s] expected puck speed at the goal line (shots; 0 otherwise).
        puck_vel_after: (2,) [m/s] predicted post-contact puck velocity (mean).
        score: the planner's cost of the chosen candidate (lower is better; 0 if none).
        reason: why this plan (or why none).
    """

    mode: Mode
    valid: bool
    t_contact: float
    mallet_pos: np.ndarray
    mallet_vel: np.ndarray
    puck_pos: np.ndarray
    angle: float
    p_goal: float
    expected_speed: float
    puck_vel_after: np.ndarray
    score: float
    reason: str

    @classmethod
    def invalid(cls, mode: Mode, t: float, reason: str, mallet_pos: np.ndarray | None = None) -> ContactPlan:
        """A no-plan answer: finite zeros, the mallet where it is (or at the origin)."""
        t = float(t) if math.isfinite(t) else 0.0
        pos = np.zeros(2)
        if mallet_pos is not None:
            p = np.asarray(mallet_pos, dtype=float).reshape(-1)[:2]
            if p.size == 2 and np.all(np.isfinite(p)):
                pos = p.copy()
        return cls(mode=mode, valid=False, t_contact=t, mallet_pos=pos, mallet_vel=np.zeros(2),
                   puck_pos=np.zeros(2), angle=0.0, p_goal=0.0, expected_speed=0.0,
                   puck_vel_after=np.zeros(2), score=0.0, reason=reason)


class ContactPlanner(Protocol):
    """The seam every contact planner offers."""

    def plan(self, puck_belief: PuckBelief, robot_state: MalletState, t: float) -> ContactPlan: ...


# ----------------------------------------------------------------------------- shared


def min_time_double_integrator(x0: float | np.ndarray, v0: float | np.ndarray, x1: np.ndarray,
                               v1: np.ndarray, a_max: float) -> np.ndarray:
    """Shortest time [s] from (x0, v0) to (x1, v1) of x'' = u, |u| <= a_max (bang-bang).

    Two profiles reach the end state: full acceleration then full braking (peak speed
    ``vp``, ``vp^2 = (v0^2 + v1^2) / 2 + a d``) or the reverse (``vm^2 = (v0^2 + v1^2) / 2
    - a d``); each is valid when its peak is beyond both end speeds, and the faster
    valid one is the answer. Elementwise over arrays; ``inf`` when ``a_max`` is 0.
    """
    x1 = np.asarray(x1, dtype=float)
    v1 = np.asarray(v1, dtype=float)
    if a_max <= 0.0:
        return np.full(np.broadcast(x1, v1).shape, np.inf)
    d = x1 - x0
    mean_sq = 0.5 * (np.asarray(v0, dtype=float) ** 2 + v1**2)
    sq_up = mean_sq + a_max * d
    sq_down = mean_sq - a_max * d
    vp = np.sqrt(np.maximum(sq_up, 0.0))
    vm = -np.sqrt(np.maximum(sq_down, 0.0))
    t_up = np.where((sq_up >= 0.0) & (vp >= np.maximum(v0, v1) - 1e-9), (2.0 * vp - v0 - v1) / a_max, np.inf)
    t_down = np.where((sq_down >= 0.0) & (vm <= np.minimum(v0, v1) + 1e-9),
                      (v0 + v1 - 2.0 * vm) / a_max, np.inf)
    return np.minimum(t_up, t_down)


@dataclass(frozen=True)
class _Path:
    """Predicted puck path from the belief (mean), times absolute."""

    t: np.ndarray      # (K,)
    states: np.ndarray  # (K, 4)


class _Base:
    """Belief checks, the puck path and reachability shared by the planners."""

    mode: Mode = Mode.HOME
    holds: bool = True  # strikes are held in their last lock_time (pushes are replanned)

    def __init__(self, model: PuckModel, speed: SpeedBound, common: CommonContactParams,
                 table: TableGeometry, robot: RobotParams,
                 kinematics: IiwaKinematics | None = None) -> None:
        self.model = model
        self.speed = speed
        self.common = common
        self.table = table
        self.kinematics = kinematics
        self._posture_jacobians: tuple[MalletState, np.ndarray, np.ndarray] | None = None
        self.box = MalletBox.from_facts(table, robot, common.mallet_margin)
        self.r_contact = table.puck_radius + table.mallet_radius
        x_lim, y_lim = table.puck_bounds_table()
        self._puck_x = (table.base_offset_x - x_lim, table.base_offset_x + x_lim)
        self._puck_y = y_lim
        self._previous: ContactPlan | None = None
        self.path_dt = common.path_dt

    def reset(self) -> None:
        """Forget the previous plan (contact-time commitment)."""
        self._previous = None

    def plan(self, puck_belief: PuckBelief, robot_state: MalletState, t: float) -> ContactPlan:
        """See the module docstring; never raises."""
        try:
            plan = self._held_plan(puck_belief, robot_state, t)
            if plan is None:
                plan = self._plan(puck_belief, robot_state, t)
        except Exception as exc:  # noqa: BLE001 - the control loop must not raise
            plan = ContactPlan.invalid(self.mode, t, f"internal error: {type(exc).__name__}: {exc}")
        plan = self._finite_plan(plan)
        self._previous = plan if plan.valid else None
        return plan

    def _plan(self, belief: PuckBelief, mallet: MalletState, t: float) -> ContactPlan:  # pragma: no cover
        raise NotImplementedError

    def _held_plan(self, belief: PuckBelief, mallet: MalletState, t: float) -> ContactPlan | None:
        """The previous plan, unchanged, in the last ``lock_time`` before its contact.

        Replanning in the last ticks moves the contact time or point while the mallet is
        already accelerating into it; the strike is held instead, as long as the puck
        (belief mean, straight slide) still arrives within ``lock_tolerance`` of the
        planned point, and for ``follow_through`` after the contact time.
        """
        prev = self._previous
        c = self.common
        if prev is None or not prev.valid or not self.holds:
            return None
        to_go = prev.t_contact - t
        if not -c.follow_through <= to_go < c.lock_time or self._check(belief, mallet, t):
            return None
        held = prev.reason if prev.reason.startswith("held: ") else f"held: {prev.reason}"
        if to_go < 0.0:
            return replace(prev, reason=held)
        mean = np.asarray(belief.mean, dtype=float).reshape(4)
        arrival = mean[:2] + mean[2:] * (prev.t_contact - float(belief.t))
        shift = arrival - prev.puck_pos
        if float(np.linalg.norm(shift)) > c.lock_tolerance:
            return None
        # same time, normal and velocity; the point follows the latest puck prediction
        mallet_pos = prev.mallet_pos + shift
        if not bool(self.box.contains(mallet_pos)):
            return replace(prev, reason=held)
        return replace(prev, mallet_pos=mallet_pos, puck_pos=arrival, reason=held)

    def _check(self, belief: PuckBelief, mallet: MalletState, t: float) -> str:
        """'' when the inputs are usable, else the reason."""
        if not math.isfinite(t):
            return "time not finite"
        try:
            mean = np.asarray(belief.mean, dtype=float).reshape(4)
            cov = np.asarray(belief.cov, dtype=float).reshape(4, 4)
            bt = float(belief.t)
        except (AttributeError, TypeError, ValueError):
            return "puck belief malformed"
        if not bool(belief.valid):
            return "puck belief not valid"
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov)) and math.isfinite(bt)):
            return "puck belief not finite"
        if t - bt > self.common.stale_timeout:
            return f"puck belief stale by {t - bt:.3f} s"
        if not (self._puck_x[0] - 0.01 <= mean[0] <= self._puck_x[1] + 0.01 and abs(mean[1]) <= self._puck_y + 0.01):
            return f"puck off the table at ({mean[0]:.2f}, {mean[1]:.2f})"
        std = math.sqrt(max(0.0, float(max(cov[0, 0], cov[1, 1]))))
        if std > self.common.max_position_std:
            return f"puck position too uncertain (std {std:.3f} m)"
        p = np.asarray(getattr(mallet, "pos", np.full(2, np.nan)), dtype=float).reshape(-1)
        if p.size != 2 or not np.all(np.isfinite(p)):
            return "mallet state not finite"
        return ""

    def _path(self, belief: PuckBelief, t_end: float, t_extra: float | None = None) -> _Path:
        """Mean path from the belief to ``t_end``; ``t_extra`` (absolute) is added exactly."""
        mean = np.asarray(belief.mean, dtype=float).reshape(4)
        cov = np.asarray(belief.cov, dtype=float).reshape(4, 4)
        t0 = float(belief.t)
        horizon = max(t_end - t0, self.path_dt)
        times, states = self._mean_path(mean, cov, horizon)
        times = t0 + times
        if t_extra is not None and t0 < t_extra < times[-1] and np.min(np.abs(times - t_extra)) > 1e-9:
            # one short step from the sample before t_extra (the path is Markov in the mean)
            k = int(np.searchsorted(times, t_extra))
            te, se = self._mean_path(states[k - 1], cov, t_extra - times[k - 1])
            times = np.insert(times, k, times[k - 1] + float(te[-1]))
            states = np.insert(states, k, se[-1], axis=0)
        return _Path(t=times, states=states)

    def _mean_path(self, mean: np.ndarray, cov: np.ndarray, horizon: float) -> tuple[np.ndarray, np.ndarray]:
        """(times from the belief (K,), mean states (K, 4)): the model's noise-free simulation
        where it has one (cheaper: no covariance), its mean rollout otherwise."""
        dt = self.path_dt
        step = getattr(self.model, "step", None)
        simulate = getattr(self.model, "simulate", None)
        if callable(step) and callable(simulate):
            # step by step: a step that cannot touch a rim is one cached linear map
            # (the model's scalar fast path), the others are resolved like simulate's
            n = max(1, math.ceil(horizon / dt - 1e-9))
            h = horizon / n
            out = np.empty((n + 1, 4))
            out[0] = mean
            zero = np.zeros((4, 4))
            for k in range(n):
                out[k + 1] = step(out[k], zero, h).mean
            return h * np.arange(n + 1), out
        if callable(simulate):
            n = max(1, math.ceil(horizon / dt - 1e-9))
            h = horizon / n
            traj, _ = simulate(mean[None], steps=n, dt=h, rng=None)
            return h * np.arange(n + 1), np.asarray(traj[0])
        r = self.model.rollout(mean, cov, horizon=horizon, dt=dt)
        return np.asarray(r.t), np.asarray(r.mean)

    def _committed_time(self, t: float) -> float | None:
        """The previous plan's contact time while it is at least ``commit_min`` ahead."""
        prev = self._previous
        if prev is not None and prev.valid and prev.t_contact - t >= self.common.commit_min:
            return float(prev.t_contact)
        return None

    def _reachable(self, mallet_now: np.ndarray, targets: np.ndarray, dt_ahead: np.ndarray) -> np.ndarray:
        """Contact points the mallet can get to in time: within ``reach_speed`` on average.
        (The planners' time-optimal rules for the contact state use :meth:`_time_needed`.)"""
        c = self.common
        d = np.linalg.norm(targets - mallet_now[None], axis=-1)
        return d <= c.reach_speed * dt_ahead + c.reach_slack

    @staticmethod
    def _time_needed(mallet_now: np.ndarray, mallet_vel: np.ndarray | None, targets: np.ndarray,
                     target_vel: np.ndarray, a_max: float) -> np.ndarray:
        """Time-optimal move [s] from the mallet's state to each contact state (n, 2), both axes
        at ``a_max / sqrt(2)`` [m/s^2]."""
        v0 = np.zeros(2) if mallet_vel is None else np.asarray(mallet_vel, dtype=float).reshape(2)
        a_axis = a_max / math.sqrt(2.0)
        return np.maximum(
            min_time_double_integrator(mallet_now[0], v0[0], targets[:, 0], target_vel[:, 0], a_axis),
            min_time_double_integrator(mallet_now[1], v0[1], targets[:, 1], target_vel[:, 1], a_axis))

    def _posture_ratio(self, mallet: MalletState, angles: Sequence[float]) -> float:
        """Speed the arm's present configuration gives at the mallet over the one the speed
        map's configuration there gives, along ``angles`` [rad] (mean; in (0, 1]; 1 when
        unknown: no kinematics, joint positions or map configurations).

        The map holds the arm in its striking posture; an arm still elsewhere (at the start,
        after the move home) is slower, and a contact planned at the map's speeds comes late.
        The two Jacobians are taken once per mallet state (a tick's candidates share them).
        """
        configuration = getattr(self.speed, "configuration", None)
        limit = getattr(self.speed, "dq_limit", None)
        if self.kinematics is None or mallet.q is None or configuration is None or limit is None:
            return 1.0
        cached = self._posture_jacobians
        if cached is None or cached[0] is not mallet:
            kin = self.kinematics
            cached = (mallet, kin.ee_jacobian(configuration(mallet.pos)),
                      kin.ee_jacobian(np.asarray(mallet.q, dtype=float)))
            self._posture_jacobians = cached
        _, j_ref, j_now = cached
        ratios = []
        for a in angles:
            d = np.array([math.cos(a), math.sin(a)])
            ref = weighted_speed(j_ref, d, limit)
            ratios.append(float(np.clip(weighted_speed(j_now, d, limit) / ref, 0.05, 1.0))
                          if ref > 0.0 else 1.0)
        return float(np.mean(ratios))

    def _finite_plan(self, plan: ContactPlan) -> ContactPlan:
        """Last line of defence: a plan with a non-finite number or outside the box is dropped."""
        nums = np.concatenate([plan.mallet_pos, plan.mallet_vel, plan.puck_pos, plan.puck_vel_after,
                               [plan.t_contact, plan.angle, plan.p_goal, plan.expected_speed, plan.score]])
        if plan.valid and not np.all(np.isfinite(nums)):
            return ContactPlan.invalid(self.mode, plan.t_contact if math.isfinite(plan.t_contact) else 0.0,
                                       "internal: non-finite plan dropped")
        if plan.valid and not bool(self.box.contains(plan.mallet_pos)):
            return ContactPlan.invalid(self.mode, plan.t_contact, "internal: plan outside the mallet box dropped")
        return plan


# ----------------------------------------------------------------------------- shoot


class ShootContactPlanner(_Base):
    """SHOOT: contact time from the path, angle from the energy model.

    Args:
        model: puck model (path prediction).
        speed: mallet speed bound (the speed at the contact).
        shooter: the online shooting planner (energy model + sampler).
        params: shot contact-time settings.
        common: shared settings.
        table: table geometry.
        robot: robot facts (EE box).
    """

    mode = Mode.SHOOT

    def __init__(self, model: PuckModel, speed: SpeedBound, shooter: ShootingPlanner,
                 params: ShootContactParams, common: CommonContactParams,
                 table: TableGeometry, robot: RobotParams,
                 opponent: OpponentTracker | None = None,
                 kinematics: IiwaKinematics | None = None) -> None:
        super().__init__(model, speed, common, table, robot, kinematics)
        self.shooter = shooter
        self.params = params
        self.opponent = opponent

    def reset(self) -> None:
        super().reset()
        self.shooter.reset()

    def _blocking(self, puck: np.ndarray, t_contact: float, t: float):  # type: ignore[no-untyped-def]
        """Energy of the opponent's mallet on each shot angle's path (None: not used)."""
        tracker = self.opponent
        if tracker is None or not tracker.params.enabled or tracker.predict(t, t_contact) is None:
            return None
        r = self.r_contact

        def extra(a: np.ndarray) -> np.ndarray:
            pos = puck[None, :2] - r * np.stack([np.cos(a), np.sin(a)], axis=1)
            v = np.asarray(self.speed.max_speed(pos, a), dtype=float).reshape(-1)
            return blocking_energy(a, puck[:2], v, t_contact, t, tracker, self.table)

        return extra

    def _plan(self, belief: PuckBelief, mallet: MalletState, t: float) -> ContactPlan:
        why = self._check(belief, mallet, t)
        if why:
            self.shooter.reset()
            return ContactPlan.invalid(self.mode, t, why)
        p = self.params
        committed = self._committed_time(t)
        t_max = p.t_max
        if p.t_max_resting > t_max and float(np.hypot(*belief.mean[2:4])) < p.resting_speed:
            t_max = p.t_max_resting
        path = self._path(belief, t + t_max, committed)
        s = path.states
        ahead = path.t - t
        speed = np.hypot(s[:, 2], s[:, 3])
        inside = ((s[:, 0] >= p.x_min) & (s[:, 0] <= p.x_max) & (np.abs(s[:, 1]) <= p.y_abs_max)
                  & (speed <= p.speed_max))
        window = (ahead >= p.t_min - 1e-9) & (ahead <= t_max + 1e-9)
        is_committed = np.zeros(ahead.size, dtype=bool)
        if committed is not None:
            is_committed = np.abs(path.t - committed) <= 1e-9
            window |= is_committed
        mallet_now = np.asarray(mallet.pos, dtype=float).reshape(2)
        # the mallet can at least reach the contact circle in time
        reach = (np.linalg.norm(s[:, :2] - mallet_now, axis=1) - self.r_contact
                 <= self.common.reach_speed * np.maximum(ahead, 0.0) + self.common.reach_slack)
        ok = window & inside & reach
        cand = np.concatenate([np.flatnonzero(ok & is_committed), np.flatnonzero(ok & ~is_committed)])
        if cand.size == 0:
            self.shooter.reset()
            if not np.any(window & inside):
                return ContactPlan.invalid(self.mode, t, "puck not in the hit region within the window")
            return ContactPlan.invalid(self.mode, t, "puck unreachable within the window")
        quality = getattr(self.shooter.model, "quality", None)
        if p.quality_margin >= 0.0 and quality is not None and not is_committed[cand[0]]:
            p_goal, _ = quality(s[cand])
            cand = cand[int(np.argmax(p_goal >= p_goal.max() - p.quality_margin)):]
        i = tries = 0
        while i < cand.size and tries < 3:
            k = cand[i]
            i, tries = i + 1, tries + 1
            choice = self.shooter.plan(s[k], self._blocking(s[k], float(path.t[k]), t))
            if not choice.valid:
                continue
            pos, vel = contact_mallet_state(s[k, :2], np.array([choice.angle]), self.speed, self.table)
            vel = p.speed_fraction * vel
            if not bool(self._reachable(mallet_now, pos, np.array([ahead[k]]))[0]):
                continue
            # an arm still off its striking configuration is slower: in speed and in run-up
            ratio = self._posture_ratio(mallet, (float(choice.angle),)) if p.posture_speed else 1.0
            vel = ratio * vel
            if p.reach_accel > 0.0 and not is_committed[k]:  # a committed contact stays
                accel = ratio * p.reach_accel
                need = float(self._time_needed(mallet_now, mallet.vel, pos, vel, accel)[0])
                if need > p.reach_time_fraction * ahead[k]:
                    # too soon for the run-up: try the first later contact with time enough
                    later = np.flatnonzero(p.reach_time_fraction * ahead[cand[i:]] >= need)
                    i = i + int(later[0]) if later.size else cand.size
                    continue
            if not bool(self.box.contains(pos[0])) or not np.linalg.norm(vel[0]) > 0.0:
                continue
            mean, _, touches = mallet_contact_batch(self.model, s[k][None], np.concatenate([pos, vel], axis=1))
            if not touches[0]:
                continue  # the mallet would not close on the puck
            return ContactPlan(
                mode=self.mode, valid=True, t_contact=float(path.t[k]), mallet_pos=pos[0].copy(),
                mallet_vel=vel[0].copy(), puck_pos=s[k, :2].copy(), angle=float(choice.angle),
                p_goal=choice.p_goal, expected_speed=choice.expected_speed,
                puck_vel_after=mean[0, 2:].copy(), score=float(choice.energy),
                reason=f"shot at {ahead[k]:.2f} s, angle {math.degrees(choice.angle):.1f} deg, "
                       f"P(goal) {choice.p_goal:.2f}")
        self.shooter.reset()
        return ContactPlan.invalid(self.mode, t, "no feasible shot angle at a reachable contact")


# ----------------------------------------------------------------------------- defend / prepare


def _angle_wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + math.pi) % (2.0 * math.pi) - math.pi


class _Sampled(_Base):
    """Candidate evaluation shared by defend and prepare."""

    def _evaluate(self, puck: np.ndarray, normals: np.ndarray, mallet_vel: np.ndarray) -> tuple[np.ndarray, ...]:
        """Post-contact puck for candidates: puck (n, 4), normal angles (n,), mallet vel (n, 2).

        Returns:
            (mallet_pos (n, 2), mean (n, 4), cov (n, 4, 4), touches (n,)).
        """
        d = np.stack([np.cos(normals), np.sin(normals)], axis=1)
        pos = puck[:, :2] - self.r_contact * d
        mean, cov, touches = mallet_contact_batch(self.model, puck, np.concatenate([pos, mallet_vel], axis=1))
        return pos, mean, cov, touches

    def _speed_ok(self, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        sp = np.linalg.norm(vel, axis=1)
        ang = np.arctan2(vel[:, 1], vel[:, 0])
        vmax = np.asarray(self.speed.max_speed(pos, ang), dtype=float).reshape(-1)
        return (sp <= vmax + 1e-9) | (sp <= 1e-9)

    def _times(self, path: _Path, t: float, t_min: float, t_max: float, x_min: float, x_max: float,
               n: int, mallet_now: np.ndarray) -> np.ndarray:
        """Up to n path indices inside the window and zone, reachable, evenly spread."""
        ahead = path.t - t
        s = path.states
        zone = (s[:, 0] >= x_min) & (s[:, 0] <= x_max)
        # nothing after the puck first passes below the zone (it got past us)
        below = np.flatnonzero(s[:, 0] < x_min)
        if below.size:
            zone[below[0]:] = False
        ok = (ahead >= t_min - 1e-9) & (ahead <= t_max + 1e-9) & zone
        reach = (np.linalg.norm(s[:, :2] - mallet_now, axis=1) - self.r_contact
                 <= self.common.reach_speed * np.maximum(ahead, 0.0) + self.common.reach_slack)
        idx = np.flatnonzero(ok & reach)
        if idx.size > n:
            idx = idx[np.unique(np.round(np.linspace(0, idx.size - 1, n)).astype(int))]
        committed = self._committed_time(t)
        if committed is not None:
            k = int(np.argmin(np.abs(path.t - committed)))
            if abs(path.t[k] - committed) <= 1e-9 and zone[k] and reach[k] and k not in idx:
                idx = np.concatenate([[k], idx])
        return idx

    def _choose(self, cost: np.ndarray, feasible: np.ndarray) -> int | None:
        c = np.where(feasible & np.isfinite(cost), cost, np.inf)
        if c.size == 0 or not np.isfinite(c.min()):
            return None
        return int(np.argmin(c))


class DefendPlanner(_Sampled):
    """DEFEND: slow the incoming puck in our half (sampled contacts, mallet mode).

    Args:
        model: puck model.
        speed: mallet speed bound.
        params: defend settings.
        common: shared settings.
        table: table geometry.
        robot: robot facts.
    """

    mode = Mode.DEFEND

    def __init__(self, model: PuckModel, speed: SpeedBound, params: DefendParams,
                 common: CommonContactParams, table: TableGeometry, robot: RobotParams,
                 kinematics: IiwaKinematics | None = None) -> None:
        super().__init__(model, speed, common, table, robot, kinematics)
        self.params = params
        self.path_dt = params.path_dt
        sp = np.linspace(0.0, params.speed_max, params.n_speeds + 1)[1:]
        dirs = np.linspace(-math.pi, math.pi, params.n_directions, endpoint=False)
        v = (sp[:, None, None] * np.stack([np.cos(dirs), np.sin(dirs)], axis=-1)[None]).reshape(-1, 2)
        self._vel_grid = np.concatenate([np.zeros((1, 2)), v])
        self._normal_offsets = (np.linspace(-params.normal_spread, params.normal_spread, params.n_normals)
                                if params.n_normals > 1 else np.zeros(1))
        # refinement: +- half a coarse step in the normal and in each velocity component
        dn = params.normal_spread / max(params.n_normals - 1, 1)
        self._normal_fine = np.linspace(-0.5 * dn, 0.5 * dn, 3)
        dv = params.speed_max / params.n_speeds
        g = np.linspace(-0.5 * dv, 0.5 * dv, params.n_refine)
        self._vel_fine = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)
        # rest position of a free slide: x + k vx (the model's free flow over rest_time)
        a_rest, b_rest = model.free_transition(params.rest_time)
        self._rest_gain = float(a_rest[0, 2])
        self._rest_offset = float(b_rest[0])

    def candidate_cost(self, mean: np.ndarray, cov: np.ndarray, mallet_vel: np.ndarray) -> np.ndarray:
        """Score of post-contact pucks (mean (n, 4), cov (n, 4, 4)) for mallet velocities (n, 2)."""
        p = self.params
        vx, vy = mean[:, 2], mean[:, 3]
        x_rest = mean[:, 0] + self._rest_gain * vx + self._rest_offset
        out = np.maximum(p.rest_x_min - x_rest, 0.0) + np.maximum(x_rest - p.rest_x_max, 0.0)
        var_x = np.maximum(cov[:, 2, 2], 0.0)
        var_y = np.maximum(cov[:, 3, 3], 0.0)
        from scipy.special import ndtr

        sd = np.sqrt(var_x) + 1e-9
        p_toward = ndtr(-(vx + p.vx_tolerance) / sd)
        p_fast = ndtr((vx - p.vx_max) / sd)
        return (p.w_vx * ((vx - p.vx_target) ** 2 + var_x) + p.w_vy * (vy**2 + var_y)
                + p.w_toward * p_toward + p.w_fast * p_fast + p.w_effort * np.einsum("ni,ni->n", mallet_vel, mallet_vel)
                + p.w_rest * out**2)

    def _plan(self, belief: PuckBelief, mallet: MalletState, t: float) -> ContactPlan:
        why = self._check(belief, mallet, t)
        if why:
            return ContactPlan.invalid(self.mode, t, why)
        p = self.params
        mallet_now = np.asarray(mallet.pos, dtype=float).reshape(2)
        path = self._path(belief, t + p.t_max, self._committed_time(t))
        idx = self._times(path, t, p.t_min, p.t_max, p.x_min, p.x_max, p.n_times, mallet_now)
        if idx.size == 0:
            return ContactPlan.invalid(self.mode, t, "no reachable intercept in our half within the window")
        s = path.states[idx]
        incoming = np.arctan2(-s[:, 3], -s[:, 2])  # normal mallet -> puck faces the puck's motion
        normals = _angle_wrap(incoming[:, None] + self._normal_offsets[None])  # (nt, nn)
        nt, nn, nv = idx.size, normals.shape[1], self._vel_grid.shape[0]
        k_t = np.repeat(np.arange(nt), nn * nv)
        a = np.repeat(normals.reshape(-1), nv)
        vel = np.tile(self._vel_grid, (nt * nn, 1))
        mallet_vel = np.asarray(mallet.vel, dtype=float).reshape(2)
        # an arm off its striking configuration is slower to get set: along x and y alike
        accel = p.reach_accel * (self._posture_ratio(mallet, (0.0, 0.5 * math.pi))
                                 if p.posture_reach else 1.0)
        best = self._score(path, idx, k_t, a, vel, mallet_now, t, mallet_vel, accel)
        if best is None:
            return ContactPlan.invalid(self.mode, t, "no feasible defend contact")
        # local refinement around the coarse best: finer normals and mallet velocities
        kb, ab, vb = best[0], best[1], best[2]
        a2 = np.repeat(_angle_wrap(ab + self._normal_fine), self._vel_fine.shape[0])
        v2 = np.tile(vb[None] + self._vel_fine, (self._normal_fine.size, 1))
        k2 = np.full(a2.size, kb)
        fine = self._score(path, idx, k2, a2, v2, mallet_now, t, mallet_vel, accel)
        if fine is not None and fine[3] < best[3]:
            best = fine
        kb, ab, vb, cost, pos, after = best
        k = idx[kb]
        return ContactPlan(
            mode=self.mode, valid=True, t_contact=float(path.t[k]), mallet_pos=pos,
            mallet_vel=vb.copy(), puck_pos=path.states[k, :2].copy(), angle=float(ab),
            p_goal=0.0, expected_speed=0.0, puck_vel_after=after, score=float(cost),
            reason=f"defend at {path.t[k] - t:.2f} s, puck after ({after[0]:.2f}, {after[1]:.2f}) m/s")

    def _score(self, path: _Path, idx: np.ndarray, k_t: np.ndarray, a: np.ndarray, vel: np.ndarray,
               mallet_now: np.ndarray, t: float, mallet_vel: np.ndarray, accel: float,
               ) -> tuple[int, float, np.ndarray, float, np.ndarray, np.ndarray] | None:
        """Best feasible candidate: (time slot, normal angle, mallet vel, cost, mallet pos, puck vel
        after); ``accel`` [m/s^2] is the time-optimal reach rule's acceleration."""
        puck = path.states[idx][k_t]
        pos, mean, cov, touches = self._evaluate(puck, a, vel)
        ahead = path.t[idx][k_t] - t
        near = self._reachable(mallet_now, pos, ahead)
        feasible = touches & self.box.contains(pos) & near & self._speed_ok(pos, vel)
        p = self.params
        cost = self.candidate_cost(mean, cov, vel) + p.w_late * ahead
        if p.reach_accel > 0.0:
            # a contact state out of time-optimal reach is met late or with the mallet still
            # coming forward: the puck rebounds instead of being absorbed
            need = self._time_needed(mallet_now, mallet_vel, pos, vel, accel)
            reached = near & (need <= p.reach_time_fraction * ahead)
            cost = cost + p.w_unreached * ~reached
        b = self._choose(cost, feasible)
        if b is None:
            return None
        return int(k_t[b]), float(a[b]), vel[b].copy(), float(cost[b]), pos[b].copy(), mean[b, 2:].copy()


def prepare_target_velocity(puck_pos: np.ndarray, params: PrepareParams, table: TableGeometry) -> np.ndarray:
    """Heuristic post-contact velocity (2,) [m/s] that sends the puck toward the hit-region centre.

    Near a side rim (|y| >= ``bank_y_min``) the aim point is the target mirrored in that
    rim's contact line (one bank); close to our end (x < ``end_bank_x_max``, where the
    mallet cannot get behind the puck) and off the goal mouth (|y| >= ``end_bank_y_min``)
    it is the target mirrored in our end rim's contact line; otherwise the target
    itself. The speed grows with the path length (``speed_gain``), clipped to
    ``[speed_min, speed_max]``.
    """
    p = np.asarray(puck_pos, dtype=float).reshape(2)
    target = np.array([params.target_x, params.target_y])
    if abs(p[1]) >= params.bank_y_min:
        y_line = math.copysign(table.y_rim - table.puck_radius, p[1])
        target = np.array([target[0], 2.0 * y_line - target[1]])
    elif p[0] < params.end_bank_x_max and abs(p[1]) >= params.end_bank_y_min:
        x_line = table.base_offset_x - table.x_rim + table.puck_radius
        target = np.array([2.0 * x_line - target[0], target[1]])
    d = target - p
    dist = float(np.linalg.norm(d))
    if dist < 1e-6:
        return np.zeros(2)
    speed = float(np.clip(params.speed_gain * dist, params.speed_min, params.speed_max))
    return speed * d / dist


class RestSlide:
    """Where pucks come to rest: a straight free slide with rim bounces (vectorised).

    The fitted free mode is a linear decay, the same in every direction, so a puck
    slides on a straight line to ``p + G v`` (``G``: the free flow's velocity-to-position
    gain over a long time) and its velocity falls in proportion to the way left. A
    slide that reaches a rim is cut there and goes on with the wall mode's velocity map
    (the model's ``wall_map`` in the rim frame); a rim inside the goal mouth is a goal.
    Much cheaper than stepping the model (no step size, no covariance), the same
    numbers for this free mode.

    Args:
        model: the puck model (its ``free_transition`` and, where it has one, its wall map).
        table: table geometry (rims, goal mouth).
        max_bounces: rim bounces followed; a slide still going after them is clipped to the table.
        slide_time: [s] the free transition taken as "to rest".
    """

    def __init__(self, model: PuckModel, table: TableGeometry, max_bounces: int, slide_time: float = 60.0) -> None:
        a, b = model.free_transition(slide_time)
        self.gain = np.asarray(a, dtype=float)[:2, 2:].copy()
        self.offset = np.asarray(b, dtype=float)[:2].copy()
        modes = getattr(model, "modes", None)
        wall = (np.asarray(modes.wall_map, dtype=float)[2:, 2:] if modes is not None
                else np.diag([-0.7, 0.8]))  # (v_n, v_t) map; a model without modes: a plain lossy bounce
        self.centre_x = table.base_offset_x
        x_lim, y_lim = table.puck_bounds_table()
        # inward normals n and offsets c of the four rims: n . p - c >= 0 on the table
        self.normals = np.array([[0.0, -1.0], [0.0, 1.0], [1.0, 0.0], [-1.0, 0.0]])
        self.offsets = np.array([-y_lim, -y_lim, self.centre_x - x_lim, -(self.centre_x + x_lim)])
        self.is_end = np.array([False, False, True, True])
        settings = getattr(model, "settings", None)  # the model's goal mouth: less its post clearance
        self.mouth = table.goal_half_width - float(getattr(settings, "mouth_clearance", 0.0))
        rot = np.stack([self.normals, np.stack([-self.normals[:, 1], self.normals[:, 0]], axis=1)], axis=1)
        self.bounce = np.swapaxes(rot, 1, 2) @ wall[None] @ rot  # (4, 2, 2) base-frame velocity maps
        self.lo = np.array([self.centre_x - x_lim, -y_lim])
        self.hi = np.array([self.centre_x + x_lim, y_lim])
        self.max_bounces = max_bounces

    def rest(self, states: np.ndarray, mallet_pos: np.ndarray | None = None, r_contact: float = 0.0,
             ) -> tuple[np.ndarray, np.ndarray]:
        """Rest positions (n, 2) [m] and failures (n,) of pucks (n, 4), base frame.

        A failure is a slide into a goal, past the centre line (the prepare task ends
        there) or, after a bounce, back within ``r_contact`` of a mallet standing at
        ``mallet_pos`` (n, 2) (where the mallet stops after the push).
        """
        s = np.asarray(states, dtype=float).reshape(-1, 4)
        n = s.shape[0]
        p, v = s[:, :2].copy(), s[:, 2:].copy()
        rest = p.copy()
        fail = np.zeros(n, dtype=bool)
        going = np.ones(n, dtype=bool)
        rows = np.arange(n)
        for bounce in range(self.max_bounces + 1):
            disp = v @ self.gain.T + self.offset
            g = p @ self.normals.T - self.offsets  # (n, 4) distance inside each rim
            rate = disp @ self.normals.T  # change of g over the whole slide
            with np.errstate(divide="ignore", invalid="ignore"):
                frac = np.where(rate < -1e-12, np.maximum(g, 0.0) / -rate, np.inf)
            j = np.argmin(frac, axis=1)
            f = frac[rows, j]
            hit = going & (f < 1.0)
            end = p + np.minimum(f, 1.0)[:, None] * disp
            if mallet_pos is not None and bounce > 0:
                fail |= going & (_segment_distance(p, end, mallet_pos) < r_contact - 1e-6)
            fail |= going & (end[:, 0] > self.centre_x)
            goal = hit & self.is_end[j] & (np.abs(end[:, 1]) < self.mouth)
            fail |= goal
            stop = going & (~hit | goal)
            rest[stop] = end[stop]
            going &= ~stop
            if not going.any():
                return rest, fail
            v_hit = v * (1.0 - np.minimum(f, 1.0))[:, None]
            v = np.where(going[:, None], np.einsum("nij,nj->ni", self.bounce[j], v_hit), v)
            p = np.where(going[:, None], end, p)
        # still sliding after max_bounces: the rest of the slide, kept on the table
        rest[going] = np.clip(p[going] + v[going] @ self.gain.T + self.offset, self.lo, self.hi)
        return rest, fail


def _segment_distance(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Distance (n,) from points c (n, 2) to the segments a -> b (n, 2)."""
    ab = b - a
    den = np.einsum("ni,ni->n", ab, ab)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(den > 0.0, np.einsum("ni,ni->n", c - a, ab) / den, 0.0)
    closest = a + np.clip(u, 0.0, 1.0)[:, None] * ab
    return np.linalg.norm(c - closest, axis=1)


class PreparePlanner(_Sampled):
    """PREPARE: push the puck so that it comes to rest in the hit region (sampled contacts, mallet mode).

    Each candidate's post-contact puck (mallet mode) is slid to rest (:class:`RestSlide`)
    at the mean speed and at ``rest_speed_scales`` of it; the cost is the rest's squared
    distance outside the aim box and to the target, or a failure cost (goal, centre line,
    back into the stopped mallet) instead, a small pull toward the heuristic
    :func:`prepare_target_velocity` (which also centres the local contact angles), the
    velocity variance and the wait. A puck already coming to rest inside the hold box
    is left alone (no plan), so is one whose own slide costs no more than the best push,
    and a contact the mallet would reach only by running
    through the puck (straight approach against the contact normal) is not feasible.

    Args:
        model: puck model.
        speed: mallet speed bound.
        params: prepare settings.
        common: shared settings.
        table: table geometry.
        robot: robot facts.
    """

    mode = Mode.PREPARE
    holds = False  # a push of a slow puck: replanned every tick

    def __init__(self, model: PuckModel, speed: SpeedBound, params: PrepareParams,
                 common: CommonContactParams, table: TableGeometry, robot: RobotParams) -> None:
        super().__init__(model, speed, common, table, robot)
        self.params = params
        self.path_dt = params.path_dt
        self._full = np.linspace(-math.pi, math.pi, params.n_angles, endpoint=False)
        self._local = (np.linspace(-params.local_spread, params.local_spread, params.n_local)
                       if params.n_local > 1 else np.zeros(params.n_local))
        self._speeds = np.geomspace(params.mallet_speed_min, params.mallet_speed_max, params.n_speeds)
        self._slide = RestSlide(model, table, params.max_bounces)
        self._scales = np.asarray(params.rest_speed_scales, dtype=float)

    def resting_in_hold_box(self, mean: np.ndarray) -> bool:
        """Whether a puck (4,) [m, m/s] slides to rest inside the hold box (then it is left alone)."""
        p = self.params
        rest, fail = self._slide.rest(np.asarray(mean, dtype=float).reshape(1, 4))
        x, y = rest[0]
        return bool(not fail[0] and p.hold_x_min <= x <= p.hold_x_max and abs(y) <= p.hold_y_abs_max)

    def rest_cost(self, pucks: np.ndarray, mallet_pos: np.ndarray | None = None) -> np.ndarray:
        """Cost (n,) of pucks (n, 4) sliding to rest (post-contact: pushed by a mallet stopping at (n, 2)).

        Per speed factor: ``w_fail`` for a failed slide, else the weighted squared
        distances of the rest outside the aim box and to the target; averaged over the
        factors.
        """
        p = self.params
        n, k = pucks.shape[0], self._scales.size
        s = np.repeat(pucks, k, axis=0)
        s[:, 2:] *= np.tile(self._scales, n)[:, None]
        mallets = None if mallet_pos is None else np.repeat(mallet_pos, k, axis=0)
        rest, fail = self._slide.rest(s, mallets, self.r_contact)
        out_x = np.maximum(p.aim_x_min - rest[:, 0], 0.0) + np.maximum(rest[:, 0] - p.aim_x_max, 0.0)
        out_y = np.maximum(np.abs(rest[:, 1]) - p.aim_y_abs_max, 0.0)
        d_target = rest - np.array([p.target_x, p.target_y])
        c = np.where(fail, p.w_fail, p.w_rest * (out_x**2 + out_y**2)
                     + p.w_target * np.einsum("ni,ni->n", d_target, d_target))
        return c.reshape(n, k).mean(axis=1)

    def _clear_approach(self, mallet_now: np.ndarray, pos: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Contacts (n,) whose straight approach from the mallet does not run through the puck."""
        d = pos - mallet_now[None]
        dist = np.linalg.norm(d, axis=1)
        n = np.stack([np.cos(normals), np.sin(normals)], axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            cos = np.einsum("ni,ni->n", d, n) / dist
        return (dist <= self.common.reach_slack) | (cos >= self.params.approach_cos_min)

    def _plan(self, belief: PuckBelief, mallet: MalletState, t: float) -> ContactPlan:
        why = self._check(belief, mallet, t)
        if why:
            return ContactPlan.invalid(self.mode, t, why)
        p = self.params
        if self.resting_in_hold_box(np.asarray(belief.mean, dtype=float)):
            return ContactPlan.invalid(self.mode, t, "puck comes to rest in the hit region: left alone")
        mallet_now = np.asarray(mallet.pos, dtype=float).reshape(2)
        path = self._path(belief, t + p.t_max, self._committed_time(t))
        x_lo, x_hi = self._puck_x
        idx = self._times(path, t, p.t_min, p.t_max, x_lo, min(x_hi, self.table.base_offset_x),
                          p.n_times, mallet_now)
        if idx.size == 0:
            return ContactPlan.invalid(self.mode, t, "puck unreachable in our half within the window")
        # best candidate with a clear straight approach, and best of all (reached by walking around)
        best: list[_PrepareChoice | None] = [None, None]
        for k in idx:
            s = path.states[k]
            v_star = prepare_target_velocity(s[:2], p, self.table)
            aim = math.atan2(v_star[1], v_star[0])
            angles = _angle_wrap(np.concatenate([self._full, aim + self._local]))
            a = np.repeat(angles, self._speeds.size)
            sp = np.tile(self._speeds, angles.size)
            vel = sp[:, None] * np.stack([np.cos(a), np.sin(a)], axis=1)
            puck = np.repeat(s[None], a.size, axis=0)
            pos, mean, cov, touches = self._evaluate(puck, a, vel)
            ahead = float(path.t[k] - t)
            feasible = (touches & self.box.contains(pos) & (pos[:, 0] <= p.mallet_x_max)
                        & self._reachable(mallet_now, pos, np.full(a.size, ahead))
                        & self._speed_ok(pos, vel))
            cost = np.full(a.size, np.inf)
            f = np.flatnonzero(feasible)
            if f.size:
                err = mean[f, 2:] - v_star[None]
                cost[f] = (self.rest_cost(mean[f], pos[f]) + p.w_vel * np.einsum("ni,ni->n", err, err)
                           + p.w_var * (cov[f, 2, 2] + cov[f, 3, 3]) + p.w_late * ahead)
            clear = self._clear_approach(mallet_now, pos, a)
            for slot, ok in enumerate((feasible & clear, feasible)):
                b = self._choose(cost, ok)
                held = best[slot]
                if b is not None and (held is None or cost[b] < held.cost):
                    best[slot] = _PrepareChoice(float(cost[b]), int(k), float(a[b]), pos[b].copy(), vel[b].copy(),
                                                mean[b, 2:].copy(), v_star)
        clear_best, any_best = best
        if any_best is None:
            return ContactPlan.invalid(self.mode, t, "no feasible prepare contact")
        c_none = (float(self.rest_cost(np.asarray(belief.mean, dtype=float).reshape(1, 4))[0])
                  if p.own_slide_wins else math.inf)
        if clear_best is not None and clear_best.cost <= any_best.cost + p.stage_gain:
            if clear_best.cost >= c_none:
                return ContactPlan.invalid(
                    self.mode, t, f"no push beats the puck's own slide (cost {clear_best.cost:.2f} >= {c_none:.2f})")
            ch = clear_best
            return ContactPlan(
                mode=self.mode, valid=True, t_contact=float(path.t[ch.k]), mallet_pos=ch.mallet_pos,
                mallet_vel=ch.mallet_vel, puck_pos=path.states[ch.k, :2].copy(), angle=ch.angle, p_goal=0.0,
                expected_speed=0.0, puck_vel_after=ch.puck_vel_after, score=ch.cost,
                reason=f"prepare at {path.t[ch.k] - t:.2f} s, puck after ({ch.puck_vel_after[0]:.2f}, "
                       f"{ch.puck_vel_after[1]:.2f}) m/s (heuristic ({ch.v_star[0]:.2f}, {ch.v_star[1]:.2f}))")
        if any_best.cost >= c_none:
            return ContactPlan.invalid(
                self.mode, t, f"no push beats the puck's own slide (cost {any_best.cost:.2f} >= {c_none:.2f})")
        return self._walk_around(path.states[any_best.k], mallet_now, any_best, t,
                                 puck_now=np.asarray(belief.mean, dtype=float)[:2])

    def _walk_around(self, puck: np.ndarray, mallet_now: np.ndarray, choice: _PrepareChoice,
                     t: float, puck_now: np.ndarray | None = None) -> ContactPlan:
        """A move (mallet at rest, no contact) around the puck toward the blocked contact of ``choice``.

        The mallet goes along the circle ``stage_clearance`` outside the contact circle,
        at most ``stage_step`` per plan, the way round that stays in the mallet box,
        toward the point behind the contact (on its normal), from which the approach is
        straight; replanned every tick, so the mallet walks on until the contact is clear.
        The straight move to the step's end keeps half the clearance off the puck (where
        it will be at the contact and where it is now, ``puck_now``): a mallet inside the
        circle takes a shorter step, or first goes straight out to the circle.
        """
        p = self.params
        radius = self.r_contact + p.stage_clearance
        rel = mallet_now - puck[:2]
        phi_m = math.atan2(rel[1], rel[0])
        phi_s = choice.angle + math.pi  # behind the contact: puck - radius * normal
        gap = float(_angle_wrap(np.array(phi_s - phi_m)))
        pucks = [puck[:2]] + ([np.asarray(puck_now, dtype=float)[:2]] if puck_now is not None else [])
        keep_off = self.r_contact + 0.5 * p.stage_clearance
        best: tuple[float, np.ndarray] | None = None
        for arc in (gap, gap - math.copysign(2.0 * math.pi, gap)):  # the short way round, then the long
            step = float(np.clip(arc, -p.stage_step, p.stage_step))
            phis = phi_m + np.linspace(0.0, step, 7)
            pts = puck[None, :2] + radius * np.stack([np.cos(phis), np.sin(phis)], axis=1)
            if bool(np.all(self.box.contains(pts))) and bool(np.all(pts[:, 0] <= p.mallet_x_max)):
                starts = np.repeat(mallet_now[None], len(pts), axis=0)
                clear = np.all([_segment_distance(starts, pts, np.repeat(c[None], len(pts), axis=0))
                                >= keep_off for c in pucks], axis=0)
                clear[0] = True  # straight out to the circle: away from the puck
                end = pts[int(np.flatnonzero(clear)[-1])]
                if best is None or abs(arc) < best[0]:
                    best = (abs(arc), end)
        if best is None:
            return ContactPlan.invalid(self.mode, t, "no way round the puck to the blocked prepare contact")
        target = best[1]
        ahead = max(p.t_min, float(np.linalg.norm(target - mallet_now)) / p.stage_speed)
        return ContactPlan(
            mode=self.mode, valid=True, t_contact=t + ahead, mallet_pos=target.copy(), mallet_vel=np.zeros(2),
            puck_pos=puck[:2].copy(), angle=choice.angle, p_goal=0.0, expected_speed=0.0,
            puck_vel_after=puck[2:].copy(), score=choice.cost,
            reason=f"prepare: round the puck to a contact at {math.degrees(choice.angle):.0f} deg "
                   f"({best[0]:.2f} rad to go)")


@dataclass(frozen=True)
class _PrepareChoice:
    """One prepare candidate: cost, path index, contact normal [rad], mallet state and puck velocity after."""

    cost: float
    k: int
    angle: float
    mallet_pos: np.ndarray
    mallet_vel: np.ndarray
    puck_vel_after: np.ndarray
    v_star: np.ndarray


# ----------------------------------------------------------------------------- dispatch


class ModalContactPlanner:
    """One planner per mode; HOME (or an unknown mode) gives no plan.

    In SHOOT, a puck that :class:`PullParams` calls deep and staying there is first
    pulled: the ``pull`` planner (a :class:`PreparePlanner`) pushes it toward the
    hit-region centre, and its plan (mode PREPARE: no follow-through) stands in for the
    shot; when it has none (the puck comes to rest in its aim box, or no push is
    feasible) the shot is planned as usual. A puck that has had no shot for
    ``no_shot_s`` while it slides toward our end is pulled the same way.

    Args:
        shoot: the SHOOT planner (None: shots are not planned).
        defend: the DEFEND planner.
        prepare: the PREPARE planner.
        pull: the pull planner and its conditions (None: no pulls); ``pull_active``
            switches it off for a task.
    """

    def __init__(self, shoot: ShootContactPlanner | None, defend: DefendPlanner,
                 prepare: PreparePlanner,
                 pull: tuple[PreparePlanner, PullParams] | None = None) -> None:
        self.planners: dict[Mode, ContactPlanner] = {Mode.DEFEND: defend, Mode.PREPARE: prepare}
        if shoot is not None:
            self.planners[Mode.SHOOT] = shoot
        self.pull = pull if shoot is not None else None
        self.pull_active = False  # the task allows pulls (agent.yaml pull_in: set by the agent / node)
        self._pulling = False
        self._no_shot_since: float | None = None
        self._mode: Mode | None = None
        self._active: ContactPlanner | None = None
        self.opponent: OpponentTracker | None = shoot.opponent if shoot is not None else None

    @classmethod
    def from_params(cls, model: PuckModel, speed: SpeedBound, shooter: ShootingPlanner | None,
                    params: ContactParams | None = None, table: TableGeometry | None = None,
                    robot: RobotParams | None = None,
                    kinematics: IiwaKinematics | None = None) -> ModalContactPlanner:
        """All three planners from params/contact.yaml (``kinematics``: for the shot's
        ``posture_speed`` and the defend's ``posture_reach``)."""
        params = params if params is not None else load_contact_params()
        table = table if table is not None else load_table()
        robot = robot if robot is not None else load_robot()
        c = params.common
        shoot = (ShootContactPlanner(model, speed, shooter, params.shoot, c, table, robot,
                                     OpponentTracker(params.opponent), kinematics)
                 if shooter is not None else None)
        pull = ((PreparePlanner(model, speed, params.pull.prepare_params(params.prepare), c, table, robot),
                 params.pull) if params.pull.enabled else None)
        return cls(shoot, DefendPlanner(model, speed, params.defend, c, table, robot, kinematics),
                   PreparePlanner(model, speed, params.prepare, c, table, robot), pull)

    def observe_opponent(self, t: float, pos: np.ndarray | None) -> None:
        """The opponent's mallet (base frame xy [m]) seen at ``t``; bad samples are ignored."""
        if self.opponent is not None:
            self.opponent.update(t, pos)

    def reset(self) -> None:
        """Forget every planner's commitment and the opponent's track (new episode)."""
        for planner in [*self.planners.values(), *([self.pull[0]] if self.pull else [])]:
            reset = getattr(planner, "reset", None)
            if callable(reset):
                reset()
        if self.opponent is not None:
            self.opponent.reset()
        self._mode = None
        self._active = None
        self._pulling = False
        self._no_shot_since = None

    def _pull_wanted(self, p: PullParams, belief: PuckBelief) -> bool:
        """Whether a SHOOT puck is deep and stays there (``p``, with hysteresis)."""
        mean = np.asarray(belief.mean, dtype=float)
        m = p.hysteresis if self._pulling else 0.0
        self._pulling = bool(belief.valid and np.all(np.isfinite(mean))
                             and mean[0] > p.x_min - m and mean[2] > p.vx_min - m
                             and abs(mean[1]) < p.y_abs_max + m
                             and math.hypot(mean[2], mean[3]) < p.speed_max + m)
        return self._pulling

    def _run(self, planner: ContactPlanner, puck_belief: PuckBelief, robot_state: MalletState,
             t: float) -> ContactPlan:
        """``planner``'s plan; it starts afresh unless its plan was the one that went out
        last (a planner that is only consulted, as the shot before a no-shot pull, does not
        take the commitment from the one in charge)."""
        if planner is not self._active:
            reset = getattr(planner, "reset", None)
            if callable(reset):
                reset()
        return planner.plan(puck_belief, robot_state, t)

    def _out(self, planner: ContactPlanner, plan: ContactPlan) -> ContactPlan:
        """``plan``, from ``planner``, goes out: that planner is the one in charge."""
        self._active = planner
        return plan

    def plan(self, mode: Mode, puck_belief: PuckBelief, robot_state: MalletState, t: float) -> ContactPlan:
        """Plan for ``mode`` (a mode switch resets the planner it enters); never raises."""
        try:
            m = Mode(int(mode))
        except (TypeError, ValueError):
            return ContactPlan.invalid(Mode.HOME, t, f"unknown mode {mode!r}")
        planner = self.planners.get(m)
        if m != self._mode:
            self._mode, self._active, self._pulling = m, None, False
        if planner is None:
            return ContactPlan.invalid(m, t, f"mode {m.name}: no contact planned")
        pull = self.pull if m == Mode.SHOOT and self.pull_active else None
        if pull is not None and self._pull_wanted(pull[1], puck_belief):
            plan = self._run(pull[0], puck_belief, robot_state, t)
            if plan.valid:
                return self._out(pull[0], replace(plan, reason=f"pull: {plan.reason}"))
        shot = self._run(planner, puck_belief, robot_state, t)
        if shot.valid or m != Mode.SHOOT:
            self._no_shot_since = None
            return self._out(planner, shot)
        if self._no_shot_since is None:
            self._no_shot_since = t
        if (pull is not None and t - self._no_shot_since >= pull[1].no_shot_s and puck_belief.valid
                and float(np.asarray(puck_belief.mean)[2]) < pull[1].no_shot_vx_max):
            plan = self._run(pull[0], puck_belief, robot_state, t)
            if plan.valid:
                return self._out(pull[0], replace(plan, reason=f"pull (no shot): {plan.reason}"))
        return self._out(planner, shot)
