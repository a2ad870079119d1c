"""The sparse numerics of the compiled TD learners (a run's `numerics: sparse`): the learner of
`gtd`, with its draws, its step sizes and its order of events, but its products over the
features that are not 0 and its regularizer step applied lazily. Theta stays within a documented
tolerance of the exact path, not its bits (`test_fast_sparse.py`: 1e-12 relative, and the same
actions and returns, on the tested runs).

Why: on the helicopter's tiles 25 of F = 865 features are active, on PST's pairs 34 of 430. The
exact path's products run over all of Theta (d x N, d = F A) at every step, because they must
be numpy's own BLAS calls to give numpy's bits (`gtd`): Q(s', .) and Q(s, .) (two gemv), the
regularizer step Theta R of Eq. 10 and, for mar, the Gram Theta^T Theta of Eq. 11. Here each of
them costs what the active features cost:

- Theta = B M: `GTDState.theta` holds B (d x N) and `SparseState.mix` holds M (N x N). The
  regularizer step Theta <- Theta R becomes M <- M R (N^3 flops instead of d N^2); the TD part
  Theta[r, i] += s becomes B[r, :] += s M^-1[i, :] (N flops per entry).
- Q(s, .) = (phi_active B_active) M, over the active features only.
- Eq. 11's Gram: Theta^T Theta = M^T (B^T B) M, with B^T B kept up to date row by row;
  its eigenpairs by Jacobi rotations (`eigh_jacobi`) instead of LAPACK's dsyev, whose
  call costs more than the work for N <= 4.
- Folding (`fold`): B <- B M, M <- I and B^T B recomputed from B, every `GTDParams.fold_every`
  updates and whenever M grows ill-conditioned (||M||_1 ||M^-1||_1 > FOLD_CONDITION), so that
  no rounding builds up for long; also before anything reads Theta (the end of a run, the
  scaled fallback of Eq. 11, the tests' planted perturbation).

A learner with padding indices (`gtd.sparse_problem`) runs exact: Theta R must keep its padding
entries at 0, which B M does not; so do features with more than `ACTIVE_FRACTION` of their
entries active in the run's first state (`worthwhile`), where BLAS's dense products are faster.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from marl_ros.core.fast import cache  # noqa: F401  (before the first cached function)
from marl_ros.core.fast.gtd import (
    CONSTANT,
    OMEGA_UPDATES,
    UPDATES,
    GTDParams,
    GTDState,
    _inlined,
    _plant,
    _td_errors,
    _update_omega_scaled,
    choose,
    nonzeros,
    omega_from_eigen,
    refresh_step,
    scheduled_alpha,
    td_steps,
)

#: the largest fraction of active features the sparse numerics run with (else exact): with
#: the helicopter's dense RBFs (all 109 active) a mar step was 4x slower than the exact one's
#: BLAS products, with PST's default features (13 of 58) 1.2x; tiles (25 of 865) and pairs
#: (34 of 430) 1.2-2.3x faster
ACTIVE_FRACTION = 0.1

#: fold when ||M||_1 ||M^-1||_1 exceeds this: the TD part's error in Theta is at most about this
#: many roundings of the step
FOLD_CONDITION = 2.0


class SparseState(NamedTuple):
    """Theta = B M + E: M, its inverse, B^T B, this update's TD part E (rows listed), the updates
    since the last fold, work arrays."""

    mix: np.ndarray  # (N, N): M
    mix_inv: np.ndarray  # (N, N): M^-1
    base_gram: np.ndarray  # (N, N): B^T B
    since_fold: np.ndarray  # int64 (1,)
    fresh: np.ndarray  # (d, N): E, nonzero only in the rows of `fresh_rows`
    fresh_rows: np.ndarray  # int64 (d,): E's rows, the first `fresh_count[0]`
    fresh_count: np.ndarray  # int64 (1,)
    fresh_mark: np.ndarray  # bool (d,): the row is in `fresh_rows`
    qb: np.ndarray  # (A * N,): phi_active B_active, index a * N + i
    product: np.ndarray  # (N, N)
    augmented: np.ndarray  # (N, 2 N): Gauss-Jordan's [M | I]
    old_row: np.ndarray  # (N,)
    new_row: np.ndarray  # (N,)
    eigen: np.ndarray  # (N, 2 N + 3): Jacobi's matrix, its rotations and three vectors


def worthwhile(phi: np.ndarray) -> bool:
    """Whether features like `phi` (a state's) are sparse enough for the sparse numerics."""
    return np.count_nonzero(phi) <= ACTIVE_FRACTION * phi.shape[0]


def make_sparse(params: GTDParams, state: GTDState) -> SparseState:
    """The sparse state of a packed learner: M = I and E = 0, so B is its Theta."""
    n, a = params.n, params.a
    theta = state.theta
    d = theta.shape[0]
    return SparseState(np.eye(n), np.eye(n), theta.T @ theta, np.zeros(1, np.int64),
                       np.zeros((d, n)), np.zeros(d, np.int64), np.zeros(1, np.int64),
                       np.zeros(d, np.bool_), np.zeros(a * n), np.zeros((n, n)),
                       np.zeros((n, 2 * n)), np.zeros(n), np.zeros(n),
                       np.zeros((n, 2 * n + 3)))


@njit(cache=True)
def sparse_q(n, a, scalar_mix, base, mix, fresh, fresh_mark, phi, active, qb, q):
    """Q(s, .) = (phi_active B_active) M + phi_active E_active into `q` (index a * N + i) over
    phi's nonzero entries, which go into `active`; returns their count. `scalar_mix`: M is a
    multiple of I."""
    count = nonzeros(phi, active)
    qb[:] = 0.0
    for j in range(count):
        k = active[j]
        x = phi[k]
        first = k * a
        for index in range(a):
            row = first + index
            for col in range(n):
                qb[index * n + col] += x * base[row, col]
    for index in range(a):
        for i in range(n):
            if scalar_mix:
                q[index * n + i] = qb[index * n + i] * mix[i, i]
            else:
                total = 0.0
                for col in range(n):
                    total += qb[index * n + col] * mix[col, i]
                q[index * n + i] = total
    for j in range(count):
        k = active[j]
        first = k * a
        for index in range(a):
            if fresh_mark[first + index]:
                for i in range(n):
                    q[index * n + i] += phi[k] * fresh[first + index, i]
    return count


@_inlined
def act(p, st, sp, w, phi, legal, epsilon, rng, actions):
    """`gtd.act` with Q over the active features: the same N (A + 1) uniforms, epsilon-greedy."""
    sparse_q(p.n, p.a, p.scalar_step, st.theta, sp.mix, sp.fresh, sp.fresh_mark, phi,
             w.next_active, sp.qb, w.q)
    for k in range(w.u.shape[0]):
        w.u[k] = rng.random()
    choose(w.q, legal, epsilon, w.u, p.n, p.a, actions)


@_inlined
def step_size(p, st, phi, active, count):
    """`gtd.step_size` with the norm of phi summed over its nonzero entries (in their order)."""
    if p.step_size == CONSTANT:
        return p.alpha
    norm = 0.0
    for j in range(count):
        x = phi[active[j]]
        norm += abs(x) if p.l1_norm else x * x
    return scheduled_alpha(p, st, norm)


@njit(cache=True)
def invert(matrix, out, augmented):
    """out = matrix^-1 (N x N) by Gauss-Jordan elimination with partial pivoting; False (out
    undefined) when a pivot is 0 or not finite: a singular or non-finite matrix."""
    n = matrix.shape[0]
    for i in range(n):
        for j in range(n):
            augmented[i, j] = matrix[i, j]
            augmented[i, n + j] = 1.0 if i == j else 0.0
    for col in range(n):
        pivot = col
        for i in range(col + 1, n):
            if abs(augmented[i, col]) > abs(augmented[pivot, col]):
                pivot = i
        if pivot != col:
            for j in range(2 * n):
                augmented[col, j], augmented[pivot, j] = augmented[pivot, j], augmented[col, j]
        if augmented[col, col] == 0.0 or not math.isfinite(augmented[col, col]):
            return False
        scale = 1.0 / augmented[col, col]
        for j in range(2 * n):
            augmented[col, j] *= scale
        for i in range(n):
            if i != col:
                factor = augmented[i, col]
                if factor != 0.0:
                    for j in range(2 * n):
                        augmented[i, j] -= factor * augmented[col, j]
    for i in range(n):
        for j in range(n):
            out[i, j] = augmented[i, n + j]
    return True


#: Jacobi sweeps before `eigh_jacobi` gives up (it converges in 3-6 for N <= 6)
JACOBI_SWEEPS = 50


@njit(cache=True)
def _rotate(a, row1, col1, row2, col2, s, tau):
    """One entry pair of a Jacobi rotation: a[row1, col1] and a[row2, col2]."""
    g, h = a[row1, col1], a[row2, col2]
    a[row1, col1] = g - s * (h + g * tau)
    a[row2, col2] = h + s * (g - h * tau)


@njit(cache=True)
def eigh_jacobi(matrix, values, vectors, work):
    """The eigendecomposition of a symmetric N x N `matrix` by cyclic Jacobi rotations (Press
    et al., Numerical Recipes, `jacobi`): eigenvalues ascending into `values`, eigenvectors
    column-major into `vectors` (N * N, as `native.syev` gives them); returns 0, or 1 when
    an entry is not finite or the sweeps did not converge (as LAPACK's info). `work`: (N,
    2 N + 3), columns 0..N-1 the matrix, N..2N-1 the rotations. Why not LAPACK's dsyev, which
    the exact numerics call: for N = 3 a call costs 1-2 us, a tenth to a fifth of a whole mar
    step on the helicopter's tiles, this 0.7 us (`bench/eigen.py`; 3x faster at N = 2, about
    as fast at N = 6). Its eigenpairs agree with dsyev's to rounding (both are backward
    stable), and Omega = V diag(w) V^T does not depend on the order or signs of the
    eigenvectors."""
    n = matrix.shape[0]
    diag, total, change = 2 * n, 2 * n + 1, 2 * n + 2
    for i in range(n):
        for j in range(n):
            x = matrix[i, j]
            if not math.isfinite(x):
                return 1
            work[i, j] = x
            work[i, n + j] = 1.0 if i == j else 0.0
        work[i, diag] = x = work[i, i]
        work[i, total] = x
        work[i, change] = 0.0
    converged = False
    for sweep in range(JACOBI_SWEEPS):
        off = 0.0
        for p in range(n - 1):
            for q in range(p + 1, n):
                off += abs(work[p, q])
        if off == 0.0:
            converged = True
            break
        threshold = 0.2 * off / (n * n) if sweep < 3 else 0.0
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = work[p, q]
                g = 100.0 * abs(apq)
                dp, dq = work[p, diag], work[q, diag]
                if sweep > 3 and abs(dp) + g == abs(dp) and abs(dq) + g == abs(dq):
                    work[p, q] = 0.0  # below the diagonal's rounding
                elif abs(apq) > threshold:
                    h = dq - dp
                    if abs(h) + g == abs(h):
                        t = apq / h
                    else:
                        theta = 0.5 * h / apq
                        t = 1.0 / (abs(theta) + math.sqrt(1.0 + theta * theta))
                        if theta < 0.0:
                            t = -t
                    c = 1.0 / math.sqrt(1.0 + t * t)
                    s = t * c
                    tau = s / (1.0 + c)
                    h = t * apq
                    work[p, change] -= h
                    work[q, change] += h
                    work[p, diag] = dp - h
                    work[q, diag] = dq + h
                    work[p, q] = 0.0
                    for j in range(p):
                        _rotate(work, j, p, j, q, s, tau)
                    for j in range(p + 1, q):
                        _rotate(work, p, j, j, q, s, tau)
                    for j in range(q + 1, n):
                        _rotate(work, p, j, q, j, s, tau)
                    for j in range(n):
                        _rotate(work, j, n + p, j, n + q, s, tau)
        for p in range(n):
            work[p, total] += work[p, change]
            work[p, diag] = work[p, total]
            work[p, change] = 0.0
    if not converged:
        return 1
    for k in range(n):  # ascending, by selection (N is small)
        low = k
        for j in range(k + 1, n):
            if work[j, diag] < work[low, diag]:
                low = j
        values[k] = work[low, diag]
        work[low, diag] = work[k, diag]
        for i in range(n):
            vectors[k * n + i] = work[i, n + low]
            work[i, n + low] = work[i, n + k]
    return 0


@njit(cache=True)
def _norm1(m):
    """The largest column sum of |m|."""
    n = m.shape[0]
    top = 0.0
    for j in range(n):
        total = 0.0
        for i in range(n):
            total += abs(m[i, j])
        if total > top:
            top = total
    return top


@njit(cache=True)
def _gram_row_change(gram, old, new):
    """B^T B after one of B's rows went from `old` to `new`."""
    n = gram.shape[0]
    for r in range(n):
        for c in range(n):
            gram[r, c] += new[r] * new[c] - old[r] * old[c]


@njit(cache=True)
def absorb(base, sp, learns_omega):
    """E into B: B <- B + E M^-1 (so B M + E stays Theta), E <- 0."""
    n = base.shape[1]
    old, new, fresh, mix_inv = sp.old_row, sp.new_row, sp.fresh, sp.mix_inv
    for t in range(sp.fresh_count[0]):
        row = sp.fresh_rows[t]
        for c in range(n):
            total = 0.0
            for col in range(n):
                total += fresh[row, col] * mix_inv[col, c]
            old[c] = base[row, c]
            new[c] = old[c] + total
        for c in range(n):
            base[row, c] = new[c]
            fresh[row, c] = 0.0
        sp.fresh_mark[row] = False
        if learns_omega:
            _gram_row_change(sp.base_gram, old, new)
    sp.fresh_count[0] = 0


@njit(cache=True)
def fold(base, sp, learns_omega):
    """B <- B M + E, M <- I, E <- 0 and, for a learner of Omega, B^T B recomputed: Theta's
    entries in B itself again (a row of B that is 0 gets E's entries exactly)."""
    n = base.shape[1]
    mix, row = sp.mix, sp.new_row
    identity = True
    for i in range(n):
        for j in range(n):
            identity = identity and mix[i, j] == (1.0 if i == j else 0.0)
    if not identity:
        for r in range(base.shape[0]):
            for i in range(n):
                total = 0.0
                for col in range(n):
                    total += base[r, col] * mix[col, i]
                row[i] = total
            for i in range(n):
                base[r, i] = row[i]
        for i in range(n):
            for j in range(n):
                mix[i, j] = 1.0 if i == j else 0.0
                sp.mix_inv[i, j] = mix[i, j]
    for t in range(sp.fresh_count[0]):
        r = sp.fresh_rows[t]
        for i in range(n):
            base[r, i] += sp.fresh[r, i]
            sp.fresh[r, i] = 0.0
        sp.fresh_mark[r] = False
    sp.fresh_count[0] = 0
    if learns_omega:
        gram = sp.base_gram
        gram[:, :] = 0.0
        for r in range(base.shape[0]):
            for i in range(n):
                x = base[r, i]
                if x != 0.0:
                    for j in range(n):
                        gram[i, j] += x * base[r, j]
    sp.since_fold[0] = 0


@_inlined
def regularize(p, st, sp):
    """Eq. 10's Theta <- Theta R as M <- M R (a scalar or the N x N step matrix)."""
    mix, mix_inv = sp.mix, sp.mix_inv
    n = p.n
    if p.scalar_step:
        scalar = st.step_scalar[0]
        if scalar != 1.0:
            for i in range(n):
                mix[i, i] *= scalar
            if scalar != 0.0 and math.isfinite(scalar):
                for i in range(n):
                    mix_inv[i, i] /= scalar
            else:  # no inverse (a step factor of 0, or a diverged one): Theta into B now
                fold(st.theta, sp, p.learns_omega)
        return
    absorb(st.theta, sp, p.learns_omega)  # (B M + E) R = (B + E M^-1) (M R)
    step, product = st.step_matrix, sp.product
    for i in range(n):
        for j in range(n):
            total = 0.0
            for k in range(n):
                total += mix[i, k] * step[k, j]
            product[i, j] = total
    mix[:, :] = product
    # singular or non-finite M (a step factor of 0, a diverged run) has no inverse: fold
    if not invert(mix, mix_inv, sp.augmented) or \
            not _norm1(mix) * _norm1(mix_inv) <= FOLD_CONDITION:
        fold(st.theta, sp, p.learns_omega)


@_inlined
def add_to_column(p, st, sp, index, i, step, x, active, count):
    """Theta[:, index, i] += step * x over x's nonzero entries `active[:count]`. A scalar step
    (M = c I) adds step x_k / c to B (and the change to B^T B for a learner of Omega); a matrix
    step adds to E, which the next regularizer step or fold moves into B: until then the
    entries the TD part reached hold exactly what the exact path holds where B's row is 0 (the
    other columns stay 0, as ties between Q values need)."""
    n, a = p.n, p.a
    base, old = st.theta, sp.old_row
    for j in range(count):
        k = active[j]
        row = k * a + index
        amount = step * x[k]
        if not p.scalar_step:
            sp.fresh[row, i] += amount
            if not sp.fresh_mark[row]:
                sp.fresh_mark[row] = True
                sp.fresh_rows[sp.fresh_count[0]] = row
                sp.fresh_count[0] += 1
            continue
        if p.learns_omega:
            for col in range(n):
                old[col] = base[row, col]
        base[row, i] += amount * sp.mix_inv[i, i]
        if p.learns_omega:
            _gram_row_change(sp.base_gram, old, base[row])


@_inlined
def update_omega(p, st, sp, w):
    """Eq. 11 from Theta^T Theta = M^T (B^T B) M (its eigenpairs by `eigh_jacobi`); the scaled
    fallback on Theta itself."""
    n = p.n
    mix, gram, product = sp.mix, sp.base_gram, sp.product
    for i in range(n):  # product = (B^T B) M
        for j in range(n):
            total = 0.0
            for k in range(n):
                total += gram[i, k] * mix[k, j]
            product[i, j] = total
    for i in range(n):  # w.gram = M^T product, symmetric by construction
        for j in range(i, n):
            total = 0.0
            for k in range(n):
                total += mix[k, i] * product[k, j]
            w.gram[i, j] = total
            w.gram[j, i] = total
    for t in range(sp.fresh_count[0]):  # + T^T E + E^T T + E^T E, T = B M, over E's rows
        row = sp.fresh_rows[t]
        for i in range(n):
            total = 0.0
            for k in range(n):
                total += st.theta[row, k] * mix[k, i]
            sp.new_row[i] = total
        e, t_row = sp.fresh[row], sp.new_row
        # [i, j] gets t_i e_j + e_i t_j + e_i e_j: only row and column j of an e_j that is
        # not 0 change (a TD part fills one or two of a row's N entries)
        for j in range(n):
            if e[j] == 0.0:
                continue
            for i in range(n):
                if i > j and e[i] != 0.0:  # both not 0: the pair is added from column i
                    continue
                change = t_row[i] * e[j] + e[i] * t_row[j] + e[i] * e[j]
                w.gram[i, j] += change
                if i != j:
                    w.gram[j, i] += change
    info = eigh_jacobi(w.gram, w.eig_values, w.eig_vectors, sp.eigen)
    if not omega_from_eigen(p, st, w, info):
        fold(st.theta, sp, True)
        _update_omega_scaled(p, st, w)
    st.counters[OMEGA_UPDATES] += 1


@_inlined
def _secondary_terms(p, st, sp, w, phi, actions, next_phi, terminal, alpha, count):
    """`gtd._secondary_terms` (Greedy-GQ): w (not regularized, kept as it is) and the
    correction of Theta at s' over the active features."""
    n, a = p.n, p.a
    beta = p.beta if p.step_size == CONSTANT else p.beta * (alpha / p.alpha)
    secondary = st.secondary
    next_count = 0 if terminal else nonzeros(next_phi, w.next_active)
    for i in range(n):
        w_phi = 0.0  # w_i . phi at a_i
        for j in range(count):
            k = w.active[j]
            w_phi += phi[k] * secondary[k * a + actions[i], i]
        step = beta * (w.delta[i] - w_phi)
        for j in range(count):
            k = w.active[j]
            secondary[k * a + actions[i], i] += step * phi[k]
        if not terminal:
            correction = -(alpha * p.gamma * w_phi)
            add_to_column(p, st, sp, w.greedy[i], i, correction, next_phi, w.next_active,
                          next_count)


@_inlined
def update(p, st, sp, w, phi, actions, rewards, next_phi, next_actions, legal, terminal):
    """`gtd.update` in the sparse numerics; Q(s', .) must be in `w.q` unless `terminal`."""
    n = p.n
    count = sparse_q(n, p.a, p.scalar_step, st.theta, sp.mix, sp.fresh, sp.fresh_mark, phi,
                     w.active, sp.qb, w.q_sa)
    _td_errors(p, w, actions, rewards, next_actions, legal, terminal)
    alpha = step_size(p, st, phi, w.active, count)
    if not td_steps(p, st, w, alpha, terminal):
        return
    scheduled = p.step_size != CONSTANT
    if scheduled:
        refresh_step(p, st, w, alpha)
    explicit = st.explicit[0]
    if explicit:  # Eq. 10 with the old Theta in both terms
        regularize(p, st, sp)
    for i in range(n):
        add_to_column(p, st, sp, actions[i], i, w.steps[i], phi, w.active, count)
    if p.beta > 0.0:
        _secondary_terms(p, st, sp, w, phi, actions, next_phi, terminal, alpha, count)
    if not explicit:
        regularize(p, st, sp)
    st.counters[UPDATES] += 1
    sp.since_fold[0] += 1
    if st.counters[UPDATES] == p.perturb_at:
        fold(st.theta, sp, p.learns_omega)
        _plant(st.theta, p.perturb_rel)
        fold(st.theta, sp, p.learns_omega)
    if p.learns_omega and st.counters[UPDATES] % p.omega_every == 0:
        update_omega(p, st, sp, w)
        if not scheduled:
            refresh_step(p, st, w, p.alpha)
    if sp.since_fold[0] >= p.fold_every:
        fold(st.theta, sp, p.learns_omega)

