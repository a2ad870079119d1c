"""Validated parameters, described once: type, default, allowed range and meaning.

The domains (`marl_ros.sims`), the learners and the nodes all describe their parameters with
`ParamSpec`, so a bad value is refused with the same message wherever it comes from (a keyword,
a config file or `--ros-args -p`), and the nodes' ROS parameter descriptors (type, range,
description) are made from the same description. Pure Python: no ROS import.
"""

from __future__ import annotations

import math
import numbers
import os
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any


def _is_bool(value: Any) -> bool:
    """A Python or numpy bool. numpy is not imported for this (the command line builds its
    parsers from these specs without it): a numpy bool exists only once numpy is loaded."""
    numpy = sys.modules.get("numpy")
    return isinstance(value, bool) or (numpy is not None and isinstance(value, numpy.bool_))


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: `kind` is bool, int, float, str or list (of strings)."""

    name: str
    kind: type
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False  # the range excludes `low`
    choices: tuple[str, ...] = ()  # for str: the allowed values (empty: any string)
    nonempty: bool = False  # for str: refuse ""

    def range_text(self) -> str:
        """The allowed values in words, as error messages and ROS descriptors show them."""
        if self.kind is bool:
            return "true or false"
        if self.kind is list:
            return "a list of strings"
        if self.kind is str:
            if self.choices:
                return "one of " + ", ".join(repr(c) for c in self.choices)
            return "a string"
        kind = "an integer" if self.kind is int else "a number"
        low = "-inf" if self.low is None else self._bound_text(self.low)
        high = "inf" if self.high is None else self._bound_text(self.high)
        left = "(" if self.low_open or self.low is None else "["
        right = ")" if self.high is None else "]"
        return f"{kind} in {left}{low}, {high}{right}"

    def _bound_text(self, bound: float) -> str:
        """A bound as written: an integer's exactly (4294967295, not 4.29497e+09)."""
        if self.kind is int and float(bound).is_integer():
            return str(int(bound))
        return f"{bound:g}"

    def validate(self, value: Any) -> Any:
        """`value` converted to `kind`; ValueError naming the parameter and its range if it is
        not allowed (bools are not numbers here, NaN and inf are never allowed)."""
        problem = f"parameter '{self.name}' must be {self.range_text()}, got {value!r}"
        if self.kind is bool:
            if _is_bool(value):
                return bool(value)
            raise ValueError(problem)
        if self.kind is list:
            if isinstance(value, list | tuple) and all(isinstance(v, str) for v in value):
                return [str(v) for v in value]
            raise ValueError(problem)
        if self.kind is str:
            if isinstance(value, os.PathLike):
                value = os.fspath(value)
            if (
                not isinstance(value, str)
                or (self.choices and value not in self.choices)
                or (self.nonempty and not value)
            ):
                raise ValueError(problem)
            return value
        if _is_bool(value) or not isinstance(value, numbers.Real):
            raise ValueError(problem)
        if self.kind is int:
            if not isinstance(value, numbers.Integral):
                raise ValueError(problem)
            value = int(value)
        else:
            value = float(value)
            if not math.isfinite(value):
                raise ValueError(problem)
        if self.low is not None and (value < self.low or (self.low_open and value == self.low)):
            raise ValueError(problem)
        if self.high is not None and value > self.high:
            raise ValueError(problem)
        return value


def validate_all(
    specs: Iterable[ParamSpec], given: Mapping[str, Any], owner: str
) -> dict[str, Any]:
    """Every parameter of `specs`, defaults filled in and each given value validated; unknown
    names are refused with the list of valid ones (`owner` says whose parameters they are,
    e.g. "domain 'pst'")."""
    known = {p.name: p for p in specs}
    unknown = sorted(set(given) - set(known))
    if unknown:
        raise ValueError(
            f"unknown parameter{'s' if len(unknown) > 1 else ''} "
            f"{', '.join(repr(u) for u in unknown)} for {owner}; "
            f"valid parameters: {', '.join(known) or '(none)'}"
        )
    return {
        name: p.validate(given[name]) if name in given else p.default for name, p in known.items()
    }
