"""Start states of the sim's tasks (the challenge's distributions).

:func:`sample_task_start` draws where the puck starts, how it moves, which
opponent the far robot plays and how many agent steps the task lasts. The
numbers live in params/referee.yaml (section ``tasks``; the lengths in the
``referee`` section). Table frame throughout; headings are measured from the
-x direction (toward our goal), so vx = -speed cos(heading), vy = speed sin(heading).

* hit: puck in x in hit_x_range, |y| <= hit_y_abs_max, speed uniform in
  hit_speed_range, heading uniform within +-hit_heading_half_range of -x
  (the challenge's pi/2 + 0.1: mostly toward us, never far into the opponent's
  half), spin uniform within +-hit_spin_abs_max; opponent "figure8".
* defend: puck on the opponent's half (defend_x_range, |y| <= defend_y_abs_max),
  speed in defend_speed_range, heading within +-defend_heading_half_range of -x,
  so vx <= -cos(0.5) m/s: with the table's slide decay (dv/dt = -0.5 v) the puck
  travels >= 2 m, more than the <= 0.75 m it needs to reach our half; spin
  within +-defend_spin_abs_max; opponent "home".
* prepare: puck at rest in a side strip (along the |y| = 0.519 rim of our half)
  or in the bottom strip (in front of our end rim, beside the goal mouth), the
  strip chosen with probability proportional to its area, y sign at random;
  opponent "home".
* match: puck at rest at |x| in match_x_abs_range, |y| <= match_y_abs_max on a
  random half; opponent "external".

An opponent "baseline" is the challenge's baseline agent driven by the sim
(:mod:`sim_bridge.baseline_opponent`); "parked" holds the far robot with its
mallet at ``parked_ee_base`` (its own base frame), beside its goal and out of
the lines that shots into the mouth take: an empty goal, for measuring what the
shot model predicts (its P(goal) has no opponent in it).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from airli_ros.core.errors import ConfigError
from airli_ros.core.geometry import TableGeometry
from airli_ros.core.params import load_section, param
from sim_bridge.referee import TASKS, RefereeConfig, load_referee_config

__all__ = ["TASKS", "OPPONENTS", "TaskConfig", "TaskStart", "load_task_config", "sample_task_start"]

OPPONENTS = ("figure8", "home", "external", "baseline", "parked")


@dataclass(frozen=True)
class TaskConfig:
    """Start distributions of the tasks (params/referee.yaml, section ``tasks``)."""

    hit_x_range: tuple[float, ...] = param((-0.7, -0.2), unit="m", length=2, lo=-1.0, hi=1.0)
    hit_y_abs_max: float = param(0.39125, unit="m", lo=0.0, hi=1.0)
    hit_speed_range: tuple[float, ...] = param((0.0, 0.5), unit="m/s", length=2, lo=0.0, hi=10.0)
    hit_heading_half_range: float = param(1.6708, unit="rad", lo=0.0, hi=np.pi)
    hit_spin_abs_max: float = param(2.0, unit="rad/s", lo=0.0, hi=100.0)
    defend_x_range: tuple[float, ...] = param((0.29, 0.65), unit="m", length=2, lo=-1.0, hi=1.0)
    defend_y_abs_max: float = param(0.4, unit="m", lo=0.0, hi=1.0)
    defend_speed_range: tuple[float, ...] = param((1.0, 3.0), unit="m/s", length=2, lo=0.0, hi=10.0)
    defend_heading_half_range: float = param(0.5, unit="rad", lo=0.0, hi=np.pi / 2)
    defend_spin_abs_max: float = param(10.0, unit="rad/s", lo=0.0, hi=100.0)
    prepare_side_x_range: tuple[float, ...] = param(
        (-0.8, -0.2), unit="m", length=2, lo=-1.0, hi=1.0)
    prepare_side_y_abs_range: tuple[float, ...] = param(
        (0.39125, 0.48535), unit="m", length=2, lo=0.0, hi=1.0)
    prepare_bottom_x_range: tuple[float, ...] = param(
        (-0.94, -0.8), unit="m", length=2, lo=-1.0, hi=1.0)
    prepare_bottom_y_abs_range: tuple[float, ...] = param(
        (0.125, 0.48535), unit="m", length=2, lo=0.0, hi=1.0)
    match_x_abs_range: tuple[float, ...] = param((0.2, 0.7), unit="m", length=2, lo=0.0, hi=1.0)
    match_y_abs_max: float = param(0.39125, unit="m", lo=0.0, hi=1.0)
    hit_opponent: str = param("figure8", choices=OPPONENTS)
    defend_opponent: str = param("home", choices=OPPONENTS)
    prepare_opponent: str = param("home", choices=OPPONENTS)
    match_opponent: str = param("external", choices=OPPONENTS)
    parked_ee_base: tuple[float, ...] = param(
        (0.62, 0.42), unit="m", length=2, lo=-2.0, hi=2.0,
        doc='the far robot\'s EE (x, y in its base frame) for opponent "parked"')

    def validate(self) -> None:
        """Every range must be ordered (lo <= hi).

        Raises:
            ConfigError: naming the first range that is not.
        """
        for name in ("hit_x_range", "hit_speed_range", "defend_x_range", "defend_speed_range",
                     "prepare_side_x_range", "prepare_side_y_abs_range", "prepare_bottom_x_range",
                     "prepare_bottom_y_abs_range", "match_x_abs_range"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ConfigError(f"tasks.{name}: lower end {lo} is above upper end {hi}")

    def check_table(self, table: TableGeometry) -> None:
        """Every start position must leave the whole puck on the table.

        Raises:
            ConfigError: naming the range that reaches beyond the rims.
        """
        x_max, y_max = table.puck_bounds_table()
        xs = {"hit_x_range": self.hit_x_range, "defend_x_range": self.defend_x_range,
              "prepare_side_x_range": self.prepare_side_x_range,
              "prepare_bottom_x_range": self.prepare_bottom_x_range,
              "match_x_abs_range": self.match_x_abs_range}
        ys = {"hit_y_abs_max": self.hit_y_abs_max, "defend_y_abs_max": self.defend_y_abs_max,
              "prepare_side_y_abs_range": max(self.prepare_side_y_abs_range),
              "prepare_bottom_y_abs_range": max(self.prepare_bottom_y_abs_range),
              "match_y_abs_max": self.match_y_abs_max}
        for name, (lo, hi) in xs.items():
            if max(abs(lo), abs(hi)) > x_max:
                raise ConfigError(f"tasks.{name} reaches |x| > {x_max:.5f} m (rim - puck radius)")
        for name, y in ys.items():
            if y > y_max:
                raise ConfigError(f"tasks.{name} reaches |y| > {y_max:.5f} m (rim - puck radius)")

    def opponent_of(self, task: str) -> str:
        return {"hit": self.hit_opponent, "defend": self.defend_opponent,
                "prepare": self.prepare_opponent, "match": self.match_opponent}[task]


def load_task_config(path: str | Path = "referee") -> TaskConfig:
    """Load :class:`TaskConfig` from the ``tasks`` section of params/referee.yaml."""
    return load_section(TaskConfig, path, "tasks")


@dataclass(frozen=True)
class TaskStart:
    """How a task starts (table frame)."""

    task: str
    puck_pos_table: tuple[float, float]   # [m]
    puck_vel_table: tuple[float, float]   # [m/s]
    puck_spin: float                      # [rad/s]
    opponent: str                         # "figure8" | "home" | "external"
    steps: int                            # length in 20 ms steps (500, or 45000 for a match)


def _uniform(rng: np.random.Generator, bounds: tuple[float, ...]) -> float:
    return float(rng.uniform(bounds[0], bounds[1]))


def _moving(
    rng: np.random.Generator, speed_range: tuple[float, ...], heading_half_range: float,
    spin_abs_max: float,
) -> tuple[tuple[float, float], float]:
    speed = _uniform(rng, speed_range)
    heading = float(rng.uniform(-heading_half_range, heading_half_range))
    spin = float(rng.uniform(-spin_abs_max, spin_abs_max))
    return (-speed * float(np.cos(heading)), speed * float(np.sin(heading))), spin


def sample_task_start(
    task: str,
    rng: np.random.Generator,
    table: TableGeometry,
    config: TaskConfig | None = None,
    referee: RefereeConfig | None = None,
) -> TaskStart:
    """Draw the start of ``task`` from its distribution (see the module docstring).

    Args:
        task: one of :data:`TASKS`.
        rng: the only source of randomness (same seed, same start).
        table: table geometry; the ranges are checked against its rims.
        config: start distributions (default: params/referee.yaml ``tasks``).
        referee: episode and match lengths (default: params/referee.yaml ``referee``).

    Raises:
        ConfigError: unknown task, or a range that does not fit the table.
    """
    if task not in TASKS:
        raise ConfigError(f"unknown task {task!r}; use one of {', '.join(TASKS)}")
    cfg = load_task_config() if config is None else config
    ref = load_referee_config() if referee is None else referee
    cfg.check_table(table)
    vel: tuple[float, float] = (0.0, 0.0)
    spin = 0.0
    if task == "hit":
        pos = (_uniform(rng, cfg.hit_x_range),
               _uniform(rng, (-cfg.hit_y_abs_max, cfg.hit_y_abs_max)))
        vel, spin = _moving(rng, cfg.hit_speed_range, cfg.hit_heading_half_range,
                            cfg.hit_spin_abs_max)
    elif task == "defend":
        pos = (_uniform(rng, cfg.defend_x_range),
               _uniform(rng, (-cfg.defend_y_abs_max, cfg.defend_y_abs_max)))
        vel, spin = _moving(rng, cfg.defend_speed_range, cfg.defend_heading_half_range,
                            cfg.defend_spin_abs_max)
    elif task == "prepare":
        side_area = _area(cfg.prepare_side_x_range, cfg.prepare_side_y_abs_range)
        bottom_area = _area(cfg.prepare_bottom_x_range, cfg.prepare_bottom_y_abs_range)
        total = side_area + bottom_area
        use_side = total <= 0.0 or rng.uniform() < side_area / total
        xr, yr = ((cfg.prepare_side_x_range, cfg.prepare_side_y_abs_range) if use_side
                  else (cfg.prepare_bottom_x_range, cfg.prepare_bottom_y_abs_range))
        sign = 1.0 if rng.integers(2) == 0 else -1.0
        pos = (_uniform(rng, xr), sign * _uniform(rng, yr))
    else:
        sign = 1.0 if rng.integers(2) == 0 else -1.0
        pos = (sign * _uniform(rng, cfg.match_x_abs_range),
               _uniform(rng, (-cfg.match_y_abs_max, cfg.match_y_abs_max)))
    steps = ref.match_steps if task == "match" else ref.episode_steps
    return TaskStart(task=task, puck_pos_table=pos, puck_vel_table=vel, puck_spin=spin,
                     opponent=cfg.opponent_of(task), steps=steps)


def _area(x_range: tuple[float, ...], y_range: tuple[float, ...]) -> float:
    return (x_range[1] - x_range[0]) * (y_range[1] - y_range[0])
