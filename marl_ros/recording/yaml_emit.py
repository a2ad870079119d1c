"""A small block-style YAML emitter laid out like yaml-cpp's, which rosbag2 uses for
`metadata.yaml` and for the `offered_qos_profiles` strings. Any YAML reader accepts the output;
matching the layout keeps our files diffable against rosbag2's."""

from __future__ import annotations

import json
import re
from typing import Any

_PLAIN = re.compile(r"^[A-Za-z_/.][A-Za-z0-9_/.\-]*$")
_RESERVED = {"true", "false", "yes", "no", "on", "off", "null", "~", "y", "n"}


def scalar(value: Any) -> str:
    """One YAML scalar: plain when unambiguous, else double-quoted."""
    if value is None:
        return "~"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    text = str(value)
    if _PLAIN.match(text) and text.lower() not in _RESERVED:
        return text
    return json.dumps(text, ensure_ascii=False)


def _lines(value: Any, indent: int) -> list[str]:
    pad = " " * indent
    if isinstance(value, dict):
        if not value:
            return [pad + "{}"]
        out = []
        for key, item in value.items():
            if isinstance(item, dict) and item or isinstance(item, list):
                out.append(f"{pad}{scalar(key)}:")
                out.extend(_lines(item, indent + 2))
            else:
                out.append(f"{pad}{scalar(key)}: {scalar(item) if item != {} else '{}'}")
        return out
    if isinstance(value, list):
        if not value:
            return [pad + "[]"]
        out = []
        for item in value:
            inner = _lines(item, indent + 2)
            out.append(f"{pad}- {inner[0][indent + 2:]}")
            out.extend(inner[1:])
        return out
    return [pad + scalar(value)]


def emit(value: Any) -> str:
    """Block YAML text of nested dicts, lists and scalars, ending with a newline."""
    return "\n".join(_lines(value, 0)) + "\n"
