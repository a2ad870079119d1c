"""The compiled per-step kernels (`marl_ros.core.fast.steps`, what the learner node runs) against
the Python path of record, driven through `Agent` exactly as the node drives it: every action,
Theta, Omega, the counters and the TD errors, bit for bit, for every domain, algorithm and
method, with the options the compiled code has, when the two paths alternate step by step, and
across changes made from outside (`set_hyper`, `set_parameters`, a checkpoint). A planted 1e-15
relative error in Theta is caught. Nothing is compared with a tolerance."""

from __future__ import annotations

import copy
import itertools
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import marl_ros
from marl_ros.core.agent import Agent
from marl_ros.core.fast.background import BackgroundSteps
from marl_ros.core.fast.steps import CompiledSteps, JointSteps, compiled_steps, steps_problem
from marl_ros.core.learners import make_learner
from marl_ros.core.transitions import Transition
from marl_ros.experiments.config import resolve_config
from marl_ros.experiments.runs import build_agent, make_env
from marl_ros.ros.procs import wait_for

# The first test may compile the kernels (an empty numba cache: about half a minute).
pytestmark = pytest.mark.timeout(600)

STEPS = {"gridworld": 1200, "pst": 800, "helicopter": 600}


def _agent(domain: str, algo: str, method: str, seed: int, **hyper: object) -> tuple:
    cfg = resolve_config(domain, algo, None, hyper, {"steps": STEPS[domain]})
    env = make_env(cfg)
    return env, build_agent(cfg, method, seed, env)


def _trace(domain: str, algo: str, method: str, path: str, seed: int = 3,
           perturb: tuple[int, float] | None = None, between=None, **hyper: object) -> dict:
    """A training run of STEPS[domain] steps through `Agent`; path "python", "compiled" or
    "alternate" (a new choice every step). `between(agent, step)` may change the learner from
    outside between steps. Returns every action and the final state."""
    env, agent = _agent(domain, algo, method, seed, **hyper)
    learner = agent.learner
    compiled = compiled_steps(learner, perturb) if path != "python" else None
    actions = agent.begin_episode(env.reset(seed=seed), env.valid_mask())
    taken, td_errors = [], []
    for step in range(STEPS[domain]):
        if path == "alternate":
            agent.steps = compiled if step % 2 else learner
        elif path == "compiled":
            agent.steps = compiled
        if between is not None:
            between(agent, step)
        taken.append(actions.tolist())
        result = env.step(actions.tolist())
        actions = agent.step(result.rewards, result.state, result.terminal, result.truncated,
                             env.valid_mask())
        td_errors.append(learner.last_td_error.tolist())
        if actions is None:
            actions = agent.begin_episode(env.reset(), env.valid_mask())
    inner = getattr(learner, "inner", learner)  # method joint: its inner learner counts
    return {"actions": taken, "td_errors": td_errors, "theta": learner.theta,
            "omega": learner.omega, "step": learner.step_mode,
            "counters": (learner.n_updates, learner.n_rejected, learner.n_omega_updates,
                         inner.n_episodes),
            "rng": learner.rng.bit_generator.state["state"], "episodes": agent.episodes}


def _assert_same(got: dict, want: dict) -> None:
    assert got["actions"] == want["actions"]
    assert got["td_errors"] == want["td_errors"]
    np.testing.assert_array_equal(got["theta"], want["theta"], strict=True)
    assert got["theta"].tobytes() == want["theta"].tobytes()  # the signs of zeros too
    np.testing.assert_array_equal(got["omega"], want["omega"], strict=True)
    assert (got["step"], got["counters"], got["rng"], got["episodes"]) == \
        (want["step"], want["counters"], want["rng"], want["episodes"])


@pytest.mark.parametrize("domain, algo, method", list(itertools.product(
    ("gridworld", "pst", "helicopter"), ("gtd", "gq"), ("mar", "independent", "plain"))))
def test_compiled_steps_give_the_python_path_bit_for_bit(domain, algo, method):
    want = _trace(domain, algo, method, "python")
    assert want["theta"].any() and want["counters"][0] == STEPS[domain]
    _assert_same(_trace(domain, algo, method, "compiled"), want)
    _assert_same(_trace(domain, algo, method, "alternate"), want)


@pytest.mark.parametrize("domain, algo", list(itertools.product(
    ("gridworld", "pst", "helicopter"), ("gtd", "gq"))))
