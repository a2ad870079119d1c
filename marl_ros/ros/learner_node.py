"""The learner node: a thin adapter between the topics of the contract (`marl_ros.ros.topics`,
`marl_ros.ros.messages`) and an `Agent` (`marl_ros.core.agent`), running any learner of
`marl_ros.core.learners` (default: relationship-regularized `gtd`, method `mar`).

    ros2 run marl_ros learner --ros-args -p algo:=gtd -p alpha:=0.1 -p checkpoint:=run.npz
    python -m marl_ros.ros.learner_node --ros-args -p sims:="['/sim0', '/sim1']"

It learns the number of sub-actions, their sizes and the state length from the first
observation, so it drives any simulator that speaks the topics (msg_docs/). The features and the
discount come from the sim's latched `sim_info` when `features:=auto` / `gamma:=-1.0` (the
defaults); a sim without `sim_info` gets Gaussian RBFs on its state and gamma 0.9, with a warning,
after `info_timeout` seconds.

Streams: `sims` lists the namespaces of the sims it serves ('' = its own namespace). Each
(namespace, sim session) stream gets its own `Agent` (its own current state and pending action),
and all of them share one learner: experience is pooled into one Theta and one Omega. With one
lockstep sim the sequence of calls is exactly the in-process runner's (`Agent.begin_episode` on
the first observation of an episode, `Agent.step` on each next one), so Theta, Omega and the
returns are bit-identical to `marl_ros.experiments.experiment.run_seed` with the same seeds.
A gtd or gq learner acts and learns through compiled kernels (`marl_ros.core.fast.steps`) once
they have loaded in the background (`compiled:=false`: never); the numbers are the same.

Which observation is acted on (per stream, lockstep; decided by
`marl_ros.ros.acceptance.StreamAcceptance`): the next step of the current episode, the
first step of a new episode, any step of a sim session it has not seen yet (a restarted sim, or
this learner restarted from a checkpoint: it joins the running episode without learning from the
gap). The same observation again (the sim re-sent it) gets the same command again. Anything else
(stale or unknown step ids, malformed messages, a different shape) is counted, logged once per
kind and never applied. In realtime mode any newer step of the current episode is acted on.
Lockstep never deadlocks: if a refused observation keeps coming the way a sim re-sends an
unanswered one (spaced by its resend_timeout) while nothing else is acted on, the learner joins
the sim's episode there.

Run identity (msg_docs/README.md): with `run_id` given (`marl-ros launch` gives every node of a
run the same), only observations of that run are acted on; unset (0), each stream adopts the
run id of the first sim acted on, and moves to another only as it re-joins a sim (a sim
restarted by hand: it keeps re-sending and nothing else comes), never to a replay into a live
run. A session not seen before is joined only once the stream's running session went quiet
(one sim per namespace; restarts are rate-limited). sim_info is kept per sim session: the first
valid one of a session wins, so a forged one cannot displace the sim's own. Every rejection is
counted by kind and logged at most once per kind every few seconds, with the counts.

Hyper-parameters and features: what is given (`-p`, `--params-file`) wins; the rest comes
from the recommended configuration of the sim's domain (`marl_ros/configs/<domain>.yaml`, as
`marl-ros launch` uses it, chosen from the domain in sim_info: `marl_ros.ros.domain_defaults`),
else the node's defaults. The start log says which value came from where, and the ROS
parameters show the values in use.

Checkpoints (`Agent.save` format, loadable with `Agent.load`): every `checkpoint_every` steps and
at the end (max_steps / max_episodes reached, SIGINT or SIGTERM). `resume_from` continues from a
checkpoint (or from an offline-learned agent file); its learner settings replace the parameters.
A checkpoint of another algorithm than the one given is refused at start; one of another
domain or shape than the sim's sim_info (or, without sim_info, its observations) is refused
before the first step, naming both shapes (exit status 2).

Runtime control (`marl_ros.ros.learner_control`, msg_docs/learner_control.md): the services
`~/save_checkpoint`, `~/set_learning` (false: deploy, the greedy policy without updates) and
`~/reset`, the runtime parameters (epsilon, alpha, the lambdas, publish_every, stats_rate_hz,
checkpoint_every), divergence as an error (updates stop, the last good Theta is kept, commands
go on), 'waiting for a sim' log lines, and a `/diagnostics` status.
"""

from __future__ import annotations

import collections
import json
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rclpy
from rclpy.duration import Duration
from std_msgs.msg import Float64, Float64MultiArray, String

