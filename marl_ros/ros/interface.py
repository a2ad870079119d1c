"""The topic contract of marl_ros: every topic name, message type, QoS profile and layout, with
the functions that encode and decode them. No other module spells a topic name; `msg_docs/`
documents what is defined here, for people who write their own simulator or learner.

Only std_msgs and geometry_msgs are used. Vectors travel as `std_msgs/Float64MultiArray` in a
*record layout* that describes itself:

- `layout.dim[k]` is field k of the record; its `label` is the field name, optionally followed
  by the names of its elements in brackets: `state[row,col]`, `mask.vertical[up,stay,down]`;
- `size` is the field's number of elements (the number of names when names are given) and
  `stride` equals `size` (each field is a contiguous 1-D block);
- the fields follow each other in `data` in the order of the dims; `data_offset` is 0, so
  `len(data)` is the sum of the sizes.

Integers (ids, indices, flags) are float64 values with no fractional part (exact up to 2^53).

Omega is the exception: a true 2-D array in the standard MultiArrayLayout (dim 0 = rows, size N,
stride N*N; dim 1 = columns, size N, stride N; row-major data).

Decoding validates everything a message claims and raises `MalformedMessage` with a reason that
names the problem (and a `kind` for counting); a node that gets one counts it, logs it once per
kind and never applies it.
"""

from __future__ import annotations

import array
import json
import math
import re
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension, MultiArrayLayout, String

# ----- topic names (relative, so that `-r __ns:=/sim3` moves a sim's topics) -------------------

OBSERVATION = "observation"
COMMAND = "command"
SIM_INFO = "sim_info"
POSE = "pose"
CONTROLS = "controls"
CONTROLS_WRENCH = "controls_wrench"
OMEGA = "omega"
OMEGA_ABS_SUM = "omega_abs_sum"
LEARNER_STATS = "learner_stats"
EPISODES = "episodes"

# ----- QoS ---------------------------------------------------------------------------------------

#: observation and command: every message matters (lockstep waits for it); a deep history lets a
#: recorder that is briefly slower than a fast lockstep loop catch up.
STEP_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=100,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
)
#: the latest value is what counts, and a late subscriber gets it at once (Omega, sim_info).
LATCHED_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
#: how the learner reads sim_info: latched like the writer, but a few samples deep, so that
#: another publisher on the topic cannot evict the sim's info before the executor takes it.
INFO_READER_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
#: finished episodes: a late subscriber gets the recent ones (up to 1000) when it joins.
HISTORY_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1000,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
#: statistics, pose and controls: a stream for people and plots.
STREAM_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=100,
    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
)


@dataclass(frozen=True)
class TopicSpec:
    """One topic of the contract (see msg_docs/<name>.md)."""

    name: str  # relative name
    type_name: str  # ROS type, "pkg/msg/Type"
    msg_class: type
    qos: QoSProfile
    publisher: str
    subscribers: str
    rate: str
    summary: str

    @property
    def doc(self) -> str:
        return f"msg_docs/{self.name}.md"


_F64MA = "std_msgs/msg/Float64MultiArray"

