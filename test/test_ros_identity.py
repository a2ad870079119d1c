"""Run identity and hostile input over real DDS (issue 13, items 1 and 2): the learner acts only
on its run's observations, `marl-ros launch` refuses a graph another service uses, its
monitor takes only its learner's episodes and statistics, a replayed log is never learned,
and no message can crash, deadlock or poison the learner.

Two live runs, each shared by several checks: sim, learner and recorder started by hand (`ros2
run` style, one run id given to all) under forged input of every kind; then `marl-ros launch`
runs side by side on one domain (a second one refused, one in its own namespace isolated),
with forged episodes and statistics and the first run's recording replayed into them. Each run
is stopped with SIGINT once the input is through and compared with the in-process runner for
the steps it took: bit for bit."""

from __future__ import annotations

import json
import math
import os
import re
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from recording_helpers import RECORDER, Processes
from ros_helpers import (
    Probe,
    in_process_run,
    marl_ros_cli,
    rejection_counts,
    same_arrays,
    start_learner,
    start_sim,
    stopped_steps,
)
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout, String

from marl_ros.core.agent import Agent
from marl_ros.recording.mcap_io import open_recording
from marl_ros.ros import messages, topics
from marl_ros.ros.acceptance import Act, StreamAcceptance
from marl_ros.ros.procs import DomainLease, python_cmd, spawn, stop, wait_for
from marl_ros.ros.records import MalformedMessage

RUN = 271828182845  # the run id given to every node of the hand-started run
SEED = 3
NAMES, SIZES = ("vertical", "horizontal"), (3, 3)
GRID = messages.ObservationSpec(("row", "col"), NAMES, SIZES)
MASKS = [np.ones(3, bool), np.ones(3, bool)]
LOG_EVERY = 5.0  # acceptance.LOG_EVERY: a line per kind at most this often after the first

# timing-sensitive under a second pytest worker: run after the rest, alone (Makefile)
pytestmark = pytest.mark.alone


def _serialize(msg: object) -> bytes:
    from rclpy.serialization import serialize_message

    return serialize_message(msg)


def _observation(run: int | None, session: int, episode: int, step: int) -> bytes:
    return messages.ObservationEncoder(GRID, run).serialize(
        session, episode, step, False, False, np.array([1.0, 1.0]), None, MASKS)


