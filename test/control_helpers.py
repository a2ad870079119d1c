"""Helpers of the runtime-control tests: service calls and parameter requests from the probe
node (rclpy's own clients), a /diagnostics listener, and a relay that links a real sim to a
learner in another namespace, so that a test can act between two given steps."""

from __future__ import annotations

from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import SetBool, Trigger

from marl_ros.ros import messages, topics
from marl_ros.ros.diagnostics import DIAGNOSTICS, DIAGNOSTICS_QOS

TIMEOUT = 30.0


def call(probe: Any, name: str, data: bool | None = None) -> Any:
    """Call the Trigger service `name` (or the SetBool one with `data`) and return the
    response."""
    srv_type, request = (Trigger, Trigger.Request()) if data is None else (
        SetBool, SetBool.Request(data=data))
    client = probe.node.create_client(srv_type, name)
    try:
        probe.wait_for(client.service_is_ready, TIMEOUT, f"the service {name}")
        future = client.call_async(request)
        probe.wait_for(future.done, TIMEOUT, f"the answer of {name}")
        return future.result()
    finally:
        probe.node.destroy_client(client)


class Params:
    """The parameters of the remote node `node_name`, through rclpy's AsyncParameterClient."""

    def __init__(self, probe: Any, node_name: str) -> None:
        self.probe = probe
        self.client = AsyncParameterClient(probe.node, node_name)
        probe.wait_for(self.client.services_are_ready, TIMEOUT,
                       f"the parameter services of {node_name}")

    def _result(self, future: Any, what: str) -> Any:
        self.probe.wait_for(future.done, TIMEOUT, what)
        return future.result()

    def set(self, name: str, value: Any) -> Any:
        """`ros2 param set`: the SetParametersResult (successful, reason)."""
        response = self._result(self.client.set_parameters([Parameter(name, value=value)]),
                                f"setting {name}")
        return response.results[0]

    def get(self, name: str) -> Any:
        """`ros2 param get`: the value."""
        response = self._result(self.client.get_parameters([name]), f"getting {name}")
        return Parameter.from_parameter_msg(
            _named(name, response.values[0])).value

    def describe(self, name: str) -> Any:
        """`ros2 param describe`: the ParameterDescriptor."""
        return self._result(self.client.describe_parameters([name]),
                            f"describing {name}").descriptors[0]


def _named(name: str, value: Any) -> Any:
    from rcl_interfaces.msg import Parameter as ParameterMsg

    return ParameterMsg(name=name, value=value)


class Diagnostics:
    """The latest /diagnostics status of each node, by its fully qualified name."""

    def __init__(self, probe: Any) -> None:
        self.latest: dict[str, Any] = {}
        probe.node.create_subscription(DiagnosticArray, DIAGNOSTICS, self._on_array,
                                       DIAGNOSTICS_QOS)

    def _on_array(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            self.latest[status.name] = status

    def values(self, name: str) -> dict[str, str]:
        """The key/value pairs of node `name`'s latest status."""
        return {kv.key: kv.value for kv in self.latest[name].values}


class Relay:
    """Forwards the observations and sim_info of a real sim in `sim_ns` to `learner_ns` and the
    learner's commands back, as a network link would. `pause_at(n)` holds the n-th distinct
    observation (counting from 1) until `resume()`: between the two the learner has acted on
    the ones before and waits, so what the test does meanwhile happens at that step boundary.
    `exchanges` records (observation, command) pairs by observation ids."""

    def __init__(self, probe: Any, sim_ns: str, learner_ns: str) -> None:
        node = probe.node
        self.obs_pub = node.create_publisher(Float64MultiArray, f"{learner_ns}/observation",
                                             topics.STEP_QOS)
        self.info_pub = node.create_publisher(String, f"{learner_ns}/sim_info",
                                              topics.LATCHED_QOS)
        self.cmd_pub = node.create_publisher(Float64MultiArray, f"{sim_ns}/command",
                                             topics.STEP_QOS)
        node.create_subscription(Float64MultiArray, f"{sim_ns}/observation", self._on_obs,
                                 topics.STEP_QOS, raw=True)
        node.create_subscription(Float64MultiArray, f"{learner_ns}/command", self._on_cmd,
                                 topics.STEP_QOS, raw=True)
        node.create_subscription(String, f"{sim_ns}/sim_info", self.info_pub.publish,
                                 topics.INFO_READER_QOS)
        self.count = 0
        self.spec: messages.ObservationSpec | None = None
        self.seen: dict[tuple[int, int, int], Any] = {}
        self.exchanges: dict[tuple[int, int, int], tuple[Any, Any]] = {}
        self.hold_at: int | None = None
        self.held: bytes | None = None

    def _on_obs(self, raw: bytes) -> None:
        obs = messages.decode_observation(raw)
        self.spec = obs.spec
        key = obs.key
        if key not in self.seen:
            self.seen[key] = obs
            self.count += 1
            if self.count == self.hold_at:
                self.held = raw
        if self.held is not None:
            return  # paused: the sim re-sends it, the held copy goes on at resume()
        self.obs_pub.publish(raw)

    def _on_cmd(self, raw: bytes) -> None:
        cmd = messages.decode_command(raw, self.spec.sub_action_names,
                                      self.spec.sub_action_sizes)
        key = cmd.key
        if key in self.seen:
            self.exchanges.setdefault(key, (self.seen[key], cmd))
        self.cmd_pub.publish(raw)

    def pause_at(self, count: int) -> None:
        """Hold the `count`-th distinct observation when it comes."""
        self.hold_at = count

    def resume(self) -> None:
        """Forward the held observation and go on."""
        held, self.held, self.hold_at = self.held, None, None
        self.obs_pub.publish(held)
