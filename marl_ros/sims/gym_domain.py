"""Any Gymnasium environment with a MultiDiscrete action space as one of our domains, so that the
learners (one value function per sub-action, Omega between them) run on it unchanged.

    from marl_ros.sims.gym_domain import GymDomain
    env = GymDomain("marl_ros/GridWorld-v0", make_kwargs={"noise": 0.0})
    state = env.reset(seed=3)
    result = env.step([2, 1])            # StepResult, as from make_domain

How the Gymnasium env maps onto the Domain protocol of `marl_ros.sims.domain`:

- sub-actions: the entries of the `MultiDiscrete` action space (a `Discrete` space is one
  sub-action); index k of entry i is the action value `start[i] + k`;
- state: the observation (a `Box` of any shape) flattened to a float64 vector;
- legal masks: `info["action_mask"]` of the last `reset`/`step` if the env gives it (a sequence
  of one array per sub-action, or one flat array of sum(sizes) entries), else all legal;
- per-sub-action rewards: `info["sub_action_rewards"]` if the env gives them (one per
  sub-action), else the reward split equally;
- substitutions: `info["substitutions"]` if given (our envs), else none;
- names: the unwrapped env's `sub_action_names`, `sub_action_choices` and `state_labels` if it
  has them, else "a0", "a1", ... and "s0", "s1", ...;
- gamma: the parameter `gamma`; default the unwrapped env's `gamma` attribute, else 0.99;
- episode cap: the parameter `episode_cap`; default the env spec's `max_episode_steps`, else
  the unwrapped env's `episode_cap`, else 1000. An episode is truncated where the env says so
  or at the cap, whichever comes first (and never when it is terminal);
- seeding: `reset(seed=s)` calls the env's `reset(seed=s)`, `reset()` continues its stream, and
  the first `reset()` without a seed uses `DEFAULT_SEED`, as every domain does.

Ids in the `marl_ros/` namespace are registered by `marl_ros.gym`, an outer layer this module does
not import: they are made through Gymnasium's own "module:id" form, which imports it by name.
Third-party envs: any registered id, or "package.module:Id-v0" to import the module that
registers it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from marl_ros.sims.domain import DEFAULT_SEED, Domain, Parameter, StepResult, Substitution

DEFAULT_GAMMA = 0.99
DEFAULT_EPISODE_CAP = 1000
OWN_NAMESPACE = "marl_ros/"
OWN_MODULE = "marl_ros.gym"


def make_gym_env(gym_id: str, **make_kwargs: Any) -> gymnasium.Env:
    """`gymnasium.make(gym_id, **make_kwargs)`; our own ids need no import first. Unknown ids
    raise ValueError saying how to name the module that registers them."""
    full_id = gym_id
    if gym_id.startswith(OWN_NAMESPACE) and gym_id not in gymnasium.registry:
        full_id = f"{OWN_MODULE}:{gym_id}"
    try:
        return gymnasium.make(full_id, **make_kwargs)
    except gymnasium.error.Error as err:
        raise ValueError(f"Gymnasium id {gym_id!r}: {err} (a third-party env: give "
                         "'package.module:Id-v0' to import the module that registers it)") from None


def action_layout(space: spaces.Space) -> tuple[tuple[int, ...], np.ndarray]:
    """(sizes, start values) of a MultiDiscrete (or Discrete) action space; ValueError
    otherwise."""
    if isinstance(space, spaces.Discrete):
        return (int(space.n),), np.array([int(space.start)], dtype=np.int64)
    if isinstance(space, spaces.MultiDiscrete) and space.nvec.ndim == 1:
        return tuple(int(n) for n in space.nvec), np.asarray(space.start, dtype=np.int64)
    raise ValueError(f"the action space must be MultiDiscrete (one entry per sub-action) or "
                     f"Discrete, got {space}")


class GymDomain(Domain):
    """A Gymnasium env behind the Domain protocol (see the module docstring)."""

    name = "gym"
    description = "a Gymnasium environment with a MultiDiscrete action space"
    PARAMETERS = (
        Parameter("gamma", float, DEFAULT_GAMMA,
                  "discount (default: the env's gamma attribute, else 0.99)", 0.0, 1.0),
        Parameter("episode_cap", int, DEFAULT_EPISODE_CAP,
                  "steps after which an episode is truncated (default: the spec's "
                  "max_episode_steps, else the env's episode_cap, else 1000)", 1, 10**9),
    )

    def __init__(self, gym_id: str | None = None, *, env: gymnasium.Env | None = None,
                 make_kwargs: Mapping[str, Any] | None = None, **params: Any) -> None:
        if (gym_id is None) == (env is None):
            raise ValueError("give either a Gymnasium id or an env")
        if env is None:
            env = make_gym_env(str(gym_id), **dict(make_kwargs or {}))
        elif make_kwargs:
            raise ValueError("make_kwargs need a Gymnasium id, not an env")
        self.env = env
        self.gym_id = gym_id if gym_id is not None else getattr(env.spec, "id", None)
        inner = env.unwrapped
        defaults = {"gamma": float(getattr(inner, "gamma", DEFAULT_GAMMA))}
        spec_cap = getattr(env.spec, "max_episode_steps", None)
        defaults["episode_cap"] = int(spec_cap or getattr(inner, "episode_cap", 0)
                                      or DEFAULT_EPISODE_CAP)
        super().__init__(**{**defaults, **params})
        self.gamma = self.params["gamma"]
        self.episode_cap = self.params["episode_cap"]
        self.sub_action_sizes, self._start = action_layout(env.action_space)
        n = len(self.sub_action_sizes)
        if not isinstance(env.observation_space, spaces.Box):
            raise ValueError(f"the observation space must be a Box, got {env.observation_space}")
        dim = int(np.prod(env.observation_space.shape))
        self.sub_action_names = _names(inner, "sub_action_names", n, "a")
        self.state_labels = _names(inner, "state_labels", dim, "s")
        choices = getattr(inner, "sub_action_choices", None)
        self.sub_action_choices = tuple(tuple(c) for c in choices) if _fits(choices, n) else \
            tuple(tuple(str(s + k) for k in range(a))
                  for s, a in zip(self._start.tolist(), self.sub_action_sizes, strict=True))
        self._seed_next: int | None = None
        self._masks: list[np.ndarray] | None = None
        self._env_truncated = False

    @property
    def rng(self) -> np.random.Generator | None:
        """The env's generator (None before the first reset)."""
        return self.env.unwrapped.np_random if self._started else None

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Reset the env: with `seed`, Gymnasium's `reset(seed=seed)`; without, continue (the
        first reset uses DEFAULT_SEED)."""
        self._seed_next = seed if seed is not None or self._started else DEFAULT_SEED
        return super().reset(seed)

    def _initial_state(self) -> np.ndarray:
        obs, info = self.env.reset(seed=self._seed_next)
        self._env_truncated = False
        self._read_masks(info)
        return self._state_of(obs)

    def step(self, indices: Sequence[int] | np.ndarray) -> StepResult:
        """One composite action; truncated where the env truncates or at `episode_cap`."""
        result = super().step(indices)
        if self._env_truncated and not result.done:
            result.truncated = True
            self._done = True
        return result

    def _transition(self, idx: list[int]):
        action = np.asarray(idx, dtype=np.int64) + self._start
        if isinstance(self.env.action_space, spaces.Discrete):
            action = action[0]
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._env_truncated = bool(truncated)
        self._read_masks(info)
        reward = float(reward)
        rewards = _sub_rewards(info, reward, len(idx))
        substituted = tuple(s for s in info.get("substitutions", ())
                            if isinstance(s, Substitution))
        return self._state_of(obs), rewards, bool(terminated), reward, substituted

    def valid_mask(self) -> list[np.ndarray]:
        """The masks of the env's last info, or all legal."""
        return list(self._masks) if self._masks is not None else super().valid_mask()

    def _state_of(self, obs: Any) -> np.ndarray:
        return np.array(obs, dtype=np.float64).reshape(-1)

    def _read_masks(self, info: Mapping[str, Any]) -> None:
        given = info.get("action_mask")
        self._masks = None if given is None else _split_masks(given, self.sub_action_sizes,
                                                              self.sub_action_names)

    def default_features(self) -> dict[str, Any]:
        """Gaussian RBFs over the observation's range: scale = the larger |bound| of each entry
        where the Box bounds it (1 where it is unbounded or zero)."""
        low = np.asarray(self.env.observation_space.low, dtype=np.float64).reshape(-1)
        high = np.asarray(self.env.observation_space.high, dtype=np.float64).reshape(-1)
        scale = np.maximum(np.abs(low), np.abs(high))
        scale[~np.isfinite(scale) | (scale == 0)] = 1.0
        return {"name": "rbf", "scales": scale.tolist()}

    def _physics(self) -> dict:
        raise NotImplementedError("a Gymnasium env cannot be snapshotted")

    def _restore_physics(self, physics) -> np.ndarray:
        raise NotImplementedError("a Gymnasium env cannot be restored from a snapshot")

    def close(self) -> None:
        """Close the env."""
        self.env.close()

    def __repr__(self) -> str:
        return f"GymDomain({self.gym_id!r}, gamma={self.gamma}, episode_cap={self.episode_cap})"


