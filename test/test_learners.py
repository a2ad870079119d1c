"""The TD learners against the paper's equations: Eq. 10's gradient by finite differences, the
proximal regularizer step, the decoupling at lambda2 = 0, acting, validation, NaN safety."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from marl_ros.core.acting import LegalMasks, epsilon_greedy, epsilon_greedy_arrays
from marl_ros.core.features import sub_action_features
from marl_ros.core.learners import learner_params, make_learner
from marl_ros.core.transitions import Transition, Transitions

F = 4
SIZES = (3, 3, 3)


def random_omega(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.normal(size=(n, n))
    m = a @ a.T + 0.5 * np.eye(n)
    return m / np.trace(m)


def objective_g(theta, omega_inv, phis, targets, lambda1, lambda2):  # noqa: ANN001, ANN201
    """G of Eq. 10 with the TD targets y_i = r_i + gamma theta_i . phi'_i held fixed."""
    loss = sum((targets[i] - theta[:, i] @ phis[i]) ** 2 for i in range(theta.shape[1]))
    return (loss + lambda1 * np.trace(theta @ theta.T)
            + lambda2 * np.trace(theta @ omega_inv @ theta.T))


def finite_difference(fun, theta, h=1e-6):  # noqa: ANN001, ANN201
    grad = np.zeros_like(theta)
    for idx in np.ndindex(*theta.shape):
        up, down = theta.copy(), theta.copy()
        up[idx] += h
        down[idx] -= h
        grad[idx] = (fun(up) - fun(down)) / (2 * h)
    return grad


@pytest.mark.parametrize("gamma", [0.0, 0.9])
def test_gtd_update_is_eq10_gradient_step(gamma: float) -> None:
    """With the explicit regularizer step, one update is Theta - alpha/2 dG/dTheta (Eq. 10),
    the gradient taken by finite differences of G (random Theta, Omega, features)."""
    rng = np.random.default_rng(11)
    alpha, lambda1, lambda2 = 1e-3, 0.3, 0.2
    learner = make_learner("gtd", "mar", F, SIZES, gamma, seed=0, alpha=alpha, lambda1=lambda1,
                           lambda2=lambda2, regularizer_step="explicit", epsilon=0.0)
    theta0 = rng.normal(size=(F * 3, 3))
    omega = random_omega(rng, 3)
    learner.set_parameters(theta0, omega)
    omega_inv = np.linalg.inv(omega)
    np.testing.assert_allclose(learner.omega_inv, omega_inv, rtol=1e-10)

    phi, next_phi = rng.normal(size=F), rng.normal(size=F)
    actions, next_actions = np.array([0, 2, 1]), np.array([1, 1, 2])
    rewards = rng.normal(size=3)
    phis = [sub_action_features(phi, actions[i], 3) for i in range(3)]
    next_phis = [sub_action_features(next_phi, next_actions[i], 3) for i in range(3)]
    targets = [rewards[i] + gamma * theta0[:, i] @ next_phis[i] for i in range(3)]

    grad = finite_difference(
        lambda th: objective_g(th, omega_inv, phis, targets, lambda1, lambda2), theta0
    )
    learner.update(Transition(phi, actions, rewards, next_phi, next_actions,
                              learner.padding_legal, False))
    np.testing.assert_allclose((theta0 - learner.theta) * 2.0 / alpha, grad, rtol=1e-5,
                               atol=1e-6)


