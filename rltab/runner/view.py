"""``rltab view``: open runs' recordings in the Rerun viewer, natively or, without a display, in a browser.

The native viewer needs a display (on Linux, X11 or Wayland). Without one, the web viewer bundled with the
rerun-sdk wheel is served on 127.0.0.1 (another address only with ``--bind``), and the URL to open is printed:
from another machine, forward both ports over SSH. Several runs open as several recordings of the one ``rltab``
application, so one layout shows each in turn. Ctrl-C stops the viewer.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

from rltab.errors import RltabError

WEB_PORT = 9090  # the web viewer's page (rerun's default)
GRPC_PORT = 9876  # the data the page loads (rerun's default)
START_TIMEOUT = 60.0  # seconds to wait for the web viewer to report its address
HOSTING = re.compile(r"Hosting a web-viewer at http://[^\s:]+:(\d+)")
LISTENING = re.compile(r"Listening for gRPC connections on [^\s]*:(\d+)")
ANSI = re.compile(r"\x1b\[[0-9;]*m")


class ViewError(RltabError):
    """A run or recording that cannot be opened, or a viewer that does not start."""


def has_display(environ: Mapping[str, str] | None = None, platform: str | None = None) -> bool:
    """Whether a native viewer window can open (on Linux it needs X11 or Wayland)."""
    environ = os.environ if environ is None else environ
    if not (platform or sys.platform).startswith("linux"):
        return True
    return any(environ.get(name) for name in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"))


def rerun_executable() -> list[str]:
    """The ``rerun`` CLI bundled with rerun-sdk: beside the interpreter, on PATH, or ``python -m rerun``."""
    beside = Path(sys.executable).with_name("rerun")
    if beside.exists():
        return [str(beside)]
    found = shutil.which("rerun")
    return [found] if found else [sys.executable, "-m", "rerun"]


def recording_paths(targets: Sequence[str]) -> list[Path]:
    """The ``.rrd`` file of each run directory or file given; a one-line error for anything else."""
    paths = []
    for target in targets:
        path = Path(target)
        if path.is_dir():
            path = path / "recording.rrd"
            if not path.is_file():
                raise ViewError(f"{target}: no recording.rrd in this run directory (was it run with --no-rerun?)")
        elif not path.is_file():
            raise ViewError(f"{target}: no such run directory or file")
        elif path.suffix != ".rrd":
            raise ViewError(f"{target}: not a Rerun recording (expected a run directory or a .rrd file)")
        paths.append(path)
    return paths


def native_command(paths: Sequence[Path]) -> list[str]:
    """The command line of the native viewer on ``paths``."""
    return [*rerun_executable(), *map(str, paths)]


def web_command(paths: Sequence[Path], bind: str, web_port: int, grpc_port: int) -> list[str]:
    """The command line that serves the web viewer (page and data) on ``bind``; port 0 picks a free one."""
    ports = ["--web-viewer-port", str(web_port), "--port", str(grpc_port)]
    return [*rerun_executable(), "--serve-web", "--bind", bind, *ports, *map(str, paths)]


def viewer_url(host: str, web_port: int, grpc_port: int) -> str:
    """The page to open: the web viewer, told where to load the data from."""
    if host in ("0.0.0.0", "::", ""):
        host = "127.0.0.1"
    data = quote(f"rerun+http://{host}:{grpc_port}/proxy", safe="")
    return f"http://{host}:{web_port}/?url={data}"


@dataclass
class WebViewer:
    """A running web viewer: the ``rerun --serve-web`` process and the URL to open."""

    process: subprocess.Popen[str]
    url: str
    web_port: int
    grpc_port: int

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the server and everything it started (the ``rerun`` script runs the viewer binary as a child):
        its whole process group is terminated, then killed if it lingers."""
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(self.process.pid, sig)
            except ProcessLookupError:
                break
            try:
                self.process.wait(timeout)
                os.killpg(self.process.pid, signal.SIGTERM)  # a child left behind by the script
            except (subprocess.TimeoutExpired, ProcessLookupError):
                continue
            break
        self.process.wait()

    def __enter__(self) -> WebViewer:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()


def serve_web(
    paths: Sequence[Path], bind: str = "127.0.0.1", web_port: int = WEB_PORT, grpc_port: int = GRPC_PORT
) -> WebViewer:
    """Start the web viewer on ``paths`` and wait until it reports both ports (its output is then drained)."""
    command = web_command(paths, bind, web_port, grpc_port)
    process = subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        encoding="utf-8",
        errors="replace",
        start_new_session=True,  # a group of its own, stopped as one (and Ctrl-C reaches only rltab)
    )
    assert process.stdout is not None
    found: dict[str, int] = {}
    lines: list[str] = []
    ready = threading.Event()

    def read() -> None:
        for raw in process.stdout:  # type: ignore[union-attr]
            line = ANSI.sub("", raw).strip()
            if not ready.is_set():
                lines.append(line)
                for key, pattern in (("web", HOSTING), ("grpc", LISTENING)):
                    match = pattern.search(line)
                    if match:
                        found[key] = int(match.group(1))
                if len(found) == 2:
                    ready.set()
        ready.set()  # the process ended

    threading.Thread(target=read, daemon=True).start()
    ready.wait(START_TIMEOUT)
    if len(found) < 2:
        viewer = WebViewer(process, "", 0, 0)
        viewer.stop()
        detail = next((line for line in reversed(lines) if "error" in line.lower()), lines[-1] if lines else "")
        raise ViewError(f"the Rerun web viewer did not start ({detail or 'no output'}): {' '.join(command)}")
    url = viewer_url(bind, found["web"], found["grpc"])
    return WebViewer(process, url, found["web"], found["grpc"])


def run_view(
    targets: Sequence[str],
    web: bool | None = None,
    bind: str = "127.0.0.1",
    web_port: int = WEB_PORT,
    grpc_port: int = GRPC_PORT,
) -> int:
    """The whole ``view`` command: native viewer with a display (unless ``web``), else the web viewer until
    Ctrl-C. Returns the exit status."""
    paths = recording_paths(targets)
    if web is None:
        web = not has_display()
    if not web:
        try:
            return subprocess.run(native_command(paths)).returncode
        except KeyboardInterrupt:
            return 0
    with serve_web(paths, bind, web_port, grpc_port) as viewer:
        print(f"Serving the Rerun web viewer on {bind} ({len(paths)} recording{'s' * (len(paths) > 1)}).")
        print(f"Open {viewer.url}")
        if bind in ("127.0.0.1", "localhost", "::1"):
            print(
                f"From another machine: ssh -L {viewer.web_port}:localhost:{viewer.web_port} "
                f"-L {viewer.grpc_port}:localhost:{viewer.grpc_port} <this host>, then open the same URL there."
            )
        print("Press Ctrl-C to stop.", flush=True)
        try:
            viewer.process.wait()
        except KeyboardInterrupt:
            print("\nViewer stopped.")
            return 0
    return viewer.process.returncode or 0
