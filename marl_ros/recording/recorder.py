"""`recorder`: record ROS 2 topics to MCAP, like `ros2 bag record -s mcap`.

    recorder -o run.mcap                        # every topic, including ones that appear later
    recorder -o run.mcap --topics /sim/observation /sim/command
    recorder -o run --bag --regex '/sim/.*'     # a rosbag2 bag folder (metadata.yaml + run_0.mcap)
    recorder -o run.mcap --ros-args -p max_chunk_age:=0.5

Every option is also a declared ROS parameter (same name, `-` -> `_`). Messages are written as
the serialized CDR bytes received (raw subscriptions: never decoded); log_time is the DDS receive
time. See `mcap_io` for the file layout and what survives a crash. SIGINT/SIGTERM finish the file;
a write error (disk full, file-size limit) stops the recorder at once with the count of messages
that reached the disk, and a non-zero exit status.
"""

from __future__ import annotations

import argparse
import re
import signal
import sys
import threading
import time
from typing import Any

from marl_ros.recording.mcap_io import DEFAULT_CHUNK_SIZE, DEFAULT_MAX_CHUNK_AGE

NODE_NAME = "recorder"


class WriteFailed(RuntimeError):
    """The output refused data (disk full, quota, file-size limit, I/O error)."""


def _parameters() -> list[tuple[str, Any, str, tuple[float, float] | None]]:
    """(name, default, description, numeric range) of every recorder parameter."""
    return [
        ("output", "", "output .mcap file, or bag folder with `bag`", None),
        ("bag", False, "write a rosbag2 bag folder (metadata.yaml beside NAME_0.mcap)", None),
        ("overwrite", False, "replace an existing output instead of refusing", None),
        ("topics", [], "record exactly these topics (with `regex`: either matches)", None),
        ("regex", "", "record topics whose full name matches this regular expression", None),
        ("exclude_regex", "", "never record topics matching this regular expression", None),
        ("include_hidden_topics", False, "also record hidden topics (a `_` name segment)", None),
        ("chunk_size", DEFAULT_CHUNK_SIZE, "bytes per MCAP chunk before it is closed and written",
         (1024, 1 << 30)),
        ("max_chunk_age", DEFAULT_MAX_CHUNK_AGE,
         "seconds after which an open chunk is closed and written (bounds loss on SIGKILL)",
         (0.01, 3600.0)),
        ("discovery_period", 0.1, "seconds between looks at the ROS graph for new topics",
         (0.01, 60.0)),
        ("queue_depth", 1000, "subscription history depth per topic (absorbs bursts)",
         (1, 1_000_000)),
    ]


def _descriptor(default: Any, description: str, bounds: tuple[float, float] | None) -> Any:
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    descriptor = ParameterDescriptor(description=description)
    if bounds is not None and isinstance(default, int) and not isinstance(default, bool):
        descriptor.integer_range = [IntegerRange(from_value=int(bounds[0]),
                                                 to_value=int(bounds[1]), step=1)]
    elif bounds is not None and isinstance(default, float):
        descriptor.floating_point_range = [FloatingPointRange(from_value=bounds[0],
                                                              to_value=bounds[1], step=0.0)]
    return descriptor


def declare_parameters(
    node: Any, table: list[tuple[str, Any, str, tuple[float, float] | None]]
) -> dict[str, Any]:
    """Declare `(name, default, description, range)` parameters with descriptors; their values.

    A list default is declared as a string array without a value (an empty list would be
    typed as a byte array), read back as `[]` when nobody set it.
    """
    from rclpy.parameter import Parameter

    values = {}
    for name, default, description, bounds in table:
        descriptor = _descriptor(default, description, bounds)
        if isinstance(default, list):
            node.declare_parameter(name, Parameter.Type.STRING_ARRAY, descriptor)
            values[name] = list(node.get_parameter_or(
                name, Parameter(name, Parameter.Type.STRING_ARRAY, [])).value or [])
        else:
            values[name] = node.declare_parameter(name, default, descriptor).value
    return values


