"""The TD learners, gtd (Algorithm 4, Eq. 10) and gq (Greedy-GQ), and the one kernel they run on.

- `gtd`: per step, with delta_i the TD error of sub-action i,
  `Theta <- Theta + alpha (sum_i delta_i phi_i e_i^T - Theta M)`, `M = lambda1 I +
  lambda2 Omega^-1`, then Omega <- Eq. 11 (every `omega_every` updates). The target uses the
  next action actually taken (`target="sarsa"`, default) or the greedy one (`target="greedy"`).
- `gq` (Greedy-GQ, Maei et al. 2010) with the same regularizer and secondary weights w_i.

The regularizer step (`regularizer_step`): `explicit` is Eq. 10's gradient step
`Theta (I - alpha M)`; `implicit` is the proximal step `Theta (I + alpha M)^-1`, stable for any
step size; `auto` (default) uses the explicit step while `alpha * ||M||_2 <= AUTO_EXPLICIT_LIMIT`
(0.05, where the two agree to within 0.25 % per step) and the implicit one beyond. For the
implicit step the TD part is applied first (forward-backward splitting). `M` and both step
matrices are spectral functions of Omega, computed from Omega's eigendecomposition.

Beyond Algorithm 4 (issue 12; every default leaves Algorithm 4 exactly as it is, bit for bit):

- `step_size`: `constant` (default) is alpha at every update. `boyan` is RLPy's decaying
  schedule `alpha_t = alpha (N0 + 1) / (N0 + (episodes + 1)^1.1) / norm(phi(s))`, N0 =
  `boyan_n0` (default 1000), `episodes` the episodes this learner (seed) has ended so far:
  as in RLPy, the terminal transitions it has learned from (an episode cut by a step cap ends
  without the learner seeing it and does not count), the transition that ends an episode still
  taking the step of that episode. `normalized` is `alpha_t = alpha / norm(phi(s))`. The norm
  is `step_norm`: `l1` = sum|phi(s)| (RLPy's), `l2_squared` = phi(s) . phi(s) (normalized LMS);
  phi_i(s, a_i) = phi(s) (x) e_{a_i} has the same norms as phi(s). alpha_t replaces alpha in the
  whole of Eq. 10, the regularizer step too: scaling only the TD part would let the
  regularizer's relative weight grow as alpha_t decays, shrinking Theta towards 0 in the long
  run. Greedy-GQ's beta is scaled the same way, `beta_t = beta alpha_t / alpha` (RLPy's GQ
  takes its secondary step as a fixed multiple of the learning rate): the two time scales
  keep their ratio, and the w update, a least-mean-squares fit of delta on phi, gets the same
  normalization by the features' magnitude that keeps it stable. The episode count is
  checkpointed (`n_episodes`, counted for boyan only).
- `reward_scale` (every algorithm, `marl_ros.core.learner_base`): the rewards are multiplied by
  it before learning (the TD errors and Greedy-GQ's w; LSPI's systems), e.g. to keep the
  helicopter's -1e7-scale crash penalties and the TD errors in a moderate numeric range. Note
  what it cannot do: from Theta = 0 every update here is linear in (rewards, Theta) jointly and
  Eq. 11 and the argmax are scale-free, so a uniform scale c gives c Theta up to rounding and
  `omega_eps`, and the same actions (measured: 5,000 steps of PST at c = 1e-3 and of the
  helicopter at c = 1e-6 took exactly the unscaled runs' actions). It does not change the
  crash penalty's weight relative to the other rewards; it matters for the numeric range
  (non-finite updates are rejected), `omega_eps`' relative size, warm starts and absolute
  thresholds such as the learner node's divergence checks.
- `hysteresis` in (0, 1] (default 1: none): a sub-action's TD error that is negative is
  multiplied by it in the Theta step (the TD part; Greedy-GQ's w and its gradient correction
  use the plain delta_i). This is hysteretic Q-learning (Matignon, Laurent and Le Fort-Piat
  2007), a fix for the relative overgeneralization of decomposed learners: in a game where
  the sub-actions cooperate to gain (PST's surveillance pays only while one UAV is at comms
  AND one at surveillance), each independent Q_i averages its action's payoff over what the
  partners happen to do, and while they explore or have not learned their part, the action
  that needs them earns mostly penalties (fuel) and is undervalued: learners whose partners'
  mistakes count fully never find the joint action. Learning less from disappointments
  (negative delta) keeps the value an action earns when the partners do act; the paper's
  Algorithm 4 is hysteresis 1, the default of its figures.
- `trace_lambda` in [0, 1] (default 0: no traces, Algorithm 4 itself): eligibility traces,
  GTD(lambda) / GQ(lambda) as RLPy's agents have them. Per sub-action `e_i <- min(gamma lambda
  e_i + phi_i(s, a_i), 1)` (accumulate, then clip at 1: replacing traces for 0/1 features), and
  the TD part becomes `alpha_t delta_i e_i` instead of `alpha_t delta_i phi_i`; the regularizer,
  and for gq the secondary weights and the gradient correction, are as at lambda = 0 (RLPy's
  Greedy-GQ(lambda); Maei and Sutton's GQ(lambda) also puts the trace into those). The traces
  start from 0 at each episode: after a terminal transition, and wherever a transition does not
  start in the features the last one ended in, which is how an episode cut by a step cap (not
  seen by the learner) or a reset shows itself to every driver alike (the Agent, seed batches,
  the learner node, offline fits). With several sims feeding one learner node their
  transitions interleave, so the traces restart at nearly every step there. A rejected update
  leaves the traces as they were (so the next transition restarts them). The traces and the
  features they continue from are checkpointed.

Numerical safety: an update whose TD error is not finite is rejected (Theta and Omega are left
unchanged and `n_rejected` counts it), so NaN never enters Theta or Omega.

The kernel: plain functions over arrays with a leading seed axis, S learners of one
configuration at once. `TDState` holds their arrays (Theta (S, d, N), Omega's eigenvectors and
eigenvalues, the regularizer step, the counters); `td_update(params, state, transition)` is one
update of every seed, the transition's fields carrying the same seed axis. A learner is S = 1;
`marl_ros.experiments.seed_batch` stacks S learners' states and runs the same functions on them.
A seed's numbers do not depend on S (bit for bit): element-wise operations are exact per element,
and every product is a stacked `np.matmul`, which gives each seed's slice the same BLAS call
(shapes, strides, transposition) as the 2-D product of that seed alone.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import numpy as np

from marl_ros.core import omega as om
from marl_ros.core.acting import greedy_values
from marl_ros.core.learner_base import COMMON, Hyper, Learner, learning_rewards
from marl_ros.core.transitions import Transition, Transitions

AUTO_EXPLICIT_LIMIT = 0.05

STEP_SIZES = ("constant", "boyan", "normalized")
BOYAN_POWER = 1.1  # RLPy's exponent of the episode count in the boyan schedule

TD_PARAMS = (
    Hyper("alpha", float, 0.1, "step size", 0.0, low_open=True),
    Hyper("omega_every", int, 1, "update Omega (Eq. 11) every this many updates", 1),
    Hyper("regularizer_step", str, "auto", "explicit (Eq. 10) or implicit (proximal) step",
          choices=("auto", "explicit", "implicit")),
    Hyper("step_size", str, "constant", "step size schedule: constant alpha (Algorithm 4), "
          "boyan (RLPy's: alpha (N0 + 1) / (N0 + (episodes + 1)^1.1) / norm(phi(s))) or "
          "normalized (alpha / norm(phi(s)))", choices=STEP_SIZES),
    Hyper("boyan_n0", float, 1000.0, "N0 of the boyan step size schedule", 0.0),
    Hyper("step_norm", str, "l1", "the features' norm the boyan and normalized step sizes "
          "divide by: l1 = sum|phi(s)|, l2_squared = phi(s) . phi(s)",
          choices=("l1", "l2_squared")),
    Hyper("hysteresis", float, 1.0, "factor on negative TD errors in the Theta step "
          "(hysteretic learning, Matignon et al. 2007; 1: none)", 0.0, 1.0, low_open=True),
    Hyper("trace_lambda", float, 0.0, "lambda of the eligibility traces, GTD(lambda) / "
          "GQ(lambda) (0: none, Algorithm 4)", 0.0, 1.0),
)


def python_only_options(hyper: Mapping[str, Any]) -> list[str]:
    """The options beyond Algorithm 4 that a TD learner's hyper-parameters (given,
    unvalidated) set: a step size schedule, team rewards, reward scaling, hysteresis, traces
    (as `name=value`; empty: Algorithm 4 itself). Which of them the compiled fast path runs is
    `marl_ros.core.fast.COMPILED_OPTIONS` (all but traces)."""
    differs = {"step_size": "constant", "reward_scale": 1.0, "rewards": "own",
               "hysteresis": 1.0, "trace_lambda": 0.0}
    return [f"{name}={hyper[name]!r}" for name, default in differs.items()
            if name in hyper and hyper[name] != default]


# ----- the kernel -------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TDParams:
    """What the kernel needs besides the arrays, the same for every seed of a batch: the sizes
    F, A, N, the hyper-parameters (`lambda2` the effective one: 0 for method plain), `beta`
    (Greedy-GQ's secondary step size; None for gtd), the padding mask `keep` (d x N, None: no
    padding), when M is a multiple of I the scalar regularizer step, and the options beyond
    Algorithm 4 (`reward_scale`, the step size schedule, `hysteresis`), whose defaults leave
    Algorithm 4 exactly as it is."""

    n_features: int
    n_indices: int
    n_sub_actions: int
    alpha: float
    gamma: float
    lambda1: float
    lambda2: float
    beta: float | None
    sarsa: bool
    learns_omega: bool
    omega_every: int
    omega_eps: float
    omega_floor: float
    step_setting: str
    keep: np.ndarray | None
    step_scalar: float | None
    scalar_explicit: bool
    reward_scale: float = 1.0
    rewards: str = "own"
    step_size: str = "constant"
    boyan_n0: float = 1000.0
    step_norm: str = "l1"
    hysteresis: float = 1.0
    counts_episodes: bool = False  # the boyan schedule needs the episode count
    trace_lambda: float = 0.0


@dataclass(eq=False)
class TDState:
    """The arrays of S TD learners (leading seed axis; S = 1 for one learner), which the kernel
    changes in place: Theta (S, d, N), Omega = V diag(w) V^T per seed with V = vectors_t[s].T
    (stored transposed, so that each V is column-major as LAPACK returns it) and w = weights[s],
    the regularizer step Theta <- Theta R (R = step_matrices[s], N x N, unused when the step is
    a scalar; `explicit[s]`: explicit or implicit), the counters (S,), the last accepted TD
    errors (S, N), for Greedy-GQ the secondary weights w (S, d, N), the episodes ended so far
    (S,) (the terminal transitions learned from, counted for the boyan step size only) and,
    with traces, the eligibility traces (S, d, N) and the features each seed's last transition
    ended in (S, F)."""

    theta: np.ndarray
    vectors_t: np.ndarray
    weights: np.ndarray
    step_matrices: np.ndarray
    explicit: np.ndarray
    n_updates: np.ndarray
    n_rejected: np.ndarray
    n_omega_updates: np.ndarray
    last_td_error: np.ndarray
    secondary: np.ndarray | None = None
    n_episodes: np.ndarray | None = None  # None: zeros
    traces: np.ndarray | None = None
    trace_from: np.ndarray | None = None

    ARRAYS = ("theta", "vectors_t", "weights", "step_matrices", "explicit", "n_updates",
              "n_rejected", "n_omega_updates", "last_td_error", "secondary", "n_episodes",
              "traces", "trace_from")

    def __post_init__(self) -> None:
        self.n_seeds = int(self.theta.shape[0])  # S, the length of the seed axis
        if self.n_episodes is None:
            self.n_episodes = np.zeros(self.n_seeds, np.int64)
        self._blocks: dict[tuple[str, int], np.ndarray] = {}
        # The kernel updates Theta through flat views (reshape must not copy).
        for array in (self.theta, self.secondary):
            if array is not None and not array.flags.c_contiguous:
                raise ValueError("TDState arrays theta and secondary must be C-contiguous")

    @classmethod
    def initial(cls, params: TDParams) -> TDState:
        """One learner's state before learning: Theta = 0, Omega = I/N, counters at zero."""
        f, a, n = params.n_features, params.n_indices, params.n_sub_actions
        state = cls(
            theta=np.zeros((1, f * a, n)), vectors_t=np.eye(n)[None].copy(),
            weights=np.full((1, n), 1.0 / n), step_matrices=np.zeros((1, n, n)),
            explicit=np.array([params.scalar_explicit]), n_updates=np.zeros(1, np.int64),
            n_rejected=np.zeros(1, np.int64), n_omega_updates=np.zeros(1, np.int64),
            last_td_error=np.zeros((1, n)),
            secondary=None if params.beta is None else np.zeros((1, f * a, n)),
            traces=np.zeros((1, f * a, n)) if params.trace_lambda > 0.0 else None,
            trace_from=np.zeros((1, f)) if params.trace_lambda > 0.0 else None,
        )
        refresh_step(params, state, None)
        return state

    @classmethod
    def stack(cls, states: list[TDState]) -> TDState:
        """The states of several learners as one, seeds in order (copies)."""
        return cls(**{name: None if getattr(states[0], name) is None else np.concatenate(
            [getattr(s, name) for s in states]) for name in cls.ARRAYS})

    def seed(self, s: int) -> TDState:
        """Seed s as a one-seed state whose arrays are views into this one (changes to either
        are changes to both)."""
        return TDState(**{name: None if getattr(self, name) is None else getattr(self, name)[
            s:s + 1] for name in self.ARRAYS})

    def blocks(self, name: str, f: int) -> np.ndarray:
        """Array `name` (theta or secondary, (S, F * A, N)) as (S, F, A * N), so that phi @
        blocks is every Q value, index a * N + i; for one seed the 2-D (F, A * N). A cached
        view (the kernel changes the arrays in place, never rebinds them)."""
        view = self._blocks.get((name, f))
        if view is None:
            view = getattr(self, name).reshape(self.n_seeds, f, -1)
            view = self._blocks[name, f] = view[0] if self.n_seeds == 1 else view
        return view

    def copy(self) -> TDState:
        """An independent copy."""
        return TDState(**{name: None if getattr(self, name) is None else getattr(self, name)
                          .copy() for name in self.ARRAYS})


