"""A `marl-ros launch --record` run (sim, learner and recorder as separate processes over DDS),
read back with the `mcap` reader, every message decoded by mcap-ros2-support and compared with
what the nodes published: the learner's episodes and statistics as the launch monitor (another
subscriber) saw them, and the contract's topics and types."""

from __future__ import annotations

import csv
import json
import subprocess
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from ros_helpers import cmdline, process_ids, start_learner, start_sim, wait_until

from marl_ros.ros import contract as ifc
from marl_ros.ros.launch import run_topics
from marl_ros.ros.procs import python_cmd, spawn, stop

STEPS = 1000


def test_a_launch_run_is_recorded_as_published(ros_env, tmp_path):
    out, record = tmp_path / "run", tmp_path / "run.mcap"
    proc = spawn(python_cmd("marl_ros.cli", "launch", "--domain", "gridworld", "--steps",
                            str(STEPS), "--record", str(record), "--out", str(out), "--quiet"),
                 env=ros_env)
    try:
        output, _ = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        stop(proc)
        raise
    assert proc.returncode == 0, output
    decoded: dict[str, list] = {}
    types: dict[str, str] = {}
    with open(record, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, channel, _, msg in reader.iter_decoded_messages(log_time_order=True):
            decoded.setdefault(channel.topic, []).append(msg)
            types[channel.topic] = schema.name
    summary = reader.get_summary()
    assert sum(summary.statistics.channel_message_counts.values()) == sum(
        len(v) for v in decoded.values())  # every message decoded

    # the topic set and types are the contract's for this run
    expected = {t: ifc.topic_spec(t).type_name for t in run_topics("gridworld", [""])}
    recorded = {t: types[t] for t in decoded}
    assert recorded == {t: expected[t] for t in recorded}
    assert {"/observation", "/command", "/sim_info", "/omega", "/omega_abs_sum",
            "/learner_stats", "/episodes"} <= set(recorded)

    # the learner's episodes and final statistics: the same values the launch monitor received
    with open(out / "episodes.csv", newline="") as f:
        seen = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]
    episodes = [dict(zip(ifc.EPISODE_FIELDS, m.data, strict=True)) for m in decoded["/episodes"]]
    assert [e["return"] for e in episodes] == [row["return"] for row in seen]
    assert [e["length"] for e in episodes] == [row["length"] for row in seen]
    final = json.loads((out / "summary.json").read_text())["final_stats"]
    last_stats = dict(zip(ifc.STATS_FIELDS, decoded["/learner_stats"][-1].data, strict=True))
    assert last_stats["steps"] == final["steps"] == STEPS
    assert last_stats["episodes"] == final["episodes"] == len(episodes)

    # observations and commands: every learning step's command, every step's observation, and
    # the episode returns the learner reported are the sums of the recorded rewards
    def fields(msg: object) -> dict[str, np.ndarray]:
        data, out_, at = np.asarray(msg.data), {}, 0
        for dim in msg.layout.dim:
            out_[dim.label.split("[")[0]] = data[at:at + dim.size]
            at += dim.size
        return out_

    observations = {}
    for msg in decoded["/observation"]:
        f = fields(msg)
        observations.setdefault(tuple(f["header"][1:3].astype(int)), f)
    commands = {tuple(fields(m)["header"][1:3].astype(int)) for m in decoded["/command"]}
    assert len(commands) >= STEPS
    assert all(key in observations for key in commands)
    for e in episodes:
        ep, length = int(e["episode"]), int(e["length"])
        steps = [observations[(ep, k)] for k in range(length + 1)]
        assert all((ep, k) in commands for k in range(length))
        assert np.isclose(sum(s["reward"].sum() for s in steps), e["return"], atol=1e-12)
        assert steps[-1]["header"][3] == 1.0 or steps[-1]["header"][4] == 1.0  # it ended
    info = json.loads(decoded["/sim_info"][0].data)
    assert info["domain"] == "gridworld" and info["sub_action_sizes"] == [3, 3]
    omega = np.asarray(decoded["/omega"][-1].data).reshape(2, 2)
    assert np.isclose(np.abs(omega).sum(), decoded["/omega_abs_sum"][-1].data)
    assert np.isclose(np.abs(omega).sum(), final["omega_abs_sum"])


