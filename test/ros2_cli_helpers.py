"""Helpers of the ros2 command-line tests: where the official tools come from, and `Ros2`, the
`ros2` command on a private ROS graph with the colcon-built package sourced (every process it
starts is stopped at the end, and no ros2 daemon is left behind)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from cli_helpers import run_all

from marl_ros.ros.procs import kill, spawn, stop, wait_for

REPO_ROOT = Path(__file__).resolve().parents[1]
# The official tools as wheels (ros2cli, launch, launch_ros ... built from their jazzy
# branches), beside the clone as CI has it; `make venv` runs its install.sh.
ROS2_TOOLS = REPO_ROOT.parent / "shared" / "ros2-tools"
ROS2 = Path(sys.executable).parent / "ros2"
SIGINT_NOTICE = 10.0  # seconds for ros2 launch to log a SIGINT (`Ros2.interrupt_launch`)


def ros2_tools_missing() -> str | None:
    """Why the ros2 command-line tests cannot run here, or None when they can."""
    if ROS2.is_file() or (ROS2_TOOLS / "install.sh").is_file():
        return None
    return ("test/test_ros2_cli.py did not run: the official ros2 command-line tools are "
            f"not in this venv ({ROS2} is missing) and ../shared/ros2-tools, which has them as "
            "wheels, is absent. With that folder beside the clone `make venv` installs them "
            "(a ROS 2 Jazzy install's ros2 is the same tools); `marl-ros topic` covers "
            "pip-only use.")


def readme_params_file() -> str:
    """The helicopter parameter file README's "With the ros2 command line" shows."""
    readme = (REPO_ROOT / "README.md").read_text()
    found = re.search(r"```yaml\n(# helicopter\.params\.yaml.*?)```", readme, re.S)
    assert found, "README has no helicopter.params.yaml block"
    return found.group(1)


def install_ros2_tools() -> Path:
    """The venv's `ros2`, installed from ../shared/ros2-tools first if it is not there yet."""
    if not ROS2.is_file():
        result = subprocess.run([str(ROS2_TOOLS / "install.sh"), sys.prefix],
                                capture_output=True, text=True, timeout=300)
        assert result.returncode == 0 and ROS2.is_file(), (
            f"../shared/ros2-tools/install.sh {sys.prefix} failed:\n{result.stdout}\n"
            f"{result.stderr}")
    return ROS2


