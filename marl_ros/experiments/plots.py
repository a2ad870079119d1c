"""Figures of learning curves: mean and 95 % confidence band per method (the paper's Fig. 1) and
the sum of |Omega| entries over learning (Fig. 3). Used by `marl-ros experiment` and reusable by
anything holding curve rows (dicts with the `curves.csv` columns) or a `curves.csv` path.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from marl_ros.experiments.tables import read_csv

#: reached_cap: the fraction of the evaluation's greedy episodes that ended by the episode cap
#: (eval_max_steps or the domain's), not by a terminal state (for the helicopter, the hover rate)
CURVE_COLUMNS = (
    "domain", "algo", "method", "seed", "step", "eval_return", "eval_length", "omega_abs_sum",
    "reached_cap",
)
SAMPLE_ALGOS = ("lspi", "lstdq")  # batch learners: their steps count samples collected
METHOD_LABELS = {
    "mar": "with relationship (mar)",
    "independent": "ignoring it (Omega = I/N)",
    "plain": "no relationship term (lambda2 = 0)",
    "joint": "joint actions (one Q over their product)",
}


def pyplot() -> Any:
    """matplotlib's pyplot on the file-only Agg backend, imported on first use (importing it
    costs most of a second, which every `marl-ros` command would otherwise pay at start)."""
    import matplotlib

    matplotlib.use("Agg")  # files only, no display needed
    import matplotlib.pyplot as plt

    return plt


def mean_ci(values: Sequence[float], level: float = 0.95) -> tuple[float, float]:
    """(mean, half-width of the Student-t confidence interval); half-width 0 for one value."""
    x = np.asarray(values, dtype=float)
    if x.size == 0:
        return float("nan"), float("nan")
    mean = float(x.mean())
    if x.size < 2:
        return mean, 0.0
    from scipy import stats  # imported on first use, like pyplot

    sem = float(x.std(ddof=1)) / math.sqrt(x.size)
    return mean, float(stats.t.ppf(0.5 + level / 2.0, x.size - 1) * sem)


def read_curves(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Rows of a curves.csv with numbers converted (a file written before the reached_cap
    column has none)."""
    rows: list[dict[str, Any]] = list(read_csv(path))
    for row in rows:
        row["seed"] = int(row["seed"])
        row["step"] = int(row["step"])
        for key in ("eval_return", "eval_length", "omega_abs_sum", "reached_cap"):
            if key in row:
                row[key] = float(row[key])
    return rows


def aggregate(
    rows: Iterable[Mapping[str, Any]], value: str, group: str = "method"
) -> dict[str, dict[str, np.ndarray]]:
    """Per group: steps, mean, ci (95 % half-width) and n over seeds of `value` at each step."""
    table: dict[str, dict[int, list[float]]] = {}
    for row in rows:
        table.setdefault(str(row[group]), {}).setdefault(int(row["step"]), []).append(
            float(row[value])
        )
    out = {}
    for name, by_step in table.items():
        steps = sorted(by_step)
        stats_ = [mean_ci(by_step[s]) for s in steps]
        out[name] = {
            "steps": np.asarray(steps),
            "mean": np.asarray([m for m, _ in stats_]),
            "ci": np.asarray([c for _, c in stats_]),
            "n": np.asarray([len(by_step[s]) for s in steps]),
        }
    return out


def plot_band(
    ax: Any,
    rows: Iterable[Mapping[str, Any]],
    value: str,
    group: str = "method",
    labels: Mapping[str, str] | None = None,
) -> None:
    """Draw mean line and 95 % CI band of `value` per group on a matplotlib Axes."""
    labels = {**METHOD_LABELS, **(labels or {})}
    for name, agg in aggregate(rows, value, group).items():
        (line,) = ax.plot(agg["steps"], agg["mean"], label=f"{labels.get(name, name)} "
                          f"(n={int(agg['n'].max())})")
        ax.fill_between(agg["steps"], agg["mean"] - agg["ci"], agg["mean"] + agg["ci"],
                        color=line.get_color(), alpha=0.25, linewidth=0)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")


def xlabel(algo: str) -> str:
    """What a learning curve's x axis counts for learner `algo` (batch learners: samples)."""
    return "samples collected" if algo in SAMPLE_ALGOS else "training steps"


def _xlabel(rows: Sequence[Mapping[str, Any]]) -> str:
    algos = {str(r.get("algo", "")) for r in rows}
    return "samples collected" if algos <= set(SAMPLE_ALGOS) and algos else "training steps"


def _title(rows: Sequence[Mapping[str, Any]], what: str) -> str:
    domains = sorted({str(r.get("domain", "")) for r in rows})
    algos = sorted({str(r.get("algo", "")) for r in rows})
    return f"{', '.join(domains)} / {', '.join(algos)}: {what}"


def curve_figure(
    rows: Sequence[Mapping[str, Any]],
    path: str | os.PathLike[str],
    value: str = "eval_return",
    ylabel: str = "mean greedy return per episode",
    title: str | None = None,
) -> Path:
    """Learning curve (paper Fig. 1): mean and 95 % CI band over seeds per method."""
    rows = list(rows)
    fig, ax = pyplot().subplots(figsize=(6.4, 4.2))
    plot_band(ax, rows, value)
    ax.set_xlabel(_xlabel(rows))
    ax.set_ylabel(ylabel)
    ax.set_title(title or _title(rows, "greedy evaluation"), fontsize="medium")
    return save_figure(fig, path)


def omega_figure(
    rows: Sequence[Mapping[str, Any]],
    path: str | os.PathLike[str],
    title: str | None = None,
) -> Path:
    """Sum of |Omega| entries over learning (paper Fig. 3), mean and 95 % CI per method. Its
    value is 1 for unrelated sub-actions (Omega = I/N) and grows with their correlation."""
    rows = list(rows)
    fig, ax = pyplot().subplots(figsize=(6.4, 4.2))
    plot_band(ax, rows, "omega_abs_sum")
    ax.set_xlabel(_xlabel(rows))
    ax.set_ylabel("sum of |Omega| entries")
    ax.set_title(title or _title(rows, "relationship"), fontsize="medium")
    return save_figure(fig, path)


def save_figure(fig: Any, path: str | os.PathLike[str]) -> Path:
    """Write `fig` to `path` (folders made as needed) reproducibly, and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    # Fixed metadata so the same data give the same file.
    fig.savefig(path, dpi=110, metadata={"Software": None})
    pyplot().close(fig)
    return path
