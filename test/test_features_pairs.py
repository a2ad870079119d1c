"""Pairwise features for PST (one-hots of pairs of state variables) and per-axis pair features
for the helicopter (tile coding, 2-D RBFs): exact vectors worked out by hand, the documented
sizes, many() against __call__, spec round trips through checkpoints, runs from a config file
and from the learner node's parameters over DDS, and one-line refusals of bad parameters."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
import yaml
from ros_helpers import marl_ros_cli, same_arrays
from test_agent import train  # the seeding protocol's training loop

from marl_ros.core.agent import Agent
from marl_ros.core.fast import unavailable_reason
from marl_ros.core.features import FEATURE_NAMES, domain_features, make_features
from marl_ros.experiments.config import resolve_config
from marl_ros.experiments.fast_runs import fast_path_problem
from marl_ros.experiments.groups import run_seed_group
from marl_ros.experiments.runs import build_agent, make_env, run_seed
from marl_ros.sims import make_domain

# ----- exact vectors -----------------------------------------------------------------------------

# PST, N = 3: variable k * 3 + u is kind k (location, fuel, actuator, sensor) of UAV u; the
# one-hot blocks start at 0, 4, 8 (locations), 12, 23, 34 (fuel 0..10), 45, 47, 49 (actuators),
# 51, 53, 55 (sensors); 57 features in all, then the pairs, then the bias.
STATE = np.array([2, 3, 0, 5, 9, 10, 1, 0, 1, 1, 1, 0], dtype=float)
SINGLES = [2, 7, 8, 17, 32, 44, 46, 47, 50, 52, 54, 55]


def active(phi: np.ndarray) -> list[int]:
    """The features that are on, checking that the others are exactly 0."""
    assert set(np.unique(phi)) <= {0.0, 1.0}
    return np.flatnonzero(phi).tolist()


def test_pst_location_pairs_by_hand() -> None:
    """pairs 'locations': (loc_0, loc_1) at 57, (loc_0, loc_2) at 73, (loc_1, loc_2) at 89, cell
    loc_i * 4 + loc_j; UAV 0 at COMMS (2) and UAV 1 at SURVEIL (3) is feature 57 + 11."""
    features = make_features("pst_pairs", pairs="locations")
    assert features.n_features == 57 + 48 + 1 == 106
    pairs = [57 + 2 * 4 + 3, 73 + 2 * 4 + 0, 89 + 3 * 4 + 0]
    assert active(features(STATE)) == [*SINGLES, *pairs, 105]
    at_base = features(np.array([0, 0, 0, 10, 10, 10, 1, 1, 1, 1, 1, 1.0]))
    assert active(at_base) == [0, 4, 8, 22, 33, 44, 46, 48, 50, 52, 54, 56, 57, 73, 89, 105]


def test_pst_uav_and_fuel_pairs_by_hand() -> None:
    """pairs 'location_fuel': (loc_u, fuel_u) of 4 x 11 cells at 57, 101, 145, cell loc * 11 +
    fuel. pairs 'uav' starts with UAV 0's (loc, fuel) at 57 and (loc, actuator) at 101."""
    fuel = make_features("pst_pairs", pairs="location_fuel")
    assert fuel.n_features == 57 + 3 * 44 + 1
    assert active(fuel(STATE)) == [*SINGLES, 57 + 2 * 11 + 5, 101 + 3 * 11 + 9, 145 + 0 + 10, 189]
    uav = make_features("pst_pairs", pairs="uav")
    phi = uav(STATE)
    assert phi[57 + 2 * 11 + 5] == 1.0 and phi[101 + 2 * 2 + 1] == 1.0
    assert phi.sum() == uav.n_active == 12 + 18 + 1


def test_discrete_pairs_all_by_hand() -> None:
    """cards [2, 3, 2]: singles at 0, 2, 5; pairs (0, 1) 6 cells at 7, (0, 2) 4 at 13, (1, 2) 6
    at 17; bias 23."""
    features = make_features("discrete_pairs", cardinalities=[2, 3, 2])
    assert features.n_features == 24 and features.n_active == 7
    assert active(features(np.array([1, 2, 0]))) == [1, 4, 5, 7 + 5, 13 + 2, 17 + 4, 23]
    chosen = make_features("discrete_pairs", cardinalities=[2, 3, 2], pairs=[[1, 2]], bias=False)
    assert chosen.n_features == 13
    assert active(chosen(np.array([0, 1, 1]))) == [0, 3, 6, 7 + 1 * 2 + 1]


