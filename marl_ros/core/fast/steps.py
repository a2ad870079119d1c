"""One transition at a time in compiled code, for a learner that Python drives step by step (the
learner node: each step waits for a message, so the whole-run loops of `loop` do not apply).

    steps = CompiledSteps(learner)       # a gtd or gq learner (`steps_problem` says if not)
    agent.steps = steps                  # Agent calls steps.act / steps.update instead

`act(phi, legal)` is `Learner.act` (Q = phi Theta, N (A + 1) uniforms from the learner's own
generator, epsilon-greedy) and `update(transition)` is `GTD.update` (`gtd.update`: Eq. 10, Eq. 11
when due, the counters). Both work on the learner's own arrays: the compiled state is made of
views into its `td_state` (the counters are read and written around each update), so the
learner is always current and a run may switch between the two paths at any step and stay
bit-identical (`test_fast_steps.py`). A change made from outside (`set_hyper`,
`set_parameters`, a checkpoint: the learner's `revision`) re-binds before the next call.

Why a StructRef: numba unboxes a NamedTuple argument field by field and a numpy Generator
through its Python attributes, about 10-20 us per call, more than the work. The learner's
parameters, state, work arrays and generator are bound once in a StructRef (unboxed as one
pointer), so a call costs about 1 us plus the work; its kernels are cached on disk like the
rest (`cache`). `warm_up()` compiles them (or loads them) on a throw-away learner.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numba import njit, types
from numba.experimental import structref

from marl_ros.core import td as ref
from marl_ros.core.fast import (
    cache,  # noqa: F401  (before the first cached function)
    options_problem,
)
from marl_ros.core.fast.gtd import (
    EPISODES,
    OMEGA_UPDATES,
    REJECTED,
    UPDATES,
    GTDState,
    act,
    holds_negative_zero,
    pack,
    update,
)
from marl_ros.core.fast.native import borrowed, vec_mat
from marl_ros.core.joint import JointLearner
from marl_ros.core.transitions import Transition, Transitions


@structref.register
class BoundType(types.StructRef):
    """The numba type of `Bound`."""

    def preprocess_fields(self, fields: Any) -> tuple[tuple[str, Any], ...]:
        """Plain (not literal) field types, so that every learner shares one compiled type."""
        return tuple((name, types.unliteral(typ)) for name, typ in fields)


class Bound(structref.StructRefProxy):
    """A learner's compiled parameters (`GTDParams`), state (`GTDState`), work arrays and
    generator, passed to the kernels as one object."""

    def __new__(cls, params: Any, tdstate: Any, work: Any, rng: np.random.Generator) -> Any:
        # numba's own constructor is an uncached njit, compiled again by every process (about
        # 2 s of a learner node's start on a 2-core VM): this one is cached like the kernels
        return _new_bound(params, tdstate, work, rng)


structref.define_proxy(Bound, BoundType, ["params", "tdstate", "work", "rng"])


@njit(cache=True)
def _new_bound(params, tdstate, work, rng):
    return Bound(params, tdstate, work, rng)


@njit(cache=True)
def _act(bound, phi, legal, actions):
    """`Learner.act` with the learner's epsilon and generator."""
    p, st, w = borrowed(bound.params), borrowed(bound.tdstate), borrowed(bound.work)
    act(p, st.theta, phi, legal, p.epsilon, bound.rng, w.q, w.u, actions)


@njit(cache=True)
def _update(bound, phi, actions, rewards, next_phi, next_actions, legal, terminal, updates,
            rejected, omega_updates, episodes):
    """`GTD.update`. Q(s', .) is recomputed (the same product `act` made with the same Theta,
    so the same bits): the update never depends on which call acted last. The counters are
    the learner's own (1,) arrays, read before and written after."""
    # the tuples' arrays borrowed (`native.borrowed`): `bound` holds them for the call
    p, st, w = borrowed(bound.params), borrowed(bound.tdstate), borrowed(bound.work)
    c = st.counters
    c[UPDATES], c[REJECTED] = updates[0], rejected[0]
    c[OMEGA_UPDATES], c[EPISODES] = omega_updates[0], episodes[0]
    if not terminal:
        vec_mat(next_phi, st.theta.reshape((p.f, p.a * p.n)), w.q)
    update(p, st, w, phi, actions, rewards, next_phi, next_actions, legal, terminal)
    updates[0], rejected[0] = c[UPDATES], c[REJECTED]
    omega_updates[0], episodes[0] = c[OMEGA_UPDATES], c[EPISODES]


