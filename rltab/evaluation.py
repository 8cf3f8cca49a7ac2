"""Evaluating a greedy policy: by sampling episodes of the real env, and exactly from its model."""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

from rltab import planning
from rltab.errors import EnvContractError
from rltab.model import BOOKKEEPING_WRAPPERS, TabularModel, time_limit_wrapper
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


# gymnasium's toy-text envs whose step() is exactly ``categorical_sample`` over ``P[s][a]`` with ``np_random``
# (one uniform draw per step) and nothing else; sample_policy replays that draw without the per-step overhead.
CATEGORICAL_ENVS = {"FrozenLakeEnv", "CliffWalkingEnv", "TaxiEnv"}

Episode = Callable[[Any], tuple[bool, float, int]]  # from the first observation: (succeeded, return, length)


def sample_policy(
    env: gym.Env,
    policy: np.ndarray,
    goal: np.ndarray | None,
    episodes: int,
    rng_seed: int | None = None,
    index: StateIndex | None = None,
) -> Sampled:
    """Run ``episodes`` greedy episodes: the fraction that succeeded, the mean return and the mean length.

    Success is entering a ``goal`` state (starting in one does not count, as in the exact figures). Without goals
    (an env without a model), an episode succeeds when it ends by termination with a positive last reward larger
    than every reward before it (MiniGrid's success, a won Blackjack hand; not CartPole's fall, rewarded like every
    other step). With an ``index``, observations are turned into the policy's rows; one never seen acts as on an
    all-zero row of Q (action 0). The env is seeded once with ``rng_seed`` and then continues its own random
    stream. For gymnasium's toy-text envs the steps are drawn from their ``P`` table exactly as their ``step``
    draws them, from the same generator, so the result (and the env's random stream afterwards) is that of
    stepping the env, about 8x faster.
    """
    actions = np.asarray(policy).tolist()
    if goal is None or index is not None:
        step = _indexed_stepper(env, actions, index)
    else:
        goal_list = np.asarray(goal, dtype=bool).tolist()
        step = _table_stepper(env, actions, goal_list) or _env_stepper(env, actions, goal_list)
    successes, total, steps = 0, 0.0, 0
    observation, _ = env.reset(seed=rng_seed)
    for _ in range(episodes):
        reached, episode_return, length = step(observation)
        successes += reached
        total += episode_return
        steps += length
        observation, _ = env.reset()
    return Sampled(successes / episodes, total / episodes, steps / episodes)


def _env_id(env: gym.Env) -> str:
    return env.spec.id if env.spec is not None else type(env.unwrapped).__name__


def _state(env: gym.Env, observation: Any, n_states: int) -> int:
    """The observation as a row of the policy; one outside the env's space is the env's error."""
    state = int(observation)
    if not 0 <= state < n_states:
        raise EnvContractError.outside(_env_id(env), observation, n_states)
    return state


def _reward(env: gym.Env, reward: Any) -> float:
    """The reward as a float; nan or inf is the env's error."""
    if reward - reward != 0.0:
        raise EnvContractError.not_finite(_env_id(env), reward)
    return float(reward)


def _env_stepper(env: gym.Env, actions: list[int], goal: list[bool]) -> Episode:
    """One greedy episode through ``env.step``: (reached a goal, return, length)."""
    n_states = len(actions)

    def episode(state: int) -> tuple[bool, float, int]:
        reached, done, total, length = False, False, 0.0, 0  # entering a goal counts, as in the exact figures
        state = _state(env, state, n_states)
        while not done:
            state, reward, terminated, truncated, _ = env.step(actions[state])
            state = _state(env, state, n_states)
            total += _reward(env, reward)
            length += 1
            reached = reached or goal[state]
            done = terminated or truncated
        return reached, total, length

    return episode


def _indexed_stepper(env: gym.Env, actions: list[int], index: StateIndex | None) -> Episode:
    """One greedy episode of an env without goals: success is ending by termination with a positive reward
    larger than every earlier one (a reward for arriving, not the reward every step gets)."""

    def row(observation: Any) -> int:
        if index is None:
            return _state(env, observation, len(actions))
        try:
            return index.find(observation)
        except EnvContractError as exc:  # an observation outside the space the index enumerates
            raise EnvContractError(f"{_env_id(env)}: {exc}") from None

    def episode(observation: Any) -> tuple[bool, float, int]:
        done, total, length, reached, best = False, 0.0, 0, False, 0.0
        while not done:
            state = row(observation)
            observation, reward, terminated, truncated, _ = env.step(actions[state] if state >= 0 else 0)
            total += _reward(env, reward)
            length += 1
            reached, best = bool(terminated and reward > best), max(best, float(reward))
            done = terminated or truncated
        return reached, total, length

    return episode


def _table_stepper(env: gym.Env, actions: list[int], goal: list[bool]) -> Episode | None:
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

    def episode(state: int) -> tuple[bool, float, int]:
        random = base.np_random.random  # reset(seed=...) replaces the generator
        reached, total, length = False, 0.0, 0  # entering a goal counts, as in the exact figures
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
            length += 1
            reached = reached or goal[state]
            if terminated:
                break
        base.s = state
        return reached, total, length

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


AGREEMENT_CHANCE = 1e-9  # a sampled success count less likely than this, by chance, is not chance


def _check_agreement(sampled: float, exact: float, episodes: int, env_id: str) -> None:
    """Warn where the sampled success count is one the model's exact rate gives by chance less than once in a
    billion (binomial tails): the env's ``step`` or ``reset`` does not do what its ``P`` table and start say (a
    ``follows_p_table`` claim that is false)."""
    successes, expected = round(sampled * episodes), exact * episodes
    spread = math.sqrt(episodes * exact * (1.0 - exact))
    if abs(successes - expected) <= 4.0 * spread + 0.5:  # well within chance: no tail to sum
        return
    if _binomial_tail(successes, episodes, exact) < AGREEMENT_CHANCE:
        warnings.warn(
            f"{env_id}: {successes} of {episodes} sampled episodes succeeded, where its model gives a success rate of "
            f"{exact:.4f} ({expected:.1f} expected): the env's step or reset does not follow its P table and start",
            stacklevel=3,
        )


def _binomial_tail(k: int, n: int, p: float) -> float:
    """P(X >= k) for k above the mean of X ~ Binomial(n, p), else P(X <= k): summed outwards from k, where the
    terms only fall."""
    if p <= 0.0 or p >= 1.0:
        return 0.0 if k != round(n * p) else 1.0
    upper = k > n * p
    log_p, log_q = math.log(p), math.log1p(-p)
    total, j = 0.0, k
    while 0 <= j <= n:
        term = math.exp(math.lgamma(n + 1) - math.lgamma(j + 1) - math.lgamma(n - j + 1) + j * log_p + (n - j) * log_q)
        total += term
        if term < 1e-18 * total or term == 0.0:
            break
        j += 1 if upper else -1
    return total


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
    if has_goals:
        _check_agreement(sampled.success_rate, exact.success, episodes, model.env_id)
    return PolicyReport(
        sampled.success_rate if has_goals else None,
        sampled.mean_return,
        exact.success if has_goals else None,
        exact.expected_return,
        sampled.mean_length,
    )
