"""The recorder and replay as users run them: separate processes on a private ROS graph, real
DDS, real files read back with the `mcap` reader and mcap-ros2-support's decoder. Publishers are
`marl_ros.recording.pattern` processes, whose message k has values computed from k."""

from __future__ import annotations

import re
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory
from recording_helpers import PATTERN, RECORDER, REPLAY, Processes

from marl_ros.recording.mcap_io import RecordingError, RecordingWriter, open_recording, repair
from marl_ros.recording.pattern import pattern_values
from marl_ros.ros import procs
from marl_ros.ros.procs import DomainLease, stop, wait_for

OURS = {  # topic -> type of the pattern publishers below
    "/counter": "std_msgs/msg/Int64",
    "/pose": "geometry_msgs/msg/PoseStamped",
    "/array": "std_msgs/msg/Float64MultiArray",
    "/late/twist": "geometry_msgs/msg/Twist",
}
COUNT = 150


@pytest.fixture
def children(ros_env: dict[str, str], tmp_path: Path) -> Iterator[Processes]:
    procs_ = Processes(ros_env, tmp_path)
    try:
        yield procs_
    finally:
        procs_.stop_all()


def _pattern(children: Processes, name: str, topics: list[str], *extra: str) -> \
        subprocess.Popen[str]:
    args = [a for t in topics for a in ("--topic", f"{t}:{OURS[t]}")]
    return children.start(PATTERN, *args, "--count", str(COUNT), "--rate", "300",
                          "--wait-subscribers", "1", "--node-name", name, *extra, name=name)


def _subscribed(children: Processes, recorder: subprocess.Popen[str], topics: list[str]) -> bool:
    text = children.log(recorder)
    return all(f"Subscribed to topic '{t}'" in text for t in topics)


def _decoded(path: Path) -> dict[str, list[tuple[str, object, bytes]]]:
    """Per topic: (type, decoded message, raw bytes) in log-time order, via mcap-ros2-support."""
    out: dict[str, list[tuple[str, object, bytes]]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(
                log_time_order=True):
            out.setdefault(channel.topic, []).append((schema.name, decoded, message.data))
    return out


def _plain(msg: object) -> object:
    if hasattr(msg, "__slots__"):
        return {name: _plain(getattr(msg, name)) for name in msg.__slots__}
    if isinstance(msg, list | tuple):
        return [_plain(v) for v in msg]
    return msg


@pytest.fixture(scope="module")
def recorded_bag(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, str]]:
    """A bag folder recorded from pattern publishers, one topic appearing only later; the
    recorder stopped with SIGTERM. Yields (bag folder, recorder log)."""
    tmp = tmp_path_factory.mktemp("bag")
    with DomainLease() as lease:
        children = Processes(lease.env, tmp)
        try:
            bag = tmp / "run"
            recorder = children.start(RECORDER, "-o", str(bag), "--bag", name="recorder")
            first = _pattern(children, "first", ["/counter", "/pose", "/array"])
            assert children.finish(first) == 0, children.log(first)
            # a topic that appears after the recording started, latched and reliable
            late = _pattern(children, "late", ["/late/twist"], "--transient-local")
            assert children.finish(late) == 0, children.log(late)
            assert stop(recorder, signal.SIGTERM) == 0, children.log(recorder)
            yield bag, children.log(recorder)
        finally:
            children.stop_all()


def test_recording_reads_back_every_value_published(recorded_bag):
    bag, log = recorded_bag
    assert "Recorded" in log and "Traceback" not in log
    files = sorted(p.name for p in bag.iterdir())
    assert files == ["metadata.yaml", "run_0.mcap"]
    decoded = _decoded(bag / "run_0.mcap")
    ours = {t: v for t, v in decoded.items() if t in OURS}
    assert set(ours) == set(OURS)  # /rosout and /parameter_events are recorded too, as -a does
    for topic, messages in ours.items():
        assert [type_name for type_name, _, _ in messages] == [OURS[topic]] * COUNT
        assert [_plain(m) for _, m, _ in messages] == \
            [pattern_values(OURS[topic], k) for k in range(COUNT)], topic
    recording = open_recording(bag)
    assert {t: recording.topics[t].count for t in OURS} == dict.fromkeys(OURS, COUNT)
    late = recording.topics["/late/twist"].offered_qos
    assert [(q["reliability"], q["durability"]) for q in late] == [("reliable",
                                                                    "transient_local")]
    assert recording.topics["/counter"].offered_qos[0]["durability"] == "volatile"
    assert recording.topics["/counter"].type_hash.startswith("RIHS01_")
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["message_count"] == recording.message_count
    counts = {t["topic_metadata"]["name"]: t["message_count"]
              for t in meta["topics_with_message_count"]}
    assert all(counts[t] == COUNT for t in OURS)


