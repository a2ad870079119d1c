"""The package driven with the official ros2 command-line tools (ros2cli 0.32.2, launch 3.4.3,
launch_ros 0.26.6, from ../shared/ros2-tools), as a ROS user does after `colcon build` and
`. install/setup.bash` (README "With the ros2 command line"): `ros2 run` of each sim and the
learner with `--params-file` and `-r __ns:=`, `ros2 launch` of both launch files, `ros2 param
set/get/describe`, `ros2 service call` of the learner's three services, `ros2 topic echo
--once` (/diagnostics too), `topic hz` and `topic info -v`, `ros2 node list`, `ros2 interface
show` and `ros2 pkg`. Every check reads the tools' output. conftest does not
collect this file where the tools are absent and says so in the summary."""

from __future__ import annotations

import json
import re
from pathlib import Path

import yaml
from mcap.reader import make_reader
from ros2_cli_helpers import readme_params_file

from marl_ros.core.agent import Agent
from marl_ros.experiments.config import default_config
from marl_ros.sims import DOMAINS

EXECUTABLES = ("gridworld_sim", "pst_sim", "helicopter_sim", "learner", "recorder", "replay",
               "marl-ros")
SPIN = ("--no-daemon", "--spin-time", "2")  # discovery per call: no daemon left behind
# one message, or give up (and ask again); a slow echo may also report lost messages
# (README), which would come before the message
ONCE = ("--once", "--timeout", "15", "--no-lost-messages")


def test_interface_show_and_pkg_see_the_venv_and_the_install(ros2):
    shown, executables, packages = ros2.run_all(
        ["interface", "show", "std_msgs/msg/Float64MultiArray"],
        ["pkg", "executables", "marl_ros"], ["pkg", "list"])
    assert shown.returncode == 0, shown.stderr
    lines = [line.split("#")[0].split() for line in shown.stdout.splitlines()]
    assert ["MultiArrayLayout", "layout"] in lines and ["float64[]", "data"] in lines
    assert ["MultiArrayDimension[]", "dim"] in lines
    assert set(executables.stdout.split("\n")) - {""} == {f"marl_ros {e}" for e in EXECUTABLES}
    assert {"marl_ros", "std_msgs", "rclpy"} <= set(packages.stdout.split())


def _param_value(out: str) -> str:
    """The value of `ros2 param get` ('Double value is: 0.25' -> '0.25')."""
    found = re.fullmatch(r"\w+ values? (?:is|are): (.*)", out.strip())
    assert found, out
    return found.group(1)


def _echoed(out: str) -> dict:
    """The first message `ros2 topic echo` printed (YAML, ended by '---')."""
    return yaml.safe_load(out.split("\n---")[0])


