"""Many seeds at once: independent training runs of one config in the compiled engine, parallel over seeds.

The kernel releases the GIL, so a thread pool runs one seed per core. Each seed gets the generator and start
state a single ``rltab train --seed N`` run with the compiled engine would get, so its Q-table is the same.
Nothing here imports torch or SB3: the algorithm is known by its TD target.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Sequence
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from rltab import planning, signals
from rltab.config import Config
from rltab.engine import core
from rltab.engine.compiled import Dynamics, run_chunk, why_not_simulable
from rltab.envs.factory import check_episodes_end, make_model
from rltab.errors import ConfigError
from rltab.model import TabularModel

MAX_CHUNK_EPISODES = 10_000  # episodes per kernel call: bounds memory and how long Ctrl-C waits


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
    checkpoint_return: np.ndarray  # (seeds, C) its exact expected return
    model: TabularModel  # the env's exact model, which all of the above was judged against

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
    if config.train is None:
        raise ConfigError(source, "train", "missing: train_many needs train.episodes or train.timesteps")
    if workers is not None and workers < 1:
        raise ConfigError("--workers", "", f"got {workers}; allowed: an integer >= 1")
    target = core.BY_NAME[config.algo.name]
    env, model = make_model(config.env, source)
    reason = why_not_simulable([env])
    try:
        check_episodes_end(model, source)
    except ConfigError:
        env.close()
        raise
    if reason:
        env.close()
        raise ConfigError(source, "env.id", f"the compiled engine cannot simulate it: {reason}")
    dynamics = Dynamics.from_model(model)
    exploration = config.algo.exploration
    schedule = core.Exploration.of(exploration.initial, exploration.final, exploration.decay, exploration.fraction)
    learner = target.learner(config.algo.gamma)
    episodes = config.train.episodes
    steps = config.train.timesteps or core.UNLIMITED
    n_envs = config.env.n_envs
    by_episodes = steps >= core.UNLIMITED  # as TabularAlgorithm: by timesteps whenever they are budgeted
    starts = [[int(env.reset(seed=s)[0]) for s in core.env_seeds(seed, n_envs)] for seed in seeds]  # as a single run
    env.close()
    # One allocation per seed (not slices of one array): threads then never write to a shared cache line.
    tables = [np.zeros((target.n_tables, model.n_states, model.n_actions)) for _ in seeds]
    budget = episodes or core.UNLIMITED
    checkpoints = np.arange(checkpoint_every, episodes + 1, checkpoint_every) if checkpoint_every and episodes else []
    checkpoints = np.asarray(checkpoints, dtype=np.int64)
    stop = threading.Event()  # set on Ctrl-C: every seed stops at its next chunk boundary

    def one(index: int) -> tuple[int, np.ndarray, list[np.ndarray]]:
        state, (rng, env_rng, _) = core.EnvState.start(starts[index]), core.generators(seeds[index])
        epsilon, done, total, returns, policies = exploration.initial, 0, 0, [], []
        while done < budget and total < steps and not stop.is_set():
            signals.check_abandoned()
            upcoming = checkpoints[len(policies)] if len(policies) < len(checkpoints) else budget
            clock = core.Clock(total, done, float(episodes if by_episodes else steps), by_episodes)
            chunk = run_chunk(
                learner, tables[index], config.algo.learning_rate, epsilon, dynamics, schedule, clock, state, rng,
                env_rng, steps - total, min(upcoming - done, MAX_CHUNK_EPISODES),
            )  # fmt: skip
            epsilon, done, total = chunk.epsilon, done + chunk.episodes, total + chunk.steps
            returns.append(chunk.returns)
            while len(policies) < len(checkpoints) and done >= checkpoints[len(policies)]:
                policies.append(planning.greedy(tables[index].sum(axis=0), model.mask))
        # A step budget can end training before the last checkpoints: they show the final policy.
        policies += [planning.greedy(tables[index].sum(axis=0), model.mask)] * (len(checkpoints) - len(policies))
        return total, np.concatenate(returns) if returns else np.zeros(0), policies

    begin = time.perf_counter()
    pool = ThreadPoolExecutor(max_workers=workers or os.cpu_count() or 1)
    try:
        futures = [pool.submit(one, index) for index in range(len(seeds))]
        signals.wait(futures, return_when=FIRST_EXCEPTION)  # a Ctrl-C is seen at once, a failed seed stops the rest
        results = [future.result() for future in futures]
    except BaseException:  # Ctrl-C, or a seed that raised (``signals.Abandoned``, say): the other seeds stop too
        stop.set()
        pool.shutdown(wait=True, cancel_futures=True)  # running seeds stop within a chunk, queued ones never start
        raise
    pool.shutdown()
    seconds = time.perf_counter() - begin

    taken = np.array([r[2] for r in results]).reshape(len(seeds), len(checkpoints), model.n_states)
    return judge(
        model, config, seeds, tables, [r[0] for r in results], [r[1] for r in results], seconds, checkpoints, taken
    )


def judge(
    model: TabularModel,
    config: Config,
    seeds: Sequence[int],
    tables: Sequence[np.ndarray],
    steps: Sequence[int],
    returns: list[np.ndarray],
    seconds: float,
    checkpoints: np.ndarray,
    taken: np.ndarray,
) -> ManyResult:
    """Judge trained seeds exactly: the final greedy policies and those ``taken`` (seeds, checkpoints, S) at each
    checkpoint, in one batch (learned policies repeat a lot: each distinct one is evaluated once)."""
    stacked = np.stack(tables)
    policies = planning.greedy(stacked.sum(axis=1), model.mask)
    horizon = model.time_limit or config.eval.horizon
    cache: dict[bytes, tuple[float, float]] = {}
    exact = planning.evaluate_many_exact(model, policies, horizon, cache)
    curve = planning.evaluate_many_exact(model, taken.reshape(-1, model.n_states), horizon, cache)
    curve = curve.reshape(len(seeds), len(checkpoints), 2)
    return ManyResult(
        model=model,
        seeds=list(seeds),
        q_tables=stacked,
        policies=policies,
        timesteps=np.array(steps),
        episode_returns=returns,
        exact_success=exact[:, 0] if model.has_goals else np.full(len(seeds), np.nan),
        exact_return=exact[:, 1],
        seconds=seconds,
        checkpoints=checkpoints,
        checkpoint_success=curve[..., 0],
        checkpoint_return=curve[..., 1],
    )
