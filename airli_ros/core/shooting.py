"""Stochastic optimal shooting: the offline cost, its solver, the dataset and the online planner.

A shot is decided at the contact: the puck state ``s = (x, y, vx, vy)`` (base frame) is
given, the mallet touches it on the contact circle ``|x_m - x_p| = r_m + r_p``, so the
decision is one angle ``a``: the mallet centre sits at ``x_p - (r_m + r_p) (cos a, sin a)``
and moves along ``(cos a, sin a)`` at the highest speed the arm gives there in that
direction (the speed map). The puck model's mallet mode gives the post-contact
distribution; Monte-Carlo samples of it are rolled out with the model (rim bounces
included, so bank shots come out of the model) to the opponent's goal line. The cost
of an angle is

    J(a) = -(w_p P(goal) + w_v E[vx at the goal line]) + w_pen [P(goal) < p_min]

where the expectation counts a miss as vx = 0 (so E[vx] is the mean speed of the
scoring samples times P(goal)). Angles whose mallet centre would leave the allowed
box (EE bounds in the base frame) cost ``w_pen + infeasible_cost``.

Offline (:func:`generate_dataset`) the cost is minimised over a grid of angles and a
finer local grid around the best one, for many puck states sampled over our hit
region, in parallel processes; :func:`train_energy_model` distils the solutions into
the energy model (``energy_model.py``). Online, :class:`ShootingPlanner` minimises the
energy with the iterative sampler, warm-started from the last tick, and reads
P(goal) and E[vx] of the best shot from the model's quality head, a small MLP on the
puck state trained on the solver's values at a* (no Monte-Carlo pass online).

Module entry points (also wired into ``airli shooting``)::

    python -m airli_ros.core.shooting generate --n N --out runs/shooting_dataset.npz
    python -m airli_ros.core.shooting train --data runs/shooting_dataset.npz --out params/energy_model.pt
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import yaml

from airli_ros.core.energy_model import (
    EnergyModel,
    EnergyModelConfig,
    SamplerConfig,
    TrainingHistory,
    sample_argmin,
    train_energy_arrays,
)
from airli_ros.core.errors import ConfigError, ModelError
from airli_ros.core.geometry import RobotParams, TableGeometry, load_robot, load_table
from airli_ros.core.params import PARAMS_DIR, load_section, param
from airli_ros.core.puck_dynamics import MalletState, PuckModel

__all__ = [
    "SpeedBound",
    "SpeedBoundParams",
    "AnalyticSpeedBound",
    "CostParams",
    "DatasetParams",
    "ShootingParams",
    "load_shooting_params",
    "make_speed_bound",
    "make_puck_model",
    "CostCurve",
    "ShotSolution",
    "ShotChoice",
    "MalletBox",
    "contact_mallet_state",
    "mallet_contact_batch",
    "goal_line_crossing",
    "shot_cost",
    "solve_shot",
    "sample_puck_states",
    "generate_dataset",
    "load_dataset",
    "train_energy_model",
    "ShootingPlanner",
    "add_shooting_arguments",
    "run_shooting",
    "main",
]

DEFAULT_WEIGHTS = PARAMS_DIR / "energy_model.pt"


# ----------------------------------------------------------------------------- speed


class SpeedBound(Protocol):
    """Anything that answers "how fast can the mallet move here, in this direction"."""

    def max_speed(self, pos_xy: np.ndarray, angle: np.ndarray | float) -> Any:
        """[m/s] at positions (..., 2) [m] (base frame) in directions ``angle`` [rad]."""
        ...


@dataclass(frozen=True)
class SpeedBoundParams:
    """Analytic stand-in for the speed map (``shooting.yaml: speed_bound``)."""

    max_speed: float = param(2.0, unit="m/s", lo=0.01, hi=10.0, doc="speed well inside the reach")
    reach_soft: float = param(1.20, unit="m", lo=0.1, hi=3.0, doc="distance from the base where outward speed starts to drop")
    reach_max: float = param(1.48, unit="m", lo=0.1, hi=3.0, doc="distance where outward speed reaches 0")
    x_min: float = param(0.58415, unit="m", lo=0.0, hi=3.0, doc="no speed below this x (EE bound)")

    def validate(self) -> None:
        if self.reach_max <= self.reach_soft:
            raise ConfigError("shooting.yaml: speed_bound.reach_max must exceed reach_soft")


class AnalyticSpeedBound:
    """A smooth analytic bound on the mallet speed (same call shape as ``SpeedMap``).

    ``max_speed`` inside ``reach_soft`` of the base; beyond it the outward (radial)
    part of the motion is limited linearly to 0 at ``reach_max``, tangential and
    inward motion keep the full speed. Zero below ``x_min``.

    Args:
        params: the bound's constants.
    """

    def __init__(self, params: SpeedBoundParams) -> None:
        self.params = params

    def max_speed(self, pos_xy: np.ndarray, angle: np.ndarray | float) -> Any:
        """[m/s] at positions (..., 2) [m] in directions ``angle`` [rad]; float for scalars."""
        p = np.asarray(pos_xy, dtype=float)
        a = np.asarray(angle, dtype=float)
        px, py, a = np.broadcast_arrays(p[..., 0], p[..., 1], a)
        c = self.params
        r = np.hypot(px, py)
        reach = np.clip((c.reach_max - r) / (c.reach_max - c.reach_soft), 0.0, 1.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            outward = np.where(r > 0, (np.cos(a) * px + np.sin(a) * py) / np.where(r > 0, r, 1.0), 0.0)
        scale = 1.0 - (1.0 - reach) * np.clip(outward, 0.0, 1.0)
        out = np.where(px >= c.x_min, c.max_speed * scale, 0.0)
        if out.ndim == 0:
            return float(out)
        return out


# ----------------------------------------------------------------------------- params


@dataclass(frozen=True)
class CostParams:
    """The stochastic optimal shooting cost and its solver (``shooting.yaml: cost``)."""

    w_p: float = param(1.0, unit="-", lo=0.0, hi=100.0, doc="weight of P(goal)")
    w_v: float = param(0.2, unit="s/m", lo=0.0, hi=100.0, doc="weight of E[vx at the goal line]")
    w_pen: float = param(0.5, unit="-", lo=0.0, hi=100.0, doc="penalty when P(goal) < p_min")
    p_min: float = param(0.5, unit="-", lo=0.0, hi=1.0)
    infeasible_cost: float = param(0.5, unit="-", lo=0.0, hi=100.0, doc="extra cost of an angle the mallet cannot take")
    angle_min: float = param(-1.2, unit="rad", lo=-math.pi, hi=math.pi)
    angle_max: float = param(1.2, unit="rad", lo=-math.pi, hi=math.pi)
    grid_size: int = param(69, unit="-", lo=3, hi=10000, doc="coarse grid over [angle_min, angle_max]")
    refine_size: int = param(17, unit="-", lo=0, hi=10000, doc="local grid over +- one coarse step")
    mc_samples: int = param(32, unit="-", lo=1, hi=100000, doc="Monte-Carlo rollouts per angle")
    mc_seed: int = param(7, unit="-", lo=0, hi=2**31 - 1, doc="noise seed of every solve (common random numbers)")
    horizon: float = param(3.0, unit="s", lo=0.05, hi=30.0, doc="longest rollout after the contact")
    sample_dt: float = param(0.04, unit="s", lo=0.001, hi=0.5, doc="rollout sample step (crossings interpolated)")
    chunk_steps: int = param(5, unit="-", lo=1, hi=10000, doc="steps between drops of finished samples")
    stop_speed: float = param(0.05, unit="m/s", lo=0.0, hi=5.0, doc="a sample slower than this is a miss")
    goal_softness: float = param(0.01, unit="m", lo=0.0, hi=0.2,
                                 doc="0: a sample scores when the model puts it past the goal line; "
                                     "> 0: smooth score Phi((mouth - |y|) / this) at the end-rim line")
    rollout_max_substep: float = param(0.02, unit="s", lo=1e-4, hi=0.1,
                                       doc="sub-step of the offline solver's own puck model")
    mallet_margin: float = param(0.0, unit="m", lo=0.0, hi=0.2, doc="kept inside the EE box at contact")
    exec_angle_sigma: float = param(
        0.0, unit="rad", lo=0.0, hi=1.0,
        doc="execution: std of the contact angle the stack realises around the planned one")
    exec_angle_sigma_x: tuple[float, ...] = param(
        (), unit="m", lo=-5.0, hi=5.0,
        doc="execution: puck x (base frame) knots of exec_angle_sigma_by_x, increasing; "
            "empty: exec_angle_sigma everywhere")
    exec_angle_sigma_by_x: tuple[float, ...] = param(
        (), unit="rad", lo=0.0, hi=1.0,
        doc="execution: std of the contact angle at those knots (linear between, held beyond)")
    exec_speed_scale: float = param(
        1.0, unit="-", lo=0.1, hi=2.0,
        doc="execution: mean realised / planned mallet speed at the contact")
    exec_speed_sigma: float = param(
        0.0, unit="-", lo=0.0, hi=1.0, doc="execution: relative std of that speed ratio")

    def validate(self) -> None:
        if self.angle_max <= self.angle_min:
            raise ConfigError("shooting.yaml: cost.angle_max must exceed angle_min")
        xs, sig = self.exec_angle_sigma_x, self.exec_angle_sigma_by_x
        if len(xs) != len(sig):
            raise ConfigError(f"shooting.yaml: cost.exec_angle_sigma_x has {len(xs)} knots but "
                              f"exec_angle_sigma_by_x {len(sig)} values; give one value per knot")
        if any(b <= a for a, b in zip(xs, xs[1:])):
            raise ConfigError("shooting.yaml: cost.exec_angle_sigma_x must increase strictly")

    def exec_angle_sigma_at(self, x: float) -> float:
        """[rad] std of the realised contact angle for a puck at base-frame x [m]."""
        if not self.exec_angle_sigma_x:
            return self.exec_angle_sigma
        return float(np.interp(x, self.exec_angle_sigma_x, self.exec_angle_sigma_by_x))

    @property
    def angle_range(self) -> tuple[float, float]:
        return (self.angle_min, self.angle_max)

    def grid(self) -> np.ndarray:
        """(grid_size,) [rad] coarse angle grid."""
        return np.linspace(self.angle_min, self.angle_max, self.grid_size)


@dataclass(frozen=True)
class DatasetParams:
    """Where the offline puck states come from (``shooting.yaml: dataset``)."""

    x_min: float = param(0.70, unit="m", lo=0.0, hi=3.0, doc="hit region, base frame")
    x_max: float = param(1.40, unit="m", lo=0.0, hi=3.0)
    y_abs_max: float = param(0.42, unit="m", lo=0.0, hi=1.0)
    speed_max: float = param(0.8, unit="m/s", lo=0.0, hi=10.0, doc="puck speed, uniform in [0, this]")
    states_per_task: int = param(8, unit="-", lo=1, hi=100000, doc="states per worker task")

    def validate(self) -> None:
        if self.x_max <= self.x_min:
            raise ConfigError("shooting.yaml: dataset.x_max must exceed x_min")


@dataclass(frozen=True)
class ShootingParams:
    """Everything in ``params/shooting.yaml``."""

    cost: CostParams = field(default_factory=CostParams)
    dataset: DatasetParams = field(default_factory=DatasetParams)
    speed_bound: SpeedBoundParams = field(default_factory=SpeedBoundParams)
    speed_source: str = param("analytic", choices=("analytic", "map"), doc="AnalyticSpeedBound or the SpeedMap file")
    puck_model: str = param("physics", choices=("physics", "learned"), doc="model the offline solver rolls out")
    energy_model: EnergyModelConfig = field(default_factory=EnergyModelConfig)
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    sampler_seed: int = param(0, unit="-", lo=0, hi=2**31 - 1, doc="online sampler seed")


def load_shooting_params(path: str | Path = "shooting") -> ShootingParams:
    """Load :class:`ShootingParams` from params/shooting.yaml (or a given file)."""
    return load_section(ShootingParams, path)


def make_speed_bound(params: ShootingParams) -> SpeedBound:
    """The speed bound ``params.speed_source`` names.

    Raises:
        ModelError: ``map`` was chosen and the map file is missing.
    """
    if params.speed_source == "map":
        from airli_ros.core.speed_map import load_speed_map

        return load_speed_map()
    return AnalyticSpeedBound(params.speed_bound)


def make_puck_model(params: ShootingParams, table: TableGeometry, *, offline: bool = False) -> PuckModel:
    """The puck model ``params.puck_model`` names (physics baseline or the learned fit).

    With ``offline`` the model's sub-step is ``cost.rollout_max_substep`` (the flow is
    exact for any sub-step the model accepts and contacts are located by their time of
    impact, so a longer sub-step only saves time).
    """
    from airli_ros.core.puck_dynamics import load_puck_model

    return load_puck_model(params.puck_model, table,
                           max_substep=params.cost.rollout_max_substep if offline else None)


# ----------------------------------------------------------------------------- geometry


@dataclass(frozen=True)
class MalletBox:
    """Where the mallet centre may be at a contact (base frame).

    Attributes:
        x_min: [m] lower x bound (EE bound).
        x_max: [m] upper x bound (the rim at the opponent end minus the radius).
        y_abs_max: [m] |y| bound (the EE bound; also inside the side rims).
    """

    x_min: float
    x_max: float
    y_abs_max: float

    @classmethod
    def from_facts(cls, table: TableGeometry, robot: RobotParams, margin: float = 0.0) -> MalletBox:
        centre = table.base_offset_x
        rim_y = table.y_rim - table.mallet_radius
        rim_x_lo = centre - table.x_rim + table.mallet_radius
        return cls(
            x_min=max(robot.ee_x_min_base, rim_x_lo) + margin,
            x_max=centre + table.x_rim - table.mallet_radius - margin,
            y_abs_max=min(robot.ee_y_abs_max_base, rim_y) - margin,
        )

    def contains(self, pos_xy: np.ndarray) -> np.ndarray:
        """Bool (...) for positions (..., 2)."""
        p = np.asarray(pos_xy, dtype=float)
        return (p[..., 0] >= self.x_min) & (p[..., 0] <= self.x_max) & (np.abs(p[..., 1]) <= self.y_abs_max)


def contact_mallet_state(
    puck_pos: np.ndarray, angles: np.ndarray, speed: SpeedBound, table: TableGeometry
) -> tuple[np.ndarray, np.ndarray]:
    """Mallet centre and velocity at the contact for contact angles ``angles``.

    Args:
        puck_pos: (2,) [m] puck centre at the contact, base frame.
        angles: (m,) [rad].
        speed: the speed bound (max speed along the direction at the mallet position).
        table: radii.

    Returns:
        (pos (m, 2) [m], vel (m, 2) [m/s]).
    """
    a = np.asarray(angles, dtype=float).reshape(-1)
    d = np.stack([np.cos(a), np.sin(a)], axis=1)
    pos = np.asarray(puck_pos, dtype=float)[None, :2] - (table.puck_radius + table.mallet_radius) * d
    v = np.asarray(speed.max_speed(pos, a), dtype=float).reshape(-1)
    v = np.where(np.isfinite(v), np.maximum(v, 0.0), 0.0)
    return pos, v[:, None] * d


def _norm_cdf(x: np.ndarray) -> np.ndarray:
    """Standard normal CDF (elementwise)."""
    from scipy.special import ndtr

    return np.asarray(ndtr(x))


def _psd_sqrt(cov: np.ndarray) -> np.ndarray:
    """Batched symmetric square roots [..., 4, 4] (unique, so mirrored covariances give
    mirrored roots)."""
    c = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    w, v = np.linalg.eigh(c)
    return (v * np.sqrt(np.clip(w, 0.0, None))[..., None, :]) @ np.swapaxes(v, -1, -2)


_MIRROR_Y = np.array([1.0, -1.0, 1.0, -1.0])


def _balanced_normals(k: int, rng: np.random.Generator) -> np.ndarray:
    """(k, 4) standard normals in groups (z, -z, Mz, -Mz), M the y-mirror.

    The antithetic pairs cancel the first-order error of the sample mean; the mirrored
    pairs make the cost curve of the y-mirrored puck state the mirror of this one's
    (up to the process noise), which the mirror augmentation of the training relies on.
    """
    base = rng.standard_normal((max(1, math.ceil(k / 4)), 4))
    group = np.stack([base, -base, base * _MIRROR_Y, -base * _MIRROR_Y], axis=1).reshape(-1, 4)
    return group[:k]


_MIRROR_EXEC = np.array([-1.0, 1.0])  # (angle, speed) noise under the y-mirror


def _balanced_exec_normals(k: int, rng: np.random.Generator) -> np.ndarray:
    """(k, 2) standard normals of the execution noise (angle, speed), grouped as
    :func:`_balanced_normals` (the angle's sign flips under the y-mirror)."""
    base = rng.standard_normal((max(1, math.ceil(k / 4)), 2))
    group = np.stack([base, -base, base * _MIRROR_EXEC, -base * _MIRROR_EXEC],
                     axis=1).reshape(-1, 2)
    return group[:k]


def mallet_contact_batch(
    model: PuckModel, pucks: np.ndarray, mallets: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mallet mode for a batch of contacts.

    Adapter over ``model.mallet_contact`` (one contact per call): the piecewise-linear
    models' batched contact map is used where the model has it, the one-by-one
    protocol method otherwise; both give the same numbers.

    Args:
        model: the puck model.
        pucks: (n, 4) puck states at the contact, base frame.
        mallets: (n, 4) mallet (x, y, vx, vy) at the contact.

    Returns:
        (mean (n, 4), cov (n, 4, 4), touches (n,) bool): the post-contact puck;
        ``touches`` is False where the mallet does not close on the puck (the puck then
        comes back unchanged with zero covariance, as ``mallet_contact`` returns it).
    """
    s = np.asarray(pucks, dtype=float).reshape(-1, 4)
    m = np.asarray(mallets, dtype=float).reshape(-1, 4)
    q = s[:, :2] - m[:, :2]
    dist = np.linalg.norm(q, axis=1, keepdims=True)
    nrm = np.where(dist > 0.0, q / np.where(dist > 0.0, dist, 1.0), np.array([1.0, 0.0]))
    touches = np.einsum("ni,ni->n", nrm, s[:, 2:] - m[:, 2:]) < 0.0
    mean = s.copy()
    cov = np.zeros((s.shape[0], 4, 4))
    idx = np.flatnonzero(touches)
    if idx.size == 0:
        return mean, cov, touches
    jump = getattr(model, "_mallet_jump", None)
    if callable(jump):
        post, _, noise = jump(s[idx], m[idx])
        mean[idx] = post
        cov[idx] = 0.5 * (noise + np.swapaxes(noise, -1, -2))
    else:
        for i in idx:
            mu, c = model.mallet_contact(s[i], MalletState(m[i, :2], m[i, 2:]))
            mean[i], cov[i] = mu, c
    return mean, cov, touches


def goal_line_crossing(
    model: PuckModel,
    states: np.ndarray,
    rng: np.random.Generator,
    *,
    x_end: float,
    x_line: float,
    horizon: float,
    dt: float,
    chunk_steps: int,
    stop_speed: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Roll sampled puck states out (with process noise) to the opponent's end.

    Uses the model's batched simulation (``simulate``) in chunks, dropping samples that
    reached the end, turned back (vx < 0) or slowed below ``stop_speed``. For every
    sample that reaches the end-rim contact line ``x_end`` (the puck centre one radius
    from the rim) the y and vx there are recorded, whether it then bounces off the rim
    or passes through the mouth and crosses the goal line ``x_line``. The puck slides on
    a straight line between contacts, so the point on ``x_end`` is interpolated (or,
    for a bounce inside a sample step, extrapolated from the sample before it).

    Args:
        model: the puck model (``simulate(states, steps=, dt=, rng=)``; models without it
            fall back to one ``sample_rollouts`` per sample).
        states: (n, 4) start states (already sampled), base frame.
        rng: process noise source.
        x_end: [m] end-rim contact line (base frame).
        x_line: [m] the opponent's goal line (base frame), x_line > x_end.
        horizon: [s] longest rollout.
        dt: [s] sample step.
        chunk_steps: steps per chunk.
        stop_speed: [m/s].

    Returns:
        (reached (n,) bool, goal (n,) bool, y (n,) [m], vx (n,) [m/s]): reached x_end,
        crossed x_line (a goal in the model), and y, vx at x_end (nan where not reached).
    """
    s = np.asarray(states, dtype=float).reshape(-1, 4).copy()
    n = s.shape[0]
    reached = np.zeros(n, dtype=bool)
    goal = np.zeros(n, dtype=bool)
    y = np.full(n, np.nan)
    vx = np.full(n, np.nan)
    simulate = getattr(model, "simulate", None)
    if not callable(simulate):
        return _crossing_by_sample_rollouts(model, s, rng, x_end=x_end, x_line=x_line,
                                            horizon=horizon, dt=dt)
    live = np.flatnonzero(np.all(np.isfinite(s), axis=1) & (s[:, 2] > 0.0))
    pending = np.zeros(n, dtype=bool)  # reached x_end, goal line not decided yet
    n_steps = max(1, math.ceil(horizon / dt - 1e-9))
    done = 0
    while live.size and done < n_steps:
        k = min(chunk_steps, n_steps - done)
        traj, _ = simulate(s[live], steps=k, dt=dt, rng=rng)
        x, v_x = traj[..., 0], traj[..., 2]
        new = ~pending[live]
        # first sample past x_end, or turned back (a bounce at the end rim, or a miss)
        event = ((x >= x_end) | (v_x < 0.0))[:, 1:] & new[:, None]
        has = event.any(axis=1)
        if has.any():
            rows = np.flatnonzero(has)
            j = np.argmax(event[rows], axis=1) + 1
            a, b = traj[rows, j - 1], traj[rows, j]
            through = b[:, 0] >= x_end
            with np.errstate(divide="ignore", invalid="ignore"):
                f = np.clip((x_end - a[:, 0]) / np.maximum(b[:, 0] - a[:, 0], 1e-12), 0.0, 1.0)
                # a bounce inside the step: straight slide from a to the rim line
                gap = x_end - a[:, 0]
                travel = np.hypot(a[:, 2], a[:, 3]) * dt
                bounce = ~through & (a[:, 2] > 0.0) & (gap <= travel)
                y_b = a[:, 1] + gap * a[:, 3] / np.where(a[:, 2] > 0.0, a[:, 2], 1.0)
            g = live[rows]
            at_end = through | bounce
            reached[g] = at_end
            y[g] = np.where(through, a[:, 1] + f * (b[:, 1] - a[:, 1]), np.where(bounce, y_b, np.nan))
            vx[g] = np.where(through, a[:, 2] + f * (b[:, 2] - a[:, 2]), np.where(bounce, a[:, 2], np.nan))
            pending[g[through]] = True
        goal[live] |= (x >= x_line).any(axis=1)
        last = traj[:, -1]
        s[live] = last
        moving = (last[:, 2] > 0.0) & (np.hypot(last[:, 2], last[:, 3]) > stop_speed)
        undecided = ~has & ~pending[live]
        keep = ~goal[live] & moving & (undecided | pending[live])
        live = live[keep]
        done += k
    return reached, goal, y, vx


def _crossing_by_sample_rollouts(
    model: PuckModel, states: np.ndarray, rng: np.random.Generator, *, x_end: float,
    x_line: float, horizon: float, dt: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fallback for models without batched simulation: ``sample_rollouts`` per sample.

    Only the goal-line crossing is known here: ``reached`` equals ``goal`` and y, vx are
    those at the goal line.
    """
    n = states.shape[0]
    goal = np.zeros(n, dtype=bool)
    y = np.full(n, np.nan)
    vx = np.full(n, np.nan)
    zero = np.zeros((4, 4))
    for i in range(n):
        if not (np.all(np.isfinite(states[i])) and states[i, 2] > 0.0):
            continue
        r = model.sample_rollouts(states[i], zero, 1, rng, horizon=horizon, dt=dt, until_x=x_line)
        if bool(r.crossed[0]):
            goal[i], y[i], vx[i] = True, float(r.y_cross[0]), float(r.v_cross[0, 0])
    return goal.copy(), goal, y, vx


# ----------------------------------------------------------------------------- cost


@dataclass(frozen=True)
class CostCurve:
    """The shooting cost over a set of angles for one puck state.

    Attributes:
        angles: (m,) [rad].
        cost: (m,) J(a).
        p_goal: (m,) Monte-Carlo P(goal).
        vx_goal: (m,) [m/s] E[vx at the goal line], misses counted as 0.
        feasible: (m,) bool, the mallet can take this angle (box and speed > 0).
        mallet_speed: (m,) [m/s] speed-map speed used.
    """

    angles: np.ndarray
    cost: np.ndarray
    p_goal: np.ndarray
    vx_goal: np.ndarray
    feasible: np.ndarray
    mallet_speed: np.ndarray

    def best(self) -> int:
        """Index of the lowest cost (the first of ties)."""
        return int(np.argmin(self.cost))


def _box(table: TableGeometry, margin: float) -> MalletBox:
    return MalletBox.from_facts(table, load_robot(), margin)


def shot_cost(
    puck_state: np.ndarray,
    angles: np.ndarray,
    model: PuckModel,
    speed_map: SpeedBound,
    params: CostParams,
    rng: np.random.Generator,
    *,
    table: TableGeometry | None = None,
    box: MalletBox | None = None,
) -> CostCurve:
    """J(a) for one puck state over many angles (vectorised).

    The same standard-normal draws perturb the contact outcome of every angle (common
    random numbers), so the curve is smooth in ``a`` up to the process noise; the draws
    come in antithetic and y-mirrored groups of four (:func:`_balanced_normals`).
    With execution noise (``exec_*``) each draw also realises its own contact angle and
    mallet speed around the planned ones (what our stack does in the sim), and the
    mallet mode is applied to that contact.

    Args:
        puck_state: (4,) puck (x, y, vx, vy) at the contact, base frame.
        angles: (m,) contact angles [rad].
        model: the puck model (mallet mode + rollouts).
        speed_map: mallet speed bound.
        params: cost weights and Monte-Carlo settings.
        rng: noise source (seed it for reproducible curves).
        table: table geometry (default: params/table.yaml).
        box: allowed mallet box (default: from the table and robot facts).

    Returns:
        The :class:`CostCurve`.
    """
    table = table if table is not None else getattr(model, "table", None) or load_table()
    box = box if box is not None else _box(table, params.mallet_margin)
    s = np.asarray(puck_state, dtype=float).reshape(4)
    a = np.asarray(angles, dtype=float).reshape(-1)
    m, k = a.size, params.mc_samples
    z = _balanced_normals(k, rng)
    pos, vel = contact_mallet_state(s[:2], a, speed_map, table)
    speed = np.linalg.norm(vel, axis=1)
    feasible = box.contains(pos) & (speed > 0.0) & np.all(np.isfinite(s))
    p_goal = np.zeros(m)
    vx_goal = np.zeros(m)
    idx = np.flatnonzero(feasible)
    if idx.size:
        sigma = params.exec_angle_sigma_at(float(s[0]))
        execution = sigma > 0.0 or params.exec_speed_sigma > 0.0 or params.exec_speed_scale != 1.0
        if execution:
            ze = _balanced_exec_normals(k, rng)
            a_draw = a[idx][:, None] + sigma * ze[None, :, 0]  # (g, k)
            pos_d, vel_d = contact_mallet_state(s[:2], a_draw.reshape(-1), speed_map, table)
            scale = params.exec_speed_scale * np.maximum(1.0 + params.exec_speed_sigma * ze[:, 1], 0.0)
            vel_d = vel_d * np.tile(scale, idx.size)[:, None]
            mean, cov, _ = mallet_contact_batch(model, np.repeat(s[None], idx.size * k, 0),
                                                np.concatenate([pos_d, vel_d], axis=1))
            noise = np.einsum("nij,nj->ni", _psd_sqrt(cov), np.tile(z, (idx.size, 1)))
            samples = (mean + noise).reshape(idx.size, k, 4)
        else:
            mean, cov, _ = mallet_contact_batch(model, np.repeat(s[None], idx.size, 0),
                                                np.concatenate([pos[idx], vel[idx]], axis=1))
            samples = mean[:, None, :] + np.einsum("gij,kj->gki", _psd_sqrt(cov), z)
        x_line = table.base_offset_x + table.x_rim
        reached, goal, y, vx = goal_line_crossing(
            model, samples.reshape(-1, 4), rng, x_end=x_line - table.puck_radius, x_line=x_line,
            horizon=params.horizon, dt=params.sample_dt, chunk_steps=params.chunk_steps,
            stop_speed=params.stop_speed)
        if params.goal_softness > 0.0:
            settings = getattr(model, "settings", None)
            mouth = table.goal_half_width - float(getattr(settings, "mouth_clearance", 0.0))
            y_rel = np.abs(y - table.table_to_base(np.zeros(2))[1])
            with np.errstate(invalid="ignore"):
                score = np.where(reached, _norm_cdf((mouth - y_rel) / params.goal_softness), 0.0)
        else:
            score = goal.astype(float)
        score = score.reshape(idx.size, k)
        vx = np.where(score > 0.0, vx.reshape(idx.size, k), 0.0)
        p_goal[idx] = score.mean(axis=1)
        vx_goal[idx] = (score * vx).mean(axis=1)
    cost = -(params.w_p * p_goal + params.w_v * vx_goal) + params.w_pen * (p_goal < params.p_min)
    cost = np.where(feasible, cost, params.w_pen + params.infeasible_cost)
    return CostCurve(angles=a, cost=cost, p_goal=p_goal, vx_goal=vx_goal, feasible=feasible,
                     mallet_speed=speed)


@dataclass(frozen=True)
class ShotSolution:
    """The offline optimum for one puck state.

    Attributes:
        a_star: [rad] best angle (coarse grid, then the local grid around it).
        cost: J(a_star).
        p_goal: P(goal) at a_star.
        vx_goal: [m/s] E[vx at the goal line] at a_star.
        curve: the coarse-grid curve.
    """

    a_star: float
    cost: float
    p_goal: float
    vx_goal: float
    curve: CostCurve


def solve_shot(
    puck_state: np.ndarray,
    model: PuckModel,
    speed_map: SpeedBound,
    params: CostParams,
    *,
    table: TableGeometry | None = None,
    box: MalletBox | None = None,
) -> ShotSolution:
    """Minimise J(a): coarse grid, then a local grid of ``refine_size`` angles over
    +- one coarse step around the best (each pass seeded with ``params.mc_seed``)."""
    grid = params.grid()
    curve = shot_cost(puck_state, grid, model, speed_map, params,
                      np.random.default_rng(params.mc_seed), table=table, box=box)
    i = curve.best()
    best = (float(curve.cost[i]), float(grid[i]), float(curve.p_goal[i]), float(curve.vx_goal[i]))
    if params.refine_size > 0 and grid.size > 1:
        step = float(grid[1] - grid[0])
        local = np.clip(grid[i] + np.linspace(-step, step, params.refine_size),
                        params.angle_min, params.angle_max)
        rc = shot_cost(puck_state, local, model, speed_map, params,
                       np.random.default_rng(params.mc_seed), table=table, box=box)
        j = rc.best()
        if rc.cost[j] < best[0]:
            best = (float(rc.cost[j]), float(local[j]), float(rc.p_goal[j]), float(rc.vx_goal[j]))
    return ShotSolution(a_star=best[1], cost=best[0], p_goal=best[2], vx_goal=best[3], curve=curve)


# ----------------------------------------------------------------------------- dataset


def sample_puck_states(n: int, rng: np.random.Generator, params: DatasetParams) -> np.ndarray:
    """(n, 4) puck states at the contact: uniform over the hit region, speed and heading."""
    x = rng.uniform(params.x_min, params.x_max, n)
    y = rng.uniform(-params.y_abs_max, params.y_abs_max, n)
    sp = rng.uniform(0.0, params.speed_max, n)
    hd = rng.uniform(-math.pi, math.pi, n)
    return np.stack([x, y, sp * np.cos(hd), sp * np.sin(hd)], axis=1)


_WORKER: dict[str, Any] = {}


def _worker_init(params_path: str) -> None:
    """Per-process set-up: one thread, the model and speed bound built once."""
    os.environ["OMP_NUM_THREADS"] = "1"
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    params = load_shooting_params(params_path)
    table = load_table()
    _WORKER["params"] = params
    _WORKER["table"] = table
    _WORKER["model"] = make_puck_model(params, table, offline=True)
    _WORKER["speed"] = make_speed_bound(params)
    _WORKER["box"] = MalletBox.from_facts(table, load_robot(), params.cost.mallet_margin)


def _solve_chunk(states: np.ndarray) -> list[tuple[float, float, float, float, np.ndarray, np.ndarray, np.ndarray]]:
    p: ShootingParams = _WORKER["params"]
    out = []
    for s in states:
        sol = solve_shot(s, _WORKER["model"], _WORKER["speed"], p.cost, table=_WORKER["table"],
                         box=_WORKER["box"])
        out.append((sol.a_star, sol.cost, sol.p_goal, sol.vx_goal, sol.curve.cost,
                    sol.curve.p_goal, sol.curve.vx_goal))
    return out


def generate_dataset(
    n: int,
    seed: int,
    workers: int,
    out: str | Path | None = None,
    *,
    params_path: str | Path = "shooting",
    progress: bool = True,
) -> dict[str, np.ndarray]:
    """Solve the shooting problem for ``n`` sampled puck states, in parallel.

    Args:
        n: number of states.
        seed: seed of the state sampling (the Monte-Carlo noise uses ``cost.mc_seed``).
        workers: processes (1: in this process).
        out: ``.npz`` file to write (None: only return the arrays).
        params_path: the shooting parameter file.
        progress: tqdm bar.

    Returns:
        Arrays: states (n, 4), a_star, cost_star, p_star, vx_star (n,), grid_angles (g,),
        cost, p_goal, vx_goal (n, g), and ``meta`` (a YAML string).
    """
    from tqdm import tqdm

    if n < 1 or workers < 1:
        raise ConfigError(f"generate_dataset: n ({n}) and workers ({workers}) must be >= 1")
    params = load_shooting_params(params_path)
    states = sample_puck_states(n, np.random.default_rng(seed), params.dataset)
    per = params.dataset.states_per_task
    chunks = [states[i : i + per] for i in range(0, n, per)]
    t0 = time.perf_counter()
    results: list[Any] = []
    bar = tqdm(total=n, desc="shooting SOC", unit="state", disable=not progress)
    if workers == 1:
        _worker_init(str(params_path))
        for c in chunks:
            results.extend(_solve_chunk(c))
            bar.update(len(c))
    else:
        os.environ["OMP_NUM_THREADS"] = "1"
        with ProcessPoolExecutor(max_workers=workers, initializer=_worker_init,
                                 initargs=(str(params_path),)) as pool:
            futures = [pool.submit(_solve_chunk, c) for c in chunks]
            for f, c in zip(futures, chunks, strict=True):
                results.extend(f.result())
                bar.update(len(c))
    bar.close()
    elapsed = time.perf_counter() - t0
    arrays = {
        "states": states,
        "a_star": np.array([r[0] for r in results]),
        "cost_star": np.array([r[1] for r in results]),
        "p_star": np.array([r[2] for r in results]),
        "vx_star": np.array([r[3] for r in results]),
        "grid_angles": params.cost.grid(),
        "cost": np.stack([r[4] for r in results]),
        "p_goal": np.stack([r[5] for r in results]),
        "vx_goal": np.stack([r[6] for r in results]),
    }
    meta = {
        "n": int(n),
        "seed": int(seed),
        "workers": int(workers),
        "seconds": round(elapsed, 1),
        "puck_model": params.puck_model,
        "speed_source": params.speed_source,
        "cost": asdict(params.cost),
        "dataset": asdict(params.dataset),
    }
    arrays["meta"] = np.array(yaml.safe_dump(meta, sort_keys=False))
    if out is not None:
        path = Path(out)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **arrays)
    return arrays


def load_dataset(path: str | Path) -> dict[str, np.ndarray]:
    """Read a dataset written by :func:`generate_dataset`.

    Raises:
        ModelError: missing file or keys.
    """
    p = Path(path)
    if not p.exists():
        raise ModelError(f"shooting dataset not found: {p}; run `airli shooting generate`")
    with np.load(p, allow_pickle=False) as data:
        need = ("states", "a_star", "grid_angles", "cost", "p_goal", "vx_goal")
        missing = [k for k in need if k not in data]
        if missing:
            raise ModelError(f"{p}: missing {', '.join(missing)}; regenerate it")
        return {k: data[k] for k in data.files}


def _plot_history(history: TrainingHistory, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
    ep = np.arange(1, len(history.train_loss) + 1)
    ax[0].plot(ep, history.train_loss, label="train InfoNCE")
    ax[0].plot(ep, history.val_loss, label="val InfoNCE")
    ax[0].plot(ep, history.quality_loss, label="quality head")
    ax[0].set_xlabel("epoch")
    ax[0].set_ylabel("loss")
    ax[0].legend()
    ax[1].plot(ep, history.val_median_abs_err_deg)
    ax[1].set_xlabel("epoch")
    ax[1].set_ylabel("val median |a - a*| [deg]")
    ax[1].set_yscale("log")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def train_energy_model(
    dataset: dict[str, np.ndarray] | str | Path,
    seed: int,
    out: str | Path | None = None,
    *,
    params_path: str | Path = "shooting",
    curve_png: str | Path | None = None,
    command: str = "",
    progress: bool = True,
) -> tuple[EnergyModel, TrainingHistory]:
    """Train the energy model on a dataset; write weights, sidecar YAML and the curve.

    Args:
        dataset: the arrays of :func:`generate_dataset` or the path of its ``.npz``.
        seed: training seed.
        out: ``.pt`` to write (sidecar: same name ``.yaml``; None: write nothing).
        params_path: the shooting parameter file (``energy_model`` section).
        curve_png: learning-curve picture (default: ``<out stem>_curve.png``).
        command: the command line to record in the sidecar.
        progress: tqdm bar.

    Returns:
        (model, history).
    """
    data = load_dataset(dataset) if isinstance(dataset, (str, Path)) else dataset
    params = load_shooting_params(params_path)
    t0 = time.perf_counter()
    model, history = train_energy_arrays(
        data["states"], data["a_star"], params.cost.angle_range, params.energy_model, seed,
        p_star=data.get("p_star"), vx_star=data.get("vx_star"), progress=progress)
    elapsed = time.perf_counter() - t0
    gen_meta = yaml.safe_load(str(data["meta"])) if "meta" in data else {}
    meta = {
        "command": command,
        "seed": int(seed),
        "dataset_size": int(data["states"].shape[0]),
        "dataset_seed": gen_meta.get("seed"),
        "dataset_seconds": gen_meta.get("seconds"),
        "train_seconds": round(elapsed, 1),
        "puck_model": gen_meta.get("puck_model"),
        "speed_source": gen_meta.get("speed_source"),
        "final_train_loss": round(history.train_loss[-1], 4),
        "final_val_loss": round(history.val_loss[-1], 4),
        "final_val_median_abs_err_deg": round(history.val_median_abs_err_deg[-1], 3),
        "energy_model": asdict(params.energy_model),
        "angle_range": list(params.cost.angle_range),
    }
    model.meta.update(meta)
    if out is not None:
        path = Path(out)
        path.parent.mkdir(parents=True, exist_ok=True)
        model.save(path)
        header = (f"# Provenance of {path.name} (shooting energy model, airli_ros.core.energy_model).\n"
                  f"# Reproduce: {command}\n")
        path.with_suffix(".yaml").write_text(header + yaml.safe_dump(meta, sort_keys=False))
        png = Path(curve_png) if curve_png is not None else path.with_name(path.stem + "_curve.png")
        _plot_history(history, png)
    return model, history


# ----------------------------------------------------------------------------- online


@dataclass(frozen=True)
class ShotChoice:
    """The online planner's answer for one puck state.

    Attributes:
        valid: False when the state is not usable (NaN, outside the angle's feasible set).
        angle: [rad] contact angle (nan when invalid).
        energy: E_theta at the angle.
        p_goal: P(goal) of the best shot from this state (quality head).
        expected_speed: [m/s] E[vx at the goal line | goal] of that shot (quality head).
        reason: why not valid ("" when valid).
    """

    valid: bool
    angle: float
    energy: float
    p_goal: float
    expected_speed: float
    reason: str = ""


class ShootingPlanner:
    """Online shooting angle: iterative sampling on the energy, warm-started.

    Angles whose mallet position would leave the allowed box get a large energy, so the
    sampler never returns one while any feasible angle exists.

    Args:
        model: the trained energy model.
        config: sampler settings.
        table: table geometry.
        box: allowed mallet box at contact.
        seed: sampler seed.
    """

    _BLOCKED = 1e6  # energy of an angle the mallet cannot take (dimensionless, >> any learned value)

    def __init__(self, model: EnergyModel, config: SamplerConfig, table: TableGeometry,
                 box: MalletBox, seed: int = 0) -> None:
        self.model = model
        self.config = config
        self.table = table
        self.box = box
        self._seed = seed
        self._rng = np.random.default_rng(seed)
        self._last: float | None = None
        self._r = table.puck_radius + table.mallet_radius

    @classmethod
    def from_params(cls, params: ShootingParams | None = None, weights: str | Path = DEFAULT_WEIGHTS) -> ShootingPlanner:
        """Planner from params/shooting.yaml and the committed weights.

        Raises:
            ModelError: the weights file is missing or unreadable.
        """
        params = params if params is not None else load_shooting_params()
        table = load_table()
        return cls(EnergyModel.load(weights), params.sampler, table,
                   MalletBox.from_facts(table, load_robot(), params.cost.mallet_margin),
                   seed=params.sampler_seed)

    def reset(self) -> None:
        """Forget the warm start; the sampler's noise starts over from its seed."""
        self._last = None
        self._rng = np.random.default_rng(self._seed)

    def plan(self, puck_state: np.ndarray,
             extra_energy: Callable[[np.ndarray], np.ndarray] | None = None) -> ShotChoice:
        """Best contact angle for a puck state at the contact (never raises).

        Args:
            puck_state: (4,) x, y [m], vx, vy [m/s], base frame.
            extra_energy: optional energy added per angle (e.g. the opponent blocking
                the path, :func:`airli_ros.core.opponent_model.blocking_energy`).
        """
        s = np.asarray(puck_state, dtype=float).reshape(-1)
        if s.size != 4 or not np.all(np.isfinite(s)):
            self._last = None
            return ShotChoice(False, math.nan, math.nan, 0.0, 0.0, "puck state not finite")
        base = self.model.energy_fn(s)
        px, py = float(s[0]), float(s[1])
        r, box, blocked = self._r, self.box, self._BLOCKED

        def energy(a: np.ndarray) -> np.ndarray:
            mx = px - r * np.cos(a)
            my = py - r * np.sin(a)
            ok = (mx >= box.x_min) & (mx <= box.x_max) & (np.abs(my) <= box.y_abs_max)
            e = base(a) if extra_energy is None else base(a) + extra_energy(a)
            return np.where(ok, e, blocked)

        a, e = sample_argmin(energy, self.model.angle_range, self.config, self._rng, self._last)
        if e >= blocked:
            self._last = None
            return ShotChoice(False, math.nan, math.nan, 0.0, 0.0, "no feasible contact angle")
        self._last = a
        p, vx = self.model.quality(s[None])
        p_goal = float(np.clip(p[0], 0.0, 1.0))
        speed = float(max(vx[0], 0.0) / p_goal) if p_goal > 1e-3 else 0.0
        return ShotChoice(True, a, e, p_goal, speed)


# ----------------------------------------------------------------------------- entry points


def _command_line(argv: Sequence[str]) -> str:
    return "python -m airli_ros.core.shooting " + " ".join(argv)


def add_shooting_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``generate`` and ``train`` subcommands and their options to ``parser``.

    Shared by :func:`main` (``python -m airli_ros.core.shooting``) and ``airli shooting``
    (:mod:`airli_ros.jobs.shooting`), so both take the same options.
    """
    sub = parser.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="solve the shooting problem for sampled puck states")
    g.add_argument("--n", type=int, required=True, help="number of puck states")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--workers", type=int, default=1)
    g.add_argument("--out", type=Path, default=Path("runs/shooting_dataset.npz"))
    g.add_argument("--params", default="shooting", help="shooting parameter file")
    g.add_argument("--meta-out", type=Path, default=None,
                   help="also write the dataset's metadata YAML here (e.g. params/shooting_dataset_meta.yaml)")
    t = sub.add_parser("train", help="train the energy model on a generated dataset")
    t.add_argument("--data", type=Path, required=True)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--out", type=Path, default=DEFAULT_WEIGHTS)
    t.add_argument("--params", default="shooting")
    for p in (g, t):
        p.add_argument("--no-progress", action="store_true")


def run_shooting(args: argparse.Namespace, command: str) -> int:
    """Run the subcommand parsed by :func:`add_shooting_arguments`.

    Args:
        args: the parsed options (``args.cmd`` is ``generate`` or ``train``).
        command: the command line that reproduces this run, written into the outputs.

    Returns:
        The exit status (0).
    """
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a hard dependency
        pass
    if args.cmd == "generate":
        arrays = generate_dataset(args.n, args.seed, args.workers, args.out, params_path=args.params,
                                  progress=not args.no_progress)
        meta = yaml.safe_load(str(arrays["meta"]))
        meta["command"] = command
        meta["p_star_mean"] = round(float(np.mean(arrays["p_star"])), 4)
        meta["cost_star_mean"] = round(float(np.mean(arrays["cost_star"])), 4)
        if args.meta_out is not None:
            args.meta_out.parent.mkdir(parents=True, exist_ok=True)
            args.meta_out.write_text("# Shooting dataset metadata (airli_ros.core.shooting.generate_dataset).\n"
                                     f"# Reproduce: {command}\n" + yaml.safe_dump(meta, sort_keys=False))
        print(f"wrote {args.out}: {args.n} states in {meta['seconds']} s, mean P(goal*) {meta['p_star_mean']}")
        return 0
    model, history = train_energy_model(args.data, args.seed, args.out, params_path=args.params,
                                        command=command, progress=not args.no_progress)
    print(f"wrote {args.out}: val median |a - a*| {history.val_median_abs_err_deg[-1]:.2f} deg, "
          f"train {model.meta['train_seconds']} s")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``generate`` and ``train`` subcommands (see the module docstring)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    parser = argparse.ArgumentParser(prog="python -m airli_ros.core.shooting",
                                     description="Offline stochastic optimal shooting.")
    add_shooting_arguments(parser)
    args = parser.parse_args(argv)
    return run_shooting(args, _command_line(argv))


if __name__ == "__main__":
    sys.exit(main())
