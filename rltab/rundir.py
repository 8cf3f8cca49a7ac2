"""Run directories: one per run, never reused, holding config.yaml, summary.json and the artefacts.

A run directory is claimed by creating its ``INCOMPLETE`` marker exclusively, so exactly one process wins it.
Every file is written under a temporary name and renamed; the marker is removed last, after summary.json (whose
``status`` is ``complete``, ``interrupted``, ``stopped`` or ``failed``). A directory that still holds the marker was
killed, ran out of disk or is still running.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

import yaml

from rltab import signals
from rltab.errors import RltabError, SaveError

INCOMPLETE = "INCOMPLETE"
MIN_FREE_BYTES = 1024**2  # with less, Rerun's rec.save() was seen to block for good (64 KiB free)
PARTIAL = ".partial"  # suffix of a file being written


def _claim(path: Path, what: str, created: bool) -> None:
    """Check the free space, then create the marker exclusively; refuse when another run got there first."""
    free = shutil.disk_usage(path).free
    if free < MIN_FREE_BYTES:
        if created:
            path.rmdir()
        raise RltabError(
            f"{what}: only {free / 1024**2:.2f} MiB free on its disk; a run needs {MIN_FREE_BYTES // 1024**2} MiB"
        )
    try:
        fd = os.open(path / INCOMPLETE, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        raise RltabError(f"{what}: another run has claimed this directory; rltab never overwrites a run") from None
    except OSError as exc:
        raise RltabError(f"{what}: cannot create the run directory: {exc.strerror or exc}") from None
    with os.fdopen(fd, "w") as marker:
        marker.write(f"rltab run started by process {os.getpid()}; it has not finished (or was killed)\n")
    if {p.name for p in path.iterdir()} != {INCOMPLETE}:  # a run finished here between our check and claim
        (path / INCOMPLETE).unlink()
        raise RltabError(f"{what}: already holds a run; rltab never overwrites a run")


def check_out(out: str | None) -> None:
    """Refuse an ``--out`` that is a file or a non-empty directory; commands call this before any heavy work."""
    if out is None:
        return
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise RltabError(f"--out {out}: is a file, not a directory; rltab never overwrites anything")
    if (path / INCOMPLETE).exists():
        raise RltabError(f"--out {out}: another run has claimed this directory; rltab never overwrites a run")
    if path.exists() and any(path.iterdir()):
        raise RltabError(f"--out {out}: already exists and is not empty; rltab never overwrites a run")


def create_run_dir(out: str | None, base: str, stem: str) -> Path:
    """Claim ``out`` (which must not exist or be empty), or a fresh ``base/<stem>-<timestamp>``."""
    if out is not None:
        check_out(out)
        path = Path(out)
        created = not path.exists()
        try:
            path.mkdir(parents=True, exist_ok=True)  # an empty directory is fine; the marker decides who wins
        except OSError as exc:
            raise RltabError(f"--out {out}: cannot create the run directory: {exc.strerror or exc}") from None
        _claim(path, f"--out {out}", created)
        return path
    stamp = time.strftime("%Y%m%d-%H%M%S")
    root = Path(base)
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RltabError(f"{root}: cannot create the runs directory: {exc.strerror or exc}") from None
    for attempt in range(1, 1000):
        path = root / (f"{stem}-{stamp}" if attempt == 1 else f"{stem}-{stamp}-{attempt}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        except OSError as exc:
            raise RltabError(f"{path}: cannot create the run directory: {exc.strerror or exc}") from None
        _claim(path, str(path), created=True)
        return path
    raise RltabError(f"{root}: cannot find a free run directory name for {stem}-{stamp}")


def remove_run_dir(run_dir: Path) -> None:
    """Take back a run directory that holds nothing worth keeping (refused or interrupted before any result)."""
    shutil.rmtree(run_dir, ignore_errors=True)


# stopped: by a limit (algo.max_states) or an env that broke its contract; failed: the env raised an exception
Status = Literal["complete", "interrupted", "stopped", "failed"]


def is_incomplete(run_dir: Path) -> bool:
    return (run_dir / INCOMPLETE).exists()


def _write(path: Path, text: str) -> None:
    """Write ``text`` under a temporary name, flush it to disk and rename it into place."""
    tmp = path.with_name(path.name + PARTIAL)
    with open(tmp, "w", encoding="utf-8") as file:
        file.write(text)
        file.flush()
        os.fsync(file.fileno())
    tmp.replace(path)


def save_error(run_dir: Path, exc: OSError) -> SaveError:
    """A write error (a full disk, a read-only directory) as one line; the run stays marked incomplete."""
    name = f" ({Path(exc.filename).name.removesuffix(PARTIAL)})" if exc.filename else ""
    return SaveError(f"{run_dir}: cannot save the run{name}: {exc.strerror or exc}; the run is marked {INCOMPLETE}")


@contextmanager
def saving(run_dir: Path) -> Iterator[None]:
    """Save files whole: signals wait until the block ends, and a write error is one line."""
    with signals.deferred():
        try:
            yield
        except OSError as exc:
            raise save_error(run_dir, exc) from None


def write_config(run_dir: Path, config: dict[str, Any]) -> None:
    write_yaml(run_dir / "config.yaml", config)


def write_yaml(path: Path, data: dict[str, Any]) -> None:
    """A YAML file of the run, written whole (signals wait, temporary name, then renamed)."""
    with saving(path.parent):
        _write(path, yaml.safe_dump(data, sort_keys=False, allow_unicode=True))


def _finite(value: Any, key: str, replaced: list[str]) -> Any:
    """``value`` with every non-finite float replaced by None (strict JSON has no Infinity or NaN)."""
    if isinstance(value, float) and not math.isfinite(value):
        replaced.append(key)
        return None
    if isinstance(value, dict):
        return {k: _finite(v, f"{key}.{k}" if key else str(k), replaced) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v, f"{key}[{i}]", replaced) for i, v in enumerate(value)]
    return value


def write_summary(run_dir: Path, summary: dict[str, Any], status: Status = "complete") -> None:
    """Write summary.json (strict JSON, with ``status``: complete, interrupted, stopped or failed), then remove
    the marker: the run's files are whole."""
    replaced: list[str] = []
    data = _finite({**summary, "status": status}, "", replaced)
    if replaced:
        data["non_finite"] = {"note": "these values were not finite numbers and are written as null", "keys": replaced}
    with saving(run_dir):
        _write(run_dir / "summary.json", json.dumps(data, indent=2, ensure_ascii=False, allow_nan=False) + "\n")
        (run_dir / INCOMPLETE).unlink(missing_ok=True)


