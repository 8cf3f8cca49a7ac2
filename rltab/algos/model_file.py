"""Reading a model file without running anything from it.

SB3 keeps a model's constructor data as JSON in the zip's ``data`` entry, but pickles (cloudpickle) the values
JSON cannot hold, under ``:serialized:``; loading unpickles them, and a crafted pickle runs code. ``check`` reads
the archive first and returns ``custom_objects`` for every pickled field rltab writes, so SB3 never unpickles
anything: the class and spaces are rebuilt from plain JSON, arrays, deques and the random generator are read
by an unpickler that knows only those types, the learning-rate schedule is rebuilt by SB3 from
``learning_rate``. Any other pickled field, unknown file or wrong shape is refused. Tensors are read by
``torch.load(weights_only=True)``, as SB3 does.
"""

from __future__ import annotations

import base64
import io
import json
import pickle
import re
import zipfile
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from rltab.algos.arguments import check_hyperparameters, whole_number
from rltab.algos.base import HYPERPARAMETERS
from rltab.algos.policy import TabularPolicy
from rltab.errors import RltabError
from rltab.model import MASK_SOURCES

MAX_DATA_BYTES = 16 * 1024 * 1024  # the JSON entry: a few KiB in practice
MAX_TOTAL_BYTES = 8 * 1024**3  # all entries once unpacked (a zip bomb declares petabytes)
ENTRIES = {"data", "policy.pth", "pytorch_variables.pth", "_stable_baselines3_version", "system_info.txt"}
SPACES = ("observation_space", "action_space")
# Pickled fields rltab writes whose content matters, and the only classes their pickles may name.
GENERATORS = ("_rng", "_env_rng", "_predict_rng")  # training, the simulated env, predict(deterministic=False)
PICKLED = {"_last_obs", "_last_episode_starts", "ep_info_buffer", "ep_success_buffer", *GENERATORS}
REBUILT = {"policy_class", "lr_schedule", *SPACES}  # rebuilt from plain values, whatever the file holds
SAFE_GLOBALS = {
    ("numpy", "dtype"),
    ("numpy", "ndarray"),
    ("numpy._core.numeric", "_frombuffer"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.multiarray", "scalar"),
    ("collections", "deque"),
    ("numpy.random._pickle", "__generator_ctor"),
    ("numpy.random._pickle", "__bit_generator_ctor"),
    ("numpy.random._pcg64", "PCG64"),
    ("numpy.random.bit_generator", "SeedSequence"),
    ("numpy.random.bit_generator", "__pyx_unpickle_SeedSequence"),
}
EXPECTED_TYPES = {
    "_last_obs": (np.ndarray, type(None)),
    "_last_episode_starts": (np.ndarray, type(None)),
    "ep_info_buffer": (deque, type(None)),
    "ep_success_buffer": (deque, type(None)),
    **{name: (np.random.Generator, type(None)) for name in GENERATORS},
}


class _DataUnpickler(pickle.Unpickler):
    """Unpickles arrays, deques and numpy's generator; any other class or function is refused."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in SAFE_GLOBALS:
            raise pickle.UnpicklingError(f"it names {module}.{name}")
        return super().find_class(module, name)


def _unpickle(field: str, value: dict[str, Any]) -> Any:
    try:
        obj = _DataUnpickler(io.BytesIO(base64.b64decode(value[":serialized:"], validate=True))).load()
    except Exception as exc:  # the bytes are the file's: whatever fails is the file's fault
        raise RltabError(f"refused: the pickled field {field!r} is not plain data ({exc})") from None
    if not isinstance(obj, EXPECTED_TYPES[field]):
        raise RltabError(f"the field {field!r} holds a {type(obj).__name__}")
    return obj


def _space(data: dict[str, Any], field: str) -> spaces.Discrete:
    """A ``Discrete`` space from the plain attributes SB3 writes beside the pickle (``n`` and ``start``)."""
    value = data.get(field)
    if not isinstance(value, dict) or "Discrete" not in str(value.get(":type:", "")):
        raise RltabError(f"the field {field!r} is missing or is not a Discrete space")
    n, start = str(value.get("n", "")), str(value.get("start", "0"))
    if not re.fullmatch(r"[0-9]{1,12}", n) or int(n) < 1 or start != "0":
        raise RltabError(f"the field {field!r} has n={n!r}, start={start!r}; expected a count >= 1 and start 0")
    return spaces.Discrete(int(n))


def _tensors(archive: zipfile.ZipFile, name: str) -> Any:
    try:
        with archive.open(name) as file:
            return torch.load(file, map_location="cpu", weights_only=True)
    except Exception as exc:  # a truncated or tampered entry fails somewhere in torch's reader
        first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ""  # torch's text runs to pages
        raise RltabError(f"{name} is damaged ({type(exc).__name__}: {first})") from None


def _check_plain(data: dict[str, Any], cls: type) -> None:
    """Plain fields become attributes of the model: none may shadow a method or name an env to build."""
    for key, value in data.items():
        if key in PICKLED or key in REBUILT:
            continue
        if isinstance(value, dict) and ":serialized:" in value:
            raise RltabError(f"refused: the field {key!r} is pickled, and rltab writes no such field")
        if key == "env" or key.startswith("__") or callable(getattr(cls, key, None)):
            raise RltabError(f"refused: the field {key!r} is not one rltab writes")
    if data.get("policy_kwargs", {}) != {}:
        raise RltabError("refused: policy_kwargs must be empty, as rltab writes them")
    if "policy_class" not in data:
        raise RltabError("the field 'policy_class' is missing")
    if data.get("use_sde", False) is not False:
        raise RltabError(f"use_sde is {str(data['use_sde'])[:40]!r}; rltab writes false")
    values = {name: data.get(name, default) for name, default in HYPERPARAMETERS.items()}
    try:  # what cannot run: loading sets these without the constructor's checks
        check_hyperparameters(**values, ranges=False)
    except ValueError as exc:
        raise RltabError(str(exc)[:200]) from None
    for name, low, high in (("n_envs", 1, 256), ("chunk_episodes", 1, 2**31), ("max_states", 1, 2**31)):
        value = data.get(name, 1)  # a whole float too: a model made with max_states=1e5 saved it as 100000.0
        count = whole_number(value)
        if count is None or not low <= count <= high:
            raise RltabError(f"{name} is {str(value)[:40]!r}, not a count in [{low}, {high}]")


def check(path: Path, classes: dict[str, type]) -> tuple[type, dict[str, Any]]:
    """The algorithm class and the ``custom_objects`` to load ``path`` with; ``RltabError`` if unsafe or bad."""
    with zipfile.ZipFile(path) as archive:
        infos = {info.filename: info for info in archive.infolist()}
        unknown = sorted(set(infos) - ENTRIES)
        if unknown:
            raise RltabError(f"refused: the archive holds {', '.join(unknown)}, which rltab does not write")
        if "data" not in infos or "policy.pth" not in infos:
            raise RltabError("not a model saved by rltab (no 'data' or 'policy.pth' entry)")
        if infos["data"].file_size > MAX_DATA_BYTES or sum(i.file_size for i in infos.values()) > MAX_TOTAL_BYTES:
            raise RltabError("refused: the archive unpacks to more than a model can hold")
        try:
            data = json.loads(archive.read("data"))
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
            raise RltabError("not a model saved by rltab (its 'data' entry is not JSON)") from None
        algorithm = str(data.get("algorithm")) if isinstance(data, dict) else None
        if algorithm not in classes:
            raise RltabError(f"not a model saved by rltab (algorithm: {str(algorithm)[:40]!r})")
        cls = classes[data["algorithm"]]
        _check_plain(data, cls)
        custom: dict[str, Any] = {"policy_class": TabularPolicy, "lr_schedule": None}
        custom.update({field: _space(data, field) for field in SPACES})
        for field in PICKLED:
            value = data.get(field)
            custom[field] = _unpickle(field, value) if isinstance(value, dict) else None
        params = _tensors(archive, "policy.pth")
        if "pytorch_variables.pth" in infos:
            _tensors(archive, "pytorch_variables.pth")
    shape = (cls.n_tables, int(custom["observation_space"].n), int(custom["action_space"].n))
    table = params.get("q_table") if isinstance(params, dict) else None
    if not isinstance(table, torch.Tensor) or set(params) != {"q_table"} or tuple(table.shape) != shape:
        raise RltabError(f"policy.pth does not hold one q_table of shape {shape}")
    if not torch.isfinite(table).all():  # training on finite rewards never writes one
        raise RltabError("policy.pth: its q_table holds values that are not finite (nan or inf)")
    _check_masks(data, *shape[1:])
    return cls, custom


def _check_masks(data: dict[str, Any], n_states: int, n_actions: int) -> None:
    """``action_mask`` names a mask source; ``reported_masks`` and ``mask_rows`` list [state, allowed actions...]
    within the table."""
    source = data.get("action_mask", "auto")
    if source not in MASK_SOURCES:
        raise RltabError(f"action_mask is {str(source)[:40]!r}, not one of {', '.join(MASK_SOURCES)}")

    def entry(item: Any) -> bool:
        return (
            isinstance(item, list) and len(item) >= 1 and all(type(v) is int for v in item)
            and 0 <= item[0] < n_states and all(0 <= v < n_actions for v in item[1:])
        )  # fmt: skip

    for field in ("reported_masks", "mask_rows"):
        rows = data.get(field)
        if rows is not None and (not isinstance(rows, list) or not all(map(entry, rows))):
            raise RltabError(f"{field} is not a list of [state, allowed actions...] within the table")
