"""Learning from recordings: `marl-ros learn-offline FILE` and `marl-ros evaluate MODEL`.

    marl-ros learn-offline run.mcap --algo lspi --method mar --out model.npz
    marl-ros evaluate model.npz --domain gridworld --episodes 10

Transitions are rebuilt from the recorded `observation` and `command` topics of every sim
namespace in the recording (decoded with `marl_ros.ros.interface`): the command answering
observation (session, episode, step) = k, followed by observation k+1 of the same session and
episode, is one transition (s_k, a_k, r_{k+1}, s_{k+1}, terminal_{k+1}, masks_{k+1}); the action
of step k+1 is kept for gtd's SARSA target (steps without it, where the run stopped or a
truncated episode ended, are left out of a SARSA fit). Episode boundaries and step ids are
respected: re-sent observations and commands count once, nothing is paired across episodes or
sessions, a step whose command or successor was not recorded gives no transition, and an
episode that ended (terminal or truncated) starts no transition. Malformed messages are counted
and skipped.

The domain (and its parameters, hence the features and the discount) come from the recorded
`sim_info`; `--domain` names it when the recording has none. Hyper-parameters are the domain's
defaults (`marl_ros/configs/<domain>.yaml`), changed with `--set KEY=VALUE`.

The model is an `Agent` checkpoint (`marl_ros.core.agent`, format `marl_ros.agent/1`: `Agent.load`
reads it, and the learner node continues from it with `-p resume_from:=model.npz`), plus one key
`offline_meta` (JSON: domain, domain parameters, source recording, counts) that `Agent.load`
ignores and `evaluate` uses.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from marl_ros.errors import UserError
from marl_ros.recording.commands import recording_command
from marl_ros.recording.mcap_io import Recording, RecordingError, open_recording

OFFLINE_ALGOS = ("lspi", "lstdq", "gtd")
OFFLINE_METHODS = ("mar", "independent")
META_KEY = "offline_meta"


@dataclass
class LoggedTransitions:
    """Transitions rebuilt from a recording, in state space (not features)."""

    states: np.ndarray  # (T, D)
    actions: np.ndarray  # (T, N)
    rewards: np.ndarray  # (T, N)
    next_states: np.ndarray  # (T, D)
    terminals: np.ndarray  # (T,)
    next_masks: np.ndarray  # (T, N, A)
    next_actions: np.ndarray  # (T, N): the action taken in the next state; -1 where none is
    # needed (terminal) or none was recorded (the run stopped, a truncated episode ended)
    sizes: tuple[int, ...]
    info: dict[str, Any] | None  # the recorded sim_info (first stream that has one)
    streams: list[str]
    episodes: int
    counts: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.states.shape[0])


def _stream_topics(recording: Recording) -> dict[str, dict[str, str]]:
    """Per sim namespace, its observation / command / sim_info topics present in the file."""
    from marl_ros.ros import contract as ifc

    streams: dict[str, dict[str, str]] = {}
    for topic in recording.topics:
        namespace, _, last = topic.rpartition("/")
        if last in (ifc.OBSERVATION, ifc.COMMAND, ifc.SIM_INFO):
            streams.setdefault(namespace, {})[last] = topic
    return {ns: t for ns, t in streams.items() if ifc.OBSERVATION in t}


def read_transitions(recording: Recording) -> LoggedTransitions:
    """Rebuild the transitions of every sim stream of `recording` (see the module docstring);
    RecordingError when it has no observations, no commands or no complete transition."""
    from marl_ros.ros import contract as ifc

    streams = _stream_topics(recording)
    if not streams:
        raise RecordingError(
            f"{recording.path} has no observation topic (.../{ifc.OBSERVATION}) to learn from; "
            f"its topics: {', '.join(sorted(recording.topics)) or 'none'}")
    no_commands = [t[ifc.OBSERVATION] for t in streams.values() if ifc.COMMAND not in t]
    if len(no_commands) == len(streams):
        raise RecordingError(
            f"{recording.path} has observations ({', '.join(no_commands)}) but no command topic: "
            "the actions taken were not recorded")
    rejections = ifc.Rejections()
    counts = {"observations": 0, "commands": 0, "unanswered": 0, "no_successor": 0}
    rows: list[tuple[Any, ...]] = []
    decoded = _Decoded()
    episodes = 0
    used = []
    for namespace, topics in sorted(streams.items()):
        if ifc.COMMAND not in topics:
            continue
        observations, commands = _decode_stream(recording, topics, decoded, counts, rejections)
        if decoded.spec is None:
            continue
        used.append(namespace or "/")
        episodes += len({(s, e) for s, e, _ in observations})
        rows += _stream_rows(observations, commands, counts)
    if decoded.spec is None or not rows:
        raise RecordingError(
            f"{recording.path} holds no complete transition (an observation, the command "
            f"answering it and the next observation of the same episode): "
            f"{counts['observations']} observations, {counts['commands']} commands, "
            f"rejected: {rejections.summary()}")
    counts["rejected"] = rejections.total
    counts["transitions"] = len(rows)
    return _logged(rows, tuple(decoded.spec.sub_action_sizes), decoded.info, used, episodes,
                   counts)


@dataclass
class _Decoded:
    """What the streams decoded so far agree on: the observation layout (from the first
    observation) and the recorded sim_info (first stream that has one)."""

    spec: Any = None
    info: dict[str, Any] | None = None


def _decode_stream(recording: Recording, topics: dict[str, str], decoded: _Decoded,
                   counts: dict[str, int], rejections: Any) -> tuple[dict[Any, Any],
                                                                     dict[Any, list[int]]]:
    """The observations and commands of one sim stream, by (session, episode, step), each
    first copy kept; malformed messages counted in `rejections`."""
    from rclpy.serialization import deserialize_message

    from marl_ros.ros import contract as ifc

    observations: dict[tuple[int, int, int], Any] = {}
    commands: dict[tuple[int, int, int], list[int]] = {}
    pending: list[Any] = []  # commands decoded once the sub-actions are known
    for msg in recording.messages(topics=topics.values()):
        kind = msg.topic.rpartition("/")[2]
        cls = ifc.String if kind == ifc.SIM_INFO else ifc.Float64MultiArray
        try:
            message = deserialize_message(msg.data, cls)
        except Exception:  # noqa: BLE001 - bytes that are not this type
            rejections.add("cdr")
            continue
        try:
            if kind == ifc.SIM_INFO:
                decoded.info = decoded.info or ifc.decode_sim_info(message)
            elif kind == ifc.OBSERVATION:
                obs = ifc.decode_observation(message, decoded.spec)
                decoded.spec = decoded.spec or obs.spec
                counts["observations"] += 1
                observations.setdefault(obs.key, obs)
            else:
                pending.append(message)
        except ifc.MalformedMessage as err:
            rejections.add(err.kind)
    spec = decoded.spec
    for message in pending if spec is not None else []:
        try:
            command = ifc.decode_command(message, spec.sub_action_names, spec.sub_action_sizes)
        except ifc.MalformedMessage as err:
            rejections.add(err.kind)
            continue
        counts["commands"] += 1
        commands.setdefault(command.key, command.actions)
    return observations, commands


def _stream_rows(observations: dict[Any, Any], commands: dict[Any, list[int]],
                 counts: dict[str, int]) -> list[tuple[Any, ...]]:
    """One row (s, a, r', s', terminal', masks', a' or None) per step of one stream that has its
    command and its successor; steps without are counted in `counts`."""
    rows = []
    for key in sorted(observations):
        obs = observations[key]
        if obs.done:
            continue
        actions = commands.get(key)
        if actions is None:
            counts["unanswered"] += 1
            continue
        nxt = observations.get((key[0], key[1], key[2] + 1))
        if nxt is None:
            counts["no_successor"] += 1
            continue
        next_actions = None if nxt.terminal else commands.get(nxt.key)
        rows.append((obs.state, actions, nxt.rewards, nxt.state, nxt.terminal, nxt.masks,
                     next_actions))
    return rows


def _logged(rows: list[tuple[Any, ...]], sizes: tuple[int, ...], info: dict[str, Any] | None,
            streams: list[str], episodes: int, counts: dict[str, int]) -> LoggedTransitions:
    """The rows as arrays (masks padded to the widest sub-action, -1 for no next action)."""
    width = max(sizes)
    masks = np.zeros((len(rows), len(sizes), width), bool)
    for t, row in enumerate(rows):
        for i, m in enumerate(row[5]):
            masks[t, i, :len(m)] = m
    next_actions = np.array([[-1] * len(sizes) if r[6] is None else r[6] for r in rows],
                            np.intp)
    return LoggedTransitions(
        np.array([r[0] for r in rows], float), np.array([r[1] for r in rows], np.intp),
        np.array([r[2] for r in rows], float), np.array([r[3] for r in rows], float),
        np.array([r[4] for r in rows], bool), masks, next_actions, sizes, info, streams,
        episodes, counts,
    )


def learn_offline(
    path: str | os.PathLike[str],
    algo: str = "lspi",
    method: str = "mar",
    out: str | os.PathLike[str] = "model.npz",
    domain: str | None = None,
    seed: int = 0,
    hyper: dict[str, Any] | None = None,
    epochs: int = 1,
) -> tuple[Path, LoggedTransitions, Any]:
    """Fit `algo`/`method` to the transitions of a recording and save the agent to `out`.
    Returns (model path, the transitions, the agent)."""
    from marl_ros.experiments.config import resolve_config
    from marl_ros.experiments.runs import build_agent, make_env

    if algo not in OFFLINE_ALGOS:
        raise UserError(f"--algo must be one of {', '.join(OFFLINE_ALGOS)}, got {algo!r}")
    if method not in OFFLINE_METHODS:
        raise UserError(f"--method must be one of {', '.join(OFFLINE_METHODS)}, got {method!r}")
    logged = read_transitions(open_recording(path))
    info = logged.info or {}
    domain = domain or info.get("domain")
    if not domain:
        raise UserError(f"{path} has no sim_info saying which domain it comes from; name it "
                        "with --domain")
    try:
        cfg = resolve_config(domain, algo, overrides=hyper or {})
        if info.get("domain") == domain:
            cfg["domain_params"] = dict(info.get("params") or {})
        env = make_env(cfg)
        agent = build_agent(cfg, method, seed, env)
    except ValueError as err:
        raise UserError(str(err)) from None
    if tuple(env.sub_action_sizes) != logged.sizes or \
            agent.features.state_dim != logged.states.shape[1]:
        raise UserError(
            f"{path} does not match domain {domain}: the recording has sub-action sizes "
            f"{logged.sizes} and states of {logged.states.shape[1]}, the domain "
            f"{tuple(env.sub_action_sizes)} and {agent.features.state_dim}")
    keep = np.ones(len(logged), bool)
    next_actions = None
    if algo == "gtd" and agent.learner.config().get("target", "sarsa") == "sarsa":
        # the SARSA target needs the action taken next: steps whose next action is unknown
        # (where the run stopped) are left out; a terminal step needs none
        keep = logged.terminals | (logged.next_actions[:, 0] >= 0)
        next_actions = np.where(logged.terminals[:, None], logged.actions, logged.next_actions)
        next_actions = next_actions[keep]
    logged.counts["used"] = int(keep.sum())
    batch = agent.transitions(logged.states[keep], logged.actions[keep], logged.rewards[keep],
                              logged.next_states[keep], logged.terminals[keep],
                              logged.next_masks[keep], next_actions)
    if algo == "gtd":
        agent.learner.fit(batch, epochs=epochs)
    else:
        agent.fit(batch)
    agent.total_steps = int(keep.sum())
    meta = {"domain": domain, "domain_params": cfg["domain_params"], "source": str(path),
            "algo": algo, "method": method, "seed": seed, "counts": logged.counts,
            "streams": logged.streams, "episodes": logged.episodes}
    return save_model(agent, out, meta), logged, agent


def save_model(agent: Any, path: str | os.PathLike[str], meta: dict[str, Any]) -> Path:
    """The agent's checkpoint (`Agent.save`, atomic) plus its provenance under `offline_meta`."""
    return agent.save(path, extra={META_KEY: np.array(json.dumps(meta))})


def model_meta(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The `offline_meta` of a model file ({} for a plain agent checkpoint)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return json.loads(str(data[META_KEY])) if META_KEY in data.files else {}
    except (OSError, ValueError, json.JSONDecodeError):
        return {}


def evaluate_model(
    path: str | os.PathLike[str],
    domain: str | None = None,
    episodes: int = 10,
    seed: int = 0,
    max_steps: int | None = None,
) -> tuple[float, float, str]:
    """(mean return, mean length, domain) of the model's greedy policy on the simulator."""
    from marl_ros.core.agent import Agent
    from marl_ros.experiments.runs import evaluate_greedy

    if not Path(path).is_file():
        raise UserError(f"{path}: no such model file")
    try:
        agent = Agent.load(path)
    except ValueError as err:
        raise UserError(str(err)) from None
    meta = model_meta(path)
    domain = domain or meta.get("domain")
    if not domain:
        raise UserError(f"{path} does not say which domain it was learned on; name it with "
                        "--domain")
    params = meta.get("domain_params", {}) if meta.get("domain") == domain else {}
    try:
        mean_return, mean_length = evaluate_greedy(agent, domain, params, seed=seed,
                                                   episodes=episodes, max_steps=max_steps)
    except ValueError as err:
        raise UserError(f"{path} cannot act in domain {domain}: {err}") from None
    return mean_return, mean_length, domain


# ----- command line --------------------------------------------------------------------------


def _learn(args: argparse.Namespace) -> int:
    from marl_ros.experiments.config import parse_sets, set_params

    # keys and values checked against the learner's parameters (a bad --algo: learn_offline's)
    hyper = parse_sets(args.set or [], set_params(args.algo) if args.algo in OFFLINE_ALGOS
                       else None)
    model, logged, agent = learn_offline(
        args.file, args.algo, args.method, args.out, args.domain, args.seed, hyper, args.epochs)
    c = logged.counts
    print(f"{c['used']} of {len(logged)} transitions used, from {logged.episodes} episodes on "
          f"{', '.join(logged.streams)} ({c['observations']} observations, {c['commands']} "
          f"commands; skipped: {c['unanswered']} unanswered, {c['no_successor']} without a "
          f"next step, {c['rejected']} malformed)")
    omega = np.array2string(agent.omega, precision=4, suppress_small=True)
    print(f"{args.algo}/{args.method}: Omega = {omega}, sum|Omega| = "
          f"{float(np.abs(agent.omega).sum()):.4f}")
    print(f"model written to {model} (Agent checkpoint; learner node: -p resume_from:={model})")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    mean_return, mean_length, domain = evaluate_model(args.model, args.domain, args.episodes,
                                                      args.seed, args.max_steps)
    print(f"{domain}: greedy policy of {args.model} over {args.episodes} episodes: mean return "
          f"{mean_return:.6g}, mean length {mean_length:.6g} steps")
    return 0


def add_parser(subparsers: Any) -> None:
    """Register `marl-ros learn-offline` and `marl-ros evaluate`."""
    learn = recording_command(
        subparsers, "learn-offline", "fit a learner to the transitions of a recording",
        "Rebuild transitions from the observation and command topics of a recording and fit "
        "LSPI, LSTDQ or GTD to them; writes an Agent checkpoint.", _learn)
    learn.add_argument("--algo", default="lspi", help=f"one of {', '.join(OFFLINE_ALGOS)}")
    learn.add_argument("--method", default="mar", help=f"one of {', '.join(OFFLINE_METHODS)}")
    learn.add_argument("--out", default="model.npz", help="model file to write (.npz)")
    learn.add_argument("--domain", help="the domain, when the recording has no sim_info")
    learn.add_argument("--seed", type=int, default=0)
    learn.add_argument("--epochs", type=int, default=1, help="passes over the log (gtd)")
    learn.add_argument("--set", action="append", metavar="KEY=VALUE",
                       help="a learner hyper-parameter, e.g. --set lambda2=0.01")
    evaluate = subparsers.add_parser(
        "evaluate", help="run a model's greedy policy on the simulator",
        description="Mean return and length of the greedy policy of a model (from "
        "learn-offline or a learner checkpoint) on a fresh copy of the domain.",
    )
    evaluate.add_argument("model", help="model or checkpoint file (.npz)")
    evaluate.add_argument("--domain", help="domain to run on (default: the model's)")
    evaluate.add_argument("--episodes", type=int, default=10)
    evaluate.add_argument("--seed", type=int, default=0)
    evaluate.add_argument("--max-steps", type=int, help="cap on steps per episode")
    evaluate.set_defaults(func=_evaluate)
