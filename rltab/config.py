"""Experiment configs: the schema, YAML loading, ``--set`` overrides and one-line validation errors."""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from rltab.errors import ConfigError

ALGORITHMS = ("q_learning", "sarsa", "double_q", "expected_sarsa")


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_default=True)


class EnvConfig(_Section):
    """Which gymnasium environment to build and how."""

    id: str = Field(min_length=1)
    kwargs: dict[str, Any] = Field(default_factory=dict)
    n_envs: int = Field(default=1, ge=1, le=256)
    max_episode_steps: int | None = Field(default=None, ge=1)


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
        return self


class AlgoConfig(_Section):
    """The learning algorithm and its hyper-parameters."""

    name: Literal["q_learning", "sarsa", "double_q", "expected_sarsa"] = "q_learning"
    learning_rate: float = Field(default=0.1, gt=0.0, le=1.0)
    gamma: float = Field(default=0.99, ge=0.0, le=1.0)
    exploration: ExplorationConfig = Field(default_factory=ExplorationConfig)
    engine: Literal["auto", "python", "compiled"] = "auto"


class TrainConfig(_Section):
    """How long to train: a number of episodes, of timesteps, or both (whichever ends first)."""

    episodes: int | None = Field(default=None, ge=1)
    timesteps: int | None = Field(default=None, ge=1)
    seed: int = Field(default=0, ge=0)

    @model_validator(mode="after")
    def _some_budget(self) -> TrainConfig:
        if self.episodes is None and self.timesteps is None:
            raise ValueError("give 'episodes' or 'timesteps'")
        return self


class EvalConfig(_Section):
    """Greedy evaluation during and after training."""

    every: int = Field(default=1000, ge=1)
    episodes: int = Field(default=100, ge=1)
    final_episodes: int = Field(default=1000, ge=1)
    horizon: int = Field(default=1000, ge=1)


class SolveConfig(_Section):
    """Exact planning: the ``solve`` command, and the baseline of ``train``."""

    method: Literal["value_iteration", "policy_iteration"] = "value_iteration"
    gamma: float | None = Field(default=None, ge=0.0, le=1.0)
    threshold: float = Field(default=1e-6, gt=0.0)
    max_iterations: int = Field(default=100_000, ge=1)
    sweep: list[float] | None = None

    @field_validator("sweep")
    @classmethod
    def _gammas_in_range(cls, values: list[float] | None) -> list[float] | None:
        if values is not None and (not values or any(not 0.0 <= g <= 1.0 for g in values)):
            raise ValueError("a non-empty list of discount factors in [0, 1]")
        return values


class LoggingConfig(_Section):
    """Where results go: the Rerun recording, the SB3 logger, the progress bar."""

    rerun: bool = True
    spawn: bool = False
    every: int = Field(default=100, ge=1)
    formats: list[Literal["stdout", "csv", "tensorboard", "log", "json"]] = Field(default_factory=lambda: ["csv"])
    progress_bar: bool = True


class Config(_Section):
    """One experiment."""

    name: str = ""
    env: EnvConfig
    algo: AlgoConfig = Field(default_factory=AlgoConfig)
    train: TrainConfig | None = None
    eval: EvalConfig = Field(default_factory=EvalConfig)
    solve: SolveConfig = Field(default_factory=SolveConfig)
    logging: LoggingConfig = Field(default_factory=LoggingConfig)
    out_dir: str = "runs"

    @property
    def baseline_gamma(self) -> float:
        """Discount of the exact solution: ``solve.gamma``, else the algorithm's."""
        return self.algo.gamma if self.solve.gamma is None else self.solve.gamma

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json")


def _fix_numbers(value: Any) -> Any:
    """Turn strings such as ``1e-6`` (which PyYAML reads as text) into numbers, recursively."""
    if isinstance(value, dict):
        return {k: _fix_numbers(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_fix_numbers(v) for v in value]
    if isinstance(value, str):
        try:
            number = float(value)
        except ValueError:
            return value
        if math.isfinite(number) and any(c in value.lower() for c in "e."):
            return number
    return value


def _known_section(path: list[str]) -> type[BaseModel] | None:
    """The schema class at a dotted path, or None where the path leads into free-form data (env.kwargs)."""
    model: type[BaseModel] = Config
    for part in path:
        field = model.model_fields.get(part)
        if field is None:
            raise KeyError(part)
        annotation = field.annotation
        candidates = getattr(annotation, "__args__", (annotation,))
        sub = next((c for c in candidates if isinstance(c, type) and issubclass(c, BaseModel)), None)
        if sub is None:
            return None
        model = sub
    return model


def apply_overrides(data: dict[str, Any], overrides: list[str], source: str) -> dict[str, Any]:
    """Apply ``dotted.key=value`` overrides; values are YAML scalars; keys must be known to the schema."""
    data = copy.deepcopy(data)
    for item in overrides:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError("--set", item, "expected KEY=VALUE with a dotted key, e.g. algo.learning_rate=0.05")
        parts = key.split(".")
        try:
            section = _known_section(parts[:-1])
        except KeyError as unknown:
            raise ConfigError("--set", key, f"unknown key {unknown.args[0]!r}") from None
        if section is not None and parts[-1] not in section.model_fields:
            allowed = ", ".join(section.model_fields)
            raise ConfigError("--set", key, f"unknown key {parts[-1]!r}; allowed: {allowed}")
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError:
            raise ConfigError("--set", key, f"cannot parse value {raw!r}") from None
        node = data
        for part in parts[:-1]:
            child = node.get(part)
            if not isinstance(child, dict):
                child = node[part] = {}
            node = child
        node[parts[-1]] = value
    return data


def _describe(error: dict[str, Any]) -> tuple[str, str]:
    key = ".".join(str(p) for p in error["loc"] if not str(p).startswith("function-after"))
    kind, message = error["type"], error["msg"]
    if kind == "extra_forbidden":
        return key, "unknown key"
    if kind == "missing":
        return key, "required key is missing"
    if kind == "literal_error":
        expected = error.get("ctx", {}).get("expected", "")
        return key, f"got {error['input']!r}; allowed: {expected}"
    message = message.removeprefix("Value error, ")
    if "input" in error and not isinstance(error["input"], dict):
        message = f"got {error['input']!r}; {message[0].lower()}{message[1:]}"
    return key, message


def validate(data: Any, source: str) -> Config:
    """Check a raw mapping against the schema; raise a one-line ``ConfigError`` naming file and key."""
    if not isinstance(data, dict):
        raise ConfigError(source, "", "the config must be a mapping with sections env, algo, train, eval, solve")
    try:
        config = Config.model_validate(_fix_numbers(data))
    except ValidationError as exc:
        key, message = _describe(exc.errors()[0])
        if key.endswith(".") or not key:
            key = key.rstrip(".")
        if exc.errors()[0]["type"] == "extra_forbidden":
            parent = _known_section(key.split(".")[:-1]) or Config
            message += "; allowed: " + ", ".join(parent.model_fields)
        raise ConfigError(source, key, message) from None
    return config


def load_config(path: str | Path, overrides: list[str] | None = None) -> Config:
    """Read a YAML config file, apply ``--set`` overrides and validate every key."""
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(source, "", "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(source, "", f"cannot read: {exc}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark else ""
        raise ConfigError(source, "", f"not valid YAML{where}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(source, "", "the config must be a mapping with sections env, algo, train, eval, solve")
    data = apply_overrides(data, overrides or [], source)
    data.setdefault("name", path.stem)
    return validate(data, source)


def config_stem(path: str | Path) -> str:
    """The short name used for run directories: the config file's stem."""
    return Path(path).stem
