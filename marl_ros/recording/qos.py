"""QoS profiles the way rosbag2 (Jazzy, metadata version 9) records and replays them.

A topic's `offered_qos_profiles` are the profiles of its publishers when the recorder subscribed.
In MCAP channel metadata they are a YAML *string* (what yaml-cpp's `Dump` of the sequence gives);
in `metadata.yaml` (version 9) the same sequence is embedded as YAML. Policies are written by name
(`keep_last`, `reliable`, `transient_local`, `automatic`, ...); older files (version <= 8) wrote
the rmw enum integers, which `parse_offered_qos` also accepts.

Recording requests what all offers can satisfy (reliable only if every publisher is reliable,
transient-local only if every publisher is), as rosbag2's `Rosbag2QoS::adapt_request_to_offers`
does; replay offers the recorded profile when all publishers agreed, else the default.
"""

from __future__ import annotations

from typing import Any

import yaml

from marl_ros.recording.yaml_emit import emit

# rmw enum values (rmw/types.h) and the names rmw_qos_*_policy_to_str gives them.
_HISTORY = {0: "system_default", 1: "keep_last", 2: "keep_all", 3: "unknown"}
_RELIABILITY = {0: "system_default", 1: "reliable", 2: "best_effort", 3: "unknown",
                4: "best_available"}
_DURABILITY = {0: "system_default", 1: "transient_local", 2: "volatile", 3: "unknown",
               4: "best_available"}
_LIVELINESS = {0: "system_default", 1: "automatic", 3: "manual_by_topic", 4: "unknown",
               5: "best_available"}
_POLICIES = {"history": _HISTORY, "reliability": _RELIABILITY, "durability": _DURABILITY,
             "liveliness": _LIVELINESS}
_DURATIONS = ("deadline", "lifespan", "liveliness_lease_duration")
INFINITE_NS = 9223372036854775807  # RMW_DURATION_INFINITE


def _duration(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def profile_to_dict(qos: Any) -> dict[str, Any]:
    """An rclpy `QoSProfile` (e.g. from `get_publishers_info_by_topic`) as rosbag2 writes it."""
    return {
        "history": _HISTORY.get(int(qos.history), "unknown"),
        "depth": int(qos.depth),
        "reliability": _RELIABILITY.get(int(qos.reliability), "unknown"),
        "durability": _DURABILITY.get(int(qos.durability), "unknown"),
        "deadline": _duration(qos.deadline.nanoseconds),
        "lifespan": _duration(qos.lifespan.nanoseconds),
        "liveliness": _LIVELINESS.get(int(qos.liveliness), "unknown"),
        "liveliness_lease_duration": _duration(qos.liveliness_lease_duration.nanoseconds),
        "avoid_ros_namespace_conventions": bool(qos.avoid_ros_namespace_conventions),
    }


def dump_offered_qos(profiles: list[dict[str, Any]]) -> str:
    """The channel-metadata string: yaml-cpp's `Dump` of the sequence (no trailing newline)."""
    return emit(list(profiles)).rstrip("\n")


def _normalise(profile: dict[str, Any]) -> dict[str, Any]:
    out = dict(profile)
    for key, names in _POLICIES.items():
        value = out.get(key, "system_default")
        if isinstance(value, int) and not isinstance(value, bool):
            value = names.get(value, "unknown")
        out[key] = str(value)
    for key in _DURATIONS:
        value = out.get(key) or {"sec": INFINITE_NS // 10**9, "nsec": INFINITE_NS % 10**9}
        out[key] = {"sec": int(value.get("sec", 0)), "nsec": int(value.get("nsec", 0))}
    out["depth"] = int(out.get("depth", 0))
    out["avoid_ros_namespace_conventions"] = bool(out.get("avoid_ros_namespace_conventions"))
    return out


def parse_offered_qos(text: str | list[Any] | None) -> list[dict[str, Any]]:
    """Profiles from channel metadata or metadata.yaml (names or rmw integers); [] if none."""
    if text in (None, ""):
        return []
    data = yaml.safe_load(text) if isinstance(text, str) else text
    if not isinstance(data, list):
        raise ValueError(f"offered_qos_profiles is not a YAML sequence: {text!r:.80}")
    return [_normalise(p) for p in data if isinstance(p, dict)]


def _to_ns(duration: dict[str, int]) -> int:
    return int(duration["sec"]) * 1_000_000_000 + int(duration["nsec"])


def request_for_offers(offers: list[dict[str, Any]], depth: int) -> Any:
    """Subscription QoS compatible with every offered profile (rosbag2's adaptation)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    reliable = bool(offers) and all(p["reliability"] == "reliable" for p in offers)
    latched = bool(offers) and all(p["durability"] == "transient_local" for p in offers)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def offer_for_replay(recorded: list[dict[str, Any]], depth: int) -> Any:
    """Publisher QoS for replay: the recorded offer if all publishers agreed, else the default
    (reliable, volatile); history is always keep-last `depth` (history is local to a publisher).
    """
    from rclpy.duration import Duration
    from rclpy.qos import (
        DurabilityPolicy,
        HistoryPolicy,
        LivelinessPolicy,
        QoSProfile,
        ReliabilityPolicy,
    )

    profile = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth)
    if not recorded:
        return profile
    keys = ("reliability", "durability", "deadline", "liveliness", "liveliness_lease_duration")
    first = recorded[0]
    if any(any(p[k] != first[k] for k in keys) for p in recorded[1:]):
        return profile
    by_name = {v: k for k, v in _RELIABILITY.items()}
    if first["reliability"] in ("reliable", "best_effort"):
        profile.reliability = ReliabilityPolicy(by_name[first["reliability"]])
    by_name = {v: k for k, v in _DURABILITY.items()}
    if first["durability"] in ("transient_local", "volatile"):
        profile.durability = DurabilityPolicy(by_name[first["durability"]])
    by_name = {v: k for k, v in _LIVELINESS.items()}
    if first["liveliness"] in ("automatic", "manual_by_topic"):
        profile.liveliness = LivelinessPolicy(by_name[first["liveliness"]])
    for key in ("deadline", "lifespan", "liveliness_lease_duration"):
        ns = _to_ns(first[key])
        if 0 < ns < INFINITE_NS:
            setattr(profile, key, Duration(nanoseconds=ns))
    return profile
