"""MCAP recordings in the `ros2` profile: the writer the recorder uses, a reader that turns every
kind of bad file into one clear error, rosbag2 bag folders, and repair of interrupted files.

File layout (what rosbag2's MCAP storage plugin writes, so `ros2 bag info/play`, Foxglove and the
`mcap` Python readers all accept it):

- header profile `ros2`; one schema per message type, encoding `ros2msg`, the complete definition
  text (see `msgdefs`); one channel per topic, message encoding `cdr`, channel metadata
  `offered_qos_profiles` (YAML string) and `topic_type_hash`;
- messages carry the CDR bytes exactly as received, log_time = receive time, publish_time =
  the publisher's source timestamp;
- chunked and zstd-compressed, with message indexes, chunk indexes, statistics and summary
  offsets; a `rosbag2` metadata record holds the bag metadata (version 9) as rosbag2 writes it.

Nothing lost: every chunk is handed to the operating system as soon as it closes, and a chunk
closes when it holds `chunk_size` bytes or its first message is `max_chunk_age` seconds old. A
process killed with SIGKILL therefore leaves a file whose completed chunks are all readable;
`repair` rewrites such a file into a complete one (summary, indexes, metadata).

A bag folder (`--bag`) is `NAME/metadata.yaml` beside `NAME/NAME_0.mcap`, as `ros2 bag record`
leaves it.
"""

from __future__ import annotations

import errno
import io
import os
import re
import stat
import struct
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import yaml

from marl_ros.errors import UserError
from marl_ros.recording.chunks import Position, RawMessage, iter_file
from marl_ros.recording.msgdefs import MessageDefinition, message_definition
from marl_ros.recording.qos import dump_offered_qos, parse_offered_qos
from marl_ros.recording.yaml_emit import emit

MAGIC = b"\x89MCAP0\r\n"
PROFILE = "ros2"
MESSAGE_ENCODING = "cdr"
STORAGE_ID = "mcap"
METADATA_FILE = "metadata.yaml"
#: the recorder's metadata record of the messages it lost on the way, by topic
LOST_METADATA = "marl_ros_lost"
#: the recorder's metadata record of the run it recorded (`run_id`, when it was given one)
RUN_METADATA = "marl_ros"
BAG_METADATA_VERSION = 9  # rosbag2 Jazzy
DEFAULT_CHUNK_SIZE = 256 * 1024
DEFAULT_MAX_CHUNK_AGE = 1.0
_FOOTER_AND_MAGIC = 1 + 8 + 8 + 8 + 4 + len(MAGIC)


class RecordingError(UserError):
    """A recording that cannot be used as asked: missing, empty, not MCAP, truncated, corrupt,
    or without the topics needed. The message names the file and the problem."""


def ros_distro() -> str:
    """The ROS distribution we run on: `ROS_DISTRO` in a sourced install, else the wheels'."""
    if os.environ.get("ROS_DISTRO"):
        return os.environ["ROS_DISTRO"]
    for distribution in importlib_metadata.distributions():
        name = (distribution.metadata["Name"] or "").lower()
        if name.startswith("ros-") and name.endswith("-rclpy") and name.count("-") == 2:
            return name.split("-")[1]
    return ""


def library_name() -> str:
    """The MCAP header's library string: this package's and mcap's versions."""
    try:
        version = importlib_metadata.version("marl_ros")
    except importlib_metadata.PackageNotFoundError:
        version = "0"
    return f"marl_ros/{version}; mcap-python/{importlib_metadata.version('mcap')}"


@dataclass
class TopicInfo:
    """One recorded topic, as `ros2 bag info` and the bag metadata describe it."""

    name: str
    type: str
    serialization_format: str = MESSAGE_ENCODING
    offered_qos: list[dict[str, Any]] = field(default_factory=list)
    type_hash: str = ""
    count: int = 0


