"""`marl-ros inspect FILE`: what `ros2 bag info` prints, plus each topic's frequency, after
reading every chunk (CRC-checked) so that a damaged file is reported, not summarised.

`marl-ros inspect --repair FILE` rewrites an interrupted recording (a recorder killed, a disk
that filled up) into a complete file: every message of every complete chunk is kept, the summary,
indexes and rosbag2 metadata are rebuilt (and a bag folder's metadata.yaml). It writes to a
temporary file beside the target and renames it over the target (`-o PATH`: a new file PATH,
the original left alone), so a full disk, a file-size limit or a refused permission leaves
nothing behind and is one line, exit status 2.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

from marl_ros.errors import UserError
from marl_ros.recording.commands import recording_command
from marl_ros.recording.mcap_io import Recording, open_recording, repair

_INDENT = " " * 19


def format_size(size: float) -> str:
    """Like rosbag2: B, then KiB/MiB/GiB with one decimal."""
    units = ["B", "KiB", "MiB", "GiB", "TiB"]
    index = 0
    while size >= 1024 and index < len(units) - 1:
        size /= 1024
        index += 1
    return f"{size:.0f} {units[index]}" if index == 0 else f"{size:.1f} {units[index]}"


def format_time(ns: int) -> str:
    """`Jan 12 2024 10:20:30.123 (1705051230.123)`, local time, as `ros2 bag info` prints."""
    seconds, rest = divmod(ns, 1_000_000_000)
    millis = rest // 1_000_000
    local = time.localtime(seconds)
    return (time.strftime("%b %e %Y %H:%M:%S", local) + f".{millis:03d} "
            f"({seconds}.{millis:03d})")


def describe(recording: Recording, bounds: dict[str, tuple[int, int]] | None = None) -> str:
    """The `ros2 bag info` text of a recording; per-topic frequencies when `bounds` is given."""
    lines = [""]
    names = [str(f.relative_to(recording.bag_dir)) if recording.bag_dir else str(f)
             for f in recording.files]
    lines.append("Files:             " + names[0])
    lines += [_INDENT + name for name in names[1:]]
    duration = recording.duration_ns
    lines += [
        f"Bag size:          {format_size(recording.size_bytes)}",
        "Storage id:        mcap",
        f"ROS Distro:        {recording.distro or 'unknown'}",
        f"Duration:          {duration // 1_000_000_000}.{duration // 1_000_000 % 1000:03d}s",
        f"Start:             {format_time(recording.start_ns)}",
        f"End:               {format_time(recording.end_ns)}",
        f"Messages:          {recording.message_count}",
        f"Chunks:            {recording.chunk_count} (zstd; CRC-checked: "
        f"{'yes' if bounds is not None else 'no'})",
    ]
    topics = sorted(recording.topics.values(), key=lambda t: t.name)
    rows = []
    for topic in topics:
        row = (f"Topic: {topic.name} | Type: {topic.type} | Count: {topic.count} | "
               f"Serialization Format: {topic.serialization_format}")
        if bounds is not None:
            first, last = bounds.get(topic.name, (0, 0))
            hz = (topic.count - 1) / ((last - first) / 1e9) if topic.count > 1 and last > first \
                else 0.0
            row += f" | Frequency: {hz:.2f} Hz"
        rows.append(row)
    lines.append("Topic information: " + (rows[0] if rows else ""))
    lines += [_INDENT + row for row in rows[1:]]
    if recording.run_ids:  # not in `ros2 bag info`: the run the recorder was told it records
        lines.append("Run id:            " + ", ".join(str(r) for r in recording.run_ids)
                     + " (noted by the recorder)")
    if recording.lost:  # not in `ros2 bag info`: the recorder could not keep up
        lost = [f"{topic}: {'unknown' if n < 0 else n}" for topic, n in
                sorted(recording.lost.items())]
        lines.append("LOST on the way:   " + lost[0] + " (the recorder fell behind)")
        lines += [_INDENT + row for row in lost[1:]]
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    """`marl-ros inspect`: print the summary of a recording, or repair it."""
    if args.output and not args.repair:
        raise UserError("-o/--output goes with --repair (where the repaired copy is written)")
    if args.repair:
        for report in repair(args.file, args.output):
            if report.already_complete:
                print(f"{report.path} is complete: nothing to repair"
                      f"{'; nothing written' if args.output else ''}")
                continue
            note = f" ({report.stopped_because})" if report.stopped_because else ""
            print(f"repaired {report.path}: kept {report.messages} messages on {report.topics} "
                  f"topics, dropped {report.bytes_dropped} bytes{note}")
        return 0
    recording = open_recording(args.file)
    bounds = None if args.quick else recording.verify()
    print(describe(recording, bounds), end="")
    return 0


def add_parser(subparsers: Any) -> None:
    """Register `marl-ros inspect`."""
    parser = recording_command(
        subparsers, "inspect", "summarise a recording like `ros2 bag info`, or --repair it",
        "Print what `ros2 bag info` prints for an MCAP recording (file or bag folder), with "
        "each topic's frequency; --repair rewrites an interrupted recording into a complete "
        "one.", run)
    parser.add_argument("--repair", action="store_true",
                        help="rewrite a truncated or damaged file into a complete one (in place, "
                        "through a temporary file beside it; nothing is left behind on failure)")
    parser.add_argument("-o", "--output", metavar="PATH",
                        help="with --repair: write the repaired copy to PATH (a new file) and "
                        "leave the original as it is")
    parser.add_argument("--quick", action="store_true",
                        help="summary only: do not read and check every chunk")
