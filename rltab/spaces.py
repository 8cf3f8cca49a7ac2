"""State indexing: any finite observation space as rows 0..n-1 of a Q-table.

- ``Discrete(n, start=k)``: observation ``k + i`` is row ``i``.
- ``Tuple``, ``Dict``, ``MultiDiscrete``, ``MultiBinary`` of finite parts and integer ``Box`` spaces with finite
  bounds: one row per combination, by mixed radix (the first part is the most significant digit), exact and
  reversible, as long as the combinations fit in ``max_states``.
- Anything else (float ``Box``, images whose combinations do not fit, ``Text``, spaces holding such parts): a
  growing index that gives each new observation the next row, keyed by a hash of its bytes, up to
  ``max_states`` rows; seeing one more distinct observation raises ``StateCapError``.

Every index works on single observations (``index``) and on a ``VecEnv``'s batches (``indices``), and can be
saved as plain data (``state``) and rebuilt from it (``index_from_state``).
"""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np
from gymnasium import spaces

from rltab.errors import EnvContractError, RltabError, StopTraining

DIGEST_SIZE = 16  # bytes of each observation's hash in the growing index
INT64 = np.iinfo(np.int64)


class StateCapError(StopTraining):
    """More distinct observations than ``algo.max_states``."""


def _radices(space: spaces.Space) -> tuple[list[int], list[int]] | None:
    """Lowest value and number of values of each scalar part, in order; None when a part is not finite."""
    if isinstance(space, spaces.Discrete):
        return [int(space.start)], [int(space.n)]
    if isinstance(space, spaces.MultiDiscrete):
        return np.ravel(space.start).astype(int).tolist(), np.ravel(space.nvec).astype(int).tolist()
    if isinstance(space, spaces.MultiBinary):
        size = int(np.prod(space.shape))
        return [0] * size, [2] * size
    if isinstance(space, spaces.Box):
        if not np.issubdtype(space.dtype, np.integer) or not space.is_bounded("both"):
            return None
        low, high = np.ravel(space.low).tolist(), np.ravel(space.high).tolist()  # Python ints: int64 would wrap
        if min(low) < INT64.min or max(high) > INT64.max:  # values an int64 index cannot hold: a growing index
            return None
        return low, [h - v + 1 for v, h in zip(low, high, strict=True)]
    if isinstance(space, (spaces.Tuple, spaces.Dict)):
        lows: list[int] = []
        sizes: list[int] = []
        for part in _parts(space):
            found = _radices(part)
            if found is None:
                return None
            lows += found[0]
            sizes += found[1]
        return lows, sizes
    return None


def _parts(space: spaces.Tuple | spaces.Dict) -> list[spaces.Space]:
    return list(space.spaces.values()) if isinstance(space, spaces.Dict) else list(space.spaces)


def _columns(space: spaces.Space, batch: Any, count: int) -> np.ndarray:
    """A batch of ``count`` observations as an int64 array (count, parts) of their scalar parts."""
    if isinstance(space, spaces.Tuple):
        return np.hstack([_columns(part, batch[i], count) for i, part in enumerate(space.spaces)])
    if isinstance(space, spaces.Dict):
        return np.hstack([_columns(part, batch[key], count) for key, part in space.spaces.items()])
    return np.asarray(batch).astype(np.int64).reshape(count, -1)


def _scalars(space: spaces.Space, observation: Any) -> list[int]:
    """One observation's scalar parts as Python ints, in order (the fast path of a single observation)."""
    if isinstance(space, spaces.Discrete):
        return [int(observation)]
    if isinstance(space, spaces.Tuple):
        return [v for part, value in zip(space.spaces, observation, strict=True) for v in _scalars(part, value)]
    if isinstance(space, spaces.Dict):
        return [v for key, part in space.spaces.items() for v in _scalars(part, observation[key])]
    return np.asarray(observation).astype(np.int64).ravel().tolist()


def _rebuild(space: spaces.Space, digits: list[int]) -> Any:
    """The observation whose scalar parts are ``digits`` (consumed from the front)."""
    if isinstance(space, spaces.Discrete):
        return digits.pop(0)
    if isinstance(space, spaces.Tuple):
        return tuple(_rebuild(part, digits) for part in space.spaces)
    if isinstance(space, spaces.Dict):
        return {key: _rebuild(part, digits) for key, part in space.spaces.items()}
    size = int(np.prod(space.shape))
    values, digits[:size] = digits[:size], []
    return np.asarray(values, dtype=space.dtype).reshape(space.shape)


