"""Fault injection through the full node graph: one row per scenario (``airli chaos``).

Starts the sim profile (realtime MuJoCo bridge + our five nodes, each its own process)
and, one scenario at a time, kills / freezes nodes, corrupts the mocap and joint-state
streams, jumps the clock back, loads both cores and fuzzes every input topic, for a
number of seeded trials each (:mod:`airli_ros.jobs.chaos` explains the scenarios and
the measures; numbers in params/chaos.yaml). The table puts the target of each figure
in its header and ends with ``targets: K/N met``; exit status 0 whenever it ran.

    .venv/bin/python bench/faults.py [--quick] [--scenario NAME ...] [--trials N] [--seed S]
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(150 + os.getpid() % 80))

from airli_ros.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["chaos", *sys.argv[1:]]))
