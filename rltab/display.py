"""Terminal output: policies as arrows in the map's shape, values as lists and heat maps."""

from __future__ import annotations

import os
import sys

import numpy as np
from gymnasium import spaces

from rltab.model import TabularModel
from rltab.spaces import RadixIndex, StateIndex

WALL = "■"
LONG_POLICY = 64  # a policy over more states that are not map cells is summarised, not printed
# A blue-to-yellow ramp of 256-colour backgrounds for heat maps.
RAMP = (17, 18, 19, 20, 26, 32, 38, 44, 78, 114, 150, 186, 220, 214)


def use_color(stream: object | None = None) -> bool:
    """Colour only on a terminal (``stream``, default the current ``sys.stdout``), and never with NO_COLOR set."""
    stream = sys.stdout if stream is None else stream
    return "NO_COLOR" not in os.environ and bool(getattr(stream, "isatty", lambda: False)())


def _cell_labels(model: TabularModel, policy: np.ndarray) -> np.ndarray | None:
    if model.grid_shape is None:
        return None
    labels = np.array(model.arrows(policy), dtype=object).reshape(model.grid_shape)
    if model.cells is not None:
        labels[model.cells == "#"] = WALL
    return labels


def policy_lines(model: TabularModel, policy: np.ndarray, spaced: bool = True, indent: str = "") -> list[str]:
    """The policy in the map's shape: ``' →  ↓  ↓'`` (spaced, the solve style) or ``'  ←↑↑↑'`` (compact)."""
    labels = _cell_labels(model, policy)
    if labels is None and model.n_states > LONG_POLICY:
        names = model.action_arrows or model.action_names
        counts = np.bincount(np.asarray(policy), minlength=model.n_actions)
        tally = ", ".join(f"{names[a]} {counts[a]}" for a in range(model.n_actions))
        return [indent + f"({model.n_states} states, not a map; actions chosen: {tally})"]
    if labels is None:
        return [indent + " ".join(model.arrows(policy))]
    if spaced:
        return [indent + "".join(f" {label} " for label in row).rstrip() for row in labels]
    return [indent + "".join(row) for row in labels]


def index_policy_lines(
    index: StateIndex, policy: np.ndarray, labels: tuple[str, ...], visited: np.ndarray, indent: str = "  "
) -> list[str]:
    """A policy over indexed observations. For a ``Tuple`` of two or three parts: a grid over the first two
    parts (rows, columns) for each value of the third, cut to the rows and columns ever visited; otherwise a
    count of the states seen and of the actions chosen."""
    sizes = index.sizes if isinstance(index, RadixIndex) else ()
    seen = np.asarray(visited, dtype=bool)
    names = _part_names(index.space)
    if len(sizes) in (2, 3) and names is not None and len(names) == len(sizes) and seen.any():
        shape = (*sizes, 1) if len(sizes) == 2 else sizes
        grid, mask = np.asarray(policy).reshape(shape), seen.reshape(shape)
        rows, cols = np.flatnonzero(mask.any(axis=(1, 2))), np.flatnonzero(mask.any(axis=(0, 2)))
        lows = [int(low) for low in index.lows]
        lines = []
        for third in np.flatnonzero(mask.any(axis=(0, 1))):
            if len(sizes) == 3:
                lines.append(f"{indent}{names[2]} = {lows[2] + third}:")
            width = max(len(str(lows[1] + cols[-1])), max(len(label) for label in labels))
            lines.append(indent + " " * 4 + " ".join(f"{lows[1] + c:>{width}}" for c in cols))
            for r in rows:
                cells = [labels[grid[r, c, third]] if mask[r, c, third] else "·" for c in cols]
                lines.append(indent + f"{lows[0] + r:>3} " + " ".join(f"{cell:>{width}}" for cell in cells))
        return [*lines, f"{indent}(rows: {names[0]}, columns: {names[1]})"]
    counts = np.bincount(np.asarray(policy)[seen], minlength=len(labels))
    tally = ", ".join(f"{labels[a]} {counts[a]}" for a in range(len(labels)))
    return [indent + f"({int(seen.sum())} states seen, not a map; actions chosen: {tally})"]


def _part_names(space: spaces.Space) -> list[str] | None:
    """What each part of a structured observation is called: a Dict's keys, else "part 1", "part 2", ..."""
    if isinstance(space, spaces.Dict):
        return list(space.spaces)
    if isinstance(space, spaces.Tuple):
        return [f"part {i + 1}" for i in range(len(space.spaces))]
    if isinstance(space, spaces.MultiDiscrete) and space.nvec.ndim == 1:
        return [f"part {i + 1}" for i in range(len(space.nvec))]
    return None


def value_list(values: np.ndarray) -> str:
    """``[65.61, 72.90, ...]``: every value to two decimals."""
    return "[" + ", ".join(f"{v:.2f}" for v in values) + "]"


def heatmap_lines(model: TabularModel, values: np.ndarray, color: bool) -> list[str]:
    """Values in the map's shape; with ``color``, each cell on a background by its value (rendered by rich),
    and a last line giving the colour scale from the lowest value to the highest."""
    assert model.grid_shape is not None
    grid = np.asarray(values, dtype=float).reshape(model.grid_shape)
    low, high = float(grid.min()), float(grid.max())
    width = max(len(f"{v:.2f}") for v in grid.ravel())
    rows = []
    for r, row in enumerate(grid):
        cells = []
        for c, value in enumerate(row):
            wall = model.cells is not None and model.cells[r, c] == "#"
            level = 0 if high == low else int((value - low) / (high - low) * (len(RAMP) - 1))
            cells.append((WALL * width if wall else f"{value:{width}.2f}", level))
        rows.append(cells)
    if not color:
        return [" ".join(text for text, _ in row) for row in rows]
    scale = [(f"{low:.2f} ", None), *((" ", level) for level in range(len(RAMP))), (f" {high:.2f}", None)]
    return [_rich_line(row, " ") for row in rows] + [_rich_line(scale, "")]


def _rich_line(parts: list[tuple[str, int | None]], separator: str) -> str:
    """One line of text pieces, each on the ``RAMP`` background of its level (None: plain), as terminal codes."""
    from rich.console import Console
    from rich.text import Text

    line = Text()
    for index, (text, level) in enumerate(parts):
        if index:
            line.append(separator)
        style = (
            None
            if level is None
            else f"{'black' if level >= len(RAMP) // 2 else 'bright_white'} on color({RAMP[level]})"
        )
        line.append(text, style=style)
    console = Console(force_terminal=True, color_system="256", width=max(80, line.cell_len + 1), highlight=False)
    with console.capture() as captured:
        console.print(line, end="", soft_wrap=True)
    return captured.get()


def side_by_side(left: list[str], right: list[str], gap: int = 4) -> list[str]:
    """Two blocks of lines next to each other (the left block's width measured without colour codes)."""
    width = max((len(line) for line in left), default=0)
    rows = max(len(left), len(right))
    left = left + [""] * (rows - len(left))
    right = right + [""] * (rows - len(right))
    return [f"{a:<{width}}{' ' * gap}{b}".rstrip() for a, b in zip(left, right)]


def policy_and_values(model: TabularModel, policy: np.ndarray, values: np.ndarray, color: bool) -> list[str]:
    """Arrows beside a value heat map, for grids larger than the chapter's."""
    return side_by_side(policy_lines(model, policy, spaced=True), heatmap_lines(model, values, color))
