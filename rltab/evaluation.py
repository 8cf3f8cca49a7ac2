"""Evaluating a greedy policy: by sampling episodes of the real env, and exactly from its model."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import gymnasium as gym
import numpy as np

from rltab import planning
from rltab.model import TabularModel, time_limit_wrapper
from rltab.spaces import StateIndex


@dataclass
class PolicyReport:
    """Sampled and exact performance of one policy."""

    success_rate: float | None  # sampled
    mean_return: float
    exact_success_rate: float | None
    exact_return: float | None
    mean_length: float = float("nan")  # sampled


class Sampled(NamedTuple):
    """What sampled episodes of a policy showed."""

    success_rate: float
    mean_return: float
    mean_length: float


def sample_policy(
    env: gym.Env,
    policy: np.ndarray,
    goal: np.ndarray | None,
    episodes: int,
    rng_seed: int | None = None,
    index: StateIndex | None = None,
) -> Sampled:
    """Run ``episodes`` greedy episodes: the fraction that succeeded, the mean return and the mean length.

    Success is reaching a ``goal`` state; without goals (an env without a model), an episode succeeds when it
    ends by termination with a positive last reward (MiniGrid's success, a won Blackjack hand). With an
    ``index``, observations are turned into the policy's rows; one never seen acts as on an all-zero row of
    Q (action 0). The env is seeded once with ``rng_seed`` and then continues its own random stream.
    """
    actions = np.asarray(policy).tolist()
    goal_list = None if goal is None else np.asarray(goal, dtype=bool).tolist()

    def row(observation: object) -> int:
        return int(observation) if index is None else index.find(observation)

    def act(state: int) -> int:
        return actions[state] if state >= 0 else 0

    successes, total, steps = 0, 0.0, 0
    state = row(env.reset(seed=rng_seed)[0])
    for _ in range(episodes):
        reached, done = goal_list is not None and goal_list[state], False
        while not done:
            observation, reward, terminated, truncated, _ = env.step(act(state))
            state = row(observation)
            total += float(reward)
            steps += 1
            reached = (reached or goal_list[state]) if goal_list is not None else (terminated and reward > 0)
            done = terminated or truncated
        successes += reached
        state = row(env.reset()[0])
    return Sampled(successes / episodes, total / episodes, steps / episodes)


def with_horizon(env: gym.Env, horizon: int) -> gym.Env:
    """Add a ``TimeLimit`` where the env has none, so a greedy policy that loops still ends."""
    return env if time_limit_wrapper(env) is not None else gym.wrappers.TimeLimit(env, max_episode_steps=horizon)


def report(
    env: gym.Env,
    model: TabularModel | None,
    policy: np.ndarray,
    episodes: int,
    horizon: int,
    seed: int | None,
    index: StateIndex | None = None,
) -> PolicyReport:
    """Sampled success/return over ``episodes`` and, where there is a model, the exact figures within ``horizon``
    steps (None without one)."""
    goal = model.goal if model is not None else None
    sampled = sample_policy(with_horizon(env, horizon), policy, goal, episodes, seed, index)
    if model is None:
        return PolicyReport(sampled.success_rate, sampled.mean_return, None, None, sampled.mean_length)
    exact = planning.evaluate_policy_exact(model, policy, horizon)
    has_goals = model.has_goals
    return PolicyReport(
        sampled.success_rate if has_goals else None,
        sampled.mean_return,
        exact.success if has_goals else None,
        exact.expected_return,
        sampled.mean_length,
    )
