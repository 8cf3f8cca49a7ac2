"""Rerun recordings of runs: ``RunRecorder`` writes everything that ends up in a run's ``recording.rrd``.

A recording holds the map (cell types), the resolved config, and either the sweeps of an exact solve or the
snapshots and curves of a training run next to the exact baseline, plus a default blueprint that lays the views
out. Per-snapshot data and curves are buffered and sent in columns (one ``send_columns`` per entity and flush, at
most every ``flush_seconds``), so recording costs little next to training. The SDK is called on the caller's
thread: its calls are Python until the Arrow data is built, so a second Python thread only waits for the GIL
while training runs, and every GIL hand-over between the two CPUs slows both. Every exit path closes the stream,
which writes the file's footer.

Entity paths
    ``map`` (annotation context: the legend of cell types), ``map/cells`` (cell types), ``map/markers`` (outlines
    of special cells), ``map/terminal`` (discs over cells where episodes end), ``map/legend`` and
    ``map/legend/names`` (swatches), ``config``, ``summary``; solve (``iteration`` timeline): ``solve/values``,
    ``solve/max_change`` and ``solve/log10_max_change``, ``solve/policy``, ``solve/q_values``; train:
    ``optimal/values``, ``optimal/policy``, ``optimal/q_values`` (static) and, on the ``episode`` timeline,
    ``learned/q_table`` (``learned/q_table/a``, ``/b`` for Double Q), ``learned/values``, ``learned/policy``,
    ``curves/<name>``; SB3 logger values: ``logs/<key>`` (``step``). Each heat map ``<root>/values`` has its colour
    scale ``<root>/scale`` with ``<root>/scale_ticks``, and on small maps its values as ``<root>/value_labels``.
    An env without a model records no map and no baseline; where its observation is a ``Tuple`` of two or three
    parts, ``learned/max_q`` (two parts) or ``learned/max_q/<value of the third part>`` are heat maps of max Q
    over the first two parts (Blackjack: player sum x dealer's card, one per usable-ace value).
"""

from __future__ import annotations

import atexit
import math
import threading
import time
import uuid
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
import yaml

from rltab import planning, signals
from rltab.blueprint import (
    COLORMAP,
    TEXT_STYLE,
    cell_annotations,
    cell_class_ids,
    colour_scale,
    heat_map_bounds,
    legend,
    time_panel,
    time_series,
)
from rltab.model import TabularModel
from rltab.spaces import RadixIndex, StateIndex

if TYPE_CHECKING:
    from rltab.config import Config

APPLICATION_ID = "rltab"

MARKED_CELLS = "SHTG#"  # cells outlined on top of heat maps

# Screen direction (x right, y down) of each arrow character.
ARROW_DIRECTIONS = {"←": (-1.0, 0.0), "→": (1.0, 0.0), "↑": (0.0, -1.0), "↓": (0.0, 1.0)}
ARROW_LENGTH = 0.7  # in cells
ARROW_RADIUS = 0.04
OPTIMAL_COLOR = (250, 250, 250, 255)
SUBOPTIMAL_COLOR = (235, 50, 50, 255)
VALUE_LABEL_CELLS = 36  # maps up to this many cells show their values as labels
LABEL_OFFSET = 0.3  # value labels sit this far below the cell centre (in cells), clear of the arrow

DENSE_SWEEPS = 200  # solve: the value heat map of every sweep up to this one, then thinner
SWEEP_VALUE_BUDGET = 4_000_000  # solve: at most this many logged values (frames x states) in the heat maps
FLUSH_SECONDS = 2.0  # train: send buffered snapshots and curves at least this often (0.5 s with a live viewer)
FLUSH_BYTES = 32 * 2**20  # ... or when this much is buffered
FLUSH_SNAPSHOTS = 256  # ... or this many snapshots
FLUSH_TIMEOUT = 10.0  # seconds to wait for the sinks when closing
DISCONNECT_TIMEOUT = 5.0  # ... and then for Rerun to close them (it never returns once a file sink failed to write)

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


def _part_maps(index: StateIndex | None) -> tuple[int, int, list[int]] | None:
    """For a ``Tuple`` of two or three parts indexed by mixed radix: the heat maps' rows, columns and the values
    of the third part (empty for two parts); None for any other observation."""
    if not isinstance(index, RadixIndex) or len(index.sizes) not in (2, 3):
        return None
    if len(getattr(index.space, "spaces", ())) != len(index.sizes):
        return None
    thirds = [] if len(index.sizes) == 2 else [int(index.lows[2]) + i for i in range(index.sizes[2])]
    return index.sizes[0], index.sizes[1], thirds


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


def config_markdown(config: Config | Mapping[str, Any] | None, title: str, kind: str = "train") -> str:
    """The resolved config as a YAML code block under a title: what the command used, with the discount of the
    exact solution filled in (a solve shows only its name, env and solve sections)."""
    if config is None:
        return f"# {title}\n\n(no config)\n"
    data = config.to_dict() if hasattr(config, "to_dict") else dict(config)
    gamma = getattr(config, "baseline_gamma", None)
    if gamma is not None and isinstance(data.get("solve"), dict):
        data["solve"] = {**data["solve"], "gamma": gamma}
    if kind == "solve":
        data = {key: data[key] for key in ("name", "env", "solve") if key in data}
    text = yaml.safe_dump(data, sort_keys=False, allow_unicode=True)
    return f"# {title}\n\n```yaml\n{text}```\n"


