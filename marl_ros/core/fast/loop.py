"""The whole-run kernels: training steps and greedy evaluation in compiled code, Python called
only between segments (at evaluation points and progress reports).

`train` is `marl_ros.core.agent.Agent.step` in the loop of the in-process runner
(`run_seed`): step the domain, choose a' in s' with the current Theta (before the update), learn
from (s, a, r, s', a'), and on the episode's end reset the domain and choose the first action of
the next one. `evaluate` is `greedy_evaluation`: greedy episodes on the evaluation copy of the
domain with its own generators (the caller passes them freshly made, as the protocol wants).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from marl_ros.core.fast import (
    cache,  # noqa: F401  (before the first cached function)
    sparse,
)
from marl_ros.core.fast.basis import phi_into
from marl_ros.core.fast.gtd import act, legal_indices, update
from marl_ros.core.fast.native import borrowed, numpy_sum
from marl_ros.core.fast.sims import sim_legal, sim_reset, sim_step

# row of a record: the observation, the rewards, then these three
RECORD_REWARD, RECORD_TERMINAL, RECORD_TRUNCATED = 0, 1, 2


class Lane(NamedTuple):
    """The agent's side of one run: current and next features and actions, the observation and
    rewards of the last step, the legal indices, and the count of ended episodes.

    Method joint (`marl_ros.core.joint`): the learner is the inner one of a single sub-action
    of J indices; it acts and learns in joint indices (`joint_*`, row j of `table` is the
    composite action of joint index j) while the domain steps with the composite actions. The
    other methods have J = 0 and never touch the `joint_*` arrays."""

    phi: np.ndarray  # (F,)
    next_phi: np.ndarray  # (F,)
    actions: np.ndarray  # int64 (N,)
    next_actions: np.ndarray  # int64 (N,)
    obs: np.ndarray  # (D,)
    rewards: np.ndarray  # (N,)
    legal: np.ndarray  # bool (N, A)
    episodes: np.ndarray  # int64 (1,)
    padding: np.ndarray  # bool (N, A): the indices each sub-action has
    table: np.ndarray  # int64 (J, N)
    joint_legal: np.ndarray  # bool (1, J)
    joint_actions: np.ndarray  # int64 (1,)
    joint_next: np.ndarray  # int64 (1,)
    joint_reward: np.ndarray  # (1,): the summed reward the joint learner learns from


def make_lane(n_features: int, padding: np.ndarray, state_dim: int,
              table: np.ndarray | None = None) -> Lane:
    """Zeroed arrays for one run with the sub-actions of `padding` (N, A) (their indices);
    `table` (J, N): the composite action of each joint index (method joint)."""
    n, a = padding.shape
    # copies: a read-only array (the joint table, a learner's padding) is another type to
    # numba, so another compile of every kernel
    table = np.zeros((0, n), np.int64) if table is None else np.array(table, np.int64)
    return Lane(np.zeros(n_features), np.zeros(n_features), np.zeros(n, np.int64),
                np.zeros(n, np.int64), np.zeros(state_dim), np.zeros(n),
                np.zeros((n, a), np.bool_), np.zeros(1, np.int64),
                np.array(padding, np.bool_), table,
                np.zeros((1, table.shape[0]), np.bool_), np.zeros(1, np.int64),
                np.zeros(1, np.int64), np.zeros(1))


@njit(cache=True, inline="always")  # see gtd._inlined
def _observe(sim_p, sim_s, basis, lane, phi):
    """phi(s) and the legal indices of the current state (joint: of the joint actions too:
    legal iff each of its sub-action indices is, as `JointActions.legal`)."""
    phi_into(basis, lane.obs, phi)
    lane.legal[:, :] = False
    sim_legal(sim_p, sim_s, lane.legal)
    legal_indices(lane.padding, lane.legal)
    table = lane.table
    for j in range(table.shape[0]):
        legal = True
        for i in range(table.shape[1]):
            legal = legal and lane.legal[i, table[j, i]]
        lane.joint_legal[0, j] = legal


@njit(cache=True, inline="always")
def _learner_legal(lane):
    """The legal array the learner acts and learns with: (N, A), or (1, J) for joint."""
    return lane.joint_legal if lane.table.shape[0] else lane.legal


@njit(cache=True, inline="always")
def _choose(td_p, td_s, sp, phi, epsilon, rng, work, lane, joint_out, actions):
    """`Agent`'s epsilon-greedy action into `actions` (N,) (joint: the joint index into
    `joint_out` (1,), and its composite action), in the learner's numerics."""
    joint = lane.table.shape[0] > 0
    out = joint_out if joint else actions
    if td_p.sparse:
        sparse.act(td_p, td_s, sp, work, phi, _learner_legal(lane), epsilon, rng, out)
    else:
        act(td_p, td_s.theta, phi, _learner_legal(lane), epsilon, rng, work.q, work.u, out)
    if joint:
        actions[:] = lane.table[joint_out[0]]


@njit(cache=True)
def begin_episode(sim_p, sim_s, basis, td_p, td_s, sp, work, lane, rng):
    """`env.reset()` then `Agent.begin_episode`: the first action of an episode."""
    sim_p, sim_s, basis, td_p = borrowed(sim_p), borrowed(sim_s), borrowed(basis), borrowed(td_p)
    td_s, sp, work, lane = borrowed(td_s), borrowed(sp), borrowed(work), borrowed(lane)
    sim_reset(sim_p, sim_s, lane.obs)
    _observe(sim_p, sim_s, basis, lane, lane.phi)
    _choose(td_p, td_s, sp, lane.phi, td_p.epsilon, rng, work, lane, lane.joint_actions,
            lane.actions)


