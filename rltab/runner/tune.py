"""``rltab tune``: an Optuna study over a config's ``tune:`` space, its storage and the run directory's outputs."""

from __future__ import annotations

import csv
import json
import shutil
import time
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import msgspec
import numpy as np

from rltab import signals
from rltab.config import Config, load_config
from rltab.errors import ConfigError, RltabError, install_hint
from rltab.rundir import create_run_dir, write_config, write_summary, write_yaml
from rltab.scaleout import abandon, open_executor, waiting_for
from rltab.tuning import (
    FAIL_REASON,
    WORKER,
    Progress,
    check_space,
    config_data,
    make_pruner,
    make_sampler,
    optimise,
    require_tune,
    rungs_of,
    score,
    with_params,
)

if TYPE_CHECKING:
    import optuna

SPACE_ATTR, OBJECTIVE_ATTR = "rltab.space", "rltab.objective"
SCHEMA_ATTEMPTS = 5  # two processes opening a fresh database race to create its tables: the loser retries


def _shown(url: str) -> str:
    from sqlalchemy.engine import make_url

    try:
        return make_url(url).render_as_string(hide_password=True)
    except Exception:
        return url


def open_storage(url: str) -> optuna.storages.RDBStorage:
    """Optuna's RDB storage at ``url``; ``postgresql://`` uses psycopg (3) where psycopg2 is not installed."""
    import optuna
    from sqlalchemy.exc import IntegrityError, ProgrammingError, SQLAlchemyError

    engine_kwargs: dict[str, Any] = {}
    if url.startswith(("postgresql://", "postgres://")):
        try:
            import psycopg2  # noqa: F401
        except ImportError:
            url = "postgresql+psycopg://" + url.split("://", 1)[1]
        engine_kwargs["connect_args"] = {"connect_timeout": 10}
    try:
        for attempt in range(SCHEMA_ATTEMPTS):
            try:
                storage = optuna.storages.RDBStorage(url, engine_kwargs=engine_kwargs)
                if url.startswith("sqlite:"):
                    _fast_sqlite(storage)
                return storage
            except (IntegrityError, ProgrammingError):  # another process is creating the tables right now
                if attempt == SCHEMA_ATTEMPTS - 1:
                    raise
                time.sleep(0.5 * (attempt + 1))
    except ImportError as exc:
        hint = f" ({install_hint('postgres')})" if url.startswith("postgres") else ""
        raise RltabError(f"--storage {_shown(url)}: missing database driver: {exc}{hint}") from None
    except (SQLAlchemyError, ValueError) as exc:
        detail = str(getattr(exc, "orig", None) or exc).strip().splitlines()
        raise RltabError(
            f"--storage {_shown(url)}: cannot open: {detail[0] if detail else type(exc).__name__}"
        ) from None


def _fast_sqlite(storage: optuna.storages.RDBStorage) -> None:
    """Write-ahead log and no fsync per commit: a third of the time per trial, the file still safe from crashes
    of the process (not of the machine's power)."""
    from sqlalchemy import event

    def pragmas(connection: Any, record: Any) -> None:
        connection.execute("PRAGMA journal_mode=WAL")
        connection.execute("PRAGMA synchronous=NORMAL")

    event.listen(storage.engine, "connect", pragmas)
    storage.engine.dispose()  # connections opened before the listener get replaced


def _json(value: Any) -> Any:
    return json.loads(json.dumps(value))


def check_study(storage: optuna.storages.RDBStorage, name: str, space: Any, objective: Any, url: str) -> bool:
    """Whether ``name`` exists in ``storage``; an error if it was made with another space or objective."""
    try:
        study_id = storage.get_study_id_from_name(name)
    except KeyError:
        return False
    attrs = storage.get_study_user_attrs(study_id)
    for attr, mine, what in ((SPACE_ATTR, space, "search space"), (OBJECTIVE_ATTR, objective, "config or seeds")):
        if attr in attrs and attrs[attr] != _json(mine):
            raise RltabError(
                f"--study-name {name}: the study in {_shown(url)} was made with another {what}; "
                "give another --study-name or the same config"
            )
    return True