def test_helicopter_tiles_by_hand() -> None:
    """Two tilings of 4 x 4 tiles over (xerr, u) on [-1, 1]: width 0.5, offsets (0, 0) and
    (0.5, 0.5) of a tile; tile = clip(floor(x / 0.5 + 2 + o), 0, 3)."""
    features = make_features("helicopter_tiles", tilings=2, tiles=4, scales=[1.0] * 12,
                             pairs=[[0, 3]])
    assert features.n_features == 2 * 16 + 1 and features.n_active == 3
    state = np.zeros(12)
    state[0], state[3] = 0.3, -0.8
    # tiling 0: floor(2.6) = 2, floor(0.4) = 0; tiling 1: floor(3.1) = 3, floor(0.9) = 0
    assert active(features(state)) == [2 * 4 + 0, 16 + 3 * 4 + 0, 32]
    state[0], state[3] = 5.0, -7.0  # out of range: the edge tiles
    assert active(features(state)) == [3 * 4 + 0, 16 + 3 * 4 + 0, 32]
    state[0], state[3] = -0.9, 0.6  # floor(0.2) = 0, floor(3.2) = 3; floor(0.7) = 0, clip(3.7)
    assert active(features(state)) == [0 * 4 + 3, 16 + 0 * 4 + 3, 32]


def test_helicopter_tiles_defaults_at_hover() -> None:
    """The defaults: six axis pairs, 8 tilings of 8 x 8 tiles; at hover every coordinate is in
    tile 4 (x / w + 4 + o with o < 1), so feature (p * 8 + t) * 64 + 36 of each pair p, tiling
    t. A forward drift of 3 m (width 5 m: 0.6 + 4 + o) moves the first pair to tile 5 from
    the tiling whose offset is >= 0.4, i.e. t in 4..7 (o = t / 8)."""
    features = make_features("helicopter_tiles")
    assert features.n_features == 6 * 8 * 64 + 1 == 3073 and features.n_active == 49
    hover = [(p * 8 + t) * 64 + 36 for p in range(6) for t in range(8)]
    assert active(features(np.zeros(12))) == [*hover, 3072]
    drift = np.zeros(12)
    drift[0] = 3.0
    moved = [t * 64 + (5 if t >= 4 else 4) * 8 + 4 for t in range(8)]
    assert active(features(drift)) == [*moved, *hover[8:], 3072]


def test_helicopter_pair_rbf_by_hand() -> None:
    """3 x 3 centers (-1, 0, 1) over (xerr, u) with sigma = 1: feature k * 3 + l is
    exp(-((xerr - c_k)^2 + (u - c_l)^2) / 2)."""
    features = make_features("helicopter_pair_rbf", centers=3, scales=[1.0] * 12, pairs=[[0, 3]])
    state = np.zeros(12)
    state[0], state[3] = 0.5, -1.0
    c = (-1.0, 0.0, 1.0)
    expected = [math.exp(-((0.5 - a) ** 2 + (-1.0 - b) ** 2) / 2) for a in c for b in c]
    np.testing.assert_allclose(features(state), [*expected, 1.0], rtol=1e-14, atol=0)
    assert make_features("helicopter_pair_rbf").n_features == 6 * 49 + 1


# ----- sizes and many() --------------------------------------------------------------------------


def trajectory(domain: str, steps: int, seed: int) -> np.ndarray:
    """States of a random legal policy on `domain` (every reset included)."""
    env, rng = make_domain(domain), np.random.default_rng(seed)
    states = [env.reset(seed=seed)]
    for _ in range(steps):
        result = env.step([int(rng.choice(np.flatnonzero(m))) for m in env.valid_mask()])
        states.append(result.state)
        if result.terminal or result.truncated:
            states.append(env.reset())
    return np.array(states)


PST_SIZES = [("all", 1465, 79), ("locations", 106, 16), ("uav", 382, 31),
             ("location_fuel", 190, 16), ("cross", 1141, 61), (["locations", "uav"], 430, 34)]