def bag_metadata(
    topics: Iterable[TopicInfo], files: list[tuple[str, int, int, int]], distro: str
) -> dict[str, Any]:
    """The `rosbag2_bagfile_information` mapping (version 9) for `files`, each given as
    `(relative path, start ns, end ns, message count)`."""
    topics = list(topics)
    starts = [start for _, start, _, count in files if count]
    ends = [end for _, _, end, count in files if count]
    start = min(starts) if starts else 0
    end = max(ends) if ends else start
    return {
        "version": BAG_METADATA_VERSION,
        "storage_identifier": STORAGE_ID,
        "duration": {"nanoseconds": end - start},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": sum(t.count for t in topics),
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": t.name,
                    "type": t.type,
                    "serialization_format": t.serialization_format,
                    "offered_qos_profiles": list(t.offered_qos),
                    "type_description_hash": t.type_hash,
                },
                "message_count": t.count,
            }
            for t in topics
        ],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [path for path, *_ in files],
        "files": [
            {
                "path": path,
                "starting_time": {"nanoseconds_since_epoch": f_start if count else 0},
                "duration": {"nanoseconds": (f_end - f_start) if count else 0},
                "message_count": count,
            }
            for path, f_start, f_end, count in files
        ],
        "custom_data": None,
        "ros_distro": distro,
    }


def write_metadata_yaml(bag_dir: Path, metadata: dict[str, Any]) -> None:
    """Write `bag_dir/metadata.yaml` atomically (a crash never leaves half a file)."""
    target = bag_dir / METADATA_FILE
    tmp = target.with_name(METADATA_FILE + ".tmp")
    try:
        tmp.write_text(emit({"rosbag2_bagfile_information": metadata}), encoding="utf-8")
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# --------------------------------------------------------------------------------------------
# Writing


# A message record's bytes besides its data (MCAP spec): opcode, record length, channel id,
# sequence, log time, publish time. A chunk's size is counted in message records.
MESSAGE_RECORD_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8


