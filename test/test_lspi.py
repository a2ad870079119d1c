"""LSPI with the relationship (Algorithm 3): the Theta-step solves Eq. 8's stationarity
condition, the alternation never increases Eq. 8, LSTD-Q's fixed point, and real learning on
GridWorld."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from marl_ros.core import lspi
from marl_ros.core import omega as om
from marl_ros.core.features import sub_action_features
from marl_ros.core.learners import make_learner
from marl_ros.core.lspi import PsiRows, solve_theta_step
from marl_ros.core.transitions import Transitions
from marl_ros.experiments.config import resolve_config
from marl_ros.experiments.runs import evaluate_greedy, run_seed

F = 5
SIZES = (3, 3, 3)


def random_batch(rng: np.random.Generator, t: int = 150) -> Transitions:
    n, a = len(SIZES), max(SIZES)
    legal = rng.random((t, n, a)) < 0.8
    legal[:, :, 0] = True
    return Transitions(
        phi=rng.normal(size=(t, F)), actions=rng.integers(0, 3, (t, n)),
        rewards=rng.normal(size=(t, n)), next_phi=rng.normal(size=(t, F)),
        terminal=rng.random(t) < 0.1, next_legal=legal,
    )


def explicit_psi(batch: Transitions, theta: np.ndarray, gamma: float) -> list[np.ndarray]:
    """Psi_i from the paper's definition with explicit phi_i(s, a) = phi(s) (x) e_a vectors."""
    out = []
    for i in range(len(SIZES)):
        rows = []
        for t in range(len(batch)):
            q = [theta[:, i] @ sub_action_features(batch.next_phi[t], a, 3) for a in range(3)]
            q = np.where(batch.next_legal[t, i], q, -np.inf)
            pi = int(np.argmax(q))
            psi = sub_action_features(batch.phi[t], batch.actions[t, i], 3)
            if not batch.terminal[t]:
                psi = psi - gamma * sub_action_features(batch.next_phi[t], pi, 3)
            rows.append(psi)
        out.append(np.array(rows))
    return out


def eq8_gradient(theta, psis, rewards, omega_inv, lambda1, lambda2):  # noqa: ANN001, ANN201
    t = rewards.shape[0]
    grad = np.zeros_like(theta)
    for i, psi in enumerate(psis):
        grad[:, i] = -(2.0 / t**2) * psi.T @ (rewards[:, i] - psi @ theta[:, i])
    return grad + lambda1 * theta + lambda2 * theta @ omega_inv


def eq8_objective(theta, psis, rewards, omega, lambda1, lambda2, eps):  # noqa: ANN001, ANN201
    t = rewards.shape[0]
    inv = np.linalg.inv(omega)
    loss = sum(np.sum((rewards[:, i] - p @ theta[:, i]) ** 2) for i, p in enumerate(psis))
    return (loss / t**2 + lambda1 / 2 * np.trace(theta @ theta.T)
            + lambda2 / 2 * (np.trace(theta @ inv @ theta.T) + eps * np.trace(inv)))


def test_psi_matrices_follow_the_definition() -> None:
    rng = np.random.default_rng(20)
    batch = random_batch(rng)
    learner = make_learner("lspi", "mar", F, SIZES, 0.9, lambda1=1e-3)
    theta = rng.normal(size=(F * 3, 3))
    learner.set_parameters(theta)
    for mine, ref in zip(learner.psi_matrices(batch), explicit_psi(batch, theta, 0.9),
                         strict=True):
        np.testing.assert_allclose(mine, ref, atol=1e-14)


def test_theta_step_satisfies_eq8_stationarity() -> None:
    """For a fixed, non-diagonal Omega the Cholesky Theta-step zeroes Eq. 8's gradient."""
    rng = np.random.default_rng(21)
    batch = random_batch(rng)
    theta0 = rng.normal(size=(F * 3, 3))
    psis = explicit_psi(batch, theta0, 0.9)
    t = len(batch)
    a = rng.normal(size=(3, 3))
    omega = a @ a.T + 0.1 * np.eye(3)
    omega /= np.trace(omega)
    omega_inv = np.linalg.inv(omega)
    lambda1, lambda2 = 1e-3, 5e-3
    grams = [2.0 / t**2 * p.T @ p for p in psis]
    rhs = np.stack([2.0 / t**2 * p.T @ batch.rewards[:, i] for i, p in enumerate(psis)], axis=1)
    theta = solve_theta_step(grams, rhs, omega_inv, lambda1, lambda2)
    grad = eq8_gradient(theta, psis, batch.rewards, omega_inv, lambda1, lambda2)
    assert np.linalg.norm(grad) < 1e-12 * np.linalg.norm(rhs) + 1e-15
    # and it is the minimizer: any perturbation raises the objective
    base = eq8_objective(theta, psis, batch.rewards, omega, lambda1, lambda2, 0.0)
    for _ in range(20):
        other = theta + 1e-3 * rng.normal(size=theta.shape)
        assert eq8_objective(other, psis, batch.rewards, omega, lambda1, lambda2, 0.0) > base


