"""`recorder`: record ROS 2 topics to MCAP, like `ros2 bag record -s mcap`.

    recorder -o run.mcap                        # every topic, including ones that appear later
    recorder -o run.mcap --topics /sim/observation /sim/command
    recorder -o run --bag --regex '/sim/.*'     # a rosbag2 bag folder (metadata.yaml + run_0.mcap)
    recorder -o run.mcap --ros-args -p max_chunk_age:=0.5

Every option is also a declared ROS parameter (same name with `_`). Messages are written as the
serialized CDR bytes received (raw subscriptions: never decoded, never re-encoded); log_time (and
publish_time) is the receive time, taken in the subscription callback as rosbag2 does. See
`mcap_io` for the file layout and what survives a crash.

Topics are found by looking at the ROS graph every `discovery_period`; a topic is subscribed to
once it has a publisher, with the QoS all its publishers can serve (reliable / transient-local
only if every publisher offers it). A topic named in `--topics` that belongs to the marl_ros
contract (`marl_ros.ros.interface`: observation, command, omega, ...) is subscribed to at once with
the contract's type and QoS, before any publisher exists, so a run started after the recorder is
recorded from its first message.

Lost messages: a publisher's history holds its last `depth` messages (its QoS), and what leaves it
before this recorder took it is gone, reliable or not. DDS tells the recorder (the subscription's
message-lost status), so such losses are never silent: the first on a topic is logged when the
recorder next looks (every housekeeping round, at most 0.1 s apart), the counts per topic are
logged at the end and written into the file (metadata record `marl_ros_lost`, which
`marl-ros inspect` shows). The exit status stays 0, as for any clean stop,
unless `lost_exit_status` says otherwise (`marl-ros launch` gives 3, to know that the recording
is incomplete). A topic whose publishers keep only their last message (history depth 1: the
latest value is what counts, Omega for example) is the exception: a value that a newer one
replaced before it arrived is counted and noted the same way, but does not make the recording
incomplete.

SIGINT/SIGTERM finish the file (exit 0, or `lost_exit_status` with losses). A write error (disk
full, quota, file-size limit) stops the recorder at once with a message giving the number of
messages that reached the disk in complete chunks, and exit status 1; the file is then
repairable (`marl-ros inspect --repair`).
"""

from __future__ import annotations

import argparse
import re
import signal
import sys
import time
from typing import Any

from marl_ros.recording.mcap_io import (
    DEFAULT_CHUNK_SIZE,
    DEFAULT_MAX_CHUNK_AGE,
    LOST_METADATA,
    RUN_METADATA,
)
from marl_ros.recording.record_command import add_arguments, parameter_overrides
from marl_ros.ros.node_common import (
    ManagedNode,
    NodeParam,
    ParameterError,
    declare,
    non_ros_args,
    parameter_list,
    run_node,
)
from marl_ros.ros.procs import EXIT_LOST
from marl_ros.ros.records import MAX_RUN_ID

NODE_NAME = "recorder"

RECORDER_PARAMS = (
    NodeParam("output", str, "", "output .mcap file, or bag folder with bag:=true"),
    NodeParam("bag", bool, False, "write a rosbag2 bag folder (metadata.yaml beside "
              "NAME_0.mcap)"),
    NodeParam("overwrite", bool, False, "replace an existing output instead of refusing"),
    NodeParam("topics", list, [""], "record exactly these topics ('' entries are ignored; with "
              "regex, a topic matching either is recorded; neither: all topics)"),
    NodeParam("regex", str, "", "record topics whose full name matches this regular expression"),
    NodeParam("exclude_regex", str, "", "never record topics matching this regular expression"),
    NodeParam("include_hidden_topics", bool, False, "also record hidden topics (a name segment "
              "starting with '_')"),
    NodeParam("chunk_size", int, DEFAULT_CHUNK_SIZE, "bytes of messages per MCAP chunk; a full "
              "chunk is compressed and written", 1024, 1 << 30),
    NodeParam("max_chunk_age", float, DEFAULT_MAX_CHUNK_AGE, "seconds after which an open chunk "
              "is written even if not full (bounds what SIGKILL can lose)", 0.01, 3600.0),
    NodeParam("discovery_period", float, 0.1, "seconds between looks at the ROS graph for new "
              "topics", 0.01, 60.0),
    NodeParam("queue_depth", int, 1000, "subscription history depth per topic (absorbs bursts)",
              1, 1_000_000),
    NodeParam("run_id", int, 0, "the run recorded (marl-ros launch gives it): noted in the "
              "file's metadata record 'marl_ros'; 0: none", 0, MAX_RUN_ID),
    NodeParam("lost_exit_status", int, 0, "exit status of a stop when messages were lost on "
              "the way (they are logged and noted in the file either way; marl-ros launch "
              f"gives {EXIT_LOST})", 0, 125),
)


