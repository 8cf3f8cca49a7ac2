"""``rltab view``: open runs' recordings in the Rerun viewer, natively or, without a display, in a browser.

The native viewer needs a display (on Linux, X11 or Wayland). Without one, the web viewer bundled with the
rerun-sdk wheel is served on 127.0.0.1 (another address only with ``--bind``), the recordings beside it over
HTTP, and the URL to open is printed: from another machine, forward both ports over SSH. Several runs open as
several recordings of the one ``rltab`` application, so one layout shows each in turn. Ctrl-C stops the viewer.
"""

from __future__ import annotations

import errno
import ipaddress
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from socketserver import TCPServer
from urllib.parse import quote, unquote_to_bytes, urlsplit

from rltab.errors import RltabError
from rltab.rundir import PARTIAL

WEB_PORT = 9090  # the web viewer's page (rerun's default)
DATA_PORT = 9876  # the recordings the page loads (rerun's gRPC port, which users may have forwarded)
START_TIMEOUT = 60.0  # seconds to wait for the web viewer to report its address
HOSTING = re.compile(r"Hosting a web-viewer at http://(?:\[[^\]]*\]|[^\s:/]+):(\d+)")  # [::] too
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


RRD_MAGIC = b"RRF2"  # the first bytes of every .rrd file rerun-sdk 0.41 writes (its stream header)


def recording_paths(targets: Sequence[str]) -> list[Path]:
    """The ``.rrd`` file of each run directory or file given; a one-line error for anything else."""
    paths = []
    for target in targets:
        path = Path(target)
        if path.is_dir():
            path = path / "recording.rrd"
            if not path.is_file() and path.with_name(path.name + PARTIAL).is_file():
                raise ViewError(
                    f"{target}: no recording.rrd in this run directory: the run did not finish (it was killed, or is "
                    f"still running); what it recorded so far is in {path.name}{PARTIAL}"
                )
            if not path.is_file():
                raise ViewError(f"{target}: no recording.rrd in this run directory (was it run with --no-rerun?)")
        elif not path.is_file():
            raise ViewError(f"{target}: no such run directory or file")
        elif path.suffix != ".rrd":
            raise ViewError(f"{target}: not a Rerun recording (expected a run directory or a .rrd file)")
        with path.open("rb") as file:
            header = file.read(len(RRD_MAGIC))
        if header != RRD_MAGIC:
            raise ViewError(f"{target}: not a Rerun recording (it does not start with the .rrd header {RRD_MAGIC!r})")
        paths.append(path)
    return paths


def native_command(paths: Sequence[Path], bind: str = "127.0.0.1") -> list[str]:
    """The command line of the native viewer on ``paths``. The viewer also serves gRPC (port 9876), on every
    interface unless told: it listens on ``bind``, loopback by default, as the web viewer does."""
    return [*rerun_executable(), "--bind", bind, *map(str, paths)]


def web_command(data_urls: Sequence[str], bind: str, web_port: int) -> list[str]:
    """The command line that serves the web viewer's page on ``bind`` (port 0 picks a free one) for recordings
    the page loads from ``data_urls``.

    Given URLs it can load itself, ``rerun --serve-web`` hosts only the page. Given files, it would also load them
    into a gRPC server for the page, and that server spins one core for as long as it runs (rerun 0.41).
    """
    return [*rerun_executable(), "--serve-web", "--bind", bind, "--web-viewer-port", str(web_port), *data_urls]


def viewer_url(host: str, web_port: int, data_urls: Sequence[str]) -> str:
    """The page to open: the web viewer, told where to load each recording from."""
    query = "&".join(f"url={quote(url, safe='')}" for url in data_urls)
    return f"http://{_url_host(host)}:{web_port}/?{query}"


def _url_host(host: str) -> str:
    """The host to put in a URL for a browser on this machine, for a server bound to ``host`` (IPv6 bracketed)."""
    address = "127.0.0.1" if host in ("0.0.0.0", "::", "") else host
    return f"[{address}]" if ":" in address else address