class RecordingWriter:
    """Chunked, zstd-compressed, indexed MCAP in the ros2 profile, written as messages arrive.

    Built on `mcap.writer.Writer`'s public API only. Opening writes the MCAP header and pushes it
    to the OS, so an unwritable path or a full disk raises OSError at once. `write` raises
    OSError when the data cannot be written; messages counted in `written` are in completed
    chunks on disk, `pending` ones in the open chunk. `on_chunk(written)` is called after each
    chunk reaches the OS.
    """

    def __init__(
        self,
        output: str | os.PathLike[str],
        *,
        bag: bool = False,
        overwrite: bool = False,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        max_chunk_age: float = DEFAULT_MAX_CHUNK_AGE,
        on_chunk: Callable[[int], None] | None = None,
    ) -> None:
        from mcap.writer import CompressionType, IndexType, Writer

        output = Path(output)
        self.bag_dir: Path | None = None
        if bag:
            if output.exists() and not overwrite:
                raise FileExistsError(errno.EEXIST, "already exists", str(output))
            output.mkdir(parents=False, exist_ok=overwrite)
            self.bag_dir = output
            self.path = output / f"{output.name}_0.mcap"
        else:
            self.path = output
        if chunk_size < 1024:
            raise ValueError(f"chunk_size must be at least 1024 bytes, not {chunk_size}")
        self.chunk_size = int(chunk_size)
        self.max_chunk_age = float(max_chunk_age)
        self._on_chunk = on_chunk
        self._stream = open(self.path, "wb" if overwrite else "xb")  # noqa: SIM115 - kept open
        # The Writer's own size trigger is disabled: we close chunks ourselves (`flush`, i.e.
        # `Writer.flush`), which also pushes each chunk to the OS as it closes.
        self._writer = Writer(
            self._stream,
            chunk_size=2**62,
            compression=CompressionType.ZSTD,
            index_types=IndexType.ALL,
        )
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.topics: dict[int, TopicInfo] = {}
        self.written = 0
        self._pending = 0  # messages in the open chunk
        self._pending_bytes = 0  # their records' bytes
        self._pending_counts: dict[int, int] = {}  # per channel
        self._chunk_opened = 0.0
        self._start = 2**64  # log time bounds of the messages written
        self._end = -1
        self._closed = False
        self.distro = ros_distro()
        try:
            self._writer.start(profile=PROFILE, library=library_name())
            self._stream.flush()
        except OSError:
            self.abandon()
            raise

    def add_topic(
        self,
        name: str,
        type_name: str,
        offered_qos: list[dict[str, Any]] | None = None,
        type_hash: str = "",
        definition: MessageDefinition | None = None,
    ) -> int:
        """Register a topic (its schema once per type); returns the channel id to write with."""
        if name in self._channels:
            return self._channels[name]
        if type_name not in self._schemas:
            definition = definition or message_definition(type_name)
            self._schemas[type_name] = self._writer.register_schema(
                name=type_name, encoding=definition.encoding, data=definition.text.encode()
            )
        offered_qos = list(offered_qos or [])
        channel_id = self._writer.register_channel(
            topic=name,
            message_encoding=MESSAGE_ENCODING,
            schema_id=self._schemas[type_name],
            metadata={
                "offered_qos_profiles": dump_offered_qos(offered_qos),
                "topic_type_hash": type_hash,
            },
        )
        self._channels[name] = channel_id
        self._pending_counts[channel_id] = 0
        self.topics[channel_id] = TopicInfo(name, type_name, MESSAGE_ENCODING, offered_qos,
                                            type_hash)
        return channel_id

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record `name` (e.g. the run id), written and handed to the OS at once
        (outside any chunk: call it before the first message, or after `flush`)."""
        self._writer.add_metadata(name, data)
        self._stream.flush()

    @property
    def pending(self) -> int:
        """Messages in the open chunk (not on disk yet)."""
        return self._pending

    def write(
        self,
        channel_id: int,
        log_time: int,
        data: bytes,
        publish_time: int | None = None,
        sequence: int = 0,
    ) -> None:
        """Append one message (CDR bytes as received) to the open chunk."""
        if not self._pending:
            self._chunk_opened = time.monotonic()
        self._writer.add_message(channel_id, log_time, data,
                                 log_time if publish_time is None else publish_time,
                                 sequence & 0xFFFFFFFF)
        self._pending += 1
        self._pending_counts[channel_id] += 1
        if log_time < self._start:
            self._start = log_time
        if log_time > self._end:
            self._end = log_time
        self._pending_bytes += MESSAGE_RECORD_OVERHEAD + len(data)
        if self._pending_bytes >= self.chunk_size:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk and hand it to the OS (survives the process being killed)."""
        if not self._pending:
            return
        self._writer.flush()
        for channel_id, count in self._pending_counts.items():
            self.topics[channel_id].count += count
            self._pending_counts[channel_id] = 0
        self.written += self._pending
        self._pending = self._pending_bytes = 0
        if self._on_chunk is not None:
            self._on_chunk(self.written)

    def flush_if_due(self) -> bool:
        """Close the open chunk if its first message is older than `max_chunk_age`."""
        if self._pending and time.monotonic() - self._chunk_opened >= self.max_chunk_age:
            self.flush()
            return True
        return False

    def _file_entry(self) -> tuple[str, int, int, int]:
        """(file name, first and last log time, message count) of what is on disk."""
        count = sum(t.count for t in self.topics.values())
        if not count:
            return (self.path.name, 0, 0, 0)
        return (self.path.name, self._start, self._end, count)

    def close(self) -> None:
        """Finish the file: last chunk, `rosbag2` metadata record, summary, footer; then the
        bag folder's metadata.yaml. Raises OSError if the disk refuses the data."""
        if self._closed:
            return
        self._closed = True
        try:
            self.flush()
            metadata = bag_metadata(self.topics.values(), [self._file_entry()], self.distro)
            self._writer.add_metadata("rosbag2", {"serialized_metadata": emit(metadata)})
            self._writer.finish()
            self._stream.flush()
            try:
                os.fsync(self._stream.fileno())
            except OSError as err:  # devices and pipes cannot be synced; that is no loss
                if err.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EROFS):
                    raise
        except OSError:
            self.abandon()
            raise
        self._stream.close()
        if self.bag_dir is not None:
            write_metadata_yaml(self.bag_dir, metadata)

    def abandon(self) -> None:
        """Give up the file after a write error: close it without writing the buffered bytes
        the OS refused, so that closing does not raise again."""
        self._closed = True
        try:
            self._stream.close()  # the raw file is closed even when the final flush fails
        except (OSError, ValueError):
            pass


