"""PlainGrid: a small grid written as a plain gymnasium env, with no ``P`` table: rltab has no model of it.

The agent starts in the top-left corner of a ``size`` x ``size`` grid and must reach the bottom-right one, which
pays 1 and ends the episode; a wind pushes it one cell down with probability ``wind``. Observations are
(row, column), a ``Tuple`` of two ``Discrete`` spaces; actions are UP, RIGHT, DOWN, LEFT.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from gymnasium import spaces

MOVES = ((-1, 0), (0, 1), (1, 0), (0, -1))


class PlainGrid(gym.Env):
    action_names = ("UP", "RIGHT", "DOWN", "LEFT")
    action_arrows = ("↑", "→", "↓", "←")

    def __init__(self, size: int = 4, wind: float = 0.0) -> None:
        self.size, self.wind = int(size), float(wind)
        self.observation_space = spaces.Tuple((spaces.Discrete(self.size), spaces.Discrete(self.size)))
        self.action_space = spaces.Discrete(4)
        self.position = (0, 0)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[tuple, dict]:
        super().reset(seed=seed)
        self.position = (0, 0)
        return self.position, {}

    def _clip(self, row: int, col: int) -> tuple[int, int]:
        return min(max(row, 0), self.size - 1), min(max(col, 0), self.size - 1)

    def step(self, action: int) -> tuple[tuple, float, bool, bool, dict]:
        drow, dcol = MOVES[int(action)]
        row, col = self._clip(self.position[0] + drow, self.position[1] + dcol)
        if self.wind and self.np_random.random() < self.wind:
            row, col = self._clip(row + 1, col)
        self.position = (row, col)
        goal = self.position == (self.size - 1, self.size - 1)
        return self.position, float(goal), goal, False, {}
