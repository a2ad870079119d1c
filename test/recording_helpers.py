"""Helpers of the recording tests: child processes that log to files and are always stopped."""

from __future__ import annotations

import subprocess
from pathlib import Path

from marl_ros.ros.procs import python_cmd, spawn, stop

PATTERN = "marl_ros.recording.pattern"
RECORDER = "marl_ros.recording.recorder"
REPLAY = "marl_ros.recording.replay"


class Processes:
    """Children started by a test, each logging to a file; all stopped at the end."""

    def __init__(self, env: dict[str, str], logs: Path) -> None:
        self.env = dict(env, ROS_LOG_DIR=str(logs / "ros_log"))
        self.logs = logs
        self.started: list[tuple[subprocess.Popen[str], Path]] = []
        self.recorder: subprocess.Popen[str] | None = None

    def start(self, module: str, *args: str, name: str, shell_prefix: str = "") -> \
            subprocess.Popen[str]:
        log = self.logs / f"{name}.log"
        handle = open(log, "w")  # noqa: SIM115 - closed when the child is reaped below
        cmd = python_cmd(module, *args)
        if shell_prefix:
            cmd = ["bash", "-c", f"{shell_prefix}; exec {subprocess.list2cmdline(cmd)}"]
        proc = spawn(cmd, env=self.env, stdout=handle.fileno(), stderr=subprocess.STDOUT)
        handle.close()
        self.started.append((proc, log))
        return proc

    def log(self, proc: subprocess.Popen[str]) -> str:
        return next(log for p, log in self.started if p is proc).read_text()

    def finish(self, proc: subprocess.Popen[str], timeout: float = 30.0) -> int:
        """Wait (bounded) for a child that ends by itself."""
        try:
            return proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            stop(proc)
            raise AssertionError(f"{proc.args} did not finish in {timeout} s:\n"
                                 f"{self.log(proc)}") from None

    def stop_all(self) -> None:
        for proc, _ in self.started:
            stop(proc, timeout=10.0)
