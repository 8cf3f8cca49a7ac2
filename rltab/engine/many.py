"""Many seeds at once: independent training runs of one config in the compiled engine, parallel over seeds.

The kernel releases the GIL, so a thread pool runs one seed per core. Each seed gets the generator and start
state a single ``rltab train --seed N`` run with the compiled engine would get, so its Q-table is the same.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from rltab import planning
from rltab.config import Config
from rltab.engine.compiled import Dynamics, EnvState, Schedule, run_chunk
from rltab.envs.factory import make_model
from rltab.errors import ConfigError


@dataclass
class ManyResult:
    """Per seed: final tables, greedy policy, steps, episode returns, and the exact success of the policy."""

    seeds: list[int]
    q_tables: np.ndarray  # (seeds, n_tables, S, A)
    policies: np.ndarray  # (seeds, S)
    timesteps: np.ndarray  # (seeds,)
    episode_returns: list[np.ndarray]
    exact_success: np.ndarray  # (seeds,) within the time limit; NaN where the env has no goals
    exact_return: np.ndarray  # (seeds,)
    seconds: float  # training alone, wall clock
    checkpoints: np.ndarray  # (C,) episode counts at which greedy policies were taken
    checkpoint_success: np.ndarray  # (seeds, C) exact success of the greedy policy at each checkpoint

    @property
    def steps_per_second(self) -> float:
        return float(self.timesteps.sum()) / max(self.seconds, 1e-9)


def train_many(
    config: Config,
    seeds: Sequence[int],
    workers: int | None = None,
    source: str = "config",
    checkpoint_every: int | None = None,
) -> ManyResult:
    """Train ``config`` once per seed with the compiled engine; ``workers`` threads (default: all cores).

    With ``checkpoint_every`` (episodes; needs an episode budget) the greedy policy of every seed is also
    taken at each checkpoint and evaluated exactly: a noise-free learning curve.
    """
    from rltab.algos import ALGORITHMS

    if config.train is None or config.train.episodes is None and config.train.timesteps is None:
        raise ConfigError(source, "train", "train_many needs train.episodes or train.timesteps")
    algo_class = ALGORITHMS[config.algo.name]
    env, model = make_model(config.env, source)
    dynamics = Dynamics.from_model(model)
    exploration = config.algo.exploration
    schedule = Schedule(exploration.initial, exploration.final, exploration.decay or 0.0, exploration.fraction or 1.0)
    episodes = config.train.episodes
    steps = config.train.timesteps or 2**62
    n_envs = config.env.n_envs
    progress = (0.0, 0.0, 1.0 / episodes) if episodes else (0.0, 1.0 / steps, 0.0)
    starts = [[int(env.reset(seed=seed + i)[0]) for i in range(n_envs)] for seed in seeds]
    env.close()
    # One allocation per seed (not slices of one array): threads then never write to a shared cache line.
    tables = [np.zeros((algo_class.n_tables, model.n_states, model.n_actions)) for _ in seeds]

    every = checkpoint_every if checkpoint_every and episodes else (episodes or 2**62)
    checkpoints = np.arange(every, episodes + 1, every) if checkpoint_every and episodes else np.zeros(0, int)

    def one(index: int) -> tuple[int, np.ndarray, list[np.ndarray]]:
        state, rng = EnvState(np.array(starts[index])), np.random.default_rng(seeds[index])
        epsilon, done, total, returns, policies = exploration.initial, 0, 0, [], []
        while done < (episodes or 2**62) and total < steps:
            chunk = run_chunk(
                algo_class.target_id, tables[index], dynamics, state, schedule, epsilon, config.algo.learning_rate,
                config.algo.gamma, rng, -(-(steps - total) // n_envs) * n_envs, min(every, (episodes or 2**62) - done),
                (done / episodes if episodes else total / steps, *progress[1:]),
            )  # fmt: skip
            epsilon, done, total = chunk.epsilon, done + chunk.episodes, total + chunk.steps
            returns.append(chunk.returns)
            if len(checkpoints):
                policies.append(np.argmax(tables[index].sum(axis=0), axis=1))
        return total, np.concatenate(returns), policies

    begin = time.perf_counter()
    with ThreadPoolExecutor(max_workers=workers or os.cpu_count() or 1) as pool:
        results = list(pool.map(one, range(len(seeds))))
    seconds = time.perf_counter() - begin

    tables = np.stack(tables)
    policies = np.argmax(tables.sum(axis=1), axis=2)
    horizon = model.time_limit or config.eval.horizon
    exact = [planning.evaluate_policy_exact(model, policy, horizon) for policy in policies]
    cache: dict[bytes, float] = {}  # learned policies repeat a lot: evaluate each distinct one once

    def success_of(policy: np.ndarray) -> float:
        key = policy.tobytes()
        if key not in cache:
            cache[key] = planning.evaluate_policy_exact(model, policy, horizon).success
        return cache[key]

    curve = np.array([[success_of(p) for p in r[2]] for r in results]).reshape(len(seeds), len(checkpoints))
    return ManyResult(
        seeds=list(seeds),
        q_tables=tables,
        policies=policies,
        timesteps=np.array([r[0] for r in results]),
        episode_returns=[r[1] for r in results],
        exact_success=np.array([e.success if model.has_goals else np.nan for e in exact]),
        exact_return=np.array([e.expected_return for e in exact]),
        seconds=seconds,
        checkpoints=checkpoints,
        checkpoint_success=curve,
    )