from marl_ros.core.agent import Agent, make_agent
from marl_ros.core.features import FEATURE_NAMES, Features, domain_features
from marl_ros.core.learners import ALGOS, learner_params
from marl_ros.ros import messages, topics
from marl_ros.ros.acceptance import (
    DEFAULT_RESEND_TIMEOUT,
    HARMLESS_KINDS,
    Act,
    RejectionLog,
    Rejections,
    SessionState,
    StreamAcceptance,
    Verdict,
)
from marl_ros.ros.domain_defaults import learner_settings
from marl_ros.ros.identity import SimInfos, info_shape, resume_misfit
from marl_ros.ros.learner_control import LearnerControl, describe
from marl_ros.ros.node_common import ManagedNode, NodeParam, ParameterError, declare, run_node
from marl_ros.ros.procs import wait_for
from marl_ros.ros.records import MAX_RUN_ID, MalformedMessage

FALLBACK_GAMMA = 0.9
FINAL_ACK_TIMEOUT = 3.0  # s to let late subscribers get the last messages at the end
START_ACK_WAIT = Duration(seconds=0.02)  # per check of the start hold (wait_for_subscribers)
RECENT_RETURNS = 10

LEARNER_PARAMS = (
    NodeParam("algo", str, "gtd", "learner: gtd (Alg. 4), gq (Greedy-GQ), lspi (Alg. 3), lstdq",
              choices=ALGOS),
    NodeParam("seed", int, 0, "run seed (the learner's generator is stream 0 of it)", 0,
              2**32 - 1),
    NodeParam("features", str, "auto", "state features: auto (from the sim's sim_info, else "
              "rbf) or one of " + ", ".join(FEATURE_NAMES),
              choices=("auto", *FEATURE_NAMES)),
    NodeParam("features_params", str, "{}", "JSON object of feature parameters, e.g. "
              "{\"centers\": 7}"),
    NodeParam("gamma", float, -1.0, "discount; negative: the sim's (sim_info), else 0.9", -1.0,
              1.0),
    NodeParam("sims", list, [""], "namespaces of the sims served ('' = this node's own)"),
    NodeParam("mode", str, "lockstep", "lockstep: act on the next step only; realtime: act on "
              "the newest observation", choices=("lockstep", "realtime")),
    NodeParam("publish_every", int, 100, "publish Omega and sum|Omega| every this many steps",
              1),
    NodeParam("stats_rate_hz", float, 2.0, "learner_stats messages per second", 0.0, 100.0,
              low_open=True),
    NodeParam("checkpoint", str, "", "checkpoint file (.npz); '' = none"),
    NodeParam("checkpoint_every", int, 10000, "steps between checkpoints (0: only at the end)",
              0),
    NodeParam("resume_from", str, "", "checkpoint or agent file to continue from; '' = start "
              "fresh"),
    NodeParam("max_steps", int, 0, "stop after this many learning steps in total (0: never)",
              0),
    NodeParam("max_episodes", int, 0, "stop after this many finished episodes (0: never)", 0),
    NodeParam("wait_for_all_sims", bool, False, "act only once every namespace in sims has "
              "sent an observation (so that they start together)"),
    NodeParam("wait_for_subscribers", int, 0, "act only once the episodes topic and every "
              "command topic have this many subscribers that receive (marl-ros launch: its "
              "monitor or the sim, and the recorder)", 0, 1000),
    NodeParam("info_timeout", float, 5.0, "seconds to wait for sim_info when features or gamma "
              "are auto", 0.0, 60.0),
    NodeParam("compiled", bool, True, "act and learn in compiled code (gtd, gq) once its "
              "kernels have loaded in the background (`marl-ros compile` caches them); the "
              "Python path meanwhile, with the same numbers"),
    NodeParam("run_id", int, 0, "the run served: only its sims' observations are acted on "
              "(marl-ros launch gives each run its own); 0: each stream adopts its first sim's",
              0, MAX_RUN_ID),
)


@dataclass
class Session:
    """What the node keeps for one sim session (the payload of its `SessionState`): the
    session's Agent and the last command sent."""

    agent: Agent
    last_command: bytes | None = None  # serialized, re-sent if the sim re-sends


@dataclass
class Stream:
    """One served sim namespace: its command publisher, its sim_info, and the acceptance of
    its observations (per sim session)."""

    index: int
    namespace: str
    command_pub: Any
    acceptance: StreamAcceptance[Session]
    observation_topic: str = topics.OBSERVATION
    first_seen: float | None = None
    heard_at: float | None = None  # when an observation last came
    wait_log_at: float = 0.0  # quiet seconds at which 'waiting for a sim' is logged next
    steps: int = 0  # learning steps from this stream
    # the observation held while the learner waits to start, or for the sim_info it is built
    # from (taken when both were ready, the observation may come first)
    waiting: bytes | None = None
    waiting_key: tuple[int, int] = (0, 0)  # its (episode, step)
    infos: SimInfos = field(default_factory=SimInfos)  # sim_info per sim session
    info_checked: tuple[int, Any] | None = None  # (session, spec) last found to fit its info
    misfit_since: float | None = None  # resumed: since when no observation fits the learner

    @property
    def label(self) -> str:
        """The namespace for log lines."""
        return repr(self.namespace or "own namespace")


