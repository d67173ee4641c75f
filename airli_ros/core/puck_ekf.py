"""EKF over the puck's piecewise-linear modes, with gating and re-initialisation.

The belief is the state ``(x, y, vx, vy)`` in our base frame at the time of the last
accepted mocap sample. Each sample is processed at its own timestamp: the belief is
predicted from its time to the sample's with the mode model (contacts split the step;
the Jacobian includes the saltation at a contact), then updated with the position
(``R = sigma^2 I``, Joseph form). The filter adds a small white-acceleration noise
(``accel_noise_density``) to the model's free-flight noise: the fitted free flow is
near exact in the sim, and a filter with no process noise at all grows overconfident
over a long slide. A sample whose Mahalanobis distance exceeds the
chi-square (2 dof) gate is rejected and counted.

Right after a contact the gate is not applied as is: what a rim or a mallet does to the
puck depends on its spin, which the state does not carry, so the first samples after a
contact can sit far outside a covariance that is right on average. Within
``contact_window`` of a predicted contact, a sample beyond the
``contact_gate_probability`` quantile is explained by the smallest extra velocity
variance injected at the contact (at most ``contact_velocity_sigma_max`` squared) that
brings it to that quantile, and is then used (counted as ``inflated``); one that no
such variance explains is gated as usual.

Re-initialisation: after a loss (no valid sample for more than ``loss_timeout``), after
a jump (``teleport_samples`` gated samples in a row that fit one free slide: the puck
was picked up and put down, or hit by something the model did not know about), after
time went back, or on :meth:`PuckEKF.reset`. It restarts from the position samples: a
least-squares fit of the free slide through the first ``init_samples`` samples gives
the velocity; the belief is valid only from then on. A fit whose samples straddle a rim
or mallet contact can pass the ``init_consistency`` check (the bend hides in three
samples when it falls next to one of them); a sample gated within ``init_probation``
samples of the initialisation shows it, and the initialisation restarts from that
sample (reset reason ``bad_init``).

Bad input never raises: :meth:`PuckEKF.update` returns an :class:`UpdateStatus` and
counts rejections by reason. Covariances are kept symmetric positive definite.

filterpy is not used: its filters hold F/Q/P as attributes to be set before each
predict, while here the prediction (mean, covariance and Jacobian of a step split at
contacts) comes whole from the puck model and the gate, the Joseph update and the
re-initialisation logic are a few lines of numpy each.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from airli_ros.core.geometry import TableGeometry
from airli_ros.core.params import load_section, param
from airli_ros.core.puck_dynamics import MalletState, Mode, PuckModel

__all__ = [
    "Belief",
    "EKFCounters",
    "EstimatorConfig",
    "PuckEKF",
    "ResetReason",
    "UpdateStatus",
    "load_estimator_config",
]

_H = np.hstack([np.eye(2), np.zeros((2, 2))])
_EYE4 = np.eye(4)
# white acceleration on (x, y, vx, vy): Q = q (dt^3/3 _QA + dt^2/2 _QB + dt _QC)
_QA = np.diag([1.0, 1.0, 0.0, 0.0])
_QB = np.kron(np.array([[0.0, 1.0], [1.0, 0.0]]), np.eye(2))
_QC = np.diag([0.0, 0.0, 1.0, 1.0])


def _inv2(m: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive definite 2x2 matrix (closed form)."""
    a, b, d = float(m[0, 0]), float(m[0, 1]), float(m[1, 1])
    det = a * d - b * b
    return np.array([[d, -b], [-b, a]]) / det


