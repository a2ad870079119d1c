"""`marl-ros reproduce --quick`: every output file, results.md recomputed from the CSVs (the
headline table with every method, the reached-cap fractions, Fig. 4), determinism of one figure
across reruns (and across --jobs), results written before the reached_cap column, bad input, the
statistics."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from reproduce_helpers import reproduce, rows_of
from scipy import stats as sps

from marl_ros.experiments import stats
from marl_ros.experiments.reproduce.plan import (
    FIGURE_FILES,
    fig4_groups,
    fig4_methods,
    figure_config,
    figure_methods,
    load_paper,
)
from marl_ros.experiments.reproduce.report import fmt, fmt_p
from marl_ros.experiments.runs import run_seed

PNGS = ("fig1.png", "fig1_reached_cap.png", "fig1a_gridworld_lspi.png", "fig1b_pst_gtd.png",
        "fig1c_helicopter_gtd.png", "fig2_helicopter_positions.png", "fig3_omega_abs_sum.png",
        "fig4_pst_uavs.png", "sweep.png")
CSVS = ("fig1a_gridworld_lspi.csv", "fig1b_pst_gtd.csv", "fig1c_helicopter_gtd.csv",
        "fig2_helicopter_positions.csv", "fig3_omega_abs_sum.csv", "fig4_pst_uavs.csv",
        "sweep.csv", "sweep_cells.csv")


def t_ci(x: np.ndarray) -> float:
    return float(sps.t.ppf(0.975, x.size - 1) * x.std(ddof=1) / np.sqrt(x.size))


def table_row(text: str, *cells: str) -> str:
    """The results.md table line that starts with these cells."""
    start = "| " + " | ".join(cells) + " |"
    lines = [line for line in text.splitlines() if line.startswith(start)]
    assert len(lines) == 1, f"expected one row starting {start!r}, found {lines}"
    return lines[0]


@pytest.fixture(scope="module")
def quick_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("quick")
    result = reproduce("--out", str(out), "--quick", "--jobs", "2")
    assert result.returncode == 0, result.stdout + result.stderr
    return out


def test_quick_writes_every_output(quick_out: Path) -> None:
    import matplotlib.image

    for name in (*PNGS, *CSVS, "results.md", "run.json", "parameters.json", "paper.yaml"):
        assert (quick_out / name).stat().st_size > 0, name
    for name in PNGS:
        image = matplotlib.image.imread(quick_out / name)  # a real, decodable PNG
        assert image.shape[0] > 100 and image.shape[1] > 100
    paper = load_paper(quick=True)
    for fig, stem in FIGURE_FILES.items():
        rows = rows_of(quick_out / f"{stem}.csv")
        steps = int(paper["figures"][fig]["run"]["steps"])
        assert {r["method"] for r in rows} == set(figure_methods(paper, fig))
        assert {int(r["seed"]) for r in rows} == set(range(paper["seeds"]))
        assert max(int(r["step"]) for r in rows) == steps
        assert all(float(r["reached_cap"]) in (0.0, 0.5, 1.0) for r in rows)  # of 1 or 2
    fig4 = rows_of(quick_out / "fig4_pst_uavs.csv")
    assert [int(n) for n in dict.fromkeys(r["n_uavs"] for r in fig4)] == paper["fig4"]["n_uavs"]
    assert list(dict.fromkeys(r["method"] for r in fig4)) == fig4_methods(paper)
    assert {int(r["seed"]) for r in fig4} == set(range(paper["fig4"]["seeds"]))
    positions = rows_of(quick_out / "fig2_helicopter_positions.csv")
    assert {r["method"] for r in positions} == {"mar", "independent"}
    # the positions are those of the training run itself (seed 1 of mar, re-run here)
    every = int(paper["fig2"]["record_every"])
    visited: list[tuple[int, float, float, float]] = []

    def record(step: int, result: object) -> None:
        if step % every == 0:
            visited.append((step, *(float(v) for v in result.state[:3])))

    run_seed(figure_config(paper, "fig1c", method="mar"), "mar", 1, on_step=record)
    assert visited == [(int(r["step"]), float(r["xerr"]), float(r["yerr"]), float(r["zerr"]))
                       for r in positions if r["method"] == "mar" and r["seed"] == "1"]
    text = (quick_out / "results.md").read_text()
    assert "Command: `marl-ros reproduce --out" in text and "--quick" in text
    assert "Wall time:" in text and "numpy" in text


def test_results_md_numbers_come_from_the_csvs(quick_out: Path) -> None:
    text = (quick_out / "results.md").read_text()
    for stem in FIGURE_FILES.values():
        rows = rows_of(quick_out / f"{stem}.csv")
        last = max(int(r["step"]) for r in rows)
        final = {m: np.array([float(r["eval_return"]) for r in sorted(
            (r for r in rows if r["method"] == m and int(r["step"]) == last),
            key=lambda r: int(r["seed"]))]) for m in ("mar", "independent", "plain")}
        section = text.split(f"CSV: `{stem}.csv`")[1].split("\n## ")[0]
        for m, x in final.items():
            table_row(section, m, f"{fmt(float(x.mean()))} +- {fmt(t_ci(x))}")
        d = final["mar"] - final["independent"]
        p = 1.0 if np.all(d == 0) else float(sps.ttest_rel(final["mar"],
                                                           final["independent"]).pvalue)
        table_row(section, "mar vs independent", "final return",
                  f"{fmt(float(d.mean()))} +- {fmt(t_ci(d))}", fmt_p(p))
    sweep = rows_of(quick_out / "sweep.csv")
    step = repr(load_paper(quick=True)["sweep"]["domains"]["pst"]["step_values"][-1])
    cell = [r for r in sweep if r["domain"] == "pst" and r["step_value"] == step
            and r["lambda2"] == "0.001"]
    by = {m: np.array([float(r["curve_mean"]) for r in sorted(
        (r for r in cell if r["method"] == m), key=lambda r: int(r["seed"]))])
        for m in ("mar", "independent")}
    d = by["mar"] - by["independent"]
    pst = text.split("### pst")[1].split("###")[0]
    assert f"| {step} | " in pst
    row = table_row(pst, step)
    lam_index = [c.strip() for c in table_row(pst, "alpha \\ lambda2").split("|")].index("0.001")
    assert [c.strip() for c in row.split("|")][lam_index].startswith(
        f"{fmt(float(d.mean()))} +- {fmt(t_ci(d))} (")
    omega = rows_of(quick_out / "fig3_omega_abs_sum.csv")
    last = max(int(r["step"]) for r in omega if r["figure"] == "fig1b")
    x = np.array([float(r["omega_abs_sum"]) for r in omega if r["figure"] == "fig1b"
                  and r["method"] == "mar" and int(r["step"]) == last])
    table_row(text, "fig1b", "pst", "mar", f"{fmt(float(x.mean()))} +- {fmt(t_ci(x))}")


def final_stats(rows: list[dict[str, str]], value: str = "eval_return"
                ) -> dict[str, np.ndarray]:
    """Per method, the seeds' `value` at the last evaluation point (seeds in order)."""
    last = max(int(r["step"]) for r in rows)
    methods = dict.fromkeys(r["method"] for r in rows)
    return {m: np.array([float(r[value]) for r in sorted(
        (r for r in rows if r["method"] == m and int(r["step"]) == last),
        key=lambda r: int(r["seed"]))]) for m in methods}


