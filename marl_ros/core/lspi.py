"""The least-squares learners: lspi (Algorithm 3) and lstdq.

- `lspi`: collect `batch_size` samples with the epsilon-greedy policy, then policy iteration on
  them; each policy evaluation minimizes Eq. 8 by alternating the Theta-step (one symmetric
  positive definite linear system, Cholesky) and the Omega-step (Eq. 11) until the objective's
  relative decrease is below `alternation_tol`.
- `lstdq`: the standard LSTD-Q fixed point (Lagoudakis and Parr) with the same regularizer and
  alternation (a non-symmetric system, LU).

The sums over the batch (Psi_i^T Psi_i, Psi_i^T r^i, the squared residuals of Eq. 8; LSTDQ's
A_i and b_i) are accumulated `PSI_CHUNK` rows at a time (`PsiRows`), so a fit's memory beyond the
batch is bounded whatever its size (an offline log of millions of transitions). A batch of at
most `PSI_CHUNK` rows is one chunk: the very products of the whole-batch formulas, bit for bit.
A longer batch adds the chunks' products in order; the sums then differ from whole-batch
products in the last bits only (a few 1e-16 relative on A and b; test_lspi bounds Theta's
relative change by 1e-9 and asks for the same greedy policy).

Sparse features (one-hot, tiles: a chunk of phi and of phi' with at most a quarter of its
entries written) take sparse products: a chunk of Psi_i is a CSR matrix of its nonzero entries
(at most those of phi and phi' per row) and the sums are scipy.sparse products, O(nonzeros)
instead of O(T d^2) for Psi^T Psi. They are other summations than the dense products of the
same rows (the same numbers up to the last bits: test_lspi asks for 1e-14 relative on the sums,
1e-12 on Theta and the same greedy policy), and they are the definition here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
import scipy.sparse
from threadpoolctl import threadpool_limits

from marl_ros.core import omega as om
from marl_ros.core.acting import greedy_values
from marl_ros.core.learner_base import COMMON, Hyper, Learner, learning_rewards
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
        rewards as `learning_rewards` gives them (`rewards`, `reward_scale`)."""
        batch = self.check_batch(batch)
        if self.rewards != "own" or self.reward_scale != 1.0:
            batch = dataclasses.replace(batch, rewards=learning_rewards(
                batch.rewards, self.rewards, self.reward_scale))
        return batch

    def _policy_iteration(self, batch: Transitions, report: FitReport) -> None:
        layout = BatchLayout(batch, self.n_features, self.n_indices, self.n_sub_actions)
        for _ in range(self.policy_iterations):
            old = self._theta
            objectives = self._evaluate_policy(batch, layout)
            report.objectives.append(objectives)
            change = float(np.linalg.norm(self._theta - old)) / max(
                float(np.linalg.norm(self._theta)), 1e-300
            )
            report.theta_changes.append(change)
            if change < self.policy_tol:
                break

    def psi_matrices(self, batch: Transitions) -> list[np.ndarray]:
        """Psi_i (T, d): rows psi_i^t = phi_i(s_t, a_t^i) - gamma phi_i(s'_t, pi_i(s'_t)), the
        second term zero when s'_t is terminal, pi_i greedy in the current theta_i (whole
        matrices: the fits use `PsiRows` chunk by chunk)."""
        psi = PsiRows(self, batch)
        return [psi.psi(i, 0, len(batch)) for i in range(self.n_sub_actions)]

    def _evaluate_policy(self, batch: Transitions, layout: BatchLayout) -> list[float]:
        psi = PsiRows(self, batch, layout)
        t = len(batch)
        scale = 2.0 / (t * t)
        sums = psi.normal_sums()
        grams = [scale * gram for gram, _ in sums]
        rhs = np.stack([scale * b for _, b in sums], axis=1)

        def data_term(theta: np.ndarray) -> float:
            """Eq. 8's squared Bellman residuals over the batch, / T^2."""
            return psi.squared_residuals(theta) / (t * t)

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
        resid = PsiRows(self, batch).squared_residuals(self._theta)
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

    def _evaluate_policy(self, batch: Transitions, layout: BatchLayout) -> list[float]:
        t = len(batch)
        sums = PsiRows(self, batch, layout).lstdq_sums()
        mats = [a_i / t for a_i, _ in sums]
        rhs_m = np.stack([b_i / t for _, b_i in sums], axis=1)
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


