"""The simulator nodes: a thin adapter between the topics of the contract
(`marl_ros.ros.topics`, `marl_ros.ros.messages`) and a domain of `marl_ros.sims` (which knows
nothing of ROS). `SimNode` does the stepping for every domain; one subclass per domain adds what
that domain tells besides (`HelicopterSimNode`: pose, controls and their wrench view).

    ros2 run marl_ros gridworld_sim --ros-args -p seed:=3 -p noise:=0.2 -r __ns:=/sim1
    python -m marl_ros.ros.sim_node pst --ros-args -p mode:=realtime -p rate_hz:=20.0

Stepping:

- `lockstep` (default): the sim steps only when the command for its current (session, episode,
  step) arrives, so a run is exactly the in-process loop. Without an answer for
  `resend_timeout` seconds (or when a new subscriber appears) it re-sends its current
  observation; nothing depends on which node starts first.
- `wait_for_subscribers` (default 0) holds the first observation until that many subscribers
  are matched (a learner and a recorder: the recording then starts with the run).
- `realtime`: a timer steps the domain at `rate_hz` with the newest command it has received
  (held until a newer one comes); until the first command arrives it only re-publishes the
  first observation. Every tick publishes exactly one observation: the tick after an episode
  ended resets the domain (no step) and publishes the new episode's first observation.

Seeding as the in-process runner (`marl_ros.core.agent`): the first episode calls
`reset(seed=seed)`, later ones `reset()`. In lockstep a reset request (the `reset` topic, sent
by `marl_ros.gym.TopicEnv`) for the current episode ends it at once and starts the next with
the request's seed, or continuing the generator without one (msg_docs/reset.md). When an
episode ends (terminal, or truncated at the domain's cap) the sim publishes the final
observation, resets and publishes the new episode's first observation (in lockstep at once, in
realtime at the next tick).

Run identity: the sim belongs to run `run_id` (given by `marl-ros launch` to every node of a
run; unset, 0, the sim draws a random one), announced in sim_info and in every observation's
header; a command that carries another run id is refused.

Bad commands (wrong layout or length, NaN or inf, indices out of range, another session or
run, stale or unknown step ids: `marl_ros.ros.acceptance.CommandAcceptance` decides) are
counted, logged once per kind (then at most a line per kind every few seconds, with the
counts) and never applied. A repeat of an answer already applied (the learner answered
the sim's re-send too) is harmless: ignored and counted apart. An index that is in
range but illegal in the current state is replaced by the domain's documented rule (PST: LOITER
if legal, else RETREAT), flagged in the observation's `substituted` field and counted.

Each sim publishes its status on `/diagnostics` once per second (msg_docs/diagnostics.md):
step rate, rejections by kind, and whether it waits for a learner.
"""

from __future__ import annotations

import secrets
import sys
import time
from typing import Any, ClassVar

import numpy as np
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.duration import Duration
from std_msgs.msg import Float64MultiArray, String

from marl_ros.ros import diagnostics, messages, topics
from marl_ros.ros.acceptance import (
    HARMLESS_KINDS,
    Act,
    CommandAcceptance,
    RejectionLog,
    Rejections,
    Verdict,
)
from marl_ros.ros.node_common import ManagedNode, NodeParam, ParameterError, declare, run_node
from marl_ros.ros.records import MAX_RUN_ID, MalformedMessage, new_run_id
from marl_ros.sims import DOMAINS, make_domain

SIM_PARAMS = (
    NodeParam("seed", int, 0, "run seed: the first episode calls reset(seed=seed)", 0,
              2**32 - 1),
    NodeParam("mode", str, "lockstep", "lockstep: step when the command arrives; realtime: "
              "step on a timer at rate_hz holding the last command",
              choices=("lockstep", "realtime")),
    NodeParam("rate_hz", float, 10.0, "steps per second in realtime mode", 0.0, 1000.0,
              low_open=True),
    NodeParam("resend_timeout", float, 0.5, "seconds without an answer before the current "
              "observation is sent again (lockstep)", 0.0, 60.0, low_open=True),
    NodeParam("wait_for_subscribers", int, 0, "hold the first observation until the "
              "observation topic has this many subscribers (e.g. 2: learner and recorder)", 0,
              1000),
    NodeParam("run_id", int, 0, "the run this sim belongs to (in sim_info and every "
              "observation; marl-ros launch gives each run its own); 0: a random one", 0,
              MAX_RUN_ID),
)
#: seconds without a command before the sim's diagnostics say it waits for a learner
WAITING_AFTER = 2.0