def test_record_replay_record_again_gives_identical_payloads(recorded_bag, children, tmp_path):
    bag, _ = recorded_bag
    again = tmp_path / "again.mcap"
    topics = sorted(OURS)
    recorder = children.start(RECORDER, "-o", str(again), "--topics", *topics, name="again")
    replay = children.start(REPLAY, str(bag), "--topics", *topics, "-w", "1", "--rate", "4",
                            name="replay")
    assert children.finish(replay, timeout=60) == 0, children.log(replay)
    assert stop(recorder) == 0, children.log(recorder)
    first, second = _decoded(bag / "run_0.mcap"), _decoded(again)
    assert set(second) == set(OURS)
    for topic in OURS:
        assert [raw for _, _, raw in second[topic]] == [raw for _, _, raw in first[topic]], topic
    # the replay kept the recorded QoS: the latched topic was offered transient-local again
    assert open_recording(again).topics["/late/twist"].offered_qos[0]["durability"] == \
        "transient_local"


def test_kill_9_keeps_every_complete_chunk_and_repair_completes_the_file(children, tmp_path):
    path = tmp_path / "killed.mcap"
    recorder = children.start(RECORDER, "-o", str(path), "--topics", "/counter",
                              "--chunk-size", "2048", "--max-chunk-age", "0.2",
                              "--ros-args", "--log-level", "recorder:=debug", name="recorder")
    publisher = children.start(PATTERN, "--topic", "/counter:std_msgs/msg/Int64", "--count",
                               "4000", "--rate", "500", "--wait-subscribers", "1",
                               name="publisher")

    def chunks_on_disk() -> list[int]:
        return [int(n) for n in re.findall(r"written: (\d+) messages on disk",
                                           children.log(recorder))]

    wait_for(lambda: len(chunks_on_disk()) >= 4, timeout=30, what="four chunks on disk")
    procs.kill(recorder)  # SIGKILL: no chance to finish anything
    on_disk = chunks_on_disk()[-1]
    stop(publisher)
    # the mcap stream reader reads the file up to its last complete chunk
    values = []
    try:
        for record in StreamReader(str(path), validate_crcs=True).records:
            if type(record).__name__ == "Message":
                values.append(int.from_bytes(record.data[4:12], "little", signed=True))
    except Exception:  # noqa: BLE001 - where the cut-off tail begins
        pass
    assert len(values) >= on_disk > 0
    assert values == list(range(len(values)))  # every message, in order, from the first
    with pytest.raises(RecordingError, match="truncated"):
        open_recording(path)
    (report,) = repair(path)
    assert report.messages == len(values)
    repaired = open_recording(path)
    assert repaired.topics["/counter"].count == len(values)
    decoded = _decoded(path)["/counter"]
    assert [_plain(m)["data"] for _, m, _ in decoded] == values


def test_write_error_stops_at_once_with_what_reached_the_disk(children, tmp_path):
    path = tmp_path / "limited.mcap"
    # a 64 KiB file-size limit: the disk "fills up" during the recording
    recorder = children.start(RECORDER, "-o", str(path), "--topics", "/counter",
                              "--chunk-size", "4096", name="recorder",
                              shell_prefix="ulimit -f 64")
    publisher = children.start(PATTERN, "--topic", "/counter:std_msgs/msg/Int64", "--count",
                               "20000", "--rate", "4000", "--wait-subscribers", "1",
                               name="publisher")
    assert children.finish(recorder, timeout=60) == 1
    stop(publisher)
    log = children.log(recorder)
    match = re.search(r"cannot write '.*limited.mcap': File too large; stopped with at least "
                      r"(\d+) messages in complete chunks on disk; the last (\d+) received may "
                      r"be lost", log)
    assert match, log
    assert "--repair" in log and "Traceback" not in log
    on_disk, at_risk = int(match.group(1)), int(match.group(2))
    (report,) = repair(path)
    assert 0 < on_disk <= report.messages <= on_disk + at_risk


