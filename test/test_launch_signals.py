"""`marl-ros launch` and its children as real processes over DDS: SIGINT, SIGTERM and SIGHUP to
launch stop everything cleanly (final checkpoint, summary, recording closed, no process left);
with `--respawn` a sim, the learner (from its checkpoint) and the recorder (into run_1.mcap)
that are killed with SIGKILL are restarted and the run finishes; without it a killed recorder
no longer stops the run. Runs that need not wait for each other run side by side, each on its
own ROS domain."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

from ros_helpers import cmdline, process_ids

from marl_ros.core.agent import Agent
from marl_ros.recording.mcap_io import open_recording
from marl_ros.recording.plot import plot_recording
from marl_ros.recording.transitions import read_transitions
from marl_ros.ros.procs import DomainLease, python_cmd, spawn, wait_for

START_TIMEOUT = 90.0  # a loaded machine takes long to start four Python processes
END_TIMEOUT = 120.0
# The respawned run's length: enough (a few seconds of lockstep) for the test to see the
# learner start and stop it before the run could end.
STEPS = 5000


class Launch:
    """One `marl-ros launch` run in `folder` (out/, its recording in rec/)."""

    def __init__(self, folder: Path, env: dict[str, str], *extra: str) -> None:
        self.folder, self.out, self.rec = folder, folder / "out", folder / "rec"
        self.rec.mkdir(parents=True)
        self.proc = spawn(python_cmd("marl_ros.cli", "launch", "--domain", "gridworld",
                                     "--out", str(self.out), "--record",
                                     str(self.rec / "run.mcap"), "--quiet", *extra),
                          env=env, stderr=subprocess.PIPE)

    def log(self, name: str) -> str:
        path = self.out / "logs" / f"{name}.log"
        return path.read_text() if path.exists() else ""

    def wait_log(self, name: str, text: str, count: int = 1) -> None:
        wait_for(lambda: self.log(name).count(text) >= count, START_TIMEOUT,
                 f"{text!r} in {name}.log")

    def child(self, module: str) -> int:
        """The pid of launch's running child that runs `module`."""
        found = [pid for pid in process_ids() if _parent(pid) == self.proc.pid
                 and module in cmdline(pid)]
        assert len(found) == 1, found
        return found[0]

    def kill_and_wait_for_restart(self, module: str) -> int:
        """SIGKILL the child running `module`; wait until launch has started another."""
        old = self.child(module)
        os.kill(old, signal.SIGKILL)
        return int(wait_for(lambda: next((p for p in process_ids() if _parent(p) == self.proc.pid
                                          and module in cmdline(p) and p != old), None),
                            START_TIMEOUT, f"a new {module}"))

    @contextlib.contextmanager
    def held(self, module: str) -> Iterator[None]:
        """The child running `module` stopped (SIGSTOP) meanwhile: lockstep makes no step, so
        the run cannot reach its last step while other children are killed and restarted,
        however fast the machine."""
        pid = self.child(module)
        os.kill(pid, signal.SIGSTOP)
        try:
            yield
        finally:
            os.kill(pid, signal.SIGCONT)

    def end(self) -> tuple[int, str, dict]:
        _, err = self.proc.communicate(timeout=END_TIMEOUT)
        return self.proc.returncode, err, json.loads((self.out / "summary.json").read_text())

    def leftovers(self) -> list[str]:
        """Processes still running that belong to this run."""
        return [cmdline(p) for p in process_ids() if str(self.folder) in cmdline(p)]

    def kill_all(self) -> None:
        """After a failure: nothing of this run may outlive the test."""
        for pid in [p for p in process_ids() if str(self.folder) in cmdline(p)]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=10)


def _parent(pid: int) -> int:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return -1


def test_sigint_sigterm_and_sighup_stop_everything_cleanly(tmp_path):
    signals = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    with contextlib.ExitStack() as stack:
        leases = [stack.enter_context(DomainLease()) for _ in signals]
        runs = [Launch(tmp_path / s.name, lease.env, "--steps", "1000000")
                for s, lease in zip(signals, leases, strict=True)]
        try:
            for run in runs:
                run.wait_log("learner", "learning gtd/mar on")
            for run, sig in zip(runs, signals, strict=True):
                os.kill(run.proc.pid, sig)  # to launch alone, as `kill` or `timeout` does
            ended = [run.end() for run in runs]
        finally:
            for run in runs:
                run.kill_all()
    for run, sig, (code, err, summary) in zip(runs, signals, ended, strict=True):
        assert code == 128 + sig, err
        assert summary["status"] == f"interrupted by {sig.name}"
        assert summary["exit_codes"] == {"recorder": 0, "learner": 0, "sim": 0}
        assert "stopped (SIGINT)" in run.log("learner")  # stopped as at the end of a run
        checkpoint = Agent.load(run.out / "checkpoint.npz")  # the final checkpoint
        assert checkpoint.total_steps == summary["final_stats"]["steps"]
        assert open_recording(run.rec / "run.mcap").verify()  # closed: complete, readable
        assert run.leftovers() == []


