"""``rltab train``: train a tabular agent, compare it with value iteration and the exact optimum, save the run."""

from __future__ import annotations

import importlib.util
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from rltab import display, planning, signals
from rltab.config import Config, load_config
from rltab.envs.factory import make_env, make_model
from rltab.errors import ConfigError, RltabError
from rltab.evaluation import report
from rltab.model import TabularModel
from rltab.rundir import (
    check_out,
    create_run_dir,
    finish_recording,
    recording_path,
    save_error,
    save_model,
    saving,
    write_config,
    write_summary,
)
from rltab.runner.solve import solve_model

if TYPE_CHECKING:  # torch, SB3 and numba load only once the config, the env and --out have been checked
    from rltab.algos import TabularAlgorithm
    from rltab.engine.vec_env import TabularVecEnv

OPTIONAL_FORMATS = {"tensorboard": "tensorboard"}  # SB3 logger format -> the rltab extra that provides it


def build_algorithm(config: Config, env: Any, seed: int) -> TabularAlgorithm:
    """Config -> algorithm: the SB3-style constructor call for ``config.algo`` on ``env``."""
    from rltab.algos import ALGORITHMS

    algo, exploration = config.algo, config.algo.exploration
    return ALGORITHMS[algo.name](
        "TabularPolicy",
        env,
        learning_rate=algo.learning_rate,
        gamma=algo.gamma,
        exploration_initial_eps=exploration.initial,
        exploration_final_eps=exploration.final,
        exploration_decay=exploration.decay,
        exploration_fraction=exploration.fraction,
        engine=algo.engine,
        chunk_episodes=math.gcd(config.eval.every, config.logging.every),
        seed=seed,
    )


def training_env(config: Config, source: str) -> gym.Env | TabularVecEnv:
    """One env, or rltab's lean VecEnv of ``env.n_envs`` copies."""
    from rltab.engine.vec_env import TabularVecEnv

    if config.env.n_envs == 1:
        return make_env(config.env, source)
    return TabularVecEnv([make_env(config.env, source) for _ in range(config.env.n_envs)])


def check_formats(config: Config, source: str) -> None:
    """Refuse SB3 logger formats whose optional package is not installed, naming the extra that provides it."""
    for name in config.logging.formats:
        extra = OPTIONAL_FORMATS.get(name)
        if extra is not None and importlib.util.find_spec(name) is None:
            raise ConfigError(
                source, "logging.formats", f"{name} is not installed; install it with pip install 'rltab[{extra}]'"
            )


def _rate(value: float | None) -> str:
    return "  n/a " if value is None else f"{value:.4f}"


