"""Stable-Baselines3 integration of the Rerun recordings: a training callback and a logger output format.

``model.learn(total_timesteps, callback=RerunCallback("run.rrd"))`` records any rltab tabular algorithm: its
Q-table snapshots and greedy policy every ``every`` episodes, and per-episode curves. ``RerunOutputFormat``
forwards the scalars of ``logger.record(...)`` into a recording, on the ``step`` timeline.
"""

from __future__ import annotations

import numbers
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import KVWriter

from rltab import planning

if TYPE_CHECKING:
    from rltab.recording import RunRecorder

# Fields of ``model.episode_history`` and the curve each one feeds.
HISTORY_CURVES = (
    ("returns", "episode_return"),
    ("lengths", "episode_length"),
    ("epsilons", "epsilon"),
    ("learning_rates", "learning_rate"),
    ("td_errors", "td_error"),
)
REQUIRED_ATTRIBUTES = ("q_tables", "tabular_model", "episode_history")
EXACT_BATCH = 64  # greedy policies evaluated together


class RerunCallback(BaseCallback):
    """Record an rltab tabular algorithm's training to Rerun.

    Every ``every`` finished episodes: a snapshot of the Q-table(s) and greedy policy, the exact success of the
    greedy policy (when the model has goals and a time limit) and, with a ``baseline``, max |max_a Q − V*| over
    the states the greedy policy acts in.
    Per-episode return, length, epsilon, learning rate and TD error go to curves. Works whether ``on_step``
    comes once per env step or once per chunk of episodes (``chunk_safe``).

    :param path_or_recorder: an ``.rrd`` path (the callback then owns the recording and closes it at the end of
        training; a later ``learn`` writes ``<name>-2.rrd``, ...) or an open ``RunRecorder`` (left open).
    :param every: snapshot interval in episodes.
    :param baseline: the exact solution to compare with (value iteration), or None.
    """

    chunk_safe = True

    def __init__(
        self,
        path_or_recorder: str | Path | RunRecorder,
        every: int = 100,
        baseline: planning.Solution | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        self.every = int(every)
        self.baseline = baseline
        if isinstance(path_or_recorder, (str, Path)):
            self.path = Path(path_or_recorder)
            self.recorder: RunRecorder | None = None
            self._owns = True
        else:
            self.recorder = path_or_recorder
            self.path = Path(path_or_recorder.path)
            self._owns = False
        self._runs = 0
        self._read = 0
        self._next_snapshot = self.every
        self._last_snapshot: int | None = None
        self._pending: list[tuple[int, np.ndarray, float]] = []  # snapshots' (episode, greedy policy, distance)
        self._exact_cache: dict[bytes, float] = {}
        self._last_exact = time.monotonic()

    # ----------------------------------------------------------------------------------------------- helpers

    def _check_model(self) -> None:
        missing = [name for name in REQUIRED_ATTRIBUTES if not hasattr(self.model, name)]
        if missing:
            raise TypeError(
                f"RerunCallback needs an rltab tabular algorithm; {type(self.model).__name__} has no "
                + ", ".join(missing)
            )

    def _describe_model(self) -> dict[str, Any]:
        """The hyper-parameters shown as the recording's config when the callback opens the recording itself."""
        model = self.model
        tabular = model.tabular_model
        spec = getattr(model, "env_spec", None) or {}
        env_id = tabular.env_id if tabular is not None else spec.get("id", "an env without a model")
        description: dict[str, Any] = {
            "name": f"{type(model).__name__} on {env_id}",
            "algorithm": type(model).__name__,
            "env_id": env_id,
        }
        for key in ("gamma", "learning_rate", "exploration_initial_eps", "exploration_final_eps", "seed", "n_envs"):
            value = getattr(model, key, None)
            if isinstance(value, (numbers.Number, str)) and not isinstance(value, bool):
                description[key] = value.item() if isinstance(value, np.generic) else value
        description["snapshot_every_episodes"] = self.every
        return description

    def _open_path(self) -> Path:
        """The recording's path: the given one, then ``name-2.rrd``, ... for later ``learn`` calls."""
        self._runs += 1
        if self._runs == 1:
            return self.path
        return self.path.with_name(f"{self.path.stem}-{self._runs}{self.path.suffix}")

    def _collect(self) -> int:
        """Send the curves of the episodes finished since the last call; return the number finished so far."""
        history = self.model.episode_history
        count = len(history)
        if count < self._read:  # the history was reset
            self._read = 0
        start, self._read = self._read, count
        if count == start:
            return count
        recent = history.since(start)
        curves = {curve: recent[attribute] for attribute, curve in HISTORY_CURVES}
        self.recorder.log_curves(np.arange(start + 1, count + 1), curves)
        return count

    def _snapshot(self, episode: int) -> None:
        """Log the Q-tables at ``episode``; queue the greedy policy and distance to V* for the batched curves."""
        q_tables = self.model.q_tables  # (n_tables, S, A); the recorder copies what it keeps
        self.recorder.log_snapshot(episode, q_tables)
        mean = q_tables[0] if q_tables.shape[0] == 1 else q_tables.mean(axis=0)
        distance, policy = float("nan"), self.model.greedy_policy()
        if self.baseline is not None:  # over the states the greedy policy acts in: the others are never learned
            acted = planning.reachable(self.model.tabular_model, policy)
            distance = float(np.max(np.abs(mean.max(axis=1) - self.baseline.values)[acted]))
        self._pending.append((episode, policy, distance))
        if len(self._pending) >= EXACT_BATCH or time.monotonic() - self._last_exact >= self.recorder.flush_seconds:
            self._evaluate_pending()
        self._last_snapshot = episode

    def _evaluate_pending(self) -> None:
        """The curves of the queued snapshots: exact success of their greedy policies (in one batch), distance."""
        self._last_exact = time.monotonic()
        if not self._pending:
            return
        pending, self._pending = self._pending, []
        episodes = np.array([item[0] for item in pending])
        curves: dict[str, np.ndarray] = {}
        tabular = self.model.tabular_model
        if tabular is not None and tabular.has_goals and tabular.time_limit is not None:
            policies = np.stack([item[1] for item in pending])
            curves["exact_success"] = planning.exact_success_many(
                tabular, policies, tabular.time_limit, self._exact_cache
            )
        if self.baseline is not None:
            curves["distance_to_optimal"] = np.array([item[2] for item in pending])
        if curves:
            self.recorder.log_curves(episodes, curves)

    # ----------------------------------------------------------------------------------------------- SB3 hooks

    def _on_training_start(self) -> None:
        self._check_model()
        if self.recorder is None or (self._owns and self.recorder.closed):
            from rltab.recording import RunRecorder

            self.recorder = RunRecorder.for_train(
                self._open_path(),
                self.model.tabular_model,
                self._describe_model(),
                baseline=self.baseline,
                n_tables=self.model.q_tables.shape[0],
                shape=self.model.q_tables.shape[1:],
                index=getattr(self.model, "state_index", None),
            )
        self._read = len(self.model.episode_history)
        self._next_snapshot = (self._read // self.every + 1) * self.every
        self._last_snapshot = None
        self._pending = []
        self._last_exact = time.monotonic()

    def _on_step(self) -> bool:
        if len(self.model.episode_history) >= self._next_snapshot:
            if self.recorder is None:  # called without on_training_start
                self._on_training_start()
            count = self._collect()
            self._snapshot(count)
            self._next_snapshot = (count // self.every + 1) * self.every
        return True

    def _on_training_end(self) -> None:
        if self.recorder is None or self.recorder.closed:
            return
        try:
            count = self._collect()
            if self._last_snapshot != count:
                self._snapshot(count)
            self._evaluate_pending()
            self.recorder.flush()
        finally:
            if self._owns:
                self.recorder.close()


class RerunOutputFormat(KVWriter):
    """An SB3 logger output format that writes numeric ``logger.record`` values into a Rerun recording.

    Each key becomes an entity ``logs/<key>`` on the ``step`` timeline (SB3's timestep count). The recording is
    not closed by this writer. Exclude a key with ``logger.record(key, value, exclude="rerun")``.
    """

    name = "rerun"

    def __init__(self, recorder: RunRecorder, prefix: str = "logs") -> None:
        self.recorder = recorder
        self.prefix = prefix

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, tuple[str, ...]], step: int = 0) -> None:
        if self.recorder.closed:
            return
        scalars: dict[str, float] = {}
        for key, value in key_values.items():
            excluded = key_excluded.get(key)
            if excluded is not None and self.name in excluded:
                continue
            if isinstance(value, np.ndarray) and value.size == 1:
                value = value.item()
            if isinstance(value, (numbers.Real, np.number, np.bool_)):
                scalars[key] = float(value)
        if scalars:
            self.recorder.log_scalars(int(step), scalars, prefix=self.prefix)

    def close(self) -> None:
        """Nothing to release: the recording belongs to whoever created it."""