PSI_CHUNK = 16384  # rows of Psi_i made at a time (a multiple of 64: see `PsiRows`)
SPARSE_FRACTION = 0.25  # a chunk of phi with at most this fraction of its entries written is sparse
PSI_KEEP_BYTES = 256 * 2**20  # Psi kept between the passes of one evaluation up to this size
SPARSE_PSI_KEEP_BYTES = 512 * 2**20  # sparse Psi (CSR) kept, whatever Psi's dense size, up to this


class BatchLayout:
    """What `PsiRows` needs of a batch that its policy does not change: the chunks' bounds,
    the flat positions of a chunk's entries, and which entries of phi and phi' are written
    (`entries`). Made once per `fit` and shared by its policy evaluations (finding the written
    entries was a third of an evaluation's sums on one-hot GridWorld, and nine tenths of a fit
    of 150,000 transitions when they were found again for every pass). The entries are kept
    whatever the batch's size: two index arrays per written entry, at most a quarter of phi's
    entries (else two aranges), so at most half of phi's own memory."""

    def __init__(self, batch: Transitions, f: int, a: int, n: int) -> None:
        t = len(batch)
        self.batch, self.f = batch, f
        self.bounds = [(s, min(s + PSI_CHUNK, t)) for s in range(0, t, PSI_CHUNK)]
        # flat position of (row r, feature j, index 0) in a chunk; index k is at + k
        rows = min(t, PSI_CHUNK)
        self.at = (f * a) * np.arange(rows)[:, None] + a * np.arange(f)[None, :]
        # Psi kept between the passes of an evaluation up to PSI_KEEP_BYTES
        self.keep = len(self.bounds) == 1 or n * t * f * a * 8 <= PSI_KEEP_BYTES
        self._entries_kept: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}

    def entries(self, name: str, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """Index arrays (rows of the batch, features) of the entries of batch.<name> (phi or
        next_phi) in rows start..stop-1 that are written: those that are not +0.0, row by
        row, or every entry (a (rows, 1) and a (1, f) array) when they are more than a quarter
        of all (dense features)."""
        key = (name, start)
        if key in self._entries_kept:
            return self._entries_kept[key]
        block = getattr(self.batch, name)[start:stop]
        written = (block != 0.0) | np.signbit(block)
        if np.count_nonzero(written) <= SPARSE_FRACTION * block.size:
            rows, features = np.nonzero(written)
            entries = (start + rows, features)
        else:
            entries = (np.arange(start, stop)[:, None], np.arange(self.f)[None, :])
        self._entries_kept[key] = entries
        return entries


class PsiRows:
    """The rows psi_i^t of Eq. 8 for a batch and the greedy policy of a learner's current
    Theta, made `PSI_CHUNK` rows at a time, and the sums over the batch that the fits need,
    chunk after chunk.

    When all of Psi takes at most `PSI_KEEP_BYTES` (always for a single chunk), the chunks are
    kept for the data term of every alternation. Chunks of sparse features are kept in any
    case, as CSR matrices, up to `SPARSE_PSI_KEEP_BYTES` of them. Else memory is a chunk at a
    time: Psi is made once per policy evaluation (for Psi^T Psi and Psi^T r), and the data
    term's residuals come from their two parts, r^i_t - (theta_i(s_t, a^i_t) - gamma
    theta_i(s'_t, pi_i(s'_t))),
    without Psi (the same numbers up to the last bits: products over phi's f entries instead of
    psi's f x A).

    Same bits as the whole-batch formulas wherever the operation order allows: every element
    of Psi comes from the same operations (phi, 0.0 - discount, phi - discount, 0.0), the
    products of one chunk are the whole-batch products for a batch of one chunk, and a residual
    from kept chunks does not depend on the chunking (the matrix-vector product works row by
    row, in groups of rows that a multiple of 64 does not split).

    For sparse features (one-hot, tiles: at most a quarter of the entries not +0.0), Psi is
    written only where phi or phi' has an entry that is not +0.0: elsewhere the whole-row writes
    put +0.0 into zeros and subtract gamma * (+0.0) = +0.0, which leaves every entry as it is,
    -0.0 included. The positions come from the fit's `BatchLayout` (made once per fit)."""

    def __init__(self, learner: LSPI, batch: Transitions, layout: BatchLayout | None = None
                 ) -> None:
        t, f, a, n = len(batch), learner.n_features, learner.n_indices, learner.n_sub_actions
        q_next = (batch.next_phi @ learner.theta.reshape(f, a * n)).reshape(t, a, n)
        self.pi, _ = greedy_values(np.swapaxes(q_next, 1, 2), batch.next_legal)  # (T, N)
        self.discount = np.where(batch.terminal, 0.0, learner.gamma)  # (T,)
        self.batch, self.f, self.a, self.n = batch, f, a, n
        layout = BatchLayout(batch, f, a, n) if layout is None else layout
        self.bounds, self._at, self._entries = layout.bounds, layout.at, layout.entries
        self._kept: dict[tuple[int, int], np.ndarray] | None = {} if layout.keep else None
        self._sparse_kept: dict[tuple[str, int, int], scipy.sparse.csr_matrix] = {}
        self._sparse_bytes = 0  # of the CSR Psi kept beyond a kept (small) batch's

    def phi(self, i: int, start: int, stop: int) -> np.ndarray:
        """phi_i(s_t, a_t^i) for rows start..stop-1, (rows, f * a): phi in the columns of the
        row's index a_t^i, 0.0 elsewhere."""
        out = np.zeros((stop - start) * self.f * self.a)
        rows, features = self._entries("phi", start, stop)
        np.put(out, self._at[rows - start, features] + self.batch.actions[rows, i],
               self.batch.phi[rows, features])
        return out.reshape(stop - start, self.f * self.a)

    def psi(self, i: int, start: int, stop: int) -> np.ndarray:
        """psi_i^t = phi_i(s_t, a_t^i) - gamma phi_i(s'_t, pi_i(s'_t)) for rows start..stop-1
        (the second term 0 at a terminal s'_t), (rows, f * a)."""
        out = self.phi(i, start, stop)
        flat = out.reshape(-1)
        rows, features = self._entries("next_phi", start, stop)
        at = self._at[rows - start, features] + self.pi[rows, i]
        np.put(flat, at, np.take(flat, at) - self.discount[rows] * self.batch.next_phi[rows,
                                                                                     features])
        return out

    def sparse_psi(self, i: int, start: int, stop: int) -> scipy.sparse.csr_matrix | None:
        """Psi_i rows start..stop-1 as a CSR matrix when phi and phi' are sparse there (see the
        module docstring), else None. Its entries are `psi`'s written ones, the same numbers:
        phi at (feature, a^i_t) and -(discount phi') at (feature, pi_i(s'_t)), the two added
        where they meet (phi - discount phi' in `psi`)."""
        key = ("sparse", i, start)
        if key in self._sparse_kept:
            return self._sparse_kept[key]
        if not self._is_sparse(start, stop):
            return None
        rows, features = self._entries("phi", start, stop)
        next_rows, next_features = self._entries("next_phi", start, stop)
        batch, a = self.batch, self.a
        psi = scipy.sparse.csr_matrix(
            (np.concatenate([batch.phi[rows, features],
                             -(self.discount[next_rows] * batch.next_phi[next_rows,
                                                                         next_features])]),
             (np.concatenate([rows, next_rows]) - start,
              np.concatenate([features * a + batch.actions[rows, i],
                              next_features * a + self.pi[next_rows, i]]))),
            shape=(stop - start, self.f * a))
        # kept for the evaluation's other passes (rebuilding it for each was four fifths of a
        # fit of 500,000 one-hot transitions): in memory the nonzeros only
        if self._kept is None:  # a large batch: its CSR chunks count against their own budget
            size = psi.data.nbytes + psi.indices.nbytes + psi.indptr.nbytes
            if self._sparse_bytes + size > SPARSE_PSI_KEEP_BYTES:
                return psi
            self._sparse_bytes += size
        self._sparse_kept[key] = psi
        return psi

    def _sparse_phi(self, i: int, start: int, stop: int) -> scipy.sparse.csr_matrix:
        """phi_i(s_t, a_t^i) rows start..stop-1 as a CSR matrix (phi sparse there)."""
        rows, features = self._entries("phi", start, stop)
        return scipy.sparse.csr_matrix(
            (self.batch.phi[rows, features],
             (rows - start, features * self.a + self.batch.actions[rows, i])),
            shape=(stop - start, self.f * self.a))

    def chunks(self, i: int) -> Iterator[tuple[int, int, np.ndarray]]:
        """(start, stop, Psi_i rows start..stop-1) for the chunks in order (dense rows)."""
        for start, stop in self.bounds:
            yield start, stop, self._dense_chunk(i, start, stop)

    def _dense_chunk(self, i: int, start: int, stop: int) -> np.ndarray:
        """Psi_i rows start..stop-1 (`psi`), kept when the batch's Psi is kept."""
        kept = None if self._kept is None else self._kept.get((i, start))
        if kept is None:
            kept = self.psi(i, start, stop)
            if self._kept is not None:
                self._kept[(i, start)] = kept
        return kept

    def _is_sparse(self, start: int, stop: int) -> bool:
        """Whether phi and phi' are sparse in rows start..stop-1 (`_entries`)."""
        return (self._entries("phi", start, stop)[0].ndim == 1
                and self._entries("next_phi", start, stop)[0].ndim == 1)

    def _chunk_psi(self, i: int) -> Iterator[tuple[int, int, Any, bool]]:
        """(start, stop, Psi_i rows start..stop-1, sparse?) for the chunks in order: CSR where
        the features are sparse (`sparse_psi`), else the dense rows (`chunks`)."""
        for start, stop in self.bounds:
            sparse = self.sparse_psi(i, start, stop)
            if sparse is not None:
                yield start, stop, sparse, True
            else:
                yield start, stop, self._dense_chunk(i, start, stop), False

    def normal_sums(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per sub-action (Psi_i^T Psi_i, Psi_i^T r^i), summed chunk by chunk."""
        out = []
        for i in range(self.n):
            gram = rhs = None
            for start, stop, p, sparse in self._chunk_psi(i):
                part_gram = (p.T @ p).toarray() if sparse else p.T @ p
                part_rhs = p.T @ self.batch.rewards[start:stop, i]
                gram = part_gram if gram is None else gram + part_gram
                rhs = part_rhs if rhs is None else rhs + part_rhs
            out.append((gram, rhs))
        return out

    def lstdq_sums(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per sub-action LSTD-Q's (A_i, b_i) = (Phi_i^T Psi_i, Phi_i^T r^i), chunk by chunk."""
        out = []
        for i in range(self.n):
            a_i = b_i = None
            for start, stop, p, sparse in self._chunk_psi(i):
                if sparse:
                    phi_i = self._sparse_phi(i, start, stop)
                    part_a = (phi_i.T @ p).toarray()
                else:
                    phi_i = self.phi(i, start, stop)
                    part_a = phi_i.T @ p
                part_b = phi_i.T @ self.batch.rewards[start:stop, i]
                a_i = part_a if a_i is None else a_i + part_a
                b_i = part_b if b_i is None else b_i + part_b
            out.append((a_i, b_i))
        return out

    def _residuals(self, theta: np.ndarray, start: int, stop: int) -> np.ndarray:
        """r^i_t - psi_i^t theta_i for rows start..stop-1 and every i, (rows, N), from psi's
        two parts (no Psi): Q of a^i_t in s_t minus the discounted Q of pi_i(s'_t) in s'_t."""
        by_index = theta.reshape(self.f, self.a * self.n)  # row f * A + a: feature f, index a
        rows, subs = np.arange(stop - start)[:, None], np.arange(self.n)[None, :]
        now = (self.batch.phi[start:stop] @ by_index).reshape(-1, self.a, self.n)
        later = (self.batch.next_phi[start:stop] @ by_index).reshape(-1, self.a, self.n)
        now = now[rows, self.batch.actions[start:stop], subs]
        later = self.discount[start:stop, None] * later[rows, self.pi[start:stop], subs]
        return self.batch.rewards[start:stop] - (now - later)

    def squared_residuals(self, theta: np.ndarray) -> float:
        """sum_i sum_t (r^i_t - psi_i^t theta_i)^2 (Eq. 8's data term times T^2): a
        sub-action's residuals made chunk by chunk into one vector, then squared and summed."""
        residuals = np.empty((self.n, len(self.batch)))
        for start, stop in self.bounds:
            if self._kept is None and not self._is_sparse(start, stop):
                residuals[:, start:stop] = self._residuals(theta, start, stop).T
                continue
            for i in range(self.n):
                p = self.sparse_psi(i, start, stop)
                if p is None:
                    p = self._dense_chunk(i, start, stop)
                residuals[i, start:stop] = self.batch.rewards[start:stop, i] - p @ theta[:, i]
        total = 0.0
        for residual in residuals:
            total += float(np.sum(residual ** 2))
        return total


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
