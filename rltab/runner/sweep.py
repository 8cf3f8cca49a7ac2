"""``rltab sweep``: one config trained over many seeds at once (compiled engine), judged exactly."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np

from rltab import planning
from rltab.config import load_config
from rltab.engine.many import train_many
from rltab.errors import ConfigError
from rltab.rundir import create_run_dir, write_config, write_summary
from rltab.runner.solve import solve_model
from rltab.scaleout import open_executor, train_seeds

CURVE_POINTS = 10


def stable_from(policies_success: np.ndarray, checkpoints: np.ndarray) -> np.ndarray:
    """Per seed, the first checkpoint after which the exact success of the greedy policy no longer changes."""
    final = policies_success[:, -1:]
    changed = np.abs(policies_success - final) > 1e-12
    last_change = np.where(changed.any(axis=1), changed.shape[1] - 1 - np.argmax(changed[:, ::-1], axis=1), -1)
    index = np.minimum(last_change + 1, len(checkpoints) - 1)
    return checkpoints[index]


def run_sweep(
    config_path: str, overrides: list[str], seeds: int, out: str | None, workers: int | None, ray: str | None = None
) -> Path:
    """The whole ``sweep`` command; returns the run directory. ``ray``: run the seeds as Ray tasks (``""`` for a
    local instance, else a cluster's address); the results are the same."""
    if seeds < 1:
        raise ConfigError("--seeds", "", f"must be at least 1, got {seeds}")
    config = load_config(config_path, overrides)
    if config.algo.engine == "python":
        print("Note: rltab sweep always trains with the compiled engine (algo.engine is ignored).")
    if config.train is None or config.train.episodes is None:
        raise ConfigError(config_path, "train.episodes", "missing: rltab sweep needs an episode budget")
    if config.train.timesteps is not None:
        raise ConfigError(config_path, "train.timesteps", "rltab sweep budgets by train.episodes alone; remove it")
    base_seed = config.train.seed
    every = max(1, config.train.episodes // CURVE_POINTS)
    executor = open_executor(ray) if ray is not None else None  # before the run directory: Ray may be unreachable
    run_dir = create_run_dir(out, config.out_dir, f"{Path(config_path).stem}-sweep")
    try:
        write_config(run_dir, config.to_dict())
        seed_list = list(range(base_seed, base_seed + seeds))
        if executor is None:
            result = train_many(config, seed_list, workers, config_path, every)
        else:
            result = train_seeds(executor, config, seed_list, config_path, every)
    except BaseException:  # refused or interrupted before any result: leave no half-written run behind
        shutil.rmtree(run_dir, ignore_errors=True)
        raise
    finally:
        if executor is not None:
            executor.close()
    model = result.model
    horizon = model.time_limit or config.eval.horizon
    baseline, _ = solve_model(model, config, config.baseline_gamma)
    optimum = planning.finite_horizon_optimum(model, horizon)
    success = result.exact_success if model.has_goals else result.exact_return
    what = "success" if model.has_goals else "return"
    best = optimum.success if model.has_goals else optimum.expected_return
    print(f"=== {config.name}: {seeds} seeds ===")
    print(f"Exact {what} within {horizon} steps of each learned greedy policy (best possible {best:.4f}):")
    print(
        f"  mean {success.mean():.4f} ± {success.std():.4f} (std), median {np.median(success):.4f}, "
        f"10% quantile {np.quantile(success, 0.1):.4f}, min {success.min():.4f}, max {success.max():.4f}"
    )
    baseline_eval = planning.evaluate_policy_exact(model, baseline.policy, horizon)
    online = np.array([returns[-100:].mean() for returns in result.episode_returns])
    summary: dict[str, Any] = {
        "command": "sweep",
        "name": config.name,
        "algo": config.algo.name,
        "env_id": config.env.id,
        "seeds": result.seeds,
        "episodes": config.train.episodes,
        "timesteps": result.timesteps.tolist(),
        "train_seconds": result.seconds,
        "steps_per_second": result.steps_per_second,
        "mean": float(success.mean()),
        "std": float(success.std()),
        "median": float(np.median(success)),
        "exact_return": result.exact_return.tolist(),
        "baseline_return": baseline_eval.expected_return,
        "optimal_return": optimum.expected_return,
        "train_return_last100": online.tolist(),
    }
    if model.has_goals:
        summary.update(
            exact_success_rate=success.tolist(),
            baseline_success_rate=baseline_eval.success,
            optimal_success_rate=optimum.success,
        )
    exact_return = result.exact_return
    best_return = optimum.expected_return
    print(f"  exact return of the greedy policy: mean {exact_return.mean():.3f}, best possible {best_return:.3f}")
    print(f"  return while training (last 100 episodes): mean {online.mean():.3f} ± {online.std():.3f}")
    states = np.arange(model.n_states)
    gaps = baseline.values[None, :] - baseline.q_values[states[None, :], result.policies]
    suboptimal = gaps > 1e-6 * np.maximum(1.0, np.abs(baseline.values))
    reached = np.stack([planning.reachable(model, policy) for policy in result.policies])
    optimal = ~(suboptimal & reached).any(axis=1)
    gamma = config.baseline_gamma
    print(
        f"  seeds whose greedy policy is optimal (gamma {gamma}) in every state it reaches: {optimal.sum()} of {seeds}"
    )
    summary["optimal_policy_seeds"] = int(optimal.sum())
    if model.has_goals:
        reached = int((success >= 0.95 * best).sum())
        print(f"  seeds within 5% of the optimum: {reached} of {seeds}")
        summary["within_5_percent"] = reached
        curve = result.checkpoint_success.mean(axis=0)
        print("Learning curve (mean exact success over seeds):")
        for episode, value in zip(result.checkpoints, curve):
            print(f"  episode {episode:7d}  {value:.4f}")
        stable = stable_from(result.checkpoint_success, result.checkpoints)
        print(f"Greedy policy settled (its exact success stops changing) by episode {int(np.median(stable))} (median)")
        summary.update(
            curve_episodes=result.checkpoints.tolist(),
            curve_mean=curve.tolist(),
            settled_episode_median=float(np.median(stable)),
        )
    print(
        f"Trained {seeds} × {config.train.episodes:,} episodes ({result.timesteps.sum():,} steps) in "
        f"{result.seconds:.2f} s ({result.steps_per_second / 1e6:.1f}M steps/s)"
    )
    write_summary(run_dir, summary)
    print(f"Run saved to {run_dir}")
    return run_dir
