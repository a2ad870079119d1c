"""The acceptance state machines without ROS: every branch of the learner's per-stream decision
(begin, step, resend, stale, unknown-step, sessions, the re-join rule) and of the sim's command
acceptance (lockstep and realtime), with the time passed in."""

from __future__ import annotations

import subprocess
import sys

from marl_ros.ros.acceptance import (
    DEFAULT_RESEND_TIMEOUT,
    MAX_SESSIONS_PER_STREAM,
    Act,
    CommandAcceptance,
    Rejections,
    SessionState,
    StreamAcceptance,
)

SESSION = 7


def stream(realtime: bool = False) -> StreamAcceptance[list[str]]:
    return StreamAcceptance(list, realtime=realtime)


def joined(acc: StreamAcceptance[list[str]], episode: int, step: int, now: float = 0.0,
           in_episode: bool = True) -> SessionState[list[str]]:
    """A session that acted on (episode, step) at `now`."""
    state, _ = acc.session(SESSION)
    acc.acted(state, episode, step, now, in_episode)
    return state


# ----- the learner: one stream ---------------------------------------------------------------


def test_the_first_observation_of_a_session_begins_at_any_step():
    acc = stream()
    state, restarted = acc.session(SESSION)
    assert not restarted and state.key is None and state.payload == []
    assert acc.decide(state, 4, 17, 0.0).act is Act.BEGIN  # joins the running episode
    assert state.key is None  # deciding changes nothing: the node reports what it did
    acc.acted(state, 4, 17, 1.0, in_episode=True)
    assert (state.key, state.acted_at, state.in_episode) == ((4, 17), 1.0, True)


def test_lockstep_steps_on_the_next_step_and_resends_on_the_same_one():
    acc = stream()
    state = joined(acc, 2, 5)
    assert acc.decide(state, 2, 6, 0.1).act is Act.STEP
    assert acc.decide(state, 2, 5, 0.1).act is Act.RESEND


def test_lockstep_refuses_a_gap_or_an_old_step():
    acc = stream()
    state = joined(acc, 2, 5)
    skip = acc.decide(state, 2, 7, 0.1)
    assert (skip.act, skip.kind) == (Act.REJECT, "unknown-step")
    assert skip.reason == "observation for episode 2 step 7, last acted on episode 2 step 5"
    old = acc.decide(state, 2, 4, 0.1)
    assert (old.act, old.kind) == (Act.REJECT, "stale")
    assert acc.decide(state, 1, 9, 0.1).kind == "stale"


def test_a_new_episode_begins_at_step_zero_only_in_lockstep():
    acc = stream()
    state = joined(acc, 2, 5)
    assert acc.decide(state, 3, 0, 0.1).act is Act.BEGIN
    assert acc.decide(state, 5, 0, 0.1).act is Act.BEGIN  # episodes may be skipped
    assert acc.decide(state, 3, 1, 0.1).kind == "unknown-step"


def test_after_the_episode_ended_its_next_step_is_not_acted_on():
    acc = stream()
    state = joined(acc, 2, 5, in_episode=False)
    assert acc.decide(state, 2, 6, 0.1).kind == "unknown-step"
    assert acc.decide(state, 3, 0, 0.1).act is Act.BEGIN


def test_realtime_acts_on_any_newer_step():
    acc = stream(realtime=True)
    state = joined(acc, 2, 5)
    assert acc.decide(state, 2, 9, 0.1).act is Act.STEP
    assert acc.decide(state, 3, 4, 0.1).act is Act.BEGIN  # a new episode at any step
    assert acc.decide(state, 2, 5, 0.1).act is Act.RESEND
    assert acc.decide(state, 2, 3, 0.1).kind == "stale"
    state.in_episode = False
    assert acc.decide(state, 2, 9, 0.1).kind == "unknown-step"


def test_sessions_are_kept_per_sim_session_most_recent_last():
    made = []
    acc = StreamAcceptance(lambda: made.append(1) or len(made))
    first, restarted = acc.session(1)
    assert first.payload == 1 and not restarted
    again, restarted = acc.session(1)
    assert again is first and not restarted and len(made) == 1
    second, restarted = acc.session(2)
    assert second.payload == 2 and restarted  # a restarted sim: a new session while one is known
    acc.session(1)
    assert list(acc.sessions) == [2, 1]
    for sid in range(3, 3 + MAX_SESSIONS_PER_STREAM):
        acc.session(sid)
    assert len(acc.sessions) == MAX_SESSIONS_PER_STREAM and 1 not in acc.sessions
    acc.clear()
    assert not acc.sessions
    state, restarted = acc.session(1)
    assert state.key is None and not restarted and list(acc.sessions) == [1]


