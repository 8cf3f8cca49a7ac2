"""``rltab sweep``: a grid of configs, each trained over many seeds, judged exactly, tabulated and plotted.

The run directory gets ``config.yaml``, ``results.csv`` (one row per point and seed), ``summary.json``
(statistics per point), ``curves.csv`` (learning curves per point: mean and 95% interval over seeds),
``study.png``, ``curves.png`` and ``recording.rrd`` (``--no-plots``: none of the three; ``--no-rerun`` or
``logging.rerun: false``: no recording). Everything the user can get wrong is refused before the
run directory exists.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from rltab.config import MAX_SEEDS, SEED_LIMIT, data_key, dotted_key, read_config_data, validate
from rltab.errors import ConfigError, SaveError
from rltab.grid import merge_grids, point_configs, point_label
from rltab.rundir import (
    check_recording,
    create_run_dir,
    recording_path,
    remove_run_dir,
    saving,
    write_config,
    write_summary,
)
from rltab.scaleout import MapInterrupted, Report, chunked_map, open_executor, waiting_for
from rltab.study import (
    CI_METHOD,
    CURVES,
    METRIC_LABELS,
    METRICS,
    Job,
    MapFn,
    PointResult,
    Probe,
    describe,
    probe_point,
    run_jobs,
    threaded_map,
)

CURVE_POINTS = 20  # checkpoints per learning curve
CURVE_OF = {"exact_success": "exact_success", "exact_return": "exact_return"}  # else: return while training


def curve_metric(metric: str) -> str:
    """The learning curve that goes with a final metric."""
    return CURVE_OF.get(metric, "train_return")


def plan(
    config_path: str, overrides: list[str], grid_options: list[str], seeds: int | None, metric: str | None
) -> tuple[dict[str, Any], dict[str, list[Any]], list[Job], str]:
    """Read, expand and check a sweep without training: (resolved config, grid, jobs, primary metric)."""
    if seeds is not None and not 1 <= seeds <= MAX_SEEDS:
        raise ConfigError("--seeds", "", f"got {seeds}; allowed: an integer in [1, {MAX_SEEDS:_}]")
    data = read_config_data(config_path, overrides)
    base = validate(data, config_path)
    grid = merge_grids(base.sweep.grid, grid_options, config_path)
    for item in overrides:
        key = ".".join(dotted_key(item.partition("=")[0]))  # apply_overrides has checked it
        if key in grid:
            raise ConfigError("--set", key, f"is a grid key too; give its one value as --grid {key}=VALUE")
    if base.train is None and base.solve.sweep is not None and not grid:
        raise ConfigError(
            config_path, "train", f"missing: rltab sweep trains; solve.sweep runs with rltab solve {config_path}"
        )
    n_seeds = seeds or base.sweep.seeds
    probes: dict[str, Probe] = {}
    jobs = []
    for index, (values, config) in enumerate(point_configs(data, grid, config_path)):
        where = f" (grid point {point_label(values)})" if values else ""
        if config.train is None or config.train.episodes is None:
            raise ConfigError(config_path, "train.episodes", f"missing: rltab sweep needs an episode budget{where}")
        if config.train.timesteps is not None:
            raise ConfigError(config_path, "train.timesteps", "rltab sweep budgets by train.episodes alone; remove it")
        key = data_key([msgspec.to_builtins(config.env), config.algo.engine])
        if key not in probes:
            try:
                probes[key] = probe_point(config, config_path)
            except ConfigError as exc:
                raise ConfigError(exc.source, exc.key, exc.message + where) from None
        probe = probes[key]
        first = config.train.seed
        if first + n_seeds > SEED_LIMIT:
            last = first + n_seeds - 1
            raise ConfigError(config_path, "train.seed", f"the seeds {first}..{last} pass {SEED_LIMIT - 1}{where}")
        every = max(1, config.train.episodes // CURVE_POINTS)
        point_seeds = tuple(range(first, first + n_seeds))
        job = Job(index, values, config.to_dict(), point_seeds, probe.engine, every, config_path, masked=probe.masked)
        jobs.append(job)
    goals = all(probe.has_goals for probe in probes.values())
    if not goals and any(probe.has_goals for probe in probes.values()):
        raise ConfigError(
            config_path, "sweep.grid", "its points mix envs with goal states and envs without; sweep them apart"
        )
    primary = metric or base.sweep.metric or ("exact_success" if goals else "exact_return")
    if primary == "exact_success" and not goals:
        raise ConfigError(config_path, "sweep.metric", "exact_success needs an env with goal states; use exact_return")
    resolved = base.to_dict()
    resolved["sweep"].update(grid=grid or None, seeds=n_seeds, metric=primary)
    return resolved, grid, jobs, primary


def run_sweep(
    config_path: str,
    overrides: list[str],
    seeds: int | None = None,
    out: str | None = None,
    workers: int | None = None,
    grid_options: list[str] | None = None,
    metric: str | None = None,
    map_fn: MapFn | None = None,
    plots: bool = True,
    ray: str | None = None,
    rerun: bool = True,
) -> Path:
    """The whole ``sweep`` command; returns the run directory. ``map_fn`` runs the points (see ``run_jobs``);
    ``ray`` runs them as Ray tasks instead (``""``: Ray's default instance, else a cluster's address), with the
    same results. ``plots`` False writes no pictures at all; ``rerun`` False (or ``logging.rerun: false``) only
    no recording."""
    if workers is not None and workers < 1:
        raise ConfigError("--workers", "", f"got {workers}; allowed: an integer >= 1")
    resolved, grid, jobs, primary = plan(config_path, overrides, grid_options or [], seeds, metric)
    cores = workers or os.cpu_count() or 1
    if len(jobs) == 1:  # one point: its seeds share the cores; several points: one point per core
        jobs = [replace(jobs[0], workers=cores)]
    from rltab.engine.compiled import load_kernel
    from rltab.engine.core import BY_NAME

    kernels = dict.fromkeys((job.config["algo"]["name"], job.masked) for job in jobs if job.engine == "compiled")
    for name, masked in kernels:  # numba's load (or first compile after install) of a kernel is not training
        load_kernel(BY_NAME[name], masked)
    executor = open_executor(ray) if ray is not None else None  # before the run directory: Ray may be unreachable
    report = _progress(primary) if len(jobs) > 1 else None
    if executor is not None:
        map_fn = chunked_map(executor, _seed_chunks, _joined, report)
    run_dir = create_run_dir(out, resolved["out_dir"], f"{Path(config_path).stem}-sweep")
    try:
        write_config(run_dir, resolved)
        where = f"on Ray ({executor.slots} CPUs)" if executor is not None else f"on {cores} core(s)"
        n_seeds = len(jobs[0].seeds)
        print(f"Training {len(jobs)} point(s) × {n_seeds} seeds = {len(jobs) * n_seeds:,} runs {where}", flush=True)
        started = time.perf_counter()
        try:
            results = run_jobs(jobs, map_fn or threaded_map(1 if len(jobs) == 1 else cores, report))
            interrupted = False
        except MapInterrupted as stop:  # keep the points that finished; none finished: nothing to save
            results = _finished_points(stop, len(jobs))
            interrupted = len(results) < len(jobs)
            if not results:
                raise
        train_seconds = time.perf_counter() - started
        summary = summarize(resolved, grid, results, primary, train_seconds)
        if interrupted:
            finished = {r.index for r in results}
            summary["points_not_run"] = [point_label(job.values) for job in jobs if job.index not in finished]
        with saving(run_dir):
            write_results(run_dir / "results.csv", grid, results)
            write_curves(run_dir / "curves.csv", grid, results)
        print_table(summary, grid, shutil.get_terminal_size().columns if sys.stdout.isatty() else None)
        steps = sum(int(r.steps.sum()) for r in results)
        runs = sum(len(r.seeds) for r in results)
        print(
            f"Trained {len(results)} point(s) × {len(results[0].seeds)} seeds = {runs} runs ({steps:,} steps) in "
            f"{train_seconds:.2f} s ({steps / max(train_seconds, 1e-9) / 1e6:.1f}M steps/s)"
        )
        if plots:
            started = time.perf_counter()
            record = rerun and resolved["logging"]["rerun"]
            with saving(run_dir):
                write_pictures(run_dir, resolved, summary, record)
            summary["plot_seconds"] = time.perf_counter() - started
            print(f"{'Plots and recording' if record else 'Plots'} written in {summary['plot_seconds']:.2f} s")
        write_summary(run_dir, summary, "interrupted" if interrupted else "complete")
    except SaveError:  # the run stays, marked incomplete, as a train or solve run that could not be saved
        raise
    except BaseException:  # refused or interrupted before the summary: leave no half-written run behind
        remove_run_dir(run_dir)
        raise
    finally:
        if executor is not None:
            executor.close()
    print(f"Run saved to {run_dir}")
    return run_dir


def _abandoning(running: int) -> None:
    print(
        f"\nInterrupted again: stopping the {running} running point(s); they are not kept.", file=sys.stderr, flush=True
    )


def _finished_points(stop: MapInterrupted, total: int) -> list[PointResult]:
    """The points an interrupted sweep finished, saying what it waits for and what it keeps."""
    results = stop.finish(waiting_for("point"), _abandoning)
    for error in stop.failed:
        print(f"rltab: warning: a point failed while the sweep stopped: {error}", file=sys.stderr)
    if results:
        print(f"Interrupted: saving the {len(results)} of {total} points that finished.", file=sys.stderr, flush=True)
    return results


def _progress(primary: str) -> Report:
    """A line as each point finishes, as ``rltab train`` prints its evaluations: ``  3/60 algo.learning_rate=0.3:
    exact_success 0.7123``."""

    def report(result: PointResult, done: int, total: int) -> None:
        mean = float(np.mean(result.metrics[primary]))
        print(f"  {done:{len(str(total))}d}/{total} {point_label(result.values)}: {primary} {mean:.4g}", flush=True)

    return report


def _seed_chunks(job: Job, parts: int) -> list[Job]:
    """A point as up to ``parts`` jobs on contiguous chunks of its seeds, one thread each (one Ray task each)."""
    chunks = np.array_split(np.asarray(job.seeds), min(parts, len(job.seeds)))
    return [replace(job, seeds=tuple(int(s) for s in chunk), workers=1) for chunk in chunks]


def _joined(results: list[PointResult]) -> PointResult:
    """The chunks of one point as one result (seeds train independently: the same as one job over all seeds)."""
    first = results[0]
    return replace(
        first,
        seeds=[seed for r in results for seed in r.seeds],
        metrics={name: np.concatenate([r.metrics[name] for r in results]) for name in first.metrics},
        steps=np.concatenate([r.steps for r in results]),
        seconds=max(r.seconds for r in results),
        curves={name: np.concatenate([r.curves[name] for r in results]) for name in first.curves},
    )


def write_pictures(run_dir: Path, config: dict[str, Any], summary: dict[str, Any], record: bool = True) -> None:
    """study.png, curves.png and (``record``) recording.rrd, from the sweep's summary."""
    from rltab import plots
    from rltab.study_recording import record_study

    title, n_seeds, grid, primary = config["name"], summary["seeds_per_point"], summary["grid"], summary["metric"]
    if summary.get("points_not_run"):
        kept = len(summary["points"])
        title += f" (interrupted: {kept} of {kept + len(summary['points_not_run'])} points)"
    plots.study_figure(summary["points"], grid, primary, run_dir / "study.png", title, n_seeds)
    curve = curve_metric(primary)
    series = plots.sweep_series(summary["points"], grid, curve)
    plots.curves_figure(
        series, curve, run_dir / "curves.png", f"{title}: mean over {n_seeds} seeds, 95% interval", ", ".join(grid)
    )
    if record:
        record_study(recording_path(run_dir), config, summary, [line.color for line in series])
        check_recording(run_dir)


