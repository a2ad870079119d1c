"""`marl-ros`: the command line. Each sub-command lives in the module that owns its concept and
exposes `add_parser(subparsers)`, which registers the sub-command and sets `func(args) -> int`."""

from __future__ import annotations

import argparse
import importlib
import sys

# Module that owns each sub-command, in the order `marl-ros --help` lists them.
COMMAND_MODULES: tuple[str, ...] = (
    "marl_ros.demo",
    "marl_ros.experiment",
    "marl_ros.reproduce",
    "marl_ros.recording.recorder",
    "marl_ros.recording.replay",
    "marl_ros.recording.inspection",
    "marl_ros.recording.offline",
    "marl_ros.recording.plot",
    "marl_ros.launch",
    "marl_ros.topic_tool",
)


class UserError(Exception):
    """An error caused by the user's input: printed as one clear line, exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="marl-ros",
        description="Multi-action RL with learned sub-action relationships, as a ROS 2 service.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_name in COMMAND_MODULES:
        importlib.import_module(module_name).add_parser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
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
    # `python -m marl_ros.cli` runs this file as `__main__`; the sub-commands raise
    # `marl_ros.cli.UserError`, so dispatch through the imported module, not this copy.
    from marl_ros.cli import main as package_main

    sys.exit(package_main())