@njit(cache=True)
def _update_rows(bound, phi, actions, rewards, next_phi, next_actions, legal, terminal, updates,
                 rejected, omega_updates, episodes):
    """`_update` of every row of a batch, in order (offline learning: one call a chunk)."""
    for t in range(phi.shape[0]):
        _update(bound, phi[t], actions[t], rewards[t], next_phi[t], next_actions[t], legal[t],
                terminal[t], updates, rejected, omega_updates, episodes)


def _kernel_array(values: Any, dtype: Any) -> np.ndarray:
    """`values` as a writable C-contiguous array of `dtype` (copied only if it is not one):
    the one array type the cached kernels are compiled for."""
    return np.require(values, dtype, ["C", "W"])


def steps_problem(learner: Any) -> str | None:
    """None when `compiled_steps(learner)` can run, else why not."""
    if isinstance(learner, JointLearner):
        return steps_problem(learner.inner)
    if type(learner) not in (ref.GTD, ref.GreedyGQ):
        return f"the compiled steps run gtd and gq learners, not {type(learner).__name__}"
    # one sub-action: numpy's products with a 1 x 1 Omega take other BLAS routines; `plain`
    # (joint's inner learner) has none of them, only the gemv of Q and element-wise arithmetic
    if learner.n_sub_actions < 2 and learner.method != "plain":
        return "one sub-action: numpy's products take other BLAS routines"
    return options_problem(learner.hyper)


def compiled_steps(learner: Any, perturb: tuple[int, float] | None = None) -> Any:
    """The compiled steps of a gtd or gq learner, method joint's included (see `steps_problem`
    for what qualifies)."""
    if isinstance(learner, JointLearner):
        return JointSteps(learner, perturb)
    return CompiledSteps(learner, perturb)