class Attacker:
    """The test process's forged input on the hand-started run's topics, and what it sees of
    the real messages (the latest observation, the sim's sim_info)."""

    def __init__(self, probe: Probe) -> None:
        self.probe = probe
        node = probe.node
        self.latest: messages.Observation | None = None
        self.early: bytes | None = None  # a real observation of step 3 or later, kept
        self.info: dict | None = None
        self.stats: list[dict[str, float]] = []
        node.create_subscription(Float64MultiArray, "/observation", self._on_observation,
                                 topics.STEP_QOS, raw=True)
        node.create_subscription(String, "/sim_info", self._on_info, topics.INFO_READER_QOS,
                                 raw=True)
        node.create_subscription(Float64MultiArray, "/learner_stats",
                                 lambda m: self.stats.append(messages.decode_stats(m)),
                                 topics.STREAM_QOS)
        self.obs_pub = node.create_publisher(Float64MultiArray, "/observation", topics.STEP_QOS)
        # latched like a sim's (a learner reads sim_info transient local), deep for bursts
        self.info_pub = node.create_publisher(String, "/sim_info",
                                              topics.reliable_qos(100, latched=True))

    def _on_observation(self, raw: bytes) -> None:
        try:
            obs = messages.decode_observation(raw)
        except MalformedMessage:
            return
        if obs.run == RUN and obs.session == (self.info or {}).get("session"):
            self.latest = obs
            # old by the time it is flooded; one the learner answers (not an episode's last)
            if self.early is None and obs.step >= 3 and not (obs.terminal or obs.truncated):
                self.early = raw

    def _on_info(self, raw: bytes) -> None:  # the sim's, not our own forgeries
        try:
            info = messages.decode_sim_info(raw)
        except MalformedMessage:
            return
        if info.get("run") == RUN and self.info is None:
            self.info = info

    def settle(self) -> None:
        """Wait until the learner has taken all that was sent: every message acknowledged, and
        its rejection count the same in two statistics in a row (published 0.5 s apart)."""
        from rclpy.duration import Duration

        def done() -> bool:
            if not all(p.wait_for_all_acked(Duration(seconds=0)) for p in
                       (self.obs_pub, self.info_pub)):
                self.stats.clear()
                return False
            recent = [s["rejected"] for s in self.stats[-3:]]
            return len(recent) == 3 and len(set(recent)) == 1

        self.stats.clear()
        self.probe.wait_for(done, 60, "the learner to take the forged messages")

    def pace(self, seconds: float) -> None:
        """Spin for `seconds` (the attacker's sending rate, not a synchronisation)."""
        until = time.monotonic() + seconds
        while time.monotonic() < until:
            self.probe.spin(max(0.0, until - time.monotonic()))

    def send_infos(self, texts: list[str | bytes]) -> None:
        """One by one, 20 ms apart: the learner's sim_info reader is 10 deep, a burst would
        lose some in it (as DDS keep-last does) before they are counted."""
        for text in texts:
            self.info_pub.publish(text if isinstance(text, bytes) else
                                  _serialize(String(data=text)))
            self.pace(0.02)

    def send_observations(self, payloads: list[bytes], every: float = 0.0) -> None:
        """At full speed, or one every `every` seconds."""
        for k, raw in enumerate(payloads):
            self.obs_pub.publish(raw)
            if every:
                self.pace(every)
            elif k % 50 == 0:
                self.probe.spin(0.0)


def wrong_typed_infos(real: dict) -> list[str | bytes]:
    """sim_info of every wrong type, garbage and oversize (the TypeError of issue 13 was
    state_labels as an integer)."""
    bad = [dict(real, state_labels=2), dict(real, sub_action_sizes=3),
           dict(real, sub_action_sizes=["3", "3"]), dict(real, gamma="0.9"),
           dict(real, session="x"), dict(real, domain=5), dict(real, resend_timeout=-1.0),
           dict(real, rows="6"), dict(real, sub_action_names=[1, 2]),
           dict(real, sub_action_choices=[["up"], ["left"]]), dict(real, run=True)]
    texts: list[str | bytes] = [json.dumps(info) for info in bad]
    texts += ["[" * 100_000, json.dumps({"label": "x" * 1_000_000}), "not json",
              b"\x00\x01\x00\x00\xff\xff\xff\x7f\xfe\xfe",  # a CDR string of ~2 GB: truncated
              b"\x00\x01\x00\x00\x05\x00\x00\x00\xff\xfe\xfd\xfc\x00"]  # not UTF-8
    return texts


def forged_infos(real: dict) -> list[str]:
    """Valid-looking sim_info: of the real session but another shape (must not displace the
    real one: that deadlocked the learner), of a made-up session, of another run."""
    other_shape = dict(real, sub_action_sizes=[4, 4], state_labels=["a", "b", "c"],
                       sub_action_choices=[["a", "b", "c", "d"]] * 2)
    return [json.dumps(other_shape), json.dumps(dict(real, session=real["session"] + 1)),
            json.dumps(dict(real, run=RUN + 1))]


def made_up_sessions(sessions: int, steps: int) -> list[bytes]:
    """Observations of sessions no sim has, of another run, of no run and of this run."""
    out = []
    for k in range(sessions):
        for run in (RUN + 1, None, RUN):
            out += [_observation(run, 10**9 + k, 0, step) for step in range(steps)]
    return out


