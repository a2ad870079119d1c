"""The record layout: a `std_msgs/Float64MultiArray` that describes itself, and its generic
codec. The per-topic codecs (`marl_ros.ros.messages`) are built on it.

- `layout.dim[k]` is field k of the record; its `label` is the field name, optionally followed
  by the names of its elements in brackets: `state[row,col]`, `mask.vertical[up,stay,down]`;
- `size` is the field's number of elements (the number of names when names are given) and
  `stride` equals `size` (each field is a contiguous 1-D block);
- the fields follow each other in `data` in the order of the dims; `data_offset` is 0, so
  `len(data)` is the sum of the sizes.

Integers (ids, indices, flags) are float64 values with no fractional part (exact up to 2^53).

Reading validates everything a message claims and raises `MalformedMessage` with a reason that
names the problem (and a `kind` for counting); a node that gets one counts it, logs it once per
kind and never applies it.
"""

from __future__ import annotations

import array
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout

#: integers travel as float64: exact below this
MAX_EXACT_INT = 2.0**53
#: run ids are integers in 1..MAX_RUN_ID (0 says "none given"), exact as float64
MAX_RUN_ID = 2**53 - 1


def new_run_id() -> int:
    """A random run id (48 bits, never 0): what `marl-ros launch` gives each run, and a node
    whose `run_id` is not given draws for itself."""
    import secrets

    return secrets.randbelow(2**48 - 1) + 1

_LABEL = re.compile(r"^([A-Za-z_][A-Za-z0-9_.]*)(?:\[([^\[\]]*)\])?$")


class MalformedMessage(ValueError):
    """A message that breaks the contract. `kind` groups reasons for counting: layout, length,
    non-finite, value, index (and, for messages that are well formed but not expected, the
    acceptance kinds of `marl_ros.ros.acceptance`: session, stale, unknown-step, ...)."""

    def __init__(self, kind: str, reason: str) -> None:
        super().__init__(reason)
        self.kind = kind
        self.reason = reason


@dataclass(frozen=True)
class Field:
    """One field of a record: a name, a size and optionally one name per element."""

    name: str
    size: int
    elements: tuple[str, ...] = ()

    @property
    def label(self) -> str:
        """The dimension label that announces this field: `name` or `name[e0,e1,...]`."""
        return f"{self.name}[{','.join(self.elements)}]" if self.elements else self.name


def parse_label(label: str) -> tuple[str, tuple[str, ...]]:
    """`'state[row,col]'` -> `('state', ('row', 'col'))`; MalformedMessage otherwise."""
    m = _LABEL.match(label)
    if m is None:
        raise MalformedMessage("layout", f"dimension label {label!r} is not 'name' or "
                                         "'name[element,...]'")
    name, inner = m.group(1), m.group(2)
    if inner is None:
        return name, ()
    elements = tuple(e.strip() for e in inner.split(","))
    if not all(elements):
        raise MalformedMessage("layout", f"dimension label {label!r} has an empty element name")
    return name, elements


class Record:
    """A record layout: the fields, their offsets in `data`, and the (shared, immutable by
    convention) MultiArrayLayout that announces them."""

    def __init__(self, fields: Sequence[Field]) -> None:
        self.fields = tuple(fields)
        self.offsets: dict[str, int] = {}
        pos = 0
        for f in self.fields:
            if f.elements and len(f.elements) != f.size:
                raise ValueError(f"field {f.name!r} has {len(f.elements)} element names for "
                                 f"{f.size} elements")
            self.offsets[f.name] = pos
            pos += f.size
        self.total = pos
        self.signature = tuple((f.label, f.size, f.size) for f in self.fields)
        self._prefix: bytes | None = None
        self._layout = MultiArrayLayout(
            dim=[MultiArrayDimension(label=f.label, size=f.size, stride=f.size)
                 for f in self.fields],
            data_offset=0,
        )

    @property
    def names(self) -> tuple[str, ...]:
        """The field names, in order."""
        return tuple(f.name for f in self.fields)

    def message(self, values: np.ndarray) -> Float64MultiArray:
        """A Float64MultiArray of this layout holding `values` (length `total`)."""
        if values.shape != (self.total,):
            raise ValueError(f"record needs {self.total} values, got shape {values.shape}")
        data = array.array("d")
        data.frombytes(np.ascontiguousarray(values, dtype=np.float64).tobytes())
        msg = Float64MultiArray()
        msg.layout = self._layout
        msg.data = data
        return msg

    @property
    def prefix(self) -> bytes:
        """The serialized message up to the first data value: everything but the values is
        fixed for a layout (CDR puts the float64 sequence last), so `prefix + values` is the
        serialized message."""
        if self._prefix is None:
            from rclpy.serialization import serialize_message

            raw = serialize_message(self.message(np.zeros(self.total)))
            self._prefix = raw[:len(raw) - 8 * self.total]
        return self._prefix

    def serialized(self, values: np.ndarray) -> bytes:
        """The serialized Float64MultiArray of this layout holding `values` (what
        `Publisher.publish` sends as is; identical to serializing `message(values)`)."""
        return self.prefix + np.ascontiguousarray(values, dtype=np.float64).tobytes()

    def split(self, data: np.ndarray) -> dict[str, np.ndarray]:
        """`data` cut into its fields, by name (views)."""
        return {f.name: data[self.offsets[f.name]:self.offsets[f.name] + f.size]
                for f in self.fields}


