"""`airli shooting generate|train`: the job shares the core's options and writes the dataset."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

import numpy as np
import pytest
import yaml

from airli_ros import cli
from airli_ros.core import shooting as core_shooting
from airli_ros.core.params import PARAMS_DIR
from airli_ros.jobs import shooting as job


def _tiny_params(tmp_path: Path) -> Path:
    """params/shooting.yaml with a coarse grid and few rollouts (a tiny, fast problem)."""
    data = yaml.safe_load((PARAMS_DIR / "shooting.yaml").read_text())
    data["cost"].update(grid_size=9, refine_size=3, mc_samples=4, horizon=1.5)
    path = tmp_path / "shooting_tiny.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_help_lists_generate_and_train(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["shooting", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "generate" in out and "train" in out


def test_same_options_as_the_module_entry_point() -> None:
    """Both parsers come from add_shooting_arguments: the same argv gives the same namespace."""
    argv = ["generate", "--n", "12", "--seed", "3", "--workers", "2", "--out", "x.npz"]
    module_parser = argparse.ArgumentParser()
    core_shooting.add_shooting_arguments(module_parser)
    job_parser = argparse.ArgumentParser()
    job.add_arguments(job_parser)
    a, b = module_parser.parse_args(argv), job_parser.parse_args(argv)
    assert vars(a) == vars(b)
    assert (a.cmd, a.n, a.seed, a.workers, a.out) == ("generate", 12, 3, 2, Path("x.npz"))
    t = job_parser.parse_args(["train", "--data", "d.npz"])
    assert (t.cmd, t.data, t.seed, t.out) == ("train", Path("d.npz"), 0, core_shooting.DEFAULT_WEIGHTS)


def test_command_line_reproduces_the_namespace() -> None:
    parser = argparse.ArgumentParser()
    job.add_arguments(parser)
    args = parser.parse_args(["generate", "--n", "7", "--out", "a b.npz", "--no-progress"])
    line = job.command_line(args)
    assert line == "airli shooting generate --n 7 --seed 0 --workers 1 --out 'a b.npz' --params shooting"
    words = line.split(" ", 2)[2]
    again = parser.parse_args(shlex.split(words))
    assert {k: v for k, v in vars(again).items() if k != "no_progress"} == \
        {k: v for k, v in vars(args).items() if k != "no_progress"}


def test_generate_writes_a_dataset_of_n_states(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ds.npz"
    meta = tmp_path / "meta.yaml"
    params = _tiny_params(tmp_path)
    rc = cli.main(["shooting", "generate", "--n", "4", "--seed", "5", "--out", str(out),
                   "--params", str(params), "--meta-out", str(meta), "--no-progress"])
    assert rc == 0
    assert "4 states" in capsys.readouterr().out
    with np.load(out) as data:
        assert data["states"].shape == (4, 4)
        assert data["a_star"].shape == (4,)
        assert data["cost"].shape == (4, 9)
        assert np.all((data["p_star"] >= 0.0) & (data["p_star"] <= 1.0))
        # the states are those the core samples for this seed
        ref = core_shooting.sample_puck_states(4, np.random.default_rng(5),
                                               core_shooting.load_shooting_params(params).dataset)
        np.testing.assert_allclose(data["states"], ref)
    written = yaml.safe_load(meta.read_text())
    assert written["n"] == 4 and written["seed"] == 5
    assert written["command"].startswith("airli shooting generate --n 4 --seed 5")
