"""Which messages the nodes act on: the acceptance state machines, as plain classes with no ROS
(the time is passed in), so that every rule is tested directly (test/test_acceptance.py). A node
decodes a message (`marl_ros.ros.messages`), asks its machine, and does what the `Verdict` says.

- `StreamAcceptance`: the learner's observations from one sim namespace. Per sim session it acts
  on the next step of the current episode, the first step of a new episode, and any step of a
  session it has not seen yet (a restarted sim, or a learner restarted from a checkpoint: it
  joins the running episode). The same observation again (the sim re-sent it) gets the same
  command again. In realtime mode any newer step of the current episode is acted on. Anything
  else is refused (stale, unknown-step); but a refused observation that keeps coming the way a
  sim re-sends an unanswered one, while nothing else is acted on, is joined there (re-join):
  lockstep never deadlocks. It also keeps the stream's run id (`check_run`: given, or adopted
  from the first sim heard) and admits a session it has not seen only while the stream's
  running session is quiet (`admit`: one sim per namespace; restarts are rate-limited).
- `CommandAcceptance`: the sim's commands. Lockstep applies only the command for the current
  (session, episode, step); realtime holds the newest command for the current episode.
- `Rejections`: the per-kind counts of what was refused (and, in another instance, of the
  harmless repeats in HARMLESS_KINDS that are ignored); `RejectionLog` also says what to log:
  the first of each kind with its reason, then at most one line per kind every
  LOG_EVERY seconds with the counts, never a payload in full.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Any, Generic, TypeVar

#: a sim's re-send period when its sim_info does not say (the sim node's default)
DEFAULT_RESEND_TIMEOUT = 0.5
#: sim sessions remembered per stream (a restarted sim is a new session; the oldest is dropped)
MAX_SESSIONS_PER_STREAM = 4
#: a copy counts as a re-send when it comes at least this fraction of resend_timeout after the
#: previous copy (a sim re-sends every resend_timeout; a flood comes faster)
RESEND_SPACING = 0.4
#: spaced re-sends of one refused observation before the learner re-joins there
RESENDS_TO_REJOIN = 2
#: refused kinds that are harmless (an answer that crossed the sim's re-send of its question):
#: counted apart from the rejections, never logged as one
HARMLESS_KINDS = frozenset({"duplicate"})
#: seconds between two log lines about rejections of one kind
LOG_EVERY = 5.0
#: characters of a rejection's reason that are logged (a reason may quote a forged payload)
REASON_CHARS = 200


class Rejections:
    """Counts rejected messages per kind; `add` says whether this kind is new (log it then, and
    summarise the counts later: a flood of garbage never floods the log)."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}

    def add(self, kind: str) -> bool:
        """Count one rejection of `kind`; True when it is the first of its kind."""
        n = self.counts.get(kind, 0) + 1
        self.counts[kind] = n
        return n == 1

    @property
    def total(self) -> int:
        """All rejections, of every kind."""
        return sum(self.counts.values())

    def summary(self) -> str:
        """`kind: count, ...` sorted by kind, or `none`."""
        if not self.counts:
            return "none"
        return ", ".join(f"{k}: {v}" for k, v in sorted(self.counts.items()))


def shorten(text: str, limit: int = REASON_CHARS) -> str:
    """`text` fit for one log line: control characters escaped, at most `limit` characters
    (a forged label or key can be megabytes long, or hold a newline that fakes a log line)."""
    cut = text[:limit]
    printable = "".join(c if c.isprintable() else repr(c)[1:-1] for c in cut)
    return printable if len(text) <= limit else f"{printable}... ({len(text)} characters)"


class RejectionLog(Rejections):
    """Rejections counted per kind, with what to log about them (the time is passed in): the
    first of a kind with its reason (shortened), then at most one line per kind every
    `every` seconds with how many came since and in total."""

    def __init__(self, what: str, every: float = LOG_EVERY) -> None:
        super().__init__()
        self.what = what  # 'observations', 'commands', ...
        self.every = every
        self._logged: dict[str, tuple[float, int]] = {}  # kind -> (when, count then)

    def note(self, kind: str, reason: str, now: float, where: str = "") -> str | None:
        """Count one rejection of `kind`; the line to log about it now, or None."""
        first = self.add(kind)
        count = self.counts[kind]
        if first:
            self._logged[kind] = (now, count)
            return (f"rejected {self.what[:-1]}{where} ({kind}): {shorten(reason)}; further "
                    f"'{kind}' rejections are counted (a line every {self.every:g} s at most)")
        when, then = self._logged[kind]
        if now - when < self.every:
            return None
        self._logged[kind] = (now, count)
        return (f"{count - then} more {self.what} rejected as '{kind}' in the last "
                f"{now - when:.0f} s ({count} in total)")


