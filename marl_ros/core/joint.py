"""Method `joint`: the baseline every user knows (RLPy and most libraries treat several actions
this way). One linear Q over the product of the sub-action indices,

    Q(s, j) = theta . (phi(s) (x) e_j),    j = the joint index of the composite action,

learned on the summed reward r = sum_i r_i, with the same features and the same algorithm (gtd,
gq, lspi, lstdq), acting epsilon-greedily over the legal joint actions. There is no
relationship: Omega is I/N and stays so (it is what `omega` returns, what the learner node
publishes and what checkpoints hold); lambda2 has no effect (as for method `plain`); lambda1 is
the ridge weight on the joint Theta.

Joint indices (`JointActions`): C order over the sub-action sizes, sub-action 0 the most
significant, `j = sum_i a_i * prod(sizes[i+1:])` (`numpy.ravel_multi_index`). PST with 3 UAVs:
J = 27 and (a_0, a_1, a_2) = (2, 0, 1) is j = 2 * 9 + 0 * 3 + 1 = 19. A joint index is legal iff
every one of its sub-action indices is legal.

Exploration: `epsilon` is the probability of a uniformly random legal JOINT action (one coin
per step, as RLPy's joint agents), not a coin per sub-action. The draws are those of
`marl_ros.core.acting.epsilon_greedy` with one sub-action of J indices: 1 + J uniforms.

`JointLearner` wraps an inner learner of the same algorithm with one sub-action of size J and
method `plain`; outside it has the `Learner` interface of the N sub-actions (composite actions,
(N, A) legal masks, N rewards per transition), so the Agent, the runner, the learner node,
checkpoints and offline learning drive it unchanged. Theta is the inner (F * J) x 1 one.
`marl_ros.core.learners.make_learner(algo, method="joint", ...)` builds it.
"""

from __future__ import annotations

import json
import math
from typing import Any, ClassVar

import numpy as np

from marl_ros.core.acting import ByIdentity, LegalMasks, padding_mask
from marl_ros.core.learner_base import Learner, _as_seq, _check_count
from marl_ros.core.transitions import Transition, Transitions

#: the largest joint Theta length d = F * J that lspi and lstdq accept: they solve a d x d
#: system (8 d^2 bytes per matrix: 8192 is about 0.5 GB)
MAX_LEAST_SQUARES_D = 8192


class JointActions:
    """Composite actions <-> joint indices for some sub-action sizes (C order, see the module
    docstring), and the joint legal mask of an (N, A) legal array."""

    def __init__(self, sub_action_sizes: tuple[int, ...] | list[int]) -> None:
        self.sizes = tuple(int(s) for s in sub_action_sizes)
        self.n_sub_actions = len(self.sizes)
        self.size = math.prod(self.sizes)  # J
        # stride of sub-action i in the joint index: prod(sizes[i+1:])
        self.strides = tuple(math.prod(self.sizes[i + 1:]) for i in range(self.n_sub_actions))
        # row j: the composite action of joint index j (J, N)
        self.table = np.stack(np.unravel_index(np.arange(self.size), self.sizes), axis=1)
        self.table = self.table.astype(np.intp)
        self.table.flags.writeable = False
        self._columns = np.arange(self.n_sub_actions)[None, :]
        self._remembered = ByIdentity()

    def index(self, actions: np.ndarray) -> int:
        """The joint index of one composite action (N,)."""
        return sum(a * s for a, s in zip(np.asarray(actions).tolist(), self.strides,
                                         strict=True))

    def indices(self, actions: np.ndarray) -> np.ndarray:
        """The joint indices (T,) of composite actions (T, N)."""
        return np.ravel_multi_index(tuple(np.asarray(actions).T), self.sizes).astype(np.intp)

    def composite(self, index: int) -> np.ndarray:
        """The composite action (N,) int of joint index `index`."""
        return self.table[int(index)].copy()

    def legal(self, legal: np.ndarray) -> np.ndarray:
        """(1, J) legal joint indices of an (N, A) legal array: j is legal iff every
        sub-action index of j is legal. Remembered for read-only arrays (a domain's cached
        masks through `LegalMasks`: never changed, so the same array gives the same mask;
        `ByIdentity`)."""
        return self._remembered.get((legal,), lambda: np.asarray(legal, bool)[
            self._columns, self.table].all(axis=1)[None, :])

    @classmethod
    def of_theta(cls, shape: tuple[int, ...], n_features: int,
                 sub_action_sizes: tuple[int, ...] | list[int]) -> JointActions | None:
        """The joint actions when `shape` is a joint Theta's, (F * J) x 1 with N > 1
        sub-actions (one sub-action: the joint Theta is the per-sub-action one); else None."""
        sizes = tuple(int(s) for s in sub_action_sizes)
        if len(sizes) > 1 and tuple(shape) == (n_features * math.prod(sizes), 1):
            return cls(sizes)
        return None

    def legal_batch(self, legal: np.ndarray) -> np.ndarray:
        """(T, 1, J) legal joint indices of (T, N, A) legal arrays."""
        legal = np.asarray(legal, bool)
        return legal[:, self._columns, self.table].all(axis=2)[:, None, :]


