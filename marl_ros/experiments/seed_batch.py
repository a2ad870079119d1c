"""Many seeds of one GTD run as one computation over a leading seed axis: the reproduction's
runner. `run_seeds(cfg, method, seeds)` returns exactly `[run_seed(cfg, method, s) for s in
seeds]` (the same records, Omegas and Theta, bit for bit; test_seed_batch.py checks it), several
times faster, because numpy's fixed cost per call is paid once per step for all seeds instead of
once per seed.

Why it is the same computation:

- every seed keeps its own `GTD` learner (its generator, counters, Omega, regularizer step),
  whose Theta is one slice of a stacked (S, d, N) array; `SeedBatch.update` applies the same
  numpy operations as `GTD.update` to the whole stack (a stacked matmul gives each slice the
  same BLAS call as the 2-D product; element-wise operations are exact per element);
- the random draws are made per seed, from the seed's own generators, in the order of the
  per-seed protocol (`marl_ros.core.agent`): the next action before the update, then the first
  action of a new episode;
- domains and features stay per seed (they are Python objects with their own generators);
- evaluation (`evaluate_greedy_lanes`) runs one lane per seed through `evaluate_greedy`'s
  protocol: the lane's own evaluation domain and tie-break generator, re-created at every
  evaluation.

Only the `gtd` learner is batched (the paper's TD experiments); `batchable(cfg)` says whether a
run configuration qualifies, and the reproduction runs the others (LSPI) one seed at a time.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from scipy.linalg.lapack import dsyev

from marl_ros.core import omega as om
from marl_ros.core.agent import evaluation_rng, evaluation_seed
from marl_ros.core.features import Features
from marl_ros.core.learners import (
    AUTO_EXPLICIT_LIMIT,
    GTD,
    LegalMasks,
    epsilon_greedy_arrays,
    greedy_values,
)
from marl_ros.experiments.runs import SeedRun, build_agent, evaluation_points, make_env


def batchable(cfg: Mapping[str, Any]) -> bool:
    """Whether `run_seeds` can run this configuration (the `gtd` learner)."""
    return cfg.get("algo") == "gtd"


def _stacked_product(phi: np.ndarray, t2: np.ndarray) -> np.ndarray:
    """phi (S, F) times t2 (S, F, K), slice by slice: (S, K), each row equal to phi[s] @ t2[s]."""
    return np.matmul(phi[:, None, :], t2)[:, 0, :]


class SeedBatch:
    """S `GTD` learners of one configuration (they differ only in their seed) updated together.
    Their Theta arrays become slices of `self.theta` (S, d, N); their counters, Omega and
    regularizer step are kept here as arrays while the batch runs and written back by
    `finish()`, after which each learner is a complete, usable learner again."""

    def __init__(self, learners: Sequence[GTD]) -> None:
        if not learners:
            raise ValueError("a seed batch needs at least one learner")
        first = learners[0]
        for learner in learners:
            if type(learner) is not GTD:
                raise ValueError(f"only gtd learners can be batched, got {learner!r}")
            if {**learner.config(), "seed": 0} != {**first.config(), "seed": 0}:
                raise ValueError("batched learners must share every parameter but the seed")
        self.learners = list(learners)
        self.n_seeds = count = len(learners)
        self.n_sub_actions = n = first.n_sub_actions
        self.n_indices = a = first.n_indices
        f = first.n_features
        self.theta = np.stack([learner._theta for learner in learners])  # (S, d, N)
        for s, learner in enumerate(learners):
            learner._theta = self.theta[s]
            learner._bind_views()
        self._t2 = self.theta.reshape(count, f, a * n)
        self._flat = self.theta.reshape(-1)
        # flat index of entry (s, f * A, 0): seed s's block of feature f
        self._block_starts = (np.arange(count)[:, None] * (f * a * n)
                              + np.arange(f)[None, :] * (a * n))
        self._cols = np.arange(n)
        self._all = np.arange(count)
        self.epsilon, self.alpha, self.gamma = first.epsilon, first.alpha, first.gamma
        self.lambda1, self.lambda2 = first.lambda1, first.lambda2_eff
        self.sarsa = first.target == "sarsa"
        self.keep = first._keep
        self.learns_omega = first.method == "mar"
        self.omega_every = first.omega_every
        self.omega_eps, self.omega_floor = first.omega_eps, first.omega_floor
        self.step_setting = first.regularizer_step
        self.n_updates = np.array([learner.n_updates for learner in learners])
        self.n_rejected = np.array([learner.n_rejected for learner in learners])
        self.n_omega_updates = np.array([learner.n_omega_updates for learner in learners])
        self.last_td_error = np.stack([learner.last_td_error for learner in learners])
        # Omega = V diag(w) V^T per seed; V's slices keep the column-major layout in which LAPACK
        # returns V and the per-seed learner holds it (products see the same memory layout).
        self._vectors_t = np.stack([learner._rel.vectors.T for learner in learners])
        self.vectors = self._vectors_t.transpose(0, 2, 1)
        self.weights = np.stack([learner._rel.weights for learner in learners])
        # The regularizer step (GTD._refresh_step): a scalar common to all seeds (plain,
        # independent, lambda2 = 0) or one N x N matrix and mode per seed.
        self.scalar_step = first._step_scalar is not None
        if self.scalar_step:
            self.step_scalar = first._step_scalar
            self.explicit_all = first.step_mode == "explicit"
        else:
            self.step_matrices = np.stack([learner._step_matrix for learner in learners])
            self.explicit = np.array([learner.step_mode == "explicit" for learner in learners])

    def act(self, phi: np.ndarray, legal: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Epsilon-greedy composite actions (len(rows), N) of the seeds `rows` in states phi
        (len(rows), F) with legal indices (len(rows), N, A): `Learner.act` per seed."""
        n, a = self.n_sub_actions, self.n_indices
        t2 = self._t2 if len(rows) == self.n_seeds else self._t2[rows]
        q = _stacked_product(phi, t2).reshape(len(rows), a, n).transpose(0, 2, 1)
        u = np.stack([self.learners[s].rng.random(n * (a + 1)) for s in rows.tolist()])
        return epsilon_greedy_arrays(q, legal, self.epsilon, u)

    def omega(self, seed_index: int) -> np.ndarray:
        """The current Omega of one seed (`Learner.omega`)."""
        return om.Relationship(self.vectors[seed_index], self.weights[seed_index]).omega

    def update(
        self,
        phi: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_phi: np.ndarray,
        next_actions: np.ndarray,
        next_legal: np.ndarray,
        terminal: np.ndarray,
    ) -> None:
        """One `GTD.update` per seed, all seeds at once: arrays with a leading seed axis
        (next_phi zero and next_actions ignored where terminal)."""
        n = self.n_sub_actions
        q_sa = np.take_along_axis(_stacked_product(phi, self._t2), actions * n + self._cols, 1)
        q_next = _stacked_product(next_phi, self._t2)
        if self.sarsa:
            target = np.take_along_axis(q_next, next_actions * n + self._cols, 1)
        else:
            _, target = greedy_values(
                q_next.reshape(self.n_seeds, self.n_indices, n).transpose(0, 2, 1), next_legal)
        delta = np.where(terminal[:, None], rewards - q_sa,
                         rewards + self.gamma * target - q_sa)
        steps = self.alpha * delta
        accepted = np.isfinite(steps).all(axis=1)
        if accepted.all():
            rows = self._all
        else:
            self.n_rejected += ~accepted
            rows = np.flatnonzero(accepted)
            if not len(rows):
                return
        self.last_td_error[rows] = delta[rows]
        if self.scalar_step:
            explicit = rows if self.explicit_all else rows[:0]
            implicit = rows[:0] if self.explicit_all else rows
        else:
            explicit, implicit = rows[self.explicit[rows]], rows[~self.explicit[rows]]
        self._regularize(explicit)  # Eq. 10 with the old Theta in both terms
        # The TD part touches one block per column: entry (s, f * A + a_i, i) gets
        # steps[s, i] * phi[s, f], all seeds and columns in one gather-add-scatter (the
        # entries are distinct).
        where = self._block_starts[rows][:, None, :] + (actions[rows] * n + self._cols)[:, :, None]
        self._flat[where] += steps[rows][:, :, None] * phi[rows][:, None, :]
        self._regularize(implicit)  # proximal step after the TD part
        self.n_updates[rows] += 1
        if self.learns_omega:
            due = rows[self.n_updates[rows] % self.omega_every == 0]
            if len(due):
                self._update_omega(due)

    def _regularize(self, rows: np.ndarray) -> None:
        """`GTD._regularize` for the seeds `rows`: Theta <- Theta R (a scalar, or N x N)."""
        if not len(rows):
            return
        whole = len(rows) == self.n_seeds
        if self.scalar_step:
            if self.step_scalar != 1.0:
                if whole:
                    self.theta *= self.step_scalar
                else:
                    self.theta[rows] *= self.step_scalar
            return
        theta = self.theta if whole else self.theta[rows]
        mixed = np.matmul(theta, self.step_matrices if whole else self.step_matrices[rows])
        if self.keep is not None:  # mixing columns must not fill padding entries
            mixed *= self.keep
        self.theta[rows] = mixed

    def _update_omega(self, rows: np.ndarray) -> None:
        """The Omega-step (Eq. 11, `omega.relationship_unchecked` per seed) and the new
        regularizer step (`GTD._refresh_step` per seed) for the seeds `rows`."""
        theta = self.theta if len(rows) == self.n_seeds else self.theta[rows]
        grams = np.matmul(theta.transpose(0, 2, 1), theta)
        eigenvalues = np.empty((len(rows), self.n_sub_actions))
        safe = np.ones(len(rows), dtype=bool)
        for k, s in enumerate(rows.tolist()):
            values, vectors, info = dsyev(grams[k])
            if info != 0 or not om.SAFE_LOW < values[-1] < om.SAFE_HIGH:
                rel = om.relationship_unchecked(self.theta[s], self.omega_eps, self.omega_floor)
                self.vectors[s], self.weights[s] = rel.vectors, rel.weights
                safe[k] = False
                continue
            eigenvalues[k] = values
            self.vectors[s] = vectors
        ok = rows[safe]
        if len(ok):
            shifted = eigenvalues[safe] + self.omega_eps
            root = np.sqrt(np.where(0.0 > shifted, 0.0, shifted))  # Python's max(x, 0.0)
            total = root[:, 0].copy()
            for j in range(1, self.n_sub_actions):  # Python's sum: left to right
                total += root[:, j]
            weights = root / total[:, None]
            for k in np.flatnonzero(weights.min(axis=1) < self.omega_floor).tolist():
                weights[k] = om.floored_weights(root[k], self.omega_floor)
            self.weights[ok] = weights
        self.n_omega_updates[rows] += 1
        if self.scalar_step:
            return  # a scalar step does not depend on Omega
        alpha, m = self.alpha, self.lambda1 + self.lambda2 / self.weights[rows]
        if self.step_setting == "auto":
            explicit = alpha * m.max(axis=1) <= AUTO_EXPLICIT_LIMIT
        else:
            explicit = np.full(len(rows), self.step_setting == "explicit")
        self.explicit[rows] = explicit
        factors = np.where(explicit[:, None], 1.0 - alpha * m, 1.0 / (1.0 + alpha * m))
        v = self._vectors_t[rows].transpose(0, 2, 1)  # a gathered copy, still column-major
        self.step_matrices[rows] = np.matmul(v * factors[:, None, :], v.transpose(0, 2, 1))

    def finish(self) -> list[GTD]:
        """Write the counters, Omega and regularizer step back into the learners; returns them."""
        for s, learner in enumerate(self.learners):
            learner.n_updates = int(self.n_updates[s])
            learner.n_rejected = int(self.n_rejected[s])
            learner.n_omega_updates = int(self.n_omega_updates[s])
            learner.last_td_error = self.last_td_error[s].copy()
            learner._rel = om.Relationship(np.asfortranarray(self.vectors[s]),
                                           self.weights[s].copy())
            learner._refresh_step()
        return self.learners


