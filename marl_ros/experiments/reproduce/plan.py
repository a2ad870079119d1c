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
FIG4 = "fig4"  # PST with more and more UAVs at one budget
PARTS = (*FIGURES, "fig2", "fig3", FIG4, "sweep")
FIGURE_FILES = {"fig1a": "fig1a_gridworld_lspi", "fig1b": "fig1b_pst_gtd",
                "fig1c": "fig1c_helicopter_gtd"}
FIG4_FILE = "fig4_pst_uavs"  # .csv (execution.FIG4_COLUMNS) and .png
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
    _check_methods(paper)
    start = paper.setdefault("seed_start", 0)
    if isinstance(start, bool) or not isinstance(start, int) or start < 0:
        raise ValueError(f"'seed_start' must be an integer >= 0, got {start!r}")
    return paper


def _check_methods(paper: Mapping[str, Any]) -> None:
    """ValueError naming the list unless every method list of the config names known methods
    (whatever `marl_ros.core.learners.METHODS` holds: a new method needs no change here)."""
    lists = {"methods": paper.get("methods", [])}
    for fig, spec in paper["figures"].items():
        if isinstance(spec, Mapping) and "methods" in spec:
            lists[f"figures.{fig}.methods"] = spec["methods"]
    for part in ("fig2", FIG4, "sweep"):
        if isinstance(paper.get(part), Mapping) and "methods" in paper[part]:
            lists[f"{part}.methods"] = paper[part]["methods"]
    for where, methods in lists.items():
        if not isinstance(methods, list) or not methods:
            raise ValueError(f"'{where}' in the paper config must be a list of methods, got "
                             f"{methods!r}")
        for method in methods:
            if method not in METHODS:
                raise ValueError(f"unknown method {method!r} in '{where}' of the paper config; "
                                 f"valid: {', '.join(METHODS)}")


def figure_methods(paper: Mapping[str, Any], fig: str) -> list[str]:
    """The methods figure `fig` compares: its own `methods` list, else the config's."""
    return list(paper["figures"][fig].get("methods", paper["methods"]))


def seed_list(paper: Mapping[str, Any], count: int) -> list[int]:
    """The seeds of a part that runs `count` seeds: seed_start .. seed_start + count - 1."""
    start = int(paper.get("seed_start", 0))
    return list(range(start, start + int(count)))


