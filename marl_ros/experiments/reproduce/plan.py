"""What the reproduction runs: the paper config (`marl_ros/configs/paper.yaml`), the run
configuration of each figure and sweep cell, the tasks (one method, one configuration, some seeds)
and the files the runs become."""

from __future__ import annotations

import importlib.resources
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from marl_ros.experiments.config import DOMAIN_NAMES, check_run_config, merge
from marl_ros.experiments.groups import BATCH_SEEDS, group_cost
from marl_ros.names import METHODS  # not the learners' module: `marl-ros --help` stays light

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
SWEEP_METHODS = ["mar", "independent"]  # compared in a sweep cell unless paper.yaml says


def paper_text(path: str | Path | None = None) -> str:
    """The text of the paper config: the shipped paper.yaml unless `path`."""
    if path is None:
        return (importlib.resources.files("marl_ros") / "configs" / "paper.yaml").read_text()
    return Path(path).read_text()


def load_paper(path: str | Path | None = None, quick: bool = False) -> dict[str, Any]:
    """paper.yaml (the shipped one unless `path`), with its `quick` section merged in when
    `quick`; ValueError naming the problem if it is malformed."""
    paper = yaml.safe_load(paper_text(path))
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
    """The flat run configuration (`marl_ros.experiments.runs.run_seed`'s) of figure `fig`,
    taken from paper.yaml alone; `changes` may replace `run` or `hyper` entries (the sweep's)."""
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


@dataclass(frozen=True)
class Task:
    """Training runs of one method and configuration for some seeds: `group` is a figure name or
    a sweep cell id. The seeds of a `gtd` task run as one seed batch
    (`marl_ros.experiments.seed_batch`, the same numbers as one run per seed); other learners
    run one seed after another."""

    group: str
    cfg: dict[str, Any]
    method: str
    seeds: tuple[int, ...]
    record_every: int = 0  # > 0: record positions (first 3 state entries) every so many steps

    def key(self, seed: int) -> tuple[str, str, int]:
        """The key of one seed's outcome: (group, method, seed)."""
        return (self.group, self.method, seed)

    @property
    def cost(self) -> float:
        """Rough seconds on one core (the longest tasks start first)."""
        return group_cost(self.cfg, self.method, len(self.seeds))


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


def sweep_methods(paper: Mapping[str, Any]) -> list[str]:
    """The methods each sweep cell compares."""
    return paper["sweep"].get("methods", SWEEP_METHODS)


def plan(paper: Mapping[str, Any], parts: Sequence[str],
         batch_seeds: int = BATCH_SEEDS) -> list[Task]:
    """Every run the selected parts need (Fig. 2 and 3 come from the Fig. 1 runs), the seeds of
    one method and configuration grouped `batch_seeds` at a time."""
    from marl_ros.experiments.runs import build_agent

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
            for method in sweep_methods(paper):
                for chunk in seed_chunks(cell["cfg"]["seeds"], batch_seeds):
                    tasks.append(Task(cell["id"], cell["cfg"], method, chunk))
    for task in tasks:
        build_agent(task.cfg, task.method, 0)  # bad parameters fail here, before any run
    return tasks
