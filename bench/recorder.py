"""Recorder throughput against its ceiling, and the MCAP writer's public API against the fast
path it replaced, measured side by side in one run.

    .venv/bin/python bench/recorder.py [--rates 2000 5000 10000 ...] [--seconds 2] [--rounds 2]
    .venv/bin/python bench/recorder.py --writer-only [--messages 200000] [--writer-rounds 3]

First, without ROS, the MCAP writer alone: the same serialized messages (`--messages`, the two
bench topics in turn) written to a file by `RecordingWriter` (mcap's public `Writer` API) and by
`PrivateFastPathWriter`, the fast path the recorder used up to mcap 1.6.0 (messages packed
straight into mcap's private ChunkBuilder), alternating over `--writer-rounds`; the best
messages and MB (of message bytes) per CPU second of each (process time, so that other load
on the machine does not count); both files are checked to hold the same messages. What the
recorder needs: a lockstep step publishes at most 5 messages (helicopter: observation, command,
pose, controls, controls_wrench), so a 1 kHz loop is 5,000 messages/s.

Then over ROS: the same publishers (`marl_ros.recording.pattern`: two topics, std_msgs/Int64 and
geometry_msgs/PoseStamped, reliable, depth 1000, messages serialized ahead) publish for
`--seconds` at each total rate, once to each tool:

- ceiling: a plain subscriber that only counts (raw subscriptions, same QoS and executor as the
  recorder: rclpy's EventsExecutor);
- recorder: `python -m marl_ros.recording.recorder` writing MCAP (chunked, zstd); its count is
  read back from the file;
- fast path: the same recorder writing with `PrivateFastPathWriter` (only on mcap 1.6.0).

A trial is loss-free when every published message arrived (ceiling) or is in the file
(recorders); a tool's score is the highest rate (as achieved by the publisher) of a loss-free
trial, and a tool is no longer tried after two rates without one. Rounds rotate the order of the
tools so that machine load affects all alike. Printed: every trial, then the scores and the
recorder's ratio to the ceiling (target: >= 0.8).
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import sys
import tempfile
import time
from importlib import metadata as importlib_metadata
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from marl_ros.ros import procs  # noqa: E402

TOPICS = {"/bench/counter": "std_msgs/msg/Int64", "/bench/pose": "geometry_msgs/msg/PoseStamped"}
DEFAULT_RATES = (2000, 5000, 10000, 15000, 20000, 25000, 30000, 40000)
FAST_PATH_MCAP = "1.6.0"  # the mcap whose internals the old fast path was written against
FAST_PATH_RECORDER = "--recorder-with-fast-path"  # (internal) the recorder child, fast path
LOCKSTEP_MESSAGES_PER_STEP = 5  # helicopter: observation, command, pose, controls, wrench


# ----- the MCAP writer alone ------------------------------------------------------------------


def private_fast_path_writer_class() -> type:
    """`RecordingWriter` with the fast path it had up to mcap 1.6.0: each message packed
    straight into the Writer's private ChunkBuilder (`_Writer__chunk_builder`), the Writer's
    private statistics (`_Writer__statistics`) updated per chunk. Kept here only to measure."""
    import struct

    from mcap._chunk_builder import ChunkBuilder
    from mcap.records import MessageIndex

    from marl_ros.recording.mcap_io import RecordingWriter

    head = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, times

    class PrivateFastPathWriter(RecordingWriter):
        """The recorder's writer as it was: same file, mcap internals on the hot path."""

        def __init__(self, *args: object, **kwargs: object) -> None:
            super().__init__(*args, **kwargs)
            self._builder = ChunkBuilder()
            self._writer._Writer__chunk_builder = self._builder
            self._stats = self._writer._Writer__statistics

        def write(self, channel_id: int, log_time: int, data: bytes,
                  publish_time: int | None = None, sequence: int = 0) -> None:
            builder = self._builder
            if builder.num_messages == 0:
                self._chunk_opened = time.monotonic()
                builder.message_start_time = builder.message_end_time = log_time
            elif log_time < builder.message_start_time:
                builder.message_start_time = log_time
            elif log_time > builder.message_end_time:
                builder.message_end_time = log_time
            buffer = builder.record_writer._buffer
            index = builder.message_indices.get(channel_id)
            if index is None:
                index = builder.message_indices[channel_id] = MessageIndex(channel_id, [])
            index.records.append((log_time, buffer.tell()))
            buffer.write(head.pack(0x05, 22 + len(data), channel_id, sequence & 0xFFFFFFFF,
                                   log_time, log_time if publish_time is None else publish_time))
            buffer.write(data)
            builder.num_messages += 1
            self._pending = builder.num_messages
            if buffer.tell() >= self.chunk_size:
                self.flush()

        def flush(self) -> None:
            builder, stats = self._builder, self._stats
            n = builder.num_messages
            if n == 0:
                return
            for channel_id, index in builder.message_indices.items():
                stats.channel_message_counts[channel_id] += len(index.records)
                self.topics[channel_id].count += len(index.records)
            if stats.message_count == 0 or builder.message_start_time < stats.message_start_time:
                stats.message_start_time = builder.message_start_time
            stats.message_end_time = max(stats.message_end_time, builder.message_end_time)
            stats.message_count += n
            self._start, self._end = stats.message_start_time, stats.message_end_time
            self._writer.flush()
            self.written += n
            self._pending = 0

    return PrivateFastPathWriter


