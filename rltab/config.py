"""Experiment configs: the schema, YAML loading, ``--set`` overrides and one-line validation errors."""

from __future__ import annotations

import copy
import inspect
import os
import re
import stat
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic.fields import FieldInfo

from rltab.errors import ConfigError

SECTION_ALIASES = {"baseline": "solve"}  # DESIGN's other name for the exact-solution section
MODULE_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")
SEED_LIMIT = 2**32  # numpy and gymnasium seeds are 32-bit
MAX_HORIZON = 100_000  # steps per episode, or of an exact evaluation
MAX_COUNT = 10**9  # episodes, timesteps and evaluation periods
MAX_EVAL_EPISODES = 1_000_000  # sampled episodes per evaluation
MAX_SEEDS = 100_000  # seeds of one sweep point


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_default=True)

    @field_validator("*", mode="before")
    @classmethod
    def _no_booleans_for_numbers(cls, value: Any, info: ValidationInfo) -> Any:
        """YAML reads ``yes``/``true`` as a boolean, which pydantic would otherwise take as the number 1."""
        if isinstance(value, bool) and info.field_name is not None:
            field = cls.model_fields[info.field_name]
            args = typing.get_args(field.annotation) or (field.annotation,)
            if bool not in args and (int in args or float in args):
                raise ValueError(f"allowed: {_allowed(field, 'a number')}")
        return value


class EnvConfig(_Section):
    """Which gymnasium environment to build and how."""

    id: str = Field(min_length=1)
    kwargs: dict[str, Any] = Field(default_factory=dict)
    n_envs: int = Field(default=1, ge=1, le=256)
    max_episode_steps: int | None = Field(default=None, ge=1, le=MAX_HORIZON)
    modules: list[str] = Field(default_factory=list, alias="import", max_length=100)  # imported before gymnasium.make
    max_memory_mb: int = Field(default=4096, ge=1, le=10**7)
    # which actions each state allows (rltab.model.MASK_SOURCES): the env's own mask, also info["action_mask"], none
    action_mask: Literal["auto", "info", "none"] = "auto"

    @field_validator("modules")
    @classmethod
    def _module_names(cls, values: list[str]) -> list[str]:
        for name in values:
            if not MODULE_NAME.match(name):
                raise ValueError(f"{name!r} is not a module name; allowed: a list of them, e.g. [my_package.envs]")
        return values


class ExplorationConfig(_Section):
    """Epsilon-greedy schedule: per-episode multiplicative ``decay`` (the chapter's) or a linear ``fraction``."""

    initial: float = Field(default=1.0, ge=0.0, le=1.0)
    final: float = Field(default=0.01, ge=0.0, le=1.0)
    decay: float | None = Field(default=0.999, gt=0.0, le=1.0)
    fraction: float | None = Field(default=None, gt=0.0, le=1.0)

    @model_validator(mode="after")
    def _one_schedule(self) -> ExplorationConfig:
        if self.fraction is not None and "decay" not in self.model_fields_set:
            self.decay = None
        if (self.decay is None) == (self.fraction is None):
            raise ValueError("give exactly one of 'decay' (per-episode factor) or 'fraction' (linear)")
        if self.final > self.initial:
            raise ValueError(f"'final' ({self.final}) must not exceed 'initial' ({self.initial}): epsilon only falls")
        return self


class AlgoConfig(_Section):
    """The learning algorithm and its hyper-parameters."""

    name: Literal["q_learning", "sarsa", "double_q", "expected_sarsa"] = "q_learning"
    learning_rate: float = Field(default=0.1, gt=0.0, le=1.0)
    gamma: float = Field(default=0.99, ge=0.0, le=1.0)
    exploration: ExplorationConfig = Field(default_factory=ExplorationConfig)
    engine: Literal["auto", "python", "compiled"] = "auto"
    max_states: int = Field(default=100_000, ge=1, le=10**7)  # cap of the growing state index (non-finite observations)


class TrainConfig(_Section):
    """How long to train: a number of episodes, of timesteps, or both (whichever ends first)."""

    episodes: int | None = Field(default=None, ge=1, le=MAX_COUNT)
    timesteps: int | None = Field(default=None, ge=1, le=MAX_COUNT * 1000)
    seed: int = Field(default=0, ge=0, lt=SEED_LIMIT)

    @model_validator(mode="after")
    def _some_budget(self) -> TrainConfig:
        if self.episodes is None and self.timesteps is None:
            raise ValueError("give 'episodes' or 'timesteps'")
        return self


