"""SIGINT and SIGTERM stop a run the same way (a ``KeyboardInterrupt``), and never cut a save short.

``install`` is called once by the command line. Inside ``deferred()`` a signal is remembered instead of raised,
so the files being written are written whole; the command then exits with ``exit_status()`` (130 after SIGINT,
143 after SIGTERM). ``held()`` keeps any Python-level handler of these signals out of a block of compiled code.
Inside ``abandoning()`` (a second signal, while a sweep or a tune waits for its running jobs) the jobs of this
process stop at their next chunk of episodes and raise ``Abandoned``.
"""

from __future__ import annotations

import _imp
import _signal
import contextlib
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from types import FrameType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # concurrent.futures imports logging: not for every start-up (rltab --help)
    from concurrent.futures import Future

TEST_PAUSE_VARIABLE = "RLTAB_TEST_PAUSE"
HELD = (signal.SIGINT, signal.SIGTERM)
IMPORT_RETRY_SECONDS = 0.001  # a signal that arrives during an import is raised again after this
POLL_SECONDS = 0.1  # how often ``wait`` wakes up to let Python handle a signal another thread caught
IMPORTLIB = ("<frozen importlib._bootstrap>", "<frozen importlib._bootstrap_external>")
_received: int | None = None
_deferring = False
_again: queue.SimpleQueue[int] = queue.SimpleQueue()  # signals put back (``put`` may be called in a handler)
_sender: threading.Thread | None = None  # sends them again (``_send_again``)
_abandon = threading.Event()  # set inside ``abandoning()``: the running jobs stop, unfinished


def _handler(signum: int, frame: FrameType | None) -> None:
    global _received
    _received = _received or signum
    if _deferring:
        return
    if _imp.lock_held() or _in_import(frame):
        # A KeyboardInterrupt inside importlib can leave its locks held, and the next import of another thread (a
        # study's worker, say) then waits for ever: the signal comes back a moment later, once the import is done.
        # (A signal on the heels of one being put back lands in this handler: it is put back too.)
        _again.put(signum)
        return
    raise KeyboardInterrupt


def _in_import(frame: FrameType | None) -> bool:
    """Whether ``frame`` is importlib's, or this handler's with a signal on the heels of one it puts back."""
    return frame is not None and (frame.f_code.co_filename in IMPORTLIB or frame.f_code is _handler.__code__)


def _send_again() -> None:
    """The thread that sends the signals ``_handler`` puts back, each a moment later."""
    while True:
        signum = _again.get()
        time.sleep(IMPORT_RETRY_SECONDS)
        os.kill(os.getpid(), signum)


def _exit_at_once(signum: int, frame: FrameType | None) -> None:
    for stream in (sys.stdout, sys.stderr):  # what was printed stays printed (unless the signal cut a write short:
        with contextlib.suppress(Exception):  # Python refuses a write inside another to the same stream)
            stream.flush()
    with contextlib.suppress(OSError):  # stderr closed, or a pipe nobody reads: exit all the same
        os.write(2, b"rltab: interrupted\n")  # below Python's stderr, which may be mid-write
    os._exit(128 + signum)


def exit_at_once_on_signal() -> None:
    """From now on a signal ends the process at once (130 or 143). While the command's own modules import,
    nothing has been started that needs saving, and once the command is done everything is saved; Python's
    traceback from inside an import, or from the interpreter's shut-down, would only be noise."""
    signal.signal(signal.SIGINT, _exit_at_once)
    signal.signal(signal.SIGTERM, _exit_at_once)


def install() -> None:
    """Make SIGTERM (``kill``, a container stop, a scheduler's pre-emption) behave like Ctrl-C."""
    global _sender
    if _sender is None:  # one sender for the process, however often a command runs in it
        _sender = threading.Thread(target=_send_again, name="rltab-signals", daemon=True)
        _sender.start()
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


