"""Bad command lines, configs and parameter files: one line on stderr naming the key or the
path, exit status 2, and nothing started or written (launch makes OUT/logs only once every
parameter of every node has been checked: rcl reads the parameter files in process, and each
node's parameters are declared with the specs the nodes declare)."""

from __future__ import annotations

from pathlib import Path

import pytest

from marl_ros.cli import main


@pytest.fixture
def private_graph(ros_env, monkeypatch):
    """This process on the leased ROS domain (launch checks parameters in a context here)."""
    for name in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
        monkeypatch.setenv(name, ros_env[name])


def refused(capfd: pytest.CaptureFixture[str], *argv: str) -> str:
    """Run `marl-ros argv` in this process; its one line on stderr (exit status 2)."""
    code = main(list(argv))
    err = capfd.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    return err.strip()


def test_launch_refuses_bad_input_before_any_node_starts(tmp_path, private_graph, capfd):
    out = tmp_path / "run"
    launch = ["launch", "--domain", "gridworld", "--out", str(out), "--quiet"]
    existing = tmp_path / "existing"
    existing.write_text("")
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("/learner:\n  ros__parameters: [alpha: 0.1\n")

    def params_file(text: str) -> str:
        path = tmp_path / f"p{abs(hash(text))}.yaml"
        path.write_text(text)
        return str(path)

    cases = [
        ([*launch, "--set", "alpha=[1,2]"], "--set alpha=[1,2]: alpha must be a number"),
        ([*launch, "--set", "alpha=abc"], "--set alpha=abc: alpha must be a number"),
        ([*launch, "--set", "alpha=-1"], "--set alpha=-1: alpha must be a number in (0, inf)"),
        (["launch", "--domain", "gridworld", "--out", str(existing)],
         f"--out '{existing}' is a file"),
        ([*launch, "--record", "/missing_dir/x.mcap"],
         "--record '/missing_dir/x.mcap': the folder '/missing_dir' does not exist"),
        ([*launch, "--params-file", str(tmp_path / "none.yaml")], "none.yaml' is not a file"),
        ([*launch, "--params-file", str(bad_yaml)], f"cannot read parameter file '{bad_yaml}'"),
        ([*launch, "--params-file",
          params_file("/learner:\n  ros__parameters:\n    alpha: -1.0\n")],
         "node /learner: parameter 'alpha' must be a number in (0, inf), got -1.0"),
        ([*launch, "--params-file", params_file("/learner:\n  ros__parameters:\n    alpha: 1\n")],
         "node /learner: parameter 'alpha' must be a double (write 1.0, not 1)"),
        ([*launch, "--params-file", params_file("/**:\n  ros__parameters:\n    noise: 2.0\n")],
         "node /gridworld_sim: parameter 'noise' must be"),
        ([*launch, "--sims", "2", "--params-file",
          params_file("/sim1/gridworld_sim:\n  ros__parameters:\n    mode: fast\n")],
         "node /sim1/gridworld_sim: parameter 'mode' must be one of 'lockstep', 'realtime'"),
    ]
    for argv, message in cases:
        line = refused(capfd, *argv)
        assert message in line, (argv, line)
        assert not out.exists(), argv  # nothing started, nothing written


def test_experiment_refuses_bad_configs_and_outputs(tmp_path, capfd):
    existing = tmp_path / "existing"
    existing.write_text("")
    experiment = ["experiment", "--domain", "gridworld", "--quiet", "--out", str(tmp_path / "x")]

    def config(text: str) -> str:
        path = tmp_path / f"c{abs(hash(text))}.yaml"
        path.write_text(text)
        return str(path)

    cases = [
        (["experiment", "--domain", "gridworld", "--out", str(existing)],
         f"--out '{existing}' is a file"),
        ([*experiment, "--config", config("learners: [1, 2]\n")],
         "'learners' must be a mapping learner: {hyper-parameter: value}, got [1, 2]"),
        ([*experiment, "--config", config("stepz: 3\n")],
         "unknown key 'stepz'; valid: default_algo, domain_params, features, run, learners"),
        ([*experiment, "--config", config("run: {steps: 10, eval_evry: 5}\n")],
         "'run': unknown key 'eval_evry'; valid: steps, eval_every"),
        ([*experiment, "--config", config("learners: {lspi: {lambda_1: 0.1}}\n")],
         "'learners.lspi': unknown key 'lambda_1'"),
        ([*experiment, "--config", config("learners: {gtd: {alpha: -1}}\n")],
         "'learners.gtd.alpha' must be a number in (0, inf), got -1"),
        ([*experiment, "--set", "alpha=abc", "--algo", "gtd"],
         "--set alpha=abc: alpha must be a number in (0, inf), got 'abc'"),
    ]
    for argv, message in cases:
        line = refused(capfd, *argv)
        assert message in line, (argv, line)
        if "--config" in argv:
            assert f"--config '{argv[argv.index('--config') + 1]}'" in line  # names the file
    assert not (tmp_path / "x").exists()
    assert not Path("x").exists()
