"""Many seeds of one GTD run as one computation over a leading seed axis: the reproduction's
runner. `run_seeds(cfg, method, seeds)` returns exactly `[run_seed(cfg, method, s) for s in
seeds]` (the same records, Omegas and Theta, bit for bit; test_seed_batch.py checks it), several
times faster, because numpy's fixed cost per call is paid once per step for all seeds instead of
once per seed.

Why it is the same computation:

- every seed keeps its own `GTD` learner (its generator, counters, Omega, regularizer step),
  whose state is one slice of the stacked `TDState`; `SeedBatch.update` runs the very kernel
  `GTD.update` runs (`marl_ros.core.td.td_update`), on S seeds instead of one (its stacked
  matmuls give each slice the same BLAS call as one seed's; element-wise operations are exact
  per element);
- the random draws are made per seed, from the seed's own generators, in the order of the
  per-seed protocol (`marl_ros.core.agent`): the next action before the update, then the first
  action of a new episode;
- domains and features stay per seed (they are Python objects with their own generators);
- evaluation (`evaluate_greedy_lanes`) runs one lane per seed through `greedy_evaluation`'s
  protocol: the lane's own evaluation domain and tie-break generator, re-created at every
  evaluation.

Only the `gtd` learner is batched (the paper's TD experiments), and not method `joint` (a
`JointLearner` has no `td_state` of the N sub-actions); `batchable(cfg, method)` says whether a
run configuration qualifies, and the reproduction runs the others (LSPI) one seed at a time.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from marl_ros.core.acting import LegalMasks, epsilon_greedy_arrays
from marl_ros.core.agent import evaluation_rng, evaluation_seed
from marl_ros.core.features import Features
from marl_ros.core.td import GTD, TDState, q_rows, td_update
from marl_ros.core.transitions import Transition
from marl_ros.experiments.runs import (
    GreedyEvaluation,
    SeedRun,
    build_agent,
    curve_record,
    evaluation_points,
    make_env,
    summarize_episodes,
)


def batchable(cfg: Mapping[str, Any], method: str | None = None) -> bool:
    """Whether `run_seeds` can run this configuration (the `gtd` learner) and method (not
    `joint`: its seeds run one after another)."""
    return cfg.get("algo") == "gtd" and method != "joint"


class SeedBatch:
    """S `GTD` learners of one configuration (they differ only in their seed) updated together
    by the TD kernel over a leading seed axis (`marl_ros.core.td.td_update`). Their states are
    stacked into `self.state` and each learner shares its slice of it (`GTD.share_state`), so
    every learner sees the batch's updates; `finish()` gives each learner a compact copy of its
    own state back."""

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
        self.params = first.td_params
        self.state = TDState.stack([learner.td_state for learner in learners])
        for s, learner in enumerate(learners):
            learner.share_state(self.state.seed(s))
        self.n_seeds = len(learners)
        self.n_sub_actions = first.n_sub_actions
        self.n_indices = first.n_indices
        self.epsilon = first.epsilon

    @property
    def theta(self) -> np.ndarray:
        """Every seed's Theta, (S, d, N) (the batch's own array: do not write to it)."""
        return self.state.theta

    def act(self, phi: np.ndarray, legal: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Epsilon-greedy composite actions (len(rows), N) of the seeds `rows` in states phi
        (len(rows), F) with legal indices (len(rows), N, A): `Learner.act` per seed."""
        n, a = self.n_sub_actions, self.n_indices
        t2 = self.state.theta.reshape(self.n_seeds, phi.shape[1], a * n)
        q = q_rows(phi, t2 if len(rows) == self.n_seeds else t2[rows])
        q = q.reshape(len(rows), a, n).transpose(0, 2, 1)
        u = np.stack([self.learners[s].rng.random(n * (a + 1)) for s in rows.tolist()])
        return epsilon_greedy_arrays(q, legal, self.epsilon, u)

    def omega(self, seed_index: int) -> np.ndarray:
        """The current Omega of one seed (`Learner.omega`)."""
        return self.learners[seed_index].omega

    def update(self, transition: Transition) -> None:
        """One `GTD.update` per seed, all seeds at once: the transition's fields carry the seed
        axis (next_phi zero and next_actions ignored where terminal)."""
        td_update(self.params, self.state, transition)

    def finish(self) -> list[GTD]:
        """Give every learner its own copy of its state (no views into the batch); returns
        them."""
        for s, learner in enumerate(self.learners):
            learner.share_state(self.state.seed(s).copy())
        return self.learners


def evaluate_greedy_lanes(
    thetas: np.ndarray,
    features: Features,
    envs: Sequence[Any],
    seeds: Sequence[int],
    episodes: int,
    max_steps: int | None = None,
) -> list[GreedyEvaluation]:
    """`marl_ros.experiments.runs.greedy_evaluation` of each Theta in `thetas` (S, d, N) on
    its own evaluation domain `envs[s]` for run seed `seeds[s]`, all lanes stepped together:
    per lane the same numbers as one `greedy_evaluation` per seed."""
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
    reached: list[list[int]] = [[] for _ in envs]
    totals, counts = [0.0] * n_lanes, [0] * n_lanes
    active = list(range(n_lanes)) if episodes > 0 else []
    while active:
        rows = np.array(active)
        phi = features.many(np.stack([states[k] for k in active]))
        q = q_rows(phi, t2[rows]).reshape(len(active), a, n).transpose(0, 2, 1)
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
                reached[k].append(0 if result.terminal else 1)
                totals[k], counts[k] = 0.0, 0
                if len(returns[k]) == episodes:
                    continue
                states[k] = envs[k].reset()
            else:
                states[k] = result.state
            still.append(k)
        active = still
    return [summarize_episodes(*lane) for lane in zip(returns, lengths, reached, strict=True)]


