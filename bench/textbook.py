"""Updates per second of the learners (gtd, gq, lspi; method mar) per domain, single process,
side by side with a textbook implementation measured in the same run on the same transitions:
explicit phi_i(s, a_i) = phi(s) (x) e_{a_i} vectors, the full Eq. 10 gradient, and Omega by
`scipy.linalg.sqrtm` and `numpy.linalg.inv` at every step (LSPI: the Kronecker system of Eq. 8
built explicitly and solved with `numpy.linalg.inv`). Both start from the same Theta and Omega;
the largest difference of their Theta after 1000 updates (relative to the largest entry) is
printed too: the two compute the same thing.

    .venv/bin/python bench/textbook.py [--updates 20000] [--domains pst helicopter]

Also prints agent steps per second (features + epsilon-greedy act + update, the runner's
per-step cost without the simulator).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import scipy.linalg
from threadpoolctl import threadpool_limits

from marl_ros.core.acting import greedy_values
from marl_ros.core.features import sub_action_features
from marl_ros.core.transitions import Transition, Transitions
from marl_ros.experiments.config import resolve_config
from marl_ros.experiments.runs import build_agent
from marl_ros.sims import make_domain

HYPER = {"lambda1": 1e-3, "lambda2": 1e-3, "epsilon": 0.1}


def collect(domain: str, steps: int, seed: int = 0):  # noqa: ANN201
    """A random legal policy's transitions in feature space, and the agent used to map them."""
    cfg = resolve_config(domain, "gtd", run={"steps": 1, "eval_every": 1, "eval_episodes": 1})
    env = make_domain(domain)
    agent = build_agent(cfg, "mar", seed, env)
    rng = np.random.default_rng(seed)
    rows = {k: [] for k in ("s", "a", "r", "s2", "t", "legal")}
    state = env.reset(seed=seed)
    for _ in range(steps):
        masks = env.valid_mask()
        action = np.array([rng.choice(np.flatnonzero(m)) for m in masks])
        result = env.step(action.tolist())
        for key, value in zip(("s", "a", "r", "s2", "t"),
                              (state, action, result.rewards, result.state, result.terminal),
                              strict=True):
            rows[key].append(value)
        rows["legal"].append(agent.learner.legal_array(env.valid_mask()).copy())
        state = env.reset() if result.done else result.state
    batch = agent.transitions(np.array(rows["s"]), np.array(rows["a"]), np.array(rows["r"]),
                              np.array(rows["s2"]), np.array(rows["t"]))
    batch.next_legal[:] = np.array(rows["legal"])
    # the next action taken, for the SARSA target (the logged one; random policy)
    batch.next_actions = np.roll(batch.actions, -1, axis=0)
    return cfg, env, batch


def learner_for(cfg: dict, env, algo: str, **extra):  # noqa: ANN001, ANN201
    """The benchmark's learner `algo` (method mar) for a domain, with HYPER and `extra`."""
    hyper = {**HYPER, **extra}
    if algo in ("gtd", "gq"):
        hyper.update(alpha=1e-3, regularizer_step="explicit")
    if algo == "gq":
        hyper.update(beta=1e-4)
    return build_agent({**cfg, "algo": algo, "hyper": hyper}, "mar", 0, env).learner


# ----- textbook references ---------------------------------------------------------------------


