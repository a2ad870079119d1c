"""The messages of one indexed MCAP file in log-time order, read chunk by chunk.

The order is exactly that of `mcap.reader.SeekingReader.iter_messages(log_time_order=True)`:
its priority queue yields every message sorted by (log time, offset of its chunk, position in
the chunk), and so does this reader. It differs only in cost: mcap's queue compares Python
objects for every message (about 11 us per message), while here a chunk's records are parsed
with `struct` into plain tuples and merged only when chunks overlap in time, which a recorder
writing as messages arrive never does (about 1 us per message). Chunks are decompressed and
CRC-checked by mcap's own `get_chunk_data_stream` (zstd, lz4 or none).
"""

from __future__ import annotations

import bisect
import struct
from collections.abc import Iterable, Iterator
from typing import IO, Any, NamedTuple

_RECORD_HEAD = struct.Struct("<BQ")  # opcode, record length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_MESSAGE_OPCODE = 0x05
_CHUNK_OPCODE_AND_LENGTH = 1 + 8


class RawMessage(NamedTuple):
    """One recorded message: its topic and type, times, CDR bytes and sequence number."""

    topic: str
    type: str
    log_time: int
    publish_time: int
    data: bytes
    sequence: int = 0


class Position:
    """Where the reader is in the file (for the error message of a corrupt chunk)."""

    offset = 0


def _wanted_chunks(summary: Any, wanted_ids: set[int] | None, start_ns: int | None) -> list[Any]:
    """The chunk indexes that may hold wanted messages (as mcap's reader selects them), in the
    order its queue opens them: by first log time, then file offset."""
    chunks = []
    for index in summary.chunk_indexes:
        if start_ns is not None and index.message_end_time < start_ns:
            continue
        offsets = index.message_index_offsets
        if wanted_ids is None or not offsets or wanted_ids.intersection(offsets):
            chunks.append(index)
    chunks.sort(key=lambda c: (c.message_start_time, c.chunk_start_offset))
    return chunks


def _chunk_bytes(stream: IO[bytes], index: Any) -> bytes:
    """The decompressed, CRC-checked records of the chunk at `index`."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk
    from mcap.stream_reader import get_chunk_data_stream

    stream.seek(index.chunk_start_offset + _CHUNK_OPCODE_AND_LENGTH)
    chunk = Chunk.read(ReadDataStream(stream))
    records, size = get_chunk_data_stream(chunk, validate_crc=True)
    return records.read(size)


def _parse(data: bytes, offset: int, channels: dict[int, tuple[str, str]],
           start_ns: int | None) -> list[tuple[Any, ...]]:
    """(log time, chunk offset, position, topic, type, publish time, sequence, data) of every
    wanted message record of a chunk, in file order."""
    out = []
    head, message_head = _RECORD_HEAD.unpack_from, _MESSAGE_HEAD.unpack_from
    position, end = 0, len(data)
    while position < end:
        opcode, length = head(data, position)
        body = position + 9
        position = body + length
        if position > end:
            raise ValueError(f"a record of {length} bytes overruns its chunk")
        if opcode != _MESSAGE_OPCODE:
            continue
        channel_id, sequence, log_time, publish_time = message_head(data, body)
        meta = channels.get(channel_id)
        if meta is None or (start_ns is not None and log_time < start_ns):
            continue
        out.append((log_time, offset, body, meta[0], meta[1], publish_time, sequence,
                    data[body + _MESSAGE_HEAD.size:position]))
    return out


def iter_file(stream: IO[bytes], summary: Any, topics: Iterable[str] | None,
              start_ns: int | None, at: Position) -> Iterator[RawMessage]:
    """The wanted messages of an indexed file (its `summary`), in mcap's log-time order."""
    wanted = None if topics is None else set(topics)
    channels = {}
    for channel_id, channel in summary.channels.items():
        if wanted is None or channel.topic in wanted:
            schema = summary.schemas.get(channel.schema_id)
            channels[channel_id] = (channel.topic, schema.name if schema is not None else "")
    chunks = _wanted_chunks(summary, None if wanted is None else set(channels), start_ns)
    pending: list[tuple[Any, ...]] = []
    for k, index in enumerate(chunks):
        at.offset = index.chunk_start_offset
        records = _parse(_chunk_bytes(stream, index), index.chunk_start_offset, channels,
                         start_ns)
        in_order = all(records[i][0] <= records[i + 1][0] for i in range(len(records) - 1))
        if not (in_order and (not pending or not records or pending[-1][:2] <= records[0][:2])):
            pending.extend(records)
            pending.sort(key=lambda r: r[:3])
        else:
            pending.extend(records)
        # what no chunk still to be opened can precede (mcap's queue order)
        bound = None if k + 1 == len(chunks) else (chunks[k + 1].message_start_time,
                                                   chunks[k + 1].chunk_start_offset)
        ready = len(pending) if bound is None else _count_before(pending, bound)
        for record in pending[:ready]:
            yield RawMessage(record[3], record[4], record[0], record[5], record[7], record[6])
        del pending[:ready]


def _count_before(pending: list[tuple[Any, ...]], bound: tuple[int, int]) -> int:
    """How many of the sorted `pending` records come before `bound` (log time, chunk offset)."""
    if not pending or pending[-1][:2] < bound:
        return len(pending)
    return bisect.bisect_left(pending, bound, key=lambda r: r[:2])