def test_recorder_refuses_bad_output_and_parameters_at_once(children, tmp_path):
    existing = tmp_path / "existing.mcap"
    existing.write_bytes(b"precious")
    cases = [
        (["-o", "/dev/full", "--overwrite"], "cannot write '/dev/full': No space left on device"),
        (["-o", str(tmp_path / "no" / "dir" / "x.mcap")], "No such file or directory"),
        (["-o", str(existing)], "already exists"),
        (["-o", str(tmp_path / "ok.mcap"), "--chunk-size", "10"], "parameter 'chunk_size'"),
        (["-o", str(tmp_path / "ok.mcap"), "--regex", "(("], "parameter 'regex'"),
    ]
    runs = [(children.start(RECORDER, *args, name=f"bad{i}"), want)
            for i, (args, want) in enumerate(cases)]
    # and replay refuses bad recordings and unknown topics the same way
    good = tmp_path / "good.mcap"
    writer = RecordingWriter(good)
    writer.write(writer.add_topic("/counter", "std_msgs/msg/Int64"), 1, b"\x00\x01\x00\x00" +
                 bytes(8))
    writer.close()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good.read_bytes()[:-40])
    for i, (args, want) in enumerate([([str(cut)], "is truncated"),
                                      ([str(good), "--topics", "/nope"], "has no topic /nope"),
                                      ([str(tmp_path / "none.mcap")], "no such file")]):
        runs.append((children.start(REPLAY, *args, name=f"bad_replay{i}"), want))
    for proc, want in runs:
        assert children.finish(proc) == 2
        assert want in children.log(proc) and "Traceback" not in children.log(proc)
    assert existing.read_bytes() == b"precious"
    assert not (tmp_path / "ok.mcap").exists()


def test_replay_start_offset_loop_and_fast(recorded_bag, children, tmp_path):
    bag, _ = recorded_bag
    source = open_recording(bag)
    times = [m.log_time for m in source.messages(["/counter"])]
    offset = (times[100] - source.start_ns) / 1e9  # message 100 of /counter and later
    skipped = tmp_path / "offset.mcap"
    recorder = children.start(RECORDER, "-o", str(skipped), "--topics", "/counter",
                              name="offset_recorder")
    replay = children.start(REPLAY, str(bag), "--topics", "/counter", "--start-offset",
                            f"{offset:.9f}", "--fast", "-w", "1", name="offset_replay")
    assert children.finish(replay, timeout=60) == 0, children.log(replay)
    assert stop(recorder) == 0
    values = [_plain(m)["data"] for _, m, _ in _decoded(skipped)["/counter"]]
    assert values == list(range(100, COUNT))

    looped = tmp_path / "loop.mcap"
    recorder = children.start(RECORDER, "-o", str(looped), "--topics", "/counter",
                              "--max-chunk-age", "0.05", "--ros-args", "--log-level",
                              "recorder:=debug", name="loop_recorder")
    replay = children.start(REPLAY, str(bag), "--topics", "/counter", "--loop", "--rate", "20",
                            "-w", "1", name="loop_replay")

    def on_disk() -> int:
        found = re.findall(r"written: (\d+) messages on disk", children.log(recorder))
        return int(found[-1]) if found else 0

    wait_for(lambda: on_disk() > 2 * COUNT, timeout=60, what="two loops of the recording")
    assert stop(replay) == 0 and stop(recorder) == 0
    values = [_plain(m)["data"] for _, m, _ in _decoded(looped)["/counter"]]
    assert len(values) > 2 * COUNT
    assert values == [k % COUNT for k in range(len(values))]  # the recording, again and again
