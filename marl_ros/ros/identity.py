"""Run identity (msg_docs/README.md, Run identity): which sim_info belongs to which sim session
of a stream, whether a checkpoint fits the sim it is to drive, and whether another service
already uses the topics a `marl-ros launch` run is about to use.

- `SimInfos`: the sim_info of each session of one stream. The first valid one of a session is
  kept; a later, different one for that session is refused (a forged sim_info cannot displace
  the run's own sim's), as is one of another run than the stream's, and one that does not
  describe the observations already acted on. Bounded: the oldest info of a session that is
  not being followed goes first.
- `resume_misfit`: why a checkpoint (`resume_from`) cannot drive a sim, naming both shapes.
- `LaunchLock` and `other_service`: `marl-ros launch` refuses to start on a graph (domain id
  and namespace) that another service uses: another launch of this machine holds the lock;
  anything else is heard on the run's topics within a discovery window.
"""

from __future__ import annotations

import collections
import fcntl
import os
import tempfile
import time
from collections.abc import Callable, Collection
from pathlib import Path
from typing import IO, Any

from marl_ros.ros.messages import ObservationSpec

#: sim_info objects kept per stream (one per sim session; a flood of forged ones evicts only
#: those of sessions that are not followed)
MAX_INFOS_PER_STREAM = 8
#: seconds `marl-ros launch` listens for another service before it starts, and how much longer
#: it waits for a message from publishers it sees (those of a killed run linger in the graph
#: for a while and never send)
DISCOVERY_WINDOW = 1.0
LIVENESS_WINDOW = 1.5
_LOCK_DIR = Path(tempfile.gettempdir()) / "marl_ros_launch"


def info_shape(info: dict[str, Any]) -> tuple[int, tuple[int, ...]]:
    """(state length, sub-action sizes) a (valid) sim_info announces."""
    return len(info["state_labels"]), tuple(info["sub_action_sizes"])


class SimInfos:
    """The sim_info of each sim session of one stream (see the module's docstring)."""

    def __init__(self, max_infos: int = MAX_INFOS_PER_STREAM) -> None:
        self.max_infos = max_infos
        self.by_session: collections.OrderedDict[int, dict[str, Any]] = \
            collections.OrderedDict()

    def get(self, session: int, run: int | None) -> dict[str, Any] | None:
        """The sim_info of `session` of run `run` (None: there is none)."""
        info = self.by_session.get(session)
        if info is None or info.get("run") not in (None, run):
            return None
        return info

    def offer(self, info: dict[str, Any], stream_run: int | None,
              followed: Collection[int], spec: ObservationSpec | None) -> tuple[str, str] | None:
        """Keep `info` (a valid sim_info); None when kept or already known, else the
        (kind, reason) of its refusal. `stream_run`: the stream's run id (None while not
        known); `followed`: the sessions acted on; `spec`: the shape of what was acted on."""
        session, run = info["session"], info.get("run")
        if stream_run is not None and run is not None and run != stream_run:
            return "sim_info-run", (f"sim_info of run {run} (session {session}), this stream "
                                    f"serves run {stream_run}")
        known = self.by_session.get(session)
        if known is not None:
            if known == info:
                return None  # the same again (a late subscriber's latched copy)
            return "sim_info-conflict", (f"a second, different sim_info for session {session}; "
                                         "the first one stays")
        if session in followed and spec is not None and \
                info_shape(info) != (spec.state_dim, spec.sub_action_sizes):
            return "sim_info-conflict", (f"sim_info of session {session} announces a state of "
                                         f"{info_shape(info)[0]} and sub-action sizes "
                                         f"{info_shape(info)[1]}, its observations acted on "
                                         f"are {spec.describe()}")
        while len(self.by_session) >= self.max_infos:
            stale = next((s for s in self.by_session if s not in followed), None)
            if stale is None:
                break
            del self.by_session[stale]
        self.by_session[session] = info
        return None


