"""The Gymnasium and PettingZoo adapters in-process: Gymnasium's and PettingZoo's own API checkers,
episodes that equal `make_domain`'s step by step, seeding, parameters, and any Gymnasium env as
one of our domains (`GymDomain`)."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
from gym_helpers import CORRIDOR_ID, CORRIDOR_STEPS
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test
from pettingzoo.test.seed_test import parallel_seed_test

import marl_ros.gym
from marl_ros.gym import GYM_IDS, pst_parallel_env
from marl_ros.sims import make_domain
from marl_ros.sims.gym_domain import GymDomain

INFINITE_BOX = ("minimum value is -infinity", "maximum value is infinity")


def checker_warnings(env: gymnasium.Env) -> list[str]:
    """Run Gymnasium's checker; return the warnings it gave."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    return [str(w.message) for w in caught]


@pytest.mark.parametrize("gym_id, params", [
    ("marl_ros/GridWorld-v0", {}), ("marl_ros/GridWorld-v0", {"noise": 0.0}),
    ("marl_ros/PST-v0", {}), ("marl_ros/PST-v0", {"n_uavs": 5, "p_sensor_fail": 0.5}),
    ("marl_ros/Helicopter-v0", {}), ("marl_ros/Helicopter-v0", {"heading": True}),
])
def test_check_env_passes(gym_id, params):
    env = gymnasium.make(gym_id, **params).unwrapped
    found = checker_warnings(env)
    if gym_id.startswith("marl_ros/Helicopter"):  # documented: unbounded position/velocity/rate
        assert len(found) == 2 and all(any(k in w for k in INFINITE_BOX) for w in found), found
    else:
        assert found == [], found
    domain = make_domain(GYM_IDS[gym_id], **params)
    assert tuple(env.action_space.nvec) == domain.sub_action_sizes
    assert env.observation_space.shape == (domain.state_dim,)
    assert env.sub_action_names == domain.sub_action_names
    assert (env.gamma, env.episode_cap) == (domain.gamma, domain.episode_cap)


def legal_action(masks, rng: np.random.Generator) -> list[int]:
    return [int(rng.choice(np.flatnonzero(m))) for m in masks]


def run_side_by_side(gym_id: str, params: dict, seed: int, episodes: int) -> dict[str, int]:
    """Episodes through gymnasium.make (wrappers included) and through make_domain with the
    same seeds (seed for the first, reset() after) and actions; asserts every step equal."""
    env = gymnasium.make(gym_id, **params)
    domain = make_domain(GYM_IDS[gym_id], **params)
    rng = np.random.default_rng(99)
    ends = {"terminated": 0, "truncated": 0, "substituted": 0, "steps": 0}
    for episode in range(episodes):
        obs, info = env.reset(seed=seed) if episode == 0 else env.reset()
        state = domain.reset(seed=seed) if episode == 0 else domain.reset()
        assert obs.dtype == np.float64 and np.array_equal(obs, state)
        while True:
            masks = domain.valid_mask()
            assert [m.tolist() for m in info["action_mask"]] == [m.tolist() for m in masks]
            # every 7th step asks for any index, legal or not (PST substitutes)
            action = legal_action(masks, rng) if ends["steps"] % 7 else \
                rng.integers(domain.sub_action_sizes).tolist()
            obs, reward, terminated, truncated, info = env.step(np.array(action))
            result = domain.step(action)
            ends["steps"] += 1
            assert np.array_equal(obs, result.state)
            assert reward == result.reward and type(reward) is float
            assert np.array_equal(info["sub_action_rewards"], result.rewards)
            assert (terminated, truncated) == (result.terminal, result.truncated)
            assert info["substitutions"] == result.substituted
            assert info["substituted"].tolist() == [
                int(i in {s.sub_action for s in result.substituted})
                for i in range(domain.n_sub_actions)]
            ends["substituted"] += len(result.substituted)
            if terminated or truncated:
                ends["terminated" if terminated else "truncated"] += 1
                break
    return ends


def test_episodes_equal_make_domain_step_by_step():
    grid = run_side_by_side("marl_ros/GridWorld-v0", {"noise": 0.3}, seed=4, episodes=3)
    assert grid["terminated"] == 3, grid  # the cap: test_truncation_is_the_domains_cap
    pst = run_side_by_side("marl_ros/PST-v0", {"n_uavs": 3}, seed=11, episodes=6)
    assert pst["terminated"] == 6 and pst["substituted"] > 0, pst
    heli = run_side_by_side("marl_ros/Helicopter-v0", {"heading": True}, seed=2, episodes=3)
    assert heli["terminated"] == 3, heli


