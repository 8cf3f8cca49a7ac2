"""``rltab view``: which viewer it opens, the web viewer it serves on a headless machine, and its errors; and
``scripts/screenshots.py`` in a real browser (slow)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from urllib.parse import parse_qs, urlparse

import pytest

from rltab.cli import build_parser, main
from rltab.runner import view
from rltab.runner.view import (
    _bind_address,
    has_display,
    native_command,
    recording_paths,
    rerun_executable,
    serve_web,
)

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


@pytest.fixture(scope="module")
def solve_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("view") / "grid3"
    assert main(["solve", str(CONFIGS / "grid3.yaml"), "--out", str(out)]) == 0
    return out


def test_display_decides_the_viewer() -> None:
    assert has_display({"DISPLAY": ":0"}, "linux") and has_display({"WAYLAND_DISPLAY": "wayland-0"}, "linux")
    assert not has_display({}, "linux") and not has_display({"DISPLAY": ""}, "linux")
    assert has_display({}, "darwin")  # macOS and Windows always have a window system


def test_native_command_opens_every_recording(solve_run: Path) -> None:
    paths = recording_paths([str(solve_run), str(solve_run / "recording.rrd")])
    assert paths == [solve_run / "recording.rrd"] * 2
    assert native_command(paths) == [*rerun_executable(), "--bind", "127.0.0.1", str(paths[0]), str(paths[1])]


def test_view_bad_input_is_one_line(tmp_path: Path, solve_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "killed").mkdir()
    (tmp_path / "killed" / "recording.rrd.partial").write_bytes(b"RRF2")
    (tmp_path / "zip.rrd").write_bytes(b"PK\x03\x04 a zip archive named .rrd")
    (tmp_path / "nothing.rrd").write_bytes(b"")
    for target, message in (
        (tmp_path / "missing", "no such run directory or file"),
        (tmp_path / "empty", "no recording.rrd in this run directory (was it run with --no-rerun?)"),
        (
            tmp_path / "killed",
            "the run did not finish (it was killed, or is still running); what it recorded so "
            "far is in recording.rrd.partial",
        ),  # fmt: skip
        (solve_run / "summary.json", "not a Rerun recording"),
        (tmp_path / "zip.rrd", "not a Rerun recording (it does not start with the .rrd header b'RRF2')"),
        (tmp_path / "nothing.rrd", "not a Rerun recording (it does not start"),
    ):
        assert main(["view", str(target)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err and str(target) in err


def test_native_without_a_display_is_one_line_naming_web(
    solve_run: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--native`` where no window can open is refused before the viewer starts (which would print its own log
    and a winit error, and exit 1)."""
    monkeypatch.setattr(sys, "platform", "linux")
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(name, raising=False)
    assert main(["view", str(solve_run), "--native"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("rltab: error: --native: no display") and "--web" in err


def test_bind_takes_an_ip_address_or_localhost(solve_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """rerun's ``--bind`` takes IP addresses only: ``localhost`` is given as 127.0.0.1, a host name is refused in
    one line before a viewer starts."""
    assert _bind_address("localhost") == "127.0.0.1" and _bind_address("::1") == "::1"
    assert _bind_address("0.0.0.0") == "0.0.0.0"
    assert main(["view", str(solve_run), "--bind", "viewer.example"]) == 2
    err = capsys.readouterr().err
    assert err == "rltab: error: --bind: got 'viewer.example'; allowed: an IP address, such as 127.0.0.1 or 0.0.0.0\n"


def _get(url: str) -> tuple[int, bytes]:
    with urllib.request.urlopen(url, timeout=30) as response:
        return response.status, response.read()


def test_view_serves_the_web_viewer_on_loopback_without_a_display(solve_run: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    runs = [str(solve_run), str(solve_run / "recording.rrd")]
    command = [sys.executable, "-m", "rltab", "view", *runs, "--port", "0", "--data-port", "0"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        lines = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = process.stdout.readline()  # type: ignore[union-attr]
            assert line, f"rltab view ended early: {process.stderr.read()}"  # type: ignore[union-attr]
            lines.append(line)
            if line.startswith("Press Ctrl-C"):
                break
        url = next(line.split()[1] for line in lines if line.startswith("Open "))
        page = urlparse(url)
        assert page.hostname == "127.0.0.1" and page.port
        status, body = _get(url)
        assert status == 200 and b"Rerun" in body
        data = [urlparse(data_url) for data_url in parse_qs(page.query)["url"]]  # one per recording, in order
        assert [d.path for d in data] == ["/0/recording.rrd", "/1/recording.rrd"]
        assert {(d.scheme, d.hostname) for d in data} == {("http", "127.0.0.1")} and data[0].port != page.port
        assert "2 recordings" in lines[0] and f"-L {data[0].port}:localhost:{data[0].port}" in "".join(lines)
        viewer = f"http://localhost:{page.port}"  # the page, by any name (through an ssh tunnel: localhost)
        request = urllib.request.Request(data[1].geturl(), headers={"Origin": viewer})
        with urllib.request.urlopen(request, timeout=30) as response:
            assert response.headers["Access-Control-Allow-Origin"] == viewer  # the page is another origin
            assert response.read() == (solve_run / "recording.rrd").read_bytes()
        strangers = ("http://example.com", f"http://example.com:{page.port}", f"http://127.0.0.1:{page.port + 1}")
        for stranger in (*strangers, "null", "http://[bad"):  # another page, even on the viewer's port number
            request = urllib.request.Request(data[0].geturl(), headers={"Origin": stranger})
            with urllib.request.urlopen(request, timeout=30) as response:
                assert "Access-Control-Allow-Origin" not in response.headers and response.headers["Vary"] == "Origin"
        rebound = urllib.request.Request(data[0].geturl(), headers={"Host": f"attacker.example:{data[0].port}"})
        with pytest.raises(urllib.error.HTTPError, match="403"):  # a site whose name was rebound to 127.0.0.1
            urllib.request.urlopen(rebound, timeout=30)
        for other in ("/", "/0/summary.json", "/0/../summary.json", "/2/recording.rrd"):  # only what was given
            with pytest.raises(urllib.error.HTTPError, match="404"):
                _get(f"http://127.0.0.1:{data[0].port}{other}")
        process.send_signal(signal.SIGINT)  # what Ctrl-C sends
        assert process.wait(timeout=30) == 0
        assert "Viewer stopped." in process.stdout.read()  # type: ignore[union-attr]
        for port in (page.port, data[0].port):  # both servers went away with the command
            with pytest.raises(OSError):
                _get(f"http://127.0.0.1:{port}/")
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


def _has_ipv6() -> bool:
    try:
        with socket.socket(socket.AF_INET6) as probe:
            probe.bind(("::1", 0))
    except OSError:
        return False
    return True


@pytest.mark.parametrize("bind", ["::", "0.0.0.0", "::1"])  # rerun prints an IPv6 one as http://[::]:PORT
def test_the_web_viewer_opens_on_every_kind_of_address(solve_run: Path, bind: str) -> None:
    if ":" in bind and not _has_ipv6():
        pytest.skip("no IPv6 on this machine")
    with serve_web(recording_paths([str(solve_run)]), bind, 0, 0) as viewer:
        page = urlparse(viewer.url)
        assert page.hostname == ("::1" if bind == "::1" else "127.0.0.1") and _get(viewer.url)[0] == 200
        (data,) = parse_qs(page.query)["url"]
        assert _get(data) == (200, (solve_run / "recording.rrd").read_bytes())


@pytest.mark.parametrize("which", ["page", "data"])
def test_a_port_in_use_says_how_to_pick_a_free_one(solve_run: Path, which: str) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = taken.getsockname()[1]
        ports = (busy, 0) if which == "page" else (0, busy)
        with pytest.raises(view.ViewError) as caught, serve_web(recording_paths([str(solve_run)]), "127.0.0.1", *ports):
            pass
    flag = "--port" if which == "page" else "--data-port"
    assert str(caught.value).endswith(f"; {flag} 0 picks a free one") and str(busy) in str(caught.value)


def test_recordings_with_any_file_name_are_served(solve_run: Path, tmp_path: Path) -> None:
    named = tmp_path / "run 1 · é%.rrd"
    shutil.copyfile(solve_run / "recording.rrd", named)
    with serve_web([named], "127.0.0.1", 0, 0) as viewer:
        (data,) = parse_qs(urlparse(viewer.url).query)["url"]
        assert _get(data) == (200, named.read_bytes())
        assert _get(data.lower() + "?t=1") == (200, named.read_bytes())  # any case of %xx, a query string
        head = urllib.request.Request(data, method="HEAD")
        with urllib.request.urlopen(head, timeout=30) as response:
            assert int(response.headers["Content-Length"]) == named.stat().st_size and response.read() == b""


def test_serving_the_recordings_looks_up_no_host_name(solve_run: Path, monkeypatch) -> None:
    """http.server would ask DNS for the bound address's name: seconds where DNS is unreachable."""
    monkeypatch.setattr(socket, "getfqdn", lambda *args: pytest.fail("a host name lookup"))
    view._RecordingServer("127.0.0.1", 0, recording_paths([str(solve_run)])).server_close()


def test_ctrl_c_while_the_viewer_starts_stops_both_servers(solve_run: Path, monkeypatch) -> None:
    started = []

    def interrupted(process: subprocess.Popen[str]) -> None:  # Ctrl-C before rerun printed its port
        started.append(process)
        raise KeyboardInterrupt

    monkeypatch.setattr(view, "_hosting_port", interrupted)
    with pytest.raises(KeyboardInterrupt):
        serve_web(recording_paths([str(solve_run)]), "127.0.0.1", 0, 0)
    (process,) = started
    assert process.poll() is not None  # the rerun process is gone
    data = urlparse(process.args[-1])  # the recording's URL, the last argument
    with pytest.raises(urllib.error.URLError):  # and so is the server of the recordings
        _get(data.geturl())


def test_the_data_port_keeps_its_earlier_name() -> None:
    parser = build_parser()
    assert parser.parse_args(["view", "run", "--grpc-port", "5"]).data_port == 5
    assert parser.parse_args(["view", "run"]).data_port == 9876


BROWSER = Path("/usr/bin/chromium")


@pytest.mark.slow
def test_screenshot_in_a_real_browser(solve_run: Path, tmp_path: Path) -> None:
    if not BROWSER.exists() or shutil.which(str(BROWSER)) is None:
        pytest.skip(f"no chromium at {BROWSER} (apt-get install chromium) for the real-browser check")
    pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")
    from rerun.chunk import RrdReader

    command = [sys.executable, str(ROOT / "scripts" / "screenshots.py"), str(solve_run), "--out", str(tmp_path)]
    result = subprocess.run([*command, "--name", "solve", "--size", "1000x600"], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    recording_id = RrdReader(solve_run / "recording.rrd").recordings()[0].recording_id
    assert report["active"] == f"Recording:rltab:{recording_id}"
    summary = json.loads((solve_run / "summary.json").read_text())
    assert report["recordings"][0]["timeline"] == "iteration"
    assert report["recordings"][0]["time"] == summary["iterations"]  # opened at the end
    names = {view["name"] for view in report["views"]}
    assert {"V per iteration, final policy", "log10 of the largest change per sweep", "Q(s, a)"} <= names
    assert not any(view["errors"] for view in report["views"])
    from PIL import Image, ImageStat

    with Image.open(tmp_path / "solve.png") as image:
        assert image.size == (1000, 600)
        assert max(ImageStat.Stat(image.convert("L")).stddev) > 10  # not a blank page
