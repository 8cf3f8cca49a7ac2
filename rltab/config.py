"""Experiment configs: the schema, YAML loading, ``--set`` overrides and one-line validation errors.

The schema is a tree of msgspec ``Struct`` sections: msgspec checks types and ranges in C, so a bad config is
reported before anything heavy is imported. Each section's ``__post_init__`` adds the checks that span keys.
"""

from __future__ import annotations

import copy
import functools
import json
import os
import re
import stat
import types
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec
import yaml
from msgspec import UNSET, Meta, Struct, UnsetType, field

from rltab.errors import ConfigError, closest

SECTION_ALIASES = {"baseline": "solve"}  # DESIGN's other name for the exact-solution section
MODULE_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")
SEED_LIMIT = 2**32  # numpy and gymnasium seeds are 32-bit
MAX_HORIZON = 100_000  # steps per episode, or of an exact evaluation
MAX_COUNT = 10**9  # episodes, timesteps and evaluation periods
MAX_EVAL_EPISODES = 1_000_000  # sampled episodes per evaluation
MAX_SEEDS = 100_000  # seeds of one sweep point
DEFAULT_DECAY = 0.999  # the chapter's per-episode epsilon factor

Fraction = Annotated[float, Meta(ge=0.0, le=1.0)]
Positive = Annotated[int, Meta(ge=1, le=MAX_COUNT)]


class _Section(Struct, kw_only=True, forbid_unknown_fields=True):
    """A config section: an unknown key is an error, and every key is passed by name."""


SectionT = typing.TypeVar("SectionT", bound=_Section)


class _Invalid(ValueError):
    """A section's own check failed, at its key ``key`` (or at the section as a whole where ``key`` is empty)."""

    def __init__(self, message: str, key: str = "") -> None:
        super().__init__(message)
        self.key = key


class EnvConfig(_Section):
    """Which gymnasium environment to build and how."""

    id: Annotated[str, Meta(min_length=1)]
    kwargs: dict[str, Any] = {}
    n_envs: Annotated[int, Meta(ge=1, le=256)] = 1
    max_episode_steps: Annotated[int, Meta(ge=1, le=MAX_HORIZON)] | None = None
    # imported before gymnasium.make
    modules: Annotated[list[str], Meta(max_length=100)] = field(default_factory=list, name="import")
    max_memory_mb: Annotated[int, Meta(ge=1, le=10**7)] = 4096
    # which actions each state allows (rltab.model.MASK_SOURCES): the env's own mask, also info["action_mask"], none
    action_mask: Literal["auto", "info", "none"] = "auto"

    def __post_init__(self) -> None:
        for name in self.modules:
            if not MODULE_NAME.match(name):
                message = f"{name!r} is not a module name; allowed: a list of them, e.g. [my_package.envs]"
                raise _Invalid(message, "import")


class ExplorationConfig(_Section):
    """Epsilon-greedy schedule: per-episode multiplicative ``decay`` (the chapter's) or a linear ``fraction``."""

    initial: Fraction = 1.0
    final: Fraction = 0.01
    decay: Annotated[float, Meta(gt=0.0, le=1.0)] | None | UnsetType = UNSET  # DEFAULT_DECAY unless fraction
    fraction: Annotated[float, Meta(gt=0.0, le=1.0)] | None = None

    def __post_init__(self) -> None:
        if self.decay is UNSET:
            self.decay = DEFAULT_DECAY if self.fraction is None else None
        if (self.decay is None) == (self.fraction is None):
            raise _Invalid("give exactly one of 'decay' (per-episode factor) or 'fraction' (linear)")
        if self.final > self.initial:
            raise _Invalid(f"'final' ({self.final}) must not exceed 'initial' ({self.initial}): epsilon only falls")


class AlgoConfig(_Section):
    """The learning algorithm and its hyper-parameters."""

    name: Literal["q_learning", "sarsa", "double_q", "expected_sarsa"] = "q_learning"
    learning_rate: Annotated[float, Meta(gt=0.0, le=1.0)] = 0.1
    gamma: Fraction = 0.99
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    engine: Literal["auto", "python", "compiled"] = "auto"
    # cap of the growing state index (non-finite observations)
    max_states: Annotated[int, Meta(ge=1, le=10**7)] = 100_000


