"""The compiled fast path's parts against their Python definitions, bit for bit: the bindings to
numpy's and scipy's routines, the domains' steps (random and illegal actions, across episode
ends), the features, epsilon-greedy on special values, Eq. 11 on near-zero, zero and huge Theta,
and the start-up rule that nothing imports numba before a fast run."""

from __future__ import annotations

import subprocess
import sys
from typing import NamedTuple

import numpy as np
import pytest
from numba import njit

from marl_ros.core import omega as om
from marl_ros.core import td
from marl_ros.core.acting import epsilon_greedy_arrays
from marl_ros.core.fast import available, basis, gtd, loop, native, unavailable_reason
from marl_ros.experiments.config import resolve_config
from marl_ros.experiments.fast_runs import pack_domain
from marl_ros.experiments.runs import build_agent
from marl_ros.sims import make_domain

# The first test of a session may compile the kernels (an empty numba cache, e.g. a fresh
# clone: one to two minutes on an idle 2-core machine, more under load); later ones load them.
pytestmark = pytest.mark.timeout(1200)

DOMAINS = {"gridworld": {"noise": 0.4}, "pst": {"n_uavs": 4, "p_actuator_fail": 0.2},
           "helicopter": {"noise_level": 2.0}, "helicopter_heading": {"heading": True}}


def test_bindings_equal_numpy_and_scipy() -> None:
    assert available(), unavailable_reason()
    native.check(seed=11)  # raises NativeUnavailable on any differing bit


def test_loop_products_are_planned_for_the_domains_shapes() -> None:
    # d x N of PST (174 x 3), GridWorld (162 x 2), the helicopter (436 x 3 and 436 x 4), PST
    # pairs [locations, uav] (1290 x 3: syrk's halved remainder 261 is odd) and all (4395 x 3)
    for d, n in ((174, 3), (162, 2), (436, 3), (436, 4), (900, 3), (1290, 3), (4395, 3)):
        assert native.loop_plan(d, n) > 0


class _Arrays(NamedTuple):
    n: int
    theta: np.ndarray
    counters: np.ndarray


@njit
def _through_borrowed(arrays):  # noqa: ANN001, ANN202
    view = native.borrowed(native.borrowed(arrays))  # borrowing a borrowed tuple is the same
    view.theta[1, 0] = 7.0
    view.counters[0] += 1
    return view.n + view.theta.shape[0] + view.theta.reshape(-1).shape[0]


def test_borrowed_tuples_are_the_callers_arrays_without_a_reference() -> None:
    """`native.borrowed`: the tuple's arrays are views of the caller's memory (writes land
    there), the scalars and shapes are kept, and the caller's arrays keep their reference
    counts (the views hold none)."""
    theta, counters = np.zeros((4, 3)), np.zeros(1, np.int64)
    arrays = _Arrays(5, theta, counters)
    _through_borrowed(arrays)  # compile
    before = sys.getrefcount(theta), sys.getrefcount(counters)
    assert _through_borrowed(arrays) == 5 + 4 + 12
    assert theta[1, 0] == 7.0 and counters[0] == 2
    assert (sys.getrefcount(theta), sys.getrefcount(counters)) == before


@pytest.mark.parametrize("n", [1, 2, 3, 7, 8, 9, 16, 17, 40, 128, 129, 300, 1465, 4395])
def test_numpy_sum_order(n: int) -> None:
    rng = np.random.default_rng(n)
    for _ in range(200):
        x = rng.standard_normal(n) * 10.0 ** rng.integers(-9, 9, n)
        assert native.numpy_sum(x) == x.sum()


