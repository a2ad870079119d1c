"""The least-squares learners: lspi (Algorithm 3) and lstdq.

- `lspi`: collect `batch_size` samples with the epsilon-greedy policy, then policy iteration on
  them; each policy evaluation minimizes Eq. 8 by alternating the Theta-step (one symmetric
  positive definite linear system, Cholesky) and the Omega-step (Eq. 11) until the objective's
  relative decrease is below `alternation_tol`.
- `lstdq`: the standard LSTD-Q fixed point (Lagoudakis and Parr) with the same regularizer and
  alternation (a non-symmetric system, LU).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
from threadpoolctl import threadpool_limits

from marl_ros.core import omega as om
from marl_ros.core.acting import greedy_values
from marl_ros.core.learner_base import COMMON, Hyper, Learner
from marl_ros.core.transitions import Transition, Transitions

LS_PARAMS = (
    Hyper("batch_size", int, 1000, "samples collected between policy iterations", 1),
    Hyper("keep_samples", bool, False, "keep all samples (True) or only the latest batch"),
    Hyper("policy_iterations", int, 10, "cap on policy iterations per batch", 1),
    Hyper("policy_tol", float, 1e-4, "stop policy iteration when ||dTheta||/||Theta|| < this",
          0.0),
    Hyper("alternations", int, 50, "cap on Theta-step / Omega-step alternations", 1),
    Hyper("alternation_tol", float, 1e-7, "stop alternating at this relative decrease", 0.0),
)


@dataclass
class FitReport:
    """What one `fit` of LSPI/LSTDQ did: per policy iteration, the objective after every half
    step of the alternation (Eq. 8; for lstdq the relative Theta change), and Theta's change."""

    objectives: list[list[float]] = field(default_factory=list)
    theta_changes: list[float] = field(default_factory=list)