def huge_payloads() -> list[bytes]:
    """An observation of 10^5 fields and one whose label is 10^5 characters long (with a
    forged log line in it): refused, and never logged in full."""
    long = Float64MultiArray(layout=MultiArrayLayout(dim=[
        MultiArrayDimension(label="x" * 100_000 + "\n[ERROR] forged line", size=1, stride=1)]),
        data=[1.0])
    many = Float64MultiArray(layout=MultiArrayLayout(dim=[
        MultiArrayDimension(label=f"f{k}", size=1, stride=1) for k in range(100_000)]))
    return [_serialize(long), _serialize(many)]


def stale_flood(attacker: Attacker, bursts: int = 8, copies: int = 400) -> bytes:
    """Copies of one old real observation at full speed, in bursts with pauses longer than the
    re-join spacing between them (a flood, however paced, must never re-join the learner)."""
    stale = attacker.early
    assert stale is not None
    for _ in range(bursts):
        attacker.send_observations([stale] * copies)
        attacker.probe.spin(0.3)
    return stale


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Both live runs (what the tests check afterwards): `marl-ros launch` twice side by side
    on one domain, one in its own namespace, while the hand-started run goes on on another
    domain; then forged episodes and statistics and the hand run's recording into the launch."""
    tmp = tmp_path_factory.mktemp("identity")
    with DomainLease() as launched, DomainLease() as by_hand:
        main = _launch(launched.env, tmp / "main", "--steps", "1000000", "--seed", "4")
        aside = _launch(launched.env, tmp / "aside", "--steps", "1500", "--seed", "6",
                        "--namespace", "/run2")
        try:  # the launches are stopped whatever fails (else they run on for later tests)
            nodes = Processes(by_hand.env, tmp)
            probe = Probe(by_hand.env)
            try:
                hand = _hand_run(nodes, probe, tmp, by_hand)
            finally:
                probe.close()
                nodes.stop_all()
            probe = Probe(launched.env)
            try:
                launch = _into_the_launch(probe, launched, tmp, main, aside, hand["recording"])
            finally:
                probe.close()
        finally:
            stop(main)
            stop(aside)
    yield {"hand": hand, "launch": launch}


def _hand_run(nodes: Processes, probe: Probe, tmp: Path, lease: DomainLease) -> dict:
    rec, checkpoint = tmp / "hand.mcap", tmp / "learner.npz"
    recorder = nodes.start(RECORDER, "-o", str(rec), "--topics", "/observation", "/command",
                           "/sim_info", "/episodes", "/learner_stats", "--ros-args", "-p",
                           f"run_id:={RUN}", name="recorder")
    attacker = Attacker(probe)
    probe.wait_for(lambda: probe.node.count_subscribers("/observation") >= 2, 60,
                   "the recorder to subscribe")
    # Held until the learner, the recorder and the probe listen (the probe's /episodes comes
    # after the refused launch below: until then the run waits, its nodes alive).
    sim = start_sim(nodes, "gridworld", f"seed:={SEED}", f"run_id:={RUN}",
                    "wait_for_subscribers:=3")
    learner = start_learner(nodes, f"seed:={SEED}", f"run_id:={RUN}",
                            f"checkpoint:={checkpoint}", "wait_for_subscribers:=2")
    probe.wait_for(lambda: attacker.info is not None and "learner gtd/mar" in nodes.log(learner),
                   60, "the sim and the learner to start")
    refused = marl_ros_cli("launch", "--domain", "gridworld", "--steps", "100", "--out",
                           str(tmp / "refused"), "--quiet", env=nodes.env, timeout=60)
    probe.node.create_subscription(Float64MultiArray, "/episodes", lambda _m: None,
                                   topics.HISTORY_QOS)
    # well into the run (just after it is built the learner may be busy for a moment, and a
    # reader of sim_info 10 deep would lose some of what comes meanwhile)
    probe.wait_for(lambda: attacker.latest is not None and attacker.latest.episode >= 1, 60,
                   "the learner to learn")
    started = time.monotonic()
    attacker.send_infos(wrong_typed_infos(attacker.info) + forged_infos(attacker.info))
    attacker.settle()
    attacker.send_observations(made_up_sessions(sessions=100, steps=4) + huge_payloads(),
                               every=0.001)
    attacker.settle()
    stale = stale_flood(attacker)
    attacker.send_infos(forged_infos(attacker.info))  # again, long after the first
    attacker.settle()
    attack_s = time.monotonic() - started
    alive = learner.poll() is None and sim.poll() is None
    codes = {"learner": stop(learner), "sim": stop(sim), "recorder": stop(recorder)}
    stale_key = messages.decode_observation(stale).key
    return {"refused": refused, "alive": alive, "codes": codes, "checkpoint": checkpoint,
            "learner_log": nodes.log(learner), "sim_log": nodes.log(sim),
            "recorder_log": nodes.log(recorder), "recording": rec, "attack_s": attack_s,
            "stale_commands": _commands_for(rec, stale_key), "domain": lease.domain_id,
            "info": attacker.info, "refused_out": tmp / "refused"}