def pm(x: np.ndarray) -> str:
    """How results.md prints a mean +- its 95 % CI over seeds."""
    return f"{fmt(float(x.mean()))} +- {fmt(t_ci(x))}"


def test_headline_lists_every_method_with_its_reached_cap(quick_out: Path) -> None:
    """The summary table: one row per figure and method present in its CSV, with the final
    return and the final reached-cap fraction recomputed from the CSV; mar's own row has no
    comparison, the others mar - method."""
    text = (quick_out / "results.md").read_text()
    summary = text.split("## Summary")[1].split("\n## ")[0]
    paper = load_paper(quick=True)
    for fig, stem in FIGURE_FILES.items():
        rows = rows_of(quick_out / f"{stem}.csv")
        finals, reached = final_stats(rows), final_stats(rows, "reached_cap")
        name = f"{fig} {paper['figures'][fig]['domain']}/{paper['figures'][fig]['algo']}"
        assert list(finals) == figure_methods(paper, fig)
        for m in finals:
            row = table_row(summary, name, m, pm(finals[m]), pm(reached[m]))
            d = pm(finals["mar"] - finals[m])
            assert (row.split(" | ")[4] == d) == (m != "mar"), row
        section = text.split(f"CSV: `{stem}.csv`")[1].split("\n## ")[0]
        for m in finals:  # the figure's own table: reached cap next to the final return
            table_row(section, m, pm(finals[m]), pm(reached[m]))


