"""A command's start-up with the cyclic garbage collector paused.

Importing torch, SB3, numba and rerun builds hundreds of thousands of long-lived objects and almost no garbage,
yet each full collection during those imports walks all of them (about 0.1 s each, five per ``rltab train``),
and so does the one at exit. Inside ``collector_paused()`` the collector is off; the command calls ``loaded()``
once its heavy imports are done, which freezes what start-up built (``gc.freeze``) and collects again, so later
collections, the one at exit included, walk only what the run itself allocates.
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager

_paused = False


@contextmanager
def collector_paused() -> Iterator[None]:
    """Run a command with the collector off until it calls ``loaded()`` (or returns, or fails). A collector
    already turned off by the caller is left as it is."""
    global _paused
    if not gc.isenabled():
        yield
        return
    gc.disable()
    _paused = True
    try:
        yield
    finally:
        if _paused:
            _paused = False
            gc.enable()


def loaded() -> None:
    """Start-up is over: freeze the objects it built and collect again. Does nothing outside
    ``collector_paused()`` (a caller running a command's function in-process keeps its collector as it was)."""
    global _paused
    if _paused:
        _paused = False
        gc.freeze()
        gc.enable()