def _commands_for(rec: Path, key: tuple[int, int, int]) -> int:
    """The commands for (session, episode, step) `key` in the recording. (The recorder keeps
    them all; the probe, which takes one message per spin, may drop some from its queue.)"""
    count = 0
    for m in open_recording(rec).messages(["/command"]):
        try:
            count += messages.decode_command(m.data, NAMES, SIZES).key == key
        except MalformedMessage:
            continue
    return count


def _lines_per_kind(log: str, what: str) -> dict[str, int]:
    """How many log lines each rejection kind got (the first one and the repeats)."""
    lines: dict[str, int] = {}
    for kind in re.findall(rf"rejected {what[:-1]} [^(]*\(([\w-]+)\):", log):
        lines[kind] = lines.get(kind, 0) + 1
    for kind in re.findall(rf"more {what} rejected as '([\w-]+)'", log):
        lines[kind] = lines.get(kind, 0) + 1
    return lines


def test_launch_refuses_a_graph_where_another_service_runs(live):
    """Refused when the service is seen within the discovery window; on a machine so loaded
    that it is not, the launch runs beside it isolated, exactly as alone (issue 13 accepts
    both; launch against launch is the lock's, always refused: below)."""
    refused = live["hand"]["refused"]
    if refused.returncode == 0:
        out = live["hand"]["refused_out"]
        ros = Agent.load(out / "checkpoint.npz")
        agent, _ = in_process_run("gridworld", 0, 100)
        assert ros.total_steps == 100 and same_arrays(ros.theta, agent.theta)
        return
    assert refused.returncode == 2, refused.stdout + refused.stderr
    line = refused.stderr.strip()
    assert len(line.splitlines()) == 1 and "Traceback" not in line
    assert f"ROS_DOMAIN_ID={live['hand']['domain']}" in line and "--namespace" in line
    assert re.search(r"another service uses this ROS graph .*: it publishes "
                     r"/(learner_stats|sim_info|episodes|omega)", line), line


def test_forged_input_is_refused_counted_and_the_run_stays_exact(live):
    assert live["hand"]["alive"], "the run ended before the forged input was through"
    # (under the flood of huge payloads the recorder may fall behind the writers' history: it
    # then logs and notes what it lost, and still exits 0 on SIGINT, as any node)
    assert live["hand"]["codes"] == {"learner": 0, "sim": 0, "recorder": 0}
    log = live["hand"]["learner_log"]
    counts = rejection_counts(log, "observations")
    # no run id, another run's, a made-up session of this run, wrong-typed and forged sim_info
    # (a loaded learner's reader, 100 deep, may lose some of a fast stream: lower bounds)
    assert counts["run"] >= 400 and counts["session"] >= 200, counts
    assert counts["sim_info-value"] >= 11 and counts["sim_info-layout"] >= 5, counts
    assert counts["sim_info-conflict"] >= 2 and counts["sim_info-run"] >= 2, counts
    assert counts["stale"] > 100, counts
    assert "Traceback" not in log and "re-joining" not in log and "rejoin" not in counts
    # logged at most once per kind every few seconds, no payload in full
    bound = 1 + math.ceil(live["hand"]["attack_s"] / LOG_EVERY)
    assert all(n <= bound for n in _lines_per_kind(log, "observations").values()), \
        _lines_per_kind(log, "observations")
    assert max(map(len, log.splitlines())) < 1000
    assert "\n[ERROR] forged line" not in log
    # never applied: exactly the in-process run for the steps it took
    ros = Agent.load(live["hand"]["checkpoint"])
    steps = ros.total_steps
    assert steps == stopped_steps(log) and steps > 0
    agent, returns = in_process_run("gridworld", SEED, steps)
    assert same_arrays(ros.theta, agent.theta) and same_arrays(ros.omega, agent.omega)
    assert ros.episodes == len(returns)


