"""What the learners learn from, in feature space: one `Transition` (s, a, r, s', a') at a time
(`Learner.update`), or a batch of them as `Transitions` (`Learner.fit`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Transition:
    """One transition in feature space: phi (F,) of s, the composite action (N,) int taken in
    it, the rewards (N,) per sub-action, next_phi (F,) of s' (zero where terminal), the next
    action (N,) int taken in s' (None: none taken, e.g. at a terminal step; gtd then uses the
    greedy target), the legal indices next_legal (N, A) bool of s', and whether s' is terminal.

    A seed batch (`marl_ros.core.td`) uses the same record with a leading seed axis on every
    field: phi (S, F), actions (S, N), ..., terminal (S,) bool."""

    phi: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_phi: np.ndarray
    next_actions: np.ndarray | None
    next_legal: np.ndarray
    terminal: bool | np.ndarray


@dataclass
class Transitions:
    """A batch of T transitions in feature space (what `fit` learns from; an MCAP log becomes
    one of these through `Agent.transitions`).

    phi (T, F), actions (T, N) int, rewards (T, N), next_phi (T, F), terminal (T,) bool,
    next_legal (T, N, A) bool (legal indices in the next state), and optionally next_actions
    (T, N) int, the action taken in the next state (used by `gtd`'s SARSA target; without it
    `gtd` uses the greedy target)."""

    phi: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_phi: np.ndarray
    terminal: np.ndarray
    next_legal: np.ndarray
    next_actions: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.phi.shape[0])

    def __getitem__(self, t: int) -> Transition:
        """Transition t of the batch."""
        return Transition(
            self.phi[t], self.actions[t], self.rewards[t], self.next_phi[t],
            None if self.next_actions is None else self.next_actions[t], self.next_legal[t],
            bool(self.terminal[t]),
        )
