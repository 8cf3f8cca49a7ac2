"""Checks of the algorithms' arguments, each a ``ValueError`` naming the argument: at construction, at ``load``
(where SB3 sets what it is given without the constructor) and in model files (``rltab.algos.model_file``)."""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable
from typing import Any, Literal, get_args

from rltab.model import MASK_SOURCES

Engine = Literal["auto", "python", "compiled"]
ENGINE_NAMES = get_args(Engine)
COUNTS = ("chunk_episodes", "max_states")


def is_finite_number(value: Any) -> bool:
    """A finite real number, numpy's included, and not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def whole_number(value: Any) -> int | None:
    """``value`` as an int where it is a finite whole number (``1e5`` too), else None."""
    return int(value) if is_finite_number(value) and value == int(value) else None


def count(name: str, value: Any) -> int:
    """A count >= 1 as an int (a whole float such as 1e5 too); else ``ValueError``."""
    whole = whole_number(value)
    if whole is None or whole < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return whole


def choice(name: str, value: Any, allowed: Iterable[str]) -> None:
    """``value`` is one of ``allowed``; else ``ValueError`` listing them."""
    allowed = tuple(allowed)
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, allowed))}, got {value!r}")


def _fraction(name: str, value: Any, above_zero: bool = False, ranges: bool = True) -> None:
    """``value`` is a finite real number, in [0, 1] (or (0, 1] with ``above_zero``) where ``ranges``."""
    if not is_finite_number(value):
        raise ValueError(f"{name} must be a number, got {value!r}")
    if ranges and (not (value > 0.0 if above_zero else value >= 0.0) or value > 1.0):
        raise ValueError(f"{name} must be a number in {'(0, 1]' if above_zero else '[0, 1]'}, got {value!r}")


def _epsilon_order(initial: Any, final: Any) -> None:
    if final > initial:
        raise ValueError(
            f"exploration_final_eps ({final}) must not exceed exploration_initial_eps ({initial}): epsilon only "
            "falls (for a fixed epsilon, give both the same value)"
        )


def check_hyperparameters(
    learning_rate: Any,
    gamma: Any,
    exploration_initial_eps: Any,
    exploration_final_eps: Any,
    exploration_decay: Any,
    exploration_fraction: Any,
    seed: Any,
    ranges: bool = True,
) -> None:
    """Refuse what the TD core cannot use: numbers that are not finite, a seed numpy cannot take and, with
    ``ranges`` (at construction), values outside the config schema's ranges. A model file is judged without
    ``ranges``: a model trained before these ranges were checked still loads."""
    if not callable(learning_rate):  # an SB3 schedule is the user's (its values are checked by learn)
        _fraction("learning_rate", learning_rate, above_zero=True, ranges=ranges)
    _fraction("gamma", gamma, ranges=ranges)
    _fraction("exploration_initial_eps", exploration_initial_eps, ranges=ranges)
    _fraction("exploration_final_eps", exploration_final_eps, ranges=ranges)
    if ranges:
        _epsilon_order(exploration_initial_eps, exploration_final_eps)
    if exploration_fraction is not None:
        _fraction("exploration_fraction", exploration_fraction, above_zero=True, ranges=ranges)
    else:
        _fraction("exploration_decay", exploration_decay, above_zero=True, ranges=ranges)
    # 2**32: rltab.config.SEED_LIMIT, not imported here, so that the algorithms load without the config's parser
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or not 0 <= seed < 2**32):
        raise ValueError(f"seed must be None or an integer in [0, 2**32), got {seed!r}")


def check_given(given: dict[str, Any]) -> dict[str, Any]:
    """What a user gives ``load`` (its keywords, or ``custom_objects``), each judged by the constructor's ranges;
    counts come back as ints."""
    checked = dict(given)
    for name, value in given.items():
        if name == "learning_rate" and not callable(value):
            _fraction(name, value, above_zero=True)
        elif name in ("gamma", "exploration_initial_eps", "exploration_final_eps"):
            _fraction(name, value)
        elif name in ("exploration_decay", "exploration_fraction") and value is not None:
            _fraction(name, value, above_zero=True)
        elif name == "engine":
            choice(name, value, ENGINE_NAMES)
        elif name == "action_mask":
            choice(name, value, MASK_SOURCES)
        elif name in COUNTS:
            checked[name] = count(name, value)
    return checked


def check_loaded(saved: dict[str, Any], given: dict[str, Any], defaults: dict[str, Any]) -> None:
    """The hyper-parameters a loaded model will have (``given`` over the file's ``saved`` values, over
    ``defaults``) together: what cannot run, and epsilon's order where one end of it is given."""
    values = {}
    for name, default in defaults.items():
        value = given[name] if name in given else saved.get(name, default)
        if isinstance(value, dict) and ":serialized:" in value:  # a schedule SB3 pickled: a callable once loaded
            value = callable if name == "learning_rate" else default
        values[name] = value
    check_hyperparameters(**values, ranges=False)
    if {"exploration_initial_eps", "exploration_final_eps"} & given.keys():
        _epsilon_order(values["exploration_initial_eps"], values["exploration_final_eps"])