def test_a_flood_of_a_stale_observation_never_rejoins(live):
    # answered when it was current (maybe twice: a re-send), never after; at least once unless
    # the recorder reports commands lost (a flood can make it fall behind, see above)
    lost = open_recording(live["hand"]["recording"]).lost.get("/command", 0)
    assert (0 if lost else 1) <= live["hand"]["stale_commands"] <= 2
    assert "re-joining" not in live["hand"]["learner_log"]
    assert "Traceback" not in live["hand"]["sim_log"] + live["hand"]["recorder_log"]


def test_the_recording_notes_its_run(live):
    from mcap.reader import make_reader

    assert open_recording(live["hand"]["recording"]).verify()  # complete, readable
    with live["hand"]["recording"].open("rb") as handle:
        metadata = {m.name: m.metadata for m in make_reader(handle).iter_metadata()}
    assert metadata["marl_ros"] == {"run_id": str(RUN)}


def test_offline_reading_of_the_recording_equals_one_decode_per_message(live):
    """The recording has the headers with run ids and the forged input of every kind: the
    streaming reader of learn-offline (its fast path reads the run id too) gives exactly
    what decoding each message in turn gives."""
    from test_offline_scale import assert_same_transitions

    logged, _ = assert_same_transitions([live["hand"]["recording"]])
    assert len(logged) > 1000 and logged.rejections
    # the run its recorder noted; the forged steps of other runs are left out, not learned
    assert (logged.runs.run, logged.runs.chosen_by) == (RUN, "noted by the recorder")
    others = {run: n for run, n in logged.run_counts.items() if run != RUN}
    assert others and logged.counts["other_run_observations"] == sum(others.values())


# ----- marl-ros launch: side by side, forged episodes, a replay -------------------------------


def _launch(env: dict[str, str], out: Path, *extra: str):  # noqa: ANN202 - a Popen
    return spawn(python_cmd("marl_ros.cli", "launch", "--domain", "gridworld", "--out",
                            str(out), "--quiet", *extra), env=env)


def _into_the_launch(probe: Probe, lease: DomainLease, tmp: Path, main: Any, aside: Any,
                     recording: Path) -> dict:
    """A second launch on the first one's graph, forged episodes and statistics, the hand
    run's recording replayed; then the first launch is stopped (SIGINT)."""
    wait_for(lambda: "learning gtd/mar" in _log(tmp / "main", "learner"), 90,
             "the first launch to learn")
    second = marl_ros_cli("launch", "--domain", "gridworld", "--steps", "100", "--out",
                          str(tmp / "second"), "--quiet", env=lease.env)
    _forge_episodes_and_stats(probe)
    replay = marl_ros_cli("replay", str(recording), "--fast", "-w", "1", env=lease.env,
                          timeout=120)
    aside_code = aside.wait(timeout=120)
    _forge_episodes_and_stats(probe)
    os.kill(main.pid, signal.SIGINT)
    return {"second": second, "replay": replay, "aside_code": aside_code,
            "main_code": main.wait(timeout=60), "domain": lease.domain_id, "out": tmp}


def test_a_second_launch_on_the_graph_is_refused(live):
    second = live["launch"]["second"]
    assert second.returncode == 2 and not (live["launch"]["out"] / "second").exists()
    line = second.stderr.strip()
    assert f"ROS_DOMAIN_ID={live['launch']['domain']}" in line and "--namespace" in line
    assert "another marl-ros launch (pid" in line and len(line.splitlines()) == 1


