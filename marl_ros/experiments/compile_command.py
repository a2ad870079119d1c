"""`marl-ros compile`: fill numba's on-disk cache with the compiled kernels ahead of time.

    marl-ros compile            # the learner node's per-step kernels (core.fast.steps)
    marl-ros compile --runs     # and the whole-run kernels of in-process runs (one type
                                # for every domain, basis and method: one compile)

Without it everything still works: the learner node runs the Python path while it loads or
compiles its kernels in the background, and an in-process run compiles on its first use (about a
minute with an empty cache, for every domain at once; about a second once cached). `make run`
runs `marl-ros compile`, `make test` `marl-ros compile --runs`. With `--runs` the whole-run
training loop (the largest kernel) compiles in a second process while this one compiles the
per-step kernels and the rest of the whole-run ones (numba's compiler is single-threaded: on a
2-core VM 73 s, against 80 s with all the whole-run kernels in the second process and 123 s
against 188 s for that split over one after the other).
The cache (its folder is the first line printed) is one folder per version of the
sources, in `NUMBA_CACHE_DIR` if set, else in the user's cache directory (numba's), else in
the package's `__pycache__`: every copy of the same sources (a `colcon build` install of them
too) finds what this command compiled (`marl_ros.core.fast.cache`).
"""

from __future__ import annotations

import argparse
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from marl_ros.errors import UserError
from marl_ros.names import DOMAIN_NAMES


def compile_kernels(runs: bool = False, report: Any = print) -> None:
    """Compile or load every kernel asked for, reporting the seconds each part took."""
    from marl_ros.core.fast import unavailable_reason

    problem = unavailable_reason()
    if problem is not None:
        raise UserError(f"the compiled fast path cannot run here: {problem}")
    from marl_ros.core.fast.cache import cache_path
    from marl_ros.core.fast.steps import warm_up

    report(f"cache: {cache_path()}")
    if not runs:
        report(f"per-step kernels (learner node): {warm_up():.1f} s")
        return
    from marl_ros.experiments.fast_runs import compile_part

    started = time.perf_counter()
    # numba's compiler is single-threaded: the whole-run training loop (the largest kernel)
    # in a second process, the per-step kernels and the rest of the whole-run ones here;
    # then every domain and figure runs once, from the cache
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        training = pool.submit(compile_part, "training")
        report(f"per-step kernels (learner node): {warm_up():.1f} s")
        report(f"whole-run episode starts and evaluation: {compile_part('the rest'):.1f} s")
        report(f"whole-run training kernels (the other process): {training.result():.1f} s")
        for line in pool.submit(compile_whole_runs).result():
            report(line)
    report(f"all, side by side in two processes: {time.perf_counter() - started:.1f} s")


def compile_whole_runs() -> list[str]:
    """Compile or load the whole-run kernels of in-process runs; the lines to report."""
    from marl_ros.experiments.config import resolve_config
    from marl_ros.experiments.fast_runs import fast_path_problem, run_seed_fast
    from marl_ros.experiments.reproduce.plan import figure_config, load_paper

    # every domain, basis and method is one kernel type (`sims.AnySim`, `basis.AnyBasis`):
    # the first run compiles, the others load; each domain and figure runs to show it does
    tiny = {"steps": 2, "eval_every": 2, "eval_episodes": 1, "eval_max_steps": 2}
    paper = load_paper()
    configs = [(domain, resolve_config(domain, "gtd", run=tiny)) for domain in DOMAIN_NAMES]
    configs += [(f"{fig}'s features", figure_config(paper, fig, method="mar", run=tiny))
                for fig in ("fig1b", "fig1c")]
    lines = []
    started = time.perf_counter()
    for name, cfg in configs:
        problem = fast_path_problem(cfg)
        if problem is not None:
            lines.append(f"{name}: runs on the Python path ({problem})")
            continue
        run_seed_fast(cfg, "mar", 0)
    lines.append(f"whole-run kernels (every domain and figure): "
                 f"{time.perf_counter() - started:.1f} s")
    return lines


def add_parser(subparsers: Any) -> None:
    """Register `marl-ros compile`."""
    parser = subparsers.add_parser(
        "compile", help="compile the fast path's kernels into numba's cache, ahead of time",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", action="store_true",
                        help="also the whole-run kernels of in-process runs")
    parser.set_defaults(func=lambda args: compile_kernels(args.runs) or 0)
