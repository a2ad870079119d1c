"""`marl-ros learn-offline` at scale: wall time and peak RSS on a large recording.

    python bench/offline.py                         # 2.5M messages, gridworld, lspi and gtd
    python bench/offline.py --messages 250000 --algo lspi
    python bench/offline.py --log big.mcap --keep   # reuse (or keep) the log

The log is a lockstep GridWorld run synthesized in process (`marl_ros.recording.synthetic`:
random legal actions, the contract's encoders, the recorder's writer), so it holds what a
recorded `marl-ros launch` run holds on its observation and command topics, one observation
and one command per step, with one run id (`learn-offline` reads the log once more to find that
it holds one run only: the default without a recorder's note). Each learn-offline runs in a
child process (`marl-ros learn-offline LOG --algo A`), and its peak RSS is that child's
`ru_maxrss` (os.wait4), so the numbers are those of the command a user runs.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from marl_ros.recording.synthetic import SyntheticRun, write_run

RUN_ID = 123456789  # in every header, as a launched run's; not noted: learn-offline finds it


def make_log(path: Path, messages: int, seed: int = 0) -> int:
    """A synthesized GridWorld lockstep log of about `messages` messages at `path`."""
    return write_run(path, SyntheticRun("gridworld", steps=messages // 2, seed=seed, run=RUN_ID))


def measure(log: Path, algo: str, out: Path) -> tuple[float, float, float, int]:
    """(wall seconds, CPU seconds, peak RSS in MiB, exit status) of one learn-offline child
    (its own rusage, from wait4: CPU time says more than wall time on a loaded machine)."""
    started = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "marl_ros.cli", "learn-offline", str(log),
                             "--algo", algo, "--out", str(out), "--quiet"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    output = proc.stdout.read() if proc.stdout is not None else ""
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - started
    if proc.returncode != 0:
        print(output, file=sys.stderr)
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024, proc.returncode


def main() -> int:
    """Make (or take) the log, run learn-offline on it per algo, print the numbers."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=2_500_000)
    parser.add_argument("--algo", action="append", help="repeat (default: lspi and gtd)")
    parser.add_argument("--log", type=Path, help="the log to use (made if missing)")
    parser.add_argument("--keep", action="store_true", help="keep the log made")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        log = args.log or Path(tmp) / "offline.mcap"
        if not log.exists():
            started = time.perf_counter()
            count = make_log(log, args.messages)
            print(f"made {log}: {count} messages, {log.stat().st_size / 2**20:.1f} MiB in "
                  f"{time.perf_counter() - started:.1f} s")
        for algo in args.algo or ["lspi", "gtd"]:
            wall, cpu, peak, status = measure(log, algo, Path(tmp) / f"{algo}.npz")
            print(f"learn-offline --algo {algo}: {wall:.1f} s wall, {cpu:.1f} s CPU, peak RSS "
                  f"{peak:.0f} MiB, exit {status}")
        if args.keep and args.log is None:
            kept = Path(log.name)
            log.replace(kept)
            print(f"log kept as {kept}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
