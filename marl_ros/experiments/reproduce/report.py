"""results.md, written from the CSVs and run.json of a results directory alone (so it can be
written again with `marl-ros reproduce --report-only`): the run, the definitions, a summary table
(every method of every Fig. 1 panel), a section per figure (Fig. 4's per number of UAVs) and the
sweep's tables. Every number comes from `marl_ros.experiments.reproduce.analysis`."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from marl_ros.experiments.plots import read_curves, xlabel
from marl_ros.experiments.reproduce.analysis import (
    analyse_fig4,
    analyse_figure,
    analyse_sweep,
    omega_summary,
    position_summary,
)
from marl_ros.experiments.reproduce.plan import (
    FIG4,
    FIG4_FILE,
    FIGURE_FILES,
    FIGURES,
    OMEGA_CSV,
    POSITIONS_CSV,
    SWEEP_CELLS_CSV,
    SWEEP_CSV,
    load_paper,
)
from marl_ros.experiments.tuning import report_lines as tuning_report_lines
from marl_ros.sims import make_domain

DISCUSSION_FILE = "discussion.md"  # the hand-written reading, if the folder has one


def fmt(x: float | int | None) -> str:
    """How results.md prints a number (the test formats its recomputed numbers the same way)."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    if isinstance(x, int):
        return str(x)
    return f"{x:.4g}"


def fmt_p(p: float) -> str:
    """How results.md prints a p-value."""
    return f"{p:.2g}" if p >= 1e-4 else f"{p:.1e}"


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
    analyses = {fig: analyse_figure(read_curves(out / f"{FIGURE_FILES[fig]}.csv"), st)
                for fig in FIGURES if fig in parts}
    lines = ["# Results: the paper's experiments with many seeds", ""]
    lines += _run_lines(run_info) + _definition_lines(f)
    if analyses:
        lines += _summary_lines(paper, analyses, f)
    lines += _discussion_lines(out)
    for fig, a in analyses.items():
        lines += _figure_lines(paper["figures"][fig], fig, a, f)
    if "fig2" in parts:
        lines += _position_lines(paper, out)
    if "fig3" in parts:
        lines += _omega_lines(out)
    if FIG4 in parts:
        lines += _fig4_lines(paper, analyse_fig4(read_curves(out / f"{FIG4_FILE}.csv"), st))
    if "sweep" in parts:
        lines += _sweep_lines(paper, out)
    lines += tuning_report_lines(out / "tuning")  # `marl-ros tune --out OUT/tuning`, if run
    path = out / "results.md"
    path.write_text("\n".join(lines).rstrip() + "\n")
    return path


def _discussion_lines(out: Path) -> list[str]:
    """The hand-written reading of the numbers (`discussion.md` in the output folder, kept by
    every rerun of the report), marked as such; [] if there is none."""
    path = out / DISCUSSION_FILE
    if not path.is_file():
        return []
    return ["## Discussion", "", "*Written by hand from the tables of this file and of "
            "`tuning/`, not generated; rerunning the report keeps it.*", "",
            path.read_text().strip(), ""]


def _run_lines(run_info: Mapping[str, Any]) -> list[str]:
    """The command, wall time, host, configuration and versions of the run."""
    train_s = sum((run_info.get("train_time_s") or {}).values())
    start = int(run_info.get("seed_start", 0))
    return [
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
        f"Seeds: the first seed is {start} (`--seed-start`): a part of n seeds runs seeds "
        f"{start} to {start} + n - 1, the same seeds for every method (paired); the seeds of "
        "every run are in the CSVs and `parameters.json`.", "",
        "Versions: " + ", ".join(f"{k} {v}" for k, v in run_info["versions"].items()) + ".", "",
    ]


def _definition_lines(f: float) -> list[str]:
    """What the curves, final return, steps to a fraction, speed-up and tests mean."""
    return [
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
        "- Reached cap: the fraction of a greedy evaluation's episodes that ended by the "
        "episode cap (`eval_max_steps`, or the domain's own) rather than in a terminal state; "
        "for the helicopter, the hover rate (no crash), for PST the episodes without a crash, "
        "for GridWorld those that never reached the goal. 'Final': at the last evaluation "
        "point, mean +- 95% CI over seeds; n/a for CSVs without the column.",
        "- Paired tests over the same seeds: mean difference mar - other with its 95 % CI, "
        "paired t-test and Wilcoxon signed-rank p-values (two-sided).", "",
    ]