def _make_node_class() -> type:
    from rclpy.node import Node

    from marl_ros.recording.mcap_io import RecordingWriter
    from marl_ros.recording.msgdefs import message_class
    from marl_ros.recording.qos import profile_to_dict, request_for_offers

    class Recorder(Node):
        """Subscribes (raw) to the selected topics as they appear and writes them to MCAP."""

        def __init__(self, **kwargs: Any) -> None:
            super().__init__(NODE_NAME, **kwargs)
            p = declare_parameters(self, _parameters())
            if not p["output"]:
                raise ValueError("parameter 'output' is required (-o FILE)")
            self._topics = {self._resolve(t) for t in p["topics"] if t}
            self._regex = self._compile("regex", p["regex"])
            self._exclude = self._compile("exclude_regex", p["exclude_regex"])
            self._hidden = p["include_hidden_topics"]
            self._depth = p["queue_depth"]
            self._chunks = 0
            self.writer = RecordingWriter(
                p["output"], bag=p["bag"], overwrite=p["overwrite"],
                chunk_size=p["chunk_size"], max_chunk_age=p["max_chunk_age"],
                on_chunk=self._chunk_written,
            )
            self.output = str(self.writer.bag_dir or self.writer.path)
            self._recorded: dict[str, Any] = {}
            self._skipped: set[str] = set()
            self.received = 0
            self.failure: OSError | None = None
            self.get_logger().info(f"Recording to '{self.output}'")
            self._discover()
            self.create_timer(p["discovery_period"], self._discover)
            self.create_timer(min(0.1, p["max_chunk_age"] / 4), self._flush_if_due)

        def _resolve(self, topic: str) -> str:
            return self.resolve_topic_name(topic)

        @staticmethod
        def _compile(name: str, pattern: str) -> re.Pattern[str] | None:
            try:
                return re.compile(pattern) if pattern else None
            except re.error as err:
                raise ValueError(f"parameter '{name}' is not a valid regular expression: "
                                 f"{err}") from None

        def _wanted(self, topic: str) -> bool:
            if self._exclude is not None and self._exclude.fullmatch(topic):
                return False
            if not self._hidden and any(s.startswith("_") for s in topic.split("/")):
                return False
            if not self._topics and self._regex is None:
                return True
            return topic in self._topics or bool(self._regex and self._regex.fullmatch(topic))

        def _discover(self) -> None:
            for topic, types in self.get_topic_names_and_types():
                if topic in self._recorded or topic in self._skipped:
                    continue
                if not self._wanted(topic):
                    continue
                if len(types) != 1:
                    self._skip(topic, f"it has {len(types)} types ({', '.join(types)})")
                    continue
                offers = self.get_publishers_info_by_topic(topic)
                if not offers:
                    continue  # wait for a publisher: its QoS decides what we can request
                self._subscribe(topic, types[0], offers)

        def _skip(self, topic: str, why: str) -> None:
            self._skipped.add(topic)
            self.get_logger().warning(f"Not recording '{topic}': {why}")

        def _subscribe(self, topic: str, type_name: str, offers: list[Any]) -> None:
            try:
                msg_class = message_class(type_name)
            except LookupError as err:
                self._skip(topic, str(err))
                return
            profiles = [profile_to_dict(info.qos_profile) for info in offers]
            type_hash = str(offers[0].topic_type_hash or "")
            channel = self.writer.add_topic(topic, type_name, profiles, type_hash)
            qos = request_for_offers(profiles, self._depth)
            self._recorded[topic] = self.create_subscription(
                msg_class, topic, self._callback(channel), qos, raw=True
            )
            self.get_logger().info(f"Subscribed to topic '{topic}' ({type_name})")

        def _callback(self, channel_id: int) -> Any:
            write = self.writer.write
            now = time.time_ns

            def on_message(data: bytes, info: dict[str, Any]) -> None:
                self.received += 1
                try:
                    write(channel_id, info["received_timestamp"] or now(), data,
                          info["source_timestamp"], info["publication_sequence_number"] or 0)
                except OSError as err:
                    self._fail(err)

            return on_message

        def _flush_if_due(self) -> None:
            try:
                self.writer.flush_if_due()
            except OSError as err:
                self._fail(err)

        def _chunk_written(self, written: int) -> None:
            self._chunks += 1
            self.get_logger().debug(f"chunk {self._chunks} written: {written} messages on disk")

        def _fail(self, err: OSError) -> None:
            self.failure = err
            raise WriteFailed(str(err))

        def finish(self) -> None:
            """Close the file properly (what SIGINT/SIGTERM lead to)."""
            try:
                self.writer.close()
            except OSError as err:
                self.failure = self.failure or err
                return
            topics = len(self.writer.topics)
            self.get_logger().info(
                f"Recorded {self.writer.written} messages on {topics} topics to '{self.output}'")

    return Recorder