class LSPI(Learner):
    """LSPI with relationship regularization (Algorithm 3): Eq. 8 by alternating Theta-steps
    (Cholesky) and Omega-steps (Eq. 11). Online, `update` collects samples and runs `fit` every
    `batch_size` of them."""

    algo = "lspi"
    PARAMS = COMMON + LS_PARAMS

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._check_lambda1(self.lambda1)
        self._buffer = _Buffer(self.n_features, self.n_sub_actions, self.n_indices)
        self.n_fits = 0
        self.last_report = FitReport()

    def _check_lambda1(self, lambda1: float) -> None:
        if lambda1 <= 0.0:
            raise ValueError(
                f"parameter 'lambda1' must be > 0 for {self.algo} (it keeps the Theta-step "
                f"system positive definite), got {lambda1!r}"
            )

    def checked_hyper(self, name: str, value: Any) -> Any:
        """`Learner.checked_hyper`, and lambda1 > 0 (see `__init__`)."""
        value = super().checked_hyper(name, value)
        if name == "lambda1":
            self._check_lambda1(value)
        return value

    # ----- online: collect, then fit --------------------------------------------------------------

    def update(self, transition: Transition) -> None:
        """Store the sample; every `batch_size` samples, `fit` on the stored ones."""
        self._buffer.add(transition)
        self.n_updates += 1
        if self.n_updates % self.batch_size == 0:
            self.fit(self._buffer.transitions())
            if not self.keep_samples:
                self._buffer.clear()

    # ----- batch ---------------------------------------------------------------------------------

    def fit(self, batch: Transitions) -> LSPI:
        """Policy iteration on the batch: evaluate the greedy policy of the current Theta by
        minimizing Eq. 8 (alternating Theta- and Omega-steps), make the policy greedy in the new
        Theta, repeat until Theta changes by less than `policy_tol` (relative) or
        `policy_iterations` times. `last_report` records the objectives."""
        batch = self.learning_batch(batch)
        report = FitReport()
        with threadpool_limits(1, user_api="blas"):  # small systems: threads only contend
            self._policy_iteration(batch, report)
        self.last_report = report
        self.n_fits += 1
        return self

    def learning_batch(self, batch: Transitions) -> Transitions:
        """The batch as the least-squares fits learn from it: checked (`check_batch`), the
        rewards multiplied by `reward_scale`."""
        batch = self.check_batch(batch)
        if self.reward_scale != 1.0:
            batch = dataclasses.replace(batch, rewards=batch.rewards * self.reward_scale)
        return batch

    def _policy_iteration(self, batch: Transitions, report: FitReport) -> None:
        for _ in range(self.policy_iterations):
            old = self._theta
            objectives = self._evaluate_policy(batch)
            report.objectives.append(objectives)
            change = float(np.linalg.norm(self._theta - old)) / max(
                float(np.linalg.norm(self._theta)), 1e-300
            )
            report.theta_changes.append(change)
            if change < self.policy_tol:
                break

    def psi_matrices(self, batch: Transitions) -> list[np.ndarray]:
        """Psi_i (T, d): rows psi_i^t = phi_i(s_t, a_t^i) - gamma phi_i(s'_t, pi_i(s'_t)), the
        second term zero when s'_t is terminal, pi_i greedy in the current theta_i."""
        t, f, a, n = len(batch), self.n_features, self.n_indices, self.n_sub_actions
        q_next = (batch.next_phi @ self._theta.reshape(f, a * n)).reshape(t, a, n)
        pi, _ = greedy_values(np.swapaxes(q_next, 1, 2), batch.next_legal)  # (T, N)
        discount = np.where(batch.terminal, 0.0, self.gamma)[:, None] * batch.next_phi
        rows = np.arange(t)
        out = []
        for i in range(n):
            psi = np.zeros((t, f, a))
            psi[rows, :, batch.actions[:, i]] = batch.phi
            psi[rows, :, pi[:, i]] -= discount
            out.append(psi.reshape(t, f * a))
        return out

    def _evaluate_policy(self, batch: Transitions) -> list[float]:
        psis = self.psi_matrices(batch)
        t = len(batch)
        scale = 2.0 / (t * t)
        grams = [scale * (p.T @ p) for p in psis]
        rhs = np.stack([scale * (p.T @ batch.rewards[:, i]) for i, p in enumerate(psis)], axis=1)

        def data_term(theta: np.ndarray) -> float:
            """Eq. 8's squared Bellman residuals over the batch, / T^2."""
            resid = sum(
                float(np.sum((batch.rewards[:, i] - p @ theta[:, i]) ** 2))
                for i, p in enumerate(psis)
            )
            return resid / (t * t)

        def objective(data: float) -> float:
            """Eq. 8: the data term plus the regularizer at the current Theta and Omega."""
            return data + om.regularizer_objective(
                self._theta, self._rel, self.lambda1, self.lambda2_eff, self.omega_eps
            )

        objectives = [objective(data_term(self._theta))]
        for _ in range(self.alternations):
            self._theta = solve_theta_step(
                grams, rhs, self._rel.omega_inv, self.lambda1, self.lambda2_eff,
                decoupled=self._decoupled(), keep=self._keep,
            )
            data = data_term(self._theta)
            objectives.append(objective(data))
            if self.method != "mar":
                break  # Omega fixed: one Theta-step is the exact minimizer
            self._update_omega()
            objectives.append(objective(data))  # Theta, so the data term, is unchanged
            before, after = objectives[-3], objectives[-1]
            if before - after <= self.alternation_tol * abs(before):
                break
        return objectives

    def _update_omega(self) -> None:
        """Omega-step (Eq. 11) from the current Theta, for method 'mar' only."""
        if self.method == "mar":
            self._rel = om.relationship_unchecked(self._theta, self.omega_eps, self.omega_floor)
            self.n_omega_updates += 1

    def _decoupled(self) -> bool:
        return self.lambda2_eff == 0.0 or self.method == "independent"

    def objective(self, batch: Transitions) -> float:
        """Eq. 8 (with the eps smoothing of `marl_ros.core.omega`) at the current Theta and Omega,
        for the greedy policy of the current Theta."""
        batch = self.learning_batch(batch)
        t = len(batch)
        resid = sum(
            float(np.sum((batch.rewards[:, i] - p @ self._theta[:, i]) ** 2))
            for i, p in enumerate(self.psi_matrices(batch))
        )
        return resid / (t * t) + om.regularizer_objective(
            self._theta, self._rel, self.lambda1, self.lambda2_eff, self.omega_eps
        )

    # ----- checkpoints ----------------------------------------------------------------------------

    def state_dict(self) -> dict[str, np.ndarray]:
        """`Learner.state_dict`, the fit count and the stored samples."""
        state = super().state_dict()
        state["n_fits"] = np.array(self.n_fits)
        for key, value in self._buffer.arrays().items():
            state[f"buffer_{key}"] = value
        return state

    def _after_load(self, state: dict[str, np.ndarray]) -> None:
        self.n_fits = int(state["n_fits"])
        self._buffer.load({k[len("buffer_"):]: v for k, v in state.items()
                           if k.startswith("buffer_")})


