"""Whose messages a reading of a recording uses (`learn-offline`, `plot`).

A recorder hears every run on its topics: another run on the same ROS graph, a replayed log,
a stray `ros2 topic pub`. So a reading keeps one run's messages: the run given (`--run-id N`,
or `--run-id all` for every run), else the run the recorder noted (its `marl_ros` metadata
record: `marl-ros launch` tells its recorder the run id), else the only run found in the file.
A file holding several runs and no note is refused, with the runs found and their counts
(msg_docs/README.md, Run identity). Pure Python and numpy: no ROS import.
"""

from __future__ import annotations

import argparse
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from marl_ros.recording.mcap_io import RecordingError

if TYPE_CHECKING:
    import numpy as np

# numpy is imported where it is used: the commands' parsers (`add_run_id_argument`) are built
# for `marl-ros --help` too, which should not load it.

ALL_RUNS = "all"  # every run's messages
NO_RUN = -1.0  # the run id, in an array of them, of a message without one
MAX_RUN_ID = 2**53  # run ids are integers in 1..2^53-1


@dataclass(frozen=True)
class RunFilter:
    """The messages of run `run` (None: those without a run id, a log of before run ids), or
    of every run (`every`); `chosen_by` says why."""

    run: int | None
    every: bool = False
    chosen_by: str = "given"

    def keeps(self, run_ids: np.ndarray) -> np.ndarray:
        """Which messages (their run ids as floats, NO_RUN for none) are this run's."""
        import numpy as np

        if self.every:
            return np.ones(len(run_ids), bool)
        return run_ids == (NO_RUN if self.run is None else self.run)

    def keeps_bound(self, run_ids: np.ndarray) -> np.ndarray:
        """`keeps`, and the messages without a run id: what something else binds to the run
        (a command to its sim by the session; a learner's statistics before it has a run)."""
        return self.keeps(run_ids) | (run_ids == NO_RUN)

    def keeps_one(self, run: float | None, bound: bool = False) -> bool:
        """Whether one message of run `run` (None or NaN: without one) is this run's (`keeps`,
        or `keeps_bound` if `bound`, for one message)."""
        if self.every:
            return True
        if run is None or run != run:  # no run id
            return bound or self.run is None
        return run == self.run

    def describe(self) -> str:
        """How a reading's summary names the run it kept."""
        if self.every:
            return "every run"
        if self.run is None:
            return "the messages without a run id (a log of before run ids)"
        return f"run {self.run} ({self.chosen_by})"


def choose(label: str, noted: Sequence[int], found: Callable[[], Counter], run: int | str | None,
           what: str) -> RunFilter:
    """The RunFilter of a reading of recording `label`: `run` (a run id or ALL_RUNS) if given,
    else the run of `noted` (the recorder's notes, one per part that has one), else the only
    run that `found()` counts (run id or None -> `what` messages); RecordingError when there
    are several and none is noted or given."""
    if run == ALL_RUNS:
        return RunFilter(None, every=True, chosen_by="--run-id all")
    if run is not None:
        if isinstance(run, bool) or not isinstance(run, int) or not 1 <= run < MAX_RUN_ID:
            raise RecordingError(f"--run-id must be a run id (an integer in 1..2^53-1) or "
                                 f"'{ALL_RUNS}', got {run!r}")
        return RunFilter(run, chosen_by="--run-id")
    if len(noted) == 1:
        return RunFilter(noted[0], chosen_by="noted by the recorder")
    counts = found()
    if len(counts) <= 1 and not noted:
        return RunFilter(next(iter(counts), None), chosen_by="the only run in it")
    notes = f"its parts' recorders noted runs {', '.join(map(str, noted))}" if noted else \
        "its recorder noted none"
    raise RecordingError(
        f"{label} holds {what} of {describe_found(counts, what)} and {notes}: choose the run "
        f"with --run-id N (or --run-id {ALL_RUNS} for every run)")


def describe_found(found: Counter, what: str) -> str:
    """`run 12 (300 observations), ...`, most messages first."""
    if not found:
        return "no run"
    return ", ".join(f"{'no run id' if r is None else f'run {r}'} ({n} {what})"
                     for r, n in found.most_common())


def tally(found: Counter, run_ids: np.ndarray) -> None:
    """Count messages per run id (NO_RUN or NaN: None) into `found`."""
    import numpy as np

    ids = np.where(np.isnan(run_ids), NO_RUN, run_ids)
    for run, n in zip(*np.unique(ids, return_counts=True), strict=True):
        found[None if run == NO_RUN else int(run)] += int(n)


def parse_run_id(text: str) -> int | str:
    """The value of --run-id: a run id or 'all' (argparse's error otherwise)."""
    if text == ALL_RUNS:
        return text
    try:
        run = int(text)
    except ValueError:
        run = 0
    if not 1 <= run < MAX_RUN_ID:
        raise argparse.ArgumentTypeError(
            f"a run id is an integer in 1..2^53-1 (or '{ALL_RUNS}' for every run), got {text!r}")
    return run


def add_run_id_argument(parser: argparse.ArgumentParser, what: str) -> None:
    """The --run-id option of a command that reads `what` from a recording."""
    parser.add_argument(
        "--run-id", type=parse_run_id, metavar="N|all",
        help=f"use the {what} of run N only (default: the run the recorder noted, else the "
        f"only run in the recording; a recording holding several needs it), or of every run "
        f"('{ALL_RUNS}')")
