"""Helpers of the command-line tests: several commands side by side, each bounded and reaped."""

from __future__ import annotations

import subprocess
from collections.abc import Sequence

from marl_ros.ros.procs import spawn, stop


def run_all(commands: Sequence[Sequence[str]], env: dict[str, str], timeout: float = 60.0) -> \
        list[subprocess.CompletedProcess[str]]:
    """Run `commands` at once (each pays its interpreter's start-up in parallel) and return
    their results in order; any still running after `timeout` seconds is stopped."""
    started = [spawn(list(cmd), env=env, stderr=subprocess.PIPE) for cmd in commands]
    results = []
    try:
        for cmd, proc in zip(commands, started, strict=True):
            out, err = proc.communicate(timeout=timeout)
            results.append(subprocess.CompletedProcess(list(cmd), proc.returncode, out, err))
    finally:
        for proc in started:
            stop(proc)
    return results