class LSTDQ(LSPI):
    """LSPI's standard LSTD-Q fixed point with the same regularizer and alternation:
    [blockdiag_i(A_i / T) + lambda1 I + lambda2 (Omega^-1 (x) I_d)] vec(Theta) = vec_i(b_i / T),
    A_i = Phi_i^T (Phi_i - gamma Phi'_i), b_i = Phi_i^T r^i (LU solve: A_i is not symmetric).
    The alternation stops when Theta changes by less than `alternation_tol` (relative)."""

    algo = "lstdq"

    def _evaluate_policy(self, batch: Transitions) -> list[float]:
        psis = self.psi_matrices(batch)
        t, f, a = len(batch), self.n_features, self.n_indices
        rows = np.arange(t)
        mats, rhs = [], []
        for i, psi in enumerate(psis):
            phi_i = np.zeros((t, f, a))
            phi_i[rows, :, batch.actions[:, i]] = batch.phi
            phi_i = phi_i.reshape(t, f * a)
            mats.append(phi_i.T @ psi / t)
            rhs.append(phi_i.T @ batch.rewards[:, i] / t)
        rhs_m = np.stack(rhs, axis=1)
        changes = []
        for _ in range(self.alternations):
            old = self._theta
            self._theta = solve_theta_step(
                mats, rhs_m, self._rel.omega_inv, self.lambda1, self.lambda2_eff,
                decoupled=self._decoupled(), symmetric=False, keep=self._keep,
            )
            if self.method != "mar":
                break
            self._update_omega()
            change = float(np.linalg.norm(self._theta - old)) / max(
                float(np.linalg.norm(self._theta)), 1e-300
            )
            changes.append(change)
            if change < self.alternation_tol:
                break
        return changes


def solve_theta_step(
    blocks: list[np.ndarray],
    rhs: np.ndarray,
    omega_inv: np.ndarray,
    lambda1: float,
    lambda2: float,
    decoupled: bool = False,
    symmetric: bool = True,
    keep: np.ndarray | None = None,
) -> np.ndarray:
    """Solve [blockdiag_i(blocks_i) + lambda1 I + lambda2 (Omega^-1 (x) I_d)] vec(Theta) =
    vec(rhs) for the d x N Theta (vec stacks the columns). Symmetric positive definite systems
    (LSPI, Eq. 8's Theta-step) by Cholesky (scipy.linalg.cho_factor), others by LU. `decoupled`:
    Omega^-1 is diagonal in effect (lambda2 = 0 or Omega = I/N), so N separate d x d systems.
    `keep` (d x N, optional): entries that are parameters; the others (padding) are fixed at 0,
    i.e. their rows and columns are removed from the system."""
    d, n = rhs.shape
    if decoupled:
        out = np.zeros((d, n))
        for i, block in enumerate(blocks):
            k = block + (lambda1 + lambda2 * omega_inv[i, i]) * np.eye(d)
            if keep is None:
                out[:, i] = _solve(k, rhs[:, i], symmetric)
            else:
                rows = keep[:, i] > 0
                out[rows, i] = _solve(k[np.ix_(rows, rows)], rhs[rows, i], symmetric)
        return out
    k = np.kron(lambda2 * omega_inv, np.eye(d))
    for i, block in enumerate(blocks):
        k[i * d:(i + 1) * d, i * d:(i + 1) * d] += block
    k.flat[:: d * n + 1] += lambda1
    b = rhs.T.reshape(-1)
    if keep is None:
        return _solve(k, b, symmetric).reshape(n, d).T
    rows = keep.T.reshape(-1) > 0
    vec = np.zeros(d * n)
    vec[rows] = _solve(k[np.ix_(rows, rows)], b[rows], symmetric)
    return vec.reshape(n, d).T