def bench_messages(count: int) -> list[tuple[int, bytes]]:
    """`count` serialized pattern messages, the bench topics in turn: (topic index, bytes)."""
    from rclpy.serialization import serialize_message

    from marl_ros.recording.pattern import pattern_message

    types = list(TOPICS.values())
    return [(k % len(types), serialize_message(pattern_message(types[k % len(types)],
                                                               k // len(types))))
            for k in range(count)]


def time_writer(writer_class: type, messages: list[tuple[int, bytes]], path: Path) -> float:
    """CPU seconds (of this process: other load on the machine does not count) to write
    `messages` (log time 1 ms apart) and close the file."""
    writer = writer_class(path, overwrite=True)
    channels = [writer.add_topic(topic, type_name) for topic, type_name in TOPICS.items()]
    write = writer.write
    start = time.process_time()
    for k, (topic, data) in enumerate(messages):
        write(channels[topic], 1_000_000_000 + 1_000_000 * k, data)
    writer.close()
    return time.process_time() - start


def bench_writers(count: int, rounds: int, tmp: Path) -> dict[str, float]:
    """Best messages/s of the public-API writer and of the private fast path, side by side."""
    from marl_ros.recording.mcap_io import RecordingWriter, open_recording

    if importlib_metadata.version("mcap") != FAST_PATH_MCAP:
        print(f"MCAP writer alone: the private fast path needs mcap {FAST_PATH_MCAP}'s internals, "
              f"this is mcap {importlib_metadata.version('mcap')}: nothing to compare")
        return {}
    messages = bench_messages(count)
    megabytes = sum(len(data) for _, data in messages) / 1e6
    writers = {"public API": RecordingWriter, "private fast path": private_fast_path_writer_class()}
    best = dict.fromkeys(writers, float("inf"))
    files = {name: tmp / f"writer_{i}.mcap" for i, name in enumerate(writers)}
    for round_ in range(rounds):
        order = list(writers) if round_ % 2 == 0 else list(reversed(writers))
        for name in order:
            best[name] = min(best[name], time_writer(writers[name], messages, files[name]))
    contents = [[m.data for m in open_recording(f).messages()] for f in files.values()]
    assert contents[0] == contents[1] == [data for _, data in messages], "files differ"
    print(f"MCAP writer alone: {count} messages of {megabytes / count * 1e6:.0f} bytes on "
          f"average, best of {rounds} rounds, per CPU second")
    for name, seconds in best.items():
        print(f"  {name:>17}: {count / seconds:9.0f} messages/s {megabytes / seconds:7.1f} MB/s"
              f"  ({seconds / count * 1e6:.2f} us per message)")
    need = 1000 * LOCKSTEP_MESSAGES_PER_STEP
    rates = {name: count / seconds for name, seconds in best.items()}
    print(f"  a 1 kHz lockstep loop needs {need} messages/s: the public API writes "
          f"{rates['public API'] / need:.0f}x that, the fast path "
          f"{rates['private fast path'] / need:.0f}x; the fast path is "
          f"{rates['private fast path'] / rates['public API']:.1f}x the public API")
    return rates


# ----- the recorder over ROS -------------------------------------------------------------------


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
    """One trial of the counting subscriber: (published, received, achieved rate)."""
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


def run_recorder(env: dict[str, str], rate: float, seconds: float, tmp: Path,
                 fast_path: bool = False) -> tuple[int, int, float]:
    """One trial of the recorder (`fast_path`: with the private fast path writer)."""
    from marl_ros.recording.mcap_io import open_recording

    path = tmp / f"bench_{int(rate)}_{time.monotonic_ns()}.mcap"
    args = ("-o", str(path), "--topics", *TOPICS)
    cmd = ([sys.executable, str(Path(__file__).resolve()), FAST_PATH_RECORDER, *args] if fast_path
           else procs.python_cmd("marl_ros.recording.recorder", *args))
    rec = procs.spawn(cmd, env=env)
    try:
        published, achieved = _publish(env, rate / len(TOPICS), int(rate * seconds / len(TOPICS)))
        procs.stop(rec, signal.SIGINT, timeout=30)
        received = open_recording(path).message_count
        return published, received, achieved
    finally:
        procs.stop(rec)
        path.unlink(missing_ok=True)


def recorder_with_fast_path(argv: list[str]) -> int:
    """The `recorder` executable, writing with the private fast path instead."""
    from marl_ros.recording import mcap_io, recorder

    mcap_io.RecordingWriter = private_fast_path_writer_class()
    return recorder.main(argv)


def run_trials(args: argparse.Namespace, tools: tuple[str, ...]) -> tuple[dict[str, float], bool]:
    """Each tool's highest loss-free rate over `args.rates` (trials printed as they end), and
    whether every tool lost messages at the last rates it was tried at."""
    best = dict.fromkeys(tools, 0.0)
    misses = dict.fromkeys(tools, 0)  # consecutive rates without a loss-free trial
    print(f"{'rate/s':>8} {'achieved/s':>11} {'tool':>9} {'published':>10} {'received':>9} "
          f"{'lost':>6}")
    with procs.DomainLease() as lease, tempfile.TemporaryDirectory() as tmp:
        env = dict(lease.env, ROS_LOG_DIR=str(Path(tmp) / "ros_log"))
        for rate in args.rates:
            if all(m >= 2 for m in misses.values()):
                break
            clean: dict[str, list[float]] = {tool: [] for tool in tools}
            for round_ in range(args.rounds):
                shift = round_ % len(tools)  # each tool in each place in turn
                for tool in tools[shift:] + tools[:shift]:
                    if misses[tool] >= 2:
                        continue
                    if tool == "ceiling":
                        published, received, achieved = run_ceiling(env, rate, args.seconds)
                    else:
                        published, received, achieved = run_recorder(
                            env, rate, args.seconds, Path(tmp), fast_path=tool == "fast path")
                    lost = published - received
                    print(f"{rate:8.0f} {achieved:11.0f} {tool:>9} {published:10d} "
                          f"{received:9d} {lost:6d}", flush=True)
                    if not lost:  # the rate the messages really came at (the publisher may lag)
                        clean[tool].append(min(rate, achieved))
            for tool in tools:
                if clean[tool]:
                    best[tool] = max(best[tool], max(clean[tool]))
                    misses[tool] = 0
                else:
                    misses[tool] += 1
    return best, all(misses.values())


def main() -> int:
    """Run the writer comparison, then (unless --writer-only) the trials over ROS."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rates", type=float, nargs="+", default=DEFAULT_RATES,
                        help="total messages per second to try, in increasing order")
    parser.add_argument("--seconds", type=float, default=2.0, help="publishing time per trial")
    parser.add_argument("--rounds", type=int, default=2, help="trials per rate and tool")
    parser.add_argument("--messages", type=int, default=200_000,
                        help="messages for the writer-alone comparison")
    parser.add_argument("--writer-rounds", type=int, default=3,
                        help="timed runs per writer (best counts)")
    parser.add_argument("--writer-only", action="store_true",
                        help="only the writer-alone comparison (no ROS)")
    parser.add_argument("--count-subscriber", action="store_true", help=argparse.SUPPRESS)
    if sys.argv[1:2] == [FAST_PATH_RECORDER]:
        return recorder_with_fast_path(sys.argv[2:])
    args = parser.parse_args()
    if args.count_subscriber:
        return count_subscriber()
    with tempfile.TemporaryDirectory() as tmp:
        bench_writers(args.messages, args.writer_rounds, Path(tmp))
    if args.writer_only:
        return 0

    tools = ("ceiling", "recorder")
    if importlib_metadata.version("mcap") == FAST_PATH_MCAP:
        tools += ("fast path",)
    best, all_lost = run_trials(args, tools)
    ratio = best["recorder"] / best["ceiling"] if best["ceiling"] else float("nan")
    note = "" if all_lost else " (no loss yet at the highest rate tried)"
    scores = ", ".join(f"{tool} {best[tool]:.0f}/s" for tool in tools)
    print(f"highest loss-free rate (as achieved by the publisher): {scores}; recorder / "
          f"ceiling {ratio:.2f} (target >= 0.8){note}")
    print(f"({os.cpu_count()} CPUs; {args.rounds} rounds of {args.seconds:g} s per rate)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
