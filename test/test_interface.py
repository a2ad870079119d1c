"""The topic contract without a ROS graph: encode/decode round trips (as messages and as the
serialized bytes the nodes send), and a clear reason for every kind of malformed message."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout, String

from marl_ros.ros import messages, render, topics
from marl_ros.ros.records import MalformedMessage
from marl_ros.sims import make_domain

GRID = messages.ObservationSpec(("row", "col"), ("vertical", "horizontal"), (3, 3),
                                (("up", "stay", "down"), ("left", "stay", "right")))
ALL_LEGAL = [np.ones(3, bool), np.ones(3, bool)]


def grid_obs(**over: object) -> dict:
    args = dict(session=77, episode=2, step=5, terminal=False, truncated=False,
                state=np.array([5.0, 1.0]), rewards=np.array([-0.0005, -0.0005]),
                masks=ALL_LEGAL, substituted=[1])
    args.update(over)
    return args


def raw_msg(labels_sizes: list[tuple[str, int, int]], data: list[float],
            offset: int = 0) -> Float64MultiArray:
    msg = Float64MultiArray()
    msg.layout = MultiArrayLayout(dim=[MultiArrayDimension(label=label, size=size, stride=st_)
                                       for label, size, st_ in labels_sizes],
                                  data_offset=offset)
    msg.data = [float(x) for x in data]
    return msg


def grid_layout() -> list[tuple[str, int, int]]:
    msg = messages.ObservationEncoder(GRID).encode(**grid_obs())
    return [(d.label, d.size, d.stride) for d in msg.layout.dim]


def grid_data() -> list[float]:
    msg = messages.ObservationEncoder(GRID).encode(**grid_obs())
    return list(msg.data)


# ----- observation ---------------------------------------------------------------------------


def test_observation_round_trip_as_message_and_as_serialized_bytes():
    enc = messages.ObservationEncoder(GRID)
    msg = enc.encode(**grid_obs())
    raw = enc.serialize(**grid_obs())
    assert raw == serialize_message(msg)  # the fast path writes exactly what rclpy would
    for form in (msg, raw, raw):  # the second raw decode takes the cached-prefix path
        obs = messages.decode_observation(form, GRID)
        assert obs.key == (77, 2, 5) and not obs.terminal and not obs.truncated
        assert obs.state.tolist() == [5.0, 1.0]
        assert obs.rewards.tolist() == [-0.0005, -0.0005]
        assert obs.substituted.tolist() == [False, True]
        assert [m.tolist() for m in obs.masks] == [[True] * 3, [True] * 3]
        assert obs.spec.sub_action_names == ("vertical", "horizontal")
        assert obs.spec.sub_action_sizes == (3, 3)
        assert obs.spec.state_labels == ("row", "col")


def test_observation_layout_labels_describe_every_field():
    msg = messages.ObservationEncoder(GRID).encode(**grid_obs())
    labels = [d.label for d in msg.layout.dim]
    assert labels == ["header[session,episode,step,terminal,truncated]", "state[row,col]",
                      "reward[vertical,horizontal]", "substituted[vertical,horizontal]",
                      "mask.vertical[up,stay,down]", "mask.horizontal[left,stay,right]"]
    assert all(d.stride == d.size for d in msg.layout.dim)
    assert sum(d.size for d in msg.layout.dim) == len(msg.data)
    text = render.describe_multiarray(msg)
    assert "header: session=77  episode=2  step=5  terminal=0  truncated=0" in text
    assert "state: row=5  col=1" in text
    assert "mask.horizontal: left=legal  stay=legal  right=legal" in text


def test_repeated_mask_patterns_decode_to_the_same_read_only_arrays():
    enc = messages.ObservationEncoder(GRID)
    a = messages.decode_observation(enc.serialize(**grid_obs(step=1)), GRID)
    b = messages.decode_observation(enc.serialize(**grid_obs(step=2)), GRID)
    assert all(x is y for x, y in zip(a.masks, b.masks, strict=True))
    assert not a.masks[0].flags.writeable


def test_every_domain_observation_round_trips():
    for name, params in (("gridworld", {}), ("pst", {"n_uavs": 4}),
                         ("helicopter", {"heading": True})):
        env = make_domain(name, **params)
        spec = messages.ObservationSpec(tuple(env.state_labels), tuple(env.sub_action_names),
                                        tuple(env.sub_action_sizes),
                                        tuple(tuple(c) for c in env.sub_action_choices))
        enc = messages.ObservationEncoder(spec)
        state = env.reset(seed=1)
        result = env.step([0] * env.n_sub_actions)
        raw = enc.serialize(1, 0, 1, result.terminal, result.truncated, result.state,
                            result.rewards, env.valid_mask())
        obs = messages.decode_observation(raw, spec)
        assert obs.state.tolist() == result.state.tolist() and obs.state.shape == state.shape
        assert obs.rewards.tolist() == result.rewards.tolist()
        assert [m.tolist() for m in obs.masks] == [m.tolist() for m in env.valid_mask()]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(1, 5), min_size=1, max_size=5), st.integers(1, 8),
       st.integers(0, 2**52), st.integers(0, 10**6), st.integers(0, 10**6), st.booleans(),
       st.floats(-1e9, 1e9))
def test_observation_round_trip_property(sizes, dim, session, episode, step, terminal, value):
    names = tuple(f"a{i}" for i in range(len(sizes)))
    spec = messages.ObservationSpec(tuple(f"s{k}" for k in range(dim)), names, tuple(sizes))
    rng = np.random.default_rng(len(sizes) * 100 + dim)
    masks = [rng.random(s) < 0.5 for s in sizes]
    for m in masks:
        m[rng.integers(len(m))] = True
    state = np.full(dim, value)
    rewards = rng.normal(size=len(sizes))
    raw = messages.ObservationEncoder(spec).serialize(session, episode, step, terminal, False,
                                                      state, rewards, masks)
    obs = messages.decode_observation(raw)
    assert obs.key == (session, episode, step) and obs.terminal == terminal
    assert obs.state.tolist() == state.tolist() and obs.rewards.tolist() == rewards.tolist()
    assert [m.tolist() for m in obs.masks] == [m.tolist() for m in masks]
    assert obs.spec.sub_action_sizes == tuple(sizes)


def _bad(msg: object, expected: messages.ObservationSpec | None = GRID) -> MalformedMessage:
    with pytest.raises(MalformedMessage) as info:
        messages.decode_observation(msg, expected)
    assert info.value.reason  # a reason for people
    return info.value


def test_malformed_observation_layouts_are_named():
    layout = grid_layout()
    data = grid_data()
    assert _bad(raw_msg(layout[:-1], data[:-3])).kind == "layout"  # a mask missing
    err = _bad(raw_msg([("header", 5, 5)] + layout[1:], data[:-1]))
    assert err.kind == "length"
    wrong_stride = [layout[0], ("state[row,col]", 2, 4)] + layout[2:]
    assert "stride" in _bad(raw_msg(wrong_stride, data)).reason
    assert "data_offset" in _bad(raw_msg(layout, data, offset=1)).reason
    swapped = [layout[1], layout[0]] + layout[2:]
    assert "header, state, reward" in _bad(raw_msg(swapped, data)).reason
    bad_label = [layout[0], ("state{row}", 2, 2)] + layout[2:]
    assert "label" in _bad(raw_msg(bad_label, data)).reason
    names_count = [layout[0], ("state[row]", 2, 2)] + layout[2:]
    assert "names 1 elements" in _bad(raw_msg(names_count, data)).reason
    assert _bad(raw_msg([], [])).kind == "layout"
    assert _bad(raw_msg(layout, data[:-1])).kind == "length"
    assert _bad(raw_msg(layout, data + [1.0])).kind == "length"
    assert _bad(String(data="hi")).kind == "layout"
    assert "deserialize" in _bad(b"\x00\x01\x00\x00garbage").reason


def test_observation_with_another_shape_is_refused_against_the_stream():
    three = messages.ObservationSpec(("row", "col"), ("a", "b", "c"), (3, 3, 3))
    msg = messages.ObservationEncoder(three).encode(1, 0, 0, False, False, np.zeros(2), None,
                                                    [np.ones(3, bool)] * 3)
    assert "shape changed" in _bad(msg).reason
    assert messages.decode_observation(msg, None).spec.n_sub_actions == 3


@pytest.mark.parametrize("index, value, kind", [
    (0, math.nan, "non-finite"), (5, math.inf, "non-finite"), (7, -math.inf, "non-finite"),
    (2, 1.5, "value"), (1, -1.0, "value"), (0, 2.0**60, "value"), (3, 0.5, "value"),
    (4, 2.0, "value"), (9, 0.3, "value"), (11, 3.0, "value"),
])
def test_malformed_observation_values_are_named(index, value, kind):
    data = grid_data()
    data[index] = value
    assert _bad(raw_msg(grid_layout(), data)).kind == kind


def test_finite_values_whose_sum_overflows_are_not_refused_as_non_finite():
    """The finiteness check adds the values up and looks closer only when the sum is not
    finite: two huge finite entries overflow the sum but are valid; one NaN among huge
    entries is still named."""
    data = grid_data()
    data[5:7] = [1.7e308, 1.7e308]  # the state
    obs = messages.decode_observation(raw_msg(grid_layout(), data), GRID)
    assert obs.state.tolist() == [1.7e308, 1.7e308]
    data[7] = math.nan
    err = _bad(raw_msg(grid_layout(), data))
    assert err.kind == "non-finite" and "reward" in err.reason and "state" not in err.reason


def test_the_encoder_remembers_read_only_masks_only():
    """Masks are remembered by identity only when read-only (a domain's cached masks): a
    writable mask changed in place between two steps gives its new values."""
    enc = messages.ObservationEncoder(GRID)
    frozen = [np.array([True, False, True]), np.array([False, True, True])]
    for m in frozen:
        m.flags.writeable = False
    mine = [np.array([True, True, False]), np.array([True, False, False])]
    for masks in (frozen, mine, frozen):
        obs = messages.decode_observation(
            enc.serialize(1, 0, 0, False, False, np.zeros(2), None, masks), GRID)
        assert [m.tolist() for m in obs.masks] == [m.tolist() for m in masks]
    mine[0][:] = [False, False, True]
    obs = messages.decode_observation(
        enc.serialize(1, 0, 1, False, False, np.zeros(2), None, mine), GRID)
    assert obs.masks[0].tolist() == [False, False, True]


def test_terminal_and_truncated_together_and_empty_masks_are_refused():
    data = grid_data()
    data[3] = data[4] = 1.0
    assert "both terminal and truncated" in _bad(raw_msg(grid_layout(), data)).reason
    data = grid_data()
    data[11:14] = [0.0, 0.0, 0.0]
    assert "mask.vertical allows no index" in _bad(raw_msg(grid_layout(), data)).reason


# ----- command --------------------------------------------------------------------------------

NAMES, SIZES = ("vertical", "horizontal"), (3, 3)


def test_command_round_trip():
    enc = messages.CommandEncoder(NAMES)
    msg = enc.encode(9, 3, 4, [0, 2])
    raw = enc.serialize(9, 3, 4, np.array([0, 2]))
    assert raw == serialize_message(msg)
    for form in (msg, raw, raw):
        cmd = messages.decode_command(form, NAMES, SIZES)
        assert (cmd.key, cmd.actions) == ((9, 3, 4), [0, 2])
    assert [d.label for d in msg.layout.dim] == ["header[session,episode,step]",
                                                 "action[vertical,horizontal]"]
    assert "action: vertical=0  horizontal=2" in render.describe_multiarray(msg)


def test_command_without_element_names_is_accepted():
    msg = raw_msg([("header", 3, 3), ("action", 2, 2)], [1, 0, 0, 2, 1])
    assert messages.decode_command(msg, NAMES, SIZES).actions == [2, 1]


@pytest.mark.parametrize("data, kind, words", [
    ([1, 0, 0, 3, 0], "index", "'vertical' must be an integer in 0..2"),
    ([1, 0, 0, 0, -1], "index", "'horizontal'"),
    ([1, 0, 0, 0.5, 0], "index", "got 0.5"),
    ([1, 0, 0, math.nan, 0], "non-finite", "NaN"),
    ([math.inf, 0, 0, 0, 0], "non-finite", "NaN or infinite"),
    ([1, -2, 0, 0, 0], "value", "episode must be a non-negative integer"),
])
def test_malformed_command_values_are_named(data, kind, words):
    msg = raw_msg([("header[session,episode,step]", 3, 3), ("action[vertical,horizontal]", 2, 2)],
                  data)
    with pytest.raises(MalformedMessage) as info:
        messages.decode_command(msg, NAMES, SIZES)
    assert info.value.kind == kind and words in info.value.reason


def test_malformed_command_layouts_are_named():
    cases = [
        (raw_msg([("header", 3, 3), ("action", 3, 3)], [1, 0, 0, 0, 0, 0]), "length",
         "3 sub-action indices, this sim has 2"),
        (raw_msg([("action", 2, 2), ("header", 3, 3)], [0, 0, 1, 0, 0]), "layout",
         "must start with header, action"),
        (raw_msg([("header", 2, 2), ("action", 2, 2)], [0, 0, 0, 0]), "layout",
         "header has 2 elements"),
        (raw_msg([("header", 3, 3), ("action[up,down]", 2, 2)], [1, 0, 0, 0, 0]), "layout",
         "expected vertical, horizontal"),
        (raw_msg([("header", 3, 3), ("action", 2, 2), ("extra", 1, 1)], [1, 0, 0, 0, 0, 0]),
         "layout", "must be header, action"),
    ]
    for msg, kind, words in cases:
        with pytest.raises(MalformedMessage) as info:
            messages.decode_command(msg, NAMES, SIZES)
        assert info.value.kind == kind and words in info.value.reason, info.value.reason


# ----- Omega, statistics, episodes, sim_info, controls ------------------------------------------


def test_omega_is_a_proper_2d_array():
    omega = np.array([[0.6, 0.1], [0.1, 0.4]])
    msg = messages.encode_omega(omega, NAMES)
    d0, d1 = msg.layout.dim
    assert (d0.label, d0.size, d0.stride) == ("row[vertical,horizontal]", 2, 4)
    assert (d1.label, d1.size, d1.stride) == ("col[vertical,horizontal]", 2, 2)
    back, names = messages.decode_omega(deserialize_message(serialize_message(msg),
                                                            Float64MultiArray))
    assert back.tolist() == omega.tolist() and names == NAMES
    text = render.describe_multiarray(msg)
    assert text.splitlines()[1].split() == ["vertical:", "0.6", "0.1"]


def test_malformed_omega_is_refused():
    good = messages.encode_omega(np.eye(2) / 2, NAMES)
    bad_sym = messages.encode_omega(np.array([[0.5, 0.2], [0.0, 0.5]]), NAMES)
    nan = messages.encode_omega(np.array([[0.5, math.nan], [math.nan, 0.5]]), NAMES)
    flat = raw_msg([("omega", 4, 4)], [0.5, 0, 0, 0.5])
    strides = raw_msg([("row", 2, 2), ("col", 2, 2)], [0.5, 0, 0, 0.5])
    short = raw_msg([("row", 2, 4), ("col", 2, 2)], [0.5, 0, 0])
    assert messages.decode_omega(good)[0].tolist() == [[0.5, 0.0], [0.0, 0.5]]
    for msg, kind in ((bad_sym, "value"), (nan, "non-finite"), (flat, "layout"),
                      (strides, "layout"), (short, "length")):
        with pytest.raises(MalformedMessage) as info:
            messages.decode_omega(msg)
        assert info.value.kind == kind


def test_stats_and_episode_records_round_trip():
    values = {k: float(i) for i, k in enumerate(messages.STATS_FIELDS)}
    values["last_return"] = math.nan
    back = messages.decode_stats(messages.encode_stats(values))
    assert set(back) == set(messages.STATS_FIELDS) and math.isnan(back["last_return"])
    assert back["steps"] == 0.0 and back["streams"] == len(messages.STATS_FIELDS) - 1
    ep = {k: float(i) for i, k in enumerate(messages.EPISODE_FIELDS)}
    assert messages.decode_episode(messages.encode_episode(ep)) == ep
    with pytest.raises(MalformedMessage):
        messages.decode_stats(messages.encode_episode(ep))


def test_sim_info_requires_its_keys():
    info = {"domain": "gridworld", "session": 1, "gamma": 0.9, "episode_cap": 1000,
            "state_labels": ["row", "col"], "sub_action_names": list(NAMES),
            "sub_action_sizes": list(SIZES)}
    assert messages.decode_sim_info(messages.encode_sim_info(info)) == info
    for text, words in (("{", "not JSON"), ("[]", "JSON object"), ('{"domain": "x"}', "lacks"),
                        (messages.encode_sim_info(dict(info, gamma=2.0)).data, "gamma")):
        with pytest.raises(MalformedMessage) as err:
            messages.decode_sim_info(String(data=text))
        assert words in err.value.reason


def test_controls_and_pose():
    key, controls = messages.decode_controls(
        messages.encode_controls(4, 1, 7, [0.05, -0.2, 0.0, 0.3]))
    assert key == (4, 1, 7) and controls.tolist() == [0.05, -0.2, 0.0, 0.3]
    wrench = messages.encode_controls_wrench([0.05, -0.2, 0.0, 0.3], _stamp())
    assert (wrench.wrench.torque.x, wrench.wrench.torque.y, wrench.wrench.force.z) == \
        (0.05, -0.2, 0.3)
    pose = messages.encode_pose([1.0, 2.0, -3.0], [1.0, 0.0, 0.0, 0.0], _stamp())
    assert pose.header.frame_id == messages.POSE_FRAME and pose.pose.position.z == -3.0
    assert "position:" in render.message_to_text(pose)


def _stamp() -> object:
    from builtin_interfaces.msg import Time

    return Time(sec=1, nanosec=2)


# ----- names and bookkeeping ------------------------------------------------------------------


def test_topic_names_are_relative_and_specs_resolve_in_any_namespace():
    assert all(not t.name.startswith("/") for t in topics.TOPICS)
    assert len({t.name for t in topics.TOPICS}) == len(topics.TOPICS)
    assert topics.topic_spec("/sim3/observation") is topics.TOPIC_BY_NAME[topics.OBSERVATION]
    assert topics.topic_spec("omega").qos.durability == topics.LATCHED_QOS.durability
    assert topics.topic_spec("/chatter") is None
    assert topics.namespaced("", "command") == "command"
    assert topics.namespaced("/sim1", "command") == "/sim1/command"
    assert topics.namespaced("sim1/", "command") == "sim1/command"
    assert topics.namespaced("/", "command") == "/command"


def test_describe_shows_layouts_that_break_the_convention():
    text = render.describe_multiarray(raw_msg([("a", 2, 3)], [1, 2]))
    assert "not a record layout" in text and "data: [1, 2]" in text


def test_command_decoder_fast_path_checks_the_values_like_decode_command():
    enc = messages.CommandEncoder(NAMES)
    decoder = messages.CommandDecoder(NAMES, SIZES)
    first = decoder.decode(enc.serialize(9, 3, 4, [0, 2]))  # learns the layout
    again = decoder.decode(enc.serialize(9, 3, 5, [1, 1]))  # fast path
    assert (first.key, first.actions, again.key, again.actions) == \
        ((9, 3, 4), [0, 2], (9, 3, 5), [1, 1])
    for values, kind in (([0, 3], "index"), ([0.5, 0], "index"), ([math.nan, 0], "non-finite")):
        with pytest.raises(MalformedMessage) as info:
            decoder.decode(enc.serialize(9, 3, 6, values))
        assert info.value.kind == kind
    with pytest.raises(MalformedMessage) as info:  # another layout: the full checks
        decoder.decode(serialize_message(raw_msg([("header", 3, 3), ("action", 3, 3)],
                                                 [1, 0, 0, 0, 0, 0])))
    assert info.value.kind == "length"
    with pytest.raises(MalformedMessage):
        decoder.decode(enc.serialize(-1, 3, 6, [0, 0]))
