"""Seed groups: the runs of one method and configuration for several seeds, as one seed batch
(`marl_ros.experiments.seed_batch`, gtd) or one seed after another (the same numbers either way),
and what a group costs, so that the scheduler can start the longest first."""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from marl_ros.experiments.runs import SeedRun

# The runners are imported where they run: the command line takes BATCH_SEEDS from here and
# should not load numpy and the learners for it (`marl-ros --help`).

BATCH_SEEDS = 10  # seeds of one method run together as a seed batch (gtd)
# Fewer seeds than this run one after another: a batch of 2 is slower than 2 single runs
# (bench/seed_batch.py: 0.6x), 3-4 break even, 10 gain 1.5x.
MIN_BATCH_SEEDS = 3
# Rough seconds per training step (one core, one seed), to start the longest tasks first, and
# how much faster a seed-step is in a seed batch.
STEP_COST = {"gridworld": 6e-4, "pst": 1.2e-4, "helicopter": 1.0e-4}
BATCH_SPEEDUP = 2.0
FAST_SPEEDUP = 15.0  # a fast-path seed-step against a Python one (bench/fast.py: 6-20x)
Progress = Callable[[int], None]  # called with how many more training steps are done
OnStep = Callable[[int, int, Any], None]  # (seed index, step, StepResult) of every step


def runs_as_batch(cfg: Mapping[str, Any], n_seeds: int, method: str | None = None) -> bool:
    """Whether a group of `n_seeds` seeds of this configuration and method runs as one seed
    batch."""
    from marl_ros.experiments.seed_batch import batchable

    return batchable(cfg, method) and n_seeds >= MIN_BATCH_SEEDS


def group_cost(cfg: Mapping[str, Any], method: str, n_seeds: int) -> float:
    """Rough seconds a group of `n_seeds` runs takes on one core (for longest-first order)."""
    from marl_ros.experiments.fast_runs import fast_path_problem

    base = STEP_COST.get(cfg["domain"], 1e-4) * int(cfg["steps"])
    if fast_path_problem(cfg, method=method) is None:
        batched = FAST_SPEEDUP
    else:
        batched = BATCH_SPEEDUP if runs_as_batch(cfg, n_seeds, method) else 1.0
    return base * (1.6 if method == "mar" else 1.0) * n_seeds / batched


def run_seed_group(
    cfg: Mapping[str, Any],
    method: str,
    seeds: Sequence[int],
    progress: Progress | None = None,
    on_step: OnStep | None = None,
    on_step_every: int = 0,
) -> list[SeedRun]:
    """`run_seed` for each seed: on the compiled fast path when it qualifies
    (`marl_ros.experiments.fast_runs`), else as one seed batch for gtd and at least
    `MIN_BATCH_SEEDS` seeds (`marl_ros.experiments.seed_batch.run_seeds`), else one after
    another; the same numbers every way. `on_step(seed_index, step, StepResult)` sees every
    training step of every seed, or (fast path) only the multiples of `on_step_every` when that
    is > 0 (say so when only those are wanted)."""
    from marl_ros.experiments.fast_runs import fast_path_problem, run_seed_fast
    from marl_ros.experiments.runs import run_seed
    from marl_ros.experiments.seed_batch import run_seeds

    if fast_path_problem(cfg, on_step, on_step_every, method) is None:
        return [run_seed_fast(cfg, method, seed, progress=progress, record_every=on_step_every,
                              on_step=None if on_step is None else functools.partial(on_step, k))
                for k, seed in enumerate(seeds)]
    if runs_as_batch(cfg, len(seeds), method):
        return run_seeds(cfg, method, seeds, progress=progress, on_step=on_step)
    return [run_seed(cfg, method, seed, progress=progress,
                     on_step=None if on_step is None else functools.partial(on_step, k))
            for k, seed in enumerate(seeds)]
