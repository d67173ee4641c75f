"""Where the opponent's mallet will be, and which shot lines it blocks.

The opponent's mallet is seen by the motion capture (``OpponentMallet``) at the
agent's rate. :class:`OpponentTracker` keeps the samples of the last
``velocity_window`` and fits a straight line through them (position and velocity),
so :meth:`OpponentTracker.predict` can extrapolate a short way ahead. The shot
planner asks :func:`blocking_energy` how much an angle's straight path (unfolded
over one side-rim bounce each way) passes through the predicted mallet when the
puck gets there: a smooth step from 0 (clear) to ``w_block`` (through the middle),
added to the shooting energy so the sampler aims past the opponent, or banks.

Base frame throughout (table centre at x = 1.51 m, our goal at the low-x end).
Nothing here raises after construction; bad samples are ignored.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from airli_ros.core.geometry import TableGeometry
from airli_ros.core.params import load_section, param

__all__ = ["OpponentParams", "load_opponent_params", "OpponentTracker", "blocking_energy"]


@dataclass(frozen=True)
class OpponentParams:
    """Opponent prediction and shot blocking (``contact.yaml: opponent``)."""

    enabled: bool = param(False, doc="shots avoid the opponent's predicted mallet")
    velocity_window: float = param(0.12, unit="s", lo=0.02, hi=2.0, doc="samples fitted for the velocity")
    max_age: float = param(0.2, unit="s", lo=0.0, hi=5.0, doc="newest sample older than this: no prediction")
    max_horizon: float = param(1.0, unit="s", lo=0.0, hi=5.0, doc="longest extrapolation")
    speed_max: float = param(3.0, unit="m/s", lo=0.1, hi=20.0, doc="fitted speed is clipped to this")
    clearance: float = param(0.01, unit="m", lo=0.0, hi=0.2,
                             doc="added to the puck + mallet radii: the blocking distance")
    spread_rate: float = param(0.1, unit="m/s", lo=0.0, hi=5.0,
                               doc="blocking distance grows this much per second of prediction")
    softness: float = param(0.01, unit="m", lo=1e-4, hi=0.2, doc="width of the smooth step")
    w_block: float = param(300.0, unit="-", lo=0.0, hi=1e5,
                           doc="energy of a path through the opponent (energy-model units)")
    shot_speed_gain: float = param(1.3, unit="-", lo=0.1, hi=3.0,
                                   doc="puck speed after the shot per m/s of mallet speed")
    damping: float = param(0.5, unit="1/s", lo=0.0, hi=10.0, doc="free-slide decay for the time of flight")


def load_opponent_params(path: str | Path = "contact") -> OpponentParams:
    """Load :class:`OpponentParams` from the ``opponent`` section of params/contact.yaml."""
    return load_section(OpponentParams, path, "opponent")


class OpponentTracker:
    """Straight-line fit to the opponent mallet's recent positions.

    Args:
        params: window, age and horizon limits.
    """

    def __init__(self, params: OpponentParams) -> None:
        self.params = params
        self._samples: deque[tuple[float, float, float]] = deque()
        self._fit: tuple[float, np.ndarray, np.ndarray] | None = None
        self.rejected = 0

    def reset(self) -> None:
        """Forget every sample."""
        self._samples.clear()
        self._fit = None

    def update(self, t: float, pos: np.ndarray | None) -> None:
        """Add a sample (base frame xy [m] at time ``t`` [s]); NaN, wrong size or old: ignored."""
        if pos is None:
            return
        p = np.asarray(pos, dtype=float).reshape(-1)
        if p.size < 2 or not (math.isfinite(t) and np.all(np.isfinite(p[:2]))):
            self.rejected += 1
            return
        if self._samples and t <= self._samples[-1][0]:
            if t < self._samples[-1][0] - self.params.max_age:  # clock went back: start over
                self.reset()
            else:
                return
        self._samples.append((float(t), float(p[0]), float(p[1])))
        while self._samples and self._samples[0][0] < t - self.params.velocity_window:
            self._samples.popleft()
        self._fit = None

    def _fitted(self) -> tuple[float, np.ndarray, np.ndarray] | None:
        if self._fit is None and self._samples:
            a = np.asarray(self._samples)
            t_last = a[-1, 0]
            if a.shape[0] >= 2 and a[-1, 0] - a[0, 0] > 1e-6:
                tau = a[:, 0] - t_last
                design = np.stack([np.ones_like(tau), tau], axis=1)
                coef, *_ = np.linalg.lstsq(design, a[:, 1:3], rcond=None)
                pos, vel = coef[0], coef[1]
                speed = float(np.linalg.norm(vel))
                if speed > self.params.speed_max:
                    vel = vel * (self.params.speed_max / speed)
            else:
                pos, vel = a[-1, 1:3].copy(), np.zeros(2)
            self._fit = (float(t_last), pos, vel)
        return self._fit

    def predict(self, t_now: float, t_query: np.ndarray | float) -> np.ndarray | None:
        """Predicted positions (..., 2) at absolute ``t_query``; None without a fresh fit.

        The extrapolation stops ``max_horizon`` after the newest sample.
        """
        fit = self._fitted()
        if fit is None or not math.isfinite(t_now) or t_now - fit[0] > self.params.max_age:
            return None
        t_last, pos, vel = fit
        dt = np.clip(np.asarray(t_query, dtype=float) - t_last, 0.0, self.params.max_horizon)
        return pos + dt[..., None] * vel


def blocking_energy(
    angles: np.ndarray,
    puck_pos: np.ndarray,
    mallet_speed: np.ndarray,
    t_contact: float,
    t_now: float,
    tracker: OpponentTracker,
    table: TableGeometry,
) -> np.ndarray:
    """Energy added to each shot angle for the opponent's mallet on its path.

    The puck leaves ``puck_pos`` (base frame) along ``angles`` at ``shot_speed_gain``
    times ``mallet_speed`` and slides with ``damping``; its path is unfolded over
    one bounce off either side rim, so the opponent's mirror images stand for the
    banked legs. For each image the closest approach of the path is found, the
    mallet is predicted at the time the puck gets there, and the distance gives a
    smooth step ``w_block * sigmoid((reach - d) / softness)``, where ``reach``
    (puck + mallet radii + clearance) grows by ``spread_rate`` per second ahead.

    Returns:
        (len(angles),) energies; zeros when there is no fresh prediction.
    """
    par = tracker.params
    a = np.asarray(angles, dtype=float).reshape(-1)
    o_contact = tracker.predict(t_now, t_contact)
    if o_contact is None or par.w_block <= 0.0:
        return np.zeros(a.size)
    dx, dy = np.cos(a), np.sin(a)
    p = np.asarray(puck_pos, dtype=float).reshape(2)
    v0 = np.maximum(par.shot_speed_gain * np.broadcast_to(np.asarray(mallet_speed, dtype=float), a.shape), 1e-3)
    wall = table.y_rim - table.puck_radius
    goal_x = table.base_offset_x + table.x_rim
    reach0 = table.puck_radius + table.mallet_radius + par.clearance

    def closest(ox: np.ndarray, oy: np.ndarray) -> tuple[np.ndarray, ...]:
        """Path length to the closest approach, its point and the slide time (or inf)."""
        s = np.maximum((ox - p[0]) * dx + (oy - p[1]) * dy, 0.0)
        frac = par.damping * s / v0
        if par.damping > 0.0:
            flight = np.where(frac < 1.0, -np.log1p(-np.minimum(frac, 1.0 - 1e-9)) / par.damping, np.inf)
        else:
            flight = s / v0
        return s, p[0] + s * dx, p[1] + s * dy, flight

    worst = np.zeros(a.size)
    for mirror in (None, 1.0, -1.0):  # the direct path, banked off the +y and the -y rim
        def image(o: np.ndarray, m: float | None = mirror) -> tuple[np.ndarray, np.ndarray]:
            return o[..., 0], (o[..., 1] if m is None else 2.0 * m * wall - o[..., 1])

        ox, oy = image(np.broadcast_to(o_contact, (a.size, 2)))
        _, _, _, flight = closest(ox, oy)
        o_then = tracker.predict(t_now, t_contact + np.where(np.isfinite(flight), flight, 0.0))
        if o_then is not None:  # the mallet when the puck gets there (one fixed-point pass)
            y_max = table.y_rim - table.mallet_radius
            ox, oy = image(np.stack([o_then[:, 0], np.clip(o_then[:, 1], -y_max, y_max)], axis=1))
        _, cx, cy, flight = closest(ox, oy)
        dist = np.hypot(ox - cx, oy - cy)
        reach = reach0 + par.spread_rate * (t_contact - t_now + np.where(np.isfinite(flight), flight, 0.0))
        step = 1.0 / (1.0 + np.exp(-np.clip((reach - dist) / par.softness, -50.0, 50.0)))
        worst = np.maximum(worst, np.where((cx <= goal_x) & np.isfinite(flight), step, 0.0))
    return par.w_block * worst
