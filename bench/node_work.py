"""The nodes' own work per lockstep step, without DDS: back to back, and after an idle gap.

    .venv/bin/python bench/node_work.py [--domain gridworld] [--steps 5000] [--rounds 3]
                                        [--gap-us 100]

A sim node and a learner node (gtd/mar, compiled steps) are built in this process and their
observation and command publishers are replaced by a queue that hands each message to the
other's callback, so that exactly the nodes' Python runs (decode, checks, sim step, features,
act, encode; then the learner's update) and no DDS. Timed per step: each node's callback up to
its publish (what lies on the lockstep loop's critical path) and each whole callback.

Rounds alternate two regimes: back to back (the CPU never idles), and with `--gap-us` of sleep
before each callback, as in a real lockstep loop where each process waits for the other's
message (about 200 us between two callbacks of one node in `bench/ros_loop.py`). On a virtual
machine an idle CPU is handed back to the host, and the same code then runs about twice as slow
(cold caches): this is why the nodes' in-loop timings are about twice their in-process ones.
"""

from __future__ import annotations

import argparse
import collections
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from marl_ros.ros import procs  # noqa: E402


class _Wire:
    """Stands in for a step publisher: queues the message for `deliver`."""

    def __init__(self, queue: collections.deque, deliver: Any, marks: list[float]) -> None:
        self.queue, self.deliver, self.marks = queue, deliver, marks

    def publish(self, msg: bytes) -> None:
        self.marks.append(time.perf_counter())
        self.queue.append((self, msg))

    def get_subscription_count(self) -> int:
        return 1


def measure(domain: str, steps: int, rounds: int, gap_s: float) -> dict[str, list[float]]:
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.serialization import serialize_message

    from marl_ros.ros import messages
    from marl_ros.ros.learner_node import LearnerNode
    from marl_ros.ros.sim_node import SIM_NODES

    rclpy.init()
    learner = LearnerNode(parameter_overrides=[Parameter("seed", value=0)])
    sim = SIM_NODES[domain](parameter_overrides=[Parameter("seed", value=0)])
    stream = learner.streams[0]
    queue: collections.deque = collections.deque()
    published = {"learner": [], "sim": []}
    to_sim = _Wire(queue, sim._on_command, published["learner"])
    to_learner = _Wire(queue, lambda msg: learner._on_observation(stream, msg), published["sim"])
    stream.command_pub, sim.obs_pub = to_sim, to_learner
    learner._on_info(stream, serialize_message(messages.encode_sim_info(sim._info())))
    queue.append((to_learner, sim._current))

    def run(n: int, gap: float) -> dict[str, list[float]]:
        timed: dict[str, list[float]] = {"learner pre": [], "learner all": [], "sim pre": [],
                                         "sim all": []}
        done = 0
        while queue and done < n:
            wire, msg = queue.popleft()
            who = "learner" if wire is to_learner else "sim"
            if gap:
                time.sleep(gap)
            marks = published[who]
            marks.clear()
            start = time.perf_counter()
            wire.deliver(msg)
            end = time.perf_counter()
            if marks:  # the step message is the first one published
                timed[f"{who} pre"].append(marks[0] - start)
                timed[f"{who} all"].append(end - start)
            done += who == "sim"
        return timed

    run(2000, 0.0)  # warm up while the compiled steps load
    procs.wait_for(lambda: learner.compiled.ready, 300, "the compiled learner steps")
    run(1000, 0.0)
    results: dict[str, list[float]] = collections.defaultdict(list)
    for _ in range(rounds):
        for label, gap in (("back to back", 0.0), (f"after {gap_s * 1e6:.0f} us idle", gap_s)):
            for key, values in run(steps, gap).items():
                results[f"{label}|{key}"].append(statistics.median(values) * 1e6)
    learner.destroy_node()
    sim.destroy_node()
    rclpy.try_shutdown()
    return results


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--domain", default="gridworld", choices=("gridworld", "pst",
                                                                   "helicopter"))
    parser.add_argument("--steps", type=int, default=5000, help="steps per round and regime")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--gap-us", type=float, default=100.0)
    args = parser.parse_args()
    with procs.DomainLease() as lease:  # the nodes join a graph: one of their own
        os.environ.update({k: lease.env[k] for k in ("ROS_DOMAIN_ID",
                                                     "ROS_AUTOMATIC_DISCOVERY_RANGE")})
        results = measure(args.domain, args.steps, args.rounds, args.gap_us / 1e6)
    print(f"\n{args.domain}: the nodes' work per step without DDS (us, median of each round's "
          f"median, {args.rounds} rounds of {args.steps} steps per regime)")
    labels = list(dict.fromkeys(k.split("|")[0] for k in results))
    keys = ("learner pre", "sim pre", "learner all", "sim all")
    print(f"  {'':24s}" + "".join(f"{k:>14s}" for k in keys))
    for label in labels:
        print(f"  {label:24s}" + "".join(f"{statistics.median(results[f'{label}|{k}']):14.1f}"
                                         for k in keys))
    hot, cold = labels
    pre = sum(statistics.median(results[f"{cold}|{k}"]) for k in keys[:2]) / sum(
        statistics.median(results[f"{hot}|{k}"]) for k in keys[:2])
    print(f"  critical path (learner pre + sim pre) {cold} / {hot}: {pre:.2f}x")
    print("  ('pre': a callback up to its step message's publish, on the lockstep critical path;"
          " 'all': the whole callback)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
