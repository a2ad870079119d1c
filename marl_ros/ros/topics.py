"""The topics of the contract: every topic name (relative, so that `-r __ns:=/sim3` moves a
sim's topics), message type and QoS profile, and the registry that tools (`marl-ros topic`, the
recorder, `marl-ros launch`) look them up in. No other module spells a topic name; `msg_docs/`
documents each topic (msg_docs/<name>.md)."""

from __future__ import annotations

from dataclasses import dataclass

from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64, Float64MultiArray, String

# ----- topic names -------------------------------------------------------------------------------

OBSERVATION = "observation"
COMMAND = "command"
SIM_INFO = "sim_info"
POSE = "pose"
CONTROLS = "controls"
CONTROLS_WRENCH = "controls_wrench"
OMEGA = "omega"
OMEGA_ABS_SUM = "omega_abs_sum"
LEARNER_STATS = "learner_stats"
EPISODES = "episodes"
RESET = "reset"

# ----- QoS ---------------------------------------------------------------------------------------

def reliable_qos(depth: int, latched: bool) -> QoSProfile:
    """Reliable keep-last-`depth`; transient local when `latched` (a late subscriber gets the
    last `depth` messages), else volatile. Every topic of the contract is reliable."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


#: observation and command: every message matters (lockstep waits for it). A writer drops what
#: leaves its history even if a reliable reader has not acknowledged it, so the depth is how far a
#: recorder may fall behind a fast lockstep loop (1000: about 0.3 s at 3,000 steps/s) before it
#: loses messages (it counts and reports them: `marl_ros.recording.recorder`).
STEP_QOS = reliable_qos(1000, latched=False)
#: the latest value is what counts, and a late subscriber gets it at once (Omega, sim_info).
LATCHED_QOS = reliable_qos(1, latched=True)
#: how the learner reads sim_info: latched like the writer, but a few samples deep, so that
#: another publisher on the topic cannot evict the sim's info before the executor takes it.
INFO_READER_QOS = reliable_qos(10, latched=True)
#: how the learner reads observations: reliable and keep-all, so that a flood of other messages
#: on the topic (garbage, a replay) cannot push a real one out of its queue before the executor
#: takes it (a lost final observation of an episode is never sent again; Fast DDS bounds a
#: keep-all reader's queue and holds the writers back instead of dropping).
OBSERVATION_READER_QOS = QoSProfile(history=HistoryPolicy.KEEP_ALL,
                                    reliability=ReliabilityPolicy.RELIABLE,
                                    durability=DurabilityPolicy.VOLATILE)
#: finished episodes: a late subscriber gets the recent ones (up to 1000) when it joins.
HISTORY_QOS = reliable_qos(1000, latched=True)
#: how `marl-ros launch` reads them: the same, keep-all (no flood pushes a real one out).
HISTORY_READER_QOS = QoSProfile(history=HistoryPolicy.KEEP_ALL,
                                reliability=ReliabilityPolicy.RELIABLE,
                                durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: statistics, pose and controls: a stream for people and plots.
STREAM_QOS = reliable_qos(100, latched=False)


@dataclass(frozen=True)
class TopicSpec:
    """One topic of the contract (see msg_docs/<name>.md)."""

    name: str  # relative name
    type_name: str  # ROS type, "pkg/msg/Type"
    msg_class: type
    qos: QoSProfile
    publisher: str
    subscribers: str
    rate: str
    summary: str

    @property
    def doc(self) -> str:
        """The page of msg_docs/ that documents this topic."""
        return f"msg_docs/{self.name}.md"


_F64MA = "std_msgs/msg/Float64MultiArray"

TOPICS: tuple[TopicSpec, ...] = (
    TopicSpec(OBSERVATION, _F64MA, Float64MultiArray, STEP_QOS, "sim", "learner",
              "one per sim step (lockstep: as fast as the learner answers; realtime: rate_hz), "
              "re-sent after resend_timeout without an answer",
              "what the learner needs after one step: ids, flags, state, rewards per "
              "sub-action, legal-index masks"),
    TopicSpec(COMMAND, _F64MA, Float64MultiArray, STEP_QOS, "learner", "sim",
              "one per observation that needs an action",
              "the composite action answering one observation: one index per sub-action"),
    TopicSpec(SIM_INFO, "std_msgs/msg/String", String, LATCHED_QOS, "sim", "learner",
              "once at start (transient local)",
              "JSON description of the simulator: domain, parameters, discount, sub-actions "
              "and what their indices mean, state labels"),
    TopicSpec(POSE, "geometry_msgs/msg/PoseStamped", PoseStamped, STREAM_QOS, "helicopter sim",
              "viewers, recorder", "one per helicopter step and reset",
              "the helicopter's position and orientation in the world (NED)"),
    TopicSpec(CONTROLS, _F64MA, Float64MultiArray, STREAM_QOS, "helicopter sim",
              "plots, recorder", "one per helicopter step",
              "the physical control values applied for a command"),
    TopicSpec(CONTROLS_WRENCH, "geometry_msgs/msg/WrenchStamped", WrenchStamped, STREAM_QOS,
              "helicopter sim", "plots, recorder", "one per helicopter step",
              "the same controls as a geometry_msgs view (torque = cyclic and rudder, force.z "
              "= collective)"),
    TopicSpec(OMEGA, _F64MA, Float64MultiArray, LATCHED_QOS, "learner", "anyone",
              "every publish_every learner steps, at start and at the end (transient local)",
              "the N x N relationship matrix Omega (2-D)"),
    TopicSpec(OMEGA_ABS_SUM, "std_msgs/msg/Float64", Float64, LATCHED_QOS, "learner", "anyone",
              "with omega", "the sum of |Omega| entries (the paper's Fig. 3)"),
    TopicSpec(LEARNER_STATS, _F64MA, Float64MultiArray, STREAM_QOS, "learner",
              "marl-ros launch, anyone", "stats_rate_hz (default 2 Hz) and at the end",
              "steps, episodes, steps per second, TD error, returns, rejected messages"),
    TopicSpec(EPISODES, _F64MA, Float64MultiArray, HISTORY_QOS, "learner",
              "marl-ros launch, anyone", "one per finished episode",
              "the return and length of each finished episode, per sim stream"),
    TopicSpec(RESET, _F64MA, Float64MultiArray, STEP_QOS, "TopicEnv (marl_ros.gym)",
              "sim (lockstep)", "one per Gymnasium reset() that needs a new episode, re-sent "
              "until answered",
              "ends the sim's current episode and starts the next, seeded if it says so"),
)

TOPIC_BY_NAME: dict[str, TopicSpec] = {t.name: t for t in TOPICS}


def topic_spec(topic: str) -> TopicSpec | None:
    """The spec of `topic` given relative (`observation`) or resolved in any namespace
    (`/sim1/observation`); None for topics that are not ours."""
    return TOPIC_BY_NAME.get(topic.rstrip("/").rsplit("/", 1)[-1])


def namespaced(namespace: str, topic: str) -> str:
    """`topic` under `namespace` ('' keeps it relative to the node's own namespace)."""
    namespace = namespace.strip()
    if not namespace or namespace == "/":
        return topic if namespace == "" else "/" + topic
    return namespace.rstrip("/") + "/" + topic
