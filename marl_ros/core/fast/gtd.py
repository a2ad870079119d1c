"""The TD learners (gtd and Greedy-GQ), compiled: epsilon-greedy acting with masks
(`acting.epsilon_greedy_arrays`, the definition its plain-Python twin is tested against), the
update of Eq. 10 with the explicit or implicit regularizer step and the SARSA or greedy target
(`td.td_update`, with Greedy-GQ's secondary weights and correction), Eq. 11 with the eps
shift and the eigenvalue floor (`omega.relationship_unchecked`, its scaled fallback and
`floored_weights`), and the regularizer step's refresh (`GTD._refresh_step`).

Every product goes through `native` (numpy's and scipy's own routines with numpy's arguments),
every element-wise expression keeps the reference's order, and Omega's eigenvectors are kept
column-major, as `marl_ros.core.td.TDState` keeps them (the layout decides how numpy calls gemm).
`pack(learner)` copies a `GTD` learner's `td_state` into arrays, `unpack(state, learner)` writes
the result back (after which the learner continues in Python exactly as if it had done the steps
itself).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from marl_ros.core import omega as om
from marl_ros.core import td as ref
from marl_ros.core.fast import cache  # noqa: F401  (before the first cached function)
from marl_ros.core.fast.native import (
    gram,
    gram_loop,
    loop_plan,
    mat_mat,
    mat_mat_loop,
    mat_mat_rows,
    numpy_sum,
    syev,
    syevd,
    vec_mat,
)

AUTO, EXPLICIT, IMPLICIT = 0, 1, 2
CONSTANT, BOYAN, NORMALIZED = 0, 1, 2  # td.STEP_SIZES
UPDATES, REJECTED, OMEGA_UPDATES, EPISODES = 0, 1, 2, 3  # GTDState.counters


class GTDParams(NamedTuple):
    """The learner's fixed parameters (see `GTD`)."""

    n: int
    a: int
    f: int
    epsilon: float
    alpha: float
    gamma: float
    lambda1: float
    lambda2: float  # lambda2_eff: 0 for method plain
    omega_eps: float
    omega_floor: float
    learns_omega: bool  # method mar
    scalar_step: bool  # the step is a scalar (plain, independent, lambda2 = 0)
    sarsa: bool
    omega_every: int
    step_setting: int  # AUTO, EXPLICIT, IMPLICIT
    auto_limit: float
    safe_low: float
    safe_high: float
    eps_cap: float
    loop_q: int  # > 0: the products as loops with this GEMM_Q (`native.loop_plan`); 0: BLAS
    keep: np.ndarray  # (d, N) 0/1, or (0, 0) when every entry is a parameter
    padding: np.ndarray  # (N, A) bool
    beta: float  # Greedy-GQ's secondary step size; 0 for gtd
    reward_scale: float
    summed_rewards: bool  # rewards "summed": every sub-action learns from the sum
    step_size: int  # CONSTANT, BOYAN, NORMALIZED
    boyan_n0: float
    boyan_power: float
    l1_norm: bool  # step_norm l1 (else l2_squared)
    hysteresis: float
    counts_episodes: bool  # the boyan schedule counts the terminal transitions
    perturb_at: int  # debug: after this update, scale Theta's largest entry (-1: never)
    perturb_rel: float
    sparse: bool  # the sparse numerics (`sparse`): Theta = B M, products over phi's nonzeros
    fold_every: int  # sparse: B <- B M, M <- I after this many updates (`sparse.fold`)


class GTDState(NamedTuple):
    """What changes: Theta, Omega = V diag(w) V^T, the regularizer step, the counters."""

    theta: np.ndarray  # (d, N)
    vectors: np.ndarray  # (N * N,): V column-major (V^T row by row)
    weights: np.ndarray  # (N,)
    step_matrix: np.ndarray  # (N, N)
    step_scalar: np.ndarray  # (1,)
    explicit: np.ndarray  # bool (1,): the regularizer step in use is explicit
    counters: np.ndarray  # int64 [UPDATES, REJECTED, OMEGA_UPDATES, EPISODES]
    last_td: np.ndarray  # (N,)
    secondary: np.ndarray  # (d, N): Greedy-GQ's secondary weights w ((0, 0) for gtd)
    signed_zero: np.ndarray  # bool (1,): Theta or w may hold -0.0 (see `add_to_block`)


