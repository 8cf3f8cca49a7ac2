"""Stable-Baselines3 integration of the Rerun recordings: a training callback and a logger output format.

``model.learn(total_timesteps, callback=RerunCallback("run.rrd"))`` records any rltab tabular algorithm: its
Q-table snapshots and greedy policy every ``every`` episodes, and per-episode curves. ``RerunOutputFormat``
forwards the scalars of ``logger.record(...)`` into a recording, on the ``step`` timeline. ``PeriodicEvaluation``
is ``rltab train``'s greedy evaluation every ``eval.every`` episodes, which also feeds the recording.
"""

from __future__ import annotations

import numbers
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import KVWriter

from rltab import planning, signals
from rltab.evaluation import sample_policy, with_horizon
from rltab.model import TabularModel
from rltab.spaces import StateIndex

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
EXACT_BATCH = 256  # snapshots recorded together (their greedy policies evaluated in one batch)
BATCH_BYTES = 32 * 2**20  # ... or fewer, when their tables hold this much


class RerunCallback(BaseCallback):
    """Record an rltab tabular algorithm's training to Rerun.

    Every ``every`` finished episodes: a snapshot of the Q-table(s) and greedy policy, the exact success of the
    greedy policy (when the model has goals and a time limit) and, with a ``baseline``, max |max_a Q − V*| over
    the states the greedy policy acts in. Episode return, length, epsilon, learning rate and TD error go to
    curves as means over blocks of ``curve_every`` consecutive episodes, each point at the block's last episode
    (the last block of a run may be shorter). Works whether ``on_step`` comes once per env step or once per chunk
    of episodes (``chunk_safe``).

    :param path_or_recorder: an ``.rrd`` path (the callback then owns the recording and closes it at the end of
        training; a later ``learn`` writes ``<name>-2.rrd``, ...) or an open ``RunRecorder`` (left open).
    :param every: snapshot interval in episodes.
    :param baseline: the exact solution to compare with (value iteration), or None.
    :param curve_every: episodes per curve point; default ``every // 10`` (at least 1); 1 records every episode.
    """

    chunk_safe = True

    def __init__(
        self,
        path_or_recorder: str | Path | RunRecorder,
        every: int = 100,
        baseline: planning.Solution | None = None,
        verbose: int = 0,
        curve_every: int | None = None,
    ) -> None:
        super().__init__(verbose)
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        if curve_every is not None and curve_every < 1:
            raise ValueError(f"curve_every must be >= 1, got {curve_every}")
        self.every = int(every)
        self.curve_every = int(curve_every or max(1, self.every // 10))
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
        self._pending: list[tuple[int, np.ndarray]] = []  # snapshots (episode, Q-tables) not yet recorded
        self._curves: list[tuple[int, dict[str, np.ndarray]]] = []  # (first episode, values) not yet recorded
        self._exact_cache: dict[bytes, float] = {}
        self._acted_cache: dict[bytes, np.ndarray] = {}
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
        description["curve_every_episodes"] = self.curve_every
        return description

    def _open_path(self) -> Path:
        """The recording's path: the given one, then ``name-2.rrd``, ... for later ``learn`` calls."""
        self._runs += 1
        if self._runs == 1:
            return self.path
        return self.path.with_name(f"{self.path.stem}-{self._runs}{self.path.suffix}")

    def _hand_over(self, final: bool = False) -> int:
        """Queue the episodes finished since the last call (whole blocks of ``curve_every``; with ``final`` also
        the last partial one) and, when there are new episodes, a copy of the Q-tables. Returns the number of
        episodes finished so far."""
        history = self.model.episode_history
        count = len(history)
        if count < self._read:  # the history was reset
            self._read = 0
        start = self._read
        end = count if final else start + (count - start) // self.curve_every * self.curve_every
        recent: dict[str, np.ndarray] = {}
        if end > start:
            new = history.since(start)
            recent = {curve: new[attribute][: end - start] for attribute, curve in HISTORY_CURVES}
            self._read = end
        q_tables = self.model.q_tables.copy() if count != self._last_snapshot else None
        self._last_snapshot = count
        with signals.held():  # a Ctrl-C waits until this is queued (or recorded): nothing handed over is lost
            self._record(start, recent, count, q_tables, final)
        return count

    def _record(
        self, start: int, recent: dict[str, np.ndarray], episode: int, q_tables: np.ndarray | None, final: bool
    ) -> None:
        """Queue the new episodes and the snapshot of ``q_tables`` at ``episode``; they are recorded together every
        ``EXACT_BATCH`` snapshots (fewer for large tables), every ``flush_seconds`` and at the end (what one batch
        costs hardly depends on its size)."""
        if recent:
            if self._curves:  # a history reset starts a new run of blocks: the earlier one ends here
                first, values = self._curves[-1]
                if start != first + len(values["episode_return"]):
                    self._log_curves()
            self._curves.append((start, recent))
        if q_tables is not None:
            self._pending.append((episode, q_tables))
        queued = len(self._pending)
        full = queued >= EXACT_BATCH or (queued and queued * self._pending[0][1].nbytes >= BATCH_BYTES)
        if final or full or time.monotonic() - self._last_exact >= self.recorder.flush_seconds:
            self._evaluate_pending()

    def _log_curves(self) -> None:
        """The queued episodes' curve points: means over blocks of ``curve_every``, each at its block's last
        episode (the queued episodes are consecutive and, but for the last of a run, whole blocks)."""
        if not self._curves:
            return
        parts, self._curves = self._curves, []
        start = parts[0][0]
        values = {curve: np.concatenate([part[curve] for _, part in parts]) for curve in parts[0][1]}
        size, count = self.curve_every, len(values["episode_return"])
        ends = np.arange(start + size, start + count + 1, size)
        if count % size:
            ends = np.append(ends, start + count)
        self.recorder.log_curves(ends, {curve: _block_means(series, size) for curve, series in values.items()})

    def _evaluate_pending(self) -> None:
        """Record what is queued: the curve points, the snapshots and, for all snapshots at once, the exact success
        of their greedy policies and their distance to the optimum."""
        self._last_exact = time.monotonic()
        self._log_curves()
        if not self._pending:
            return
        pending, self._pending = self._pending, []
        episodes = np.array([item[0] for item in pending])
        tables = np.stack([item[1] for item in pending])  # (k, n_tables, S, A)
        self.recorder.log_snapshots(episodes, tables)
        mask = self.model.allowed_actions()
        policies = planning.greedy(tables.sum(axis=1), mask)  # the algorithm's greedy_policy(): greedy in the sum
        curves: dict[str, np.ndarray] = {}
        tabular = self.model.tabular_model
        if tabular is not None and tabular.has_goals and tabular.time_limit is not None:
            curves["exact_success"] = planning.exact_success_many(
                tabular, policies, tabular.time_limit, self._exact_cache
            )
        if self.baseline is not None:  # over the states the greedy policy acts in: the others are never learned
            gaps = np.abs(planning.best_values(tables.mean(axis=1), mask) - self.baseline.values)
            curves["distance_to_optimal"] = np.array(
                [gap[self._acted(policy)].max() for gap, policy in zip(gaps, policies)]
            )
        if curves:
            self.recorder.log_curves(episodes, curves)

    def _acted(self, policy: np.ndarray) -> np.ndarray:
        """The states ``policy`` acts in (``planning.reachable``), remembered: snapshots often share a policy."""
        key = policy.tobytes()
        if key not in self._acted_cache:
            self._acted_cache[key] = planning.reachable(self.model.tabular_model, policy)
        return self._acted_cache[key]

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
        self._pending, self._curves = [], []
        self._last_exact = time.monotonic()

    def _on_step(self) -> bool:
        if len(self.model.episode_history) >= self._next_snapshot:
            if self.recorder is None:  # called without on_training_start
                self._on_training_start()
            count = self._hand_over()
            self._next_snapshot = (count // self.every + 1) * self.every
        return True

    def _on_training_end(self) -> None:
        if self.recorder is None or self.recorder.closed:
            return
        try:
            self._hand_over(final=True)
            self.recorder.flush()
        finally:
            if self._owns:
                self.recorder.close()


def _block_means(values: np.ndarray, size: int) -> np.ndarray:
    """Means of consecutive blocks of ``size`` values; the last block may be shorter."""
    if size == 1:
        return values
    full = len(values) // size * size
    means = values[:full].reshape(-1, size).mean(axis=1)
    return np.append(means, values[full:].mean()) if full < len(values) else means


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


class PeriodicEvaluation(BaseCallback):
    """Every ``every`` episodes, sample the greedy policy on ``env`` and print its success (chunk-safe).

    Without a model (``model`` None) it prints the sampled success and return, observations mapped by ``index``.
    """

    chunk_safe = True

    def __init__(
        self,
        env: gym.Env,
        model: TabularModel | None,
        every: int,
        episodes: int,
        horizon: int,
        seed: int,
        recorder: Any,
        index: StateIndex | None = None,
    ) -> None:
        super().__init__()
        self.env, self.tabular, self.every, self.episodes = with_horizon(env, horizon), model, every, episodes
        self.index = index
        self.seed: int | None = seed  # the first evaluation seeds the env; later ones continue its stream
        self.recorder = recorder
        self.next_at = every
        self.width = 5  # the chapter's "Episode  1000"; wider once the counts need it
        self.curve: list[tuple[int, float, float]] = []
        self.seconds = 0.0  # spent evaluating, kept out of the training speed

    def _on_step(self) -> bool:
        started = time.perf_counter()
        while self.model._episode_num >= self.next_at:
            episode, self.next_at = self.next_at, self.next_at + self.every
            policy = self.model.greedy_policy()
            goal = None if self.tabular is None else self.tabular.goal
            success, mean_return, _ = sample_policy(self.env, policy, goal, self.episodes, self.seed, self.index)
            self.seed = None
            self.curve.append((episode, success, mean_return))
            if self.tabular is None:
                print(
                    f"  Episode {episode:{self.width}d}: success = {success:.2f}, return = {mean_return:.2f}",
                    flush=True,
                )
            elif self.tabular.has_goals:
                print(f"  Episode {episode:{self.width}d}: success = {success:.2f}", flush=True)
                if self.recorder is not None:
                    self.recorder.log_curves(np.array([episode]), {"eval_success": np.array([success])})
            else:
                print(f"  Episode {episode:{self.width}d}: return = {mean_return:.2f}", flush=True)
        self.seconds += time.perf_counter() - started
        return True
