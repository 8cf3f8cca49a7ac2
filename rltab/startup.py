"""A command's start-up with the cyclic garbage collector paused.

Importing torch, SB3, numba and rerun builds hundreds of thousands of long-lived objects and almost no garbage,
yet each full collection during those imports walks all of them (about 0.1 s each, five per ``rltab train``),
and so does the one at exit. ``pause_collector`` stops the collector for a command's start-up; ``loaded`` then
freezes what start-up built (``gc.freeze``), so later collections, the one at exit included, walk only what the
run itself allocates.
"""

from __future__ import annotations

import gc


def pause_collector() -> None:
    """Stop cyclic garbage collection until ``loaded`` (the command line calls it before a command's imports)."""
    gc.disable()


def loaded() -> None:
    """Start-up is over: freeze the objects it built and collect again. Does nothing when not paused (a caller
    running a command in-process keeps its own collector as it was)."""
    if not gc.isenabled():
        gc.freeze()
        gc.enable()
