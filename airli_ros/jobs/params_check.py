"""Validate every parameter file in params/ (or a given directory) and print a summary.

Exit status 0 when all files load, 2 with a message naming the file and key otherwise.
"""

from __future__ import annotations

import argparse
import importlib

from airli_ros.core.errors import AirliError, ConfigError

__all__ = ["add_arguments", "run", "LOADERS"]

# file stem -> "module:function" loading it into its dataclass
LOADERS: dict[str, tuple[str, ...]] = {
    "table": ("airli_ros.core.geometry:load_table",),
    "robot": ("airli_ros.core.geometry:load_robot",),
    "modes": ("airli_ros.core.modes:load_mode_config",),
    "agent": ("airli_ros.core.agent:load_agent_config",),
    "estimator": ("airli_ros.core.puck_ekf:load_estimator_config",),
    "puck_physics": ("airli_ros.core.puck_dynamics:load_physics_params",
                     "airli_ros.core.puck_dynamics:load_contact_settings"),
    "contact": ("airli_ros.core.contact:load_contact_params",),
    "shooting": ("airli_ros.core.shooting:load_shooting_params",),
    "control": ("airli_ros.jobs.params_check:load_control",),
    "topics_sim": ("airli_ros.jobs.params_check:load_topics_sim",),
    "topics_real": ("airli_ros.jobs.params_check:load_topics_real",),
    "referee": ("sim_bridge.referee:load_referee_config", "sim_bridge.tasks:load_task_config",
                "sim_bridge.opponent_pattern:load_figure_eight_config"),
    "bridge": ("sim_bridge.sim:load_sim_config",),
    "bridge_node": ("sim_bridge.bridge_node:load_bridge_params",),
    "opponent": ("sim_bridge.baseline_opponent:load_opponent_config",),
    "opponent_goalie": ("sim_bridge.opponent:load_goalie_config",),
    "bags": ("airli_ros.bags.record:load_record_config", "airli_ros.bags.compare:load_tolerances",
             "airli_ros.bags.replay:load_replay_config"),
    "graph": ("airli_ros.jobs.up:load_graph",),
    "puck_collect": ("airli_ros.jobs.puck:load_collect_config",),
    "modes_node": ("airli_ros.nodes.mode_selector:load_mode_node_params",),
    "puck_estimator_node": ("airli_ros.nodes.puck_estimator:load_puck_estimator_params",),
    "contact_planner_node": ("airli_ros.nodes.contact_planner:load_contact_node_params",),
    "mallet_mpc_node": ("airli_ros.nodes.mallet_mpc:load_mallet_mpc_node_params",),
    "joint_qp_node": ("airli_ros.nodes.joint_qp:load_joint_qp_node_params",),
    "chaos": ("airli_ros.jobs.chaos:load_chaos_config",),
}


def load_control() -> object:
    from airli_ros.core.joint_qp import JointQpConfig
    from airli_ros.core.params import load_section
    from airli_ros.core.vpsto import MpcConfig

    return load_section(MpcConfig, "control", "mpc"), load_section(JointQpConfig, "control", "joint_qp")


def load_topics_sim() -> object:
    from airli_ros.core.topics import load_topics

    return [load_topics("topics_sim", r) for r in ("iiwa_1", "iiwa_2")]


def load_topics_real() -> object:
    from airli_ros.core.params import load_yaml
    from airli_ros.core.topics import load_topics

    return [load_topics("topics_real", r) for r in load_yaml("topics_real")]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--only", nargs="*", default=None, help="check only these files (stems)")


def run(args: argparse.Namespace) -> int:
    failed = 0
    for stem, targets in LOADERS.items():
        if args.only and stem not in args.only:
            continue
        try:
            for target in targets:
                module, func = target.split(":")
                getattr(importlib.import_module(module), func)()
            print(f"ok    params/{stem}.yaml")
        except AirliError as exc:
            failed += 1
            print(f"FAIL  params/{stem}.yaml: {exc}")
    if failed:
        raise ConfigError(f"{failed} parameter file(s) invalid")
    return 0
