"""Plumbing every node of the package shares: declared parameters with descriptors (and a
refusal naming the parameter and its range), the executor, and `run_node`, the body of every
executable's `main()` (init, spin, clean shutdown on SIGINT/SIGTERM, exit status).

Parameters are described by `marl_ros.core.params.ParamSpec` (type, default, range, meaning), as the
domains and the learners describe theirs; `NodeParam` is that for the nodes' own knobs.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.task import Future

from marl_ros.core.params import ParamSpec

_INT64_MAX = 2**63 - 1


class ParameterError(ValueError):
    """A parameter value the node refuses to start with (the message names it and its range)."""


# A node's own parameter is described like the domains' and the learners' (`ParamSpec`).
NodeParam = ParamSpec


_ROS_TYPES = {
    bool: ParameterType.PARAMETER_BOOL,
    int: ParameterType.PARAMETER_INTEGER,
    float: ParameterType.PARAMETER_DOUBLE,
    str: ParameterType.PARAMETER_STRING,
    list: ParameterType.PARAMETER_STRING_ARRAY,
}
_TYPE_WORDS = {bool: "a bool", int: "an integer", float: "a double (write 2.0, not 2)",
               str: "a string", list: "a string array"}


def descriptor(spec: Any) -> ParameterDescriptor:
    """The ROS parameter descriptor of a parameter spec: type, description, allowed range."""
    kind = spec.kind
    desc = ParameterDescriptor(
        name=spec.name, type=_ROS_TYPES[kind], description=spec.description,
        additional_constraints=spec.range_text(), read_only=True,
    )
    low, high = getattr(spec, "low", None), getattr(spec, "high", None)
    if kind is float and (low is not None or high is not None):
        desc.floating_point_range = [FloatingPointRange(
            from_value=-math.inf if low is None else float(low),
            to_value=math.inf if high is None else float(high), step=0.0)]
    if kind is int and (low is not None or high is not None):
        desc.integer_range = [IntegerRange(
            from_value=-_INT64_MAX if low is None else int(low),
            to_value=_INT64_MAX if high is None else int(high), step=1)]
    return desc


def declare(node: Node, specs: Iterable[Any], prefix: str = "") -> dict[str, Any]:
    """Declare every parameter of `specs` on `node` (names prefixed by `prefix`) and return
    their validated values by (unprefixed) name. ParameterError names the first bad one."""
    values = {}
    overrides = getattr(node, "_parameter_overrides", {})
    for spec in specs:
        name = prefix + spec.name
        default = spec.default
        if spec.kind is float and default is not None:
            default = float(default)
        given = overrides.get(name)
        given_text = "" if given is None else f", got {given.value!r}"
        try:
            node.declare_parameter(name, default, descriptor(spec))
        except rclpy.exceptions.InvalidParameterTypeException:
            allowed = spec.range_text()
            detail = "" if allowed in ("a string", "a list of strings") else f": {allowed}"
            raise ParameterError(
                f"parameter '{name}' must be {_TYPE_WORDS[spec.kind]}{detail}{given_text}"
            ) from None
        except rclpy.exceptions.InvalidParameterValueException:
            raise ParameterError(
                f"parameter '{name}' must be {spec.range_text()}{given_text}") from None
        value = node.get_parameter(name).value
        try:
            values[spec.name] = spec.validate(value)
        except ValueError:
            raise ParameterError(
                f"parameter '{name}' must be {spec.range_text()}, got {value!r}") from None
    return values


# ----- spinning ----------------------------------------------------------------------------------


def make_executor() -> Any:
    """rclpy's EventsExecutor where available (several times faster per message in these
    loops, see bench/ros_loop.py), else the SingleThreadedExecutor."""
    try:
        from rclpy.experimental import EventsExecutor
    except ImportError:
        from rclpy.executors import SingleThreadedExecutor

        return SingleThreadedExecutor()
    return EventsExecutor()


def spin_until(executor: Any, done: Callable[[], bool], timeout: float | None = None) -> bool:
    """Spin until `done()` is true, the context shuts down or `timeout` passes; True if
    `done()` became true. Spins in bounded slices: the EventsExecutor of the Jazzy wheels does
    not return from an unbounded spin, and the slices let signal handlers' flags be seen."""
    import time

    deadline = None if timeout is None else time.monotonic() + timeout
    never = Future()
    try:
        while rclpy.ok() and not done():
            slice_s = 0.1 if deadline is None else max(0.0, min(0.1, deadline - time.monotonic()))
            executor.spin_until_future_complete(never, timeout_sec=slice_s)
            if deadline is not None and time.monotonic() >= deadline:
                break
    except ExternalShutdownException:
        pass
    return done()


class ManagedNode(Node):
    """A Node that says when it is finished and what to do before shutdown.

    `stop(reason)` ends the spin (the node's own end, or SIGINT/SIGTERM through `run_node`);
    `finish()` runs afterwards with the context still up, so final messages, logs and files
    are written."""

    def __init__(self, name: str, **kwargs: Any) -> None:
        super().__init__(name, **kwargs)
        self.stop_reason: str | None = None
        self.exit_code = 0  # what the executable returns after a normal stop

    def stop(self, reason: str) -> None:
        if self.stop_reason is None:
            self.stop_reason = reason

    def finish(self) -> None:
        """Called once after spinning stopped."""


def run_node(factory: Callable[[], ManagedNode], args: Sequence[str] | None = None,
             prog: str = "node") -> int:
    """Init rclpy with `args` (None: sys.argv), build the node, spin until it stops or a
    SIGINT/SIGTERM arrives, call `finish`, shut down. Exit status: the node's `exit_code` (0
    unless it failed), or 2 when the node refused its parameters (the message names the
    parameter and its range). A second signal during `finish` interrupts it."""
    import signal

    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node: ManagedNode | None = None

    def on_signal(signum: int, _frame: Any) -> None:
        if node is None or node.stop_reason is not None:
            raise KeyboardInterrupt
        node.stop(signal.Signals(signum).name)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            node = factory()
        except ParameterError as err:
            print(f"{prog}: error: {err}", file=sys.stderr, flush=True)
            return 2
        executor = make_executor()
        executor.add_node(node)
        spin_until(executor, lambda: node.stop_reason is not None)
        node.finish()
        return node.exit_code
    except KeyboardInterrupt:
        return 130 if node is None or node.stop_reason is None else 0
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


def non_ros_args(argv: Sequence[str] | None = None) -> list[str]:
    """The command line without the ROS arguments (and without the program name)."""
    from rclpy.utilities import remove_ros_args

    return remove_ros_args(list(sys.argv if argv is None else argv))[1:]
