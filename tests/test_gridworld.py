"""rltab's GridWorld: the chapter's 3x3 grid generalised (walls, slip, terminal cells), as a gymnasium env."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import rltab
from rltab.envs.gridworld import CHAPTER_LAYOUT, DOWN, LEFT, RIGHT, UP, GridWorld

SLIPPERY = dict(
    layout=["S.#.", ".H..", "#..G"], slip=0.2, terminal="GH", rewards={"G": 1.0, "H": -1.0}, step_reward=-0.01
)


def outcomes(env: GridWorld, s: int, a: int) -> dict[int, tuple[float, float, bool]]:
    return {nxt: (prob, reward, done) for prob, nxt, reward, done in env.P[s][a]}


@pytest.mark.parametrize("kwargs", [{}, SLIPPERY, {"render_mode": "ansi"}], ids=["chapter", "slippery", "ansi"])
def test_passes_gymnasium_env_checker(kwargs):
    env = GridWorld(**kwargs)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    # The only remark: render modes cannot be cross-checked without a registry spec.
    assert all("spec" in str(w.message) for w in caught)
    assert env.observation_space == gym.spaces.Discrete(env.nrow * env.ncol)
    assert env.action_space == gym.spaces.Discrete(4)


def test_chapter_grid():
    env = GridWorld()
    assert env.layout == CHAPTER_LAYOUT == ("S..", "..T", "..G")
    assert (UP, RIGHT, DOWN, LEFT) == (0, 1, 2, 3)
    assert env.reset(seed=0) == (0, {"prob": 1.0})
    for s in range(9):
        for a in range(4):
            (prob, _, reward, done), *rest = env.P[s][a]
            assert not rest and prob == 1.0 and not done
            assert reward == {8: 10.0, 5: -5.0}.get(s, 0.0)  # paid for acting *from* G or T
    # Moves: row-major cells; the border bounces back.
    assert [env.P[4][a][0][1] for a in range(4)] == [1, 5, 7, 3]
    assert [env.P[0][a][0][1] for a in range(4)] == [0, 1, 3, 0]
    assert [env.P[8][a][0][1] for a in range(4)] == [5, 8, 8, 7]
    # Entering G pays nothing; acting from it does, and the task continues.
    assert env.step(RIGHT) == (1, 0.0, False, False, {"prob": 1.0})
    env.s = 8
    assert env.step(UP) == (5, 10.0, False, False, {"prob": 1.0})
    assert env.step(DOWN) == (8, -5.0, False, False, {"prob": 1.0})


def test_walls_bounce_back_and_terminal_cells_end_the_episode():
    env = GridWorld(**SLIPPERY)
    # Cell 1 moving RIGHT runs into the wall at 2: it stays (0.8), or slips DOWN to the hole 5 / UP into the border.
    assert outcomes(env, 1, RIGHT) == {1: (0.8 + 0.1, -0.01, False), 5: (0.1, -0.01 - 1.0, True)}
    # Walls are states nobody can enter; they are self-loops.
    free = [s for s in range(12) if s not in (2, 8)]
    assert all(nxt not in (2, 8) for s in free for a in range(4) for _, nxt, _, _ in env.P[s][a])
    assert env.P[2][UP] == [(1.0, 2, 0.0, False)]
    # Terminal cells: entering pays their reward; they are absorbing and terminal.
    assert outcomes(env, 10, RIGHT)[11] == (0.8, -0.01 + 1.0, True)
    assert env.P[11][LEFT] == [(1.0, 11, 0.0, True)]
    assert env.P[5][UP] == [(1.0, 5, 0.0, True)]


def test_slip_probabilities():
    env = GridWorld(layout=["...", ".S.", "..."], slip=0.3)
    assert outcomes(env, 4, UP) == {1: (0.7, 0.0, False), 5: (0.15, 0.0, False), 3: (0.15, 0.0, False)}
    assert outcomes(env, 4, RIGHT) == {5: (0.7, 0.0, False), 7: (0.15, 0.0, False), 1: (0.15, 0.0, False)}
    # Corner: UP and LEFT both bounce; the probabilities of staying add up.
    stay, _, _ = outcomes(env, 0, UP)[0]
    assert stay == pytest.approx(0.85)
    assert all(sum(p for p, *_ in env.P[s][a]) == pytest.approx(1.0) for s in range(9) for a in range(4))
    # Sampling follows P.
    env.reset(seed=3)
    counts = {1: 0, 3: 0, 5: 0}
    for _ in range(4000):
        env.s = 4
        state, *_ = env.step(UP)
        counts[state] += 1
    assert counts[1] / 4000 == pytest.approx(0.7, abs=0.03)
    assert counts[3] / 4000 == pytest.approx(0.15, abs=0.03)
    assert counts[5] / 4000 == pytest.approx(0.15, abs=0.03)


def test_start_cells():
    env = GridWorld(layout=["S..", "...", "..S"])
    assert env.initial_state_distrib.tolist() == [0.5, 0, 0, 0, 0, 0, 0, 0, 0.5]
    starts = {env.reset(seed=seed)[0] for seed in range(40)}
    assert starts == {0, 8}
    assert [env.reset(seed=5)[0] for _ in range(3)] == [env.reset(seed=5)[0]] * 3
    # Without an S, the first free cell is the start.
    assert GridWorld(layout=["#..", "..G"]).reset(seed=0)[0] == 1


def test_ansi_render():
    env = GridWorld(render_mode="ansi")
    env.reset(seed=0)
    assert env.render() == "A..\n..T\n..G\n"
    env.step(DOWN)
    assert env.render() == "  (DOWN)\nS..\nA.T\n..G\n"
    assert GridWorld().render() is None


def test_registered_with_time_limit():
    assert rltab.envs.GRIDWORLD_ID == "rltab/GridWorld-v0"
    env = gym.make("rltab/GridWorld-v0")
    assert env.spec.max_episode_steps == 100
    assert isinstance(env.unwrapped, GridWorld)
    env.reset(seed=0)
    for step in range(1, 101):
        _, _, terminated, truncated, _ = env.step(LEFT)
        assert not terminated
        assert truncated == (step == 100)
    slippery = gym.make("rltab/GridWorld-v0", layout=["S.", ".G"], slip=0.5, max_episode_steps=7)
    assert slippery.unwrapped.slip == 0.5 and slippery.spec.max_episode_steps == 7


def test_layout_as_one_string():
    assert GridWorld(layout="S..\n..T\n..G").layout == CHAPTER_LAYOUT


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"layout": []}, "layout must be a non-empty list of strings of equal length"),
        ({"layout": ["S..", ".."]}, "layout must be a non-empty list of strings of equal length"),
        ({"layout": ["", ""]}, "layout must be a non-empty list of strings of equal length"),
        ({"layout": ["S.X"]}, r"layout has unknown cell types \['X'\]; legend: "),
        ({"layout": 3}, "layout must be a list of strings \\(rows of the map\\), got 3"),
        ({"layout": [["S", "."]]}, "layout must be a list of strings"),
        ({"layout": ["##", "##"]}, "layout has no free cell: every cell is a wall '#'"),
        ({"rewards": {"X": 1}}, r"rewards has unknown cell types \['X'\]"),
        ({"rewards": [10]}, "rewards must be a mapping from cell type to reward"),
        ({"rewards": {"G": "ten"}}, "rewards\\['G'\\] must be a finite number, got 'ten'"),
        ({"slip": 1.5}, r"slip must be in \[0, 1\], got 1.5"),
        ({"slip": -0.1}, r"slip must be in \[0, 1\], got -0.1"),
        ({"slip": "a lot"}, "slip must be a finite number, got 'a lot'"),
        ({"step_reward": float("nan")}, "step_reward must be a finite number"),
        ({"terminal": "GX"}, r"terminal has unknown cell types \['X'\]"),
        ({"terminal": ["G"]}, "terminal must be a string of cell types"),
        ({"render_mode": "human"}, r"render_mode must be one of \['ansi'\], got 'human'"),
    ],
)
def test_bad_arguments_raise_clear_value_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        GridWorld(**kwargs)


def test_deterministic_path_to_goal_in_a_maze():
    env = GridWorld(layout=["S#G", ".#.", "..."], terminal="G")
    env.reset(seed=0)
    path = [DOWN, DOWN, RIGHT, RIGHT, UP, UP]
    results = [env.step(a) for a in path]
    assert [r[0] for r in results] == [3, 6, 7, 8, 5, 2]
    assert [r[1] for r in results] == [0, 0, 0, 0, 0, 10.0]  # G pays its reward on entry when it is terminal
    assert [r[2] for r in results] == [False] * 5 + [True]
    assert np.isclose(sum(r[1] for r in results), 10.0)


def test_without_a_start_cell_the_first_free_cell_is_the_start_never_a_goal():
    env = GridWorld(layout=["G.", "T."], rewards={"G": 1.0})
    assert env.initial_state_distrib.tolist() == [0.0, 1.0, 0.0, 0.0]
    assert int(env.reset(seed=0)[0]) == 1
