"""Recorder throughput against its ceiling, measured side by side in one run.

    .venv/bin/python bench/recorder.py [--rates 2000 5000 10000 ...] [--seconds 2] [--rounds 2]

The same publishers (`marl_ros.recording.pattern`: two topics, std_msgs/Int64 and
geometry_msgs/PoseStamped, reliable, depth 1000, messages serialized ahead) publish for
`--seconds` at each total rate, once to:

- ceiling: a plain subscriber that only counts (raw subscriptions, same QoS and executor as the
  recorder: rclpy's EventsExecutor);
- recorder: `python -m marl_ros.recording.recorder` writing MCAP (chunked, zstd); its count is
  read back from the file.

A trial is loss-free when every published message arrived (ceiling) or is in the file
(recorder); a tool's score is the highest rate (as achieved by the publisher) of a loss-free
trial, and a tool is no longer tried after two rates without one. Rounds alternate between the
two so that machine load affects both alike. Printed: every trial, then the two scores and their
ratio (target: >= 0.8).
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from marl_ros.ros import procs  # noqa: E402

TOPICS = {"/bench/counter": "std_msgs/msg/Int64", "/bench/pose": "geometry_msgs/msg/PoseStamped"}
DEFAULT_RATES = (2000, 5000, 10000, 15000, 20000, 25000, 30000, 40000)


def count_subscriber() -> int:
    """The ceiling: subscribe (raw) to the bench topics and print how many messages arrived."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from marl_ros.recording.msgdefs import message_class
    from marl_ros.ros.node_common import make_executor, spin_until

    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    rclpy.init(signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    node = rclpy.create_node("bench_counter")
    count = [0]

    def on_message(_data: bytes) -> None:
        count[0] += 1

    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    for topic, type_name in TOPICS.items():
        node.create_subscription(message_class(type_name), topic, on_message, qos, raw=True)
    executor = make_executor()
    executor.add_node(node)
    print("ready", flush=True)
    spin_until(executor, lambda: bool(stop))
    print(f"received {count[0]}", flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def _publish(env: dict[str, str], per_topic_rate: float, count: int) -> tuple[int, float]:
    args = [a for t, ty in TOPICS.items() for a in ("--topic", f"{t}:{ty}")]
    pub = procs.spawn(procs.python_cmd("marl_ros.recording.pattern", *args, "--count",
                                       str(count), "--rate", str(per_topic_rate),
                                       "--wait-subscribers", "1", "--node-name", "bench_pub"),
                      env=env)
    out, _ = pub.communicate(timeout=120)
    match = re.search(r"published (\d+) messages per topic on (\d+) topics in ([\d.]+) s", out)
    if pub.returncode != 0 or not match:
        raise RuntimeError(f"publisher failed: {out}")
    total = int(match.group(1)) * int(match.group(2))
    return total, total / float(match.group(3))


def run_ceiling(env: dict[str, str], rate: float, seconds: float) -> tuple[int, int, float]:
    sub = procs.spawn([sys.executable, str(Path(__file__).resolve()), "--count-subscriber"],
                      env=env)
    try:
        assert sub.stdout.readline().strip() == "ready"
        published, achieved = _publish(env, rate / len(TOPICS), int(rate * seconds / len(TOPICS)))
        procs.stop(sub)
        out = sub.stdout.read()
        received = int(re.search(r"received (\d+)", out).group(1))
        return published, received, achieved
    finally:
        procs.stop(sub)


def run_recorder(env: dict[str, str], rate: float, seconds: float, tmp: Path) -> \
        tuple[int, int, float]:
    from marl_ros.recording.mcap_io import open_recording

    path = tmp / f"bench_{int(rate)}_{time.monotonic_ns()}.mcap"
    rec = procs.spawn(procs.python_cmd("marl_ros.recording.recorder", "-o", str(path),
                                       "--topics", *TOPICS), env=env)
    try:
        published, achieved = _publish(env, rate / len(TOPICS), int(rate * seconds / len(TOPICS)))
        procs.stop(rec, signal.SIGINT, timeout=30)
        received = open_recording(path).message_count
        return published, received, achieved
    finally:
        procs.stop(rec)
        path.unlink(missing_ok=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rates", type=float, nargs="+", default=DEFAULT_RATES,
                        help="total messages per second to try, in increasing order")
    parser.add_argument("--seconds", type=float, default=2.0, help="publishing time per trial")
    parser.add_argument("--rounds", type=int, default=2, help="trials per rate and tool")
    parser.add_argument("--count-subscriber", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.count_subscriber:
        return count_subscriber()

    best = {"ceiling": 0.0, "recorder": 0.0}
    misses = {"ceiling": 0, "recorder": 0}  # consecutive rates without a loss-free trial
    print(f"{'rate/s':>8} {'achieved/s':>11} {'tool':>9} {'published':>10} {'received':>9} "
          f"{'lost':>6}")
    with procs.DomainLease() as lease, tempfile.TemporaryDirectory() as tmp:
        env = dict(lease.env, ROS_LOG_DIR=str(Path(tmp) / "ros_log"))
        for rate in args.rates:
            if all(m >= 2 for m in misses.values()):
                break
            clean: dict[str, list[float]] = {"ceiling": [], "recorder": []}
            for round_ in range(args.rounds):
                order = ("ceiling", "recorder") if round_ % 2 == 0 else ("recorder", "ceiling")
                for tool in order:
                    if misses[tool] >= 2:
                        continue
                    if tool == "ceiling":
                        published, received, achieved = run_ceiling(env, rate, args.seconds)
                    else:
                        published, received, achieved = run_recorder(env, rate, args.seconds,
                                                                     Path(tmp))
                    lost = published - received
                    print(f"{rate:8.0f} {achieved:11.0f} {tool:>9} {published:10d} "
                          f"{received:9d} {lost:6d}", flush=True)
                    if not lost:  # the rate the messages really came at (the publisher may lag)
                        clean[tool].append(min(rate, achieved))
            for tool in best:
                if clean[tool]:
                    best[tool] = max(best[tool], max(clean[tool]))
                    misses[tool] = 0
                else:
                    misses[tool] += 1
    ratio = best["recorder"] / best["ceiling"] if best["ceiling"] else float("nan")
    note = "" if all(misses.values()) else " (no loss yet at the highest rate tried)"
    print(f"highest loss-free rate (as achieved by the publisher): ceiling "
          f"{best['ceiling']:.0f}/s, recorder {best['recorder']:.0f}/s; ratio {ratio:.2f} "
          f"(target >= 0.8){note}")
    print(f"({os.cpu_count()} CPUs; {args.rounds} rounds of {args.seconds:g} s per rate)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
