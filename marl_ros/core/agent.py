"""The per-step protocol shared by the in-process runner and the learner node: which transition
is learned when, and which random draws happen in which order.

    agent = Agent(learner, features)
    actions = agent.begin_episode(state, masks)                  # first composite action
    while actions is not None:
        result = env.step(actions.tolist())
        actions = agent.step(result.rewards, result.state, result.terminal, result.truncated,
                             env.valid_mask())               # learn, then the next action
    # None: the episode ended (terminal or truncated); call begin_episode with the new state

`step` first chooses the next action a' in s' with the current Theta (one epsilon-greedy draw,
`Learner.act`), then learns from (s, a, r, s', a') (`Learner.update`), then returns a'. On a
terminal step no a' is drawn and the target is r. On truncation (the step cap, not terminal) a'
is drawn as usual, the update bootstraps from s' with it, and None is returned.

Seeding (the sim node copies it, so that a lockstep ROS run is bit-identical to the in-process
run). For run seed `seed`:

- training domain: the first episode calls `env.reset(seed=seed)`, every later episode
  `env.reset()`, continuing the domain's generator;
- learner: `numpy.random.default_rng(SeedSequence(seed, spawn_key=(0,)))`, stream 0 of the seed
  (`marl_ros.core.learner_base.learner_rng`); all of training's randomness (exploration,
  tie-breaks) is drawn from it, inside `begin_episode` / `step` only;
- evaluation (runner only): a separate copy of the domain reset with `evaluation_seed(seed)` =
  the first 32-bit word of `SeedSequence(seed, spawn_key=(1,))` at the start of every
  evaluation, and greedy tie-breaks from its own generator `evaluation_rng(seed)` = stream 2,
  also re-created at every evaluation. Evaluation never touches the training domain or the
  learner's generator, so training with or without evaluation is identical.

`save(path)` writes the full state (learner arrays and generator state, features spec, pending
state and action, counters) to one .npz; `Agent.load(path)` continues bit-identically.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from marl_ros.core.features import Features, make_features
from marl_ros.core.learner_base import Learner
from marl_ros.core.learners import make_learner
from marl_ros.core.transitions import Transition, Transitions

CHECKPOINT_FORMAT = "marl_ros.agent/1"
PHI_ROWS = 65536  # `Agent.transitions` makes features this many states at a time
EVAL_DOMAIN_STREAM = 1
EVAL_TIES_STREAM = 2


def evaluation_seed(seed: int) -> int:
    """The seed of the evaluation copy of the domain for run seed `seed` (stream 1)."""
    ss = np.random.SeedSequence(int(seed), spawn_key=(EVAL_DOMAIN_STREAM,))
    return int(ss.generate_state(1, np.uint32)[0])


def evaluation_rng(seed: int) -> np.random.Generator:
    """The generator of greedy tie-breaks during evaluation for run seed `seed` (stream 2)."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(EVAL_TIES_STREAM,)))


