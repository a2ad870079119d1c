"""`marl-ros record` and the recorder's command-line options, apart from the recorder node
(`marl_ros.recording.recorder`, which subclasses an rclpy node): the `marl-ros` parser is built
for `marl-ros --help` too, which should not import rclpy. The node is imported when it runs."""

from __future__ import annotations

import argparse
from typing import Any

from marl_ros.core.params import ParamSpec


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The recorder's options (each also a ROS parameter) on `parser`."""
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


def parameter_overrides(args: argparse.Namespace, specs: tuple[ParamSpec, ...]) -> list[Any]:
    """ROS parameters for the options given on the command line (the others keep the
    parameters' values from --ros-args or their defaults)."""
    from rclpy.parameter import Parameter

    out = []
    for spec in specs:
        value = getattr(args, spec.name, None)
        if value is None:
            continue
        if spec.kind is list:
            out.append(Parameter(spec.name, Parameter.Type.STRING_ARRAY, list(value)))
        else:
            out.append(Parameter(spec.name, value=spec.kind(value)))
    return out


def _record(args: argparse.Namespace) -> int:
    from marl_ros.recording.recorder import run

    return run(args, None)


def add_parser(subparsers: Any) -> None:
    """`marl-ros record`: the recorder, in this process."""
    parser = subparsers.add_parser(
        "record", help="record topics to MCAP (the `recorder` executable)",
        description="Record ROS 2 topics (raw CDR) to MCAP, like `ros2 bag record -s mcap`.",
    )
    add_arguments(parser)
    parser.set_defaults(func=_record)
