"""Screenshots of recordings in the Rerun web viewer, taken by a real browser (headless chromium).

Run from the repository root:

    python scripts/screenshots.py runs/<train run> --out docs/images --name train
    python scripts/screenshots.py runs/<solve run> --out docs/images --name solve --size 1400x800

It serves the web viewer bundled with rerun-sdk on 127.0.0.1 (``rltab view``'s server), opens it in Debian's
chromium (``/usr/bin/chromium``, or ``--browser``) through playwright with software rendering, waits until the
viewer reports the recording loaded and its views drawn (two identical frames in a row), and saves a PNG. It
prints one JSON line: the recordings and views the viewer reports, any view errors, the time cursor, the PNG.
The exit status is 1 when the viewer never reports the recording, a view reports an error, or the picture is
blank. 10–15 s per picture on 2 cores (most of it the viewer translating and compiling its shaders in software).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rltab.runner.view import recording_paths, serve_web  # noqa: E402

BROWSER = "/usr/bin/chromium"
BROWSER_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--use-gl=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
# The web viewer logs at debug level to the console (naga alone writes some 60,000 lines while it translates the
# shaders), and playwright carries every console message over the DevTools protocol: muted, a picture takes half
# the time. Warnings and errors still reach the console.
QUIET_CONSOLE = "console.debug = () => {};"
STATE = "() => Array.from(window._handle.viewer_state())"  # the viewer's GetViewerStateResponse (protobuf)
PANELS = {"blueprint": "hidden", "selection": "hidden", "time": "collapsed"}  # room for the views


def _varint(data: bytes, at: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = data[at]
        value |= (byte & 0x7F) << shift
        at += 1
        if byte < 0x80:
            return value, at
        shift += 7


def protobuf_fields(data: bytes) -> dict[int, list[Any]]:
    """The fields of a protobuf message by number: ints for varints, bytes for everything length-delimited."""
    fields: dict[int, list[Any]] = {}
    at = 0
    while at < len(data):
        key, at = _varint(data, at)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, at = _varint(data, at)
        elif wire == 2:
            size, at = _varint(data, at)
            value, at = data[at : at + size], at + size
        elif wire in (1, 5):
            size = 8 if wire == 1 else 4
            value, at = data[at : at + size], at + size
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        fields.setdefault(number, []).append(value)
    return fields


def _text(fields: dict[int, list[Any]], number: int) -> str:
    return fields.get(number, [b""])[0].decode("utf-8", errors="replace")


def viewer_state(raw: bytes) -> dict[str, Any]:
    """What the viewer reports (``GetViewerStateResponse``): active recording, recordings with their time
    cursor, views with their errors, sources still loading."""
    state = protobuf_fields(raw)
    recordings = []
    for item in state.get(3, []):
        recording = protobuf_fields(item)
        cursor = protobuf_fields(recording[3][0]) if 3 in recording else {}
        timeline = _text(protobuf_fields(cursor[1][0]), 1) if 1 in cursor else None  # field 2: the time type
        recordings.append(
            {
                "store_id": _text(recording, 1),
                "timelines": len(recording.get(2, [])),
                "timeline": timeline,
                "time": protobuf_fields(cursor[3][0])[1][0] if 3 in cursor else None,
            }
        )
    views = []
    for item in state.get(5, []):
        view = protobuf_fields(item)
        reports = [protobuf_fields(report) for report in view.get(6, [])]
        views.append(
            {
                "class": _text(view, 2),
                "name": _text(view, 3),
                "errors": [_text(r, 2) for r in reports if _text(r, 1) == "error"],
            }
        )
    return {
        "active": _text(state, 2) or None,
        "recordings": recordings,
        "views": views,
        "loading": len(state.get(7, [])),
    }


def _shrink(png: Path) -> None:
    """Rewrite the picture with a 256-colour palette: a third of the size, for the README."""
    from PIL import Image

    with Image.open(png) as image:
        small = image.convert("RGB").quantize(256)
    small.save(png, optimize=True)


def blank(png: Path) -> bool:
    """Whether a picture is one flat colour (nothing drawn)."""
    from PIL import Image, ImageStat

    with Image.open(png) as image:
        return max(ImageStat.Stat(image.convert("L")).stddev) < 2.0


def screenshot(
    targets: list[str], out: Path, size: tuple[int, int], browser: str = BROWSER, timeout: float = 240.0
) -> dict[str, Any]:
    """Serve ``targets``, load them in the browser, wait until drawn, save ``out``; return the report."""
    from playwright.sync_api import sync_playwright

    start = time.monotonic()
    paths = recording_paths(targets)
    out.parent.mkdir(parents=True, exist_ok=True)
    with (
        serve_web(paths, "127.0.0.1", 0, 0) as viewer,
        sync_playwright() as playwright,
        tempfile.TemporaryDirectory(prefix="rltab-chromium-") as profile,
    ):
        context = playwright.chromium.launch_persistent_context(
            profile, executable_path=browser, args=BROWSER_ARGS, viewport={"width": size[0], "height": size[1]}
        )
        context.add_init_script(QUIET_CONSOLE)
        try:
            page = context.new_page()
            page.goto(viewer.url)
            page.wait_for_function("() => window._handle !== undefined", timeout=timeout * 1000)
            for panel, panel_state in PANELS.items():
                page.evaluate("([p, s]) => window._handle.override_panel_state(p, s)", [panel, panel_state])
            state = _wait_until_drawn(page, out, start + timeout)
        finally:
            context.close()
    _shrink(out)
    state.update(
        url=viewer.url, png=str(out), blank=blank(out), seconds=round(time.monotonic() - start, 1), size=list(size)
    )
    return state


def _wait_until_drawn(page: Any, out: Path, deadline: float) -> dict[str, Any]:
    """Poll the viewer until the recording is loaded with timelines, then until two frames are identical."""
    state: dict[str, Any] = {}
    previous = None
    while time.monotonic() < deadline:
        state = viewer_state(bytes(page.evaluate(STATE)))
        loaded = state["recordings"] and not state["loading"] and all(r["timelines"] for r in state["recordings"])
        if loaded and state["views"]:
            picture = page.screenshot(path=str(out))
            if picture == previous:
                return state
            previous = picture
        time.sleep(0.5)
    state["timed_out"] = True
    return state


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR|FILE.rrd")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "images")
    parser.add_argument("--name", default="viewer", help="PNG file name, without .png")
    parser.add_argument("--size", default="1600x900", help="browser window, WIDTHxHEIGHT (default 1600x900)")
    parser.add_argument("--browser", default=BROWSER, help=f"chromium executable (default {BROWSER})")
    parser.add_argument("--timeout", type=float, default=240.0, help="seconds to wait for the views")
    args = parser.parse_args(argv)
    width, height = (int(v) for v in args.size.lower().split("x"))
    report = screenshot(args.runs, args.out / f"{args.name}.png", (width, height), args.browser, args.timeout)
    print(json.dumps(report))
    failed = report.get("timed_out") or report["blank"] or any(v["errors"] for v in report["views"])
    return 1 if failed or not report["active"] else 0


if __name__ == "__main__":
    sys.exit(main())
