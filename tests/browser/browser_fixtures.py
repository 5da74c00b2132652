"""Chromium through Playwright for the browser tests, and a plain static server for the dashboard's files."""

from __future__ import annotations

import functools
import threading
from dataclasses import dataclass, field
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = (
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
)
WEB_DIR = Path(__file__).resolve().parents[2] / "web"


class QuietHandler(SimpleHTTPRequestHandler):
    """Static files without a log line per request."""

    def log_message(self, format: str, *args: Any) -> None:
        pass


@dataclass
class StaticServer:
    """web/ served over HTTP on an ephemeral loopback port, in a thread."""

    url: str
    server: ThreadingHTTPServer
    thread: threading.Thread = field(repr=False)

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
        self.thread.join(timeout=5)


def start_static_server(directory: Path = WEB_DIR) -> StaticServer:
    """Serve `directory` on 127.0.0.1 at a free port until close()."""
    handler = functools.partial(QuietHandler, directory=str(directory))
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, name="static-web", daemon=True)
    thread.start()
    port = server.server_address[1]
    return StaticServer(url=f"http://127.0.0.1:{port}", server=server, thread=thread)


@dataclass
class PageErrors:
    """Uncaught exceptions and console errors a page produced; tests assert on the first."""

    uncaught: list[str] = field(default_factory=list)
    console: list[str] = field(default_factory=list)


def watch_page(page: Any, errors: PageErrors) -> None:
    """Collect a page's uncaught exceptions and console errors into `errors`."""
    page.on("pageerror", lambda exc: errors.uncaught.append(str(exc)))
    page.on("console", lambda msg: errors.console.append(msg.text) if msg.type == "error" else None)
