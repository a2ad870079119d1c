"""The tuning protocol (`marl-ros tune`): the same grid for every method on the tuning seeds, the
scores written per point and seed, and the best point chosen from them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from marl_ros.experiments.reproduce.plan import figure_config, load_paper
from marl_ros.experiments.runs import run_seed
from marl_ros.experiments.tables import read_csv
from marl_ros.experiments.tuning import apply_settings, grid_points, report_lines, run_score, tune

STUDY = {
    "figure": "fig1b",
    "methods": ["mar", "independent"],
    "set": {"features": {"name": "pst_pairs", "pairs": ["locations"]}, "steps": 600,
            "eval_every": 300, "eval_episodes": 2, "eval_max_steps": 50},
    "method_set": {"independent": {"hyper.target": "greedy"}},
    "grid": {"hyper.alpha": [0.01, 0.03], "hyper.epsilon": [0.1, 0.3]},
}


@pytest.fixture(scope="module")
def tuned(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("tuning")
    config = out / "tuning.yaml"
    config.write_text(yaml.safe_dump({"seed_start": 100, "seeds": 2, "score_points": 2,
                                      "studies": {"toy": STUDY}}))
    return out, tune(out, config=config)


def test_every_method_gets_the_same_grid_on_the_tuning_seeds(tuned):
    out, chosen = tuned
    rows = read_csv(out / "tuning_toy.csv")
    assert len(rows) == 2 * 4 * 2  # methods x points x seeds
    for method in STUDY["methods"]:
        mine = [r for r in rows if r["method"] == method]
        assert sorted({r["seed"] for r in mine}) == ["100", "101"]
        assert sorted({r["params"] for r in mine}) == sorted(
            json.dumps(p, sort_keys=True) for p in grid_points(STUDY["grid"]))
    assert chosen["seeds"] == [100, 101]


def test_the_best_point_is_the_highest_mean_score(tuned):
    out, chosen = tuned
    rows = read_csv(out / "tuning_toy.csv")
    for method, best in chosen["studies"]["toy"].items():
        means = {}
        for r in rows:
            if r["method"] == method:
                means.setdefault(int(r["point"]), []).append(float(r["score"]))
        means = {k: sum(v) / len(v) for k, v in means.items()}
        assert best["best_point"] == max(sorted(means), key=lambda k: means[k])
        assert best["best_score"] == pytest.approx(means[best["best_point"]], rel=1e-12)
    assert json.loads((out / "tuning.json").read_text()) == chosen


def test_a_score_is_the_run_the_settings_describe(tuned):
    out, _ = tuned
    row = next(r for r in read_csv(out / "tuning_toy.csv")
               if r["method"] == "independent" and r["point"] == "3" and r["seed"] == "101")
    cfg = apply_settings(figure_config(load_paper(), "fig1b"), STUDY["set"])
    cfg = apply_settings(cfg, {**STUDY["method_set"]["independent"], **json.loads(row["params"])})
    run = run_seed(cfg, "independent", 101)
    assert float(row["score"]) == run_score(run.records, 2)
    assert cfg["hyper"]["target"] == "greedy" and cfg["hyper"]["alpha"] == 0.03


def test_bad_settings_are_one_line_errors(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"studies": {"x": {**STUDY, "grid": {"hyper.nosuch": [1]}}}}))
    marl = [sys.executable, "-m", "marl_ros.cli", "tune", "--out", str(tmp_path / "o")]
    for extra, needle in (([], "nosuch"), (["--only", "y"], "unknown tuning study y")):
        done = subprocess.run([*marl, "--config", str(bad), *extra], capture_output=True,
                              text=True, timeout=120)
        assert done.returncode == 2, done.stderr
        assert needle in done.stderr and "Traceback" not in done.stderr
        assert len(done.stderr.strip().splitlines()) == 1, done.stderr
    with pytest.raises(ValueError, match="unknown tuning setting 'nosuch.x'"):
        apply_settings({"hyper": {}}, {"nosuch.x": 1})
    coupled = {"variant.step": {"hyper.step_size": "boyan", "hyper.alpha": 0.8}}
    assert apply_settings({"hyper": {"alpha": 0.1}}, coupled)["hyper"] == {
        "step_size": "boyan", "alpha": 0.8}
    with pytest.raises(ValueError, match="'variant.step' must be a mapping"):
        apply_settings({"hyper": {}}, {"variant.step": 1})


def test_method_hyper_gives_each_method_its_tuned_values_under_the_groups_own():
    """A figure's `method_hyper` (where the tuned values go) reaches that method's runs of the
    figure, of Fig. 4 and of the sweep; the sweep's own values still win over it."""
    from marl_ros.experiments.reproduce.plan import plan

    paper = load_paper(quick=True)
    paper["figures"]["fig1b"]["method_hyper"] = {"independent": {"alpha": 0.07, "epsilon": 0.2}}
    tasks = plan(paper, ["fig1b", "fig4", "sweep"])
    seen = set()
    for task in tasks:
        if task.cfg["domain"] != "pst":
            continue
        hyper = task.cfg["hyper"]
        if task.method == "independent":
            assert hyper["epsilon"] == 0.2
            if not task.group.startswith("sweep:"):  # a sweep cell sets its own alpha
                assert hyper["alpha"] == 0.07
        else:
            assert hyper["epsilon"] == paper["figures"]["fig1b"]["hyper"]["epsilon"]
        seen.add((task.group.split(":")[0], task.method))
    assert {("fig1b", "independent"), ("fig4", "independent"), ("sweep", "independent"),
            ("fig1b", "mar")} <= seen
    paper["figures"]["fig1b"]["method_hyper"] = {"nosuch": {}}
    with pytest.raises(ValueError, match="'method_hyper' must map methods"):
        plan(paper, ["fig1b"])


