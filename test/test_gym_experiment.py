"""`marl-ros experiment --gym-id`: our learners on Gymnasium envs. On marl_ros/GridWorld-v0
with GridWorld's settings and basis the curves are the native `--domain gridworld` curves,
number for number, and the greedy return improves; with the Gymnasium defaults (RBFs over the
Box) PST runs; a third-party env (imported by module name) runs as users start it; bad input is
refused in one line."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from gym_helpers import CORRIDOR_ID

from marl_ros.cli import main

TEST_DIR = Path(__file__).resolve().parent
SHORT = ["--method", "mar", "--seeds", "2", "--steps", "3000", "--eval-every", "500",
         "--eval-episodes", "5", "--quiet"]


def curves(out: Path) -> list[dict[str, str]]:
    with open(out / "curves.csv", newline="") as handle:
        return list(csv.DictReader(handle))


def mean_return_at(rows: list[dict[str, str]], step: int) -> float:
    values = [float(r["eval_return"]) for r in rows if int(r["step"]) == step]
    return sum(values) / len(values)


def test_gym_gridworld_learns_and_equals_the_native_path(tmp_path: Path) -> None:
    onehot = tmp_path / "onehot.yaml"
    onehot.write_text("features:\n  name: gridworld\n")  # the native basis, configured
    native, gym = tmp_path / "native", tmp_path / "gym"
    assert main(["experiment", "--domain", "gridworld", *SHORT, "--out", str(native)]) == 0
    assert main(["experiment", "--gym-id", "marl_ros/GridWorld-v0", "--domain", "gridworld",
                 "--config", str(onehot), *SHORT, "--out", str(gym)]) == 0
    a, b = curves(native), curves(gym)
    assert {r["domain"] for r in b} == {"marl_ros/GridWorld-v0"}
    drop = lambda rows: [{k: v for k, v in r.items() if k != "domain"} for r in rows]  # noqa: E731
    assert drop(a) == drop(b)  # the same numbers, evaluation point by evaluation point
    assert mean_return_at(b, 3000) > 0.9 > mean_return_at(b, 0)  # it learns to reach the goal
    summary = json.loads((gym / "summary.json").read_text())
    assert summary["parameters"]["gym_id"] == "marl_ros/GridWorld-v0"


def test_gym_pst_runs_with_the_gymnasium_defaults(tmp_path: Path) -> None:
    out = tmp_path / "pst"
    assert main(["experiment", "--gym-id", "marl_ros/PST-v0", "--method", "mar",
                 "--method", "independent", "--seeds", "1", "--steps", "600",
                 "--eval-every", "300", "--eval-episodes", "1", "--quiet", "--out",
                 str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    params = summary["parameters"]
    assert (params["algo"], params["features"], params["gym_id"]) == ("gtd", {},
                                                                        "marl_ros/PST-v0")
    rows = curves(out)
    assert len(rows) == 2 * 3 and {r["method"] for r in rows} == {"mar", "independent"}
    assert summary["methods"]["mar"]["final_omega_abs_sum_mean"] > 1.0  # Omega was learned


def test_third_party_env_runs_as_users_start_it(tmp_path: Path) -> None:
    out = tmp_path / "corridor"
    env = dict(os.environ, PYTHONPATH=str(TEST_DIR))  # where the third party's module lives
    script = Path(sys.executable).parent / "marl-ros"
    run = subprocess.run([str(script), "experiment", "--gym-id", f"gym_helpers:{CORRIDOR_ID}",
                          "--method", "mar", "--seeds", "2", "--steps", "1000", "--eval-every",
                          "500", "--eval-episodes", "3", "--quiet", "--out", str(out)],
                         env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "final greedy return" in run.stdout
    rows = curves(out)
    assert len(rows) == 2 * 3
    assert all(0 < float(r["eval_length"]) <= 60 for r in rows)  # the env's TimeLimit of 60


@pytest.mark.parametrize("args, message", [
    ([], "give --domain or --gym-id"),
    (["--gym-id", "Nope-v3"], "Gymnasium id 'Nope-v3': Environment `Nope` doesn't exist"),
    (["--gym-id", "Pendulum-v1"], "the action space must be MultiDiscrete"),
    (["--gym-id", "marl_ros/PST-v0", "--config", "{cfg}"],
     "parameter 'n_uavs' must be an integer in [1, 16], got 40"),
])
def test_bad_gym_runs_are_refused_in_one_line(args: list[str], message: str, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("domain_params:\n  n_uavs: 40\n")
    out = tmp_path / "x"
    code = main(["experiment", *[a.replace("{cfg}", str(cfg)) for a in args], "--quiet",
                 "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and message in err and err.count("\n") == 1, err
    assert not out.exists()
