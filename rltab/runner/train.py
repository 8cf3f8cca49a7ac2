"""``rltab train``: train a tabular agent, compare it with value iteration and the exact optimum, save the run.

An env without a transition model (no ``P`` table) trains the same way, with observations indexed by
``rltab.spaces``; the exact figures are then "not available" and the summary holds null for them.
"""

from __future__ import annotations

import errno
import importlib.util
import math
import sys
import time
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from rltab import display, planning, signals, startup
from rltab.config import Config, load_config
from rltab.envs import blackjack
from rltab.envs.factory import check_episodes_end, make_env, make_model
from rltab.errors import ConfigError, EnvContractError, RltabError, StopTraining, install_hint
from rltab.evaluation import report
from rltab.model import TabularModel, action_labels, no_model_reason, time_limit_of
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
from rltab.spaces import DiscreteIndex, StateCapError, StateIndex, is_continuous, make_index, needs_index

if TYPE_CHECKING:  # torch, SB3 and numba load only once the config, the env and --out have been checked
    from rltab.algos import TabularAlgorithm
    from rltab.engine.vec_env import TabularVecEnv

STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG, errno.EIO})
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
        max_states=algo.max_states,
        action_mask=config.env.action_mask,
        seed=seed,
    )


def training_env(config: Config, source: str, index: StateIndex | None = None) -> gym.Env | TabularVecEnv:
    """One env, or rltab's lean VecEnv of ``env.n_envs`` copies (always, when observations need an index)."""
    from rltab.engine.vec_env import TabularVecEnv

    if config.env.n_envs == 1 and index is None:
        return make_env(config.env, source)
    return TabularVecEnv([make_env(config.env, source) for _ in range(config.env.n_envs)], index)


