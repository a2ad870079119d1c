"""A `marl-ros launch --record` run (sim, learner and recorder as separate processes over DDS),
read back with the `mcap` reader, every message decoded by mcap-ros2-support and compared with
what the nodes published: the learner's episodes and statistics as the launch monitor (another
subscriber) saw them, and the contract's topics and types."""

from __future__ import annotations

import csv
import json
import subprocess

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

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