class EvalConfig(_Section):
    """Greedy evaluation during and after training."""

    every: int = Field(default=1000, ge=1, le=MAX_COUNT)
    episodes: int = Field(default=100, ge=1, le=MAX_EVAL_EPISODES)
    final_episodes: int = Field(default=1000, ge=1, le=MAX_EVAL_EPISODES)
    horizon: int = Field(default=1000, ge=1, le=MAX_HORIZON)


class SolveConfig(_Section):
    """Exact planning: the ``solve`` command, and the baseline of ``train``."""

    method: Literal["value_iteration", "policy_iteration"] = "value_iteration"
    gamma: float | None = Field(default=None, ge=0.0, le=1.0)
    threshold: float = Field(default=1e-6, gt=0.0)
    max_iterations: int = Field(default=100_000, ge=1, le=10_000_000)
    sweep: list[float] | None = Field(default=None, max_length=1000)
    # also the discounted finite-horizon solution over N steps
    horizon: int | None = Field(default=None, ge=1, le=MAX_HORIZON)

    @field_validator("sweep")
    @classmethod
    def _gammas_in_range(cls, values: list[float] | None) -> list[float] | None:
        if values is not None and (not values or any(not 0.0 <= g <= 1.0 for g in values)):
            raise ValueError("allowed: a non-empty list of discount factors in [0, 1]")
        return values


class LoggingConfig(_Section):
    """Where results go: the Rerun recording, the SB3 logger, the progress bar."""

    rerun: bool = True
    spawn: bool = False
    every: int = Field(default=100, ge=1, le=MAX_COUNT)
    formats: list[Literal["stdout", "csv", "tensorboard", "log", "json"]] = Field(default_factory=lambda: ["csv"])
    progress_bar: bool = True


class ParamSpec(_Section):
    """One dimension of a search space: a range (``low``, ``high``, optionally ``log``) or a list of ``choices``."""

    low: int | float | None = None
    high: int | float | None = None
    log: bool = False
    choices: list[bool | int | float | str] | None = None

    @model_validator(mode="before")
    @classmethod
    def _known_keys(cls, data: Any) -> Any:
        unknown = [key for key in data if key not in cls.model_fields] if isinstance(data, dict) else []
        if unknown:
            raise ValueError(f"unknown key {unknown[0]!r}; allowed: {', '.join(cls.model_fields)}")
        return data

    @model_validator(mode="after")
    def _range_or_choices(self) -> ParamSpec:
        ranged = self.low is not None or self.high is not None
        if ranged == (self.choices is not None):
            raise ValueError("allowed: {low, high} with an optional log, or {choices: [...]}")
        if self.choices is not None:
            if not self.choices or len(set(map(repr, self.choices))) < len(self.choices):
                raise ValueError("choices: allowed: a non-empty list of distinct values")
            if self.log:
                raise ValueError("log: allowed only with a range {low, high}")
        elif self.low is None or self.high is None or not self.low < self.high:
            raise ValueError(f"got low {self.low!r}, high {self.high!r}; allowed: both, with low < high")
        elif self.log and self.low <= 0:
            raise ValueError(f"got low {self.low!r}; a log range needs low > 0")
        return self


class TuneConfig(_Section):
    """``rltab tune``: the search space (dotted config keys), what to maximise and how to prune."""

    space: dict[str, ParamSpec]
    metric: Literal["auto", "success", "return"] = "auto"
    pruner: Literal["successive_halving", "median", "none"] = "successive_halving"
    rungs: int = Field(default=4, ge=1, le=10)
    reduction_factor: int = Field(default=3, ge=2, le=10)
    seed: int | None = Field(default=None, ge=0)

    @field_validator("space")
    @classmethod
    def _known_leaves(cls, space: dict[str, ParamSpec]) -> dict[str, ParamSpec]:
        if not space:
            raise ValueError("allowed: a mapping of dotted config keys to {low, high[, log]} or {choices: [...]}")
        for key in space:
            parts = [SECTION_ALIASES.get(p, p) if i == 0 else p for i, p in enumerate(key.split("."))]
            if parts[0] in ("tune", "name", "out_dir", "logging") or not all(parts):
                raise ValueError(f"{key}: allowed: a key of env, algo, train, eval or solve")
            try:
                section = _section_at(parts[:-1])
            except _KeyProblem as problem:
                raise ValueError(f"{key}: {problem.message}") from None
            if section is not None:
                field = section.model_fields.get(parts[-1])
                if field is None:
                    raise ValueError(f"{key}: unknown key {parts[-1]!r}; allowed: {', '.join(section.model_fields)}")
                if _submodel(field.annotation) is not None or _is_mapping(field.annotation):
                    raise ValueError(f"{key}: is a section; give one of its keys")
        return space


