"""GridWorld rules: the default map, walls, bounds, diagonal moves, goal and pit, the episode cap,
map loading, and the noise frequency (statistical, 6-sigma binomial bounds)."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from marl_ros.sims import make_domain
from marl_ros.sims.gridworld import shipped_maps

UP, STAY, DOWN = 0, 1, 2
LEFT, RIGHT = 0, 2


def walk(env, moves):
    """Step through (vertical, horizontal) moves; return the last result and visited cells."""
    cells = []
    res = None
    for m in moves:
        res = env.step(list(m))
        cells.append(tuple(int(x) for x in res.state))
    return res, cells


def test_default_map_is_6x9_wall():
    env = make_domain("gridworld")
    assert env.params["map"] == "6x9-Wall"
    assert "6x9-Wall" in shipped_maps()
    assert env.grid.shape == (6, 9)
    assert env.start == (5, 0)
    assert env.grid[5, 8] == 3
    assert [int(env.grid[r, 4]) for r in range(6)] == [0, 1, 1, 1, 1, 1]
    assert np.count_nonzero(env.grid == 1) == 5
    state = env.reset(seed=0)
    assert state.dtype == np.float64 and state.tolist() == [5.0, 0.0]
    assert (env.gamma, env.episode_cap) == (0.9, 1000)
    assert env.sub_action_names == ("vertical", "horizontal")
    assert env.sub_action_sizes == (3, 3)


def test_walls_block_straight_and_diagonal_moves():
    env = make_domain("gridworld", noise=0.0)
    env.reset(seed=0)
    res, cells = walk(env, [(STAY, RIGHT)] * 3)
    assert cells == [(5, 1), (5, 2), (5, 3)]
    res, cells = walk(env, [(STAY, RIGHT), (UP, RIGHT)])  # into the wall, then diagonally
    assert cells == [(5, 3), (5, 3)]
    assert res.reward == -0.001 and not res.terminal


def test_bounds_keep_the_agent_on_the_grid():
    env = make_domain("gridworld", noise=0.0)
    env.reset(seed=0)
    res, cells = walk(env, [(DOWN, STAY), (STAY, LEFT), (DOWN, LEFT), (UP, LEFT)])
    assert cells == [(5, 0)] * 4  # up-left leaves the grid on the left, so it stays too
    res, cells = walk(env, [(UP, STAY)] * 6)
    assert cells[-2:] == [(0, 0), (0, 0)]
    assert res.reward == -0.001


def test_diagonal_moves():
    env = make_domain("gridworld", noise=0.0)
    env.reset(seed=0)
    _, cells = walk(env, [(UP, RIGHT), (UP, RIGHT), (DOWN, RIGHT), (UP, LEFT), (STAY, STAY)])
    assert cells == [(4, 1), (3, 2), (4, 3), (3, 2), (3, 2)]


def test_goal_gives_plus_one_and_ends_the_episode():
    env = make_domain("gridworld", noise=0.0)
    env.reset(seed=0)
    route = [(UP, STAY)] * 5 + [(STAY, RIGHT)] * 4 + [(DOWN, RIGHT)] * 4
    res, cells = walk(env, route)
    assert cells[-1] == (4, 8) and not res.terminal
    assert res.reward == -0.001 and res.rewards.tolist() == [-0.0005, -0.0005]
    res = env.step([DOWN, STAY])
    assert res.state.tolist() == [5.0, 8.0]
    assert res.terminal and not res.truncated
    assert res.reward == 1.0  # +1, not +1 - 0.001
    assert res.rewards.tolist() == [0.5, 0.5]
    with pytest.raises(RuntimeError, match="reset"):
        env.step([STAY, STAY])
    assert env.reset().tolist() == [5.0, 0.0]


def test_pit_gives_minus_one_and_ends_the_episode(tmp_path):
    path = tmp_path / "pit.txt"
    path.write_text("2 4 3\n0 0 0\n")
    env = make_domain("gridworld", noise=0.0, map=str(path))
    assert env.reset(seed=0).tolist() == [0.0, 0.0]
    res = env.step([STAY, RIGHT])
    assert res.terminal and res.reward == -1.0 and res.rewards.tolist() == [-0.5, -0.5]
    env.reset()
    res, cells = walk(env, [(DOWN, RIGHT), (UP, RIGHT)])  # around the pit to the goal
    assert cells == [(1, 1), (0, 2)] and res.terminal and res.reward == 1.0


def test_episode_cap_truncates():
    env = make_domain("gridworld", noise=0.0)
    env.reset(seed=0)
    for _ in range(999):
        res = env.step([STAY, STAY])
        assert not res.truncated
    res = env.step([STAY, STAY])
    assert res.truncated and not res.terminal and env.steps == 1000
    with pytest.raises(RuntimeError, match="reset"):
        env.step([STAY, STAY])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("2 0\n0 5\n", "line 2: cell '5'"),
        ("2 0 0\n0 0\n", "line 2: 2 cells, but the first row has 3"),
        ("0 0\n0 3\n", "exactly one start cell"),
        ("2 2\n0 3\n", "exactly one start cell (2), has 2"),
        ("\n\n", "is empty"),
        ("2 x\n", "cell 'x'"),
    ],
)
def test_bad_map_files_are_refused_with_the_reason(tmp_path, text, message):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(ValueError) as err:
        make_domain("gridworld", map=str(path))
    assert message in str(err.value)
    assert "bad.txt" in str(err.value)


def test_unknown_map_lists_the_shipped_ones():
    with pytest.raises(ValueError, match="parameter 'map'.*6x9-Wall.*no-such-map"):
        make_domain("gridworld", map="no-such-map")


def test_any_map_file_loads(tmp_path):
    path = tmp_path / "rooms.txt"
    path.write_text("0 0 1 0 0\n0 0 0 0 3\n2 0 1 0 0\n")
    env = make_domain("gridworld", noise=0.0, map=path)  # a str or a path object
    assert env.params["map"] == str(path)
    assert env.reset(seed=0).tolist() == [2.0, 0.0]
    _, cells = walk(env, [(UP, RIGHT), (STAY, RIGHT), (STAY, RIGHT), (STAY, RIGHT)])
    assert cells == [(1, 1), (1, 2), (1, 3), (1, 4)]


@pytest.fixture
def open_map(tmp_path):
    path = tmp_path / "open.txt"
    path.write_text("0 0 0\n0 2 0\n0 0 0\n")
    return path


def moves_from_the_centre(map_path, noise, episodes, seed):
    """On an open 3x3 map, from the centre, ask to stay; count where each step really went."""
    env = make_domain("gridworld", noise=noise, map=str(map_path))
    env.reset(seed=seed)
    where = Counter()
    for _ in range(episodes):
        res = env.step([STAY, STAY])
        where[tuple(int(x) - 1 for x in res.state)] += 1
        env.reset()
    return where


def within(count, n, p, sigmas=6.0):
    sd = math.sqrt(n * p * (1 - p))
    return abs(count - n * p) <= sigmas * sd


def test_noise_frequency_matches_the_parameter(open_map):
    n, noise = 20000, 0.1
    where = moves_from_the_centre(open_map, noise, n, seed=1)
    moved = n - where[(0, 0)]
    # a random composite is any of the 9, so it moves with probability 8/9 when it fires
    assert within(moved, n, noise * 8 / 9), moved
    for cell in [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr, dc) != (0, 0)]:
        assert within(where[cell], n, noise / 9), (cell, where[cell])
    # the bound is tight enough to tell neighbouring noise levels apart
    assert not within(moved, n, 0.15 * 8 / 9) and not within(moved, n, 0.07 * 8 / 9)


def test_no_noise_means_no_random_moves(open_map):
    assert moves_from_the_centre(open_map, 0.0, 5000, seed=1) == Counter({(0, 0): 5000})
    stays = moves_from_the_centre(open_map, 1.0, 9000, seed=1)[(0, 0)]
    assert within(stays, 9000, 1 / 9)  # always random: stays only when "stay" is drawn
