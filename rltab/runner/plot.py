"""``rltab plot``: the learning curves of saved runs and sweeps on one figure (bands for sweeps).

Train runs give the greedy evaluations of their ``summary.json`` (sampled) and the return while training of
their ``progress.csv``; sweeps give every point's curves from their ``summary.json`` (exact, with the 95% band
over seeds).
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from rltab.errors import RltabError
from rltab.rundir import is_incomplete

SWEEP_CURVES = {"success": "exact_success", "return": "exact_return", "train_return": "train_return"}
TRAIN_KEYS = {"success": "success_rate", "return": "mean_return"}
LABELS = {
    "success": "success of the greedy policy",
    "return": "return of the greedy policy",
    "train_return": "return while training",
}


def read_run(path: Path) -> dict[str, Any]:
    """A run directory's summary.json; one-line refusal for anything that is not a train or sweep run."""
    summary_path = path / "summary.json"
    if not path.is_dir():
        raise RltabError(f"{path}: not a directory; give run directories of rltab train or rltab sweep")
    if is_incomplete(path):
        raise RltabError(f"{path}: an incomplete run (killed, out of disk or still running): it has no summary")
    try:
        summary = json.loads(summary_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        raise RltabError(f"{path}: not an rltab run directory (no readable summary.json)") from None
    command = summary.get("command") if isinstance(summary, dict) else None
    if command == "sweep" and "points" not in summary:
        raise RltabError(f"{path}: a sweep from an older rltab without learning curves; run it again")
    if command not in ("train", "sweep"):
        raise RltabError(f"{path}: not a run of rltab train or rltab sweep (summary.json says {command!r})")
    return summary


def _has_goals(summary: dict[str, Any]) -> bool:
    if summary["command"] == "sweep":
        return "exact_success" in summary["metrics"]
    return summary.get("success_rate") is not None or summary.get("exact_success_rate") is not None  # sampled too


def _train_series(path: Path, summary: dict[str, Any], metric: str) -> Any:
    from rltab.plots import Series

    if metric == "train_return":
        try:
            with (path / "progress.csv").open(newline="", encoding="utf-8") as file:
                rows = [r for r in csv.DictReader(file) if r.get("rollout/ep_rew_mean")]
        except OSError:
            raise RltabError(f"{path}: no progress.csv to read the return while training from") from None
        x = np.array([float(r["time/episodes"]) for r in rows])
        y = np.array([float(r["rollout/ep_rew_mean"]) for r in rows])
        return Series(f"{path.name} (last 100 episodes)", x, y)
    curve = summary.get("eval_curve") or []
    x = np.array([row["episode"] for row in curve], dtype=float)
    y = np.array([np.nan if row[TRAIN_KEYS[metric]] is None else row[TRAIN_KEYS[metric]] for row in curve])
    return Series(f"{path.name} (sampled)", x, y)


def run_plot(runs: list[str], metric: str | None, out: str | None) -> Path:
    """The whole ``plot`` command; returns the PNG written."""
    if out is not None and Path(out).suffix.lower() != ".png":
        raise RltabError(f"--out {out}: the figure is a PNG; give a FILE.png")
    if out is not None and Path(out).exists():
        raise RltabError(f"--out {out}: already exists; rltab never overwrites a file")
    summaries = [(Path(run), read_run(Path(run))) for run in runs]
    metric = metric or ("success" if all(_has_goals(s) for _, s in summaries) else "return")
    if metric == "success" and not all(_has_goals(s) for _, s in summaries):
        raise RltabError("--metric success: some of these envs have no goal states; use --metric return")
    from rltab.plots import Series, curves_figure

    series = []
    for path, summary in summaries:
        if summary["command"] == "train":
            series.append(_train_series(path, summary, metric))
            continue
        for point in summary["points"]:
            values = ", ".join(f"{k}={v}" for k, v in point["values"].items())
            series.append(
                Series.of_point(point, SWEEP_CURVES[metric], f"{path.name}: {values}" if values else path.name)
            )
    beside = Path(runs[0]).parent  # by default next to the (first) run, where its runs/ directory is
    target = _claim(Path(out) if out is not None else beside / f"plot-{time.strftime('%Y%m%d-%H%M%S')}.png", out)
    names = ", ".join(p.name for p, _ in summaries)
    kinds = {s["command"] for _, s in summaries}
    mixed = len(kinds) > 1 and metric != "train_return"
    title = names + ("\n(exact for sweeps, sampled for train runs)" if mixed else "")
    judged = {"sweep": "exact ", "train": "sampled "}.get(kinds.pop(), "") if len(kinds) == 1 else ""
    ylabel = LABELS[metric] if metric == "train_return" else judged + LABELS[metric]
    try:
        curves_figure(series, SWEEP_CURVES[metric], target, title, ylabel=ylabel)
    except BaseException:
        target.unlink(missing_ok=True)  # the empty file that claimed the name
        raise
    print(f"Plot saved to {target}")
    return target


def _claim(path: Path, out: str | None) -> Path:
    """Create the figure's file, empty, before drawing it: exclusively, so that two plots at once never write one
    file. ``--out`` must be a new file; the default name takes the next free ``-2``, ``-3``, ... suffix."""
    attempt, candidate = 2, path
    while True:
        try:
            candidate.open("xb").close()
            return candidate
        except FileExistsError:
            if out is not None:
                raise RltabError(f"--out {out}: already exists; rltab never overwrites a file") from None
            candidate, attempt = path.with_name(f"{path.stem}-{attempt}{path.suffix}"), attempt + 1
        except OSError as exc:  # no such directory, a file where a directory should be, no permission
            where = f"--out {out}" if out is not None else str(candidate)
            raise RltabError(f"{where}: cannot create the figure ({exc.strerror})") from None
