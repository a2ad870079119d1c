"""What every learner shares: the validated hyper-parameters common to all algorithms, the run
seed's generator, Theta and Omega, acting, warm starts and checkpoints (`Learner`). The
algorithms are in `marl_ros.core.td` (gtd, gq) and `marl_ros.core.lspi` (lspi, lstdq);
`marl_ros.core.learners.make_learner` builds one by name.

N sub-actions; sub-action i has `Q_i(s, a_i) = theta_i . phi_i(s, a_i)` with
`phi_i(s, a_i) = phi(s) (x) e_{a_i}` (see `marl_ros.core.features`). `theta` is the paper's d x N
Theta (d = F * A, A the largest sub-action size; row f * A + a belongs to feature f, index a).
`omega` is the N x N relationship. Initially Theta = 0 and Omega = I/N.

Methods (`method`): `mar` learns Omega; `independent` freezes Omega at I/N (same regularization
strength, no learned relationship: the fair ablation); `plain` sets lambda2 = 0; `joint` is one
Q over the joint actions (`marl_ros.core.joint`, built by `make_learner`, not by these classes).

Randomness: a learner's only randomness is its own generator, `learner_rng(seed)` =
`numpy.random.default_rng(SeedSequence(seed, spawn_key=(0,)))` (stream 0 of the seed; see
`marl_ros.core.agent` for the whole seeding protocol).
"""

from __future__ import annotations

import json
import numbers
from typing import Any, ClassVar

import numpy as np

from marl_ros.core import omega as om
from marl_ros.core.acting import LegalMasks, epsilon_greedy, padding_mask
from marl_ros.core.params import ParamSpec, validate_all
from marl_ros.core.transitions import Transition, Transitions

METHODS = ("mar", "independent", "plain", "joint")
# What a sub-action learns from: its own reward, or the sum over the sub-actions (a team reward:
# a decomposed learner then values its part of a joint success, see `learning_rewards`).
REWARD_MODES = ("own", "summed")
LEARNER_STREAM = 0  # spawn key of the learner's generator under the run seed


def learning_rewards(rewards: np.ndarray, mode: str, scale: float) -> np.ndarray:
    """The rewards a learner learns from (the last axis indexes the sub-actions): with `mode`
    "summed" every sub-action gets the sum over the sub-actions (the team reward), then all
    are multiplied by `scale`; "own" and scale 1 return `rewards` itself (Algorithm 4).

    Why summed: on PST a UAV's own reward charges it the fuel of a trip whose pay-off, the
    surveillance reward, needs a partner too, and the crash penalty of a partner it strands is
    not its own; with the team reward each Q_i values what its action does for the team."""
    if mode == "summed":
        rewards = np.broadcast_to(rewards.sum(axis=-1, keepdims=True), rewards.shape)
    return rewards * scale if scale != 1.0 else rewards