class GTDWork(NamedTuple):
    """Work arrays (no allocation per step)."""

    q: np.ndarray  # (A * N,): Q of the state just acted in, index a * N + i
    q_sa: np.ndarray  # (A * N,)
    u: np.ndarray  # (N * (A + 1),)
    delta: np.ndarray  # (N,)
    mixed: np.ndarray  # (d, N)
    gram: np.ndarray  # (N, N)
    eig_values: np.ndarray  # (N,)
    eig_vectors: np.ndarray  # (N * N,)
    lapack_work: np.ndarray  # (3N - 1,)
    lapack_ints: np.ndarray  # int32 (3,)
    lapack_chars: np.ndarray  # uint8 b"VU"
    spectral: np.ndarray  # (N * N,): V diag(factors), column-major
    root: np.ndarray  # (N,)
    m: np.ndarray  # (N,)
    q_w: np.ndarray  # (A * N,): phi @ w (Greedy-GQ)
    greedy: np.ndarray  # int64 (N,): the greedy next indices (greedy target)
    steps: np.ndarray  # (N,): the TD part's alpha_t delta_i (after hysteresis)
    magnitudes: np.ndarray  # (F,): |phi| or phi * phi (the step size's norm)
    active: np.ndarray  # int64 (F,): the features phi(s) != 0
    next_active: np.ndarray  # int64 (F,): the features phi(s') != 0


def pack(learner: ref.GTD, perturb_at: int = -1, perturb_rel: float = 0.0,
         sparse: bool = False, fold_every: int = 10_000
         ) -> tuple[GTDParams, GTDState, GTDWork]:
    """The compiled learner equal to a `GTD` learner: its parameters, a copy of its state and
    work arrays. `perturb_*`: a debug hook for the tests (see `_plant`). `sparse`: the sparse
    numerics (`marl_ros.core.fast.sparse`; ignored where `sparse_problem` says they cannot
    run), folded every `fold_every` updates."""
    if type(learner) not in (ref.GTD, ref.GreedyGQ):
        raise TypeError(f"the compiled learners are gtd and gq, not {learner!r}")
    tp, ts = learner.td_params, learner.td_state
    n, a, f = tp.n_sub_actions, tp.n_indices, tp.n_features
    scalar = tp.step_scalar is not None
    params = GTDParams(
        n, a, f, learner.epsilon, tp.alpha, tp.gamma, tp.lambda1, tp.lambda2, tp.omega_eps,
        tp.omega_floor, tp.learns_omega, scalar, tp.sarsa, tp.omega_every,
        {"auto": AUTO, "explicit": EXPLICIT, "implicit": IMPLICIT}[tp.step_setting],
        ref.AUTO_EXPLICIT_LIMIT, om.SAFE_LOW, om.SAFE_HIGH, om._EPS_CAP, loop_plan(f * a, n),
        np.zeros((0, 0)) if tp.keep is None else tp.keep.copy(), learner.padding_legal.copy(),
        0.0 if tp.beta is None else tp.beta, tp.reward_scale, tp.rewards == "summed",
        ref.STEP_SIZES.index(tp.step_size), tp.boyan_n0, ref.BOYAN_POWER, tp.step_norm == "l1",
        tp.hysteresis, tp.counts_episodes, int(perturb_at), float(perturb_rel),
        sparse and sparse_problem(learner) is None, int(fold_every))
    state = GTDState(
        ts.theta[0].copy(), ts.vectors_t[0].reshape(-1).copy(), ts.weights[0].copy(),
        ts.step_matrices[0].copy(), np.array([tp.step_scalar if scalar else 1.0]),
        ts.explicit[:1].copy(),
        np.array([ts.n_updates[0], ts.n_rejected[0], ts.n_omega_updates[0],
                  ts.n_episodes[0]], np.int64),
        ts.last_td_error[0].copy(),
        np.zeros((0, 0)) if ts.secondary is None else ts.secondary[0].copy(),
        np.array([holds_negative_zero(ts)]))
    k = a * n
    work = GTDWork(np.empty(k), np.empty(k), np.empty(n * (a + 1)), np.empty(n),
                   np.empty((f * a, n)), np.empty((n, n)), np.empty(n), np.empty(n * n),
                   np.empty(max(3 * n - 1, 1)), np.zeros(3, np.int32),
                   np.array([ord("V"), ord("U")], np.uint8), np.empty(n * n), np.empty(n),
                   np.empty(n), np.empty(k), np.zeros(n, np.int64), np.empty(n), np.empty(f),
                   np.zeros(f, np.int64), np.zeros(f, np.int64))
    return params, state, work