def _element(space: spaces.Space, batch: Any, i: int) -> Any:
    """Observation ``i`` of a VecEnv batch."""
    if isinstance(space, spaces.Tuple):
        return tuple(_element(part, batch[j], i) for j, part in enumerate(space.spaces))
    if isinstance(space, spaces.Dict):
        return {key: _element(part, batch[key], i) for key, part in space.spaces.items()}
    return batch[i]


def _one(space: spaces.Space, observation: Any) -> Any:
    """A single observation as a VecEnv batch of one."""
    if isinstance(space, spaces.Tuple):
        return tuple(_one(part, observation[j]) for j, part in enumerate(space.spaces))
    if isinstance(space, spaces.Dict):
        return {key: _one(part, observation[key]) for key, part in space.spaces.items()}
    return [observation]


def is_single(space: spaces.Space, observation: Any) -> bool:
    """Whether ``observation`` is one observation of the space (by its structure and shape), not a batch."""
    if isinstance(space, spaces.Tuple):  # a list too: [20, 5, 0] is Blackjack's (20, 5, 0), as JSON writes it
        return (
            isinstance(observation, tuple | list)
            and len(observation) == len(space.spaces)
            and all(map(is_single, space.spaces, observation))
        )
    if isinstance(space, spaces.Dict):
        return isinstance(observation, dict) and all(is_single(p, observation[k]) for k, p in space.spaces.items())
    if isinstance(space, spaces.Text):
        return isinstance(observation, str)
    if isinstance(space, spaces.Discrete):
        return np.ndim(observation) == 0
    return np.shape(observation) == tuple(space.shape or ())


def batch_size(space: spaces.Space, batch: Any) -> int:
    """How many observations a VecEnv batch holds."""
    if isinstance(space, spaces.Tuple):
        return batch_size(space.spaces[0], batch[0])
    if isinstance(space, spaces.Dict):
        key, part = next(iter(space.spaces.items()))
        return batch_size(part, batch[key])
    return len(batch)


def _bytes(observation: Any) -> bytes:
    """The bytes that identify an observation: its parts' dtypes, shapes and contents, in order."""
    if isinstance(observation, dict):
        return b"".join(repr(key).encode() + b"=" + _bytes(value) for key, value in sorted(observation.items()))
    if isinstance(observation, (tuple, list)):
        return b"(" + b",".join(_bytes(value) for value in observation) + b")"
    if isinstance(observation, str):
        return b"s" + observation.encode("utf-8")
    array = np.ascontiguousarray(observation)
    return f"{array.dtype.str}{array.shape}".encode() + array.tobytes()


class StateIndex:
    """Observations to Q-table rows and back. Subclasses: ``DiscreteIndex``, ``RadixIndex``, ``GrowingIndex``."""

    kind: str
    exact = True  # every row stands for one known observation of the space, and rows can be turned back

    def __init__(self, space: spaces.Space, n_states: int) -> None:
        self.space = space
        self.n_states = n_states  # rows of the Q-table

    def indices(self, batch: Any, count: int) -> np.ndarray:
        """The rows of a VecEnv batch of ``count`` observations."""
        raise NotImplementedError

    def index(self, observation: Any) -> int:
        """The row of one observation."""
        return int(self.indices(_one(self.space, observation), 1)[0])

    def lookup(self, batch: Any, count: int) -> np.ndarray:
        """Like ``indices``, but an observation never seen is -1 instead of a new row (for ``predict``)."""
        return self.indices(batch, count)

    def find(self, observation: Any) -> int:
        """Like ``index`` for one observation, but one never seen is -1 instead of a new row."""
        return self.index(observation)

    def observation(self, row: int) -> Any:
        """The observation a row stands for."""
        raise NotImplementedError

    def state(self) -> dict[str, Any]:
        """Plain data to save; ``index_from_state`` rebuilds the index from it."""
        try:
            space = space_to_data(self.space)
        except RltabError:  # a space of the env's own (MiniGrid's MissionSpace): only the env can rebuild it
            space = None
        return {"kind": self.kind, "n_states": self.n_states, "space": space}


class DiscreteIndex(StateIndex):
    """``Discrete(n, start=k)``: row = observation - k."""

    kind = "discrete"

    def __init__(self, space: spaces.Discrete) -> None:
        super().__init__(space, int(space.n))
        self.start = int(space.start)

    def indices(self, batch: Any, count: int) -> np.ndarray:
        values = np.asarray(batch, dtype=np.int64).reshape(count)
        rows = values - self.start
        outside = (rows < 0) | (rows >= self.n_states)
        if outside.any():
            bad = values[outside][0].item()
            raise EnvContractError(f"observation {bad} is outside the observation space {self.space}")
        return rows

    def observation(self, row: int) -> int:
        return self.start + int(row)