# --------------------------------------------------------------------------------------------
# Reading


def _file_problem(path: Path) -> str | None:
    """A one-line description of why `path` is not a complete MCAP file, or None."""
    if not path.exists():
        return f"{path}: no such file"
    if path.is_dir():
        return f"{path} is a folder"
    size = path.stat().st_size
    if size == 0:
        return f"{path} is empty (0 bytes): not an MCAP recording"
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
        if head != MAGIC:
            return f"{path} is not an MCAP file (it does not begin with the MCAP magic bytes)"
        if size < len(MAGIC) + _FOOTER_AND_MAGIC:
            return _truncated(path, size)
        f.seek(-len(MAGIC), io.SEEK_END)
        if f.read(len(MAGIC)) != MAGIC:
            return _truncated(path, size)
    return None


def _truncated(path: Path, size: int) -> str:
    return (
        f"{path} is truncated: it stops at byte {size} without the MCAP footer (the recording "
        f"was interrupted); `marl-ros inspect --repair {path}` rebuilds a complete file"
    )


#: what names a recording: a file, a bag folder, a split set's folder, or the parts in order
RecordingPath = str | os.PathLike[str] | Sequence[str | os.PathLike[str]]
_SPLIT_PART = re.compile(r"^(?P<base>.*?)(?:_(?P<index>\d+))?\.mcap$")


def split_part_key(path: Path) -> tuple[str, int]:
    """Sort key of the parts of a split recording: `run.mcap`, `run_1.mcap`, ..., `run_10.mcap`
    (as the recorder of `marl-ros launch --respawn` names them) and rosbag2's `bag_0.mcap`,
    `bag_1.mcap`, ... in split order, not in character order."""
    match = _SPLIT_PART.match(path.name)
    if match is None:
        return (path.name, -1)
    index = match.group("index")
    return (match.group("base"), -1 if index is None else int(index))


def split_part(path: str | os.PathLike[str], index: int) -> Path:
    """Part `index` of the split recording that starts with `path` (0: `path` itself)."""
    path = Path(path)
    return path if index == 0 else path.with_name(f"{path.stem}_{index}{path.suffix}")


def resolve_files(path: RecordingPath) -> tuple[list[Path], Path | None]:
    """The .mcap file(s) of a recording and its folder (None for files given one by one):
    several paths are the parts of a split recording, in the order given."""
    if not isinstance(path, str | os.PathLike):
        parts = [Path(p) for p in path]
        if len(parts) == 1:
            return resolve_files(parts[0])
        if not parts:
            raise RecordingError("no recording given")
        for part in parts:
            if part.is_dir():
                raise RecordingError(f"{part} is a folder: give a split recording's parts as "
                                     "files, or its folder alone")
        if len(set(parts)) != len(parts):
            raise RecordingError(f"a part is given twice: {', '.join(map(str, parts))}")
        return parts, None
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such file or folder")
    if not path.is_dir():
        return [path], None
    meta = path / METADATA_FILE
    if meta.exists():
        try:
            info = yaml.safe_load(meta.read_text(encoding="utf-8"))
            relative = info["rosbag2_bagfile_information"]["relative_file_paths"]
            files = [path / Path(p).name for p in relative]
        except (yaml.YAMLError, KeyError, TypeError, UnicodeDecodeError) as err:
            raise RecordingError(f"{meta} is not a rosbag2 metadata file ({err})") from None
        if files:
            return files, path
    files = sorted(path.glob("*.mcap"), key=split_part_key)
    if not files:
        raise RecordingError(f"{path} is a folder without any .mcap file")
    return files, path


def _unreadable(err: OSError, path: Any) -> RecordingError:
    """The one-line error of a file the system refuses to read."""
    return RecordingError(f"cannot read {err.filename or path}: {err.strerror or err}")


