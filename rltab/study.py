"""Studies: the grid points of ``rltab sweep`` trained over seeds, and the statistics of their results.

``run_jobs(jobs, map_fn)`` is the one seam between a study and where it runs: each ``Job`` (a point's
resolved config and its seeds; plain data, picklable) goes through ``map_fn(run_job, jobs)`` and comes back
as a ``PointResult`` (per-seed metrics and learning curves; no tables, small). The default runs the points in
a thread pool with one thread per core, each point's seeds in one compiled-engine ``train_many`` call: the
kernel releases the GIL, so the cores stay busy the way ``train_many`` keeps them busy over seeds. Any
``map``-like function works instead (``map`` itself, an executor's ``map``, or Ray tasks).

Points whose env the compiled engine cannot simulate (or with ``algo.engine: python``) train through the
SB3 algorithm classes on the real env, one seed after another, and are judged the same way.
"""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from rltab import planning, signals
from rltab.config import Config, data_key, validate
from rltab.engine.many import ManyResult, judge, train_many
from rltab.envs.factory import check_episodes_end, make_model
from rltab.errors import ConfigError
from rltab.model import TabularModel
from rltab.scaleout import MapInterrupted, Report, cancel_queued, run_pieces

# Per-seed metrics of a point, in the order of results.csv and the terminal table.
METRICS = (
    "exact_success", "exact_return", "train_return", "train_return_last100", "settled_episode", "optimal_policy"
)  # fmt: skip
METRIC_LABELS = {
    "exact_success": "exact success of the greedy policy",
    "exact_return": "exact return of the greedy policy",
    "train_return": "return while training (mean over all episodes)",
    "train_return_last100": "return while training (last 100 episodes)",
    "settled_episode": "episode the greedy policy settled by",
    "optimal_policy": "greedy policy optimal (value iteration, same gamma) in every state it reaches",
}
# Learning curves: at each checkpoint, the greedy policy judged exactly, and the training episodes since the last.
CURVES = ("exact_success", "exact_return", "train_return")
CONFIDENCE = 0.95
CI_METHOD = "Student t interval of the mean over seeds (95%), clipped to the metric's range"
UNBOUNDED = (-np.inf, np.inf)


@dataclass(frozen=True)
class Job:
    """One grid point to train: its grid values, its resolved config (as data) and its seeds."""

    index: int
    values: dict[str, Any]
    config: dict[str, Any]
    seeds: tuple[int, ...]
    engine: str  # "compiled" or "python"
    checkpoint_every: int
    source: str = "config"
    workers: int = 1  # threads for the point's seeds (compiled engine)
    masked: bool = False  # its env has an action mask (the compiled kernel's masked variant)


@dataclass
class PointResult:
    """What one point learned, per seed, and its learning curves (seeds × checkpoints)."""

    index: int
    values: dict[str, Any]
    engine: str
    seeds: list[int]
    metrics: dict[str, np.ndarray]  # name -> (seeds,)
    steps: np.ndarray  # (seeds,)
    seconds: float  # training wall time of the point
    checkpoints: np.ndarray  # (C,) episodes
    curves: dict[str, np.ndarray]  # name -> (seeds, C)
    has_goals: bool
    optimal_success: float | None
    optimal_return: float
    horizon: int
    bounds: dict[str, tuple[float, float]]  # metric or curve -> the range it can take (metric_bounds)


def metric_bounds(model: TabularModel) -> dict[str, tuple[float, float]]:
    """The range each metric and curve can take. Intervals are clipped to it: a t interval of values near a bound
    (success rates near 1, returns of an env whose rewards are never positive) would otherwise reach past it."""
    returns = return_bounds(model)
    proportion = (0.0, 1.0)
    return {
        "exact_success": proportion,
        "optimal_policy": proportion,
        "settled_episode": (0.0, np.inf),
        "exact_return": returns,
        "train_return": returns,
        "train_return_last100": returns,
    }


def return_bounds(model: TabularModel) -> tuple[float, float]:
    """The least and greatest return an episode can collect, from the rewards' signs: an episode collects any
    number of rewards of steps that go on, and at most one of a step that ends it. FrozenLake: [0, 1] (its one
    reward ends the episode); CliffWalking: (-inf, 0]; Taxi: (-inf, 20]."""
    possible = model.probs > 0
    going_on, ending = model.rewards[possible & ~model.terminated], model.rewards[possible & model.terminated]
    low = min(0.0, float(ending.min(initial=0.0))) if (going_on >= 0).all() else -np.inf
    high = max(0.0, float(ending.max(initial=0.0))) if (going_on <= 0).all() else np.inf
    return low, high


