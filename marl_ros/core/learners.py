"""Linear multi-action learners with the relationship regularizer of the paper (Eq. 8-11).

N sub-actions; sub-action i has `Q_i(s, a_i) = theta_i . phi_i(s, a_i)` with
`phi_i(s, a_i) = phi(s) (x) e_{a_i}` (see `marl_ros.core.features`). `theta` is the paper's d x N
Theta (d = F * A, A the largest sub-action size); internally it is kept as an (F, A, N) array so
that a TD step touches only the block of the chosen index. `omega` is the N x N relationship.
Initially Theta = 0 and Omega = I/N.

Algorithms (`algo`):

- `gtd` (Algorithm 4, Eq. 10): per step, with delta_i the TD error of sub-action i,
  `Theta <- Theta + alpha (sum_i delta_i phi_i e_i^T - Theta M)`, `M = lambda1 I +
  lambda2 Omega^-1`, then Omega <- Eq. 11 (every `omega_every` updates). The target uses the
  next action actually taken (`target="sarsa"`, default) or the greedy one (`target="greedy"`).
- `gq` (Greedy-GQ, Maei et al. 2010) with the same regularizer and secondary weights w_i.
- `lspi` (Algorithm 3): collect `batch_size` samples with the epsilon-greedy policy, then policy
  iteration on them; each policy evaluation minimizes Eq. 8 by alternating the Theta-step (one
  symmetric positive definite linear system, Cholesky) and the Omega-step (Eq. 11) until the
  objective's relative decrease is below `alternation_tol`.
- `lstdq`: the standard LSTD-Q fixed point (Lagoudakis and Parr) with the same regularizer and
  alternation (a non-symmetric system, LU).

Methods (`method`): `mar` learns Omega; `independent` freezes Omega at I/N (same regularization
strength, no learned relationship: the fair ablation); `plain` sets lambda2 = 0.

The regularizer step of the TD learners (`regularizer_step`): `explicit` is Eq. 10's gradient step
`Theta (I - alpha M)`; `implicit` is the proximal step `Theta (I + alpha M)^-1`, stable for any
step size; `auto` (default) uses the explicit step while `alpha * ||M||_2 <= AUTO_EXPLICIT_LIMIT`
(0.05, where the two agree to within 0.25 % per step) and the implicit one beyond. For the
implicit step the TD part is applied first (forward-backward splitting). `M` and both step
matrices are spectral functions of Omega, computed from Omega's eigendecomposition.

Acting: each sub-action is chosen epsilon-greedily from its own Q_i among its legal indices.
Every call draws exactly N * (A + 1) uniforms from the learner's generator (N exploration coins,
then one key per index used both to break ties among the greedy indices and to pick a random legal
index), so the random stream does not depend on the values of Q.

Randomness: a learner's only randomness is its own generator, `learner_rng(seed)` =
`numpy.random.default_rng(SeedSequence(seed, spawn_key=(0,)))` (stream 0 of the seed; see
`marl_ros.core.agent` for the whole seeding protocol).

Numerical safety: inputs are checked to be finite; an update whose TD error is not finite is
rejected (Theta and Omega are left unchanged and `n_rejected` counts it), so NaN never enters
Theta or Omega.
"""

from __future__ import annotations

import json
import math
import numbers
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import scipy.linalg
from threadpoolctl import threadpool_limits

from marl_ros.core import omega as om
from marl_ros.core.params import ParamSpec, validate_all

ALGOS = ("gtd", "gq", "lspi", "lstdq")
METHODS = ("mar", "independent", "plain")
LEARNER_STREAM = 0  # spawn key of the learner's generator under the run seed
AUTO_EXPLICIT_LIMIT = 0.05


