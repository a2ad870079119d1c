"""Transitions rebuilt from a recording, in one streaming pass (what `learn-offline` learns from).

What a transition is (see `marl_ros.recording.offline`): the command answering observation
(session, episode, step) = k of a sim stream, followed by observation k+1 of the same session and
episode, gives (s_k, a_k, r_{k+1}, s_{k+1}, terminal_{k+1}, masks_{k+1}) and the action of step
k+1 when it was recorded. The first valid copy of each observation and command counts (in
log-time order), rows come in (session, episode, step) order per stream, streams in namespace
order. Malformed messages are counted by kind and skipped. One run's messages are learned from
(`RunFilter`, `choose_run`): the others' are left out and counted, by the rules of the nodes
(an observation of any shape by its header's run id, a command that decodes for the run's
sub-actions by its own, one without a run id bound by its session; msg_docs/README.md).

How, at scale: one pass over the recording reads every observation, command and sim_info topic
(`Recording.messages`, about 1 us per message). An observation or a command is kept as its
float64 values only: CDR puts a Float64MultiArray's values last, so a message of the same length
and the same bytes before its values as one already decoded has the same layout, and its values
are appended to that layout's buffer (8 bytes per value, no Python object per message). At the
end each buffer is checked at once with numpy by the rules of the contract's decoders
(`marl_ros.ros.messages`: finite values, integer ids, 0/1 flags, a legal index per sub-action,
indices in range). Whatever that check does not pass, and every message of a layout not seen
before, goes through those decoders one by one, in the order and with the expected shape that
decoding every message in log-time order would have used, so the verdicts, the counts and the
rejection kinds are exactly those of decoding every message. Memory: about 8 bytes per recorded
value plus a few arrays of the steps, instead of Python objects per message.
"""

from __future__ import annotations

import array
import sys
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from marl_ros.recording.mcap_io import Recording, RecordingError
from marl_ros.recording.run_choice import NO_RUN, RunFilter, choose, describe_found, tally

MAX_LAYOUTS = 16  # per stream and topic: more distinct layouts are decoded one by one
_CDR_LE = b"\x00\x01"  # the encapsulation of little-endian CDR, which numpy reads natively
_KEY = np.dtype([("session", "<i8"), ("episode", "<i8"), ("step", "<i8")])
_EXACT = 2.0 ** 53  # ids must be integers below this (marl_ros.ros.records.MAX_EXACT_INT)


@dataclass
class LoggedTransitions:
    """Transitions rebuilt from a recording, in state space (not features)."""

    states: np.ndarray  # (T, D)
    actions: np.ndarray  # (T, N)
    rewards: np.ndarray  # (T, N)
    next_states: np.ndarray  # (T, D)
    terminals: np.ndarray  # (T,)
    next_masks: np.ndarray  # (T, N, A)
    next_actions: np.ndarray  # (T, N): the action taken in the next state; -1 where none is
    # needed (terminal) or none was recorded (the run stopped, a truncated episode ended)
    sizes: tuple[int, ...]
    info: dict[str, Any] | None  # the recorded sim_info (first stream that has one)
    streams: list[str]
    episodes: int
    counts: dict[str, int] = field(default_factory=dict)
    rejections: dict[str, int] = field(default_factory=dict)  # the malformed, by kind
    runs: RunFilter | None = None  # whose messages these are
    #: valid observations per run id found (None: headers of before run ids), kept or not
    run_counts: dict[int | None, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.states.shape[0])


# ----- collecting ------------------------------------------------------------------------------


@dataclass
class _Layout:
    """The messages of one layout: the bytes before their values, and their values."""

    prefix: bytes
    total: int  # values per message
    values: bytearray = field(default_factory=bytearray)
    length: int = 0  # of a whole message (set from prefix and total)
    seq: array.array = field(default_factory=lambda: array.array("q"))

    def __post_init__(self) -> None:
        self.length = len(self.prefix) + 8 * self.total

    def matrix(self) -> np.ndarray:
        """The values, one row per message (a view of the buffer)."""
        return np.frombuffer(self.values, np.float64).reshape(-1, self.total)

    def raw(self, row: int) -> bytes:
        """Message `row` as it was recorded."""
        at = 8 * self.total * row
        return self.prefix + bytes(self.values[at:at + 8 * self.total])


