"""``rltab eval``: load a trained model and report its sampled and exact success and return."""

from __future__ import annotations

import sys
from pathlib import Path

from rltab import display, planning
from rltab.config import MAX_EVAL_EPISODES, SEED_LIMIT, EnvConfig, EvalConfig, check, load_config
from rltab.envs.factory import make_model
from rltab.errors import ConfigError, RltabError
from rltab.evaluation import report
from rltab.model import no_model_reason, time_limit_of
from rltab.rundir import is_incomplete
from rltab.spaces import needs_index


def _env_config(spec: object, source: str, action_mask: object, trusted: bool) -> EnvConfig:
    """The env a model file names, checked like a config's ``env`` section (a tampered spec is one line). A
    user's env that this process has not registered comes from the module of its saved entry point: imported
    only when ``trusted``, and registered from the entry point where importing it did not register the id."""
    if not isinstance(spec, dict):
        raise RltabError(f"{source}: the model's env spec is not a mapping")
    fields = {key: spec.get(key) for key in ("id", "kwargs", "max_episode_steps")}
    fields["action_mask"] = action_mask
    entry_point = spec.get("entry_point")
    env_id = fields["id"]
    if isinstance(entry_point, str) and ":" in entry_point and ":" not in str(env_id) and not _registered(env_id):
        module = entry_point.partition(":")[0]
        if not trusted:
            fields["import"] = [module]  # refused by make_model with the line that asks for --allow-import
        else:
            import gymnasium as gym

            from rltab.envs.factory import import_env_modules

            import_env_modules([module], source, "env_spec.entry_point", trusted=True)
            if not _registered(env_id):
                gym.register(id=str(env_id), entry_point=entry_point)
    try:
        return check(fields, EnvConfig, source)
    except ConfigError as exc:
        raise RltabError(f"{source}: the model's env spec has a bad {exc.key}: {exc.message}") from None


def _registered(env_id: object) -> bool:
    """Whether gymnasium knows the id already (gymnasium is imported only once an eval needs it)."""
    import gymnasium as gym

    return isinstance(env_id, str) and env_id in gym.registry


def run_eval(target: str, episodes: int, seed: int = 0, allow_import: bool = False) -> dict:
    """Evaluate ``RUN_DIR`` (its model.zip and config.yaml) or a bare ``MODEL.zip`` (its saved env spec).

    Nothing named inside the files is imported unless ``allow_import`` (``--allow-import``).
    """
    if not 1 <= episodes <= MAX_EVAL_EPISODES:
        raise RltabError(f"--episodes: got {episodes}; allowed: an integer in [1, {MAX_EVAL_EPISODES:_}]")
    if not 0 <= seed < SEED_LIMIT:
        raise RltabError(f"--seed: got {seed}; allowed: an integer in [0, {SEED_LIMIT - 1}]")
    path = Path(target)
    run_config = None
    if path.is_dir():
        incomplete = is_incomplete(path)
        if incomplete:
            print(
                f"Warning: {target} is an incomplete run (it was killed, ran out of disk or is still running); "
                "its files may be from before the end",
                file=sys.stderr,
            )
        if (path / "config.yaml").is_file():
            run_config = load_config(path / "config.yaml")
        path = path / "model.zip"
        if not path.is_file():
            reason = ": it stopped before saving one" if incomplete else " (solve and sweep runs save no model)"
            raise RltabError(f"{target}: this run has no model.zip{reason}")
    elif not path.is_file():
        raise RltabError(f"{target}: no such run directory or model file")
    from rltab.algos import load_model, saved_env  # torch and SB3: only once the arguments are known to be good

    if run_config is not None:
        env_config, source, horizon = run_config.env, str(Path(target) / "config.yaml"), run_config.eval.horizon
    else:
        spec, action_mask = saved_env(path)
        if spec is None:
            raise RltabError(f"{path}: the model does not say which environment it was trained on; pass its run dir")
        env_config = _env_config(spec, str(path), action_mask, allow_import)
        source, horizon = str(path), EvalConfig().horizon
    env, model = make_model(env_config, source, required=False, trusted=allow_import)
    # The env first: a model of indexed observations (MiniGrid's, whose mission text is no plain data) keeps no
    # observation space in its file, so it loads with the env that gives it one.
    try:
        algorithm = load_model(path, env=env if needs_index(env.observation_space) else None)
    except BaseException:
        env.close()
        raise
    index = getattr(algorithm, "state_index", None)
    rows = model.n_states if model is not None else index.n_states if index is not None else env.observation_space.n
    if (rows, env.action_space.n) != algorithm.q_tables.shape[1:]:
        env.close()
        raise RltabError(f"{path}: the model's table does not fit {env_config.id}'s spaces")
    horizon = (model.time_limit if model is not None else time_limit_of(env)) or horizon
    policy = algorithm.greedy_policy()
    result = report(env, model, policy, episodes, horizon, seed, index)
    optimum = planning.finite_horizon_optimum(model, horizon) if model is not None else None
    env.close()
    title = run_config.name if run_config is not None else f"{algorithm.algorithm} on {env_config.id}"
    print(f"=== {title} ({path}) ===")  # a run's own name, as its rltab train printed it
    if model is not None:
        for line in display.policy_lines(model, policy, spaced=False, indent="  "):
            print(line)
        print()
    if result.success_rate is not None:
        print(f"Sampled success rate ({episodes} episodes): {result.success_rate:.3f}")
    print(f"Sampled mean return ({episodes} episodes): {result.mean_return:.3f}")
    if optimum is None:
        print(f"Sampled mean episode length ({episodes} episodes): {result.mean_length:.2f}")
        print(f"Exact success and return: not available: {no_model_reason(env_config.id)}")
    elif result.exact_success_rate is not None:
        best = optimum.success
        print(f"Exact success within {horizon} steps: {result.exact_success_rate:.4f} (best possible {best:.4f})")
    if optimum is not None:
        best = optimum.expected_return
        print(f"Exact expected return within {horizon} steps: {result.exact_return:.4f} (best possible {best:.4f})")
    return {
        "success_rate": result.success_rate,
        "mean_return": result.mean_return,
        "exact_success_rate": result.exact_success_rate,
        "exact_return": result.exact_return,
        "optimal_success_rate": optimum.success if model is not None and model.has_goals else None,
    }
