"""One training run and its greedy evaluation: the parts every runner shares.

`run_seed(config, method, seed)` trains one agent on the flat run configuration of
`marl_ros.experiments.config.resolve_config` and returns the records of its curve (`SeedRun`);
`greedy_evaluation(policy, ...)` evaluates an Agent, a Learner or a Theta snapshot greedily
(`evaluate_greedy`: its mean return and length).

Evaluation protocol (RLPy's): at step 0 and every `eval_every` training steps (for LSPI: samples
collected), `eval_episodes` episodes of the greedy policy (epsilon 0, no learning) on a separate
copy of the domain, which is reset with `evaluation_seed(seed)` at the start of every evaluation
and breaks greedy ties with its own generator `evaluation_rng(seed)` (see `marl_ros.core.agent` for
the seeding protocol). Recorded: the mean global return (sum over sub-actions and steps of the
rewards), the mean episode length, the fraction of episodes that reached the episode cap (ended
without a terminal state: for the helicopter, the hover rate), Omega and the sum of |Omega|
entries. Evaluation episodes stop at the domain's episode cap or at `eval_max_steps` if the config
sets it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from marl_ros.core.acting import LegalMasks, epsilon_greedy
from marl_ros.core.agent import Agent, evaluation_rng, evaluation_seed, make_agent
from marl_ros.core.features import Features, domain_features
from marl_ros.core.joint import JointActions, JointLearner
from marl_ros.core.learner_base import Learner
from marl_ros.sims import make_domain  # the runner is the one place that knows both sides

# ----- building the parts of one run -------------------------------------------------------------


def make_env(cfg: Mapping[str, Any]) -> Any:
    """The domain instance of a run configuration (its `domain` and `domain_params`; with
    `gym_id`, that Gymnasium env as a domain, `domain_params` being its make kwargs)."""
    if cfg.get("gym_id"):
        from marl_ros.sims.gym_domain import GymDomain  # gymnasium is needed by gym runs only

        return GymDomain(cfg["gym_id"], make_kwargs=cfg["domain_params"])
    return make_domain(cfg["domain"], **cfg["domain_params"])


def features_for(env: Any, spec: Mapping[str, Any]) -> Features:
    """State features for a domain instance: `spec` names the basis (default: the domain's
    name) and its parameters; for GridWorld the grid size comes from the loaded map. A
    Gymnasium env's default is its `default_features()` (RBFs over its Box)."""
    spec = dict(spec)
    if "name" not in spec and hasattr(env, "default_features"):
        spec = {**env.default_features(), **spec}
    name = spec.pop("name", env.name)
    grid_shape = (env.rows, env.cols) if env.name == "gridworld" else None
    return domain_features(name, spec, state_dim=env.state_dim,
                           n_sub_actions=len(env.sub_action_sizes), grid_shape=grid_shape)


def build_agent(cfg: Mapping[str, Any], method: str, seed: int, env: Any = None) -> Agent:
    """The agent of one run (ValueError for bad hyper-parameters)."""
    env = env if env is not None else make_env(cfg)
    features = features_for(env, cfg["features"])
    return make_agent(cfg["algo"], method, features, env.sub_action_sizes, env.gamma, seed,
                      **cfg["hyper"])


# ----- evaluation --------------------------------------------------------------------------------