def save_model(algorithm: Any, run_dir: Path) -> Path:
    """``algorithm.save`` to a temporary name, then rename it to model.zip."""
    partial, final = run_dir / f"model.zip{PARTIAL}", run_dir / "model.zip"
    with saving(run_dir):
        algorithm.save(partial)
        partial.replace(final)
    return final


def recording_path(run_dir: Path) -> Path:
    """Where a recording is written while the run lasts; ``check_recording`` moves it to recording.rrd."""
    return run_dir / f"recording.rrd{PARTIAL}"


def check_recording(run_dir: Path) -> Path:
    """Check that the closed recording reads back whole (a full disk can cut it short), then move it to
    recording.rrd; a broken one is a one-line error and the run stays marked incomplete."""
    from rerun.chunk import RrdReader

    partial = recording_path(run_dir)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            RrdReader(partial).store()
    except (RuntimeError, OSError) as exc:
        raise SaveError(
            f"{run_dir}: the recording could not be written whole ({exc}); the run is marked {INCOMPLETE}"
        ) from None
    final = run_dir / "recording.rrd"
    partial.replace(final)
    return final


def finish_recording(recorder: Any, run_dir: Path) -> Path:
    """Close a run's recording (which writes its footer) and check it."""
    with saving(run_dir):
        recorder.close()
        return check_recording(run_dir)
