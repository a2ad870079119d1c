"""The TD kernel (`marl_ros.core.td`): on S seeds at once it computes, bit for bit, what each
seed's learner computes alone (gtd with either target, Greedy-GQ, padding, Omega every k steps,
explicit and implicit seeds side by side, terminal and rejected seeds in the same update); and
Greedy-GQ's update is its formula."""

from __future__ import annotations

import numpy as np
import pytest

from marl_ros.core.features import sub_action_features
from marl_ros.core.learners import make_learner
from marl_ros.core.td import TDState, td_update
from marl_ros.core.transitions import Transition

F = 4
SIZES = (3, 2, 4)  # unequal: Theta has padding entries
SEEDS = 4


def omega_with_eigenvalues(rng: np.random.Generator, weights: list[float]) -> np.ndarray:
    """A random Omega (random eigenvectors) with the given eigenvalues (summing to 1)."""
    v, _ = np.linalg.qr(rng.normal(size=(len(weights), len(weights))))
    return (v * weights) @ v.T


def random_step(rng: np.random.Generator, seed: int, step: int) -> Transition:
    """One seed's transition: random features and legal actions, a terminal step now and then,
    an infinite reward (a rejected update) now and then."""
    n, a = len(SIZES), max(SIZES)
    legal = np.zeros((n, a), bool)
    for i, size in enumerate(SIZES):
        legal[i, :size] = rng.random(size) < 0.7
        legal[i, 0] |= not legal[i, :size].any()
    terminal = bool(rng.random() < 0.15)
    rewards = rng.normal(size=n)
    if (step + seed) % 17 == 0:
        rewards[seed % n] = np.inf
    next_actions = np.array([rng.choice(np.flatnonzero(legal[i])) for i in range(n)])
    return Transition(
        rng.normal(size=F), np.array([rng.integers(size) for size in SIZES]), rewards,
        np.zeros(F) if terminal else rng.normal(size=F), None if terminal else next_actions,
        legal, terminal)


def stacked(transitions: list[Transition]) -> Transition:
    """The seeds' transitions as one with a leading seed axis (next_actions 0 where none)."""
    return Transition(
        np.stack([t.phi for t in transitions]), np.stack([t.actions for t in transitions]),
        np.stack([t.rewards for t in transitions]), np.stack([t.next_phi for t in transitions]),
        np.stack([np.zeros(len(SIZES), np.intp) if t.next_actions is None else t.next_actions
                  for t in transitions]),
        np.stack([t.next_legal for t in transitions]),
        np.array([t.terminal for t in transitions]))


