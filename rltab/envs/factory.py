"""From config to environment: build gymnasium envs and their TabularModel, with one-line errors."""

from __future__ import annotations

import importlib
import inspect
import os
import sys
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec, load_env_creator

import rltab.envs  # noqa: F401  (registers rltab/GridWorld-v0)
from rltab.config import EnvConfig
from rltab.errors import ConfigError, RltabError, closest, install_hint
from rltab.model import DENSE_LIMIT, TabularModel, check_tabular, from_env, has_model


def _reason(exc: BaseException) -> str:
    """An exception as one short line, without gymnasium's note repeating every keyword argument."""
    text = str(exc).split(" was raised from the environment creator")[0].strip()
    if isinstance(exc, (KeyError, IndexError)) or not text:
        text = f"{type(exc).__name__}: {text}" if text else type(exc).__name__
    return " ".join(text.split())


TRAINING_RENDER_MODES = (None, "ansi")  # any other mode draws every step (a window at 4 fps, or images)
MAKE_KEYWORDS = ("max_episode_steps",)  # taken by gymnasium.make itself, not by the env's constructor
EXTRA_PACKAGES = {"minigrid": "envs"}  # env packages an rltab extra installs, named when they are missing


def import_env_modules(modules: list[str], source: str, key: str, trusted: bool, purpose: str = "") -> None:
    """Import the modules that register user envs (``env.import``, or the module of a ``module:Env-v0`` id).

    This runs their code, like RL Zoo's ``--gym-packages``. Every import a config asks for goes through here, so
    a file from someone else (a run directory, a model) imports nothing unless the user says they trust it.
    Modules are found on ``sys.path`` and, after it, in the working directory (as ``python -m`` would).
    """
    if modules and trusted and os.getcwd() not in sys.path:
        sys.path.append(os.getcwd())
    for module in modules:
        if not trusted:
            raise ConfigError(
                source,
                key,
                f"names the module {module!r} to import; rltab imports no module named by a run or model file "
                "unless you pass --allow-import (only for files you trust)",
            )
        try:
            importlib.import_module(module)
        except Exception as exc:
            missing = exc.name if isinstance(exc, ModuleNotFoundError) else None  # the package, not a part of it
            hint = f"; install it with {install_hint(EXTRA_PACKAGES[missing])}" if missing in EXTRA_PACKAGES else ""
            raise ConfigError(source, key, f"cannot import {module!r}{purpose}: {_reason(exc)}{hint}") from None


