"""PST diagnosis (issue 12, item 6): why the decomposed gtd learners of configs/pst.yaml never
earn the surveillance reward in 200,000 steps. Prints numbers for results.md:

1. what is on the table: a hand-written schedule (one UAV relays at COMMS, one watches at
   SURVEIL, both refuel and repair in time) against the all-at-BASE policy (return 0);
2. the incentives at the start state, by Monte Carlo on the domain: the discounted return
   (gamma 0.9) of a UAV's own per-sub-action reward when it advances, with its partners
   idling at BASE (what the learned greedy policy does) or with a partner going to COMMS;
3. the repository's gtd learners (`run_seed`, methods mar and independent, configs/pst.yaml):
   during training, how often UAVs are out (REFUEL or beyond), two out at once in the
   surveillance configuration (one at COMMS, another at SURVEIL with a working sensor), and
   how many steps earned the surveillance reward; the learned Q_i at the start state; what the
   final greedy policy does (location occupancy) and its return;
4. small self-contained linear SARSA(0) learners on the same features (independent
   discretization + bias, F = 58), constant alpha, epsilon 0.1, which separate the factors:
   decomposed (one Q per UAV) or joint (one Q over the 27 joint actions), the UAV's own reward
   or the summed reward, per-UAV exploration coins or one coin for all UAVs.

    .venv/bin/python bench/pst_diagnosis.py [--seeds 3] [--steps 200000] [--quick]

Each learner run is one process-local loop (no pool): about a minute per 200,000 steps.
"""

from __future__ import annotations

import argparse
import functools
import time
from collections.abc import Callable, Sequence

import numpy as np
from threadpoolctl import threadpool_limits

from marl_ros.core.agent import evaluation_rng, evaluation_seed
from marl_ros.experiments.config import resolve_config
from marl_ros.experiments.runs import GreedyPolicy, features_for, make_env, run_seed
from marl_ros.sims.pst import (
    ADVANCE,
    BASE,
    COMMS,
    FULL_FUEL,
    LOITER,
    PST,
    REFUEL,
    RETREAT,
    SURVEIL,
)

N_UAVS = 3
GAMMA = PST.gamma
Policy = Callable[[np.ndarray, list, np.random.Generator], np.ndarray]


# ----- state helpers -------------------------------------------------------------------------


def parts(state: np.ndarray, n: int = N_UAVS) -> tuple[np.ndarray, ...]:
    """(locations, fuel, actuators, sensors) of a PST state vector."""
    s = np.asarray(state).astype(int)
    return s[:n], s[n:2 * n], s[2 * n:3 * n], s[3 * n:]


def surveillance_configuration(state: np.ndarray, n: int = N_UAVS) -> bool:
    """One UAV at COMMS and another at SURVEIL with a working sensor: the next step earns the
    surveillance reward (it is judged in the old state)."""
    loc, _, _, sens = parts(state, n)
    return bool(np.any(loc == COMMS) and np.any((loc == SURVEIL) & (sens == 1)))


class TrainingCounter:
    """Counts over the training steps it is shown (step, StepResult): where the UAVs are
    (fractions of UAV-steps at BASE, REFUEL, COMMS, SURVEIL), the states with some UAV beyond
    REFUEL (at COMMS or SURVEIL), with two beyond REFUEL, in the surveillance configuration, the
    steps that earned the surveillance reward (all, and in the second half of `total` steps),
    and the episodes and crashes."""

    def __init__(self, total: int, n: int = N_UAVS) -> None:
        self.n, self.total = n, total
        self.steps = 0
        self.where = np.zeros(4)
        self.one_beyond = self.two_beyond = self.configured = self.earned = self.late = 0
        self.first_earned: int | None = None
        self.episodes = self.crashes = 0
        self._was_configured = False  # the state before this step (the start: all at BASE)

    def __call__(self, step: int, result) -> None:
        """Count one training step."""
        self.steps += 1
        if self._was_configured:  # the reward of this step was judged in the state before it
            self.earned += 1
            self.late += 2 * step > self.total
            if self.first_earned is None:
                self.first_earned = step
        loc = parts(result.state, self.n)[0]
        self.where += np.bincount(loc, minlength=4)
        beyond = int(np.sum(loc >= COMMS))
        self.one_beyond += beyond >= 1
        self.two_beyond += beyond >= 2
        configured = surveillance_configuration(result.state, self.n)
        self.configured += configured
        self._was_configured = configured and not result.done
        if result.done:
            self.episodes += 1
            self.crashes += result.terminal

    def summary(self) -> dict:
        """The counts as fractions of the training steps (and the raw counts)."""
        return {"steps": self.steps, "where": self.where / self.where.sum(),
                "one_beyond": self.one_beyond / self.steps,
                "two_beyond": self.two_beyond / self.steps,
                "configured": self.configured / self.steps, "earned_steps": self.earned,
                "earned_late": self.late, "first_earned": self.first_earned,
                "episodes": self.episodes, "crashes": self.crashes}


