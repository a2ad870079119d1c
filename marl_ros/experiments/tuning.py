"""The tuning protocol (`marl-ros tune`): every method gets the same budget, a grid of
hyper-parameter points run on the tuning seeds (100-119 by default), never on the seeds the
results report (0-19). The grids, the fixed settings and the budget are in
`marl_ros/configs/tuning.yaml`; the scores of every point and seed, and the point chosen for
each method, are written next to the results, so that the choice can be checked and redone.

Score of a run: the mean greedy return over its last `score_points` evaluation points (a final
return that a lucky last evaluation cannot make); a point's score: the mean over the tuning
seeds. The best point of each method is the one with the highest score (ties: the first in grid
order). Its values go, by hand, into the figure's `method_hyper` in paper.yaml.
"""

from __future__ import annotations

import argparse
import copy
import itertools
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from marl_ros.errors import UserError

TUNING_COLUMNS = ("study", "method", "point", "params", "seed", "score", "final")
DEFAULT_SEED_START = 100


def tuning_text(path: str | Path | None = None) -> str:
    """The text of tuning.yaml (the shipped one unless `path`)."""
    if path is not None:
        return Path(path).read_text()
    from importlib import resources

    return resources.files("marl_ros.configs").joinpath("tuning.yaml").read_text()


def grid_points(grid: Mapping[str, Sequence[Any]]) -> list[dict[str, Any]]:
    """Every combination of the grid's values (keys in file order, the last varying fastest)."""
    keys = list(grid)
    for key in keys:
        if not isinstance(grid[key], list) or not grid[key]:
            raise ValueError(f"tuning grid entry {key!r} must be a non-empty list")
    return [dict(zip(keys, values, strict=True))
            for values in itertools.product(*(grid[k] for k in keys))]


