"""The Agent protocol: determinism, bit-identical resume from a checkpoint, clear errors, offline
learning from logged transitions, and real learning on GridWorld (gtd) and PST (gtd)."""

from __future__ import annotations

import numpy as np
import pytest

from marl_ros.core.agent import Agent, evaluation_rng, evaluation_seed
from marl_ros.experiments.config import resolve_config
from marl_ros.experiments.groups import run_seed_group
from marl_ros.experiments.runs import build_agent, evaluate_greedy
from marl_ros.sims import make_domain


def config(domain: str, algo: str, **hyper: object) -> dict:
    return resolve_config(domain, algo, overrides=hyper,
                          run={"steps": 1, "eval_every": 1, "eval_episodes": 1})


def train(agent: Agent, env, steps: int, seed: int | None, actions=None):  # noqa: ANN001, ANN201
    """The seeding protocol of marl_ros.core.agent: reset(seed) once, then reset()."""
    trace = []
    if actions is None:
        actions = agent.begin_episode(env.reset(seed=seed), env.valid_mask())
    for _ in range(steps):
        result = env.step(actions.tolist())
        actions = agent.step(result.rewards, result.state, result.terminal, result.truncated,
                             env.valid_mask())
        if actions is None:
            actions = agent.begin_episode(env.reset(), env.valid_mask())
        trace.append(actions.copy())
    return actions, np.array(trace)


CASES = [
    ("pst", "gtd", {}),
    ("pst", "gq", {}),
    ("gridworld", "lspi", {"batch_size": 300}),
    ("helicopter", "gtd", {"omega_every": 3}),
    ("gridworld", "lstdq", {"batch_size": 300, "keep_samples": True}),
]


@pytest.mark.parametrize(("domain", "algo", "hyper"), CASES)
def test_same_seed_same_numbers(domain: str, algo: str, hyper: dict) -> None:
    cfg = config(domain, algo, **hyper)
    results = []
    for _ in range(2):
        env = make_domain(domain)
        agent = build_agent(cfg, "mar", seed=4, env=env)
        _, trace = train(agent, env, 700, seed=4)
        results.append((agent.theta, agent.omega, trace))
    np.testing.assert_array_equal(results[0][0], results[1][0])
    np.testing.assert_array_equal(results[0][1], results[1][1])
    np.testing.assert_array_equal(results[0][2], results[1][2])
    env = make_domain(domain)
    other = build_agent(cfg, "mar", seed=5, env=env)
    train(other, env, 700, seed=5)
    assert not np.array_equal(other.theta, results[0][0])


@pytest.mark.parametrize(("domain", "algo", "hyper"), CASES)
def test_resume_from_checkpoint_is_bit_identical(domain: str, algo: str, hyper: dict,
                                                 tmp_path) -> None:  # noqa: ANN001
    """Stop at step 450 (mid-episode, mid-LSPI-batch), save, load into a fresh Agent, go on:
    Theta, Omega, every later action and the generator state equal the uninterrupted run."""
    cfg = config(domain, algo, **hyper)
    env = make_domain(domain)
    straight = build_agent(cfg, "mar", seed=2, env=env)
    _, trace_straight = train(straight, env, 900, seed=2)

    env = make_domain(domain)
    first = build_agent(cfg, "mar", seed=2, env=env)
    actions, trace_a = train(first, env, 450, seed=2)
    path = first.save(tmp_path / "agent.npz")
    del first
    resumed = Agent.load(path)
    _, trace_b = train(resumed, env, 450, seed=None, actions=actions)

    np.testing.assert_array_equal(np.concatenate([trace_a, trace_b]), trace_straight)
    np.testing.assert_array_equal(resumed.theta, straight.theta)
    np.testing.assert_array_equal(resumed.omega, straight.omega)
    assert resumed.learner.rng.bit_generator.state == straight.learner.rng.bit_generator.state
    assert resumed.total_steps == straight.total_steps == 900
    assert resumed.episodes == straight.episodes
    if algo == "gq":
        np.testing.assert_array_equal(resumed.learner.secondary_weights,
                                      straight.learner.secondary_weights)