def _stats(samples: np.ndarray, bounds: tuple[float, float]) -> dict[str, Any]:
    stats = describe(samples, bounds=bounds)
    return {
        "mean": _float(stats["mean"]),
        "std": _float(stats["std"]),
        "median": _float(stats["median"]),
        "ci95": [_float(stats["low"]), _float(stats["high"])],
    }


def _float(value: Any) -> float | None:
    value = float(value)
    return None if np.isnan(value) else value


def summarize(
    config: dict[str, Any], grid: dict[str, list[Any]], results: list[PointResult], primary: str, seconds: float
) -> dict[str, Any]:
    """summary.json: the sweep, and per point the statistics of each metric and its learning curves."""
    steps = sum(int(r.steps.sum()) for r in results)
    points = []
    for result in results:
        curves = {}
        for name, values in result.curves.items():
            stats = describe(values, bounds=result.bounds[name])
            curves[name] = {k: [_float(v) for v in stats[k]] for k in ("mean", "low", "high")}
        points.append(
            {
                "point": result.index,
                "label": point_label(result.values),
                "values": result.values,
                "engine": result.engine,
                "seeds": result.seeds,
                "metrics": {name: _stats(values, result.bounds[name]) for name, values in result.metrics.items()},
                "optimal_success_rate": result.optimal_success,
                "optimal_return": result.optimal_return,
                "horizon": result.horizon,
                "train_seconds": result.seconds,
                "steps": int(result.steps.sum()),
                "curve_episodes": result.checkpoints.tolist(),
                "curves": curves,
            }
        )
    return {
        "command": "sweep",
        "name": config["name"],
        "env_id": config["env"]["id"],
        "algo": config["algo"]["name"],
        "grid": grid,
        "seeds_per_point": len(results[0].seeds),
        "metric": primary,
        "ci": CI_METHOD,
        "metrics": {name: METRIC_LABELS[name] for name in METRICS if name in results[0].metrics},
        "points": points,
        "train_seconds": seconds,
        "steps": steps,
        "steps_per_second": steps / max(seconds, 1e-9),
    }


