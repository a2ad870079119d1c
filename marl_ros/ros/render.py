"""Readable text of the contract's messages, for `marl-ros topic echo`: named fields for a
record layout, a labelled matrix for Omega, YAML-like text for any other ROS message. Layouts
that break the convention are shown, with the reason, rather than refused."""

from __future__ import annotations

import array
import math
from typing import Any

import numpy as np
from std_msgs.msg import Float64MultiArray

from marl_ros.ros.messages import MASK_PREFIX, decode_omega
from marl_ros.ros.records import MalformedMessage, read_record


def _fmt_value(v: float) -> str:
    if math.isfinite(v) and v == math.floor(v) and abs(v) < 1e15:
        return str(int(v))
    return f"{v:.6g}"


def describe_multiarray(msg: Float64MultiArray) -> str:
    """Readable text of a Float64MultiArray: named fields for a record layout, a labelled
    matrix for a 2-D array, the raw layout and data otherwise (layouts that break the
    convention are shown, with the reason, rather than refused)."""
    dims = msg.layout.dim
    data = np.frombuffer(msg.data, dtype=np.float64) if len(msg.data) else np.zeros(0)
    if len(dims) == 2 and dims[0].stride == dims[0].size * dims[1].size and \
            dims[1].stride == dims[1].size and dims[0].stride != dims[0].size:
        try:
            omega, names = decode_omega(msg)
        except MalformedMessage as err:
            return f"(not a valid 2-D array: {err.reason})\n{_raw(msg, data)}"
        width = max(len(n) for n in names)
        lines = [f"{dims[0].label} x {dims[1].label}:"]
        for name, row in zip(names, omega, strict=True):
            lines.append(f"  {name:>{width}}: " + "  ".join(f"{v: .6g}" for v in row))
        return "\n".join(lines)
    try:
        record, data = read_record(msg)
    except MalformedMessage as err:
        return f"(not a record layout: {err.reason})\n{_raw(msg, data)}"
    lines = []
    for f, values in zip(record.fields, record.split(data).values(), strict=True):
        vals = values.tolist()
        if f.elements and not f.name.startswith(MASK_PREFIX):
            body = "  ".join(f"{e}={_fmt_value(v)}" for e, v in zip(f.elements, vals,
                                                                    strict=True))
        elif f.elements:  # masks: which indices are legal, by name
            body = "  ".join(f"{e}={'legal' if v == 1.0 else 'illegal' if v == 0.0 else v}"
                             for e, v in zip(f.elements, vals, strict=True))
        else:
            body = "[" + ", ".join(_fmt_value(v) for v in vals) + "]"
        lines.append(f"{f.name}: {body}")
    return "\n".join(lines)


def _raw(msg: Float64MultiArray, data: np.ndarray) -> str:
    dims = ", ".join(f"{d.label!r} size {d.size} stride {d.stride}" for d in msg.layout.dim)
    return (f"layout: [{dims}] data_offset {msg.layout.data_offset}\n"
            f"data: [{', '.join(_fmt_value(v) for v in data.tolist())}]")


def message_to_text(msg: Any, indent: str = "") -> str:
    """Any ROS message as YAML-like text (for types without a record layout)."""
    if isinstance(msg, Float64MultiArray):
        return describe_multiarray(msg)
    if not hasattr(msg, "get_fields_and_field_types"):
        return f"{indent}{msg!r}"
    lines = []
    for name in msg.get_fields_and_field_types():
        value = getattr(msg, name)
        if hasattr(value, "get_fields_and_field_types"):
            lines.append(f"{indent}{name}:")
            lines.append(message_to_text(value, indent + "  "))
        elif isinstance(value, array.array | list | tuple | np.ndarray):
            lines.append(f"{indent}{name}: [{', '.join(str(v) for v in value)}]")
        else:
            lines.append(f"{indent}{name}: {value}")
    return "\n".join(lines)
