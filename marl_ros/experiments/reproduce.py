"""`marl-ros reproduce`: the paper's experiments with many seeds, from one config file.

    marl-ros reproduce --out docs/results --seeds 20 --jobs 2
    marl-ros reproduce --out /tmp/quick --quick            # the same pipeline at toy size
    marl-ros reproduce --out results --only fig1b          # one figure (same seeds: same CSV)
    marl-ros reproduce --out results --ray-address auto    # runs on a Ray cluster

Runs Fig. 1(a) GridWorld/LSPI, 1(b) PST/GTD, 1(c) helicopter/GTD (every method of paper.yaml on
the same seeds), records the helicopter positions visited in 1(c)'s training (Fig. 2), the sum of
|Omega| over learning in all three (Fig. 3), and a lambda2 x step-size sensitivity sweep. Every
hyper-parameter comes from `marl_ros/configs/paper.yaml` (or `--config FILE`). Each run is one
`marl_ros.experiments.experiment.run_seed` (its training, seeding and greedy evaluation
protocol); the runs
are spread over `--jobs` processes, longest first, or over a Ray cluster with `--ray-address`.

Writes to `--out`: per figure the CSV behind it and a PNG (mean with a 95 % confidence band),
sweep.csv / sweep_cells.csv / sweep.png, parameters.json (the resolved parameters of every run),
run.json (command, wall time, versions) and results.md, whose every number is computed from the
CSVs (`write_results` can be re-run on a results directory alone).
"""

from __future__ import annotations

import argparse
import copy
import csv
import importlib.resources
import io
import json
import math
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from marl_ros.core.learners import METHODS
from marl_ros.experiments import stats
from marl_ros.experiments.experiment import (
    BATCH_SEEDS,
    DOMAIN_NAMES,
    MIN_BATCH_SEEDS,
    build_agent,
    check_run_config,
    curves_csv_text,
    merge,
    package_versions,
    run_seed_group,
)
from marl_ros.experiments.plots import METHOD_LABELS, plot_band, pyplot, read_curves, save_figure
from marl_ros.experiments.seed_batch import batchable

FIGURES = ("fig1a", "fig1b", "fig1c")
PARTS = (*FIGURES, "fig2", "fig3", "sweep")
FIGURE_FILES = {"fig1a": "fig1a_gridworld_lspi", "fig1b": "fig1b_pst_gtd",
                "fig1c": "fig1c_helicopter_gtd"}
POSITIONS_CSV = "fig2_helicopter_positions.csv"
OMEGA_CSV = "fig3_omega_abs_sum.csv"
SWEEP_CSV = "sweep.csv"
SWEEP_CELLS_CSV = "sweep_cells.csv"
POSITION_COLUMNS = ("method", "seed", "step", "xerr", "yerr", "zerr")
OMEGA_COLUMNS = ("figure", "domain", "algo", "method", "seed", "step", "omega_abs_sum")
SWEEP_COLUMNS = ("domain", "algo", "step_param", "step_value", "lambda2", "method", "seed",
                 "final_return", "curve_mean")
CELL_COLUMNS = ("domain", "step_param", "step_value", "lambda2", "n_seeds",
                "final_diff", "final_diff_ci95", "final_p_ttest",
                "curve_diff", "curve_diff_ci95", "curve_p_ttest", "curve_p_wilcoxon", "verdict")
# Rough seconds per training step (one core, one seed), to start the longest tasks first, and
# how much faster a seed-step is in a seed batch.
STEP_COST = {"gridworld": 6e-4, "pst": 1.2e-4, "helicopter": 1.0e-4}
BATCH_SPEEDUP = 2.0


# ----- configuration -----------------------------------------------------------------------------


def load_paper(path: str | Path | None = None, quick: bool = False) -> dict[str, Any]:
    """paper.yaml (the shipped one unless `path`), with its `quick` section merged in when
    `quick`; ValueError naming the problem if it is malformed."""
    if path is None:
        text = (importlib.resources.files("marl_ros") / "configs" / "paper.yaml").read_text()
    else:
        text = Path(path).read_text()
    paper = yaml.safe_load(text)
    if not isinstance(paper, dict) or not isinstance(paper.get("figures"), dict):
        raise ValueError("the paper config must be a mapping with a 'figures' mapping")
    quick_part = paper.pop("quick", None) or {}
    if quick:
        paper = merge(paper, quick_part)
    for fig in FIGURES:
        if fig not in paper["figures"]:
            raise ValueError(f"the paper config has no figure {fig!r}")
    for method in paper.get("methods", []):
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r} in the paper config")
    return paper


def figure_config(paper: Mapping[str, Any], fig: str, seeds: int | None = None,
                  **changes: Any) -> dict[str, Any]:
    """The flat run configuration (`marl_ros.experiments.experiment.run_seed`'s) of figure
    `fig`, taken
    from paper.yaml alone; `changes` may replace `run` or `hyper` entries (the sweep's)."""
    spec = paper["figures"][fig]
    if spec.get("domain") not in DOMAIN_NAMES:
        raise ValueError(f"figure {fig!r}: unknown domain {spec.get('domain')!r}")
    run = merge(spec.get("run") or {}, changes.get("run") or {})
    cfg = {
        "domain": spec["domain"],
        "domain_params": dict(spec.get("domain_params") or {}),
        "features": dict(spec.get("features") or {}),
        "algo": spec["algo"],
        "hyper": merge(spec.get("hyper") or {}, changes.get("hyper") or {}),
        "steps": run.get("steps"),
        "eval_every": run.get("eval_every"),
        "eval_episodes": run.get("eval_episodes"),
        "eval_max_steps": run.get("eval_max_steps"),
        "seeds": int(seeds if seeds is not None else paper.get("seeds", 1)),
    }
    try:
        check_run_config(cfg)
    except ValueError as err:
        raise ValueError(f"figure {fig!r}: {err}") from None
    return cfg


