"""From config to environment: build gymnasium envs and their TabularModel, with one-line errors."""

from __future__ import annotations

import difflib
import importlib
import os
import sys

import gymnasium as gym

import rltab.envs  # noqa: F401  (registers rltab/GridWorld-v0)
from rltab.config import EnvConfig
from rltab.errors import ConfigError, RltabError
from rltab.model import TabularModel, check_tabular, from_env, has_model


def _reason(exc: BaseException) -> str:
    """An exception as one short line, without gymnasium's note repeating every keyword argument."""
    text = str(exc).split(" was raised from the environment creator")[0].strip()
    if isinstance(exc, (KeyError, IndexError)) or not text:
        text = f"{type(exc).__name__}: {text}" if text else type(exc).__name__
    return " ".join(text.split())


def import_env_modules(modules: list[str], source: str, key: str, what: str = "") -> None:
    """Import the user's modules that register envs (``env.import``, or the module of a ``module:Env-v0`` id).

    This runs the user's code, like RL Zoo's ``--gym-packages``; every import a config asks for goes through here.
    Modules are found on ``sys.path`` and, after it, in the working directory (as ``python -m`` would).
    """
    if modules and os.getcwd() not in sys.path:
        sys.path.append(os.getcwd())
    for module in modules:
        try:
            importlib.import_module(module)
        except Exception as exc:
            raise ConfigError(source, key, f"cannot import {module!r}{what}: {_reason(exc)}") from None


def make_env(config: EnvConfig, source: str, render_mode: str | None = None, check: bool = True) -> gym.Env:
    """``gymnasium.make(config.id, **config.kwargs)``, turning failures into ``ConfigError`` on the right key.

    With ``check``, its actions must be ``Discrete``; observations may be anything ``rltab.spaces`` indexes.
    """
    import_env_modules(config.modules, source, "env.import")
    module, _, name = config.id.rpartition(":")
    if module:  # gymnasium's "package.module:Env-v0" form: importing the module registers the env
        import_env_modules([module], source, "env.id", f" for {name!r}")
    if name not in gym.registry:
        close = difflib.get_close_matches(name, list(gym.registry), n=3, cutoff=0.6)
        hint = f"; did you mean {', '.join(close)}?" if close else "; see gymnasium.pprint_registry()"
        raise ConfigError(source, "env.id", f"unknown environment {config.id!r}{hint}")
    kwargs = dict(config.kwargs)
    if config.max_episode_steps is not None:
        kwargs["max_episode_steps"] = config.max_episode_steps
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    try:
        env = gym.make(config.id, disable_env_checker=True, **kwargs)
    except gym.error.Error as exc:
        raise ConfigError(source, "env.id", f"cannot make {config.id}: {_reason(exc)}") from None
    except Exception as exc:  # an env constructor rejects bad arguments in its own way
        raise ConfigError(source, "env.kwargs", f"{config.id} rejected its arguments: {_reason(exc)}") from None
    if not check:
        return env
    try:
        check_tabular(env, config.id, ("action_space",))
    except RltabError as exc:
        env.close()
        raise ConfigError(source, "env.id", str(exc).removeprefix(f"{config.id}: ")) from None
    return env


def make_model(config: EnvConfig, source: str, required: bool = True) -> tuple[gym.Env, TabularModel | None]:
    """Build one env from the config and extract its exact model.

    An env without a model (no ``P`` table) is a ``ConfigError``, or with ``required=False`` gives None.
    """
    env = make_env(config, source, check=not required)
    if not required and not has_model(env):
        return env, None
    try:
        model = from_env(env, config.id)
    except RltabError as exc:
        env.close()
        raise ConfigError(source, "env.id", str(exc).removeprefix(f"{config.id}: ")) from None
    return env, model
