"""Suite-wide pytest settings."""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# The files that take longest (a real browser, two numba compiles, many real processes, PostgreSQL and Ray
# servers, statistical tests), longest first, are handed out before the others (``--no-loadscope-reorder``:
# xdist would otherwise start with the files of most tests), so that the workers finish together.
LONGEST_FIRST = (
    "test_view.py",
    "test_kernel_cache.py",
    "test_hardening.py",
    "test_scaleout.py",
    "test_cli_solve.py",
    "test_algorithms.py",
    "test_cli_train.py",
    "test_model_free.py",
    "test_masks.py",
    "test_tune.py",
)


def _rank(item: pytest.Item) -> int:
    name = item.path.name
    return LONGEST_FIRST.index(name) if name in LONGEST_FIRST else len(LONGEST_FIRST)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    items.sort(key=_rank)


def run_here(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    """``rltab ARGS`` run by the command line's own ``main`` in this process, its output captured: what a real
    process would print and exit with, without importing torch and SB3 again for every command. Tests of what
    only a process shows (signals, imports, exit at start-up) use real processes."""
    from rltab.cli import main

    out, err = io.StringIO(), io.StringIO()
    previous = Path.cwd()
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                status = main(list(args))
            except SystemExit as exit_:  # argparse's usage errors
                status = exit_.code if isinstance(exit_.code, int) else 1
    finally:
        os.chdir(previous)
    return subprocess.CompletedProcess(["rltab", *args], status, out.getvalue(), err.getvalue())


@pytest.fixture(scope="session")
def rltab_here():
    """``run_here``: the command line run in this process."""
    return run_here
