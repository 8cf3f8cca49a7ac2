"""Static figures of studies and runs (matplotlib, Agg, no pyplot state): ``study.png``, ``curves.png`` and
``rltab plot``'s comparisons.

``study_figure`` is Sutton & Barto's parameter study (their Figure 6.3): a final metric against the first
numeric grid key, one line per value of the other keys, with 95% bands. ``curves_figure`` draws learning
curves, bands where a curve is a mean over seeds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rltab.study import METRIC_LABELS

CURVE_LABELS = {
    "exact_success": "exact success of the greedy policy",
    "exact_return": "exact return of the greedy policy",
    "train_return": "return while training (episodes since the last point)",
}
SIZE = (7.5, 4.6)  # inches; at DPI 100 a 750 × 460 PNG
DPI = 100
BAND_ALPHA = 0.18
LOG_SPAN = 100  # a numeric axis spanning more than this factor is drawn in log scale
STYLES = ("-", "--", ":", "-.")
FAMILIES = ("Blues", "Oranges", "Greens", "Purples", "Reds", "Greys", "YlOrBr", "PuRd")


@dataclass
class Series:
    """One line of a figure, with an optional band (low, high)."""

    label: str
    x: np.ndarray
    mean: np.ndarray
    low: np.ndarray | None = None
    high: np.ndarray | None = None
    color: Any = None
    group: str | None = None  # lines of one group share a panel when there are many
    shade_label: str | None = None  # the line's name within its group (the value of the shading key)
    shade_title: str | None = None  # the shading key

    @classmethod
    def of_point(cls, point: dict[str, Any], curve: str, label: str | None = None) -> Series:
        """A point of a sweep's summary.json: its learning curve ``curve`` with the 95% band over seeds."""
        stats = point["curves"][curve]
        low, high = (np.array(stats[k], dtype=float) for k in ("low", "high"))
        bands = not np.isnan(low).all()
        return cls(
            label if label is not None else _values_text(point["values"]) or point["label"],
            np.array(point["curve_episodes"]),
            np.array(stats["mean"], dtype=float),
            low if bands else None,
            high if bands else None,
        )


def _figure(
    size: tuple[float, float] = SIZE, rows: int = 1, columns: int = 1, sharey: bool = True, **margins: float
) -> tuple[Any, Any]:
    """A figure and its axes (an array when there are several), margins fixed in inches from the edges: a layout
    engine would measure every text twice and cost about as much as drawing."""
    from matplotlib.figure import Figure  # no pyplot: no global state, safe beside threads

    figure = Figure(figsize=size, dpi=DPI)
    axes = figure.subplots(rows, columns, sharey=sharey, squeeze=rows * columns == 1)
    inches = {"left": 0.75, "right": 0.2, "bottom": 0.55, "top": 0.65} | margins
    width, height = size
    figure.subplots_adjust(
        left=inches["left"] / width, right=1 - inches["right"] / width, bottom=inches["bottom"] / height,
        top=1 - inches["top"] / height, wspace=0.06 if sharey else 0.2, hspace=0.3,
    )  # fmt: skip
    return figure, axes


def _numeric(values: Sequence[Any]) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def _x_key(grid: dict[str, list[Any]]) -> str | None:
    """The first grid key whose values are all numbers: the x axis of a parameter study."""
    return next((key for key, values in grid.items() if _numeric(values)), None)


def _values_text(values: dict[str, Any]) -> str:
    return ", ".join(str(v) for v in values.values())


def _log_scale(axis: Any, values: Sequence[float], which: str = "x") -> None:
    values = np.asarray([v for v in values if v > 0], dtype=float)
    if len(values) and values.min() > 0 and values.max() / values.min() > LOG_SPAN:
        (axis.set_xscale if which == "x" else axis.set_yscale)("log")


def point_colors(points: Sequence[dict[str, Any]], grid: dict[str, list[Any]]) -> list[Any]:
    """A colour per point: one colour family per value of the non-numeric-axis keys, shaded along the first
    numeric key; a qualitative palette where there is no numeric key."""
    from matplotlib import colormaps

    x_key = _x_key(grid)
    if x_key is None:
        palette = colormaps["tab10"]
        return [palette(i % 10) for i in range(len(points))]
    hues = list(dict.fromkeys(_group(p, x_key)[:1] for p in points))  # the first other key picks the family
    groups = hues if len(hues) > 1 else list(dict.fromkeys(_group(p, x_key) for p in points))
    order = sorted(grid[x_key])
    colors = []
    for point in points:
        hue = _group(point, x_key)[: 1 if len(hues) > 1 else None]
        family = colormaps["viridis"] if len(groups) == 1 else colormaps[FAMILIES[groups.index(hue) % 8]]
        shade = order.index(point["values"][x_key]) / max(len(order) - 1, 1)
        colors.append(family(0.15 + 0.8 * shade) if len(groups) == 1 else family(0.35 + 0.6 * shade))
    return colors