def test_a_replay_and_forged_episodes_do_not_enter_a_launch_run(live):
    launch = live["launch"]
    assert launch["replay"].returncode == 0, launch["replay"].stderr
    assert launch["main_code"] == 128 + signal.SIGINT
    out = launch["out"] / "main"
    summary = _check_exact(out, seed=4)
    counts = rejection_counts(_log(out, "learner"), "observations")
    assert counts["run"] > 0 and counts["sim_info-run"] >= 1, counts  # the replay, refused
    assert summary["refused_by_the_monitor"]["run"] >= 2 * 2 * 20, summary
    assert summary["refused_by_the_monitor"]["layout"] >= 2 * 20, summary
    sim_counts = rejection_counts(_log(out, "sim"), "commands")
    assert sim_counts["session"] > 0, sim_counts  # the replayed commands


def test_a_launch_in_its_own_namespace_runs_beside_isolated(live):
    launch = live["launch"]
    assert launch["aside_code"] == 0, _log(launch["out"] / "aside", "learner")
    aside = _check_exact(launch["out"] / "aside", seed=6)
    main = json.loads((launch["out"] / "main" / "summary.json").read_text())
    assert aside["namespace"] == "/run2" and aside["final_stats"]["steps"] == 1500
    assert aside["run_id"] != main["run_id"] and not aside["refused_by_the_monitor"]


def _forge_episodes_and_stats(probe: Probe) -> None:
    """Episodes and statistics of another run and of no run (the layout before run ids)."""
    episodes = probe.node.create_publisher(Float64MultiArray, "/episodes", topics.HISTORY_QOS)
    stats = probe.node.create_publisher(Float64MultiArray, "/learner_stats", topics.STREAM_QOS)
    probe.wait_for(lambda: episodes.get_subscription_count() and stats.get_subscription_count(),
                   30, "the monitor to subscribe")
    forged_episode = {k: 1.0 for k in messages.EPISODE_FIELDS} | {"return": 1e9, "run": 7.0}
    forged_stats = {k: 1.0 for k in messages.STATS_FIELDS} | {"steps": 1e9, "run": 7.0}
    garbage = Float64MultiArray(layout=MultiArrayLayout(dim=[MultiArrayDimension(
        label="stats", size=1, stride=1)]), data=[1e9])
    for _ in range(20):
        for publisher, forged, before_runs in (
                (episodes, messages.encode_episode(forged_episode), _before_runs("episode", 6)),
                (stats, messages.encode_stats(forged_stats), _before_runs("stats", 9))):
            publisher.publish(forged)  # of another run
            publisher.publish(before_runs)  # without a run id
            publisher.publish(garbage)  # no such layout
    probe.wait_for(lambda: episodes.wait_for_all_acked(_seconds(0)) and
                   stats.wait_for_all_acked(_seconds(0)), 30, "the monitor to get them")
    probe.node.destroy_publisher(episodes)
    probe.node.destroy_publisher(stats)


def _before_runs(name: str, size: int) -> Float64MultiArray:
    """A record of `size` values in the layout of before run ids, of huge values."""
    fields = messages.EPISODE_FIELDS if name == "episode" else messages.STATS_FIELDS
    names = [f for f in fields if f != "run"]
    assert len(names) == size
    return Float64MultiArray(layout=MultiArrayLayout(dim=[MultiArrayDimension(
        label=f"{name}[{','.join(names)}]", size=size, stride=size)]), data=[1e9] * size)


def _seconds(s: float):  # noqa: ANN202 - an rclpy Duration
    from rclpy.duration import Duration

    return Duration(seconds=s)


def _log(out: Path, name: str) -> str:
    path = out / "logs" / f"{name}.log"
    return path.read_text() if path.exists() else ""


