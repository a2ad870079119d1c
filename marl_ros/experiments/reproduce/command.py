"""`marl-ros reproduce`: the paper's experiments with many seeds, from one config file.

    marl-ros reproduce --out docs/results --seeds 20 --jobs 2
    marl-ros reproduce --out /tmp/quick --quick            # the same pipeline at toy size
    marl-ros reproduce --out results --only fig1b          # one figure (same seeds: same CSV)
    marl-ros reproduce --out fresh --only fig1b --seed-start 1000 --seeds 3   # fresh seeds
    marl-ros reproduce --out results --ray-address auto    # runs on a Ray cluster

See `marl_ros.experiments.reproduce` for what it runs and writes.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from importlib import metadata
from pathlib import Path
from typing import Any

import yaml

from marl_ros.errors import UserError
from marl_ros.experiments.config import package_versions
from marl_ros.experiments.groups import BATCH_SEEDS
from marl_ros.experiments.reproduce.plan import (
    FIG4,
    PARTS,
    Task,
    load_paper,
    paper_text,
    plan,
    selected_parts,
)

# execution, figures and report (numpy, the learners, matplotlib) are imported where they run:
# the parser is built for `marl-ros --help` too.

DESCRIPTION, EXAMPLES = (__doc__ or "").split("\n\n")[:2]


def reproduce(
    out: str | Path,
    seeds: int | None = None,
    quick: bool = False,
    jobs: int = 1,
    only: Sequence[str] | None = None,
    ray_address: str | None = None,
    config: str | Path | None = None,
    command: str | None = None,
    show_progress: bool = True,
    report_only: bool = False,
    batch_seeds: int = BATCH_SEEDS,
    seed_start: int | None = None,
) -> Path:
    """Run the selected parts of the reproduction and write every output; returns results.md.
    ValueError for a bad configuration. `seeds`: seeds per method of the figures (Fig. 1-4);
    `seed_start`: the first seed (default: the config's `seed_start`, 0), so a part of n seeds
    runs seeds seed_start .. seed_start + n - 1. `batch_seeds`: seeds of one method and
    configuration run together (gtd); the results do not depend on it. `report_only`: no
    training, only results.md, sweep_cells.csv and the PNGs again from the CSVs (and run.json,
    paper.yaml) in `out`."""
    from marl_ros.experiments.reproduce.execution import execute, write_csvs, write_parameters
    from marl_ros.experiments.reproduce.figures import plot_figures
    from marl_ros.experiments.reproduce.report import write_results

    out = Path(out)
    if report_only:
        return report_again(out)
    paper = load_paper(config, quick=quick)
    if seeds is not None:
        if seeds < 1:
            raise ValueError(f"--seeds must be >= 1, got {seeds}")
        paper["seeds"] = int(seeds)
        if isinstance(paper.get(FIG4), dict):
            paper[FIG4]["seeds"] = int(seeds)
    if seed_start is not None:
        if seed_start < 0:
            raise ValueError(f"--seed-start must be >= 0, got {seed_start}")
        paper["seed_start"] = int(seed_start)
    parts = selected_parts(paper, only)
    tasks = plan(paper, parts, batch_seeds)  # a bad configuration fails here: nothing written
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    with _progress_bar(tasks, show_progress) as on_done:
        results = execute(tasks, jobs=jobs, ray_address=ray_address, on_done=on_done)
    wall = time.perf_counter() - started
    write_csvs(paper, parts, results, out)
    write_parameters(tasks, out)
    (out / "paper.yaml").write_text(paper_text(config))
    run_info = {
        "command": command or "marl-ros reproduce", "quick": bool(quick), "parts": parts,
        "seeds": paper["seeds"], "seed_start": paper["seed_start"], "runs": len(results),
        "wall_time_s": wall,
        "batch_seeds": batch_seeds,
        "backend": (f"Ray ({ray_address})" if ray_address is not None
                    else f"{jobs} local process{'es' if jobs > 1 else ''}"),
        "host": f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.system()}",
        "versions": {**package_versions(), **_ray_version(ray_address)},
        "train_time_s": _train_times(results),
    }
    (out / "run.json").write_text(json.dumps(run_info, indent=1) + "\n")
    path = write_results(out, copy.deepcopy(paper))
    plot_figures(paper, parts, out)
    return path


def report_again(out: Path) -> Path:
    """results.md, sweep_cells.csv and the PNGs again from a results directory's CSVs,
    run.json and paper.yaml (no training); returns results.md."""
    from marl_ros.experiments.reproduce.figures import plot_figures
    from marl_ros.experiments.reproduce.report import write_results

    if not (out / "run.json").is_file() or not (out / "paper.yaml").is_file():
        raise ValueError(f"{out} is not a results directory (no run.json / paper.yaml)")
    run_info = json.loads((out / "run.json").read_text())
    paper = load_paper(out / "paper.yaml", quick=bool(run_info.get("quick")))
    paper["seeds"] = int(run_info["seeds"])
    paper["seed_start"] = int(run_info.get("seed_start", 0))
    path = write_results(out, paper)
    plot_figures(paper, run_info["parts"], out)
    return path


@contextmanager
def _progress_bar(tasks: Sequence[Task], show: bool) -> Iterator[Callable[[Task], None]]:
    """A tqdm bar over the runs of `tasks` (none unless `show`); gives the callback that counts
    a finished task's runs."""
    bar = None
    if show:
        from tqdm import tqdm

        bar = tqdm(total=sum(len(t.seeds) for t in tasks), unit="run", smoothing=0.1,
                   file=sys.stderr)

    def task_done(task: Task) -> None:
        if bar is not None:
            seeds = f"{task.seeds[0]}-{task.seeds[-1]}" if len(task.seeds) > 1 else task.seeds[0]
            bar.set_postfix_str(f"{task.group} {task.method} seeds {seeds}", refresh=False)
            bar.update(len(task.seeds))

    try:
        yield task_done
    finally:
        if bar is not None:
            bar.close()


def _train_times(results: Mapping[tuple[str, str, int], dict[str, Any]]) -> dict[str, float]:
    """Per figure, the sum of its runs' training wall times (sweep cells left out)."""
    groups = dict.fromkeys(k[0] for k in results)
    return {g: sum(r["stats"]["wall_time_s"] for k, r in results.items() if k[0] == g)
            for g in groups if not g.startswith("sweep:")}


def _ray_version(address: str | None) -> dict[str, str]:
    if address is None:
        return {}
    return {"ray": metadata.version("ray")}


def add_parser(subparsers: Any) -> None:
    """Register `marl-ros reproduce`."""
    p = subparsers.add_parser(
        "reproduce",
        help="run the paper's experiments (Fig. 1-4 and a sensitivity sweep) with many seeds",
        description=DESCRIPTION, epilog="examples:\n" + EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--seeds", type=int, help="seeds per method for the figures, Fig. 4 "
                   "included (default: paper.yaml's, 20)")
    p.add_argument("--seed-start", type=int, help="the first seed S: n seeds are S..S+n-1 "
                   "(default: paper.yaml's seed_start, 0); e.g. 1000 for fresh seeds")
    p.add_argument("--quick", action="store_true", help="a toy-size version of everything")
    p.add_argument("--jobs", type=int, default=1, help="parallel processes (default 1)")
    p.add_argument("--only", action="append", choices=PARTS,
                   help="run only this part (repeatable; fig2/fig3 run what they need)")
    p.add_argument("--ray-address", help="run on a Ray cluster ('auto', 'ray://host:port', or "
                   "'local' for a fresh local instance)")
    p.add_argument("--config", help="a paper config other than the shipped paper.yaml")
    p.add_argument("--report-only", action="store_true", help="no training: write results.md "
                   "and the PNGs again from the CSVs already in --out")
    p.add_argument("--batch-seeds", type=int, default=BATCH_SEEDS,
                   help="seeds of one method run as one array computation (gtd; default "
                   f"{BATCH_SEEDS}); the results do not depend on it")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_command)