@dataclass(frozen=True)
class EstimatorConfig:
    """EKF parameters (``params/estimator.yaml``)."""

    mocap_sigma: float = param(0.0005, unit="m", lo=1e-6, hi=0.1)
    gate_probability: float = param(0.999, lo=0.5, hi=0.999999999)
    loss_timeout: float = param(0.1, unit="s", lo=0.001, hi=10.0)
    init_samples: int = param(3, lo=2, hi=20)
    init_max_span: float = param(0.06, unit="s", lo=0.001, hi=1.0)
    init_consistency: float = param(0.001, unit="m", lo=1e-6, hi=0.1)
    init_probation: int = param(
        1, lo=0, hi=100,
        doc="a sample gated within this many samples of an initialisation restarts it from "
            "that sample (the fit straddled a contact); 0: gated as any other")
    teleport_samples: int = param(3, lo=2, hi=20)
    teleport_consistency: float = param(0.002, unit="m", lo=1e-6, hi=0.1)
    teleport_threshold: float = param(0.05, unit="m", lo=0.0, hi=5.0)
    max_speed: float = param(15.0, unit="m/s", lo=0.1, hi=100.0)
    max_future: float = param(0.05, unit="s", lo=0.0, hi=10.0)
    out_of_table_margin: float = param(0.2, unit="m", lo=0.0, hi=5.0)
    duplicate_tolerance: float = param(1e-6, unit="s", lo=0.0, hi=0.01)
    time_reset_samples: int = param(5, lo=1, hi=1000)
    cov_floor: float = param(1e-14, unit="SI^2", lo=0.0, hi=1e-3)
    init_vel_var_min: float = param(1e-6, unit="m^2/s^2", lo=0.0, hi=10.0)
    unknown_cov_diag: tuple[float, ...] = param(
        (1.0, 0.3, 9.0, 9.0), unit="m^2, m^2, m^2/s^2, m^2/s^2", length=4, lo=1e-9, hi=1e3)
    accel_noise_density: float = param(
        3e-9, unit="m^2/s^3", lo=0.0, hi=1.0,
        doc="white-acceleration noise the filter adds to the model's free-flight noise")
    contact_window: float = param(
        0.03, unit="s", lo=0.0, hi=1.0,
        doc="after a predicted contact, improbable samples inflate the velocity covariance")
    contact_velocity_sigma_max: float = param(
        0.5, unit="m/s", lo=0.0, hi=10.0,
        doc="largest extra velocity std a sample after a contact may ask for")
    contact_gate_probability: float = param(
        0.99, lo=0.5, hi=0.999999999,
        doc="after a contact, samples beyond this chi-square (2 dof) quantile inflate")

    @property
    def gate_threshold(self) -> float:
        """Squared Mahalanobis distance of the gate (chi-square 2 dof quantile)."""
        return float(chi2.ppf(self.gate_probability, 2))


def load_estimator_config(path: str | Path = "estimator") -> EstimatorConfig:
    """Load :class:`EstimatorConfig` from params/estimator.yaml (or a given file)."""
    return load_section(EstimatorConfig, path)


class UpdateStatus(Enum):
    """What :meth:`PuckEKF.update` did with a sample."""

    ACCEPTED = "accepted"              # measurement update done
    GATED = "gated"                    # outside the chi-square gate, belief unchanged
    INITIALISING = "initialising"      # kept for the velocity initialisation; not valid yet
    INITIALISED = "initialised"        # completed a (re-)initialisation; valid from now
    REJECTED_NONFINITE = "nonfinite"   # NaN/inf in the stamp or position
    REJECTED_DUPLICATE = "duplicate"   # same stamp as the previous sample
    REJECTED_OUT_OF_ORDER = "out_of_order"  # older than the previous sample
    REJECTED_FUTURE = "future"         # later than t_now + max_future
    REJECTED_OUT_OF_TABLE = "out_of_table"  # farther than the margin outside the rims

    @property
    def rejected(self) -> bool:
        return self.name.startswith("REJECTED")


class ResetReason(Enum):
    """Why the filter re-initialised."""

    LOSS = "loss"              # no valid sample for longer than loss_timeout
    TELEPORT = "teleport"      # consistent gated samples far from the belief
    DIVERGED = "diverged"      # consistent gated samples near the belief (unmodelled contact)
    BAD_INIT = "bad_init"      # a sample gated right after the initialisation (its fit straddled a contact)
    TIME_RESET = "time_reset"  # stamps went back in time persistently
    EXTERNAL = "external"      # reset() called


@dataclass(frozen=True)
class Belief:
    """The puck belief at a time.

    Attributes:
        t: [s] time the belief refers to.
        mean: (4,) x, y [m], vx, vy [m/s], base frame (never NaN).
        cov: (4, 4) covariance (symmetric positive definite).
        valid: False before the velocity is initialised or when the last valid sample is
            older than the loss timeout.
        mode: mode of the last prediction step.
    """

    t: float
    mean: np.ndarray
    cov: np.ndarray
    valid: bool
    mode: Mode


@dataclass
class EKFCounters:
    """Counts since construction (copied out by :attr:`PuckEKF.counters`)."""

    samples: int = 0
    updates: int = 0
    gated: int = 0
    resets: int = 0
    initialisations: int = 0
    resets_by_reason: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    mallet_ignored: int = 0
    inflated: int = 0

    def copy(self) -> EKFCounters:
        return EKFCounters(self.samples, self.updates, self.gated, self.resets,
                           self.initialisations, dict(self.resets_by_reason),
                           dict(self.rejected), self.mallet_ignored, self.inflated)


