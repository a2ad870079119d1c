"""MCAP files as the recorder writes them, read back with real readers (the `mcap` package with
mcap-ros2-support, and `rosbags` as an independent rosbag2 reader); interrupted and damaged
files; every kind of bad input. No ROS graph needed: messages are serialized with rclpy."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory
from rclpy.serialization import serialize_message

from marl_ros.recording.mcap_io import (
    MESSAGE_RECORD_OVERHEAD,
    RecordingError,
    RecordingWriter,
    open_recording,
    repair,
)
from marl_ros.recording.msgdefs import DELIMITER, message_definition
from marl_ros.recording.pattern import SUPPORTED, pattern_message, pattern_values
from marl_ros.recording.qos import dump_offered_qos, parse_offered_qos

RELIABLE_VOLATILE = {
    "history": "keep_last", "depth": 10, "reliability": "reliable", "durability": "volatile",
    "deadline": {"sec": 9223372036, "nsec": 854775807},
    "lifespan": {"sec": 9223372036, "nsec": 854775807},
    "liveliness": "automatic",
    "liveliness_lease_duration": {"sec": 9223372036, "nsec": 854775807},
    "avoid_ros_namespace_conventions": False,
}


def _as_plain(msg: object) -> object:
    """A decoded message (mcap_ros2 dynamic class) as nested dicts and lists."""
    if hasattr(msg, "__slots__"):
        return {name: _as_plain(getattr(msg, name)) for name in msg.__slots__}
    if isinstance(msg, list | tuple):
        return [_as_plain(v) for v in msg]
    return msg


def _write(path: Path, n: int, chunk_size: int = 4096, **kwargs: object) -> RecordingWriter:
    writer = RecordingWriter(path, chunk_size=chunk_size, **kwargs)
    channels = {t: writer.add_topic(f"/t{i}", t, [RELIABLE_VOLATILE], f"RIHS01_{i}")
                for i, t in enumerate(SUPPORTED)}
    for k in range(n):
        for t, channel in channels.items():
            writer.write(channel, 1_000_000_000 + 10_000_000 * k, serialize_message(
                pattern_message(t, k)), publish_time=999_000_000 + 10_000_000 * k, sequence=k)
    return writer


def _stream_messages(path: Path) -> list[tuple[int, int]]:
    """(channel id, log time) of every message the `mcap` stream reader gets before it stops."""
    out = []
    try:
        for record in StreamReader(str(path), validate_crcs=True).records:
            if type(record).__name__ == "Message":
                out.append((record.channel_id, record.log_time))
    except Exception:  # noqa: BLE001 - a truncated file ends the stream with some error
        pass
    return out


def test_schema_text_is_rosbag2s_complete_definition():
    text = message_definition("geometry_msgs/msg/PoseStamped")
    assert text.encoding == "ros2msg"
    share = Path(sys.prefix) / "share"
    own = (share / "geometry_msgs/msg/PoseStamped.msg").read_text()
    assert text.text.startswith(own)  # the root definition first, without a delimiter
    # dependencies depth first, sorted, each once, named as the fields name them
    names = [line[5:] for line in text.text.splitlines() if line.startswith("MSG: ")]
    assert names == ["geometry_msgs/Pose", "geometry_msgs/Point", "geometry_msgs/Quaternion",
                     "std_msgs/Header", "builtin_interfaces/Time"]
    for name in names:
        package, type_name = name.split("/")
        body = (share / package / "msg" / f"{type_name}.msg").read_text()
        assert f"\n{DELIMITER}MSG: {name}\n{body}" in text.text
    assert text.text.count("=" * 80) == len(names)


def test_every_message_decodes_to_the_values_written(tmp_path):
    path = tmp_path / "all.mcap"
    _write(path, 40).close()
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        summary = reader.get_summary()
        seen: dict[str, int] = {}
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            type_name = schema.name
            k = seen.get(type_name, 0)
            seen[type_name] = k + 1
            assert _as_plain(decoded) == pattern_values(type_name, k), (type_name, k)
            assert message.log_time == 1_000_000_000 + 10_000_000 * k
            assert message.publish_time == 999_000_000 + 10_000_000 * k
            assert channel.message_encoding == "cdr"
            assert schema.encoding == "ros2msg"
    assert header.profile == "ros2"
    assert seen == dict.fromkeys(SUPPORTED, 40)
    assert summary.statistics.message_count == 40 * len(SUPPORTED)
    assert len(summary.chunk_indexes) > 1
    assert all(c.compression == "zstd" for c in summary.chunk_indexes)
    assert all(c.message_index_length > 0 for c in summary.chunk_indexes)
    channel = summary.channels[1]
    assert parse_offered_qos(channel.metadata["offered_qos_profiles"]) == [RELIABLE_VOLATILE]
    assert channel.metadata["topic_type_hash"] == "RIHS01_0"
    rosbag2 = [m for m in make_reader(open(path, "rb")).iter_metadata() if m.name == "rosbag2"]
    meta = yaml.safe_load(rosbag2[0].metadata["serialized_metadata"])
    assert meta["version"] == 9 and meta["message_count"] == 40 * len(SUPPORTED)


def test_qos_strings_are_yaml_cpp_layout_and_old_integer_files_parse():
    text = dump_offered_qos([RELIABLE_VOLATILE])
    assert text.startswith("- history: keep_last\n  depth: 10\n  reliability: reliable\n")
    assert "  deadline:\n    sec: 9223372036\n    nsec: 854775807\n" in text
    assert not text.endswith("\n")
    assert dump_offered_qos([]) == "[]"
    legacy = ("- history: 1\n  depth: 10\n  reliability: 2\n  durability: 1\n"
              "  deadline:\n    sec: 0\n    nsec: 0\n  lifespan:\n    sec: 0\n    nsec: 0\n"
              "  liveliness: 1\n  liveliness_lease_duration:\n    sec: 0\n    nsec: 0\n"
              "  avoid_ros_namespace_conventions: false")
    (profile,) = parse_offered_qos(legacy)
    assert (profile["reliability"], profile["durability"]) == ("best_effort", "transient_local")


def test_bag_folder_reads_with_rosbags_and_matches_rosbag2_metadata(tmp_path):
    from rosbags.rosbag2 import Reader

    bag = tmp_path / "run"
    _write(bag, 25, bag=True).close()
    assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml", "run_0.mcap"]
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    assert meta["relative_file_paths"] == ["run_0.mcap"]
    assert meta["files"][0]["message_count"] == meta["message_count"] == 25 * len(SUPPORTED)
    topic = meta["topics_with_message_count"][0]
    assert topic["topic_metadata"]["offered_qos_profiles"] == [RELIABLE_VOLATILE]
    assert meta["duration"]["nanoseconds"] == 24 * 10_000_000
    with Reader(bag) as reader:  # an independent implementation of rosbag2's rules
        assert reader.message_count == 25 * len(SUPPORTED)
        assert {c.topic: c.msgtype for c in reader.connections} == {
            f"/t{i}": t for i, t in enumerate(SUPPORTED)}
        assert reader.duration == 24 * 10_000_000 + 1
    recording = open_recording(bag)
    assert recording.message_count == 25 * len(SUPPORTED)
    assert recording.topics["/t0"].count == 25


def test_killed_writer_leaves_complete_chunks_readable_and_repair_completes_it(tmp_path):
    path = tmp_path / "killed.mcap"
    writer = _write(path, 60, chunk_size=2048)
    on_disk = writer.written
    assert 0 < on_disk < 60 * len(SUPPORTED)  # some messages still in the open chunk
    # what a SIGKILL leaves: the bytes the OS has, nothing of the open chunk or the summary
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data + b"\x06\x00\x10\x00\x00\x00\x00\x00\x00partial chunk")
    readable = _stream_messages(cut)
    assert len(readable) == on_disk
    with pytest.raises(RecordingError, match="truncated.*--repair"):
        open_recording(cut)
    (report,) = repair(cut)
    assert not report.already_complete and report.messages == on_disk
    assert report.bytes_dropped == len(b"\x06\x00\x10\x00\x00\x00\x00\x00\x00partial chunk")
    repaired = open_recording(cut)
    assert repaired.message_count == on_disk
    assert [(m.log_time) for m in repaired.messages()] == sorted(t for _, t in readable)
    assert repair(cut)[0].already_complete  # a complete file is left alone


def test_each_chunk_reaches_the_os_when_it_holds_chunk_size_bytes_of_messages(tmp_path):
    path = tmp_path / "chunks.mcap"
    closed: list[int] = []
    writer = RecordingWriter(path, chunk_size=2048, on_chunk=closed.append)
    channel = writer.add_topic("/pose", "geometry_msgs/msg/PoseStamped")
    pending_bytes = 0
    for k in range(200):
        data = serialize_message(pattern_message("geometry_msgs/msg/PoseStamped", k))
        before = writer.written
        writer.write(channel, 1_000 + k, data)
        pending_bytes += MESSAGE_RECORD_OVERHEAD + len(data)
        if writer.written == before:  # still open: below the size
            assert pending_bytes < 2048 and writer.pending == k + 1 - writer.written
            continue
        assert pending_bytes >= 2048 and writer.pending == 0
        pending_bytes = 0
        # what the OS has now, read by another reader: exactly the closed chunks
        assert len(_stream_messages(path)) == writer.written
    assert closed and closed == sorted(closed) and closed[-1] == writer.written
    assert 0 < writer.pending < 200
    writer.close()
    assert open_recording(path).message_count == 200


def test_an_old_chunk_is_closed_when_due(tmp_path):
    writer = RecordingWriter(tmp_path / "age.mcap", max_chunk_age=3600.0)
    channel = writer.add_topic("/n", "std_msgs/msg/Int64")
    writer.write(channel, 1, serialize_message(pattern_message("std_msgs/msg/Int64", 1)))
    assert not writer.flush_if_due() and writer.pending == 1  # an hour is not over
    writer.max_chunk_age = 0.0
    assert writer.flush_if_due() and (writer.pending, writer.written) == (0, 1)
    assert not writer.flush_if_due()  # nothing open
    writer.close()


def test_the_writer_uses_only_mcaps_public_api():
    """The recorder must not depend on mcap internals (it once reached into mcap 1.6.0's
    private ChunkBuilder and the Writer's name-mangled attributes)."""
    sources = sorted((Path(__file__).resolve().parents[1] / "marl_ros").rglob("*.py"))
    offenders = [f"{path.name}:{n}: {line.strip()}" for path in sources
                 for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
                 if re.search(r"\bmcap\._|_Writer__|_ChunkBuilder|_chunk_builder", line)]
    assert not offenders, "mcap internals used:\n" + "\n".join(offenders)


@pytest.mark.parametrize("fraction", [0.3, 0.55, 0.8, 0.97])
def test_truncated_anywhere_repairs_to_every_complete_chunk(tmp_path, fraction):
    full = tmp_path / "full.mcap"
    _write(full, 50, chunk_size=2048).close()
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    readable = _stream_messages(cut)
    (report,) = repair(cut)
    assert report.messages == len(readable) > 0
    recording = open_recording(cut)
    assert recording.message_count == len(readable)
    assert {t for t in recording.topics} == {f"/t{i}" for i in range(len(SUPPORTED))}


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    """`marl-ros ARGS` as users run it (the console script of this environment)."""
    return subprocess.run([str(Path(sys.executable).with_name("marl-ros")), *args],
                          capture_output=True, text=True, timeout=60)


def test_bad_files_give_one_line_errors_never_tracebacks(tmp_path):
    good = tmp_path / "good.mcap"
    _write(good, 30, chunk_size=2048).close()
    data = good.read_bytes()
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    text = tmp_path / "notes.mcap"
    text.write_text("these are not the bytes you are looking for\n" * 10)
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(data[: len(data) // 2])
    corrupt = tmp_path / "corrupt.mcap"
    damaged = bytearray(data)
    start = data.index(b"zstd") + 40  # inside the first chunk's compressed records
    damaged[start:start + 16] = b"\xff" * 16
    corrupt.write_bytes(bytes(damaged))
    folder = tmp_path / "folder"
    folder.mkdir()
    cases = {
        tmp_path / "missing.mcap": "no such file",
        empty: "is empty",
        text: "not an MCAP file",
        truncated: "is truncated",
        corrupt: "is corrupt",
        folder: "without any .mcap file",
    }
    for path, problem in cases.items():
        with pytest.raises(RecordingError, match=problem):
            recording = open_recording(path)
            recording.verify()
    # the command line: one line naming the file and the problem, exit status 2 (the same
    # UserError path for every case; three of them, run together, to keep the test quick)
    runs = {path: subprocess.Popen([str(Path(sys.executable).with_name("marl-ros")), "inspect",
                                    str(path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                   text=True) for path in (text, truncated, corrupt)}
    for path, proc in runs.items():
        _, stderr = proc.communicate(timeout=60)
        assert proc.returncode == 2, stderr
        assert stderr.count("\n") == 1 and cases[path] in stderr, stderr
        assert "Traceback" not in stderr and str(path) in stderr
    # the corrupt chunk is skipped on repair; the rest is kept
    (report,) = repair(corrupt)
    assert "corrupt" in report.stopped_because
    assert 0 < open_recording(corrupt).message_count < 30 * len(SUPPORTED)


def test_unwritable_output_fails_at_once(tmp_path):
    with pytest.raises(FileNotFoundError):
        RecordingWriter(tmp_path / "no" / "such" / "dir.mcap")
    with pytest.raises(OSError, match="No space left"):
        RecordingWriter("/dev/full", overwrite=True)
    (tmp_path / "exists.mcap").write_bytes(b"keep me")
    with pytest.raises(FileExistsError):
        RecordingWriter(tmp_path / "exists.mcap")
    assert (tmp_path / "exists.mcap").read_bytes() == b"keep me"


def test_inspect_prints_what_ros2_bag_info_prints(tmp_path):
    path = tmp_path / "info.mcap"
    _write(path, 11).close()
    result = _cli("inspect", str(path))
    assert result.returncode == 0, result.stderr
    out = result.stdout
    for field in ("Files:", "Bag size:", "Storage id:        mcap", "Duration:          0.100s",
                  "Start:", "End:", f"Messages:          {11 * len(SUPPORTED)}",
                  "Topic information: Topic: /t0 | Type: std_msgs/msg/Int64 | Count: 11 | "
                  "Serialization Format: cdr | Frequency: 100.00 Hz"):
        assert field in out, out


def test_interrupted_bag_folder_is_repaired_with_its_metadata(tmp_path):
    from rosbags.rosbag2 import Reader

    bag = tmp_path / "killed"
    writer = _write(bag, 30, chunk_size=2048, bag=True)
    on_disk = writer.written
    writer._stream.flush()  # what the OS has when the process dies: no summary, no metadata.yaml
    assert not (bag / "metadata.yaml").exists()
    with pytest.raises(RecordingError, match="truncated"):
        open_recording(bag)
    (report,) = repair(bag)
    assert report.messages >= on_disk
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["message_count"] == report.messages
    with Reader(bag) as reader:
        assert reader.message_count == report.messages


def test_lost_counts_are_read_back_shown_by_inspect_and_kept_by_repair(tmp_path):
    """The recorder's `marl_ros_lost` record (and the run id record) survive a repair, and
    `marl-ros inspect` names the topics that lost messages; a file without it shows none."""
    path = tmp_path / "lost.mcap"
    writer = RecordingWriter(path, chunk_size=2048)
    writer.add_metadata("marl_ros", {"run_id": "42"})
    channel = writer.add_topic("/n", "std_msgs/msg/Int64")
    for k in range(300):
        writer.write(channel, 1_000 + k, serialize_message(pattern_message("std_msgs/msg/Int64",
                                                                           k)))
    writer.flush()
    writer.add_metadata("marl_ros_lost", {"/command": "1191", "/omega": "x"})
    writer.close()
    assert open_recording(path).lost == {"/command": 1191, "/omega": -1}  # -1: unreadable
    shown = subprocess.run([sys.executable, "-m", "marl_ros.cli", "inspect", str(path)],
                           capture_output=True, text=True, timeout=60).stdout
    assert "LOST on the way:   /command: 1191 (the recorder fell behind)" in shown
    assert "/omega: unknown" in shown

    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-40])  # the footer and part of the summary gone
    (report,) = repair(cut)
    assert not report.already_complete and report.messages == 300
    assert open_recording(cut).lost == {"/command": 1191, "/omega": -1}
    with open(cut, "rb") as f:
        kept = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    assert kept["marl_ros"] == {"run_id": "42"}

    clean = tmp_path / "clean.mcap"
    _write(clean, 5).close()
    assert open_recording(clean).lost == {}
    assert "LOST" not in subprocess.run([sys.executable, "-m", "marl_ros.cli", "inspect",
                                         str(clean)], capture_output=True, text=True,
                                        timeout=60).stdout