class RadixIndex(StateIndex):
    """Finite structured spaces: row = mixed-radix number of the parts' offsets from their lowest value."""

    kind = "radix"

    def __init__(self, space: spaces.Space, lows: list[int], sizes: list[int]) -> None:
        super().__init__(space, int(np.prod(sizes, dtype=object)))
        self.lows = np.asarray(lows, dtype=np.int64)
        self.sizes = tuple(int(s) for s in sizes)  # the radices; also the Q-table's shape per part
        self._digits = list(zip([int(low) for low in lows], self.sizes, strict=True))
        # a Tuple of Discrete parts (Blackjack's): its parts are the digits, no flattening needed
        self._flat = isinstance(space, spaces.Tuple) and all(isinstance(p, spaces.Discrete) for p in space.spaces)

    def index(self, observation: Any) -> int:
        row = 0
        values = observation if self._flat else _scalars(self.space, observation)
        for value, (low, size) in zip(values, self._digits, strict=True):
            digit = value - low
            if not 0 <= digit < size:
                raise EnvContractError(f"observation {observation!r} is outside the observation space {self.space}")
            row = row * size + digit
        return int(row)

    def indices(self, batch: Any, count: int) -> np.ndarray:
        digits = _columns(self.space, batch, count) - self.lows
        outside = (digits < 0) | (digits >= np.asarray(self.sizes))
        if outside.any():
            raise EnvContractError(f"observation outside the observation space {self.space}")
        return np.ravel_multi_index(tuple(digits.T), self.sizes).astype(np.int64)

    def observation(self, row: int) -> Any:
        digits = np.unravel_index(int(row), self.sizes)
        return _rebuild(self.space, [int(d) + int(low) for d, low in zip(digits, self.lows, strict=True)])


class GrowingIndex(StateIndex):
    """Any observation: rows in order of first sight, keyed by a hash of the observation's bytes."""

    kind = "growing"
    exact = False

    def __init__(self, space: spaces.Space, max_states: int, keys: list[bytes] | None = None) -> None:
        super().__init__(space, int(max_states))
        self.rows: dict[bytes, int] = {key: row for row, key in enumerate(keys or [])}
        self.first_seen: dict[int, Any] = {}  # row -> observation, for the ones seen in this process

    @property
    def size(self) -> int:
        """How many distinct observations have a row."""
        return len(self.rows)

    @staticmethod
    def key(observation: Any) -> bytes:
        return hashlib.blake2b(_bytes(observation), digest_size=DIGEST_SIZE).digest()

    def _rows(self, batch: Any, count: int, grow: bool) -> np.ndarray:
        result = np.empty(count, dtype=np.int64)
        for i in range(count):
            observation = _element(self.space, batch, i)
            key = self.key(observation)
            row = self.rows.get(key)
            if row is None and grow:
                if len(self.rows) >= self.n_states:
                    raise StateCapError(
                        f"more than algo.max_states = {self.n_states} distinct observations; "
                        "raise algo.max_states or use an observation space with fewer values"
                    )
                row = self.rows[key] = len(self.rows)
                self.first_seen[row] = observation
            result[i] = -1 if row is None else row
        return result

    def indices(self, batch: Any, count: int) -> np.ndarray:
        return self._rows(batch, count, grow=True)

    def lookup(self, batch: Any, count: int) -> np.ndarray:
        return self._rows(batch, count, grow=False)

    def find(self, observation: Any) -> int:
        return self.rows.get(self.key(observation), -1)

    def observation(self, row: int) -> Any:
        if row not in self.first_seen:
            raise KeyError(f"row {row} has no observation remembered in this process")
        return self.first_seen[row]

    def state(self) -> dict[str, Any]:
        ordered = sorted(self.rows, key=self.rows.__getitem__)
        return {**super().state(), "keys": [key.hex() for key in ordered]}


def needs_index(space: spaces.Space) -> bool:
    """Whether observations must be indexed to be table rows (everything but ``Discrete(n)`` from 0)."""
    return not (isinstance(space, spaces.Discrete) and int(space.start) == 0)


def is_continuous(space: spaces.Space) -> bool:
    """Whether observations hold real numbers (a float ``Box``, also inside a ``Tuple``, ``Dict`` or
    ``Sequence``): every distinct one becomes its own row, and what is learned in one never carries over."""
    if isinstance(space, spaces.Box):
        return bool(np.issubdtype(space.dtype, np.floating))
    if isinstance(space, (spaces.Tuple, spaces.Dict)):
        return any(is_continuous(part) for part in (space.spaces.values() if isinstance(space, spaces.Dict) else space))
    if isinstance(space, spaces.Sequence):
        return is_continuous(space.feature_space)
    return False


