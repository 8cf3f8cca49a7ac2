"""Tabular TD control on SB3's BaseAlgorithm: the config names map to the classes here."""

import json
import zipfile
from pathlib import Path
from typing import Any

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
    """Load any rltab model file, whichever algorithm saved it; a bad file is a one-line ``RltabError``."""
    path = Path(path)
    if not path.is_file():
        raise RltabError(f"{path}: no such model file")
    try:
        with zipfile.ZipFile(path) as archive:  # SB3 keeps the constructor data as JSON in "data"
            name = json.loads(archive.read("data"))["algorithm"]
        return ALGORITHMS_BY_CLASS[name].load(path, env=env, device="cpu")
    except zipfile.BadZipFile:
        raise RltabError(f"{path}: not a model file (not a zip archive)") from None
    except (KeyError, json.JSONDecodeError) as exc:
        raise RltabError(f"{path}: not a model saved by rltab (missing or unreadable {exc})") from None
    except Exception as exc:  # a damaged archive can fail anywhere in torch or SB3
        raise RltabError(f"{path}: the model file is damaged ({type(exc).__name__}: {exc})") from None


__all__ = [
    "ALGORITHMS",
    "SARSA",
    "DoubleQLearning",
    "ExpectedSARSA",
    "QLearning",
    "TabularAlgorithm",
    "TabularPolicy",
    "load_model",
]
