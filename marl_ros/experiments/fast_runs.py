"""`run_seed` on the compiled fast path (`marl_ros.core.fast`): the same `SeedRun`, bit for bit,
several times to tens of times faster (a run's `numerics: sparse`: within a tolerance
instead, about twice as fast again; `marl_ros.core.fast.sparse`). `fast_path_problem(cfg, ...)`
says whether a run qualifies (the `gtd` or `gq` learner, every method, `joint` included, on
GridWorld, PST or the helicopter, at least 2 sub-actions, numba importable and its bindings
equal to numpy's) and
`run_seed_fast` runs it. Method joint runs its inner learner (one sub-action of J joint
indices) in the compiled loop, which maps joint indices to composite actions
(`loop.Lane`).

The runner builds the same objects as `run_seed` (domains, agent: every parameter is validated
there), packs them into the compiled tuples, and runs the compiled loop between the evaluation
points (and progress reports), evaluating in compiled code too. At the end the learner gets the
compiled state back, so `SeedRun.theta` and Omega are the learner's own. `on_step` is supported
for steps that are multiples of `record_every` (e.g. the reproduction's recorded positions): the
compiled loop records those steps and `on_step` sees them after each segment, in order.

`MARL_ROS_FAST=0` in the environment turns the fast path off (the Python path runs).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from marl_ros.core.agent import evaluation_rng, evaluation_seed
from marl_ros.core.joint import JointLearner
from marl_ros.experiments.runs import (
    SeedRun,
    build_agent,
    curve_record,
    evaluation_points,
    features_for,
    make_env,
    summarize_episodes,
)
from marl_ros.sims import gridworld, helicopter, pst
from marl_ros.sims.domain import StepResult


def fast_path_problem(cfg: Mapping[str, Any], on_step: Any = None, record_every: int = 0,
                      method: str | None = None) -> str | None:
    """None when `run_seed_fast(cfg, ..., method)` can run this configuration, else why not."""
    if os.environ.get("MARL_ROS_FAST", "1") == "0":
        return "MARL_ROS_FAST=0"
    if cfg.get("algo") not in ("gtd", "gq"):
        return f"the fast path runs gtd and gq, not {cfg.get('algo')!r}"
    from marl_ros.core.fast import options_problem

    problem = options_problem(cfg.get("hyper") or {})
    if problem is not None:
        return problem
    if on_step is not None and record_every < 1:
        return "on_step for every step needs the Python path"
    env = make_env(cfg)
    if type(env) not in (gridworld.GridWorld, pst.PST, helicopter.Helicopter):
        return f"no compiled domain for {env!r}"
    # (joint's inner learner has one sub-action of J indices, but it is `plain`: Omega = 1, a
    # scalar regularizer step, so its products are the gemv of Q and element-wise arithmetic,
    # which numpy computes the same way for any N)
    if len(env.sub_action_sizes) < 2:
        return "one sub-action: numpy's products take other BLAS routines"
    from marl_ros.core.fast import unavailable_reason

    problem = unavailable_reason()
    if problem is None:
        from marl_ros.core.fast.basis import compiled_features

        features = features_for(env, cfg["features"])
        if not compiled_features(features):
            return f"features {features.name!r} have no compiled twin (the Python path runs them)"
    return problem


# ----- the domains, packed --------------------------------------------------------------------


def pack_domain(env: Any) -> tuple[Any, Any]:
    """(parameters, fresh state) of the compiled twin of a domain instance, as the one type of
    every domain (`sims.AnySim`, `sims.AnySimState`)."""
    from marl_ros.core.fast import sims

    return sims.any_sim(*_pack_own(env))


def _pack_own(env: Any) -> tuple[Any, Any]:
    """The domain's own (parameters, state) tuples."""
    from marl_ros.core.fast import sims

    zeros = np.zeros
    if isinstance(env, gridworld.GridWorld):
        params = sims.GridWorldParams(
            env.grid.astype(np.int64), int(env.start[0]), int(env.start[1]),
            float(env.params["noise"]), int(gridworld.WALL), int(gridworld.GOAL),
            int(gridworld.PIT), float(gridworld.STEP_REWARD), float(gridworld.GOAL_REWARD),
            float(gridworld.PIT_REWARD), int(env.episode_cap))
        return params, sims.GridWorldState(zeros(2, np.int64), zeros(1, np.int64))
    if isinstance(env, pst.PST):
        # the transcription moves by `loc + a - 1`: the codes must be RLPy's
        assert (pst.BASE, pst.REFUEL, pst.COMMS, pst.SURVEIL) == (0, 1, 2, 3)
        assert (pst.RETREAT, pst.LOITER, pst.ADVANCE) == (0, 1, 2)
        n = env.n_uavs
        params = sims.PSTParams(
            int(n), float(env.params["p_actuator_fail"]), float(env.params["p_sensor_fail"]),
            int(pst.FULL_FUEL), float(pst.SURVEIL_REWARD), float(pst.CRASH_REWARD),
            float(pst.FUEL_BURN_REWARD), np.array(pst._LEGAL, dtype=np.bool_),
            int(env.episode_cap))
        state = sims.PSTState(zeros(n, np.int64), zeros(n, np.int64), zeros(n, np.int64),
                              zeros(n, np.int64), zeros(1, np.int64), zeros(2 * n))
        return params, state
    if isinstance(env, helicopter.Helicopter):
        h = helicopter
        params = sims.HelicopterParams(
            float(env.noise_level), np.array(env._gust_scale, float), np.array(env.levels, float),
            np.array(env._control_of, np.int64), bool(env.heading), float(h.DT),
            int(h.SUBSTEPS), float(h.GUST_MEMORY), np.array(h.DRAG_VEL, float),
            np.array(h.DRAG_ANG, float), np.array(h.CONTROL_COEFFS, float),
            float(h.TAIL_ROTOR_SIDE_THRUST), float(h.GRAVITY), float(h.CONTROL_LIMIT),
            np.array(h.STATE_LIMITS, float), float(h.MIN_QW), float(h.CRASH_COST_PER_STEP),
            float(h._EPS), int(env.episode_cap))
        state = sims.HelicopterState(zeros(12), zeros(4), zeros(6), zeros(4), zeros(3),
                                     zeros(2, np.int64), zeros(6))
        return params, state
    raise TypeError(f"no compiled domain for {env!r}")