# ----- the runs ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Task:
    """Training runs of one method and configuration for some seeds: `group` is a figure name or
    a sweep cell id. The seeds of a `gtd` task run as one seed batch
    (`marl_ros.experiments.seed_batch`,
    the same numbers as one run per seed); other learners run one seed after another."""

    group: str
    cfg: dict[str, Any]
    method: str
    seeds: tuple[int, ...]
    record_every: int = 0  # > 0: record positions (first 3 state entries) every so many steps

    def key(self, seed: int) -> tuple[str, str, int]:
        return (self.group, self.method, seed)

    @property
    def cost(self) -> float:
        base = STEP_COST.get(self.cfg["domain"], 1e-4) * int(self.cfg["steps"])
        batched = (BATCH_SPEEDUP if batchable(self.cfg) and len(self.seeds) >= MIN_BATCH_SEEDS
                   else 1.0)
        return base * (1.6 if self.method == "mar" else 1.0) * len(self.seeds) / batched


def run_task(task: Task) -> dict[int, dict[str, Any]]:
    """Run one task (in whichever process or Ray worker): per seed its curve records,
    positions and stats."""
    from threadpoolctl import threadpool_limits

    positions: dict[int, list[tuple[int, float, float, float]]] = {s: [] for s in task.seeds}
    every = task.record_every

    def on_step(k: int, step: int, result: Any) -> None:
        if step % every == 0:
            s = result.state
            positions[task.seeds[k]].append((step, float(s[0]), float(s[1]), float(s[2])))

    with threadpool_limits(1, user_api="blas"):  # small matrices: threads only fight
        runs = run_seed_group(task.cfg, task.method, task.seeds,
                              on_step=on_step if every > 0 else None)
    return {run.seed: {"records": run.records, "positions": positions[run.seed],
                       "stats": run.stats} for run in runs}


def seed_chunks(seeds: int, size: int) -> list[tuple[int, ...]]:
    """Seeds 0..seeds-1 in consecutive chunks of at most `size`."""
    return [tuple(range(start, min(start + size, seeds))) for start in range(0, seeds, size)]


def sweep_cells(paper: Mapping[str, Any]) -> list[dict[str, Any]]:
    """One entry per (domain, step value, lambda2) of the sweep, with its run configuration."""
    sweep = paper.get("sweep") or {}
    cells = []
    for domain, spec in (sweep.get("domains") or {}).items():
        fig = spec["figure"]
        param = spec["step_param"]
        for step_value in spec["step_values"]:
            for lam in spec["lambda2"]:
                cfg = figure_config(paper, fig, seeds=int(sweep.get("seeds", 1)),
                                    run=spec.get("run") or {},
                                    hyper={param: step_value, "lambda2": lam})
                if cfg["domain"] != domain:
                    raise ValueError(f"sweep domain {domain!r} names figure {fig!r} of "
                                     f"domain {cfg['domain']!r}")
                cells.append({"id": f"sweep:{domain}:{param}={step_value!r}:lambda2={lam!r}",
                              "domain": domain, "step_param": param,
                              "step_value": step_value, "lambda2": lam, "cfg": cfg})
    return cells


def plan(paper: Mapping[str, Any], parts: Sequence[str],
         batch_seeds: int = BATCH_SEEDS) -> list[Task]:
    """Every run the selected parts need (Fig. 2 and 3 come from the Fig. 1 runs), the seeds of
    one method and configuration grouped `batch_seeds` at a time."""
    if isinstance(batch_seeds, bool) or not isinstance(batch_seeds, int) or batch_seeds < 1:
        raise ValueError(f"--batch-seeds must be a positive integer, got {batch_seeds!r}")
    parts = set(parts)
    figs = {f for f in FIGURES if f in parts}
    if "fig2" in parts:
        figs.add(paper.get("fig2", {}).get("source", "fig1c"))
    if "fig3" in parts:
        figs.update(FIGURES)
    fig2 = paper.get("fig2") or {}
    tasks = []
    for fig in FIGURES:
        if fig not in figs:
            continue
        cfg = figure_config(paper, fig)
        for method in paper["methods"]:
            record = (int(fig2.get("record_every", 100)) if "fig2" in parts
                      and fig == fig2.get("source", "fig1c")
                      and method in fig2.get("methods", paper["methods"]) else 0)
            for chunk in seed_chunks(cfg["seeds"], batch_seeds):
                tasks.append(Task(fig, cfg, method, chunk, record))
    if "sweep" in parts:
        for cell in sweep_cells(paper):
            for method in paper["sweep"].get("methods", ["mar", "independent"]):
                for chunk in seed_chunks(cell["cfg"]["seeds"], batch_seeds):
                    tasks.append(Task(cell["id"], cell["cfg"], method, chunk))
    for task in tasks:
        build_agent(task.cfg, task.method, 0)  # bad parameters fail here, before any run
    return tasks