def _speedup_text(sp: Mapping[str, Any]) -> str:
    """A speed-up ratio with its 95 % interval when it has one."""
    ci = f" [{fmt(sp['ratio_lo'])}, {fmt(sp['ratio_hi'])}]" if sp["ratio_lo"] is not None else ""
    return fmt(sp["ratio"]) + ci


def _summary_lines(paper: Mapping[str, Any], analyses: Mapping[str, Any], f: float
                   ) -> list[str]:
    """One row per figure and method (every method present): its final return and reached
    cap, and mar against it."""
    lines = ["## Summary: every method, and mar (learned Omega) against each other method", "",
             "| figure | method | final return | reached cap, final | mar - method, final | "
             "p (t / Wilcoxon) | mar - method, curve mean | p (t / Wilcoxon) | "
             f"speed-up to {f:.0%}, own (95% CI) | speed-up, common (95% CI) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for fig, a in analyses.items():
        name = f"{fig} {paper['figures'][fig]['domain']}/{paper['figures'][fig]['algo']}"
        for m, s in a["methods"].items():
            c = a["comparisons"].get(m)
            speedups = [_speedup_text(c["own"]), _speedup_text(c["common"])] if c else ["", ""]
            lines.append("| " + " | ".join([name, m, _pm(s["final"]), _pm(s["reached_cap"]),
                                             *_comparison_cells(c), *speedups]) + " |")
    lines.append("")
    return lines


def _pm(mean_ci: tuple[float, float] | None) -> str:
    """A mean +- its 95 % CI half-width; n/a for None."""
    return "n/a" if mean_ci is None else f"{fmt(mean_ci[0])} +- {fmt(mean_ci[1])}"


def _comparison_cells(c: Mapping[str, Any] | None) -> list[str]:
    """mar - other on the final return and the curve mean, each with its p-values (t /
    Wilcoxon); empty cells for mar itself."""
    if c is None:
        return ["", "", "", ""]
    cells = []
    for q in ("final", "curve"):
        t = c[q]
        cells += [f"{fmt(t['mean_diff'])} +- {fmt(t['ci95'])}",
                  f"{fmt_p(t['p_ttest'])} / {fmt_p(t['p_wilcoxon'])}"]
    return cells


def _seeds_text(seeds: list[int]) -> str:
    """'20 seeds (0-19)'."""
    return f"{len(seeds)} seeds ({seeds[0]}-{seeds[-1]})" if len(seeds) > 1 else \
        f"1 seed ({seeds[0]})"


def _figure_lines(spec: Mapping[str, Any], fig: str, a: Mapping[str, Any], f: float
                  ) -> list[str]:
    """A figure's section: its picture, per method table, paired tests and speed-ups."""
    lines = [f"## {spec.get('title', fig)}", "",
             f"![{fig}]({FIGURE_FILES[fig]}.png)", "",
             f"{_seeds_text(a['seeds'])}, {a['steps'][-1]} {xlabel(spec['algo'])}; CSV: "
             f"`{FIGURE_FILES[fig]}.csv`.", "",
             f"| method | final return (mean +- 95% CI) | reached cap, final | curve mean "
             f"(+- 95% CI) | initial | final (mean curve) | steps to {f:.0%} |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for m, s in a["methods"].items():
        lines.append(
            f"| {m} | {_pm(s['final'])} | {_pm(s['reached_cap'])} | {_pm(s['curve'])} | "
            f"{fmt(s['initial'])} | {fmt(s['end'])} | {fmt(s['steps_to_fraction'])} |")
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
            lines.append(f"| mar vs {other} | {q} | {fmt(sp['steps_fast'])} | "
                         f"{fmt(sp['steps_slow'])} | {_speedup_text(sp)} |")
    lines.append("")
    return lines


def _fig4_lines(paper: Mapping[str, Any], by_n: Mapping[int, Mapping[str, Any]]) -> list[str]:
    """Fig. 4's section: per number of UAVs and method the final return, reached cap and
    curve mean, and mar against each other method."""
    spec = paper[FIG4]
    first = next(iter(by_n.values()))
    lines = [f"## {spec.get('title', 'Fig. 4')}", "", f"![fig4]({FIG4_FILE}.png)", "",
             f"PST with N UAVs (N sub-actions of 3 actions each, 3^N joint actions), "
             f"{_seeds_text(first['seeds'])}, the same budget of {first['steps'][-1]} training "
             f"steps for every N; CSV: `{FIG4_FILE}.csv`. Does the relationship help more as the "
             "number of sub-actions grows? Read the mar - method columns down the N.", "",
             "| UAVs | joint actions | method | final return | reached cap, final | curve mean | "
             "mar - method, final | p (t / Wilcoxon) | mar - method, curve mean | "
             "p (t / Wilcoxon) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for n, a in by_n.items():
        joint = math.prod(make_domain("pst", n_uavs=n).sub_action_sizes)
        for m, s in a["methods"].items():
            lines.append("| " + " | ".join([
                str(n), str(joint), m, _pm(s["final"]), _pm(s["reached_cap"]), _pm(s["curve"]),
                *_comparison_cells(a["comparisons"].get(m))]) + " |")
    lines.append("")
    return lines


def _position_lines(paper: Mapping[str, Any], out: Path) -> list[str]:
    """Fig. 2's section: distances from the hover point early and late in training."""
    fig2 = paper.get("fig2") or {}
    source = fig2.get("source", "fig1c")
    total = int(paper["figures"][source]["run"]["steps"])
    lines = ["## Fig. 2: helicopter positions visited", "",
             "![fig2](fig2_helicopter_positions.png)", "",
             f"Positions (xerr, yerr, zerr) every {fig2.get('record_every', 100)} training "
             f"steps of {source}'s runs; CSV: `{POSITIONS_CSV}`. Mean distance from the origin "
             "per seed, then mean +- 95% CI over seeds:", "",
             "| method | first 10% of training (m) | last 10% of training (m) |",
             "| --- | --- | --- |"]
    for method, early, late in position_summary(out, total):
        lines.append(f"| {method} | {fmt(early[0])} +- {fmt(early[1])} | "
                     f"{fmt(late[0])} +- {fmt(late[1])} |")
    lines.append("")
    return lines


def _omega_lines(out: Path) -> list[str]:
    """Fig. 3's section: the sum of |Omega| at the last evaluation point."""
    lines = ["## Fig. 3: sum of |Omega| entries over learning", "",
             "![fig3](fig3_omega_abs_sum.png)", "",
             f"CSV: `{OMEGA_CSV}`. 1 means unrelated sub-actions (Omega = I/N); the maximum"
             " is N (all sub-actions perfectly related). At the last evaluation point:", "",
             "| figure | domain | method | sum abs(Omega) (mean +- 95% CI) |",
             "| --- | --- | --- | --- |"]
    for fig, domain, m, (mean, ci) in omega_summary(out):
        lines.append(f"| {fig} | {domain} | {m} | {fmt(mean)} +- {fmt(ci)} |")
    lines.append("")
    return lines


def _sweep_lines(paper: Mapping[str, Any], out: Path) -> list[str]:
    """The sweep's section: per domain a step size x lambda2 table of mar - independent."""
    cells = analyse_sweep(out)
    sw = paper.get("sweep") or {}
    lines = ["## Sensitivity sweep: lambda2 x step size", "", "![sweep](sweep.png)", "",
             f"mar - independent, paired over {sw.get('seeds')} seeds per cell (shorter "
             "runs than the figures: see `parameters.json`); the number is the difference "
             "of the curve mean return +- 95% CI; 'helps' / 'hurts' when the CI excludes 0. "
             f"CSVs: `{SWEEP_CSV}` (every run), `{SWEEP_CELLS_CSV}` (every cell).", ""]
    for domain in dict.fromkeys(c["domain"] for c in cells):
        sub = [c for c in cells if c["domain"] == domain]
        spec = sw["domains"][domain]
        lines += [f"### {domain} ({paper['figures'][spec['figure']]['algo']}, "
                  f"{spec['run']['steps']} steps)", ""]
        lines += _sweep_table(sub)
        counts = {v: sum(c["verdict"] == v for c in sub)
                  for v in ("helps", "hurts", "no difference")}
        lines += ["", f"Cells: {counts['helps']} helps, {counts['hurts']} hurts, "
                  f"{counts['no difference']} no difference (of {len(sub)}).", ""]
    return lines


def _sweep_table(sub: list[dict[str, Any]]) -> list[str]:
    """One domain's cells as a table: step values down, lambda2 across."""
    lams = sorted({c["lambda2"] for c in sub}, key=float)
    steps_v = sorted({c["step_value"] for c in sub}, key=float)
    lines = [f"| {sub[0]['step_param']} \\ lambda2 | " + " | ".join(lams) + " |",
             "| --- |" + " --- |" * len(lams)]
    for sv in steps_v:
        cell_text = []
        for lam in lams:
            c = next(x for x in sub if x["step_value"] == sv and x["lambda2"] == lam)
            cell_text.append(f"{fmt(c['curve_diff'])} +- {fmt(c['curve_diff_ci95'])} "
                             f"({c['verdict']})")
        lines.append(f"| {sv} | " + " | ".join(cell_text) + " |")
    return lines