class TrainConfig(_Section):
    """How long to train: a number of episodes, of timesteps, or both (whichever ends first)."""

    episodes: Positive | None = None
    timesteps: Annotated[int, Meta(ge=1, le=MAX_COUNT * 1000)] | None = None
    seed: Annotated[int, Meta(ge=0, lt=SEED_LIMIT)] = 0

    def __post_init__(self) -> None:
        if self.episodes is None and self.timesteps is None:
            raise _Invalid("give 'episodes' or 'timesteps'")


class EvalConfig(_Section):
    """Greedy evaluation during and after training."""

    every: Positive = 1000
    episodes: Annotated[int, Meta(ge=1, le=MAX_EVAL_EPISODES)] = 100
    final_episodes: Annotated[int, Meta(ge=1, le=MAX_EVAL_EPISODES)] = 1000
    horizon: Annotated[int, Meta(ge=1, le=MAX_HORIZON)] = 1000


class SolveConfig(_Section):
    """Exact planning: the ``solve`` command, and the baseline of ``train``."""

    method: Literal["value_iteration", "policy_iteration"] = "value_iteration"
    gamma: Fraction | None = None
    threshold: Annotated[float, Meta(gt=0.0)] = 1e-6
    max_iterations: Annotated[int, Meta(ge=1, le=10_000_000)] = 100_000
    sweep: Annotated[list[float], Meta(max_length=1000)] | None = None
    # also the discounted finite-horizon solution over N steps
    horizon: Annotated[int, Meta(ge=1, le=MAX_HORIZON)] | None = None

    def __post_init__(self) -> None:
        if self.sweep is not None and (not self.sweep or any(not 0.0 <= g <= 1.0 for g in self.sweep)):
            raise _Invalid("allowed: a non-empty list of discount factors in [0, 1]", "sweep")


class LoggingConfig(_Section):
    """Where results go: the Rerun recording, the SB3 logger, the progress bar."""

    rerun: bool = True
    spawn: bool = False
    every: Positive = 100
    formats: list[Literal["stdout", "csv", "tensorboard", "log", "json"]] = field(default_factory=lambda: ["csv"])
    progress_bar: bool = True


class ParamSpec(_Section, omit_defaults=True):
    """One dimension of a search space: a range (``low``, ``high``, optionally ``log``) or a list of ``choices``."""

    low: int | float | None = None
    high: int | float | None = None
    log: bool = False
    choices: list[bool | int | float | str] | None = None

    def __post_init__(self) -> None:
        ranged = self.low is not None or self.high is not None
        if ranged == (self.choices is not None):
            raise _Invalid("allowed: {low, high} with an optional log, or {choices: [...]}")
        if self.choices is not None:
            if not self.choices or len(set(map(repr, self.choices))) < len(self.choices):
                raise _Invalid("choices: allowed: a non-empty list of distinct values")
            if self.log:
                raise _Invalid("log: allowed only with a range {low, high}")
        elif self.low is None or self.high is None or not self.low < self.high:
            raise _Invalid(f"got low {self.low!r}, high {self.high!r}; allowed: both, with low < high")
        elif self.log and self.low <= 0:
            raise _Invalid(f"got low {self.low!r}; a log range needs low > 0")


class TuneConfig(_Section):
    """``rltab tune``: the search space (dotted config keys), what to maximise and how to prune."""

    space: dict[str, ParamSpec]
    metric: Literal["auto", "success", "return"] = "auto"
    pruner: Literal["successive_halving", "median", "none"] = "successive_halving"
    rungs: Annotated[int, Meta(ge=1, le=10)] = 4
    reduction_factor: Annotated[int, Meta(ge=2, le=10)] = 3
    seed: Annotated[int, Meta(ge=0)] | None = None

    def __post_init__(self) -> None:
        if not self.space:
            allowed = "allowed: a mapping of dotted config keys to {low, high[, log]} or {choices: [...]}"
            raise _Invalid(allowed, "space")
        for key in self.space:
            parts = [SECTION_ALIASES.get(p, p) if i == 0 else p for i, p in enumerate(key.split("."))]
            if parts[0] in ("tune", "name", "out_dir", "logging") or not all(parts):
                raise _Invalid(f"{key}: allowed: a key of env, algo, train, eval or solve", "space")
            try:
                section = _section_at(parts[:-1])
            except _KeyProblem as problem:
                raise _Invalid(f"{key}: {problem.message}", "space") from None
            if section is not None:
                fields = _fields(section)
                if parts[-1] not in fields:
                    raise _Invalid(f"{key}: {unknown_key(parts[-1], fields)}", "space")
                if _section_of(fields[parts[-1]].type) is not None or _is_mapping(fields[parts[-1]].type):
                    raise _Invalid(f"{key}: is a section; give one of its keys", "space")