class SweepConfig(_Section):
    """``rltab sweep``: a grid of config values (dotted key -> values) and the seeds trained at each point."""

    grid: dict[str, Any] | None = None
    seeds: int = Field(default=100, ge=1, le=MAX_SEEDS)
    metric: Literal["exact_success", "exact_return", "train_return", "train_return_last100"] | None = None

    @field_validator("grid")
    @classmethod
    def _grid_is_well_formed(cls, grid: dict[str, Any] | None) -> dict[str, Any] | None:
        from rltab.grid import GridError, parse_values

        if grid is None:
            return None
        if not grid:
            raise ValueError("an empty grid; give at least one key (or leave 'grid' out for a single point)")
        for key, values in grid.items():
            try:
                dotted_key(str(key))
                parse_values(values)
            except KeyError as problem:
                raise ValueError(": ".join(problem.args)) from None
            except GridError as exc:
                raise ValueError(f"{key}: {exc}") from None
        return grid


class Config(_Section):
    """One experiment."""

    name: str = ""
    env: EnvConfig
    algo: AlgoConfig = Field(default_factory=AlgoConfig)
    train: TrainConfig | None = None
    eval: EvalConfig = Field(default_factory=EvalConfig)
    solve: SolveConfig = Field(default_factory=SolveConfig)
    logging: LoggingConfig = Field(default_factory=LoggingConfig)
    sweep: SweepConfig = Field(default_factory=SweepConfig)
    out_dir: str = "runs"
    tune: TuneConfig | None = None

    @property
    def baseline_gamma(self) -> float:
        """Discount of the exact solution: ``solve.gamma``, else the algorithm's."""
        return self.algo.gamma if self.solve.gamma is None else self.solve.gamma

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json", by_alias=True)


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
        raise YAMLLimitError("an alias refers to the value that contains it (a recursive structure)")
    if depth > MAX_DEPTH:
        raise YAMLLimitError(f"nested more than {MAX_DEPTH} levels deep once aliases are expanded")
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
        raise YAMLLimitError(f"longer than the {MAX_BYTES // 1024} KiB a config may have")
    depth = 0
    for event in yaml.parse(text, Loader=_Loader):  # the event parser is iterative: safe at any depth
        if isinstance(event, yaml.CollectionStartEvent):
            depth += 1
            if depth > MAX_DEPTH:
                raise YAMLLimitError(f"nested more than {MAX_DEPTH} levels deep")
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
            raise YAMLLimitError(f"a number too long to read ({str(exc).split(';')[0]})") from None
    finally:
        loader.dispose()


def _submodel(annotation: Any) -> type[BaseModel] | None:
    """The config section class an annotation stands for (``AlgoConfig``, ``TrainConfig | None``), if any."""
    if _is_mapping(annotation):  # a mapping of free keys (env.kwargs, tune.space), not a section
        return None
    for candidate in typing.get_args(annotation) or (annotation,):
        if inspect.isclass(candidate) and not typing.get_args(candidate) and issubclass(candidate, BaseModel):
            return candidate
    return None


def _fields(model: type[BaseModel]) -> dict[str, FieldInfo]:
    """A section's fields by their YAML key (``import`` for ``EnvConfig.modules``)."""
    return {info.alias or name: info for name, info in model.model_fields.items()}


def _is_mapping(annotation: Any) -> bool:
    return any(c is dict or typing.get_origin(c) is dict for c in (annotation, *typing.get_args(annotation)))


class _KeyProblem(Exception):
    def __init__(self, key: str, message: str) -> None:
        super().__init__(message)
        self.key, self.message = key, message


def _section_at(parts: list[str]) -> type[BaseModel] | None:
    """The schema class at a dotted path, or None where the path leads into free-form data (env.kwargs)."""
    model: type[BaseModel] = Config
    for depth, part in enumerate(parts):
        key = ".".join(parts[: depth + 1])
        field = _fields(model).get(part)
        if field is None:
            raise _KeyProblem(key, f"unknown key {part!r}; allowed: {', '.join(_fields(model))}")
        sub = _submodel(field.annotation)
        if sub is not None:
            model = sub
        elif _is_mapping(field.annotation):
            return None
        else:
            raise _KeyProblem(key, "takes a single value, not sub-keys")
    return model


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
        raise KeyError(".".join(parts), f"unknown key {parts[-1]!r}; allowed: {', '.join(_fields(section))}")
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
            raise ConfigError(source, key, f"refused the value of --set {key}: the YAML is {exc}") from None
        except yaml.YAMLError:
            raise ConfigError(source, key, f"cannot parse the value {raw!r} of --set {key} as YAML") from None
        set_dotted(data, parts, value)
    return data