# ----- a hand-written schedule -----------------------------------------------------------------


def toward_post(loc: int, fuel: int, act: int, sens: int, post: int) -> int:
    """One UAV's move toward its post (BASE, COMMS or SURVEIL): back to BASE to repair a failed
    actuator (or sensor, for the watcher), back to REFUEL in time to refuel, refuel fully."""
    if not act or (post == SURVEIL and not sens):
        return RETREAT if loc > BASE else LOITER  # staying at BASE repairs
    if loc >= COMMS and fuel <= (loc - REFUEL) + 1:  # retreats needed to REFUEL, one spare
        return RETREAT
    if loc == REFUEL and fuel < FULL_FUEL:
        return LOITER  # staying at REFUEL refuels
    if loc < post:
        return ADVANCE
    return LOITER if loc == post else RETREAT


def schedule_policy(posts: Sequence[int]) -> Policy:
    """The composite policy sending UAV i toward `posts[i]`."""

    def policy(state: np.ndarray, masks: list, rng: np.random.Generator) -> np.ndarray:
        loc, fuel, act, sens = parts(state, len(posts))
        return np.array([toward_post(int(loc[i]), int(fuel[i]), int(act[i]), int(sens[i]), p)
                         for i, p in enumerate(posts)])

    return policy


def rollouts(policy: Policy, seed: int, episodes: int, max_steps: int = 1000
             ) -> dict[str, np.ndarray | float]:
    """Episodes of `policy` with the runner's evaluation protocol (domain reset with
    `evaluation_seed(seed)`, ties from `evaluation_rng(seed)`): mean undiscounted return, mean
    length, the discounted return of each UAV's own reward from the start (gamma 0.9), location
    occupancy (fraction of UAV-steps at BASE, REFUEL, COMMS, SURVEIL) and the fraction of steps
    earning surveillance."""
    env = PST(n_uavs=N_UAVS)
    rng = evaluation_rng(seed)
    returns, lengths, own, occupancy, earned = [], [], [], np.zeros(4), 0
    for episode in range(episodes):
        state = env.reset(seed=evaluation_seed(seed)) if episode == 0 else env.reset()
        total, discounted, discount, length = 0.0, np.zeros(N_UAVS), 1.0, 0
        while length < max_steps:
            length += 1
            action = policy(state, env.valid_mask(), rng)
            earned += surveillance_configuration(state)
            occupancy += np.bincount(parts(state)[0], minlength=4)
            result = env.step(np.asarray(action).tolist())
            total += result.reward
            discounted += discount * result.rewards
            discount *= GAMMA
            state = result.state
            if result.done:
                break
        returns.append(total)
        lengths.append(length)
        own.append(discounted)
    steps = float(np.sum(lengths))
    return {"return": float(np.mean(returns)), "length": float(np.mean(lengths)),
            "own_discounted": np.mean(own, axis=0), "occupancy": occupancy / occupancy.sum(),
            "earning": earned / steps}


INCENTIVE_SCENARIOS = {
    "all stay at BASE": (BASE, BASE, BASE),
    "uav1 relays alone": (COMMS, BASE, BASE),
    "uav1 watches alone": (SURVEIL, BASE, BASE),
    "uav1 relays, uav2 watches": (COMMS, SURVEIL, BASE),
    "uav1 relays, uav2+3 watch": (COMMS, SURVEIL, SURVEIL),
}


def incentives(episodes: int, seed: int = 0) -> dict[str, dict]:
    """Per scenario of INCENTIVE_SCENARIOS (posts of the schedule): each UAV's discounted own
    return from the start, their sum, and the 1,000-step return (Monte Carlo)."""
    return {name: rollouts(schedule_policy(posts), seed, episodes)
            for name, posts in INCENTIVE_SCENARIOS.items()}


# ----- small self-contained learners (not marl_ros.core) ---------------------------------------


