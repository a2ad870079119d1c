"""The compiled fast path against the Python path of record: whole runs compared bit for bit
(records, Omegas, Theta, counters, and every training step's state, rewards and flags) for every
domain, method, TD target and regularizer step; a planted 1e-15 relative error in Theta is
caught. What is compared with tolerance: nothing (every comparison is of the exact bits)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from marl_ros.experiments.config import resolve_config
from marl_ros.experiments.fast_runs import fast_path_problem, run_seed_fast
from marl_ros.experiments.runs import run_seed

# The first test of a session may compile the kernels (an empty numba cache, e.g. a fresh
# clone: one to two minutes on an idle 2-core machine, more under load); later ones load them.
pytestmark = pytest.mark.timeout(1200)

# short runs that still end episodes (crashes, goals, caps), evaluate several times and, for
# mar, refresh Omega every step
RUNS = {
    "gridworld": {"steps": 1500, "eval_every": 500, "eval_episodes": 2, "seeds": 1},
    "pst": {"steps": 1500, "eval_every": 500, "eval_episodes": 2, "seeds": 1},
    "helicopter": {"steps": 800, "eval_every": 400, "eval_episodes": 2, "seeds": 1},
}
EVAL_CAP = 150


def config(domain: str, algo: str = "gtd", features: dict | None = None, **hyper: object
           ) -> dict:
    """A TD run of `domain` with short evaluations, the given features (None: the domain's)
    and hyper-parameters."""
    file_cfg = None if features is None else {"features": features}
    cfg = resolve_config(domain, algo, file_cfg, hyper, RUNS[domain])
    cfg["eval_max_steps"] = EVAL_CAP
    return cfg


def cfg_features(cfg: dict) -> int:
    """F of a configuration's features."""
    from marl_ros.experiments.runs import features_for, make_env

    return features_for(make_env(cfg), cfg["features"]).n_features


def bits(x: object) -> bytes:
    """The exact bits of an array (or number): equal bits, not merely equal values."""
    return np.asarray(x, dtype=float).tobytes()


def recorder() -> tuple[list, object]:
    """(steps seen, on_step) for run_seed's and run_seed_fast's on_step."""
    seen: list = []

    def on_step(step: int, result: object) -> None:
        seen.append((step, bits(result.state), bits(result.rewards), result.terminal,
                     result.truncated, bits(result.reward)))

    return seen, on_step


def assert_same_run(fast: object, ref: object) -> None:
    """The fast run equals the reference bit for bit (AssertionError naming what differs)."""
    assert fast.method == ref.method and fast.seed == ref.seed
    assert [sorted(r.items()) for r in fast.records] == [sorted(r.items()) for r in
                                                        ref.records], "records"
    for key in ("eval_return", "reached_cap"):
        assert [bits(r[key]) for r in fast.records] == [bits(r[key]) for r in ref.records], \
            f"{key} bits"
    assert bits(fast.steps) == bits(ref.steps), "evaluation steps"
    assert fast.omegas.shape == ref.omegas.shape and bits(fast.omegas) == bits(ref.omegas), \
        "Omega"
    assert fast.theta.shape == ref.theta.shape and bits(fast.theta) == bits(ref.theta), "Theta"
    drop = {"wall_time_s"}
    assert {k: v for k, v in fast.stats.items() if k not in drop} == {
        k: v for k, v in ref.stats.items() if k not in drop}, "stats"


def compare(cfg: dict, method: str, seed: int = 3) -> tuple[object, object]:
    """Both paths on one configuration, every training step recorded; asserts the steps are
    equal and returns (fast, reference)."""
    ref_steps, ref_on_step = recorder()
    fast_steps, fast_on_step = recorder()
    ref = run_seed(cfg, method, seed, on_step=ref_on_step)
    fast = run_seed_fast(cfg, method, seed, on_step=fast_on_step, record_every=1)
    assert len(fast_steps) == len(ref_steps) == cfg["steps"]
    for mine, theirs in zip(fast_steps, ref_steps, strict=True):
        assert mine == theirs, f"training step {theirs[0]} differs"
    return fast, ref


MATRIX = list(itertools.product(("gridworld", "pst", "helicopter"),
                                ("mar", "independent", "plain"), ("sarsa", "greedy"),
                                ("explicit", "implicit")))


@pytest.mark.parametrize(("domain", "method", "target", "step"), MATRIX)
def test_fast_run_equals_python(domain: str, method: str, target: str, step: str) -> None:
    cfg = config(domain, target=target, regularizer_step=step)
    fast, ref = compare(cfg, method)
    assert_same_run(fast, ref)
    assert ref.stats["train_episodes"] >= 1  # episodes ended: resets were exercised
    if method == "mar":
        assert ref.stats["omega_updates"] == cfg["steps"] - ref.stats["rejected_updates"]


@pytest.mark.parametrize(("domain", "method", "step"), list(itertools.product(
    ("gridworld", "pst", "helicopter"), ("mar", "independent", "plain"),
    ("explicit", "implicit"))))
def test_fast_greedy_gq_run_equals_python(domain: str, method: str, step: str) -> None:
    """Greedy-GQ: the secondary weights and the gradient correction too."""
    fast, ref = compare(config(domain, "gq", regularizer_step=step), method)
    assert_same_run(fast, ref)


@pytest.mark.parametrize("domain", ["gridworld", "pst", "helicopter"])
def test_fast_run_equals_python_edge_settings(domain: str) -> None:
    """auto step with a large alpha (it switches to implicit), Omega every 3 updates, a
    floor that binds (Eq. 11's floored weights), lambda2 large."""
    cfg = config(domain, alpha=0.5, omega_every=3, omega_floor=0.2, lambda2=0.05,
                 regularizer_step="auto")
    fast, ref = compare(cfg, "mar", seed=5)
    assert_same_run(fast, ref)


PST_PAIRS = [{"name": "pst_pairs", "pairs": ["locations", "uav"]}, {"name": "pst_pairs"}]


@pytest.mark.parametrize(("features", "algo", "method"), list(itertools.product(
    PST_PAIRS, ("gtd", "gq"), ("mar", "independent"))))
def test_fast_pst_pairs_equal_python(features: dict, algo: str, method: str) -> None:
    """PST's pairwise features (F = 430 and 1465: other shapes of the products, 34 and 79
    active features)."""
    fast, ref = compare(config("pst", algo, features), method)
    assert_same_run(fast, ref)
    assert fast.theta.shape == ((430 if "pairs" in features else 1465) * 3, 3)


@pytest.mark.parametrize(("domain", "algo", "target"), [
    (domain, algo, target) for domain in ("gridworld", "pst", "helicopter")
    for algo, target in (("gtd", "sarsa"), ("gtd", "greedy"), ("gq", None))])
def test_fast_joint_run_equals_python(domain: str, algo: str, target: str | None) -> None:
    """Method joint: the inner learner (one sub-action of J joint indices) acts and learns in
    joint indices, on the summed reward, while the domain steps with composite actions."""
    cfg = config(domain, algo, **({} if target is None else {"target": target}))
    fast, ref = compare(cfg, "joint")
    assert_same_run(fast, ref)
    joint = {"gridworld": 9, "pst": 27, "helicopter": 64}[domain]
    assert fast.theta.shape == (cfg_features(cfg) * joint, 1)
    assert bits(fast.omegas[-1]) == bits(np.eye(fast.omegas.shape[1]) / fast.omegas.shape[1])


@pytest.mark.parametrize("n_uavs", [2, 4])
def test_fast_joint_pst_of_the_paper_equals_python(n_uavs: int) -> None:
    """Fig. 1(b)'s and Fig. 4's form: pairwise features, boyan step, the team reward, greedy
    target, 9 and 81 joint actions; a planted 1e-15 in the joint Theta is caught."""
    cfg = resolve_config("pst", "gtd", {"domain_params": {"n_uavs": n_uavs},
                                        "features": PST_PAIRS[0]},
                         {"step_size": "boyan", "boyan_n0": 3000.0, "rewards": "summed",
                          "target": "greedy", "alpha": 0.8}, RUNS["pst"])
    cfg["eval_max_steps"] = EVAL_CAP
    fast, ref = compare(cfg, "joint")
    assert_same_run(fast, ref)
    assert fast.theta.shape[0] % 3 ** n_uavs == 0
    with pytest.raises(AssertionError):
        assert_same_run(run_seed_fast(cfg, "joint", 3, perturb=(700, 1e-15)), ref)


def test_fast_signed_zeros_equal_python() -> None:
    """A negative scalar regularizer step (explicit, alpha lambda1 > 1) turns Theta's zeros
    into -0.0, where the TD part's sparse update would differ from numpy's dense one in the
    sign of zeros: the compiled loop then updates every feature."""
    cfg = config("pst", "gq", PST_PAIRS[0], regularizer_step="explicit", lambda1=15.0,
                 alpha=0.1)
    fast, ref = compare(cfg, "independent")
    assert_same_run(fast, ref)
    assert (np.signbit(ref.theta) & (ref.theta == 0.0)).any()  # -0.0 entries at the end


def test_fast_discrete_pairs_equal_python() -> None:
    """The generic pairwise basis, without a bias, on PST's state."""
    features = {"name": "discrete_pairs", "cardinalities": [4] * 3 + [11] * 3 + [2] * 6,
                "pairs": [[0, 3], [1, 4], [2, 5], [0, 1]], "bias": False}
    fast, ref = compare(config("pst", features=features, target="greedy"), "mar")
    assert_same_run(fast, ref)


PAIRS_430 = PST_PAIRS[0]
# (domain, features, algo, method, options): each option beyond Algorithm 4 with both learners,
# mar and independent, both targets, PST's pairs and the helicopter's RBFs (non-binary phi)
OPTIONS = [
    ("pst", PAIRS_430, "gtd", "mar", {"step_size": "boyan", "boyan_n0": 5.0,
                                      "hysteresis": 0.5, "rewards": "summed"}),
    ("pst", PAIRS_430, "gq", "independent", {"step_size": "boyan", "reward_scale": 0.01}),
    ("pst", PAIRS_430, "gtd", "independent", {"step_size": "normalized", "target": "greedy",
                                              "rewards": "summed"}),
    ("pst", None, "gq", "mar", {"step_size": "normalized", "step_norm": "l2_squared",
                                "hysteresis": 0.2}),
    ("pst", PAIRS_430, "gtd", "mar", {"step_size": "boyan", "boyan_n0": 1.0, "alpha": 0.5,
                                      "regularizer_step": "auto", "lambda2": 0.05}),
    ("helicopter", None, "gtd", "mar", {"step_size": "boyan", "boyan_n0": 2.0,
                                        "reward_scale": 1e-3, "hysteresis": 0.3}),
    ("helicopter", None, "gq", "independent", {"step_size": "normalized",
                                               "step_norm": "l2_squared", "rewards": "summed"}),
    ("helicopter", None, "gtd", "mar", {"step_size": "boyan", "regularizer_step": "implicit",
                                        "target": "greedy"}),
    ("gridworld", None, "gtd", "plain", {"step_size": "boyan", "boyan_n0": 3.0,
                                         "target": "greedy", "hysteresis": 0.7}),
]


@pytest.mark.parametrize(("domain", "features", "algo", "method", "options"), OPTIONS)
def test_fast_options_equal_python(domain: str, features: dict | None, algo: str, method: str,
                                   options: dict) -> None:
    """The step size schedules (boyan's episode count, the norms of binary and RBF features;
    auto switching as alpha_t decays), reward_scale, rewards summed, hysteresis."""
    cfg = config(domain, algo, features, **options)
    assert fast_path_problem(cfg) is None
    fast, ref = compare(cfg, method)
    assert_same_run(fast, ref)
    assert ref.stats["train_episodes"] >= 4  # boyan's alpha_t decayed a few times


@pytest.mark.parametrize(("domain", "cap"), [("pst", 40), ("helicopter", 30)])
def test_fast_reached_cap_equals_python(domain: str, cap: int) -> None:
    """The fraction of greedy episodes that reached the cap, with a cap short enough that some
    episodes end by it and others in a terminal state (crash) in one evaluation."""
    cfg = config(domain)
    cfg["eval_max_steps"], cfg["eval_episodes"] = cap, 4
    fast, ref = compare(cfg, "mar")
    assert_same_run(fast, ref)
    fractions = [r["reached_cap"] for r in ref.records]
    assert any(0.0 < f < 1.0 for f in fractions), fractions
    assert all(f * 4 == int(f * 4) for f in fractions)  # whole episodes out of 4


def test_fast_run_equals_python_when_diverging() -> None:
    """A step size that makes Q overflow: updates are rejected, Q values reach inf/NaN (the
    array path of epsilon-greedy), Theta becomes huge (Eq. 11's scaled path)."""
    cfg = config("helicopter", alpha=50.0, regularizer_step="explicit", lambda1=0.0,
                 lambda2=0.0)
    fast, ref = compare(cfg, "mar", seed=1)
    assert_same_run(fast, ref)
    assert ref.stats["rejected_updates"] > 0


@pytest.mark.parametrize("domain", ["gridworld", "pst", "helicopter"])
def test_planted_perturbation_is_caught(domain: str) -> None:
    """A relative error of 1e-15 planted in Theta's largest entry after update 700 makes the
    equality comparison fail; without it the same run passes."""
    cfg = config(domain, target="sarsa", regularizer_step="explicit")
    ref = run_seed(cfg, "mar", 3)
    assert_same_run(run_seed_fast(cfg, "mar", 3, perturb=(700, 0.0)), ref)
    perturbed = run_seed_fast(cfg, "mar", 3, perturb=(700, 1e-15))
    with pytest.raises(AssertionError):
        assert_same_run(perturbed, ref)


def test_progress_reports_like_run_seed() -> None:
    cfg = config("pst")
    seen_ref: list[int] = []
    seen_fast: list[int] = []
    run_seed(cfg, "independent", 0, progress=seen_ref.append)
    run_seed_fast(cfg, "independent", 0, progress=seen_fast.append)
    assert seen_fast == seen_ref and sum(seen_fast) == cfg["steps"]


def test_fast_path_qualifies_and_refuses() -> None:
    assert fast_path_problem(config("pst")) is None
    lspi = resolve_config("gridworld", "lspi", None, {}, RUNS["gridworld"])
    assert "gtd" in fast_path_problem(lspi)
    assert "every step" in fast_path_problem(config("pst"), on_step=print)
    one_uav = resolve_config("pst", "gtd", {"domain_params": {"n_uavs": 1}}, {}, RUNS["pst"])
    assert "one sub-action" in fast_path_problem(one_uav)
    with pytest.raises(ValueError, match="cannot run"):
        run_seed_fast(lspi, "mar", 0)


def test_fast_path_refuses_the_options_it_does_not_have() -> None:
    problem = fast_path_problem(config("pst", trace_lambda=0.5, step_size="boyan"))
    assert problem is not None and "trace_lambda=0.5" in problem and "step_size" not in problem


def test_fast_path_switch(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MARL_ROS_FAST", "0")
    assert fast_path_problem(config("pst")) == "MARL_ROS_FAST=0"