def test_ros2_run_each_sim_and_the_learner_with_params_file_and_namespace(ros2, tmp_path):
    sims_file = tmp_path / "sims.yaml"
    sims_file.write_text(
        "/**/gridworld_sim:\n  ros__parameters:\n    noise: 0.25\n    seed: 7\n"
        "/**/pst_sim:\n  ros__parameters:\n    n_uavs: 2\n    mode: realtime\n"
        "    rate_hz: 40.0\n"
        "/**/helicopter_sim:\n  ros__parameters:\n    noise_level: 0.5\n    mode: realtime\n"
        "    rate_hz: 100.0\n")  # the learner serves it while all is checked: not flat out
    learner_file = tmp_path / "helicopter.params.yaml"
    learner_file.write_text(readme_params_file())
    checkpoint = tmp_path / "heli.npz"  # checkpoint_every 0: written on ~/save_checkpoint
    started = {
        "/cli_grid/gridworld_sim": ros2.start(
            "run", "marl_ros", "gridworld_sim", "--ros-args", "--params-file", str(sims_file),
            "-r", "__ns:=/cli_grid", name="gridworld"),
        "/cli_pst/pst_sim": ros2.start(
            "run", "marl_ros", "pst_sim", "--ros-args", "-r", "__ns:=/cli_pst",
            "--params-file", str(sims_file), name="pst"),
        "/cli_heli/helicopter_sim": ros2.start(
            "run", "marl_ros", "helicopter_sim", "--ros-args", "-r", "__ns:=/cli_heli",
            "--params-file", str(sims_file), name="helicopter"),
        "/learner": ros2.start(
            "run", "marl_ros", "learner", "--ros-args", "--params-file", str(learner_file),
            "-p", "sims:=['/cli_heli']", "-p", f"checkpoint:={checkpoint}", "-p",
            "checkpoint_every:=0", name="learner"),
    }
    # the rate of the realtime pst sim, measured while the rest is checked
    hz = ros2.start("topic", "hz", "/cli_pst/observation", "--window", "40", name="hz")
    # meanwhile: argument mistakes through `ros2 run` (one line from the node, exit 2)
    typo = ros2.run("run", "marl_ros", "gridworld_sim", "--ros-args", "-p", "noise=0.2")
    assert "gridworld_sim: error: cannot parse the parameter override rule '-p noise=0.2'" in \
        typo.stderr and "Traceback" not in typo.stderr, typo.stderr
    assert typo.returncode == 2 and len(typo.stderr.strip().splitlines()) == 1, typo.stderr

    ros2.until(["node", "list", *SPIN], lambda r: set(started) <= set(r.stdout.split()), 120,
               "all four nodes in ros2 node list")
    noise, described, alpha, info, obs, omega_sum = ros2.answered(
        ["param", "get", *SPIN, "/cli_grid/gridworld_sim", "noise"],
        ["param", "describe", *SPIN, "/cli_pst/pst_sim", "n_uavs"],
        ["param", "get", *SPIN, "/learner", "alpha"],
        ["topic", "echo", *ONCE, "--full-length", *SPIN, "/cli_grid/sim_info"],
        ["topic", "echo", *ONCE, *SPIN, "/cli_heli/observation"],
        ["topic", "echo", *ONCE, *SPIN, "/omega_abs_sum"])
    # a fresh `ros2 topic info` may see an endpoint before its node's name
    # (_NODE_NAME_UNKNOWN_ on a loaded machine), or one endpoint only (a CI run saw 30 s pass
    # so): asked again until both names are known, with the deadline of `node list`
    command = ros2.until(["topic", "info", "-v", *SPIN, "/cli_heli/command"],
                         lambda r: "_NODE_NAME_UNKNOWN_" not in r.stdout
                         and r.stdout.count("Node name:") == 2, 120,
                         "both endpoints of /cli_heli/command with their node names")
    assert _param_value(noise.stdout) == "0.25"
    n_uavs = next(p for p in DOMAINS["pst"].PARAMETERS if p.name == "n_uavs")
    assert "Parameter name: n_uavs" in described.stdout and "Type: integer" in described.stdout
    assert f"Description: {n_uavs.description}" in described.stdout
    assert f"Min value: {n_uavs.low}" in described.stdout
    assert f"Max value: {n_uavs.high}" in described.stdout
    assert f"Additional constraints: {n_uavs.range_text()}" in described.stdout
    assert float(_param_value(alpha.stdout)) == default_config("helicopter")["learners"]["gtd"][
        "alpha"]
    sim_info = json.loads(_echoed(info.stdout)["data"])
    assert (sim_info["domain"], sim_info["seed"], sim_info["params"]["noise"]) == \
        ("gridworld", 7, 0.25)
    labels = [d["label"] for d in _echoed(obs.stdout)["layout"]["dim"]]
    assert labels[0] == "header[session,episode,step,terminal,truncated,run]"
    assert labels[1] == f"state[{','.join(DOMAINS['helicopter'].state_labels)}]"
    assert "A message was lost" not in obs.stdout
    assert re.search(r"Publisher count: 1\n\nNode name: learner\nNode namespace: /\n",
                     command.stdout), command.stdout
    assert re.search(r"Subscription count: 1\n\nNode name: helicopter_sim\nNode namespace: "
                     r"/cli_heli\n", command.stdout), command.stdout
    assert command.stdout.count("Reliability: RELIABLE") == 2
    assert _echoed(omega_sum.stdout)["data"] >= 1.0 - 1e-9  # sum|Omega| starts at 1 (I/N)
    control_log_lines = _learner_control(ros2, checkpoint)

    log = ros2.wait_log(hz, "average rate", 30, count=3)
    rates = sorted(float(r) for r in re.findall(r"average rate: ([0-9.]+)", log))
    # the pst sim's rate_hz from the params file (the median: a loaded machine delays ticks)
    assert abs(rates[len(rates) // 2] - 40.0) <= 10.0, log
    assert "window: 40" in log
    codes = ros2.interrupt(hz, *started.values())
    for (name, proc), code in zip(started.items(), codes[1:], strict=True):
        assert code == 0, ros2.log(proc)
        assert re.search(r"stopped .*after \d+ steps", ros2.log(proc)), (name, ros2.log(proc))
    assert "[WARN]" not in "".join(ros2.log(p) for p in started.values())
    # the installed learner loaded the kernels the venv compiled (not compiled them again)
    assert "compiled learner steps ready" in ros2.log(started["/learner"])
    for line in control_log_lines:  # each change logged with its step
        assert line in ros2.log(started["/learner"]), (line, ros2.log(started["/learner"]))


def _response(out: str, kind: str) -> tuple[bool, str]:
    """success and message of a `ros2 service call` of a std_srvs service `kind`."""
    found = re.search(rf"response:\nstd_srvs\.srv\.{kind}_Response\(success=(True|False), "
                      r"message='(.*)'\)\n", out)
    assert found, out
    return found.group(1) == "True", found.group(2)


def _described(out: str) -> dict[str, str]:
    """`ros2 param describe` of several parameters, by parameter name."""
    parts = out.split("Parameter name: ")[1:]
    return {part.split("\n")[0]: part for part in parts}


def _learner_control(ros2, checkpoint: Path) -> list[str]:
    """ros2 param set/get/describe, ros2 service call of the three services and the learner's
    status on /diagnostics, against the running helicopter learner /learner; the log lines
    the learner must have written."""
    assert not checkpoint.exists()
    wait = ("--timeout", "20")  # param set: wait for the node
    # the helicopter config's epsilon is 0.05: 0.02 is a change
    accepted, refused, described, deploy = ros2.answered(
        ["param", "set", *SPIN, *wait, "/learner", "epsilon", "0.02"],
        ["param", "set", *SPIN, *wait, "/learner", "epsilon", "2.0"],
        ["param", "describe", *SPIN, "/learner", "epsilon", "seed"],
        ["service", "call", "/learner/set_learning", "std_srvs/srv/SetBool", "{data: false}"])
    assert accepted.stdout.strip() == "Set parameter successful", accepted.stdout
    assert refused.stderr.strip() == ("Setting parameter failed: parameter 'epsilon' must be a "
                                      "number in [0, 1], got 2.0"), refused.stderr
    epsilon, seed = (_described(described.stdout)[name] for name in ("epsilon", "seed"))
    assert "Type: double" in epsilon and "(runtime: ros2 param set)" in epsilon, epsilon
    assert "Additional constraints: a number in [0, 1]" in epsilon and "Read only" not in epsilon
    assert "Type: integer" in seed and "Read only: true" in seed, seed
    assert "(read-only: the learner's generator is seeded when it is built)" in seed, seed
    deployed, deploy_text = _response(deploy.stdout, "SetBool")
    assert deployed and re.fullmatch(r"deploy \(greedy, no updates, no exploration\) from "
                                     r"step \d+", deploy_text), deploy_text
    got, saved, diagnostics = ros2.answered(
        ["param", "get", *SPIN, "/learner", "epsilon"],
        ["service", "call", "/learner/save_checkpoint", "std_srvs/srv/Trigger"],
        ["topic", "echo", *ONCE, *SPIN, "--filter", "m.status[0].name == '/learner'",
         "/diagnostics"])
    assert _param_value(got.stdout) == "0.02"
    saved_ok, saved_text = _response(saved.stdout, "Trigger")
    assert saved_ok and re.fullmatch(rf"checkpoint {re.escape(str(checkpoint))} at step \d+",
                                     saved_text), saved_text
    assert Agent.load(checkpoint).learner.hyper["epsilon"] == 0.02  # the value set above
    status = _echoed(diagnostics.stdout)["status"][0]
    values = {pair["key"]: pair["value"] for pair in status["values"]}
    # deployed (an OK level), as every status published after the call says
    assert (status["level"], status["hardware_id"], status["message"]) == \
        ("\0", "marl_ros", "deploy: greedy policy, no updates"), status
    assert (values["state"], values["diverged"], values["checkpoint"]) == \
        ("deploy", "no", str(checkpoint)), values
    assert re.fullmatch(r"\d+ steps", values["sim /cli_heli"]), values
    learning, reset = ros2.answered(
        ["service", "call", "/learner/set_learning", "std_srvs/srv/SetBool", "{data: true}"],
        ["service", "call", "/learner/reset", "std_srvs/srv/Trigger"])
    learning_ok, learning_text = _response(learning.stdout, "SetBool")
    assert learning_ok and re.fullmatch(r"learning from step \d+", learning_text), learning_text
    reset_ok, reset_text = _response(reset.stdout, "Trigger")
    assert reset_ok and re.fullmatch(r"a fresh Theta and Omega at step \d+", reset_text)
    return [f"set_learning false: {deploy_text}", f"save_checkpoint: {saved_text}",
            f"set_learning true: {learning_text}", f"reset: {reset_text}",
            "parameter epsilon: 0.05 -> 0.02 at step "]


def _channel_counts(path: Path) -> dict[str, int]:
    """Messages per topic of an MCAP file, from its summary."""
    with path.open("rb") as handle:
        summary = make_reader(handle).get_summary()
    counts = summary.statistics.channel_message_counts
    return {channel.topic: counts.get(cid, 0) for cid, channel in summary.channels.items()}


def test_ros2_launch_py_two_pst_sims_with_the_recorder(ros2, tmp_path):
    recording = tmp_path / "train.mcap"
    launch = ros2.start("launch", "marl_ros", "train.launch.py", "domain:=pst", "sims:=2",
                        "seed:=5", "record:=true", f"output:={recording}", name="launch_py")
    ros2.wait_log(launch, "[learner]: learning gtd/mar", 90)
    sims, seed1, stats = ros2.answered(["param", "get", *SPIN, "/learner", "sims"],
                                      ["param", "get", *SPIN, "/sim1/pst_sim", "seed"],
                                      ["topic", "echo", *ONCE, *SPIN, "/learner_stats"])
    assert _param_value(sims.stdout) == "['/sim0', '/sim1']"
    assert _param_value(seed1.stdout) == "6"  # sim k gets seed + k
    assert _echoed(stats.stdout)["layout"]["dim"][0]["label"].startswith("stats[steps,")
    assert ros2.interrupt_launch(launch) == 0, ros2.log(launch)
    log = ros2.log(launch)
    assert "serving '/sim0', '/sim1'" in log and "Recorded " in log, log
    counts = _channel_counts(recording)
    for topic in ("/sim0/observation", "/sim1/observation", "/sim0/command", "/sim1/command",
                  "/sim0/sim_info", "/episodes", "/learner_stats", "/omega"):
        assert counts.get(topic, 0) > 0, (topic, counts)


def test_ros2_launch_xml_three_gridworld_sims_until_the_learner_stops(ros2, tmp_path):
    params = tmp_path / "params.yaml"
    params.write_text("learner:\n  ros__parameters:\n    max_steps: 300\n"
                      "/**/gridworld_sim:\n  ros__parameters:\n    noise: 0.0\n")
    launch = ros2.start("launch", "marl_ros", "train.launch.xml", "domain:=gridworld",
                        "sims:=3", f"params_file:={params}", name="launch_xml")
    too_many = ros2.run("launch", "marl_ros", "train.launch.xml", "sims:=5")
    assert too_many.returncode == 1, too_many.stdout
    assert "train.launch.xml takes sims:=1 to 4, got 5" in too_many.stdout + too_many.stderr
    assert launch.wait(timeout=90) == 0, ros2.log(launch)  # the learner's end ends the launch
    log = ros2.log(launch)
    assert "serving '/sim0', '/sim1', '/sim2'" in log, log
    assert "[learner]: stopped (max_steps) after 300 steps" in log, log
    for k in range(3):
        assert re.search(rf"\[sim{k}\.gridworld_sim\]: gridworld sim, lockstep, seed {k}, .*"
                         r"'noise': 0\.0", log), log
        assert re.search(rf"\[sim{k}\.gridworld_sim\]: stopped after \d+ steps", log), log
    assert log.count("process has finished cleanly") == 4, log
