"""Plumbing every node of the package shares: declared parameters with descriptors (and a
refusal naming the parameter and its range), the executor, and `run_node`, the body of every
executable's `main()` (init, spin, clean shutdown on SIGINT/SIGTERM, exit status).

`run_node` also keeps the command line honest: `--help` lists the node's parameters (type,
range, default, meaning) without starting it; a ROS argument rcl cannot parse (`-p noise=0.2`,
`--params-file /missing.yaml`, `--ros-args --help`) is one line on stderr and exit status 2; a
parameter given with `-p` or `--params-file` that the node does not declare gets a warning
naming the closest declared one.

Parameters are described by `marl_ros.core.params.ParamSpec` (type, default, range, meaning), as the
domains and the learners describe theirs; `NodeParam` is that for the nodes' own knobs.
"""

from __future__ import annotations

import difflib
import math
import os
import re
import sys
import tempfile
import textwrap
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


class RosArgumentError(ParameterError):
    """A ROS command-line argument that rcl cannot parse (the message says which and why)."""


# A node's own parameter is described like the domains' and the learners' (`ParamSpec`).
NodeParam = ParamSpec


_ROS_TYPES = {
    bool: ParameterType.PARAMETER_BOOL,
    int: ParameterType.PARAMETER_INTEGER,
    float: ParameterType.PARAMETER_DOUBLE,
    str: ParameterType.PARAMETER_STRING,
    list: ParameterType.PARAMETER_STRING_ARRAY,
}
_TYPE_WORDS = {bool: "a bool", int: "an integer", float: "a double", str: "a string",
               list: "a string array"}
ROS_TYPE_NAMES = {bool: "bool", int: "integer", float: "double", str: "string",
                   list: "string array"}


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


def declare(node: Node, specs: Iterable[Any], prefix: str = "",
            describe: Callable[[Any], ParameterDescriptor] = descriptor) -> dict[str, Any]:
    """Declare every parameter of `specs` on `node` (names prefixed by `prefix`; descriptors
    from `describe`, by default read-only ones) and return their validated values by
    (unprefixed) name. ParameterError names the first bad one."""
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
            node.declare_parameter(name, default, describe(spec))
        except rclpy.exceptions.InvalidParameterTypeException:
            raise ParameterError(wrong_type(spec, given, name)) from None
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


def wrong_type(spec: Any, given: Any, name: str | None = None) -> str:
    """The refusal of a value of the wrong ROS type for parameter `spec` (`given`: the
    rclpy Parameter given, or None), as at start and for `ros2 param set`: e.g. "parameter
    'epsilon' must be a double (write 1.0, not 1): a number in [0, 1], got 1"."""
    name = spec.name if name is None else name
    value = None if given is None else given.value
    allowed = spec.range_text()
    detail = "" if allowed in ("a string", "a list of strings") else f": {allowed}"
    given_text = "" if given is None else f", got {value!r}"
    return (f"parameter '{name}' must be {_TYPE_WORDS[spec.kind]}"
            f"{_retype_hint(spec.kind, value)}{detail}{given_text}")


def _retype_hint(kind: type, value: Any) -> str:
    """' (write 1.0, not 1)' when `value` is the right number written as the wrong ROS type
    (rcl types `1` as an integer, so a double parameter refuses it), else ''."""
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        return f" (write {float(value)!r}, not {value})"
    if kind is int and isinstance(value, float) and value.is_integer():
        return f" (write {int(value)}, not {value!r})"
    return ""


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
        self.outputs_complete = False  # `finish` logged its summary: all is written

    def stop(self, reason: str) -> None:
        """End the spin (the first reason given is kept)."""
        if self.stop_reason is None:
            self.stop_reason = reason

    def finish(self) -> None:
        """Called once after spinning stopped."""

    def log_summary(self, text: str, severity: str = "info") -> None:
        """`finish`'s last line. Everything is written once it shows, so from here on a second
        signal is ignored (`run_node`): marked before the line is logged, as whoever reads the
        log may signal as soon as it appears."""
        self.outputs_complete = True
        getattr(self.get_logger(), severity)(text)


HelpSections = Sequence[tuple[str, Sequence[ParamSpec]]]