def daemons_on(domain_id: str) -> list[int]:
    """Process ids of ros2 daemons serving `domain_id` (none should outlive a test)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            args = (entry / "cmdline").read_bytes().replace(b"\0", b" ")
        except OSError:
            continue
        if b"ros2cli.daemon.daemonize" in args and \
                f" --ros-domain-id {domain_id} ".encode() in args:
            found.append(int(entry.name))
    return found


class Ros2:
    """`ros2 ...` as a user runs it after `. install/setup.bash`, on the test's own graph."""

    def __init__(self, env: dict[str, str], logs: Path) -> None:
        self.env = env
        self.logs = logs
        self.started: list[tuple[subprocess.Popen[str], Path]] = []

    def cmd(self, *args: str) -> list[str]:
        return [str(ROS2), *args]

    def run(self, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
        """One command to its end (bounded)."""
        return run_all([self.cmd(*args)], self.env, timeout)[0]

    def run_all(self, *commands: Sequence[str], timeout: float = 60.0) -> \
            list[subprocess.CompletedProcess[str]]:
        """Several commands at once, each to its end (bounded)."""
        return run_all([self.cmd(*c) for c in commands], self.env, timeout)

    def answered(self, *commands: Sequence[str], timeout: float = 90.0) -> \
            list[subprocess.CompletedProcess[str]]:
        """Several queries at once, each run again until it answers (exit 0 with output):
        a fresh `ros2` process must first discover the graph, which on a loaded machine can
        take longer than its --spin-time. The results in order, the last try of each."""
        results: list[subprocess.CompletedProcess[str] | None] = [None] * len(commands)

        def attempt() -> bool:
            pending = [k for k, r in enumerate(results) if r is None or not _answer(r)]
            for k, result in zip(pending, self.run_all(*(commands[k] for k in pending)),
                                 strict=True):
                results[k] = result
            return all(_answer(r) for r in results if r is not None)

        try:
            wait_for(attempt, timeout, "answers from ros2", poll=0.0)
        except TimeoutError as err:
            silent = [r for r in results if r is not None and not _answer(r)]
            raise AssertionError(f"{err}: " + "; ".join(
                f"{' '.join(r.args[1:])}: {r.stdout}{r.stderr}" for r in silent)) from None
        return [r for r in results if r is not None]

    def until(self, args: Sequence[str], done: Callable[[subprocess.CompletedProcess[str]],
                                                        bool],
              timeout: float, what: str) -> subprocess.CompletedProcess[str]:
        """Run `ros2 ARGS` again until `done(result)` (discovery takes its time)."""
        last: list[subprocess.CompletedProcess[str]] = []

        def attempt() -> bool:
            last[:] = [self.run(*args)]
            return done(last[0])

        try:
            wait_for(attempt, timeout, what, poll=0.0)
        except TimeoutError as err:
            raise AssertionError(f"{err}; last output of ros2 {' '.join(args)}:\n"
                                 f"{last[0].stdout}\n{last[0].stderr}") from None
        return last[0]

    def start(self, *args: str, name: str) -> subprocess.Popen[str]:
        """`ros2 ARGS` in the background, logging to NAME.log; stopped at the end."""
        log = self.logs / f"{name}.log"
        with log.open("w") as handle:
            proc = spawn(self.cmd(*args), env=self.env, stdout=handle.fileno(),
                         stderr=subprocess.STDOUT)
        self.started.append((proc, log))
        return proc

    def log(self, proc: subprocess.Popen[str]) -> str:
        return next(log for p, log in self.started if p is proc).read_text()

    def wait_log(self, proc: subprocess.Popen[str], text: str, timeout: float,
                 count: int = 1) -> str:
        """Wait until `text` is `count` times in the log of `proc`; the log."""
        what = f"{text!r} in the log of ros2 {' '.join(proc.args[1:])}"
        try:
            wait_for(lambda: self.log(proc).count(text) >= count or proc.poll() is not None,
                     timeout, what, poll=0.1)
        except TimeoutError as err:
            raise AssertionError(f"{err}:\n{self.log(proc)}") from None
        log = self.log(proc)
        assert log.count(text) >= count, f"ros2 {' '.join(proc.args[1:])} ended first:\n{log}"
        return log

    def interrupt(self, *procs: subprocess.Popen[str], timeout: float = 20.0) -> list[int]:
        """Ctrl-C as in a terminal, to all of `procs` at once: SIGINT to each process group
        (SIGKILL after `timeout`); their exit codes."""
        for proc in procs:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
        codes = []
        for proc in procs:  # one SIGINT each: a second one would cut their finish short
            try:
                codes.append(proc.wait(timeout=timeout))
            except subprocess.TimeoutExpired:
                kill(proc)
                codes.append(proc.returncode)
        return codes

    def interrupt_launch(self, proc: subprocess.Popen[str], timeout: float = 30.0) -> int:
        """SIGINT to `ros2 launch` alone, which passes it on to each node once: without a
        terminal it does not expect them to have had it (a second one would cut their final
        checkpoint and recording short). The whole group is stopped if it hangs.

        ros2 launch now and then takes no notice of a SIGINT while its nodes print nothing
        (no "user interrupted" line, and the nodes run on: its event loop waits for their
        output, as in ros2/launch#473): one it has not logged within SIGINT_NOTICE seconds
        is sent again, as a user presses Ctrl-C again (launch ignores a second one it did
        take)."""
        os.kill(proc.pid, signal.SIGINT)
        try:
            wait_for(lambda: proc.poll() is not None or "user interrupted with ctrl-c" in
                     self.log(proc), SIGINT_NOTICE, "ros2 launch to take the SIGINT", poll=0.1)
        except TimeoutError:
            os.kill(proc.pid, signal.SIGINT)
        try:
            return proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            stop(proc)
            raise AssertionError(f"ros2 launch did not end on SIGINT:\n{self.log(proc)}") \
                from None

    def close(self) -> None:
        """Stop everything started; fail if a ros2 daemon was left on this graph."""
        for proc, _ in self.started:
            stop(proc, signal.SIGINT, 20.0)
        left = daemons_on(self.env["ROS_DOMAIN_ID"])
        for pid in left:
            os.kill(pid, signal.SIGTERM)
        assert not left, f"a ros2 daemon was left running on ROS_DOMAIN_ID " \
                         f"{self.env['ROS_DOMAIN_ID']} (pids {left})"


def _answer(result: subprocess.CompletedProcess[str]) -> bool:
    """Whether a `ros2` query answered (not: node or topic not discovered yet; the topics
    the tests ask about all have a publisher and a subscriber; `ros2 param set` says a
    refusal on stderr)."""
    refused = result.stderr.startswith("Setting parameter failed: ")
    return result.returncode == 0 and bool(result.stdout.strip() or refused) and not any(
        sign in result.stdout for sign in ("does not appear to be published yet",
                                           "Publisher count: 0", "Subscription count: 0"))
