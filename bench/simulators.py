"""Steps per second of the three simulators, and the helicopter against the straightforward
port of RLPy's model (test/oracles/reference_helicopter.py), measured side by side in one run.

    .venv/bin/python bench/simulators.py [--steps N] [--repeats K]

Each figure is the best of K timed runs over the same pre-drawn random action sequence (so the
policy costs nothing), single-threaded, episodes reset when they end. The issue's goal: at most
50 us per helicopter step.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

# the speed reference is the oracle the tests check the helicopter against (test/oracles/)
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))
from oracles.reference_helicopter import ReferenceHelicopter  # noqa: E402

from marl_ros.sims import make_domain  # noqa: E402

HELICOPTER_GOAL_US = 50.0


def random_actions(env, n: int, seed: int = 0) -> list[list[int]]:
    rng = np.random.default_rng(seed)
    return np.stack([rng.integers(0, k, size=n) for k in env.sub_action_sizes], axis=1).tolist()


def time_domain(env, actions, repeats: int) -> float:
    """Best seconds per step over `repeats` runs of the action sequence."""
    best = float("inf")
    for _ in range(repeats):
        env.reset(seed=1)
        step, reset = env.step, env.reset
        start = time.perf_counter()
        for a in actions:
            if step(a).done:
                reset()
        best = min(best, (time.perf_counter() - start) / len(actions))
    return best


def time_reference(controls, repeats: int, noise_level: float) -> float:
    ref = ReferenceHelicopter(noise_level=noise_level)
    best = float("inf")
    for _ in range(repeats):
        ref.reset(seed=1)
        start = time.perf_counter()
        for c in controls:
            if ref.step(c)[2]:
                ref.reset()
        best = min(best, (time.perf_counter() - start) / len(controls))
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=20000, help="steps per timed run")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs; the best is kept")
    args = parser.parse_args(argv)

    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}, "
          f"best of {args.repeats} runs of {args.steps} steps, single thread")
    print(f"{'domain':<34}{'steps/s':>12}{'us/step':>10}")
    cases = [
        ("gridworld (noise 0.1)", make_domain("gridworld")),
        ("pst (3 UAVs, random indices)", make_domain("pst")),
        ("helicopter (noise_level 1)", make_domain("helicopter", noise_level=1.0)),
        ("helicopter (noise_level 0)", make_domain("helicopter", noise_level=0.0)),
        ("helicopter (heading, noise 1)", make_domain("helicopter", heading=True)),
    ]
    results = {}
    for label, env in cases:
        seconds = time_domain(env, random_actions(env, args.steps), args.repeats)
        results[label] = seconds
        print(f"{label:<34}{1 / seconds:>12,.0f}{seconds * 1e6:>10.2f}")

    # The helicopter against the straightforward port, same controls, same noise, same seed.
    env = make_domain("helicopter", noise_level=1.0)
    n_ref = max(500, args.steps // 10)  # the port is slow; fewer steps keep the run short
    actions = random_actions(env, n_ref, seed=2)
    env.reset(seed=0)
    controls = [env.control_vector(a).tolist() for a in actions]
    ours = time_domain(env, actions, args.repeats)
    ref = time_reference(controls, args.repeats, noise_level=1.0)
    print()
    print(f"helicopter, {n_ref} steps, noise_level 1:")
    print(f"  reference port (numpy + quaternion products) {ref * 1e6:>9.1f} us/step")
    print(f"  marl_ros.sims.helicopter                         {ours * 1e6:>9.1f} us/step")
    print(f"  speed-up                                     {ref / ours:>9.1f} x")
    verdict = "met" if ours * 1e6 <= HELICOPTER_GOAL_US else "NOT met"
    print(f"  goal <= {HELICOPTER_GOAL_US:.0f} us/step: {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