def learner_rng(seed: int) -> np.random.Generator:
    """The learner's generator for run seed `seed` (stream 0 of `SeedSequence(seed)`)."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(LEARNER_STREAM,)))


# ----- validated hyper-parameters -----------------------------------------------------------------


# A learner parameter is described like the domains' and the nodes' (type, default, range,
# meaning): what the learner node declares as its ROS parameter descriptor.
Hyper = ParamSpec


COMMON = (
    Hyper("method", str, "mar", "how the relationship is used", choices=METHODS),
    Hyper("epsilon", float, 0.1, "exploration probability per sub-action", 0.0, 1.0),
    Hyper("lambda1", float, 1e-4, "weight of the ridge term tr(Theta Theta^T)", 0.0),
    Hyper("lambda2", float, 1e-4, "weight of the relationship term tr(Theta Omega^-1 Theta^T)",
          0.0),
    Hyper("omega_eps", float, om.DEFAULT_EPS, "eps * I added to Theta^T Theta in Eq. 11", 0.0),
    Hyper("omega_floor", float, om.DEFAULT_FLOOR, "lower bound on Omega's eigenvalues", 0.0,
          low_open=True),
)
TD_PARAMS = (
    Hyper("alpha", float, 0.1, "step size", 0.0, low_open=True),
    Hyper("omega_every", int, 1, "update Omega (Eq. 11) every this many updates", 1),
    Hyper("regularizer_step", str, "auto", "explicit (Eq. 10) or implicit (proximal) step",
          choices=("auto", "explicit", "implicit")),
)
LS_PARAMS = (
    Hyper("batch_size", int, 1000, "samples collected between policy iterations", 1),
    Hyper("keep_samples", bool, False, "keep all samples (True) or only the latest batch"),
    Hyper("policy_iterations", int, 10, "cap on policy iterations per batch", 1),
    Hyper("policy_tol", float, 1e-4, "stop policy iteration when ||dTheta||/||Theta|| < this",
          0.0),
    Hyper("alternations", int, 50, "cap on Theta-step / Omega-step alternations", 1),
    Hyper("alternation_tol", float, 1e-7, "stop alternating at this relative decrease", 0.0),
)


# ----- transitions (the batch format of `fit`) ---------------------------------------------------


@dataclass
class Transitions:
    """A batch of T transitions in feature space (what `fit` learns from; an MCAP log becomes
    one of these through `Agent.transitions`).

    phi (T, F), actions (T, N) int, rewards (T, N), next_phi (T, F), terminal (T,) bool,
    next_legal (T, N, A) bool (legal indices in the next state), and optionally next_actions
    (T, N) int, the action taken in the next state (used by `gtd`'s SARSA target; without it
    `gtd` uses the greedy target)."""

    phi: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_phi: np.ndarray
    terminal: np.ndarray
    next_legal: np.ndarray
    next_actions: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.phi.shape[0])


# ----- acting ------------------------------------------------------------------------------------


def epsilon_greedy(
    q: np.ndarray, legal: np.ndarray, epsilon: float, rng: np.random.Generator
) -> np.ndarray:
    """One index per sub-action from q (N, A) over `legal` (N, A): with probability epsilon a
    uniformly random legal index, else a greedy one with ties broken uniformly at random. Draws
    exactly N * (A + 1) uniforms: u[i] decides exploration for sub-action i, u[N + i A + a] is
    index a's tie-break key (the candidate with the largest key wins)."""
    n, a = q.shape
    u = rng.random(n * (a + 1)).tolist()
    # N x A is a handful of numbers: plain Python loops are about twice as fast as numpy calls
    # here (this runs on every training and evaluation step). A row with a non-finite Q or no
    # legal index takes the array path, whose -inf / NaN semantics are the reference.
    q_rows, legal_rows = q.tolist(), legal.tolist()
    out = []
    for i in range(n):
        row, ok, base = q_rows[i], legal_rows[i], n + i * a
        explore = epsilon > 0.0 and u[i] < epsilon
        if not explore:
            best = -math.inf
            for j in range(a):
                if ok[j] and row[j] > best:
                    best = row[j]
            if best == -math.inf or not math.isfinite(sum(row)):
                draws = np.asarray(u[i:i + 1] + u[base:base + a])
                out.append(int(epsilon_greedy_arrays(q[i:i + 1], legal[i:i + 1], 0.0, draws)[0]))
                continue
        best_key, best_j = -1.0, 0  # the candidate with the largest key, the first on ties
        for j in range(a):
            if ok[j] and (explore or row[j] == best) and u[base + j] > best_key:
                best_key, best_j = u[base + j], j
        out.append(best_j)
    return np.array(out, dtype=np.intp)


def epsilon_greedy_arrays(
    q: np.ndarray, legal: np.ndarray, epsilon: float, u: np.ndarray
) -> np.ndarray:
    """`epsilon_greedy` from its uniforms `u` (..., N * (A + 1)), for q and legal (..., N, A)
    with any leading axes (e.g. one row per seed): (..., N) indices. Whole-array operations:
    the definition the plain-Python `epsilon_greedy` is tested against."""
    n, a = q.shape[-2:]
    masked = np.where(legal, q, -np.inf)
    candidates = masked == masked.max(axis=-1, keepdims=True)
    if epsilon > 0.0:
        explore = u[..., :n] < epsilon
        if explore.any():
            candidates = np.where(explore[..., None], legal, candidates)
    keys = u[..., n:].reshape(*u.shape[:-1], n, a)
    return np.argmax(np.where(candidates, keys, -1.0), axis=-1)