def sweep_series(
    points: Sequence[dict[str, Any]], grid: dict[str, list[Any]], curve: str, prefix: str = ""
) -> list[Series]:
    """The learning curves of a sweep's points, coloured by ``point_colors``, grouped by the keys other than
    the first numeric one (whose value shades the line)."""
    x_key = _x_key(grid)
    lines = []
    for point, color in zip(points, point_colors(points, grid), strict=True):
        line = Series.of_point(point, curve, prefix + (_values_text(point["values"]) or point["label"]))
        line.color = color
        if x_key is not None and len(grid) > 1:
            line.group = prefix + _group_title(point, x_key)
            line.shade_label, line.shade_title = str(point["values"][x_key]), x_key
        lines.append(line)
    return lines


def _group_title(point: dict[str, Any], x_key: str) -> str:
    """A panel's title: ``sarsa, episodes=100`` (a name as it is, a number with its key's last part, or the
    whole key where two keys end alike, as train.episodes and eval.episodes)."""
    values = {key: value for key, value in point["values"].items() if key != x_key}
    last = [key.rsplit(".", 1)[-1] for key in values]
    shown = {key: short if last.count(short) == 1 else key for key, short in zip(values, last)}
    return ", ".join(str(v) if isinstance(v, str) else f"{shown[k]}={v}" for k, v in values.items())


def _group(point: dict[str, Any], x_key: str) -> tuple[str, ...]:
    return tuple(str(v) for k, v in point["values"].items() if k != x_key)


def study_figure(
    points: Sequence[dict[str, Any]],
    grid: dict[str, list[Any]],
    metric: str,
    path: Path,
    title: str,
    n_seeds: int,
) -> None:
    """The final ``metric`` of each point (mean and 95% band over seeds) against the first numeric grid key,
    one line per value of the other keys; a dot per point with its interval where no key is numeric."""
    x_key = _x_key(grid)
    labels = max((len(_values_text(p["values"])) for p in points), default=0) if x_key is None else 0
    figure, axis = _figure(bottom=0.55 + 0.055 * min(labels, 40))  # room for slanted category labels
    stats = [p["metrics"][metric] for p in points]
    mean = np.array([s["mean"] for s in stats], dtype=float)
    low = np.array([s["ci95"][0] for s in stats], dtype=float)
    high = np.array([s["ci95"][1] for s in stats], dtype=float)
    if x_key is None:
        x = np.arange(len(points))
        errors = np.abs(np.stack([mean - low, high - mean]))
        colors = point_colors(points, grid)
        for i in range(len(points)):
            axis.errorbar(x[i], mean[i], yerr=np.nan_to_num(errors[:, i : i + 1]), fmt="o", color=colors[i], capsize=4)
        axis.set_xticks(x, [_values_text(p["values"]) or "(no grid)" for p in points], rotation=30, ha="right")
        axis.set_xlabel(", ".join(grid) or "single configuration")
    else:
        others = [key for key in grid if key != x_key]
        groups = list(dict.fromkeys(_group(p, x_key) for p in points))
        palette = point_colors(points, grid)
        # Two other keys: the first picks the colour, the second the line style (S&B's interim and asymptotic).
        styled = len(others) == 2 and len(grid[others[1]]) <= len(STYLES)
        hues = list(dict.fromkeys(g[0] for g in groups)) if styled else []
        for group in groups:
            members = sorted((p["values"][x_key], i) for i, p in enumerate(points) if _group(p, x_key) == group)
            index = [i for _, i in members]
            x = np.array([v for v, _ in members], dtype=float)
            if styled:
                color = _tab10()(hues.index(group[0]) % 10)
                style = STYLES[[str(v) for v in grid[others[1]]].index(group[1])]
            else:
                color, style = (palette[index[-1]] if len(groups) > 1 else "tab:blue"), "-"
            label = ", ".join(group) if others else None
            axis.plot(
                x, mean[index], marker="o", linestyle=style, color=color, label=label, markersize=4, linewidth=1.8
            )
            if not np.isnan(low[index]).all():
                axis.fill_between(x, low[index], high[index], color=color, alpha=BAND_ALPHA, linewidth=0)
        _log_scale(axis, grid[x_key])
        _clip_outliers(axis, np.array([p["values"][x_key] for p in points], dtype=float), mean)
        axis.set_xlabel(x_key)
        if others:
            axis.legend(title=", ".join(others), fontsize="small", title_fontsize="small", handlelength=3.5)  # dashes
    optimum = points[0]["optimal_success_rate"] if metric == "exact_success" else points[0]["optimal_return"]
    if metric.startswith("exact") and optimum is not None:
        same = all(
            (p["optimal_success_rate"] if metric == "exact_success" else p["optimal_return"]) == optimum for p in points
        )
        if same:
            axis.axhline(optimum, color="0.4", linestyle="--", linewidth=1)
            axis.annotate(
                "best possible", (0.99, optimum), xycoords=("axes fraction", "data"), xytext=(0, -3),
                textcoords="offset points", ha="right", va="top", fontsize="small", color="0.3",
            )  # fmt: skip
    axis.set_ylabel(METRIC_LABELS[metric])
    axis.set_title(f"{title}\nmean over {n_seeds} seeds per point, 95% interval", fontsize="medium")
    axis.grid(True, alpha=0.3)
    figure.savefig(path)


