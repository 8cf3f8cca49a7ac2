"""Grids of ``rltab sweep``: ``KEY=V1,V2,...`` and range specs, parsed to values, expanded to points.

A grid maps dotted config keys to lists of values. Values are YAML scalars, as ``--set`` reads them, so
``algo.name=sarsa,q_learning`` gives two strings and ``env.kwargs.reward_schedule=[1,-1,0],[1,0,0]`` two
lists. Numbers also have two range forms, both with the end points included:

- ``START:STOP:COUNT``: ``COUNT`` evenly spaced values (``0.1:1.0:10`` is 0.1, 0.2, ..., 1.0);
- ``log:START:STOP:COUNT``: ``COUNT`` values evenly spaced in log scale (``log:0.001:1:4`` is 0.001 ... 1).

The points are the cross product, the first key varying slowest.
"""

from __future__ import annotations

import copy
import itertools
from typing import Any

import yaml

from rltab.config import dotted_key, parse_yaml, set_dotted, validate
from rltab.errors import ConfigError

RANGE_HELP = "V1,V2,... (YAML scalars), START:STOP:COUNT or log:START:STOP:COUNT"


class GridError(ValueError):
    """A grid spec that cannot be read; the message says what is allowed."""


def _number(text: str) -> int | float | None:
    try:
        value = parse_yaml(text)
    except yaml.YAMLError:
        return None
    return None if isinstance(value, bool) or not isinstance(value, (int, float)) else value


def _range(spec: str) -> list[Any] | None:
    """The values of a range spec, or None when ``spec`` is not one."""
    parts = spec.strip().split(":")
    log = parts[0].strip() == "log"
    numbers = [_number(part) for part in parts[1:] if log] or [_number(part) for part in parts]
    if not log and len(parts) > 1 and None not in numbers and len(parts) != 3:  # numbers, but not three
        raise GridError(f"{spec!r}: a range is START:STOP:COUNT, e.g. 0.1:1.0:10")
    if not log and (len(parts) != 3 or None in numbers):
        return None
    if len(numbers) != 3 or None in numbers:
        raise GridError(f"{spec!r}: a log range is log:START:STOP:COUNT, with numbers")
    start, stop, count = numbers
    if isinstance(count, float) or count < 2:
        raise GridError(f"{spec!r}: COUNT must be an integer >= 2")
    if log and (start <= 0 or stop <= 0):
        raise GridError(f"{spec!r}: a log range needs START and STOP > 0")
    import numpy as np  # only ranges need it: a config is checked without numpy

    values = np.geomspace(start, stop, count) if log else np.linspace(start, stop, count)
    if all(isinstance(v, int) for v in (start, stop)) and np.allclose(values, np.round(values)):
        return [int(v) for v in np.round(values)]
    return [float(f"{v:.12g}") for v in values]  # 0.30000000000000004 -> 0.3


def parse_values(spec: Any) -> list[Any]:
    """A grid entry's values: a YAML list as given, or a string in one of the forms of ``RANGE_HELP``."""
    if isinstance(spec, list):
        values = spec
    elif isinstance(spec, str):
        if not spec.strip():
            raise GridError(f"no values; allowed: {RANGE_HELP}")
        values = _range(spec)
        if values is None:
            try:
                values = parse_yaml(f"[{spec}]")
            except yaml.YAMLError:
                raise GridError(f"cannot read {spec!r} as values; allowed: {RANGE_HELP}") from None
    else:
        raise GridError(f"got {spec!r}; allowed: a list of values, or a string {RANGE_HELP}")
    if not values or any(v is None for v in values):
        raise GridError(f"an empty value in {spec!r}; allowed: {RANGE_HELP}")
    seen = [repr(v) for v in values]
    if len(set(seen)) != len(seen):
        raise GridError(f"a value is given twice in {spec!r}")
    return list(values)


def parse_grid_option(item: str) -> tuple[str, list[Any]]:
    """One ``--grid KEY=VALUES`` option: the resolved dotted key and its values."""
    key, sep, raw = item.partition("=")
    if not sep or not key.strip():
        raise ConfigError("--grid", "", f"{item!r}: expected KEY=VALUES, VALUES one of {RANGE_HELP}")
    return _checked_key(key, "--grid", f" (--grid {item})"), _values(raw, "--grid", key.strip(), f" (--grid {item})")


def _checked_key(key: str, source: str, where: str) -> str:
    try:
        parts = dotted_key(key)
    except KeyError as problem:
        path, message = problem.args
        raise ConfigError(source, path, message + where) from None
    if parts[0] == "sweep":
        raise ConfigError(source, ".".join(parts), "the sweep section itself cannot be a grid key" + where)
    return ".".join(parts)


def _values(raw: Any, source: str, key: str, where: str) -> list[Any]:
    try:
        return parse_values(raw)
    except GridError as exc:
        raise ConfigError(source, key, f"{exc}{where}") from None


def merge_grids(from_config: dict[str, Any] | None, options: list[str], source: str) -> dict[str, list[Any]]:
    """The grid of a sweep: the config's ``sweep.grid``, with each ``--grid`` replacing or adding one key."""
    grid: dict[str, list[Any]] = {}
    for key, spec in (from_config or {}).items():
        grid[_checked_key(key, source, "")] = _values(spec, source, f"sweep.grid.{key}", "")
    given: set[str] = set()
    for item in options:
        key, values = parse_grid_option(item)
        if key in given:
            raise ConfigError("--grid", key, f"given twice (--grid {item})")
        given.add(key)
        grid[key] = values
    return grid


def points(grid: dict[str, list[Any]]) -> list[dict[str, Any]]:
    """The cross product of a grid, first key slowest; one empty point for an empty grid."""
    return [dict(zip(grid, combination, strict=True)) for combination in itertools.product(*grid.values())]


def point_label(values: dict[str, Any]) -> str:
    """``algo.name=sarsa, algo.learning_rate=0.5``, or ``(no grid)``."""
    return ", ".join(f"{key}={value}" for key, value in values.items()) or "(no grid)"


def point_configs(data: dict[str, Any], grid: dict[str, list[Any]], source: str) -> list[tuple[dict[str, Any], Any]]:
    """Every point with its validated config; a value the schema refuses is a one-line error naming the point."""
    configs = []
    for values in points(grid):
        point_data = copy.deepcopy({key: value for key, value in data.items() if key != "sweep"})
        for key, value in values.items():
            set_dotted(point_data, key.split("."), value)
        try:
            config = validate(point_data, source)
        except ConfigError as exc:
            raise ConfigError(source, exc.key, f"{exc.message} (grid point {point_label(values)})") from None
        configs.append((values, config))
    return configs