def test_implicit_step_is_the_proximal_formula() -> None:
    rng = np.random.default_rng(12)
    alpha, lambda1, lambda2 = 0.5, 0.3, 0.2
    learner = make_learner("gtd", "mar", F, SIZES, 0.9, alpha=alpha, lambda1=lambda1,
                           lambda2=lambda2, regularizer_step="implicit")
    theta0, omega = rng.normal(size=(F * 3, 3)), random_omega(rng, 3)
    learner.set_parameters(theta0, omega)
    phi, next_phi, rewards = rng.normal(size=F), rng.normal(size=F), rng.normal(size=3)
    actions, next_actions = np.array([2, 0, 1]), np.array([0, 0, 2])
    td = np.zeros_like(theta0)
    for i in range(3):
        p = sub_action_features(phi, actions[i], 3)
        q = sub_action_features(next_phi, next_actions[i], 3)
        td[:, i] = (rewards[i] + 0.9 * theta0[:, i] @ q - theta0[:, i] @ p) * p
    m = lambda1 * np.eye(3) + lambda2 * np.linalg.inv(omega)
    expected = (theta0 + alpha * td) @ np.linalg.inv(np.eye(3) + alpha * m)
    learner.update(Transition(phi, actions, rewards, next_phi, next_actions,
                              learner.padding_legal, False))
    np.testing.assert_allclose(learner.theta, expected, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("algo", ["gtd", "gq"])
def test_regularizer_step_stays_finite_and_shrinking_where_explicit_diverges(algo: str) -> None:
    """alpha ||lambda1 I + lambda2 Omega^-1|| >= 20: the explicit step multiplies some direction
    by |1 - alpha m| > 1 and explodes; the step used ('auto' -> implicit) shrinks every step."""
    rng = np.random.default_rng(13)
    kwargs = dict(alpha=5.0, lambda1=1.0, lambda2=1.0, omega_every=10**9)
    zero = np.zeros(F)
    norms = {}
    for mode in ("auto", "explicit"):
        learner = make_learner(algo, "mar", F, SIZES, 0.9, regularizer_step=mode, **kwargs)
        learner.set_parameters(rng.normal(size=(F * 3, 3)), random_omega(rng, 3))
        assert 5.0 * learner.regularization_strengths().max() > 20
        trace = [np.linalg.norm(learner.theta)]
        for _ in range(30):  # zero features and rewards: only the regularizer acts
            learner.update(Transition(zero, np.array([0, 1, 2]), np.zeros(3), zero,
                                      np.array([0, 1, 2]), learner.padding_legal, False))
            trace.append(np.linalg.norm(learner.theta))
        norms[mode] = np.array(trace)
        if mode == "auto":
            assert learner.step_mode == "implicit"
    assert np.all(np.isfinite(norms["auto"]))
    assert np.all(np.diff(norms["auto"]) < 0)
    assert norms["auto"][-1] < 1e-10 * norms["auto"][0]
    assert norms["explicit"][-1] > 1e20 * norms["explicit"][0]


def _random_stream(rng: np.random.Generator, sizes: tuple[int, ...], t: int):  # noqa: ANN202
    n, a = len(sizes), max(sizes)
    phi = rng.normal(size=(t, F))
    next_phi = rng.normal(size=(t, F))
    legal = np.zeros((t, n, a), bool)
    for i, size in enumerate(sizes):
        legal[:, i, :size] = rng.random((t, size)) < 0.7
        legal[:, i, 0] |= ~legal[:, i, :size].any(axis=1)
    actions = np.stack([rng.integers(0, s, t) for s in sizes], axis=1)
    next_actions = np.array([[rng.choice(np.flatnonzero(legal[k, i])) for i in range(n)]
                             for k in range(t)])
    terminal = rng.random(t) < 0.1
    rewards = rng.normal(size=(t, n))
    return Transitions(phi, actions, rewards, next_phi, terminal, legal, next_actions)


def _column_batch(batch: Transitions, i: int, size: int) -> Transitions:
    return Transitions(batch.phi, batch.actions[:, i:i + 1], batch.rewards[:, i:i + 1],
                       batch.next_phi, batch.terminal, batch.next_legal[:, i:i + 1, :size],
                       batch.next_actions[:, i:i + 1])


@pytest.mark.parametrize("algo", ["gtd", "gq", "lspi", "lstdq"])
@pytest.mark.parametrize("method", ["mar", "independent", "plain"])
def test_lambda2_zero_decouples_into_independent_learners(algo: str, method: str) -> None:
    """lambda2 = 0 (for 'plain' lambda2 is ignored, so it is set to 0.5 there): the N-sub-action
    learner equals N single-sub-action learners run separately on their own columns."""
    sizes = (3, 2, 4)
    rng = np.random.default_rng(14)
    batch = _random_stream(rng, sizes, 120)
    hyper = dict(lambda1=0.05, lambda2=0.5 if method == "plain" else 0.0)
    hyper.update(dict(alpha=0.05) if algo in ("gtd", "gq") else dict(batch_size=60))
    joint = make_learner(algo, method, F, sizes, 0.9, seed=3, **hyper)
    joint.fit(batch)
    theta = joint.theta.reshape(F, 4, 3)
    for i, size in enumerate(sizes):
        single = make_learner(algo, method, F, (size,), 0.9, seed=3, **hyper)
        single.fit(_column_batch(batch, i, size))
        np.testing.assert_allclose(theta[:, :size, i], single.theta.reshape(F, size),
                                   rtol=1e-9, atol=1e-12)
        assert np.all(theta[:, size:, i] == 0.0)  # padding stays out of Theta


@pytest.mark.parametrize("algo", ["gtd", "lspi"])
def test_lambda2_positive_couples_the_sub_actions(algo: str) -> None:
    """The counterpart: with lambda2 > 0 and a learned Omega the columns are not independent,
    so the decoupling test above compares something that can differ."""
    sizes = (3, 3, 3)
    rng = np.random.default_rng(15)
    batch = _random_stream(rng, sizes, 120)
    hyper = dict(lambda1=0.05, lambda2=0.5)
    hyper.update(dict(alpha=0.05) if algo == "gtd" else dict(batch_size=60))
    joint = make_learner(algo, "mar", F, sizes, 0.9, seed=3, **hyper).fit(batch)
    single = make_learner(algo, "mar", F, (3,), 0.9, seed=3, **hyper).fit(
        _column_batch(batch, 0, 3))
    assert np.abs(joint.theta[:, 0] - single.theta[:, 0]).max() > 1e-6
    assert not np.allclose(joint.omega, np.eye(3) / 3)


def test_independent_keeps_omega_at_identity_over_n() -> None:
    rng = np.random.default_rng(16)
    learner = make_learner("gtd", "independent", F, SIZES, 0.9, lambda2=0.3)
    learner.fit(_random_stream(rng, SIZES, 50))
    np.testing.assert_array_equal(learner.omega, np.eye(3) / 3)


def test_epsilon_greedy_acts_only_on_legal_indices_and_breaks_ties_uniformly() -> None:
    rng = np.random.default_rng(17)
    legal = np.array([[True, False, True, True], [False, True, False, False]])
    q = np.array([[1.0, 9.0, 1.0, 0.0], [0.0, -5.0, 7.0, 0.0]])
    counts = np.zeros((2, 4))
    for _ in range(3000):
        a = epsilon_greedy(q, legal, 0.0, rng)
        counts[[0, 1], a] += 1
    assert counts[0, 1] == counts[0, 3] == 0  # illegal (9.0) and dominated
    assert abs(counts[0, 0] - counts[0, 2]) < 0.1 * 3000  # tie broken fairly
    assert counts[1, 1] == 3000  # the only legal index, though its value is the lowest
    explore = np.zeros(4)
    for _ in range(4000):
        explore[epsilon_greedy(q, legal, 0.5, rng)[0]] += 1
    # half greedy (0 or 2), half uniform over the 3 legal indices: index 3 gets 1/6
    assert explore[1] == 0 and abs(explore[3] / 4000 - 1 / 6) < 0.03


# Q entries as they occur (ties from a zero Theta, repeated values) and as they must not break
# anything (infinities, NaN); rows may have no legal index.
_Q_VALUES = st.sampled_from([0.0, -0.0, 1.0, -1.0, 0.5, 1e300, -1e300, np.inf, -np.inf, np.nan])


@settings(max_examples=400, deadline=None)
@given(
    n=st.integers(1, 4), a=st.integers(1, 5), data=st.data(),
    epsilon=st.sampled_from([0.0, 0.1, 0.5, 1.0]), seed=st.integers(0, 2**32 - 1),
)
def test_epsilon_greedy_equals_its_array_definition(n, a, data, epsilon, seed) -> None:  # noqa: ANN001
    """The plain-Python hot path picks the same indices as the whole-array definition and
    consumes the same draws, for any Q (ties, infinities, NaN) and any legal mask."""
    q = np.array(data.draw(st.lists(_Q_VALUES, min_size=n * a, max_size=n * a))).reshape(n, a)
    if data.draw(st.booleans()):  # also continuous values: ties only by chance
        q = q + np.random.default_rng(seed).normal(size=(n, a))
    legal = np.array(data.draw(st.lists(st.booleans(), min_size=n * a, max_size=n * a)))
    legal = legal.reshape(n, a)
    fast_rng, ref_rng = np.random.default_rng(seed), np.random.default_rng(seed)
    for _ in range(3):
        reference = epsilon_greedy_arrays(q, legal, epsilon, ref_rng.random(n * (a + 1)))
        np.testing.assert_array_equal(epsilon_greedy(q, legal, epsilon, fast_rng), reference)
    assert fast_rng.random() == ref_rng.random()


def test_acting_draws_a_fixed_number_of_uniforms() -> None:
    """act() consumes the same draws whatever Q is (ties or none, exploring or not): the random
    stream of a run does not depend on learned values."""
    states = []
    for scale, eps in ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0)):
        learner = make_learner("gtd", "mar", F, SIZES, 0.9, seed=5, epsilon=eps)
        learner.set_parameters(np.random.default_rng(1).normal(size=(F * 3, 3)) * scale)
        learner.act(np.ones(F))
        states.append(learner.rng.bit_generator.state)
    assert states[0] == states[1] == states[2]


