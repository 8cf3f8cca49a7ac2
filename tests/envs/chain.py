"""SlipperyChain: a user env with its own ``P`` table whose ``step`` follows it, and says so.

States 0..n-1 on a line; action 0 moves left, action 1 right, and with probability ``slip`` the move goes the
other way. Reaching the right end pays 1 and ends the episode. ``step`` samples the table with its own code
(not gymnasium's), and the class sets ``follows_p_table = True``: rltab's opt-in that lets the compiled engine,
``rltab sweep`` and exact evaluation trust the table.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class SlipperyChain(gym.Env):
    follows_p_table = True

    def __init__(self, n: int = 6, slip: float = 0.2) -> None:
        self.n, self.slip = int(n), float(slip)
        self.observation_space = spaces.Discrete(self.n)
        self.action_space = spaces.Discrete(2)
        self.P = self.table = {s: {a: self._outcomes(s, a) for a in (0, 1)} for s in range(self.n)}
        self.s = 0

    def _outcomes(self, s: int, a: int) -> list[tuple[float, int, float, bool]]:
        if s == self.n - 1:
            return [(1.0, s, 0.0, True)]
        intended, other = (s - 1, s + 1) if a == 0 else (s + 1, s - 1)
        outcomes: dict[int, float] = {}
        for prob, target in ((1.0 - self.slip, intended), (self.slip, other)):
            target = min(max(target, 0), self.n - 1)
            outcomes[target] = outcomes.get(target, 0.0) + prob
        return [(p, t, float(t == self.n - 1), t == self.n - 1) for t, p in outcomes.items() if p > 0]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[int, dict]:
        super().reset(seed=seed)
        self.s = 0
        return self.s, {}

    def step(self, action: int) -> tuple[int, float, bool, bool, dict]:
        outcomes = self.table[self.s][int(action)]
        u = self.np_random.random()
        cumulative = np.cumsum([p for p, *_ in outcomes])
        pick = min(int(np.searchsorted(cumulative, u, side="right")), len(outcomes) - 1)
        _, self.s, reward, terminated = outcomes[pick]
        return self.s, reward, terminated, False, {}


class HiddenChain(SlipperyChain):
    """The same chain without its ``P`` attribute: a plain ``Discrete`` env that rltab has no model of."""

    follows_p_table = False

    def __init__(self, n: int = 6, slip: float = 0.2) -> None:
        super().__init__(n, slip)
        del self.P
