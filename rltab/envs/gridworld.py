"""GridWorld: the chapter's grid world, generalised, as a gymnasium environment with a ``P`` table.

Rewards are attached to actions taken *from* a cell (the chapter's semantics: acting from ``G`` pays +10, from
``T`` pays -5). Cells listed in ``terminal`` end the episode when entered and pay their reward on entry, since no
action is ever taken from them. Walls (``#``) and the border bounce the agent back. With ``slip`` > 0 the agent
moves to one of the two perpendicular directions with probability ``slip / 2`` each. ``layout`` is a list of
rows, or one string of rows separated by whitespace or newlines.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

UP, RIGHT, DOWN, LEFT = 0, 1, 2, 3
ACTION_NAMES = ("UP", "RIGHT", "DOWN", "LEFT")
MOVES = ((-1, 0), (0, 1), (1, 0), (0, -1))
CELL_TYPES = {"S": "start", ".": "free", "G": "goal", "T": "trap", "#": "wall", "H": "hole"}
DEFAULT_REWARDS = {"G": 10.0, "T": -5.0}
CHAPTER_LAYOUT = ("S..", "..T", "..G")


def _number(name: str, value: Any) -> float:
    """A finite real number, or a ValueError naming the argument."""
    numeric = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if not numeric or not np.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def _mapping(name: str, value: Any) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ValueError(f"{name} must be a mapping from cell type to reward, e.g. {{'G': 10, 'T': -5}}, got {value!r}")
    return value


class GridWorld(gym.Env):
    """A deterministic or slippery grid; states are cells numbered row-major, actions UP, RIGHT, DOWN, LEFT."""

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(
        self,
        layout: Sequence[str] = CHAPTER_LAYOUT,
        rewards: Mapping[str, float] | None = None,
        step_reward: float = 0.0,
        slip: float = 0.0,
        terminal: str = "",
        render_mode: str | None = None,
    ) -> None:
        if isinstance(layout, str):
            layout = layout.split()
        if not isinstance(layout, Sequence) or not all(isinstance(row, str) for row in layout):
            raise ValueError(f"layout must be a list of strings (rows of the map), got {layout!r}")
        rows = list(layout)
        if not rows or any(len(row) != len(rows[0]) for row in rows) or not rows[0]:
            raise ValueError("layout must be a non-empty list of strings of equal length")
        unknown = sorted({c for row in rows for c in row} - CELL_TYPES.keys())
        if unknown:
            raise ValueError(f"layout has unknown cell types {unknown}; legend: {CELL_TYPES}")
        if all(c == "#" for row in rows for c in row):
            raise ValueError("layout has no free cell: every cell is a wall '#'")
        rewards = dict(DEFAULT_REWARDS if rewards is None else _mapping("rewards", rewards))
        bad_keys = sorted(set(rewards) - CELL_TYPES.keys())
        if bad_keys:
            raise ValueError(f"rewards has unknown cell types {bad_keys}; legend: {CELL_TYPES}")
        rewards = {c: _number(f"rewards[{c!r}]", r) for c, r in rewards.items()}
        step_reward = _number("step_reward", step_reward)
        if not 0.0 <= _number("slip", slip) <= 1.0:
            raise ValueError(f"slip must be in [0, 1], got {slip!r}")
        slip = float(slip)
        if not isinstance(terminal, str):
            raise ValueError(f"terminal must be a string of cell types such as 'GT', got {terminal!r}")
        bad_terminal = sorted(set(terminal) - CELL_TYPES.keys())
        if bad_terminal:
            raise ValueError(f"terminal has unknown cell types {bad_terminal}; legend: {CELL_TYPES}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")

        self.desc = np.asarray([list(row) for row in rows], dtype="<U1")
        self.nrow, self.ncol = self.desc.shape
        self.layout = tuple(rows)
        self.rewards = {c: float(r) for c, r in rewards.items()}
        self.step_reward = float(step_reward)
        self.slip = float(slip)
        self.terminal = terminal
        self.render_mode = render_mode
        n_states = self.nrow * self.ncol
        self.observation_space = spaces.Discrete(n_states)
        self.action_space = spaces.Discrete(len(MOVES))

        flat = self.desc.ravel()
        starts = np.flatnonzero(flat == "S")
        self.initial_state_distrib = np.zeros(n_states)
        if len(starts):
            self.initial_state_distrib[starts] = 1.0 / len(starts)
        else:
            free = np.flatnonzero(flat == ".")  # never a goal, trap or hole
            self.initial_state_distrib[free[0] if len(free) else np.flatnonzero(flat != "#")[0]] = 1.0
        self.P = {s: {a: self._transitions(s, a) for a in range(len(MOVES))} for s in range(n_states)}
        self.s = int(np.flatnonzero(self.initial_state_distrib)[0])
        self.lastaction: int | None = None

    def _move(self, s: int, a: int) -> int:
        row, col = divmod(s, self.ncol)
        drow, dcol = MOVES[a]
        nrow, ncol = row + drow, col + dcol
        if not (0 <= nrow < self.nrow and 0 <= ncol < self.ncol) or self.desc[nrow, ncol] == "#":
            return s
        return nrow * self.ncol + ncol

    def _cell(self, s: int) -> str:
        return str(self.desc.flat[s])

    def _transitions(self, s: int, a: int) -> list[tuple[float, int, float, bool]]:
        cell = self._cell(s)
        if cell == "#" or cell in self.terminal:
            return [(1.0, s, 0.0, cell in self.terminal)]
        outcomes = [(1.0 - self.slip, a), (self.slip / 2, (a + 1) % 4), (self.slip / 2, (a - 1) % 4)]
        merged: dict[int, float] = {}
        for prob, direction in outcomes:
            if prob > 0:
                nxt = self._move(s, direction)
                merged[nxt] = merged.get(nxt, 0.0) + prob
        result = []
        for nxt, prob in merged.items():
            ends = self._cell(nxt) in self.terminal
            reward = self.rewards.get(cell, 0.0) + self.step_reward
            if ends:
                reward += self.rewards.get(self._cell(nxt), 0.0)
            result.append((prob, nxt, reward, ends))
        return result

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[int, dict]:
        super().reset(seed=seed)
        self.s = int(self.np_random.choice(len(self.initial_state_distrib), p=self.initial_state_distrib))
        self.lastaction = None
        return self.s, {"prob": 1.0}

    def step(self, action: int) -> tuple[int, float, bool, bool, dict]:
        transitions = self.P[self.s][int(action)]
        if len(transitions) == 1:
            prob, nxt, reward, terminated = transitions[0]
        else:
            probs = np.array([t[0] for t in transitions])
            prob, nxt, reward, terminated = transitions[int(self.np_random.choice(len(transitions), p=probs))]
        self.s, self.lastaction = int(nxt), int(action)
        return self.s, float(reward), bool(terminated), False, {"prob": float(prob)}

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        rows = [list(row) for row in self.layout]
        row, col = divmod(self.s, self.ncol)
        rows[row][col] = "A"
        header = f"  ({ACTION_NAMES[self.lastaction]})\n" if self.lastaction is not None else ""
        return header + "\n".join("".join(r) for r in rows) + "\n"
