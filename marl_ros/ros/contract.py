"""The topic contract in one namespace, for code that speaks all of it (the recorder, replay,
plots, offline learning, `marl-ros launch`, benchmarks) or a simulator written against it:

    from marl_ros.ros import contract as ifc
    ifc.decode_observation(msg); ifc.topic_spec("/sim1/observation").qos

This module only gathers; each part is defined in its own module:

- `marl_ros.ros.topics`: topic names, QoS profiles, the TopicSpec registry;
- `marl_ros.ros.records`: the self-describing record layout and its generic codec;
- `marl_ros.ros.messages`: the codecs of each topic's messages;
- `marl_ros.ros.render`: readable text of messages (`marl-ros topic echo`);
- `marl_ros.ros.acceptance`: which messages the nodes act on, and the rejection counts;
- the message classes of std_msgs and geometry_msgs the topics use.

The nodes import the parts they use directly.
"""

from __future__ import annotations

from geometry_msgs.msg import PoseStamped, WrenchStamped
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension, MultiArrayLayout, String

from marl_ros.ros.acceptance import Rejections
from marl_ros.ros.messages import (
    CMD_HEADER,
    CONTROL_NAMES,
    EPISODE_FIELDS,
    MASK_PREFIX,
    OBS_HEADER,
    POSE_FRAME,
    SIM_INFO_KEYS,
    STATS_FIELDS,
    Command,
    CommandDecoder,
    CommandEncoder,
    Observation,
    ObservationEncoder,
    ObservationSpec,
    decode_command,
    decode_controls,
    decode_episode,
    decode_observation,
    decode_omega,
    decode_sim_info,
    decode_stats,
    encode_controls,
    encode_controls_wrench,
    encode_episode,
    encode_omega,
    encode_pose,
    encode_sim_info,
    encode_stats,
)
from marl_ros.ros.records import Field, MalformedMessage, Record, parse_label, read_record
from marl_ros.ros.render import describe_multiarray, message_to_text
from marl_ros.ros.topics import (
    COMMAND,
    CONTROLS,
    CONTROLS_WRENCH,
    EPISODES,
    HISTORY_QOS,
    INFO_READER_QOS,
    LATCHED_QOS,
    LEARNER_STATS,
    OBSERVATION,
    OMEGA,
    OMEGA_ABS_SUM,
    POSE,
    SIM_INFO,
    STEP_QOS,
    STREAM_QOS,
    TOPIC_BY_NAME,
    TOPICS,
    TopicSpec,
    namespaced,
    topic_spec,
)

__all__ = [
    # topics
    "COMMAND", "CONTROLS", "CONTROLS_WRENCH", "EPISODES", "HISTORY_QOS", "INFO_READER_QOS",
    "LATCHED_QOS", "LEARNER_STATS", "OBSERVATION", "OMEGA", "OMEGA_ABS_SUM", "POSE", "SIM_INFO",
    "STEP_QOS", "STREAM_QOS", "TOPIC_BY_NAME", "TOPICS", "TopicSpec", "namespaced", "topic_spec",
    # message classes
    "Float64", "Float64MultiArray", "MultiArrayDimension", "MultiArrayLayout", "PoseStamped",
    "String", "WrenchStamped",
    # records
    "Field", "MalformedMessage", "Record", "parse_label", "read_record",
    # messages
    "CMD_HEADER", "CONTROL_NAMES", "EPISODE_FIELDS", "MASK_PREFIX", "OBS_HEADER", "POSE_FRAME",
    "SIM_INFO_KEYS", "STATS_FIELDS", "Command", "CommandDecoder", "CommandEncoder", "Observation",
    "ObservationEncoder", "ObservationSpec", "decode_command", "decode_controls",
    "decode_episode", "decode_observation", "decode_omega", "decode_sim_info", "decode_stats",
    "encode_controls", "encode_controls_wrench", "encode_episode", "encode_omega", "encode_pose",
    "encode_sim_info", "encode_stats",
    # render
    "describe_multiarray", "message_to_text",
    # acceptance
    "Rejections",
]
