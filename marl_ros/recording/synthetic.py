"""Recordings of lockstep runs made in process, without ROS nodes: a domain of `marl_ros.sims`
driven by uniformly random legal actions, its observations and commands encoded by the contract
(`marl_ros.ros.messages`) exactly as the sim and learner nodes serialize them, and written by
the recorder's `RecordingWriter`. `bench/offline.py` makes its large logs with it and the tests
their small ones; `learn-offline` reads them as it reads a recorded run.

A log can hold several sim namespaces (served one after the other), several sessions per
namespace (a sim restarted: a new random session id, a new first episode) and re-sent copies
(the sim re-sending an unanswered observation, the learner answering it again).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from marl_ros.recording.mcap_io import RUN_METADATA, RecordingWriter

STEP_NS = 1_000_000  # log time between two messages: a 1 kHz loop


@dataclass
class SyntheticRun:
    """What to synthesize: `steps` sim steps per namespace, split evenly into `sessions`;
    every `resend_every`-th observation (0: none) is written twice, and so is its command.
    `run`: the run id in the headers and sim_info (None: headers of before run ids)."""

    domain: str = "gridworld"
    steps: int = 1000
    seed: int = 0
    namespaces: Sequence[str] = ("",)
    sessions: int = 1
    resend_every: int = 0
    run: int | None = None


def write_messages(path: str | os.PathLike[str], messages: Iterable[tuple[str, bytes]],
                   noted_run: int | None = None) -> int:
    """Write (topic, CDR bytes) pairs of contract topics to a new .mcap file at `path`, one
    millisecond of log time apart, with the recorder's note of run `noted_run` if given; the
    number of messages."""
    from marl_ros.recording.qos import profile_to_dict
    from marl_ros.ros import contract as ifc

    writer = RecordingWriter(path)
    if noted_run is not None:
        writer.add_metadata(RUN_METADATA, {"run_id": str(noted_run)})
    channels: dict[str, int] = {}
    log_time = 1_700_000_000 * 10**9
    try:
        for topic, data in messages:
            if topic not in channels:
                spec = ifc.topic_spec(topic)
                channels[topic] = writer.add_topic(topic, spec.type_name,
                                                   [profile_to_dict(spec.qos)])
            log_time += STEP_NS
            writer.write(channels[topic], log_time, data)
        writer.close()
    except BaseException:
        writer.abandon()
        raise
    return writer.written


def write_run(path: str | os.PathLike[str], run: SyntheticRun) -> int:
    """Write the recording of `run` to `path` (a new .mcap file); the number of messages."""
    return write_messages(path, run_messages(run))


def run_messages(run: SyntheticRun) -> Iterator[tuple[str, bytes]]:
    """The (topic, CDR bytes) of `run`, in the order a recorder receives them."""
    rng = np.random.default_rng(run.seed)
    for k, namespace in enumerate(run.namespaces):
        for part in np.array_split(np.arange(run.steps), run.sessions):
            yield from _session_messages(namespace, run, run.seed + k, len(part), rng)


def _session_messages(namespace: str, run: SyntheticRun, seed: int, steps: int,
                      rng: np.random.Generator) -> Iterator[tuple[str, bytes]]:
    """One sim session of `steps` steps: sim_info, then observations answered by commands."""
    from rclpy.serialization import serialize_message

    from marl_ros.ros import contract as ifc
    from marl_ros.sims import make_domain

    env = make_domain(run.domain)
    session = int(rng.integers(1, 2**48))
    spec = ifc.ObservationSpec(tuple(env.state_labels), tuple(env.sub_action_names),
                               tuple(env.sub_action_sizes),
                               tuple(tuple(c) for c in env.sub_action_choices))
    observations = ifc.ObservationEncoder(spec, run.run)
    commands = ifc.CommandEncoder(spec.sub_action_names, run.run)
    obs_topic, cmd_topic = (ifc.namespaced(namespace or "/", name)
                            for name in (ifc.OBSERVATION, ifc.COMMAND))
    info = {"domain": env.name, "session": session, "params": env.params, "gamma": env.gamma,
            "episode_cap": env.episode_cap, "state_labels": list(env.state_labels),
            "sub_action_names": list(spec.sub_action_names),
            "sub_action_sizes": list(spec.sub_action_sizes),
            "sub_action_choices": [list(c) for c in spec.sub_action_choices],
            "mode": "lockstep", "seed": seed}
    if run.run is not None:
        info["run"] = run.run
    yield (ifc.namespaced(namespace or "/", ifc.SIM_INFO),
           serialize_message(ifc.String(data=json.dumps(info, sort_keys=True))))
    state, rewards, terminal, truncated = env.reset(seed=seed), None, False, False
    episode = step = 0
    for k in range(steps + 1):
        copies = 2 if run.resend_every and k % run.resend_every == run.resend_every - 1 else 1
        masks = env.valid_mask()
        obs = observations.serialize(session, episode, step, terminal, truncated, state,
                                     rewards, masks)
        for _ in range(copies):
            yield obs_topic, obs
        if terminal or truncated:
            state, rewards, terminal, truncated = env.reset(), None, False, False
            episode, step = episode + 1, 0
            continue
        if k == steps:
            break  # the run stopped: the last observation stays unanswered
        actions = [int(rng.choice(np.flatnonzero(m))) for m in masks]
        cmd = commands.serialize(session, episode, step, actions)
        for _ in range(copies):
            yield cmd_topic, cmd
        result = env.step(actions)
        state, rewards = result.state, result.rewards
        terminal, truncated, step = result.terminal, result.truncated, step + 1
