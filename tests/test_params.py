"""Parameter files load into validated frozen dataclasses; bad values name the key."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from airli_ros.core.errors import ConfigError
from airli_ros.core.geometry import RobotParams, TableGeometry, load_robot, load_table
from airli_ros.core.params import from_mapping, load_yaml


def test_table_numbers_match_the_challenge() -> None:
    t = load_table()
    assert t.x_rim == pytest.approx(0.974)
    assert t.y_rim == pytest.approx(0.519)
    assert t.goal_half_width == pytest.approx(0.125)
    assert t.base_offset_x == pytest.approx(1.51)
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.length = 2.0  # type: ignore[misc]


def test_frames_round_trip() -> None:
    t = load_table()
    rng = np.random.default_rng(0)
    p = rng.uniform(-1, 1, size=(50, 3))
    np.testing.assert_allclose(t.base_to_table(t.table_to_base(p)), p, atol=1e-15)
    np.testing.assert_allclose(t.opponent_base_to_table(t.table_to_opponent_base(p)), p, atol=1e-15)
    # the table centre is at x = 1.51 in both bases
    np.testing.assert_allclose(t.table_to_base(np.zeros(3)), [1.51, 0, 0.1])
    np.testing.assert_allclose(t.table_to_opponent_base(np.zeros(3)), [1.51, 0, 0.1])


def test_robot_limits_in_si() -> None:
    r = load_robot()
    np.testing.assert_allclose(np.rad2deg(r.q_max), [170, 120, 170, 120, 170, 120, 175])
    np.testing.assert_allclose(np.rad2deg(r.dq_max), [85, 85, 100, 75, 130, 135, 135])
    assert r.mallet_z_base == pytest.approx(0.1)


@pytest.mark.parametrize(
    ("cls", "data", "needle"),
    [
        (TableGeometry, {"length": -1.0}, "length"),
        (TableGeometry, {"puck_radius": "big"}, "puck_radius"),
        (TableGeometry, {"goal_width": 1.5}, "goal_width"),
        (TableGeometry, {"lenght": 1.9}, "unknown key"),
        (TableGeometry, {"base_pos_table": [0, 0]}, "base_pos_table"),
        (RobotParams, {"limit_fraction": 1.5}, "limit_fraction"),
        (RobotParams, {"q_max_deg": [170] * 6}, "q_max_deg"),
        (RobotParams, {"ee_z_tol": float("nan")}, "ee_z_tol"),
    ],
)
def test_bad_values_fail_naming_the_key(cls: type, data: dict, needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        from_mapping(cls, data, where="test.yaml")


def test_out_of_range_message_gives_the_range() -> None:
    with pytest.raises(ConfigError) as info:
        from_mapping(TableGeometry, {"mallet_radius": 3.0}, where="table.yaml")
    assert "table.yaml.mallet_radius" in str(info.value)
    assert "[0.005, 0.2]" in str(info.value)


def test_missing_file_is_a_config_error(tmp_path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_yaml(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_yaml(bad)


def test_dataclass_defaults_equal_the_yaml() -> None:
    """The defaults in code are the same facts as params/*.yaml (no silent drift)."""
    assert RobotParams() == load_robot()
    assert TableGeometry() == load_table()


def test_every_parameter_file_loads_through_airli_params(capsys) -> None:
    """`airli params` validates each YAML file in params/ with its component's loader."""
    from pathlib import Path

    from airli_ros.cli import main
    from airli_ros.jobs.params_check import LOADERS

    assert main(["params"]) == 0
    out = capsys.readouterr().out
    assert out.count("ok    params/") == len(LOADERS)
    stems = {p.stem for p in (Path(__file__).resolve().parents[1] / "params").glob("*.yaml")}
    generated = {"puck_dynamics", "speed_map", "energy_model", "shooting_dataset_meta"}
    assert stems - generated - set(LOADERS) == set()


def test_the_mpc_and_the_joint_qp_share_their_period_and_lead() -> None:
    """The MPC plans from where the command in flight ends, the QP steps from there: both
    start ``lead`` after the tick (the QP node takes references to be ``lead + dt`` ahead
    of the tick that computed them)."""
    from airli_ros.core.joint_qp import JointQpConfig
    from airli_ros.core.params import load_section
    from airli_ros.core.vpsto import MpcConfig

    mpc = load_section(MpcConfig, "control", "mpc")
    qp = load_section(JointQpConfig, "control", "joint_qp")
    assert mpc.lead == pytest.approx(qp.lead) and mpc.dt == pytest.approx(qp.dt)
    assert 0.0 <= qp.lead <= qp.dt  # at most one command in flight
