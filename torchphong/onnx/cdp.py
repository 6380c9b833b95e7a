"""Headless Chromium driven through the DevTools protocol over a pipe, with the standard library alone.

Chromium started with ``--remote-debugging-pipe`` reads protocol commands from its file descriptor 3 and
writes replies and events to 4, one JSON message each, ended by a NUL byte. :class:`Chromium` starts it in a
session of its own (so the browser and every helper process it forks form one process group), sends commands
with a deadline and, on close, asks it to quit and then kills that process group: no browser outlives the
``with`` block, also when a command times out or raises.

Example:
    >>> import shutil, pytest
    >>> exe = shutil.which("chromium") or pytest.skip("no chromium")
    >>> with Chromium(exe) as browser:
    ...     page = browser.open("about:blank")
    ...     browser.evaluate(page, "6 * 7")
    42
"""

from __future__ import annotations

import fcntl
import json
import os
import select
import shutil
import signal
import tempfile
import time
from collections.abc import Sequence
from typing import Any

__all__ = ["Chromium", "BrowserError", "CHROMIUM_FLAGS"]

CHROMIUM_FLAGS = (
    "--headless",
    # The sandbox needs user namespaces, which containers and root lack; the browser only ever loads the
    # check's own files from 127.0.0.1.
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--no-default-browser-check",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-extensions",
    "--disable-dev-shm-usage",
    "--mute-audio",
)
"""The flags every launch passes (plus a fresh ``--user-data-dir`` and ``--remote-debugging-pipe``)."""


def _high(fd: int) -> int:
    """``fd`` moved to a number >= 10 (close-on-exec), so the child's dup2 onto 1-4 never meets its own source."""
    moved = fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10)
    os.close(fd)
    return moved


class BrowserError(RuntimeError):
    """Chromium failed: it exited, a command returned an error, or a deadline passed."""


