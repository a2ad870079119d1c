"""Learning from recordings of a real GridWorld run (sim node + learner node over DDS, recorded
by the recorder process): transitions rebuilt from the observation and command topics, offline
LSPI, greedy evaluation on the simulator, the learner node continuing from the model, a learner
learning from a replayed stream, and bad recordings."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from recording_helpers import RECORDER, REPLAY, Processes

from marl_ros.core.agent import Agent
from marl_ros.errors import UserError
from marl_ros.recording.mcap_io import RecordingWriter, open_recording
from marl_ros.recording.offline import evaluate_model, learn_offline, model_meta, read_transitions
from marl_ros.recording.pattern import pattern_message
from marl_ros.recording.plot import plot_recording, read_series
from marl_ros.ros import contract as ifc
from marl_ros.ros.procs import DomainLease, stop, wait_for

LEARNER = "marl_ros.ros.learner_node"
SIM = "marl_ros.ros.sim_node"
STEPS = 4000
CONTRACT = [f"/{t.name}" for t in ifc.TOPICS if t.name in (
    ifc.OBSERVATION, ifc.COMMAND, ifc.SIM_INFO, ifc.OMEGA, ifc.OMEGA_ABS_SUM, ifc.LEARNER_STATS,
    ifc.EPISODES)]


def _learner_then_sim(children: Processes, name: str, *learner_params: str) -> \
        tuple[object, object]:
    """A learner (waits for observations), then the sim once the recorder hears the learner;
    the sim holds its first observation until both receive it (`wait_for_subscribers`, as
    `marl-ros launch --record` sets it): a lockstep run can be over before a late DDS discovery
    between the recorder and the sim completes (seen on a loaded machine: 43 of 4000 steps)."""
    learner = children.start(LEARNER, "--ros-args", "-p", "seed:=0", *learner_params,
                             name=f"{name}_learner")
    wait_for(lambda: "First message on '/learner_stats'" in children.log(children.recorder),
             timeout=30, what="the recorder to hear the learner")
    sim = children.start(SIM, "gridworld", "--ros-args", "-p", "seed:=0", "-p",
                         "wait_for_subscribers:=2", name=f"{name}_sim")
    return learner, sim


# The paper's GridWorld learner (Fig. 1a): LSPI with the settings of marl_ros/configs/gridworld.yaml
# collecting its own samples (epsilon-greedy), re-fitted every 500 of them.
LSPI_RUN = ("-p", "algo:=lspi", "-p", "lambda1:=1e-8", "-p", "lambda2:=1e-8", "-p",
            "omega_floor:=0.01", "-p", "batch_size:=500", "-p", "keep_samples:=true")


@pytest.fixture(scope="module")
def gridworld_log(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A recording of a GridWorld lockstep run (the LSPI learner node, STEPS steps)."""
    tmp = tmp_path_factory.mktemp("gridworld")
    with DomainLease() as lease:
        children = Processes(lease.env, tmp)
        try:
            path = tmp / "gridworld.mcap"
            children.recorder = children.start(RECORDER, "-o", str(path), "--topics",
                                               *CONTRACT, "--max-chunk-age", "0.2",
                                               name="recorder")
            learner, sim = _learner_then_sim(children, "run", "-p", f"max_steps:={STEPS}",
                                             *LSPI_RUN)
            assert children.finish(learner, timeout=90) == 0, children.log(learner)
            assert stop(sim) == 0
            assert stop(children.recorder) == 0, children.log(children.recorder)
            yield path
        finally:
            children.stop_all()


def test_transitions_follow_the_episodes_and_steps_of_the_run(gridworld_log):
    logged = read_transitions(open_recording(gridworld_log))
    # the run's first steps may be missed while DDS discovery completes; most are there
    assert 0.8 * STEPS <= len(logged) <= STEPS
    assert logged.info["domain"] == "gridworld" and logged.sizes == (3, 3)
    # the sim drew its run id and the recorder was told none: the only run in the log
    assert (logged.runs.run, logged.runs.chosen_by) == (logged.info["run"], "the only run in it")
    assert logged.counts["other_run_observations"] == logged.counts["other_run_commands"] == 0
    moves = logged.next_states - logged.states
    assert np.all(np.abs(moves) <= 1)  # one grid step at most (or none: a wall, an edge)
    goal = np.all(logged.next_states == [5, 8], axis=1)
    assert np.array_equal(goal, logged.terminals)  # an episode ends exactly at the goal
    total = logged.rewards.sum(axis=1)
    assert np.allclose(total[logged.terminals], 1.0)
    assert np.allclose(total[~logged.terminals], -0.001)
    assert logged.terminals.sum() >= 5
    # the next action is known for every step but those where an episode was cut off or the
    # run stopped (each at most once an episode)
    unknown = (logged.next_actions[:, 0] < 0) & ~logged.terminals
    assert unknown.sum() <= STEPS // 1000 + 1


