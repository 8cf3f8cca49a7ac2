"""Errors that the command line reports as one line and exit status 2."""

import shlex
from collections.abc import Iterable
from pathlib import Path


class RltabError(ValueError):
    """Bad input from the user: a config, a command-line value, an environment or a model file."""


class ConfigError(RltabError):
    """A config value is missing, unknown, of the wrong type or out of range."""

    def __init__(self, source: str, key: str, message: str) -> None:
        self.source, self.key, self.message = source, key, message
        super().__init__(f"{source}: {key}: {message}" if key else f"{source}: {message}")


class StopTraining(RltabError):
    """Training cannot go on (an env broke its contract, the state index is full): ``rltab train`` saves the run
    so far, then reports this in one line and exits 2."""


class EnvContractError(StopTraining):
    """An env returned what its spaces rule out: an observation outside its observation space, a reward that is
    not a finite number."""

    @classmethod
    def outside(cls, env_id: str, observation: object, n_states: int) -> "EnvContractError":
        return cls(f"{env_id} returned observation {observation}, outside its observation space Discrete({n_states})")

    @classmethod
    def not_finite(cls, env_id: str, reward: object) -> "EnvContractError":
        return cls(f"{env_id} returned a reward of {reward}; rewards must be finite numbers")


class SaveError(RltabError):
    """A run could not be saved (a full disk, a read-only directory); its directory stays, marked incomplete."""


def closest(name: str, options: Iterable[str], n: int = 1) -> list[str]:
    """The ``n`` options ``name`` is most likely a typo of (difflib's close matches; none if none is close)."""
    import difflib  # only on an error's path

    return difflib.get_close_matches(name, list(options), n=n, cutoff=0.6)


def install_hint(extra: str) -> str:
    """The command that installs an optional extra: from the source checkout rltab runs from, if it does."""
    checkout = Path(__file__).resolve().parents[1]
    if (checkout / "pyproject.toml").is_file():
        return f"pip install -e {shlex.quote(f'{checkout}[{extra}]')}"
    return f"pip install {shlex.quote(f'rltab[{extra}]')}"