def sparse_problem(learner: ref.GTD) -> str | None:
    """None when the sparse numerics can run this learner, else why not: with padding indices
    (sub-actions of different sizes) Theta R must not fill the padding entries, which B M
    cannot keep at 0."""
    if learner.td_params.keep is not None:
        return "padding indices (sub-actions of different sizes)"
    return None


def holds_negative_zero(ts: ref.TDState) -> bool:
    """Whether Theta or w of a learner's state hold -0.0 (`GTDState.signed_zero`)."""
    return any(bool((np.signbit(x) & (x == 0.0)).any()) for x in (ts.theta, ts.secondary)
               if x is not None)


def relationship(state: GTDState) -> om.Relationship:
    """Omega of a compiled learner as the learner's `_rel` gives it (V column-major)."""
    n = state.weights.shape[0]
    return om.Relationship(state.vectors.reshape(n, n).T.copy(order="K"), state.weights.copy())


def unpack(state: GTDState, learner: ref.GTD) -> ref.GTD:
    """Write a compiled learner's state into the `GTD` learner it was packed from."""
    ts = learner.td_state
    ts.theta[0] = state.theta
    ts.vectors_t[0] = state.vectors.reshape(ts.vectors_t[0].shape)
    ts.weights[0] = state.weights
    ts.step_matrices[0] = state.step_matrix
    ts.explicit[0] = state.explicit[0]
    ts.n_updates[0], ts.n_rejected[0], ts.n_omega_updates[0], ts.n_episodes[0] = \
        state.counters
    ts.last_td_error[0] = state.last_td
    if ts.secondary is not None:
        ts.secondary[0] = state.secondary
    return learner


# `act`, `update` and the helpers of `update` that take the NamedTuples are inlined (into the
# whole-run loop and the node's steps). A call of a compiled function takes a reference to every
# array of each tuple it is passed (GTDState and GTDWork hold 30), an atomic increment and
# decrement each, which numba cannot prune across the calls the function makes itself: perf put
# half of a PST step in NRT_incref/NRT_decref. Inlined, one PST gtd/mar seed went from 145k to
# 180k steps/s, 2 processes from 255-285k to 319-338k seed-steps/s (the same bits).
_inlined = njit(cache=True, inline="always")


# ----- acting ---------------------------------------------------------------------------------


@njit(cache=True)
def choose(q, legal, epsilon, u, n, a, actions):
    """`learners.epsilon_greedy_arrays` for one state: q (A * N,) index a * N + i, legal
    (N, A), uniforms u (N * (A + 1),); the composite action into `actions`."""
    for i in range(n):
        explore = epsilon > 0.0 and u[i] < epsilon
        top = -np.inf
        undefined = False  # a NaN among the masked values: np.max is NaN, no candidate
        if not explore:
            for j in range(a):
                value = q[j * n + i] if legal[i, j] else -np.inf
                if math.isnan(value):
                    undefined = True
                elif value > top:
                    top = value
        best, best_key = 0, -2.0
        for j in range(a):
            if explore:
                candidate = legal[i, j]
            else:
                value = q[j * n + i] if legal[i, j] else -np.inf
                candidate = not undefined and value == top
            key = u[n + i * a + j] if candidate else -1.0
            if key > best_key:
                best, best_key = j, key
        actions[i] = best