def test_bad_checkpoints_are_refused_with_the_file_named(tmp_path) -> None:  # noqa: ANN001
    env = make_domain("pst")
    agent = build_agent(config("pst", "gtd"), "mar", seed=0, env=env)
    train(agent, env, 50, seed=0)
    good = agent.save(tmp_path / "good.npz")
    data = good.read_bytes()
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(data[: len(data) // 2])
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a checkpoint at all")
    partial = tmp_path / "partial.npz"
    with np.load(good) as loaded:
        arrays = {k: loaded[k] for k in loaded.files if k != "learner_theta"}
    np.savez(partial, **arrays)
    for path in (truncated, garbage, partial, tmp_path / "missing.npz"):
        with pytest.raises(ValueError, match=path.name):
            Agent.load(path)
    assert np.array_equal(Agent.load(good).theta, agent.theta)


def test_protocol_errors_are_clear() -> None:
    env = make_domain("gridworld")
    agent = build_agent(config("gridworld", "gtd"), "mar", seed=0, env=env)
    with pytest.raises(RuntimeError, match="begin_episode"):
        agent.step([0.0, 0.0], [5.0, 1.0], False)
    agent.begin_episode(env.reset(seed=0), env.valid_mask())
    with pytest.raises(ValueError, match="rewards"):
        agent.step([0.0], [5.0, 1.0], False)
    with pytest.raises(ValueError, match="rewards"):
        agent.step([np.nan, 0.0], [5.0, 1.0], False)
    with pytest.raises(ValueError, match="state"):
        agent.step([0.0, 0.0], [5.0], False)
    with pytest.raises(ValueError, match="mask"):
        agent.step([0.0, 0.0], [5.0, 1.0], False, False, [np.ones(3, bool)])
    assert agent.step([0.0, 0.0], [5.0, 1.0], True) is None  # terminal ends the episode
    assert agent.episodes == 1


def test_truncation_bootstraps_and_ends_the_episode() -> None:
    env = make_domain("gridworld")
    agent = build_agent(config("gridworld", "gtd", epsilon=0.0), "plain", seed=0, env=env)
    agent.learner.set_parameters(np.ones_like(agent.theta))
    agent.begin_episode(env.reset(seed=0), env.valid_mask())
    before = agent.theta
    assert agent.step([0.0, 0.0], [5.0, 1.0], False, True, env.valid_mask()) is None
    # target r + gamma * 1, estimate 1: delta = gamma - 1 (a terminal target would give -1)
    change = (agent.theta - before * (1 - agent.learner.alpha * agent.learner.lambda1)).min()
    assert change == pytest.approx(agent.learner.alpha * (0.9 - 1.0), rel=1e-9)


def _gridworld_random_log(steps: int, seed: int):  # noqa: ANN202
    env = make_domain("gridworld")
    rng = np.random.default_rng(seed)
    log = {k: [] for k in ("s", "a", "r", "s2", "t")}
    state = env.reset(seed=seed)
    for _ in range(steps):
        action = rng.integers(0, 3, 2)
        result = env.step(action.tolist())
        for key, value in zip(log, (state, action, result.rewards, result.state,
                                    result.terminal), strict=True):
            log[key].append(value)
        state = env.reset() if result.done else result.state
    return {k: np.array(v) for k, v in log.items()}


def test_offline_lstdq_from_a_logged_random_policy_reaches_the_goal() -> None:
    """What offline learning from an MCAP log does: states, actions and rewards of a random
    policy -> `Agent.transitions` -> `fit` -> a greedy policy that reaches the goal. (LSTD-Q:
    Eq. 8's Bellman-residual form is biased on this noisy domain with off-policy data and does
    not find the goal from a random policy's log.)"""
    log = _gridworld_random_log(6000, seed=1)
    agent = build_agent(config("gridworld", "lstdq"), "mar", seed=0)
    batch = agent.transitions(log["s"], log["a"], log["r"], log["s2"], log["t"])
    assert len(batch) == 6000 and batch.next_legal.shape == (6000, 2, 3)
    agent.fit(batch)
    ret, length = evaluate_greedy(agent, "gridworld", seed=0, episodes=3, max_steps=30)
    assert length < 30 and ret > 0.9


def test_gridworld_gtd_greedy_policy_reaches_the_goal() -> None:
    """Real learning with the shipped config: after 6000 steps the greedy gtd policy reaches the
    goal within 30 steps (optimal 10, random ~530) in at least 4 of 5 seeds."""
    cfg = resolve_config("gridworld", "gtd",
                         run={"steps": 6000, "eval_every": 6000, "eval_episodes": 3,
                              "eval_max_steps": 30})
    runs = run_seed_group(cfg, "mar", range(5))  # compiled: the Python path's bits (test_fast)
    reached = sum(run.records[-1]["eval_length"] < 30 for run in runs)
    assert reached >= 4


def _random_policy_return(episodes: int, seed: int) -> float:
    env = make_domain("pst")
    rng = evaluation_rng(seed)
    total = 0.0
    for episode in range(episodes):
        env.reset(seed=evaluation_seed(seed)) if episode == 0 else env.reset()
        while True:
            action = [int(rng.choice(np.flatnonzero(m))) for m in env.valid_mask()]
            result = env.step(action)
            total += float(result.rewards.sum())
            if result.done:
                break
    return total / episodes


def test_pst_gtd_beats_a_random_policy_by_a_clear_margin() -> None:
    """Greedy gtd after 30,000 steps vs the random legal policy on the same evaluation episodes:
    better by more than 30 per episode (the random policy loses ~55, mostly by crashing), and
    without a diverging update on the way (a sign-flipped TD error diverges, has its updates
    rejected, and can stumble on a harmless frozen policy)."""
    cfg = resolve_config("pst", "gtd",
                         run={"steps": 30000, "eval_every": 30000, "eval_episodes": 10})
    # compiled (`run_seed_group`: the Python path's bits, test_fast.py), as `experiment` runs it
    for run in run_seed_group(cfg, "mar", range(2)):
        learned = run.records[-1]["eval_return"]
        random_return = _random_policy_return(10, run.seed)
        assert random_return < -30
        assert learned > random_return + 30
        assert run.stats["rejected_updates"] == 0
        assert np.abs(run.theta).max() < 1e3  # values of a bounded return, not a blow-up


@pytest.mark.parametrize("domain, features", [
    ("gridworld", {}), ("pst", {}), ("pst", {"name": "pst_pairs", "pairs": ["locations", "uav"]}),
    ("helicopter", {}), ("helicopter", {"name": "helicopter_tiles", "tilings": 4, "tiles": 6})])
def test_offline_features_are_those_of_each_state(domain, features, monkeypatch) -> None:
    """`Agent.transitions` makes phi chunk by chunk with `Features.many`: the same bits as phi
    of each state, +0.0 for a terminal s' (whatever it holds), and a bad state named."""
    import marl_ros.core.agent as agent_module

    monkeypatch.setattr(agent_module, "PHI_ROWS", 7)  # several chunks, and a short last one
    cfg = config(domain, "gtd")
    if features:
        cfg["features"] = features
    agent = build_agent(cfg, "mar", seed=0)
    env, rng = make_domain(domain), np.random.default_rng(3)
    states = [env.reset(seed=3)]
    for _ in range(60):
        result = env.step([int(rng.choice(np.flatnonzero(m))) for m in env.valid_mask()])
        states.append(env.reset() if result.done else result.state)
    states = np.array(states)
    terminals = rng.random(len(states) - 1) < 0.2
    next_states = states[1:].copy()
    next_states[terminals] = np.nan  # never read: phi of a terminal s' is 0
    n = env.n_sub_actions
    batch = agent.transitions(states[:-1], np.zeros((len(terminals), n), np.intp),
                              np.zeros((len(terminals), n)), next_states, terminals)
    expected = np.stack([agent.features(s) for s in states[:-1]])
    assert batch.phi.tobytes() == expected.tobytes()
    expected_next = np.stack([np.zeros(agent.features.n_features) if t else agent.features(s)
                              for s, t in zip(next_states, terminals, strict=True)])
    assert batch.next_phi.tobytes() == expected_next.tobytes() and terminals.any()
    states[20, 0] = np.inf
    with pytest.raises(ValueError, match=r"state must be \d+ finite numbers, got array\(\[ *inf"):
        agent.transitions(states[:-1], np.zeros((len(terminals), n), np.intp),
                          np.zeros((len(terminals), n)), next_states, terminals)