class _ArrowBatch:
    """A ready-made Arrow array posing as a component batch (for ``rr.ComponentColumn``)."""

    def __init__(self, array: pa.Array) -> None:
        self.array = array

    def as_arrow_array(self) -> pa.Array:
        return self.array


def _list_array(values: pa.Array, size: int, count: int, list_type: pa.DataType) -> pa.Array:
    offsets = pa.array(np.arange(count + 1, dtype=np.int32) * size)
    return pa.ListArray.from_arrays(offsets, values).cast(list_type)


def tensor_column(
    archetype: Any, component: str, arrays: np.ndarray, names: Sequence[str] | None
) -> rr.ComponentColumn:
    """A column of ``len(arrays)`` float64 tensors for one ``TensorData`` component (``Tensor:data``, ...).

    The Python SDK converts only one tensor per batch (about 0.2 ms each); this builds the Arrow array of all
    of them at once, with the exact type of the SDK's own single-tensor batch ``archetype``.
    """
    template = next(b for b in archetype.as_component_batches() if b.component_descriptor().component == component)
    struct_type = template.as_arrow_array().type
    fields = {struct_type.field(i).name: struct_type.field(i) for i in range(struct_type.num_fields)}
    arrays = np.ascontiguousarray(arrays, dtype=np.float64)
    count, shape = arrays.shape[0], arrays.shape[1:]
    ndim, size = len(shape), math.prod(shape)
    shapes = _list_array(
        pa.array(np.tile(np.asarray(shape, dtype=np.uint64), count)), ndim, count, fields["shape"].type
    )
    if names is None:
        dim_names = pa.nulls(count, fields["names"].type)
    else:
        dim_names = _list_array(pa.array(list(names) * count, pa.string()), ndim, count, fields["names"].type)
    union_type = fields["buffer"].type
    children = [pa.nulls(0, union_type.field(i).type) for i in range(union_type.num_fields)]
    f64 = next(i for i in range(union_type.num_fields) if union_type.field(i).name == "F64")
    children[f64] = _list_array(pa.array(arrays.reshape(-1)), size, count, union_type.field(f64).type)
    type_ids = pa.array(np.full(count, union_type.type_codes[f64], dtype=np.int8))
    value_offsets = pa.array(np.arange(count, dtype=np.int32))
    buffer = pa.Array.from_buffers(
        type=union_type,
        length=count,
        buffers=[None, type_ids.buffers()[1], value_offsets.buffers()[1]],
        children=children,
    )
    struct = pa.StructArray.from_arrays([shapes, dim_names, buffer], fields=list(fields.values())).cast(struct_type)
    return rr.ComponentColumn(template.component_descriptor(), _ArrowBatch(struct))


def scalar_column(values: np.ndarray) -> rr.ComponentColumn:
    """A column of one ``Scalars:scalars`` value per row, built directly (about twice as fast as the SDK's)."""
    template = rr.Scalars(values[:1]).as_component_batches()[0]
    array = pa.array(np.asarray(values, dtype=np.float64)).cast(template.as_arrow_array().type)
    offsets = np.arange(len(values) + 1, dtype=np.int32)
    return rr.ComponentColumn(template.component_descriptor(), _ArrowBatch(array), offsets=offsets)


def close_stream(rec: rr.RecordingStream, path: Path) -> None:
    """Flush ``rec`` and close its sinks (which writes the file's footer), waiting at most ``FLUSH_TIMEOUT`` and
    then ``DISCONNECT_TIMEOUT``: after a write error (a full disk) Rerun's disconnect waits for good on the file
    sink's writer, which has stopped. The file is then incomplete, which reading it back reports; Rerun's own
    flush at exit would wait in the same way, so it is dropped."""
    try:
        rec.flush(timeout_sec=FLUSH_TIMEOUT)
    except Exception as exc:  # a live viewer that never connected: the file sink is still written
        warnings.warn(f"Rerun: {exc}", stacklevel=3)
    closer = threading.Thread(target=rec.disconnect, name="rltab-rerun-disconnect", daemon=True)
    closer.start()
    closer.join(DISCONNECT_TIMEOUT)
    if closer.is_alive():
        rr.unregister_shutdown()
        warnings.warn(f"Rerun: closing {path} timed out; the recording is incomplete", stacklevel=3)