def _recorder_pid(record) -> int | None:  # noqa: ANN001
    """The pid of the recorder writing `record`, or None."""
    return next((pid for pid in process_ids() if "marl_ros.recording.recorder" in cmdline(pid)
                 and str(record) in cmdline(pid)), None)


def _what_happened(output: str, out) -> str:  # noqa: ANN001
    """The launch's output, its summary's exit codes and recording, and the logs' last lines:
    what a failed assertion on a stalled-recorder run shows."""
    lines = [output]
    try:
        summary = json.loads((out / "summary.json").read_text())
        lines.append(f"exit codes {summary.get('exit_codes')}, recording "
                     f"{summary.get('recording')}")
    except (OSError, ValueError) as err:
        lines.append(f"no summary: {err}")
    for log in sorted((out / "logs").glob("*.log")):
        lines.append(f"--- {log.name}, last lines:")
        lines.extend(log.read_text(errors="replace").splitlines()[-15:])
    return "\n".join(lines)


# Fast DDS over UDP alone with small socket buffers (the profile file says why), for the tests
# that need a stopped recorder to lose messages: shared memory, or a UDP socket sized by a host
# tuned for DDS, can buffer all of a stall (nothing lost), on a loaded machine most of all.
SMALL_UDP = {"FASTRTPS_DEFAULT_PROFILES_FILE":
             str(Path(__file__).with_name("fastdds_small_udp.xml"))}


class _LearnerSteps:
    """The learner's step count as this test process hears it (its statistics)."""

    def __init__(self, probe) -> None:  # noqa: ANN001
        self.probe, self.steps, self.heard = probe, 0.0, 0
        probe.node.create_subscription(ifc.Float64MultiArray, ifc.LEARNER_STATS, self._on_stats,
                                       ifc.STREAM_QOS)

    def _on_stats(self, msg) -> None:  # noqa: ANN001
        self.steps = ifc.decode_stats(msg)["steps"]
        self.heard += 1

    def now(self) -> float:
        """The latest count once every statistics message already waiting is taken: while the
        probe does not spin (`wait_until`, `wait_for`) up to STREAM_QOS's 100 old ones queue,
        and a stall counted from one of those would be over before it began."""
        quiet = 0
        while quiet < 2:  # one spin takes one ready callback, maybe not this one's
            heard = self.heard
            self.probe.spin(0.0)
            quiet = quiet + 1 if self.heard == heard else 0
        return self.steps

    def wait(self, steps: float, timeout: float, what: str) -> None:
        self.probe.wait_for(lambda: self.steps >= steps, timeout, what)