class Recording:
    """A complete MCAP recording (file or bag folder), opened and checked.

    Raises RecordingError naming the problem for a missing, empty, non-MCAP, truncated or
    corrupt file. `topics` maps topic names to TopicInfo (with counts), `start_ns`/`end_ns`
    bound the log times, `messages()` yields RawMessage in log-time order.
    """

    def __init__(self, path: RecordingPath) -> None:
        try:
            self._open(path)
        except OSError as err:
            raise _unreadable(err, path) from None

    def _open(self, path: RecordingPath) -> None:
        given = [path] if isinstance(path, str | os.PathLike) else list(path)
        self.files, self.bag_dir = resolve_files(given)
        self.path = Path(given[0])  # the file or folder given (the first part of several)
        #: how messages name the recording
        self.label = str(self.path) if len(given) == 1 else \
            f"{self.path} (+{len(given) - 1} split part{'s' if len(given) > 2 else ''})"
        self.topics: dict[str, TopicInfo] = {}
        self.message_count = 0
        self.chunk_count = 0
        self.start_ns = 0
        self.end_ns = 0
        self.size_bytes = 0
        self.profile = ""
        self.library = ""
        self.distro = ""
        self.file_stats: list[tuple[str, int, int, int]] = []
        #: messages the recorder lost on the way, by topic (its `marl_ros_lost` record)
        self.lost: dict[str, int] = {}
        #: the runs the recorder noted (its `marl_ros` record), in the order of the parts
        self.run_ids: list[int] = []
        self._summaries: list[Any] = []
        starts, ends = [], []
        for file in self.files:
            problem = _file_problem(file)
            if problem:
                raise RecordingError(problem)
            self.size_bytes += file.stat().st_size
            summary, header, distro, lost, run_id = self._read_summary(file)
            for topic, n in lost.items():
                self.lost[topic] = self.lost.get(topic, 0) + n
            if run_id is not None and run_id not in self.run_ids:
                self.run_ids.append(run_id)
            self._summaries.append(summary)
            self.profile = self.profile or header.profile
            self.library = self.library or header.library
            self.distro = self.distro or distro
            stats = summary.statistics
            count = stats.message_count if stats else 0
            self.message_count += count
            self.chunk_count += len(summary.chunk_indexes)
            if count:
                starts.append(stats.message_start_time)
                ends.append(stats.message_end_time)
            self.file_stats.append((file.name, stats.message_start_time if count else 0,
                                    stats.message_end_time if count else 0, count))
            for channel_id, channel in summary.channels.items():
                schema = summary.schemas.get(channel.schema_id)
                type_name = schema.name if schema is not None else ""
                topic = self.topics.get(channel.topic)
                if topic is None:
                    try:
                        qos = parse_offered_qos(channel.metadata.get("offered_qos_profiles"))
                    except (ValueError, yaml.YAMLError):
                        qos = []
                    topic = TopicInfo(channel.topic, type_name, channel.message_encoding, qos,
                                      channel.metadata.get("topic_type_hash", ""))
                    self.topics[channel.topic] = topic
                topic.count += stats.channel_message_counts.get(channel_id, 0) if stats else 0
        self.start_ns = min(starts) if starts else 0
        self.end_ns = max(ends) if ends else 0

    @staticmethod
    def _read_summary(file: Path) -> tuple[Any, Any, str, dict[str, int], int | None]:
        from mcap.reader import SeekingReader

        try:
            with open(file, "rb") as stream:
                reader = SeekingReader(stream)
                header = reader.get_header()
                summary = reader.get_summary()
                if summary is None:
                    raise RecordingError(
                        f"{file} has no summary section (not written by a recorder that indexes "
                        f"its files); `marl-ros inspect --repair {file}` adds one"
                    )
                distro, lost, run_id = "", {}, None
                for record in reader.iter_metadata():
                    if record.name == "rosbag2":
                        distro = _distro_from_rosbag2_record(record.metadata) or distro
                    elif record.name == LOST_METADATA:
                        lost = _lost_counts(record.metadata)
                    elif record.name == RUN_METADATA:
                        run_id = _run_id(record.metadata)
                return summary, header, distro, lost, run_id
        except RecordingError:
            raise
        except Exception as err:  # noqa: BLE001 - any parse failure means a corrupt summary
            raise RecordingError(f"{file} is corrupt: its summary section is unreadable "
                                 f"({type(err).__name__}: {err})") from None

    @property
    def duration_ns(self) -> int:
        """Nanoseconds from the first to the last log time."""
        return self.end_ns - self.start_ns

    def messages(
        self, topics: Iterable[str] | None = None, start_ns: int | None = None
    ) -> Iterator[RawMessage]:
        """Messages in log-time order (CRCs checked), file after file; RecordingError if a
        chunk is corrupt or a file cannot be read."""
        from mcap.reader import SeekingReader

        wanted = None if topics is None else sorted(set(topics))
        for file, summary in zip(self.files, self._summaries, strict=True):
            at = Position()
            try:
                with open(file, "rb") as stream:
                    if summary.chunk_indexes:
                        yield from iter_file(stream, summary, wanted, start_ns, at)
                        continue
                    # no chunk index: mcap reads the file linearly
                    reader = SeekingReader(stream, validate_crcs=True)
                    for schema, channel, message in reader.iter_messages(
                            topics=wanted, start_time=start_ns, log_time_order=True):
                        at.offset = stream.tell()
                        yield RawMessage(channel.topic, schema.name if schema else "",
                                         message.log_time, message.publish_time, message.data,
                                         message.sequence)
            except RecordingError:
                raise
            except OSError as err:
                raise RecordingError(f"cannot read {file}: {err.strerror or err}") from None
            except Exception as err:  # noqa: BLE001 - zstd, CRC, struct and mcap errors alike
                raise RecordingError(
                    f"{file} is corrupt: a chunk near byte {at.offset} cannot be read "
                    f"({type(err).__name__}: {err})"
                ) from None

    def verify(self) -> dict[str, tuple[int, int]]:
        """Read every chunk (CRC-checked); per topic its first and last log time."""
        bounds: dict[str, tuple[int, int]] = {}
        for msg in self.messages():
            first, last = bounds.get(msg.topic, (msg.log_time, msg.log_time))
            bounds[msg.topic] = (min(first, msg.log_time), max(last, msg.log_time))
        return bounds