def _sym_pd(p: np.ndarray, floor: float) -> np.ndarray:
    """Symmetrise and lift eigenvalues below ``floor``."""
    p = 0.5 * (p + p.T)
    try:
        np.linalg.cholesky(p - floor * np.eye(p.shape[0]))
        return p
    except np.linalg.LinAlgError:
        w, v = np.linalg.eigh(p)
        w = np.where(np.isfinite(w), np.maximum(w, floor), floor)
        out = (v * w) @ v.T
        return 0.5 * (out + out.T)


class PuckEKF:
    """Extended Kalman filter of the puck over a :class:`PuckModel`.

    Args:
        config: EKF parameters.
        model: the puck model (physics baseline or learned).
        table: table geometry (for the out-of-table check).
    """

    def __init__(self, config: EstimatorConfig, model: PuckModel, table: TableGeometry) -> None:
        self.config = config
        self.model = model
        self.table = table
        self._gate = config.gate_threshold
        self._contact_gate = min(float(chi2.ppf(config.contact_gate_probability, 2)), self._gate)
        self._r = config.mocap_sigma**2 * np.eye(2)
        self._centre = table.table_to_base(np.zeros(2))
        x_lim, y_lim = table.x_rim, table.y_rim
        self._box = np.array([x_lim, y_lim]) + config.out_of_table_margin
        self._counters = EKFCounters()
        self._t_sample: float | None = None  # stamp of the last sample that passed checks
        self._out_of_order_run = 0
        self._init_buf: deque[tuple[float, np.ndarray]] = deque()
        self._gated_buf: deque[tuple[float, np.ndarray]] = deque()
        self._tracking = False
        self._since_init = 0  # accepted samples since the last initialisation
        self._t_state = math.nan
        self._t_valid = math.nan
        self._mean = np.concatenate([self._centre, np.zeros(2)])
        self._cov = np.diag(config.unknown_cov_diag).astype(float)
        self._mode = Mode.FREE
        self._t_contact = -math.inf  # [s] end of the last step that met a contact

    # ---- read side
    @property
    def valid(self) -> bool:
        """True once the velocity is initialised (until the next re-initialisation).

        :meth:`belief_at` also marks a belief invalid when it is older than the loss
        timeout."""
        return self._tracking

    @property
    def counters(self) -> EKFCounters:
        """A copy of the counters."""
        return self._counters.copy()

    @property
    def t_state(self) -> float:
        """[s] time of the posterior (last accepted sample); nan before the first."""
        return self._t_state

    def belief_at(self, t: float, mallet: MalletState | None = None) -> Belief:
        """The belief predicted to time ``t`` [s] (the posterior itself for t <= t_state).

        Args:
            t: [s] time to predict to.
            mallet: our mallet at ``t_state`` for the prediction, or None.

        Returns:
            The :class:`Belief`; ``valid`` False while not tracking, when ``t`` is not
            finite, or when ``t`` is more than the loss timeout after the last valid
            sample.
        """
        if not self._tracking or not math.isfinite(t):
            return Belief(t=float(t) if math.isfinite(t) else self._t_state,
                          mean=self._mean.copy(), cov=self._cov.copy(), valid=False,
                          mode=self._mode)
        if t <= self._t_state:
            return Belief(t=self._t_state, mean=self._mean.copy(), cov=self._cov.copy(),
                          valid=True, mode=self._mode)
        if mallet is not None and not mallet.is_finite():
            mallet = None
        res = self.model.step(self._mean, self._cov, t - self._t_state, mallet, mix_contacts=True)
        mean, cov = res.mean, _sym_pd(res.cov, self.config.cov_floor)
        ok = bool(np.all(np.isfinite(mean)) and np.all(np.isfinite(cov)))
        if not ok:
            mean, cov = self._mean.copy(), self._cov.copy()
        valid = ok and (t - self._t_valid) <= self.config.loss_timeout
        return Belief(t=float(t), mean=mean, cov=cov, valid=valid, mode=res.mode)

    # ---- write side
    def reset(self, reason: ResetReason = ResetReason.EXTERNAL) -> None:
        """Drop the belief; the next samples re-initialise it.

        An external reset (a new episode, whose clock may start again from 0) also forgets
        the last sample's stamp, so the first samples are not held back as out of order.
        """
        self._restart(reason)
        if reason == ResetReason.EXTERNAL:
            self._t_sample = None
            self._out_of_order_run = 0
            self._t_state = self._t_valid = math.nan

    def update(
        self,
        t: float,
        z: np.ndarray,
        *,
        mallet: MalletState | None = None,
        t_now: float | None = None,
    ) -> UpdateStatus:
        """Process one mocap position sample.

        Args:
            t: [s] the sample's own timestamp.
            z: (2,) [m] measured puck position, base frame.
            mallet: our mallet at time ``t`` (extrapolated back to the belief time for
                the prediction), or None.
            t_now: [s] the caller's current time, for rejecting future stamps; None
                skips that check.

        Returns:
            What was done; never raises for bad values.
        """
        c = self._counters
        c.samples += 1
        try:
            t = float(t)
            z = np.asarray(z, dtype=float).reshape(2)
        except (TypeError, ValueError):
            return self._reject(UpdateStatus.REJECTED_NONFINITE)
        if not (math.isfinite(t) and np.all(np.isfinite(z))):
            return self._reject(UpdateStatus.REJECTED_NONFINITE)
        if t_now is not None and math.isfinite(t_now) and t > t_now + self.config.max_future:
            return self._reject(UpdateStatus.REJECTED_FUTURE)
        if self._t_sample is not None:
            if abs(t - self._t_sample) <= self.config.duplicate_tolerance:
                return self._reject(UpdateStatus.REJECTED_DUPLICATE)
            if t < self._t_sample:
                self._out_of_order_run += 1
                if self._out_of_order_run < self.config.time_reset_samples:
                    return self._reject(UpdateStatus.REJECTED_OUT_OF_ORDER)
                self._restart(ResetReason.TIME_RESET)
        self._out_of_order_run = 0
        if np.any(np.abs(z - self._centre) > self._box):
            return self._reject(UpdateStatus.REJECTED_OUT_OF_TABLE)
        if mallet is not None and not mallet.is_finite():
            c.mallet_ignored += 1
            mallet = None
        self._t_sample = t
        if self._tracking and t - self._t_valid > self.config.loss_timeout:
            self._restart(ResetReason.LOSS)
        if not self._tracking:
            return self._initialise_with(t, z)
        return self._track(t, z, mallet)

    # ---- internals
    def _reject(self, status: UpdateStatus) -> UpdateStatus:
        key = status.value
        self._counters.rejected[key] = self._counters.rejected.get(key, 0) + 1
        return status

    def _count_reset(self, reason: ResetReason) -> None:
        c = self._counters
        c.resets += 1
        c.resets_by_reason[reason.value] = c.resets_by_reason.get(reason.value, 0) + 1

    def _restart(self, reason: ResetReason) -> None:
        """Count a reset for ``reason`` and drop the belief: the next samples re-initialise it."""
        self._count_reset(reason)
        self._tracking = False
        self._t_contact = -math.inf
        self._init_buf.clear()
        self._gated_buf.clear()
        self._cov = np.diag(self.config.unknown_cov_diag).astype(float)
        self._mean = np.concatenate([self._mean[:2], np.zeros(2)])

    def _fit_slide(
        self, samples: list[tuple[float, np.ndarray]], tol: float
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Least-squares free slide through samples; state and covariance at the last one.

        Returns None when the fit is not consistent (RMS residual above ``tol`` or the
        speed above ``max_speed``).
        """
        t_last = samples[-1][0]
        rows, rhs = [], []
        for ti, zi in samples:
            a, b = self.model.free_transition(ti - t_last)
            rows.append(_H @ a)
            rhs.append(zi - _H @ b)
        design = np.vstack(rows)
        y = np.concatenate(rhs)
        try:
            info = design.T @ design
            cov = np.linalg.inv(info) * self.config.mocap_sigma**2
        except np.linalg.LinAlgError:
            return None
        mean = cov @ design.T @ y / self.config.mocap_sigma**2
        resid = y - design @ mean
        if not np.all(np.isfinite(mean)):
            return None
        if math.sqrt(float(np.mean(resid**2))) > tol:
            return None
        if float(np.linalg.norm(mean[2:])) > self.config.max_speed:
            return None
        cov[2, 2] = max(cov[2, 2], self.config.init_vel_var_min)
        cov[3, 3] = max(cov[3, 3], self.config.init_vel_var_min)
        return mean, _sym_pd(cov, self.config.cov_floor)

    def _begin_tracking(self, t: float, mean: np.ndarray, cov: np.ndarray) -> None:
        self._mean, self._cov = mean, cov
        self._t_state = self._t_valid = t
        self._tracking = True
        self._since_init = 0
        self._mode = Mode.FREE
        self._init_buf.clear()
        self._gated_buf.clear()
        self._counters.initialisations += 1

    def _initialise_with(self, t: float, z: np.ndarray) -> UpdateStatus:
        buf = self._init_buf
        buf.append((t, z.copy()))
        while buf and t - buf[0][0] > self.config.init_max_span:
            buf.popleft()
        self._mean = np.concatenate([z, np.zeros(2)])
        while len(buf) >= self.config.init_samples:
            fit = self._fit_slide(list(buf)[-self.config.init_samples:],
                                  self.config.init_consistency)
            if fit is not None:
                self._begin_tracking(t, *fit)
                return UpdateStatus.INITIALISED
            buf.popleft()  # a contact or an outlier inside the window: drop the oldest
        return UpdateStatus.INITIALISING

    def _track(self, t: float, z: np.ndarray, mallet: MalletState | None) -> UpdateStatus:
        dt = t - self._t_state
        m0 = None
        if mallet is not None:
            m0 = MalletState(mallet.pos - mallet.vel * dt, mallet.vel)
        res = self.model.step(self._mean, self._cov, dt, m0, mix_contacts=True)
        mean, cov = res.mean, res.cov
        q_a = self.config.accel_noise_density
        if q_a > 0.0 and dt > 0.0:
            cov = cov + q_a * (dt**3 / 3.0 * _QA + dt**2 / 2.0 * _QB + dt * _QC)
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
            self._restart(ResetReason.DIVERGED)
            return self._initialise_with(t, z)
        cov = _sym_pd(cov, self.config.cov_floor)
        if res.mode != Mode.FREE:
            self._t_contact = t
        innov = z - mean[:2]
        s_inv = _inv2(cov[:2, :2] + self._r)
        d2 = float(innov @ s_inv @ innov)
        tau = t - self._t_contact
        after_contact = 0.0 <= tau <= self.config.contact_window
        if d2 > (self._contact_gate if after_contact else self._gate):
            beta = self._inflation(innov, cov[:2, :2], tau) if after_contact else None
            if beta is None:
                self._counters.gated += 1
                if self._since_init < self.config.init_probation:
                    self._restart(ResetReason.BAD_INIT)
                    return self._initialise_with(t, z)
                return self._handle_gated(t, z, mean)
            self._counters.inflated += 1
            cov = cov + beta * (tau * tau * _QA + tau * _QB + _QC)
            s_inv = _inv2(cov[:2, :2] + self._r)
        gain = cov[:, :2] @ s_inv  # K = P H^T S^-1
        i_kh = _EYE4 - gain @ _H
        self._mean = mean + gain @ innov
        self._cov = _sym_pd(i_kh @ cov @ i_kh.T + gain @ self._r @ gain.T, self.config.cov_floor)
        self._t_state = self._t_valid = t
        self._mode = res.mode
        self._gated_buf.clear()
        self._counters.updates += 1
        self._since_init += 1
        return UpdateStatus.ACCEPTED

    def _inflation(self, innov: np.ndarray, p_pos: np.ndarray, tau: float) -> float | None:
        """Smallest extra velocity variance ``beta`` [m^2/s^2] at a contact ``tau`` [s] ago
        that brings ``innov`` inside the gate (position variance grows by ``beta tau^2``).

        None when even ``contact_velocity_sigma_max`` leaves the sample outside the gate
        (an outlier, not a contact the model got wrong).
        """
        r2 = self.config.mocap_sigma**2
        lam, vec = np.linalg.eigh(p_pos / r2)
        lam = np.maximum(lam, 0.0) + 1.0
        u2 = (vec.T @ innov) ** 2 / r2
        scale = tau * tau / r2
        target = self._contact_gate

        def d2(beta: float) -> float:
            return float(np.sum(u2 / (lam + beta * scale)))

        hi = self.config.contact_velocity_sigma_max**2
        if scale <= 0.0 or d2(hi) > self._gate:
            return None
        if d2(hi) > target:
            return hi
        lo = 0.0
        for _ in range(40):  # bisection: d2 falls monotonically with beta
            mid = 0.5 * (lo + hi)
            if d2(mid) > target:
                lo = mid
            else:
                hi = mid
            if hi - lo < 1e-3 * hi:
                break
        return hi

    def _handle_gated(self, t: float, z: np.ndarray, predicted: np.ndarray) -> UpdateStatus:
        buf = self._gated_buf
        buf.append((t, z.copy()))
        n = self.config.teleport_samples
        while len(buf) > n:
            buf.popleft()
        if len(buf) < n:
            return UpdateStatus.GATED
        fit = self._fit_slide(list(buf), self.config.teleport_consistency)
        if fit is None:
            return UpdateStatus.GATED
        far = float(np.linalg.norm(fit[0][:2] - predicted[:2])) > self.config.teleport_threshold
        self._count_reset(ResetReason.TELEPORT if far else ResetReason.DIVERGED)
        self._begin_tracking(t, *fit)
        return UpdateStatus.INITIALISED
