"""The measures of the chaos harness, computed from what the fault injector recorded.

Pure functions of time series (sim time [s]); no ROS. Each takes the rows of
:class:`airli_ros.nodes.fault_injector.Recording` (plain tuples) and a window.

* **brake**: after the last fresh (non-braking) mallet reference, the joint commands'
  largest joint speed falls monotonically to the hold (joint_qp holds a braked arm with
  dq = 0 exactly; without a hold, the first command at or below the rest speed).
  ``brake`` is the first command of that fall (the first one slower than the peak before
  it), ``rest`` the hold, both measured from the last fresh reference to the command's
  stamp (where it starts: the tick that computed it plus the joint QP's ``lead``).
* **resume**: the first instant from which every internal stream (a valid puck state, a
  mode, a contact plan, a non-braking reference, a joint command) arrived within the
  freshness window.
* **re-acquire**: from the first puck sample relayed after a mocap gap to the first valid
  puck state that refers to it (stamp at or after that sample's stamp).
* **lag**: how far behind the clock the commands and references arrive (receive time minus
  the time they were computed for); a node that queues work shows a growing lag.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = [
    "BrakeTimes",
    "last_fresh_reference",
    "brake_times",
    "resume_time",
    "reacquire_time",
    "max_lag",
    "goals_conceded",
    "count_in",
]


@dataclass(frozen=True)
class BrakeTimes:
    """[s] from the last fresh reference; None when not seen in the window."""

    brake_s: float | None
    rest_s: float | None


def last_fresh_reference(references: Sequence[tuple[float, float, bool]],
                         before_t: float) -> float | None:
    """Receive time of the last non-braking reference at or before ``before_t``."""
    times = [recv for recv, _, brake in references if not brake and recv <= before_t]
    return max(times) if times else None


def brake_times(commands: Sequence[tuple[float, float, float]], t_fresh: float, t_end: float,
                rest_speed: float) -> BrakeTimes:
    """When the commands braked to rest after the last fresh reference (module docstring).

    Args:
        commands: (receive time, stamp, largest commanded joint speed [rad/s]) rows.
        t_fresh: [s] receive time of the last fresh reference.
        t_end: [s] end of the window (a fresh reference again, or the trial end).
        rest_speed: [rad/s] at rest at or below this.
    """
    rows = [(stamp, speed) for _, stamp, speed in commands
            if t_fresh < stamp <= t_end and math.isfinite(speed)]
    # the hold (dq exactly 0) marks a finished brake; else the first command at rest
    rest = next((i for i, (_, s) in enumerate(rows) if s == 0.0), None)
    if rest is None:
        rest = next((i for i, (_, s) in enumerate(rows) if s <= rest_speed), None)
    if rest is None:
        return BrakeTimes(None, None)
    start = rest
    while start > 0 and rows[start - 1][1] > rows[start][1]:
        start -= 1  # walk back over the monotone fall to its peak
    onset = min(start + 1, rest) if start < rest else rest
    return BrakeTimes(rows[onset][0] - t_fresh, rows[rest][0] - t_fresh)


def resume_time(streams: Sequence[Sequence[float]], t_from: float, t_end: float,
                window_s: float) -> float | None:
    """[s] after ``t_from`` until every stream had a message within ``window_s``; None: never.

    Args:
        streams: receive times of each stream (only the messages that count, e.g. valid
            puck states and non-braking references).
        t_from: [s] start of the wait (a fault's end, a restarted node up).
        t_end: [s] end of the window.
        window_s: [s] freshness window.
    """
    if not streams:
        return 0.0
    sorted_streams = [sorted(s) for s in streams]

    def fresh(s: list[float], t: float) -> bool:
        i = bisect.bisect_right(s, t)  # s[i - 1] is the newest at or before t
        return i > 0 and s[i - 1] > t - window_s

    events = sorted({t for s in streams for t in s if t_from <= t <= t_end})
    for t in [t_from, *events]:
        if all(fresh(s, t) for s in sorted_streams):
            return t - t_from
    return None


def reacquire_time(samples: Sequence[tuple[float, float]], puck: Sequence[tuple[float, float, bool]],
                   gap_end: float) -> float | None:
    """[s] from the first sample relayed at or after ``gap_end`` to the valid state it gave.

    Args:
        samples: (publish time, stamp) of the puck samples the injector relayed.
        puck: (receive time, stamp, valid) of the estimator's puck states.
        gap_end: [s] when the mocap gap ended.
    """
    first = next(((t, s) for t, s in samples if t >= gap_end), None)
    if first is None:
        return None
    t_pub, stamp = first
    got = [recv for recv, st, valid in puck if valid and st >= stamp - 1e-9 and recv >= t_pub]
    return min(got) - t_pub if got else None


def max_lag(commands: Sequence[tuple[float, float, float]],
            references: Sequence[tuple[float, float, bool]], t0: float, t1: float,
            reference_lead_s: float, command_lead_s: float = 0.0) -> float:
    """[s] the largest receive delay of commands and references received in [t0, t1].

    A command is stamped ``command_lead_s`` after the tick that computed it (the joint
    QP's ``lead``: where it starts); a reference with the time it is for,
    ``reference_lead_s`` after its tick.
    """
    lags = [recv - (stamp - command_lead_s) for recv, stamp, _ in commands if t0 <= recv <= t1]
    lags += [recv - (stamp - reference_lead_s) for recv, stamp, _ in references if t0 <= recv <= t1]
    return max(lags, default=0.0)


def goals_conceded(status: Sequence[tuple[float, int, float]], t0: float, t1: float) -> int:
    """Goals of the opponent between ``t0`` and ``t1`` (from the game status rows)."""
    before = [theirs for recv, theirs, _ in status if recv <= t0]
    during = [theirs for recv, theirs, _ in status if t0 < recv <= t1]
    if not during:
        return 0
    start = before[-1] if before else during[0]
    return max(0, max(during) - start)


def count_in(times: Sequence[float], t0: float, t1: float) -> int:
    """How many of ``times`` lie in [t0, t1]."""
    return sum(1 for t in times if t0 <= t <= t1)
