"""The TD learners' options beyond Algorithm 4 (issue 12): the step size schedules (constant,
boyan, normalized), reward_scale and hysteresis. Each schedule's alpha_t is its formula, computed
here by hand, and each update is Algorithm 4 at that alpha_t; the defaults are the learner
without the keys, bit for bit; every option gives the same numbers in a seed batch as seed by
seed; a boyan run resumes from a checkpoint bit-identically (the episode count restored);
reward_scale is scaling the rewards by hand (TD and least squares); hysteresis damps only
negative TD errors; eligibility traces (trace_lambda) follow their recursion by hand, restart
at each episode and are Algorithm 4 at lambda = 0; bad values are refused naming the
parameter."""

from __future__ import annotations

import itertools
import json
from dataclasses import replace

import numpy as np
import pytest
from test_agent import train  # the seeding protocol's training loop

from marl_ros.core.agent import Agent
from marl_ros.core.learners import make_learner
from marl_ros.core.td import TDState, refresh_step, step_sizes, td_update
from marl_ros.core.transitions import Transition, Transitions
from marl_ros.experiments.config import resolve_config
from marl_ros.experiments.fast_runs import fast_path_problem
from marl_ros.experiments.runs import build_agent, run_seed
from marl_ros.experiments.seed_batch import run_seeds
from marl_ros.sims import make_domain

F = 5
SIZES = (3, 2, 3)  # unequal: Theta has padding entries
N, A = len(SIZES), max(SIZES)
GAMMA = 0.9
NEW_DEFAULTS = dict(step_size="constant", boyan_n0=1000.0, step_norm="l1", hysteresis=1.0,
                    reward_scale=1.0, trace_lambda=0.0)