def _cell(value: Any) -> Any:
    return value if isinstance(value, (int, float, str)) else json.dumps(value)


def write_results(path: Path, grid: dict[str, list[Any]], results: list[PointResult]) -> None:
    """results.csv: one row per (point, seed). ``seconds`` is the point's training time shared out by steps
    (a point's seeds train side by side)."""
    metrics = [m for m in METRICS if m in results[0].metrics]
    with path.open("w", newline="", encoding="utf-8") as file:
        writer = csv.writer(file)
        writer.writerow(["point", *grid, "seed", "engine", *metrics, "steps", "seconds"])
        for r in results:
            shares = r.steps / max(int(r.steps.sum()), 1) * r.seconds
            for i, seed in enumerate(r.seeds):
                row = [r.metrics[m][i] for m in metrics]
                values = [_cell(r.values[k]) for k in grid]
                writer.writerow([r.index, *values, seed, r.engine, *row, int(r.steps[i]), f"{shares[i]:.6f}"])


def write_curves(path: Path, grid: dict[str, list[Any]], results: list[PointResult]) -> None:
    """curves.csv: per point, curve and checkpoint, the mean over seeds and its 95% interval."""
    with path.open("w", newline="", encoding="utf-8") as file:
        writer = csv.writer(file)
        writer.writerow(["point", *grid, "curve", "episode", "mean", "ci_low", "ci_high", "std"])
        for r in results:
            values = [_cell(r.values[k]) for k in grid]
            for name in (c for c in CURVES if c in r.curves):
                stats = describe(r.curves[name], bounds=r.bounds[name])
                for j, episode in enumerate(r.checkpoints):
                    row = [stats[k][j] for k in ("mean", "low", "high", "std")]
                    writer.writerow([r.index, *values, name, int(episode), *row])