# ----- one run ---------------------------------------------------------------------------------


class _Run:
    """The compiled parts of one run and the Python bookkeeping around them."""

    def __init__(self, cfg: Mapping[str, Any], method: str, seed: int,
                 perturb: tuple[int, float] | None) -> None:
        from marl_ros.core.fast import basis, gtd, loop, sparse

        self.loop, self.gtd = loop, gtd
        self.cfg, self.method, self.seed = cfg, method, int(seed)
        env, eval_env = make_env(cfg), make_env(cfg)
        self.agent = build_agent(cfg, method, seed, env)
        learner = self.agent.learner
        # joint: the compiled learner is the inner one (one sub-action of J joint indices)
        self.inner = learner.inner if isinstance(learner, JointLearner) else learner
        table = learner.actions.table if isinstance(learner, JointLearner) else None
        self.sim, self.train_state = pack_domain(env)
        _, self.eval_state = pack_domain(eval_env)
        self.basis = basis.pack_features(self.agent.features)
        self.eval_basis = basis.pack_features(self.agent.features)
        at, rel = perturb if perturb is not None else (-1, 0.0)
        wants = cfg.get("numerics") == "sparse" and sparse.worthwhile(
            self.agent.features(make_env(cfg).reset(seed=int(seed))))  # a copy of the domain
        self.params, self.state, self.work = gtd.pack(self.inner, at, rel, sparse=wants)
        self.sparse = sparse.make_sparse(self.params, self.state)
        sizes = (learner.n_features, learner.padding_legal, env.state_dim, table)
        self.lane, self.eval_lane = loop.make_lane(*sizes), loop.make_lane(*sizes)
        episodes = int(cfg["eval_episodes"])
        cap = cfg.get("eval_max_steps")
        self.eval_cap = env.episode_cap if cap is None else min(int(cap), env.episode_cap)
        self.returns, self.lengths = np.zeros(episodes), np.zeros(episodes, np.int64)
        self.reached = np.zeros(episodes, np.int64)
        self.records: list[dict[str, Any]] = []
        self.omegas: list[np.ndarray] = []

    def evaluate(self, step: int) -> None:
        """`greedy_evaluation` at a point, with freshly made evaluation generators."""
        self.loop.evaluate(
            self.sim, self.eval_state, self.eval_basis, self.params, self.state, self.sparse,
            self.work, self.eval_lane, np.random.default_rng(evaluation_seed(self.seed)),
            evaluation_rng(self.seed), self.eval_cap, self.returns, self.lengths, self.reached)
        omega = (self.agent.learner.omega if self.inner is not self.agent.learner
                 else self.gtd.relationship(self.state).omega)  # joint: I/N, fixed
        self.omegas.append(omega)
        ev = summarize_episodes(self.returns, self.lengths, self.reached)
        self.records.append(curve_record(self.cfg, self.method, self.seed, step, ev, omega))

    def train(self, first: int, last: int, env_rng: np.random.Generator, record_every: int,
              rows: np.ndarray) -> None:
        """Training steps first..last in compiled code."""
        self.loop.train(first, last, self.sim, self.train_state, self.basis, self.params,
                        self.state, self.sparse, self.work, self.lane, env_rng,
                        self.agent.learner.rng, record_every, rows)

    def begin(self) -> None:
        """The first episode's first action (a reset draws nothing from the domain's
        generator)."""
        self.loop.begin_episode(self.sim, self.train_state, self.basis, self.params,
                                self.state, self.sparse, self.work, self.lane,
                                self.agent.learner.rng)

    def finish(self, total: int, wall: float) -> SeedRun:
        """The learner gets the compiled state back; the run's `SeedRun`."""
        self.loop.fold(self.params, self.state, self.sparse)  # Theta itself (sparse numerics)
        self.gtd.unpack(self.state, self.inner)
        learner = self.agent.learner
        self.agent.episodes = int(self.lane.episodes[0])
        self.agent.total_steps = total
        stats = {
            "train_episodes": self.agent.episodes,
            "rejected_updates": learner.n_rejected,
            "omega_updates": learner.n_omega_updates,
            "wall_time_s": wall,
            "regularizer_step_at_end": learner.step_mode,
        }
        points = evaluation_points(total, int(self.cfg["eval_every"]))
        return SeedRun(self.method, self.seed, self.records, np.asarray(points),
                       np.stack(self.omegas), learner.theta, stats)


