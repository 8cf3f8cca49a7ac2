"""The plain data of a model file: its ``data`` entry read without unpickling anything, and the values rltab
writes there as JSON (env kwargs, action masks) rather than as pickles the safe loader would refuse."""

from __future__ import annotations

import io
import json
import os
import zipfile
from typing import Any

import numpy as np
from stable_baselines3.common.save_util import open_path


def read_data(path: Any) -> Any:
    """A model file's ``data`` entry as parsed JSON (a path, or a stream left where it was); None where the file
    is not a zip with a JSON ``data`` entry, which SB3's own load then reports."""
    try:
        file = open_path(path, "r", verbose=0, suffix="zip")
    except (OSError, ValueError):
        return None
    start = file.tell()
    try:
        with zipfile.ZipFile(file) as archive:
            data = json.loads(archive.read("data"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None
    finally:
        if isinstance(path, io.IOBase):
            file.seek(start)
        else:
            file.close()
    return data


def shown(path: Any) -> str:
    """The path as an error names it (a stream has none)."""
    return str(path) if isinstance(path, str | os.PathLike) else "the file"


def plain(value: Any) -> Any:
    """NumPy arrays and numbers in env kwargs (a FrozenLake ``desc``) as the lists, numbers and text JSON holds."""
    if isinstance(value, np.ndarray | np.generic):
        return plain(value.tolist())
    if isinstance(value, bytes):  # a char array's cells: b"S" is "S" to the env's np.asarray(desc, dtype="c")
        return value.decode("latin-1")
    if isinstance(value, list | tuple):
        return [plain(item) for item in value]
    if isinstance(value, dict):
        return {key: plain(item) for key, item in value.items()}
    return value


def mask_rows(mask: np.ndarray) -> list[list[int]]:
    """A mask as plain JSON: [row, allowed actions...] for each row some action is masked in."""
    return [[int(row), *np.flatnonzero(mask[row]).tolist()] for row in np.flatnonzero(~mask.all(axis=1))]


def mask_from_rows(rows: list[list[int]], shape: tuple[int, ...]) -> np.ndarray:
    """The (S, A) mask that ``mask_rows`` wrote."""
    mask = np.ones(shape, dtype=bool)
    for row, *allowed in rows:
        mask[row] = False
        mask[row, allowed] = True
    return mask
