"""Seed batches against one seed at a time, side by side in one run: wall time per seed of the
reproduction's gtd figures (training and greedy evaluation as paper.yaml sets them), shortened
to `--fraction` of their steps, for `run_seed` per seed and `run_seeds` over the same seeds, and
whether the two gave the same records (they must: the batch is the same computation).

    .venv/bin/python bench/seed_batch.py [--seeds 10] [--fraction 0.1] [--figures fig1b fig1c]
"""

from __future__ import annotations

import argparse
import time

from threadpoolctl import threadpool_limits

from marl_ros.experiments.reproduce.plan import figure_config, load_paper
from marl_ros.experiments.runs import run_seed
from marl_ros.experiments.seed_batch import run_seeds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--fraction", type=float, default=0.1,
                        help="share of each figure's training steps to run (default 0.1)")
    parser.add_argument("--figures", nargs="+", default=["fig1b", "fig1c"])
    parser.add_argument("--method", default="mar")
    args = parser.parse_args()
    paper = load_paper()
    seeds = list(range(args.seeds))
    print(f"{'figure':8s} {'steps':>7s} {'per seed, one by one':>21s} {'per seed, batched':>18s}"
          f" {'speed-up':>9s}  same records")
    with threadpool_limits(1, user_api="blas"):
        for fig in args.figures:
            cfg = figure_config(paper, fig)
            steps = max(1, int(cfg["steps"] * args.fraction))
            cfg["steps"] = steps
            cfg["eval_every"] = min(int(cfg["eval_every"]), steps)
            started = time.perf_counter()
            single = [run_seed(cfg, args.method, s) for s in seeds]
            one_by_one = (time.perf_counter() - started) / len(seeds)
            started = time.perf_counter()
            batched = run_seeds(cfg, args.method, seeds)
            together = (time.perf_counter() - started) / len(seeds)
            same = all(a.records == b.records for a, b in zip(single, batched, strict=True))
            print(f"{fig:8s} {steps:7d} {one_by_one:19.2f} s {together:16.2f} s "
                  f"{one_by_one / together:8.2f}x  {same}")


if __name__ == "__main__":
    main()