class SmallSarsa:
    """Linear SARSA(0) on binary features (active indices), epsilon-greedy over legal indices:
    `joint` one Q over the product of the UAVs' moves (27 joint actions) or one Q per UAV;
    `summed` every Q learns the summed reward (else UAV i's own reward); `one_coin` all UAVs
    explore together on one coin (else each UAV on its own, as the repository's learners)."""

    def __init__(self, n_features: int, joint: bool, summed: bool, one_coin: bool,
                 alpha: float, epsilon: float, seed: int) -> None:
        self.joint, self.summed, self.one_coin = joint, summed, one_coin
        self.alpha, self.epsilon = alpha, epsilon
        self.rng = np.random.default_rng(seed)
        self.w = np.zeros((n_features, 3**N_UAVS)) if joint else np.zeros((N_UAVS, n_features, 3))

    def values(self, active: np.ndarray) -> np.ndarray:
        """Q of every joint action (27,) or of every UAV's moves (N, 3)."""
        return self.w[active].sum(axis=0) if self.joint else self.w[:, active].sum(axis=1)

    def greedy(self, active: np.ndarray, masks: list, rng: np.random.Generator) -> np.ndarray:
        """The greedy composite action among legal ones, ties at random from `rng`."""
        q = self.values(active)
        if self.joint:
            legal = functools.reduce(np.multiply.outer, [np.asarray(m) for m in masks]).ravel()
            return np.array(np.unravel_index(_argmax_legal(q, legal, rng), (3,) * N_UAVS))
        return np.array([_argmax_legal(q[i], np.asarray(masks[i]), rng) for i in range(N_UAVS)])

    def act(self, active: np.ndarray, masks: list) -> np.ndarray:
        """Epsilon-greedy: greedy, then a random legal move for the UAVs that explore."""
        action = self.greedy(active, masks, self.rng)
        if self.one_coin:
            explore = np.full(N_UAVS, self.rng.random() < self.epsilon)
        else:
            explore = self.rng.random(N_UAVS) < self.epsilon
        for i in np.flatnonzero(explore):
            action[i] = self.rng.choice(np.flatnonzero(masks[i]))
        return action

    def update(self, active: np.ndarray, action: np.ndarray, rewards: np.ndarray,
               target_values: np.ndarray | None) -> None:
        """One SARSA step: target r + gamma Q(s', a') (`target_values`, None at a terminal)."""
        if self.joint:
            j = np.ravel_multi_index(tuple(action), (3,) * N_UAVS)
            q = self.w[active, j].sum()
            target = rewards.sum() + (0.0 if target_values is None else GAMMA * target_values)
            self.w[active, j] += self.alpha * (target - q)
            return
        r = np.full(N_UAVS, rewards.sum()) if self.summed else rewards
        q = self.w[np.arange(N_UAVS)[:, None], active[None, :], action[:, None]].sum(axis=1)
        target = r + (0.0 if target_values is None else GAMMA * target_values)
        for i in range(N_UAVS):
            self.w[i, active, action[i]] += self.alpha * (target[i] - q[i])

    def chosen_values(self, active: np.ndarray, action: np.ndarray) -> np.ndarray:
        """Q(s, a) of the composite `action`: a scalar (joint) or one per UAV."""
        q = self.values(active)
        if self.joint:
            return q[np.ravel_multi_index(tuple(action), (3,) * N_UAVS)]
        return q[np.arange(N_UAVS), action]


def _argmax_legal(q: np.ndarray, legal: np.ndarray, rng: np.random.Generator) -> int:
    masked = np.where(legal, q, -np.inf)
    best = np.flatnonzero(masked == masked.max())
    return int(best[0] if len(best) == 1 else rng.choice(best))


def _chunked_trainer(learner: SmallSarsa, features, seed: int, counter: TrainingCounter
                     ) -> Callable[[int], None]:
    """train(until): continue training `learner` on one PST domain (first episode reset with
    `seed`) up to training step `until`."""
    env = PST(n_uavs=N_UAVS)
    active = np.flatnonzero(features(env.reset(seed=seed)))
    pending = {"step": 0, "active": active, "action": learner.act(active, env.valid_mask())}

    def train(until: int) -> None:
        active, action = pending["active"], pending["action"]
        for step in range(pending["step"] + 1, until + 1):
            result = env.step(action.tolist())
            counter(step, result)
            if result.terminal:
                learner.update(active, action, result.rewards, None)
            else:
                next_active = np.flatnonzero(features(result.state))
                next_action = learner.act(next_active, env.valid_mask())
                learner.update(active, action, result.rewards,
                               learner.chosen_values(next_active, next_action))
                active, action = next_active, next_action
            if result.done:
                active = np.flatnonzero(features(env.reset()))
                action = learner.act(active, env.valid_mask())
        pending.update(step=until, active=active, action=action)

    return train


