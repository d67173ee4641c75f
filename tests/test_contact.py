"""Contact planners: shot timing, defend slows the puck in our half, prepare banks it to the centre, bad input."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from airli_ros.core.contact import (
    ContactPlan,
    DefendPlanner,
    ModalContactPlanner,
    PreparePlanner,
    ShootContactPlanner,
    RestSlide,
    load_contact_params,
    min_time_double_integrator,
)
from airli_ros.core.geometry import load_robot, load_table
from airli_ros.core.modes import Mode
from airli_ros.core.puck_dynamics import MalletState
from airli_ros.core.puck_dynamics import Mode as PuckMode
from airli_ros.core.puck_ekf import Belief
from airli_ros.core.shooting import (
    MalletBox,
    ShootingPlanner,
    load_shooting_params,
    make_puck_model,
    make_speed_bound,
)
from airli_ros.core.speed_map import weighted_speed

TABLE = load_table()
ROBOT = load_robot()
SP = load_shooting_params()
CP = load_contact_params()
MODEL = make_puck_model(SP, TABLE)
SPEED = make_speed_bound(SP)
BOX = MalletBox.from_facts(TABLE, ROBOT, CP.common.mallet_margin)
R = TABLE.puck_radius + TABLE.mallet_radius
XC = TABLE.base_offset_x
HOME = MalletState([0.65, 0.0], [0.0, 0.0])
COV = np.diag([1e-6, 1e-6, 1e-4, 1e-4])


def belief(mean: list[float], t: float = 0.0, valid: bool = True, cov: np.ndarray | None = None) -> Belief:
    return Belief(t=t, mean=np.array(mean, dtype=float), cov=COV.copy() if cov is None else cov,
                  valid=valid, mode=PuckMode.FREE)


@pytest.fixture(scope="module")
def planners() -> ModalContactPlanner:
    return ModalContactPlanner.from_params(MODEL, SPEED, ShootingPlanner.from_params(SP), CP, TABLE, ROBOT)


def _finite(plan: ContactPlan) -> bool:
    nums = np.concatenate([plan.mallet_pos, plan.mallet_vel, plan.puck_pos, plan.puck_vel_after,
                           [plan.t_contact, plan.angle, plan.p_goal, plan.expected_speed, plan.score]])
    return bool(np.all(np.isfinite(nums)))


def _noise_free_path(state: np.ndarray, seconds: float) -> np.ndarray:
    traj, _ = MODEL.simulate(np.asarray(state, float)[None], steps=int(round(seconds / 0.02)), dt=0.02, rng=None)
    return traj[0]


BAD = [
    ("invalid", belief([1.0, 0.0, 0.0, 0.0], valid=False), HOME, 0.0, "not valid"),
    ("stale", belief([1.0, 0.0, 0.0, 0.0], t=-0.5), HOME, 0.0, "stale"),
    ("nan mean", belief([np.nan, 0.0, 0.0, 0.0]), HOME, 0.0, "not finite"),
    ("nan cov", belief([1.0, 0.0, 0.0, 0.0], cov=np.full((4, 4), np.nan)), HOME, 0.0, "not finite"),
    ("off table", belief([3.5, 0.0, 0.0, 0.0]), HOME, 0.0, "off the table"),
    ("uncertain", belief([1.0, 0.0, 0.0, 0.0], cov=np.eye(4)), HOME, 0.0, "uncertain"),
    ("mallet nan", belief([1.0, 0.0, 0.0, 0.0]), MalletState([np.nan, 0.0], [0.0, 0.0]), 0.0, "mallet"),
    ("time nan", belief([1.0, 0.0, 0.0, 0.0]), HOME, math.nan, "time"),
]


@pytest.mark.parametrize("mode", [Mode.SHOOT, Mode.DEFEND, Mode.PREPARE])
@pytest.mark.parametrize(("name", "b", "mallet", "t", "why"), BAD, ids=[c[0] for c in BAD])
def test_bad_input_gives_no_plan_with_a_reason(planners: ModalContactPlanner, mode: Mode, name: str,
                                               b: Belief, mallet: MalletState, t: float, why: str) -> None:
    plan = planners.plan(mode, b, mallet, t)
    assert not plan.valid
    assert why in plan.reason
    assert _finite(plan)
    assert plan.mode == mode


def test_home_and_unknown_modes_plan_nothing(planners: ModalContactPlanner) -> None:
    b = belief([1.0, 0.0, 0.0, 0.0])
    home = planners.plan(Mode.HOME, b, HOME, 0.0)
    assert not home.valid and "HOME" in home.reason and _finite(home)
    odd = planners.plan(17, b, HOME, 0.0)  # type: ignore[arg-type]
    assert not odd.valid and "unknown mode" in odd.reason and _finite(odd)


def test_shot_contact_geometry_timing_and_commitment(planners: ModalContactPlanner) -> None:
    b = belief([1.0, 0.1, 0.0, 0.0])
    plan = planners.plan(Mode.SHOOT, b, HOME, 0.0)
    assert plan.valid, plan.reason
    assert CP.shoot.t_min - 1e-9 <= plan.t_contact <= CP.shoot.t_max + 1e-9
    np.testing.assert_allclose(plan.puck_pos, [1.0, 0.1], atol=1e-6)  # the puck is at rest
    d = plan.puck_pos - plan.mallet_pos
    assert np.linalg.norm(d) == pytest.approx(R, abs=1e-9)
    assert math.atan2(d[1], d[0]) == pytest.approx(plan.angle, abs=1e-9)
    v = np.linalg.norm(plan.mallet_vel)
    assert v == pytest.approx(CP.shoot.speed_fraction * SPEED.max_speed(plan.mallet_pos, plan.angle), rel=1e-9)
    np.testing.assert_allclose(plan.mallet_vel / v, d / R, atol=1e-9)  # moving through the puck centre
    assert BOX.contains(plan.mallet_pos)
    assert 0.0 <= plan.p_goal <= 1.0 and plan.expected_speed >= 0.0
    assert plan.puck_vel_after[0] > 1.0  # the shot goes toward the opponent
    # next tick: the contact time is kept
    again = planners.plan(Mode.SHOOT, belief([1.0, 0.1, 0.0, 0.0], t=0.02), HOME, 0.02)
    assert again.valid and again.t_contact == pytest.approx(plan.t_contact, abs=1e-9)


def test_shot_contact_time_is_the_first_in_the_hit_region() -> None:
    # without the run-up rule and the choice by predicted P(goal) (tested below)
    position_only = replace(CP.shoot, reach_accel=0.0, quality_margin=-1.0)
    shoot = ShootContactPlanner(MODEL, SPEED, ShootingPlanner.from_params(SP), position_only,
                                CP.common, TABLE, ROBOT)
    # puck coming back slowly into the hit region from beyond it; the mallet waits close by
    b = belief([1.55, 0.0, -0.6, 0.0])
    plan = shoot.plan(b, MalletState([1.25, 0.0], [0.0, 0.0]), 0.0)
    assert plan.valid, plan.reason
    path = _noise_free_path(b.mean, CP.shoot.t_max)
    k = int(round(plan.t_contact / 0.02))
    np.testing.assert_allclose(plan.puck_pos, path[k, :2], atol=1e-6)
    inside = path[:, 0] <= CP.shoot.x_max
    first = int(np.argmax(inside & (np.arange(path.shape[0]) * 0.02 >= CP.shoot.t_min - 1e-9)))
    assert k == first
    # a puck at rest far from the mallet: the first time the mallet can be there
    shoot.reset()
    far = np.array([1.3, -0.35])
    plan = shoot.plan(belief([far[0], far[1], 0.0, 0.0]), HOME, 0.0)
    need = (np.linalg.norm(far - HOME.pos) - R - CP.common.reach_slack) / CP.common.reach_speed
    assert plan.valid and need <= plan.t_contact <= need + 0.1
    # puck leaving fast toward the opponent: no shot
    gone = shoot.plan(belief([1.2, 0.0, 1.5, 0.0]), HOME, 0.0)
    assert not gone.valid and "hit region" in gone.reason


def test_a_shot_waits_for_a_contact_state_the_mallet_can_reach() -> None:
    params = replace(CP.shoot, reach_accel=6.0, reach_time_fraction=0.8)
    eager = ShootContactPlanner(MODEL, SPEED, ShootingPlanner.from_params(SP), CP.shoot, CP.common,
                                TABLE, ROBOT)
    patient = ShootContactPlanner(MODEL, SPEED, ShootingPlanner.from_params(SP), params, CP.common,
                                  TABLE, ROBOT)
    b = belief([1.1, -0.2, 0.0, 0.0])
    first = eager.plan(b, HOME, 0.0)
    plan = patient.plan(b, HOME, 0.0)
    assert first.valid and plan.valid, (first.reason, plan.reason)
    need = float(patient._time_needed(HOME.pos, HOME.vel, plan.mallet_pos[None],
                                      plan.mallet_vel[None], 6.0)[0])
    assert 0.8 * plan.t_contact >= need - 1e-9  # reachable at 6 m/s^2 within 0.8 of the time
    assert plan.t_contact > first.t_contact + 0.05  # later than the first contact in the window
    assert 0.8 * (plan.t_contact - CP.common.path_dt) < need + 0.05  # ... but not much later
    # once planned, the contact time is kept while the mallet is on its way
    again = patient.plan(belief([1.1, -0.2, 0.0, 0.0], t=0.02), HOME, 0.02)
    assert again.valid and again.t_contact == pytest.approx(plan.t_contact, abs=1e-9)


def test_a_resting_puck_whose_run_up_is_long_is_met_later() -> None:
    """A resting puck far from the mallet, whose run-up fits no contact before t_max, is
    not left alone (that ends in the 15 s fault): it is met later, up to t_max_resting."""
    puck = belief([1.175, -0.36, 0.0, 0.0])
    base = replace(CP.shoot, reach_accel=4.0, reach_time_fraction=0.8, posture_speed=False,
                   t_max_resting=0.0)

    def planner(**changes: float) -> ShootContactPlanner:
        return ShootContactPlanner(MODEL, SPEED, ShootingPlanner.from_params(SP),
                                   replace(base, **changes), CP.common, TABLE, ROBOT)

    assert not planner().plan(puck, HOME, 0.0).valid  # the window alone has no time for it
    patient = planner(t_max_resting=2.5)
    later = patient.plan(puck, HOME, 0.0)
    assert later.valid, later.reason
    assert base.t_max < later.t_contact <= 2.5 + 1e-9
    need = float(patient._time_needed(HOME.pos, HOME.vel, later.mallet_pos[None],
                                      later.mallet_vel[None], 4.0)[0])
    assert 0.8 * later.t_contact >= need - 1e-9
    assert 0.8 * (later.t_contact - CP.common.path_dt) < need + 0.05  # not much later
    full = SPEED.max_speed(later.mallet_pos, later.angle)
    assert np.linalg.norm(later.mallet_vel) == pytest.approx(full, rel=1e-9)  # at full speed
    # a puck in motion (above resting_speed) keeps the short window
    assert not patient.plan(belief([1.175, -0.36, 0.06, 0.0]), HOME, 0.0).valid


def test_a_deep_puck_coming_closer_is_met_where_the_predicted_p_goal_is_near_its_best() -> None:
    """With quality_margin >= 0 a new contact is the first whose predicted P(goal) (the
    energy model's quality head) is within the margin of the window's best: a puck deep in
    the hit region, coming toward us, is met closer (the aim noise is smaller there)."""
    b = belief([1.30, 0.0, -0.3, 0.0])
    base = replace(CP.shoot, reach_accel=0.0, posture_speed=False, quality_margin=-1.0)
    first = ShootContactPlanner(MODEL, SPEED, ShootingPlanner.from_params(SP), base, CP.common,
                                TABLE, ROBOT)
    picky = ShootContactPlanner(MODEL, SPEED, ShootingPlanner.from_params(SP),
                                replace(base, quality_margin=0.02), CP.common, TABLE, ROBOT)
    early, late = first.plan(b, HOME, 0.0), picky.plan(b, HOME, 0.0)
    assert early.valid and late.valid, (early.reason, late.reason)
    assert early.t_contact == pytest.approx(base.t_min, abs=CP.common.path_dt)
    assert late.t_contact > early.t_contact + 0.1 and late.puck_pos[0] < early.puck_pos[0] - 0.03
    path = _noise_free_path(b.mean, base.t_max)
    inside = (path[:, 0] >= base.x_min) & (path[:, 0] <= base.x_max)
    window = np.arange(len(path)) * CP.common.path_dt >= base.t_min - 1e-9
    p_goal, _ = picky.shooter.model.quality(path[inside & window])
    p_late, _ = picky.shooter.model.quality(np.r_[late.puck_pos, b.mean[2:]][None])
    p_early, _ = picky.shooter.model.quality(np.r_[early.puck_pos, b.mean[2:]][None])
    assert p_late[0] >= p_goal.max() - 0.02 - 0.01 and p_late[0] > p_early[0] + 0.02
    # once chosen, the contact is kept (the committed time comes first)
    again = picky.plan(belief([*(b.mean[:2] + 0.02 * b.mean[2:]), *b.mean[2:]], t=0.02), HOME, 0.02)
    assert again.valid and again.t_contact == pytest.approx(late.t_contact, abs=1e-9)


def test_shot_speed_is_what_the_present_arm_configuration_gives() -> None:
    from airli_ros.core.kinematics import IiwaKinematics

    if not hasattr(SPEED, "configuration"):
        pytest.skip("the analytic speed bound holds no arm configurations")
    kin = IiwaKinematics(ROBOT)
    params = replace(CP.shoot, posture_speed=True)
    shoot = ShootContactPlanner(MODEL, SPEED, ShootingPlanner.from_params(SP), params, CP.common,
                                TABLE, ROBOT, kinematics=kin)
    b = belief([1.0, 0.1, 0.0, 0.0])
    striking = SPEED.configuration(HOME.pos)
    ready = shoot.plan(b, MalletState(HOME.pos, HOME.vel, q=striking), 0.0)
    assert ready.valid, ready.reason
    full = CP.shoot.speed_fraction * SPEED.max_speed(ready.mallet_pos, ready.angle)
    assert np.linalg.norm(ready.mallet_vel) == pytest.approx(full, rel=1e-9)
    # the challenge's start pose: the same shot, slower by what that pose gives
    shoot.reset()
    start = shoot.plan(b, MalletState(HOME.pos, HOME.vel, q=ROBOT.q_home_array), 0.0)
    assert start.valid and start.angle == pytest.approx(ready.angle, abs=0.02)
    ratio = np.linalg.norm(start.mallet_vel) / SPEED.max_speed(start.mallet_pos, start.angle)
    d = np.array([math.cos(start.angle), math.sin(start.angle)])
    lim = SPEED.dq_limit
    expected = (weighted_speed(kin.ee_jacobian(ROBOT.q_home_array), d, lim)
                / weighted_speed(kin.ee_jacobian(striking), d, lim))
    assert ratio == pytest.approx(CP.shoot.speed_fraction * expected, rel=1e-9)
    assert ratio < 0.8
    # without joint positions the map's speed stands
    shoot.reset()
    blind = shoot.plan(b, HOME, 0.0)
    assert np.linalg.norm(blind.mallet_vel) == pytest.approx(
        CP.shoot.speed_fraction * SPEED.max_speed(blind.mallet_pos, blind.angle), rel=1e-9)


def test_a_slower_arm_configuration_gets_a_longer_run_up() -> None:
    """The run-up rule's acceleration is scaled by the same posture ratio as the speed: from the
    challenge's start pose the same puck is met later than from the striking configuration, at a
    contact state reachable at ratio * reach_accel."""
    from airli_ros.core.kinematics import IiwaKinematics

    if not hasattr(SPEED, "configuration"):
        pytest.skip("the analytic speed bound holds no arm configurations")
    kin = IiwaKinematics(ROBOT)
    params = replace(CP.shoot, posture_speed=True, reach_accel=12.0, reach_time_fraction=0.8)
    shoot = ShootContactPlanner(MODEL, SPEED, ShootingPlanner.from_params(SP), params, CP.common,
                                TABLE, ROBOT, kinematics=kin)
    b = belief([1.1, -0.2, 0.0, 0.0])
    striking = MalletState(HOME.pos, HOME.vel, q=SPEED.configuration(HOME.pos))
    start = MalletState(HOME.pos, HOME.vel, q=ROBOT.q_home_array)
    ready = shoot.plan(b, striking, 0.0)
    shoot.reset()
    late = shoot.plan(b, start, 0.0)
    assert ready.valid and late.valid, (ready.reason, late.reason)
    ratio = shoot._posture_ratio(start, (late.angle,))
    assert ratio < 0.8
    need = float(shoot._time_needed(HOME.pos, HOME.vel, late.mallet_pos[None],
                                    late.mallet_vel[None], ratio * 12.0)[0])
    assert 0.8 * late.t_contact >= need - 1e-9
    assert 0.8 * (late.t_contact - CP.common.path_dt) < need + 0.05  # not much later than needed
    assert late.t_contact >= ready.t_contact + 0.06


def test_unreachable_puck_gives_no_plan() -> None:
    slow = replace(CP.common, reach_speed=0.05)
    shoot = ShootContactPlanner(MODEL, SPEED, ShootingPlanner.from_params(SP), CP.shoot, slow, TABLE, ROBOT)
    plan = shoot.plan(belief([1.3, 0.35, 0.0, 0.0]), HOME, 0.0)
    assert not plan.valid and "unreachable" in plan.reason
    defend = DefendPlanner(MODEL, SPEED, CP.defend, slow, TABLE, ROBOT)
    plan = defend.plan(belief([2.0, 0.3, -2.0, 0.0]), HOME, 0.0)
    assert not plan.valid and "intercept" in plan.reason


def _defend_starts(n: int) -> np.ndarray:
    rng = np.random.default_rng(11)
    x = XC + rng.uniform(0.29, 0.65, n)
    y = rng.uniform(-0.35, 0.35, n)
    sp = rng.uniform(1.0, 3.0, n)
    hd = math.pi + rng.uniform(-0.4, 0.4, n)
    return np.stack([x, y, sp * np.cos(hd), sp * np.sin(hd)], axis=1)


@pytest.mark.parametrize("start", list(_defend_starts(8)), ids=lambda s: f"{s[0]:.2f},{s[1]:.2f},{s[2]:.1f}")
def test_defend_leaves_the_puck_slowed_in_our_half(start: np.ndarray) -> None:
    defend = DefendPlanner(MODEL, SPEED, CP.defend, CP.common, TABLE, ROBOT)
    plan = defend.plan(belief(list(start)), HOME, 0.0)
    assert plan.valid, plan.reason
    assert plan.puck_pos[0] < XC and BOX.contains(plan.mallet_pos)
    assert np.linalg.norm(plan.puck_pos - plan.mallet_pos) == pytest.approx(R, abs=1e-9)
    # the intercept lies on the predicted path
    at_contact, _ = MODEL.simulate(start[None], steps=1, dt=plan.t_contact, rng=None)
    np.testing.assert_allclose(plan.puck_pos, at_contact[0, -1, :2], atol=1e-6)
    vx, vy = plan.puck_vel_after
    assert -CP.defend.vx_tolerance < vx < CP.defend.vx_max  # slowed, not toward our goal
    assert math.hypot(vx, vy) < 0.5  # (a reachable contact state may leave more vy; the task needs vx only)
    after = _noise_free_path(np.concatenate([plan.puck_pos, plan.puck_vel_after]), 2.0)
    assert np.all(after[:, 0] < XC) and np.all(after[:, 0] > XC - TABLE.x_rim)  # stays in our half


def _state_reach_time(plan: ContactPlan, mallet: MalletState, a_max: float) -> float:
    """[s] time-optimal move (per axis, a_max / sqrt 2 each) from the mallet's state to the plan's contact state."""
    a_axis = a_max / math.sqrt(2.0)
    return max(float(min_time_double_integrator(mallet.pos[i], mallet.vel[i], np.array(plan.mallet_pos[i]),
                                                np.array(plan.mallet_vel[i]), a_axis)) for i in range(2))


def test_defend_contact_state_is_reachable_with_the_reach_acceleration() -> None:
    """Fast incoming pucks are met where the mallet, from rest at home, gets set in time: the contact
    state (position and retreating velocity) is reachable time-optimally at ``reach_accel`` for 9 of
    12 seeded starts, 2 more than without the ``w_unreached`` term (whose plans ask for states the
    mallet reaches only in position: it arrives still moving forward and the puck rebounds)."""
    d = CP.defend
    assert d.reach_accel > 0.0 and d.w_unreached > 0.0
    counts = []
    for params in (d, replace(d, w_unreached=0.0)):
        reached = 0
        for start in _defend_starts(12):
            plan = DefendPlanner(MODEL, SPEED, params, CP.common, TABLE, ROBOT).plan(belief(list(start)), HOME, 0.0)
            assert plan.valid, plan.reason
            assert plan.mallet_vel[0] <= 0.0  # absorbing: the mallet gives way along x at the contact
            assert -d.vx_tolerance < plan.puck_vel_after[0] < d.vx_max
            reached += _state_reach_time(plan, HOME, d.reach_accel) <= d.reach_time_fraction * plan.t_contact + 1e-9
        counts.append(reached)
    assert counts[0] >= 9 and counts[0] >= counts[1] + 2, counts


def test_defend_reach_is_judged_for_the_arm_configuration_it_has() -> None:
    """With ``posture_reach`` the defend's time-optimal reach rule uses reach_accel scaled by the
    posture ratio (mean along x and y): 1 in the speed map's configuration, below 1 in the
    challenge's start pose, where the chosen contact states are reachable at the scaled
    acceleration at least as often as the unscaled rule's choices are."""
    from airli_ros.core.kinematics import IiwaKinematics

    if not hasattr(SPEED, "configuration"):
        pytest.skip("the analytic speed bound holds no arm configurations")
    kin = IiwaKinematics(ROBOT)
    d = replace(CP.defend, posture_reach=True)
    striking = MalletState(HOME.pos, HOME.vel, q=SPEED.configuration(HOME.pos))
    start = MalletState(HOME.pos, HOME.vel, q=ROBOT.q_home_array)
    aware = DefendPlanner(MODEL, SPEED, d, CP.common, TABLE, ROBOT, kinematics=kin)
    blind = DefendPlanner(MODEL, SPEED, replace(d, posture_reach=False), CP.common, TABLE, ROBOT,
                          kinematics=kin)
    assert aware._posture_ratio(striking, (0.0, 0.5 * math.pi)) == pytest.approx(1.0)
    ratio = aware._posture_ratio(start, (0.0, 0.5 * math.pi))
    assert 0.3 < ratio < 0.9
    slow = ratio * d.reach_accel
    counts = [0, 0]
    for start_state in _defend_starts(12):
        for i, planner in enumerate((aware, blind)):
            planner.reset()
            plan = planner.plan(belief(list(start_state)), start, 0.0)
            assert plan.valid, plan.reason
            counts[i] += _state_reach_time(plan, HOME, slow) <= d.reach_time_fraction * plan.t_contact + 1e-9
    assert counts[0] >= counts[1] + 1, counts


# the prepare task's success box (params/referee.yaml, table x in (-0.8, -0.2], |y| < 0.39105), base frame
SUCCESS_X = (XC - 0.8, XC - 0.2)
SUCCESS_Y = 0.39105


def _in_success_box(xy: np.ndarray) -> bool:
    return bool(SUCCESS_X[0] < xy[0] <= SUCCESS_X[1] and abs(xy[1]) < SUCCESS_Y)


def _slide_past_mallet(puck: np.ndarray, mallet_pos: np.ndarray, seconds: float = 8.0) -> np.ndarray:
    """The model's noise-free slide of a post-contact puck, our mallet standing where the push left it."""
    mallet = np.concatenate([mallet_pos, np.zeros(2)])[None]
    traj, _ = MODEL.simulate(np.asarray(puck, float)[None], steps=int(round(seconds / 0.02)), dt=0.02, rng=None,
                             mallets=mallet)
    return traj[0]


# resting starts of the prepare task (side strip, bottom strip), base frame
PREPARE_STARTS = [(1.0, 0.45), (0.85, 0.44), (0.75, -0.42), (1.1, -0.47), (0.63, 0.30), (0.66, -0.2), (0.9, 0.48)]


@pytest.mark.parametrize("pos", PREPARE_STARTS)
def test_prepare_push_sends_a_resting_puck_to_rest_in_the_success_box(pos: tuple[float, float]) -> None:
    prepare = PreparePlanner(MODEL, SPEED, CP.prepare, CP.common, TABLE, ROBOT)
    plan = prepare.plan(belief([pos[0], pos[1], 0.0, 0.0]), HOME, 0.0)
    assert plan.valid, plan.reason
    assert BOX.contains(plan.mallet_pos) and plan.mallet_pos[0] <= CP.prepare.mallet_x_max
    assert np.linalg.norm(plan.mallet_vel) > 0.0  # a push, not a walk round the puck
    assert np.linalg.norm(plan.puck_pos - plan.mallet_pos) == pytest.approx(R, abs=1e-9)
    # the mallet comes from home without running through the puck
    to_contact = plan.mallet_pos - HOME.pos
    normal = np.array([math.cos(plan.angle), math.sin(plan.angle)])
    assert to_contact @ normal >= CP.prepare.approach_cos_min * np.linalg.norm(to_contact)
    after = np.concatenate([plan.puck_pos, plan.puck_vel_after])
    path = _slide_past_mallet(after, plan.mallet_pos)
    assert np.all(path[:, 0] < XC)  # never into the opponent half (that ends the task)
    assert _in_success_box(path[-1, :2]) and np.hypot(*path[-1, 2:]) < 0.05, path[-1]
    # the planner's own slide to rest agrees with the model's simulation
    rest, fail = RestSlide(MODEL, TABLE, CP.prepare.max_bounces).rest(after[None], plan.mallet_pos[None], R)
    assert not fail[0]
    np.testing.assert_allclose(rest[0], path[-1, :2], atol=0.03)


def test_rest_slide_matches_the_model_with_bounces() -> None:
    rng = np.random.default_rng(11)
    n = 60
    states = np.column_stack([rng.uniform(0.65, 1.45, n), rng.uniform(-0.45, 0.45, n),
                              rng.uniform(-0.6, 0.6, n), rng.uniform(-0.8, 0.8, n)])
    slide = RestSlide(MODEL, TABLE, max_bounces=6)
    rest, fail = slide.rest(states)
    traj, _ = MODEL.simulate(states, steps=600, dt=0.02, rng=None)
    end = traj[:, -1]
    in_goal = np.abs(end[:, 0] - XC) > TABLE.x_rim - TABLE.puck_radius + 1e-3  # the model lets a goal through
    crossed = traj[:, :, 0].max(axis=1) > XC
    bounced = 0
    for i in range(n):
        if in_goal[i] or crossed[i]:
            assert fail[i]
            continue
        assert not fail[i]
        np.testing.assert_allclose(rest[i], end[i, :2], atol=0.02)
        bounced += int(np.any(np.abs(traj[i, :, 1]) > TABLE.y_rim - TABLE.puck_radius - 1e-3))
    assert bounced >= 5  # the comparison covers rim bounces


@pytest.mark.parametrize("mean, left_alone", [
    ([1.0, 0.2, 0.0, 0.0], True),     # at rest inside the box
    ([0.9, -0.1, 0.1, 0.05], True),   # slides to rest inside it
    ([1.2, 0.0, 0.1, 0.0], False),    # would come to rest past table x -0.2
    ([0.9, 0.45, 0.0, 0.0], False),   # at rest by the side rim
])
def test_prepare_leaves_a_puck_coming_to_rest_in_the_box_alone(mean: list[float], left_alone: bool) -> None:
    prepare = PreparePlanner(MODEL, SPEED, CP.prepare, CP.common, TABLE, ROBOT)
    assert prepare.resting_in_hold_box(np.array(mean)) is left_alone
    plan = prepare.plan(belief(mean), HOME, 0.0)
    assert plan.valid is not left_alone, plan.reason
    if left_alone:
        assert "left alone" in plan.reason


def test_prepare_walks_round_a_puck_to_push_it_back_from_the_far_side() -> None:
    # a puck on the rim past the box: only a push from its far (+x) side brings it back,
    # and the straight way there from home runs through it
    prepare = PreparePlanner(MODEL, SPEED, CP.prepare, CP.common, TABLE, ROBOT)
    puck = np.array([XC - 0.25, -0.48])
    b = belief([puck[0], puck[1], 0.0, 0.0])
    mallet = HOME
    radius = R + CP.prepare.stage_clearance
    for step in range(6):
        plan = prepare.plan(b, mallet, 0.0)
        assert plan.valid, plan.reason
        if np.linalg.norm(plan.mallet_vel) > 0.0:
            break
        # a move round the puck: to the circle outside the contact circle, never through the puck
        assert np.linalg.norm(plan.mallet_pos - puck) == pytest.approx(radius, abs=1e-9)
        assert BOX.contains(plan.mallet_pos)
        seg = plan.mallet_pos - mallet.pos
        u = np.clip((puck - mallet.pos) @ seg / (seg @ seg), 0.0, 1.0)
        assert np.linalg.norm(mallet.pos + u * seg - puck) >= R
        mallet = MalletState(plan.mallet_pos.copy(), np.zeros(2))
    else:
        pytest.fail("the mallet never got round the puck")
    assert step >= 1 and plan.mallet_pos[0] > puck[0]  # walked round, pushes from the far side
    path = _slide_past_mallet(np.concatenate([plan.puck_pos, plan.puck_vel_after]), plan.mallet_pos)
    assert np.all(path[:, 0] < XC) and _in_success_box(path[-1, :2]), path[-1]


def test_contact_points_lie_inside_the_mallet_mpc_box() -> None:
    # the MPC refuses a contact outside its own box (control.yaml mpc: x_max, bound_margin)
    from airli_ros.core.params import load_section
    from airli_ros.core.vpsto import MpcConfig

    mpc = load_section(MpcConfig, "control", "mpc")
    assert CP.common.mallet_margin >= mpc.bound_margin
    assert CP.prepare.mallet_x_max <= mpc.x_max - mpc.bound_margin


@settings(max_examples=25, deadline=None)
@given(x=st.floats(0.57, 2.45), y=st.floats(-0.48, 0.48), vx=st.floats(-3.0, 3.0), vy=st.floats(-1.5, 1.5),
       mx=st.floats(0.58, 1.3), my=st.floats(-0.47, 0.47), mode=st.sampled_from([Mode.SHOOT, Mode.DEFEND, Mode.PREPARE]))
def test_no_plan_is_outside_the_table_or_carries_nan(planners: ModalContactPlanner, x: float, y: float, vx: float,
                                                     vy: float, mx: float, my: float, mode: Mode) -> None:
    plan = planners.plan(mode, belief([x, y, vx, vy], t=1.0), MalletState([mx, my], [0.0, 0.0]), 1.0)
    assert _finite(plan)
    if plan.valid:
        assert BOX.contains(plan.mallet_pos)
        assert plan.t_contact >= 1.0
        assert abs(plan.mallet_pos[1]) <= ROBOT.ee_y_abs_max_base and plan.mallet_pos[0] >= ROBOT.ee_x_min_base


def test_a_close_contact_is_held_and_follows_the_puck_then_released() -> None:
    shoot = ShootContactPlanner(MODEL, SPEED, ShootingPlanner.from_params(SP), CP.shoot, CP.common, TABLE, ROBOT)
    plan = shoot.plan(belief([1.0, 0.1, 0.0, 0.0]), HOME, 0.0)
    assert plan.valid, plan.reason
    t = plan.t_contact - 0.5 * CP.common.lock_time  # inside the lock window
    # the puck drifts 5 mm sideways: same time, angle and velocity, the point moves with it
    held = shoot.plan(belief([1.0, 0.105, 0.0, 0.0], t=t), HOME, t)
    assert held.valid and held.reason.startswith("held: ")
    assert held.t_contact == plan.t_contact and held.angle == plan.angle
    np.testing.assert_allclose(held.mallet_vel, plan.mallet_vel)
    np.testing.assert_allclose(held.mallet_pos - plan.mallet_pos, [0.0, 0.005], atol=1e-12)
    np.testing.assert_allclose(held.puck_pos, [1.0, 0.105], atol=1e-12)
    # after the contact time it is kept for the follow-through, then replanned
    t_after = plan.t_contact + 0.5 * CP.common.follow_through
    assert shoot.plan(belief([1.0, 0.105, 0.0, 0.0], t=t_after), HOME, t_after).t_contact == plan.t_contact
    t_late = plan.t_contact + 2.0 * CP.common.follow_through
    assert shoot.plan(belief([1.0, 0.105, 0.0, 0.0], t=t_late), HOME, t_late).t_contact > plan.t_contact
    # a puck that moved beyond the tolerance (it was hit early, or the prediction jumped) is replanned
    shoot.reset()
    plan = shoot.plan(belief([1.0, 0.1, 0.0, 0.0]), HOME, 0.0)
    t = plan.t_contact - 0.5 * CP.common.lock_time
    moved = shoot.plan(belief([1.0, 0.1 + 3.0 * CP.common.lock_tolerance, 0.0, 0.0], t=t), HOME, t)
    assert not moved.reason.startswith("held: ")


def test_shots_aim_past_the_opponents_mallet() -> None:
    cp = replace(CP, opponent=replace(CP.opponent, enabled=True))
    planners = ModalContactPlanner.from_params(MODEL, SPEED, ShootingPlanner.from_params(SP), cp, TABLE, ROBOT)
    b = belief([1.0, 0.0, 0.0, 0.0])
    planners.reset()
    free = planners.plan(Mode.SHOOT, b, HOME, 0.0)
    assert free.valid and abs(free.angle) < math.radians(5.0), free.reason  # straight at the goal
    # the opponent's mallet parked on that line in front of its goal
    planners.reset()
    for k in range(8):
        planners.observe_opponent(-0.14 + 0.02 * k, np.array([2.2, 0.0]))
    blocked = planners.plan(Mode.SHOOT, b, HOME, 0.0)
    assert blocked.valid, blocked.reason
    d = np.array([math.cos(blocked.angle), math.sin(blocked.angle)])
    rel = np.array([2.2, 0.0]) - b.mean[:2]
    off_line = abs(d[0] * rel[1] - d[1] * rel[0])
    assert off_line > R + CP.opponent.clearance  # the chosen path clears the mallet


def test_min_time_double_integrator_matches_a_brute_force_search() -> None:
    from airli_ros.core.contact import min_time_double_integrator

    rng = np.random.default_rng(5)
    a_max = 4.0
    for _ in range(40):
        x0, v0, x1, v1 = rng.uniform(-0.5, 0.5), rng.uniform(-1, 1), rng.uniform(-0.5, 0.5), rng.uniform(-1, 1)
        t_opt = float(min_time_double_integrator(x0, v0, np.array([x1]), np.array([v1]), a_max)[0])
        # any bang-bang profile +a then -a (or the reverse) of total time T reaches (x1, v1) only for T >= t_opt
        best = math.inf
        for sign in (1.0, -1.0):
            for t1 in np.linspace(0.0, 3.0, 3001):
                vs = v0 + sign * a_max * t1
                t2 = (vs - v1) / (sign * a_max)
                if t2 < 0:
                    continue
                x = x0 + v0 * t1 + 0.5 * sign * a_max * t1**2 + vs * t2 - 0.5 * sign * a_max * t2**2
                if abs(x - x1) < 2e-3:
                    best = min(best, t1 + t2)
        assert t_opt == pytest.approx(best, abs=5e-3)
    assert min_time_double_integrator(0.0, 0.0, np.array([1.0]), np.array([0.0]), 1.0)[0] == pytest.approx(2.0)


def test_prepare_pushes_are_replanned_not_held() -> None:
    prep = PreparePlanner(MODEL, SPEED, CP.prepare, CP.common, TABLE, ROBOT)
    b = belief([0.9, 0.42, 0.0, 0.0])
    plan = prep.plan(b, HOME, 0.0)
    assert plan.valid, plan.reason
    t = plan.t_contact - 0.5 * CP.common.lock_time
    again = prep.plan(belief([0.9, 0.42, 0.0, 0.0], t=t), HOME, t)
    assert not again.reason.startswith("held: ")


@pytest.mark.parametrize("bearing", [-2.6, -2.2, 2.2, 2.6])
def test_a_walk_round_from_close_to_the_puck_keeps_off_it(pulling: ModalContactPlanner,
                                                          bearing: float) -> None:
    """A mallet already inside the walk circle, just off the contact circle on our side of
    a deep puck that must be pushed from its far side: the straight move to the step's
    end never takes the mallet nearer the puck than it is, or than half the clearance
    outside the contact circle (a full step's chord from there clips the puck)."""
    prepare = pulling.pull[0]
    puck = np.array([1.25, 0.0])
    start = puck + (R + 0.01) * np.array([math.cos(bearing), math.sin(bearing)])
    plan = prepare.plan(belief([puck[0], puck[1], 0.0, 0.0]), MalletState(start, np.zeros(2)), 0.0)
    assert plan.valid and np.linalg.norm(plan.mallet_vel) == 0.0, plan.reason  # a walk
    assert np.linalg.norm(plan.mallet_pos - puck) == pytest.approx(R + CP.prepare.stage_clearance, abs=1e-9)
    seg = plan.mallet_pos - start
    ts = np.linspace(0.0, 1.0, 201)
    closest = float(np.min(np.linalg.norm(start[None] + ts[:, None] * seg[None] - puck, axis=1)))
    assert closest >= min(R + 0.01, R + 0.5 * CP.prepare.stage_clearance) - 1e-9, closest


@pytest.fixture(scope="module")
def pulling() -> ModalContactPlanner:
    planner = ModalContactPlanner.from_params(MODEL, SPEED, ShootingPlanner.from_params(SP), CP, TABLE, ROBOT)
    assert planner.pull is not None  # contact.yaml pull.enabled
    return planner


@pytest.mark.parametrize("start", [(1.25, 0.05), (1.28, -0.2), (1.22, 0.25)])
def test_a_deep_resting_puck_is_pulled_toward_the_centre_then_shot(pulling: ModalContactPlanner,
                                                                  start: tuple[float, float]) -> None:
    """Deep (base x > pull.x_min) and still: SHOOT walks round the puck and pushes it back
    toward pull.target; the pushed puck's slide comes to rest in the pull's aim box, and
    from there the shot is planned (a faster puck, P(goal) no lower than the deep shot's)."""
    p = CP.pull
    pulling.reset()
    pulling.pull_active = True
    puck = np.array(start)
    b = belief([puck[0], puck[1], 0.0, 0.0])
    mallet = HOME
    radius = R + CP.prepare.stage_clearance
    for _ in range(8):
        plan = pulling.plan(Mode.SHOOT, b, mallet, 0.0)
        assert plan.valid and plan.mode == Mode.PREPARE and plan.reason.startswith("pull: "), plan.reason
        if np.linalg.norm(plan.mallet_vel) > 0.0:
            break
        assert np.linalg.norm(plan.mallet_pos - puck) == pytest.approx(radius, abs=1e-9)  # round, not through
        mallet = MalletState(plan.mallet_pos.copy(), np.zeros(2))
    else:
        pytest.fail("the pull never pushed")
    assert plan.mallet_pos[0] > puck[0] and plan.puck_vel_after[0] < 0.0  # from the far side, toward us
    path = _slide_past_mallet(np.concatenate([plan.puck_pos, plan.puck_vel_after]), plan.mallet_pos)
    rest = path[-1, :2]
    assert p.aim_x_min - 0.05 <= rest[0] <= p.aim_x_max + 0.05 and abs(rest[1]) <= p.aim_y_abs_max + 0.05, rest
    # resting there, the puck is shot, faster than from where it started
    pulling.reset()
    pulling.pull_active = False
    deep_shot = pulling.plan(Mode.SHOOT, b, HOME, 0.0)
    pulling.reset()
    pulling.pull_active = True
    shot = pulling.plan(Mode.SHOOT, belief([rest[0], rest[1], 0.0, 0.0]), HOME, 0.0)
    assert deep_shot.valid and shot.valid and shot.mode == Mode.SHOOT, shot.reason
    assert np.linalg.norm(shot.puck_vel_after) > 1.1 * np.linalg.norm(deep_shot.puck_vel_after)
    assert shot.p_goal >= deep_shot.p_goal


@pytest.mark.parametrize("mean, pulled", [
    ([1.25, 0.0, 0.0, 0.0], True),
    ([1.25, 0.0, -0.3, 0.0], False),   # coming our way on its own
    ([1.25, 0.0, 0.0, 0.7], False),    # too fast
    ([1.25, 0.35, 0.0, 0.0], False),   # by the side rim: no way round it
    ([1.10, 0.0, 0.0, 0.0], False),    # not deep
])
def test_only_a_deep_puck_that_stays_deep_is_pulled_and_only_where_the_task_allows(
        pulling: ModalContactPlanner, mean: list[float], pulled: bool) -> None:
    for active in (True, False):
        pulling.reset()
        pulling.pull_active = active
        plan = pulling.plan(Mode.SHOOT, belief(mean), HOME, 0.0)
        assert plan.reason.startswith("pull: ") is (pulled and active), plan.reason
    # hysteresis: a pull under way goes on for a puck just past the thresholds
    pulling.reset()
    pulling.pull_active = True
    assert pulling.plan(Mode.SHOOT, belief([1.25, 0.0, 0.0, 0.0]), HOME, 0.0).reason.startswith("pull: ")
    edge = [CP.pull.x_min - 0.5 * CP.pull.hysteresis, 0.0, 0.0, 0.0]
    assert pulling.plan(Mode.SHOOT, belief(edge), HOME, 0.02).reason.startswith("pull: ")
    pulling.reset()
    assert not pulling.plan(Mode.SHOOT, belief(edge), HOME, 0.0).reason.startswith("pull: ")


def test_a_puck_sliding_to_our_end_with_no_shot_is_pushed_back_after_a_wait(pulling: ModalContactPlanner) -> None:
    mean0 = np.array([0.85, 0.3, -0.2, 0.0])  # its run-up does not fit before our end rim
    for active in (True, False):
        pulling.reset()
        pulling.pull_active = active
        plans = []
        for k in range(25):
            t = 0.02 * k
            m = mean0.copy()
            m[:2] += m[2:] * t
            plans.append((t, pulling.plan(Mode.SHOOT, belief(list(m), t=t), HOME, t)))
        waited = [p for t, p in plans if t < CP.pull.no_shot_s - 1e-9]
        assert all(not p.valid for p in waited), [p.reason for p in waited]
        later = [p for t, p in plans if t >= CP.pull.no_shot_s - 1e-9]
        if not active:
            assert all(not p.valid for p in later)
            continue
        pushes = [p for p in later if p.valid and p.reason.startswith("pull (no shot): ")]
        assert len(pushes) >= 0.8 * len(later) and all(p.mode == Mode.PREPARE for p in pushes)
        push = next(p for p in pushes if np.linalg.norm(p.mallet_vel) > 0.0)
        assert push.puck_vel_after[0] > 0.0  # back toward the hit-region centre
        # the push keeps its contact time tick after tick: the shot planner, consulted
        # first every tick, does not reset the pull's commitment (the contact would
        # otherwise recede with the puck and never come)
        first = [p.t_contact for p in pushes[:5]]
        assert len(first) == 5 and max(first) - min(first) < 1e-9, first