def _lost_counts(data: dict[str, str]) -> dict[str, int]:
    """The counts of a `marl_ros_lost` record (a malformed entry counts as unknown: -1)."""
    counts = {}
    for topic, text in data.items():
        try:
            counts[topic] = max(int(text), 0)
        except ValueError:
            counts[topic] = -1
    return counts


def _run_id(data: dict[str, str]) -> int | None:
    """The run id of a `marl_ros` record (None when it holds none that is valid: run ids are
    integers in 1..2^53-1, msg_docs/README.md)."""
    try:
        run_id = int(data.get("run_id", ""))
    except ValueError:
        return None
    return run_id if 1 <= run_id < 2**53 else None


def _distro_from_rosbag2_record(data: dict[str, str]) -> str:
    if data.get("ROS_DISTRO"):
        return data["ROS_DISTRO"]
    try:
        return str(yaml.safe_load(data.get("serialized_metadata", "")).get("ros_distro") or "")
    except (yaml.YAMLError, AttributeError):
        return ""


def open_recording(path: RecordingPath) -> Recording:
    """Open and check a recording; RecordingError (a UserError) names what is wrong."""
    return Recording(path)


# --------------------------------------------------------------------------------------------
# Repair


@dataclass
class RepairReport:
    """What `repair` did to one file: kept messages and topics, dropped bytes and why."""

    path: Path
    already_complete: bool
    messages: int = 0
    topics: int = 0
    bytes_dropped: int = 0
    stopped_because: str = ""