TOPICS: tuple[TopicSpec, ...] = (
    TopicSpec(OBSERVATION, _F64MA, Float64MultiArray, STEP_QOS, "sim", "learner",
              "one per sim step (lockstep: as fast as the learner answers; realtime: rate_hz), "
              "re-sent after resend_timeout without an answer",
              "what the learner needs after one step: ids, flags, state, rewards per "
              "sub-action, legal-index masks"),
    TopicSpec(COMMAND, _F64MA, Float64MultiArray, STEP_QOS, "learner", "sim",
              "one per observation that needs an action",
              "the composite action answering one observation: one index per sub-action"),
    TopicSpec(SIM_INFO, "std_msgs/msg/String", String, LATCHED_QOS, "sim", "learner",
              "once at start (transient local)",
              "JSON description of the simulator: domain, parameters, discount, sub-actions "
              "and what their indices mean, state labels"),
    TopicSpec(POSE, "geometry_msgs/msg/PoseStamped", PoseStamped, STREAM_QOS, "helicopter sim",
              "viewers, recorder", "one per helicopter step and reset",
              "the helicopter's position and orientation in the world (NED)"),
    TopicSpec(CONTROLS, _F64MA, Float64MultiArray, STREAM_QOS, "helicopter sim",
              "plots, recorder", "one per helicopter step",
              "the physical control values applied for a command"),
    TopicSpec(CONTROLS_WRENCH, "geometry_msgs/msg/WrenchStamped", WrenchStamped, STREAM_QOS,
              "helicopter sim", "plots, recorder", "one per helicopter step",
              "the same controls as a geometry_msgs view (torque = cyclic and rudder, force.z "
              "= collective)"),
    TopicSpec(OMEGA, _F64MA, Float64MultiArray, LATCHED_QOS, "learner", "anyone",
              "every publish_every learner steps, at start and at the end (transient local)",
              "the N x N relationship matrix Omega (2-D)"),
    TopicSpec(OMEGA_ABS_SUM, "std_msgs/msg/Float64", Float64, LATCHED_QOS, "learner", "anyone",
              "with omega", "the sum of |Omega| entries (the paper's Fig. 3)"),
    TopicSpec(LEARNER_STATS, _F64MA, Float64MultiArray, STREAM_QOS, "learner",
              "marl-ros launch, anyone", "stats_rate_hz (default 2 Hz) and at the end",
              "steps, episodes, steps per second, TD error, returns, rejected messages"),
    TopicSpec(EPISODES, _F64MA, Float64MultiArray, HISTORY_QOS, "learner",
              "marl-ros launch, anyone", "one per finished episode",
              "the return and length of each finished episode, per sim stream"),
)

TOPIC_BY_NAME: dict[str, TopicSpec] = {t.name: t for t in TOPICS}


def topic_spec(topic: str) -> TopicSpec | None:
    """The spec of `topic` given relative (`observation`) or resolved in any namespace
    (`/sim1/observation`); None for topics that are not ours."""
    return TOPIC_BY_NAME.get(topic.rstrip("/").rsplit("/", 1)[-1])


def namespaced(namespace: str, topic: str) -> str:
    """`topic` under `namespace` ('' keeps it relative to the node's own namespace)."""
    namespace = namespace.strip()
    if not namespace or namespace == "/":
        return topic if namespace == "" else "/" + topic
    return namespace.rstrip("/") + "/" + topic


# ----- malformed messages ----------------------------------------------------------------------


class MalformedMessage(ValueError):
    """A message that breaks the contract. `kind` groups reasons for counting: layout, length,
    non-finite, value, index, session, stale, unknown-step."""

    def __init__(self, kind: str, reason: str) -> None:
        super().__init__(reason)
        self.kind = kind
        self.reason = reason