def bits(array: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(array, dtype=float).view(np.uint64)


def features(rng: np.random.Generator, sparse: bool) -> np.ndarray:
    """Dense normal features, or `sparse` ones: nonnegative, the bias and a few ones."""
    if not sparse:
        return rng.normal(size=F)
    phi = (rng.random(F) < 0.4).astype(float)
    phi[0] = 1.0
    return phi


def transition(rng: np.random.Generator, terminal: bool, sparse: bool = False,
               start: np.ndarray | None = None) -> Transition:
    """A random transition from the features `start` (None: random ones): legal next indices
    (some masked), the next action taken among them."""
    legal = np.zeros((N, A), bool)
    for i, size in enumerate(SIZES):
        legal[i, :size] = rng.random(size) < 0.8
        legal[i, 0] = True
    phi = features(rng, sparse) if start is None else start
    next_phi = np.zeros(F) if terminal else features(rng, sparse)
    next_actions = None if terminal else np.array(
        [rng.choice(np.flatnonzero(legal[i])) for i in range(N)])
    return Transition(phi, np.array([rng.integers(size) for size in SIZES]),
                      rng.normal(size=N) * 3.0, next_phi, next_actions, legal, terminal)


def episode_flags(count: int) -> list[bool]:
    """Terminal flags with episodes of lengths 3, 1, 4, 2, 3, 1, 4, ...: the first update of an
    episode right after another's last one, and an episode of a single transition."""
    flags: list[bool] = []
    for length in itertools.cycle([3, 1, 4, 2]):
        if len(flags) >= count:
            return flags[:count]
        flags += [False] * (length - 1) + [True]
    raise AssertionError("unreachable")


def learner(algo: str, method: str = "mar", **hyper: object):  # noqa: ANN201
    base = dict(alpha=0.05, lambda1=0.01, lambda2=0.05)
    if algo == "gq":
        base["beta"] = 0.02
    return make_learner(algo, method, F, SIZES, GAMMA, seed=3, **{**base, **hyper})


def same_learners(one, other) -> None:  # noqa: ANN001
    np.testing.assert_array_equal(bits(one.theta), bits(other.theta))
    np.testing.assert_array_equal(bits(one.omega), bits(other.omega))
    np.testing.assert_array_equal(bits(one.last_td_error), bits(other.last_td_error))
    assert (one.n_updates, one.n_rejected, one.n_omega_updates) == (
        other.n_updates, other.n_rejected, other.n_omega_updates)
    if one.algo == "gq":
        np.testing.assert_array_equal(bits(one.secondary_weights),
                                      bits(other.secondary_weights))


# ----- each schedule is its formula ---------------------------------------------------------


def by_hand(schedule: str, norm: str, alpha: float, n0: float, episodes: int,
            phi: np.ndarray) -> float:
    """alpha_t of the issue's formulas, from the features and the episodes ended so far."""
    size = float(np.sum(np.abs(phi))) if norm == "l1" else float(np.sum(phi * phi))
    if schedule == "normalized":
        return alpha / size
    return alpha * (n0 + 1.0) / (n0 + (episodes + 1) ** 1.1) / size


@pytest.mark.parametrize("algo", ["gtd", "gq"])
@pytest.mark.parametrize("method", ["mar", "independent"])
@pytest.mark.parametrize(("schedule", "norm"), [("boyan", "l1"), ("boyan", "l2_squared"),
                                                ("normalized", "l1"),
                                                ("normalized", "l2_squared")])
def test_each_update_is_algorithm_4_at_the_schedules_step_size(
        algo: str, method: str, schedule: str, norm: str) -> None:
    """Fourteen updates across six episode ends: alpha_t is the formula by hand (the episodes
    counted at the terminal transitions, the one that ends an episode still taking that
    episode's step), and the update equals a constant-step learner's with alpha = alpha_t (and
    for gq beta = beta alpha_t / alpha) from the same state, bit for bit."""
    rng = np.random.default_rng(31)
    n0 = 4.0  # small, so that the episodes change alpha_t visibly
    scheduled = learner(algo, method, step_size=schedule, step_norm=norm, boyan_n0=n0)
    scheduled.set_parameters(rng.normal(size=(F * A, N)))
    episodes, seen = 0, set()
    for terminal in episode_flags(14):
        tr = transition(rng, terminal)
        alpha_t = by_hand(schedule, norm, 0.05, n0, episodes, tr.phi)
        used = step_sizes(scheduled.td_params, scheduled.td_state, tr.phi)
        assert used.tolist() == [alpha_t]
        seen.add(alpha_t)
        constant = learner(algo, method, alpha=alpha_t,
                           **({"beta": 0.02 * (alpha_t / 0.05)} if algo == "gq" else {}))
        constant.share_state(scheduled.td_state.copy())
        refresh_step(constant.td_params, constant.td_state, None)  # R at its alpha = alpha_t
        scheduled.update(tr)
        constant.update(tr)
        same_learners(scheduled, constant)
        episodes += terminal
        assert scheduled.n_episodes == (episodes if schedule == "boyan" else 0)
    assert episodes == 6 and len(seen) == 14


def test_boyan_decays_over_episodes_not_steps() -> None:
    """With the same features, alpha_t stays while an episode goes on and falls after each end,
    as (N0 + 1) / (N0 + (episodes + 1)^1.1)."""
    rng = np.random.default_rng(32)
    gtd = learner("gtd", step_size="boyan", boyan_n0=2.0, alpha=0.6)
    phi = np.array([1.0, 0.0, 1.0, 1.0, 0.0])  # sum|phi| = 3
    values = []
    for terminal in [False, False, True, False, True, True]:
        tr = replace(transition(rng, terminal), phi=phi)
        values.append(float(step_sizes(gtd.td_params, gtd.td_state, phi)[0]))
        gtd.update(tr)
    want = [0.6 * 3.0 / (2.0 + (e + 1) ** 1.1) / 3.0 for e in (0, 0, 0, 1, 1, 2)]
    assert values == want and values[0] == 0.6 / 3.0  # episode 0: alpha / sum|phi|
    assert gtd.n_episodes == 3


def test_normalized_step_with_unit_features_is_the_constant_step() -> None:
    """One-hot features (sum|phi| = phi . phi = 1): alpha / 1 is alpha, and the scheduled path
    (its own regularizer step at every update) gives Algorithm 4's numbers bit for bit."""
    rng = np.random.default_rng(33)
    for norm in ("l1", "l2_squared"):
        for method in ("mar", "independent", "plain"):
            plain = learner("gq", method)
            normalized = learner("gq", method, step_size="normalized", step_norm=norm)
            for k in range(40):
                tr = replace(transition(rng, k % 9 == 8), phi=np.eye(F)[k % F])
                plain.update(tr)
                normalized.update(tr)
            same_learners(plain, normalized)


def test_all_zero_features_divide_by_one() -> None:
    gtd = learner("gtd", step_size="normalized")
    assert step_sizes(gtd.td_params, gtd.td_state, np.zeros(F)).tolist() == [0.05]
    gtd.update(replace(transition(np.random.default_rng(34), False), phi=np.zeros(F)))
    assert np.all(np.isfinite(gtd.theta)) and gtd.n_rejected == 0


# ----- the defaults are Algorithm 4 ---------------------------------------------------------


@pytest.mark.parametrize("algo", ["gtd", "gq"])
@pytest.mark.parametrize("method", ["mar", "independent", "plain"])
def test_explicit_defaults_are_the_learner_without_the_keys(algo: str, method: str) -> None:
    rng = np.random.default_rng(35)
    without = learner(algo, method)
    explicit = learner(algo, method, **NEW_DEFAULTS)
    assert explicit.config() == without.config()
    for terminal in episode_flags(60):
        tr = transition(rng, terminal)
        without.update(tr)
        explicit.update(tr)
    same_learners(without, explicit)
    assert without.n_episodes == 0  # counted for boyan only


def test_the_compiled_options_keep_the_fast_path_and_traces_leave_it_with_the_reason() -> None:
    cfg = resolve_config("pst", "gtd", run={"steps": 10, "eval_every": 5, "eval_episodes": 1})
    default = fast_path_problem({**cfg, "hyper": {**cfg["hyper"], **NEW_DEFAULTS}})
    assert default is None or "step_size" not in default
    for option in (dict(step_size="boyan"), dict(step_size="normalized"),
                   dict(reward_scale=1e-3), dict(hysteresis=0.5), dict(rewards="summed")):
        problem = fast_path_problem({**cfg, "hyper": {**cfg["hyper"], **option}})
        assert problem == default, (option, problem)  # compiled: test/test_fast.py
    problem = fast_path_problem({**cfg, "hyper": {**cfg["hyper"], "trace_lambda": 0.5}})
    assert problem is not None and "trace_lambda=0.5" in problem, problem
    assert "compiled loop" in problem


# ----- seed batches -------------------------------------------------------------------------


def stacked(transitions: list[Transition]) -> Transition:
    """The seeds' transitions as one, with the leading seed axis (next_actions 0 if none)."""
    return Transition(*(np.stack([getattr(t, name) if getattr(t, name) is not None
                                  else np.zeros(N, np.intp) for t in transitions])
                        for name in ("phi", "actions", "rewards", "next_phi", "next_actions",
                                     "next_legal")),
                      np.array([t.terminal for t in transitions]))


OPTIONS = [
    dict(step_size="boyan", boyan_n0=3.0),
    dict(step_size="boyan", step_norm="l2_squared", boyan_n0=0.0),
    dict(step_size="normalized"),
    dict(step_size="normalized", step_norm="l2_squared", regularizer_step="implicit"),
    dict(reward_scale=0.01),
    dict(hysteresis=0.25),
    dict(step_size="boyan", reward_scale=3.0, hysteresis=0.5, omega_every=3),
    dict(trace_lambda=0.8),
    dict(trace_lambda=1.0, step_size="normalized", hysteresis=0.5),
]


@pytest.mark.parametrize("algo", ["gtd", "gq"])
@pytest.mark.parametrize("hyper", OPTIONS)
@pytest.mark.parametrize("method", ["mar", "plain"])
def test_each_option_on_s_seeds_equals_each_seed_alone(algo: str, hyper: dict,
                                                       method: str) -> None:
    """Four seeds whose episodes end at different updates (the episode counts differ), some
    seeds with a skewed Omega (the implicit step beside the explicit one), sparse features."""
    rng = np.random.default_rng(36)
    hyper = {**hyper, "lambda2": 0.3}
    alone = [learner(algo, method, **hyper) for _ in range(4)]
    together = [learner(algo, method, **hyper) for _ in range(4)]
    for s in range(4):
        theta = rng.normal(size=(F * A, N))
        v, _ = np.linalg.qr(rng.normal(size=(N, N)))
        omega = (v * ([0.3, 0.3, 0.4] if s < 2 else [0.02, 0.08, 0.9])) @ v.T
        for one in (alone[s], together[s]):
            one.set_parameters(theta, omega)
    state = TDState.stack([one.td_state for one in together])
    for s, one in enumerate(together):
        one.share_state(state.seed(s))
    flags = [(rng.random(80) < p).tolist() for p in (0.05, 0.1, 0.2, 0.3)]
    starts: list[np.ndarray | None] = [None] * 4  # episodes go on from the last next_phi
    for k in range(80):
        transitions = [transition(rng, flags[s][k], s % 2 == 1, starts[s]) for s in range(4)]
        starts = [None if tr.terminal or rng.random() < 0.1 else tr.next_phi
                  for tr in transitions]
        for one, tr in zip(alone, transitions, strict=True):
            one.update(tr)
        td_update(together[0].td_params, state, stacked(transitions))
    for one, other in zip(alone, together, strict=True):
        same_learners(one, other)
        assert one.n_episodes == other.n_episodes
        assert one.step_mode == other.step_mode
    if hyper.get("step_size") == "boyan":
        assert len({one.n_episodes for one in alone}) > 1


def test_run_seeds_with_the_options_equals_run_seed() -> None:
    """The seed-batched runner on the helicopter (episodes ending apart) with boyan, reward
    scaling, hysteresis and traces: the records, Omegas and Theta of the Python path's
    run_seed."""
    cfg = resolve_config("helicopter", "gtd",
                         overrides=dict(step_size="boyan", boyan_n0=50.0, reward_scale=1e-3,
                                        hysteresis=0.5, trace_lambda=0.7),
                         run={"steps": 600, "eval_every": 200, "eval_episodes": 1,
                              "eval_max_steps": 100})
    seeds = (0, 4)
    for got, seed in zip(run_seeds(cfg, "mar", seeds), seeds, strict=True):
        want = run_seed(cfg, "mar", seed)
        assert got.records == want.records
        np.testing.assert_array_equal(got.omegas, want.omegas)
        np.testing.assert_array_equal(got.theta, want.theta)
        assert got.stats["train_episodes"] == want.stats["train_episodes"] > 1


# ----- checkpoints --------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ["gtd", "gq"])
@pytest.mark.parametrize("traces", [0.0, 0.8])
def test_boyan_resumes_bit_identically_with_its_episode_count(algo: str, traces: float,
                                                              tmp_path) -> None:  # noqa: ANN001
    """Helicopter (many short episodes): stop mid-run (mid-episode), save, load into a fresh
    Agent, go on; the episode count (and the traces) are in the checkpoint and the run equals
    the uninterrupted one."""
    cfg = resolve_config("helicopter", algo, overrides=dict(step_size="boyan", boyan_n0=20.0,
                                                            reward_scale=1e-4,
                                                            trace_lambda=traces),
                         run={"steps": 1, "eval_every": 1, "eval_episodes": 1})
    env = make_domain("helicopter")
    straight = build_agent(cfg, "mar", seed=6, env=env)
    train(straight, env, 1000, seed=6)

    env = make_domain("helicopter")
    first = build_agent(cfg, "mar", seed=6, env=env)
    actions, _ = train(first, env, 500, seed=6)
    episodes = first.learner.n_episodes
    assert episodes > 3
    path = first.save(tmp_path / "agent.npz")
    with np.load(path) as saved:
        assert json.loads(str(saved["learner_counters"]))["n_episodes"] == episodes
    resumed = Agent.load(path)
    assert resumed.learner.n_episodes == episodes
    if traces:
        assert first.in_episode and np.any(first.learner.td_state.traces != 0.0)
        np.testing.assert_array_equal(resumed.learner.td_state.traces,
                                      first.learner.td_state.traces)
    train(resumed, env, 500, seed=None, actions=actions)
    same_learners(resumed.learner, straight.learner)
    assert resumed.learner.n_episodes == straight.learner.n_episodes > episodes
    assert resumed.learner.rng.bit_generator.state == straight.learner.rng.bit_generator.state


def test_a_checkpoint_from_before_the_options_loads_as_their_defaults(tmp_path) -> None:  # noqa: ANN001
    """A checkpoint written without the new keys (config and counters) is the defaults."""
    cfg = resolve_config("pst", "gq", run={"steps": 1, "eval_every": 1, "eval_episodes": 1})
    env = make_domain("pst")
    agent = build_agent(cfg, "mar", seed=1, env=env)
    train(agent, env, 300, seed=1)
    state = agent.state_dict()
    config = json.loads(str(state["learner_config"]))
    for name in NEW_DEFAULTS:
        del config[name]
    counters = json.loads(str(state["learner_counters"]))
    del counters["n_episodes"]
    state["learner_config"] = np.array(json.dumps(config))
    state["learner_counters"] = np.array(json.dumps(counters))
    old = Agent.from_state_dict(state)
    assert old.learner.config() == agent.learner.config()
    same_learners(old.learner, agent.learner)
    changed = dict(state, learner_config=np.array(json.dumps({**config, "hysteresis": 0.5})))
    with pytest.raises(ValueError, match="checkpoint is for learner"):
        Agent.from_state_dict(changed).learner.load_state_dict(
            {k[len("learner_"):]: v for k, v in state.items() if k.startswith("learner_")})


# ----- reward_scale and hysteresis ----------------------------------------------------------


@pytest.mark.parametrize("algo", ["gtd", "gq"])
@pytest.mark.parametrize("method", ["mar", "independent"])
def test_reward_scale_is_scaling_the_rewards_by_hand(algo: str, method: str) -> None:
    rng = np.random.default_rng(37)
    scale = 2.5e-3
    scaled = learner(algo, method, reward_scale=scale, step_size="boyan")
    hand = learner(algo, method, step_size="boyan")
    unscaled = learner(algo, method, step_size="boyan")
    for terminal in episode_flags(50):
        tr = transition(rng, terminal)
        scaled.update(tr)
        hand.update(replace(tr, rewards=tr.rewards * scale))
        unscaled.update(tr)
    same_learners(scaled, hand)
    assert not np.allclose(scaled.theta, unscaled.theta)


@pytest.mark.parametrize("algo", ["lspi", "lstdq"])
def test_reward_scale_in_the_least_squares_fits(algo: str) -> None:
    rng = np.random.default_rng(38)
    t = 120
    batch = Transitions(
        rng.normal(size=(t, F)), np.stack([rng.integers(s, size=t) for s in SIZES], axis=1),
        rng.normal(size=(t, N)) * 100.0, rng.normal(size=(t, F)), rng.random(t) < 0.1,
        np.ones((t, N, A), bool) & (np.arange(A)[None, None, :] < np.array(SIZES)[None, :,
                                                                                    None]))
    scale = 0.02
    fitted = make_learner(algo, "mar", F, SIZES, GAMMA, seed=1, lambda1=0.01, lambda2=0.05,
                          reward_scale=scale).fit(batch)
    hand = make_learner(algo, "mar", F, SIZES, GAMMA, seed=1, lambda1=0.01, lambda2=0.05).fit(
        replace(batch, rewards=batch.rewards * scale))
    np.testing.assert_array_equal(bits(fitted.theta), bits(hand.theta))
    np.testing.assert_array_equal(bits(fitted.omega), bits(hand.omega))
    assert fitted.objective(batch) == hand.objective(replace(batch, rewards=batch.rewards
                                                                 * scale))
    unscaled = make_learner(algo, "mar", F, SIZES, GAMMA, seed=1, lambda1=0.01,
                            lambda2=0.05).fit(batch)
    assert not np.allclose(unscaled.theta, fitted.theta)


def test_hysteresis_damps_only_negative_td_errors() -> None:
    """Method plain with lambda1 = lambda2 = 0 (no regularizer): the update is the TD part
    alone, alpha h delta_i phi in sub-action i's block for delta_i < 0, alpha delta_i phi for
    delta_i >= 0; the recorded TD errors stay the plain ones."""
    rng = np.random.default_rng(39)
    h, alpha = 0.3, 0.05
    signs_seen = set()
    for _ in range(20):
        theta = rng.normal(size=(F * A, N))
        hyper = dict(alpha=alpha, lambda1=0.0, lambda2=0.0)
        damped = make_learner("gtd", "plain", F, SIZES, GAMMA, hysteresis=h, **hyper)
        full = make_learner("gtd", "plain", F, SIZES, GAMMA, **hyper)
        for one in (damped, full):
            one.set_parameters(theta)
        theta = full.theta  # the padding entries zero
        tr = transition(rng, False)
        damped.update(tr)
        full.update(tr)
        delta = full.last_td_error
        np.testing.assert_array_equal(bits(damped.last_td_error), bits(delta))
        signs_seen.add(tuple(delta < 0))
        for i in range(N):
            rows = np.arange(F) * A + tr.actions[i]
            step = alpha * (h * delta[i]) if delta[i] < 0 else alpha * delta[i]
            want = theta.copy()[:, i]
            want[rows] = want[rows] + step * tr.phi
            np.testing.assert_array_equal(bits(damped.theta[:, i]), bits(want))
            if delta[i] >= 0:
                np.testing.assert_array_equal(bits(damped.theta[:, i]), bits(full.theta[:, i]))
            else:
                assert not np.array_equal(damped.theta[:, i], full.theta[:, i])
    assert any(any(s) and not all(s) for s in signs_seen)  # mixed signs in one update


# ----- refusals -----------------------------------------------------------------------------


@pytest.mark.parametrize(("algo", "hyper", "name"), [
    ("gtd", dict(step_size="decaying"), "step_size"),
    ("gq", dict(step_size=1.0), "step_size"),
    ("gtd", dict(boyan_n0=-1.0), "boyan_n0"),
    ("gtd", dict(boyan_n0=float("inf")), "boyan_n0"),
    ("gtd", dict(step_norm="l2"), "step_norm"),
    ("gtd", dict(hysteresis=0.0), "hysteresis"),
    ("gq", dict(hysteresis=1.5), "hysteresis"),
    ("gtd", dict(reward_scale=0.0), "reward_scale"),
    ("lspi", dict(reward_scale=-1.0), "reward_scale"),
    ("lstdq", dict(reward_scale=float("nan")), "reward_scale"),
    ("lspi", dict(hysteresis=0.5), "hysteresis"),
    ("gtd", dict(trace_lambda=-0.1), "trace_lambda"),
    ("gq", dict(trace_lambda=1.5), "trace_lambda"),
])
def test_bad_values_are_refused_naming_the_parameter(algo: str, hyper: dict,
                                                     name: str) -> None:
    with pytest.raises(ValueError, match=f"'{name}'") as err:
        make_learner(algo, "mar", F, SIZES, GAMMA, **hyper)
    assert "\n" not in str(err.value)


# ----- eligibility traces -------------------------------------------------------------------


@pytest.mark.parametrize("algo", ["gtd", "gq"])
@pytest.mark.parametrize("method", ["mar", "independent"])
def test_lambda_zero_is_algorithm_4(algo: str, method: str) -> None:
    """trace_lambda = 0 is the learner without traces, bit for bit; and at lambda > 0 the first
    update of an episode (the trace is phi) gives Algorithm 4's numbers through the trace path
    (features in [0, 1]: the clip at 1 does nothing)."""
    rng = np.random.default_rng(40)
    zero, without = learner(algo, method, trace_lambda=0.0), learner(algo, method)
    assert zero.td_state.traces is None
    for terminal in episode_flags(40):
        tr = transition(rng, terminal)
        zero.update(tr)
        without.update(tr)
    same_learners(zero, without)
    for _ in range(10):
        traced = learner(algo, method, trace_lambda=0.9)
        traced.share_state(replace(without.td_state.copy(), traces=np.zeros((1, F * A, N)),
                                   trace_from=np.zeros((1, F))))
        tr = replace(transition(rng, False), phi=rng.random(F))
        traced.update(tr)
        without.update(tr)
        np.testing.assert_array_equal(traced.theta, without.theta)
        np.testing.assert_array_equal(traced.omega, without.omega)
        if algo == "gq":
            np.testing.assert_array_equal(traced.secondary_weights, without.secondary_weights)


def test_traces_follow_their_recursion_and_restart_at_each_episode() -> None:
    """Method plain with lambda1 = lambda2 = 0 (no regularizer): e_i <- min(gamma lambda e_i +
    phi_i, 1), theta_i <- theta_i + alpha delta_i e_i by hand over episodes that end by a
    terminal transition and by a cut (the next transition starts elsewhere), with states
    revisited (the clip at 1 acts)."""
    rng = np.random.default_rng(41)
    lam, alpha = 0.8, 0.05
    traced = make_learner("gtd", "plain", F, SIZES, GAMMA, alpha=alpha, lambda1=0.0,
                          lambda2=0.0, trace_lambda=lam)
    theta, e = traced.theta, np.zeros((F * A, N))
    states = [np.array([1.0, 0.0, 1.0, 0.0, 0.5]), np.array([1.0, 1.0, 0.0, 0.0, 0.5]),
              np.array([1.0, 0.0, 0.0, 1.0, 0.0])]
    phi, clipped, restarts = states[0], False, 0
    for k in range(40):
        terminal, cut = k % 11 == 10, k % 11 == 5
        tr = transition(rng, terminal, start=phi)
        if not terminal:
            tr = replace(tr, next_phi=states[int(rng.integers(3))])
        traced.update(tr)
        delta = traced.last_td_error
        e = (GAMMA * lam) * e
        for i in range(N):
            rows = np.arange(F) * A + tr.actions[i]
            e[rows, i] = e[rows, i] + 1.0 * tr.phi
        clipped |= bool((e > 1.0).any())
        e = np.minimum(e, 1.0)
        theta = theta + (alpha * delta)[None, :] * e
        kept = np.zeros_like(e) if terminal else e  # a terminal transition ends the trace
        np.testing.assert_array_equal(bits(traced.td_state.traces[0]), bits(kept))
        np.testing.assert_array_equal(bits(traced.theta), bits(theta))
        phi = tr.next_phi
        if terminal:
            e = np.zeros_like(e)
            phi = states[int(rng.integers(3))]
            restarts += 1
        elif cut:  # an episode cut by a cap: the next one starts elsewhere
            e = np.zeros_like(e)
            phi = 0.5 * states[int(rng.integers(3))]
            restarts += 1
    assert clipped and restarts == 7


@pytest.mark.parametrize("algo", ["gtd", "gq", "lstdq"])
def test_summed_rewards_equal_giving_every_sub_action_the_sum(algo):
    """rewards='summed' (the team reward) learns exactly what the same learner learns when
    every sub-action is given the sum of the per-sub-action rewards by hand."""
    rng = np.random.default_rng(5)
    trs = [transition(rng, terminal, sparse=True) for terminal in episode_flags(40)]
    batch = Transitions(
        np.array([t.phi for t in trs]), np.array([t.actions for t in trs]),
        np.array([t.rewards for t in trs]), np.array([t.next_phi for t in trs]),
        np.array([t.terminal for t in trs]), np.array([t.next_legal for t in trs]),
        np.array([t.actions if t.next_actions is None else t.next_actions for t in trs]))
    by_hand = replace(batch, rewards=np.repeat(batch.rewards.sum(axis=1, keepdims=True), N,
                                               axis=1))
    team = make_learner(algo, "mar", F, SIZES, 0.9, 3, rewards="summed", reward_scale=0.5)
    own = make_learner(algo, "mar", F, SIZES, 0.9, 3, reward_scale=0.5)
    team.fit(batch)
    own.fit(by_hand)
    assert np.array_equal(team.theta, own.theta)
    assert np.array_equal(team.omega, own.omega)
    with pytest.raises(ValueError, match="parameter 'rewards' must be one of 'own', 'summed'"):
        make_learner(algo, "mar", F, SIZES, 0.9, 3, rewards="team")