def evaluate_greedy_lanes(
    thetas: np.ndarray,
    features: Features,
    envs: Sequence[Any],
    seeds: Sequence[int],
    episodes: int,
    max_steps: int | None = None,
) -> list[tuple[float, float]]:
    """`marl_ros.experiments.experiment.evaluate_greedy` of each Theta in `thetas` (S, d, N) on
    its own
    evaluation domain `envs[s]` for run seed `seeds[s]`, all lanes stepped together: per lane
    (mean return, mean length), the same numbers as one `evaluate_greedy` per seed."""
    thetas = np.asarray(thetas, dtype=float)
    n_lanes = len(envs)
    sizes = envs[0].sub_action_sizes
    legal_of = LegalMasks(sizes)
    n, a, f = len(sizes), legal_of.padding.shape[1], features.n_features
    if thetas.shape != (n_lanes, f * a, n):
        raise ValueError(f"thetas must have shape {(n_lanes, f * a, n)}, got {thetas.shape}")
    if not np.all(np.isfinite(thetas)):
        raise ValueError("theta has NaN or infinite entries")
    t2 = thetas.reshape(n_lanes, f, a * n)
    rngs = [evaluation_rng(s) for s in seeds]
    caps = [env.episode_cap if max_steps is None else min(int(max_steps), env.episode_cap)
            for env in envs]
    states = [env.reset(seed=evaluation_seed(s)) for env, s in zip(envs, seeds, strict=True)]
    returns: list[list[float]] = [[] for _ in envs]
    lengths: list[list[int]] = [[] for _ in envs]
    totals, counts = [0.0] * n_lanes, [0] * n_lanes
    active = list(range(n_lanes)) if episodes > 0 else []
    while active:
        rows = np.array(active)
        phi = features.many(np.stack([states[k] for k in active]))
        q = _stacked_product(phi, t2[rows]).reshape(len(active), a, n).transpose(0, 2, 1)
        legal = np.stack([legal_of(envs[k].valid_mask()) for k in active])
        u = np.stack([rngs[k].random(n * (a + 1)) for k in active])
        actions = epsilon_greedy_arrays(q, legal, 0.0, u).tolist()
        still = []
        for k, act in zip(active, actions, strict=True):
            result = envs[k].step(act)
            totals[k] += float(result.rewards.sum())
            counts[k] += 1
            if result.terminal or result.truncated or counts[k] >= caps[k]:
                returns[k].append(totals[k])
                lengths[k].append(counts[k])
                totals[k], counts[k] = 0.0, 0
                if len(returns[k]) == episodes:
                    continue
                states[k] = envs[k].reset()
            else:
                states[k] = result.state
            still.append(k)
        active = still
    return [(float(np.mean(r)), float(np.mean(le))) for r, le in zip(returns, lengths,
                                                                       strict=True)]