def bits(array: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(array, dtype=float).view(np.uint64)


@pytest.mark.parametrize(("algo", "hyper"), [
    ("gtd", dict(alpha=0.05)),
    ("gtd", dict(alpha=0.05, target="greedy", omega_every=3)),
    ("gq", dict(alpha=0.05, beta=0.02)),
])
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_kernel_on_s_seeds_equals_each_seed_alone(algo: str, hyper: dict) -> None:
    """Seeds 0-1 start with Omega close to I/N (the explicit step), seeds 2-3 with a skewed
    Omega (large Omega^-1: the implicit step), so one update mixes both; terminal and rejected
    seeds occur in the same updates as others."""
    hyper = dict(lambda1=0.01, lambda2=0.05, **hyper)
    rng = np.random.default_rng(21)
    alone = [make_learner(algo, "mar", F, SIZES, 0.9, seed=s, **hyper) for s in range(SEEDS)]
    together = [make_learner(algo, "mar", F, SIZES, 0.9, seed=s, **hyper) for s in range(SEEDS)]
    for s in range(SEEDS):
        theta = rng.normal(size=(F * max(SIZES), len(SIZES)))
        omega = omega_with_eigenvalues(rng, [0.3, 0.33, 0.37] if s < 2 else [0.01, 0.09, 0.9])
        for learner in (alone[s], together[s]):
            learner.set_parameters(theta, omega)
    state = TDState.stack([learner.td_state for learner in together])
    for s, learner in enumerate(together):
        learner.share_state(state.seed(s))
    modes_seen = set()
    for step in range(120):
        transitions = [random_step(rng, s, step) for s in range(SEEDS)]
        modes_seen.add(tuple(learner.step_mode for learner in alone))
        for learner, transition in zip(alone, transitions, strict=True):
            learner.update(transition)
        td_update(together[0].td_params, state, stacked(transitions))
    assert any(len(set(modes)) == 2 for modes in modes_seen)  # explicit and implicit at once
    assert all(learner.n_rejected > 0 for learner in alone)
    for one, other in zip(alone, together, strict=True):
        np.testing.assert_array_equal(bits(one.theta), bits(other.theta))
        np.testing.assert_array_equal(bits(one.omega), bits(other.omega))
        assert (one.n_updates, one.n_rejected, one.n_omega_updates, one.step_mode) == (
            other.n_updates, other.n_rejected, other.n_omega_updates, other.step_mode)
        np.testing.assert_array_equal(bits(one.last_td_error), bits(other.last_td_error))
        if algo == "gq":
            np.testing.assert_array_equal(bits(one.secondary_weights),
                                          bits(other.secondary_weights))


def test_greedy_gq_update_is_its_formula() -> None:
    """Two updates (the second with non-zero secondary weights) against theta_i + alpha
    (delta_i phi_i - gamma (w_i . phi_i) phi'_i) - alpha [Theta M]_i and w_i + beta (delta_i -
    w_i . phi_i) phi_i, phi'_i at the greedy legal next index (Omega held fixed)."""
    rng = np.random.default_rng(22)
    alpha, beta, gamma, lambda1, lambda2 = 0.1, 0.3, 0.9, 0.2, 0.1
    sizes, n = (3, 3, 3), 3
    learner = make_learner("gq", "mar", F, sizes, gamma, alpha=alpha, beta=beta,
                           lambda1=lambda1, lambda2=lambda2, omega_every=10**9,
                           regularizer_step="explicit")
    theta, omega = rng.normal(size=(F * 3, n)), omega_with_eigenvalues(rng, [0.2, 0.3, 0.5])
    learner.set_parameters(theta, omega)
    m = lambda1 * np.eye(n) + lambda2 * np.linalg.inv(omega)
    w = np.zeros_like(theta)
    legal = np.ones((n, 3), bool)
    legal[1, 2] = False
    for _ in range(2):
        phi, next_phi, rewards = rng.normal(size=F), rng.normal(size=F), rng.normal(size=n)
        actions = rng.integers(0, 3, n)
        grad, new_w = np.zeros_like(theta), w.copy()
        for i in range(n):
            phi_i = sub_action_features(phi, actions[i], 3)
            q_next = [theta[:, i] @ sub_action_features(next_phi, b, 3) if legal[i, b]
                      else -np.inf for b in range(3)]
            next_i = sub_action_features(next_phi, int(np.argmax(q_next)), 3)
            delta = rewards[i] + gamma * max(q_next) - theta[:, i] @ phi_i
            w_phi = w[:, i] @ phi_i
            grad[:, i] = delta * phi_i - gamma * w_phi * next_i
            new_w[:, i] += beta * (delta - w_phi) * phi_i
        theta = theta + alpha * grad - alpha * theta @ m
        w = new_w
        learner.update(Transition(phi, actions, rewards, next_phi, None, legal, False))
        np.testing.assert_allclose(learner.theta, theta, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(learner.secondary_weights, w, rtol=1e-10, atol=1e-12)
    assert np.abs(w).max() > 0.0


def test_a_state_that_does_not_fit_is_refused() -> None:
    learner = make_learner("gtd", "mar", F, SIZES, 0.9)
    other = make_learner("gtd", "mar", F + 1, SIZES, 0.9)
    with pytest.raises(ValueError, match="'theta' does not fit"):
        learner.share_state(other.td_state)
    gq = make_learner("gq", "mar", F, SIZES, 0.9)
    with pytest.raises(ValueError, match="'secondary' does not fit"):
        learner.share_state(gq.td_state)
    two = TDState.stack([learner.td_state, learner.td_state])
    with pytest.raises(ValueError, match="does not fit"):
        learner.share_state(two)