def _short(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.4g}"


def _or_lowest(mean: float | None) -> float:
    """A metric's mean for sorting, a missing one (no seed finished it) last."""
    return -np.inf if mean is None else mean


def print_table(summary: dict[str, Any], grid: dict[str, list[Any]], width: int | None = None) -> None:
    """The points as a table sorted by the primary metric (best first): mean [95% interval] per metric, the
    primary one first. ``width`` (a terminal's): the metrics after the primary one that do not fit are left out
    and named below the table (all of them are in results.csv and summary.json)."""
    primary = summary["metric"]
    metrics = [primary, *(m for m in summary["metrics"] if m != primary)]
    points = sorted(summary["points"], key=lambda p: -_or_lowest(p["metrics"][primary]["mean"]))
    header = [*grid, *metrics]
    rows = []
    for p in points:
        cells = [str(p["values"][k]) for k in grid]
        for m in metrics:
            s = p["metrics"][m]
            low, high = s["ci95"]
            cells.append(f"{_short(s['mean'])} [{_short(low)}, {_short(high)}]")
        rows.append(cells)
    if not grid:
        header, rows = ["point", *header], [["(no grid)", *row] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    shown = len(header)
    if width is not None:  # the grid's keys and the primary metric always, then what fits
        shown = len(header) - len(metrics) + 1
        while shown < len(header) and sum(widths[: shown + 1]) + 2 * shown <= width:
            shown += 1
    left_out = header[shown:]
    header, rows, widths = header[:shown], [row[:shown] for row in rows], widths[:shown]
    first = summary["points"][0]
    best = first["optimal_success_rate"] if primary == "exact_success" else first["optimal_return"]
    print(f"=== {summary['name']}: {len(points)} point(s) × {summary['seeds_per_point']} seeds ===")
    print(f"Sorted by {primary} ({summary['metrics'][primary]}); mean [95% interval over seeds]")
    if primary.startswith("exact"):
        print(f"Best possible within {first['horizon']} steps: {_short(best)}")
    for line in (header, *rows):
        print("  ".join(cell.ljust(size) for cell, size in zip(line, widths)).rstrip())
    if left_out:
        print(f"(more in results.csv and summary.json: {', '.join(left_out)})")