class SimNode(ManagedNode):
    """Publishes one observation per step of its domain (`DOMAIN`) and steps on commands.
    Subclasses add their domain's sim_info facts (`info_extras`) and extra topics
    (`_create_publishers`, `_published_reset`, `_published_step`)."""

    DOMAIN: ClassVar[str]

    def __init__(self, **kwargs: Any) -> None:
        domain_name = self.DOMAIN
        super().__init__(f"{domain_name}_sim", **kwargs)
        domain_params = declare(self, DOMAINS[domain_name].PARAMETERS)
        p = declare(self, SIM_PARAMS)
        try:
            self.env = make_domain(domain_name, **domain_params)
        except ValueError as err:
            raise ParameterError(str(err)) from None
        self.seed: int = p["seed"]
        self.mode: str = p["mode"]
        self.rate_hz: float = p["rate_hz"]
        self.resend_timeout: float = p["resend_timeout"]
        self.wait_for_subscribers: int = p["wait_for_subscribers"]
        self._holding = self.wait_for_subscribers > 0
        self._first_sent = False
        env = self.env
        self.names = tuple(env.sub_action_names)
        self.sizes = tuple(env.sub_action_sizes)
        self.spec = messages.ObservationSpec(tuple(env.state_labels), self.names, self.sizes,
                                             tuple(tuple(c) for c in env.sub_action_choices))
        self.run = p["run_id"] or new_run_id()
        self.encoder = messages.ObservationEncoder(self.spec, self.run)
        self.decoder = messages.CommandDecoder(self.names, self.sizes)
        # Differs on every start, so a learner tells a restarted sim from a stale message.
        self.session = secrets.randbits(48)
        self.acceptance = CommandAcceptance(self.session, realtime=self.mode == "realtime",
                                            run=self.run)
        self.rejections = RejectionLog("commands")
        self.ignored = Rejections()  # harmless repeats (HARMLESS_KINDS), not rejections
        self.substitutions = 0

        self.obs_pub = self.create_publisher(Float64MultiArray, topics.OBSERVATION,
                                             topics.STEP_QOS)
        self.info_pub = self.create_publisher(String, topics.SIM_INFO, topics.LATCHED_QOS)
        self._create_publishers()
        # raw: commands arrive serialized and are decoded by the contract's fast path
        self.cmd_sub = self.create_subscription(Float64MultiArray, topics.COMMAND,
                                                self._on_command, topics.STEP_QOS, raw=True)
        # raw: a payload that is no Float64MultiArray is refused and counted here
        self.create_subscription(Float64MultiArray, topics.RESET, self._on_reset,
                                 topics.STEP_QOS, raw=True)
        self._commanded_at: float | None = None  # when a command was last taken
        self._rate = diagnostics.RateMeter()
        self._diagnostics = diagnostics.DiagnosticsPublisher(self, self._report)
        self.info_pub.publish(messages.encode_sim_info(self._info()))

        self.steps_total = 0
        self._reset_due = False
        self._current: bytes | None = None  # the current observation, serialized
        self._published_at = 0.0
        self._subscribers = 0
        self._begin_episode(self.env.reset(seed=self.seed))
        if self.mode == "lockstep":
            self.create_timer(min(0.05, self.resend_timeout / 2), self._check_resend)
        else:
            self.create_timer(1.0 / self.rate_hz, self._tick)
        self.get_logger().info(
            f"{domain_name} sim, {self.mode}"
            f"{f' at {self.rate_hz:g} Hz' if self.mode == 'realtime' else ''}, seed "
            f"{self.seed}, run {self.run}{'' if p['run_id'] else ' (drawn: run_id not given)'}, "
            f"session {self.session}: {self.spec.describe()}; parameters {env.params}")

    def _info(self) -> dict[str, Any]:
        return sim_info(self.env, run=self.run, session=self.session, mode=self.mode,
                        rate_hz=self.rate_hz, seed=self.seed,
                        resend_timeout=self.resend_timeout)

    # ----- what a domain adds ---------------------------------------------------------------

    @staticmethod
    def info_extras(env: Any) -> dict[str, Any]:
        """The domain's own facts for sim_info (what a learner builds its features from)."""
        return {}

    def _create_publishers(self) -> None:
        """Publishers of the domain's own topics."""

    def _published_reset(self) -> None:
        """The domain's own messages after a reset (the observation is out)."""

    def _published_step(self, answered: tuple[int, int]) -> None:
        """The domain's own messages after the step answering (episode, step) `answered`."""

    # ----- publishing ---------------------------------------------------------------------

    def _publish(self, state: np.ndarray, rewards: np.ndarray | None, terminal: bool,
                 truncated: bool, substituted: list[int]) -> None:
        position = self.acceptance
        msg = self.encoder.serialize(self.session, position.episode, position.step, terminal,
                                     truncated, state, rewards, self.env.valid_mask(),
                                     substituted)
        self._current = msg
        self._published_at = time.monotonic()
        if not self._holding:
            self.obs_pub.publish(msg)

    def _begin_episode(self, state: np.ndarray) -> None:
        self.acceptance.begin_episode()
        self._publish(state, None, False, False, [])
        self._published_reset()

    def _advance(self, actions: list[int]) -> None:
        """One domain step with `actions`, its observation, and the next episode if it
        ended."""
        result = self.env.step(actions)
        answered = self.acceptance.stepped()
        self.steps_total += 1
        substituted = [s.sub_action for s in result.substituted]
        if substituted:
            self.substitutions += 1
            if self.substitutions == 1:
                what = ", ".join(f"{s.name} {s.requested} -> {s.applied}"
                                 for s in result.substituted)
                self.get_logger().warning(
                    f"illegal index replaced by the domain's rule ({what}); flagged in the "
                    "observation's 'substituted' field, further ones are only counted")
        self._publish(result.state, result.rewards, result.terminal, result.truncated,
                      substituted)
        self._published_step(answered)
        if result.terminal or result.truncated:
            self.acceptance.end_episode()
            if self.mode == "lockstep":
                self._begin_episode(self.env.reset())
            else:  # realtime: the next tick resets, so every tick publishes one observation
                self._reset_due = True

    # ----- commands -----------------------------------------------------------------------

    def _reject(self, verdict: Verdict) -> None:
        kind = verdict.kind
        if kind in HARMLESS_KINDS:
            self.ignored.add(kind)
            return
        line = self.rejections.note(kind, verdict.reason, time.monotonic())
        if line is not None and verdict.log is not None:
            log = self.get_logger().info if verdict.log == "info" else self.get_logger().warning
            log(line)

    def _on_command(self, msg: bytes) -> None:
        if self._holding:  # a command for the held first observation (see _release)
            self.rejections.add("early")
            return
        try:
            cmd = self.decoder.decode(msg)
        except MalformedMessage as err:
            self._reject(Verdict(Act.REJECT, err.kind, err.reason))
            return
        verdict = self.acceptance.decide(cmd.session, cmd.episode, cmd.step, cmd.actions,
                                         cmd.run)
        if verdict.act in (Act.ADVANCE, Act.HOLD):
            self._commanded_at = time.monotonic()
        if verdict.act is Act.ADVANCE:
            self._advance(cmd.actions)
        elif verdict.act is Act.REJECT:
            self._reject(verdict)
        # Act.HOLD: the realtime tick applies the held command

    def _on_reset(self, msg: bytes) -> None:
        """A reset request (msg_docs/reset.md): for the current episode of this session, in
        lockstep, the next episode starts now; a repeat of one already applied is ignored."""
        try:
            request = messages.decode_reset(msg)
        except MalformedMessage as err:
            self._reject(Verdict(Act.REJECT, err.kind, err.reason))
            return
        position = self.acceptance
        if self.mode != "lockstep" or self._holding:
            self._reject(Verdict(Act.REJECT, "reset-refused", "reset requests are taken in "
                                 "lockstep mode, after the start hold"))
        elif request.session != self.session:
            self._reject(Verdict(Act.REJECT, "session", f"reset for session {request.session}"
                                 f", this sim is session {self.session}"))
        elif request.episode < position.episode:  # our answer crossed a re-sent request
            self.ignored.add("duplicate")
        elif request.episode > position.episode:
            self._reject(Verdict(Act.REJECT, "unknown-step", f"reset of episode "
                                 f"{request.episode}, the sim is at episode {position.episode}"))
        else:
            position.end_episode()
            self._begin_episode(self.env.reset(seed=request.seed))

    # ----- timers -------------------------------------------------------------------------

    def _release(self) -> bool:
        """False while the start is held for `wait_for_subscribers`: until that many
        subscribers are matched, then until they have acknowledged the first observation (a
        subscriber may be matched here before it knows this publisher; the acknowledgement
        proves it receives). Commands that arrive meanwhile are dropped; the observation is
        sent again at the release, and the learner answers it again."""
        if not self._holding:
            return True
        if not self._first_sent:
            if self.obs_pub.get_subscription_count() < self.wait_for_subscribers:
                return False
            self._first_sent = True
            self.obs_pub.publish(self._current)
        if not self.obs_pub.wait_for_all_acked(Duration(seconds=0)):
            return False
        self._holding = False
        self.get_logger().info(f"{self.wait_for_subscribers} subscribers receive: starting")
        self._published_at = time.monotonic()
        self.obs_pub.publish(self._current)
        return True

    def _check_resend(self) -> None:
        if not self._release():
            return
        subscribers = self.obs_pub.get_subscription_count()
        new_subscriber = subscribers > self._subscribers
        self._subscribers = subscribers
        if self._current is not None and (
            new_subscriber or time.monotonic() - self._published_at >= self.resend_timeout
        ):
            self._published_at = time.monotonic()
            self.obs_pub.publish(self._current)

    def _tick(self) -> None:
        if not self._release():
            return
        if self._reset_due:
            self._reset_due = False
            self._begin_episode(self.env.reset())
            return
        held = self.acceptance.held
        if held is None:  # nobody has commanded yet: show the first observation
            if self._current is not None:
                self.obs_pub.publish(self._current)
            return
        self._advance(held)

    def _report(self) -> diagnostics.Report:
        """The sim's diagnostics: WARN while no learner has commanded for a while."""
        now = time.monotonic()
        quiet = None if self._commanded_at is None else now - self._commanded_at
        values: dict[str, object] = {
            "domain": self.env.name, "mode": self.mode, "run": self.run,
            "session": self.session,
            "steps": self.steps_total, "episode": self.acceptance.episode,
            "steps per second": self._rate.rate(self.steps_total),
            "seconds since the last command": "never commanded" if quiet is None else quiet,
            "rejected": self.rejections.total,
            **{f"rejected {k}": v for k, v in sorted(self.rejections.counts.items())},
            **{f"ignored {k} (harmless)": v for k, v in sorted(self.ignored.counts.items())},
            "substituted illegal indices": self.substitutions,
        }
        if self._holding:
            return diagnostics.WARN, (f"holding the first observation for "
                                      f"{self.wait_for_subscribers} subscribers"), values
        period = self.resend_timeout if self.mode == "lockstep" else 1.0 / self.rate_hz
        if quiet is None or quiet > max(WAITING_AFTER, 2 * period):
            since = "no command yet" if quiet is None else f"no command for {quiet:.0f} s"
            return diagnostics.WARN, f"waiting for a learner ({since})", values
        return diagnostics.OK, f"stepping, {values['steps per second']:.4g} steps/s", values

    def finish(self) -> None:
        """The summary log line: steps, rejected commands, ignored repeats, substituted
        indices."""
        ignored = self.ignored.summary()
        self.log_summary(
            f"stopped after {self.steps_total} steps in episode {self.acceptance.episode}; "
            f"rejected commands: {self.rejections.summary()}"
            f"{'' if ignored == 'none' else f'; ignored repeats (harmless): {ignored}'}"
            f"; substituted illegal indices: {self.substitutions}")