class GreedyPolicy:
    """The greedy composite policy of a d x N Theta (or of an Agent / Learner): per sub-action
    the legal index with the largest Q_i, ties broken by the given generator. A joint Theta
    ((F * J) x 1, method joint): the legal joint action with the largest Q (as
    `JointLearner.act`)."""

    def __init__(
        self, theta: np.ndarray, features: Features, sub_action_sizes: Sequence[int]
    ) -> None:
        self.features = features
        self.sizes = tuple(int(s) for s in sub_action_sizes)
        self.legal = LegalMasks(self.sizes)
        n, a, f = len(self.sizes), self.legal.padding.shape[1], features.n_features
        theta = np.asarray(theta, dtype=float)
        self.joint = JointActions.of_theta(theta.shape, f, self.sizes)
        if self.joint is not None:  # one row of J joint Q values
            a, n = self.joint.size, 1
        elif theta.shape != (f * a, n):
            raise ValueError(f"theta must have shape {(f * a, n)}, got {theta.shape}")
        if not np.all(np.isfinite(theta)):
            raise ValueError("theta has NaN or infinite entries")
        self._t2 = theta.reshape(f, a * n).copy()
        self._shape = (a, n)

    @classmethod
    def of(cls, policy: Agent | Learner | np.ndarray, features: Features | None,
           sizes: Sequence[int]) -> GreedyPolicy:
        """The greedy policy of an Agent, or of a Learner or Theta with its `features`."""
        if isinstance(policy, Agent):
            return cls(policy.theta, policy.features, sizes)
        if isinstance(policy, Learner | JointLearner):
            if features is None:
                raise ValueError("evaluating a Learner needs its features")
            return cls(policy.theta, features, sizes)
        if features is None:
            raise ValueError("evaluating a Theta needs its features")
        return cls(policy, features, sizes)

    def __call__(self, state: np.ndarray, masks: Any, rng: np.random.Generator) -> np.ndarray:
        q = (self.features(state) @ self._t2).reshape(self._shape).T
        if self.joint is not None:
            joint = epsilon_greedy(q, self.joint.legal(self.legal(masks)), 0.0, rng)
            return self.joint.composite(joint[0])
        return epsilon_greedy(q, self.legal(masks), 0.0, rng)


class GreedyEvaluation(NamedTuple):
    """What one greedy evaluation measured, as means over its episodes."""

    mean_return: float
    mean_length: float
    reached_cap: float  # the fraction of episodes that ended by the cap, not by a terminal


def greedy_evaluation(
    policy: Agent | Learner | np.ndarray,
    domain: str,
    domain_params: Mapping[str, Any] | None = None,
    seed: int = 0,
    episodes: int = 10,
    max_steps: int | None = None,
    features: Features | None = None,
    env: Any = None,
) -> GreedyEvaluation:
    """Mean return, mean length and the fraction of episodes that reached the cap (ended
    without a terminal state) of `episodes` greedy episodes on an evaluation copy of the domain
    reset with `evaluation_seed(seed)`, ties broken by `evaluation_rng(seed)`: the same numbers
    for the same Theta, whatever ran before. `policy` is an Agent, a Learner (with `features`)
    or a d x N Theta snapshot (with `features`, e.g. from a ROS run)."""
    if env is None:
        env = make_domain(domain, **(domain_params or {}))
    greedy = GreedyPolicy.of(policy, features, env.sub_action_sizes)
    rng = evaluation_rng(seed)
    cap = env.episode_cap if max_steps is None else min(int(max_steps), env.episode_cap)
    returns, lengths, reached = [], [], []
    for episode in range(int(episodes)):
        state = env.reset(seed=evaluation_seed(seed)) if episode == 0 else env.reset()
        total, steps = 0.0, 0
        while True:
            result = env.step(greedy(state, env.valid_mask(), rng).tolist())
            total += float(result.rewards.sum())
            steps += 1
            if result.terminal or result.truncated or steps >= cap:
                break
            state = result.state
        returns.append(total)
        lengths.append(steps)
        reached.append(0 if result.terminal else 1)
    return summarize_episodes(returns, lengths, reached)


def summarize_episodes(returns: Sequence[float], lengths: Sequence[int],
                       reached: Sequence[int]) -> GreedyEvaluation:
    """The means of an evaluation's episodes (`reached`: 1 for an episode that reached the
    cap, 0 for one that ended in a terminal state); every runner's evaluation ends here."""
    return GreedyEvaluation(float(np.mean(returns)), float(np.mean(lengths)),
                            float(np.mean(reached)))


def evaluate_greedy(*args: Any, **kwargs: Any) -> tuple[float, float]:
    """(mean return, mean length) of `greedy_evaluation(*args, **kwargs)` (its arguments)."""
    ev = greedy_evaluation(*args, **kwargs)
    return ev.mean_return, ev.mean_length