def _fits(values: Any, n: int) -> bool:
    return isinstance(values, Sequence) and not isinstance(values, str) and len(values) == n


def _names(inner: Any, attr: str, n: int, prefix: str) -> tuple[str, ...]:
    values = getattr(inner, attr, None)
    if _fits(values, n) and all(isinstance(v, str) for v in values):
        return tuple(values)
    return tuple(f"{prefix}{i}" for i in range(n))


def _sub_rewards(info: Mapping[str, Any], reward: float, n: int) -> np.ndarray:
    given = info.get("sub_action_rewards")
    if given is not None:
        rewards = np.array(given, dtype=np.float64).reshape(-1)
        if rewards.shape != (n,) or not np.all(np.isfinite(rewards)):
            raise ValueError(f"info['sub_action_rewards'] must hold {n} finite numbers, got "
                             f"{given!r}")
        return rewards
    return np.full(n, reward / n)


def _split_masks(given: Any, sizes: Sequence[int], names: Sequence[str]) -> list[np.ndarray]:
    """One read-only boolean array per sub-action from info["action_mask"]."""
    if isinstance(given, np.ndarray) and given.ndim == 1 and len(given) == sum(sizes):
        given = np.split(given, np.cumsum(sizes)[:-1])
    if not _fits(given, len(sizes)) and not (isinstance(given, np.ndarray) and
                                             len(given) == len(sizes)):
        raise ValueError(f"info['action_mask'] must hold one mask per sub-action "
                         f"({len(sizes)}) or {sum(sizes)} flags, got {given!r}")
    masks = []
    for mask, size, name in zip(given, sizes, names, strict=True):
        m = np.array(mask, dtype=bool).reshape(-1)
        if m.shape != (size,) or not m.any():
            raise ValueError(f"info['action_mask'] for sub-action '{name}' must be {size} flags "
                             f"with at least one legal, got {mask!r}")
        m.flags.writeable = False
        masks.append(m)
    return masks
