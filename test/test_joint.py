"""Method `joint` (marl_ros.core.joint): one Q over the product of the sub-action indices on the
summed reward. Equal to a joint Q built by hand with numpy (gtd, gq: bit for bit; lspi, lstdq:
to rounding), masks (an illegal joint action is never taken), one exploration coin, rewards
summed, checkpoints that resume bit-identically, and the method wherever the others are: the
runner (GridWorld learns), `marl-ros experiment`, reproduce, offline learning and the learner
node over real DDS."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from ros_helpers import in_process_run, same_arrays, start_learner, start_sim
from std_msgs.msg import Float64MultiArray
from test_agent import train  # the runner's loop with the seeding protocol

from marl_ros.cli import main as marl_ros_main
from marl_ros.core.agent import Agent, make_agent
from marl_ros.core.deploy import FrozenPolicy
from marl_ros.core.divergence import DivergenceWatch, likely_cause
from marl_ros.core.joint import JointActions, JointLearner
from marl_ros.core.learners import make_learner
from marl_ros.core.td import GTD
from marl_ros.core.transitions import Transition, Transitions
from marl_ros.experiments.config import resolve_config
from marl_ros.experiments.fast_runs import fast_path_problem
from marl_ros.experiments.groups import run_seed_group
from marl_ros.experiments.reproduce.plan import load_paper, paper_text, plan
from marl_ros.experiments.runs import GreedyPolicy, features_for, run_seed
from marl_ros.experiments.seed_batch import batchable
from marl_ros.ros import messages, topics
from marl_ros.sims import make_domain

SIZES = (2, 2)  # the toy: two sub-actions of two indices, J = 4
F = 3
J = 4
GAMMA = 0.5
ALPHA = 0.5
LAMBDA1 = 2.0 ** -6  # alpha * lambda1 = 2^-7: the auto step is explicit, its factor dyadic
BETA = 0.25


# ----- the joint index ---------------------------------------------------------------------------


def test_joint_indices_are_c_order_and_a_joint_index_is_legal_iff_every_part_is():
    code = JointActions((3, 3, 3))
    assert code.size == 27 and code.index(np.array([2, 0, 1])) == 19
    assert code.composite(19).tolist() == [2, 0, 1]
    every = np.array(np.unravel_index(np.arange(27), (3, 3, 3))).T
    assert [code.index(a) for a in every] == list(range(27))
    assert code.indices(every).tolist() == list(range(27))
    legal = np.array([[False, True, True], [True, True, True], [True, False, True]])
    joint = code.legal(legal)
    assert joint.shape == (1, 27)
    assert joint[0].tolist() == [bool(legal[0, a] and legal[1, b] and legal[2, c])
                                 for a, b, c in every]
    batch = code.legal_batch(np.stack([legal, np.ones((3, 3), bool)]))
    assert batch.shape == (2, 1, 27) and np.array_equal(batch[0], joint) and batch[1].all()
    mixed = JointActions((2, 3))  # different sizes: padding index 2 of sub-action 0 never used
    assert mixed.table.tolist() == [[0, 0], [0, 1], [0, 2], [1, 0], [1, 1], [1, 2]]
    pad_legal = np.array([[True, True, True], [True, True, False]])
    assert mixed.legal(pad_legal)[0].tolist() == [True, True, False, True, True, False]


# ----- equal to a joint Q built by hand ----------------------------------------------------------


def toy_transitions() -> list[Transition]:
    """Binary features and dyadic rewards: every number of the updates is exact."""
    rng = np.random.default_rng(5)
    out = []
    for t in range(12):
        phi = rng.integers(0, 2, F).astype(float)
        next_phi = rng.integers(0, 2, F).astype(float)
        legal = np.ones((2, 2), bool)
        legal[t % 2, (t // 2) % 2] = t % 3 != 0  # some next states forbid an index
        terminal = t % 5 == 4
        next_actions = None if t % 4 == 1 or terminal else rng.integers(0, 2, 2)
        if next_actions is not None and not legal[[0, 1], next_actions].all():
            next_actions = np.array([int(np.flatnonzero(legal[i])[0]) for i in range(2)])
        out.append(Transition(phi, rng.integers(0, 2, 2), rng.integers(-8, 9, 2) / 4.0,
                              np.zeros(F) if terminal else next_phi, next_actions, legal,
                              terminal))
    return out


def hand_update(theta: np.ndarray, w: np.ndarray | None, tr: Transition, factor: float,
                explicit: bool, greedy_target: bool) -> None:
    """One update of a joint Q built by hand (theta, w: (F * J,) changed in place): Eq. 10 (or
    Greedy-GQ with w) with one sub-action of the J joint indices and the reward summed."""
    j = tr.actions[0] * 2 + tr.actions[1]  # C order over (2, 2)
    r = tr.rewards[0] + tr.rewards[1]
    q = tr.phi @ theta.reshape(F, J)
    joint_legal = np.array([tr.next_legal[0, a] and tr.next_legal[1, b]
                            for a in range(2) for b in range(2)])
    q_next = np.where(joint_legal, tr.next_phi @ theta.reshape(F, J), -np.inf)
    g = int(np.argmax(q_next))
    if tr.terminal:
        delta = r - q[j]
    elif greedy_target or tr.next_actions is None:
        delta = r + GAMMA * q_next[g] - q[j]
    else:
        delta = r + GAMMA * q_next[tr.next_actions[0] * 2 + tr.next_actions[1]] - q[j]
    if explicit:
        theta *= factor
    rows = np.arange(F) * J
    theta[rows + j] += (ALPHA * delta) * tr.phi
    if w is not None:
        w_phi = (tr.phi @ w.reshape(F, J))[j]
        w[rows + j] += (BETA * (delta - w_phi)) * tr.phi
        if not tr.terminal:
            theta[rows + g] += -(ALPHA * GAMMA * w_phi) * tr.next_phi
    if not explicit:
        theta *= factor


@pytest.mark.parametrize("algo", ["gtd", "gq"])
@pytest.mark.parametrize("step", ["explicit", "implicit"])
def test_td_joint_equals_a_joint_q_built_by_hand(algo, step):
    extra = {"beta": BETA} if algo == "gq" else {}
    learner = make_learner(algo, "joint", F, SIZES, GAMMA, 0, alpha=ALPHA, lambda1=LAMBDA1,
                           lambda2=0.5, regularizer_step=step, **extra)  # lambda2: no effect
    assert isinstance(learner, JointLearner) and learner.theta.shape == (F * J, 1)
    theta = np.zeros(F * J)
    w = np.zeros(F * J) if algo == "gq" else None
    factor = 1.0 - ALPHA * LAMBDA1 if step == "explicit" else 1.0 / (1.0 + ALPHA * LAMBDA1)
    for tr in toy_transitions():
        learner.update(tr)
        hand_update(theta, w, tr, factor, step == "explicit", algo == "gq")
        assert np.array_equal(learner.theta[:, 0], theta)
    assert theta.any() and learner.n_updates == 12
    if w is not None:
        assert np.array_equal(learner.secondary_weights[:, 0], w)
    assert np.array_equal(learner.omega, np.eye(2) / 2) and learner.n_omega_updates == 0
    # the greedy action is the legal joint action of the largest Q
    phi = np.array([1.0, 0.0, 1.0])
    legal = np.array([[True, True], [False, True]])
    q = phi @ theta.reshape(F, J)
    best = max((1, 3), key=lambda k: q[k])  # the joint indices with sub-action 1 at index 1
    assert learner.act(phi, legal, greedy=True).tolist() == [best // 2, best % 2]


@pytest.mark.parametrize("algo", ["lspi", "lstdq"])
def test_least_squares_joint_equals_the_joint_system_built_by_hand(algo):
    rng = np.random.default_rng(3)
    t = 40
    terminal = rng.random(t) < 0.2
    batch = Transitions(rng.random((t, F)), rng.integers(0, 2, (t, 2)), rng.normal(size=(t, 2)),
                        np.where(terminal[:, None], 0.0, rng.random((t, F))), terminal,
                        rng.random((t, 2, 2)) < 0.8)
    batch.next_legal[:, :, 0] = True  # every next state has a legal joint action
    learner = make_learner(algo, "joint", F, SIZES, GAMMA, 0, lambda1=1e-3, lambda2=5.0,
                           policy_iterations=1)
    learner.fit(batch)
    j = batch.actions[:, 0] * 2 + batch.actions[:, 1]
    r = batch.rewards[:, 0] + batch.rewards[:, 1]
    rows = np.arange(t)
    phi_sa = np.zeros((t, F, J))
    phi_sa[rows, :, j] = batch.phi
    pi = np.zeros(t, int)  # Theta = 0: the first legal joint index is greedy
    for k in range(t):
        legal = [batch.next_legal[k, 0, a] and batch.next_legal[k, 1, b] for a in range(2)
                 for b in range(2)]
        pi[k] = legal.index(True)
    phi_next = np.zeros((t, F, J))
    phi_next[rows, :, pi] = np.where(terminal[:, None], 0.0, GAMMA) * batch.next_phi
    phi_sa, psi = phi_sa.reshape(t, F * J), (phi_sa - phi_next).reshape(t, F * J)
    if algo == "lspi":  # Eq. 8's Theta-step with one sub-action
        system = 2.0 / t**2 * psi.T @ psi + 1e-3 * np.eye(F * J)
        rhs = 2.0 / t**2 * psi.T @ r
    else:  # LSTD-Q
        system = phi_sa.T @ psi / t + 1e-3 * np.eye(F * J)
        rhs = phi_sa.T @ r / t
    expected = np.linalg.solve(system, rhs)
    np.testing.assert_allclose(learner.theta[:, 0], expected, rtol=1e-9, atol=1e-12)
    assert np.array_equal(learner.omega, np.eye(2) / 2)


def test_rewards_are_summed_and_only_their_sum_matters():
    spread, summed = (make_learner("gtd", "joint", F, SIZES, GAMMA, 0, alpha=ALPHA)
                      for _ in range(2))
    for tr in toy_transitions():
        spread.update(tr)
        moved = np.array([tr.rewards.sum(), 0.0])
        summed.update(Transition(tr.phi, tr.actions, moved, tr.next_phi, tr.next_actions,
                                 tr.next_legal, tr.terminal))
    assert np.array_equal(spread.theta, summed.theta) and spread.theta.any()
    tr = toy_transitions()[0]
    inner = spread.joint_transition(Transition(tr.phi, np.array([1, 0]), np.array([1.0, 2.5]),
                                               tr.next_phi, np.array([0, 1]), tr.next_legal,
                                               False))
    assert inner.rewards.tolist() == [3.5]
    assert inner.actions.tolist() == [2] and inner.next_actions.tolist() == [1]


# ----- masks and exploration ---------------------------------------------------------------------


def pst_parts(algo: str = "gtd", **hyper):
    env = make_domain("pst")
    features = features_for(env, {})
    return env, make_agent(algo, "joint", features, env.sub_action_sizes, env.gamma, 1, **hyper)


def legal_action(env, actions: np.ndarray) -> bool:
    return all(bool(m[a]) for m, a in zip(env.valid_mask(), actions.tolist(), strict=True))


@pytest.mark.parametrize("epsilon", [1.0, 0.1])
def test_an_illegal_joint_action_is_never_taken_on_pst(epsilon):
    env, agent = pst_parts(epsilon=epsilon, alpha=0.05)
    actions = agent.begin_episode(env.reset(seed=1), env.valid_mask())
    for _ in range(3000):
        assert legal_action(env, actions)
        result = env.step(actions.tolist())
        actions = agent.step(result.rewards, result.state, result.terminal, result.truncated,
                             env.valid_mask())
        if actions is None:
            actions = agent.begin_episode(env.reset(), env.valid_mask())
    assert agent.episodes > 0 and agent.theta.any()
    # greedy, with a Theta that loves the illegal joint actions (retreat at base): never taken
    learner = agent.learner
    code = learner.actions
    theta = np.zeros_like(learner.theta)
    blocks = theta.reshape(learner.n_features, code.size)
    blocks[:, (code.table == 0).any(axis=1)] = 1e6
    learner.set_parameters(theta)
    policy = GreedyPolicy(theta, agent.features, env.sub_action_sizes)
    rng = np.random.default_rng(0)
    state = env.reset(seed=2)  # the UAVs at base, where retreat is illegal
    assert not env.valid_mask()[0][0]
    for _ in range(200):
        phi = agent.features(state)
        legal = learner.legal_array(env.valid_mask())
        for chosen in (learner.act(phi, legal, greedy=True), policy(state, env.valid_mask(), rng)):
            assert legal_action(env, chosen)
        result = env.step(learner.act(phi, legal, greedy=True).tolist())
        state = env.reset() if result.terminal or result.truncated else result.state
    # deploy (the learner node's greedy policy without updates): legal, and nothing learned
    deployed = Agent(FrozenPolicy(learner, np.random.default_rng(1)), agent.features)
    actions = deployed.begin_episode(env.reset(seed=3), env.valid_mask())
    for _ in range(300):
        assert legal_action(env, actions)
        result = env.step(actions.tolist())
        actions = deployed.step(result.rewards, result.state, result.terminal, result.truncated,
                                env.valid_mask())
        if actions is None:
            actions = deployed.begin_episode(env.reset(), env.valid_mask())
    assert np.array_equal(learner.theta, theta) and deployed.total_steps == 300


def test_epsilon_is_one_coin_for_a_uniformly_random_legal_joint_action():
    learner = make_learner("gtd", "joint", F, (3, 3, 3), GAMMA, 0, epsilon=0.3)
    code = learner.actions
    best = code.index(np.array([1, 2, 0]))
    theta = np.zeros((F * code.size, 1))
    theta[np.arange(F) * code.size + best] = 1.0
    learner.set_parameters(theta)
    legal = np.array([[False, True, True], [True, True, True], [True, True, True]])  # 18 legal
    phi = np.ones(F)
    draws = 18000
    counts = np.zeros(code.size, int)
    for _ in range(draws):
        counts[code.index(learner.act(phi, legal))] += 1
    joint_legal = code.legal(legal)[0]
    assert counts[~joint_legal].sum() == 0
    # one coin: greedy with probability 0.7, else uniform over the 18 legal joint actions
    assert abs(counts[best] / draws - (0.7 + 0.3 / 18)) < 0.015
    others = counts[joint_legal & (np.arange(code.size) != best)] / draws
    assert np.all(np.abs(others - 0.3 / 18) < 0.005)
    # a coin per sub-action would give the greedy joint action 0.85 * 0.8 * 0.8 = 0.54
    assert counts[best] / draws > 0.69


# ----- checkpoints -------------------------------------------------------------------------------


@pytest.mark.parametrize("algo, hyper", [("gtd", {}), ("gq", {}),
                                         ("lspi", {"lambda1": 1e-4, "batch_size": 300,
                                                   "policy_iterations": 3})])
def test_checkpoint_resume_is_bit_identical(algo, hyper, tmp_path):
    env_a, straight = pst_parts(algo, **hyper)
    env_b, first = pst_parts(algo, **hyper)
    end_a, _ = train(straight, env_a, 1500, 9)
    pending, _ = train(first, env_b, 700, 9)
    first.save(tmp_path / "ckpt.npz")
    resumed = Agent.load(tmp_path / "ckpt.npz")
    assert isinstance(resumed.learner, JointLearner)
    assert resumed.learner.config() == straight.learner.config()
    end_b, _ = train(resumed, env_b, 800, None, pending)
    assert np.array_equal(end_a, end_b)
    a, b = straight.learner.state_dict(), resumed.learner.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        assert np.array_equal(a[key], b[key]), key
    assert np.array_equal(b["omega_weights"], np.full(3, 1 / 3))
    assert straight.episodes == resumed.episodes and straight.theta.any()
    other = make_learner(algo, "mar", straight.learner.n_features, (3, 3, 3), 0.9, 1, **hyper)
    with pytest.raises(ValueError, match="checkpoint is for learner"):
        other.load_state_dict(a)
    with pytest.raises(ValueError, match="checkpoint is for learner"):
        resumed.learner.load_state_dict(other.state_dict())


def test_a_joint_learner_is_built_by_make_learner_only():
    with pytest.raises(ValueError, match="build it with make_learner"):
        GTD(F, SIZES, GAMMA, 0, method="joint")
    with pytest.raises(ValueError, match="lspi needs a d x d system"):
        make_learner("lspi", "joint", 115, (3,) * 6, 0.9, 0)  # PST, 6 UAVs: J = 729
    learner = make_learner("gtd", "joint", F, SIZES, GAMMA, 0)
    assert learner.hyper["method"] == "joint" and learner.config()["sub_action_sizes"] == [2, 2]
    assert make_learner(**learner.config()).config() == learner.config()
    learner.set_hyper("alpha", 0.01)
    assert learner.alpha == 0.01 and learner.hyper["alpha"] == 0.01
    with pytest.raises(ValueError, match="cannot change"):
        learner.set_hyper("omega_every", 2)


def test_divergence_watch_copes_with_one_joint_q():
    learner = make_learner("gtd", "joint", F, SIZES, GAMMA, 0, alpha=ALPHA)
    watch = DivergenceWatch(learner.gamma, learner.n_features, learner.n_rejected)
    for tr in toy_transitions():
        learner.update(tr)
        watch.saw_rewards(tr.rewards)
        assert watch.check(learner) is None
    assert watch.good_theta.shape == (F * J, 1)
    learner.set_parameters(np.full((F * J, 1), 1e30))
    assert "Theta entry" in watch.check(learner)
    learner.set_parameters(watch.good_theta, None)  # what the learner node puts back
    assert watch.check(learner) is None
    assert "alpha 0.5" in likely_cause(learner, np.ones(F))


# ----- the method wherever the others are --------------------------------------------------------


def gridworld_gtd(steps: int = 10000):
    return resolve_config("gridworld", "gtd", run={"steps": steps, "eval_every": steps // 4,
                                                   "eval_episodes": 3})


def test_run_seed_with_method_joint_learns_gridworld():
    cfg = gridworld_gtd()
    assert fast_path_problem(cfg, method="joint") is None  # compiled (test_fast.py)
    assert not batchable(cfg, "joint") and batchable(cfg, "mar")
    (run,) = run_seed_group(cfg, "joint", [0])  # compiled; equal to run_seed below
    returns = [r["eval_return"] for r in run.records]
    assert returns[-1] > returns[0] and returns[-1] > 0.9, returns
    assert run.theta.shape == (54 * 9, 1) and np.array_equal(run.omegas[-1], np.eye(2) / 2)
    assert {r["omega_abs_sum"] for r in run.records} == {1.0}
    again = run_seed_group(gridworld_gtd(2000), "joint", [0, 1, 2])  # no batch
    for seed, group_run in enumerate(again):
        alone = run_seed(gridworld_gtd(2000), "joint", seed)
        assert group_run.records == alone.records
        assert np.array_equal(group_run.theta, alone.theta)


def test_marl_ros_experiment_runs_method_joint(tmp_path, capsys):
    out = tmp_path / "exp"
    code = marl_ros_main(["experiment", "--domain", "gridworld", "--algo", "lspi", "--method",
                          "mar", "--method", "joint", "--seeds", "2", "--steps", "1000",
                          "--eval-every", "500", "--eval-episodes", "2", "--out", str(out),
                          "--quiet"])
    assert code == 0
    printed = capsys.readouterr().out
    assert f"{'joint':12s} final greedy return" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["methods"]) == {"mar", "joint"}
    assert "mar_minus_joint" in summary["comparisons"]
    with np.load(out / "omega.npz") as omegas:
        assert np.array_equal(omegas["joint_seed1"], np.broadcast_to(np.eye(2) / 2, (3, 2, 2)))


def test_reproduce_takes_joint_from_the_paper_config(tmp_path):
    paper = yaml.safe_load(paper_text())
    paper["methods"] = ["mar", "joint"]
    for spec in paper["figures"].values():  # every panel takes the top-level list
        spec.pop("methods", None)
    config = tmp_path / "paper.yaml"
    config.write_text(yaml.safe_dump(paper))
    tasks = plan(load_paper(config, quick=True), ["fig1a", "fig1b", "fig1c"])
    assert {t.method for t in tasks} == {"mar", "joint"}
    out = tmp_path / "out"
    result = subprocess.run([str(Path(sys.executable).parent / "marl-ros"), "reproduce",
                             "--quiet", "--config", str(config), "--quick", "--only", "fig1b",
                             "--seeds", "2", "--out", str(out)],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    rows = (out / "fig1b_pst_gtd.csv").read_text().splitlines()
    assert sum(1 for row in rows if row.startswith("pst,gtd,joint,")) > 0
    paper["methods"] = ["mar", "jointly"]
    config.write_text(yaml.safe_dump(paper))
    with pytest.raises(ValueError, match="unknown method 'jointly'"):
        load_paper(config)


def test_learn_offline_fits_method_joint(tmp_path):
    from marl_ros.recording.mcap_io import open_recording
    from marl_ros.recording.offline import evaluate_model, learn_offline, read_transitions
    from marl_ros.recording.synthetic import SyntheticRun, write_run

    log = tmp_path / "pst.mcap"
    write_run(log, SyntheticRun(domain="pst", steps=1500, seed=2))
    model, logged, agent = learn_offline(log, "gtd", "joint", tmp_path / "model.npz",
                                         hyper={"target": "greedy", "alpha": 0.05},
                                         compiled=True)  # the inner learner's compiled steps
    assert logged.counts["fitted_compiled"] == logged.counts["used"] > 1000
    loaded = Agent.load(model)
    assert isinstance(loaded.learner, JointLearner) and loaded.learner.config()["method"] == \
        "joint"
    assert np.array_equal(loaded.theta, agent.theta) and loaded.theta.any()
    # the same as a one-sub-action learner of the 27 joint indices fitted to the summed rewards
    logged = read_transitions(open_recording(log))
    env = make_domain("pst")
    features = features_for(env, {})
    hyper = {k: v for k, v in agent.learner.hyper.items() if k != "method"}
    plain = make_learner("gtd", "plain", features.n_features, (27,), env.gamma, 0, **hyper)
    code = JointActions((3, 3, 3))
    for k in range(len(logged)):
        terminal = bool(logged.terminals[k])
        plain.update(Transition(
            features(logged.states[k]), np.array([code.index(logged.actions[k])]),
            np.array([logged.rewards[k].sum()]),
            np.zeros(features.n_features) if terminal else features(logged.next_states[k]),
            None, code.legal(logged.next_masks[k]), terminal))
    assert np.array_equal(plain.theta, loaded.theta)
    mean_return, _, domain = evaluate_model(model, episodes=2)
    assert domain == "pst" and np.isfinite(mean_return)
    lspi_model, _, _ = learn_offline(log, "lspi", "joint", tmp_path / "lspi.npz",
                                     hyper={"lambda1": 1e-4})
    assert Agent.load(lspi_model).learner.algo == "lspi"


def test_the_learner_node_learns_with_method_joint(nodes, probe, tmp_path):
    steps, seed = 600, 4
    omegas = []
    probe.node.create_subscription(Float64MultiArray, "/omega",
                                   lambda msg: omegas.append(messages.decode_omega(msg)),
                                   topics.LATCHED_QOS)
    learner = start_learner(nodes, "method:=joint", f"seed:={seed}", f"max_steps:={steps}",
                            f"checkpoint:={tmp_path / 'joint.npz'}", "publish_every:=100")
    # the probe knows the learner before the run (a few hundred steps) can be over
    probe.wait_for(lambda: probe.node.count_publishers("/omega") > 0, 30, "the learner")
    start_sim(nodes, "gridworld", f"seed:={seed}")
    probe.wait_for(lambda: learner.poll() is not None, 120, "the learner to finish")
    assert learner.returncode == 0, nodes.log(learner)
    log = nodes.log(learner)
    assert "learner gtd/joint" in log and "[ERROR]" not in log
    ros = Agent.load(tmp_path / "joint.npz")
    agent, returns = in_process_run("gridworld", seed, steps, method="joint")
    assert ros.learner.config() == agent.learner.config()
    assert same_arrays(ros.theta, agent.theta) and ros.theta.shape == (54 * 9, 1)
    assert ros.total_steps == steps and ros.episodes == len(returns)
    assert omegas, "no Omega on /omega"
    omega, names = omegas[-1]
    assert np.array_equal(omega, np.eye(2) / 2) and names == ("vertical", "horizontal")
