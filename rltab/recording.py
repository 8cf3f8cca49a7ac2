"""Rerun recordings of runs: ``RunRecorder`` writes everything that ends up in a run's ``recording.rrd``.

A recording holds the map (cell types), the resolved config, and either the sweeps of an exact solve or the
snapshots and curves of a training run next to the exact baseline, plus a default blueprint that lays the views
out. Every exit path closes the stream, which writes the file's footer, so ``rerun rrd verify`` passes.

Entity paths
    ``map/cells`` (segmentation image of cell types), ``map/markers`` (boxes on special cells), ``config``,
    ``summary``; solve: ``solve/values`` (per sweep, ``iteration`` timeline), ``solve/max_change``,
    ``solve/policy``, ``solve/q_values``; train: ``optimal/values``, ``optimal/policy``, ``optimal/q_values``
    (static), ``learned/q_table`` (or ``learned/q_table/a``, ``/b`` ...), ``learned/values``, ``learned/policy``
    (``episode`` timeline), ``curves/<name>``; ``logs/<key>`` (SB3 logger, ``step`` timeline).
"""

from __future__ import annotations

import math
import os
import sys
import uuid
import warnings
import weakref
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import yaml

from rltab import planning
from rltab.model import TabularModel

if TYPE_CHECKING:
    from rltab.config import Config

APPLICATION_ID = "rltab"

# Cell types of maps: class id, letters, label, colour.
CELL_CLASSES: tuple[tuple[int, str, str, tuple[int, int, int]], ...] = (
    (0, "F.", "free", (205, 222, 235)),
    (1, "S", "start", (70, 140, 240)),
    (2, "H", "hole", (45, 45, 70)),
    (3, "T", "trap", (235, 125, 40)),
    (4, "G", "goal", (60, 190, 90)),
    (5, "#", "wall", (115, 115, 115)),
)
MARKED_CELLS = "SHTG#"  # cells outlined on top of heat maps

# Screen direction (x right, y down) of each arrow character.
ARROW_DIRECTIONS = {"←": (-1.0, 0.0), "→": (1.0, 0.0), "↑": (0.0, -1.0), "↓": (0.0, 1.0)}
ARROW_LENGTH = 0.7  # in cells
OPTIMAL_COLOR = (250, 250, 250, 255)
SUBOPTIMAL_COLOR = (235, 50, 50, 255)

DENSE_SWEEPS = 200  # solve: the value heat map of every sweep up to this one, then thinner
FLUSH_TIMEOUT = 10.0  # seconds to wait for sinks when closing
SWEEP_VALUE_BUDGET = 4_000_000  # solve: at most this many logged values (frames x states) in the heat maps

CURVE_LABELS = {
    "eval_success": "greedy success (sampled)",
    "exact_success": "greedy success (exact)",
    "baseline_success": "optimal policy success (exact)",
    "episode_return": "episode return",
    "episode_length": "episode length",
    "epsilon": "epsilon",
    "learning_rate": "learning rate",
    "td_error": "mean |TD error|",
    "distance_to_optimal": "max |max Q − V*|",
}
CURVE_COLORS = {
    "eval_success": (60, 120, 230),
    "exact_success": (240, 140, 30),
    "baseline_success": (60, 180, 90),
    "epsilon": (150, 90, 200),
    "learning_rate": (40, 170, 170),
}


def greedy_of(q_tables: np.ndarray) -> np.ndarray:
    """The greedy policy of the mean of the tables (shape (n_tables, S, A) or (S, A)); ties to the lowest index."""
    q = np.asarray(q_tables)
    mean = q.mean(axis=0) if q.ndim == 3 else q
    return np.argmax(mean, axis=-1)


def sweep_stride(iteration: int) -> int:
    """Solve heat maps: every sweep up to ``DENSE_SWEEPS``, then every 10th up to 10x that, every 100th, ..."""
    stride, limit = 1, DENSE_SWEEPS
    while iteration > limit:
        stride *= 10
        limit *= 10
    return stride


