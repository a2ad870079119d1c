"""`python -m marl_ros.recording.pattern`: publish a known sequence of messages.

Message k on a topic has values computed from k alone (`pattern_message`), so whoever records,
replays or decodes the stream can check every value. The tests and `bench/recorder.py` use it as
the reference publisher of std_msgs and geometry_msgs types:

    python -m marl_ros.recording.pattern --topic /a:std_msgs/msg/Int64 \
        --topic /pose:geometry_msgs/msg/PoseStamped --count 200 --rate 100 --wait-subscribers 1
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

SUPPORTED = (
    "std_msgs/msg/Int64",
    "std_msgs/msg/Float64",
    "std_msgs/msg/String",
    "std_msgs/msg/Float64MultiArray",
    "geometry_msgs/msg/Point",
    "geometry_msgs/msg/Twist",
    "geometry_msgs/msg/PoseStamped",
)


def pattern_values(type_name: str, k: int) -> dict[str, Any]:
    """The field values of message `k` as a plain nested dict (what a decoder should give)."""
    if type_name == "std_msgs/msg/Int64":
        return {"data": k}
    if type_name == "std_msgs/msg/Float64":
        return {"data": k * 0.5}
    if type_name == "std_msgs/msg/String":
        return {"data": f"message {k}"}
    if type_name == "std_msgs/msg/Float64MultiArray":
        return {"layout": {"dim": [{"label": "value", "size": 3, "stride": 3}], "data_offset": 0},
                "data": [float(k), k + 0.25, -float(k)]}
    if type_name == "geometry_msgs/msg/Point":
        return {"x": float(k), "y": 2.0 * k, "z": -1.0}
    if type_name == "geometry_msgs/msg/Twist":
        return {"linear": {"x": float(k), "y": 0.0, "z": 0.5},
                "angular": {"x": 0.0, "y": 0.0, "z": -0.01 * k}}
    if type_name == "geometry_msgs/msg/PoseStamped":
        return {"header": {"stamp": {"sec": k // 10, "nanosec": (k % 10) * 100_000_000},
                           "frame_id": "world"},
                "pose": {"position": {"x": float(k), "y": -float(k), "z": 1.5},
                         "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}
    raise ValueError(f"no pattern for {type_name}; supported: {', '.join(SUPPORTED)}")


def _fill(msg: Any, values: dict[str, Any]) -> Any:
    from marl_ros.recording.msgdefs import message_class

    field_types = msg.get_fields_and_field_types()
    for name, value in values.items():
        if isinstance(value, dict):
            _fill(getattr(msg, name), value)
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            # "sequence<std_msgs/MultiArrayDimension>" -> std_msgs/msg/MultiArrayDimension
            package, item = field_types[name].split("<", 1)[1].rstrip(">").split("/")
            item_class = message_class(f"{package}/msg/{item}")
            setattr(msg, name, [_fill(item_class(), v) for v in value])
        else:
            setattr(msg, name, value)
    return msg


def pattern_message(type_name: str, k: int) -> Any:
    """Message `k` of `type_name` as a ROS message object."""
    from marl_ros.recording.msgdefs import message_class

    return _fill(message_class(type_name)(), pattern_values(type_name, k))


def main(argv: list[str] | None = None) -> int:
    """Publish the pattern messages on the given topics (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--topic", action="append", required=True, metavar="NAME:TYPE",
                        help="a topic and its type; repeat for several (published in turn)")
    parser.add_argument("--count", type=int, default=100, help="messages per topic")
    parser.add_argument("--rate", type=float, default=100.0,
                        help="messages per second per topic (0: as fast as possible)")
    parser.add_argument("--wait-subscribers", type=int, default=0, metavar="N",
                        help="first wait until every topic has N matched subscriptions")
    parser.add_argument("--best-effort", action="store_true")
    parser.add_argument("--transient-local", action="store_true")
    parser.add_argument("--depth", type=int, default=1000)
    parser.add_argument("--linger", action="store_true",
                        help="stay alive after publishing until SIGINT")
    parser.add_argument("--node-name", default="pattern_publisher")
    args = parser.parse_args(argv)

    import rclpy
    from rclpy.duration import Duration
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.serialization import serialize_message

    from marl_ros.recording.msgdefs import message_class

    rclpy.init()
    node = rclpy.create_node(args.node_name)
    qos = QoSProfile(
        depth=args.depth,
        reliability=ReliabilityPolicy.BEST_EFFORT if args.best_effort
        else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if args.transient_local
        else DurabilityPolicy.VOLATILE,
    )
    try:
        topics = []
        for spec in args.topic:
            name, _, type_name = spec.partition(":")
            pattern_values(type_name, 0)  # refuses unsupported types before publishing anything
            topics.append((node.create_publisher(message_class(type_name), name, qos), type_name))
        if args.wait_subscribers:
            while rclpy.ok() and any(p.get_subscription_count() < args.wait_subscribers
                                     for p, _ in topics):
                rclpy.spin_once(node, timeout_sec=0.02)
        # Serialize ahead so the publishing loop measures the middleware, not Python objects.
        payloads = [[serialize_message(pattern_message(t, k)) for t in (t for _, t in topics)]
                    for k in range(args.count)]
        period = 1.0 / args.rate if args.rate > 0 else 0.0
        start = time.perf_counter()
        for k in range(args.count):
            for (publisher, _), data in zip(topics, payloads[k], strict=True):
                publisher.publish(data)
            if period:
                target = start + (k + 1) * period
                while (remaining := target - time.perf_counter()) > 0:
                    if remaining > 0.002:
                        time.sleep(remaining - 0.001)
        elapsed = time.perf_counter() - start
        for publisher, _ in topics:
            if not args.best_effort:
                publisher.wait_for_all_acked(Duration(seconds=10))
        print(f"published {args.count} messages per topic on {len(topics)} topics "
              f"in {elapsed:.3f} s", flush=True)
        while args.linger and rclpy.ok():
            rclpy.spin_once(node, timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