class CompiledEvaluation:
    """`greedy_evaluation` of a learner that trains in Python (lspi, lstdq) in compiled code:
    the compiled parts of a gtd run of the same domain, features and sub-actions (its joint
    mapping too) evaluate the learner's Theta, with the bits of `greedy_evaluation` (the
    evaluation of the fast path's runs, `loop.evaluate`, is tested equal to it; here
    `test_lspi.py`). A run's 21 evaluations of 10 GridWorld episodes were about half of an
    LSPI run's time."""

    def __init__(self, cfg: Mapping[str, Any], method: str, seed: int) -> None:
        self.run = _Run(dict(cfg, algo="gtd", hyper={}, numerics="exact"), method, seed, None)

    def __call__(self, learner: Any) -> Any:
        """The `GreedyEvaluation` of `learner` (an LSPI or LSTDQ learner, or a joint one)."""
        run = self.run
        inner = learner.inner if isinstance(learner, JointLearner) else learner
        np.copyto(run.state.theta, inner.theta)
        run.loop.evaluate(
            run.sim, run.eval_state, run.eval_basis, run.params, run.state, run.sparse,
            run.work, run.eval_lane, np.random.default_rng(evaluation_seed(run.seed)),
            evaluation_rng(run.seed), run.eval_cap, run.returns, run.lengths, run.reached)
        return summarize_episodes(run.returns, run.lengths, run.reached)


def compiled_evaluation(cfg: Mapping[str, Any], method: str, seed: int
                        ) -> CompiledEvaluation | None:
    """`run_seed`'s compiled evaluation of an lspi or lstdq run, or None (another learner,
    or no compiled path for the domain and features here: the Python evaluation runs)."""
    if cfg.get("algo") not in ("lspi", "lstdq"):
        return None
    if fast_path_problem(dict(cfg, algo="gtd", hyper={}), method=method) is not None:
        return None
    return CompiledEvaluation(cfg, method, seed)