def test_studies_run_one_at_a_time_add_up_in_tuning_json(tuned, tmp_path):
    out, chosen = tuned
    config = tmp_path / "two.yaml"
    two = {**STUDY, "methods": ["plain"], "grid": {"hyper.alpha": [0.02]}}
    config.write_text(yaml.safe_dump({"seed_start": 100, "seeds": 2, "score_points": 2,
                                      "studies": {"toy": STUDY, "other": two}}))
    both = tune(out, only=["other"], config=config)
    assert set(both["studies"]) == {"toy", "other"}
    assert both["studies"]["toy"] == chosen["studies"]["toy"]
    lines = "\n".join(report_lines(out))
    assert "### toy" in lines and "### other" in lines and lines.count("**") >= 2 * 3


@pytest.mark.parametrize(("domain", "name"), [("pst", "pst_team"),
                                              ("helicopter", "helicopter_tiles")])
def test_the_shipped_learning_configs_are_paper_yamls_figures(domain, name):
    """configs/pst_team.yaml and helicopter_tiles.yaml give `marl-ros experiment` the features
    and learner settings of paper.yaml's fig1b / fig1c (their tuned mar values), and run."""
    from importlib import resources

    from marl_ros.experiments.config import resolve_config

    text = resources.files("marl_ros.configs").joinpath(f"{name}.yaml").read_text()
    cfg = resolve_config(domain, "gtd", file_config=yaml.safe_load(text),
                         run={"steps": 300, "eval_every": 300, "eval_episodes": 1,
                              "eval_max_steps": 50})
    fig = figure_config(load_paper(), {"pst": "fig1b", "helicopter": "fig1c"}[domain],
                        method="mar")
    assert cfg["features"] == fig["features"]
    for key in ("alpha", "epsilon", "step_size", "target", "lambda1", "lambda2"):
        assert cfg["hyper"][key] == fig["hyper"][key], key
    assert cfg["hyper"].get("rewards", "own") == fig["hyper"].get("rewards", "own")
    assert len(run_seed(cfg, "mar", 0).records) == 2
