"""Where a learner joins a sim's stream. At an episode's last observation (its first message,
or the first after ~/reset gave it a fresh Agent) it answers nothing: the sim is already
resetting, so a command would only arrive stale (the sim logs a warning for it); it takes the
next episode's first observation. While it holds its start (wait_for_subscribers), a copy of
the sim's observation forged at a later step does not replace the sim's: joined there, the
stream would wait for a step the sim never reaches. A first observation taken before its sim's
sim_info (both waiting at once) is kept until the sim_info comes, not dropped: the learner is
built from both, and a lockstep sim re-sends only a second later. Over real DDS: the learner
in its own process, the test process as a scripted lockstep sim."""

from __future__ import annotations

import json
import os
import signal

import numpy as np
from rclpy.duration import Duration
from ros_helpers import Probe, start_learner
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger

from marl_ros.ros import messages, topics
from marl_ros.ros.records import MalformedMessage
from marl_ros.ros.sim_node import sim_info
from marl_ros.sims import make_domain

RUN, SESSION = 314159, 2718


def _sim_info() -> str:
    """The sim_info a lockstep gridworld sim of run RUN, session SESSION publishes."""
    return json.dumps(sim_info(make_domain("gridworld"), run=RUN, session=SESSION,
                               mode="lockstep", rate_hz=10.0, seed=0, resend_timeout=1.0))


class ScriptedSim:
    """Publishes the observations the test chooses and collects the learner's commands."""

    def __init__(self, probe: Probe, announce: bool = True) -> None:
        env = make_domain("gridworld")
        self.probe, self.names, self.sizes = probe, env.sub_action_names, env.sub_action_sizes
        self.masks = [np.ones(n, bool) for n in self.sizes]
        self.encoder = messages.ObservationEncoder(
            messages.ObservationSpec(env.state_labels, self.names, self.sizes), RUN)
        node = probe.node
        self.commands: list[tuple[int, int, int]] = []
        command_sub = node.create_subscription(Float64MultiArray, topics.COMMAND,
                                               self._on_command, topics.STEP_QOS, raw=True)
        self.obs_pub = node.create_publisher(Float64MultiArray, topics.OBSERVATION,
                                             topics.STEP_QOS)
        self.info_pub = node.create_publisher(String, topics.SIM_INFO, topics.LATCHED_QOS)
        self.reset_client = node.create_client(Trigger, "/learner/reset")
        probe.wait_for(lambda: self.obs_pub.get_subscription_count() >= 1
                       and command_sub.get_publisher_count() >= 1
                       and self.info_pub.get_subscription_count() >= 1, 30,
                       "the learner matched")
        if announce:
            # sim_info received before the first observation, as a sim sends them.
            self.announce()
            probe.wait_for(lambda: self.info_pub.wait_for_all_acked(Duration(seconds=0.1)), 30,
                           "the sim_info acknowledged")

    def announce(self) -> None:
        """Publish this sim's sim_info."""
        self.info_pub.publish(String(data=_sim_info()))

    def _on_command(self, raw: bytes) -> None:
        try:
            cmd = messages.decode_command(raw, self.names, self.sizes)
        except MalformedMessage:
            return
        self.commands.append(cmd.key)

    def observe(self, episode: int, step: int, terminal: bool = False) -> None:
        """Publish the observation (episode, step) of this sim's run and session."""
        self.obs_pub.publish(self.encoder.serialize(
            SESSION, episode, step, terminal, False, np.array([1.0, 1.0]),
            None if step == 0 else np.zeros(len(self.masks)), self.masks))

    def answered(self, episode: int, step: int) -> None:
        """Observe (episode, step), re-sent each second as a sim re-sends, until answered."""
        key = (SESSION, episode, step)
        for _ in range(60):
            self.observe(episode, step)
            try:
                self.probe.wait_for(lambda: key in self.commands, 1.0, f"a command for {key}")
                return
            except TimeoutError:
                continue
        raise AssertionError(f"no command for {key}: got {self.commands}")

    def reset_learner(self) -> None:
        self.probe.wait_for(lambda: self.reset_client.service_is_ready(), 30, "~/reset")
        future = self.reset_client.call_async(Trigger.Request())
        self.probe.wait_for(future.done, 30, "the ~/reset answer")
        assert future.result().success, future.result().message


def test_a_learner_never_answers_an_episodes_last_observation_when_it_joins(nodes, probe):
    learner = start_learner(nodes, f"run_id:={RUN}")
    sim = ScriptedSim(probe)
    # first message the learner sees: the last observation of episode 4
    sim.observe(4, 7, terminal=True)
    sim.answered(5, 0)
    sim.answered(5, 1)
    # a fresh Agent mid-episode, then that episode ends: nothing to answer until episode 6
    sim.reset_learner()
    sim.observe(5, 2, terminal=True)
    sim.answered(6, 0)
    assert (SESSION, 4, 7) not in sim.commands and (SESSION, 5, 2) not in sim.commands, \
        sim.commands
    log = nodes.log(learner)
    assert learner.poll() is None and "gridworld" in log and "[WARN]" not in log, log


def test_a_held_learner_starts_at_the_sims_observation_not_at_a_later_forged_one(nodes, probe):
    learner = start_learner(nodes, f"run_id:={RUN}", "wait_for_subscribers:=1")
    sim = ScriptedSim(probe)  # nobody on /episodes yet: the learner holds
    sim.observe(0, 0)
    sim.observe(0, 10**6)  # the same run and session, a step the sim never reaches
    probe.wait_for(lambda: sim.obs_pub.wait_for_all_acked(Duration(seconds=0.1)), 30,
                   "both observations received")
    # a subscriber of /episodes: the learner starts
    probe.node.create_subscription(Float64MultiArray, topics.EPISODES, lambda _m: None,
                                   topics.HISTORY_QOS, raw=True)
    try:
        probe.wait_for(lambda: sim.commands, 60, "the first command")
    except TimeoutError:
        raise AssertionError(nodes.log(learner)) from None
    assert sim.commands[0] == (SESSION, 0, 0), sim.commands
    sim.answered(0, 1)
    assert "starting: every sim heard from" in nodes.log(learner)


def test_a_first_observation_taken_before_its_sim_info_is_kept_until_it_comes(nodes, probe):
    learner = start_learner(nodes, f"run_id:={RUN}")
    sim = ScriptedSim(probe, announce=False)
    # Stopped, the learner finds both in its queues at once when it goes on; the observation
    # is sent once (a sim re-sends it only a second later).
    os.kill(learner.pid, signal.SIGSTOP)
    try:
        sim.announce()
        sim.observe(0, 0)
        probe.spin(0.05)
    finally:
        os.kill(learner.pid, signal.SIGCONT)
    try:
        probe.wait_for(lambda: sim.commands, 30, "the first command")
    except TimeoutError:
        raise AssertionError(nodes.log(learner)) from None
    assert sim.commands == [(SESSION, 0, 0)], sim.commands