@pytest.mark.parametrize(("pairs", "size", "count"), PST_SIZES)
def test_pst_sizes_are_the_documented_ones(pairs, size, count) -> None:  # noqa: ANN001
    features = make_features("pst_pairs", pairs=pairs)
    assert (features.n_features, features.n_active) == (size, count)
    label = pairs if isinstance(pairs, str) else f"[{', '.join(pairs)}]"
    assert re.search(rf"\n\s+{re.escape(label)}\s+{size}\s+{count}\n", type(features).__doc__)
    phi = features.many(trajectory("pst", 1500, seed=3))
    assert (phi.sum(axis=1) == count).all()
    assert (phi.sum(axis=0) > 0).sum() > 57  # pair cells are visited, not only the singles


SAMPLES = [("pst_pairs", {}, "pst"), ("pst_pairs", {"pairs": ["uav", "locations"]}, "pst"),
           ("pst_pairs", {"n_uavs": 2, "fuel_max": 10, "pairs": "cross"}, None),
           ("helicopter_tiles", {}, "helicopter"),
           ("helicopter_tiles", {"tilings": 5, "tiles": 3}, "helicopter"),
           ("helicopter_pair_rbf", {}, "helicopter"),
           ("helicopter_pair_rbf", {"centers": 1, "pairs": [[11, 0], [0, 11]]}, "helicopter")]


def sample_states(name: str, params: dict, domain: str | None) -> np.ndarray:
    """Visited states of the features' domain; helicopter states also far out of range."""
    if domain is None:  # two UAVs: a PST of two
        env, rng = make_domain("pst", n_uavs=2), np.random.default_rng(0)
        states = [env.reset(seed=0)]
        for _ in range(800):
            result = env.step([int(rng.choice(np.flatnonzero(m))) for m in env.valid_mask()])
            states.append(env.reset() if result.terminal else result.state)
        return np.array(states)
    states = trajectory(domain, 800, seed=1)
    return np.concatenate([states, 40 * states]) if domain == "helicopter" else states


@pytest.mark.parametrize(("name", "params", "domain"), SAMPLES)
def test_many_equals_stacking_calls_and_spec_round_trips(name, params, domain) -> None:  # noqa: ANN001
    features = make_features(name, **params)
    states = sample_states(name, params, domain)
    stacked = np.stack([features(s) for s in states])
    assert stacked.shape == (len(states), features.n_features)
    np.testing.assert_array_equal(features.many(states), stacked)
    assert features.many(states[:0]).shape == (0, features.n_features)
    if hasattr(features, "n_active"):
        assert (stacked.sum(axis=1) == features.n_active).all()
    if name == "helicopter_tiles":  # far-out states use only the last tile of every tiling
        corner = features(np.full(12, 1e3))
        cells = features.tiles ** 2
        assert active(corner)[:2] == [cells - 1, 2 * cells - 1]
        np.testing.assert_array_equal(features.many(np.abs(states) + 1e3),
                                      np.broadcast_to(corner, stacked.shape))
    rebuilt = make_features(**json.loads(json.dumps(features.spec())))
    assert type(rebuilt) is type(features) and rebuilt.spec() == features.spec()
    np.testing.assert_array_equal(rebuilt.many(states), stacked)


def test_domain_facts_fill_in_the_number_of_uavs_and_the_names_are_listed() -> None:
    """The runner and the learner node both build features with `domain_features`."""
    four = domain_features("pst_pairs", {"pairs": "locations"}, state_dim=16, n_sub_actions=4)
    assert four.spec() == {"name": "pst_pairs", "n_uavs": 4, "fuel_max": 10,
                           "pairs": "locations"}
    assert four.n_features == 76 + 6 * 16 + 1
    assert {"pst_pairs", "discrete_pairs", "helicopter_tiles", "helicopter_pair_rbf"} <= set(
        FEATURE_NAMES)


# ----- bad parameters ----------------------------------------------------------------------------