def run_seeds(
    cfg: Mapping[str, Any],
    method: str,
    seeds: Sequence[int],
    progress: Callable[[int], None] | None = None,
    on_step: Callable[[int, int, Any], None] | None = None,
) -> list[SeedRun]:
    """`[run_seed(cfg, method, s) for s in seeds]` for a `gtd` configuration, the seeds in
    lockstep. `progress(k)`: k more seed-steps done; `on_step(seed_index, step, StepResult)` sees
    every training step of every seed (e.g. to record the states visited)."""
    if not batchable(cfg):
        raise ValueError(f"run_seeds batches the gtd learner only, not {cfg.get('algo')!r}")
    seeds = [int(s) for s in seeds]
    count = len(seeds)
    envs = [make_env(cfg) for _ in seeds]
    eval_envs = [make_env(cfg) for _ in seeds]
    agents = [build_agent(cfg, method, s, env) for s, env in zip(seeds, envs, strict=True)]
    learners = [agent.learner for agent in agents]
    features = agents[0].features
    batch = SeedBatch(learners)
    legal_of = [learner.legal_array for learner in learners]
    n = batch.n_sub_actions
    total = int(cfg["steps"])
    points = set(evaluation_points(total, int(cfg["eval_every"])))
    records: list[list[dict[str, Any]]] = [[] for _ in seeds]
    omegas: list[list[np.ndarray]] = [[] for _ in seeds]
    episodes = [0] * count
    report_every = max(1, total // 200)

    def evaluate(step: int) -> None:
        outcomes = evaluate_greedy_lanes(batch.theta, features, eval_envs, seeds,
                                         int(cfg["eval_episodes"]), cfg.get("eval_max_steps"))
        for k, (ret, length) in enumerate(outcomes):
            omega = batch.omega(k)
            omegas[k].append(omega)
            records[k].append({
                "domain": cfg["domain"], "algo": cfg["algo"], "method": method,
                "seed": seeds[k], "step": step, "eval_return": ret, "eval_length": length,
                "omega_abs_sum": float(np.abs(omega).sum()),
            })

    evaluate(0)
    started = time.perf_counter()
    everyone = np.arange(count)
    first = [env.reset(seed=s) for env, s in zip(envs, seeds, strict=True)]
    phi = features.many(np.stack(first))
    legal = np.stack([legal_of[k](env.valid_mask()) for k, env in enumerate(envs)])
    actions = batch.act(phi, legal, everyone)
    padding = learners[0].padding_legal
    for step in range(1, total + 1):
        results = [env.step(act) for env, act in zip(envs, actions.tolist(), strict=True)]
        if on_step is not None:
            for k, result in enumerate(results):
                on_step(k, step, result)
        rewards = np.stack([result.rewards for result in results]).astype(float)
        if rewards.shape != (count, n) or not np.isfinite(rewards).all():
            raise ValueError(f"rewards must be {n} finite numbers per seed, got {rewards!r}")
        terminal = np.array([result.terminal for result in results])
        going = np.flatnonzero(~terminal)
        next_phi = np.zeros((count, features.n_features))
        if len(going):
            next_phi[going] = features.many(np.stack([results[k].state for k in going.tolist()]))
        next_legal = np.stack([padding if result.terminal else legal_of[k](envs[k].valid_mask())
                               for k, result in enumerate(results)])
        next_actions = np.zeros_like(actions)
        if len(going):
            next_actions[going] = batch.act(next_phi[going], next_legal[going], going)
        batch.update(phi, actions, rewards, next_phi, next_actions, next_legal, terminal)
        ended = [k for k, result in enumerate(results) if result.terminal or result.truncated]
        phi, actions = next_phi, next_actions
        if ended:
            rows = np.array(ended)
            for k in ended:
                episodes[k] += 1
            phi[rows] = features.many(np.stack([envs[k].reset() for k in ended]))
            for k in ended:
                next_legal[k] = legal_of[k](envs[k].valid_mask())
            actions[rows] = batch.act(phi[rows], next_legal[rows], rows)
        if step in points:
            evaluate(step)
        if progress is not None and step % report_every == 0:
            progress(report_every * count)
    if progress is not None and total % report_every:
        progress((total % report_every) * count)
    wall = time.perf_counter() - started
    batch.finish()
    runs = []
    for k, learner in enumerate(learners):
        stats = {
            "train_episodes": episodes[k],
            "rejected_updates": learner.n_rejected,
            "omega_updates": learner.n_omega_updates,
            "wall_time_s": wall / count,  # the batch's time, shared out over its seeds
            "regularizer_step_at_end": learner.step_mode,
        }
        runs.append(SeedRun(method, seeds[k], records[k], np.asarray(sorted(points)),
                            np.stack(omegas[k]), learner.theta, stats))
    return runs
