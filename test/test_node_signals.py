"""A Ctrl-C pressed twice: the second signal, once a node's `finish` is done, is ignored while
the node and its process end (exit 0, outputs complete), never a death by SIGINT (-2) or an
abort in a destructor (-6). Real nodes over DDS: a lockstep sim and learner, and the recorder."""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest
from recording_helpers import Processes
from ros_helpers import start_learner, start_sim, wait_until

from marl_ros.core.agent import Agent
from marl_ros.recording.mcap_io import open_recording


def _twice(nodes: Processes, proc, first: int, second: int, finished: str) -> int:  # noqa: ANN001
    """`first`, then `second` once the log says `finished` (the node's finish is done); the
    exit status."""
    proc.send_signal(first)
    wait_until(lambda: finished in nodes.log(proc), 60, f"the node to log {finished!r}")
    proc.send_signal(second)
    return proc.wait(timeout=60)


def test_a_second_signal_after_finish_is_ignored(nodes, tmp_path):
    checkpoint, record = tmp_path / "learner.npz", tmp_path / "run.mcap"
    recorder = nodes.start("marl_ros.recording.recorder", "-o", str(record), "--topics",
                           "/observation", "/command", name="recorder")
    wait_until(lambda: "Subscribed to topic '/command'" in nodes.log(recorder), 60,
               "the recorder to subscribe")
    sim = start_sim(nodes, "gridworld", "seed:=1")
    learner = start_learner(nodes, "seed:=1", f"checkpoint:={checkpoint}")
    wait_until(lambda: "serving run" in nodes.log(learner), 60, "the learner to start")
    wait_until(lambda: "First message on '/command'" in nodes.log(recorder), 60,
               "the recorder to record")

    assert _twice(nodes, learner, signal.SIGINT, signal.SIGINT, "stopped (SIGINT)") == 0
    log = nodes.log(learner)
    assert f"checkpoint {checkpoint}" in log and "Traceback" not in log
    Agent.load(checkpoint)  # written whole
    assert _twice(nodes, sim, signal.SIGTERM, signal.SIGINT, "stopped after") == 0
    assert "Traceback" not in nodes.log(sim)
    assert _twice(nodes, recorder, signal.SIGINT, signal.SIGTERM, "Recorded ") == 0
    assert "Traceback" not in nodes.log(recorder)
    assert open_recording(record).topics["/command"].count > 0  # a complete file


_SIGNAL_IN_FINISH = """
import os, signal, sys
from marl_ros.ros.node_common import ManagedNode, run_node

class Node(ManagedNode):
    def __init__(self):
        super().__init__("signal_in_finish")
        self.stop("built")  # stop at once: straight to finish

    def finish(self):
        if sys.argv[1] == "after":
            self.log_summary("summary")
        os.kill(os.getpid(), signal.SIGINT)  # the second signal, inside finish
        signal.sigtimedwait([], 0)  # (a no-op system call: the handler runs by now)
        print("finish went on", flush=True)

sys.exit(run_node(Node, ["signal_in_finish"]))
"""


@pytest.mark.parametrize("when, code, went_on", [("before", 130, False), ("after", 0, True)])
def test_a_signal_inside_finish_is_ignored_once_the_summary_is_logged(ros_env, when, code,
                                                                      went_on):
    """Whoever reads the summary line may signal at once, while `finish` is still returning:
    from `log_summary` on the signal is ignored (exit 0, the rest of finish runs); before it,
    it cuts finish short (130)."""
    run = subprocess.run([sys.executable, "-c", _SIGNAL_IN_FINISH, when], env=ros_env,
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == code, run.stdout + run.stderr
    assert ("finish went on" in run.stdout) is went_on, run.stdout
    assert ("summary" in run.stderr) is (when == "after"), run.stderr
    assert "Traceback" not in run.stderr, run.stderr
