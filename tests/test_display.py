"""Terminal maps: the plain text the chapter prints, and the same cells coloured by rich on a terminal."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from rltab import display, planning
from rltab.config import load_config
from rltab.envs.factory import make_model

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

ANSI = re.compile(r"\x1b\[[0-9;]*m")


def grid5():
    config = load_config(CONFIGS / "grid5.yaml")
    env, model = make_model(config.env, str(CONFIGS / "grid5.yaml"))
    env.close()
    return model, planning.value_iteration(model, 0.9, 1e-6, 10_000)


def test_coloured_heat_map_is_the_plain_one_on_backgrounds() -> None:
    model, solution = grid5()
    plain = display.heatmap_lines(model, solution.values, color=False)
    coloured = display.heatmap_lines(model, solution.values, color=True)
    assert all("\x1b" not in line for line in plain)
    assert [ANSI.sub("", line) for line in coloured[:-1]] == plain  # same cells, same widths
    low, high = solution.values.min(), solution.values.max()
    # The lowest value sits on the ramp's first background, the highest on its last.
    assert f"48;5;{display.RAMP[0]}m{low:6.2f}" in "".join(coloured) and f"48;5;{display.RAMP[-1]}m{high:6.2f}" in (
        "".join(coloured)
    )
    scale = ANSI.sub("", coloured[-1])
    assert scale == f"{low:.2f} " + " " * len(display.RAMP) + f" {high:.2f}"
    assert all(f"48;5;{code}m" in coloured[-1] for code in display.RAMP)


def test_side_by_side_keeps_the_coloured_block_aligned() -> None:
    model, solution = grid5()
    lines = display.policy_and_values(model, solution.policy, solution.values, color=True)
    plain = display.policy_and_values(model, solution.policy, solution.values, color=False)
    assert [ANSI.sub("", line) for line in lines[: len(plain)]] == plain


def test_a_policy_over_structured_observations_is_a_grid_that_names_its_axes():
    """A Dict's parts come sorted by key (col before row) and MultiDiscrete ones printed no map at all."""
    from gymnasium import spaces

    from rltab.display import index_policy_lines
    from rltab.spaces import make_index

    labels = ("←", "↓", "→", "↑")
    lake = make_index(spaces.Dict({"row": spaces.Discrete(2), "col": spaces.Discrete(3)}), 100)
    lines = index_policy_lines(lake, np.arange(6) % 4, labels, np.ones(6, dtype=bool))
    assert lines == ["      0 1", "    0 ← ↓", "    1 → ↑", "    2 ← ↓", "  (rows: col, columns: row)"]
    pair = make_index(spaces.MultiDiscrete([2, 2], start=[1, 0]), 100)
    lines = index_policy_lines(pair, np.array([0, 1, 2, 3]), labels, np.ones(4, dtype=bool))
    assert lines == ["      0 1", "    1 ← ↓", "    2 → ↑", "  (rows: part 1, columns: part 2)"]