class RunRecorder:
    """Writes one run (a solve or a training run) to a Rerun ``.rrd`` file, optionally also to a live viewer.

    Use the constructors ``for_solve`` and ``for_train``, and always ``close()`` (or use it as a context manager;
    an unclosed recorder is closed at interpreter exit). Training data is buffered: ``flush()`` sends it now.
    """

    def __init__(
        self,
        path: str | Path,
        kind: str,
        model: TabularModel | None,
        config: Config | Mapping[str, Any] | None = None,
        *,
        baseline: planning.Solution | None = None,
        n_tables: int = 1,
        spawn: bool = False,
        flush_seconds: float | None = None,
        shape: tuple[int, int] | None = None,
        index: StateIndex | None = None,
    ) -> None:
        if kind not in ("solve", "train"):
            raise ValueError(f"kind must be 'solve' or 'train', got {kind!r}")
        if model is None and (kind == "solve" or shape is None):
            raise ValueError("a recording without a model is a training run and needs the table's shape")
        self.n_states, self.n_actions = (model.n_states, model.n_actions) if model is not None else shape
        self.path = Path(path)
        self.kind = kind
        self.model = model
        self.baseline = baseline
        self.n_tables = int(n_tables)
        self.recording_id = uuid.uuid4().hex
        self.closed = False
        self.flush_seconds = float(flush_seconds if flush_seconds is not None else (0.5 if spawn else FLUSH_SECONDS))
        name = getattr(config, "name", "") or (config.get("name", "") if isinstance(config, Mapping) else "")
        self.name = str(name or (model.env_id if model is not None else "") or kind)
        self.method = str(getattr(getattr(config, "solve", None), "method", "value_iteration"))

        self._series_styled: set[str] = set()
        self._pending_series: dict[tuple[str, str], tuple[list[np.ndarray], list[np.ndarray]]] = {}
        self._pending_snapshots: list[tuple[int, np.ndarray]] = []
        self._pending_bytes = 0
        self._last_flush = time.monotonic()
        self._fast_tensors = True
        self._fast_scalars = True
        self._sweep_frames: list[tuple[int, np.ndarray]] = []
        self._sweep_iterations: list[int] = []
        self._sweep_deltas: list[float] = []
        self._last_sweep: tuple[int, np.ndarray] | None = None
        self._sweeps_flushed = False
        self._baseline_success: float | None = None

        self.grid = model is not None and model.grid_shape is not None and model.cells is not None
        self._parts = _part_maps(index)  # (rows, columns, third-part values) of the max-Q heat maps, or None
        self._inert = self._inert_states(model) if model is not None else np.zeros(self.n_states, dtype=bool)
        self._value_range = self._range(baseline.values) if baseline is not None else None
        self._q_range = self._range(baseline.q_values) if baseline is not None else None
        if self.grid:
            _, cols = model.grid_shape  # type: ignore[misc]
            r, c = np.divmod(np.arange(model.n_states), cols)
            self._centres = np.stack([c + 0.5, r + 0.5], axis=1).astype(np.float32)
            self._directions = self._action_directions(model)
            self._keep = np.flatnonzero(~self._inert)
            self._label_positions = self._centres[self._keep] + np.array([0.0, LABEL_OFFSET], dtype=np.float32)
        self._labels_values = self.grid and model.n_states <= VALUE_LABEL_CELLS
        labels = (model.action_arrows or model.action_names) if model is not None else ()
        actions = labels or tuple(str(a) for a in range(self.n_actions))
        self._q_dims = ("state", "action " + " ".join(actions))

        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=self.recording_id)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        atexit.register(self.close)
        try:
            with signals.held():  # a Ctrl-C waits until the file's header is whole
                self._open_sinks(spawn)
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
        shape: tuple[int, int] | None = None,
        index: StateIndex | None = None,
    ) -> RunRecorder:
        """A recording of a training run: learned Q-tables and curves next to the exact baseline.

        Without a model, give the table's ``shape`` (states, actions) and the ``index`` of the observations.
        """
        return cls(
            path, "train", model, config, baseline=baseline, n_tables=n_tables, spawn=spawn, shape=shape, index=index
        )

    # ----------------------------------------------------------------------------------------------- setup

    def _open_sinks(self, spawn: bool) -> None:
        blueprint = self._solve_blueprint() if self.kind == "solve" else self._train_blueprint()
        if spawn:
            from rltab.runner.view import has_display  # with http.server: only a live viewer needs it

            if not has_display():
                warnings.warn(f"no display for a Rerun viewer; recording to {self.path} only", stacklevel=4)
            else:
                try:
                    self.rec.spawn(connect=False)
                    self.rec.set_sinks(rr.FileSink(str(self.path)), rr.GrpcSink(), default_blueprint=blueprint)
                    return
                except Exception as exc:  # no viewer executable, or it failed to start: the file is still written
                    warnings.warn(f"cannot start a Rerun viewer ({exc}); recording to {self.path} only", stacklevel=4)
        self.rec.save(str(self.path), default_blueprint=blueprint)

    @staticmethod
    def _ranges(rows: np.ndarray) -> list[tuple[float, float]]:
        """The colour range of each row of ``rows`` (k, n): its finite minimum and maximum, widened to 1 around a
        constant row; (0, 1) for a row with no finite value. In one pass over all rows (snapshots come in batches)."""
        rows = np.asarray(rows, dtype=np.float64)
        finite = np.isfinite(rows)
        lo = np.where(finite, rows, np.inf).min(axis=1, initial=np.inf)
        hi = np.where(finite, rows, -np.inf).max(axis=1, initial=-np.inf)
        with np.errstate(over="ignore"):  # a span beyond float range is wide, not flat
            flat = hi - lo < 1e-12
        lo, hi = np.where(flat, lo - 0.5, lo), np.where(flat, hi + 0.5, hi)
        empty = ~finite.any(axis=1)
        lo[empty], hi[empty] = 0.0, 1.0
        return list(zip(lo.tolist(), hi.tolist()))

    @classmethod
    def _range(cls, values: np.ndarray) -> tuple[float, float]:
        """The colour range of ``values`` (any shape): ``_ranges`` of them as one row."""
        return cls._ranges(np.asarray(values).reshape(1, -1))[0]

    @staticmethod
    def _inert_states(model: TabularModel) -> np.ndarray:
        """States where the agent never acts: those not reachable from the start without the episode ending
        (holes and goals that terminate, CliffWalking's cliff), and walls."""
        rows = np.repeat(np.arange(model.n_states * model.n_actions), np.diff(model.offsets)) // model.n_actions
        continuing = (model.probs > 0) & ~model.terminated
        reached = frontier = np.asarray(model.start) > 0
        while frontier.any():
            new = np.zeros(model.n_states, dtype=bool)
            new[model.next_states[continuing & frontier[rows]]] = True
            frontier = new & ~reached
            reached = reached | frontier
        if model.cells is not None:
            reached &= (np.asarray(model.cells) != "#").ravel()
        return ~reached

    @staticmethod
    def _action_directions(model: TabularModel) -> np.ndarray | None:
        """Unit screen vector per action, or None when the actions are not moves on the grid."""
        if not model.action_arrows or any(a not in ARROW_DIRECTIONS for a in model.action_arrows):
            return None
        return np.array([ARROW_DIRECTIONS[a] for a in model.action_arrows], dtype=np.float32)

    def _image_format(self) -> Any:
        rows, cols = self.model.grid_shape  # type: ignore[misc]
        return rr.encodings.ImageFormat(width=cols, height=rows, channel_datatype=rr.encodings.ChannelDatatype.F64)

    def _log_static(self, config: Config | Mapping[str, Any] | None) -> None:
        rec = self.rec
        title = f"{'Solve' if self.kind == 'solve' else 'Train'}: {self.name}"
        text = config_markdown(config, title, self.kind)
        rec.log("config", rr.TextDocument(text, media_type="text/markdown"), static=True)
        if self.grid:
            self._log_map()
        if self.kind == "solve":
            if self.grid:
                fields = rr.DepthImage.from_fields(format=self._image_format(), colormap=COLORMAP)
                rec.log("solve/values", fields, static=True)
            return
        # Training: the exact baseline, and the parts of the learned views that never change.
        if self.baseline is not None:
            base = self.baseline
            rec.log("optimal/values", self._heat_map(base.values, self._value_range), static=True)
            self._log_scale("optimal", self._value_range)
            self._log_scale("learned", self._value_range)
            if self._labels_values:
                rec.log("optimal/value_labels", self._value_labels(base.values), static=True)
            arrows = self._arrows(base.policy[None], None)
            if arrows is not None:
                rec.log("optimal/policy", arrows, static=True)
            rec.log(
                "optimal/q_values",
                rr.Tensor(base.q_values, dim_names=self._q_dims, value_range=self._q_range),
                static=True,
            )
            if self.model.has_goals and self.model.time_limit is not None:
                self._baseline_success = planning.evaluate_policy_exact(self.model, base.policy).success
            for index in range(self.n_tables):
                rec.log(self._q_path(index), rr.Tensor.from_fields(value_range=self._q_range), static=True)
        for path, (rows, cols) in self._part_paths():
            image_format = rr.encodings.ImageFormat(
                width=cols, height=rows, channel_datatype=rr.encodings.ChannelDatatype.F64
            )
            rec.log(path, rr.DepthImage.from_fields(format=image_format, colormap=COLORMAP), static=True)
        if self.grid:
            fields: dict[str, Any] = {"format": self._image_format(), "colormap": COLORMAP}
            if self._value_range is not None:
                fields["depth_range"] = self._value_range
            rec.log("learned/values", rr.DepthImage.from_fields(**fields), static=True)
            if self._directions is not None:
                rec.log("learned/policy", rr.Arrows2D.from_fields(radii=ARROW_RADIUS, draw_order=30.0), static=True)

    def _log_map(self) -> None:
        """Cell types (with the legend of their names and colours), outlines of special cells, and discs over
        the cells where episodes end or the agent never is (holes, goals, walls): their values mean nothing."""
        rec = self.rec
        cells = np.asarray(self.model.cells)
        class_ids = cell_class_ids(cells)
        rec.log("map", cell_annotations(), static=True)
        rec.log("map/cells", rr.SegmentationImage(class_ids), static=True)
        swatches, names = legend(cells)
        rec.log("map/legend", swatches, static=True)
        rec.log("map/legend/names", names, static=True)
        marked = np.flatnonzero(np.isin(cells.ravel(), list(MARKED_CELLS)))
        if marked.size:
            boxes = rr.Boxes2D(
                mins=self._centres[marked] - 0.5,
                sizes=np.ones((marked.size, 2), dtype=np.float32),
                class_ids=class_ids.ravel()[marked],
                labels=list(cells.ravel()[marked]),
                show_labels=False,
                radii=0.03,
                draw_order=20.0,
            )
            rec.log("map/markers", boxes, static=True)
        inert = np.flatnonzero(self._inert)
        if inert.size:
            discs = rr.Points2D(
                self._centres[inert], class_ids=class_ids.ravel()[inert], radii=0.38, show_labels=False, draw_order=25.0
            )
            rec.log("map/terminal", discs, static=True)

    def _log_scale(self, root: str, value_range: tuple[float, float] | None) -> None:
        """The colour scale of the heat map ``<root>/values``, with its range at both ends."""
        if not self.grid or value_range is None:
            return
        image, placement, ticks = colour_scale(value_range, self.model.grid_shape)  # type: ignore[arg-type]
        self.rec.log(f"{root}/scale", image, placement, static=True)
        self.rec.log(f"{root}/scale_ticks", ticks, static=True)

    def _value_labels(self, values: np.ndarray) -> rr.Points2D:
        """One state's values written on its map cell (below the arrow), for maps of ``VALUE_LABEL_CELLS``."""
        keep = self._keep
        return rr.Points2D(self._label_positions, labels=[f"{v:.2f}" for v in np.asarray(values)[keep]], **TEXT_STYLE)

    def _send_value_labels(self, path: str, timeline: str, times: np.ndarray, values: np.ndarray) -> None:
        """``_value_labels`` of many times (k, S) in one call (the style is static, logged once)."""
        keep = self._keep
        if path not in self._series_styled:
            self._series_styled.add(path)
            self.rec.log(path, rr.Points2D.from_fields(**TEXT_STYLE), static=True)
        labels = [f"{v:.2f}" for v in np.asarray(values)[:, keep].ravel().tolist()]
        columns = rr.Points2D.columns(positions=np.tile(self._label_positions, (len(values), 1)), labels=labels)
        self.rec.send_columns(
            path,
            indexes=[rr.TimeColumn(timeline, sequence=np.asarray(times, dtype=np.int64))],
            columns=columns.partition([keep.size] * len(values)),
        )

    # ----------------------------------------------------------------------------------------------- drawing

    def _heat_map(self, values: np.ndarray, value_range: tuple[float, float] | None) -> Any:
        """A grid heat map (a depth image with a colour map) or, for non-grid models, a bar chart."""
        values = np.asarray(values, dtype=np.float64)
        if not self.grid:
            return rr.BarChart(values)
        image = values.reshape(self.model.grid_shape)
        return rr.DepthImage(image, colormap=COLORMAP, depth_range=value_range or self._range(values))

    def _arrow_parts(
        self, policies: np.ndarray, q_star: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Origins, vectors and colours of the arrows of ``policies`` (k, S), stacked; red where worse than Q*."""
        assert self._directions is not None
        keep = self._keep
        chosen = policies[:, keep]  # (k, n)
        vectors = self._directions[chosen] * ARROW_LENGTH  # (k, n, 2)
        origins = self._centres[keep][None] - vectors / 2
        colors = np.broadcast_to(np.array(OPTIMAL_COLOR, dtype=np.uint8), (*chosen.shape, 4)).copy()
        if q_star is not None:
            best = planning.best_values(q_star, self.model.mask)[keep]
            values = q_star[keep[None, :], chosen]
            colors[values < best - 1e-9 * np.maximum(1.0, np.abs(best))] = SUBOPTIMAL_COLOR
        return origins.reshape(-1, 2), vectors.reshape(-1, 2), colors.reshape(-1, 4)

    def _arrows(self, policies: np.ndarray, q_star: np.ndarray | None) -> Any | None:
        """One policy's arrows over the grid cells (labels at the centres when actions are not moves)."""
        if not self.grid:
            return None
        policy = np.asarray(policies, dtype=np.int64).reshape(-1)
        if self._directions is None:
            labels = self.model.arrows(policy[self._keep])
            return rr.Points2D(self._centres[self._keep], labels=labels, radii=0.05, draw_order=30.0)
        origins, vectors, colors = self._arrow_parts(policy[None], q_star)
        return rr.Arrows2D(origins=origins, vectors=vectors, colors=colors, radii=ARROW_RADIUS, draw_order=30.0)

    def _style(self, path: str, label: str, color: tuple[int, int, int] | None = None) -> None:
        if path not in self._series_styled:
            self._series_styled.add(path)
            style = rr.SeriesLines(names=label, colors=color) if color else rr.SeriesLines(names=label)
            self.rec.log(path, style, static=True)

    def _send_series(self, path: str, timeline: str, times: np.ndarray, values: np.ndarray) -> None:
        values = np.asarray(values, dtype=np.float64)
        index = [rr.TimeColumn(timeline, sequence=np.asarray(times, dtype=np.int64))]
        if self._fast_scalars:
            try:
                self.rec.send_columns(path, indexes=index, columns=[scalar_column(values)], strict=True)
                return
            except Exception:  # an SDK whose scalar layout differs
                self._fast_scalars = False
        self.rec.send_columns(path, indexes=index, columns=rr.Scalars.columns(scalars=values))

    def _send_tensors(self, path: str, timeline: str, times: np.ndarray, arrays: np.ndarray, kind: str) -> None:
        """Tensors (``kind`` "tensor", with state/action dims) or bar charts ("bar"), one per time, in one call."""
        times = np.asarray(times, dtype=np.int64)
        if self._fast_tensors:
            try:
                if kind == "tensor":
                    column = tensor_column(rr.Tensor(arrays[0]), "Tensor:data", arrays, self._q_dims)
                else:
                    column = tensor_column(rr.BarChart(arrays[0]), "BarChart:values", arrays, None)
                self.rec.send_columns(
                    path, indexes=[rr.TimeColumn(timeline, sequence=times)], columns=[column], strict=True
                )
                return
            except Exception:  # an SDK whose tensor layout differs: log them one by one
                self._fast_tensors = False
        for t, array in zip(times, arrays, strict=True):
            self.rec.set_time(timeline, sequence=int(t))
            item = rr.Tensor(array, dim_names=self._q_dims) if kind == "tensor" else rr.BarChart(array)
            self.rec.log(path, item)

    def _send_heat_maps(self, path: str, timeline: str, times: np.ndarray, values: np.ndarray, ranges: bool) -> None:
        """Value heat maps (k, S): depth-image buffers over the grid (format and colour map are static), or bars."""
        if not self.grid:
            self._send_tensors(path, timeline, times, values, "bar")
            return
        buffers = np.ascontiguousarray(values, dtype=np.float64).view(np.uint8).reshape(len(values), -1)
        extra: dict[str, Any] = {}
        if ranges:
            extra["depth_range"] = self._ranges(values)
        self.rec.send_columns(
            path,
            indexes=[rr.TimeColumn(timeline, sequence=np.asarray(times, dtype=np.int64))],
            columns=rr.DepthImage.columns(buffer=buffers, **extra),
        )

    # ----------------------------------------------------------------------------------------------- solve

    def log_sweep(self, iteration: int, values: np.ndarray, delta: float) -> None:
        """Record one planning sweep; cheap: buffered, written by ``log_solution`` or ``close``."""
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
            iterations = np.array([f[0] for f in frames])
            values = np.stack([f[1] for f in frames])
            self._value_range = self._range(values)
            if self.grid:
                self.rec.log("solve/values", rr.DepthImage.from_fields(depth_range=self._value_range), static=True)
                self._log_scale("solve", self._value_range)
            self._send_heat_maps("solve/values", "iteration", iterations, values, ranges=False)
            if self._labels_values:
                self._send_value_labels("solve/value_labels", "iteration", iterations, values)
        if self._sweep_iterations:
            self._send_sweep_changes()

    def _send_sweep_changes(self) -> None:
        """The largest change of each sweep, and its log10 (what the view plots: it spans many decades)."""
        iterations, deltas = np.asarray(self._sweep_iterations), np.asarray(self._sweep_deltas, dtype=np.float64)
        if self.method == "policy_iteration":
            self._style("solve/max_change", "policy changes per iteration")
            self._send_series("solve/max_change", "iteration", iterations, deltas)
            return
        self._style("solve/max_change", "max |ΔV| per sweep")
        self._send_series("solve/max_change", "iteration", iterations, deltas)
        positive = deltas > 0
        if positive.any():
            self._style("solve/log10_max_change", "log10 max |ΔV| per sweep")
            self._send_series("solve/log10_max_change", "iteration", iterations[positive], np.log10(deltas[positive]))

    def log_solution(self, solution: planning.Solution, summary: Mapping[str, Any]) -> None:
        """The sweeps, the final values heat map, the policy's arrows, Q(s, a) and the summary text; a Ctrl-C
        waits until they are sent."""
        with signals.held():
            self._flush_sweeps(solution.values, solution.iterations)
            self.rec.set_time("iteration", sequence=int(solution.iterations))
            arrows = self._arrows(solution.policy, None)
            if arrows is not None:
                self.rec.log("solve/policy", arrows)
            q_values = np.asarray(solution.q_values)
            tensor = rr.Tensor(q_values, dim_names=self._q_dims, value_range=self._range(q_values))
            self.rec.log("solve/q_values", tensor)
            self.log_summary(summary)

    # ----------------------------------------------------------------------------------------------- train

    def _q_path(self, index: int) -> str:
        if self.n_tables == 1:
            return "learned/q_table"
        return f"learned/q_table/{chr(ord('a') + index) if index < 26 else index}"

    def log_snapshot(self, episode: int, q_tables: np.ndarray) -> None:
        """Q-table(s) as tensors and, for maps, max Q of the mean table with the greedy policy's arrows.

        Buffered (a copy of the tables is kept); sent in columns by ``flush``, at most ``flush_seconds`` later.
        """
        q = np.asarray(q_tables)
        self.log_snapshots([episode], (q[None] if q.ndim == 2 else q)[None])

    def log_snapshots(self, episodes: np.ndarray | Sequence[int], q_tables: np.ndarray) -> None:
        """``log_snapshot`` of several snapshots at once: ``q_tables[i]`` (n_tables, S, A) at ``episodes[i]``."""
        q = np.array(q_tables, dtype=np.float64, copy=True)
        episodes = np.asarray(episodes, dtype=np.int64).ravel()
        if q.shape != (len(episodes), self.n_tables, self.n_states, self.n_actions):
            raise ValueError(
                f"q_tables has shape {q.shape[1:]}; expected ({self.n_tables}, {self.n_states}, {self.n_actions})"
            )
        self._pending_snapshots.extend(zip(episodes.tolist(), q))
        self._pending_bytes += q.nbytes
        self._maybe_flush()

    def log_curves(
        self, episodes: np.ndarray | Sequence[int], curves: Mapping[str, np.ndarray | Sequence[float]]
    ) -> None:
        """Curves on the ``episode`` timeline, one entity ``curves/<name>`` each; NaN entries are skipped."""
        episodes = np.asarray(episodes, dtype=np.int64).ravel()
        if episodes.size == 0:
            return
        arrays = {name: np.asarray(values, dtype=np.float64).ravel() for name, values in curves.items()}
        for name, values in arrays.items():
            if values.shape != episodes.shape:
                raise ValueError(f"curve {name!r}: {values.size} values for {episodes.size} episodes")
        for name, values in arrays.items():
            keep = np.isfinite(values)
            if keep.all():
                self._buffer_series(f"curves/{name}", "episode", episodes, values, name)
            elif keep.any():
                self._buffer_series(f"curves/{name}", "episode", episodes[keep], values[keep], name)
        if self._baseline_success is not None and ("eval_success" in curves or "exact_success" in curves):
            ends = np.unique(episodes[[0, -1]])
            values = np.full(ends.size, self._baseline_success)
            self._buffer_series("curves/baseline_success", "episode", ends, values, "baseline_success")
        self._maybe_flush()

    def log_scalars(self, step: int, scalars: Mapping[str, float], prefix: str = "logs") -> None:
        """Scalars (e.g. the SB3 logger's) on the ``step`` timeline, one entity ``<prefix>/<key>`` each."""
        for key, value in scalars.items():
            value = float(value)
            if math.isfinite(value):
                parts = [rr.escape_entity_path_part(p) for p in str(key).split("/") if p]
                path = "/".join([prefix, *parts])
                self._buffer_series(path, "step", np.array([int(step)]), np.array([value]), str(key), False)
        self._maybe_flush()

    def _buffer_series(
        self, path: str, timeline: str, times: np.ndarray, values: np.ndarray, name: str, curve: bool = True
    ) -> None:
        pending = self._pending_series.get((path, timeline))
        if pending is None:
            if curve:
                self._style(path, CURVE_LABELS.get(name, name), CURVE_COLORS.get(name))
            else:
                self._style(path, name)
            pending = self._pending_series[(path, timeline)] = ([], [])
        pending[0].append(times)
        pending[1].append(values)
        self._pending_bytes += times.nbytes + values.nbytes

    def log_summary(self, summary: Mapping[str, Any]) -> None:
        """The final summary as a markdown table (static: shown at every time)."""
        text = summary_markdown(summary, f"Summary: {self.name}")
        self.rec.log("summary", rr.TextDocument(text, media_type="text/markdown"), static=True)

    def _maybe_flush(self) -> None:
        if (
            self._pending_bytes >= FLUSH_BYTES
            or len(self._pending_snapshots) >= FLUSH_SNAPSHOTS
            or time.monotonic() - self._last_flush >= self.flush_seconds
        ):
            self.flush()

    def flush(self) -> None:
        """Send the buffered snapshots and curves in columns, one ``send_columns`` per entity; a Ctrl-C waits until
        they are sent."""
        with signals.held():
            self._send()

    def _send(self) -> None:
        snapshots, self._pending_snapshots = self._pending_snapshots, []
        series, self._pending_series = self._pending_series, {}
        self._pending_bytes, self._last_flush = 0, time.monotonic()
        if snapshots:
            episodes = np.array([episode for episode, _ in snapshots], dtype=np.int64)
            tables = np.stack([q for _, q in snapshots])  # (k, n_tables, S, A)
            for index in range(self.n_tables):
                self._send_tensors(self._q_path(index), "episode", episodes, tables[:, index], "tensor")
            mean = tables[:, 0] if self.n_tables == 1 else tables.mean(axis=1)
            mask = self.model.mask if self.model is not None else None  # values and policies: allowed actions
            values = planning.best_values(mean, mask)
            self._send_heat_maps("learned/values", "episode", episodes, values, self._value_range is None)
            self._send_part_maps(episodes, values)
            if self.grid:
                self._send_policies(episodes, planning.greedy(mean, mask))
            if self._labels_values:
                self._send_value_labels("learned/value_labels", "episode", episodes, values)
        for (path, timeline), (times, values) in series.items():
            self._send_series(path, timeline, np.concatenate(times), np.concatenate(values))

    def _part_paths(self) -> list[tuple[str, tuple[int, int]]]:
        """The max-Q heat maps over a tuple's first two parts: (entity path, (rows, columns)) each."""
        if self._parts is None:
            return []
        rows, cols, thirds = self._parts
        if not thirds:
            return [("learned/max_q", (rows, cols))]
        return [(f"learned/max_q/{value}", (rows, cols)) for value in thirds]

    def _send_part_maps(self, episodes: np.ndarray, values: np.ndarray) -> None:
        """Max Q (k, S) reshaped to (rows, columns[, thirds]): one heat map per value of the third part."""
        if self._parts is None:
            return
        rows, cols, thirds = self._parts
        grids = values.reshape(len(values), rows, cols, max(1, len(thirds)))
        for i, (path, _) in enumerate(self._part_paths()):
            frames = np.ascontiguousarray(grids[..., i])
            buffers = frames.view(np.uint8).reshape(len(frames), -1)
            ranges = self._ranges(frames.reshape(len(frames), -1))
            self.rec.send_columns(
                path,
                indexes=[rr.TimeColumn("episode", sequence=np.asarray(episodes, dtype=np.int64))],
                columns=rr.DepthImage.columns(buffer=buffers, depth_range=ranges),
            )

    def _send_policies(self, episodes: np.ndarray, policies: np.ndarray) -> None:
        q_star = self.baseline.q_values if self.baseline is not None else None
        index = [rr.TimeColumn("episode", sequence=episodes)]
        if self._directions is None:
            labels = [label for policy in policies for label in self.model.arrows(policy[self._keep])]
            columns = rr.Points2D.columns(
                positions=np.tile(self._centres[self._keep], (len(policies), 1)), labels=labels
            )
        else:
            origins, vectors, colors = self._arrow_parts(policies, q_star)
            columns = rr.Arrows2D.columns(origins=origins, vectors=vectors, colors=colors)
        self.rec.send_columns(
            "learned/policy", indexes=index, columns=columns.partition([self._keep.size] * len(policies))
        )

    # ----------------------------------------------------------------------------------------------- blueprints

    def _map_view(self) -> Any:
        contents = ["/map/cells", "/map/markers", "/map/legend/**"]
        bounds = heat_map_bounds(self.model.grid_shape, below=1.6)  # type: ignore[arg-type]
        return rrb.Spatial2DView(name="Map", origin="/map", contents=contents, visual_bounds=bounds)

    def _value_view(self, root: str, name: str) -> Any:
        """A value heat map with its colour scale, the policy's arrows, values on small maps, special cells."""
        if self.grid:
            layers = ["values", "policy"]
            if root == "solve" or self.baseline is not None:
                layers += ["scale", "scale_ticks"]
            if self._labels_values:
                layers.append("value_labels")
            contents = [f"/{root}/{layer}" for layer in layers] + ["/map/markers"]
            if self._inert.any():
                contents.append("/map/terminal")
            bounds = heat_map_bounds(self.model.grid_shape)  # type: ignore[arg-type]
            return rrb.Spatial2DView(name=name, origin="/", contents=contents, visual_bounds=bounds)
        return rrb.BarChartView(name=name, origin=f"/{root}/values")

    def _q_view(self, name: str, origin: str) -> rrb.TensorView:
        """A Q-table as states (rows) x actions (columns) filling its view; hovering shows a value."""
        return rrb.TensorView(
            name=name,
            origin=origin,
            slice_selection=rrb.TensorSliceSelection(width=1, height=0),
            scalar_mapping=rrb.TensorScalarMapping(colormap=COLORMAP),
            view_fit="fill",
        )

    def _side(self, *below: Any) -> rrb.Vertical | rrb.Tabs:
        """Config and summary as tabs, above the map (on a grid) and whatever else is given."""
        texts = rrb.Tabs(
            rrb.TextDocumentView(name="Config", origin="/config"),
            rrb.TextDocumentView(name="Summary", origin="/summary"),
        )
        lower = [self._map_view()] if self.grid else []
        lower += below
        if not lower:
            return texts
        return rrb.Vertical(texts, rrb.Tabs(*lower) if len(lower) > 1 else lower[0])

    def _solve_blueprint(self) -> rrb.Blueprint:
        values_name = "V per iteration, final policy" if self.grid else "V per iteration"
        if self.method == "policy_iteration":
            changes = time_series("Policy changes per iteration", ["/solve/max_change"], "iteration")
        else:
            changes = time_series("log10 of the largest change per sweep", ["/solve/log10_max_change"], "iteration")
        main = rrb.Vertical(
            rrb.Horizontal(
                self._value_view("solve", values_name),
                self._q_view("Q(s, a)", "/solve/q_values"),
                column_shares=[3, 2],
            ),
            changes,
            row_shares=[3, 2],
        )
        return rrb.Blueprint(
            rrb.Horizontal(main, self._side(), column_shares=[3, 1]),
            time_panel("iteration"),
            collapse_panels=False,
        )

    def _train_blueprint(self) -> rrb.Blueprint:
        if self.n_tables == 1:
            q_views = [self._q_view("Q table (learned)", "/learned/q_table")]
        else:
            q_views = [
                self._q_view(f"Q table {self._q_path(i).rsplit('/', 1)[-1]}", f"/{self._q_path(i)}")
                for i in range(self.n_tables)
            ]
        if self.baseline is not None:
            q_views.append(self._q_view("Q* (optimal)", "/optimal/q_values"))

        def series(name: str, *curves: str, **options: Any) -> rrb.TimeSeriesView:
            return time_series(name, [f"/curves/{c}" for c in curves], "episode", **options)

        success = ("eval_success", "exact_success", "baseline_success")
        curves = rrb.Grid(
            series("Success rate", *success, legend=rrb.Corner2D.RightBottom, y_range=(0.0, 1.0)),
            series("Episode return", "episode_return"),
            series("Episode length", "episode_length"),
            series("Exploration and learning rate", "epsilon", "learning_rate", legend=rrb.Corner2D.RightTop),
            series("TD error", "td_error"),
            series("Distance to V*", "distance_to_optimal"),
        )
        learned = self._value_view("learned", "Learned: max Q, greedy policy" if self.grid else "Learned: max Q")
        if self.baseline is not None:
            beside = [self._value_view("optimal", "Optimal: V*, policy" if self.grid else "Optimal: V*")]
        else:  # no model: the max-Q heat maps over a tuple's parts take the optimum's place
            beside = [
                rrb.Spatial2DView(name=f"max Q: {path.removeprefix('learned/')}", origin=f"/{path}")
                for path, _ in self._part_paths()
            ]
        main = rrb.Vertical(
            rrb.Horizontal(learned, *beside, rrb.Tabs(*q_views)),
            curves,
            row_shares=[1, 1],
        )
        logger = time_series("SB3 logger (step timeline)", ["/logs/**"], "step")
        return rrb.Blueprint(
            rrb.Horizontal(main, self._side(logger), column_shares=[4, 1]),
            time_panel("episode"),
            collapse_panels=False,
        )

    # ----------------------------------------------------------------------------------------------- closing

    def close(self) -> None:
        """Send what is buffered and close the stream, which writes the footer. Safe to call more than once."""
        if self.closed:
            return
        self.closed = True
        atexit.unregister(self.close)
        try:
            with signals.held():  # what is buffered is sent whole
                if self.kind == "solve":
                    self._flush_sweeps()
                self._send()
        finally:
            close_stream(self.rec, self.path)

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"RunRecorder({self.kind!r}, {str(self.path)!r}, closed={self.closed})"
