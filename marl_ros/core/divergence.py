"""Divergence of a learner as an error, not a silence: `DivergenceWatch` checks a learner after
every update and keeps the last Theta that passed the check, so a node can stop learning, put
that Theta back, and say what went wrong (`likely_cause`).

A learner has diverged when an update was rejected because its TD error was not finite (the TD
kernel counts those in `n_rejected`), or when Theta or the TD errors have left every scale the
rewards can explain. With rewards bounded by R (the largest |r| seen so far, at least 1, of the
rewards the learner learns from: `Learner.learned_rewards`, after `rewards` and `reward_scale`) and
discount gamma, every true Q-value is bounded by R / (1 - gamma); with features in [0, 1] (all
of this package's bases) a Theta entry or a TD error beyond EXPLOSION_FACTOR times that (times
the number of features F for the TD error, a sum of F products) is an explosion, not learning.
Divergence grows geometrically (a factor alpha ||phi||^2 per step and more), so it crosses this
bound hundreds of orders of magnitude before float64 overflows. Pure numpy: no ROS import.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

#: how far beyond the largest value the rewards can explain Theta or a TD error may go
EXPLOSION_FACTOR = 1e3
#: the horizon 1 / (1 - gamma) is capped here (gamma = 1 would make every value explicable)
MAX_HORIZON = 1e3


class DivergenceWatch:
    """Checks one learner after each update (`check`); `good_theta` is the last Theta that
    passed (None before the first check)."""

    def __init__(self, gamma: float, n_features: int, n_rejected: int = 0) -> None:
        self.horizon = min(MAX_HORIZON, 1.0 / max(1.0 - float(gamma), 1.0 / MAX_HORIZON))
        self.n_features = int(n_features)
        self.reward_scale = 1.0
        self.rejected = int(n_rejected)  # non-finite TD errors already counted
        self.good_theta: np.ndarray | None = None

    @property
    def theta_limit(self) -> float:
        """The largest |Theta| entry that is not an explosion."""
        return EXPLOSION_FACTOR * self.reward_scale * self.horizon

    @property
    def td_limit(self) -> float:
        """The largest |TD error| that is not an explosion."""
        return self.theta_limit * (self.n_features + 1)

    def saw_rewards(self, rewards: np.ndarray) -> None:
        """Widen the reward scale R with the rewards of one step (finite: the Agent checks)."""
        peak = max(map(abs, rewards.tolist()), default=0.0)  # N numbers: plain Python
        if peak > self.reward_scale:
            self.reward_scale = peak

    def check(self, learner: Any) -> str | None:
        """None while `learner` is sane (its Theta becomes `good_theta`); else what diverged,
        in a few words (e.g. 'TD error 5.7e+304')."""
        rejected = int(learner.n_rejected)
        if rejected > self.rejected:
            return "a TD error that is not finite (the update was refused)"
        theta = learner.theta
        limit = self.theta_limit
        # max and min without an |Theta| temporary; a NaN fails both comparisons
        if theta.size and not (theta.max() <= limit and theta.min() >= -limit):
            peak = float(np.abs(theta).max())
            return "Theta not finite" if not math.isfinite(peak) else (
                f"a Theta entry of {peak:.3g} (beyond {limit:.3g})")
        td = learner.last_td_error.tolist()  # N numbers: plain Python
        if not all(abs(e) <= self.td_limit for e in td):  # also NaN
            td_peak = float(np.abs(td).max())
            return f"TD error {td_peak:.3g} (beyond {self.td_limit:.3g})"
        self.good_theta = theta
        return None


def likely_cause(learner: Any, phi: np.ndarray | None) -> str:
    """The likely cause of a divergence of `learner`, for people: for the TD learners the step
    size against the features' size (alpha ||phi||^2 on the last state `phi`), for the
    least-squares ones the ridge weight."""
    alpha = getattr(learner, "alpha", None)
    if alpha is None:
        return (f"the least-squares system is near singular for these features: lambda1 "
                f"{learner.lambda1:g} is too small (raise it)")
    size = "" if phi is None else (
        f"; alpha * ||phi||^2 = {alpha * float(phi @ phi):.3g} on the last state, and TD "
        "learning is only stable well below 1")
    return (f"the step size alpha {alpha:g} is too large for these features{size}: lower "
            f"alpha (e.g. {alpha / 10:g})")