def test_offline_lspi_gives_a_policy_that_reaches_the_goal(gridworld_log, tmp_path):
    model, logged, agent = learn_offline(gridworld_log, "lspi", "mar", tmp_path / "lspi.npz")
    meta = model_meta(model)
    assert meta["domain"] == "gridworld" and meta["counts"]["transitions"] == len(logged)
    assert Agent.load(model).learner.config()["algo"] == "lspi"
    omega = agent.omega
    assert np.allclose(omega, omega.T) and np.isclose(np.trace(omega), 1.0)
    mean_return, mean_length, domain = evaluate_model(model, episodes=10)
    # +1 at the goal, -0.001 a step: an episode that never reaches it scores -1 (the cap), so
    # a mean above 0.9 means every one of the 10 episodes reached the goal
    assert domain == "gridworld" and mean_return > 0.9 and mean_length < 50
    # the fair ablation learns from the same log too
    model_ind, _, agent_ind = learn_offline(gridworld_log, "lspi", "independent",
                                            tmp_path / "ind.npz")
    assert np.allclose(agent_ind.omega, np.eye(2) / 2)
    assert evaluate_model(model_ind, "gridworld", episodes=3)[0] > -1.0


def test_learner_node_continues_from_an_offline_model(gridworld_log, ros_env, tmp_path):
    model, logged, _ = learn_offline(gridworld_log, "lstdq", "mar", tmp_path / "m.npz")
    children = Processes(ros_env, tmp_path)
    try:
        children.recorder = children.start(RECORDER, "-o", str(tmp_path / "resumed.mcap"),
                                           "--topics", *CONTRACT, name="recorder")
        learner, sim = _learner_then_sim(
            children, "resumed", "-p", f"resume_from:={model}", "-p",
            f"max_steps:={len(logged) + 300}")
        assert children.finish(learner, timeout=60) == 0, children.log(learner)
        log = children.log(learner)
        assert f"resumed from {model}: lstdq/mar, {len(logged)} steps" in log
        assert f"after {len(logged) + 300} steps" in log
    finally:
        children.stop_all()


def test_a_learner_learns_from_a_replayed_stream(gridworld_log, ros_env, tmp_path):
    children = Processes(ros_env, tmp_path)
    try:
        learner = children.start(LEARNER, "--ros-args", "-p", "max_steps:=400",
                                 name="learner")
        # A replay cannot wait for the learner's commands as a lockstep sim does. The log starts
        # with the sim's start hold (its first observation, then about 3 s until its
        # subscribers acknowledge it), in which the learner builds its learner; after that the
        # lockstep run was recorded at some 650 steps/s (LSPI refits): at a quarter speed the
        # learner never falls a queue depth behind, even on a loaded machine (at half speed a
        # 2-core machine running other tests beside it fell behind).
        replay = children.start(REPLAY, str(gridworld_log), "--topics", "/observation",
                                "/sim_info", "-w", "1", "--rate", "0.25", name="replay")
        assert children.finish(learner, timeout=60) == 0, children.log(learner)
        log = children.log(learner)
        assert "stopped (max_steps) after 400 steps" in log, log
        assert "rejected observations: none" in log
        assert re.search(r"features \{'name': 'gridworld'", log)  # from the replayed sim_info
        stop(replay)
    finally:
        children.stop_all()


def test_bad_recordings_and_models_get_clear_errors(gridworld_log, tmp_path):
    other = tmp_path / "other.mcap"
    writer = RecordingWriter(other)
    channel = writer.add_topic("/chatter", "std_msgs/msg/String")
    writer.write(channel, 1, serialize_message(pattern_message("std_msgs/msg/String", 1)))
    writer.close()
    with pytest.raises(UserError, match="has no observation topic.*/chatter"):
        learn_offline(other, out=tmp_path / "x.npz")
    observations_only = tmp_path / "observations.mcap"
    writer = RecordingWriter(observations_only)
    channel = writer.add_topic("/observation", "std_msgs/msg/Float64MultiArray")
    for msg in open_recording(gridworld_log).messages(["/observation"]):
        writer.write(channel, msg.log_time, msg.data)
    writer.close()
    with pytest.raises(UserError, match="no command topic"):
        learn_offline(observations_only, out=tmp_path / "x.npz")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(gridworld_log.read_bytes()[:5000])
    with pytest.raises(UserError, match="truncated"):
        learn_offline(cut, out=tmp_path / "x.npz")
    with pytest.raises(UserError, match="--algo must be one of"):
        learn_offline(gridworld_log, algo="sarsa", out=tmp_path / "x.npz")
    not_a_model = tmp_path / "model.npz"
    not_a_model.write_bytes(b"not numpy")
    with pytest.raises(UserError, match="cannot load agent checkpoint"):
        evaluate_model(not_a_model, "gridworld")
    with pytest.raises(UserError, match="no such model"):
        evaluate_model(tmp_path / "missing.npz", "gridworld")
    assert not (tmp_path / "x.npz").exists()