@_inlined
def act(p, theta, phi, legal, epsilon, rng, q, u, actions):
    """`Learner.act`: Q = phi @ Theta into `q`, N * (A + 1) uniforms, epsilon-greedy."""
    vec_mat(phi, theta.reshape((p.f, p.a * p.n)), q)
    for k in range(u.shape[0]):
        u[k] = rng.random()
    choose(q, legal, epsilon, u, p.n, p.a, actions)


@njit(cache=True)
def legal_indices(padding, legal):
    """`learners.legal_array` after the domain filled `legal` (N, A): padding indices removed,
    a sub-action without a legal index gets all of its indices."""
    n, a = legal.shape
    for i in range(n):
        some = False
        for j in range(a):
            legal[i, j] = legal[i, j] and padding[i, j]
            some = some or legal[i, j]
        if not some:
            for j in range(a):
                legal[i, j] = padding[i, j]


@njit(cache=True)
def greedy_value(q, legal, i, n, a):
    """`acting.greedy_values` for sub-action i: (the index np.argmax picks among the masked
    values, the first NaN, else the first largest; its value)."""
    best, index = q[i] if legal[i, 0] else -np.inf, 0
    for j in range(1, a):
        if math.isnan(best):
            break
        value = q[j * n + i] if legal[i, j] else -np.inf
        if math.isnan(value) or value > best:
            best, index = value, j
    return index, best


# ----- the update (Eq. 10) ----------------------------------------------------------------------


@_inlined
def regularize(p, st, w):
    """`GTD._regularize`: Theta <- Theta R (a scalar, or the N x N step matrix)."""
    flat = st.theta.reshape(-1)
    if p.scalar_step:
        scalar = st.step_scalar[0]
        if scalar != 1.0:
            signed_zero = False
            for k in range(flat.shape[0]):  # a flat loop: numba's 2-D `*=` is ~10x slower
                flat[k] *= scalar
                # a negative factor or an underflow makes -0.0 (see `add_to_block`)
                signed_zero |= flat[k] == 0.0 and math.copysign(1.0, flat[k]) < 0.0
            if signed_zero:
                st.signed_zero[0] = True
        return
    if p.loop_q:
        mat_mat_rows(st.theta, st.step_matrix, w.mixed)
    else:
        mat_mat(st.theta, False, st.step_matrix, False, w.mixed, st.theta.shape[0], p.n, p.n)
    mixed = w.mixed.reshape(-1)
    if p.keep.shape[0]:  # mixing columns must not fill padding entries
        keep = p.keep.reshape(-1)
        for k in range(flat.shape[0]):
            flat[k] = mixed[k] * keep[k]
    else:
        flat[:] = mixed


@_inlined
def step_size(p, st, w, phi):
    """`td.step_sizes` for one seed: alpha, or the schedule's alpha_t: boyan alpha (N0 + 1) /
    (N0 + (episodes + 1)^1.1) / norm(phi), normalized alpha / norm(phi), a norm that is not
    positive replaced by 1 (numpy's sum of |phi| or phi * phi)."""
    if p.step_size == CONSTANT:
        return p.alpha
    magnitudes, l1 = w.magnitudes, p.l1_norm  # out of the tuples once (see `basis.tiles_phi`)
    for k in range(p.f):
        magnitudes[k] = abs(phi[k]) if l1 else phi[k] * phi[k]
    return scheduled_alpha(p, st, numpy_sum(magnitudes))


@_inlined
def scheduled_alpha(p, st, norm):
    """alpha_t of the normalized or boyan schedule from the features' norm (a norm that is not
    positive replaced by 1, as np.where(norms > 0.0, norms, 1.0))."""
    if not norm > 0.0:
        norm = 1.0
    if p.step_size == NORMALIZED:
        return p.alpha / norm
    n0 = p.boyan_n0
    decay = p.alpha * (n0 + 1.0) / (n0 + float(st.counters[EPISODES] + 1) ** p.boyan_power)
    return decay / norm


