"""`marl-ros`: the command line. Each sub-command lives in the module that owns its concept and
exposes `add_parser(subparsers)`, which registers the sub-command and sets `func(args) -> int`."""

from __future__ import annotations

import argparse
import importlib
import sys

from marl_ros.errors import UserError

# Module that owns each sub-command, in the order `marl-ros --help` lists them.
COMMAND_MODULES: tuple[str, ...] = (
    "marl_ros.experiments.demo",
    "marl_ros.experiments.experiment",
    "marl_ros.experiments.reproduce.command",
    "marl_ros.experiments.tuning",
    "marl_ros.experiments.compile_command",
    "marl_ros.recording.record_command",
    "marl_ros.recording.replay",
    "marl_ros.recording.inspection",
    "marl_ros.recording.offline",
    "marl_ros.recording.plot",
    "marl_ros.ros.launch",
    "marl_ros.ros.topic_tool",
)


def build_parser() -> argparse.ArgumentParser:
    """The `marl-ros` parser with every sub-command of COMMAND_MODULES registered."""
    parser = argparse.ArgumentParser(
        prog="marl-ros",
        description="Multi-action RL with learned sub-action relationships, as a ROS 2 service.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_name in COMMAND_MODULES:
        importlib.import_module(module_name).add_parser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one sub-command; a UserError is one line on stderr and exit status 2."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as err:
        print(f"marl-ros {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # Output piped into `head` or similar that stopped reading: not an error of ours.
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
