"""The learners by name: linear multi-action learners with the relationship regularizer of the
paper (Eq. 8-11). `make_learner(algo, method, ...)` builds one; `learner_params(algo)` lists its
validated hyper-parameters.

Algorithms (`algo`):

- `gtd` (Algorithm 4, Eq. 10) and `gq` (Greedy-GQ): `marl_ros.core.td`, which also holds the
  TD kernel the seed batches share and the regularizer step (explicit, implicit, auto).
- `lspi` (Algorithm 3, Eq. 8) and `lstdq`: `marl_ros.core.lspi`.

Methods (`method`): `mar` learns Omega; `independent` freezes Omega at I/N; `plain` sets
lambda2 = 0 (`marl_ros.core.learner_base`, which holds what every learner shares: Theta, Omega,
acting, checkpoints); `joint` is one Q over the product of the sub-action indices on the summed
reward, with no relationship (`marl_ros.core.joint.JointLearner`, around the same algorithm).
Acting (epsilon-greedy among the legal indices, drawing a fixed number of uniforms) is
`marl_ros.core.acting`; the transition records are `marl_ros.core.transitions`.

Numerical safety: inputs are checked to be finite; a TD update whose TD error is not finite is
rejected (`n_rejected` counts it), so NaN never enters Theta or Omega.
"""

from __future__ import annotations

from typing import Any

from marl_ros.core.joint import JointLearner
from marl_ros.core.learner_base import METHODS, Hyper, Learner
from marl_ros.core.lspi import LSPI, LSTDQ
from marl_ros.core.td import GTD, GreedyGQ

__all__ = ["ALGOS", "METHODS", "learner_params", "make_learner"]
_CLASSES: dict[str, type[Learner]] = {"gtd": GTD, "gq": GreedyGQ, "lspi": LSPI, "lstdq": LSTDQ}
ALGOS = tuple(_CLASSES)


def make_learner(
    algo: str,
    method: str = "mar",
    n_features: int = 1,
    sub_action_sizes: tuple[int, ...] | list[int] = (1,),
    gamma: float = 0.9,
    seed: int = 0,
    **hyper: Any,
) -> Learner | JointLearner:
    """A learner by name: `algo` in ALGOS, `method` in METHODS, the feature length F, the
    sub-action sizes, the discount, the run seed and the algorithm's hyper-parameters (see each
    class's PARAMS). Bad values raise ValueError naming the parameter and its range. Method
    `joint` gives a `JointLearner` around `algo`."""
    cls = _CLASSES.get(algo) if isinstance(algo, str) else None
    if cls is None:
        raise ValueError(f"parameter 'algo' must be one of {', '.join(ALGOS)}, got {algo!r}")
    if method == "joint":
        return JointLearner(cls, n_features, sub_action_sizes, gamma, seed, **hyper)
    return cls(n_features, sub_action_sizes, gamma, seed, method=method, **hyper)


def learner_params(algo: str) -> tuple[Hyper, ...]:
    """The validated hyper-parameters of `algo` (for ROS parameter descriptors and docs)."""
    if algo not in _CLASSES:
        raise ValueError(f"parameter 'algo' must be one of {', '.join(ALGOS)}, got {algo!r}")
    return _CLASSES[algo].PARAMS
