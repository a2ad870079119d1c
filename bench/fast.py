"""The compiled fast path against the Python path, side by side in one run:

- steps per second of one seed in process (domain step + features + act + update + Omega),
  per domain and method, fast and Python, and whether the two runs gave the same Theta; then
  PST with the pairwise features (pst_pairs [locations, uav], F = 430, and all, F = 1465) and
  the boyan step size;
- seed-steps per second of PST gtd/mar on 2 cores (2 processes, fast path);
- RSS at 100,000 and after 1,000,000 fast PST steps (no growth expected);
- start-up: the first run's compile time (an empty numba cache) and a cached start.

    .venv/bin/python bench/fast.py [--steps 200000] [--python-steps 20000] [--quick]

Evaluation is reduced to one 1-step episode per point (training speed is measured); wall
clock and CPU time are both shown, since other processes may share the cores.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import subprocess
import sys
import tempfile
import time

DOMAINS = ("pst", "helicopter", "gridworld")
METHODS = ("mar", "independent", "plain")
# (row label, domain, features, hyper-parameters) of the rows beyond the shipped defaults
VARIANTS = (
    ("pairs+boyan", "pst", {"name": "pst_pairs", "pairs": ["locations", "uav"]},
     {"step_size": "boyan"}),
    ("pairs all+b", "pst", {"name": "pst_pairs"}, {"step_size": "boyan"}),
)


def bench_config(domain: str, steps: int, features: dict | None = None,
                 hyper: dict | None = None) -> dict:
    """A gtd run of `domain` (its shipped defaults, or these features and hyper-parameters)
    with negligible evaluation."""
    from marl_ros.experiments.config import resolve_config

    cfg = resolve_config(domain, "gtd", None if features is None else {"features": features},
                         hyper or {},
                         {"steps": steps, "eval_every": steps, "eval_episodes": 1, "seeds": 1})
    cfg["eval_max_steps"] = 1
    return cfg


def timed(fn, *args):  # noqa: ANN001, ANN201
    """(result, wall seconds, CPU seconds)."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn(*args)
    return out, time.perf_counter() - wall, time.process_time() - cpu


def table_header(steps: int, python_steps: int) -> None:
    """The heading of the fast-against-Python table (here and in bench/learners.py)."""
    print(f"one seed in process, gtd: steps/s (wall | per CPU s); fast {steps} steps, "
          f"Python {python_steps}")
    print(f"{'domain':11s} {'method':12s} {'fast':>19s} {'Python':>17s} {'speed-up':>9s} "
          "same Theta")


def single_seed(steps: int, python_steps: int) -> None:
    """Fast vs Python steps/s per domain and method."""
    from marl_ros.experiments.fast_runs import run_seed_fast
    from marl_ros.experiments.runs import run_seed

    table_header(steps, python_steps)
    rows = [(domain, domain, None, None) for domain in DOMAINS] + list(VARIANTS)
    for label, domain, features, hyper in rows:
        for method in METHODS[:2] if features else METHODS:
            def cfg(n: int, domain: str = domain, features: dict | None = features,
                    hyper: dict | None = hyper) -> dict:
                return bench_config(domain, n, features, hyper)

            run_seed_fast(cfg(10), method, 0)  # compile / load the cache
            fast, f_wall, f_cpu = timed(run_seed_fast, cfg(steps), method, 1)
            ref, p_wall, p_cpu = timed(run_seed, cfg(python_steps), method, 1)
            check = run_seed_fast(cfg(python_steps), method, 1)
            same = check.theta.tobytes() == ref.theta.tobytes()
            print(f"{label:11s} {method:12s} {steps / f_wall:9.0f} | {steps / f_cpu:7.0f} "
                  f"{python_steps / p_wall:7.0f} | {python_steps / p_cpu:7.0f} "
                  f"{(steps / f_wall) / (python_steps / p_wall):8.1f}x {same}", flush=True)


def _worker(args: tuple[int, int, int]) -> float:
    from threadpoolctl import threadpool_limits

    from marl_ros.experiments.fast_runs import run_seed_fast

    seeds, steps, first = args
    # as the scheduler's workers do: one BLAS thread per process (a spawned child does not
    # inherit the parent's limit, and two processes' BLAS threads would contend for 2 cores)
    with threadpool_limits(1, user_api="blas"):
        run_seed_fast(bench_config("pst", 10), "mar", 0)  # the cache, before the clock
        started = time.perf_counter()
        for seed in range(first, first + seeds):
            run_seed_fast(bench_config("pst", steps), "mar", seed)
        return time.perf_counter() - started


def two_cores(steps: int, seeds_per_process: int) -> None:
    """PST gtd/mar seeds in 2 processes at once."""
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(2) as pool:
        started = time.perf_counter()
        walls = pool.map(_worker, [(seeds_per_process, steps, 0),
                                   (seeds_per_process, steps, 100)])
        total = time.perf_counter() - started
    seed_steps = 2 * seeds_per_process * steps
    print(f"2 processes, PST gtd/mar, {seed_steps} seed-steps: "
          f"{seed_steps / max(walls):.0f} seed-steps/s (training; {seed_steps / total:.0f} "
          "with process start-up)")


def rss_mb() -> float:
    """This process's resident set size in MiB (/proc/self/status VmRSS)."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def memory(steps: int, domain: str = "pst") -> None:
    """RSS while one fast gtd/mar run of `domain` trains `steps` steps."""
    from marl_ros.experiments.fast_runs import run_seed_fast

    samples: list[tuple[int, float]] = []
    done = [0]

    def progress(k: int) -> None:
        done[0] += k
        samples.append((done[0], rss_mb()))

    cfg = bench_config(domain, steps)
    cfg["eval_every"] = steps // 10
    run_seed_fast(cfg, "mar", 0, progress=progress)
    at = dict(samples)
    early = at[min(at, key=lambda s: abs(s - steps // 10))]
    print(f"RSS, {domain} gtd/mar: {early:.1f} MB at {steps // 10} steps, {samples[-1][1]:.1f} MB "
          f"after {steps} steps (growth {samples[-1][1] - early:+.1f} MB)")


def startup() -> None:
    """First-run compile time (empty cache) and a cached start, each in a fresh process."""
    code = ("import time; t = time.perf_counter(); "
            "from marl_ros.experiments.fast_runs import run_seed_fast; "
            "from marl_ros.experiments.config import resolve_config; "
            "[run_seed_fast(dict(resolve_config(d, 'gtd', None, {}, {'steps': 10, "
            "'eval_every': 10, 'eval_episodes': 1, 'seeds': 1}), eval_max_steps=1), 'mar', 0) "
            "for d in ('pst', 'helicopter', 'gridworld')]; print(time.perf_counter() - t)")
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        times = [float(subprocess.run([sys.executable, "-c", code], env=env, check=True,
                                      capture_output=True, text=True).stdout)
                 for _ in range(2)]
    print(f"start-up, the three domains' first fast run: {times[0]:.1f} s with an empty cache "
          f"(compiling), {times[1]:.2f} s cached")


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=200_000)
    parser.add_argument("--python-steps", type=int, default=20_000)
    parser.add_argument("--memory-steps", type=int, default=1_000_000)
    parser.add_argument("--quick", action="store_true", help="a tenth of every size")
    args = parser.parse_args()
    scale = 10 if args.quick else 1
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1, user_api="blas"):
        single_seed(args.steps // scale, args.python_steps // scale)
        two_cores(args.steps // scale, 2)
        memory(args.memory_steps // scale)
    startup()


if __name__ == "__main__":
    main()
