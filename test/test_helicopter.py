"""Helicopter hover: agreement with the straightforward RLPy port, hover trim, each terminal
condition, the terminal reward, the sub-action to control mapping and the heading variant."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from oracles.reference_helicopter import ReferenceHelicopter

from marl_ros.sims import make_domain
from marl_ros.sims.helicopter import MIN_QW, terminal_reason

# the spec's terminal cost per remaining step
CRASH_COST = (
    3 * 20.0**2 + 3 * 10.0**2 + 3 * (4 * math.pi) ** 2 + 1 - math.cos(math.radians(15)) ** 2
)


def fly_both(env, ref, actions, seed=0):
    """Step our domain and the reference side by side (resetting both when an episode ends);
    return the largest state difference and the number of steps compared."""
    env.reset(seed=seed)
    ref.reset(seed=seed)
    worst = 0.0
    for a in actions:
        res = env.step(a)
        r, s, terminal = ref.step(env.controls)
        assert res.terminal == terminal
        worst = max(worst, float(np.max(np.abs(res.state - s))))
        assert res.reward == pytest.approx(r, rel=1e-9, abs=1e-9)
        if res.done:
            env.reset()
            ref.reset()
    return worst


def greedy_actions(env, n_steps):
    """A one-step-greedy pilot (best of all 64 composites on the next reward): it keeps the
    helicopter up for hundreds of steps, so the comparison covers long episodes."""
    composites = [list(a) for a in itertools.product(range(4), repeat=env.n_sub_actions)]
    env.reset(seed=0)
    chosen = []
    for _ in range(n_steps):
        snap = env.snapshot()
        best = max(composites, key=lambda a: (env.restore(snap), env.step(a).reward)[1])
        env.restore(snap)
        if env.step(best).done:
            break
        chosen.append(best)
    return chosen


@settings(max_examples=6, deadline=None)
@given(
    st.lists(st.lists(st.integers(0, 3), min_size=3, max_size=3), min_size=300, max_size=300),
    st.integers(0, 2**32 - 1),
)
def test_matches_reference_without_noise_for_any_actions(actions, seed):
    env = make_domain("helicopter", noise_level=0.0)
    assert fly_both(env, ReferenceHelicopter(noise_level=0.0), actions, seed) < 1e-9


def test_matches_reference_over_a_long_episode():
    env = make_domain("helicopter", noise_level=0.0)
    actions = greedy_actions(env, 300)
    assert len(actions) == 300, "the greedy pilot should keep one episode going"
    assert fly_both(env, ReferenceHelicopter(noise_level=0.0), actions) < 1e-9


def test_matches_reference_with_noise_and_heading_given_the_same_seed():
    env = make_domain("helicopter", noise_level=1.0, heading=True)
    rng = np.random.default_rng(5)
    actions = rng.integers(0, 4, size=(300, 4)).tolist()
    assert fly_both(env, ReferenceHelicopter(noise_level=1.0), actions, seed=11) < 1e-9


def test_sub_actions_drive_their_controls():
    env = make_domain("helicopter")
    assert env.sub_action_names == ("forward", "sideways", "downward")
    assert env.sub_action_sizes == (4, 4, 4)
    assert env.levels == ((-0.2, -0.05, 0.05, 0.2),) * 2 + ((0.0, 0.15, 0.3, 0.5),)
    env.reset(seed=0)
    # controls: aileron, elevator, rudder, collective
    assert env.control_vector([0, 3, 2]).tolist() == [0.2, -0.2, 0.0, 0.3]
    env.step([3, 0, 1])
    assert env.controls.tolist() == [-0.2, 0.2, 0.0, 0.15]


def test_near_hover_trim_the_state_stays_near_zero():
    # trim collective 9.81 / 42.15 = 0.233 lies between the levels 0.15 and 0.3: the first sinks
    # slowly, the second climbs slowly, and the small alternating cyclic keeps the attitude level
    sink_rates = {}
    for collective in (1, 2):
        env = make_domain("helicopter", noise_level=0.0)
        env.reset(seed=0)
        for k in range(5):
            res = env.step([1 + k % 2, 2 - k % 2, collective])
            assert not res.terminal
            assert np.max(np.abs(res.state)) < 2.0, res.state
            assert np.max(np.abs(res.state[6:])) < 0.2, res.state
        sink_rates[collective] = res.state[5]
    assert 0 < sink_rates[1] < 2.0  # body w (down) positive: sinking
    assert -2.0 < sink_rates[2] < 0  # climbing
    # far from trim it is not near zero: with the collective at 0 it falls
    env = make_domain("helicopter", noise_level=0.0)
    env.reset(seed=0)
    for k in range(5):
        res = env.step([1 + k % 2, 2 - k % 2, 0])
    assert res.state[5] > 4.0


def fly_until_terminal(env, action_at, max_steps=600):
    for k in range(max_steps):
        res = env.step(action_at(k))
        if res.terminal:
            return res
    raise AssertionError("did not end")


def test_position_limit_ends_the_episode():
    # collective 0.15: slow sink (terminal velocity ~7 m/s < 10) until 20 m below the target
    env = make_domain("helicopter", noise_level=0.0)
    env.reset(seed=0)
    res = fly_until_terminal(env, lambda k: [1 + k % 2, 2 - k % 2, 1])
    assert terminal_reason(res.state, env.quaternion[0]) == "position"
    assert abs(res.state[2]) > 20.0
    assert np.all(np.abs(res.state[3:6]) <= 10.0)


def test_velocity_limit_ends_the_episode():
    env = make_domain("helicopter", noise_level=0.0)
    env.reset(seed=0)
    res = fly_until_terminal(env, lambda k: [1 + k % 2, 2 - k % 2, 0])  # collective 0: falls
    assert terminal_reason(res.state, env.quaternion[0]) == "velocity"
    assert res.state[5] > 10.0
    assert np.all(np.abs(res.state[0:3]) <= 20.0)


def test_orientation_limit_ends_the_episode():
    env = make_domain("helicopter", noise_level=0.0)
    env.reset(seed=0)
    res = fly_until_terminal(env, lambda k: [1, 3, 2])  # full aileron: rolls over
    assert terminal_reason(res.state, env.quaternion[0]) == "orientation"
    assert abs(env.quaternion[0]) < MIN_QW
    assert np.all(np.abs(res.state[0:9]) <= [20] * 3 + [10] * 3 + [4 * math.pi] * 3)


def test_angular_rate_limit_ends_the_episode():
    # The controls cannot spin the helicopter that fast, so start from a chosen state: a roll
    # rate that turns it by about one full revolution within the step (so the orientation is
    # back near level) and is still above 4 pi rad/s at its end.
    env = make_domain("helicopter", noise_level=0.0)
    env.reset(seed=0)
    snap = env.snapshot()
    snap["physics"]["state"][6] = 107.8
    env.restore(snap)
    res = env.step([1, 1, 2])
    assert res.terminal
    assert terminal_reason(res.state, env.quaternion[0]) == "angular rate"
    assert abs(env.quaternion[0]) >= MIN_QW


def test_terminal_rule_boundaries():
    zero = [0.0] * 12
    assert terminal_reason(zero, 1.0) is None
    for k, limit in enumerate([20.0] * 3 + [10.0] * 3 + [4 * math.pi] * 3):
        s = list(zero)
        s[k] = -limit  # limits are inclusive for staying alive
        assert terminal_reason(s, 1.0) is None
        s[k] = limit * (1 + 1e-12)
        assert terminal_reason(s, 1.0) == ("position", "velocity", "angular rate")[k // 3]
    assert terminal_reason(zero, math.cos(math.radians(15.01))) == "orientation"
    assert terminal_reason(zero, -math.cos(math.radians(14.99))) is None


def test_terminal_reward_formula_depends_on_the_crash_time():
    crashes = []
    for collective in (0, 1):  # a fast fall and a slow sink end at different steps
        env = make_domain("helicopter", noise_level=0.0)
        env.reset(seed=0)
        res = fly_until_terminal(env, lambda k, c=collective: [1 + k % 2, 2 - k % 2, c])
        t = env.steps
        assert res.reward == pytest.approx(-CRASH_COST * (6000 - t), rel=1e-12)
        assert np.allclose(res.rewards, res.reward / 3, rtol=1e-12)
        crashes.append(t)
    assert crashes[0] != crashes[1]


def test_non_terminal_reward_and_its_split():
    env = make_domain("helicopter", noise_level=1.0)
    env.reset(seed=3)
    for k in range(10):
        res = env.step([1 + k % 2, 2 - k % 2, 2])
        assert not res.terminal
        s = res.state
        assert res.reward == pytest.approx(-np.sum(s[:9] ** 2) - s[9] ** 2 - s[10] ** 2, rel=1e-12)
        third = -s[8] ** 2 / 3
        expected = [
            -(s[0] ** 2 + s[3] ** 2 + s[7] ** 2 + s[10] ** 2) + third,
            -(s[1] ** 2 + s[4] ** 2 + s[6] ** 2 + s[9] ** 2) + third,
            -(s[2] ** 2 + s[5] ** 2) + third,
        ]
        assert res.rewards == pytest.approx(expected, rel=1e-12)


def test_heading_adds_the_rudder_and_the_yaw_reward_goes_to_it():
    env = make_domain("helicopter", noise_level=0.0, heading=True)
    assert env.sub_action_names == ("forward", "sideways", "downward", "heading")
    assert env.sub_action_sizes == (4, 4, 4, 4)
    assert env.levels[3] == (-0.2, -0.05, 0.05, 0.2)
    env.reset(seed=0)
    res = env.step([1, 2, 2, 3])
    assert env.controls[2] == 0.2  # rudder
    assert res.state[8] > 0.05  # the rudder turns it: yaw rate r
    assert res.rewards[3] == -res.state[8] ** 2
    s = res.state
    assert res.rewards[2] == pytest.approx(-(s[2] ** 2 + s[5] ** 2), rel=1e-12)
    with pytest.raises(ValueError, match="'heading'"):
        env.step([1, 2, 2, 4])
    # without heading the rudder stays at 0 and the yaw rate stays 0 without noise
    env = make_domain("helicopter", noise_level=0.0)
    env.reset(seed=0)
    for _ in range(5):
        res = env.step([3, 0, 2])
        assert env.controls[2] == 0.0
        assert res.state[8] == 0.0


def test_pose_for_viewers():
    env = make_domain("helicopter", noise_level=0.0)
    env.reset(seed=0)
    assert env.world_position.tolist() == [0.0, 0.0, 0.0]
    assert env.quaternion.tolist() == [1.0, 0.0, 0.0, 0.0]
    for _ in range(5):
        env.step([1, 2, 0])  # collective 0: falls, world z is down
    assert env.world_position[2] > 0.5
    assert np.linalg.norm(env.quaternion) == pytest.approx(1.0, abs=1e-12)