BAD = [
    ("pst_pairs", {"pairs": "bogus"}, "parameter 'pairs' must be one of all, locations"),
    ("pst_pairs", {"pairs": []}, "parameter 'pairs'"),
    ("pst_pairs", {"pairs": ["uav", 3]}, "parameter 'pairs'"),
    ("pst_pairs", {"n_uavs": 0}, "parameter 'n_uavs'"),
    ("pst_pairs", {"fuel_max": 2.5}, "parameter 'fuel_max'"),
    ("discrete_pairs", {"cardinalities": [2, 2], "pairs": [[1, 0]]}, "parameter 'pairs'"),
    ("discrete_pairs", {"cardinalities": [2, 2], "pairs": [[0, 2]]}, "parameter 'pairs'"),
    ("discrete_pairs", {"cardinalities": [2, 2, 2], "pairs": [[0, 1], [0, 1]]},
     "parameter 'pairs'"),
    ("discrete_pairs", {"cardinalities": [2, 0]}, "cardinalities"),
    ("helicopter_tiles", {"tilings": 0}, "parameter 'tilings'"),
    ("helicopter_tiles", {"tiles": 1.5}, "parameter 'tiles'"),
    ("helicopter_tiles", {"scales": [1.0] * 11}, "parameter 'scales' must be 12 positive"),
    ("helicopter_tiles", {"scales": [1.0] * 11 + [-1.0]}, "parameter 'scales'"),
    ("helicopter_tiles", {"scales": "wide"}, "parameter 'scales'"),
    ("helicopter_tiles", {"pairs": [[0, 0]]}, "parameter 'pairs'"),
    ("helicopter_tiles", {"pairs": [[0, 12]]}, "parameter 'pairs'"),
    ("helicopter_tiles", {"pairs": [[0, 3, 4]]}, "parameter 'pairs'"),
    ("helicopter_tiles", {"centers": 9}, "unexpected keyword argument 'centers'"),
    ("helicopter_pair_rbf", {"width": 0.0}, "parameter 'width'"),
    ("helicopter_pair_rbf", {"centers": 0}, "parameter 'centers'"),
]


@pytest.mark.parametrize(("name", "params", "message"), BAD)
def test_bad_parameters_are_refused_in_one_line(name, params, message) -> None:  # noqa: ANN001
    with pytest.raises(ValueError) as err:
        make_features(name, **params)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_bad_parameters_in_a_config_file_are_refused_by_name() -> None:
    cfg = resolve_config("helicopter", "gtd", file_config={
        "features": {"name": "helicopter_tiles", "tilings": -2}})
    with pytest.raises(ValueError, match="parameter 'tilings' must be an integer"):
        build_agent(cfg, "mar", 0)


def test_a_pst_state_outside_the_ranges_is_named() -> None:
    features = make_features("pst_pairs", pairs="locations")
    bad = STATE.copy()
    bad[4] = 11  # fuel 11 > fuel_max
    with pytest.raises(ValueError, match="pst_pairs features: state .* outside the value ranges"):
        features(bad)
    with pytest.raises(ValueError, match="outside the value ranges"):
        features.many(np.stack([STATE, bad]))


# ----- runs: the config path, checkpoints, the Python path ---------------------------------------

CONFIGS = [
    ("pst", {"name": "pst_pairs", "pairs": ["locations", "uav"]}, {"alpha": 0.01}),
    ("helicopter", {"name": "helicopter_tiles", "tilings": 4, "tiles": 6}, {"alpha": 0.005}),
    ("helicopter", {"name": "helicopter_pair_rbf", "centers": 5}, {}),
]


def config(domain: str, features: dict, hyper: dict, steps: int = 3000) -> dict:
    """A run configuration with these features, as a config file gives them."""
    return resolve_config(domain, "gtd", file_config={"features": features}, overrides=hyper,
                          run={"steps": steps, "eval_every": steps // 2, "eval_episodes": 2,
                               "eval_max_steps": 300})


@pytest.mark.parametrize(("domain", "features", "hyper"), CONFIGS)
def test_a_config_file_selects_them_and_run_seed_runs_them(
        domain, features, hyper) -> None:  # noqa: ANN001
    """Selected by a config file; run_seed (the Python path) runs them, and the seed group
    (the compiled fast path, which has every basis: test/test_fast*.py) gives its numbers."""
    cfg = config(domain, features, hyper)
    assert cfg["features"] == features  # the defaults' RBF parameters are not merged in
    agent = build_agent(cfg, "mar", 0)
    assert agent.features.spec() == make_features(**features).spec()
    if unavailable_reason() is None:
        assert fast_path_problem(cfg) is None
    run = run_seed(cfg, "mar", seed=5)
    assert [r["step"] for r in run.records] == [0, 1500, 3000]
    sizes = make_env(cfg).sub_action_sizes
    assert run.theta.shape == (agent.features.n_features * max(sizes), len(sizes))
    assert np.isfinite(run.theta).all() and run.theta.any()
    again = run_seed_group(cfg, "mar", [5])[0]
    assert same_arrays(again.theta, run.theta) and again.records == run.records


