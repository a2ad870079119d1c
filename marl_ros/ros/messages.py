"""The codecs of the contract's topics, one per message kind (msg_docs/<topic>.md): the
observation (sim -> learner), the command (learner -> sim), sim_info, the helicopter's pose and
controls, Omega, the learner statistics and the finished episodes. All but sim_info, pose and
the wrench are record layouts (`marl_ros.ros.records`).

Omega is the exception among the arrays: a true 2-D array in the standard MultiArrayLayout
(dim 0 = rows, size N, stride N*N; dim 1 = columns, size N, stride N; row-major data).

Decoding validates everything a message claims and raises `MalformedMessage` naming the problem.

Run ids: the headers of the observation, the command and the controls end with `run`, the
random id of the run the sim belongs to (msg_docs/README.md, Run identity); `episodes` and
`learner_stats` carry the learner's. Headers of before run ids (without `run`) are still read,
so that older recordings can be learned from offline; they decode with `run` None, and the live
nodes refuse such observations.
"""

from __future__ import annotations

import array
import json
import math
import struct
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseStamped, WrenchStamped
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout, String

from marl_ros.core.acting import ByIdentity
from marl_ros.ros.records import (
    MAX_EXACT_INT,
    Field,
    MalformedMessage,
    Record,
    check_elements,
    exact_ids,
    parse_label,
    read_record,
    require_fields,
)

# ----- observation (sim -> learner) --------------------------------------------------------------

#: the ids every header starts with, then (observation) the flags, then the run id
RUN = "run"
OBS_HEADER = ("session", "episode", "step", "terminal", "truncated")  # before run ids
OBS_RUN_HEADER = (*OBS_HEADER, RUN)
MASK_PREFIX = "mask."
#: the longest sim_info accepted, in characters (ours are well under 2,000)
MAX_SIM_INFO = 65536


def _header_run(header: Field, names: Sequence[str], what: str) -> bool:
    """Whether `header` (a record's first field) ends with the run id: `names` plus `run`,
    or `names` alone (the header of before run ids); MalformedMessage otherwise."""
    with_run = header.size == len(names) + 1
    if header.size != len(names) and not with_run:
        raise MalformedMessage("layout", f"{what} header has {header.size} elements, expected "
                                         f"{len(names) + 1} ({', '.join(names)}, {RUN})")
    check_elements(header, (*names, RUN) if with_run else names, what)
    return with_run


@dataclass(frozen=True)
class ObservationSpec:
    """The shape of a stream of observations: fixed for the life of a simulator."""

    state_labels: tuple[str, ...]
    sub_action_names: tuple[str, ...]
    sub_action_sizes: tuple[int, ...]
    sub_action_choices: tuple[tuple[str, ...], ...] = ()

    @property
    def n_sub_actions(self) -> int:
        """The number of sub-actions."""
        return len(self.sub_action_sizes)

    @property
    def state_dim(self) -> int:
        """The length of the state vector."""
        return len(self.state_labels)

    def same_shape(self, other: ObservationSpec) -> bool:
        """Whether `other` has the same state length and sub-action sizes (names aside)."""
        return (self.state_dim == other.state_dim
                and self.sub_action_sizes == other.sub_action_sizes)

    def describe(self) -> str:
        """The shape in words, for log lines and refusals."""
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
    run: int | None = None  # the run id (None: a header of before run ids)

    @property
    def key(self) -> tuple[int, int, int]:
        """(session, episode, step): which step of which sim this observation is."""
        return (self.session, self.episode, self.step)

    @property
    def done(self) -> bool:
        """Whether the episode ended here (terminal or truncated)."""
        return self.terminal or self.truncated