def build_arg_parser(prog: str = NODE_NAME) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Record ROS 2 topics (raw CDR) to MCAP, like `ros2 bag record -s mcap`. "
        "ROS arguments (--ros-args ...) are passed to the node.",
    )
    add_arguments(parser)
    return parser


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--output", help="output .mcap file (or bag folder with --bag)")
    parser.add_argument("-a", "--all", action="store_true",
                        help="record every topic (the default without --topics/--regex)")
    parser.add_argument("--topics", nargs="+", metavar="TOPIC", help="topics to record")
    parser.add_argument("-e", "--regex", help="record topics whose name matches this regex")
    parser.add_argument("-x", "--exclude-regex", help="skip topics whose name matches this regex")
    parser.add_argument("--bag", action="store_true", default=None,
                        help="write a rosbag2 bag folder instead of a single .mcap file")
    parser.add_argument("--overwrite", action="store_true", default=None,
                        help="replace an existing output")
    parser.add_argument("--include-hidden-topics", action="store_true", default=None)
    parser.add_argument("--chunk-size", type=int, metavar="BYTES")
    parser.add_argument("--max-chunk-age", type=float, metavar="SECONDS")
    parser.add_argument("--discovery-period", type=float, metavar="SECONDS")
    parser.add_argument("--queue-depth", type=int)


def _overrides(args: argparse.Namespace) -> list[Any]:
    from rclpy.parameter import Parameter

    out = []
    for name, default, _, _ in _parameters():
        value = getattr(args, name, None)
        if value is None:
            continue
        if isinstance(default, list):
            out.append(Parameter(name, Parameter.Type.STRING_ARRAY, list(value)))
        else:
            out.append(Parameter(name, value=type(default)(value)))
    return out


def run(args: argparse.Namespace, ros_args: list[str] | None = None) -> int:
    """Create the node, record until SIGINT/SIGTERM or a write error; the exit status."""
    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    # SIGINT/SIGTERM only raise a flag that the spin loop checks between callbacks, so a signal
    # never lands in the middle of writing a record and the context is still up to log the end.
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    # A file-size limit must surface as an OSError (EFBIG) we report, not kill the process.
    previous[signal.SIGXFSZ] = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    rclpy.init(args=ros_args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        try:
            node = _make_node_class()(parameter_overrides=_overrides(args))
        except (ParameterException, ValueError) as err:
            print(f"{NODE_NAME}: error: {err}", file=sys.stderr)
            return 2
        except FileExistsError as err:
            print(f"{NODE_NAME}: error: '{err.filename or args.output}' already exists "
                  f"(--overwrite replaces it)", file=sys.stderr)
            return 1
        except OSError as err:
            target = err.filename or getattr(args, "output", "")
            print(f"{NODE_NAME}: error: cannot write '{target}': {err.strerror or err}",
                  file=sys.stderr)
            return 1
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        try:
            while not stop.is_set():
                executor.spin_once(timeout_sec=0.1)
        except WriteFailed:
            pass
        if node.failure is None:
            node.finish()
        if node.failure is not None:
            err = node.failure
            lost = node.received - node.writer.written
            node.get_logger().error(
                f"cannot write '{node.output}': {err.strerror or err}; stopped with "
                f"{node.writer.written} messages in complete chunks on disk and {lost} received "
                f"messages not written; `marl-ros inspect --repair {node.writer.path}` "
                f"completes the file")
            node.writer._abandon()
            return 1
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `recorder` executable (`python -m marl_ros.recording.recorder`)."""
    from rclpy.utilities import remove_ros_args

    full = [NODE_NAME, *(sys.argv[1:] if argv is None else argv)]
    args = build_arg_parser().parse_args(remove_ros_args(full)[1:])
    return run(args, full)


def add_parser(subparsers: Any) -> None:
    """`marl-ros record`: the recorder, in this process."""
    parser = subparsers.add_parser(
        "record", help="record topics to MCAP (the `recorder` executable)",
        description="Record ROS 2 topics (raw CDR) to MCAP, like `ros2 bag record -s mcap`.",
    )
    add_arguments(parser)
    parser.set_defaults(func=lambda args: run(args, None))


if __name__ == "__main__":
    sys.exit(main())
