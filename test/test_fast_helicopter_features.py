"""The helicopter's pair features on the compiled fast path, against the Python path of record
bit for bit: `helicopter_tiles` (tile coding: the same products, clips and truncations, so the
same active tiles, edge tiles for values out of range) and `helicopter_pair_rbf` (2-D Gaussian
bumps through numpy's exp loop), alone and in whole runs (records, Omega, Theta, counters and
every training step)."""

from __future__ import annotations

import numpy as np
import pytest
from test_fast import EVAL_CAP, assert_same_run, compare  # the fast tests' run comparison

from marl_ros.core.fast import basis, loop, native
from marl_ros.experiments.config import resolve_config
from marl_ros.experiments.fast_runs import fast_path_problem
from marl_ros.experiments.runs import build_agent
from marl_ros.sims import make_domain

# The first test of a session may compile the kernels (see test_fast.py).
pytestmark = pytest.mark.timeout(1200)

TILES_865 = {"name": "helicopter_tiles", "tilings": 4, "tiles": 6}
TILES = {"name": "helicopter_tiles"}  # F = 3073
PAIR_RBF = {"name": "helicopter_pair_rbf"}  # F = 295
FEATURES = [TILES, TILES_865,
            {"name": "helicopter_tiles", "tilings": 3, "tiles": 5, "pairs": [[0, 1], [2, 11]]},
            {"name": "helicopter_tiles", "tilings": 1, "tiles": 1},
            PAIR_RBF, {"name": "helicopter_pair_rbf", "centers": 4, "width": 0.7},
            {"name": "helicopter_pair_rbf", "centers": 1, "pairs": [[3, 9]]}]
# the helicopter's values where a tile or a grid ends, and beyond
SPECIALS = np.array([0.0, -0.0, 20.0, -20.0, 10.0, 0.13, -0.13, 1e300, -1e300, np.inf, -np.inf])


def run_config(spec: dict, algo: str = "gtd", **hyper: object) -> dict:
    """A helicopter TD run with these features: 3000 steps, evaluated every 1000."""
    cfg = resolve_config("helicopter", algo, {"features": spec}, hyper,
                         {"steps": 3000, "eval_every": 1000, "eval_episodes": 2, "seeds": 1})
    cfg["eval_max_steps"] = EVAL_CAP
    return cfg


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # 1e300 squared
@pytest.mark.parametrize("spec", FEATURES)
def test_pair_features_equal_python(spec: dict) -> None:
    """On the states of random-action episodes and on far, tiny and special values."""
    features = build_agent(run_config(spec), "mar", 0).features
    packed = basis.pack_features(features)
    phi = np.zeros(features.n_features)
    env = make_domain("helicopter")
    rng = np.random.default_rng(5)
    state = env.reset(seed=4)
    for _ in range(500):
        loop.features(packed, state, phi)
        assert phi.tobytes() == features(state).tobytes()
        result = env.step([int(rng.integers(s)) for s in env.sub_action_sizes])
        state = env.reset() if result.done else result.state
    for trial in range(1000):
        far = rng.standard_normal(12) * 10.0 ** rng.integers(-4, 3, 12)
        if trial % 3 == 0:
            far[rng.integers(12, size=3)] = rng.choice(SPECIALS, 3)
        loop.features(packed, far, phi)
        assert phi.tobytes() == features(far).tobytes(), far


def test_tiles_refuse_nan() -> None:
    features = build_agent(run_config(TILES), "mar", 0).features
    state = np.zeros(12)
    state[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        loop.features(basis.pack_features(features), state, np.zeros(features.n_features))


def test_loop_products_are_planned_for_the_pair_shapes() -> None:
    # d = F x 4 levels with N = 3: tiles 4 x 6 (865), tiles defaults (3073), pair RBFs (295)
    for d in (3460, 12292, 1180):
        assert native.loop_plan(d, 3) > 0


@pytest.mark.parametrize(("spec", "algo", "method"), [
    (TILES_865, "gtd", "mar"), (TILES_865, "gtd", "independent"), (TILES, "gtd", "mar"),
    (TILES, "gq", "independent"), (PAIR_RBF, "gq", "mar"), (PAIR_RBF, "gtd", "independent")])
def test_fast_pair_features_run_equals_python(spec: dict, algo: str, method: str) -> None:
    cfg = run_config(spec, algo)
    assert fast_path_problem(cfg, method=method) is None
    fast, ref = compare(cfg, method)
    assert_same_run(fast, ref)
    n_features = build_agent(cfg, method, 0).features.n_features
    assert fast.theta.shape == (n_features * 4, 3)
    assert ref.stats["train_episodes"] >= 4  # crashes: resets and terminal updates


@pytest.mark.parametrize(("spec", "method"), [(TILES_865, "mar"), (TILES, "independent")])
def test_fast_tiles_with_the_long_runs_options_equal_python(spec: dict, method: str) -> None:
    """The options of the long helicopter runs: the normalized step size (the norm of the
    binary tiles), reward_scale and the greedy target."""
    cfg = run_config(spec, step_size="normalized", reward_scale=1e-3, target="greedy")
    assert fast_path_problem(cfg, method=method) is None
    fast, ref = compare(cfg, method)
    assert_same_run(fast, ref)
