"""`marl-ros reproduce --seed-start`, Fig. 4 and the methods of the paper config: fresh seeds give
the numbers of direct runs on those seeds; Fig. 4 runs PST with each number of UAVs; every list of
methods the config holds is what runs; bad input is one clear line. And the reached-cap fraction
of the greedy evaluation, on cases whose answer is known."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from reproduce_helpers import reproduce, rows_of

from marl_ros.core.learners import METHODS
from marl_ros.experiments.fast_runs import run_seed_fast
from marl_ros.experiments.plots import CURVE_COLUMNS
from marl_ros.experiments.reproduce.command import reproduce as run_reproduction
from marl_ros.experiments.reproduce.execution import FIG4_COLUMNS
from marl_ros.experiments.reproduce.plan import (
    PARTS,
    figure_config,
    figure_methods,
    load_paper,
    paper_text,
    plan,
    selected_parts,
)
from marl_ros.experiments.runs import features_for, greedy_evaluation, make_env
from marl_ros.experiments.tables import csv_text


def test_seed_start_runs_the_fresh_seeds_of_direct_runs(tmp_path: Path) -> None:
    """`--seed-start 1000 --seeds 2 --only fig1b`: seeds 1000 and 1001, and the CSV is, byte for
    byte, the records of the compiled runner on those seeds (paper.yaml's sparse numerics; the
    Python path is within their tolerance, test_fast_sparse.py); run.json, parameters.json and
    results.md say which seeds ran."""
    result = reproduce("--out", str(tmp_path), "--quick", "--only", "fig1b", "--seed-start",
                       "1000", "--seeds", "2")
    assert result.returncode == 0, result.stdout + result.stderr
    text = (tmp_path / "fig1b_pst_gtd.csv").read_text()
    assert {int(r["seed"]) for r in rows_of(tmp_path / "fig1b_pst_gtd.csv")} == {1000, 1001}
    paper = load_paper(quick=True)
    records = [r for m in figure_methods(paper, "fig1b") for s in (1000, 1001)
               for r in run_seed_fast(figure_config(paper, "fig1b", method=m), m, s).records]
    assert text == csv_text(CURVE_COLUMNS, records)
    run_info = json.loads((tmp_path / "run.json").read_text())
    assert (run_info["seed_start"], run_info["seeds"]) == (1000, 2)
    assert "--seed-start 1000" in run_info["command"]
    assert json.loads((tmp_path / "parameters.json").read_text())["fig1b"]["seeds"] == [1000, 1001]
    report = (tmp_path / "results.md").read_text()
    assert "2 seeds (1000-1001)" in report and "the first seed is 1000" in report
    assert not (tmp_path / "fig4_pst_uavs.csv").exists()


def tiny_fig4_config(tmp_path: Path, **fig4: object) -> Path:
    """The shipped paper config with a small Fig. 4 (changes in `fig4`), written to a file."""
    paper = yaml.safe_load(paper_text())
    paper["fig4"].update({"n_uavs": [2, 6], "methods": ["independent", "mar"], "seeds": 2,
                          "run": {"steps": 300, "eval_every": 150, "eval_episodes": 2,
                                  "eval_max_steps": 60}, **fig4})
    path = tmp_path / "paper.yaml"
    path.write_text(yaml.safe_dump(paper))
    return path


def test_only_fig4_runs_pst_with_each_number_of_uavs(tmp_path: Path) -> None:
    """`--only fig4` from a config's fig4 section: its UAV counts, methods (in its order) and
    seeds (from --seed-start); a row equals the direct run of PST with that many UAVs."""
    config = tiny_fig4_config(tmp_path)
    out = tmp_path / "out"
    result = reproduce("--out", str(out), "--config", str(config), "--only", "fig4",
                       "--seed-start", "7")
    assert result.returncode == 0, result.stdout + result.stderr
    assert sorted(p.name for p in out.glob("*.csv")) == ["fig4_pst_uavs.csv"]
    assert (out / "fig4_pst_uavs.png").stat().st_size > 0
    rows = rows_of(out / "fig4_pst_uavs.csv")
    assert tuple(rows[0]) == FIG4_COLUMNS
    assert list(dict.fromkeys((r["n_uavs"], r["method"], r["seed"]) for r in rows)) == [
        (n, m, s) for n in ("2", "6") for m in ("independent", "mar") for s in ("7", "8")]
    cfg = figure_config(load_paper(config), "fig1b", seeds=2, method="mar",
                        run={"steps": 300, "eval_every": 150, "eval_episodes": 2,
                             "eval_max_steps": 60}, domain_params={"n_uavs": 6})
    expected = [{"n_uavs": 6, **r} for r in run_seed_fast(cfg, "mar", 8).records]
    mine = [r for r in rows if (r["n_uavs"], r["method"], r["seed"]) == ("6", "mar", "8")]
    assert csv_text(FIG4_COLUMNS, expected).splitlines()[1:] == [
        ",".join(r[c] for c in FIG4_COLUMNS) for r in mine]
    report = (out / "results.md").read_text()
    assert "## Fig. 4" in report and "| 6 | 729 | mar |" in report
    assert "## Fig. 1" not in report and "## Summary" not in report


def test_the_methods_are_those_the_config_lists() -> None:
    """A figure's own `methods` (in its order) over the config's; Fig. 4's own; any method
    the learners know is planned (a new one, e.g. joint, needs no change in the plan)."""
    paper = load_paper(quick=True)
    paper["figures"]["fig1b"]["methods"] = ["independent", "mar"]
    paper["fig4"]["methods"] = ["plain"]
    paper["seed_start"] = 5
    tasks = plan(paper, ["fig1b", "fig1c", "fig4"], batch_seeds=2)
    by_group = {}
    for t in tasks:
        by_group.setdefault(t.group, []).append((t.method, t.seeds))
    assert by_group["fig1b"] == [("independent", (5, 6)), ("independent", (7,)),
                                 ("mar", (5, 6)), ("mar", (7,))]
    assert [m for m, _ in by_group["fig1c"]] == ["mar", "mar", "independent", "independent",
                                                 "plain", "plain"]
    assert [g for g in by_group if g.startswith("fig4")] == [
        f"fig4:n_uavs={n}" for n in (2, 3, 4, 6)]
    assert {m for g, v in by_group.items() if g.startswith("fig4") for m, _ in v} == {"plain"}
    for method in METHODS:
        one = copy.deepcopy(paper)
        one["figures"]["fig1b"]["methods"] = [method]
        one["fig4"]["methods"] = [method]
        assert {t.method for t in plan(one, ["fig1b", "fig4"])} == {method}


@pytest.mark.parametrize(("change", "message"), [
    # (in the quick section, which sets its own n_uavs and is what the check below runs)
    ({"quick": {"fig4": {"n_uavs": [2, 2]}}},
     "'fig4.n_uavs' must be a list of distinct positive integers"),
    ({"quick": {"fig4": {"n_uavs": [0]}}},
     "'fig4.n_uavs' must be a list of distinct positive integers"),
    ({"fig4": {"methods": ["mar", "best"]}}, "unknown method 'best' in 'fig4.methods'"),
    ({"fig4": {"figure": "fig1c"}}, "'fig4.figure' must be a PST figure"),
    ({"quick": {"fig4": {"seeds": 0}}},
     "fig4 (n_uavs 2): figure 'fig1b': 'seeds' must be a positive"),
    ({"figures": {"fig1b": {"methods": []}}}, "'figures.fig1b.methods' in the paper config "
                                              "must be a list of methods"),
    ({"seed_start": -1}, "'seed_start' must be an integer >= 0"),
    ({"fig2": {"methods": ["plain"]}, "figures": {"fig1c": {"methods": ["mar"]}}},
     "'fig2.methods' lists plain, which fig1c does not run"),
])
def test_a_bad_paper_config_is_one_clear_error(tmp_path: Path, change: dict,
                                               message: str) -> None:
    """Refused while planning, before any run or file (the command prints the message as one
    line, exit 2: checked once below)."""
    paper = yaml.safe_load(paper_text())
    for key, value in change.items():
        if isinstance(value, dict) and isinstance(paper.get(key), dict):
            for k, v in value.items():
                paper[key][k] = {**paper[key][k], **v} if isinstance(v, dict) else v
        else:
            paper[key] = value
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(paper))
    with pytest.raises(ValueError) as err:
        run_reproduction(tmp_path / "out", quick=True, config=path, show_progress=False)
    assert message in str(err.value) and "\n" not in str(err.value), str(err.value)
    assert not (tmp_path / "out" / "run.json").exists()


def test_a_config_of_before_fig4_runs_the_rest_and_refuses_only_fig4(tmp_path: Path) -> None:
    paper = yaml.safe_load(paper_text())
    del paper["fig4"]
    path = tmp_path / "before_fig4.yaml"
    path.write_text(yaml.safe_dump(paper))
    loaded = load_paper(path)
    assert selected_parts(loaded) == [p for p in PARTS if p != "fig4"]
    assert selected_parts(load_paper()) == list(PARTS)
    assert selected_parts(loaded, ["sweep", "fig1a"]) == ["fig1a", "sweep"]
    result = reproduce("--out", str(tmp_path / "out"), "--config", str(path), "--only", "fig4")
    assert result.returncode == 2 and result.stderr.strip().splitlines() == [
        "marl-ros reproduce: error: the paper config has no 'fig4' mapping (n_uavs, seeds, "
        "run, methods)"], result.stderr
    assert not (tmp_path / "out").exists()


def test_bad_seed_start_and_config_are_one_line_each(tmp_path: Path) -> None:
    result = reproduce("--out", str(tmp_path), "--quick", "--seed-start", "-1")
    assert result.returncode == 2 and "--seed-start must be >= 0, got -1" in result.stderr
    assert not any(tmp_path.iterdir())
    config = tiny_fig4_config(tmp_path, n_uavs=[3, 3])
    result = reproduce("--out", str(tmp_path / "out"), "--config", str(config))
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1
    assert "'fig4.n_uavs' must be a list of distinct positive integers, got [3, 3]" in \
        result.stderr


def test_reached_cap_counts_the_episodes_that_ended_by_the_cap() -> None:
    """A Theta of zeros on the helicopter: every episode survives a cap of 5 steps and none the
    domain's 6,000; one episode that crashes at step L reached a cap of L - 1, not one of L (a
    crash on the cap's step is a terminal state)."""
    cfg = load_paper()["figures"]["fig1c"]
    params = cfg["domain_params"]
    env = make_env({"domain": "helicopter", "domain_params": params})
    features = features_for(env, cfg["features"])
    sizes = env.sub_action_sizes
    theta = np.zeros((features.n_features * max(sizes), len(sizes)))

    def evaluation(episodes: int, cap: int | None) -> tuple[float, float]:
        ev = greedy_evaluation(theta, "helicopter", params, seed=0, episodes=episodes,
                               max_steps=cap, features=features)
        return ev.mean_length, ev.reached_cap

    assert evaluation(3, 5) == (5.0, 1.0)
    length, reached = evaluation(3, None)
    assert length < 6000 and reached == 0.0
    crash, reached = evaluation(1, None)
    assert reached == 0.0 and crash > 2
    assert evaluation(1, int(crash) - 1) == (crash - 1, 1.0)
    assert evaluation(1, int(crash)) == (crash, 0.0)