class _Messages:
    """The messages of one Float64MultiArray topic: grouped by layout, or kept whole (a layout
    not decodable, or one too many)."""

    def __init__(self) -> None:
        self.layouts: dict[int, list[_Layout]] = {}  # by message length
        self._last: _Layout | None = None
        self.count = 0
        self.others: list[tuple[int, bytes]] = []  # (seq, raw)

    def add(self, seq: int, raw: bytes) -> None:
        """Keep one message (its values if its layout is known)."""
        last = self._last  # the layout of the message before: almost always this one's
        if last is not None and len(raw) == last.length and raw.startswith(last.prefix):
            last.values += memoryview(raw)[len(last.prefix):]
            last.seq.append(seq)
            return
        for layout in self.layouts.get(len(raw), ()):
            if raw.startswith(layout.prefix):
                self._last = layout
                self.add(seq, raw)
                return
        layout = self._new_layout(raw)
        if layout is None:
            self.others.append((seq, raw))
            return
        self.layouts.setdefault(len(raw), []).append(layout)
        self.count += 1
        self.add(seq, raw)

    def _new_layout(self, raw: bytes) -> _Layout | None:
        """The layout of `raw` if its values can be read in place (little-endian CDR whose
        last bytes are its float64 values), else None."""
        from rclpy.serialization import deserialize_message

        from marl_ros.ros import contract as ifc

        if self.count >= MAX_LAYOUTS or sys.byteorder != "little" or raw[:2] != _CDR_LE:
            return None
        try:
            values = np.asarray(deserialize_message(raw, ifc.Float64MultiArray).data,
                                np.float64)
        except Exception:  # noqa: BLE001 - decoded (and counted) one by one later
            return None
        split = len(raw) - 8 * len(values)
        if split <= 0 or raw[split:] != values.tobytes():
            return None
        return _Layout(raw[:split], len(values))

    def layout_groups(self) -> list[_Layout]:
        """Every layout with messages."""
        return [layout for group in self.layouts.values() for layout in group]


@dataclass
class _Stream:
    """What one sim namespace recorded."""

    observations: _Messages = field(default_factory=_Messages)
    commands: _Messages = field(default_factory=_Messages)
    infos: list[bytes] = field(default_factory=list)


def _collect(recording: Recording, streams: dict[str, dict[str, str]],
             progress: Callable[[int], None] | None) -> dict[str, _Stream]:
    """One pass over the recording: every stream's observations, commands and sim_info."""
    from marl_ros.ros import contract as ifc

    collected = {ns: _Stream() for ns, topics in streams.items() if ifc.COMMAND in topics}
    sinks: dict[str, Any] = {}
    for ns, stream in collected.items():
        topics = streams[ns]
        sinks[topics[ifc.OBSERVATION]] = stream.observations.add
        sinks[topics[ifc.COMMAND]] = stream.commands.add
        if ifc.SIM_INFO in topics:
            sinks[topics[ifc.SIM_INFO]] = lambda _, raw, infos=stream.infos: infos.append(raw)
    seq = 0
    for msg in recording.messages(topics=sorted(sinks)):
        sinks[msg.topic](seq, msg.data)
        seq += 1
        if progress is not None and not seq & 0xFFFF:
            progress(0x10000)
    if progress is not None:
        progress(seq & 0xFFFF)
    return collected


# ----- observations ----------------------------------------------------------------------------