def stable_from(curve: np.ndarray, checkpoints: np.ndarray) -> np.ndarray:
    """Per seed, the first checkpoint after which the exact metric of the greedy policy no longer changes."""
    final = curve[:, -1:]
    changed = np.abs(curve - final) > 1e-12
    last_change = np.where(changed.any(axis=1), changed.shape[1] - 1 - np.argmax(changed[:, ::-1], axis=1), -1)
    index = np.minimum(last_change + 1, len(checkpoints) - 1)
    return checkpoints[index]


class Probe(NamedTuple):
    """What a point's env means for its training: the engine, whether it has goal states, whether it masks."""

    engine: str  # "compiled" or "python"
    has_goals: bool
    masked: bool  # the compiled kernel's variant for an action mask


def probe_point(config: Config, source: str) -> Probe:
    """How a point trains (compiled where the env allows and ``algo.engine`` does not say python); refuses what
    cannot run, before anything is trained."""
    from rltab.engine.compiled import why_not_simulable

    env, model = make_model(config.env, source)
    reason = why_not_simulable([env])
    env.close()
    check_episodes_end(model, source)
    if reason and config.algo.engine == "compiled":
        raise ConfigError(source, "algo.engine", f"the compiled engine cannot simulate it: {reason}")
    engine = "python" if reason or config.algo.engine == "python" else "compiled"
    return Probe(engine, model.has_goals, model.mask is not None)


def _train_python(config: Config, seeds: Sequence[int], source: str, checkpoint_every: int) -> ManyResult:
    """``train_many``'s result for the python engine: each seed as ``rltab train --seed N`` would train it."""
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.logger import Logger

    from rltab.engine.core import UNLIMITED
    from rltab.runner.train import build_algorithm, training_env

    class Checkpoints(BaseCallback):
        """The greedy policy every ``checkpoint_every`` episodes."""

        chunk_safe = True

        def __init__(self) -> None:
            super().__init__()
            self.policies: list[np.ndarray] = []

        def _on_step(self) -> bool:
            signals.check_abandoned()
            while self.model._episode_num >= (len(self.policies) + 1) * checkpoint_every:
                self.policies.append(self.model.greedy_policy())
            return True

    env, model = make_model(config.env, source)
    env.close()
    episodes = config.train.episodes
    checkpoints = np.arange(checkpoint_every, episodes + 1, checkpoint_every, dtype=np.int64)
    tables, steps, returns, taken = [], [], [], []
    begin = time.perf_counter()
    for seed in seeds:
        env = training_env(config, source)
        algorithm = build_algorithm(config, env, seed)
        algorithm.set_logger(Logger(folder=None, output_formats=[]))
        callback = Checkpoints()
        algorithm.learn(UNLIMITED, callback=callback, max_episodes=episodes, log_interval=episodes)
        env.close()
        tables.append(algorithm.q_tables.copy())
        steps.append(algorithm.num_timesteps)
        returns.append(np.asarray(algorithm.episode_history.returns, dtype=float))
        taken.append(np.array(callback.policies[: len(checkpoints)]).reshape(len(checkpoints), model.n_states))
    seconds = time.perf_counter() - begin
    return judge(model, config, seeds, tables, steps, returns, seconds, checkpoints, np.stack(taken))


def _window_means(returns: np.ndarray, checkpoints: np.ndarray) -> np.ndarray:
    """Mean return of the training episodes after the previous checkpoint, up to each checkpoint."""
    sums = np.concatenate([[0.0], np.cumsum(returns)])
    ends = np.minimum(checkpoints, len(returns))
    starts = np.concatenate([[0], ends[:-1]])
    counts = np.maximum(ends - starts, 1)
    return (sums[ends] - sums[starts]) / counts


_SOLVED: dict[str, Any] = {}  # points of a grid share envs: each exact solution once per process


def _once(key: str, compute: Callable[[], Any]) -> Any:
    if key not in _SOLVED:
        _SOLVED[key] = compute()
    return _SOLVED[key]


def optimal_everywhere(model: Any, solution: planning.Solution, policies: np.ndarray) -> np.ndarray:
    """Per policy: whether it takes an optimal action (for ``solution``) in every state it reaches."""
    states = np.arange(model.n_states)
    gaps = solution.values[None, :] - solution.q_values[states[None, :], policies]
    suboptimal = gaps > 1e-6 * np.maximum(1.0, np.abs(solution.values))
    distinct, index = np.unique(policies, axis=0, return_inverse=True)  # learned policies repeat a lot
    reached = np.stack([planning.reachable(model, policy) for policy in distinct])[index.reshape(-1)]
    return ~(suboptimal & reached).any(axis=1)


