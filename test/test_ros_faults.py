"""Faults over real DDS: garbage on every subscribed topic while a lockstep run goes on (counted,
logged once per kind, never applied: the run stays bit-identical and never deadlocks), and
kill -9 of the learner and of a sim mid-run (the run carries on)."""

from __future__ import annotations

import math
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from ros_helpers import (
    checkpoint_steps,
    in_process_run,
    rejection_counts,
    same_arrays,
    start_learner,
    start_sim,
    stopped_steps,
    wait_until,
)
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout, String

from marl_ros.core.agent import Agent
from marl_ros.ros import messages, topics
from marl_ros.ros.procs import kill, stop
from marl_ros.ros.records import MalformedMessage

NAMES = ("vertical", "horizontal")
GRID = messages.ObservationSpec(("row", "col"), NAMES, (3, 3))
FAR = 10**6  # a step id no episode reaches

# timing-sensitive under a second pytest worker: run after the rest, alone (Makefile)
pytestmark = pytest.mark.alone


def _record(labels: list[tuple[str, int]], data: list[float]) -> Float64MultiArray:
    msg = Float64MultiArray()
    msg.layout = MultiArrayLayout(dim=[MultiArrayDimension(label=lb, size=n, stride=n)
                                       for lb, n in labels])
    msg.data = [float(x) for x in data]
    return msg


def _command(*values: float) -> Float64MultiArray:
    return _record([("header[session,episode,step]", 3), ("action[vertical,horizontal]", 2)],
                   list(values))


def bad_commands(obs: messages.Observation | None) -> list[Float64MultiArray]:
    """One command of every malformed kind (those needing ids use the latest observation)."""
    out = [
        _record([("foo", 3), ("bar", 2)], [0, 0, 0, 0, 0]),  # layout
        messages.CommandEncoder(("a", "b", "c")).encode(1, 0, 0, [0, 0, 0]),  # length
        _command(1, 0, 0, math.nan, 0),  # non-finite
        _command(1, 0, 0, 0, math.inf),
    ]
    if obs is not None:
        s, e, k = obs.key
        out += [
            _command(s, e, k, 3, 0),  # index out of range
            _command(s, e, k, 0.5, 1),  # index not an integer
            _command(s + 1, e, k, 0, 0),  # another session
            _command(s, e, k + FAR, 1, 1),  # unknown step
        ]
        if k >= 3:
            out.append(_command(s, e, k - 3, 1, 1))  # stale
    return out


def bad_observations(real: Float64MultiArray | None) -> list[Float64MultiArray]:
    """One observation of every malformed kind, from the latest real one."""
    if real is None:
        return []
    good = list(real.data)
    labels = [(d.label, d.size) for d in real.layout.dim]
    at, start = {}, 0  # where each field starts: header[session,episode,step,terminal,...]
    for label, size in labels:
        at[label.split("[")[0]], start = start, start + size

    def edited(index: int, value: float) -> Float64MultiArray:
        data = list(good)
        data[index] = value
        return _record(labels, data)

    state = good[at["state"]:at["state"] + 2]
    three = messages.ObservationSpec(("row", "col"), ("a", "b", "c"), (3, 3, 3))
    out = [
        _record([("state", 2), ("header", 5)], good[:7]),  # layout
        _record(labels, good[:-1]),  # length
        edited(at["state"], math.nan),  # non-finite state
        edited(at["reward"] + 1, -math.inf),  # non-finite reward
        edited(3, 0.5),  # terminal flag not 0/1
        messages.ObservationEncoder(three).encode(int(good[0]), int(good[1]), int(good[2]) + 1,
                                                  False, False, state, None,
                                                  [[True] * 3] * 3),  # another shape
    ]
    empty = list(good)
    vertical = at["mask.vertical"]
    empty[vertical:vertical + 3] = [0.0, 0.0, 0.0]  # mask.vertical allows nothing
    out.append(_record(labels, empty))
    out.append(edited(2, good[2] + FAR))  # unknown step of the running episode
    if good[2] >= 3:
        out.append(edited(2, good[2] - 3))  # stale step
    return out


class Garbage:
    """Publishes malformed messages on every topic the nodes subscribe to, derived from the
    latest real observation (so that stale and unknown step ids are close to real ones)."""

    def __init__(self, probe) -> None:  # noqa: ANN001 - the Probe of ros_helpers
        self.probe = probe
        self.latest: Float64MultiArray | None = None
        node = probe.node
        node.create_subscription(Float64MultiArray, "/observation", self._keep_real,
                                 topics.STEP_QOS)
        self.cmd_pub = node.create_publisher(Float64MultiArray, "/command", topics.STEP_QOS)
        self.obs_pub = node.create_publisher(Float64MultiArray, "/observation", topics.STEP_QOS)
        self.info_pub = node.create_publisher(String, "/sim_info", topics.LATCHED_QOS)

    def _keep_real(self, msg: Float64MultiArray) -> None:  # not our own forgeries
        try:
            if messages.decode_observation(msg, GRID).step < FAR:
                self.latest = msg
        except MalformedMessage:
            pass

    def learning(self) -> bool:
        """A real observation of step 3 or later: the learner has learned from two steps."""
        return self.latest is not None and self.latest.data[2] >= 3

    def flood(self, learner, pause: float, timeout: float) -> int:  # noqa: ANN001
        """Until `learner` exits (bounded by `timeout`: lockstep must never deadlock)."""
        deadline = time.monotonic() + timeout
        rounds = 0
        while learner.poll() is None:
            real = self.latest
            obs = messages.decode_observation(real) if real is not None else None
            for msg in bad_commands(obs):
                self.cmd_pub.publish(msg)
            for msg in bad_observations(real):
                self.obs_pub.publish(msg)
            self.info_pub.publish(String(data='{"domain": "gridworld"}'))
            rounds += 1
            self.probe.spin(pause)
            assert time.monotonic() < deadline, "the lockstep run did not finish"
        return rounds