def apply_settings(cfg: Mapping[str, Any], settings: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of the flat run configuration with dotted settings applied: `hyper.alpha`,
    `features.name`, `domain_params.n_uavs`, or a top-level key such as `steps`; a value for
    `features` itself replaces the whole mapping; `variant.<label>` is a mapping of such
    settings applied together (a grid over variants of several coupled settings)."""
    out = copy.deepcopy(dict(cfg))
    for key, value in settings.items():
        section, _, name = key.partition(".")
        if section == "variant" and name:
            if not isinstance(value, Mapping):
                raise ValueError(f"tuning setting {key!r} must be a mapping of settings")
            out = apply_settings(out, value)
        elif not name:
            if section not in out:
                raise ValueError(f"unknown tuning setting {key!r}")
            out[section] = copy.deepcopy(value)
        elif section in ("hyper", "features", "domain_params"):
            out[section][name] = copy.deepcopy(value)
        else:
            raise ValueError(f"unknown tuning setting {key!r} (hyper.*, features.*, "
                             "domain_params.* or a run key)")
    return out


def study_tasks(paper: Mapping[str, Any], name: str, study: Mapping[str, Any],
                seeds: Sequence[int]) -> list[tuple[Any, dict[str, Any]]]:
    """(task, point settings) for every method and grid point of one study."""
    from marl_ros.experiments.reproduce.plan import Task, figure_config
    from marl_ros.experiments.runs import build_agent

    base = figure_config(paper, study["figure"])
    base = apply_settings(base, study.get("set") or {})
    points = grid_points(study.get("grid") or {"hyper.alpha": [base["hyper"].get("alpha")]})
    out = []
    for method in study["methods"]:
        method_base = apply_settings(base, (study.get("method_set") or {}).get(method) or {})
        for k, point in enumerate(points):
            cfg = apply_settings(method_base, point)
            cfg["seeds"] = len(seeds)
            build_agent(cfg, method, 0)  # a bad point fails here, before any run
            out.append((Task(f"{name}:{k}", cfg, method, tuple(seeds)), point))
    return out


def run_score(records: Sequence[Mapping[str, Any]], points: int) -> float:
    """A run's score: the mean greedy return of its last `points` evaluation points."""
    returns = [float(r["eval_return"]) for r in sorted(records, key=lambda r: r["step"])]
    tail = returns[-points:]
    return sum(tail) / len(tail)


def tune(out: str | Path, only: Sequence[str] | None = None, jobs: int = 1,
         config: str | Path | None = None, paper_path: str | Path | None = None,
         seed_start: int | None = None, seeds: int | None = None) -> dict[str, Any]:
    """Run the tuning studies of tuning.yaml (or `only` some), write tuning_<study>.csv and
    tuning.json into `out`, and return the choice per study and method."""
    from marl_ros.experiments.reproduce.execution import execute
    from marl_ros.experiments.reproduce.plan import load_paper
    from marl_ros.experiments.tables import csv_text

    spec = yaml.safe_load(tuning_text(config))
    studies = spec.get("studies") or {}
    unknown = sorted(set(only or ()) - set(studies))
    if unknown:
        raise ValueError(f"unknown tuning study {', '.join(unknown)}; studies: "
                         f"{', '.join(studies)}")
    paper = load_paper(paper_path)
    start = int(spec.get("seed_start", DEFAULT_SEED_START) if seed_start is None else seed_start)
    n = int(spec.get("seeds", 20) if seeds is None else seeds)
    seed_list = list(range(start, start + n))
    score_points = int(spec.get("score_points", 3))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    chosen: dict[str, Any] = {"seeds": seed_list, "score_points": score_points, "studies": {}}
    earlier = out / "tuning.json"
    if earlier.is_file():  # the studies run before on the same seeds stay in tuning.json
        before = json.loads(earlier.read_text())
        if (before.get("seeds"), before.get("score_points")) == (seed_list, score_points):
            chosen["studies"] = dict(before.get("studies") or {})
    for name in only or list(studies):
        pairs = study_tasks(paper, name, studies[name], seed_list)
        results = execute([task for task, _ in pairs], jobs=jobs)
        rows = []
        for task, point in pairs:
            for seed in task.seeds:
                records = results[task.key(seed)]["records"]
                rows.append({"study": name, "method": task.method,
                             "point": int(task.group.rsplit(":", 1)[1]),
                             "params": json.dumps(point, sort_keys=True), "seed": seed,
                             "score": run_score(records, score_points),
                             "final": float(records[-1]["eval_return"])})
        (out / f"tuning_{name}.csv").write_text(csv_text(TUNING_COLUMNS, rows))
        chosen["studies"][name] = best_points(rows)
    (out / "tuning.json").write_text(json.dumps(chosen, indent=2) + "\n")
    return chosen


def best_points(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Per method: every point's mean score and the best point (ties: the first)."""
    by: dict[str, dict[int, list[Mapping[str, Any]]]] = {}
    for r in rows:
        by.setdefault(r["method"], {}).setdefault(int(r["point"]), []).append(r)
    out = {}
    for method, points in by.items():
        means = {k: sum(float(r["score"]) for r in rs) / len(rs) for k, rs in points.items()}
        best = max(sorted(means), key=lambda k: means[k])
        out[method] = {
            "best_point": best, "best_params": json.loads(points[best][0]["params"]),
            "best_score": means[best],
            "best_final_mean": sum(float(r["final"]) for r in points[best]) / len(points[best]),
            "scores": {str(k): means[k] for k in sorted(means)},
        }
    return out


def report_lines(folder: str | Path) -> list[str]:
    """The results.md section of a tuning output folder (tuning.json and its CSVs): per study,
    every point's mean score (+- 95% CI over the tuning seeds) per method, the chosen ones
    marked; [] if the folder holds no tuning."""
    from marl_ros.experiments.stats import mean_ci
    from marl_ros.experiments.tables import read_csv

    folder = Path(folder)
    if not (folder / "tuning.json").is_file():
        return []
    chosen = json.loads((folder / "tuning.json").read_text())
    seeds = chosen["seeds"]
    lines = ["## Tuning", "",
             f"`marl-ros tune` (marl_ros/configs/tuning.yaml; outputs in `{folder.name}/`): "
             f"every method of a study gets the same grid, each point on the tuning seeds "
             f"{seeds[0]}-{seeds[-1]} ({len(seeds)}), never the reported ones. Score: the mean "
             f"greedy return of a run's last {chosen['score_points']} evaluation points, mean "
             "+- 95% CI over the tuning seeds; **bold**: the point chosen for that method.", ""]
    for study, methods in chosen["studies"].items():
        rows = read_csv(folder / f"tuning_{study}.csv")
        names = list(methods)
        params = {int(r["point"]): r["params"] for r in rows}
        lines += [f"### {study}", "", "| point | settings | " + " | ".join(names) + " |",
                  "| --- | --- | " + " | ".join("---" for _ in names) + " |"]
        for k in sorted(params):
            cells = []
            for m in names:
                scores = [float(r["score"]) for r in rows
                          if r["method"] == m and int(r["point"]) == k]
                mean, half = mean_ci(scores)
                text = f"{mean:.4g} +- {half:.3g}"
                cells.append(f"**{text}**" if methods[m]["best_point"] == k else text)
            lines.append(f"| {k} | `{params[k]}` | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def add_parser(subparsers: Any) -> None:
    """Register `marl-ros tune`."""
    p = subparsers.add_parser(
        "tune", help="the tuning protocol: the same grid for every method on the tuning seeds",
        description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("--out", required=True, help="output directory (tuning_<study>.csv, "
                   "tuning.json)")
    p.add_argument("--only", action="append", metavar="STUDY", help="run only this study "
                   "(repeatable)")
    p.add_argument("--jobs", type=int, default=1, help="parallel processes (default 1)")
    p.add_argument("--config", help="a tuning config other than the shipped tuning.yaml")
    p.add_argument("--seed-start", type=int, help="first tuning seed (default: tuning.yaml's, "
                   "100)")
    p.add_argument("--seeds", type=int, help="tuning seeds per point (default: tuning.yaml's)")
    p.set_defaults(func=run_command)


def run_command(args: argparse.Namespace) -> int:
    """`marl-ros tune`: run the studies, print the choice per method."""
    if args.jobs < 1:
        raise UserError(f"--jobs must be >= 1, got {args.jobs}")
    for flag, value, low in (("--seed-start", args.seed_start, 0), ("--seeds", args.seeds, 1)):
        if value is not None and value < low:
            raise UserError(f"{flag} must be >= {low}, got {value}")
    try:
        chosen = tune(args.out, args.only, args.jobs, args.config, seed_start=args.seed_start,
                      seeds=args.seeds)
    except (ValueError, yaml.YAMLError, OSError) as err:
        raise UserError(str(err)) from None
    for study, methods in chosen["studies"].items():
        for method, best in methods.items():
            print(f"{study} {method}: point {best['best_point']} {best['best_params']} "
                  f"score {best['best_score']:.4g} (final {best['best_final_mean']:.4g})")
    print(f"wrote {Path(args.out) / 'tuning.json'}")
    return 0