def test_fig4_numbers_come_from_its_csv(quick_out: Path) -> None:
    """Fig. 4's table per number of UAVs and method, and one of its runs re-run directly
    (6 UAVs: the figure's configuration with n_uavs replaced)."""
    text = (quick_out / "results.md").read_text()
    section = text.split("CSV: `fig4_pst_uavs.csv`")[1].split("\n## ")[0]
    rows = rows_of(quick_out / "fig4_pst_uavs.csv")
    paper = load_paper(quick=True)
    for n, joint in ((2, "9"), (3, "27"), (4, "81"), (6, "729")):
        sub = [r for r in rows if r["n_uavs"] == str(n)]
        finals, reached = final_stats(sub), final_stats(sub, "reached_cap")
        for m in finals:
            row = table_row(section, str(n), joint, m, pm(finals[m]), pm(reached[m]))
            if m != "mar":
                assert f" | {pm(finals['mar'] - finals[m])} | " in row
    cfg = next(g["cfg"] for g in fig4_groups(paper, "independent") if g["n_uavs"] == 6)
    assert cfg["domain_params"]["n_uavs"] == 6 and cfg["steps"] == 600
    run = run_seed(cfg, "independent", 2)
    mine = [r for r in rows if r["n_uavs"] == "6" and r["method"] == "independent"
            and r["seed"] == "2"]
    assert [(int(r["step"]), r["eval_return"], r["reached_cap"]) for r in mine] == [
        (r["step"], repr(r["eval_return"]), repr(r["reached_cap"])) for r in run.records]


def test_results_without_the_reached_cap_column_still_report(quick_out: Path,
                                                            tmp_path: Path) -> None:
    """Curves CSVs written before the reached_cap column (the committed docs/results): the
    report is written again with 'n/a' where the fraction would be."""
    old = tmp_path / "old"
    shutil.copytree(quick_out, old)
    for name in [f"{stem}.csv" for stem in FIGURE_FILES.values()] + ["fig4_pst_uavs.csv"]:
        lines = (old / name).read_text().splitlines()
        assert lines[0].endswith(",reached_cap")
        (old / name).write_text("".join(line.rsplit(",", 1)[0] + "\n" for line in lines))
    (old / "fig1_reached_cap.png").unlink()
    result = reproduce("--out", str(old), "--report-only")
    assert result.returncode == 0, result.stdout + result.stderr
    text = (old / "results.md").read_text()
    rows = rows_of(old / "fig1b_pst_gtd.csv")
    assert "reached_cap" not in rows[0]
    table_row(text.split("## Summary")[1], "fig1b pst/gtd", "mar", pm(final_stats(rows)["mar"]),
              "n/a")
    table_row(text.split("CSV: `fig4_pst_uavs.csv`")[1], "6", "729", "mar")
    assert (old / "fig4_pst_uavs.png").is_file()
    assert not (old / "fig1_reached_cap.png").exists()  # nothing to draw it from