@dataclass
class _Observations:
    """Valid observations of a stream: arrival order `seq`, keys, flags, states, rewards and
    masks (padded to the widest sub-action)."""

    seq: np.ndarray
    keys: np.ndarray
    terminal: np.ndarray
    truncated: np.ndarray
    state: np.ndarray
    rewards: np.ndarray
    masks: np.ndarray


def _decode_one(raw: bytes, decode: Callable[[Any], Any]) -> Any:
    """`decode(message)` of the recorded bytes, or the kind of the rejection ('cdr' when the
    bytes are not a Float64MultiArray)."""
    from rclpy.serialization import deserialize_message

    from marl_ros.ros import contract as ifc

    try:
        message = deserialize_message(raw, ifc.Float64MultiArray)
    except Exception:  # noqa: BLE001 - bytes that are not this type
        return "cdr"
    try:
        return decode(message)
    except ifc.MalformedMessage as err:
        return err.kind


def _observation_layout(layout: _Layout) -> Any:
    """The observation layout (`marl_ros.ros.messages.ObservationLayout`) the prefix
    announces, or None when it is not one (each message is then decoded by itself)."""
    from rclpy.serialization import deserialize_message

    from marl_ros.ros import contract as ifc
    from marl_ros.ros import messages

    message = deserialize_message(layout.prefix + bytes(8 * layout.total), ifc.Float64MultiArray)
    try:
        record, _ = ifc.read_record(message)
        return messages.OBSERVATIONS.layout(record)
    except ifc.MalformedMessage:
        return None


def _ids_ok(ids: np.ndarray) -> np.ndarray:
    """Rows whose entries are all non-negative integers below 2^53."""
    return ((ids >= 0.0) & (ids < _EXACT) & (ids == np.floor(ids))).all(axis=1)


def _observations_ok(values: np.ndarray, layout: Any) -> np.ndarray:
    """Rows that the observation decoder accepts (values only: the layout is valid)."""
    ok = np.isfinite(values).all(axis=1) & _ids_ok(values[:, 0:3])
    if layout.run is not None:  # the run id of the header (none in logs of before run ids)
        ok &= _ids_ok(values[:, layout.run:layout.run + 1])
    terminal, truncated = values[:, 3], values[:, 4]
    ok &= ((terminal == 0.0) | (terminal == 1.0)) & ((truncated == 0.0) | (truncated == 1.0))
    ok &= ~((terminal == 1.0) & (truncated == 1.0))
    flags = values[:, layout.reward.stop:layout.masks[-1].stop]
    ok &= ((flags == 0.0) | (flags == 1.0)).all(axis=1)
    for mask in layout.masks:
        ok &= (values[:, mask] == 1.0).any(axis=1)
    return ok


class _ObservationRows:
    """Valid observations gathered from layout buffers and single decodes, then as arrays."""

    def __init__(self) -> None:
        # (seq, values of every message of a layout, the rows that are valid, the layout)
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, Any]] = []
        self.singles: list[tuple[int, Any]] = []  # (seq, Observation)

    def arrays(self, sizes: tuple[int, ...]) -> _Observations:
        """Everything gathered, in one set of arrays."""
        width, n = max(sizes), len(sizes)
        seq, keys, terminal, truncated, state, rewards, masks = [], [], [], [], [], [], []
        for rows_seq, values, ok, layout in self.parts:
            rows = slice(None) if ok.all() else ok  # the usual case: no copy of the buffer

            def column(at: int | slice, rows: Any = rows, values: np.ndarray = values) -> Any:
                return values[rows, at]

            seq.append(rows_seq[rows])
            keys.append(column(slice(0, 3)))
            terminal.append(column(3) == 1.0)
            truncated.append(column(4) == 1.0)
            state.append(column(layout.state))
            rewards.append(column(layout.reward))
            padded = np.zeros((len(seq[-1]), n, width), bool)
            for i, mask in enumerate(layout.masks):
                padded[:, i, :mask.stop - mask.start] = column(mask) == 1.0
            masks.append(padded)
        for s, obs in self.singles:
            seq.append(np.array([s]))
            keys.append(np.array([obs.key], float))
            terminal.append(np.array([obs.terminal]))
            truncated.append(np.array([obs.truncated]))
            state.append(obs.state[None, :])
            rewards.append(obs.rewards[None, :])
            padded = np.zeros((1, n, width), bool)
            for i, m in enumerate(obs.masks):
                padded[0, i, :len(m)] = m
            masks.append(padded)
        key_values = np.concatenate(keys).astype(np.int64) if keys else np.zeros((0, 3), int)
        return _Observations(
            np.concatenate(seq).astype(np.int64) if seq else np.zeros(0, np.int64),
            _as_keys(key_values), _cat(terminal, (0,), bool), _cat(truncated, (0,), bool),
            _cat(state, (0, 0), float), _cat(rewards, (0, n), float),
            _cat(masks, (0, n, width), bool))