class LostCounter:
    """How many messages DDS counts lost on one subscription (its message-lost status), read
    when asked rather than pushed by a message-lost event callback.

    Why not the callback: with the EventsExecutor, the rmw_fastrtps of the Jazzy wheels (8.4.3)
    can deadlock when a loss is announced while the executor takes the previous one (a Fast DDS
    receive thread holds the reader's lock and waits for the event's; the executor holds the
    event's and waits for the reader's: ros2/rmw_fastrtps#890, fixed after 8.4.3). A recorder
    that fell behind then hung for good. Without an event callback Fast DDS never calls into
    rmw on a loss, and reading the status takes the two locks in one order only."""

    def __init__(self, subscription: Any) -> None:
        from rclpy.event_handler import QoSSubscriptionEventType
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

        with subscription.handle:
            self._event = _rclpy.EventHandle(
                subscription.handle, QoSSubscriptionEventType.RCL_SUBSCRIPTION_MESSAGE_LOST)

    def total(self) -> int:
        """Messages lost so far (DDS's running total)."""
        with self._event:
            status = self._event.take_event()
        return int(status.total_count) if status is not None else 0

    def destroy(self) -> None:
        """Release the event handle (before its subscription goes)."""
        self._event.destroy_when_not_in_use()


class Recorder(ManagedNode):
    """Subscribes (raw) to the selected topics as they appear and writes them to MCAP."""

    def __init__(self, **kwargs: Any) -> None:
        from marl_ros.recording.mcap_io import RecordingWriter

        super().__init__(NODE_NAME, **kwargs)
        p = declare(self, RECORDER_PARAMS)
        if not p["output"]:
            raise ParameterError("parameter 'output' is required (-o FILE)")
        self._topics = {self.resolve_topic_name(t) for t in p["topics"] if t}
        self._regex = _compile("regex", p["regex"])
        self._exclude = _compile("exclude_regex", p["exclude_regex"])
        self._hidden = p["include_hidden_topics"]
        self._depth = p["queue_depth"]
        self._lost_exit = p["lost_exit_status"]
        self._chunks = 0
        try:
            self.writer = RecordingWriter(
                p["output"], bag=p["bag"], overwrite=p["overwrite"],
                chunk_size=p["chunk_size"], max_chunk_age=p["max_chunk_age"],
                on_chunk=self._chunk_written,
            )
        except FileExistsError:
            raise ParameterError(f"'{p['output']}' already exists (overwrite:=true / "
                                 "--overwrite replaces it)") from None
        except OSError as err:
            raise ParameterError(f"cannot write '{err.filename or p['output']}': "
                                 f"{err.strerror or err}") from None
        self.output = str(self.writer.bag_dir or self.writer.path)
        if p["run_id"]:  # which run this is (a recording may also hold others' messages)
            self.writer.add_metadata(RUN_METADATA, {"run_id": str(p["run_id"])})
        self._recorded: dict[str, Any] = {}
        self._skipped: set[str] = set()
        self.lost: dict[str, int] = {}  # messages lost on the way, by topic (DDS counts them)
        self._lost_counters: dict[str, LostCounter] = {}
        self._latest_only: set[str] = set()  # topics whose publishers keep 1 message
        self.received = 0
        self.failure: OSError | None = None
        self.get_logger().info(f"Recording to '{self.output}'")
        self._subscribe_contract_topics()
        self._discover()
        # Housekeeping (graph look-ups, closing old chunks) runs from a timer when idle and
        # from the message callback under load: rclpy's EventsExecutor lets a flood of
        # messages starve its timers.
        self._period_ns = int(p["discovery_period"] * 1e9)
        self._housekeeping_ns = int(min(0.1, p["discovery_period"], p["max_chunk_age"] / 4)
                                    * 1e9)
        self._next_discovery = time.time_ns() + self._period_ns
        self._next_housekeeping = time.time_ns() + self._housekeeping_ns
        self.create_timer(self._housekeeping_ns / 1e9, self._housekeeping)

    # ----- which topics ---------------------------------------------------------------------

    def _wanted(self, topic: str) -> bool:
        if self._exclude is not None and self._exclude.fullmatch(topic):
            return False
        if not self._hidden and any(s.startswith("_") for s in topic.split("/")):
            return False
        if not self._topics and self._regex is None:
            return True
        return topic in self._topics or bool(self._regex and self._regex.fullmatch(topic))

    def _subscribe_contract_topics(self) -> None:
        from marl_ros.recording.qos import profile_to_dict
        from marl_ros.ros import contract as interface

        for topic in sorted(self._topics):
            spec = interface.topic_spec(topic)
            if spec is not None and self._wanted(topic):
                self._subscribe(topic, spec.type_name, [profile_to_dict(spec.qos)], "")

    def _discover(self) -> None:
        from marl_ros.recording.qos import profile_to_dict

        for topic, types in self.get_topic_names_and_types():
            if topic in self._recorded or topic in self._skipped or not self._wanted(topic):
                continue
            if len(types) != 1:
                self._skip(topic, f"it has {len(types)} types ({', '.join(types)})")
                continue
            offers = self.get_publishers_info_by_topic(topic)
            if not offers:
                continue  # wait for a publisher: its QoS decides what we can ask for
            profiles = [profile_to_dict(info.qos_profile) for info in offers]
            self._subscribe(topic, types[0], profiles, str(offers[0].topic_type_hash or ""))

    def _skip(self, topic: str, why: str) -> None:
        self._skipped.add(topic)
        self.get_logger().warning(f"Not recording '{topic}': {why}")

    def _subscribe(self, topic: str, type_name: str, offers: list[dict[str, Any]],
                   type_hash: str) -> None:
        from marl_ros.recording.msgdefs import message_class
        from marl_ros.recording.qos import request_for_offers

        try:
            msg_class = message_class(type_name)
        except LookupError as err:
            self._skip(topic, str(err))
            return
        if all(o.get("history") == "keep_last" and o.get("depth") == 1 for o in offers):
            self._latest_only.add(topic)
        channel = self.writer.add_topic(topic, type_name, offers, type_hash)
        subscription = self.create_subscription(
            msg_class, topic, self._callback(channel), request_for_offers(offers, self._depth),
            raw=True)
        self._recorded[topic] = subscription
        self._lost_counters[topic] = LostCounter(subscription)
        self.get_logger().info(f"Subscribed to topic '{topic}' ({type_name})")

    # ----- writing ----------------------------------------------------------------------------

    def _callback(self, channel_id: int) -> Any:
        write = self.writer.write
        now = time.time_ns
        first = [True]
        topic = self.writer.topics[channel_id].name

        # Receive time taken here (rosbag2 does the same); the rclpy EventsExecutor, several
        # times faster than the SingleThreadedExecutor, does not deliver message info.
        def on_message(data: bytes) -> None:
            self.received += 1
            if self.failure is not None:
                return
            t = now()
            try:
                write(channel_id, t, data)
            except OSError as err:
                self._fail(err)
                return
            if first[0]:
                first[0] = False
                self.get_logger().info(f"First message on '{topic}'")
            if t >= self._next_housekeeping:
                self._housekeeping()

        return on_message

    def _look_for_losses(self) -> None:
        for topic, counter in self._lost_counters.items():
            total = counter.total()
            if total <= self.lost.get(topic, 0):
                continue
            first = topic not in self.lost
            self.lost[topic] = total
            if first and topic in self._latest_only:
                self.get_logger().info(
                    f"values of '{topic}' replaced by newer ones before they arrived (its "
                    "publishers keep their latest only); counted, and noted in the file at the "
                    "end")
            elif first:
                self.get_logger().warning(
                    f"messages lost on '{topic}': this recorder fell behind and they had left "
                    "their publisher's history (its QoS depth); counted, and noted in the file "
                    "at the end")

    def _lost_summary(self) -> str:
        return ", ".join(f"'{topic}' {n}" for topic, n in sorted(self.lost.items()))

    def _housekeeping(self) -> None:
        t = time.time_ns()
        self._next_housekeeping = t + self._housekeeping_ns
        if self.failure is not None:
            return
        self._look_for_losses()
        if t >= self._next_discovery:
            self._next_discovery = t + self._period_ns
            self._discover()
        try:
            self.writer.flush_if_due()
        except OSError as err:
            self._fail(err)

    def _chunk_written(self, written: int) -> None:
        self._chunks += 1
        self.get_logger().debug(f"chunk {self._chunks} written: {written} messages on disk")

    def _fail(self, err: OSError) -> None:
        self.failure = err
        self.exit_code = 1
        self.stop("write failed")

    def finish(self) -> None:
        """Close the file properly (after SIGINT/SIGTERM), or report a write failure."""
        self._look_for_losses()
        for counter in self._lost_counters.values():
            counter.destroy()  # before its subscription
        self._lost_counters.clear()
        if self.failure is None:
            try:
                if self.lost:
                    self.writer.flush()
                    self.writer.add_metadata(LOST_METADATA, {topic: str(n) for topic, n in
                                                             sorted(self.lost.items())})
                self.writer.close()
            except OSError as err:
                self._fail(err)
        if self.failure is not None:
            err = self.failure
            # The chunk being written when the disk refused may or may not have made it whole.
            at_risk = self.received - self.writer.written
            self.get_logger().error(
                f"cannot write '{self.output}': {err.strerror or err}; stopped with at least "
                f"{self.writer.written} messages in complete chunks on disk; the last "
                f"{at_risk} received may be lost; `marl-ros inspect --repair "
                f"{self.writer.path}` completes the file"
                f"{f'; lost on the way before that: {self._lost_summary()}' if self.lost else ''}")
            self.writer.abandon()
            return
        recorded = (f"Recorded {self.writer.written} messages on {len(self.writer.topics)} "
                    f"topics to '{self.output}'")
        lost = sum(n for topic, n in self.lost.items() if topic not in self._latest_only)
        if lost:
            self.exit_code = self._lost_exit
            self.log_summary(
                f"{recorded}; LOST {lost} messages on the way (this recorder fell behind its "
                f"publishers' history): {self._lost_summary()}; the file's metadata record "
                f"'{LOST_METADATA}' says so too", "warning")
        elif self.lost:
            self.log_summary(
                f"{recorded}; replaced before they arrived (latest-value topics): "
                f"{self._lost_summary()} (in the file's metadata record '{LOST_METADATA}')")
        else:
            self.log_summary(recorded)