def small_policy(learner: SmallSarsa, features) -> Policy:
    """The greedy policy of a small learner, as (state, masks, rng) -> composite action."""
    return lambda state, masks, rng: learner.greedy(np.flatnonzero(features(state)), masks, rng)


# ----- runs -----------------------------------------------------------------------------------


def probe_state(locations: Sequence[int], fuel: Sequence[int]) -> np.ndarray:
    """A PST state with the given locations and fuel, every part running."""
    return np.array([*locations, *fuel, *[1] * N_UAVS, *[1] * N_UAVS], dtype=float)


PROBES = {
    "start (all at BASE)": probe_state((BASE, BASE, BASE), (10, 10, 10)),
    "uav1 and uav2 at COMMS": probe_state((COMMS, COMMS, BASE), (8, 8, 10)),
}


def probe_masks(state: np.ndarray) -> list:
    """The legal moves in a probe state (the domain's rule, through a restored snapshot)."""
    env = PST(n_uavs=N_UAVS)
    env.reset(seed=0)
    snap = env.snapshot()
    loc, fuel, act, sens = (v.tolist() for v in parts(state))
    snap["physics"] = {"loc": loc, "fuel": fuel, "act": act, "sens": sens}
    env.restore(snap)
    return env.valid_mask()


def repo_run(method: str, seed: int, steps: int, eval_every: int) -> dict:
    """One run of the repository's gtd learner (configs/pst.yaml) with the training counter,
    its greedy behaviour and its Q_i at the probe states."""
    cfg = resolve_config("pst", "gtd", run={"steps": steps, "eval_every": eval_every})
    counter = TrainingCounter(steps)
    started = time.perf_counter()
    run = run_seed(cfg, method, seed, on_step=counter)
    env = make_env(cfg)
    features = features_for(env, cfg["features"])
    policy = GreedyPolicy(run.theta, features, env.sub_action_sizes)
    theta = run.theta.reshape(features.n_features, 3, N_UAVS)
    q_start = np.einsum("f,fan->na", features(PROBES["start (all at BASE)"]), theta)
    return {"curve": [r["eval_return"] for r in run.records], "training": counter.summary(),
            "greedy": rollouts(policy, seed, int(cfg["eval_episodes"])),
            "probe_actions": probe_actions(policy), "wall_s": time.perf_counter() - started,
            "loiter_minus_advance": q_start[:, LOITER] - q_start[:, ADVANCE]}


def probe_actions(policy: Policy) -> dict[str, list[int]]:
    """The greedy composite action of `policy` at each probe state (first of ties)."""
    rng = np.random.default_rng(0)
    return {name: np.asarray(policy(s, probe_masks(s), rng)).tolist()
            for name, s in PROBES.items()}


SMALL_VARIANTS = {  # name: (joint, summed reward, one exploration coin)
    "decomposed, own reward, per-UAV coins": (False, False, False),
    "decomposed, summed reward, per-UAV coins": (False, True, False),
    "decomposed, own reward, one coin": (False, False, True),
    "decomposed, summed reward, one coin": (False, True, True),
    "joint (27), summed reward, one coin": (True, True, True),
    "joint (27), summed reward, per-UAV coins": (True, True, False),
}


def small_run(variant: str, seed: int, steps: int, eval_every: int, episodes: int,
              alpha: float, epsilon: float) -> dict:
    """One run of a small SARSA learner, evaluated greedily every `eval_every` steps."""
    joint, summed, one_coin = SMALL_VARIANTS[variant]
    env = PST(n_uavs=N_UAVS)
    features = features_for(env, {})
    learner = SmallSarsa(features.n_features, joint, summed, one_coin, alpha, epsilon, seed)
    counter = TrainingCounter(steps)
    policy = small_policy(learner, features)
    curve = [rollouts(policy, seed, episodes)["return"]]
    started = time.perf_counter()
    # training in chunks between evaluation points, continuing one learner and domain
    train = _chunked_trainer(learner, features, seed, counter)
    for done in range(eval_every, steps + eval_every, eval_every):
        train(min(done, steps))
        curve.append(rollouts(policy, seed, episodes)["return"])
        if done >= steps:
            break
    return {"curve": curve, "training": counter.summary(), "wall_s": time.perf_counter() - started,
            "greedy": rollouts(policy, seed, episodes), "probe_actions": probe_actions(policy)}