# ----- one run -----------------------------------------------------------------------------------


@dataclass
class SeedRun:
    """The outcome of `run_seed`: one record per evaluation point (the curves.csv columns),
    Omega at each point, and training statistics."""

    method: str
    seed: int
    records: list[dict[str, Any]]
    steps: np.ndarray
    omegas: np.ndarray  # (points, N, N)
    theta: np.ndarray  # Theta (d x N) at the end of training
    stats: dict[str, Any] = field(default_factory=dict)


def curve_record(cfg: Mapping[str, Any], method: str, seed: int, step: int,
                 ev: GreedyEvaluation, omega: np.ndarray) -> dict[str, Any]:
    """One evaluation point of a run: the curves.csv columns
    (`marl_ros.experiments.plots.CURVE_COLUMNS`)."""
    return {
        "domain": cfg["domain"], "algo": cfg["algo"], "method": method, "seed": int(seed),
        "step": int(step), "eval_return": ev.mean_return, "eval_length": ev.mean_length,
        "omega_abs_sum": float(np.abs(omega).sum()), "reached_cap": ev.reached_cap,
    }


def evaluation_points(steps: int, eval_every: int) -> list[int]:
    """0, E, 2E, ... and the last step."""
    points = list(range(0, steps + 1, eval_every))
    if points[-1] != steps:
        points.append(steps)
    return points


def run_seed(
    cfg: Mapping[str, Any],
    method: str,
    seed: int,
    progress: Callable[[int], None] | None = None,
    on_step: Callable[[int, Any], None] | None = None,
) -> SeedRun:
    """Train one agent for `cfg["steps"]` steps with run seed `seed` and evaluate it greedily at
    every evaluation point. Training follows the seeding protocol of `marl_ros.core.agent` exactly
    (what the ROS learner and sim nodes reproduce); evaluation does not affect it. `on_step`, if
    given, sees every training step as (step, StepResult), e.g. to record the states visited."""
    env = make_env(cfg)
    eval_env = make_env(cfg)
    agent = build_agent(cfg, method, seed, env)
    total = int(cfg["steps"])
    points = set(evaluation_points(total, int(cfg["eval_every"])))
    records: list[dict[str, Any]] = []
    omegas: list[np.ndarray] = []
    report_every = max(1, total // 200)

    from marl_ros.experiments.fast_runs import compiled_evaluation

    compiled = compiled_evaluation(cfg, method, seed)  # lspi, lstdq: the same bits, faster

    def evaluate(step: int) -> None:
        ev = compiled(agent.learner) if compiled is not None else greedy_evaluation(
            agent, cfg["domain"], seed=seed, episodes=int(cfg["eval_episodes"]),
            max_steps=cfg.get("eval_max_steps"), env=eval_env,
        )
        omega = agent.omega
        omegas.append(omega)
        records.append(curve_record(cfg, method, seed, step, ev, omega))

    evaluate(0)
    started = time.perf_counter()
    actions = agent.begin_episode(env.reset(seed=int(seed)), env.valid_mask())
    for step in range(1, total + 1):
        result = env.step(actions.tolist())
        if on_step is not None:
            on_step(step, result)
        actions = agent.step(result.rewards, result.state, result.terminal, result.truncated,
                             env.valid_mask())
        if actions is None:
            actions = agent.begin_episode(env.reset(), env.valid_mask())
        if step in points:
            evaluate(step)
        if progress is not None and step % report_every == 0:
            progress(report_every)
    if progress is not None and total % report_every:
        progress(total % report_every)
    learner = agent.learner
    stats = {
        "train_episodes": agent.episodes,
        "rejected_updates": learner.n_rejected,
        "omega_updates": learner.n_omega_updates,
        "wall_time_s": time.perf_counter() - started,
    }
    if hasattr(learner, "step_mode"):
        stats["regularizer_step_at_end"] = learner.step_mode
    return SeedRun(method, int(seed), records, np.asarray(sorted(points)), np.stack(omegas),
                   agent.theta, stats)