def run_tune(
    config_path: str,
    overrides: list[str],
    trials: int,
    storage: str | None,
    study_name: str | None,
    jobs: int,
    n_seeds: int,
    out: str | None,
    ray: str | None,
    rerun: bool = True,
) -> bool:
    """The whole ``tune`` command; returns whether it was interrupted. ``rerun`` False (or ``logging.rerun:
    false``): no recording.rrd."""
    for flag, value in (("--trials", trials), ("--jobs", jobs), ("--seeds", n_seeds)):
        if value < 1:
            raise ConfigError(flag, "", f"got {value}; allowed: an integer >= 1")
    config = load_config(config_path, overrides)
    tune = require_tune(config, config_path)
    if config.train is None:
        raise ConfigError(config_path, "train", "missing: rltab tune needs train.episodes or train.timesteps")
    check_space(config, config_path)
    from rltab.envs.factory import make_model

    env, model = make_model(config.env, config_path)
    env.close()
    metric = tune.metric if tune.metric != "auto" else ("success" if model.has_goals else "return")
    if metric == "success" and not model.has_goals:
        raise ConfigError(config_path, "tune.metric", f"{config.env.id} has no goal states; allowed: return")
    seeds = list(range(config.train.seed, config.train.seed + n_seeds))
    budgets = rungs_of(config)
    space = {key: msgspec.to_builtins(spec) for key, spec in tune.space.items()}
    objective = {"config": config_data(config), "seeds": seeds, "metric": metric}
    name = study_name or Path(config_path).stem

    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    rdb = open_storage(storage) if storage else None
    if rdb is not None:
        check_study(rdb, name, space, objective, storage)  # type: ignore[arg-type]
    executor = open_executor(ray, jobs)  # before the run directory: Ray may be unreachable
    run_dir = None
    try:
        run_dir = create_run_dir(out, config.out_dir, f"{Path(config_path).stem}-tune")
        url = storage or f"sqlite:///{(run_dir / 'study.db').resolve()}"
        rdb = rdb or open_storage(url)
        study = optuna.create_study(
            storage=rdb, study_name=name, direction="maximize", load_if_exists=True,
            sampler=make_sampler(tune), pruner=make_pruner(tune, budgets),
        )  # fmt: skip
        check_study(rdb, name, space, objective, url)  # a process that created it at the same moment
        study.set_user_attr(SPACE_ATTR, space)
        study.set_user_attr(OBJECTIVE_ATTR, objective)
        write_config(run_dir, config.to_dict())
    except BaseException:
        executor.close()
        if run_dir is not None:
            shutil.rmtree(run_dir, ignore_errors=True)
        raise
    default = None
    try:
        earlier = len(study.get_trials(deepcopy=False))
        what = "exact success" if metric == "success" else "exact return"
        where = f"Ray ({executor.slots} CPUs)" if ray is not None else f"{jobs} at a time"
        print(f"=== tune {config.name}: {trials} trials, {where}, mean {what} over {n_seeds} seeds ===")
        print(f"Study {name!r} in {_shown(url)}" + (f" (resumed: {earlier} trials so far)" if earlier else ""))
        if budgets:
            print(f"Pruning ({tune.pruner}) at episodes {', '.join(f'{b:,}' for b in budgets[:-1])}")
        elif tune.pruner != "none":
            print("No pruning: it needs a train.episodes budget that is not itself tuned")
        signals.pause_for_test("trials")
        progress = optimise(
            study, config, seeds, metric, executor, trials, config_path, _print_trial, waiting_for("trial")
        )
        if not progress.interrupted:  # the config as given, for comparison: one more full-budget run
            future = executor.submit(score, config, seeds, executor.threads, metric, config_path)
            try:
                signals.wait([future])
                default = future.result()[0]
            except KeyboardInterrupt:
                progress.interrupted = True
                abandon(executor.stop([future]))  # Ray cancels its task; a thread here stops
    except KeyboardInterrupt:  # before optimise's own handling of Ctrl-C (or a third one): the study is kept
        progress = Progress(interrupted=True)
    finally:
        executor.close()
    record = rerun and config.logging.rerun
    _write_outputs(run_dir, study, config, config_path, metric, seeds, url, progress, default, record)
    return progress.interrupted