class _RecordingServer(ThreadingHTTPServer):
    """Serves exactly the recordings it is given, each at ``/<n>/<file name>``, over HTTP."""

    daemon_threads = True

    def __init__(self, bind: str, port: int, paths: Sequence[Path]) -> None:
        self.address_family = socket.AF_INET6 if ":" in bind else socket.AF_INET
        self.routes = [f"/{n}/{quote(os.fsencode(path.name))}" for n, path in enumerate(paths)]  # any file name
        self.files = {unquote_to_bytes(route): path for route, path in zip(self.routes, paths)}
        self.viewer_port: int | None = None  # the web viewer's page: the one origin allowed to read the recordings
        self.loopback_only = _is_loopback(bind)  # then a request must name this machine (no DNS rebinding)
        super().__init__((bind, port), _RecordingHandler)

    def server_bind(self) -> None:
        """Bind without http.server's reverse lookup of the address's name, which waits on DNS (for nothing)."""
        TCPServer.server_bind(self)
        self.server_name, self.server_port = str(self.server_address[0]), self.server_address[1]

    def urls(self, host: str) -> list[str]:
        return [f"http://{_url_host(host)}:{self.server_address[1]}{route}" for route in self.routes]

    def stop(self) -> None:
        """Stop serving (``serve_forever`` returns) and close the socket."""
        self.shutdown()
        self.server_close()

    def handle_error(self, request: object, client_address: object) -> None:
        """A browser that closes the page mid-download is no error worth a traceback on rltab's terminal."""
        if not isinstance(sys.exc_info()[1], ConnectionError):
            super().handle_error(request, client_address)