def resume_misfit(agent: Any, state_dim: int, sizes: tuple[int, ...],
                  domain: str | None) -> str | None:
    """Why the checkpoint's `agent` cannot drive a sim with a state of `state_dim` entries and
    sub-actions of `sizes` (of `domain`, when known), naming both shapes; None if it fits."""
    learner, features = agent.learner, agent.features
    own = (features.state_dim, tuple(int(n) for n in learner.sub_action_sizes))
    name = features.spec()["name"]
    other_domain = domain is not None and name in _DOMAIN_FEATURES and name != domain
    if own == (state_dim, tuple(sizes)) and not other_domain:
        return None
    cfg = learner.config()
    where = f"{domain}: " if domain else ""
    return (f"it is a {cfg['algo']}/{cfg['method']} checkpoint for a state of {own[0]} and "
            f"sub-action sizes {own[1]} (features {name}); the sim is {where}a state of "
            f"{state_dim} and sub-action sizes {tuple(sizes)}")


#: features that belong to one domain (their name is the domain's)
_DOMAIN_FEATURES = ("gridworld", "pst", "helicopter")


class LaunchLock:
    """An exclusive lock on (ROS_DOMAIN_ID, namespace) among the `marl-ros launch` runs of this
    machine, held while the run lasts (released by the OS if the process dies)."""

    def __init__(self, domain_id: str, namespace: str) -> None:
        _LOCK_DIR.mkdir(parents=True, exist_ok=True)
        name = f"{domain_id}{namespace.replace('/', '_') or '_'}.lock"
        self.path = _LOCK_DIR / name
        self._handle: IO[str] | None = open(self.path, "a+")  # noqa: SIM115 - held while run
        try:
            fcntl.flock(self._handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._handle.seek(0)
            self.holder = self._handle.read().strip() or "another process"
            self._handle.close()
            self._handle = None
            return
        self.holder = ""
        self._handle.truncate(0)
        self._handle.write(f"pid {os.getpid()}\n")
        self._handle.flush()

    @property
    def held(self) -> bool:
        """Whether this process holds the lock (False: `holder` does)."""
        return self._handle is not None

    def release(self) -> None:
        """Give the lock back (safe to call twice)."""
        if self._handle is not None:
            fcntl.flock(self._handle, fcntl.LOCK_UN)
            self._handle.close()
            self._handle = None


#: topics another service is heard on: what a running sim or learner publishes by itself
#: (latched, or at a steady rate). The step topics are only looked at, not subscribed to: a
#: held sim or learner would count this check among the subscribers it waits for.
_HEARD_ON = ("sim_info", "omega", "learner_stats", "episodes")


def another_service(context: Any, topics: list[str]) -> str:
    """What another service does on `topics` (a run's resolved topic names), found from
    `context` within the discovery window: '' when nothing is there, else what was heard.
    Publishers seen on the topics that send nothing within the liveness window belong to a
    run that was killed (the graph keeps them for a while): they do not count."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from marl_ros.ros.topics import topic_spec

    node = Node("_marl_ros_launch_check", context=context, start_parameter_services=False,
                enable_rosout=False)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    heard: set[str] = set()
    try:
        for topic in topics:
            spec = topic_spec(topic)
            if spec is not None and spec.name in _HEARD_ON:
                node.create_subscription(spec.msg_class, topic,
                                         lambda _raw, topic=topic: heard.add(topic), spec.qos,
                                         raw=True)
        return _listen(node, lambda: executor.spin_once(timeout_sec=0.02), topics, heard)
    finally:
        node.destroy_node()
        executor.shutdown()


def _listen(node: Any, spin: Callable[[], None], topics: list[str], heard: set[str]) -> str:
    """Spin until something is heard (what), or the discovery window ends with nothing seen,
    or the liveness window ends after publishers were seen that sent nothing ('')."""
    deadline = time.monotonic() + DISCOVERY_WINDOW
    seen_publishers = False
    while time.monotonic() < deadline:
        spin()
        if heard:
            return f"it publishes {', '.join(sorted(heard))}"
        if not seen_publishers and any(node.count_publishers(t) for t in topics):
            seen_publishers = True
            deadline = max(deadline, time.monotonic() + LIVENESS_WINDOW)
    return ""
