"""Node start-up as users do it: a parameter out of range or of the wrong type is refused with
a message naming the parameter and its range (non-zero exit), and an executable installed by
`colcon build` runs from the install with `--ros-args -p ...` and a remapped namespace."""

from __future__ import annotations

import json
import signal
import subprocess

from ros_helpers import LEARNER, SIM
from std_msgs.msg import String

from marl_ros.ros import messages, topics
from marl_ros.ros.procs import python_cmd, spawn, stop

REFUSALS = [
    (SIM, ["gridworld", "-p", "noise:=2.0"],
     "parameter 'noise' must be a number in [0, 1], got 2.0"),
    (SIM, ["gridworld", "-p", "noise:=hello"],
     "parameter 'noise' must be a double: a number in [0, 1], got 'hello'"),
    (SIM, ["pst", "-p", "n_uavs:=0"], "parameter 'n_uavs' must be an integer in [1, "),
    (SIM, ["helicopter", "-p", "mode:=fast"],
     "parameter 'mode' must be one of 'lockstep', 'realtime', got 'fast'"),
    (SIM, ["gridworld", "-p", "rate_hz:=0.0"],
     "parameter 'rate_hz' must be a number in (0, 1000], got 0.0"),
    (SIM, ["gridworld", "-p", "map:=no-such-map"], "parameter 'map' must name a shipped map"),
    (LEARNER, ["-p", "alpha:=-0.5"], "parameter 'alpha' must be a number in (0, inf), got -0.5"),
    (LEARNER, ["-p", "epsilon:=1"], "parameter 'epsilon' must be a double"),
    (LEARNER, ["-p", "algo:=sarsa"], "parameter 'algo' must be one of 'gtd', 'gq', 'lspi'"),
    (LEARNER, ["-p", "algo:=lspi", "-p", "batch_size:=0"],
     "parameter 'batch_size' must be an integer in [1, inf), got 0"),
    (LEARNER, ["-p", "resume_from:=/no/such/checkpoint.npz"],
     "parameter 'resume_from': cannot load agent checkpoint '/no/such/checkpoint.npz'"),
    (LEARNER, ["-p", "features_params:='{oops'"], "parameter 'features_params' must be a JSON"),
    (LEARNER, ["-p", "checkpoint:=[1]"], "parameter 'checkpoint' must be a string, got [1]"),
    (LEARNER, ["-p", "sims:=['/a', '/a']"], "parameter 'sims' lists a namespace twice"),
]


def test_bad_parameters_are_refused_naming_the_parameter_and_its_range(ros_env):
    started = []
    try:
        for module, args, _ in REFUSALS:  # all at once: each only starts and refuses
            head, rest = (args[:1], args[1:]) if module == SIM else ([], args)
            started.append(spawn(python_cmd(module, *head, "--ros-args", *rest), env=ros_env,
                                 stderr=subprocess.PIPE))
        for proc, (_, args, message) in zip(started, REFUSALS, strict=True):
            out, err = proc.communicate(timeout=60)
            assert proc.returncode == 2, (args, out, err)
            assert message in err, (args, err)
            assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    finally:
        for proc in started:
            stop(proc)


def test_an_installed_executable_runs_with_parameters_and_a_remapped_namespace(
        colcon_install, ros_env, probe):
    exe = colcon_install.executable("gridworld_sim")
    assert exe.is_file()
    env = dict(colcon_install.env)
    env.update({k: ros_env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    sim = spawn([str(exe), "--ros-args", "-p", "seed:=5", "-p", "noise:=0.0",
                 "-r", "__ns:=/installed"], env=env)
    try:
        infos: list[dict] = []
        probe.node.create_subscription(String, "/installed/sim_info",
                                       lambda m: infos.append(messages.decode_sim_info(m)),
                                       topics.LATCHED_QOS)
        probe.wait_for(lambda: infos, 30, "sim_info of the installed sim in /installed")
        info = infos[0]
        assert info["seed"] == 5 and info["params"]["noise"] == 0.0
        assert probe.node.count_publishers("/installed/observation") == 1
        assert probe.node.count_publishers("/observation") == 0
    finally:
        code = stop(sim, signal.SIGINT)
    out = sim.stdout.read()
    assert code == 0, out
    assert "[installed.gridworld_sim]" in out
    assert json.dumps(info["params"])  # plain JSON data