def test_truncation_is_the_domains_cap():
    env = gymnasium.make("marl_ros/PST-v0")
    env.reset(seed=0)
    for step in range(1, 1001):  # loitering at BASE burns no fuel: the episode runs to the cap
        obs, reward, terminated, truncated, info = env.step([1, 1, 1])
        assert not terminated and truncated == (step == 1000)
    shorter = gymnasium.make("marl_ros/PST-v0", max_episode_steps=5)  # Gymnasium's TimeLimit
    shorter.reset(seed=0)
    flags = [shorter.step([1, 1, 1])[3] for _ in range(5)]
    assert flags == [False] * 4 + [True]


def test_seeding_as_gymnasium_specifies():
    env = gymnasium.make("marl_ros/GridWorld-v0", noise=1.0)  # every move random: seeds show
    env.reset(seed=5)
    first = [env.step([1, 1])[0].tolist() for _ in range(20)]
    env.reset(seed=5)
    assert [env.step([1, 1])[0].tolist() for _ in range(20)] == first
    assert env.unwrapped.np_random is env.unwrapped.domain.rng
    assert env.unwrapped.np_random_seed == 5
    env.reset()  # continues the stream: another walk
    assert [env.step([1, 1])[0].tolist() for _ in range(20)] != first
    # never seeded: the first reset() draws a seed from the OS entropy, so two envs differ
    a, b = gymnasium.make("marl_ros/GridWorld-v0"), gymnasium.make("marl_ros/GridWorld-v0")
    a.reset()
    b.reset()
    assert a.unwrapped.np_random_seed != b.unwrapped.np_random_seed


def test_bad_parameters_and_actions_name_the_problem():
    with pytest.raises(ValueError, match=r"parameter 'n_uavs' must be an integer in \[1, 16\]"):
        gymnasium.make("marl_ros/PST-v0", n_uavs=0)
    with pytest.raises(ValueError, match="unknown parameter 'nosie' for domain 'gridworld'"):
        gymnasium.make("marl_ros/GridWorld-v0", nosie=0.2)
    with pytest.raises(ValueError, match="render_mode 'human' is not supported"), \
            pytest.warns(UserWarning, match="not in the possible render_modes"):
        gymnasium.make("marl_ros/GridWorld-v0", render_mode="human")
    env = gymnasium.make("marl_ros/GridWorld-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"sub-action 0 'vertical' needs an integer index in "
                                         r"0\.\.2, got 3"):
        env.step([3, 0])