def test_each_session_has_its_own_place():
    acc = stream()
    old = joined(acc, 2, 5)
    new, restarted = acc.session(SESSION + 1)
    assert restarted and acc.decide(new, 0, 0, 0.1).act is Act.BEGIN
    assert acc.decide(old, 2, 6, 0.1).act is Act.STEP


# ----- the re-join rule -------------------------------------------------------------------------


def test_spaced_resends_of_a_refused_observation_rejoin_there():
    acc = stream()
    timeout = acc.resend_timeout
    assert timeout == DEFAULT_RESEND_TIMEOUT
    state = joined(acc, 2, 5, now=0.0)
    t = 10.0  # long after anything was acted on
    assert acc.decide(state, 9, 3, t).kind == "unknown-step"  # first copy
    assert acc.decide(state, 9, 3, t + timeout).kind == "unknown-step"  # spaced: one
    rejoin = acc.decide(state, 9, 3, t + 2 * timeout)  # spaced: two
    assert (rejoin.act, rejoin.kind) == (Act.BEGIN, "rejoin")
    assert rejoin.reason == "the sim keeps re-sending it"


def test_copies_closer_than_the_spacing_do_not_count():
    acc = stream()
    acc.resend_timeout = 2.5  # copies count when at least 0.4 * 2.5 = 1 s apart
    state = joined(acc, 2, 5, now=0.0)
    t = 10.0
    acc.decide(state, 9, 3, t)
    assert acc.decide(state, 9, 3, t + 0.75).act is Act.REJECT  # too close: not spaced
    assert acc.decide(state, 9, 3, t + 1.5).act is Act.REJECT  # 0.75 after the last copy
    assert acc.decide(state, 9, 3, t + 2.5).act is Act.REJECT  # 1 s: spaced, one
    assert acc.decide(state, 9, 3, t + 3.5).act is Act.BEGIN  # spaced: two


def test_a_flood_never_qualifies():
    acc = stream()
    state = joined(acc, 2, 5, now=0.0)
    verdicts = {acc.decide(state, 9, 3, 10.0 + k * 0.001).act for k in range(10_000)}
    assert verdicts == {Act.REJECT}  # ten seconds of copies, each 1 ms after the last


def test_no_rejoin_while_the_stream_is_acted_on():
    acc = stream()
    timeout = acc.resend_timeout
    state = joined(acc, 2, 5, now=0.0)
    for k in range(1, 6):  # spaced copies of a forged id, and the stream keeps going
        now = k * timeout * 0.9
        assert acc.decide(state, 9, 3, now).act is Act.REJECT
        acc.acted(state, 2, 5 + k, now, in_episode=True)


def test_rejoin_waits_for_resend_timeout_since_the_last_act():
    acc = stream()
    acc.resend_timeout = 1.0
    state = joined(acc, 2, 5, now=0.0)
    acc.decide(state, 9, 3, 0.0625)
    acc.decide(state, 9, 3, 0.5)  # spaced: one
    assert acc.decide(state, 9, 3, 0.9375).act is Act.REJECT  # two, but acted < 1 s ago
    assert acc.decide(state, 9, 3, 1.375).act is Act.BEGIN


def test_another_refused_id_starts_the_count_again():
    acc = stream()
    timeout = acc.resend_timeout
    state = joined(acc, 2, 5, now=0.0)
    t = 10.0
    acc.decide(state, 9, 3, t)
    acc.decide(state, 9, 3, t + timeout)
    assert acc.decide(state, 9, 4, t + 2 * timeout).act is Act.REJECT  # another id: count 0
    assert acc.decide(state, 9, 4, t + 3 * timeout).act is Act.REJECT
    assert acc.decide(state, 9, 4, t + 4 * timeout).act is Act.BEGIN