def test_method_joint_steps_give_the_python_path_bit_for_bit(domain, algo):
    """A JointLearner: its own joint mapping around its inner learner's compiled steps."""
    want = _trace(domain, algo, "joint", "python")
    assert want["theta"].any() and want["theta"].shape[1] == 1
    _assert_same(_trace(domain, algo, "joint", "compiled"), want)
    _assert_same(_trace(domain, algo, "joint", "alternate"), want)
    with pytest.raises(AssertionError):
        _assert_same(_trace(domain, algo, "joint", "compiled", perturb=(300, 1e-15)), want)


@pytest.mark.parametrize("domain, hyper", [
    ("pst", {"step_size": "boyan", "rewards": "summed", "target": "greedy"}),
    ("gridworld", {"step_size": "normalized", "reward_scale": 0.5, "hysteresis": 0.5,
                   "regularizer_step": "implicit", "omega_every": 7}),
    ("helicopter", {"regularizer_step": "explicit", "lambda2": 0.01}),
    # a negative scalar step (1 - alpha lambda1 = -0.5): zeros of Theta become -0.0
    ("gridworld", {"regularizer_step": "explicit", "lambda1": 15.0, "lambda2": 0.0}),
])
def test_the_compiled_options_too(domain, hyper):
    want = _trace(domain, "gtd", "mar", "python", **hyper)
    _assert_same(_trace(domain, "gtd", "mar", "alternate", **hyper), want)


def test_a_diverging_step_size_rejects_the_same_updates():
    """Theta overflows: updates are rejected, Q values reach inf/NaN, Eq. 11's scaled path."""
    hyper = {"alpha": 50.0, "regularizer_step": "explicit", "lambda1": 0.0, "lambda2": 0.0}
    with np.errstate(all="ignore"):
        want = _trace("helicopter", "gtd", "mar", "python", seed=1, **hyper)
        assert want["counters"][1] > 0  # rejected updates happened
        _assert_same(_trace("helicopter", "gtd", "mar", "alternate", seed=1, **hyper), want)


def test_changes_from_outside_are_seen():
    """The node changes a running learner: `ros2 param set` (set_hyper), the divergence
    watch's warm start (set_parameters) and a checkpoint put back (load_state_dict)."""
    saved = {}

    def between(agent: Agent, step: int) -> None:
        learner = agent.learner
        if step == 200:
            learner.set_hyper("alpha", 0.05)
            learner.set_hyper("epsilon", 0.3)
        elif step == 400:
            saved.update(learner.state_dict())
        elif step == 500:
            learner.set_parameters(learner.theta * -0.5, np.diag([0.7, 0.3]))
        elif step == 700:
            learner.load_state_dict(saved)

    want = _trace("gridworld", "gtd", "mar", "python", between=between)
    _assert_same(_trace("gridworld", "gtd", "mar", "compiled", between=between), want)


@pytest.mark.parametrize("domain", ["gridworld", "pst", "helicopter"])
def test_planted_perturbation_is_caught(domain):
    want = _trace(domain, "gtd", "mar", "python")
    _assert_same(_trace(domain, "gtd", "mar", "compiled", perturb=(300, 0.0)), want)
    with pytest.raises(AssertionError):
        _assert_same(_trace(domain, "gtd", "mar", "compiled", perturb=(300, 1e-15)), want)


def test_greedy_acting_and_other_generators_stay_on_the_learner():
    env, agent = _agent("gridworld", "gtd", "mar", 0)
    learner, phi = agent.learner, agent.features(np.asarray(env.reset(seed=0), float))
    steps = CompiledSteps(learner)
    legal = learner.legal_array(env.valid_mask())
    before = learner.rng.bit_generator.state
    a = steps.act(phi, legal, rng=np.random.default_rng(5))
    b = learner.act(phi, legal, rng=np.random.default_rng(5))
    assert a.tolist() == b.tolist() and learner.rng.bit_generator.state == before
    greedy = steps.act(phi, legal, greedy=True)  # ties broken by the learner's generator
    after = learner.rng.bit_generator.state
    learner.rng.bit_generator.state = before
    assert learner.act(phi, legal, greedy=True).tolist() == greedy.tolist()
    assert learner.rng.bit_generator.state == after


@pytest.mark.parametrize("config, reason", [
    ({"algo": "lspi"}, "not LSPI"),
    ({"method": "joint", "algo": "lspi"}, "not LSPI"),
    ({"trace_lambda": 0.5}, "trace_lambda=0.5"),
    ({"sub_action_sizes": [3]}, "one sub-action"),
])
def test_what_has_no_compiled_steps_says_why(config, reason):
    args = {"algo": "gtd", "method": "mar", "n_features": 4, "sub_action_sizes": [2, 3],
            "gamma": 0.9, "seed": 0, **config}
    learner = make_learner(**args)
    problem = steps_problem(learner)
    assert problem is not None and reason.removeprefix("not ") in problem
    with pytest.raises(ValueError, match="no compiled steps"):
        CompiledSteps(learner)