class JointLearner:
    """A joint-action learner (method `joint`, see the module docstring) with the `Learner`
    interface of the N sub-actions. Build it with `make_learner(algo, "joint", ...)`."""

    method: ClassVar[str] = "joint"
    #: attributes read from the inner learner besides its hyper-parameters
    DELEGATED: ClassVar[frozenset[str]] = frozenset(
        {"step_mode", "secondary_weights", "n_fits", "last_report", "RUNTIME_HYPER"})

    def __init__(
        self,
        inner_class: type[Learner],
        n_features: int,
        sub_action_sizes: tuple[int, ...] | list[int],
        gamma: float,
        seed: int = 0,
        **hyper: Any,
    ) -> None:
        sizes = tuple(_check_count("sub_action_sizes", s) for s in _as_seq(sub_action_sizes))
        if not sizes:
            raise ValueError("parameter 'sub_action_sizes' needs at least one sub-action")
        if hyper.pop("method", "joint") != "joint":
            raise ValueError("a JointLearner has method 'joint'")
        self.actions = JointActions(sizes)
        self.sub_action_sizes = sizes
        self.n_sub_actions = len(sizes)
        self.n_indices = max(sizes)
        self.joint_size = self.actions.size
        d = _check_count("n_features", n_features) * self.joint_size
        if inner_class.algo in ("lspi", "lstdq") and d > MAX_LEAST_SQUARES_D:
            raise ValueError(
                f"method 'joint' with {inner_class.algo} needs a d x d system with d = F * J = "
                f"{d} (F = {n_features} features, J = {self.joint_size} joint actions), more "
                f"than {MAX_LEAST_SQUARES_D}: use gtd or gq")
        self.inner = inner_class(n_features, (self.joint_size,), gamma, seed, method="plain",
                                 **hyper)
        self.padding_legal = padding_mask(sizes)  # (N, A)
        self.padding_legal.flags.writeable = False
        self._legal = LegalMasks(sizes, self.padding_legal)
        n = self.n_sub_actions
        self._omega = np.eye(n) / n
        self._omega.flags.writeable = False

    def __getattr__(self, name: str) -> Any:
        """The inner learner's hyper-parameters (alpha, epsilon, ...) and a few of its
        algorithm's attributes (DELEGATED: step_mode, the fit reports ...)."""
        inner = self.__dict__.get("inner")
        if inner is not None and (name in inner.hyper or name in self.DELEGATED):
            return getattr(inner, name)
        raise AttributeError(f"{type(self).__name__} has no attribute {name!r}")

    # ----- what the inner learner holds -------------------------------------------------------

    algo = property(lambda self: self.inner.algo, doc="The algorithm (gtd, gq, lspi, lstdq).")
    PARAMS = property(lambda self: self.inner.PARAMS, doc="The algorithm's hyper-parameters.")
    n_features = property(lambda self: self.inner.n_features, doc="F, the state features.")
    gamma = property(lambda self: self.inner.gamma, doc="The discount.")
    seed = property(lambda self: self.inner.seed, doc="The run seed.")
    rng = property(lambda self: self.inner.rng, doc="The learner's generator (stream 0).")
    n_updates = property(lambda self: self.inner.n_updates, doc="Updates made.")
    n_rejected = property(lambda self: self.inner.n_rejected, doc="Updates refused (TD error "
                          "not finite).")
    n_omega_updates = property(lambda self: 0, doc="0: Omega is fixed at I/N.")
    last_td_error = property(lambda self: self.inner.last_td_error,
                             doc="The last TD error of the joint Q, (1,).")

    @property
    def hyper(self) -> dict[str, Any]:
        """The hyper-parameters in use (method 'joint'; the others the inner learner's)."""
        return {**self.inner.hyper, "method": "joint"}

    def config(self) -> dict[str, Any]:
        """`make_learner(**config)` rebuilds an equal (untrained) learner."""
        return {**self.inner.config(), "sub_action_sizes": list(self.sub_action_sizes),
                "method": "joint"}

    @property
    def theta(self) -> np.ndarray:
        """The joint Theta, (F * J) x 1 (a copy); row f * J + j belongs to feature f, joint
        index j."""
        return self.inner.theta

    @property
    def omega(self) -> np.ndarray:
        """I/N (N x N): the joint learner has no relationship."""
        return self._omega.copy()

    @property
    def omega_inv(self) -> np.ndarray:
        """N I, the inverse of `omega`."""
        return np.eye(self.n_sub_actions) * self.n_sub_actions

    def set_parameters(self, theta: np.ndarray, omega: np.ndarray | None = None) -> None:
        """Warm start: set the joint Theta ((F * J) x 1); `omega` is ignored (I/N stays)."""
        self.inner.set_parameters(theta)

    def checked_hyper(self, name: str, value: Any) -> Any:
        """`Learner.checked_hyper` of the inner learner."""
        return self.inner.checked_hyper(name, value)

    def set_hyper(self, name: str, value: Any) -> None:
        """`Learner.set_hyper` of the inner learner (lambda2 is kept but has no effect)."""
        self.inner.set_hyper(name, value)

    # ----- acting -------------------------------------------------------------------------------

    def q_values(self, phi: np.ndarray) -> np.ndarray:
        """Q(s, j) for every joint index j, as a (1, J) array."""
        return self.inner.q_values(phi)

    def legal_array(self, masks: Any) -> np.ndarray:
        """(N, A) legal sub-action indices from masks (as `Learner.legal_array`)."""
        return self._legal(masks)

    def act(
        self,
        phi: np.ndarray,
        legal: np.ndarray | None = None,
        greedy: bool = False,
        rng: np.random.Generator | None = None,
        inner: Any = None,
    ) -> np.ndarray:
        """The composite action (N,) int of an epsilon-greedy joint action among the legal
        joint indices of `legal` (N, A) (`greedy=True`: epsilon 0; `rng` as `Learner.act`).
        `inner`: what acts for the inner learner (its compiled steps), else the inner learner."""
        joint_legal = None if legal is None else self.actions.legal(legal)
        j = (self.inner if inner is None else inner).act(phi, joint_legal, greedy=greedy,
                                                         rng=rng)
        return self.actions.composite(j[0])

    # ----- learning -----------------------------------------------------------------------------

    def joint_transition(self, tr: Transition) -> Transition:
        """The inner learner's transition of a composite one: joint indices, the summed
        reward, the joint legal mask of s'."""
        code = self.actions
        next_actions = None if tr.next_actions is None else np.array(
            [code.index(tr.next_actions)], np.intp)
        return Transition(tr.phi, np.array([code.index(tr.actions)], np.intp),
                          np.array([np.sum(tr.rewards)]), tr.next_phi, next_actions,
                          code.legal(tr.next_legal), tr.terminal)

    def joint_batch(self, batch: Transitions) -> Transitions:
        """The inner learner's batch of a composite one (checked by `check_batch`)."""
        batch = self.check_batch(batch)
        code = self.actions
        return Transitions(
            batch.phi, code.indices(batch.actions)[:, None], batch.rewards.sum(axis=1)[:, None],
            batch.next_phi, batch.terminal, code.legal_batch(batch.next_legal),
            None if batch.next_actions is None else code.indices(batch.next_actions)[:, None])

    def learned_rewards(self, rewards: np.ndarray) -> np.ndarray:
        """The inner learner's rewards of one step: of the summed reward (`joint_transition`)."""
        return self.inner.learned_rewards(np.array([np.sum(rewards)]))

    def update(self, transition: Transition, inner: Any = None) -> None:
        """Learn from one composite transition (as the joint one); `inner` as in `act`."""
        (self.inner if inner is None else inner).update(self.joint_transition(transition))

    def fit(self, batch: Transitions, **options: Any) -> JointLearner:
        """The inner learner's `fit` on the joint batch (options such as gtd's `epochs`
        passed on); returns self."""
        self.inner.fit(self.joint_batch(batch), **options)
        return self

    def check_batch(self, batch: Transitions) -> Transitions:
        """`Learner.check_batch` for the composite batch (N sub-actions): the checks only read
        the sizes, which this learner has as a `Learner` of N sub-actions has them."""
        return Learner.check_batch(self, batch)  # type: ignore[arg-type]

    # ----- checkpoints --------------------------------------------------------------------------

    def state_dict(self) -> dict[str, np.ndarray]:
        """The inner learner's state with this learner's config and Omega = I/N."""
        n = self.n_sub_actions
        return {**self.inner.state_dict(), "config": np.array(json.dumps(self.config())),
                "omega_vectors": np.eye(n), "omega_weights": np.full(n, 1.0 / n)}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore what `state_dict` returned (ValueError if it belongs to another learner)."""
        try:
            # a parameter newer than the checkpoint had its default (as `Learner` reads it)
            config = {**{spec.name: spec.default for spec in self.PARAMS},
                      **json.loads(str(state["config"]))}
        except KeyError as err:
            raise ValueError(f"checkpoint lacks the entry {err}") from None
        if config != self.config():
            raise ValueError(f"checkpoint is for learner {config}, not for {self.config()}")
        self.inner.load_state_dict({
            **state, "config": np.array(json.dumps(self.inner.config())),
            "omega_vectors": np.eye(1), "omega_weights": np.ones(1)})

    def __repr__(self) -> str:
        return (f"JointLearner({self.algo}, N={self.n_sub_actions}, F={self.n_features}, "
                f"J={self.joint_size})")
