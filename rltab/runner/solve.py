"""``rltab solve``: exact value or policy iteration, printed like the chapter and saved as a run."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from rltab import display, planning, startup
from rltab.config import Config, load_config
from rltab.envs.factory import make_model
from rltab.errors import SaveError
from rltab.model import TabularModel
from rltab.rundir import (
    create_run_dir,
    finish_recording,
    recording_path,
    remove_run_dir,
    save_error,
    saving,
    write_config,
    write_summary,
)

LIST_LIMIT = 100  # print the whole value function up to this many states
CHAPTER_GRID_STATES = 9  # grids larger than the chapter's get a value heat map beside the arrows


def solve_model(
    model: TabularModel, config: Config, gamma: float, on_sweep: planning.SweepCallback | None = None
) -> tuple[planning.Solution, float]:
    """Run the configured planner; return the solution and the seconds spent in the solver alone."""
    start = time.perf_counter()
    if config.solve.method == "policy_iteration":
        solution = planning.policy_iteration(model, gamma, config.solve.max_iterations, on_sweep)
    else:
        solution = planning.value_iteration(model, gamma, config.solve.threshold, config.solve.max_iterations, on_sweep)
    return solution, time.perf_counter() - start


def optimum_summary(model: TabularModel, horizon: int | None) -> dict[str, Any]:
    """The finite-horizon optimum where the env has a time limit (or a horizon is given)."""
    if horizon is None:
        return {}
    best = planning.finite_horizon_optimum(model, horizon)
    result: dict[str, Any] = {"horizon": horizon, "optimal_return": best.expected_return}
    if model.has_goals:
        result["optimal_success_rate"] = best.success
    return result


def finite_horizon_summary(model: TabularModel, gamma: float, horizon: int) -> tuple[list[str], dict[str, Any]]:
    """``solve.horizon``: the discounted finite-horizon solution, printed per step, and its summary entry."""
    solution = planning.finite_horizon(model, gamma, horizon)
    lines = ["", f"Finite horizon, {horizon} steps (gamma = {gamma:g}): V_t and the action at step t"]
    if model.n_states <= LIST_LIMIT:
        for t in range(horizon):
            actions = " ".join(model.arrows(solution.policy[t]))
            lines.append(f"  t = {t:>3}  V = {display.value_list(solution.values[t])}  actions: {actions}")
    else:
        lines.append(f"  V from the start distribution at t = 0: {float(model.start @ solution.values[0]):.2f}")
    entry = {"horizon": horizon, "values": solution.values.tolist(), "policy": solution.policy.tolist()}
    return lines, entry


def solution_lines(model: TabularModel, solution: planning.Solution, name: str, color: bool) -> list[str]:
    """The chapter's output: header, policy arrows, value function, iteration count."""
    lines = [f"=== {name} ===", "Optimal policy:"]
    if model.grid_shape is not None and model.n_states > CHAPTER_GRID_STATES:
        lines += display.policy_and_values(model, solution.policy, solution.values, color)
    else:
        lines += display.policy_lines(model, solution.policy)
    lines.append("")
    if model.n_states <= LIST_LIMIT:
        lines.append(f"Value function: {display.value_list(solution.values)}")
    else:
        expected = float(model.start @ solution.values)
        lines.append(f"Value function: {model.n_states} states; expected V from the start distribution {expected:.2f}")
    lines.append(f"Iterations: {solution.iterations}" + ("" if solution.converged else " (max_iterations reached)"))
    return lines


def run_solve(
    config_path: str, overrides: list[str], out: str | None = None, rerun: bool = True, spawn: bool = False
) -> Path:
    """The whole ``solve`` command; returns the run directory."""
    config = load_config(config_path, overrides)
    env, model = make_model(config.env, config_path)
    env.close()
    gamma = config.baseline_gamma
    horizon = model.time_limit
    run_dir = create_run_dir(out, config.out_dir, Path(config_path).stem)
    recorder = None
    try:
        write_config(run_dir, config.to_dict())
        if rerun and config.logging.rerun:
            from rltab.recording import RunRecorder

            spawn = spawn or config.logging.spawn
            recorder = RunRecorder.for_solve(recording_path(run_dir), model, config, spawn=spawn)
        startup.loaded()
        solution, seconds = solve_model(model, config, gamma, recorder.log_sweep if recorder else None)
        for line in solution_lines(model, solution, config.name, display.use_color()):
            print(line)
        summary: dict[str, Any] = {
            "command": "solve",
            "name": config.name,
            "env_id": config.env.id,
            "method": config.solve.method,
            "gamma": gamma,
            "iterations": solution.iterations,
            "converged": solution.converged,
            "values": solution.values.tolist(),
            "policy": solution.policy.tolist(),
            "solve_seconds": seconds,
            **optimum_summary(model, horizon),
        }
        if horizon is not None:
            exact = planning.evaluate_policy_exact(model, solution.policy, horizon)
            summary["policy_return"] = exact.expected_return
            if model.has_goals:
                summary["policy_success_rate"] = exact.success
            if model.has_goals and model.terminated.any():  # episodic: reaching the goal is the question
                print(
                    f"Success within {horizon} steps: this policy {exact.success:.4f}, "
                    f"best possible {summary['optimal_success_rate']:.4f}"
                )
        if config.solve.horizon is not None:
            lines, summary["finite_horizon"] = finite_horizon_summary(model, gamma, config.solve.horizon)
            print("\n".join(lines))
        if config.solve.sweep:
            summary["sweep"] = gamma_sweep(model, config)
        with saving(run_dir):
            if recorder is not None:
                summary["recording"] = str(run_dir / "recording.rrd")
                recorder.log_solution(solution, summary)
                finish_recording(recorder, run_dir)
            write_summary(run_dir, summary)
    except SaveError:  # the run stays, marked incomplete
        raise
    except OSError as exc:
        raise save_error(run_dir, exc) from None
    except BaseException:  # interrupted or refused (a planner that diverged) before the result: nothing to keep
        if recorder is not None:
            recorder.close()
        remove_run_dir(run_dir)
        raise
    finally:
        if recorder is not None:
            recorder.close()
    print(f"Run saved to {run_dir}")
    return run_dir


def gamma_sweep(model: TabularModel, config: Config) -> list[dict[str, Any]]:
    """Practice problem (b): solve once per discount factor; print iterations and V(start) for each."""
    start = int(np.argmax(model.start))
    rows = []
    print()
    print(f"{'gamma':>6}  {'iterations':>10}  {f'V({start})':>10}")
    for gamma in config.solve.sweep or []:
        solution, _ = solve_model(model, config, gamma)
        print(f"{gamma:>6.2f}  {solution.iterations:>10d}  {solution.values[start]:>10.2f}")
        rows.append(
            {
                "gamma": gamma,
                "iterations": solution.iterations,
                "value_start": float(solution.values[start]),
                "values": solution.values.tolist(),
                "policy": solution.policy.tolist(),
            }
        )
    return rows
