"""Evaluating a greedy policy: by sampling episodes of the real env, and exactly from its model."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from rltab import planning
from rltab.model import BOOKKEEPING_WRAPPERS, TabularModel, time_limit_wrapper


@dataclass
class PolicyReport:
    """Sampled and exact performance of one policy."""

    success_rate: float | None  # sampled
    mean_return: float
    exact_success_rate: float | None
    exact_return: float | None


# gymnasium's toy-text envs whose step() is exactly ``categorical_sample`` over ``P[s][a]`` with ``np_random``
# (one uniform draw per step) and nothing else; sample_policy replays that draw without the per-step overhead.
CATEGORICAL_ENVS = {"FrozenLakeEnv", "CliffWalkingEnv", "TaxiEnv"}


def sample_policy(
    env: gym.Env, policy: np.ndarray, goal: np.ndarray, episodes: int, rng_seed: int | None = None
) -> tuple[float, float]:
    """Run ``episodes`` greedy episodes; return (fraction that reached a goal state, mean return).

    The env is seeded once with ``rng_seed`` and then continues its own random stream. For gymnasium's toy-text
    envs the steps are drawn from their ``P`` table exactly as their ``step`` draws them, from the same generator,
    so the result (and the env's random stream afterwards) is that of stepping the env, about 8x faster.
    """
    actions = np.asarray(policy).tolist()
    goal_list = np.asarray(goal, dtype=bool).tolist()
    step = _table_stepper(env, actions) or _env_stepper(env, actions)
    successes, total = 0, 0.0
    state, _ = env.reset(seed=rng_seed)
    for _ in range(episodes):
        reached, episode_return = step(state, goal_list)
        successes += reached
        total += episode_return
        state, _ = env.reset()
    return successes / episodes, total / episodes


Episode = Callable[[int, list[bool]], tuple[bool, float]]


def _env_stepper(env: gym.Env, actions: list[int]) -> Episode:
    """One greedy episode through ``env.step``: (reached a goal, return)."""

    def episode(state: int, goal: list[bool]) -> tuple[bool, float]:
        reached, done, total = goal[state], False, 0.0
        while not done:
            state, reward, terminated, truncated, _ = env.step(actions[state])
            total += float(reward)
            reached = reached or goal[state]
            done = terminated or truncated
        return reached, total

    return episode


def _table_stepper(env: gym.Env, actions: list[int]) -> Episode | None:
    """The same episode drawn from ``P`` like ``categorical_sample`` does, or None where that is not exact."""
    base, limit = env.unwrapped, time_limit_wrapper(env)
    if type(base).__name__ not in CATEGORICAL_ENVS or getattr(base, "fickle_passenger", False) or limit is None:
        return None
    if base.render_mode is not None or not _bookkeeping_only(env):
        return None
    horizon = int(limit._max_episode_steps)
    outcomes = []  # per state, for its greedy action: cumulative probabilities as numpy sums them, and outcomes
    for s, a in enumerate(actions):
        transitions = base.P[s][a]
        cumulative = np.cumsum(np.asarray([t[0] for t in transitions])).tolist()
        outcomes.append((cumulative, [(int(t[1]), float(t[2]), bool(t[3])) for t in transitions]))

    def episode(state: int, goal: list[bool]) -> tuple[bool, float]:
        random = base.np_random.random  # reset(seed=...) replaces the generator
        reached, total = goal[state], 0.0
        for _ in range(horizon):
            cumulative, results = outcomes[state]
            u = random()
            index = 0  # np.argmax(cumulative > u): the first entry above u, or 0 when none is
            for i, c in enumerate(cumulative):
                if c > u:
                    index = i
                    break
            state, reward, terminated = results[index]
            total += reward
            reached = reached or goal[state]
            if terminated:
                break
        base.s = state
        return reached, total

    return episode


def _bookkeeping_only(env: gym.Env) -> bool:
    layer: Any = env
    while isinstance(layer, gym.Wrapper):
        if type(layer).__name__ not in BOOKKEEPING_WRAPPERS:
            return False
        layer = layer.env
    return True


def with_horizon(env: gym.Env, horizon: int) -> gym.Env:
    """Add a ``TimeLimit`` where the env has none, so a greedy policy that loops still ends."""
    return env if time_limit_wrapper(env) is not None else gym.wrappers.TimeLimit(env, max_episode_steps=horizon)


def report(
    env: gym.Env, model: TabularModel, policy: np.ndarray, episodes: int, horizon: int, seed: int | None
) -> PolicyReport:
    """Sampled success/return over ``episodes`` and the exact figures within ``horizon`` steps."""
    success, mean_return = sample_policy(with_horizon(env, horizon), policy, model.goal, episodes, seed)
    exact = planning.evaluate_policy_exact(model, policy, horizon)
    has_goals = model.has_goals
    return PolicyReport(
        success if has_goals else None, mean_return, exact.success if has_goals else None, exact.expected_return
    )
