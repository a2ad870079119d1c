"""Our three domains as Gymnasium environments (`gymnasium.make("marl_ros/PST-v0")`).

    import gymnasium, marl_ros.gym
    env = gymnasium.make("marl_ros/PST-v0", n_uavs=4)      # domain parameters as make kwargs
    obs, info = env.reset(seed=7)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample(
        mask=info["action_mask"]))
    info["sub_action_rewards"]                              # one reward per UAV, summing to reward

Spaces: the action space is `MultiDiscrete(sub_action_sizes)` (one entry per sub-action, in the
domain's order); the observation is the domain's state vector in a float64 `Box` whose bounds
are the domain's (GridWorld: the map; PST: locations 0..3, fuel 0..10, parts 0/1; helicopter:
unbounded position, velocity and rate, since the step that leaves the limits is observed, and
the quaternion's vector part in [-1, 1]).

`info` (from `reset` and `step`): `action_mask`, a tuple of one int8 array per sub-action (1 =
legal in the returned state; `action_space.sample(mask=info["action_mask"])` draws a legal
action); after a step also `sub_action_rewards` (float64, one per sub-action, their sum is the
reward), `substituted` (int8 per sub-action: 1 where an illegal index was replaced, PST) and
`substitutions` (the domain's `Substitution` records: which index was asked for, which applied).

Episode end: `terminated` is the domain's terminal flag; `truncated` is set by the domain's own
episode cap (`env.unwrapped.episode_cap`: 1000 steps for GridWorld and PST, 6000 for the
helicopter), exactly where `make_domain` sets `StepResult.truncated`. No `TimeLimit` wrapper is
registered; `gymnasium.make(..., max_episode_steps=N)` adds one that truncates earlier.

Seeding as Gymnasium specifies: `reset(seed=s)` starts the domain's generator from `s` (the
same stream as `make_domain(...).reset(seed=s)`); `reset()` continues it; the very first
`reset()` without a seed draws one from the operating system's entropy. `env.np_random` is the
domain's generator itself.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from marl_ros.sims import Domain, make_domain
from marl_ros.sims.pst import FULL_FUEL, SURVEIL

INFO_MASK = "action_mask"
INFO_REWARDS = "sub_action_rewards"
INFO_SUBSTITUTED = "substituted"


def observation_bounds(domain: Domain) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of the domain's state vector, float64; infinite where nothing bounds it."""
    dim = domain.state_dim
    if domain.name == "gridworld":
        return np.zeros(dim), np.array([domain.rows - 1, domain.cols - 1], dtype=np.float64)
    if domain.name == "pst":
        n = domain.n_uavs
        high = [float(SURVEIL)] * n + [float(FULL_FUEL)] * n + [1.0] * (2 * n)
        return np.zeros(dim), np.array(high)
    if domain.name == "helicopter":
        # the terminal step is observed beyond the limits of domains.md, by an amount the gusts
        # do not bound; the quaternion's vector part stays in [-1, 1]
        low = np.array([-np.inf] * 9 + [-1.0] * 3)
        return low, -low
    return np.full(dim, -np.inf), np.full(dim, np.inf)


def mask_info(masks: Sequence[np.ndarray]) -> tuple[np.ndarray, ...]:
    """Legal masks as Gymnasium's MultiDiscrete sampling takes them: one new int8 array each."""
    return tuple(np.asarray(m, dtype=np.int8) for m in masks)


def reset_seeded(domain: Domain, seed: int | None) -> tuple[np.ndarray, int | None]:
    """`domain.reset` with Gymnasium's seeding: a seed given seeds, none continues the current
    stream, and a domain never seeded gets a seed from the OS entropy (returned, else None)."""
    if seed is None and domain.rng is None:
        seed = int(np.random.SeedSequence().entropy)
    return domain.reset(seed=seed), seed


class DomainEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """A `marl_ros.sims` domain behind Gymnasium's API (see the module docstring)."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, domain: str, render_mode: str | None = None, **params: Any) -> None:
        if render_mode is not None:
            raise ValueError(f"render_mode {render_mode!r} is not supported; marl_ros envs "
                             "do not render (use render_mode=None)")
        self.domain = make_domain(domain, **params)
        self.render_mode = None
        self.action_space = spaces.MultiDiscrete(
            np.array(self.domain.sub_action_sizes, dtype=np.int64))
        low, high = observation_bounds(self.domain)
        self.observation_space = spaces.Box(low, high, dtype=np.float64)

    # The domain's facts, for learners that want them (gamma is not part of Gymnasium's API).
    @property
    def gamma(self) -> float:
        """The domain's discount."""
        return float(self.domain.gamma)

    @property
    def episode_cap(self) -> int:
        """Steps after which the domain truncates an episode."""
        return int(self.domain.episode_cap)

    @property
    def sub_action_names(self) -> tuple[str, ...]:
        """One name per entry of the action."""
        return tuple(self.domain.sub_action_names)

    @property
    def sub_action_choices(self) -> tuple[tuple[str, ...], ...]:
        """What each index of each sub-action means."""
        return tuple(tuple(c) for c in self.domain.sub_action_choices)

    @property
    def state_labels(self) -> tuple[str, ...]:
        """One name per entry of the observation."""
        return tuple(self.domain.state_labels)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; `options` is accepted and unused."""
        state, seeded = reset_seeded(self.domain, seed)
        if seeded is not None:
            super().reset(seed=seeded)  # np_random_seed, as Gymnasium records it
            self._np_random = self.domain.rng  # one generator: the domain's
        return state, {INFO_MASK: mask_info(self.domain.valid_mask())}

    def step(
        self, action: Sequence[int] | np.ndarray
    ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One composite action: one index per sub-action (ValueError naming a bad one)."""
        result = self.domain.step(action)
        flags = np.zeros(self.domain.n_sub_actions, dtype=np.int8)
        for s in result.substituted:
            flags[s.sub_action] = 1
        info = {
            INFO_MASK: mask_info(self.domain.valid_mask()),
            INFO_REWARDS: np.array(result.rewards, dtype=np.float64),
            INFO_SUBSTITUTED: flags,
            "substitutions": tuple(result.substituted),
        }
        return (result.state, float(result.reward), bool(result.terminal),
                bool(result.truncated), info)