def run_train(
    config_path: str,
    overrides: list[str],
    out: str | None = None,
    rerun: bool = True,
    spawn: bool = False,
    quiet: bool = False,
) -> bool:
    """The whole ``train`` command. Returns True when interrupted (the run is saved all the same)."""
    config = load_config(config_path, overrides)
    if config.train is None:
        raise ConfigError(config_path, "train", "missing: rltab train needs train.episodes or train.timesteps")
    check_formats(config, config_path)
    check_out(out)
    eval_env, model = make_model(config.env, config_path)  # the env the model was read from evaluates too
    horizon = model.time_limit or config.eval.horizon
    env = training_env(config, config_path)

    # Exact baseline on the same env: value iteration with the run's discount, and the finite-horizon optimum.
    baseline, _ = solve_model(model, config, config.baseline_gamma)
    baseline_eval = planning.evaluate_policy_exact(model, baseline.policy, horizon)
    optimum = planning.finite_horizon_optimum(model, horizon)

    from stable_baselines3.common.logger import configure

    from rltab.callbacks import PeriodicEvaluation
    from rltab.engine.compiled import load_kernel
    from rltab.engine.core import UNLIMITED

    seed = config.train.seed
    try:
        algorithm = build_algorithm(config, env, seed)
    except RltabError as exc:  # e.g. engine: compiled on an env it cannot simulate
        raise ConfigError(config_path, "algo.engine", str(exc)) from None
    if config.algo.engine != "python" and algorithm.simulable() is None:
        load_kernel(algorithm.target)  # numba's load (or first compile after install) is not training time
    run_dir = create_run_dir(out, config.out_dir, Path(config_path).stem)
    logger, recorder, evaluation = None, None, None
    interrupted = False
    started = time.perf_counter()
    try:
        try:  # from here on, Ctrl-C or SIGTERM at any point still saves the run and its summary
            write_config(run_dir, config.to_dict())
            logger = configure(str(run_dir), list(dict.fromkeys(["csv", *config.logging.formats])))
            callbacks: list[Any] = []
            if rerun and config.logging.rerun:
                from rltab.callbacks import RerunCallback, RerunOutputFormat
                from rltab.recording import RunRecorder

                spawn = spawn or config.logging.spawn
                recorder = RunRecorder.for_train(
                    recording_path(run_dir), model, config, baseline, algorithm.n_tables, spawn=spawn
                )
                logger.output_formats.append(RerunOutputFormat(recorder))
                callbacks.append(RerunCallback(recorder, every=config.logging.every, baseline=baseline))
            algorithm.set_logger(logger)
            evaluation = PeriodicEvaluation(
                eval_env, model, config.eval.every, config.eval.episodes, horizon, config.train.seed + 10_000, recorder
            )
            evaluation.width = max(5, len(str(config.train.episodes or 0)))
            callbacks.insert(0, evaluation)

            print(f"=== {config.name} ===")
            print(f"States: {model.n_states}, Actions: {model.n_actions}")
            print()
            print("Training:", flush=True)
            show_bar = config.logging.progress_bar and not quiet and sys.stderr.isatty()
            started = time.perf_counter()
            algorithm.learn(
                total_timesteps=config.train.timesteps or UNLIMITED,
                max_episodes=config.train.episodes,
                callback=callbacks,
                progress_bar=show_bar,
                log_interval=config.eval.every,
            )
        except KeyboardInterrupt:
            interrupted = True
            print("\nInterrupted: saving what was learned so far.", file=sys.stderr, flush=True)
        train_seconds = time.perf_counter() - started - (evaluation.seconds if evaluation else 0.0)
        try:
            signals.pause_for_test("final-evaluation")
            summary = _finish(config, model, algorithm, eval_env, horizon, baseline, baseline_eval, optimum)
        except KeyboardInterrupt:
            interrupted = True
            print("\nInterrupted: saving without the final evaluation.", file=sys.stderr, flush=True)
            summary = {**_facts(config, algorithm), "final_evaluation": "interrupted"}
        with saving(run_dir):
            signals.pause_for_test("saving")
            save_model(algorithm, run_dir)
            summary.update(
                interrupted=interrupted,
                seed=seed,
                wall_seconds=time.perf_counter() - started,
                train_seconds=train_seconds,
                steps_per_second=algorithm.num_timesteps / max(train_seconds, 1e-9),
                eval_curve=[
                    {"episode": e, "success_rate": s, "mean_return": r} for e, s, r in getattr(evaluation, "curve", [])
                ],
                model=str(run_dir / "model.zip"),
                progress=str(run_dir / "progress.csv"),
            )
            if logger is not None:
                logger.close()
            if recorder is not None:
                summary["recording"] = str(run_dir / "recording.rrd")
                recorder.log_summary(summary)
                finish_recording(recorder, run_dir)
            write_summary(run_dir, summary, interrupted)
    except OSError as exc:  # a full disk while training (SB3's CSV log) is reported as while saving
        raise save_error(run_dir, exc) from None
    finally:
        if logger is not None:
            logger.close()
        if recorder is not None:
            recorder.close()
        env.close()
        eval_env.close()
    print(
        f"Trained {algorithm.num_timesteps:,} steps in {train_seconds:.2f} s "
        f"({summary['steps_per_second']:,.0f} steps/s, {algorithm.engine_used} engine)"
    )
    print(f"Run saved to {run_dir}")
    return interrupted