def test_a_seed_batch_with_pair_features_equals_the_seeds_one_by_one() -> None:
    """The seed batch computes phi with many(): the same numbers as run_seed's __call__."""
    cfg = config(*CONFIGS[0], steps=1000)
    batch = run_seed_group(cfg, "mar", [1, 2, 3])
    for seed, run in zip((1, 2, 3), batch, strict=True):
        alone = run_seed(cfg, "mar", seed)
        assert same_arrays(run.theta, alone.theta) and run.records == alone.records


@pytest.mark.parametrize(("domain", "features", "hyper"), CONFIGS)
def test_checkpoint_records_the_features_and_resumes_bit_identically(
        domain, features, hyper, tmp_path) -> None:  # noqa: ANN001
    """2000 steps at once, and 1000 steps, a checkpoint, a fresh Agent loaded from it and 1000
    more: the same actions, Theta, Omega and generator state."""
    cfg = config(domain, features, hyper)
    runs = {}
    for label, segments in (("straight", [2000]), ("resumed", [1000, 1000])):
        env, actions, traces = make_env(cfg), None, []
        agent = build_agent(cfg, "mar", seed=2, env=env)
        for k, steps in enumerate(segments):
            if k:  # only what the checkpoint holds goes on
                agent = Agent.load(agent.save(tmp_path / "agent.npz"))
                assert agent.features.spec() == make_features(**features).spec()
            actions, trace = train(agent, env, steps, seed=None if k else 2, actions=actions)
            traces.append(trace)
        runs[label] = agent, np.concatenate(traces)
    (straight, trace_straight), (resumed, trace_resumed) = runs["straight"], runs["resumed"]
    assert type(resumed.features) is type(straight.features)
    np.testing.assert_array_equal(trace_resumed, trace_straight)
    assert same_arrays(resumed.theta, straight.theta) and resumed.theta.any()
    assert same_arrays(resumed.omega, straight.omega)
    assert resumed.learner.rng.bit_generator.state == straight.learner.rng.bit_generator.state


# ----- the learner node --------------------------------------------------------------------------


def test_the_learner_node_takes_them_from_its_parameters(ros_env, tmp_path) -> None:  # noqa: ANN001
    """`features:=pst_pairs` and `features_params` in a ROS parameter file: the run over DDS
    equals the in-process run with the same features, bit for bit, and its checkpoint holds
    their spec; with the step size, reward and trace options set as ROS parameters too."""
    steps, seed, params = 1500, 3, {"pairs": "locations"}
    # and the learner options of issue 12 over DDS too: one run, bit for bit
    hyper = {"step_size": "boyan", "alpha": 0.5, "boyan_n0": 100.0, "target": "greedy",
             "rewards": "summed", "reward_scale": 0.5, "hysteresis": 0.8, "trace_lambda": 0.5}
    node = {"/learner": {"ros__parameters": {"features": "pst_pairs",
                                             "features_params": json.dumps(params), **hyper}}}
    params_file = tmp_path / "learner.yaml"
    params_file.write_text(yaml.safe_dump(node))
    out = tmp_path / "run"
    run = marl_ros_cli("launch", "--domain", "pst", "--steps", str(steps), "--seed", str(seed),
                       "--params-file", str(params_file), "--out", str(out), "--quiet",
                       env=ros_env, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    ros = Agent.load(out / "checkpoint.npz")
    assert ros.features.spec() == {"name": "pst_pairs", "n_uavs": 3, "fuel_max": 10,
                                   "pairs": "locations"}

    cfg = config("pst", {"name": "pst_pairs", **params}, hyper, steps=steps)
    env = make_env(cfg)
    agent = build_agent(cfg, "mar", seed, env)
    train(agent, env, steps, seed=seed)
    assert ros.total_steps == agent.total_steps == steps
    assert same_arrays(ros.theta, agent.theta) and ros.theta.any()
    assert same_arrays(ros.omega, agent.omega)
