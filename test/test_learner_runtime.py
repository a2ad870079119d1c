"""The pure parts behind the learner node's runtime control: a hyper-parameter changed on a
built learner (`Learner.set_hyper`) is the learner built with it, the frozen greedy policy of
deploy, the divergence watch, and the per-domain defaults chosen from a sim's domain."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marl_ros.core.agent import Agent
from marl_ros.core.deploy import FrozenPolicy
from marl_ros.core.divergence import DivergenceWatch, likely_cause
from marl_ros.core.features import FEATURE_NAMES, make_features
from marl_ros.core.learners import learner_params, make_learner
from marl_ros.core.transitions import Transitions
from marl_ros.experiments.config import resolve_config
from marl_ros.ros.domain_defaults import GIVEN, NODE_DEFAULT, learner_settings

SIZES = (3, 2, 3)
F = 5


def transitions(seed: int, t: int) -> Transitions:
    """t random transitions for SIZES and F features (every index legal)."""
    rng = np.random.default_rng(seed)
    n, a = len(SIZES), max(SIZES)
    legal = np.zeros((t, n, a), bool)
    for i, size in enumerate(SIZES):
        legal[:, i, :size] = True
    actions = np.stack([rng.integers(0, s, t) for s in SIZES], axis=1)
    return Transitions(rng.random((t, F)), actions, rng.normal(size=(t, n)), rng.random((t, F)),
                       rng.random(t) < 0.1, legal,
                       np.stack([rng.integers(0, s, t) for s in SIZES], axis=1))


@pytest.mark.parametrize("algo", ["gtd", "gq"])
@pytest.mark.parametrize("method", ["mar", "independent", "plain"])
@pytest.mark.parametrize("name, value", [("alpha", 0.02), ("alpha", 3.0), ("lambda1", 0.3),
                                         ("lambda2", 0.2), ("epsilon", 0.0)])
def test_set_hyper_continues_as_the_learner_built_with_the_value(algo, method, name, value):
    """alpha 3.0 moves the regularizer step from explicit to implicit (`auto`): the cached
    step matrix must follow."""
    batch = transitions(1, 60)
    changed = make_learner(algo, method, F, SIZES, 0.9, 7, alpha=0.05, lambda1=0.01,
                           lambda2=0.01)
    changed.fit(Transitions(*(x[:30] for x in batch.__dict__.values())))
    arrays = changed.td_state.copy()
    changed.set_hyper(name, value)
    built = make_learner(algo, method, F, SIZES, 0.9, 7,
                         **{"alpha": 0.05, "lambda1": 0.01, "lambda2": 0.01, name: value})
    built.share_state(arrays)
    built.set_parameters(built.theta)  # Omega kept; the step computed with the new value
    assert changed.config() == built.config() and changed.step_mode == built.step_mode
    rest = Transitions(*(x[30:] for x in batch.__dict__.values()))
    changed.fit(rest)
    built.fit(rest)
    assert np.array_equal(changed.theta, built.theta)
    assert np.array_equal(changed.omega, built.omega)


def test_set_hyper_refuses_what_it_cannot_change_naming_the_parameter():
    gtd = make_learner("gtd", "mar", F, SIZES, 0.9, 0)
    with pytest.raises(ValueError, match=r"parameter 'alpha' must be a number in \(0, inf\), "
                                         "got -1.0"):
        gtd.set_hyper("alpha", -1.0)
    with pytest.raises(ValueError, match="parameter 'omega_floor' cannot change"):
        gtd.set_hyper("omega_floor", 0.01)
    with pytest.raises(ValueError, match="unknown parameter 'beta'"):
        gtd.set_hyper("beta", 0.1)
    lspi = make_learner("lspi", "mar", F, SIZES, 0.9, 0)
    with pytest.raises(ValueError, match="parameter 'lambda1' must be > 0 for lspi"):
        lspi.set_hyper("lambda1", 0.0)
    lspi.set_hyper("lambda2", 0.5)
    assert lspi.lambda2 == lspi.lambda2_eff == 0.5 and lspi.config()["lambda2"] == 0.5
    assert gtd.alpha == 0.1  # a refused value changes nothing


def test_a_frozen_policy_acts_greedily_and_learns_nothing():
    features = make_features("rbf", state_dim=2, centers=2)
    learner = make_learner("gtd", "mar", features.n_features, SIZES, 0.9, 0)
    learner.set_parameters(np.random.default_rng(3).normal(size=learner.theta.shape))
    theta, state_before = learner.theta, learner.rng.bit_generator.state
    agent = Agent(FrozenPolicy(learner, np.random.default_rng(5)), features)
    rng = np.random.default_rng(4)
    actions = agent.begin_episode(rng.random(2))
    for step in range(50):
        state = rng.random(2)
        q = learner.q_values(features(state))
        actions = agent.step(rng.normal(size=3), state, terminal=False, truncated=step == 49)
        if actions is not None:
            assert all(q[i, a] == q[i, :SIZES[i]].max() for i, a in enumerate(actions))
    assert agent.episodes == 1 and agent.last_episode_steps == 50
    assert np.array_equal(learner.theta, theta)
    assert learner.rng.bit_generator.state == state_before  # the training stream is untouched


def test_the_divergence_watch_keeps_the_last_good_theta_and_names_the_cause():
    learner = make_learner("gtd", "mar", F, SIZES, 0.9, 0, alpha=50.0)
    watch = DivergenceWatch(learner.gamma, learner.n_features)
    batch = transitions(3, 400)
    problem, good = None, None
    with np.errstate(over="ignore", invalid="ignore"):
        for t in range(len(batch)):
            learner.update(batch[t])
            watch.saw_rewards(batch.rewards[t])
            problem = watch.check(learner)
            if problem:
                break
            good = learner.theta
    assert problem is not None and t < 100
    assert np.array_equal(watch.good_theta, good) and np.isfinite(good).all()
    assert np.abs(good).max() <= watch.theta_limit
    cause = likely_cause(learner, batch.phi[t])
    assert cause.startswith("the step size alpha 50 is too large for these features")
    assert "alpha * ||phi||^2 = " in cause
    lspi = make_learner("lspi", "mar", F, SIZES, 0.9, 0)
    assert "lambda1" in likely_cause(lspi, None)


@pytest.mark.parametrize("method, mode", [("mar", "own"), ("mar", "summed"), ("joint", "own")])
def test_the_watch_bounds_the_rewards_the_learner_learns_from(method, mode):
    """A learner of scaled (and summed, or joint) rewards is bounded by those, as the learner
    node feeds them (`learned_rewards`): it learns sanely, where the sim's raw rewards would
    call its values an explosion."""
    learner = make_learner("gtd", method, F, SIZES, 0.9, 0, alpha=0.1, reward_scale=1e5,
                           rewards=mode)
    watch, raw = (DivergenceWatch(learner.gamma, learner.n_features) for _ in range(2))
    batch, false_alarm = transitions(4, 300), None
    for t in range(len(batch)):
        learner.update(batch[t])
        scaled = learner.learned_rewards(batch.rewards[t])
        expected = batch.rewards[t].sum() if method == "joint" else (
            np.full(len(SIZES), batch.rewards[t].sum()) if mode == "summed" else batch.rewards[t])
        assert np.array_equal(scaled, 1e5 * np.atleast_1d(expected))
        watch.saw_rewards(scaled)
        assert watch.check(learner) is None, t
        raw.saw_rewards(batch.rewards[t])
        false_alarm = false_alarm or raw.check(learner)
    assert false_alarm is not None  # what bounding by the sim's rewards said


@pytest.mark.parametrize("theta_entry, td_error, words", [
    (math.nan, 0.0, "Theta not finite"), (-1e30, 0.0, "a Theta entry of 1e+30"),
    (1e30, 0.0, "a Theta entry of 1e+30"), (0.0, math.nan, "TD error nan"),
    (0.0, -1e30, "TD error 1e+30"), (0.0, 1.0, None),
])
def test_the_watch_sees_each_kind_of_explosion(theta_entry, td_error, words):
    """Huge entries of either sign and NaN, in Theta or in a TD error (the message gives the
    largest magnitude)."""
    learner = make_learner("gtd", "mar", F, SIZES, 0.9, 0)
    learner.td_state.theta[0, 3, 1] = theta_entry  # as a diverging update leaves it
    learner.td_state.last_td_error[0, 1] = td_error
    watch = DivergenceWatch(learner.gamma, learner.n_features)
    problem = watch.check(learner)
    if words is None:
        assert problem is None and watch.good_theta is not None
    else:
        assert problem is not None and problem.startswith(words), problem
        assert watch.good_theta is None


def test_a_sane_learner_never_trips_the_watch():
    learner = make_learner("gtd", "mar", F, SIZES, 0.9, 0, alpha=0.05)
    watch = DivergenceWatch(learner.gamma, learner.n_features)
    batch = transitions(4, 2000)
    for t in range(len(batch)):
        learner.update(batch[t])
        watch.saw_rewards(batch.rewards[t])
        assert watch.check(learner) is None


@pytest.mark.parametrize("domain", ["gridworld", "pst", "helicopter"])
def test_the_defaults_of_a_domain_are_marl_ros_launch_s(domain):
    specs = learner_params("gtd")
    declared = {spec.name: spec.default for spec in specs}
    settings = learner_settings(domain, "gtd", specs, declared, set(), "auto", {},
                                FEATURE_NAMES)
    cfg = resolve_config(domain, "gtd")
    assert {k: settings.hyper[k] for k in cfg["hyper"]} == cfg["hyper"]
    basis = dict(cfg["features"])
    assert settings.features == basis.pop("name", domain)
    assert settings.features_params == basis
    assert settings.sources["alpha"] == f"configs/{domain}.yaml"
    assert settings.sources["omega_eps"] == NODE_DEFAULT


def test_given_values_win_and_an_unknown_domain_gets_the_node_defaults():
    specs = learner_params("gtd")
    declared = {spec.name: spec.default for spec in specs} | {"alpha": 0.5}
    settings = learner_settings("helicopter", "gtd", specs, declared, {"alpha", "features"},
                                "rbf", {}, FEATURE_NAMES)
    assert settings.hyper["alpha"] == 0.5 and settings.sources["alpha"] == GIVEN
    assert settings.hyper["epsilon"] == 0.05  # not given: the configuration's
    assert settings.features == "rbf" and settings.features_params == {}
    assert "given: alpha 0.5, features rbf" in settings.summary()
    mine = learner_settings("my_robot", "gtd", specs, declared, set(), "auto", {}, FEATURE_NAMES)
    assert mine.hyper == declared and mine.features == "rbf"
    assert set(mine.sources.values()) == {NODE_DEFAULT}
