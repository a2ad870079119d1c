"""The common base of the three simulated domains: the step result, validated parameters, the
validation of sub-action indices, the random generator and the episode bookkeeping.

Interface (Gymnasium-like, RLPy's separation of domain and agent), see the domain spec:

    env = make_domain("pst", n_uavs=3)
    state = env.reset(seed=7)          # np.ndarray float64
    result = env.step([0, 1, 2])       # one index per sub-action
    result.state, result.rewards, result.terminal, result.truncated, result.reward

Seeding: `reset(seed=s)` makes a new `numpy.random.Generator` from `s`; `reset()` keeps the
current generator and continues its stream (so later episodes differ from the first but the whole
run is reproducible). A domain that was never seeded seeds itself with `DEFAULT_SEED` (0) on its
first `reset()`: runs are deterministic unless a caller asks for something else.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple

import numpy as np

from marl_ros.core.params import ParamSpec, validate_all

DEFAULT_SEED = 0


class Substitution(NamedTuple):
    """An illegal-but-in-range sub-action that the domain replaced by a legal one."""

    sub_action: int  # position in the composite action
    name: str  # the sub-action's name, e.g. "uav2"
    requested: int  # index that was asked for
    applied: int  # index that was applied instead


@dataclass(slots=True)
class StepResult:
    """What one `step` returns.

    `rewards` holds one reward per sub-action; they sum to `reward`, the domain's single (RLPy)
    reward. `truncated` is True when the episode reached the step cap without being terminal
    (a learner still bootstraps from `state`). `substituted` lists the sub-actions that were
    illegal in the state they were sent in and what was applied instead (PST only).
    """

    state: np.ndarray
    rewards: np.ndarray
    terminal: bool
    truncated: bool
    reward: float
    substituted: tuple[Substitution, ...] = field(default=())

    @property
    def done(self) -> bool:
        """The episode is over (terminal or truncated): call `reset()` before stepping again."""
        return self.terminal or self.truncated


# Domain parameters are described like the learners' and the nodes' (type, default, range,
# meaning); `ParamSpec` validates them and gives the ROS parameter descriptors.
Parameter = ParamSpec


def physics_field(physics: Mapping[str, Any], key: str, length: int | None = None) -> Any:
    """One entry of a snapshot's physics, with its length checked."""
    try:
        value = physics[key]
    except (KeyError, TypeError):
        raise ValueError(f"snapshot physics lacks {key!r}") from None
    if length is not None:
        try:
            n = len(value)
        except TypeError:
            n = None
        if n != length:
            raise ValueError(f"snapshot physics {key!r} must have {length} entries, got {value!r}")
    return value