def _cat(parts: list[np.ndarray], empty: tuple[int, ...], dtype: Any) -> np.ndarray:
    """The parts end to end (one part: itself, as `dtype`)."""
    if not parts:
        return np.zeros(empty, dtype)
    if len(parts) == 1:  # a copy: the part may be a view of a buffer that is to go
        return np.array(parts[0], dtype)
    return np.concatenate(parts).astype(dtype, copy=False)


def _as_keys(values: np.ndarray) -> np.ndarray:
    """(k, 3) integer ids as a structured array that sorts by (session, episode, step)."""
    keys = np.empty(len(values), _KEY)
    keys["session"], keys["episode"], keys["step"] = values[:, 0], values[:, 1], values[:, 2]
    return keys


@dataclass
class _Verdicts:
    """The observations of one stream on their way to a verdict."""

    groups: list[tuple[_Layout, Any, np.ndarray, np.ndarray]]  # layout, obs layout, seq, mine
    slow: list[tuple[int, bytes]]  # decoded one by one, in arrival order
    rows: _ObservationRows = field(default_factory=_ObservationRows)
    rejected: list[str] = field(default_factory=list)


@dataclass
class _RunTally:
    """The runs of a reading: which one is kept, and what was found of each."""

    keep: RunFilter
    found: Counter = field(default_factory=Counter)  # valid observations per run id
    other_observations: int = 0
    other_commands: int = 0

    def observations(self, run_ids: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """The valid observations (rows) that are the kept run's; the others counted."""
        tally(self.found, run_ids[valid])
        mine = valid & self.keep.keeps(run_ids)
        self.other_observations += int(valid.sum() - mine.sum())
        return mine

    def observation(self, obs: Any) -> bool:
        """Whether one decoded (valid) observation is the kept run's; counted."""
        self.found[obs.run] += 1
        mine = self.keep.keeps_one(obs.run)
        self.other_observations += not mine
        return mine


def _observation_runs(values: np.ndarray, layout: Any) -> np.ndarray:
    """The run id of every row of one observation layout (-1: a header without one)."""
    if layout.run is None:
        return np.full(len(values), NO_RUN)
    return values[:, layout.run]


def _slow_observation(raw: bytes, spec: Any, runs: _RunTally) -> Any:
    """One observation decoded by itself: the Observation, the kind of its rejection, or
    None when it is another run's. Its run is read first, from a decode that expects no
    shape: another run's message is left out, never rejected for a shape it need not have."""
    from marl_ros.ros import contract as ifc

    unbound = _decode_one(raw, lambda m: ifc.decode_observation(m, None))
    if not isinstance(unbound, str) and not runs.observation(unbound):
        return None
    if spec is None:
        return unbound
    return _decode_one(raw, lambda m: ifc.decode_observation(m, spec))


def _first_valid(verdicts: _Verdicts, runs: _RunTally) -> tuple[Any, int, int]:
    """Decoding in arrival order without an expected shape until the first valid observation
    of the kept run: (its spec or None, its seq, how many slow messages got their final
    verdict on the way)."""
    fast = [(int(seq[ok][0]), obs_layout.spec) for _, obs_layout, seq, ok in verdicts.groups
            if ok.any()]
    first_fast = min(fast, key=lambda f: f[0]) if fast else None
    for done, (s, raw) in enumerate(verdicts.slow):
        if first_fast is not None and s > first_fast[0]:
            return first_fast[1], first_fast[0], done
        verdict = _slow_observation(raw, None, runs)
        if verdict is None:
            continue
        if isinstance(verdict, str):
            verdicts.rejected.append(verdict)
            continue
        verdicts.rows.singles.append((s, verdict))
        return verdict.spec, s, done + 1
    if first_fast is None:
        return None, -1, len(verdicts.slow)
    return first_fast[1], first_fast[0], len(verdicts.slow)


def _checked_groups(messages: _Messages, runs: _RunTally) -> _Verdicts:
    """One stream's observations checked a layout at a time: per layout the rows that are
    valid and the kept run's (the valid ones of other runs counted), and in arrival order the
    messages to decode one by one (those of no known layout, and the rows not valid)."""
    groups, slow = [], list(messages.others)
    for layout in messages.layout_groups():
        obs_layout = _observation_layout(layout)
        seq = np.frombuffer(layout.seq, np.int64)
        valid = mine = np.zeros(len(seq), bool)
        if obs_layout is not None:
            values = layout.matrix()
            valid = _observations_ok(values, obs_layout)
            mine = runs.observations(_observation_runs(values, obs_layout), valid)
        groups.append((layout, obs_layout, seq, mine))
        slow += [(int(seq[r]), layout.raw(r)) for r in np.flatnonzero(~valid)]
    slow.sort(key=lambda item: item[0])
    return _Verdicts(groups, slow)


def _resolve_observations(messages: _Messages, decoded: Any, rejections: Any,
                          counts: dict[str, int], runs: _RunTally) -> _Observations | None:
    """The valid observations of the kept run in one stream (None when none is valid and no
    earlier stream gave the layout), exactly as decoding each in arrival order with the layout
    of the kept run's first valid observation as the expected shape; rejections counted, and
    the valid observations of other runs."""
    from marl_ros.ros import contract as ifc

    verdicts = _checked_groups(messages, runs)
    groups = verdicts.groups
    spec, spec_seq, decided = decoded.spec, -1, 0
    if spec is None:
        spec, spec_seq, decided = _first_valid(verdicts, runs)
    if spec is not None:
        decoded.spec = spec
        shaped = []  # the kept run's, of a layout of another shape: refused as the decoder does
        for layout, obs_layout, seq, mine in groups:
            if obs_layout is None:
                continue  # every message of it is in `slow`
            if obs_layout.spec is spec or spec.same_shape(obs_layout.spec):
                verdicts.rows.parts.append((seq, layout.matrix(), mine, obs_layout))
            else:
                shaped += [(int(seq[r]), layout.raw(r)) for r in np.flatnonzero(mine)]

        def bound(raw: bytes) -> Any:  # the run is known: decoded for the expected shape
            return _decode_one(raw, lambda m: ifc.decode_observation(m, spec))

        for pending, decode in ((shaped, bound),
                                (verdicts.slow[decided:],
                                 lambda raw: _slow_observation(raw, spec, runs))):
            for s, raw in pending:
                verdict = decode(raw)
                if isinstance(verdict, str):
                    verdicts.rejected.append(verdict)
                elif verdict is not None:
                    verdicts.rows.singles.append((s, verdict))
    for kind in verdicts.rejected:
        rejections.add(kind)
    if spec is None:
        return None
    observations = verdicts.rows.arrays(tuple(spec.sub_action_sizes))
    counts["observations"] += len(observations.seq)
    return observations


# ----- commands --------------------------------------------------------------------------------


def _commands_ok(values: np.ndarray, sizes: tuple[int, ...]) -> np.ndarray:
    """Rows that the command decoder accepts (values only: the layout is valid; its header
    holds the ids, and the run id unless it is a log of before run ids)."""
    header = values.shape[1] - len(sizes)
    actions = values[:, header:]
    return (np.isfinite(values).all(axis=1) & _ids_ok(values[:, 0:header])
            & ((actions == np.floor(actions)) & (actions >= 0)
               & (actions < np.asarray(sizes, float))).all(axis=1))


def _resolve_commands(messages: _Messages, spec: Any, rejections: Any, counts: dict[str, int],
                      runs: _RunTally) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(seq, keys, actions) of the valid commands of the kept run in one stream, decoded for
    `spec`'s sub-actions (None: none is decoded, only bytes that are no Float64MultiArray are
    counted, as the reference does); rejections counted, and the valid commands of other
    runs."""
    from marl_ros.ros import contract as ifc

    names, sizes = (tuple(spec.sub_action_names), tuple(spec.sub_action_sizes)) if spec \
        else ((), ())

    def decode(message: Any) -> Any:
        return ifc.decode_command(message, names, sizes)

    seqs, keys, actions, slow = [], [], [], list(messages.others)
    for layout in messages.layout_groups():
        seq = np.frombuffer(layout.seq, np.int64)
        matrix = layout.matrix()
        good = spec is not None and not isinstance(
            _decode_one(layout.prefix + bytes(8 * layout.total), decode), str)
        ok = _commands_ok(matrix, sizes) if good else np.zeros(len(seq), bool)
        header = layout.total - len(sizes)  # the ids, and the run id if the log has them
        run_ids = matrix[:, len(ifc.CMD_HEADER)] if header > len(ifc.CMD_HEADER) else \
            np.full(len(seq), NO_RUN)
        mine = ok & runs.keep.keeps_bound(run_ids)
        runs.other_commands += int(ok.sum() - mine.sum())
        rows = slice(None) if mine.all() else mine  # the usual case: no copy of the buffer
        seqs.append(seq[rows])
        keys.append(_as_keys(matrix[rows, 0:3]))
        actions.append(matrix[rows, header:].astype(np.intp))
        slow += [(int(seq[r]), layout.raw(r)) for r in np.flatnonzero(~ok)]
    for s, raw in slow:
        verdict = _decode_one(raw, decode) if spec is not None else (
            "cdr" if _decode_one(raw, lambda m: m) == "cdr" else None)
        if isinstance(verdict, str):
            rejections.add(verdict)
        elif verdict is not None and not runs.keep.keeps_one(verdict.run, bound=True):
            runs.other_commands += 1
        elif verdict is not None:
            seqs.append(np.array([s], np.int64))
            keys.append(_as_keys(np.array([verdict.key])))
            actions.append(np.array([verdict.actions], np.intp))
    if spec is None:
        return np.zeros(0, np.int64), _as_keys(np.zeros((0, 3))), np.zeros((0, 0), np.intp)
    found = _cat(keys, (0,), _KEY)
    counts["commands"] += len(found)
    return _cat(seqs, (0,), np.int64), found, _cat(actions, (0, len(sizes)), np.intp)


# ----- pairing ---------------------------------------------------------------------------------


def _first_copies(keys: np.ndarray, seq: np.ndarray) -> np.ndarray:
    """Indices of the first copy (lowest seq) of every key, in key order."""
    order = np.lexsort((seq, keys["step"], keys["episode"], keys["session"]))
    ordered = keys[order]
    first = np.ones(len(order), bool)
    first[1:] = ordered[1:] != ordered[:-1]
    return order[first]


def _find(sorted_keys: np.ndarray, wanted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index, found) of each wanted key in the sorted unique keys."""
    at = np.searchsorted(sorted_keys, wanted)
    clipped = np.minimum(at, max(len(sorted_keys) - 1, 0))
    found = (at < len(sorted_keys)) & (sorted_keys[clipped] == wanted) if len(sorted_keys) \
        else np.zeros(len(wanted), bool)
    return clipped, found


