"""`replay` / `marl-ros replay FILE`: publish a recording's messages again, like `ros2 bag play`.

    replay run.mcap                              # recorded timing
    marl-ros replay run.mcap --rate 10 --topics /sim/observation
    marl-ros replay run --start-offset 5 --loop  # a bag folder, from 5 s in, over and over
    marl-ros replay run.mcap --fast -w 1         # once subscribed, as fast as possible

The recorded CDR bytes are published unchanged (raw publish) on their topics with the recorded
QoS (`qos.offer_for_replay`), in log-time order, message k at `(t_k - t_first) / rate` after the
start. `--fast` drops the timing and publishes as fast as it can, in order (like any fast
publisher it can overrun a subscriber whose queue is shallower than the burst). At the end it
waits until reliable subscribers have acknowledged everything. Every option is also a declared
ROS parameter (same name with `_`).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from typing import Any

from marl_ros.core.params import ParamSpec as NodeParam  # node_common's NodeParam, no rclpy

# node_common (rclpy) is imported where the node is made and run: the parser is built for
# `marl-ros --help` too, which should not load rclpy.

NODE_NAME = "replay"


REPLAY_PARAMS = (
    NodeParam("file", str, "", "the recording: an .mcap file, a rosbag2 bag folder, or the "
              "folder of a split recording"),
    NodeParam("parts", list, [""], "instead of file: the parts of a split recording, in order "
              "('' entries are ignored)"),
    NodeParam("rate", float, 1.0, "playback speed factor (2.0 plays twice as fast)", 0.001,
              1000.0),
    NodeParam("start_offset", float, 0.0, "seconds into the recording to start from", 0.0),
    NodeParam("topics", list, [""], "replay only these topics ('' entries are ignored; none: "
              "every recorded topic)"),
    NodeParam("loop", bool, False, "start again at the end, until interrupted"),
    NodeParam("fast", bool, False, "ignore the recorded timing: publish as fast as possible"),
    NodeParam("wait_matching_subscriptions", int, 0, "before publishing, wait until every topic "
              "has this many subscriptions", 0, 10000),
    NodeParam("wait_timeout", float, 10.0, "seconds to wait for those subscriptions", 0.0,
              3600.0),
    NodeParam("queue_depth", int, 1000, "publisher history depth per topic", 1, 1_000_000),
)


def wanted_topics(source: str, recorded: dict[str, Any], topics: list[str]) -> list[str]:
    """The topics of recording `source` to replay: `topics` (all `recorded` ones if none are
    given); RecordingError naming any that the recording does not have."""
    from marl_ros.recording.mcap_io import RecordingError

    wanted = [t for t in topics if t] or sorted(recorded)
    missing = [t for t in wanted if t not in recorded]
    if missing:
        raise RecordingError(
            f"{source} has no topic {', '.join(missing)} (it has: "
            f"{', '.join(sorted(recorded)) or 'no topics'})")
    return wanted


def sleep_until(target: float, stop: threading.Event) -> bool:
    """Wait until `time.perf_counter()` reaches `target`; False if `stop` was set first."""
    while (remaining := target - time.perf_counter()) > 0:
        if stop.wait(min(remaining, 0.1)):
            return False
    return True


def recording_named(p: dict[str, Any]) -> str | list[str]:
    """The recording the parameters name: `parts` (a split recording) or `file`; ValueError
    for neither or both."""
    parts = [part for part in p["parts"] if part]
    if parts and p["file"]:
        raise ValueError("give parameter 'file' or 'parts', not both")
    if not parts and not p["file"]:
        raise ValueError("parameter 'file' is required (the recording to replay)")
    return parts or p["file"]


def _make_node_class() -> type:
    """The Replay node class (made on first use: rclpy is imported only then)."""
    from rclpy.duration import Duration
    from rclpy.node import Node
    from rclpy.qos import ReliabilityPolicy

    from marl_ros.recording.mcap_io import open_recording
    from marl_ros.recording.msgdefs import message_class
    from marl_ros.recording.qos import offer_for_replay
    from marl_ros.ros.node_common import declare

    class Replay(Node):
        """Publishes a recording's raw messages on their topics with their recorded timing."""

        def __init__(self, **kwargs: Any) -> None:
            super().__init__(NODE_NAME, **kwargs)
            self.p = declare(self, REPLAY_PARAMS)
            self.recording = open_recording(recording_named(self.p))
            recorded = self.recording.topics
            self.publishers_by_topic: dict[str, Any] = {}
            for topic in wanted_topics(self.recording.label, recorded, self.p["topics"]):
                info = recorded[topic]
                if info.count == 0:
                    continue  # nothing to publish: no publisher to wait for either
                try:
                    msg_class = message_class(info.type)
                except LookupError as err:
                    self.get_logger().warning(f"Not replaying '{topic}': {err}")
                    continue
                qos = offer_for_replay(info.offered_qos, self.p["queue_depth"])
                self.publishers_by_topic[topic] = self.create_publisher(msg_class, topic, qos)
            self.published = 0

        def wait_for_subscriptions(self, stop: threading.Event) -> None:
            """Wait (up to wait_timeout) until every topic has enough subscriptions."""
            needed = self.p["wait_matching_subscriptions"]
            if not needed:
                return
            deadline = time.monotonic() + self.p["wait_timeout"]
            while not stop.is_set():
                short = [t for t, pub in self.publishers_by_topic.items()
                         if pub.get_subscription_count() < needed]
                if not short:
                    return
                if time.monotonic() > deadline:
                    self.get_logger().warning(
                        f"Publishing anyway: after {self.p['wait_timeout']:.1f} s, "
                        f"{', '.join(short)} {'has' if len(short) == 1 else 'have'} fewer "
                        f"than {needed} subscriptions")
                    return
                time.sleep(0.01)

        def play(self, stop: threading.Event) -> None:
            """Publish the messages with their recorded timing (or as fast as possible)."""
            rate, fast = self.p["rate"], self.p["fast"]
            start = self.recording.start_ns + int(self.p["start_offset"] * 1e9)
            topics = list(self.publishers_by_topic)
            while not stop.is_set():
                first = None
                t0 = time.perf_counter()
                for msg in self.recording.messages(topics=topics, start_ns=start):
                    if first is None:
                        first = msg.log_time
                    if not fast and not sleep_until(t0 + (msg.log_time - first) / 1e9 / rate,
                                                    stop):
                        return
                    if stop.is_set():
                        return
                    self.publishers_by_topic[msg.topic].publish(msg.data)
                    self.published += 1
                if not self.p["loop"] or first is None:
                    break
            for pub in self.publishers_by_topic.values():  # the end: all acknowledged
                if pub.qos_profile.reliability == ReliabilityPolicy.RELIABLE:
                    pub.wait_for_all_acked(Duration(seconds=5))

    return Replay


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The replay's options (each also a ROS parameter) on `parser`."""
    parser.add_argument("file", nargs="*", help="recording: .mcap file, rosbag2 bag folder, or "
                        "a split recording (its parts in order, or their folder)")
    parser.add_argument("-r", "--rate", type=float, help="playback speed factor (default 1.0)")
    parser.add_argument("--start-offset", type=float, metavar="SECONDS",
                        help="start this many seconds into the recording")
    parser.add_argument("--topics", nargs="+", metavar="TOPIC", help="replay only these topics")
    parser.add_argument("-l", "--loop", action="store_true", default=None,
                        help="play again from the start at the end")
    parser.add_argument("--fast", action="store_true", default=None,
                        help="no recorded timing: publish as fast as possible")
    parser.add_argument("-w", "--wait-matching-subscriptions", type=int, metavar="N",
                        help="first wait until every topic has N subscriptions")
    parser.add_argument("--wait-timeout", type=float, metavar="SECONDS")
    parser.add_argument("--queue-depth", type=int)


