"""Offline stochastic optimal shooting: the dataset and the energy model.

``airli shooting generate --n N [--seed S] [--workers K] [--out FILE] [--meta-out YAML]``
solves the shooting problem for N puck states sampled over our hit region
(:func:`airli_ros.core.shooting.generate_dataset`); ``airli shooting train --data FILE
[--out params/energy_model.pt]`` distils that dataset into the energy model
(:func:`airli_ros.core.shooting.train_energy_model`). The options are those of
``python -m airli_ros.core.shooting`` (one shared definition); the outputs record the
``airli shooting ...`` command that reproduces them.
"""

from __future__ import annotations

import argparse
import shlex

__all__ = ["add_arguments", "run", "command_line"]

# option -> attribute of the parsed namespace, in the order the command line names them
_OPTIONS: dict[str, tuple[tuple[str, str], ...]] = {
    "generate": (("--n", "n"), ("--seed", "seed"), ("--workers", "workers"), ("--out", "out"),
                 ("--params", "params"), ("--meta-out", "meta_out")),
    "train": (("--data", "data"), ("--seed", "seed"), ("--out", "out"), ("--params", "params")),
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``generate`` / ``train`` subcommands, as ``python -m airli_ros.core.shooting`` has them."""
    from airli_ros.core.shooting import add_shooting_arguments

    add_shooting_arguments(p)


def command_line(args: argparse.Namespace) -> str:
    """The ``airli shooting ...`` command that reproduces ``args`` (every option spelled out).

    ``--no-progress`` is left out: it does not change the outputs.
    """
    words = ["airli", "shooting", str(args.cmd)]
    for flag, attr in _OPTIONS[str(args.cmd)]:
        value = getattr(args, attr, None)
        if value is not None:
            words += [flag, str(value)]
    return shlex.join(words)


def run(args: argparse.Namespace) -> int:
    """Run ``generate`` or ``train`` (the core's :func:`~airli_ros.core.shooting.run_shooting`)."""
    from airli_ros.core.shooting import run_shooting

    return run_shooting(args, command_line(args))