class Domain:
    """Base class of the simulated domains. Subclasses set the class attributes and implement
    `_initial_state`, `_transition` and, if some indices can be illegal, `valid_mask`."""

    name: ClassVar[str]
    description: ClassVar[str]  # one line for people: what the domain is
    PARAMETERS: ClassVar[tuple[Parameter, ...]]
    gamma: ClassVar[float]
    episode_cap: ClassVar[int]

    # set per instance by subclasses (they may depend on parameters)
    sub_action_names: tuple[str, ...]
    sub_action_sizes: tuple[int, ...]
    sub_action_choices: tuple[tuple[str, ...], ...]  # what each index means, per sub-action
    state_labels: tuple[str, ...]  # one name per entry of the state vector

    def __init__(self, **params: Any) -> None:
        self.params: dict[str, Any] = self.validate_params(params)
        self._rng: np.random.Generator | None = None
        self._steps = 0
        self._started = False
        self._done = False
        self._state = np.zeros(0)

    # ----- parameters -------------------------------------------------------------------------

    @classmethod
    def validate_params(cls, params: Mapping[str, Any]) -> dict[str, Any]:
        """All parameters with defaults filled in, each validated; unknown names are refused
        with the list of valid ones."""
        return validate_all(cls.PARAMETERS, params, f"domain '{cls.name}'")

    # ----- sizes and names ----------------------------------------------------------------------

    @property
    def n_sub_actions(self) -> int:
        """N, the number of sub-actions."""
        return len(self.sub_action_sizes)

    @property
    def state_dim(self) -> int:
        """The length of the state vector."""
        return len(self.state_labels)

    @property
    def steps(self) -> int:
        """Steps taken in the current episode."""
        return self._steps

    @property
    def state(self) -> np.ndarray:
        """A copy of the current observable state."""
        return self._state.copy()

    @property
    def rng(self) -> np.random.Generator | None:
        """The domain's generator (None before the first reset)."""
        return self._rng

    # ----- episode -------------------------------------------------------------------------

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start an episode and return its first state. `seed` given: a new Generator from it;
        `None`: keep the current generator (or seed `DEFAULT_SEED` if there is none yet)."""
        if seed is not None:
            if isinstance(seed, bool | np.bool_) or not isinstance(seed, numbers.Integral):
                raise ValueError(f"seed must be a non-negative integer or None, got {seed!r}")
            if seed < 0:
                raise ValueError(f"seed must be a non-negative integer or None, got {seed!r}")
            self._rng = np.random.default_rng(int(seed))
        elif self._rng is None:
            self._rng = np.random.default_rng(DEFAULT_SEED)
        self._steps = 0
        self._started = True
        self._done = False
        self._state = self._initial_state()
        return self._state.copy()

    def step(self, indices: Sequence[int] | np.ndarray) -> StepResult:
        """Apply one composite action (one index per sub-action) and return the result."""
        if self._done or not self._started:
            raise RuntimeError(
                f"{self.name}: the episode ended at step {self._steps}; call reset() before "
                "step()"
                if self._started
                else f"{self.name}: call reset() before the first step()"
            )
        idx = self.check_indices(indices)
        state, rewards, terminal, reward, substituted = self._transition(idx)
        self._steps += 1
        truncated = not terminal and self._steps >= self.episode_cap
        self._done = terminal or truncated
        self._state = state
        return StepResult(state.copy(), rewards, terminal, truncated, reward, substituted)

    def check_indices(self, indices: Sequence[int] | np.ndarray) -> list[int]:
        """The indices as a list of Python ints, or ValueError naming the offending sub-action
        and its allowed range (wrong count, non-integer, NaN, bool, out of range)."""
        sizes = self.sub_action_sizes
        try:
            n = len(indices)
        except TypeError:
            raise ValueError(
                f"{self.name}: expected a sequence of {len(sizes)} sub-action indices "
                f"({', '.join(self.sub_action_names)}), got {indices!r}"
            ) from None
        if n != len(sizes):
            raise ValueError(
                f"{self.name}: expected {len(sizes)} sub-action indices "
                f"({', '.join(self.sub_action_names)}), got {n}"
            )
        out = []
        for i, value in enumerate(indices):
            if type(value) is int and 0 <= value < sizes[i]:  # fast path
                out.append(value)
                continue
            if isinstance(value, numbers.Integral) and not isinstance(value, bool | np.bool_):
                k = int(value)
                if 0 <= k < sizes[i]:
                    out.append(k)
                    continue
            raise ValueError(
                f"{self.name}: sub-action {i} '{self.sub_action_names[i]}' needs an integer "
                f"index in 0..{sizes[i] - 1}, got {value!r}"
            )
        return out

    def valid_mask(self) -> list[np.ndarray]:
        """Which indices are legal now: one boolean array per sub-action. Default: all legal.
        The arrays are read-only and may be shared between calls."""
        masks = getattr(self, "_all_legal", None)
        if masks is None:
            masks = []
            for size in self.sub_action_sizes:
                m = np.ones(size, dtype=bool)
                m.flags.writeable = False
                masks.append(m)
            self._all_legal = masks
        return list(masks)

    # ----- exact continuation ------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        """Everything needed to continue exactly from here (hidden state and the generator's
        state included), as plain Python data. `restore` takes it back."""
        return {
            "domain": self.name,
            "params": dict(self.params),
            "steps": self._steps,
            "started": self._started,
            "done": self._done,
            "rng": None if self._rng is None else self._rng.bit_generator.state,
            "physics": self._physics(),
        }

    def restore(self, snapshot: Mapping[str, Any]) -> np.ndarray:
        """Continue from a `snapshot()` of a domain with the same name and parameters; the
        physics may have been edited (e.g. to test a rule from a chosen state), and is validated.
        Returns the restored state."""
        try:
            name, params = snapshot["domain"], snapshot["params"]
            steps, started, done = snapshot["steps"], snapshot["started"], snapshot["done"]
            rng_state, physics = snapshot["rng"], snapshot["physics"]
        except (KeyError, TypeError) as err:
            raise ValueError(f"not a {self.name} snapshot: missing {err}") from None
        if name != self.name or dict(params) != self.params:
            raise ValueError(
                f"snapshot of {name} {dict(params)} cannot be restored into {self.name} "
                f"{self.params}"
            )
        if not isinstance(steps, int) or not 0 <= steps <= self.episode_cap:
            raise ValueError(f"snapshot 'steps' must be in 0..{self.episode_cap}, got {steps!r}")
        state = self._restore_physics(physics)
        if rng_state is None:
            self._rng = None
        else:
            rng = np.random.default_rng(0)
            try:
                rng.bit_generator.state = rng_state
            except (TypeError, ValueError, KeyError) as err:
                raise ValueError(f"snapshot 'rng' is not a generator state: {err}") from None
            self._rng = rng
        self._steps = steps
        self._started = bool(started)
        self._done = bool(done)
        self._state = state
        return state.copy()

    # ----- for subclasses ----------------------------------------------------------------------

    def _physics(self) -> dict[str, Any]:
        """The domain's own state (observable and hidden) as plain Python data."""
        raise NotImplementedError

    def _restore_physics(self, physics: Mapping[str, Any]) -> np.ndarray:
        """Validate and set `_physics()` data; return the observable state vector."""
        raise NotImplementedError

    def _initial_state(self) -> np.ndarray:
        raise NotImplementedError

    def _transition(
        self, idx: list[int]
    ) -> tuple[np.ndarray, np.ndarray, bool, float, tuple[Substitution, ...]]:
        """(next state, per-sub-action rewards, terminal, single reward, substitutions)."""
        raise NotImplementedError

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.params.items())
        return f"{type(self).__name__}({args})"
