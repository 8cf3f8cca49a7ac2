"""EpisodeHistory: per-episode statistics of a training run, as the engines produce them."""

from __future__ import annotations

import bisect

import numpy as np


class EpisodeHistory:
    """One entry per finished episode: return, length, epsilon, learning rate and mean |TD error|.

    The python engine appends episodes one at a time, the compiled engine a chunk of arrays at a time; readers get
    NumPy arrays. ``since(start)`` touches only the parts added after ``start``, so a callback that reads the new
    episodes after every chunk costs O(chunk), not O(history).
    """

    FIELDS = ("returns", "lengths", "epsilons", "learning_rates", "td_errors")

    def __init__(self) -> None:
        self._parts: list[np.ndarray] = []  # each (n, 5)
        self._starts: list[int] = []
        self._rows: list[tuple[float, float, float, float, float]] = []
        self._count = 0

    def __len__(self) -> int:
        return self._count

    def append(self, episode_return: float, length: int, epsilon: float, learning_rate: float, td: float) -> None:
        """Add one finished episode."""
        self._rows.append((episode_return, length, epsilon, learning_rate, td))
        self._count += 1

    def extend(
        self,
        returns: np.ndarray,
        lengths: np.ndarray,
        epsilons: np.ndarray,
        learning_rates: np.ndarray,
        td_errors: np.ndarray,
    ) -> None:
        """Add a chunk of finished episodes, one array per field."""
        if len(returns) == 0:
            return
        self._stack_rows()
        self._starts.append(self._count)
        self._parts.append(np.column_stack([returns, lengths, epsilons, learning_rates, td_errors]).astype(np.float64))
        self._count += len(returns)

    def _stack_rows(self) -> None:
        """Turn the episodes appended one by one into an array part (they are already counted)."""
        if self._rows:
            self._starts.append(self._count - len(self._rows))
            self._parts.append(np.array(self._rows, dtype=np.float64))
            self._rows = []

    def since(self, start: int) -> dict[str, np.ndarray]:
        """The episodes from index ``start`` on, one array per field."""
        self._stack_rows()
        first = max(0, bisect.bisect_right(self._starts, start) - 1)
        parts = self._parts[first:]
        if not parts:
            return {name: np.zeros(0) for name in self.FIELDS}
        block = parts[0] if len(parts) == 1 else np.concatenate(parts)
        block = block[start - self._starts[first] :]
        return {name: block[:, j] for j, name in enumerate(self.FIELDS)}

    returns = property(lambda self: self.since(0)["returns"], doc="Return of each episode.")
    lengths = property(lambda self: self.since(0)["lengths"], doc="Length of each episode, in steps.")
    epsilons = property(lambda self: self.since(0)["epsilons"], doc="Epsilon during each episode.")
    learning_rates = property(lambda self: self.since(0)["learning_rates"], doc="Step size during each episode.")
    td_errors = property(lambda self: self.since(0)["td_errors"], doc="Mean |TD error| of each episode.")