def run_node(factory: Callable[[], ManagedNode], args: Sequence[str] | None = None,
             prog: str = "node",
             help_text: Callable[[], tuple[str, HelpSections]] | None = None) -> int:
    """Init rclpy with `args` (None: sys.argv), build the node, spin until it stops or a
    SIGINT/SIGTERM arrives, call `finish`, shut down. Exit status: the node's `exit_code` (0
    unless it failed), or 2 when the node refused its parameters or rcl its ROS arguments (one
    line naming the problem). A signal while the node is being built stops it as soon as it
    is built (its `finish` runs). `-h`/`--help` before `--ros-args` prints the node's parameters
    (`help_text()`: a description and the parameter sections; default: this package's node
    `prog`) and returns 0 without starting anything. A second signal before `finish` is done
    interrupts it (exit status 130: its outputs may be incomplete); one after it, or once
    `finish` logged its summary line (`log_summary`), is ignored while the node and the
    process end (a Ctrl-C pressed twice)."""
    import signal

    argv = list(sys.argv if args is None else args)
    if {"-h", "--help"} & set(non_ros_args(argv)):
        description, sections = (help_text or (lambda: package_node_help(prog)))()
        print(node_help(prog, description, sections))
        return 0
    node: ManagedNode | None = None
    early: list[str] = []  # a signal that came while the node was being built
    finished = False  # `finish` is done: only the shutdown is left

    def on_signal(signum: int, _frame: Any) -> None:
        name = signal.Signals(signum).name
        if finished or (node is not None and node.outputs_complete):
            return  # the process is ending anyway; a KeyboardInterrupt now would kill it (-2)
        if (node is None and early) or (node is not None and node.stop_reason is not None):
            raise KeyboardInterrupt
        if node is None:
            early.append(name)  # stop once built: construction is short, and finish runs
        else:
            node.stop(name)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            init_ros(argv)
            node = factory()
        except (ParameterError, rclpy.exceptions.NameValidationException) as err:
            print(f"{prog}: error: {err}", file=sys.stderr, flush=True)
            # the half-built node destroyed now, before the shutdown, as a built one is: left
            # to the interpreter's exit, a refusing sim once hung there (a CI run)
            half_built = _half_built_node(err)
            if half_built is not None:
                half_built.destroy_node()
            return 2
        if early:
            node.stop(early[0])
        warn_unknown_parameters(node, prog)
        executor = make_executor()
        executor.add_node(node)
        spin_until(executor, lambda: node.stop_reason is not None)
        node.finish()
        finished = True
        return node.exit_code
    except KeyboardInterrupt:  # a second signal: the node's spin or its finish was cut short
        finished = True
        return 130
    finally:
        finished = True
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        # Only now, and not Python's defaults: in an executable the interpreter's exit comes
        # next (threads, Fast DDS, modules), and a late Ctrl-C there would kill it (-2) or
        # abort it in a destructor (-6).
        defaults = (signal.default_int_handler, signal.SIG_DFL)
        for sig, handler in previous.items():
            signal.signal(sig, signal.SIG_IGN if handler in defaults else handler)


def _half_built_node(err: BaseException) -> ManagedNode | None:
    """The node whose construction raised `err` (the `self` of a frame of its traceback), once
    rclpy's Node was built (ManagedNode's own attributes are set right after it)."""
    frame = err.__traceback__
    while frame is not None:
        candidate = frame.tb_frame.f_locals.get("self")
        if isinstance(candidate, ManagedNode) and hasattr(candidate, "stop_reason"):
            return candidate
        frame = frame.tb_next
    return None


def non_ros_args(argv: Sequence[str] | None = None) -> list[str]:
    """The command line without the ROS arguments (and without the program name): what is
    not between a `--ros-args` and the next `--` (or the end). Unlike rclpy's
    `remove_ros_args` it does not parse the ROS arguments, so it never raises; `init_ros`
    reports a bad one."""
    rest, in_ros_args = [], False
    for token in list(sys.argv if argv is None else argv)[1:]:
        if token == "--ros-args":
            in_ros_args = True
        elif in_ros_args and token == "--":
            in_ros_args = False
        elif not in_ros_args:
            rest.append(token)
    return rest


# ----- the command line: ROS argument errors, unknown parameters, --help ------------------------


def init_ros(argv: Sequence[str] | None = None) -> None:
    """`rclpy.init(argv)` (None: sys.argv; no signal handlers: the caller installs its
    own). An argument rcl
    cannot parse raises RosArgumentError with one line saying which and how to write it;
    what rcl prints to stderr about it meanwhile is dropped (it would repeat the error)."""
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
    from rclpy.signals import SignalHandlerOptions

    failure: Exception | None = None
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)  # rcl logs to the C stderr; hold it until we know
        try:
            rclpy.init(args=list(sys.argv if argv is None else argv),
                       signal_handler_options=SignalHandlerOptions.NO)
        except (_rclpy.RCLError, _rclpy.UnknownROSArgsError) as err:
            failure = err
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        if failure is None:
            held.seek(0)
            os.write(2, held.read())
    if failure is not None:
        raise RosArgumentError(ros_argument_problem(failure))