def run(args: argparse.Namespace, ros_args: list[str] | None = None) -> int:
    """Replay until the end (or SIGINT/SIGTERM); raises UserError for a bad recording."""
    import rclpy
    from rclpy.exceptions import ParameterException

    from marl_ros.errors import UserError
    from marl_ros.recording.record_command import parameter_overrides
    from marl_ros.ros.node_common import init_ros, warn_unknown_parameters

    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    node = None
    try:
        try:
            init_ros(ros_args)  # a ROS argument rcl cannot parse: RosArgumentError, one line
            given = list(args.file or [])  # one recording, or the parts of a split one
            options = argparse.Namespace(**vars(args))
            options.file, options.parts = (given[0], None) if len(given) == 1 else \
                (None, given or None)
            overrides = parameter_overrides(options, REPLAY_PARAMS)
            node = _make_node_class()(parameter_overrides=overrides)
        except (ParameterException, ValueError) as err:
            raise UserError(str(err)) from None
        warn_unknown_parameters(node, NODE_NAME)
        node.wait_for_subscriptions(stop)
        node.play(stop)
        node.get_logger().info(f"Replayed {node.published} messages from "
                               f"'{node.recording.label}'")
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `replay` executable."""
    from marl_ros.errors import UserError
    from marl_ros.ros.node_common import non_ros_args, parameter_list

    full = [NODE_NAME, *(sys.argv[1:] if argv is None else argv)]
    parser = argparse.ArgumentParser(
        prog=NODE_NAME, description=__doc__.splitlines()[0],
        epilog=parameter_list([("the replay node (each option above sets one)",
                                REPLAY_PARAMS)]),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    args = parser.parse_args(non_ros_args(full))
    try:
        return run(args, full)
    except UserError as err:
        print(f"{NODE_NAME}: error: {err}", file=sys.stderr)
        return 2


def add_parser(subparsers: Any) -> None:
    """Register `marl-ros replay`."""
    parser = subparsers.add_parser(
        "replay", help="publish a recording's messages again (like `ros2 bag play`)",
        description="Publish the messages of an MCAP recording on their topics with their "
        "recorded timing and QoS (like `ros2 bag play`).",
    )
    add_arguments(parser)
    parser.set_defaults(func=lambda args: run(args, None))


if __name__ == "__main__":
    sys.exit(main())