class Rejections:
    """Counts rejected messages per kind; `add` says whether this kind is new (log it then, and
    summarise the counts later: a flood of garbage never floods the log)."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}

    def add(self, kind: str) -> bool:
        n = self.counts.get(kind, 0) + 1
        self.counts[kind] = n
        return n == 1

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def summary(self) -> str:
        if not self.counts:
            return "none"
        return ", ".join(f"{k}: {v}" for k, v in sorted(self.counts.items()))


# ----- record layouts ----------------------------------------------------------------------------

_LABEL = re.compile(r"^([A-Za-z_][A-Za-z0-9_.]*)(?:\[([^\[\]]*)\])?$")
_MAX_EXACT_INT = 2.0**53


@dataclass(frozen=True)
class Field:
    """One field of a record: a name, a size and optionally one name per element."""

    name: str
    size: int
    elements: tuple[str, ...] = ()

    @property
    def label(self) -> str:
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
        return {f.name: data[self.offsets[f.name]:self.offsets[f.name] + f.size]
                for f in self.fields}


def layout_signature(msg: Float64MultiArray) -> tuple[tuple[str, int, int], ...]:
    return tuple((d.label, d.size, d.stride) for d in msg.layout.dim)


_record_cache: dict[tuple[tuple[str, int, int], ...], Record] = {}


# Serialized messages already seen to be valid records: length -> (prefix, record). A message
# with the same length and prefix has the same layout, so only its values need checking.
_serialized_cache: dict[int, tuple[bytes, Record]] = {}


def read_record(msg: Any) -> tuple[Record, np.ndarray]:
    """The record layout a Float64MultiArray announces and its data as a float64 array
    (a view, do not modify); MalformedMessage if the layout is not a record layout or does not
    match the data. `msg` is a message or its serialized bytes (a raw subscription's)."""
    if isinstance(msg, bytes):
        return _read_serialized(msg)
    if not isinstance(msg, Float64MultiArray):
        raise MalformedMessage("layout", f"expected std_msgs/Float64MultiArray, got "
                                         f"{type(msg).__name__}")
    if msg.layout.data_offset != 0:
        raise MalformedMessage("layout", f"data_offset must be 0, got "
                                         f"{msg.layout.data_offset}")
    sig = layout_signature(msg)
    record = _record_cache.get(sig)
    if record is None:
        if not sig:
            raise MalformedMessage("layout", "the layout has no dimensions (a record layout "
                                             "names its fields in layout.dim)")
        fields = []
        seen = set()
        for label, size, stride in sig:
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
        record = Record(fields)
        if len(_record_cache) < 256:
            _record_cache[sig] = record
    data = np.frombuffer(msg.data, dtype=np.float64) if len(msg.data) else np.zeros(0)
    if data.shape[0] != record.total:
        raise MalformedMessage("length", f"the layout announces {record.total} values, the "
                                         f"data has {data.shape[0]}")
    return record, data


def _read_serialized(raw: bytes) -> tuple[Record, np.ndarray]:
    cached = _serialized_cache.get(len(raw))
    if cached is not None and raw.startswith(cached[0]):
        prefix, record = cached
        return record, np.frombuffer(raw, dtype=np.float64, offset=len(prefix))
    from rclpy.serialization import deserialize_message

    try:
        msg = deserialize_message(raw, Float64MultiArray)
    except Exception as err:  # noqa: BLE001 - whatever the deserializer dislikes
        raise MalformedMessage("layout", f"not a serialized Float64MultiArray: {err}") from None
    record, data = read_record(msg)
    split = len(raw) - 8 * record.total
    if split > 0 and raw[split:] == data.tobytes() and len(_serialized_cache) < 256:
        _serialized_cache[len(raw)] = (raw[:split], record)
    return record, data


def _require_fields(record: Record, wanted: Sequence[str], what: str) -> None:
    names = record.names
    if names[:len(wanted)] != tuple(wanted):
        raise MalformedMessage("layout", f"{what} fields must start with "
                                         f"{', '.join(wanted)}; got {', '.join(names)}")


def _check_elements(field: Field, expected: Sequence[str], what: str) -> None:
    if field.elements and tuple(field.elements) != tuple(expected):
        raise MalformedMessage("layout", f"{what} field {field.name!r} names "
                                         f"{', '.join(field.elements)}, expected "
                                         f"{', '.join(expected)}")


def _ids(values: np.ndarray, names: Sequence[str], what: str) -> list[int]:
    out = []
    for name, v in zip(names, values.tolist(), strict=True):
        if not (0.0 <= v < _MAX_EXACT_INT) or v != math.floor(v):
            raise MalformedMessage("value", f"{what} {name} must be a non-negative integer, "
                                            f"got {v!r}")
        out.append(int(v))
    return out


# ----- observation (sim -> learner) --------------------------------------------------------------

OBS_HEADER = ("session", "episode", "step", "terminal", "truncated")
MASK_PREFIX = "mask."


@dataclass(frozen=True)
class ObservationSpec:
    """The shape of a stream of observations: fixed for the life of a simulator."""

    state_labels: tuple[str, ...]
    sub_action_names: tuple[str, ...]
    sub_action_sizes: tuple[int, ...]
    sub_action_choices: tuple[tuple[str, ...], ...] = ()

    @property
    def n_sub_actions(self) -> int:
        return len(self.sub_action_sizes)

    @property
    def state_dim(self) -> int:
        return len(self.state_labels)

    def same_shape(self, other: ObservationSpec) -> bool:
        return (self.state_dim == other.state_dim
                and self.sub_action_sizes == other.sub_action_sizes)

    def describe(self) -> str:
        subs = ", ".join(f"{n} ({s})" for n, s in zip(self.sub_action_names,
                                                      self.sub_action_sizes, strict=True))
        return f"state of {self.state_dim} ({', '.join(self.state_labels)}); sub-actions {subs}"


@dataclass
class Observation:
    """One decoded observation. `rewards` are those of the step that led to `state` (zeros at
    step 0); `masks[i][a]` is True when index a of sub-action i is legal in `state`."""

    session: int
    episode: int
    step: int
    terminal: bool
    truncated: bool
    state: np.ndarray
    rewards: np.ndarray
    substituted: np.ndarray
    masks: list[np.ndarray]
    spec: ObservationSpec

    @property
    def key(self) -> tuple[int, int, int]:
        return (self.session, self.episode, self.step)

    @property
    def done(self) -> bool:
        return self.terminal or self.truncated


class ObservationEncoder:
    """Builds observation messages for one simulator (the layout is computed once)."""

    def __init__(self, spec: ObservationSpec) -> None:
        self.spec = spec
        n = spec.n_sub_actions
        if len(spec.sub_action_names) != n or n == 0:
            raise ValueError("an observation spec needs one name per sub-action")
        choices = spec.sub_action_choices or ((),) * n
        fields = [
            Field("header", len(OBS_HEADER), OBS_HEADER),
            Field("state", spec.state_dim, spec.state_labels),
            Field("reward", n, spec.sub_action_names),
            Field("substituted", n, spec.sub_action_names),
        ]
        for name, size, ch in zip(spec.sub_action_names, spec.sub_action_sizes, choices,
                                  strict=True):
            fields.append(Field(MASK_PREFIX + name, size, tuple(ch)))
        self.record = Record(fields)
        self._buf = np.zeros(self.record.total)
        self._state_at = self.record.offsets["state"]
        self._reward_at = self.record.offsets["reward"]
        self._subst_at = self.record.offsets["substituted"]
        self._mask_at = self.record.offsets[MASK_PREFIX + spec.sub_action_names[0]]

    def encode(self, session: int, episode: int, step: int, terminal: bool, truncated: bool,
               state: np.ndarray, rewards: np.ndarray | None, masks: Sequence[np.ndarray],
               substituted: Sequence[int] | None = None) -> Float64MultiArray:
        """The observation message. `rewards` None: zeros (the first step of an episode);
        `substituted`: positions of the sub-actions whose index the domain replaced."""
        return self.record.message(self._fill(session, episode, step, terminal, truncated,
                                              state, rewards, masks, substituted))

    def serialize(self, session: int, episode: int, step: int, terminal: bool, truncated: bool,
                  state: np.ndarray, rewards: np.ndarray | None, masks: Sequence[np.ndarray],
                  substituted: Sequence[int] | None = None) -> bytes:
        """The same message, serialized (for `Publisher.publish`, without building it)."""
        return self.record.serialized(self._fill(session, episode, step, terminal, truncated,
                                                 state, rewards, masks, substituted))

    def _fill(self, session: int, episode: int, step: int, terminal: bool, truncated: bool,
              state: np.ndarray, rewards: np.ndarray | None, masks: Sequence[np.ndarray],
              substituted: Sequence[int] | None) -> np.ndarray:
        spec = self.spec
        buf = self._buf
        buf[0:5] = (session, episode, step, float(terminal), float(truncated))
        buf[self._state_at:self._state_at + spec.state_dim] = state
        n = spec.n_sub_actions
        buf[self._reward_at:self._reward_at + n] = 0.0 if rewards is None else rewards
        buf[self._subst_at:self._subst_at + n] = 0.0
        for i in substituted or ():
            buf[self._subst_at + i] = 1.0
        buf[self._mask_at:] = np.concatenate(masks) if n > 1 else masks[0]
        return buf


@dataclass(frozen=True, eq=False)  # hashed by identity (cache keys)
class _ObservationLayout:
    """What a valid observation layout says, worked out once per layout."""

    record: Record
    spec: ObservationSpec
    state: slice
    reward: slice
    substituted: slice | None
    masks: tuple[slice, ...]
    mask_names: tuple[str, ...]


_obs_layout_cache: dict[Record, _ObservationLayout] = {}
# Decoded flags are shared read-only arrays, one set per distinct pattern (as a domain's
# valid_mask() is), so a learner recognises a repeated mask pattern by identity.
_flag_cache: dict[tuple[Any, bytes], tuple[np.ndarray, list[np.ndarray]]] = {}


def _observation_layout(record: Record) -> _ObservationLayout:
    cached = _obs_layout_cache.get(record)
    if cached is not None:
        return cached
    fields = record.fields
    names = record.names
    if len(fields) < 4 or names[:3] != ("header", "state", "reward"):
        raise MalformedMessage("layout", "observation fields must be header, state, reward, "
                                         f"[substituted,] mask.<sub-action>...; got "
                                         f"{', '.join(names)}")
    header, state_f, reward_f = fields[0], fields[1], fields[2]
    if header.size != len(OBS_HEADER):
        raise MalformedMessage("layout", f"observation header has {header.size} elements, "
                                         f"expected {len(OBS_HEADER)} ({', '.join(OBS_HEADER)})")
    _check_elements(header, OBS_HEADER, "observation")
    rest = fields[3:]
    subst_f = None
    if rest and rest[0].name == "substituted":
        subst_f, rest = rest[0], rest[1:]
    n = reward_f.size
    if n < 1:
        raise MalformedMessage("layout", "observation has no rewards (no sub-actions)")
    if len(rest) != n or not all(f.name.startswith(MASK_PREFIX) and len(f.name) >
                                 len(MASK_PREFIX) for f in rest):
        raise MalformedMessage("layout", f"observation has {n} rewards, so it needs {n} mask "
                                         f"fields 'mask.<name>' after them; got "
                                         f"{', '.join(f.name for f in rest) or 'none'}")
    sub_names = tuple(f.name[len(MASK_PREFIX):] for f in rest)
    _check_elements(reward_f, sub_names, "observation")
    if subst_f is not None:
        if subst_f.size != n:
            raise MalformedMessage("layout", f"observation field 'substituted' has "
                                             f"{subst_f.size} elements for {n} sub-actions")
        _check_elements(subst_f, sub_names, "observation")
    if state_f.size < 1:
        raise MalformedMessage("layout", "observation state is empty")
    sizes = tuple(f.size for f in rest)
    if min(sizes) < 1:
        raise MalformedMessage("layout", "a mask field is empty (every sub-action needs at "
                                         "least one index)")
    labels = state_f.elements or tuple(f"s{k}" for k in range(state_f.size))
    spec = ObservationSpec(labels, sub_names, sizes, tuple(f.elements for f in rest))

    def span(f: Field) -> slice:
        at = record.offsets[f.name]
        return slice(at, at + f.size)

    layout = _ObservationLayout(
        record, spec, span(state_f), span(reward_f),
        None if subst_f is None else span(subst_f), tuple(span(f) for f in rest),
        tuple(f.name for f in rest),
    )
    if len(_obs_layout_cache) < 64:
        _obs_layout_cache[record] = layout
    return layout


def decode_observation(msg: Any, expected: ObservationSpec | None = None) -> Observation:
    """Validate and decode an observation; `expected` (the stream's spec so far) also checks
    that the sizes did not change. MalformedMessage names what is wrong."""
    record, data = read_record(msg)
    layout = _observation_layout(record)
    spec = layout.spec
    if expected is not None and expected is not spec and not expected.same_shape(spec):
        raise MalformedMessage("layout", f"observation shape changed: {spec.describe()}, "
                                         f"expected {expected.describe()}")
    if not np.isfinite(data).all():
        bad = [name for name, v in record.split(data).items() if not np.isfinite(v).all()]
        raise MalformedMessage("non-finite", f"observation has NaN or infinite values in "
                                             f"{', '.join(bad)}")
    session, episode, step, terminal, truncated = data[0:5].tolist()
    for name, v in (("session", session), ("episode", episode), ("step", step)):
        if not (0.0 <= v < _MAX_EXACT_INT) or v != math.floor(v):
            raise MalformedMessage("value", f"observation {name} must be a non-negative "
                                            f"integer, got {v!r}")
    for name, v in (("terminal", terminal), ("truncated", truncated)):
        if v != 0.0 and v != 1.0:
            raise MalformedMessage("value", f"observation {name} must be 0 or 1, got {v!r}")
    if terminal == 1.0 and truncated == 1.0:
        raise MalformedMessage("value", "observation is both terminal and truncated")
    # The flags (substituted, masks) take few distinct values: validate each pattern once.
    flag_key = (layout, data[layout.reward.stop:layout.masks[-1].stop].tobytes())
    flags = _flag_cache.get(flag_key)
    if flags is None:
        flags = _check_flags(layout, data)
        if len(_flag_cache) < 4096:
            _flag_cache[flag_key] = flags
    substituted, masks = flags
    return Observation(int(session), int(episode), int(step), terminal == 1.0,
                       truncated == 1.0, data[layout.state].copy(), data[layout.reward].copy(),
                       substituted, list(masks), spec)


def _check_flags(layout: _ObservationLayout, data: np.ndarray) -> tuple[np.ndarray,
                                                                         list[np.ndarray]]:
    flags = data[layout.reward.stop:layout.masks[-1].stop]
    if not ((flags == 0.0) | (flags == 1.0)).all():
        raise MalformedMessage("value", "observation masks and substituted flags must be 0 or "
                                        "1")
    masks = []
    for name, sl in zip(layout.mask_names, layout.masks, strict=True):
        m = data[sl] == 1.0
        if not m.any():
            raise MalformedMessage("value", f"observation {name} allows no index (every "
                                            "sub-action needs a legal index)")
        m.flags.writeable = False
        masks.append(m)
    if layout.substituted is not None:
        substituted = data[layout.substituted] == 1.0
    else:
        substituted = np.zeros(layout.spec.n_sub_actions, dtype=bool)
    substituted.flags.writeable = False
    return substituted, masks


# ----- command (learner -> sim) ------------------------------------------------------------------

CMD_HEADER = ("session", "episode", "step")


@dataclass
class Command:
    session: int
    episode: int
    step: int
    actions: list[int]

    @property
    def key(self) -> tuple[int, int, int]:
        return (self.session, self.episode, self.step)


class CommandEncoder:
    """Builds command messages for one sub-action layout."""

    def __init__(self, sub_action_names: Sequence[str]) -> None:
        self.names = tuple(sub_action_names)
        self.record = Record([Field("header", 3, CMD_HEADER),
                              Field("action", len(self.names), self.names)])
        self._buf = np.zeros(self.record.total)

    def encode(self, session: int, episode: int, step: int,
               actions: Sequence[int] | np.ndarray) -> Float64MultiArray:
        return self.record.message(self._fill(session, episode, step, actions))

    def serialize(self, session: int, episode: int, step: int,
                  actions: Sequence[int] | np.ndarray) -> bytes:
        """The same message, serialized (for `Publisher.publish`, without building it)."""
        return self.record.serialized(self._fill(session, episode, step, actions))

    def _fill(self, session: int, episode: int, step: int,
              actions: Sequence[int] | np.ndarray) -> np.ndarray:
        buf = self._buf
        buf[0:3] = (session, episode, step)
        buf[3:] = actions
        return buf


def decode_command(msg: Any, sub_action_names: Sequence[str],
                   sub_action_sizes: Sequence[int]) -> Command:
    """Validate and decode a command for a sim with these sub-actions (count, and every index
    an integer in range; whether an index is legal in the current state is the sim's
    business)."""
    record, data = read_record(msg)
    _require_fields(record, ("header", "action"), "command")
    if len(record.fields) != 2:
        raise MalformedMessage("layout", f"command fields must be header, action; got "
                                         f"{', '.join(record.names)}")
    header, action = record.fields
    if header.size != 3:
        raise MalformedMessage("layout", f"command header has {header.size} elements, expected "
                                         f"3 ({', '.join(CMD_HEADER)})")
    _check_elements(header, CMD_HEADER, "command")
    n = len(sub_action_sizes)
    if action.size != n:
        raise MalformedMessage("length", f"command has {action.size} sub-action indices, this "
                                         f"sim has {n} ({', '.join(sub_action_names)})")
    _check_elements(action, sub_action_names, "command")
    return _command_from_values(data.tolist(), sub_action_names, sub_action_sizes)


def _command_from_values(values: list[float], names: Sequence[str],
                         sizes: Sequence[int]) -> Command:
    if not all(map(math.isfinite, values)):
        raise MalformedMessage("non-finite", "command has NaN or infinite values")
    ids = values[:3]
    for name, v in zip(CMD_HEADER, ids, strict=True):
        if not (0.0 <= v < _MAX_EXACT_INT) or v != math.floor(v):
            raise MalformedMessage("value", f"command {name} must be a non-negative integer, "
                                            f"got {v!r}")
    actions = []
    for i, v in enumerate(values[3:]):
        if v != math.floor(v) or not (0 <= v < sizes[i]):
            raise MalformedMessage("index", f"command index of sub-action {i} '{names[i]}' "
                                            f"must be an integer in 0..{sizes[i] - 1}, got "
                                            f"{v!r}")
        actions.append(int(v))
    return Command(int(ids[0]), int(ids[1]), int(ids[2]), actions)


class CommandDecoder:
    """`decode_command` for one sim, with a fast path for serialized commands whose layout it
    has already validated (the same bytes before the values): only the values are checked."""

    def __init__(self, sub_action_names: Sequence[str], sub_action_sizes: Sequence[int]) -> None:
        self.names = tuple(sub_action_names)
        self.sizes = tuple(sub_action_sizes)
        self._n = 3 + len(self.sizes)
        self._format = f"={self._n}d"
        self._prefixes: dict[int, bytes] = {}  # message length -> validated prefix

    def decode(self, msg: Any) -> Command:
        if isinstance(msg, bytes):
            prefix = self._prefixes.get(len(msg))
            if prefix is not None and msg.startswith(prefix):
                values = list(struct.unpack_from(self._format, msg, len(prefix)))
                return _command_from_values(values, self.names, self.sizes)
        cmd = decode_command(msg, self.names, self.sizes)
        if isinstance(msg, bytes) and len(self._prefixes) < 16:
            self._prefixes[len(msg)] = msg[:len(msg) - 8 * self._n]
        return cmd


# ----- sim_info (sim -> learner, latched) --------------------------------------------------------

SIM_INFO_KEYS = ("domain", "session", "gamma", "episode_cap", "state_labels",
                 "sub_action_names", "sub_action_sizes")


def encode_sim_info(info: Mapping[str, Any]) -> String:
    missing = [k for k in SIM_INFO_KEYS if k not in info]
    if missing:
        raise ValueError(f"sim_info lacks {', '.join(missing)}")
    return String(data=json.dumps(dict(info), sort_keys=True))


def decode_sim_info(msg: Any) -> dict[str, Any]:
    if not isinstance(msg, String):
        raise MalformedMessage("layout", f"expected std_msgs/String, got {type(msg).__name__}")
    try:
        info = json.loads(msg.data)
    except json.JSONDecodeError as err:
        raise MalformedMessage("layout", f"sim_info is not JSON: {err}") from None
    if not isinstance(info, dict):
        raise MalformedMessage("layout", "sim_info must be a JSON object")
    missing = [k for k in SIM_INFO_KEYS if k not in info]
    if missing:
        raise MalformedMessage("layout", f"sim_info lacks {', '.join(missing)}")
    gamma = info["gamma"]
    if not isinstance(gamma, int | float) or not 0.0 <= gamma <= 1.0:
        raise MalformedMessage("value", f"sim_info gamma must be in [0, 1], got {gamma!r}")
    return info


# ----- helicopter pose and controls --------------------------------------------------------------

POSE_FRAME = "world_ned"
CONTROL_NAMES = ("aileron", "elevator", "rudder", "collective")
_CONTROLS_RECORD = Record([Field("header", 3, CMD_HEADER),
                           Field("controls", 4, CONTROL_NAMES)])


def encode_pose(position: Sequence[float], quaternion_wxyz: Sequence[float], stamp: Any,
                frame_id: str = POSE_FRAME) -> PoseStamped:
    msg = PoseStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    p, q = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z = (float(v) for v in position)
    q.w, q.x, q.y, q.z = (float(v) for v in quaternion_wxyz)
    return msg


def encode_controls(session: int, episode: int, step: int,
                    controls: Sequence[float]) -> Float64MultiArray:
    """The physical controls (aileron, elevator, rudder, collective) applied for the command
    of (session, episode, step)."""
    return _CONTROLS_RECORD.message(np.array([session, episode, step, *controls], float))


def decode_controls(msg: Any) -> tuple[tuple[int, int, int], np.ndarray]:
    record, data = read_record(msg)
    if record.signature != _CONTROLS_RECORD.signature:
        raise MalformedMessage("layout", "controls layout must be header[session,episode,step], "
                                         "controls[aileron,elevator,rudder,collective]")
    if not np.isfinite(data).all():
        raise MalformedMessage("non-finite", "controls have NaN or infinite values")
    s, e, k = _ids(data[:3], CMD_HEADER, "controls")
    return (s, e, k), data[3:].copy()


def encode_controls_wrench(controls: Sequence[float], stamp: Any,
                           frame_id: str = "body") -> WrenchStamped:
    """geometry_msgs view of the controls: torque.x = aileron (roll), torque.y = elevator
    (pitch), torque.z = rudder (yaw), force.z = collective; in control units, not newtons."""
    aileron, elevator, rudder, collective = (float(c) for c in controls)
    msg = WrenchStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.wrench.torque.x, msg.wrench.torque.y, msg.wrench.torque.z = aileron, elevator, rudder
    msg.wrench.force.z = collective
    return msg


# ----- Omega (learner, latched) ------------------------------------------------------------------


def encode_omega(omega: np.ndarray, sub_action_names: Sequence[str]) -> Float64MultiArray:
    """Omega as a 2-D Float64MultiArray: dim 0 rows, dim 1 columns, row-major data; both
    labels carry the sub-action names."""
    omega = np.asarray(omega, dtype=np.float64)
    n = omega.shape[0]
    names = ",".join(sub_action_names)
    msg = Float64MultiArray()
    msg.layout = MultiArrayLayout(dim=[
        MultiArrayDimension(label=f"row[{names}]", size=n, stride=n * n),
        MultiArrayDimension(label=f"col[{names}]", size=n, stride=n),
    ], data_offset=0)
    data = array.array("d")
    data.frombytes(np.ascontiguousarray(omega).tobytes())
    msg.data = data
    return msg


def decode_omega(msg: Any) -> tuple[np.ndarray, tuple[str, ...]]:
    """(Omega, sub-action names); MalformedMessage unless it is a finite symmetric N x N
    array in the layout `encode_omega` writes."""
    if not isinstance(msg, Float64MultiArray):
        raise MalformedMessage("layout", f"expected std_msgs/Float64MultiArray, got "
                                         f"{type(msg).__name__}")
    dims = msg.layout.dim
    if len(dims) != 2 or msg.layout.data_offset != 0:
        raise MalformedMessage("layout", "omega needs a 2-D layout (rows, columns) with "
                                         "data_offset 0")
    n = dims[0].size
    if dims[1].size != n or dims[0].stride != n * n or dims[1].stride != n or n < 1:
        raise MalformedMessage("layout", f"omega layout must be N x N with strides N*N, N; got "
                                         f"sizes {dims[0].size}, {dims[1].size} strides "
                                         f"{dims[0].stride}, {dims[1].stride}")
    data = np.frombuffer(msg.data, dtype=np.float64) if len(msg.data) else np.zeros(0)
    if data.shape[0] != n * n:
        raise MalformedMessage("length", f"omega is {n} x {n} but has {data.shape[0]} values")
    if not np.isfinite(data).all():
        raise MalformedMessage("non-finite", "omega has NaN or infinite entries")
    omega = data.reshape(n, n).copy()
    if not np.allclose(omega, omega.T, rtol=1e-9, atol=1e-12):
        raise MalformedMessage("value", "omega is not symmetric")
    _, names = parse_label(dims[0].label)
    return omega, names if len(names) == n else tuple(f"a{i}" for i in range(n))


# ----- learner statistics and episodes -----------------------------------------------------------

STATS_FIELDS = ("steps", "episodes", "steps_per_second", "td_error", "last_return",
                "mean_return", "omega_abs_sum", "rejected", "streams")
STATS_RECORD = Record([Field("stats", len(STATS_FIELDS), STATS_FIELDS)])
EPISODE_FIELDS = ("stream", "session", "episode", "length", "return", "steps")
EPISODE_RECORD = Record([Field("episode", len(EPISODE_FIELDS), EPISODE_FIELDS)])


def encode_stats(values: Mapping[str, float]) -> Float64MultiArray:
    """`values` holds every name in STATS_FIELDS (NaN where not known yet, e.g. returns)."""
    return STATS_RECORD.message(np.array([float(values[k]) for k in STATS_FIELDS]))


def decode_stats(msg: Any) -> dict[str, float]:
    return _decode_named(msg, STATS_RECORD, "learner stats")


def encode_episode(values: Mapping[str, float]) -> Float64MultiArray:
    return EPISODE_RECORD.message(np.array([float(values[k]) for k in EPISODE_FIELDS]))


def decode_episode(msg: Any) -> dict[str, float]:
    return _decode_named(msg, EPISODE_RECORD, "episode")


def _decode_named(msg: Any, record: Record, what: str) -> dict[str, float]:
    got, data = read_record(msg)
    if got.signature != record.signature:
        raise MalformedMessage("layout", f"{what} layout must be {record.fields[0].label}")
    return dict(zip(record.fields[0].elements, data.tolist(), strict=True))


# ----- readable rendering (marl-ros topic echo) --------------------------------------------------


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
