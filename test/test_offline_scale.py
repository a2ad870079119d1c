"""`learn-offline` at scale: the chunk reader yields mcap's own message order, the streaming
transition reader gives exactly what decoding every message one by one gives (the reference
below is the implementation it replaced, reading with mcap's reader), on clean logs and on logs
with re-sent copies, several sims and sessions, garbage of every kind and split parts; and the
models written are array for array those of fitting the reference's transitions at once.
(Time and memory on a 2.5M-message log: bench/offline.py.)"""

from __future__ import annotations

import random
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cli_helpers import run_all
from mcap.reader import SeekingReader
from rclpy.serialization import deserialize_message, serialize_message

from marl_ros.experiments.config import resolve_config
from marl_ros.experiments.runs import build_agent, make_env
from marl_ros.recording.mcap_io import RecordingError, RecordingWriter, open_recording
from marl_ros.recording.offline import learn_offline, read_transitions
from marl_ros.recording.synthetic import SyntheticRun, run_messages, write_messages
from marl_ros.ros import contract as ifc
from marl_ros.ros.records import Field, Record

# ----- the reference: one decode per message, in mcap's log-time order, per stream ----------


def _mcap_messages(files: list[Path], topics: list[str]) -> Iterator[tuple[str, bytes]]:
    for file in files:
        with open(file, "rb") as f:
            for _, channel, message in SeekingReader(f, validate_crcs=True).iter_messages(
                    topics=topics, log_time_order=True):
                yield channel.topic, message.data


def reference_transitions(files: list[Path], run: int | str | None = None) -> dict[str, Any]:
    """The transitions, counts, info and streams as the replaced implementation made them,
    from the messages of run `run` ('all': of every run; None: of none, headers of before
    run ids). A valid message of another run (an observation of any shape) is left out and
    counted; a command or sim_info without a run id is the kept run's."""

    def mine(of: int | None, bound: bool = False) -> bool:
        return run == "all" or of == run or (bound and of is None)

    recording = open_recording(files)
    streams: dict[str, dict[str, str]] = {}
    for topic in recording.topics:
        namespace, _, last = topic.rpartition("/")
        if last in (ifc.OBSERVATION, ifc.COMMAND, ifc.SIM_INFO):
            streams.setdefault(namespace, {})[last] = topic
    streams = {ns: t for ns, t in streams.items() if ifc.OBSERVATION in t}
    rejections = ifc.Rejections()
    counts = {"observations": 0, "commands": 0, "unanswered": 0, "no_successor": 0}
    others = {"observations": 0, "commands": 0}
    state: dict[str, Any] = {"spec": None, "info": None}
    rows, episodes, used = [], 0, []
    for namespace, topics in sorted(streams.items()):
        if ifc.COMMAND not in topics:
            continue
        observations, commands, pending = {}, {}, []
        for topic, data in _mcap_messages(recording.files, sorted(topics.values())):
            kind = topic.rpartition("/")[2]
            try:
                message = deserialize_message(
                    data, ifc.String if kind == ifc.SIM_INFO else ifc.Float64MultiArray)
            except Exception:  # noqa: BLE001
                rejections.add("cdr")
                continue
            try:
                if kind == ifc.SIM_INFO:
                    if state["info"] is None:
                        info = ifc.decode_sim_info(message)
                        state["info"] = info if mine(info.get("run"), bound=True) else None
                elif kind == ifc.OBSERVATION:
                    try:
                        unbound = ifc.decode_observation(message, None)
                    except ifc.MalformedMessage:
                        unbound = None
                    if unbound is not None and not mine(unbound.run):
                        others["observations"] += 1
                        continue
                    obs = ifc.decode_observation(message, state["spec"])
                    state["spec"] = state["spec"] or obs.spec
                    counts["observations"] += 1
                    observations.setdefault(obs.key, obs)
                else:
                    pending.append(message)
            except ifc.MalformedMessage as err:
                rejections.add(err.kind)
        spec = state["spec"]
        if spec is None:
            continue
        for message in pending:
            try:
                command = ifc.decode_command(message, spec.sub_action_names,
                                             spec.sub_action_sizes)
            except ifc.MalformedMessage as err:
                rejections.add(err.kind)
                continue
            if not mine(command.run, bound=True):
                others["commands"] += 1
                continue
            counts["commands"] += 1
            commands.setdefault(command.key, command.actions)
        used.append(namespace or "/")
        episodes += len({(s, e) for s, e, _ in observations})
        rows += _reference_rows(observations, commands, counts)
    counts["other_run_observations"] = others["observations"]
    counts["other_run_commands"] = others["commands"]
    counts["rejected"] = rejections.total
    counts["transitions"] = len(rows)
    sizes = tuple(state["spec"].sub_action_sizes)
    masks = np.zeros((len(rows), len(sizes), max(sizes)), bool)
    for t, row in enumerate(rows):
        for i, m in enumerate(row[5]):
            masks[t, i, :len(m)] = m
    return {
        "states": np.array([r[0] for r in rows], float),
        "actions": np.array([r[1] for r in rows], np.intp),
        "rewards": np.array([r[2] for r in rows], float),
        "next_states": np.array([r[3] for r in rows], float),
        "terminals": np.array([r[4] for r in rows], bool), "next_masks": masks,
        "next_actions": np.array([[-1] * len(sizes) if r[6] is None else r[6] for r in rows],
                                 np.intp),
        "sizes": sizes, "info": state["info"], "streams": used, "episodes": episodes,
        "counts": counts, "rejections": rejections.counts,
    }