@dataclass
class _Rows:
    """The transitions of one stream, as arrays (see LoggedTransitions)."""

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_states: np.ndarray
    terminals: np.ndarray
    next_masks: np.ndarray
    next_actions: np.ndarray
    episodes: int


def _pair(obs: _Observations, commands: tuple[np.ndarray, np.ndarray, np.ndarray],
          counts: dict[str, int]) -> _Rows:
    """One row per step that has its command and its successor, in (session, episode, step)
    order; the steps without are counted as unanswered or without a successor."""
    unique = _first_copies(obs.keys, obs.seq)
    keys = obs.keys[unique]
    cmd_seq, cmd_keys, cmd_actions = commands
    answers = _first_copies(cmd_keys, cmd_seq)
    cmd_keys, cmd_actions = cmd_keys[answers], cmd_actions[answers]
    command, answered = _find(cmd_keys, keys)
    successors = keys.copy()
    successors["step"] += 1
    successor, followed = _find(keys, successors)
    live = ~(obs.terminal[unique] | obs.truncated[unique])
    counts["unanswered"] += int((live & ~answered).sum())
    counts["no_successor"] += int((live & answered & ~followed).sum())
    rows = np.flatnonzero(live & answered & followed)
    this, nxt = unique[rows], unique[successor[rows]]
    next_known = answered[successor[rows]] & ~obs.terminal[nxt]
    next_actions = np.where(next_known[:, None], cmd_actions[command[successor[rows]]], -1) \
        if len(cmd_actions) else np.full((len(rows), cmd_actions.shape[1]), -1)
    pairs = keys[["session", "episode"]]
    episodes = int(len(pairs) and 1 + (pairs[1:] != pairs[:-1]).sum())
    return _Rows(obs.state[this], cmd_actions[command[rows]], obs.rewards[nxt], obs.state[nxt],
                 obs.terminal[nxt], obs.masks[nxt], next_actions.astype(np.intp), episodes)