def seed_matmul(a: np.ndarray, b: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """`np.matmul(a, b)` of (S, ., .) stacks, seed by seed. This is what keeps a seed's numbers
    independent of S, bit for bit: numpy's stacked matmul loops over the seeds and makes, for
    each slice, the same BLAS call (shapes, strides, transposition) as the 2-D product
    `a[s] @ b[s]` of that seed alone. One seed takes that 2-D product directly (the same call,
    without the cost of stacking)."""
    if a.shape[0] == 1 and b.shape[0] == 1:
        if out is None:
            return np.matmul(a[0], b[0])[None]
        np.matmul(a[0], b[0], out=out[0])
        return out
    return np.matmul(a, b, out=out)


def q_at(phi: np.ndarray, t2: np.ndarray, columns: np.ndarray, offsets: np.ndarray
         ) -> np.ndarray:
    """The entries `columns` (S, N) of each seed's row of `q_rows(phi, t2)`: (S, N); `offsets`
    is `Index.offsets`. For one seed `columns` may come without the seed axis (so does the
    result)."""
    if t2.ndim == 2:
        return np.matmul(phi if phi.ndim == 1 else phi[0], t2)[columns]
    return q_rows(phi, t2).reshape(-1)[columns + offsets]


def q_rows(phi: np.ndarray, t2: np.ndarray) -> np.ndarray:
    """phi (S, F) (or (F,) for one seed) times t2 (S, F, K) (or (F, K) for one seed, see
    `TDState.blocks`), seed by seed: (S, K) (as in `seed_matmul`, each row is the same BLAS call
    as `phi[s] @ t2[s]`)."""
    if t2.ndim == 2:
        return np.matmul(phi if phi.ndim == 1 else phi[0], t2)[None]
    return np.matmul(phi[:, None, :], t2)[:, 0, :]


class Index(NamedTuple):
    """Index arrays of S seeds with F features, A indices, N sub-actions (read-only)."""

    offsets: np.ndarray  # (S, 1): flat offset of row s of an (S, A * N) array
    starts: np.ndarray  # (S, 1, F): flat offset of entry (s, f * A, 0) of an (S, F * A, N) array
    columns: np.ndarray  # (N,): 0..N-1


@functools.lru_cache(maxsize=64)
def index_arrays(s: int, f: int, a: int, n: int) -> Index:
    """The `Index` of S seeds of these sizes (cached)."""
    k = a * n
    index = Index(np.arange(s)[:, None] * k,
                  np.arange(s)[:, None, None] * (f * k) + np.arange(f)[None, None, :] * k,
                  np.arange(n))
    for array in index:
        array.flags.writeable = False
    return index


def td_errors(
    params: TDParams, t2: np.ndarray, tr: Transition, chosen: np.ndarray, index: Index
) -> tuple[np.ndarray, np.ndarray | None]:
    """delta (S, N), delta_i = r_i + gamma Q_i(s', a'_i) - Q_i(s, a_i) with the current Theta
    as `TDState.blocks` (a'_i the next action taken for the SARSA target, else greedy; the
    target is r_i where s' is terminal), and the greedy next indices (S, N) when the target is
    greedy.
    `chosen` (S, N) = a_i * N + i, the column of Q_i(s, a_i) in phi @ Theta (F, A * N). For one
    seed the transition's fields and `chosen` may come without the seed axis (so do the
    results)."""
    s, a, n = index.offsets.shape[0], params.n_indices, params.n_sub_actions
    q_sa = q_at(tr.phi, t2, chosen, index.offsets)
    ended = _count_ended(tr.terminal)
    if ended == s:
        return tr.rewards - q_sa, None
    greedy = None
    if params.sarsa and tr.next_actions is not None:
        target = q_at(tr.next_phi, t2, tr.next_actions * n + index.columns, index.offsets)
    else:
        greedy, target = greedy_values(
            q_rows(tr.next_phi, t2).reshape(s, a, n).transpose(0, 2, 1), tr.next_legal)
    delta = tr.rewards + params.gamma * target - q_sa
    if ended:
        delta = np.where(tr.terminal[:, None], tr.rewards - q_sa, delta)
    return delta, greedy


def block_index(columns: np.ndarray, rows: np.ndarray | None, starts: np.ndarray) -> np.ndarray:
    """Flat indices (S, N, F) into an (S, F * A, N) array of the entries (s, f * A + a, i),
    where columns[s, i] = a * N + i, for the seeds `rows` (None: all); `starts` is
    `Index.starts`. The block of one column per sub-action: what a TD step touches."""
    if rows is not None:
        starts, columns = starts[rows], columns[rows]
    return starts + columns[..., :, None]


def _count_ended(terminal: bool | np.ndarray) -> int:
    """How many seeds ended (a one-seed transition may carry a plain bool)."""
    return int(terminal) if type(terminal) is bool else int(np.count_nonzero(terminal))


def add_blocks(
    array: np.ndarray, where: np.ndarray, steps: np.ndarray, x: np.ndarray,
    rows: np.ndarray | None,
) -> None:
    """The TD part's shape of step: the entry (s, f * A + a, i) at `where` (`block_index`) of
    `array` (S, F * A, N) gets steps[s, i] * x[s, f], for the seeds `rows` (None: all), all
    seeds and columns in one gather-add-scatter (the entries are distinct)."""
    if rows is not None:
        steps, x = steps[rows], x[rows]
    array.reshape(-1)[where] += steps[..., :, None] * x[..., None, :]


def regularize(params: TDParams, state: TDState, rows: np.ndarray | None,
               scalars: np.ndarray | None = None) -> None:
    """The regularizer step Theta <- Theta R (a scalar, each seed's scalar `scalars[s]` when
    given, or each seed's N x N R) for the seeds `rows` (None: all)."""
    if rows is not None and not len(rows):
        return
    theta = state.theta
    if scalars is not None:
        if rows is None:
            theta *= scalars[:, None, None]
        else:
            theta[rows] *= scalars[rows, None, None]
        return
    if params.step_scalar is not None:
        if params.step_scalar != 1.0:
            if rows is None:
                theta *= params.step_scalar
            else:
                theta[rows] *= params.step_scalar
        return
    if rows is None:
        mixed = seed_matmul(theta, state.step_matrices)
    else:
        mixed = seed_matmul(theta[rows], state.step_matrices[rows])
    if params.keep is not None:  # mixing columns must not fill padding entries
        mixed *= params.keep
    if rows is None:
        theta[...] = mixed
    else:
        theta[rows] = mixed


def step_factors(
    weights: list[float], alpha: float, lambda1: float, lambda2: float, setting: str
) -> tuple[bool, list[float]]:
    """(explicit?, R's eigenvalues) of the regularizer step for Omega's eigenvalues `weights`:
    M's eigenvalues are m_k = lambda1 + lambda2 / w_k; explicit R = I - alpha M, implicit
    R = (I + alpha M)^-1; `auto` is explicit while alpha max(m) <= AUTO_EXPLICIT_LIMIT. N is
    small: plain Python."""
    m = [lambda1 + lambda2 / w for w in weights]
    explicit = setting == "explicit" or (
        setting == "auto" and alpha * max(m) <= AUTO_EXPLICIT_LIMIT)
    if explicit:
        return True, [1.0 - alpha * x for x in m]
    return False, [1.0 / (1.0 + alpha * x) for x in m]


def refresh_step(
    params: TDParams, state: TDState, rows: np.ndarray | None,
    weights: list[list[float]] | None = None, alphas: list[float] | None = None,
) -> None:
    """The regularizer step of the seeds `rows` (None: all) from their current Omega (whose
    eigenvalues `weights` the caller may already have as lists): R = V diag(factors) V^T (a
    scalar step does not depend on Omega and stays as it is), at the step size alpha or, per
    seed of `rows`, `alphas`."""
    if params.step_scalar is not None:
        state.explicit[slice(None) if rows is None else rows] = params.scalar_explicit
        return
    seeds = range(state.n_seeds) if rows is None else rows.tolist()
    if weights is None:
        weights = state.weights.tolist() if rows is None else state.weights[rows].tolist()
    factors = []
    for k, (s, w) in enumerate(zip(seeds, weights, strict=True)):
        alpha = params.alpha if alphas is None else alphas[k]
        state.explicit[s], values = step_factors(w, alpha, params.lambda1, params.lambda2,
                                                 params.step_setting)
        factors.append([values])
    v_t = state.vectors_t if rows is None else state.vectors_t[rows]
    v = v_t.transpose(0, 2, 1)  # each slice column-major, as LAPACK returned it
    scaled = v * np.array(factors)  # (S, 1, N): column k of V times factor k
    if rows is None:
        seed_matmul(scaled, v_t, out=state.step_matrices)
    else:
        state.step_matrices[rows] = seed_matmul(scaled, v_t)


def refresh_omega(params: TDParams, state: TDState, rows: np.ndarray | None) -> list[Any]:
    """The Omega-step (Eq. 11, `omega.eq11_eigen`) of the seeds `rows` (None: all) from their
    current Theta; returns Omega's new eigenvalues per seed (lists or arrays)."""
    weights = []
    for s in range(state.n_seeds) if rows is None else rows.tolist():
        theta = state.theta[s]  # each seed's own 2-D Gram product and eigendecomposition
        vectors, w = om.eq11_eigen(theta.T @ theta, theta, params.omega_eps, params.omega_floor)
        state.vectors_t[s] = vectors.T
        state.weights[s] = w
        weights.append(w)
    _count(state.n_omega_updates, rows)
    return weights


def step_sizes(params: TDParams, state: TDState, phi: np.ndarray) -> np.ndarray | None:
    """This update's step size alpha_t per seed (S,) for the states' features phi (S, F) (or
    (F,) for one seed); None for the constant alpha of Algorithm 4. `boyan`: alpha (N0 + 1) /
    (N0 + (episodes + 1)^1.1) / norm(phi(s)), `normalized`: alpha / norm(phi(s)), norm the
    `step_norm` (sum|phi(s)| or phi(s) . phi(s)); a zero norm (every feature zero, so the TD
    part is zero anyway) divides by 1. Each seed's norm is a reduction of its own row, the
    decay plain Python per seed: a seed's numbers do not depend on S."""
    if params.step_size == "constant":
        return None
    magnitudes = np.abs(phi) if params.step_norm == "l1" else phi * phi
    norms = np.add.reduce(magnitudes, axis=-1)
    norms = np.where(norms > 0.0, norms, 1.0).reshape(-1)
    if params.step_size == "normalized":
        return params.alpha / norms
    n0 = params.boyan_n0
    decay = [params.alpha * (n0 + 1.0) / (n0 + (episodes + 1) ** BOYAN_POWER)
             for episodes in state.n_episodes.tolist()]
    return np.array(decay) / norms


def _per_seed(values: np.ndarray, like: np.ndarray) -> Any:
    """Per-seed `values` (S,) shaped to multiply `like` (S, N), or (N,) for one seed."""
    return values[:, None] if like.ndim == 2 else values[0]


def theta_steps(params: TDParams, delta: np.ndarray, alphas: np.ndarray | None) -> np.ndarray:
    """The TD part's steps alpha_t delta_i (the shape of delta), a negative delta_i multiplied
    by `hysteresis` first (hysteretic learning: see the module docstring)."""
    if params.hysteresis != 1.0:
        delta = np.where(delta < 0.0, params.hysteresis * delta, delta)
    if alphas is None:
        return params.alpha * delta
    return _per_seed(alphas, delta) * delta


def scheduled_step(params: TDParams, state: TDState, rows: np.ndarray | None,
                   alphas: np.ndarray) -> np.ndarray | None:
    """The regularizer step of the seeds `rows` (None: all) at this update's step sizes
    `alphas` (S,) (alpha_t replaces alpha in the whole of Eq. 10): each seed's explicit flag,
    and its R, from Omega into `step_matrices`, or, where M is a multiple of I, as the scalars
    (S,) returned."""
    seeds = range(state.n_seeds) if rows is None else rows.tolist()
    values = alphas.tolist()
    if params.step_scalar is None:
        refresh_step(params, state, rows, alphas=[values[s] for s in seeds])
        return None
    n = params.n_sub_actions
    scalars = np.ones(state.n_seeds)
    for s in seeds:
        state.explicit[s], factors = step_factors([1.0 / n] * n, values[s], params.lambda1,
                                                  params.lambda2, params.step_setting)
        scalars[s] = factors[0]
    return scalars


def td_update(params: TDParams, state: TDState, tr: Transition) -> None:
    """One update of every seed from its transition (fields with the leading seed axis, or, for
    one seed, without it; next_phi zero where terminal): Eq. 10's TD part and the regularizer
    step (explicit: before the TD part, on the old Theta; implicit: after it), for Greedy-GQ
    also the secondary weights and the gradient correction, then every `omega_every` updates
    Eq. 11 and the new regularizer step. A seed whose TD error is not finite is left unchanged
    (`n_rejected` counts it). The rewards are multiplied by `reward_scale` first; the step size
    is alpha or the schedule's alpha_t (`step_sizes`)."""
    s, f, a, n = state.theta.shape[0], params.n_features, params.n_indices, params.n_sub_actions
    index = index_arrays(s, f, a, n)
    if params.rewards != "own" or params.reward_scale != 1.0:
        # every term of the update sees the rewards it learns from (team sum, scale)
        tr = dataclasses.replace(tr, rewards=learning_rewards(tr.rewards, params.rewards,
                                                              params.reward_scale))
    chosen = tr.actions * n + index.columns
    delta, greedy = td_errors(params, state.blocks("theta", f), tr, chosen, index)
    alphas = step_sizes(params, state, tr.phi)  # None: the constant alpha
    if params.counts_episodes:  # after alpha_t: an episode counts from its next update on
        state.n_episodes += tr.terminal
    steps = theta_steps(params, delta, alphas)
    rows = None  # the seeds updated (None: all of them, the usual case, without gathers)
    if not all(map(math.isfinite, steps.ravel().tolist())):  # S * N numbers: plain Python
        accepted = np.isfinite(steps).all(axis=-1)
        state.n_rejected += ~accepted
        rows = np.flatnonzero(accepted)
        if not len(rows):
            return
    if rows is None:
        state.last_td_error[...] = delta
    else:
        state.last_td_error[rows] = delta[rows]
    scalars = None if alphas is None else scheduled_step(params, state, rows, alphas)
    explicit, implicit = _split_by_step(params, state, rows, alphas is not None)
    regularize(params, state, explicit, scalars)  # Eq. 10 with the old Theta in both terms
    where = block_index(chosen, rows, index.starts)
    if params.trace_lambda > 0.0:
        trace_step(params, state, tr, where, steps, rows)
    else:
        add_blocks(state.theta, where, steps, tr.phi, rows)
    if params.beta is not None:  # after the TD part: both may touch the same entries
        _secondary_terms(params, state, tr, (chosen, where), (delta, alphas), greedy, rows,
                         index)
    regularize(params, state, implicit, scalars)  # the proximal step after the TD part
    _count(state.n_updates, rows)
    if params.learns_omega:
        _omega_step(params, state, rows, alphas is None)


def trace_step(params: TDParams, state: TDState, tr: Transition, where: np.ndarray,
               steps: np.ndarray, rows: np.ndarray | None) -> None:
    """The TD part along eligibility traces (`trace_lambda` > 0) for the seeds `rows` (None:
    all): e_i <- min(gamma lambda e_i + phi_i, 1) (RLPy's traces: replacing traces for 0/1
    features), restarted from 0 where the transition does not start in the features the seed's
    last one ended in (a new episode), then theta_i <- theta_i + steps_i e_i; after a terminal
    transition e = 0. `where`: the chosen blocks (`block_index`)."""
    s, f, n = state.n_seeds, params.n_features, params.n_sub_actions
    seeds = slice(None) if rows is None else rows
    traces, start = state.traces, state.trace_from
    phi = np.reshape(tr.phi, (s, f))
    restart = ~(phi[seeds] == start[seeds]).all(axis=1)
    traces[seeds] *= params.gamma * params.trace_lambda
    if restart.any():
        traces[(np.arange(s) if rows is None else rows)[restart]] = 0.0
    add_blocks(traces, where, np.ones((s, n)), phi, rows)
    traces[seeds] = np.minimum(traces[seeds], 1.0)
    state.theta[seeds] += np.reshape(steps, (s, n))[seeds][:, None, :] * traces[seeds]
    start[seeds] = np.reshape(tr.next_phi, (s, f))[seeds]
    ended = np.reshape(tr.terminal, (s,))[seeds]
    if ended.any():
        traces[(np.arange(s) if rows is None else rows)[ended]] = 0.0


def _omega_step(params: TDParams, state: TDState, rows: np.ndarray | None, refresh: bool
                ) -> None:
    """Eq. 11 for the seeds of `rows` (None: all) that are due (every `omega_every` updates),
    and their new regularizer step when `refresh` (a schedule computes its own at every
    update)."""
    due = rows
    if params.omega_every > 1:
        counts = state.n_updates if rows is None else state.n_updates[rows]
        due = np.flatnonzero(counts % params.omega_every == 0)
        due = due if rows is None else rows[due]
        if len(due) == state.n_seeds:
            due = None
    if due is None or len(due):
        weights = refresh_omega(params, state, due)
        if refresh:
            refresh_step(params, state, due, weights)


_NONE = np.zeros(0, np.intp)  # no seeds
_NONE.flags.writeable = False


def _count(counters: np.ndarray, rows: np.ndarray | None) -> None:
    """Add 1 to the counters (S,) of the seeds `rows` (None: all)."""
    if rows is not None:
        counters[rows] += 1
    elif len(counters) == 1:
        counters[0] += 1  # one element: cheaper than a ufunc call
    else:
        counters += 1


def _split_by_step(
    params: TDParams, state: TDState, rows: np.ndarray | None, scheduled: bool = False
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The seeds of `rows` (None: all) that take the explicit step, and those that take the
    implicit one (None: all, an empty array: none); `scheduled`: from each seed's flag even
    for a scalar step (its alpha_t decides)."""
    if params.step_scalar is not None and not scheduled:
        return (rows, _NONE) if params.scalar_explicit else (_NONE, rows)
    modes = state.explicit if rows is None else state.explicit[rows]
    flags = modes.tolist()  # S flags: plain Python
    if all(flags):
        return rows, _NONE
    if not any(flags):
        return _NONE, rows
    everyone = np.arange(state.n_seeds) if rows is None else rows
    return everyone[modes], everyone[~modes]


def _secondary_terms(
    params: TDParams, state: TDState, tr: Transition, taken: tuple[np.ndarray, np.ndarray],
    errors: tuple[np.ndarray, np.ndarray | None], greedy: np.ndarray | None,
    rows: np.ndarray | None, index: Index,
) -> None:
    """Greedy-GQ's extra terms: w_i <- w_i + beta (delta_i - w_i . phi_i) phi_i and the
    correction theta_i <- theta_i - alpha gamma (w_i . phi_i) phi'_i (phi'_i at the greedy next
    index; none where terminal), with w_i . phi_i taken before w changes. `taken`: the chosen
    columns and their `block_index`; `errors`: delta and the step sizes alpha_t (None: alpha);
    with a schedule, alpha_t replaces alpha and beta alpha_t / alpha replaces beta."""
    s, n = state.n_seeds, params.n_sub_actions
    chosen, where = taken
    delta, alphas = errors
    alpha, beta = params.alpha, params.beta
    if alphas is not None:
        alpha, beta = _per_seed(alphas, delta), _per_seed(params.beta * (alphas / alpha), delta)
    w_phi = q_at(tr.phi, state.blocks("secondary", params.n_features), chosen, index.offsets)
    add_blocks(state.secondary, where, beta * (delta - w_phi), tr.phi, rows)
    if greedy is None:  # every seed ended
        return
    going = rows
    if _count_ended(tr.terminal):  # some seeds of a batch ended
        everyone = np.arange(s) if rows is None else rows
        going = everyone[~tr.terminal[everyone]]
    if going is None or len(going):
        # theta - c x is theta + (-c) x exactly: negation is exact in IEEE arithmetic
        correction = -(alpha * params.gamma * w_phi)
        going = None if going is None or len(going) == s else going
        where = block_index(greedy * n + index.columns, going, index.starts)
        add_blocks(state.theta, where, correction, tr.next_phi, going)


# ----- the learners ------------------------------------------------------------------------------


class _SeedZero:
    """An attribute of a TD learner kept as seed 0 of its `TDState` array `name`: read as a view
    (Theta), through `read` (int for the counters, a copy for the TD errors); assigned in place."""

    def __init__(self, name: str, read: Any = None) -> None:
        self.name, self.read = name, read

    def __get__(self, learner: Any, owner: Any = None) -> Any:
        if learner is None:
            return self
        row = getattr(learner.td_state, self.name)[0]
        return row if self.read is None else self.read(row)

    def __set__(self, learner: Any, value: Any) -> None:
        getattr(learner.td_state, self.name)[0] = value


def _layout_of(array: np.ndarray | None) -> tuple[Any, ...] | None:
    return None if array is None else (array.shape, array.dtype)


class GTD(Learner):
    """Gradient TD with relationship regularization (Algorithm 4, Eq. 10): the kernel on one
    seed. Theta, Omega, the regularizer step and the counters live in `td_state` (S = 1)."""

    algo = "gtd"
    PARAMS = COMMON + TD_PARAMS + (
        Hyper("target", str, "sarsa", "TD target: next action taken, or greedy",
              choices=("sarsa", "greedy")),
    )
    _theta: ClassVar[_SeedZero] = _SeedZero("theta")
    n_updates: ClassVar[_SeedZero] = _SeedZero("n_updates", int)
    n_rejected: ClassVar[_SeedZero] = _SeedZero("n_rejected", int)
    n_omega_updates: ClassVar[_SeedZero] = _SeedZero("n_omega_updates", int)
    last_td_error: ClassVar[_SeedZero] = _SeedZero("last_td_error", np.copy)
    n_episodes: ClassVar[_SeedZero] = _SeedZero("n_episodes", int)

    RUNTIME_HYPER = (*Learner.RUNTIME_HYPER, "alpha")

    def _init_arrays(self) -> None:
        self.td_params = self._make_td_params()
        self._state = TDState.initial(self.td_params)

    def _make_td_params(self) -> TDParams:
        n = self.n_sub_actions
        scalar = self.lambda2_eff == 0.0 or self.method == "independent"
        # M is a multiple of I: the step is a scalar, which keeps the sub-actions exactly
        # decoupled (computed at Omega = I/N; it does not depend on Omega).
        explicit, factors = step_factors([1.0 / n] * n, self.alpha, self.lambda1,
                                         self.lambda2_eff, self.regularizer_step)
        return TDParams(
            n_features=self.n_features, n_indices=self.n_indices, n_sub_actions=n,
            alpha=self.alpha, gamma=self.gamma, lambda1=self.lambda1, lambda2=self.lambda2_eff,
            beta=self.hyper.get("beta"), sarsa=self.target == "sarsa",
            learns_omega=self.method == "mar", omega_every=self.omega_every,
            omega_eps=self.omega_eps, omega_floor=self.omega_floor,
            step_setting=self.regularizer_step, keep=self._keep,
            step_scalar=factors[0] if scalar else None, scalar_explicit=explicit,
            reward_scale=self.reward_scale, rewards=self.rewards, step_size=self.step_size,
            boyan_n0=self.boyan_n0, step_norm=self.step_norm, hysteresis=self.hysteresis,
            counts_episodes=self.step_size == "boyan", trace_lambda=self.trace_lambda,
        )

    def _hyper_changed(self) -> None:
        """alpha or a lambda changed: new kernel parameters and regularizer step (Eq. 10's
        I - alpha M, or the implicit (I + alpha M)^-1, from the current Omega)."""
        self.td_params = self._make_td_params()
        refresh_step(self.td_params, self._state, None)

    # ----- the state, shared with a seed batch ----------------------------------------------------

    @property
    def td_state(self) -> TDState:
        """This learner's arrays (one seed). A seed batch stacks them and hands back views into
        its stacked state with `share_state`."""
        return self._state

    def share_state(self, state: TDState) -> None:
        """Use `state` (one seed, arrays shaped like `td_state`'s, e.g. views into a seed
        batch's stacked state) as this learner's arrays from now on."""
        for name in TDState.ARRAYS:
            mine, theirs = getattr(self._state, name), getattr(state, name)
            if _layout_of(mine) != _layout_of(theirs):
                raise ValueError(f"TDState field '{name}' does not fit this learner: "
                                 f"{_layout_of(theirs)} instead of {_layout_of(mine)}")
        self._state = state

    @property
    def _rel(self) -> om.Relationship:
        v = self._state.vectors_t[0].T
        return om.Relationship(v.copy(order="K"), self._state.weights[0].copy())

    @_rel.setter
    def _rel(self, rel: om.Relationship) -> None:
        self._state.vectors_t[0] = rel.vectors.T
        self._state.weights[0] = rel.weights

    def q_values(self, phi: np.ndarray) -> np.ndarray:
        """Q_i(s, a) for every sub-action i and index a, as an (N, A) array."""
        q = phi @ self._state.blocks("theta", self.n_features)
        return q.reshape(self.n_indices, self.n_sub_actions).T

    @property
    def step_mode(self) -> str:
        """The regularizer step in use: "explicit" or "implicit"."""
        return "explicit" if self._state.explicit[0] else "implicit"

    # ----- learning -------------------------------------------------------------------------------

    def update(self, transition: Transition) -> None:
        """One TD update from a transition (`td_update` on this learner's one seed)."""
        td_update(self.td_params, self._state, transition)

    def fit(self, batch: Transitions, epochs: int = 1) -> GTD:
        """Online updates over the batch in order, `epochs` times (offline learning from a
        log). Uses `batch.next_actions` for the SARSA target when present."""
        batch = self.check_batch(batch)
        for _ in range(int(epochs)):
            for t in range(len(batch)):
                self.update(batch[t])
        return self

    def state_dict(self) -> dict[str, np.ndarray]:
        """`Learner.state_dict`, the episode count among the counters (boyan's episodes) and the
        eligibility traces (with `trace_lambda` > 0)."""
        state = super().state_dict()
        counters = {**json.loads(str(state["counters"])), "n_episodes": self.n_episodes}
        state["counters"] = np.array(json.dumps(counters))
        if self._state.traces is not None:
            state["traces"] = self._state.traces[0].copy()
            state["trace_from"] = self._state.trace_from[0].copy()
        return state

    def _after_load(self, state: dict[str, np.ndarray]) -> None:
        if self._state.traces is not None:
            for name in ("traces", "trace_from"):
                if name not in state:
                    raise ValueError(f"checkpoint lacks the entry '{name}'")
                value = np.asarray(state[name], float)
                mine = getattr(self._state, name)
                if value.shape != mine.shape[1:] or not np.all(np.isfinite(value)):
                    raise ValueError(f"checkpoint {name} has the wrong shape or non-finite "
                                     f"entries")
                mine[0] = value
        self._refresh()

    def _refresh(self) -> None:
        refresh_step(self.td_params, self._state, None)


class GreedyGQ(GTD):
    """Greedy-GQ (Maei et al. 2010) with the relationship regularizer:

        theta_i <- theta_i + alpha (delta_i phi_i - gamma (w_i . phi_i) phi'_i) - alpha [Theta M]_i
        w_i     <- w_i + beta (delta_i - w_i . phi_i) phi_i

    with the greedy target a'_i = argmax Q_i(s', .) over the legal indices (the same kernel as
    gtd, with the secondary weights w in `td_state`)."""

    algo = "gq"
    PARAMS = COMMON + TD_PARAMS + (
        Hyper("beta", float, 0.01, "step size of the secondary weights w", 0.0, low_open=True),
    )

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.target = "greedy"
        super().__init__(*args, **kwargs)

    @property
    def secondary_weights(self) -> np.ndarray:
        """The secondary weights w (d x N, a copy)."""
        return self._state.secondary[0].copy()

    def state_dict(self) -> dict[str, np.ndarray]:
        """`Learner.state_dict` and the secondary weights."""
        return {**super().state_dict(), "w": self.secondary_weights}

    def _after_load(self, state: dict[str, np.ndarray]) -> None:
        w = np.asarray(state["w"], float)
        if w.shape != self._theta.shape or not np.all(np.isfinite(w)):
            raise ValueError("checkpoint w has the wrong shape or non-finite entries")
        self._state.secondary[0] = w
        super()._after_load(state)