_KINDS = {
    "float": "a number",
    "int": "an integer",
    "bool": "true or false",
    "string": "a string",
    "dict": "a mapping",
    "model": "a mapping",
    "list": "a list",
}
_RANGE_ERRORS = ("greater_than", "greater_than_equal", "less_than", "less_than_equal")


def _field_at(loc: tuple[Any, ...]) -> FieldInfo | None:
    """The schema field at an error location, if the location is a plain key path."""
    model: type[BaseModel] | None = Config
    info = None
    for part in loc:
        if model is None or not isinstance(part, str):
            return None
        info = _fields(model).get(part)
        if info is None:
            return None
        model = _submodel(info.annotation)
    return info


def _number(value: float) -> str:
    return f"{value:_}" if isinstance(value, int) else f"{value:g}"


def _allowed(info: FieldInfo | None, kind: str) -> str:
    """What a field accepts, e.g. ``a number in (0, 1]`` or ``an integer >= 1``."""
    if info is None:
        return kind
    args = typing.get_args(info.annotation) or (info.annotation,)
    if int in args and float not in args:
        kind = "an integer"
    elif float in args:
        kind = "a number"
    low = high = None
    for item in info.metadata:
        if getattr(item, "gt", None) is not None:
            low = ("(", ">", item.gt)
        if getattr(item, "ge", None) is not None:
            low = ("[", ">=", item.ge)
        if getattr(item, "lt", None) is not None:
            high = (")", "<", item.lt)
        if getattr(item, "le", None) is not None:
            high = ("]", "<=", item.le)
    if low and high:
        kind += f" in {low[0]}{_number(low[2])}, {_number(high[2])}{high[0]}"
    elif low:
        kind += f" {low[1]} {_number(low[2])}"
    elif high:
        kind += f" {high[1]} {_number(high[2])}"
    return kind


def _short(value: Any, limit: int = 60) -> str:
    """A value's repr, cut to one short line (a 4000-digit integer or a long list stays readable)."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10**limit:
        return f"an integer of {len(str(abs(value)))} digits"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _describe(error: dict[str, Any]) -> tuple[str, str]:
    """The key path and a one-line message for the first pydantic error."""
    loc = tuple(p for p in error["loc"] if not str(p).startswith("function-"))
    key = ".".join(str(p) for p in loc)
    kind, message = error["type"], error["msg"]
    got = f"got {_short(error['input'])}; " if "input" in error and not isinstance(error["input"], dict) else ""
    if kind == "extra_forbidden":
        try:
            parent = _section_at([str(p) for p in loc[:-1]]) or Config
        except _KeyProblem:
            parent = Config
        return key, "unknown key; allowed: " + ", ".join(_fields(parent))
    if kind == "missing":
        return key, "required key is missing"
    if kind == "string_too_short":
        return key, f"{got}allowed: a non-empty string"
    if kind == "literal_error":
        expected = error.get("ctx", {}).get("expected", "")
        return key, f"{got}allowed: {expected}"
    if kind in _RANGE_ERRORS:
        return key, f"{got}allowed: {_allowed(_field_at(loc), 'a number')}"
    base = kind.split("_")[0]
    if base in _KINDS and kind.endswith(("_type", "_parsing", "_from_float")):
        info = _field_at(loc)
        if base == "model" and info is not None and _submodel(info.annotation) is not None:
            fields = ", ".join(_fields(_submodel(info.annotation)))  # type: ignore[arg-type]
            return key, f"{got}allowed: a mapping with keys {fields}"
        return key, f"{got}allowed: {_allowed(info, _KINDS[base])}"
    message = message.removeprefix("Value error, ")
    return key, f"{got}{message}"


def override_of(key: str, overrides: Sequence[str]) -> str | None:
    """The last ``--set`` override that set ``key`` or the mapping it is in (not one inside it: a section's own
    check, such as exploration's final <= initial, is not the fault of whichever of its keys came last)."""
    for item in reversed(overrides):
        set_key = ".".join(dotted_key(item.partition("=")[0]))
        if key and (key == set_key or key.startswith(set_key + ".")):
            return item
    return None


def validate(data: Any, source: str) -> Config:
    """Check a raw mapping against the schema; raise a one-line ``ConfigError`` naming file and key."""
    if not isinstance(data, dict):
        raise ConfigError(source, "", "the config must be a mapping with sections env, algo, train, eval, solve")
    try:
        config = Config.model_validate(data)
    except ValidationError as exc:
        key, message = _describe(exc.errors()[0])
        raise ConfigError(source, key, message) from None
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
        raise ConfigError(source, "", f"refused: the YAML is {exc}") from None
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
