"""The learners in process, the compiled fast path against the Python path, side by side in
one run:

- steps per second of one seed (domain step + features + epsilon-greedy act + update + Omega;
  gtd with the domain's shipped settings) per domain and method (mar, independent, plain and
  joint), both paths' wall and per-CPU-second rates, the speed-up,
  and whether the fast path gave the Python path's Theta bit for bit on the Python path's steps;
  then the fast path with the sparse numerics (`numerics: sparse`, paper.yaml's): its rate and
  its Theta's largest difference from the Python path's, relative to the largest entry (the
  domains' shipped features: only GridWorld's one-hot is sparse enough, the others run exact);
- exact against sparse numerics on Fig. 1(b)'s and Fig. 1(c)'s own configurations;
- RSS of one fast gtd/mar run per domain, each in a fresh process (`bench/fast.py`'s `memory`):
  a tenth of the way in and after `--memory-steps` (1,000,000) steps.

    .venv/bin/python bench/learners.py [--steps 100000] [--python-steps 5000]
                                       [--memory-steps 1000000] [--quick]

`--quick`: a smoke run of a few seconds (small sizes). Evaluation is one 1-step episode per
run: training speed is measured. The first fast run compiles the kernels (about 1.5 min on an
idle 2-core machine; cached after). The textbook comparison of the updates is
`bench/textbook.py`.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from fast import DOMAINS, bench_config, memory, timed  # noqa: E402

METHODS = ("mar", "independent", "plain", "joint")


def config(domain: str, steps: int, numerics: str = "exact") -> dict:
    """`bench_config` with the given numerics of the compiled path."""
    return dict(bench_config(domain, steps), numerics=numerics)


def fast_rate(domain: str, method: str, steps: int, numerics: str = "exact"
              ) -> tuple[float, float] | str:
    """(steps/s wall, steps/s per CPU second) of a fast run, or why there is none."""
    from marl_ros.experiments.fast_runs import fast_path_problem, run_seed_fast

    problem = fast_path_problem(config(domain, steps), method=method)
    if problem is not None:
        return problem
    run_seed_fast(config(domain, 10, numerics), method, 0)  # compile, or load the cache
    _, wall, cpu = timed(run_seed_fast, config(domain, steps, numerics), method, 1)
    return steps / wall, steps / cpu


def fast_theta(domain: str, method: str, steps: int, numerics: str) -> np.ndarray:
    """The fast path's Theta after `steps` steps (seed 1)."""
    from marl_ros.experiments.fast_runs import run_seed_fast

    return run_seed_fast(config(domain, steps, numerics), method, 1).theta


def speeds(steps: int, python_steps: int) -> None:
    """The table of steps per second, per domain and method."""
    from marl_ros.core.learner_base import METHODS as AVAILABLE
    from marl_ros.experiments.runs import run_seed

    print(f"one seed in process, gtd: steps/s (wall | per CPU s); fast {steps} steps, "
          f"Python {python_steps}")
    print(f"{'domain':11s} {'method':12s} {'fast, exact':>19s} {'Python':>17s} "
          f"{'speed-up':>9s} {'same Theta':>10s} {'fast, sparse':>19s} {'speed-up':>9s} "
          "Theta vs Python (rel)")
    for domain in DOMAINS:
        for method in METHODS:
            if method not in AVAILABLE:
                print(f"{domain:11s} {method}: not available")
                continue
            ref, p_wall, p_cpu = timed(run_seed, bench_config(domain, python_steps), method, 1)
            python = f"{python_steps / p_wall:7.0f} | {python_steps / p_cpu:7.0f}"
            fast = fast_rate(domain, method, steps)
            if isinstance(fast, str):
                print(f"{domain:11s} {method:12s} {'-':>19s} {python} {'-':>9s} -  ({fast})")
                continue
            exact = fast_theta(domain, method, python_steps, "exact")
            same = "yes" if exact.tobytes() == ref.theta.tobytes() else "NO"
            sparse = fast_rate(domain, method, steps, "sparse")
            theta = fast_theta(domain, method, python_steps, "sparse")
            rel = np.abs(theta - ref.theta).max() / max(np.abs(ref.theta).max(), 1e-300)
            python_rate = python_steps / p_wall
            print(f"{domain:11s} {method:12s} {fast[0]:9.0f} | {fast[1]:7.0f} {python} "
                  f"{fast[0] / python_rate:8.1f}x {same:>10s} {sparse[0]:9.0f} | "
                  f"{sparse[1]:7.0f} {sparse[0] / python_rate:8.1f}x {rel:.1e}", flush=True)


def figures(steps: int) -> None:
    """Exact against sparse numerics on the figures' own configurations (paper.yaml's features
    and hyper-parameters; one 1-step evaluation), per method."""
    from marl_ros.experiments.fast_runs import run_seed_fast
    from marl_ros.experiments.reproduce.plan import figure_config, figure_methods, load_paper

    paper = load_paper()
    print(f"\nthe figures' configurations, fast path, {steps} steps: steps per CPU second")
    print(f"{'figure':7s} {'method':12s} {'exact':>9s} {'sparse':>9s} {'sparse/exact':>12s}")
    for fig in ("fig1b", "fig1c"):
        for method in figure_methods(paper, fig):
            run = {"steps": steps, "eval_every": steps, "eval_episodes": 1,
                   "eval_max_steps": 1}
            rates = []
            for numerics in ("exact", "sparse"):
                cfg = dict(figure_config(paper, fig, method=method, run=run), numerics=numerics)
                run_seed_fast(dict(cfg, steps=10, eval_every=10), method, 0)  # the cache
                rates.append(steps / timed(run_seed_fast, cfg, method, 1)[2])
            print(f"{fig:7s} {method:12s} {rates[0]:9.0f} {rates[1]:9.0f} "
                  f"{rates[1] / rates[0]:11.2f}x", flush=True)


def memories(steps: int) -> None:
    """`memory(steps, domain)` per domain, each in a fresh process (a clean RSS)."""
    for domain in DOMAINS:
        subprocess.run([sys.executable, __file__, "--memory-of", domain,
                        "--memory-steps", str(steps)], check=True)


def main() -> int:
    """Print the speeds, then the memory per domain."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=100_000, help="fast path steps per run")
    parser.add_argument("--python-steps", type=int, default=5_000)
    parser.add_argument("--memory-steps", type=int, default=1_000_000)
    parser.add_argument("--quick", action="store_true", help="a smoke run of a few seconds")
    parser.add_argument("--memory-of", choices=DOMAINS, help=argparse.SUPPRESS)
    args = parser.parse_args()
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1, user_api="blas"):  # one process, one thread: both paths alike
        if args.memory_of:
            memory(args.memory_steps, args.memory_of)
            return 0
        if args.quick:
            args.steps, args.python_steps, args.memory_steps = 5_000, 300, 20_000
        speeds(args.steps, args.python_steps)
        figures(args.steps)
    memories(args.memory_steps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