def figure_config(paper: Mapping[str, Any], fig: str, seeds: int | None = None,
                  method: str | None = None, **changes: Any) -> dict[str, Any]:
    """The flat run configuration (`marl_ros.experiments.runs.run_seed`'s) of figure `fig`,
    taken from paper.yaml alone: the figure's `hyper`, then for `method` its entry of the
    figure's `method_hyper` (the values the tuning protocol chose for that method), then
    `changes`, which may replace `run`, `hyper` or `domain_params` entries (the sweep's,
    Fig. 4's)."""
    spec = paper["figures"][fig]
    if spec.get("domain") not in DOMAIN_NAMES:
        raise ValueError(f"figure {fig!r}: unknown domain {spec.get('domain')!r}")
    per_method = spec.get("method_hyper") or {}
    if not isinstance(per_method, Mapping) or not set(per_method) <= set(METHODS):
        raise ValueError(f"figure {fig!r}: 'method_hyper' must map methods "
                         f"({', '.join(METHODS)}) to hyper-parameters")
    hyper = merge(spec.get("hyper") or {}, per_method.get(method) or {})
    run = merge(spec.get("run") or {}, changes.get("run") or {})
    cfg = {
        "domain": spec["domain"],
        "domain_params": merge(spec.get("domain_params") or {},
                               changes.get("domain_params") or {}),
        "features": dict(spec.get("features") or {}),
        "algo": spec["algo"],
        "hyper": merge(hyper, changes.get("hyper") or {}),
        "steps": run.get("steps"),
        "eval_every": run.get("eval_every"),
        "eval_episodes": run.get("eval_episodes"),
        "eval_max_steps": run.get("eval_max_steps"),
        "seeds": int(seeds if seeds is not None else paper.get("seeds", 1)),
        "numerics": run.get("numerics", paper.get("numerics")),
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


def seed_chunks(seeds: Sequence[int], size: int) -> list[tuple[int, ...]]:
    """`seeds` in consecutive chunks of at most `size`."""
    seeds = tuple(seeds)
    return [seeds[k:k + size] for k in range(0, len(seeds), size)]


def sweep_cells(paper: Mapping[str, Any], method: str | None = None) -> list[dict[str, Any]]:
    """One entry per (domain, step value, lambda2) of the sweep, with its run configuration
    (for `method`: with its figure's `method_hyper` under the sweep's values)."""
    sweep = paper.get("sweep") or {}
    cells = []
    for domain, spec in (sweep.get("domains") or {}).items():
        fig = spec["figure"]
        param = spec["step_param"]
        for step_value in spec["step_values"]:
            for lam in spec["lambda2"]:
                cfg = figure_config(paper, fig, seeds=int(sweep.get("seeds", 1)), method=method,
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


def _fig4_spec(paper: Mapping[str, Any]) -> Mapping[str, Any]:
    """paper.yaml's `fig4` mapping; ValueError when the config has none."""
    spec = paper.get(FIG4)
    if not isinstance(spec, Mapping):
        raise ValueError("the paper config has no 'fig4' mapping (n_uavs, seeds, run, methods)")
    return spec


def fig4_groups(paper: Mapping[str, Any], method: str | None = None) -> list[dict[str, Any]]:
    """One entry per number of UAVs of Fig. 4 (paper.yaml's `fig4`: `n_uavs`, `seeds`, `run`,
    `hyper` over those of its PST `figure`, default fig1b, and for `method` that figure's
    `method_hyper`): its id, n_uavs and run configuration."""
    spec = _fig4_spec(paper)
    fig = spec.get("figure", "fig1b")
    if fig not in paper["figures"]:
        raise ValueError(f"'fig4.figure' must name a figure of the paper config, got {fig!r}")
    n_list = spec.get("n_uavs")
    if (not isinstance(n_list, list) or not n_list or len(set(n_list)) != len(n_list)
            or any(isinstance(n, bool) or not isinstance(n, int) or n < 1 for n in n_list)):
        raise ValueError(f"'fig4.n_uavs' must be a list of distinct positive integers, got "
                         f"{n_list!r}")
    groups = []
    for n in n_list:
        try:
            cfg = figure_config(paper, fig, seeds=spec.get("seeds", paper.get("seeds", 1)),
                                method=method, run=spec.get("run") or {},
                                hyper=spec.get("hyper") or {},
                                domain_params={"n_uavs": n})
        except (TypeError, ValueError) as err:
            raise ValueError(f"fig4 (n_uavs {n}): {err}") from None
        if cfg["domain"] != "pst":
            raise ValueError(f"'fig4.figure' must be a PST figure; {fig!r} is "
                             f"{cfg['domain']!r}")
        groups.append({"id": f"{FIG4}:n_uavs={n}", "n_uavs": n, "cfg": cfg})
    return groups


def fig4_methods(paper: Mapping[str, Any]) -> list[str]:
    """The methods Fig. 4 compares: its own `methods`, else those of its figure."""
    spec = _fig4_spec(paper)
    return list(spec.get("methods") or figure_methods(paper, spec.get("figure", "fig1b")))


def selected_parts(paper: Mapping[str, Any], only: Sequence[str] | None = None) -> list[str]:
    """The parts to run, in PARTS order: those of `only` (--only), else all; without --only a
    config of before Fig. 4 (no `fig4` section) runs the rest. (`--only fig4` with such a
    config is refused while planning.)"""
    if only:
        return [p for p in PARTS if p in set(only)]
    return [p for p in PARTS if p != FIG4 or FIG4 in paper]


def plan(paper: Mapping[str, Any], parts: Sequence[str],
         batch_seeds: int = BATCH_SEEDS) -> list[Task]:
    """Every run the selected parts need (Fig. 2 and 3 come from the Fig. 1 runs), the seeds of
    one method and configuration grouped `batch_seeds` at a time."""
    from marl_ros.experiments.runs import build_agent

    if isinstance(batch_seeds, bool) or not isinstance(batch_seeds, int) or batch_seeds < 1:
        raise ValueError(f"--batch-seeds must be a positive integer, got {batch_seeds!r}")
    parts = set(parts)
    tasks = _figure_tasks(paper, parts, batch_seeds)
    groups = []  # (group, method, its run configuration)
    if FIG4 in parts:
        groups += [(g["id"], m, g["cfg"]) for m in fig4_methods(paper)
                   for g in fig4_groups(paper, m)]
    if "sweep" in parts:
        groups += [(c["id"], m, c["cfg"]) for m in sweep_methods(paper)
                   for c in sweep_cells(paper, m)]
    for group, method, cfg in groups:
        for chunk in seed_chunks(seed_list(paper, cfg["seeds"]), batch_seeds):
            tasks.append(Task(group, cfg, method, chunk))
    for task in tasks:
        build_agent(task.cfg, task.method, 0)  # bad parameters fail here, before any run
    return tasks


def _figure_tasks(paper: Mapping[str, Any], parts: set[str], batch_seeds: int) -> list[Task]:
    """The tasks of the Fig. 1 panels the parts need (Fig. 2 records positions in its
    source's runs, Fig. 3 needs all three)."""
    figs = {f for f in FIGURES if f in parts}
    fig2 = paper.get("fig2") or {}
    source = fig2.get("source", "fig1c")
    if "fig2" in parts:
        figs.add(source)
        missing = [m for m in fig2_methods(paper) if m not in figure_methods(paper, source)]
        if missing:
            raise ValueError(f"'fig2.methods' lists {', '.join(missing)}, which {source} does "
                             "not run")
    if "fig3" in parts:
        figs.update(FIGURES)
    tasks = []
    for fig in FIGURES:
        if fig not in figs:
            continue
        for method in figure_methods(paper, fig):
            cfg = figure_config(paper, fig, method=method)
            record = (int(fig2.get("record_every", 100)) if "fig2" in parts and fig == source
                      and method in fig2_methods(paper) else 0)
            for chunk in seed_chunks(seed_list(paper, cfg["seeds"]), batch_seeds):
                tasks.append(Task(fig, cfg, method, chunk, record))
    return tasks


def fig2_methods(paper: Mapping[str, Any]) -> list[str]:
    """The methods whose positions Fig. 2 shows: its own `methods`, else its source's."""
    fig2 = paper.get("fig2") or {}
    return list(fig2.get("methods") or figure_methods(paper, fig2.get("source", "fig1c")))