def _reference_rows(observations: dict, commands: dict, counts: dict) -> list[tuple]:
    rows = []
    for key in sorted(observations):
        obs = observations[key]
        if obs.done:
            continue
        actions = commands.get(key)
        if actions is None:
            counts["unanswered"] += 1
            continue
        nxt = observations.get((key[0], key[1], key[2] + 1))
        if nxt is None:
            counts["no_successor"] += 1
            continue
        rows.append((obs.state, actions, nxt.rewards, nxt.state, nxt.terminal, nxt.masks,
                     None if nxt.terminal else commands.get(nxt.key)))
    return rows


def assert_same_transitions(files: list[Path], run: int | str | None = None) -> Any:
    """The streaming reader's transitions of `run` (None: the run it chooses) equal the
    reference's of the run it kept, field by field."""
    logged = read_transitions(open_recording(files), run=run)
    kept = logged.runs
    expected = reference_transitions(files, "all" if kept.every else kept.run)
    for name in ("states", "actions", "rewards", "next_states", "terminals", "next_masks",
                 "next_actions"):
        got = getattr(logged, name)
        assert got.dtype == expected[name].dtype and np.array_equal(got, expected[name]), name
    for name in ("sizes", "info", "streams", "episodes", "counts", "rejections"):
        assert getattr(logged, name) == expected[name], name
    return logged, expected


# ----- logs -------------------------------------------------------------------------------


def _values_message(record: Record, values: list[float]) -> bytes:
    return record.serialized(np.array(values, float))