def compile_part(part: str) -> float:
    """Compile (or load from the cache) one part of the whole-run kernels for a throw-away
    GridWorld run (one kernel type serves every domain, basis and method): "training"
    (`loop.train`, from its argument types) or "the rest" (`loop.begin_episode`,
    `loop.evaluate`, `loop.fold`, run once); the seconds it took. `marl-ros compile --runs`
    compiles the two in two processes at once."""
    from numba import typeof

    from marl_ros.experiments.config import resolve_config

    if part not in ("training", "the rest"):
        raise ValueError(f"part must be 'training' or 'the rest', not {part!r}")
    started = time.perf_counter()
    tiny = {"steps": 2, "eval_every": 2, "eval_episodes": 1, "eval_max_steps": 2}
    run = _Run(resolve_config("gridworld", "gtd", run=tiny), "mar", 0, None)
    if part == "training":
        rows = np.zeros((0, run.lane.obs.shape[0] + run.lane.rewards.shape[0] + 3))
        args = (1, 2, run.sim, run.train_state, run.basis, run.params, run.state, run.sparse,
                run.work, run.lane, np.random.default_rng(0), run.agent.learner.rng, 0, rows)
        run.loop.train.compile(tuple(typeof(a) for a in args))
    else:
        run.begin()
        run.evaluate(0)
        run.loop.fold(run.params, run.state, run.sparse)
    return time.perf_counter() - started


def run_seed_fast(
    cfg: Mapping[str, Any],
    method: str,
    seed: int,
    progress: Callable[[int], None] | None = None,
    on_step: Callable[[int, Any], None] | None = None,
    record_every: int = 0,
    perturb: tuple[int, float] | None = None,
) -> SeedRun:
    """`run_seed(cfg, method, seed, progress)` in compiled code (see the module docstring);
    `on_step(step, StepResult)` sees the steps that are multiples of `record_every` (> 0).
    `perturb=(k, rel)` (tests only) scales Theta's largest entry by 1 + rel after update k."""
    problem = fast_path_problem(cfg, on_step, record_every, method)
    if problem is not None:
        raise ValueError(f"the fast path cannot run this configuration: {problem}")
    run = _Run(cfg, method, seed, perturb)
    total = int(cfg["steps"])
    points = set(evaluation_points(total, int(cfg["eval_every"])))
    report_every = max(1, total // 200)
    stops = points | (set(range(report_every, total + 1, report_every)) if progress else set())
    every = record_every if on_step is not None else 0
    rows = np.zeros((total // every if every else 0, run.lane.obs.shape[0] + run.lane.rewards
                     .shape[0] + 3))
    run.evaluate(0)
    started = time.perf_counter()
    env_rng = np.random.default_rng(int(seed))  # `env.reset(seed=seed)`'s generator
    run.begin()
    done = 0
    for stop in sorted(stops - {0}):
        run.train(done + 1, stop, env_rng, every, rows)
        if every:
            _replay(on_step, rows, done, stop, every, run.lane.obs.shape[0])
        done = stop
        if stop in points:
            run.evaluate(stop)
        if progress is not None and stop % report_every == 0:
            progress(report_every)
    if progress is not None and total % report_every:
        progress(total % report_every)
    return run.finish(total, time.perf_counter() - started)


def _replay(on_step: Callable[[int, Any], None], rows: np.ndarray, done: int, stop: int,
            every: int, n_obs: int) -> None:
    """`on_step` for the recorded steps in done+1..stop."""
    from marl_ros.core.fast.loop import RECORD_REWARD, RECORD_TERMINAL, RECORD_TRUNCATED

    for step in range(done + every - done % every, stop + 1, every):
        row = rows[step // every - 1]
        tail = row[-3:]
        rewards = row[n_obs:-3].copy()
        terminal = bool(tail[RECORD_TERMINAL])
        on_step(step, StepResult(row[:n_obs].copy(), rewards, terminal,
                                 bool(tail[RECORD_TRUNCATED]), float(tail[RECORD_REWARD])))