def test_the_sims_resend_timeout_sets_the_spacing():
    acc = stream()
    acc.resend_timeout = 5.0  # a slow sim: copies 1 s apart are a flood for it
    state = joined(acc, 2, 5, now=0.0)
    assert {acc.decide(state, 9, 3, 100.0 + k).act for k in range(20)} == {Act.REJECT}


# ----- the sim: commands ------------------------------------------------------------------------


def test_lockstep_applies_only_the_command_for_the_current_step():
    acc = CommandAcceptance(SESSION)
    assert acc.decide(SESSION, 0, 0, [1, 2]).act is Act.ADVANCE
    assert acc.stepped() == (0, 0) and (acc.episode, acc.step) == (0, 1)
    duplicate = acc.decide(SESSION, 0, 0, [1, 2])
    assert (duplicate.act, duplicate.kind, duplicate.log) == (Act.REJECT, "duplicate", None)
    ahead = acc.decide(SESSION, 0, 2, [0, 0])
    assert (ahead.kind, ahead.log) == ("unknown-step", "warning")
    assert ahead.reason == "command for episode 0 step 2, the sim is at episode 0 step 1"
    acc.stepped()
    assert acc.decide(SESSION, 0, 0, [1, 2]).kind == "stale"  # no longer the last applied
    assert acc.held is None  # lockstep holds nothing


def test_commands_of_another_session_are_refused():
    acc = CommandAcceptance(SESSION)
    other = acc.decide(SESSION + 1, 0, 0, [0])
    assert (other.act, other.kind) == (Act.REJECT, "session")
    assert f"this sim is session {SESSION}" in other.reason
    assert CommandAcceptance(SESSION, realtime=True).decide(3, 0, 0, [0]).kind == "session"


def test_lockstep_episodes_move_the_current_step():
    acc = CommandAcceptance(SESSION)
    acc.stepped()
    acc.end_episode()  # the final observation is out; the next episode is current
    assert (acc.episode, acc.step) == (1, 1)
    acc.begin_episode()
    assert (acc.episode, acc.step) == (1, 0)
    assert acc.decide(SESSION, 1, 0, [0]).act is Act.ADVANCE
    assert acc.decide(SESSION, 0, 0, [0]).kind == "duplicate"  # the answer before the reset


def test_realtime_holds_the_newest_command_of_the_current_episode():
    acc = CommandAcceptance(SESSION, realtime=True)
    assert acc.decide(SESSION, 0, 0, [1]).act is Act.HOLD
    assert (acc.held, acc.held_key) == ([1], (0, 0))
    acc.stepped()
    acc.stepped()  # the sim is at step 2, still holding [1]
    assert acc.decide(SESSION, 0, 2, [2]).act is Act.HOLD and acc.held == [2]
    late = acc.decide(SESSION, 0, 1, [9])  # older than the held one
    assert (late.act, late.kind, late.log) == (Act.REJECT, "late", "info") and acc.held == [2]
    assert acc.decide(SESSION, 0, 2, [3]).act is Act.HOLD and acc.held == [3]  # same step: newest
    ahead = acc.decide(SESSION, 0, 3, [4])
    assert ahead.kind == "unknown-step" and acc.held == [3]
    assert acc.decide(SESSION, 1, 0, [4]).kind == "unknown-step"  # an episode not begun


def test_realtime_keeps_holding_across_episodes_and_refuses_the_old_episode():
    acc = CommandAcceptance(SESSION, realtime=True)
    acc.decide(SESSION, 0, 0, [1])
    acc.stepped()
    acc.end_episode()  # the final observation is out, the reset comes at the next tick
    assert acc.decide(SESSION, 0, 1, [2]).kind == "late"
    assert acc.held == [1]  # the tick after the reset still applies it
    acc.begin_episode()
    assert acc.decide(SESSION, 1, 0, [5]).act is Act.HOLD and acc.held_key == (1, 0)
    assert acc.decide(SESSION, 0, 0, [6]).kind == "late"


def test_rejections_count_per_kind_and_say_when_a_kind_is_new():
    r = Rejections()
    assert r.add("stale") and not r.add("stale") and r.add("layout")
    assert r.total == 3 and r.summary() == "layout: 1, stale: 2"
    assert Rejections().summary() == "none"


def test_the_machines_load_without_ros():
    code = ("import sys; import marl_ros.ros.acceptance; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & "
            "{'rclpy', 'std_msgs', 'geometry_msgs', 'rcl_interfaces'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
