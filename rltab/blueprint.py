"""Blueprint pieces shared by rltab's recordings, so that every recording reads at a glance the same way.

The viewer opens a recording on its main timeline at the latest data (the time panel has no field for the
cursor's position; following the latest data puts a finished run at its end, where it stays), time-series views
show the whole run rather than a window around the time cursor, maps share one legend of cell types (an
annotation context with names and colours) and heat maps carry their value range as a colour scale.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

# Cell types of maps: class id, letters, label, colour.
CELL_CLASSES: tuple[tuple[int, str, str, tuple[int, int, int]], ...] = (
    (0, "F.", "free", (205, 222, 235)),
    (1, "S", "start", (70, 140, 240)),
    (2, "H", "hole", (45, 45, 70)),
    (3, "T", "trap", (235, 125, 40)),
    (4, "G", "goal", (60, 190, 90)),
    (5, "#", "wall", (115, 115, 115)),
)
COLORMAP = "viridis"
SCALE_STEPS = 64  # pixels along a colour scale
SCALE_WIDTH = 0.35  # in cells
SCALE_GAP = 0.25  # between the map and its scale, in cells
# Text drawn as the labels of tiny dark points (a label takes its point's colour).
TEXT_STYLE: dict[str, object] = {"radii": 0.01, "colors": (20, 20, 20), "show_labels": True, "draw_order": 35.0}


def whole_run(timeline: str) -> rrb.VisibleTimeRange:
    """A visible time range covering all of ``timeline``, whatever the cursor's position."""
    everything = rrb.TimeRangeBoundary.infinite()
    return rrb.VisibleTimeRange(timeline, start=everything, end=everything)


def time_series(
    name: str,
    contents: Sequence[str],
    timeline: str,
    *,
    origin: str = "/",
    legend: rrb.Corner2D | None = None,
    y_range: tuple[float, float] | None = None,
) -> rrb.TimeSeriesView:
    """A time-series view of ``contents`` (under ``origin``) that shows the whole run, data and x axis; a legend
    in the corner ``legend`` (none: a single curve is named by the view), the y axis fixed to ``y_range``."""
    everything = rrb.TimeRangeBoundary.infinite()
    return rrb.TimeSeriesView(
        name=name,
        origin=origin,
        contents=list(contents),
        time_ranges=whole_run(timeline),
        axis_x=rrb.TimeAxis(view_range=rrb.TimeRange(start=everything, end=everything)),
        axis_y=rrb.ScalarAxis(range=y_range) if y_range is not None else None,
        plot_legend=rrb.PlotLegend(legend) if legend is not None else rrb.PlotLegend(visible=False),
    )


def time_panel(timeline: str) -> rrb.TimePanel:
    """The time panel on ``timeline``, its cursor on the latest data: a finished run opens at its end and
    stays there (nothing plays back), a live one follows the training."""
    return rrb.TimePanel(timeline=timeline, play_state="following", state="expanded")


def cell_class_ids(cells: np.ndarray) -> np.ndarray:
    """Class id (``CELL_CLASSES``) of every map cell; letters not listed count as free."""
    cells = np.asarray(cells)
    ids = np.zeros(cells.shape, dtype=np.uint8)
    for class_id, letters, _, _ in CELL_CLASSES:
        ids[np.isin(cells, list(letters))] = class_id
    return ids


def cell_annotations() -> rr.AnnotationContext:
    """The legend of cell types: names and colours, for everything logged under the entity it is logged on."""
    return rr.AnnotationContext([(class_id, label, color) for class_id, _, label, color in CELL_CLASSES])


def legend(cells: np.ndarray) -> tuple[rr.Points2D, rr.Points2D]:
    """A row of swatches under the map, one per cell type present (coloured by ``cell_annotations``), and
    their names (dark text: labels take their points' colour, too pale on the light swatches)."""
    rows, _ = np.asarray(cells).shape
    present = sorted(set(cell_class_ids(cells).ravel().tolist()))
    names = {class_id: label for class_id, _, label, _ in CELL_CLASSES}
    positions = np.array([[0.5 + 1.2 * i, rows + 0.6] for i in range(len(present))], dtype=np.float32)
    swatches = rr.Points2D(positions, class_ids=present, radii=0.3, show_labels=False)
    labels = rr.Points2D(positions + [0.0, 0.45], labels=[names[c] for c in present], **TEXT_STYLE)
    return swatches, labels


def colour_scale(
    value_range: tuple[float, float], grid_shape: tuple[int, int]
) -> tuple[rr.DepthImage, rr.Transform3D, rr.Points2D]:
    """A vertical colour scale right of a ``grid_shape`` heat map: the image (high at the top), its placement,
    and its two end labels (to be logged on a sibling entity, outside the placement)."""
    lo, hi = value_range
    rows, cols = grid_shape
    ramp = np.linspace(hi, lo, SCALE_STEPS, dtype=np.float64)[:, None]
    image = rr.DepthImage(ramp, colormap=COLORMAP, depth_range=(lo, hi))
    x = cols + SCALE_GAP
    placement = rr.Transform3D(translation=[x, 0.0, 0.0], scale=[SCALE_WIDTH, rows / SCALE_STEPS, 1.0])
    centre = x + SCALE_WIDTH / 2
    ticks = rr.Points2D([[centre, -0.3], [centre, rows + 0.05]], labels=[f"{hi:.3g}", f"{lo:.3g}"], **TEXT_STYLE)
    return image, placement, ticks


def heat_map_bounds(grid_shape: tuple[int, int], below: float = 0.6) -> rrb.VisualBounds2D:
    """What a heat-map view shows: the map, its colour scale and their labels, with ``below`` cells under it."""
    rows, cols = grid_shape
    return rrb.VisualBounds2D(x_range=[-0.3, cols + SCALE_GAP + SCALE_WIDTH + 0.9], y_range=[-0.8, rows + below])