def ros_argument_problem(err: Exception) -> str:
    """rcl's message about a command-line argument as one line for people: without its C
    source locations, with how to write the argument where that is the problem."""
    text = re.sub(r"^(failed to initialize rcl|Failed to parse ROS arguments): ", "", str(err))
    text = re.sub(r",? at [^,]*?\.c:\d+", "", text)
    text = " ".join(text.split()).rstrip(". ")
    if type(err).__name__ == "UnknownROSArgsError":
        names = re.findall(r"'([^']*)'", text) or [text]
        hint = " (-h/--help goes before --ros-args)" if {"-h", "--help"} & set(names) else ""
        return f"unknown ROS argument {', '.join(names)} after --ros-args{hint}"
    found = re.match(r"Couldn't parse params file: '--params-file (.*)'\. Error: (.*)", text)
    if found:
        path, why = found.groups()
        if not os.path.isfile(path):
            return f"parameter file '{path}' (--params-file) does not exist"
        return f"cannot read parameter file '{path}' (--params-file): {why}"
    found = re.match(r"Couldn't parse (parameter override|remap) rule: '(.*?)'", text)
    if found:
        kind, rule = found.groups()
        form = "-p NAME:=VALUE, e.g. -p noise:=0.2" if kind == "parameter override" else \
            "-r FROM:=TO, e.g. -r __ns:=/sim0"
        return f"cannot parse the {kind} rule '{rule}' after --ros-args (write {form})"
    return f"cannot parse the ROS arguments: {text}"


def warn_unknown_parameters(node: Node, prog: str) -> list[str]:
    """Warn once for each parameter given to `node` (with -p or --params-file) that it does
    not declare, naming the closest declared name; returns the names warned about. They
    would otherwise be ignored without a word (a typo keeps the default)."""
    declared = sorted(node._parameters)
    given = getattr(node, "_parameter_overrides", {})
    unknown = [name for name in sorted(given) if name not in node._parameters
               and not name.startswith("qos_overrides.")]
    for name in unknown:
        close = difflib.get_close_matches(name, declared, n=1)
        advice = f"did you mean '{close[0]}'?" if close else f"`{prog} --help` lists them"
        node.get_logger().warning(
            f"parameter '{name}' is not a parameter of this node and is ignored; {advice}")
    return unknown


def node_help(prog: str, description: str, sections: HelpSections) -> str:
    """What `PROG --help` prints: usage, what the node does, and its parameters."""
    usage = (f"usage: {prog} [-h] [--ros-args [-p NAME:=VALUE ...] [--params-file FILE] "
             f"[-r __ns:=/NAMESPACE] ...]")
    return "\n".join([usage, "", *textwrap.wrap(description, 96), "", parameter_list(sections)])


def parameter_list(sections: HelpSections) -> str:
    """Every parameter of `sections` (title, specs) with its ROS type, allowed range, default
    and meaning, as `--help` lists them."""
    lines = ["Parameters (set with -p NAME:=VALUE or a --params-file; a double needs a '.', "
             "e.g. 1.0):"]
    for title, specs in sections:
        lines += ["", f"{title}:"]
        for spec in specs:
            lines.append(f"  {spec.name}  {_spec_summary(spec)}")
            lines += textwrap.wrap(spec.description, 96, initial_indent=" " * 6,
                                   subsequent_indent=" " * 6, break_on_hyphens=False)
    return "\n".join(lines)


def _spec_summary(spec: ParamSpec) -> str:
    """'(double, a number in [0, 1], default 0.1)': type, range where it says more than the
    type, default as it is written after `-p NAME:=`."""
    words = [ROS_TYPE_NAMES[spec.kind]]
    allowed = spec.range_text()
    if allowed not in ("true or false", "a string", "a list of strings"):
        words.append(allowed)
    default = spec.default
    if spec.kind is float and default is not None:
        default = float(default)
    if spec.kind is bool:
        shown = str(default).lower()
    elif spec.kind is str:
        shown = repr(default) if default == "" else str(default)
    else:
        shown = repr(default)
    words.append(f"default {shown}")
    return f"({', '.join(words)})"


def package_node_help(prog: str) -> tuple[str, HelpSections]:
    """The description and parameter sections of this package's node `prog` (a sim,
    `<domain>_sim`, or `learner`), from the specs the nodes declare."""
    if prog == "learner":
        from marl_ros.core.learners import ALGOS, learner_params
        from marl_ros.ros.learner_node import LEARNER_PARAMS

        per_algo = {algo: learner_params(algo) for algo in ALGOS}
        shared = [spec for spec in per_algo[ALGOS[0]]
                  if all(spec in specs for specs in per_algo.values())]
        sections: list[tuple[str, Sequence[ParamSpec]]] = [
            ("the learner node", LEARNER_PARAMS),
            ("hyper-parameters of every algo", shared)]
        sections += [(f"more hyper-parameters with algo:={algo}",
                      [spec for spec in specs if spec not in shared])
                     for algo, specs in per_algo.items()]
        return ("The learner node: observations of one or several sims in, commands out "
                "(one Agent per sim session); publishes Omega, sum|Omega|, learner_stats and "
                "finished episodes, and writes checkpoints."), sections
    from marl_ros.ros.sim_node import SIM_PARAMS
    from marl_ros.sims import DOMAINS

    domain = DOMAINS[prog.removesuffix("_sim")]
    return (f"The {domain.name} simulator node: {domain.description}. It publishes one "
            f"observation per step and steps on the learner's commands."), [
        (f"the {domain.name} domain", domain.PARAMETERS), ("the sim node", SIM_PARAMS)]
