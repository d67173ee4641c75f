"""Max-speed map: the highest mallet speed the arm can give at a point in a direction.

For a grid of mallet positions over our half (base frame, mallet on the table) the
arm configuration is the one the joint QP settles to with its reference posture
(:meth:`IiwaKinematics.inverse_position_nearest`). At that configuration the map
stores, per direction ``d`` in the table plane, the largest ``s`` with

    J_ee dq = (s d, 0)     and     |dq_i| <= f * dq_max_i

(``f`` = 0.95, the referee's fraction; zero vertical velocity keeps the mallet on
the table). This is a small linear programme over the 7 joint velocities, so the
arm's redundancy is used in full. Unreachable grid points store 0.

Lookups interpolate bilinearly in position (clamped to the grid) and linearly,
periodically, in the direction angle. Rebuild the committed map with::

    python -m airli_ros.core.speed_map --out params/speed_map.npz
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from scipy.optimize import linprog

from airli_ros.core.errors import ConfigError, ModelError
from airli_ros.core.geometry import RobotParams, load_robot
from airli_ros.core.kinematics import IiwaKinematics
from airli_ros.core.params import PARAMS_DIR, load_section, param

__all__ = [
    "DEFAULT_MAP_PATH",
    "SpeedMapConfig",
    "SpeedMap",
    "max_speed_lp",
    "weighted_speed",
    "build_speed_map",
    "load_speed_map",
    "main",
]

DEFAULT_MAP_PATH = PARAMS_DIR / "speed_map.npz"
REBUILD_COMMAND = "python -m airli_ros.core.speed_map --out params/speed_map.npz"


@dataclass(frozen=True)
class SpeedMapConfig:
    """Grid of the max-speed map (base frame; ``control.yaml: speed_map``)."""

    x_min: float = param(0.58415, unit="m", lo=0.0, hi=2.0, doc="grid start along x (EE bound)")
    x_max: float = param(1.46185, unit="m", lo=0.0, hi=2.0, doc="grid end along x (our half)")
    y_abs_max: float = param(0.47085, unit="m", lo=0.0, hi=2.0, doc="grid half-width in y")
    nx: int = param(36, lo=2, hi=400)
    ny: int = param(31, lo=2, hi=400)
    n_angles: int = param(72, lo=4, hi=720, doc="directions over 2 pi (even)")
    velocity_fraction: float = param(0.95, lo=0.1, hi=1.0, doc="fraction of dq_max allowed")
    velocity_margin: float = param(
        0.0, unit="rad/s", lo=0.0, hi=1.0,
        doc="kept inside velocity_fraction * dq_max (the joint QP's dq_margin: the map is what it allows)",
    )
    ik_tol: float = param(1e-6, unit="m", lo=1e-12, hi=1e-2, doc="IK residual for reachable")
    link_z_margin: float = param(
        0.01, unit="m", lo=0.0, hi=0.2, doc="wrist/elbow clearance above link_z_min_base"
    )

    def validate(self) -> None:
        if self.x_max <= self.x_min:
            raise ConfigError(f"speed_map.x_max ({self.x_max}) must exceed x_min ({self.x_min})")
        if self.n_angles % 2:
            raise ConfigError(
                f"speed_map.n_angles ({self.n_angles}) must be even (d and -d share a value)"
            )


def max_speed_lp(
    J_ee: np.ndarray, direction_xy: np.ndarray, dq_limit: np.ndarray
) -> tuple[float, np.ndarray]:
    """Largest EE speed along a table-plane direction under joint velocity bounds.

    Args:
        J_ee: linear EE Jacobian (3, 7) [m/rad].
        direction_xy: direction (2,) in the table plane (normalised here).
        dq_limit: joint velocity bounds (7,) [rad/s], symmetric.

    Returns:
        (speed [m/s], dq [rad/s]): the optimum and the joint velocities that give it;
        (0, zeros) when the LP fails.
    """
    d = np.asarray(direction_xy, dtype=float)
    d = d / np.linalg.norm(d)
    n = J_ee.shape[1]
    a_eq = np.hstack([J_ee, -np.array([d[0], d[1], 0.0])[:, None]])
    cost = np.zeros(n + 1)
    cost[-1] = -1.0
    bounds = [(-float(v), float(v)) for v in dq_limit] + [(0.0, None)]
    res = linprog(cost, A_eq=a_eq, b_eq=np.zeros(3), bounds=bounds, method="highs")
    if res.status != 0 or res.x is None:
        return 0.0, np.zeros(n)
    return float(res.x[-1]), np.asarray(res.x[:n])


def weighted_speed(J_ee: np.ndarray, direction_xy: np.ndarray, dq_limit: np.ndarray) -> float:
    """EE speed along a table-plane direction when the joint velocities are the limit-weighted
    least-norm solution of ``J_ee dq = (d, 0)`` scaled to the first bound (a cheap stand-in for
    :func:`max_speed_lp`, at most its value; 0 at a singular ``J_ee``).

    Args:
        J_ee: linear EE Jacobian (3, 7) [m/rad].
        direction_xy: direction (2,) in the table plane (normalised here).
        dq_limit: joint velocity bounds (7,) [rad/s].
    """
    d = np.asarray(direction_xy, dtype=float)
    d = d / np.linalg.norm(d)
    w = np.asarray(dq_limit, dtype=float) ** 2
    try:
        dq = (J_ee * w).T @ np.linalg.solve((J_ee * w) @ J_ee.T, np.array([d[0], d[1], 0.0]))
    except np.linalg.LinAlgError:
        return 0.0
    worst = float(np.max(np.abs(dq) / np.asarray(dq_limit, dtype=float)))
    return 1.0 / worst if worst > 0.0 and math.isfinite(worst) else 0.0


class SpeedMap:
    """Gridded max mallet speed with bilinear (position) / periodic linear (angle) lookup.

    Args:
        x: grid x coordinates (nx,) [m], base frame, increasing and uniform.
        y: grid y coordinates (ny,) [m], increasing and uniform.
        speed: max speed (nx, ny, n_angles) [m/s] at angles ``2 pi k / n_angles``.
        q: arm configuration (nx, ny, 7) [rad] used at each grid point.
        reachable: (nx, ny) bool, IK reached the point within the arm's constraints.
        meta: provenance (command, seed, grid, posture).

    Raises:
        ModelError: inconsistent shapes or a non-uniform grid.
    """

    def __init__(
        self,
        x: np.ndarray,
        y: np.ndarray,
        speed: np.ndarray,
        q: np.ndarray,
        reachable: np.ndarray,
        meta: dict[str, Any] | None = None,
    ) -> None:
        self.x = np.asarray(x, dtype=float).copy()
        self.y = np.asarray(y, dtype=float).copy()
        self.speed = np.asarray(speed, dtype=float).copy()
        self.q = np.asarray(q, dtype=float).copy()
        self.reachable = np.asarray(reachable, dtype=bool).copy()
        self.meta = dict(meta or {})
        nx, ny = self.x.size, self.y.size
        if nx < 2 or ny < 2 or self.speed.ndim != 3 or self.speed.shape[:2] != (nx, ny):
            raise ModelError(
                f"speed map: speed shape {self.speed.shape} does not match grid ({nx}, {ny})"
            )
        if self.q.shape != (nx, ny, 7) or self.reachable.shape != (nx, ny):
            raise ModelError("speed map: q must be (nx, ny, 7) and reachable (nx, ny)")
        for name, g in (("x", self.x), ("y", self.y)):
            h = np.diff(g)
            if np.any(h <= 0) or np.ptp(h) > 1e-9 * max(1.0, float(np.abs(g).max())):
                raise ModelError(f"speed map: {name} grid must be uniform and increasing")
        self.n_angles = int(self.speed.shape[2])
        self._hx = float(self.x[1] - self.x[0])
        self._hy = float(self.y[1] - self.y[0])
        self._ha = 2.0 * math.pi / self.n_angles
        # per cell (ix, iy, angle k): the 8 corner values, so a lookup is one gather
        sp = self.speed
        nxt = np.roll(sp, -1, axis=2)
        corners = [
            sp[:-1, :-1],
            sp[:-1, 1:],
            sp[1:, :-1],
            sp[1:, 1:],
            nxt[:-1, :-1],
            nxt[:-1, 1:],
            nxt[1:, :-1],
            nxt[1:, 1:],
        ]
        self._corners = np.stack(corners, axis=-1).reshape(-1, 8)

    @property
    def angles(self) -> np.ndarray:
        """[rad] the grid's direction angles (n_angles,)."""
        return np.arange(self.n_angles) * self._ha

    def max_speed(self, pos_xy: np.ndarray, angle: np.ndarray | float) -> Any:
        """Max mallet speed [m/s] at positions ``pos_xy`` (..., 2) [m], directions ``angle`` [rad].

        Shapes broadcast (``pos_xy[..., 0]`` against ``angle``); positions outside the
        grid take the nearest edge value. Returns a float for scalar inputs.
        """
        p = np.asarray(pos_xy, dtype=float)
        out = self.max_speed_xy(p[..., 0], p[..., 1], angle)
        if np.ndim(out) == 0:
            return float(out)
        return out

    def max_speed_xy(self, x: np.ndarray, y: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
        """:meth:`max_speed` with the coordinates given separately (arrays broadcast)."""
        px, py, a = np.broadcast_arrays(
            np.asarray(x, dtype=float), np.asarray(y, dtype=float), np.asarray(angle, dtype=float)
        )
        nx, ny, na = self.x.size, self.y.size, self.n_angles
        fx = np.clip((px - self.x[0]) * (1.0 / self._hx), 0.0, nx - 1.0)
        fy = np.clip((py - self.y[0]) * (1.0 / self._hy), 0.0, ny - 1.0)
        ix = np.minimum(fx.astype(np.intp), nx - 2)
        iy = np.minimum(fy.astype(np.intp), ny - 2)
        tx = fx - ix
        ty = fy - iy
        fa = a * (1.0 / self._ha)
        fa_floor = np.floor(fa)
        ta = fa - fa_floor
        ia = fa_floor.astype(np.intp) % na
        c = self._corners[(ix * (ny - 1) + iy) * na + ia]  # (..., 8) one gather
        sx, sy = 1.0 - tx, 1.0 - ty
        w00, w01, w10, w11 = sx * sy, sx * ty, tx * sy, tx * ty
        v0 = w00 * c[..., 0] + w01 * c[..., 1] + w10 * c[..., 2] + w11 * c[..., 3]
        v1 = w00 * c[..., 4] + w01 * c[..., 5] + w10 * c[..., 6] + w11 * c[..., 7]
        return v0 + ta * (v1 - v0)

    @property
    def dq_limit(self) -> np.ndarray | None:
        """(7,) [rad/s] joint velocity bounds the map was built with (None if not recorded)."""
        lim = self.meta.get("dq_limit")
        return None if lim is None else np.asarray(lim, dtype=float)

    def configuration(self, pos_xy: np.ndarray) -> np.ndarray:
        """Grid configuration (7,) [rad] nearest to ``pos_xy`` (a seed for IK)."""
        p = np.asarray(pos_xy, dtype=float)
        ix = int(np.clip(round((p[0] - self.x[0]) / self._hx), 0, self.x.size - 1))
        iy = int(np.clip(round((p[1] - self.y[0]) / self._hy), 0, self.y.size - 1))
        return self.q[ix, iy].copy()

    def save(self, path: str | Path) -> None:
        """Write the map (float32, compressed) to ``path`` (.npz)."""
        np.savez_compressed(
            Path(path),
            x=self.x,
            y=self.y,
            speed=self.speed.astype(np.float32),
            q=self.q.astype(np.float32),
            reachable=self.reachable,
            meta=np.array(yaml.safe_dump(self.meta, sort_keys=False)),
        )

    @classmethod
    def load(cls, path: str | Path = DEFAULT_MAP_PATH) -> SpeedMap:
        """Read a map written by :meth:`save`.

        Raises:
            ModelError: the file is missing or malformed; the message names the rebuild command.
        """
        path = Path(path)
        if not path.exists():
            raise ModelError(f"speed map not found: {path}; rebuild with `{REBUILD_COMMAND}`")
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = yaml.safe_load(str(data["meta"])) if "meta" in data else {}
                return cls(data["x"], data["y"], data["speed"], data["q"], data["reachable"], meta)
        except (KeyError, ValueError, OSError) as exc:
            raise ModelError(
                f"speed map {path} is malformed ({exc}); rebuild with `{REBUILD_COMMAND}`"
            ) from exc


def load_speed_map(path: str | Path = DEFAULT_MAP_PATH) -> SpeedMap:
    """Load the committed max-speed map (see :meth:`SpeedMap.load`)."""
    return SpeedMap.load(path)


def _serpentine(nx: int, ny: int) -> list[tuple[int, int]]:
    order: list[tuple[int, int]] = []
    for ix in range(nx):
        cols = range(ny) if ix % 2 == 0 else range(ny - 1, -1, -1)
        order.extend((ix, iy) for iy in cols)
    return order


def build_speed_map(
    kin: IiwaKinematics,
    config: SpeedMapConfig,
    q_posture: np.ndarray,
    *,
    progress: bool = True,
    meta: dict[str, Any] | None = None,
) -> SpeedMap:
    """Compute the max-speed map (deterministic: no random draws).

    Args:
        kin: arm kinematics.
        config: the grid.
        q_posture: the joint QP's reference posture (7,) [rad]; each grid point uses the
            configuration nearest to it.
        progress: show a tqdm progress bar.
        meta: extra provenance to store.

    Returns:
        The map; unreachable points (IK residual, joint or wrist/elbow limits) hold 0.
    """
    robot: RobotParams = kin.robot
    x = np.linspace(config.x_min, config.x_max, config.nx)
    y = np.linspace(-config.y_abs_max, config.y_abs_max, config.ny)
    na = config.n_angles
    angles = np.arange(na) * (2.0 * math.pi / na)
    half = na // 2
    dq_limit = config.velocity_fraction * robot.dq_max - config.velocity_margin
    speed = np.zeros((config.nx, config.ny, na))
    q_grid = np.zeros((config.nx, config.ny, 7))
    reachable = np.zeros((config.nx, config.ny), dtype=bool)
    q_lim = robot.q_max * robot.limit_fraction
    link_z_min = robot.link_z_min_base + config.link_z_margin
    order = _serpentine(config.nx, config.ny)
    iterator: Any = order
    if progress:
        from tqdm import tqdm

        iterator = tqdm(order, desc="speed map", unit="pt")
    seed = robot.q_home_array.copy()
    for ix, iy in iterator:
        target = np.array([x[ix], y[iy], robot.ee_z_base])
        q, err = kin.inverse_position_nearest(target, q_posture, seed)
        if err > config.ik_tol:  # continuation lost (edge of reach): retry from home
            q, err = kin.inverse_position_nearest(target, q_posture, robot.q_home_array)
        arm = kin.forward(q)
        ok = (
            err <= config.ik_tol
            and bool(np.all(np.abs(q) < q_lim - 1e-9))
            and arm.wrist_pos[2] >= link_z_min
            and arm.elbow_pos[2] >= link_z_min
        )
        q_grid[ix, iy] = q
        reachable[ix, iy] = ok
        if ok:
            seed = q
            J = kin.ee_jacobian(q)
            for k in range(half):
                s, _ = max_speed_lp(
                    J, np.array([math.cos(angles[k]), math.sin(angles[k])]), dq_limit
                )
                speed[ix, iy, k] = s
                speed[ix, iy, k + half] = s  # dq -> -dq maps d to -d
    info = {
        "command": REBUILD_COMMAND,
        "seed": 0,
        "deterministic": True,
        "grid": {
            "x": [float(config.x_min), float(config.x_max), int(config.nx)],
            "y": [float(-config.y_abs_max), float(config.y_abs_max), int(config.ny)],
            "n_angles": int(na),
        },
        "config": asdict(config),
        "q_posture": [float(v) for v in q_posture],
        "dq_limit": [float(v) for v in dq_limit],
        "ee_z_base": float(robot.ee_z_base),
        "reachable_fraction": float(reachable.mean()),
    }
    info.update(meta or {})
    return SpeedMap(x, y, speed, q_grid, reachable, info)


def main(argv: Sequence[str] | None = None) -> int:
    """Rebuild the max-speed map and its sidecar YAML (provenance)."""
    parser = argparse.ArgumentParser(description="Rebuild the max mallet speed map.")
    parser.add_argument("--out", type=Path, default=DEFAULT_MAP_PATH, help="output .npz")
    parser.add_argument(
        "--params", default="control", help="parameter file with speed_map and joint_qp"
    )
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)

    from airli_ros.core.joint_qp import JointQpConfig  # the posture the QP holds

    config = load_section(SpeedMapConfig, args.params, "speed_map")
    qp_config = load_section(JointQpConfig, args.params, "joint_qp")
    kin = IiwaKinematics(load_robot())
    t0 = time.perf_counter()
    smap = build_speed_map(
        kin, config, np.asarray(qp_config.q_posture), progress=not args.no_progress
    )
    elapsed = time.perf_counter() - t0
    smap.meta["build_seconds"] = round(elapsed, 1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    smap.save(args.out)
    sidecar = args.out.with_suffix(".yaml")
    header = (
        f"# Provenance of {args.out.name} (max mallet speed map, base frame).\n"
        f"# Generated by: {REBUILD_COMMAND}\n"
        "# speed[ix, iy, k] [m/s] at (x[ix], y[iy]) in direction 2 pi k / n_angles; "
        "q[ix, iy] [rad] the arm configuration used.\n"
    )
    sidecar.write_text(header + yaml.safe_dump(smap.meta, sort_keys=False))
    size_kib = args.out.stat().st_size / 1024
    print(f"wrote {args.out} ({size_kib:.0f} KiB) and {sidecar} in {elapsed:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