@_inlined
def _td_errors(p, w, actions, rewards, next_actions, legal, terminal):
    """delta_i into `w.delta` from Q(s, .) in `w.q_sa` and Q(s', .) in `w.q` (the greedy next
    indices into `w.greedy` for the greedy target), with the rewards the learner learns from
    (`learner_base.learning_rewards`: own or numpy's sum over the sub-actions, times
    `reward_scale`)."""
    n = p.n
    total = numpy_sum(rewards) if p.summed_rewards else 0.0
    for i in range(n):
        reward = total if p.summed_rewards else rewards[i]
        if p.reward_scale != 1.0:
            reward = reward * p.reward_scale
        q_sa = w.q_sa[actions[i] * n + i]
        if terminal:
            w.delta[i] = reward - q_sa
        else:
            if p.sarsa:
                target = w.q[next_actions[i] * n + i]
            else:
                w.greedy[i], target = greedy_value(w.q, legal, i, n, p.a)
            w.delta[i] = reward + p.gamma * target - q_sa


@_inlined
def update(p, st, w, phi, actions, rewards, next_phi, next_actions, legal, terminal):
    """`td.td_update` (gtd, Greedy-GQ) from (s, a, r, s', a'); Q(s', .) must be in `w.q` (the
    act in s' just computed it with the same Theta) unless `terminal`. The step size alpha_t
    (`step_size`) replaces alpha in the whole of Eq. 10; a negative delta_i is multiplied by
    `hysteresis` in the TD part."""
    n = p.n
    vec_mat(phi, st.theta.reshape((p.f, p.a * n)), w.q_sa)
    _td_errors(p, w, actions, rewards, next_actions, legal, terminal)
    alpha = step_size(p, st, w, phi)
    if not td_steps(p, st, w, alpha, terminal):
        return
    scheduled = p.step_size != CONSTANT
    if scheduled:  # this update's regularizer step, at alpha_t from the current Omega
        refresh_step(p, st, w, alpha)
    explicit = st.explicit[0]
    if explicit:  # Eq. 10 with the old Theta in both terms
        regularize(p, st, w)
    t3 = st.theta.reshape((p.f, p.a, n))
    count = nonzeros(phi, w.active)
    for i in range(n):  # the TD part touches one block per column
        add_to_block(t3, actions[i], i, w.steps[i], phi, w.active, count, st.signed_zero[0])
    if p.beta > 0.0:  # after the TD part: both may touch the same entries
        _secondary_terms(p, st, w, phi, actions, next_phi, terminal, alpha)
    if not explicit:  # proximal step after the TD part
        regularize(p, st, w)
    st.counters[UPDATES] += 1
    if st.counters[UPDATES] == p.perturb_at:
        _plant(st.theta, p.perturb_rel)
    if p.learns_omega and st.counters[UPDATES] % p.omega_every == 0:
        update_omega(p, st, w)
        if not scheduled:
            refresh_step(p, st, w, p.alpha)


@_inlined
def td_steps(p, st, w, alpha, terminal):
    """The TD part's alpha_t delta_i into `w.steps` (a negative delta_i times `hysteresis`) and
    the episode count of the boyan schedule; False (the update rejected and counted) when a
    step is not finite, else True with the TD errors kept in `st.last_td`."""
    if p.counts_episodes and terminal:  # after alpha_t, and also for a rejected update
        st.counters[EPISODES] += 1
    finite = True
    for i in range(p.n):
        delta = w.delta[i]
        if p.hysteresis != 1.0 and delta < 0.0:
            delta = p.hysteresis * delta
        w.steps[i] = alpha * delta
        finite = finite and math.isfinite(w.steps[i])
    if not finite:
        st.counters[REJECTED] += 1
        return False
    st.last_td[:] = w.delta
    return True