def hostile_messages() -> Iterator[tuple[str, bytes]]:
    """Two sims, two sessions each, re-sends, and on the way every kind of bad message."""
    run = SyntheticRun("gridworld", steps=1200, seed=3, namespaces=("/sim0", "/sim1"),
                       sessions=2, resend_every=7)
    other_layout = Record([Field("header", 3, ifc.CMD_HEADER), Field("action", 2, ("a", "b"))])
    wrong_shape = Record([Field("header", 5, ifc.OBS_HEADER), Field("state", 3),
                          Field("reward", 2), Field("mask.x", 3), Field("mask.y", 3)])
    for k, (topic, data) in enumerate(run_messages(run)):
        if k == 1:  # before any valid observation: garbage, and another shape with a NaN
            # (refused as 'non-finite' here, where no shape is expected yet; as 'layout' later)
            yield "/sim0/observation", b"\x00\x01\x00\x00garbage"
            yield "/sim0/observation", _values_message(wrong_shape,
                                                       [0.0] * 5 + [np.nan] + [1.0] * 9)
        yield topic, data
        kind = topic.rpartition("/")[2]
        if k % 97 == 50 and kind == ifc.OBSERVATION:  # the same layout, bad values
            values = np.frombuffer(data[-17 * 8:], float).copy()
            bad = values.copy()
            bad[(k // 97) % 4 + 5] = np.nan  # a state or reward is not finite
            yield topic, data[:-17 * 8] + bad.tobytes()
            bad = values.copy()
            bad[-3:] = 0.0  # no legal index for a sub-action
            yield topic, data[:-17 * 8] + bad.tobytes()
            yield topic, _values_message(wrong_shape, [1.0] * 15)  # another shape
        if k % 89 == 40 and kind == ifc.COMMAND:
            values = np.frombuffer(data[-5 * 8:], float).copy()
            bad = values.copy()
            bad[3] = 7.0  # an index out of range
            yield topic, data[:-5 * 8] + bad.tobytes()
            bad = values.copy()
            bad[2] = 0.5  # not an integer step
            yield topic, data[:-5 * 8] + bad.tobytes()
            yield topic, _values_message(other_layout, list(values))  # other sub-action names
            yield topic, b"\x00\x01\x00\x00\xff\xff"  # not CDR at all
        if k == 300:
            yield "/sim1/sim_info", serialize_message(ifc.String(data="{not json"))


def test_the_chunk_reader_yields_mcaps_order(tmp_path):
    """Overlapping chunks, equal log times, a topic filter and a start time: the order and
    content of mcap's SeekingReader."""
    rng = random.Random(1)
    path = tmp_path / "jitter.mcap"
    writer = RecordingWriter(path, chunk_size=1024)
    channels = [writer.add_topic(f"/t{k}", "std_msgs/msg/String") for k in range(3)]
    for i in range(3000):
        writer.write(channels[rng.randrange(3)], 10**9 + rng.randrange(2000) * 1000,
                     bytes([i % 256]) * rng.randrange(1, 60))
    writer.close()
    recording = open_recording(path)
    assert recording.chunk_count > 20
    for topics, start in ((None, None), (["/t1"], None), (["/t0", "/t2"], 10**9 + 10**6)):
        with open(path, "rb") as f:
            expected = [(c.topic, m.log_time, m.data) for _, c, m in SeekingReader(
                f, validate_crcs=True).iter_messages(topics=topics, starting_at=start)]
        got = [(m.topic, m.log_time, m.data) for m in recording.messages(topics, start)]
        assert got == expected and len(got) > 500


def test_streaming_transitions_equal_the_reference_on_a_clean_log(tmp_path):
    path = tmp_path / "clean.mcap"
    write_messages(path, run_messages(SyntheticRun("pst", steps=1500, seed=1)))
    logged, _ = assert_same_transitions([path])
    assert len(logged) > 1400 and logged.counts["rejected"] == 0


def test_streaming_transitions_equal_the_reference_on_a_hostile_split_log(tmp_path):
    """Re-sends, two sims, restarted sessions, garbage of every kind, and the log split in
    two parts (as a respawned recorder leaves it): same rows, counts and rejection kinds."""
    messages = list(hostile_messages())
    parts = [tmp_path / "run.mcap", tmp_path / "run_1.mcap"]
    write_messages(parts[0], messages[:len(messages) // 2])
    write_messages(parts[1], messages[len(messages) // 2:])
    logged, expected = assert_same_transitions(parts)
    assert set(expected["rejections"]) >= {"cdr", "layout", "non-finite", "value", "index"}
    assert logged.streams == ["/sim0", "/sim1"] and logged.counts["rejected"] > 100
    # the folder of the parts is the same recording
    folder = read_transitions(open_recording(tmp_path))
    assert np.array_equal(folder.states, logged.states) and folder.counts == logged.counts


@pytest.mark.parametrize("algo", ["lspi", "lstdq", "gtd"])
def test_models_are_those_of_fitting_the_reference_transitions(tmp_path, algo):
    """learn-offline's model equals, array for array, fitting the reference's transitions in
    one batch (gtd fitted 100 transitions at a time, over 2 epochs: by the compiled steps once
    loaded, after waiting for them, and by the Python path alone)."""
    path = tmp_path / "run.mcap"
    write_messages(path, run_messages(SyntheticRun("gridworld", steps=600, seed=5,
                                                   resend_every=11)))
    models = {}
    for compiled in (None, True, False) if algo == "gtd" else (None,):
        models[compiled], logged, _ = learn_offline(
            path, algo, "mar", tmp_path / f"model_{compiled}.npz", epochs=2, fit_chunk=100,
            compiled=compiled)
        if compiled is not None:
            assert logged.counts["fitted_compiled"] == compiled * 2 * logged.counts["used"]
    ref = reference_transitions([path])
    cfg = resolve_config("gridworld", algo)
    cfg["domain_params"] = dict(ref["info"]["params"])
    agent = build_agent(cfg, "mar", 0, make_env(cfg))
    keep, next_actions = np.ones(len(ref["states"]), bool), None
    if algo == "gtd":
        keep = ref["terminals"] | (ref["next_actions"][:, 0] >= 0)
        next_actions = np.where(ref["terminals"][:, None], ref["actions"],
                                ref["next_actions"])[keep]
    batch = agent.transitions(ref["states"][keep], ref["actions"][keep], ref["rewards"][keep],
                              ref["next_states"][keep], ref["terminals"][keep],
                              ref["next_masks"][keep], next_actions)
    if algo == "gtd":
        agent.learner.fit(batch, epochs=2)
    else:
        agent.fit(batch)
    agent.total_steps = int(keep.sum())
    expected = agent.state_dict()
    for compiled, model in models.items():
        with np.load(model, allow_pickle=False) as data:
            got = {k: data[k] for k in data.files if k != "offline_meta"}
        assert set(got) == set(expected)
        for key, value in expected.items():
            assert np.array_equal(got[key], value), (compiled, key)


def test_the_commands_take_a_split_recording_or_its_folder(tmp_path, ros_env):
    """learn-offline (with its progress bar), inspect and replay read the parts of a split
    recording in order, or their folder (run.mcap, run_1.mcap, ... in split order)."""
    messages = list(run_messages(SyntheticRun("gridworld", steps=600, seed=2)))
    folder = tmp_path / "split"
    folder.mkdir()
    write_messages(folder / "run.mcap", messages[:500])
    write_messages(folder / "run_1.mcap", messages[500:])
    parts = [str(folder / "run.mcap"), str(folder / "run_1.mcap")]
    cli = [sys.executable, "-m", "marl_ros.cli"]
    learned, quiet, inspected, replayed = run_all([
        [*cli, "learn-offline", *parts, "--out", str(tmp_path / "a.npz")],
        [*cli, "learn-offline", str(folder), "--out", str(tmp_path / "b.npz"), "--quiet"],
        [*cli, "inspect", str(folder)],
        [*cli, "replay", *parts, "--fast"]], env=ros_env)
    for proc in (learned, quiet, inspected, replayed):
        assert proc.returncode == 0, proc.stderr
    assert "reading" in learned.stderr and "reading" not in quiet.stderr  # the progress bar
    with np.load(tmp_path / "a.npz") as a, np.load(tmp_path / "b.npz") as b:
        assert np.array_equal(a["learner_theta"], b["learner_theta"])
    assert f"Messages:          {len(messages)}" in inspected.stdout
    assert inspected.stdout.index("run.mcap") < inspected.stdout.index("run_1.mcap")
    assert f"Replayed {len(messages)} messages from '{parts[0]} (+1 split part)'" in \
        replayed.stderr


# ----- logs of several runs ---------------------------------------------------------------------


def _forged(command: bytes, run: int) -> bytes:
    """`command` (gridworld, header with a run id) claiming run `run` and other actions."""
    values = np.frombuffer(command[-6 * 8:], float).copy()
    values[3], values[4:] = run, (values[4:] + 1) % 3
    return command[:-6 * 8] + values.tobytes()


def several_runs() -> tuple[list, dict[int, list]]:
    """What a recorder on a shared graph hears on `/observation` and `/command`: run 11
    (gridworld, two sessions, re-sends), run 22 (PST: another shape), run 33 (gridworld
    again), interleaved; before each of run 11's commands, a copy claiming run 33 with other
    actions. Returns (all of it, each run's own messages)."""
    runs = {11: list(run_messages(SyntheticRun("gridworld", steps=700, seed=3, sessions=2,
                                               resend_every=7, run=11))),
            22: list(run_messages(SyntheticRun("pst", steps=400, seed=4, run=22))),
            33: list(run_messages(SyntheticRun("gridworld", steps=400, seed=5, run=33)))}
    others = [iter(runs[22]), iter(runs[33])]
    mixed = []
    for k, (topic, data) in enumerate(runs[11]):
        if topic == "/command":
            mixed.append((topic, _forged(data, 33)))
        mixed.append((topic, data))
        mixed += [m for m in (next(others[k % 2], None),) if m is not None]
    for rest in others:
        mixed += list(rest)
    return mixed, runs


def _count(messages: list, kind: str) -> int:
    return sum(topic == f"/{kind}" for topic, _ in messages)


def test_a_log_of_several_runs_gives_the_chosen_runs_transitions_only(tmp_path):
    """Run 11's transitions from a log shared with two other runs (one of another shape) and
    forged commands: equal to the reference's and to those of a log of run 11 alone. The
    others' messages are left out and counted, as the nodes do: an observation of any shape
    by its run id, a command when it decodes for the sub-actions (PST's are of another length)."""
    mixed, runs = several_runs()
    write_messages(tmp_path / "mixed.mcap", mixed)
    write_messages(tmp_path / "own.mcap", runs[11])
    logged, _ = assert_same_transitions([tmp_path / "mixed.mcap"], run=11)
    alone = read_transitions(open_recording(tmp_path / "own.mcap"))
    assert alone.runs.run == 11 and alone.runs.chosen_by == "the only run in it"
    for name in ("states", "actions", "rewards", "next_states", "terminals", "next_masks",
                 "next_actions"):
        assert np.array_equal(getattr(logged, name), getattr(alone, name)), name
    assert logged.info == alone.info and logged.info["run"] == 11
    assert logged.rejections == {"length": _count(runs[22], "command")}
    assert logged.counts["commands"] == alone.counts["commands"] == _count(runs[11], "command")
    assert logged.counts["other_run_commands"] == 2 * _count(runs[33], "command") + _count(
        runs[11], "command") - _count(runs[33], "command")
    assert logged.run_counts == {run: _count(messages, "observation")
                                 for run, messages in runs.items()}
    assert logged.counts["other_run_observations"] == logged.run_counts[22] + \
        logged.run_counts[33]
    pst, _ = assert_same_transitions([tmp_path / "mixed.mcap"], run=22)
    assert pst.sizes == (3, 3, 3) and pst.info["domain"] == "pst" and len(pst) > 300
    every, expected = assert_same_transitions([tmp_path / "mixed.mcap"], run="all")
    assert every.counts["other_run_observations"] == 0 and expected["rejections"]["layout"]


def test_which_run_is_learned_from_by_default(tmp_path):
    """The run the recorder noted; else a log of several runs is refused with their counts,
    as is a run id that is not in it."""
    mixed, _ = several_runs()
    write_messages(tmp_path / "mixed.mcap", mixed)
    write_messages(tmp_path / "noted.mcap", mixed, noted_run=33)
    noted = read_transitions(open_recording(tmp_path / "noted.mcap"))
    assert noted.runs.run == 33 and noted.runs.chosen_by == "noted by the recorder"
    assert noted.info["run"] == 33 and len(noted) > 300
    assert np.array_equal(noted.states, read_transitions(
        open_recording(tmp_path / "mixed.mcap"), run=33).states)
    with pytest.raises(RecordingError, match=r"observations of run 11 \(\d+ observations\), "
                       r"run \d+ .* run \d+ .*its recorder noted none: choose .*--run-id"):
        read_transitions(open_recording(tmp_path / "mixed.mcap"))
    with pytest.raises(RecordingError, match="no valid observation of run 44 .*run 11"):
        read_transitions(open_recording(tmp_path / "mixed.mcap"), run=44)


def test_learn_offline_and_inspect_name_the_run(tmp_path, ros_env):
    """learn-offline refuses a log of several runs without --run-id (exit 2, no model),
    learns from the one it names and says what it left out; inspect shows the noted run."""
    mixed, _ = several_runs()
    write_messages(tmp_path / "mixed.mcap", mixed)
    write_messages(tmp_path / "noted.mcap", mixed, noted_run=11)
    cli = [sys.executable, "-m", "marl_ros.cli"]
    refused, chosen, bad, inspected = run_all([
        [*cli, "learn-offline", str(tmp_path / "mixed.mcap"), "--quiet",
         "--out", str(tmp_path / "refused.npz")],
        [*cli, "learn-offline", str(tmp_path / "mixed.mcap"), "--quiet", "--run-id", "11",
         "--out", str(tmp_path / "chosen.npz")],
        [*cli, "learn-offline", str(tmp_path / "mixed.mcap"), "--run-id", "eleven"],
        [*cli, "inspect", str(tmp_path / "noted.mcap")]], env=ros_env)
    assert refused.returncode == 2 and "choose the run with --run-id N" in \
        refused.stderr and not (tmp_path / "refused.npz").exists()
    assert chosen.returncode == 0, chosen.stderr
    assert "learned from run 11 (--run-id); left out, as other runs': " in chosen.stdout
    assert bad.returncode == 2 and "a run id is an integer" in bad.stderr
    assert inspected.returncode == 0 and "Run id:            11 (noted by the recorder)" in \
        inspected.stdout
