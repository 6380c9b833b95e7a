"""A small static file server on ``127.0.0.1`` for the browser parity check and the live page.

It serves only what it is given: each route maps a URL prefix to one folder (every file below it, with a
filter on names) or to an explicit set of files; everything else is 404, and a path that leaves its folder
(``..``, a link out) is refused. One route may be writable: ``PUT`` of a plain file name into its folder, as the
browser returns raw output tensors that way. Every response carries the two headers that make the page
cross-origin isolated (``Cross-Origin-Opener-Policy: same-origin``, ``Cross-Origin-Embedder-Policy:
require-corp``), which onnxruntime-web needs for threads, and ``Cache-Control: no-store``.

Example:
    >>> import tempfile, urllib.request
    >>> from pathlib import Path
    >>> folder = Path(tempfile.mkdtemp())
    >>> _ = (folder / "a.txt").write_text("hello")
    >>> with serve({"/files/": Route(folder)}) as url:
    ...     with urllib.request.urlopen(url + "/files/a.txt") as r:
    ...         r.read(), r.headers["Cross-Origin-Embedder-Policy"]
    (b'hello', 'require-corp')
"""

from __future__ import annotations

import contextlib
import http.server
import re
import threading
import urllib.parse
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Route", "serve", "MIME_TYPES"]

MIME_TYPES = {
    ".html": "text/html; charset=utf-8", ".js": "text/javascript", ".mjs": "text/javascript",
    ".wasm": "application/wasm", ".json": "application/json", ".onnx": "application/octet-stream",
    ".npz": "application/octet-stream", ".bin": "application/octet-stream", ".css": "text/css",
    ".png": "image/png",
}
"""Content types by suffix; a browser compiles ``.wasm`` while it downloads only when it is ``application/wasm``."""

_PLAIN_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,200}")


@dataclass(frozen=True)
class Route:
    """What one URL prefix serves.

    Args:
        folder: files below this folder (when ``files`` is None).
        files: instead, exactly these URL names -> files.
        allow: for a folder, a predicate on the relative path; files it rejects are 404.
        writable: accept ``PUT`` of a plain file name (letters, digits, ``_.-``) into ``folder``.
        max_bytes: the largest ``PUT`` body accepted.
    """

    folder: Path | None = None
    files: Mapping[str, Path] | None = None
    allow: Callable[[str], bool] | None = None
    writable: bool = False
    max_bytes: int = 1 << 30

    def resolve(self, rest: str) -> Path | None:
        """The file a GET of ``rest`` (the URL path after the prefix) reads, or None."""
        if self.files is not None:
            target = self.files.get(rest)
            return Path(target) if target is not None and Path(target).is_file() else None
        if self.folder is None or (self.allow is not None and not self.allow(rest)):
            return None
        root = self.folder.resolve()
        target = (root / rest).resolve()
        if not target.is_relative_to(root) or not target.is_file():
            return None
        return target


def _handler(routes: Mapping[str, Route]) -> type[http.server.BaseHTTPRequestHandler]:
    # Longest prefix first, so "/" is the fallback.
    ordered = sorted(routes.items(), key=lambda kv: -len(kv[0]))

    class Handler(http.server.BaseHTTPRequestHandler):
        def _route(self) -> tuple[Route, str] | None:
            path = urllib.parse.unquote(urllib.parse.urlsplit(self.path).path)
            for prefix, route in ordered:
                if path.startswith(prefix):
                    return route, path[len(prefix):]
            return None

        def _headers(self, code: int, length: int, content_type: str = "text/plain; charset=utf-8") -> None:
            self.send_response(code)
            self.send_header("Content-Type", content_type)
            self.send_header("Content-Length", str(length))
            self.send_header("Cross-Origin-Opener-Policy", "same-origin")
            self.send_header("Cross-Origin-Embedder-Policy", "require-corp")
            self.send_header("Cross-Origin-Resource-Policy", "same-origin")
            self.send_header("Cache-Control", "no-store")
            self.end_headers()

        def _error(self, code: int, text: str) -> None:
            body = text.encode()
            self._headers(code, len(body))
            self.wfile.write(body)

        def _get(self, body: bool) -> None:
            found = self._route()
            target = found[0].resolve(found[1]) if found else None
            if target is None:
                self._error(404, "not found")
                return
            data = target.read_bytes()
            self._headers(200, len(data), MIME_TYPES.get(target.suffix, "application/octet-stream"))
            if body:
                self.wfile.write(data)

        def do_GET(self) -> None:  # noqa: N802 - the name http.server calls
            self._get(True)

        def do_HEAD(self) -> None:  # noqa: N802
            self._get(False)

        def do_PUT(self) -> None:  # noqa: N802
            found = self._route()
            if found is None or not found[0].writable or found[0].folder is None:
                self._error(405, "not writable")
                return
            route, name = found
            if not _PLAIN_NAME.fullmatch(name):
                self._error(400, "expected a plain file name")
                return
            length = int(self.headers.get("Content-Length") or -1)
            if not 0 <= length <= route.max_bytes:
                self._error(413, "missing or too large Content-Length")
                return
            data = self.rfile.read(length)
            (route.folder / name).write_bytes(data)
            self._error(201, "written")

        def log_message(self, format: str, *args: object) -> None:  # noqa: A002 - the base class's name
            pass  # quiet: the check prints its table, not a request log

    return Handler


@contextlib.contextmanager
def serve(routes: Mapping[str, Route], port: int = 0) -> Iterator[str]:
    """Serve ``routes`` on ``127.0.0.1`` in a background thread; yields the base URL, stops on exit.

    Args:
        routes: URL prefix (``"/"``, ``"/ort/"``, ...) -> :class:`Route`.
        port: the port; 0 picks a free one.

    Yields:
        ``"http://127.0.0.1:PORT"``.
    """
    server = http.server.ThreadingHTTPServer(("127.0.0.1", port), _handler(routes))
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, name="torchphong-web-server", daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=10)
