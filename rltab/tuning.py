"""Hyper-parameter search on Optuna: the search space of a ``tune:`` section, trials judged exactly, pruning.

A trial trains its config on the same seeds in the compiled engine and scores the mean exact success (or exact
return) of the greedy policies: no sampling noise, so two trials compare reliably, even early in training.

Pruning runs a trial in rungs: ``rungs`` budgets growing by ``reduction_factor`` up to ``train.episodes``
(e.g. E/27, E/9, E/3, E). Each rung trains from scratch with the shorter budget, which gives exactly the greedy
policy the full run has at that episode (decay schedules are per episode; a linear schedule is stretched to
match), so the reported values are points of the trial's exact learning curve. Rerunning from scratch costs at
most 1/(factor-1) of a full run extra per surviving trial; a pruned trial stops at its rung. Successive halving
fits these geometric rungs; the median rule is offered too.

The driver alone talks to the study (ask, report, tell); jobs are pure training runs on an executor (threads
here or Ray tasks), so any storage works with any executor and a cluster's workers never touch the database.
"""

from __future__ import annotations

import copy
import os
import signal
import socket
import threading
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import msgspec

from rltab import signals
from rltab.config import SECTION_ALIASES, Config, ParamSpec, TuneConfig, integer_key, validate
from rltab.errors import ConfigError
from rltab.scaleout import Executor, abandon

if TYPE_CHECKING:
    import optuna

FAIL_REASON = "fail_reason"  # trial user attribute: why a trial failed
WORKER = "worker"  # trial user attribute: the host and process that ran it (studies can span machines)


def config_data(config: Config) -> dict[str, Any]:
    """The config as a plain mapping without its ``tune`` section: what trials and ``best.yaml`` start from."""
    data = config.to_dict()
    data.pop("tune", None)
    return data


def with_params(data: dict[str, Any], params: dict[str, Any], source: str) -> Config:
    """``data`` with each dotted key of ``params`` set, validated."""
    data = copy.deepcopy(data)
    for key, value in params.items():
        parts = key.split(".")
        parts[0] = SECTION_ALIASES.get(parts[0], parts[0])
        node = data
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                node[part] = {}
            node = node[part]
        node[parts[-1]] = value
    return validate(data, source)


def _is_int(key: str, spec: ParamSpec) -> bool:
    """Integer range: the schema field is an integer, or (free-form env.kwargs) both bounds are."""
    integer = integer_key(key)
    if integer is not None:
        return integer
    return isinstance(spec.low, int) and isinstance(spec.high, int)


def check_space(config: Config, source: str) -> None:
    """Every bound and choice of the space must be a value the config accepts on its own: else one line now,
    not a study of failed trials."""
    tune = require_tune(config, source)
    data = config_data(config)
    if "train.seed" in tune.space:
        raise ConfigError(
            source, "tune.space.train.seed", "every trial trains on the same seeds (--seeds from train.seed)"
        )
    for key, spec in tune.space.items():
        values = spec.choices if spec.choices is not None else [spec.low, spec.high]
        for value in values:
            if _is_int(key, spec) and spec.choices is None and not isinstance(value, int):
                raise ConfigError(source, f"tune.space.{key}", f"got {value!r}; {key} takes an integer")
            try:
                with_params(data, {key: value}, source)
            except ConfigError as exc:
                raise ConfigError(source, f"tune.space.{key}", f"{value!r} is not allowed: {exc.message}") from None


def require_tune(config: Config, source: str) -> TuneConfig:
    if config.tune is None:
        raise ConfigError(source, "tune", "missing: rltab tune needs a tune section with a search space")
    return config.tune


def suggest(trial: optuna.Trial, space: dict[str, ParamSpec]) -> dict[str, Any]:
    """One value per key of the space, sampled by the study's sampler."""
    params: dict[str, Any] = {}
    for key, spec in space.items():
        if spec.choices is not None:
            params[key] = trial.suggest_categorical(key, spec.choices)
        elif _is_int(key, spec):
            params[key] = trial.suggest_int(key, int(spec.low), int(spec.high), log=spec.log)  # type: ignore[arg-type]
        else:
            params[key] = trial.suggest_float(key, float(spec.low), float(spec.high), log=spec.log)  # type: ignore[arg-type]
    return params