def make_index(space: spaces.Space, max_states: int) -> StateIndex:
    """The index for an observation space: exact where its values fit in ``max_states`` rows, else growing."""
    if isinstance(space, spaces.Discrete):
        return DiscreteIndex(space)
    found = _radices(space)
    if found is not None and int(np.prod(found[1], dtype=object)) <= max_states:
        return RadixIndex(space, *found)
    return GrowingIndex(space, max_states)


def index_from_state(space: spaces.Space | None, state: dict[str, Any]) -> StateIndex:
    """Rebuild a saved index (on its saved space when ``space`` is None); a ``RltabError`` when it does not
    belong to this space."""
    if not isinstance(state, dict):
        raise RltabError("the saved state index is not a mapping")
    if space is None:
        if state.get("space") is None:
            raise RltabError(
                "the model's observation space cannot be rebuilt from the file alone: load it with its env"
            )
        space = space_from_data(state.get("space"))
    kind, n_states = state.get("kind"), int(state.get("n_states", -1))
    if kind == "growing":
        return GrowingIndex(space, n_states, [bytes.fromhex(key) for key in state.get("keys", [])])
    index = make_index(space, max(n_states, 1))
    if index.kind != kind or index.n_states != n_states or not _same_space(state.get("space"), space):
        raise RltabError(f"the saved state index ({kind}, {n_states} states) does not fit the space {space}")
    return index


def _same_space(saved: Any, space: spaces.Space) -> bool:
    """Whether a saved space (None where it could not be saved) is this one: Discrete(3, start=10)'s rows are
    not those of Discrete(3, start=5)."""
    if saved is None:
        return True
    try:
        return space_from_data(saved) == space
    except (RltabError, KeyError, TypeError, ValueError):
        return False


def space_to_data(space: spaces.Space) -> dict[str, Any]:
    """The space as plain JSON data, so a model file can hold it without a pickle (``space_from_data``)."""
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, spaces.MultiDiscrete):
        return {"type": "MultiDiscrete", "nvec": space.nvec.tolist(), "start": space.start.tolist()}
    if isinstance(space, spaces.MultiBinary):
        return {"type": "MultiBinary", "n": np.asarray(space.n).tolist()}
    if isinstance(space, spaces.Box):
        return {"type": "Box", "low": space.low.tolist(), "high": space.high.tolist(), "dtype": space.dtype.str}
    if isinstance(space, spaces.Text):
        charset = "".join(sorted(space.character_set))
        return {"type": "Text", "min_length": space.min_length, "max_length": space.max_length, "charset": charset}
    if isinstance(space, spaces.Tuple):
        return {"type": "Tuple", "spaces": [space_to_data(part) for part in space.spaces]}
    if isinstance(space, spaces.Dict):
        return {"type": "Dict", "spaces": {key: space_to_data(part) for key, part in space.spaces.items()}}
    raise RltabError(f"cannot save the observation space {space} with the model")


def space_from_data(data: Any, depth: int = 0) -> spaces.Space:
    """Rebuild a space saved by ``space_to_data``; bad data is a ``RltabError`` (it comes from a file)."""
    try:
        kind = data["type"]
        if depth > 32:
            raise ValueError("nested too deeply")
        if kind == "Discrete":
            return spaces.Discrete(int(data["n"]), start=int(data["start"]))
        if kind == "MultiDiscrete":
            return spaces.MultiDiscrete(np.asarray(data["nvec"], dtype=np.int64), start=data["start"])
        if kind == "MultiBinary":
            return spaces.MultiBinary(data["n"])
        if kind == "Box":
            dtype = np.dtype(str(data["dtype"]))
            if dtype.kind not in "iuf":
                raise ValueError(f"dtype {dtype}")
            return spaces.Box(np.asarray(data["low"], dtype), np.asarray(data["high"], dtype), dtype=dtype)
        if kind == "Text":
            charset = str(data["charset"])
            return spaces.Text(int(data["max_length"]), min_length=int(data["min_length"]), charset=charset)
        if kind == "Tuple":
            return spaces.Tuple([space_from_data(part, depth + 1) for part in data["spaces"]])
        if kind == "Dict":
            return spaces.Dict({str(k): space_from_data(part, depth + 1) for k, part in data["spaces"].items()})
        raise ValueError(f"unknown space type {kind!r}")
    except RltabError:
        raise
    except Exception as exc:  # the data is the file's: whatever fails is the file's fault
        raise RltabError(f"the saved observation space is not one rltab writes ({exc})") from None
