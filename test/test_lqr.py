"""The helicopter's LQR reference controller: the trim is the hover fixed point, the linear
model predicts the simulator near hover, the continuous-control subclass is the domain's own
dynamics, the LQR hovers the full episode with noise, and the discrete-level run is computed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marl_ros.experiments import lqr
from marl_ros.sims import make_domain


@pytest.fixture(scope="module")
def trim() -> lqr.Trim:
    """The hover trim, found once for the module."""
    return lqr.find_trim()


@pytest.fixture(scope="module")
def model(trim) -> tuple[np.ndarray, np.ndarray]:
    """The linear model (A, B) at the trim."""
    return lqr.linearize(trim)


def test_the_trim_is_the_hover_fixed_point_rolled_against_the_tail_rotor(trim):
    roll = math.asin(0.54 / 9.81)  # gravity's side component balances the tail rotor
    assert trim.state[9] == pytest.approx(math.sin(roll / 2), abs=1e-9)
    assert trim.controls[3] == pytest.approx(math.sqrt(9.81**2 - 0.54**2) / 42.15, abs=1e-9)
    assert np.max(np.abs(np.delete(trim.state, 9))) < 1e-9
    assert np.max(np.abs(trim.controls[:3])) < 1e-9
    assert trim.residual < 1e-12
    # and it is a fixed point for many steps, not only one
    env = lqr.ContinuousHelicopter(noise_level=0.0)
    env.place(trim.state)
    for _ in range(500):
        state = env.step_controls(trim.controls).state
    assert np.max(np.abs(state - trim.state)) < 1e-9
    # the level start state with the same controls drifts sideways: the roll is needed
    env.place(np.zeros(12))
    for _ in range(50):
        state = env.step_controls(trim.controls).state
    assert abs(state[1]) > 0.5


def test_the_linear_model_predicts_one_step_of_the_simulator_near_hover(trim, model):
    near, change = lqr.prediction_error(trim, model, 0.01)
    nearer, _ = lqr.prediction_error(trim, model, 0.001)
    assert change > 0.01  # the step moves the state: the check is not vacuous
    assert near < 0.01 * change
    assert nearer < near / 30  # the error is second order
    # the model's structure: collective pushes body w down (coefficient -42.15), aileron p
    a, b = model
    assert b[5, 3] < -3.0 and b[6, 0] > 1.0
    assert a[0, 3] == pytest.approx(-0.1, abs=0.01)  # xerr' = xerr - dt * u (10 x 0.01 s)


def test_continuous_stepping_is_the_domains_dynamics():
    levels = make_domain("helicopter", noise_level=1.0)
    physical = lqr.ContinuousHelicopter(noise_level=1.0)
    levels.reset(seed=3)
    physical.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(200):
        idx = rng.integers(0, 4, 3).tolist()
        a = levels.step(idx)
        b = physical.step_controls(levels.control_vector(idx))
        assert np.array_equal(a.state, b.state) and a.reward == b.reward
        assert np.array_equal(a.rewards, b.rewards) and a.terminal == b.terminal
        if a.done:
            break
    assert lqr.sub_action_controls(levels) == [1, 0, 3]  # elevator, aileron, collective
    with pytest.raises(ValueError, match="4 finite numbers"):
        physical.step_controls([0.0, 0.0, 0.2])
    with pytest.raises(ValueError, match="4 finite numbers"):
        physical.step_controls([0.0, math.nan, 0.0, 0.2])


def test_design_refuses_unknown_controls_and_a_zero_control_cost(trim, model):
    with pytest.raises(ValueError, match="controls must be some of"):
        lqr.design_lqr(("aileron", "throttle"), trim=trim, model=model)
    with pytest.raises(ValueError, match="control_cost must be > 0"):
        lqr.design_lqr(control_cost=0.0, trim=trim, model=model)


def test_the_lqr_hovers_the_full_episode_with_noise(trim, model):
    controller = lqr.design_lqr(trim=trim, model=model)
    assert lqr.closed_loop_radius(controller, model) < 0.95
    for seed in (0, 1, 2):
        episode = lqr.fly(controller, seed, noise_level=1.0)
        assert episode.reached_cap and episode.length == 6000
        # about -32: the roll the trim needs alone costs 6000 * qx^2 = 4.5
        assert -60.0 < episode.episode_return < -4.5
        assert episode.max_abs_control < 1.0  # far from the [-2, 2] clip


def test_the_discrete_level_run_is_computed_and_chatters_around_the_trim(trim, model):
    controller = lqr.design_lqr(("aileron", "elevator", "collective"), trim=trim, model=model)
    episode = lqr.fly(controller, 0, noise_level=1.0, discrete=True)
    assert math.isfinite(episode.episode_return) and episode.length >= 1
    assert episode.reached_cap  # the discrete levels can hover
    # cyclic: only +-0.05 (no 0 level), collective: only 0.15 and 0.3 (trim 0.2324 between)
    forward, sideways, downward = episode.level_fractions
    assert forward[1] + forward[2] == pytest.approx(1.0, abs=0.01)
    assert sideways[1] + sideways[2] == pytest.approx(1.0, abs=0.01)
    assert downward[1] + downward[2] == pytest.approx(1.0, abs=0.01)
    # the chatter costs about ten times the continuous controller's return
    assert episode.episode_return < -200.0
    chatter = lqr.chatter_cost(controller, model)
    assert set(chatter) == {"elevator", "aileron", "collective"}
    assert all(0.0 < v < 0.1 for v in chatter.values())


def test_the_command_prints_the_reference_table(capsys):
    lqr.main(["--seeds", "1"])
    out = capsys.readouterr().out
    assert "trim: qx 0.027533" in out
    assert "continuous, 4 controls" in out and "discrete levels, rudder 0" in out
    with pytest.raises(SystemExit):
        lqr.main(["--seeds", "0"])