@pytest.mark.parametrize("name", list(DOMAINS))
def test_domain_steps_equal_python(name: str) -> None:
    params = dict(DOMAINS[name])
    domain = "helicopter" if name.startswith("helicopter") else name
    env = make_domain(domain, **params)
    sim_p, sim_s = pack_domain(env)
    n, sizes = env.n_sub_actions, env.sub_action_sizes
    obs, rewards = np.zeros(env.state_dim), np.zeros(n)
    legal = np.zeros((n, max(sizes)), np.bool_)
    actions_rng = np.random.default_rng(1)
    state = env.reset(seed=9)
    rng = np.random.default_rng(9)  # the generator reset(seed=9) made
    loop.domain_reset(sim_p, sim_s, obs)
    ended = 0
    for _ in range(3000):
        assert obs.tobytes() == state.tobytes()
        loop.domain_legal(sim_p, sim_s, legal)
        masks = env.valid_mask()
        for i in range(n):
            assert (legal[i, :sizes[i]] == masks[i]).all()
        actions = np.array([actions_rng.integers(s) for s in sizes])  # illegal ones too
        terminal, truncated, reward = loop.domain_step(sim_p, sim_s, rng, actions, obs, rewards)
        result = env.step(actions.tolist())
        assert (terminal, truncated) == (result.terminal, result.truncated)
        assert rewards.tobytes() == result.rewards.tobytes()
        assert np.float64(reward).tobytes() == np.float64(result.reward).tobytes()
        state = result.state
        if result.done:
            ended += 1
            state = env.reset()
            loop.domain_reset(sim_p, sim_s, obs)
    assert rng.bit_generator.state == env.rng.bit_generator.state
    assert ended > 0


PST_CARDS = [4] * 3 + [11] * 3 + [2] * 3 + [2] * 3


@pytest.mark.parametrize("spec", [
    {"name": "gridworld"}, {"name": "pst"}, {"name": "helicopter"},
    {"name": "rbf", "centers": 4, "scales": 3.0}, {"name": "pst_pairs"},
    {"name": "pst_pairs", "pairs": ["locations", "uav"]},
    {"name": "discrete_pairs", "cardinalities": PST_CARDS, "pairs": [[0, 5], [1, 2], [3, 11]],
     "bias": False}])
def test_features_equal_python(spec: dict) -> None:
    domain = {"gridworld": "gridworld", "helicopter": "helicopter"}.get(spec["name"], "pst")
    cfg = resolve_config(domain, "gtd", {"features": spec}, {}, {"seeds": 1})
    agent = build_agent(cfg, "mar", 0)
    env = make_domain(domain)
    features = agent.features
    packed = basis.pack_features(features)
    rng = np.random.default_rng(2)
    state = env.reset(seed=4)
    phi = np.zeros(features.n_features)
    for _ in range(500):
        loop.features(packed, state, phi)
        assert phi.tobytes() == features(state).tobytes()
        result = env.step([int(rng.integers(s)) for s in env.sub_action_sizes])
        state = env.reset() if result.done else result.state
    if spec["name"] == "helicopter":  # far from hover too
        for _ in range(300):
            far = rng.standard_normal(12) * 30.0
            loop.features(packed, far, phi)
            assert phi.tobytes() == features(far).tobytes()


@pytest.mark.parametrize(("domain", "features", "hyper"), [
    ("pst", {"name": "pst_pairs"}, {"step_size": "boyan"}),
    ("pst", None, {"step_size": "boyan", "boyan_n0": 0.0, "step_norm": "l2_squared"}),
    ("helicopter", None, {"step_size": "boyan", "boyan_n0": 7.5}),
    ("helicopter", None, {"step_size": "normalized", "step_norm": "l2_squared"}),
    ("helicopter", {"name": "rbf", "centers": 13}, {"step_size": "normalized"})])
def test_step_size_equals_python(domain: str, features: dict | None, hyper: dict) -> None:
    """alpha_t for episode counts 0..3000 and up to 10^9 (boyan's power of the count) and
    features of the states of a random walk and far states (norms over F <= 128 and beyond)."""
    cfg = resolve_config(domain, "gtd", None if features is None else {"features": features},
                         hyper, {"seeds": 1})
    agent = build_agent(cfg, "mar", 0)
    learner, env = agent.learner, make_domain(domain)
    params, state, work = gtd.pack(learner)
    rng = np.random.default_rng(5)
    counts = list(range(3000)) + rng.integers(0, 10**9, 3000).tolist()
    obs = env.reset(seed=1)
    for k, episodes in enumerate(counts):
        result = env.step([int(rng.integers(s)) for s in env.sub_action_sizes])
        obs = env.reset() if result.done else result.state
        if domain == "helicopter" and k % 3 == 0:
            obs = rng.standard_normal(12) * 10.0 ** rng.integers(-2, 2)
        phi = agent.features(obs)
        state.counters[gtd.EPISODES] = learner.td_state.n_episodes[0] = episodes
        mine = gtd.step_size(params, state, work, phi)
        theirs = td.step_sizes(learner.td_params, learner.td_state, phi)[0]
        assert np.float64(mine).tobytes() == np.float64(theirs).tobytes(), (episodes, phi)