class GridworldSimNode(SimNode):
    """The GridWorld sim: sim_info tells the map's size (the learner's grid features)."""

    DOMAIN = "gridworld"

    @staticmethod
    def info_extras(env: Any) -> dict[str, Any]:
        """The map's rows and cols."""
        return {"rows": int(env.rows), "cols": int(env.cols)}


class PstSimNode(SimNode):
    """The PST sim: sim_info tells the number of UAVs."""

    DOMAIN = "pst"

    @staticmethod
    def info_extras(env: Any) -> dict[str, Any]:
        """The number of UAVs."""
        return {"n_uavs": int(env.n_uavs)}


class HelicopterSimNode(SimNode):
    """The helicopter sim: also publishes its pose (after every step and reset), the physical
    controls applied for each command and their wrench view; sim_info tells the control names
    and the levels each sub-action index stands for."""

    DOMAIN = "helicopter"

    @staticmethod
    def info_extras(env: Any) -> dict[str, Any]:
        """The control names and each sub-action index's levels."""
        return {"control_names": list(env.control_names),
                "levels": [list(lv) for lv in env.levels]}

    def _create_publishers(self) -> None:
        self.pose_pub = self.create_publisher(PoseStamped, topics.POSE, topics.STREAM_QOS)
        self.controls_pub = self.create_publisher(Float64MultiArray, topics.CONTROLS,
                                                  topics.STREAM_QOS)
        self.wrench_pub = self.create_publisher(WrenchStamped, topics.CONTROLS_WRENCH,
                                                topics.STREAM_QOS)

    def _published_reset(self) -> None:
        self._publish_pose()

    def _published_step(self, answered: tuple[int, int]) -> None:
        stamp = self.get_clock().now().to_msg()
        controls = self.env.controls
        self.controls_pub.publish(messages.encode_controls(self.session, *answered, controls,
                                                           self.run))
        self.wrench_pub.publish(messages.encode_controls_wrench(controls, stamp))
        self._publish_pose()

    def _publish_pose(self) -> None:
        stamp = self.get_clock().now().to_msg()
        self.pose_pub.publish(messages.encode_pose(self.env.world_position, self.env.quaternion,
                                                   stamp))


