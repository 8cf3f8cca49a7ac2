"""Suite-wide pytest settings."""

from __future__ import annotations

import contextlib
import gc
import io
import os
import signal
import subprocess
import sys
import warnings
from pathlib import Path
from typing import TextIO

import pytest

ROOT = Path(__file__).resolve().parent.parent

# With PYTHONDONTWRITEBYTECODE set (many containers and CI images set it), each of the suite's ~70 Python processes
# would compile rltab's modules again and every pytest worker would rewrite the assertions of every test file again:
# about 15% of the suite's CPU time. Its intent is kept (nothing is written into the source tree): the suite's
# processes share bytecode under a cache prefix in the user's own cache directory (not the shared temp directory,
# where anyone could plant files), for this run and the next. Set before the test modules are imported, and
# inherited by the xdist workers and every command the tests start.
if sys.dont_write_bytecode and not sys.pycache_prefix:
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "rltab" / "test-bytecode"
    sys.pycache_prefix = os.environ["PYTHONPYCACHEPREFIX"] = str(cache)
    sys.dont_write_bytecode = False
    os.environ.pop("PYTHONDONTWRITEBYTECODE", None)

# The files that take longest (many real processes, statistical tests, a real browser, a numba compile,
# PostgreSQL and Ray servers), longest first, are handed out before the others (``--no-loadscope-reorder``: xdist
# would otherwise start with the files of most tests), so that the workers finish together.
LONGEST_FIRST = (
    "test_hardening.py",
    "test_algorithms.py",
    "test_view.py",
    "test_kernel_cache.py",
    "test_scaleout.py",
    "test_cli_solve.py",
    "test_cli_train.py",
    "test_tune.py",
    "test_readme.py",
    "test_sb3_spaces.py",
    "test_budgets.py",
    "test_masks.py",
    "test_recording.py",
    "test_model_free.py",
    "test_core.py",
)


def _rank(item: pytest.Item) -> int:
    name = item.path.name
    return LONGEST_FIRST.index(name) if name in LONGEST_FIRST else len(LONGEST_FIRST)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    items.sort(key=_rank)


def run_here(*args: str, cwd: Path = ROOT, stdout: TextIO | None = None) -> subprocess.CompletedProcess:
    """``rltab ARGS`` run by the command line's own ``main`` in this process, its output captured and its warnings
    printed there under Python's default filters (pytest would record them instead): what a process prints and
    exits with, without importing torch and SB3 again for every command. The handlers, formatter and working
    directory the command changes are put back. What only a real process shows needs one: signals, the modules a
    command imports (``env.import`` included: a module loaded here already is not imported again), output written
    by native code, and a command that hangs (nothing here times out). ``stdout``: write the output there instead
    (it is then not captured)."""
    from rltab import signals
    from rltab.cli import main

    out, err = io.StringIO(), io.StringIO()
    previous_dir, formatwarning = Path.cwd(), warnings.formatwarning
    handlers = {signum: signal.getsignal(signum) for signum in signals.HELD}
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(stdout or out), contextlib.redirect_stderr(err), warnings.catch_warnings():
            warnings.resetwarnings()
            for category in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
                warnings.simplefilter("ignore", category)
            warnings.showwarning = _print_warning
            try:
                status = main(list(args))
            except SystemExit as exit_:  # argparse's usage errors
                status = _exit_status(exit_.code)
    finally:
        os.chdir(previous_dir)
        warnings.formatwarning = formatwarning
        for signum, handler in handlers.items():
            signal.signal(signum, handler)
        signals._received = None  # a signal that reached this command is not the next one's
        gc.unfreeze()  # the command froze what was alive (rltab.startup): the test process collects it again
    return subprocess.CompletedProcess(["rltab", *args], status, out.getvalue(), err.getvalue())


def _print_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: object = None,
    line: str | None = None,
) -> None:
    """A warning as a process prints it: formatted by ``warnings.formatwarning``, on (the captured) stderr."""
    sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))


def _exit_status(code: object) -> int:
    """The exit status of ``SystemExit(code)``, as the interpreter sets it (a message goes to stderr)."""
    if code is None or isinstance(code, int):
        return code or 0
    print(code, file=sys.stderr)
    return 1