def test_background_loading_switches_once_ready():
    reports = []
    background = BackgroundSteps(True, lambda seconds, problem: reports.append(problem))
    _, agent = _agent("pst", "gtd", "mar", 0)
    lspi = make_learner("lspi", "mar", 4, [2, 2], 0.9, 0)
    wait_for(lambda: reports, 300, "the kernels to load", poll=0.05)
    assert reports == [None] and background.ready
    steps = background.steps_for(agent.learner)
    assert isinstance(steps, CompiledSteps) and steps.learner is agent.learner
    assert background.steps_for(agent.learner) is steps  # one per learner
    assert background.steps_for(lspi) is lspi  # no compiled twin: the learner itself
    _, joint = _agent("pst", "gtd", "joint", 0)
    joint_steps = background.steps_for(joint.learner)
    assert isinstance(joint_steps, JointSteps) and joint_steps.learner is joint.learner
    with pytest.raises(ValueError, match="JointSteps"):
        CompiledSteps(joint.learner)
    off = BackgroundSteps(False)
    assert off.steps_for(agent.learner) is agent.learner and off.problem == "off"


def test_marl_ros_compile_loads_the_kernels_ahead_of_time():
    run = subprocess.run([sys.executable, "-m", "marl_ros.cli", "compile"], capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    assert re.fullmatch(r"cache: \S+/marl_ros_fast_[0-9a-f]{24}\n"
                        r"per-step kernels \(learner node\): \d+\.\d s\n", run.stdout), run.stdout


def test_marl_ros_compile_runs_compiles_the_whole_run_kernels_in_a_second_process():
    run = subprocess.run([sys.executable, "-m", "marl_ros.cli", "compile", "--runs"],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr
    assert re.fullmatch(r"cache: \S+/marl_ros_fast_[0-9a-f]{24}\n"
                        r"per-step kernels \(learner node\): \d+\.\d s\n"
                        r"whole-run episode starts and evaluation: \d+\.\d s\n"
                        r"whole-run training kernels \(the other process\): \d+\.\d s\n"
                        r"whole-run kernels \(every domain and figure\): \d+\.\d s\n"
                        r"all, side by side in two processes: \d+\.\d s\n", run.stdout), \
        run.stdout


def test_compile_part_is_checked() -> None:
    from marl_ros.experiments.fast_runs import compile_part

    with pytest.raises(ValueError, match="part must be 'training' or 'the rest', not 'all'"):
        compile_part("all")


_CACHE_PATH = "from marl_ros.core.fast.cache import cache_path; print(cache_path())"
_LOAD = ("import marl_ros; from marl_ros.core.fast.steps import warm_up; warm_up(); "
         f"print(marl_ros.__file__); {_CACHE_PATH}")


def _python(code: str, pythonpath: Path | None = None, **env: str) -> list[str]:
    """The stdout lines of a fresh process running `code` (with the package copy on
    `pythonpath`, if given, and `env` added)."""
    env = dict(os.environ, **env)
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, env=env, cwd=pythonpath or Path.cwd())
    assert run.returncode == 0, run.stdout + run.stderr
    return run.stdout.strip().splitlines()


def _load_kernels(pythonpath: Path | None = None) -> tuple[str, str, str]:
    """The package file, the cache folder and numba's cache log of a fresh process that loads
    the per-step kernels (from the copy on `pythonpath`, if given)."""
    *log, package, folder = _python(_LOAD, pythonpath, NUMBA_DEBUG_CACHE="1")
    return package, folder, "\n".join(log)


def test_a_copy_of_the_sources_elsewhere_loads_what_was_compiled(tmp_path):
    """The cache is filed by the hash of the sources, not by their path: a copy (as `colcon
    build` installs) loads the kernels this checkout compiled; an edited copy has its own."""
    _, ours, _ = _load_kernels()  # compiles them, if the cache had not
    copy = tmp_path / "copy"
    shutil.copytree(Path(marl_ros.__file__).parent, copy / "marl_ros",
                    ignore=shutil.ignore_patterns("__pycache__"))
    package, folder, log = _load_kernels(copy)
    assert package == str(copy / "marl_ros" / "__init__.py")
    assert folder == ours and os.path.basename(folder).startswith("marl_ros_fast_")
    assert log.count("[cache] data loaded from") >= 3 and "data saved to" not in log, log
    edited = copy / "marl_ros" / "core" / "fast" / "steps.py"
    edited.write_text(edited.read_text() + "\n# an edit\n")
    own_folder = Path(_python(_CACHE_PATH, copy, NUMBA_CACHE_DIR=str(tmp_path / "cache"))[-1])
    assert own_folder.parent == tmp_path / "cache"  # NUMBA_CACHE_DIR first
    assert own_folder.name.startswith("marl_ros_fast_") and own_folder.name != Path(ours).name


def test_a_negative_zero_left_by_the_other_path_is_seen():
    """Theta may hold -0.0 after the Python path's steps (an underflow does it); the compiled
    TD part then must not skip the features that are 0 (`gtd.add_to_block`)."""
    env, agent = _agent("gridworld", "gtd", "independent", 0, regularizer_step="implicit")
    learner = agent.learner
    steps = CompiledSteps(learner)
    phi = agent.features(np.asarray(env.reset(seed=0), float))
    legal = learner.legal_array(env.valid_mask())
    actions = learner.act(phi, legal)
    step = Transition(phi, actions, np.array([1.0, -1.0]), phi, actions, legal, False)
    learner.update(step)  # the Python path
    theta = learner.td_state.theta[0]
    theta[theta == 0.0] = -0.0  # what an underflow leaves there
    twin = copy.deepcopy(learner)
    steps.update(step)
    twin.update(step)
    assert np.signbit(learner.theta).any()
    assert learner.theta.tobytes() == twin.theta.tobytes()


def _logged(domain: str, agent: Agent, seed: int, steps: int, next_actions: bool = True):
    """A random policy's log of `steps` steps as `agent.transitions` (two halves, as
    learn-offline fits it chunk by chunk)."""
    env, rng = make_env(resolve_config(domain, "gtd")), np.random.default_rng(seed)
    rows = {k: [] for k in ("s", "a", "r", "s2", "t", "m")}
    state = env.reset(seed=seed)
    for _ in range(steps):
        action = [int(rng.choice(np.flatnonzero(m))) for m in env.valid_mask()]
        result = env.step(action)
        for key, value in zip(rows, (state, action, result.rewards, result.state,
                                     result.terminal, env.valid_mask()), strict=True):
            rows[key].append(value)
        state = env.reset() if result.done else result.state
    log = {k: np.array(v) for k, v in rows.items() if k != "m"}
    width = max(len(m) for m in rows["m"][0])
    masks = np.zeros((steps, len(rows["m"][0]), width), bool)
    for t, ms in enumerate(rows["m"]):
        for i, m in enumerate(ms):
            masks[t, i, :len(m)] = m
    later = np.roll(log["a"], -1, axis=0)  # the next step's action (any legal index will do)
    half = steps // 2
    return [agent.transitions(log["s"][part], log["a"][part], log["r"][part], log["s2"][part],
                              log["t"][part], masks[part],
                              later[part] if next_actions else None)
            for part in (slice(0, half), slice(half, steps))]


@pytest.mark.parametrize("domain, algo, method, hyper, next_actions", [
    ("gridworld", "gtd", "mar", {"target": "sarsa"}, True),
    ("pst", "gtd", "independent", {"target": "greedy", "step_size": "boyan"}, True),
    ("helicopter", "gtd", "mar", {"target": "greedy"}, False),
    ("helicopter", "gq", "mar", {}, True),
    ("pst", "gtd", "joint", {"target": "sarsa"}, True),
    ("gridworld", "gtd", "mar", {"target": "sarsa"}, False),  # one by one: no a'
])
def test_a_batch_in_one_compiled_call_is_the_python_fit(domain, algo, method, hyper,
                                                         next_actions):
    """`update_batch` (learn-offline's gtd fit) gives `fit`'s Theta, Omega, counters and TD
    errors bit for bit, chunk after chunk; a planted 1e-15 in Theta is caught."""
    def fitted(how: str) -> Any:
        _, agent = _agent(domain, algo, method, 3, **hyper)
        learner = agent.learner
        steps = compiled_steps(learner, (150, 1e-15) if how == "perturbed" else None)
        for batch in _logged(domain, agent, 5, 500, next_actions):
            if how == "python":
                learner.fit(batch, epochs=1)
            else:
                steps.update_batch(batch)
        return learner

    want, got = fitted("python"), fitted("compiled")
    assert want.theta.any() and want.n_updates + want.n_rejected == 500
    for name in ("theta", "omega", "last_td_error"):
        assert getattr(got, name).tobytes() == getattr(want, name).tobytes(), name
    assert (got.n_updates, got.n_rejected, got.n_omega_updates) == \
        (want.n_updates, want.n_rejected, want.n_omega_updates)
    if next_actions:
        assert fitted("perturbed").theta.tobytes() != want.theta.tobytes()