def run_command(args: argparse.Namespace) -> int:
    """`marl-ros reproduce`: check the arguments, reproduce, print where the results are."""
    if args.jobs < 1:
        raise UserError(f"--jobs must be >= 1, got {args.jobs}")
    if args.seeds is not None and args.seeds < 1:
        raise UserError(f"--seeds must be >= 1, got {args.seeds}")
    if args.seed_start is not None and args.seed_start < 0:
        raise UserError(f"--seed-start must be >= 0, got {args.seed_start}")
    if args.batch_seeds < 1:
        raise UserError(f"--batch-seeds must be >= 1, got {args.batch_seeds}")
    if args.config and not Path(args.config).is_file():
        raise UserError(f"--config {args.config!r}: no such file")
    command = "marl-ros reproduce " + _argv_text(args)
    try:
        path = reproduce(args.out, args.seeds, args.quick, args.jobs, args.only,
                         args.ray_address, args.config, command, show_progress=not args.quiet,
                         report_only=args.report_only, batch_seeds=args.batch_seeds,
                         seed_start=args.seed_start)
    except (ValueError, yaml.YAMLError) as err:
        raise UserError(str(err)) from None
    info = json.loads((path.parent / "run.json").read_text())
    if args.report_only:
        print(f"wrote {path} from the CSVs in {path.parent}")
    else:
        print(f"wrote {path.parent} ({info['runs']} runs in {info['wall_time_s']:.1f} s); "
              f"see {path}")
    return 0


def _argv_text(args: argparse.Namespace) -> str:
    parts = [f"--out {args.out}"]
    if args.seeds is not None:
        parts.append(f"--seeds {args.seeds}")
    if args.seed_start is not None:
        parts.append(f"--seed-start {args.seed_start}")
    if args.quick:
        parts.append("--quick")
    if args.jobs != 1:
        parts.append(f"--jobs {args.jobs}")
    if args.batch_seeds != BATCH_SEEDS:
        parts.append(f"--batch-seeds {args.batch_seeds}")
    for o in args.only or []:
        parts.append(f"--only {o}")
    if args.ray_address:
        parts.append(f"--ray-address {args.ray_address}")
    if args.config:
        parts.append(f"--config {args.config}")
    return " ".join(parts)