@dataclass
class _Decoded:
    """What the streams decoded so far agree on: the observation layout (from the first
    valid observation) and the recorded sim_info (first stream that has one)."""

    spec: Any = None
    info: dict[str, Any] | None = None


def _resolve_infos(infos: list[bytes], decoded: _Decoded, rejections: Any,
                   keep: RunFilter) -> None:
    """The first valid sim_info of the kept run, or without a run id (bytes that are no
    String always count as 'cdr')."""
    from rclpy.serialization import deserialize_message

    from marl_ros.ros import contract as ifc

    for raw in infos:
        try:
            message = deserialize_message(raw, ifc.String)
        except Exception:  # noqa: BLE001 - bytes that are not this type
            rejections.add("cdr")
            continue
        if decoded.info is None:
            try:
                info = ifc.decode_sim_info(message)
            except ifc.MalformedMessage as err:
                rejections.add(err.kind)
                continue
            if keep.keeps_one(info.get("run"), bound=True):
                decoded.info = info


def stream_topics(recording: Recording) -> dict[str, dict[str, str]]:
    """Per sim namespace, its observation / command / sim_info topics present in the file."""
    from marl_ros.ros import contract as ifc

    streams: dict[str, dict[str, str]] = {}
    for topic in recording.topics:
        namespace, _, last = topic.rpartition("/")
        if last in (ifc.OBSERVATION, ifc.COMMAND, ifc.SIM_INFO):
            streams.setdefault(namespace, {})[last] = topic
    return {ns: t for ns, t in streams.items() if ifc.OBSERVATION in t}


