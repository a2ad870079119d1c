"""`marl-ros topic list|echo|hz`: look at live topics on a machine without the `ros2` command
line (a plain venv with the ROS 2 wheels).

    marl-ros topic list                      # every topic with its type
    marl-ros topic echo /observation --once  # fields by name, from the self-describing layout
    marl-ros topic echo omega                # the latest Omega (transient local) as a matrix
    marl-ros topic hz /sim1/observation --duration 5

Topics of the contract (`marl_ros.ros.topics`) are subscribed with their own QoS; other topics
with a QoS compatible with what their publishers offer. Float64MultiArray messages in the record
layout are shown field by field with their element names; other messages as YAML-like text
(`marl_ros.ros.render`).
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import statistics
import sys
import time
from collections import deque
from typing import Any

GRAPH_TIMEOUT = 5.0
FIRST_MESSAGE_TIMEOUT = 20.0  # s that `hz` waits for a first message before it reports


def add_parser(subparsers: Any) -> None:
    """Add `topic list|echo|hz` to the marl-ros command line."""
    p = subparsers.add_parser(
        "topic", help="list, echo and measure the rate of live ROS topics (no ros2 CLI needed)",
        description=(__doc__ or "").split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=(__doc__ or "")
        .split("\n\n", 1)[1])
    sub = p.add_subparsers(dest="topic_command", metavar="{list,echo,hz}", required=True)

    ls = sub.add_parser("list", help="topics and their types")
    ls.add_argument("--wait", type=float, default=5.0, metavar="S",
                    help="at most this long for discovery; it ends sooner once the list has "
                         "not changed for 1 s (default 5 s)")
    ls.add_argument("--no-types", action="store_true", help="names only")
    ls.set_defaults(func=list_command)

    echo = sub.add_parser("echo", help="print messages of a topic, fields named")
    echo.add_argument("topic")
    echo.add_argument("--once", action="store_true", help="print one message and exit")
    echo.add_argument("--count", type=int, metavar="N", help="exit after N messages")
    echo.add_argument("--timeout", type=float, metavar="S",
                      help="give up after S seconds without the topic or a message (exit 1)")
    echo.add_argument("--raw", action="store_true",
                      help="plain message fields, not the record layout's named fields")
    echo.set_defaults(func=echo_command)

    hz = sub.add_parser("hz", help="message rate of a topic")
    hz.add_argument("topic")
    hz.add_argument("--window", type=int, default=10000, metavar="N",
                    help="rate over the last N messages (default 10000)")
    hz.add_argument("--duration", type=float, metavar="S",
                    help="stop S seconds after the first message (it waits for that one "
                         f"up to {FIRST_MESSAGE_TIMEOUT:g} s)")
    hz.set_defaults(func=hz_command)


# ----- a private graph connection ----------------------------------------------------------------


class _Graph:
    """A hidden node in its own context, spun by hand (no signal handlers: Ctrl-C is a
    KeyboardInterrupt)."""

    def __init__(self) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.signals import SignalHandlerOptions

        self.rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node(f"_marl_ros_topic_{os.getpid()}", context=self.context,
                         start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return
            self.executor.spin_once(timeout_sec=min(0.05, left))

    def topics(self) -> dict[str, list[str]]:
        return dict(self.node.get_topic_names_and_types())

    def wait_for_topic(self, name: str, timeout: float) -> list[str] | None:
        end = time.monotonic() + timeout
        while True:
            types = self.topics().get(name)
            if types:
                return types
            if time.monotonic() > end:
                return None
            self.spin(0.05)

    def close(self) -> None:
        self.node.destroy_node()
        self.executor.shutdown()
        self.rclpy.try_shutdown(context=self.context)


def _resolve(topic: str) -> str:
    return topic if topic.startswith("/") else "/" + topic


def _message_class(type_name: str) -> type:
    from marl_ros.errors import UserError

    try:
        package, kind, name = type_name.split("/")
        return getattr(importlib.import_module(f"{package}.{kind}"), name)
    except (ValueError, ImportError, AttributeError):
        raise UserError(f"cannot load the message type {type_name!r} in this Python "
                        "environment") from None


def _qos_for(graph: _Graph, topic: str) -> Any:
    """The contract's QoS for our topics; otherwise reliable / transient local only when every
    publisher offers it (what `ros2 topic echo` does)."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from marl_ros.ros.topics import topic_spec

    spec = topic_spec(topic)
    if spec is not None:
        return spec.qos
    offers = graph.node.get_publishers_info_by_topic(topic)
    reliable = bool(offers) and all(
        o.qos_profile.reliability == ReliabilityPolicy.RELIABLE for o in offers)
    latched = bool(offers) and all(
        o.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for o in offers)
    return QoSProfile(
        depth=10,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def _find(graph: _Graph, topic: str, timeout: float) -> tuple[str, type]:
    from marl_ros.errors import UserError

    name = _resolve(topic)
    types = graph.wait_for_topic(name, timeout)
    if not types:
        known = sorted(graph.topics())
        raise UserError(f"topic {name!r} not found after {timeout:g} s; visible topics: "
                        f"{', '.join(known) or 'none'} (same ROS_DOMAIN_ID and discovery "
                        "range as the nodes?)")
    return name, _message_class(types[0])


# ----- commands ----------------------------------------------------------------------------------


def list_command(args: argparse.Namespace) -> int:
    """`marl-ros topic list`: every topic with its types, once discovery is stable."""
    graph = _Graph()
    try:
        own = {"/rosout", "/parameter_events"}
        seen: dict[str, list[str]] = {}
        stable_since = time.monotonic()
        start = time.monotonic()
        while time.monotonic() - start < args.wait:
            graph.spin(0.1)
            now = graph.topics()
            if now != seen:
                seen, stable_since = now, time.monotonic()
            elif set(seen) - own and time.monotonic() - stable_since > 1.0:
                break
        width = max((len(n) for n in seen), default=0)
        for name in sorted(seen):
            if args.no_types:
                print(name)
            else:
                print(f"{name:<{width}}  [{', '.join(seen[name])}]")
        return 0
    finally:
        graph.close()


def echo_command(args: argparse.Namespace) -> int:
    """`marl-ros topic echo`: print a topic's messages as readable text."""
    from marl_ros.errors import UserError
    from marl_ros.ros.render import message_to_text

    limit = 1 if args.once else args.count
    if limit is not None and limit < 1:
        raise UserError(f"--count must be >= 1, got {limit}")
    graph = _Graph()
    try:
        name, cls = _find(graph, args.topic, args.timeout or GRAPH_TIMEOUT)
        printed = [0]
        last = [time.monotonic()]

        def show(msg: Any) -> None:
            if limit is not None and printed[0] >= limit:
                return
            text = (message_to_text(msg) if not args.raw or not hasattr(
                msg, "get_fields_and_field_types") else _plain(msg))
            print(text, "---", sep="\n", flush=True)
            printed[0] += 1
            last[0] = time.monotonic()

        graph.node.create_subscription(cls, name, show, _qos_for(graph, name))
        while limit is None or printed[0] < limit:
            graph.spin(0.1)
            if args.timeout and time.monotonic() - last[0] > args.timeout:
                print(f"marl-ros topic echo: no message on {name} for {args.timeout:g} s",
                      file=sys.stderr)
                return 1
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        graph.close()


def _plain(msg: Any, indent: str = "") -> str:
    lines = []
    for field in msg.get_fields_and_field_types():
        value = getattr(msg, field)
        if hasattr(value, "get_fields_and_field_types"):
            lines += [f"{indent}{field}:", _plain(value, indent + "  ")]
        elif isinstance(value, list) and value and hasattr(value[0],
                                                           "get_fields_and_field_types"):
            lines.append(f"{indent}{field}:")
            for item in value:
                body = _plain(item, indent + "    ").lstrip()
                lines.append(f"{indent}  - {body}")
        else:
            if not isinstance(value, str | int | float | bool):
                value = list(value)
            lines.append(f"{indent}{field}: {value}")
    return "\n".join(lines)


def hz_command(args: argparse.Namespace) -> int:
    """`marl-ros topic hz`: the rate a topic's messages arrive at."""
    from marl_ros.errors import UserError

    if args.window < 2:
        raise UserError(f"--window must be >= 2, got {args.window}")
    graph = _Graph()
    try:
        name, cls = _find(graph, args.topic, GRAPH_TIMEOUT)
        stamps: deque[float] = deque(maxlen=args.window)
        graph.node.create_subscription(cls, name, lambda _raw: stamps.append(time.monotonic()),
                                       _qos_for(graph, name), raw=True)
        # --duration counts from the first message: matching the publishers can take seconds
        # on a loaded machine, and a window without messages measures nothing
        waited = time.monotonic()
        while not stamps and time.monotonic() - waited < FIRST_MESSAGE_TIMEOUT:
            graph.spin(0.1)
        start = time.monotonic()
        next_report = start + 1.0
        while args.duration is None or time.monotonic() - start < args.duration:
            graph.spin(min(0.1, max(0.0, next_report - time.monotonic())))
            if time.monotonic() >= next_report:
                next_report += 1.0
                print(rate_report(list(stamps)) or f"no new messages on {name}", flush=True)
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        graph.close()


def rate_report(stamps: list[float]) -> str | None:
    """`ros2 topic hz`-style lines for arrival times, or None with fewer than two."""
    if len(stamps) < 2:
        return None
    gaps = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
    mean = statistics.fmean(gaps)
    rate = 1.0 / mean if mean > 0 else math.inf
    std = statistics.pstdev(gaps)
    return (f"average rate: {rate:.3f}\n\tmin: {min(gaps):.6f}s max: {max(gaps):.6f}s "
            f"std dev: {std:.6f}s window: {len(stamps)}")
