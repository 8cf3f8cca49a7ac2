"""Evaluating a greedy policy: by sampling episodes of the real env, and exactly from its model."""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from rltab import planning
from rltab.model import TabularModel, time_limit_wrapper


@dataclass
class PolicyReport:
    """Sampled and exact performance of one policy."""

    success_rate: float | None  # sampled
    mean_return: float
    exact_success_rate: float | None
    exact_return: float | None


def sample_policy(
    env: gym.Env, policy: np.ndarray, goal: np.ndarray, episodes: int, rng_seed: int | None = None
) -> tuple[float, float]:
    """Run ``episodes`` greedy episodes; return (fraction that reached a goal state, mean return).

    The env is seeded once with ``rng_seed`` and then continues its own random stream.
    """
    actions = np.asarray(policy).tolist()
    goal_list = np.asarray(goal, dtype=bool).tolist()
    successes, total = 0, 0.0
    state, _ = env.reset(seed=rng_seed)
    for _ in range(episodes):
        reached, done = goal_list[state], False
        while not done:
            state, reward, terminated, truncated, _ = env.step(actions[state])
            total += float(reward)
            reached = reached or goal_list[state]
            done = terminated or truncated
        successes += reached
        state, _ = env.reset()
    return successes / episodes, total / episodes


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