def _params_text(params: dict[str, Any]) -> str:
    return ", ".join(
        f"{key}={value:.4g}" if isinstance(value, float) else f"{key}={value}" for key, value in params.items()
    )


def _print_trial(trial: optuna.trial.FrozenTrial) -> None:
    state = trial.state.name.lower()
    if state == "fail":
        reason = trial.user_attrs.get(FAIL_REASON, "?")
        print(f"  trial {trial.number:3d} failed: {reason}  ({_params_text(trial.params)})")
        return
    at = f" at {trial.last_step:,} episodes" if state == "pruned" and trial.last_step is not None else ""
    value = trial.value if trial.value is not None else float("nan")
    print(f"  trial {trial.number:3d} {state}{at}: {value:.4f}  ({_params_text(trial.params)})")


def _write_outputs(
    run_dir: Path,
    study: optuna.Study,
    config: Config,
    source: str,
    metric: str,
    seeds: list[int],
    url: str,
    progress: Progress,
    default: float | None,
    record: bool,
) -> None:
    """trials.csv, summary.json, best.yaml, the plots and (``record``) the recording, for the whole study; the
    best printed."""
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    tune = require_tune(config, source)
    keys = list(tune.space)
    with open(run_dir / "trials.csv", "w", newline="", encoding="utf-8") as file:
        writer = csv.writer(file)
        writer.writerow(["number", "state", "value", "last_episode", "seconds", *keys, WORKER, FAIL_REASON])
        for t in trials:
            seconds = t.duration.total_seconds() if t.duration is not None else ""
            writer.writerow(
                [t.number, t.state.name, "" if t.value is None else t.value, t.last_step or "", seconds]
                + [t.params.get(key, "") for key in keys]
                + [t.user_attrs.get(WORKER, ""), t.user_attrs.get(FAIL_REASON, "")]
            )
    counts = {state.name.lower(): sum(t.state == state for t in trials) for state in TrialState}
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    best = max(complete, key=lambda t: t.value) if complete else None  # type: ignore[arg-type,return-value]
    told = max(len(progress.told), 1)
    summary: dict[str, Any] = {
        "command": "tune",
        "name": config.name,
        "study_name": study.study_name,
        "storage": _shown(url),
        "metric": metric,
        "seeds": seeds,
        "pruner": tune.pruner,
        "trials": counts,
        "trials_this_run": len(progress.told),
        "interrupted": progress.interrupted,
        "best_trial": best.number if best else None,
        "best_value": best.value if best else None,
        "best_params": best.params if best else None,
        "default_value": default,
        "seconds": progress.wall_seconds,
        "trials_per_second": len(progress.told) / max(progress.wall_seconds, 1e-9),
        "seconds_per_trial": progress.wall_seconds / told,
        "optuna_seconds": progress.optuna_seconds,
        "optuna_share": progress.optuna_seconds / max(progress.wall_seconds, 1e-9),
        "training_seconds": progress.job_seconds,
    }
    if best is not None:
        best_config = with_params(config_data(config), best.params, source)
        data = best_config.to_dict()
        data.pop("tune", None)
        data["name"] = f"{config.name}, tuned (trial {best.number})"
        write_yaml(run_dir / "best.yaml", data)
    plots = _plot(study, run_dir)
    if record:
        _record(run_dir / "recording.rrd", study.study_name, trials, keys)
    write_summary(run_dir, summary, "interrupted" if progress.interrupted else "complete")  # last: the run is whole
    what = "exact success" if metric == "success" else "exact return"
    share = summary["optuna_share"]
    print(f"{len(progress.told)} trials in {progress.wall_seconds:.1f} s; Optuna's share of the time {share:.1%}")
    if best is None:
        print("No trial completed yet.")
    else:
        versus = f" (the config as given: {default:.4f})" if default is not None else ""
        so_far = " so far" if progress.interrupted else ""
        print(f"Best{so_far}: trial {best.number}, mean {what} {best.value:.4f}{versus}")
        print(f"  {_params_text(best.params)}")
        if default is not None and default > best.value:
            print("The config as given did better: keep it, or search longer (--trials) or elsewhere (tune.space).")
        print(f"Train it: rltab train {run_dir / 'best.yaml'}")
    if plots:
        print(f"Plots: {', '.join(plots)}")
    print(f"Run saved to {run_dir}")