def read_transitions(recording: Recording, progress: Callable[[int], None] | None = None,
                     run: int | str | None = None) -> LoggedTransitions:
    """Rebuild the transitions of every sim stream of `recording` (see the module docstring;
    `progress(n)` is told of every n messages read) from the messages of one run: `run`, or
    ALL_RUNS, or by default the run the recorder noted, else the only run in it (see
    `choose_run`); RecordingError when it has no observations, no commands or no complete
    transition of that run, or when it holds several runs and none is chosen."""
    from marl_ros.ros import contract as ifc

    streams = stream_topics(recording)
    if not streams:
        raise RecordingError(
            f"{recording.label} has no observation topic (.../{ifc.OBSERVATION}) to learn from; "
            f"its topics: {', '.join(sorted(recording.topics)) or 'none'}")
    no_commands = [t[ifc.OBSERVATION] for t in streams.values() if ifc.COMMAND not in t]
    if len(no_commands) == len(streams):
        raise RecordingError(
            f"{recording.label} has observations ({', '.join(no_commands)}) but no command topic: "
            "the actions taken were not recorded")
    collected = _collect(recording, streams, progress)
    runs = _RunTally(choose_run(recording, collected, run))
    rejections = ifc.Rejections()
    counts = {"observations": 0, "commands": 0, "unanswered": 0, "no_successor": 0}
    decoded, parts, used = _Decoded(), [], []
    for namespace in sorted(collected):
        stream = collected.pop(namespace)  # its buffers go once its rows are made
        _resolve_infos(stream.infos, decoded, rejections, runs.keep)
        obs = _resolve_observations(stream.observations, decoded, rejections, counts, runs)
        del stream.observations  # the values buffers, now in `obs`
        commands = _resolve_commands(stream.commands, decoded.spec, rejections, counts, runs)
        del stream.commands
        if decoded.spec is None:
            continue
        used.append(namespace or "/")
        if obs is not None:
            parts.append(_pair(obs, commands, counts))
    total = sum(len(p.states) for p in parts)
    counts["other_run_observations"] = runs.other_observations
    counts["other_run_commands"] = runs.other_commands
    if not counts["observations"] and runs.other_observations:
        raise RecordingError(
            f"{recording.label} holds no valid observation of {runs.keep.describe()}; its "
            f"observations are of {describe_found(runs.found, 'observations')}: choose one "
            "with --run-id N (without --run-id: the only run or the noted one; --run-id all: "
            "every run)")
    if decoded.spec is None or not total:
        raise RecordingError(
            f"{recording.label} holds no complete transition (an observation, the command "
            f"answering it and the next observation of the same episode): "
            f"{counts['observations']} observations, {counts['commands']} commands, "
            f"rejected: {rejections.summary()}")
    counts["rejected"] = rejections.total
    counts["transitions"] = total
    episodes = sum(p.episodes for p in parts)
    parts = [p for p in parts if len(p.states)]

    def joined(name: str) -> np.ndarray:
        arrays = [getattr(p, name) for p in parts]
        return arrays[0] if len(arrays) == 1 else np.concatenate(arrays)

    return LoggedTransitions(
        joined("states"), joined("actions"), joined("rewards"), joined("next_states"),
        joined("terminals"), joined("next_masks"), joined("next_actions"),
        tuple(decoded.spec.sub_action_sizes), decoded.info, used, episodes, counts,
        dict(rejections.counts), runs.keep, dict(runs.found))


def choose_run(recording: Recording, collected: dict[str, _Stream],
               run: int | str | None) -> RunFilter:
    """Whose messages to learn from (`run_choice.choose`): `run`, else the run the recorder
    noted, else the only run whose valid observations are in the collected streams."""
    return choose(recording.label, recording.run_ids, lambda: _observed_runs(collected), run,
                  "observations")


def _observed_runs(collected: dict[str, _Stream]) -> Counter:
    """The valid observations of every run id in the collected streams (their buffers are
    only read)."""
    tally = _RunTally(RunFilter(None, every=True))
    for stream in collected.values():
        for _, raw in _checked_groups(stream.observations, tally).slow:
            _slow_observation(raw, None, tally)
    return tally.found
