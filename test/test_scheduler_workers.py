"""The scheduler's pool workers (and its progress queue's server) end with the command that
started them: a `marl-ros experiment` (or `reproduce`) stopped with SIGTERM or kill -9 leaves no
worker running its task on."""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

import pytest

from marl_ros.ros import procs


def _workers(parent: int) -> list[int]:
    """The processes multiprocessing spawned (spawn_main) whose parent is `parent`."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as handle:
                ppid = int(handle.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{entry}/cmdline", "rb") as handle:
                cmdline = handle.read()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == parent and b"spawn_main" in cmdline:
            found.append(int(entry))
    return found


def _running(pid: int) -> bool:
    """Whether `pid` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as handle:
            return handle.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "kill-9"])
def test_pool_workers_end_with_the_command(how: signal.Signals, tmp_path: Path) -> None:
    command = procs.spawn([sys.executable, "-m", "marl_ros.cli", "experiment", "--domain",
                           "gridworld", "--algo", "gtd", "--method", "mar", "--method",
                           "independent", "--seeds", "1", "--steps", "100000000",
                           "--eval-every", "50000000", "--jobs", "2", "--out",
                           str(tmp_path / "run"), "--quiet"])
    workers: list[int] = []
    try:
        # two pool workers and the progress queue's server
        workers = procs.wait_for(lambda: (w := _workers(command.pid)) and len(w) == 3 and w,
                                 120, "the pool's processes to start", poll=0.1)
        os.kill(command.pid, how)
        command.wait(30)
        procs.wait_for(lambda: not any(map(_running, workers)), 30,
                       "the workers to end with their command", poll=0.1)
    finally:
        procs.stop(command)
        for pid in workers:
            if _running(pid):
                os.kill(pid, signal.SIGKILL)
