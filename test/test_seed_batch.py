"""The seed-batched runner is the per-seed runner, bit for bit: `run_seeds` gives exactly the
records, Omegas, Theta and counters of `run_seed` for every seed, in every domain, for every
method, with both TD targets, with both regularizer steps and with seeds whose episodes end at
different times; its greedy evaluation lanes equal `greedy_evaluation`."""

from __future__ import annotations

import numpy as np
import pytest

from marl_ros.experiments.config import resolve_config
from marl_ros.experiments.runs import greedy_evaluation, make_env, run_seed
from marl_ros.experiments.seed_batch import SeedBatch, batchable, evaluate_greedy_lanes, run_seeds

SEEDS = (0, 1, 5)


def small(domain: str, steps: int, **hyper: object) -> dict:
    return resolve_config(domain, "gtd", overrides=hyper,
                          run={"steps": steps, "eval_every": steps // 3, "eval_episodes": 2,
                               "eval_max_steps": 150})


def assert_same_runs(cfg: dict, method: str, seeds: tuple[int, ...] = SEEDS) -> None:
    batched = run_seeds(cfg, method, seeds)
    for seed, got in zip(seeds, batched, strict=True):
        want = run_seed(cfg, method, seed)
        assert got.seed == want.seed and got.method == want.method
        assert got.records == want.records, (method, seed)
        np.testing.assert_array_equal(got.steps, want.steps)
        np.testing.assert_array_equal(got.omegas, want.omegas)
        np.testing.assert_array_equal(got.theta, want.theta)
        for key in ("train_episodes", "rejected_updates", "omega_updates",
                    "regularizer_step_at_end"):
            assert got.stats[key] == want.stats[key], key


@pytest.mark.parametrize("method", ["mar", "independent", "plain"])
def test_pst_seeds_in_a_batch_equal_seeds_one_by_one(method: str) -> None:
    cfg = small("pst", 1500)
    assert batchable(cfg)
    assert_same_runs(cfg, method)


def test_helicopter_batch_with_episodes_ending_apart_equals_one_by_one() -> None:
    cfg = small("helicopter", 900)
    runs = run_seeds(cfg, "mar", SEEDS)
    assert len({r.stats["train_episodes"] for r in runs}) > 1  # the seeds' episodes differ
    assert_same_runs(cfg, "mar")


def test_gridworld_greedy_target_and_implicit_step_equal_one_by_one() -> None:
    # A large lambda2: the auto rule picks the implicit (proximal) step for some seeds and
    # updates, so the batch holds explicit and implicit seeds at once.
    cfg = small("gridworld", 900, target="greedy", lambda2=0.4, regularizer_step="auto")
    runs = [run_seed(cfg, "mar", s) for s in SEEDS]
    assert any(r.stats["regularizer_step_at_end"] == "implicit" for r in runs)
    assert_same_runs(cfg, "mar")


def test_omega_every_k_steps_equals_one_by_one() -> None:
    assert_same_runs(small("pst", 1200, omega_every=7), "mar")


def test_a_diverging_step_size_rejects_the_same_updates_one_by_one() -> None:
    """alpha 10 on the helicopter: Theta blows up, non-finite updates are rejected and Q values
    overflow (the epsilon-greedy fallback path), identically in the batch."""
    cfg = small("helicopter", 600, alpha=10.0, regularizer_step="explicit")
    with np.errstate(all="ignore"):
        runs = run_seeds(cfg, "mar", SEEDS)
        assert all(r.stats["rejected_updates"] > 0 for r in runs)
        assert_same_runs(cfg, "mar")


