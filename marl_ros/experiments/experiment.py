"""`marl-ros experiment`: every method for every seed, greedy evaluation, curves and plots.

    marl-ros experiment --domain pst --algo gtd --method mar --method independent \\
        --seeds 20 --steps 200000 --eval-every 10000 --eval-episodes 10 --out results/pst --jobs 2

Defaults per domain (hyper-parameters, basis, run lengths) come from `marl_ros/configs/
<domain>.yaml`; `--config FILE` is merged over them and `--set KEY=VALUE` over that
(`marl_ros.experiments.config`). Each run is one `marl_ros.experiments.runs.run_seed` (its
training, seeding and greedy evaluation protocol); gtd seeds run `BATCH_SEEDS` at a time as seed
batches (`marl_ros.experiments.groups`), spread over `--jobs` processes
(`marl_ros.experiments.scheduler`).

Reusable parts: `run_experiment` (every run) and `write_outputs` (curves.csv, omega.npz,
summary.json and the figures).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from marl_ros.errors import UserError
from marl_ros.experiments.config import (
    DOMAIN_NAMES,
    check_file_config,
    package_versions,
    parse_sets,
    resolve_config,
    set_params,
)
from marl_ros.experiments.groups import BATCH_SEEDS, group_cost, run_seed_group
from marl_ros.experiments.tables import csv_text
from marl_ros.names import ALGOS, METHODS

if TYPE_CHECKING:
    from marl_ros.experiments.runs import SeedRun

# numpy, the runners, the scheduler and the plots are imported where they are used: the
# parser is built for `marl-ros --help` too, which should not load them.

DEFAULT_METHODS = ("mar", "independent")


# ----- many runs ---------------------------------------------------------------------------------


@dataclass
class ExperimentResult:
    """Every run of an experiment, by (method, seed), with its configuration and wall time."""

    config: dict[str, Any]
    methods: list[str]
    seeds: list[int]
    runs: dict[tuple[str, int], SeedRun]
    wall_time_s: float

    @property
    def records(self) -> list[dict[str, Any]]:
        """All records in a fixed order: methods as given, then seeds, then steps."""
        return [r for m in self.methods for s in self.seeds for r in self.runs[(m, s)].records]


def _run_group(cfg: dict[str, Any], task: tuple[str, list[int]],
               progress: Callable[[int], None] | None) -> list[SeedRun]:
    method, seeds = task
    return run_seed_group(cfg, method, seeds, progress=progress)


def run_experiment(
    cfg: Mapping[str, Any],
    methods: Sequence[str] = DEFAULT_METHODS,
    seeds: Sequence[int] | None = None,
    jobs: int = 1,
    show_progress: bool = True,
) -> ExperimentResult:
    """`run_seed` for every (method, seed), in `jobs` processes (1: in this process), gtd seeds
    `BATCH_SEEDS` at a time as seed batches, with a tqdm progress bar over all training steps.
    The result does not depend on `jobs`."""
    from tqdm import tqdm

    from marl_ros.experiments.runs import build_agent
    from marl_ros.experiments.scheduler import schedule

    cfg = dict(cfg)
    seeds = list(range(int(cfg["seeds"]))) if seeds is None else [int(s) for s in seeds]
    methods = list(methods)
    for method in methods:
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")
        build_agent(cfg, method, 0)  # bad parameters fail here, before any process starts
    # chunks small enough that every process gets one, at most BATCH_SEEDS seeds each
    per_method = max(1, math.ceil(jobs / len(methods)))
    size = max(1, min(BATCH_SEEDS, math.ceil(len(seeds) / per_method)))
    tasks = [(m, seeds[k:k + size]) for m in methods for k in range(0, len(seeds), size)]
    started = time.perf_counter()
    bar = tqdm(total=len(methods) * len(seeds) * int(cfg["steps"]), unit="step",
               disable=not show_progress, desc=f"{cfg['domain']}/{cfg['algo']}",
               smoothing=0.05)
    try:
        outcomes = schedule(functools.partial(_run_group, cfg), tasks, jobs,
                            cost=lambda t: group_cost(cfg, t[0], len(t[1])),
                            on_progress=bar.update)
    finally:
        bar.close()
    runs = {(method, run.seed): run
            for (method, _), group in zip(tasks, outcomes, strict=True) for run in group}
    return ExperimentResult(cfg, methods, seeds, runs, time.perf_counter() - started)


# ----- outputs -----------------------------------------------------------------------------------


def summarize(
    result: ExperimentResult, arguments: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """summary.json content: every parameter, versions, wall time, and per method the final
    greedy return (mean and 95 % CI over seeds), the mean over the curve, sum|Omega|."""
    import numpy as np

    from marl_ros.experiments.plots import mean_ci, xlabel

    per_method: dict[str, Any] = {}
    finals: dict[str, dict[int, float]] = {}
    means: dict[str, dict[int, float]] = {}
    for method in result.methods:
        final, curve_mean, omega_sum, rejected = [], [], [], 0
        for seed in result.seeds:
            run = result.runs[(method, seed)]
            returns = [r["eval_return"] for r in run.records]
            final.append(returns[-1])
            curve_mean.append(float(np.mean(returns)))
            omega_sum.append(run.records[-1]["omega_abs_sum"])
            rejected += run.stats["rejected_updates"]
        finals[method] = dict(zip(result.seeds, final, strict=True))
        means[method] = dict(zip(result.seeds, curve_mean, strict=True))
        m, ci = mean_ci(final)
        cm, cci = mean_ci(curve_mean)
        om_m, om_ci = mean_ci(omega_sum)
        per_method[method] = {
            "final_return_mean": m, "final_return_ci95": ci,
            "curve_mean_return": cm, "curve_mean_return_ci95": cci,
            "final_omega_abs_sum_mean": om_m, "final_omega_abs_sum_ci95": om_ci,
            "final_returns_per_seed": final,
            "rejected_updates": rejected,
        }
    comparisons = {}
    if "mar" in result.methods:
        for other in result.methods:
            if other == "mar":
                continue
            d_final = [finals["mar"][s] - finals[other][s] for s in result.seeds]
            d_curve = [means["mar"][s] - means[other][s] for s in result.seeds]
            fm, fci = mean_ci(d_final)
            cm, cci = mean_ci(d_curve)
            comparisons[f"mar_minus_{other}"] = {
                "final_return_mean": fm, "final_return_ci95": fci,
                "curve_mean_return_mean": cm, "curve_mean_return_ci95": cci,
                "paired_over_seeds": len(result.seeds),
            }
    return {
        "arguments": dict(arguments) if arguments is not None else None,
        "parameters": {**result.config, "methods": result.methods, "seeds": result.seeds},
        "versions": package_versions(),
        "wall_time_s": result.wall_time_s,
        "x_axis": xlabel(result.config["algo"]),
        "methods": per_method,
        "comparisons": comparisons,
        "runs": {f"{m}/seed{s}": result.runs[(m, s)].stats for m in result.methods
                 for s in result.seeds},
    }


def write_outputs(
    result: ExperimentResult, out: str | Path, arguments: Mapping[str, Any] | None = None
) -> dict[str, Path]:
    """curves.csv, omega.npz, summary.json, curve.png, omega.png in `out`."""
    import numpy as np

    from marl_ros.experiments.plots import CURVE_COLUMNS, curve_figure, omega_figure

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    records = result.records
    paths = {name: out / name for name in
             ("curves.csv", "omega.npz", "summary.json", "curve.png", "omega.png")}
    paths["curves.csv"].write_text(csv_text(CURVE_COLUMNS, records))
    arrays: dict[str, np.ndarray] = {}
    for (method, seed), run in sorted(result.runs.items()):
        arrays[f"{method}_seed{seed}"] = run.omegas
        arrays[f"{method}_seed{seed}_steps"] = run.steps
    np.savez(paths["omega.npz"], **arrays)
    paths["summary.json"].write_text(json.dumps(summarize(result, arguments), indent=2) + "\n")
    curve_figure(records, paths["curve.png"])
    omega_figure(records, paths["omega.png"])
    return paths


# ----- the command -------------------------------------------------------------------------------


def add_parser(subparsers: Any) -> None:
    """Register `marl-ros experiment`."""
    p = subparsers.add_parser(
        "experiment",
        help="train every method for every seed in-process and plot the learning curves",
        description=(__doc__ or "").split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--domain", choices=DOMAIN_NAMES,
                   help="the domain (with --gym-id: whose defaults the run takes; default "
                        "those of configs/gym.yaml)")
    p.add_argument("--gym-id", metavar="ID",
                   help="train on this Gymnasium env (MultiDiscrete actions, Box observation), "
                        "e.g. marl_ros/PST-v0 or package.module:Env-v0")
    p.add_argument("--algo", choices=ALGOS, help="learner (default: the domain config's)")
    p.add_argument("--method", action="append", choices=METHODS,
                   help="repeat for several (default: mar and independent)")
    p.add_argument("--seeds", type=int, help="number of seeds K (seeds S..S+K-1)")
    p.add_argument("--seed-start", type=int, default=0, help="first seed S (default 0)")
    p.add_argument("--steps", type=int, help="training steps per run (LSPI: samples)")
    p.add_argument("--eval-every", type=int, help="evaluate every this many steps")
    p.add_argument("--eval-episodes", type=int, help="greedy episodes per evaluation")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--jobs", type=int, default=1, help="parallel processes (default 1)")
    p.add_argument("--config", help="YAML file merged over the domain's defaults")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one learner hyper-parameter (YAML value), repeatable")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_command)


def _file_config(path: str | None) -> dict[str, Any] | None:
    """The mapping in the YAML file of `--config` (None without one); UserError if unreadable."""
    if not path:
        return None
    try:
        file_config = yaml.safe_load(Path(path).read_text())
    except OSError as err:
        raise UserError(f"cannot read --config {path!r}: {err.strerror}") from None
    except yaml.YAMLError as err:
        raise UserError(f"--config {path!r} is not valid YAML: {err}") from None
    if file_config is not None and not isinstance(file_config, dict):
        raise UserError(f"--config {path!r} must hold a YAML mapping")
    try:
        check_file_config(file_config or {}, f"--config {path!r}")
    except ValueError as err:
        raise UserError(str(err)) from None
    return file_config


def _check_out(out: Path) -> None:
    """UserError naming --out unless it is a folder, or one that can be made (its nearest
    existing parent is a writable folder): said before the runs, not after them."""
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {str(out)!r} is a file; give a folder (new or existing)")
    parent = out
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise UserError(f"--out {str(out)!r}: {str(parent)!r} is not a writable folder")


def run_command(args: argparse.Namespace) -> int:
    """`marl-ros experiment`: resolve the configuration, run, write the outputs, print a line
    per method."""
    _check_out(Path(args.out))
    file_config = _file_config(args.config)
    if args.domain is None and args.gym_id is None:
        raise UserError("give --domain or --gym-id")
    if args.jobs < 1:
        raise UserError(f"--jobs must be >= 1, got {args.jobs}")
    if args.seed_start < 0:
        raise UserError(f"--seed-start must be >= 0, got {args.seed_start}")
    run = {"steps": args.steps, "eval_every": args.eval_every,
           "eval_episodes": args.eval_episodes, "seeds": args.seeds}
    try:
        cfg = resolve_config(args.domain, args.algo, file_config, run=run, gym_id=args.gym_id)
        cfg["hyper"].update(parse_sets(args.set, set_params(cfg["algo"])))
        seeds = list(range(args.seed_start, args.seed_start + cfg["seeds"]))
        result = run_experiment(cfg, args.method or list(DEFAULT_METHODS), seeds, args.jobs,
                                show_progress=not args.quiet)
    except ValueError as err:
        raise UserError(str(err)) from None
    arguments = {k: v for k, v in vars(args).items() if k != "func"}
    paths = write_outputs(result, args.out, arguments=arguments)
    summary = json.loads(paths["summary.json"].read_text())
    for method, s in summary["methods"].items():
        print(f"{method:12s} final greedy return {s['final_return_mean']:.6g} "
              f"+- {s['final_return_ci95']:.3g} (95% CI, {len(seeds)} seeds)")
    print(f"wrote {', '.join(str(p) for p in paths.values())} in {result.wall_time_s:.1f} s")
    return 0
