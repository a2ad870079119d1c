"""The serialized (CDR) form of the two message types the nodes read raw, parsed here instead of
by rclpy's deserializer: `std_msgs/Float64MultiArray` (the record layouts) and
`std_msgs/String` (sim_info). rclpy's deserializer prints a line to the process's stderr for
every payload it cannot read, so a flood of garbage would flood the logs; here a payload that is
not one of these types raises `MalformedMessage` (kind 'layout') naming what is wrong, and the
caller counts it. What is accepted, and what it decodes to, is what rclpy's deserializer gives
(test/test_ros_fuzz.py compares both on generated payloads).

The layout (CDR version 1 as Fast DDS writes it): a 4-byte encapsulation header (0x0001
little-endian, 0x0000 big-endian, then 2 option bytes; version 2 kinds are read too), then the
fields, each aligned to its size counted from the end of the header. A string is a uint32
length (with its NUL), the bytes and the NUL (what follows a NUL is dropped, as rclpy does); a
sequence is a uint32 count and its elements.
"""

from __future__ import annotations

import struct

import numpy as np

from marl_ros.ros.records import MalformedMessage

#: the encapsulation kinds rclpy reads (second byte; the first is 0): bit 0 set is
#: little-endian; 0-3 are CDR version 1 (plain and parameter list: the same for these types),
#: 6-11 version 2, where nothing is aligned beyond 4 bytes
_KINDS = frozenset({0, 1, 2, 3, 6, 7, 8, 9, 10, 11})
#: the most dimensions a layout may have (a record has a handful; a flood of 10^6 would cost
#: seconds to parse)
MAX_DIMS = 4096


def _refusal(what: str, detail: str) -> MalformedMessage:
    """The refusal of a payload that is not a serialized `what`."""
    return MalformedMessage("layout", f"cannot deserialize a {what}: {detail}")


class _Reader:
    """Reads CDR fields from a payload, in order, with their alignment."""

    def __init__(self, raw: bytes, what: str) -> None:
        self.what = what
        if len(raw) < 4 or raw[0] != 0 or raw[1] not in _KINDS:
            raise _refusal(what, "no CDR encapsulation header")
        self.raw = raw
        self.order = "<" if raw[1] & 1 else ">"
        self.max_align = 8 if raw[1] < 4 else 4
        self.at = 4

    def _take(self, size: int, align: int) -> int:
        body = self.at - 4
        self.at += (-body) % min(align, self.max_align)
        start = self.at
        self.at += size
        if self.at > len(self.raw):
            raise _refusal(self.what, f"it ends inside a field (at byte {start} of "
                                      f"{len(self.raw)})")
        return start

    def uint32(self) -> int:
        """The next uint32."""
        return struct.unpack_from(self.order + "I", self.raw, self._take(4, 4))[0]

    def string(self) -> str:
        """The next string, as rclpy reads it: up to its first NUL (a C string), UTF-8 with
        any invalid byte replaced by U+FFFD."""
        size = self.uint32()
        start = self._take(size, 1)
        data = self.raw[start:start + size]
        end = data.find(b"\x00")
        return (data if end < 0 else data[:end]).decode("utf-8", errors="replace")

    def float64s(self, count: int) -> np.ndarray:
        """The next `count` float64 values (native byte order, a copy if it had to swap)."""
        if count == 0:
            return np.zeros(0)
        start = self._take(8 * count, 8)
        values = np.frombuffer(self.raw, dtype=self.order + "f8", count=count, offset=start)
        return values if self.order == "<" else values.astype("<f8")


def float64_multiarray(raw: bytes) -> tuple[tuple[tuple[str, int, int], ...], int, np.ndarray]:
    """(the layout's (label, size, stride) per dimension, data_offset, data) of a serialized
    std_msgs/Float64MultiArray; MalformedMessage if `raw` is not one."""
    reader = _Reader(raw, "std_msgs/Float64MultiArray")
    n_dims = reader.uint32()
    if n_dims > MAX_DIMS:
        raise _refusal(reader.what, f"it announces {n_dims} dimensions (at most {MAX_DIMS})")
    dims = []
    for _ in range(n_dims):
        label = reader.string()
        dims.append((label, reader.uint32(), reader.uint32()))
    data_offset = reader.uint32()
    count = reader.uint32()
    if 8 * count > len(raw):
        raise _refusal(reader.what, f"it announces {count} values in {len(raw)} bytes")
    return tuple(dims), data_offset, reader.float64s(count)


def string(raw: bytes) -> str:
    """The text of a serialized std_msgs/String; MalformedMessage if `raw` is not one."""
    return _Reader(raw, "std_msgs/String").string()