def padding_mask(sub_action_sizes: tuple[int, ...] | list[int]) -> np.ndarray:
    """(N, A) True where index a exists for sub-action i (A = the largest size)."""
    sizes = np.asarray(sub_action_sizes)
    return np.arange(int(sizes.max()))[None, :] < sizes[:, None]


def legal_array(
    masks: Any, sub_action_sizes: tuple[int, ...] | list[int], padding: np.ndarray | None = None
) -> np.ndarray:
    """(N, A) boolean legal indices from a domain's `valid_mask()` (N arrays of each
    sub-action's size), an (N, A) array, or None (every index legal). A sub-action with no legal
    index falls back to all of its indices (it must do something)."""
    pad = padding_mask(sub_action_sizes) if padding is None else padding
    if masks is None:
        return pad
    try:  # equal sizes (or an (N, A) array): one conversion
        legal = np.array(masks, dtype=bool)
    except ValueError:  # ragged: sub-actions of different sizes
        legal = None
    if legal is not None and legal.shape == pad.shape:
        if not pad.all():
            legal &= pad
    else:
        masks = list(masks)
        if len(masks) != pad.shape[0]:
            raise ValueError(f"expected {pad.shape[0]} legal-index masks, got {len(masks)}")
        legal = np.zeros_like(pad)
        for i, m in enumerate(masks):
            m = np.asarray(m, dtype=bool)
            if m.shape != (sub_action_sizes[i],):
                raise ValueError(
                    f"mask of sub-action {i} must have {sub_action_sizes[i]} entries, "
                    f"got shape {m.shape}"
                )
            legal[i, : m.shape[0]] = m
    if not legal.any(axis=1).all():
        empty = ~legal.any(axis=1)
        legal[empty] = pad[empty]
    return legal


class LegalMasks:
    """`legal_array` for one set of sub-action sizes, remembering the results for a domain's
    read-only mask arrays (its cached per-state masks, recognised by identity: they are never
    changed, so the same arrays always give the same legal array)."""

    MAX_CACHED = 4096

    def __init__(
        self, sub_action_sizes: tuple[int, ...] | list[int], padding: np.ndarray | None = None
    ) -> None:
        self.sizes = tuple(int(s) for s in sub_action_sizes)
        self.padding = padding_mask(self.sizes) if padding is None else padding
        self._cache: dict[tuple[int, ...], tuple[tuple[np.ndarray, ...], np.ndarray]] = {}

    def __call__(self, masks: Any) -> np.ndarray:
        if isinstance(masks, list | tuple):
            key = tuple(map(id, masks))
            hit = self._cache.get(key)
            # The cache holds the masks it saw, so they stay alive and no other object can have
            # their ids: a hit is the very same (read-only) arrays.
            if hit is not None:
                return hit[1]
            if masks and all(isinstance(m, np.ndarray) and not m.flags.writeable for m in masks):
                legal = legal_array(masks, self.sizes, self.padding)
                legal.flags.writeable = False
                if len(self._cache) < self.MAX_CACHED:
                    self._cache[key] = (tuple(masks), legal)
                return legal
        return legal_array(masks, self.sizes, self.padding)