@_inlined
def _secondary_terms(p, st, w, phi, actions, next_phi, terminal, alpha):
    """`td._secondary_terms`: w_i += beta (delta_i - w_i . phi_i) phi_i and theta_i -=
    alpha gamma (w_i . phi_i) phi'_i at the greedy next index (none when terminal); with a
    schedule alpha is alpha_t and beta is beta alpha_t / alpha."""
    n = p.n
    beta = p.beta if p.step_size == CONSTANT else p.beta * (alpha / p.alpha)
    vec_mat(phi, st.secondary.reshape((p.f, p.a * n)), w.q_w)
    w3 = st.secondary.reshape((p.f, p.a, n))
    t3 = st.theta.reshape((p.f, p.a, n))
    count = nonzeros(phi, w.active)
    next_count = 0 if terminal else nonzeros(next_phi, w.next_active)
    for i in range(n):
        w_phi = w.q_w[actions[i] * n + i]
        step = beta * (w.delta[i] - w_phi)
        add_to_block(w3, actions[i], i, step, phi, w.active, count, st.signed_zero[0])
        if not terminal:
            correction = -(alpha * p.gamma * w_phi)
            add_to_block(t3, w.greedy[i], i, correction, next_phi, w.next_active, next_count,
                         st.signed_zero[0])


@njit(cache=True)
def nonzeros(x, where):
    """The indices of x's entries that are not 0 into `where`; returns their count."""
    count = 0
    for k in range(x.shape[0]):
        if x[k] != 0.0:
            where[count] = k
            count += 1
    return count


@njit(cache=True)
def add_to_block(t3, index, i, step, x, active, count, signed_zero):
    """t3[:, index, i] += step * x (`td.add_blocks` for one column) over x's nonzero entries
    `active[:count]` only: at x_k = 0 the product is +-0.0, which leaves every entry as it is
    unless the entry is -0.0 or the step is not finite, when every entry is updated."""
    if signed_zero or not math.isfinite(step):
        for k in range(x.shape[0]):
            t3[k, index, i] += step * x[k]
        return
    for j in range(count):
        k = active[j]
        t3[k, index, i] += step * x[k]


@njit(cache=True)
def _plant(theta, relative):
    """Debug hook: scale Theta's largest entry by (1 + relative)."""
    flat = theta.reshape(-1)
    k = np.argmax(np.abs(flat))
    flat[k] *= 1.0 + relative


# ----- Omega (Eq. 11) and the regularizer step ----------------------------------------------


@_inlined
def update_omega(p, st, w):
    """`Learner._update_omega` = `omega.relationship_unchecked(Theta, eps, floor)`."""
    _gram(p, st.theta, w)
    if not omega_from_gram(p, st, w):
        _update_omega_scaled(p, st, w)
    st.counters[OMEGA_UPDATES] += 1


@_inlined
def omega_from_gram(p, st, w):
    """Omega from Theta^T Theta in `w.gram`: the eps shift and the floor; False (Omega left as
    it is) when the eigenvalues failed or the largest is outside the safe range, where
    `_update_omega_scaled` must run."""
    info = syev(w.gram, w.eig_values, w.eig_vectors, w.lapack_work, w.lapack_ints,
                w.lapack_chars)
    return omega_from_eigen(p, st, w, info)


@_inlined
def omega_from_eigen(p, st, w, info):
    """`omega_from_gram` after the eigendecomposition of Theta^T Theta (ascending eigenvalues
    in `w.eig_values`, eigenvectors column-major in `w.eig_vectors`, `info` 0 when it
    succeeded)."""
    n = p.n
    top = w.eig_values[n - 1]
    if info != 0 or not p.safe_low < top < p.safe_high:
        return False
    for k in range(n):
        shifted = w.eig_values[k] + p.omega_eps
        w.root[k] = math.sqrt(0.0 if 0.0 > shifted else shifted)  # Python's max(x, 0.0)
    st.vectors[:] = w.eig_vectors
    _floored_weights_list(w.root, p.omega_floor, st.weights)
    return True


