"""What the `marl-ros` sub-commands that read a recording share: the sub-parser with its FILE
arguments (one file or folder, or the parts of a split recording, which `open_recording`
takes as a list)."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

RECORDING_HELP = ("an .mcap file, a rosbag2 bag folder, or a split recording: its parts in "
                  "order (run.mcap run_1.mcap ...) or their folder")


def recording_command(
    subparsers: Any, name: str, summary: str, description: str,
    func: Callable[[argparse.Namespace], int],
) -> argparse.ArgumentParser:
    """Register `marl-ros NAME FILE` running `func(args)`; returns the parser for its options."""
    parser = subparsers.add_parser(name, help=summary, description=description)
    parser.add_argument("file", nargs="+", metavar="FILE", help=RECORDING_HELP)
    parser.set_defaults(func=func)
    return parser
