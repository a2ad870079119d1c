"""The statistics behind results.md, computed from the CSVs of a results directory alone: per
figure the final return, the final fraction of greedy episodes that reached the cap, curve mean
and steps to a fraction of the way per method, and mar's paired comparisons and speed-ups; Fig.
2's distances from the hover point; Fig. 3's final sum of |Omega|; Fig. 4's figure statistics per
number of UAVs; the sweep's cells (sweep_cells.csv)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from marl_ros.experiments import stats
from marl_ros.experiments.reproduce.plan import (
    CELL_COLUMNS,
    FIGURES,
    OMEGA_CSV,
    POSITIONS_CSV,
    SWEEP_CELLS_CSV,
    SWEEP_CSV,
)
from marl_ros.experiments.tables import csv_text, read_csv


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


def analyse_figure(rows: Sequence[Mapping[str, Any]], st: Mapping[str, Any]) -> dict[str, Any]:
    """Per method of a figure's curve rows its final return, final reached_cap (None for a CSV
    written before that column) and curve mean (mean, 95 % CI), initial and final mean return
    and steps to `st['fraction']`; per other method mar's paired tests and speed-ups (own and
    common level). `st`: paper.yaml's `statistics`."""
    steps, curves, seeds = curves_by_method(rows)
    reached = curves_by_method(rows, "reached_cap")[1] if "reached_cap" in rows[0] else {}
    f = float(st.get("fraction", 0.9))
    methods = {}
    for m, a in curves.items():
        mean_curve = a.mean(axis=0)
        methods[m] = {
            "final": stats.mean_ci(a[:, -1]), "curve": stats.mean_ci(a.mean(axis=1)),
            "reached_cap": stats.mean_ci(reached[m][:, -1]) if reached else None,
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


def analyse_fig4(rows: Sequence[Mapping[str, Any]], st: Mapping[str, Any]
                 ) -> dict[int, dict[str, Any]]:
    """Fig. 4's curve rows: `analyse_figure` per number of UAVs (in the CSV's order)."""
    counts = list(dict.fromkeys(int(r["n_uavs"]) for r in rows))
    return {n: analyse_figure([r for r in rows if int(r["n_uavs"]) == n], st) for n in counts}


def analyse_sweep(out: Path) -> list[dict[str, Any]]:
    """sweep_cells.csv from sweep.csv: per cell the paired mar - independent difference of the
    final return and of the curve mean (95 % CI, p-values) and a verdict on the curve mean:
    helps / hurts when its CI excludes 0, else no difference."""
    rows = read_csv(out / SWEEP_CSV)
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
    (out / SWEEP_CELLS_CSV).write_text(csv_text(CELL_COLUMNS, out_rows))
    return out_rows


def position_summary(out: Path, total_steps: int) -> list[tuple[str, Any, Any]]:
    """Per method: mean distance from the origin over the first and the last 10 % of training
    (per seed, then mean and CI over seeds)."""
    rows = read_csv(out / POSITIONS_CSV)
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


def omega_summary(out: Path) -> list[tuple[str, str, str, tuple[float, float]]]:
    """Per figure and method of fig3_omega_abs_sum.csv: (figure, domain, method, (mean, 95 % CI
    over seeds of the sum of |Omega| at the last evaluation point))."""
    rows = read_csv(out / OMEGA_CSV)
    summary = []
    for fig in FIGURES:
        sub = [r for r in rows if r["figure"] == fig]
        _, curves, _ = curves_by_method(sub, "omega_abs_sum")
        for m, arr in curves.items():
            summary.append((fig, sub[0]["domain"], m, stats.mean_ci(arr[:, -1])))
    return summary
