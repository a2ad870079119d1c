"""Message definitions as rosbag2 stores them in MCAP schemas, and message classes by type name.

rosbag2 (`rosbag2_cpp::LocalMessageDefinitionSource`) stores the *complete* definition of a type:
the type's own `.msg` text first, then every type it depends on, recursively and each once, each
preceded by a line of 80 `=` and a line `MSG: pkg/Type` (the name as the field declares it, with
the package prefixed when the field omits it). Dependencies are visited in sorted order, depth
first. When no `.msg` exists, the `.idl` files are used the same way (`IDL: pkg/msg/Type`, the
root also preceded by its delimiter) and the encoding is `ros2idl`. We reproduce that text byte
for byte so that tools that compare or cache schemas treat our files like rosbag2's.

The `.msg` files are looked up under `<prefix>/share/<pkg>/<msg|srv|action>/` for every prefix in
`AMENT_PREFIX_PATH` (a sourced install) and then `sys.prefix` (the Jazzy wheels install them into
the virtual environment's `share/`).
"""

from __future__ import annotations

import importlib
import os
import re
import sys
from dataclasses import dataclass
from functools import cache
from pathlib import Path

DELIMITER = "=" * 80 + "\n"

# Field types in .msg text ("foo_msgs/Bar" in "foo_msgs/Bar[] bar"), as rosbag2 matches them.
_MSG_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
# Included types in .idl text ("foo_msgs/msg/Bar" in `#include "foo_msgs/msg/Bar.idl"`).
_IDL_INCLUDE = re.compile(r"(?:^|\n)#include\s+(?:\"|<)([a-zA-Z0-9_/]+)\.idl(?:\"|>)")
_PRIMITIVES = frozenset(
    "bool byte char float32 float64 int8 uint8 int16 uint16 int32 uint32 int64 uint64 string"
    .split()
)
_NAME = r"[a-zA-Z][a-zA-Z0-9_]*"
_TYPE_NAME = re.compile(rf"^({_NAME})/(?:({_NAME})/)?({_NAME})$")
_MAX_DEPTH = 50


@dataclass(frozen=True)
class MessageDefinition:
    """A schema as rosbag2 writes it: `encoding` is `ros2msg`, `ros2idl` or `unknown`."""

    type_name: str
    encoding: str
    text: str


class DefinitionNotFound(LookupError):
    """No .msg or .idl file for a type in any known prefix."""


def split_type_name(type_name: str) -> tuple[str, str, str]:
    """`"std_msgs/msg/String"` or `"std_msgs/String"` -> `("std_msgs", "msg", "String")`."""
    match = _TYPE_NAME.match(type_name)
    if match is None:
        raise ValueError(f"not a ROS type name (pkg/msg/Type): {type_name!r}")
    package, namespace, name = match.groups()
    return package, namespace or "msg", name


def share_prefixes() -> list[Path]:
    """Install prefixes whose `share/` may hold interface files, in lookup order."""
    prefixes = [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes.append(Path(sys.prefix))
    return prefixes


@cache
def _definition_file(type_name: str, extension: str) -> str:
    package, namespace, name = split_type_name(type_name)
    for prefix in share_prefixes():
        path = prefix / "share" / package / namespace / f"{name}{extension}"
        if path.is_file():
            return path.read_text(encoding="utf-8")
    raise DefinitionNotFound(type_name)


def _msg_dependencies(text: str, package: str) -> list[str]:
    deps = set()
    for match in _MSG_FIELD_TYPE.finditer(text):
        field_type = match.group(1)
        if field_type in _PRIMITIVES:
            continue
        deps.add(field_type if "/" in field_type else f"{package}/{field_type}")
    return sorted(deps)


def _full_text(root: str, extension: str, tag: str) -> str:
    seen: set[str] = set()

    def append(type_name: str, depth: int) -> str:
        if depth <= 0:
            raise RecursionError(f"definition of {root} nests deeper than {_MAX_DEPTH} levels")
        text = _definition_file(type_name, extension)
        package = split_type_name(type_name)[0]
        if extension == ".msg":
            deps = _msg_dependencies(text, package)
        else:
            deps = sorted(set(_IDL_INCLUDE.findall(text)))
        for dep in deps:
            if dep not in seen:
                seen.add(dep)
                text += "\n" + DELIMITER + f"{tag}: {dep}\n" + append(dep, depth - 1)
        return text

    return append(root, _MAX_DEPTH)


@cache
def message_definition(type_name: str) -> MessageDefinition:
    """The complete definition of `type_name` (`pkg/msg/Type`) in rosbag2's form."""
    try:
        return MessageDefinition(type_name, "ros2msg", _full_text(type_name, ".msg", "MSG"))
    except DefinitionNotFound:
        pass
    try:
        text = DELIMITER + f"IDL: {type_name}\n" + _full_text(type_name, ".idl", "IDL")
        return MessageDefinition(type_name, "ros2idl", text)
    except (DefinitionNotFound, ValueError):
        return MessageDefinition(type_name, "unknown", "")


@cache
def message_class(type_name: str) -> type:
    """The Python message class of `pkg/msg/Type`; LookupError naming the type if absent."""
    package, namespace, name = split_type_name(type_name)
    try:
        module = importlib.import_module(f"{package}.{namespace}")
        return getattr(module, name)
    except (ImportError, AttributeError) as err:
        raise LookupError(f"message type {type_name} is not installed ({err})") from None
