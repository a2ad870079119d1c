"""Child processes and isolated ROS 2 graphs, shared by `marl-ros launch`, the benchmarks and the
tests.

Children are started with this interpreter (the Jazzy wheels re-execute the interpreter once at
start to set the library path, so the venv's own interpreter must be used), each in its own
process group so that a stop reaches everything it spawned.
"""

from __future__ import annotations

import fcntl
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

#: the exit status `marl-ros launch` asks of its recorder (`lost_exit_status`) when the file is
#: complete but messages were lost on the way: the launch then reports the recording incomplete
EXIT_LOST = 3

# Fast DDS computes its ports from the domain id; 0..232 is the portable range. 0 is left to users.
_DOMAIN_RANGE = range(101, 233)
_LOCK_DIR = Path(tempfile.gettempdir()) / "marl_ros_domains"


class DomainLease:
    """Holds an exclusive lock on one ROS_DOMAIN_ID so that concurrent test runs on one machine
    never share a graph. Use as a context manager; `.env` is the environment to give children."""

    def __init__(self, preferred: int | None = None) -> None:
        _LOCK_DIR.mkdir(parents=True, exist_ok=True)
        candidates = list(_DOMAIN_RANGE)
        start = (preferred if preferred is not None else os.getpid()) % len(candidates)
        for k in range(len(candidates)):
            domain_id = candidates[(start + k) % len(candidates)]
            handle = open(_LOCK_DIR / f"{domain_id}.lock", "w")  # noqa: SIM115 - held while leased
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                handle.close()
                continue
            self.domain_id = domain_id
            self._handle = handle
            break
        else:
            raise RuntimeError("no free ROS_DOMAIN_ID in 101..232")
        self.env = isolated_ros_env(self.domain_id)

    def release(self) -> None:
        """Give the domain id back (safe to call twice)."""
        if self._handle is not None:
            fcntl.flock(self._handle, fcntl.LOCK_UN)
            self._handle.close()
            self._handle = None

    def __enter__(self) -> DomainLease:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def isolated_ros_env(domain_id: int, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment for a ROS graph on `domain_id`, discovered on localhost only."""
    env = dict(os.environ if base is None else base)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in Jazzy; the range above replaces it
    env["PYTHONUNBUFFERED"] = "1"
    return env


def python_cmd(module: str, *args: str) -> list[str]:
    """Command line that runs `python -m module args...` with this interpreter."""
    return [sys.executable, "-m", module, *args]


def spawn(
    cmd: Sequence[str],
    env: Mapping[str, str] | None = None,
    stdout: int | None = subprocess.PIPE,
    stderr: int | None = subprocess.STDOUT,
    cwd: str | os.PathLike[str] | None = None,
) -> subprocess.Popen[str]:
    """Start `cmd` in a new process group (so `stop` reaches its children too)."""
    return subprocess.Popen(
        list(cmd),
        env=dict(env) if env is not None else None,
        stdout=stdout,
        stderr=stderr,
        stdin=subprocess.DEVNULL,
        text=True,
        cwd=cwd,
        start_new_session=True,
    )


def stop(proc: subprocess.Popen[str], sig: int = signal.SIGINT, timeout: float = 10.0) -> int:
    """Signal the process group, wait up to `timeout`, then SIGKILL; return the exit code."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            pass
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            kill(proc)
    return proc.returncode


def kill(proc: subprocess.Popen[str]) -> None:
    """SIGKILL the whole process group and reap it."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def wait_for(
    condition: Callable[[], object], timeout: float, what: str, poll: float = 0.02
) -> object:
    """Poll `condition` until it returns something truthy or `timeout` seconds pass.

    Returns the truthy value; raises TimeoutError naming `what` otherwise. This is how tests and
    launch synchronise: on a condition with a deadline, never on a bare sleep.
    """
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:.1f} s waiting for {what}")
        time.sleep(poll)
