"""PST rules: fuel burn, refuel, repair, failure rates (statistical, 6-sigma binomial bounds) and
the order of the random draws, crash termination with its -50, surveillance only with comms
covered, the legal-index masks and the substitution of illegal sub-actions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marl_ros.sims import make_domain
from marl_ros.sims.pst import ADVANCE, BASE, COMMS, LOITER, REFUEL, RETREAT, SURVEIL, legal_moves

R, L, A = RETREAT, LOITER, ADVANCE


def blocks(state, n):
    s = state.astype(int).tolist()
    return s[:n], s[n : 2 * n], s[2 * n : 3 * n], s[3 * n :]


def reliable(n_uavs=3):
    env = make_domain("pst", n_uavs=n_uavs, p_actuator_fail=0.0, p_sensor_fail=0.0)
    env.reset(seed=0)
    return env


def test_start_state_and_layout():
    env = make_domain("pst")
    state = env.reset(seed=0)
    assert state.dtype == np.float64
    assert state.tolist() == [0] * 3 + [10] * 3 + [1] * 6
    assert env.state_labels[:4] == ("uav1_loc", "uav2_loc", "uav3_loc", "uav1_fuel")
    assert env.sub_action_names == ("uav1", "uav2", "uav3")
    assert env.sub_action_sizes == (3, 3, 3)
    assert (env.gamma, env.episode_cap) == (0.9, 1000)
    assert make_domain("pst", n_uavs=5).reset(seed=0).shape == (20,)


def test_fuel_burn():
    env = reliable()
    res = env.step([A, L, A])  # two move, one loiters at BASE
    loc, fuel, _, _ = blocks(res.state, 3)
    assert loc == [REFUEL, BASE, REFUEL] and fuel == [9, 10, 9]
    assert res.reward == -2 and res.rewards.tolist() == [-1, 0, -1]
    res = env.step([A, L, R])  # move on; loiter at BASE; retreat to BASE
    loc, fuel, _, _ = blocks(res.state, 3)
    assert loc == [COMMS, BASE, BASE] and fuel == [8, 10, 8]
    res = env.step([L, A, L])  # loitering at COMMS burns, at BASE it does not
    loc, fuel, _, _ = blocks(res.state, 3)
    assert loc == [COMMS, REFUEL, BASE] and fuel == [7, 9, 8]
    assert res.reward == -2


def test_refuel_only_when_staying_at_refuel():
    env = reliable()
    env.step([A, A, A])
    res = env.step([A, L, A])  # uav2 stays at REFUEL
    loc, fuel, _, _ = blocks(res.state, 3)
    assert loc == [COMMS, REFUEL, COMMS] and fuel == [8, 10, 8]
    res = env.step([R, L, L])  # arriving at REFUEL does not refuel
    loc, fuel, _, _ = blocks(res.state, 3)
    assert loc == [REFUEL, REFUEL, COMMS] and fuel == [7, 10, 7]
    res = env.step([L, R, L])
    _, fuel, _, _ = blocks(res.state, 3)
    assert fuel == [10, 9, 6]


def test_repair_only_when_staying_at_base():
    # every running part fails on every step, so only the repair can bring them back
    env = make_domain("pst", p_actuator_fail=1.0, p_sensor_fail=1.0)
    env.reset(seed=0)
    res = env.step([A, L, A])
    loc, _, act, sens = blocks(res.state, 3)
    assert loc == [REFUEL, BASE, REFUEL]
    assert act == [0, 1, 0] and sens == [0, 1, 0]  # repaired at BASE the same step
    res = env.step([R, A, L])
    loc, _, act, sens = blocks(res.state, 3)
    assert loc == [BASE, REFUEL, REFUEL]
    assert act == [0, 0, 0] and sens == [0, 0, 0]  # arriving at BASE does not repair
    res = env.step([L, L, R])
    loc, _, act, sens = blocks(res.state, 3)
    assert loc == [BASE, REFUEL, BASE]
    assert act == [1, 0, 0] and sens == [1, 0, 0]


def within(count, n, p, sigmas=6.0):
    sd = math.sqrt(n * p * (1 - p))
    return abs(count - n * p) <= sigmas * sd


def test_failure_rates_and_failed_parts_stay_failed():
    n_uavs, episodes, p_act, p_sens = 16, 1500, 0.3, 0.1
    env = make_domain("pst", n_uavs=n_uavs, p_actuator_fail=p_act, p_sensor_fail=p_sens)
    env.reset(seed=2)
    first = np.zeros(2)
    second = np.zeros(2)
    for _ in range(episodes):
        res = env.step([A] * n_uavs)  # all leave BASE: no repair
        _, _, act1, sens1 = blocks(res.state, n_uavs)
        res = env.step([L] * n_uavs)  # loiter at REFUEL (legal even with a failed actuator)
        _, _, act2, sens2 = blocks(res.state, n_uavs)
        assert all(a2 <= a1 for a1, a2 in zip(act1, act2, strict=True))
        assert all(s2 <= s1 for s1, s2 in zip(sens1, sens2, strict=True))
        first += [n_uavs - sum(act1), n_uavs - sum(sens1)]
        second += [n_uavs - sum(act2), n_uavs - sum(sens2)]
        env.reset()
    n = episodes * n_uavs
    assert within(first[0], n, p_act) and within(first[1], n, p_sens), first
    # after two steps a part is failed with probability 1 - (1 - p)^2
    assert within(second[0], n, 1 - (1 - p_act) ** 2), second
    assert within(second[1], n, 1 - (1 - p_sens) ** 2), second
    # tight enough to notice a swapped or shifted rate
    assert not within(first[0], n, 0.33) and not within(first[1], n, 0.12)


def test_failures_use_n_actuator_then_n_sensor_uniforms():
    n, p = 5, 0.5
    env = make_domain("pst", n_uavs=n, p_actuator_fail=p, p_sensor_fail=p)
    env.reset(seed=9)
    u = np.random.default_rng(9).random(2 * n)
    res = env.step([A] * n)
    _, _, act, sens = blocks(res.state, n)
    assert act == [int(x > p) for x in u[:n]]
    assert sens == [int(x > p) for x in u[n:]]
    assert 0 < sum(act) < n or 0 < sum(sens) < n  # the check can tell the blocks apart


def test_no_failures_when_the_probabilities_are_zero():
    env = reliable(n_uavs=4)
    for k in range(300):
        res = env.step([A, L, R, L] if k % 2 == 0 else [R, L, A, L])  # not at BASE half the time
        _, _, act, sens = blocks(res.state, 4)
        assert act == [1] * 4 and sens == [1] * 4
        if res.done:
            env.reset()


def test_running_out_of_fuel_crashes_with_minus_50():
    env = reliable()
    for _ in range(3):
        env.step([A, L, L])  # uav1 to SURVEIL, fuel 7
    for k in range(7):
        res = env.step([L, L, L])
        if k < 6:
            assert not res.terminal
    loc, fuel, _, _ = blocks(res.state, 3)
    assert loc[0] == SURVEIL and fuel[0] == 0
    assert res.terminal and not res.truncated
    assert res.reward == -51  # crash and uav1's fuel
    assert res.rewards.tolist() == [-51, 0, 0]  # the crash goes to the crashed UAV


def test_two_uavs_crashing_share_the_penalty():
    env = reliable()
    for _ in range(2):
        env.step([A, A, L])
    for _ in range(8):
        res = env.step([L, L, L])  # both loiter at COMMS down to fuel 0
    assert res.terminal
    # comms is covered (both at COMMS) but nobody surveils: -50 and two units of fuel
    assert res.reward == -52
    assert res.rewards.tolist() == [-26, -26, 0]


def test_empty_tank_at_refuel_is_not_a_crash():
    env = reliable(n_uavs=1)
    env.step([A])  # REFUEL, fuel 9
    env.step([A])  # COMMS, fuel 8
    for _ in range(7):
        env.step([L])  # fuel 1
    res = env.step([R])  # back at REFUEL with an empty tank
    assert blocks(res.state, 1)[:2] == ([REFUEL], [0])
    assert not res.terminal and res.reward == -1
    assert masks(env) == [[False, True, False]]  # it can only loiter there
    res = env.step([L])
    assert blocks(res.state, 1)[1] == [10] and res.reward == 0


def test_surveillance_pays_only_with_comms_covered():
    env = reliable()
    env.step([A, A, L])
    env.step([A, A, L])  # uav1, uav2 at COMMS
    res = env.step([A, L, L])  # judged on the old state: nobody at SURVEIL yet
    assert res.reward == -2
    res = env.step([L, L, L])  # uav1 at SURVEIL with a sensor, uav2 at COMMS
    assert res.reward == 20 - 2
    assert res.rewards == pytest.approx([20 / 3 - 1, 20 / 3 - 1, 20 / 3], rel=1e-12)
    res = env.step([L, R, L])  # comms still covered in the old state
    assert res.reward == 20 - 2
    res = env.step([L, L, L])  # uav2 left COMMS: no reward although uav1 watches
    assert res.reward == -1 and res.rewards.tolist() == [-1, 0, 0]


def test_surveillance_needs_a_working_sensor():
    env = make_domain("pst", p_actuator_fail=0.0, p_sensor_fail=1.0)
    env.reset(seed=0)
    env.step([A, A, L])
    env.step([A, A, L])
    env.step([A, L, L])
    res = env.step([L, L, L])  # same positions as above, but the sensors failed
    assert res.reward == -2


def masks(env):
    return [m.tolist() for m in env.valid_mask()]


def test_legal_moves_table():
    # (retreat, loiter, advance) in the spec's order of checks
    assert legal_moves(BASE, 10, 1) == (False, True, True)
    assert legal_moves(BASE, 10, 0) == (False, True, False)
    assert legal_moves(REFUEL, 5, 0) == (True, True, False)
    assert legal_moves(COMMS, 5, 1) == (True, True, True)
    assert legal_moves(COMMS, 5, 0) == (True, False, False)  # failed actuator: must go back
    assert legal_moves(SURVEIL, 5, 1) == (True, True, False)
    assert legal_moves(SURVEIL, 5, 0) == (True, False, False)
    assert legal_moves(REFUEL, 0, 1) == (False, True, False)
    assert legal_moves(COMMS, 0, 0) == (False, True, False)  # the crashed UAV's dummy


def test_masks_follow_the_state():
    env = reliable()
    assert masks(env) == [[False, True, True]] * 3
    env.step([A, A, L])
    env.step([A, L, L])
    env.step([A, L, L])
    assert masks(env) == [[True, True, False], [True, True, True], [False, True, True]]
    assert all(not m.flags.writeable for m in env.valid_mask())


def test_illegal_sub_actions_are_substituted_and_reported():
    env = reliable()
    res = env.step([R, L, A])  # RETREAT at BASE is illegal: LOITER instead
    assert [(s.sub_action, s.name, s.requested, s.applied) for s in res.substituted] == [
        (0, "uav1", R, L)
    ]
    loc, fuel, _, _ = blocks(res.state, 3)
    assert loc == [BASE, BASE, REFUEL] and fuel == [10, 10, 9]
    res = env.step([L, L, L])
    assert res.substituted == ()


def test_substitution_retreats_when_loiter_is_illegal():
    n = 16
    env = make_domain("pst", n_uavs=n, p_actuator_fail=0.5, p_sensor_fail=0.0)
    env.reset(seed=4)
    res = env.step([A] * n)
    _, _, act, _ = blocks(res.state, n)
    res = env.step([A] * n)  # failed actuators at REFUEL cannot advance: LOITER instead
    assert {s.sub_action for s in res.substituted} == {i for i in range(n) if not act[i]}
    assert all(s.applied == L for s in res.substituted)
    loc, _, act, _ = blocks(res.state, n)
    stuck = [i for i in range(n) if loc[i] == COMMS and not act[i]]
    assert stuck, "with 16 UAVs and p = 0.5 some actuator fails at COMMS"
    assert all(masks(env)[i] == [True, False, False] for i in stuck)
    res = env.step([L] * n)  # they may not loiter there: RETREAT instead
    retreated = sorted(s.sub_action for s in res.substituted if s.applied == R)
    assert retreated == stuck
    loc2, _, _, _ = blocks(res.state, n)
    assert all(loc2[i] == REFUEL for i in stuck)


def test_episode_cap_truncates():
    env = reliable()
    for _ in range(999):
        assert not env.step([L, L, L]).done
    res = env.step([L, L, L])
    assert res.truncated and not res.terminal