def layout_signature(msg: Float64MultiArray) -> tuple[tuple[str, int, int], ...]:
    """(label, size, stride) of every dimension of `msg`'s layout: what identifies a layout."""
    return tuple((d.label, d.size, d.stride) for d in msg.layout.dim)


def record_of(signature: tuple[tuple[str, int, int], ...]) -> Record:
    """The record a layout signature announces; MalformedMessage if it is not a record
    layout."""
    if not signature:
        raise MalformedMessage("layout", "the layout has no dimensions (a record layout "
                                         "names its fields in layout.dim)")
    fields = []
    seen = set()
    for label, size, stride in signature:
        name, elements = parse_label(label)
        if stride != size:
            raise MalformedMessage("layout", f"field {name!r}: stride {stride} != size "
                                             f"{size} (record fields are 1-D blocks)")
        if elements and len(elements) != size:
            raise MalformedMessage("layout", f"field {name!r} names {len(elements)} "
                                             f"elements but has size {size}")
        if name in seen:
            raise MalformedMessage("layout", f"field {name!r} appears twice")
        seen.add(name)
        fields.append(Field(name, size, elements))
    return Record(fields)


class RecordReader:
    """Reads the record a Float64MultiArray announces, validating each distinct layout once.

    It remembers the layouts it has validated (at most `MAX_LAYOUTS` of each kind: a flood of
    distinct garbage layouts cannot grow memory, it only loses the shortcut): by signature for
    messages, and by length and prefix for serialized messages (a message with the same length
    and the same bytes before the values has the same layout, so only its values need reading).
    A remembered layout is always the same `Record` object, which the observation codec keys
    its own caches on."""

    MAX_LAYOUTS = 256

    def __init__(self) -> None:
        self._records: dict[tuple[tuple[str, int, int], ...], Record] = {}
        self._serialized: dict[int, tuple[bytes, Record]] = {}  # length -> (prefix, record)

    def read(self, msg: Any) -> tuple[Record, np.ndarray]:
        """The record layout a Float64MultiArray announces and its data as a float64 array
        (a view, do not modify); MalformedMessage if the layout is not a record layout or does
        not match the data. `msg` is a message or its serialized bytes (a raw
        subscription's)."""
        if isinstance(msg, bytes):
            return self._read_serialized(msg)
        if not isinstance(msg, Float64MultiArray):
            raise MalformedMessage("layout", f"expected std_msgs/Float64MultiArray, got "
                                             f"{type(msg).__name__}")
        data = np.frombuffer(msg.data, dtype=np.float64) if len(msg.data) else np.zeros(0)
        return self._record_of(layout_signature(msg), msg.layout.data_offset, data)

    def _record_of(self, sig: tuple[tuple[str, int, int], ...], data_offset: int,
                   data: np.ndarray) -> tuple[Record, np.ndarray]:
        """The record of layout `sig` (validated once) with `data`; MalformedMessage if they
        do not go together."""
        if data_offset != 0:
            raise MalformedMessage("layout", f"data_offset must be 0, got {data_offset}")
        record = self._records.get(sig)
        if record is None:
            record = record_of(sig)
            if len(self._records) < self.MAX_LAYOUTS:
                self._records[sig] = record
        if data.shape[0] != record.total:
            raise MalformedMessage("length", f"the layout announces {record.total} values, the "
                                             f"data has {data.shape[0]}")
        return record, data

    def _read_serialized(self, raw: bytes) -> tuple[Record, np.ndarray]:
        cached = self._serialized.get(len(raw))
        if cached is not None and raw.startswith(cached[0]):
            prefix, record = cached
            return record, np.frombuffer(raw, dtype=np.float64, offset=len(prefix))
        from marl_ros.ros import cdr  # the CDR read here: rclpy's prints a line per bad one

        sig, data_offset, data = cdr.float64_multiarray(raw)
        record, data = self._record_of(sig, data_offset, data)
        split = len(raw) - 8 * record.total
        if split > 0 and raw[split:] == data.tobytes() and \
                len(self._serialized) < self.MAX_LAYOUTS:
            self._serialized[len(raw)] = (raw[:split], record)
        return record, data


#: The process's reader: one, so that every codec of the process shares the layouts validated
#: so far and gets the same Record for the same layout (bounded, see RecordReader).
READER = RecordReader()
read_record = READER.read


def require_fields(record: Record, wanted: Sequence[str], what: str) -> None:
    """MalformedMessage unless the record's fields start with `wanted`."""
    names = record.names
    if names[:len(wanted)] != tuple(wanted):
        raise MalformedMessage("layout", f"{what} fields must start with "
                                         f"{', '.join(wanted)}; got {', '.join(names)}")


def check_elements(field: Field, expected: Sequence[str], what: str) -> None:
    """MalformedMessage if the field names its elements and they are not `expected`."""
    if field.elements and tuple(field.elements) != tuple(expected):
        raise MalformedMessage("layout", f"{what} field {field.name!r} names "
                                         f"{', '.join(field.elements)}, expected "
                                         f"{', '.join(expected)}")


def exact_ids(values: np.ndarray, names: Sequence[str], what: str) -> list[int]:
    """`values` as non-negative integers (ids); MalformedMessage naming the first that is
    not one."""
    out = []
    for name, v in zip(names, values.tolist(), strict=True):
        if not (0.0 <= v < MAX_EXACT_INT) or v != math.floor(v):
            raise MalformedMessage("value", f"{what} {name} must be a non-negative integer, "
                                            f"got {v!r}")
        out.append(int(v))
    return out
