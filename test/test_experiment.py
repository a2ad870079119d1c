"""`marl-ros experiment` end to end at small size for every domain: outputs exist and agree with
each other, the same command gives the same curves.csv (whatever --jobs), evaluation does not
change training, and bad input is refused clearly."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from marl_ros.cli import main
from marl_ros.core.features import make_features
from marl_ros.errors import UserError
from marl_ros.experiments.config import parse_sets, resolve_config, set_params
from marl_ros.experiments.plots import CURVE_COLUMNS
from marl_ros.experiments.runs import evaluate_greedy, run_seed

SMALL = {
    "gridworld": ["--algo", "lspi", "--steps", "400", "--eval-every", "200", "--set",
                  "batch_size=200"],
    "pst": ["--algo", "gtd", "--steps", "600", "--eval-every", "200"],
    "helicopter": ["--algo", "gtd", "--steps", "300", "--eval-every", "150"],
}


def run_cli(domain: str, out: Path, *extra: str) -> int:
    config = out.parent / f"{out.name}.yaml"
    config.write_text("run:\n  eval_max_steps: 100\n")  # keep evaluation episodes short
    return main(["experiment", "--domain", domain, *SMALL[domain], "--method", "mar",
                 "--method", "independent", "--seeds", "2", "--eval-episodes", "2",
                 "--config", str(config), "--out", str(out), "--quiet", *extra])


@pytest.mark.parametrize("domain", ["gridworld", "pst", "helicopter"])
def test_experiment_command_writes_consistent_outputs(domain: str, tmp_path: Path) -> None:
    out = tmp_path / domain
    assert run_cli(domain, out) == 0
    for name in ("curves.csv", "omega.npz", "summary.json", "curve.png", "omega.png"):
        assert (out / name).stat().st_size > 0, name
    with open(out / "curves.csv", newline="") as handle:
        reader = csv.reader(handle)
        header = next(reader)
        rows = [dict(zip(header, r, strict=True)) for r in reader]
    assert tuple(header) == CURVE_COLUMNS
    steps = sorted({int(r["step"]) for r in rows})
    assert steps[0] == 0 and len(rows) == 2 * 2 * len(steps)
    assert {(r["method"], r["seed"]) for r in rows} == {
        (m, s) for m in ("mar", "independent") for s in ("0", "1")}
    omegas = np.load(out / "omega.npz")
    summary = json.loads((out / "summary.json").read_text())
    for method in ("mar", "independent"):
        for seed in (0, 1):
            om = omegas[f"{method}_seed{seed}"]
            np.testing.assert_array_equal(omegas[f"{method}_seed{seed}_steps"], steps)
            mine = [r for r in rows if r["method"] == method and r["seed"] == str(seed)]
            sums = [float(r["omega_abs_sum"]) for r in mine]
            np.testing.assert_allclose(sums, np.abs(om).sum(axis=(1, 2)), rtol=1e-12)
            np.testing.assert_allclose(np.trace(om, axis1=1, axis2=2), 1.0, atol=1e-12)
        finals = [float(r["eval_return"]) for r in rows
                  if r["method"] == method and int(r["step"]) == steps[-1]]
        stats = summary["methods"][method]
        assert stats["final_return_mean"] == pytest.approx(np.mean(finals))
        assert stats["final_return_ci95"] >= 0
    np.testing.assert_array_equal(omegas["independent_seed0"][-1], np.eye(omegas[
        "independent_seed0"].shape[1]) / omegas["independent_seed0"].shape[1])
    params = summary["parameters"]
    assert params["domain"] == domain and params["seeds"] == [0, 1]
    assert params["eval_max_steps"] == 100
    assert set(params["hyper"]) >= ({"batch_size"} if domain == "gridworld" else {"alpha"})
    assert summary["versions"]["numpy"] == np.__version__
    assert summary["wall_time_s"] > 0 and "mar_minus_independent" in summary["comparisons"]


def test_same_command_same_curves_whatever_the_jobs(tmp_path: Path) -> None:
    assert run_cli("pst", tmp_path / "a", "--jobs", "2") == 0
    assert run_cli("pst", tmp_path / "b") == 0
    assert (tmp_path / "a" / "curves.csv").read_bytes() == (tmp_path / "b" /
                                                            "curves.csv").read_bytes()


def test_seed_start_shifts_the_seeds(tmp_path: Path) -> None:
    assert run_cli("gridworld", tmp_path / "s", "--seed-start", "5") == 0
    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert summary["parameters"]["seeds"] == [5, 6]


def test_evaluation_does_not_change_training() -> None:
    """The ROS run has no evaluation and must match: training with frequent evaluations ends in
    the same Theta as training with one at the end."""
    for domain, algo in (("pst", "gtd"), ("gridworld", "lspi")):
        thetas = []
        for every in (50, 1000):
            cfg = resolve_config(domain, algo, overrides={"batch_size": 200} if algo == "lspi"
                                 else None,
                                 run={"steps": 1000, "eval_every": every, "eval_episodes": 2,
                                      "eval_max_steps": 50})
            thetas.append(run_seed(cfg, "mar", 3).theta)
        np.testing.assert_array_equal(thetas[0], thetas[1])


def test_evaluating_a_theta_snapshot_matches_the_agent() -> None:
    cfg = resolve_config("gridworld", "gtd",
                         run={"steps": 3000, "eval_every": 3000, "eval_episodes": 3})
    run = run_seed(cfg, "mar", 0)
    final = run.records[-1]
    again = evaluate_greedy(run.theta, "gridworld", seed=0, episodes=3,
                            features=make_features("gridworld"))
    assert again == (final["eval_return"], final["eval_length"])
    other_seed = evaluate_greedy(run.theta, "gridworld", seed=1, episodes=3,
                                 features=make_features("gridworld"))
    assert np.isfinite(other_seed[0])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--steps", "0"], "steps"),
        (["--eval-every", "-5"], "eval_every"),
        (["--set", "alpha=-1"], "alpha"),
        (["--set", "alpha"], "KEY=VALUE"),
        (["--set", "no_such_knob=1"], "no_such_knob"),
        (["--config", "/nonexistent/cfg.yaml"], "cannot read"),
        (["--jobs", "0"], "jobs"),
    ],
)
def test_bad_input_is_one_clear_line_and_exit_2(args: list[str], message: str, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["experiment", "--domain", "pst", "--algo", "gtd", "--out",
                 str(tmp_path / "x"), "--quiet", *args])
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "x").exists()


def test_bad_yaml_config_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("run: [unclosed\n")
    code = main(["experiment", "--domain", "pst", "--out", str(tmp_path / "x"), "--config",
                 str(bad), "--quiet"])
    assert code == 2 and "not valid YAML" in capsys.readouterr().err


def test_set_values_are_yaml_and_checked_against_the_learner() -> None:
    sets = ["alpha=0.05", "regularizer_step=implicit", "omega_every=3", "alpha=0.25"]
    assert parse_sets(sets, set_params("gtd")) == {
        "alpha": 0.25, "regularizer_step": "implicit", "omega_every": 3}
    assert parse_sets(["anything=[1, 2]"]) == {"anything": [1, 2]}  # no params: no checks
    with pytest.raises(UserError, match=r"^--set omega_every=1.5: omega_every must be an "
                                        r"integer in \[1, inf\), got 1.5$"):
        parse_sets(["omega_every=1.5"], set_params("gtd"))
    with pytest.raises(UserError, match="unknown key 'method'"):  # --method says that
        parse_sets(["method=plain"], set_params("gtd"))


SET_ERRORS = [
    ("alpha=abc", "--set alpha=abc: alpha must be a number in (0, inf), got 'abc'"),
    ("alpha", "--set needs KEY=VALUE, got 'alpha'"),
    ("no_such_knob=1", "--set no_such_knob=1: unknown key 'no_such_knob'; valid: epsilon,"),
    ("alpha=[1", "--set alpha=[1: '[1' is not a YAML value"),
]


@pytest.mark.parametrize("command", [
    ["experiment", "--domain", "pst", "--quiet"],
    ["launch", "--domain", "pst", "--quiet"],
    ["learn-offline", "never-read.mcap"],
])
def test_every_command_reads_set_the_same_way(command: list[str], tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """experiment, launch and learn-offline share one --set parser: the same errors, before
    anything runs or is written."""
    out = tmp_path / "x"
    for item, message in SET_ERRORS:
        code = main([*command, "--algo", "gtd", "--out", str(out), "--set", "epsilon=0.2",
                     "--set", item])
        err = capsys.readouterr().err
        assert code == 2 and message in err and err.count("\n") == 1, err
    assert not out.exists()