def test_alternation_never_increases_the_objective_and_reports_eq8() -> None:
    rng = np.random.default_rng(22)
    batch = random_batch(rng, 200)
    lambda1, lambda2 = 1e-4, 2e-2
    learner = make_learner("lspi", "mar", F, SIZES, 0.9, lambda1=lambda1, lambda2=lambda2,
                           policy_iterations=1, alternations=40, alternation_tol=0.0,
                           omega_eps=1e-6)
    theta0 = rng.normal(size=(F * 3, 3))
    learner.set_parameters(theta0)
    learner.fit(batch)
    objectives = np.array(learner.last_report.objectives[0])
    assert len(objectives) == 1 + 2 * 40
    assert np.all(np.diff(objectives) <= 1e-12 * np.abs(objectives[:-1]))
    assert objectives[-1] < (1 - 1e-3) * objectives[1]  # the Omega-steps did something
    assert not np.allclose(learner.omega, np.eye(3) / 3)
    # the reported value is Eq. 8 (eps-smoothed) at the final Theta and Omega, under the policy
    # that was evaluated (greedy in the starting Theta)
    psis = explicit_psi(batch, theta0, 0.9)
    expected = eq8_objective(learner.theta, psis, batch.rewards, learner.omega, lambda1, lambda2,
                             1e-6)
    assert abs(objectives[-1] - expected) < 1e-10 * abs(expected)


def test_policy_iteration_stops_when_theta_settles() -> None:
    rng = np.random.default_rng(23)
    learner = make_learner("lspi", "independent", F, SIZES, 0.9, lambda1=1e-3,
                           policy_iterations=30, policy_tol=1e-9)
    learner.fit(random_batch(rng))
    changes = learner.last_report.theta_changes
    assert changes[-1] < 1e-9 or len(changes) == 30
    assert np.all(np.isfinite(learner.theta))


def test_lstdq_reaches_its_regularized_fixed_point() -> None:
    rng = np.random.default_rng(24)
    batch = random_batch(rng)
    lambda1, lambda2 = 1e-2, 1e-2
    learner = make_learner("lstdq", "independent", F, SIZES, 0.9, lambda1=lambda1,
                           lambda2=lambda2, policy_iterations=1)
    theta0 = rng.normal(size=(F * 3, 3))
    learner.set_parameters(theta0)
    learner.fit(batch)
    t = len(batch)
    for i, psi in enumerate(explicit_psi(batch, theta0, 0.9)):
        phi_i = np.array([sub_action_features(batch.phi[k], batch.actions[k, i], 3)
                          for k in range(t)])
        a_mat, b = phi_i.T @ psi / t, phi_i.T @ batch.rewards[:, i] / t
        theta_i = learner.theta[:, i]
        resid = a_mat @ theta_i + (lambda1 + lambda2 * 3) * theta_i - b
        assert np.linalg.norm(resid) < 1e-10 * np.linalg.norm(b)


def whole_batch_psi(batch: Transitions, theta: np.ndarray, gamma: float) -> list[np.ndarray]:
    """Psi_i made as the whole-batch formulas made it before the fits went chunk by chunk
    (zeros, phi at a_t^i, minus the discounted next phi at pi_i): the bit-for-bit reference."""
    t, n, a = len(batch), len(SIZES), 3
    q_next = np.swapaxes((batch.next_phi @ theta.reshape(F, a * n)).reshape(t, a, n), 1, 2)
    pi = np.argmax(np.where(batch.next_legal, q_next, -np.inf), axis=-1)
    discount = np.where(batch.terminal, 0.0, gamma)[:, None] * batch.next_phi
    out = []
    for i in range(n):
        psi = np.zeros((t, F, a))
        psi[np.arange(t), :, batch.actions[:, i]] = batch.phi
        psi[np.arange(t), :, pi[:, i]] -= discount
        out.append(psi.reshape(t, F * a))
    return out


