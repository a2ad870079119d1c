"""The one scheduler of `marl-ros experiment` and `marl-ros reproduce`: independent tasks, longest
first, in this process, in a pool of local processes, or as Ray tasks on a cluster. The results do
not depend on where a task ran: each task seeds everything it uses itself."""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import queue as queue_mod
import signal
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from multiprocessing.managers import SyncManager
from typing import Any, TypeVar

from threadpoolctl import threadpool_limits

from marl_ros.errors import UserError

T = TypeVar("T")
R = TypeVar("R")
Progress = Callable[[int], None]
# How often the pool's progress messages are passed on while tasks run (seconds).
PROGRESS_POLL_S = 0.25


def schedule(
    run: Callable[[T, Progress | None], R],
    tasks: Sequence[T],
    jobs: int = 1,
    ray_address: str | None = None,
    cost: Callable[[T], float] | None = None,
    on_done: Callable[[T, R], None] | None = None,
    on_progress: Progress | None = None,
) -> list[R]:
    """`run(task, progress)` for every task, the costliest first: on a Ray cluster when
    `ray_address` is given ('local': a fresh single-machine instance), else in this process
    (`jobs` 1, or one task) or in `jobs` spawned processes. `run` must be a module-level function
    (or a partial of one), so that other processes can import it. Returns the results in the
    order of `tasks`; `on_done(task, result)` sees each as it finishes; the counts a task passes
    to `progress` reach `on_progress` (not from Ray workers, where `progress` is None)."""
    order = sorted(range(len(tasks)), key=lambda k: -cost(tasks[k])) if cost else \
        list(range(len(tasks)))
    results: dict[int, R] = {}

    def done(k: int, result: R) -> None:
        results[k] = result
        if on_done is not None:
            on_done(tasks[k], result)

    if ray_address is not None:
        _run_on_ray(run, tasks, order, ray_address, done)
    elif jobs <= 1 or len(tasks) <= 1:
        with threadpool_limits(1, user_api="blas"):
            for k in order:
                done(k, run(tasks[k], on_progress))
    else:
        _run_in_pool(run, tasks, order, jobs, done, on_progress)
    return [results[k] for k in range(len(tasks))]


def _run_one(run: Callable[[T, Progress | None], R], task: T, progress_queue: Any = None) -> R:
    # Small matrices: BLAS threads only fight over the cores the other tasks use.
    with threadpool_limits(1, user_api="blas"):
        return run(task, None if progress_queue is None else progress_queue.put)


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _end_with_parent(parent: int) -> None:
    """The initializer of the pool's workers and of its progress queue's server: each ends
    when the scheduling process ends, however that ends (SIGTERM, kill -9), instead of running
    its task on, unseen, for up to hours."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM))
    if os.getppid() != parent:  # the parent ended before the line above
        os._exit(1)


def _run_in_pool(run: Callable[[T, Progress | None], R], tasks: Sequence[T],
                 order: Sequence[int], jobs: int, done: Callable[[int, R], None],
                 on_progress: Progress | None) -> None:
    ctx = multiprocessing.get_context("spawn")
    manager = None
    if on_progress is not None:  # the progress queue's server process ends with us too
        manager = SyncManager(ctx=ctx)
        manager.start(_end_with_parent, (os.getpid(),))
    try:
        progress_queue = manager.Queue() if manager is not None else None
        with ProcessPoolExecutor(max_workers=min(jobs, len(tasks)), mp_context=ctx,
                                 initializer=_end_with_parent,
                                 initargs=(os.getpid(),)) as pool:
            futures: dict[Future[R], int] = {
                pool.submit(_run_one, run, tasks[k], progress_queue): k for k in order}
            pending = set(futures)
            try:
                while pending:
                    finished, pending = wait(pending, return_when=FIRST_COMPLETED,
                                             timeout=PROGRESS_POLL_S if manager else None)
                    _drain(progress_queue, on_progress)
                    for fut in finished:
                        done(futures[fut], fut.result())
            except BaseException:
                for fut in pending:
                    fut.cancel()
                raise
            _drain(progress_queue, on_progress)
    finally:
        if manager is not None:
            manager.shutdown()


def _drain(progress_queue: Any, on_progress: Progress | None) -> None:
    if progress_queue is None or on_progress is None:
        return
    while True:
        try:
            on_progress(progress_queue.get_nowait())
        except queue_mod.Empty:
            return


def _run_on_ray(run: Callable[[T, Progress | None], R], tasks: Sequence[T],
                order: Sequence[int], address: str, done: Callable[[int, R], None]) -> None:
    try:
        import ray
    except ImportError:
        raise UserError("--ray-address needs Ray: pip install 'marl_ros[ray]'") from None
    started_here = not ray.is_initialized()
    if started_here:
        # "local": a fresh single-machine instance; anything else: an existing cluster.
        ray.init(address=None if address == "local" else address,
                 include_dashboard=False, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=1)(_run_one)
        refs = {remote.remote(run, tasks[k]): k for k in order}
        pending = list(refs)
        while pending:
            finished, pending = ray.wait(pending, num_returns=1)
            for ref in finished:
                done(refs[ref], ray.get(ref))
    finally:
        if started_here:
            ray.shutdown()