def learner_rng(seed: int) -> np.random.Generator:
    """The learner's generator for run seed `seed` (stream 0 of `SeedSequence(seed)`)."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(LEARNER_STREAM,)))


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
    Hyper("rewards", str, "own", "what each sub-action learns from: its own reward (the "
          "paper's form) or the sum over sub-actions (a team reward)", choices=REWARD_MODES),
    Hyper("reward_scale", float, 1.0, "the rewards are multiplied by this before learning "
          "(their numeric range; see marl_ros.core.td for what it does not change)",
          0.0, low_open=True),
)


class Learner:
    """Common part: Theta, Omega, acting, the relationship, checkpoints. Use `make_learner`.

    Subclasses learn (`update`, `fit`); they may keep Theta, Omega and the counters elsewhere
    (the TD learners keep them in a `TDState`) by overriding `_init_arrays` and providing the
    same attributes (`_theta`, `_rel`, `n_updates`, `n_rejected`, `n_omega_updates`,
    `last_td_error`)."""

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
        if self.hyper["method"] == "joint":
            raise ValueError("method 'joint' is a JointLearner: build it with make_learner")
        for key, value in self.hyper.items():
            setattr(self, key, value)
        om.check_omega_params(self.omega_eps, self.omega_floor, len(sizes))

        self.n_sub_actions = len(sizes)
        self.n_indices = max(sizes)
        self.padding_legal = padding_mask(sizes)  # (N, A)
        self.padding_legal.flags.writeable = False
        self._legal = LegalMasks(sizes, self.padding_legal)
        # Theta entries of padding indices are not parameters: they stay 0 (None: no padding).
        keep = np.tile(self.padding_legal.T, (self.n_features, 1))
        self._keep: np.ndarray | None = None if keep.all() else keep.astype(float)
        self.rng = learner_rng(self.seed)
        self.lambda2_eff = 0.0 if self.method == "plain" else self.lambda2
        # Counts the changes made from outside `update` (set_hyper, set_parameters,
        # load_state_dict): whoever keeps something derived from the state checks it.
        self.revision = 0
        self._init_arrays()

    def _init_arrays(self) -> None:
        """Theta = 0, Omega = I/N and the counters at zero (subclasses may store them
        elsewhere)."""
        n = self.n_sub_actions
        self._theta = np.zeros((self.n_features * self.n_indices, n))
        self._rel = om.identity_relationship(n)
        self.n_updates = 0
        self.n_rejected = 0
        self.n_omega_updates = 0
        self.last_td_error = np.zeros(n)

    # ----- parameters --------------------------------------------------------------------------

    @classmethod
    def validate_hyper(cls, hyper: dict[str, Any]) -> dict[str, Any]:
        """All of the class's hyper-parameters, defaults filled in, each validated."""
        return validate_all(cls.PARAMS, hyper, f"learner '{cls.algo}'")

    #: hyper-parameters `set_hyper` may change on a built learner (the others shape it)
    RUNTIME_HYPER: ClassVar[tuple[str, ...]] = ("epsilon", "lambda1", "lambda2")

    def checked_hyper(self, name: str, value: Any) -> Any:
        """`value` validated for hyper-parameter `name` as `set_hyper` takes it; ValueError
        naming the parameter and its range, or saying that it cannot change."""
        specs = {spec.name: spec for spec in self.PARAMS}
        if name not in specs:
            raise ValueError(f"unknown parameter {name!r} for learner '{self.algo}'; valid "
                             f"parameters: {', '.join(specs)}")
        if name not in self.RUNTIME_HYPER:
            raise ValueError(f"parameter '{name}' cannot change on a built learner (it is "
                             f"fixed when the learner is built); these can: "
                             f"{', '.join(self.RUNTIME_HYPER)}")
        return specs[name].validate(value)

    def set_hyper(self, name: str, value: Any) -> None:
        """Change hyper-parameter `name` (one of RUNTIME_HYPER) from the next step on, as if
        the learner had been built with it: revalidated (`checked_hyper`), and what is
        computed from it (lambda2_eff, the TD learners' regularizer step) refreshed; Theta,
        Omega and the generator are kept."""
        value = self.checked_hyper(name, value)
        self.hyper[name] = value
        setattr(self, name, value)
        self.lambda2_eff = 0.0 if self.method == "plain" else self.lambda2
        self._hyper_changed()
        self.revision += 1

    def _hyper_changed(self) -> None:
        """Recompute what is cached from the hyper-parameters (subclasses)."""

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
        """Omega^-1 (N x N), from Omega's eigendecomposition."""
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
        self.revision += 1

    def _refresh(self) -> None:
        """Recompute what is cached from Theta and Omega (subclasses)."""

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

    def learned_rewards(self, rewards: np.ndarray) -> np.ndarray:
        """The rewards of one step as this learner learns from them (`learning_rewards`:
        `rewards`, `reward_scale`): what bounds its Q-values (`DivergenceWatch`)."""
        return learning_rewards(np.asarray(rewards, float), self.rewards, self.reward_scale)

    # ----- learning (subclasses) -----------------------------------------------------------------

    def update(self, transition: Transition) -> None:
        """Learn from one transition (s, a, r, s', a') given in feature space."""
        raise NotImplementedError

    def fit(self, batch: Transitions) -> Learner:
        """Learn from a batch of transitions (offline); returns self."""
        raise NotImplementedError

    def check_batch(self, batch: Transitions) -> Transitions:
        """The batch with its fields as arrays of the right dtype (ValueError naming the field
        if a shape, a value or an index is wrong)."""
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
            # a parameter newer than the checkpoint had its default (the behaviour then)
            config = {**{spec.name: spec.default for spec in self.PARAMS},
                      **json.loads(str(state["config"]))}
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
        self.revision += 1

    def _after_load(self, state: dict[str, np.ndarray]) -> None:
        """Subclass hook: restore the rest and recompute cached matrices."""

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(method={self.method!r}, N={self.n_sub_actions}, "
            f"F={self.n_features}, A={self.n_indices})"
        )


def _as_seq(value: Any) -> list[Any]:
    if isinstance(value, int | np.integer):
        return [value]
    return list(value)


def _check_count(name: str, value: Any) -> int:
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"parameter '{name}' must be a positive integer, got {value!r}")
    return int(value)