def test_malformed_input_to_every_subscriber_is_counted_and_never_applied(nodes, probe,
                                                                          tmp_path: Path):
    steps, seed = 3000, 2
    checkpoint = tmp_path / "learner.npz"
    garbage = Garbage(probe)
    garbage.info_pub.publish(String(data="not json"))
    probe.node.create_subscription(Float64MultiArray, "/episodes", lambda _m: None,
                                   topics.HISTORY_QOS)
    # Both hold until the probe receives (it listens to /observation and /episodes).
    sim = start_sim(nodes, "gridworld", f"seed:={seed}", "wait_for_subscribers:=2")
    learner = start_learner(nodes, f"max_steps:={steps}", f"seed:={seed}",
                            f"checkpoint:={checkpoint}", "wait_for_subscribers:=1")
    # Once the learner is in the sim's stream, garbage all along the run. (Before that, a
    # well-formed forgery of the sim's next observation cannot be told from the real one.)
    probe.wait_for(garbage.learning, 60, "the learner to learn from the sim")
    assert garbage.flood(learner, pause=0.002, timeout=120) > 10
    assert nodes.finish(learner, 10) == 0
    assert stop(sim) == 0
    sim_log, learner_log = nodes.log(sim), nodes.log(learner)

    sim_counts = rejection_counts(sim_log, "commands")
    assert {"layout", "length", "non-finite", "index", "session", "stale",
            "unknown-step"} <= set(sim_counts), sim_counts
    learner_counts = rejection_counts(learner_log, "observations")
    assert {"layout", "length", "non-finite", "value", "stale", "unknown-step",
            "sim_info-layout"} <= set(learner_counts), learner_counts
    assert sim_counts["layout"] > 10 and learner_counts["layout"] > 10  # garbage kept coming
    for kind in sim_counts:  # logged once per kind, then only counted
        assert sim_log.count(f"rejected command ({kind})") <= 1
    for kind in learner_counts:
        assert learner_log.count(f"({kind}):") <= 1

    # Never applied: the run is exactly the in-process run with the learner's defaults.
    agent, returns = in_process_run("gridworld", seed, steps, from_config=False)
    ros = Agent.load(checkpoint)
    assert ros.total_steps == steps == stopped_steps(learner_log)
    assert same_arrays(ros.theta, agent.theta) and same_arrays(ros.omega, agent.omega)
    assert ros.episodes == len(returns) and ros.last_episode_return == returns[-1]


def test_garbage_from_before_the_start_never_deadlocks_lockstep(nodes, probe, tmp_path: Path):
    garbage = Garbage(probe)
    checkpoint = tmp_path / "learner.npz"
    # Both nodes hold until the probe is connected (it listens to /observation and /episodes),
    # so the garbage surely comes from before the first step.
    probe.node.create_subscription(Float64MultiArray, "/episodes", lambda _m: None,
                                   topics.HISTORY_QOS)
    sim = start_sim(nodes, "gridworld", "seed:=5", "wait_for_subscribers:=2")
    learner = start_learner(nodes, "max_steps:=1000", f"checkpoint:={checkpoint}",
                            "wait_for_subscribers:=1")
    garbage.flood(learner, pause=0.01, timeout=120)
    assert nodes.finish(learner, 10) == 0
    assert stop(sim) == 0
    log = nodes.log(learner)
    assert stopped_steps(log) == 1000 and sum(rejection_counts(log, "observations").values())
    assert sum(rejection_counts(nodes.log(sim), "commands").values())
    assert np.isfinite(Agent.load(checkpoint).theta).all()


def test_kill_9_of_a_sim_and_of_the_learner_mid_run_the_run_carries_on(nodes, tmp_path: Path):
    total = 8000
    checkpoint = tmp_path / "learner.npz"
    sim_a = start_sim(nodes, "gridworld", "seed:=1", name="sim_a")
    learner_1 = start_learner(nodes, f"max_steps:={total}", "checkpoint_every:=250",
                              f"checkpoint:={checkpoint}", name="learner_1")
    wait_until(lambda: checkpoint_steps(checkpoint) >= 500, 60, "500 learning steps")
    kill(sim_a)
    at_sim_kill = checkpoint_steps(checkpoint)
    sim_b = start_sim(nodes, "gridworld", "seed:=11", name="sim_b")
    wait_until(lambda: checkpoint_steps(checkpoint) >= at_sim_kill + 1000, 60,
               "the learner to carry on with the restarted sim")
    kill(learner_1)
    at_learner_kill = checkpoint_steps(checkpoint)
    assert at_learner_kill < total
    log_1 = nodes.log(learner_1)
    assert "new sim session" in log_1 and "joining at episode 0 step 0" in log_1

    learner_2 = start_learner(nodes, f"max_steps:={total}", f"resume_from:={checkpoint}",
                              f"checkpoint:={checkpoint}", name="learner_2")
    assert nodes.finish(learner_2, 60) == 0
    log_2 = nodes.log(learner_2)
    assert f"{at_learner_kill} steps" in log_2 and "resumed from" in log_2
    final = Agent.load(checkpoint)
    assert final.total_steps == total == stopped_steps(log_2)
    assert np.isfinite(final.theta).all() and np.abs(final.theta).sum() > 0
    assert stop(sim_b, signal.SIGTERM) == 0
    assert stopped_steps(nodes.log(sim_b)) >= total - at_sim_kill - 250
