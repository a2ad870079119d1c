"""The executables' command lines, as a user types them (the console scripts of this
environment; test_ros2_cli.py repeats the main cases through `ros2 run`): `--help` lists every
declared parameter and starts nothing, an argument rcl cannot parse is one line and exit
status 2, a parameter the node does not declare gets a warning naming the closest one, and a
number written as the wrong ROS type is refused showing the user's own value retyped."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from cli_helpers import run_all

from marl_ros.core.learners import ALGOS, learner_params
from marl_ros.recording.recorder import RECORDER_PARAMS
from marl_ros.recording.replay import REPLAY_PARAMS
from marl_ros.ros.learner_node import LEARNER_PARAMS
from marl_ros.ros.node_common import ROS_TYPE_NAMES
from marl_ros.ros.procs import spawn, stop, wait_for
from marl_ros.ros.sim_node import SIM_PARAMS
from marl_ros.sims import DOMAINS

BIN = Path(sys.executable).parent


def declared_specs(executable: str) -> list:
    """Every parameter `executable` can declare, from the specs the nodes declare."""
    if executable.endswith("_sim"):
        return [*DOMAINS[executable.removesuffix("_sim")].PARAMETERS, *SIM_PARAMS]
    if executable == "learner":
        return [*LEARNER_PARAMS, *(spec for algo in ALGOS for spec in learner_params(algo))]
    return list({"recorder": RECORDER_PARAMS, "replay": REPLAY_PARAMS}[executable])


EXECUTABLES = ("gridworld_sim", "pst_sim", "helicopter_sim", "learner", "recorder", "replay")


def test_help_lists_every_parameter_with_type_range_default_and_meaning(ros_env):
    commands = [[str(BIN / exe), flag] for exe in EXECUTABLES for flag in ("--help", "-h")]
    for (exe, flag), result in zip([(c[0], c[1]) for c in commands], run_all(commands, ros_env),
                                   strict=True):
        name = Path(exe).name
        assert result.returncode == 0, (name, flag, result.stderr)
        assert "[INFO]" not in result.stdout + result.stderr, "--help must not start the node"
        text = " ".join(result.stdout.split())  # descriptions are wrapped
        for spec in declared_specs(name):
            assert f" {spec.name} (" in text, (name, spec.name)
            assert ROS_TYPE_NAMES[spec.kind] in text
            assert " ".join(spec.description.split()) in text, (name, spec.name)
            if spec.kind in (int, float):
                assert spec.range_text() in text, (name, spec.name)


def test_help_shows_defaults_as_written_after_p():
    result = subprocess.run([str(BIN / "gridworld_sim"), "--help"], capture_output=True,
                            text=True, timeout=60)
    assert "noise  (double, a number in [0, 1], default 0.1)" in result.stdout
    assert "mode  (string, one of 'lockstep', 'realtime', default lockstep)" in result.stdout
    assert "seed  (integer, an integer in [0, 4294967295], default 0)" in result.stdout
    assert "usage: gridworld_sim [-h] [--ros-args" in result.stdout
    learner = subprocess.run([str(BIN / "learner"), "-h"], capture_output=True, text=True,
                             timeout=60).stdout
    assert "wait_for_all_sims  (bool, default false)" in learner
    assert "more hyper-parameters with algo:=lspi:" in learner
    assert "batch_size  (integer, an integer in [1, inf), default 1000)" in learner


def test_sim_node_module_help_lists_the_domains_and_a_domain_its_parameters(ros_env):
    module = [sys.executable, "-m", "marl_ros.ros.sim_node"]
    alone, short, domain, bad = run_all(
        [[*module, "--help"], [*module, "-h"], [*module, "pst", "--help"], [*module, "maze"]],
        ros_env)
    for result in (alone, short):
        assert result.returncode == 0 and not result.stderr, result.stderr
        assert result.stdout.startswith("usage: python -m marl_ros.ros.sim_node "
                                        "{gridworld,pst,helicopter}")
        for name in DOMAINS:
            assert re.search(rf"^  {name} +{name}_sim$", result.stdout, re.M), result.stdout
        assert "`<domain>_sim --help`" in result.stdout
    assert domain.returncode == 0 and domain.stdout.startswith("usage: pst_sim [-h]")
    assert " n_uavs  (integer, " in domain.stdout
    assert bad.returncode == 2 and bad.stderr.startswith("usage: python -m marl_ros.ros.sim_node")


# (executable, extra arguments before --ros-args, ROS arguments, what the one line says)
BAD_ARGUMENTS = [
    ("gridworld_sim", [], ["-p", "noise=0.2"],
     "gridworld_sim: error: cannot parse the parameter override rule '-p noise=0.2' after "
     "--ros-args (write -p NAME:=VALUE, e.g. -p noise:=0.2)"),
    ("pst_sim", [], ["--params-file", "/no/such/params.yaml"],
     "pst_sim: error: parameter file '/no/such/params.yaml' (--params-file) does not exist"),
    ("helicopter_sim", [], ["--help"],
     "helicopter_sim: error: unknown ROS argument --help after --ros-args (-h/--help goes "
     "before --ros-args)"),
    ("learner", [], ["-r", "sims"],
     "learner: error: cannot parse the remap rule '-r sims' after --ros-args (write "
     "-r FROM:=TO, e.g. -r __ns:=/sim0)"),
    ("learner", [], ["--params-file", "BAD_YAML"],
     "learner: error: cannot read parameter file 'BAD_YAML' (--params-file): "),
    ("learner", [], ["--log-level", "loud"],
     "learner: error: cannot parse the ROS arguments: Couldn't parse log level: "
     "'--log-level loud'"),
    ("recorder", ["-o", "OUT"], ["-p", "max_chunk_age=0.5"],
     "recorder: error: cannot parse the parameter override rule '-p max_chunk_age=0.5'"),
    ("replay", ["RECORDING"], ["--params-file", "/no/such/params.yaml"],
     "replay: error: parameter file '/no/such/params.yaml' (--params-file) does not exist"),
]


def test_ros_argument_errors_are_one_line_and_exit_status_2(ros_env, tmp_path):
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("learner: [ros__parameters\n")
    places = {"BAD_YAML": str(bad_yaml), "OUT": str(tmp_path / "out.mcap"),
              "RECORDING": str(tmp_path / "none.mcap")}
    commands, expected = [], []
    for exe, head, ros_args, message in BAD_ARGUMENTS:
        commands.append([str(BIN / exe), *(places.get(a, a) for a in head), "--ros-args",
                         *(places.get(a, a) for a in ros_args)])
        expected.append(message.replace("BAD_YAML", str(bad_yaml)))
    for cmd, result, message in zip(commands, run_all(commands, ros_env), expected, strict=True):
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 2, (cmd, result.stdout, result.stderr)
        assert len(lines) == 1 and lines[0].startswith(message), (cmd, result.stderr)
        assert "Traceback" not in result.stdout + result.stderr
    assert not (tmp_path / "out.mcap").exists()


def test_a_number_of_the_wrong_ros_type_is_refused_showing_the_value_retyped(ros_env):
    cases = [(["gridworld_sim", "--ros-args", "-p", "noise:=1"],
              "parameter 'noise' must be a double (write 1.0, not 1): a number in [0, 1], got 1"),
             (["pst_sim", "--ros-args", "-p", "n_uavs:=2.0"],
              "parameter 'n_uavs' must be an integer (write 2, not 2.0): an integer in [1, "),
             (["learner", "--ros-args", "-p", "epsilon:=0"],
              "parameter 'epsilon' must be a double (write 0.0, not 0): a number in [0, 1]")]
    commands = [[str(BIN / args[0]), *args[1:]] for args, _ in cases]
    for (_, message), result in zip(cases, run_all(commands, ros_env), strict=True):
        assert result.returncode == 2, result.stderr
        assert message in result.stderr and "write 2.0, not 2)" not in result.stderr
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr


@pytest.mark.parametrize("exe", ["gridworld_sim", "learner"])
def test_an_unknown_parameter_is_warned_about_with_the_closest_name(exe, ros_env, tmp_path):
    typo, meant = {"gridworld_sim": ("nosie", "noise"), "learner": ("alhpa", "alpha")}[exe]
    params = tmp_path / "params.yaml"
    # node-keyed entries: only this node's are its own, another node's are no concern of it
    params.write_text(f"{exe}:\n  ros__parameters:\n    seeed: 3\n    seed: 4\n"
                      "other_node:\n  ros__parameters:\n    nothing_here: 1\n")
    log = tmp_path / f"{exe}.log"
    with log.open("w") as handle:
        proc = spawn([str(BIN / exe), "--ros-args", "-p", f"{typo}:=0.2", "-p", "zzzz:=1",
                      "--params-file", str(params)], env=ros_env, stdout=handle.fileno())
    try:
        wait_for(lambda: log.read_text().count("[WARN]") >= 3 or proc.poll() is not None, 60,
                 f"{exe}'s warnings")
    finally:
        code = stop(proc)
    text = log.read_text()
    assert code == 0, text
    warnings = [line for line in text.splitlines() if "[WARN]" in line]
    assert len(warnings) == 3, text
    assert any(f"parameter '{typo}' is not a parameter of this node and is ignored; did you "
               f"mean '{meant}'?" in w for w in warnings), warnings
    assert any("'seeed'" in w and "did you mean 'seed'?" in w for w in warnings), warnings
    assert any("'zzzz'" in w and f"`{exe} --help` lists them" in w for w in warnings)
    assert "nothing_here" not in text