#: the sim node of every domain
SIM_NODES: dict[str, type[SimNode]] = {
    cls.DOMAIN: cls for cls in (GridworldSimNode, PstSimNode, HelicopterSimNode)}


def sim_info(env: Any, *, run: int, session: int, mode: str, rate_hz: float, seed: int,
             resend_timeout: float) -> dict[str, Any]:
    """The sim_info object (msg_docs/sim_info.md) a sim of domain `env` publishes, with its
    domain's own facts (`info_extras`)."""
    return {
        "domain": env.name, "run": run, "session": session, "params": env.params,
        "gamma": env.gamma, "episode_cap": env.episode_cap,
        "state_labels": list(env.state_labels),
        "sub_action_names": list(env.sub_action_names),
        "sub_action_sizes": list(env.sub_action_sizes),
        "sub_action_choices": [list(c) for c in env.sub_action_choices],
        "mode": mode, "rate_hz": rate_hz, "seed": seed, "resend_timeout": resend_timeout,
        "accepts_reset": mode == "lockstep", **SIM_NODES[env.name].info_extras(env),
    }


def main(domain: str, args: list[str] | None = None) -> int:
    """Run the sim node of `domain` (ROS arguments from `args` or sys.argv)."""
    if domain not in SIM_NODES:
        raise ValueError(f"unknown domain {domain!r}; valid: {', '.join(SIM_NODES)}")
    return run_node(SIM_NODES[domain], args, prog=f"{domain}_sim")