def test_epsilon_greedy_equals_array_definition() -> None:
    rng = np.random.default_rng(3)
    n, a = 3, 4
    specials = np.array([0.0, -0.0, 1.0, np.inf, -np.inf, np.nan, 1e308, -1e308])
    out = np.zeros(n, np.int64)
    for trial in range(3000):
        q = rng.choice(specials, (n, a)) if trial % 2 else rng.integers(-2, 3, (n, a)) * 1.0
        legal = rng.random((n, a)) < 0.6
        u = rng.random(n * (a + 1))
        epsilon = (0.0, 0.3, 1.0)[trial % 3]
        gtd.choose(q.T.reshape(-1).copy(), legal, epsilon, u, n, a, out)
        assert (out == epsilon_greedy_arrays(q, legal, epsilon, u)).all(), (q, legal, u)


@pytest.mark.parametrize("scale", [0.0, 1e-120, 1e-95, 1.0, 1e95, 1e120])
def test_omega_step_equals_python(scale: float) -> None:
    """Eq. 11 through dsyev (scale 1) and through the scaled eigh path (the others)."""
    cfg = resolve_config("pst", "gtd", None, {"omega_floor": 0.05}, {"seeds": 1})
    learner = build_agent(cfg, "mar", 0).learner
    params, state, work = gtd.pack(learner)
    rng = np.random.default_rng(int(abs(np.log10(scale))) if scale else 7)
    for _ in range(50):
        theta = rng.standard_normal(state.theta.shape) * scale
        theta[:, 0] *= rng.choice([1.0, 1e-6, 0.0])  # rank deficient: the floor binds
        state.theta[:] = theta
        gtd.update_omega(params, state, work)
        rel = om.relationship_unchecked(theta, params.omega_eps, params.omega_floor)
        assert state.weights.tobytes() == rel.weights.tobytes()
        # the learner keeps V column-major (TDState.vectors_t = V.T), so does the fast path
        assert state.vectors.tobytes() == np.ascontiguousarray(rel.vectors.T).tobytes()


def test_nothing_imports_numba_before_a_fast_run() -> None:
    """`marl-ros --help` (every command's parser) and the runners' imports load no numba."""
    code = ("import sys, marl_ros.cli, marl_ros.experiments.fast_runs, "
            "marl_ros.experiments.groups; marl_ros.cli.build_parser(); "
            "print('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"


def test_every_domain_basis_and_method_is_one_kernel_type() -> None:
    """The whole-run kernels compile once (about a minute) for every domain, features,
    method and numerics, not once per combination: `sims.AnySim`, `basis.AnyBasis`, and
    arrays copied writable and C-contiguous (a read-only or Fortran-ordered one is a type of
    its own to numba)."""
    import numba

    from marl_ros.experiments.fast_runs import run_seed_fast

    envs = [make_domain(name) for name in ("gridworld", "pst", "helicopter")]
    envs += [make_domain("pst", n_uavs=4), make_domain("helicopter", heading=True)]
    assert len({numba.typeof(pack_domain(env)) for env in envs}) == 1
    kinds = [("gridworld", {}), ("pst", {}), ("pst", {"name": "pst_pairs"}),
             ("helicopter", {}), ("helicopter", {"name": "helicopter_tiles"}),
             ("helicopter", {"name": "helicopter_pair_rbf", "centers": 3})]
    run = {"steps": 30, "eval_every": 30, "eval_episodes": 1, "eval_max_steps": 5}
    packed = set()
    for (domain, features), method in zip(kinds, ("mar", "joint", "mar", "independent",
                                                  "mar", "plain"), strict=True):
        file_config = {"features": features} if features else {}
        cfg = resolve_config(domain, "gtd", file_config, {}, run)
        packed.add(numba.typeof(basis.pack_features(build_agent(cfg, method, 0).features)))
        run_seed_fast({**cfg, "numerics": "sparse" if domain == "pst" else "exact"}, method, 0)
    assert len(packed) == 1
    for kernel in (loop.train, loop.begin_episode, loop.evaluate):
        assert len(kernel.signatures) == 1, kernel.signatures
