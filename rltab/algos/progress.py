"""Callback plumbing for chunked training: which callbacks accept it, and a progress bar that follows it."""

from __future__ import annotations

from collections.abc import Iterator

from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback, ProgressBarCallback


class TabularProgressBar(ProgressBarCallback):
    """SB3's rich progress bar, advanced by the real counters so it is right at any callback granularity.

    It counts episodes when training has an episode budget, env steps otherwise.
    """

    chunk_safe = True

    def _counter(self) -> int:
        return self.model._episode_num if self.model._episode_budget else self.model.num_timesteps

    def _on_training_start(self) -> None:
        from tqdm.rich import tqdm

        model, budget = self.model, self.model._episode_budget
        total = budget - model._episode_num if budget else self.locals["total_timesteps"] - model.num_timesteps
        self.pbar = tqdm(total=total, unit=" episodes" if budget else " steps")
        self._seen = self._counter()

    def _on_step(self) -> bool:
        now = self._counter()
        if now > self._seen:
            self.pbar.update(now - self._seen)
            self._seen = now
        return True

    def _on_training_end(self) -> None:
        self._on_step()  # the steps of an episode still running: chunk-safe callbacks are called at episode ends
        super()._on_training_end()


def _flatten(callback: BaseCallback) -> Iterator[BaseCallback]:
    if isinstance(callback, CallbackList):
        for child in callback.callbacks:
            yield from _flatten(child)
    else:
        yield callback


def is_empty(callback: BaseCallback) -> bool:
    """Whether there is nothing to call: SB3's wrapper around ``callback=None``."""
    return isinstance(callback, ConvertCallback) and callback.callback is None


def is_chunk_safe(callback: BaseCallback) -> bool:
    """Whether every callback is content with being called once per chunk of episodes (``chunk_safe = True``)."""
    return all(is_empty(cb) or getattr(cb, "chunk_safe", False) for cb in _flatten(callback))