FIT_HYPER = dict(lambda1=1e-3, lambda2=1e-3, policy_iterations=3, alternations=20)


def _fitted(algo: str, method: str, batch: Transitions) -> tuple:
    """(Theta, report, greedy policy) of a fit on `batch` with FIT_HYPER."""
    learner = make_learner(algo, method, F, SIZES, 0.9, **FIT_HYPER)
    learner.fit(batch)
    return learner.theta, learner.last_report, PsiRows(learner, batch).pi


def test_one_chunk_gives_the_whole_batch_products_bit_for_bit() -> None:
    """A batch of at most PSI_CHUNK rows: Psi, Psi^T Psi, Psi^T r, LSTD-Q's A and b and the
    squared residuals are exactly the whole-batch products."""
    rng = np.random.default_rng(26)
    batch = random_batch(rng, 300)
    learner = make_learner("lspi", "mar", F, SIZES, 0.9, lambda1=1e-3)
    theta = rng.normal(size=(F * 3, 3))
    learner.set_parameters(theta)
    rows = PsiRows(learner, batch)
    assert len(rows.bounds) == 1
    ref = whole_batch_psi(batch, theta, 0.9)
    for i, ((gram, rhs), (a_i, b_i)) in enumerate(zip(rows.normal_sums(), rows.lstdq_sums(),
                                                      strict=True)):
        p, r = ref[i], batch.rewards[:, i]
        assert rows.psi(i, 0, len(batch)).tobytes() == p.tobytes()
        assert gram.tobytes() == (p.T @ p).tobytes() and rhs.tobytes() == (p.T @ r).tobytes()
        phi_i = np.zeros((len(batch), F, 3))
        phi_i[np.arange(len(batch)), :, batch.actions[:, i]] = batch.phi
        phi_i = phi_i.reshape(len(batch), F * 3)
        assert a_i.tobytes() == (phi_i.T @ p).tobytes()
        assert b_i.tobytes() == (phi_i.T @ r).tobytes()
    resid = sum(float(np.sum((batch.rewards[:, i] - p @ theta[:, i]) ** 2))
                for i, p in enumerate(ref))
    assert rows.squared_residuals(theta) == resid


def sparse_batch(rng: np.random.Generator, t: int = 1500) -> Transitions:
    """`random_batch` with one-hot phi and phi' whose entries include -0.0 and negatives."""
    batch = random_batch(rng, t)
    one_hot = np.zeros((t, F))
    one_hot[np.arange(t), rng.integers(0, F, t)] = rng.choice([1.0, -2.5, -0.0], t)
    next_hot = np.zeros((t, F))
    next_hot[np.arange(t), rng.integers(0, F, t)] = rng.choice([1.0, -0.5, -0.0], t)
    return dataclasses.replace(batch, phi=one_hot, next_phi=next_hot)