def _run_with_a_stalled_recorder(ros_env, tmp_path, probe, behind: int, steps: int,  # noqa: ANN001, ANN202
                                 pace: tuple[str, ...] = (), stats_hz: float = 50.0):
    """A `launch --record` of `steps` gridworld steps (Omega published every 10 steps,
    statistics at `stats_hz`; `pace`: more launch options; every node over `SMALL_UDP`) whose
    recorder is stopped (SIGSTOP) while the loop makes at least `behind` steps (more by how late
    this process hears the statistics); (launch's exit status, its output, the output folder,
    the recording)."""
    import os
    import signal

    from marl_ros.ros.procs import wait_for

    learner = _LearnerSteps(probe)
    out, record = tmp_path / "run", tmp_path / "run.mcap"
    params = tmp_path / "params.yaml"
    params.write_text("learner:\n  ros__parameters:\n    publish_every: 10\n"
                      f"    stats_rate_hz: {stats_hz}\n")
    proc = spawn(python_cmd("marl_ros.cli", "launch", "--domain", "gridworld", "--steps",
                            str(steps), "--record", str(record), "--out", str(out), "--quiet",
                            "--params-file", str(params), *pace),
                 env={**ros_env, **SMALL_UDP})
    recorder = None
    try:
        try:
            probe.wait_for(lambda: learner.steps >= 200 or proc.poll() is not None, 120,
                           "the run to learn")
        except TimeoutError:
            stop(proc)
            raise AssertionError(f"no statistics heard; the launch said:\n"
                                 f"{proc.communicate()[0]}") from None
        assert proc.poll() is None, proc.communicate()[0]
        recorder = wait_for(lambda: _recorder_pid(record), 10, "the recorder's pid")
        os.kill(recorder, signal.SIGSTOP)
        learner.wait(learner.now() + behind, 120, f"{behind} steps while the recorder is stopped")
        os.kill(recorder, signal.SIGCONT)
        recorder = None
        output, _ = proc.communicate(timeout=180)
    finally:
        if recorder is not None:
            os.kill(recorder, signal.SIGCONT)
        stop(proc)
    return proc.returncode, output, out, record


def _command_keys(record) -> set[tuple[int, int, int]]:  # noqa: ANN001
    """The (session, episode, step) of every command in the gridworld recording `record`."""
    from marl_ros.recording.mcap_io import open_recording
    from marl_ros.ros import messages

    return {messages.decode_command(m.data, ("vertical", "horizontal"), (3, 3)).key
            for m in open_recording(record).messages(["/command"])}


def _sim_duplicates(out) -> int:  # noqa: ANN001
    """How many repeated commands the sim ignored (the learner's answers to its re-sent
    observations: on a loaded machine a lockstep step can wait past the sim's resend_timeout)."""
    import re

    found = re.search(r"duplicate: (\d+)", (out / "logs" / "sim.log").read_text())
    return int(found.group(1)) if found else 0


def test_a_recorder_that_falls_behind_says_what_it_lost(ros_env, tmp_path, probe):
    """A recorder stopped (SIGSTOP) while the lockstep loop makes 5,000 steps misses what
    leaves the publishers' history (1000 deep for observations and commands; what the
    transport buffered for it while it was stopped is far less): it counts that per topic
    (DDS's message-lost event), logs it, writes it into the file, exits 3 (the launch's
    `lost_exit_status`), and the launch calls the recording incomplete (exit 1). The commands
    in the file plus those counted lost are every command sent, or nearly (see below)."""
    from marl_ros.recording.mcap_io import open_recording

    steps = 20000
    code, output, out, record = _run_with_a_stalled_recorder(ros_env, tmp_path, probe, 5000,
                                                             steps)
    why = _what_happened(output, out)
    assert code == 1, why
    assert f"recording INCOMPLETE: the recorder fell behind and lost messages in {record}" \
        in output, why
    summary = json.loads((out / "summary.json").read_text())
    assert summary["exit_codes"]["recorder"] == 3, why
    assert summary["recording"]["lost_messages"] == [str(record)]
    assert summary["recording"]["repaired"] == []  # the file itself is complete

    recording = open_recording(record)
    commands = _command_keys(record)
    assert recording.lost["/command"] >= 1000 and recording.lost["/omega"] > 0, why
    # A lost command is counted once the recorder hears of it from the learner's writer: what
    # that writer still held unacknowledged when it left (at most its history, 1000) may
    # never be heard of; nothing is counted twice. The learner sends a command once per step,
    # and again for each observation the sim re-sent (the sim ignores those repeats).
    sent = steps + _sim_duplicates(out)
    assert sent - 1000 <= len(commands) + recording.lost["/command"] <= sent, why
    log = (out / "logs" / "recorder.log").read_text()
    assert "messages lost on '/command'" in log
    assert f"'/command' {recording.lost['/command']}" in log
    inspected = subprocess.run(python_cmd("marl_ros.cli", "inspect", str(record)),
                               capture_output=True, text=True, timeout=60)
    assert f"/command: {recording.lost['/command']}" in inspected.stdout