class TextbookTD:
    """Algorithm 4 / Greedy-GQ as written: explicit phi_i vectors, the full d x N gradient of
    Eq. 10, Omega = sqrtm(Theta^T Theta + eps I) / tr(...) and numpy.linalg.inv every step."""

    def __init__(self, learner) -> None:  # noqa: ANN001
        self.n, self.a = learner.n_sub_actions, learner.n_indices
        self.alpha, self.gamma = learner.alpha, learner.gamma
        self.l1, self.l2, self.eps = learner.lambda1, learner.lambda2, learner.omega_eps
        self.theta = learner.theta
        self.omega = learner.omega
        self.gq = learner.algo == "gq"
        self.beta = getattr(learner, "beta", 0.0)
        self.w = np.zeros_like(self.theta)

    def update(self, tr: Transition) -> None:
        """One textbook update from a transition."""
        phi, actions, rewards, next_phi = tr.phi, tr.actions, tr.rewards, tr.next_phi
        next_actions, legal, terminal = tr.next_actions, tr.next_legal, tr.terminal
        n, a = self.n, self.a
        grad = np.zeros_like(self.theta)
        correction = np.zeros_like(self.theta)
        for i in range(n):
            phi_i = sub_action_features(phi, actions[i], a)
            if terminal:
                target, next_i = 0.0, np.zeros_like(phi_i)
            else:
                if self.gq:
                    q = [self.theta[:, i] @ sub_action_features(next_phi, b, a) for b in range(a)]
                    best, _ = greedy_values(np.array([q]), legal[i:i + 1])
                    next_i = sub_action_features(next_phi, int(best[0]), a)
                else:
                    next_i = sub_action_features(next_phi, next_actions[i], a)
                target = self.theta[:, i] @ next_i
            delta = rewards[i] + self.gamma * target - self.theta[:, i] @ phi_i
            grad += delta * np.outer(phi_i, np.eye(n)[i])
            if self.gq:
                w_phi = self.w[:, i] @ phi_i
                correction[:, i] = self.gamma * w_phi * next_i
                self.w[:, i] += self.beta * (delta - w_phi) * phi_i
        omega_inv = np.linalg.inv(self.omega)
        reg = self.theta @ (self.l1 * np.eye(n) + self.l2 * omega_inv)
        self.theta = self.theta + self.alpha * (grad - correction - reg)
        root = scipy.linalg.sqrtm(self.theta.T @ self.theta + self.eps * np.eye(n)).real
        self.omega = root / np.trace(root)


class TextbookLSPI:
    """Algorithm 3 as written: Psi_i rows from explicit phi_i vectors, the dN x dN system of
    Eq. 8 built with np.kron and solved by an explicit inverse, Omega by sqrtm."""

    def __init__(self, learner) -> None:  # noqa: ANN001
        self.learner = learner
        self.n, self.a = learner.n_sub_actions, learner.n_indices
        self.theta = learner.theta
        self.omega = learner.omega
        self.buffer: list = []

    def update(self, tr: Transition) -> None:
        """Store the sample; fit every batch_size samples."""
        self.buffer.append((tr.phi, tr.actions, tr.rewards, tr.next_phi, tr.next_legal,
                            tr.terminal))
        if len(self.buffer) == self.learner.batch_size:
            self.fit()
            self.buffer = []

    def fit(self) -> None:
        """Policy iteration on the stored samples, as Algorithm 3 writes it."""
        lr, n, a = self.learner, self.n, self.a
        t = len(self.buffer)
        d = self.theta.shape[0]
        for _ in range(lr.policy_iterations):
            psis = [np.zeros((t, d)) for _ in range(n)]
            for k, (phi, acts, _, nphi, legal, term) in enumerate(self.buffer):
                for i in range(n):
                    psi = sub_action_features(phi, acts[i], a)
                    if not term:
                        q = [self.theta[:, i] @ sub_action_features(nphi, b, a) for b in range(a)]
                        best, _ = greedy_values(np.array([q]), legal[i:i + 1])
                        psi = psi - lr.gamma * sub_action_features(nphi, int(best[0]), a)
                    psis[i][k] = psi
            rewards = np.array([row[2] for row in self.buffer])
            for _ in range(lr.alternations):
                omega_inv = np.linalg.inv(self.omega)
                big = scipy.linalg.block_diag(*[2 / t**2 * p.T @ p for p in psis])
                big += lr.lambda1 * np.eye(d * n) + lr.lambda2 * np.kron(omega_inv, np.eye(d))
                rhs = np.concatenate([2 / t**2 * p.T @ rewards[:, i] for i, p in enumerate(psis)])
                self.theta = (np.linalg.inv(big) @ rhs).reshape(n, d).T
                root = scipy.linalg.sqrtm(self.theta.T @ self.theta
                                          + lr.omega_eps * np.eye(n)).real
                self.omega = root / np.trace(root)


# ----- timing ---------------------------------------------------------------------------------