@pytest.mark.parametrize(
    ("algo", "hyper", "name"),
    [
        ("gtd", dict(alpha=-1.0), "alpha"),
        ("gtd", dict(alpha=0.0), "alpha"),
        ("gtd", dict(epsilon=1.5), "epsilon"),
        ("gtd", dict(lambda1=-1e-3), "lambda1"),
        ("gtd", dict(target="expected"), "target"),
        ("gtd", dict(omega_every=0), "omega_every"),
        ("gtd", dict(omega_floor=0.5), "omega_floor"),
        ("gtd", dict(regularizer_step="both"), "regularizer_step"),
        ("gtd", dict(method="jointly"), "method"),
        ("gtd", dict(alpha=float("nan")), "alpha"),
        ("gtd", dict(alpha="0.1"), "alpha"),
        ("gq", dict(beta=0.0), "beta"),
        ("lspi", dict(batch_size=0), "batch_size"),
        ("lspi", dict(lambda1=0.0), "lambda1"),
        ("lstdq", dict(keep_samples="yes"), "keep_samples"),
        ("gtd", dict(learning_rate=0.1), "learning_rate"),
        ("sarsa", {}, "algo"),
    ],
)
def test_bad_parameters_are_refused_naming_the_parameter(algo: str, hyper: dict, name: str
                                                         ) -> None:
    with pytest.raises(ValueError, match=name):
        make_learner(algo, n_features=F, sub_action_sizes=SIZES, gamma=0.9, **hyper)


