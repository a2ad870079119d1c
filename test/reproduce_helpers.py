"""Helpers of the `marl-ros reproduce` tests: the installed command, bounded, and its CSVs."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

MARL_ROS = str(Path(sys.executable).parent / "marl-ros")  # the installed command users run


def reproduce(*args: str) -> subprocess.CompletedProcess[str]:
    """`marl-ros reproduce --quiet ARGS`, at most 300 s."""
    return subprocess.run([MARL_ROS, "reproduce", "--quiet", *args],
                          capture_output=True, text=True, timeout=300)


def rows_of(path: Path) -> list[dict[str, str]]:
    """The rows of a CSV file, values as text."""
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))
