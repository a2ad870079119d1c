"""The reproduction's PNGs, drawn from the CSVs of a results directory: Fig. 1 (each panel, the
three side by side, and their fraction of greedy episodes that reached the cap), Fig. 2
(helicopter positions), Fig. 3 (sum of |Omega|), Fig. 4 (PST with more UAVs) and the sweep's heat
maps."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from marl_ros.experiments.plots import (
    METHOD_LABELS,
    mean_ci,
    plot_band,
    pyplot,
    read_curves,
    save_figure,
    xlabel,
)
from marl_ros.experiments.reproduce.analysis import curves_by_method
from marl_ros.experiments.reproduce.plan import (
    FIG4,
    FIG4_FILE,
    FIGURE_FILES,
    FIGURES,
    OMEGA_CSV,
    POSITIONS_CSV,
    SWEEP_CELLS_CSV,
)
from marl_ros.experiments.tables import read_csv


def plot_figures(paper: Mapping[str, Any], parts: Sequence[str], out: Path) -> None:
    """The PNGs, drawn from the CSVs in `out` (mean and 95 % band over seeds per method)."""
    plt = pyplot()
    parts = set(parts)
    figs = [f for f in FIGURES if f in parts]
    for fig in figs:
        rows = read_curves(out / f"{FIGURE_FILES[fig]}.csv")
        f, ax = plt.subplots(figsize=(6.4, 4.2))
        plot_band(ax, rows, "eval_return")
        ax.set_xlabel(xlabel(paper["figures"][fig]["algo"]))
        ax.set_ylabel("mean greedy return per episode")
        ax.set_title(paper["figures"][fig].get("title", fig), fontsize="medium")
        save_figure(f, out / f"{FIGURE_FILES[fig]}.png")
    if len(figs) == len(FIGURES):  # the paper's Fig. 1: three panels side by side
        _plot_panels(paper, out, "eval_return", "mean greedy return", "fig1.png")
        if "reached_cap" in read_curves(out / f"{FIGURE_FILES[FIGURES[0]]}.csv")[0]:
            _plot_panels(paper, out, "reached_cap", "greedy episodes that reached the cap",
                         "fig1_reached_cap.png")
    if "fig2" in parts:
        _plot_positions(paper, out)
    if "fig3" in parts:
        rows = read_csv(out / OMEGA_CSV)
        f, axes = plt.subplots(1, 3, figsize=(16, 4.4))
        for ax, fig, letter in zip(axes, FIGURES, "abc", strict=True):
            sub = [r for r in rows if r["figure"] == fig]
            plot_band(ax, sub, "omega_abs_sum")
            ax.set_xlabel(xlabel(paper["figures"][fig]["algo"]))
            ax.set_ylabel("sum of |Omega| entries")
            ax.set_title(f"({letter}) {paper['figures'][fig]['domain']}", fontsize="medium")
        save_figure(f, out / "fig3_omega_abs_sum.png")
    if FIG4 in parts:
        _plot_fig4(paper, out)
    if "sweep" in parts:
        _plot_sweep(out)


def _plot_panels(paper: Mapping[str, Any], out: Path, value: str, ylabel: str, name: str
                 ) -> None:
    """The three Fig. 1 panels side by side, `value` of their curves CSVs."""
    f, axes = pyplot().subplots(1, 3, figsize=(16, 4.4))
    for ax, fig, letter in zip(axes, FIGURES, "abc", strict=True):
        plot_band(ax, read_curves(out / f"{FIGURE_FILES[fig]}.csv"), value)
        ax.set_xlabel(xlabel(paper["figures"][fig]["algo"]))
        ax.set_ylabel(ylabel)
        ax.set_title(f"({letter}) {paper['figures'][fig]['domain']} / "
                     f"{paper['figures'][fig]['algo']}", fontsize="medium")
    save_figure(f, out / name)


def _plot_fig4(paper: Mapping[str, Any], out: Path) -> None:
    """Fig. 4: the learning curves per number of UAVs, then the final return and the final
    reached-cap fraction against the number of UAVs (mean and 95 % CI per method)."""
    rows = read_curves(out / f"{FIG4_FILE}.csv")
    for r in rows:
        r["n_uavs"] = int(r["n_uavs"])
    counts = list(dict.fromkeys(r["n_uavs"] for r in rows))
    values = [("eval_return", "final greedy return")]
    if "reached_cap" in rows[0]:
        values.append(("reached_cap", "final fraction that reached the cap"))
    columns = max(len(counts), len(values))  # curves on top, the finals against N below
    f, axes = pyplot().subplots(2, columns, figsize=(4.2 * columns, 8.0), squeeze=False)
    for ax in [*axes[0][len(counts):], *axes[1][len(values):]]:
        ax.set_axis_off()
    for ax, n in zip(axes[0], counts, strict=False):
        plot_band(ax, [r for r in rows if r["n_uavs"] == n], "eval_return")
        ax.set_xlabel("training steps")
        ax.set_ylabel("mean greedy return")
        ax.set_title(f"{n} UAVs", fontsize="medium")
    for ax, (value, label) in zip(axes[1], values, strict=False):
        finals: dict[str, list[tuple[float, float]]] = {}
        for n in counts:
            curves = curves_by_method([r for r in rows if r["n_uavs"] == n], value)[1]
            for m, a in curves.items():
                finals.setdefault(m, []).append(mean_ci(a[:, -1]))
        for m, points in finals.items():
            ax.errorbar(counts, [p[0] for p in points], yerr=[p[1] for p in points],
                        marker="o", capsize=3, label=METHOD_LABELS.get(m, m))
        ax.set_xticks(counts)
        ax.set_xlabel("UAVs (sub-actions)")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    f.suptitle(paper[FIG4].get("title", "Fig. 4"), fontsize="medium")
    save_figure(f, out / f"{FIG4_FILE}.png")


def _plot_positions(paper: Mapping[str, Any], out: Path) -> None:
    """Fig. 2: per method the positions visited, coloured by training step."""
    plt = pyplot()
    rows = read_csv(out / POSITIONS_CSV)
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
    """The sweep: per domain a heat map of mar - independent over step size x lambda2."""
    plt = pyplot()
    cells = read_csv(out / SWEEP_CELLS_CSV)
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