class Act(Enum):
    """What a node does with a message."""

    BEGIN = "begin"  # learner: start an episode at this observation (Agent.begin_episode)
    STEP = "step"  # learner: learn from this step and answer it (Agent.step)
    RESEND = "resend"  # learner: send the last command again (the sim re-sent, learn nothing)
    ADVANCE = "advance"  # sim: apply the command's actions now (lockstep)
    HOLD = "hold"  # sim: the command is held for the next tick (realtime)
    REJECT = "reject"  # never apply it; count it under `kind`


@dataclass(frozen=True)
class Verdict:
    """A machine's answer: the act, and for a rejection (or a re-join, BEGIN with kind
    'rejoin') the kind to count it under, the reason, and how the first of its kind is logged
    ('warning', 'info', or None: only counted)."""

    act: Act
    kind: str = ""
    reason: str = ""
    log: str | None = "warning"


BEGIN = Verdict(Act.BEGIN)
STEP = Verdict(Act.STEP)
RESEND = Verdict(Act.RESEND)
ADVANCE = Verdict(Act.ADVANCE)
HOLD = Verdict(Act.HOLD)

Payload = TypeVar("Payload")


@dataclass
class SessionState(Generic[Payload]):
    """One sim session on one stream: where the learner is in it, and the node's own things
    (`payload`: the learner node keeps the session's Agent and last command there)."""

    payload: Payload
    key: tuple[int, int] | None = None  # (episode, step) last acted on
    in_episode: bool = False  # the episode of `key` goes on (it did not end there)
    acted_at: float = 0.0  # when the last observation was acted on
    rejected_key: tuple[int, int] | None = None  # last (episode, step) refused
    rejected_last: float = 0.0  # when its latest copy came
    rejected_spaced: int = 0  # copies that came like a sim's re-sends (spaced in time)
    answered_at: float | None = None  # when a repeat was last answered (None: none since
    # the last act)


@dataclass
class Copies:
    """Copies of one observation of another run or of a new session, counted as
    `SessionState` counts a refused observation's copies (whether they come as a sim
    re-sends)."""

    rejected_key: tuple[int, int, int] | None = None  # (run or session, episode, step)
    rejected_last: float = 0.0
    rejected_spaced: int = 0