class ObservationEncoder:
    """Builds observation messages for one simulator of run `run` (the layout is computed
    once; `run` None writes the header of before run ids, which live learners refuse)."""

    def __init__(self, spec: ObservationSpec, run: int | None = None) -> None:
        self.spec = spec
        self.run = run
        n = spec.n_sub_actions
        if len(spec.sub_action_names) != n or n == 0:
            raise ValueError("an observation spec needs one name per sub-action")
        choices = spec.sub_action_choices or ((),) * n
        header = OBS_HEADER if run is None else OBS_RUN_HEADER
        fields = [
            Field("header", len(header), header),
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
        self._masks = ByIdentity()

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
        if self.run is not None:
            buf[5] = self.run
        buf[self._state_at:self._state_at + spec.state_dim] = state
        n = spec.n_sub_actions
        buf[self._reward_at:self._reward_at + n] = 0.0 if rewards is None else rewards
        buf[self._subst_at:self._subst_at + n] = 0.0
        for i in substituted or ():
            buf[self._subst_at + i] = 1.0
        buf[self._mask_at:] = self._mask_values(masks)
        return buf

    def _mask_values(self, masks: Sequence[np.ndarray]) -> np.ndarray:
        """The masks as one array, remembered for a domain's read-only (cached) mask arrays
        (`ByIdentity`)."""
        return self._masks.get(tuple(masks), lambda: np.concatenate(masks) if len(masks) > 1
                               else np.array(masks[0]))


@dataclass(frozen=True, eq=False)  # hashed by identity (cache keys)
class ObservationLayout:
    """What a valid observation layout says, worked out once per layout."""

    record: Record
    spec: ObservationSpec
    state: slice
    reward: slice
    substituted: slice | None
    masks: tuple[slice, ...]
    mask_names: tuple[str, ...]
    run: int | None = None  # where the run id is in `data` (None: a header without one)


def observation_layout(record: Record) -> ObservationLayout:
    """What `record` says as an observation layout; MalformedMessage if it is not one."""
    fields = record.fields
    names = record.names
    if len(fields) < 4 or names[:3] != ("header", "state", "reward"):
        raise MalformedMessage("layout", "observation fields must be header, state, reward, "
                                         f"[substituted,] mask.<sub-action>...; got "
                                         f"{', '.join(names)}")
    header, state_f, reward_f = fields[0], fields[1], fields[2]
    with_run = _header_run(header, OBS_HEADER, "observation")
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
    check_elements(reward_f, sub_names, "observation")
    if subst_f is not None:
        if subst_f.size != n:
            raise MalformedMessage("layout", f"observation field 'substituted' has "
                                             f"{subst_f.size} elements for {n} sub-actions")
        check_elements(subst_f, sub_names, "observation")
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

    return ObservationLayout(
        record, spec, span(state_f), span(reward_f),
        None if subst_f is None else span(subst_f), tuple(span(f) for f in rest),
        tuple(f.name for f in rest), len(OBS_HEADER) if with_run else None,
    )


class ObservationDecoder:
    """Decodes observations, working out each layout and each pattern of flags once.

    Both memories are bounded (`MAX_LAYOUTS`, `MAX_FLAG_PATTERNS`: garbage cannot grow them,
    it only loses the shortcut). Decoded flags are shared read-only arrays, one set per
    distinct pattern (as a domain's valid_mask() is), so a learner recognises a repeated mask
    pattern by identity; and the same layout gives the same `ObservationSpec` object, which the
    learner compares by identity first."""

    MAX_LAYOUTS = 64
    MAX_FLAG_PATTERNS = 4096

    def __init__(self) -> None:
        self._layouts: dict[Record, ObservationLayout] = {}
        self._flags: dict[tuple[Any, bytes], tuple[np.ndarray, list[np.ndarray]]] = {}

    def layout(self, record: Record) -> ObservationLayout:
        """`observation_layout(record)`, remembered."""
        cached = self._layouts.get(record)
        if cached is not None:
            return cached
        layout = observation_layout(record)
        if len(self._layouts) < self.MAX_LAYOUTS:
            self._layouts[record] = layout
        return layout

    def decode(self, msg: Any, expected: ObservationSpec | None = None) -> Observation:
        """Validate and decode an observation; `expected` (the stream's spec so far) also
        checks that the sizes did not change. MalformedMessage names what is wrong."""
        record, data = read_record(msg)
        layout = self.layout(record)
        spec = layout.spec
        if expected is not None and expected is not spec and not expected.same_shape(spec):
            raise MalformedMessage("layout", f"observation shape changed: {spec.describe()}, "
                                             f"expected {expected.describe()}")
        values = data.tolist()  # one conversion; the checks below are on Python floats
        # a finite sum means finite values; an infinite one may be an overflow of finite ones
        if not math.isfinite(sum(values)) and not np.isfinite(data).all():
            bad = [name for name, v in record.split(data).items() if not np.isfinite(v).all()]
            raise MalformedMessage("non-finite", f"observation has NaN or infinite values in "
                                                 f"{', '.join(bad)}")
        session, episode, step, terminal, truncated = values[0:5]
        run = None if layout.run is None else values[layout.run]
        for name, v in (("session", session), ("episode", episode), ("step", step),
                        (RUN, 0.0 if run is None else run)):
            if not (0.0 <= v < MAX_EXACT_INT) or v != math.floor(v):
                raise MalformedMessage("value", f"observation {name} must be a non-negative "
                                                f"integer, got {v!r}")
        for name, v in (("terminal", terminal), ("truncated", truncated)):
            if v != 0.0 and v != 1.0:
                raise MalformedMessage("value", f"observation {name} must be 0 or 1, got {v!r}")
        if terminal == 1.0 and truncated == 1.0:
            raise MalformedMessage("value", "observation is both terminal and truncated")
        # The flags (substituted, masks) take few distinct values: validate each pattern once.
        flag_key = (layout, data[layout.reward.stop:layout.masks[-1].stop].tobytes())
        flags = self._flags.get(flag_key)
        if flags is None:
            flags = _check_flags(layout, data)
            if len(self._flags) < self.MAX_FLAG_PATTERNS:
                self._flags[flag_key] = flags
        substituted, masks = flags
        return Observation(int(session), int(episode), int(step), terminal == 1.0,
                           truncated == 1.0, data[layout.state].copy(), data[layout.reward].copy(),
                           substituted, list(masks), spec, None if run is None else int(run))


def _check_flags(layout: ObservationLayout, data: np.ndarray) -> tuple[np.ndarray,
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


#: The process's observation decoder (bounded memories, see ObservationDecoder): one, so that
#: every decoder of the process shares the flag arrays and specs it hands out.
OBSERVATIONS = ObservationDecoder()
decode_observation = OBSERVATIONS.decode


# ----- command (learner -> sim) ------------------------------------------------------------------

CMD_HEADER = ("session", "episode", "step")  # before run ids
CMD_RUN_HEADER = (*CMD_HEADER, RUN)


@dataclass
class Command:
    """One decoded command: the (session, episode, step) it answers and one index per
    sub-action."""

    session: int
    episode: int
    step: int
    actions: list[int]
    run: int | None = None  # the run id (None: a header of before run ids)

    @property
    def key(self) -> tuple[int, int, int]:
        """(session, episode, step): the observation this command answers."""
        return (self.session, self.episode, self.step)


class CommandEncoder:
    """Builds command messages for one sub-action layout, of run `run` (None: the header of
    before run ids, which sims still take: the session binds a command to its sim)."""

    def __init__(self, sub_action_names: Sequence[str], run: int | None = None) -> None:
        self.names = tuple(sub_action_names)
        self.run = run
        header = CMD_HEADER if run is None else CMD_RUN_HEADER
        self.record = Record([Field("header", len(header), header),
                              Field("action", len(self.names), self.names)])
        self._header = len(header)
        self._buf = np.zeros(self.record.total)
        if run is not None:
            self._buf[3] = run

    def encode(self, session: int, episode: int, step: int,
               actions: Sequence[int] | np.ndarray) -> Float64MultiArray:
        """The command answering (session, episode, step) with `actions`."""
        return self.record.message(self._fill(session, episode, step, actions))

    def serialize(self, session: int, episode: int, step: int,
                  actions: Sequence[int] | np.ndarray) -> bytes:
        """The same message, serialized (for `Publisher.publish`, without building it)."""
        return self.record.serialized(self._fill(session, episode, step, actions))

    def _fill(self, session: int, episode: int, step: int,
              actions: Sequence[int] | np.ndarray) -> np.ndarray:
        buf = self._buf
        buf[0:3] = (session, episode, step)
        buf[self._header:] = actions
        return buf


def decode_command(msg: Any, sub_action_names: Sequence[str],
                   sub_action_sizes: Sequence[int]) -> Command:
    """Validate and decode a command for a sim with these sub-actions (count, and every index
    an integer in range; whether an index is legal in the current state is the sim's
    business)."""
    record, data = read_record(msg)
    require_fields(record, ("header", "action"), "command")
    if len(record.fields) != 2:
        raise MalformedMessage("layout", f"command fields must be header, action; got "
                                         f"{', '.join(record.names)}")
    header, action = record.fields
    with_run = _header_run(header, CMD_HEADER, "command")
    n = len(sub_action_sizes)
    if action.size != n:
        raise MalformedMessage("length", f"command has {action.size} sub-action indices, this "
                                         f"sim has {n} ({', '.join(sub_action_names)})")
    check_elements(action, sub_action_names, "command")
    return _command_from_values(data.tolist(), sub_action_names, sub_action_sizes, with_run)


def _command_from_values(values: list[float], names: Sequence[str],
                         sizes: Sequence[int], with_run: bool) -> Command:
    if not all(map(math.isfinite, values)):
        raise MalformedMessage("non-finite", "command has NaN or infinite values")
    header = CMD_RUN_HEADER if with_run else CMD_HEADER
    ids = values[:len(header)]
    for name, v in zip(header, ids, strict=True):
        if not (0.0 <= v < MAX_EXACT_INT) or v != math.floor(v):
            raise MalformedMessage("value", f"command {name} must be a non-negative integer, "
                                            f"got {v!r}")
    actions = []
    for i, v in enumerate(values[len(header):]):
        if v != math.floor(v) or not (0 <= v < sizes[i]):
            raise MalformedMessage("index", f"command index of sub-action {i} '{names[i]}' "
                                            f"must be an integer in 0..{sizes[i] - 1}, got "
                                            f"{v!r}")
        actions.append(int(v))
    return Command(int(ids[0]), int(ids[1]), int(ids[2]), actions,
                   int(ids[3]) if with_run else None)


class CommandDecoder:
    """`decode_command` for one sim, with a fast path for serialized commands whose layout it
    has already validated (the same bytes before the values): only the values are checked."""

    def __init__(self, sub_action_names: Sequence[str], sub_action_sizes: Sequence[int]) -> None:
        self.names = tuple(sub_action_names)
        self.sizes = tuple(sub_action_sizes)
        # message length -> (validated prefix, value format, whether the header has a run)
        self._prefixes: dict[int, tuple[bytes, str, bool]] = {}

    def decode(self, msg: Any) -> Command:
        """`decode_command(msg, ...)` for this sim's sub-actions (a message or its bytes)."""
        if isinstance(msg, bytes):
            known = self._prefixes.get(len(msg))
            if known is not None and msg.startswith(known[0]):
                prefix, values_format, with_run = known
                values = list(struct.unpack_from(values_format, msg, len(prefix)))
                return _command_from_values(values, self.names, self.sizes, with_run)
        cmd = decode_command(msg, self.names, self.sizes)
        if isinstance(msg, bytes) and len(self._prefixes) < 16:
            n = len(CMD_HEADER) + (cmd.run is not None) + len(self.sizes)
            self._prefixes[len(msg)] = (msg[:len(msg) - 8 * n], f"={n}d", cmd.run is not None)
        return cmd


# ----- reset request (TopicEnv -> sim) -----------------------------------------------------------

RESET_FIELDS = ("session", "episode", "seed")
RESET_RECORD = Record([Field("reset", len(RESET_FIELDS), RESET_FIELDS)])
#: the `seed` value of a request without a seed (the sim's generator continues)
NO_SEED = -1


@dataclass
class ResetRequest:
    """A request to end `episode` of `session` and start the next one with
    `reset(seed=seed)` (None: continue the generator)."""

    session: int
    episode: int
    seed: int | None


def encode_reset(session: int, episode: int, seed: int | None) -> Float64MultiArray:
    """The reset request for (session, episode), with `seed` or none."""
    if seed is not None and not (isinstance(seed, int) and 0 <= seed < MAX_EXACT_INT):
        raise ValueError(f"a reset seed travels as float64: an integer in 0..2^53-1, got "
                         f"{seed!r}")
    return RESET_RECORD.message(np.array(
        [session, episode, NO_SEED if seed is None else seed], dtype=np.float64))


def decode_reset(msg: Any) -> ResetRequest:
    """Validate and decode a reset request; MalformedMessage names what is wrong."""
    values = _decode_named(msg, RESET_RECORD, "reset")
    if not all(map(math.isfinite, values.values())):
        raise MalformedMessage("non-finite", "reset has NaN or infinite values")
    for name, v in values.items():
        low = NO_SEED if name == "seed" else 0
        if not (low <= v < MAX_EXACT_INT) or v != math.floor(v):
            raise MalformedMessage("value", f"reset {name} must be an integer >= {low}, got "
                                            f"{v!r}")
    seed = int(values["seed"])
    return ResetRequest(int(values["session"]), int(values["episode"]),
                        None if seed == NO_SEED else seed)


# ----- sim_info (sim -> learner, latched) --------------------------------------------------------

SIM_INFO_KEYS = ("domain", "session", "gamma", "episode_cap", "state_labels",
                 "sub_action_names", "sub_action_sizes")


def _integer(low: int, high: float = MAX_EXACT_INT) -> Callable[[Any], bool]:
    """A JSON integer (not a bool) in [low, high)."""
    return lambda v: isinstance(v, int) and not isinstance(v, bool) and low <= v < high


def _number(low: float, high: float, low_open: bool = False) -> Callable[[Any], bool]:
    """A finite JSON number (not a bool) in [low, high] ((low, high] when `low_open`)."""
    def check(v: Any) -> bool:
        if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
            return False
        return (low < v if low_open else low <= v) and v <= high
    return check


def _list_of(item: Callable[[Any], bool], non_empty: bool = True) -> Callable[[Any], bool]:
    """A JSON list whose every item passes `item` (non-empty unless told)."""
    return lambda v: isinstance(v, list) and (bool(v) or not non_empty) and all(map(item, v))


def _text(v: Any) -> bool:
    return isinstance(v, str) and 0 < len(v) <= 200


#: what each sim_info key must hold (the required ones are SIM_INFO_KEYS; others are free)
SIM_INFO_SCHEMA: dict[str, tuple[str, Callable[[Any], bool]]] = {
    "domain": ("a name (a string of 1 to 200 characters)", _text),
    "session": ("an integer in 0..2^53-1", _integer(0)),
    "run": ("an integer in 1..2^53-1", _integer(1)),
    "gamma": ("a number in [0, 1]", _number(0.0, 1.0)),
    "episode_cap": ("a positive integer", _integer(1)),
    "state_labels": ("a non-empty list of names", _list_of(_text)),
    "sub_action_names": ("a non-empty list of names", _list_of(_text)),
    "sub_action_sizes": ("a non-empty list of positive integers", _list_of(_integer(1, 2**31))),
    "sub_action_choices": ("a list of lists of names", _list_of(_list_of(_text), False)),
    "params": ("a JSON object", lambda v: isinstance(v, dict)),
    "mode": ("lockstep or realtime", lambda v: v in ("lockstep", "realtime")),
    "rate_hz": ("a number in (0, 1000]", _number(0.0, 1000.0, low_open=True)),
    "seed": ("a non-negative integer", _integer(0)),
    "resend_timeout": ("a number in (0, 60]", _number(0.0, 60.0, low_open=True)),
    "accepts_reset": ("true or false", lambda v: isinstance(v, bool)),
    "rows": ("a positive integer", _integer(1, 2**31)),
    "cols": ("a positive integer", _integer(1, 2**31)),
    "n_uavs": ("a positive integer", _integer(1, 2**31)),
    "control_names": ("a list of names", _list_of(_text, False)),
    "levels": ("a list of lists of numbers",
               _list_of(_list_of(_number(-math.inf, math.inf), False), False)),
}


def encode_sim_info(info: Mapping[str, Any]) -> String:
    """sim_info as JSON (sorted keys); ValueError if a required key (SIM_INFO_KEYS) lacks
    (what the values must be is checked where it is read: `check_sim_info`)."""
    missing = [k for k in SIM_INFO_KEYS if k not in info]
    if missing:
        raise ValueError(f"sim_info lacks {', '.join(missing)}")
    return String(data=json.dumps(dict(info), sort_keys=True))


def check_sim_info(info: Any) -> dict[str, Any]:
    """`info` if it is a sim_info object by SIM_INFO_SCHEMA (one name per sub-action size,
    one list of choices per sub-action of its size); MalformedMessage naming the first key
    that is not ('layout' for a missing key, 'value' for a wrong type or value)."""
    if not isinstance(info, dict):
        raise MalformedMessage("layout", "sim_info must be a JSON object")
    missing = [k for k in SIM_INFO_KEYS if k not in info]
    if missing:
        raise MalformedMessage("layout", f"sim_info lacks {', '.join(missing)}")
    for key, (meaning, valid) in SIM_INFO_SCHEMA.items():
        if key in info and not valid(info[key]):
            raise MalformedMessage("value", f"sim_info {key} must be {meaning}, got "
                                            f"{json.dumps(info[key])[:80]}")
    sizes, names = info["sub_action_sizes"], info["sub_action_names"]
    if len(sizes) != len(names):
        raise MalformedMessage("value", f"sim_info has {len(names)} sub_action_names for "
                                        f"{len(sizes)} sub_action_sizes")
    choices = info.get("sub_action_choices")
    if choices and [len(c) for c in choices] != sizes:
        raise MalformedMessage("value", "sim_info sub_action_choices must name each index of "
                                        "each sub-action (one list per sub-action, of its size)")
    return info


def decode_sim_info(msg: Any) -> dict[str, Any]:
    """The sim_info object of a std_msgs/String (or its serialized bytes, as a raw
    subscription gets them); MalformedMessage unless it is JSON of at most MAX_SIM_INFO
    characters that passes `check_sim_info`."""
    if isinstance(msg, bytes):
        from marl_ros.ros import cdr  # the CDR read here: rclpy's prints a line per bad one

        text = cdr.string(msg)
    elif isinstance(msg, String):
        text = msg.data
    else:
        raise MalformedMessage("layout", f"expected std_msgs/String, got {type(msg).__name__}")
    if len(text) > MAX_SIM_INFO:
        raise MalformedMessage("layout", f"sim_info has {len(text)} characters, at most "
                                         f"{MAX_SIM_INFO}")
    try:
        info = json.loads(text)
    except (ValueError, RecursionError) as err:  # RecursionError: nested too deep
        raise MalformedMessage("layout", f"sim_info is not JSON: {err}") from None
    return check_sim_info(info)


# ----- helicopter pose and controls --------------------------------------------------------------

POSE_FRAME = "world_ned"
CONTROL_NAMES = ("aileron", "elevator", "rudder", "collective")
_CONTROLS_RECORD = Record([Field("header", 4, CMD_RUN_HEADER),
                           Field("controls", 4, CONTROL_NAMES)])
_CONTROLS_RECORD_BEFORE_RUNS = Record([Field("header", 3, CMD_HEADER),
                                       Field("controls", 4, CONTROL_NAMES)])


def encode_pose(position: Sequence[float], quaternion_wxyz: Sequence[float], stamp: Any,
                frame_id: str = POSE_FRAME) -> PoseStamped:
    """The helicopter's pose in `frame_id` (NED world): position and quaternion (w, x, y, z)."""
    msg = PoseStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    p, q = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z = (float(v) for v in position)
    q.w, q.x, q.y, q.z = (float(v) for v in quaternion_wxyz)
    return msg


def encode_controls(session: int, episode: int, step: int, controls: Sequence[float],
                    run: int | None = None) -> Float64MultiArray:
    """The physical controls (aileron, elevator, rudder, collective) applied for the command
    of (session, episode, step) of run `run` (None: the header of before run ids)."""
    if run is None:
        return _CONTROLS_RECORD_BEFORE_RUNS.message(
            np.array([session, episode, step, *controls], float))
    return _CONTROLS_RECORD.message(np.array([session, episode, step, run, *controls], float))


def decode_controls(msg: Any) -> tuple[tuple[int, int, int], np.ndarray]:
    """((session, episode, step), the four controls); MalformedMessage unless it is the
    controls layout (with or without the run id) with finite values."""
    record, data = read_record(msg)
    if record.signature not in (_CONTROLS_RECORD.signature,
                                _CONTROLS_RECORD_BEFORE_RUNS.signature):
        raise MalformedMessage("layout", "controls layout must be "
                                         "header[session,episode,step,run], "
                                         "controls[aileron,elevator,rudder,collective]")
    if not np.isfinite(data).all():
        raise MalformedMessage("non-finite", "controls have NaN or infinite values")
    header = record.fields[0]
    s, e, k, *_ = exact_ids(data[:header.size], header.elements, "controls")
    return (s, e, k), data[header.size:].copy()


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
                "mean_return", "omega_abs_sum", "rejected", RUN, "streams")
STATS_RECORD = Record([Field("stats", len(STATS_FIELDS), STATS_FIELDS)])
EPISODE_FIELDS = ("stream", "session", "episode", "length", "return", "steps", RUN)
EPISODE_RECORD = Record([Field("episode", len(EPISODE_FIELDS), EPISODE_FIELDS)])


def _before_runs(record: Record) -> Record:
    """The one-field `record` without its run element (the layout of before run ids)."""
    names = tuple(n for n in record.fields[0].elements if n != RUN)
    return Record([Field(record.fields[0].name, len(names), names)])


_STATS_BEFORE_RUNS = _before_runs(STATS_RECORD)
_EPISODE_BEFORE_RUNS = _before_runs(EPISODE_RECORD)


def encode_stats(values: Mapping[str, float]) -> Float64MultiArray:
    """`values` holds every name in STATS_FIELDS (NaN where not known yet, e.g. returns)."""
    return STATS_RECORD.message(np.array([float(values[k]) for k in STATS_FIELDS]))


def decode_stats(msg: Any) -> dict[str, float]:
    """The learner statistics by name (STATS_FIELDS; `run` NaN in the layout of before run
    ids); MalformedMessage for another layout."""
    return _decode_named(msg, STATS_RECORD, "learner stats", _STATS_BEFORE_RUNS)


def encode_episode(values: Mapping[str, float]) -> Float64MultiArray:
    """One finished episode; `values` holds every name in EPISODE_FIELDS."""
    return EPISODE_RECORD.message(np.array([float(values[k]) for k in EPISODE_FIELDS]))


def decode_episode(msg: Any) -> dict[str, float]:
    """A finished episode by name (EPISODE_FIELDS; `run` NaN in the layout of before run
    ids); MalformedMessage for another layout."""
    return _decode_named(msg, EPISODE_RECORD, "episode", _EPISODE_BEFORE_RUNS)


def _decode_named(msg: Any, record: Record, what: str,
                  before_runs: Record | None = None) -> dict[str, float]:
    """The values of one-field `record` by element name (also of `before_runs`, its layout
    of before run ids: then `run` is NaN); MalformedMessage for another layout."""
    got, data = read_record(msg)
    if before_runs is not None and got.signature == before_runs.signature:
        values = dict(zip(before_runs.fields[0].elements, data.tolist(), strict=True))
        return {name: values.get(name, math.nan) for name in record.fields[0].elements}
    if got.signature != record.signature:
        raise MalformedMessage("layout", f"{what} layout must be {record.fields[0].label}")
    return dict(zip(record.fields[0].elements, data.tolist(), strict=True))