def _scan(file: Path) -> Iterator[tuple[str, Any]]:
    """Records of a possibly truncated file in file order, chunks opened.

    Yields ("header"|"schema"|"channel"|"message"|"metadata", record) and finally
    ("end", (good_bytes, reason, end)): where the last complete record ends, why the scan
    stopped or what it skipped ("" when the data section was whole), and where the kept data
    ends (the file size when a cut-off tail is dropped).
    """
    try:
        yield from _scan_records(file)
    except OSError as err:  # the original cannot be read (writing errors are the caller's)
        raise _unreadable(err, file) from None


def _scan_records(file: Path) -> Iterator[tuple[str, Any]]:
    """`_scan` without the translation of read errors."""
    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    from mcap.records import Channel, Chunk, Header, Message, Metadata, Schema
    from mcap.stream_reader import breakup_chunk

    size = file.stat().st_size
    kinds = {Schema: "schema", Channel: "channel", Message: "message"}
    skipped: list[str] = []
    with open(file, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise RecordingError(f"{file} is not an MCAP file: nothing to repair")
        good = f.tell()
        reason = ""
        while True:
            start = f.tell()
            head = f.read(9)
            if len(head) < 9:
                reason = ("the file ends without the data-end record" if not head
                          else f"the file ends inside the record header at byte {start}")
                break
            opcode, length = struct.unpack("<BQ", head)
            if length > size - f.tell():
                reason = f"the record at byte {start} is cut off (the recording was interrupted)"
                break
            stream = ReadDataStream(io.BytesIO(f.read(length)))
            if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                good = f.tell()
                break
            try:
                if opcode == Opcode.HEADER:
                    records = [("header", Header.read(stream))]
                elif opcode == Opcode.SCHEMA:
                    records = [("schema", Schema.read(stream))]
                elif opcode == Opcode.CHANNEL:
                    records = [("channel", Channel.read(stream))]
                elif opcode == Opcode.MESSAGE:
                    records = [("message", Message.read(stream, length))]
                elif opcode == Opcode.METADATA:
                    records = [("metadata", Metadata.read(stream))]
                elif opcode == Opcode.CHUNK:
                    records = [(kinds[type(r)], r)
                               for r in breakup_chunk(Chunk.read(stream), validate_crc=True)
                               if type(r) in kinds]
                else:
                    records = []
            except Exception as err:  # noqa: BLE001 - a damaged record is skipped, not fatal
                skipped.append(f"skipped the corrupt record at byte {start} "
                               f"({type(err).__name__}: {err})")
                continue
            yield from records
            good = f.tell()
    yield "end", (good, "; ".join(filter(None, [reason, *skipped])), size if reason else good)


def repair(path: RecordingPath, output: str | os.PathLike[str] | None = None
           ) -> list[RepairReport]:
    """Rewrite each interrupted .mcap of a recording into a complete file keeping every message
    of every complete record, and rewrite a bag folder's metadata.yaml; with `output`, write the
    repaired copy of a one-file recording there instead (the original is left as it is).

    The repaired file is written to a temporary file beside its target, then renamed over it:
    whatever goes wrong (a full disk, a file-size limit, no permission), nothing is left
    behind, the original is unchanged, and the RecordingError says what happened in one line.
    A file that is already complete is left untouched (and nothing is written to `output`).
    """
    try:
        files, bag_dir = resolve_files(path)
        target = None if output is None else Path(output)
        if target is not None:
            if len(files) != 1:
                raise RecordingError(f"-o needs a recording of one file; {len(files)} given")
            if target.exists():
                raise RecordingError(f"-o {target} exists; choose a new file")
        reports = []
        for file in files:
            problem = _file_problem(file)
            if problem is None:
                try:
                    Recording(file).verify()
                    reports.append(RepairReport(file, already_complete=True))
                    continue
                except RecordingError:
                    pass  # complete in shape but damaged inside: rebuild what is good
            elif not file.exists() or file.stat().st_size == 0:
                raise RecordingError(f"{problem}; nothing to repair")
            reports.append(_repair_file(file, target or file))
        if bag_dir is not None and target is None and _is_bag(bag_dir, files):
            recording = Recording(bag_dir)
            write_metadata_yaml(bag_dir, bag_metadata(recording.topics.values(),
                                                      recording.file_stats,
                                                      recording.distro or ros_distro()))
    except OSError as err:  # reading the original (writing is _repair_file's)
        raise _unreadable(err, path) from None
    return reports


def _is_bag(folder: Path, files: list[Path]) -> bool:
    """A rosbag2 bag folder: it has a metadata.yaml, or (its recorder was killed before
    writing one) every file is named FOLDER_<k>.mcap."""
    return (folder / METADATA_FILE).exists() or all(
        re.fullmatch(re.escape(folder.name) + r"_\d+\.mcap", f.name) for f in files)


def _repair_file(file: Path, target: Path) -> RepairReport:
    """Rebuild `file` into `target` through a temporary file beside `target`."""
    try:
        handle, name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".repair.tmp",
                                        dir=target.parent)
        os.close(handle)
    except OSError as err:
        raise RecordingError(f"cannot write the repaired copy of {file} in {target.parent}: "
                             f"{err.strerror or err}; nothing written") from None
    tmp = Path(name)
    writer = None
    try:
        writer = RecordingWriter(tmp, overwrite=True)
        report = _rewrite(file, writer)
        writer.close()
        os.chmod(tmp, stat.S_IMODE(file.stat().st_mode))  # the original's permissions
        os.replace(tmp, target)
        report.path = target
        return report
    except BaseException as err:
        if writer is not None:
            writer.abandon()
        tmp.unlink(missing_ok=True)
        if isinstance(err, OSError):
            unchanged = f"; {file} is unchanged" if target == file else ""
            raise RecordingError(f"cannot write the repaired copy of {file} ({target}): "
                                 f"{err.strerror or err}; nothing written{unchanged}") from None
        raise