def execute(
    tasks: Sequence[Task],
    jobs: int = 1,
    ray_address: str | None = None,
    progress: Callable[[int, int, Task, float], None] | None = None,
) -> dict[tuple[str, str, int], dict[str, Any]]:
    """Run every task (longest first) in this process (jobs 1), in `jobs` processes, or on a
    Ray cluster; the outcome does not depend on how."""
    order = sorted(tasks, key=lambda t: -t.cost)
    n_runs = sum(len(t.seeds) for t in tasks)
    results: dict[tuple[str, str, int], dict[str, Any]] = {}
    started = time.perf_counter()

    def done(task: Task, out: dict[int, dict[str, Any]]) -> None:
        for seed, outcome in out.items():
            results[task.key(seed)] = outcome
        if progress is not None:
            progress(len(results), n_runs, task, time.perf_counter() - started)

    if ray_address is not None:
        _execute_ray(order, ray_address, done)
    elif jobs <= 1:
        for task in order:
            done(task, run_task(task))
    else:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
            futures = {pool.submit(run_task, t): t for t in order}
            pending = set(futures)
            try:
                while pending:
                    finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        done(futures[fut], fut.result())
            except BaseException:
                for fut in pending:
                    fut.cancel()
                raise
    return results


def _execute_ray(order: Sequence[Task], address: str,
                 done: Callable[[Task, dict[str, Any]], None]) -> None:
    from marl_ros.errors import UserError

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
        remote = ray.remote(num_cpus=1)(run_task)
        refs = {remote.remote(t): t for t in order}
        pending = list(refs)
        while pending:
            finished, pending = ray.wait(pending, num_returns=1)
            for ref in finished:
                done(refs[ref], ray.get(ref))
    finally:
        if started_here:
            ray.shutdown()


# ----- writing the CSVs --------------------------------------------------------------------------


