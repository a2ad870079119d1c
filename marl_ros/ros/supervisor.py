"""The child processes of `marl-ros launch`: started with their logs, watched, restarted when
they die (`--respawn`), and stopped in order at the end of the run or on a signal.

Signals: SIGINT, SIGTERM (what `timeout` and service managers send) and SIGHUP (the terminal
went away) all mean "stop the run". `StopSignals` only notes the first one: the watch loop sees
it within a tenth of a second and stops the children as at the end of a run (the learner first,
so that it writes its final checkpoint; the recorder last, so that it closes its file), then the
summary is written. Nothing is interrupted halfway, so no child is ever left without its
handle. A second signal while the children are being stopped cuts the wait short: those still
running are killed at once.
"""

from __future__ import annotations

import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import IO, Any

from marl_ros.ros import procs

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Hurry(Exception):
    """A second stop signal while the children are being stopped."""


class StopSignals:
    """Installs handlers for SIGINT, SIGTERM and SIGHUP (a context manager) that note the first
    signal (`received`) and raise `Hurry` once for a later one when `stopping` is set."""

    def __init__(self) -> None:
        self.received: int | None = None
        self.stopping = False
        self._hurried = False
        self._previous: dict[int, Any] = {}

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        if self.received is None:
            self.received = signum
        elif self.stopping and not self._hurried:
            self._hurried = True
            raise Hurry

    @property
    def name(self) -> str:
        """The first signal's name, e.g. 'SIGTERM'."""
        return signal.Signals(self.received).name if self.received is not None else ""

    def __enter__(self) -> StopSignals:
        self._previous = {sig: signal.signal(sig, self._on_signal) for sig in STOP_SIGNALS}
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


@dataclass
class Restart:
    """One restart of a child that died: which, when (seconds into the run), how it ended,
    and what was done."""

    node: str
    at_s: float
    exit_code: int
    detail: str


@dataclass
class Child:
    """One child process (its latest start) and every pid it had."""

    name: str
    proc: subprocess.Popen[str]
    pids: list[int] = field(default_factory=list)
    restarts: int = 0


class Supervisor:
    """Starts children (each in its own process group, its output appended to
    logs/NAME.log), tells which died, restarts them up to `respawn` times each, stops them."""

    def __init__(self, logs: Path, respawn: int, started: float) -> None:
        self.logs = logs
        self.respawn = respawn
        self.started = started
        self.children: dict[str, Child] = {}
        self.restarts: list[Restart] = []
        self._log_files: dict[str, IO[str]] = {}

    def start(self, name: str, cmd: list[str]) -> Child:
        """Start `cmd` as child `name` (a restart: the same log, continued)."""
        old = self._log_files.pop(name, None)
        if old is not None:
            old.close()
        handle = (self.logs / f"{name}.log").open("a")
        self._log_files[name] = handle
        proc = procs.spawn(cmd, stdout=handle, stderr=subprocess.STDOUT)
        child = self.children.get(name)
        if child is None:
            child = self.children[name] = Child(name, proc)
        child.proc = proc
        child.pids.append(proc.pid)
        return child

    def exited(self, name: str) -> int | None:
        """The exit status of child `name` if it is not running (None while it runs)."""
        child = self.children.get(name)
        return None if child is None else child.proc.poll()

    def restart(self, name: str, cmd: list[str], detail: str) -> bool:
        """Start `name` again with `cmd` unless it was restarted `respawn` times already; the
        restart is noted with `detail`. False when it is not restarted."""
        child = self.children[name]
        if child.restarts >= self.respawn:
            return False
        child.restarts += 1
        code = child.proc.returncode
        at = time.monotonic() - self.started
        self.restarts.append(Restart(name, round(at, 3), code, detail))
        with (self.logs / f"{name}.log").open("a") as log:
            log.write(f"--- marl-ros launch, {at:.1f} s: exited with status {code}; "
                      f"restarted ({child.restarts} of at most {self.respawn}): {detail}\n")
        self.start(name, cmd)
        return True

    def stop(self, order: list[str], timeout: float, signals: StopSignals) -> dict[str, int]:
        """SIGINT to each child in `order` in turn (waiting up to `timeout` for each, then
        SIGKILL); a second stop signal kills those left at once. Their exit statuses."""
        codes: dict[str, int] = {}
        signals.stopping = True
        try:
            for name in order:
                codes[name] = procs.stop(self.children[name].proc, signal.SIGINT, timeout)
        except Hurry:
            for name in order:
                procs.kill(self.children[name].proc)
                codes[name] = self.children[name].proc.returncode
        return codes

    def close(self) -> None:
        """Close the log files (the children are stopped)."""
        for handle in self._log_files.values():
            handle.close()
        self._log_files.clear()