def _checked_kwargs(kwargs: dict[str, Any], env_id: str, source: str, spec: EnvSpec) -> dict[str, Any]:
    """``kwargs`` checked against the env's constructor: a keyword it does not take is refused, and so is a value
    that is not a boolean for a boolean default (YAML reads ``"false"`` or a typo such as ``flase`` as text, which
    a flag would silently take as true) or not a number for a numeric one. A whole number given for an integer
    default arrives as an int. A constructor without a readable signature is left to refuse its arguments."""
    checked = dict(kwargs)
    try:
        creator = load_env_creator(spec.entry_point) if isinstance(spec.entry_point, str) else spec.entry_point
        parameters = inspect.signature(creator).parameters
    except Exception:  # gymnasium.make reports an entry point that does not load
        return checked
    named = [name for name, p in parameters.items() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
    takes_any = any(p.kind is p.VAR_KEYWORD for p in parameters.values())
    for name, value in kwargs.items():
        key = f"env.kwargs.{name}"
        if name not in named:
            if not takes_any and name not in MAKE_KEYWORDS:
                allowed = f"allowed: {', '.join(named)}" if named else "it takes no keyword arguments"
                raise ConfigError(source, key, f"{env_id} takes no such keyword; {allowed}")
            continue
        default = spec.kwargs.get(name, parameters[name].default)
        if isinstance(default, bool) and not isinstance(value, bool):
            raise ConfigError(source, key, f"got {value!r}; allowed: true or false")
        if isinstance(default, (int, float)) and not isinstance(default, bool):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(source, key, f"got {value!r}; allowed: a number")
            if isinstance(default, int) and isinstance(value, float) and value.is_integer():
                checked[name] = int(value)
    return checked


def make_env(
    config: EnvConfig, source: str, render_mode: str | None = None, check: bool = True, trusted: bool = True
) -> gym.Env:
    """``gymnasium.make(config.id, **config.kwargs)``, turning failures into ``ConfigError`` on the right key.

    With ``check``, its actions must be ``Discrete``; observations may be anything ``rltab.spaces`` indexes.
    ``trusted=False`` (a file from someone else) refuses to import ``env.import`` or the module of a
    ``module:Env`` id.
    """
    import_env_modules(config.modules, source, "env.import", trusted)
    module, _, name = config.id.rpartition(":")
    if module:  # gymnasium's "package.module:Env-v0" form: importing the module registers the env
        import_env_modules([module], source, "env.id", trusted, purpose=f" for {name!r}")
    if name not in gym.registry:
        close = closest(name, gym.registry, n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else "; see gymnasium.pprint_registry()"
        raise ConfigError(source, "env.id", f"unknown environment {config.id!r}{hint}")
    kwargs = dict(config.kwargs)
    if kwargs.get("render_mode") not in TRAINING_RENDER_MODES:
        warnings.warn(
            f"{source}: env.kwargs.render_mode {kwargs.pop('render_mode')!r} is ignored: rltab steps its envs "
            "without rendering (only 'ansi' is kept)",
            stacklevel=2,
        )
    kwargs = _checked_kwargs(kwargs, config.id, source, gym.registry[name])
    if config.max_episode_steps is not None:
        kwargs["max_episode_steps"] = config.max_episode_steps
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    try:
        env = gym.make(config.id, disable_env_checker=True, **kwargs)
    except gym.error.Error as exc:
        raise ConfigError(source, "env.id", f"cannot make {config.id}: {_reason(exc)}") from None
    except Exception as exc:  # an env constructor rejects bad arguments in its own way
        looked_up = exc.args[0] if isinstance(exc, KeyError) and exc.args else None  # a value used as a key
        named = [name for name, value in config.kwargs.items() if isinstance(value, str) and value == looked_up]
        if named:  # FrozenLake's map_name: 5x5 looks '5x5' up in its table of maps
            raise ConfigError(source, f"env.kwargs.{named[0]}", f"{config.id} knows no {looked_up!r}") from None
        raise ConfigError(source, "env.kwargs", f"{config.id} rejected its arguments: {_reason(exc)}") from None
    if not check:
        return env
    try:
        check_tabular(env, config.id, ("action_space",))
    except RltabError as exc:
        env.close()
        raise ConfigError(source, "env.id", str(exc).removeprefix(f"{config.id}: ")) from None
    return env


def _model_bytes(n_states: int, n_actions: int, per_pair: float) -> float:
    """Peak bytes of ``from_env`` and the model's matrices: per transition the Python tuples read from P
    (about 150 B), the flat arrays (40 B) and two sparse matrices (32 B); per pair the offsets and the
    (S, A) tables; two dense matrices where they are small enough to be dense."""
    pairs = n_states * n_actions
    dense = pairs * n_states
    return pairs * per_pair * 222 + pairs * 40 + (2 * 8 * dense if dense <= DENSE_LIMIT else 0)


def _check_memory(env: gym.Env, config: EnvConfig, source: str) -> None:
    """Estimate the model's memory from the env's spaces and a sample of its P table; refuse what won't fit."""
    n_states, n_actions = int(env.observation_space.n), int(env.action_space.n)
    table = getattr(env.unwrapped, "P", None)
    sample = [table.get(s, {}) for s in range(0, n_states, max(1, n_states // 100))] if isinstance(table, dict) else []
    lengths = [len(row.get(a) or ()) for row in sample for a in range(n_actions)] or [1]
    per_pair = max(1.0, sum(lengths) / len(lengths))
    needed = _model_bytes(n_states, n_actions, per_pair)
    limit = config.max_memory_mb * 1024**2
    if needed > limit:
        raise ConfigError(
            source,
            "env.max_memory_mb",
            f"the model of {config.id} needs about {needed / 1024**2:,.0f} MiB ({n_states:,} states x {n_actions} "
            f"actions x {per_pair:.1f} transitions); the limit is {config.max_memory_mb:,} MiB: raise "
            "env.max_memory_mb to build it anyway",
        )


def make_model(
    config: EnvConfig, source: str, required: bool = True, trusted: bool = True
) -> tuple[gym.Env, TabularModel | None]:
    """Build one env from the config and extract its exact model (after checking it fits in memory).

    An env without a model (no ``P`` table) is a ``ConfigError``, or with ``required=False`` gives None.
    """
    env = make_env(config, source, check=not required, trusted=trusted)
    if not required and not has_model(env):
        return env, None
    try:
        # the estimate reads observation_space.n, which a Tuple observation (Blackjack's) doesn't have
        if has_model(env) and isinstance(env.observation_space, gym.spaces.Discrete):
            _check_memory(env, config, source)
    except ConfigError:
        env.close()
        raise
    try:
        model = from_env(env, config.id, config.action_mask)
    except RltabError as exc:  # with kwargs given, most likely a value the env took but cannot build a model from
        env.close()
        reason = str(exc).removeprefix(f"{config.id}: ")
        if config.kwargs and has_model(env):
            raise ConfigError(source, "env.kwargs", f"{config.id} made with them: {reason}") from None
        raise ConfigError(source, "env.id", reason) from None
    return env, model


def check_episodes_end(model: TabularModel, source: str) -> None:
    """Refuse to train on an env whose episodes may never end: no time limit, and a state the start can reach
    from which no actions lead to a terminating transition (epsilon-greedy reaches it sooner or later)."""
    if model.time_limit is not None:
        return
    if not model.terminated.any():
        raise ConfigError(
            source,
            "env.max_episode_steps",
            f"{model.env_id} has no time limit and no terminal states, so a training episode would never end; "
            "give env.max_episode_steps",
        )
    stuck = np.flatnonzero(stuck_states(model))
    if stuck.size:
        raise ConfigError(
            source,
            "env.max_episode_steps",
            f"{model.env_id} has no time limit, and no actions lead to the end of an episode from state "
            f"{int(stuck[0])}, which the start can reach ({stuck.size} such state(s)), so a training episode that "
            "gets there would never end; give env.max_episode_steps",
        )


def stuck_states(model: TabularModel) -> np.ndarray:
    """The states (S,) bool that some policy reaches from the start and from which no policy ends the episode:
    two searches over the graph of allowed transitions, forwards from the start states and backwards from the
    states with an ending transition, each edge looked at once."""
    n_actions = model.n_actions
    pair = np.repeat(np.arange(model.n_states * n_actions), np.diff(model.offsets))  # each transition's (s, a)
    state = pair // n_actions
    possible = model.allowed.ravel()[pair] & (model.probs > 0)
    ending = np.zeros(model.n_states, dtype=bool)
    ending[state[possible & model.terminated]] = True
    going = possible & ~model.terminated
    sources, targets = state[going], model.next_states[going]
    reached = _reachable(model.start > 0, sources, targets)
    can_end = _reachable(ending, targets, sources)  # along the transitions backwards
    return reached & ~can_end


def _reachable(seeds: np.ndarray, sources: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Every node reachable from ``seeds`` (bool) along the edges ``sources[i] -> targets[i]``, layer by layer."""
    order = np.argsort(sources, kind="stable")
    bounds = np.searchsorted(sources[order], np.arange(len(seeds) + 1))  # node u's edges: bounds[u]..bounds[u+1]
    heads, targets = bounds[:-1], targets[order]
    seen, frontier = seeds.copy(), np.flatnonzero(seeds)
    while frontier.size:
        lengths = bounds[frontier + 1] - heads[frontier]
        starts = np.repeat(heads[frontier] - np.cumsum(lengths) + lengths, lengths)
        following = targets[starts + np.arange(int(lengths.sum()))]
        frontier = np.unique(following[~seen[following]])
        seen[frontier] = True
    return seen