@njit(cache=True)
def train(first, last, sim_p, sim_s, basis, td_p, td_s, sp, work, lane, env_rng, rng,
          record_every, records):
    """Training steps first..last (inclusive); with record_every > 0, the steps that are its
    multiples leave their observation, rewards, reward and flags in `records` (row
    step // record_every - 1). `sp`: the sparse numerics' state (`sparse.SparseState`), used
    when `td_p.sparse`."""
    # the tuples' arrays borrowed (`native.borrowed`): the caller holds them for the call
    sim_p, sim_s, basis, td_p = borrowed(sim_p), borrowed(sim_s), borrowed(basis), borrowed(td_p)
    td_s, sp, work, lane = borrowed(td_s), borrowed(sp), borrowed(work), borrowed(lane)
    n_obs, n = lane.obs.shape[0], lane.rewards.shape[0]
    joint = lane.table.shape[0] > 0
    # what the learner learns from: the composite step, or its joint twin (`joint_transition`)
    actions = lane.joint_actions if joint else lane.actions
    next_actions = lane.joint_next if joint else lane.next_actions
    rewards = lane.joint_reward if joint else lane.rewards
    legal = _learner_legal(lane)
    for step in range(first, last + 1):
        terminal, truncated, reward = sim_step(sim_p, sim_s, env_rng, lane.actions, lane.obs,
                                               lane.rewards)
        if record_every > 0 and step % record_every == 0:
            row = records[step // record_every - 1]
            row[:n_obs] = lane.obs
            row[n_obs:n_obs + n] = lane.rewards
            tail = row[n_obs + n:]
            tail[RECORD_REWARD] = reward
            tail[RECORD_TERMINAL] = 1.0 if terminal else 0.0
            tail[RECORD_TRUNCATED] = 1.0 if truncated else 0.0
        if terminal:
            lane.next_phi[:] = 0.0
            legal[:, :] = td_p.padding
        else:
            _observe(sim_p, sim_s, basis, lane, lane.next_phi)
            _choose(td_p, td_s, sp, lane.next_phi, td_p.epsilon, rng, work, lane,
                    lane.joint_next, lane.next_actions)
        if joint:
            lane.joint_reward[0] = numpy_sum(lane.rewards)
        if td_p.sparse:
            sparse.update(td_p, td_s, sp, work, lane.phi, actions, rewards, lane.next_phi,
                          next_actions, legal, terminal)
        else:
            update(td_p, td_s, work, lane.phi, actions, rewards, lane.next_phi, next_actions,
                   legal, terminal)
        if terminal or truncated:
            lane.episodes[0] += 1
            begin_episode(sim_p, sim_s, basis, td_p, td_s, sp, work, lane, rng)
        else:
            lane.phi[:] = lane.next_phi
            lane.actions[:] = lane.next_actions
            lane.joint_actions[:] = lane.joint_next


@njit(cache=True)
def evaluate(sim_p, sim_s, basis, td_p, td_s, sp, work, lane, env_rng, ties_rng, cap, returns,
             lengths, reached):
    """`greedy_evaluation`: len(returns) greedy episodes of at most `cap` steps; per episode the
    return (numpy's sum of each step's rewards, added up), the length, and 1 in `reached` when
    it ended by the cap (no terminal state), else 0."""
    sim_p, sim_s, basis, td_p = borrowed(sim_p), borrowed(sim_s), borrowed(basis), borrowed(td_p)
    td_s, sp, work, lane = borrowed(td_s), borrowed(sp), borrowed(work), borrowed(lane)
    for episode in range(returns.shape[0]):
        sim_reset(sim_p, sim_s, lane.obs)
        total, count = 0.0, 0
        while True:
            _observe(sim_p, sim_s, basis, lane, lane.phi)
            _choose(td_p, td_s, sp, lane.phi, 0.0, ties_rng, work, lane, lane.joint_actions,
                    lane.actions)
            terminal, truncated, _ = sim_step(sim_p, sim_s, env_rng, lane.actions, lane.obs,
                                              lane.rewards)
            total += numpy_sum(lane.rewards)
            count += 1
            if terminal or truncated or count >= cap:
                break
        returns[episode] = total
        lengths[episode] = count
        reached[episode] = 0 if terminal else 1


# ----- single calls (the tests, and whoever steps a compiled domain from Python) -------------


@njit(cache=True)
def fold(td_p, td_s, sp):
    """The sparse numerics' Theta into `td_s.theta` (`sparse.fold`); nothing when exact."""
    if td_p.sparse:
        sparse.fold(td_s.theta, sp, td_p.learns_omega)


@njit(cache=True)
def domain_reset(sim_p, sim_s, obs):
    """`env.reset()`'s physics: the first observation into `obs`."""
    sim_reset(sim_p, sim_s, obs)


@njit(cache=True)
def domain_legal(sim_p, sim_s, legal):
    """`env.valid_mask()` as a bool (N, A) array (padding left False)."""
    legal[:, :] = False
    sim_legal(sim_p, sim_s, legal)


@njit(cache=True)
def domain_step(sim_p, sim_s, rng, actions, obs, rewards):
    """`env.step(actions)`: (terminal, truncated, reward), observation and rewards in place."""
    return sim_step(sim_p, sim_s, rng, actions, obs, rewards)


@njit(cache=True)
def features(basis, state, phi):
    """phi(state) into `phi`."""
    phi_into(basis, state, phi)