def test_omegas_replaced_before_they_arrive_leave_the_recording_complete(ros_env, tmp_path,
                                                                          probe):
    """Stopped for about 3 s of a realtime loop at 200 steps/s (600 steps: 60 Omegas, some
    1,300 messages in all, far more than the small UDP sockets of `SMALL_UDP` buffer for a
    stopped reader, and far fewer commands than the 1000 their publisher's history keeps,
    statistics at 10 Hz far fewer than their 100; at this pace how late this process hears of
    the steps changes the stop by a few hundred steps, not thousands): only the latched topics,
    whose publishers keep their latest value, miss values. They are counted and noted, and the
    recording is complete (exit 0), every command in it."""
    from marl_ros.recording.mcap_io import open_recording

    steps = 1500
    code, output, out, record = _run_with_a_stalled_recorder(
        ros_env, tmp_path, probe, 600, steps, ("--mode", "realtime", "--rate-hz", "200"),
        stats_hz=10.0)
    why = _what_happened(output, out)
    assert code == 0, why
    assert "INCOMPLETE" not in output, why
    recording = open_recording(record)
    assert set(recording.lost) <= {"/omega", "/omega_abs_sum"}, why
    assert recording.lost.get("/omega", 0) > 0, why
    summary = json.loads((out / "summary.json").read_text())
    assert len(_command_keys(record)) == summary["final_stats"]["steps"], why
    log = (out / "logs" / "recorder.log").read_text()
    assert "values of '/omega' replaced by newer ones" in log and "LOST" not in log
    assert summary["exit_codes"]["recorder"] == 0


def test_a_recorder_alone_exits_0_on_sigint_and_notes_what_it_lost(nodes, probe, tmp_path):
    """Without `lost_exit_status` (a recorder started by hand) a stop by SIGINT is exit 0, as
    for any node; what it lost is in its log and in the file all the same."""
    import os
    import signal

    from marl_ros.recording.mcap_io import open_recording

    nodes.env.update(SMALL_UDP)
    record = tmp_path / "alone.mcap"
    recorder = nodes.start("marl_ros.recording.recorder", "-o", str(record), "--topics",
                           "/observation", "/command", "/learner_stats", name="recorder")
    wait_until(lambda: "Subscribed to topic '/command'" in nodes.log(recorder), 60,
               "the recorder to subscribe")
    steps = _LearnerSteps(probe)
    start_sim(nodes, "gridworld", "seed:=2")
    learner = start_learner(nodes, "seed:=2", "stats_rate_hz:=50.0")
    steps.wait(200, 120, "the run to learn")
    # the learner does not wait for subscribers here: stop the recorder once it receives
    wait_until(lambda: "First message on '/command'" in nodes.log(recorder), 60, "a command")
    os.kill(recorder.pid, signal.SIGSTOP)
    try:
        steps.wait(steps.now() + 2500, 120, "2,500 steps while the recorder is stopped")
    finally:
        os.kill(recorder.pid, signal.SIGCONT)
    # DDS tells of the loss once the recorder hears the writers again: before they are gone
    try:
        wait_until(lambda: "messages lost on '/command'" in nodes.log(recorder), 60,
                   "the recorder to hear of its lost commands")
    except TimeoutError as err:
        tail = "\n".join(nodes.log(recorder).splitlines()[-15:])
        raise AssertionError(f"{err}; the recorder's last lines:\n{tail}") from None
    assert stop(learner) == 0
    assert stop(recorder) == 0
    log = nodes.log(recorder)
    assert "messages lost on '/command'" in log and "LOST" in log
    # (how many: DDS tells as the recorder catches up; the learner may be gone before it has)
    assert open_recording(record).lost["/command"] > 0
