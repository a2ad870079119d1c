"""A Ctrl-C pressed twice: the second signal, once a node's `finish` is done, is ignored while
the node and its process end (exit 0, outputs complete), never a death by SIGINT (-2) or an
abort in a destructor (-6). Real nodes over DDS: a lockstep sim and learner, and the recorder."""

from __future__ import annotations

import signal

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