def test_evaluation_lanes_equal_greedy_evaluation() -> None:
    cfg = small("pst", 600)
    runs = [run_seed(cfg, "mar", s) for s in SEEDS]
    thetas = np.stack([r.theta for r in runs])
    from marl_ros.experiments.runs import features_for

    envs = [make_env(cfg) for _ in SEEDS]
    features = features_for(envs[0], cfg["features"])
    lanes = evaluate_greedy_lanes(thetas, features, envs, SEEDS, episodes=3, max_steps=120)
    for theta, seed, lane in zip(thetas, SEEDS, lanes, strict=True):
        assert lane == greedy_evaluation(theta, "pst", cfg["domain_params"], seed=seed,
                                         episodes=3, max_steps=120, features=features)


def test_batch_refuses_what_it_cannot_run() -> None:
    cfg = resolve_config("gridworld", "lspi", run={"steps": 10, "eval_every": 5})
    assert not batchable(cfg)
    with pytest.raises(ValueError, match="gtd"):
        run_seeds(cfg, "mar", [0])
    from marl_ros.core.learners import make_learner

    a = make_learner("gtd", "mar", 4, (2, 2), 0.9, seed=0, alpha=0.1)
    b = make_learner("gtd", "mar", 4, (2, 2), 0.9, seed=1, alpha=0.2)
    with pytest.raises(ValueError, match="every parameter but the seed"):
        SeedBatch([a, b])
    with pytest.raises(ValueError, match="only gtd"):
        SeedBatch([make_learner("gq", "mar", 4, (2, 2), 0.9)])


@pytest.mark.parametrize("domain", ["gridworld", "pst", "helicopter"])
def test_features_of_many_states_equal_row_by_row_bit_for_bit(domain: str) -> None:
    from marl_ros.experiments.runs import features_for

    cfg = resolve_config(domain, "gtd", run={"steps": 10, "eval_every": 5})
    env = make_env(cfg)
    features = features_for(env, cfg["features"])
    rng = np.random.default_rng(7)
    states = [env.reset(seed=7)]
    for _ in range(2000):  # states a random policy visits, episode starts included
        result = env.step([int(rng.integers(size)) for size in env.sub_action_sizes])
        states.append(env.reset() if result.terminal or result.truncated else result.state)
    stacked = np.stack(states)
    for count in (1, 3, len(stacked)):
        many = features.many(stacked[:count])
        one_by_one = np.stack([features(s) for s in stacked[:count]])
        assert many.dtype == one_by_one.dtype == np.float64
        assert np.array_equal(many.view(np.uint64), one_by_one.view(np.uint64))
    if domain == "pst":  # a bad state is refused the same way as one at a time
        bad = stacked[:3].copy()
        bad[1, 0] = 9
        with pytest.raises(ValueError, match="outside the value ranges"):
            features.many(bad)


def test_learners_share_the_batch_state_until_finish() -> None:
    """While batched, each learner's Theta, Omega and counters are its slice of the batch's
    state (no copies to write back); `finish` gives each its own copy again."""
    from marl_ros.core.learners import make_learner
    from marl_ros.core.transitions import Transition

    learners = [make_learner("gtd", "mar", 4, (2, 2), 0.9, seed=s, alpha=0.1) for s in SEEDS]
    batch = SeedBatch(learners)
    rng = np.random.default_rng(3)
    count = len(SEEDS)
    for _ in range(5):
        batch.update(Transition(rng.normal(size=(count, 4)), rng.integers(0, 2, (count, 2)),
                                rng.normal(size=(count, 2)), rng.normal(size=(count, 4)),
                                rng.integers(0, 2, (count, 2)), np.ones((count, 2, 2), bool),
                                np.zeros(count, bool)))
    for s, learner in enumerate(learners):
        assert learner.n_updates == 5 and learner.n_omega_updates == 5
        np.testing.assert_array_equal(learner.theta, batch.theta[s])
        np.testing.assert_array_equal(learner.omega, batch.omega(s))
    assert np.abs(batch.theta).max() > 0.0
    finished = batch.finish()
    before = finished[0].theta
    batch.state.theta[...] = 0.0
    np.testing.assert_array_equal(finished[0].theta, before)