def test_bad_sizes_and_gamma_are_refused() -> None:
    with pytest.raises(ValueError, match="n_features"):
        make_learner("gtd", "mar", 0, SIZES, 0.9)
    with pytest.raises(ValueError, match="sub_action_sizes"):
        make_learner("gtd", "mar", F, (3, 0), 0.9)
    with pytest.raises(ValueError, match="gamma"):
        make_learner("gtd", "mar", F, SIZES, 1.5)


def test_every_parameter_has_a_descriptor() -> None:
    for algo in ("gtd", "gq", "lspi", "lstdq"):
        for p in learner_params(algo):
            assert p.description and p.range_text()
            p.validate(p.default)


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@pytest.mark.parametrize("algo", ["gtd", "gq"])
def test_overflowing_updates_are_rejected_and_nan_never_enters(algo: str) -> None:
    learner = make_learner(algo, "mar", F, SIZES, 0.9, alpha=0.5, lambda1=0.0, lambda2=1e-3)
    phi = np.ones(F)
    acts = np.array([0, 1, 2])
    for _ in range(20):
        learner.update(Transition(phi, acts, np.full(3, 1e308), phi, acts, learner.padding_legal,
                                  False))
    assert learner.n_rejected > 0
    assert np.all(np.isfinite(learner.theta)) and np.all(np.isfinite(learner.omega))
    assert abs(np.trace(learner.omega) - 1.0) < 1e-12


def test_legal_masks_are_remembered_for_read_only_masks_only():
    """A domain's cached (read-only) masks give the very same read-only legal array again; a
    writable mask changed in place gives its new values."""
    legal_masks = LegalMasks([3, 2])
    frozen = [np.array([True, False, True]), np.array([False, True])]
    for m in frozen:
        m.flags.writeable = False
    first = legal_masks(frozen)
    assert legal_masks(frozen) is first and not first.flags.writeable
    assert first.tolist() == [[True, False, True], [False, True, False]]
    mine = [np.array([True, True, False]), np.array([True, False])]
    assert legal_masks(mine).tolist() == [[True, True, False], [True, False, False]]
    mine[0][:] = [False, False, True]
    again = legal_masks(mine)
    assert again.tolist() == [[False, False, True], [True, False, False]] and again.flags.writeable