def check_formats(config: Config, source: str) -> None:
    """Refuse SB3 logger formats whose optional package is not installed, naming the extra that provides it."""
    for name in config.logging.formats:
        extra = OPTIONAL_FORMATS.get(name)
        if extra is not None and importlib.util.find_spec(name) is None:
            raise ConfigError(
                source, "logging.formats", f"{name} is not installed; install it with {install_hint(extra)}"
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
    # the env the model was read from evaluates too; without a model, observations are indexed
    eval_env, model = make_model(config.env, config_path, required=False)
    if model is not None:
        try:
            check_episodes_end(model, config_path)
        except ConfigError:
            eval_env.close()
            raise
    space = eval_env.observation_space
    index = make_index(space, config.algo.max_states) if model is None and needs_index(space) else None
    if index is not None and is_continuous(space):
        warnings.warn(
            f"{config_path}: {config.env.id} observes real numbers (a float Box): each distinct observation is its "
            "own state, so little of what is learned carries over; discretise them first (an ObservationWrapper)",
            stacklevel=2,
        )
    horizon = (model.time_limit if model is not None else time_limit_of(eval_env)) or config.eval.horizon
    if model is None and config.algo.engine == "compiled":
        eval_env.close()
        reason = f"{no_model_reason(config.env.id)} to simulate; use python or auto"
        raise ConfigError(config_path, "algo.engine", f"engine 'compiled' cannot be used: {reason}")
    env = training_env(config, config_path, index)

    # Exact baseline on the same env: value iteration with the run's discount, and the finite-horizon optimum.
    baseline = baseline_eval = optimum = None
    if model is not None:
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
        masked = algorithm.tabular_model.mask is not None  # simulable: it has a model
        load_kernel(algorithm.target, masked)  # numba's load (or first compile after install) is not training time
    run_dir = create_run_dir(out, config.out_dir, Path(config_path).stem)
    logger, recorder, evaluation = None, None, None
    interrupted = False
    stopped: StopTraining | None = None
    failed: Exception | None = None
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
                with signals.held():  # a Ctrl-C while the recording opens comes once it exists, to be saved
                    recorder = RunRecorder.for_train(
                        recording_path(run_dir),
                        model,
                        config,
                        baseline,
                        algorithm.n_tables,
                        spawn=spawn,
                        shape=algorithm.q_tables.shape[1:],
                        index=index,
                    )
                logger.output_formats.append(RerunOutputFormat(recorder))
                callbacks.append(RerunCallback(recorder, every=config.logging.every, baseline=baseline))
            algorithm.set_logger(logger)
            startup.loaded()
            evaluation = PeriodicEvaluation(
                eval_env,
                model,
                config.eval.every,
                config.eval.episodes,
                horizon,
                config.train.seed + 10_000,
                recorder,
                index,
            )
            evaluation.width = max(5, len(str(config.train.episodes or 0)))
            callbacks.insert(0, evaluation)

            print(f"=== {config.name} ===")
            n_states, n_actions = algorithm.q_tables.shape[1:]
            if index is not None and not index.exact:
                print(f"States: up to {n_states} (indexed as seen), Actions: {n_actions}")
            else:
                print(f"States: {n_states}, Actions: {n_actions}")
            print()
            episodes = config.train.episodes
            unevaluated = episodes is not None and episodes < config.eval.every
            note = f" (no evaluation on the way: eval.every = {config.eval.every} episodes)" if unevaluated else ""
            print(f"Training:{note}", flush=True)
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
        except StopTraining as exc:  # the run so far is saved, then the command exits 2 with the message
            stopped = exc
        except Exception as exc:  # the env (or a callback) raised: the run so far is saved, then the error goes on
            if _reported_apart(exc):
                raise
            failed = exc
        train_seconds = time.perf_counter() - started - (evaluation.seconds if evaluation else 0.0)
        try:
            signals.pause_for_test("final-evaluation")
            if failed is None:
                summary = _finish(config, model, algorithm, eval_env, horizon, baseline, baseline_eval, optimum, index)
            else:
                summary = {**_facts(config, algorithm), "final_evaluation": "not run: training failed"}
        except KeyboardInterrupt:
            interrupted = True
            print("\nInterrupted: saving without the final evaluation.", file=sys.stderr, flush=True)
            summary = {**_facts(config, algorithm), "final_evaluation": "interrupted"}
        except EnvContractError as exc:  # the env broke its contract when evaluated: the run is saved without it
            stopped = stopped or exc
            summary = {**_facts(config, algorithm), "final_evaluation": f"not run: {exc}"}
        except Exception as exc:  # the env raised while evaluated: the run is saved without it, then the error goes on
            if _reported_apart(exc):
                raise
            failed = exc
            summary = {**_facts(config, algorithm), "final_evaluation": f"not run: {_error_line(exc)}"}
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
            if stopped is not None:
                summary["stopped"] = str(stopped)
            if failed is not None:
                summary["error"] = _error_line(failed)
            if logger is not None:
                logger.close()
            if recorder is not None:
                summary["recording"] = str(run_dir / "recording.rrd")
                recorder.log_summary(summary)
                finish_recording(recorder, run_dir)
            status = "interrupted" if interrupted else "failed" if failed else "stopped" if stopped else "complete"
            write_summary(run_dir, summary, status)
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
    if failed is not None:
        print(f"rltab: {_error_line(failed)}: the run so far is saved in {run_dir}; the traceback:", file=sys.stderr)
        raise failed
    if stopped is not None:
        key = "algo.max_states" if isinstance(stopped, StateCapError) else "env.id"
        raise ConfigError(config_path, key, f"{stopped} (the run so far is saved in {run_dir})")
    return interrupted


def _reported_apart(exc: Exception) -> bool:
    """rltab's own one-line errors (a bad value, a run that cannot be saved) and a full or read-only disk (SB3's CSV
    log writes during training): not a failure of the env."""
    return isinstance(exc, RltabError) or (isinstance(exc, OSError) and exc.errno in STORAGE_ERRNOS)


def _error_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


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
    model: TabularModel | None,
    algorithm: Any,
    eval_env: Any,
    horizon: int,
    baseline: planning.Solution | None,
    baseline_eval: planning.Evaluation | None,
    optimum: planning.Evaluation | None,
    index: StateIndex | None = None,
) -> dict[str, Any]:
    """Final evaluation, the chapter's closing lines and the comparison with the exact solutions."""
    policy = algorithm.greedy_policy()
    episodes = config.eval.final_episodes
    final = report(eval_env, model, policy, episodes, horizon, config.train.seed + 20_000, index)
    print()
    print("Learned policy:")
    for line in _policy_lines(model, algorithm, policy, index, eval_env):
        print(line)
    print()
    if final.success_rate is not None:
        print(f"Final success rate ({episodes} episodes): {final.success_rate:.2f}")
    print(f"Final mean return ({episodes} episodes): {final.mean_return:.2f}")
    extra: dict[str, Any] = {}
    if model is None:
        print(f"Final mean episode length ({episodes} episodes): {final.mean_length:.2f}")
        if blackjack.is_blackjack(index):
            reference = report(
                eval_env, None, blackjack.stick_on_20(index), episodes, horizon, config.train.seed + 20_000, index
            )
            print(f"Mean return of 'stick on 20 or 21' ({episodes} episodes): {reference.mean_return:.4f}")
            print(f"Mean return of the learned greedy policy ({episodes} episodes): {final.mean_return:.4f}")
            extra["stick_on_20_return"] = reference.mean_return
    print()
    if model is None or baseline is None or baseline_eval is None or optimum is None:
        unavailable = f"not available: {no_model_reason(config.env.id)}"
        print("Exact success and return (from the model):")
        print(f"  learned policy     {unavailable}")
        print(f"  value iteration    {unavailable}")
        print(f"  best possible      {unavailable}")
        print()
    else:
        _exact_lines(config, model, policy, final, horizon, baseline, baseline_eval, optimum)
    recent = algorithm.episode_history.returns[-100:]
    train_return = float(np.mean(recent)) if len(recent) else None
    if train_return is not None:
        print(f"Mean return of the last {len(recent)} training episodes: {train_return:.2f}")
    has_goals = model is not None and model.has_goals
    summary = {
        **_facts(config, algorithm),
        "horizon": horizon,
        "gamma": config.algo.gamma,
        "baseline_gamma": config.baseline_gamma,
        "converged": baseline.converged if baseline else None,  # the baseline's value iteration within max_iterations
        "success_rate": final.success_rate,
        "mean_return": final.mean_return,
        "mean_length": final.mean_length,
        "train_return_mean": train_return,
        "exact_success_rate": final.exact_success_rate,
        "baseline_success_rate": baseline_eval.success if has_goals and baseline_eval else None,
        "optimal_success_rate": optimum.success if has_goals and optimum else None,
        "exact_return": final.exact_return,
        "baseline_return": baseline_eval.expected_return if baseline_eval else None,
        "optimal_return": optimum.expected_return if optimum else None,
        "policy": policy.tolist(),
        "baseline_policy": baseline.policy.tolist() if baseline else None,
        "policy_agreement": float(np.mean(policy == baseline.policy)) if baseline else None,
        **extra,
    }
    if model is None:  # the rows: an index of the env's observations, or its Discrete states themselves
        summary["exact_unavailable"] = no_model_reason(config.env.id)
        summary["state_index"] = index.kind if index is not None else DiscreteIndex.kind
        seen = getattr(index, "size", None)  # a growing index knows; else the rows learning changed
        summary["states_seen"] = int(seen if seen is not None else _visited(algorithm).sum())
    return summary


