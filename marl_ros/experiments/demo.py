"""`marl-ros demo`: a short in-process tour of the three simulators, driven by a uniformly random
legal policy, for a first look without ROS: what each domain is, its sub-actions, and a few
episodes' lengths and returns (split per sub-action)."""

from __future__ import annotations

import argparse
import textwrap
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from marl_ros.names import DOMAIN_NAMES

if TYPE_CHECKING:
    import numpy as np

    from marl_ros.sims.domain import Domain, StepResult

# numpy and the domains are imported where the demo runs: the parser is built for
# `marl-ros --help` too, which should not load them.

INTRO = (
    "marl_ros learns with several simultaneous sub-actions: each domain below takes one index "
    "per sub-action every step and returns one reward per sub-action (they sum to the "
    "domain's usual reward). Here a random policy plays, so the numbers are a baseline, not "
    "learning."
)


CRASH_WORDS = {
    "position": "more than 20 m off the hover point",
    "velocity": "faster than 10 m/s",
    "angular rate": "spinning faster than 4 pi rad/s",
    "orientation": "tilted or turned more than 30 degrees",
}
WIDTH = 100
Printer = Callable[[str], None]


def _say(out: Printer, text: str, indent: str) -> None:
    out(textwrap.fill(text, WIDTH, initial_indent=indent, subsequent_indent=indent + "  ",
                      break_on_hyphens=False))


def _end_of_episode(env: Domain, result: StepResult) -> str:
    if result.truncated:
        return f"step cap of {env.episode_cap} reached"
    if not result.terminal:
        return "stopped"
    if env.name == "gridworld":
        return "reached the goal" if result.reward > 0 else "fell into a pit"
    if env.name == "pst":
        return "a UAV ran out of fuel (-50)"
    from marl_ros.sims.helicopter import terminal_reason

    reason = terminal_reason(result.state, float(env.quaternion[0]))
    return "crashed: " + CRASH_WORDS.get(reason, str(reason))


def random_legal_action(env: Domain, rng: np.random.Generator) -> list[int]:
    """One index per sub-action, uniformly among the indices legal now."""
    import numpy as np

    choice = []
    for mask in env.valid_mask():
        legal = np.flatnonzero(mask)
        choice.append(int(legal[int(rng.random() * len(legal))]))
    return choice


def play(env: Domain, episodes: int, seed: int, max_steps: int,
         out: Printer = print) -> list[tuple[int, float]]:
    """Run `episodes` episodes; print one line each; return (length, return) pairs."""
    import numpy as np

    rng = np.random.default_rng(seed + 1)
    env.reset(seed=seed)
    runs = []
    for episode in range(1, episodes + 1):
        if episode > 1:
            env.reset()
        per_sub = np.zeros(env.n_sub_actions)
        substitutions = 0
        for _ in range(max_steps):
            result = env.step(random_legal_action(env, rng))
            per_sub += result.rewards
            substitutions += len(result.substituted)
            if result.done:
                break
        total = float(per_sub.sum())
        split = " + ".join(f"{n} {r:.4g}" for n, r in zip(env.sub_action_names, per_sub,
                                                          strict=True))
        _say(out, f"episode {episode}: {env.steps:4d} steps, return {total:.4g} (= {split}); "
             f"{_end_of_episode(env, result)}", "    ")
        runs.append((env.steps, total))
    return runs


def describe(env: Domain, out: Printer = print) -> None:
    """Say what the domain is: its sub-actions, state, discount, episode cap and parameters."""
    import numpy as np

    _say(out, f"{env.name}: {env.description}", "  ")
    subs = ", ".join(
        f"{name} ({'/'.join(choices)})"
        for name, choices in zip(env.sub_action_names, env.sub_action_choices, strict=True)
    )
    n_composite = int(np.prod(env.sub_action_sizes))
    _say(out, f"sub-actions: {subs} -> {n_composite} composite actions", "    ")
    _say(out, f"state ({env.state_dim} values): {', '.join(env.state_labels)}", "    ")
    params = ", ".join(f"{k}={v}" for k, v in env.params.items())
    _say(out, f"discount {env.gamma}, at most {env.episode_cap} steps per episode; "
         f"parameters {params}", "    ")
    if env.name == "helicopter":
        _say(out, "a crash costs the worst per-step cost for every step left of the 6000, "
             "which is why random flying scores around -1e7", "    ")


def run_demo(domains: list[str], episodes: int, seed: int, max_steps: int,
             out: Printer = print) -> None:
    """The tour: for each domain its description and `episodes` random episodes."""
    from marl_ros.sims import make_domain

    out(textwrap.fill(INTRO, WIDTH, break_on_hyphens=False))
    for name in domains:
        out("")
        env = make_domain(name)
        describe(env, out)
        play(env, episodes, seed, max_steps, out)
    out("")
    out("In Python:")
    out("    from marl_ros.sims import make_domain")
    out("    env = make_domain('pst'); env.reset(seed=0); env.step([2, 2, 1])")
    out("The full ROS 2 run (simulator and learner nodes talking over DDS) comes with "
        "`marl-ros launch`.")


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def add_parser(subparsers: Any) -> None:
    """Register `marl-ros demo`."""
    parser = subparsers.add_parser(
        "demo",
        help="a short in-process demo of the three simulators (no ROS)",
        description=__doc__,
    )
    parser.add_argument("--domain", choices=DOMAIN_NAMES, action="append",
                        help="only this domain (repeatable; default: all three)")
    parser.add_argument("--episodes", type=_positive, default=3, help="episodes per domain")
    parser.add_argument("--seed", type=int, default=0, help="seed of the domains and the policy")
    parser.add_argument("--max-steps", type=_positive, default=1000,
                        help="stop an episode after this many steps")
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    if args.seed < 0:
        from marl_ros.errors import UserError

        raise UserError(f"--seed must be a non-negative integer, got {args.seed}")
    run_demo(args.domain or list(DOMAIN_NAMES), args.episodes, args.seed, args.max_steps)
    return 0