def _plot(study: optuna.Study, run_dir: Path) -> list[str]:
    """Optuna's optimisation history and parameter importances (matplotlib backend) as PNG files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from optuna.visualization import matplotlib as plots

    complete = sum(t.state.name == "COMPLETE" for t in study.get_trials(deepcopy=False))
    wanted = {"optimization_history": plots.plot_optimization_history} if complete else {}  # else an empty plot
    if complete >= 2:  # importances from a single finished trial would be noise
        wanted["param_importances"] = plots.plot_param_importances
    written = []
    for name, plot in wanted.items():
        # Optuna switches matplotlib to its ggplot style for good: keep that inside these figures.
        with warnings.catch_warnings(), matplotlib.rc_context():
            warnings.simplefilter("ignore")  # Optuna marks its matplotlib plots experimental
            try:
                axes = plot(study)
            except (ValueError, RuntimeError, ZeroDivisionError):  # e.g. nothing finished yet
                continue
            figure = np.ravel(axes)[0].figure
            figure.set_size_inches(8, 5)
            figure.savefig(run_dir / f"{name}.png", dpi=110, bbox_inches="tight")
            plt.close(figure)
        written.append(f"{name}.png")
    return written


def _record(path: Path, name: str, trials: list[optuna.trial.FrozenTrial], keys: list[str]) -> None:
    """``recording.rrd``: on the ``trial`` timeline the objective, the best so far and each numeric parameter;
    on the ``episode`` timeline each trial's reported learning curve."""
    import uuid

    import rerun as rr

    from rltab.recording import APPLICATION_ID

    rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4().hex)
    rec.save(str(path))
    try:
        rec.send_recording_name(f"tune: {name}")
        scored = [t for t in trials if t.value is not None]
        if scored:
            numbers = np.array([t.number for t in scored], dtype=np.int64)
            values = np.array([t.value for t in scored], dtype=np.float64)
            index = [rr.TimeColumn("trial", sequence=numbers)]
            rec.send_columns("tune/objective", indexes=index, columns=rr.Scalars.columns(scalars=values))
            complete = np.array([t.state.name == "COMPLETE" for t in scored])
            best = np.maximum.accumulate(np.where(complete, values, -np.inf))
            keep = np.isfinite(best)
            rec.send_columns(
                "tune/best",
                indexes=[rr.TimeColumn("trial", sequence=numbers[keep])],
                columns=rr.Scalars.columns(scalars=best[keep]),
            )
        for key in keys:
            numeric = [
                t
                for t in trials
                if isinstance(t.params.get(key), (int, float)) and not isinstance(t.params.get(key), bool)
            ]
            if numeric:
                rec.send_columns(
                    f"tune/params/{key}",
                    indexes=[rr.TimeColumn("trial", sequence=[t.number for t in numeric])],
                    columns=rr.Scalars.columns(scalars=[float(t.params[key]) for t in numeric]),
                )
        for t in trials:
            if t.intermediate_values:
                steps = sorted(t.intermediate_values)
                rec.send_columns(
                    f"tune/curves/trial_{t.number:04d}",
                    indexes=[rr.TimeColumn("episode", sequence=steps)],
                    columns=rr.Scalars.columns(scalars=[t.intermediate_values[s] for s in steps]),
                )
    finally:
        rec.flush(timeout_sec=10.0)
        rec.disconnect()