class CompiledSteps:
    """`act` and `update` of one gtd or gq learner in compiled code (see the module
    docstring); anything else (greedy acting, another generator) is the learner's own."""

    def __init__(self, learner: ref.GTD, perturb: tuple[int, float] | None = None) -> None:
        """`perturb=(k, rel)` (tests only): after update k, Theta's largest entry is scaled by
        1 + rel (`gtd.pack`), which the equality tests must see."""
        problem = steps_problem(learner)
        if problem is None and isinstance(learner, JointLearner):
            problem = "a joint learner's compiled steps are JointSteps (compiled_steps)"
        if problem is not None:
            raise ValueError(f"no compiled steps for this learner: {problem}")
        self.learner = learner
        n, a, f = learner.n_sub_actions, learner.n_indices, learner.n_features
        # the kernels' argument buffers: always writable and contiguous (one compiled type)
        self._legal = np.zeros((n, a), np.bool_)
        self._phi, self._next_phi = np.zeros(f), np.zeros(f)
        self._actions, self._next_actions = np.zeros(n, np.int64), np.zeros(n, np.int64)
        self._rewards = np.zeros(n)
        self._perturb = (-1, 0.0) if perturb is None else perturb
        self._bind()

    def _bind(self) -> None:
        learner = self.learner
        ts = learner.td_state
        params, copied, work = pack(learner, *self._perturb)
        state = GTDState(  # views into the learner's arrays, except step_scalar and counters
            ts.theta[0], ts.vectors_t[0].reshape(-1), ts.weights[0], ts.step_matrices[0],
            copied.step_scalar, ts.explicit[:1], copied.counters, ts.last_td_error[0],
            copied.secondary if ts.secondary is None else ts.secondary[0], copied.signed_zero)
        self._bound = Bound(params, state, work, learner.rng)
        self._bound_to = (learner.revision, learner.td_params, ts, learner.rng)
        self._signed_zero = copied.signed_zero
        self._updated_to = self._update_count()

    def _update_count(self) -> int:
        ts = self.learner.td_state
        return int(ts.n_updates[0]) + int(ts.n_rejected[0])

    def _current(self) -> Bound:
        learner = self.learner
        bound_to = self._bound_to
        if (learner.revision != bound_to[0] or learner.td_params is not bound_to[1]
                or learner.td_state is not bound_to[2] or learner.rng is not bound_to[3]):
            self._bind()
        return self._bound

    def act(self, phi: np.ndarray, legal: np.ndarray | None = None, greedy: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        """`Learner.act`: compiled for the learner's own epsilon-greedy draw."""
        learner = self.learner
        if greedy or rng is not None:
            return learner.act(phi, legal, greedy, rng)
        bound = self._current()
        np.copyto(self._phi, phi)
        np.copyto(self._legal, learner.padding_legal if legal is None else legal)
        actions = np.empty(learner.n_sub_actions, np.int64)
        _act(bound, self._phi, self._legal, actions)
        return actions

    def update(self, transition: Transition) -> None:
        """`GTD.update` of one transition."""
        tr = transition
        if tr.next_actions is None and not tr.terminal and self.learner.target == "sarsa":
            self.learner.update(tr)  # no a': gtd takes the greedy target (`td.td_errors`)
            return
        bound = self._current()
        ts = self.learner.td_state
        seen = self._update_count()
        if seen != self._updated_to:
            # another path updated the learner since our last update: whether Theta or w hold
            # -0.0 (`gtd.add_to_block`) is recomputed, as `gtd.pack` does
            self._signed_zero[0] = holds_negative_zero(ts)
        np.copyto(self._phi, tr.phi)
        np.copyto(self._actions, tr.actions)
        np.copyto(self._rewards, tr.rewards)
        np.copyto(self._next_phi, tr.next_phi)
        if tr.next_actions is not None:
            np.copyto(self._next_actions, tr.next_actions)
        np.copyto(self._legal, tr.next_legal)
        _update(bound, self._phi, self._actions, self._rewards, self._next_phi,
                self._next_actions, self._legal, bool(tr.terminal), ts.n_updates,
                ts.n_rejected, ts.n_omega_updates, ts.n_episodes)
        self._updated_to = seen + 1  # an update is counted as done or as rejected

    def update_batch(self, batch: Transitions) -> None:
        """`update` of each transition of `batch` in order (`GTD.fit` for one epoch), in one
        compiled call; one by one when SARSA lacks the next actions (`update`'s fallback)."""
        learner = self.learner
        batch = learner.check_batch(batch)
        if batch.next_actions is None and learner.target == "sarsa":
            for t in range(len(batch)):
                self.update(batch[t])
            return
        bound = self._current()
        ts = learner.td_state
        if self._update_count() != self._updated_to:  # as in `update`
            self._signed_zero[0] = holds_negative_zero(ts)
        next_actions = batch.next_actions if batch.next_actions is not None else np.zeros(
            batch.actions.shape, np.int64)
        _update_rows(bound, _kernel_array(batch.phi, np.float64),
                     _kernel_array(batch.actions, np.int64),
                     _kernel_array(batch.rewards, np.float64),
                     _kernel_array(batch.next_phi, np.float64),
                     _kernel_array(next_actions, np.int64),
                     _kernel_array(batch.next_legal, np.bool_),
                     _kernel_array(batch.terminal, np.bool_), ts.n_updates, ts.n_rejected,
                     ts.n_omega_updates, ts.n_episodes)
        self._updated_to = self._update_count()


class JointSteps:
    """`act` and `update` of a joint learner (`JointLearner`): its own mapping between joint
    indices and composite actions, with its inner learner's `CompiledSteps`."""

    def __init__(self, learner: JointLearner, perturb: tuple[int, float] | None = None
                 ) -> None:
        self.learner = learner
        self.inner = CompiledSteps(learner.inner, perturb)

    def act(self, phi: np.ndarray, legal: np.ndarray | None = None, greedy: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        """`JointLearner.act`, the inner learner's part compiled."""
        return self.learner.act(phi, legal, greedy, rng, inner=self.inner)

    def update(self, transition: Transition) -> None:
        """`JointLearner.update`, the inner learner's part compiled."""
        self.learner.update(transition, inner=self.inner)

    def update_batch(self, batch: Transitions) -> None:
        """`JointLearner.fit` for one epoch: the inner learner's compiled updates of the joint
        batch."""
        self.inner.update_batch(self.learner.joint_batch(batch))


def warm_up() -> float:
    """Compile (or load from the cache) the kernels on a throw-away learner; the seconds it
    took. Every gtd and gq learner then runs them without compiling."""
    from marl_ros.core.learners import make_learner

    started = time.perf_counter()
    for algo in ("gtd", "gq"):
        learner = make_learner(algo, "mar", n_features=2, sub_action_sizes=[2, 2], gamma=0.9,
                               seed=0)
        steps = CompiledSteps(learner)
        phi = np.array([1.0, 0.5])
        legal = np.ones((2, 2), bool)
        actions = steps.act(phi, legal)
        steps.update(Transition(phi, actions, np.ones(2), phi, actions, legal, False))
        two = np.stack([actions, actions])
        steps.update_batch(Transitions(np.stack([phi, phi]), two, np.ones((2, 2)),
                                       np.stack([phi, phi]), np.array([False, True]),
                                       np.stack([legal, legal]), two))
    return time.perf_counter() - started