def _check_exact(out: Path, seed: int) -> dict:
    """The launch run in `out` is the in-process run for its steps, bit for bit, and its
    episodes.csv and summary hold exactly its own episodes and statistics."""
    summary = json.loads((out / "summary.json").read_text())
    ros = Agent.load(out / "checkpoint.npz")
    agent, returns = in_process_run("gridworld", seed, int(ros.total_steps))
    assert same_arrays(ros.theta, agent.theta) and same_arrays(ros.omega, agent.omega)
    rows = (out / "episodes.csv").read_text().splitlines()
    assert rows[0].split(",") == list(messages.EPISODE_FIELDS)
    logged = [float(r.split(",")[4]) for r in rows[1:]]
    assert logged == returns and ros.episodes == len(returns)
    assert {int(r.split(",")[-1]) for r in rows[1:]} == {summary["run_id"]}
    assert summary["final_stats"]["steps"] == ros.total_steps
    assert summary["final_stats"]["run"] == summary["run_id"]
    for name in ("learner", "sim"):
        assert "Traceback" not in _log(out, name)
    return summary


# ----- the acceptance rules behind it (no ROS) ------------------------------------------------


def _stream(**kwargs: object) -> StreamAcceptance:
    return StreamAcceptance(list, **kwargs)


def test_a_new_session_is_joined_as_a_restarted_sim_re_sends_never_for_a_flood():
    acc = _stream()
    timeout = acc.resend_timeout
    assert acc.admit(1, 4, 7, 0.0) is None  # the first session: at once, at any step
    state, _ = acc.session(1)
    acc.acted(state, 4, 7, 0.0, True, run=5)
    # while the running sim goes on, not even a new session's spaced re-sends get in
    for k in range(1, 5):
        now = k * timeout
        acc.acted(state, 4, 7 + k, now - 0.1 * timeout, True, run=5)
        assert acc.admit(2, 0, 0, now).kind == "session"
    # made-up sessions, however many, once the running sim is quiet
    assert {acc.admit(10 + k, 0, 0, 10.0 + k * 1e-3).act for k in range(1000)} == {Act.REJECT}
    # the restarted sim: its first observation again and again, resend_timeout apart
    verdicts = [acc.admit(3, 0, 0, 20.0 + k * timeout) for k in range(3)]
    assert [v is None for v in verdicts] == [False, False, True]
    acc.session(3)
    for k in range(3):  # one restart per resend_timeout at most
        assert acc.admit(4, 0, 0, 21.0 + k * 0.2 * timeout).kind == "session"


def test_a_realtime_stream_takes_a_new_session_once_the_running_one_is_quiet():
    acc = _stream(realtime=True)
    state, _ = acc.session(1)
    acc.acted(state, 0, 3, 0.0, True, run=5)
    assert acc.admit(2, 0, 0, 0.1).kind == "session"
    assert acc.admit(2, 0, 1, 0.1 + 1.01 * acc.resend_timeout) is None


def test_a_repeated_observation_is_answered_at_most_every_spacing():
    acc = _stream()
    state, _ = acc.session(1)
    acc.acted(state, 2, 5, 0.0, True)
    verdicts = [acc.decide(state, 2, 5, k * 0.001).act for k in range(1, 1000)]
    assert verdicts.count(Act.RESEND) == 1 + int(0.999 / (0.4 * acc.resend_timeout))


def test_bursts_of_copies_never_rejoin_but_a_sim_resending_does():
    acc = _stream()
    state, _ = acc.session(1)
    acc.acted(state, 2, 5, 0.0, True)
    now, acts = 10.0, set()
    for _ in range(20):  # bursts of copies, 0.3 s apart
        for k in range(100):
            acts.add(acc.decide(state, 1, 3, now + k * 1e-4).act)
        now += 0.3
    assert acts == {Act.REJECT}
    for k in range(3):  # the sim's own re-sends, resend_timeout apart
        verdict = acc.decide(state, 9, 3, now + 1 + k * acc.resend_timeout)
    assert (verdict.act, verdict.kind) == (Act.BEGIN, "rejoin")


