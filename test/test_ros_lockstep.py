"""Lockstep over real DDS (sim and learner as separate processes, started by `marl-ros launch`
as users start them) gives the in-process runner's numbers bit for bit, and one learner serves
two sims in two namespaces."""

from __future__ import annotations

import csv
import re
from pathlib import Path

import pytest
from ros_helpers import (
    in_process_run,
    marl_ros_cli,
    same_arrays,
    start_learner,
    start_sim,
    stopped_steps,
    wait_until,
)

from marl_ros.core.agent import Agent
from marl_ros.recording.mcap_io import open_recording
from marl_ros.ros import messages

STEPS = 3000

# timing-sensitive under a second pytest worker: run after the rest, alone (Makefile)
pytestmark = pytest.mark.alone


def _episodes(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


@pytest.mark.parametrize("domain, seed, record", [("gridworld", 4, True), ("pst", 7, False)])
def test_lockstep_run_is_bit_identical_to_the_in_process_runner(domain, seed, record, ros_env,
                                                                tmp_path):
    out = tmp_path / "run"
    mcap = tmp_path / "run.mcap"
    extra = ["--record", str(mcap)] if record else []
    run = marl_ros_cli("launch", "--domain", domain, "--steps", str(STEPS), "--seed", str(seed),
                       "--out", str(out), "--quiet", *extra, env=ros_env, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    assert f"outputs in {out}" in run.stdout and str(out / "checkpoint.npz") in run.stdout

    agent, returns = in_process_run(domain, seed, STEPS)
    ros = Agent.load(out / "checkpoint.npz")
    assert ros.total_steps == STEPS
    assert same_arrays(ros.theta, agent.theta)
    assert same_arrays(ros.omega, agent.omega)
    assert ros.episodes == len(returns) == agent.episodes
    logged = [float(row["return"]) for row in _episodes(out / "episodes.csv")]
    assert logged == returns  # every episode's return, exactly
    assert ros.theta.any() and abs(ros.omega.trace() - 1.0) < 1e-12
    if record:
        _check_recording(mcap, returns)


def _check_recording(path: Path, returns: list[float]) -> None:
    """The recording holds the run from its first step: every step's observation and command,
    the sim_info, Omega and the episodes."""
    recording = open_recording(path)
    keys, commands, episodes, topics = set(), set(), [], set()
    for msg in recording.messages():
        topics.add(msg.topic)
        if msg.topic == "/observation":
            keys.add(messages.decode_observation(msg.data).key[1:])
        elif msg.topic == "/command":
            commands.add(messages.decode_command(msg.data, ("vertical", "horizontal"), (3, 3)).key)
        elif msg.topic == "/episodes":
            episodes.append(messages.decode_episode(msg.data)["return"])
    assert {"/observation", "/command", "/sim_info", "/omega", "/omega_abs_sum",
            "/learner_stats", "/episodes"} <= topics
    assert (0, 0) in keys and len(commands) == STEPS
    assert len(keys) == STEPS + len(returns) + 1  # every step, and every episode's start
    assert episodes == returns


def test_one_learner_serves_two_sims_in_two_namespaces(ros_env, tmp_path):
    out = tmp_path / "run"
    run = marl_ros_cli("launch", "--domain", "gridworld", "--sims", "2", "--steps", str(STEPS),
                       "--out", str(out), "--quiet", env=ros_env, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    learner_log = (out / "logs" / "learner.log").read_text()
    per_stream = dict(re.findall(r"'(/sim\d)' (\d+)", learner_log.splitlines()[-1]))
    assert set(per_stream) == {"/sim0", "/sim1"}
    counts = {ns: int(n) for ns, n in per_stream.items()}
    # both progress (how evenly depends on how the OS schedules the two sims on a busy machine)
    assert all(n > 0.05 * STEPS for n in counts.values()), counts
    assert sum(counts.values()) == stopped_steps(learner_log) == STEPS
    for k in (0, 1):
        sim_steps = stopped_steps((out / "logs" / f"sim{k}.log").read_text())
        # a sim may have taken the one step whose observation arrived after the end
        assert counts[f"/sim{k}"] <= sim_steps <= counts[f"/sim{k}"] + 1
    streams = {row["stream"] for row in _episodes(out / "episodes.csv")}
    assert streams == {"0", "1"}
    assert Agent.load(out / "checkpoint.npz").total_steps == STEPS


@pytest.mark.parametrize("compiled, method", [(True, "mar"), (False, "mar"), (True, "joint")])
def test_the_learner_node_on_either_path_gives_the_in_process_numbers(compiled, method, nodes,
                                                                      tmp_path):
    """The learner node acting and learning in compiled code (its kernels loaded before the sim
    starts, so every step runs them; method joint through its inner learner's) or on the
    Python path (`compiled:=false`): the in-process Python run's Theta, Omega and episodes,
    bit for bit."""
    steps, seed = 2000, 6
    checkpoint = tmp_path / "learner.npz"
    learner = start_learner(nodes, f"seed:={seed}", f"max_steps:={steps}", f"method:={method}",
                            f"checkpoint:={checkpoint}", f"compiled:={str(compiled).lower()}")
    if compiled:
        wait_until(lambda: "compiled learner steps ready" in nodes.log(learner), 300,
                   "the learner's compiled steps to load")
    start_sim(nodes, "gridworld", f"seed:={seed}")
    assert nodes.finish(learner, 120) == 0, nodes.log(learner)
    log = nodes.log(learner)
    assert ("compiled learner steps ready" in log) == compiled, log
    ros = Agent.load(checkpoint)
    agent, returns = in_process_run("gridworld", seed, steps, method=method)
    assert ros.total_steps == steps and ros.episodes == len(returns) > 0
    assert same_arrays(ros.theta, agent.theta) and same_arrays(ros.omega, agent.omega)