def _is_loopback(host: str | None) -> bool:
    """Whether ``host`` (a name or an address, IPv6 with or without brackets) is this machine's loopback."""
    host = (host or "").strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class _RecordingHandler(BaseHTTPRequestHandler):
    """GET or HEAD of one served recording, readable from the viewer's page (another port: another origin) and
    from no other web page: another page the browser has open gets no CORS header. Served on loopback, a request
    must name this machine as its host, so a site that rebinds its name to 127.0.0.1 gets nothing."""

    server: _RecordingServer

    def do_GET(self) -> None:  # noqa: N802 (http.server's name)
        self._send(body=True)

    def do_HEAD(self) -> None:  # noqa: N802
        self._send(body=False)

    def _send(self, body: bool) -> None:
        if self.server.loopback_only and not _is_loopback(self._host()):
            self.send_error(403)
            return
        path = self.server.files.get(unquote_to_bytes(urlsplit(self.path).path))
        try:
            file = path.open("rb") if path else None
        except OSError:
            file = None
        if file is None:
            self.send_error(404)
            return
        with file:
            self.send_response(200)
            self.send_header("Content-Type", "application/octet-stream")
            self.send_header("Content-Length", str(os.fstat(file.fileno()).st_size))
            origin = self.headers.get("Origin")
            if origin is not None and self._from_viewer(origin):
                self.send_header("Access-Control-Allow-Origin", origin)
            self.send_header("Vary", "Origin")
            self.end_headers()
            if body:
                shutil.copyfileobj(file, self.wfile)

    def _host(self) -> str | None:
        """The host name or address the request was sent to (its Host header, without the port)."""
        try:
            return urlsplit(f"//{self.headers.get('Host', '')}").hostname
        except ValueError:  # a malformed Host header
            return None

    def _from_viewer(self, origin: str) -> bool:
        """Whether ``origin`` is the viewer's page: its port, on this machine's loopback (a tunnel's localhost
        too) or on the host this request was sent to (a viewer served on another address)."""
        try:
            parts = urlsplit(origin)
            port, host = parts.port, parts.hostname
        except ValueError:  # a malformed Origin header
            return False
        if parts.scheme != "http" or port is None or port != self.server.viewer_port:
            return False
        return _is_loopback(host) or (host is not None and host == self._host())

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002 (http.server's signature)
        """Quiet: the terminal shows rltab's own lines only."""


@dataclass
class WebViewer:
    """A running web viewer: the ``rerun --serve-web`` process hosting the page, the server of the recordings it
    loads, and the URL to open."""

    process: subprocess.Popen[str]
    data: _RecordingServer
    url: str
    web_port: int

    @property
    def data_port(self) -> int:
        return self.data.server_address[1]

    def stop(self, timeout: float = 10.0) -> None:
        """Stop both servers. The ``rerun`` script runs the viewer binary as a child, so its whole process group
        is terminated, then killed if it lingers."""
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
        self.data.stop()

    def __enter__(self) -> WebViewer:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()


def serve_web(
    paths: Sequence[Path], bind: str = "127.0.0.1", web_port: int = WEB_PORT, data_port: int = DATA_PORT
) -> WebViewer:
    """Serve ``paths`` on ``data_port`` and the web viewer's page on ``web_port``, and wait until the viewer
    reports its port (its output is then drained). Whatever goes wrong on the way, Ctrl-C included, stops
    both servers."""
    try:
        data = _RecordingServer(bind, data_port, paths)
    except OSError as error:
        busy = "; --data-port 0 picks a free one" if error.errno == errno.EADDRINUSE else ""
        raise ViewError(f"cannot serve the recordings on {bind}:{data_port}: {error.strerror or error}{busy}") from None
    threading.Thread(target=data.serve_forever, name="rltab-view-data", daemon=True).start()
    urls = data.urls(bind)
    command = web_command(urls, bind, web_port)
    try:
        process = subprocess.Popen(
            command,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            encoding="utf-8",
            errors="replace",
            start_new_session=True,  # a group of its own, stopped as one (and Ctrl-C reaches only rltab)
        )
    except BaseException:
        data.stop()
        raise
    viewer = WebViewer(process, data, "", 0)
    try:
        port, lines = _hosting_port(process)
    except BaseException:
        viewer.stop()
        raise
    if port is None:
        viewer.stop()
        detail = next((line for line in reversed(lines) if "error" in line.lower()), lines[-1] if lines else "")
        busy = "; --port 0 picks a free one" if "address already in use" in detail.lower() else ""
        raise ViewError(f"the Rerun web viewer did not start ({detail or 'no output'}): {' '.join(command)}{busy}")
    viewer.url, viewer.web_port = viewer_url(bind, port, urls), port
    data.viewer_port = port
    return viewer


def _hosting_port(process: subprocess.Popen[str]) -> tuple[int | None, list[str]]:
    """The page's port once ``rerun --serve-web`` prints it (None if it ends or takes too long first), and the
    lines it printed until then; the rest of its output is drained, so that it never blocks on a full pipe."""
    found: list[int] = []
    lines: list[str] = []
    ready = threading.Event()

    def read() -> None:
        for raw in process.stdout:  # type: ignore[union-attr]
            line = ANSI.sub("", raw).strip()
            if not ready.is_set():
                lines.append(line)
                match = HOSTING.search(line)
                if match:
                    found.append(int(match.group(1)))
                    ready.set()
        ready.set()  # the process ended

    threading.Thread(target=read, daemon=True).start()
    ready.wait(START_TIMEOUT)
    return (found[0] if found else None), lines


def _bind_address(bind: str) -> str:
    """``bind`` as the IP address rerun's ``--bind`` takes (``localhost`` is 127.0.0.1); a one-line error for a
    host name, which rerun would refuse with its own usage message."""
    if bind == "localhost":
        return "127.0.0.1"
    try:
        return str(ipaddress.ip_address(bind))
    except ValueError:
        raise ViewError(f"--bind: got {bind!r}; allowed: an IP address, such as 127.0.0.1 or 0.0.0.0") from None


def run_view(
    targets: Sequence[str],
    web: bool | None = None,
    bind: str = "127.0.0.1",
    web_port: int = WEB_PORT,
    data_port: int = DATA_PORT,
) -> int:
    """The whole ``view`` command: native viewer with a display (unless ``web``), else the web viewer until
    Ctrl-C. Returns the exit status."""
    paths = recording_paths(targets)
    bind = _bind_address(bind)
    if web is None:
        web = not has_display()
    elif not web and not has_display():
        raise ViewError("--native: no display for a viewer window (DISPLAY or WAYLAND_DISPLAY is unset); use --web")
    if not web:
        try:
            return subprocess.run(native_command(paths, bind)).returncode
        except KeyboardInterrupt:
            return 0
    with serve_web(paths, bind, web_port, data_port) as viewer:
        print(f"Serving the Rerun web viewer on {bind} ({len(paths)} recording{'s' * (len(paths) > 1)}).")
        print(f"Open {viewer.url}")
        if _is_loopback(bind):
            print(
                f"From another machine: ssh -L {viewer.web_port}:localhost:{viewer.web_port} "
                f"-L {viewer.data_port}:localhost:{viewer.data_port} <this host>, then open the same URL there."
            )
        print("Press Ctrl-C to stop.", flush=True)
        try:
            viewer.process.wait()
        except KeyboardInterrupt:
            print("\nViewer stopped.")
            return 0
    return viewer.process.returncode or 0
