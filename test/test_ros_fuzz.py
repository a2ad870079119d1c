"""Fuzzing a live lockstep run over real DDS (issue 13, item 7): hypothesis-generated payloads
on every topic a `marl-ros launch` run subscribes to (the learner's observation and sim_info,
the sim's command and reset, this process's monitor's learner_stats and episodes, and the
recorder's every topic): random bytes, CDR-looking bytes, messages of other types, and mutated
valid messages. The run must end bit-identical to the in-process runner for the steps it took,
and no node may log a traceback.

What is generated is what no node can tell from garbage: the templates the mutations start
from are real messages of the run made foreign (another run id or session, or the layout of
before run ids), so a mutation never forges the next step of the real sim with the real ids
(that is possible for anyone on the domain, msg_docs/README.md says so). Examples are bounded
and sent at a pace the nodes keep up with; every wait has a deadline."""

from __future__ import annotations

import json
import math
import os
import signal
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from ros_helpers import Probe, in_process_run, same_arrays
from std_msgs.msg import Float64, Float64MultiArray, String

from marl_ros.core.agent import Agent
from marl_ros.recording.mcap_io import open_recording
from marl_ros.ros import messages, topics
from marl_ros.ros.procs import DomainLease, python_cmd, spawn, stop
from marl_ros.ros.records import MalformedMessage

SEED = 5
NAMES, SIZES = ("vertical", "horizontal"), (3, 3)
EXAMPLES = 400
#: values that are never a valid id (ids are non-negative integers below 2^53)
BAD_IDS = (math.nan, math.inf, -math.inf, -1.0, 0.5, 2.0**53, 1e308, -0.5)
SPECIAL = (*BAD_IDS, 0.0, -0.0, 1.0, 3.0, 1e-308, 5e-324)
TOPICS = ("/observation", "/command", "/sim_info", "/reset", "/episodes", "/learner_stats",
          "/omega", "/omega_abs_sum")


def _serialize(msg: object) -> bytes:
    from rclpy.serialization import serialize_message

    return serialize_message(msg)


