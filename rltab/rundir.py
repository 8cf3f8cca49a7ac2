"""Run directories: one per run, never reused, holding config.yaml, summary.json and the artefacts."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import yaml

from rltab.errors import RltabError


def check_out(out: str | None) -> None:
    """Refuse an ``--out`` that is a file or a non-empty directory; commands call this before any heavy work."""
    if out is None:
        return
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise RltabError(f"--out {out}: is a file, not a directory; rltab never overwrites anything")
    if path.exists() and any(path.iterdir()):
        raise RltabError(f"--out {out}: already exists and is not empty; rltab never overwrites a run")


def create_run_dir(out: str | None, base: str, stem: str) -> Path:
    """Create ``out`` (which must not exist or be empty), or a fresh ``base/<stem>-<timestamp>``."""
    if out is not None:
        check_out(out)
        path = Path(out)
        try:
            path.mkdir(parents=True, exist_ok=path.is_dir())  # an empty directory is fine; a racing run is not
        except FileExistsError:
            raise RltabError(f"--out {out}: already exists; rltab never overwrites a run") from None
        except OSError as exc:
            raise RltabError(f"--out {out}: cannot create the run directory: {exc.strerror or exc}") from None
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
        return path
    raise RltabError(f"{root}: cannot find a free run directory name for {stem}-{stamp}")


def write_config(run_dir: Path, config: dict[str, Any]) -> None:
    (run_dir / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False, allow_unicode=True), encoding="utf-8")


def write_summary(run_dir: Path, summary: dict[str, Any]) -> None:
    """Write summary.json atomically, so an interrupted write never leaves half a file."""
    tmp = run_dir / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
    tmp.replace(run_dir / "summary.json")