def main_gridworld() -> int:
    """The `gridworld_sim` executable."""
    return main("gridworld")


def main_pst() -> int:
    """The `pst_sim` executable."""
    return main("pst")


def main_helicopter() -> int:
    """The `helicopter_sim` executable."""
    return main("helicopter")


def main_cli() -> int:
    """`python -m marl_ros.ros.sim_node DOMAIN [--ros-args ...]`: the domain from the command
    line. `DOMAIN --help` lists that sim's parameters as `<domain>_sim --help` does; `--help`
    without a domain lists the domains (exit 0); anything else prints the usage (exit 2)."""
    from marl_ros.ros.node_common import non_ros_args

    rest = non_ros_args()
    named = [arg for arg in rest if arg not in ("-h", "--help")]
    if len(named) == 1 and named[0] in DOMAINS:
        return main(named[0])
    usage = f"usage: python -m marl_ros.ros.sim_node {{{','.join(DOMAINS)}}} [--ros-args ...]"
    if len(named) < len(rest):  # -h/--help
        print("\n".join([
            usage, "", "Runs the sim node of one domain, as its executable does. Domains:",
            *(f"  {name:<12}{name}_sim" for name in DOMAINS), "",
            "`<domain>_sim --help` (or `python -m marl_ros.ros.sim_node DOMAIN --help`) lists",
            "that sim's parameters."]))
        return 0
    print(usage, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main_cli())