class Chromium:
    """A headless Chromium process and a DevTools protocol connection to it.

    Args:
        executable: the browser binary (``/usr/bin/chromium``).
        timeout: default seconds a command (or :meth:`wait_for`) may take.
        flags: extra command-line flags.
    """

    def __init__(self, executable: str, timeout: float = 60.0, flags: Sequence[str] = ()) -> None:
        self.executable = executable
        self.timeout = timeout
        self.flags = tuple(flags)
        self.pid: int | None = None
        self.console: list[str] = []  # console messages and uncaught exceptions of the pages, for diagnostics
        self._next_id = 0
        self._buffer = b""
        self._profile: str | None = None
        self._log: Any = None
        self._to_browser = self._from_browser = -1

    def __enter__(self) -> Chromium:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        self._profile = tempfile.mkdtemp(prefix="torchphong-chromium-")
        self._log = tempfile.TemporaryFile()
        cmd_r, cmd_w, ev_r, ev_w = (_high(fd) for fd in (*os.pipe(), *os.pipe()))
        log = fcntl.fcntl(self._log.fileno(), fcntl.F_DUPFD_CLOEXEC, 10)
        argv = [self.executable, *CHROMIUM_FLAGS, *self.flags, f"--user-data-dir={self._profile}",
                "--remote-debugging-pipe", "about:blank"]
        actions = [(os.POSIX_SPAWN_DUP2, cmd_r, 3), (os.POSIX_SPAWN_DUP2, ev_w, 4),
                   (os.POSIX_SPAWN_OPEN, 0, os.devnull, os.O_RDONLY, 0),
                   (os.POSIX_SPAWN_DUP2, log, 1), (os.POSIX_SPAWN_DUP2, log, 2)]
        try:
            # setsid: the browser leads a new process group, which close() kills whole.
            self.pid = os.posix_spawn(self.executable, argv, dict(os.environ), file_actions=actions, setsid=True)
        except OSError as exc:
            for fd in (cmd_r, cmd_w, ev_r, ev_w, log):
                os.close(fd)
            self.close()
            raise BrowserError(f"{self.executable}: cannot start: {exc}") from None
        for fd in (cmd_r, ev_w, log):  # the child's ends
            os.close(fd)
        self._to_browser, self._from_browser = cmd_w, ev_r

    def _output(self) -> str:
        if self._log is None:
            return ""
        self._log.seek(0)
        lines = [ln for ln in self._log.read().decode(errors="replace").splitlines() if ln.strip()]
        return " | ".join(lines[-3:])[:600]

    def _read_message(self, deadline: float) -> dict[str, Any]:
        while b"\0" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BrowserError(f"Chromium did not answer within {self.timeout:g} s")
            ready, _, _ = select.select([self._from_browser], [], [], min(left, 0.5))
            if not ready:
                continue
            chunk = os.read(self._from_browser, 1 << 20)
            if not chunk:
                raise BrowserError(f"Chromium exited: {self._output() or 'no output'}")
            self._buffer += chunk
        raw, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(raw)

    def _event(self, message: dict[str, Any]) -> None:
        method, params = message.get("method"), message.get("params", {})
        if method == "Runtime.consoleAPICalled":
            text = " ".join(str(a.get("value", a.get("description", ""))) for a in params.get("args", []))
            self.console.append(f"console.{params.get('type')}: {text}")
        elif method == "Runtime.exceptionThrown":
            details = params.get("exceptionDetails", {})
            self.console.append(f"uncaught: {details.get('exception', {}).get('description') or details.get('text')}")

    def send(self, method: str, params: dict[str, Any] | None = None, session: str | None = None,
             timeout: float | None = None) -> dict[str, Any]:
        """Send one protocol command and return its result; ``BrowserError`` on an error reply or the deadline."""
        if self._to_browser < 0:
            raise BrowserError("Chromium is not running")
        self._next_id += 1
        message: dict[str, Any] = {"id": self._next_id, "method": method, "params": params or {}}
        if session is not None:
            message["sessionId"] = session
        os.write(self._to_browser, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            reply = self._read_message(deadline)
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise BrowserError(f"{method}: {reply['error'].get('message')}")
                return reply.get("result", {})
            self._event(reply)

    def version(self) -> str:
        """The browser's product string, e.g. ``HeadlessChrome/156.0.8078.149``."""
        return str(self.send("Browser.getVersion").get("product", "Chromium"))

    def open(self, url: str) -> str:
        """Open ``url`` in a new tab; returns the session id the other methods take."""
        target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        self.send("Runtime.enable", session=session)
        self.send("Page.enable", session=session)
        self.send("Page.navigate", {"url": url}, session=session)
        return session

    def evaluate(self, session: str, expression: str, timeout: float | None = None) -> Any:
        """The value of a JavaScript expression in the page (promises awaited); ``BrowserError`` if it throws."""
        result = self.send("Runtime.evaluate", {"expression": expression, "awaitPromise": True,
                                                "returnByValue": True}, session=session, timeout=timeout)
        if "exceptionDetails" in result:
            d = result["exceptionDetails"]
            raise BrowserError(f"in the page: {d.get('exception', {}).get('description') or d.get('text')}")
        return result.get("result", {}).get("value")

    def wait_for(self, session: str, expression: str, timeout: float | None = None) -> Any:
        """Poll a JavaScript expression until it is truthy; its value, or ``BrowserError`` at the deadline."""
        timeout = self.timeout if timeout is None else timeout
        deadline = time.monotonic() + timeout
        while True:
            value = self.evaluate(session, expression, timeout=max(1.0, deadline - time.monotonic()))
            if value:
                return value
            if time.monotonic() > deadline:
                tail = "; ".join(self.console[-3:])
                raise BrowserError(f"the page did not get to {expression!r} within {timeout:g} s"
                                   + (f" ({tail})" if tail else ""))
            time.sleep(0.05)

    def close(self) -> None:
        """Ask the browser to quit, then kill its process group and remove its profile; safe to call twice."""
        if self.pid is not None:
            if self._to_browser >= 0:
                try:
                    self.send("Browser.close", timeout=3)
                except (BrowserError, OSError, ValueError):
                    pass
            try:
                os.killpg(self.pid, signal.SIGKILL)  # the helper processes too, whatever Browser.close did
            except (ProcessLookupError, PermissionError):
                pass
            try:
                os.waitpid(self.pid, 0)
            except ChildProcessError:
                pass
            self.pid = None
        for fd in (self._to_browser, self._from_browser):
            if fd >= 0:
                os.close(fd)
        self._to_browser = self._from_browser = -1
        if self._log is not None:
            self._log.close()
            self._log = None
        if self._profile is not None:
            shutil.rmtree(self._profile, ignore_errors=True)
            self._profile = None