def _csv_text(columns: Sequence[str], rows: Iterable[Mapping[str, Any]]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for r in rows:
        writer.writerow([repr(r[c]) if isinstance(r[c], float) else r[c] for c in columns])
    return buf.getvalue()


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def write_csvs(paper: Mapping[str, Any], parts: Sequence[str], tasks: Sequence[Task],
               results: Mapping[tuple[str, str, int], dict[str, Any]], out: Path) -> None:
    """The CSV behind every selected figure, rows in a fixed order (methods as in paper.yaml,
    then seeds, then steps): the same seeds give the same bytes."""
    parts = set(parts)
    methods = list(paper["methods"])
    for fig in FIGURES:
        if fig not in parts:
            continue
        seeds = range(figure_config(paper, fig)["seeds"])
        records = [r for m in methods for s in seeds for r in results[(fig, m, s)]["records"]]
        (out / f"{FIGURE_FILES[fig]}.csv").write_text(curves_csv_text(records))
    if "fig2" in parts:
        fig2 = paper.get("fig2") or {}
        source = fig2.get("source", "fig1c")
        rows = []
        for m in fig2.get("methods", methods):
            for s in range(figure_config(paper, source)["seeds"]):
                for step, x, y, z in results[(source, m, s)]["positions"]:
                    rows.append({"method": m, "seed": s, "step": step,
                                 "xerr": x, "yerr": y, "zerr": z})
        (out / POSITIONS_CSV).write_text(_csv_text(POSITION_COLUMNS, rows))
    if "fig3" in parts:
        rows = []
        for fig in FIGURES:
            for m in methods:
                for s in range(figure_config(paper, fig)["seeds"]):
                    for r in results[(fig, m, s)]["records"]:
                        rows.append({"figure": fig, **{c: r[c] for c in OMEGA_COLUMNS[1:]}})
        (out / OMEGA_CSV).write_text(_csv_text(OMEGA_COLUMNS, rows))
    if "sweep" in parts:
        rows = []
        for cell in sweep_cells(paper):
            for m in paper["sweep"].get("methods", ["mar", "independent"]):
                for s in range(cell["cfg"]["seeds"]):
                    returns = [r["eval_return"] for r in results[(cell["id"], m, s)]["records"]]
                    rows.append({"domain": cell["domain"], "algo": cell["cfg"]["algo"],
                                 "step_param": cell["step_param"],
                                 "step_value": cell["step_value"], "lambda2": cell["lambda2"],
                                 "method": m, "seed": s, "final_return": float(returns[-1]),
                                 "curve_mean": float(np.mean(returns))})
        (out / SWEEP_CSV).write_text(_csv_text(SWEEP_COLUMNS, rows))


def write_parameters(paper: Mapping[str, Any], tasks: Sequence[Task], out: Path) -> None:
    """parameters.json: per figure and sweep cell, the run configuration and every learner
    parameter as the learner resolved it (defaults included)."""
    seen: dict[str, Any] = {}
    for task in tasks:
        entry = seen.setdefault(task.group, {"run": task.cfg, "learner": {}})
        if task.method not in entry["learner"]:
            entry["learner"][task.method] = build_agent(task.cfg, task.method, 0).learner.config()
    (out / "parameters.json").write_text(json.dumps(seen, indent=1, default=_jsonable) + "\n")


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


# ----- figures -----------------------------------------------------------------------------------


def _xlabel(algo: str) -> str:
    return "samples collected" if algo in ("lspi", "lstdq") else "training steps"


def plot_figures(paper: Mapping[str, Any], parts: Sequence[str], out: Path) -> None:
    """The PNGs, drawn from the CSVs in `out` (mean and 95 % band over seeds per method)."""
    plt = pyplot()
    parts = set(parts)
    figs = [f for f in FIGURES if f in parts]
    for fig in figs:
        rows = read_curves(out / f"{FIGURE_FILES[fig]}.csv")
        f, ax = plt.subplots(figsize=(6.4, 4.2))
        plot_band(ax, rows, "eval_return")
        ax.set_xlabel(_xlabel(paper["figures"][fig]["algo"]))
        ax.set_ylabel("mean greedy return per episode")
        ax.set_title(paper["figures"][fig].get("title", fig), fontsize="medium")
        save_figure(f, out / f"{FIGURE_FILES[fig]}.png")
    if len(figs) == len(FIGURES):  # the paper's Fig. 1: three panels side by side
        f, axes = plt.subplots(1, 3, figsize=(16, 4.4))
        for ax, fig, letter in zip(axes, FIGURES, "abc", strict=True):
            plot_band(ax, read_curves(out / f"{FIGURE_FILES[fig]}.csv"), "eval_return")
            ax.set_xlabel(_xlabel(paper["figures"][fig]["algo"]))
            ax.set_ylabel("mean greedy return")
            ax.set_title(f"({letter}) {paper['figures'][fig]['domain']} / "
                         f"{paper['figures'][fig]['algo']}", fontsize="medium")
        save_figure(f, out / "fig1.png")
    if "fig2" in parts:
        _plot_positions(paper, out)
    if "fig3" in parts:
        rows = _read_csv(out / OMEGA_CSV)
        f, axes = plt.subplots(1, 3, figsize=(16, 4.4))
        for ax, fig, letter in zip(axes, FIGURES, "abc", strict=True):
            sub = [r for r in rows if r["figure"] == fig]
            plot_band(ax, sub, "omega_abs_sum")
            ax.set_xlabel(_xlabel(paper["figures"][fig]["algo"]))
            ax.set_ylabel("sum of |Omega| entries")
            ax.set_title(f"({letter}) {paper['figures'][fig]['domain']}", fontsize="medium")
        save_figure(f, out / "fig3_omega_abs_sum.png")
    if "sweep" in parts:
        _plot_sweep(out)


def _plot_positions(paper: Mapping[str, Any], out: Path) -> None:
    plt = pyplot()
    rows = _read_csv(out / POSITIONS_CSV)
    methods = list(dict.fromkeys(r["method"] for r in rows))
    f = plt.figure(figsize=(6.0 * max(1, len(methods)), 5.4))
    steps_all = [int(r["step"]) for r in rows] or [1]
    for k, method in enumerate(methods):
        ax = f.add_subplot(1, len(methods), k + 1, projection="3d")
        sub = [r for r in rows if r["method"] == method]
        xyz = np.array([[float(r["xerr"]), float(r["yerr"]), float(r["zerr"])] for r in sub])
        steps = np.array([int(r["step"]) for r in sub])
        sc = ax.scatter(xyz[:, 0], xyz[:, 1], xyz[:, 2], c=steps, s=2, alpha=0.5,
                        cmap="viridis", vmin=0, vmax=max(steps_all))
        ax.set_xlabel("x error (m)")
        ax.set_ylabel("y error (m)")
        ax.set_zlabel("z error (m)")
        n_seeds = len({r["seed"] for r in sub})
        ax.set_title(f"{METHOD_LABELS.get(method, method)}\n{len(sub)} positions, "
                     f"{n_seeds} seeds", fontsize="medium")
    f.colorbar(sc, ax=f.axes, shrink=0.6, label="training step")
    f.suptitle("Fig. 2: helicopter positions visited during training", fontsize="medium")
    f.savefig(out / "fig2_helicopter_positions.png", dpi=110, metadata={"Software": None})
    plt.close(f)


def _plot_sweep(out: Path) -> None:
    plt = pyplot()
    cells = _read_csv(out / SWEEP_CELLS_CSV)
    domains = list(dict.fromkeys(c["domain"] for c in cells))
    f, axes = plt.subplots(1, len(domains), figsize=(5.6 * len(domains), 4.4), squeeze=False)
    for ax, domain in zip(axes[0], domains, strict=True):
        sub = [c for c in cells if c["domain"] == domain]
        lams = sorted({float(c["lambda2"]) for c in sub})
        steps = sorted({float(c["step_value"]) for c in sub})
        grid = np.full((len(steps), len(lams)), np.nan)
        for c in sub:
            i, j = steps.index(float(c["step_value"])), lams.index(float(c["lambda2"]))
            grid[i, j] = float(c["curve_diff"])
            mark = {"helps": "+", "hurts": "-"}.get(c["verdict"], "")
            ax.text(j, i, f"{float(c['curve_diff']):.3g}{mark}", ha="center", va="center",
                    fontsize="x-small")
        vmax = float(np.nanmax(np.abs(grid))) or 1.0
        im = ax.imshow(grid, cmap="RdBu", vmin=-vmax, vmax=vmax, origin="lower", aspect="auto")
        ax.set_xticks(range(len(lams)), [f"{v:g}" for v in lams])
        ax.set_yticks(range(len(steps)), [f"{v:g}" for v in steps])
        ax.set_xlabel("lambda2")
        ax.set_ylabel(sub[0]["step_param"])
        ax.set_title(f"{domain}: mar - independent, curve mean return\n"
                     "(+ / -: 95 % CI excludes 0)", fontsize="medium")
        f.colorbar(im, ax=ax, shrink=0.8)
    save_figure(f, out / "sweep.png")


# ----- results.md, from the CSVs -----------------------------------------------------------------


def fmt(x: float | int | None) -> str:
    """How results.md prints a number (the test formats its recomputed numbers the same way)."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    if isinstance(x, int):
        return str(x)
    return f"{x:.4g}"


def fmt_p(p: float) -> str:
    return f"{p:.2g}" if p >= 1e-4 else f"{p:.1e}"


def curves_by_method(rows: Sequence[Mapping[str, Any]], value: str = "eval_return"
                     ) -> tuple[list[int], dict[str, np.ndarray], list[int]]:
    """(steps, {method: seeds x steps array}, seeds) from curve rows; every method must have
    the same seeds and steps (paired)."""
    steps = sorted({int(r["step"]) for r in rows})
    seeds = sorted({int(r["seed"]) for r in rows})
    methods = list(dict.fromkeys(str(r["method"]) for r in rows))
    out = {m: np.full((len(seeds), len(steps)), np.nan) for m in methods}
    for r in rows:
        out[str(r["method"])][seeds.index(int(r["seed"])), steps.index(int(r["step"]))] = \
            float(r[value])
    for m, a in out.items():
        if np.isnan(a).any():
            raise ValueError(f"curves of {m!r} do not cover every seed and step")
    return steps, out, seeds


def _analyse_figure(rows: Sequence[Mapping[str, Any]], st: Mapping[str, Any]
                    ) -> dict[str, Any]:
    steps, curves, seeds = curves_by_method(rows)
    f = float(st.get("fraction", 0.9))
    methods = {}
    for m, a in curves.items():
        mean_curve = a.mean(axis=0)
        methods[m] = {
            "final": stats.mean_ci(a[:, -1]), "curve": stats.mean_ci(a.mean(axis=1)),
            "initial": float(mean_curve[0]), "end": float(mean_curve[-1]),
            "steps_to_fraction": stats.steps_to_fraction(steps, mean_curve, f),
        }
    comparisons = {}
    if "mar" in curves:
        for other in curves:
            if other == "mar":
                continue
            comparisons[other] = {
                "final": stats.paired_tests(curves["mar"][:, -1], curves[other][:, -1]),
                "curve": stats.paired_tests(curves["mar"].mean(axis=1),
                                            curves[other].mean(axis=1)),
                "own": stats.speedup_bootstrap(
                    steps, curves, "mar", other, f, st.get("bootstrap_resamples", 2000),
                    st.get("bootstrap_seed", 0)),
                "common": stats.speedup_bootstrap(
                    steps, curves, "mar", other, f, st.get("bootstrap_resamples", 2000),
                    st.get("bootstrap_seed", 0), common=True),
            }
    return {"steps": steps, "seeds": seeds, "methods": methods, "comparisons": comparisons}


def analyse_sweep(out: Path) -> list[dict[str, Any]]:
    """sweep_cells.csv from sweep.csv: per cell the paired mar - independent difference of the
    final return and of the curve mean (95 % CI, p-values) and a verdict on the curve mean:
    helps / hurts when its CI excludes 0, else no difference."""
    rows = _read_csv(out / SWEEP_CSV)
    cells: dict[tuple[str, str, str], dict[str, dict[int, dict[str, float]]]] = {}
    params: dict[tuple[str, str, str], str] = {}
    for r in rows:
        key = (r["domain"], r["step_value"], r["lambda2"])
        params[key] = r["step_param"]
        cells.setdefault(key, {}).setdefault(r["method"], {})[int(r["seed"])] = {
            "final": float(r["final_return"]), "curve": float(r["curve_mean"])}
    out_rows = []
    for key, by_method in cells.items():
        seeds = sorted(by_method["mar"])
        mar, ind = by_method["mar"], by_method["independent"]
        fin = stats.paired_tests([mar[s]["final"] for s in seeds], [ind[s]["final"] for s in seeds])
        cur = stats.paired_tests([mar[s]["curve"] for s in seeds], [ind[s]["curve"] for s in seeds])
        lo, hi = cur["mean_diff"] - cur["ci95"], cur["mean_diff"] + cur["ci95"]
        verdict = "helps" if lo > 0 else "hurts" if hi < 0 else "no difference"
        out_rows.append({
            "domain": key[0], "step_param": params[key], "step_value": key[1],
            "lambda2": key[2], "n_seeds": len(seeds),
            "final_diff": fin["mean_diff"], "final_diff_ci95": fin["ci95"],
            "final_p_ttest": fin["p_ttest"], "curve_diff": cur["mean_diff"],
            "curve_diff_ci95": cur["ci95"], "curve_p_ttest": cur["p_ttest"],
            "curve_p_wilcoxon": cur["p_wilcoxon"], "verdict": verdict,
        })
    (out / SWEEP_CELLS_CSV).write_text(_csv_text(CELL_COLUMNS, out_rows))
    return out_rows


def _position_summary(out: Path, total_steps: int) -> list[tuple[str, Any, Any]]:
    """Per method: mean distance from the origin over the first and the last 10 % of training
    (per seed, then mean and CI over seeds)."""
    rows = _read_csv(out / POSITIONS_CSV)
    by: dict[str, dict[int, list[tuple[int, float]]]] = {}
    for r in rows:
        d = math.sqrt(float(r["xerr"]) ** 2 + float(r["yerr"]) ** 2 + float(r["zerr"]) ** 2)
        by.setdefault(r["method"], {}).setdefault(int(r["seed"]), []).append((int(r["step"]), d))
    summary = []
    for method, seeds in by.items():
        early, late = [], []
        for pts in seeds.values():
            e = [d for s, d in pts if s <= 0.1 * total_steps]
            lt = [d for s, d in pts if s > 0.9 * total_steps]
            if e and lt:
                early.append(float(np.mean(e)))
                late.append(float(np.mean(lt)))
        summary.append((method, stats.mean_ci(early), stats.mean_ci(late)))
    return summary


def write_results(out: str | Path, paper: Mapping[str, Any] | None = None) -> Path:
    """results.md (and sweep_cells.csv) from the CSVs and run.json in `out`."""
    out = Path(out)
    run_info = json.loads((out / "run.json").read_text())
    if paper is None:
        paper = load_paper(out / "paper.yaml", quick=bool(run_info.get("quick")))
        paper["seeds"] = int(run_info["seeds"])
    st = paper.get("statistics") or {}
    f = float(st.get("fraction", 0.9))
    parts = run_info["parts"]
    analyses = {fig: _analyse_figure(read_curves(out / f"{FIGURE_FILES[fig]}.csv"), st)
                for fig in FIGURES if fig in parts}
    train_s = sum((run_info.get("train_time_s") or {}).values())
    lines = ["# Results: the paper's experiments with many seeds", ""]
    lines += [
        f"Command: `{run_info['command']}`", "",
        f"Wall time: {run_info['wall_time_s'] / 60:.1f} min ({run_info['wall_time_s']:.0f} s) "
        f"for {run_info['runs']} training runs on {run_info['backend']}; host: "
        f"{run_info['host']}"
        + (f"; gtd seeds run {run_info['batch_seeds']} at a time as one seed batch "
           "(`marl_ros.experiments.seed_batch`, the same numbers as one seed at a time)"
           if run_info.get("batch_seeds", 1) > 1 else "")
        + (f"; the figures' training, one task after another, would take {train_s / 60:.1f} "
           "min (sum of the tasks' wall times)" if train_s else "") + ".", "",
        "Configuration: `marl_ros/configs/paper.yaml` (inside the package, so an installed "
        "`marl-ros` finds it; copied here as `paper.yaml`"
        + (", with its `quick` section applied" if run_info.get("quick") else "")
        + "). The resolved parameters of every run, learner defaults included, are in "
        "`parameters.json`.", "",
        "Versions: " + ", ".join(f"{k} {v}" for k, v in run_info["versions"].items()) + ".", "",
        "## Definitions", "",
        "- Curves: greedy evaluation (epsilon 0, no learning) on a separately seeded copy of the "
        "domain every `eval_every` training steps (LSPI: samples), mean global return over "
        "`eval_episodes` episodes; mean over seeds with a 95 % Student-t band.",
        "- Final return: a seed's return at the last evaluation point; curve mean: the mean of a "
        "seed's returns over all evaluation points (normalised area under the curve).",
        f"- Steps to {f:.0%}: on the mean curve over seeds, the first evaluation step at which "
        f"the curve is at least R_0 + {f:g} (R_end - R_0), i.e. {f:.0%} of the way from the "
        "initial (step 0) to the final return; this reads the same for negative returns. n/a "
        "when the curve does not end above its start (or is there at step 0).",
        "- Speed-up: steps(independent) / steps(mar) (> 1: mar is faster), with a 95 % "
        "percentile interval from resampling seeds (paired). 'Own': each method's own way "
        f"from initial to final; 'common': one level for both, {f:.0%} of the way from the "
        "initial return to the worse of the two final returns.",
        "- Paired tests over the same seeds: mean difference mar - other with its 95 % CI, "
        "paired t-test and Wilcoxon signed-rank p-values (two-sided).", "",
    ]
    if analyses:
        lines += ["## Summary: mar (learned Omega) vs independent (Omega = I/N)", "",
                  "| figure | mar final | independent final | mar - independent, final | "
                  "p (t / Wilcoxon) | mar - independent, curve mean | p (t / Wilcoxon) | "
                  f"speed-up to {f:.0%}, own (95% CI) | speed-up, common (95% CI) |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for fig, a in analyses.items():
            if "independent" not in a["comparisons"] or "mar" not in a["methods"]:
                continue
            c = a["comparisons"]["independent"]
            mf, inf = a["methods"]["mar"]["final"], a["methods"]["independent"]["final"]
            speed = []
            for q in ("own", "common"):
                sp = c[q]
                speed.append(fmt(sp["ratio"]) + (f" [{fmt(sp['ratio_lo'])}, "
                                                 f"{fmt(sp['ratio_hi'])}]"
                                                 if sp["ratio_lo"] is not None else ""))
            lines.append(
                f"| {fig} {paper['figures'][fig]['domain']}/{paper['figures'][fig]['algo']} | "
                f"{fmt(mf[0])} +- {fmt(mf[1])} | {fmt(inf[0])} +- {fmt(inf[1])} | "
                f"{fmt(c['final']['mean_diff'])} +- {fmt(c['final']['ci95'])} | "
                f"{fmt_p(c['final']['p_ttest'])} / {fmt_p(c['final']['p_wilcoxon'])} | "
                f"{fmt(c['curve']['mean_diff'])} +- {fmt(c['curve']['ci95'])} | "
                f"{fmt_p(c['curve']['p_ttest'])} / {fmt_p(c['curve']['p_wilcoxon'])} | "
                f"{speed[0]} | {speed[1]} |")
        lines.append("")
    for fig in FIGURES:
        if fig not in parts:
            continue
        spec = paper["figures"][fig]
        a = analyses[fig]
        lines += [f"## {spec.get('title', fig)}", "",
                  f"![{fig}]({FIGURE_FILES[fig]}.png)", "",
                  f"{len(a['seeds'])} seeds, {a['steps'][-1]} {_xlabel(spec['algo'])}; CSV: "
                  f"`{FIGURE_FILES[fig]}.csv`.", "",
                  f"| method | final return (mean +- 95% CI) | curve mean (+- 95% CI) | "
                  f"initial | final (mean curve) | steps to {f:.0%} |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for m, s in a["methods"].items():
            lines.append(
                f"| {m} | {fmt(s['final'][0])} +- {fmt(s['final'][1])} | "
                f"{fmt(s['curve'][0])} +- {fmt(s['curve'][1])} | {fmt(s['initial'])} | "
                f"{fmt(s['end'])} | {fmt(s['steps_to_fraction'])} |")
        lines += ["", "| comparison | quantity | mar - other (+- 95% CI) | p (paired t) | "
                  "p (Wilcoxon) |", "| --- | --- | --- | --- | --- |"]
        for other, c in a["comparisons"].items():
            for q, name in (("final", "final return"), ("curve", "curve mean")):
                t = c[q]
                lines.append(f"| mar vs {other} | {name} | {fmt(t['mean_diff'])} +- "
                             f"{fmt(t['ci95'])} | {fmt_p(t['p_ttest'])} | "
                             f"{fmt_p(t['p_wilcoxon'])} |")
        lines += ["", "| comparison | level | steps mar | steps other | speed-up (95% CI) |",
                  "| --- | --- | --- | --- | --- |"]
        for other, c in a["comparisons"].items():
            for q in ("own", "common"):
                sp = c[q]
                ci = (f" [{fmt(sp['ratio_lo'])}, {fmt(sp['ratio_hi'])}]"
                      if sp["ratio_lo"] is not None else "")
                lines.append(f"| mar vs {other} | {q} | {fmt(sp['steps_fast'])} | "
                             f"{fmt(sp['steps_slow'])} | {fmt(sp['ratio'])}{ci} |")
        lines.append("")
    if "fig2" in parts:
        source = (paper.get("fig2") or {}).get("source", "fig1c")
        total = int(paper["figures"][source]["run"]["steps"])
        lines += ["## Fig. 2: helicopter positions visited", "",
                  "![fig2](fig2_helicopter_positions.png)", "",
                  f"Positions (xerr, yerr, zerr) every "
                  f"{(paper.get('fig2') or {}).get('record_every', 100)} training steps of "
                  f"{source}'s runs; CSV: `{POSITIONS_CSV}`. Mean distance from the origin per "
                  "seed, then mean +- 95% CI over seeds:", "",
                  "| method | first 10% of training (m) | last 10% of training (m) |",
                  "| --- | --- | --- |"]
        for method, early, late in _position_summary(out, total):
            lines.append(f"| {method} | {fmt(early[0])} +- {fmt(early[1])} | "
                         f"{fmt(late[0])} +- {fmt(late[1])} |")
        lines.append("")
    if "fig3" in parts:
        rows = _read_csv(out / OMEGA_CSV)
        lines += ["## Fig. 3: sum of |Omega| entries over learning", "",
                  "![fig3](fig3_omega_abs_sum.png)", "",
                  f"CSV: `{OMEGA_CSV}`. 1 means unrelated sub-actions (Omega = I/N); the maximum"
                  " is N (all sub-actions perfectly related). At the last evaluation point:", "",
                  "| figure | domain | method | sum abs(Omega) (mean +- 95% CI) |",
                  "| --- | --- | --- | --- |"]
        for fig in FIGURES:
            sub = [r for r in rows if r["figure"] == fig]
            steps, curves, _ = curves_by_method(sub, "omega_abs_sum")
            for m, arr in curves.items():
                mm, ci = stats.mean_ci(arr[:, -1])
                lines.append(f"| {fig} | {sub[0]['domain']} | {m} | {fmt(mm)} +- {fmt(ci)} |")
        lines.append("")
    if "sweep" in parts:
        cells = analyse_sweep(out)
        sw = paper.get("sweep") or {}
        lines += ["## Sensitivity sweep: lambda2 x step size", "", "![sweep](sweep.png)", "",
                  f"mar - independent, paired over {sw.get('seeds')} seeds per cell (shorter "
                  "runs than the figures: see `parameters.json`); the number is the difference "
                  "of the curve mean return +- 95% CI; 'helps' / 'hurts' when the CI excludes 0. "
                  f"CSVs: `{SWEEP_CSV}` (every run), `{SWEEP_CELLS_CSV}` (every cell).", ""]
        for domain in dict.fromkeys(c["domain"] for c in cells):
            sub = [c for c in cells if c["domain"] == domain]
            lams = sorted({c["lambda2"] for c in sub}, key=float)
            steps_v = sorted({c["step_value"] for c in sub}, key=float)
            spec = sw["domains"][domain]
            lines += [f"### {domain} ({paper['figures'][spec['figure']]['algo']}, "
                      f"{spec['run']['steps']} steps)", "",
                      f"| {sub[0]['step_param']} \\ lambda2 | " + " | ".join(lams) + " |",
                      "| --- |" + " --- |" * len(lams)]
            for sv in steps_v:
                cell_text = []
                for lam in lams:
                    c = next(x for x in sub if x["step_value"] == sv and x["lambda2"] == lam)
                    cell_text.append(f"{fmt(c['curve_diff'])} +- {fmt(c['curve_diff_ci95'])} "
                                     f"({c['verdict']})")
                lines.append(f"| {sv} | " + " | ".join(cell_text) + " |")
            counts = {v: sum(c["verdict"] == v for c in sub)
                      for v in ("helps", "hurts", "no difference")}
            lines += ["", f"Cells: {counts['helps']} helps, {counts['hurts']} hurts, "
                      f"{counts['no difference']} no difference (of {len(sub)}).", ""]
    path = out / "results.md"
    path.write_text("\n".join(lines).rstrip() + "\n")
    return path


# ----- the command -------------------------------------------------------------------------------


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
) -> Path:
    """Run the selected parts of the reproduction and write every output; returns results.md.
    ValueError for a bad configuration. `batch_seeds`: seeds of one method and configuration
    run together (gtd); the results do not depend on it. `report_only`: no training, only
    results.md, sweep_cells.csv and the PNGs again from the CSVs (and run.json, paper.yaml) in
    `out`."""
    if report_only:
        out = Path(out)
        if not (out / "run.json").is_file() or not (out / "paper.yaml").is_file():
            raise ValueError(f"{out} is not a results directory (no run.json / paper.yaml)")
        run_info = json.loads((out / "run.json").read_text())
        paper = load_paper(out / "paper.yaml", quick=bool(run_info.get("quick")))
        paper["seeds"] = int(run_info["seeds"])
        path = write_results(out, paper)
        plot_figures(paper, run_info["parts"], out)
        return path
    paper = load_paper(config, quick=quick)
    if seeds is not None:
        if seeds < 1:
            raise ValueError(f"--seeds must be >= 1, got {seeds}")
        paper["seeds"] = int(seeds)
    parts = list(PARTS) if not only else [p for p in PARTS if p in set(only)]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = plan(paper, parts, batch_seeds)
    bar = None
    if show_progress:
        from tqdm import tqdm

        bar = tqdm(total=sum(len(t.seeds) for t in tasks), unit="run", smoothing=0.1,
                   file=sys.stderr)

    def progress(k: int, n: int, task: Task, elapsed: float) -> None:
        if bar is not None:
            seeds = f"{task.seeds[0]}-{task.seeds[-1]}" if len(task.seeds) > 1 else task.seeds[0]
            bar.set_postfix_str(f"{task.group} {task.method} seeds {seeds}", refresh=False)
            bar.update(len(task.seeds))

    started = time.perf_counter()
    try:
        results = execute(tasks, jobs=jobs, ray_address=ray_address, progress=progress)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - started
    write_csvs(paper, parts, tasks, results, out)
    write_parameters(paper, tasks, out)
    source = (Path(config).read_text() if config is not None else
              (importlib.resources.files("marl_ros") / "configs" / "paper.yaml").read_text())
    (out / "paper.yaml").write_text(source)
    import os
    import platform

    run_info = {
        "command": command or "marl-ros reproduce", "quick": bool(quick), "parts": parts,
        "seeds": paper["seeds"], "runs": len(results), "wall_time_s": wall,
        "batch_seeds": batch_seeds,
        "backend": (f"Ray ({ray_address})" if ray_address is not None
                    else f"{jobs} local process{'es' if jobs > 1 else ''}"),
        "host": f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.system()}",
        "versions": {**package_versions(), **_ray_version(ray_address)},
        "train_time_s": {g: sum(r["stats"]["wall_time_s"] for k, r in results.items()
                                if k[0] == g) for g in dict.fromkeys(k[0] for k in results)
                         if not g.startswith("sweep:")},
    }
    (out / "run.json").write_text(json.dumps(run_info, indent=1) + "\n")
    paper_for_results = copy.deepcopy(paper)
    path = write_results(out, paper_for_results)
    plot_figures(paper, parts, out)
    return path


def _ray_version(address: str | None) -> dict[str, str]:
    if address is None:
        return {}
    from importlib import metadata

    return {"ray": metadata.version("ray")}


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "reproduce",
        help="run the paper's experiments (Fig. 1-3 and a sensitivity sweep) with many seeds",
        description=(__doc__ or "").split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--seeds", type=int, help="seeds per method for the figures (default: "
                   "paper.yaml's, 20)")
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
                   f"{BATCH_SEEDS}); "
                   "the results do not depend on it")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_command)


def run_command(args: argparse.Namespace) -> int:
    from marl_ros.errors import UserError

    if args.jobs < 1:
        raise UserError(f"--jobs must be >= 1, got {args.jobs}")
    if args.seeds is not None and args.seeds < 1:
        raise UserError(f"--seeds must be >= 1, got {args.seeds}")
    if args.batch_seeds < 1:
        raise UserError(f"--batch-seeds must be >= 1, got {args.batch_seeds}")
    if args.config and not Path(args.config).is_file():
        raise UserError(f"--config {args.config!r}: no such file")
    command = "marl-ros reproduce " + _argv_text(args)
    try:
        path = reproduce(args.out, args.seeds, args.quick, args.jobs, args.only,
                         args.ray_address, args.config, command, show_progress=not args.quiet,
                         report_only=args.report_only, batch_seeds=args.batch_seeds)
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