# ----- printing -------------------------------------------------------------------------------


def print_incentives(episodes: int) -> None:
    """Section 1 and 2: the schedule's return and each UAV's discounted own return."""
    print(f"== 1-2. Schedules from the start state ({episodes} episodes of 1,000 steps, "
          "Monte Carlo): 1,000-step return; each UAV's discounted (gamma 0.9) own return")
    for name, out in incentives(episodes).items():
        own = out["own_discounted"]
        print(f"{name:28s} return {out['return']:8.1f}  surveillance on {out['earning']:.3f} "
              f"of steps  own discounted: " + " ".join(f"uav{i + 1} {v:7.2f}"
                                                       for i, v in enumerate(own))
              + f"  sum {own.sum():7.2f}", flush=True)


def print_header(title: str) -> None:
    """The title and columns of section 3 or 4."""
    print(f"== {title}")
    print("columns: final greedy return | best over evaluations | training: UAV-steps at "
          "BASE REFUEL COMMS SURVEIL; states with one / two UAVs beyond REFUEL, in the "
          "surveillance configuration; steps that earned surveillance (all, second half), first "
          "such step; crashes / episodes | greedy: UAV-steps at BASE REFUEL COMMS SURVEIL | "
          "greedy action at start ; with uav1 and uav2 at COMMS", flush=True)


def print_learner(name: str, runs: list[dict]) -> None:
    """Per seed of one learner: training exploration and greedy behaviour."""
    print(f"-- {name}")
    for seed, out in enumerate(runs):
        t, g = out["training"], out["greedy"]
        probes = " ; ".join(str(a) for a in out["probe_actions"].values())
        extra = ""
        if "loiter_minus_advance" in out:
            extra = "  Q_i(start, loiter) - Q_i(start, advance): " + " ".join(
                f"{v:.3f}" for v in out["loiter_minus_advance"])
        print(f"seed {seed}: {out['curve'][-1]:7.1f} | {max(out['curve']):7.1f} | "
              + " ".join(f"{v:.3f}" for v in t["where"])
              + f"; {t['one_beyond']:.4f} {t['two_beyond']:.5f} {t['configured']:.5f}; "
              f"{t['earned_steps']} {t['earned_late']} {t['first_earned']}; "
              f"{t['crashes']} / {t['episodes']} | "
              + " ".join(f"{v:.3f}" for v in g["occupancy"])
              + f" | {probes} | {out['wall_s']:.0f} s{extra}")
    finals = [out["curve"][-1] for out in runs]
    print(f"   mean final greedy return {np.mean(finals):.1f}; seeds above 0: "
          f"{sum(f > 0 for f in finals)} / {len(finals)}", flush=True)


def main() -> None:
    """Run the diagnosis and print its numbers."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 of every learner")
    parser.add_argument("--steps", type=int, default=200_000)
    parser.add_argument("--eval-every", type=int, default=50_000)
    parser.add_argument("--episodes", type=int, default=10, help="greedy episodes per check")
    parser.add_argument("--alpha", type=float, default=0.03, help="small learners' step size")
    parser.add_argument("--epsilon", type=float, default=0.1)
    parser.add_argument("--methods", nargs="*", default=["mar", "independent"],
                        help="the repository's gtd methods to run")
    parser.add_argument("--variants", nargs="*", default=list(SMALL_VARIANTS),
                        choices=list(SMALL_VARIANTS), help="small learners to run")
    parser.add_argument("--quick", action="store_true", help="20,000 steps, one seed")
    args = parser.parse_args()
    if args.quick:
        args.seeds, args.steps, args.eval_every = 1, 20_000, 10_000
    seeds = range(args.seeds)
    with threadpool_limits(1, user_api="blas"):
        print_incentives(args.episodes * 2)
        print_header(f"3. The repository's learners, {args.steps} steps")
        for m in args.methods:
            print_learner(f"gtd {m} (configs/pst.yaml)",
                          [repo_run(m, s, args.steps, args.eval_every) for s in seeds])
        print_header(f"4. Small linear SARSA(0), same features, alpha {args.alpha}, epsilon "
                     f"{args.epsilon}, {args.steps} steps")
        for v in args.variants:
            print_learner(v, [small_run(v, s, args.steps, args.eval_every, args.episodes,
                                        args.alpha, args.epsilon) for s in seeds])


if __name__ == "__main__":
    main()
