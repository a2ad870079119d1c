"""`/diagnostics` (diagnostic_msgs/DiagnosticArray) from the learner and every sim, as
`diagnostic_updater` does it for C++ and Python nodes: one DiagnosticStatus per node, once per
second, named after the node's fully qualified name, its level OK, WARN or ERROR, a one-line
message and key/value pairs (msg_docs/diagnostics.md lists them). `rqt_robot_monitor`, the
diagnostic aggregator and `ros2 topic echo /diagnostics` read them.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

#: the standard topic (absolute: every node publishes to the one aggregator topic)
DIAGNOSTICS = "/diagnostics"
DIAGNOSTICS_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE,
                             history=HistoryPolicy.KEEP_LAST, depth=10)
PERIOD = 1.0  # s between two statuses (diagnostic_updater's default)
HARDWARE_ID = "marl_ros"

OK = DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR

#: what a node reports: (level, message, key/value pairs)
Report = tuple[bytes, str, Mapping[str, Any]]


def shown(value: Any) -> str:
    """A value as a diagnostics string (floats with 6 significant digits)."""
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def status_array(node: Node, level: bytes, message: str,
                 values: Mapping[str, Any]) -> DiagnosticArray:
    """One DiagnosticArray holding the one status of `node`."""
    status = DiagnosticStatus(level=level, name=node.get_fully_qualified_name(),
                              message=message, hardware_id=HARDWARE_ID,
                              values=[KeyValue(key=k, value=shown(v)) for k, v in
                                      values.items()])
    array = DiagnosticArray(status=[status])
    array.header.stamp = node.get_clock().now().to_msg()
    return array


class DiagnosticsPublisher:
    """Publishes `report()` of `node` on /diagnostics every PERIOD seconds (and on `publish`)."""

    def __init__(self, node: Node, report: Callable[[], Report]) -> None:
        self.node = node
        self.report = report
        self.publisher = node.create_publisher(DiagnosticArray, DIAGNOSTICS, DIAGNOSTICS_QOS)
        self.timer = node.create_timer(PERIOD, self.publish)

    def publish(self) -> None:
        """One status now."""
        self.publisher.publish(status_array(self.node, *self.report()))


class RateMeter:
    """Events per second between two calls of `rate` (0 at the first)."""

    def __init__(self, count: int = 0) -> None:
        self.count = count
        self.at = time.monotonic()

    def rate(self, count: int) -> float:
        """The rate of `count` (a running total) since the previous call."""
        now = time.monotonic()
        dt = now - self.at
        value = (count - self.count) / dt if dt > 0 else 0.0
        self.count, self.at = count, now
        return value