def run_job(job: Job) -> PointResult:
    """Train one point over its seeds (compiled engine in one ``train_many`` call, or python) and judge it."""
    config = validate(job.config, job.source)
    seeds = list(job.seeds)
    if job.engine == "compiled":
        result = train_many(config, seeds, job.workers, job.source, job.checkpoint_every)
    else:
        result = _train_python(config, seeds, job.source, job.checkpoint_every)
    model = result.model
    horizon = model.time_limit or config.eval.horizon
    from rltab.runner.solve import solve_model

    env_key = data_key(job.config["env"])
    optimum = _once(f"optimum {env_key} {horizon}", lambda: planning.finite_horizon_optimum(model, horizon))
    solve_key = data_key([job.config["env"], job.config["solve"], config.baseline_gamma])
    baseline = _once(solve_key, lambda: solve_model(model, config, config.baseline_gamma)[0])
    exact_curve = result.checkpoint_success if model.has_goals else result.checkpoint_return
    metrics = {
        "exact_success": result.exact_success,
        "exact_return": result.exact_return,
        "train_return": np.array([r.mean() if len(r) else np.nan for r in result.episode_returns]),
        "train_return_last100": np.array([r[-100:].mean() if len(r) else np.nan for r in result.episode_returns]),
        "settled_episode": stable_from(exact_curve, result.checkpoints).astype(float),
        "optimal_policy": optimal_everywhere(model, baseline, result.policies).astype(float),
    }
    curves = {
        "exact_success": result.checkpoint_success,
        "exact_return": result.checkpoint_return,
        "train_return": np.array([_window_means(r, result.checkpoints) for r in result.episode_returns]),
    }
    if not model.has_goals:
        del metrics["exact_success"], curves["exact_success"]
    return PointResult(
        index=job.index,
        values=dict(job.values),
        engine=job.engine,
        seeds=seeds,
        metrics=metrics,
        steps=result.timesteps,
        seconds=result.seconds,
        checkpoints=result.checkpoints,
        curves=curves,
        has_goals=model.has_goals,
        optimal_success=optimum.success if model.has_goals else None,
        optimal_return=optimum.expected_return,
        horizon=horizon,
        bounds=metric_bounds(model),
    )


MapFn = Callable[[Callable[[Job], PointResult], Sequence[Job]], Iterable[PointResult]]


def threaded_map(workers: int | None = None, report: Report | None = None) -> MapFn:
    """The default ``map_fn``: one thread per core (or ``workers``) over the points, calling ``report`` as each
    finishes. Interrupted, it raises ``MapInterrupted``, from which the finished points can be had."""

    def map_fn(fn: Callable[[Job], PointResult], jobs: Sequence[Job]) -> list[PointResult]:
        pool = ThreadPoolExecutor(max_workers=workers or os.cpu_count() or 1)
        submit = functools.partial(pool.submit, fn)
        try:
            results = run_pieces(submit, [[job] for job in jobs], _only, cancel_queued, report)
        except MapInterrupted:
            pool.shutdown(wait=False)  # MapInterrupted.finish waits for the running points
            raise
        except BaseException:
            pool.shutdown()  # a failed point: the running ones finish first
            raise
        pool.shutdown()
        return results

    return map_fn


def _only(results: list[PointResult]) -> PointResult:
    """The merge of a point that ran as one piece."""
    return results[0]


def run_jobs(jobs: Sequence[Job], map_fn: MapFn | None = None) -> list[PointResult]:
    """Run every job through ``map_fn(run_job, jobs)`` (default: ``threaded_map()``); results in job order."""
    return sorted((map_fn or threaded_map())(run_job, jobs), key=lambda r: r.index)


@functools.cache
def _t_quantile(degrees: int) -> float:
    from scipy import stats

    return float(stats.t.ppf(0.5 + CONFIDENCE / 2, degrees))


def describe(samples: np.ndarray, axis: int = 0, bounds: tuple[float, float] = UNBOUNDED) -> dict[str, np.ndarray]:
    """Mean, sample std, median and the 95% Student t interval of the mean along ``axis`` (NaN for one seed),
    clipped to ``bounds``, the range the values can take."""
    samples = np.asarray(samples, dtype=float)
    n = samples.shape[axis]
    mean = samples.mean(axis=axis)
    std = samples.std(axis=axis, ddof=1) if n > 1 else np.full_like(mean, np.nan)
    half = _t_quantile(n - 1) * std / np.sqrt(n) if n > 1 else np.full_like(mean, np.nan)
    low, high = np.clip(mean - half, *bounds), np.clip(mean + half, *bounds)
    return {"mean": mean, "std": std, "median": np.median(samples, axis=axis), "low": low, "high": high}
