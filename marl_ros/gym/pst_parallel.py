"""PST as a PettingZoo `ParallelEnv`: one agent per UAV ("uav1", "uav2", ...), each with its own
reward (the domain's per-UAV share: its own fuel, an equal share of the surveillance reward, the
crash penalty split over the UAVs that crashed; they sum to the team reward).

    from marl_ros.gym import pst_parallel_env
    env = pst_parallel_env(n_uavs=3)
    observations, infos = env.reset(seed=7)
    while env.agents:
        actions = {a: env.action_space(a).sample(mask=observations[a]["action_mask"])
                   for a in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)

Each agent observes the whole team state (the domain's state vector) and its own legal moves, as
PettingZoo recommends for action masking: `{"observation": Box, "action_mask": int8 (3,)}` with
RETREAT, LOITER, ADVANCE. An illegal move is replaced by the domain's rule (LOITER if legal,
else RETREAT); `infos[agent]` says `substituted` and the index `applied`. The episode ends for
all agents at once (a crash: terminated; the cap of 1000 steps: truncated), and `env.agents` is
then empty. Seeding as `DomainEnv`: `reset(seed=s)` seeds, `reset()` continues.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marl_ros.gym.domain_env import observation_bounds, reset_seeded
from marl_ros.sims import make_domain


class PSTParallelEnv(ParallelEnv):
    """PST with one PettingZoo agent per UAV (see the module docstring)."""

    metadata: dict[str, Any] = {"name": "marl_ros_pst_v0", "render_modes": [],
                                "is_parallelizable": True}

    def __init__(self, render_mode: str | None = None, **params: Any) -> None:
        if render_mode is not None:
            raise ValueError(f"render_mode {render_mode!r} is not supported (use None)")
        self.render_mode = None
        self.domain = make_domain("pst", **params)
        self.possible_agents: list[str] = list(self.domain.sub_action_names)
        self.agents: list[str] = []
        low, high = observation_bounds(self.domain)
        self._state_space = spaces.Box(low, high, dtype=np.float64)
        self._spaces = {
            agent: (spaces.Dict({
                "observation": spaces.Box(low, high, dtype=np.float64),
                "action_mask": spaces.Box(0, 1, shape=(size,), dtype=np.int8),
            }), spaces.Discrete(size))
            for agent, size in zip(self.possible_agents, self.domain.sub_action_sizes,
                                   strict=True)
        }

    def observation_space(self, agent: str) -> spaces.Dict:
        """The agent's observation: the team state and its own action mask (always the same
        object, as PettingZoo requires)."""
        return self._spaces[agent][0]

    def action_space(self, agent: str) -> spaces.Discrete:
        """The agent's move: 0 RETREAT, 1 LOITER, 2 ADVANCE."""
        return self._spaces[agent][1]

    @property
    def state_space(self) -> spaces.Box:
        """The global state (the domain's state vector)."""
        return self._state_space

    def state(self) -> np.ndarray:
        """The global state now."""
        return self.domain.state

    @property
    def gamma(self) -> float:
        """The domain's discount."""
        return float(self.domain.gamma)

    def _observations(self, state: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
        masks = self.domain.valid_mask()
        return {agent: {"observation": state.copy(),
                        "action_mask": np.asarray(masks[i], dtype=np.int8)}
                for i, agent in enumerate(self.possible_agents)}

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, dict[str, Any]]]:
        """Start an episode with every UAV; `options` is accepted and unused."""
        state, _ = reset_seeded(self.domain, seed)
        self.agents = list(self.possible_agents)
        return self._observations(state), {agent: {} for agent in self.agents}

    def step(self, actions: Mapping[str, int]) -> tuple[
        dict[str, dict[str, np.ndarray]], dict[str, float], dict[str, bool], dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        """One move per live agent (ValueError naming a missing or unknown agent)."""
        missing = [a for a in self.agents if a not in actions]
        unknown = [a for a in actions if a not in self.agents]
        if missing or unknown:
            raise ValueError(f"step needs one action for each of {self.agents}; missing "
                             f"{missing or 'none'}, not live {unknown or 'none'}")
        result = self.domain.step([actions[a] for a in self.possible_agents])
        applied = [int(actions[a]) for a in self.possible_agents]
        flags = [False] * len(applied)
        for s in result.substituted:
            applied[s.sub_action] = s.applied
            flags[s.sub_action] = True
        agents = self.possible_agents
        observations = self._observations(result.state)
        rewards = {a: float(result.rewards[i]) for i, a in enumerate(agents)}
        terminations = dict.fromkeys(agents, bool(result.terminal))
        truncations = dict.fromkeys(agents, bool(result.truncated))
        infos = {a: {"substituted": flags[i], "applied": applied[i]}
                 for i, a in enumerate(agents)}
        if result.done:
            self.agents = []
        return observations, rewards, terminations, truncations, infos


def pst_parallel_env(**params: Any) -> PSTParallelEnv:
    """PST as a PettingZoo ParallelEnv, with the domain's parameters (n_uavs, ...)."""
    return PSTParallelEnv(**params)
