"""Running the reproduction's tasks (through `marl_ros.experiments.scheduler`: longest first, in
processes or on Ray) and writing what they give: the CSV behind every figure and the sweep, and
parameters.json."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from marl_ros.experiments.groups import run_seed_group
from marl_ros.experiments.plots import CURVE_COLUMNS
from marl_ros.experiments.reproduce.plan import (
    FIG4,
    FIG4_FILE,
    FIGURE_FILES,
    FIGURES,
    OMEGA_COLUMNS,
    OMEGA_CSV,
    POSITION_COLUMNS,
    POSITIONS_CSV,
    SWEEP_COLUMNS,
    SWEEP_CSV,
    Task,
    fig2_methods,
    fig4_groups,
    fig4_methods,
    figure_config,
    figure_methods,
    seed_list,
    sweep_cells,
    sweep_methods,
)
from marl_ros.experiments.runs import build_agent
from marl_ros.experiments.scheduler import schedule
from marl_ros.experiments.tables import csv_text

Results = Mapping[tuple[str, str, int], dict[str, Any]]
FIG4_COLUMNS = ("n_uavs", *CURVE_COLUMNS)  # Fig. 4's CSV: the number of UAVs, then a curve's


def run_task(task: Task, progress: Callable[[int], None] | None = None
             ) -> dict[int, dict[str, Any]]:
    """Run one task (in whichever process or Ray worker): per seed its curve records,
    positions and stats."""
    positions: dict[int, list[tuple[int, float, float, float]]] = {s: [] for s in task.seeds}
    every = task.record_every

    def on_step(k: int, step: int, result: Any) -> None:
        if step % every == 0:
            s = result.state
            positions[task.seeds[k]].append((step, float(s[0]), float(s[1]), float(s[2])))

    runs = run_seed_group(task.cfg, task.method, task.seeds, progress=progress,
                          on_step=on_step if every > 0 else None, on_step_every=every)
    return {run.seed: {"records": run.records, "positions": positions[run.seed],
                       "stats": run.stats} for run in runs}


def execute(
    tasks: Sequence[Task],
    jobs: int = 1,
    ray_address: str | None = None,
    on_done: Callable[[Task], None] | None = None,
) -> dict[tuple[str, str, int], dict[str, Any]]:
    """Run every task (longest first) in this process (jobs 1), in `jobs` processes, or on a
    Ray cluster; the outcome, by (group, method, seed), does not depend on how. `on_done(task)`
    is called as each task finishes."""
    outcomes = schedule(run_task, tasks, jobs, ray_address, cost=lambda t: t.cost,
                        on_done=None if on_done is None else lambda t, _: on_done(t))
    return {task.key(seed): outcome for task, out in zip(tasks, outcomes, strict=True)
            for seed, outcome in out.items()}


# ----- the CSVs ----------------------------------------------------------------------------------


def _group_records(paper: Mapping[str, Any], group: str, cfg: Mapping[str, Any],
                   results: Results, methods: Sequence[str]) -> Iterator[dict[str, Any]]:
    """The curve records of one figure or group: methods in the given order, then seeds, then
    steps."""
    for m in methods:
        for s in seed_list(paper, cfg["seeds"]):
            yield from results[(group, m, s)]["records"]


def _figure_records(paper: Mapping[str, Any], fig: str, results: Results
                    ) -> Iterator[dict[str, Any]]:
    """The curve records of Fig. 1 panel `fig`, its methods in the config's order."""
    return _group_records(paper, fig, figure_config(paper, fig), results,
                          figure_methods(paper, fig))


def _fig4_rows(paper: Mapping[str, Any], results: Results) -> Iterator[dict[str, Any]]:
    """Fig. 4's curve records, numbers of UAVs in the config's order, then as a figure's."""
    for group in fig4_groups(paper):
        for r in _group_records(paper, group["id"], group["cfg"], results, fig4_methods(paper)):
            yield {"n_uavs": group["n_uavs"], **r}


def _position_rows(paper: Mapping[str, Any], results: Results) -> Iterator[dict[str, Any]]:
    fig2 = paper.get("fig2") or {}
    source = fig2.get("source", "fig1c")
    for m in fig2_methods(paper):
        for s in seed_list(paper, figure_config(paper, source)["seeds"]):
            for step, x, y, z in results[(source, m, s)]["positions"]:
                yield {"method": m, "seed": s, "step": step, "xerr": x, "yerr": y, "zerr": z}


def _omega_rows(paper: Mapping[str, Any], results: Results) -> Iterator[dict[str, Any]]:
    for fig in FIGURES:
        for r in _figure_records(paper, fig, results):
            yield {"figure": fig, **{c: r[c] for c in OMEGA_COLUMNS[1:]}}


def _sweep_rows(paper: Mapping[str, Any], results: Results) -> Iterator[dict[str, Any]]:
    for cell in sweep_cells(paper):
        for m in sweep_methods(paper):
            for s in seed_list(paper, cell["cfg"]["seeds"]):
                returns = [r["eval_return"] for r in results[(cell["id"], m, s)]["records"]]
                yield {"domain": cell["domain"], "algo": cell["cfg"]["algo"],
                       "step_param": cell["step_param"], "step_value": cell["step_value"],
                       "lambda2": cell["lambda2"], "method": m, "seed": s,
                       "final_return": float(returns[-1]),
                       "curve_mean": float(np.mean(returns))}


def write_csvs(paper: Mapping[str, Any], parts: Sequence[str], results: Results,
               out: Path) -> None:
    """The CSV behind every selected figure, rows in a fixed order (methods as in paper.yaml,
    then seeds, then steps): the same seeds give the same bytes."""
    parts = set(parts)
    for fig in FIGURES:
        if fig in parts:
            records = _figure_records(paper, fig, results)
            (out / f"{FIGURE_FILES[fig]}.csv").write_text(csv_text(CURVE_COLUMNS, records))
    if FIG4 in parts:
        (out / f"{FIG4_FILE}.csv").write_text(csv_text(FIG4_COLUMNS, _fig4_rows(paper, results)))
    if "fig2" in parts:
        rows = _position_rows(paper, results)
        (out / POSITIONS_CSV).write_text(csv_text(POSITION_COLUMNS, rows))
    if "fig3" in parts:
        (out / OMEGA_CSV).write_text(csv_text(OMEGA_COLUMNS, _omega_rows(paper, results)))
    if "sweep" in parts:
        (out / SWEEP_CSV).write_text(csv_text(SWEEP_COLUMNS, _sweep_rows(paper, results)))


def write_parameters(tasks: Sequence[Task], out: Path) -> None:
    """parameters.json: per figure and sweep cell, the run configuration, the seeds run and
    every learner parameter as the learner resolved it (defaults included)."""
    seen: dict[str, Any] = {}
    for task in tasks:
        entry = seen.setdefault(task.group, {"run": task.cfg, "seeds": [], "learner": {}})
        entry["seeds"] = sorted({*entry["seeds"], *task.seeds})
        if task.method not in entry["learner"]:
            entry["learner"][task.method] = build_agent(task.cfg, task.method, 0).learner.config()
    (out / "parameters.json").write_text(json.dumps(seen, indent=1, default=_jsonable) + "\n")


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)
