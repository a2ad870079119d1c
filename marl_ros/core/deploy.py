"""Acting without learning (deploy): `FrozenPolicy` is a learner's greedy policy that learns
nothing, in the shape `Agent` drives, so `Agent(FrozenPolicy(learner, rng), features)` steps
through episodes (returns, lengths, the same checks) while Theta and Omega stay as they are.

Greedy choices break ties with `rng`, never with the learner's own generator, so a period of
deploy does not move the training stream (as the runner's greedy evaluation, which uses
`marl_ros.core.agent.evaluation_rng`). Pure numpy: no ROS import.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from marl_ros.core.learner_base import Learner
    from marl_ros.core.transitions import Transition


class FrozenPolicy:
    """The greedy policy of `learner` (epsilon 0, ties broken by `rng`); `update` learns
    nothing. It reads the learner's Theta at every choice, so it follows a learner that is
    changed from outside (e.g. a Theta put back after a divergence)."""

    def __init__(self, learner: Learner, rng: np.random.Generator) -> None:
        self.learner = learner
        self.rng = rng

    @property
    def n_features(self) -> int:
        """F, as the learner's."""
        return self.learner.n_features

    @property
    def n_sub_actions(self) -> int:
        """N, as the learner's."""
        return self.learner.n_sub_actions

    @property
    def padding_legal(self) -> np.ndarray:
        """The learner's (N, A) mask of existing indices."""
        return self.learner.padding_legal

    def legal_array(self, masks: Any) -> np.ndarray:
        """(N, A) legal indices, as the learner's `legal_array`."""
        return self.learner.legal_array(masks)

    def act(self, phi: np.ndarray, legal: np.ndarray | None = None) -> np.ndarray:
        """The greedy composite action among the legal indices."""
        return self.learner.act(phi, legal, greedy=True, rng=self.rng)

    def update(self, transition: Transition) -> None:
        """Nothing: a frozen policy does not learn."""