def test_dying_children_with_and_without_respawn(tmp_path):
    params = tmp_path / "params.yaml"
    params.write_text("/learner:\n  ros__parameters:\n    checkpoint_every: 300\n")
    with DomainLease() as lease_a, DomainLease() as lease_b:
        observed = Launch(tmp_path / "observer", lease_b.env, "--steps", "1500")
        respawned = None
        try:
            observed.wait_log("learner", "learning gtd/mar on")
            wait_for(lambda: (observed.rec / "run.mcap").stat().st_size > 4096, START_TIMEOUT,
                     "the recorder's first chunk on disk")  # something to keep
            observed_recorder = observed.child("marl_ros.recording.recorder")
            os.kill(observed_recorder, signal.SIGKILL)
            # started now: its STEPS must not be over by the time its learner is seen
            respawned = Launch(tmp_path / "respawn", lease_a.env, "--steps", str(STEPS),
                               "--respawn", "--params-file", str(params))
            respawned.wait_log("learner", "learning gtd/mar on")  # STEPS: time to get here
            with respawned.held("marl_ros.ros.learner_node"):
                respawned.kill_and_wait_for_restart("marl_ros.ros.sim_node")
            wait_for(lambda: (respawned.out / "checkpoint.npz").exists(), START_TIMEOUT,
                     "the first checkpoint")
            with respawned.held("marl_ros.ros.sim_node"):
                respawned.kill_and_wait_for_restart("marl_ros.ros.learner_node")
                respawned.wait_log("learner", "resumed from")
                respawned.kill_and_wait_for_restart("marl_ros.recording.recorder")
            ended = [respawned.end(), observed.end()]
        finally:
            if respawned is not None:
                respawned.kill_all()
            observed.kill_all()
    (code, err, summary), (observed_code, observed_err, observed_summary) = ended

    # --respawn: each restarted, the learner from its checkpoint; the run finished
    assert code == 0, err
    assert summary["status"] == "finished"
    assert [r["node"] for r in summary["restarts"]] == ["sim", "learner", "recorder"]
    assert all(r["exit_code"] == -signal.SIGKILL for r in summary["restarts"])
    assert summary["restarts"][1]["detail"] == f"resumed from {respawned.out / 'checkpoint.npz'}"
    assert Agent.load(respawned.out / "checkpoint.npz").total_steps == STEPS
    parts = [respawned.rec / "run.mcap", respawned.rec / "run_1.mcap"]
    assert summary["recording"]["parts"] == [str(p) for p in parts]
    assert summary["recording"]["stopped"] is None
    assert summary["recording"]["repaired"][0].startswith(f"repaired {parts[0]}")
    split = read_transitions(open_recording(parts))  # the split set: its parts, or its folder
    assert len(split) > 500 and split.counts == read_transitions(
        open_recording(respawned.rec)).counts
    # the run the recorder was told (both parts note it) is the one learned from
    assert (split.runs.run, split.runs.chosen_by) == (summary["run_id"], "noted by the recorder")
    assert tmp_path / "figures" / "learning_curve.png" in plot_recording(parts,
                                                                        tmp_path / "figures")
    assert respawned.leftovers() == []

    # no --respawn: the killed recorder does not stop the run; its file is repaired
    assert observed_code == 1, observed_err  # finished, but the recording stopped early
    assert observed_summary["status"] == "finished"
    assert observed_summary["final_stats"]["steps"] == 1500
    stopped = observed_summary["recording"]["stopped"]
    assert stopped.startswith(f"the recorder exited with status {-signal.SIGKILL} at ")
    assert "learning went on without recording" in stopped
    assert observed_summary["pids"]["recorder"] == [observed_recorder]
    assert open_recording(observed.rec / "run.mcap").message_count > 0  # repaired
    assert observed.leftovers() == []