@pytest.mark.parametrize("keep_bytes", [0, 2**40], ids=["remade", "kept"])
def test_sparse_features_give_the_whole_batch_psi_bit_for_bit(
        keep_bytes: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """One-hot features (Psi written only where phi or phi' is not +0.0), with -0.0 and
    negative entries among them and terminal rows (gamma * a negative entry is -0.0 there):
    every chunk of Psi has the bytes of the whole-batch formulas, its sparse form the same
    numbers, and the sparse products agree with the dense ones to 1e-14 (relative to the
    largest entry: another summation). Beyond `PSI_KEEP_BYTES` the sparse chunks are kept up
    to `SPARSE_PSI_KEEP_BYTES` (here: all of them, or none), and a residual is the same either
    way, bit for bit."""
    rng = np.random.default_rng(30)
    batch = sparse_batch(rng)
    learner = make_learner("lspi", "mar", F, SIZES, 0.9, lambda1=1e-3)
    theta = rng.normal(size=(F * 3, 3))
    learner.set_parameters(theta)
    ref = whole_batch_psi(batch, theta, 0.9)
    whole = PsiRows(learner, batch)
    for i, (gram, rhs) in enumerate(whole.normal_sums()):
        dense_gram, dense_rhs = ref[i].T @ ref[i], ref[i].T @ batch.rewards[:, i]
        assert np.abs(gram - dense_gram).max() <= 1e-14 * np.abs(dense_gram).max()
        assert np.abs(rhs - dense_rhs).max() <= 1e-14 * np.abs(dense_rhs).max()
    monkeypatch.setattr(lspi, "PSI_CHUNK", 256)
    monkeypatch.setattr(lspi, "PSI_KEEP_BYTES", 0)
    monkeypatch.setattr(lspi, "SPARSE_PSI_KEEP_BYTES", 0)
    remade = PsiRows(learner, batch).squared_residuals(theta)  # nothing kept
    monkeypatch.setattr(lspi, "PSI_KEEP_BYTES", keep_bytes)
    monkeypatch.setattr(lspi, "SPARSE_PSI_KEEP_BYTES", keep_bytes)
    rows = PsiRows(learner, batch)
    assert len(rows.bounds) == 6
    for i in range(len(SIZES)):
        for _ in range(2):  # a second pass: kept chunks, or remade ones
            for start, stop, psi in rows.chunks(i):
                assert psi.tobytes() == ref[i][start:stop].tobytes()
                assert np.array_equal(rows.sparse_psi(i, start, stop).toarray(), psi)
                again = rows.sparse_psi(i, start, stop) is rows.sparse_psi(i, start, stop)
                assert again == bool(keep_bytes)
    assert rows.squared_residuals(theta) == remade


@pytest.mark.parametrize("method", ["mar", "independent"])
@pytest.mark.parametrize("algo", ["lspi", "lstdq"])
def test_sparse_products_fit_what_the_dense_ones_fit(algo: str, method: str,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """A fit on one-hot features with the sparse products against the same fit with the dense
    ones (every chunk taken as dense): Theta to 1e-12 relative, the same greedy policy and the
    same number of steps; and the sparse ones really ran (other bits)."""
    batch = sparse_batch(np.random.default_rng(31))
    theta, report, policy = _fitted(algo, method, batch)
    monkeypatch.setattr(lspi, "SPARSE_FRACTION", -1.0)
    dense, dense_report, dense_policy = _fitted(algo, method, batch)
    assert np.abs(theta - dense).max() <= 1e-12 * np.abs(dense).max()
    assert theta.tobytes() != dense.tobytes()
    assert np.array_equal(policy, dense_policy)
    assert [len(o) for o in report.objectives] == [len(o) for o in dense_report.objectives]


@pytest.mark.parametrize("keep_bytes", [0, 2**40], ids=["remade", "kept"])
@pytest.mark.parametrize("method", ["mar", "independent"])
@pytest.mark.parametrize("algo", ["lspi", "lstdq"])
def test_fits_chunk_by_chunk_agree_with_one_chunk(algo: str, method: str, keep_bytes: int,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """Six chunks of 256 rows against one chunk: the chunks' sums differ from the whole-batch
    products in the last bits only, so Theta agrees to 1e-12 (relative; seen: a few 1e-15),
    with the same greedy policy, the same number of steps, and the same report: LSPI's
    objectives to 1e-12 relative, LSTD-Q's relative Theta changes to 1e-12 absolute."""
    rng = np.random.default_rng(27)
    batch = random_batch(rng, 1500)
    theta, report, policy = _fitted(algo, method, batch)
    monkeypatch.setattr(lspi, "PSI_CHUNK", 256)
    monkeypatch.setattr(lspi, "PSI_KEEP_BYTES", keep_bytes)
    chunked, chunked_report, chunked_policy = _fitted(algo, method, batch)
    assert np.abs(chunked - theta).max() <= 1e-12 * np.abs(theta).max()
    assert chunked.tobytes() != theta.tobytes()  # really another summation
    assert np.array_equal(chunked_policy, policy)
    assert [len(o) for o in chunked_report.objectives] == [len(o) for o in report.objectives]
    tolerance = {"rtol": 1e-12, "atol": 0.0} if algo == "lspi" else {"rtol": 0.0, "atol": 1e-12}
    np.testing.assert_allclose(np.concatenate(chunked_report.objectives),
                               np.concatenate(report.objectives), **tolerance)


def test_kept_chunks_give_the_whole_batch_residuals(monkeypatch: pytest.MonkeyPatch) -> None:
    """Residuals from kept chunks of a multiple of 64 rows are the whole batch's, bit for bit
    (the data term of a kept Psi does not depend on the chunking)."""
    rng = np.random.default_rng(28)
    batch = random_batch(rng, 1500)
    learner = make_learner("lspi", "mar", F, SIZES, 0.9, lambda1=1e-3)
    theta = rng.normal(size=(F * 3, 3))
    learner.set_parameters(theta)
    whole = PsiRows(learner, batch).squared_residuals(theta)
    monkeypatch.setattr(lspi, "PSI_CHUNK", 256)
    rows = PsiRows(learner, batch)
    assert len(rows.bounds) == 6
    assert rows.squared_residuals(theta) == whole


def test_a_fit_holds_a_chunk_of_psi_not_all_of_it(monkeypatch: pytest.MonkeyPatch) -> None:
    """Memory of a fit on 20000 samples (d = 120, N = 3) with chunks of 1024 rows remade each
    pass: the peak of what it allocates (tracemalloc, which sees numpy's arrays) stays under a
    quarter of one whole Psi (57.6 MB for all three), while the whole-batch formulas held all
    of Psi at once."""
    import tracemalloc

    rng = np.random.default_rng(29)
    features, t = 40, 20000
    legal = np.ones((t, 3, 3), bool)
    batch = Transitions(phi=rng.normal(size=(t, features)), actions=rng.integers(0, 3, (t, 3)),
                        rewards=rng.normal(size=(t, 3)), next_phi=rng.normal(size=(t, features)),
                        terminal=rng.random(t) < 0.1, next_legal=legal)
    monkeypatch.setattr(lspi, "PSI_CHUNK", 1024)
    monkeypatch.setattr(lspi, "PSI_KEEP_BYTES", 0)
    learner = make_learner("lspi", "mar", features, SIZES, 0.9, lambda1=1e-3, lambda2=1e-3,
                           policy_iterations=2, alternations=5)
    tracemalloc.start()
    try:
        learner.fit(batch)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    whole_psi = 3 * t * features * 3 * 8
    assert peak < whole_psi / 4, f"peak {peak / 2**20:.1f} MiB"
    assert np.all(np.isfinite(learner.theta))


def test_relationship_helpers_agree_with_the_objective() -> None:
    rng = np.random.default_rng(25)
    theta = rng.normal(size=(8, 3))
    rel = om.relationship(theta, eps=1e-4)
    inv = np.linalg.inv(rel.omega)
    expected = 0.5 * 0.1 * np.trace(theta @ theta.T) + 0.5 * 0.2 * (
        np.trace(theta @ inv @ theta.T) + 1e-4 * np.trace(inv))
    assert abs(om.regularizer_objective(theta, rel, 0.1, 0.2, 1e-4) - expected) < 1e-10


@pytest.mark.parametrize("method", ["mar", "independent"])
def test_gridworld_lspi_greedy_policy_reaches_the_goal(method: str) -> None:
    """Real learning with the shipped GridWorld config: after 4000 samples the greedy policy
    reaches the goal within 30 steps (optimal: 10; a random policy needs ~530 on average) in
    at least 3 of 4 seeds."""
    cfg = resolve_config("gridworld", "lspi",
                         run={"steps": 4000, "eval_every": 4000, "eval_episodes": 1})
    reached = 0
    for seed in range(4):
        run = run_seed(cfg, method, seed)
        ret, length = evaluate_greedy(run.theta, "gridworld", seed=seed, episodes=3,
                                      max_steps=30, features=_gridworld_features())
        reached += length < 30 and ret > 0.9
    assert reached >= 3


def _gridworld_features():  # noqa: ANN202
    from marl_ros.core.features import make_features

    return make_features("gridworld")


@pytest.mark.parametrize(("domain", "algo", "method"), [
    ("gridworld", "lspi", "mar"), ("gridworld", "lspi", "joint"), ("pst", "lstdq", "independent"),
    ("helicopter", "lspi", "plain")])
def test_compiled_evaluation_gives_the_python_records(domain: str, algo: str, method: str,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """run_seed evaluates LSPI and LSTDQ learners in compiled code (`CompiledEvaluation`): the
    records are the Python evaluation's, bit for bit (MARL_ROS_FAST=0 turns it off)."""
    from marl_ros.experiments.fast_runs import compiled_evaluation

    cfg = resolve_config(domain, algo, None, {"batch_size": 200},
                         {"steps": 600, "eval_every": 200, "eval_episodes": 3, "seeds": 1})
    cfg["eval_max_steps"] = 150
    assert compiled_evaluation(cfg, method, 2) is not None
    fast = run_seed(cfg, method, 2)
    monkeypatch.setenv("MARL_ROS_FAST", "0")
    assert compiled_evaluation(cfg, method, 2) is None
    ref = run_seed(cfg, method, 2)
    bits = [{k: np.asarray(v).tobytes() if isinstance(v, float) else v for k, v in r.items()}
            for r in ref.records]
    assert [{k: np.asarray(v).tobytes() if isinstance(v, float) else v for k, v in r.items()}
            for r in fast.records] == bits
    assert fast.theta.tobytes() == ref.theta.tobytes()
