"""Puck dynamics: piecewise-linear Gaussian modes, rollout with contacts, fitting.

State ``s = (x, y, vx, vy)`` in **our base frame** ([m], [m/s]; the table centre is
at ``TableGeometry.table_to_base(0) = (1.51, 0)``). Three modes, each linear-Gaussian:

* **free** slide: continuous-time affine flow ``ds/dt = G (s, 1)`` (a discrete
  ``s' = A_f s + b_f`` at the data step ``dt0`` is ``A_f = expm(G dt0)``), with white
  process noise of density ``Q0 + |v|^2 Q1``;
* **wall** contact, an instant map in the wall frame ``w = (n, t, v_n, v_t)``
  (n along the inward rim normal, t = n rotated +90 deg, origin at the contact point):
  ``w+ = A_w w-`` plus noise ``Sw0 + |v-|^2 Sw1`` in that frame. Side rims at
  ``|y_table| = 0.519 - r_p``, end rims at ``|x_table| = 0.974 - r_p`` outside the goal
  mouth, corners by two contacts in a row;
* **mallet** contact, an instant map in the contact-normal frame (n from the mallet
  centre to the puck centre): ``w+ = A_m w_puck + B_m w_mallet`` plus noise
  ``Sm0 + |u|^2 Sm1`` (u: relative velocity). Physics: relative normal velocity times
  ``-e_m``, tangential relative velocity kept by ``k_t``.

Which mode a step uses is decided by geometry: the time of impact inside a step splits
it (free to the contact, the contact map, free for the rest; several contacts per
step are resolved in order). The mallet is a moving circle of radius ``r_m`` that
keeps its velocity over a step (and over a rollout, until its first contact).

:class:`PhysicsPuckModel` uses fixed constants (``params/puck_physics.yaml``);
:class:`LearnedPuckModel` uses a :class:`ModeFit` from :func:`fit_modes`
(``params/puck_dynamics.yaml``). Both are :class:`PiecewiseLinearPuckModel` and
satisfy the :class:`PuckModel` protocol.

Nothing here raises inside a step or rollout; construction and file loading raise
:class:`~airli_ros.core.errors.ModelError` / ``ConfigError`` with what to fix.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from enum import IntEnum
from pathlib import Path
from typing import Any, Protocol, cast, runtime_checkable

import numpy as np
import yaml
from scipy import linalg as sla

from airli_ros.core.errors import ModelError
from airli_ros.core.geometry import TableGeometry
from airli_ros.core.params import PARAMS_DIR, load_section, param

__all__ = [
    "load_puck_model",
    "ContactSettings",
    "LearnedPuckModel",
    "MalletState",
    "Mode",
    "ModeFit",
    "ModeParams",
    "PhysicsParams",
    "PhysicsPuckModel",
    "PiecewiseLinearPuckModel",
    "PuckModel",
    "Rollout",
    "SampleRollouts",
    "StepResult",
    "TransitionDataset",
    "contact_flags_from_geometry",
    "fit_modes",
    "load_contact_settings",
    "load_physics_params",
    "transitions_from_track",
]

# Taylor terms of the free flow exp(G tau); exact to rounding while |G| tau <= 0.1
# (0.1^9/9! ~ 3e-15), which the constructor checks against ContactSettings.max_substep.
_TAYLOR_TERMS = 9
_FLOW_NORM_MAX = 0.1
_REFINE_MARGIN = 1.5  # quadratic time-of-impact estimates beyond 1.5 x the step are not refined
_REACH_MARGIN = 1.01  # safety factor on how far a puck can move in a step (quiet-step test)
_REACH_ABS = 1e-9  # [m]
_CACHE_SIZE = 64  # cached contact-free step matrices (by step length)
_COV_REWEIGHT_ITERATIONS = 2  # weighted least-squares passes of the speed-scaled covariance fit
_MIX_SIGMAS = 4.0  # look-ahead for a rim contact just after a step, in timing standard deviations
_GRAZING = 1e-9  # [m/s] normal speeds below this are grazing: no saltation term
_EPS_DIFF = 1e-7  # [m], [m/s] finite-difference step of the mallet contact map


class Mode(IntEnum):
    """Dynamics mode of a step (values as in airli_msgs/PuckState)."""

    FREE = 0
    WALL = 1
    MALLET = 2


@dataclass(frozen=True)
class MalletState:
    """Our mallet in the base frame.

    Attributes:
        pos: (2,) [m] mallet centre (x, y).
        vel: (2,) [m/s] mallet velocity, assumed constant over a step.
        q: (7,) [rad] the arm's joint positions this state comes from, when known.
    """

    pos: np.ndarray
    vel: np.ndarray
    q: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "pos", np.array(self.pos, dtype=float).reshape(2))
        object.__setattr__(self, "vel", np.array(self.vel, dtype=float).reshape(2))

    def as_vector(self) -> np.ndarray:
        """(4,) [x, y, vx, vy]."""
        return np.concatenate([self.pos, self.vel])

    def is_finite(self) -> bool:
        return bool(np.all(np.isfinite(self.pos)) and np.all(np.isfinite(self.vel)))


@dataclass(frozen=True)
class StepResult:
    """One prediction step of a mean and covariance.

    Attributes:
        mean: (4,) state after the step.
        cov: (4, 4) covariance after the step (process noise included).
        mode: highest mode met in the step (MALLET > WALL > FREE).
        jacobian: (4, 4) d mean_after / d mean_before of the split step (saltation
            matrices at contacts included).
    """

    mean: np.ndarray
    cov: np.ndarray
    mode: Mode
    jacobian: np.ndarray


@dataclass(frozen=True)
class Rollout:
    """Mean and covariance rolled out with contacts.

    Attributes:
        t: (K,) [s] time offsets from the start (t[0] = 0).
        mean: (K, 4) states.
        cov: (K, 4, 4) covariances.
        modes: (K,) int, mode of the step that ended at t[k] (modes[0] = FREE).
        crossed: whether the mean crossed x = until_x within the horizon.
        t_cross: [s] time offset of the crossing (nan if none).
        state_cross: (4,) mean at the crossing (nan if none).
        cov_cross: (4, 4) covariance at the crossing (nan if none).
    """

    t: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    modes: np.ndarray
    crossed: bool
    t_cross: float
    state_cross: np.ndarray
    cov_cross: np.ndarray


@dataclass(frozen=True)
class SampleRollouts:
    """Monte-Carlo rollouts (initial spread and process noise sampled).

    Attributes:
        t: (K,) [s] time offsets.
        states: (n, K, 4) sampled trajectories.
        crossed: (n,) bool, sample crossed x = until_x (all False without until_x).
        t_cross: (n,) [s] first crossing time (nan if none).
        y_cross: (n,) [m] y at the crossing (nan if none).
        v_cross: (n, 2) [m/s] velocity at the crossing (nan if none).
    """

    t: np.ndarray
    states: np.ndarray
    crossed: np.ndarray
    t_cross: np.ndarray
    y_cross: np.ndarray
    v_cross: np.ndarray

    def p_cross_within(self, y_lo: float, y_hi: float) -> float:
        """Fraction of samples that crossed with ``y_lo <= y_cross <= y_hi`` (base frame)."""
        if self.crossed.size == 0:
            return 0.0
        hit = self.crossed & (self.y_cross >= y_lo) & (self.y_cross <= y_hi)
        return float(np.mean(hit))


@runtime_checkable
class PuckModel(Protocol):
    """What every puck model offers (physics baseline and learned fit)."""

    def step(
        self,
        mean: np.ndarray,
        cov: np.ndarray,
        dt: float,
        mallet: MalletState | None = None,
        *,
        mix_contacts: bool = False,
    ) -> StepResult: ...

    def rollout(
        self,
        mean: np.ndarray,
        cov: np.ndarray,
        *,
        horizon: float,
        dt: float,
        until_x: float | None = None,
        mallet: MalletState | None = None,
    ) -> Rollout: ...

    def sample_rollouts(
        self,
        mean: np.ndarray,
        cov: np.ndarray,
        n: int,
        rng: np.random.Generator,
        *,
        horizon: float,
        dt: float,
        until_x: float | None = None,
        mallet: MalletState | None = None,
    ) -> SampleRollouts: ...

    def mallet_contact(
        self, puck: np.ndarray, mallet: MalletState
    ) -> tuple[np.ndarray, np.ndarray]: ...

    def free_transition(self, dt: float) -> tuple[np.ndarray, np.ndarray]: ...


# --------------------------------------------------------------------------- config


@dataclass(frozen=True)
class ContactSettings:
    """Contact geometry settings shared by all puck models (``contact:`` section)."""

    mouth_clearance: float = param(
        0.016, unit="m", lo=0.0, hi=0.2,
        doc="puck passes an end rim when |y_table| <= goal half width - this")
    out_tolerance: float = param(
        0.01, unit="m", lo=0.0, hi=0.2,
        doc="past an end-rim contact line by more than this the puck is in the goal")
    max_substep: float = param(0.02, unit="s", lo=1e-4, hi=0.1, doc="longest sub-step")
    max_events_per_step: int = param(8, lo=1, hi=64, doc="contacts resolved per sub-step")
    toi_newton_iterations: int = param(3, lo=0, hi=10, doc="Newton refinements of a time of impact")
    mix_min_probability: float = param(
        1e-3, lo=0.0, hi=0.5,
        doc="filter steps mix in the other side of a rim contact above this probability")


@dataclass(frozen=True)
class PhysicsParams:
    """Fixed-parameter physics baseline (``physics:`` section of puck_physics.yaml)."""

    free_damping: float = param(0.5, unit="1/s", lo=0.0, hi=20.0)
    rim_restitution_normal: float = param(0.72, lo=0.0, hi=1.0)
    rim_restitution_tangential: float = param(0.81, lo=0.0, hi=1.0)
    mallet_restitution: float = param(0.4, lo=0.0, hi=1.0)
    mallet_tangential: float = param(0.85, lo=0.0, hi=1.0)
    free_pos_noise: float = param(1e-8, unit="m^2/s", lo=0.0, hi=1.0)
    free_vel_noise: float = param(4e-4, unit="m^2/s^3", lo=0.0, hi=10.0)
    free_vel_noise_speed: float = param(1e-3, unit="1/s", lo=0.0, hi=10.0)
    wall_pos_noise: float = param(1e-8, unit="m^2", lo=0.0, hi=1.0)
    wall_vel_noise: float = param(1e-4, unit="m^2/s^2", lo=0.0, hi=10.0)
    wall_normal_noise_speed: float = param(1.6e-3, lo=0.0, hi=1.0)
    wall_tangential_noise_speed: float = param(1.6e-3, lo=0.0, hi=1.0)
    mallet_pos_noise: float = param(1e-8, unit="m^2", lo=0.0, hi=1.0)
    mallet_vel_noise: float = param(4e-4, unit="m^2/s^2", lo=0.0, hi=10.0)
    mallet_normal_noise_speed: float = param(1e-2, lo=0.0, hi=1.0)
    mallet_tangential_noise_speed: float = param(1e-2, lo=0.0, hi=1.0)

    def to_modes(self) -> ModeParams:
        """The mode matrices these constants define."""
        c = self.free_damping
        gen = np.zeros((5, 5))
        gen[0, 2] = gen[1, 3] = 1.0
        gen[2, 2] = gen[3, 3] = -c
        wall = np.diag([1.0, 1.0, -self.rim_restitution_normal, self.rim_restitution_tangential])
        e_m, k_t = self.mallet_restitution, self.mallet_tangential
        a_m = np.diag([1.0, 1.0, -e_m, k_t])
        b_m = np.zeros((4, 4))
        b_m[2, 2] = 1.0 + e_m
        b_m[3, 3] = 1.0 - k_t
        zero2 = (0.0, 0.0)
        return ModeParams(
            free_generator=gen,
            free_noise0=np.diag([self.free_pos_noise] * 2 + [self.free_vel_noise] * 2),
            free_noise1=np.diag(zero2 + (self.free_vel_noise_speed,) * 2),
            wall_map=wall,
            wall_noise0=np.diag([self.wall_pos_noise] * 2 + [self.wall_vel_noise] * 2),
            wall_noise1=np.diag(zero2 + (self.wall_normal_noise_speed,
                                         self.wall_tangential_noise_speed)),
            mallet_a=a_m,
            mallet_b=b_m,
            mallet_noise0=np.diag([self.mallet_pos_noise] * 2 + [self.mallet_vel_noise] * 2),
            mallet_noise1=np.diag(zero2 + (self.mallet_normal_noise_speed,
                                           self.mallet_tangential_noise_speed)),
        )


def load_physics_params(path: str | Path = "puck_physics") -> PhysicsParams:
    """Load :class:`PhysicsParams` from the ``physics:`` section of puck_physics.yaml."""
    return load_section(PhysicsParams, path, "physics")


def load_contact_settings(path: str | Path = "puck_physics") -> ContactSettings:
    """Load :class:`ContactSettings` from the ``contact:`` section of puck_physics.yaml."""
    return load_section(ContactSettings, path, "contact")


def load_puck_model(
    kind: str,
    table: TableGeometry,
    *,
    physics_file: str | Path = "puck_physics",
    dynamics_file: str | Path = "puck_dynamics",
    max_substep: float | None = None,
) -> PiecewiseLinearPuckModel:
    """The learned fit or the physics baseline, as ``kind`` says.

    Args:
        kind: ``learned``, ``physics``, or ``auto`` (learned when the fit file exists).
        table: table geometry.
        physics_file: physics constants and contact settings (params/ stem or path).
        dynamics_file: the fitted modes (params/ stem or path).
        max_substep: [s] override of the contact settings' longest sub-step.

    Raises:
        ConfigError / ModelError: a missing or bad file (``learned`` without a fit).
    """
    settings = load_contact_settings(physics_file)
    if max_substep is not None:
        settings = replace(settings, max_substep=max_substep)
    fit_path = Path(dynamics_file)
    if not fit_path.suffix:
        fit_path = PARAMS_DIR / f"{dynamics_file}.yaml"
    elif not (fit_path.is_absolute() or fit_path.exists()):
        fit_path = PARAMS_DIR / fit_path
    if kind == "learned" or (kind == "auto" and fit_path.exists()):
        return LearnedPuckModel(table, ModeFit.from_yaml(fit_path), settings)
    return PhysicsPuckModel(table, load_physics_params(physics_file), settings)


def _as_matrix(name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.array(value, dtype=float)
    if arr.shape != shape:
        raise ModelError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ModelError(f"{name}: contains NaN or inf")
    return arr


@dataclass(frozen=True)
class ModeParams:
    """The matrices of the three modes (what a puck model runs on).

    Attributes:
        free_generator: (5, 5) affine generator of the free flow on (x, y, vx, vy, 1)
            [1/s]; its position rows must be (0, 0, 1, 0, 0) and (0, 0, 0, 1, 0) up to
            fit noise, its last row zero.
        free_noise0: (4, 4) white process noise density, base frame [SI^2 / s].
        free_noise1: (4, 4) extra density per (m/s)^2 of speed.
        wall_map: (4, 4) A_w on the wall frame (n, t, v_n, v_t); position columns
            must be [[1, 0], [0, 1], [0, 0], [0, 0]] (a contact does not depend on
            where along the rim it happens).
        wall_noise0, wall_noise1: (4, 4) contact noise in the wall frame, constant and
            per (m/s)^2 of the incoming speed.
        mallet_a: (4, 4) A_m on the puck's contact-frame state, position columns as
            for ``wall_map``.
        mallet_b: (4, 4) B_m on the mallet's contact-frame state; position columns zero.
        mallet_noise0, mallet_noise1: (4, 4) contact noise in the contact frame,
            constant and per (m/s)^2 of the relative speed.
    """

    free_generator: np.ndarray
    free_noise0: np.ndarray
    free_noise1: np.ndarray
    wall_map: np.ndarray
    wall_noise0: np.ndarray
    wall_noise1: np.ndarray
    mallet_a: np.ndarray
    mallet_b: np.ndarray
    mallet_noise0: np.ndarray
    mallet_noise1: np.ndarray

    def __post_init__(self) -> None:
        for f in self.__dataclass_fields__:
            shape = (5, 5) if f == "free_generator" else (4, 4)
            arr = _as_matrix(f"ModeParams.{f}", getattr(self, f), shape)
            if "noise" in f:
                arr = 0.5 * (arr + arr.T)
                if np.linalg.eigvalsh(arr).min() < -1e-12 * max(1.0, np.abs(arr).max()):
                    raise ModelError(f"ModeParams.{f} must be positive semi-definite")
            arr.setflags(write=False)
            object.__setattr__(self, f, arr)
        pass_pos = np.vstack([np.eye(2), np.zeros((2, 2))])
        for f in ("wall_map", "mallet_a"):
            if not np.allclose(getattr(self, f)[:, :2], pass_pos):
                raise ModelError(f"ModeParams.{f}: position columns must be [[I], [0]]")
        if not np.allclose(self.mallet_b[:, :2], 0.0):
            raise ModelError("ModeParams.mallet_b: position columns must be zero")
        if not np.allclose(self.free_generator[4], 0.0):
            raise ModelError("ModeParams.free_generator: last (affine) row must be zero")


# --------------------------------------------------------------------------- engine


def _norm_cdf(x: float) -> float:
    return 0.5 * math.erfc(-x / math.sqrt(2.0))


def _sym(p: np.ndarray) -> np.ndarray:
    return 0.5 * (p + np.swapaxes(p, -1, -2))


def _frames(normal: np.ndarray) -> np.ndarray:
    """[..., 4, 4] block rotation to (n, t) coordinates for unit normals [..., 2]."""
    n = normal
    rot = np.stack([n, np.stack([-n[..., 1], n[..., 0]], axis=-1)], axis=-2)  # rows n, t
    out = np.zeros(n.shape[:-1] + (4, 4))
    out[..., :2, :2] = rot
    out[..., 2:, 2:] = rot
    return out


def _psd_sqrt(q: np.ndarray) -> np.ndarray:
    """Batched symmetric square roots of PSD matrices [..., 4, 4]."""
    w, v = np.linalg.eigh(_sym(q))
    return v * np.sqrt(np.clip(w, 0.0, None))[..., None, :]


@dataclass
class _Prop:
    """Outcome of propagating a batch of states over one step (internal)."""

    s: np.ndarray
    cov: np.ndarray | None
    jac: np.ndarray | None
    mode: np.ndarray
    mallet_live: np.ndarray
    crossed: np.ndarray
    t_cross: np.ndarray
    s_cross: np.ndarray
    cov_cross: np.ndarray | None
    events: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    wall_tau: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [N] last rim contact
    wall_normal: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # [N, 2] normal
    wall_pre: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # [N, 4] state before
    wall_pre_cov: np.ndarray | None = None  # [N, 4, 4] covariance just before it


@dataclass
class _One:
    """Outcome of one filter step of one mean and covariance (internal; see ``_Prop``)."""

    mean: np.ndarray  # (4,)
    cov: np.ndarray  # (4, 4)
    jac: np.ndarray  # (4, 4)
    mode: Mode
    wall_tau: float = math.nan  # [s] time of the last rim contact in the step (nan if none)
    wall_normal: np.ndarray | None = None  # (2,) its inward normal
    wall_pre: np.ndarray | None = None  # (4,) the state just before it
    wall_pre_cov: np.ndarray | None = None  # (4, 4) the covariance just before it

    @classmethod
    def of(cls, prop: _Prop) -> _One:
        """Row 0 of a batch outcome with covariance and Jacobian."""
        return cls(mean=prop.s[0], cov=cast(np.ndarray, prop.cov)[0],
                   jac=cast(np.ndarray, prop.jac)[0], mode=Mode(int(prop.mode[0])),
                   wall_tau=float(prop.wall_tau[0]), wall_normal=prop.wall_normal[0],
                   wall_pre=prop.wall_pre[0], wall_pre_cov=cast(np.ndarray, prop.wall_pre_cov)[0])


def _horner(coef: list[float], t: float) -> tuple[float, float]:
    """Value and derivative at t of the polynomial sum_k coef[k] t^k."""
    val, der = coef[-1], 0.0
    for a in coef[-2::-1]:
        der = der * t + val
        val = val * t + a
    return val, der


class PiecewiseLinearPuckModel:
    """Piecewise-linear Gaussian puck model on a :class:`ModeParams` (see module doc).

    Args:
        table: table geometry (rims, goal mouth, radii; base frame from it).
        modes: the mode matrices.
        settings: contact geometry settings.

    Raises:
        ModelError: the free generator is too stiff for ``settings.max_substep``.
    """

    def __init__(
        self, table: TableGeometry, modes: ModeParams, settings: ContactSettings | None = None
    ) -> None:
        self.table = table
        self.modes = modes
        self.settings = settings if settings is not None else ContactSettings()
        gen = modes.free_generator
        if np.linalg.norm(gen, 2) * self.settings.max_substep > _FLOW_NORM_MAX:
            raise ModelError(
                f"free_generator norm {np.linalg.norm(gen, 2):.3g} 1/s is too large for "
                f"max_substep {self.settings.max_substep} s; lower contact.max_substep")
        self._gen4 = gen[:4, :4].copy()
        self._gen4_sq = self._gen4 @ self._gen4
        pw = [np.eye(5)]
        for k in range(1, _TAYLOR_TERMS):
            pw.append(pw[-1] @ gen / k)
        self._gpow = np.stack(pw)  # [K, 5, 5], G^k / k!
        centre = table.table_to_base(np.zeros(2))
        x_lim, y_lim = table.puck_bounds_table()
        self.centre_base = centre
        # inward normals and offsets: g = n . p - c >= 0 inside
        self._normals = np.array([[0.0, -1.0], [0.0, 1.0], [-1.0, 0.0], [1.0, 0.0]])
        self._offsets = np.array(
            [-(centre[1] + y_lim), centre[1] - y_lim, -(centre[0] + x_lim), centre[0] - x_lim])
        self._end = np.array([False, False, True, True])
        self._mouth = table.goal_half_width - self.settings.mouth_clearance
        self._contact_dist = table.puck_radius + table.mallet_radius
        self._x_out = table.x_rim - table.puck_radius + self.settings.out_tolerance
        self._cache: dict[tuple[float, bool], tuple[np.ndarray, ...]] = {}
        # scalar copies for _quiet_one: acceleration rows (vx, vy rows of G) and the rims
        self._gen_rows = [[float(v) for v in gen[i]] for i in (2, 3)]
        self._planes = [(float(n[0]), float(n[1]), float(c))
                        for n, c in zip(self._normals, self._offsets, strict=True)]
        self._centre_x = float(centre[0])
        self._centre_y = float(centre[1])
        # for _step_one: the flow's series as one matrix, the noise integral as a
        # polynomial in (tau, speed^2), and each rim's wall-frame matrices in the base frame
        self._gpow_flat = self._gpow.reshape(_TAYLOR_TERMS, 25)
        self._gpow_state, self._gpow_aff = self._gpow[:, :, :4].copy(), self._gpow[:, :, 4].copy()
        self._kpow = np.arange(_TAYLOR_TERMS)
        self._gen_aff = gen[:4, 4].copy()
        self._qd_poly = np.stack([
            c / f for q in (modes.free_noise0, modes.free_noise1)
            for c, f in zip(self._q_terms(q), (1.0, 2.0, 6.0), strict=True)]).reshape(6, 16)
        rims = _frames(self._normals)
        rims_t = np.swapaxes(rims, -1, -2)
        self._rim_map = rims_t @ modes.wall_map[None] @ rims  # [4, 4, 4], as _wall_jump's
        self._rim_noise0 = rims_t @ modes.wall_noise0[None] @ rims
        self._rim_noise1 = rims_t @ modes.wall_noise1[None] @ rims
        self._rim_grad = np.concatenate([self._normals, np.zeros((4, 2))], axis=1)
        self._end_rim = [bool(e) for e in self._end]
        eye = np.eye(4) * _EPS_DIFF
        self._fd_steps = np.concatenate([np.zeros((1, 4)), eye, -eye])  # as _mallet_jump's

    # ---- flow helpers
    def _derivs(self, s: np.ndarray) -> np.ndarray:
        """[K, N, 5] Taylor coefficients G^k/k! (s, 1)."""
        s_aug = np.concatenate([s, np.ones((s.shape[0], 1))], axis=1)
        return np.einsum("kij,nj->kni", self._gpow, s_aug)

    @staticmethod
    def _eval(d: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Flow at times tau [N, M] -> [N, M, 5]."""
        k = np.arange(d.shape[0])
        pw = tau[None] ** k[:, None, None]
        return np.einsum("knm,kni->nmi", pw, d)

    @staticmethod
    def _eval_rate(d: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Time derivative of the flow at tau [N, M] -> [N, M, 5]."""
        k = np.arange(1, d.shape[0])
        pw = k[:, None, None] * tau[None] ** (k - 1)[:, None, None]
        return np.einsum("knm,kni->nmi", pw, d[1:])

    def _phi(self, tau: np.ndarray) -> np.ndarray:
        """[N, 5, 5] exp(G tau)."""
        k = np.arange(self._gpow.shape[0])
        pw = tau[:, None] ** k[None]
        return np.einsum("nk,kij->nij", pw, self._gpow)

    def _field(self, s: np.ndarray) -> np.ndarray:
        """[N, 4] ds/dt of the free flow."""
        return s @ self._gen4.T + self.modes.free_generator[:4, 4]

    def _q_terms(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Coefficients (of tau, tau^2 / 2, tau^3 / 6) of the noise integral of density q."""
        g, g2 = self._gen4, self._gen4_sq
        gq = g @ q
        return q, gq + np.swapaxes(gq, -1, -2), g2 @ q + 2.0 * gq @ g.T + q @ g2.T

    def _q_discrete(self, tau: np.ndarray, speed2: np.ndarray) -> np.ndarray:
        """[N, 4, 4] integrated process noise over tau (third order in tau)."""
        q = self.modes.free_noise0[None] + speed2[:, None, None] * self.modes.free_noise1[None]
        first, second, third = self._q_terms(q)
        t = tau[:, None, None]
        return first * t + second * t**2 / 2.0 + third * t**3 / 6.0

    # ---- times of impact
    def _toi_planes(
        self, d: np.ndarray, normals: np.ndarray, offsets: np.ndarray,
        horizon: np.ndarray | None = None,
    ) -> np.ndarray:
        """First time each state reaches each plane n . p = c, moving outward.

        Args:
            d: [K, N, 5] flow coefficients.
            normals: [N, P, 2] or [P, 2] inward unit normals.
            offsets: [N, P] or [P] plane offsets.
            horizon: [N] [s] only times up to (about) this are refined; the others are
                quadratic estimates, which are beyond the horizon.

        Returns:
            [N, P] times (inf where none; 0 where already past the plane moving out).
        """
        normals = np.broadcast_to(normals, (d.shape[1],) + normals.shape[-2:])
        offsets = np.broadcast_to(offsets, normals.shape[:2])
        p0, v0, acc = d[0][:, :2], d[0][:, 2:4], d[1][:, 2:4]
        f0 = np.einsum("npi,ni->np", normals, p0) - offsets
        f1 = np.einsum("npi,ni->np", normals, v0)
        f2 = np.einsum("npi,ni->np", normals, acc)
        disc = f1 * f1 - 2.0 * f2 * f0
        sq = np.sqrt(np.clip(disc, 0.0, None))
        denom = -f1 + sq
        with np.errstate(divide="ignore", invalid="ignore"):
            tau = np.where((disc >= 0.0) & (denom > 0.0), 2.0 * f0 / denom, np.inf)
        tau = np.where(f0 <= 0.0, np.where(f1 < 0.0, 0.0, np.inf), tau)
        fin = np.isfinite(tau) & (tau > 0.0)
        if horizon is not None:
            fin &= tau <= _REFINE_MARGIN * horizon[:, None]
        rows = np.flatnonzero(fin.any(axis=1))
        if rows.size == 0:
            return tau
        dr, nr, orr, fr = d[:, rows], normals[rows], offsets[rows], fin[rows]
        tr = tau[rows]
        for _ in range(self.settings.toi_newton_iterations):
            tt = np.where(fr, tr, 0.0)
            st = self._eval(dr, tt)
            rt = self._eval_rate(dr, tt)
            g = np.einsum("npi,npi->np", nr, st[..., :2]) - orr
            gd = np.einsum("npi,npi->np", nr, rt[..., :2])
            ok = fr & (gd < 0.0)
            with np.errstate(divide="ignore", invalid="ignore"):
                tr = np.where(ok, np.clip(tt - g / gd, 0.0, None), tr)
        tau[rows] = tr
        return tau

    def _toi_mallet(
        self, d: np.ndarray, mal: np.ndarray, horizon: np.ndarray | None = None
    ) -> np.ndarray:
        """[N] first time the puck touches the moving mallet circle (inf if none)."""
        p0, v0 = d[0][:, :2], d[0][:, 2:4]
        pm, vm = mal[:, :2], mal[:, 2:4]
        rel = p0 - pm
        u = v0 - vm
        a = np.einsum("ni,ni->n", u, u)
        b = 2.0 * np.einsum("ni,ni->n", rel, u)
        c = np.einsum("ni,ni->n", rel, rel) - self._contact_dist**2
        disc = b * b - 4.0 * a * c
        sq = np.sqrt(np.clip(disc, 0.0, None))
        denom = -b + sq
        with np.errstate(divide="ignore", invalid="ignore"):
            tau = np.where((disc >= 0.0) & (b < 0.0) & (denom > 0.0), 2.0 * c / denom, np.inf)
        tau = np.where(c <= 0.0, np.where(b < 0.0, 0.0, np.inf), tau)
        fin = np.isfinite(tau) & (tau > 0.0)
        if horizon is not None:
            fin &= tau <= _REFINE_MARGIN * horizon
        for _ in range(self.settings.toi_newton_iterations if fin.any() else 0):
            if not fin.any():
                break
            tt = np.where(fin, tau, 0.0)[:, None]
            st = self._eval(d, tt)[:, 0]
            rt = self._eval_rate(d, tt)[:, 0]
            q = st[:, :2] - pm - vm * tt
            dist = np.linalg.norm(q, axis=1)
            with np.errstate(divide="ignore", invalid="ignore"):
                nrm = q / dist[:, None]
                h = dist - self._contact_dist
                hd = np.einsum("ni,ni->n", nrm, rt[:, :2] - vm)
                ok = fin & (hd < 0.0) & (dist > 0.0)
                tau = np.where(ok, np.clip(tt[:, 0] - h / hd, 0.0, None), tau)
        return tau

    # ---- contact maps
    def _wall_jump(self, s: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, ...]:
        """Post-contact states, saltation matrices and noise (base frame) at a rim."""
        t = _frames(normals)
        m = np.swapaxes(t, -1, -2) @ self.modes.wall_map[None] @ t
        s_post = np.einsum("nij,nj->ni", m, s)
        f_pre, f_post = self._field(s), self._field(s_post)
        grad = np.zeros_like(s)
        grad[:, :2] = normals
        den = np.einsum("ni,ni->n", grad, f_pre)
        num = f_post - np.einsum("nij,nj->ni", m, f_pre)
        safe = np.abs(den) > _GRAZING
        with np.errstate(divide="ignore", invalid="ignore"):
            corr = np.where(safe[:, None, None], num[:, :, None] * grad[:, None, :]
                            / den[:, None, None], 0.0)
        salt = m + corr
        speed2 = np.einsum("ni,ni->n", s[:, 2:], s[:, 2:])
        noise_w = (self.modes.wall_noise0[None]
                   + speed2[:, None, None] * self.modes.wall_noise1[None])
        noise = np.swapaxes(t, -1, -2) @ noise_w @ t
        return s_post, salt, noise

    def _mallet_map(self, s: np.ndarray, mal: np.ndarray) -> np.ndarray:
        """Post-contact puck states for puck states s [N, 4], mallets [N, 4]."""
        q = s[:, :2] - mal[:, :2]
        dist = np.linalg.norm(q, axis=1, keepdims=True)
        nrm = np.where(dist > 0.0, q / np.where(dist > 0.0, dist, 1.0), np.array([1.0, 0.0]))
        t = _frames(nrm)
        tt = np.swapaxes(t, -1, -2)
        w_p = np.einsum("nij,nj->ni", t, s)
        w_m = np.einsum("nij,nj->ni", t, mal)
        w_m[:, :2] = 0.0
        post = w_p @ self.modes.mallet_a.T + w_m @ self.modes.mallet_b.T
        # positions: the maps' position columns pass the position through unchanged
        return np.einsum("nij,nj->ni", tt, post)

    def _mallet_jump(self, s: np.ndarray, mal: np.ndarray) -> tuple[np.ndarray, ...]:
        """Post-contact states, saltation matrices and noise at a mallet contact."""
        n = s.shape[0]
        s_post = self._mallet_map(s, mal)
        eye = np.eye(4) * _EPS_DIFF
        sp = (s[:, None, :] + eye[None]).reshape(-1, 4)
        sm = (s[:, None, :] - eye[None]).reshape(-1, 4)
        mr = np.repeat(mal, 4, axis=0)
        k_mat = ((self._mallet_map(sp, mr) - self._mallet_map(sm, mr)).reshape(n, 4, 4)
                 / (2.0 * _EPS_DIFF))
        k_mat = np.swapaxes(k_mat, -1, -2)  # columns = perturbed coordinate
        vm = mal[:, 2:]
        e_p = np.vstack([np.eye(2), np.zeros((2, 2))])
        j_t = -np.einsum("nij,nj->ni", k_mat[:, :, :2] - e_p[None], vm)
        q = s[:, :2] - mal[:, :2]
        dist = np.linalg.norm(q, axis=1, keepdims=True)
        nrm = np.where(dist > 0.0, q / np.where(dist > 0.0, dist, 1.0), np.array([1.0, 0.0]))
        grad = np.zeros_like(s)
        grad[:, :2] = nrm
        f_pre, f_post = self._field(s), self._field(s_post)
        den = np.einsum("ni,ni->n", nrm, s[:, 2:] - vm)
        num = f_post - np.einsum("nij,nj->ni", k_mat, f_pre) - j_t
        safe = np.abs(den) > _GRAZING
        with np.errstate(divide="ignore", invalid="ignore"):
            corr = np.where(safe[:, None, None], num[:, :, None] * grad[:, None, :]
                            / den[:, None, None], 0.0)
        salt = k_mat + corr
        u = s[:, 2:] - vm
        speed2 = np.einsum("ni,ni->n", u, u)
        t = _frames(nrm)
        noise_c = (self.modes.mallet_noise0[None]
                   + speed2[:, None, None] * self.modes.mallet_noise1[None])
        noise = np.swapaxes(t, -1, -2) @ noise_c @ t
        return s_post, salt, noise

    def _free_mats(self, h: float, with_sqrt: bool = False) -> tuple[np.ndarray, ...]:
        """Cached (exp(G h), Qd0(h), Qd1(h)[, sqrt(Qd0), sqrt(Qd1)]) of a contact-free step."""
        hit = self._cache.get((h, with_sqrt))
        if hit is not None:
            return hit
        phi5 = self._phi(np.array([h]))[0]
        tau = np.array([h])
        qd0 = self._q_discrete(tau, np.zeros(1))[0]
        qd1 = self._q_discrete(tau, np.ones(1))[0] - qd0
        out: tuple[np.ndarray, ...] = (phi5, qd0, qd1)
        if with_sqrt:
            out = out + (_psd_sqrt(qd0), _psd_sqrt(qd1))
        if len(self._cache) >= _CACHE_SIZE:
            self._cache.clear()
        self._cache[(h, with_sqrt)] = out
        return out

    def _quiet(
        self, s: np.ndarray, h: float, mal: np.ndarray | None, live: np.ndarray,
        elapsed: np.ndarray, line_x: float | None, crossed: np.ndarray,
    ) -> np.ndarray:
        """[N] True where no contact or line crossing can happen within h (conservative).

        The distance to a rim over the step is at least its start value, plus h times
        the approach speed (when approaching), minus h^2 times the acceleration; to the
        mallet, the closest approach of the relative straight line, minus the same
        acceleration term and a margin. A puck moving away from a rim or the mallet
        stays quiet however close it is.
        """
        v = s[:, 2:]
        acc = np.linalg.norm(self._field(s)[:, 2:], axis=1)
        curve = h * h * acc * _REACH_MARGIN + _REACH_ABS
        gap = s[:, :2] @ self._normals.T - self._offsets
        approach = np.minimum(v @ self._normals.T, 0.0) * (h * _REACH_MARGIN)
        in_goal = np.abs(s[:, 0] - self.centre_base[0]) > self._x_out
        quiet = np.all(gap + approach > curve[:, None], axis=1) | in_goal
        if mal is not None and live.any():
            d = s[:, :2] - (mal[:, :2] + mal[:, 2:] * elapsed[:, None])
            u = v - mal[:, 2:]
            du = np.einsum("ni,ni->n", d, u)
            uu = np.einsum("ni,ni->n", u, u)
            t_min = np.clip(-du / np.maximum(uu, 1e-300), 0.0, h)
            dd = np.einsum("ni,ni->n", d, d)
            closest = np.sqrt(np.maximum(dd + t_min * (2.0 * du + t_min * uu), 0.0))
            margin = curve + (_REACH_MARGIN - 1.0) * h * np.sqrt(uu)
            quiet &= ~live | (closest - self._contact_dist > margin)
        if line_x is not None:
            reach = h * (np.linalg.norm(v, axis=1) + h * acc) * _REACH_MARGIN + _REACH_ABS
            quiet &= crossed | (np.abs(s[:, 0] - line_x) > reach)
        return quiet

    def _quiet_one(
        self, s: Sequence[float], h: float, mal: Sequence[float] | None
    ) -> bool:
        """:meth:`_quiet` for one state (x, y, vx, vy) and mallet now, in scalar arithmetic.

        Same test (no line); a filter calls it at every sample, where numpy's per-call
        overhead on (1, 4) arrays would dominate.
        """
        x, y, vx, vy = s
        gen = self._gen_rows
        ax = gen[0][0] * x + gen[0][1] * y + gen[0][2] * vx + gen[0][3] * vy + gen[0][4]
        ay = gen[1][0] * x + gen[1][1] * y + gen[1][2] * vx + gen[1][3] * vy + gen[1][4]
        curve = h * h * math.hypot(ax, ay) * _REACH_MARGIN + _REACH_ABS
        hm = h * _REACH_MARGIN
        in_goal = abs(x - self._centre_x) > self._x_out
        quiet = in_goal or all(nx * x + ny * y - c + min(nx * vx + ny * vy, 0.0) * hm > curve
                               for nx, ny, c in self._planes)
        if quiet and mal is not None:
            mx, my, mvx, mvy = mal
            dx, dy = x - mx, y - my
            ux, uy = vx - mvx, vy - mvy
            du, uu = dx * ux + dy * uy, ux * ux + uy * uy
            t_min = min(max(-du / uu, 0.0), h) if uu > 0.0 else 0.0
            closest = math.sqrt(max(dx * dx + dy * dy + t_min * (2.0 * du + t_min * uu), 0.0))
            margin = curve + (_REACH_MARGIN - 1.0) * h * math.sqrt(uu)
            quiet = closest - self._contact_dist > margin
        return quiet

    # ---- one step for one state (what a filter runs at every sample)
    def _flow_one(self, tau: float) -> np.ndarray:
        """(5, 5) exp(G tau) for one time: :meth:`_phi`, uncached."""
        return (tau ** self._kpow @ self._gpow_flat).reshape(5, 5)

    def _q_one(self, tau: float, speed2: float) -> np.ndarray:
        """(4, 4) :meth:`_q_discrete` for one time and squared speed."""
        t2 = tau * tau
        t3 = t2 * tau
        return (np.array([tau, t2, t3, speed2 * tau, speed2 * t2, speed2 * t3])
                @ self._qd_poly).reshape(4, 4)

    def _toi_rims_one(self, d: list[list[float]], horizon: float) -> list[float]:
        """:meth:`_toi_planes` on the four rims for one state, in scalar arithmetic.

        With the rules :meth:`_propagate` adds: no end-rim contact inside the goal
        mouth, none at all once the puck is in a goal.

        Args:
            d: the state's flow coefficients (``_derivs`` of it, K x 5).
            horizon: [s] the rest of the sub-step (times up to 1.5 x it are refined).

        Returns:
            Four times of impact [s], inf where none.
        """
        x, y, vx, vy = d[0][:4]
        if abs(x - self._centre_x) > self._x_out:
            return [math.inf] * 4
        ax, ay = d[1][2], d[1][3]
        out = []
        for (nx, ny, c), end in zip(self._planes, self._end_rim, strict=True):
            f0 = nx * x + ny * y - c
            f1 = nx * vx + ny * vy
            if f0 <= 0.0:  # past the plane: now if moving out, never if moving in
                tau = 0.0 if f1 < 0.0 else math.inf
            else:
                f2 = nx * ax + ny * ay
                disc = f1 * f1 - 2.0 * f2 * f0
                denom = -f1 + math.sqrt(max(disc, 0.0))
                tau = 2.0 * f0 / denom if disc >= 0.0 and denom > 0.0 else math.inf
            if 0.0 < tau <= _REFINE_MARGIN * horizon:
                gap = [nx * dk[0] + ny * dk[1] for dk in d]  # n . p(t) - c as a series
                gap[0] = f0
                for _ in range(self.settings.toi_newton_iterations):
                    g, g_dot = _horner(gap, tau)
                    if g_dot < 0.0:
                        tau = max(tau - g / g_dot, 0.0)
            if end and tau <= horizon:
                y_hit = _horner([dk[1] for dk in d], tau)[0]
                if abs(y_hit - self._centre_y) <= self._mouth:
                    tau = math.inf
            out.append(tau)
        return out

    def _toi_mallet_one(
        self, d: list[list[float]], mal: Sequence[float], horizon: float
    ) -> float:
        """:meth:`_toi_mallet` for one state and the mallet (x, y, vx, vy) now, scalar."""
        x, y, vx, vy = d[0][:4]
        mx, my, mvx, mvy = mal
        rx, ry, ux, uy = x - mx, y - my, vx - mvx, vy - mvy
        b = 2.0 * (rx * ux + ry * uy)
        c = rx * rx + ry * ry - self._contact_dist**2
        if c <= 0.0:  # touching: now if closing, never if separating
            return 0.0 if b < 0.0 else math.inf
        a = ux * ux + uy * uy
        disc = b * b - 4.0 * a * c
        denom = -b + math.sqrt(max(disc, 0.0))
        tau = 2.0 * c / denom if disc >= 0.0 and b < 0.0 and denom > 0.0 else math.inf
        if 0.0 < tau <= _REFINE_MARGIN * horizon:
            px_series, py_series = [dk[0] for dk in d], [dk[1] for dk in d]
            for _ in range(self.settings.toi_newton_iterations):
                px, px_dot = _horner(px_series, tau)
                py, py_dot = _horner(py_series, tau)
                qx, qy = px - mx - mvx * tau, py - my - mvy * tau
                dist = math.sqrt(qx * qx + qy * qy)
                if dist > 0.0:
                    h_dot = qx / dist * (px_dot - mvx) + qy / dist * (py_dot - mvy)
                    if h_dot < 0.0:
                        tau = max(tau - (dist - self._contact_dist) / h_dot, 0.0)
        return tau

    def _rim_jump_one(self, s: np.ndarray, rim: int) -> tuple[np.ndarray, ...]:
        """:meth:`_wall_jump` for one state at rim ``rim``, its frame matrices precomputed."""
        m = self._rim_map[rim]
        s_post = m @ s
        f_pre = self._gen4 @ s + self._gen_aff
        f_post = self._gen4 @ s_post + self._gen_aff
        grad = self._rim_grad[rim]
        den = float(grad @ f_pre)
        # saltation: the map plus the term of the contact time moving with the state
        salt = m + (f_post - m @ f_pre)[:, None] * grad / den if abs(den) > _GRAZING else m
        speed2 = float(s[2:] @ s[2:])
        return s_post, salt, self._rim_noise0[rim] + speed2 * self._rim_noise1[rim]

    def _mallet_jump_one(self, s: np.ndarray, mal: np.ndarray) -> tuple[np.ndarray, ...]:
        """:meth:`_mallet_jump` for one state: the same map, central differences and
        saltation, the nine evaluations of the map in one call."""
        post = self._mallet_map(s + self._fd_steps, np.repeat(mal[None], 9, axis=0))
        s_post = post[0]
        k_mat = (post[1:5] - post[5:]).T / (2.0 * _EPS_DIFF)  # columns = perturbed coordinate
        vm = mal[2:]
        k_pos = k_mat[:, :2].copy()
        k_pos[0, 0] -= 1.0
        k_pos[1, 1] -= 1.0
        j_t = -(k_pos @ vm)
        qx, qy = float(s[0] - mal[0]), float(s[1] - mal[1])
        dist = math.sqrt(qx * qx + qy * qy)
        nx, ny = (qx / dist, qy / dist) if dist > 0.0 else (1.0, 0.0)
        grad = np.array([nx, ny, 0.0, 0.0])
        f_pre = self._gen4 @ s + self._gen_aff
        f_post = self._gen4 @ s_post + self._gen_aff
        u = s[2:] - vm
        den = nx * float(u[0]) + ny * float(u[1])
        salt = k_mat
        if abs(den) > _GRAZING:
            salt = k_mat + (f_post - k_mat @ f_pre - j_t)[:, None] * grad / den
        rot = np.array([[nx, ny, 0.0, 0.0], [-ny, nx, 0.0, 0.0],
                        [0.0, 0.0, nx, ny], [0.0, 0.0, -ny, nx]])  # as _frames
        speed2 = float(u @ u)
        noise_c = self.modes.mallet_noise0 + speed2 * self.modes.mallet_noise1
        return s_post, salt, rot.T @ noise_c @ rot

    def _step_one(
        self, s0: np.ndarray, p0: np.ndarray, dt: float, mallet: np.ndarray | None
    ) -> _One:
        """:meth:`_propagate` of one mean and covariance, with Jacobian, in scalar arithmetic.

        What :meth:`step` runs when a step may meet a rim or the mallet: the batch
        engine's sub-steps, quiet test, times of impact, event order and contact maps
        (no line, no sampling), on floats and 4 x 4 arrays, where numpy's per-call
        overhead on (1, ...) arrays would dominate. Equal to the batch engine to
        rounding; after a mallet contact the covariance and Jacobian only to ~1e-9
        relative, the rounding noise of the contact map's central differences.

        Args:
            s0: (4,) finite state.
            p0: (4, 4) covariance.
            dt: [s] finite step, > 0.
            mallet: (4,) finite mallet (x, y, vx, vy) at the start of the step, or None.
        """
        cfg = self.settings
        s, p, jac = np.array(s0, dtype=float), np.array(p0, dtype=float), np.eye(4)
        out = _One(mean=s, cov=p, jac=jac, mode=Mode.FREE)
        mal = None if mallet is None else [float(v) for v in mallet]  # None after its contact
        n_sub = max(1, math.ceil(dt / cfg.max_substep - 1e-9))
        h = dt / n_sub
        for i_sub in range(n_sub):
            elapsed, rest = i_sub * h, h
            s_list = s.tolist()
            mal_now = None if mal is None else [
                mal[0] + mal[2] * elapsed, mal[1] + mal[3] * elapsed, mal[2], mal[3]]
            if self._quiet_one(s_list, h, mal_now):
                # no contact can happen within h: one cached linear step
                phi5, qd0, qd1 = self._free_mats(h)
                phi = phi5[:4, :4]
                jac = phi @ jac
                p = phi @ p @ phi.T + qd0 + (s_list[2] * s_list[2] + s_list[3] * s_list[3]) * qd1
                p = 0.5 * (p + p.T)
                s = phi @ s + phi5[:4, 4]
                continue
            for it in range(cfg.max_events_per_step + 1):
                # free flow to the first contact (rims 0-3, mallet 4) or the sub-step's end
                d = self._gpow_state @ s + self._gpow_aff  # [K, 5], _derivs of s
                event, tau = -1, math.inf
                if it < cfg.max_events_per_step:
                    dl = d.tolist()
                    taus = self._toi_rims_one(dl, rest)
                    if mal is not None:
                        mal_now = [mal[0] + mal[2] * elapsed, mal[1] + mal[3] * elapsed,
                                   mal[2], mal[3]]
                        taus.append(self._toi_mallet_one(dl, mal_now, rest))
                    for k, t_k in enumerate(taus):  # the first of the earliest, as argmin
                        if t_k < tau:
                            event, tau = k, t_k
                if not tau <= rest:
                    event, tau = -1, rest
                phi5 = self._flow_one(tau)
                phi = phi5[:4, :4]
                jac = phi @ jac
                p = phi @ p @ phi.T + self._q_one(tau, float(s[2:] @ s[2:]))
                p = 0.5 * (p + p.T)
                s = phi @ s + phi5[:4, 4]
                elapsed += tau
                rest -= tau
                if event < 0:
                    break
                # the contact map
                if event < 4:
                    out.wall_tau, out.wall_normal = elapsed, self._normals[event].copy()
                    out.wall_pre, out.wall_pre_cov = s, p
                    s_post, salt, noise = self._rim_jump_one(s, event)
                    out.mode = max(out.mode, Mode.WALL)
                else:
                    m = cast(list[float], mal)  # event 4 is there only with a mallet
                    mal_hit = np.array([m[0] + m[2] * elapsed, m[1] + m[3] * elapsed, m[2], m[3]])
                    s_post, salt, noise = self._mallet_jump_one(s, mal_hit)
                    mal = None
                    out.mode = Mode.MALLET
                jac = salt @ jac
                p = salt @ p @ salt.T + noise
                p = 0.5 * (p + p.T)
                s = s_post
                if not rest > 0.0:
                    break
        out.mean, out.cov, out.jac = s, p, jac
        return out

    # ---- one step for a batch
    def _propagate(
        self,
        s: np.ndarray,
        dt: float,
        *,
        mallet: np.ndarray | None = None,
        mallet_live: np.ndarray | None = None,
        cov: np.ndarray | None = None,
        want_jac: bool = False,
        rng: np.random.Generator | None = None,
        line_x: float | None = None,
        line_sign: np.ndarray | None = None,
        crossed: np.ndarray | None = None,
    ) -> _Prop:
        n = s.shape[0]
        s = np.array(s, dtype=float)
        p = None if cov is None else np.array(cov, dtype=float)
        jac = np.repeat(np.eye(4)[None], n, axis=0) if want_jac else None
        mode = np.zeros(n, dtype=int)
        events = np.zeros(n, dtype=int)
        mal = None if mallet is None else np.array(mallet, dtype=float)
        live = (np.zeros(n, bool) if mal is None
                else (np.ones(n, bool) if mallet_live is None else mallet_live.copy()))
        crossed = np.zeros(n, bool) if crossed is None else crossed.copy()
        t_cross = np.full(n, np.nan)
        s_cross = np.full((n, 4), np.nan)
        cov_cross = None if p is None else np.full((n, 4, 4), np.nan)
        w_tau, w_nrm = np.full(n, np.nan), np.full((n, 2), np.nan)
        w_pre = np.full((n, 4), np.nan)
        w_pre_cov = None if p is None else np.full((n, 4, 4), np.nan)
        if not (dt > 0.0) or n == 0:
            return _Prop(s, p, jac, mode, live, crossed, t_cross, s_cross, cov_cross, events,
                         w_tau, w_nrm, w_pre, w_pre_cov)
        n_sub = max(1, math.ceil(dt / self.settings.max_substep - 1e-9))
        h = dt / n_sub
        x_out = self._x_out
        for i_sub in range(n_sub):
            r = np.full(n, h)
            elapsed = np.full(n, i_sub * h)
            active = ~self._quiet(s, h, mal, live, elapsed, line_x, crossed)
            quiet = np.flatnonzero(~active)
            if quiet.size:
                # no contact can happen within h: one cached linear step
                mats = self._free_mats(h, with_sqrt=rng is not None)
                phi5, qd0, qd1 = mats[:3]
                phi = phi5[:4, :4]
                sq = s[quiet]
                speed2 = np.einsum("ni,ni->n", sq[:, 2:], sq[:, 2:])
                s_new = sq @ phi.T + phi5[:4, 4]
                if jac is not None:
                    jac[quiet] = phi @ jac[quiet]
                if p is not None:
                    p[quiet] = _sym(phi @ p[quiet] @ phi.T + qd0 + speed2[:, None, None] * qd1)
                if rng is not None:
                    sq0, sq1 = mats[3:]
                    z = rng.standard_normal((quiet.size, 2, 4))
                    s_new = s_new + z[:, 0] @ sq0.T + np.sqrt(speed2)[:, None] * (z[:, 1] @ sq1.T)
                s[quiet] = s_new
            for it in range(self.settings.max_events_per_step + 1):
                idx = np.flatnonzero(active)
                if idx.size == 0:
                    break
                si = s[idx]
                d = self._derivs(si)
                m_i = idx.size
                taus = np.full((m_i, 6), np.inf)
                if it < self.settings.max_events_per_step:
                    ri = r[idx]
                    tp = self._toi_planes(d, self._normals, self._offsets, ri)
                    # end rims: no contact inside the goal mouth
                    end_hit = (tp[:, 2:] <= ri[:, None])
                    if end_hit.any():
                        st = self._eval(d, np.where(end_hit, tp[:, 2:], 0.0))
                        in_mouth = np.abs(st[..., 1] - self.centre_base[1]) <= self._mouth
                        tp[:, 2:] = np.where(end_hit & in_mouth, np.inf, tp[:, 2:])
                    tp[np.abs(si[:, 0] - self.centre_base[0]) > x_out] = np.inf
                    taus[:, :4] = tp
                    if mal is not None and live[idx].any():
                        mal_now = mal[idx].copy()
                        mal_now[:, :2] += mal_now[:, 2:] * elapsed[idx, None]
                        tm = self._toi_mallet(d, mal_now, ri)
                        taus[:, 4] = np.where(live[idx], tm, np.inf)
                    if line_x is not None and line_sign is not None:
                        ln = np.zeros((m_i, 1, 2))
                        ln[:, 0, 0] = line_sign[idx]
                        tl = self._toi_planes(d, ln, (line_sign[idx] * line_x)[:, None], ri)[:, 0]
                        taus[:, 5] = np.where(crossed[idx], np.inf, tl)
                kind = np.argmin(taus, axis=1)
                tmin = taus[np.arange(m_i), kind]
                ev = tmin <= r[idx]
                seg = np.where(ev, tmin, r[idx])
                s_new = self._eval(d, seg[:, None])[:, 0, :4]
                if p is not None or jac is not None or rng is not None:
                    if p is not None or jac is not None:
                        phi = self._phi(seg)[:, :4, :4]
                    speed2 = np.einsum("ni,ni->n", si[:, 2:], si[:, 2:])
                    qd = self._q_discrete(seg, speed2)
                    if jac is not None:
                        jac[idx] = phi @ jac[idx]
                    if p is not None:
                        p[idx] = _sym(phi @ p[idx] @ np.swapaxes(phi, -1, -2) + qd)
                    if rng is not None:
                        s_new = s_new + np.einsum("nij,nj->ni", _psd_sqrt(qd),
                                                  rng.standard_normal((m_i, 4)))
                s[idx] = s_new
                elapsed[idx] += seg
                r[idx] -= seg
                # contacts
                if not ev.any():
                    active[idx] = False
                    continue
                for group in (Mode.WALL, Mode.MALLET):
                    sel = ev & ((kind <= 3) if group == Mode.WALL else (kind == 4))
                    if not sel.any():
                        continue
                    gi = idx[sel]
                    if group == Mode.WALL:
                        w_tau[gi], w_pre[gi] = elapsed[gi], s[gi]
                        w_nrm[gi] = self._normals[kind[sel]]
                        if p is not None and w_pre_cov is not None:
                            w_pre_cov[gi] = p[gi]
                        s_post, salt, noise = self._wall_jump(s[gi], self._normals[kind[sel]])
                    else:
                        mal_now = mal[gi].copy()  # type: ignore[index]
                        mal_now[:, :2] += mal_now[:, 2:] * elapsed[gi, None]
                        s_post, salt, noise = self._mallet_jump(s[gi], mal_now)
                        live[gi] = False
                    if jac is not None:
                        jac[gi] = salt @ jac[gi]
                    if p is not None:
                        p[gi] = _sym(salt @ p[gi] @ np.swapaxes(salt, -1, -2) + noise)
                    if rng is not None:
                        s_post = s_post + np.einsum("nij,nj->ni", _psd_sqrt(noise),
                                                    rng.standard_normal((gi.size, 4)))
                    s[gi] = s_post
                    mode[gi] = np.maximum(mode[gi], int(group))
                    events[gi] += 1
                sel = ev & (kind == 5)
                if sel.any():
                    gi = idx[sel]
                    crossed[gi] = True
                    t_cross[gi] = elapsed[gi]
                    s_cross[gi] = s[gi]
                    if p is not None and cov_cross is not None:
                        cov_cross[gi] = p[gi]
                active[idx] = ev & (r[idx] > 0.0)
        return _Prop(s, p, jac, mode, live, crossed, t_cross, s_cross, cov_cross, events,
                     w_tau, w_nrm, w_pre, w_pre_cov)

    # ---- public API
    def free_transition(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Contact-free flow over ``dt`` [s] (may be negative): ``s' = A s + b``.

        Returns:
            (A (4, 4), b (4,)).
        """
        phi = sla.expm(self.modes.free_generator * float(dt))
        return phi[:4, :4].copy(), phi[:4, 4].copy()

    def step(
        self,
        mean: np.ndarray,
        cov: np.ndarray,
        dt: float,
        mallet: MalletState | None = None,
        *,
        mix_contacts: bool = False,
    ) -> StepResult:
        """Predict mean and covariance over ``dt`` [s], contacts split inside the step.

        Args:
            mean: (4,) state, base frame.
            cov: (4, 4) covariance.
            dt: [s] step; ``dt <= 0`` returns the inputs unchanged.
            mallet: our mallet at the start of the step (constant velocity), or None.
            mix_contacts: when the step ends so close to a rim contact (just before or
                just after it) that the belief straddles it, return the moments of the
                two-branch mixture (bounced / not yet) instead of the mean's branch
                (what a filter wants; the Jacobian stays the mean's branch).

        Returns:
            The predicted mean, covariance, mode and the step's Jacobian.
        """
        s = np.asarray(mean, dtype=float).reshape(4)
        p = np.asarray(cov, dtype=float).reshape(4, 4)
        mal = None if mallet is None else mallet.as_vector()
        dt = float(dt)
        s_list = s.tolist()
        mal_list = None if mal is None else mal.tolist()
        if 0.0 < dt <= self.settings.max_substep and self._quiet_one(s_list, dt, mal_list):
            phi5, qd0, qd1 = self._free_mats(dt)
            phi = phi5[:4, :4]
            v = s[2:]
            p_new = phi @ p @ phi.T + qd0 + float(v @ v) * qd1
            m_new, p_new = phi @ s + phi5[:4, 4], 0.5 * (p_new + p_new.T)
            if mix_contacts:
                m_new, p_new = self._mix_ahead(m_new, p_new)
            return StepResult(mean=m_new, cov=p_new, mode=Mode.FREE, jacobian=phi.copy())
        finite = math.isfinite(dt) and all(map(math.isfinite, s_list)) and (
            mal_list is None or all(map(math.isfinite, mal_list)))
        if finite and dt > 0.0:
            out = self._step_one(s, p, dt, mal)
        else:  # the batch engine's answer to odd input (and dt <= 0: the input unchanged)
            out = _One.of(self._propagate(s[None], dt, mallet=None if mal is None else mal[None],
                                          cov=p[None], want_jac=True))
        return self._step_result(out, dt, mix_contacts)

    def _step_result(self, out: _One, dt: float, mix_contacts: bool) -> StepResult:
        """:meth:`step`'s answer from the mean's branch (mixed as ``mix_contacts`` says)."""
        m_new, p_new = out.mean, out.cov
        if mix_contacts and dt > 0.0:
            if math.isfinite(out.wall_tau):
                m_new, p_new = self._mix_behind(m_new, p_new, out, dt)
            else:
                m_new, p_new = self._mix_ahead(m_new, p_new)
        return StepResult(mean=m_new, cov=p_new, mode=out.mode, jacobian=out.jac)

    def _mix_sigma_tau(self, cov: np.ndarray, nrm: np.ndarray, vn: float) -> float:
        return math.sqrt(max(float(nrm @ cov[:2, :2] @ nrm), 0.0)) / abs(vn)

    @staticmethod
    def _mixture(p_alt: float, m_a: np.ndarray, c_a: np.ndarray, m_b: np.ndarray,
                 c_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = m_a - m_b
        mean = (1.0 - p_alt) * m_a + p_alt * m_b
        cov = (1.0 - p_alt) * c_a + p_alt * c_b + p_alt * (1.0 - p_alt) * np.outer(d, d)
        return mean, _sym(cov)

    def _mix_behind(self, mean: np.ndarray, cov: np.ndarray, out: _One,
                    dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The mean met a rim late in the step: mix in the branch that has not yet."""
        tau = out.wall_tau
        nrm, pre = cast(np.ndarray, out.wall_normal), cast(np.ndarray, out.wall_pre)
        p_pre = cast(np.ndarray, out.wall_pre_cov)
        vn = float(nrm @ pre[2:])
        rest = dt - tau
        if vn >= 0.0 or rest <= 0.0 or rest > self.settings.max_substep:
            return mean, cov
        sig = self._mix_sigma_tau(p_pre, nrm, vn)
        p_alt = float(_norm_cdf(-rest / sig)) if sig > 0.0 else 0.0
        if p_alt < self.settings.mix_min_probability:
            return mean, cov
        phi5 = self._flow_one(rest)  # a one-off duration: not for _free_mats' cache
        phi = phi5[:4, :4]
        m_b = phi @ pre + phi5[:4, 4]
        c_b = phi @ p_pre @ phi.T + self._q_one(rest, float(pre[2:] @ pre[2:]))
        return self._mixture(p_alt, mean, cov, m_b, c_b)

    def _mix_ahead(self, mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The mean is just short of a rim: mix in the branch that already bounced."""
        if abs(mean[0] - self.centre_base[0]) > self.table.x_rim - self.table.puck_radius:
            return mean, cov
        gap = self._normals @ mean[:2] - self._offsets
        vn = self._normals @ mean[2:]
        best, best_p, best_ta = -1, 0.0, 0.0
        for i in range(4):
            if vn[i] >= 0.0 or gap[i] < 0.0:
                continue
            ta = gap[i] / -vn[i]
            sig = self._mix_sigma_tau(cov, self._normals[i], float(vn[i]))
            # only a contact due within one sub-step (the flow's series holds that far)
            if sig <= 0.0 or ta > _MIX_SIGMAS * sig or ta > self.settings.max_substep:
                continue
            if self._end[i]:
                y_hit = mean[1] + mean[3] * ta
                if abs(y_hit - self.centre_base[1]) <= self._mouth:
                    continue
            p_alt = float(_norm_cdf(-ta / sig))
            if p_alt > best_p:
                best, best_p, best_ta = i, p_alt, ta
        if best < 0 or best_p < self.settings.mix_min_probability:
            return mean, cov
        fwd = self._flow_one(best_ta)  # one-off durations: not for _free_mats' cache
        back = self._flow_one(-best_ta)
        s_c = fwd[:4, :4] @ mean + fwd[:4, 4]
        c_c = fwd[:4, :4] @ cov @ fwd[:4, :4].T
        s_post, salt, noise = self._rim_jump_one(s_c, best)
        m_b = back[:4, :4] @ s_post + back[:4, 4]
        c_b = back[:4, :4] @ (salt @ c_c @ salt.T + noise) @ back[:4, :4].T
        return self._mixture(best_p, mean, cov, m_b, c_b)

    def step_batch(
        self, means: np.ndarray, covs: np.ndarray, dt: float, mallets: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`step` for a batch: means [N, 4], covs [N, 4, 4], mallets [N, 4] or None.

        Returns:
            (means [N, 4], covs [N, 4, 4], modes [N]).
        """
        out = self._propagate(np.asarray(means, float).reshape(-1, 4), float(dt),
                              mallet=None if mallets is None else np.asarray(mallets, float),
                              cov=np.asarray(covs, float).reshape(-1, 4, 4))
        return out.s, cast(np.ndarray, out.cov), out.mode

    def _line_sign(self, x0: np.ndarray, until_x: float) -> np.ndarray:
        return np.where(x0 >= until_x, 1.0, -1.0)

    def rollout(
        self,
        mean: np.ndarray,
        cov: np.ndarray,
        *,
        horizon: float,
        dt: float,
        until_x: float | None = None,
        mallet: MalletState | None = None,
    ) -> Rollout:
        """Roll mean and covariance out with contacts.

        Args:
            mean: (4,) start state, base frame.
            cov: (4, 4) start covariance.
            horizon: [s] how far ahead.
            dt: [s] step (the last step may be shorter to end at the horizon).
            until_x: stop after the step in which the mean crosses x = until_x
                (base frame [m]; either direction, from the side the mean starts on).
            mallet: our mallet (constant velocity) until its first contact.

        Returns:
            The :class:`Rollout` (K = number of steps + 1 samples).
        """
        s = np.asarray(mean, dtype=float).reshape(1, 4).copy()
        p = _sym(np.asarray(cov, dtype=float).reshape(1, 4, 4))
        mal = None if mallet is None else mallet.as_vector()[None]
        live = None if mal is None else np.ones(1, bool)
        sign = None if until_x is None else self._line_sign(s[:, 0], until_x)
        n_steps = max(0, math.ceil(horizon / dt - 1e-9)) if dt > 0 and horizon > 0 else 0
        ts, ms, cs, modes = [0.0], [s[0].copy()], [p[0].copy()], [int(Mode.FREE)]
        crossed = np.zeros(1, bool)
        t_cross, s_cross, c_cross = math.nan, np.full(4, np.nan), np.full((4, 4), np.nan)
        t = 0.0
        for _ in range(n_steps):
            h = min(dt, horizon - t)
            out = self._propagate(s, h, mallet=mal, mallet_live=live, cov=p, line_x=until_x,
                                  line_sign=sign, crossed=crossed)
            s, p, live = out.s, cast(np.ndarray, out.cov), out.mallet_live
            if out.crossed[0] and not crossed[0]:
                t_cross = t + float(out.t_cross[0])
                s_cross = out.s_cross[0].copy()
                c_cross = out.cov_cross[0].copy() if out.cov_cross is not None else c_cross
            crossed = out.crossed
            t += h
            ts.append(t)
            ms.append(s[0].copy())
            cs.append(p[0].copy())
            modes.append(int(out.mode[0]))
            if crossed[0]:
                break
        return Rollout(t=np.array(ts), mean=np.array(ms), cov=np.array(cs),
                       modes=np.array(modes, dtype=int), crossed=bool(crossed[0]),
                       t_cross=t_cross, state_cross=s_cross, cov_cross=c_cross)

    def sample_rollouts(
        self,
        mean: np.ndarray,
        cov: np.ndarray,
        n: int,
        rng: np.random.Generator,
        *,
        horizon: float,
        dt: float,
        until_x: float | None = None,
        mallet: MalletState | None = None,
    ) -> SampleRollouts:
        """Monte-Carlo rollouts: ``n`` samples of N(mean, cov), process noise sampled.

        Stops early once every sample crossed ``until_x`` (base frame [m]); the side to
        cross from is the one the mean starts on, samples starting past it count as
        crossed at t = 0.

        Returns:
            The :class:`SampleRollouts`.
        """
        mu = np.asarray(mean, dtype=float).reshape(4)
        s = mu[None] + rng.standard_normal((n, 4)) @ _psd_sqrt(np.asarray(cov, float)).T
        return self.rollout_states(s, rng, horizon=horizon, dt=dt, until_x=until_x,
                                   mallet=mallet, side_x=float(mu[0]))

    def rollout_states(
        self,
        states: np.ndarray,
        rng: np.random.Generator | None,
        *,
        horizon: float,
        dt: float,
        until_x: float | None = None,
        mallet: MalletState | None = None,
        side_x: float | None = None,
    ) -> SampleRollouts:
        """Roll a batch of given states out together (one vectorised pass).

        Args:
            states: (n, 4) start states, base frame.
            rng: process noise source, or None for the noise-free mean dynamics.
            horizon: [s] how far ahead.
            dt: [s] step.
            until_x: line x = until_x [m] whose first crossing is recorded; stops
                early once every state crossed.
            mallet: our mallet (constant velocity) until its first contact per state.
            side_x: x of the side the crossing is counted from (default: each state's
                own start x).

        Returns:
            The :class:`SampleRollouts` of these states.
        """
        s = np.array(states, dtype=float).reshape(-1, 4)
        n = s.shape[0]
        mal = None if mallet is None else np.repeat(mallet.as_vector()[None], n, axis=0)
        live = None if mal is None else np.ones(n, bool)
        crossed = np.zeros(n, bool)
        t_cross = np.full(n, np.nan)
        s_cross = np.full((n, 4), np.nan)
        sign = None
        if until_x is not None:
            ref = s[:, 0] if side_x is None else np.full(n, side_x)
            sign = np.where(ref >= until_x, 1.0, -1.0)
            past = sign * (s[:, 0] - until_x) <= 0.0
            crossed[past] = True
            t_cross[past] = 0.0
            s_cross[past] = s[past]
        n_steps = max(0, math.ceil(horizon / dt - 1e-9)) if dt > 0 and horizon > 0 else 0
        ts, states = [0.0], [s.copy()]
        t = 0.0
        for _ in range(n_steps):
            if until_x is not None and crossed.all():
                break
            h = min(dt, horizon - t)
            out = self._propagate(s, h, mallet=mal, mallet_live=live, rng=rng, line_x=until_x,
                                  line_sign=sign, crossed=crossed)
            new = out.crossed & ~crossed
            t_cross[new] = t + out.t_cross[new]
            s_cross[new] = out.s_cross[new]
            s, live, crossed = out.s, out.mallet_live, out.crossed
            t += h
            ts.append(t)
            states.append(s.copy())
        return SampleRollouts(t=np.array(ts), states=np.stack(states, axis=1), crossed=crossed,
                              t_cross=t_cross, y_cross=s_cross[:, 1], v_cross=s_cross[:, 2:])

    def simulate(
        self,
        states: np.ndarray,
        *,
        steps: int,
        dt: float,
        rng: np.random.Generator | None,
        mallets: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Simulate the stochastic model (synthetic ground truth, data for tests).

        Args:
            states: (N, 4) or (4,) start states, base frame.
            steps: number of steps.
            dt: [s] step.
            rng: process noise source; None simulates the mean dynamics.
            mallets: (N, K, 4) or (N, 4) mallet (x, y, vx, vy) per step (or fixed
                over time, moving at its velocity), or None.

        Returns:
            (states (N, steps + 1, 4), modes (N, steps + 1)); modes[:, k] is the mode of
            the step that ended at sample k (0 at k = 0).
        """
        s = np.asarray(states, dtype=float).reshape(-1, 4).copy()
        n = s.shape[0]
        out = np.zeros((n, steps + 1, 4))
        modes = np.zeros((n, steps + 1), dtype=int)
        out[:, 0] = s
        mal_seq = None if mallets is None else np.asarray(mallets, dtype=float)
        for k in range(steps):
            mal = None
            if mal_seq is not None:
                if mal_seq.ndim == 3:
                    mal = mal_seq[:, k]
                else:
                    mal = mal_seq.copy()
                    mal[:, :2] += mal[:, 2:] * (k * dt)
            res = self._propagate(s, dt, mallet=mal, rng=rng)
            s = res.s
            out[:, k + 1] = s
            modes[:, k + 1] = res.mode
        return out, modes

    def mallet_contact(
        self, puck: np.ndarray, mallet: MalletState
    ) -> tuple[np.ndarray, np.ndarray]:
        """Post-contact puck state of the mallet mode, for planners.

        The contact normal points from the mallet centre to the puck centre (the two
        need not be exactly ``r_p + r_m`` apart). If the relative normal velocity
        does not close the gap, there is no contact: the puck comes back unchanged
        with a zero covariance.

        Args:
            puck: (4,) puck state at the contact, base frame.
            mallet: mallet state at the contact.

        Returns:
            (mean (4,), cov (4, 4)) of the puck just after the contact.
        """
        s = np.asarray(puck, dtype=float).reshape(1, 4)
        mal = mallet.as_vector()[None]
        q = s[0, :2] - mal[0, :2]
        dist = float(np.linalg.norm(q))
        nrm = q / dist if dist > 0.0 else np.array([1.0, 0.0])
        if float(nrm @ (s[0, 2:] - mal[0, 2:])) >= 0.0:
            return s[0].copy(), np.zeros((4, 4))
        s_post, _, noise = self._mallet_jump(s, mal)
        return s_post[0], _sym(noise[0])


class PhysicsPuckModel(PiecewiseLinearPuckModel):
    """Fixed-parameter baseline: damping + restitution constants, no learning.

    Args:
        table: table geometry.
        params: physics constants (default: the dataclass defaults).
        settings: contact geometry settings.
    """

    def __init__(
        self,
        table: TableGeometry,
        params: PhysicsParams | None = None,
        settings: ContactSettings | None = None,
    ) -> None:
        self.params = params if params is not None else PhysicsParams()
        super().__init__(table, self.params.to_modes(), settings)


# --------------------------------------------------------------------------- fitting


@dataclass(frozen=True)
class TransitionDataset:
    """Puck transitions ``(s_k, m_k) -> s_{k+1}`` in the base frame, with mode labels.

    A contact transition may span several samples (soft contacts): it runs from the
    last free sample before the contact to the first free sample after it.

    Attributes:
        s: (N, 4) states before.
        s_next: (N, 4) states after.
        dt: (N,) [s] durations.
        mode: (N,) int :class:`Mode` labels.
        mallet: (N, 4) mallet (x, y, vx, vy) at the start, nan rows where none.
        seed: seed that produced the data (for the fit's header), or None.
    """

    s: np.ndarray
    s_next: np.ndarray
    dt: np.ndarray
    mode: np.ndarray
    mallet: np.ndarray
    seed: int | None = None

    def __post_init__(self) -> None:
        s = np.asarray(self.s, float).reshape(-1, 4)
        n = s.shape[0]
        mal = (np.full((n, 4), np.nan) if self.mallet is None
               else np.asarray(self.mallet, float).reshape(n, 4))
        object.__setattr__(self, "s", s)
        object.__setattr__(self, "s_next", np.asarray(self.s_next, float).reshape(n, 4))
        object.__setattr__(self, "dt", np.asarray(self.dt, float).reshape(n))
        object.__setattr__(self, "mode", np.asarray(self.mode, int).reshape(n))
        object.__setattr__(self, "mallet", mal)

    def __len__(self) -> int:
        return int(self.s.shape[0])

    @staticmethod
    def concatenate(parts: list[TransitionDataset], seed: int | None = None) -> TransitionDataset:
        """One dataset from several."""
        return TransitionDataset(
            s=np.concatenate([p.s for p in parts]),
            s_next=np.concatenate([p.s_next for p in parts]),
            dt=np.concatenate([p.dt for p in parts]),
            mode=np.concatenate([p.mode for p in parts]),
            mallet=np.concatenate([p.mallet for p in parts]),
            seed=seed,
        )


def transitions_from_track(
    t: np.ndarray,
    states: np.ndarray,
    contact: np.ndarray,
    mallet: np.ndarray | None = None,
    *,
    labels: str = "step",
) -> TransitionDataset:
    """Cut one ground-truth track into transitions.

    Args:
        t: (K,) [s] sample times.
        states: (K, 4) puck states, base frame.
        contact: (K,) int :class:`Mode` per sample (0 free, 1 rim, 2 mallet).
        mallet: (K, 4) mallet (x, y, vx, vy) per sample, or None.
        labels: ``"step"``: ``contact[k]`` is the mode of the step that ended at sample
            k (a model's output), each step is one transition; ``"state"``: the state
            at sample k is in contact (a simulator's contact flag), a run of contact
            samples becomes one transition from the last free sample before it to the
            first free sample after it.

    Returns:
        The transitions; a contact run that reaches the end of the track is dropped.
    """
    t = np.asarray(t, float)
    states = np.asarray(states, float)
    contact = np.asarray(contact, int)
    k_n = t.size
    mal = np.full((k_n, 4), np.nan) if mallet is None else np.asarray(mallet, float)
    if labels == "step":
        a = np.stack([np.arange(k_n - 1), np.arange(1, k_n), contact[1:]], axis=1)
    elif labels == "state":
        rows: list[tuple[int, int, int]] = []
        k = 0
        while k < k_n - 1:
            j = k + 1
            while j < k_n and contact[j] != 0:
                j += 1
            if j >= k_n:
                break
            rows.append((k, j, int(contact[k + 1:j].max()) if j > k + 1 else int(Mode.FREE)))
            k = j
        a = np.array(rows, dtype=int).reshape(-1, 3)
    else:
        raise ValueError(f"labels must be 'step' or 'state', got {labels!r}")
    return TransitionDataset(s=states[a[:, 0]], s_next=states[a[:, 1]],
                             dt=t[a[:, 1]] - t[a[:, 0]], mode=a[:, 2], mallet=mal[a[:, 0]])


def contact_flags_from_geometry(
    states: np.ndarray,
    table: TableGeometry,
    mallets: np.ndarray | None = None,
    *,
    margin: float,
    settings: ContactSettings | None = None,
) -> np.ndarray:
    """Per-sample contact flags from geometry, for tracks without simulator flags.

    A sample is in rim contact when the puck centre is within ``margin`` of a rim's
    contact line (side rims; end rims outside the goal mouth), in mallet contact when
    within ``margin`` of ``r_p + r_m`` from the mallet centre. Use with
    ``transitions_from_track(..., labels="state")``.

    Args:
        states: (K, 4) puck states, base frame.
        table: table geometry.
        mallets: (K, 4) mallet states per sample, or None.
        margin: [m] contact distance tolerance (soft contacts penetrate a little);
            at least the largest normal speed times the sample step, so that a contact
            between two samples flags one of them.
        settings: contact settings (goal mouth clearance).

    Returns:
        (K,) int :class:`Mode` flags.
    """
    settings = settings if settings is not None else ContactSettings()
    states = np.asarray(states, float)
    centre = table.table_to_base(np.zeros(2))
    x_lim, y_lim = table.puck_bounds_table()
    dx = np.abs(states[:, 0] - centre[0])
    dy = np.abs(states[:, 1] - centre[1])
    mouth = table.goal_half_width - settings.mouth_clearance
    on_side = dy >= y_lim - margin
    on_end = (dx >= x_lim - margin) & (dx <= x_lim + settings.out_tolerance) & (dy > mouth)
    flags = np.where(on_side | on_end, int(Mode.WALL), int(Mode.FREE))
    if mallets is not None:
        mal = np.asarray(mallets, float)
        dist = np.linalg.norm(states[:, :2] - mal[:, :2], axis=1)
        near = np.isfinite(dist) & (dist <= table.puck_radius + table.mallet_radius + margin)
        flags = np.where(near, int(Mode.MALLET), flags)
    return flags


def _discretise_operator(gen4: np.ndarray, dt: float) -> np.ndarray:
    """16x16 linear map Q_c -> integrated noise over dt (row-major flatten)."""
    eye = np.eye(4)
    g2 = gen4 @ gen4
    return (dt * np.eye(16)
            + dt**2 / 2.0 * (np.kron(gen4, eye) + np.kron(eye, gen4))
            + dt**3 / 6.0 * (np.kron(g2, eye) + 2.0 * np.kron(gen4, gen4) + np.kron(eye, g2)))


def _psd_project(m: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(_sym(m))
    return _sym((v * np.clip(w, 0.0, None)) @ v.T)


def _fit_speed_cov(resid: np.ndarray, speed2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least squares E[r r^T] = S0 + speed^2 S1, both projected to PSD."""
    if resid.shape[0] < 3:
        return np.zeros((4, 4)), np.zeros((4, 4))
    outer = np.einsum("ni,nj->nij", resid, resid).reshape(-1, 16)
    x = np.stack([np.ones_like(speed2), speed2], axis=1)
    if np.ptp(speed2) <= 1e-12:
        s0 = outer.mean(axis=0).reshape(4, 4)
        return _psd_project(s0), np.zeros((4, 4))
    coef, *_ = np.linalg.lstsq(x, outer, rcond=None)
    for _ in range(_COV_REWEIGHT_ITERATIONS):
        # outer products scatter like the variance squared: weight by its inverse
        scale = np.trace(coef[0].reshape(4, 4)) + speed2 * np.trace(coef[1].reshape(4, 4))
        w = 1.0 / np.maximum(scale, 1e-30)
        coef, *_ = np.linalg.lstsq(x * w[:, None], outer * w[:, None], rcond=None)
    return _psd_project(coef[0].reshape(4, 4)), _psd_project(coef[1].reshape(4, 4))


@dataclass(frozen=True)
class ModeFit:
    """Least-squares fit of the three modes (what ``params/puck_dynamics.yaml`` holds).

    Attributes:
        dt0: [s] step of the free transitions the free mode was fitted on.
        free_a: (4, 4) A_f at dt0 (positions pass through: [[I, P], [0, V]]).
        free_b: (4,) b_f at dt0.
        free_sigma0, free_sigma1: (4, 4) per-step residual covariance at dt0, constant
            and per (m/s)^2 of speed, base frame.
        wall_a: (4, 4) A_w on the wall frame (n, t, v_n, v_t).
        wall_sigma0, wall_sigma1: (4, 4) wall-frame noise.
        mallet_a, mallet_b: (4, 4) A_m, B_m on contact-frame puck / mallet states.
        mallet_sigma0, mallet_sigma1: (4, 4) contact-frame noise.
        counts: transitions used per mode and dropped ones, by name.
        residual_rms: RMS of the residuals per mode and component, by name.
    """

    dt0: float
    free_a: np.ndarray
    free_b: np.ndarray
    free_sigma0: np.ndarray
    free_sigma1: np.ndarray
    wall_a: np.ndarray
    wall_sigma0: np.ndarray
    wall_sigma1: np.ndarray
    mallet_a: np.ndarray
    mallet_b: np.ndarray
    mallet_sigma0: np.ndarray
    mallet_sigma1: np.ndarray
    counts: Mapping[str, int] = field(default_factory=dict)
    residual_rms: Mapping[str, list[float]] = field(default_factory=dict)

    _MATRICES = ("free_a", "free_sigma0", "free_sigma1", "wall_a", "wall_sigma0",
                 "wall_sigma1", "mallet_a", "mallet_b", "mallet_sigma0", "mallet_sigma1")

    def free_generator(self) -> np.ndarray:
        """(5, 5) continuous-time affine generator G with expm(G dt0) = [[A_f, b_f], [0, 1]]."""
        aug = np.eye(5)
        aug[:4, :4] = self.free_a
        aug[:4, 4] = self.free_b
        gen = sla.logm(aug)
        if np.iscomplexobj(gen):
            if np.abs(gen.imag).max() > 1e-9:
                raise ModelError("free_a has no real logarithm (negative or complex "
                                 "eigenvalues): refit with more free-slide data")
            gen = gen.real
        gen = np.asarray(gen, float) / self.dt0
        gen[4] = 0.0
        if not np.allclose(sla.expm(gen * self.dt0), aug, atol=1e-9):
            raise ModelError("free_a: the matrix logarithm is inaccurate; refit")
        return gen

    def to_modes(self) -> ModeParams:
        """The :class:`ModeParams` of this fit (continuous-time noise from per-step)."""
        gen = self.free_generator()
        op = _discretise_operator(gen[:4, :4], self.dt0)
        q0 = _psd_project(np.linalg.solve(op, self.free_sigma0.reshape(16)).reshape(4, 4))
        q1 = _psd_project(np.linalg.solve(op, self.free_sigma1.reshape(16)).reshape(4, 4))
        return ModeParams(free_generator=gen, free_noise0=q0, free_noise1=q1,
                          wall_map=self.wall_a, wall_noise0=self.wall_sigma0,
                          wall_noise1=self.wall_sigma1, mallet_a=self.mallet_a,
                          mallet_b=self.mallet_b, mallet_noise0=self.mallet_sigma0,
                          mallet_noise1=self.mallet_sigma1)

    def to_yaml(self, path: str | Path, meta: Mapping[str, Any]) -> None:
        """Write the fit with a header naming the command, seed and dataset size.

        Args:
            path: output file.
            meta: provenance, e.g. {"command": "airli puck fit ...", "seed": 0, "size": N}.
        """
        body: dict[str, Any] = {"meta": {k: (v if isinstance(v, (int, float, str, bool))
                                             else str(v)) for k, v in meta.items()}}
        body["dt0"] = float(self.dt0)
        body["free_b"] = [float(x) for x in self.free_b]
        for name in self._MATRICES:
            body[name] = [[float(x) for x in row] for row in np.asarray(getattr(self, name))]
        body["counts"] = {k: int(v) for k, v in self.counts.items()}
        body["residual_rms"] = {k: [float(x) for x in v] for k, v in self.residual_rms.items()}
        header = ["# Puck dynamics fit (airli_ros.core.puck_dynamics.ModeFit). Generated file.",
                  f"# command: {meta.get('command', '?')}",
                  f"# seed: {meta.get('seed', '?')}  size: {meta.get('size', '?')}",
                  ("# Units: base frame, [m], [m/s], dt0 [s]; sigma* per step at dt0 (free) or "
                   "per contact (wall/mallet, in the wall/contact frame (n, t, v_n, v_t))."),
                  "# *_sigma1 / *_sigma0: covariance = sigma0 + |v|^2 sigma1."]
        for k, v in self.residual_rms.items():
            axes = "x, y, vx, vy" if k == "free" else "n, t, v_n, v_t"
            header.append(f"# residual rms {k} ({axes}): "
                          + ", ".join(f"{float(x):.3g}" for x in v))
        Path(path).write_text("\n".join(header) + "\n"
                              + yaml.safe_dump(body, sort_keys=False, width=120))

    @classmethod
    def from_yaml(cls, path: str | Path) -> ModeFit:
        """Read a fit written by :meth:`to_yaml`.

        Raises:
            ModelError: missing file, key or a matrix of the wrong shape.
        """
        p = Path(path)
        if not p.exists():
            raise ModelError(f"puck dynamics fit not found: {p}; run `airli puck fit`")
        try:
            data = yaml.safe_load(p.read_text())
        except yaml.YAMLError as exc:
            raise ModelError(f"{p}: not valid YAML: {exc}") from exc
        if not isinstance(data, dict):
            raise ModelError(f"{p}: expected a mapping")
        missing = [k for k in ("dt0", "free_b", *cls._MATRICES) if k not in data]
        if missing:
            raise ModelError(f"{p}: missing key(s) {', '.join(missing)}; rerun `airli puck fit`")
        dt0 = float(data["dt0"])
        if not (dt0 > 0.0 and math.isfinite(dt0)):
            raise ModelError(f"{p}: dt0 must be a positive number, got {data['dt0']!r}")
        kw = {n: _as_matrix(f"{p.name}:{n}", data[n], (4, 4)) for n in cls._MATRICES}
        return cls(dt0=dt0, free_b=_as_matrix(f"{p.name}:free_b", data["free_b"], (4,)),
                   counts=dict(data.get("counts") or {}),
                   residual_rms=dict(data.get("residual_rms") or {}), **kw)


class LearnedPuckModel(PiecewiseLinearPuckModel):
    """The three fitted linear-Gaussian modes.

    Args:
        table: table geometry.
        fit: the :class:`ModeFit` (e.g. ``ModeFit.from_yaml("params/puck_dynamics.yaml")``).
        settings: contact geometry settings.
    """

    def __init__(
        self, table: TableGeometry, fit: ModeFit, settings: ContactSettings | None = None
    ) -> None:
        self.fit = fit
        super().__init__(table, fit.to_modes(), settings)


def _lstsq(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    return coef


def fit_modes(
    dataset: TransitionDataset,
    table: TableGeometry,
    settings: ContactSettings | None = None,
) -> ModeFit:
    """Least-squares fit of free, wall and mallet modes from labelled transitions.

    Free: ``p' - p = P v + b_p``, ``v' = V v + b_v`` on the free transitions of the
    most common duration dt0; residual covariance ``S0 + |v|^2 S1`` per step. Wall and
    mallet: for each contact transition, the fitted free flow carries the state before
    forward to the geometric time of impact and the state after backward to it; the
    contact-frame post state is regressed (through the origin) on the pre-contact
    velocities (wall: puck; mallet: puck and mallet). Corner contacts (two rims within
    one transition) and transitions whose contact the geometry cannot place are dropped
    and counted.

    Args:
        dataset: labelled transitions (base frame).
        table: table geometry (rims, radii).
        settings: contact settings (mouth, tolerance).

    Returns:
        The :class:`ModeFit`.

    Raises:
        ModelError: too few transitions of a mode to fit it.
    """
    settings = settings if settings is not None else ContactSettings()
    ok_rows = (np.all(np.isfinite(dataset.s), axis=1) & np.all(np.isfinite(dataset.s_next), axis=1)
               & np.isfinite(dataset.dt) & (dataset.dt > 0.0))
    counts: dict[str, int] = {"nonfinite_dropped": int((~ok_rows).sum())}
    resid_rms: dict[str, list[float]] = {}
    # free mode
    free = ok_rows & (dataset.mode == int(Mode.FREE))
    if free.sum() < 20:
        raise ModelError(f"fit_modes: only {int(free.sum())} free transitions; need >= 20")
    dts = np.round(dataset.dt[free], 9)
    vals, cnt = np.unique(dts, return_counts=True)
    dt0 = float(vals[np.argmax(cnt)])
    free &= np.abs(dataset.dt - dt0) <= 1e-9 * max(1.0, dt0) + 1e-12
    s, s1 = dataset.s[free], dataset.s_next[free]
    x = np.concatenate([s[:, 2:], np.ones((s.shape[0], 1))], axis=1)
    y = np.concatenate([s1[:, :2] - s[:, :2], s1[:, 2:]], axis=1)
    speed2 = np.einsum("ni,ni->n", s[:, 2:], s[:, 2:])
    coef = _lstsq(x, y)  # [3, 4]
    fs0, fs1 = _fit_speed_cov(y - x @ coef, speed2)
    # weighted refit: the noise grows with speed
    w = 1.0 / np.sqrt(np.maximum(np.trace(fs0) + speed2 * np.trace(fs1), 1e-30))
    coef = _lstsq(x * w[:, None], y * w[:, None])
    res = y - x @ coef
    fs0, fs1 = _fit_speed_cov(res, speed2)
    free_a = np.eye(4)
    free_a[:, 2:] = coef[:2].T
    free_b = coef[2].copy()
    counts["free"] = int(free.sum())
    resid_rms["free"] = np.sqrt(np.mean(res**2, axis=0)).tolist()
    # a model with the fitted free flow and the ideal (identity) contact maps for geometry
    prelim = ModeFit(dt0=dt0, free_a=free_a, free_b=free_b, free_sigma0=fs0, free_sigma1=fs1,
                     wall_a=np.eye(4), wall_sigma0=np.zeros((4, 4)), wall_sigma1=np.zeros((4, 4)),
                     mallet_a=np.eye(4), mallet_b=np.zeros((4, 4)),
                     mallet_sigma0=np.zeros((4, 4)), mallet_sigma1=np.zeros((4, 4)))
    geo_settings = ContactSettings(
        mouth_clearance=settings.mouth_clearance, out_tolerance=settings.out_tolerance,
        max_substep=max(settings.max_substep, float(np.max(dataset.dt[ok_rows]))),
        max_events_per_step=settings.max_events_per_step,
        toi_newton_iterations=settings.toi_newton_iterations,
        mix_min_probability=settings.mix_min_probability)
    try:
        geo = PiecewiseLinearPuckModel(table, prelim.to_modes(), geo_settings)
    except ModelError:
        geo = PiecewiseLinearPuckModel(table, prelim.to_modes(), settings)
    wall_a, ws0, ws1 = _fit_wall(geo, dataset, ok_rows & (dataset.mode == int(Mode.WALL)),
                                 counts, resid_rms)
    mallet_a, mallet_b, ms0, ms1 = _fit_mallet(
        geo, dataset, ok_rows & (dataset.mode == int(Mode.MALLET)), counts, resid_rms)
    return ModeFit(dt0=dt0, free_a=free_a, free_b=free_b, free_sigma0=fs0, free_sigma1=fs1,
                   wall_a=wall_a, wall_sigma0=ws0, wall_sigma1=ws1, mallet_a=mallet_a,
                   mallet_b=mallet_b, mallet_sigma0=ms0, mallet_sigma1=ms1, counts=counts,
                   residual_rms=resid_rms)


def _contact_states(
    geo: PiecewiseLinearPuckModel, s: np.ndarray, s1: np.ndarray, dt: np.ndarray,
    tau: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Free-flow the pre state forward by tau and the post state back by dt - tau."""
    d0 = geo._derivs(s)
    pre = geo._eval(d0, tau[:, None])[:, 0, :4]
    d1 = geo._derivs(s1)
    post = geo._eval(d1, -(dt - tau)[:, None])[:, 0, :4]
    return pre, post


def _fit_wall(
    geo: PiecewiseLinearPuckModel, ds: TransitionDataset, rows: np.ndarray,
    counts: dict[str, int], resid_rms: dict[str, list[float]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    idx = np.flatnonzero(rows)
    wall_a = np.eye(4)
    if idx.size == 0:
        counts["wall"] = 0
        return wall_a, np.zeros((4, 4)), np.zeros((4, 4))
    s, s1, dt = ds.s[idx], ds.s_next[idx], ds.dt[idx]
    d = geo._derivs(s)
    m = idx.size
    tp = geo._toi_planes(d, np.broadcast_to(geo._normals, (m, 4, 2)),
                         np.broadcast_to(geo._offsets, (m, 4)))
    end_hit = np.isfinite(tp) & geo._end[None]
    if end_hit.any():
        st = geo._eval(d, np.where(end_hit, tp, 0.0))
        tp = np.where(end_hit & (np.abs(st[..., 1] - geo.centre_base[1]) <= geo._mouth),
                      np.inf, tp)
    within = tp <= dt[:, None] * (1.0 + 1e-9)
    n_hit = within.sum(axis=1)
    counts["wall_corner_dropped"] = int((n_hit >= 2).sum())
    counts["wall_no_contact_dropped"] = int((n_hit == 0).sum())
    keep = n_hit == 1
    if keep.sum() < 8:
        raise ModelError(f"fit_modes: only {int(keep.sum())} usable wall transitions; need >= 8")
    k = np.argmin(tp[keep], axis=1)
    tau = tp[keep][np.arange(k.size), k]
    pre, post = _contact_states(geo, s[keep], s1[keep], dt[keep], tau)
    frames = _frames(geo._normals[k])
    w_pre = np.einsum("nij,nj->ni", frames, pre)
    w_post = np.einsum("nij,nj->ni", frames, post - np.concatenate(
        [pre[:, :2], np.zeros_like(pre[:, :2])], axis=1))
    x = w_pre[:, 2:]
    coef = _lstsq(x, w_post)  # [2, 4]
    wall_a[:, 2:] = coef.T
    res = w_post - x @ coef
    speed2 = np.einsum("ni,ni->n", pre[:, 2:], pre[:, 2:])
    s0, s1_cov = _fit_speed_cov(res, speed2)
    counts["wall"] = int(keep.sum())
    resid_rms["wall"] = np.sqrt(np.mean(res**2, axis=0)).tolist()
    return wall_a, s0, s1_cov


def _fit_mallet(
    geo: PiecewiseLinearPuckModel, ds: TransitionDataset, rows: np.ndarray,
    counts: dict[str, int], resid_rms: dict[str, list[float]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rows = rows & np.all(np.isfinite(ds.mallet), axis=1)
    idx = np.flatnonzero(rows)
    a_m, b_m = np.eye(4), np.zeros((4, 4))
    if idx.size == 0:
        counts["mallet"] = 0
        return a_m, b_m, np.zeros((4, 4)), np.zeros((4, 4))
    s, s1, dt, mal = ds.s[idx], ds.s_next[idx], ds.dt[idx], ds.mallet[idx]
    tau = geo._toi_mallet(geo._derivs(s), mal)
    keep = tau <= dt * (1.0 + 1e-9)
    counts["mallet_no_contact_dropped"] = int((~keep).sum())
    if keep.sum() < 12:
        raise ModelError(f"fit_modes: only {int(keep.sum())} usable mallet transitions; "
                         "need >= 12")
    s, s1, dt, mal, tau = s[keep], s1[keep], dt[keep], mal[keep], tau[keep]
    pre, post = _contact_states(geo, s, s1, dt, tau)
    pm = mal[:, :2] + mal[:, 2:] * tau[:, None]
    q = pre[:, :2] - pm
    nrm = q / np.linalg.norm(q, axis=1, keepdims=True)
    frames = _frames(nrm)
    w_pre = np.einsum("nij,nj->ni", frames, pre)
    w_mal = np.einsum("nij,nj->ni", frames, np.concatenate([pm, mal[:, 2:]], axis=1))
    w_post = np.einsum("nij,nj->ni", frames, post - np.concatenate(
        [pre[:, :2], np.zeros_like(pre[:, :2])], axis=1))
    x = np.concatenate([w_pre[:, 2:], w_mal[:, 2:]], axis=1)
    coef = _lstsq(x, w_post)  # [4, 4]
    a_m[:, 2:] = coef[:2].T
    b_m[:, 2:] = coef[2:].T
    res = w_post - x @ coef
    u = pre[:, 2:] - mal[:, 2:]
    s0, s1_cov = _fit_speed_cov(res, np.einsum("ni,ni->n", u, u))
    counts["mallet"] = int(keep.sum())
    resid_rms["mallet"] = np.sqrt(np.mean(res**2, axis=0)).tolist()
    return a_m, b_m, s0, s1_cov
