"""Tabular TD control on SB3's BaseAlgorithm: the config names map to the classes here."""

import zipfile
from pathlib import Path
from typing import Any

from rltab.algos import model_file, saved
from rltab.algos.base import TabularAlgorithm
from rltab.algos.double_q import DoubleQLearning
from rltab.algos.expected_sarsa import ExpectedSARSA
from rltab.algos.policy import TabularPolicy
from rltab.algos.q_learning import QLearning
from rltab.algos.sarsa import SARSA
from rltab.errors import RltabError

ALGORITHMS: dict[str, type[TabularAlgorithm]] = {
    "q_learning": QLearning,
    "sarsa": SARSA,
    "double_q": DoubleQLearning,
    "expected_sarsa": ExpectedSARSA,
}
ALGORITHMS_BY_CLASS = {cls.__name__: cls for cls in ALGORITHMS.values()}


def load_model(path: str | Path, env: Any = None) -> TabularAlgorithm:
    """Load any rltab model file, whichever algorithm saved it, without running anything from it.

    The archive is checked before SB3 reads it (``rltab.algos.model_file``): a file that is not a model rltab
    wrote, or that carries a pickled field rltab does not write, is a one-line ``RltabError``. An error after
    that check is not the file's and is not reported as one.
    """
    path = _model_path(path)
    cls, custom_objects = _checked(path)
    return cls.load(path, env=env, device="cpu", custom_objects=custom_objects)


def saved_env(path: str | Path) -> tuple[Any, Any]:
    """The env spec and the ``action_mask`` a model file was saved with (plain JSON), once the file is known to
    be a model rltab wrote: what ``rltab eval`` builds the env from before loading the model with it."""
    path = _model_path(path)
    _checked(path)
    data = saved.read_data(path)
    return data.get("env_spec"), data.get("action_mask", "auto")


def _model_path(path: str | Path) -> Path:
    """The file a path names, as for SB3's load: "model" is model.zip where only that exists."""
    path = Path(path)
    if path.name and path.suffix != ".zip" and not path.is_file():
        zipped = path.with_name(path.name + ".zip")
        if zipped.is_file():
            return zipped
    return path


def _checked(path: Path) -> tuple[type[TabularAlgorithm], dict[str, Any]]:
    """``model_file.check`` with its failures as one-line ``RltabError``s naming the file."""
    if not path.is_file():
        raise RltabError(f"{path}: no such model file")
    try:
        return model_file.check(path, ALGORITHMS_BY_CLASS)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError) as exc:
        raise RltabError(f"{path}: not a readable model file ({type(exc).__name__}: {exc})") from None
    except RltabError as exc:
        raise RltabError(f"{path}: {exc}") from None


__all__ = [
    "ALGORITHMS",
    "SARSA",
    "DoubleQLearning",
    "ExpectedSARSA",
    "QLearning",
    "TabularAlgorithm",
    "TabularPolicy",
    "load_model",
    "saved_env",
]