def _facts(config: Config, algorithm: Any) -> dict[str, Any]:
    """What a run's summary says whatever happened: the command, the config's names, the counters."""
    return {
        "command": "train",
        "name": config.name,
        "algo": config.algo.name,
        "engine": algorithm.engine_used,
        "env_id": config.env.id,
        "episodes": algorithm._episode_num,
        "timesteps": algorithm.num_timesteps,
    }


def _finish(
    config: Config,
    model: TabularModel,
    algorithm: Any,
    eval_env: Any,
    horizon: int,
    baseline: planning.Solution,
    baseline_eval: planning.Evaluation,
    optimum: planning.Evaluation,
) -> dict[str, Any]:
    """Final evaluation, the chapter's closing lines and the comparison with the exact solutions."""
    policy = algorithm.greedy_policy()
    final = report(eval_env, model, policy, config.eval.final_episodes, horizon, config.train.seed + 20_000)
    print()
    print("Learned policy:")
    for line in display.policy_lines(model, policy, spaced=False, indent="  "):
        print(line)
    print()
    if final.success_rate is not None:
        print(f"Final success rate ({config.eval.final_episodes} episodes): {final.success_rate:.2f}")
    print(f"Final mean return ({config.eval.final_episodes} episodes): {final.mean_return:.2f}")
    print()
    what = "success" if model.has_goals else "return"
    learned = final.exact_success_rate if model.has_goals else final.exact_return
    base = baseline_eval.success if model.has_goals else baseline_eval.expected_return
    best = optimum.success if model.has_goals else optimum.expected_return
    print(f"Exact {what} within {horizon} steps (from the model):")
    print(f"  learned policy     {_rate(learned)}")
    converged = "" if baseline.converged else f", NOT converged in {baseline.iterations} iterations"
    print(f"  value iteration    {_rate(base)}   (gamma = {config.baseline_gamma}{converged})")
    print(f"  best possible      {_rate(best)}   (finite-horizon optimum)")
    if model.has_goals and not np.allclose(
        [learned, base, best], [final.exact_return, baseline_eval.expected_return, optimum.expected_return]
    ):
        print(f"Exact expected return within {horizon} steps:")
        print(f"  learned policy     {final.exact_return:.4f}")
        print(f"  value iteration    {baseline_eval.expected_return:.4f}")
        print(f"  best possible      {optimum.expected_return:.4f}")
    print()
    if model.grid_shape is not None:
        print("Learned vs optimal policy:")
        left = display.policy_lines(model, policy, spaced=False, indent="  ")
        right = display.policy_lines(model, baseline.policy, spaced=False)
        for line in display.side_by_side(left, right):
            print(line)
    agree = int((policy == baseline.policy).sum())
    print(f"  ({agree} of {model.n_states} states agree with the value-iteration policy)")
    print()
    recent = algorithm.episode_history.returns[-100:]
    train_return = float(np.mean(recent)) if len(recent) else None
    if train_return is not None:
        print(f"Mean return of the last {len(recent)} training episodes: {train_return:.2f}")
    has_goals = model.has_goals
    return {
        **_facts(config, algorithm),
        "horizon": horizon,
        "gamma": config.algo.gamma,
        "baseline_gamma": config.baseline_gamma,
        "converged": baseline.converged,  # the baseline's value iteration within solve.max_iterations
        "success_rate": final.success_rate,
        "mean_return": final.mean_return,
        "train_return_mean": train_return,
        "exact_success_rate": final.exact_success_rate,
        "baseline_success_rate": baseline_eval.success if has_goals else None,
        "optimal_success_rate": optimum.success if has_goals else None,
        "exact_return": final.exact_return,
        "baseline_return": baseline_eval.expected_return,
        "optimal_return": optimum.expected_return,
        "policy": policy.tolist(),
        "baseline_policy": baseline.policy.tolist(),
        "policy_agreement": agree / model.n_states,
    }
