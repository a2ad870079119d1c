"""`marl-ros experiment`: every method for every seed, greedy evaluation, curves and plots.

    marl-ros experiment --domain pst --algo gtd --method mar --method independent \\
        --seeds 20 --steps 200000 --eval-every 10000 --eval-episodes 10 --out results/pst --jobs 2

Defaults per domain (hyper-parameters, basis, run lengths) come from `marl_ros/configs/
<domain>.yaml`; `--config FILE` is merged over them and `--set KEY=VALUE` over that.

Evaluation protocol (RLPy's): at step 0 and every `eval_every` training steps (for LSPI: samples
collected), `eval_episodes` episodes of the greedy policy (epsilon 0, no learning) on a separate
copy of the domain, which is reset with `evaluation_seed(seed)` at the start of every evaluation
and breaks greedy ties with its own generator `evaluation_rng(seed)` (see `marl_ros.core.agent` for
the seeding protocol). Recorded: the mean global return (sum over sub-actions and steps of the
rewards), the mean episode length, Omega and the sum of |Omega| entries. Evaluation episodes stop
at the domain's episode cap or at `eval_max_steps` if the config sets it.

Reusable parts: `run_seed(config, method, seed)` (one training run, the records of its curve),
`evaluate_greedy(policy, ...)` (a greedy evaluation of an Agent, a Learner or a Theta snapshot),
`run_experiment` and `write_outputs`.
"""

from __future__ import annotations

import argparse
import copy
import csv
import functools
import importlib.resources
import io
import json
import math
import multiprocessing
import platform
import queue as queue_mod
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from marl_ros.core.agent import Agent, evaluation_rng, evaluation_seed, make_agent
from marl_ros.core.features import Features, domain_features
from marl_ros.core.learners import ALGOS, METHODS, Learner, LegalMasks, epsilon_greedy
from marl_ros.experiments.plots import CURVE_COLUMNS, curve_figure, mean_ci, omega_figure

DOMAIN_NAMES = ("gridworld", "pst", "helicopter")
DEFAULT_METHODS = ("mar", "independent")
RUN_KEYS = ("steps", "eval_every", "eval_episodes", "eval_max_steps", "seeds")


# ----- configuration -----------------------------------------------------------------------------


def default_config(domain: str) -> dict[str, Any]:
    """The shipped defaults for `domain` (marl_ros/configs/<domain>.yaml)."""
    if domain not in DOMAIN_NAMES:
        raise ValueError(f"unknown domain {domain!r}; valid: {', '.join(DOMAIN_NAMES)}")
    text = (importlib.resources.files("marl_ros") / "configs" / f"{domain}.yaml").read_text()
    return yaml.safe_load(text)


def merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """Recursive dict merge: values of `over` win; nested mappings are merged."""
    out = copy.deepcopy(dict(base))
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def resolve_config(
    domain: str,
    algo: str | None = None,
    file_config: Mapping[str, Any] | None = None,
    overrides: Mapping[str, Any] | None = None,
    run: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The flat run configuration `run_seed` takes: domain, domain_params, features, algo, hyper
    (the learner's hyper-parameters), steps, eval_every, eval_episodes, eval_max_steps, seeds."""
    cfg = default_config(domain)
    if file_config:
        cfg = merge(cfg, file_config)
    algo = algo or cfg.get("default_algo", "gtd")
    if algo not in ALGOS:
        raise ValueError(f"unknown algo {algo!r}; valid: {', '.join(ALGOS)}")
    hyper = dict(cfg.get("learners", {}).get(algo, {}))
    hyper.update(overrides or {})
    run_cfg = dict(cfg.get("run", {}))
    run_cfg.update({k: v for k, v in (run or {}).items() if v is not None})
    out = {
        "domain": domain,
        "domain_params": dict(cfg.get("domain_params") or {}),
        "features": dict(cfg.get("features") or {}),
        "algo": algo,
        "hyper": hyper,
    }
    for key in RUN_KEYS:
        out[key] = run_cfg.get(key)
    check_run_config(out)
    return out


def check_run_config(cfg: Mapping[str, Any]) -> None:
    """ValueError naming the setting unless the run lengths are positive integers."""
    for key in ("steps", "eval_every", "eval_episodes", "seeds"):
        value = cfg.get(key)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"'{key}' must be a positive integer, got {value!r}")
    cap = cfg.get("eval_max_steps")
    if cap is not None and (isinstance(cap, bool) or not isinstance(cap, int) or cap < 1):
        raise ValueError(f"'eval_max_steps' must be a positive integer or null, got {cap!r}")


# ----- building the parts of one run -------------------------------------------------------------


def make_env(cfg: Mapping[str, Any]) -> Any:
    from marl_ros.sims import make_domain  # the runner is the one place that knows both sides

    return make_domain(cfg["domain"], **cfg["domain_params"])


def features_for(env: Any, spec: Mapping[str, Any]) -> Features:
    """State features for a domain instance: `spec` names the basis (default: the domain's
    name) and its parameters; for GridWorld the grid size comes from the loaded map."""
    spec = dict(spec)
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
    the legal index with the largest Q_i, ties broken by the given generator."""

    def __init__(
        self, theta: np.ndarray, features: Features, sub_action_sizes: Sequence[int]
    ) -> None:
        self.features = features
        self.sizes = tuple(int(s) for s in sub_action_sizes)
        self.legal = LegalMasks(self.sizes)
        n, a, f = len(self.sizes), self.legal.padding.shape[1], features.n_features
        theta = np.asarray(theta, dtype=float)
        if theta.shape != (f * a, n):
            raise ValueError(f"theta must have shape {(f * a, n)}, got {theta.shape}")
        if not np.all(np.isfinite(theta)):
            raise ValueError("theta has NaN or infinite entries")
        self._t2 = theta.reshape(f, a * n).copy()
        self._shape = (a, n)

    @classmethod
    def of(cls, policy: Agent | Learner | np.ndarray, features: Features | None,
           sizes: Sequence[int]) -> GreedyPolicy:
        if isinstance(policy, Agent):
            return cls(policy.theta, policy.features, sizes)
        if isinstance(policy, Learner):
            if features is None:
                raise ValueError("evaluating a Learner needs its features")
            return cls(policy.theta, features, sizes)
        if features is None:
            raise ValueError("evaluating a Theta needs its features")
        return cls(policy, features, sizes)

    def __call__(self, state: np.ndarray, masks: Any, rng: np.random.Generator) -> np.ndarray:
        q = (self.features(state) @ self._t2).reshape(self._shape).T
        return epsilon_greedy(q, self.legal(masks), 0.0, rng)


def evaluate_greedy(
    policy: Agent | Learner | np.ndarray,
    domain: str,
    domain_params: Mapping[str, Any] | None = None,
    seed: int = 0,
    episodes: int = 10,
    max_steps: int | None = None,
    features: Features | None = None,
    env: Any = None,
) -> tuple[float, float]:
    """(mean return, mean length) of `episodes` greedy episodes on an evaluation copy of the
    domain reset with `evaluation_seed(seed)`, ties broken by `evaluation_rng(seed)`: the same
    numbers for the same Theta, whatever ran before. `policy` is an Agent, a Learner (with
    `features`) or a d x N Theta snapshot (with `features`, e.g. from a ROS run)."""
    if env is None:
        from marl_ros.sims import make_domain

        env = make_domain(domain, **(domain_params or {}))
    greedy = GreedyPolicy.of(policy, features, env.sub_action_sizes)
    rng = evaluation_rng(seed)
    cap = env.episode_cap if max_steps is None else min(int(max_steps), env.episode_cap)
    returns, lengths = [], []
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
    return float(np.mean(returns)), float(np.mean(lengths))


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

    def evaluate(step: int) -> None:
        ret, length = evaluate_greedy(
            agent, cfg["domain"], seed=seed, episodes=int(cfg["eval_episodes"]),
            max_steps=cfg.get("eval_max_steps"), env=eval_env,
        )
        omega = agent.omega
        omegas.append(omega)
        records.append({
            "domain": cfg["domain"], "algo": cfg["algo"], "method": method, "seed": int(seed),
            "step": step, "eval_return": ret, "eval_length": length,
            "omega_abs_sum": float(np.abs(omega).sum()),
        })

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


# ----- many runs ---------------------------------------------------------------------------------


@dataclass
class ExperimentResult:
    config: dict[str, Any]
    methods: list[str]
    seeds: list[int]
    runs: dict[tuple[str, int], SeedRun]
    wall_time_s: float

    @property
    def records(self) -> list[dict[str, Any]]:
        """All records in a fixed order: methods as given, then seeds, then steps."""
        return [r for m in self.methods for s in self.seeds for r in self.runs[(m, s)].records]


def _init_worker() -> None:
    # Small matrices: BLAS threads only fight over the cores the other seeds use.
    from threadpoolctl import threadpool_limits

    threadpool_limits(1, user_api="blas")


BATCH_SEEDS = 10  # seeds of one method run together as a seed batch (gtd)
# Fewer seeds than this run one after another: a batch of 2 is slower than 2 single runs
# (bench/seed_batch.py: 0.6x), 3-4 break even, 10 gain 1.5x.
MIN_BATCH_SEEDS = 3


def run_seed_group(
    cfg: Mapping[str, Any],
    method: str,
    seeds: Sequence[int],
    progress: Callable[[int], None] | None = None,
    on_step: Callable[[int, int, Any], None] | None = None,
) -> list[SeedRun]:
    """`run_seed` for each seed: as one seed batch for gtd and at least `MIN_BATCH_SEEDS` seeds
    (`marl_ros.experiments.seed_batch.run_seeds`, the same numbers), else one after another.
    `on_step(seed_index, step, StepResult)` sees every training step of every seed."""
    from marl_ros.experiments.seed_batch import batchable, run_seeds

    if batchable(cfg) and len(seeds) >= MIN_BATCH_SEEDS:
        return run_seeds(cfg, method, seeds, progress=progress, on_step=on_step)
    return [run_seed(cfg, method, seed, progress=progress,
                     on_step=None if on_step is None else functools.partial(on_step, k))
            for k, seed in enumerate(seeds)]


def _run_task(cfg: dict[str, Any], method: str, seeds: list[int],
              progress_queue: Any) -> list[SeedRun]:
    return run_seed_group(cfg, method, seeds, progress=progress_queue.put)


def run_experiment(
    cfg: Mapping[str, Any],
    methods: Sequence[str] = DEFAULT_METHODS,
    seeds: Sequence[int] | None = None,
    jobs: int = 1,
    show_progress: bool = True,
) -> ExperimentResult:
    """`run_seed` for every (method, seed), in `jobs` processes (1: in this process), gtd seeds
    `BATCH_SEEDS` at a time as seed batches, with a tqdm progress bar over all training steps.
    The result does not depend on `jobs`."""
    from threadpoolctl import threadpool_limits
    from tqdm import tqdm

    cfg = dict(cfg)
    seeds = list(range(int(cfg["seeds"]))) if seeds is None else [int(s) for s in seeds]
    methods = list(methods)
    for method in methods:
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")
        build_agent(cfg, method, 0)  # bad parameters fail here, before any process starts
    # chunks small enough that every process gets one, at most BATCH_SEEDS seeds each
    per_method = max(1, math.ceil(jobs / len(methods)))
    size = max(1, min(BATCH_SEEDS, math.ceil(len(seeds) / per_method)))
    tasks = [(m, seeds[k:k + size]) for m in methods for k in range(0, len(seeds), size)]
    started = time.perf_counter()
    runs: dict[tuple[str, int], SeedRun] = {}
    bar = tqdm(total=len(methods) * len(seeds) * int(cfg["steps"]), unit="step",
               disable=not show_progress, desc=f"{cfg['domain']}/{cfg['algo']}",
               smoothing=0.05)
    try:
        if jobs <= 1 or len(tasks) == 1:
            with threadpool_limits(1, user_api="blas"):
                for method, chunk in tasks:
                    for run in run_seed_group(cfg, method, chunk, progress=bar.update):
                        runs[(method, run.seed)] = run
        else:
            ctx = multiprocessing.get_context("spawn")
            with ctx.Manager() as manager:
                progress_queue = manager.Queue()
                with ProcessPoolExecutor(max_workers=min(jobs, len(tasks)), mp_context=ctx,
                                         initializer=_init_worker) as pool:
                    futures = {pool.submit(_run_task, cfg, m, s, progress_queue): (m, s)
                               for m, s in tasks}
                    pending = set(futures)
                    try:
                        while pending:
                            done, pending = wait(pending, timeout=0.25,
                                                 return_when=FIRST_COMPLETED)
                            _drain(progress_queue, bar)
                            for fut in done:
                                for run in fut.result():
                                    runs[(futures[fut][0], run.seed)] = run
                    except BaseException:
                        for fut in pending:
                            fut.cancel()
                        raise
                    _drain(progress_queue, bar)
    finally:
        bar.close()
    return ExperimentResult(cfg, methods, seeds, runs, time.perf_counter() - started)


def _drain(progress_queue: Any, bar: Any) -> None:
    while True:
        try:
            bar.update(progress_queue.get_nowait())
        except queue_mod.Empty:
            return


# ----- outputs -----------------------------------------------------------------------------------


def curves_csv_text(records: Sequence[Mapping[str, Any]]) -> str:
    """curves.csv content: the fixed columns, floats in their shortest exact form."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(CURVE_COLUMNS)
    for r in records:
        writer.writerow([r[c] if not isinstance(r[c], float) else repr(r[c])
                         for c in CURVE_COLUMNS])
    return buf.getvalue()


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in ("marl_ros", "numpy", "scipy", "matplotlib", "pyyaml", "tqdm", "threadpoolctl"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def summarize(
    result: ExperimentResult, arguments: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """summary.json content: every parameter, versions, wall time, and per method the final
    greedy return (mean and 95 % CI over seeds), the mean over the curve, sum|Omega|."""
    per_method: dict[str, Any] = {}
    finals: dict[str, dict[int, float]] = {}
    means: dict[str, dict[int, float]] = {}
    for method in result.methods:
        final, curve_mean, omega_sum, rejected = [], [], [], 0
        for seed in result.seeds:
            run = result.runs[(method, seed)]
            returns = [r["eval_return"] for r in run.records]
            final.append(returns[-1])
            curve_mean.append(float(np.mean(returns)))
            omega_sum.append(run.records[-1]["omega_abs_sum"])
            rejected += run.stats["rejected_updates"]
        finals[method] = dict(zip(result.seeds, final, strict=True))
        means[method] = dict(zip(result.seeds, curve_mean, strict=True))
        m, ci = mean_ci(final)
        cm, cci = mean_ci(curve_mean)
        om_m, om_ci = mean_ci(omega_sum)
        per_method[method] = {
            "final_return_mean": m, "final_return_ci95": ci,
            "curve_mean_return": cm, "curve_mean_return_ci95": cci,
            "final_omega_abs_sum_mean": om_m, "final_omega_abs_sum_ci95": om_ci,
            "final_returns_per_seed": final,
            "rejected_updates": rejected,
        }
    comparisons = {}
    if "mar" in result.methods:
        for other in result.methods:
            if other == "mar":
                continue
            d_final = [finals["mar"][s] - finals[other][s] for s in result.seeds]
            d_curve = [means["mar"][s] - means[other][s] for s in result.seeds]
            fm, fci = mean_ci(d_final)
            cm, cci = mean_ci(d_curve)
            comparisons[f"mar_minus_{other}"] = {
                "final_return_mean": fm, "final_return_ci95": fci,
                "curve_mean_return_mean": cm, "curve_mean_return_ci95": cci,
                "paired_over_seeds": len(result.seeds),
            }
    return {
        "arguments": dict(arguments) if arguments is not None else None,
        "parameters": {**result.config, "methods": result.methods, "seeds": result.seeds},
        "versions": package_versions(),
        "wall_time_s": result.wall_time_s,
        "x_axis": "samples collected" if result.config["algo"] in ("lspi", "lstdq")
        else "training steps",
        "methods": per_method,
        "comparisons": comparisons,
        "runs": {f"{m}/seed{s}": result.runs[(m, s)].stats for m in result.methods
                 for s in result.seeds},
    }


def write_outputs(
    result: ExperimentResult, out: str | Path, arguments: Mapping[str, Any] | None = None
) -> dict[str, Path]:
    """curves.csv, omega.npz, summary.json, curve.png, omega.png in `out`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    records = result.records
    paths = {name: out / name for name in
             ("curves.csv", "omega.npz", "summary.json", "curve.png", "omega.png")}
    paths["curves.csv"].write_text(curves_csv_text(records))
    arrays: dict[str, np.ndarray] = {}
    for (method, seed), run in sorted(result.runs.items()):
        arrays[f"{method}_seed{seed}"] = run.omegas
        arrays[f"{method}_seed{seed}_steps"] = run.steps
    np.savez(paths["omega.npz"], **arrays)
    paths["summary.json"].write_text(json.dumps(summarize(result, arguments), indent=2) + "\n")
    curve_figure(records, paths["curve.png"])
    omega_figure(records, paths["omega.png"])
    return paths


# ----- the command -------------------------------------------------------------------------------


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "experiment",
        help="train every method for every seed in-process and plot the learning curves",
        description=(__doc__ or "").split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--domain", required=True, choices=DOMAIN_NAMES)
    p.add_argument("--algo", choices=ALGOS, help="learner (default: the domain config's)")
    p.add_argument("--method", action="append", choices=METHODS,
                   help="repeat for several (default: mar and independent)")
    p.add_argument("--seeds", type=int, help="number of seeds K (seeds S..S+K-1)")
    p.add_argument("--seed-start", type=int, default=0, help="first seed S (default 0)")
    p.add_argument("--steps", type=int, help="training steps per run (LSPI: samples)")
    p.add_argument("--eval-every", type=int, help="evaluate every this many steps")
    p.add_argument("--eval-episodes", type=int, help="greedy episodes per evaluation")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--jobs", type=int, default=1, help="parallel processes (default 1)")
    p.add_argument("--config", help="YAML file merged over the domain's defaults")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one learner hyper-parameter (YAML value), repeatable")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_command)


def run_command(args: argparse.Namespace) -> int:
    from marl_ros.errors import UserError

    file_config = None
    if args.config:
        try:
            file_config = yaml.safe_load(Path(args.config).read_text())
        except OSError as err:
            raise UserError(f"cannot read --config {args.config!r}: {err.strerror}") from None
        except yaml.YAMLError as err:
            raise UserError(f"--config {args.config!r} is not valid YAML: {err}") from None
        if file_config is not None and not isinstance(file_config, dict):
            raise UserError(f"--config {args.config!r} must hold a YAML mapping")
    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UserError(f"--set needs KEY=VALUE, got {item!r}")
        overrides[key.strip()] = yaml.safe_load(value)
    if args.jobs < 1:
        raise UserError(f"--jobs must be >= 1, got {args.jobs}")
    if args.seed_start < 0:
        raise UserError(f"--seed-start must be >= 0, got {args.seed_start}")
    run = {"steps": args.steps, "eval_every": args.eval_every,
           "eval_episodes": args.eval_episodes, "seeds": args.seeds}
    try:
        cfg = resolve_config(args.domain, args.algo, file_config, overrides, run)
        seeds = list(range(args.seed_start, args.seed_start + cfg["seeds"]))
        result = run_experiment(cfg, args.method or list(DEFAULT_METHODS), seeds, args.jobs,
                                show_progress=not args.quiet)
    except ValueError as err:
        raise UserError(str(err)) from None
    arguments = {k: v for k, v in vars(args).items() if k != "func"}
    paths = write_outputs(result, args.out, arguments=arguments)
    summary = json.loads(paths["summary.json"].read_text())
    for method, s in summary["methods"].items():
        print(f"{method:12s} final greedy return {s['final_return_mean']:.6g} "
              f"+- {s['final_return_ci95']:.3g} (95% CI, {len(seeds)} seeds)")
    print(f"wrote {', '.join(str(p) for p in paths.values())} in {result.wall_time_s:.1f} s")
    return 0