def _format_value(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return str(value)
    if isinstance(value, (float, np.floating)):
        return f"{float(value):.6g}"
    if isinstance(value, (list, tuple, np.ndarray)):
        items = list(np.asarray(value).ravel()) if isinstance(value, np.ndarray) else list(value)
        if len(items) > 16:
            return f"{len(items)} values (see summary.json)"
        return "[" + ", ".join(_format_value(v) for v in items) + "]"
    return str(value).replace("|", "\\|").replace("\n", " ")


def summary_markdown(summary: Mapping[str, Any], title: str = "Summary") -> str:
    """A summary dict as a markdown table; nested mappings are flattened, lists of rows become their own tables."""
    lines = [f"# {title}", "", "| key | value |", "| --- | --- |"]
    tables: list[str] = []

    def add(prefix: str, value: Any) -> None:
        if isinstance(value, Mapping):
            for key, sub in value.items():
                add(f"{prefix}.{key}" if prefix else str(key), sub)
        elif isinstance(value, list) and value and all(isinstance(row, Mapping) for row in value):
            columns = [k for k in value[0] if not isinstance(value[0][k], (list, tuple, Mapping))]
            tables.extend(["", f"## {prefix}", "", "| " + " | ".join(columns) + " |", "|" + " --- |" * len(columns)])
            tables.extend("| " + " | ".join(_format_value(row.get(c)) for c in columns) + " |" for row in value)
        else:
            lines.append(f"| {prefix} | {_format_value(value)} |")

    add("", summary)
    return "\n".join(lines + tables) + "\n"


def config_markdown(config: Config | Mapping[str, Any] | None, title: str) -> str:
    """The resolved config as a YAML code block under a title."""
    if config is None:
        return f"# {title}\n\n(no config)\n"
    data = config.to_dict() if hasattr(config, "to_dict") else dict(config)
    text = yaml.safe_dump(data, sort_keys=False, allow_unicode=True)
    return f"# {title}\n\n```yaml\n{text}```\n"


def _shutdown(rec: rr.RecordingStream) -> None:
    """Flush and disconnect a stream: this writes the file's footer, even when a live viewer is unreachable."""
    try:
        rec.flush(timeout_sec=FLUSH_TIMEOUT)
    except Exception as exc:  # a gRPC sink that never connected: the file sink is flushed by disconnect
        warnings.warn(f"Rerun: {exc}", stacklevel=2)
    finally:
        rec.disconnect()


def _has_display() -> bool:
    """Whether a native viewer window can open (on Linux it needs X11 or Wayland)."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or os.environ.get("WAYLAND_SOCKET"))


class RunRecorder:
    """Writes one run (a solve or a training run) to a Rerun ``.rrd`` file, optionally also to a live viewer.

    Use the constructors ``for_solve`` and ``for_train``; always ``close()`` (or use it as a context manager).
    """

    def __init__(
        self,
        path: str | Path,
        kind: str,
        model: TabularModel,
        config: Config | Mapping[str, Any] | None = None,
        *,
        baseline: planning.Solution | None = None,
        n_tables: int = 1,
        spawn: bool = False,
    ) -> None:
        if kind not in ("solve", "train"):
            raise ValueError(f"kind must be 'solve' or 'train', got {kind!r}")
        self.path = Path(path)
        self.kind = kind
        self.model = model
        self.baseline = baseline
        self.n_tables = int(n_tables)
        self.recording_id = uuid.uuid4().hex
        self.closed = False
        self._series: set[str] = set()
        # Solve: buffered sweeps (heat maps are logged at the end, on one colour scale).
        self._sweep_frames: list[tuple[int, np.ndarray]] = []
        self._sweep_iterations: list[int] = []
        self._sweep_deltas: list[float] = []
        self._last_sweep: tuple[int, np.ndarray] | None = None
        self._sweeps_flushed = False
        self._baseline_success: float | None = None

        grid = model.grid_shape is not None and model.cells is not None
        self.grid = grid
        self._inert = self._inert_states(model)
        self._value_range = self._range(baseline.values) if baseline is not None else None
        self._q_range = self._range(baseline.q_values) if baseline is not None else None
        if grid:
            rows, cols = model.grid_shape  # type: ignore[misc]
            r, c = np.divmod(np.arange(model.n_states), cols)
            self._centres = np.stack([c + 0.5, r + 0.5], axis=1).astype(np.float32)
            self._directions = self._action_directions(model)

        name = ""
        if config is not None:
            name = getattr(config, "name", "") or (config.get("name", "") if isinstance(config, Mapping) else "")
        self.name = str(name or model.env_id or kind)
        solve = getattr(config, "solve", None)
        self.method = str(getattr(solve, "method", "value_iteration"))

        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=self.recording_id)
        self._finalizer = weakref.finalize(self, _shutdown, self.rec)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        blueprint = self._solve_blueprint() if kind == "solve" else self._train_blueprint()
        self._open_sinks(blueprint, spawn)
        try:
            self.rec.send_recording_name(f"{kind}: {self.name}")
            self._log_static(config)
        except BaseException:
            self.close()
            raise

    # ----------------------------------------------------------------------------------------------- constructors

    @classmethod
    def for_solve(
        cls, path: str | Path, model: TabularModel, config: Config | Mapping[str, Any] | None, spawn: bool = False
    ) -> RunRecorder:
        """A recording of an exact solve: value heat map per sweep, the max-change curve, final policy, config."""
        return cls(path, "solve", model, config, spawn=spawn)

    @classmethod
    def for_train(
        cls,
        path: str | Path,
        model: TabularModel,
        config: Config | Mapping[str, Any] | None,
        baseline: planning.Solution | None = None,
        n_tables: int = 1,
        spawn: bool = False,
    ) -> RunRecorder:
        """A recording of a training run: learned Q-tables and curves next to the exact baseline."""
        return cls(path, "train", model, config, baseline=baseline, n_tables=n_tables, spawn=spawn)

    # ----------------------------------------------------------------------------------------------- setup

    def _open_sinks(self, blueprint: rrb.Blueprint, spawn: bool) -> None:
        if spawn and not _has_display():
            warnings.warn(f"no display for a Rerun viewer; recording to {self.path} only", stacklevel=3)
        elif spawn:
            try:
                self.rec.spawn(connect=False)
                self.rec.set_sinks(rr.FileSink(str(self.path)), rr.GrpcSink(), default_blueprint=blueprint)
                return
            except Exception as exc:  # no viewer executable or it failed to start: the file still gets written
                warnings.warn(f"cannot start a Rerun viewer ({exc}); recording to {self.path} only", stacklevel=3)
        self.rec.save(str(self.path), default_blueprint=blueprint)

    @staticmethod
    def _range(values: np.ndarray) -> tuple[float, float]:
        finite = np.asarray(values, dtype=np.float64)
        finite = finite[np.isfinite(finite)]
        if finite.size == 0:
            return (0.0, 1.0)
        lo, hi = float(finite.min()), float(finite.max())
        if hi - lo < 1e-12:
            lo, hi = lo - 0.5, hi + 0.5
        return (lo, hi)

    @staticmethod
    def _inert_states(model: TabularModel) -> np.ndarray:
        """States where no decision matters: walls, and absorbing states (every transition a terminal self-loop)."""
        rows = np.repeat(np.arange(model.n_states * model.n_actions), np.diff(model.offsets)) // model.n_actions
        moving = (model.next_states != rows) | ~model.terminated
        inert = np.ones(model.n_states, dtype=bool)
        inert[rows[moving]] = False
        if model.cells is not None:
            inert |= (np.asarray(model.cells) == "#").ravel()
        return inert

    @staticmethod
    def _action_directions(model: TabularModel) -> np.ndarray | None:
        """Unit screen vector per action, or None when the actions are not moves on the grid."""
        if not model.action_arrows or any(a not in ARROW_DIRECTIONS for a in model.action_arrows):
            return None
        return np.array([ARROW_DIRECTIONS[a] for a in model.action_arrows], dtype=np.float32)

    def _log_static(self, config: Config | Mapping[str, Any] | None) -> None:
        rec = self.rec
        title = f"{'Solve' if self.kind == 'solve' else 'Train'}: {self.name}"
        rec.log("config", rr.TextDocument(config_markdown(config, title), media_type="text/markdown"), static=True)
        if self.grid:
            cells = np.asarray(self.model.cells)
            class_ids = np.zeros(cells.shape, dtype=np.uint8)
            for class_id, letters, _, _ in CELL_CLASSES:
                class_ids[np.isin(cells, list(letters))] = class_id
            rec.log(
                "map",
                rr.AnnotationContext([(cid, label, color) for cid, _, label, color in CELL_CLASSES]),
                static=True,
            )
            rec.log("map/cells", rr.SegmentationImage(class_ids), static=True)
            marked = np.flatnonzero(np.isin(cells.ravel(), list(MARKED_CELLS)))
            if marked.size:
                rec.log(
                    "map/markers",
                    rr.Boxes2D(
                        mins=self._centres[marked] - 0.5,
                        sizes=np.ones((marked.size, 2), dtype=np.float32),
                        class_ids=class_ids.ravel()[marked],
                        labels=list(cells.ravel()[marked]),
                        show_labels=False,
                        radii=0.03,
                        draw_order=20.0,
                    ),
                    static=True,
                )
        if self.kind == "train" and self.baseline is not None:
            self._log_values("optimal", self.baseline.values, self.baseline.q_values, self.baseline.policy, True)
            rec.log(
                "optimal/q_values",
                rr.Tensor(self.baseline.q_values, dim_names=("state", "action"), value_range=self._q_range),
                static=True,
            )
            model = self.model
            if model.has_goals and model.time_limit is not None:
                self._baseline_success = planning.evaluate_policy_exact(model, self.baseline.policy).success

    # ----------------------------------------------------------------------------------------------- drawing

    def _heat_map(self, values: np.ndarray, value_range: tuple[float, float] | None) -> Any:
        """A grid heat map (a depth image with a colour map) or, for non-grid models, a bar chart."""
        values = np.asarray(values, dtype=np.float64)
        if not self.grid:
            return rr.BarChart(values)
        image = values.reshape(self.model.grid_shape)
        return rr.DepthImage(image, colormap="viridis", depth_range=value_range or self._range(values))

    def _arrows(self, policy: np.ndarray, q_star: np.ndarray | None, optimal: bool) -> Any | None:
        """Arrows of a policy over the grid cells; red where the action is worse than optimal."""
        if not self.grid:
            return None
        policy = np.asarray(policy, dtype=np.int64)
        keep = np.flatnonzero(~self._inert)
        if self._directions is None:
            labels = self.model.arrows(policy[keep])
            return rr.Points2D(self._centres[keep], labels=labels, radii=0.05, draw_order=30.0)
        vectors = self._directions[policy[keep]] * ARROW_LENGTH
        colors = np.tile(np.array(OPTIMAL_COLOR, dtype=np.uint8), (keep.size, 1))
        if not optimal and q_star is not None:
            best = q_star.max(axis=1)
            chosen = q_star[np.arange(len(policy)), policy]
            worse = chosen[keep] < best[keep] - 1e-9 * np.maximum(1.0, np.abs(best[keep]))
            colors[worse] = SUBOPTIMAL_COLOR
        return rr.Arrows2D(
            origins=self._centres[keep] - vectors / 2, vectors=vectors, colors=colors, radii=0.04, draw_order=30.0
        )

    def _log_values(
        self, root: str, values: np.ndarray, q_star: np.ndarray | None, policy: np.ndarray, static: bool
    ) -> None:
        self.rec.log(f"{root}/values", self._heat_map(values, self._value_range), static=static)
        arrows = self._arrows(policy, q_star, optimal=root == "optimal")
        if arrows is not None:
            self.rec.log(f"{root}/policy", arrows, static=static)

    def _series_style(self, path: str, label: str, color: tuple[int, int, int] | None = None) -> None:
        if path not in self._series:
            self._series.add(path)
            style = rr.SeriesLines(names=label, colors=color) if color else rr.SeriesLines(names=label)
            self.rec.log(path, style, static=True)

    def _send_series(self, path: str, timeline: str, times: np.ndarray, values: np.ndarray) -> None:
        self.rec.send_columns(
            path,
            indexes=[rr.TimeColumn(timeline, sequence=np.asarray(times, dtype=np.int64))],
            columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)),
        )

    # ----------------------------------------------------------------------------------------------- solve

    def log_sweep(self, iteration: int, values: np.ndarray, delta: float) -> None:
        """Record one planning sweep; cheap: buffered, written on ``log_solution`` / ``close``."""
        iteration = int(iteration)
        self._sweep_iterations.append(iteration)
        self._sweep_deltas.append(float(delta))
        frame = np.array(values, dtype=np.float64, copy=True)
        self._last_sweep = (iteration, frame)
        if iteration % sweep_stride(iteration) == 0 or iteration == 1:
            self._sweep_frames.append((iteration, frame))
            budget = max(2, SWEEP_VALUE_BUDGET // max(1, self.model.n_states))
            if len(self._sweep_frames) > budget:  # too big for the file: keep every other frame
                self._sweep_frames = self._sweep_frames[::2]

    def _flush_sweeps(self, final: np.ndarray | None = None, final_iteration: int | None = None) -> None:
        if self._sweeps_flushed:
            return
        self._sweeps_flushed = True
        frames = list(self._sweep_frames)
        if self._last_sweep is not None and (not frames or frames[-1][0] != self._last_sweep[0]):
            frames.append(self._last_sweep)
        if final is not None:
            iteration = final_iteration if final_iteration is not None else (frames[-1][0] if frames else 0)
            frames = [f for f in frames if f[0] != iteration] + [(iteration, np.asarray(final, dtype=np.float64))]
        if frames:
            self._value_range = self._range(np.concatenate([f[1] for f in frames]))
        for iteration, values in frames:
            self.rec.set_time("iteration", sequence=iteration)
            self.rec.log("solve/values", self._heat_map(values, self._value_range))
        if self._sweep_iterations:
            method = "policy changes" if self.method == "policy_iteration" else "max |ΔV| per sweep"
            self._series_style("solve/max_change", method)
            self._send_series("solve/max_change", "iteration", self._sweep_iterations, self._sweep_deltas)

    def log_solution(self, solution: planning.Solution, summary: Mapping[str, Any]) -> None:
        """The final values heat map, the policy's arrows, Q(s, a) and the summary text."""
        self._flush_sweeps(solution.values, solution.iterations)
        self.rec.set_time("iteration", sequence=int(solution.iterations))
        arrows = self._arrows(solution.policy, solution.q_values, optimal=True)
        if arrows is not None:
            self.rec.log("solve/policy", arrows)
        self.rec.log("solve/q_values", rr.Tensor(np.asarray(solution.q_values), dim_names=("state", "action")))
        self.log_summary(summary)

    # ----------------------------------------------------------------------------------------------- train

    def _q_path(self, index: int) -> str:
        if self.n_tables == 1:
            return "learned/q_table"
        return f"learned/q_table/{chr(ord('a') + index) if index < 26 else index}"

    def log_snapshot(self, episode: int, q_tables: np.ndarray) -> None:
        """Q-table(s) as tensors, and for maps max Q of the mean table with the greedy policy's arrows."""
        q = np.asarray(q_tables, dtype=np.float64)
        if q.ndim == 2:
            q = q[None]
        rec = self.rec
        rec.set_time("episode", sequence=int(episode))
        for index in range(q.shape[0]):
            rec.log(self._q_path(index), rr.Tensor(q[index], dim_names=("state", "action"), value_range=self._q_range))
        mean = q[0] if q.shape[0] == 1 else q.mean(axis=0)
        q_star = self.baseline.q_values if self.baseline is not None else None
        self._log_values("learned", mean.max(axis=1), q_star, np.argmax(mean, axis=1), static=False)

    def log_curves(
        self, episodes: np.ndarray | Sequence[int], curves: Mapping[str, np.ndarray | Sequence[float]]
    ) -> None:
        """Curves on the ``episode`` timeline, one entity ``curves/<name>`` each; NaN entries are skipped."""
        episodes = np.asarray(episodes, dtype=np.int64).ravel()
        if episodes.size == 0:
            return
        for name, values in curves.items():
            values = np.asarray(values, dtype=np.float64).ravel()
            if values.shape != episodes.shape:
                raise ValueError(f"curve {name!r}: {values.size} values for {episodes.size} episodes")
            keep = np.isfinite(values)
            if not keep.any():
                continue
            path = f"curves/{name}"
            self._series_style(path, CURVE_LABELS.get(name, name), CURVE_COLORS.get(name))
            self._send_series(path, "episode", episodes[keep], values[keep])
        if self._baseline_success is not None and ({"eval_success", "exact_success"} & set(curves)):
            ends = np.unique(episodes[[0, -1]])
            self._series_style(
                "curves/baseline_success", CURVE_LABELS["baseline_success"], CURVE_COLORS["baseline_success"]
            )
            self._send_series("curves/baseline_success", "episode", ends, np.full(ends.size, self._baseline_success))

    def log_scalars(self, step: int, scalars: Mapping[str, float], prefix: str = "logs") -> None:
        """Scalars (e.g. the SB3 logger's) on the ``step`` timeline, one entity ``<prefix>/<key>`` each."""
        for key, value in scalars.items():
            value = float(value)
            if not math.isfinite(value):
                continue
            parts = [rr.escape_entity_path_part(p) for p in str(key).split("/") if p]
            path = "/".join([prefix, *parts])
            self._series_style(path, str(key))
            self._send_series(path, "step", np.array([int(step)]), np.array([value]))

    def log_summary(self, summary: Mapping[str, Any]) -> None:
        """The final summary as a markdown table (static: shown at every time)."""
        text = summary_markdown(summary, f"Summary: {self.name}")
        self.rec.log("summary", rr.TextDocument(text, media_type="text/markdown"), static=True)

    # ----------------------------------------------------------------------------------------------- blueprints

    def _map_view(self) -> Any:
        if self.grid:
            return rrb.Spatial2DView(name="Map", origin="/map", contents=["/map/**"])
        return rrb.TextDocumentView(name="Config", origin="/config")

    def _value_view(self, root: str, name: str) -> Any:
        contents = [f"/{root}/values", f"/{root}/policy", "/map/markers"]
        if self.grid:
            return rrb.Spatial2DView(name=name, origin="/", contents=contents)
        return rrb.BarChartView(name=name, origin=f"/{root}/values")

    def _solve_blueprint(self) -> rrb.Blueprint:
        values_name = "V per iteration, final policy" if self.grid else "V per iteration"
        main = rrb.Vertical(
            rrb.Horizontal(
                self._value_view("solve", values_name),
                rrb.TensorView(name="Q(s, a)", origin="/solve/q_values"),
                column_shares=[3, 2],
            ),
            rrb.TimeSeriesView(name="Max change per sweep", origin="/solve/max_change"),
            row_shares=[3, 2],
        )
        side = rrb.Vertical(
            rrb.Tabs(
                rrb.TextDocumentView(name="Config", origin="/config"),
                rrb.TextDocumentView(name="Summary", origin="/summary"),
            ),
            self._map_view(),
        )
        return rrb.Blueprint(
            rrb.Horizontal(main, side, column_shares=[3, 1]),
            rrb.TimePanel(timeline="iteration"),
            collapse_panels=False,
        )

    def _train_blueprint(self) -> rrb.Blueprint:
        if self.n_tables == 1:
            q_views = [rrb.TensorView(name="Q table (learned)", origin="/learned/q_table")]
        else:
            q_views = [
                rrb.TensorView(name=f"Q table {self._q_path(i).rsplit('/', 1)[-1]}", origin=f"/{self._q_path(i)}")
                for i in range(self.n_tables)
            ]
        q_views.append(rrb.TensorView(name="Q* (optimal)", origin="/optimal/q_values"))
        learned = "Learned: max Q, greedy policy" if self.grid else "Learned: max Q"
        optimal = "Optimal: V*, policy" if self.grid else "Optimal: V*"

        def series(name: str, *curves: str) -> rrb.TimeSeriesView:
            return rrb.TimeSeriesView(name=name, origin="/curves", contents=[f"/curves/{c}" for c in curves])

        curves = rrb.Grid(
            series("Success rate", "eval_success", "exact_success", "baseline_success"),
            series("Episode return", "episode_return"),
            series("Episode length", "episode_length"),
            series("Exploration and learning rate", "epsilon", "learning_rate"),
            series("TD error", "td_error"),
            series("Distance to V*", "distance_to_optimal"),
        )
        main = rrb.Vertical(
            rrb.Horizontal(
                self._value_view("learned", learned),
                self._value_view("optimal", optimal),
                rrb.Tabs(*q_views),
            ),
            curves,
            row_shares=[1, 1],
        )
        side = rrb.Vertical(
            rrb.Tabs(
                rrb.TextDocumentView(name="Config", origin="/config"),
                rrb.TextDocumentView(name="Summary", origin="/summary"),
            ),
            rrb.Tabs(self._map_view(), rrb.TimeSeriesView(name="SB3 logger (step timeline)", origin="/logs")),
        )
        return rrb.Blueprint(
            rrb.Horizontal(main, side, column_shares=[4, 1]),
            rrb.TimePanel(timeline="episode"),
            collapse_panels=False,
        )

    # ----------------------------------------------------------------------------------------------- closing

    def close(self) -> None:
        """Write what is buffered and close the stream (writes the footer). Safe to call more than once."""
        if self.closed:
            return
        self.closed = True
        try:
            if self.kind == "solve":
                self._flush_sweeps()
        finally:
            self._finalizer()

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"RunRecorder({self.kind!r}, {str(self.path)!r}, closed={self.closed})"