def test_a_given_run_never_changes_an_adopted_one_follows_a_restarted_sim():
    given, adopted = _stream(run=5), _stream()
    for acc in (given, adopted):
        state, _ = acc.session(1)
        assert acc.check_run(5, 0, 0, 0.0) is None
        acc.acted(state, 0, 0, 0.0, True, run=5)
        assert acc.check_run(None, 0, 1, 0.1).kind == "run"  # a header without a run id
        assert acc.check_run(6, 0, 0, 0.1).kind == "run"  # busy: another run is refused
    verdicts = [acc.check_run(6, 0, 0, 10.0 + k * acc.resend_timeout)
                for acc in (given, adopted) for k in range(3)]
    assert [v.kind for v in verdicts[:3]] == ["run"] * 3
    assert verdicts[-1].act is Act.BEGIN and verdicts[-1].kind == "run-switch"
    state, _ = adopted.session(2)
    assert adopted.acted(state, 0, 0, 11.0, True, run=6) and adopted.run == 6


# ----- resume_from a checkpoint of another domain, shape or algorithm -------------------------


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A PST and a GridWorld checkpoint (gtd/mar, from short in-process runs)."""
    tmp = tmp_path_factory.mktemp("checkpoints")
    out = {}
    for domain in ("pst", "gridworld"):
        agent, _ = in_process_run(domain, 1, 50)
        out[domain] = agent.save(tmp / f"{domain}.npz")
    return out


def test_launch_refuses_to_resume_a_checkpoint_of_another_domain_or_algorithm(checkpoints,
                                                                              ros_env, tmp_path):
    params = tmp_path / "resume.yaml"
    params.write_text(f"/learner:\n  ros__parameters:\n    resume_from: {checkpoints['pst']}\n")
    run = marl_ros_cli("launch", "--domain", "gridworld", "--params-file", str(params), "--out",
                       str(tmp_path / "out"), "--quiet", env=ros_env)
    assert run.returncode == 2 and not (tmp_path / "out").exists(), run.stdout + run.stderr
    line = run.stderr.strip()
    assert len(line.splitlines()) == 1 and "resume_from" in line, line
    assert "a state of 12 and sub-action sizes (3, 3, 3)" in line  # the checkpoint's
    assert "gridworld: a state of 2 and sub-action sizes (3, 3)" in line  # the sim's
    params.write_text(f"/learner:\n  ros__parameters:\n    resume_from: "
                      f"{checkpoints['gridworld']}\n")
    run = marl_ros_cli("launch", "--domain", "gridworld", "--algo", "lspi", "--params-file",
                       str(params), "--out", str(tmp_path / "out"), "--quiet", env=ros_env)
    assert run.returncode == 2 and "checkpoint of gtd/mar, this run learns lspi/mar" in \
        run.stderr, run.stderr


def test_a_learner_resumed_from_another_domain_stops_before_the_first_step(checkpoints, ros_env,
                                                                           tmp_path):
    nodes = Processes(ros_env, tmp_path)
    try:
        sim = start_sim(nodes, "gridworld")
        learner = start_learner(nodes, f"resume_from:={checkpoints['pst']}")
        wrong_algo = start_learner(nodes, "algo:=lspi",
                                   f"resume_from:={checkpoints['gridworld']}", name="lspi")
        assert nodes.finish(learner, 60) == 2 and nodes.finish(wrong_algo, 60) == 2
    finally:
        nodes.stop_all()
    log = nodes.log(learner)
    assert "cannot drive this sim: it is a gtd/mar checkpoint for a state of 12 and " \
           "sub-action sizes (3, 3, 3)" in log, log
    assert "the sim is gridworld: a state of 2 and sub-action sizes (3, 3)" in log
    assert stopped_steps(log) == 50 and "Traceback" not in log  # the checkpoint's, none more
    assert sim.poll() is None or "Traceback" not in nodes.log(sim)
    assert "is a checkpoint of gtd/mar, but algo:=lspi was given" in nodes.log(wrong_algo)
