"""Screenshot the Foxglove layout ``configs/foxglove/rtdom.json`` on a run, rendered by Lichtblick.

Lichtblick is the open-source fork of Foxglove Studio (MPL-2.0); its web build opens MCAP
files over HTTP and imports the same layout file as the Foxglove app. This script serves the
built app, the MCAP files and the layout on 127.0.0.1, opens the app in headless Chromium
(Playwright) as ``?ds=remote-file&ds.url=…&layoutUrl=…&time=…``, waits for the panels and
writes a PNG. It is a documentation tool: nothing in rtdom imports it, no test runs it.

One-time setup (outside the project's venv; nothing of it is committed)::

    apt-get install -y chromium
    python3 -m venv /tmp/pw && /tmp/pw/bin/pip install playwright
    # Lichtblick's web app, from its source (github lichtblick-suite/lichtblick):
    corepack enable && yarn install && yarn web:build:prod     # the app is in web/.webpack
    # Built here from commit 66adecb (1.28.1) in 4 min on 2 cores, after: pinning the five
    # packages the npm registry here lacks to versions it has (package.json "resolutions":
    # @lichtblick/tsconfig, rosbag2, rosbag2-web 1.0.0, flatbuffers_reflection 0.0.7; dropping
    # @lichtblick/eslint-plugin), TS_NODE_TRANSPILE_ONLY=true, and removing the type checker
    # (ForkTsCheckerWebpackPlugin) and source maps from the webpack config.

Use::

    /tmp/pw/bin/python tools/foxglove_screenshot.py --app LICHTBLICK/web/.webpack \\
        --at 9 -o docs/foxglove_layout.png runs/demo/daemon/recording.mcap runs/demo/view.mcap

``--at`` is seconds after the start of the first file (that file needs its summary: a file
whose writer was killed has none; pass ``--time SEC.NSEC`` then).
"""

from __future__ import annotations

import argparse
import functools
import os
import struct
import sys
import threading
import time
from http import HTTPStatus
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import quote, unquote

ROOT = Path(__file__).resolve().parent.parent
MAGIC = b"\x89MCAP0\r\n"
OP_STATISTICS = 0x0B


def mcap_start_ns(path: Path) -> int:
    """The first message's log time, from the file's Statistics record (stdlib only)."""
    data = path.read_bytes()
    if data[:8] != MAGIC or data[-8:] != MAGIC:
        raise ValueError(f"{path}: not a complete MCAP file (no footer)")
    # footer: opcode u8, length u64, summary_start u64, summary_offset_start u64, crc u32
    (summary_start,) = struct.unpack_from("<Q", data, len(data) - 8 - 20)
    pos = summary_start
    while summary_start and pos < len(data) - 8 - 29:
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == OP_STATISTICS:
            # message_count u64, schema u16, channel u32, attachment u32, metadata u32,
            # chunk u32, message_start_time u64, message_end_time u64
            (start,) = struct.unpack_from("<Q", data, pos + 9 + 8 + 2 + 4 * 4)
            return int(start)
        pos += 9 + length
    raise ValueError(f"{path}: no Statistics record in its summary")