def _clip_outliers(axis: Any, x: np.ndarray, mean: np.ndarray) -> None:
    """Keep the y axis on the bulk of the points (as Sutton & Barto do): a few far-off means are drawn as
    arrows at the edge, labelled with their value, instead of squashing every other line."""
    finite = np.isfinite(mean)
    if finite.sum() < 5:
        return
    q10, q90 = np.percentile(mean[finite], [10, 90])
    span = max(q90 - q10, 1e-12 + 1e-6 * abs(q90))
    low, high = q10 - span, q90 + span
    if mean[finite].min() >= low and mean[finite].max() <= high:
        return
    bottom, top = max(low, mean[finite].min()), min(high, mean[finite].max())
    pad = 0.06 * (top - bottom)
    axis.set_ylim(bottom - pad, top + pad)
    for xi, yi in zip(x[finite], mean[finite], strict=True):
        if yi < bottom or yi > top:
            edge = bottom - pad * 0.5 if yi < bottom else top + pad * 0.5
            axis.plot([xi], [edge], marker="v" if yi < bottom else "^", color="0.2", markersize=7, clip_on=False)
            axis.annotate(f"{yi:.4g}", (xi, edge), textcoords="offset points", xytext=(-6, 6 if yi < bottom else -12),
                          ha="right", fontsize="small", color="0.2")  # fmt: skip


def curves_figure(
    series: Sequence[Series],
    curve: str,
    path: Path,
    title: str,
    legend_title: str | None = None,
    ylabel: str | None = None,
) -> None:
    """Learning curves, one line per series with its band. Many series that come in groups (``Series.group``)
    get one panel per group, each with its own y axis (one diverging curve would flatten every other panel);
    otherwise one panel, with a long legend beside it."""
    groups = list(dict.fromkeys(line.group for line in series))
    panels = len(series) > 10 and 1 < len(groups) <= 6 and None not in groups
    columns = min(len(groups), 3) if panels else 1
    rows = -(-len(groups) // columns) if panels else 1
    beside = len(series) > 10 and not panels
    size = (
        SIZE[0] * (1.45 if panels and columns > 1 else 1) + (2.6 if beside else 0),
        SIZE[1] * (0.8 * rows if panels else 1) + (0.6 if rows > 1 else 0),
    )
    margins = {
        "left": 0.95 if panels else 0.8,
        "bottom": 0.7 if panels else 0.55,
        "top": (0.65 if panels else 0.5) + 0.2 * title.count("\n"),  # panels: room for their own titles
    } | ({"right": 2.8} if beside else {})
    figure, axes = _figure(size, rows, columns, sharey=not panels, **margins)
    axes = np.atleast_1d(axes).ravel()
    palette = _tab10()
    for index, axis in enumerate(axes):
        members = (
            [line for line in series if not panels or line.group == groups[index]]
            if index < len(groups) or not panels
            else []
        )
        if not members:
            axis.set_visible(False)
            continue
        for i, line in enumerate(members):
            color = line.color if line.color is not None else palette(i % 10)
            label = line.shade_label if panels and line.shade_label is not None else line.label
            axis.plot(line.x, line.mean, color=color, label=label, linewidth=1.6)
            if line.low is not None and line.high is not None:
                axis.fill_between(line.x, line.low, line.high, color=color, alpha=BAND_ALPHA, linewidth=0)
        _log_scale(axis, np.concatenate([line.x for line in members]))
        axis.grid(True, alpha=0.3)
        if panels:
            axis.set_title(str(groups[index]), fontsize="medium")
            axis.legend(title=members[0].shade_title, fontsize="x-small", title_fontsize="x-small", ncols=2)
        elif beside:
            axis.legend(title=legend_title, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="x-small",
                        title_fontsize="x-small", ncols=1 + len(series) // 31, frameon=False)  # fmt: skip
        else:
            axis.legend(title=legend_title, fontsize="small", title_fontsize="small")
    label = ylabel or CURVE_LABELS.get(curve, curve)
    if panels:
        figure.supxlabel("episode", fontsize="medium", y=0.02)
        figure.supylabel(label, fontsize="medium", x=0.015)
    else:
        axes[0].set_xlabel("episode")
        axes[0].set_ylabel(label)
    figure.suptitle(title, fontsize="medium")
    figure.savefig(path)


def _tab10() -> Any:
    from matplotlib import colormaps

    return colormaps["tab10"]