def test_import_loads_neither_ros_nor_pettingzoo():
    code = ("import sys, gymnasium, marl_ros.gym\n"
            "env = gymnasium.make('marl_ros/PST-v0')\n"
            "env.reset(seed=1)\n"
            "env = gymnasium.make('marl_ros.gym:marl_ros/Helicopter-v0')\n"
            "print(sorted(m for m in ('rclpy', 'pettingzoo', 'std_msgs') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
    assert marl_ros.gym.DomainEnv is gymnasium.make("marl_ros/PST-v0").unwrapped.__class__


# ----- PettingZoo ------------------------------------------------------------------------------


def test_parallel_api_test_passes_for_pst():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(pst_parallel_env(), num_cycles=1000)
        parallel_api_test(pst_parallel_env(n_uavs=6, p_actuator_fail=0.3), num_cycles=1000)
        parallel_seed_test(lambda: pst_parallel_env(n_uavs=4))
    assert [str(w.message) for w in caught] == []


def test_parallel_pst_agents_get_their_own_rewards_and_masks():
    env = pst_parallel_env(n_uavs=3)
    domain = make_domain("pst", n_uavs=3)
    rng = np.random.default_rng(5)
    observations, infos = env.reset(seed=8)
    domain.reset(seed=8)
    assert env.agents == ["uav1", "uav2", "uav3"] and set(infos) == set(env.agents)
    episodes = steps = 0
    while episodes < 3:
        masks = domain.valid_mask()
        for i, agent in enumerate(env.agents):
            assert observations[agent]["action_mask"].tolist() == masks[i].astype(int).tolist()
            assert np.array_equal(observations[agent]["observation"], domain.state)
        action = rng.integers(3, size=3).tolist()  # illegal moves too
        observations, rewards, terms, truncs, infos = env.step(
            dict(zip(["uav1", "uav2", "uav3"], action, strict=True)))
        result = domain.step(action)
        steps += 1
        assert [rewards[a] for a in ("uav1", "uav2", "uav3")] == result.rewards.tolist()
        assert set(terms.values()) == {result.terminal}
        applied = {s.sub_action: s.applied for s in result.substituted}
        for i, agent in enumerate(("uav1", "uav2", "uav3")):
            assert infos[agent] == {"substituted": i in applied,
                                    "applied": applied.get(i, action[i])}
        if result.done:
            assert env.agents == []
            episodes += 1
            observations, infos = env.reset()
            domain.reset()
    assert steps > 3
    with pytest.raises(ValueError, match=r"missing \['uav3'\]"):
        env.step({"uav1": 1, "uav2": 1})


# ----- any Gymnasium env as our domain ---------------------------------------------------------


@pytest.mark.parametrize("gym_id, name, params", [
    ("marl_ros/GridWorld-v0", "gridworld", {"noise": 0.3}),
    ("marl_ros/PST-v0", "pst", {"n_uavs": 2}),
    ("marl_ros/Helicopter-v0", "helicopter", {}),
])
def test_gym_domain_of_our_env_equals_the_domain(gym_id, name, params):
    adapted, domain = GymDomain(gym_id, make_kwargs=params), make_domain(name, **params)
    assert (adapted.gamma, adapted.episode_cap) == (domain.gamma, domain.episode_cap)
    assert adapted.sub_action_names == domain.sub_action_names
    assert adapted.sub_action_choices == domain.sub_action_choices
    assert adapted.state_labels == domain.state_labels
    rng = np.random.default_rng(1)
    steps = 0
    for episode in range(3):
        seed = 21 if episode == 0 else None
        assert np.array_equal(adapted.reset(seed), domain.reset(seed))
        while True:
            masks = domain.valid_mask()
            assert [m.tolist() for m in adapted.valid_mask()] == [m.tolist() for m in masks]
            action = rng.integers(domain.sub_action_sizes).tolist()
            a, b = adapted.step(action), domain.step(action)
            steps += 1
            assert np.array_equal(a.state, b.state) and np.array_equal(a.rewards, b.rewards)
            assert (a.reward, a.terminal, a.truncated) == (b.reward, b.terminal, b.truncated)
            assert a.substituted == b.substituted
            if b.done:
                break
    assert steps > 10


def test_gym_domain_of_a_third_party_env():
    env = GymDomain(CORRIDOR_ID, make_kwargs={"slip": 0.0})
    assert env.sub_action_sizes == (3, 2) and env.sub_action_names == ("a0", "a1")
    assert env.sub_action_choices == (("-1", "0", "1"), ("1", "2"))
    assert env.state_labels == ("s0",)  # the (1, 1) observation, flattened
    assert (env.gamma, env.episode_cap) == (0.99, CORRIDOR_STEPS)
    assert env.default_features() == {"name": "rbf", "scales": [7.0]}
    assert env.reset(seed=0).tolist() == [0.0]
    result = env.step([2, 1])  # +1 direction, stride 2
    assert result.state.tolist() == [2.0] and result.rewards.tolist() == [-0.005, -0.005]
    assert all(m.all() for m in env.valid_mask())  # no masks in info: all legal
    for _ in range(2):
        result = env.step([2, 1])
    assert result.state.tolist() == [6.0]
    result = env.step([2, 0])
    assert result.terminal and not result.truncated and result.reward == 1.0
    # truncation: the spec's TimeLimit, or a shorter episode_cap of ours
    for cap, expected in ((None, CORRIDOR_STEPS), (7, 7)):
        params = {} if cap is None else {"episode_cap": cap}
        env = GymDomain(CORRIDOR_ID, **params)
        env.reset(seed=1)
        steps = 0
        while not (result := env.step([1, 0])).done:  # stand still until truncated
            steps += 1
        assert result.truncated and steps + 1 == expected
        with pytest.raises(RuntimeError, match="call reset"):
            env.step([1, 0])


def test_gym_domain_refuses_what_it_cannot_adapt():
    with pytest.raises(ValueError, match="must be MultiDiscrete .* got Box"):
        GymDomain("Pendulum-v1")
    with pytest.raises(ValueError, match="'Nope-v3'.*package.module:Id-v0"):
        GymDomain("Nope-v3")
    with pytest.raises(ValueError, match=r"parameter 'gamma' must be a number in \[0, 1\]"):
        GymDomain(CORRIDOR_ID, gamma=1.5)
    with pytest.raises(NotImplementedError, match="cannot be snapshotted"):
        GymDomain("CartPole-v1").snapshot()
    cartpole = GymDomain("CartPole-v1")  # a Discrete action space is one sub-action
    assert cartpole.sub_action_sizes == (2,) and cartpole.episode_cap == 500
    cartpole.reset(seed=3)
    assert cartpole.step([1]).rewards.tolist() == [1.0]