def test_report_only_rewrites_results_and_pngs_from_the_csvs(quick_out: Path,
                                                             tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(quick_out, copy)
    derived = ["results.md", "sweep_cells.csv", *PNGS]
    for name in derived:
        (copy / name).unlink()
    result = reproduce("--out", str(copy), "--report-only")
    assert result.returncode == 0, result.stdout + result.stderr
    for name in derived:
        assert (copy / name).read_bytes() == (quick_out / name).read_bytes(), name
    result = reproduce("--out", str(tmp_path / "empty"), "--report-only")
    assert result.returncode == 2 and "not a results directory" in result.stderr


def test_rerunning_one_figure_gives_the_same_csv(quick_out: Path, tmp_path: Path) -> None:
    """Also one seed at a time in one process instead of seed batches over two: the same bytes
    (Fig. 2's positions are recorded inside the batched helicopter runs)."""
    result = reproduce("--out", str(tmp_path), "--quick", "--only", "fig1b", "--only", "fig2",
                       "--jobs", "1", "--batch-seeds", "1")
    assert result.returncode == 0, result.stdout + result.stderr
    for name in ("fig1b_pst_gtd.csv", "fig2_helicopter_positions.csv"):
        assert (tmp_path / name).read_bytes() == (quick_out / name).read_bytes(), name
    assert not (tmp_path / "sweep.csv").exists()


def test_a_local_ray_instance_gives_the_same_csv(quick_out: Path, tmp_path: Path) -> None:
    """`--ray-address local` starts a fresh single-machine Ray instance (Ray from PyPI) and runs
    the tasks as Ray tasks: the same bytes as local processes."""
    result = reproduce("--out", str(tmp_path), "--quick", "--only", "fig1b",
                       "--ray-address", "local")
    assert result.returncode == 0, result.stdout + result.stderr
    name = "fig1b_pst_gtd.csv"
    assert (tmp_path / name).read_bytes() == (quick_out / name).read_bytes()
    assert '"backend": "Ray (local)"' in (tmp_path / "run.json").read_text()


def test_bad_input_is_one_clear_error(tmp_path: Path) -> None:
    result = reproduce("--out", str(tmp_path), "--quick", "--seeds", "0")
    assert result.returncode == 2 and "--seeds must be >= 1" in result.stderr
    result = reproduce("--out", str(tmp_path), "--quick", "--batch-seeds", "0")
    assert result.returncode == 2 and "--batch-seeds must be >= 1" in result.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text("figures: [1, 2]\n")
    result = reproduce("--out", str(tmp_path), "--config", str(bad))
    assert result.returncode == 2 and "'figures' mapping" in result.stderr
    result = reproduce("--out", str(tmp_path), "--only", "fig9")
    assert result.returncode == 2 and "invalid choice" in result.stderr


def test_steps_to_fraction_reads_the_same_for_negative_returns() -> None:
    steps = [0, 10, 20, 30, 40]
    assert stats.steps_to_fraction(steps, [0.0, 5.0, 9.5, 10.0, 10.0], 0.9) == 20
    # -100 -> -10: 90 % of the way is -19
    assert stats.steps_to_fraction(steps, [-100.0, -50.0, -20.0, -15.0, -10.0], 0.9) == 30
    assert stats.steps_to_fraction(steps, [-10.0, -20.0, -30.0, -40.0, -50.0], 0.9) is None
    with pytest.raises(ValueError, match="fraction"):
        stats.steps_to_fraction(steps, [0.0] * 5, 1.5)


def test_speedup_and_paired_tests() -> None:
    steps = [0, 10, 20, 30, 40]
    slow = np.array([[0.0, 2.0, 5.0, 9.5, 10.0]] * 4)
    fast = np.array([[0.0, 9.5, 10.0, 10.0, 10.0]] * 4)
    sp = stats.speedup_bootstrap(steps, {"mar": fast, "independent": slow}, "mar",
                                 "independent", 0.9, 50, 0)
    assert (sp["steps_fast"], sp["steps_slow"], sp["ratio"]) == (10, 30, 3.0)
    assert sp["ratio_lo"] == sp["ratio_hi"] == 3.0
    same = stats.paired_tests([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    assert same["mean_diff"] == 0.0 and same["p_ttest"] == 1.0 and same["p_wilcoxon"] == 1.0
    a, b = np.arange(10.0), np.arange(10.0) - np.linspace(0.5, 1.5, 10)
    t = stats.paired_tests(a, b)
    assert t["p_ttest"] == pytest.approx(sps.ttest_rel(a, b).pvalue)
    assert t["mean_diff"] == pytest.approx(1.0)


def test_a_hand_written_discussion_is_kept_and_marked(quick_out: Path, tmp_path: Path) -> None:
    copy = tmp_path / "discussed"
    shutil.copytree(quick_out, copy)
    (copy / "discussion.md").write_text("PST: the paper's form never leaves base.\n")
    result = reproduce("--out", str(copy), "--report-only")
    assert result.returncode == 0, result.stdout + result.stderr
    text = (copy / "results.md").read_text()
    assert "## Discussion" in text and "not generated" in text
    assert text.index("## Discussion") < text.index("## Fig. 1(a)")
    assert "PST: the paper's form never leaves base." in text
    assert "## Discussion" not in (quick_out / "results.md").read_text()
