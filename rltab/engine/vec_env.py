"""TabularVecEnv: a lean SB3 ``VecEnv`` for envs with integer states, tracking episode statistics itself.

SB3's ``DummyVecEnv`` + ``Monitor`` cost more than a tabular env's own ``step``; this ``DummyVecEnv`` steps the same
gymnasium envs with preallocated buffers and adds the ``info["episode"]`` records that ``Monitor``/``VecMonitor``
give (where no ``Monitor`` inside the env gave its own). Being a ``DummyVecEnv`` (whose attribute, method and render
calls it inherits), it passes SB3's checks that the training and evaluation envs are of one type; it has none of
``DummyVecEnv``'s own buffers (``buf_obs``, ``buf_rews``, ``keys``, ``actions``).
It keeps its own seeds and options for the next reset rather than SB3's private ones. Given a ``StateIndex``
(``rltab.spaces``), it turns any observation (a tuple, a dict, an image) into its row, and its observation space
is ``Discrete(rows)``: the learners see integer states whatever the env gives.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvStepReturn

from rltab.engine.core import env_seeds
from rltab.model import BOOKKEEPING_WRAPPERS
from rltab.spaces import StateIndex


class TabularVecEnv(DummyVecEnv):
    """Steps ``n`` gymnasium envs in turn; auto-resets like ``DummyVecEnv`` (``terminal_observation`` in info)."""

    def __init__(
        self, env_fns: Sequence[Callable[[], gym.Env]] | Sequence[gym.Env], index: StateIndex | None = None
    ) -> None:
        self.envs = [fn() if callable(fn) and not isinstance(fn, gym.Env) else fn for fn in env_fns]
        first = self.envs[0]
        self.index = index  # observations -> rows; None: the env's states are already rows 0..n-1
        space = first.observation_space if index is None else gym.spaces.Discrete(index.n_states)
        VecEnv.__init__(self, len(self.envs), space, first.action_space)  # not DummyVecEnv's: its own buffers
        self.metadata = first.metadata
        self._actions: list[int] = [0] * self.num_envs
        self._obs = np.zeros(self.num_envs, dtype=np.int64)
        self._returns = [0.0] * self.num_envs
        self._lengths = [0] * self.num_envs
        self._t_start = time.time()
        self._next_seeds: list[int | None] = [None] * self.num_envs  # for the next reset only
        self._next_options: list[dict] = [{}] * self.num_envs
        # Where the only wrappers are gymnasium's bookkeeping ones, step the base env and apply the time
        # limit here: the same dynamics without three Python layers per step.
        self._steppers = [self._fast_step(env) for env in self.envs]
        self._reset_done = False  # the fast steps skip gymnasium's OrderEnforcing: a step first is refused here

    @staticmethod
    def _fast_step(env: gym.Env) -> tuple[Callable[[int], tuple], int | None]:
        layer: Any = env
        limit = None
        while isinstance(layer, gym.Wrapper):
            name = type(layer).__name__
            if name not in BOOKKEEPING_WRAPPERS:
                return env.step, None
            if name == "TimeLimit":
                if limit is not None:
                    return env.step, None
                limit = layer._max_episode_steps
            layer = layer.env
        return layer.step, limit

    def seed(self, seed: int | None = None) -> list[int | None]:
        """Seeds for the next reset: env ``i`` gets ``seed * n_envs + i``, so two seeds never share an env seed
        (SB3's ``seed + i`` gives seed 0's second env the stream of seed 1's first). One env: ``seed`` itself."""
        if seed is None:
            seed = int(np.random.randint(0, np.iinfo(np.uint32).max, dtype=np.uint32))
        self._next_seeds = env_seeds(seed, self.num_envs)
        return list(self._next_seeds)

    def set_options(self, options: list[dict] | dict | None = None) -> None:
        """Options for the next reset: one dict for all envs, or one per env."""
        options = options or {}
        self._next_options = (
            [dict(o) for o in options] if isinstance(options, list) else [dict(options)] * self.num_envs
        )

    def reset(self) -> np.ndarray:
        for i, env in enumerate(self.envs):
            options = {"options": self._next_options[i]} if self._next_options[i] else {}
            state, self.reset_infos[i] = env.reset(seed=self._next_seeds[i], **options)
            self._obs[i] = state if self.index is None else self.index.index(state)
            self._returns[i], self._lengths[i] = 0.0, 0
        self._next_seeds, self._next_options = [None] * self.num_envs, [{}] * self.num_envs
        self._reset_done = True
        return self._obs.copy()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions.tolist() if isinstance(actions, np.ndarray) else list(actions)

    def step_wait(self) -> VecEnvStepReturn:
        if not self._reset_done:
            raise gym.error.ResetNeeded(
                "Cannot step the envs before they are reset: call reset() first (a model given them by load or "
                "set_env with force_reset=False continues from its saved observation, which they never reached)"
            )
        n = self.num_envs
        rewards = [0.0] * n
        dones = [False] * n
        infos: list[dict[str, Any]] = [{}] * n
        obs = self._obs
        for i in range(n):
            step, limit = self._steppers[i]
            state, reward, terminated, truncated, info = step(self._actions[i])
            if self.index is not None:
                state = self.index.index(state)
            self._lengths[i] += 1
            if limit is not None and self._lengths[i] >= limit:
                truncated = True
            rewards[i] = reward
            self._returns[i] += reward
            if terminated or truncated:
                dones[i] = True
                info = dict(info)
                info["TimeLimit.truncated"] = truncated and not terminated
                info["terminal_observation"] = state
                if "episode" not in info:  # a Monitor inside has its own: the returns before outer wrappers
                    info["episode"] = {
                        "r": self._returns[i],
                        "l": self._lengths[i],
                        "t": round(time.time() - self._t_start, 6),
                    }
                self._returns[i], self._lengths[i] = 0.0, 0
                state, self.reset_infos[i] = self.envs[i].reset()
                if self.index is not None:
                    state = self.index.index(state)
            infos[i] = info
            obs[i] = state
        return obs.copy(), np.array(rewards, dtype=np.float64), np.array(dones), infos