class StreamAcceptance(Generic[Payload]):
    """The learner's acceptance of the observations of one stream (one sim namespace), per
    sim session: `session(id)` finds or starts the session, `decide` says what to do with an
    observation, `acted` records that the node did it."""

    def __init__(self, new_payload: Callable[[], Payload], realtime: bool = False,
                 resend_timeout: float = DEFAULT_RESEND_TIMEOUT,
                 max_sessions: int = MAX_SESSIONS_PER_STREAM, run: int | None = None) -> None:
        self.new_payload = new_payload
        self.realtime = realtime
        self.resend_timeout = resend_timeout  # the sim's (from its sim_info)
        self.max_sessions = max_sessions
        self.sessions: collections.OrderedDict[int, SessionState[Payload]] = \
            collections.OrderedDict()
        self.run = run  # the run id: given (never changes), or adopted (None until then)
        self.run_given = run is not None
        self.last_acted = -math.inf  # when anything of this stream was last acted on
        self.admitted_at = -math.inf  # when a new session was last admitted
        self._foreign = Copies()  # copies of another run's observation
        self._newcomer = Copies()  # copies of a new session's observation

    def session(self, session: int) -> tuple[SessionState[Payload], bool]:
        """The state of sim session `session` (most recent last; a new one drops the oldest
        beyond `max_sessions`), and whether it is a new session while others were known (a
        restarted sim)."""
        state = self.sessions.get(session)
        if state is not None:
            self.sessions.move_to_end(session)
            return state, False
        state = SessionState(self.new_payload())
        self.sessions[session] = state
        while len(self.sessions) > self.max_sessions:
            self.sessions.popitem(last=False)
        return state, len(self.sessions) > 1

    def clear(self) -> None:
        """Forget every session (the learner was rebuilt)."""
        self.sessions.clear()

    def check_run(self, run: int | None, episode: int, step: int, now: float) -> \
            Verdict | None:
        """None when an observation of run `run` may be acted on (the first acted on sets an
        adopted run id: `acted`), else a rejection ('run') or a switch to `run` (BEGIN, kind
        'run-switch'). A given run id never changes. An adopted one changes as the learner
        re-joins a sim: when an observation of another run keeps coming the way a sim re-sends
        an unanswered one while nothing of this stream is acted on (a sim restarted by hand
        without a run id; never a replay into a live run)."""
        if run is not None and (run == self.run or self.run is None):
            return None
        if run is None:
            return Verdict(Act.REJECT, "run", "the observation has no run id (the header of "
                           "before run ids: an old recording, or a sim written to an older "
                           "contract; msg_docs/observation.md)")
        if not self.run_given and self._resent_while_stuck(self._foreign, (run, episode, step),
                                                           now, self.last_acted):
            return Verdict(Act.BEGIN, "run-switch", f"the sim of run {run} keeps re-sending and "
                           f"nothing of run {self.run} comes")
        return Verdict(Act.REJECT, "run", f"observation of run {run}, this stream serves run "
                       f"{self.run} (another run's sim on the same topics, or a replay)")

    def admit(self, session: int, episode: int, step: int, now: float) -> Verdict | None:
        """None when observation (episode, step) of sim session `session` may be acted on,
        else a rejection ('session'). A session not seen before is admitted at once when the
        stream has none; while it has one, as the re-join rule says (lockstep: the new
        session's observation keeps coming the way a sim re-sends an unanswered one while
        nothing of the stream is acted on, i.e. the running sim is gone and a restarted one
        waits; realtime: nothing acted on for resend_timeout), and at most one new session
        per resend_timeout. A flood of made-up sessions never qualifies."""
        if session in self.sessions:
            return None
        timeout = self.resend_timeout
        if self.sessions:
            waiting = (now - self.last_acted >= timeout if self.realtime else
                       self._resent_while_stuck(self._newcomer, (session, episode, step), now,
                                                self.last_acted))
            if not waiting or now - self.admitted_at < timeout:
                return Verdict(Act.REJECT, "session", f"a new session {session} while the "
                               "stream's session is running (one sim per namespace; a "
                               "restarted sim is joined once it keeps re-sending and nothing "
                               "else comes)")
        self.admitted_at = now
        return None

    def decide(self, state: SessionState[Payload], episode: int, step: int,
               now: float) -> Verdict:
        """What to do with the observation (episode, step) of this session, arriving at
        `now`."""
        key = (episode, step)
        last = state.key
        if last is None:
            return BEGIN
        if key == last:  # the sim re-sent: answer again, but never a flood of copies
            answered = state.answered_at
            if answered is not None and now - answered < RESEND_SPACING * self.resend_timeout:
                return Verdict(Act.REJECT, "duplicate", "a copy of an observation just "
                               "answered", None)
            state.answered_at = now
            return RESEND
        if episode == last[0] and state.in_episode and (
                step == last[1] + 1 or (self.realtime and step > last[1])):
            return STEP
        if episode > last[0] and (step == 0 or self.realtime):
            return BEGIN
        if self._resent_while_stuck(state, key, now, state.acted_at):
            # The sim keeps re-sending this observation and nothing else comes: our place in
            # its stream is wrong (e.g. we joined at a forged message). Join here.
            return Verdict(Act.BEGIN, "rejoin", "the sim keeps re-sending it")
        return Verdict(Act.REJECT, "stale" if key < last else "unknown-step",
                       f"observation for episode {episode} step {step}, last acted on "
                       f"episode {last[0]} step {last[1]}")

    def acted(self, state: SessionState[Payload], episode: int, step: int, now: float,
              in_episode: bool, run: int | None = None) -> bool:
        """The node acted on (episode, step) of run `run` at `now` (BEGIN or STEP succeeded);
        `in_episode`: the episode goes on after it. True when this adopted or switched the
        stream's run id."""
        changed = run is not None and run != self.run
        if changed:
            self.run = run
        state.key = (episode, step)
        state.acted_at = self.last_acted = now
        state.in_episode = in_episode
        state.answered_at = None
        return changed

    def _resent_while_stuck(self, copies: Any, key: tuple[int, ...], now: float,
                            acted_at: float) -> bool:
        """True when a refused observation arrives the way a sim re-sends an unanswered one
        (the same ids again, each time at least RESEND_SPACING resend_timeout after the
        previous copy, RESENDS_TO_REJOIN times in a row) while nothing has been acted on
        since `acted_at` for resend_timeout. A copy sooner than that starts the count again,
        so a flood of copies, as garbage comes, never qualifies. `copies` keeps the count (a
        SessionState, or one of the stream's Copies)."""
        timeout = self.resend_timeout
        if key != copies.rejected_key:
            copies.rejected_key, copies.rejected_last, copies.rejected_spaced = key, now, 0
            return False
        spaced = now - copies.rejected_last >= RESEND_SPACING * timeout
        copies.rejected_spaced = copies.rejected_spaced + 1 if spaced else 0
        copies.rejected_last = now
        return copies.rejected_spaced >= RESENDS_TO_REJOIN and now - acted_at >= timeout