class Agent:
    """A learner and its features driven one transition at a time (see the module docstring)."""

    def __init__(self, learner: Learner, features: Features) -> None:
        if learner.n_features != features.n_features:
            raise ValueError(
                f"learner expects {learner.n_features} state features but the features give "
                f"{features.n_features}"
            )
        self.learner = learner
        # What acts and learns: the learner itself, or the same steps compiled
        # (`core.fast.steps.CompiledSteps`); the two give the same bits, step for step.
        self.steps: Any = learner
        self.features = features
        self.n_sub_actions = learner.n_sub_actions
        self._zero_phi = np.zeros(features.n_features)
        self._phi: np.ndarray | None = None  # features of the current state
        self._actions: np.ndarray | None = None  # action chosen in it, not yet answered
        self.total_steps = 0  # transitions learned from
        self.episodes = 0  # episodes ended
        self.episode_steps = 0
        self.episode_return = 0.0  # sum over sub-actions and steps of the current episode
        self.last_episode_return = float("nan")
        self.last_episode_steps = 0

    # ----- the loop ---------------------------------------------------------------------------

    @property
    def in_episode(self) -> bool:
        """Whether an episode is under way (an action awaits its answer)."""
        return self._actions is not None

    def begin_episode(self, state: Any, masks: Any = None) -> np.ndarray:
        """Start an episode in `state` (legal indices `masks`, e.g. `env.valid_mask()`) and
        return the first composite action. An unfinished episode is dropped without learning."""
        phi = self._phi_of(state)
        self._phi = phi
        self._actions = self.steps.act(phi, self.learner.legal_array(masks))
        self.episode_steps = 0
        self.episode_return = 0.0
        return self._actions.copy()

    def step(
        self,
        rewards: Any,
        next_state: Any,
        terminal: bool,
        truncated: bool = False,
        masks: Any = None,
        on_next_action: Callable[[np.ndarray], None] | None = None,
    ) -> np.ndarray | None:
        """Learn from the answered action (`rewards` per sub-action, the next state and its
        legal `masks`) and return the next composite action, or None when the episode ended
        (terminal, or truncated: then the update still bootstraps from `next_state`).

        The next action is chosen with the current Theta before the update; when the episode
        goes on, `on_next_action(actions)` is called right then, so a node can send its command
        while it learns (the result is the same with or without it)."""
        if self._actions is None:
            raise RuntimeError("Agent.step called outside an episode; call begin_episode first")
        r = np.asarray(rewards, dtype=float)
        if r.shape != (self.n_sub_actions,) or not _all_finite(r):
            raise ValueError(
                f"rewards must be {self.n_sub_actions} finite numbers, got {np.asarray(rewards)!r}"
            )
        learner = self.learner
        if terminal:
            next_phi, next_actions = self._zero_phi, None
            legal = learner.padding_legal
        else:
            next_phi = self._phi_of(next_state)
            legal = learner.legal_array(masks)
            next_actions = self.steps.act(next_phi, legal)
            if on_next_action is not None and not truncated:
                on_next_action(next_actions.copy())
        self.steps.update(Transition(self._phi, self._actions, r, next_phi, next_actions, legal,
                                     bool(terminal)))
        self.total_steps += 1
        self.episode_steps += 1
        self.episode_return += float(r.sum())
        if terminal or truncated:
            self.episodes += 1
            self.last_episode_return = self.episode_return
            self.last_episode_steps = self.episode_steps
            self._phi = None
            self._actions = None
            return None
        self._phi = next_phi
        self._actions = next_actions
        return next_actions.copy()

    def _phi_of(self, state: Any) -> np.ndarray:
        s = np.asarray(state, dtype=float)
        if s.shape != (self.features.state_dim,) or not _all_finite(s):
            raise ValueError(
                f"state must be {self.features.state_dim} finite numbers, got {s!r}"
            )
        return self.features(s)

    # ----- offline ----------------------------------------------------------------------------

    def _phi_rows(self, states: Any, live: np.ndarray) -> np.ndarray:
        """phi of the `live` rows of `states` (T, D), +0.0 elsewhere, as (T, F): written
        `PHI_ROWS` rows at a time into one array (`Features.many`: row k equal to phi of
        state k, bit for bit) rather than stacked from T vectors (they and their stacked copy
        took twice the result's memory), each state checked as `_phi_of` does."""
        states = np.asarray(states, dtype=float)
        if not len(states) and not len(live):
            return np.zeros((0, self.features.n_features))
        if states.ndim != 2 or len(states) != len(live) or \
                states.shape[1] != self.features.state_dim:
            raise ValueError(f"states must be ({len(live)}, {self.features.state_dim}), got "
                             f"shape {states.shape}")
        out = np.zeros((len(states), self.features.n_features))
        for start in range(0, len(states), PHI_ROWS):
            rows = start + np.flatnonzero(live[start:start + PHI_ROWS])
            part = states[rows]
            bad = ~np.isfinite(part).all(axis=1)
            if bad.any():
                self._phi_of(part[np.argmax(bad)])  # raises, naming the state
            out[rows] = self.features.many(part)
        return out

    def transitions(
        self,
        states: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_states: np.ndarray,
        terminals: np.ndarray,
        next_masks: np.ndarray | None = None,
        next_actions: np.ndarray | None = None,
    ) -> Transitions:
        """A `Transitions` batch from logged states (T, D), actions (T, N), rewards (T, N),
        next states, terminal flags, legal indices of the next states (T, N, A; None: all
        legal) and optionally the next actions taken (for gtd's SARSA target)."""
        terminals = np.asarray(terminals, bool)
        phi = self._phi_rows(states, np.ones(len(terminals), bool))
        next_phi = self._phi_rows(next_states, ~terminals)  # a terminal s' has phi 0
        pad = self.learner.padding_legal
        if next_masks is None:
            legal = np.broadcast_to(pad, (len(states), *pad.shape)).copy()
        else:
            legal = np.asarray(next_masks, bool) & pad
        return Transitions(
            phi, np.asarray(actions, np.intp), np.asarray(rewards, float), next_phi, terminals,
            legal, None if next_actions is None else np.asarray(next_actions, np.intp),
        )

    def fit(self, batch: Transitions) -> Agent:
        """Batch learning (LSPI/LSTDQ policy iteration, or TD passes over the batch)."""
        self.learner.fit(batch)
        return self

    # ----- public state -------------------------------------------------------------------------

    theta = property(lambda self: self.learner.theta, doc="The learner's Theta (d x N, a copy).")
    omega = property(lambda self: self.learner.omega, doc="The learner's Omega (N x N).")

    # ----- checkpoints ------------------------------------------------------------------------

    def state_dict(self) -> dict[str, np.ndarray]:
        """The agent's and its learner's full state as named arrays (what `save` writes)."""
        meta = {
            "format": CHECKPOINT_FORMAT,
            "features": self.features.spec(),
            "total_steps": self.total_steps,
            "episodes": self.episodes,
            "episode_steps": self.episode_steps,
            "episode_return": self.episode_return,
            "last_episode_return": self.last_episode_return,
            "last_episode_steps": self.last_episode_steps,
            "in_episode": self._actions is not None,
        }
        state = {"agent_meta": np.array(json.dumps(meta))}
        if self._actions is not None:
            state["agent_phi"] = self._phi.copy()
            state["agent_actions"] = self._actions.copy()
        for key, value in self.learner.state_dict().items():
            state[f"learner_{key}"] = value
        return state

    def save(
        self, path: str | os.PathLike[str], extra: dict[str, np.ndarray] | None = None
    ) -> Path:
        """Write the full state to `path` (.npz), atomically (a crash never leaves half a
        file); `extra` entries (e.g. an offline model's provenance) are stored beside it and
        ignored by `load`."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as handle:
                np.savez(handle, **self.state_dict(), **(extra or {}))
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return path

    @classmethod
    def from_state_dict(cls, state: dict[str, np.ndarray]) -> Agent:
        """The agent `state_dict` describes (ValueError if parts are missing)."""
        try:
            meta = json.loads(str(state["agent_meta"]))
            if meta.get("format") != CHECKPOINT_FORMAT:
                raise ValueError(f"unknown checkpoint format {meta.get('format')!r}")
            learner_state = {k[len("learner_"):]: v for k, v in state.items()
                             if k.startswith("learner_")}
            config = json.loads(str(learner_state["config"]))
            features = make_features(**meta["features"])
            learner = make_learner(**config)
            learner.load_state_dict(learner_state)
            agent = cls(learner, features)
            for key in ("total_steps", "episodes", "episode_steps", "episode_return",
                        "last_episode_return", "last_episode_steps"):
                setattr(agent, key, meta[key])
            if meta["in_episode"]:
                agent._phi = np.asarray(state["agent_phi"], float).copy()
                agent._actions = np.asarray(state["agent_actions"]).astype(np.intp)
        except (KeyError, TypeError, json.JSONDecodeError) as err:
            raise ValueError(f"not a complete marl_ros agent checkpoint ({err!r})") from None
        return agent

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Agent:
        """An agent from a file written by `save` (ValueError naming the file if it is missing
        parts, truncated or not a checkpoint)."""
        try:
            with np.load(path, allow_pickle=False) as data:
                state = {key: data[key] for key in data.files}
            return cls.from_state_dict(state)
        except (ValueError, OSError, zipfile.BadZipFile, EOFError) as err:
            raise ValueError(f"cannot load agent checkpoint {str(path)!r}: {err}") from None


def _all_finite(values: np.ndarray) -> bool:
    """Whether a short 1-D float array is all finite (plain Python: cheaper than numpy here)."""
    return all(map(math.isfinite, values.tolist()))


def make_agent(
    algo: str,
    method: str,
    features: Features,
    sub_action_sizes: tuple[int, ...] | list[int],
    gamma: float,
    seed: int,
    **hyper: Any,
) -> Agent:
    """`Agent(make_learner(algo, method, features.n_features, sizes, gamma, seed, **hyper),
    features)`."""
    learner = make_learner(algo, method, features.n_features, sub_action_sizes, gamma, seed,
                           **hyper)
    return Agent(learner, features)