def test_plot_draws_the_learning_curve_and_omega_of_a_recorded_run(gridworld_log, tmp_path):
    series = read_series(open_recording(gridworld_log))
    assert len(series.episodes) >= 5 and series.rejected == 0
    assert series.omega.shape == (2, 2) and series.omega_names == ("vertical", "horizontal")
    assert series.stats[-1]["steps"] == STEPS
    written = plot_recording(gridworld_log, tmp_path / "fig")
    assert sorted(p.name for p in written) == ["learning_curve.png", "omega.png",
                                               "omega_abs_sum.png"]
    assert all(p.read_bytes().startswith(b"\x89PNG") for p in written)


def test_plot_draws_one_runs_episodes_and_statistics(tmp_path, ros_env):
    """Two learners' episodes and statistics in one file: refused without a choice (exit 2),
    one run's curve with --run-id or the recorder's note, the others left out and counted;
    statistics without a run id (a learner's before it serves one) are kept."""
    import math
    import subprocess
    import sys

    from marl_ros.recording.synthetic import write_messages

    def episode(run: int, k: int) -> tuple[str, bytes]:
        return "/episodes", serialize_message(ifc.encode_episode({
            "stream": 0, "session": 1, "episode": k, "length": 10, "return": float(run),
            "steps": 10 * (k + 1), "run": run}))

    def stats(run: float, steps: int) -> tuple[str, bytes]:
        values = dict.fromkeys(ifc.STATS_FIELDS, 0.0)
        return "/learner_stats", serialize_message(ifc.encode_stats(
            dict(values, steps=steps, omega_abs_sum=2.0, run=run)))

    logged = [stats(math.nan, 0)] + [m for k in range(12) for m in (episode(7, k),
                                                                    episode(9, k))]
    logged += [stats(7, 120), stats(9, 120)]
    write_messages(tmp_path / "mixed.mcap", logged)
    write_messages(tmp_path / "noted.mcap", logged, noted_run=9)
    with pytest.raises(UserError, match=r"holds episodes and statistics of run (7|9) \(13 "
                       r"episodes and statistics\), run (7|9) .* choose the run with --run-id"):
        read_series(open_recording(tmp_path / "mixed.mcap"))
    for path, run, kept in (("mixed.mcap", 7, 7), ("noted.mcap", None, 9)):
        series = read_series(open_recording(tmp_path / path), run)
        assert [e["return"] for e in series.episodes] == [float(kept)] * 12
        assert [s["steps"] for s in series.stats] == [0, 120] and series.other_runs == 13
    every = read_series(open_recording(tmp_path / "mixed.mcap"), "all")
    assert len(every.episodes) == 24 and every.other_runs == 0
    cli = [sys.executable, "-m", "marl_ros.cli", "plot", str(tmp_path / "mixed.mcap")]
    refused = subprocess.run([*cli, "--out", str(tmp_path / "no")], capture_output=True,
                             text=True, env=ros_env, timeout=60)
    chosen = subprocess.run([*cli, "--out", str(tmp_path / "fig"), "--run-id", "9"],
                            capture_output=True, text=True, env=ros_env, timeout=60)
    assert refused.returncode == 2 and "--run-id" in refused.stderr
    assert chosen.returncode == 0, chosen.stderr
    assert "plotted run 9 (--run-id); left out, as other runs': 13 episodes" in chosen.stderr
    assert (tmp_path / "fig" / "learning_curve.png").read_bytes().startswith(b"\x89PNG")


def test_plot_draws_the_helicopter_positions_visited(tmp_path):
    from builtin_interfaces.msg import Time

    from marl_ros.sims import make_domain

    env = make_domain("helicopter", noise_level=0.0)
    env.reset(seed=0)
    path = tmp_path / "heli.mcap"
    writer = RecordingWriter(path)
    channel = writer.add_topic("/sim0/pose", "geometry_msgs/msg/PoseStamped")
    visited = []
    for k in range(60):
        visited.append(np.array(env.world_position, float))
        pose = ifc.encode_pose(env.world_position, env.quaternion, Time(sec=k))
        writer.write(channel, 1_000_000 * (k + 1), serialize_message(pose))
        if env.step([3, 0, 1]).terminal:
            break
    writer.close()
    series = read_series(open_recording(path))
    assert np.allclose(series.positions["/sim0"][:, 1:], np.array(visited))
    (figure,) = plot_recording(path, tmp_path / "fig")
    assert figure.name == "positions.png" and figure.read_bytes().startswith(b"\x89PNG")
    with pytest.raises(UserError, match="nothing to plot"):
        other = tmp_path / "other.mcap"
        writer = RecordingWriter(other)
        writer.add_topic("/chatter", "std_msgs/msg/String")
        writer.close()
        plot_recording(other, tmp_path / "none")
