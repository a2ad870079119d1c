"""What the three domains share: per-sub-action rewards that sum to the single reward (checked
with hypothesis), determinism given seeds, the seeding protocol, exact continuation from a
snapshot, bad step input and make_domain's errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from marl_ros.sims import DOMAIN_NAMES, StepResult, make_domain

NOISY = {
    "gridworld": {"noise": 0.5},
    "pst": {"p_actuator_fail": 0.2, "p_sensor_fail": 0.2},
    "helicopter": {"noise_level": 1.0},
}
QUIET = {
    "gridworld": {"noise": 0.0},
    "pst": {"p_actuator_fail": 0.0, "p_sensor_fail": 0.0},
    "helicopter": {"noise_level": 0.0},
}


@st.composite
def domain_and_params(draw):
    name = draw(st.sampled_from(DOMAIN_NAMES))
    unit = st.floats(0.0, 1.0)
    if name == "gridworld":
        params = {"noise": draw(unit)}
    elif name == "pst":
        rate = st.one_of(st.sampled_from([0.0, 0.05]), unit)  # often the paper's rates
        params = {"n_uavs": draw(st.integers(1, 5)), "p_actuator_fail": draw(rate),
                  "p_sensor_fail": draw(rate)}
    else:
        params = {"noise_level": draw(st.floats(0.0, 3.0)), "heading": draw(st.booleans())}
    return name, params


@settings(max_examples=60, deadline=None)
@given(domain_and_params(), st.integers(0, 2**32 - 1), st.data())
def test_sub_action_rewards_sum_to_the_reward_on_every_step(spec, seed, data):
    name, params = spec
    env = make_domain(name, **params)
    state = env.reset(seed=seed)
    assert state.dtype == np.float64 and state.shape == (env.state_dim,)
    # For PST the extra choices 3..5 mean "steer towards this UAV's target location", so that
    # relaying, surveilling and crashing together happen often, not only by luck.
    extra = 3 if name == "pst" else 0
    index = st.tuples(*[st.integers(0, n - 1 + extra) for n in env.sub_action_sizes])
    targets = data.draw(st.lists(st.integers(0, 3), min_size=env.n_sub_actions,
                                 max_size=env.n_sub_actions))
    for action in data.draw(st.lists(index, min_size=30, max_size=150)):
        if extra:
            loc = env.state[: env.n_sub_actions]
            action = [a if a < 3 else 1 + int(np.sign(t - x))
                      for a, t, x in zip(action, targets, loc, strict=True)]
        masks = env.valid_mask()
        assert [m.shape for m in masks] == [(n,) for n in env.sub_action_sizes]
        assert all(m.dtype == bool and m.any() for m in masks)
        res = env.step(list(action))  # illegal PST indices included: they are substituted
        assert isinstance(res, StepResult)
        assert res.rewards.dtype == np.float64 and res.rewards.shape == (env.n_sub_actions,)
        assert res.state.dtype == np.float64 and res.state.shape == (env.state_dim,)
        assert math.isclose(float(np.sum(res.rewards)), res.reward, rel_tol=1e-12,
                            abs_tol=1e-12)
        for sub in res.substituted:
            assert not masks[sub.sub_action][sub.requested] and masks[sub.sub_action][sub.applied]
        if res.done:
            env.reset()


def run(env, seed, n_steps=300, action_seed=123):
    """States and rewards of a run over several episodes (first reset seeded, later ones not),
    with a fixed action sequence."""
    actions = np.random.default_rng(action_seed)
    env.reset(seed=seed)
    states, rewards = [], []
    for _ in range(n_steps):
        a = [int(actions.integers(n)) for n in env.sub_action_sizes]
        res = env.step(a)
        states.append(res.state)
        rewards.append(res.rewards)
        if res.done:
            states.append(env.reset())
    return np.array(states), np.array(rewards)


@pytest.mark.parametrize("name", DOMAIN_NAMES)
def test_same_seed_same_actions_bit_identical(name):
    s1, r1 = run(make_domain(name, **NOISY[name]), seed=42)
    s2, r2 = run(make_domain(name, **NOISY[name]), seed=42)
    assert s1.tobytes() == s2.tobytes() and r1.tobytes() == r2.tobytes()
    # and reusing one domain object: reset(seed) starts the same stream again
    env = make_domain(name, **NOISY[name])
    run(env, seed=7)
    s3, r3 = run(env, seed=42)
    assert s1.tobytes() == s3.tobytes() and r1.tobytes() == r3.tobytes()


@pytest.mark.parametrize("name", DOMAIN_NAMES)
def test_different_seeds_differ_where_noise_is_on(name):
    s1, _ = run(make_domain(name, **NOISY[name]), seed=1)
    s2, _ = run(make_domain(name, **NOISY[name]), seed=2)
    assert s1.shape != s2.shape or not np.array_equal(s1, s2)
    # without noise the seed does not matter
    q1, _ = run(make_domain(name, **QUIET[name]), seed=1)
    q2, _ = run(make_domain(name, **QUIET[name]), seed=2)
    assert q1.tobytes() == q2.tobytes()


@pytest.mark.parametrize("name", DOMAIN_NAMES)
def test_reset_without_seed_continues_the_generator(name):
    env = make_domain(name, **NOISY[name])
    env.reset(seed=5)
    first = [env.step([0] * env.n_sub_actions).state for _ in range(3)]
    env.reset()  # keeps the generator: the second episode is not a replay of the first
    again = [env.step([0] * env.n_sub_actions).state for _ in range(3)]
    if name != "pst":  # PST's first steps from BASE are repaired, hence identical
        assert not all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    # a domain never seeded uses seed 0
    fresh = make_domain(name, **NOISY[name])
    s_unseeded, _ = run_unseeded(fresh)
    s_zero, _ = run(make_domain(name, **NOISY[name]), seed=0)
    assert s_unseeded.tobytes() == s_zero.tobytes()


def run_unseeded(env):
    actions = np.random.default_rng(123)
    states = [env.reset()]
    rewards = []
    for _ in range(300):
        res = env.step([int(actions.integers(n)) for n in env.sub_action_sizes])
        states.append(res.state)
        rewards.append(res.rewards)
        if res.done:
            states.append(env.reset())
    return np.array(states[1:]), np.array(rewards)


@pytest.mark.parametrize("name", DOMAIN_NAMES)
def test_snapshot_continues_exactly(name):
    env = make_domain(name, **NOISY[name])
    env.reset(seed=3)
    for _ in range(5):
        env.step([1] * env.n_sub_actions)
    snap = env.snapshot()
    here = env.state
    tail = [env.step([1] * env.n_sub_actions) for _ in range(5)]
    other = make_domain(name, **NOISY[name])
    assert other.restore(snap).tobytes() == here.tobytes()
    for expected in tail:
        got = other.step([1] * other.n_sub_actions)
        assert got.state.tobytes() == expected.state.tobytes()
        assert got.rewards.tobytes() == expected.rewards.tobytes()
    with pytest.raises(ValueError, match="cannot be restored"):
        make_domain(name, **QUIET[name]).restore(snap)
    broken = env.snapshot()
    broken["physics"] = {}
    with pytest.raises(ValueError, match="snapshot physics lacks"):
        env.restore(broken)


@pytest.mark.parametrize("name", DOMAIN_NAMES)
def test_interface(name):
    env = make_domain(name)
    assert env.name == name
    assert 0 < env.gamma < 1 and env.episode_cap > 0
    n = env.n_sub_actions
    assert len(env.sub_action_names) == len(env.sub_action_sizes) == len(env.sub_action_choices)
    assert [len(c) for c in env.sub_action_choices] == list(env.sub_action_sizes)
    assert n == len(env.sub_action_sizes)
    assert len(env.state_labels) == env.state_dim == env.reset(seed=0).shape[0]
    assert env.description
    assert env.params == {p.name: p.default for p in env.PARAMETERS}
    assert len(env.valid_mask()) == n


@pytest.mark.parametrize("name", DOMAIN_NAMES)
@pytest.mark.parametrize(
    ("indices", "problem"),
    [
        ("count-", "expected {n} sub-action indices"),
        ("count+", "expected {n} sub-action indices"),
        (-1, "sub-action 0 '{name0}' needs an integer index in 0..{top}, got -1"),
        ("size", "sub-action 0 '{name0}' needs an integer index in 0..{top}, got {size}"),
        (1.0, "needs an integer index in 0..{top}, got 1.0"),
        (float("nan"), "needs an integer index in 0..{top}, got nan"),
        (True, "needs an integer index in 0..{top}, got True"),
        ("1", "needs an integer index in 0..{top}, got '1'"),
        (None, "needs an integer index in 0..{top}, got None"),
    ],
)
def test_bad_step_input_names_the_sub_action_and_range(name, indices, problem):
    env = make_domain(name)
    env.reset(seed=0)
    n, size = env.n_sub_actions, env.sub_action_sizes[0]
    if indices == "count-":
        action = [0] * (n - 1)
    elif indices == "count+":
        action = [0] * (n + 1)
    else:
        action = [1] * n
        action[0] = size if indices == "size" else indices
    message = problem.format(n=n, name0=env.sub_action_names[0], top=size - 1, size=size)
    with pytest.raises(ValueError) as err:
        env.step(action)
    assert message in str(err.value)
    # nothing was applied: the episode goes on from the same state
    assert env.steps == 0
    assert env.step([1] * n).state.shape == (env.state_dim,)


def test_bad_step_input_other_shapes():
    env = make_domain("pst")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="expected a sequence of 3 sub-action indices"):
        env.step(5)
    with pytest.raises(ValueError, match="sub-action 2 'uav3' needs an integer index in 0..2"):
        env.step([1, 1, 7])
    with pytest.raises(ValueError, match="'uav1'"):
        env.step(np.ones((3, 2), dtype=int))
    assert env.step(np.array([1, 2, 1])).state.shape == (12,)  # numpy integers are fine
    assert env.step((np.int32(1), np.uint8(1), 1)).state.shape == (12,)


def test_step_before_reset_is_refused():
    with pytest.raises(RuntimeError, match="call reset"):
        make_domain("gridworld").step([1, 1])


@pytest.mark.parametrize("seed", [-1, 1.5, "7", True])
def test_bad_seed(seed):
    with pytest.raises(ValueError, match="seed must be a non-negative integer"):
        make_domain("gridworld").reset(seed=seed)


def test_unknown_domain_lists_the_valid_ones():
    with pytest.raises(ValueError, match="unknown domain 'chess'; valid domains: gridworld, pst, "
                                         "helicopter"):
        make_domain("chess")


@pytest.mark.parametrize(
    ("name", "params", "message"),
    [
        ("gridworld", {"nosie": 0.1},
         "unknown parameter 'nosie' for domain 'gridworld'; valid parameters: noise, map"),
        ("pst", {"n_uav": 3},
         "valid parameters: n_uavs, p_actuator_fail, p_sensor_fail"),
        ("helicopter", {"noise": 1.0}, "valid parameters: noise_level, heading"),
        ("gridworld", {"noise": 1.5}, "parameter 'noise' must be a number in [0, 1], got 1.5"),
        ("gridworld", {"noise": float("nan")}, "parameter 'noise' must be a number in [0, 1]"),
        ("gridworld", {"noise": "0.1"}, "parameter 'noise' must be a number in [0, 1]"),
        ("pst", {"n_uavs": 0}, "parameter 'n_uavs' must be an integer in [1, 16], got 0"),
        ("pst", {"n_uavs": 2.5}, "parameter 'n_uavs' must be an integer in [1, 16]"),
        ("pst", {"p_actuator_fail": -0.1}, "parameter 'p_actuator_fail' must be a number in "
                                           "[0, 1]"),
        ("pst", {"p_sensor_fail": 2}, "parameter 'p_sensor_fail' must be a number in [0, 1]"),
        ("helicopter", {"noise_level": -1.0},
         "parameter 'noise_level' must be a number in [0, 10]"),
        ("helicopter", {"heading": 1}, "parameter 'heading' must be true or false, got 1"),
        ("gridworld", {"map": ""}, "parameter 'map' must be a string"),
    ],
)
def test_bad_parameters_name_the_parameter_and_its_range(name, params, message):
    with pytest.raises(ValueError) as err:
        make_domain(name, **params)
    assert message in str(err.value)


def test_numpy_parameter_values_are_accepted():
    env = make_domain("pst", n_uavs=np.int64(4), p_sensor_fail=np.float64(0.1))
    assert env.params["n_uavs"] == 4 and type(env.params["n_uavs"]) is int
    assert make_domain("helicopter", heading=np.bool_(True)).n_sub_actions == 4