def rung_budgets(episodes: int, rungs: int, factor: int) -> list[int]:
    """Episode budgets of the rungs: ``episodes / factor**k`` for k = rungs-1 .. 0, at least one episode each."""
    budgets = sorted({max(1, episodes // factor**k) for k in range(rungs)})
    budgets[-1] = episodes
    return budgets


def rungs_of(config: Config) -> list[int]:
    """The episode budgets at which a trial of ``config`` reports to the pruner; ``[]`` where trials run whole:
    no pruner, a step budget alone, or a training budget that is itself being tuned."""
    tune, train = config.tune, config.train
    if tune is None or train is None or tune.pruner == "none" or train.episodes is None:
        return []
    if any(key.startswith("train.") for key in tune.space):
        return []
    budgets = rung_budgets(train.episodes, tune.rungs, tune.reduction_factor)
    return budgets if len(budgets) > 1 else []


def at_episodes(config: Config, episodes: int) -> Config:
    """``config`` trained for ``episodes`` only, on the full run's exploration schedule (so its greedy policy is
    the one the full run has after ``episodes`` episodes)."""
    assert config.train is not None and config.train.episodes is not None
    exploration = config.algo.exploration
    if exploration.fraction is not None:  # linear over a fraction of the run: stretch it (may exceed 1 here)
        stretched = exploration.fraction * config.train.episodes / episodes
        exploration = msgspec.structs.replace(exploration, fraction=stretched)
    algo = msgspec.structs.replace(config.algo, exploration=exploration)
    train = msgspec.structs.replace(config.train, episodes=episodes)
    return msgspec.structs.replace(config, algo=algo, train=train)


def score(config: Config, seeds: list[int], threads: int, metric: str, source: str) -> tuple[float, float]:
    """A job: train ``config`` on ``seeds``; (mean exact success or return, seconds of the job)."""
    from rltab.engine.many import train_many

    begin = time.perf_counter()
    result = train_many(config, seeds, threads, source)
    values = result.exact_success if metric == "success" else result.exact_return
    return float(values.mean()), time.perf_counter() - begin


def make_sampler(tune: TuneConfig) -> optuna.samplers.BaseSampler:
    import optuna

    return optuna.samplers.TPESampler(seed=tune.seed, constant_liar=True)


def make_pruner(tune: TuneConfig, budgets: list[int]) -> optuna.pruners.BasePruner:
    import optuna

    if not budgets:
        return optuna.pruners.NopPruner()
    if tune.pruner == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=tune.reduction_factor, n_warmup_steps=0)
    return optuna.pruners.SuccessiveHalvingPruner(
        min_resource=budgets[0], reduction_factor=tune.reduction_factor, min_early_stopping_rate=0
    )


def failure(exc: BaseException) -> str:
    """One line saying why a job failed (a Ray task's error is reported by its cause)."""
    cause = getattr(exc, "cause", None) or exc
    text = str(cause).strip()
    return text.splitlines()[0] if text else type(cause).__name__


@dataclass
class Progress:
    """What one ``optimise`` call did, for the summary and the overhead figure."""

    told: list[int] = field(default_factory=list)  # trial numbers finished here, in order
    wall_seconds: float = 0.0
    job_seconds: float = 0.0  # inside training jobs, summed over jobs
    optuna_seconds: float = 0.0  # in ask, suggest, report, should_prune and tell
    interrupted: bool = False


@dataclass
class _Running:
    trial: optuna.Trial
    config: Config
    rung: int = 0


class _StopOnSignal:
    """The first Ctrl-C asks the loop to stop after the running trials; the second one to give up on them. The loop
    looks at both between its steps, so no trial is left half told; later ones change nothing (SIGTERM still
    stops the command)."""

    def __init__(self) -> None:
        self.requested = threading.Event()
        self.aborted = threading.Event()
        self.told = False  # whether ``on_stop`` heard of the request
        self._previous: Any = None

    def __enter__(self) -> _StopOnSignal:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum: int, frame: object) -> None:
        (self.aborted if self.requested.is_set() else self.requested).set()

    def __exit__(self, *exc_info: object) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def optimise(
    study: optuna.Study,
    config: Config,
    seeds: list[int],
    metric: str,
    executor: Executor,
    n_trials: int,
    source: str,
    on_trial: Callable[[optuna.trial.FrozenTrial], None] = lambda trial: None,
    on_stop: Callable[[int], None] = lambda running: None,
) -> Progress:
    """Run ``n_trials`` trials of ``study`` on ``executor``, ``executor.slots`` at a time (ask-and-tell).
    ``on_trial`` hears of each trial as it is told; ``on_stop`` of a first Ctrl-C, with how many trials run on."""
    from optuna.trial import TrialState

    tune = require_tune(config, source)
    data = config_data(config)
    budgets: list[int | None] = [*rungs_of(config)] or [None]  # None: the trial's own budget, in one job
    progress = Progress()
    running: dict[Future[tuple[float, float]], _Running] = {}
    asked = 0
    worker = f"{socket.gethostname()}:{os.getpid()}"
    begin = time.perf_counter()

    def timed(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            progress.optuna_seconds += time.perf_counter() - start

    def finish(run: _Running, state: TrialState, value: float | None = None, reason: str | None = None) -> None:
        if reason is not None:
            timed(run.trial.set_user_attr, FAIL_REASON, reason)
        frozen = timed(study.tell, run.trial, value, state=state)
        progress.told.append(frozen.number)
        on_trial(frozen)

    def submit(run: _Running) -> None:
        last = run.rung == len(budgets) - 1
        rung_config = run.config if last else at_episodes(run.config, budgets[run.rung])  # type: ignore[arg-type]
        running[executor.submit(score, rung_config, seeds, executor.threads, metric, source)] = run

    with _StopOnSignal() as stop:
        while True:
            while not stop.requested.is_set() and asked < n_trials and len(running) < executor.slots:
                asked += 1
                trial = timed(study.ask)
                timed(trial.set_user_attr, WORKER, worker)
                params = timed(suggest, trial, tune.space)
                try:
                    trial_config = with_params(data, params, source)
                except ConfigError as exc:  # a combination the schema refuses (each value alone passed)
                    finish(_Running(trial, config), TrialState.FAIL, reason=f"{exc.key}: {exc.message}")
                    continue
                submit(_Running(trial, trial_config))
            if not running:
                break
            done, _ = signals.wait(list(running), timeout=0.2, return_when=FIRST_COMPLETED)
            if stop.requested.is_set() and not stop.told:
                stop.told = True
                on_stop(len(running) - len(done))
            for future in done:
                run = running.pop(future)
                try:
                    value, seconds = future.result()
                except Exception as exc:  # e.g. an env refusing a sampled value: this trial fails, not the study
                    finish(run, TrialState.FAIL, reason=failure(exc))
                    continue
                progress.job_seconds += seconds
                if budgets[run.rung] is not None:
                    timed(run.trial.report, value, budgets[run.rung])
                if run.rung == len(budgets) - 1:
                    finish(run, TrialState.COMPLETE, value)
                    continue
                if timed(run.trial.should_prune):
                    finish(run, TrialState.PRUNED)  # Optuna keeps the last reported value
                    continue
                run.rung += 1
                submit(run)
            if stop.aborted.is_set():  # the second Ctrl-C: give up on the running trials, keep the finished ones
                abandon(executor.stop(list(running)))  # Ray cancels its tasks; threads here stop at their next chunk
                for run in running.values():
                    finish(run, TrialState.FAIL, reason="interrupted")
                running.clear()
        progress.interrupted = stop.requested.is_set()
    progress.wall_seconds = time.perf_counter() - begin
    return progress
