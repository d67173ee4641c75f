"""The `airli` command: launcher, evaluation, bag tool and offline jobs.

There is no `ros2` CLI, launch or rosbag2 on PyPI, so this one command starts the
node set, runs games, records and replays bags and runs the offline fitting and
training jobs. Each subcommand lives in its own module and is imported only when
it runs, so `airli --help` is instant.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Callable, Sequence

__all__ = ["main", "build_parser"]

# subcommand -> (module, help). Each module provides add_arguments(parser) and run(args) -> int.
COMMANDS: dict[str, tuple[str, str]] = {
    "play": ("airli_ros.jobs.play", "play a match in the sim; print the result, write a bag and a picture"),
    "eval": ("airli_ros.jobs.eval", "evaluate a player on the hit / defend / prepare tasks"),
    "params": ("airli_ros.jobs.params_check", "validate every parameter file and print a summary"),
    "sim": ("airli_ros.jobs.sim", "run the MuJoCo bridge node (stands in for robot and mocap)"),
    "up": ("airli_ros.jobs.up", "start the node set (--sim with the bridge, or --real)"),
    "topics": ("airli_ros.jobs.topics", "list / echo / hz topics and call services of the live graph"),
    "puck": ("airli_ros.jobs.puck", "collect sim data and fit the puck model"),
    "record": ("airli_ros.jobs.record", "record topics into an mcap bag (live graph, or --sim lockstep run)"),
    "replay": ("airli_ros.jobs.replay", "replay a bag through a fresh graph in lockstep; --check compares"),
    "bag": ("airli_ros.jobs.bag", "info / echo / recover an mcap bag"),
    "chaos": ("airli_ros.jobs.chaos", "inject faults into the playing node graph; print a table per scenario"),
    "shooting": ("airli_ros.jobs.shooting", "generate the shooting dataset / train the energy model"),
}


def _optional_commands() -> dict[str, tuple[str, str]]:
    """Subcommands whose modules are present in this checkout."""
    out = {}
    for name, (module, text) in COMMANDS.items():
        spec = importlib.util.find_spec(module)
        if spec is not None:
            out[name] = (module, text)
    return out


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, Callable[[argparse.Namespace], int]]]:
    parser = argparse.ArgumentParser(
        prog="airli",
        description="Robot air hockey with a KUKA iiwa14 on ROS 2 Jazzy (AiRLIHockey method).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    runners: dict[str, Callable[[argparse.Namespace], int]] = {}
    for name, (module_name, text) in _optional_commands().items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=text, description=(module.__doc__ or text).strip())
        module.add_arguments(p)
        runners[name] = module.run
    return parser, runners


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `airli` console script."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    parser, runners = build_parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 2
    from airli_ros.core.errors import AirliError

    try:
        return int(runners[args.command](args) or 0)
    except AirliError as exc:
        print(f"airli {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"airli {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