def wait(
    futures: Iterable[Future[Any]], timeout: float | None = None, return_when: str = "ALL_COMPLETED"
) -> tuple[set[Future[Any]], set[Future[Any]]]:
    """``concurrent.futures.wait`` that wakes up every ``POLL_SECONDS``. The kernel may hand a signal to any thread,
    and Python runs its handler only once the main thread runs Python code again: a wait without a timeout would
    leave a Ctrl-C unseen until a job finishes (minutes for a long one)."""
    from concurrent.futures import FIRST_COMPLETED, FIRST_EXCEPTION
    from concurrent.futures import wait as futures_wait

    deadline = None if timeout is None else time.monotonic() + timeout
    while True:
        left = POLL_SECONDS if deadline is None else min(POLL_SECONDS, max(0.0, deadline - time.monotonic()))
        done, pending = futures_wait(futures, timeout=left, return_when=return_when)
        over = deadline is not None and time.monotonic() >= deadline
        first = return_when == FIRST_COMPLETED and done
        failed = return_when == FIRST_EXCEPTION and any(not f.cancelled() and f.exception() for f in done)
        if not pending or first or failed or over:
            return done, pending


class Abandoned(Exception):
    """A job stopped before it finished: the command gave up on its running jobs (``abandoning()``)."""


@contextmanager
def abandoning() -> Iterator[None]:
    """Give up on the running jobs: inside, each stops at its next chunk of episodes (``check_abandoned``)."""
    _abandon.set()
    try:
        yield
    finally:
        _abandon.clear()


def check_abandoned() -> None:
    """Called by a job between chunks: raise ``Abandoned`` inside ``abandoning()``."""
    if _abandon.is_set():
        raise Abandoned


class _Held:
    """``held()``: while inside, the signals go to ``_arrive``; on leaving, their own handlers get them."""

    __slots__ = ("active", "arrived", "handlers")

    def __enter__(self) -> None:
        self.handlers: list[tuple[int, Callable]] = []
        self.arrived: list[tuple[int, FrameType | None]] = []
        self.active = True
        if threading.current_thread() is threading.main_thread():
            # ``_signal``: the C functions behind ``signal.signal`` and ``getsignal``, which add an enum conversion
            # costing ~5 µs a call (a ValueError for every function handler); this runs once per compiled chunk.
            try:
                for signum in HELD:
                    handler = _signal.getsignal(signum)
                    if callable(handler):
                        self.handlers.append((signum, handler))
                        _signal.signal(signum, self._arrive)
            except BaseException:  # the other signal's own handler raised between the two swaps: no block
                self.__exit__()
                raise

    def _arrive(self, signum: int, frame: FrameType | None) -> None:
        if self.active:
            self.arrived.append((signum, frame))
            return
        # Left in place by a signal that cut ``__exit__`` short: put the own handler back and pass the signal on.
        handler = dict(self.handlers)[signum]
        _signal.signal(signum, handler)
        handler(signum, frame)

    def __exit__(self, *exc_info: object) -> None:
        self.active = False
        for signum, handler in self.handlers:
            _signal.signal(signum, handler)
        for signum, frame in self.arrived:
            dict(self.handlers)[signum](signum, frame)


def held() -> _Held:
    """The Python handlers of SIGINT and SIGTERM (rltab's, or Python's own raising ``KeyboardInterrupt``) run when
    the block ends, not inside it.

    Calling a numba function with a ``np.random.Generator`` runs Python code (numba unboxes the generator through
    ``ctypes.cast`` and does not check the result): a ``KeyboardInterrupt`` raised there crashes the process with
    SIGSEGV. Handlers run in the main thread only, so in any other thread there is nothing to hold.
    """
    return _Held()


def pause_for_test(stage: str) -> None:
    """Test hook: with ``RLTAB_TEST_PAUSE=<stage>``, print ``rltab-test: at <stage>`` and wait there (up to a
    minute) for a signal, so a test can interrupt that exact stage without guessing a delay."""
    if os.environ.get(TEST_PAUSE_VARIABLE) != stage:
        return
    print(f"rltab-test: at {stage}", file=sys.stderr, flush=True)
    deadline = time.monotonic() + 60
    while _received is None and time.monotonic() < deadline:
        time.sleep(0.01)
