"""BrokenCounter: an env that breaks its own contract after ``after`` steps, as a buggy user env does.

States 0 to 2, any action moves one state on, state 2 ends the episode; step ``after`` returns the observation
``observation`` (outside the space by default) or the reward ``reward`` (say nan) instead, or raises
``RuntimeError`` when ``raises`` is set (a bug in the env's own code). ``space`` picks how
states are observed: ``discrete`` (``Discrete(3)``), ``shifted`` (``Discrete(3, start=1)``: state + 1) or
``tuple`` (``Tuple(Discrete(3), Discrete(1))``: ``(state, 0)``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from gymnasium import spaces

SPACES = {
    "discrete": (spaces.Discrete(3), lambda state: state),
    "shifted": (spaces.Discrete(3, start=1), lambda state: state + 1),
    "tuple": (spaces.Tuple((spaces.Discrete(3), spaces.Discrete(1))), lambda state: (state, 0)),
}


class BrokenCounter(gym.Env):
    def __init__(
        self, after: int = 25, observation: Any = 7, reward: float = 0.0, space: str = "discrete", raises: bool = False
    ) -> None:
        self.after, self.bad_observation, self.bad_reward, self.raises = int(after), observation, float(reward), raises
        self.observation_space, self._observe = SPACES[space]
        self.action_space = spaces.Discrete(2)
        self.state, self.steps = 0, 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        self.state = 0
        return self._observe(self.state), {}

    def step(self, action: int) -> tuple[Any, float, bool, bool, dict]:
        self.steps += 1
        self.state = min(self.state + 1, 2)
        if self.steps == self.after:
            if self.raises:
                raise RuntimeError(f"the counter broke at step {self.steps}")
            return self.bad_observation, self.bad_reward, False, False, {}
        return self._observe(self.state), 1.0 if self.state == 2 else 0.0, self.state == 2, False, {}