def greedy_values(q: np.ndarray, legal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(first greedy legal index, its value) per row of q (..., N, A); deterministic."""
    masked = np.where(legal, q, -np.inf)
    idx = np.argmax(masked, axis=-1)
    return idx, np.take_along_axis(masked, idx[..., None], axis=-1)[..., 0]


# ----- the learners ------------------------------------------------------------------------------


class Learner:
    """Common part: Theta, Omega, acting, the relationship, checkpoints. Use `make_learner`."""

    algo: ClassVar[str] = ""
    PARAMS: ClassVar[tuple[Hyper, ...]] = COMMON

    def __init__(
        self,
        n_features: int,
        sub_action_sizes: tuple[int, ...] | list[int],
        gamma: float,
        seed: int = 0,
        **hyper: Any,
    ) -> None:
        self.n_features = _check_count("n_features", n_features)
        sizes = tuple(_check_count("sub_action_sizes", s) for s in _as_seq(sub_action_sizes))
        if not sizes:
            raise ValueError("parameter 'sub_action_sizes' needs at least one sub-action")
        self.sub_action_sizes = sizes
        self.gamma = Hyper("gamma", float, 0.9, "discount", 0.0, 1.0).validate(gamma)
        self.seed = Hyper("seed", int, 0, "run seed", 0).validate(seed)
        self.hyper = self.validate_hyper(hyper)
        for key, value in self.hyper.items():
            setattr(self, key, value)
        om.check_omega_params(self.omega_eps, self.omega_floor, len(sizes))

        self.n_sub_actions = n = len(sizes)
        self.n_indices = a = max(sizes)
        self.padding_legal = padding_mask(sizes)  # (N, A)
        self.padding_legal.flags.writeable = False
        self._legal = LegalMasks(sizes, self.padding_legal)
        # Theta entries of padding indices are not parameters: they stay 0 (None: no padding).
        keep = np.tile(self.padding_legal.T, (self.n_features, 1))
        self._keep: np.ndarray | None = None if keep.all() else keep.astype(float)
        self.rng = learner_rng(self.seed)
        self.lambda2_eff = 0.0 if self.method == "plain" else self.lambda2
        self._theta = np.zeros((self.n_features * a, n))
        self._rel = om.identity_relationship(n)
        self.n_updates = 0
        self.n_rejected = 0
        self.n_omega_updates = 0
        self.last_td_error = np.zeros(n)

    # ----- parameters --------------------------------------------------------------------------

    @classmethod
    def validate_hyper(cls, hyper: dict[str, Any]) -> dict[str, Any]:
        return validate_all(cls.PARAMS, hyper, f"learner '{cls.algo}'")

    def config(self) -> dict[str, Any]:
        """`make_learner(**config)` rebuilds an equal (untrained) learner."""
        return {
            "algo": self.algo,
            "n_features": self.n_features,
            "sub_action_sizes": list(self.sub_action_sizes),
            "gamma": self.gamma,
            "seed": self.seed,
            **self.hyper,
        }

    # ----- public state --------------------------------------------------------------------------

    @property
    def theta(self) -> np.ndarray:
        """The paper's d x N Theta (a copy); row f * A + a belongs to feature f, index a."""
        return self._theta.copy()

    @property
    def omega(self) -> np.ndarray:
        """The N x N relationship Omega (symmetric, PD, trace 1)."""
        return self._rel.omega

    @property
    def omega_inv(self) -> np.ndarray:
        return self._rel.omega_inv

    def set_parameters(self, theta: np.ndarray, omega: np.ndarray | None = None) -> None:
        """Warm start: set Theta (d x N) and optionally Omega (symmetric PD, trace 1; its
        eigenvalues are floored at `omega_floor` and renormalized). Method 'independent' keeps
        Omega = I/N."""
        theta = np.asarray(theta, dtype=float)
        if theta.shape != self._theta.shape or not np.all(np.isfinite(theta)):
            raise ValueError(
                f"theta must be a finite {self._theta.shape} array, got shape {theta.shape}"
            )
        self._theta[...] = theta
        if self._keep is not None:
            self._theta *= self._keep
        if omega is not None and self.method != "independent":
            omega = np.asarray(omega, dtype=float)
            n = self.n_sub_actions
            if omega.shape != (n, n) or not np.all(np.isfinite(omega)) or not np.allclose(
                omega, omega.T
            ):
                raise ValueError(f"omega must be a finite symmetric {n} x {n} matrix")
            w, v = np.linalg.eigh(0.5 * (omega + omega.T))
            if w.min() < -1e-12 * max(1.0, abs(w.max())):
                raise ValueError("omega must be positive semidefinite")
            self._rel = om.Relationship(
                v, om.floored_weights(np.maximum(w, 0.0) / w.sum(), self.omega_floor)
            )
        self._refresh()

    def _refresh(self) -> None:
        """Recompute what is cached from Theta and Omega (subclasses)."""

    def _theta3(self) -> np.ndarray:
        return self._theta.reshape(self.n_features, self.n_indices, self.n_sub_actions)

    # ----- acting --------------------------------------------------------------------------------

    def q_values(self, phi: np.ndarray) -> np.ndarray:
        """Q_i(s, a) for every sub-action i and index a, as an (N, A) array."""
        n, a = self.n_sub_actions, self.n_indices
        return (phi @ self._theta.reshape(self.n_features, a * n)).reshape(a, n).T

    def legal_array(self, masks: Any) -> np.ndarray:
        """(N, A) legal indices from masks (see `legal_array` and `LegalMasks`)."""
        return self._legal(masks)

    def act(
        self,
        phi: np.ndarray,
        legal: np.ndarray | None = None,
        greedy: bool = False,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """The composite action (N,) int: epsilon-greedy per sub-action among the legal indices
        (`greedy=True`: epsilon 0). `rng` defaults to the learner's own generator; evaluation
        passes its own so that it never consumes the training stream."""
        legal = self.padding_legal if legal is None else legal
        eps = 0.0 if greedy else self.epsilon
        return epsilon_greedy(self.q_values(phi), legal, eps, self.rng if rng is None else rng)

    # ----- learning (subclasses) -----------------------------------------------------------------

    def update(
        self,
        phi: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_phi: np.ndarray,
        next_actions: np.ndarray | None,
        next_legal: np.ndarray,
        terminal: bool,
    ) -> None:
        """Learn from one transition (s, a, r, s', a') given in feature space."""
        raise NotImplementedError

    def fit(self, batch: Transitions) -> Learner:
        """Learn from a batch of transitions (offline); returns self."""
        raise NotImplementedError

    def check_batch(self, batch: Transitions) -> Transitions:
        t, f, n, a = len(batch), self.n_features, self.n_sub_actions, self.n_indices
        want = {
            "phi": (t, f), "actions": (t, n), "rewards": (t, n), "next_phi": (t, f),
            "terminal": (t,), "next_legal": (t, n, a),
        }
        if batch.next_actions is not None:
            want["next_actions"] = (t, n)
        for name, shape in want.items():
            value = np.asarray(getattr(batch, name))
            if value.shape != shape:
                raise ValueError(f"batch field '{name}' must have shape {shape}, got {value.shape}")
            if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
                raise ValueError(f"batch field '{name}' has NaN or infinite entries")
        for name in ("actions", "next_actions"):
            value = getattr(batch, name)
            if value is None:
                continue
            value = np.asarray(value)
            if value.dtype.kind not in "iu" or np.any(value < 0) or np.any(
                value >= np.asarray(self.sub_action_sizes)
            ):
                raise ValueError(f"batch field '{name}' has indices outside the sub-action sizes")
        return Transitions(
            np.asarray(batch.phi, float), np.asarray(batch.actions, np.intp),
            np.asarray(batch.rewards, float), np.asarray(batch.next_phi, float),
            np.asarray(batch.terminal, bool), np.asarray(batch.next_legal, bool),
            None if batch.next_actions is None else np.asarray(batch.next_actions, np.intp),
        )

    def _set_relationship(self, rel: om.Relationship) -> None:
        self._rel = rel
        self.n_omega_updates += 1

    def _update_omega(self) -> None:
        """Omega-step (Eq. 11) from the current Theta, for method 'mar' only."""
        if self.method == "mar":
            self._set_relationship(
                om.relationship_unchecked(self._theta, self.omega_eps, self.omega_floor)
            )

    def regularization_strengths(self) -> np.ndarray:
        """Eigenvalues m_k of M = lambda1 I + lambda2 Omega^-1 (along Omega's eigenvectors)."""
        return self.lambda1 + self.lambda2_eff / self._rel.weights

    # ----- checkpoints ---------------------------------------------------------------------------

    def state_dict(self) -> dict[str, np.ndarray]:
        """Everything that determines future behaviour, as named arrays (for one .npz)."""
        counters = {
            "n_updates": self.n_updates, "n_rejected": self.n_rejected,
            "n_omega_updates": self.n_omega_updates,
        }
        return {
            "config": np.array(json.dumps(self.config())),
            "rng": np.array(json.dumps(self.rng.bit_generator.state)),
            "counters": np.array(json.dumps(counters)),
            "theta": self._theta.copy(),
            "omega_vectors": self._rel.vectors.copy(),
            "omega_weights": self._rel.weights.copy(),
            "last_td_error": self.last_td_error.copy(),
        }

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore what `state_dict` returned (ValueError if it belongs to another learner)."""
        try:
            config = json.loads(str(state["config"]))
            if config != self.config():
                raise ValueError(
                    f"checkpoint is for learner {config}, not for {self.config()}"
                )
            theta = np.asarray(state["theta"], float)
            if theta.shape != self._theta.shape or not np.all(np.isfinite(theta)):
                raise ValueError("checkpoint theta has the wrong shape or non-finite entries")
            self._theta = theta.copy()
            self._rel = om.Relationship(
                np.asarray(state["omega_vectors"], float).copy(),
                np.asarray(state["omega_weights"], float).copy(),
            )
            self.rng.bit_generator.state = json.loads(str(state["rng"]))
            for key, value in json.loads(str(state["counters"])).items():
                setattr(self, key, value)
            self.last_td_error = np.asarray(state["last_td_error"], float).copy()
        except KeyError as err:
            raise ValueError(f"checkpoint lacks the entry {err}") from None
        self._after_load(state)

    def _after_load(self, state: dict[str, np.ndarray]) -> None:
        """Subclass hook: restore the rest and recompute cached matrices."""

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(method={self.method!r}, N={self.n_sub_actions}, "
            f"F={self.n_features}, A={self.n_indices})"
        )


class GTD(Learner):
    """Gradient TD with relationship regularization (Algorithm 4, Eq. 10)."""

    algo = "gtd"
    PARAMS = COMMON + TD_PARAMS + (
        Hyper("target", str, "sarsa", "TD target: next action taken, or greedy",
              choices=("sarsa", "greedy")),
    )

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._cols = np.arange(self.n_sub_actions)
        self._bind_views()
        self._refresh_step()

    def _bind_views(self) -> None:
        # Theta is updated in place from here on, so these views stay valid.
        f, a, n = self.n_features, self.n_indices, self.n_sub_actions
        self._t2 = self._theta.reshape(f, a * n)  # phi @ _t2 = all Q values, index a * N + i
        self._t3 = self._theta.reshape(f, a, n)

    # The regularizer step is `Theta <- Theta @ R` with R a spectral function of Omega:
    # explicit R = I - alpha M, implicit R = (I + alpha M)^-1. When M is a multiple of I
    # (plain, independent, or lambda2 = 0) R is the scalar `_step_scalar`, which keeps the
    # sub-actions exactly decoupled. N is small: the eigenvalue arithmetic is plain Python.
    def _refresh_step(self) -> None:
        alpha, l1, l2 = self.alpha, self.lambda1, self.lambda2_eff
        m = [l1 + l2 / w for w in self._rel.weights.tolist()]
        mode = self.regularizer_step
        if mode == "auto":
            mode = "explicit" if alpha * max(m) <= AUTO_EXPLICIT_LIMIT else "implicit"
        self.step_mode = mode
        if mode == "explicit":
            factors = [1.0 - alpha * x for x in m]
        else:
            factors = [1.0 / (1.0 + alpha * x) for x in m]
        if l2 == 0.0 or self.method == "independent":
            self._step_scalar: float | None = factors[0]
            self._step_matrix: np.ndarray | None = None
        else:
            self._step_scalar = None
            v = self._rel.vectors
            self._step_matrix = (v * factors) @ v.T

    def _regularize(self) -> None:
        if self._step_scalar is not None:
            if self._step_scalar != 1.0:
                self._theta *= self._step_scalar
        else:
            self._theta[...] = self._theta @ self._step_matrix
            if self._keep is not None:  # mixing columns must not fill padding entries
                self._theta *= self._keep

    def apply_regularizer(self, theta: np.ndarray) -> np.ndarray:
        """The regularizer part of one update applied to a given d x N Theta (no TD part)."""
        if self._step_scalar is not None:
            return theta * self._step_scalar
        out = theta @ self._step_matrix
        return out if self._keep is None else out * self._keep

    def td_errors(
        self,
        phi: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_phi: np.ndarray,
        next_actions: np.ndarray | None,
        next_legal: np.ndarray,
        terminal: bool,
    ) -> np.ndarray:
        """delta_i = r_i + gamma Q_i(s', a'_i) - Q_i(s, a_i) with the current Theta (a'_i the
        next action taken for the SARSA target, else greedy; the target is r_i when s' is
        terminal)."""
        n = self.n_sub_actions
        q_sa = (phi @ self._t2)[actions * n + self._cols]
        if terminal:
            return rewards - q_sa
        q_next = next_phi @ self._t2
        if self.target == "sarsa" and next_actions is not None:
            target = q_next[next_actions * n + self._cols]
        else:
            _, target = greedy_values(q_next.reshape(self.n_indices, n).T, next_legal)
        return rewards + self.gamma * target - q_sa

    def update(
        self,
        phi: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_phi: np.ndarray,
        next_actions: np.ndarray | None,
        next_legal: np.ndarray,
        terminal: bool,
    ) -> None:
        delta = self.td_errors(phi, actions, rewards, next_phi, next_actions, next_legal, terminal)
        steps = (self.alpha * delta).tolist()
        if not all(map(math.isfinite, steps)):
            self.n_rejected += 1
            return
        self.last_td_error = delta
        explicit = self.step_mode == "explicit"
        if explicit:  # Eq. 10 with the old Theta in both terms
            self._regularize()
        t3 = self._t3
        for i, a_i in enumerate(actions.tolist()):  # the TD part touches one block per column
            t3[:, a_i, i] += steps[i] * phi
        if not explicit:  # proximal step after the TD part
            self._regularize()
        self.n_updates += 1
        if self.method == "mar" and self.n_updates % self.omega_every == 0:
            self._update_omega()
            self._refresh_step()

    def fit(self, batch: Transitions, epochs: int = 1) -> GTD:
        """Online updates over the batch in order, `epochs` times (offline learning from a
        log). Uses `batch.next_actions` for the SARSA target when present."""
        batch = self.check_batch(batch)
        for _ in range(int(epochs)):
            for t in range(len(batch)):
                nxt = None if batch.next_actions is None else batch.next_actions[t]
                self.update(
                    batch.phi[t], batch.actions[t], batch.rewards[t], batch.next_phi[t], nxt,
                    batch.next_legal[t], bool(batch.terminal[t]),
                )
        return self

    def _after_load(self, state: dict[str, np.ndarray]) -> None:
        self._bind_views()
        self._refresh_step()

    def _refresh(self) -> None:
        self._refresh_step()


class GreedyGQ(GTD):
    """Greedy-GQ (Maei et al. 2010) with the relationship regularizer:

        theta_i <- theta_i + alpha (delta_i phi_i - gamma (w_i . phi_i) phi'_i) - alpha [Theta M]_i
        w_i     <- w_i + beta (delta_i - w_i . phi_i) phi_i

    with the greedy target a'_i = argmax Q_i(s', .) over the legal indices."""

    algo = "gq"
    PARAMS = COMMON + TD_PARAMS + (
        Hyper("beta", float, 0.01, "step size of the secondary weights w", 0.0, low_open=True),
    )

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.target = "greedy"
        super().__init__(*args, **kwargs)
        self._w = np.zeros_like(self._theta)
        self._bind_w()

    def _bind_w(self) -> None:
        f, a, n = self.n_features, self.n_indices, self.n_sub_actions
        self._w2 = self._w.reshape(f, a * n)
        self._w3 = self._w.reshape(f, a, n)

    @property
    def secondary_weights(self) -> np.ndarray:
        return self._w.copy()

    def update(
        self,
        phi: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_phi: np.ndarray,
        next_actions: np.ndarray | None,
        next_legal: np.ndarray,
        terminal: bool,
    ) -> None:
        n, a = self.n_sub_actions, self.n_indices
        flat = actions * n + self._cols
        q_sa = (phi @ self._t2)[flat]
        if terminal:
            delta = rewards - q_sa
            star = None
        else:
            star, target = greedy_values((next_phi @ self._t2).reshape(a, n).T, next_legal)
            delta = rewards + self.gamma * target - q_sa
        w_phi = (phi @ self._w2)[flat]
        steps = (self.alpha * delta).tolist()
        if not all(map(math.isfinite, steps)):
            self.n_rejected += 1
            return
        self.last_td_error = delta
        corr = (self.alpha * self.gamma * w_phi).tolist()
        w_steps = (self.beta * (delta - w_phi)).tolist()
        explicit = self.step_mode == "explicit"
        if explicit:
            self._regularize()
        t3, w3 = self._t3, self._w3
        for i, a_i in enumerate(actions.tolist()):
            t3[:, a_i, i] += steps[i] * phi
            w3[:, a_i, i] += w_steps[i] * phi
        if star is not None:
            for i, b_i in enumerate(star.tolist()):
                t3[:, b_i, i] -= corr[i] * next_phi
        if not explicit:
            self._regularize()
        self.n_updates += 1
        if self.method == "mar" and self.n_updates % self.omega_every == 0:
            self._update_omega()
            self._refresh_step()

    def state_dict(self) -> dict[str, np.ndarray]:
        return {**super().state_dict(), "w": self._w.copy()}

    def _after_load(self, state: dict[str, np.ndarray]) -> None:
        w = np.asarray(state["w"], float)
        if w.shape != self._theta.shape or not np.all(np.isfinite(w)):
            raise ValueError("checkpoint w has the wrong shape or non-finite entries")
        self._w = w.copy()
        self._bind_w()
        super()._after_load(state)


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
        if self.lambda1 <= 0.0:
            raise ValueError(
                f"parameter 'lambda1' must be > 0 for {self.algo} (it keeps the Theta-step "
                f"system positive definite), got {self.lambda1!r}"
            )
        self._buffer = _Buffer(self.n_features, self.n_sub_actions, self.n_indices)
        self.n_fits = 0
        self.last_report = FitReport()

    # ----- online: collect, then fit --------------------------------------------------------------

    def update(
        self,
        phi: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_phi: np.ndarray,
        next_actions: np.ndarray | None,
        next_legal: np.ndarray,
        terminal: bool,
    ) -> None:
        self._buffer.add(phi, actions, rewards, next_phi, terminal, next_legal)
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
        batch = self.check_batch(batch)
        report = FitReport()
        with threadpool_limits(1, user_api="blas"):  # small systems: threads only contend
            self._policy_iteration(batch, report)
        self.last_report = report
        self.n_fits += 1
        return self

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
            resid = sum(
                float(np.sum((batch.rewards[:, i] - p @ theta[:, i]) ** 2))
                for i, p in enumerate(psis)
            )
            return resid / (t * t)

        def objective(data: float) -> float:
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

    def _decoupled(self) -> bool:
        return self.lambda2_eff == 0.0 or self.method == "independent"

    def objective(self, batch: Transitions) -> float:
        """Eq. 8 (with the eps smoothing of `marl_ros.core.omega`) at the current Theta and Omega,
        for the greedy policy of the current Theta."""
        batch = self.check_batch(batch)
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

    def add(self, phi, actions, rewards, next_phi, terminal, next_legal) -> None:  # noqa: ANN001
        if self.size == self.phi.shape[0]:
            self._alloc(2 * self.size)
        k = self.size
        self.phi[k] = phi
        self.actions[k] = actions
        self.rewards[k] = rewards
        self.next_phi[k] = next_phi
        self.terminal[k] = terminal
        self.next_legal[k] = next_legal
        self.size += 1

    def clear(self) -> None:
        self.size = 0

    def arrays(self) -> dict[str, np.ndarray]:
        k = self.size
        return {
            "phi": self.phi[:k].copy(), "actions": self.actions[:k].copy(),
            "rewards": self.rewards[:k].copy(), "next_phi": self.next_phi[:k].copy(),
            "terminal": self.terminal[:k].copy(), "next_legal": self.next_legal[:k].copy(),
        }

    def transitions(self) -> Transitions:
        k = self.size
        return Transitions(
            self.phi[:k], self.actions[:k], self.rewards[:k], self.next_phi[:k],
            self.terminal[:k], self.next_legal[:k],
        )

    def load(self, arrays: dict[str, np.ndarray]) -> None:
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


_CLASSES: dict[str, type[Learner]] = {"gtd": GTD, "gq": GreedyGQ, "lspi": LSPI, "lstdq": LSTDQ}


def make_learner(
    algo: str,
    method: str = "mar",
    n_features: int = 1,
    sub_action_sizes: tuple[int, ...] | list[int] = (1,),
    gamma: float = 0.9,
    seed: int = 0,
    **hyper: Any,
) -> Learner:
    """A learner by name: `algo` in ALGOS, `method` in METHODS, the feature length F, the
    sub-action sizes, the discount, the run seed and the algorithm's hyper-parameters (see each
    class's PARAMS). Bad values raise ValueError naming the parameter and its range."""
    cls = _CLASSES.get(algo) if isinstance(algo, str) else None
    if cls is None:
        raise ValueError(f"parameter 'algo' must be one of {', '.join(ALGOS)}, got {algo!r}")
    return cls(n_features, sub_action_sizes, gamma, seed, method=method, **hyper)


def learner_params(algo: str) -> tuple[Hyper, ...]:
    """The validated hyper-parameters of `algo` (for ROS parameter descriptors and docs)."""
    if algo not in _CLASSES:
        raise ValueError(f"parameter 'algo' must be one of {', '.join(ALGOS)}, got {algo!r}")
    return _CLASSES[algo].PARAMS


def _as_seq(value: Any) -> list[Any]:
    if isinstance(value, int | np.integer):
        return [value]
    return list(value)


def _check_count(name: str, value: Any) -> int:
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"parameter '{name}' must be a positive integer, got {value!r}")
    return int(value)