@njit(cache=True)
def _update_omega_scaled(p, st, w):
    """`omega._relationship_scaled`: Theta near zero or huge, scaled by its largest entry."""
    n = p.n
    scale = np.abs(st.theta).max()
    if scale == 0.0:  # identity_relationship
        st.vectors[:] = np.eye(n).reshape(-1)
        st.weights[:] = np.full(n, 1.0 / n)
        return
    w.mixed[:, :] = st.theta / scale
    eps_scaled = p.omega_eps / scale / scale
    if p.eps_cap < eps_scaled:  # Python's min(eps_scaled, cap)
        eps_scaled = p.eps_cap
    _gram(p, w.mixed, w)
    for k in range(n):
        w.gram[k, k] += eps_scaled
    if syevd(w.gram, w.eig_values, w.eig_vectors) != 0:
        raise ValueError("Eigenvalues did not converge")
    n2 = w.eig_vectors.reshape((n, n))  # row-major, as eigh returns V: store it column-major
    st.vectors[:] = n2.T.copy().reshape(-1)
    top_inv = 1.0 / w.eig_values[n - 1]
    for k in range(n):
        x = w.eig_values[k] * top_inv
        w.root[k] = math.sqrt(x if (x >= 0.0 or math.isnan(x)) else 0.0)  # np.maximum(x, 0.0)
    _floored_weights(w.root, p.omega_floor, st.weights)


@njit(cache=True)
def _floored_weights_list(root, floor, out):
    """`omega.floored_weights_list`: Python's left-to-right sum and min first."""
    total = 0.0
    for x in root:
        total += x
    smallest = root[0] / total
    for k in range(root.shape[0]):
        out[k] = root[k] / total
        if out[k] < smallest:
            smallest = out[k]
    if not smallest >= floor:
        _floored_weights(root, floor, out)


@njit(cache=True)
def _floored_weights(root, floor, out):
    """`omega.floored_weights` (numpy's sums and NaN-propagating min)."""
    n = root.shape[0]
    w = root / numpy_sum(root)
    if not np.isnan(w).any() and w.min() >= floor:
        out[:] = w
        return
    if floor * n >= 1.0:
        out[:] = np.full(n, 1.0 / n)
        return
    floored = np.zeros(n, dtype=np.bool_)
    for _ in range(n):
        free = ~floored
        c = numpy_sum(root[free]) / (1.0 - floor * floored.sum())
        w = np.where(floored, floor, root / c)
        newly = free & (w < floor)
        if not newly.any():
            break
        floored |= newly
    w = np.where(floored, floor, w)
    out[:] = w / numpy_sum(w)


@_inlined
def refresh_step(p, st, w, alpha):
    """`td.refresh_step` at step size `alpha`: the step's mode (auto: explicit while alpha
    max(M) is small) and R = I - alpha M or (I + alpha M)^-1 from Omega's eigendecomposition;
    a scalar step (M a multiple of I) from Omega = I/N, as `td.step_factors([1 / N] * N)`."""
    n = p.n
    top = 0.0
    for k in range(n):
        weight = 1.0 / n if p.scalar_step else st.weights[k]
        w.m[k] = p.lambda1 + p.lambda2 / weight
        if k == 0 or w.m[k] > top:  # Python's max: the first of equals
            top = w.m[k]
    if p.step_setting == AUTO:
        explicit = alpha * top <= p.auto_limit
    else:
        explicit = p.step_setting == EXPLICIT
    st.explicit[0] = explicit
    for k in range(n):
        w.m[k] = 1.0 - alpha * w.m[k] if explicit else 1.0 / (1.0 + alpha * w.m[k])
    if p.scalar_step:
        st.step_scalar[0] = w.m[0]
        return
    for j in range(n):  # V diag(factors), column-major like V (numpy keeps the layout)
        for i in range(n):
            w.spectral[j * n + i] = st.vectors[j * n + i] * w.m[j]
    # (V diag(f)) @ V.T: the column-major left operand is passed as its transpose's buffer,
    # V.T is row-major with V's buffer
    if p.loop_q:
        mat_mat_loop(w.spectral.reshape((n, n)).T, st.vectors.reshape((n, n)), st.step_matrix)
    else:
        mat_mat(w.spectral, True, st.vectors, False, st.step_matrix, n, n, n)


@_inlined
def _gram(p, theta, w):
    """theta.T @ theta into w.gram (loops or BLAS, as planned)."""
    if p.loop_q:
        gram_loop(theta, w.gram, p.loop_q)
    else:
        gram(theta, w.gram)