def _visited(algorithm: Any) -> np.ndarray:
    """The rows of the table that learning ever changed (a row never visited stays all zero)."""
    return (algorithm.q_tables != 0).any(axis=(0, 2))


def _policy_lines(
    model: TabularModel | None, algorithm: Any, policy: np.ndarray, index: StateIndex | None, env: gym.Env
) -> list[str]:
    """The learned policy: arrows over the map, Blackjack's two grids, or a grid over the parts of a tuple."""
    if model is not None:
        return display.policy_lines(model, policy, spaced=False, indent="  ")
    if blackjack.is_blackjack(index):
        return ["  (S stick, H hit; rows: player sum, columns: dealer's card)", *blackjack.policy_grids(index, policy)]
    names, arrows = action_labels(env, algorithm.q_tables.shape[2])
    if index is None or isinstance(index, DiscreteIndex):  # Discrete states, from 0 or from the space's start
        return ["  " + " ".join((arrows or names)[int(a)] for a in policy)]
    return display.index_policy_lines(index, policy, arrows or names, _visited(algorithm))


def _exact_lines(
    config: Config,
    model: TabularModel,
    policy: np.ndarray,
    final: Any,
    horizon: int,
    baseline: planning.Solution,
    baseline_eval: planning.Evaluation,
    optimum: planning.Evaluation,
) -> None:
    """The exact comparison: the learned policy, value iteration's and the finite-horizon optimum."""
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
    agree = policy == baseline.policy
    as_good = int(
        (planning.best_actions(baseline.q_values, model.mask)[np.arange(model.n_states), policy] & ~agree).sum()
    )
    tied = f"; {as_good} more {'takes' if as_good == 1 else 'take'} an action it rates just as good" if as_good else ""
    print(f"  ({agree.sum()} of {model.n_states} states agree with the value-iteration policy{tied})")
    print()
