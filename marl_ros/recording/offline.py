"""Learning from recordings: `marl-ros learn-offline FILE` and `marl-ros evaluate MODEL`.

    marl-ros learn-offline run.mcap --algo lspi --method mar --out model.npz
    marl-ros evaluate model.npz --domain gridworld --episodes 10

Transitions are rebuilt from the recorded `observation` and `command` topics of every sim
namespace in the recording (decoded with `marl_ros.ros.interface`): the command answering
observation (session, episode, step) = k, followed by observation k+1 of the same session and
episode, is one transition (s_k, a_k, r_{k+1}, s_{k+1}, terminal_{k+1}, masks_{k+1}) of one run
(`--run-id`; by default the run the recorder noted, else the only one in the file); the action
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
from pathlib import Path
from typing import TYPE_CHECKING, Any

from marl_ros.errors import UserError
from marl_ros.recording.commands import recording_command
from marl_ros.recording.mcap_io import RecordingPath, open_recording
from marl_ros.recording.run_choice import add_run_id_argument

if TYPE_CHECKING:
    import numpy as np

    from marl_ros.recording.transitions import LoggedTransitions, read_transitions

# numpy and `transitions` (numpy) are imported where they are used: the parser is built for
# `marl-ros --help` too, which should not load numpy.

__all__ = ["LoggedTransitions", "evaluate_model", "learn_offline", "model_meta",
           "read_transitions", "save_model"]

OFFLINE_ALGOS = ("lspi", "lstdq", "gtd")
OFFLINE_METHODS = ("mar", "independent", "joint")
META_KEY = "offline_meta"


FIT_CHUNK = 65536  # gtd: transitions turned into features and fitted at a time
LOAD_WAIT = 20.0  # s: gtd waits this long for the compiled steps before fitting in Python


def learn_offline(
    path: RecordingPath,
    algo: str = "lspi",
    method: str = "mar",
    out: str | os.PathLike[str] = "model.npz",
    domain: str | None = None,
    seed: int = 0,
    hyper: dict[str, Any] | None = None,
    epochs: int = 1,
    progress: bool = False,
    fit_chunk: int = FIT_CHUNK,
    run: int | str | None = None,
    compiled: bool | None = None,
) -> tuple[Path, LoggedTransitions, Any]:
    """Fit `algo`/`method` to the transitions of a recording (a file, a bag folder, a split
    set's folder or its parts in order) and save the agent to `out`; `progress` shows tqdm
    bars; gtd turns `fit_chunk` transitions into features at a time; `run` chooses whose
    messages (`read_transitions`: by default the run the recorder noted, or the only one).
    gtd's updates run in compiled code (`core.fast.steps`: the same bits as the Python path):
    `compiled` None after waiting up to LOAD_WAIT for the kernels to load (if they compile
    instead, the Python path fits until they are ready), True after waiting for them however
    long, False never. Returns (model path, the
    transitions, the agent)."""
    import numpy as np

    from marl_ros.recording.transitions import read_transitions

    if algo not in OFFLINE_ALGOS:
        raise UserError(f"--algo must be one of {', '.join(OFFLINE_ALGOS)}, got {algo!r}")
    if method not in OFFLINE_METHODS:
        raise UserError(f"--method must be one of {', '.join(OFFLINE_METHODS)}, got {method!r}")
    recording = open_recording(path)
    with _bar(progress, _message_total(recording), "reading", "msg") as bar:
        logged = read_transitions(recording, bar.update, run)
    cfg, agent = _agent_for(recording.label, logged, algo, method, seed, domain, hyper)
    keep = np.ones(len(logged), bool)
    next_actions = None
    if algo == "gtd" and agent.learner.config().get("target", "sarsa") == "sarsa":
        # the SARSA target needs the action taken next: steps whose next action is unknown
        # (where the run stopped) are left out; a terminal step needs none
        keep = logged.terminals | (logged.next_actions[:, 0] >= 0)
        next_actions = np.where(logged.terminals[:, None], logged.actions, logged.next_actions)
    rows = np.flatnonzero(keep)
    logged.counts["used"] = len(rows)

    def batch(part: np.ndarray) -> Any:
        return agent.transitions(logged.states[part], logged.actions[part],
                                 logged.rewards[part], logged.next_states[part],
                                 logged.terminals[part], logged.next_masks[part],
                                 None if next_actions is None else next_actions[part])

    if algo == "gtd":
        # online updates in order: fitting chunk after chunk is the same as one fit over all,
        # and only one chunk's features are in memory
        steps = _compiled_steps(compiled)
        logged.counts["fitted_compiled"] = 0
        with _bar(progress, epochs * len(rows), "fitting gtd", "transition") as bar:
            for _ in range(int(epochs)):
                for start in range(0, len(rows), fit_chunk):
                    part = rows[start:start + fit_chunk]
                    if _fit_in_order(agent.learner, batch(part), steps.steps_for(agent.learner)):
                        logged.counts["fitted_compiled"] += len(part)
                    bar.update(len(part))
    else:  # policy iteration needs the whole batch at once
        agent.fit(batch(rows))
    agent.total_steps = len(rows)
    meta = {"domain": cfg["domain"], "domain_params": cfg["domain_params"],
            "source": _source(path), "algo": algo, "method": method, "seed": seed,
            "counts": logged.counts, "streams": logged.streams, "episodes": logged.episodes,
            "run": logged.runs.describe() if logged.runs else None,
            "runs_found": {str(r): n for r, n in logged.run_counts.items()}}
    try:
        return save_model(agent, out, meta), logged, agent
    except OSError as err:
        raise UserError(f"cannot write the model {err.filename or out}: "
                        f"{err.strerror or err}") from None


def _compiled_steps(compiled: bool | None) -> Any:
    """The compiled steps' loader (`BackgroundSteps`) for `learn_offline`'s `compiled`."""
    import threading

    from marl_ros.core.fast.background import BackgroundSteps

    loaded = threading.Event()
    steps = BackgroundSteps(enabled=compiled is not False,
                            on_ready=lambda seconds, problem: loaded.set())
    # A cached load takes seconds when nothing else runs, several times that beside a Python
    # fit (the GIL): wait for it; only a compile (an empty cache) is worth fitting beside.
    loaded.wait(None if compiled else LOAD_WAIT if compiled is None else 0.0)
    if compiled:
        if not steps.ready:
            raise UserError(f"the compiled steps are not available: {steps.problem}")
    return steps


def _fit_in_order(learner: Any, batch: Any, steps: Any) -> bool:
    """One pass of online updates over `batch` in order, by `steps`: the learner's compiled
    steps (one call for the batch: `update_batch`), the same bits as its own `fit`, or the
    learner itself; whether compiled."""
    if steps is learner:
        learner.fit(batch, epochs=1)
        return False
    steps.update_batch(batch)
    return True


def _agent_for(source: Any, logged: LoggedTransitions, algo: str, method: str, seed: int,
               domain: str | None, hyper: dict[str, Any] | None) -> tuple[dict[str, Any], Any]:
    """The run configuration and a fresh agent for the recorded domain; UserError if the
    domain is unknown or its shapes differ from the recording's."""
    from marl_ros.experiments.config import resolve_config
    from marl_ros.experiments.runs import build_agent, make_env

    info = logged.info or {}
    domain = domain or info.get("domain")
    if not domain:
        raise UserError(f"{source} has no sim_info saying which domain it comes from; name it "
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
            f"{source} does not match domain {domain}: the recording has sub-action sizes "
            f"{logged.sizes} and states of {logged.states.shape[1]}, the domain "
            f"{tuple(env.sub_action_sizes)} and {agent.features.state_dim}")
    return cfg, agent


def _source(path: RecordingPath) -> str | list[str]:
    """The recording as the model's provenance names it (several parts: a list)."""
    if isinstance(path, str | os.PathLike):
        return str(path)
    parts = [str(p) for p in path]
    return parts[0] if len(parts) == 1 else parts


def _message_total(recording: Any) -> int:
    """The messages `read_transitions` reads: those of the sim streams' topics."""
    from marl_ros.recording.transitions import stream_topics

    topics = {t for streams in stream_topics(recording).values() for t in streams.values()}
    return sum(recording.topics[t].count for t in topics)


def _bar(show: bool, total: int, what: str, unit: str) -> Any:
    """A tqdm progress bar on stderr (a silent one unless `show`)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=what, unit=unit, unit_scale=True, disable=not show,
                dynamic_ncols=True, leave=False)


def save_model(agent: Any, path: str | os.PathLike[str], meta: dict[str, Any]) -> Path:
    """The agent's checkpoint (`Agent.save`, atomic) plus its provenance under `offline_meta`."""
    import numpy as np

    return agent.save(path, extra={META_KEY: np.array(json.dumps(meta))})


def model_meta(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The `offline_meta` of a model file ({} for a plain agent checkpoint)."""
    import numpy as np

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
    import numpy as np

    from marl_ros.experiments.config import parse_sets, set_params

    # keys and values checked against the learner's parameters (a bad --algo: learn_offline's)
    hyper = parse_sets(args.set or [], set_params(args.algo) if args.algo in OFFLINE_ALGOS
                       else None)
    model, logged, agent = learn_offline(
        args.file, args.algo, args.method, args.out, args.domain, args.seed, hyper, args.epochs,
        progress=not args.quiet, run=args.run_id)
    c = logged.counts
    print(f"{c['used']} of {len(logged)} transitions used, from {logged.episodes} episodes on "
          f"{', '.join(logged.streams)} ({c['observations']} observations, {c['commands']} "
          f"commands; skipped: {c['unanswered']} unanswered, {c['no_successor']} without a "
          f"next step, {c['rejected']} malformed)")
    others = c["other_run_observations"] + c["other_run_commands"]
    print(f"learned from {logged.runs.describe() if logged.runs else 'every run'}"
          + (f"; left out, as other runs': {c['other_run_observations']} observations and "
             f"{c['other_run_commands']} commands" if others else ""))
    omega = np.array2string(agent.omega, precision=4, suppress_small=True)
    if "fitted_compiled" in c:
        print(f"gtd: {c['fitted_compiled']} of {args.epochs * c['used']} updates in compiled "
              "code (the Python path fits until the kernels have loaded; the same numbers)")
    print(f"{args.algo}/{args.method}: Omega = {omega}, sum|Omega| = "
          f"{float(np.abs(agent.omega).sum()):.4f}")
    print(f"model written to {model} (Agent checkpoint; learner node: -p resume_from:={model})")
    return 0


def __getattr__(name: str) -> Any:
    """The re-exported `LoggedTransitions` and `read_transitions`, from `transitions` on first
    use (PEP 562)."""
    if name in ("LoggedTransitions", "read_transitions"):
        from marl_ros.recording import transitions

        return getattr(transitions, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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
    add_run_id_argument(learn, "observations and commands")
    learn.add_argument("--quiet", action="store_true", help="no progress bars")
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
