"""A realtime helicopter sim and a realtime learner, live: the sim keeps its rate, `marl-ros topic
list/echo/hz` show the topics readably, and SIGINT / SIGTERM end the nodes with exit status 0
(the learner writing its checkpoint). The processes are shared by the tests of this module."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from geometry_msgs.msg import WrenchStamped
from recording_helpers import Processes
from ros_helpers import Probe, marl_ros_cli, start_learner, start_sim, stopped_steps
from std_msgs.msg import Float64, Float64MultiArray, String

from marl_ros.core.agent import Agent
from marl_ros.ros import messages, topics
from marl_ros.ros.procs import DomainLease, stop

RATE = 40.0


@dataclass
class Live:
    env: dict[str, str]
    nodes: Processes
    sim: object
    learner: object
    checkpoint: Path


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    with DomainLease() as lease:
        logs = tmp_path_factory.mktemp("realtime")
        nodes = Processes(lease.env, logs)
        checkpoint = logs / "learner.npz"
        try:
            sim = start_sim(nodes, "helicopter", "mode:=realtime", f"rate_hz:={RATE}",
                            "seed:=3")
            learner = start_learner(nodes, "mode:=realtime", f"checkpoint:={checkpoint}",
                                    "checkpoint_every:=0", "publish_every:=20")
            yield Live(lease.env, nodes, sim, learner, checkpoint)
        finally:
            nodes.stop_all()


def cli(live: Live, *args: str, timeout: float = 30.0) -> str:
    run = marl_ros_cli(*args, env=live.env, timeout=timeout)
    assert run.returncode == 0, run.stdout + run.stderr
    return run.stdout


def cli_parallel(live: Live, *commands: tuple[str, ...]) -> list[subprocess.CompletedProcess]:
    """Several `marl-ros` commands at once (each pays the interpreter's start-up)."""
    script = str(Path(sys.executable).parent / "marl-ros")
    running = [subprocess.Popen([script, *c], env=live.env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True) for c in commands]
    done = []
    try:
        for proc, command in zip(running, commands, strict=True):
            out, err = proc.communicate(timeout=60)
            done.append(subprocess.CompletedProcess(command, proc.returncode, out, err))
    finally:
        for proc in running:
            stop(proc)
    return done


def test_realtime_sim_keeps_rate_hz(live):
    out = cli(live, "topic", "hz", "/observation", "--duration", "4")
    rates = [float(r) for r in re.findall(r"average rate: ([0-9.]+)", out)]
    assert len(rates) >= 3, out
    assert abs(rates[-1] - RATE) <= 0.1 * RATE, out
    assert "std dev:" in out and "window:" in out


def test_topic_list_and_echo_against_live_nodes(live):
    listing, obs, omega, pose, missing = cli_parallel(
        live, ("topic", "list", "--wait", "30"), ("topic", "echo", "/observation", "--once"),
        ("topic", "echo", "omega", "--once"), ("topic", "echo", "/pose", "--once"),
        ("topic", "echo", "/nothing_here", "--timeout", "5"))
    # (a fresh process on a loaded 2-core machine took more than 2 s to discover the live
    # topics: list waits up to 30 s, ending once its list is stable; the missing topic 5 s)
    for run in (listing, obs, omega, pose):
        assert run.returncode == 0, run.stdout + run.stderr

    types = dict(re.findall(r"^(\S+)\s+\[([^\]]+)\]$", listing.stdout, flags=re.M))
    deadline = time.monotonic() + 60  # discovery may trickle in: list again until complete
    while not {"/observation", "/omega", "/episodes", "/pose"} <= set(types) \
            and time.monotonic() < deadline:
        listing = cli_parallel(live, ("topic", "list", "--wait", "30"))[0]
        types = dict(re.findall(r"^(\S+)\s+\[([^\]]+)\]$", listing.stdout, flags=re.M))
    f64ma = "std_msgs/msg/Float64MultiArray"
    expected = {
        "/observation": f64ma, "/command": f64ma, "/sim_info": "std_msgs/msg/String",
        "/pose": "geometry_msgs/msg/PoseStamped", "/controls": f64ma,
        "/controls_wrench": "geometry_msgs/msg/WrenchStamped", "/omega": f64ma,
        "/omega_abs_sum": "std_msgs/msg/Float64", "/learner_stats": f64ma, "/episodes": f64ma,
    }
    for name, kind in expected.items():
        assert types.get(name) == kind, listing.stdout

    text = obs.stdout
    assert re.search(r"^header: session=\d+  episode=\d+  step=\d+  terminal=[01]  "
                     r"truncated=[01]  run=\d+$", text, flags=re.M), text
    assert re.search(r"^state: xerr=\S+  yerr=\S+  zerr=\S+  u=", text, flags=re.M), text
    assert re.search(r"^reward: forward=\S+  sideways=\S+  downward=\S+$", text, flags=re.M)
    assert "mask.downward: +0=legal  +0.15=legal  +0.3=legal  +0.5=legal" in text
    assert text.rstrip().endswith("---")

    lines = omega.stdout.splitlines()  # transient local: the latest Omega, as a matrix
    assert lines[0] == "row[forward,sideways,downward] x col[forward,sideways,downward]:"
    assert [ln.split(":")[0].strip() for ln in lines[1:4]] == ["forward", "sideways", "downward"]

    assert "frame_id: world_ned" in pose.stdout and "orientation:" in pose.stdout

    assert missing.returncode == 2
    assert "topic '/nothing_here' not found" in missing.stderr
    assert "/observation" in missing.stderr


def test_learner_and_helicopter_outputs_decode(live):
    probe = Probe(live.env)
    got: dict[str, object] = {}

    def keep(key: str, decode: object) -> object:
        return lambda msg: got.setdefault(key, decode(msg))

    try:
        node = probe.node
        node.create_subscription(Float64MultiArray, "/learner_stats",
                                 keep("stats", messages.decode_stats), topics.STREAM_QOS)
        node.create_subscription(Float64MultiArray, "/controls",
                                 keep("controls", messages.decode_controls), topics.STREAM_QOS)
        node.create_subscription(WrenchStamped, "/controls_wrench",
                                 keep("wrench", lambda m: m), topics.STREAM_QOS)
        node.create_subscription(String, "/sim_info", keep("info", messages.decode_sim_info),
                                 topics.LATCHED_QOS)
        node.create_subscription(Float64, "/omega_abs_sum", keep("omega_sum", lambda m: m),
                                 topics.LATCHED_QOS)
        probe.wait_for(lambda: len(got) == 5, 20, "every learner and helicopter topic")
    finally:
        probe.close()
    stats = got["stats"]
    assert stats["steps"] > 0 and stats["steps_per_second"] > 0 and stats["streams"] == 1
    (_, _, _), controls = got["controls"]
    assert controls[2] == 0.0 and controls[3] in (0.0, 0.15, 0.3, 0.5)  # rudder held, collective
    assert got["wrench"].wrench.force.z in (0.0, 0.15, 0.3, 0.5)
    info = got["info"]
    assert info["domain"] == "helicopter" and info["mode"] == "realtime"
    assert info["sub_action_sizes"] == [4, 4, 4] and info["gamma"] == 0.95
    assert 1.0 - 1e-9 <= got["omega_sum"].data <= 3.0


def test_sigint_and_sigterm_exit_0_and_the_learner_writes_its_checkpoint(live):
    assert stop(live.learner, signal.SIGINT) == 0
    log = live.nodes.log(live.learner)
    assert "stopped (SIGINT)" in log and f"checkpoint {live.checkpoint}" in log
    saved = Agent.load(live.checkpoint)
    assert saved.total_steps == stopped_steps(log) > 0
    assert stop(live.sim, signal.SIGTERM) == 0
    assert stopped_steps(live.nodes.log(live.sim)) >= saved.total_steps