def _compile(name: str, pattern: str) -> re.Pattern[str] | None:
    try:
        return re.compile(pattern) if pattern else None
    except re.error as err:
        raise ParameterError(f"parameter '{name}' is not a valid regular expression: "
                             f"{err}") from None


# ----- command line --------------------------------------------------------------------------


def run(args: argparse.Namespace, ros_args: list[str] | None = None) -> int:
    """Record until SIGINT/SIGTERM or a write error; the exit status."""
    # A file-size limit must surface as an OSError (EFBIG) that we report, not kill us.
    previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    try:
        overrides = parameter_overrides(args, RECORDER_PARAMS)
        return run_node(lambda: Recorder(parameter_overrides=overrides), ros_args, NODE_NAME)
    finally:
        signal.signal(signal.SIGXFSZ, previous)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `recorder` executable (`python -m marl_ros.recording.recorder`)."""
    full = [NODE_NAME, *(sys.argv[1:] if argv is None else argv)]
    parser = argparse.ArgumentParser(
        prog=NODE_NAME, description="Record ROS 2 topics (raw CDR) to MCAP, like `ros2 bag "
        "record -s mcap`. ROS arguments (--ros-args ...) go to the node.",
        epilog=parameter_list([("the recorder node (each option above sets one)",
                                RECORDER_PARAMS)]),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    args = parser.parse_args(non_ros_args(full))
    return run(args, full)


if __name__ == "__main__":
    sys.exit(main())