def _solve(k: np.ndarray, b: np.ndarray, symmetric: bool) -> np.ndarray:
    if symmetric:
        return scipy.linalg.cho_solve(scipy.linalg.cho_factor(k, lower=True), b)
    return scipy.linalg.lu_solve(scipy.linalg.lu_factor(k), b)


class _Buffer:
    """Preallocated, growing sample store of LSPI/LSTDQ (part of the checkpoint)."""

    def __init__(self, f: int, n: int, a: int) -> None:
        self.f, self.n, self.a = f, n, a
        self.size = 0
        self._alloc(256)

    def _alloc(self, cap: int) -> None:
        f, n, a = self.f, self.n, self.a
        old = self.arrays() if hasattr(self, "phi") else None
        self.phi = np.zeros((cap, f))
        self.actions = np.zeros((cap, n), np.intp)
        self.rewards = np.zeros((cap, n))
        self.next_phi = np.zeros((cap, f))
        self.terminal = np.zeros(cap, bool)
        self.next_legal = np.zeros((cap, n, a), bool)
        if old is not None:
            for key, value in old.items():
                getattr(self, key)[: len(value)] = value

    def add(self, tr: Transition) -> None:
        """Store one sample (doubling the arrays when full)."""
        if self.size == self.phi.shape[0]:
            self._alloc(2 * self.size)
        k = self.size
        self.phi[k] = tr.phi
        self.actions[k] = tr.actions
        self.rewards[k] = tr.rewards
        self.next_phi[k] = tr.next_phi
        self.terminal[k] = tr.terminal
        self.next_legal[k] = tr.next_legal
        self.size += 1

    def clear(self) -> None:
        """Forget the samples (the arrays stay allocated)."""
        self.size = 0

    def arrays(self) -> dict[str, np.ndarray]:
        """Copies of the stored samples by field (for the checkpoint)."""
        k = self.size
        return {
            "phi": self.phi[:k].copy(), "actions": self.actions[:k].copy(),
            "rewards": self.rewards[:k].copy(), "next_phi": self.next_phi[:k].copy(),
            "terminal": self.terminal[:k].copy(), "next_legal": self.next_legal[:k].copy(),
        }

    def transitions(self) -> Transitions:
        """The stored samples as a batch (views, no copy)."""
        k = self.size
        return Transitions(
            self.phi[:k], self.actions[:k], self.rewards[:k], self.next_phi[:k],
            self.terminal[:k], self.next_legal[:k],
        )

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        """Replace the samples by those of a checkpoint (ValueError on a wrong shape)."""
        k = int(np.asarray(arrays["phi"]).shape[0])
        self.size = 0
        self._alloc(max(256, k))
        for key in ("phi", "actions", "rewards", "next_phi", "terminal", "next_legal"):
            value = np.asarray(arrays[key])
            target = getattr(self, key)
            if value.shape[1:] != target.shape[1:] or value.shape[0] != k:
                raise ValueError(f"checkpoint buffer '{key}' has the wrong shape {value.shape}")
            target[:k] = value
        self.size = k