def _rewrite(file: Path, writer: RecordingWriter) -> RepairReport:
    """Every message of every complete record of `file`, written to `writer`."""
    schemas: dict[int, Any] = {}
    channels: dict[int, int] = {}
    report = RepairReport(file, already_complete=False)
    # A file whose end is whole repeats every schema and channel in its summary: use them,
    # so that messages after a damaged chunk (which may have held the channels) are kept.
    for record in _summary_records(file):
        _repair_record(record, schemas, channels, writer)
    for kind, record in _scan(file):
        if kind in ("schema", "channel"):
            _repair_record(record, schemas, channels, writer)
        elif kind == "message" and record.channel_id in channels:
            writer.write(channels[record.channel_id], record.log_time, record.data,
                         record.publish_time, record.sequence)
            report.messages += 1
        elif kind == "metadata" and record.name != "rosbag2":  # the run id, lost counts
            writer.flush()
            writer.add_metadata(record.name, dict(record.metadata))
        elif kind == "end":
            good, reason, size = record
            report.bytes_dropped = size - good
            report.stopped_because = reason
    report.topics = len(channels)
    return report


def _summary_records(file: Path) -> list[Any]:
    """Schemas then channels of the summary section, or [] when it cannot be read."""
    from mcap.reader import SeekingReader

    try:
        with open(file, "rb") as stream:
            summary = SeekingReader(stream).get_summary()
    except Exception:  # noqa: BLE001 - no usable summary: the data section alone decides
        return []
    if summary is None:
        return []
    return [*summary.schemas.values(), *summary.channels.values()]


def _repair_record(record: Any, schemas: dict[int, Any], channels: dict[int, int],
                   writer: RecordingWriter) -> None:
    from mcap.records import Schema

    if isinstance(record, Schema):
        schemas.setdefault(record.id, record)
        return
    if record.id in channels:
        return
    schema = schemas.get(record.schema_id)
    type_name = schema.name if schema is not None else ""
    definition = MessageDefinition(
        type_name,
        schema.encoding if schema is not None else "",
        schema.data.decode("utf-8", "replace") if schema is not None else "",
    )
    try:
        qos = parse_offered_qos(record.metadata.get("offered_qos_profiles"))
    except (ValueError, yaml.YAMLError):
        qos = []
    channels[record.id] = writer.add_topic(
        record.topic, type_name, qos, record.metadata.get("topic_type_hash", ""), definition)