class CommandAcceptance:
    """The sim's acceptance of commands, and its place in its run: `episode` and `step` of the
    current observation (the node moves them with `stepped`, `end_episode`, `begin_episode`).
    Lockstep applies the command for the current step only; realtime holds the newest command
    for the current episode (`held`, applied at every tick)."""

    def __init__(self, session: int, realtime: bool = False, run: int | None = None) -> None:
        self.session = session
        self.realtime = realtime
        self.run = run  # the sim's run id: commands that carry another one are refused
        self.episode = 0
        self.step = 0
        self.last_applied: tuple[int, int] | None = None  # (episode, step) last stepped on
        self.held: list[int] | None = None  # realtime: the actions applied at each tick
        self.held_key: tuple[int, int] | None = None  # the (episode, step) they answered

    def decide(self, session: int, episode: int, step: int, actions: list[int],
               run: int | None = None) -> Verdict:
        """What to do with a (well-formed) command for (session, episode, step) of run `run`
        (None: a command without a run id, bound to the session all the same); realtime
        holds `actions` when the command is the newest for the current episode."""
        if session != self.session:
            return Verdict(Act.REJECT, "session",
                           f"command for session {session}, this sim is session "
                           f"{self.session} (a stale command from before a restart, or meant "
                           "for another sim)")
        if run is not None and run != self.run:
            return Verdict(Act.REJECT, "run", f"command of run {run}, this sim is of run "
                           f"{self.run}")
        ids = (episode, step)
        current = (self.episode, self.step)
        if not self.realtime:
            if ids == current:
                return ADVANCE
            if ids == self.last_applied:  # our re-send crossed the answer: harmless
                return Verdict(Act.REJECT, "duplicate", "an answer already applied", None)
            return self._unexpected(ids)
        if episode == self.episode and step <= self.step and (
                self.held_key is None or ids >= self.held_key):
            self.held = actions
            self.held_key = ids
            return HOLD
        if ids < current:
            return Verdict(Act.REJECT, "late", f"command for episode {episode} step {step} "
                           "arrived after a newer one or after its episode ended", "info")
        return self._unexpected(ids)

    def stepped(self) -> tuple[int, int]:
        """The sim stepped on the command for its current step: the next step is current.
        Returns the (episode, step) answered."""
        answered = (self.episode, self.step)
        self.step += 1
        self.last_applied = answered
        return answered

    def end_episode(self) -> None:
        """The episode ended: the next one is current (its step 0 once `begin_episode`)."""
        self.episode += 1

    def begin_episode(self) -> None:
        """The sim reset: step 0 of the current episode."""
        self.step = 0

    def _unexpected(self, ids: tuple[int, int]) -> Verdict:
        current = (self.episode, self.step)
        return Verdict(Act.REJECT, "stale" if ids < current else "unknown-step",
                       f"command for episode {ids[0]} step {ids[1]}, the sim is at episode "
                       f"{current[0]} step {current[1]}")