class LearnerNode(LearnerControl, ManagedNode):
    """Observation -> Agent -> command, for one or several sims; Omega, stats, checkpoints;
    runtime control and diagnostics (`LearnerControl`)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("learner", **kwargs)
        p = declare(self, LEARNER_PARAMS, describe=describe)
        self.p = p
        hyper_specs = learner_params(p["algo"])
        self.hyper = declare(self, hyper_specs, describe=describe)
        self.param_specs = {spec.name: spec for spec in (*LEARNER_PARAMS, *hyper_specs)}
        # what was given (-p, --params-file, or ros2 param set before the learner is built)
        # wins over the domain's recommended configuration
        self.given = set(getattr(self, "_parameter_overrides", {}))
        try:
            self.features_params = json.loads(p["features_params"])
            if not isinstance(self.features_params, dict):
                raise ValueError
        except ValueError:
            raise ParameterError(
                "parameter 'features_params' must be a JSON object, got "
                f"{p['features_params']!r}") from None
        self.mode = p["mode"]
        self._holding = p["wait_for_all_sims"] or p["wait_for_subscribers"] > 0
        self._probe_sent = False
        self.rejections = RejectionLog("observations")
        self.ignored = Rejections()  # harmless repeats (HARMLESS_KINDS), not rejections
        self._encoders: dict[int | None, messages.CommandEncoder] = {}  # by run id
        self.agent_template: Agent | None = None  # learner + features, once known
        self.spec: messages.ObservationSpec | None = None
        self.total_steps = 0
        self.total_episodes = 0
        self.last_return = math.nan
        self.recent_returns: collections.deque[float] = collections.deque(
            maxlen=RECENT_RETURNS)
        self._td_sum = 0.0
        self._td_count = 0
        self._stats_steps = 0
        self._stats_time = time.monotonic()
        self.started_at = time.monotonic()
        if p["resume_from"]:
            try:
                agent = Agent.load(p["resume_from"])
            except ValueError as err:
                raise ParameterError(f"parameter 'resume_from': {err}") from None
            self._check_resumed_algo(agent)
            self._adopt(agent.learner, agent.features)
            self.total_steps = int(agent.total_steps)
            self.total_episodes = int(agent.episodes)
            self.last_return = float(agent.last_episode_return)
            cfg = agent.learner.config()
            self.get_logger().info(
                f"resumed from {p['resume_from']}: {cfg['algo']}/{cfg['method']}, "
                f"{self.total_steps} steps, {self.total_episodes} episodes")
            # a checkpoint already at the end (the learner was killed after its last step)
            if p["max_steps"] and self.total_steps >= p["max_steps"]:
                self.stop("max_steps")
            elif p["max_episodes"] and self.total_episodes >= p["max_episodes"]:
                self.stop("max_episodes")

        self.omega_pub = self.create_publisher(Float64MultiArray, topics.OMEGA,
                                               topics.LATCHED_QOS)
        self.omega_sum_pub = self.create_publisher(Float64, topics.OMEGA_ABS_SUM,
                                                   topics.LATCHED_QOS)
        self.stats_pub = self.create_publisher(Float64MultiArray, topics.LEARNER_STATS,
                                               topics.STREAM_QOS)
        self.episodes_pub = self.create_publisher(Float64MultiArray, topics.EPISODES,
                                                  topics.HISTORY_QOS)
        namespaces = p["sims"] or [""]
        if len(set(namespaces)) != len(namespaces):
            raise ParameterError(f"parameter 'sims' lists a namespace twice: {namespaces}")
        self.streams = [self._serve(k, ns) for k, ns in enumerate(namespaces)]
        self._stats_timer = self.create_timer(1.0 / p["stats_rate_hz"], self._publish_stats)
        if self._holding:
            self._start_timer = self.create_timer(0.05, self._check_start)
        self.setup_control()
        if self.agent_template is not None:
            self.adopt_built(self.learner)
            self._publish_omega()
        run = f"run {p['run_id']}" if p["run_id"] else "run: each stream's first sim's"
        self.get_logger().info(
            f"learner {p['algo']}/{self.hyper['method']} seed {p['seed']}, {self.mode}, serving "
            f"{', '.join(repr(s) for s in namespaces)} ({run}); checkpoint "
            f"{p['checkpoint'] or '(none)'}")

    def _check_resumed_algo(self, agent: Agent) -> None:
        """ParameterError when the checkpoint's algorithm is not the one given."""
        cfg = agent.learner.config()
        for name, got in (("algo", cfg["algo"]), ("method", cfg["method"])):
            given = self.p.get(name, self.hyper.get(name))
            if name in self.given and given != got:
                raise ParameterError(
                    f"parameter 'resume_from': {self.p['resume_from']} is a checkpoint of "
                    f"{cfg['algo']}/{cfg['method']}, but {name}:={given} was given")

    def _serve(self, index: int, namespace: str) -> Stream:
        """The stream of the sim in `namespace`: its command publisher and subscriptions."""
        stream = Stream(
            index, namespace,
            self.create_publisher(Float64MultiArray, topics.namespaced(namespace, topics.COMMAND),
                                  topics.STEP_QOS),
            StreamAcceptance(lambda: Session(self.new_agent()),
                             realtime=self.mode == "realtime", run=self.p["run_id"] or None),
            observation_topic=topics.namespaced(namespace, topics.OBSERVATION))
        self.create_subscription(
            Float64MultiArray, stream.observation_topic,
            lambda msg: self._on_observation(stream, msg), topics.OBSERVATION_READER_QOS,
            raw=True)
        # raw: every payload is decoded here (and refused and counted if it must be)
        self.create_subscription(
            String, topics.namespaced(namespace, topics.SIM_INFO),
            lambda msg: self._on_info(stream, msg), topics.INFO_READER_QOS, raw=True)
        return stream

    # ----- building the learner -------------------------------------------------------------

    def _adopt(self, learner: Any, features: Features) -> None:
        self.learner = learner
        self.features = features
        self.agent_template = Agent(learner, features)

    def _create_learner(self, stream: Stream, obs: messages.Observation) -> bool:
        """Build features and learner from the first observation and sim_info (the domain's
        recommended configuration for what was not given); False while still waiting for
        sim_info."""
        p = self.p
        needs_info = p["features"] == "auto" or p["gamma"] < 0 or not set(self.hyper) <= \
            self.given
        info = stream.infos.get(obs.session, obs.run)
        if needs_info and info is None:
            now = time.monotonic()
            if stream.first_seen is None:
                stream.first_seen = now
            if now - stream.first_seen < p["info_timeout"]:
                return False  # the observation is kept until the sim_info (latched) comes
            self.get_logger().warning(
                f"no sim_info from {stream.label} after {p['info_timeout']:g} s: using rbf "
                f"features, gamma {FALLBACK_GAMMA} and the node's default hyper-parameters")
        gamma = p["gamma"] if p["gamma"] >= 0 else (
            float(info["gamma"]) if info is not None else FALLBACK_GAMMA)
        try:
            settings = learner_settings(
                info.get("domain") if info else None, p["algo"], learner_params(p["algo"]),
                self.hyper, self.given, p["features"], self.features_params, FEATURE_NAMES)
            features = self._features(obs.spec, info, settings.features,
                                      settings.features_params)
            hyper = dict(settings.hyper)
            agent = make_agent(p["algo"], hyper.pop("method"), features,
                               obs.spec.sub_action_sizes, gamma, p["seed"], **hyper)
        except ValueError as err:
            self.get_logger().error(f"cannot build the learner for {obs.spec.describe()}: {err}")
            self.exit_code = 1
            self.stop("error")
            return False
        self._adopt(agent.learner, agent.features)
        self.adopt_built(agent.learner)
        self.get_logger().info(
            f"learning {p['algo']}/{settings.hyper['method']} on {obs.spec.describe()}; "
            f"features {features.spec()} (F = {features.n_features}), gamma {gamma:g}; "
            f"settings {settings.summary()}")
        self._publish_omega()
        return True

    def _features(self, spec: messages.ObservationSpec, info: dict[str, Any] | None,
                  name: str, params: dict[str, Any]) -> Features:
        """The state features `name` with `params` (`features.domain_features`, as the
        in-process runner builds them), with the domain facts taken from the observations and
        sim_info."""
        grid_shape = (info["rows"], info["cols"]) if info and "rows" in info and "cols" in info \
            else None
        features = domain_features(name, params, state_dim=spec.state_dim,
                                   n_sub_actions=spec.n_sub_actions, grid_shape=grid_shape)
        if features.state_dim != spec.state_dim:
            raise ValueError(f"features {name!r} expect {features.state_dim} state entries, the "
                             f"sim sends {spec.state_dim}")
        return features

    # ----- messages ---------------------------------------------------------------------------

    def _reject(self, kind: str, reason: str, stream: Stream) -> None:
        """Count a refused message and log what RejectionLog says (the first of a kind, then
        a line per kind every few seconds at most); harmless repeats are counted apart."""
        if kind in HARMLESS_KINDS:
            self.ignored.add(kind)
            return
        line = self.rejections.note(kind, reason, time.monotonic(), f" on {stream.label}")
        if line is not None:
            self.get_logger().warning(line)

    def _on_info(self, stream: Stream, msg: Any) -> None:
        """Keep a sim_info for its session (SimInfos: the first valid one of a session wins);
        a resumed learner refuses a sim it cannot drive."""
        try:
            info = messages.decode_sim_info(msg)
        except MalformedMessage as err:
            self._reject("sim_info-" + err.kind, err.reason, stream)
            return
        acceptance = stream.acceptance
        refused = stream.infos.offer(info, acceptance.run, acceptance.sessions, self.spec)
        if refused is not None:
            self._reject(*refused, stream)
            return
        if self.p["resume_from"] and self.acted == 0 and self.agent_template is not None:
            misfit = resume_misfit(self.agent_template, *info_shape(info), info["domain"])
            if misfit is not None:
                self._refuse_resume(misfit)
                return
        if stream.waiting is not None and not self._holding and self._awaits_info():
            held, stream.waiting = stream.waiting, None
            self._on_observation(stream, held)

    def _awaits_info(self) -> bool:
        """Whether the learner is still to be built and waits for a sim_info to build it
        (`_create_learner` refused without stopping the node)."""
        return self.agent_template is None and self.stop_reason is None

    def _refuse_resume(self, why: str) -> None:
        """Stop before the first step: the resumed checkpoint cannot drive the sim."""
        self.get_logger().error(f"parameter 'resume_from': {self.p['resume_from']} cannot drive "
                                f"this sim: {why}; nothing was learned")
        self.exit_code = 2
        self.stop("resume_from does not fit the sim")

    def _on_observation(self, stream: Stream, msg: Any) -> None:
        """Decode, check run, sim_info, shape and session, then act as the stream's
        acceptance decides."""
        if self.stop_reason is not None:
            return
        try:
            obs = messages.decode_observation(msg)
        except MalformedMessage as err:
            self._reject(err.kind, err.reason, stream)
            return
        now = time.monotonic()
        refused = stream.acceptance.check_run(obs.run, obs.episode, obs.step, now)
        if refused is not None and refused.act is Act.REJECT:
            self._reject(refused.kind, refused.reason, stream)
            return
        stream.heard_at = now
        if not self._fits_info(stream, obs):
            return
        if self._holding:
            self._keep(stream, obs, msg)
            self._try_start()
            return
        if obs.spec is not self.spec and not self._shape_ok(stream, obs):
            if self._awaits_info():
                self._keep(stream, obs, msg)
            return
        refused = stream.acceptance.admit(obs.session, obs.episode, obs.step, now)
        if refused is not None:
            self._reject(refused.kind, refused.reason, stream)
            return
        state, restarted = stream.acceptance.session(obs.session)
        if restarted:
            self.get_logger().info(
                f"new sim session {obs.session} on {stream.label} (a restarted sim): joining "
                f"at episode {obs.episode} step {obs.step}")
        self._act(stream, state, obs, stream.acceptance.decide(state, obs.episode, obs.step,
                                                               now))

    @staticmethod
    def _keep(stream: Stream, obs: messages.Observation, msg: bytes) -> None:
        """Keep `msg` to act on later (at the start, or when its sim_info comes)."""
        key = (obs.episode, obs.step)
        # A lockstep sim re-sends one observation while nothing answers it: a later step is
        # not its (a forged or replayed copy, which would leave the stream stuck at a step the
        # sim never reaches); an earlier one is a restarted sim's.
        if stream.waiting is None or stream.acceptance.realtime or key <= stream.waiting_key:
            stream.waiting, stream.waiting_key = msg, key

    def _act(self, stream: Stream, state: SessionState[Session], obs: messages.Observation,
             verdict: Verdict) -> None:
        """Do what the stream's acceptance decided for `obs`."""
        if verdict.act is Act.STEP:
            self._step(stream, state, obs)
        elif verdict.act is Act.BEGIN:
            if verdict.kind and self.rejections.add(verdict.kind):  # a re-join
                self.get_logger().warning(
                    f"re-joining {stream.label} at episode {obs.episode} step {obs.step}: "
                    f"{verdict.reason}")
            self._begin(stream, state, obs)
        elif verdict.act is Act.RESEND:
            last_command = state.payload.last_command
            if last_command is not None:  # the sim re-sent: answer again, learn nothing
                stream.command_pub.publish(last_command)
        else:
            self._reject(verdict.kind, verdict.reason, stream)

    def _try_start(self) -> None:
        """End the hold of wait_for_all_sims / wait_for_subscribers when both are met, and act
        on the observations held meanwhile."""
        if not self._holding:
            return
        if self.p["wait_for_all_sims"] and any(s.waiting is None for s in self.streams):
            return
        wanted = self.p["wait_for_subscribers"]
        if wanted:
            publishers = [self.episodes_pub] + [s.command_pub for s in self.streams]
            if any(pub.get_subscription_count() < wanted for pub in publishers):
                return
            # Matched here does not yet mean that they receive: wait until the statistics
            # (published once for this) are acknowledged.
            if not self._probe_sent:
                self._probe_sent = True
                self._publish_stats()
            # Waiting a little (this thread: the statistics timer does not publish meanwhile)
            # lets them all be acknowledged; at once, a statistics rate of 50 Hz left one just
            # published unacknowledged at nearly every check, and the start held forever.
            if not self.stats_pub.wait_for_all_acked(START_ACK_WAIT):
                return
        self._holding = False
        self.get_logger().info("starting: every sim heard from and every subscriber there")
        for s in self.streams:
            held, s.waiting = s.waiting, None
            if held is not None:
                self._on_observation(s, held)

    def _fits_info(self, stream: Stream, obs: messages.Observation) -> bool:
        """An observation must have the shape its sim announced in the sim_info of its
        session (if it did)."""
        info = stream.infos.get(obs.session, obs.run)
        checked = stream.info_checked
        if info is None or (checked is not None and checked[0] == obs.session
                            and checked[1] is obs.spec):
            return True
        spec = obs.spec
        state_dim, sizes = info_shape(info)
        if spec.sub_action_sizes != sizes or spec.state_dim != state_dim:
            self._reject("layout", f"observation shape {spec.describe()} is not the one the "
                                   f"sim announced in sim_info (sub-action sizes {sizes}, "
                                   f"state of {state_dim})", stream)
            return False
        stream.info_checked = (obs.session, spec)
        return True

    def _shape_ok(self, stream: Stream, obs: messages.Observation) -> bool:
        """Learn the shape from the first observation; a later one of another shape is refused,
        unless nothing has been learned yet (then the learner is rebuilt for it: a malformed
        first message cannot lock out the real sim)."""
        if self.spec is not None and self.spec.same_shape(obs.spec):
            self.spec = obs.spec
            return True
        if self.agent_template is not None and self.spec is not None:
            if self.total_steps > 0 or self.p["resume_from"]:
                self._reject("layout", f"observation shape changed: {obs.spec.describe()}, "
                                       f"expected {self.spec.describe()}", stream)
                return False
            self.get_logger().warning(
                f"observation shape changed before anything was learned: rebuilding the "
                f"learner for {obs.spec.describe()}")
            self.agent_template = None
            for s in self.streams:
                s.acceptance.clear()
        if self.agent_template is None and not self._create_learner(stream, obs):
            return False
        return self._accept_spec(obs.spec, stream)

    def _accept_spec(self, spec: messages.ObservationSpec, stream: Stream) -> bool:
        learner = self.learner
        if (spec.sub_action_sizes != tuple(learner.sub_action_sizes)
                or spec.state_dim != self.features.state_dim):
            why = (f"observation shape {spec.describe()} does not fit the learner (sub-action "
                   f"sizes {learner.sub_action_sizes}, state of {self.features.state_dim})")
            self._reject("layout", why, stream)
            if self.p["resume_from"] and self.acted == 0:
                self._misfit(stream, spec)
            return False
        self.spec = spec
        self._encoders.clear()
        return True

    def _misfit(self, stream: Stream, spec: messages.ObservationSpec) -> None:
        """A resumed learner that has acted on nothing: when the observations of a sim (one
        without sim_info) keep not fitting it for info_timeout seconds, it stops."""
        now = time.monotonic()
        if stream.misfit_since is None:
            stream.misfit_since = now
        elif now - stream.misfit_since >= max(self.p["info_timeout"], 1.0):
            self._refuse_resume(resume_misfit(self.agent_template, spec.state_dim,
                                              spec.sub_action_sizes, None) or spec.describe())

    def _encoder(self, run: int | None) -> messages.CommandEncoder:
        """The command encoder of the current shape for run `run`."""
        encoder = self._encoders.get(run)
        if encoder is None:
            if len(self._encoders) >= 16:  # adopted runs come and go: stay bounded
                self._encoders.clear()
            encoder = self._encoders[run] = messages.CommandEncoder(self.spec.sub_action_names,
                                                                   run)
        return encoder

    def _send(self, stream: Stream, state: SessionState[Session], obs: messages.Observation,
              actions: np.ndarray) -> None:
        msg = self._encoder(obs.run).serialize(obs.session, obs.episode, obs.step, actions)
        state.payload.last_command = msg
        stream.command_pub.publish(msg)

    def _acted(self, stream: Stream, state: SessionState[Session], obs: messages.Observation,
               in_episode: bool) -> None:
        """Record that `obs` was acted on; say so when it gave the stream its run id."""
        acceptance = stream.acceptance
        previous = acceptance.run
        if acceptance.acted(state, obs.episode, obs.step, time.monotonic(), in_episode,
                            obs.run):
            if previous is None:
                self.get_logger().info(
                    f"{stream.label}: serving run {obs.run}, its first sim's (run_id not given; "
                    "give every node of a run -p run_id:=N to fix it)")
            else:
                self.get_logger().warning(
                    f"{stream.label}: run {previous} -> {obs.run}: the sim of run {obs.run} "
                    f"kept re-sending and nothing of run {previous} came (a sim restarted "
                    "without run_id)")
        self.acted += 1

    def _begin(self, stream: Stream, state: SessionState[Session],
               obs: messages.Observation) -> None:
        if obs.terminal or obs.truncated:
            # Joined at an episode's last observation (a fresh Agent after ~/reset, a
            # restart): the sim is already resetting, so an answer would only arrive stale.
            # Wait for the next episode's first observation.
            self._acted(stream, state, obs, in_episode=False)
            return
        agent = state.payload.agent
        self.attach_steps(agent)
        try:
            with np.errstate(over="ignore", invalid="ignore"):  # divergence is reported
                actions = agent.begin_episode(obs.state, obs.masks)
        except ValueError as err:
            self._reject("value", str(err), stream)
            return
        info = stream.infos.get(obs.session, obs.run)  # the sim's re-send period, if it says
        stream.acceptance.resend_timeout = float(
            (info or {}).get("resend_timeout", DEFAULT_RESEND_TIMEOUT))
        self._acted(stream, state, obs, in_episode=True)
        self._send(stream, state, obs, actions)

    def _step(self, stream: Stream, state: SessionState[Session],
              obs: messages.Observation) -> None:
        agent = state.payload.agent
        if not agent.in_episode:  # a new Agent (learning switched, reset, divergence): join
            self._begin(stream, state, obs)
            return
        self.attach_steps(agent)
        learning = self.updating
        steps = self.total_steps + 1
        last = learning and bool(self.p["max_steps"]) and steps >= self.p["max_steps"]

        def send_early(actions: np.ndarray) -> None:
            # The sim steps while this node learns; the update still finishes before the next
            # observation is handled (one executor thread), so results are unchanged.
            self._send(stream, state, obs, actions)

        try:
            # Overflow is not printed: the divergence check reports it once, as an error.
            with np.errstate(over="ignore", invalid="ignore"):
                actions = agent.step(obs.rewards, obs.state, obs.terminal, obs.truncated,
                                     obs.masks, on_next_action=None if last else send_early)
        except ValueError as err:
            self._reject("value", str(err), stream)
            return
        self._acted(stream, state, obs, in_episode=actions is not None)
        if learning:
            self._learned(stream, obs)
        if actions is None:
            self._episode_ended(stream, obs, agent)
        if last:
            self.stop("max_steps")
        elif self.p["max_episodes"] and self.total_episodes >= self.p["max_episodes"]:
            self.stop("max_episodes")

    def _learned(self, stream: Stream, obs: messages.Observation) -> None:
        """After a learning step: counters, the TD error statistics, the divergence check,
        Omega and checkpoints when due."""
        self.total_steps = steps = self.total_steps + 1
        stream.steps += 1
        td = self.learner.last_td_error.tolist()
        self._td_sum += sum(map(abs, td)) / len(td)
        self._td_count += 1
        self.check_divergence(obs.rewards, obs.state)
        if steps % self.p["publish_every"] == 0:
            self._publish_omega()
        every = self.p["checkpoint_every"]
        if every and steps % every == 0:
            self._save()

    def _episode_ended(self, stream: Stream, obs: messages.Observation,
                       agent: Agent) -> None:
        self.total_episodes += 1
        self.last_return = float(agent.last_episode_return)
        self.recent_returns.append(self.last_return)
        self.episodes_pub.publish(messages.encode_episode({
            "stream": stream.index, "session": obs.session, "episode": obs.episode,
            "length": agent.last_episode_steps, "return": self.last_return,
            "steps": self.total_steps, "run": obs.run,
        }))

    # ----- outputs ----------------------------------------------------------------------------

    def _publish_omega(self) -> None:
        omega = self.learner.omega
        names = (self.spec.sub_action_names if self.spec is not None
                 else tuple(f"a{i}" for i in range(omega.shape[0])))
        self.omega_pub.publish(messages.encode_omega(omega, names))
        self.omega_sum_pub.publish(Float64(data=float(np.abs(omega).sum())))

    def stats(self) -> dict[str, float]:
        """The learner_stats values (STATS_FIELDS); rates and TD error since the last call."""
        now = time.monotonic()
        dt = now - self._stats_time
        rate = (self.total_steps - self._stats_steps) / dt if dt > 0 else 0.0
        self._stats_time, self._stats_steps = now, self.total_steps
        td = self._td_sum / self._td_count if self._td_count else math.nan
        self._td_sum, self._td_count = 0.0, 0
        omega_sum = (float(np.abs(self.learner.omega).sum()) if self.agent_template is not None
                     else math.nan)
        return {
            "steps": self.total_steps, "episodes": self.total_episodes,
            "steps_per_second": rate, "td_error": td, "last_return": self.last_return,
            "mean_return": (float(np.mean(self.recent_returns)) if self.recent_returns
                            else math.nan),
            "omega_abs_sum": omega_sum, "rejected": self.rejections.total,
            "run": self.run_id(),
            "streams": sum(1 for s in self.streams if s.acceptance.sessions),
        }

    def run_id(self) -> float:
        """The run served: the one given, else the first stream's adopted one (NaN before)."""
        runs = [s.acceptance.run for s in self.streams if s.acceptance.run is not None]
        return float(self.p["run_id"] or (runs[0] if runs else math.nan))

    def _check_start(self) -> None:
        self._try_start()
        if not self._holding:
            self._start_timer.cancel()

    def _publish_stats(self) -> None:
        self.stats_pub.publish(messages.encode_stats(self.stats()))

    def _save(self) -> str | None:
        path = self.p["checkpoint"]
        if not path or self.agent_template is None:
            return None
        saver = Agent(self.learner, self.features)
        saver.total_steps = self.total_steps
        saver.episodes = self.total_episodes
        saver.last_episode_return = self.last_return
        saver.save(path)
        self._checkpoint_at = time.monotonic()
        return path

    def _restart_stats_timer(self) -> None:
        """learner_stats at the (changed) stats_rate_hz from now on."""
        self._stats_timer.cancel()
        self.destroy_timer(self._stats_timer)
        self._stats_timer = self.create_timer(1.0 / self.p["stats_rate_hz"],
                                              self._publish_stats)

    def finish(self) -> None:
        """The last Omega and stats (acknowledged, within a bound), the final checkpoint, and
        the summary log line."""
        if self.agent_template is not None:
            self._publish_omega()
            self._publish_stats()
        if rclpy.ok():  # let subscribers that joined late get the last messages (bounded)
            outputs = (self.episodes_pub, self.stats_pub, self.omega_pub, self.omega_sum_pub)
            try:
                wait_for(lambda: all(p.wait_for_all_acked(Duration(seconds=0))
                                     for p in outputs), FINAL_ACK_TIMEOUT,
                         "subscribers to acknowledge the last messages")
            except TimeoutError:
                pass
        path = self._save()
        theta_ok = self.agent_template is None or bool(np.all(np.isfinite(self.learner.theta)))
        per_stream = ", ".join(f"{s.label} {s.steps}" for s in self.streams)
        last = ("no episode finished" if math.isnan(self.last_return)
                else f"last return {self.last_return:.6g}")
        ignored = self.ignored.summary()
        self.log_summary(
            f"stopped ({self.stop_reason}) after {self.total_steps} steps in total (by this "
            f"process, per stream: {per_stream}), {self.total_episodes} episodes; {last}; "
            f"rejected observations: {self.rejections.summary()}; "
            f"{'' if ignored == 'none' else f'ignored repeats (harmless): {ignored}; '}"
            f"{'checkpoint ' + path if path else 'no checkpoint written'}"
            f"{'' if theta_ok else '; THETA NOT FINITE'}"
            f"{'' if self.diverged is None else f'; DIVERGED {self.diverged}'}")


def main(args: list[str] | None = None) -> int:
    """The `learner` executable (ROS arguments from `args` or sys.argv)."""
    return run_node(LearnerNode, args, prog="learner")


if __name__ == "__main__":
    sys.exit(main())