class SweepConfig(_Section):
    """``rltab sweep``: a grid of config values (dotted key -> values) and the seeds trained at each point."""

    grid: dict[str, Any] | None = None
    seeds: Annotated[int, Meta(ge=1, le=MAX_SEEDS)] = 100
    metric: Literal["exact_success", "exact_return", "train_return", "train_return_last100"] | None = None

    def __post_init__(self) -> None:
        from rltab.grid import GridError, parse_values

        if self.grid is None:
            return
        if not self.grid:
            raise _Invalid("an empty grid; give at least one key (or leave 'grid' out for a single point)", "grid")
        for key, values in self.grid.items():
            try:
                dotted_key(str(key))
                parse_values(values)
            except KeyError as problem:
                raise _Invalid(": ".join(problem.args), "grid") from None
            except GridError as exc:
                raise _Invalid(f"{key}: {exc}", "grid") from None


class Config(_Section, kw_only=True):  # kw_only is per class: name (optional) comes before env
    """One experiment."""

    name: str = ""
    env: EnvConfig
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    train: TrainConfig | None = None
    eval: EvalConfig = field(default_factory=EvalConfig)
    solve: SolveConfig = field(default_factory=SolveConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    sweep: SweepConfig = field(default_factory=SweepConfig)
    out_dir: str = "runs"
    tune: TuneConfig | None = None

    @property
    def baseline_gamma(self) -> float:
        """Discount of the exact solution: ``solve.gamma``, else the algorithm's."""
        return self.algo.gamma if self.solve.gamma is None else self.solve.gamma

    def to_dict(self) -> dict[str, Any]:
        """The config as plain YAML-ready data, keys as a config file spells them."""
        return msgspec.to_builtins(self)


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader, but ``1e-6`` (no dot) is a number, as in YAML 1.2, and a key given twice in one
    mapping is an error (PyYAML would silently keep the last)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":  # "<<: *anchor" merges; it is not a key
                continue
            key = self.construct_object(key_node, deep=deep)
            try:
                repeated = key in seen
            except TypeError:  # an unhashable key: PyYAML reports it itself below
                continue
            if repeated:
                raise yaml.constructor.ConstructorError(
                    None, None, f"the key {key!r} is given twice", key_node.start_mark
                )
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


MAX_BYTES = 256 * 1024  # a config is a few hundred bytes; PyYAML slows to a crawl on megabytes
MAX_DEPTH = 32  # nesting of mappings and lists (PyYAML composes recursively)
MAX_NODES = 20_000  # values after expanding aliases ("billion laughs" expands a few lines to 10^9)


class YAMLLimitError(yaml.YAMLError):
    """The YAML is well-formed but too big, too deep or too expanded to read safely."""


def _expanded_size(node: yaml.Node, sizes: dict[int, int], open_nodes: set[int], depth: int = 0) -> int:
    """How many values the node stands for once aliases are expanded (memoised: shared nodes count each time)."""
    key = id(node)
    if key in sizes:
        return sizes[key]
    if key in open_nodes:
        raise YAMLLimitError("holds an alias that refers to the value that contains it (a recursive structure)")
    if depth > MAX_DEPTH:
        raise YAMLLimitError(f"is nested more than {MAX_DEPTH} levels deep once aliases are expanded")
    open_nodes.add(key)
    children: list[yaml.Node] = []
    if isinstance(node, yaml.SequenceNode):
        children = node.value
    elif isinstance(node, yaml.MappingNode):
        children = [item for pair in node.value for item in pair]
    total = 1
    for child in children:
        total += _expanded_size(child, sizes, open_nodes, depth + 1)
        if total > MAX_NODES:
            raise YAMLLimitError(f"expands to more than {MAX_NODES:,} values (aliases repeated too often)")
    open_nodes.discard(key)
    sizes[key] = total
    return total


def parse_yaml(text: str) -> Any:
    """Parse YAML the way configs are read: safe, exponent-only numbers as floats, and bounded work (size,
    nesting depth, alias expansion, digits of an integer), so a hostile file is an error, not a hang."""
    if len(text) > MAX_BYTES:
        raise YAMLLimitError(f"is longer than the {MAX_BYTES // 1024} KiB a config may have")
    depth = 0
    for event in yaml.parse(text, Loader=_Loader):  # the event parser is iterative: safe at any depth
        if isinstance(event, yaml.CollectionStartEvent):
            depth += 1
            if depth > MAX_DEPTH:
                raise YAMLLimitError(f"is nested more than {MAX_DEPTH} levels deep")
        elif isinstance(event, yaml.CollectionEndEvent):
            depth -= 1
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _expanded_size(node, {}, set())
        try:
            return loader.construct_document(node)
        except ValueError as exc:  # int() refuses more than sys.get_int_max_str_digits() digits
            raise YAMLLimitError(f"holds a number too long to read ({str(exc).split(';')[0]})") from None
    finally:
        loader.dispose()


def _unpacked(annotation: Any) -> tuple[list[Any], list[Meta]]:
    """The types an annotation allows and the msgspec constraints on them, peeled apart:
    ``Annotated[int, Meta(ge=1)] | None`` is ``([int, NoneType], [Meta(ge=1)])``."""
    metas: list[Meta] = []
    while typing.get_origin(annotation) is Annotated:
        annotation, *extras = typing.get_args(annotation)
        metas += [extra for extra in extras if isinstance(extra, Meta)]
    if typing.get_origin(annotation) not in (typing.Union, types.UnionType):
        return [annotation], metas
    members: list[Any] = []
    for arg in typing.get_args(annotation):
        inner, inner_metas = _unpacked(arg)
        members += inner
        metas += inner_metas
    return members, metas


def _members(annotation: Any) -> list[Any]:
    """The types an annotation allows, constraints peeled off."""
    return _unpacked(annotation)[0]


def _section_of(annotation: Any) -> type[_Section] | None:
    """The config section class an annotation stands for (``AlgoConfig``, ``TrainConfig | None``), if any."""
    for member in _members(annotation):
        if isinstance(member, type) and issubclass(member, _Section):
            return member
    return None


def _is_mapping(annotation: Any) -> bool:
    """A mapping of free keys (env.kwargs, tune.space), not a section."""
    return any(member is dict or typing.get_origin(member) is dict for member in _members(annotation))


def _item_type(annotation: Any) -> Any:
    """The values' type of a mapping or the items' type of a list (``Any`` where the annotation has none)."""
    for member in _members(annotation):
        if typing.get_origin(member) in (dict, list):
            return typing.get_args(member)[-1]
    return Any


@functools.cache
def _fields(section: type[_Section]) -> dict[str, msgspec.structs.FieldInfo]:
    """A section's fields by their YAML key (``import`` for ``EnvConfig.modules``)."""
    return {info.encode_name: info for info in msgspec.structs.fields(section)}


class _KeyProblem(Exception):
    def __init__(self, key: str, message: str) -> None:
        super().__init__(message)
        self.key, self.message = key, message


def unknown_key(name: str, allowed: Sequence[str], named: bool = True) -> str:
    """The message for a key the schema does not know: the key (unless the path already names it), the allowed
    key it is most likely a typo of, and every allowed key."""
    close = closest(name, allowed)
    said = f" {name!r}" if named else ""
    hint = f" (did you mean {close[0]}?)" if close else ""
    return f"unknown key{said}{hint}; allowed: {', '.join(allowed)}"


def _section_at(parts: list[str]) -> type[_Section] | None:
    """The schema class at a dotted path, or None where the path leads into free-form data (env.kwargs)."""
    section: type[_Section] = Config
    for depth, part in enumerate(parts):
        key = ".".join(parts[: depth + 1])
        info = _fields(section).get(part)
        if info is None:
            raise _KeyProblem(key, unknown_key(part, _fields(section)))
        sub = _section_of(info.type)
        if sub is not None:
            section = sub
        elif _is_mapping(info.type):
            return None
        else:
            raise _KeyProblem(key, "takes a single value, not sub-keys")
    return section


def integer_key(key: str) -> bool | None:
    """Whether the schema key ``key`` (dotted) takes integers only; None for free-form keys (env.kwargs)."""
    parts = key.split(".")
    try:
        section = _section_at(parts[:-1])
    except _KeyProblem:
        return None
    info = _fields(section).get(parts[-1]) if section is not None else None
    if info is None:
        return None
    return [member for member in _members(info.type) if member is not type(None)] == [int]


def dotted_key(key: str) -> list[str]:
    """The parts of a dotted config key (section aliases resolved); ``KeyError`` with a one-line message
    naming the key unless the schema knows it (keys under ``env.kwargs`` are free-form)."""
    parts = [part.strip() for part in key.split(".")]
    if not all(parts):
        raise KeyError(key, f"expected a dotted key, e.g. algo.learning_rate; got {key!r}")
    parts[0] = SECTION_ALIASES.get(parts[0], parts[0])
    try:
        section = _section_at(parts[:-1])
    except _KeyProblem as problem:
        raise KeyError(problem.key, problem.message) from None
    if section is not None and parts[-1] not in _fields(section):
        raise KeyError(".".join(parts), unknown_key(parts[-1], _fields(section)))
    return parts


def set_dotted(data: dict[str, Any], parts: list[str], value: Any) -> None:
    """Set ``data[parts[0]][parts[1]]... = value`` in place, creating sections on the way."""
    node = data
    for part in parts[:-1]:
        child = node.get(part)
        if not isinstance(child, dict):
            child = node[part] = {}
        node = child
    node[parts[-1]] = value


def apply_overrides(data: dict[str, Any], overrides: list[str], source: str) -> dict[str, Any]:
    """Apply ``dotted.key=value`` overrides; values are YAML scalars; keys must be known to the schema."""
    data = copy.deepcopy(data)
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip() or not all(p.strip() for p in key.split(".")):
            raise ConfigError(
                source, "", f"--set {item!r}: expected KEY=VALUE with a dotted key, e.g. algo.learning_rate=0.05"
            )
        try:
            parts = dotted_key(key)
        except KeyError as problem:
            path, message = problem.args
            raise ConfigError(source, path, f"{message} (--set {item})") from None
        key = ".".join(parts)
        try:
            value = parse_yaml(raw) if raw.strip() else None
        except YAMLLimitError as exc:
            raise ConfigError(source, key, f"refused the value of --set {key}: the YAML {exc}") from None
        except yaml.YAMLError:
            raise ConfigError(source, key, f"cannot parse the value {raw!r} of --set {key} as YAML") from None
        set_dotted(data, parts, value)
    return data


_AT = re.compile(r"^(?P<message>.*?)(?: - at (?P<in_key>`key` in )?`\$(?P<path>[^`]*)`)?$", re.DOTALL)
_PATH_PART = re.compile(r"\.([^.\[]+)|\[(\d+|\.\.\.)\]")
_UNKNOWN = re.compile(r"^Object contains unknown field `(.*)`$", re.DOTALL)
_MISSING = re.compile(r"^Object missing required field `(.*)`$", re.DOTALL)
_LONGEST = re.compile(r"^Expected `array` of length <= (\d+)$")


def _number(value: float) -> str:
    return f"{value:_}" if isinstance(value, int) else f"{value:g}"


def _one_of(names: Sequence[str]) -> str:
    """``a, b or c``."""
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"


def _allowed(annotation: Any) -> str:
    """What a key accepts, read off its schema type: ``a number in (0, 1]``, ``an integer >= 1``, ``'a' or 'b'``."""
    members, metas = _unpacked(annotation)
    members = [member for member in members if member not in (type(None), UnsetType)]
    literals = [repr(value) for member in members if typing.get_origin(member) is Literal for value in member.__args__]
    if literals:
        return _one_of(literals)
    section = _section_of(annotation)
    if section is not None:
        return f"a mapping with keys {', '.join(_fields(section))}"
    if _is_mapping(annotation):
        return "a mapping"
    if any(member is list or typing.get_origin(member) is list for member in members):
        return "a list"
    kinds = ["true or false"] if bool in members else []
    kinds += ["a number"] if float in members else ["an integer"] if int in members else []
    if str in members:
        kinds.append("a non-empty string" if any(meta.min_length for meta in metas) else "a string")
    if len(kinds) != 1 or kinds[0] not in ("a number", "an integer"):
        return _one_of(kinds) if kinds else "a value"
    kind = kinds[0]
    low = high = None
    for meta in metas:
        low = ("(", ">", meta.gt) if meta.gt is not None else ("[", ">=", meta.ge) if meta.ge is not None else low
        high = (")", "<", meta.lt) if meta.lt is not None else ("]", "<=", meta.le) if meta.le is not None else high
    if low and high:
        return f"{kind} in {low[0]}{_number(low[2])}, {_number(high[2])}{high[0]}"
    if low or high:
        return f"{kind} {(low or high)[1]} {_number((low or high)[2])}"  # type: ignore[index]
    return kind


def _short(value: Any, limit: int = 60) -> str:
    """A value's repr, cut to one short line (a 4000-digit integer or a long list stays readable)."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10**limit:
        return f"an integer of {len(str(abs(value)))} digits"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _failing_key(mapping: Any, value_type: Any) -> Any:
    """The first key of ``mapping`` whose value ``value_type`` refuses (msgspec names a mapping's value ``[...]``)."""
    for key, value in mapping.items() if isinstance(mapping, dict) else ():
        try:
            msgspec.convert(value, value_type, strict=False)
        except msgspec.ValidationError:
            return key
    return "..."


def _locate(path: str, data: Any, root: type[_Section]) -> tuple[list[str], Any, Any, bool]:
    """Follow an error's path (msgspec's ``.algo.gamma``, ``.logging.formats[1]``) through the schema and the raw
    data: the key's parts as a config spells them, the schema type there, the value the config gave there, and
    whether the path passed through a mapping of free keys (tune.space's dotted keys)."""
    keys: list[str] = []
    annotation: Any = root
    value = data
    free = False
    for name, index in _PATH_PART.findall(path):
        section = _section_of(annotation)
        if section is not None:
            info = _fields(section).get(name)
            annotation = info.type if info is not None else Any
            part: Any = name
        else:
            free = free or _is_mapping(annotation)
            value_type = _item_type(annotation)
            part = _failing_key(value, value_type) if index == "..." else int(index) if index else name
            annotation = value_type
        try:
            value = value[part]
        except (KeyError, IndexError, TypeError):
            value = None
        keys.append(str(part))
    return keys, annotation, value, free


def _describe(error: msgspec.ValidationError, data: Any, root: type[_Section]) -> tuple[str, str]:
    """The key and a one-line message for msgspec's error: where from msgspec, what is allowed from the schema."""
    match = _AT.match(str(error))
    assert match is not None  # the pattern matches any text
    message = match["message"]
    keys, annotation, value, free = _locate(match["path"] or "", data, root)
    cause = error.__cause__
    if isinstance(cause, _Invalid):  # a section's own check
        if cause.key:
            keys.append(cause.key)
            value = value.get(cause.key) if isinstance(value, dict) else None
        got = f"got {_short(value)}; " if value is not None and not isinstance(value, dict) else ""
        return ".".join(keys), f"{got}{cause}"
    if match["in_key"]:
        bad = next((k for k in value if not isinstance(k, str)), None) if isinstance(value, dict) else None
        return ".".join(keys), f"got the key {_short(bad)}; allowed: a mapping with string keys"
    if unknown := _UNKNOWN.match(message):
        allowed = _fields(_section_of(annotation) or root)
        if free:  # a section under a free key, maybe dotted (tune.space.algo.gamma): name the unknown key apart
            return ".".join(keys), unknown_key(unknown[1], allowed)
        return ".".join([*keys, unknown[1]]), unknown_key(unknown[1], allowed, named=False)
    if missing := _MISSING.match(message):
        return ".".join([*keys, missing[1]]), "required key is missing"
    if annotation is Any:
        return ".".join(keys), message
    allowed = _allowed(annotation)
    if allowed == "a list" and (longest := _LONGEST.search(message)):
        allowed += f" of at most {longest[1]} items"
    got = "" if isinstance(value, dict) else f"got {_short(value)}; "
    return ".".join(keys), f"{got}allowed: {allowed}"


def data_key(data: Any) -> str:
    """Config data as stable text, to key a cache by it: mappings sorted by key, keys of any type kept apart."""

    def plain(node: Any) -> Any:
        if isinstance(node, dict):
            return {k if isinstance(k, str) else f"{type(k).__name__} {k!r}": plain(v) for k, v in node.items()}
        return [plain(item) for item in node] if isinstance(node, (list, tuple)) else node

    return json.dumps(plain(data), sort_keys=True, default=repr)


def override_of(key: str, overrides: Sequence[str]) -> str | None:
    """The last ``--set`` override that set ``key`` or the mapping it is in (not one inside it: a section's own
    check, such as exploration's final <= initial, is not the fault of whichever of its keys came last)."""
    for item in reversed(overrides):
        set_key = ".".join(dotted_key(item.partition("=")[0]))
        if key and (key == set_key or key.startswith(set_key + ".")):
            return item
    return None


def check(data: Any, section: type[SectionT], source: str) -> SectionT:
    """``data`` read as a ``section`` (msgspec's lax mode: ``"0.5"`` is a number, ``1e3`` an integer, but no
    boolean is a number); a one-line ``ConfigError`` naming file and key if the schema refuses it."""
    try:
        return msgspec.convert(data, section, strict=False)
    except msgspec.ValidationError as exc:
        key, message = _describe(exc, data, section)
        raise ConfigError(source, key, message) from None


def validate(data: Any, source: str) -> Config:
    """Check a raw mapping against the schema; raise a one-line ``ConfigError`` naming file and key."""
    if not isinstance(data, dict):
        raise ConfigError(source, "", "the config must be a mapping with sections env, algo, train, eval, solve")
    config = check(data, Config, source)
    if config.solve.method == "policy_iteration":
        if config.baseline_gamma >= 1.0:
            key = "algo.gamma" if config.solve.gamma is None else "solve.gamma"
            raise ConfigError(source, key, f"got {config.baseline_gamma!r}; policy iteration needs a discount < 1")
        if config.solve.sweep and max(config.solve.sweep) >= 1.0:
            raise ConfigError(source, "solve.sweep", "policy iteration needs every discount < 1")
    return config


def _read_text(path: Path, source: str) -> str:
    """The file's text, refusing what is not a regular file (a FIFO, /dev/zero) or is over ``MAX_BYTES``."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)  # non-blocking: opening a FIFO must not wait for a writer
    except FileNotFoundError:
        raise ConfigError(source, "", "no such file") from None
    except OSError as exc:
        raise ConfigError(source, "", f"cannot read: {exc.strerror or exc}") from None
    info = os.fstat(fd)
    if not stat.S_ISREG(info.st_mode):
        os.close(fd)
        kind = "a directory" if stat.S_ISDIR(info.st_mode) else "not a regular file"
        raise ConfigError(source, "", f"{kind}; a config must be a YAML file")
    if info.st_size > MAX_BYTES:
        os.close(fd)
        raise ConfigError(source, "", f"{info.st_size:,} bytes; a config may have at most {MAX_BYTES // 1024} KiB")
    with os.fdopen(fd, "rb") as file:
        try:
            return file.read(MAX_BYTES + 1).decode("utf-8")
        except UnicodeDecodeError:
            raise ConfigError(source, "", "cannot read: not UTF-8 text") from None
        except OSError as exc:
            raise ConfigError(source, "", f"cannot read: {exc.strerror or exc}") from None


def read_config_data(path: str | Path, overrides: list[str] | None = None) -> dict[str, Any]:
    """A config file as raw data, with section aliases resolved and ``--set`` overrides applied (not validated)."""
    path = Path(path)
    source = str(path)
    text = _read_text(path, source)
    try:
        data = parse_yaml(text)
    except YAMLLimitError as exc:
        raise ConfigError(source, "", f"refused: the YAML {exc}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(source, "", f"not valid YAML{_yaml_problem(exc)}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(source, "", "the config must be a mapping with sections env, algo, train, eval, solve")
    for alias, section in SECTION_ALIASES.items():
        if alias in data:
            if section in data:
                raise ConfigError(source, alias, f"give either {section!r} or its alias {alias!r}, not both")
            data[section] = data.pop(alias)
    data = apply_overrides(data, overrides or [], source)
    data.setdefault("name", path.stem)
    return data


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """Where and what PyYAML found, on one line: `` at line 3, column 6: expected ',' or ']', but got ':'``."""
    mark, problem = getattr(exc, "problem_mark", None), getattr(exc, "problem", None)
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
    if not problem:
        return where
    hint = " (YAML indents with spaces, not tabs)" if "'\\t'" in problem else ""
    return f"{where}: {' '.join(problem.split())}{hint}"


def load_config(path: str | Path, overrides: list[str] | None = None) -> Config:
    """Read a YAML config file, apply ``--set`` overrides and validate every key."""
    return validate(read_config_data(path, overrides), str(path))
