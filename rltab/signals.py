"""SIGINT and SIGTERM stop a run the same way (a ``KeyboardInterrupt``), and never cut a save short.

``install`` is called once by the command line. Inside ``deferred()`` a signal is remembered instead of raised,
so the files being written are written whole; the command then exits with ``exit_status()`` (130 after SIGINT,
143 after SIGTERM).
"""

from __future__ import annotations

import os
import signal
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

TEST_PAUSE_VARIABLE = "RLTAB_TEST_PAUSE"
_received: int | None = None
_deferring = False


def _handler(signum: int, frame: FrameType | None) -> None:
    global _received
    _received = _received or signum
    if not _deferring:
        raise KeyboardInterrupt


def _exit_at_once(signum: int, frame: FrameType | None) -> None:
    print("rltab: interrupted", file=sys.stderr, flush=True)
    os._exit(128 + signum)


def guard_start_up() -> None:
    """While the command's own modules import, a signal ends the process at once (130 or 143): nothing has
    been started that needs saving, and Python's traceback from inside an import would only be noise."""
    signal.signal(signal.SIGINT, _exit_at_once)
    signal.signal(signal.SIGTERM, _exit_at_once)


def install() -> None:
    """Make SIGTERM (``kill``, a container stop, a scheduler's pre-emption) behave like Ctrl-C."""
    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)


def received() -> int | None:
    """The first signal received, if any."""
    return _received


def exit_status() -> int:
    """The shell's convention: 128 + the signal's number (130 for SIGINT, 143 for SIGTERM)."""
    return 128 + (_received or signal.SIGINT)


@contextmanager
def deferred() -> Iterator[None]:
    """Signals that arrive inside are remembered, not raised: what is being saved is saved whole."""
    global _deferring
    outer, _deferring = _deferring, True
    try:
        yield
    finally:
        _deferring = outer


def pause_for_test(stage: str) -> None:
    """Test hook: with ``RLTAB_TEST_PAUSE=<stage>``, print ``rltab-test: at <stage>`` and wait there (up to a
    minute) for a signal, so a test can interrupt that exact stage without guessing a delay."""
    if os.environ.get(TEST_PAUSE_VARIABLE) != stage:
        return
    print(f"rltab-test: at {stage}", file=sys.stderr, flush=True)
    deadline = time.monotonic() + 60
    while _received is None and time.monotonic() < deadline:
        time.sleep(0.01)