class Run:
    """The launch run under test, and what the probe sees of it."""

    def __init__(self, probe: Probe, out: Path, recording: Path, env: dict[str, str]) -> None:
        self.probe, self.out = probe, out
        self.proc = spawn(python_cmd("marl_ros.cli", "launch", "--domain", "gridworld", "--out",
                                     str(out), "--record", str(recording), "--steps", "1000000",
                                     "--seed", str(SEED), "--quiet"), env=env,
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        self.real: dict[str, bytes] = {}
        node = probe.node
        for topic, latched in (("/observation", False), ("/sim_info", True)):
            node.create_subscription(topics.topic_spec(topic).msg_class, topic,
                                     lambda raw, topic=topic: self._keep(topic, raw),
                                     topics.reliable_qos(10, latched=latched), raw=True)
        # transient local (and reliable): it matches every reader, volatile or latched
        qos = topics.reliable_qos(100, latched=True)
        self.publishers = {t: node.create_publisher(topics.topic_spec(t).msg_class, t, qos)
                           for t in TOPICS}

    def _keep(self, topic: str, raw: bytes) -> None:
        if topic not in self.real or topic == "/observation":
            self.real[topic] = raw

    def log(self, name: str) -> str:
        path = self.out / "logs" / f"{name}.log"
        return path.read_text() if path.exists() else ""

    def settle(self) -> None:
        """Every payload sent is acknowledged by every reader."""
        from rclpy.duration import Duration

        self.probe.wait_for(lambda: all(p.wait_for_all_acked(Duration(seconds=0))
                                        for p in self.publishers.values()), 60,
                            "the nodes to take the payloads")


# ----- what is sent ---------------------------------------------------------------------------


def foreign_templates(real: dict[str, bytes]) -> dict[str, list[bytes]]:
    """Per topic, messages of the run made foreign: another run id or session, or the layout
    of before run ids (see the module's docstring)."""
    obs = messages.decode_observation(real["/observation"])
    info = messages.decode_sim_info(real["/sim_info"])
    encoder = messages.ObservationEncoder(obs.spec, obs.run + 1)
    episode = {k: 1.0 for k in messages.EPISODE_FIELDS} | {"run": obs.run + 1.0}
    stats = {k: 2.0 for k in messages.STATS_FIELDS} | {"run": obs.run + 1.0}
    return {
        "/observation": [
            encoder.serialize(obs.session, obs.episode, obs.step + 1, False, False, obs.state,
                              obs.rewards, obs.masks),
            messages.ObservationEncoder(obs.spec).serialize(  # no run id
                obs.session, obs.episode, obs.step + 1, False, False, obs.state, obs.rewards,
                obs.masks)],
        "/command": [messages.CommandEncoder(NAMES, obs.run).serialize(
            obs.session + 1, obs.episode, obs.step, [1, 1])],
        "/sim_info": [_serialize(String(data=json.dumps(dict(info, run=obs.run + 1)))),
                      _serialize(String(data=json.dumps(dict(info, session=1))))],
        "/reset": [_serialize(messages.encode_reset(obs.session + 1, obs.episode, 3))],
        "/episodes": [_serialize(messages.encode_episode(episode))],
        "/learner_stats": [_serialize(messages.encode_stats(stats))],
        "/omega": [_serialize(messages.encode_omega(np.eye(2) / 2, NAMES))],
        "/omega_abs_sum": [_serialize(Float64(data=1.0))],
    }


def other_types() -> list[bytes]:
    """Serialized messages of every type of the contract (each wrong on most topics)."""
    return [_serialize(String(data="{}")), _serialize(String(data="x" * 300)),
            _serialize(Float64(data=math.nan)), _serialize(Float64MultiArray()),
            _serialize(messages.encode_pose([1, 2, 3], [1, 0, 0, 0], _stamp())),
            _serialize(messages.encode_controls_wrench([0, 0, 0, 0], _stamp()))]


def _stamp():  # noqa: ANN202 - a builtin_interfaces Time
    from builtin_interfaces.msg import Time

    return Time(sec=1, nanosec=2)


def _mutated(draw: st.DrawFn, template: bytes) -> bytes:
    """One mutation of `template`: bytes flipped, cut, extended, or one float64 value of the
    data (CDR puts it last) replaced by a special value (an id only by a value that is never
    an id)."""
    how = draw(st.sampled_from(("flip", "cut", "extend", "value", "same")))
    data = bytearray(template)
    if how == "flip":
        for at in draw(st.lists(st.integers(0, len(data) - 1), min_size=1, max_size=4)):
            data[at] ^= 1 << draw(st.integers(0, 7))
    elif how == "cut":
        del data[draw(st.integers(1, len(data) - 1)):]
    elif how == "extend":
        data += draw(st.binary(min_size=1, max_size=64))
    elif how == "value" and len(data) >= 16:
        values = (len(data) - 4) // 8
        index = draw(st.integers(0, values - 1))
        special = draw(st.sampled_from(BAD_IDS if index < 6 else SPECIAL))
        struct.pack_into("<d", data, len(data) - 8 * (values - index), special)
    return bytes(data)


@st.composite
def payloads(draw: st.DrawFn, templates: dict[str, list[bytes]]) -> tuple[str, bytes]:
    """(topic, payload): random bytes, CDR-looking bytes, another type, or a mutation. Never
    empty: Fast DDS neither delivers nor acknowledges an empty payload, which stalls the
    sender's own stream to that reader (the nodes never see it)."""
    topic = draw(st.sampled_from(TOPICS))
    kind = draw(st.sampled_from(("bytes", "cdr", "type", "mutated", "mutated", "mutated")))
    if kind == "bytes":
        return topic, draw(st.binary(min_size=1, max_size=256))
    if kind == "cdr":  # the little-endian CDR encapsulation, then anything
        return topic, b"\x00\x01\x00\x00" + draw(st.binary(min_size=0, max_size=256))
    if kind == "type":
        return topic, draw(st.sampled_from(other_types()))
    return topic, _mutated(draw, draw(st.sampled_from(templates[topic])))


@pytest.fixture(scope="module")
def fuzzed(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The launch run, fuzzed, then stopped (SIGINT); what the tests check."""
    tmp = tmp_path_factory.mktemp("fuzz")
    with DomainLease() as lease:
        probe = Probe(lease.env)
        run = Run(probe, tmp / "run", tmp / "run.mcap", lease.env)
        try:
            probe.wait_for(lambda: "learning gtd/mar" in run.log("learner") and
                           {"/observation", "/sim_info"} <= set(run.real), 90,
                           "the run to learn")
            sent = _fuzz(run, foreign_templates(run.real))
            run.settle()
            alive = run.proc.poll() is None
            os.kill(run.proc.pid, signal.SIGINT)
            code = run.proc.wait(timeout=60)
            stderr = run.proc.stderr.read() if run.proc.stderr else ""
        finally:
            probe.close()
            stop(run.proc)
    logs = {name: run.log(name) for name in ("learner", "sim", "recorder")}
    return {"out": tmp / "run", "recording": tmp / "run.mcap", "sent": sent, "alive": alive,
            "code": code, "stderr": stderr, "logs": logs}


def _fuzz(run: Run, templates: dict[str, list[bytes]]) -> dict[str, int]:
    """Send EXAMPLES generated payloads (derandomized: the same ones every time)."""
    from rclpy.impl.implementation_singleton import rclpy_implementation

    sent = dict.fromkeys(TOPICS, 0)
    sent["unsendable"] = 0

    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(payloads(templates))
    def send(item: tuple[str, bytes]) -> None:
        topic, payload = item
        try:
            run.publishers[topic].publish(payload)
        except rclpy_implementation.RCLError:  # more bytes than Float64 has: not sendable
            sent["unsendable"] += 1
            return
        sent[topic] += 1
        run.probe.spin(0.001)  # the pace: the nodes keep up, nothing floods their queues

    send()
    return sent


def test_every_subscribed_topic_was_fuzzed(fuzzed):
    assert fuzzed["alive"], "the run ended before the fuzzing was through"
    sent = dict(fuzzed["sent"])
    assert sum(sent.values()) == EXAMPLES and sent.pop("unsendable") < EXAMPLES / 10
    assert all(n > EXAMPLES / len(TOPICS) / 3 for n in sent.values()), sent


def test_the_fuzzed_run_is_bit_identical_to_the_in_process_run(fuzzed):
    out = fuzzed["out"]
    assert fuzzed["code"] == 128 + signal.SIGINT, fuzzed["stderr"]
    ros = Agent.load(out / "checkpoint.npz")
    agent, returns = in_process_run("gridworld", SEED, int(ros.total_steps))
    assert ros.total_steps > 0
    assert same_arrays(ros.theta, agent.theta) and same_arrays(ros.omega, agent.omega)
    rows = (out / "episodes.csv").read_text().splitlines()[1:]
    assert [float(r.split(",")[4]) for r in rows] == returns
    summary = json.loads((out / "summary.json").read_text())
    assert summary["final_stats"]["steps"] == ros.total_steps
    assert sum(summary["refused_by_the_monitor"].values()) > 0


def test_no_node_logs_a_traceback_and_the_recording_is_whole(fuzzed):
    for name, log in fuzzed["logs"].items():
        assert "Traceback" not in log and log, name
    assert "Traceback" not in fuzzed["stderr"]
    counts = _refused(fuzzed["logs"]["learner"])
    assert {"layout", "run"} <= set(counts) and sum(counts.values()) > 50, counts
    assert open_recording(fuzzed["recording"]).verify()  # the recorder closed it


def _refused(log: str) -> dict[str, int]:
    from ros_helpers import rejection_counts

    return rejection_counts(log, "observations")


def test_generated_payloads_are_refused_by_the_codecs_alone():
    """The same generation without ROS: every decoder refuses or decodes, never raises
    anything but MalformedMessage (what the live run relies on)."""
    obs = messages.ObservationEncoder(
        messages.ObservationSpec(("row", "col"), NAMES, SIZES), 7).serialize(
            11, 2, 3, False, False, np.array([1.0, 2.0]), None, [np.ones(3, bool)] * 2)
    info = {"domain": "gridworld", "run": 7, "session": 11, "gamma": 0.9, "episode_cap": 10,
            "state_labels": ["row", "col"], "sub_action_names": list(NAMES),
            "sub_action_sizes": list(SIZES)}
    real = {"/observation": obs, "/sim_info": _serialize(String(data=json.dumps(info))),
            "/command": messages.CommandEncoder(NAMES, 7).serialize(11, 2, 3, [0, 0])}
    templates = foreign_templates(real)
    decoders = {
        "/observation": messages.decode_observation, "/sim_info": messages.decode_sim_info,
        "/command": messages.CommandDecoder(NAMES, SIZES).decode,
        "/reset": messages.decode_reset, "/episodes": messages.decode_episode,
        "/learner_stats": messages.decode_stats, "/omega": messages.decode_omega,
        "/omega_abs_sum": lambda raw: raw}

    @settings(max_examples=300, deadline=None, derandomize=True, database=None)
    @given(payloads(templates))
    def check(item: tuple[str, bytes]) -> None:
        topic, payload = item
        try:
            decoded = decoders[topic](payload if topic != "/omega" else _as_omega(payload))
        except MalformedMessage:
            return
        if topic == "/observation":  # what decodes is foreign: never the real run's
            assert decoded.run != 7 or decoded.session != 11
        if topic == "/command":
            assert decoded.session != 11

    check()


def _as_omega(raw: bytes) -> Float64MultiArray:
    """decode_omega takes a message: the bytes deserialized (MalformedMessage if they are no
    Float64MultiArray)."""
    from rclpy.serialization import deserialize_message

    try:
        return deserialize_message(raw, Float64MultiArray)
    except Exception:  # noqa: BLE001 - whatever the deserializer dislikes
        raise MalformedMessage("layout", "not a Float64MultiArray") from None


def test_the_cdr_reader_gives_the_verdicts_of_rclpys_deserializer():
    """marl_ros.ros.cdr (which the nodes use instead of rclpy's deserializer, to keep garbage
    off stderr): every payload gets the verdict it gets when rclpy deserializes it first, the
    same record and values or the same kind of refusal."""
    from rclpy.serialization import deserialize_message

    from marl_ros.ros.records import RecordReader

    obs = messages.ObservationEncoder(
        messages.ObservationSpec(("row", "col"), NAMES, SIZES), 7).serialize(
            11, 2, 3, False, False, np.array([1.0, 2.0]), None, [np.ones(3, bool)] * 2)
    info = {"domain": "g", "session": 1, "gamma": 0.5, "episode_cap": 3, "state_labels": ["a"],
            "sub_action_names": ["b"], "sub_action_sizes": [2]}
    texts = [_serialize(String(data=t)) for t in ("", json.dumps(info), "é" * 9, "x" * 301)]
    arrays = [obs, _serialize(Float64MultiArray()), _serialize(messages.encode_stats(
        dict.fromkeys(messages.STATS_FIELDS, 1.5)))]

    def verdict(decode: object, payload: object) -> object:
        try:
            return decode(payload)
        except MalformedMessage as err:
            return err.kind

    def record(payload: object) -> object:
        found, data = RecordReader().read(payload)  # a fresh one: no layout remembered
        return found.signature, data.tobytes()

    def rclpy_first(decode: object, raw: bytes, kind: type) -> object:
        try:
            message = deserialize_message(raw, kind)
        except Exception:  # noqa: BLE001 - whatever it dislikes
            return "layout"
        return verdict(decode, message)

    @st.composite
    def payload(draw: st.DrawFn) -> tuple[bool, bytes]:
        is_text = draw(st.booleans())
        if draw(st.booleans()):
            return is_text, b"\x00\x01\x00\x00" + draw(st.binary(min_size=0, max_size=96))
        return is_text, _mutated(draw, draw(st.sampled_from(texts if is_text else arrays)))

    @settings(max_examples=500, deadline=None, derandomize=True, database=None)
    @given(payload())
    def same(item: tuple[bool, bytes]) -> None:
        is_text, raw = item
        decode, kind = (messages.decode_sim_info, String) if is_text else \
            (record, Float64MultiArray)
        assert verdict(decode, raw) == rclpy_first(decode, raw, kind), raw

    same()
