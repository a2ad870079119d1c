"""The compiled path's sparse numerics (`numerics: sparse`, marl_ros/core/fast/sparse.py) against
the Python path of record: the same training steps (every step's state, rewards and flags, so
the same actions), the same evaluation returns, and Theta and Omega within the documented
tolerance: 1e-12 relative (largest difference over the largest entry), or, on a run that itself
amplifies a last-bit change past that, 10x what a 1e-15 relative perturbation of the exact run
becomes by the end (the largest of it planted at update 10, 100 or 400; measured in the test).
A planted 1e-9 perturbation in the sparse path fails them."""

from __future__ import annotations

import numpy as np
import pytest
from test_fast import compare, config

from marl_ros.core.fast import sparse
from marl_ros.experiments.config import check_run_config
from marl_ros.experiments.fast_runs import run_seed_fast
from marl_ros.experiments.runs import run_seed

pytestmark = pytest.mark.timeout(1200)

TOLERANCE = 1e-12


@pytest.fixture(autouse=True)
def _sparse_everywhere(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> None:
    """The sparse numerics on every tested run, dense features too (they would run exact:
    `sparse.ACTIVE_FRACTION`), but in the test of that choice."""
    if request.node.get_closest_marker("keep_fraction") is None:
        monkeypatch.setattr(sparse, "ACTIVE_FRACTION", 1.0)


def relative(x: np.ndarray, reference: np.ndarray) -> float:
    """Largest difference over the reference's largest entry."""
    scale = float(np.abs(reference).max())
    return float(np.abs(x - reference).max()) / (scale if scale > 0.0 else 1.0)


def sensitivity(cfg: dict, method: str, seed: int = 3) -> float:
    """What the exact run makes of a 1e-15 relative change of Theta at update 10, 100 or 400
    (the largest)."""
    exact = run_seed_fast(cfg, method, seed)
    return max(relative(run_seed_fast(cfg, method, seed, perturb=(at, 1e-15)).theta,
                        exact.theta) for at in (10, 100, 400))


def assert_close_run(cfg: dict, method: str, seed: int = 3, perturb: tuple | None = None
                     ) -> float:
    """The sparse run takes the reference's steps and gets its returns, Theta and Omega within
    the tolerance; returns Theta's relative difference."""
    sparse_cfg = dict(cfg, numerics="sparse")
    fast, ref = compare(sparse_cfg, method, seed) if perturb is None else (
        run_seed_fast(sparse_cfg, method, seed, perturb=perturb), run_seed(cfg, method, seed))
    assert [r["eval_return"] for r in fast.records] == [r["eval_return"] for r in ref.records]
    assert fast.stats["train_episodes"] == ref.stats["train_episodes"]
    assert fast.stats["omega_updates"] == ref.stats["omega_updates"]
    allowed = TOLERANCE
    rel = relative(fast.theta, ref.theta)
    if rel > allowed:
        allowed = max(allowed, 10.0 * sensitivity(cfg, method, seed))
    assert rel <= allowed, f"Theta differs by {rel:.3g} relative (allowed {allowed:.3g})"
    assert relative(fast.omegas, ref.omegas) <= allowed, "Omega"
    return rel


MATRIX = [(d, m) for d in ("gridworld", "pst", "helicopter")
          for m in ("mar", "independent", "plain", "joint")]


@pytest.mark.parametrize(("domain", "method"), MATRIX)
def test_sparse_run_is_close_to_python(domain: str, method: str) -> None:
    rel = assert_close_run(config(domain), method)
    if method != "mar":  # no Omega to learn: no amplification either
        assert rel <= TOLERANCE


@pytest.mark.parametrize(("domain", "target", "step"), [
    ("gridworld", "greedy", "implicit"), ("pst", "sarsa", "implicit"),
    ("pst", "greedy", "explicit"), ("helicopter", "greedy", "explicit")])
def test_sparse_targets_and_regularizer_steps(domain: str, target: str, step: str) -> None:
    assert_close_run(config(domain, target=target, regularizer_step=step), "mar")


@pytest.mark.parametrize("domain", ["gridworld", "pst"])
def test_sparse_greedy_gq_is_close_to_python(domain: str) -> None:
    assert_close_run(config(domain, "gq"), "mar")


def test_sparse_fig1b_features_and_schedule() -> None:
    """PST's pairwise features with the boyan schedule and the team reward (Fig. 1(b))."""
    cfg = config("pst", features={"name": "pst_pairs", "pairs": ["locations", "uav"]},
                 step_size="boyan", rewards="summed", target="greedy", alpha=0.8)
    assert_close_run(cfg, "mar")


@pytest.mark.parametrize("method", ["mar", "independent"])
def test_sparse_step_factor_of_zero_folds(method: str) -> None:
    """An explicit step whose factor is 0 (alpha lambda1 = 1: Theta R = 0 for independent) has
    no M^-1: the run folds instead and stays close to the Python path."""
    cfg = config("pst", alpha=0.5, lambda1=2.0, lambda2=1e-4 if method == "mar" else 0.0,
                 regularizer_step="explicit")
    assert_close_run(cfg, method)


def test_sparse_run_when_diverging() -> None:
    """A step size that makes Q overflow (test_fast's diverging run): the sparse run ends, with
    the Python path's rejected updates and episodes."""
    cfg = dict(config("helicopter", alpha=50.0, regularizer_step="explicit", lambda1=0.0,
                      lambda2=0.0), numerics="sparse")
    fast, ref = run_seed_fast(cfg, "mar", 1), run_seed(cfg, "mar", 1)
    assert ref.stats["rejected_updates"] > 0
    assert fast.stats["rejected_updates"] == ref.stats["rejected_updates"]
    assert fast.stats["train_episodes"] == ref.stats["train_episodes"]


def test_sparse_planted_perturbation_is_caught() -> None:
    cfg = config("pst")
    assert_close_run(cfg, "independent", perturb=(700, 0.0))
    with pytest.raises(AssertionError, match="Theta differs"):
        assert_close_run(cfg, "independent", perturb=(700, 1e-9))


def test_sparse_folds_often_or_rarely_alike(monkeypatch: pytest.MonkeyPatch) -> None:
    """Folding B M into B every update or every 10,000 gives the same run within the tolerance;
    a fold that dropped M would not."""
    from marl_ros.core.fast import gtd

    cfg = dict(config("pst"), numerics="sparse")
    rare = run_seed_fast(cfg, "mar", 3)
    pack = gtd.pack
    monkeypatch.setattr(gtd, "pack", lambda *a, **k: pack(*a, **dict(k, fold_every=1)))
    often = run_seed_fast(cfg, "mar", 3)
    assert relative(often.theta, rare.theta) <= TOLERANCE
    assert [r["eval_return"] for r in often.records] == [r["eval_return"] for r in rare.records]


def test_fold_and_absorb_keep_theta() -> None:
    """Theta = B M + E through regularizer steps, TD parts and folds, on random matrices."""
    from marl_ros.core.fast import gtd
    from marl_ros.core.learners import make_learner

    learner = make_learner("gtd", "mar", n_features=5, sub_action_sizes=[3, 3, 3], gamma=0.9,
                           seed=0)
    p, st, _ = gtd.pack(learner, sparse=True)
    rng = np.random.default_rng(0)
    st.theta[:] = rng.standard_normal(st.theta.shape)
    sp = sparse.make_sparse(p, st)
    expected = st.theta.copy()
    x = np.array([0.0, 1.0, 0.0, 0.5, 0.0])
    active = np.zeros(5, np.int64)
    count = gtd.nonzeros(x, active)
    for _ in range(6):
        step = np.eye(3) + 0.05 * rng.standard_normal((3, 3))
        st.step_matrix[:] = (step + step.T) / 2
        sparse.regularize(p, st, sp)
        expected = expected @ st.step_matrix
        sparse.add_to_column(p, st, sp, 2, 1, 0.7, x, active, count)
        expected.reshape(5, 3, 3)[:, 2, 1] += 0.7 * x
        held = st.theta @ sp.mix + sp.fresh
        assert relative(held, expected) < 1e-14
    sparse.fold(st.theta, sp, True)
    assert relative(st.theta, expected) < 1e-14
    assert np.array_equal(sp.mix, np.eye(3)) and not sp.fresh.any()
    assert relative(sp.base_gram, st.theta.T @ st.theta) < 1e-14


def test_jacobi_eigenpairs_agree_with_lapack() -> None:
    """`sparse.eigh_jacobi` (Eq. 11's eigenpairs in the sparse numerics) against scipy's dsyev
    (the exact numerics' and the Python path's): Gram matrices of N = 1..6 columns at scales
    1e-6..1e6, with repeated columns (a 0 eigenvalue), multiples of I and diagonal ones; the
    eigenvalues ascending and within 1e-14 of LAPACK's, the vectors orthonormal and
    reconstructing the matrix; an entry that is not finite is refused (1, as LAPACK's info)."""
    from scipy.linalg.lapack import dsyev

    rng = np.random.default_rng(5)
    for n in range(1, 7):
        values, vectors, work = np.zeros(n), np.zeros(n * n), np.zeros((n, 2 * n + 3))
        for trial in range(40):
            theta = rng.standard_normal((30, n)) * 10.0 ** rng.integers(-6, 7)
            if trial % 4 == 1 and n > 1:
                theta[:, -1] = theta[:, 0]
            gram = theta.T @ theta
            if trial % 4 == 2:
                gram = 3.0 * np.eye(n)
            elif trial % 4 == 3:
                gram = np.diag(rng.random(n))
            assert sparse.eigh_jacobi(gram, values, vectors, work) == 0
            lapack_values, _, info = dsyev(gram)
            assert info == 0
            scale = np.abs(gram).max()
            assert np.all(np.diff(values) >= 0.0)
            assert np.abs(values - lapack_values).max() <= 1e-14 * scale
            v = vectors.reshape(n, n).T  # column-major: column k is the k-th eigenvector
            assert np.abs(v.T @ v - np.eye(n)).max() <= 1e-14
            assert np.abs(v @ np.diag(values) @ v.T - gram).max() <= 1e-14 * scale
    gram = np.eye(3)
    gram[0, 1] = gram[1, 0] = np.nan
    assert sparse.eigh_jacobi(gram, np.zeros(3), np.zeros(9), np.zeros((3, 9))) == 1


def test_numerics_setting_is_checked() -> None:
    cfg = config("pst")
    check_run_config(dict(cfg, numerics="sparse"))
    with pytest.raises(ValueError, match="'numerics' must be one of exact, sparse"):
        check_run_config(dict(cfg, numerics="fast"))


def test_padding_runs_exact() -> None:
    """Sub-actions of different sizes (padding entries) keep the exact numerics: the sparse
    request is ignored and the run is the Python path's bit for bit."""
    from marl_ros.core.fast import gtd
    from marl_ros.core.learners import make_learner

    learner = make_learner("gtd", "mar", n_features=3, sub_action_sizes=[2, 3], gamma=0.9,
                           seed=0)
    assert gtd.sparse_problem(learner) is not None
    assert not gtd.pack(learner, sparse=True)[0].sparse


@pytest.mark.keep_fraction
def test_sparse_numerics_only_where_few_features_are_active() -> None:
    """`numerics: sparse` runs sparse on the figures' tiles and pairs, exact on the
    helicopter's dense RBFs and PST's default features (13 of 58 active)."""
    from marl_ros.experiments.fast_runs import _Run
    from marl_ros.experiments.reproduce.plan import figure_config, load_paper

    paper = load_paper()
    for fig in ("fig1b", "fig1c"):
        cfg = figure_config(paper, fig, method="mar")
        assert cfg["numerics"] == "sparse" and _Run(cfg, "mar", 0, None).params.sparse
    for domain in ("helicopter", "pst"):
        assert not _Run(dict(config(domain), numerics="sparse"), "mar", 0, None).params.sparse
    assert _Run(dict(config("gridworld"), numerics="sparse"), "mar", 0, None).params.sparse