class _Lanes:
    """The S training lanes of `run_seeds`: each seed's domain and legal masks, the shared
    features and the seed batch, stepped in the per-seed protocol's order of draws."""

    def __init__(self, cfg: Mapping[str, Any], method: str, seeds: list[int]) -> None:
        self.seeds = seeds
        self.envs = [make_env(cfg) for _ in seeds]
        agents = [build_agent(cfg, method, s, env) for s, env in zip(seeds, self.envs,
                                                                     strict=True)]
        self.learners = [agent.learner for agent in agents]
        self.features = agents[0].features
        self.batch = SeedBatch(self.learners)
        self.legal_of = [learner.legal_array for learner in self.learners]
        self.padding = self.learners[0].padding_legal
        self.episodes = [0] * len(seeds)

    def begin(self) -> tuple[np.ndarray, np.ndarray]:
        """Reset every domain with its seed: the states' features and the first actions."""
        first = [env.reset(seed=s) for env, s in zip(self.envs, self.seeds, strict=True)]
        phi = self.features.many(np.stack(first))
        legal = np.stack([self.legal_of[k](env.valid_mask()) for k, env in enumerate(self.envs)])
        return phi, self.batch.act(phi, legal, np.arange(len(self.seeds)))

    def step(self, phi: np.ndarray, actions: np.ndarray, step: int,
             on_step: Callable[[int, int, Any], None] | None) -> tuple[np.ndarray, np.ndarray]:
        """One training step of every seed: act in the domains, choose the next actions, learn
        (`SeedBatch.update`), restart the episodes that ended; the next features and actions."""
        count, n, envs, features = len(self.seeds), self.batch.n_sub_actions, self.envs, \
            self.features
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
        next_legal = np.stack([self.padding if result.terminal else
                               self.legal_of[k](envs[k].valid_mask())
                               for k, result in enumerate(results)])
        next_actions = np.zeros_like(actions)
        if len(going):
            next_actions[going] = self.batch.act(next_phi[going], next_legal[going], going)
        self.batch.update(Transition(phi, actions, rewards, next_phi, next_actions, next_legal,
                                     terminal))
        ended = [k for k, result in enumerate(results) if result.terminal or result.truncated]
        if ended:
            rows = np.array(ended)
            for k in ended:
                self.episodes[k] += 1
            next_phi[rows] = features.many(np.stack([envs[k].reset() for k in ended]))
            for k in ended:
                next_legal[k] = self.legal_of[k](envs[k].valid_mask())
            next_actions[rows] = self.batch.act(next_phi[rows], next_legal[rows], rows)
        return next_phi, next_actions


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
    if not batchable(cfg, method):
        raise ValueError(f"run_seeds batches the gtd learner only (not method joint), not "
                         f"{cfg.get('algo')!r}/{method!r}")
    seeds = [int(s) for s in seeds]
    count = len(seeds)
    lanes = _Lanes(cfg, method, seeds)
    eval_envs = [make_env(cfg) for _ in seeds]
    total = int(cfg["steps"])
    points = set(evaluation_points(total, int(cfg["eval_every"])))
    records: list[list[dict[str, Any]]] = [[] for _ in seeds]
    omegas: list[list[np.ndarray]] = [[] for _ in seeds]
    report_every = max(1, total // 200)

    def evaluate(step: int) -> None:
        """Evaluate every seed's greedy policy and record it with its Omega."""
        outcomes = evaluate_greedy_lanes(lanes.batch.theta, lanes.features, eval_envs, seeds,
                                         int(cfg["eval_episodes"]), cfg.get("eval_max_steps"))
        for k, ev in enumerate(outcomes):
            omega = lanes.batch.omega(k)
            omegas[k].append(omega)
            records[k].append(curve_record(cfg, method, seeds[k], step, ev, omega))

    evaluate(0)
    started = time.perf_counter()
    phi, actions = lanes.begin()
    for step in range(1, total + 1):
        phi, actions = lanes.step(phi, actions, step, on_step)
        if step in points:
            evaluate(step)
        if progress is not None and step % report_every == 0:
            progress(report_every * count)
    if progress is not None and total % report_every:
        progress((total % report_every) * count)
    wall = time.perf_counter() - started
    lanes.batch.finish()
    runs = []
    for k, learner in enumerate(lanes.learners):
        stats = {
            "train_episodes": lanes.episodes[k],
            "rejected_updates": learner.n_rejected,
            "omega_updates": learner.n_omega_updates,
            "wall_time_s": wall / count,  # the batch's time, shared out over its seeds
            "regularizer_step_at_end": learner.step_mode,
        }
        runs.append(SeedRun(method, seeds[k], records[k], np.asarray(sorted(points)),
                            np.stack(omegas[k]), learner.theta, stats))
    return runs