class _Handler(SimpleHTTPRequestHandler):
    """Static files with HTTP Range (Lichtblick reads remote MCAP files in ranges)."""

    routes: dict[str, Path] = {}

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002
        pass

    def translate_path(self, path: str) -> str:
        path = unquote(path.split("?", 1)[0])
        if path in self.routes:
            return str(self.routes[path])
        return super().translate_path(path)

    def send_head(self):  # type: ignore[no-untyped-def]
        rng = self.headers.get("Range")
        path = Path(self.translate_path(self.path))
        if rng is None or not path.is_file():
            return super().send_head()
        size = path.stat().st_size
        first_s, _, last_s = rng.removeprefix("bytes=").partition("-")
        first = int(first_s)
        last = min(int(last_s) if last_s else size - 1, size - 1)
        f = path.open("rb")
        f.seek(first)
        self.send_response(HTTPStatus.PARTIAL_CONTENT)
        self.send_header("Content-Type", "application/octet-stream")
        self.send_header("Accept-Ranges", "bytes")
        self.send_header("Content-Range", f"bytes {first}-{last}/{size}")
        self.send_header("Content-Length", str(last - first + 1))
        self.end_headers()
        self._remaining = last - first + 1
        return f

    def copyfile(self, source, outputfile) -> None:  # type: ignore[no-untyped-def]
        remaining = getattr(self, "_remaining", None)
        if remaining is None:
            return super().copyfile(source, outputfile)
        outputfile.write(source.read(remaining))
        self._remaining = None

    def end_headers(self) -> None:
        if not self.headers.get("Range"):
            self.send_header("Accept-Ranges", "bytes")
        self.send_header("Cache-Control", "no-store")
        super().end_headers()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("mcap", nargs="+", type=Path, help="MCAP files, opened together")
    p.add_argument("--app", type=Path, required=True, help="Lichtblick's built web app folder")
    p.add_argument("--layout", type=Path, default=ROOT / "configs" / "foxglove" / "rtdom.json")
    p.add_argument(
        "--at", type=float, default=None, help="seek to S s after the first file's start"
    )
    p.add_argument("--time", default=None, help="seek to this log time, SEC.NSEC")
    p.add_argument("--size", default="1600x1000", help="window size WxH (default 1600x1000)")
    p.add_argument("--wait", type=float, default=300.0, help="at most S s for the panels to settle")
    p.add_argument("--chromium", default="/usr/lib/chromium/chromium", help="browser binary")
    p.add_argument("-o", "--out", type=Path, default=Path("foxglove_layout.png"))
    args = p.parse_args(argv)

    for f in [*args.mcap, args.layout, args.app / "index.html"]:
        if not f.is_file():
            print(f"foxglove_screenshot: no such file {f}", file=sys.stderr)
            return 2
    try:
        size = args.size.split("x")
        if len(size) != 2 or not all(v.isdigit() for v in size):
            raise ValueError(f"--size {args.size!r}: expected WxH, e.g. 1600x1000")
        width, height = int(size[0]), int(size[1])
        if args.time is not None:
            seek = args.time
        elif args.at is not None:
            ns = mcap_start_ns(args.mcap[0]) + round(args.at * 1e9)
            seek = f"{ns // 10**9}.{ns % 10**9:09d}"
        else:
            seek = None
    except ValueError as e:
        print(f"foxglove_screenshot: {e}", file=sys.stderr)
        return 2
    from playwright.sync_api import sync_playwright  # the one-time setup's venv

    routes = {f"/data/{i}/{f.name}": f.resolve() for i, f in enumerate(args.mcap)}
    routes[f"/layout/{args.layout.name}"] = args.layout.resolve()
    handler = functools.partial(_Handler, directory=str(args.app.resolve()))
    _Handler.routes = routes
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    base = f"http://127.0.0.1:{server.server_address[1]}"
    query = [("ds", "remote-file")]
    query += [("ds.url", base + r) for r in routes if r.startswith("/data/")]
    query += [("layoutUrl", f"{base}/layout/{args.layout.name}")]
    if seek is not None:
        query += [("time", seek)]
    url = base + "/?" + "&".join(f"{k}={quote(v, safe='')}" for k, v in query)

    with sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=args.chromium,
            args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader"],
        )
        page = browser.new_page(viewport={"width": width, "height": height})
        errors: list[str] = []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.goto(url)
        page.wait_for_load_state("networkidle")
        close = page.locator("[data-testid=sidebar-close-left]")  # the panel-settings sidebar
        if close.count():
            close.first.click()
        page.mouse.move(width // 2, 8)  # off the panels: no hover toolbars in the picture
        # playback is paused at the seek time: the page is done when it stops changing
        t0, last, still = time.monotonic(), b"", 0
        while time.monotonic() - t0 < args.wait and still < 3:
            time.sleep(5)
            shot = page.screenshot(timeout=120_000)
            still = still + 1 if shot == last else 0
            last = shot
        snacks = page.locator("#notistack-snackbar").all_inner_texts()
        args.out.parent.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(args.out), timeout=120_000)
        version = page.evaluate("() => document.title")
        browser.close()
    server.shutdown()
    settled = "settled" if still >= 3 else "NOT settled"
    print(f"  {settled} after {time.monotonic() - t0:.0f} s")
    for s in snacks:
        print(f"  app notice: {s}")
    for e in errors[:10]:
        print(f"  console error: {e[:200]}")
    print(f"wrote {args.out} ({os.path.getsize(args.out) // 1024} kB; {version}; {url})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