def rate(learner, batch: Transitions, count: int, repeats: int = 1) -> float:  # noqa: ANN001
    """Updates per second over `count` updates cycling through the batch (the best of
    `repeats` consecutive rounds, continuing the same learner: the machine may be shared)."""
    t = len(batch)
    rows = [batch[k] for k in range(t)]
    best = 0.0
    for _ in range(repeats):
        started = time.perf_counter()
        for k in range(count):
            learner.update(rows[k % t])
        best = max(best, count / (time.perf_counter() - started))
    return best


def agent_rate(cfg: dict, env, count: int) -> float:  # noqa: ANN001
    """Agent steps per second (features + act + update, one round) fed with a random
    policy's logged observations (the simulator's own time is not counted)."""
    rng = np.random.default_rng(0)
    log = []
    state = env.reset(seed=0)
    for _ in range(2000):
        result = env.step([int(rng.choice(np.flatnonzero(m))) for m in env.valid_mask()])
        log.append((result.rewards, result.state, result.terminal, env.valid_mask()))
        if result.done:
            log.append((None, env.reset(), False, env.valid_mask()))
    agent = build_agent(cfg, "mar", 0, env)
    agent.begin_episode(state, env.valid_mask())
    started = time.perf_counter()
    done = 0
    while done < count:
        for rewards, next_state, terminal, masks in log:
            if rewards is None:
                agent.begin_episode(next_state, masks)
                continue
            agent.step(rewards, next_state, terminal, False, masks)
            done += 1
            if done == count:
                break
    return count / (time.perf_counter() - started)


def main() -> None:
    """Print the table of rates per domain and learner."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--updates", type=int, default=20000, help="timed updates (ours)")
    parser.add_argument("--reference-updates", type=int, default=1000)
    parser.add_argument("--lspi-samples", type=int, default=4000)
    parser.add_argument("--domains", nargs="+", default=["gridworld", "pst", "helicopter"])
    parser.add_argument("--repeats", type=int, default=3, help="timed rounds, best reported")
    args = parser.parse_args()
    threadpool_limits(1, user_api="blas")  # single process, single thread: both sides alike

    print(f"{'domain':10s} {'learner':7s} {'d x N':>8s} {'ours/s':>10s} {'textbook/s':>11s} "
          f"{'ratio':>7s} {'rel. dTheta':>11s}")
    for domain in args.domains:
        cfg, env, batch = collect(domain, 3000)
        for algo in ("gtd", "gq", "lspi"):
            if algo == "lspi":
                extra = dict(batch_size=1000, policy_iterations=2, alternations=3,
                             alternation_tol=0.0, policy_tol=0.0)
                ours = learner_for(cfg, env, algo, **extra)
                ref_learner = learner_for(cfg, env, algo, **extra)
                n_ours, n_ref = min(args.lspi_samples, len(batch)), 1000
            else:
                ours = learner_for(cfg, env, algo)
                ref_learner = learner_for(cfg, env, algo)
                n_ours, n_ref = args.updates, args.reference_updates
            ref = TextbookLSPI(ref_learner) if algo == "lspi" else TextbookTD(ref_learner)
            ours_rate = rate(ours, batch, n_ours, args.repeats)
            ref_rate = rate(ref, batch, n_ref, args.repeats)
            # agreement: a fresh pair from the same start on the same first updates
            check = learner_for(cfg, env, algo, **(extra if algo == "lspi" else {}))
            check_ref = TextbookLSPI(check) if algo == "lspi" else TextbookTD(check)
            rate(check, batch, n_ref)
            rate(check_ref, batch, n_ref)
            diff = float(np.abs(check.theta - check_ref.theta).max()) / max(
                float(np.abs(check_ref.theta).max()), 1e-300)
            shape = f"{ours.theta.shape[0]}x{ours.theta.shape[1]}"
            print(f"{domain:10s} {algo:7s} {shape:>8s} {ours_rate:10.0f} {ref_rate:11.1f} "
                  f"{ours_rate / ref_rate:6.0f}x {diff:11.2e}")
        steps = agent_rate(cfg, env, args.updates)
        print(f"{domain:10s} agent steps/s (gtd, features + act + update): {steps:.0f}")


if __name__ == "__main__":
    main()
